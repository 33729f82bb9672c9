"""The strict run configuration: schema, loading order and the frozen config classes.

:class:`RunConfig` holds every choice of a run (filter, backend, sensors, dimension, motion
model and its noise, per-sensor noise and gates, prior, particle and grid options, online bias
estimation). It is loaded from the packaged defaults (``roboloc/data/run_defaults.toml``), a
user TOML file and CLI-style dotted overrides, in that order; every key is checked against
:data:`_SCHEMA` (unknown keys and wrong types raise :class:`~roboloc.errors.ConfigError`
naming the key path and the file). The behaviour is documented in ``docs/run.md``.
"""

from __future__ import annotations

import copy
import math
import numbers
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from types import MappingProxyType
from typing import Any

from roboloc.errors import ConfigError
from roboloc.models.noise import Gaussian1D, NoiseFamily, noise_from_dict

__all__ = [
    "BACKENDS",
    "CONTROL_TABLES",
    "FILTERS",
    "ID_TABLE",
    "MEASUREMENT_TABLES",
    "MOTIONS",
    "PRIORS",
    "SENSOR_TABLES",
    "BiasConfig",
    "DivergenceConfig",
    "GridConfig",
    "MotionConfig",
    "ParticleConfig",
    "PriorConfig",
    "RunConfig",
    "SensorConfig",
    "default_config_dict",
]

FILTERS = ("kf", "ekf", "ukf", "grid", "pf")
"""Filter kinds of :class:`RunConfig` ``filter``."""
MEASUREMENT_TABLES = ("uwb_range", "uwb_tdoa", "qr", "rssi", "baro")
"""Log tables used as measurements (sensor models)."""
CONTROL_TABLES = ("imu", "odometry", "wheels")
"""Log tables used as control inputs of the motion model."""
SENSOR_TABLES = ("uwb_range", "uwb_tdoa", "imu", "odometry", "wheels", "qr", "rssi", "baro")
"""Every log table ``sensors`` may name."""
MOTIONS = (
    "auto",
    "constant_velocity",
    "random_walk",
    "unicycle",
    "differential_drive",
    "inertial",
    "ctrv",
    "inertial3d",
)
"""Motion kinds of ``[motion] kind`` (``auto`` plus :data:`roboloc.pipeline.build.MOTION_KINDS`)."""
BACKENDS = ("auto", "reference", "compiled")
"""``backend``: ``auto`` = a compiled backend when one supports the run, else the reference."""
PRIORS = ("auto", "given", "qr", "multilateration")
"""Prior kinds of ``[prior] kind``."""
ROBUST = ("none", "student_t")
"""``[sensor.<kind>] robust``: the Gaussian filters' measurement update (docs/robust.md)."""

ID_TABLE = {"uwb_range": "anchors", "uwb_tdoa": "pairs", "rssi": "beacons"}

# --------------------------------------------------------------------------------------------
# strict configuration schema
# --------------------------------------------------------------------------------------------

# leaf spec: (type, constraint); constraint: None, a tuple of choices, or one of the tags below
_POS, _NONNEG, _GATE, _FRAC, _INT1, _NEG = ">0", ">=0", "(0,1]", "[0,1]", ">=1", "<0"
_ID_ENTRY = {"bias": ("float", None), "sigma": ("float", _POS)}


def _sensor_schema(kind: str) -> dict[str, Any]:
    s: dict[str, Any] = {
        "sigma": ("float", _POS),
        "gate_prob": ("float", _GATE),
        "robust": ("str", ROBUST),
        "robust_dof": ("float", _POS),
        "robust_iterations": ("int", _INT1),
    }
    if kind != "qr":
        s["bias"] = ("float", None)
        s["noise"] = ("noise", None)
    if kind == "qr":
        s["latency"] = ("float", _NONNEG)
    if kind == "rssi":
        s.update(
            p0_dbm=("float", None),
            path_loss_exponent=("float", _POS),
            d0=("float", _POS),
            d_min=("float", _POS),
        )
    if kind == "uwb_tdoa":
        s["sigma"] = ("floatauto", _POS)
        s["auto_sigma"] = ("float", _POS)
        s["auto_sigma_with_bias_states"] = ("float", _POS)
    if kind in ID_TABLE:
        s[ID_TABLE[kind]] = ("ids", _ID_ENTRY)
    return s


