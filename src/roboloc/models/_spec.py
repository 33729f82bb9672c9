"""Compiled forms of the motion and sensor models: integer kind codes plus flat parameters.

A model that a compiled backend can run describes itself by ``compiled_spec()``, returning a
:class:`MotionSpec` or :class:`SensorSpec` (``None`` when it has no compiled form, e.g. a
user-defined :class:`~roboloc.models.base.FunctionMotion`). The spec is plain data: a kind
code from the tables below and a float64 parameter vector whose layout the kind defines. The
compiled building blocks (:mod:`roboloc.models._blocks`) implement one function per
kind that reproduces the model's ``f``/``F``/``Q`` or ``h``/``H`` exactly; ``R`` and the known
noise bias (``noise.mean``) are resolved here, in Python, through the noise family's API.

Motion kinds and their ``params`` (``p``; every motion spec starts with the same two entries,
so any motion can carry appended random-walk states, see :class:`RangeBiasMotion`)::

    p[0] = n_base   dimension of the base state the kind propagates (states >= n_base are
                    appended random walks: f copies them, F is identity, Q adds p[1] dt)
    p[1] = aug_q    variance rate (state units^2 / s) of each appended random-walk state
    p[2:]           the kind's own parameters:

    MOTION_CONSTANT_VELOCITY  1  [dims, q_1 .. q_dims]           u: None or (dims,) accel.
    MOTION_RANDOM_WALK        2  [dims, sigma_rate]              u: None or (dims,) velocity
    MOTION_UNICYCLE           3  [M00, M01, M10, M11, su_0, su_1, sigma_pos]
                                 (v, omega) = M u; Unicycle: M = I, DifferentialDrive: wheel map
    MOTION_CONSTANT_TURN_RATE 4  [q_a, q_alpha, sigma_pos]       u ignored
    MOTION_INERTIAL           5  [sd_ax, sd_ay, sd_gz]           u = (ax, ay, gz); sd = sigma^2/rate
    MOTION_INERTIAL_BIAS      6  [sd_ax, sd_ay, sd_gz, w_ax, w_ay, w_gz]  (w = walk^2)
    MOTION_LINEAR             7  [k, F (n_base^2, row-major), Q (n_base^2), B (n_base k)]
                                 f = F x + B u, constant F and Q (a LinearMotion with matrices)
    MOTION_INERTIAL3D         8  [sigma_a, sigma_g, sigma_ba, sigma_bg, gravity, bias (0 / 1),
                                  error_state (0 / 1)]   u = (f_b (3), omega_b (3)); Inertial3D:
                                 F and Q over the rotation vector, or (error_state) over the
                                 local attitude error; n_base 15 (9 without biases)

Sensor kinds and their ``params``::

    SENSOR_RANGE        1  [a_x, a_y, a_z, len(anchor), dims, tag_height, mean, bias_index]
                           h = |p - a| + mean (+ x[bias_index] if bias_index >= 0)
    SENSOR_TDOA         2  [a_x, a_y, a_z, b_x, b_y, b_z, len(anchor), dims, tag_height, mean,
                            bias_index]
                           h = |p - b| - |p - a| + mean (+ x[bias_index] if bias_index >= 0)
    SENSOR_POSITION     3  [dims]                                 h = x[:dims]
    SENSOR_STATE_ENTRY  4  [index, mean]                          h = x[index] + mean
    SENSOR_WHEEL        5  [v_index, omega_index, mean_v, mean_omega]
    SENSOR_RSSI         6  [b_x, b_y, b_z, len(beacon), dims, tag_height, p0_dbm, n, d0,
                            d_min, mean]   h = p0 - 10 n log10(max(d, d_min) / d0) + mean
    SENSOR_LINEAR       7  [m, n, H (m n, row-major)]             h = H x (a LinearSensor)

Unused anchor coordinates (a 2-D anchor) are 0. ``bias_index`` (the state index of an appended
bias state, see :class:`~roboloc.models.augment.BiasedRange` / ``BiasedTdoa``) is ``-1`` for
none; a ``SENSOR_TDOA`` spec built without it (10 parameters) gets ``-1`` appended by
:class:`SensorSpec`, so a backend that pads parameter rows with zeros never reads a stray
index 0. This module imports nothing from
:mod:`roboloc.filters` (models never import filters).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from roboloc.errors import ModelError

__all__ = [
    "MOTION_CONSTANT_TURN_RATE",
    "MOTION_CONSTANT_VELOCITY",
    "MOTION_INERTIAL",
    "MOTION_INERTIAL3D",
    "MOTION_INERTIAL_BIAS",
    "MOTION_KINDS",
    "MOTION_LINEAR",
    "MOTION_RANDOM_WALK",
    "MOTION_UNICYCLE",
    "SENSOR_KINDS",
    "SENSOR_LINEAR",
    "SENSOR_POSITION",
    "SENSOR_RANGE",
    "SENSOR_RSSI",
    "SENSOR_STATE_ENTRY",
    "SENSOR_TDOA",
    "SENSOR_WHEEL",
    "CompiledSpec",
    "MotionSpec",
    "SensorSpec",
    "motion_spec",
    "sensor_spec",
    "with_bias_index",
]

Array = NDArray[np.float64]

MOTION_CONSTANT_VELOCITY = 1
MOTION_RANDOM_WALK = 2
MOTION_UNICYCLE = 3
MOTION_CONSTANT_TURN_RATE = 4
MOTION_INERTIAL = 5
MOTION_INERTIAL_BIAS = 6
MOTION_LINEAR = 7
MOTION_INERTIAL3D = 8

#: kind code -> name, for messages and docs.
MOTION_KINDS: dict[int, str] = {
    MOTION_CONSTANT_VELOCITY: "constant_velocity",
    MOTION_RANDOM_WALK: "random_walk",
    MOTION_UNICYCLE: "unicycle",
    MOTION_CONSTANT_TURN_RATE: "constant_turn_rate",
    MOTION_INERTIAL: "inertial",
    MOTION_INERTIAL_BIAS: "inertial_bias",
    MOTION_LINEAR: "linear",
    MOTION_INERTIAL3D: "inertial3d",
}

SENSOR_RANGE = 1
SENSOR_TDOA = 2
SENSOR_POSITION = 3
SENSOR_STATE_ENTRY = 4
SENSOR_WHEEL = 5
SENSOR_RSSI = 6
SENSOR_LINEAR = 7

#: Position of ``bias_index`` in the ``SENSOR_RANGE`` and ``SENSOR_TDOA`` parameters.
_RANGE_BIAS_AT = 7
_TDOA_BIAS_AT = 10

#: kind code -> name, for messages and docs.
SENSOR_KINDS: dict[int, str] = {
    SENSOR_RANGE: "range",
    SENSOR_TDOA: "tdoa",
    SENSOR_POSITION: "position",
    SENSOR_STATE_ENTRY: "state_entry",
    SENSOR_WHEEL: "wheel",
    SENSOR_RSSI: "rssi",
    SENSOR_LINEAR: "linear",
}


def _frozen(a: ArrayLike) -> Array:
    out = np.array(a, dtype=np.float64).ravel()
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class MotionSpec:
    """Compiled form of a motion model.

    Attributes
    ----------
    kind : int
        One of the ``MOTION_*`` codes.
    params : ndarray (p,)
        ``[n_base, aug_q, kind parameters...]`` (see the module docstring).
    dim : int
        Full state dimension n (``n_base`` plus appended random-walk states).
    n_control : int
        Length of the control ``u`` the model accepts (``None`` means zeros of this length).
    angle_indices : tuple of int
        State entries that are angles (wrapped to [-pi, pi)).
    is_linear : bool
        The model's ``is_linear``.
    """

    kind: int
    params: Array
    dim: int
    n_control: int
    angle_indices: tuple[int, ...] = ()
    is_linear: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "params", _frozen(self.params))

    def augmented(self, n_extra: int, var_rate: float) -> MotionSpec | None:
        """This motion with ``n_extra`` random-walk states of variance rate ``var_rate``
        appended. A spec that already has appended states can take more of the same rate
        (every appended state shares ``p[1]``); ``None`` for a different rate."""
        p = np.array(self.params)
        if int(p[0]) != self.dim and float(p[1]) != float(var_rate):
            return None
        p[1] = float(var_rate)
        return MotionSpec(
            self.kind,
            p,
            self.dim + int(n_extra),
            self.n_control,
            self.angle_indices,
            self.is_linear,
        )


@dataclass(frozen=True, eq=False)
class SensorSpec:
    """Compiled form of a sensor model.

    Attributes
    ----------
    kind : int
        One of the ``SENSOR_*`` codes.
    params : ndarray (p,)
        Kind parameters (see the module docstring), the noise bias ``noise.mean`` included.
    dim : int
        Measurement dimension m.
    R : ndarray (m, m)
        Measurement-noise covariance (``sensor.R()``).
    is_linear : bool
        The model's ``is_linear``.
    """

    kind: int
    params: Array
    dim: int
    R: Array = field(default_factory=lambda: np.zeros((1, 1)))
    is_linear: bool = False

    def __post_init__(self) -> None:
        p = np.array(self.params, dtype=np.float64).ravel()
        if int(self.kind) == SENSOR_TDOA and p.shape[0] == _TDOA_BIAS_AT:
            p = np.append(p, -1.0)  # no bias state (the layout's last entry)
        object.__setattr__(self, "params", _frozen(p))
        R = np.array(self.R, dtype=np.float64).reshape(self.dim, self.dim)
        R.setflags(write=False)
        object.__setattr__(self, "R", R)


#: What ``compiled_spec()`` returns.
CompiledSpec = MotionSpec | SensorSpec


def motion_spec(
    kind: int,
    own: ArrayLike,
    dim: int,
    n_control: int,
    angle_indices: tuple[int, ...] = (),
    is_linear: bool = False,
) -> MotionSpec:
    """A :class:`MotionSpec` with no appended states from the kind's own parameters."""
    p = np.concatenate([[float(dim), 0.0], np.asarray(own, dtype=np.float64).ravel()])
    return MotionSpec(kind, p, int(dim), int(n_control), tuple(angle_indices), bool(is_linear))


