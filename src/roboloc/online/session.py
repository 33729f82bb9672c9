"""The streaming session behind ``roboloc stream`` (see :mod:`roboloc.online`)."""

from __future__ import annotations

import logging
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
    NumericalError,
    RobolocError,
    ShapeError,
    TimeOrderError,
    UnknownSensorError,
)
from roboloc.filters.online import OnlineFilter
from roboloc.filters.run import gate_thresholds
from roboloc.io.log import TABLES, Log, read_log
from roboloc.online._engine import CONTROL, GATED, compiled_engine
from roboloc.online._plausible import ROW_RULES, RowRules
from roboloc.online._rows import RowConverter
from roboloc.pipeline.build import TABLE_BUILDERS
from roboloc.pipeline.config import MEASUREMENT_TABLES, SENSOR_TABLES, RunConfig
from roboloc.pipeline.localize import RunPlan, plan_run

__all__ = ["StreamCounts", "StreamEstimate", "StreamSession", "parse_row"]

logger = logging.getLogger(__name__)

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
    implausible : int, rows the plausibility rules dropped (or refused under
        ``on_implausible = "raise"``); by rule in :attr:`StreamSession.implausible`
    numerical : int, measurements whose update failed numerically (skipped, belief kept)
    warmup : int, rows buffered to plan the run (applied once it is planned)
    """

    rows: int = 0
    accepted: int = 0
    controls: int = 0
    reordered: int = 0
    dropped_late: int = 0
    malformed: int = 0
    gated: int = 0
    implausible: int = 0
    numerical: int = 0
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


# ---- session -------------------------------------------------------------------------------


class _PythonEngine:
    """:class:`~roboloc.filters.online.OnlineFilter` behind the compiled engine's interface
    (for models without a compiled form, the particle filter and the grid)."""

    def __init__(self, online: OnlineFilter) -> None:
        self._of = online

    @property
    def t(self) -> float:
        return self._of.t

    @property
    def mean(self) -> Array:
        return self._of.mean

    @property
    def cov(self) -> Array:
        return self._of.cov

    def process(self, t: float, sensor: str, z: Array, sigma: float = math.nan) -> int:
        info = self._of.process(t, sensor, z, sigma)
        if info is None:
            return CONTROL
        return 1 if bool(getattr(info, "accepted", True)) else GATED


@dataclass
class _Planned:
    plan: RunPlan
    engine: Any
    rows: RowConverter
    sensors: frozenset[str]
    pos: Any  # position entries of the state: a slice, or an index list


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
    max_gap_s : float
        A row stamped more than this after the newest row so far is implausible (rule
        ``time_jump``: a clock jump, or a time in milliseconds): applied, it would move the
        belief so far ahead that every later row is older than the reordering window. Gaps
        up to it are predicted over as any gap (the uncertainty grows). Default 1 hour;
        ``inf`` turns the rule off.

    Notes
    -----
    Engine: with the config's ``backend`` ``"auto"`` (default) or ``"compiled"``, a KF / EKF /
    UKF whose motion and sensors have compiled forms runs one compiled step per measurement
    (:mod:`roboloc.filters.backends._step`); anything else runs the filter's Python steps
    through :class:`~roboloc.filters.online.OnlineFilter` (``backend = "compiled"`` then
    raises :class:`ConfigError` naming the piece). ``engine`` and ``engine_reason`` say which.

    Plausibility: every row is checked by the per-row rules of
    :mod:`roboloc.online._plausible` (negative range, range beyond the anchors' reach, TDOA
    beyond its baseline, control beyond a physical bound) and for a jump of the clock (rule
    ``time_jump``, ``max_gap_s``) under the config's
    ``on_implausible``: ``"drop"`` drops and counts it (one warning per rule), ``"raise"``
    refuses it with a :class:`DataError` naming the rule (the session goes on). The rules that
    need many rows run on the warm-up rows when the run is planned; what they drop is counted
    too (``counts.implausible``, :attr:`implausible` by rule).
    """

    setup: Log | str | Path
    config: RunConfig | None = None
    window_s: float = 0.5
    warmup_s: float = 1.0
    max_warmup_s: float = 30.0
    max_gap_s: float = 3600.0
    counts: StreamCounts = field(default_factory=StreamCounts)
    _buffer: list[tuple[str, dict[str, Any]]] = field(default_factory=list, repr=False)
    _planned: _Planned | None = field(default=None, repr=False)
    _log: Log | None = field(default=None, repr=False)
    _plan_error: str = field(default="", repr=False)
    _rules: RowRules | None = field(default=None, repr=False)
    _newest: float = field(default=math.nan, init=False, repr=False)
    #: rows dropped (or refused) by each plausibility rule
    implausible: dict[str, int] = field(default_factory=dict, init=False)
    #: ``"compiled"`` or ``"reference"`` once the run is planned
    engine: str = field(default="", init=False)
    #: why the compiled engine was not used (empty when it is)
    engine_reason: str = field(default="", init=False)

    def __post_init__(self) -> None:
        self.config = RunConfig.load() if self.config is None else self.config
        for name in ("window_s", "warmup_s", "max_warmup_s"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0.0):
                raise ConfigError(f"{name}: expected a time >= 0 s, got {v}")
        if not float(self.max_gap_s) > 0.0:  # inf: no limit
            raise ConfigError(f"max_gap_s: expected a time > 0 s, got {self.max_gap_s}")
        self._log = self.setup if isinstance(self.setup, Log) else read_log(self.setup)
        self._rules = RowRules(self._log)
        self.implausible = dict.fromkeys((*ROW_RULES, "time_jump"), 0)
        if self.config.backend != "reference" and self.config.filter in ("kf", "ekf", "ukf"):
            # load the compiled step now, not on the first measurement (a failure here is
            # reported when the run is planned, which then takes the Python path)
            try:
                from roboloc.filters.backends._step import warm

                warm(unscented=self.config.filter == "ukf")
            except Exception as exc:
                logger.debug("stream: compiled step not loaded: %s", exc)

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
        assert self._rules is not None and self.config is not None
        hit = self._rules.check(table, cols)
        if hit is not None and (not self.config.sensors or table in self.config.sensors):
            return self._implausible(*hit)
        t = cols["t"]
        newest = self._newest
        if t > newest + self.max_gap_s:
            return self._implausible(
                "time_jump",
                f"{table}: t={t!r} s is {t - newest:.6g} s after the newest row (t={newest!r} s),"
                f" more than max_gap_s={self.max_gap_s:g} s: a clock jump, or a time in "
                "milliseconds?",
            )
        if t > newest or newest != newest:
            self._newest = t
        if self._planned is None:
            self._buffer.append((table, cols))
            self.counts.warmup += 1
            return self._try_plan(final=False)
        return self._apply_rows(table, cols)

    def _implausible(self, rule: str, message: str, n: int = 1) -> list[StreamEstimate]:
        assert self.config is not None
        self.counts.implausible += n
        first = self.implausible.get(rule, 0) == 0
        self.implausible[rule] = self.implausible.get(rule, 0) + n
        if self.config.on_implausible == "raise":
            raise DataError(f"{message} (on_implausible = 'raise'; 'drop' drops such rows)")
        if first:
            logger.warning("stream: %s; dropped (further ones are counted only)", message)
        return []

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
        engine = self._engine(plan, t0)
        ctx, kind = plan.build_context, plan.motion_kind
        builders = {name: kind.tables.get(name, TABLE_BUILDERS[name]) for name in SENSOR_TABLES}
        used = frozenset(s.split("/")[0] for s in plan.stream.sensors) | frozenset(
            plan.resolved.get("sensors", ())
        )
        pcols = tuple(int(i) for i in plan.position_columns)
        pos: Any = slice(0, len(pcols)) if pcols == tuple(range(len(pcols))) else list(pcols)
        self._planned = _Planned(plan, engine, RowConverter(builders, ctx), used, pos)
        self.counts.warmup = 0
        self._buffer = []
        # what the whole-log rules dropped from the warm-up rows
        dropped = dict((plan.resolved.get("plausibility") or {}).get("dropped") or {})
        for rule, k in dropped.items():
            if int(k):
                self.counts.implausible += int(k)
                self.implausible[rule] = self.implausible.get(rule, 0) + int(k)
        out: list[StreamEstimate] = []
        # the warm-up rows go in as the offline run sees them: merged in time order
        for m in plan.stream:
            out.extend(self._apply(m.t, m.sensor, m.z, float(getattr(m, "sigma", math.nan))))
        return out

    def _engine(self, plan: RunPlan, t0: float) -> Any:
        """The compiled engine when the run has one (and the config allows it), else the
        Python steps."""
        backend = plan.config.backend
        if backend != "reference":
            gates = gate_thresholds(plan.gate_prob, plan.model)
            got = compiled_engine(
                plan.filt, plan.model, plan.prior, t0, u0=plan.u0, gates=gates,
                window_s=self.window_s,
            )  # fmt: skip
            if not isinstance(got, str):
                self.engine, self.engine_reason = "compiled", ""
                return got
            if backend == "compiled":
                raise ConfigError(f"backend='compiled': stream: {got}")
            self.engine_reason = got
        self.engine = "reference"
        assert self.config is not None
        return _PythonEngine(
            OnlineFilter(
                plan.filt,
                plan.model,
                plan.prior,
                t0,
                rng=int(self.config.seed),
                u0=plan.u0,
                gate_prob=plan.gate_prob,
                window_s=self.window_s,
            )
        )

    # ---- filtering
    def _apply_rows(self, table: str, row: dict[str, Any]) -> list[StreamEstimate]:
        p = self._planned
        assert p is not None
        if table not in p.sensors:
            return []  # a table the run does not use (e.g. truth-like extras): ignored
        try:
            converted = p.rows.convert(table, row)
        except DataError:
            self.counts.malformed += 1
            raise
        out: list[StreamEstimate] = []
        for t, sensor, z, sigma in converted:
            out.extend(self._apply(t, sensor, z, sigma))
        return out

    def _apply(
        self, t: float, sensor: str, z: Array, sigma: float = math.nan
    ) -> list[StreamEstimate]:
        p = self._planned
        assert p is not None
        eng = p.engine
        late = t < eng.t
        try:
            r = eng.process(t, sensor, z, sigma)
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
        except (ShapeError, DataError) as exc:
            self.counts.malformed += 1
            raise DataError(str(exc)) from None
        except NumericalError:
            self.counts.numerical += 1
            raise
        if r == CONTROL:
            self.counts.controls += 1
        else:
            self.counts.accepted += 1
            if r == GATED:
                self.counts.gated += 1
        if late:
            self.counts.reordered += 1
        pos = p.pos
        mean, cov = eng.mean, eng.cov
        if isinstance(pos, slice):
            position = mean[pos].copy()
            position_cov = cov[pos, pos].copy()
        else:
            position = np.asarray(mean[pos], dtype=np.float64)
            position_cov = np.asarray(cov[np.ix_(pos, pos)], dtype=np.float64)
        return [
            StreamEstimate(
                t=eng.t,
                position=position,
                position_cov=position_cov,
                sensor=sensor,
                accepted=r != GATED,
                reordered=late,
            )
        ]

    def run(self, rows: Iterable[Any]) -> list[StreamEstimate]:
        """Feed every row (malformed, implausible and numerically failed ones are counted and
        skipped), then close."""
        out: list[StreamEstimate] = []
        for row in rows:
            try:
                out.extend(self.feed(row))
            except (DataError, NumericalError):
                continue
        out.extend(self.close())
        return out
