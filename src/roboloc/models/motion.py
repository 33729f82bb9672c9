"""Physical motion (process) models of a mobile robot, each with analytic Jacobians.

Every model implements :class:`~roboloc.models.base.MotionModel`: ``f(x, u, dt)`` broadcasts
over leading axes of ``x (..., n)``; ``F`` and ``Q`` are for a single state ``x (n,)``;
``sample`` draws ``x_{k+1} ~ p(x_{k+1} | x_k)`` for particles ``(N, n)``; ``logpdf`` evaluates the
(Gaussian) transition density. State layouts are part of the API:

=====================  =================================  ========================
model                  state                              control u
=====================  =================================  ========================
PaperScalar            [x]                                None or (v,)
ConstantVelocity       [x, y, (z), vx, vy, (vz)]          None or acceleration
RandomWalk             [x, (y), (z)]                      None or velocity
Unicycle               [x, y, yaw]                        (v, omega)
DifferentialDrive      [x, y, yaw]                        (v_left, v_right)
Unicycle3D             [x, y, z, yaw]                     (v, omega, vz)
=====================  =================================  ========================

Units are SI (m, s, rad). Angles are wrapped to [-pi, pi) and listed in ``angle_indices``.
Process noise follows one convention throughout: noise is white in continuous time, so the
variance it adds grows linearly with ``dt`` (a random walk), and a ``dt = 0`` step adds none.
The IMU-driven models (``InertialPlanar``) live in :mod:`roboloc.models.imu`.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from roboloc.core.validate import as_real as _real
from roboloc.core.validate import wrap_angle
from roboloc.errors import ModelError, ShapeError
from roboloc.models import _spec

__all__ = [
    "LOGPDF_JITTER",
    "ConstantTurnRate",
    "ConstantVelocity",
    "DifferentialDrive",
    "PaperScalar",
    "RandomWalk",
    "Unicycle",
    "Unicycle3D",
    "batched_gaussian_logpdf",
    "wrap_angle",
]

Array = NDArray[np.float64]

#: Variance (state units^2) added to the diagonal of Q in ``logpdf`` only, so that the
#: Gaussian transition density exists when Q is singular (a unicycle cannot slide sideways,
#: a ``dt = 0`` step adds no noise).
LOGPDF_JITTER = 1e-10

_SMALL_ARC = 1e-2


def _dims(value: Any, name: str, allowed: tuple[int, ...]) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value not in allowed:
        raise ModelError(f"{name}: expected one of {allowed}, got {value!r}")
    return int(value)


def _dt(dt: float) -> float:
    d = float(dt)
    if not math.isfinite(d) or d < 0.0:
        raise ModelError(f"dt: expected a finite time step >= 0 s, got {dt!r}")
    return d


def _control(u: ArrayLike | None, k: int, name: str = "u") -> Array:
    """Control as float array (..., k); ``None`` means zeros."""
    if u is None:
        return np.zeros(k)
    a = np.asarray(u, dtype=np.float64)
    if a.ndim == 0 and k == 1:
        a = a.reshape(1)
    if a.ndim == 0 or a.shape[-1] != k:
        raise ShapeError(f"{name}: expected a control of shape ({k},), got {a.shape}")
    return a


def _state(x: ArrayLike, n: int, name: str = "x") -> Array:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 0 or a.shape[-1] != n:
        raise ShapeError(f"{name}: expected a state of shape (..., {n}), got {a.shape}")
    return a


def batched_gaussian_logpdf(resid: ArrayLike, cov: ArrayLike) -> Array:
    """log N(resid; 0, cov) with residuals (..., m) and covariances (m, m) or (..., m, m)."""
    r = np.asarray(resid, dtype=np.float64)
    c = np.asarray(cov, dtype=np.float64)
    m = r.shape[-1]
    shape = np.broadcast_shapes(r.shape[:-1], c.shape[:-2])
    L = np.linalg.cholesky(c)
    rb = np.broadcast_to(r, (*shape, m))
    Lb = np.broadcast_to(L, (*shape, m, m))
    sol = np.linalg.solve(Lb, rb[..., None])[..., 0]
    logdet = 2.0 * np.sum(np.log(np.diagonal(Lb, axis1=-2, axis2=-1)), axis=-1)
    return np.asarray(-0.5 * (np.sum(sol**2, axis=-1) + logdet + m * math.log(2.0 * math.pi)))


def _psd_sqrt(cov: Array) -> Array:
    """A factor L with L L^T = cov for a PSD (possibly singular) matrix."""
    try:
        return np.asarray(np.linalg.cholesky(cov), dtype=np.float64)
    except np.linalg.LinAlgError:
        w, V = np.linalg.eigh(cov)
        return np.asarray(V * np.sqrt(np.clip(w, 0.0, None)))


def _sample_additive(mean: Array, cov: Array, rng: np.random.Generator) -> Array:
    L = _psd_sqrt(cov)
    return np.asarray(mean + rng.standard_normal(mean.shape) @ L.T)


# --------------------------------------------------------------------------------------------
# Paper's scalar model
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PaperScalar:
    """The paper's one-dimensional process model (eq. 7, eq. 25).

    x(t + dt) = phi x(t) + v dt + e_r,   e_r ~ N(0, Q(dt)),   Q(dt) = sigma_r^2 dt / dt_ref.

    State ``[x]`` (m). The velocity ``v`` is ``u[0]`` when a control is passed, else the field
    ``velocity``. The paper writes eq. 7 per decision interval, so ``sigma_r`` is the standard
    deviation of the process error e_r over one reference interval ``dt_ref`` (Section V-A:
    straight-line runs between two decision points). For other step lengths the error is
    treated as a random walk: independent errors over consecutive sub-intervals add their
    variances, so Q grows linearly with dt, and ``Q(dt1) + Q(dt2) = Q(dt1 + dt2)`` for
    ``phi = 1``. ``phi`` multiplies the state once per step, whatever dt.

    Parameters
    ----------
    phi : float
        State transition factor Phi (dimensionless); 1 for a robot that keeps its position.
    velocity : float
        Commanded velocity (m/s) used when no control is passed.
    sigma_r : float
        Process-error standard deviation over ``dt_ref`` (m), >= 0.
    dt_ref : float
        Reference interval (s) at which ``sigma_r`` was calibrated, > 0.
    """

    phi: float = 1.0
    velocity: float = 0.0
    sigma_r: float = 0.1
    dt_ref: float = 1.0
    angle_indices: ClassVar[tuple[int, ...]] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "phi", _real(self.phi, "phi"))
        object.__setattr__(self, "velocity", _real(self.velocity, "velocity"))
        object.__setattr__(self, "sigma_r", _real(self.sigma_r, "sigma_r", nonneg=True))
        object.__setattr__(self, "dt_ref", _real(self.dt_ref, "dt_ref", positive=True))

    @property
    def dim(self) -> int:
        """State dimension n = 1."""
        return 1

    @property
    def is_linear(self) -> bool:
        """True: f = F x + B u with F = [[phi]], B = [[dt]]."""
        return True

    def B(self, dt: float) -> Array:
        """Control matrix [[dt]] for u = (v,)."""
        return np.array([[_dt(dt)]])

    def f(self, x: Array, u: Array | None, dt: float) -> Array:
        """phi x + v dt, x (..., 1) -> (..., 1)."""
        dt = _dt(dt)
        v = np.asarray(self.velocity) if u is None else _control(u, 1)
        return np.asarray(self.phi * _state(x, 1) + v * dt)

    def F(self, x: Array, u: Array | None, dt: float) -> Array:
        """[[phi]]."""
        return np.array([[self.phi]])

    def Q(self, x: Array | None, u: Array | None, dt: float) -> Array:
        """[[sigma_r^2 dt / dt_ref]] (m^2)."""
        return np.array([[self.sigma_r**2 * _dt(dt) / self.dt_ref]])

    def sample(self, x: Array, u: Array | None, dt: float, rng: np.random.Generator) -> Array:
        """f(x, u, dt) + N(0, Q(dt)) per particle, x (N, 1) -> (N, 1)."""
        mean = self.f(x, u, dt)
        return np.asarray(
            mean + math.sqrt(self.Q(None, u, dt)[0, 0]) * rng.standard_normal(mean.shape)
        )

    def logpdf(self, x_new: Array, x_old: Array, u: Array | None, dt: float) -> Array:
        """log N(x_new; f(x_old), Q + LOGPDF_JITTER)."""
        r = np.asarray(x_new, dtype=np.float64) - self.f(x_old, u, dt)
        return batched_gaussian_logpdf(r, self.Q(None, u, dt) + LOGPDF_JITTER)


# --------------------------------------------------------------------------------------------
# Linear kinematic models
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ConstantVelocity:
    """Nearly-constant-velocity model: white-noise acceleration, exact discretisation.

    State ``[x, y, vx, vy]`` (dims=2) or ``[x, y, z, vx, vy, vz]`` (dims=3), m and m/s.

    x_{k+1} = F(dt) x_k + B(dt) u + w,  F = [[I, dt I], [0, I]],  B = [[dt^2/2 I], [dt I]],
    Q(dt) per axis i = q_i [[dt^3/3, dt^2/2], [dt^2/2, dt]] (the Van Loan discretisation of
    a continuous white acceleration of power spectral density q_i).

    Parameters
    ----------
    dims : int
        Number of spatial axes, 2 or 3.
    accel_psd : float or sequence of float
        Power spectral density q of the white acceleration (m^2/s^3), >= 0; a scalar (same
        for every axis) or one value per axis.

    Notes
    -----
    The optional control ``u`` (dims,) is a known acceleration (m/s^2), held over dt.
    """

    dims: int = 2
    accel_psd: float | tuple[float, ...] = 1.0
    angle_indices: ClassVar[tuple[int, ...]] = ()
    _q: Array = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        d = _dims(self.dims, "dims", (2, 3))
        q = self.accel_psd
        if isinstance(q, (Sequence, np.ndarray)):
            vals = list(np.asarray(q, dtype=np.float64).ravel())
            if len(vals) != d:
                raise ShapeError(f"accel_psd: expected a scalar or {d} values, got {len(vals)}")
            qs = tuple(_real(v, f"accel_psd[{i}]", nonneg=True) for i, v in enumerate(vals))
            object.__setattr__(self, "accel_psd", qs)
        else:
            qs = (_real(q, "accel_psd", nonneg=True),) * d
            object.__setattr__(self, "accel_psd", float(qs[0]))
        object.__setattr__(self, "_q", np.asarray(qs))

    @property
    def dim(self) -> int:
        """State dimension n = 2 * dims."""
        return 2 * int(self.dims)

    @property
    def is_linear(self) -> bool:
        """True."""
        return True

    def F(self, x: Array | None, u: Array | None, dt: float) -> Array:
        """[[I, dt I], [0, I]], shape (n, n)."""
        d = int(self.dims)
        out = np.eye(2 * d)
        out[:d, d:] = _dt(dt) * np.eye(d)
        return out

    def B(self, dt: float) -> Array:
        """Control matrix [[dt^2/2 I], [dt I]], shape (n, dims)."""
        d, dt = int(self.dims), _dt(dt)
        return np.vstack([0.5 * dt**2 * np.eye(d), dt * np.eye(d)])

    def f(self, x: Array, u: Array | None, dt: float) -> Array:
        """F x + B u, x (..., n) -> (..., n)."""
        out = _state(x, self.dim) @ self.F(None, None, dt).T
        if u is not None:
            out = out + _control(u, int(self.dims)) @ self.B(dt).T
        return np.asarray(out)

    def Q(self, x: Array | None, u: Array | None, dt: float) -> Array:
        """Discretised white-noise-acceleration covariance, shape (n, n)."""
        d, dt = int(self.dims), _dt(dt)
        out = np.zeros((2 * d, 2 * d))
        i = np.arange(d)
        out[i, i] = self._q * dt**3 / 3.0
        out[i, d + i] = out[d + i, i] = self._q * dt**2 / 2.0
        out[d + i, d + i] = self._q * dt
        return out

    def compiled_spec(self) -> _spec.MotionSpec:
        """Compiled form (kind ``MOTION_CONSTANT_VELOCITY``, params ``[dims, q_1..q_dims]``)."""
        d = int(self.dims)
        return _spec.motion_spec(_spec.MOTION_CONSTANT_VELOCITY, [d, *self._q], 2 * d, d, (), True)

    def sample(self, x: Array, u: Array | None, dt: float, rng: np.random.Generator) -> Array:
        """f(x, u, dt) + N(0, Q(dt)), x (N, n) -> (N, n)."""
        return _sample_additive(self.f(x, u, dt), self.Q(None, u, dt), rng)

    def logpdf(self, x_new: Array, x_old: Array, u: Array | None, dt: float) -> Array:
        """log N(x_new; f(x_old), Q + LOGPDF_JITTER I)."""
        r = np.asarray(x_new, dtype=np.float64) - self.f(x_old, u, dt)
        return batched_gaussian_logpdf(r, self.Q(None, u, dt) + LOGPDF_JITTER * np.eye(self.dim))


@dataclass(frozen=True)
class RandomWalk:
    """Position-only random walk (the grid filter's model), optionally with a known velocity.

    State ``[x]``, ``[x, y]`` or ``[x, y, z]`` (m). x_{k+1} = x_k + u dt + w,
    w ~ N(0, sigma_rate^2 dt I): F = I, B = dt I. Without a control u = 0.

    Parameters
    ----------
    dims : int
        1, 2 or 3.
    sigma_rate : float
        Diffusion (m / sqrt(s)), >= 0: the standard deviation of the displacement per
        axis after 1 s.
    """

    dims: int = 2
    sigma_rate: float = 0.1
    angle_indices: ClassVar[tuple[int, ...]] = ()

    def __post_init__(self) -> None:
        _dims(self.dims, "dims", (1, 2, 3))
        object.__setattr__(self, "sigma_rate", _real(self.sigma_rate, "sigma_rate", nonneg=True))

    @property
    def dim(self) -> int:
        """State dimension n = dims."""
        return int(self.dims)

    @property
    def is_linear(self) -> bool:
        """True."""
        return True

    def F(self, x: Array | None, u: Array | None, dt: float) -> Array:
        """Identity (n, n)."""
        return np.eye(self.dim)

    def B(self, dt: float) -> Array:
        """dt I, shape (n, n)."""
        return _dt(dt) * np.eye(self.dim)

    def f(self, x: Array, u: Array | None, dt: float) -> Array:
        """x + u dt."""
        dt = _dt(dt)
        xs = _state(x, self.dim)
        return np.asarray(xs + _control(u, self.dim) * dt) if u is not None else xs.copy()

    def Q(self, x: Array | None, u: Array | None, dt: float) -> Array:
        """sigma_rate^2 dt I (m^2)."""
        return self.sigma_rate**2 * _dt(dt) * np.eye(self.dim)

    def compiled_spec(self) -> _spec.MotionSpec:
        """Compiled form (kind ``MOTION_RANDOM_WALK``, params ``[dims, sigma_rate]``)."""
        d = int(self.dims)
        return _spec.motion_spec(
            _spec.MOTION_RANDOM_WALK, [d, float(self.sigma_rate)], d, d, (), True
        )

    def sample(self, x: Array, u: Array | None, dt: float, rng: np.random.Generator) -> Array:
        """f(x, u, dt) + N(0, Q(dt))."""
        mean = self.f(x, u, dt)
        return np.asarray(
            mean + self.sigma_rate * math.sqrt(_dt(dt)) * rng.standard_normal(mean.shape)
        )

    def logpdf(self, x_new: Array, x_old: Array, u: Array | None, dt: float) -> Array:
        """log N(x_new; f(x_old), Q + LOGPDF_JITTER I)."""
        r = np.asarray(x_new, dtype=np.float64) - self.f(x_old, u, dt)
        return batched_gaussian_logpdf(r, self.Q(None, u, dt) + LOGPDF_JITTER * np.eye(self.dim))


# --------------------------------------------------------------------------------------------
# Unicycle kinematics
# --------------------------------------------------------------------------------------------


def arc_terms(a: ArrayLike) -> tuple[Array, Array, Array, Array]:
    """S(a) = sin(a)/a, C(a) = (1 - cos a)/a and their derivatives dS/da, dC/da.

    Stable for a -> 0 (S -> 1, C -> 0): S via ``np.sinc``, C = sin(a/2) S(a/2), and the
    derivatives by their Taylor series for |a| < 1e-2.
    """
    a = np.asarray(a, dtype=np.float64)
    S = np.sinc(a / np.pi)
    C = np.sin(0.5 * a) * np.sinc(0.5 * a / np.pi)
    small = np.abs(a) < _SMALL_ARC
    aa = np.where(small, 1.0, a)
    dS_big = (aa * np.cos(aa) - np.sin(aa)) / aa**2
    dC_big = (aa * np.sin(aa) - 2.0 * np.sin(0.5 * aa) ** 2) / aa**2
    a2 = a * a
    dS_small = a * (-1.0 / 3.0 + a2 * (1.0 / 30.0 - a2 / 840.0))
    dC_small = 0.5 + a2 * (-1.0 / 8.0 + a2 / 144.0)
    return S, C, np.where(small, dS_small, dS_big), np.where(small, dC_small, dC_big)


class _PlanarKinematics:
    """Shared unicycle machinery. Subclasses define the state layout (``_has_z``), the map
    ``_M`` (c x k) from their control to the unicycle controls c = (v, omega[, vz]) and the
    control noise intensities ``_sig_u`` (k,) (units of u times sqrt(s))."""

    _has_z: ClassVar[bool] = False
    _k: ClassVar[int] = 2
    sigma_pos: float

    @property
    def _M(self) -> Array:
        raise NotImplementedError

    @property
    def _sig_u(self) -> Array:
        raise NotImplementedError

    @property
    def _yaw(self) -> int:
        return 3 if self._has_z else 2

    @property
    def dim(self) -> int:
        """State dimension n."""
        return 4 if self._has_z else 3

    @property
    def is_linear(self) -> bool:
        """False."""
        return False

    @property
    def angle_indices(self) -> tuple[int, ...]:
        """The yaw index."""
        return (self._yaw,)

    def _c(self, u: Array | None) -> Array:
        return np.asarray(_control(u, self._k) @ self._M.T)

    def compiled_spec(self) -> _spec.MotionSpec | None:
        """Compiled form (kind ``MOTION_UNICYCLE``, params ``[M (2x2 row-major), sigma_u (2),
        sigma_pos]``); ``None`` for the 3-D variant."""
        if self._has_z:
            return None
        own = [*np.asarray(self._M, dtype=np.float64).ravel(), *self._sig_u, self.sigma_pos]
        return _spec.motion_spec(_spec.MOTION_UNICYCLE, own, 3, 2, (2,), False)

    def f(self, x: Array, u: Array | None, dt: float) -> Array:
        """Exact arc integration for constant controls over dt, x (..., n) -> (..., n).

        x' = x + v dt (cos(yaw) S - sin(yaw) C), y' = y + v dt (sin(yaw) S + cos(yaw) C),
        yaw' = wrap(yaw + omega dt), with S = sin(a)/a, C = (1 - cos a)/a, a = omega dt
        (equal to the closed-form arc v/omega (sin(yaw + a) - sin(yaw)), ... and to the
        straight line for omega -> 0).
        """
        dt = _dt(dt)
        xs = _state(x, self.dim)
        c = self._c(u)
        shape = np.broadcast_shapes(xs.shape[:-1], c.shape[:-1])
        out = np.array(np.broadcast_to(xs, (*shape, self.dim)))
        v, w = c[..., 0], c[..., 1]
        th = out[..., self._yaw]
        S, C, _, _ = arc_terms(w * dt)
        ct, st = np.cos(th), np.sin(th)
        out[..., 0] += v * dt * (ct * S - st * C)
        out[..., 1] += v * dt * (st * S + ct * C)
        if self._has_z:
            out[..., 2] += c[..., 2] * dt
        out[..., self._yaw] = wrap_angle(th + w * dt)
        return out

    def F(self, x: Array, u: Array | None, dt: float) -> Array:
        """Jacobian df/dx at x (n,): identity plus d(x', y')/d yaw = (-dy, dx)."""
        dt = _dt(dt)
        xs = _state(x, self.dim)
        c = self._c(u)
        v, w = float(c[0]), float(c[1])
        th = float(xs[self._yaw])
        S, C, _, _ = arc_terms(w * dt)
        ct, st = math.cos(th), math.sin(th)
        dx = v * dt * (ct * S - st * C)
        dy = v * dt * (st * S + ct * C)
        out = np.eye(self.dim)
        out[0, self._yaw] = -dy
        out[1, self._yaw] = dx
        return out

    def _Gn(self, x: Array, c: Array, dt: float) -> Array:
        """(df/dc) / dt, shape (..., n, len(c)); finite at dt = 0."""
        th = x[..., self._yaw]
        v, w = c[..., 0], c[..., 1]
        S, C, dS, dC = arc_terms(w * dt)
        ct, st = np.cos(th), np.sin(th)
        shape = np.broadcast_shapes(th.shape, v.shape)
        nc = c.shape[-1]
        G = np.zeros((*shape, self.dim, nc))
        G[..., 0, 0] = ct * S - st * C
        G[..., 1, 0] = st * S + ct * C
        G[..., 0, 1] = v * dt * (ct * dS - st * dC)
        G[..., 1, 1] = v * dt * (st * dS + ct * dC)
        G[..., self._yaw, 1] = 1.0
        if self._has_z:
            G[..., 2, 2] = 1.0
        return G

    def _Q_batch(self, x: Array, u: Array | None, dt: float) -> Array:
        dt = _dt(dt)
        c = self._c(u)
        G = self._Gn(x, c, dt)
        Su = np.diag(self._sig_u**2)
        Sc = self._M @ Su @ self._M.T
        Q = dt * (G @ Sc @ np.swapaxes(G, -1, -2))
        npos = 3 if self._has_z else 2
        idx = np.arange(npos)
        Q[..., idx, idx] += self.sigma_pos**2 * dt
        return np.asarray(Q)

    def Q(self, x: Array, u: Array | None, dt: float) -> Array:
        """First-order process noise at x (n,), shape (n, n).

        Q = G Sigma_u(dt) G^T + sigma_pos^2 dt I_pos with G = df/du and
        Sigma_u(dt) = diag(sigma_u^2) / dt: the control error is white noise of intensity
        sigma_u^2, so its average over a step of dt seconds has variance sigma_u^2 / dt and
        Q grows linearly in dt. ``sample`` draws exactly these control perturbations.
        """
        return self._Q_batch(_state(x, self.dim), u, dt)

    def sample(self, x: Array, u: Array | None, dt: float, rng: np.random.Generator) -> Array:
        """Draw x_{k+1} per particle by perturbing the controls (noise in control space).

        Each particle gets u + N(0, diag(sigma_u^2) / dt) held over the step and propagated
        through the exact kinematics ``f``, plus N(0, sigma_pos^2 dt) on the position. To first
        order the spread equals :meth:`Q`. A ``dt = 0`` step returns ``f(x, u, 0)``.
        """
        dt = _dt(dt)
        xs = _state(x, self.dim)
        uu = _control(u, self._k)
        if dt == 0.0:
            return self.f(xs, uu, 0.0)
        shape = np.broadcast_shapes(xs.shape[:-1], uu.shape[:-1])
        du = rng.standard_normal((*shape, self._k)) * (self._sig_u / math.sqrt(dt))
        out = self.f(xs, uu + du, dt)
        if self.sigma_pos > 0.0:
            npos = 3 if self._has_z else 2
            out[..., :npos] += self.sigma_pos * math.sqrt(dt) * rng.standard_normal((*shape, npos))
        return out

    def logpdf(self, x_new: Array, x_old: Array, u: Array | None, dt: float) -> Array:
        """Gaussian approximation log N(x_new; f(x_old, u, dt), Q(x_old) + LOGPDF_JITTER I).

        The yaw residual is wrapped to [-pi, pi). Q is singular when sigma_pos = 0 (no
        sideways motion), hence the jitter; the density is then very peaked across the heading.
        """
        xo = _state(x_old, self.dim)
        r = np.asarray(x_new, dtype=np.float64) - self.f(xo, u, dt)
        r[..., self._yaw] = wrap_angle(r[..., self._yaw])
        Q = self._Q_batch(xo, u, dt) + LOGPDF_JITTER * np.eye(self.dim)
        return batched_gaussian_logpdf(r, Q)


@dataclass(frozen=True)
class Unicycle(_PlanarKinematics):
    """Planar unicycle: state ``[x, y, yaw]`` (m, m, rad), control ``u = (v, omega)``.

    Exact arc integration for constant (v, omega) over dt (see :meth:`f`); ``u = None`` means
    standing still. Odometry (wheel encoders) normally enters here as the control input.

    Parameters
    ----------
    sigma_v : float
        Speed-error intensity (m / sqrt(s)), >= 0: the standard deviation of the speed error
        averaged over 1 s; equivalently the along-track position error after 1 s (m).
    sigma_omega : float
        Turn-rate-error intensity (rad / sqrt(s)), >= 0.
    sigma_pos : float
        Extra isotropic position diffusion (m / sqrt(s)), >= 0 (wheel slip, sideways drift).
    """

    sigma_v: float
    sigma_omega: float
    sigma_pos: float = 0.0

    def __post_init__(self) -> None:
        for name in ("sigma_v", "sigma_omega", "sigma_pos"):
            object.__setattr__(self, name, _real(getattr(self, name), name, nonneg=True))

    @property
    def _M(self) -> Array:
        return np.eye(2)

    @property
    def _sig_u(self) -> Array:
        return np.array([self.sigma_v, self.sigma_omega])


@dataclass(frozen=True)
class DifferentialDrive(_PlanarKinematics):
    """Differential-drive robot: unicycle kinematics driven by the two wheel speeds.

    State ``[x, y, yaw]``; control ``u = (v_left, v_right)`` (m/s, wheel ground speeds);
    v = (v_left + v_right) / 2, omega = (v_right - v_left) / wheel_base.

    Parameters
    ----------
    wheel_base : float
        Distance between the wheel contact points (m), > 0.
    sigma_wheel : float
        Wheel-speed error intensity per wheel (m / sqrt(s)), >= 0, independent wheels.
    sigma_pos : float
        Extra isotropic position diffusion (m / sqrt(s)), >= 0.
    """

    wheel_base: float
    sigma_wheel: float
    sigma_pos: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "wheel_base", _real(self.wheel_base, "wheel_base", positive=True))
        for name in ("sigma_wheel", "sigma_pos"):
            object.__setattr__(self, name, _real(getattr(self, name), name, nonneg=True))

    @property
    def _M(self) -> Array:
        b = self.wheel_base
        return np.array([[0.5, 0.5], [-1.0 / b, 1.0 / b]])

    @property
    def _sig_u(self) -> Array:
        return np.array([self.sigma_wheel, self.sigma_wheel])

    def wheel_to_unicycle(self, u: ArrayLike) -> Array:
        """(v_left, v_right) (..., 2) -> (v, omega) (..., 2)."""
        return np.asarray(_control(np.asarray(u, dtype=np.float64), 2) @ self._M.T)


@dataclass(frozen=True)
class Unicycle3D(_PlanarKinematics):
    """Unicycle with an independent vertical channel.

    State ``[x, y, z, yaw]`` (m, m, m, rad); control ``u = (v, omega, vz)`` (m/s, rad/s, m/s):
    planar arc as :class:`Unicycle`, z' = z + vz dt.

    Parameters
    ----------
    sigma_v, sigma_omega, sigma_vz : float
        Control-error intensities (m / sqrt(s), rad / sqrt(s), m / sqrt(s)), >= 0.
    sigma_pos : float
        Extra isotropic position diffusion on x, y, z (m / sqrt(s)), >= 0.
    """

    sigma_v: float
    sigma_omega: float
    sigma_vz: float
    sigma_pos: float = 0.0
    _has_z: ClassVar[bool] = True
    _k: ClassVar[int] = 3

    def __post_init__(self) -> None:
        for name in ("sigma_v", "sigma_omega", "sigma_vz", "sigma_pos"):
            object.__setattr__(self, name, _real(getattr(self, name), name, nonneg=True))

    @property
    def _M(self) -> Array:
        return np.eye(3)

    @property
    def _sig_u(self) -> Array:
        return np.array([self.sigma_v, self.sigma_omega, self.sigma_vz])


@dataclass(frozen=True)
class ConstantTurnRate:
    """Constant turn rate and velocity (CTRV): state ``[x, y, yaw, v, omega]``.

    The speed v (m/s) and turn rate omega (rad/s) are states, so wheel odometry
    (:class:`~roboloc.models.sensors.WheelOdometry`) and the IMU's gyroscope
    (:class:`~roboloc.models.sensors.Gyro`) enter as *measurements* rather than control
    inputs. Over dt the robot follows the exact arc of constant (v, omega) (as
    :class:`Unicycle`); v and omega are driven by white longitudinal acceleration a and
    white yaw acceleration alpha.

    Parameters
    ----------
    accel_psd : float
        Power spectral density q_a of the longitudinal acceleration (m^2/s^3), >= 0.
    yaw_accel_psd : float
        Power spectral density q_alpha of the yaw acceleration (rad^2/s^3), >= 0.
    sigma_pos : float
        Extra isotropic position diffusion (m / sqrt(s)), >= 0.

    Notes
    -----
    Q(dt) is the linearised discretisation: along the heading (c, s) = (cos yaw, sin yaw),
    ``Cov[p, p] = q_a dt^3/3 (c, s)(c, s)^T``, ``Cov[p, v] = q_a dt^2/2 (c, s)``,
    ``Var[v] = q_a dt``, and ``[[dt^3/3, dt^2/2], [dt^2/2, dt]] q_alpha`` for (yaw, omega);
    exact for straight motion, first order in omega dt otherwise.
    """

    accel_psd: float = 0.5
    yaw_accel_psd: float = 0.5
    sigma_pos: float = 0.0
    angle_indices: ClassVar[tuple[int, ...]] = (2,)

    def __post_init__(self) -> None:
        for name in ("accel_psd", "yaw_accel_psd", "sigma_pos"):
            object.__setattr__(self, name, _real(getattr(self, name), name, nonneg=True))

    @property
    def dim(self) -> int:
        """n = 5."""
        return 5

    @property
    def is_linear(self) -> bool:
        """False."""
        return False

    def compiled_spec(self) -> _spec.MotionSpec:
        """Compiled form (kind ``MOTION_CONSTANT_TURN_RATE``, params ``[q_a, q_alpha,
        sigma_pos]``; the control is ignored)."""
        own = [self.accel_psd, self.yaw_accel_psd, self.sigma_pos]
        return _spec.motion_spec(_spec.MOTION_CONSTANT_TURN_RATE, own, 5, 0, (2,), False)

    def f(self, x: Array, u: Array | None, dt: float) -> Array:
        """Exact arc for constant (v, omega), x (..., 5) -> (..., 5); ``u`` is ignored."""
        dt = _dt(dt)
        xs = _state(x, 5)
        out = np.array(xs, dtype=np.float64, copy=True)
        th, v, w = xs[..., 2], xs[..., 3], xs[..., 4]
        S, C, _, _ = arc_terms(w * dt)
        ct, st = np.cos(th), np.sin(th)
        out[..., 0] += v * dt * (ct * S - st * C)
        out[..., 1] += v * dt * (st * S + ct * C)
        out[..., 2] = wrap_angle(th + w * dt)
        return out

    def F(self, x: Array, u: Array | None, dt: float) -> Array:
        """Analytic Jacobian df/dx at x (5,), shape (5, 5)."""
        dt = _dt(dt)
        xs = _state(x, 5)
        th, v, w = float(xs[2]), float(xs[3]), float(xs[4])
        S, C, dS, dC = arc_terms(w * dt)
        ct, st = math.cos(th), math.sin(th)
        out = np.eye(5)
        out[0, 2] = -v * dt * (st * S + ct * C)
        out[1, 2] = v * dt * (ct * S - st * C)
        out[0, 3] = dt * (ct * S - st * C)
        out[1, 3] = dt * (st * S + ct * C)
        # d/d omega of v dt (c S(a) - s C(a)) with a = omega dt
        out[0, 4] = v * dt * dt * (ct * dS - st * dC)
        out[1, 4] = v * dt * dt * (st * dS + ct * dC)
        out[2, 4] = dt
        return out

    def _Q_batch(self, x: Array, dt: float) -> Array:
        dt = _dt(dt)
        th = x[..., 2]
        ct, st = np.cos(th), np.sin(th)
        Q = np.zeros((*th.shape, 5, 5))
        qa, qw = self.accel_psd, self.yaw_accel_psd
        d3, d2 = dt**3 / 3.0, dt**2 / 2.0
        Q[..., 0, 0] = qa * d3 * ct * ct
        Q[..., 0, 1] = Q[..., 1, 0] = qa * d3 * ct * st
        Q[..., 1, 1] = qa * d3 * st * st
        Q[..., 0, 3] = Q[..., 3, 0] = qa * d2 * ct
        Q[..., 1, 3] = Q[..., 3, 1] = qa * d2 * st
        Q[..., 3, 3] = qa * dt
        Q[..., 2, 2] = qw * d3
        Q[..., 2, 4] = Q[..., 4, 2] = qw * d2
        Q[..., 4, 4] = qw * dt
        Q[..., 0, 0] += self.sigma_pos**2 * dt
        Q[..., 1, 1] += self.sigma_pos**2 * dt
        return Q

    def Q(self, x: Array, u: Array | None, dt: float) -> Array:
        """Process noise at x (5,), shape (5, 5) (see Notes)."""
        return np.asarray(self._Q_batch(_state(x, 5), dt))

    def sample(self, x: Array, u: Array | None, dt: float, rng: np.random.Generator) -> Array:
        """Propagate each state by ``f`` and add N(0, Q(x, dt)) (first-order sampling)."""
        xs = _state(x, 5)
        mean = self.f(xs, u, dt)
        Q = self._Q_batch(xs, dt) + LOGPDF_JITTER * np.eye(5)
        L = np.linalg.cholesky(Q)
        eps = rng.standard_normal(mean.shape)
        out = mean + np.einsum("...ij,...j->...i", L, eps)
        out[..., 2] = wrap_angle(out[..., 2])
        return np.asarray(out)

    def logpdf(self, x_new: Array, x_old: Array, u: Array | None, dt: float) -> Array:
        """log N(x_new; f(x_old), Q(x_old) + LOGPDF_JITTER I), yaw residual wrapped."""
        xo = _state(x_old, 5)
        r = np.asarray(x_new, dtype=np.float64) - self.f(xo, u, dt)
        r[..., 2] = wrap_angle(r[..., 2])
        return batched_gaussian_logpdf(r, self._Q_batch(xo, dt) + LOGPDF_JITTER * np.eye(5))
