"""The door: plan a run from a log and a config, run it through the one engine, return it.

:func:`plan_run` resolves the dimension (config, else the log's ``meta.toml``), the sensors,
the motion kind (:data:`~roboloc.pipeline.build.MOTION_KINDS`), the noise
(:func:`~roboloc.pipeline.noise.resolve_noise`), the model, stream, prior and filter;
:func:`localize` runs the plan through :func:`~roboloc.filters.run.run_filter` with the
configured backend and returns an :class:`~roboloc.io.estimate.Estimate` that carries the
resolved model and noise as data; :func:`run_from_cli` is the whole ``roboloc run`` command.
"""

from __future__ import annotations

import dataclasses
import inspect
import logging
import math
import numbers
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from roboloc.calibrate.noisefile import NoiseModel
from roboloc.core.belief import Gaussian
from roboloc.core.model import StateSpaceModel
from roboloc.core.stream import Stream
from roboloc.errors import ConfigError
from roboloc.filters import run_filter
from roboloc.filters.run import can_jump, can_reacquire
from roboloc.io.atomic import check_output_folder
from roboloc.io.estimate import Estimate, write_estimate
from roboloc.io.log import Log, read_log
from roboloc.io.modelspec import model_to_dict
from roboloc.io.text import check_utf8
from roboloc.limits import check_memory, grid_bytes, run_bytes
from roboloc.models.augment import RangeBiasMotion
from roboloc.models.noise import Gaussian1D
from roboloc.pipeline.build import (
    HEADING_KNOWN,
    BuildContext,
    anchor_xyz,
    bias_walk,
    build_filter,
    build_sensors,
    drop_unused_controls,
    error_state_choice,
    jump_choice,
    merge_stream,
    reacquire_choice,
    resolve_motion,
    select_sensors,
    tie_rank_for,
)
from roboloc.pipeline.config import CONTROL_TABLES, MEASUREMENT_TABLES, RunConfig
from roboloc.pipeline.noise import resolve_noise, robust_likelihood, table_ids
from roboloc.pipeline.plausibility import check_log
from roboloc.pipeline.prior import baro_datum_refuted, full_prior, position_prior

__all__ = [
    "PRED_COV_KEPT",
    "RunPlan",
    "build_run",
    "lean_allocator",
    "localize",
    "plan_run",
    "resolve_dims",
    "run_from_cli",
    "run_plan",
]

logger = logging.getLogger(__name__)

Array = NDArray[np.float64]
ProgressFn = Callable[[int, int], None]


@dataclass(frozen=True, eq=False)
class RunPlan:
    """Everything :func:`localize` runs, as built by :func:`plan_run`.

    Attributes
    ----------
    model : StateSpaceModel
    prior : Gaussian
        Belief at the first measurement time (``t0``).
    stream : Stream
    filt : BayesFilter
    gate_prob : dict sensor -> probability
    state_names : tuple of str
    position_columns : tuple of int
    yaw_column : int or None
    resolved : dict
        What ``auto`` choices resolved to, for ``run.toml``.
    config : RunConfig
    t0 : float or None
        Prior time passed to ``run_filter`` (None = the first stream time).
    u0 : ndarray or None
        Control held before the first control measurement (3-D inertial runs).
    build_context : BuildContext
        What the table builders were given (``roboloc.online`` converts live rows with it).
    motion_kind : MotionKind
        The resolved motion kind (its kind-specific table builders).
    """

    model: StateSpaceModel
    prior: Gaussian
    stream: Stream
    filt: Any
    gate_prob: dict[str, float]
    state_names: tuple[str, ...]
    position_columns: tuple[int, ...]
    yaw_column: int | None
    resolved: dict[str, Any]
    config: RunConfig
    t0: float | None = None
    u0: Array | None = field(default=None, repr=False)
    build_context: Any = field(default=None, repr=False)
    motion_kind: Any = field(default=None, repr=False)


def resolve_dims(cfg: RunConfig, log: Log) -> int:
    """A run's position dimension: ``dims`` of the config, else meta.toml's ``dims``, else 2.

    Raises
    ------
    ConfigError
        meta.toml's ``dims`` is not 2 or 3.
    """
    if cfg.dims is not None:
        return int(cfg.dims)
    d = log.meta.get("dims", 2)
    if isinstance(d, bool) or not isinstance(d, numbers.Integral) or int(d) not in (2, 3):
        raise ConfigError(f"meta.toml: key 'dims': expected 2 or 3, got {d!r}")
    return int(d)


