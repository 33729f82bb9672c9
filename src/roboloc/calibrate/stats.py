"""Descriptive statistics and normality tests of calibration errors (paper Section V).

The paper's central point is that whether localization works depends on the model parameters
and on how well the statistics behind them were established: the process error ``e_r`` and
the measurement errors ``e_m`` of Table I are measured against a reference system (Section II,
first assumption; Section V, a laser distance meter), and Sections II / IV assume they are
independent, zero-mean and normal. This module turns a sample of such errors (measured minus
reference, in the sensor's units) into an :class:`ErrorStatistics` record: the bias with a
t-based and a bootstrap confidence interval, the standard deviation with a chi-square and a
bootstrap interval, shape statistics, quantiles, three normality tests (Shapiro-Wilk,
Anderson-Darling, D'Agostino K^2) and a plain-words verdict. Every caveat (small sample,
subsampling, suspicious units) is listed in ``warnings``; nothing is defaulted silently.
:func:`describe_errors_nd` does the same for vector errors (mean vector, covariance, Mardia's
multivariate skewness and kurtosis tests).

Bootstrap intervals are **BCa** (bias-corrected and accelerated, Efron 1987) with the
acceleration from the jackknife; the resamples come from the ``rng`` passed in.
"""

from __future__ import annotations

import math
import re
import warnings as _warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import special

from roboloc.core.lazy import lazy_module
from roboloc.errors import ConfigError, DataError
from roboloc.rng import SeedLike, as_generator

stats = lazy_module("scipy.stats")  # 0.55 s to import: on first use

__all__ = [
    "MIN_RELIABLE",
    "MIN_SAMPLES",
    "ErrorStatistics",
    "ErrorStatisticsND",
    "Interval",
    "NormalityTest",
    "anderson_darling",
    "as_error_sample",
    "bca_interval",
    "dagostino_k2",
    "describe_errors",
    "describe_errors_nd",
    "describe_table",
    "mardia",
    "shapiro_wilk",
]

Array = NDArray[np.float64]

#: Minimum sample sizes of the individual tests (D'Agostino's skewness test needs 8).
MIN_SAMPLES = {"shapiro_wilk": 3, "anderson_darling": 8, "dagostino_k2": 8, "describe": 8}
#: Below this many samples the verdict is flagged as unreliable in ``warnings``.
MIN_RELIABLE = 20
#: Shapiro-Wilk p-values are accurate up to this n; larger samples are subsampled.
SHAPIRO_MAX_N = 5000

_QUANTILES = (0.01, 0.05, 0.25, 0.5, 0.75, 0.95, 0.99)
_METRE_UNITS = {"m", "metre", "meter", "metres", "meters"}
_UNIT_SUFFIX = re.compile(r"_(mm|cm|m|km|rad|deg|mrad|s|ms|us|ns)$", re.IGNORECASE)


# --------------------------------------------------------------------------------------------
# containers
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Interval:
    """A two-sided confidence interval ``[low, high]`` and how it was computed."""

    low: float
    high: float
    confidence: float
    method: str

    def contains(self, value: float) -> bool:
        """True if ``low <= value <= high``."""
        return self.low <= value <= self.high

    def as_tuple(self) -> tuple[float, float]:
        """``(low, high)``."""
        return (self.low, self.high)


@dataclass(frozen=True)
class NormalityTest:
    """Result of one normality test.

    Attributes
    ----------
    name : str
        ``"shapiro_wilk"``, ``"anderson_darling"``, ``"dagostino_k2"``, ``"mardia_skewness"``
        or ``"mardia_kurtosis"``.
    statistic : float
        The test statistic (W, A^2, K^2, ...).
    p_value : float
        The p-value (for Anderson-Darling the D'Agostino-Stephens approximation).
    alpha : float
        Level used for ``reject``.
    reject : bool
        ``p_value < alpha``.
    critical_values : dict of str to float
        Critical values by level (``"5%"``), where the test has tabulated ones.
    n_used : int
        Samples entering the test (Shapiro-Wilk subsamples above 5000).
    note : str
        Caveats (subsampling, small n), empty if none.
    """

    name: str
    statistic: float
    p_value: float
    alpha: float
    reject: bool
    critical_values: dict[str, float] = field(default_factory=dict)
    n_used: int = 0
    note: str = ""


