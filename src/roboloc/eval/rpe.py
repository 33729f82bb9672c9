"""Relative pose error (RPE): the drift of an estimate over a fixed distance or time.

For associated poses Q_k (reference) and P_k (estimate) in SE(3) and a pair of steps (i, j),
the error pose is (Sturm et al., "A benchmark for the evaluation of RGB-D SLAM systems",
IROS 2012; ``evo``'s RPE)

    E_ij = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j),

whose translation norm ``|t(E_ij)| = |R_Pi' (p_j - p_i) - R_Qi' (q_j - q_i)|`` (m) is the
translation RPE, and whose rotation angle (deg) is the rotation RPE. Without headings the
rotations are the identity and the translation RPE is the difference of the displacements in
the world frame. Pairs are consecutive: starting at step 0, the next step is the first at
which the reference has travelled ``delta`` metres along its path (``--delta 1m``, evo's
``--delta_unit m --pairs_from_reference``) or ``delta`` seconds have passed (``--delta 0.5s``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from roboloc.errors import ConfigError, ShapeError
from roboloc.eval.trajectory import rotations

__all__ = [
    "DELTA_UNITS",
    "Delta",
    "RelativePoseError",
    "parse_delta",
    "relative_pose_error",
    "rpe_pairs",
]

Array = NDArray[np.float64]

#: Units of ``delta``: metres along the reference path, seconds, or frames (steps; evo's
#: default unit, kept for comparisons).
DELTA_UNITS = {"m": "m", "s": "s", "f": "f"}

_TIME_RTOL = 1e-9  # sample times written in decimal: 0.1 + 0.4 may read 0.49999999999999994


@dataclass(frozen=True)
class Delta:
    """A pair spacing: ``value`` metres (``"m"``), seconds (``"s"``) or frames (``"f"``)."""

    value: float
    unit: str

    def __str__(self) -> str:
        return f"{self.value:g}{self.unit}"


def parse_delta(text: str | float, unit: str | None = None) -> Delta:
    """``"1m"``, ``"0.5s"``, ``"10f"`` or a number with ``unit`` (default metres).

    Raises
    ------
    ConfigError
        Not a positive number with one of the units m, s, f (the message names ``--delta``).
    """
    s = f"{float(text)!r}" if isinstance(text, (int, float)) else str(text).strip().lower()
    m = re.fullmatch(r"([0-9]*\.?[0-9]+(?:e[+-]?[0-9]+)?)\s*([a-z]*)", s)
    if m is None:
        raise ConfigError(
            f"--delta: expected a positive number with a unit, like 1m or 0.5s; got {text!r}"
        )
    value = float(m.group(1))
    u = m.group(2) or (unit or "m")
    if m.group(2) and unit is not None and u != unit:
        raise ConfigError(f"--delta: {text!r} has the unit {u!r} but the unit {unit!r} is given")
    if u not in DELTA_UNITS:
        raise ConfigError(
            f"--delta: unknown unit {u!r} in {text!r}; expected m (metres), s (seconds) or f "
            "(frames)"
        )
    if not value > 0 or (u == "f" and value != int(value)):
        raise ConfigError(f"--delta: expected a positive spacing, got {text!r}")
    return Delta(value, u)


def rpe_pairs(t: ArrayLike, ref_position: ArrayLike, delta: Delta) -> NDArray[np.int64]:
    """Consecutive pairs (i, j) of steps ``delta`` apart along the reference.

    Parameters
    ----------
    t : array_like, shape (N,)
        Times of the associated steps, s.
    ref_position : array_like, shape (N, d)
        Reference positions at those steps, m.
    delta : Delta
        ``"m"``: j is the first step after i where the path length travelled since i reaches
        ``delta.value`` (the path restarts at j); ``"s"``: the first step with
        t_j - t_i >= delta.value; ``"f"``: j = i + delta.value.

    Returns
    -------
    ndarray of int, shape (K, 2)
    """
    tt = np.asarray(t, dtype=np.float64)
    p = np.asarray(ref_position, dtype=np.float64)
    if p.ndim != 2 or p.shape[0] != tt.shape[0]:
        raise ShapeError(
            f"rpe_pairs: expected t (N,) and positions (N, d), got {tt.shape}, {p.shape}"
        )
    n = tt.shape[0]
    ids = [0] if n else []
    if delta.unit == "f":
        ids = list(range(0, n, int(delta.value)))
    elif delta.unit == "m":
        step = np.linalg.norm(np.diff(p, axis=0), axis=1)
        acc = 0.0
        for k in range(1, n):
            acc += float(step[k - 1])
            if acc >= delta.value:
                ids.append(k)
                acc = 0.0
    elif delta.unit == "s":
        start = tt[0] if n else 0.0
        tol = _TIME_RTOL * max(abs(delta.value), 1.0)
        for k in range(1, n):
            if tt[k] - start >= delta.value - tol:
                ids.append(k)
                start = tt[k]
    else:
        raise ConfigError(f"--delta: unknown unit {delta.unit!r}; expected m or s")
    a = np.asarray(ids, dtype=np.int64)
    return np.column_stack([a[:-1], a[1:]]) if a.size > 1 else np.zeros((0, 2), dtype=np.int64)


def _angle(R: Array) -> Array:
    """Rotation angles (rad) of a stack (K, 3, 3): atan2(|axis| sin, cos), accurate near 0 and
    pi (arccos of the trace is not)."""
    tr = np.trace(R, axis1=1, axis2=2)
    v = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], 1)
    return np.asarray(np.arctan2(0.5 * np.linalg.norm(v, axis=1), 0.5 * (tr - 1.0)))


@dataclass(frozen=True, eq=False)
class RelativePoseError:
    """Translation (and rotation) RPE of one estimate.

    Attributes
    ----------
    delta : Delta
    pairs : (K, 2) int
        Steps of the associated trajectories that were compared.
    trans : (K,) m
        |t(E_ij)| per pair.
    rot_deg : (K,) deg or None
        Rotation angle of E_ij per pair (None without headings on both trajectories).
    """

    delta: Delta
    pairs: NDArray[np.int64]
    trans: Array
    rot_deg: Array | None

    @staticmethod
    def _stats(v: Array) -> dict[str, float]:
        return {
            "rmse": float(np.sqrt(np.mean(v**2))),
            "mean": float(np.mean(v)),
            "median": float(np.median(v)),
            "max": float(np.max(v)),
        }

    @property
    def trans_rmse_m(self) -> float:
        """sqrt(mean |t(E)|^2), m (evo's RPE rmse)."""
        return float(np.sqrt(np.mean(self.trans**2)))

    @property
    def rot_rmse_deg(self) -> float:
        """sqrt(mean angle(E)^2), deg; NaN without headings."""
        if self.rot_deg is None:
            return float("nan")
        return float(np.sqrt(np.mean(self.rot_deg**2)))

    def to_dict(self) -> dict[str, Any]:
        """Summary for ``metrics.json``: delta, number of pairs, rmse / mean / median / max."""
        out: dict[str, Any] = {
            "delta": self.delta.value,
            "delta_unit": self.delta.unit,
            "pairs_from": "reference",
            "n_pairs": int(self.pairs.shape[0]),
            "trans_m": self._stats(self.trans),
        }
        out["rot_deg"] = None if self.rot_deg is None else self._stats(self.rot_deg)
        return out


def relative_pose_error(
    t: ArrayLike,
    ref_position: ArrayLike,
    est_position: ArrayLike,
    delta: Delta,
    *,
    ref_quat: ArrayLike | None = None,
    est_quat: ArrayLike | None = None,
) -> RelativePoseError | str:
    """RPE of associated trajectories (same steps), or the reason there is none.

    Parameters
    ----------
    t : array_like, shape (N,)
        Times of the associated steps, s.
    ref_position, est_position : array_like, shape (N, d)
        Reference and estimated positions at those steps, m (d = 2: z = 0).
    delta : Delta
        Pair spacing (:func:`rpe_pairs`, chosen on the reference).
    ref_quat, est_quat : array_like, shape (N, 4), optional
        Orientations (qx, qy, qz, qw). With both, E uses them and the rotation RPE is given;
        otherwise both rotations are the identity (world-frame displacements).

    Returns
    -------
    RelativePoseError, or str
        The reason when no pair is ``delta`` apart (trajectory too short).
    """
    q = np.asarray(ref_position, dtype=np.float64)
    p = np.asarray(est_position, dtype=np.float64)
    if q.shape != p.shape or q.ndim != 2 or q.shape[1] not in (2, 3):
        raise ShapeError(
            f"relative_pose_error: expected positions of equal shape (N, 2|3), got {q.shape}, "
            f"{p.shape}"
        )
    n = q.shape[0]
    pairs = rpe_pairs(t, q, delta)
    if pairs.shape[0] == 0:
        return f"no RPE: no two poses {delta} apart along the reference ({n} poses)"
    q3 = np.zeros((n, 3))
    p3 = np.zeros((n, 3))
    q3[:, : q.shape[1]] = q
    p3[:, : p.shape[1]] = p
    heading = ref_quat is not None and est_quat is not None
    RQ = rotations(np.asarray(ref_quat) if heading else None, n)
    RP = rotations(np.asarray(est_quat) if heading else None, n)
    i, j = pairs[:, 0], pairs[:, 1]
    RQi_t = np.swapaxes(RQ[i], 1, 2)
    RPi_t = np.swapaxes(RP[i], 1, 2)
    tq = np.einsum("kab,kb->ka", RQi_t, q3[j] - q3[i])
    tp = np.einsum("kab,kb->ka", RPi_t, p3[j] - p3[i])
    RQrel = RQi_t @ RQ[j]
    trans = np.linalg.norm(np.einsum("kba,kb->ka", RQrel, tp - tq), axis=1)
    rot = None
    if heading:
        RE = np.swapaxes(RQrel, 1, 2) @ (RPi_t @ RP[j])
        rot = np.degrees(_angle(RE))
    return RelativePoseError(delta, pairs, trans, rot)
