"""3-D strapdown inertial motion model driven by the IMU, a 3-D TDOA sensor and an error-state EKF.

State (``n = 15``, or ``9`` without bias states)::

    x = [p (3), v (3), phi (3), b_a (3), b_g (3)]

* ``p`` (m) position of the IMU / body origin in the world frame (z up, gravity
  ``g_w = (0, 0, -9.80665)`` m/s^2), ``v`` (m/s) its world-frame velocity.
* ``phi`` (rad) the attitude as a **rotation vector**: ``R = Exp(phi)`` rotates body -> world
  (the body frame is the IMU's, e.g. the Crazyflie's x forward, z up). This is the "nominal
  quaternion" ``q = (cos(|phi|/2), sin(|phi|/2) phi / |phi|)`` stored as a 3-vector; ``Log``
  returns ``|phi| <= pi`` (the chart is singular only at a half turn, far from a hovering
  quadrotor's attitudes).
* ``b_a`` (m/s^2), ``b_g`` (rad/s): accelerometer and gyro biases, random walks.

Control ``u = [f_b (3), omega_b (3)]``: the IMU's specific force (m/s^2, body frame; +g on
the z axis at rest) and angular rate (rad/s, body frame), held constant over the prediction
interval (zero-order hold). A 1 kHz IMU is typically averaged to 100-200 Hz increments first
(:func:`imu_controls`): the average of ``N`` samples keeps the white-noise *density*, so the
noise parameters below do not depend on the control rate.

Discrete model over ``dt`` with ``delta = (omega_b - b_g) dt`` and the specific force rotated
with the mid-interval attitude, ``a = R Exp(delta / 2) (f_b - b_a) + g_w`` (second order in
the rotation during the interval; with the start attitude a rotating body accumulates a
systematic ``|f| |omega| dt / 2`` acceleration error)::

    p' = p + v dt + a dt^2 / 2,   v' = v + a dt,   R' = R Exp(delta),   b' = b.

Two parameterisations of the attitude uncertainty are offered:

``error_state=False`` (plain EKF)
    The covariance is over ``phi`` itself. Analytic Jacobians (``w_m = Exp(delta / 2) w``):
    ``d(R Exp(delta / 2) w)/dphi = -R [w_m]x J_r(phi)``,
    ``d(R Exp(delta / 2) w)/db_g = (dt / 2) R Exp(delta / 2) [w]x J_r(delta / 2)``,
    ``dphi'/dphi = J_r^-1(phi') Exp(delta)^T J_r(phi)``,
    ``dphi'/db_g = -dt J_r^-1(phi') J_r(delta)`` (``J_r`` the right Jacobian of SO(3)).
``error_state=True`` (ESKF equivalent)
    The covariance is over a local (right, body-frame) attitude error ``R_true = R Exp(dtheta)``;
    ``d(R Exp(delta / 2) w)/dtheta = -R [w_m]x``, ``dtheta'/dtheta = Exp(delta)^T``,
    ``dtheta'/db_g = -dt J_r(delta)``. The mean (the nominal state) is propagated by the same
    ``f``; :class:`ErrorStateEKF` injects the estimated error multiplicatively,
    ``R <- R Exp(dtheta)``, and resets the covariance (``G = I - [dtheta/2]x``), which is the
    error-state Kalman filter (ESKF) of Sola (2017, "Quaternion kinematics for the
    error-state Kalman filter"), written on a rotation-vector nominal.

Process noise (continuous white noise, densities): accelerometer ``sigma_a`` (m/s^2/sqrt(Hz)),
gyro ``sigma_g`` (rad/s/sqrt(Hz)), bias walks ``sigma_ba`` (m/s^3/sqrt(Hz)) and ``sigma_bg``
(rad/s^2/sqrt(Hz)). To first order in ``dt``::

    Q_pp = sigma_a^2 dt^3 / 3 I,  Q_pv = sigma_a^2 dt^2 / 2 I,  Q_vv = sigma_a^2 dt I,
    Q_phiphi = sigma_g^2 dt G G^T  (G = J_r^-1(phi') J_r(delta), or J_r(delta) local),
    Q_ba = sigma_ba^2 dt I,  Q_bg = sigma_bg^2 dt I

(the integrated white acceleration; the world-frame accelerometer noise ``R w_a`` is isotropic,
so ``R`` drops out). Couplings of the gyro noise into velocity are O(dt^2) and neglected.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from roboloc.core.validate import as_vector
from roboloc.errors import ConfigError, ModelError, ShapeError
from roboloc.models import _spec
from roboloc.models.noise import Gaussian1D

__all__ = [
    "GRAVITY",
    "Inertial3D",
    "Tdoa3D",
    "antenna_moments",
    "imu_controls",
    "missing_control_error",
    "quat_to_rotvec",
    "right_jacobian",
    "right_jacobian_inv",
    "rotvec_to_quat",
    "skew",
    "so3_exp",
    "so3_log",
]

Array = NDArray[np.float64]

GRAVITY = 9.80665
"""Standard gravity (m/s^2); the world frame's gravity is (0, 0, -GRAVITY)."""

