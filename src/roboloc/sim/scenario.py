"""Scenario files: a TOML description of a world, a trajectory and a sensor suite.

:func:`load_scenario` parses a scenario strictly: every key is known, every value has the
expected type and range, and errors are :class:`~roboloc.errors.ConfigError` messages that
give the file and the key path (``sensors.uwb_range.noise.sigma: expected a value > 0, got
-0.1``). An anchor layout that cannot determine the position for the configured sensor and
``dims`` (too few anchors, all on one line / in one plane) is an
:class:`~roboloc.errors.ObservabilityError` (checked by
:func:`roboloc.models.sensors.anchors_layout_check`). The format is documented in
``docs/scenario_format.md``.
"""

from __future__ import annotations

import math
import numbers
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from roboloc.errors import ConfigError, ModelError, ObservabilityError
from roboloc.models.noise import Gaussian1D, Nlos, NoiseFamily, noise_from_dict
from roboloc.models.sensors import anchors_layout_check
from roboloc.sim import trajectory as traj
from roboloc.sim.world import Anchor, Obstacle, QrMarker, Room, World

__all__ = [
    "DEFAULT_REFERENCE_SIGMA",
    "SENSOR_KINDS",
    "TRAJECTORY_KINDS",
    "ReferenceSpec",
    "Scenario",
    "SensorSpec",
    "TrajectorySpec",
    "load_scenario",
    "parse_scenario",
]

DEFAULT_REFERENCE_SIGMA = 0.0015 / 3.0
"""Reference-system standard deviation (m): the laser meter's +-1.5 mm read as a 3-sigma bound."""

SENSOR_KINDS = ("imu", "uwb_range", "uwb_tdoa", "odometry", "wheels", "qr", "rssi", "baro")
"""Sensor table names a scenario may configure (one sensor per kind, named like its log table)."""

TRAJECTORY_KINDS = ("straight_line", "polar_pattern", "waypoints", "smooth_random")
"""Trajectory generators of :mod:`roboloc.sim.trajectory`."""


@dataclass(frozen=True)
class TrajectorySpec:
    """Which trajectory to drive.

    Attributes
    ----------
    kind : str
        One of :data:`TRAJECTORY_KINDS`.
    speed : float
        Cruise speed (m/s).
    rate_hz : float
        Sampling rate of the truth (Hz); every sensor rate must divide it.
    params : dict
        Remaining keyword arguments of the generator (arrays as numpy arrays).
    """

    kind: str
    speed: float
    rate_hz: float
    params: dict[str, Any] = field(default_factory=dict)

    def build(self, rng: np.random.Generator, world: World, z: float = 0.0) -> traj.Trajectory:
        """Generate the trajectory (``rng`` is used by ``smooth_random`` only).

        ``z`` is the height (m) given to 2-D points (the tag height above floor 0).
        """
        p = dict(self.params)
        if self.kind == "straight_line":
            start = p.pop("start")
            return traj.straight_line(
                _lift(start, z), p.pop("heading", 0.0), self.speed, rate=self.rate_hz, **p
            )
        if self.kind == "polar_pattern":
            center = p.pop("center", world.center[:2])
            return traj.polar_pattern(_lift(center, z), speed=self.speed, rate=self.rate_hz, **p)
        if self.kind == "waypoints":
            pts = np.asarray(p.pop("points"), dtype=np.float64)
            if pts.ndim == 2 and pts.shape[1] == 2:
                pts = np.column_stack([pts, np.full(pts.shape[0], z)])
            return traj.waypoints(pts, self.speed, rate=self.rate_hz, **p)
        bounds = p.pop("bounds", world.bounds)
        duration = p.pop("duration")
        return traj.smooth_random(bounds, duration, self.speed, self.rate_hz, rng, z=z, **p)


def _lift(p: Any, z: float) -> np.ndarray:
    a = np.asarray(p, dtype=np.float64)
    return np.array([a[0], a[1], z]) if a.shape == (2,) else a


