"""Maximum-likelihood Q and R of a linear-Gaussian model from measurements alone (EM).

Section V of the paper establishes the process error ``e_r`` (Q, Table II: ``Q = E[e_r^2]``)
and the measurement error ``e_m`` (R = E[e_m^2]) against a reference measurement system.
When no reference is available, Q and R can still be estimated by maximum likelihood from the
measurements themselves, for a linear-Gaussian model
``x_{t+1} = F x_t + w_t, w_t ~ N(0, Q)``, ``z_t = H x_t + v_t, v_t ~ N(0, R)``
(eq. 7 and 8 in matrix form), with the expectation-maximisation algorithm of Shumway & Stoffer
(1982): the E-step is a Kalman filter and Rauch-Tung-Striebel smoother, the M-step the closed
form update of Q and R from the smoothed moments. The E-step runs on the library's engine: the
model becomes a :class:`~roboloc.core.StateSpaceModel` (``LinearMotion(F, Q)``, one
``LinearSensor(H, R)``), :func:`~roboloc.filters.run_filter` runs the
:class:`~roboloc.filters.KalmanFilter` over the measurements and
:func:`~roboloc.filters.rts_smooth` smooths its result (the lag-one covariances come from the
smoother gains); there is no private filter here. This is what :meth:`pykalman.KalmanFilter.em`
does, but :func:`em_qr` returns a **new** model and the log-likelihood history instead of
overwriting the filter in place; optional constraints keep Q or R fixed or diagonal.
Asymptotic standard errors of the diagonal entries come from the observed information
(:func:`qr_standard_errors`).

Conventions follow pykalman: ``x0, P0`` are the mean and covariance of the *first* state
``x_0``, which is measured by ``z_0`` (no prediction before the first update).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from roboloc.core import Gaussian, StateSpaceModel, Stream
from roboloc.core.result import FilterResult
from roboloc.core.validate import as_covariance, as_matrix, as_vector
from roboloc.errors import ConfigError, DataError, ShapeError
from roboloc.filters import KalmanFilter, rts_smooth, run_filter
from roboloc.models.base import LinearMotion, LinearSensor

__all__ = [
    "EMResult",
    "LinearGaussianSSM",
    "em_qr",
    "kalman_loglik",
    "kalman_smooth",
    "qr_standard_errors",
]

Array = NDArray[np.float64]

#: Name of the measurement stream in the engine model.
_SENSOR = "z"


@dataclass(frozen=True, eq=False)
class LinearGaussianSSM:
    """Time-invariant linear-Gaussian state-space model (paper eq. 7-8, matrix form).

    Parameters
    ----------
    F : array_like (n, n)
        Transition matrix (Phi in eq. 7).
    H : array_like (m, n)
        Measurement matrix.
    Q : array_like (n, n)
        Process noise covariance (state units^2).
    R : array_like (m, m)
        Measurement noise covariance (measurement units^2).
    x0 : array_like (n,)
        Mean of the first state.
    P0 : array_like (n, n)
        Covariance of the first state.
    """

    F: Array
    H: Array
    Q: Array
    R: Array
    x0: Array
    P0: Array

    def __post_init__(self) -> None:
        F = as_matrix(np.atleast_2d(np.asarray(self.F, dtype=np.float64)), "F")
        n = F.shape[0]
        if F.shape != (n, n):
            raise ShapeError(f"F: expected a square matrix, got {F.shape}")
        H = as_matrix(np.atleast_2d(np.asarray(self.H, dtype=np.float64)), "H", (None, n))
        m = H.shape[0]
        object.__setattr__(self, "F", F)
        object.__setattr__(self, "H", H)
        object.__setattr__(self, "Q", as_covariance(self.Q, "Q", n))
        object.__setattr__(self, "R", as_covariance(self.R, "R", m, allow_singular=False))
        object.__setattr__(self, "x0", as_vector(self.x0, "x0", n))
        object.__setattr__(self, "P0", as_covariance(self.P0, "P0", n))

    @property
    def n(self) -> int:
        """State dimension."""
        return int(self.F.shape[0])

    @property
    def m(self) -> int:
        """Measurement dimension."""
        return int(self.H.shape[0])

    def with_(self, **kw: Any) -> LinearGaussianSSM:
        """A copy with some matrices replaced (validated again)."""
        return replace(self, **kw)


@dataclass(frozen=True, eq=False)
class EMResult:
    """Outcome of :func:`em_qr`.

    Attributes
    ----------
    model : LinearGaussianSSM
        The new model with the estimated Q and / or R (the input is untouched).
    loglik : ndarray (k + 1,)
        Log-likelihood of the measurements under the model before each of the ``k``
        iterations and, last, under the returned model (non-decreasing for exact EM).
    n_iter : int
        Iterations run.
    converged : bool
        ``tol`` was met (always False when ``tol`` is None).
    """

    model: LinearGaussianSSM
    loglik: Array
    n_iter: int
    converged: bool


def _as_obs(z: ArrayLike, m: int) -> Array:
    a = np.asarray(z)
    if a.dtype.kind not in "biuf":
        raise DataError(f"z: expected numeric measurements, got dtype {a.dtype}")
    a = a.astype(np.float64)
    if a.ndim == 1 and m == 1:
        a = a[:, None]
    if a.ndim != 2 or a.shape[1] != m:
        raise ShapeError(f"z: expected shape (T, {m}), got {a.shape}")
    if a.shape[0] < 2:
        raise DataError(f"z: EM needs at least 2 measurement epochs, got {a.shape[0]}")
    if not np.all(np.isfinite(a)):
        r, c = (int(v) for v in np.argwhere(~np.isfinite(a))[0])
        raise DataError(
            f"z: expected finite measurements, got {a[r, c]} at row {r}, column {c}; "
            "missing measurements are not supported by em_qr"
        )
    return a


def _stream(z: Array) -> Stream:
    """The measurements as a stream of sensor ``"z"`` at t = 0, 1, ..., T - 1 s.

    F and Q are per step and do not depend on the time step, so unit spacing is only a label.
    """
    return Stream.merge({_SENSOR: (np.arange(z.shape[0], dtype=np.float64), z)})


def _run(stream: Stream, mod: LinearGaussianSSM) -> FilterResult:
    """The linear Kalman filter of ``mod`` over ``stream``, through the one run loop.

    The prior ``(x0, P0)`` sits at the first measurement time (t0 = 0), so the first epoch is
    an update without a prediction (pykalman's convention). Each later epoch predicts with
    ``F, Q`` (eq. 25, 27) and updates with ``H, R`` (eq. 18, 23, 24).
    """
    model = StateSpaceModel(
        LinearMotion(mod.F, mod.Q), sensors={_SENSOR: LinearSensor(mod.H, mod.R)}
    )
    return run_filter(KalmanFilter(), model, Gaussian(mod.x0, mod.P0), stream, t0=0.0)


def _loglik(res: FilterResult) -> float:
    """``sum_t log N(y_t; 0, S_t)`` from the run's per-update records."""
    return float(np.sum(res.traces[_SENSOR].loglik))


def kalman_loglik(z: ArrayLike, model: LinearGaussianSSM) -> float:
    """Exact log-likelihood ``sum_t log N(z_t; H x_t|t-1, H P_t|t-1 H^T + R)``.

    Computed by :func:`~roboloc.filters.run_filter` with a
    :class:`~roboloc.filters.KalmanFilter` (the prediction-error decomposition).

    Parameters
    ----------
    z : array_like (T, m)
        Measurements (a 1-D array when m = 1).
    model : LinearGaussianSSM
    """
    return _loglik(_run(_stream(_as_obs(z, model.m)), model))


def _smooth(stream: Stream, mod: LinearGaussianSSM) -> tuple[Array, Array, Array, float]:
    res = _run(stream, mod)
    sm = rts_smooth(res)
    # Cov(x_{t+1}, x_t | all) = P^s_{t+1} G_t^T (the RTS smoother's lag-one covariance)
    Pc = np.einsum("tij,tkj->tik", sm.cov[1:], sm.gain)
    return sm.mean, sm.cov, Pc, _loglik(res)


def kalman_smooth(z: ArrayLike, model: LinearGaussianSSM) -> tuple[Array, Array, Array, float]:
    """RTS smoother: :func:`~roboloc.filters.run_filter` then :func:`~roboloc.filters.rts_smooth`.

    Returns
    -------
    xs : ndarray (T, n)
        Smoothed means E[x_t | z_0..T-1].
    Ps : ndarray (T, n, n)
        Smoothed covariances.
    Pc : ndarray (T - 1, n, n)
        Lag-one cross covariances ``Cov(x_{t+1}, x_t | all)`` = ``Ps_{t+1} G_t^T``.
    loglik : float
        Log-likelihood of ``z``.
    """
    return _smooth(_stream(_as_obs(z, model.m)), model)


def _m_step_q(F: Array, xs: Array, Ps: Array, Pc: Array) -> Array:
    e = xs[1:] - xs[:-1] @ F.T
    A = np.einsum("ti,tj->ij", e, e)
    A += np.einsum("ij,tjk,lk->il", F, Ps[:-1], F)
    A += Ps[1:].sum(axis=0)
    CF = np.einsum("tij,kj->ik", Pc, F)  # sum_t Cov(x_{t+1}, x_t) F^T
    A -= CF + CF.T
    Q = A / (xs.shape[0] - 1)
    return np.asarray(0.5 * (Q + Q.T))


def _m_step_r(z: Array, H: Array, xs: Array, Ps: Array) -> Array:
    e = z - xs @ H.T
    A = np.einsum("ti,tj->ij", e, e) + np.einsum("ij,tjk,lk->il", H, Ps, H)
    R = A / z.shape[0]
    return np.asarray(0.5 * (R + R.T))


def em_qr(
    z: ArrayLike,
    model: LinearGaussianSSM,
    *,
    n_iter: int = 50,
    tol: float | None = None,
    fix_q: bool = False,
    fix_r: bool = False,
    diagonal_q: bool = False,
    diagonal_r: bool = False,
) -> EMResult:
    """Estimate Q and / or R by EM (Shumway & Stoffer 1982), returning a new model.

    Each iteration: E-step (Kalman filter + RTS smoother under the current model), M-step::

        Q = 1/(T-1) sum_t [e_t e_t^T + F P_t F^T + P_{t+1} - C_{t+1} F^T - F C_{t+1}^T],
            e_t = x_{t+1} - F x_t
        R = 1/T sum_t [(z_t - H x_t)(z_t - H x_t)^T + H P_t H^T]

    with smoothed means ``x_t``, covariances ``P_t`` and lag-one covariances ``C_{t+1}``.
    The diagonal constraints take the diagonal of the update (the exact constrained M-step).

    Parameters
    ----------
    z : array_like (T, m)
        Measurements (no reference needed); 1-D when m = 1.
    model : LinearGaussianSSM
        Initial model; F, H, x0, P0 are kept; Q and R are the starting values.
    n_iter : int
        Maximum number of iterations (>= 1).
    tol : float, optional
        Stop when the log-likelihood gain of an iteration is below ``tol``.
    fix_q, fix_r : bool
        Keep Q / R at their initial values.
    diagonal_q, diagonal_r : bool
        Constrain Q / R to be diagonal.

    Returns
    -------
    EMResult
        The new model and the log-likelihood history.
    """
    if int(n_iter) < 1:
        raise ConfigError(f"n_iter: expected >= 1 iterations, got {n_iter}")
    if fix_q and fix_r:
        raise ConfigError("fix_q, fix_r: both fixed leaves nothing to estimate")
    zz = _as_obs(z, model.m)
    stream = _stream(zz)
    mod = model
    hist: list[float] = []
    converged = False
    it = 0
    for it in range(1, int(n_iter) + 1):  # noqa: B007 - `it` is reported
        xs, Ps, Pc, ll = _smooth(stream, mod)
        hist.append(ll)
        Q, R = mod.Q, mod.R
        if not fix_q:
            Q = _m_step_q(mod.F, xs, Ps, Pc)
            if diagonal_q:
                Q = np.diag(np.diag(Q))
        if not fix_r:
            R = _m_step_r(zz, mod.H, xs, Ps)
            if diagonal_r:
                R = np.diag(np.diag(R))
        mod = mod.with_(Q=Q, R=R)
        if tol is not None and len(hist) >= 2 and hist[-1] - hist[-2] < tol:
            converged = True
            break
    hist.append(_loglik(_run(stream, mod)))
    return EMResult(mod, np.asarray(hist), it, converged)


def qr_standard_errors(
    z: ArrayLike, model: LinearGaussianSSM, *, rel_step: float = 1e-3
) -> dict[str, Array]:
    """Asymptotic standard errors of the diagonal entries of Q and R at ``model``.

    The observed information is a central-difference Hessian of :func:`kalman_loglik` with
    respect to ``(diag Q, diag R)`` (off-diagonal entries held fixed), evaluated at the MLE
    (e.g. ``em_qr(...).model``). Entries that are exactly 0 are skipped (NaN).

    Returns
    -------
    dict
        ``{"Q": (n,), "R": (m,)}`` standard errors, in variance units.
    """
    stream = _stream(_as_obs(z, model.m))
    n, m = model.n, model.m
    theta = np.concatenate([np.diag(model.Q), np.diag(model.R)])
    free = np.flatnonzero(theta > 0.0)

    def ll(th: Array) -> float:
        Q = model.Q.copy()
        R = model.R.copy()
        Q[np.diag_indices(n)] = th[:n]
        R[np.diag_indices(m)] = th[n:]
        if np.any(th[free] <= 0.0):
            return -np.inf
        return _loglik(_run(stream, replace(model, Q=Q, R=R)))

    k = free.size
    h = rel_step * theta[free]
    H = np.empty((k, k))
    f0 = ll(theta)

    def at(i: int, si: float, j: int, sj: float) -> float:
        th = theta.copy()
        th[free[i]] += si * h[i]
        th[free[j]] += sj * h[j]
        return ll(th)

    for i in range(k):
        H[i, i] = (at(i, 1.0, i, 0.0) - 2.0 * f0 + at(i, -1.0, i, 0.0)) / h[i] ** 2
        for j in range(i + 1, k):
            v = at(i, 1, j, 1) - at(i, 1, j, -1) - at(i, -1, j, 1) + at(i, -1, j, -1)
            H[i, j] = H[j, i] = v / (4.0 * h[i] * h[j])
    se = np.full(n + m, np.nan)
    try:
        cov = np.linalg.inv(-H)
    except np.linalg.LinAlgError:
        return {"Q": se[:n], "R": se[n:]}
    d = np.diag(cov)
    se[free] = np.where(d > 0.0, np.sqrt(np.abs(d)), np.nan)
    return {"Q": se[:n], "R": se[n:]}