_I3 = np.eye(3)


# ------------------------------------------------------------------------------ SO(3) helpers
def skew(v: ArrayLike) -> Array:
    """Cross-product matrix ``[v]x`` with ``[v]x w = v x w``; v (..., 3) -> (..., 3, 3)."""
    v = np.asarray(v, dtype=np.float64)
    if v.shape[-1:] != (3,):
        raise ShapeError(f"skew: expected v of shape (..., 3), got {v.shape}")
    if v.ndim == 1:  # fast path (the filters' per-epoch calls)
        x, y, w = v.tolist()
        return np.array([[0.0, -w, y], [w, 0.0, -x], [-y, x, 0.0]])
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack(
        [np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2
    )


def so3_exp(phi: ArrayLike) -> Array:
    """Rotation matrix ``Exp(phi)`` (Rodrigues), phi (..., 3) rad -> (..., 3, 3)."""
    phi = np.asarray(phi, dtype=np.float64)
    if phi.ndim == 1:  # fast path
        t2 = float(phi @ phi)
        t = math.sqrt(t2)
        K1 = skew(phi)
        if t < 1e-4:
            a1, b1 = 1.0 - t2 / 6.0, 0.5 - t2 / 24.0
        else:
            a1, b1 = math.sin(t) / t, (1.0 - math.cos(t)) / t2
        return _I3 + a1 * K1 + b1 * (K1 @ K1)
    th2 = np.sum(phi * phi, axis=-1)
    th = np.sqrt(th2)
    small = th < 1e-4
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(ths)) / (ths * ths))
    K = skew(phi)
    return np.eye(3) + a[..., None, None] * K + b[..., None, None] * (K @ K)


def so3_log(R: ArrayLike) -> Array:
    """Rotation vector ``Log(R)`` (rad, ``|phi| <= pi``), R (..., 3, 3) -> (..., 3).

    Through the unit quaternion: Shepperd's pivot on the largest of ``4 q_i^2`` (so no
    quaternion entry is recovered by dividing by a small one), then
    ``phi = 2 atan2(|q_v|, q_w) q_v / |q_v|``. This is well conditioned at every angle. The
    textbook ``theta = arccos((tr R - 1) / 2)``, ``phi = theta / (2 sin theta) vee(R - R^T)``
    is not: its derivative in the entries of ``R`` grows like ``1 / (pi - theta)^2`` towards a
    half turn, so a rotation vector carried through ``Exp``/``Log`` at every step (the filters'
    attitude) gathered ~1e-9 rad of round-off in 1e4 steps of a turning helix
    (tests/test_inertial3d.py), and differently on machines whose BLAS rounds differently.
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape[-2:] != (3, 3):
        raise ShapeError(f"so3_log: expected R of shape (..., 3, 3), got {R.shape}")
    if R.ndim == 2:  # fast path, the operations of the compiled kernels' ``_log``
        return _log_single(R)
    return quat_to_rotvec(rotmat_to_quat(R))


def _log_single(R: Array) -> Array:
    """``so3_log`` of one (3, 3) matrix with scalar arithmetic (the kernels' order of
    operations, so the reference and compiled filters agree to round-off)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    m = (1.0 + 2.0 * R[0, 0] - tr, 1.0 + 2.0 * R[1, 1] - tr, 1.0 + 2.0 * R[2, 2] - tr, 1.0 + tr)
    ii = 0
    for j in range(1, 4):
        if m[j] > m[ii]:
            ii = j
    d = math.sqrt(max(m[ii], 1e-300))
    if ii == 3:
        q = [(R[2, 1] - R[1, 2]) / d, (R[0, 2] - R[2, 0]) / d, (R[1, 0] - R[0, 1]) / d, d]
    elif ii == 0:
        q = [d, (R[0, 1] + R[1, 0]) / d, (R[0, 2] + R[2, 0]) / d, (R[2, 1] - R[1, 2]) / d]
    elif ii == 1:
        q = [(R[0, 1] + R[1, 0]) / d, d, (R[1, 2] + R[2, 1]) / d, (R[0, 2] - R[2, 0]) / d]
    else:
        q = [(R[0, 2] + R[2, 0]) / d, (R[1, 2] + R[2, 1]) / d, d, (R[1, 0] - R[0, 1]) / d]
    nq = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    sg = -1.0 if q[3] < 0.0 else 1.0
    q0, q1, q2, q3 = (sg * (qi / nq) for qi in q)
    sv = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2)
    k = 2.0 if sv < 1e-12 else 2.0 * math.atan2(sv, q3) / sv
    return np.array([k * q0, k * q1, k * q2])