#: Anchors whose heights span less than this fraction of their horizontal extent do not
#: observe the tag's height: a range to an anchor in the plane changes with the height only
#: to second order (dz^2 / 2d), and the sign of dz not at all.
FLAT_ANCHORS = 0.02

#: Measurements that fix nothing but the tag's distances to anchors / beacons.
_RANGING = frozenset({"uwb_range", "uwb_tdoa", "rssi"})


def height_unobservable(
    cfg: RunConfig, log: Log, dims: int, sensors: list[str]
) -> tuple[str, float] | None:
    """Why a 3-D run of ``sensors`` cannot observe the tag's height, and the anchors' mean
    height; None when it can.

    Only for a dimension taken from the log (``dims`` not configured): every selected table
    is a ranging one (:data:`_RANGING`: no barometer, position fix or IMU measures height)
    and the anchors of those tables span in height less than :data:`FLAT_ANCHORS` of their
    horizontal extent (LIAS: 8 anchors within 4 mm of 1.044 m over 7 m). :func:`plan_run`
    then runs 2-D at ``tag_height`` (the config's or meta.toml's, else the anchors' mean
    height), warns and records why.
    """
    if cfg.dims is not None or dims != 3 or not sensors or not set(sensors) <= _RANGING:
        return None
    ids: set[str] = set()
    for k in sensors:
        df = log.tables.get(k)
        if df is None:
            continue
        for col in ("anchor_id", "anchor_a", "anchor_b", "beacon_id"):
            if col in df.columns:
                ids |= {str(v) for v in df[col].unique()}
    xyz = anchor_xyz(log)
    pts = np.array([xyz[i] for i in sorted(ids) if i in xyz])
    if pts.shape[0] < 3:
        return None
    span = float(np.ptp(pts[:, 2]))
    d_xy = pts[:, None, :2] - pts[None, :, :2]
    extent = float(np.sqrt((d_xy**2).sum(-1)).max())
    if extent <= 0.0 or span >= FLAT_ANCHORS * extent:
        return None
    why = (
        f"the {pts.shape[0]} anchors lie within {span:.3f} m in height over {extent:.1f} m, "
        f"and no selected sensor measures height ({', '.join(sensors)})"
    )
    return why, float(np.mean(pts[:, 2]))


def _given_tag_height(cfg: RunConfig, log: Log) -> float | None:
    """The config's ``tag_height``, else meta.toml's, else None."""
    if cfg.tag_height is not None:
        return float(cfg.tag_height)
    th = log.meta.get("tag_height")
    if isinstance(th, numbers.Real) and not isinstance(th, bool):
        return float(th)
    return None


def _tag_height(cfg: RunConfig, log: Log) -> float:
    th = _given_tag_height(cfg, log)
    return 0.0 if th is None else th


def _range_bias_on(cfg: RunConfig, sensors: list[str], given: frozenset[str]) -> tuple[bool, str]:
    """Whether the run carries per-anchor range-bias states, and why (for ``run.toml``).

    ``bias.uwb_range = "auto"``: on when the run uses ``uwb_range`` and no noise file / noise
    model gives the range biases (a per-anchor entry or a range model; a kind-level entry
    does not, its bias starts the states); ``true`` / ``false`` force it. ``given`` is
    :attr:`ResolvedNoise.bias_given`. The grid filter
    takes the same decision, but holds the biases in its likelihood (marginalised, given the
    position) instead of as states (:func:`roboloc.pipeline.build.grid_range_bias`).
    """
    mode = cfg.bias.uwb_range
    if mode is True or mode is False:
        return bool(mode), "config"
    if "uwb_range" not in sensors:
        return False, "auto: no uwb_range"
    if "uwb_range" in given:
        return False, "auto: the noise file gives the biases"
    return True, "auto: no noise file gives the range biases"


