"""Time association of an estimate with a truth trajectory, and trajectory alignment.

Before errors can be computed, the truth must be known at the estimate's times. This module
interpolates (or picks the nearest sample of) a truth trajectory at the estimate times, keeping
only the times where both overlap, and optionally aligns the estimated positions onto the truth
with a translation, a rigid motion (SE(2) / SE(3), Umeyama without scale) or a similarity
(Sim(3), Umeyama with scale), as `evo`'s APE does before computing the ATE.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from roboloc.errors import ConfigError, DataError, ShapeError, TimeOrderError

__all__ = [
    "ALIGN_KINDS",
    "Alignment",
    "TruthAtEstimate",
    "align_positions",
    "associate",
    "interpolate_states",
    "match_nearest",
    "umeyama",
]

Array = NDArray[np.float64]

#: Accepted ``align`` values and their canonical names.
ALIGN_KINDS = {
    "none": "none",
    "translation": "translation",
    "se": "se",
    "se2": "se",
    "se3": "se",
    "rigid": "se",
    "sim": "sim",
    "sim3": "sim",
}


def _wrap(a: Array) -> Array:
    return np.asarray((a + np.pi) % (2.0 * np.pi) - np.pi)


def _times(t: ArrayLike, name: str) -> Array:
    a = np.asarray(t, dtype=np.float64)
    if a.ndim != 1 or a.size == 0:
        raise ShapeError(f"{name}: expected times of shape (K,) with K >= 1, got {a.shape}")
    bad = np.flatnonzero(~np.isfinite(a))
    if bad.size:
        i = int(bad[0])
        raise DataError(f"{name}: time at row {i} is not finite ({a[i]}); times must be finite")
    return a


def _finite_rows(a: Array, name: str) -> None:
    bad = np.flatnonzero(~np.all(np.isfinite(a.reshape(a.shape[0], -1)), axis=1))
    if bad.size:
        i = int(bad[0])
        raise DataError(
            f"{name}: row {i} is not finite ({np.asarray(a[i]).tolist()}); "
            f"{bad.size} non-finite row(s) in total"
        )


def _span(t: Array) -> str:
    return f"[{t[0]:.6f}, {t[-1]:.6f}] s"


def interpolate_states(
    t_query: ArrayLike,
    t: ArrayLike,
    values: ArrayLike,
    angle_indices: Sequence[int] = (),
) -> Array:
    """Linear interpolation of time-stacked values, angles on the circle.

    Parameters
    ----------
    t_query : array_like, shape (N,)
        Query times inside ``[t[0], t[-1]]``, s.
    t : array_like, shape (K,)
        Strictly increasing sample times, s.
    values : array_like, shape (K, d)
        Samples (e.g. true positions, m, or full true states).
    angle_indices : sequence of int
        Columns that are angles (rad): interpolated along the shorter arc and wrapped to
        [-pi, pi).

    Returns
    -------
    ndarray, shape (N, d)
    """
    tq = np.asarray(t_query, dtype=np.float64)
    tt = np.asarray(t, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    if v.ndim == 1:
        v = v[:, None]
    if tt.size == 1:
        return np.repeat(v[:1], tq.shape[0], axis=0)
    j = np.clip(np.searchsorted(tt, tq, side="right") - 1, 0, tt.size - 2)
    w = ((tq - tt[j]) / (tt[j + 1] - tt[j]))[:, None]
    lo, hi = v[j], v[j + 1]
    d = hi - lo
    idx = list(angle_indices)
    if idx:
        d[:, idx] = _wrap(d[:, idx])
    out = lo + w * d
    if idx:
        out[:, idx] = _wrap(out[:, idx])
    return np.asarray(out)


@dataclass(frozen=True, eq=False)
class TruthAtEstimate:
    """The truth at the estimate times where both overlap.

    Attributes
    ----------
    index : (N,) int
        Rows of the estimate that were associated (0-based, increasing).
    t : (N,) s
        Their times.
    position : (N, d) m
        True positions at those times.
    yaw : (N,) rad or None
        True yaw at those times (interpolated on the circle), if given.
    state : (N, n) or None
        True full states at those times, if given.
    dt : (N,) s
        |t_estimate - t_truth sample| for ``method="nearest"``; 0 for interpolation.
    """

    index: NDArray[np.int64]
    t: Array
    position: Array
    yaw: Array | None = None
    state: Array | None = None
    dt: Array | None = None


def associate(
    t_est: ArrayLike,
    t_truth: ArrayLike,
    truth_pos: ArrayLike,
    *,
    truth_yaw: ArrayLike | None = None,
    truth_state: ArrayLike | None = None,
    angle_indices: Sequence[int] = (),
    method: str = "interpolate",
    max_dt: float | None = None,
) -> TruthAtEstimate:
    """Truth at the estimate times (only where both overlap in time).

    Parameters
    ----------
    t_est : array_like, shape (T,)
        Estimate times (non-decreasing), s.
    t_truth : array_like, shape (K,)
        Truth times (strictly increasing), s.
    truth_pos : array_like, shape (K, 2) or (K, 3)
        True positions, m; must be finite.
    truth_yaw : array_like, shape (K,), optional
        True heading, rad; interpolated on the circle.
    truth_state : array_like, shape (K, n), optional
        True full states (for the full-state NEES); ``angle_indices`` are its angle columns.
    angle_indices : sequence of int
        Angle columns of ``truth_state``.
    method : {"interpolate", "nearest"}
        Linear interpolation of the truth to the estimate times, keeping estimate times inside
        ``[t_truth[0], t_truth[-1]]``; or the nearest truth sample, keeping pairs with
        ``|dt| <= max_dt``.
    max_dt : float, optional
        Largest time difference for ``"nearest"`` (s); default: half the median truth period.

    Returns
    -------
    TruthAtEstimate

    Raises
    ------
    DataError
        Non-finite truth; the truth does not overlap the estimate in time (the message names
        both time spans); no pair within ``max_dt``.
    ShapeError, TimeOrderError, ConfigError
        Mismatched lengths / dimensions, unsorted truth times, an unknown ``method``.
    """
    te = _times(t_est, "t_est")
    tt = _times(t_truth, "t_truth")
    pos = np.asarray(truth_pos, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] not in (2, 3) or pos.shape[0] != tt.shape[0]:
        raise ShapeError(
            f"truth_pos: expected shape ({tt.shape[0]}, 2) or ({tt.shape[0]}, 3) to match "
            f"t_truth, got {pos.shape}"
        )
    _finite_rows(pos, "truth_pos")
    back = np.flatnonzero(np.diff(tt) <= 0)
    if back.size:
        i = int(back[0]) + 1
        raise TimeOrderError(
            f"t_truth row {i}: t={tt[i]:.6f} s does not follow t={tt[i - 1]:.6f} s; truth times "
            "must be strictly increasing"
        )
    if np.any(np.diff(te) < 0):
        i = int(np.flatnonzero(np.diff(te) < 0)[0]) + 1
        raise TimeOrderError(
            f"t_est row {i}: t={te[i]:.6f} s precedes t={te[i - 1]:.6f} s; estimate times must "
            "be non-decreasing"
        )
    yaw = None
    if truth_yaw is not None:
        yaw = np.asarray(truth_yaw, dtype=np.float64)
        if yaw.shape != tt.shape:
            raise ShapeError(f"truth_yaw: expected shape {tt.shape} like t_truth, got {yaw.shape}")
        _finite_rows(yaw[:, None], "truth_yaw")
    state = None
    if truth_state is not None:
        state = np.asarray(truth_state, dtype=np.float64)
        if state.ndim != 2 or state.shape[0] != tt.shape[0]:
            raise ShapeError(
                f"truth_state: expected shape ({tt.shape[0]}, n) to match t_truth, got "
                f"{state.shape}"
            )
        _finite_rows(state, "truth_state")

    if method == "interpolate":
        keep = np.flatnonzero((te >= tt[0]) & (te <= tt[-1]))
        if keep.size == 0:
            raise DataError(
                f"truth: the truth spans {_span(tt)} and the estimate spans {_span(te)}; they do "
                "not overlap in time, so no error can be computed (same clock?)"
            )
        tq = te[keep]
        p = interpolate_states(tq, tt, pos)
        y = None if yaw is None else interpolate_states(tq, tt, yaw[:, None], (0,))[:, 0]
        s = None if state is None else interpolate_states(tq, tt, state, angle_indices)
        return TruthAtEstimate(keep.astype(np.int64), tq, p, y, s, np.zeros(keep.size))
    if method == "nearest":
        if max_dt is None:
            max_dt = 0.5 * float(np.median(np.diff(tt))) if tt.size > 1 else 0.0
        if not (np.isfinite(max_dt) and max_dt >= 0):
            raise ConfigError(f"max_dt: expected a finite time >= 0 s, got {max_dt}")
        j = np.clip(np.searchsorted(tt, te), 0, tt.size - 1)
        jm = np.clip(j - 1, 0, tt.size - 1)
        pick = np.where(np.abs(tt[jm] - te) <= np.abs(tt[j] - te), jm, j)
        dt = np.abs(tt[pick] - te)
        keep = np.flatnonzero(dt <= max_dt)
        if keep.size == 0:
            raise DataError(
                f"truth: no truth sample within max_dt={max_dt:.6f} s of any estimate time; "
                f"the truth spans {_span(tt)} and the estimate spans {_span(te)}"
            )
        k = pick[keep]
        return TruthAtEstimate(
            keep.astype(np.int64),
            te[keep],
            pos[k],
            None if yaw is None else yaw[k],
            None if state is None else state[k],
            dt[keep],
        )
    raise ConfigError(f"method: expected 'interpolate' or 'nearest', got {method!r}")


def match_nearest(
    t_est: ArrayLike, t_ref: ArrayLike, max_diff: float
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Nearest-timestamp pairs of two trajectories, as ``evo``'s ``associate_trajectories``.

    Every time of the *shorter* trajectory (the estimate on a tie) is paired with the nearest
    time of the longer one, and kept when they differ by at most ``max_diff``; a time halfway
    between two takes the earlier. Add a time offset to ``t_est`` before calling.

    Parameters
    ----------
    t_est, t_ref : array_like, shape (N,), (K,)
        Increasing times, s.
    max_diff : float
        Largest accepted |t_est - t_ref|, s (evo's ``--t_max_diff``, default there 0.01 s).

    Returns
    -------
    (ie, ir) : two int arrays of equal length
        Matched rows of the estimate and of the reference, ``ie`` increasing.

    Raises
    ------
    ConfigError
        ``max_diff`` negative or not finite.
    DataError
        No pair within ``max_diff`` (the message names ``--t-max-diff``, ``--t-offset`` and
        both time spans).
    """
    te = _times(t_est, "t_est")
    tr = _times(t_ref, "t_ref")
    if not (np.isfinite(max_diff) and max_diff >= 0):
        raise ConfigError(f"--t-max-diff: expected a finite time >= 0 s, got {max_diff}")
    short, long_ = (te, tr) if te.size <= tr.size else (tr, te)
    # evo's rule to the last rounding: times beyond either end by more than max_diff are out;
    # past the last time the insertion index is clamped to it (a negative "upper" difference)
    inside = (short >= long_[0] - max_diff) & (short <= long_[-1] + max_diff)
    j = np.clip(np.searchsorted(long_, short, side="right"), 0, long_.size - 1)
    ub = long_[j] - short
    lb = np.where(j > 0, short - long_[np.maximum(j - 1, 0)], np.inf)
    take_ub = inside & (ub <= max_diff) & (ub < lb)
    take_lb = inside & ~take_ub & (lb <= max_diff) & (lb <= ub)
    pick = np.where(take_ub, j, j - 1)
    keep = np.flatnonzero(take_ub | take_lb)
    if keep.size == 0:
        raise DataError(
            f"--t-max-diff {max_diff:g} s: no estimate time is that close to a reference time; "
            f"the estimate spans {_span(te)} and the reference {_span(tr)} (same clock? try "
            "--t-offset)"
        )
    a, b = keep.astype(np.int64), pick[keep].astype(np.int64)
    return (a, b) if te.size <= tr.size else (b, a)


