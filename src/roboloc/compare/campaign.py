"""Comparison campaigns: the strict campaign file, its axes and the run matrix.

A campaign names one or more scenarios and the axes of the comparison -- filter, sensor set,
dimension (2-D / 3-D), speed -- plus the replicates (seeds), run-config overrides per axis
value and the statistics to report (format: ``docs/campaign_format.md``). :func:`plan`
expands it into :class:`RunSpec` s (one per configuration and replicate) and the
configurations that cannot work, each with its reason (never silently dropped).

A run is a pure function of its :class:`RunSpec`: the log is simulated from
``sim_seed``, derived from the campaign seed and the log's coordinates (scenario, dims,
speed, replicate) -- so every filter and sensor set of one replicate sees the same world
(paired comparisons) -- and the filter's own randomness (particle filter) from
``run_seed``, derived from every coordinate. Both are stable hashes (SHA-256 into
:class:`numpy.random.SeedSequence`), so any run can be redone alone.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import logging
import math
import tomllib
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from roboloc.errors import ConfigError, RobolocError

__all__ = [
    "AXES",
    "DEFAULT_COMPARE_AXES",
    "DEFAULT_METRICS",
    "FILTER_VALUES",
    "METRIC_DIRECTION",
    "SENSOR_VALUES",
    "Campaign",
    "Configuration",
    "RunSpec",
    "ScenarioRef",
    "derive_seed",
    "load_campaign",
    "parse_sensor_set",
    "plan",
]

logger = logging.getLogger(__name__)

FILTER_VALUES = ("kf", "ekf", "ukf", "grid", "pf")
"""Valid values of the ``filters`` axis (``roboloc.pipeline.config.FILTERS``)."""
SENSOR_VALUES = ("uwb_range", "uwb_tdoa", "imu", "odometry", "wheels", "qr", "rssi", "baro")
"""Log tables a sensor set ``a+b+c`` may combine (``roboloc.pipeline.config.SENSOR_TABLES``)."""
AXES = ("scenario", "filter", "sensors", "dims", "speed")
"""The coordinates of a configuration, in this order."""
DEFAULT_METRICS = ("rmse_m", "cep95_m", "rmse_over_pcrlb", "nees_in_bounds_frac", "runtime_s")
"""Metrics summarised per configuration (mean, median, bootstrap CI)."""
DEFAULT_COMPARE_AXES = ("filter", "sensors", "dims", "speed", "scenario")
"""Paired comparisons are made between configurations differing in one of these axes."""
METRIC_DIRECTION = {
    "rmse_m": -1,
    "mean_m": -1,
    "median_m": -1,
    "p95_m": -1,
    "max_m": -1,
    "cep50_m": -1,
    "cep95_m": -1,
    "ate_m": -1,
    "rmse_over_pcrlb": -1,
    "nees_mean": 0,
    "nees_in_bounds_frac": 1,
    "pcrlb_rmse_m": 0,
    "runtime_s": -1,
    "wall_s": -1,
    "n_gated_total": 0,
}
"""Which way is better for a metric: -1 lower, +1 higher, 0 neither (no winner named)."""

# keys a campaign sets itself; refused in [run] / [overrides]
_AXIS_KEYS = ("filter", "sensors", "dims", "seed")
_TOP_KEYS = (
    "name",
    "description",
    "seed",
    "seeds",
    "scenarios",
    "axes",
    "scenario",
    "run",
    "overrides",
    "statistics",
)
_AXES_KEYS = ("filters", "sensors", "dims", "speeds")
_STAT_KEYS = (
    "metrics", "compare", "compare_axes", "n_boot", "confidence", "alpha", "ci_method"
)  # fmt: skip
_OVERRIDE_AXES = ("scenario", "filter", "sensors", "dims", "speed")


def parse_sensor_set(value: str, *, where: str = "sensors") -> str:
    """Normalise a sensor set ``"imu+uwb_range"`` (order kept, duplicates dropped).

    Raises
    ------
    ConfigError
        An empty set or an unknown sensor, listing the valid ones.
    """
    if not isinstance(value, str):
        raise ConfigError(
            f"{where}: expected a sensor set like 'imu+uwb_range', got {type(value).__name__} "
            f"{value!r}"
        )
    parts = [p.strip() for p in value.split("+") if p.strip()]
    if not parts:
        raise ConfigError(f"{where}: empty sensor set {value!r}; valid sensors: {SENSOR_VALUES}")
    for p in parts:
        if p not in SENSOR_VALUES:
            raise ConfigError(
                f"{where}: unknown sensor {p!r} in {value!r}; valid sensors (join with '+'): "
                f"{', '.join(SENSOR_VALUES)}"
            )
    return "+".join(dict.fromkeys(parts))


def derive_seed(campaign_seed: int, *coords: Any) -> int:
    """A 63-bit seed from the campaign seed and coordinates (stable across processes).

    The coordinates are serialised as JSON, hashed with SHA-256 and fed with the campaign
    seed to :class:`numpy.random.SeedSequence`; the first 64-bit word of its state (top bit
    cleared) is the seed. Python's ``hash`` is not used (it is salted per process).
    """
    text = json.dumps([_plain(c) for c in coords], sort_keys=True, separators=(",", ":"))
    digest = hashlib.sha256(text.encode("utf-8")).digest()
    words = [int.from_bytes(digest[i : i + 4], "little") for i in range(0, 32, 4)]
    ss = np.random.SeedSequence([int(campaign_seed), *words])
    return int(ss.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))


def _plain(v: Any) -> Any:
    if isinstance(v, float) and v.is_integer():
        return float(v)  # 1 and 1.0 hash alike only when typed alike: keep floats floats
    return v


@dataclass(frozen=True, eq=False)
class ScenarioRef:
    """One scenario of a campaign: its name, file and raw TOML document."""

    name: str
    path: Path | None
    data: dict[str, Any]

    @property
    def base_dir(self) -> Path | None:
        return None if self.path is None else self.path.parent

    @property
    def dims(self) -> int:
        d = self.data.get("dims", 2)
        return int(d) if isinstance(d, int) and not isinstance(d, bool) else 2

    @property
    def speed(self) -> float:
        tr = self.data.get("trajectory", {})
        v = tr.get("speed") if isinstance(tr, Mapping) else None
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise ConfigError(
                f"{self.path or self.name}: trajectory.speed: missing or not a number"
            )
        return float(v)

    @property
    def sensors(self) -> tuple[str, ...]:
        s = self.data.get("sensors", {})
        return tuple(s) if isinstance(s, Mapping) else ()


@dataclass(frozen=True, order=True)
class Configuration:
    """One cell of the matrix: scenario, filter, sensor set, dimension, speed (m/s)."""

    scenario: str
    filter: str
    sensors: str
    dims: int
    speed: float

    @property
    def label(self) -> str:
        """``paper_lab/ekf/imu+uwb_range/2d/1.0``: stable, human-readable, unique."""
        return f"{self.scenario}/{self.filter}/{self.sensors}/{self.dims}d/{_axis_key(self.speed)}"

    def as_dict(self) -> dict[str, Any]:
        return {
            "scenario": self.scenario,
            "filter": self.filter,
            "sensors": self.sensors,
            "dims": self.dims,
            "speed": self.speed,
        }

    def value(self, axis: str) -> Any:
        return getattr(self, axis)


@dataclass(frozen=True, eq=False)
class RunSpec:
    """Everything one run needs (picklable; shipped to worker processes / Dask workers).

    Attributes
    ----------
    config : Configuration
    replicate : int
        The seed index of the campaign (0, 1, ...).
    run_id : str
        16 hex digits of SHA-256 over everything the run depends on (campaign seed,
        coordinates, replicate, seeds, scenario document, run overrides): the file name of
        its row, and what ``--resume`` matches.
    sim_seed : int
        Seed of the simulated log (campaign seed, scenario, dims, speed, replicate).
    run_seed : int
        Seed of the filter (campaign seed and every coordinate).
    scenario_data : dict
        The scenario document with the campaign's edits (dims, speed, sensors kept).
    scenario_file : str
        For messages and relative paths of the scenario.
    run_overrides : dict
        Dotted run-config keys (``[run]`` then ``[overrides.<axis>.<value>]``), then the
        axes (filter, sensors, dims, seed).
    """

    config: Configuration
    replicate: int
    run_id: str
    sim_seed: int
    run_seed: int
    scenario_data: dict[str, Any]
    scenario_file: str
    run_overrides: dict[str, Any]


@dataclass(frozen=True, eq=False)
class Campaign:
    """A comparison campaign (see ``docs/campaign_format.md``).

    Attributes
    ----------
    name : str
    scenarios : tuple of ScenarioRef
    filters : tuple of str
        Values of :data:`FILTER_VALUES`.
    sensors : tuple of str
        Sensor sets ``"a+b"`` of :data:`SENSOR_VALUES`.
    dims : tuple of int or None
        2 and / or 3; None = each scenario's own ``dims``.
    speeds : tuple of float or None
        Cruise speeds (m/s) written into each scenario's ``[trajectory] speed``; None = each
        scenario's own.
    seeds : tuple of int
        Replicate indices.
    seed : int
        The campaign seed every run seed is derived from.
    scenario_edits : dict
        Keys merged into every scenario document (e.g. ``duration``).
    run : dict
        Dotted run-config keys for every run.
    overrides : dict
        ``{axis: {value: {dotted key: value}}}`` for the runs of one axis value.
    metrics, compare, compare_axes : tuple of str
    n_boot : int
        Bootstrap resamples.
    confidence : float
        Of the bootstrap intervals (0.95).
    alpha : float
        Family-wise error rate of the Holm-corrected paired tests.
    ci_method : {"percentile", "bca"}
        Bootstrap interval (:func:`roboloc.compare.stats.bootstrap_ci`).
    source : Path or None
        The campaign file.
    """

    name: str
    scenarios: tuple[ScenarioRef, ...]
    filters: tuple[str, ...]
    sensors: tuple[str, ...]
    dims: tuple[int, ...] | None
    speeds: tuple[float, ...] | None
    seeds: tuple[int, ...]
    seed: int = 0
    scenario_edits: dict[str, Any] = field(default_factory=dict)
    run: dict[str, Any] = field(default_factory=dict)
    overrides: dict[str, dict[str, dict[str, Any]]] = field(default_factory=dict)
    metrics: tuple[str, ...] = DEFAULT_METRICS
    compare: tuple[str, ...] = ("rmse_m",)
    compare_axes: tuple[str, ...] = DEFAULT_COMPARE_AXES
    n_boot: int = 2000
    confidence: float = 0.95
    alpha: float = 0.05
    ci_method: str = "percentile"
    description: str = ""
    source: Path | None = None

    # ---- construction ---------------------------------------------------------------------

    @classmethod
    def from_axes(
        cls,
        scenario: str | Path | Sequence[str | Path],
        *,
        filters: Iterable[str] | str = ("ekf",),
        sensors: Iterable[str] | str = ("uwb_range",),
        dims: Iterable[int] | str | None = None,
        speeds: Iterable[float] | str | None = None,
        seeds: int | Iterable[int] = 10,
        seed: int = 0,
        duration: float | None = None,
        run: Mapping[str, Any] | None = None,
        overrides: Mapping[str, Mapping[str, Mapping[str, Any]]] | None = None,
        name: str | None = None,
        **statistics: Any,
    ) -> Campaign:
        """A campaign from axis values, as the quick-matrix flags of ``roboloc compare``.

        ``filters`` / ``sensors`` / ``dims`` / ``speeds`` accept sequences or comma-separated
        strings (``"kf,ekf"``, ``"imu,imu+uwb_range"``, ``"2,3"``, ``"0.5,1.0"``); ``seeds``
        an int (replicates ``0 .. n-1``) or the replicate indices; ``duration`` (s) cuts
        every scenario; ``statistics`` are keys of ``[statistics]`` (``metrics``,
        ``compare``, ``compare_axes``, ``n_boot``, ``confidence``, ``alpha``).
        """
        paths = [scenario] if isinstance(scenario, str | Path) else list(scenario)
        doc: dict[str, Any] = {
            "name": name or "compare",
            "seed": seed,
            "seeds": seeds if isinstance(seeds, int) else list(seeds),
            "axes": {
                "filters": _split(filters, str),
                "sensors": _split(sensors, str),
            },
        }
        if dims is not None:
            doc["axes"]["dims"] = _split(dims, int, "dims")
        if speeds is not None:
            doc["axes"]["speeds"] = _split(speeds, float, "speeds")
        if duration is not None:
            doc["scenario"] = {"duration": duration}
        if run:
            doc["run"] = dict(run)
        if overrides:
            doc["overrides"] = {
                a: {str(k): dict(v) for k, v in t.items()} for a, t in overrides.items()
            }
        if statistics:
            doc["statistics"] = dict(statistics)
        refs = [_load_scenario_ref(Path(p), f"scenario {p}") for p in paths]
        return _parse(doc, "arguments", refs)

    def with_axes(self, **axes: Any) -> Campaign:
        """A copy with some axes replaced (``filters``, ``sensors``, ``dims``, ``speeds``,
        ``seeds``, ``seed``), validated like the file."""
        doc = self.to_document()
        for k, v in axes.items():
            if v is None:
                continue
            if k in _AXES_KEYS:
                conv = {"dims": int, "speeds": float}.get(k, str)
                doc["axes"][k] = _split(v, conv, k)
            elif k == "seeds":
                doc["seeds"] = v if isinstance(v, int) else list(v)
            elif k == "seed":
                doc["seed"] = v
            elif k == "duration":
                doc.setdefault("scenario", {})["duration"] = v
            else:
                raise ConfigError(
                    f"with_axes: unknown axis {k!r}; valid: {[*_AXES_KEYS, 'seeds', 'seed']}"
                )
        # overrides of axis values the narrowed axes no longer hold do not apply: drop them
        keep = {
            "filter": doc["axes"]["filters"],
            "sensors": doc["axes"]["sensors"],
            "dims": [str(d) for d in doc["axes"]["dims"]] if "dims" in doc["axes"] else None,
            "speed": [_axis_key(float(v)) for v in doc["axes"]["speeds"]]
            if "speeds" in doc["axes"]
            else None,
        }
        for axis, table in doc["overrides"].items():
            valid = keep.get(axis)
            if valid is not None:
                doc["overrides"][axis] = {v: t for v, t in table.items() if v in valid}
        return _parse(doc, "arguments", list(self.scenarios), source=self.source)

    def to_document(self) -> dict[str, Any]:
        """The campaign as a TOML-like document (scenario files as their names)."""
        axes: dict[str, Any] = {"filters": list(self.filters), "sensors": list(self.sensors)}
        if self.dims is not None:
            axes["dims"] = list(self.dims)
        if self.speeds is not None:
            axes["speeds"] = list(self.speeds)
        doc: dict[str, Any] = {
            "name": self.name,
            "description": self.description,
            "seed": self.seed,
            "seeds": list(self.seeds),
            "axes": axes,
            "scenario": copy.deepcopy(self.scenario_edits),
            "run": dict(self.run),
            "overrides": copy.deepcopy(self.overrides),
            "statistics": {
                "metrics": list(self.metrics),
                "compare": list(self.compare),
                "compare_axes": list(self.compare_axes),
                "n_boot": self.n_boot,
                "confidence": self.confidence,
                "alpha": self.alpha,
                "ci_method": self.ci_method,
            },
        }
        return doc

    def fingerprint(self) -> str:
        """SHA-256 of everything that determines the runs' results (for ``--resume``)."""
        doc = self.to_document()
        doc.pop("description", None)
        doc["scenario_documents"] = {s.name: s.data for s in self.scenarios}
        text = json.dumps(doc, sort_keys=True, default=str)
        return hashlib.sha256(text.encode("utf-8")).hexdigest()

    # ---- the matrix ---------------------------------------------------------------------

    def configurations(self) -> list[Configuration]:
        """Every combination of the axes, in a fixed order (scenario, filter, sensors, dims,
        speed)."""
        out = []
        for sc in self.scenarios:
            dims = self.dims if self.dims is not None else (sc.dims,)
            speeds = self.speeds if self.speeds is not None else (sc.speed,)
            for f, s, d, v in itertools.product(self.filters, self.sensors, dims, speeds):
                out.append(Configuration(sc.name, f, s, int(d), float(v)))
        return out

    def scenario(self, name: str) -> ScenarioRef:
        for s in self.scenarios:
            if s.name == name:
                return s
        raise ConfigError(
            f"scenario {name!r}: not in the campaign ({[s.name for s in self.scenarios]})"
        )

    def run_overrides(self, c: Configuration, run_seed: int) -> dict[str, Any]:
        """The dotted run-config keys of a configuration: ``[run]``, then each axis's
        ``[overrides.<axis>.<value>]`` in the order of :data:`AXES`, then the axes."""
        ov = dict(self.run)
        for axis in _OVERRIDE_AXES:
            table = self.overrides.get(axis, {})
            ov.update(table.get(_axis_key(c.value(axis)), {}))
        ov.update(
            {
                "filter": c.filter,
                "sensors": c.sensors.split("+"),
                "dims": c.dims,
                "seed": run_seed,
            }
        )
        return ov

    def scenario_document(self, c: Configuration) -> dict[str, Any]:
        """The scenario document of a configuration: the file, the ``[scenario]`` edits,
        ``dims``, ``trajectory.speed``, and only the sensors of the set (each simulated
        sensor has its own random stream, so leaving the others out changes nothing the
        kept ones measure, and an unused sensor cannot veto a dimension)."""
        ref = self.scenario(c.scenario)
        doc = _merge(ref.data, self.scenario_edits)
        doc["dims"] = c.dims
        tr = dict(doc.get("trajectory", {}))
        tr["speed"] = c.speed
        doc["trajectory"] = tr
        keep = c.sensors.split("+")
        doc["sensors"] = {k: v for k, v in dict(doc.get("sensors", {})).items() if k in keep}
        return doc

    def run_specs(self, configurations: Sequence[Configuration]) -> list[RunSpec]:
        """The runs of ``configurations`` x :attr:`seeds`, in that order."""
        specs = []
        for c in configurations:
            ref = self.scenario(c.scenario)
            doc = self.scenario_document(c)
            for r in self.seeds:
                coords = [c.scenario, c.filter, c.sensors, c.dims, c.speed, int(r)]
                sim_seed = derive_seed(self.seed, "log", c.scenario, c.dims, c.speed, int(r))
                run_seed = derive_seed(self.seed, "run", *coords)
                ov = self.run_overrides(c, run_seed)
                # the id hashes everything the run depends on: a finished run file is reused
                # by --resume only when its run would be exactly the same
                content = [self.seed, coords, sim_seed, run_seed, doc, ov]
                rid = hashlib.sha256(
                    json.dumps(content, sort_keys=True, separators=(",", ":"), default=str).encode()
                ).hexdigest()[:16]
                specs.append(
                    RunSpec(
                        config=c,
                        replicate=int(r),
                        run_id=rid,
                        sim_seed=sim_seed,
                        run_seed=run_seed,
                        scenario_data=doc,
                        scenario_file=str(ref.path or ref.name),
                        run_overrides=ov,
                    )
                )
        return specs


