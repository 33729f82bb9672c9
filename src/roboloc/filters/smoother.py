"""Rauch-Tung-Striebel fixed-interval smoothing of a Gaussian filter run.

The filter (KF, EKF or UKF) runs forward and stores, per epoch k, the filtered moments
(m_k, P_k), the predicted ones (m_{k|k-1}, P_{k|k-1}) and the cross covariance
C_k = Cov(x_{k-1}, x_k | D_{k-1}) in a :class:`~roboloc.core.result.FilterResult`. The backward
pass below needs nothing else, so one function smooths all three filters (the generic
Gaussian RTS recursion of Särkkä, *Bayesian Filtering and Smoothing*, 2013, for the KF
C = P F^T, for the EKF the linearised P F^T, for the UKF the sigma-point cross covariance)::

    G_k     = C_{k+1} P_{k+1|k}^-1
    m^s_k   = m_k + G_k (m^s_{k+1} - m_{k+1|k})
    P^s_k   = P_k + G_k (P^s_{k+1} - P_{k+1|k}) G_k^T

The smoothed estimate at k conditions on every measurement D_T, past and future.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
from numpy.typing import NDArray

from roboloc.core.result import FilterResult
from roboloc.errors import ModelError, ShapeError

__all__ = ["SmoothedResult", "rts_smooth"]

Array = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class SmoothedResult:
    """Output of :func:`rts_smooth`.

    Attributes
    ----------
    t : (T,) epoch times, s
    mean : (T, n) smoothed means E[x_k | D_T]
    cov : (T, n, n) smoothed covariances Cov(x_k | D_T)
    gain : (T-1, n, n) smoother gains G_k, k = 0 .. T-2
    """

    t: Array
    mean: Array
    cov: Array
    gain: Array


def _gain(C: Array, P_pred: Array) -> Array:
    """G = C P_pred^-1 via a solve (P_pred symmetric); least squares if P_pred is singular."""
    try:
        return np.asarray(sla.solve(P_pred, C.T, assume_a="pos", check_finite=False).T)
    except (np.linalg.LinAlgError, sla.LinAlgError):
        return np.asarray(np.linalg.lstsq(P_pred, C.T, rcond=None)[0].T)


def rts_smooth(result: FilterResult, *, angle_indices: Sequence[int] = ()) -> SmoothedResult:
    """Rauch-Tung-Striebel smoother over a Gaussian filter's :class:`FilterResult`.

    Parameters
    ----------
    result : FilterResult
        A run of a smoothable filter (``KalmanFilter``, ``ExtendedKalmanFilter``,
        ``UnscentedKalmanFilter``): ``mean (T, n)``, ``cov (T, n, n)``, ``mean_pred``,
        ``cov_pred`` and ``cross (T, n, n)`` with ``cross[k] = Cov(x_{k-1}, x_k | D_{k-1})``.
        Where ``cross[k+1]`` is NaN because epoch k+1 has the same time as epoch k (dt = 0, no
        prediction), the prediction is the identity and C = P_k is used.
    angle_indices : sequence of int
        State entries that are angles (rad); the difference m^s_{k+1} - m_{k+1|k} is wrapped
        to [-pi, pi) and the smoothed angles are wrapped too.

    Returns
    -------
    SmoothedResult
        Smoothed means (T, n), covariances (T, n, n) and gains (T-1, n, n).

    Raises
    ------
    ModelError
        The result has no cross covariance at an epoch with dt > 0: the filter that produced
        it (e.g. a particle or grid filter) cannot be RTS-smoothed.
    ShapeError
        Inconsistent array shapes in ``result``.
    """
    t = np.asarray(result.t, dtype=np.float64)
    mean = np.asarray(result.mean, dtype=np.float64)
    cov = np.asarray(result.cov, dtype=np.float64)
    mean_p = np.asarray(result.mean_pred, dtype=np.float64)
    cov_p = np.asarray(result.cov_pred, dtype=np.float64)
    cross = np.asarray(result.cross, dtype=np.float64)
    if mean.ndim != 2:
        raise ShapeError(f"result.mean: expected shape (T, n), got {mean.shape}")
    T, n = mean.shape
    if T < 1:
        raise ShapeError("result.mean: expected at least one epoch, got T=0")
    for name, a, shape in (
        ("t", t, (T,)),
        ("cov", cov, (T, n, n)),
        ("mean_pred", mean_p, (T, n)),
        ("cov_pred", cov_p, (T, n, n)),
        ("cross", cross, (T, n, n)),
    ):
        if a.shape != shape:
            raise ShapeError(f"result.{name}: expected shape {shape}, got {a.shape}")
    idx = [int(i) for i in angle_indices]
    for i in idx:
        if not 0 <= i < n:
            raise ShapeError(f"angle_indices: index {i} out of range for state dimension {n}")

    no_cross: NDArray[np.bool_] = np.asarray(np.isnan(cross).any(axis=(1, 2)))
    same_time = np.r_[False, np.diff(t) == 0.0]
    bad = np.flatnonzero(no_cross & ~same_time)
    bad = bad[bad > 0]  # cross[0] (prior -> first epoch) is never used
    if bad.size:
        k1 = int(bad[0])
        raise ModelError(
            f"result: no cross covariance at row {k1} (t={t[k1]:.6f} s, "
            f"dt={t[k1] - t[k1 - 1]:.6g} s); filter {result.filter_name or '?'!r} is not "
            "smoothable; use KalmanFilter, ExtendedKalmanFilter or UnscentedKalmanFilter"
        )

    ms = np.empty_like(mean)
    Ps = np.empty_like(cov)
    gains = np.empty((max(T - 1, 0), n, n))
    ms[-1] = mean[-1]
    Ps[-1] = cov[-1]
    for k in range(T - 2, -1, -1):
        # dt == 0 (no cross stored): the epoch's prediction is the identity, C = P_k
        C = cov[k] if no_cross[k + 1] else cross[k + 1]
        G = _gain(C, cov_p[k + 1])
        d = ms[k + 1] - mean_p[k + 1]
        if idx:
            d[idx] = (d[idx] + np.pi) % (2.0 * np.pi) - np.pi
        ms[k] = mean[k] + G @ d
        if idx:
            ms[k, idx] = (ms[k, idx] + np.pi) % (2.0 * np.pi) - np.pi
        P = cov[k] + G @ (Ps[k + 1] - cov_p[k + 1]) @ G.T
        Ps[k] = 0.5 * (P + P.T)
        gains[k] = G
    return SmoothedResult(t=t.copy(), mean=ms, cov=Ps, gain=gains)
