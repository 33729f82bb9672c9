"""State augmentations: per-anchor range-bias / per-pair TDOA-bias states appended to a motion.

:class:`RangeBiasMotion` appends K bias states (constants or random walks of one intensity) to
any motion model, :class:`BiasWalkMotion` the same with one random-walk rate per state;
:class:`BiasedRange` is a UWB range and :class:`BiasedTdoa` a UWB TDOA whose additive bias is
one of those states. :class:`GaussMarkovBiasMotion` appends K stationary first-order
Gauss-Markov biases (time constant tau_k, stationary sd sigma_k), the bounded correlated-error
model of the Schmidt "consider" states (:class:`~roboloc.filters.eskf.ErrorStateEKF`
``consider``). All are ordinary motion / sensor models, so every filter and backend treats
them like any other.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from roboloc.errors import ModelError
from roboloc.models import _spec
from roboloc.models.motion import LOGPDF_JITTER, batched_gaussian_logpdf
from roboloc.models.sensors import UwbRange

__all__ = [
    "BiasWalkMotion",
    "BiasedRange",
    "BiasedTdoa",
    "GaussMarkovBiasMotion",
    "RangeBiasMotion",
    "bias_index_of",
]

Array = NDArray[np.float64]


def _is_real(v: Any) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


@dataclass(frozen=True, eq=False)
class RangeBiasMotion:
    """A motion model with K range-bias states appended: x = [base state (n0), b_1..b_K].

    f(x) = [base.f(x[:n0]), b]; F = blockdiag(base.F, I_K); Q = blockdiag(base.Q,
    walk^2 dt I_K): each bias is a random walk of intensity ``walk`` (m / sqrt(s)); with
    ``walk = 0`` the biases are constants estimated from the data.

    Parameters
    ----------
    base : MotionModel
        The motion of the robot state (n0 states).
    n_bias : int
        Number K of bias states (one per anchor), >= 1.
    walk : float
        Bias random-walk intensity (m / sqrt(s)), >= 0.
    """

    base: Any
    n_bias: int
    walk: float = 0.0

    def __post_init__(self) -> None:
        if isinstance(self.n_bias, bool) or not isinstance(self.n_bias, int) or self.n_bias < 1:
            raise ModelError(f"n_bias: expected an int >= 1, got {self.n_bias!r}")
        if not _is_real(self.walk) or not math.isfinite(self.walk) or self.walk < 0:
            raise ModelError(f"walk: expected a number >= 0 (m/sqrt(s)), got {self.walk!r}")

    @property
    def n_base(self) -> int:
        """n0, the base state dimension."""
        return int(self.base.dim)

    @property
    def dim(self) -> int:
        """n = n0 + K."""
        return self.n_base + int(self.n_bias)

    @property
    def is_linear(self) -> bool:
        """The base model's linearity (the bias block is linear)."""
        return bool(self.base.is_linear)

    @property
    def angle_indices(self) -> tuple[int, ...]:
        """The base model's angle states."""
        return tuple(getattr(self.base, "angle_indices", ()))

    def compiled_spec(self) -> _spec.MotionSpec | None:
        """The base model's compiled form with K appended random-walk states of variance
        rate walk^2; ``None`` if the base has no compiled form."""
        fn = getattr(self.base, "compiled_spec", None)
        base = fn() if callable(fn) else None
        if base is None:
            return None
        return base.augmented(int(self.n_bias), float(self.walk) ** 2)

    def f(self, x: Array, u: Array | None, dt: float) -> Array:
        """[base.f(x[..., :n0], u, dt), x[..., n0:]], x (..., n) -> (..., n)."""
        xs = np.asarray(x, dtype=np.float64)
        head = self.base.f(xs[..., : self.n_base], u, dt)
        tail = np.broadcast_to(xs[..., self.n_base :], (*head.shape[:-1], self.n_bias))
        return np.concatenate([head, tail], axis=-1)

    def F(self, x: Array, u: Array | None, dt: float) -> Array:
        """blockdiag(base.F(x[:n0]), I_K), shape (n, n)."""
        out = np.eye(self.dim)
        out[: self.n_base, : self.n_base] = self.base.F(np.asarray(x)[: self.n_base], u, dt)
        return out

    def Q(self, x: Array, u: Array | None, dt: float) -> Array:
        """blockdiag(base.Q(x[:n0]), walk^2 dt I_K), shape (n, n)."""
        out = np.zeros((self.dim, self.dim))
        out[: self.n_base, : self.n_base] = self.base.Q(np.asarray(x)[: self.n_base], u, dt)
        i = np.arange(self.n_base, self.dim)
        out[i, i] = self.walk**2 * float(dt)
        return out

    def sample(self, x: Array, u: Array | None, dt: float, rng: np.random.Generator) -> Array:
        """Base sample for the robot state, random-walk steps for the biases, x (N, n)."""
        xs = np.asarray(x, dtype=np.float64)
        head = self.base.sample(xs[..., : self.n_base], u, dt, rng)
        tail = np.array(xs[..., self.n_base :])
        if self.walk > 0.0 and dt > 0.0:
            tail = tail + self.walk * math.sqrt(dt) * rng.standard_normal(tail.shape)
        return np.concatenate([head, tail], axis=-1)

    def logpdf(self, x_new: Array, x_old: Array, u: Array | None, dt: float) -> Array:
        """Base transition density plus the bias increments' N(0, walk^2 dt + jitter)."""
        xn = np.asarray(x_new, dtype=np.float64)
        xo = np.asarray(x_old, dtype=np.float64)
        lp = self.base.logpdf(xn[..., : self.n_base], xo[..., : self.n_base], u, dt)
        r = xn[..., self.n_base :] - xo[..., self.n_base :]
        var = self.walk**2 * float(dt) + LOGPDF_JITTER
        return np.asarray(lp + batched_gaussian_logpdf(r, var * np.eye(self.n_bias)))


