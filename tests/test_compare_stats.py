"""Statistics of roboloc compare against independent answers.

* the percentile bootstrap CI of the mean covers the true mean of a known distribution at
  about its nominal rate (binomial bounds over many repetitions);
* Holm's adjusted p-values give exactly the rejections of the step-down procedure written
  out as a loop (the oracle; statsmodels is not installed);
* the paired Wilcoxon p-value equals the exact sign-flip permutation distribution of the
  signed-rank statistic enumerated by brute force;
* the summary does not depend on the order of the rows and matches numpy's mean / median.
"""

from __future__ import annotations

import itertools

import numpy as np
import pandas as pd
import pytest
from scipy.stats import binom

from roboloc.compare import bootstrap_ci, derive_seed, holm, paired_comparisons, summarize
from roboloc.errors import ConfigError


def test_bootstrap_ci_coverage_on_a_known_distribution() -> None:
    # exponential(1): skewed, true mean 1; n = 40 per sample, 400 repetitions
    rng = np.random.default_rng(11)
    reps, n = 400, 40
    hits = 0
    for _ in range(reps):
        x = rng.exponential(1.0, n)
        lo, hi = bootstrap_ci(x, rng, n_boot=1000, confidence=0.90)
        hits += lo <= 1.0 <= hi
    # the percentile bootstrap of the mean under-covers slightly for skewed data at small n
    # (coverage ~0.87 for 90 %); accept [0.83, 0.93], far outside the binomial noise of
    # 400 repetitions around either 0.87 or 0.90 (sd ~0.016)
    # and the two-sided binomial tail at the nominal 0.90 is not absurdly small
    assert min(binom.cdf(hits, reps, 0.90), binom.sf(hits - 1, reps, 0.90)) > 1e-6
    assert 0.83 * reps <= hits <= 0.93 * reps


def test_bootstrap_ci_is_reproducible_and_brackets_the_mean() -> None:
    x = np.arange(20.0)
    a = bootstrap_ci(x, np.random.default_rng(3))
    b = bootstrap_ci(x, np.random.default_rng(3))
    assert a == b
    assert a[0] < x.mean() < a[1]
    assert np.isnan(bootstrap_ci([1.0], np.random.default_rng(0))[0])
    with pytest.raises(ConfigError, match="rng"):
        bootstrap_ci(x, 3)  # type: ignore[arg-type]


def _holm_oracle_reject(p: np.ndarray, alpha: float) -> np.ndarray:
    """Holm (1979) as the step-down loop: reject H_(1), H_(2), ... while
    p_(i) <= alpha / (m - i + 1), stop at the first that is not."""
    m = p.size
    order = sorted(range(m), key=lambda i: p[i])
    reject = np.zeros(m, dtype=bool)
    for k, i in enumerate(order):
        if p[i] <= alpha / (m - k):
            reject[i] = True
        else:
            break
    return reject


def test_holm_matches_the_step_down_procedure() -> None:
    rng = np.random.default_rng(5)
    for _ in range(300):
        m = int(rng.integers(1, 12))
        # mix of tiny and uniform p-values, with ties
        p = np.where(rng.random(m) < 0.4, rng.random(m) * 0.02, rng.random(m))
        if m > 2:
            p[1] = p[0]
        adj = holm(p)
        assert np.all(adj >= p - 1e-15) and np.all(adj <= 1.0)
        for alpha in (0.01, 0.05, 0.1, 0.3):
            np.testing.assert_array_equal(adj <= alpha, _holm_oracle_reject(p, alpha))


def test_holm_known_values_and_nan() -> None:
    # m = 3: 3 * 0.01, max(0.03, 2 * 0.02), max(0.04, 1 * 0.5)
    np.testing.assert_allclose(holm([0.02, 0.5, 0.01]), [0.04, 0.5, 0.03])
    out = holm([0.01, np.nan, 0.04])
    assert np.isnan(out[1])
    np.testing.assert_allclose(out[[0, 2]], [0.02, 0.04])


def _exact_signed_rank_p(d: np.ndarray) -> float:
    """Two-sided exact p-value of the signed-rank statistic by enumerating all 2^n sign
    flips (no zeros, no ties)."""
    ranks = np.argsort(np.argsort(np.abs(d))) + 1.0
    t_obs = ranks[d > 0].sum()
    total = ranks.sum()
    dist = []
    for signs in itertools.product((0, 1), repeat=d.size):
        dist.append(ranks[np.array(signs, dtype=bool)].sum())
    dist_a = np.array(dist)
    dev = abs(t_obs - total / 2.0)
    return float(np.mean(np.abs(dist_a - total / 2.0) >= dev - 1e-12))