_SCHEMA: dict[str, Any] = {
    "filter": ("str", FILTERS),
    "backend": ("str", BACKENDS),
    "sensors": ("strlist", SENSOR_TABLES),
    "seed": ("int", None),
    "on_nan": ("str", ("raise", "skip")),
    "on_implausible": ("str", ("raise", "drop")),
    "max_memory": ("str", None),
    "dims": ("int", (2, 3)),
    "tag_height": ("float", None),
    "noise_file": ("str", None),
    "motion": {
        "kind": ("str", MOTIONS),
        "accel_psd": ("float", _NONNEG),
        "yaw_accel_psd": ("float", _NONNEG),
        "odometry_sigma_v": ("float", _POS),
        "odometry_sigma_omega": ("float", _POS),
        "sigma_rate": ("float", _NONNEG),
        "sigma_v": ("float", _NONNEG),
        "sigma_omega": ("float", _NONNEG),
        "sigma_pos": ("float", _NONNEG),
        "wheel_base": ("float", _POS),
        "sigma_wheel": ("float", _NONNEG),
        "accel_sigma": ("float", _NONNEG),
        "gyro_sigma": ("float", _NONNEG),
        "imu_rate_hz": ("float", _NONNEG),
        "accel_bias": ("floatlist", 2),
        "gyro_bias": ("float", None),
        "control_rate_hz": ("float", _NONNEG),
        "lever_arm": ("floatlist", 3),
        "error_state": ("boolauto", None),
    },
    "prior": {
        "kind": ("str", PRIORS),
        "position": ("floatlist", (2, 3)),
        "position_sigma": ("float", _POS),
        "heading": ("float", None),
        "heading_sigma": ("float", _POS),
        "velocity_sigma": ("float", _POS),
        "velocity_sigma_at_rest": ("float", _NONNEG),
        "window": ("float", _NONNEG),
        "inflate": ("float", _POS),
        "attitude_sigma": ("float", _POS),
        "reduce": ("str", ("none", "median")),
        "hypotheses": ("bool", None),
        "prune_window": ("float", _NONNEG),
    },
    "particles": {
        "n_particles": ("int", _INT1),
        "resampler": ("str", ("systematic", "stratified", "residual", "multinomial")),
        "ess_threshold": ("float", _FRAC),
        "regularize": ("bool", None),
        "recover_after": ("int", None),
        "progressive_ess": ("float", _FRAC),
        "gyro_roughening": ("float", _NONNEG),
    },
    "grid": {
        "resolution": ("float", _POS),
        "margin": ("float", _NONNEG),
        "bounds": ("bounds", None),
    },
    "bias": {
        "uwb_range": ("boolauto", None),
        "uwb_tdoa": ("boolauto", ("consider",)),
        "tdoa_tau": ("float", _POS),
        "tdoa_sigma": ("float", _NONNEG),
        "tdoa_pair_sigma": ("floatmap", _NONNEG),
        "tdoa_consider": ("str", ("analysis", "schmidt")),
        "range_sigma0": ("float", _POS),
        "range_walk": ("float", _NONNEG),
        "reacquire_after": ("int", _NONNEG),
        "reacquire_sigma": ("float", _NONNEG),
        "jump_time": ("float", _NONNEG),
        "jump_walk": ("float", _NONNEG),
        "nlos_scale": ("float", _NONNEG),
        "nlos_gate": ("float", _FRAC),
        "nlos_prior": ("float", _FRAC),
        "imu": ("boolauto", None),
        "baro": ("boolauto", None),
        "baro_sigma0": ("float", _POS),
        "accel_sigma0": ("float", _POS),
        "gyro_sigma0": ("float", _POS),
        "accel_bias_walk": ("float", _NONNEG),
        "gyro_bias_walk": ("float", _NONNEG),
    },
    "sensor": {k: _sensor_schema(k) for k in MEASUREMENT_TABLES},
    "divergence": {
        "window": ("int", None),
        "nis_prob": ("float", _FRAC),
        "max_sd": ("float", _NONNEG),
        "reinit": ("bool", None),
        "reinit_window": ("float", _NONNEG),
        "reinit_nis": ("float", _POS),
        "bias_min": ("float", _NEG),
        "bias_max": ("float", _POS),
    },
}