@dataclass(frozen=True, eq=False)
class Alignment:
    """A similarity transform p_truth ~= scale * rotation @ p_est + translation.

    Attributes
    ----------
    kind : {"none", "translation", "se", "sim"}
    rotation : (d, d)
    translation : (d,) m
    scale : float
    """

    kind: str
    rotation: Array
    translation: Array
    scale: float = 1.0

    def apply(self, p: ArrayLike) -> Array:
        """Transform positions ``p (N, d)``."""
        q = np.asarray(p, dtype=np.float64)
        return np.asarray(self.scale * q @ self.rotation.T + self.translation)

    def matrix(self) -> Array:
        """Homogeneous (d+1, d+1) matrix [[s R, t], [0, 1]]."""
        d = self.rotation.shape[0]
        out = np.eye(d + 1)
        out[:d, :d] = self.scale * self.rotation
        out[:d, d] = self.translation
        return out


def umeyama(src: ArrayLike, dst: ArrayLike, *, with_scale: bool = False) -> Alignment:
    """Least-squares similarity (or rigid) transform mapping ``src`` onto ``dst`` (Umeyama 1991).

    Minimises sum_i |dst_i - (s R src_i + t)|^2 over rotations R (det R = +1), translations t
    and (``with_scale``) the scale s > 0.

    Parameters
    ----------
    src, dst : array_like, shape (N, d)
        Corresponding points (N >= 2, d = 2 or 3), m.
    with_scale : bool
        Estimate the scale (Sim(d)); otherwise s = 1 (SE(d)).

    Returns
    -------
    Alignment
    """
    x = np.asarray(src, dtype=np.float64)
    y = np.asarray(dst, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 2 or x.shape[0] < 2:
        raise ShapeError(
            f"umeyama: expected src and dst of equal shape (N >= 2, d), got {x.shape}, {y.shape}"
        )
    n, d = x.shape
    mx, my = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mx, y - my
    sigma_x = float(np.sum(xc**2) / n)
    cov = yc.T @ xc / n
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(d)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[-1, -1] = -1.0
    R = U @ S @ Vt
    if with_scale:
        if sigma_x <= 0.0:
            raise DataError("umeyama: all source points coincide; the scale is undetermined")
        s = float(np.trace(np.diag(D) @ S) / sigma_x)
    else:
        s = 1.0
    t = my - s * R @ mx
    return Alignment("sim" if with_scale else "se", R, t, s)


def align_positions(est: ArrayLike, truth: ArrayLike, kind: str = "none") -> Alignment:
    """The transform of kind ``kind`` that best maps estimated positions onto the truth.

    Parameters
    ----------
    est, truth : array_like, shape (N, d)
        Associated estimated and true positions, m.
    kind : {"none", "translation", "se" (= "se2", "se3", "rigid"), "sim" (= "sim3")}
        "translation" matches the centroids; "se" is the rigid Umeyama fit, "sim" adds a scale.

    Returns
    -------
    Alignment
    """
    if kind not in ALIGN_KINDS:
        raise ConfigError(f"align: expected one of {sorted(ALIGN_KINDS)}, got {kind!r}")
    k = ALIGN_KINDS[kind]
    e = np.asarray(est, dtype=np.float64)
    g = np.asarray(truth, dtype=np.float64)
    if e.shape != g.shape or e.ndim != 2:
        raise ShapeError(
            f"align: expected est and truth of equal shape (N, d), got {e.shape}, {g.shape}"
        )
    d = e.shape[1]
    if k == "none":
        return Alignment("none", np.eye(d), np.zeros(d))
    if k == "translation":
        return Alignment("translation", np.eye(d), g.mean(axis=0) - e.mean(axis=0))
    return umeyama(e, g, with_scale=(k == "sim"))
