"""``roboloc run`` as a library: any filter over any log, configured by a strict TOML file.

:class:`RunConfig` holds every choice of a run (filter, sensors, motion model and its noise,
per-sensor noise and gates, prior, particle and grid options, online bias estimation); it is
loaded from the packaged defaults (``roboloc/data/run_defaults.toml``), a user TOML file and
CLI-style overrides, in that order, with strict keys and types. :func:`build_run` turns a
:class:`~roboloc.io.log.Log` and a config into the pieces of
:func:`~roboloc.filters.run.run_filter` (state-space model, prior, stream, filter);
:func:`localize` runs it and returns an :class:`~roboloc.io.estimate.Estimate`;
:func:`run_from_cli` is the whole ``roboloc run`` command (parse -> load config -> localize ->
write). Also here: Gauss-Newton multilateration from ranges or TDOA (:func:`multilaterate`,
:func:`multilaterate_tdoa`) for the prior, and the per-anchor range-bias state augmentation
(:class:`RangeBiasMotion`, :class:`BiasedRange`). The behaviour is documented in ``docs/run.md``.
"""

from __future__ import annotations

import copy
import logging
import math
import numbers
import time
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike, NDArray

from roboloc.core.belief import Gaussian
from roboloc.core.model import StateSpaceModel
from roboloc.core.stream import Measurement, Stream
from roboloc.errors import ConfigError, DataError, ModelError, ObservabilityError
from roboloc.filters import (
    ExtendedKalmanFilter,
    Grid,
    GridFilter,
    KalmanFilter,
    ParticleFilter,
    UnscentedKalmanFilter,
    run_filter,
)
from roboloc.io.estimate import Estimate, write_estimate
from roboloc.io.log import Log, read_log
from roboloc.models.augment import BiasedRange, RangeBiasMotion
from roboloc.models.imu import InertialPlanar, InertialPlanarBias
from roboloc.models.motion import (
    ConstantTurnRate,
    ConstantVelocity,
    DifferentialDrive,
    RandomWalk,
    Unicycle,
)
from roboloc.models.noise import Gaussian1D, noise_from_dict
from roboloc.models.sensors import (
    Barometer,
    Gyro,
    PositionFix,
    Rssi,
    UwbRange,
    UwbTdoa,
    WheelOdometry,
    anchors_layout_check,
)

__all__ = [
    "CONTROL_TABLES",
    "FILTERS",
    "MEASUREMENT_TABLES",
    "MOTIONS",
    "SENSOR_TABLES",
    "BiasedRange",
    "Estimate",
    "RangeBiasMotion",
    "RunConfig",
    "RunPlan",
    "build_run",
    "default_config_dict",
    "localize",
    "multilaterate",
    "multilaterate_tdoa",
    "plan_run",
    "run_from_cli",
]

logger = logging.getLogger(__name__)

Array = NDArray[np.float64]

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
)
#: Tables that are measurements (not controls) of the constant-turn-rate state (v, omega).
_CTRV_MEASURED = ("imu", "odometry")
"""Motion kinds of ``[motion] kind``."""
PRIORS = ("auto", "given", "qr", "multilateration")
"""Prior kinds of ``[prior] kind``."""

_CONTROL_OF = {"unicycle": "odometry", "differential_drive": "wheels", "inertial": "imu"}
_ID_TABLE = {"uwb_range": "anchors", "uwb_tdoa": "pairs", "rssi": "beacons"}

# --------------------------------------------------------------------------------------------
# strict configuration schema
# --------------------------------------------------------------------------------------------

# leaf spec: (type, constraint); constraint: None, a tuple of choices, or one of the tags below
_POS, _NONNEG, _GATE, _FRAC, _INT1 = ">0", ">=0", "(0,1]", "[0,1]", ">=1"
_ID_ENTRY = {"bias": ("float", None), "sigma": ("float", _POS)}


def _sensor_schema(kind: str) -> dict[str, Any]:
    s: dict[str, Any] = {"sigma": ("float", _POS), "gate_prob": ("float", _GATE)}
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
    if kind in _ID_TABLE:
        s[_ID_TABLE[kind]] = ("ids", _ID_ENTRY)
    return s


_SCHEMA: dict[str, Any] = {
    "filter": ("str", FILTERS),
    "sensors": ("strlist", SENSOR_TABLES),
    "seed": ("int", None),
    "on_nan": ("str", ("raise", "skip")),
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
    },
    "prior": {
        "kind": ("str", PRIORS),
        "position": ("floatlist", (2, 3)),
        "position_sigma": ("float", _POS),
        "heading": ("float", None),
        "heading_sigma": ("float", _POS),
        "velocity_sigma": ("float", _POS),
        "window": ("float", _NONNEG),
        "inflate": ("float", _POS),
    },
    "particles": {
        "n_particles": ("int", _INT1),
        "resampler": ("str", ("systematic", "stratified", "residual", "multinomial")),
        "ess_threshold": ("float", _FRAC),
    },
    "grid": {
        "resolution": ("float", _POS),
        "margin": ("float", _NONNEG),
        "bounds": ("bounds", None),
    },
    "bias": {
        "uwb_range": ("bool", None),
        "range_sigma0": ("float", _POS),
        "range_walk": ("float", _NONNEG),
        "imu": ("bool", None),
        "accel_sigma0": ("float", _POS),
        "gyro_sigma0": ("float", _POS),
        "accel_bias_walk": ("float", _NONNEG),
        "gyro_bias_walk": ("float", _NONNEG),
    },
    "sensor": {k: _sensor_schema(k) for k in MEASUREMENT_TABLES},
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
    if typ == "int":
        if isinstance(v, bool) or not isinstance(v, int):
            raise bad("expected an integer")
        if isinstance(con, tuple) and v not in con:
            raise ConfigError(f"{where}: key {path!r}: expected one of {list(con)}, got {v!r}")
        if con == _INT1 and v < 1:
            raise bad("expected an integer >= 1")
        return v
    if typ == "float":
        if not _is_real(v) or not math.isfinite(float(v)):
            raise bad("expected a finite number")
        f = float(v)
        if con == _POS and f <= 0.0:
            raise bad("expected a number > 0")
        if con == _NONNEG and f < 0.0:
            raise bad("expected a number >= 0")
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


def default_config_dict() -> dict[str, Any]:
    """The packaged defaults (``roboloc/data/run_defaults.toml``) as a dict."""
    text = resources.files("roboloc").joinpath("data/run_defaults.toml").read_text("utf-8")
    return _check(tomllib.loads(text), _SCHEMA, "", "run_defaults.toml")


# --------------------------------------------------------------------------------------------
# RunConfig
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MotionConfig:
    """``[motion]``: the motion model and its noise (units in ``run_defaults.toml``)."""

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


