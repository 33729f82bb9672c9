"""The model contracts every filter and the simulator share, plus generic models.

A *motion model* maps a state forward over ``dt`` seconds under a control ``u``; a *sensor
model* maps a state to an expected measurement. One model object serves every filter:
Kalman-type filters use ``f``/``F``/``Q`` and ``h``/``H``/``R``, particle and grid filters use
``sample`` and ``logpdf``, and the simulator uses ``sample``.

Shapes: states broadcast over leading axes, ``x (..., n)``; a control ``u (k,)`` or ``None``;
Jacobians and covariances are for a single state, ``(n, n)`` / ``(m, n)``.

This module holds the contracts (:class:`MotionModel`, :class:`SensorModel`), the numeric
Jacobian fallback, and generic models for user-defined systems: :class:`LinearMotion`,
:class:`LinearSensor`, :class:`FunctionMotion` and :class:`FunctionSensor`. The physical models
(constant velocity, unicycle, UWB, IMU ...) live in sibling modules.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from roboloc.core.validate import as_covariance, as_matrix
from roboloc.errors import ModelError, ShapeError
from roboloc.models import _spec

__all__ = [
    "FunctionMotion",
    "FunctionSensor",
    "LinearMotion",
    "LinearSensor",
    "MotionModel",
    "SensorModel",
    "gaussian_logpdf",
    "numerical_jacobian",
]

Array = NDArray[np.float64]


@runtime_checkable
class MotionModel(Protocol):
    """Contract of a motion (process) model x_{k+1} = f(x_k, u_k, dt) + w, w ~ N(0, Q).

    Attributes
    ----------
    dim : int
        State dimension n.
    is_linear : bool
        True when f(x) = F x + B u exactly (F, Q independent of x); the linear KF requires it.
    """

    @property
    def dim(self) -> int: ...

    @property
    def is_linear(self) -> bool: ...

    def f(self, x: Array, u: Array | None, dt: float) -> Array:
        """Noise-free transition, x (..., n) -> (..., n)."""
        ...

    def F(self, x: Array, u: Array | None, dt: float) -> Array:
        """Jacobian df/dx at a single state x (n,), shape (n, n)."""
        ...

    def Q(self, x: Array, u: Array | None, dt: float) -> Array:
        """Process-noise covariance added over dt, shape (n, n)."""
        ...

    def sample(self, x: Array, u: Array | None, dt: float, rng: np.random.Generator) -> Array:
        """Draw x_{k+1} ~ p(x_{k+1} | x_k), x (N, n) -> (N, n)."""
        ...

    def logpdf(self, x_new: Array, x_old: Array, u: Array | None, dt: float) -> Array:
        """Transition log density log p(x_new | x_old), broadcasting over leading axes."""
        ...


@runtime_checkable
class SensorModel(Protocol):
    """Contract of a sensor model z = h(x) + v.

    ``h`` returns the *expected* measurement E[z | x] (a known bias included), so Gaussian
    filters use it directly. ``R`` is the covariance of v about that expectation.
    """

    @property
    def dim(self) -> int: ...

    @property
    def is_linear(self) -> bool: ...

    def h(self, x: Array) -> Array:
        """Expected measurement, x (..., n) -> (..., m)."""
        ...

    def H(self, x: Array) -> Array:
        """Jacobian dh/dx at a single state x (n,), shape (m, n)."""
        ...

    def R(self, x: Array | None = None) -> Array:
        """Measurement-noise covariance, shape (m, m)."""
        ...

    def logpdf(self, z: Array, x: Array) -> Array:
        """Measurement log-likelihood log p(z | x), z (m,), x (..., n) -> (...)."""
        ...

    def sample(self, x: Array, rng: np.random.Generator) -> Array:
        """Draw z ~ p(z | x), x (..., n) -> (..., m)."""
        ...


def numerical_jacobian(
    fun: Callable[[Array], Array], x: ArrayLike, *, rel_step: float = 1e-6
) -> Array:
    """Central-difference Jacobian of ``fun`` at ``x``.

    Parameters
    ----------
    fun : callable (n,) -> (m,)
    x : array_like, shape (n,)
    rel_step : float
        Step per coordinate is ``rel_step * max(1, |x_i|)``; the truncation error is O(step^2).

    Returns
    -------
    ndarray, shape (m, n)
    """
    x = np.asarray(x, dtype=np.float64)
    n = x.shape[0]
    steps = rel_step * np.maximum(1.0, np.abs(x))
    pts = np.concatenate([x + np.diag(steps), x - np.diag(steps)])  # (2n, n)
    vals = np.asarray(fun(pts), dtype=np.float64)
    if vals.ndim == 1:
        vals = vals[:, None]
    return ((vals[:n] - vals[n:]) / (2.0 * steps[:, None])).T


def gaussian_logpdf(resid: Array, cov: Array) -> Array:
    """log N(resid; 0, cov) for residuals of shape (..., m)."""
    resid = np.asarray(resid, dtype=np.float64)
    m = cov.shape[0]
    L = np.linalg.cholesky(cov)
    sol = np.linalg.solve(L, resid.reshape(-1, m).T).T.reshape(resid.shape)
    logdet = 2.0 * np.sum(np.log(np.diag(L)))
    return np.asarray(-0.5 * (np.sum(sol**2, axis=-1) + logdet + m * np.log(2.0 * np.pi)))


def _sample_gaussian(mean: Array, cov: Array, rng: np.random.Generator) -> Array:
    n = cov.shape[0]
    L = np.linalg.cholesky(cov + 1e-300 * np.eye(n)) if np.any(cov) else np.zeros_like(cov)
    eps = rng.standard_normal(mean.shape)
    return np.asarray(mean + eps @ L.T)


def _cov_or_callable(value: Any, name: str, n: int) -> Array | Callable[[float], Array]:
    if callable(value):
        return value
    return as_covariance(value, name, n)


@dataclass(frozen=True, eq=False)
class LinearMotion:
    """Linear-Gaussian motion x_{k+1} = F x_k + B u_k + w, w ~ N(0, Q).

    Parameters
    ----------
    F_mat : array_like (n, n) or callable dt -> (n, n)
        Transition matrix; a callable gives a time-varying F(dt).
    Q_mat : array_like (n, n) or callable dt -> (n, n)
        Process-noise covariance; a callable gives Q(dt).
    B_mat : array_like (n, k), optional
        Control matrix.
    """

    F_mat: Any
    Q_mat: Any
    B_mat: Any = None
    _n: int = field(init=False, repr=False)

    def __post_init__(self) -> None:
        F0 = self.F_mat(1.0) if callable(self.F_mat) else self.F_mat
        F0 = as_matrix(F0, "F_mat")
        n = F0.shape[0]
        if F0.shape != (n, n):
            raise ShapeError(f"F_mat: expected a square matrix, got {F0.shape}")
        object.__setattr__(self, "_n", n)
        if not callable(self.F_mat):
            object.__setattr__(self, "F_mat", F0)
        object.__setattr__(self, "Q_mat", _cov_or_callable(self.Q_mat, "Q_mat", n))
        if self.B_mat is not None:
            object.__setattr__(self, "B_mat", as_matrix(self.B_mat, "B_mat", (n, None)))

    @property
    def dim(self) -> int:
        return self._n

    @property
    def is_linear(self) -> bool:
        return True

    def _F(self, dt: float) -> Array:
        return np.asarray(self.F_mat(dt) if callable(self.F_mat) else self.F_mat)

    def f(self, x: Array, u: Array | None, dt: float) -> Array:
        out = np.asarray(x) @ self._F(dt).T
        if self.B_mat is not None and u is not None:
            out = out + self.B_mat @ np.asarray(u, dtype=np.float64)
        return np.asarray(out)

    def F(self, x: Array, u: Array | None, dt: float) -> Array:
        return self._F(dt)

    def Q(self, x: Array, u: Array | None, dt: float) -> Array:
        return np.asarray(self.Q_mat(dt) if callable(self.Q_mat) else self.Q_mat)

    def compiled_spec(self) -> _spec.MotionSpec | None:
        """Compiled form (kind ``MOTION_LINEAR``, params ``[k, F, Q, B]`` row-major); None for a
        time-varying (callable) F or Q, which has no fixed parameter vector."""
        if callable(self.F_mat) or callable(self.Q_mat):
            return None
        B = self.B_mat
        k = 0 if B is None else int(B.shape[1])
        own = [k, *np.ravel(self.F_mat), *np.ravel(self.Q_mat)]
        if B is not None:
            own.extend(np.ravel(B))
        return _spec.motion_spec(_spec.MOTION_LINEAR, own, self._n, k, (), True)

    def sample(self, x: Array, u: Array | None, dt: float, rng: np.random.Generator) -> Array:
        return _sample_gaussian(self.f(x, u, dt), self.Q(x, u, dt), rng)

    def logpdf(self, x_new: Array, x_old: Array, u: Array | None, dt: float) -> Array:
        return gaussian_logpdf(np.asarray(x_new) - self.f(x_old, u, dt), self.Q(x_old, u, dt))


@dataclass(frozen=True, eq=False)
class LinearSensor:
    """Linear-Gaussian sensor z = H x + v, v ~ N(0, R).

    Parameters
    ----------
    H_mat : array_like, shape (m, n)
    R_mat : array_like, shape (m, m)
    """

    H_mat: Any
    R_mat: Any

    def __post_init__(self) -> None:
        H = as_matrix(np.atleast_2d(self.H_mat), "H_mat")
        object.__setattr__(self, "H_mat", H)
        object.__setattr__(
            self, "R_mat", as_covariance(self.R_mat, "R_mat", H.shape[0], allow_singular=False)
        )

    @property
    def dim(self) -> int:
        return int(self.H_mat.shape[0])

    @property
    def is_linear(self) -> bool:
        return True

    def h(self, x: Array) -> Array:
        return np.asarray(np.asarray(x) @ self.H_mat.T)

    def H(self, x: Array) -> Array:
        return np.asarray(self.H_mat)

    def R(self, x: Array | None = None) -> Array:
        return np.asarray(self.R_mat)

    def compiled_spec(self) -> _spec.SensorSpec:
        """Compiled form (kind ``SENSOR_LINEAR``, params ``[m, n, H]`` row-major)."""
        m, n = self.H_mat.shape
        return _spec.sensor_spec(
            _spec.SENSOR_LINEAR, [m, n, *np.ravel(self.H_mat)], m, self.R_mat, True
        )

    def logpdf(self, z: Array, x: Array) -> Array:
        return gaussian_logpdf(np.asarray(z) - self.h(x), self.R_mat)

    def sample(self, x: Array, rng: np.random.Generator) -> Array:
        return _sample_gaussian(self.h(x), self.R_mat, rng)


@dataclass(frozen=True, eq=False)
class FunctionMotion:
    """A user-defined nonlinear motion model with additive Gaussian noise.

    Parameters
    ----------
    fx : callable (x (..., n), u, dt) -> (..., n)
        Transition; must broadcast over leading axes for particle filters.
    n : int
        State dimension.
    Q_mat : array_like (n, n) or callable dt -> (n, n)
    jac : callable (x (n,), u, dt) -> (n, n), optional
        Analytic Jacobian; without it :meth:`F` uses central differences.
    """

    fx: Callable[[Array, Array | None, float], Array]
    n: int
    Q_mat: Any
    jac: Callable[[Array, Array | None, float], Array] | None = None

    def __post_init__(self) -> None:
        if self.n < 1:
            raise ModelError(f"n: expected a state dimension >= 1, got {self.n}")
        object.__setattr__(self, "Q_mat", _cov_or_callable(self.Q_mat, "Q_mat", self.n))

    @property
    def dim(self) -> int:
        return self.n

    @property
    def is_linear(self) -> bool:
        return False

    def f(self, x: Array, u: Array | None, dt: float) -> Array:
        return np.asarray(self.fx(np.asarray(x, dtype=np.float64), u, dt))

    def F(self, x: Array, u: Array | None, dt: float) -> Array:
        if self.jac is not None:
            return np.asarray(self.jac(x, u, dt))
        return numerical_jacobian(lambda xx: self.f(xx, u, dt), x)

    def Q(self, x: Array, u: Array | None, dt: float) -> Array:
        return np.asarray(self.Q_mat(dt) if callable(self.Q_mat) else self.Q_mat)

    def sample(self, x: Array, u: Array | None, dt: float, rng: np.random.Generator) -> Array:
        return _sample_gaussian(self.f(x, u, dt), self.Q(x, u, dt), rng)

    def logpdf(self, x_new: Array, x_old: Array, u: Array | None, dt: float) -> Array:
        return gaussian_logpdf(np.asarray(x_new) - self.f(x_old, u, dt), self.Q(x_old, u, dt))


@dataclass(frozen=True, eq=False)
class FunctionSensor:
    """A user-defined nonlinear sensor with additive Gaussian noise.

    Parameters
    ----------
    hx : callable x (..., n) -> (..., m)
    m : int
        Measurement dimension.
    R_mat : array_like, shape (m, m)
    jac : callable x (n,) -> (m, n), optional
        Analytic Jacobian; without it :meth:`H` uses central differences.
    """

    hx: Callable[[Array], Array]
    m: int
    R_mat: Any
    jac: Callable[[Array], Array] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "R_mat", as_covariance(self.R_mat, "R_mat", self.m, allow_singular=False)
        )

    @property
    def dim(self) -> int:
        return self.m

    @property
    def is_linear(self) -> bool:
        return False

    def h(self, x: Array) -> Array:
        out = np.asarray(self.hx(np.asarray(x, dtype=np.float64)), dtype=np.float64)
        if out.shape[-1:] != (self.m,):
            out = out.reshape(*np.shape(x)[:-1], self.m)
        return out

    def H(self, x: Array) -> Array:
        if self.jac is not None:
            return np.asarray(self.jac(x)).reshape(self.m, -1)
        return numerical_jacobian(self.h, x)

    def R(self, x: Array | None = None) -> Array:
        return np.asarray(self.R_mat)

    def logpdf(self, z: Array, x: Array) -> Array:
        return gaussian_logpdf(np.asarray(z) - self.h(x), self.R_mat)

    def sample(self, x: Array, rng: np.random.Generator) -> Array:
        return _sample_gaussian(self.h(x), self.R_mat, rng)