def _is_real(v: Any) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def _leaf(v: Any, spec: tuple[str, Any], path: str, where: str) -> Any:
    """Validate one value; return it normalised (ints to float for float keys)."""
    typ, con = spec

    def bad(msg: str) -> ConfigError:
        return ConfigError(f"{where}: key {path!r}: {msg}, got {type(v).__name__} {v!r}")

    if typ == "str":
        if not isinstance(v, str):
            raise bad("expected a string")
        if con is not None and v not in con:
            raise ConfigError(f"{where}: key {path!r}: expected one of {list(con)}, got {v!r}")
        return v
    if typ == "bool":
        if not isinstance(v, bool):
            raise bad("expected true or false")
        return v
    if typ == "boolauto":
        extra = tuple(con or ())
        if not isinstance(v, bool) and v != "auto" and v not in extra:
            if not extra:
                raise bad('expected true, false or "auto"')
            raise bad('expected true, false, "auto" or ' + " or ".join(f'"{e}"' for e in extra))
        return v
    if typ == "int":
        if isinstance(v, bool) or not isinstance(v, int):
            raise bad("expected an integer")
        if isinstance(con, tuple) and v not in con:
            raise ConfigError(f"{where}: key {path!r}: expected one of {list(con)}, got {v!r}")
        if con == _INT1 and v < 1:
            raise bad("expected an integer >= 1")
        if con == _NONNEG and v < 0:
            raise bad("expected an integer >= 0")
        return v
    if typ == "floatauto":
        if v == "auto":
            return v
        if not _is_real(v):
            raise bad('expected a finite number or "auto"')
        return _leaf(v, ("float", con), path, where)
    if typ == "float":
        if not _is_real(v) or not math.isfinite(float(v)):
            raise bad("expected a finite number")
        f = float(v)
        if con == _POS and f <= 0.0:
            raise bad("expected a number > 0")
        if con == _NONNEG and f < 0.0:
            raise bad("expected a number >= 0")
        if con == _NEG and f >= 0.0:
            raise bad("expected a number < 0")
        if con == _GATE and not 0.0 < f <= 1.0:
            raise bad("expected a probability in (0, 1] (1 = no gate)")
        if con == _FRAC and not 0.0 <= f <= 1.0:
            raise bad("expected a fraction in [0, 1]")
        return f
    if typ == "strlist":
        if not isinstance(v, list) or not all(isinstance(e, str) for e in v):
            raise bad("expected an array of strings")
        for e in v:
            if e not in con:
                raise ConfigError(
                    f"{where}: key {path!r}: unknown sensor {e!r}; expected a subset of {list(con)}"
                )
        return list(dict.fromkeys(v))
    if typ == "floatlist":
        lens = (con,) if isinstance(con, int) else con
        if not isinstance(v, list) or not all(_is_real(e) for e in v) or len(v) not in lens:
            raise bad(f"expected an array of {' or '.join(map(str, lens))} numbers")
        return [float(e) for e in v]
    if typ == "bounds":
        ok = (
            isinstance(v, list)
            and len(v) in (2, 3)
            and all(isinstance(r, list) and len(r) == 2 and all(map(_is_real, r)) for r in v)
        )
        if not ok or any(float(r[0]) >= float(r[1]) for r in v):
            raise bad("expected [[lo, hi], ...] per axis with lo < hi")
        return [[float(r[0]), float(r[1])] for r in v]
    if typ == "noise":
        if not isinstance(v, Mapping):
            raise bad("expected a noise table like { family = 'gaussian', sigma = 0.1 }")
        noise_from_dict(v, where=f"{where}: key {path!r}")
        return dict(v)
    if typ == "floatmap":
        if not isinstance(v, Mapping):
            raise bad('expected a table of numbers like { "0-1" = 0.1 }')
        return {str(k): _leaf(e, ("float", con), f"{path}.{k}", where) for k, e in v.items()}
    if typ == "ids":
        if not isinstance(v, Mapping):
            raise bad("expected a table of ids")
        out = {}
        for k, e in v.items():
            p = f"{path}.{k}"
            if not isinstance(e, Mapping):
                raise ConfigError(f"{where}: key {p!r}: expected a table with bias / sigma")
            out[str(k)] = _check(e, con, p, where)
        return out
    raise AssertionError(typ)  # pragma: no cover - schema typo


