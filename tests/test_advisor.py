"""Tests of the technique advisor on statistics of simulated errors with known families."""

from __future__ import annotations

import math

import numpy as np
import pytest

from roboloc.calibrate.advisor import ModelDescription, advise, assess
from roboloc.calibrate.fit import fit_families
from roboloc.calibrate.noisefile import NoiseModel, SensorNoise
from roboloc.calibrate.stats import describe_errors
from roboloc.errors import ConfigError
from roboloc.rng import as_generator


def _calib(kind: str, seed: int = 0):
    g = as_generator(seed)
    n = 1500
    if kind == "normal":
        x = 0.05 * g.standard_normal(n)
    elif kind == "biased":
        x = 0.12 + 0.05 * g.standard_normal(n)
    elif kind == "t3":
        x = 0.05 * g.standard_t(3, n)
    else:  # LOS / NLOS mixture
        nlos = g.random(n) < 0.2
        x = np.where(nlos, g.normal(0.6, 0.1, n), g.normal(0.0, 0.05, n))
    return describe_errors(x, rng=g, n_boot=100, unit="m"), fit_families(x)


@pytest.fixture(scope="module")
def cal():
    return {k: _calib(k) for k in ("normal", "biased", "t3", "mixture")}


def test_gaussian_linear_gives_kalman(cal):
    a = advise({"uwb": cal["normal"], "imu": cal["normal"][0]}, ModelDescription(True, 2))
    assert a.technique == "kf"
    assert any("Section II" in r for r in a.reasons)
    assert a.actions == ()


def test_gaussian_nonlinear_gives_ekf_or_ukf(cal):
    a = advise({"uwb": cal["normal"]}, ModelDescription(False, 3))
    assert a.technique in ("ekf", "ukf") and "kf" not in dict(a.alternatives)
    b = advise({"uwb": cal["normal"]}, ModelDescription(False, 3, strongly_nonlinear=True))
    assert b.technique == "ukf"


def test_heavy_tails_give_particle_filter_and_gating(cal):
    f = assess("uwb", cal["t3"])
    assert f.heavy_tails and not f.gaussian
    a = advise({"uwb": cal["t3"]}, ModelDescription(False, 4))
    assert a.technique == "particle"
    assert "grid" not in dict(a.alternatives)  # 4-D state
    assert any("gate" in s for s in a.actions)


def test_multimodal_gives_particle_or_grid(cal):
    f = assess("uwb", cal["mixture"])
    assert f.multimodal
    a = advise({"uwb": cal["mixture"]}, ModelDescription(False, 2))
    assert a.technique in ("particle", "grid")
    assert {a.technique, a.alternatives[0][0]} == {"particle", "grid"}
    assert any("feasible" in r for r in a.reasons)


def test_bias_gives_action_with_value(cal):
    a = advise({"uwb": cal["biased"]}, ModelDescription(True, 1))
    assert a.technique == "kf"
    b = f"{cal['biased'][0].mean:.3g}"
    assert any(f"Remove the bias of uwb ({b} m)" in s for s in a.actions)
    assert any("Section V-D" in r for r in a.reasons)


def test_advise_from_noise_model_and_bad_input(cal):
    nm = NoiseModel({"uwb_range": SensorNoise.from_statistics(*cal["mixture"])})
    a = advise(nm, ModelDescription(False, 2))
    assert a.technique in ("particle", "grid")
    assert all(math.isfinite(s) for _, s in a.alternatives)
    with pytest.raises(ConfigError):
        advise({}, ModelDescription(True, 2))
    with pytest.raises(ConfigError, match="state_dim"):
        ModelDescription(True, 0)
    with pytest.raises(ConfigError, match="calibration"):
        advise({"x": 1.0}, ModelDescription(True, 2))