@dataclass(frozen=True)
class ErrorStatistics:
    """Calibrated statistics of a scalar error sample (paper Section V, Table I errors).

    Attributes
    ----------
    name : str
        Sensor / column name (``"uwb_range"``, ``"range_m"``) or ``"errors"``.
    unit : str
        Unit of the errors (``"m"``, ``"rad"``), ``""`` when unknown.
    n : int
        Sample size.
    mean : float
        Sample mean, the bias estimate (units).
    mean_ci_t, mean_ci_boot : Interval
        Student-t interval ``mean +- t_{n-1} s / sqrt(n)`` and the BCa bootstrap interval.
    std : float
        Sample standard deviation (ddof = 1), the sigma estimate (units).
    std_ci_chi2, std_ci_boot : Interval
        ``sqrt((n-1) s^2 / chi2_{n-1})`` interval (exact for normal data) and BCa bootstrap.
    skewness, excess_kurtosis : float
        Bias-corrected sample skewness G1 and excess kurtosis G2 (0 for a normal).
    quantiles : dict of str to float
        Empirical quantiles ``"p01"``, ``"p05"``, ``"p25"``, ``"p50"``, ``"p75"``, ``"p95"``,
        ``"p99"`` (units).
    tests : tuple of NormalityTest
        Shapiro-Wilk, Anderson-Darling, D'Agostino K^2.
    normal : bool
        The verdict's decision: Shapiro-Wilk does not reject at ``alpha`` (the other tests are
        reported; combining them with "any rejects" would inflate the false-rejection rate).
    biased : bool
        The t interval of the mean excludes 0.
    verdict : str
        Plain-words summary, e.g. ``"biased: mean 0.12 m, CI [0.10, 0.14] excludes 0; consistent
        with a normal distribution at the 5 % level"``. A rejected sample is called "skewed"
        when the skewness z-score is significant and the robust Kelly skewness
        ``(q90 + q10 - 2 q50) / (q90 - q10)`` exceeds 0.1 in magnitude; otherwise "heavy tails"
        (excess kurtosis > 0) or "light tails or multimodal".
    warnings : tuple of str
        Every caveat: small sample, subsampling, suspicious units, ...
    confidence, alpha : float
        Interval confidence level and test level.
    bootstrap : str
        ``"BCa, n_boot=2000"``.
    """

    name: str
    unit: str
    n: int
    mean: float
    mean_ci_t: Interval
    mean_ci_boot: Interval
    std: float
    std_ci_chi2: Interval
    std_ci_boot: Interval
    skewness: float
    excess_kurtosis: float
    quantiles: dict[str, float]
    tests: tuple[NormalityTest, ...]
    normal: bool
    biased: bool
    verdict: str
    warnings: tuple[str, ...]
    confidence: float
    alpha: float
    bootstrap: str

    def test(self, name: str) -> NormalityTest:
        """The test called ``name`` (``"shapiro_wilk"``, ...)."""
        for t in self.tests:
            if t.name == name:
                return t
        raise ConfigError(f"name: expected one of {[t.name for t in self.tests]}, got {name!r}")

    @property
    def heavy_tailed(self) -> bool:
        """Not normal and excess kurtosis > 1 (Student-t-like tails)."""
        return (not self.normal) and self.excess_kurtosis > 1.0

    @property
    def skewed(self) -> bool:
        """Not normal and the skewness is the dominant departure (D'Agostino z-scores)."""
        return (not self.normal) and "skewed" in self.verdict


@dataclass(frozen=True)
class ErrorStatisticsND:
    """Calibrated statistics of a vector error sample ``E (n, d)``.

    Attributes
    ----------
    names : tuple of str
        Component names (``d``).
    n, d : int
        Sample size and dimension.
    mean : ndarray (d,)
        Mean vector (bias).
    mean_ci_t : ndarray (d, 2)
        Per-component t intervals of the mean.
    mean_ci_boot : ndarray (d, 2)
        Per-component BCa bootstrap intervals of the mean.
    cov : ndarray (d, d)
        Sample covariance (ddof = 1).
    cov_ci_boot : ndarray (d, d, 2)
        Percentile bootstrap intervals of every covariance entry.
    corr : ndarray (d, d)
        Correlation matrix.
    tests : tuple of NormalityTest
        Mardia's multivariate skewness (chi-square with d(d+1)(d+2)/6 dof) and kurtosis (z)
        tests, each at ``alpha / 2`` (Bonferroni) so that the joint verdict has level alpha.
    normal : bool
        Neither Mardia test rejects.
    biased : bool
        Hotelling's T^2 test rejects a zero mean at level alpha.
    hotelling_p : float
        p-value of Hotelling's T^2 test of mean = 0.
    verdict : str
        Plain-words summary.
    warnings : tuple of str
        Caveats.
    """

    names: tuple[str, ...]
    n: int
    d: int
    mean: Array
    mean_ci_t: Array
    mean_ci_boot: Array
    cov: Array
    cov_ci_boot: Array
    corr: Array
    tests: tuple[NormalityTest, ...]
    normal: bool
    biased: bool
    hotelling_p: float
    verdict: str
    warnings: tuple[str, ...]
    confidence: float
    alpha: float


# --------------------------------------------------------------------------------------------
# input handling
# --------------------------------------------------------------------------------------------


