"""The error-state EKF (ESKF) for the 3-D inertial model's local attitude errors.

:class:`ErrorStateEKF` runs :class:`~roboloc.models.inertial3d.Inertial3D` states built with
``error_state=True``: prediction is the EKF's (nominal mean through ``f``, error covariance
through the local Jacobians); the update injects the estimated error multiplicatively into the
attitude and resets the error covariance (Sola 2017, "Quaternion kinematics for the
error-state Kalman filter", eqs. 282-287, written on a rotation-vector nominal).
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
from roboloc.filters.ekf import ExtendedKalmanFilter
from roboloc.filters.kalman import _linearized_update, _residual_fn, _shaped, _sym
from roboloc.filters.robust import StudentT
from roboloc.models.inertial3d import skew, so3_exp, so3_log

__all__ = ["ErrorStateEKF"]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class ErrorStateEKF(ExtendedKalmanFilter):
    """Error-state EKF for :class:`Inertial3D` (``error_state=True``) states.

    ``predict`` is the EKF's (nominal mean through ``f``, error covariance through the local
    Jacobians). ``update`` computes the Kalman correction ``dx = K y`` of the error state and
    injects it: position, velocity and biases additively, attitude multiplicatively
    ``R <- R Exp(dtheta)`` (stored back as the rotation vector ``Log(R)``), then resets the
    error covariance with ``G = blockdiag(I, I - [dtheta / 2]x, I)``: P <- G P G^T (the ESKF
    reset). Requires analytic Jacobians from error-state models.

    Parameters
    ----------
    attitude : (int, int)
        Slice ``[start, stop)`` of the three attitude entries (default (6, 9)).
    """

    attitude: tuple[int, int] = (6, 9)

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

    def update(
        self,
        belief: Gaussian,
        sensor: Any,
        z: Array,
        rng: np.random.Generator | None = None,
        gate: float | None = None,
        *,
        robust: StudentT | None = None,
    ) -> tuple[Gaussian, UpdateInfo]:
        """Error-state update (see the class docstring); gated (and robust) like the EKF."""
        m = int(sensor.dim)
        z_ = as_vector(z, "z", m)
        x = belief.mean
        zhat = _shaped(sensor.h(x), "sensor.h(x)", (m,))
        H = _shaped(sensor.H(x), "sensor.H(x)", (m, x.shape[0]))
        R = _shaped(sensor.R(x), "sensor.R(x)", (m, m))
        res = _residual_fn(sensor)
        y = _shaped(res(z_, zhat), "sensor.residual(z, zhat)", (m,)) if res else z_ - zhat
        zero = np.zeros_like(x)
        dx, cov, info = _linearized_update(zero, belief.cov, H, R, y, gate, "z", robust)
        if not info.accepted:
            return belief, info
        i0, i1 = self.attitude
        new = x + dx
        new[i0:i1] = so3_log(so3_exp(x[i0:i1]) @ so3_exp(dx[i0:i1]))
        G = np.eye(x.shape[0])
        G[i0:i1, i0:i1] -= skew(0.5 * dx[i0:i1])
        return Gaussian.trusted(new, _sym(G @ cov @ G.T)), info