def _baro_bias_on(cfg: RunConfig, sensors: list[str], noise: Any) -> tuple[bool, str]:
    """Whether the run carries a barometer offset state ``b_baro``, and why (``bias.baro``).

    ``"auto"``: on when the run uses ``baro``, its noise is Gaussian, no noise file gives the
    barometer's error (``ResolvedNoise.bias_given``) and the filter is not the grid (the
    error-state EKF included since 19 Dec: its update is additive outside the attitude, so an
    appended offset is estimated like the IMU biases; its compiled backend does not take it,
    the run then takes the reference path); ``true`` / ``false`` force it.
    """
    mode = cfg.bias.baro
    if mode is True or mode is False:
        if mode and "baro" not in sensors:
            raise ConfigError("bias.baro: needs 'baro' in sensors")
        if mode and not isinstance(noise.family.get("baro"), Gaussian1D):
            raise ConfigError(
                "bias.baro: the barometer offset state needs a Gaussian barometer noise, got "
                f"{type(noise.family.get('baro')).__name__}"
            )
        if mode and cfg.filter == "grid":
            raise ConfigError("bias.baro: the grid filter carries no offset states")
        return bool(mode), "config"
    if "baro" not in sensors:
        return False, "auto: no baro"
    if cfg.filter == "grid":
        return False, "auto: the grid filter"
    if "baro" in noise.bias_given:
        return False, "auto: the noise file gives the barometer's error"
    if not isinstance(noise.family.get("baro"), Gaussian1D):
        return False, "auto: the barometer's noise is not Gaussian"
    return True, "auto: no noise file gives the barometer's offset"


_INERTIAL = ("inertial", "inertial3d")


def _imu_bias_on(cfg: RunConfig, kind: str, given: frozenset[str]) -> tuple[bool, str]:
    """Whether the inertial motion carries IMU bias states, and why (for ``run.toml``).

    ``bias.imu = "auto"``: on for an inertial motion when no ``imu.*`` entry of a noise file
    gives nonzero IMU biases (``given``: :attr:`ResolvedNoise.bias_given`; an uncalibrated MEMS
    accelerometer's bias of a few 10 mg integrates to metres within a minute); ``true`` needs
    an inertial motion.

    Raises
    ------
    ConfigError
        ``bias.imu = true`` with a motion that has no IMU.
    """
    mode = cfg.bias.imu
    if mode is True:
        if kind not in _INERTIAL:
            raise ConfigError(
                f"bias.imu: needs motion 'inertial' or 'inertial3d' (resolved motion: {kind!r})"
            )
        return True, "config"
    if mode is False:
        return False, "config"
    if kind not in _INERTIAL:
        return False, "auto: no inertial motion"
    if "imu" in given:
        return False, "auto: the noise file gives the IMU biases"
    return True, "auto: no noise file gives the IMU biases"


def _check_run_memory(cfg: RunConfig, filt: Any, stream: Stream, n: int, dims: int) -> None:
    """Refuse a run whose kept moments, particles or grid would exceed the memory limit
    (:mod:`roboloc.limits`), before the filter allocates them. ``filt`` None: the moments and
    particles only (checked before the filter is built)."""
    n_pf = cfg.particles.n_particles if cfg.filter == "pf" else 0
    if filt is None:
        check_memory(
            f"run: {len(stream)} epochs x {n} states"
            + (f" x {n_pf} particles (particles.n_particles)" if n_pf else ""),
            run_bytes(len(stream), n, n_pf),
            cfg.max_memory,
        )
        return
    grid = getattr(filt, "grid", None)
    if grid is not None:
        cells = float(np.prod([float(v) for v in grid.shape]))
        check_memory(
            f"grid filter: {cells:.3g} cells at grid.resolution = {cfg.grid.resolution:g} m",
            grid_bytes(cells, dims),
            cfg.max_memory,
        )