def _unit_hints(name: str, unit: str, x: Array) -> list[str]:
    """Warnings about units: a ``_mm`` column used as metres, metre values > 100."""
    out: list[str] = []
    m = _UNIT_SUFFIX.search(name)
    suffix = m.group(1).lower() if m else ""
    if suffix and unit and suffix != unit.lower() and not (suffix == "m" and unit in _METRE_UNITS):
        out.append(
            f"{name}: the column name says '{suffix}' but unit={unit!r}; check the units "
            "(mixed units make sigma wrong by a factor of 10^k)"
        )
    in_metres = unit.lower() in _METRE_UNITS or (not unit and suffix == "m")
    if in_metres:
        big = float(np.max(np.abs(x)))
        if big > 100.0:
            out.append(
                f"{name}: errors up to {big:.4g} for metres; an indoor range error above 100 m "
                "suggests millimetres or centimetres"
            )
    return out


def as_error_sample(errors: Any, name: str = "errors") -> tuple[Array, str]:
    """Validate a 1-D error sample, returning ``(x (n,), name)``.

    Accepts array-likes, a pandas Series (its ``name`` is used) or a one-column DataFrame.

    Raises
    ------
    DataError
        Non-numeric values (naming the column), NaN / inf (naming the index), not 1-D.
    """
    col = name
    if hasattr(errors, "columns") and hasattr(errors, "iloc"):  # DataFrame
        if len(errors.columns) != 1:
            raise DataError(
                f"{name}: expected a single column, got a table with columns "
                f"{list(errors.columns)}; use describe_table() or pick one column"
            )
        col = str(errors.columns[0])
        errors = errors.iloc[:, 0]
    if hasattr(errors, "dtype") and hasattr(errors, "name") and errors.name is not None:
        col = str(errors.name)
    raw = np.asarray(errors)
    if raw.dtype.kind not in "biuf":
        if raw.dtype.kind == "O":
            try:
                raw = raw.astype(np.float64)
            except (TypeError, ValueError):
                bad = next((v for v in raw.ravel() if not _is_number(v)), None)
                raise DataError(
                    f"{col}: expected numeric errors, got non-numeric value {bad!r} "
                    f"(dtype {np.asarray(errors).dtype})"
                ) from None
        else:
            raise DataError(f"{col}: expected numeric errors, got dtype {raw.dtype}")
    x = np.asarray(raw, dtype=np.float64)
    if x.ndim == 2 and 1 in x.shape:
        x = x.ravel()
    if x.ndim != 1:
        raise DataError(f"{col}: expected a 1-D sample of errors, got shape {x.shape}")
    bad = ~np.isfinite(x)
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise DataError(
            f"{col}: expected finite errors, got {x[i]} at index {i} "
            f"({int(bad.sum())} non-finite of {x.size}); drop or impute them explicitly"
        )
    return x, col


def _is_number(v: Any) -> bool:
    try:
        float(v)
    except (TypeError, ValueError):
        return False
    return True


def _check_n(x: Array, need: int, what: str, col: str) -> None:
    if x.size < need:
        raise DataError(
            f"{col}: {what} needs at least {need} samples, got {x.size}; collect "
            f"{need - x.size} more (>= {MIN_RELIABLE} for a reliable verdict)"
        )


def _check_not_constant(x: Array, col: str) -> None:
    if np.ptp(x) == 0.0:
        raise DataError(
            f"{col}: all {x.size} errors equal {float(x[0])!r}; constant data has no spread, so "
            "sigma and the normality tests are undefined (a quantised sensor or a copy error?)"
        )


def _check_conf(confidence: float, name: str = "confidence") -> float:
    c = float(confidence)
    if not 0.0 < c < 1.0:
        raise ConfigError(f"{name}: expected a level in (0, 1), got {confidence!r}")
    return c


# --------------------------------------------------------------------------------------------
# bootstrap
# --------------------------------------------------------------------------------------------


def _boot_indices(n: int, n_boot: int, rng: np.random.Generator) -> NDArray[np.int64]:
    return rng.integers(0, n, size=(n_boot, n))


def _std_rows(s: Array) -> Array:
    return np.asarray(np.std(s, axis=-1, ddof=1))


