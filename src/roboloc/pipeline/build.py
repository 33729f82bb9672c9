"""Turning a log and a config into a state-space model and a measurement stream.

Two registries replace if-chains:

* :data:`MOTION_KINDS` maps ``motion.kind`` to a :class:`MotionKind`: which control table
  drives it, which control tables it uses as measurements instead, the dimensions and filters
  it supports, the function that builds the motion model and its state names, and optional
  per-table sensor builders of its own (the 3-D inertial kind's lever-arm TDOA and averaged
  IMU controls, the constant-turn-rate kind's gyro / odometry measurements).
* :data:`TABLE_BUILDERS` maps a log table to the function that builds its sensor models and
  its ``(t, names, z)`` stream part.

:data:`FILTER_KINDS` maps ``filter`` to the function that builds the filter.
:func:`roboloc.pipeline.localize.plan_run` strings them together.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import numbers
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from roboloc.core.belief import Gaussian
from roboloc.core.stream import TIE_RANK, Stream, tie_rank, tie_ranks
from roboloc.errors import ConfigError, DataError
from roboloc.filters import (
    ExtendedKalmanFilter,
    Grid,
    GridFilter,
    KalmanFilter,
    ParticleFilter,
    UnscentedKalmanFilter,
)
from roboloc.filters.eskf import ErrorStateEKF
from roboloc.filters.grid import RangeBias
from roboloc.filters.robust import (
    BiasJump,
    BiasReacquire,
    DivergenceCheck,
    StudentT,
    multilateration_reinit,
)
from roboloc.io.log import Log
from roboloc.models.augment import (
    BiasedRange,
    BiasedTdoa,
    GaussMarkovBiasMotion,
    RangeBiasMotion,
    bias_index_of,
)
from roboloc.models.imu import InertialPlanar, InertialPlanarBias
from roboloc.models.inertial3d import Inertial3D, Tdoa3D, imu_controls
from roboloc.models.motion import (
    ConstantTurnRate,
    ConstantVelocity,
    DifferentialDrive,
    RandomWalk,
    Unicycle,
)
from roboloc.models.noise import Gaussian1D
from roboloc.models.sensors import (
    Barometer,
    Gyro,
    PositionFix,
    Rssi,
    UwbRange,
    UwbTdoa,
    WheelOdometry,
)
from roboloc.pipeline.config import (
    CONTROL_TABLES,
    MEASUREMENT_TABLES,
    MOTIONS,
    SENSOR_TABLES,
    RunConfig,
)
from roboloc.pipeline.noise import ResolvedNoise, median_rate, relocate, table_ids

__all__ = [
    "FILTER_KINDS",
    "HEADING_KNOWN",
    "MOTION_KINDS",
    "TABLE_BUILDERS",
    "BuildContext",
    "MotionKind",
    "StreamPart",
    "anchor_xyz",
    "bias_walk",
    "build_filter",
    "build_sensors",
    "divergence_check",
    "drop_unused_controls",
    "error_state_choice",
    "gaussian_options",
    "grid_for",
    "gyro_walk",
    "jump_choice",
    "jump_option",
    "lever_arm",
    "merge_stream",
    "reacquire_choice",
    "reacquire_option",
    "resolve_motion",
    "resolved_error_state",
    "select_sensors",
    "sigma_part",
    "takes_jumps",
    "tdoa_bias_pairs",
    "tie_rank_for",
]

logger = logging.getLogger(__name__)

Array = NDArray[np.float64]

StreamPart = tuple[Array, list[str], Array]
"""One table's contribution to the stream: times (K,), sensor names (K,), values (K, m).
A part may also carry per-row noise standard deviations as its attribute ``sigma`` (K,)
(:func:`sigma_part`), which :func:`merge_stream` puts into ``Stream.sigmas``."""


class _SigmaPart(tuple[Array, list[str], Array]):
    """A :data:`StreamPart` (still a 3-tuple) with per-row sigmas in ``.sigma``."""

    sigma: Array


def sigma_part(t: Array, names: list[str], z: Array, df: Any, scale: Any = 1.0) -> StreamPart:
    """The stream part ``(t, names, z)``, with the table's optional ``sigma`` column (m; NaN
    where empty) divided by ``scale`` (a number or (K,) per row, as ``z`` was) attached."""
    if "sigma" not in getattr(df, "columns", ()):
        return (t, names, z)
    sig = np.asarray(df["sigma"].to_numpy(np.float64), dtype=np.float64) / scale
    part = _SigmaPart((t, names, z))
    part.sigma = sig
    return part


def _is_real(v: Any) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def anchor_xyz(log: Log) -> dict[str, Array]:
    """Anchor / beacon id -> (3,) position (m) from ``anchors.csv``."""
    df = log.anchors
    xyz = np.column_stack([df[c].to_numpy(dtype=np.float64) for c in ("x", "y", "z")])
    return {str(a): xyz[i] for i, a in enumerate(df["anchor_id"].tolist())}


@dataclass(frozen=True, eq=False)
class BuildContext:
    """What the builders of one run share.

    Attributes
    ----------
    cfg : RunConfig
    log : Log
    dims : int
        Resolved position dimension (config, else meta.toml, else 2).
    kind : str
        Resolved motion kind.
    sensors : tuple of str
        Selected log tables.
    noise : ResolvedNoise
    motion_params : mapping
        ``[motion]`` values with the noise file's motion entries on top.
    tag_height : float
        m, for 2-D states with 3-D anchors.
    n : int
        Full state dimension (base motion plus appended range-bias states).
    base_dim : int
        Dimension of the base motion state.
    bias_ids : tuple of str
        Anchors with a range-bias state (in state order).
    imu_bias : bool
        The inertial motion carries accelerometer / gyro bias states (``bias.imu``, resolved).
    extra : dict
        Kind-specific values (lever arm, IMU rate ...), also written to ``run.toml``.
    """

    cfg: RunConfig
    log: Log
    dims: int
    kind: str
    sensors: tuple[str, ...]
    noise: ResolvedNoise
    motion_params: Mapping[str, Any]
    tag_height: float
    n: int = 0
    base_dim: int = 0
    bias_ids: tuple[str, ...] = ()
    imu_bias: bool = False
    extra: dict[str, Any] = field(default_factory=dict)

    @functools.cached_property
    def anchors(self) -> dict[str, Array]:
        """Anchor positions by id (computed once per context)."""
        return anchor_xyz(self.log)


TableBuilder = Callable[[BuildContext, Any, dict[str, Any]], list[StreamPart]]
"""``(ctx, table DataFrame, models out) -> stream parts``; adds sensor models to ``models``."""


@dataclass(frozen=True)
class MotionKind:
    """One ``motion.kind``.

    Attributes
    ----------
    name : str
    build : callable (BuildContext) -> (motion model, state names)
    control : str or None
        The log table that drives the motion as control input.
    measured : tuple of str
        Control tables this kind uses as measurements of its state instead.
    dims : tuple of int
        Position dimensions it supports.
    filters : tuple of str
        Filters it runs with.
    tables : mapping table -> TableBuilder
        Table builders that replace :data:`TABLE_BUILDERS` for this kind.
    needs_u0 : bool
        The motion cannot predict without a control: the run starts at the first control
        and passes it as ``u0``.
    needs_heading : bool
        The Gaussian filters need the start heading to within :data:`HEADING_KNOWN`
        (``prior.heading_sigma``); ``auto`` does not pick the kind without it.
    """

    name: str
    build: Callable[[BuildContext], tuple[Any, list[str]]]
    control: str | None = None
    measured: tuple[str, ...] = ()
    dims: tuple[int, ...] = (2, 3)
    filters: tuple[str, ...] = ("kf", "ekf", "ukf", "pf")
    tables: Mapping[str, TableBuilder] = field(default_factory=dict)
    needs_u0: bool = False
    needs_heading: bool = False


HEADING_KNOWN = math.pi / 4
"""rad: largest ``prior.heading_sigma`` a :attr:`MotionKind.needs_heading` kind accepts (the
error-state linearisation of a 3-D attitude does not hold for a heading unknown beyond this)."""


# --------------------------------------------------------------------------------------------
# motion builders
# --------------------------------------------------------------------------------------------


def _pos_names(d: int) -> list[str]:
    return ["x", "y", "z"][:d]


def _cv(ctx: BuildContext) -> tuple[Any, list[str]]:
    d = ctx.dims
    return ConstantVelocity(d, ctx.motion_params["accel_psd"]), _pos_names(d) + [
        "vx",
        "vy",
        "vz",
    ][:d]


def _rw(ctx: BuildContext) -> tuple[Any, list[str]]:
    return RandomWalk(ctx.dims, ctx.motion_params["sigma_rate"]), _pos_names(ctx.dims)


def _ctrv(ctx: BuildContext) -> tuple[Any, list[str]]:
    m = ctx.motion_params
    mot = ConstantTurnRate(m["accel_psd"], m["yaw_accel_psd"], m["sigma_pos"])
    return mot, ["x", "y", "yaw", "v", "omega"]


def _unicycle(ctx: BuildContext) -> tuple[Any, list[str]]:
    m = ctx.motion_params
    return Unicycle(m["sigma_v"], m["sigma_omega"], m["sigma_pos"]), ["x", "y", "yaw"]


def _diff_drive(ctx: BuildContext) -> tuple[Any, list[str]]:
    m = ctx.motion_params
    wb: Any = m["wheel_base"] if m["wheel_base"] is not None else ctx.log.meta.get("wheel_base")
    if not _is_real(wb) or not float(wb) > 0.0:
        raise ConfigError(
            f"motion.wheel_base: required by differential_drive (the distance between the "
            f"wheels, m); the log's meta.toml has no usable wheel_base (got {wb!r})"
        )
    return DifferentialDrive(float(wb), m["sigma_wheel"], m["sigma_pos"]), ["x", "y", "yaw"]


def gyro_walk(cfg: Any) -> float:
    """The gyro-bias random walk of the run's motion (rad/s/sqrt(s)): ``bias.gyro_bias_walk``,
    with the particle filter's ``particles.gyro_roughening`` added in quadrature."""
    w = float(cfg.bias.gyro_bias_walk)
    if cfg.filter != "pf":
        return w
    r = float(getattr(cfg.particles, "gyro_roughening", 0.0))
    return math.hypot(w, r)