def _axis_key(v: Any) -> str:
    """An axis value as text: speeds with at least one decimal (``1.0``, ``0.25``)."""
    if isinstance(v, float):
        return f"{v:.1f}" if round(v, 1) == v else f"{v:g}"
    return str(v)


def _split(v: Any, conv: Callable[[Any], Any], what: str = "axis") -> list[Any]:
    items = [p.strip() for p in v.split(",") if p.strip()] if isinstance(v, str) else list(v)
    out = []
    for it in items:
        try:
            out.append(conv(it))
        except (TypeError, ValueError):
            raise ConfigError(f"{what}: cannot read {it!r} as {conv.__name__}") from None
    return out


def _merge(base: Mapping[str, Any], upd: Mapping[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(dict(base))
    for k, v in upd.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def _flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        # noise tables are values, not sub-tables
        if isinstance(v, Mapping) and not key.endswith(".noise"):
            out.update(_flatten(v, key))
        else:
            out[key] = v
    return out


def _load_scenario_ref(path: Path, what: str) -> ScenarioRef:
    if not path.is_file():
        raise ConfigError(f"{what}: scenario file not found")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from None
    if "scenarios" in data or "axes" in data:
        raise ConfigError(f"{what}: {path} is a campaign file, not a scenario")
    name = data.get("name", path.stem)
    if not isinstance(name, str) or not name:
        name = path.stem
    return ScenarioRef(name=name, path=path.resolve(), data=data)


def _check_keys(d: Any, allowed: Sequence[str], where: str, prefix: str) -> None:
    if not isinstance(d, Mapping):
        raise ConfigError(f"{where}: key {prefix!r}: expected a table, got {type(d).__name__}")
    for k in d:
        if k not in allowed:
            key = f"{prefix}.{k}" if prefix else k
            raise ConfigError(
                f"{where}: key {key!r}: unknown key; allowed keys are {list(allowed)}"
            )


def _str_list(v: Any, where: str, key: str, valid: Sequence[str] | None = None) -> tuple[str, ...]:
    if not isinstance(v, list) or not all(isinstance(e, str) for e in v):
        raise ConfigError(f"{where}: key {key!r}: expected an array of strings, got {v!r}")
    if valid is not None:
        for e in v:
            if e not in valid:
                raise ConfigError(
                    f"{where}: key {key!r}: unknown value {e!r}; valid values: {', '.join(valid)}"
                )
    return tuple(dict.fromkeys(v))


def _check_run_keys(ov: Mapping[str, Any], where: str, key: str) -> dict[str, Any]:
    from roboloc.pipeline.config import RunConfig

    flat = _flatten(ov)
    for k in flat:
        if k.split(".")[0] in _AXIS_KEYS:
            raise ConfigError(
                f"{where}: key '{key}.{k}': set by the campaign's axes / seeds; not allowed here"
            )
    try:
        RunConfig.from_dict(None, overrides=flat)
    except ConfigError as exc:
        raise ConfigError(f"{where}: key {key!r}: {exc}") from None
    return flat


def _parse(
    doc: Mapping[str, Any],
    where: str,
    scenarios: list[ScenarioRef],
    *,
    source: Path | None = None,
) -> Campaign:
    _check_keys(doc, _TOP_KEYS, where, "")
    name = doc.get("name", source.stem if source else "campaign")
    if not isinstance(name, str):
        raise ConfigError(f"{where}: key 'name': expected a string, got {name!r}")
    desc = doc.get("description", "")
    if not isinstance(desc, str):
        raise ConfigError(f"{where}: key 'description': expected a string, got {desc!r}")
    seed = doc.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"{where}: key 'seed': expected an integer >= 0, got {seed!r}")
    raw_seeds = doc.get("seeds", 10)
    if isinstance(raw_seeds, bool):
        raise ConfigError(f"{where}: key 'seeds': expected a count or an array of ints")
    if isinstance(raw_seeds, int):
        if raw_seeds < 1:
            raise ConfigError(
                f"{where}: key 'seeds': expected at least 1 replicate, got {raw_seeds} "
                "(the matrix would be empty)"
            )
        seeds = tuple(range(raw_seeds))
    elif isinstance(raw_seeds, list) and all(
        isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in raw_seeds
    ):
        if not raw_seeds:
            raise ConfigError(f"{where}: key 'seeds': empty list (the matrix would be empty)")
        seeds = tuple(dict.fromkeys(int(s) for s in raw_seeds))
    else:
        raise ConfigError(
            f"{where}: key 'seeds': expected a count >= 1 or an array of ints >= 0, got "
            f"{raw_seeds!r}"
        )
    if not scenarios:
        raise ConfigError(f"{where}: key 'scenarios': no scenario (the matrix would be empty)")
    names = [s.name for s in scenarios]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ConfigError(f"{where}: key 'scenarios': scenario names {dup} appear twice")
    axes = doc.get("axes", {})
    _check_keys(axes, _AXES_KEYS, where, "axes")
    filters = _str_list(axes.get("filters", ["ekf"]), where, "axes.filters", FILTER_VALUES)
    sensors_raw = axes.get("sensors", ["uwb_range"])
    if not isinstance(sensors_raw, list):
        raise ConfigError(f"{where}: key 'axes.sensors': expected an array of sensor sets")
    sensors = tuple(
        dict.fromkeys(
            parse_sensor_set(s, where=f"{where}: key 'axes.sensors'") for s in sensors_raw
        )
    )
    dims: tuple[int, ...] | None = None
    if "dims" in axes:
        dv = axes["dims"]
        if not isinstance(dv, list) or not all(
            isinstance(d, int) and not isinstance(d, bool) for d in dv
        ):
            raise ConfigError(f"{where}: key 'axes.dims': expected an array of 2 / 3, got {dv!r}")
        for d in dv:
            if d not in (2, 3):
                raise ConfigError(
                    f"{where}: key 'axes.dims': unknown value {d!r}; valid values: 2, 3"
                )
        dims = tuple(dict.fromkeys(dv))
    speeds: tuple[float, ...] | None = None
    if "speeds" in axes:
        sv = axes["speeds"]
        if not isinstance(sv, list) or not all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in sv
        ):
            raise ConfigError(
                f"{where}: key 'axes.speeds': expected an array of numbers, got {sv!r}"
            )
        for v in sv:
            if not (math.isfinite(float(v)) and float(v) > 0):
                raise ConfigError(f"{where}: key 'axes.speeds': expected speeds > 0 m/s, got {v!r}")
        speeds = tuple(dict.fromkeys(float(v) for v in sv))
    for axis, vals in (
        ("filters", filters),
        ("sensors", sensors),
        ("dims", dims),
        ("speeds", speeds),
    ):
        if vals is not None and len(vals) == 0:
            raise ConfigError(f"{where}: key 'axes.{axis}': empty (the matrix would be empty)")
    edits = doc.get("scenario", {})
    if not isinstance(edits, Mapping):
        raise ConfigError(f"{where}: key 'scenario': expected a table of scenario keys")
    for k in ("dims", "sensors", "name"):
        if k in edits:
            raise ConfigError(
                f"{where}: key 'scenario.{k}': set by the campaign (axes / scenario files); not "
                "allowed here"
            )
    if isinstance(edits.get("trajectory"), Mapping) and "speed" in edits["trajectory"]:
        raise ConfigError(
            f"{where}: key 'scenario.trajectory.speed': use axes.speeds for the speed"
        )
    run = _check_run_keys(doc.get("run", {}), where, "run")
    ov_raw = doc.get("overrides", {})
    _check_keys(ov_raw, _OVERRIDE_AXES, where, "overrides")
    overrides: dict[str, dict[str, dict[str, Any]]] = {}
    valid_of: dict[str, list[str]] = {
        "scenario": names,
        "filter": list(filters),
        "sensors": list(sensors),
        "dims": [str(d) for d in (dims or sorted({s.dims for s in scenarios}))],
        "speed": [_axis_key(v) for v in (speeds or sorted({s.speed for s in scenarios}))],
    }
    for axis, table in ov_raw.items():
        if not isinstance(table, Mapping):
            raise ConfigError(f"{where}: key 'overrides.{axis}': expected tables per axis value")
        overrides[axis] = {}
        for value, ov in table.items():
            key = parse_sensor_set(value, where=where) if axis == "sensors" else str(value)
            if axis == "speed":
                try:
                    key = _axis_key(float(value))
                except ValueError:
                    raise ConfigError(
                        f"{where}: key 'overrides.speed.{value}': not a speed"
                    ) from None
            if key not in valid_of[axis]:
                raise ConfigError(
                    f"{where}: key 'overrides.{axis}.{value}': {value!r} is not a value of the "
                    f"{axis} axis; valid values: {', '.join(valid_of[axis])}"
                )
            overrides[axis][key] = _check_run_keys(ov, where, f"overrides.{axis}.{value}")
    st = doc.get("statistics", {})
    _check_keys(st, _STAT_KEYS, where, "statistics")
    from roboloc.compare.runner import ROW_METRICS

    metrics = _str_list(
        st.get("metrics", list(DEFAULT_METRICS)), where, "statistics.metrics", ROW_METRICS
    )
    compare = _str_list(st.get("compare", ["rmse_m"]), where, "statistics.compare", ROW_METRICS)
    compare_axes = _str_list(
        st.get("compare_axes", list(DEFAULT_COMPARE_AXES)), where, "statistics.compare_axes", AXES
    )
    if not metrics:
        raise ConfigError(f"{where}: key 'statistics.metrics': empty")
    n_boot = st.get("n_boot", 2000)
    if isinstance(n_boot, bool) or not isinstance(n_boot, int) or n_boot < 100:
        raise ConfigError(
            f"{where}: key 'statistics.n_boot': expected an integer >= 100, got {n_boot!r}"
        )
    conf = st.get("confidence", 0.95)
    if isinstance(conf, bool) or not isinstance(conf, int | float) or not 0.5 <= conf < 1.0:
        raise ConfigError(
            f"{where}: key 'statistics.confidence': expected a number in [0.5, 1), got {conf!r}"
        )
    alpha = st.get("alpha", 0.05)
    if isinstance(alpha, bool) or not isinstance(alpha, int | float) or not 0.0 < alpha < 1.0:
        raise ConfigError(
            f"{where}: key 'statistics.alpha': expected a number in (0, 1), got {alpha!r}"
        )
    from roboloc.compare.stats import CI_METHODS

    ci_method = st.get("ci_method", "percentile")
    if ci_method not in CI_METHODS:
        raise ConfigError(
            f"{where}: key 'statistics.ci_method': unknown value {ci_method!r}; valid values: "
            f"{', '.join(CI_METHODS)}"
        )
    return Campaign(
        name=name,
        scenarios=tuple(scenarios),
        filters=filters,
        sensors=sensors,
        dims=dims,
        speeds=speeds,
        seeds=seeds,
        seed=int(seed),
        scenario_edits=dict(edits),
        run=run,
        overrides=overrides,
        metrics=metrics,
        compare=compare,
        compare_axes=compare_axes,
        n_boot=int(n_boot),
        confidence=float(conf),
        alpha=float(alpha),
        ci_method=str(ci_method),
        description=desc,
        source=source,
    )