def bca_interval(
    theta_hat: float, boot: Array, jack: Array, confidence: float, method_name: str = "BCa"
) -> Interval:
    """BCa bootstrap interval from bootstrap replicates and jackknife values.

    Parameters
    ----------
    theta_hat : float
        The statistic on the full sample.
    boot : ndarray (B,)
        Bootstrap replicates.
    jack : ndarray (n,)
        Leave-one-out (jackknife) values, for the acceleration
        ``a = sum(d^3) / (6 sum(d^2)^1.5)`` with ``d = mean(jack) - jack``.
    confidence : float
        Two-sided level.

    Returns
    -------
    Interval
        Percentiles ``Phi(z0 + (z0 + z_q) / (1 - a (z0 + z_q)))`` of ``boot`` (Efron 1987).
    """
    alpha = 1.0 - confidence
    b = np.asarray(boot, dtype=np.float64)
    prop = (np.sum(b < theta_hat) + 0.5 * np.sum(b == theta_hat)) / b.size
    prop = min(max(prop, 0.5 / b.size), 1.0 - 0.5 / b.size)
    z0 = float(special.ndtri(prop))
    d = np.mean(jack) - np.asarray(jack, dtype=np.float64)
    den = 6.0 * float(np.sum(d**2)) ** 1.5
    a = float(np.sum(d**3)) / den if den > 0.0 else 0.0
    qs = []
    for q in (alpha / 2.0, 1.0 - alpha / 2.0):
        zq = float(special.ndtri(q))
        qs.append(float(special.ndtr(z0 + (z0 + zq) / (1.0 - a * (z0 + zq)))))
    lo, hi = np.quantile(b, qs)
    return Interval(float(lo), float(hi), confidence, method_name)


def _jack_mean_std(x: Array) -> tuple[Array, Array]:
    """Leave-one-out means and standard deviations (closed form, O(n))."""
    n = x.size
    c = x - x.mean()  # centre for numerical stability
    s1, s2 = c.sum(), float(np.sum(c**2))
    m_i = (s1 - c) / (n - 1)
    ss_i = s2 - c**2 - (n - 1) * m_i**2
    sd_i = np.sqrt(np.maximum(ss_i, 0.0) / (n - 2))
    return m_i + x.mean(), sd_i


# --------------------------------------------------------------------------------------------
# normality tests
# --------------------------------------------------------------------------------------------


def shapiro_wilk(
    x: ArrayLike, *, alpha: float = 0.05, rng: SeedLike | None = None, name: str = "errors"
) -> NormalityTest:
    """Shapiro-Wilk test (scipy's AS R94 implementation).

    Needs ``n >= 3``. Above ``n = 5000`` the p-value approximation is not validated, so a
    subsample of 5000 drawn without replacement from ``rng`` is tested (deterministic for a
    seeded ``rng``; ``rng`` is then required) and ``note`` says so.
    """
    a, col = as_error_sample(x, name)
    _check_n(a, MIN_SAMPLES["shapiro_wilk"], "the Shapiro-Wilk test", col)
    _check_not_constant(a, col)
    note = ""
    if a.size > SHAPIRO_MAX_N:
        if rng is None:
            raise ConfigError(
                f"rng: {col} has n={a.size} > {SHAPIRO_MAX_N}; Shapiro-Wilk subsamples "
                "and needs an explicit seed or Generator"
            )
        g = as_generator(rng, name="rng")
        a = a[np.sort(g.choice(a.size, SHAPIRO_MAX_N, replace=False))]
        total = np.asarray(x).size
        note = f"Shapiro-Wilk on a random subsample of {SHAPIRO_MAX_N} of {total} samples"
    w, p = stats.shapiro(a)
    return NormalityTest(
        "shapiro_wilk", float(w), float(p), alpha, bool(p < alpha), {}, a.size, note
    )


_AD_LEVELS = (15.0, 10.0, 5.0, 2.5, 1.0)
_AD_CRIT = (0.561, 0.631, 0.752, 0.873, 1.035)  # D'Agostino & Stephens (1986), for A*^2


def anderson_darling(x: ArrayLike, *, alpha: float = 0.05, name: str = "errors") -> NormalityTest:
    """Anderson-Darling test of normality with estimated mean and variance.

    ``A^2 = -n - (1/n) sum (2i - 1) [ln F(y_i) + ln(1 - F(y_{n+1-i}))]``; the p-value uses
    the D'Agostino & Stephens (1986) approximation on ``A*^2 = A^2 (1 + 0.75/n + 2.25/n^2)``
    and the critical values of A^2 are that table's A*^2 values divided by
    ``1 + 0.75/n + 2.25/n^2``. Needs ``n >= 8``.
    """
    a, col = as_error_sample(x, name)
    _check_n(a, MIN_SAMPLES["anderson_darling"], "the Anderson-Darling test", col)
    _check_not_constant(a, col)
    n = a.size
    y = np.sort((a - a.mean()) / a.std(ddof=1))
    logcdf = special.log_ndtr(y)
    logsf = special.log_ndtr(-y)
    i = np.arange(1, n + 1)
    A2 = float(-n - np.sum((2 * i - 1) * (logcdf + logsf[::-1])) / n)
    As = A2 * (1.0 + 0.75 / n + 2.25 / n**2)
    if As >= 0.6:
        Ac = min(As, 153.0)  # the quadratic turns up beyond its minimum at 153.5; p < 1e-189
        p = math.exp(1.2937 - 5.709 * Ac + 0.0186 * Ac**2)
    elif As >= 0.34:
        p = math.exp(0.9177 - 4.279 * As - 1.38 * As**2)
    elif As >= 0.2:
        p = 1.0 - math.exp(-8.318 + 42.796 * As - 59.938 * As**2)
    else:
        p = 1.0 - math.exp(-13.436 + 101.14 * As - 223.73 * As**2)
    p = min(max(p, 0.0), 1.0)
    crit = {
        f"{lv:g}%": c / (1.0 + 0.75 / n + 2.25 / n**2)
        for lv, c in zip(_AD_LEVELS, _AD_CRIT, strict=True)
    }
    return NormalityTest("anderson_darling", A2, p, alpha, bool(p < alpha), crit, n, "")


