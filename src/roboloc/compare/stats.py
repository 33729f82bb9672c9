"""Statistics of a campaign: bootstrap intervals over seeds, paired tests, Holm's correction.

* :func:`bootstrap_ci` -- the percentile or BCa bootstrap interval of a statistic (mean by
  default) of the per-seed values, resampled with an explicit :class:`numpy.random.Generator`.
* :func:`holm` -- Holm's step-down adjusted p-values (controls the family-wise error rate
  at ``alpha`` for any dependence between the tests).
* :func:`summarize` -- per configuration: n, failures and per metric mean, median and the
  bootstrap CI of the mean.
* :func:`paired_comparisons` -- every pair of configurations that differ in exactly one of
  the compare axes, on the replicates both finished: the mean paired difference with its
  paired-bootstrap CI and the Wilcoxon signed-rank test (:func:`scipy.stats.wilcoxon`,
  two-sided), Holm-adjusted over all the campaign's comparisons of one metric.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike

from roboloc.compare.campaign import AXES, METRIC_DIRECTION, derive_seed
from roboloc.errors import ConfigError

__all__ = [
    "CI_METHODS",
    "bootstrap_ci",
    "holm",
    "min_wilcoxon_p",
    "paired_comparisons",
    "summarize",
]


CI_METHODS = ("percentile", "bca")
"""Valid ``ci_method`` values of :func:`bootstrap_ci` (and ``[statistics] ci_method``)."""


def bootstrap_ci(
    values: ArrayLike,
    rng: np.random.Generator,
    *,
    n_boot: int = 2000,
    confidence: float = 0.95,
    statistic: Callable[..., Any] = np.mean,
    method: str = "percentile",
) -> tuple[float, float]:
    """Bootstrap interval of ``statistic`` of ``values``: percentile or BCa.

    Parameters
    ----------
    values : array_like, shape (n,)
        One value per seed; non-finite values are dropped.
    rng : numpy.random.Generator
        The resampling generator (explicit: the interval is reproducible). The resamples are
        ``rng.integers(0, n, size=(n_boot, n))``, the draw :func:`scipy.stats.bootstrap`
        makes from the same generator.
    n_boot : int
        Resamples.
    confidence : float
        Coverage of the interval, e.g. 0.95.
    statistic : callable
        ``statistic(samples, axis=1)`` of an (n_boot, n) array; ``np.mean`` or
        ``np.median``.
    method : {"percentile", "bca"}
        ``"percentile"``: the (1 - c) / 2 and (1 + c) / 2 quantiles of the bootstrap
        distribution. ``"bca"``: Efron's bias-corrected and accelerated interval (Efron 1987;
        Efron & Tibshirani 1993, ch. 14): the quantiles at
        ``Phi(z0 + (z0 + z_q) / (1 - a (z0 + z_q)))`` for ``z_q`` the normal quantiles of the
        percentile levels, with the bias correction ``z0 = Phi^-1(share of resampled
        statistics below the estimate, ties counted half)`` and the acceleration ``a`` from
        the jackknife, ``a = sum(d^3) / (6 (sum(d^2))^1.5)``, ``d_i = mean_j(theta_(j)) -
        theta_(i)``. Second-order accurate where the percentile interval is first-order: it
        corrects the skew of a mean of few, skewed per-seed values (RMSE, runtime).

    Returns
    -------
    (lo, hi) : floats
        NaN with fewer than 2 finite values; ``(v, v)`` when every value is ``v``.

    Raises
    ------
    ConfigError
        ``rng`` not a Generator, ``confidence`` outside (0, 1), an unknown ``method``.
    """
    x = np.asarray(values, dtype=np.float64).ravel()
    x = x[np.isfinite(x)]
    if not isinstance(rng, np.random.Generator):
        raise ConfigError(f"rng: expected a numpy Generator, got {type(rng).__name__}")
    if not 0.0 < confidence < 1.0:
        raise ConfigError(f"confidence: expected a number in (0, 1), got {confidence}")
    if method not in CI_METHODS:
        raise ConfigError(f"ci_method: unknown {method!r}; valid: {', '.join(CI_METHODS)}")
    if x.size < 2:
        return float("nan"), float("nan")
    idx = rng.integers(0, x.size, size=(int(n_boot), x.size))
    stats = np.asarray(statistic(x[idx], axis=1), dtype=np.float64)
    a = (1.0 - confidence) / 2.0
    levels = np.array([a, 1.0 - a])
    if method == "bca":
        if np.all(x == x[0]):
            return float(x[0]), float(x[0])
        levels = _bca_levels(x, stats, levels, statistic)
        if not np.all(np.isfinite(levels)):
            return float("nan"), float("nan")
    lo, hi = np.quantile(stats, levels)
    return float(lo), float(hi)


def _bca_levels(
    x: np.ndarray, stats: np.ndarray, levels: np.ndarray, statistic: Callable[..., Any]
) -> np.ndarray:
    """The BCa-adjusted quantile levels of ``levels`` (see :func:`bootstrap_ci`)."""
    from scipy.special import ndtr, ndtri

    theta = float(np.asarray(statistic(x[None, :], axis=1), dtype=np.float64)[0])
    share = (np.sum(stats < theta) + np.sum(stats <= theta)) / (2.0 * stats.size)
    z0 = float(ndtri(share))
    n = x.size
    leave_one_out = np.broadcast_to(x, (n, n))[~np.eye(n, dtype=bool)].reshape(n, n - 1)
    jack = np.asarray(statistic(leave_one_out, axis=1), dtype=np.float64)
    d = jack.mean() - jack
    den = 6.0 * float(np.sum(d**2)) ** 1.5
    acc = float(np.sum(d**3)) / den if den > 0.0 else 0.0
    zq = ndtri(levels)
    return np.asarray(ndtr(z0 + (z0 + zq) / (1.0 - acc * (z0 + zq))), dtype=np.float64)


def holm(p_values: ArrayLike) -> np.ndarray:
    """Holm's step-down adjusted p-values, in the input order.

    With the p-values sorted ``p_(1) <= ... <= p_(m)``, the adjusted value of the i-th
    (1-based) is ``max_{j <= i} min(1, (m - j + 1) p_(j))``; a hypothesis is rejected at
    family-wise level ``alpha`` when its adjusted p-value is <= ``alpha``. NaN entries are
    left NaN and not counted in ``m``.
    """
    p = np.asarray(p_values, dtype=np.float64).ravel()
    out = np.full(p.shape, np.nan)
    ok = np.flatnonzero(np.isfinite(p))
    m = ok.size
    if m == 0:
        return out
    order = ok[np.argsort(p[ok], kind="stable")]
    scaled = np.minimum(1.0, (m - np.arange(m)) * p[order])
    out[order] = np.maximum.accumulate(scaled)
    return out


def _rng(seed: int, *coords: Any) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(derive_seed(seed, "bootstrap", *coords)))


def summarize(
    runs: pd.DataFrame,
    metrics: Sequence[str],
    *,
    seed: int = 0,
    n_boot: int = 2000,
    confidence: float = 0.95,
    ci_method: str = "percentile",
) -> pd.DataFrame:
    """Per configuration (rows sorted by the axes): ``n_runs``, ``n_ok``, ``n_failed`` and,
    for each metric, ``<m>_n`` (finite values), ``<m>_mean``, ``<m>_median``,
    ``<m>_ci_lo`` / ``<m>_ci_hi`` (bootstrap CI of the mean over the seeds, ``ci_method``
    of :func:`bootstrap_ci`).

    Each configuration's bootstrap draws from a generator seeded by the campaign seed and
    the configuration's label, so the summary does not depend on the order of the rows.
    """
    out = []
    for label, g in runs.groupby("configuration", sort=True):
        g = g.sort_values("replicate", kind="stable")  # resampling order: by seed, not by row
        ok = g[g["status"] == "ok"]
        rec: dict[str, Any] = {k: g[k].iloc[0] for k in AXES}
        rec["configuration"] = label
        rec.update(n_runs=len(g), n_ok=len(ok), n_failed=int((g["status"] != "ok").sum()))
        for m in metrics:
            v = np.asarray(ok[m], dtype=np.float64) if m in ok else np.array([])
            v = v[np.isfinite(v)]
            lo, hi = bootstrap_ci(
                v, _rng(seed, label, m), n_boot=n_boot, confidence=confidence, method=ci_method
            )
            rec[f"{m}_n"] = int(v.size)
            rec[f"{m}_mean"] = float(np.mean(v)) if v.size else float("nan")
            rec[f"{m}_median"] = float(np.median(v)) if v.size else float("nan")
            rec[f"{m}_ci_lo"] = lo
            rec[f"{m}_ci_hi"] = hi
        out.append(rec)
    df = pd.DataFrame(out)
    if len(df):
        df = df.sort_values(list(AXES), kind="stable").reset_index(drop=True)
    return df


def min_wilcoxon_p(n: int) -> float:
    """The smallest two-sided p-value of the exact Wilcoxon signed-rank test with ``n``
    non-zero paired differences: ``2 / 2**n`` (all differences of one sign); 1 for n = 0.

    With ``m`` comparisons Holm can reject only if ``m * min_wilcoxon_p(n) <= alpha``:
    5 seeds (0.0625) never reach 0.05; 10 seeds (0.00195) allow at most 25 comparisons.
    """
    return 1.0 if n <= 0 else min(1.0, 2.0 / 2.0**n)


def _wilcoxon(d: np.ndarray) -> tuple[float, float]:
    from scipy.stats import wilcoxon

    if d.size == 0:
        return float("nan"), float("nan")
    if np.all(d == 0.0):
        return 0.0, 1.0
    res = wilcoxon(d, alternative="two-sided", zero_method="wilcox")
    return float(res.statistic), float(res.pvalue)


def paired_comparisons(
    runs: pd.DataFrame,
    metrics: Sequence[str],
    axes: Sequence[str],
    *,
    seed: int = 0,
    n_boot: int = 2000,
    confidence: float = 0.95,
    alpha: float = 0.05,
    ci_method: str = "percentile",
) -> pd.DataFrame:
    """Paired tests between configurations that differ in exactly one of ``axes``.

    For each pair (a, b) and metric: the replicates where both runs are ``ok`` with a
    finite value, the differences ``d = b - a`` (same seed, hence the same simulated log
    for a filter or sensor comparison), their mean with a paired-bootstrap CI, the
    two-sided Wilcoxon signed-rank test, and Holm's adjusted p-value over every comparison
    of the metric. ``significant`` is ``p_holm <= alpha``; ``better`` names the better
    configuration of a significant difference when the metric has a direction
    (:data:`~roboloc.compare.campaign.METRIC_DIRECTION`), else "".

    Columns: metric, axis, a, b, value_a, value_b (axis values), n, mean_a, mean_b,
    mean_diff, diff_ci_lo, diff_ci_hi, median_diff, statistic, p_value, p_holm,
    significant, better, min_p_attainable (:func:`min_wilcoxon_p` of n: with few seeds and
    many comparisons no difference can reach Holm's threshold, whatever the data).
    """
    cols = [
        "metric", "axis", "a", "b", "value_a", "value_b", "n", "mean_a", "mean_b",
        "mean_diff", "diff_ci_lo", "diff_ci_hi", "median_diff", "statistic", "p_value",
        "p_holm", "significant", "better", "min_p_attainable",
    ]  # fmt: skip
    ok = runs[runs["status"] == "ok"]
    confs = runs.drop_duplicates("configuration")[["configuration", *AXES]]
    confs = confs.sort_values(list(AXES), kind="stable")
    recs: list[dict[str, Any]] = []
    for metric in metrics:
        table = ok.pivot_table(
            index="configuration", columns="replicate", values=metric, aggfunc="first"
        )
        first = len(recs)
        for axis in axes:
            others = [a for a in AXES if a != axis]
            for _, grp in confs.groupby(others, sort=True):
                labels = list(grp["configuration"])
                values = list(grp[axis])
                for (la, va), (lb, vb) in itertools.combinations(
                    zip(labels, values, strict=True), 2
                ):
                    if la not in table.index or lb not in table.index:
                        xa = xb = np.array([])
                    else:
                        xa = table.loc[la].to_numpy(dtype=np.float64)
                        xb = table.loc[lb].to_numpy(dtype=np.float64)
                        keep = np.isfinite(xa) & np.isfinite(xb)
                        xa, xb = xa[keep], xb[keep]
                    d = xb - xa
                    stat, p = _wilcoxon(d)
                    lo, hi = bootstrap_ci(
                        d, _rng(seed, "paired", metric, la, lb), n_boot=n_boot,
                        confidence=confidence, method=ci_method,
                    )  # fmt: skip
                    recs.append(
                        {
                            "metric": metric,
                            "axis": axis,
                            "a": la,
                            "b": lb,
                            "value_a": str(va),
                            "value_b": str(vb),
                            "n": int(d.size),
                            "mean_a": float(np.mean(xa)) if d.size else math.nan,
                            "mean_b": float(np.mean(xb)) if d.size else math.nan,
                            "mean_diff": float(np.mean(d)) if d.size else math.nan,
                            "diff_ci_lo": lo,
                            "diff_ci_hi": hi,
                            "median_diff": float(np.median(d)) if d.size else math.nan,
                            "statistic": stat,
                            "p_value": p,
                            "min_p_attainable": min_wilcoxon_p(int(d.size)),
                        }
                    )
        block = recs[first:]
        adj = holm([r["p_value"] for r in block])
        sign = METRIC_DIRECTION.get(metric, 0)
        for r, pa in zip(block, adj, strict=True):
            r["p_holm"] = float(pa)
            r["significant"] = bool(np.isfinite(pa) and pa <= alpha)
            better = ""
            if r["significant"] and sign != 0 and np.isfinite(r["mean_diff"]):
                b_better = (r["mean_diff"] < 0) if sign < 0 else (r["mean_diff"] > 0)
                better = r["b"] if b_better else r["a"]
            r["better"] = better
    return pd.DataFrame(recs, columns=cols)