def _check(d: Any, schema: Mapping[str, Any], prefix: str, where: str) -> dict[str, Any]:
    """Strict check of a (partial) config table against ``schema``; returns a normalised copy."""
    if not isinstance(d, Mapping):
        raise ConfigError(f"{where}: key {prefix!r}: expected a table, got {type(d).__name__}")
    out: dict[str, Any] = {}
    for k, v in d.items():
        path = f"{prefix}.{k}" if prefix else str(k)
        if k not in schema:
            raise ConfigError(
                f"{where}: key {path!r}: unknown key; allowed keys are {sorted(schema)}"
            )
        spec = schema[k]
        out[k] = (
            _check(v, spec, path, where) if isinstance(spec, dict) else _leaf(v, spec, path, where)
        )
    return out


def _merge(base: dict[str, Any], upd: Mapping[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for k, v in upd.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), dict) and k not in ("noise",):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _nest(overrides: Mapping[str, Any]) -> dict[str, Any]:
    """``{"motion.kind": "unicycle"}`` -> ``{"motion": {"kind": "unicycle"}}``."""
    out: dict[str, Any] = {}
    for key, v in overrides.items():
        parts = str(key).split(".")
        d = out
        for p in parts[:-1]:
            d = d.setdefault(p, {})
            if not isinstance(d, dict):
                raise ConfigError(f"override {key!r}: {p!r} is not a table")
        d[parts[-1]] = v
    return out


#: Defaults of keys the packaged file does not (yet) list.
_CODE_DEFAULTS: dict[str, Any] = {
    "backend": "auto",
    "motion": {"control_rate_hz": 0.0, "error_state": "auto"},
    "prior": {"attitude_sigma": 0.05, "reduce": "none"},
    "bias": {
        "tdoa_tau": 5.0,
        "tdoa_sigma": 0.0,
        "tdoa_pair_sigma": {},
        "tdoa_consider": "analysis",
    },
}
#: Keys whose absence means "from the log" (the packaged file's value is not used for them).
_FROM_LOG = ("dims",)


def default_config_dict() -> dict[str, Any]:
    """The packaged defaults (``roboloc/data/run_defaults.toml``) as a dict.

    ``dims`` is left out: without a ``dims`` key in the config file or a ``--dims`` flag a
    run takes its dimension from the log's ``meta.toml`` (2 when it has none).
    """
    text = resources.files("roboloc").joinpath("data/run_defaults.toml").read_text("utf-8")
    d = _merge(_CODE_DEFAULTS, _check(tomllib.loads(text), _SCHEMA, "", "run_defaults.toml"))
    for k in _FROM_LOG:
        d.pop(k, None)
    return d


# --------------------------------------------------------------------------------------------
# RunConfig
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MotionConfig:
    """``[motion]``: the motion model and its noise (units in ``run_defaults.toml``).

    ``control_rate_hz`` (inertial3d): the IMU is averaged to increments at this rate
    (0 = every sample is a control); ``lever_arm`` (inertial3d): the UWB antenna in the body
    frame (m), None = meta.toml's ``tag_lever_arm`` or zero; ``error_state`` (inertial3d with
    ``filter = "ekf"``): true = the error-state EKF on local attitude errors, false = the
    plain EKF on the rotation vector, ``"auto"`` = the error-state EKF unless the run has
    range-bias states (:func:`roboloc.pipeline.build.error_state_choice`).
    """

    kind: str
    accel_psd: float
    yaw_accel_psd: float
    odometry_sigma_v: float
    odometry_sigma_omega: float
    sigma_rate: float
    sigma_v: float
    sigma_omega: float
    sigma_pos: float
    wheel_base: float | None
    sigma_wheel: float
    accel_sigma: float
    gyro_sigma: float
    imu_rate_hz: float
    accel_bias: tuple[float, float]
    gyro_bias: float
    control_rate_hz: float = 0.0
    lever_arm: tuple[float, float, float] | None = None
    error_state: bool | str = "auto"


