"""Filter consistency: NEES and NIS against their chi-square bounds.

A consistent filter's normalised estimation error squared (NEES) is chi-square distributed with
``d`` degrees of freedom (the state dimension compared); averaged over ``M`` Monte Carlo runs,
``M * mean NEES`` is chi-square with ``M d`` degrees of freedom. The same holds for the
normalised innovation squared (NIS) with the measurement dimension. The innovations of an
optimal filter are also white: :func:`innovation_whiteness` checks the normalised
autocorrelation against its +-1.96/sqrt(N) band and with the Ljung-Box portmanteau test.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from roboloc.core import chisq
from roboloc.errors import ConfigError, DataError, ShapeError

__all__ = [
    "DEGENERATE_MIN_VAR",
    "DEGENERATE_RCOND",
    "ConsistencySummary",
    "GuardedNees",
    "NisSummary",
    "Whiteness",
    "chi2_bounds",
    "consistency_summary",
    "covariance_degenerate",
    "innovation_whiteness",
    "ljung_box",
    "nees",
    "nees_guarded",
    "nis_summaries",
    "nis_summary",
    "normalised_innovations",
    "sample_autocorrelation",
]

Array = NDArray[np.float64]


def nees(error: ArrayLike, cov: ArrayLike) -> Array:
    """Normalised estimation error squared e' P^-1 e per step.

    Parameters
    ----------
    error : array_like, shape (T, d)
        Estimate minus truth.
    cov : array_like, shape (T, d, d)
        The filter's covariance of that estimate.

    Returns
    -------
    ndarray, shape (T,)
    """
    e = np.asarray(error, dtype=np.float64)
    P = np.asarray(cov, dtype=np.float64)
    if e.ndim != 2 or P.shape != (*e.shape, e.shape[1]):
        raise ShapeError(
            f"nees: expected error (T, d) and cov (T, d, d), got {e.shape} and {P.shape}"
        )
    sol = np.linalg.solve(P, e[..., None])[..., 0]
    return np.asarray(np.einsum("ti,ti->t", e, sol))


#: A covariance whose smallest eigenvalue is below this fraction of its largest is singular
#: for the NEES (its inverse carries no information, only rounding).
DEGENERATE_RCOND = 1e-12

#: A covariance with a variance below (1 um)^2 in some direction is degenerate: no indoor
#: localization system (nor its ground truth) resolves a micrometre, so such a value is a
#: collapsed particle cloud or a zero-width grid cell, not a belief (its NEES would read
#: 1e10 .. 1e40).
DEGENERATE_MIN_VAR = 1e-12


def covariance_degenerate(
    cov: ArrayLike, *, rcond: float = DEGENERATE_RCOND, min_var: float = DEGENERATE_MIN_VAR
) -> NDArray[np.bool_]:
    """Which covariances of a stack (T, d, d) are unusable for a chi-square statistic.

    A covariance is degenerate when it holds a non-finite entry, or the smallest eigenvalue of
    its symmetric part is below ``rcond`` times the largest or below ``min_var`` (units of the
    state squared), or the largest is not positive.

    Returns
    -------
    ndarray of bool, shape (T,)
    """
    P = np.asarray(cov, dtype=np.float64)
    if P.ndim == 2:
        P = P[None]
    if P.ndim != 3 or P.shape[1] != P.shape[2]:
        raise ShapeError(f"cov: expected a stack (T, d, d), got {P.shape}")
    bad = ~np.all(np.isfinite(P.reshape(P.shape[0], -1)), axis=1)
    ok = np.flatnonzero(~bad)
    # (min_var = 0 keeps only the relative test: for states or measurements in other units)
    if ok.size:
        sym = 0.5 * (P[ok] + np.swapaxes(P[ok], 1, 2))
        w = np.linalg.eigvalsh(sym)
        lo, hi = w[:, 0], w[:, -1]
        bad[ok] = (hi <= 0.0) | (lo <= rcond * hi) | (lo <= min_var)
    return bad


@dataclass(frozen=True, eq=False)
class GuardedNees:
    """NEES per step with the steps whose covariance is degenerate set aside.

    Attributes
    ----------
    values : (T,)
        e' P^-1 e where P is usable, NaN where it is degenerate (never +-1e39).
    degenerate : (T,) bool
        Steps whose covariance is degenerate (:func:`covariance_degenerate`).
    """

    values: Array
    degenerate: NDArray[np.bool_]

    @property
    def n_degenerate(self) -> int:
        """Number of degenerate steps."""
        return int(np.count_nonzero(self.degenerate))


def nees_guarded(
    error: ArrayLike,
    cov: ArrayLike,
    *,
    rcond: float = DEGENERATE_RCOND,
    min_var: float = DEGENERATE_MIN_VAR,
) -> GuardedNees:
    """:func:`nees` on the steps whose covariance is usable; NaN and a flag on the others.

    Parameters
    ----------
    error : array_like, shape (T, d)
        Estimate minus truth.
    cov : array_like, shape (T, d, d)
        The filter's covariance of that estimate.
    rcond, min_var : float
        Thresholds of :func:`covariance_degenerate`.

    Returns
    -------
    GuardedNees
        The usable steps' values equal :func:`nees` bit for bit.
    """
    e = np.asarray(error, dtype=np.float64)
    P = np.asarray(cov, dtype=np.float64)
    if e.ndim != 2 or P.shape != (*e.shape, e.shape[1]):
        raise ShapeError(
            f"nees: expected error (T, d) and cov (T, d, d), got {e.shape} and {P.shape}"
        )
    bad = covariance_degenerate(P, rcond=rcond, min_var=min_var)
    out = np.full(e.shape[0], np.nan)
    ok = np.flatnonzero(~bad)
    if ok.size:
        out[ok] = nees(e[ok], P[ok])
    return GuardedNees(out, bad)


def chi2_bounds(dof: int, n_runs: int = 1, prob: float = 0.95) -> tuple[float, float]:
    """Two-sided ``prob`` bounds on the average of ``n_runs`` chi-square(dof) variables."""
    if dof < 1 or n_runs < 1:
        raise ConfigError(f"chi2_bounds: expected dof >= 1 and n_runs >= 1, got {dof}, {n_runs}")
    if not 0.0 < prob < 1.0:
        raise ConfigError(f"prob: expected a probability in (0, 1), got {prob}")
    a = 0.5 * (1.0 - prob)
    k = dof * n_runs
    return float(chisq.ppf(a, k) / n_runs), float(chisq.ppf(1.0 - a, k) / n_runs)


@dataclass(frozen=True)
class ConsistencySummary:
    """Mean of a chi-square statistic, its expectation and the fraction inside the bounds."""

    mean: float
    expected: float
    lower: float
    upper: float
    in_bounds_frac: float


def consistency_summary(values: ArrayLike, dof: int, prob: float = 0.95) -> ConsistencySummary:
    """Summarise per-step NEES or NIS values (T,) or (M runs, T) against chi-square bounds.

    ``in_bounds_frac`` is the fraction of steps whose run-average lies within the two-sided
    ``prob`` bounds for ``M`` runs; about ``prob`` for a consistent filter. Steps with a
    non-finite value in any run (a degenerate covariance, :func:`nees_guarded`) are left out;
    with none left, mean and fraction are NaN.
    """
    v = np.asarray(values, dtype=np.float64)
    if v.ndim == 1:
        v = v[None, :]
    if v.ndim != 2 or v.size == 0:
        raise ShapeError(f"values: expected (T,) or (M, T) with T >= 1, got {v.shape}")
    lo, hi = chi2_bounds(dof, v.shape[0], prob)
    finite = np.all(np.isfinite(v), axis=0)
    if not finite.any():
        nan = float("nan")
        return ConsistencySummary(nan, float(dof), lo, hi, nan)
    v = v[:, finite]
    avg = v.mean(axis=0)
    inside = float(np.mean((avg >= lo) & (avg <= hi)))
    return ConsistencySummary(float(v.mean()), float(dof), lo, hi, inside)


@dataclass(frozen=True)
class NisSummary:
    """NIS of one sensor's accepted updates against chi-square(dof) bounds.

    Attributes
    ----------
    n : int
        Number of accepted updates.
    dof : int
        Measurement dimension m.
    mean : float
        Average NIS (expected ``dof``); NaN when ``n == 0``.
    lower, upper : float
        Two-sided ``prob`` bounds on the average of ``n`` chi-square(dof) values (white
        innovations assumed).
    in_bounds_frac : float
        Fraction of single NIS values within the single-sample ``prob`` interval (about
        ``prob`` for a consistent filter).
    n_degenerate : int
        Accepted updates left out because their NIS is not finite or their innovation
        covariance S is degenerate (:func:`covariance_degenerate`).
    """

    n: int
    dof: int
    mean: float
    lower: float
    upper: float
    in_bounds_frac: float
    n_degenerate: int = 0

    @property
    def mean_in_bounds(self) -> bool:
        """True if ``lower <= mean <= upper``."""
        return bool(self.lower <= self.mean <= self.upper)


def nis_summary(
    nis: ArrayLike,
    dof: int,
    accepted: ArrayLike | None = None,
    prob: float = 0.95,
    S: ArrayLike | None = None,
) -> NisSummary:
    """Summarise NIS values (K,) of one sensor, using only accepted updates.

    Parameters
    ----------
    nis : array_like, shape (K,)
    dof : int
        Measurement dimension m.
    accepted : array_like of bool, shape (K,), optional
        Gate decisions; rejected updates are left out (a gate truncates the distribution).
    prob : float
        Two-sided probability of the bounds.
    S : array_like, shape (K, m, m), optional
        Innovation covariances: updates whose S is degenerate are left out and counted.
    """
    v = np.asarray(nis, dtype=np.float64).ravel()
    use = np.ones(v.shape, dtype=bool)
    if accepted is not None:
        acc = np.asarray(accepted, dtype=bool).ravel()
        if acc.shape != v.shape:
            raise ShapeError(f"accepted: expected shape {v.shape} like nis, got {acc.shape}")
        use &= acc
    bad = ~np.isfinite(v)
    if S is not None:
        S_ = np.asarray(S, dtype=np.float64)
        if S_.ndim == 1:
            S_ = S_[:, None, None]
        if S_.shape[0] == v.shape[0]:  # rcond only: measurement units vary (T, dBm, rad)
            bad |= covariance_degenerate(S_, min_var=0.0)
    n_bad = int(np.count_nonzero(use & bad))
    v = v[use & ~bad]
    if v.size == 0:
        nan = float("nan")
        return NisSummary(0, int(dof), nan, nan, nan, nan, n_bad)
    lo, hi = chi2_bounds(int(dof), int(v.size), prob)
    lo1, hi1 = chi2_bounds(int(dof), 1, prob)
    inside = float(np.mean((v >= lo1) & (v <= hi1)))
    return NisSummary(int(v.size), int(dof), float(v.mean()), lo, hi, inside, n_bad)


def _trace_dof(trace: Any) -> int:
    inn = np.asarray(trace.innovation)
    return int(inn.shape[1]) if inn.ndim == 2 else 1


def nis_summaries(traces: Mapping[str, Any] | Any, prob: float = 0.95) -> dict[str, NisSummary]:
    """Per-sensor :class:`NisSummary` of a ``FilterResult`` (or its ``traces`` mapping).

    Only accepted updates with a usable innovation covariance count (the others are counted in
    ``n_degenerate``); ``dof`` is the innovation dimension of each sensor. A sequence of results
    (Monte Carlo runs) is pooled per sensor.
    """
    if isinstance(traces, (list, tuple)):
        pooled: dict[str, list[Any]] = {}
        for r in traces:
            tmap: Mapping[str, Any] = r.traces if hasattr(r, "traces") else r
            for k, tr in tmap.items():
                pooled.setdefault(k, []).append(tr)
        out = {}
        for k, trs in pooled.items():
            nis = np.concatenate([np.asarray(t.nis) for t in trs])
            acc = np.concatenate([np.asarray(t.accepted) for t in trs])
            S = np.concatenate([_trace_S(t) for t in trs])
            out[k] = nis_summary(nis, _trace_dof(trs[0]), acc, prob, S=S)
        return out
    tr_map = getattr(traces, "traces", traces)
    return {
        k: nis_summary(t.nis, _trace_dof(t), t.accepted, prob, S=_trace_S(t))
        for k, t in tr_map.items()
    }


def _trace_S(trace: Any) -> Array:
    S = np.asarray(trace.S, dtype=np.float64)
    m = _trace_dof(trace)
    return S.reshape(-1, m, m)


def normalised_innovations(innovation: ArrayLike, S: ArrayLike) -> Array:
    """Whitened innovations L_k^-1 y_k with L_k L_k' = S_k (standard normal if consistent).

    Parameters
    ----------
    innovation : array_like, shape (K, m)
    S : array_like, shape (K, m, m)

    Returns
    -------
    ndarray, shape (K, m)
    """
    y = np.asarray(innovation, dtype=np.float64)
    if y.ndim == 1:
        y = y[:, None]
    S_ = np.asarray(S, dtype=np.float64)
    if S_.shape != (*y.shape, y.shape[1]):
        raise ShapeError(
            f"normalised_innovations: expected innovation (K, m) and S (K, m, m), got "
            f"{y.shape} and {S_.shape}"
        )
    try:
        L = np.linalg.cholesky(S_)
    except np.linalg.LinAlgError:
        bad = np.flatnonzero(covariance_degenerate(S_))
        row = int(bad[0]) if bad.size else -1
        raise DataError(
            f"normalised_innovations: S at update {row} is not positive definite "
            f"({S_[row].tolist() if row >= 0 else 'unknown'}); {bad.size} such update(s)"
        ) from None
    return np.asarray(np.linalg.solve(L, y[..., None])[..., 0])


def sample_autocorrelation(x: ArrayLike, max_lag: int) -> Array:
    """Sample autocorrelation r(l) = c(l) / c(0), l = 1..max_lag, of a series (N,).

    ``c(l) = (1/N) sum_{k} (x_k - xbar)(x_{k+l} - xbar)`` (the estimator of Box-Jenkins and of
    the Ljung-Box test).
    """
    v = np.asarray(x, dtype=np.float64).ravel()
    n = v.size
    if max_lag < 1 or max_lag >= n:
        raise ConfigError(f"max_lag: expected 1 <= max_lag < N = {n}, got {max_lag}")
    d = v - v.mean()
    # einsum, not BLAS dot: a threaded BLAS on a loaded machine is 100x slower for these
    c0 = float(np.einsum("i,i->", d, d))
    if c0 == 0.0:
        return np.zeros(max_lag)
    return np.array([float(np.einsum("i,i->", d[:-l], d[l:])) / c0 for l in range(1, max_lag + 1)])


def ljung_box(x: ArrayLike, max_lag: int) -> tuple[float, float]:
    """Ljung-Box statistic Q = N (N + 2) sum_{l=1}^{h} r(l)^2 / (N - l) and its p-value.

    Under whiteness Q is approximately chi-square with h = ``max_lag`` degrees of freedom; the
    p-value is ``chi2.sf(Q, h)`` (small values reject whiteness).
    """
    v = np.asarray(x, dtype=np.float64).ravel()
    n = v.size
    r = sample_autocorrelation(v, max_lag)
    lags = np.arange(1, max_lag + 1)
    q = float(n * (n + 2) * np.sum(r**2 / (n - lags)))
    return q, float(chisq.sf(q, max_lag))


@dataclass(frozen=True, eq=False)
class Whiteness:
    """Whiteness of one sensor's normalised innovations.

    Attributes
    ----------
    n : int
        Number of (accepted) innovations used.
    acf : (L, m)
        Normalised autocorrelation at lags 1..L per whitened component.
    bound : float
        1.96 / sqrt(n), the 95 % band of a white sequence's autocorrelation.
    frac_outside : float
        Fraction of |acf| values above ``bound`` (about 5 % if white).
    lb_stat, lb_pvalue : (m,)
        Ljung-Box statistic and p-value per component.
    """

    n: int
    acf: Array
    bound: float
    frac_outside: float
    lb_stat: Array
    lb_pvalue: Array

    @property
    def min_pvalue(self) -> float:
        """Smallest Ljung-Box p-value over the components."""
        return float(np.min(self.lb_pvalue)) if self.lb_pvalue.size else float("nan")


def innovation_whiteness(
    innovation: ArrayLike,
    S: ArrayLike,
    *,
    accepted: ArrayLike | None = None,
    max_lag: int | None = None,
) -> Whiteness:
    """Autocorrelation and Ljung-Box test of the normalised innovations of one sensor.

    Parameters
    ----------
    innovation : array_like, shape (K, m)
    S : array_like, shape (K, m, m)
    accepted : array_like of bool, shape (K,), optional
        Only accepted updates are used (and only those with a usable S,
        :func:`covariance_degenerate`).
    max_lag : int, optional
        Number of lags; default ``min(20, K // 5)`` (at least 1).

    Returns
    -------
    Whiteness
    """
    y = np.asarray(innovation, dtype=np.float64)
    if y.ndim == 1:
        y = y[:, None]
    S_ = np.asarray(S, dtype=np.float64)
    if accepted is not None:
        acc = np.asarray(accepted, dtype=bool).ravel()
        y, S_ = y[acc], S_[acc]
    if S_.ndim == 3 and S_.shape[0] == y.shape[0]:
        keep = ~covariance_degenerate(S_, min_var=0.0) & np.all(np.isfinite(y), axis=1)
        y, S_ = y[keep], S_[keep]
    nu = normalised_innovations(y, S_)
    n, m = nu.shape
    if n < 3:
        raise DataError(f"innovation_whiteness: need at least 3 innovations, got {n}")
    h = max(1, min(20, n // 5)) if max_lag is None else int(max_lag)
    acf = np.stack([sample_autocorrelation(nu[:, j], h) for j in range(m)], axis=1)
    lb = [ljung_box(nu[:, j], h) for j in range(m)]
    bound = 1.96 / np.sqrt(n)
    return Whiteness(
        n=n,
        acf=acf,
        bound=float(bound),
        frac_outside=float(np.mean(np.abs(acf) > bound)),
        lb_stat=np.array([q for q, _ in lb]),
        lb_pvalue=np.array([p for _, p in lb]),
    )