def _heading_from_data_3d(
    cfg: RunConfig,
    log: Log,
    dims: int,
    sensors: list[str],
    noise: Any,
    motion_params: dict[str, Any],
) -> tuple[float, float] | None:
    """The start heading of a 3-D run with an IMU from its data
    (:func:`~roboloc.pipeline.prior.heading_from_imu_3d`), tried only where it decides the
    motion: ``dims = 3``, the ``imu`` table selected, ``prior.heading_sigma`` unknown, the
    motion ``auto`` with every table (``sensors = []``) or ``inertial3d``, and an EKF / UKF
    (the particle filter stays on the constant-velocity model in 3-D). None otherwise or
    when the data do not resolve it (logged at INFO)."""
    if dims != 3 or "imu" not in sensors or cfg.prior.heading_sigma <= HEADING_KNOWN:
        return None
    if cfg.filter not in ("ekf", "ukf"):
        return None
    if not (cfg.motion.kind == "inertial3d" or (cfg.motion.kind == "auto" and not cfg.sensors)):
        return None
    from roboloc.pipeline.prior import heading_from_imu_3d

    probe = BuildContext(
        cfg=cfg,
        log=log,
        dims=dims,
        kind="inertial3d",
        sensors=tuple(sensors),
        noise=noise,
        motion_params=MappingProxyType({**motion_params, **noise.motion}),
        tag_height=_tag_height(cfg, log),
    )
    stream_t0 = min(
        float(tab["t"].iloc[0]) for k, tab in log.tables.items() if k in sensors and len(tab)
    )
    reg = heading_from_imu_3d(probe, stream_t0)
    if reg is None:
        logger.info(
            "motion auto: the start heading of this 3-D IMU run is not resolved by its data "
            "(not at rest at the start, or ranges / fixes that do not fix it)"
        )
    else:
        logger.info(
            "motion: start heading %.4f +- %.3f rad from ranges / fixes against IMU dead "
            "reckoning from rest (prior.heading_sigma %.3g rad = unknown)",
            reg[0],
            reg[1],
            cfg.prior.heading_sigma,
        )
    return reg


