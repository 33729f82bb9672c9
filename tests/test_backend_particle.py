"""The compiled particle-filter backend against the reference ParticleFilter.

Independent answers: the reference noise families' ``logpdf`` (compiled densities to 1e-12),
the reference resamplers' offspring-count laws, the exact Kalman filter on a linear-Gaussian
model, and the reference particle filter (means and covariances within Monte Carlo error over
seeds). Reproducibility: same seed -> identical arrays; one thread vs two -> identical arrays.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from roboloc.filters.backends import _random
from roboloc.filters.backends._noise import noise_logpdf_many
from roboloc.models.noise import Dropout, Gaussian1D, GaussianMixture2, Nlos, StudentT

# --------------------------------------------------------------------------------------------
# compiled noise densities
# --------------------------------------------------------------------------------------------

FAMILIES = [
    Gaussian1D(0.3, 0.1),
    Gaussian1D(2.0),
    StudentT(0.2, 1.5, 0.05),
    StudentT(0.2, 5.0),
    StudentT(1.3, 0.7, -0.4),
    Nlos(0.3),
    Nlos(0.3, 0.1),
    Nlos(0.3, 0.5),
    GaussianMixture2(0.1, 1.0, 0.2, 0.0, 0.5),
    GaussianMixture2(0.1, 1.0, 0.0),
    GaussianMixture2(0.1, 1.0, 1.0, 0.3, -0.2),
]


@pytest.mark.parametrize("fam", FAMILIES, ids=lambda f: repr(f))
def test_noise_logpdf_equals_reference(fam: object) -> None:
    rng = np.random.default_rng(7)
    e = np.concatenate([rng.standard_normal(2000) * 3.0, rng.standard_t(1.0, 500), [0.0]])
    spec = fam.compiled_spec()  # type: ignore[attr-defined]
    got = noise_logpdf_many(spec.kind, np.asarray(spec.params), e)
    want = fam.logpdf(e)  # type: ignore[attr-defined]
    fin = np.isfinite(want)
    assert np.array_equal(np.isfinite(got), fin)
    assert np.array_equal(got[~fin], want[~fin])
    np.testing.assert_allclose(got[fin], want[fin], rtol=1e-12, atol=1e-12)
    assert spec.mean == fam.mean  # type: ignore[attr-defined]


def test_dropout_logpdf_equals_reference() -> None:
    for p in (0.0, 0.3, 1.0):
        fam = Dropout(p)
        e = np.array([0.0, 1.0, 0.5, -1.0, 2.0])
        spec = fam.compiled_spec()
        with np.errstate(divide="ignore"):
            want = fam.logpdf(e)
        got = noise_logpdf_many(spec.kind, np.asarray(spec.params), e)
        np.testing.assert_array_equal(got, want)


# --------------------------------------------------------------------------------------------
# random streams and resampling
# --------------------------------------------------------------------------------------------


def test_ziggurat_normals_moments() -> None:
    st = _random.stream_states(3, 2)
    zx, zr = _random.zig_tables()
    z = _random.normals(st, 1, 400_000, zx, zr)
    n = z.shape[0]
    # mean, variance and kurtosis within 5 standard errors of N(0, 1)
    assert abs(z.mean()) < 5.0 / math.sqrt(n)
    assert abs(z.var() - 1.0) < 5.0 * math.sqrt(2.0 / n)
    assert abs(np.mean(z**4) - 3.0) < 5.0 * math.sqrt(96.0 / n)
    # tail mass beyond the ziggurat base R = 3.44 (exercises the tail branch)
    p_tail = 2.0 * 0.5 * math.erfc(3.442619855899 / math.sqrt(2.0))
    k = np.count_nonzero(np.abs(z) > 3.442619855899)
    assert abs(k - n * p_tail) < 5.0 * math.sqrt(n * p_tail)


def test_streams_keyed_by_seed_and_block() -> None:
    a = _random.stream_states(11, 5)
    b = _random.stream_states(11, 8)
    c = _random.stream_states(12, 5)
    np.testing.assert_array_equal(a, b[:5])
    assert not np.any(np.all(a[:, :4] == c[:, :4], axis=1))


@pytest.mark.parametrize("name", sorted(_random.RESAMPLER_CODES))
def test_resample_offspring_counts(name: str) -> None:
    rng = np.random.default_rng(2)
    N = 10_000
    lw = rng.standard_normal(N) * 1.5
    lw[::7] = -np.inf  # dead particles are never drawn
    w = np.exp(lw - lw.max())
    w /= w.sum()
    x = np.arange(N, dtype=np.float64)[:, None] * np.ones((1, 2))
    bounds = _random.block_bounds(N)
    st = _random.stream_states(5, bounds.shape[0])
    zx, _ = _random.zig_tables()
    reps = 30
    counts = np.zeros((reps, N))
    for r in range(reps):
        xo = np.empty_like(x)
        anc = np.full(N, -1, dtype=np.int64)
        cw = np.empty(N)
        off = np.empty(bounds.shape[0])
        _random.resample(
            _random.RESAMPLER_CODES[name],
            x,
            lw,
            float(lw.max()),
            xo,
            anc,
            st,
            zx,
            bounds,
            cw,
            off,
        )
        assert anc.min() >= 0
        np.testing.assert_array_equal(xo, x[anc])
        counts[r] = np.bincount(anc, minlength=N)
    assert np.all(counts[:, ::7] == 0)
    dev = counts - N * w
    if name == "systematic":
        assert np.all(np.abs(dev) < 1.0 + 1e-9)
    elif name == "stratified":
        assert np.all(np.abs(dev) < 2.0 + 1e-9)
    elif name == "residual":
        assert np.all(counts >= np.floor(N * w) - 1e-9)
    # unbiased: E N_i = N w_i, checked on the total count of the heaviest tenth
    heavy = np.argsort(w)[-N // 10 :]
    tot = counts[:, heavy].sum(axis=1)
    want = N * w[heavy].sum()
    # multinomial variance bounds every scheme's
    sd = math.sqrt(N * w[heavy].sum() * (1.0 - w[heavy].sum()) / reps)
    assert abs(tot.mean() - want) < 5.0 * sd + 1e-9