def _inertial(ctx: BuildContext) -> tuple[Any, list[str]]:
    m = ctx.motion_params
    rate = m["imu_rate_hz"] or median_rate(ctx.log.tables["imu"])
    names = ["x", "y", "vx", "vy", "yaw"]
    if ctx.imu_bias:
        b = ctx.cfg.bias
        mot = InertialPlanarBias(
            m["accel_sigma"], m["gyro_sigma"], rate, b.accel_bias_walk, gyro_walk(ctx.cfg)
        )
        return mot, [*names, "bax", "bay", "bgz"]
    return InertialPlanar(m["accel_sigma"], m["gyro_sigma"], rate), names


def error_state_choice(cfg: RunConfig, range_bias_states: bool) -> tuple[bool, str]:
    """Whether a 3-D inertial EKF run is the error-state EKF, and why (``motion.error_state``).

    ``true`` / ``false`` as given. ``"auto"``: the error-state EKF, unless the run carries
    range-bias states, which then take the bias jumps and the re-acquisition
    (docs/robust.md) that only the EKF on the rotation vector has (the error-state EKF's
    compiled backend carries neither, and without them the slab of examples/two_floor.toml
    costs it 2.7x: 0.458 against 0.168 m, docs/accuracy.md)."""
    mode = cfg.motion.error_state
    if isinstance(mode, bool):
        return mode, "config"
    if range_bias_states:
        return False, (
            "auto: range-bias states, whose jumps and re-acquisition the error-state EKF "
            "does not take"
        )
    return True, "auto: no range-bias states"


def resolved_error_state(ctx: BuildContext) -> bool:
    """``motion.error_state`` as the run resolved it (``ctx.extra["error_state"]``, set by the
    run's planning from :func:`error_state_choice`); without it, the choice for a run without
    range-bias states."""
    if "error_state" in ctx.extra:
        return bool(ctx.extra["error_state"])
    return error_state_choice(ctx.cfg, False)[0]


def _inertial3d(ctx: BuildContext) -> tuple[Any, list[str]]:
    """15-state (9 without ``bias.imu``) strapdown model; per-sample IMU sigmas at the IMU
    rate become white-noise densities sigma / sqrt(f_imu)."""
    m = ctx.motion_params
    f_imu = m["imu_rate_hz"] or median_rate(ctx.log.tables["imu"])
    b = ctx.cfg.bias
    mot = Inertial3D(
        accel_noise=float(m["accel_sigma"]) / math.sqrt(f_imu),
        gyro_noise=float(m["gyro_sigma"]) / math.sqrt(f_imu),
        accel_bias_walk=b.accel_bias_walk,
        gyro_bias_walk=gyro_walk(ctx.cfg),
        bias=ctx.imu_bias,
        error_state=ctx.cfg.filter == "ekf" and resolved_error_state(ctx),
        # one noise draw per IMU interval: a reading's error is held over the interval it is
        # integrated on (zero-order hold), which is how the log's per-sample IMU noise enters
        # (only the particle filter samples; 8 sub-steps cost it 5x for no fidelity)
        substeps=1,
    )
    ctx.extra.update(
        imu_rate_hz=f_imu,
        accel_noise_density=mot.accel_noise,
        gyro_noise_density=mot.gyro_noise,
        error_state=mot.error_state,
    )
    return mot, list(mot.state_names)


# --------------------------------------------------------------------------------------------
# table builders (sensor models + stream parts)
# --------------------------------------------------------------------------------------------


def _t(df: Any) -> Array:
    return np.asarray(df["t"].to_numpy(dtype=np.float64))


def _col(df: Any, c: str) -> Array:
    return np.asarray(df[c].to_numpy(np.float64))