@dataclass(frozen=True, eq=False)
class _BiasedScalar:
    """A scalar sensor whose additive bias is a state: h(x) = base.h(x[:n0]) + x[bias_index].

    The shared part of :class:`BiasedRange` and :class:`BiasedTdoa` (and of any scalar sensor
    ``base`` with ``h``, ``H``, ``R``, ``sample`` and a location-family ``noise``). ``base``
    works on the first n0 state entries (its ``state_dim``) and carries a zero-mean or known
    error; the unknown remainder is the state b = x[bias_index].

    Parameters
    ----------
    base : sensor model
        m = 1, ``state_dim = n0`` (or ``dims`` when ``state_dim`` is None).
    bias_index : int
        State index of b (n0 <= bias_index < state_dim).
    state_dim : int
        Full state dimension n.
    """

    base: Any
    bias_index: int
    state_dim: int

    def __post_init__(self) -> None:
        n0 = self._n0()
        if not n0 <= int(self.bias_index) < int(self.state_dim):
            raise ModelError(
                f"bias_index: expected {n0} <= bias_index < state_dim={self.state_dim}, "
                f"got {self.bias_index}"
            )

    @property
    def dim(self) -> int:
        """m = 1."""
        return 1

    @property
    def is_linear(self) -> bool:
        """False."""
        return False

    def _n0(self) -> int:
        return int(getattr(self.base, "state_dim", None) or self.base.dims)

    def h(self, x: Array) -> Array:
        """base.h(x[..., :n0]) + b (``noise.mean`` included), x (..., n) -> (..., 1)."""
        xs = np.asarray(x, dtype=np.float64)
        return np.asarray(
            self.base.h(xs[..., : self._n0()]) + xs[..., self.bias_index : self.bias_index + 1]
        )

    def H(self, x: Array) -> Array:
        """[base.H(x[:n0]), e_k], shape (1, n)."""
        out = np.zeros((1, int(self.state_dim)))
        out[:, : self._n0()] = self.base.H(np.asarray(x)[: self._n0()])
        out[0, self.bias_index] = 1.0
        return out

    def compiled_spec(self) -> _spec.SensorSpec | None:
        """The base model's compiled form with ``bias_index`` set; ``None`` without one."""
        fn = getattr(self.base, "compiled_spec", None)
        sp = fn() if callable(fn) else None
        if sp is None:
            return None
        return _spec.with_bias_index(sp, int(self.bias_index))

    def R(self, x: Array | None = None) -> Array:
        """The base model's R (m^2)."""
        return np.asarray(self.base.R())

    def logpdf(self, z: Array, x: Array) -> Array:
        """noise.logpdf(z - g(x[:n0]) - b) with g = base.h - noise.mean, x (..., n) -> (...)."""
        xs = np.asarray(x, dtype=np.float64)
        zz = np.asarray(z, dtype=np.float64).reshape(-1)[0]
        g = self.base.h(xs[..., : self._n0()])[..., 0] - float(self.base.noise.mean)
        return np.asarray(self.base.noise.logpdf(zz - g - xs[..., self.bias_index]))

    def sample(self, x: Array, rng: np.random.Generator) -> Array:
        """base.sample + b, (..., 1)."""
        xs = np.asarray(x, dtype=np.float64)
        return np.asarray(
            self.base.sample(xs[..., : self._n0()], rng)
            + xs[..., self.bias_index : self.bias_index + 1]
        )