@dataclass(frozen=True)
class SensorSpec:
    """One simulated sensor.

    Attributes
    ----------
    kind : str
        One of :data:`SENSOR_KINDS` (also the log table name).
    rate_hz : float
        Sample rate (Hz).
    dropout : float
        Probability that a scheduled measurement is missing, in [0, 1].
    noise : dict of str to noise family
        Error families by role (``"noise"``; odometry ``"noise_v"`` / ``"noise_omega"``).
    nlos : Nlos or None
        UWB: random positive extra path (m) added on top of the obstacles' ``nlos_bias``
        whenever the line of sight to the anchor is blocked.
    options : dict
        Kind-specific settings (anchor ids, IMU parameters, QR radius ...).
    """

    kind: str
    rate_hz: float
    dropout: float = 0.0
    noise: dict[str, NoiseFamily] = field(default_factory=dict)
    nlos: Nlos | None = None
    options: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class ReferenceSpec:
    """The reference measurement system through which ``truth.csv`` is seen.

    Attributes
    ----------
    sigma : float
        Standard deviation per axis (m), >= 0 (0: truth.csv equals truth_clean.csv). Default
        :data:`DEFAULT_REFERENCE_SIGMA`: the paper's laser meter, +-1.5 mm read as 3 sigma.
    decision_fixes : bool
        Also write ``reference.csv``: the reference readings at the decision points (where the
        paper measured the robot with the laser meter).
    """

    sigma: float = DEFAULT_REFERENCE_SIGMA
    decision_fixes: bool = True


@dataclass(frozen=True, eq=False)
class Scenario:
    """A parsed scenario.

    Attributes
    ----------
    name : str
        Scenario name (defaults to the file stem).
    world : World
        Geometry.
    trajectory : TrajectorySpec
        Motion.
    sensors : dict of str to SensorSpec
        By kind, in file order.
    reference : ReferenceSpec
        Reference measurement system.
    dims : int
        2 (planar position, fixed tag height) or 3.
    duration : float or None
        Simulated time (s); None: the trajectory's own length.
    tag_height : float
        Height (m) of the tag / IMU above the trajectory's points (2-D points lie at z = 0).
    description : str
        Free text.
    path : Path or None
        Source file.
    """

    name: str
    world: World
    trajectory: TrajectorySpec
    sensors: dict[str, SensorSpec]
    reference: ReferenceSpec = field(default_factory=ReferenceSpec)
    dims: int = 2
    duration: float | None = None
    tag_height: float = 0.0
    description: str = ""
    path: Path | None = None


# --------------------------------------------------------------------------------------------
# strict reading


