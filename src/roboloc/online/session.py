"""The streaming session behind ``roboloc stream`` (see :mod:`roboloc.online`)."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from roboloc.errors import (
    ConfigError,
    DataError,
    RobolocError,
    TimeOrderError,
    UnknownSensorError,
)
from roboloc.filters.online import OnlineFilter
from roboloc.io.log import TABLES, Log, read_log
from roboloc.pipeline.build import TABLE_BUILDERS
from roboloc.pipeline.config import MEASUREMENT_TABLES, SENSOR_TABLES, RunConfig
from roboloc.pipeline.localize import RunPlan, plan_run

__all__ = ["StreamCounts", "StreamEstimate", "StreamSession", "parse_row"]

Array = NDArray[np.float64]


@dataclass
class StreamCounts:
    """What happened to the rows of a session (printed by ``roboloc stream`` at the end).

    Attributes
    ----------
    rows : int, rows offered (malformed included)
    accepted : int, measurements applied by the filter (gated ones included)
    controls : int, control inputs (IMU, odometry) applied
    reordered : int, measurements that arrived late and were applied in time order
    dropped_late : int, measurements older than the reordering window (dropped)
    malformed : int, rows refused before the filter (bad JSON, unknown table, bad value)
    gated : int, measurements the chi-square gate rejected
    warmup : int, rows buffered to plan the run (applied once it is planned)
    """

    rows: int = 0
    accepted: int = 0
    controls: int = 0
    reordered: int = 0
    dropped_late: int = 0
    malformed: int = 0
    gated: int = 0
    warmup: int = 0

    def as_dict(self) -> dict[str, int]:
        """The counts by name."""
        return dict(self.__dict__)


@dataclass(frozen=True)
class StreamEstimate:
    """The belief after one row.

    Attributes
    ----------
    t : float, time of the belief, s
    position : (d,) m
    position_cov : (d, d) m^2
    sensor : str, what was applied (``"uwb_range/A1"``, ``"imu"`` ...)
    accepted : bool, False when the gate rejected the measurement
    reordered : bool, the measurement arrived late and was applied at its time
    """

    t: float
    position: Array
    position_cov: Array
    sensor: str
    accepted: bool = True
    reordered: bool = False

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready form (what ``roboloc stream`` writes per line)."""
        return {
            "t": self.t,
            "position": self.position.tolist(),
            "position_sd": np.sqrt(np.clip(np.diag(self.position_cov), 0.0, None)).tolist(),
            "position_cov": self.position_cov.tolist(),
            "sensor": self.sensor,
            "accepted": self.accepted,
            "reordered": self.reordered,
        }


# ---- rows ----------------------------------------------------------------------------------


def parse_row(row: Any) -> tuple[str, dict[str, Any]]:
    """Check one input row: ``{"table": NAME, "t": .., <the table's columns>}``.

    Returns ``(table, columns)`` with ids as text and numbers as float.

    Raises
    ------
    DataError
        Not an object, unknown table, a missing column, a non-numeric or non-finite value.
    """
    if not isinstance(row, Mapping):
        raise DataError(f"expected a JSON object, got {type(row).__name__}")
    table = row.get("table")
    if table not in SENSOR_TABLES:
        raise DataError(f"key 'table': expected one of {list(SENSOR_TABLES)}, got {table!r}")
    spec = TABLES[str(table)]
    out: dict[str, Any] = {}
    for col in spec.columns:
        if col not in row:
            if col in spec.required:
                raise DataError(f"{table}: missing key {col!r} (needs {list(spec.required)})")
            continue
        v = row[col]
        if col in spec.ids:
            if not isinstance(v, str | int) or isinstance(v, bool):
                raise DataError(f"{table}: key {col!r}: expected text, got {v!r}")
            out[col] = str(v)
            continue
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise DataError(f"{table}: key {col!r}: expected a number, got {v!r}")
        if not math.isfinite(float(v)):
            raise DataError(f"{table}: key {col!r}: expected a finite number, got {v!r}")
        out[col] = float(v)
    extra = sorted(set(row) - set(spec.columns) - {"table"})
    if extra:
        raise DataError(f"{table}: unknown key {extra[0]!r} (known: {list(spec.columns)})")
    return str(table), out