def _uwb_range(ctx: BuildContext, df: Any, models: dict[str, Any]) -> list[StreamPart]:
    d, th, anchors = ctx.dims, ctx.tag_height, ctx.anchors
    ids = df["anchor_id"].astype(str).tolist()
    z = _col(df, "range_m")
    c_row = np.ones(len(ids))  # the divisor of each row (unit_scale), applied to sigma too
    for a in dict.fromkeys(ids):
        nz = ctx.noise.of("uwb_range", a)
        name = f"uwb_range/{a}"
        # a calibrated range model z = (1 + s) d + offset + e runs as z / (1 + s) (exact; the
        # compiled range block has no scale term): UwbRange.unit_scale
        sens, c = UwbRange(
            anchors[a], dims=d, tag_height=th, noise=nz, scale=ctx.noise.scale_of("uwb_range", a)
        ).unit_scale()
        if c != 1.0:
            z = np.where(np.asarray(ids, dtype=object) == a, z / c, z)
            c_row = np.where(np.asarray(ids, dtype=object) == a, c, c_row)
        nz = sens.noise
        if ctx.bias_ids:
            base = UwbRange(
                anchors[a], state_dim=ctx.base_dim, dims=d, tag_height=th, noise=relocate(nz, 0.0)
            )
            models[name] = BiasedRange(base, ctx.base_dim + ctx.bias_ids.index(a), ctx.n)
        else:
            models[name] = UwbRange(anchors[a], state_dim=ctx.n, dims=d, tag_height=th, noise=nz)
    return [sigma_part(_t(df), [f"uwb_range/{a}" for a in ids], z[:, None], df, c_row)]


def _pair_keys(df: Any) -> tuple[list[str], list[str], list[str]]:
    pa = df["anchor_a"].astype(str).tolist()
    pb = df["anchor_b"].astype(str).tolist()
    return [f"{a}-{b}" for a, b in zip(pa, pb, strict=True)], pa, pb


def _uwb_tdoa(ctx: BuildContext, df: Any, models: dict[str, Any]) -> list[StreamPart]:
    keys, pa, pb = _pair_keys(df)
    anchors = ctx.anchors
    for key, a, b in dict.fromkeys(zip(keys, pa, pb, strict=True)):
        models[f"uwb_tdoa/{key}"] = _tdoa_bias_model(
            ctx,
            key,
            functools.partial(
                UwbTdoa, anchors[a], anchors[b], dims=ctx.dims, tag_height=ctx.tag_height
            ),
        )
    return [sigma_part(_t(df), [f"uwb_tdoa/{k}" for k in keys], _col(df, "tdoa_m")[:, None], df)]


def _qr(ctx: BuildContext, df: Any, models: dict[str, Any]) -> list[StreamPart]:
    d = ctx.dims
    if d == 3 and "z" not in df.columns:
        raise DataError("qr: dims = 3 needs the optional 'z' column in the qr table")
    sig = math.sqrt(float(ctx.noise.family["qr"].var))
    lat = ctx.cfg.sensor["qr"].latency
    models["qr"] = PositionFix(state_dim=ctx.n, dims=d, sigma=sig, latency=lat)
    z = np.column_stack([_col(df, c) for c in _pos_names(d)])
    t = _t(df)
    # a fix stamped at its arrival time t refers to t - latency: the merged stream is sorted
    # by measurement time, so offline it is applied exactly where it belongs
    return [(t - lat, ["qr"] * len(t), z)]


def _rssi(ctx: BuildContext, df: Any, models: dict[str, Any]) -> list[StreamPart]:
    anchors = ctx.anchors
    sc = ctx.cfg.sensor["rssi"]
    ids = df["beacon_id"].astype(str).tolist()
    for bcn in dict.fromkeys(ids):
        if bcn not in anchors:
            raise DataError(
                f"rssi: beacon {bcn!r} has no position; anchors.csv lists {sorted(anchors)}"
            )
        models[f"rssi/{bcn}"] = Rssi(
            anchors[bcn],
            state_dim=ctx.n,
            dims=ctx.dims,
            tag_height=ctx.tag_height,
            noise=ctx.noise.of("rssi", bcn),
            **dict(sc.options),
        )
    return [(_t(df), [f"rssi/{b}" for b in ids], _col(df, "rssi_dbm")[:, None])]


def _baro(ctx: BuildContext, df: Any, models: dict[str, Any]) -> list[StreamPart]:
    if ctx.dims != 3:
        raise ConfigError("sensors: 'baro' measures height; it needs dims = 3")
    fam = ctx.noise.family["baro"]
    k = ctx.extra.get("baro_bias_index")
    if k is None:
        models["baro"] = Barometer(state_dim=ctx.n, z_index=2, noise=fam)
    else:  # the offset is the state b_baro (its prior mean carries the configured bias)
        models["baro"] = Barometer(
            state_dim=ctx.n,
            z_index=2,
            noise=Gaussian1D(math.sqrt(float(fam.var))),
            offset_index=int(k),
        )
    t = _t(df)
    return [(t, ["baro"] * len(t), _col(df, "height_m")[:, None])]


def _odometry(ctx: BuildContext, df: Any, models: dict[str, Any]) -> list[StreamPart]:
    t = _t(df)
    return [(t, ["odometry"] * len(t), np.column_stack([_col(df, "v"), _col(df, "omega")]))]


def _wheels(ctx: BuildContext, df: Any, models: dict[str, Any]) -> list[StreamPart]:
    t = _t(df)
    z = np.column_stack([_col(df, "v_left"), _col(df, "v_right")])
    return [(t, ["wheels"] * len(t), z)]


def _imu_bias(ctx: BuildContext) -> tuple[tuple[float, float], float]:
    m = ctx.motion_params
    return m["accel_bias"], m["gyro_bias"]


def _imu(ctx: BuildContext, df: Any, models: dict[str, Any]) -> list[StreamPart]:
    ab, gb = _imu_bias(ctx)
    z = np.column_stack([_col(df, "ax") - ab[0], _col(df, "ay") - ab[1], _col(df, "gz") - gb])
    t = _t(df)
    return [(t, ["imu"] * len(t), z)]


TABLE_BUILDERS: dict[str, TableBuilder] = {
    "uwb_range": _uwb_range,
    "uwb_tdoa": _uwb_tdoa,
    "qr": _qr,
    "rssi": _rssi,
    "baro": _baro,
    "odometry": _odometry,
    "wheels": _wheels,
    "imu": _imu,
}
"""Log table -> builder of its sensor models and stream part."""


# ---- kind-specific tables


def _ctrv_odometry(ctx: BuildContext, df: Any, models: dict[str, Any]) -> list[StreamPart]:
    """Odometry as a measurement of the (v, omega) states."""
    models["odometry"] = WheelOdometry(
        state_dim=ctx.n,
        v_index=3,
        omega_index=4,
        noise_v=Gaussian1D(ctx.cfg.motion.odometry_sigma_v),
        noise_omega=Gaussian1D(ctx.cfg.motion.odometry_sigma_omega),
    )
    return _odometry(ctx, df, models)


def _ctrv_gyro(ctx: BuildContext, df: Any, models: dict[str, Any]) -> list[StreamPart]:
    """The z gyro as a measurement of the turn-rate state."""
    _, gb = _imu_bias(ctx)
    sig = ctx.motion_params["gyro_sigma"]
    models["gyro"] = Gyro(state_dim=ctx.n, omega_index=4, noise=Gaussian1D(sig, bias=gb))
    t = _t(df)
    return [(t, ["gyro"] * len(t), _col(df, "gz")[:, None])]


def lever_arm(ctx: BuildContext) -> Array:
    """Antenna in the body frame (m): ``motion.lever_arm``, else meta.toml's
    ``tag_lever_arm``, else zero."""
    if ctx.cfg.motion.lever_arm is not None:
        return np.asarray(ctx.cfg.motion.lever_arm, dtype=np.float64)
    meta = ctx.log.meta.get("tag_lever_arm")
    if isinstance(meta, list) and len(meta) == 3 and all(_is_real(v) for v in meta):
        return np.asarray([float(v) for v in meta], dtype=np.float64)
    return np.zeros(3)


