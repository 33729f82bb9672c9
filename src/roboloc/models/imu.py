"""Inertial measurement: an IMU error model, planar dead reckoning with resets, and motion
models driven by the IMU as control input.

:class:`Imu` turns true specific force and angular rate into readings with scale-factor error,
bias (optionally a random walk) and white noise. :func:`integrate_imu` is the paper's Section VI
dead reckoning: heading from the gyro z rate, body acceleration rotated to the world frame and
integrated twice, with the integration restarted at every decision point ("the IMU was reset
between any two decision points") so that errors do not accumulate across segments.
:class:`InertialPlanar` (and the bias-augmented :class:`InertialPlanarBias`) are motion models
``x' = f(x, u = IMU reading, dt)`` for the Kalman and particle filters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from roboloc.errors import DataError, ModelError, ShapeError, TimeOrderError
from roboloc.models import _spec
from roboloc.models.motion import (
    LOGPDF_JITTER,
    _control,
    _dt,
    _real,
    _state,
    batched_gaussian_logpdf,
    wrap_angle,
)

__all__ = ["Imu", "ImuTrack", "InertialPlanar", "InertialPlanarBias", "integrate_imu"]

Array = NDArray[np.float64]


def _vec3(value: Any, name: str, *, positive: bool = False) -> tuple[float, float, float]:
    a = np.asarray(value, dtype=np.float64)
    if a.ndim == 0:
        a = np.full(3, float(a))
    if a.shape != (3,):
        raise ShapeError(f"{name}: expected 3 values (x, y, z), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ModelError(f"{name}: expected finite values, got {a.tolist()}")
    if positive and np.any(a <= 0.0):
        raise ModelError(f"{name}: expected values > 0, got {a.tolist()}")
    return (float(a[0]), float(a[1]), float(a[2]))


def _k3(x: ArrayLike, name: str) -> Array:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ShapeError(f"{name}: expected shape (K, 3), got {a.shape}")
    return a


@dataclass(frozen=True)
class Imu:
    """Error model of a 3-axis accelerometer + 3-axis gyroscope sampled at ``rate_hz``.

    reading_k = scale * true_k + bias_k + sigma * N(0, 1), per axis, with
    bias_k = bias_0 + bias_walk * sqrt(dt) * (sum of k standard normals) (a random walk).

    Parameters
    ----------
    accel_sigma : float
        Accelerometer white noise, standard deviation *per sample* (m/s^2), >= 0. The noise
        density is ``accel_sigma / sqrt(rate_hz)`` (m/s^2/sqrt(Hz)).
    gyro_sigma : float
        Gyroscope white noise per sample (rad/s), >= 0.
    accel_bias, gyro_bias : 3 floats
        Initial biases (m/s^2, rad/s).
    accel_scale, gyro_scale : 3 floats
        Scale factors (dimensionless, 1 = no scale error; 1.01 reads 1 % high), > 0.
    rate_hz : float
        Sample rate (Hz), > 0; ``1 / rate_hz`` is the default sample interval.
    accel_bias_walk, gyro_bias_walk : float
        Bias random-walk intensities (m/s^2/sqrt(s), rad/s/sqrt(s)), >= 0.
    """

    accel_sigma: float
    gyro_sigma: float
    accel_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gyro_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    accel_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    gyro_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    rate_hz: float = 100.0
    accel_bias_walk: float = 0.0
    gyro_bias_walk: float = 0.0

    def __post_init__(self) -> None:
        for name in ("accel_sigma", "gyro_sigma", "accel_bias_walk", "gyro_bias_walk"):
            object.__setattr__(self, name, _real(getattr(self, name), name, nonneg=True))
        object.__setattr__(self, "rate_hz", _real(self.rate_hz, "rate_hz", positive=True))
        for name in ("accel_bias", "gyro_bias"):
            object.__setattr__(self, name, _vec3(getattr(self, name), name))
        for name in ("accel_scale", "gyro_scale"):
            object.__setattr__(self, name, _vec3(getattr(self, name), name, positive=True))

    @property
    def accel_noise_density(self) -> float:
        """accel_sigma / sqrt(rate_hz) (m/s^2/sqrt(Hz))."""
        return self.accel_sigma / math.sqrt(self.rate_hz)

    @property
    def gyro_noise_density(self) -> float:
        """gyro_sigma / sqrt(rate_hz) (rad/s/sqrt(Hz))."""
        return self.gyro_sigma / math.sqrt(self.rate_hz)

    def sample_with_bias(
        self,
        specific_force_body: ArrayLike,
        omega_body: ArrayLike,
        dt: float | None,
        rng: np.random.Generator,
    ) -> tuple[Array, Array, Array, Array]:
        """As :meth:`sample`, also returning the bias trajectories (K, 3) (m/s^2, rad/s)."""
        f = _k3(specific_force_body, "specific_force_body")
        w = _k3(omega_body, "omega_body")
        if f.shape != w.shape:
            raise ShapeError(
                f"omega_body: expected shape {f.shape} like specific_force_body, got {w.shape}"
            )
        step = 1.0 / self.rate_hz if dt is None else _real(dt, "dt", positive=True)
        K = f.shape[0]
        na = rng.standard_normal((K, 3))
        ng = rng.standard_normal((K, 3))
        ba = np.broadcast_to(np.asarray(self.accel_bias), (K, 3)).copy()
        bg = np.broadcast_to(np.asarray(self.gyro_bias), (K, 3)).copy()
        if self.accel_bias_walk > 0.0 and K > 1:
            steps = self.accel_bias_walk * math.sqrt(step) * rng.standard_normal((K - 1, 3))
            ba[1:] += np.cumsum(steps, axis=0)
        if self.gyro_bias_walk > 0.0 and K > 1:
            steps = self.gyro_bias_walk * math.sqrt(step) * rng.standard_normal((K - 1, 3))
            bg[1:] += np.cumsum(steps, axis=0)
        acc = np.asarray(self.accel_scale) * f + ba + self.accel_sigma * na
        gyr = np.asarray(self.gyro_scale) * w + bg + self.gyro_sigma * ng
        return acc, gyr, ba, bg

    def sample(
        self,
        specific_force_body: ArrayLike,
        omega_body: ArrayLike,
        dt: float | None,
        rng: np.random.Generator,
    ) -> tuple[Array, Array]:
        """Simulate readings from the true body-frame signals.

        Parameters
        ----------
        specific_force_body : array_like (K, 3)
            True specific force in the body frame (m/s^2).
        omega_body : array_like (K, 3)
            True angular rate in the body frame (rad/s).
        dt : float or None
            Sample interval (s) for the bias random walk; ``None`` uses ``1 / rate_hz``.
            The white noise is per sample whatever ``dt``.
        rng : numpy.random.Generator

        Returns
        -------
        acc, gyro : ndarray (K, 3)
            Accelerometer (m/s^2) and gyroscope (rad/s) readings.
        """
        acc, gyr, _, _ = self.sample_with_bias(specific_force_body, omega_body, dt, rng)
        return acc, gyr


@dataclass(frozen=True, eq=False)
class ImuTrack:
    """Planar dead-reckoning result of :func:`integrate_imu`.

    Attributes
    ----------
    t : ndarray (K,)
        Sample times (s).
    position : ndarray (K, 2)
        World-frame position (m), continuous across resets (the sum of segment displacements).
    velocity : ndarray (K, 2)
        World-frame velocity (m/s); at a reset sample, the reset (known) velocity.
    yaw : ndarray (K,)
        Heading (rad), wrapped to [-pi, pi).
    rel_position : ndarray (K, 2)
        Position relative to the start of the sample's segment (m); 0 at each segment start.
    segment : ndarray (K,) of int
        Segment index of each sample (a reset sample starts the next segment).
    seg_t0, seg_t1 : ndarray (S,)
        Start and end time of each segment (s).
    displacement : ndarray (S, 2)
        World-frame displacement over each segment (m).
    heading_change : ndarray (S,)
        Unwrapped heading change over each segment (rad).
    """

    t: Array
    position: Array
    velocity: Array
    yaw: Array
    rel_position: Array
    segment: NDArray[np.int64]
    seg_t0: Array
    seg_t1: Array
    displacement: Array
    heading_change: Array


def _cumtrapz(y: Array, t: Array) -> Array:
    """Cumulative trapezoid integral along axis 0, starting at 0."""
    dt = np.diff(t)
    inc = 0.5 * (y[1:] + y[:-1]) * (dt if y.ndim == 1 else dt[:, None])
    out = np.zeros_like(y)
    out[1:] = np.cumsum(inc, axis=0)
    return out


def integrate_imu(
    t: ArrayLike,
    acc: ArrayLike,
    gyro: ArrayLike,
    *,
    yaw0: float = 0.0,
    v0: ArrayLike = (0.0, 0.0),
    p0: ArrayLike = (0.0, 0.0),
    reset_times: ArrayLike | None = None,
    reset_velocity: ArrayLike | None = None,
    reset_yaw: ArrayLike | None = None,
) -> ImuTrack:
    """Planar strapdown dead reckoning between decision points (paper Section VI).

    yaw(t) = yaw0 + int gz dt; a_world = R(yaw) (ax, ay)_body; v = v0 + int a_world dt;
    p = p0 + int v dt (trapezoid rule; exact for piecewise-linear signals, O(dt^2) otherwise).
    The body acceleration must be gravity-free (a level robot: ax, ay of the specific force).

    At each reset time the velocity integration restarts from the known velocity
    (``reset_velocity``; default zero: the robot is at rest at a decision point) and the
    segment displacement restarts from zero, so a segment's error does not depend on the
    errors of earlier segments. The heading continues from the gyro unless ``reset_yaw`` is
    given.

    Parameters
    ----------
    t : array_like (K,)
        Strictly increasing sample times (s), K >= 2.
    acc : array_like (K, 2) or (K, 3)
        Body-frame acceleration (m/s^2); columns x, y used.
    gyro : array_like (K,) or (K, 3)
        Body z rate gz (rad/s) (column 2 of a (K, 3) array).
    yaw0 : float
        Initial heading (rad).
    v0, p0 : 2 floats
        Initial world velocity (m/s) and position (m).
    reset_times : array_like (R,), optional
        Strictly increasing times in (t[0], t[-1]) (s); each maps to the first sample at or
        after it, which then starts a new segment.
    reset_velocity : array_like (R, 2), optional
        Known world velocity at each reset (m/s); default zeros.
    reset_yaw : array_like (R,), optional
        Known heading at each reset (rad); default: keep integrating the gyro.

    Returns
    -------
    ImuTrack
    """
    tt = np.asarray(t, dtype=np.float64)
    if tt.ndim != 1 or tt.shape[0] < 2:
        raise ShapeError(f"t: expected shape (K,) with K >= 2, got {tt.shape}")
    if not np.all(np.isfinite(tt)):
        raise DataError("t: expected finite times")
    bad = np.flatnonzero(np.diff(tt) <= 0.0)
    if bad.size:
        i = int(bad[0])
        raise TimeOrderError(
            f"t: sample {i + 1} t={tt[i + 1]:.6f} s does not follow t={tt[i]:.6f} s; "
            "IMU times must be strictly increasing"
        )
    K = tt.shape[0]
    a = np.asarray(acc, dtype=np.float64)
    if a.ndim != 2 or a.shape[0] != K or a.shape[1] not in (2, 3):
        raise ShapeError(f"acc: expected shape ({K}, 2) or ({K}, 3), got {a.shape}")
    g = np.asarray(gyro, dtype=np.float64)
    if g.ndim == 2 and g.shape == (K, 3):
        gz = g[:, 2]
    elif g.shape == (K,):
        gz = g
    else:
        raise ShapeError(f"gyro: expected shape ({K},) or ({K}, 3), got {g.shape}")
    ab = a[:, :2]
    if not (np.all(np.isfinite(ab)) and np.all(np.isfinite(gz))):
        raise DataError("acc / gyro: expected finite readings")
    vstart = np.asarray(v0, dtype=np.float64).reshape(2)
    pstart = np.asarray(p0, dtype=np.float64).reshape(2)

    if reset_times is None:
        rt = np.zeros(0)
    else:
        rt = np.atleast_1d(np.asarray(reset_times, dtype=np.float64))
        if rt.ndim != 1:
            raise ShapeError(f"reset_times: expected shape (R,), got {rt.shape}")
    R = rt.shape[0]
    if R and (np.any(np.diff(rt) <= 0.0) or rt[0] <= tt[0] or rt[-1] >= tt[-1]):
        raise DataError(
            f"reset_times: expected strictly increasing times inside ({tt[0]}, {tt[-1]}) s, "
            f"got {rt.tolist()}"
        )
    idx = np.searchsorted(tt, rt, side="left")
    if R and np.any(np.diff(idx) == 0):
        raise DataError("reset_times: two resets map to the same IMU sample; thin them")
    rv = (
        np.zeros((R, 2)) if reset_velocity is None else np.asarray(reset_velocity, dtype=np.float64)
    )
    if rv.shape != (R, 2):
        raise ShapeError(f"reset_velocity: expected shape ({R}, 2), got {rv.shape}")
    ry = None if reset_yaw is None else np.asarray(reset_yaw, dtype=np.float64).reshape(-1)
    if ry is not None and ry.shape != (R,):
        raise ShapeError(f"reset_yaw: expected shape ({R},), got {ry.shape}")

    bounds = [0, *[int(i) for i in idx], K - 1]
    S = len(bounds) - 1
    pos = np.zeros((K, 2))
    vel = np.zeros((K, 2))
    yaw = np.zeros(K)
    rel = np.zeros((K, 2))
    seg = np.zeros(K, dtype=np.int64)
    disp = np.zeros((S, 2))
    dyaw = np.zeros(S)
    ystart = float(yaw0)
    for s in range(S):
        i0, i1 = bounds[s], bounds[s + 1]
        sl = slice(i0, i1 + 1)
        ts = tt[sl]
        ys = ystart + _cumtrapz(gz[sl], ts)
        c, sn = np.cos(ys), np.sin(ys)
        aw = np.stack([c * ab[sl, 0] - sn * ab[sl, 1], sn * ab[sl, 0] + c * ab[sl, 1]], axis=-1)
        vs = vstart + _cumtrapz(aw, ts)
        ps = _cumtrapz(vs, ts)
        pos[sl] = pstart + ps
        vel[sl] = vs
        yaw[sl] = ys
        rel[sl] = ps
        seg[sl] = s
        disp[s] = ps[-1]
        dyaw[s] = ys[-1] - ys[0]
        # next segment starts from the known state at sample i1
        pstart = pos[i1].copy()
        ystart = float(ys[-1]) if ry is None or s >= R else float(ry[s])
        if s < R:
            vstart = rv[s].copy()
            vel[i1] = vstart
            yaw[i1] = ystart
            rel[i1] = 0.0
            seg[i1] = s + 1
    t0 = tt[np.asarray(bounds[:-1])]
    t1 = tt[np.asarray(bounds[1:])]
    return ImuTrack(
        t=tt,
        position=pos,
        velocity=vel,
        yaw=wrap_angle(yaw),
        rel_position=rel,
        segment=seg,
        seg_t0=t0,
        seg_t1=t1,
        displacement=disp,
        heading_change=dyaw,
    )


# --------------------------------------------------------------------------------------------
# IMU-driven motion models
# --------------------------------------------------------------------------------------------


def _rot_acc(psi_m: Array, ax: Array, ay: Array) -> tuple[Array, Array, Array, Array]:
    c, s = np.cos(psi_m), np.sin(psi_m)
    return c * ax - s * ay, s * ax + c * ay, c, s


def _inertial_f(x: Array, ax: Array, ay: Array, gz: Array, dt: float) -> Array:
    """Propagate the first five entries [x, y, vx, vy, yaw] of x (..., >=5)."""
    psi = x[..., 4]
    awx, awy, _, _ = _rot_acc(psi + 0.5 * gz * dt, ax, ay)
    apx, apy, _, _ = _rot_acc(psi + gz * dt / 3.0, ax, ay)
    shape = np.broadcast_shapes(x.shape[:-1], np.shape(awx))
    out = np.array(np.broadcast_to(x, (*shape, x.shape[-1])))
    out[..., 0] += x[..., 2] * dt + 0.5 * apx * dt**2
    out[..., 1] += x[..., 3] * dt + 0.5 * apy * dt**2
    out[..., 2] += awx * dt
    out[..., 3] += awy * dt
    out[..., 4] = wrap_angle(psi + gz * dt)
    return out


def _inertial_F5(x: Array, ax: float, ay: float, gz: float, dt: float) -> Array:
    awx, awy, _, _ = _rot_acc(np.asarray(x[4] + 0.5 * gz * dt), np.asarray(ax), np.asarray(ay))
    apx, apy, _, _ = _rot_acc(np.asarray(x[4] + gz * dt / 3.0), np.asarray(ax), np.asarray(ay))
    F = np.eye(5)
    F[0, 2] = F[1, 3] = dt
    F[0, 4] = -0.5 * dt**2 * float(apy)
    F[1, 4] = 0.5 * dt**2 * float(apx)
    F[2, 4] = -dt * float(awy)
    F[3, 4] = dt * float(awx)
    return F


def _inertial_Gn(x: Array, ax: Array, ay: Array, gz: Array, dt: float) -> Array:
    """(df/du) / dt for u = (ax, ay, gz), shape (..., 5, 3)."""
    awx, awy, c, s = _rot_acc(x[..., 4] + 0.5 * gz * dt, ax, ay)
    apx, apy, cp, sp = _rot_acc(x[..., 4] + gz * dt / 3.0, ax, ay)
    shape = np.broadcast_shapes(x.shape[:-1], np.shape(awx))
    G = np.zeros((*shape, 5, 3))
    h = 0.5 * dt
    G[..., 0, 0], G[..., 0, 1], G[..., 0, 2] = h * cp, -h * sp, -h * dt / 3.0 * apy
    G[..., 1, 0], G[..., 1, 1], G[..., 1, 2] = h * sp, h * cp, h * dt / 3.0 * apx
    G[..., 2, 0], G[..., 2, 1], G[..., 2, 2] = c, -s, -h * awy
    G[..., 3, 0], G[..., 3, 1], G[..., 3, 2] = s, c, h * awx
    G[..., 4, 2] = 1.0
    return G


@dataclass(frozen=True)
class InertialPlanar:
    """Planar inertial navigation with the IMU reading as control input.

    State ``[x, y, vx, vy, yaw]`` (m, m, m/s, m/s, rad); control ``u = (ax, ay, gz)``: body
    acceleration (m/s^2, gravity-free) and yaw rate (rad/s), held over dt. The heading turns
    linearly during the step, and the rotated acceleration is evaluated where its integrals
    are centred (local error O(dt^4) in position, O(dt^3) in velocity):
    v' = v + R(yaw + gz dt / 2) (ax, ay) dt, p' = p + v dt + R(yaw + gz dt / 3) (ax, ay) dt^2 / 2,
    yaw' = wrap(yaw + gz dt).

    Q = G Sigma_u(dt) G^T with G = df/du and Sigma_u(dt) = diag(sa^2, sa^2, sg^2) /
    (rate_hz dt): the reading averaged over dt seconds holds rate_hz dt independent samples of
    per-sample noise (sa, sg), so Q grows linearly with dt and equals one sample's effect at
    dt = 1 / rate_hz. ``sample`` perturbs the controls per particle with exactly Sigma_u.

    Parameters
    ----------
    accel_sigma : float
        Accelerometer noise per sample (m/s^2), >= 0 (as :class:`Imu`).
    gyro_sigma : float
        Gyro noise per sample (rad/s), >= 0.
    rate_hz : float
        IMU sample rate (Hz), > 0.
    """

    accel_sigma: float
    gyro_sigma: float
    rate_hz: float = 100.0

    def __post_init__(self) -> None:
        for name in ("accel_sigma", "gyro_sigma"):
            object.__setattr__(self, name, _real(getattr(self, name), name, nonneg=True))
        object.__setattr__(self, "rate_hz", _real(self.rate_hz, "rate_hz", positive=True))

    @classmethod
    def from_imu(cls, imu: Imu) -> InertialPlanar:
        """Use an :class:`Imu`'s per-sample sigmas and rate."""
        return cls(imu.accel_sigma, imu.gyro_sigma, imu.rate_hz)

    @property
    def dim(self) -> int:
        """n = 5."""
        return 5

    @property
    def is_linear(self) -> bool:
        """False."""
        return False

    @property
    def angle_indices(self) -> tuple[int, ...]:
        """(4,): yaw."""
        return (4,)

    @property
    def _sig_d(self) -> Array:
        """Control noise intensity diag(sa^2, sa^2, sg^2) / rate_hz (per second)."""
        return (
            np.array([self.accel_sigma**2, self.accel_sigma**2, self.gyro_sigma**2]) / self.rate_hz
        )

    def _controls(self, x: Array, u: Array | None) -> tuple[Array, Array, Array]:
        uu = _control(u, 3)
        return uu[..., 0], uu[..., 1], uu[..., 2]

    def compiled_spec(self) -> _spec.MotionSpec:
        """Compiled form (kind ``MOTION_INERTIAL``, params ``sigma^2 / rate_hz`` for
        (ax, ay, gz))."""
        return _spec.motion_spec(_spec.MOTION_INERTIAL, self._sig_d, 5, 3, (4,), False)

    def f(self, x: Array, u: Array | None, dt: float) -> Array:
        """Noise-free transition, x (..., n) -> (..., n); ``u = None`` means zero readings."""
        xs = _state(x, self.dim)
        ax, ay, gz = self._controls(xs, u)
        return _inertial_f(xs, ax, ay, gz, _dt(dt))

    def F(self, x: Array, u: Array | None, dt: float) -> Array:
        """Analytic df/dx at x (n,), shape (n, n)."""
        xs = _state(x, self.dim)
        ax, ay, gz = self._controls(xs, u)
        return _inertial_F5(xs, float(ax), float(ay), float(gz), _dt(dt))

    def _Q_batch(self, x: Array, u: Array | None, dt: float) -> Array:
        dt = _dt(dt)
        ax, ay, gz = self._controls(x, u)
        G = _inertial_Gn(x, ax, ay, gz, dt)
        return np.asarray(dt * (G * self._sig_d) @ np.swapaxes(G, -1, -2))

    def Q(self, x: Array, u: Array | None, dt: float) -> Array:
        """G Sigma_u(dt) G^T at x (n,), shape (n, n) (see the class docstring)."""
        return self._Q_batch(_state(x, self.dim), u, dt)

    def sample(self, x: Array, u: Array | None, dt: float, rng: np.random.Generator) -> Array:
        """Perturb (ax, ay, gz) per particle by N(0, Sigma_u(dt)) and propagate with f."""
        dt = _dt(dt)
        xs = _state(x, self.dim)
        if dt == 0.0:
            return self.f(xs, u, 0.0)
        uu = _control(u, 3)
        shape = np.broadcast_shapes(xs.shape[:-1], uu.shape[:-1])
        du = rng.standard_normal((*shape, 3)) * np.sqrt(self._sig_d / dt)
        return self.f(xs, uu + du, dt)

    def logpdf(self, x_new: Array, x_old: Array, u: Array | None, dt: float) -> Array:
        """Gaussian approximation N(f(x_old), Q(x_old) + LOGPDF_JITTER I), wrapped yaw
        residual (Q has rank 3 of 5, hence the jitter)."""
        xo = _state(x_old, self.dim)
        r = np.asarray(x_new, dtype=np.float64) - self.f(xo, u, dt)
        r[..., 4] = wrap_angle(r[..., 4])
        Q = self._Q_batch(xo, u, dt) + LOGPDF_JITTER * np.eye(self.dim)
        return batched_gaussian_logpdf(r, Q)


