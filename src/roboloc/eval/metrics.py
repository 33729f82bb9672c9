"""Accuracy and consistency metrics of one localization run against its truth.

Accuracy (how large the errors are): RMSE, mean, median, 95th percentile and maximum of the
position error norm, per-axis RMSE and bias, the circular error probable (CEP50 / CEP95, the
empirical horizontal radial quantiles, next to the value a Gaussian with the filter's own
covariance predicts) and the absolute trajectory error (ATE: the RMSE after a translation,
SE(d) or Sim(d) alignment, as `evo`'s APE translation part). Consistency (whether the filter
knows how large its errors are): NEES per step, NIS and innovation whiteness per sensor
(:mod:`roboloc.eval.consistency`), and the ratio of the RMSE to the posterior Cramer-Rao bound
(:mod:`roboloc.eval.bounds`). :func:`evaluate` bundles everything for one
:class:`~roboloc.core.result.FilterResult` into an :class:`Evaluation` with stable metric keys.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from roboloc.errors import ConfigError, DataError, ShapeError
from roboloc.eval.association import Alignment, TruthAtEstimate, align_positions, associate
from roboloc.eval.bounds import pcrlb_position_rmse
from roboloc.eval.consistency import (
    ConsistencySummary,
    NisSummary,
    Whiteness,
    consistency_summary,
    covariance_degenerate,
    innovation_whiteness,
    nees_guarded,
    nis_summaries,
)
from roboloc.io.atomic import atomic_directory

__all__ = [
    "METRIC_KEYS",
    "AccuracyMetrics",
    "Evaluation",
    "MonteCarloSummary",
    "accuracy_metrics",
    "evaluate",
    "gaussian_cep",
    "monte_carlo_summary",
    "position_errors",
]

Array = NDArray[np.float64]

#: The stable keys of :meth:`Evaluation.to_json_dict` ``["metrics"]``.
METRIC_KEYS = (
    "rmse_m",
    "mean_m",
    "median_m",
    "p95_m",
    "max_m",
    "cep50_m",
    "cep95_m",
    "ate_m",
    "rpe_trans_m",
    "rpe_rot_deg",
    "nees_mean",
    "nees_in_bounds_frac",
    "nis_mean",
    "pcrlb_rmse_m",
    "rmse_over_pcrlb",
    "n_gated",
    "runtime_s",
)

_SCHEMA = "roboloc.metrics/1"


def position_errors(est_pos: ArrayLike, truth_pos: ArrayLike) -> Array:
    """Position errors estimate minus truth, (N, d) m.

    Raises
    ------
    ShapeError
        Different shapes / not (N, 2|3).
    DataError
        Non-finite values (the first offending row is named).
    """
    e = np.asarray(est_pos, dtype=np.float64)
    g = np.asarray(truth_pos, dtype=np.float64)
    if e.ndim != 2 or e.shape != g.shape or e.shape[1] not in (1, 2, 3):
        raise ShapeError(
            f"position_errors: expected estimate and truth of equal shape (N, 2|3), got "
            f"{e.shape} and {g.shape}"
        )
    for a, name in ((e, "estimate"), (g, "truth")):
        bad = np.flatnonzero(~np.all(np.isfinite(a), axis=1))
        if bad.size:
            raise DataError(f"position_errors: {name} row {int(bad[0])} is not finite")
    return np.asarray(e - g)


_CEP_PILOT = 2048  # covariances of the pilot solve that brackets the root


def _cep_directions(n_angles: int) -> tuple[Array, Array, Array]:
    """cos^2, sin^2 and weights of the trapezoid rule over the direction th in [0, 2 pi).

    The integrand depends on th through cos^2 th only, which has period pi and is even, so for
    ``n_angles`` divisible by 4 the nodes j, n/2 - j, n/2 + j, n - j coincide and the rule
    reduces to the n/4 + 1 distinct nodes in [0, pi/2] with weights (2, 4, ..., 4, 2) / n.
    """
    if n_angles % 4 == 0:
        q = n_angles // 4
        th = 2.0 * np.pi * np.arange(q + 1) / n_angles
        wt = np.full(q + 1, 4.0 / n_angles)
        wt[0] = wt[-1] = 2.0 / n_angles
    else:
        th = 2.0 * np.pi * np.arange(n_angles) / n_angles
        wt = np.full(n_angles, 1.0 / n_angles)
    return np.cos(th) ** 2, np.sin(th) ** 2, wt


@njit(cache=True)
def _radial_cdf_kernel(
    r: float, w: Array, c2: Array, s2: Array, wt: Array
) -> tuple[float, float, float]:  # pragma: no cover - compiled
    """Sums over k of P(|e_k| <= r) and of its first and second derivatives in r."""
    h = 0.5 * r * r
    r2 = r * r
    tot = 0.0
    comp = 0.0  # Neumaier compensation of the CDF sum (its root is what is solved for)
    d1 = 0.0
    d2 = 0.0
    for k in range(w.shape[0]):
        w1 = w[k, 0]
        w2 = w[k, 1]
        row = 0.0
        for j in range(c2.shape[0]):
            g = max(w1 * c2[j] + w2 * s2[j], 1e-300)
            em = math.expm1(-h / g)
            e = (em + 1.0) * wt[j] / g
            row -= em * wt[j]
            d1 += e
            d2 += e * (1.0 - r2 / g)
        t = tot + row
        if abs(tot) >= abs(row):
            comp += (tot - t) + row
        else:
            comp += (row - t) + tot
        tot = t
    tot += comp
    return tot, d1 * r, d2


def _radial_cdf(r: float, w: Array, c2: Array, s2: Array, wt: Array) -> tuple[float, float, float]:
    """P(|e| <= r) for e ~ N(0, P_k) averaged over k, with its first two derivatives in r.

    With z = rho (cos th, sin th) standard normal, |L z|^2 = rho^2 g(th), g = w1 cos^2 th +
    w2 sin^2 th (w the eigenvalues of P_k), and rho^2 / 2 ~ Exp(1) independent of
    th ~ U(0, 2 pi): P(|e| <= r | th) = 1 - exp(-r^2 / (2 g)).
    """
    n = w.shape[0]
    tot, d1, d2 = _radial_cdf_kernel(float(r), w, c2, s2, wt)
    return tot / n, d1 / n, d2 / n


def _cep_root(w: Array, prob: float, c2: Array, s2: Array, wt: Array) -> float:
    """Radius r with mean_k P(|e_k| <= r) = prob: safeguarded Halley iteration on a bracket,
    started from the root of an even subsample of the covariances when there are many."""
    lo, hi = 0.0, float("inf")
    if w.shape[0] > 2 * _CEP_PILOT:
        r = _cep_root(w[:: w.shape[0] // _CEP_PILOT], prob, c2, s2, wt)
    else:
        hi = float(np.sqrt(np.max(w)) * np.sqrt(-2.0 * np.log1p(-prob)) * 1.01 + 1e-300)
        while _radial_cdf(hi, w, c2, s2, wt)[0] < prob:
            lo, hi = hi, 2.0 * hi
        r = 0.5 * (lo + hi)
    for _ in range(200):
        cdf, d1, d2 = _radial_cdf(r, w, c2, s2, wt)
        f = cdf - prob
        if f < 0.0:
            lo = max(lo, r)
        else:
            hi = min(hi, r)
        den = d1 - 0.5 * f * d2 / d1 if d1 > 0.0 else 0.0
        r_new = r - f / den if den > 0.0 else float("nan")
        if not lo < r_new < hi:  # outside the bracket: bisect (or grow an open bracket)
            r_new = 0.5 * (lo + hi) if np.isfinite(hi) else 2.0 * max(r, lo, 1e-300)
        narrow = np.isfinite(hi) and hi - lo <= 1e-14 + 1e-13 * hi
        if abs(r_new - r) <= 1e-14 + 1e-13 * abs(r_new) or narrow:
            return float(r_new)
        r = r_new
    return float(r)  # pragma: no cover - Halley on a bracket converges long before


def _cep_eigen(cov: ArrayLike) -> Array:
    P = np.asarray(cov, dtype=np.float64)
    if P.ndim == 2:
        P = P[None]
    if P.ndim != 3 or P.shape[1:] != (2, 2):
        raise ShapeError(f"gaussian_cep: expected cov (2, 2) or (N, 2, 2), got {P.shape}")
    # eigenvalues of the symmetric part in closed form (2 x 2), ascending
    a, d = P[:, 0, 0], P[:, 1, 1]
    b = 0.5 * (P[:, 0, 1] + P[:, 1, 0])
    m, r = 0.5 * (a + d), np.hypot(0.5 * (a - d), b)
    return np.clip(np.stack([m - r, m + r], axis=1), 0.0, None)


def gaussian_cep(cov: ArrayLike, prob: float = 0.5, n_angles: int = 256) -> float:
    """Radius holding ``prob`` of the horizontal error mass of N(0, P_k), averaged over k.

    Parameters
    ----------
    cov : array_like, shape (2, 2) or (N, 2, 2)
        Horizontal position covariances, m^2. Several covariances give the CEP of their equal
        mixture (the radial error distribution a consistent filter predicts for the run).
    prob : float
        0.5 for CEP50, 0.95 for CEP95.
    n_angles : int
        Quadrature points over the direction (trapezoid on a periodic integrand, spectrally
        accurate; the symmetric nodes are evaluated once).

    Returns
    -------
    float
        Radius, m, to a relative 1e-13. For P = sigma^2 I: sigma sqrt(-2 ln(1 - prob)).
        Memory is bounded (blocks of covariances), so N may be in the millions.
    """
    if not 0.0 < prob < 1.0:
        raise ConfigError(f"prob: expected a probability in (0, 1), got {prob}")
    w = _cep_eigen(cov)
    c2, s2, wt = _cep_directions(int(n_angles))
    return _cep_root(w, float(prob), c2, s2, wt)


@dataclass(frozen=True, eq=False)
class AccuracyMetrics:
    """Accuracy of associated estimated positions against the truth.

    Attributes
    ----------
    rmse_m, mean_m, median_m, p95_m, max_m : float
        Statistics of the error norm |p_est - p_true| (no alignment), m; p95 by linear
        interpolation between order statistics (numpy's default percentile).
    rmse_axis_m, bias_axis_m : (d,)
        Per-axis RMSE and mean error (estimate minus truth), m.
    cep50_m, cep95_m : float
        Empirical 50 % / 95 % quantiles of the horizontal (x, y) radial error, m.
    cep50_gauss_m, cep95_gauss_m : float
        The same radii predicted by the filter's horizontal covariance (NaN without ``cov``).
    ate_m : float
        RMSE after the alignment (equals ``rmse_m`` for ``align="none"``), m.
    alignment : Alignment
    error : (N, d)
        Errors estimate minus truth (unaligned), m.
    error_over_time : (N,)
        Error norm per associated step, m.
    """

    rmse_m: float
    mean_m: float
    median_m: float
    p95_m: float
    max_m: float
    rmse_axis_m: Array
    bias_axis_m: Array
    cep50_m: float
    cep95_m: float
    cep50_gauss_m: float
    cep95_gauss_m: float
    ate_m: float
    alignment: Alignment
    error: Array
    error_over_time: Array


def accuracy_metrics(
    est_pos: ArrayLike,
    truth_pos: ArrayLike,
    *,
    cov: ArrayLike | None = None,
    align: str = "none",
) -> AccuracyMetrics:
    """Accuracy metrics of associated positions.

    Parameters
    ----------
    est_pos, truth_pos : array_like, shape (N, d)
        Estimated and true positions at the same times, m.
    cov : array_like, shape (N, d, d), optional
        The filter's position covariance, for the Gaussian CEP (degenerate covariances,
        :func:`~roboloc.eval.consistency.covariance_degenerate`, are left out of it).
    align : {"none", "translation", "se", "sim"} (and aliases, see
        :func:`~roboloc.eval.association.align_positions`)
        Alignment used for the ATE only.
    """
    err = position_errors(est_pos, truth_pos)
    n, d = err.shape
    norm = np.linalg.norm(err, axis=1)
    horiz = np.linalg.norm(err[:, : min(d, 2)], axis=1)
    al = align_positions(est_pos, truth_pos, align)
    ate_err = np.asarray(truth_pos, dtype=np.float64) - al.apply(est_pos)
    ate = float(np.sqrt(np.mean(np.sum(ate_err**2, axis=1))))
    c50 = c95 = float("nan")
    if cov is not None:
        C = np.asarray(cov, dtype=np.float64)
        if C.shape != (n, d, d):
            raise ShapeError(f"cov: expected shape ({n}, {d}, {d}), got {C.shape}")
        if d >= 2:
            H = C[:, :2, :2]
            H = H[~covariance_degenerate(H)]  # a collapsed cloud predicts no radius
            if H.shape[0]:
                c50 = gaussian_cep(H, 0.5)
                c95 = gaussian_cep(H, 0.95)
    return AccuracyMetrics(
        rmse_m=float(np.sqrt(np.mean(norm**2))),
        mean_m=float(np.mean(norm)),
        median_m=float(np.median(norm)),
        p95_m=float(np.percentile(norm, 95.0)),
        max_m=float(np.max(norm)),
        rmse_axis_m=np.sqrt(np.mean(err**2, axis=0)),
        bias_axis_m=np.mean(err, axis=0),
        cep50_m=float(np.quantile(horiz, 0.5)),
        cep95_m=float(np.quantile(horiz, 0.95)),
        cep50_gauss_m=c50,
        cep95_gauss_m=c95,
        ate_m=ate,
        alignment=al,
        error=err,
        error_over_time=norm,
    )


def _json_value(v: Any) -> Any:
    """Plain JSON types; non-finite floats -> None."""
    if isinstance(v, Mapping):
        return {str(k): _json_value(x) for k, x in v.items()}
    if isinstance(v, np.ndarray):
        return _json_value(v.tolist())
    if isinstance(v, (list, tuple)):
        return [_json_value(x) for x in v]
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return f if math.isfinite(f) else None
    return v


@dataclass(frozen=True, eq=False)
class Evaluation:
    """Everything :func:`evaluate` measured on one run.

    Attributes
    ----------
    metrics : dict
        The stable keys :data:`METRIC_KEYS` (floats; ``nis_mean`` and ``n_gated`` are dicts
        per sensor).
    accuracy : AccuracyMetrics
    truth : TruthAtEstimate
        The association (result rows used, their times, the truth there).
    nees_pos : (N,)
        Position-block NEES per associated step (dof = d); NaN where the covariance is
        degenerate (``details["nees"]["n_degenerate"]``) and everywhere when the estimate has
        no covariance (a plain trajectory).
    nees_state : (N,) or None
        Full-state NEES (dof = len of ``state_slice``) when a true state was given.
    nees_summary : ConsistencySummary
        Of the position NEES (or the full-state NEES when available).
    nis : dict sensor -> NisSummary
    whiteness : dict sensor -> Whiteness
    sigma_pos : (N, d)
        The filter's position standard deviations at the associated steps, m.
    pcrlb_pos_sd : (N,) or None
        sqrt(trace of the PCRLB position block) per associated step, m.
    """

    metrics: dict[str, Any]
    accuracy: AccuracyMetrics
    truth: TruthAtEstimate
    nees_pos: Array
    nees_state: Array | None
    nees_dof: int
    nees_summary: ConsistencySummary
    nis: dict[str, NisSummary]
    whiteness: dict[str, Whiteness]
    sigma_pos: Array
    pcrlb_pos_sd: Array | None = None
    details: dict[str, Any] = field(default_factory=dict)

    @property
    def t(self) -> Array:
        """Times of the associated steps, s."""
        return self.truth.t

    @property
    def error_over_time(self) -> Array:
        """Position error norm per associated step, m."""
        return self.accuracy.error_over_time

    def to_json_dict(self) -> dict[str, Any]:
        """JSON-ready dict: ``{"schema", "metrics": {stable keys}, "details": {...}}``.

        Floats are plain floats; NaN / inf become ``null``. The keys of ``metrics`` are
        :data:`METRIC_KEYS`; ``details`` holds the supporting numbers (per-axis RMSE and bias,
        Gaussian CEPs, NEES / NIS bounds, Ljung-Box p-values) and may grow.
        """
        return {
            "schema": _SCHEMA,
            "metrics": _json_value({k: self.metrics[k] for k in METRIC_KEYS}),
            "details": _json_value(self.details),
        }

    def arrays(self) -> dict[str, Array]:
        """The time-stacked arrays saved by :meth:`save`."""
        out: dict[str, Array] = {
            "t": self.truth.t,
            "row": self.truth.index.astype(np.int64),
            "error": self.accuracy.error,
            "error_over_time": self.accuracy.error_over_time,
            "sigma_pos": self.sigma_pos,
            "nees_pos": self.nees_pos,
        }
        if self.nees_state is not None:
            out["nees_state"] = self.nees_state
        if self.pcrlb_pos_sd is not None:
            out["pcrlb_pos_sd"] = self.pcrlb_pos_sd
        return out

    def save(self, directory: str | os.PathLike[str], *, overwrite: bool = False) -> Path:
        """Write ``metrics.json`` and ``arrays.npz`` into ``directory``, atomically.

        The folder appears complete or not at all (:func:`roboloc.io.atomic.atomic_directory`).
        """
        target = Path(directory)
        with atomic_directory(target, overwrite=overwrite) as tmp:
            (tmp / "metrics.json").write_text(
                json.dumps(self.to_json_dict(), indent=2, allow_nan=False) + "\n",
                encoding="utf-8",
            )
            with open(tmp / "arrays.npz", "wb") as fh:
                np.savez_compressed(fh, **self.arrays())  # type: ignore[arg-type]
        return target


def _block(A: Array, rows: NDArray[np.int64], idx: Any) -> Array:
    """``A[rows][:, idx][:, :, idx]`` for (T, n, n) stacks, gathered in one step (no copy of
    the whole stack)."""
    ii = np.atleast_1d(np.asarray(idx, dtype=np.int64))
    return np.asarray(A[rows[:, None, None], ii[None, :, None], ii[None, None, :]])


def _pos_index(pos_idx: Any, n: int, d: int) -> NDArray[np.int64]:
    idx = np.arange(n)[slice(0, d) if pos_idx is None else pos_idx]
    idx = np.atleast_1d(idx).astype(np.int64)
    if idx.size != d:
        raise ShapeError(
            f"pos_idx: selects {idx.size} state entries but the truth positions have {d} "
            "coordinates"
        )
    return idx


_MAX_LISTED = 20  # degenerate epochs listed by time in details.nees


def _nees_details(
    has_cov: bool,
    full_state: bool,
    dof: int,
    summ: ConsistencySummary,
    nees_pos: Array,
    degenerate: NDArray[np.bool_],
    t_rows: Array,
    rows: NDArray[np.int64],
) -> dict[str, Any]:
    """``details["nees"]``: the summary, and the degenerate epochs (count, first times)."""
    if not has_cov:
        return {"skipped": "no NEES: the estimate has no covariance"}
    bad = np.flatnonzero(degenerate)
    finite = nees_pos[np.isfinite(nees_pos)]
    return {
        "dof": dof,
        "kind": "state" if full_state else "position",
        "mean": summ.mean,
        "lower": summ.lower,
        "upper": summ.upper,
        "in_bounds_frac": summ.in_bounds_frac,
        "position_mean": float(np.mean(finite)) if finite.size else float("nan"),
        "n_steps": int(nees_pos.size),
        "n_degenerate": int(bad.size),
        "degenerate_t": t_rows[bad[:_MAX_LISTED]],
        "degenerate_rows": rows[bad[:_MAX_LISTED]],
    }


def evaluate(
    result: Any,
    truth_t: ArrayLike,
    truth_pos: ArrayLike,
    *,
    truth_yaw: ArrayLike | None = None,
    truth_state: ArrayLike | None = None,
    pos_idx: Any = None,
    state_slice: Any = None,
    angle_indices: Sequence[int] = (),
    align: str = "none",
    method: str = "interpolate",
    max_dt: float | None = None,
    pcrlb: ArrayLike | None = None,
    max_lag: int | None = None,
    prob: float = 0.95,
) -> Evaluation:
    """Evaluate one filter run against its truth.

    Parameters
    ----------
    result : FilterResult
        Output of :func:`~roboloc.filters.run.run_filter` (anything with ``t``, ``mean``,
        ``cov`` and ``traces``; ``cov = None`` for a trajectory without covariances: the NEES
        and the Gaussian CEPs are then NaN and ``details["nees"]`` says why).
    truth_t : array_like, shape (K,)
        Truth times, s (strictly increasing).
    truth_pos : array_like, shape (K, d), d = 2 or 3
        True positions, m.
    truth_yaw : array_like, shape (K,), optional
        True heading, rad (carried in the association).
    truth_state : array_like, shape (K, n), optional
        True full states: enables the full-state NEES (over ``state_slice``).
    pos_idx : slice or index array, optional
        Position entries of the state; default the first d.
    state_slice : slice or index array, optional
        State entries of the full-state NEES; default all.
    angle_indices : sequence of int
        Angle entries of the state (e.g. ``model.motion.angle_indices``): the truth is
        interpolated on the circle and their errors are wrapped to [-pi, pi).
    align : str
        Alignment for the ATE ("none", "translation", "se", "sim").
    method, max_dt :
        Time association (:func:`~roboloc.eval.association.associate`).
    pcrlb : array_like, shape (T, n, n), optional
        PCRLB per result row (:func:`~roboloc.eval.bounds.pcrlb_for_run`); gives
        ``pcrlb_rmse_m`` and ``rmse_over_pcrlb`` (NaN otherwise).
    max_lag : int, optional
        Lags of the whiteness test.
    prob : float
        Probability of the chi-square bounds.

    Returns
    -------
    Evaluation
    """
    mean = np.asarray(result.mean, dtype=np.float64)
    raw_cov = getattr(result, "cov", None)
    cov = None if raw_cov is None else np.asarray(raw_cov, dtype=np.float64)
    n = mean.shape[1]
    tp = np.asarray(truth_pos, dtype=np.float64)
    if tp.ndim != 2:
        raise ShapeError(f"truth_pos: expected shape (K, 2) or (K, 3), got {tp.shape}")
    d = tp.shape[1]
    pidx = _pos_index(pos_idx, n, d)
    ang = tuple(int(i) for i in angle_indices)
    if truth_state is not None:
        ts = np.asarray(truth_state, dtype=np.float64)
        if ts.ndim != 2 or ts.shape[1] != n:
            raise ShapeError(
                f"truth_state: expected shape (K, {n}) (the filter's state dimension), got "
                f"{ts.shape}"
            )
    assoc = associate(
        result.t,
        truth_t,
        tp,
        truth_yaw=truth_yaw,
        truth_state=truth_state,
        angle_indices=ang,
        method=method,
        max_dt=max_dt,
    )
    rows = assoc.index
    est = mean[rows][:, pidx]
    t_rows = np.asarray(result.t, dtype=np.float64)[rows]
    Ppos = None if cov is None else _block(cov, rows, pidx)
    acc = accuracy_metrics(est, assoc.position, cov=Ppos, align=align)
    nan_steps = np.full(rows.size, np.nan)
    nees_pos = nan_steps
    degenerate = np.zeros(rows.size, dtype=bool)
    if Ppos is not None:
        g = nees_guarded(acc.error, Ppos)
        nees_pos, degenerate = g.values, g.degenerate
    nees_state = None
    dof = d
    if assoc.state is not None and cov is not None:
        sidx = np.atleast_1d(np.arange(n)[slice(None) if state_slice is None else state_slice])
        e_all = mean[rows] - assoc.state
        if ang:
            e_all[:, list(ang)] = (e_all[:, list(ang)] + np.pi) % (2.0 * np.pi) - np.pi
        e_full = e_all[:, sidx]
        gs = nees_guarded(e_full, _block(cov, rows, sidx), min_var=0.0)  # mixed units
        nees_state = gs.values
        degenerate = degenerate | gs.degenerate
        summ = consistency_summary(nees_state, int(sidx.size), prob)
        dof = int(sidx.size)
    else:
        summ = consistency_summary(nees_pos, d, prob)
    traces = getattr(result, "traces", {}) or {}
    nis = nis_summaries(traces, prob)
    white: dict[str, Whiteness] = {}
    for name, tr in traces.items():
        if int(np.count_nonzero(tr.accepted)) >= 10:
            try:
                white[name] = innovation_whiteness(
                    tr.innovation, tr.S, accepted=tr.accepted, max_lag=max_lag
                )
            except DataError:  # too few usable (non-degenerate) innovations left
                continue
    pcrlb_rmse = float("nan")
    pcrlb_sd = None
    if pcrlb is not None:
        B = np.asarray(pcrlb, dtype=np.float64)
        want = (mean.shape[0], n, n)
        if B.shape != want:
            raise ShapeError(f"pcrlb: expected shape {want} like result.cov, got {B.shape}")
        Bp = _block(B, rows, pidx)
        pcrlb_rmse = pcrlb_position_rmse(Bp, slice(None))
        pcrlb_sd = np.sqrt(np.trace(Bp, axis1=1, axis2=2))
    metrics: dict[str, Any] = {
        "rmse_m": acc.rmse_m,
        "mean_m": acc.mean_m,
        "median_m": acc.median_m,
        "p95_m": acc.p95_m,
        "max_m": acc.max_m,
        "cep50_m": acc.cep50_m,
        "cep95_m": acc.cep95_m,
        "ate_m": acc.ate_m,
        "rpe_trans_m": float("nan"),
        "rpe_rot_deg": float("nan"),
        "nees_mean": summ.mean,
        "nees_in_bounds_frac": summ.in_bounds_frac,
        "nis_mean": {k: v.mean for k, v in nis.items()},
        "pcrlb_rmse_m": pcrlb_rmse,
        "rmse_over_pcrlb": acc.rmse_m / pcrlb_rmse if pcrlb_rmse > 0 else float("nan"),
        "n_gated": {k: int(getattr(v, "n_gated", 0)) for k, v in traces.items()},
        "runtime_s": float(getattr(result, "runtime_s", float("nan"))),
    }
    details: dict[str, Any] = {
        "filter_name": getattr(result, "filter_name", ""),
        "n_steps": int(rows.size),
        "align": acc.alignment.kind,
        "alignment_matrix": acc.alignment.matrix(),
        "rmse_axis_m": acc.rmse_axis_m,
        "bias_axis_m": acc.bias_axis_m,
        "cep50_gauss_m": acc.cep50_gauss_m,
        "cep95_gauss_m": acc.cep95_gauss_m,
        "nees": _nees_details(
            cov is not None, nees_state is not None, dof, summ, nees_pos, degenerate, t_rows, rows
        ),
        "nis": {
            k: {
                "n": v.n,
                "dof": v.dof,
                "mean": v.mean,
                "lower": v.lower,
                "upper": v.upper,
                "in_bounds_frac": v.in_bounds_frac,
                "n_degenerate": v.n_degenerate,
            }
            for k, v in nis.items()
        },
        "whiteness": {
            k: {
                "n": w.n,
                "bound": w.bound,
                "frac_outside": w.frac_outside,
                "ljung_box_pvalue": w.lb_pvalue,
            }
            for k, w in white.items()
        },
        "prob": prob,
    }
    if Ppos is None:
        sig = np.full((rows.size, d), np.nan)
    else:
        sig = np.sqrt(np.clip(np.diagonal(Ppos, axis1=1, axis2=2), 0.0, None))
    return Evaluation(
        metrics=metrics,
        accuracy=acc,
        truth=assoc,
        nees_pos=nees_pos,
        nees_state=nees_state,
        nees_dof=dof,
        nees_summary=summ,
        nis=nis,
        whiteness=white,
        sigma_pos=sig,
        pcrlb_pos_sd=pcrlb_sd,
        details=details,
    )


@dataclass(frozen=True, eq=False)
class MonteCarloSummary:
    """Consistency and accuracy over M Monte Carlo runs of the same scenario.

    Attributes
    ----------
    n_runs : int
    nees : ConsistencySummary
        Run-averaged NEES per step against the chi-square(M d) / M bounds.
    nees_avg : (T,)
        The run-averaged NEES per step.
    nis : dict sensor -> NisSummary
        Pooled over runs.
    rmse_m : float
        sqrt(mean over runs and steps of |e|^2), m.
    rmse_over_time : (T,)
        sqrt(mean over runs of |e_k|^2) per step, m.
    pcrlb_rmse_m, rmse_over_pcrlb : float
        From the runs' PCRLBs (NaN if none were given).
    """

    n_runs: int
    nees: ConsistencySummary
    nees_avg: Array
    nis: dict[str, NisSummary]
    rmse_m: float
    rmse_over_time: Array
    pcrlb_rmse_m: float
    rmse_over_pcrlb: float


def monte_carlo_summary(
    evaluations: Sequence[Evaluation],
    results: Sequence[Any] | None = None,
    prob: float = 0.95,
) -> MonteCarloSummary:
    """Combine the evaluations of M runs (same number of associated steps each).

    ``results`` (the runs' FilterResults) gives the pooled NIS per sensor.
    """
    if not evaluations:
        raise ConfigError("evaluations: expected at least one run")
    lens = {e.nees_pos.shape[0] for e in evaluations}
    if len(lens) != 1:
        raise ShapeError(f"evaluations: runs have different numbers of steps {sorted(lens)}")
    use_state = all(e.nees_state is not None for e in evaluations)
    series: list[Array] = [
        e.nees_state if (use_state and e.nees_state is not None) else e.nees_pos
        for e in evaluations
    ]
    vals = np.stack(series)
    dof = evaluations[0].nees_dof if use_state else evaluations[0].accuracy.error.shape[1]
    summ = consistency_summary(vals, dof, prob)
    sq = np.stack([np.sum(e.accuracy.error**2, axis=1) for e in evaluations])
    nis = nis_summaries(list(results), prob) if results is not None else {}
    bound = [e.metrics["pcrlb_rmse_m"] for e in evaluations]
    finite = all(np.isfinite(bound))
    b = float(np.sqrt(np.mean(np.square(bound)))) if finite else float("nan")
    rmse = float(np.sqrt(np.mean(sq)))
    return MonteCarloSummary(
        n_runs=len(evaluations),
        nees=summ,
        nees_avg=vals.mean(axis=0),
        nis=nis,
        rmse_m=rmse,
        rmse_over_time=np.sqrt(sq.mean(axis=0)),
        pcrlb_rmse_m=b,
        rmse_over_pcrlb=rmse / b if b > 0 else float("nan"),
    )