@dataclass(frozen=True)
class PriorConfig:
    """``[prior]``: where the run starts."""

    kind: str
    position: tuple[float, ...] | None
    position_sigma: float
    heading: float
    heading_sigma: float
    velocity_sigma: float
    window: float
    inflate: float


@dataclass(frozen=True)
class ParticleConfig:
    """``[particles]``: particle-filter options."""

    n_particles: int
    resampler: str
    ess_threshold: float


@dataclass(frozen=True)
class GridConfig:
    """``[grid]``: grid-filter cells; ``bounds`` None = anchors' bounding box + ``margin``."""

    resolution: float
    margin: float
    bounds: tuple[tuple[float, float], ...] | None


@dataclass(frozen=True)
class BiasConfig:
    """``[bias]``: online bias estimation (augmented state)."""

    uwb_range: bool
    range_sigma0: float
    range_walk: float
    imu: bool
    accel_sigma0: float
    gyro_sigma0: float
    accel_bias_walk: float
    gyro_bias_walk: float


@dataclass(frozen=True)
class SensorConfig:
    """``[sensor.<kind>]``: one measurement kind's noise, gate and options.

    ``noise`` is the noise-family table (:func:`~roboloc.models.noise.noise_from_dict`);
    ``ids`` holds per-anchor / pair / beacon overrides ``{id: {"bias": .., "sigma": ..}}``.
    """

    kind: str
    noise: Mapping[str, Any]
    gate_prob: float
    ids: Mapping[str, Mapping[str, float]] = field(default_factory=dict)
    latency: float = 0.0
    options: Mapping[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class RunConfig:
    """Everything a run needs, validated; built by :meth:`load` / :meth:`from_dict`.

    Attributes
    ----------
    filter : {"kf", "ekf", "ukf", "grid", "pf"}
    sensors : tuple of str
        Log tables to use (empty: all of the log's sensor tables; the grid filter then skips
        control tables).
    seed : int
    on_nan : {"raise", "skip"}
    dims : {2, 3}
        Position dimension of the state.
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
    dims: int
    tag_height: float | None
    noise_file: str | None
    motion: MotionConfig
    prior: PriorConfig
    particles: ParticleConfig
    grid: GridConfig
    bias: BiasConfig
    sensor: Mapping[str, SensorConfig]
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
        "sensors": ["uwb_range"], "motion.kind": "unicycle"}``; None values are ignored.
        """
        data = None
        where = "config"
        if path is not None:
            p = Path(path)
            where = str(p)
            try:
                data = tomllib.loads(p.read_text(encoding="utf-8"))
            except FileNotFoundError:
                raise ConfigError(f"{p}: config file not found") from None
            except tomllib.TOMLDecodeError as exc:
                raise ConfigError(f"{p}: invalid TOML: {exc}") from None
        return cls.from_dict(data, overrides=overrides, where=where)

    @classmethod
    def _build(cls, d: dict[str, Any], where: str) -> RunConfig:
        m, p, pa, g, b = d["motion"], d["prior"], d["particles"], d["grid"], d["bias"]
        pos = p.get("position")
        if pos is not None and len(pos) != d["dims"]:
            raise ConfigError(
                f"{where}: key 'prior.position': expected {d['dims']} values for dims = "
                f"{d['dims']}, got {pos}"
            )
        bounds = g.get("bounds")
        if bounds is not None and len(bounds) != d["dims"]:
            raise ConfigError(
                f"{where}: key 'grid.bounds': expected {d['dims']} [lo, hi] pairs for dims = "
                f"{d['dims']}, got {bounds}"
            )
        if p["kind"] == "given" and pos is None:
            raise ConfigError(f"{where}: key 'prior.position': required by prior.kind = 'given'")
        sensors: dict[str, SensorConfig] = {}
        for kind, s in d["sensor"].items():
            if "noise" in s:
                noise = dict(s["noise"])
            else:
                noise = {"family": "gaussian", "sigma": s["sigma"], "bias": s.get("bias", 0.0)}
            opts = {k: s[k] for k in ("p0_dbm", "path_loss_exponent", "d0", "d_min") if k in s}
            if kind == "qr":
                noise = {"family": "gaussian", "sigma": s["sigma"], "bias": 0.0}
            sensors[kind] = SensorConfig(
                kind=kind,
                noise=MappingProxyType(noise),
                gate_prob=s["gate_prob"],
                ids=MappingProxyType(dict(s.get(_ID_TABLE.get(kind, ""), {}))),
                latency=s.get("latency", 0.0),
                options=MappingProxyType(opts),
            )
        return cls(
            filter=d["filter"],
            sensors=tuple(d["sensors"]),
            seed=d["seed"],
            on_nan=d["on_nan"],
            dims=d["dims"],
            tag_height=d.get("tag_height"),
            noise_file=d.get("noise_file"),
            motion=MotionConfig(
                **{
                    "wheel_base": None,
                    **m,
                    "accel_bias": (float(m["accel_bias"][0]), float(m["accel_bias"][1])),
                }
            ),
            prior=PriorConfig(**{**p, "position": None if pos is None else tuple(pos)}),
            particles=ParticleConfig(**pa),
            grid=GridConfig(
                g["resolution"],
                g["margin"],
                None if bounds is None else tuple((lo, hi) for lo, hi in bounds),
            ),
            bias=BiasConfig(**b),
            sensor=MappingProxyType(sensors),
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


# --------------------------------------------------------------------------------------------
# noise model file
# --------------------------------------------------------------------------------------------


def _load_noise_model(path: str | Path) -> Any:
    """A :class:`roboloc.calibrate.noisefile.NoiseModel` from either form of noise file.

    The calibration form (``version = 1`` and ``[sensors."uwb_range.A1"]`` tables) is read by
    ``NoiseModel.load``; the plain form (``[uwb_range] family/sigma/bias``,
    ``[uwb_range.A1] bias``, ``[imu.accel] sigma``, ``[process] sigma``) is converted.
    """
    from roboloc.calibrate.noisefile import NoiseModel, SensorNoise

    p = Path(path)
    try:
        d = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{p}: noise-model file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: invalid TOML: {exc}") from None
    if "version" in d or "sensors" in d:
        return NoiseModel.load(p)
    entries: dict[str, SensorNoise] = {}

    def walk(t: Mapping[str, Any], key: str) -> None:
        fam = {k: v for k, v in t.items() if not isinstance(v, Mapping)}
        subs = {k: v for k, v in t.items() if isinstance(v, Mapping)}
        if fam:
            w = f"{p}: [{key}]"
            kw: dict[str, Any] = {}
            if "family" in fam:
                noise_from_dict(fam, where=w)
                kw["noise"] = dict(fam)
            else:
                bad = set(fam) - {"sigma", "bias"}
                if bad:
                    raise ConfigError(
                        f"{w}: unknown keys {sorted(bad)}; expected family / sigma / bias"
                    )
                if "sigma" in fam:
                    kw["sigma"] = _leaf(fam["sigma"], ("float", _POS), f"{key}.sigma", str(p))
                if "bias" in fam:
                    b = fam["bias"]
                    kw["bias"] = (
                        tuple(float(x) for x in b)
                        if isinstance(b, list)
                        else _leaf(b, ("float", None), f"{key}.bias", str(p))
                    )
            entries[key] = SensorNoise(**kw)
        for k, v in subs.items():
            walk(v, f"{key}.{k}" if key else k)

    walk(d, "")
    return NoiseModel(sensors=entries)


def _family_dict(nm: Any, key: str, where: str) -> dict[str, Any]:
    from roboloc.core.belief import Gaussian as _G

    noise = nm.noise_for(key)
    if isinstance(noise, _G):
        raise ConfigError(f"{where}: {key!r} is a vector entry; expected a scalar noise family")
    return dict(noise.to_dict())


def _scalar_sigma_bias(entry: Any, key: str, where: str) -> tuple[float | None, Any]:
    sigma = entry.sigma
    if sigma is None and entry.noise is not None:
        fam = noise_from_dict(entry.noise, where=f"{where}: {key}")
        sigma = math.sqrt(float(fam.var))
    return sigma, entry.bias


@dataclass
class _Noise:
    """Effective per-sensor settings after the noise file (mutable while planning only)."""

    family: dict[str, dict[str, Any]]
    per_id: dict[str, dict[str, dict[str, Any]]]
    motion: dict[str, Any]
    applied: list[str]


def _effective_noise(cfg: RunConfig, log: Log, path: str | None) -> _Noise:
    """Per-sensor noise families: config values, then the noise-model file on top."""
    family = {k: dict(s.noise) for k, s in cfg.sensor.items()}
    per_id: dict[str, dict[str, dict[str, Any]]] = {}
    for k, s in cfg.sensor.items():
        base = family[k]
        per_id[k] = {}
        for i, over in s.ids.items():
            where = f"config: key 'sensor.{k}.{_ID_TABLE[k]}.{i}'"
            per_id[k][i] = _shift_family(base, over.get("bias"), over.get("sigma"), where)
    motion: dict[str, Any] = {}
    applied: list[str] = []
    if path is None:
        return _Noise(family, per_id, motion, applied)
    nm = _load_noise_model(path)
    where = str(path)
    tables = set(log.tables)
    anchors = set(log.anchors["anchor_id"].tolist())
    for key in sorted(nm.sensors):
        head, _, sub = key.partition(".")
        entry = nm.sensors[key]
        if head == "process":
            sig, _ = _scalar_sigma_bias(entry, key, where)
            if entry.covariance is not None:
                sig = math.sqrt(float(np.mean(np.diag(np.asarray(entry.covariance)))))
            if sig is not None:
                motion["sigma_rate"] = float(sig)
            applied.append(key)
            continue
        if head not in SENSOR_TABLES:
            raise ConfigError(
                f"{where}: sensor key {key!r}: unknown sensor {head!r}; this log's sensor "
                f"tables are {sorted(tables & set(SENSOR_TABLES))}"
            )
        if head not in tables:
            raise ConfigError(
                f"{where}: sensor key {key!r}: the noise model is for a different sensor "
                f"layout; the log has no {head!r} table (it has "
                f"{sorted(tables & set(SENSOR_TABLES))})"
            )
        if head in MEASUREMENT_TABLES:
            if sub:
                ids = _table_ids(log, head)
                if sub not in ids:
                    what = {"uwb_range": "anchor", "uwb_tdoa": "anchor pair"}.get(head, "beacon")
                    raise ConfigError(
                        f"{where}: sensor key {key!r}: the noise model is for a different "
                        f"layout; {what} {sub!r} is not in this log (it has {sorted(ids)}; "
                        f"anchors.csv lists {sorted(anchors)})"
                    )
                per_id[head][sub] = _family_dict(nm, key, where)
            elif head == "qr":
                sig, _ = _scalar_sigma_bias(entry, key, where)
                if sig is not None:
                    family["qr"] = {"family": "gaussian", "sigma": float(sig), "bias": 0.0}
            else:
                family[head] = _family_dict(nm, key, where)
                # keys are sorted, so per-id entries (head.<id>) are applied after this
                per_id[head] = {
                    i: _shift_family(family[head], o.get("bias"), o.get("sigma"))
                    for i, o in cfg.sensor[head].ids.items()
                }
        else:
            sig, bias = _scalar_sigma_bias(entry, key, where)
            b = np.atleast_1d(np.asarray(bias, dtype=np.float64))
            rate = _median_rate(log.tables[head])
            if key == "imu.accel":
                if sig is not None:
                    motion["accel_sigma"] = float(sig)
                motion["accel_bias"] = (float(b[0]), float(b[1] if b.size > 1 else b[0]))
            elif key == "imu.gyro":
                if sig is not None:
                    motion["gyro_sigma"] = float(sig)
                motion["gyro_bias"] = float(b[-1])
            elif key in ("odometry.v", "odometry.omega") and sig is not None:
                name = "sigma_v" if key.endswith(".v") else "sigma_omega"
                motion[name] = float(sig) / math.sqrt(rate)  # per sample -> intensity
            elif key == "wheels" and sig is not None:
                motion["sigma_wheel"] = float(sig) / math.sqrt(rate)
            else:
                raise ConfigError(
                    f"{where}: sensor key {key!r}: not used by roboloc run; control noise keys "
                    "are imu.accel, imu.gyro, odometry.v, odometry.omega, wheels"
                )
        applied.append(key)
    return _Noise(family, per_id, motion, applied)


def _shift_family(
    base: Mapping[str, Any], bias: float | None, sigma: float | None, where: str = "sensor"
) -> dict[str, Any]:
    """``base`` with its location moved to ``bias`` and (Gaussian) scale set to ``sigma``."""
    d = dict(base)
    if sigma is not None:
        if d["family"] != "gaussian":
            raise ConfigError(
                f"{where}: a sigma override needs the gaussian family; the sensor uses "
                f"{d['family']!r} (set its noise table instead)"
            )
        d["sigma"] = float(sigma)
    if bias is not None:
        d = _relocate(d, float(bias))
    return d


def _relocate(d: Mapping[str, Any], mean: float) -> dict[str, Any]:
    """A noise family table with its mean moved to ``mean``."""
    out = dict(d)
    fam = noise_from_dict(d)
    if out["family"] in ("gaussian", "student_t"):
        out["bias"] = mean
    elif out["family"] == "gaussian_mixture":
        shift = mean - float(fam.mean)
        out["bias1"] = float(out.get("bias1", 0.0)) + shift
        out["bias2"] = float(out.get("bias2", 0.0)) + shift
    else:
        raise ConfigError(
            f"bias: the {out['family']!r} family has no location parameter to set a bias on"
        )
    return out


def _median_rate(df: pd.DataFrame) -> float:
    t = df["t"].to_numpy(dtype=np.float64)
    dt = np.diff(t)
    dt = dt[dt > 0]
    if dt.size == 0:
        raise DataError("control table: fewer than two distinct times; cannot infer its rate")
    return float(1.0 / np.median(dt))


def _table_ids(log: Log, kind: str) -> list[str]:
    df = log.tables[kind]
    if kind == "uwb_range":
        return list(dict.fromkeys(df["anchor_id"].tolist()))
    if kind == "uwb_tdoa":
        return list(
            dict.fromkeys(f"{a}-{b}" for a, b in zip(df["anchor_a"], df["anchor_b"], strict=True))
        )
    if kind == "rssi":
        return list(dict.fromkeys(df["beacon_id"].tolist()))
    return []


# --------------------------------------------------------------------------------------------
# multilateration (Gauss-Newton)
# --------------------------------------------------------------------------------------------


def _geometry(anchors: ArrayLike, dims: int, tag_height: float) -> tuple[Array, Array]:
    a = np.asarray(anchors, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] not in (2, 3) or a.shape[1] < dims:
        raise ModelError(f"anchors: expected shape (K, {dims}) or (K, 3), got {a.shape}")
    dz = np.zeros(a.shape[0]) if a.shape[1] == dims else tag_height - a[:, 2]
    return a[:, :dims], dz


def _gauss_newton(
    resid_jac: Any, x0: Array, w: Array, max_iter: int, tol: float
) -> tuple[Array, Array]:
    """Minimise sum w_i r_i(x)^2 by Gauss-Newton with step halving; returns (x, J at x)."""
    x = np.asarray(x0, dtype=np.float64).copy()
    r, J = resid_jac(x)
    cost = float(np.sum(w * r * r))
    for _ in range(max_iter):
        A = J.T @ (w[:, None] * J)
        g = J.T @ (w * r)
        try:
            step = -np.linalg.solve(A + 1e-12 * np.trace(A) * np.eye(x.size), g)
        except np.linalg.LinAlgError:
            raise ObservabilityError(
                "multilateration: singular normal equations; the anchors seen do not fix "
                "the position (add anchors or a longer prior.window)"
            ) from None
        lam = 1.0
        while True:
            xn = x + lam * step
            rn, Jn = resid_jac(xn)
            cn = float(np.sum(w * rn * rn))
            if cn <= cost or lam < 1e-6:
                break
            lam *= 0.5
        done = float(np.linalg.norm(lam * step)) <= tol * (1.0 + float(np.linalg.norm(x)))
        x, r, J, cost = xn, rn, Jn, cn
        if done:
            break
    return x, J


def multilaterate(
    anchors: ArrayLike,
    ranges: ArrayLike,
    sigma: ArrayLike = 0.1,
    *,
    dims: int = 2,
    tag_height: float = 0.0,
    bias: ArrayLike = 0.0,
    x0: ArrayLike | None = None,
    max_iter: int = 50,
    tol: float = 1e-13,
) -> Gaussian:
    """Weighted least-squares position from ranges, by Gauss-Newton.

    Minimises sum_i ((|p - a_i| + bias_i - r_i) / sigma_i)^2 over the position p (dims,);
    with 2-D p and 3-D anchors the tag is at height ``tag_height``. The start is the linear
    least-squares solution of the differenced squared ranges (|p - a_i|^2 - |p - a_0|^2 is
    linear in p) and the covariance is the Gauss-Newton (Cramer-Rao) one, (J^T W J)^-1 at the
    solution, W = diag(sigma^-2).

    Parameters
    ----------
    anchors : array_like (K, 2) or (K, 3)
        Anchor of each range (m); repeated anchors (several ranges of a still robot) are fine.
    ranges : array_like (K,)
        Measured ranges (m).
    sigma, bias : float or array_like (K,)
        Range error standard deviation and known bias (m).
    dims : {2, 3}
    tag_height : float
        m, for 2-D positions with 3-D anchors.
    x0 : array_like (dims,), optional
        Starting point instead of the linear solution.

    Returns
    -------
    Gaussian
        Position estimate (dims,) and covariance (dims, dims) (m^2).

    Raises
    ------
    ObservabilityError
        Fewer than dims + 1 distinct anchors, or all on a line (2-D) / plane (3-D).
    """
    A, dz = _geometry(anchors, dims, tag_height)
    r = np.asarray(ranges, dtype=np.float64).reshape(-1)
    K = A.shape[0]
    if r.shape[0] != K:
        raise ModelError(f"ranges: expected {K} values (one per anchor row), got {r.shape[0]}")
    s = np.broadcast_to(np.asarray(sigma, dtype=np.float64), (K,))
    b = np.broadcast_to(np.asarray(bias, dtype=np.float64), (K,))
    uniq = np.unique(A, axis=0)
    anchors_layout_check(uniq, dims, "range")
    rg = r - b
    if x0 is None:
        # |p|^2 - 2 a_i.p + |a_i|^2 + dz_i^2 = rg_i^2; difference against the mean equation
        c = rg**2 - dz**2 - np.sum(A**2, axis=1)
        M = -2.0 * (A - A.mean(axis=0))
        start = np.linalg.lstsq(M, c - c.mean(), rcond=None)[0]
    else:
        start = np.asarray(x0, dtype=np.float64).reshape(dims)

    def rj(p: Array) -> tuple[Array, Array]:
        d = p - A
        rng_ = np.sqrt(np.sum(d * d, axis=1) + dz**2)
        J = d / np.maximum(rng_, 1e-12)[:, None]
        return rng_ - rg, J

    w = 1.0 / s**2
    p, J = _gauss_newton(rj, start, w, max_iter, tol)
    cov = np.linalg.inv(J.T @ (w[:, None] * J))
    return Gaussian(p, 0.5 * (cov + cov.T))


def multilaterate_tdoa(
    anchors_a: ArrayLike,
    anchors_b: ArrayLike,
    tdoa: ArrayLike,
    sigma: ArrayLike = 0.1,
    *,
    dims: int = 2,
    tag_height: float = 0.0,
    bias: ArrayLike = 0.0,
    x0: ArrayLike | None = None,
    max_iter: int = 100,
    tol: float = 1e-13,
) -> Gaussian:
    """Weighted least-squares position from range differences (TDOA), by Gauss-Newton.

    Minimises sum_i ((|p - b_i| - |p - a_i| + bias_i - z_i) / sigma_i)^2 (the log's
    ``tdoa_m = |p - b| - |p - a|``), starting at the centroid of the anchors (or ``x0``);
    covariance (J^T W J)^-1 with J_i = u_b - u_a.

    Raises
    ------
    ObservabilityError
        Fewer than dims + 2 distinct anchors or a degenerate layout.
    """
    A, dza = _geometry(anchors_a, dims, tag_height)
    B, dzb = _geometry(anchors_b, dims, tag_height)
    z = np.asarray(tdoa, dtype=np.float64).reshape(-1)
    K = A.shape[0]
    if B.shape[0] != K or z.shape[0] != K:
        raise ModelError(f"anchors_b, tdoa: expected {K} rows like anchors_a")
    s = np.broadcast_to(np.asarray(sigma, dtype=np.float64), (K,))
    b = np.broadcast_to(np.asarray(bias, dtype=np.float64), (K,))
    uniq = np.unique(np.vstack([A, B]), axis=0)
    anchors_layout_check(uniq, dims, "tdoa")
    zg = z - b
    start = uniq.mean(axis=0) if x0 is None else np.asarray(x0, dtype=np.float64).reshape(dims)

    def rj(p: Array) -> tuple[Array, Array]:
        da, db = p - A, p - B
        ra = np.sqrt(np.sum(da * da, axis=1) + dza**2)
        rb = np.sqrt(np.sum(db * db, axis=1) + dzb**2)
        J = db / np.maximum(rb, 1e-12)[:, None] - da / np.maximum(ra, 1e-12)[:, None]
        return rb - ra - zg, J

    w = 1.0 / s**2
    p, J = _gauss_newton(rj, start, w, max_iter, tol)
    cov = np.linalg.inv(J.T @ (w[:, None] * J))
    return Gaussian(p, 0.5 * (cov + cov.T))


# --------------------------------------------------------------------------------------------
# building a run
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class RunPlan:
    """Everything :func:`localize` runs, as built by :func:`plan_run`.

    Attributes
    ----------
    model : StateSpaceModel
    prior : Gaussian
        Belief at the first measurement time.
    stream : Stream
    filt : BayesFilter
    gate_prob : dict sensor -> probability
    state_names : tuple of str
    position_columns : tuple of int
    yaw_column : int or None
    resolved : dict
        What ``auto`` choices resolved to, for ``run.toml``.
    config : RunConfig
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


def _anchor_xyz(log: Log) -> dict[str, Array]:
    df = log.anchors
    xyz = np.column_stack([df[c].to_numpy(dtype=np.float64) for c in ("x", "y", "z")])
    return {str(a): xyz[i] for i, a in enumerate(df["anchor_id"].tolist())}


def _select_sensors(cfg: RunConfig, log: Log) -> list[str]:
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


def _resolve_motion(cfg: RunConfig, sensors: list[str]) -> str:
    kind = cfg.motion.kind
    controls = [s for s in sensors if s in CONTROL_TABLES]
    if kind == "auto":
        if cfg.filter == "grid":
            kind = "random_walk"
        elif "odometry" in controls:
            kind = "unicycle"
        elif "wheels" in controls:
            kind = "differential_drive"
        elif "imu" in controls:
            kind = "inertial"
        else:
            kind = "constant_velocity"
    if kind == "ctrv":
        wrong = [c for c in controls if c not in _CTRV_MEASURED]
        if wrong:
            raise ConfigError(
                f"sensors: motion 'ctrv' measures (v, omega) with {list(_CTRV_MEASURED)}; "
                f"{wrong} cannot be used with it (use motion.kind = 'differential_drive')"
            )
        if cfg.dims != 2:
            raise ConfigError(f"dims: motion 'ctrv' is planar; expected dims = 2, got {cfg.dims}")
        return kind
    needed = _CONTROL_OF.get(kind)
    if needed is not None and needed not in sensors:
        raise ConfigError(
            f"motion.kind: {kind!r} is driven by the {needed!r} table as control input; add "
            f"{needed!r} to sensors (selected: {sensors})"
        )
    unused = [c for c in controls if c != needed]
    if unused:
        raise ConfigError(
            f"sensors: {unused} are control inputs, but motion {kind!r} takes "
            f"{'no control' if needed is None else repr(needed)}; remove them or choose "
            f"motion.kind = {', '.join(repr(k) for k, v in _CONTROL_OF.items() if v in unused)}"
        )
    if kind in _CONTROL_OF and cfg.dims != 2:
        raise ConfigError(f"dims: motion {kind!r} is planar; expected dims = 2, got {cfg.dims}")
    if cfg.filter == "grid" and kind != "random_walk":
        raise ConfigError(
            f"motion.kind: the grid filter needs the position-only random walk (its cells span "
            f"the whole state, so the state must be low-dimensional), got {kind!r}"
        )
    return kind


def _base_motion(kind: str, cfg: RunConfig, noise: _Noise, log: Log) -> tuple[Any, list[str]]:
    m = {**{f: getattr(cfg.motion, f) for f in cfg.motion.__dataclass_fields__}, **noise.motion}
    d = cfg.dims
    pos = ["x", "y", "z"][:d]
    if kind == "constant_velocity":
        return ConstantVelocity(d, m["accel_psd"]), pos + ["vx", "vy", "vz"][:d]
    if kind == "random_walk":
        return RandomWalk(d, m["sigma_rate"]), pos
    if kind == "ctrv":
        ctrv = ConstantTurnRate(m["accel_psd"], m["yaw_accel_psd"], m["sigma_pos"])
        return ctrv, ["x", "y", "yaw", "v", "omega"]
    if kind == "unicycle":
        return Unicycle(m["sigma_v"], m["sigma_omega"], m["sigma_pos"]), ["x", "y", "yaw"]
    if kind == "differential_drive":
        wb: Any = m["wheel_base"] if m["wheel_base"] is not None else log.meta.get("wheel_base")
        if not _is_real(wb) or not float(wb) > 0.0:
            raise ConfigError(
                f"motion.wheel_base: required by differential_drive (the distance between the "
                f"wheels, m); the log's meta.toml has no usable wheel_base (got {wb!r})"
            )
        return (
            DifferentialDrive(float(wb), m["sigma_wheel"], m["sigma_pos"]),
            ["x", "y", "yaw"],
        )
    rate = m["imu_rate_hz"] or _median_rate(log.tables["imu"])
    names = ["x", "y", "vx", "vy", "yaw"]
    if cfg.bias.imu:
        b = cfg.bias
        mot = InertialPlanarBias(
            m["accel_sigma"], m["gyro_sigma"], rate, b.accel_bias_walk, b.gyro_bias_walk
        )
        return mot, [*names, "bax", "bay", "bgz"]
    return InertialPlanar(m["accel_sigma"], m["gyro_sigma"], rate), names


def _noise_of(fam: Mapping[str, Any], where: str) -> Any:
    return noise_from_dict(dict(fam), where=where)


def _tag_height(cfg: RunConfig, log: Log) -> float:
    if cfg.tag_height is not None:
        return float(cfg.tag_height)
    th = log.meta.get("tag_height", 0.0)
    return float(th) if _is_real(th) else 0.0


def _build_streams(
    log: Log, sensors: list[str], cfg: RunConfig, noise: _Noise, n: int, kind: str
) -> tuple[dict[str, Any], list[tuple[Array, list[str], Array]], list[str], dict[str, Any]]:
    """Sensor models by name and per-table (t, names, z) arrays."""
    d = cfg.dims
    th = _tag_height(cfg, log)
    anchors = _anchor_xyz(log)
    models: dict[str, Any] = {}
    parts: list[tuple[Array, list[str], Array]] = []
    bias_ids: list[str] = []
    info: dict[str, Any] = {"tag_height": th}
    base_dim = n
    if cfg.bias.uwb_range and "uwb_range" in sensors:
        bias_ids = _table_ids(log, "uwb_range")
    n = base_dim + len(bias_ids)  # every other sensor reads the full (augmented) state
    for tab in sensors:
        df = log.tables[tab]
        t = df["t"].to_numpy(dtype=np.float64)
        sc = cfg.sensor[tab] if tab in cfg.sensor else None
        if tab == "uwb_range":
            ids = df["anchor_id"].astype(str).tolist()
            for a in dict.fromkeys(ids):
                fam = noise.per_id["uwb_range"].get(a, noise.family["uwb_range"])
                nz = _noise_of(fam, f"sensor.uwb_range (anchor {a})")
                name = f"uwb_range/{a}"
                if bias_ids:
                    centred = _noise_of(_relocate(fam, 0.0), name)
                    base = UwbRange(
                        anchors[a], state_dim=base_dim, dims=d, tag_height=th, noise=centred
                    )
                    models[name] = BiasedRange(
                        base, base_dim + bias_ids.index(a), base_dim + len(bias_ids)
                    )
                else:
                    models[name] = UwbRange(
                        anchors[a], state_dim=n, dims=d, tag_height=th, noise=nz
                    )
            parts.append(
                (t, [f"uwb_range/{a}" for a in ids], df["range_m"].to_numpy(np.float64)[:, None])
            )
        elif tab == "uwb_tdoa":
            pa = df["anchor_a"].astype(str).tolist()
            pb = df["anchor_b"].astype(str).tolist()
            keys = [f"{a}-{b}" for a, b in zip(pa, pb, strict=True)]
            for key, a, b in dict.fromkeys(zip(keys, pa, pb, strict=True)):
                fam = noise.per_id["uwb_tdoa"].get(key, noise.family["uwb_tdoa"])
                models[f"uwb_tdoa/{key}"] = UwbTdoa(
                    anchors[a],
                    anchors[b],
                    state_dim=n,
                    dims=d,
                    tag_height=th,
                    noise=_noise_of(fam, f"sensor.uwb_tdoa (pair {key})"),
                )
            parts.append(
                (t, [f"uwb_tdoa/{k}" for k in keys], df["tdoa_m"].to_numpy(np.float64)[:, None])
            )
        elif tab == "qr":
            cols = ["x", "y", "z"][:d]
            if d == 3 and "z" not in df.columns:
                raise DataError("qr: dims = 3 needs the optional 'z' column in the qr table")
            sig = float(noise.family["qr"]["sigma"])
            lat = 0.0 if sc is None else sc.latency
            models["qr"] = PositionFix(state_dim=n, dims=d, sigma=sig, latency=lat)
            z = np.column_stack([df[c].to_numpy(np.float64) for c in cols])
            # a fix stamped at its arrival time t refers to t - latency: the merged stream is
            # sorted by measurement time, so offline it is applied exactly where it belongs
            parts.append((t - lat, ["qr"] * len(t), z))
        elif tab == "rssi":
            ids = df["beacon_id"].astype(str).tolist()
            for bcn in dict.fromkeys(ids):
                if bcn not in anchors:
                    raise DataError(
                        f"rssi: beacon {bcn!r} has no position; anchors.csv lists {sorted(anchors)}"
                    )
                fam = noise.per_id["rssi"].get(bcn, noise.family["rssi"])
                models[f"rssi/{bcn}"] = Rssi(
                    anchors[bcn],
                    state_dim=n,
                    dims=d,
                    tag_height=th,
                    noise=_noise_of(fam, f"sensor.rssi (beacon {bcn})"),
                    **(dict(sc.options) if sc else {}),
                )
            parts.append(
                (t, [f"rssi/{b}" for b in ids], df["rssi_dbm"].to_numpy(np.float64)[:, None])
            )
        elif tab == "baro":
            if d != 3:
                raise ConfigError("sensors: 'baro' measures height; it needs dims = 3")
            models["baro"] = Barometer(
                state_dim=n, z_index=2, noise=_noise_of(noise.family["baro"], "sensor.baro")
            )
            parts.append((t, ["baro"] * len(t), df["height_m"].to_numpy(np.float64)[:, None]))
        elif tab == "odometry":
            z = np.column_stack([df["v"].to_numpy(np.float64), df["omega"].to_numpy(np.float64)])
            if kind == "ctrv":  # a measurement of the (v, omega) states
                models["odometry"] = WheelOdometry(
                    state_dim=n,
                    v_index=3,
                    omega_index=4,
                    noise_v=Gaussian1D(cfg.motion.odometry_sigma_v),
                    noise_omega=Gaussian1D(cfg.motion.odometry_sigma_omega),
                )
            parts.append((t, ["odometry"] * len(t), z))
        elif tab == "wheels":
            z = np.column_stack(
                [df["v_left"].to_numpy(np.float64), df["v_right"].to_numpy(np.float64)]
            )
            parts.append((t, ["wheels"] * len(t), z))
        elif tab == "imu":
            m = {
                **{"accel_bias": cfg.motion.accel_bias, "gyro_bias": cfg.motion.gyro_bias},
                **noise.motion,
            }
            ab, gb = m["accel_bias"], m["gyro_bias"]
            if kind == "ctrv":  # the z gyro as a measurement of the turn rate state
                models["gyro"] = Gyro(
                    state_dim=n, omega_index=4, noise=Gaussian1D(m["gyro_sigma"], bias=gb)
                )
                gz = df["gz"].to_numpy(np.float64)[:, None]
                parts.append((t, ["gyro"] * len(t), gz))
                continue
            z = np.column_stack(
                [
                    df["ax"].to_numpy(np.float64) - ab[0],
                    df["ay"].to_numpy(np.float64) - ab[1],
                    df["gz"].to_numpy(np.float64) - gb,
                ]
            )
            parts.append((t, ["imu"] * len(t), z))
    info["range_bias_anchors"] = bias_ids
    return models, parts, bias_ids, info


def _merge_stream(parts: list[tuple[Array, list[str], Array]]) -> Stream:
    """One time-ordered stream; ties keep table order, then row order."""
    t_all = np.concatenate([p[0] for p in parts])
    order = np.argsort(t_all, kind="stable")
    names: list[str] = []
    rows: list[Array] = []
    for _, nm, z in parts:
        names.extend(nm)
        rows.extend(z)
    return Stream(Measurement(float(t_all[i]), names[i], rows[i]) for i in order.tolist())


def _first_window(t: Array, keys: list[str], need: int, window: float) -> Array:
    """Row mask of the prior window: [t0, t0 + window], extended until ``need`` keys seen."""
    t0 = float(t[0])
    seen: set[str] = set()
    t_need = math.inf
    for ti, k in zip(t.tolist(), keys, strict=True):
        seen.add(k)
        if len(seen) >= need:
            t_need = ti
            break
    t_end = max(t0 + window, t_need if math.isfinite(t_need) else t0 + window)
    return np.asarray(t <= t_end)


def _position_prior(
    kind: str,
    cfg: RunConfig,
    log: Log,
    sensors: list[str],
    models: dict[str, Any],
    noise: _Noise,
    th: float,
) -> tuple[Gaussian, str, float]:
    """Prior of the position (dims,), the resolved kind and the time it refers to."""
    p = cfg.prior
    d = cfg.dims
    anchors = _anchor_xyz(log)
    if kind == "auto":
        if p.position is not None:
            kind = "given"
        elif "uwb_range" in sensors or "uwb_tdoa" in sensors:
            kind = "multilateration"
        elif "qr" in sensors:
            kind = "qr"
        else:
            raise ConfigError(
                "prior.kind: cannot choose a prior automatically without uwb_range / uwb_tdoa "
                "/ qr in the sensors; set prior.kind = 'given' and prior.position"
            )
    if kind == "given":
        if p.position is None:
            raise ConfigError("prior.position: required by prior.kind = 'given'")
        return (
            Gaussian(np.asarray(p.position, float), p.position_sigma**2 * np.eye(d)),
            kind,
            math.nan,
        )
    if kind == "qr":
        if "qr" not in sensors:
            raise ConfigError(f"prior.kind: 'qr' needs 'qr' in sensors (selected: {sensors})")
        df = log.tables["qr"]
        fix = np.array([float(df[c].iloc[0]) for c in ["x", "y", "z"][:d]])
        qs = float(models["qr"].sigma)
        return Gaussian(fix, p.inflate * qs**2 * np.eye(d)), kind, float(df["t"].iloc[0])
    if kind != "multilateration":  # pragma: no cover - schema restricts
        raise ConfigError(f"prior.kind: unknown {kind!r}")
    if "uwb_range" in sensors:
        df = log.tables["uwb_range"]
        t = df["t"].to_numpy(np.float64)
        ids = df["anchor_id"].astype(str).tolist()
        mask = _first_window(t, ids, d + 1, p.window)
        sel = [ids[i] for i in np.flatnonzero(mask)]
        sig: list[float] = []
        bias: list[float] = []
        for a in sel:
            fam = noise_from_dict(dict(noise.per_id["uwb_range"].get(a, noise.family["uwb_range"])))
            sig.append(math.sqrt(float(fam.var)))
            bias.append(float(fam.mean))
        A = np.stack([anchors[a] for a in sel])
        g = multilaterate(
            A,
            df["range_m"].to_numpy(np.float64)[mask],
            np.asarray(sig),
            dims=d,
            tag_height=th,
            bias=np.asarray(bias),
        )
        return Gaussian(g.mean, p.inflate * g.cov), kind, float(t[mask][-1])
    if "uwb_tdoa" in sensors:
        df = log.tables["uwb_tdoa"]
        t = df["t"].to_numpy(np.float64)
        pa = df["anchor_a"].astype(str).tolist()
        pb = df["anchor_b"].astype(str).tolist()
        keys = [f"{a}-{b}" for a, b in zip(pa, pb, strict=True)]
        mask = _first_window(t, keys, d + 1, p.window)
        idx = np.flatnonzero(mask)
        mdl = [models[f"uwb_tdoa/{keys[i]}"] for i in idx]
        g = multilaterate_tdoa(
            np.stack([anchors[pa[i]] for i in idx]),
            np.stack([anchors[pb[i]] for i in idx]),
            df["tdoa_m"].to_numpy(np.float64)[mask],
            np.array([math.sqrt(float(m.noise.var)) for m in mdl]),
            dims=d,
            tag_height=th,
            bias=np.array([float(m.noise.mean) for m in mdl]),
        )
        return Gaussian(g.mean, p.inflate * g.cov), kind, float(t[mask][-1])
    raise ConfigError(
        f"prior.kind: 'multilateration' needs uwb_range or uwb_tdoa in sensors ({sensors})"
    )


def _full_prior(
    pos: Gaussian, names: list[str], cfg: RunConfig, bias_ids: list[str], noise: _Noise
) -> Gaussian:
    n = len(names)
    mean = np.zeros(n)
    var = np.zeros(n)
    d = cfg.dims
    p = cfg.prior
    cov = np.zeros((n, n))
    cov[:d, :d] = pos.cov
    mean[:d] = pos.mean
    for i, nm in enumerate(names):
        if i < d:
            continue
        if nm in ("vx", "vy", "vz", "v"):
            var[i] = p.velocity_sigma**2
        elif nm == "omega":
            var[i] = p.heading_sigma**2  # rad/s: as unknown as the heading (rad) by default
        elif nm == "yaw":
            mean[i] = p.heading
            var[i] = p.heading_sigma**2
        elif nm in ("bax", "bay"):
            var[i] = cfg.bias.accel_sigma0**2
        elif nm == "bgz":
            var[i] = cfg.bias.gyro_sigma0**2
        elif nm.startswith("b_"):
            a = nm[2:]
            fam = noise.per_id["uwb_range"].get(a, noise.family["uwb_range"])
            mean[i] = float(noise_from_dict(dict(fam)).mean)
            var[i] = cfg.bias.range_sigma0**2
        cov[i, i] = var[i]
    return Gaussian(mean, cov)


def _grid_for(cfg: RunConfig, log: Log, sensors: list[str], prior: Gaussian) -> Grid:
    d = cfg.dims
    if cfg.grid.bounds is not None:
        lo = np.array([b[0] for b in cfg.grid.bounds])
        hi = np.array([b[1] for b in cfg.grid.bounds])
    else:
        pts = []
        used: set[str] = set()
        for tab, cols in (
            ("uwb_range", ("anchor_id",)),
            ("uwb_tdoa", ("anchor_a", "anchor_b")),
            ("rssi", ("beacon_id",)),
        ):
            if tab in sensors:
                for c in cols:
                    used |= set(log.tables[tab][c].astype(str))
        anchors = _anchor_xyz(log)
        pts = [anchors[a][:d] for a in sorted(used) if a in anchors]
        if "qr" in sensors:
            q = log.tables["qr"]
            pts.extend(np.column_stack([q[c].to_numpy(np.float64) for c in ["x", "y", "z"][:d]]))
        pts.append(prior.mean[:d])
        P = np.asarray(pts)
        lo = P.min(axis=0) - cfg.grid.margin
        hi = P.max(axis=0) + cfg.grid.margin
        hi = np.where(hi - lo < cfg.grid.resolution, lo + cfg.grid.resolution, hi)
    return Grid.regular(lo, hi, cfg.grid.resolution)


def plan_run(log: Log, config: RunConfig) -> RunPlan:
    """Build the model, prior, stream and filter of a run, plus its layout (see ``docs/run.md``).

    Raises
    ------
    DataError
        A requested sensor the log lacks (naming it and the log's tables); empty tables.
    ConfigError
        Inconsistent choices (a control without its motion, a non-linear model for ``kf``,
        a grid with a high-dimensional state, a noise model for another sensor layout ...).
    """
    cfg = config
    sensors = _select_sensors(cfg, log)
    kind = _resolve_motion(cfg, sensors)
    noise = _effective_noise(cfg, log, cfg.noise_file)
    base, names = _base_motion(kind, cfg, noise, log)
    n0 = int(base.dim)
    if cfg.bias.uwb_range:
        if "uwb_range" not in sensors:
            raise ConfigError("bias.uwb_range: needs 'uwb_range' in sensors")
        if cfg.filter == "grid":
            raise ConfigError(
                "bias.uwb_range: the grid filter's state must be the position only; use ekf, "
                "ukf or pf for bias estimation"
            )
    if cfg.bias.imu and kind != "inertial":
        raise ConfigError(f"bias.imu: needs motion 'inertial' (resolved motion: {kind!r})")
    models, parts, bias_ids, info = _build_streams(log, sensors, cfg, noise, n0, kind)
    motion: Any = base
    if bias_ids:
        motion = RangeBiasMotion(base, len(bias_ids), cfg.bias.range_walk)
        names = names + [f"b_{a}" for a in bias_ids]
    controls = frozenset(
        s for s in sensors if s in CONTROL_TABLES and not (kind == "ctrv" and s in _CTRV_MEASURED)
    )
    model = StateSpaceModel(motion, models, controls)
    stream = _merge_stream(parts)
    pos, prior_kind, prior_t = _position_prior(
        cfg.prior.kind, cfg, log, sensors, models, noise, info["tag_height"]
    )
    prior = _full_prior(pos, names, cfg, bias_ids, noise)
    if cfg.filter == "kf":
        bad = [k for k, s in models.items() if not getattr(s, "is_linear", False)]
        if not motion.is_linear or bad:
            what = f"motion {kind!r}" if not motion.is_linear else f"sensors {bad[:3]}"
            raise ConfigError(
                f"filter: 'kf' needs linear models, but {what} "
                f"{'is' if not motion.is_linear else 'are'} non-linear; use 'ekf' or 'ukf'"
            )
        filt: Any = KalmanFilter()
    elif cfg.filter == "ekf":
        filt = ExtendedKalmanFilter()
    elif cfg.filter == "ukf":
        filt = UnscentedKalmanFilter()
    elif cfg.filter == "pf":
        pc = cfg.particles
        filt = ParticleFilter(
            pc.n_particles,
            pc.resampler,
            pc.ess_threshold,
            angle_indices=tuple(getattr(motion, "angle_indices", ())),
        )
    else:
        filt = GridFilter(_grid_for(cfg, log, sensors, prior))
    gate: dict[str, float] = {}
    for name in models:
        sc = cfg.sensor.get(name.split("/")[0])  # ctrv's gyro / odometry have no [sensor.*]
        gp = 1.0 if sc is None else sc.gate_prob
        if gp < 1.0:
            gate[name] = gp
    pos_cols = tuple(range(cfg.dims))
    yaw = names.index("yaw") if "yaw" in names else None
    resolved = {
        "filter": cfg.filter,
        "motion": kind,
        "sensors": sensors,
        "controls": sorted(controls),
        "prior": prior_kind,
        "prior_mean": prior.mean.tolist(),
        "prior_std": np.sqrt(np.diag(prior.cov)).tolist(),
        "tag_height": info["tag_height"],
        "range_bias_anchors": bias_ids,
        "noise_keys_applied": noise.applied,
        "qr_latency": cfg.sensor["qr"].latency if "qr" in sensors else 0.0,
    }
    if math.isfinite(prior_t):
        resolved["prior_data_t"] = prior_t
    logger.debug("planned run: %s", resolved)
    return RunPlan(model, prior, stream, filt, gate, tuple(names), pos_cols, yaw, resolved, cfg)


def build_run(log: Log, config: RunConfig) -> tuple[StateSpaceModel, Gaussian, Stream, Any]:
    """``(model, prior, stream, filter)`` for :func:`~roboloc.filters.run.run_filter`.

    Sensor models are named ``uwb_range/<anchor>``, ``uwb_tdoa/<a>-<b>``, ``qr``,
    ``rssi/<beacon>``, ``baro``; controls ``odometry``, ``wheels``, ``imu``. The stream is all
    selected tables merged in time order (ties: table order, then row order). See
    :func:`plan_run` for the layout (state names, gates) as well.
    """
    p = plan_run(log, config)
    return p.model, p.prior, p.stream, p.filt


def localize(log_or_path: Log | str | Path, config: RunConfig | None = None) -> Estimate:
    """Run the configured filter over a log.

    Parameters
    ----------
    log_or_path : Log, str or Path
        A :class:`~roboloc.io.log.Log` or its folder.
    config : RunConfig, optional
        Defaults to :meth:`RunConfig.load` () (the packaged defaults: EKF over every sensor).

    Returns
    -------
    Estimate
        Filtered states per epoch, covariances, per-sensor innovations / NIS / gate decisions,
        ESS (particle filter), runtime, the configuration and the :class:`FilterResult`.
    """
    cfg = RunConfig.load() if config is None else config
    log = log_or_path if isinstance(log_or_path, Log) else read_log(log_or_path)
    start = time.perf_counter()
    plan = plan_run(log, cfg)
    build_s = time.perf_counter() - start
    res = run_filter(
        plan.filt,
        plan.model,
        plan.prior,
        plan.stream,
        rng=cfg.seed,
        on_nan=cfg.on_nan,
        gate_prob=plan.gate_prob or None,
    )
    resolved = {**plan.resolved, "build_s": build_s}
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
    }
    cfg = RunConfig.load(config, overrides=overrides)
    target = Path(out)
    if target.exists() and not overwrite:
        raise ConfigError(f"{target}: already exists; pass overwrite=True (--overwrite) to replace")
    est = localize(log_dir, cfg)
    return write_estimate(est, target, overwrite=overwrite)