def _tdoa3d(ctx: BuildContext, df: Any, models: dict[str, Any]) -> list[StreamPart]:
    """TDOA of the antenna at the lever arm, on the inertial 3-D state."""
    keys, pa, pb = _pair_keys(df)
    anchors = ctx.anchors
    lever = lever_arm(ctx)
    ctx.extra["lever_arm"] = lever.tolist()
    es = bool(ctx.extra.get("error_state", False))
    for key, a, b in dict.fromkeys(zip(keys, pa, pb, strict=True)):
        models[f"uwb_tdoa/{key}"] = _tdoa_bias_model(
            ctx,
            key,
            functools.partial(Tdoa3D, anchors[a], anchors[b], lever, error_state=es),
        )
    return [sigma_part(_t(df), [f"uwb_tdoa/{k}" for k in keys], _col(df, "tdoa_m")[:, None], df)]


def _imu3d(ctx: BuildContext, df: Any, models: dict[str, Any]) -> list[StreamPart]:
    """The 6-axis IMU as control ``[f_b, omega_b]``, averaged to ``motion.control_rate_hz``."""
    need = ["ax", "ay", "az", "gx", "gy", "gz"]
    miss = [c for c in need if c not in df.columns]
    if miss:
        raise DataError(
            f"imu: motion 'inertial3d' needs the 6-axis IMU columns {need}; the imu table "
            f"lacks {miss}"
        )
    t = _t(df)
    acc = np.column_stack([_col(df, c) for c in need[:3]])
    gyr = np.column_stack([_col(df, c) for c in need[3:]])
    rate = float(ctx.cfg.motion.control_rate_hz) or float(ctx.extra["imu_rate_hz"])
    tu, u = imu_controls(t, acc, gyr, rate)
    ctx.extra["control_rate_hz"] = rate
    return [(tu, ["imu"] * len(tu), u)]


# --------------------------------------------------------------------------------------------
# TDOA pair-bias states
# --------------------------------------------------------------------------------------------


def tdoa_bias_pairs(ctx: BuildContext) -> tuple[list[str], str]:
    """The TDOA pairs that get a bias state, and why (``bias.uwb_tdoa``; for ``run.toml``).

    ``"auto"``: every pair of the ``uwb_tdoa`` table when the run uses it, the filter is not
    the grid (whose state is the position only; it marginalises its own pair biases,
    :func:`grid_range_bias`), no noise file / noise model gives the pair biases
    (:attr:`~roboloc.pipeline.noise.ResolvedNoise.bias_given`: per-pair entries; a kind-level
    entry does not) and the run is 2-D (on the 3-D UTIL flight the pair biases were measured
    to cost accuracy, docs/robust.md; the particle filter takes them since 10 seeds of
    paper_lab with them were 0.043 -> 0.022 m, docs/accuracy.md);
    ``true`` / ``false`` force it (``true`` works in 3-D, the inertial kind included).

    Raises
    ------
    ConfigError
        ``bias.uwb_tdoa = true`` without ``uwb_tdoa`` in the sensors, or with the grid.
    """
    mode = ctx.cfg.bias.uwb_tdoa
    if mode is False:
        return [], "config"
    if mode == "consider":
        return _tdoa_consider_pairs(ctx), "consider"
    forced = mode is True
    if "uwb_tdoa" not in ctx.sensors:
        if forced:
            raise ConfigError("bias.uwb_tdoa: needs 'uwb_tdoa' in sensors")
        return [], "auto: no uwb_tdoa"
    if ctx.cfg.filter == "grid":
        if forced:
            raise ConfigError(
                "bias.uwb_tdoa: the grid filter's state must be the position only; use ekf, "
                "ukf or pf for bias estimation"
            )
        return [], "auto: the grid filter's state is the position only"
    if not forced and "uwb_tdoa" in ctx.noise.bias_given:
        return [], "auto: the noise file gives the biases"
    if not forced and ctx.dims == 3:
        # measured on the UTIL flight (docs/robust.md "TDOA pair biases"): free pair biases
        # absorb the weakly observed height and cost accuracy (0.22 -> 0.53 m with the IMU)
        return [], "auto: off in 3-D (docs/robust.md)"
    return table_ids(
        ctx.log, "uwb_tdoa"
    ), "config" if forced else "auto: no noise file gives the pair biases"


def _tdoa_consider_pairs(ctx: BuildContext) -> list[str]:
    """Every pair of the ``uwb_tdoa`` table for ``bias.uwb_tdoa = "consider"`` (Schmidt
    consider states, :class:`~roboloc.filters.eskf.ErrorStateEKF` ``consider``).

    Raises
    ------
    ConfigError
        Without ``uwb_tdoa`` in the sensors, or when the filter is not the error-state EKF
        (``filter = "ekf"``, ``motion.kind = "inertial3d"``, ``motion.error_state = true``).
    """
    if "uwb_tdoa" not in ctx.sensors:
        raise ConfigError("bias.uwb_tdoa = 'consider': needs 'uwb_tdoa' in sensors")
    cfg = ctx.cfg
    if cfg.filter != "ekf" or ctx.kind != "inertial3d" or not resolved_error_state(ctx):
        raise ConfigError(
            "bias.uwb_tdoa = 'consider': needs the error-state EKF (filter 'ekf', motion.kind "
            f"'inertial3d', motion.error_state true), got filter {cfg.filter!r}, motion.kind "
            f"{ctx.kind!r}, error_state {cfg.motion.error_state!r}"
        )
    return table_ids(ctx.log, "uwb_tdoa")


def _with_tdoa_bias(build: Callable[[BuildContext], tuple[Any, list[str]]]) -> Any:
    """``build`` followed by the TDOA pair-bias states of :func:`tdoa_bias_pairs`: the motion
    gets one random walk per pair appended (:class:`RangeBiasMotion`, intensity
    ``bias.range_walk``), named ``b_<a>-<b>``; ``ctx.extra`` records the pairs and the index
    of the first (the TDOA table builders read it)."""

    @functools.wraps(build)
    def wrapped(ctx: BuildContext) -> tuple[Any, list[str]]:
        motion, names = build(ctx)
        pairs, why = tdoa_bias_pairs(ctx)
        if not pairs:
            return motion, names
        n0 = int(motion.dim)
        ctx.extra.update(tdoa_bias_pairs=list(pairs), tdoa_bias_from=why, tdoa_bias_index=n0)
        b = ctx.cfg.bias
        if why == "consider":
            # stationary Gauss-Markov pair biases, the Schmidt filter's consider states
            sd0 = float(b.tdoa_sigma) or float(b.range_sigma0)
            unknown = sorted(set(b.tdoa_pair_sigma) - set(pairs))
            if unknown:
                raise ConfigError(
                    f"bias.tdoa_pair_sigma: pairs {unknown} are not in the uwb_tdoa table "
                    f"(pairs {list(pairs)})"
                )
            sds = tuple(float(b.tdoa_pair_sigma.get(p, sd0)) for p in pairs)
            k = len(pairs)
            ctx.extra.update(
                tdoa_consider=(n0, n0 + k),
                tdoa_tau=float(b.tdoa_tau),
                tdoa_sigma=dict(zip(pairs, sds, strict=True)),
            )
            gm = GaussMarkovBiasMotion(motion, (float(b.tdoa_tau),) * k, sds)
            return gm, [*names, *(f"b_{p}" for p in pairs)]
        aug = RangeBiasMotion(motion, len(pairs), bias_walk(ctx.cfg, motion))
        return aug, [*names, *(f"b_{p}" for p in pairs)]

    return wrapped