@dataclass(frozen=True)
class PriorConfig:
    """``[prior]``: where the run starts.

    ``attitude_sigma`` (rad): roll / pitch standard deviation of a 3-D attitude prior
    (inertial3d, levelled on the accelerometer); ``reduce``: ``median`` multilaterates the
    per-anchor (pair) medians of the prior window instead of every measurement;
    ``hypotheses`` (ranges): several multilateration hypotheses (both sides of the anchors in
    3-D) followed through the next ``prune_window`` seconds and pruned by their residuals
    (:func:`roboloc.pipeline.prior.range_hypotheses`), the covariance covering those left.
    ``velocity_sigma_at_rest`` (m/s): the velocity states' sd when the run's IMU shows the
    body at rest at the start (:func:`roboloc.pipeline.prior.imu_starts_at_rest`; 0 = always
    ``velocity_sigma``).
    """

    kind: str
    position: tuple[float, ...] | None
    position_sigma: float
    heading: float
    heading_sigma: float
    velocity_sigma: float
    window: float
    inflate: float
    attitude_sigma: float = 0.05
    reduce: str = "none"
    hypotheses: bool = True
    prune_window: float = 2.0
    velocity_sigma_at_rest: float = 0.05


@dataclass(frozen=True)
class ParticleConfig:
    """``[particles]``: particle-filter options. ``gyro_roughening`` (rad/s/sqrt(s)): an
    artificial random walk of the gyro bias states in the particle filter only, added to
    ``bias.gyro_bias_walk`` in quadrature (roughening of a static parameter, Gordon, Salmond
    and Smith 1993: without it the resampled set loses its gyro-bias diversity)."""

    n_particles: int
    resampler: str
    ess_threshold: float
    regularize: bool = True
    recover_after: int = 20
    progressive_ess: float = 0.05
    gyro_roughening: float = 0.0


@dataclass(frozen=True)
class GridConfig:
    """``[grid]``: grid-filter cells; ``bounds`` None = anchors' bounding box + ``margin``."""

    resolution: float
    margin: float
    bounds: tuple[tuple[float, float], ...] | None


@dataclass(frozen=True)
class BiasConfig:
    """``[bias]``: online bias estimation (augmented state).

    ``uwb_range``: ``"auto"`` (default) = one range-bias state per anchor when no noise file
    (calibration) is given and the filter can carry it (not the grid), else none;
    ``true`` / ``false`` force it. ``imu``: ``"auto"`` (default) = accelerometer / gyro bias
    states when the motion is inertial and no noise file gives the IMU biases.
    ``uwb_tdoa``: ``"auto"`` (default) = one pair-bias state per TDOA pair in a 2-D KF / EKF /
    UKF / PF run when no noise file gives the uwb_tdoa biases; off in 3-D and for the grid;
    ``true`` / ``false`` force it (3-D inertial runs included). Range and pair biases share
    ``range_sigma0`` (prior sd) and ``range_walk`` (random-walk intensity); docs/robust.md says
    why. ``reacquire_after`` = k >= 1: the EKF / UKF add ``reacquire_sigma ** 2``
    (``range_sigma0 ** 2`` when 0) to a range / pair bias state's variance after k consecutive
    gate rejections of its measurements (the particle filter spreads that state's particles
    by an independent normal of that variance) (:class:`~roboloc.filters.robust.BiasReacquire`);
    0 = off. ``jump_time`` = tau > 0 (s): the EKF / UKF update each measurement on a range /
    pair bias state under a "walked only" and a "jumped by N(0, reacquire_sigma ** 2)"
    hypothesis, prior probability 1 - exp(-dt / tau) with dt the log's median interval
    between measurements of one biased sensor, and merge the two
    (:class:`~roboloc.filters.robust.BiasJump`); 0 = off. Their bias states then walk at
    ``jump_walk`` (between jumps) instead of ``range_walk`` (the walk of the filters without
    jumps, which stands for the jumps too). ``nlos_scale`` = s > 0 (m): the jumps also
    carry a LOS / NLOS mode per link, the NLOS mode's excess exponential with mean s
    (``BiasJump.nlos_scale``; ``nlos_gate``, ``nlos_prior`` as there); 0 = off.
    ``uwb_tdoa = "consider"`` (error-state EKF of
    the ``inertial3d`` motion): one Schmidt *consider* state per pair, propagated but never
    estimated, a stationary first-order Gauss-Markov bias of time constant ``tdoa_tau`` (s)
    and sd ``tdoa_sigma`` (m; 0 = ``range_sigma0``), per pair ``tdoa_pair_sigma``
    (``{"a-b": sd}``) where given (:class:`~roboloc.models.augment.GaussMarkovBiasMotion`,
    docs/realdata.md);
    ``tdoa_consider``: ``"analysis"`` (default: the estimate of the filter without them, the
    actual error covariance reported) or ``"schmidt"`` (the Schmidt-Kalman gain)
    (:class:`~roboloc.filters.eskf.ErrorStateEKF` ``consider_mode``). ``baro``: ``"auto"``
    (default) = one barometer offset state ``b_baro`` (prior N(the configured bias,
    ``baro_sigma0`` ** 2, or from the data when the barometer is on another datum; alone it
    walks at ``jump_walk``, with range-bias states at theirs) in a KF / EKF / UKF / PF /
    error-state EKF run with a Gaussian barometer when no noise file gives the barometer's
    error (not the grid); ``true`` / ``false`` force it.
    """

    uwb_range: bool | str
    uwb_tdoa: bool | str
    range_sigma0: float
    range_walk: float
    reacquire_after: int
    reacquire_sigma: float
    imu: bool | str
    accel_sigma0: float
    gyro_sigma0: float
    accel_bias_walk: float
    gyro_bias_walk: float
    tdoa_tau: float = 5.0
    tdoa_sigma: float = 0.0
    tdoa_pair_sigma: Mapping[str, float] = field(default_factory=lambda: MappingProxyType({}))
    tdoa_consider: str = "analysis"
    jump_time: float = 0.0
    jump_walk: float = 0.0
    nlos_scale: float = 0.0
    nlos_gate: float = 0.99
    nlos_prior: float = 0.1
    baro: bool | str = "auto"
    baro_sigma0: float = 0.5


