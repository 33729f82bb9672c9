"""The error-state EKF (ESKF) for the 3-D inertial model's local attitude errors.

:class:`ErrorStateEKF` runs :class:`~roboloc.models.inertial3d.Inertial3D` states built with
``error_state=True``: prediction is the EKF's (nominal mean through ``f``, error covariance
through the local Jacobians); the update injects the estimated error multiplicatively into the
attitude and resets the error covariance (Sola 2017, "Quaternion kinematics for the
error-state Kalman filter", eqs. 282-287, written on a rotation-vector nominal).

Optional *consider* states (``consider``, e.g. time-correlated TDOA pair biases): propagated,
never estimated, by the Schmidt-Kalman update (:func:`schmidt_update`) or by the consider
covariance analysis (``consider_mode = "analysis"``: the estimate of the filter without them,
with its actual error covariance; :class:`ConsiderGaussian`). docs/realdata.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg as sla
from numpy.typing import NDArray

from roboloc.core.belief import Gaussian
from roboloc.core.validate import as_vector
from roboloc.errors import ConfigError
from roboloc.filters.base import UpdateInfo
from roboloc.filters.ekf import ExtendedKalmanFilter
from roboloc.filters.kalman import (
    _angle_indices,
    _check_posterior,
    _cho,
    _innovation_stats,
    _joseph_step,
    _linearized_update,
    _residual_fn,
    _robust_noise,
    _shaped,
    _sym,
    _wrap_entries,
)
from roboloc.filters.robust import StudentT
from roboloc.models.inertial3d import skew, so3_exp, so3_log

__all__ = ["CONSIDER_MODES", "ConsiderGaussian", "ErrorStateEKF", "schmidt_update"]

Array = NDArray[np.float64]

CONSIDER_MODES = ("schmidt", "analysis")
"""``ErrorStateEKF.consider_mode`` values: the Schmidt-Kalman update or the consider analysis."""


def schmidt_update(
    mean: Array,
    cov: Array,
    H: Array,
    R: Array,
    y: Array,
    gate: float | None,
    consider: tuple[int, int],
    name: str = "update",
    robust: StudentT | None = None,
) -> tuple[Array, Array, UpdateInfo]:
    """Schmidt-Kalman ("consider") update from the innovation ``y`` with a linearised ``H``.

    S = H P H^T + R over the full state, K = P H^T S^-1 with the rows ``consider`` =
    [c0, c1) set to zero, m' = m + K y, P' = (I - K H) P (I - K H)^T + K R K^T (Joseph form:
    the exact covariance of the error after an update with any gain; Schmidt 1966, Zanetti &
    D'Souza 2013). Robust weighting, the recorded S and NIS as
    :func:`~roboloc.filters.kalman._linearized_update` (eq. 18, 23, 24 generalised).

    The gate tests the NIS of the estimated part, y^T S_x^-1 y with S_x = H_x P_xx H_x^T + R
    (the consider columns of H dropped): the outlier test of the calibrated core noise the
    chi-square gate was chosen for, so that the consider states change the bookkeeping of the
    covariance, not which measurements are rejected (with the full S, the consider variance
    widens the gate and lets the NLOS tails in: UTIL flight 0.197 -> 0.220 m,
    docs/realdata.md). The recorded NIS is the full one, y^T S^-1 y.

    Parameters
    ----------
    mean : (n,) ndarray
    cov : (n, n) ndarray
    H : (m, n) ndarray
    R : (m, m) ndarray
        Measurement noise covariance (units of z squared).
    y : (m,) ndarray
        Innovation z - h(m).
    gate : float or None
        NIS threshold; above it the update is rejected (mean and cov returned unchanged).
    consider : (int, int)
        Slice of the consider states.

    Returns
    -------
    mean, cov : (n,), (n, n) ndarrays
    info : UpdateInfo
    """
    c0, c1 = consider
    PHt = cov @ H.T
    Szz = H @ PHt
    S = _sym(Szz + R)
    cho, nis, loglik, jit = _innovation_stats(y, S, name)
    if gate is not None:
        Hx = np.array(H)
        Hx[:, c0:c1] = 0.0
        nis_x = _innovation_stats(y, _sym(Hx @ cov @ Hx.T + R), name)[1]
        if nis_x > gate:
            return mean, cov, UpdateInfo(y, S, nis, loglik, False, jitter=jit)
    stats = (S, cho, nis, loglik, jit)
    return _joseph_step(mean, cov, H, PHt, Szz, R, y, stats, name, robust, (c0, c1))


def _analysis_update(
    cov: Array,
    pf: Array,
    est: Array,
    H: Array,
    R: Array,
    y: Array,
    gate: float | None,
    robust: StudentT | None,
) -> tuple[Array, Array, Array | None, UpdateInfo]:
    """Consider covariance analysis update (see :class:`ErrorStateEKF`).

    The filter without consider states: S_f = H_x P_f H_x^T + R, gate / NIS / robust weight
    on S_f, K_f = P_f H_x^T S_f^-1, P_f' = (I - K_f H_x) P_f (I - K_f H_x)^T + K_f R K_f^T.
    The actual error covariance: K = K_f on the estimated rows, 0 on the consider rows,
    Sigma' = (I - K H) Sigma (I - K H)^T + K R K^T. Returns (dx, Sigma', P_f', info); a gated
    measurement returns dx = 0, Sigma, P_f None.
    """
    n = cov.shape[0]
    Hx = H[:, est]
    PHt = pf @ Hx.T
    Szz = Hx @ PHt
    S = _sym(Szz + R)
    cho, nis, loglik, jit = _innovation_stats(y, S, "z")
    if gate is not None and nis > gate:
        return np.zeros(n), cov, None, UpdateInfo(y, S, nis, loglik, False, jitter=jit)
    Ru, lam = _robust_noise(y, _sym(Szz), R, jit, robust)
    if lam != 1.0 or jit > 0.0:
        cho, _ = _cho(_sym(Szz + Ru), "z")
    Kf = sla.cho_solve(cho, PHt.T, check_finite=False).T  # (n_est, m)
    Ikh = np.eye(est.shape[0]) - Kf @ Hx
    pf_new = _sym(Ikh @ pf @ Ikh.T + Kf @ Ru @ Kf.T)
    K = np.zeros((n, H.shape[0]))
    K[est] = Kf
    IKH = np.eye(n) - K @ H
    new_cov = _sym(IKH @ cov @ IKH.T + K @ Ru @ K.T)
    dx = K @ y
    _check_posterior(dx, new_cov, "z")
    _check_posterior(dx[est], pf_new, "z")
    return dx, new_cov, pf_new, UpdateInfo(y, S, nis, loglik, True, lam, jit)


@dataclass(frozen=True, eq=False)
class ConsiderGaussian(Gaussian):
    """A Gaussian belief (the actual error covariance ``cov``) that also carries
    ``filter_cov``, the covariance the filter without consider states keeps for its estimated
    states (:class:`ErrorStateEKF` ``consider_mode = "analysis"``).

    Parameters
    ----------
    mean : (n,) ndarray
    cov : (n, n) ndarray
    filter_cov : (n_est, n_est) ndarray or None
    """

    filter_cov: Array | None = None

    @classmethod
    def make(cls, mean: Array, cov: Array, filter_cov: Array) -> ConsiderGaussian:
        """Build without validation (the filter's own outputs)."""
        g = cls.trusted(mean, cov)
        object.__setattr__(g, "filter_cov", filter_cov)
        return g  # type: ignore[return-value]


@dataclass(frozen=True)
class ErrorStateEKF(ExtendedKalmanFilter):
    """Error-state EKF for :class:`Inertial3D` (``error_state=True``) states.

    ``predict`` is the EKF's (nominal mean through ``f``, error covariance through the local
    Jacobians). ``update`` computes the Kalman correction ``dx = K y`` of the error state and
    injects it: position, velocity and biases additively, attitude multiplicatively
    ``R <- R Exp(dtheta)`` (stored back as the rotation vector ``Log(R)``), then resets the
    error covariance with ``G = blockdiag(I, I - [dtheta / 2]x, I)``: P <- G P G^T (the ESKF
    reset). Requires analytic Jacobians from error-state models.

    With ``consider`` the states of that slice are Schmidt "consider" states (Schmidt 1966,
    "Application of state-space methods to navigation problems"; Zanetti & D'Souza 2013,
    "Recursive implementations of the Schmidt-Kalman 'consider' filter", J. Astronaut. Sci.
    60): they are propagated like any state (their variance and cross covariances evolve,
    e.g. the time-correlated TDOA pair biases of
    :class:`~roboloc.models.augment.GaussMarkovBiasMotion`) but never estimated: the rows of
    the gain K = P H^T S^-1 (S = H P H^T + R over the full state) for the consider states are
    set to zero, K_c = 0, and the covariance is the Joseph form
    P <- (I - K H) P (I - K H)^T + K R K^T, the exact error covariance of the update for any
    gain (eq. 24 in Joseph form). So the consider block P_cc is left unchanged, the estimated
    block's gain accounts for the correlated error through S and P_xc, and the consider means
    stay as propagated (0 for zero-mean biases).

    ``consider_mode = "analysis"`` is the consider *covariance analysis* instead (Maybeck 1979,
    *Stochastic Models, Estimation and Control* vol. 1, ch. 6, "sensitivity / error analysis"
    of a filter built on a simpler model than the truth): the gain, the gate and the mean are
    those of the filter *without* the consider states (its own covariance P_f of the estimated
    states, carried in :class:`ConsiderGaussian` ``filter_cov``, propagated with the same
    F and Q blocks and updated with its own Joseph form), while the belief's covariance is the
    actual error covariance of that estimator under the full model (consider states included):
    Sigma <- A Sigma A^T + K R K^T with A = I - K H, K = [K_f; 0]. So the estimate is the plain
    filter's to round-off and the reported covariance accounts for the correlated errors.

    Parameters
    ----------
    attitude : (int, int)
        Slice ``[start, stop)`` of the three attitude entries (default (6, 9)).
    consider : (int, int), optional
        Slice ``[start, stop)`` of the consider states (default None: none; the update is then
        the plain ESKF's, bit for bit).
    consider_mode : {"schmidt", "analysis"}
        The Schmidt-Kalman update (default) or the consider covariance analysis.
    """

    attitude: tuple[int, int] = (6, 9)
    consider: tuple[int, int] | None = None
    consider_mode: str = "schmidt"

    #: The predicted cross covariance refers to the error state, not to additive states.
    smoothable = False

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.jacobian != "analytic":
            raise ConfigError(
                "jacobian: ErrorStateEKF needs the models' analytic error-state Jacobians; "
                f"got {self.jacobian!r}"
            )
        i0, i1 = self.attitude
        if i1 - i0 != 3 or i0 < 0:
            raise ConfigError(f"attitude: expected a slice of 3 entries, got {self.attitude!r}")
        if self.consider is not None:
            c = tuple(self.consider)
            ok = len(c) == 2 and all(isinstance(v, int) and not isinstance(v, bool) for v in c)
            if not ok or not 0 <= c[0] < c[1] or (c[0] < i1 and c[1] > i0):
                raise ConfigError(
                    "consider: expected a slice (start, stop) with 0 <= start < stop apart from "
                    f"the attitude {self.attitude!r}, got {self.consider!r}"
                )
            object.__setattr__(self, "consider", (int(c[0]), int(c[1])))
        if self.consider_mode not in CONSIDER_MODES:
            raise ConfigError(
                f"consider_mode: expected one of {list(CONSIDER_MODES)}, got {self.consider_mode!r}"
            )

    @property
    def _analysis(self) -> bool:
        return self.consider is not None and self.consider_mode == "analysis"

    def _estimated(self, n: int) -> Array:
        """Indices of the estimated (non-consider) states of an n-state belief."""
        assert self.consider is not None
        c0, c1 = self.consider
        if c1 > n:
            raise ConfigError(f"consider: slice {self.consider!r} exceeds the state dimension {n}")
        return np.r_[0:c0, c1:n]

    def _filter_cov(self, belief: Gaussian, est: Array) -> Array:
        """P_f of the analysis: the belief's ``filter_cov``, else (a prior, a repaired
        belief) the estimated block of its covariance."""
        pf = getattr(belief, "filter_cov", None)
        return np.asarray(pf) if pf is not None else belief.cov[np.ix_(est, est)]

    def predict(
        self,
        belief: Gaussian,
        motion: Any,
        u: Array | None,
        dt: float,
        rng: np.random.Generator | None = None,
    ) -> tuple[Gaussian, Array]:
        """The EKF's time update; with the consider analysis also P_f <- F_x P_f F_x^T + Q_x
        (the estimated states' blocks of the same F and Q)."""
        if not self._analysis:
            return super().predict(belief, motion, u, dt, rng)
        n = belief.dim
        est = self._estimated(n)
        idx = _angle_indices(motion)
        mean_pred = _shaped(motion.f(belief.mean, u, dt), "motion.f(x, u, dt)", (n,))
        F = self._motion_jacobian(motion, belief.mean, u, dt, idx)
        Q = _shaped(motion.Q(belief.mean, u, dt), "motion.Q(x, u, dt)", (n, n))
        Fx = F[np.ix_(est, est)]
        pf = self._filter_cov(belief, est)
        with np.errstate(over="ignore", invalid="ignore"):  # caught by the next update
            cross = belief.cov @ F.T
            cov_pred = _sym(F @ cross + Q)
            pf_pred = _sym(Fx @ pf @ Fx.T + Q[np.ix_(est, est)])
        return ConsiderGaussian.make(_wrap_entries(mean_pred, idx), cov_pred, pf_pred), cross

    def update(
        self,
        belief: Gaussian,
        sensor: Any,
        z: Array,
        rng: np.random.Generator | None = None,
        gate: float | None = None,
        *,
        robust: StudentT | None = None,
        modes: Array | None = None,
    ) -> tuple[Gaussian, UpdateInfo]:
        """Error-state update (see the class docstring); gated (and robust) like the EKF.
        ``modes`` is not read: the error-state EKF takes no bias jumps, so no LOS / NLOS mode."""
        m = int(sensor.dim)
        z_ = as_vector(z, "z", m)
        x = belief.mean
        zhat = _shaped(sensor.h(x), "sensor.h(x)", (m,))
        H = _shaped(sensor.H(x), "sensor.H(x)", (m, x.shape[0]))
        R = _shaped(sensor.R(x), "sensor.R(x)", (m, m))
        res = _residual_fn(sensor)
        y = _shaped(res(z_, zhat), "sensor.residual(z, zhat)", (m,)) if res else z_ - zhat
        zero = np.zeros_like(x)
        pf_new = None
        if self._analysis:
            est = self._estimated(x.shape[0])
            pf = self._filter_cov(belief, est)
            dx, cov, pf_new, info = _analysis_update(belief.cov, pf, est, H, R, y, gate, robust)
        elif self.consider is None:
            dx, cov, info = _linearized_update(zero, belief.cov, H, R, y, gate, "z", robust)
        else:
            c0, c1 = self.consider
            if c1 > x.shape[0]:
                raise ConfigError(
                    f"consider: slice {self.consider!r} exceeds the state dimension {x.shape[0]}"
                )
            dx, cov, info = schmidt_update(zero, belief.cov, H, R, y, gate, (c0, c1), "z", robust)
        if not info.accepted:
            return belief, info
        i0, i1 = self.attitude
        new = x + dx
        new[i0:i1] = so3_log(so3_exp(x[i0:i1]) @ so3_exp(dx[i0:i1]))
        G = np.eye(x.shape[0])
        G[i0:i1, i0:i1] -= skew(0.5 * dx[i0:i1])
        with np.errstate(over="ignore", invalid="ignore"):  # caught by the next update
            cov_reset = _sym(G @ cov @ G.T)
            if pf_new is not None:
                Ge = G[np.ix_(est, est)]
                return ConsiderGaussian.make(new, cov_reset, _sym(Ge @ pf_new @ Ge.T)), info
        return Gaussian.trusted(new, cov_reset), info
