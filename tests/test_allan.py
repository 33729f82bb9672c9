"""Tests of roboloc.calibrate.allan: brute force, closed-form white-noise / random-walk ADEV."""

from __future__ import annotations

import math

import numpy as np
import pytest

from roboloc.calibrate.allan import BIAS_INSTABILITY_FACTOR, allan_deviation, noise_parameters
from roboloc.errors import ConfigError, DataError
from roboloc.rng import as_generator


def _brute_adev(x: np.ndarray, rate: float, m: int) -> float:
    """Overlapping Allan deviation straight from the definition with cluster averages."""
    n = x.size
    terms = []
    for k in range(n - 2 * m + 1):
        a1 = x[k : k + m].mean()
        a2 = x[k + m : k + 2 * m].mean()
        terms.append(0.5 * (a2 - a1) ** 2)
    return math.sqrt(sum(terms) / len(terms))


def test_matches_brute_force_on_short_series():
    x = as_generator(1).standard_normal(150) * 0.02 + 0.3
    rate = 50.0
    taus, adev, k = allan_deviation(x, rate, taus=np.arange(1, 76) / rate)
    assert taus.size == 75
    for t, a, kk in zip(taus, adev, k, strict=True):
        m = round(t * rate)
        assert a == pytest.approx(_brute_adev(x, rate, m), rel=1e-9)
        assert kk == 150 // m


def test_white_noise_plus_bias_random_walk_recovers_density_and_slope():
    g = as_generator(2)
    rate, n = 100.0, 360_000  # one hour at 100 Hz
    N, K = 0.01, 1e-4  # rad/sqrt(s), rad/s/sqrt(s)
    x = N * math.sqrt(rate) * g.standard_normal(n)
    x += np.cumsum(K / math.sqrt(rate) * g.standard_normal(n))
    taus, adev, k = allan_deviation(x, rate)
    p = noise_parameters(taus, adev, k, rate_hz=rate)
    assert p.random_walk == pytest.approx(N, rel=0.1)
    assert p.random_walk_ci.contains(N)
    assert p.slope == pytest.approx(-0.5, abs=0.05)
    assert p.sigma_per_sample == pytest.approx(N * math.sqrt(rate), rel=0.1)
    # minimum of sqrt(N^2 / tau + K^2 tau / 3) in closed form
    tau_min = math.sqrt(3.0) * N / K
    s_min = math.sqrt(N**2 / tau_min + K**2 * tau_min / 3.0)
    assert tau_min / 3 < p.tau_bias < 3 * tau_min
    assert p.bias_instability * BIAS_INSTABILITY_FACTOR == pytest.approx(adev.min())
    assert p.bias_instability * BIAS_INSTABILITY_FACTOR == pytest.approx(s_min, rel=0.3)
    # the whole curve against sigma^2 = N^2 / tau + K^2 tau / 3, within the cluster-count CI
    theory = np.sqrt(N**2 / taus + K**2 * taus / 3.0)
    rel = 1.0 / np.sqrt(2.0 * np.maximum(k - 1, 1))
    assert np.mean(np.abs(adev / theory - 1.0) < 3.3 * rel) > 0.9


def test_white_noise_theory_and_too_short_record_warning():
    g = as_generator(3)
    rate, N = 200.0, 0.002
    x = N * math.sqrt(rate) * g.standard_normal(40_000) + 0.05  # constant bias is invisible
    taus, adev, k = allan_deviation(x, rate)
    rel = 1.0 / np.sqrt(2.0 * (k - 1))
    inside = np.abs(adev / (N / np.sqrt(taus)) - 1.0) < 3.3 * rel
    assert inside.mean() > 0.95
    p = noise_parameters(taus, adev, k, rate_hz=rate)
    assert p.random_walk == pytest.approx(N, rel=0.05)
    assert any("too short" in w for w in p.warnings)


def test_bad_inputs():
    with pytest.raises(DataError, match="at least 4 samples"):
        allan_deviation([1.0, 2.0], 10.0)
    with pytest.raises(DataError, match="index 2"):
        allan_deviation([1.0, 2.0, np.nan, 1.0, 2.0], 10.0)
    with pytest.raises(ConfigError, match="rate_hz"):
        allan_deviation(np.ones(10), 0.0)
    with pytest.raises(ConfigError, match="taus"):
        allan_deviation(np.arange(10.0), 10.0, taus=[5.0])
    with pytest.raises(DataError, match="numeric"):
        allan_deviation(np.array(["a"] * 10), 10.0)