@dataclass(frozen=True)
class SensorConfig:
    """``[sensor.<kind>]``: one measurement kind's noise, gate and options.

    ``noise`` is the noise-family object (:mod:`roboloc.models.noise`) built once from the
    ``noise`` table or from ``sigma`` / ``bias``; ``ids`` holds per-anchor / pair / beacon
    overrides ``{id: {"bias": .., "sigma": ..}}``.

    ``sigma_with_bias_states``: ``uwb_tdoa`` with ``sigma = "auto"`` (the default) and no
    ``noise`` table: the Gaussian sigma of a pair whose measurement model carries a pair-bias
    state (``auto_sigma_with_bias_states``; the slowly varying NLOS part is in the state; the
    2-D grid's marginalised pair bias counts as one); ``noise`` then has ``auto_sigma``, the
    sigma of a pair without one (3-D runs, states off, consider states, the multilateration
    prior). None when a sigma is given: that sigma is used
    everywhere (:meth:`roboloc.pipeline.noise.ResolvedNoise.with_bias_state`).
    """

    kind: str
    noise: NoiseFamily
    gate_prob: float
    ids: Mapping[str, Mapping[str, float]] = field(default_factory=dict)
    latency: float = 0.0
    options: Mapping[str, float] = field(default_factory=dict)
    robust: str = "none"
    robust_dof: float = 4.0
    robust_iterations: int = 10
    sigma_with_bias_states: float | None = None


@dataclass(frozen=True)
class DivergenceConfig:
    """``[divergence]``: the Gaussian filters' divergence checks and re-initialisation
    (:class:`roboloc.filters.robust.DivergenceCheck`, docs/robust.md).

    ``window`` updates' NIS summed against the ``nis_prob`` chi-square quantile (0 = no NIS
    test); ``max_sd`` (m) limit on the position standard deviation, 0 = auto (twice the
    diagonal of the anchors' bounding box, else none); ``reinit``: re-initialise from the
    multilateration of the last ``reinit_window`` s of ranges, on the sd limit and on a NIS
    hit whose mean NIS per dof exceeds ``reinit_nis`` (others are reported only).
    ``bias_min`` / ``bias_max`` (m): the physical limits of a UWB range bias state's estimate
    about its prior mean (a TDOA pair's bias, a difference of two: +-(bias_max - bias_min));
    outside them the run is taken as lost (every filter with bias states, the PF included).
    """

    window: int = 40
    nis_prob: float = 0.999999
    max_sd: float = 0.0
    reinit: bool = True
    reinit_window: float = 1.0
    reinit_nis: float = 100.0
    bias_min: float = -1.0
    bias_max: float = 3.0