def plan_run(log: Log, config: RunConfig, *, noise_model: NoiseModel | None = None) -> RunPlan:
    """Build the model, prior, stream and filter of a run, plus its layout (see ``docs/run.md``).

    Parameters
    ----------
    log : Log
    config : RunConfig
    noise_model : NoiseModel, optional
        Used instead of reading ``config.noise_file``.

    Raises
    ------
    DataError
        A requested sensor the log lacks (naming it and the log's tables); empty tables.
    ConfigError
        Inconsistent choices (a control without its motion, a non-linear model for ``kf``,
        a grid with a high-dimensional state, a noise model for another sensor layout ...).
    """
    cfg = config
    dims = resolve_dims(cfg, log)
    log, plaus = check_log(
        log,
        policy=cfg.on_implausible,
        dims=dims,
        tag_height=_tag_height(cfg, log),
        tables=list(cfg.sensors) or None,
    )
    if plaus.tables_dropped and cfg.sensors:
        left = [s for s in cfg.sensors if s not in plaus.tables_dropped]
        cfg = cfg.with_overrides({"sensors": left})
    if cfg.grid.bounds is not None and len(cfg.grid.bounds) != dims:
        raise ConfigError(
            f"grid.bounds: expected {dims} [lo, hi] pairs for dims = {dims}, got "
            f"{[list(b) for b in cfg.grid.bounds]}"
        )
    sensors = select_sensors(cfg, log)
    flat_h = height_unobservable(cfg, log, dims, sensors)
    flat = None if flat_h is None else flat_h[0]
    if flat_h is not None:
        given = _given_tag_height(cfg, log)
        th = flat_h[1] if given is None else given
        logger.warning(
            "dims: running 2-D at tag height %.3f m, although the log is 3-D: %s. Set "
            "tag_height to the tag's height, or dims = 3 to force 3-D",
            th,
            flat_h[0],
        )
        cfg = cfg.with_overrides({"dims": 2, "tag_height": float(th)})
        dims = 2
    if noise_model is None and cfg.noise_file:
        check_utf8(cfg.noise_file)  # resolve_noise reads text without naming a bad byte
    noise = robust_likelihood(cfg, resolve_noise(cfg, log, noise_model), dims)
    m = {f: getattr(cfg.motion, f) for f in cfg.motion.__dataclass_fields__}
    heading3 = _heading_from_data_3d(cfg, log, dims, sensors, noise, m)
    kind = resolve_motion(cfg, sensors, dims, heading_from_data=heading3 is not None)
    present = list(sensors)
    sensors = drop_unused_controls(cfg, sensors, kind)
    imu_on, imu_why = _imu_bias_on(cfg, kind.name, noise.bias_given)
    if kind.name != "inertial3d":
        heading3 = None
    ctx = BuildContext(
        cfg=cfg,
        log=log,
        dims=dims,
        kind=kind.name,
        sensors=tuple(sensors),
        noise=noise,
        motion_params=MappingProxyType({**m, **noise.motion}),
        tag_height=_tag_height(cfg, log),
        imu_bias=imu_on,
    )
    if heading3 is not None:
        ctx.extra["heading_from_data"] = [float(heading3[0]), float(heading3[1])]
    bias_on, bias_why = _range_bias_on(cfg, sensors, noise.bias_given)
    es = False
    if kind.name == "inertial3d" and cfg.filter == "ekf":
        es, es_why = error_state_choice(cfg, bias_on)
        ctx.extra.update(error_state=es, error_state_from=es_why)
    baro_on, baro_why = _baro_bias_on(cfg, sensors, noise)
    if "baro" in sensors and not baro_on:
        datum = baro_datum_refuted(ctx)
        if datum is not None:  # it would be gated throughout, every window a "divergence"
            fix = (
                "give its offset ([sensor.baro] bias, m) or let an offset state learn it "
                "(bias.baro = true; not with the error-state EKF: motion.error_state = false)"
            )
            if cfg.sensors:
                raise ConfigError(f"sensors: 'baro' cannot be used: {datum}; {fix}")
            logger.warning("baro: left out: %s (%s); %s", datum, baro_why, fix)
            sensors = [s_ for s_ in sensors if s_ != "baro"]
            ctx = dataclasses.replace(ctx, sensors=tuple(sensors))
            baro_why = f"left out: {datum}"
    base, names = kind.build(ctx)
    n0 = int(base.dim)
    bias_ids: list[str] = []
    if bias_on and "uwb_range" not in sensors:
        raise ConfigError("bias.uwb_range: needs 'uwb_range' in sensors")
    if cfg.filter == "grid":
        # the grid's biases live in its likelihood (pipeline.build.grid_range_bias)
        bias_why = f"{bias_why}; grid: {'in the likelihood' if bias_on else 'none'}"
    elif bias_on:
        bias_ids = table_ids(log, "uwb_range")
    if baro_on:
        ctx.extra["baro_bias_index"] = n0 + len(bias_ids)
    n_app = len(bias_ids) + int(baro_on)
    ctx = BuildContext(
        **{
            **{f: getattr(ctx, f) for f in ctx.__dataclass_fields__},
            "n": n0 + n_app,
            "base_dim": n0,
            "bias_ids": tuple(bias_ids),
        }
    )
    models, parts = build_sensors(ctx, kind)
    motion: Any = base
    if n_app:
        walk = bias_walk(cfg, base)
        if baro_on and not bias_ids:
            # the offset alone: a barometer's drift (weather, ventilation, ground effect), not
            # an NLOS link's, so the walk of the filters with jumps (bias.jump_walk) in every
            # filter; with range-bias states too, one walk for all (that of those states)
            walk = float(cfg.bias.jump_walk)
        motion = RangeBiasMotion(base, n_app, walk)
        names = names + [f"b_{a}" for a in bias_ids] + (["b_baro"] if baro_on else [])
    controls = frozenset(s for s in sensors if s in CONTROL_TABLES and s not in kind.measured)
    model = StateSpaceModel(motion, models, controls)
    stream = merge_stream(parts, tie_rank_for(cfg.filter))
    del parts  # the stream holds the measurements; the per-table parts are a second copy
    t_first = float(stream.times[0])
    pos, prior_kind, prior_t, coupling = position_prior(cfg.prior.kind, ctx, models)
    prior = full_prior(pos, names, ctx, t_first, coupling)
    _check_run_memory(cfg, None, stream, len(names), dims)
    filt = build_filter(ctx, motion, models, prior)
    _check_run_memory(cfg, filt, stream, len(names), dims)
    gate: dict[str, float] = {}
    for name in models:
        sc = cfg.sensor.get(name.split("/")[0])  # ctrv's gyro / odometry have no [sensor.*]
        gp = 1.0 if sc is None else sc.gate_prob
        if gp < 1.0:
            gate[name] = gp
    t0: float | None = None
    u0: Array | None = None
    if kind.needs_u0:
        first = next(mm for mm in stream if mm.sensor in controls)
        t0, u0 = t_first, np.array(first.z, dtype=np.float64)
    yaw = names.index("yaw") if "yaw" in names else None
    resolved: dict[str, Any] = {
        "filter": cfg.filter,
        "dims": dims,
        "dims_from": (
            f"log (3), run 2-D: {flat}"
            if flat is not None
            else ("config" if cfg.dims is not None else "log")
        ),
        "motion": kind.name,
        "sensors": sensors,
        "sensors_unused": [s for s in present if s not in sensors],
        "controls": sorted(controls),
        "prior": prior_kind,
        "prior_mean": prior.mean.tolist(),
        "prior_std": np.sqrt(np.diag(prior.cov)).tolist(),
        "tag_height": ctx.tag_height,
        "range_bias_anchors": bias_ids,
        "range_bias_from": bias_why,
        "baro_bias": baro_on,
        "baro_bias_from": baro_why,
        "imu_bias": imu_on,
        "imu_bias_from": imu_why,
        "bias_reacquire": _reacquire_record(ctx, models, filt),
        "bias_jump": _jump_record(ctx, models, filt),
        "gate_prob": {k: gate.get(k, 1.0) for k in models},
        "noise_keys_applied": list(noise.applied),
        **_tdoa_sigma_record(models),
        "qr_latency": cfg.sensor["qr"].latency if "qr" in sensors else 0.0,
        **({"motion_details": dict(ctx.extra)} if ctx.extra else {}),
    }
    if math.isfinite(prior_t):
        resolved["prior_data_t"] = prior_t
    resolved["plausibility"] = plaus.to_dict()
    logger.debug("planned run: %s", resolved)
    return RunPlan(
        model,
        prior,
        stream,
        filt,
        gate,
        tuple(names),
        tuple(range(dims)),
        yaw,
        resolved,
        cfg,
        t0,
        u0,
        build_context=ctx,
        motion_kind=kind,
    )


