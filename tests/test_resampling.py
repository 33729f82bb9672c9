"""Resampling schemes: unbiased offspring counts, their structural bounds, variance, bad input.

The independent answer is the definition of unbiased resampling, E[N_i] = N w_i, checked by a
z-test over many repetitions with a Bonferroni-corrected threshold (computed from the empirical
variance), plus the deterministic count bounds each scheme guarantees by construction and the
multinomial variance N w (1 - w).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import norm

from roboloc.errors import ConfigError, DataError, RobolocError, ShapeError
from roboloc.filters.resampling import (
    RESAMPLERS,
    get_resampler,
    multinomial,
    residual,
    stratified,
    systematic,
)

N = 12
REPS = 4000
ALPHA = 1e-3  # family-wise false-alarm probability per test


def _weights() -> np.ndarray:
    """Uneven weights: one dead particle (index 4), one with N w_i = 3 exactly (index 0)."""
    w = np.array([0.25, 0.13, 0.02, 0.09, 0.0, 0.17, 0.035, 0.045, 0.06, 0.11, 0.03, 0.06])
    return w / w.sum()


def _counts(fn, w: np.ndarray, reps: int, seed: int, n_out: int | None = None) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = np.empty((reps, w.shape[0]), dtype=np.int64)
    for r in range(reps):
        idx = fn(w, rng, n_out) if n_out is not None else fn(w, rng)
        out[r] = np.bincount(idx, minlength=w.shape[0])
    return out


@pytest.mark.parametrize("name", sorted(RESAMPLERS))
@pytest.mark.parametrize("n_out", [None, 7, 30])
def test_unbiased_offspring_counts(name: str, n_out: int | None) -> None:
    w = _weights()
    m = N if n_out is None else n_out
    c = _counts(RESAMPLERS[name], w, REPS, seed=11, n_out=n_out)
    assert c.dtype == np.int64
    assert np.all(c.sum(axis=1) == m)
    assert np.all(c[:, 4] == 0)
    expected = m * w
    se = c.std(axis=0, ddof=1) / np.sqrt(REPS)
    zcrit = norm.isf(ALPHA / (2 * N))
    err = np.abs(c.mean(axis=0) - expected)
    det = se == 0.0
    # deterministic counts (e.g. systematic with integer N w_i) must equal N w_i exactly
    assert np.allclose(err[det], 0.0, atol=1e-9)
    assert np.all(err[~det] <= zcrit * se[~det] + 1e-12), (err / np.where(det, 1, se)).max()


@pytest.mark.parametrize("n_out", [None, 7, 30])
def test_systematic_counts_are_floor_or_ceil(n_out: int | None) -> None:
    w = _weights()
    m = N if n_out is None else n_out
    c = _counts(systematic, w, 2000, seed=5, n_out=n_out)
    lo, hi = np.floor(m * w - 1e-9), np.ceil(m * w + 1e-9)
    assert np.all((c >= lo) & (c <= hi))


def test_stratified_counts_within_two_of_expectation() -> None:
    w = _weights()
    c = _counts(stratified, w, 2000, seed=6)
    assert np.all(np.abs(c - N * w) < 2.0)


def test_residual_keeps_the_integer_part() -> None:
    w = _weights()
    c = _counts(residual, w, 2000, seed=7)
    assert np.all(c >= np.floor(N * w))


def test_multinomial_count_variance() -> None:
    w = _weights()
    reps = 20000
    c = _counts(multinomial, w, reps, seed=8).astype(float)
    var_true = N * w * (1.0 - w)
    live = var_true > 0
    dev2 = (c - c.mean(axis=0)) ** 2
    var_emp = dev2.sum(axis=0) / (reps - 1)
    se = dev2.std(axis=0, ddof=1) / np.sqrt(reps)
    zcrit = norm.isf(ALPHA / (2 * N))
    assert np.all(np.abs(var_emp[live] - var_true[live]) <= zcrit * se[live])
    # systematic resampling has much smaller count variance than multinomial
    cs = _counts(systematic, w, 2000, seed=8).astype(float)
    assert np.all(cs.var(axis=0)[live] <= var_true[live] + 1e-12)


def test_degenerate_and_unnormalised_weights() -> None:
    rng = np.random.default_rng(0)
    for fn in RESAMPLERS.values():
        idx = fn(np.array([0.0, 0.0, 5.0, 0.0]), rng)
        assert np.array_equal(idx, [2, 2, 2, 2])
        assert fn(np.array([3.0]), rng).tolist() == [0]
        assert fn(np.array([1.0, 1.0]), rng, 0).shape == (0,)
    # round-off: the cumulative sum of these weights ends below 1 before normalisation
    w = np.full(10, 0.1)
    w[-1] = 0.0
    for fn in RESAMPLERS.values():
        idx = fn(w, np.random.default_rng(1), 100000)
        assert idx.max() <= 8


def test_determinism() -> None:
    w = np.random.default_rng(9).gamma(1.0, size=200)
    for fn in RESAMPLERS.values():
        a = fn(w, np.random.default_rng(42))
        b = fn(w, np.random.default_rng(42))
        c = fn(w, np.random.default_rng(43))
        assert np.array_equal(a, b)
        assert not np.array_equal(a, c)


@pytest.mark.parametrize("name", sorted(RESAMPLERS))
@pytest.mark.parametrize(
    ("weights", "exc", "needle"),
    [
        ([0.5, -0.1, 0.6], DataError, "weights[1]=-0.1"),
        ([0.5, np.nan, 0.6], DataError, "weights[1]=nan"),
        ([0.5, np.inf], DataError, "weights[1]=inf"),
        ([0.0, 0.0], DataError, "sum(weights)=0.0"),
        ([], ShapeError, "weights"),
        ([[0.5, 0.5]], ShapeError, "(1, 2)"),
    ],
)
def test_bad_weights(name: str, weights, exc, needle: str) -> None:
    with pytest.raises(exc) as ei:
        RESAMPLERS[name](np.asarray(weights, dtype=float), np.random.default_rng(0))
    assert needle in str(ei.value)
    assert isinstance(ei.value, RobolocError)


def test_bad_n_out() -> None:
    with pytest.raises(ConfigError, match=r"n_out.*-1"):
        systematic(np.ones(3), np.random.default_rng(0), -1)
    with pytest.raises(ConfigError, match="n_out"):
        residual(np.ones(3), np.random.default_rng(0), 2.5)  # type: ignore[arg-type]


def test_registry() -> None:
    assert get_resampler("systematic") is systematic
    assert set(RESAMPLERS) == {"multinomial", "systematic", "stratified", "residual"}
    with pytest.raises(ConfigError) as ei:
        get_resampler("bogus")
    msg = str(ei.value)
    assert "'bogus'" in msg
    for name in RESAMPLERS:
        assert name in msg