def _tdoa_bias_model(ctx: BuildContext, key: str, make: Callable[..., Any]) -> Any:
    """The TDOA model of pair ``key``: ``make(state_dim=n, noise=...)`` on the full state, or, when
    the run carries TDOA bias states, ``make`` on the state before them wrapped as a
    :class:`BiasedTdoa` on the pair's bias state.

    The pair's configured (known) bias stays in the sensor's noise; the state is the unknown
    remainder. Its prior mean comes from :func:`roboloc.pipeline.prior.full_prior`'s ``b_``
    branch (the ``uwb_range`` noise mean), which is subtracted here so that the prior
    prediction is the configured one whatever ``sensor.uwb_range.bias`` is. With
    ``sensor.uwb_tdoa.sigma = "auto"`` a pair with an estimated bias state takes
    ``auto_sigma_with_bias_states`` as its sigma (docs/run.md "Online bias estimation").
    """
    pairs = ctx.extra.get("tdoa_bias_pairs")
    if not pairs:
        # the 2-D grid marginalises a bias per pair (RangeBias): a pair with a bias as well
        grid_bias = ctx.cfg.filter == "grid" and _grid_marginalises_biases(ctx)
        fam = ctx.noise.with_bias_state if grid_bias else ctx.noise.of
        return make(state_dim=ctx.n, noise=fam("uwb_tdoa", key))
    n0 = int(ctx.extra["tdoa_bias_index"])
    consider = "tdoa_consider" in ctx.extra
    # an estimated pair-bias state carries the slow NLOS part: sigma = "auto" takes its
    # smaller white sigma (ResolvedNoise.with_bias_state); consider states are never
    # estimated, so their pairs keep the white noise of a pair without one
    nz = ctx.noise.of("uwb_tdoa", key) if consider else ctx.noise.with_bias_state("uwb_tdoa", key)
    # consider states are zero-mean Gauss-Markov biases (their prior mean decays): no shift
    shift = 0.0 if consider else float(ctx.noise.of("uwb_range", key).mean)
    if shift != 0.0:
        nz = relocate(nz, float(nz.mean) - shift)
    return BiasedTdoa(make(state_dim=n0, noise=nz), n0 + list(pairs).index(key), ctx.n)


MOTION_KINDS: dict[str, MotionKind] = {
    k.name: dataclasses.replace(k, build=_with_tdoa_bias(k.build))
    for k in (
        MotionKind("constant_velocity", _cv),
        MotionKind("random_walk", _rw, filters=("kf", "ekf", "ukf", "pf", "grid")),
        MotionKind("unicycle", _unicycle, control="odometry", dims=(2,)),
        MotionKind("differential_drive", _diff_drive, control="wheels", dims=(2,)),
        MotionKind("inertial", _inertial, control="imu", dims=(2,)),
        MotionKind(
            "ctrv",
            _ctrv,
            measured=("imu", "odometry"),
            dims=(2,),
            tables={"odometry": _ctrv_odometry, "imu": _ctrv_gyro},
        ),
        MotionKind(
            "inertial3d",
            _inertial3d,
            control="imu",
            dims=(3,),
            filters=("ekf", "ukf", "pf"),
            tables={"uwb_tdoa": _tdoa3d, "imu": _imu3d},
            needs_u0=True,
            needs_heading=True,
        ),
    )
}
"""``motion.kind`` -> :class:`MotionKind`."""

if set(MOTION_KINDS) | {"auto"} != set(MOTIONS):  # pragma: no cover - registry / schema drift
    raise AssertionError(f"motion kinds {sorted(MOTION_KINDS)} differ from the schema {MOTIONS}")


# --------------------------------------------------------------------------------------------
# sensors, motion, stream
# --------------------------------------------------------------------------------------------


def select_sensors(cfg: RunConfig, log: Log) -> list[str]:
    """The log tables a run uses (``sensors``, else every sensor table; grid: no controls).

    Raises
    ------
    DataError
        A requested table the log lacks; an empty table.
    ConfigError
        Only control tables.
    """
    present = [k for k in SENSOR_TABLES if k in log.tables]
    if cfg.sensors:
        for s in cfg.sensors:
            if s not in log.tables:
                raise DataError(
                    f"sensors: {s!r} requested but the log has no {s!r} table; it has "
                    f"{sorted(set(log.tables))} (sensor tables {present})"
                )
        chosen = list(cfg.sensors)
    else:
        chosen = present
        if cfg.filter == "grid":
            chosen = [k for k in chosen if k in MEASUREMENT_TABLES]
    if not chosen:
        raise DataError(f"sensors: the log has no sensor table; it has {sorted(log.tables)}")
    if not any(k in MEASUREMENT_TABLES for k in chosen):
        raise ConfigError(
            f"sensors: {chosen} are control inputs only; add a measurement "
            f"({list(MEASUREMENT_TABLES)}) to correct the dead reckoning"
        )
    for k in chosen:
        if log.tables[k].shape[0] == 0:
            raise DataError(f"sensors: table {k!r} of the log is empty")
    return chosen


def _auto_kind(cfg: RunConfig, controls: list[str], dims: int, heading_from_data: bool) -> str:
    if cfg.filter == "grid":
        return "random_walk"
    unknown_heading = cfg.prior.heading_sigma > HEADING_KNOWN and not heading_from_data
    for kind in MOTION_KINDS.values():  # the first kind driven by a selected control
        if kind.control is not None and kind.control in controls and dims in kind.dims:
            if kind.needs_heading and unknown_heading and not cfg.sensors:
                logger.warning(
                    "%s: not used. Motion %r needs the start heading (prior.heading_sigma <= "
                    "%.3g rad, got %.3g), and the data did not give it (a fit needs ranges or "
                    "position fixes while the %s dead-reckons from rest); running "
                    "constant_velocity. Set prior.heading and prior.heading_sigma (run config) "
                    "to use it",
                    kind.control,
                    kind.name,
                    HEADING_KNOWN,
                    cfg.prior.heading_sigma,
                    kind.control,
                )
                continue
            return kind.name
    return "constant_velocity"