def _jump_record(ctx: Any, models: Mapping[str, Any], filt: Any) -> str:
    """``resolved.bias_jump``: the bias jumps the filter runs (``jump_choice``'s reason), or
    that this filter has none (the EKF / UKF / PF take them; not the grid, the KF or the
    error-state EKF)."""
    _, why = jump_choice(ctx, models)
    if float(ctx.cfg.bias.jump_time) > 0.0 and not can_jump(filt):
        return f"off: the {type(filt).__name__} does not take bias jumps"
    return why


def _tdoa_sigma_record(models: Mapping[str, Any]) -> dict[str, Any]:
    """``tdoa_sigma``: each TDOA pair's white-noise sd as the run uses it (m), so that
    ``sensor.uwb_tdoa.sigma = "auto"`` shows its choice (docs/run.md); {} without TDOA."""
    out = {}
    for key, m in models.items():
        if key.startswith("uwb_tdoa/"):
            fam = getattr(m, "base", m).noise
            out[key.split("/", 1)[1]] = round(math.sqrt(float(fam.var)), 12)
    return {"tdoa_sigma": out} if out else {}


def _reacquire_record(ctx: Any, models: Mapping[str, Any], filt: Any) -> str:
    """``resolved.bias_reacquire``: what the filter does (``reacquire_choice``'s reason), or
    that this filter does not re-acquire (the grid, the error-state EKF, the KF)."""
    _, why = reacquire_choice(ctx, models)
    if int(ctx.cfg.bias.reacquire_after) > 0 and not can_reacquire(filt):
        return f"off: the {type(filt).__name__} does not re-acquire biases"
    return why


def build_run(log: Log, config: RunConfig) -> tuple[StateSpaceModel, Gaussian, Stream, Any]:
    """``(model, prior, stream, filter)`` for :func:`~roboloc.filters.run.run_filter`.

    Sensor models are named ``uwb_range/<anchor>``, ``uwb_tdoa/<a>-<b>``, ``qr``,
    ``rssi/<beacon>``, ``baro``; controls ``odometry``, ``wheels``, ``imu``. The stream is all
    selected tables merged in time order (ties: table order, then row order). See
    :func:`plan_run` for the layout (state names, gates) as well.
    """
    p = plan_run(log, config)
    return p.model, p.prior, p.stream, p.filt


def _accepts(fn: Any, name: str) -> bool:
    """Whether ``fn`` names the keyword ``name`` in its signature."""
    try:
        return name in inspect.signature(fn).parameters
    except (TypeError, ValueError):  # pragma: no cover - builtins
        return False