def _runs_frame(values: dict[str, np.ndarray], axis_values: dict[str, str]) -> pd.DataFrame:
    rows = []
    for label, vals in values.items():
        for r, v in enumerate(vals):
            rows.append(
                {
                    "configuration": label,
                    "scenario": "s",
                    "filter": axis_values[label],
                    "sensors": "uwb_range",
                    "dims": 2,
                    "speed": 1.0,
                    "replicate": r,
                    "status": "ok",
                    "rmse_m": v,
                }
            )
    return pd.DataFrame(rows)


def test_paired_wilcoxon_equals_the_exact_permutation_test() -> None:
    rng = np.random.default_rng(8)
    a = rng.normal(1.0, 0.1, 9)
    b = a + rng.normal(0.04, 0.05, 9)
    c = a + rng.normal(0.0, 0.05, 9)
    runs = _runs_frame(
        {"s/ekf": a, "s/pf": b, "s/ukf": c}, {"s/ekf": "ekf", "s/pf": "pf", "s/ukf": "ukf"}
    )
    cmp = paired_comparisons(runs, ["rmse_m"], ["filter"], n_boot=500)
    assert len(cmp) == 3  # ekf-pf, ekf-ukf, pf-ukf
    pairs = {("s/ekf", "s/pf"): b - a, ("s/ekf", "s/ukf"): c - a, ("s/pf", "s/ukf"): c - b}
    for _, row in cmp.iterrows():
        d = pairs[(row["a"], row["b"])]
        assert row["n"] == 9
        np.testing.assert_allclose(row["p_value"], _exact_signed_rank_p(d), rtol=1e-9)
        np.testing.assert_allclose(row["mean_diff"], d.mean())
    np.testing.assert_allclose(cmp["p_holm"], holm(cmp["p_value"]))
    # a significant difference names the better (lower-RMSE) configuration
    for _, row in cmp[cmp["significant"]].iterrows():
        assert row["better"] == (row["a"] if row["mean_diff"] > 0 else row["b"])


def test_paired_comparison_uses_only_seeds_both_finished() -> None:
    a = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    b = a + 0.5
    runs = _runs_frame({"s/ekf": a, "s/ukf": b}, {"s/ekf": "ekf", "s/ukf": "ukf"})
    runs.loc[(runs["configuration"] == "s/ukf") & (runs["replicate"] == 2), "status"] = "failed"
    cmp = paired_comparisons(runs, ["rmse_m"], ["filter"], n_boot=200)
    assert cmp["n"].iloc[0] == 4
    np.testing.assert_allclose(cmp["mean_diff"].iloc[0], 0.5)


def test_summary_matches_numpy_and_ignores_row_order() -> None:
    rng = np.random.default_rng(2)
    vals = {"s/ekf": rng.random(7), "s/pf": rng.random(7)}
    runs = _runs_frame(vals, {"s/ekf": "ekf", "s/pf": "pf"})
    s1 = summarize(runs, ["rmse_m"], seed=4, n_boot=500)
    s2 = summarize(runs.sample(frac=1.0, random_state=1), ["rmse_m"], seed=4, n_boot=500)
    pd.testing.assert_frame_equal(s1, s2)
    for _, row in s1.iterrows():
        v = vals[row["configuration"]]
        np.testing.assert_allclose(row["rmse_m_mean"], v.mean())
        np.testing.assert_allclose(row["rmse_m_median"], np.median(v))
        assert row["rmse_m_ci_lo"] < v.mean() < row["rmse_m_ci_hi"]


def test_derived_seed_is_the_documented_hash() -> None:
    # the oracle: SHA-256 of the JSON coordinates into a SeedSequence with the campaign seed
    # (no Python hash(), which is salted per process)
    import hashlib
    import json

    coords = ["log", "paper_lab", 2, 1.0, 3]
    digest = hashlib.sha256(json.dumps(coords, separators=(",", ":")).encode()).digest()
    words = [int.from_bytes(digest[i : i + 4], "little") for i in range(0, 32, 4)]
    state = np.random.SeedSequence([7, *words]).generate_state(1, dtype=np.uint64)[0]
    assert derive_seed(7, *coords) == int(state >> np.uint64(1))
    assert derive_seed(7, "log", "paper_lab", 2, 1.0, 3) != derive_seed(
        7, "log", "paper_lab", 2, 1.0, 4
    )
    assert 0 <= derive_seed(0, "x") < 2**63


def test_min_wilcoxon_p_is_the_smallest_exact_p_value() -> None:
    from roboloc.compare import min_wilcoxon_p

    for n in (1, 4, 5, 8):
        d = np.arange(1.0, n + 1.0)  # every difference positive: the most extreme case
        assert min_wilcoxon_p(n) == pytest.approx(_exact_signed_rank_p(d))
    assert min_wilcoxon_p(0) == 1.0