def resolve_motion(
    cfg: RunConfig, sensors: list[str], dims: int, *, heading_from_data: bool = False
) -> MotionKind:
    """The motion kind of a run (``auto``: grid -> random walk; else the kind driven by the
    selected control table -- odometry -> unicycle, wheels -> differential drive, imu ->
    inertial (2-D) / inertial3d (3-D); no control -> constant velocity).

    ``heading_from_data``: the start heading is known from the data
    (:func:`roboloc.pipeline.prior.heading_from_imu_3d`), so a kind that needs it runs
    although ``prior.heading_sigma`` says unknown.

    With ``sensors = []`` (every table of the log) control tables the kind does not use are
    left out by :func:`drop_unused_controls` instead of refused.

    Raises
    ------
    ConfigError
        A control table without its motion, a motion without its control, a planar motion
        with ``dims = 3``, a motion the filter cannot run.
    """
    controls = [s for s in sensors if s in CONTROL_TABLES]
    name = cfg.motion.kind
    if name == "auto":
        name = _auto_kind(cfg, controls, dims, heading_from_data)
    kind = MOTION_KINDS[name]
    if kind.needs_heading and cfg.prior.heading_sigma > HEADING_KNOWN and not heading_from_data:
        raise ConfigError(
            f"prior.heading_sigma: motion {name!r} needs the start heading to within "
            f"{HEADING_KNOWN:.3g} rad (the 3-D attitude filter cannot start from an unknown "
            f"heading), got {cfg.prior.heading_sigma!r}; set prior.heading and "
            "prior.heading_sigma, or choose motion.kind = 'constant_velocity'"
        )
    if dims not in kind.dims:
        what = "planar" if kind.dims == (2,) else "3-D"
        raise ConfigError(
            f"dims: motion {name!r} is {what}; expected dims = "
            f"{' or '.join(map(str, kind.dims))}, got {dims}"
        )
    if kind.measured:
        wrong = [c for c in controls if c not in kind.measured]
        if wrong:
            raise ConfigError(
                f"sensors: motion {name!r} measures (v, omega) with {list(kind.measured)}; "
                f"{wrong} cannot be used with it (use motion.kind = 'differential_drive')"
            )
    else:
        needed = kind.control
        if needed is not None and needed not in sensors:
            raise ConfigError(
                f"motion.kind: {name!r} is driven by the {needed!r} table as control input; "
                f"add {needed!r} to sensors (selected: {sensors})"
            )
        unused = [c for c in controls if c != needed]
        if unused and cfg.sensors:
            alt = [k.name for k in MOTION_KINDS.values() if k.control in unused]
            raise ConfigError(
                f"sensors: {unused} are control inputs, but motion {name!r} takes "
                f"{'no control' if needed is None else repr(needed)}; remove them or choose "
                f"motion.kind = {', '.join(repr(k) for k in alt)}"
            )
    if cfg.filter == "grid" and "grid" not in kind.filters:
        raise ConfigError(
            f"motion.kind: the grid filter needs the position-only random walk (its cells span "
            f"the whole state, so the state must be low-dimensional), got {name!r}"
        )
    if cfg.filter not in kind.filters and cfg.filter != "kf":
        raise ConfigError(
            f"filter: motion {name!r} runs with {list(kind.filters)}, got {cfg.filter!r}"
        )
    return kind


def drop_unused_controls(cfg: RunConfig, sensors: list[str], kind: MotionKind) -> list[str]:
    """``sensors`` without the control tables ``kind`` neither is driven by nor measures,
    when the config selected every table of the log (``sensors = []``); logged."""
    if cfg.sensors:
        return sensors
    keep = [
        s for s in sensors if s not in CONTROL_TABLES or s == kind.control or s in kind.measured
    ]
    if len(keep) != len(sensors):
        logger.info(
            "sensors: motion %r does not use the control tables %s; left out",
            kind.name,
            [s for s in sensors if s not in keep],
        )
    return keep


def build_sensors(ctx: BuildContext, kind: MotionKind) -> tuple[dict[str, Any], list[StreamPart]]:
    """Sensor models by name and the stream parts of every selected table."""
    models: dict[str, Any] = {}
    parts: list[StreamPart] = []
    for tab in ctx.sensors:
        builder = kind.tables.get(tab, TABLE_BUILDERS[tab])
        parts.extend(builder(ctx, ctx.log.tables[tab], models))
    return models, parts


def tie_rank_for(filter_name: str) -> Mapping[str, int]:
    """The tie order of a run's stream (:func:`roboloc.core.stream.tie_ranks`): the particle
    filter, the one stochastic filter of ``filter``, keeps table order."""
    return tie_ranks(filter_name == "pf" and ParticleFilter.stochastic)


def merge_stream(parts: list[StreamPart], ties: Mapping[str, int] | None = None) -> Stream:
    """One time-ordered stream; ties by ``ties`` (default
    :data:`roboloc.core.stream.TIE_RANK`; kinds not in it rank 2), then table order, then row
    order (built by columns)."""
    ranks = TIE_RANK if ties is None else ties
    t_all = np.concatenate([p[0] for p in parts])
    rank = np.concatenate(
        [np.full(p[0].shape[0], tie_rank(p[1][0], ranks) if p[1] else 2) for p in parts]
    )
    order = np.lexsort((rank, t_all))  # by time, then tie rank; stable within a rank
    names: list[str] = []
    for _, nm, _ in parts:
        names.extend(nm)
    uniq = list(dict.fromkeys(names))
    code_of = {n: i for i, n in enumerate(uniq)}
    codes = np.fromiter((code_of[n] for n in names), dtype=np.int64, count=len(names))
    m = max(int(p[2].shape[1]) for p in parts)
    z = np.full((t_all.shape[0], m), np.nan)
    width = np.empty(t_all.shape[0], dtype=np.int64)
    sig = np.full(t_all.shape[0], np.nan)  # per-row sigma (sigma_part), NaN = none
    row = 0
    for part in parts:
        zz = part[2]
        k, w = zz.shape
        z[row : row + k, :w] = zz
        width[row : row + k] = w
        ps = getattr(part, "sigma", None)
        if ps is not None:
            sig[row : row + k] = ps
        row += k
    return Stream.from_arrays(
        t_all[order], codes[order], z[order], names=uniq, width=width[order], sigmas=sig[order]
    )


def grid_for(ctx: BuildContext, prior: Gaussian) -> Grid:
    """Grid cells: ``grid.bounds``, else the bounding box of the anchors / beacons / QR fixes
    used and the prior mean, grown by ``grid.margin``."""
    cfg, log, d = ctx.cfg, ctx.log, ctx.dims
    if cfg.grid.bounds is not None:
        lo = np.array([b[0] for b in cfg.grid.bounds])
        hi = np.array([b[1] for b in cfg.grid.bounds])
    else:
        used: set[str] = set()
        for tab, cols in (
            ("uwb_range", ("anchor_id",)),
            ("uwb_tdoa", ("anchor_a", "anchor_b")),
            ("rssi", ("beacon_id",)),
        ):
            if tab in ctx.sensors:
                for c in cols:
                    used |= set(log.tables[tab][c].astype(str))
        anchors = ctx.anchors
        pts: list[Any] = [anchors[a][:d] for a in sorted(used) if a in anchors]
        if "qr" in ctx.sensors:
            q = log.tables["qr"]
            pts.extend(np.column_stack([_col(q, c) for c in _pos_names(d)]))
        pts.append(prior.mean[:d])
        P = np.asarray(pts)
        lo = P.min(axis=0) - cfg.grid.margin
        hi = P.max(axis=0) + cfg.grid.margin
        hi = np.where(hi - lo < cfg.grid.resolution, lo + cfg.grid.resolution, hi)
    return Grid.regular(lo, hi, cfg.grid.resolution)


def _kf(ctx: BuildContext, motion: Any, models: Mapping[str, Any], prior: Gaussian) -> Any:
    bad = [k for k, s in models.items() if not getattr(s, "is_linear", False)]
    if not motion.is_linear or bad:
        what = f"motion {ctx.kind!r}" if not motion.is_linear else f"sensors {bad[:3]}"
        raise ConfigError(
            f"filter: 'kf' needs linear models, but {what} "
            f"{'is' if not motion.is_linear else 'are'} non-linear; use 'ekf' or 'ukf'"
        )
    return KalmanFilter(**gaussian_options(ctx, models, prior))


def _base_motion(motion: Any) -> Any:
    """The innermost motion under any bias augmentations (``.base`` chain)."""
    while not hasattr(motion, "state_names") and hasattr(motion, "base"):
        motion = motion.base
    return motion