def load_campaign(path: str | Path) -> Campaign:
    """Read and validate a campaign TOML file (``docs/campaign_format.md``).

    Scenario paths are relative to the campaign file.

    Raises
    ------
    ConfigError
        Missing file, invalid TOML, an unknown key (named), an unknown filter / sensor /
        axis value (listing the valid ones), an empty axis or seed list, a run-config
        override the run schema refuses.
    """
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{p}: campaign file not found")
    try:
        doc = tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: invalid TOML: {exc}") from None
    where = str(p)
    if "scenarios" not in doc:
        raise ConfigError(f"{where}: key 'scenarios': missing (an array of scenario files)")
    sc = doc["scenarios"]
    if not isinstance(sc, list) or not all(isinstance(s, str) for s in sc):
        raise ConfigError(f"{where}: key 'scenarios': expected an array of scenario file paths")
    refs = [_load_scenario_ref(p.parent / s, f"{where}: key 'scenarios': {s}") for s in sc]
    return _parse(doc, where, refs, source=p.resolve())


# --------------------------------------------------------------------------------------------
# planning: what runs, what is not applicable and why


def _static_reason(campaign: Campaign, c: Configuration) -> str | None:
    sens = c.sensors.split("+")
    ref = campaign.scenario(c.scenario)
    missing = [s for s in sens if s not in ref.sensors]
    if missing:
        return (
            f"scenario {c.scenario!r} simulates no {', '.join(missing)} "
            f"(its sensors: {', '.join(ref.sensors) or 'none'})"
        )
    if "baro" in sens and c.dims == 2:
        return "a barometer measures height; a 2-D run has no height state to correct"
    return None