def sensor_spec(
    kind: int, params: ArrayLike, dim: int, R: ArrayLike, is_linear: bool = False
) -> SensorSpec:
    """A :class:`SensorSpec` (convenience constructor)."""
    return SensorSpec(
        int(kind), np.asarray(params, dtype=np.float64), int(dim), np.asarray(R), bool(is_linear)
    )


def with_bias_index(spec: SensorSpec, bias_index: int) -> SensorSpec:
    """``spec`` (kind ``SENSOR_RANGE`` or ``SENSOR_TDOA``) with its ``bias_index`` set: h gains
    the state ``x[bias_index]`` (m), H a 1 in that column.

    Raises
    ------
    ModelError
        Another kind (it has no bias entry), or a negative index.
    """
    at = {SENSOR_RANGE: _RANGE_BIAS_AT, SENSOR_TDOA: _TDOA_BIAS_AT}.get(int(spec.kind))
    if at is None:
        raise ModelError(
            f"bias_index: sensor kind {SENSOR_KINDS.get(int(spec.kind), spec.kind)!r} has no "
            "bias state entry (range and tdoa have)"
        )
    if isinstance(bias_index, bool) or int(bias_index) < 0:
        raise ModelError(f"bias_index: expected a state index >= 0, got {bias_index!r}")
    p = np.array(spec.params)
    p[at] = float(int(bias_index))
    return SensorSpec(spec.kind, p, spec.dim, spec.R, spec.is_linear)


def anchor3(a: Any) -> tuple[float, float, float, float]:
    """``(x, y, z or 0, len)`` of an anchor given as 2 or 3 coordinates."""
    v = [float(c) for c in a]
    return (v[0], v[1], v[2] if len(v) > 2 else 0.0, float(len(v)))