def _ekf(ctx: BuildContext, motion: Any, models: Mapping[str, Any], prior: Gaussian) -> Any:
    if getattr(_base_motion(motion), "error_state", False):
        c = ctx.extra.get("tdoa_consider")
        mode = {"consider": c, "consider_mode": ctx.cfg.bias.tdoa_consider} if c else {}
        return ErrorStateEKF(**gaussian_options(ctx, models, prior), **mode)
    return ExtendedKalmanFilter(
        **gaussian_options(ctx, models, prior),
        **reacquire_option(ctx, models),
        **jump_option(ctx, models),
    )


def takes_jumps(cfg: Any, motion: Any) -> bool:
    """Whether the run's filter takes the bias jumps (``bias.jump_time`` > 0; the EKF on a
    motion that is not error-state, the UKF, the particle filter; :func:`jump_choice`)."""
    if float(getattr(cfg.bias, "jump_time", 0.0)) <= 0.0:
        return False
    if cfg.filter in ("ukf", "pf"):
        return True
    return cfg.filter == "ekf" and not getattr(_base_motion(motion), "error_state", False)


def bias_walk(cfg: Any, motion: Any) -> float:
    """The random-walk intensity of the range / pair bias states (m/sqrt(s)):
    ``bias.jump_walk`` (the walk between jumps) for a filter that takes the bias-jump mixture
    (:func:`takes_jumps`), else ``bias.range_walk`` (a walk that stands for the jumps too)."""
    b = cfg.bias
    return float(b.jump_walk) if takes_jumps(cfg, motion) else float(b.range_walk)


def jump_option(ctx: BuildContext, models: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """``{"jump": BiasJump}`` of the EKF / UKF with ``bias.jump_time`` > 0 and a sensor with a
    bias state, else ``{}`` (:func:`jump_choice`)."""
    spec, why = jump_choice(ctx, models)
    if spec is None:
        logger.info("bias jumps %s", why)
        return {}
    return {"jump": spec}


def jump_choice(
    ctx: BuildContext, models: Mapping[str, Any] | None = None
) -> tuple[BiasJump | None, str]:
    """The run's bias-jump mixture and why (:class:`~roboloc.filters.robust.BiasJump`):
    prior probability 1 - exp(-dt / ``bias.jump_time``) per measurement, dt the median over
    the biased sensors of the median interval between their measurements in the log; jump
    variance ``bias.reacquire_sigma ** 2`` (``bias.range_sigma0 ** 2`` when that is 0)."""
    b = ctx.cfg.bias
    tau = float(getattr(b, "jump_time", 0.0))
    if tau <= 0.0:
        return None, "off (bias.jump_time = 0)"
    names = [nm for nm, m in (models or {}).items() if bias_index_of(m) is not None]
    if not names:
        return None, "off: no sensor with a bias state"
    dts = [d for d in _median_intervals(ctx.log, names) if np.isfinite(d) and d > 0.0]
    if not dts:
        return None, "off: no biased sensor with two measurements"
    dt = float(np.median(dts))
    prob = float(-np.expm1(-dt / tau))
    sd = float(getattr(b, "reacquire_sigma", 0.0)) or float(b.range_sigma0)
    # the LOS / NLOS mode is the EKF / UKF update's (the particle filter samples the jumps)
    scale = float(getattr(b, "nlos_scale", 0.0)) if ctx.cfg.filter in ("ekf", "ukf") else 0.0
    gate, p0 = float(getattr(b, "nlos_gate", 0.99)), float(getattr(b, "nlos_prior", 0.1))
    mode = (
        f"; LOS / NLOS mode per link, NLOS excess exponential with mean {scale:g} m "
        f"(nlos_gate {gate:g}, nlos_prior {p0:g})"
        if scale > 0.0
        else ""
    )
    return BiasJump(prob, sd * sd, scale, gate, p0), (
        f"jump probability {prob:.3g} per measurement (median interval {dt:.3g} s, "
        f"jump_time {tau:g} s), jump sd {sd:g} m{mode}"
    )


def _median_intervals(log: Any, sensors: Sequence[str]) -> list[float]:
    """The median time between consecutive measurements of each of ``sensors`` (``kind/id``;
    a pair id ``a-b`` for TDOA) in ``log``, NaN for one with fewer than two; one grouping pass
    per table."""
    by_kind: dict[str, dict[str, float]] = {}
    out = []
    for sensor in sensors:
        kind, _, sid = sensor.partition("/")
        if kind not in by_kind:
            by_kind[kind] = _table_intervals(log, kind)
        out.append(by_kind[kind].get(sid, float("nan")))
    return out


def _table_intervals(log: Any, kind: str) -> dict[str, float]:
    """Sensor id -> median interval between its measurements in table ``kind`` ("" for a table
    without ids)."""
    if kind not in log.tables:
        return {}
    df = log.tables[kind]
    if kind == "uwb_tdoa":
        key = df["anchor_a"].astype(str) + "-" + df["anchor_b"].astype(str)
    elif "anchor_id" in df.columns:
        key = df["anchor_id"].astype(str)
    else:
        key = pd.Series("", index=df.index)
    out = {}
    for sid, t in df["t"].groupby(key):
        tt = np.sort(t.to_numpy(dtype=np.float64))
        out[str(sid)] = float(np.median(np.diff(tt))) if tt.shape[0] >= 2 else float("nan")
    return out


def reacquire_option(ctx: BuildContext, models: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """``{"reacquire": BiasReacquire}`` of the EKF / UKF / PF with ``bias.reacquire_after`` > 0
    (variance ``bias.reacquire_sigma ** 2``, ``bias.range_sigma0 ** 2`` when that is 0), else
    ``{}`` (docs/robust.md "Bias re-acquisition"; :func:`reacquire_choice`)."""
    spec, why = reacquire_choice(ctx, models)
    if spec is None:
        logger.info("bias re-acquisition %s", why)
        return {}
    return {"reacquire": spec}


def reacquire_choice(
    ctx: BuildContext, models: Mapping[str, Any] | None = None
) -> tuple[BiasReacquire | None, str]:
    """The run's bias re-acquisition and why, as ``run.toml`` records it
    (``resolved.bias_reacquire``).

    With the run's sensor ``models`` given, there is none when fewer than ``dims + 2``
    sensors carry a bias state (:func:`~roboloc.models.augment.bias_index_of`): re-opening one
    bias then leaves at most ``dims`` biased measurements for ``dims`` position unknowns, no
    redundancy to tell a jumped bias from a wrong position, and the re-opened bias absorbs the
    position error (four anchors in 3-D: the two-heights lab's range-only 3-D runs)."""
    b = ctx.cfg.bias
    k = int(getattr(b, "reacquire_after", 0))
    if k <= 0:
        return None, "off (bias.reacquire_after = 0)"
    if models is not None:
        nb = sum(bias_index_of(m) is not None for m in models.values())
        if nb < int(ctx.dims) + 2:
            return None, (
                f"off: {nb} sensors with a bias state in {int(ctx.dims)}-D; it needs >= "
                f"{int(ctx.dims) + 2} (no redundancy to tell a jumped bias from a wrong position)"
            )
    sd = float(getattr(b, "reacquire_sigma", 0.0)) or float(b.range_sigma0)
    return BiasReacquire(k, sd * sd), (
        f"after {k} consecutive gated measurements of one bias state, {sd * sd:g} m^2 added"
    )


def gaussian_options(
    ctx: BuildContext, models: Mapping[str, Any], prior: Gaussian
) -> dict[str, Any]:
    """``robust`` and ``divergence`` of the KF / EKF / UKF / ESKF (docs/robust.md).

    ``robust``: a :class:`~roboloc.filters.robust.StudentT` per measurement kind with
    ``[sensor.<kind>] robust = "student_t"``. ``divergence``: the ``[divergence]`` checks on
    the position entries; ``max_sd = 0`` is twice the diagonal of the bounding box of the
    anchors in use (none without anchors); ``reinit`` re-initialises from the multilateration
    of the recent ranges (position), the rest of the state from the run's prior.
    """
    cfg = ctx.cfg
    robust = {
        kind: StudentT(sc.robust_dof, sc.robust_iterations)
        for kind, sc in cfg.sensor.items()
        if sc.robust == "student_t" and kind in ctx.sensors
    }
    return {"robust": robust, "divergence": divergence_check(ctx, models, prior)}


def divergence_check(
    ctx: BuildContext, models: Mapping[str, Any], prior: Gaussian, window: int | None = None
) -> DivergenceCheck:
    """The run's ``[divergence]`` checks (:class:`~roboloc.filters.robust.DivergenceCheck`).

    ``max_sd = 0`` is twice the diagonal of the bounding box of the anchors in use (none
    without anchors). The bias limits: every range-bias state within ``[b0 + bias_min, b0 +
    bias_max]`` of its prior mean b0, every TDOA pair-bias state within ``b0 +- (bias_max -
    bias_min)``. ``reinit`` re-initialises from the multilateration of the recent ranges
    (position), the rest of the state from the run's prior. ``window`` overrides
    ``divergence.window`` (the particle filter takes 0: its in-kernel recovery watches the
    gate).
    """
    d = ctx.dims
    dv = ctx.cfg.divergence
    max_sd = float(dv.max_sd)
    if max_sd <= 0.0:
        used = [a for m in models.values() for a in _anchors_of(m)]
        if used:
            pts = np.asarray(used)[:, :d]
            max_sd = 2.0 * float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))
        max_sd = max_sd if max_sd > 0.0 else math.inf
    has_ranges = any(type(getattr(m, "base", m)).__name__ == "UwbRange" for m in models.values())
    lim: dict[int, tuple[float, float]] = {}
    span = float(dv.bias_max) - float(dv.bias_min)
    for m in models.values():
        i = bias_index_of(m)
        if i is None or i in lim:
            continue
        b0 = float(prior.mean[i])
        if isinstance(m, BiasedTdoa):
            lim[i] = (b0 - span, b0 + span)
        else:
            lim[i] = (b0 + float(dv.bias_min), b0 + float(dv.bias_max))
    idx = sorted(lim)
    return DivergenceCheck(
        window=dv.window if window is None else int(window),
        nis_prob=dv.nis_prob,
        max_sd=max_sd,
        sd_indices=tuple(range(d)),
        reinit=multilateration_reinit(models, prior) if dv.reinit and has_ranges else None,
        reinit_window=dv.reinit_window,
        reinit_nis=dv.reinit_nis,
        bias_indices=tuple(idx),
        bias_low=tuple(lim[i][0] for i in idx),
        bias_high=tuple(lim[i][1] for i in idx),
    )


