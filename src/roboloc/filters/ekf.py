"""The extended Kalman filter: the Kalman equations on a first-order linearisation.

The EKF propagates the mean through the nonlinear motion model, m' = f(m, u, dt), and the
covariance through its Jacobian F = df/dx at the filtered mean, P' = F P F^T + Q (eq. 27
generalised); the update uses the expected measurement h(m) and the Jacobian H = dh/dx at the
predicted mean in the Joseph-form Kalman update (eq. 18, 23, 24 generalised). Jacobians come
from the models (``jacobian="analytic"``, falling back to central differences when a model
raises ``NotImplementedError``) or always from central differences (``"numeric"``). Angle
states (motion ``angle_indices``) are wrapped to [-pi, pi) after the prediction, and sensor
``residual`` functions (e.g. bearing wrap) define the innovation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from roboloc.core.belief import Gaussian
from roboloc.core.validate import as_vector
from roboloc.errors import ConfigError
from roboloc.filters.base import UpdateInfo
from roboloc.filters.kalman import (
    _angle_indices,
    _GaussianFilter,
    _jump_merge,
    _linearized_update,
    _mode_update,
    _residual_fn,
    _shaped,
    _sym,
    _takes_modes,
    _wrap_entries,
)
from roboloc.filters.robust import BiasJump, BiasReacquire, StudentT
from roboloc.models.augment import bias_index_of
from roboloc.models.base import numerical_jacobian

__all__ = ["ExtendedKalmanFilter"]

Array = NDArray[np.float64]

_JACOBIANS = ("analytic", "numeric")


@dataclass(frozen=True)
class ExtendedKalmanFilter(_GaussianFilter):
    """Extended Kalman filter for nonlinear motion and sensor models.

    Parameters
    ----------
    jacobian : {"analytic", "numeric"}
        ``"analytic"`` uses the models' ``F(x, u, dt)`` / ``H(x)`` (central differences of
        ``f`` / ``h`` when a model raises ``NotImplementedError``); ``"numeric"`` always uses
        central differences (:func:`~roboloc.models.base.numerical_jacobian`), with wrapped
        differences for angle states and the sensor's ``residual``.
    reacquire : BiasReacquire, optional
        Re-acquire a bias state (add its prior variance) after that many consecutive gate
        rejections of the measurements on it (:class:`~roboloc.filters.robust.BiasReacquire`;
        applied by :func:`~roboloc.filters.run_filter` and the compiled backend); None = off.
    jump : BiasJump, optional
        Update every accepted measurement on a bias state under a "walked only" and a
        "jumped" hypothesis and merge them (:class:`~roboloc.filters.robust.BiasJump`; the
        reference update and the compiled backend alike); None = off.

    Notes
    -----
    On a linear model the EKF is exactly the Kalman filter. ``predict`` returns the predicted
    cross covariance Cov(x_k, x_{k+1} | D_k) = P F^T used by the RTS smoother.
    """

    jacobian: str = "analytic"
    reacquire: BiasReacquire | None = None
    jump: BiasJump | None = None

    smoothable = True

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.reacquire is not None and not isinstance(self.reacquire, BiasReacquire):
            raise ConfigError(
                f"reacquire: expected a BiasReacquire or None, got {self.reacquire!r}"
            )
        if self.jump is not None and not isinstance(self.jump, BiasJump):
            raise ConfigError(f"jump: expected a BiasJump or None, got {self.jump!r}")
        if self.jacobian not in _JACOBIANS:
            raise ConfigError(
                f"jacobian: expected one of {list(_JACOBIANS)}, got {self.jacobian!r}"
            )

    # ---------------------------------------------------------------- Jacobians
    def _motion_jacobian(
        self, motion: Any, x: Array, u: Array | None, dt: float, idx: tuple[int, ...]
    ) -> Array:
        n = x.shape[0]
        if self.jacobian == "analytic":
            try:
                return _shaped(motion.F(x, u, dt), "motion.F(x, u, dt)", (n, n))
            except NotImplementedError:
                pass
        f0 = np.asarray(motion.f(x, u, dt), dtype=np.float64)

        def fun(xx: Array) -> Array:
            fx = np.asarray(motion.f(xx, u, dt), dtype=np.float64)
            if idx:  # differences across the +-pi cut would otherwise jump by 2 pi
                fx = f0 + _wrap_entries(fx - f0, idx)
            return fx

        return _shaped(numerical_jacobian(fun, x), "numerical Jacobian of motion.f", (n, n))

    def _sensor_jacobian(self, sensor: Any, x: Array, m: int, zhat: Array) -> Array:
        n = x.shape[0]
        if self.jacobian == "analytic":
            try:
                return _shaped(sensor.H(x), "sensor.H(x)", (m, n))
            except NotImplementedError:
                pass
        res = _residual_fn(sensor)

        def fun(xx: Array) -> Array:
            hx = np.asarray(sensor.h(xx), dtype=np.float64)
            return zhat + res(hx, zhat) if res else hx

        return _shaped(numerical_jacobian(fun, x), "numerical Jacobian of sensor.h", (m, n))

    # ---------------------------------------------------------------- steps
    def predict(
        self,
        belief: Gaussian,
        motion: Any,
        u: Array | None,
        dt: float,
        rng: np.random.Generator | None = None,
    ) -> tuple[Gaussian, Array]:
        """Time update over ``dt`` s.

        m' = f(m, u, dt), P' = F P F^T + Q with F = df/dx at m (eq. 27 generalised).

        Returns
        -------
        predicted : Gaussian
        cross : ndarray (n, n)
            Cov(x_k, x_{k+1} | D_k) = P F^T.
        """
        n = belief.dim
        idx = _angle_indices(motion)
        mean_pred = _shaped(motion.f(belief.mean, u, dt), "motion.f(x, u, dt)", (n,))
        F = self._motion_jacobian(motion, belief.mean, u, dt, idx)
        Q = _shaped(motion.Q(belief.mean, u, dt), "motion.Q(x, u, dt)", (n, n))
        with np.errstate(over="ignore", invalid="ignore"):  # caught by the next update
            cross = belief.cov @ F.T
            cov_pred = _sym(F @ cross + Q)
        return Gaussian.trusted(_wrap_entries(mean_pred, idx), cov_pred), cross

    def _linearized(self, belief: Gaussian, sensor: Any, z: Array) -> tuple[Array, Array, Array]:
        """``(H, R, y)`` of ``sensor`` at the belief's mean: the Jacobian, the noise and the
        innovation y = residual(z, h(m)) (z - h(m) without a residual)."""
        m = int(sensor.dim)
        z_ = as_vector(z, "z", m)
        zhat = _shaped(sensor.h(belief.mean), "sensor.h(x)", (m,))
        H = self._sensor_jacobian(sensor, belief.mean, m, zhat)
        R = _shaped(sensor.R(belief.mean), "sensor.R(x)", (m, m))
        res = _residual_fn(sensor)
        y = _shaped(res(z_, zhat), "sensor.residual(z, zhat)", (m,)) if res else z_ - zhat
        return H, R, y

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
        """Measurement update with ``z (m,)``.

        y = residual(z, h(m)), H = dh/dx at m, then the Joseph-form Kalman update (eq. 23, 24
        generalised). With ``gate``, NIS > gate returns the belief unchanged (accepted=False).
        With ``robust``, the Student-t (VB) update with R / lambda
        (:mod:`roboloc.filters.robust`). ``modes (n,)``: each bias state's link P(NLOS) for a
        ``jump`` with ``nlos_scale`` > 0 (the LOS / NLOS mode update of a scalar measurement
        on a bias state, ``modes`` updated in place); without it such a jump takes the two
        bias hypotheses only.
        """
        H, R, y = self._linearized(belief, sensor, z)
        b = bias_index_of(sensor) if self.jump is not None else None
        if b is not None and _takes_modes(self.jump, modes, y):
            assert modes is not None
            PHt = belief.cov @ H.T
            mean, cov, info = _mode_update(
                belief, PHt, H @ PHt, R, y, b, float(H[0, b]), self.jump, modes, gate,
                lambda P, _pxz, _szz: _linearized_update(
                    belief.mean, P, H, R, y, None, "z", robust
                ),
            )  # fmt: skip
            return (belief if not info.accepted else Gaussian.trusted(mean, cov)), info
        mean, cov, info = _linearized_update(belief.mean, belief.cov, H, R, y, gate, "z", robust)
        b = bias_index_of(sensor) if self.jump is not None else None
        if b is not None and info.accepted and self.jump is not None:
            P1 = np.array(belief.cov, dtype=np.float64, copy=True)
            P1[b, b] += self.jump.variance
            jumped = _linearized_update(belief.mean, P1, H, R, y, None, "z", robust)
            mean, cov = _jump_merge((mean, cov, info), jumped, self.jump, robust)
        return (belief if not info.accepted else Gaussian.trusted(mean, cov)), info