def plan(campaign: Campaign) -> tuple[list[RunSpec], list[tuple[Configuration, str]]]:
    """The runs of a campaign and the configurations that are not applicable, with reasons.

    A configuration is not applicable when the scenario lacks one of its sensors, a
    barometer is asked for in 2-D, the scenario cannot be simulated with it (an
    :class:`~roboloc.errors.ObservabilityError`: e.g. coplanar anchors in 3-D), or the
    pipeline refuses to plan it on the replicate-0 log (:func:`roboloc.pipeline.plan_run`'s
    own message: a linear KF on ranges, IMU as the only input, a 3-D IMU run without a
    heading prior ...). Planning simulates one log per (scenario, sensor set, dims, speed).

    Raises
    ------
    ConfigError
        The scenario document itself is invalid (not a property of the configuration), or
        every configuration is not applicable (the matrix is empty).
    """
    from roboloc.errors import ObservabilityError
    from roboloc.pipeline import RunConfig, plan_run
    from roboloc.sim import parse_scenario, simulate

    runnable: list[Configuration] = []
    na: list[tuple[Configuration, str]] = []
    logs: dict[tuple[Any, ...], Any] = {}
    for c in campaign.configurations():
        why = _static_reason(campaign, c)
        if why is None:
            key = (c.scenario, c.sensors, c.dims, c.speed)
            if key not in logs:
                ref = campaign.scenario(c.scenario)
                doc = campaign.scenario_document(c)
                try:
                    sc = parse_scenario(doc, file=str(ref.path or ref.name), base_dir=ref.base_dir)
                    seed0 = derive_seed(
                        campaign.seed, "log", c.scenario, c.dims, c.speed, campaign.seeds[0]
                    )
                    logs[key] = simulate(sc, seed0)
                except ObservabilityError as exc:
                    logs[key] = f"the scenario cannot be simulated in {c.dims}-D: {exc}"
            log = logs[key]
            if isinstance(log, str):
                why = log
            else:
                ov = campaign.run_overrides(c, 0)
                try:
                    plan_run(log, RunConfig.from_dict(None, overrides=ov))
                except RobolocError as exc:
                    why = f"{type(exc).__name__}: {exc}"
        if why is None:
            runnable.append(c)
        else:
            logger.info("not applicable: %s: %s", c.label, why)
            na.append((c, why))
    if not runnable:
        first = na[0][1] if na else "no configuration"
        raise ConfigError(
            f"campaign {campaign.name!r}: no configuration is applicable ({len(na)} listed as "
            f"not applicable, e.g. {na[0][0].label if na else ''}: {first})"
        )
    return campaign.run_specs(runnable), na