class _Table:
    """A TOML table being consumed key by key; :meth:`done` rejects what is left."""

    def __init__(self, data: Any, path: str, file: str) -> None:
        self.file = file
        self.path = path
        if not isinstance(data, Mapping):
            raise self.error("", f"expected a table, got {_tname(data)} {data!r}")
        self.data = dict(data)
        self.used: set[str] = set()

    def key(self, k: str) -> str:
        return f"{self.path}.{k}" if self.path else k

    def error(self, k: str, msg: str) -> ConfigError:
        where = self.key(k) if k else (self.path or "(top level)")
        return ConfigError(f"{self.file}: {where}: {msg}")

    def has(self, k: str) -> bool:
        return k in self.data

    def raw(self, k: str, default: Any = None) -> Any:
        self.used.add(k)
        return self.data.get(k, default)

    def _get(self, k: str, required: bool) -> tuple[bool, Any]:
        self.used.add(k)
        if k not in self.data:
            if required:
                raise self.error(k, "missing required key")
            return False, None
        return True, self.data[k]

    def number(
        self,
        k: str,
        default: float | None = None,
        *,
        required: bool = False,
        ge: float | None = None,
        gt: float | None = None,
        le: float | None = None,
    ) -> float:
        ok, v = self._get(k, required)
        if not ok:
            return default  # type: ignore[return-value]
        bound = []
        if ge is not None:
            bound.append(f">= {ge:g}")
        if gt is not None:
            bound.append(f"> {gt:g}")
        if le is not None:
            bound.append(f"<= {le:g}")
        want = "a number" + (" " + " and ".join(bound) if bound else "")
        if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v):
            raise self.error(k, f"expected {want}, got {_tname(v)} {v!r}")
        x = float(v)
        if (
            (ge is not None and x < ge)
            or (gt is not None and x <= gt)
            or (le is not None and x > le)
        ):
            raise self.error(k, f"expected {want}, got {v!r}")
        return x

    def integer(
        self,
        k: str,
        default: int | None = None,
        *,
        required: bool = False,
        ge: int | None = None,
        choices: tuple[int, ...] | None = None,
    ) -> int:
        ok, v = self._get(k, required)
        if not ok:
            return default  # type: ignore[return-value]
        want = "an integer" + (f" >= {ge}" if ge is not None else "")
        if choices:
            want = "one of " + ", ".join(map(str, choices))
        if isinstance(v, bool) or not isinstance(v, numbers.Integral):
            raise self.error(k, f"expected {want}, got {_tname(v)} {v!r}")
        if (ge is not None and v < ge) or (choices and v not in choices):
            raise self.error(k, f"expected {want}, got {v!r}")
        return int(v)

    def boolean(self, k: str, default: bool) -> bool:
        ok, v = self._get(k, False)
        if not ok:
            return default
        if not isinstance(v, bool):
            raise self.error(k, f"expected true or false, got {_tname(v)} {v!r}")
        return v

    def string(
        self,
        k: str,
        default: str | None = None,
        *,
        required: bool = False,
        choices: tuple[str, ...] | None = None,
    ) -> str:
        ok, v = self._get(k, required)
        if not ok:
            return default  # type: ignore[return-value]
        if not isinstance(v, str):
            raise self.error(k, f"expected a string, got {_tname(v)} {v!r}")
        if choices and v not in choices:
            raise self.error(k, f"expected one of {list(choices)}, got {v!r}")
        return v

    def vector(
        self,
        k: str,
        lengths: tuple[int, ...],
        default: Any = None,
        *,
        required: bool = False,
        scalar_ok: bool = False,
        ge: float | None = None,
    ) -> np.ndarray | None:
        ok, v = self._get(k, required)
        if not ok:
            return None if default is None else np.asarray(default, dtype=np.float64)
        want = f"an array of {' or '.join(map(str, lengths))} numbers"
        if scalar_ok:
            want += " or a number"
        if scalar_ok and isinstance(v, numbers.Real) and not isinstance(v, bool):
            v = [v] * lengths[0]
        if (
            not isinstance(v, list)
            or len(v) not in lengths
            or not all(
                isinstance(e, numbers.Real) and not isinstance(e, bool) and math.isfinite(e)
                for e in v
            )
        ):
            raise self.error(k, f"expected {want}, got {_tname(v)} {v!r}")
        a = np.asarray(v, dtype=np.float64)
        if ge is not None and np.any(a < ge):
            raise self.error(k, f"expected values >= {ge:g}, got {v!r}")
        return a

    def rvector(self, k: str, lengths: tuple[int, ...]) -> np.ndarray:
        """A required vector."""
        v = self.vector(k, lengths, required=True)
        if v is None:  # pragma: no cover - required=True raises first
            raise self.error(k, "missing required key")
        return v

    def matrix(
        self, k: str, cols: tuple[int, ...], *, min_rows: int, required: bool = False
    ) -> np.ndarray | None:
        ok, v = self._get(k, required)
        if not ok:
            return None
        want = f"an array of >= {min_rows} points of {' or '.join(map(str, cols))} numbers"
        good = (
            isinstance(v, list)
            and len(v) >= min_rows
            and all(
                isinstance(r, list)
                and len(r) in cols
                and len(r) == len(v[0])
                and all(isinstance(e, numbers.Real) and not isinstance(e, bool) for e in r)
                for r in v
            )
        )
        if not good:
            raise self.error(k, f"expected {want}, got {v!r}")
        return np.asarray(v, dtype=np.float64)

    def strings(self, k: str) -> list[str] | None:
        ok, v = self._get(k, False)
        if not ok:
            return None
        if not isinstance(v, list) or not all(isinstance(e, str) for e in v):
            raise self.error(k, f"expected an array of strings, got {v!r}")
        return list(v)

    def table(self, k: str, *, required: bool = False) -> _Table | None:
        ok, v = self._get(k, required)
        if not ok:
            return None
        if not isinstance(v, Mapping):
            raise self.error(k, f"expected a table, got {_tname(v)} {v!r}")
        return _Table(v, self.key(k), self.file)

    def tables(self, k: str) -> list[_Table]:
        ok, v = self._get(k, False)
        if not ok:
            return []
        if not isinstance(v, list) or not all(isinstance(e, Mapping) for e in v):
            raise self.error(k, f"expected an array of tables ([[{self.key(k)}]]), got {v!r}")
        return [_Table(e, f"{self.key(k)}[{i}]", self.file) for i, e in enumerate(v)]

    def done(self) -> None:
        left = [k for k in self.data if k not in self.used]
        if left:
            raise self.error(left[0], f"unknown key; allowed keys here are {sorted(self.used)}")


