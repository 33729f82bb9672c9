"""Tests of roboloc.calibrate.stats against closed forms, scipy and binomial coverage bounds."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from roboloc.calibrate.stats import (
    anderson_darling,
    dagostino_k2,
    describe_errors,
    describe_errors_nd,
    describe_table,
    mardia,
    shapiro_wilk,
)
from roboloc.errors import ConfigError, DataError
from roboloc.rng import as_generator, spawn


def _binom_bounds(p: float, reps: int, z: float = 3.3) -> tuple[float, float]:
    sd = math.sqrt(p * (1.0 - p) / reps)
    return p - z * sd, p + z * sd


def test_t_and_chi2_intervals_cover_at_nominal_rate():
    bias, sigma, reps, n = 0.12, 0.05, 400, 30
    cover_m = cover_s = 0
    for g in spawn(11, reps):
        x = bias + sigma * g.standard_normal(n)
        r = describe_errors(x, rng=g, n_boot=100, unit="m")
        cover_m += r.mean_ci_t.contains(bias)
        cover_s += r.std_ci_chi2.contains(sigma)
    lo, hi = _binom_bounds(0.95, reps)
    assert lo <= cover_m / reps <= hi
    assert lo <= cover_s / reps <= hi


def test_bca_intervals_cover_and_match_scipy():
    bias, sigma, reps, n = -0.3, 0.2, 400, 60
    cover_m = cover_s = 0
    for g in spawn(12, reps):
        x = bias + sigma * g.standard_normal(n)
        r = describe_errors(x, rng=g, n_boot=300)
        cover_m += r.mean_ci_boot.contains(bias)
        cover_s += r.std_ci_boot.contains(sigma)
    lo, hi = _binom_bounds(0.95, reps)
    assert lo <= cover_m / reps <= hi
    # the bootstrap interval of a standard deviation is known to under-cover at small n
    assert lo - 0.04 <= cover_s / reps <= hi

    # independent implementation: scipy.stats.bootstrap(method="BCa")
    x = as_generator(3).gamma(2.0, 1.0, 200)  # skewed, so BCa differs from percentile
    r = describe_errors(x, rng=4, n_boot=8000)
    ref_m = stats.bootstrap((x,), np.mean, method="BCa", n_resamples=8000, rng=5)
    ref_s = stats.bootstrap(
        (x,), lambda a, axis=-1: np.std(a, ddof=1, axis=axis), method="BCa",
        n_resamples=8000, rng=5,
    )  # fmt: skip
    for mine, ref in ((r.mean_ci_boot, ref_m), (r.std_ci_boot, ref_s)):
        width = ref.confidence_interval.high - ref.confidence_interval.low
        assert mine.low == pytest.approx(ref.confidence_interval.low, abs=0.05 * width)
        assert mine.high == pytest.approx(ref.confidence_interval.high, abs=0.05 * width)


def test_point_estimates_and_quantiles_match_numpy_scipy():
    x = as_generator(1).standard_t(5, 300) * 0.1 + 0.02
    r = describe_errors(x, rng=1, n_boot=100)
    assert r.mean == pytest.approx(np.mean(x))
    assert r.std == pytest.approx(np.std(x, ddof=1))
    assert r.skewness == pytest.approx(stats.skew(x, bias=False))
    assert r.excess_kurtosis == pytest.approx(stats.kurtosis(x, bias=False))
    assert r.quantiles["p95"] == pytest.approx(np.quantile(x, 0.95))
    assert r.bootstrap.startswith("BCa")


def test_gaussian_rejection_rates_equal_alpha():
    reps, n = 400, 100
    rej = {"sw": 0, "ad": 0, "k2": 0}
    for g in spawn(21, reps):
        x = 3.0 + 0.5 * g.standard_normal(n)
        rej["sw"] += shapiro_wilk(x).reject
        rej["ad"] += anderson_darling(x).reject
        rej["k2"] += dagostino_k2(x).reject
    lo, hi = _binom_bounds(0.05, reps)
    for k, v in rej.items():
        assert lo <= v / reps <= hi, (k, v / reps)


@pytest.mark.parametrize("alt", ["t3", "mixture"])
def test_power_against_heavy_tails_and_mixture(alt):
    reps, n = 100, 500
    rej = np.zeros(3)
    for g in spawn(22, reps):
        if alt == "t3":
            x = g.standard_t(3, n)
        else:
            nlos = g.random(n) < 0.2
            x = np.where(nlos, g.normal(0.5, 0.1, n), g.normal(0.0, 0.05, n))
        rej += [shapiro_wilk(x).reject, anderson_darling(x).reject, dagostino_k2(x).reject]
    assert np.all(rej / reps >= 0.9), rej / reps


def test_anderson_statistic_and_critical_values_match_scipy():
    x = as_generator(7).normal(1.0, 2.0, 150)
    mine = anderson_darling(x)
    with pytest.warns(FutureWarning):
        ref = stats.anderson(x, "norm")
    assert mine.statistic == pytest.approx(ref.statistic, rel=1e-10)
    assert [mine.critical_values[f"{lv:g}%"] for lv in ref.significance_level] == pytest.approx(
        ref.critical_values, abs=1.5e-3
    )  # scipy rounds to 3 decimals


def test_dagostino_matches_scipy_normaltest():
    x = as_generator(8).exponential(1.0, 80)
    r, ref = dagostino_k2(x), stats.normaltest(x)
    assert r.statistic == pytest.approx(ref.statistic)
    assert r.p_value == pytest.approx(ref.pvalue)


def test_verdicts_in_plain_words():
    g = as_generator(9)
    r = describe_errors(0.12 + 0.05 * g.standard_normal(2000), rng=g, n_boot=200, unit="m")
    assert r.biased and r.normal
    assert r.verdict.startswith("biased: mean 0.12")
    assert "excludes 0" in r.verdict
    assert "consistent with a normal distribution at the 5 % level" in r.verdict
    r = describe_errors(g.standard_t(3, 2000) * 0.05, rng=g, n_boot=200)
    assert not r.normal and "not normal: heavy tails (excess kurtosis" in r.verdict
    assert r.heavy_tailed
    r = describe_errors(g.exponential(0.1, 2000) - 0.1, rng=g, n_boot=200)
    assert "not normal: skewed" in r.verdict and r.skewed


def test_shapiro_subsamples_large_samples_deterministically():
    x = as_generator(10).standard_normal(6000)
    a = describe_errors(x, rng=5, n_boot=100)
    b = describe_errors(x, rng=5, n_boot=100)
    assert a.test("shapiro_wilk").n_used == 5000
    assert a.test("shapiro_wilk").p_value == b.test("shapiro_wilk").p_value
    assert a.mean_ci_boot == b.mean_ci_boot
    assert any("subsample of 5000 of 6000" in w for w in a.warnings)
    with pytest.raises(ConfigError, match="rng"):
        shapiro_wilk(x)


def test_too_few_samples_say_how_many():
    with pytest.raises(DataError, match="at least 8 samples, got 5; collect 3 more"):
        describe_errors([0.1, 0.2, 0.15, 0.3, 0.2], rng=1)
    with pytest.raises(DataError, match="Shapiro-Wilk test needs at least 3"):
        shapiro_wilk([0.1, 0.2])
    r = describe_errors(as_generator(1).standard_normal(12), rng=1, n_boot=100)
    assert any(">= 20" in w for w in r.warnings)
    assert any("kurtosis z-score" in w for w in r.warnings)


def test_constant_nan_and_non_numeric_inputs():
    with pytest.raises(DataError, match=r"all 30 errors equal 0\.5"):
        describe_errors(np.full(30, 0.5), rng=1)
    x = np.arange(30.0)
    x[17] = np.nan
    with pytest.raises(DataError, match="index 17"):
        describe_errors(x, rng=1)
    df = pd.DataFrame({"range_m": np.linspace(0, 1, 30), "anchor": ["A1"] * 30})
    with pytest.raises(DataError, match="anchor: expected numeric"):
        describe_table(df, rng=1, n_boot=100)
    with pytest.raises(DataError, match="range_m"):
        describe_errors(pd.Series(["0.1", "x"] * 10, name="range_m"), rng=1)
    with pytest.raises(ConfigError, match="rng"):
        describe_errors(x[:10], rng=None)  # type: ignore[arg-type]


def test_mixed_units_hints():
    g = as_generator(2)
    df = pd.DataFrame({"range_mm": g.normal(40.0, 30.0, 50), "bias_m": g.normal(0, 0.03, 50)})
    out = describe_table(df, rng=1, n_boot=100)
    assert all(any("mixes length units" in w for w in r.warnings) for r in out.values())
    r = describe_errors(df["range_mm"], rng=1, n_boot=100, unit="m")
    assert any("column name says 'mm'" in w for w in r.warnings)
    assert any("for metres" in w for w in r.warnings)  # values > 100 declared as metres
    r = describe_errors(g.normal(0, 0.05, 50), rng=1, n_boot=100, unit="m", name="uwb_m")
    assert r.warnings == ()


def test_mardia_matches_brute_force_and_rates():
    X = as_generator(3).multivariate_normal([0, 0, 1], np.diag([1, 2, 3]), 60)
    t1, t2 = mardia(X)
    Z = X - X.mean(0)
    D = Z @ np.linalg.inv(Z.T @ Z / 60) @ Z.T
    assert t1.critical_values["b1"] == pytest.approx(np.sum(D**3) / 60**2)
    assert t2.critical_values["b2"] == pytest.approx(np.mean(np.diag(D) ** 2))

    reps, rej, rej_t = 200, 0, 0
    for g in spawn(31, reps):
        E = g.multivariate_normal([0.0, 0.1], [[1.0, 0.3], [0.3, 2.0]], 200)
        rej += describe_errors_nd(E, rng=g, n_boot=20).normal is False
        T = g.standard_t(3, (200, 2))
        rej_t += describe_errors_nd(T, rng=g, n_boot=20).normal is False
    lo, hi = _binom_bounds(0.05, reps)
    assert lo <= rej / reps <= hi + 0.02  # asymptotic tests: slight excess allowed
    assert rej_t / reps >= 0.9


def test_describe_errors_nd_estimates():
    g = as_generator(4)
    C = np.array([[0.04, 0.01], [0.01, 0.09]])
    E = g.multivariate_normal([0.05, 0.0], C, 2000)
    r = describe_errors_nd(E, rng=g, n_boot=200, names=["x", "y"], unit="m")
    np.testing.assert_allclose(r.cov, np.cov(E, rowvar=False))
    assert r.mean_ci_t[0, 0] <= 0.05 <= r.mean_ci_t[0, 1]
    assert r.mean_ci_boot[1, 0] <= 0.0 <= r.mean_ci_boot[1, 1]
    assert np.all((r.cov_ci_boot[..., 0] <= C) & (r.cov_ci_boot[..., 1] >= C))
    assert r.biased and "Hotelling" in r.verdict
    with pytest.raises(DataError, match="collinear"):
        describe_errors_nd(np.column_stack([E[:, 0], 2 * E[:, 0]]), rng=1, n_boot=20)
    with pytest.raises(DataError, match="at least 8 rows"):
        describe_errors_nd(E[:5], rng=1)