@dataclass(frozen=True)
class RunConfig:
    """Everything a run needs, validated; built by :meth:`load` / :meth:`from_dict`.

    Attributes
    ----------
    filter : {"kf", "ekf", "ukf", "grid", "pf"}
    backend : {"auto", "reference", "compiled"}
        Passed to :func:`~roboloc.filters.run.run_filter`.
    sensors : tuple of str
        Log tables to use (empty: all of the log's sensor tables; the grid filter then skips
        control tables).
    seed : int
    on_nan : {"raise", "skip"}
    on_implausible : {"raise", "drop"}
        Implausible measurements (:mod:`roboloc.pipeline.plausibility`, docs/bad_input.md)
        raise a DataError or are dropped and counted (default).
    max_memory : str or None
        Memory limit of the run (:func:`roboloc.limits.parse_size`); None = the
        ``ROBOLOC_MAX_MEMORY`` environment variable, else 50 % of the RAM.
    dims : {2, 3} or None
        Position dimension of the state; None = the log's ``meta.toml`` ``dims`` (else 2).
    tag_height : float or None
        Tag height (m) for 2-D states with 3-D anchors; None = meta.toml's ``tag_height``
        or 0.
    noise_file : str or None
        Noise-model TOML applied on top of ``sensor`` (see ``docs/run.md``).
    motion, prior, particles, grid, bias : section configs
    sensor : mapping kind -> SensorConfig
    """

    filter: str
    sensors: tuple[str, ...]
    seed: int
    on_nan: str
    dims: int | None
    tag_height: float | None
    noise_file: str | None
    motion: MotionConfig
    prior: PriorConfig
    particles: ParticleConfig
    grid: GridConfig
    bias: BiasConfig
    sensor: Mapping[str, SensorConfig]
    backend: str = "auto"
    on_implausible: str = "drop"
    max_memory: str | None = None
    divergence: DivergenceConfig = field(default_factory=DivergenceConfig)
    _raw: Mapping[str, Any] = field(repr=False, compare=False, default_factory=dict)

    # ---- construction ---------------------------------------------------------------------

    @classmethod
    def from_dict(
        cls,
        data: Mapping[str, Any] | None = None,
        *,
        overrides: Mapping[str, Any] | None = None,
        where: str = "config",
    ) -> RunConfig:
        """Defaults, then ``data`` (a parsed config file), then dotted ``overrides``.

        Raises
        ------
        ConfigError
            Unknown key or wrong type / value, naming the key path and ``where`` (the file)
            or ``"overrides"``.
        """
        merged = default_config_dict()
        if data is not None:
            merged = _merge(merged, _check(data, _SCHEMA, "", where))
        if overrides:
            ov = {k: v for k, v in overrides.items() if v is not None}
            merged = _merge(merged, _check(_nest(ov), _SCHEMA, "", "overrides"))
        return cls._build(merged, where)

    @classmethod
    def load(
        cls, path: str | Path | None = None, *, overrides: Mapping[str, Any] | None = None
    ) -> RunConfig:
        """Read a TOML config file (optional) and apply ``overrides`` (flags win).

        ``overrides`` maps dotted keys to values, e.g. ``{"filter": "pf", "seed": 3,
        "sensors": ["uwb_range"], "motion.kind": "unicycle", "dims": 3}``; None values are
        ignored.
        """
        data = None
        where = "config"
        if path is not None:
            p = Path(path)
            where = str(p)
            from roboloc.io.text import read_text

            try:
                data = tomllib.loads(read_text(p))
            except FileNotFoundError:
                raise ConfigError(f"{p}: config file not found") from None
            except tomllib.TOMLDecodeError as exc:
                raise ConfigError(f"{p}: invalid TOML: {exc}") from None
        return cls.from_dict(data, overrides=overrides, where=where)

    @classmethod
    def _build(cls, d: dict[str, Any], where: str) -> RunConfig:
        m, p, pa, g, b = d["motion"], d["prior"], d["particles"], d["grid"], d["bias"]
        dims = d.get("dims")
        pos = p.get("position")
        if pos is not None and dims is not None and len(pos) != dims:
            raise ConfigError(
                f"{where}: key 'prior.position': expected {dims} values for dims = "
                f"{dims}, got {pos}"
            )
        bounds = g.get("bounds")
        if bounds is not None and dims is not None and len(bounds) != dims:
            raise ConfigError(
                f"{where}: key 'grid.bounds': expected {dims} [lo, hi] pairs for dims = "
                f"{dims}, got {bounds}"
            )
        if p["kind"] == "given" and pos is None:
            raise ConfigError(f"{where}: key 'prior.position': required by prior.kind = 'given'")
        sensors: dict[str, SensorConfig] = {}
        for kind, s in d["sensor"].items():
            w = f"{where}: key 'sensor.{kind}"
            noise: NoiseFamily
            with_states: float | None = None
            sigma = s["sigma"]
            if sigma == "auto":
                # uwb_tdoa: the white noise without / with pair-bias states (SensorConfig)
                sigma = s["auto_sigma"]
                with_states = None if "noise" in s else float(s["auto_sigma_with_bias_states"])
            if kind == "qr":
                noise = Gaussian1D(sigma)
            elif "noise" in s:
                noise = noise_from_dict(s["noise"], where=f"{w}.noise'")
            else:
                noise = Gaussian1D(sigma, bias=s.get("bias", 0.0))
            opts = {k: s[k] for k in ("p0_dbm", "path_loss_exponent", "d0", "d_min") if k in s}
            sensors[kind] = SensorConfig(
                kind=kind,
                noise=noise,
                gate_prob=s["gate_prob"],
                ids=MappingProxyType(dict(s.get(ID_TABLE.get(kind, ""), {}))),
                latency=s.get("latency", 0.0),
                options=MappingProxyType(opts),
                robust=s.get("robust", "none"),
                robust_dof=s.get("robust_dof", 4.0),
                robust_iterations=s.get("robust_iterations", 10),
                sigma_with_bias_states=with_states,
            )
        lever = m.get("lever_arm")
        return cls(
            filter=d["filter"],
            backend=d["backend"],
            sensors=tuple(d["sensors"]),
            seed=d["seed"],
            on_nan=d["on_nan"],
            on_implausible=d.get("on_implausible", "drop"),
            max_memory=d.get("max_memory"),
            dims=dims,
            tag_height=d.get("tag_height"),
            noise_file=d.get("noise_file"),
            motion=MotionConfig(
                **{
                    "wheel_base": None,
                    **m,
                    "accel_bias": (float(m["accel_bias"][0]), float(m["accel_bias"][1])),
                    "lever_arm": None if lever is None else tuple(float(v) for v in lever),
                }
            ),
            prior=PriorConfig(**{**p, "position": None if pos is None else tuple(pos)}),
            particles=ParticleConfig(**pa),
            grid=GridConfig(
                g["resolution"],
                g["margin"],
                None if bounds is None else tuple((lo, hi) for lo, hi in bounds),
            ),
            bias=BiasConfig(
                **{**b, "tdoa_pair_sigma": MappingProxyType(dict(b.get("tdoa_pair_sigma", {})))}
            ),
            sensor=MappingProxyType(sensors),
            divergence=DivergenceConfig(**d.get("divergence", {})),
            _raw=MappingProxyType(copy.deepcopy(d)),
        )

    def to_dict(self) -> dict[str, Any]:
        """The full configuration as a TOML-ready dict (the file format; no None values)."""
        return copy.deepcopy(dict(self._raw))

    def with_overrides(self, overrides: Mapping[str, Any]) -> RunConfig:
        """A new config with dotted ``overrides`` applied (validated as CLI flags)."""
        ov = {k: v for k, v in overrides.items() if v is not None}
        merged = _merge(self.to_dict(), _check(_nest(ov), _SCHEMA, "", "overrides"))
        return RunConfig._build(merged, "overrides")