def _tname(v: Any) -> str:
    return {
        bool: "boolean",
        int: "integer",
        float: "float",
        str: "string",
        list: "array",
        dict: "table",
    }.get(type(v), type(v).__name__)


def _noise(t: _Table, k: str, default: NoiseFamily | None) -> NoiseFamily | None:
    sub = t.table(k)
    if sub is None:
        return default
    # pre-check the common scale keys so a negative sigma names its key path and bound
    for key in ("sigma", "scale", "sigma1", "sigma2", "bias_sigma", "bias_mean"):
        if sub.has(key):
            sub.number(key, gt=0.0)
    for key in ("bias", "bias1", "bias2", "nu", "weight2"):
        if sub.has(key):
            sub.number(key)
    if sub.has("family"):
        sub.string("family")
    try:
        fam = noise_from_dict(sub.data, where=sub.path)
    except ConfigError as exc:
        raise ConfigError(f"{t.file}: {exc}") from exc
    if fam.family == "dropout":
        raise sub.error(
            "family", "a dropout is not an additive error; use the sensor's 'dropout' key"
        )
    return fam


# --------------------------------------------------------------------------------------------
# world


def _world(t: _Table | None) -> World:
    if t is None:
        return World.paper_lab()
    preset = t.string("preset", None, choices=("paper_lab",))
    height = t.number("anchor_height", None, gt=0.0)
    if height is not None and preset is None:
        raise t.error("anchor_height", "only valid with preset = 'paper_lab'")
    name = t.string("name", preset or "world")
    rooms: list[Room] = []
    for r in t.tables("rooms"):
        lo = r.rvector("min", (2,))
        hi = r.rvector("max", (2,))
        rooms.append(
            _guard(
                r,
                lambda r=r, lo=lo, hi=hi: Room(
                    r.string("name", f"room{len(rooms)}"),
                    lo,
                    hi,
                    r.integer("floor", 0),
                    r.number("floor_z", 0.0),
                    r.number("height", 3.0, gt=0.0),
                ),
            )
        )
        r.done()
    anchors = [_anchor(a, "uwb") for a in t.tables("anchors")]
    beacons = [_anchor(a, "ble") for a in t.tables("beacons")]
    obstacles = [_obstacle(o) for o in t.tables("obstacles")]
    markers: list[QrMarker] = []
    for m in t.tables("markers"):
        pos = m.rvector("position", (2, 3))
        markers.append(
            _guard(
                m,
                lambda m=m, pos=pos: QrMarker(
                    m.string("id", required=True), pos, m.integer("floor", 0)
                ),
            )
        )
        m.done()
    t.done()
    if preset == "paper_lab":
        base = World.paper_lab(anchor_height=height or 2.0)
        w = base.with_items(
            rooms=rooms, anchors=anchors, obstacles=obstacles, markers=markers, beacons=beacons
        )
        return _guard(t, lambda: World(w.rooms, w.anchors, w.obstacles, w.markers, w.beacons, name))
    if not rooms:
        raise t.error("rooms", "missing; give [[world.rooms]] tables or preset = 'paper_lab'")
    return _guard(
        t,
        lambda: World(
            tuple(rooms), tuple(anchors), tuple(obstacles), tuple(markers), tuple(beacons), name
        ),
    )


def _guard(t: _Table, make: Any) -> Any:
    try:
        return make()
    except ConfigError as exc:
        if str(exc).startswith(t.file):
            raise
        raise t.error("", str(exc)) from exc
    except ModelError as exc:
        raise t.error("", str(exc)) from exc


def _anchor(a: _Table, kind: str) -> Anchor:
    aid = a.string("id", required=True)
    pos = a.rvector("position", (3,))
    floor = a.integer("floor", 0)
    a.done()
    return _guard(a, lambda: Anchor(aid, pos, floor, kind))  # type: ignore[arg-type]


def _obstacle(o: _Table) -> Obstacle:
    kind = o.string("kind", required=True, choices=("box", "wall"))
    bias = o.number("nlos_bias", 0.0, ge=0.0)
    material = o.string("material", "generic")
    name = o.string("name", "")
    if kind == "box":
        lo = o.rvector("min", (3,))
        hi = o.rvector("max", (3,))
        o.done()
        return _guard(o, lambda: Obstacle.box(lo, hi, nlos_bias=bias, material=material, name=name))
    start = o.rvector("start", (2,))
    end = o.rvector("end", (2,))
    z0 = o.number("z_min", 0.0)
    z1 = o.number("z_max", 3.0)
    o.done()
    return _guard(
        o,
        lambda: Obstacle.wall(
            start, end, z_min=z0, z_max=z1, nlos_bias=bias, material=material, name=name
        ),
    )