@dataclass(frozen=True, eq=False)
class BiasedRange(_BiasedScalar):
    """UWB range with its bias as a state: h = (1 + scale) |p - a_k| + b_k, b_k = x[bias_index] (m).

    Parameters
    ----------
    base : UwbRange
        The range model on the base state (``state_dim = n0``) with a zero-mean error (its
        location is carried by the state).
    bias_index : int
        State index of b_k (>= n0).
    state_dim : int
        Full state dimension n = n0 + K.
    """

    base: UwbRange

    def compiled_spec(self) -> _spec.SensorSpec | None:
        """The base range's compiled form with ``bias_index`` set (kind ``SENSOR_RANGE``)."""
        return self.base.compiled_spec(bias_index=int(self.bias_index))


class _AppendedBiases:
    """The shape of a motion with K bias states appended to ``base`` (n0 states): ``n_base``
    = n0, ``dim`` = n0 + K (the subclass's ``n_bias``), the base's linearity and angles."""

    base: Any

    @property
    def n_bias(self) -> int:
        """K, the number of bias states (the subclass's)."""
        raise NotImplementedError

    @property
    def n_base(self) -> int:
        """n0, the base state dimension."""
        return int(self.base.dim)

    @property
    def dim(self) -> int:
        """n = n0 + K."""
        return self.n_base + self.n_bias

    @property
    def is_linear(self) -> bool:
        """The base model's linearity (the bias block is linear)."""
        return bool(self.base.is_linear)

    @property
    def angle_indices(self) -> tuple[int, ...]:
        """The base model's angle states."""
        return tuple(getattr(self.base, "angle_indices", ()))


@dataclass(frozen=True, eq=False)
class BiasWalkMotion(_AppendedBiases):
    """A motion model with K bias states appended, each its own random walk.

    x = [base state (n0), b_1..b_K]; f(x) = [base.f(x[:n0]), b]; F = blockdiag(base.F, I_K);
    Q = blockdiag(base.Q, dt diag(q_1..q_K)), q_k the variance rate of b_k (m^2/s). With every
    q_k equal to ``walk^2`` this is :class:`RangeBiasMotion`; the true-model bound
    (:mod:`roboloc.eval.truth`) uses it with one rate per anchor / TDOA pair, fitted to the
    true bias path of each.

    Parameters
    ----------
    base : MotionModel
    rates : tuple of float
        q_k (m^2/s), >= 0, one per bias state (K >= 1).
    """

    base: Any
    rates: tuple[float, ...]

    def __post_init__(self) -> None:
        r = tuple(self.rates)
        if not r or not all(_is_real(v) and math.isfinite(v) and v >= 0 for v in r):
            raise ModelError(f"rates: expected >= 1 numbers >= 0 (m^2/s), got {self.rates!r}")
        object.__setattr__(self, "rates", tuple(float(v) for v in r))

    @property
    def n_bias(self) -> int:
        """K."""
        return len(self.rates)

    def compiled_spec(self) -> _spec.MotionSpec | None:
        """The base model's compiled form with the K random-walk states appended when every
        q_k is the same (the compiled motion kinds carry one appended-state rate); else
        ``None``."""
        if len(set(self.rates)) != 1:
            return None
        fn = getattr(self.base, "compiled_spec", None)
        base = fn() if callable(fn) else None
        return None if base is None else base.augmented(self.n_bias, self.rates[0])

    def f(self, x: Array, u: Array | None, dt: float) -> Array:
        """[base.f(x[..., :n0], u, dt), x[..., n0:]]."""
        xs = np.asarray(x, dtype=np.float64)
        head = self.base.f(xs[..., : self.n_base], u, dt)
        tail = np.broadcast_to(xs[..., self.n_base :], (*head.shape[:-1], self.n_bias))
        return np.concatenate([head, tail], axis=-1)

    def F(self, x: Array | None, u: Array | None, dt: float) -> Array:
        """blockdiag(base.F(x[:n0]), I_K), shape (n, n)."""
        out = np.eye(self.dim)
        xb = None if x is None else np.asarray(x)[: self.n_base]
        out[: self.n_base, : self.n_base] = self.base.F(xb, u, dt)
        return out

    def Q(self, x: Array | None, u: Array | None, dt: float) -> Array:
        """blockdiag(base.Q(x[:n0]), dt diag(q)), shape (n, n)."""
        out = np.zeros((self.dim, self.dim))
        xb = None if x is None else np.asarray(x)[: self.n_base]
        out[: self.n_base, : self.n_base] = self.base.Q(xb, u, dt)
        i = np.arange(self.n_base, self.dim)
        out[i, i] = np.asarray(self.rates) * float(dt)
        return out

    def sample(self, x: Array, u: Array | None, dt: float, rng: np.random.Generator) -> Array:
        """Base sample for the robot state, N(0, q_k dt) steps for the biases, x (N, n)."""
        xs = np.asarray(x, dtype=np.float64)
        head = self.base.sample(xs[..., : self.n_base], u, dt, rng)
        tail = np.array(xs[..., self.n_base :])
        if dt > 0.0:
            tail = tail + np.sqrt(np.asarray(self.rates) * dt) * rng.standard_normal(tail.shape)
        return np.concatenate([head, tail], axis=-1)