def run_plan(plan: RunPlan, *, on_progress: ProgressFn | None = None) -> Any:
    """``run_filter`` over a plan with its seed, NaN policy, gates, t0 / u0 and backend.

    ``on_progress(epochs_done, epochs_total)`` is passed through to ``run_filter`` (which
    calls it between the compiled backends' blocks of epochs) when it accepts the keyword;
    an older ``run_filter`` without it runs the plan without progress reports.
    """
    cfg = plan.config
    # keep="predicted": evaluate's error split reads the predicted moments; the cross
    # covariances (RTS smoothing only) are not kept, which saves a (T, n, n) stack. Of the
    # predicted covariance the split reads the position block only (PRED_COV_KEPT).
    kw: dict[str, Any] = {"backend": cfg.backend, "keep": "predicted"}
    pos = tuple(int(i) for i in plan.position_columns)
    if (
        PRED_COV_KEPT == "position"
        and pos == tuple(range(len(pos)))
        and _accepts(run_filter, "pred_cov_states")
    ):
        kw["pred_cov_states"] = pos
    if on_progress is not None:
        if _accepts(run_filter, "on_progress"):
            kw["on_progress"] = on_progress
        else:
            logger.debug("run_filter takes no on_progress; the run reports no progress")
    return run_filter(
        plan.filt,
        plan.model,
        plan.prior,
        plan.stream,
        rng=cfg.seed,
        t0=plan.t0,
        u0=plan.u0,
        on_nan=cfg.on_nan,
        gate_prob=plan.gate_prob or None,
        **kw,
    )


PRED_COV_KEPT = "position"
"""What :func:`run_plan` keeps of the predicted covariance: ``"position"`` (the default) the
position block, (T, d, d), when the position is the leading ``d`` states (as
:func:`plan_run` lays it out), which is all that ``roboloc evaluate`` reads of it (the error
split's C / P on the position); ``"all"`` the whole (T, n, n) stack. The predicted mean is
always kept whole."""


def lean_allocator() -> None:
    """Make freed array memory go back to the operating system at once, for the rest of the
    process (``roboloc run``: :func:`run_from_cli`).

    glibc's malloc raises its mmap threshold after each large block is freed (up to 32 MB),
    so the temporaries of reading and planning a long log end up in the heap and stay
    resident; pyarrow's mimalloc pool keeps freed pages as well. This fixes the threshold at
    128 KiB (``mallopt(M_MMAP_THRESHOLD)``) and routes pyarrow through the system allocator.
    No number computed changes; only where memory comes from. Called once; a no-op where
    glibc is not available.
    """
    global _lean_done
    if _lean_done:
        return
    _lean_done = True
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").mallopt(_M_MMAP_THRESHOLD, 128 * 1024)
    except (OSError, AttributeError):  # pragma: no cover - not glibc
        pass
    try:
        import pyarrow as pa

        pa.set_memory_pool(pa.system_memory_pool())
    except Exception:  # pragma: no cover - pyarrow is a dependency
        pass


_M_MMAP_THRESHOLD = -3  # glibc malloc.h
_lean_done = False


def release_free_memory() -> None:
    """Return freed heap memory to the operating system (glibc ``malloc_trim``, pyarrow's
    pool), so that a run's peak resident memory does not carry what reading and planning
    freed. A no-op where neither is available."""
    import gc

    gc.collect()
    try:
        import pyarrow as pa

        pa.default_memory_pool().release_unused()
    except Exception:  # pragma: no cover - pyarrow is a dependency
        pass
    global _malloc_trim
    if _malloc_trim is None:
        try:
            import ctypes

            _malloc_trim = ctypes.CDLL("libc.so.6").malloc_trim
        except (OSError, AttributeError):
            _malloc_trim = False
    if _malloc_trim:
        _malloc_trim(0)


_malloc_trim: Any = None