# --------------------------------------------------------------------------------------------
# trajectory


def _trajectory(t: _Table, duration: float | None) -> TrajectorySpec:
    kind = t.string("kind", required=True, choices=TRAJECTORY_KINDS)
    speed = t.number("speed", required=True, gt=0.0)
    rate = t.number("rate_hz", 100.0, gt=0.0)
    p: dict[str, Any] = {}

    def num(k: str, **kw: Any) -> None:
        v = t.number(k, None, **kw)
        if v is not None:
            p[k] = v

    if kind == "straight_line":
        p["start"] = t.rvector("start", (2, 3))
        num("heading")
        num("length", gt=0.0)
        num("duration", gt=0.0)
        num("accel", gt=0.0)
        if ("length" in p) == ("duration" in p):
            raise t.error("length", "give exactly one of 'length' (m) and 'duration' (s)")
    elif kind == "polar_pattern":
        c = t.vector("center", (2, 3))
        if c is not None:
            p["center"] = c
        num("outer_radius", gt=0.0)
        n = t.integer("n_rays", None, ge=1)
        if n is not None:
            p["n_rays"] = n
        laps = t.integer("n_laps", None, ge=1)
        if laps is not None:
            p["n_laps"] = laps
        for k in ("accel", "turn_rate", "turn_accel"):
            num(k, gt=0.0)
        num("dwell", ge=0.0)
        num("start_angle")
    elif kind == "waypoints":
        p["points"] = t.matrix("points", (2, 3), min_rows=2, required=True)
        for k in ("accel", "turn_rate", "turn_accel"):
            num(k, gt=0.0)
        num("dwell", ge=0.0)
    else:
        b = t.matrix("bounds", (2,), min_rows=2)
        if b is not None:
            if b.shape != (2, 2):
                raise t.error(
                    "bounds", f"expected [[x_min, y_min], [x_max, y_max]], got {b.tolist()}"
                )
            p["bounds"] = b
        num("duration", gt=0.0)
        if "duration" not in p:
            if duration is None:
                raise t.error("duration", "smooth_random needs a duration (here or top-level)")
            p["duration"] = duration
        num("accel", gt=0.0)
        num("margin", ge=0.0)
        num("min_turn_radius", gt=0.0)
        h = t.integer("n_harmonics", None, ge=1)
        if h is not None:
            p["n_harmonics"] = h
    t.done()
    return TrajectorySpec(kind, speed, rate, p)


# --------------------------------------------------------------------------------------------
# sensors


_MAX_RATE_RATIO = 1e9  # trajectory samples per sensor sample


def _rate(s: _Table, default: float, traj_rate: float) -> float:
    r = s.number("rate_hz", default, gt=0.0)
    ratio = traj_rate / r
    if not math.isfinite(ratio) or ratio > _MAX_RATE_RATIO:
        raise s.error(
            "rate_hz",
            f"expected at least one sample per {_MAX_RATE_RATIO:g} trajectory samples "
            f"(trajectory rate {traj_rate:g} Hz), got {r:g}",
        )
    if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise s.error(
            "rate_hz",
            f"expected a rate that divides the trajectory rate {traj_rate:g} Hz "
            f"(sensors sample the truth grid), got {r:g}",
        )
    return r


def _anchor_ids(s: _Table, key: str, pool: tuple[Anchor, ...], what: str) -> list[str]:
    ids = s.strings(key)
    known = [a.id for a in pool]
    if ids is None:
        return known
    for i in ids:
        if i not in known:
            raise s.error(key, f"unknown {what} id {i!r}; the world has {known}")
    if len(set(ids)) != len(ids):
        raise s.error(key, f"duplicate ids in {ids}")
    return ids


def _layout(s: _Table, key: str, world: World, ids: list[str], dims: int, kind: str) -> None:
    pos = np.array([world.anchor(i).position for i in ids]).reshape(-1, 3)
    try:
        anchors_layout_check(pos, dims, kind)
    except ObservabilityError as exc:
        raise ObservabilityError(f"{s.file}: {s.key(key)} {ids}: {exc}") from exc


