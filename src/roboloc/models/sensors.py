"""Physical sensor models of indoor localization: fixes, UWB ranging / TDOA, RSSI, barometer,
wheel odometry, plus a check that an anchor layout can determine the position at all.

Every model implements :class:`~roboloc.models.base.SensorModel`: ``h(x (..., n)) -> (..., m)``
is the expected measurement E[z | x] with the noise family's bias (``noise.mean``) included,
``H(x (n,)) -> (m, n)`` its analytic Jacobian, ``R`` the covariance about ``h``, ``logpdf`` the
exact likelihood of the noise family (heavy tails and positive NLOS biases are honoured by
particle and grid filters) and ``sample`` draws a measurement. A scalar sensor's
``scaled(k)`` is the same sensor with its noise variance times ``k`` (a measurement's own
sigma, issue 12); :func:`scaled_sensor` applies it to any scalar sensor.

The position is ``x[..., :dims]`` (``dims`` = 2 or 3). ``state_dim`` is the dimension n of the
state the sensor reads (default ``dims``; checked by :class:`~roboloc.core.model.StateSpaceModel`).
With a 2-D position and 3-D anchors the tag is assumed at the fixed height ``tag_height`` (m).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from roboloc.core.validate import as_real as _real
from roboloc.errors import ModelError, ObservabilityError, ShapeError
from roboloc.models import _spec
from roboloc.models.motion import batched_gaussian_logpdf
from roboloc.models.noise import Dropout, Gaussian1D

__all__ = [
    "Barometer",
    "Gyro",
    "PositionFix",
    "Rssi",
    "UwbRange",
    "UwbTdoa",
    "WheelOdometry",
    "anchors_layout_check",
    "scaled_sensor",
]

Array = NDArray[np.float64]

#: Below this distance (m) the direction to an anchor is undefined; range Jacobians use
#: (p - a) / max(d, RANGE_EPS), which tends to zero (no direction information) at d = 0.
RANGE_EPS = 1e-9


def _int(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ModelError(f"{name}: expected an int, got {type(value).__name__} {value!r}")
    return int(value)


def _check_dims(obj: Any, *, min_extra: int = 0) -> None:
    """Validate ``dims`` / ``state_dim`` and store ``_n``."""
    dims = obj.dims
    if isinstance(dims, bool) or not isinstance(dims, numbers.Integral) or dims not in (2, 3):
        raise ModelError(f"dims: expected 2 or 3, got {dims!r}")
    sd = int(dims) if obj.state_dim is None else _int(obj.state_dim, "state_dim")
    if sd < int(dims) + min_extra:
        raise ModelError(
            f"state_dim: expected >= {int(dims) + min_extra} (the position x[:{int(dims)}] is "
            f"read from the state), got {sd}"
        )
    object.__setattr__(obj, "state_dim", sd)
    object.__setattr__(obj, "_n", sd)


def _check_noise(noise: Any, name: str = "noise") -> None:
    if isinstance(noise, Dropout) or not all(
        hasattr(noise, a) for a in ("mean", "var", "logpdf", "sample")
    ):
        raise ModelError(
            f"{name}: expected an additive noise family (Gaussian1D, StudentT, Nlos, "
            f"GaussianMixture2), got {type(noise).__name__}"
        )


def _R_from(noise: Any, name: str = "noise") -> float:
    var = float(noise.var)
    if not math.isfinite(var):
        raise ModelError(
            f"{name}: {noise!r} has infinite variance, so a Gaussian filter has no R; use a "
            "particle or grid filter (they use logpdf), or nu > 2"
        )
    return var


def _var_or_none(noise: Any) -> float | None:
    """noise.var if finite (a Gaussian filter's R), else None (no compiled Gaussian form)."""
    var = float(noise.var)
    return var if math.isfinite(var) else None


def _anchor(value: Any, name: str, dims: int) -> Array:
    a = np.asarray(value, dtype=np.float64)
    if a.ndim != 1 or a.shape[0] not in (2, 3) or (dims == 3 and a.shape[0] != 3):
        want = "(3,)" if dims == 3 else "(2,) or (3,)"
        raise ShapeError(f"{name}: expected shape {want} for dims={dims}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ModelError(f"{name}: expected finite coordinates, got {a.tolist()}")
    return a


def _state(x: ArrayLike, n: int) -> Array:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 0 or a.shape[-1] != n:
        raise ShapeError(f"x: expected a state of shape (..., {n}), got {a.shape}")
    return a


def _meas(z: ArrayLike, m: int) -> Array:
    a = np.asarray(z, dtype=np.float64)
    if a.ndim == 0 and m == 1:
        a = a.reshape(1)
    if a.ndim == 0 or a.shape[-1] != m:
        raise ShapeError(f"z: expected a measurement of shape ({m},), got {a.shape}")
    return a


def _diff(x: Array, anchor: Array, dims: int, tag_height: float) -> Array:
    """p - a in the anchor's dimension, (..., 2 or 3)."""
    p = x[..., :dims]
    if anchor.shape[0] == dims:
        return np.asarray(p - anchor)
    dz = np.full((*p.shape[:-1], 1), tag_height - anchor[2])
    return np.concatenate([p - anchor[:2], dz], axis=-1)


def _unit_rows(x: Array, anchor: Array, dims: int, tag_height: float) -> Array:
    """d|p - a| / dp, shape (dims,) for a single state; zero at the singular point."""
    dv = _diff(x, anchor, dims, tag_height)
    d = float(np.linalg.norm(dv))
    return np.asarray(dv[:dims] / max(d, RANGE_EPS))


class _ScalarNoiseSensor:
    """Mixin for scalar measurements z = g(x) + e, e ~ noise."""

    noise: Any
    _n: int

    @property
    def dim(self) -> int:
        """Measurement dimension m = 1."""
        return 1

    def _g(self, x: Array) -> Array:
        raise NotImplementedError

    def h(self, x: Array) -> Array:
        """Expected measurement g(x) + noise.mean, x (..., n) -> (..., 1)."""
        return np.asarray(self._g(_state(x, self._n)) + self.noise.mean)[..., None]

    def R(self, x: Array | None = None) -> Array:
        """[[noise.var]]; raises :class:`ModelError` for an infinite-variance family."""
        return np.array([[_R_from(self.noise)]])

    def logpdf(self, z: Array, x: Array) -> Array:
        """noise.logpdf(z - g(x)), z (1,) or (..., 1), x (..., n) -> (...)."""
        zz = _meas(z, 1)[..., 0]
        return np.asarray(self.noise.logpdf(zz - self._g(_state(x, self._n))))

    def logpdf_h(self, z: Array, zhat: Array) -> Array:
        """log p(z | x) from zhat = h(x) (..., 1): the noise is additive, so this equals
        :meth:`logpdf` without a second evaluation of the geometry."""
        zz = _meas(z, 1)[..., 0]
        return np.asarray(self.noise.logpdf(zz - (np.asarray(zhat)[..., 0] - self.noise.mean)))

    def sample(self, x: Array, rng: np.random.Generator) -> Array:
        """g(x) + noise.sample, x (..., n) -> (..., 1)."""
        g = self._g(_state(x, self._n))
        return np.asarray(g + self.noise.sample(np.shape(g), rng))[..., None]

    def scaled(self, k: float) -> Any:
        """This sensor with ``noise.scaled(k)``: variance (``R``) times k, bias unchanged
        (Gaussian sigma, Student-t scale, mixture sigmas times sqrt(k)); ``self`` for
        k == 1."""
        if k == 1.0:
            return self
        return dataclasses.replace(self, noise=self.noise.scaled(k))  # type: ignore[type-var]


@dataclass(frozen=True)
class PositionFix:
    """Absolute position fix (QR code / landmark at a known position, motion capture).

    z = x[:dims] + v, v ~ N(0, sigma^2 I), z in m; linear.

    Parameters
    ----------
    state_dim : int, optional
        Dimension n of the state (>= dims); default ``dims``.
    dims : int
        2 or 3.
    sigma : float
        Standard deviation per axis (m), > 0.
    latency : float
        Age of the fix (s), >= 0: a fix time-stamped t refers to the position at
        ``t - latency``. Stored for the run loop / simulator, not used by ``h``.
    """

    state_dim: int | None = None
    dims: int = 2
    sigma: float = 0.01
    latency: float = 0.0
    _n: int = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        _check_dims(self)
        object.__setattr__(self, "sigma", _real(self.sigma, "sigma", positive=True))
        object.__setattr__(self, "latency", _real(self.latency, "latency", nonneg=True))

    @property
    def dim(self) -> int:
        """m = dims."""
        return int(self.dims)

    @property
    def is_linear(self) -> bool:
        """True."""
        return True

    def h(self, x: Array) -> Array:
        """x[..., :dims]."""
        return np.array(_state(x, self._n)[..., : self.dims])

    def H(self, x: Array | None = None) -> Array:
        """[I 0], shape (dims, n)."""
        return np.eye(int(self.dims), self._n)

    def R(self, x: Array | None = None) -> Array:
        """sigma^2 I (m^2)."""
        return self.sigma**2 * np.eye(int(self.dims))

    def compiled_spec(self) -> _spec.SensorSpec:
        """Compiled form (kind ``SENSOR_POSITION``, params ``[dims]``)."""
        return _spec.sensor_spec(_spec.SENSOR_POSITION, [int(self.dims)], self.dim, self.R(), True)

    def logpdf(self, z: Array, x: Array) -> Array:
        """log N(z; x[:dims], sigma^2 I)."""
        r = _meas(z, self.dim) - self.h(x)
        return batched_gaussian_logpdf(r, self.R())

    def sample(self, x: Array, rng: np.random.Generator) -> Array:
        """x[:dims] + N(0, sigma^2 I)."""
        p = self.h(x)
        return np.asarray(p + self.sigma * rng.standard_normal(p.shape))


@dataclass(frozen=True)
class UwbRange(_ScalarNoiseSensor):
    """UWB two-way ranging to one anchor: z = (1 + scale) |p - a| + e, e ~ noise (m).

    ``h = (1 + scale) |p - a| + noise.mean``: the calibrated range model ``offset + scale d``
    of :class:`roboloc.calibrate.noisefile.RangeModel` (``offset`` = the noise mean, a known
    bias, paper Fig. 6; ``scale`` the range-proportional error, 0 by default),
    ``R = noise.var``, ``logpdf`` and ``sample`` use the full noise family.
    H = (1 + scale) (p - a)^T / |p - a|; at the singular point p = a (possible only when tag and
    anchor coincide) the direction is undefined and H is set to zero: the range is stationary
    there and carries no first-order information (divide by max(d, RANGE_EPS)).

    The compiled backends' range block has no scale term: :meth:`unit_scale` gives the
    equivalent model of ``z / (1 + scale)`` (scale 0, noise divided by 1 + scale), which they
    run exactly; ``roboloc run`` divides the anchor's ranges accordingly.

    Parameters
    ----------
    anchor : (x, y) or (x, y, z)
        Anchor position (m); 3 coordinates required for dims = 3.
    state_dim : int, optional
        State dimension n (default ``dims``).
    dims : int
        Position dimension in the state, 2 or 3.
    tag_height : float
        Tag height (m) used when dims = 2 and the anchor has a z coordinate.
    noise : noise family
        Range error (m); default ``Gaussian1D(0.1)``.
    scale : float
        Range-proportional error (dimensionless, > -1): the range reads (1 + scale) times the
        distance; default 0.
    """

    anchor: Any
    state_dim: int | None = None
    dims: int = 2
    tag_height: float = 0.0
    noise: Any = field(default_factory=lambda: Gaussian1D(0.1))
    scale: float = 0.0
    _n: int = field(init=False, repr=False, compare=False)
    _a: Array = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        _check_dims(self)
        a = _anchor(self.anchor, "anchor", int(self.dims))
        object.__setattr__(self, "anchor", tuple(float(v) for v in a))
        object.__setattr__(self, "_a", a)
        object.__setattr__(self, "tag_height", _real(self.tag_height, "tag_height"))
        sc = _real(self.scale, "scale")
        if not sc > -1.0:
            raise ModelError(f"scale: expected a range-proportional error > -1, got {sc!r}")
        object.__setattr__(self, "scale", sc)
        _check_noise(self.noise)

    def unit_scale(self) -> tuple[UwbRange, float]:
        """The model of ``z / c``, c = 1 + scale: (the same range with scale 0 and the noise of
        ``e / c``, c). Exact for every location-scale family (Gaussian, Student t, mixture:
        the likelihood of z under this model and of z / c under the returned one differ by
        the constant log c)."""
        from roboloc.models.noise import scale_family

        c = 1.0 + float(self.scale)
        if c == 1.0:
            return self, 1.0
        return (
            UwbRange(
                self.anchor,
                state_dim=self.state_dim,
                dims=self.dims,
                tag_height=self.tag_height,
                noise=scale_family(self.noise, 1.0 / c),
            ),
            c,
        )

    @property
    def is_linear(self) -> bool:
        """False."""
        return False

    def compiled_spec(self, bias_index: int = -1) -> _spec.SensorSpec | None:
        """Compiled form (kind ``SENSOR_RANGE``); ``None`` for an infinite-variance noise.

        ``bias_index >= 0`` adds the state ``x[bias_index]`` to h (see
        :class:`~roboloc.models.augment.BiasedRange`).
        """
        var = _var_or_none(self.noise)
        if var is None or self.scale != 0.0:  # scale: run unit_scale()'s model instead
            return None
        params = [
            *_spec.anchor3(self.anchor),
            int(self.dims),
            self.tag_height,
            float(self.noise.mean),
            int(bias_index),
        ]
        return _spec.sensor_spec(_spec.SENSOR_RANGE, params, 1, [[var]], False)

    def distance(self, x: ArrayLike) -> Array:
        """Geometric range |p - a| (m), x (..., n) -> (...)."""
        dv = _diff(_state(x, self._n), self._a, int(self.dims), self.tag_height)
        return np.asarray(np.linalg.norm(dv, axis=-1))

    def _g(self, x: Array) -> Array:
        dv = _diff(x, self._a, int(self.dims), self.tag_height)
        d = np.asarray(np.linalg.norm(dv, axis=-1))
        return d if self.scale == 0.0 else np.asarray((1.0 + self.scale) * d)

    def H(self, x: Array) -> Array:
        """(1, n): (1 + scale) times the unit vector from the anchor to the tag in the
        position columns."""
        xs = _state(x, self._n)
        out = np.zeros((1, self._n))
        out[0, : self.dims] = (1.0 + self.scale) * _unit_rows(
            xs, self._a, int(self.dims), self.tag_height
        )
        return out


@dataclass(frozen=True)
class UwbTdoa(_ScalarNoiseSensor):
    """UWB time difference of arrival between two anchors, as a range difference (m).

    z = |p - b| - |p - a| + e (the UTIL dataset convention tdoa_m = |p - b| - |p - a|),
    ``h`` adds ``noise.mean``; H = u_b - u_a with u the unit vectors from each anchor.

    Parameters
    ----------
    anchor_a, anchor_b : (x, y) or (x, y, z)
        Reference anchor a and second anchor b (m); must differ.
    state_dim, dims, tag_height :
        As :class:`UwbRange`.
    noise : noise family
        Range-difference error (m); default ``Gaussian1D(0.1)``.
    """

    anchor_a: Any
    anchor_b: Any
    state_dim: int | None = None
    dims: int = 2
    tag_height: float = 0.0
    noise: Any = field(default_factory=lambda: Gaussian1D(0.1))
    _n: int = field(init=False, repr=False, compare=False)
    _a: Array = field(init=False, repr=False, compare=False)
    _b: Array = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        _check_dims(self)
        a = _anchor(self.anchor_a, "anchor_a", int(self.dims))
        b = _anchor(self.anchor_b, "anchor_b", int(self.dims))
        if a.shape != b.shape:
            raise ShapeError(f"anchor_b: expected shape {a.shape} like anchor_a, got {b.shape}")
        if np.allclose(a, b):
            raise ModelError(
                f"anchor_b: equals anchor_a {a.tolist()}; a TDOA pair needs two distinct anchors"
            )
        object.__setattr__(self, "anchor_a", tuple(float(v) for v in a))
        object.__setattr__(self, "anchor_b", tuple(float(v) for v in b))
        object.__setattr__(self, "_a", a)
        object.__setattr__(self, "_b", b)
        object.__setattr__(self, "tag_height", _real(self.tag_height, "tag_height"))
        _check_noise(self.noise)

    @property
    def is_linear(self) -> bool:
        """False."""
        return False

    def compiled_spec(self) -> _spec.SensorSpec | None:
        """Compiled form (kind ``SENSOR_TDOA``); ``None`` for an infinite-variance noise."""
        var = _var_or_none(self.noise)
        if var is None:
            return None
        a = _spec.anchor3(self.anchor_a)
        b = _spec.anchor3(self.anchor_b)
        params = [*a[:3], *b[:3], a[3], int(self.dims), self.tag_height, float(self.noise.mean)]
        return _spec.sensor_spec(_spec.SENSOR_TDOA, params, 1, [[var]], False)

    def _g(self, x: Array) -> Array:
        d = int(self.dims)
        da = np.linalg.norm(_diff(x, self._a, d, self.tag_height), axis=-1)
        db = np.linalg.norm(_diff(x, self._b, d, self.tag_height), axis=-1)
        return np.asarray(db - da)

    def H(self, x: Array) -> Array:
        """(1, n): u_b - u_a in the position columns."""
        xs = _state(x, self._n)
        d = int(self.dims)
        out = np.zeros((1, self._n))
        out[0, :d] = _unit_rows(xs, self._b, d, self.tag_height) - _unit_rows(
            xs, self._a, d, self.tag_height
        )
        return out


@dataclass(frozen=True)
class Rssi(_ScalarNoiseSensor):
    """Received signal strength from a beacon, log-distance path-loss model (dBm).

    z = p0 - 10 n log10(max(d, d_min) / d0) + e, d = |p - beacon|. Below ``d_min`` the
    model is clamped (the far-field law does not hold) and H is zero there.

    Parameters
    ----------
    beacon : (x, y) or (x, y, z)
        Beacon position (m).
    state_dim, dims, tag_height :
        As :class:`UwbRange`.
    p0_dbm : float
        Received power at the reference distance d0 (dBm).
    path_loss_exponent : float
        Path-loss exponent n (2 in free space, 2-4 indoors), > 0.
    d0 : float
        Reference distance (m), > 0.
    noise : noise family
        Shadowing error (dB); default ``Gaussian1D(4.0)``.
    d_min : float
        Clamp distance (m), > 0.
    """

    beacon: Any
    state_dim: int | None = None
    dims: int = 2
    tag_height: float = 0.0
    p0_dbm: float = -59.0
    path_loss_exponent: float = 2.0
    d0: float = 1.0
    noise: Any = field(default_factory=lambda: Gaussian1D(4.0))
    d_min: float = 0.1
    _n: int = field(init=False, repr=False, compare=False)
    _a: Array = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        _check_dims(self)
        a = _anchor(self.beacon, "beacon", int(self.dims))
        object.__setattr__(self, "beacon", tuple(float(v) for v in a))
        object.__setattr__(self, "_a", a)
        object.__setattr__(self, "tag_height", _real(self.tag_height, "tag_height"))
        object.__setattr__(self, "p0_dbm", _real(self.p0_dbm, "p0_dbm"))
        object.__setattr__(
            self,
            "path_loss_exponent",
            _real(self.path_loss_exponent, "path_loss_exponent", positive=True),
        )
        object.__setattr__(self, "d0", _real(self.d0, "d0", positive=True))
        object.__setattr__(self, "d_min", _real(self.d_min, "d_min", positive=True))
        _check_noise(self.noise)

    @property
    def is_linear(self) -> bool:
        """False."""
        return False

    def compiled_spec(self) -> _spec.SensorSpec | None:
        """Compiled form (kind ``SENSOR_RSSI``); ``None`` for an infinite-variance noise."""
        var = _var_or_none(self.noise)
        if var is None:
            return None
        params = [
            *_spec.anchor3(self.beacon),
            int(self.dims),
            self.tag_height,
            self.p0_dbm,
            self.path_loss_exponent,
            self.d0,
            self.d_min,
            float(self.noise.mean),
        ]
        return _spec.sensor_spec(_spec.SENSOR_RSSI, params, 1, [[var]], False)

    def _g(self, x: Array) -> Array:
        d = np.linalg.norm(_diff(x, self._a, int(self.dims), self.tag_height), axis=-1)
        dd = np.maximum(d, self.d_min)
        return np.asarray(self.p0_dbm - 10.0 * self.path_loss_exponent * np.log10(dd / self.d0))

    def H(self, x: Array) -> Array:
        """(1, n): -10 n / (ln 10 d) * (p - beacon) / d, zero for d < d_min."""
        xs = _state(x, self._n)
        dv = _diff(xs, self._a, int(self.dims), self.tag_height)
        d = float(np.linalg.norm(dv))
        out = np.zeros((1, self._n))
        if d >= self.d_min:
            out[0, : self.dims] = (
                -10.0 * self.path_loss_exponent / (math.log(10.0) * d**2) * dv[: self.dims]
            )
        return out


class _StateEntry(_ScalarNoiseSensor):
    """A biased, noisy reading of one state entry: z = x[index] + e; linear (bias in ``h``).
    Subclasses name the index field (``_index_field``)."""

    _index_field: ClassVar[str]

    @property
    def _index(self) -> int:
        return int(getattr(self, self._index_field))

    def __post_init__(self) -> None:
        n = _int(getattr(self, "state_dim"), "state_dim")  # noqa: B009 (dataclass field of subclass)
        name = self._index_field
        i = _int(getattr(self, name), name)
        if not 0 <= i < n:
            raise ModelError(f"{name}: expected 0 <= {name} < state_dim={n}, got {i}")
        object.__setattr__(self, "_n", n)
        _check_noise(getattr(self, "noise"))  # noqa: B009

    @property
    def is_linear(self) -> bool:
        """True (h = H x + noise.mean)."""
        return True

    def compiled_spec(self) -> _spec.SensorSpec | None:
        """Compiled form (kind ``SENSOR_STATE_ENTRY``, params ``[index, noise.mean]``)."""
        var = _var_or_none(self.noise)
        if var is None:
            return None
        params = [self._index, float(self.noise.mean)]
        return _spec.sensor_spec(_spec.SENSOR_STATE_ENTRY, params, 1, [[var]], True)

    def _g(self, x: Array) -> Array:
        return np.asarray(x[..., self._index])

    def H(self, x: Array | None = None) -> Array:
        """(1, n) selector of the entry."""
        out = np.zeros((1, self._n))
        out[0, self._index] = 1.0
        return out


@dataclass(frozen=True)
class Barometer(_StateEntry):
    """Barometric height: z = x[z_index] (+ x[offset_index]) + e (m); linear (with the bias in
    ``h``).

    Parameters
    ----------
    state_dim : int
        State dimension n, > z_index.
    z_index : int
        Index of the height in the state (default 2, i.e. ``[x, y, z, ...]``).
    noise : noise family
        Height error (m); default ``Gaussian1D(0.1)``.
    offset_index : int
        State index of the barometer's offset ``b_baro`` (``bias.baro``), added to h; -1
        (default) = none (a known offset goes into ``noise.mean``).
    """

    state_dim: int = 3
    z_index: int = 2
    noise: Any = field(default_factory=lambda: Gaussian1D(0.1))
    offset_index: int = -1
    _n: int = field(init=False, repr=False, compare=False)
    _index_field: ClassVar[str] = "z_index"

    def __post_init__(self) -> None:
        super().__post_init__()
        k = _int(self.offset_index, "offset_index")
        if k != -1 and not (0 <= k < self._n and k != self.z_index):
            raise ModelError(
                f"offset_index: expected -1 or a state index other than z_index below "
                f"state_dim={self._n}, got {k}"
            )

    def compiled_spec(self) -> _spec.SensorSpec | None:
        """Compiled form: kind ``SENSOR_STATE_ENTRY`` without an offset state; with one, kind
        ``SENSOR_LINEAR`` (H = e_z + e_offset), which needs a zero noise mean (else None)."""
        if self.offset_index < 0:
            return super().compiled_spec()
        var = _var_or_none(self.noise)
        if var is None or float(self.noise.mean) != 0.0:
            return None
        H = self.H()
        return _spec.sensor_spec(_spec.SENSOR_LINEAR, [1, self._n, *np.ravel(H)], 1, [[var]], True)

    def _g(self, x: Array) -> Array:
        g = np.asarray(x[..., self.z_index])
        if self.offset_index >= 0:
            g = g + np.asarray(x[..., self.offset_index])
        return np.asarray(g)

    def H(self, x: Array | None = None) -> Array:
        """(1, n): 1 at z_index (and at offset_index)."""
        out = np.zeros((1, self._n))
        out[0, self.z_index] = 1.0
        if self.offset_index >= 0:
            out[0, self.offset_index] = 1.0
        return out


@dataclass(frozen=True)
class Gyro(_StateEntry):
    """The IMU's z gyroscope as a *measurement* of the turn rate: z = omega + e (rad/s).

    For states that hold the turn rate, e.g. :class:`~roboloc.models.motion.ConstantTurnRate`
    (``omega_index = 4``); with a unicycle or inertial model the IMU is a control input instead.
    A known gyro bias goes into ``noise.bias``.

    Parameters
    ----------
    state_dim : int
        State dimension n, > omega_index.
    omega_index : int
        Index of the turn rate in the state.
    noise : noise family
        Rate error (rad/s); default ``Gaussian1D(0.005)``.
    """

    state_dim: int = 5
    omega_index: int = 4
    noise: Any = field(default_factory=lambda: Gaussian1D(0.005))
    _n: int = field(init=False, repr=False, compare=False)
    _index_field: ClassVar[str] = "omega_index"


@dataclass(frozen=True)
class WheelOdometry:
    """Wheel odometry as a *measurement* of speed and turn rate, z = (v, omega) + e.

    Only for states that contain v and omega (e.g. a constant-turn-rate model). Odometry is
    normally used as the *control input* of :class:`~roboloc.models.motion.Unicycle` (declare
    the stream in ``StateSpaceModel(controls=...)``), not as a sensor.

    Parameters
    ----------
    state_dim : int
        State dimension n.
    v_index, omega_index : int
        State indices of the speed (m/s) and turn rate (rad/s).
    noise_v, noise_omega : noise family
        Errors of the measured speed (m/s) and turn rate (rad/s).
    """

    state_dim: int
    v_index: int
    omega_index: int
    noise_v: Any = field(default_factory=lambda: Gaussian1D(0.05))
    noise_omega: Any = field(default_factory=lambda: Gaussian1D(0.02))

    def __post_init__(self) -> None:
        n = _int(self.state_dim, "state_dim")
        for name in ("v_index", "omega_index"):
            i = _int(getattr(self, name), name)
            if not 0 <= i < n:
                raise ModelError(f"{name}: expected 0 <= {name} < state_dim={n}, got {i}")
        if self.v_index == self.omega_index:
            raise ModelError(f"omega_index: must differ from v_index={self.v_index}")
        _check_noise(self.noise_v, "noise_v")
        _check_noise(self.noise_omega, "noise_omega")

    @property
    def dim(self) -> int:
        """m = 2."""
        return 2

    @property
    def is_linear(self) -> bool:
        """True (h = H x + bias)."""
        return True

    def compiled_spec(self) -> _spec.SensorSpec | None:
        """Compiled form (kind ``SENSOR_WHEEL``, params ``[v_index, omega_index, mean_v,
        mean_omega]``)."""
        vv, vw = _var_or_none(self.noise_v), _var_or_none(self.noise_omega)
        if vv is None or vw is None:
            return None
        params = [
            int(self.v_index),
            int(self.omega_index),
            float(self.noise_v.mean),
            float(self.noise_omega.mean),
        ]
        return _spec.sensor_spec(_spec.SENSOR_WHEEL, params, 2, np.diag([vv, vw]), True)

    def _g(self, x: Array) -> Array:
        xs = _state(x, int(self.state_dim))
        return np.stack([xs[..., self.v_index], xs[..., self.omega_index]], axis=-1)

    def h(self, x: Array) -> Array:
        """(v, omega) + biases, (..., 2)."""
        return np.asarray(self._g(x) + np.array([self.noise_v.mean, self.noise_omega.mean]))

    def H(self, x: Array | None = None) -> Array:
        """(2, n) selector."""
        out = np.zeros((2, int(self.state_dim)))
        out[0, self.v_index] = 1.0
        out[1, self.omega_index] = 1.0
        return out

    def R(self, x: Array | None = None) -> Array:
        """diag(noise_v.var, noise_omega.var)."""
        return np.diag([_R_from(self.noise_v, "noise_v"), _R_from(self.noise_omega, "noise_omega")])

    def logpdf(self, z: Array, x: Array) -> Array:
        """Sum of the two independent noise log densities."""
        r = _meas(z, 2) - self._g(x)
        return np.asarray(self.noise_v.logpdf(r[..., 0]) + self.noise_omega.logpdf(r[..., 1]))

    def sample(self, x: Array, rng: np.random.Generator) -> Array:
        """(v, omega) + independent noise draws, (..., 2)."""
        g = self._g(x)
        shp = g.shape[:-1]
        e = np.stack([self.noise_v.sample(shp, rng), self.noise_omega.sample(shp, rng)], axis=-1)
        return np.asarray(g + e)


def anchors_layout_check(anchors: ArrayLike, dims: int, kind: str = "range") -> None:
    """Raise :class:`ObservabilityError` if the anchors cannot give a unique position fix.

    Ranging in 2-D needs >= 3 anchors not all on one line, in 3-D >= 4 not all in one plane;
    TDOA measures range *differences* (one unknown more: the common clock offset), so it needs
    one anchor more (4 in 2-D, 5 in 3-D) with the same geometric condition.

    Parameters
    ----------
    anchors : array_like, shape (K, 2) or (K, 3)
        Anchor positions (m). For dims = 2 only x, y are used.
    dims : int
        Dimension of the position to be determined, 2 or 3.
    kind : {"range", "tdoa"}

    Raises
    ------
    ShapeError
        ``anchors`` is not (K, 2) / (K, 3), or has fewer than ``dims`` coordinates.
    ObservabilityError
        Too few anchors, or all on one line (2-D) / one plane (3-D); the message says why.
    """
    if kind not in ("range", "tdoa"):
        raise ModelError(f"kind: expected 'range' or 'tdoa', got {kind!r}")
    if isinstance(dims, bool) or dims not in (2, 3):
        raise ModelError(f"dims: expected 2 or 3, got {dims!r}")
    a = np.asarray(anchors, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] not in (2, 3) or a.shape[1] < dims:
        raise ShapeError(
            f"anchors: expected shape (K, {dims}){' or (K, 3)' if dims == 2 else ''}, got {a.shape}"
        )
    if not np.all(np.isfinite(a)):
        raise ModelError("anchors: expected finite coordinates")
    p = a[:, :dims]
    k = p.shape[0]
    need = dims + 1 + (1 if kind == "tdoa" else 0)
    what = "ranges" if kind == "range" else "range differences (TDOA)"
    if k < need:
        raise ObservabilityError(
            f"anchors: {k} anchors give {what} that cannot fix a {dims}-D position; "
            f"{kind} positioning in {dims}-D needs >= {need} anchors"
            + (
                " (each range constrains the tag to a circle/sphere; fewer than dims + 1 of them "
                "intersect in more than one point)"
                if kind == "range"
                else " (TDOA has one unknown more than ranging: the common time offset)"
            )
        )
    centred = p - p.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    scale = max(float(sv[0]), 1e-300)
    rank = int(np.sum(sv > 1e-9 * scale)) if sv[0] > 0 else 0
    if rank < dims:
        shape = {0: "coincide", 1: "lie on one line", 2: "lie in one plane"}[rank]
        mirror = "plane" if dims == 3 and rank == 2 else "line"
        raise ObservabilityError(
            f"anchors: all {k} anchors {shape}, so {dims}-D positioning is unobservable: a tag "
            f"and its mirror image across that {mirror} have identical {what}, and the "
            f"measurements carry no information perpendicular to it near the {mirror}"
        )


def scaled_sensor(sensor: Any, k: float) -> Any:
    """``sensor`` with its noise variance multiplied by ``k`` (> 0), its mean unchanged.

    The per-measurement sigma of issue 12: a row with sigma runs with
    ``scaled_sensor(sensor, sigma**2 / R[0, 0])``, so a Gaussian filter sees R = sigma^2 and a
    particle or grid filter the noise family with its scale parameter(s) times sqrt(k)
    (:meth:`~roboloc.models.noise.Gaussian1D.scaled` and the other families). ``k == 1``
    returns ``sensor`` itself. Works for a sensor with its own ``scaled(k)``, a dataclass
    with a ``noise`` field (e.g. the 3-D TDOA), or one wrapping a ``base`` sensor (the
    bias-augmented range and TDOA).

    Raises
    ------
    ModelError
        ``k`` is not a finite number > 0, or the sensor has no scalar noise to scale.
    """
    from roboloc.models.noise import variance_factor

    kf = variance_factor(k)
    if kf == 1.0:
        return sensor
    own = getattr(sensor, "scaled", None)
    if callable(own):
        return own(kf)
    if dataclasses.is_dataclass(sensor) and not isinstance(sensor, type):
        names = {f.name for f in dataclasses.fields(sensor) if f.init}
        noise = getattr(sensor, "noise", None)
        if "noise" in names and callable(getattr(noise, "scaled", None)):
            return dataclasses.replace(sensor, noise=noise.scaled(kf))  # type: ignore[union-attr]
        if "base" in names:
            return dataclasses.replace(sensor, base=scaled_sensor(sensor.base, kf))  # type: ignore[attr-defined]
    raise ModelError(
        f"sensor: {type(sensor).__name__} has no scalar noise family to scale by {kf:g} "
        "(a per-measurement sigma needs a scalar sensor with a noise field)"
    )