def _anchors_of(model: Any) -> list[Array]:
    """The anchor positions a sensor model ranges to (empty for other sensors)."""
    base = getattr(model, "base", model)
    out = []
    for attr in ("anchor", "anchor_a", "anchor_b"):
        a = getattr(base, attr, None)
        if a is not None:
            out.append(np.asarray(a, dtype=np.float64))
    return out


def _pf(ctx: BuildContext, motion: Any, models: Mapping[str, Any], prior: Gaussian) -> Any:
    pc = ctx.cfg.particles
    return ParticleFilter(
        pc.n_particles,
        pc.resampler,
        pc.ess_threshold,
        angle_indices=tuple(getattr(motion, "angle_indices", ())),
        regularize=bool(getattr(pc, "regularize", True)),
        recover_after=int(getattr(pc, "recover_after", 0)),
        progressive_ess=float(getattr(pc, "progressive_ess", 0.0)),
        recover_sd=pf_recover_sd(motion, int(prior.mean.shape[0])),
        **reacquire_option(ctx, models),
        **jump_option(ctx, models),
        divergence=divergence_check(ctx, models, prior, window=0),
    )


#: Divergence recovery of the particle filter: standard deviation added per state name.
_PF_RECOVER_SD = {"x": 1.0, "y": 1.0, "z": 0.5, "vx": 0.5, "vy": 0.5, "vz": 0.3, "yaw": 0.5}


def pf_recover_sd(motion: Any, n: int) -> tuple[float, ...]:
    """Per-state broadening of a lost particle set (:data:`_PF_RECOVER_SD` by state name;
    0 for the bias states and unnamed entries)."""
    base = _base_motion(motion)
    names = list(getattr(base, "state_names", ()) or ())
    sd = [_PF_RECOVER_SD.get(str(nm), 0.0) for nm in names[:n]]
    return tuple(sd + [0.0] * (n - len(sd)))


FILTER_KINDS: dict[str, Callable[[BuildContext, Any, Mapping[str, Any], Gaussian], Any]] = {
    "kf": _kf,
    "ekf": _ekf,
    "ukf": lambda ctx, motion, models, prior: UnscentedKalmanFilter(
        **gaussian_options(ctx, models, prior),
        **reacquire_option(ctx, models),
        **jump_option(ctx, models),
    ),
    "pf": _pf,
    "grid": lambda ctx, motion, models, prior: GridFilter(
        grid_for(ctx, prior), range_bias=grid_range_bias(ctx)
    ),
}
"""``filter`` -> builder ``(ctx, motion, sensor models, prior) -> filter``."""


def _grid_marginalises_biases(ctx: BuildContext) -> bool:
    """Whether the grid of this run holds :class:`RangeBias` biases (on, and its axes no more
    than ``RangeBias.max_dims``)."""
    rb = grid_range_bias(ctx)
    return rb is not None and int(ctx.dims) <= rb.max_dims


def grid_range_bias(ctx: BuildContext) -> RangeBias | None:
    """The grid's online range biases with the run's ``bias.range_sigma0`` and
    ``bias.range_walk``, as the Gaussian filters' bias states have (the random walk keeps
    time-varying NLOS errors consistent: paper_lab 2-D UWB, 20 runs, NEES in bounds 0.72 with
    a static bias, 0.88 with the walk of 0.05 m/sqrt(s); corridor 0.33 -> 0.97).

    The switch is the Gaussian filters' ``bias.uwb_range``: ``false``, or ``"auto"`` with a
    noise file that gives the ``uwb_range`` biases (``ResolvedNoise.bias_given``), gives None
    (the noise model's own means are then the biases)."""
    mode = ctx.cfg.bias.uwb_range
    if mode is False:
        return None
    if mode == "auto" and "uwb_range" in ctx.noise.bias_given:
        return None
    return RangeBias(sigma0=float(ctx.cfg.bias.range_sigma0), walk=float(ctx.cfg.bias.range_walk))


def build_filter(ctx: BuildContext, motion: Any, models: Mapping[str, Any], prior: Gaussian) -> Any:
    """The configured filter for a built model (see :data:`FILTER_KINDS`)."""
    return FILTER_KINDS[ctx.cfg.filter](ctx, motion, models, prior)