def _range_scale(s: _Table, ids: list[str]) -> float | dict[str, float] | None:
    """``range_scale``: the range-proportional error s of z = (1 + s) d + ..., one number for
    every anchor or a table anchor -> number; each > -1."""
    if not s.has("range_scale"):
        return None
    v = s.raw("range_scale")

    def one(x: Any, where: str) -> float:
        if isinstance(x, bool) or not isinstance(x, numbers.Real) or not math.isfinite(x):
            raise s.error(where, f"expected a number > -1, got {_tname(x)} {x!r}")
        if float(x) <= -1.0:
            raise s.error(where, f"expected a number > -1, got {x!r}")
        return float(x)

    if isinstance(v, Mapping):
        unknown = sorted(set(v) - set(ids))
        if unknown:
            raise s.error("range_scale", f"anchor {unknown[0]!r} is not one of {ids}")
        return {str(a): one(x, f"range_scale.{a}") for a, x in v.items()}
    return one(v, "range_scale")


def _sensor(
    kind: str,
    s: _Table,
    world: World,
    dims: int,
    traj_rate: float,
    calibrated: Mapping[str, NoiseFamily] | None = None,
) -> SensorSpec:
    """One sensor; ``calibrated`` holds noise families from a noise-model file, used where the
    sensor table gives no ``noise`` of its own (an explicit ``noise`` wins)."""
    cal = dict(calibrated or {})
    noise: dict[str, NoiseFamily] = {}
    nlos = None
    opts: dict[str, Any] = {}
    default_rate = {"imu": traj_rate, "qr": traj_rate}.get(kind, 10.0)
    rate = _rate(s, default_rate, traj_rate)
    dropout = s.number("dropout", 0.0, ge=0.0, le=1.0)
    if dropout >= 1.0:
        raise s.error(
            "dropout",
            "1.0 drops every measurement (the table would be empty); use a value below 1 or "
            "remove the sensor",
        )
    if kind == "imu":
        opts["accel_sigma"] = s.number("accel_sigma", 0.05, ge=0.0)
        opts["gyro_sigma"] = s.number("gyro_sigma", 0.005, ge=0.0)
        for k in ("accel_bias", "gyro_bias"):
            v = s.vector(k, (3,), scalar_ok=True)
            if v is not None:
                opts[k] = tuple(v.tolist())
        for k in ("accel_scale", "gyro_scale"):
            v = s.vector(k, (3,), scalar_ok=True)
            if v is not None:
                if np.any(v <= 0):
                    raise s.error(k, f"expected values > 0, got {v.tolist()}")
                opts[k] = tuple(v.tolist())
        for k in ("accel_bias_walk", "gyro_bias_walk"):
            opts[k] = s.number(k, 0.0, ge=0.0)
    elif kind in ("uwb_range", "uwb_tdoa"):
        noise["noise"] = _noise(s, "noise", cal.get(kind, Gaussian1D(0.1)))  # type: ignore[assignment]
        n = _noise(s, "nlos", None)
        if n is not None and not isinstance(n, Nlos):
            raise s.error("nlos", f"expected family = 'nlos', got {n.family!r}")
        nlos = n
        ids = _anchor_ids(s, "anchors", world.anchors, "anchor")
        if kind == "uwb_range":
            _layout(s, "anchors", world, ids, dims, "range")
            scale = _range_scale(s, ids)
            if scale is not None:
                opts["range_scale"] = scale
        else:
            ref = s.string("reference_anchor", ids[0] if ids else None)
            if ref not in ids:
                raise s.error("reference_anchor", f"expected one of {ids}, got {ref!r}")
            _layout(s, "anchors", world, ids, dims, "tdoa")
            opts["reference_anchor"] = ref
        opts["anchors"] = ids
    elif kind == "rssi":
        noise["noise"] = _noise(s, "noise", cal.get(kind, Gaussian1D(4.0)))  # type: ignore[assignment]
        ids = _anchor_ids(s, "beacons", world.beacons, "beacon")
        if not ids:
            raise s.error("beacons", "no beacons: add [[world.beacons]] tables")
        opts["beacons"] = ids
        opts["p0_dbm"] = s.number("p0_dbm", -59.0)
        opts["path_loss_exponent"] = s.number("path_loss_exponent", 2.0, gt=0.0)
        opts["d0"] = s.number("d0", 1.0, gt=0.0)
        opts["d_min"] = s.number("d_min", 0.1, gt=0.0)
    elif kind == "baro":
        noise["noise"] = _noise(s, "noise", cal.get(kind, Gaussian1D(0.1)))  # type: ignore[assignment]
    elif kind == "odometry":
        noise["noise_v"] = _noise(s, "noise_v", Gaussian1D(0.02))  # type: ignore[assignment]
        noise["noise_omega"] = _noise(s, "noise_omega", Gaussian1D(0.01))  # type: ignore[assignment]
    elif kind == "wheels":
        noise["noise"] = _noise(s, "noise", Gaussian1D(0.01))  # type: ignore[assignment]
        opts["track_width"] = s.number("track_width", 0.4, gt=0.0)
    elif kind == "qr":
        opts["sigma"] = s.number("sigma", 0.002, gt=0.0)
        opts["radius"] = s.number("radius", 0.05, gt=0.0)
        opts["source"] = s.string("source", "markers", choices=("markers", "decision_points"))
        if opts["source"] == "markers" and not world.markers:
            raise s.error(
                "source",
                "the world has no QR markers; add [[world.markers]] or use "
                "source = 'decision_points'",
            )
    s.done()
    return SensorSpec(kind, rate, dropout, noise, nlos, opts)