@dataclass(frozen=True)
class InertialPlanarBias(InertialPlanar):
    """:class:`InertialPlanar` with the IMU biases as states (online bias estimation).

    State ``[x, y, vx, vy, yaw, bax, bay, bgz]``; the kinematics use the corrected readings
    (ax - bax, ay - bay, gz - bgz); the biases are random walks,
    b' = b + N(0, walk^2 dt). F = [[F5, -G], [0, I]] with G = df5/du; Q = blockdiag(G
    Sigma_u G^T, walk^2 dt) (the bias walk during the step is not propagated into the
    kinematics: a second-order effect).

    Parameters
    ----------
    accel_sigma, gyro_sigma, rate_hz :
        As :class:`InertialPlanar`.
    accel_bias_walk : float
        Accelerometer bias random-walk intensity (m/s^2/sqrt(s)), >= 0.
    gyro_bias_walk : float
        Gyro bias random-walk intensity (rad/s/sqrt(s)), >= 0.
    """

    accel_bias_walk: float = 0.0
    gyro_bias_walk: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("accel_bias_walk", "gyro_bias_walk"):
            object.__setattr__(self, name, _real(getattr(self, name), name, nonneg=True))

    @classmethod
    def from_imu(cls, imu: Imu) -> InertialPlanarBias:
        """Use an :class:`Imu`'s sigmas, rate and bias walks (x/y accel, z gyro)."""
        return cls(
            imu.accel_sigma, imu.gyro_sigma, imu.rate_hz, imu.accel_bias_walk, imu.gyro_bias_walk
        )

    @property
    def dim(self) -> int:
        """n = 8."""
        return 8

    @property
    def _walk(self) -> Array:
        w = np.array([self.accel_bias_walk, self.accel_bias_walk, self.gyro_bias_walk])
        return np.asarray(w * w, dtype=np.float64)

    def _controls(self, x: Array, u: Array | None) -> tuple[Array, Array, Array]:
        uu = _control(u, 3)
        return uu[..., 0] - x[..., 5], uu[..., 1] - x[..., 6], uu[..., 2] - x[..., 7]

    def compiled_spec(self) -> _spec.MotionSpec:
        """Compiled form (kind ``MOTION_INERTIAL_BIAS``, params ``[sigma^2 / rate_hz (3),
        walk^2 (3)]``)."""
        own = [*self._sig_d, *self._walk]
        return _spec.motion_spec(_spec.MOTION_INERTIAL_BIAS, own, 8, 3, (4,), False)

    def F(self, x: Array, u: Array | None, dt: float) -> Array:
        """Analytic df/dx at x (8,), shape (8, 8)."""
        dt = _dt(dt)
        xs = _state(x, self.dim)
        ax, ay, gz = self._controls(xs, u)
        out = np.eye(8)
        out[:5, :5] = _inertial_F5(xs, float(ax), float(ay), float(gz), dt)
        out[:5, 5:] = -dt * _inertial_Gn(xs, ax, ay, gz, dt)
        return out

    def _Q_batch(self, x: Array, u: Array | None, dt: float) -> Array:
        dt = _dt(dt)
        ax, ay, gz = self._controls(x, u)
        G = _inertial_Gn(x, ax, ay, gz, dt)
        Q = np.zeros((*G.shape[:-2], 8, 8))
        Q[..., :5, :5] = dt * (G * self._sig_d) @ np.swapaxes(G, -1, -2)
        i = np.arange(5, 8)
        Q[..., i, i] = self._walk * dt
        return Q

    def sample(self, x: Array, u: Array | None, dt: float, rng: np.random.Generator) -> Array:
        """Perturbed controls through f, then bias random-walk steps."""
        dt = _dt(dt)
        xs = _state(x, self.dim)
        out = super().sample(xs, u, dt, rng)
        if dt > 0.0 and np.any(self._walk > 0.0):
            out[..., 5:] += np.sqrt(self._walk * dt) * rng.standard_normal((*out.shape[:-1], 3))
        return out
