"""Plausibility rules: measurements a log can hold but the physical set-up cannot produce.

A wrong position given with confidence is worse than none, and a log can be valid (every cell
a finite number, times in order) yet say impossible things: a negative range, a range longer
than the anchors' layout allows, ranges in millimetres, timestamps in milliseconds, a sensor
stuck on one value, an anchor whose id or position in ``anchors.csv`` is wrong.
:func:`check_log` runs every rule of :data:`RULES` over a :class:`~roboloc.io.log.Log` and,
per the run's policy ``on_implausible``, either raises a :class:`~roboloc.errors.DataError`
naming the first finding (``"raise"``) or returns a log without the implausible rows / tables
and a :class:`PlausibilityReport` with the counts and one warning per finding (``"drop"``,
the default). The rules and their thresholds are documented in ``docs/bad_input.md``.

Thresholds (module constants, all in SI units):

* :data:`REACH_MARGIN_M`, :data:`REACH_MARGIN_FRACTION`: a range may exceed the anchors'
  extent ``D`` (the diagonal of their bounding box) by ``max(20 m, D)`` (a robot may drive
  well outside the anchors' box; the rule is for garbage values, sentinels, per-row unit
  slips);
* :data:`UNIT_RATIO`: a median range above ``10 D`` (or below ``D / 20``) is a unit mistake;
* :data:`RATE_RATIO`: a median interval ``>= 100`` (or ``<= 1/100``) times the stated period
  (``meta.toml [sensors.<table>] rate_hz``) is a time-unit mistake; without a stated rate,
  a control table (imu, odometry, wheels) with a median interval above
  :data:`MAX_CONTROL_DT` = 1 s or a measurement table above :data:`MAX_MEASUREMENT_DT` = 60 s
  (QR fixes, which arrive only when a marker is in view, have no interval to check: they are
  dropped with the rest when every other table's timestamps are implausible);
* :data:`STUCK_MIN_READINGS`, :data:`STUCK_MIN_SECONDS`: 20 identical consecutive readings of
  one stream spanning at least 2 s;
* :data:`ANCHOR_RESIDUAL_M`, :data:`ANCHOR_RESIDUAL_FRACTION`: an anchor whose ranges differ
  from a multilateration of the other anchors by a median of more than ``max(1 m, 0.05 D)``;
* :data:`TDOA_MARGIN_M`: a TDOA may exceed its anchors' baseline by at most 1 m;
* :data:`CONTROL_LIMITS`: odometry / wheel speeds above 50 m/s or turn rates above 50 rad/s,
  accelerations above 1000 m/s^2 (100 g) or rotation rates above 100 rad/s.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from roboloc.errors import ConfigError, DataError
from roboloc.io.log import Log

__all__ = [
    "ANCHOR_RESIDUAL_FRACTION",
    "ANCHOR_RESIDUAL_M",
    "CONTROL_LIMITS",
    "MAX_CONTROL_DT",
    "MAX_MEASUREMENT_DT",
    "POLICIES",
    "RATE_RATIO",
    "REACH_MARGIN_FRACTION",
    "REACH_MARGIN_M",
    "RULES",
    "STUCK_MIN_READINGS",
    "STUCK_MIN_SECONDS",
    "TDOA_MARGIN_M",
    "UNIT_RATIO",
    "Finding",
    "PlausibilityReport",
    "check_log",
]

logger = logging.getLogger(__name__)

Array = NDArray[np.float64]
Mask = NDArray[np.bool_]

POLICIES = ("raise", "drop")
"""Values of ``on_implausible``."""

REACH_MARGIN_M = 20.0
REACH_MARGIN_FRACTION = 1.0
UNIT_RATIO = 10.0
UNIT_RATIO_LOW = 1.0 / 20.0
RATE_RATIO = 100.0
MAX_CONTROL_DT = 1.0
MAX_MEASUREMENT_DT = 60.0
STUCK_MIN_READINGS = 20
STUCK_MIN_SECONDS = 2.0
ANCHOR_RESIDUAL_M = 1.0
ANCHOR_RESIDUAL_FRACTION = 0.05
ANCHOR_EPOCH_WINDOW = 0.2
ANCHOR_MAX_EPOCHS = 300
TDOA_MARGIN_M = 1.0
#: physical bounds of control readings: |value| above these is no robot's (units of the column)
CONTROL_LIMITS: dict[str, dict[str, float]] = {
    "odometry": {"v": 50.0, "omega": 50.0},  # m/s, rad/s
    "wheels": {"v_left": 50.0, "v_right": 50.0},  # m/s
    "imu": {"ax": 1000.0, "ay": 1000.0, "az": 1000.0, "gx": 100.0, "gy": 100.0, "gz": 100.0},
}

_CONTROL = ("imu", "odometry", "wheels")
_MEASUREMENT = ("uwb_range", "uwb_tdoa", "qr", "rssi", "baro")
_STREAM_KEYS = {"uwb_range": ("anchor_id",), "uwb_tdoa": ("anchor_a", "anchor_b")}
_STREAM_IDS = {
    "uwb_range": ("anchor_id",),
    "uwb_tdoa": ("anchor_a", "anchor_b"),
    "qr": ("marker_id",),
    "rssi": ("beacon_id",),
}
#: tables whose readings are continuous, so 20 identical readings mean a stuck sensor
#: (rssi is integer dBm, odometry / wheels read exactly 0 at rest, baro is coarsely quantised)
_STUCK_COLUMNS = {
    "uwb_range": ("range_m",),
    "uwb_tdoa": ("tdoa_m",),
    "imu": ("ax", "ay", "az", "gx", "gy", "gz"),
}


@dataclass(frozen=True)
class Finding:
    """One rule's verdict on one table.

    Attributes
    ----------
    rule : str
        Key of :data:`RULES`.
    table : str
        Log table (file stem).
    n_dropped : int
        Rows the rule removes (under ``"drop"``); the whole table for unit mistakes.
    message : str
        One line: file, first row / id, the values and the threshold.
    """

    rule: str
    table: str
    n_dropped: int
    message: str


@dataclass(frozen=True)
class PlausibilityReport:
    """What :func:`check_log` found and did.

    Attributes
    ----------
    policy : {"raise", "drop"}
    findings : tuple of Finding
    tables_dropped : tuple of str
        Tables left without rows (removed from the log).
    """

    policy: str
    findings: tuple[Finding, ...] = ()
    tables_dropped: tuple[str, ...] = ()

    @property
    def n_dropped(self) -> int:
        """Rows dropped over every rule."""
        return sum(f.n_dropped for f in self.findings)

    @property
    def warnings(self) -> list[str]:
        """One line per finding (for the CLI's warnings)."""
        return [f.message for f in self.findings]

    def counts(self) -> dict[str, int]:
        """Rows dropped by rule (every rule listed, 0 when it found nothing)."""
        out = dict.fromkeys(RULES, 0)
        for f in self.findings:
            out[f.rule] += f.n_dropped
        return out

    def to_dict(self) -> dict[str, Any]:
        """TOML-ready summary for ``run.toml``'s ``resolved.plausibility``."""
        return {
            "policy": self.policy,
            "n_dropped": self.n_dropped,
            "dropped": self.counts(),
            "tables_dropped": list(self.tables_dropped),
            "warnings": self.warnings,
        }


@dataclass(frozen=True)
class _Ctx:
    """Geometry and layout every rule reads."""

    log: Log
    tables: tuple[str, ...]
    anchors: Mapping[str, Array]
    extent: float  # diagonal of the anchors' bounding box (m); 0 when < 2 anchors
    dims: int
    tag_height: float
    dropped: dict[str, Mask] = field(default_factory=dict)  # rows already dropped, by table

    @property
    def reach(self) -> float:
        return self.extent + max(REACH_MARGIN_M, REACH_MARGIN_FRACTION * self.extent)

    def alive(self, table: str) -> Mask:
        n = len(self.log.tables[table])
        m = self.dropped.get(table)
        return np.ones(n, dtype=bool) if m is None else ~m


_Hit = tuple[str, Mask, str]  # (table, rows to drop, message)


def _file(table: str) -> str:
    return f"{table}.csv"


def _row(i: int) -> int:
    return int(i) + 2  # header = row 1, as read_log numbers rows


def _col(df: pd.DataFrame, c: str) -> Array:
    return np.asarray(df[c].to_numpy(), dtype=np.float64)


def _stream_codes(df: pd.DataFrame, table: str) -> NDArray[np.int64]:
    keys = _STREAM_IDS.get(table, ())
    codes = np.zeros(len(df), dtype=np.int64)
    for k in keys:
        c, uniq = pd.factorize(df[k], sort=False)
        codes = codes * max(len(uniq), 1) + c.astype(np.int64)
    return codes


def _median_dt(df: pd.DataFrame, table: str) -> float | None:
    """Median over streams (anchor, pair ...) of each stream's median interval (s)."""
    t = _col(df, "t")
    codes = _stream_codes(df, table)
    meds = []
    for c in np.unique(codes):
        tc = t[codes == c]
        d = np.diff(tc)
        d = d[d > 0]
        if d.size >= 3:
            meds.append(float(np.median(d)))
    return float(np.median(meds)) if meds else None


# --------------------------------------------------------------------------------------------
# rules: each returns the rows it drops with one message per (table) finding


def _range_units(ctx: _Ctx) -> list[_Hit]:
    out: list[_Hit] = []
    if ctx.extent <= 0.0:
        return out
    for table, col, what in (("uwb_range", "range_m", "range"), ("uwb_tdoa", "tdoa_m", "TDOA")):
        if table not in ctx.tables:
            continue
        v = np.abs(_col(ctx.log.tables[table], col))
        if v.size < 10:
            continue
        med = float(np.median(v))
        ratio = med / ctx.extent
        if ratio > UNIT_RATIO:
            msg = (
                f"{_file(table)}: median |{col}| {med:.6g} m is {ratio:.3g} x the anchors' "
                f"extent {ctx.extent:.3g} m (limit {UNIT_RATIO:g} x): {what}s in millimetres "
                "or centimetres? roboloc expects metres"
            )
        elif table == "uwb_range" and ratio < UNIT_RATIO_LOW:
            msg = (
                f"{_file(table)}: median range {med:.6g} m is {ratio:.3g} x the anchors' "
                f"extent {ctx.extent:.3g} m (limit 1/{1 / UNIT_RATIO_LOW:g}): anchors.csv in "
                "millimetres or centimetres? roboloc expects metres"
            )
        else:
            continue
        out.append((table, np.ones(v.size, dtype=bool), msg))
    return out


def _stated_rate(log: Log, table: str) -> float | None:
    s = log.meta.get("sensors")
    if not isinstance(s, Mapping):
        return None
    e = s.get(table)
    if not isinstance(e, Mapping):
        return None
    r = e.get("rate_hz")
    if isinstance(r, bool) or not isinstance(r, (int, float)) or not r > 0:
        return None
    return float(r)


def _time_units(ctx: _Ctx) -> list[_Hit]:
    out: list[_Hit] = []
    checked: list[str] = []
    for table in ctx.tables:
        if table == "qr":  # fixes arrive when a marker is in view: no regular interval
            continue
        df = ctx.log.tables[table]
        med = _median_dt(df, table)
        if med is None:
            continue
        checked.append(table)
        rate = _stated_rate(ctx.log, table)
        if rate is not None:
            ratio = med * rate
            if ratio >= RATE_RATIO:
                why = "timestamps in milliseconds? roboloc expects seconds"
            elif ratio <= 1.0 / RATE_RATIO:
                why = "timestamps in kiloseconds, or a wrong rate_hz in meta.toml?"
            else:
                continue
            msg = (
                f"{_file(table)}: median interval {med:.6g} s is {ratio:.3g} x the period of "
                f"the stated rate {rate:g} Hz (meta.toml sensors.{table}.rate_hz; limit "
                f"{RATE_RATIO:g} x): {why}"
            )
        else:
            limit = MAX_CONTROL_DT if table in _CONTROL else MAX_MEASUREMENT_DT
            if med <= limit:
                continue
            msg = (
                f"{_file(table)}: median interval {med:.6g} s between readings of one stream "
                f"exceeds {limit:g} s: timestamps in milliseconds? roboloc expects seconds"
            )
        out.append((table, np.ones(len(df), dtype=bool), msg))
    if out and "qr" in ctx.tables and len(out) == len(checked):
        # one clock for the whole log: every regular table in milliseconds -> the fixes too
        out.append(
            (
                "qr",
                np.ones(len(ctx.log.tables["qr"]), dtype=bool),
                f"{_file('qr')}: on the same clock as {', '.join(_file(t) for t in checked)}, "
                "whose timestamps are all implausible",
            )
        )
    return out


def _first(mask: Mask) -> int:
    return int(np.flatnonzero(mask)[0])


def _negative_range(ctx: _Ctx) -> list[_Hit]:
    if "uwb_range" not in ctx.tables:
        return []
    df = ctx.log.tables["uwb_range"]
    bad = (_col(df, "range_m") < 0.0) & ctx.alive("uwb_range")
    if not bad.any():
        return []
    i = _first(bad)
    msg = (
        f"{_file('uwb_range')}: {int(bad.sum())} negative range(s), first row {_row(i)} "
        f"(anchor {df['anchor_id'].iloc[i]!r}, range_m {float(df['range_m'].iloc[i])!r})"
    )
    return [("uwb_range", bad, msg)]


def _range_beyond_reach(ctx: _Ctx) -> list[_Hit]:
    if "uwb_range" not in ctx.tables or ctx.extent <= 0.0:
        return []
    df = ctx.log.tables["uwb_range"]
    bad = (_col(df, "range_m") > ctx.reach) & ctx.alive("uwb_range")
    if not bad.any():
        return []
    i = _first(bad)
    msg = (
        f"{_file('uwb_range')}: {int(bad.sum())} range(s) beyond the anchors' reach "
        f"{ctx.reach:.3g} m (extent {ctx.extent:.3g} m + margin), first row {_row(i)} (anchor "
        f"{df['anchor_id'].iloc[i]!r}, range_m {float(df['range_m'].iloc[i])!r})"
    )
    return [("uwb_range", bad, msg)]


def _tdoa_beyond_baseline(ctx: _Ctx) -> list[_Hit]:
    if "uwb_tdoa" not in ctx.tables:
        return []
    df = ctx.log.tables["uwb_tdoa"]
    a = df["anchor_a"].astype(str).to_numpy()
    b = df["anchor_b"].astype(str).to_numpy()
    base = np.full(len(df), np.inf)
    pairs = pd.DataFrame({"a": a, "b": b}).drop_duplicates()
    for pa, pb in zip(pairs["a"], pairs["b"], strict=True):
        if pa in ctx.anchors and pb in ctx.anchors:
            base[(a == pa) & (b == pb)] = float(np.linalg.norm(ctx.anchors[pa] - ctx.anchors[pb]))
    v = np.abs(_col(df, "tdoa_m"))
    bad = (v > base + TDOA_MARGIN_M) & ctx.alive("uwb_tdoa")
    if not bad.any():
        return []
    i = _first(bad)
    msg = (
        f"{_file('uwb_tdoa')}: {int(bad.sum())} TDOA(s) longer than their anchors' baseline + "
        f"{TDOA_MARGIN_M:g} m, first row {_row(i)} (pair {a[i]}-{b[i]}, tdoa_m "
        f"{float(df['tdoa_m'].iloc[i])!r}, baseline {base[i]:.3g} m)"
    )
    return [("uwb_tdoa", bad, msg)]


def _stuck_sensor(ctx: _Ctx) -> list[_Hit]:
    out: list[_Hit] = []
    for table, cols in _STUCK_COLUMNS.items():
        if table not in ctx.tables:
            continue
        df = ctx.log.tables[table]
        n = len(df)
        if n < STUCK_MIN_READINGS:
            continue
        codes = _stream_codes(df, table)
        order = np.argsort(codes, kind="stable")  # each stream in time order
        cs = codes[order]
        vals = np.column_stack([_col(df, c)[order] for c in cols])
        t = _col(df, "t")[order]
        same = np.zeros(n, dtype=bool)  # row k repeats row k - 1 of the same stream
        same[1:] = (cs[1:] == cs[:-1]) & np.all(vals[1:] == vals[:-1], axis=1)
        start = np.flatnonzero(~same)  # run starts
        length = np.diff(np.append(start, n))
        end = start + length - 1
        long = (length >= STUCK_MIN_READINGS) & (t[end] - t[start] >= STUCK_MIN_SECONDS)
        if not long.any():
            continue
        drop_sorted = np.zeros(n, dtype=bool)
        for s, e in zip(start[long], end[long], strict=True):
            drop_sorted[s + 1 : e + 1] = True  # the first reading of a run is kept
        drop = np.zeros(n, dtype=bool)
        drop[order] = drop_sorted
        drop &= ctx.alive(table)
        if not drop.any():
            continue
        k = int(np.argmax(long))
        i = int(order[start[k]])
        ident = (
            ""
            if table not in _STREAM_IDS
            else " " + ", ".join(f"{c} {df[c].iloc[i]!r}" for c in _STREAM_IDS[table])
        )
        msg = (
            f"{_file(table)}: stuck sensor{ident}: {int(length[k])} identical readings over "
            f"{t[end[k]] - t[start[k]]:.3g} s from row {_row(i)} (limit {STUCK_MIN_READINGS} "
            f"readings over {STUCK_MIN_SECONDS:g} s); {int(drop.sum())} repeated reading(s)"
        )
        out.append((table, drop, msg))
    return out


def _control_out_of_range(ctx: _Ctx) -> list[_Hit]:
    out: list[_Hit] = []
    for table, limits in CONTROL_LIMITS.items():
        if table not in ctx.tables:
            continue
        df = ctx.log.tables[table]
        bad = np.zeros(len(df), dtype=bool)
        first: tuple[int, str, float] | None = None
        for c, lim in limits.items():
            if c not in df.columns:
                continue
            v = _col(df, c)
            m = (np.abs(v) > lim) & ctx.alive(table)
            if m.any():
                i = _first(m)
                if first is None or i < first[0]:
                    first = (i, c, float(v[i]))
                bad |= m
        if first is None:
            continue
        i, c, v0 = first
        msg = (
            f"{_file(table)}: {int(bad.sum())} reading(s) beyond a physical bound, first row "
            f"{_row(i)} ({c} {v0!r}, bound |{c}| <= {limits[c]:g})"
        )
        out.append((table, bad, msg))
    return out


def _fit_positions(
    R: Array, W: Mask, A: Array, dims: int, z_fixed: float, x0: Array
) -> tuple[Array, Mask]:
    """Batched Gauss-Newton multilateration: ranges ``R`` (B, m) with weights ``W`` (B, m) to
    anchors ``A`` (m, 3); the position's first ``dims`` axes are free (2-D: z = ``z_fixed``).
    Returns positions (B, 3) and which fits converged to a finite answer."""
    B = R.shape[0]
    p = np.tile(x0, (B, 1))
    if dims == 2:
        p[:, 2] = z_fixed
    w = W.astype(np.float64)
    for _ in range(15):
        diff = p[:, None, :] - A[None, :, :]  # (B, m, 3)
        dist = np.maximum(np.linalg.norm(diff, axis=2), 1e-9)
        J = (diff / dist[..., None])[:, :, :dims]  # (B, m, dims)
        r = np.where(W, R - dist, 0.0)
        JtW = J.transpose(0, 2, 1) * w[:, None, :]
        H = JtW @ J + 1e-9 * np.eye(dims)
        g = (JtW @ r[..., None])[..., 0]
        try:
            dx = np.linalg.solve(H, g[..., None])[..., 0]
        except np.linalg.LinAlgError:
            break
        p[:, :dims] += dx
    ok = np.all(np.isfinite(p), axis=1)
    return p, ok


def _anchor_inconsistent(ctx: _Ctx) -> list[_Hit]:
    if "uwb_range" not in ctx.tables or ctx.extent <= 0.0:
        return []
    df = ctx.log.tables["uwb_range"]
    alive = ctx.alive("uwb_range")
    codes, uniq = pd.factorize(df["anchor_id"].astype(str), sort=False)
    known = np.array([str(a) in ctx.anchors for a in uniq], dtype=bool)
    present = np.zeros(len(uniq), dtype=bool)
    present[np.unique(codes[alive])] = True
    usable = known & present
    names = [str(uniq[k]) for k in np.flatnonzero(usable)]
    need = ctx.dims + 2  # the one tested + dims + 1 others
    if len(names) < need:
        return []
    col_of = np.full(len(uniq), -1, dtype=np.int64)
    col_of[np.flatnonzero(usable)] = np.arange(len(names))
    t = _col(df, "t")
    rng = _col(df, "range_m")
    b = np.floor((t - t[0]) / ANCHOR_EPOCH_WINDOW).astype(np.int64)  # t is sorted
    rank = np.concatenate(([0], np.cumsum(b[1:] != b[:-1])))
    nb = int(rank[-1]) + 1
    pick = np.zeros(nb, dtype=bool)
    pick[np.unique(np.linspace(0, nb - 1, min(nb, 3 * ANCHOR_MAX_EPOCHS)).astype(np.int64))] = True
    rows = alive & usable[codes] & pick[rank]
    chosen = np.flatnonzero(pick)
    bi = np.searchsorted(chosen, rank[rows])
    ai = col_of[codes[rows]]
    S = np.zeros((chosen.size, len(names)))
    C = np.zeros_like(S)
    np.add.at(S, (bi, ai), rng[rows])
    np.add.at(C, (bi, ai), 1.0)
    W = C > 0
    R = np.where(W, S / np.maximum(C, 1.0), 0.0)
    keep = W.sum(axis=1) >= need
    R, W = R[keep], W[keep]
    if R.shape[0] < 10:
        return []
    if R.shape[0] > ANCHOR_MAX_EPOCHS:
        k = np.unique(np.linspace(0, R.shape[0] - 1, ANCHOR_MAX_EPOCHS).astype(int))
        R, W = R[k], W[k]
    A = np.array([ctx.anchors[a] for a in names])
    x0 = A.mean(axis=0)
    x0[2] = ctx.tag_height
    threshold = max(ANCHOR_RESIDUAL_M, ANCHOR_RESIDUAL_FRACTION * ctx.extent)
    active = list(range(len(names)))
    out: list[_Hit] = []
    while len(active) >= need:
        med: dict[int, float] = {}
        n_ep: dict[int, int] = {}
        for j in active:
            others = [k for k in active if k != j]
            Wo = W[:, others]
            use = W[:, j] & (Wo.sum(axis=1) >= ctx.dims + 1)
            if use.sum() < 10:
                continue
            p, ok = _fit_positions(
                R[use][:, others], Wo[use], A[others], ctx.dims, ctx.tag_height, x0
            )
            e = R[use, j] - np.linalg.norm(p - A[j], axis=1)
            e = e[ok]
            if e.size >= 10:
                med[j] = float(np.median(np.abs(e)))
                n_ep[j] = int(e.size)
        if not med:
            break
        worst = max(med, key=lambda j: med[j])
        if med[worst] <= threshold:
            break
        name = names[worst]
        drop = alive & (codes == int(np.flatnonzero(usable)[worst]))
        i = _first(drop)
        out.append(
            (
                "uwb_range",
                drop,
                f"{_file('uwb_range')}: anchor {name!r}: its ranges disagree with a "
                f"multilateration of the other anchors by {med[worst]:.3g} m (median over "
                f"{n_ep[worst]} epochs; limit {threshold:.3g} m), first row {_row(i)}: wrong "
                "anchor id or position in anchors.csv?",
            )
        )
        active.remove(worst)
    return out


RULES: dict[str, Callable[[_Ctx], list[_Hit]]] = {
    "range_units": _range_units,
    "time_units": _time_units,
    "negative_range": _negative_range,
    "range_beyond_reach": _range_beyond_reach,
    "tdoa_beyond_baseline": _tdoa_beyond_baseline,
    "control_out_of_range": _control_out_of_range,
    "stuck_sensor": _stuck_sensor,
    "anchor_inconsistent": _anchor_inconsistent,
}
"""Rule name -> rule, in the order they run; a row is counted under the first rule that
drops it, and a table dropped whole by a unit rule is not examined further."""


def _anchor_positions(log: Log) -> dict[str, Array]:
    a = log.anchors
    if not len(a):
        return {}
    xyz = np.column_stack([_col(a, c) for c in ("x", "y", "z")])
    return {str(k): xyz[i] for i, k in enumerate(a["anchor_id"].astype(str))}


def check_log(
    log: Log,
    *,
    policy: str = "drop",
    dims: int = 2,
    tag_height: float = 0.0,
    tables: Sequence[str] | None = None,
) -> tuple[Log, PlausibilityReport]:
    """Run every rule of :data:`RULES` over ``log``.

    Parameters
    ----------
    log : Log
    policy : {"raise", "drop"}
        ``on_implausible``: raise on the first finding, or drop the rows it names.
    dims : {2, 3}
        Position dimension of the run (the anchor-consistency fit).
    tag_height : float
        Tag height (m) of a 2-D run (the anchor-consistency fit).
    tables : sequence of str, optional
        Tables to examine (the run's sensors); default every sensor table of the log.

    Returns
    -------
    (Log, PlausibilityReport)
        The log itself when nothing was found, else a copy without the dropped rows (tables
        left empty removed), and the report.

    Raises
    ------
    DataError
        ``policy = "raise"`` and a rule found something (the first finding's message), or
        every measurement was dropped.
    ConfigError
        Unknown policy.
    """
    if policy not in POLICIES:
        raise ConfigError(f"on_implausible: expected one of {list(POLICIES)}, got {policy!r}")
    names = tuple(
        s
        for s in (tables if tables else (*_MEASUREMENT, *_CONTROL))
        if s in log.tables and len(log.tables[s])
    )
    anchors = _anchor_positions(log)
    if len(anchors) >= 2:
        P = np.array(list(anchors.values()))
        extent = float(np.linalg.norm(P.max(axis=0) - P.min(axis=0)))
    else:
        extent = 0.0
    ctx = _Ctx(log, names, anchors, extent, int(dims), float(tag_height))
    findings: list[Finding] = []
    whole: set[str] = set()
    for rule, fn in RULES.items():
        live = _Ctx(log, tuple(s for s in names if s not in whole), anchors, extent, ctx.dims,
                    ctx.tag_height, ctx.dropped)  # fmt: skip
        for table, mask, msg in fn(live):
            new = mask & ctx.alive(table)
            if not new.any():
                continue
            if policy == "raise":
                raise DataError(f"{msg} (on_implausible = 'raise'; 'drop' drops such measurements)")
            ctx.dropped[table] = ~ctx.alive(table) | new
            if not ctx.alive(table).any():
                whole.add(table)
            findings.append(Finding(rule, table, int(new.sum()), f"{msg}; dropped"))
    if not findings:
        return log, PlausibilityReport(policy)
    for f in findings:
        logger.warning("%s", f.message)
    new_tables: dict[str, pd.DataFrame] = {}
    emptied: list[str] = []
    for name, df in log.tables.items():
        m = ctx.dropped.get(name)
        if m is None:
            new_tables[name] = df
        elif m.all():
            emptied.append(name)
        else:
            new_tables[name] = df.loc[~m].reset_index(drop=True)
    report = PlausibilityReport(policy, tuple(findings), tuple(emptied))
    measured = [s for s in names if s in _MEASUREMENT]
    if measured and not any(s in new_tables and len(new_tables[s]) for s in measured):
        raise DataError("every measurement of the log is implausible: " + findings[0].message)
    out = Log(meta=log.meta, anchors=log.anchors, truth=log.truth, tables=new_tables)
    return out, report