# --------------------------------------------------------------------------------------------
# entry points


def _calibrated_noise(top: _Table, base_dir: Path | None) -> dict[str, NoiseFamily]:
    """Noise families of the file named by the top-level ``noise_model`` key (a noise-model
    file written by ``roboloc calibrate``), for the sensor kinds the simulator draws with one
    family (``uwb_range``, ``uwb_tdoa``, ``rssi``, ``baro``)."""
    path = top.string("noise_model", None)
    if path is None:
        return {}
    from roboloc.calibrate.noisefile import NoiseModel

    p = Path(path)
    if not p.is_absolute() and base_dir is not None:
        p = base_dir / p
    if not p.is_file():
        raise top.error("noise_model", f"noise-model file not found: {p}")
    from roboloc.io.text import check_utf8

    check_utf8(p)  # NoiseModel.load reads text without naming a bad byte's offset
    nm = NoiseModel.load(p)
    out: dict[str, NoiseFamily] = {}
    for kind in ("uwb_range", "uwb_tdoa", "rssi", "baro"):
        if kind in nm.sensors:
            fam = nm.noise_for(kind)
            if isinstance(fam, NoiseFamily):
                out[kind] = fam
    return out


def _move_s(length: float, speed: float, accel: float) -> float:
    """Upper bound (s) of a trapezoidal-speed move: ``L / v + v / a`` bounds both the
    trapezoid and the triangle (``2 sqrt(L / a)``, by the AM-GM inequality)."""
    return length / speed + speed / accel


def _traj_duration(tr: TrajectorySpec) -> float | None:
    """Upper bound (s) of the trajectory's own length, from its parameters (None: unknown)."""
    p, v = tr.params, tr.speed
    turn = 2.0 * math.pi / p.get("turn_rate", math.pi / 2) + p.get("turn_rate", math.pi / 2) / (
        p.get("turn_accel", math.pi)
    )
    if "duration" in p:
        return float(p["duration"])
    if tr.kind == "straight_line" and "length" in p:
        return _move_s(float(p["length"]), v, float(p.get("accel", 2.0)))
    if tr.kind == "waypoints":
        pts = np.asarray(p["points"], dtype=np.float64)
        legs = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        a = float(p.get("accel", 2.0))
        moves = sum(_move_s(float(L), v, a) for L in legs)
        return moves + len(legs) * turn + len(pts) * float(p.get("dwell", 0.0))
    if tr.kind == "polar_pattern":
        rays = int(p.get("n_rays", 8)) * int(p.get("n_laps", 1))
        a, dwell = float(p.get("accel", 4.0)), float(p.get("dwell", 0.5))
        leg = _move_s(float(p.get("outer_radius", 0.5)), v, a)
        return dwell + rays * 2.0 * (leg + turn + dwell)
    return None


def _sim_duration(duration: float | None, tr: TrajectorySpec) -> float | None:
    """Upper bound (s) of the time simulated: the longer of the top-level ``duration`` and
    the trajectory's own length (the trajectory is generated whole either way)."""
    own = _traj_duration(tr)
    known = [d for d in (duration, own) if d is not None]
    return max(known) if known else None