def dagostino_k2(x: ArrayLike, *, alpha: float = 0.05, name: str = "errors") -> NormalityTest:
    """D'Agostino-Pearson K^2 omnibus test (skewness z^2 + kurtosis z^2 ~ chi2(2)).

    Needs ``n >= 8`` (skewness test); the kurtosis z-score is only valid for ``n >= 20``
    (``note`` says so). ``critical_values`` holds the skewness and kurtosis z-scores under
    the keys ``"z_skew"`` and ``"z_kurt"`` (used to name the departure in the verdict).
    """
    a, col = as_error_sample(x, name)
    _check_n(a, MIN_SAMPLES["dagostino_k2"], "D'Agostino's K^2 test", col)
    _check_not_constant(a, col)
    note = ""
    with _warnings.catch_warnings():
        _warnings.simplefilter("ignore")  # scipy warns for n < 20; we report it in `note`
        zs = float(stats.skewtest(a).statistic)
        zk = float(stats.kurtosistest(a).statistic)
    if a.size < MIN_RELIABLE:
        note = f"kurtosis z-score is only valid for n >= {MIN_RELIABLE} (n = {a.size})"
    k2 = zs**2 + zk**2
    p = float(stats.chi2.sf(k2, 2))
    crit = {"5%": float(stats.chi2.isf(0.05, 2)), "z_skew": zs, "z_kurt": zk}
    return NormalityTest("dagostino_k2", k2, p, alpha, bool(p < alpha), crit, a.size, note)


# --------------------------------------------------------------------------------------------
# scalar description
# --------------------------------------------------------------------------------------------


def _fmt(v: float) -> str:
    return f"{v:.3g}" if abs(v) >= 1e-3 or v == 0.0 else f"{v:.2e}"