@pytest.mark.parametrize("statistic", [np.mean, np.median])
@pytest.mark.parametrize("n", [8, 30])
def test_bca_equals_scipy_on_the_same_resamples(statistic, n: int) -> None:
    """BCa (and percentile) intervals equal scipy.stats.bootstrap's from a generator with the
    same seed: both draw rng.integers(0, n, (n_boot, n)), so the resamples are the same."""
    from scipy.stats import bootstrap

    x = np.random.default_rng(n).lognormal(0.0, 1.0, n)  # skewed: BCa differs from percentile
    for method, sp in (("bca", "BCa"), ("percentile", "percentile")):
        ours = bootstrap_ci(
            x, np.random.default_rng(5), n_boot=2000, confidence=0.9, statistic=statistic,
            method=method,
        )  # fmt: skip
        ref = bootstrap(
            (x,), statistic, n_resamples=2000, confidence_level=0.9, method=sp,
            rng=np.random.default_rng(5), vectorized=True,
        ).confidence_interval  # fmt: skip
        np.testing.assert_allclose(ours, (ref.low, ref.high), rtol=1e-12, atol=0.0)
    bca = bootstrap_ci(x, np.random.default_rng(5), n_boot=2000, statistic=statistic, method="bca")
    pct = bootstrap_ci(x, np.random.default_rng(5), n_boot=2000, statistic=statistic)
    if statistic is np.mean:  # (a median's bootstrap distribution is discrete: may coincide)
        assert bca != pct


def test_bca_agrees_with_scipy_within_monte_carlo_error_on_other_resamples() -> None:
    """With independent resamples the two intervals differ only by resampling noise: the
    endpoints' spread over repeated draws bounds the difference (4 sd)."""
    from scipy.stats import bootstrap

    x = np.random.default_rng(1).exponential(1.0, 25)
    ours = np.array(
        [
            bootstrap_ci(x, np.random.default_rng(100 + i), n_boot=1000, method="bca")
            for i in range(30)
        ]
    )
    ref = bootstrap(
        (x,), np.mean, n_resamples=1000, method="BCa", rng=np.random.default_rng(7)
    ).confidence_interval
    sd = ours.std(axis=0, ddof=1)
    assert np.all(np.abs(ours.mean(axis=0) - (ref.low, ref.high)) <= 4.0 * sd * np.sqrt(1 + 1 / 30))


def test_bca_degenerate_and_bad_method() -> None:
    assert bootstrap_ci([2.0] * 6, np.random.default_rng(0), method="bca") == (2.0, 2.0)
    assert np.isnan(bootstrap_ci([1.0], np.random.default_rng(0), method="bca")[0])
    with pytest.raises(ConfigError, match="ci_method: unknown 'bc'; valid: percentile, bca"):
        bootstrap_ci([1.0, 2.0], np.random.default_rng(0), method="bc")


def test_summary_and_comparisons_take_the_ci_method() -> None:
    rng = np.random.default_rng(2)
    rows = []
    for conf, f in (("ekf", "ekf"), ("ukf", "ukf")):
        for r in range(12):
            rows.append(
                {"configuration": conf, "scenario": "s", "filter": f, "sensors": "uwb_range",
                 "dims": 2, "speed": 1.0, "replicate": r, "status": "ok",
                 "rmse_m": float(rng.lognormal(0.0, 1.0))}
            )  # fmt: skip
    runs = pd.DataFrame(rows)
    pct = summarize(runs, ["rmse_m"], seed=3, n_boot=500)
    bca = summarize(runs, ["rmse_m"], seed=3, n_boot=500, ci_method="bca")
    for i, conf in enumerate(pct["configuration"]):
        v = runs[runs["configuration"] == conf]["rmse_m"].to_numpy()
        from roboloc.compare.stats import _rng

        want = bootstrap_ci(v, _rng(3, conf, "rmse_m"), n_boot=500, method="bca")
        assert (bca["rmse_m_ci_lo"][i], bca["rmse_m_ci_hi"][i]) == want
        assert bca["rmse_m_mean"][i] == pct["rmse_m_mean"][i]
    cmp_bca = paired_comparisons(runs, ["rmse_m"], ["filter"], n_boot=500, ci_method="bca")
    cmp_pct = paired_comparisons(runs, ["rmse_m"], ["filter"], n_boot=500)
    assert cmp_bca["p_value"].tolist() == cmp_pct["p_value"].tolist()
    assert cmp_bca["diff_ci_lo"].tolist() != cmp_pct["diff_ci_lo"].tolist()