def rotmat_to_quat(R: ArrayLike) -> Array:
    """Unit quaternion ``(qx, qy, qz, qw)`` (qw >= 0) of rotation matrices (..., 3, 3)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R, axis1=-2, axis2=-1)
    m = np.stack(
        [
            1.0 + 2.0 * R[..., 0, 0] - tr,
            1.0 + 2.0 * R[..., 1, 1] - tr,
            1.0 + 2.0 * R[..., 2, 2] - tr,
            1.0 + tr,
        ],
        -1,
    )  # 4 q_i^2
    i = np.argmax(m, axis=-1)
    q = np.empty((*R.shape[:-2], 4))
    flat_R = R.reshape(-1, 3, 3)
    flat_q = q.reshape(-1, 4)
    for j, (r, ii) in enumerate(zip(flat_R, i.reshape(-1), strict=True)):
        d = np.sqrt(max(m.reshape(-1, 4)[j, ii], 1e-300))
        if ii == 3:
            flat_q[j] = [
                (r[2, 1] - r[1, 2]) / d,
                (r[0, 2] - r[2, 0]) / d,
                (r[1, 0] - r[0, 1]) / d,
                d,
            ]
        elif ii == 0:
            flat_q[j] = [
                d,
                (r[0, 1] + r[1, 0]) / d,
                (r[0, 2] + r[2, 0]) / d,
                (r[2, 1] - r[1, 2]) / d,
            ]
        elif ii == 1:
            flat_q[j] = [
                (r[0, 1] + r[1, 0]) / d,
                d,
                (r[1, 2] + r[2, 1]) / d,
                (r[0, 2] - r[2, 0]) / d,
            ]
        else:
            flat_q[j] = [
                (r[0, 2] + r[2, 0]) / d,
                (r[1, 2] + r[2, 1]) / d,
                d,
                (r[1, 0] - r[0, 1]) / d,
            ]
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0, -q, q)


def quat_to_rotvec(q: ArrayLike) -> Array:
    """Rotation vector (rad) of unit quaternions ``(qx, qy, qz, qw)``, (..., 4) -> (..., 3)."""
    qa: Array = np.asarray(q, dtype=np.float64)
    if qa.shape[-1:] != (4,):
        raise ShapeError(f"quat_to_rotvec: expected q of shape (..., 4), got {qa.shape}")
    qa = qa / np.linalg.norm(qa, axis=-1, keepdims=True)
    qa = np.where(qa[..., 3:4] < 0, -qa, qa)
    sv = np.linalg.norm(qa[..., :3], axis=-1)
    th = 2.0 * np.arctan2(sv, qa[..., 3])
    k = np.where(sv < 1e-12, 2.0, th / np.where(sv < 1e-12, 1.0, sv))
    return k[..., None] * qa[..., :3]


def rotvec_to_quat(phi: ArrayLike) -> Array:
    """Unit quaternion ``(qx, qy, qz, qw)`` of rotation vectors (..., 3) rad -> (..., 4)."""
    phi = np.asarray(phi, dtype=np.float64)
    th = np.linalg.norm(phi, axis=-1)
    k = np.where(th < 1e-12, 0.5, np.sin(th / 2.0) / np.where(th < 1e-12, 1.0, th))
    return np.concatenate([k[..., None] * phi, np.cos(th / 2.0)[..., None]], -1)


def right_jacobian(phi: ArrayLike) -> Array:
    """Right Jacobian of SO(3), ``Exp(phi + d) ~= Exp(phi) Exp(J_r(phi) d)``; (3,) -> (3, 3).

    ``J_r = I - (1 - cos t) / t^2 [phi]x + (t - sin t) / t^3 [phi]x^2``, t = |phi|.
    """
    phi = as_vector(phi, "phi", 3)
    t2 = float(phi @ phi)
    t = np.sqrt(t2)
    K = skew(phi)
    if t < 1e-4:
        a, b = 0.5 - t2 / 24.0, 1.0 / 6.0 - t2 / 120.0
    else:
        a, b = (1.0 - np.cos(t)) / t2, (t - np.sin(t)) / (t2 * t)
    return _I3 - a * K + b * (K @ K)


def right_jacobian_inv(phi: ArrayLike) -> Array:
    """Inverse right Jacobian, ``Log(Exp(phi) Exp(e)) ~= phi + J_r^-1(phi) e``; (3,) -> (3, 3).

    ``J_r^-1 = I + [phi]x / 2 + (1 / t^2 - (1 + cos t) / (2 t sin t)) [phi]x^2``.
    """
    phi = as_vector(phi, "phi", 3)
    t2 = float(phi @ phi)
    t = np.sqrt(t2)
    K = skew(phi)
    c = (
        1.0 / 12.0 + t2 / 720.0
        if t < 1e-4
        else 1.0 / t2 - (1.0 + np.cos(t)) / (2.0 * t * np.sin(t))
    )
    return _I3 + 0.5 * K + c * (K @ K)


# ------------------------------------------------------------------------------ IMU controls
def imu_controls(
    t: ArrayLike, accel: ArrayLike, gyro: ArrayLike, rate_hz: float = 100.0
) -> tuple[Array, Array]:
    """Average a high-rate IMU into zero-order-hold control increments.

    Parameters
    ----------
    t : array_like (K,)
        IMU sample times (s), increasing.
    accel, gyro : array_like (K, 3)
        Specific force (m/s^2) and angular rate (rad/s), body frame.
    rate_hz : float
        Target control rate (Hz); windows of ``N = round(f_imu / rate_hz)`` consecutive samples
        (f_imu from the median interval; ``N >= 1``).

    Returns
    -------
    t_u : ndarray (M,)
        Time of the first sample of each window: the control acts on [t_u[j], t_u[j+1]).
    u : ndarray (M, 6)
        Window means ``[f_b, omega_b]``. The mean of N samples of a white noise of density
        ``sigma`` has the same density over the window, so the model's noise parameters apply
        unchanged. The last, incomplete window is averaged over the samples it has.
    """
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    a = np.asarray(accel, dtype=np.float64)
    g = np.asarray(gyro, dtype=np.float64)
    if a.shape != (t.size, 3) or g.shape != (t.size, 3):
        raise ShapeError(
            f"accel, gyro: expected shape ({t.size}, 3) to match t, got {a.shape} and {g.shape}"
        )
    if t.size < 2:
        raise ShapeError(f"t: expected at least 2 IMU samples, got {t.size}")
    if not rate_hz > 0:
        raise ConfigError(f"rate_hz: expected a positive rate in Hz, got {rate_hz!r}")
    f_imu = 1.0 / float(np.median(np.diff(t)))
    N = max(1, round(f_imu / float(rate_hz)))
    starts = np.arange(0, t.size, N)
    x = np.hstack([a, g])
    sums = np.add.reduceat(x, starts, axis=0)
    counts = np.diff(np.append(starts, t.size)).astype(np.float64)
    return t[starts].copy(), sums / counts[:, None]


# ------------------------------------------------------------------------------ motion model
def missing_control_error(dt: float) -> ModelError:
    """The error of a prediction over ``dt`` s without an IMU control (the strapdown model has
    no zero control); every backend and the streaming session raise this one."""
    return ModelError(
        f"u: Inertial3D needs the IMU control [f_b (3), omega_b (3)] for a prediction "
        f"over dt={dt!r} s; pass u0 to run_filter or start the stream with a control"
    )


def _positive(v: float, name: str, allow_zero: bool = True) -> float:
    v = float(v)
    if not np.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise ConfigError(f"{name}: expected a finite value >= 0, got {v!r}")
    return v


@dataclass(frozen=True)
class Inertial3D:
    """Strapdown IMU-driven 3-D motion model (see the module docstring for the equations).

    Parameters
    ----------
    accel_noise : float
        Accelerometer white-noise density sigma_a (m/s^2/sqrt(Hz)); per-sample std at rate
        f_s is ``sigma_a sqrt(f_s)``.
    gyro_noise : float
        Gyro white-noise density sigma_g (rad/s/sqrt(Hz)).
    accel_bias_walk, gyro_bias_walk : float
        Bias random-walk densities (m/s^3/sqrt(Hz), rad/s^2/sqrt(Hz)); used with ``bias``.
    bias : bool
        Include the six bias states (n = 15) or not (n = 9).
    error_state : bool
        Jacobians and Q for the local attitude error (use with :class:`ErrorStateEKF`) instead
        of the rotation vector itself (any EKF / UKF / PF).
    gravity : float
        Magnitude of gravity (m/s^2), default 9.80665.
    substeps : int
        Sub-steps of :meth:`sample` (noise injected per sub-step).
    """

    accel_noise: float = 0.05
    gyro_noise: float = 0.005
    accel_bias_walk: float = 1e-3
    gyro_bias_walk: float = 1e-4
    bias: bool = True
    error_state: bool = False
    gravity: float = GRAVITY
    substeps: int = 8
    _g: Array = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in ("accel_noise", "gyro_noise", "accel_bias_walk", "gyro_bias_walk"):
            object.__setattr__(self, name, _positive(getattr(self, name), name))
        object.__setattr__(self, "gravity", _positive(self.gravity, "gravity"))
        if int(self.substeps) < 1:
            raise ConfigError(f"substeps: expected an integer >= 1, got {self.substeps!r}")
        object.__setattr__(self, "_g", np.array([0.0, 0.0, -self.gravity]))

    @property
    def dim(self) -> int:
        """State dimension: 15 with bias states, 9 without."""
        return 15 if self.bias else 9

    @property
    def is_linear(self) -> bool:
        """False."""
        return False

    @property
    def state_names(self) -> tuple[str, ...]:
        """``x, y, z, vx, vy, vz, phix, phiy, phiz`` (+ ``bax .. baz, bgx .. bgz``)."""
        base = ("x", "y", "z", "vx", "vy", "vz", "phix", "phiy", "phiz")
        return base + (("bax", "bay", "baz", "bgx", "bgy", "bgz") if self.bias else ())

    # ---- helpers ------------------------------------------------------------------------
    def _split(self, x: Array) -> tuple[Array, ...]:
        x = np.asarray(x, dtype=np.float64)
        if x.shape[-1:] != (self.dim,):
            raise ShapeError(f"x: expected shape (..., {self.dim}), got {x.shape}")
        p, v, phi = x[..., 0:3], x[..., 3:6], x[..., 6:9]
        if self.bias:
            ba, bg = x[..., 9:12], x[..., 12:15]
        else:
            ba = bg = np.zeros((*x.shape[:-1], 3))
        return p, v, phi, ba, bg

    @staticmethod
    def _control(u: Array | None, dt: float) -> Array:
        if u is None:
            raise missing_control_error(dt)
        uu = np.asarray(u, dtype=np.float64)
        if uu.shape[-1:] != (6,):
            raise ShapeError(f"u: expected [f_b (3), omega_b (3)] of shape (6,), got {uu.shape}")
        return uu

    def compiled_spec(self) -> _spec.MotionSpec | None:
        """Compiled form, kind ``MOTION_INERTIAL3D`` (params ``[sigma_a, sigma_g, sigma_ba,
        sigma_bg, gravity, bias, error_state]``): f, F and Q as :meth:`f`, :meth:`F`,
        :meth:`Q`. With ``error_state=True`` they are the blocks the PCRLB recursion and a
        plain filter would use; the ESKF's mean injection and reset are its own backend's
        (:mod:`roboloc.filters.backends.eskf`)."""
        own = [
            self.accel_noise,
            self.gyro_noise,
            self.accel_bias_walk,
            self.gyro_bias_walk,
            self.gravity,
            1.0 if self.bias else 0.0,
            1.0 if self.error_state else 0.0,
        ]
        return _spec.motion_spec(_spec.MOTION_INERTIAL3D, own, self.dim, 6)

    # ---- protocol -----------------------------------------------------------------------
    def f(self, x: Array, u: Array | None, dt: float) -> Array:
        """Mean propagation over ``dt`` s; x (..., n) -> (..., n) (module docstring)."""
        uu = self._control(u, dt)
        p, v, phi, ba, bg = self._split(x)
        R = so3_exp(phi)
        delta = (uu[..., 3:] - bg) * dt
        Rm = R @ so3_exp(0.5 * delta)  # mid-interval attitude
        a = np.einsum("...ij,...j->...i", Rm, uu[..., :3] - ba) + self._g
        p2 = p + v * dt + 0.5 * dt * dt * a
        v2 = v + a * dt
        phi2 = so3_log(R @ so3_exp(delta))
        parts = [p2, v2, phi2] + ([ba, bg] if self.bias else [])
        return np.concatenate(parts, axis=-1)

    def F(self, x: Array, u: Array | None, dt: float) -> Array:
        """Analytic Jacobian df/dx (n, n) at one state x (n,) (module docstring)."""
        uu = self._control(u, dt)
        x = as_vector(x, "x", self.dim)
        _, _, phi, ba, bg = self._split(x)
        R = so3_exp(phi)
        w = uu[:3] - ba
        delta = (uu[3:] - bg) * dt
        Ed = so3_exp(delta)
        Rm = R @ so3_exp(0.5 * delta)
        wm = so3_exp(0.5 * delta) @ w
        n = self.dim
        F = np.eye(n)
        F[0:3, 3:6] = dt * np.eye(3)
        # d a / d b_g through the mid-interval rotation Exp(delta / 2)
        Abg = 0.5 * dt * Rm @ skew(w) @ right_jacobian(0.5 * delta)
        if self.error_state:
            A = -R @ skew(wm)
            F[6:9, 6:9] = Ed.T
            Fbg = -dt * right_jacobian(delta)
        else:
            A = -R @ skew(wm) @ right_jacobian(phi)
            phi2 = so3_log(R @ Ed)
            Jinv2 = right_jacobian_inv(phi2)
            F[6:9, 6:9] = Jinv2 @ Ed.T @ right_jacobian(phi)
            Fbg = -dt * Jinv2 @ right_jacobian(delta)
        F[0:3, 6:9] = 0.5 * dt * dt * A
        F[3:6, 6:9] = dt * A
        if self.bias:
            F[0:3, 9:12] = -0.5 * dt * dt * Rm
            F[3:6, 9:12] = -dt * Rm
            F[0:3, 12:15] = 0.5 * dt * dt * Abg
            F[3:6, 12:15] = dt * Abg
            F[6:9, 12:15] = Fbg
        return F

    def _att_noise_map(self, phi: Array, u: Array, bg: Array, dt: float) -> Array:
        delta = (u[3:] - bg) * dt
        if self.error_state:
            return right_jacobian(delta)
        phi2 = so3_log(so3_exp(phi) @ so3_exp(delta))
        return right_jacobian_inv(phi2) @ right_jacobian(delta)

    def Q(self, x: Array, u: Array | None, dt: float) -> Array:
        """Process-noise covariance (n, n) over ``dt`` s at one state x (n,) (module docstring)."""
        uu = self._control(u, dt)
        x = as_vector(x, "x", self.dim)
        _, _, phi, _, bg = self._split(x)
        sa2 = self.accel_noise**2
        I3 = np.eye(3)
        Q = np.zeros((self.dim, self.dim))
        Q[0:3, 0:3] = sa2 * dt**3 / 3.0 * I3
        Q[0:3, 3:6] = Q[3:6, 0:3] = sa2 * dt**2 / 2.0 * I3
        Q[3:6, 3:6] = sa2 * dt * I3
        G = self._att_noise_map(phi, uu, bg, dt)
        Q[6:9, 6:9] = self.gyro_noise**2 * dt * (G @ G.T)
        if self.bias:
            Q[9:12, 9:12] = self.accel_bias_walk**2 * dt * I3
            Q[12:15, 12:15] = self.gyro_bias_walk**2 * dt * I3
        return Q

    def sample(self, x: Array, u: Array | None, dt: float, rng: np.random.Generator) -> Array:
        """Draw x' by integrating noisy IMU readings over ``substeps`` sub-intervals.

        Each sub-interval h = dt / substeps gets its own white-noise draw (accelerometer
        ``sigma_a / sqrt(h)``, gyro ``sigma_g / sqrt(h)``) and bias steps
        (``sigma_b sqrt(h)``), so the sample covariance approaches :meth:`Q` as dt -> 0
        (an independent check of Q). x (..., n) -> (..., n).
        """
        uu = self._control(u, dt)
        xx = np.array(x, dtype=np.float64, copy=True)
        M = int(self.substeps)
        h = dt / M
        shape = (*xx.shape[:-1], 3)
        for _ in range(M):
            ua = uu[..., :3] + self.accel_noise / np.sqrt(h) * rng.standard_normal(shape)
            ug = uu[..., 3:] + self.gyro_noise / np.sqrt(h) * rng.standard_normal(shape)
            uh = np.concatenate([ua, ug], axis=-1)
            xx = self.f(xx, uh, h)
            if self.bias:
                xx[..., 9:12] += self.accel_bias_walk * np.sqrt(h) * rng.standard_normal(shape)
                xx[..., 12:15] += self.gyro_bias_walk * np.sqrt(h) * rng.standard_normal(shape)
        return xx

    def logpdf(self, x_new: Array, x_old: Array, u: Array | None, dt: float) -> Array:
        """Gaussian log density N(x_new; f(x_old), Q(x_old)) (Q at the first state if batched)."""
        xo = np.asarray(x_old, dtype=np.float64)
        mu = self.f(xo, u, dt)
        x0 = xo.reshape(-1, self.dim)[0]
        Q = self.Q(x0, u, dt) + 1e-15 * np.eye(self.dim)
        L = np.linalg.cholesky(Q)
        r = np.asarray(x_new, dtype=np.float64) - mu
        zz = np.linalg.solve(L, np.moveaxis(r.reshape(-1, self.dim), 0, -1))
        logdet = 2.0 * float(np.sum(np.log(np.diag(L))))
        out = -0.5 * (np.sum(zz * zz, axis=0) + logdet + self.dim * np.log(2.0 * np.pi))
        return out.reshape(r.shape[:-1])

    def retract(self, x: Array, dx: Array) -> Array:
        """Nominal state plus an error-state correction: ``R <- R Exp(dtheta)``, rest additive.

        x (..., n), dx (..., n) (broadcast) -> (..., n).
        """
        x = np.asarray(x, dtype=np.float64)
        dx = np.asarray(dx, dtype=np.float64)
        if x.shape[-1:] != (self.dim,) or dx.shape[-1:] != (self.dim,):
            raise ShapeError(
                f"x, dx: expected shape (..., {self.dim}), got {x.shape} and {dx.shape}"
            )
        out = x + dx
        out[..., 6:9] = so3_log(so3_exp(x[..., 6:9]) @ so3_exp(dx[..., 6:9]))
        return out


def antenna_moments(
    mean: ArrayLike, cov: ArrayLike, lever_arm: ArrayLike, *, error_state: bool = False
) -> tuple[Array, Array]:
    """Antenna positions q = p + R(phi) l (T, 3) and their covariances J P J^T (T, 3, 3)
    from :class:`Inertial3D` moments ``mean`` (T, n) and ``cov`` (T, n, n).

    ``J = [I, 0, -R [l]x J_r(phi), 0]`` (``J_r`` dropped for a local attitude error,
    ``error_state``); p = states 0-2, phi = states 6-8.
    """
    x = np.asarray(mean, dtype=np.float64)
    P = np.asarray(cov, dtype=np.float64)
    lev = as_vector(lever_arm, "lever_arm", 3)
    T, n = x.shape
    R = so3_exp(x[:, 6:9])
    q = x[:, 0:3] + np.einsum("kij,j->ki", R, lev)
    dq = -np.einsum("kij,jl->kil", R, skew(lev))
    if not error_state:
        dq = np.stack([dq[k] @ right_jacobian(x[k, 6:9]) for k in range(T)])
    J = np.zeros((T, 3, n))
    J[:, :, 0:3] = np.eye(3)
    J[:, :, 6:9] = dq
    Pq = np.einsum("kij,kjl,kml->kim", J, P, J)
    return q, 0.5 * (Pq + np.swapaxes(Pq, 1, 2))


# ------------------------------------------------------------------------------ TDOA sensor
@dataclass(frozen=True)
class Tdoa3D:
    """UWB TDOA of a tag at a lever arm from the body origin, for :class:`Inertial3D` states.

    z = |q - b| - |q - a| + e with the antenna ``q = p + R(phi) l`` (``l`` the lever arm in
    the body frame, m), e ~ ``noise`` (``h`` adds ``noise.mean``, ``R`` = ``noise.var``).
    ``H = [u_b - u_a, 0, (u_b - u_a)^T dq/dphi, 0]`` with ``u = (q - anchor) / |q - anchor|``,
    ``dq/dphi = -R [l]x J_r(phi)`` (``error_state=False``) or ``-R [l]x`` (local error).

    Parameters
    ----------
    anchor_a, anchor_b : (3,)
        Anchor positions (m); tdoa = |q - b| - |q - a| (the UTIL convention).
    lever_arm : (3,)
        Antenna position in the body frame (m).
    noise : noise family
        :mod:`roboloc.models.noise` family of the range-difference error (m).
    state_dim : int
        Dimension of the state: the :class:`Inertial3D` state (15 or 9) and any appended
        states (a barometer offset), which the TDOA does not depend on.
    error_state : bool
        Jacobian with respect to the local attitude error (match the motion model's).
    """

    anchor_a: Any
    anchor_b: Any
    lever_arm: Any = (0.0, 0.0, 0.0)
    noise: Any = field(default_factory=lambda: Gaussian1D(0.1))
    state_dim: int = 15
    error_state: bool = False
    _a: Array = field(init=False, repr=False, compare=False)
    _b: Array = field(init=False, repr=False, compare=False)
    _l: Array = field(init=False, repr=False, compare=False)
    _var: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        a = as_vector(self.anchor_a, "anchor_a", 3)
        b = as_vector(self.anchor_b, "anchor_b", 3)
        if np.allclose(a, b):
            raise ModelError(f"anchor_b: equals anchor_a {a.tolist()}; need distinct anchors")
        if int(self.state_dim) < 9:
            raise ConfigError(
                f"state_dim: expected 9 or more (the Inertial3D state, 9 or 15, and appended "
                f"states such as bias.baro's offset), got {self.state_dim!r}"
            )
        var = float(self.noise.var)
        if not np.isfinite(var) or var <= 0:
            raise ModelError(f"noise: expected a finite positive variance, got {var!r}")
        object.__setattr__(self, "_a", a)
        object.__setattr__(self, "_b", b)
        object.__setattr__(self, "_l", as_vector(self.lever_arm, "lever_arm", 3))
        object.__setattr__(self, "_var", var)

    @property
    def dim(self) -> int:
        """m = 1."""
        return 1

    @property
    def is_linear(self) -> bool:
        """False."""
        return False

    def antenna(self, x: Array) -> Array:
        """Antenna position q = p + R(phi) l (m), x (..., n) -> (..., 3)."""
        x = np.asarray(x, dtype=np.float64)
        return x[..., 0:3] + np.einsum("...ij,j->...i", so3_exp(x[..., 6:9]), self._l)

    def _g(self, x: Array) -> Array:
        q = self.antenna(x)
        return np.linalg.norm(q - self._b, axis=-1) - np.linalg.norm(q - self._a, axis=-1)

    def h(self, x: Array) -> Array:
        """Expected measurement, x (..., n) -> (..., 1) (m)."""
        return (self._g(x) + float(self.noise.mean))[..., None]

    def H(self, x: Array) -> Array:
        """Analytic Jacobian (1, n) at one state x (n,)."""
        x = as_vector(x, "x", int(self.state_dim))
        q = self.antenna(x)
        da, db = q - self._a, q - self._b
        g = db / max(float(np.linalg.norm(db)), 1e-12) - da / max(float(np.linalg.norm(da)), 1e-12)
        R = so3_exp(x[6:9])
        dq = -R @ skew(self._l)
        if not self.error_state:
            dq = dq @ right_jacobian(x[6:9])
        out = np.zeros((1, int(self.state_dim)))
        out[0, 0:3] = g
        out[0, 6:9] = g @ dq
        return out

    def R(self, x: Array | None = None) -> Array:
        """[[noise.var]] (m^2)."""
        return np.array([[self._var]])

    def logpdf(self, z: Array, x: Array) -> Array:
        """noise.logpdf(z - g(x)); z (1,), x (..., n) -> (...)."""
        zz = np.asarray(z, dtype=np.float64)[..., 0]
        return np.asarray(self.noise.logpdf(zz - self._g(x)))

    def sample(self, x: Array, rng: np.random.Generator) -> Array:
        """g(x) + noise draw, x (..., n) -> (..., 1)."""
        g = self._g(x)
        return (g + self.noise.sample(np.shape(g), rng))[..., None]