class _Column:
    """The part of a pandas Series the table builders use, over one small array."""

    __slots__ = ("_v",)

    def __init__(self, values: Any) -> None:
        self._v = values

    def to_numpy(self, dtype: Any = None) -> Any:
        return np.asarray(self._v, dtype=dtype)

    def astype(self, kind: Any) -> _Column:
        return _Column([kind(x) for x in self._v])

    def tolist(self) -> list[Any]:
        return list(self._v)


class _Rows:
    """The part of a DataFrame the table builders use, for the rows of one table.

    Converting a row through the builders (not a hand-written copy of them) keeps one
    definition of every sensor; this stand-in avoids a DataFrame per measurement.
    """

    __slots__ = ("_cols",)

    def __init__(self, cols: dict[str, list[Any]]) -> None:
        self._cols = cols

    @property
    def columns(self) -> list[str]:
        return list(self._cols)

    def __getitem__(self, name: str) -> _Column:
        return _Column(self._cols[name])

    def __len__(self) -> int:
        return len(self._cols["t"])


# ---- session -------------------------------------------------------------------------------


@dataclass
class _Planned:
    plan: RunPlan
    online: OnlineFilter
    builders: dict[str, Any]
    ctx: Any
    sensors: frozenset[str]


@dataclass
class StreamSession:
    """Plan a run from the first rows, then filter every row as it arrives.

    Parameters
    ----------
    setup : Log, str or Path
        A log folder (or Log) whose ``meta.toml`` and ``anchors.csv`` describe the set-up
        (anchors, dims, tag height); its sensor tables are not used.
    config : RunConfig, optional
        The run config (``roboloc run --config``); default the packaged defaults.
    window_s : float
        Reordering window, s: a measurement up to this much older than the newest one
        applied is applied at its time (roll back and replay); older ones are dropped.
    warmup_s : float
        Seconds of rows to buffer before planning (the multilateration prior needs ranges).
    max_warmup_s : float
        Give up (ConfigError) when no run can be planned from this many seconds of rows.
    """

    setup: Log | str | Path
    config: RunConfig | None = None
    window_s: float = 0.5
    warmup_s: float = 1.0
    max_warmup_s: float = 30.0
    counts: StreamCounts = field(default_factory=StreamCounts)
    _buffer: list[tuple[str, dict[str, Any]]] = field(default_factory=list, repr=False)
    _planned: _Planned | None = field(default=None, repr=False)
    _log: Log | None = field(default=None, repr=False)
    _plan_error: str = field(default="", repr=False)

    def __post_init__(self) -> None:
        self.config = RunConfig.load() if self.config is None else self.config
        for name in ("window_s", "warmup_s", "max_warmup_s"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0.0):
                raise ConfigError(f"{name}: expected a time >= 0 s, got {v}")
        self._log = self.setup if isinstance(self.setup, Log) else read_log(self.setup)

    @property
    def planned(self) -> bool:
        """Whether the run is planned (warm-up over)."""
        return self._planned is not None

    @property
    def plan(self) -> RunPlan | None:
        """The run's plan once the warm-up is over."""
        return None if self._planned is None else self._planned.plan

    # ---- input
    def feed(self, row: Any) -> list[StreamEstimate]:
        """Offer one row; returns the estimates it produced (several when a warm-up ends).

        Raises
        ------
        DataError
            A malformed row (counted in ``counts.malformed``; the session goes on).
        """
        self.counts.rows += 1
        try:
            table, cols = parse_row(row)
        except DataError:
            self.counts.malformed += 1
            raise
        if self._planned is None:
            self._buffer.append((table, cols))
            self.counts.warmup += 1
            return self._try_plan(final=False)
        return self._apply_rows(table, [cols])

    def close(self) -> list[StreamEstimate]:
        """End of input: plan from whatever was buffered if the warm-up never ended."""
        if self._planned is None and self._buffer:
            return self._try_plan(final=True)
        return []

    # ---- planning
    def _span(self) -> float:
        ts = [c["t"] for _, c in self._buffer]
        return max(ts) - min(ts)

    def _try_plan(self, *, final: bool) -> list[StreamEstimate]:
        span = self._span()
        if span < self.warmup_s and not final:
            return []
        assert self._log is not None and self.config is not None
        tables: dict[str, pd.DataFrame] = {}
        for name in dict.fromkeys(t for t, _ in self._buffer):
            rows = [c for t, c in self._buffer if t == name]
            cols = [c for c in TABLES[name].columns if any(c in r for r in rows)]
            df = pd.DataFrame({c: [r.get(c) for r in rows] for c in cols})
            tables[name] = df.sort_values("t", kind="stable").reset_index(drop=True)
        if not any(n in MEASUREMENT_TABLES for n in tables):
            if final:
                raise ConfigError("stream: no measurement rows arrived; nothing to localize")
            return []
        log = Log(
            meta=dict(self._log.meta),
            anchors=self._log.anchors,
            truth=pd.DataFrame({"t": [], "x": [], "y": []}),
            tables=tables,
        )
        try:
            plan = plan_run(log, self.config)
        except RobolocError as exc:
            self._plan_error = str(exc)
            if final or span >= self.max_warmup_s:
                raise ConfigError(
                    f"stream: cannot plan the run from {span:.1f} s of rows: {exc}"
                ) from None
            return []
        t0 = float(plan.t0) if plan.t0 is not None else float(plan.stream.times[0])
        online = OnlineFilter(
            plan.filt,
            plan.model,
            plan.prior,
            t0,
            rng=int(self.config.seed),
            u0=plan.u0,
            gate_prob=plan.gate_prob,
            window_s=self.window_s,
        )
        ctx, kind = plan.build_context, plan.motion_kind
        builders = {name: kind.tables.get(name, TABLE_BUILDERS[name]) for name in SENSOR_TABLES}
        used = frozenset(s.split("/")[0] for s in plan.stream.sensors) | frozenset(
            plan.resolved.get("sensors", ())
        )
        self._planned = _Planned(plan, online, builders, ctx, used)
        self.counts.warmup = 0
        self._buffer = []
        out: list[StreamEstimate] = []
        # the warm-up rows go in as the offline run sees them: merged in time order
        for m in plan.stream:
            out.extend(self._apply(m.t, m.sensor, m.z))
        return out

    # ---- filtering
    def _apply_rows(self, table: str, rows: list[dict[str, Any]]) -> list[StreamEstimate]:
        p = self._planned
        assert p is not None
        if table not in p.sensors:
            return []  # a table the run does not use (e.g. truth-like extras): ignored
        frame = _Rows({c: [r[c] for r in rows] for c in rows[0]})
        out: list[StreamEstimate] = []
        for t_part, names, z in p.builders[table](p.ctx, frame, {}):
            for k in range(len(names)):
                out.extend(self._apply(float(t_part[k]), names[k], z[k]))
        return out

    def _apply(self, t: float, sensor: str, z: Array) -> list[StreamEstimate]:
        p = self._planned
        assert p is not None
        late = t < p.online.t
        try:
            info = p.online.process(t, sensor, z)
        except TimeOrderError:
            self.counts.dropped_late += 1
            return []
        except UnknownSensorError:
            # e.g. an anchor first heard after the warm-up: the planned model has no state
            # or sensor for it
            self.counts.malformed += 1
            raise DataError(
                f"{sensor}: not in the run planned from the warm-up (sensors: "
                f"{sorted(p.plan.model.sensors)})"
            ) from None
        if info is None:
            self.counts.controls += 1
            accepted = True
        else:
            self.counts.accepted += 1
            accepted = bool(getattr(info, "accepted", True))
            if not accepted:
                self.counts.gated += 1
        if late:
            self.counts.reordered += 1
        idx = list(p.plan.position_columns)
        mean, cov = p.online.mean, p.online.cov
        return [
            StreamEstimate(
                t=p.online.t,
                position=np.asarray(mean[idx], dtype=np.float64),
                position_cov=np.asarray(cov[np.ix_(idx, idx)], dtype=np.float64),
                sensor=sensor,
                accepted=accepted,
                reordered=late,
            )
        ]

    def run(self, rows: Iterable[Any]) -> list[StreamEstimate]:
        """Feed every row (malformed ones are counted and skipped), then close."""
        out: list[StreamEstimate] = []
        for row in rows:
            try:
                out.extend(self.feed(row))
            except DataError:
                continue
        out.extend(self.close())
        return out