def _check_memory(
    file: str, duration: float | None, tr: TrajectorySpec, sensors: Mapping[str, SensorSpec]
) -> None:
    """Refuse a scenario whose simulation would need more memory than the limit
    (:mod:`roboloc.limits`): duration x rates x streams, before anything is generated."""
    from roboloc.core.limits import check_memory, simulation_bytes

    dur = _sim_duration(duration, tr)
    if dur is None:
        return
    streams: dict[str, tuple[float, int]] = {}
    for kind, sp in sensors.items():
        n = len(sp.options.get("anchors", sp.options.get("beacons", ()))) or 1
        if kind == "uwb_tdoa":
            n = max(n - 1, 1)
        streams[kind] = (sp.rate_hz * (1.0 - sp.dropout), n)
    check_memory(
        f"{file}: simulating {dur:.6g} s (duration) at a trajectory rate of {tr.rate_hz:g} Hz"
        f" with {len(sensors)} sensor(s)",
        simulation_bytes(dur, tr.rate_hz, streams),
    )


def parse_scenario(
    data: Mapping[str, Any], *, file: str = "<scenario>", base_dir: Path | None = None
) -> Scenario:
    """Build a :class:`Scenario` from an already-parsed TOML mapping.

    Parameters
    ----------
    data : mapping
        The document (as from :func:`tomllib.load`).
    file : str
        Name used in error messages.
    base_dir : Path, optional
        Folder against which a relative ``noise_model`` path is resolved (the scenario file's
        folder when loaded with :func:`load_scenario`).

    Raises
    ------
    ConfigError
        Unknown key, wrong type or out-of-range value (message: file and key path).
    ObservabilityError
        The anchors of a UWB sensor cannot fix a ``dims``-D position.
    """
    top = _Table(data, "", file)
    name = top.string("name", Path(file).stem)
    description = top.string("description", "")
    dims = top.integer("dims", 2, choices=(2, 3))
    duration = top.number("duration", None, gt=0.0)
    tag_height = top.number("tag_height", 0.0)
    calibrated = _calibrated_noise(top, base_dir)
    world = _world(top.table("world"))
    tt = top.table("trajectory", required=True)
    if tt is None:  # pragma: no cover - required=True raises first
        raise top.error("trajectory", "missing required table")
    trajectory = _trajectory(tt, duration)
    ref_t = top.table("reference")
    reference = ReferenceSpec()
    if ref_t is not None:
        reference = ReferenceSpec(
            sigma=ref_t.number("sigma", DEFAULT_REFERENCE_SIGMA, ge=0.0),
            decision_fixes=ref_t.boolean("decision_fixes", True),
        )
        ref_t.done()
    sensors: dict[str, SensorSpec] = {}
    st = top.table("sensors")
    if st is not None:
        for kind in list(st.data):
            if kind not in SENSOR_KINDS:
                raise st.error(kind, f"unknown sensor; expected one of {list(SENSOR_KINDS)}")
            sub = st.table(kind)
            if sub is None:  # pragma: no cover - the key exists
                raise st.error(kind, "missing table")
            sensors[kind] = _sensor(kind, sub, world, dims, trajectory.rate_hz, calibrated)
        st.done()
    top.done()
    _check_memory(file, duration, trajectory, sensors)
    return Scenario(
        name=name,
        world=world,
        trajectory=trajectory,
        sensors=sensors,
        reference=reference,
        dims=dims,
        duration=duration,
        tag_height=tag_height,
        description=description,
    )


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file (format: ``docs/scenario_format.md``).

    Parameters
    ----------
    path : str or Path
        The ``.toml`` file.

    Returns
    -------
    Scenario

    Raises
    ------
    ConfigError
        Missing file, invalid TOML, unknown key, wrong type or out-of-range value; the message
        gives the file and the key path.
    ObservabilityError
        A UWB sensor's anchors cannot determine the position (too few, collinear / coplanar).
    """
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{p}: scenario file not found")
    from roboloc.io.text import read_text

    try:
        data = tomllib.loads(read_text(p))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: invalid TOML: {exc}") from None
    if "scenarios" in data and "axes" in data and "trajectory" not in data:
        raise ConfigError(
            f"{p}: a comparison campaign (keys 'scenarios', 'axes'), not a scenario; run it "
            f"with `roboloc compare {p} --out DIR`, or simulate one of its scenarios"
        )
    sc = parse_scenario(data, file=str(p), base_dir=p.parent)
    return Scenario(**{**sc.__dict__, "path": p})