def describe_errors(
    errors: ArrayLike,
    *,
    confidence: float = 0.95,
    n_boot: int = 2000,
    rng: SeedLike,
    alpha: float = 0.05,
    name: str | None = None,
    unit: str = "",
) -> ErrorStatistics:
    """Statistics of a scalar error sample against a reference (paper Section V).

    Parameters
    ----------
    errors : array_like (n,), pandas Series or one-column DataFrame
        Measured minus reference, in ``unit`` (e.g. UWB range error in m, Fig. 6).
    confidence : float
        Level of the confidence intervals (default 0.95).
    n_boot : int
        Bootstrap resamples (BCa); >= 100.
    rng : int, SeedSequence or Generator
        Source of the bootstrap resamples and of the Shapiro-Wilk subsample (n > 5000).
    alpha : float
        Level of the normality tests (default 0.05, "at the 5 % level").
    name : str, optional
        Name for messages; defaults to the Series / column name or ``"errors"``.
    unit : str
        Unit of the errors (``"m"``, ``"rad"``, ``"m/s^2"``); used in the verdict and for the
        unit hints (metre values > 100, a ``_mm`` column declared in metres).

    Returns
    -------
    ErrorStatistics

    Raises
    ------
    DataError
        Fewer than 8 samples (the message says how many are needed), constant data, NaN / inf,
        non-numeric values (naming the column).
    ConfigError
        ``confidence`` / ``alpha`` outside (0, 1), ``n_boot < 100``, ``rng`` None.
    """
    conf = _check_conf(confidence)
    alpha = _check_conf(alpha, "alpha")
    if int(n_boot) < 100:
        raise ConfigError(f"n_boot: expected >= 100 bootstrap resamples, got {n_boot}")
    g = as_generator(rng, name="rng")
    x, col = as_error_sample(errors, name or "errors")
    if name:
        col = name
    _check_n(x, MIN_SAMPLES["describe"], "describe_errors (D'Agostino's K^2 test)", col)
    _check_not_constant(x, col)
    warns = _unit_hints(col, unit, x)
    n = x.size
    if n < MIN_RELIABLE:
        warns.append(
            f"{col}: only n={n} samples; normality verdicts and bootstrap intervals need "
            f">= {MIN_RELIABLE} to be reliable"
        )
    u = f" {unit}" if unit else ""

    mean = float(np.mean(x))
    sd = float(np.std(x, ddof=1))
    tq = float(stats.t.ppf(0.5 + conf / 2.0, n - 1))
    half = tq * sd / math.sqrt(n)
    mean_t = Interval(mean - half, mean + half, conf, "student-t")
    c_lo = float(stats.chi2.ppf(0.5 - conf / 2.0, n - 1))
    c_hi = float(stats.chi2.ppf(0.5 + conf / 2.0, n - 1))
    std_c = Interval(
        sd * math.sqrt((n - 1) / c_hi), sd * math.sqrt((n - 1) / c_lo), conf, "chi-square"
    )

    # BCa bootstrap, in chunks of resamples to bound memory (n_boot x n indices)
    nb = int(n_boot)
    chunk = max(1, min(nb, 4_000_000 // n))
    bm, bs = np.empty(nb), np.empty(nb)
    for s in range(0, nb, chunk):
        idx = _boot_indices(n, min(chunk, nb - s), g)
        xs = x[idx]
        bm[s : s + idx.shape[0]] = xs.mean(axis=1)
        bs[s : s + idx.shape[0]] = _std_rows(xs)
    jm, js = _jack_mean_std(x)
    mean_b = bca_interval(mean, bm, jm, conf)
    std_b = bca_interval(sd, bs, js, conf)

    skew = float(stats.skew(x, bias=False))
    kurt = float(stats.kurtosis(x, fisher=True, bias=False))
    qv = np.quantile(x, _QUANTILES)
    quant = {f"p{round(q * 100):02d}": float(v) for q, v in zip(_QUANTILES, qv, strict=True)}

    sw = shapiro_wilk(x, alpha=alpha, rng=g, name=col)
    ad = anderson_darling(x, alpha=alpha, name=col)
    k2 = dagostino_k2(x, alpha=alpha, name=col)
    warns.extend(t.note for t in (sw, ad, k2) if t.note)

    normal = not sw.reject
    biased = not mean_t.contains(0.0)
    parts: list[str] = []
    if biased:
        parts.append(
            f"biased: mean {_fmt(mean)}{u}, CI [{_fmt(mean_t.low)}, {_fmt(mean_t.high)}] excludes 0"
        )
    level = f"{alpha * 100:g} %"
    if normal:
        parts.append(f"consistent with a normal distribution at the {level} level")
    else:
        # Sample skewness is dominated by single extremes under heavy tails, so "skewed" also
        # needs the robust Kelly quantile skewness (q90 + q10 - 2 q50) / (q90 - q10) > 0.1.
        q10, q50, q90 = np.quantile(x, (0.1, 0.5, 0.9))
        kelly = float((q90 + q10 - 2.0 * q50) / (q90 - q10)) if q90 > q10 else 0.0
        zs = k2.critical_values["z_skew"]
        if abs(kelly) > 0.1 and abs(zs) > 1.96:
            parts.append(f"not normal: skewed (skewness {skew:.2g})")
        elif kurt > 0.0:
            parts.append(f"not normal: heavy tails (excess kurtosis {kurt:.2g})")
        else:
            parts.append(f"not normal: light tails or multimodal (excess kurtosis {kurt:.2g})")
        if ad.reject != sw.reject or k2.reject != sw.reject:
            warns.append(
                f"{col}: the normality tests disagree (Shapiro-Wilk p={sw.p_value:.3g}, "
                f"Anderson-Darling p={ad.p_value:.3g}, D'Agostino p={k2.p_value:.3g})"
            )
    return ErrorStatistics(
        name=col,
        unit=unit,
        n=n,
        mean=mean,
        mean_ci_t=mean_t,
        mean_ci_boot=mean_b,
        std=sd,
        std_ci_chi2=std_c,
        std_ci_boot=std_b,
        skewness=skew,
        excess_kurtosis=kurt,
        quantiles=quant,
        tests=(sw, ad, k2),
        normal=normal,
        biased=biased,
        verdict="; ".join(parts),
        warnings=tuple(warns),
        confidence=conf,
        alpha=alpha,
        bootstrap=f"BCa, n_boot={nb}",
    )


def describe_table(
    table: Any,
    columns: Sequence[str] | None = None,
    *,
    units: Mapping[str, str] | None = None,
    **kwargs: Any,
) -> dict[str, ErrorStatistics]:
    """:func:`describe_errors` of each column of a pandas DataFrame (or dict of columns).

    Parameters
    ----------
    table : pandas.DataFrame or mapping of str to array
        One error sample per column.
    columns : sequence of str, optional
        Columns to describe (default: all).
    units : mapping, optional
        Unit per column; a column without an entry gets its unit from a ``_m`` / ``_mm`` /
        ``_rad`` suffix, else ``""``.
    **kwargs
        Passed to :func:`describe_errors` (``rng`` is required).

    Raises
    ------
    DataError
        A missing or non-numeric column (named), or the errors of :func:`describe_errors`.

    Notes
    -----
    When length columns use different unit suffixes (``range_mm`` next to ``bias_m``), every
    result gets a "mixed units" warning.
    """
    cols = list(table.keys()) if columns is None else list(columns)
    avail = list(table.keys())
    suffixes = {}
    for c in cols:
        if c not in avail:
            raise DataError(f"columns: {c!r} is not in the table; available columns are {avail}")
        m = _UNIT_SUFFIX.search(str(c))
        if m and m.group(1).lower() in {"mm", "cm", "m", "km"}:
            suffixes[str(c)] = m.group(1).lower()
    mixed = len(set(suffixes.values())) > 1
    rng = as_generator(kwargs.pop("rng", None), name="rng")
    out: dict[str, ErrorStatistics] = {}
    for c in cols:
        unit = (units or {}).get(str(c)) or suffixes.get(str(c), "")
        res = describe_errors(table[c], name=str(c), unit=unit, rng=rng, **kwargs)
        if mixed:
            hint = (
                f"{c}: the table mixes length units {dict(sorted(suffixes.items()))}; convert "
                "to one unit before comparing sigmas"
            )
            res = _with_warning(res, hint)
        out[str(c)] = res
    return out


def _with_warning(res: ErrorStatistics, w: str) -> ErrorStatistics:
    from dataclasses import replace

    return replace(res, warnings=(*res.warnings, w))


# --------------------------------------------------------------------------------------------
# multivariate
# --------------------------------------------------------------------------------------------


def mardia(E: ArrayLike, *, alpha: float = 0.05) -> tuple[NormalityTest, NormalityTest]:
    """Mardia's (1970) multivariate skewness and kurtosis tests.

    ``b1 = (1/n^2) sum_ij (z_i^T S^-1 z_j)^3`` with ``n b1 / 6 ~ chi2(d(d+1)(d+2)/6)``, and
    ``b2 = (1/n) sum_i (z_i^T S^-1 z_i)^2`` with ``(b2 - d(d+2)) / sqrt(8 d (d+2) / n) ~ N(0,1)``;
    ``S`` is the ML covariance (ddof = 0). Each test is run at ``alpha / 2`` (Bonferroni).

    Parameters
    ----------
    E : array_like (n, d)
        Error vectors.
    """
    X = np.asarray(E, dtype=np.float64)
    n, d = X.shape
    Z = X - X.mean(axis=0)
    S = Z.T @ Z / n
    L = np.linalg.cholesky(S)
    Y = np.linalg.solve(L, Z.T).T  # whitened, (n, d): z_i^T S^-1 z_j = y_i . y_j
    b1 = 0.0
    step = max(1, 2_000_000 // n)
    for s in range(0, n, step):
        b1 += float(np.sum((Y[s : s + step] @ Y.T) ** 3))
    b1 /= n**2
    b2 = float(np.mean(np.sum(Y**2, axis=1) ** 2))
    dof = d * (d + 1) * (d + 2) / 6.0
    a2 = alpha / 2.0
    stat1 = n * b1 / 6.0
    p1 = float(stats.chi2.sf(stat1, dof))
    zk = (b2 - d * (d + 2)) / math.sqrt(8.0 * d * (d + 2) / n)
    p2 = float(2.0 * stats.norm.sf(abs(zk)))
    t1 = NormalityTest(
        "mardia_skewness", stat1, p1, a2, bool(p1 < a2), {"b1": b1, "dof": dof}, n, ""
    )
    t2 = NormalityTest("mardia_kurtosis", zk, p2, a2, bool(p2 < a2), {"b2": b2}, n, "")
    return t1, t2


def describe_errors_nd(
    E: ArrayLike,
    *,
    confidence: float = 0.95,
    n_boot: int = 2000,
    rng: SeedLike,
    alpha: float = 0.05,
    names: Sequence[str] | None = None,
    unit: str = "",
) -> ErrorStatisticsND:
    """Statistics of vector errors ``E (n, d)`` (e.g. the process error in x and y, Fig. 3).

    Parameters
    ----------
    E : array_like (n, d) or DataFrame
        Error vectors (measured minus reference), in ``unit``.
    confidence, n_boot, rng, alpha, unit
        As in :func:`describe_errors`.
    names : sequence of str, optional
        Component names (default: DataFrame columns or ``e0, e1, ...``).

    Returns
    -------
    ErrorStatisticsND
        Mean vector with t and BCa intervals, covariance with percentile bootstrap intervals,
        Mardia's tests (multivariate normality), Hotelling's T^2 test of a zero mean.

    Raises
    ------
    DataError
        Fewer than ``max(8, d + 2)`` rows, NaN, non-numeric, a constant or collinear component.
    """
    conf = _check_conf(confidence)
    alpha = _check_conf(alpha, "alpha")
    g = as_generator(rng, name="rng")
    if hasattr(E, "columns"):
        tab: Any = E
        names = names or [str(c) for c in tab.columns]
        for c in tab.columns:
            as_error_sample(tab[c], str(c))
    X = np.asarray(E)
    if X.dtype.kind not in "biuf":
        raise DataError(f"E: expected numeric errors, got dtype {X.dtype}")
    X = X.astype(np.float64)
    if X.ndim != 2:
        raise DataError(f"E: expected shape (n, d), got {X.shape}")
    n, d = X.shape
    nm = tuple(names) if names is not None else tuple(f"e{i}" for i in range(d))
    if len(nm) != d:
        raise ConfigError(f"names: expected {d} names, got {len(nm)}")
    if not np.all(np.isfinite(X)):
        r, c = (int(v) for v in np.argwhere(~np.isfinite(X))[0])
        raise DataError(f"E: expected finite errors, got {X[r, c]} at row {r}, column {nm[c]}")
    need = max(MIN_SAMPLES["describe"], d + 2)
    if n < need:
        raise DataError(
            f"E: describe_errors_nd needs at least {need} rows for d={d}, got {n}; "
            f"collect {need - n} more (>= {max(MIN_RELIABLE, 10 * d)} for a reliable verdict)"
        )
    for j in range(d):
        _check_not_constant(X[:, j], nm[j])
    warns = []
    for j in range(d):
        warns.extend(_unit_hints(nm[j], unit, X[:, j]))
    if n < max(MIN_RELIABLE, 10 * d):
        warns.append(
            f"E: only n={n} rows for d={d}; Mardia's tests are asymptotic and need "
            f">= {max(MIN_RELIABLE, 10 * d)} rows to be reliable"
        )
    mean = X.mean(axis=0)
    cov = np.cov(X, rowvar=False, ddof=1).reshape(d, d)
    sd = np.sqrt(np.diag(cov))
    corr = cov / np.outer(sd, sd)
    if np.linalg.matrix_rank(cov) < d or np.linalg.cond(corr) > 1e12:
        raise DataError(
            f"E: the components {list(nm)} are collinear (singular covariance); drop the "
            "redundant column"
        )
    tq = float(stats.t.ppf(0.5 + conf / 2.0, n - 1))
    half = tq * sd / math.sqrt(n)
    mean_t = np.stack([mean - half, mean + half], axis=1)

    nb = int(n_boot)
    bmean = np.empty((nb, d))
    bcov = np.empty((nb, d, d))
    for b in range(nb):
        Xb = X[g.integers(0, n, n)]
        bmean[b] = Xb.mean(axis=0)
        bcov[b] = np.cov(Xb, rowvar=False, ddof=1).reshape(d, d)
    jmean = (X.sum(axis=0) - X) / (n - 1)
    mean_b = np.array(
        [bca_interval(mean[j], bmean[:, j], jmean[:, j], conf).as_tuple() for j in range(d)]
    )
    q = (0.5 - conf / 2.0, 0.5 + conf / 2.0)
    cov_b = np.moveaxis(np.quantile(bcov, q, axis=0), 0, -1)

    t1, t2 = mardia(X, alpha=alpha)
    normal = not (t1.reject or t2.reject)
    # Hotelling's T^2 test of mean == 0
    t2stat = float(n * mean @ np.linalg.solve(cov, mean))
    fstat = (n - d) / (d * (n - 1)) * t2stat
    hp = float(stats.f.sf(fstat, d, n - d))
    biased = hp < alpha
    u = f" {unit}" if unit else ""
    parts = []
    if biased:
        mv = ", ".join(_fmt(float(v)) for v in mean)
        parts.append(f"biased: mean [{mv}]{u}, Hotelling T^2 p={hp:.3g} rejects a zero mean")
    if normal:
        parts.append(
            f"consistent with a multivariate normal distribution at the {alpha * 100:g} % level "
            "(Mardia)"
        )
    elif t1.reject:
        parts.append("not normal: skewed (Mardia skewness)")
    elif float(t2.statistic) > 0:
        parts.append("not normal: heavy tails (Mardia kurtosis)")
    else:
        parts.append("not normal: light tails or multimodal (Mardia kurtosis)")
    return ErrorStatisticsND(
        names=nm,
        n=n,
        d=d,
        mean=mean,
        mean_ci_t=mean_t,
        mean_ci_boot=mean_b,
        cov=cov,
        cov_ci_boot=cov_b,
        corr=corr,
        tests=(t1, t2),
        normal=normal,
        biased=biased,
        hotelling_p=hp,
        verdict="; ".join(parts),
        warnings=tuple(warns),
        confidence=conf,
        alpha=alpha,
    )