def localize(
    log_or_path: Log | str | Path,
    config: RunConfig | None = None,
    *,
    noise_model: NoiseModel | None = None,
    on_progress: ProgressFn | None = None,
) -> Estimate:
    """Run the configured filter over a log.

    Parameters
    ----------
    log_or_path : Log, str or Path
        A :class:`~roboloc.io.log.Log` or its folder.
    config : RunConfig, optional
        Defaults to :meth:`RunConfig.load` () (the packaged defaults: EKF over every sensor).
    noise_model : NoiseModel, optional
        A noise model object used instead of ``config.noise_file``.
    on_progress : callable(done, total), optional
        Called with ``(epochs_done, epochs_total)`` as the run advances (passed through to
        :func:`~roboloc.filters.run.run_filter`; the compiled backends report after each
        block of epochs). It must not raise.

    Returns
    -------
    Estimate
        Filtered states per epoch, covariances, per-sensor innovations / NIS / gate decisions,
        ESS (particle filter), runtime, the configuration, the resolved model (``model``:
        motion, sensors, noise families, prior, as data) and the :class:`FilterResult`.
    """
    cfg = RunConfig.load() if config is None else config
    log = log_or_path if isinstance(log_or_path, Log) else read_log(log_or_path)
    start = time.perf_counter()
    plan = plan_run(log, cfg, noise_model=noise_model)
    build_s = time.perf_counter() - start
    if not isinstance(log_or_path, Log):
        # the log read here is not needed by the run (the stream holds the measurements):
        # drop it, and the plan's build context that refers to it, before the run allocates
        # its (T, n, n) results, and hand the freed memory back to the system
        plan = dataclasses.replace(plan, build_context=None)
        del log
        release_free_memory()
    res = run_plan(plan, on_progress=on_progress)
    backend = str(getattr(res, "backend", "reference"))
    reason = str(getattr(res, "backend_reason", "") or "")
    resolved = {**plan.resolved, "build_s": build_s, "backend": backend}
    if reason:
        resolved["backend_reason"] = reason
    spec = model_to_dict(plan.model, plan.prior, t0=plan.t0, u0=plan.u0)
    return Estimate(
        t=res.t,
        mean=res.mean,
        cov=res.cov,
        state_names=plan.state_names,
        position_columns=plan.position_columns,
        yaw_column=plan.yaw_column,
        traces=MappingProxyType(dict(res.traces)),
        n_skipped=dict(res.n_skipped),
        ess=res.ess,
        runtime_s=float(res.runtime_s),
        config=cfg.to_dict(),
        resolved=resolved,
        result=res,
        model=spec,
        stream=plan.stream,
    )


def run_from_cli(
    log_dir: str | Path,
    filter: str | None = None,
    sensors: str | Sequence[str] | None = None,
    noise: str | Path | None = None,
    config: str | Path | None = None,
    out: str | Path = "estimate",
    seed: int | None = None,
    overwrite: bool = False,
    *,
    backend: str | None = None,
    dims: int | None = None,
    gate: float | None = None,
    on_progress: ProgressFn | None = None,
) -> Path:
    """``roboloc run``: load the config (flags override the file), localize, write the folder.

    Parameters
    ----------
    log_dir : str or Path
        The log folder.
    filter : {"kf", "ekf", "ukf", "grid", "pf"}, optional
        ``--filter``.
    sensors : str or sequence of str, optional
        ``--sensors imu,uwb_range,qr`` (comma separated) or a list.
    noise : str or Path, optional
        ``--noise noise.toml``: a noise-model file.
    config : str or Path, optional
        ``--config FILE``.
    out : str or Path
        ``--out EST_DIR``.
    seed : int, optional
        ``--seed``.
    overwrite : bool
        Replace an existing ``out``.
    backend : {"auto", "reference", "compiled"}, optional
        ``--backend``.
    dims : {2, 3}, optional
        ``--dims``; default: the config's ``dims``, else the log's meta.toml.
    gate : float, optional
        ``--gate P``: the chi-square gate probability of every measurement kind
        (``sensor.<kind>.gate_prob``; 1 = no gate).
    on_progress : callable(done, total), optional
        The run's progress (:func:`localize`), e.g. ``roboloc.cli._common.progress``'s.

    Returns
    -------
    Path
        ``out``.
    """
    if isinstance(sensors, str):
        sensors = [s.strip() for s in sensors.split(",") if s.strip()]
    overrides: dict[str, Any] = {
        "filter": filter,
        "sensors": list(sensors) if sensors is not None else None,
        "noise_file": None if noise is None else str(noise),
        "seed": seed,
        "backend": backend,
        "dims": dims,
    }
    lean_allocator()
    if gate is not None:
        overrides.update({f"sensor.{k}.gate_prob": gate for k in MEASUREMENT_TABLES})
    cfg = RunConfig.load(config, overrides=overrides)
    target = Path(out)
    if target.exists() and not overwrite:
        raise ConfigError(f"{target}: already exists; pass overwrite=True (--overwrite) to replace")
    check_output_folder(target, what="--out")  # before the run, not after it
    est = localize(log_dir, cfg, on_progress=on_progress)
    return write_estimate(est, target, overwrite=overwrite)