@dataclass(frozen=True, eq=False)
class GaussMarkovBiasMotion(_AppendedBiases):
    """A motion model with K stationary first-order Gauss-Markov biases appended.

    x = [base state (n0), b_1..b_K]; each bias is the exponentially correlated process
    b_k(t + dt) = phi_k b_k(t) + w_k, phi_k = exp(-dt / tau_k),
    Var(w_k) = sigma_k^2 (1 - phi_k^2) (Maybeck 1979, *Stochastic Models, Estimation and
    Control* vol. 1, sec. 4.11: the discretised first-order Gauss-Markov shaping filter of a
    time-correlated error). Its stationary variance is sigma_k^2 and its autocorrelation
    sigma_k^2 exp(-|lag| / tau_k); unlike a random walk the variance stays bounded, which the
    Schmidt "consider" states need (updates never reduce their variance).
    f(x) = [base.f(x[:n0]), phi b]; F = blockdiag(base.F, diag(phi));
    Q = blockdiag(base.Q, diag(sigma^2 (1 - phi^2))).

    Parameters
    ----------
    base : MotionModel
    taus : tuple of float
        tau_k (s), > 0, one per bias state (K >= 1).
    sigmas : tuple of float
        sigma_k (m), >= 0, the stationary standard deviations (same length as ``taus``).
    """

    base: Any
    taus: tuple[float, ...]
    sigmas: tuple[float, ...]

    def __post_init__(self) -> None:
        t, s = tuple(self.taus), tuple(self.sigmas)
        if not t or not all(_is_real(v) and math.isfinite(v) and v > 0 for v in t):
            raise ModelError(f"taus: expected >= 1 numbers > 0 (s), got {self.taus!r}")
        if len(s) != len(t) or not all(_is_real(v) and math.isfinite(v) and v >= 0 for v in s):
            raise ModelError(
                f"sigmas: expected {len(t)} numbers >= 0 (m) (one per tau), got {self.sigmas!r}"
            )
        object.__setattr__(self, "taus", tuple(float(v) for v in t))
        object.__setattr__(self, "sigmas", tuple(float(v) for v in s))

    @property
    def n_bias(self) -> int:
        """K."""
        return len(self.taus)

    def compiled_spec(self) -> None:
        """None: the compiled motion kinds append random walks only."""
        return None

    def phi(self, dt: float) -> Array:
        """(K,) exp(-dt / tau_k)."""
        return np.exp(-float(dt) / np.asarray(self.taus))

    def step_var(self, dt: float) -> Array:
        """(K,) Var(w_k) = sigma_k^2 (1 - exp(-2 dt / tau_k)) (m^2)."""
        return np.asarray(self.sigmas) ** 2 * -np.expm1(-2.0 * float(dt) / np.asarray(self.taus))

    def f(self, x: Array, u: Array | None, dt: float) -> Array:
        """[base.f(x[..., :n0], u, dt), phi x[..., n0:]]."""
        xs = np.asarray(x, dtype=np.float64)
        head = self.base.f(xs[..., : self.n_base], u, dt)
        tail = np.broadcast_to(
            xs[..., self.n_base :] * self.phi(dt), (*head.shape[:-1], self.n_bias)
        )
        return np.concatenate([head, tail], axis=-1)

    def F(self, x: Array | None, u: Array | None, dt: float) -> Array:
        """blockdiag(base.F(x[:n0]), diag(phi)), shape (n, n)."""
        out = np.eye(self.dim)
        xb = None if x is None else np.asarray(x)[: self.n_base]
        out[: self.n_base, : self.n_base] = self.base.F(xb, u, dt)
        i = np.arange(self.n_base, self.dim)
        out[i, i] = self.phi(dt)
        return out

    def Q(self, x: Array | None, u: Array | None, dt: float) -> Array:
        """blockdiag(base.Q(x[:n0]), diag(sigma^2 (1 - phi^2))), shape (n, n)."""
        out = np.zeros((self.dim, self.dim))
        xb = None if x is None else np.asarray(x)[: self.n_base]
        out[: self.n_base, : self.n_base] = self.base.Q(xb, u, dt)
        i = np.arange(self.n_base, self.dim)
        out[i, i] = self.step_var(dt)
        return out

    def sample(self, x: Array, u: Array | None, dt: float, rng: np.random.Generator) -> Array:
        """Base sample for the robot state, phi b + N(0, Var(w)) for the biases, x (N, n)."""
        xs = np.asarray(x, dtype=np.float64)
        head = self.base.sample(xs[..., : self.n_base], u, dt, rng)
        tail = xs[..., self.n_base :] * self.phi(dt)
        tail = tail + np.sqrt(self.step_var(dt)) * rng.standard_normal(tail.shape)
        return np.concatenate([head, tail], axis=-1)

    def logpdf(self, x_new: Array, x_old: Array, u: Array | None, dt: float) -> Array:
        """Base transition density plus the biases' N(phi b_old, Var(w) + jitter)."""
        xn = np.asarray(x_new, dtype=np.float64)
        xo = np.asarray(x_old, dtype=np.float64)
        lp = self.base.logpdf(xn[..., : self.n_base], xo[..., : self.n_base], u, dt)
        r = xn[..., self.n_base :] - xo[..., self.n_base :] * self.phi(dt)
        cov = np.diag(self.step_var(dt) + LOGPDF_JITTER)
        return np.asarray(lp + batched_gaussian_logpdf(r, cov))


@dataclass(frozen=True, eq=False)
class BiasedTdoa(_BiasedScalar):
    """UWB TDOA with its pair bias as a state: h = |p - b| - |p - a| + c_k, c_k = x[bias_index].

    The pair's unknown bias (the difference of the two links' delays: antenna delays, an
    NLOS excess on one link) is estimated like :class:`BiasedRange`'s range bias. ``base`` is
    a :class:`~roboloc.models.sensors.UwbTdoa` (compiled kind ``SENSOR_TDOA`` with
    ``bias_index``) or a :class:`~roboloc.models.inertial3d.Tdoa3D` (no compiled form: the
    reference filters run it).

    Parameters
    ----------
    base : UwbTdoa or Tdoa3D
        The TDOA model on the base state (``state_dim = n0``) with a zero-mean (or known) error.
    bias_index : int
        State index of c_k (>= n0).
    state_dim : int
        Full state dimension n = n0 + K.
    """


def bias_index_of(sensor: Any) -> int | None:
    """The state index of ``sensor``'s additive bias (a :class:`BiasedRange` /
    :class:`BiasedTdoa`), or None for a sensor without a bias state."""
    if isinstance(sensor, _BiasedScalar):
        return int(sensor.bias_index)
    return None
