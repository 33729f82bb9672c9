"""Generic CSV exports -> roboloc logs, with a column map (``columns.toml``, docs/convert.md).

One CSV file (a logger's export, a spreadsheet, a motion-capture dump) becomes a log folder. The
column map names, for every log table to fill, which CSV column gives which log column; rows of
a mixed file can be selected by a column's value (``where``), and one-column-per-anchor layouts
(``d_A1, d_A2 ...``) are unfolded with ``wide``. Times are converted to seconds from ``s``,
``ms``, ``us``, ``ns`` or ISO 8601 date-times; ``t = 0`` is the first converted row
(``origin = "first"``, the offset is ``meta.toml``'s ``source.t0_s``) or the file's own zero
(``origin = "absolute"``).

Rows with an empty or non-finite number are left out and counted (``meta.toml``'s
``[dropped]``), and so are rows repeating the ``t`` and id of an earlier row; a cell that is
not a number at all is an error naming the file, the row (header = row 1) and the column.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd

from roboloc.errors import ConfigError, DataError
from roboloc.io._convert import (
    CONVERTIBLE_TABLES,
    Dropped,
    assemble_table,
    check_anchor_ids,
    check_keys,
    expect_number,
    expect_str,
    expect_table,
    load_toml,
    parse_anchors,
)
from roboloc.io.log import TABLES, Log, write_log

__all__ = [
    "ColumnMap",
    "TableMap",
    "convert_csv",
    "load_column_map",
    "parse_column_map",
    "read_csv_log",
]

logger = logging.getLogger(__name__)

ProgressFn = Callable[[int, int], None]

TIME_UNITS: dict[str, float] = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
"""Seconds per unit of the time column (``time_unit``; ``"iso"`` = ISO 8601 date-times)."""

_VALUE_COLUMN = {"uwb_range": "range_m", "rssi": "rssi_dbm", "uwb_tdoa": "tdoa_m"}
_TOP_KEYS = ("csv", "meta", "anchors", "tables")
_CSV_KEYS = ("delimiter", "header", "comment", "skip_rows", "time_unit", "origin")
_META_KEYS = ("scenario", "dims", "tag_height")
_TABLE_EXTRA = ("set", "scale", "where", "wide", "file")

Column = str | int


@dataclass(frozen=True)
class TableMap:
    """How CSV columns fill one log table.

    Attributes
    ----------
    table : str
        Log table (``truth``, ``uwb_range`` ...).
    columns : mapping
        Log column -> CSV column (name, or 0-based index).
    constants : mapping
        Log column -> fixed value (``set``).
    scale : mapping
        Log column -> factor (``range_m = 0.001`` for millimetres).
    where : mapping
        CSV column -> value: keep only rows where every such column equals its value (compared
        as text).
    wide : mapping
        Id (``"A1"``; for ``uwb_tdoa`` a pair ``"A1-A2"``) -> CSV column holding that id's
        value: each row gives one log row per non-empty cell.
    file : str or None
        Another CSV file for this table (relative to the converted file's folder), for exports
        written one file per sensor; None: the converted file.
    """

    table: str
    columns: Mapping[str, Column]
    constants: Mapping[str, str | float] = field(default_factory=dict)
    scale: Mapping[str, float] = field(default_factory=dict)
    where: Mapping[Column, str] = field(default_factory=dict)
    wide: Mapping[str, Column] = field(default_factory=dict)
    file: str | None = None


@dataclass(frozen=True)
class ColumnMap:
    """A parsed column map (see :func:`load_column_map`)."""

    tables: tuple[TableMap, ...]
    anchors: pd.DataFrame
    delimiter: str = ","
    header: bool = True
    comment: str | None = None
    skip_rows: int = 0
    time_unit: str = "s"
    origin: Literal["first", "absolute"] = "first"
    meta: Mapping[str, Any] = field(default_factory=dict)
    source: str = "columns.toml"


def _column_ref(value: Any, where: str, source: str) -> Column:
    if isinstance(value, bool) or not isinstance(value, str | int):
        raise ConfigError(
            f"{source}: key {where!r}: expected a CSV column name or 0-based index, got {value!r}"
        )
    if isinstance(value, int) and value < 0:
        raise ConfigError(f"{source}: key {where!r}: column index must be >= 0, got {value}")
    return value


def parse_column_map(
    data: Mapping[str, Any], source: str = "columns.toml", base: Path | None = None
) -> ColumnMap:
    """Validate a column map given as a parsed TOML document.

    Raises
    ------
    ConfigError
        An unknown key (named with its path), a wrong type, an unknown table or column, a
        required column without a source.
    """
    check_keys(data, _TOP_KEYS, "", source)
    c = expect_table(data.get("csv", {}), "csv", source)
    check_keys(c, _CSV_KEYS, "csv", source)
    delimiter = expect_str(c.get("delimiter", ","), "csv.delimiter", source)
    if len(delimiter) != 1:
        raise ConfigError(
            f"{source}: key 'csv.delimiter': expected one character, got {delimiter!r}"
        )
    header = c.get("header", True)
    if not isinstance(header, bool):
        raise ConfigError(f"{source}: key 'csv.header': expected true or false, got {header!r}")
    comment = expect_str(c["comment"], "csv.comment", source) if "comment" in c else None
    if comment is not None and len(comment) != 1:
        raise ConfigError(f"{source}: key 'csv.comment': expected one character, got {comment!r}")
    skip = c.get("skip_rows", 0)
    if isinstance(skip, bool) or not isinstance(skip, int) or skip < 0:
        raise ConfigError(f"{source}: key 'csv.skip_rows': expected an integer >= 0, got {skip!r}")
    unit = expect_str(c.get("time_unit", "s"), "csv.time_unit", source, [*TIME_UNITS, "iso"])
    origin = expect_str(c.get("origin", "first"), "csv.origin", source, ("first", "absolute"))
    m = expect_table(data.get("meta", {}), "meta", source)
    check_keys(m, _META_KEYS, "meta", source)
    meta: dict[str, Any] = {}
    if "scenario" in m:
        meta["scenario"] = expect_str(m["scenario"], "meta.scenario", source)
    if "dims" in m:
        if isinstance(m["dims"], bool) or m["dims"] not in (2, 3):
            raise ConfigError(f"{source}: key 'meta.dims': expected 2 or 3, got {m['dims']!r}")
        meta["dims"] = int(m["dims"])
    if "tag_height" in m:
        meta["tag_height"] = expect_number(m["tag_height"], "meta.tag_height", source)
    if "anchors" in data:
        anchors = parse_anchors(data["anchors"], source, base)
    else:
        anchors = pd.DataFrame(
            {"anchor_id": pd.Series([], dtype=object), "x": [], "y": [], "z": []}
        )
    tables_raw = expect_table(data.get("tables", {}), "tables", source)
    if not tables_raw:
        raise ConfigError(f"{source}: key 'tables': no table to fill; add [tables.NAME]")
    tables = tuple(_parse_table(n, v, source) for n, v in tables_raw.items())
    return ColumnMap(
        tables=tables,
        anchors=anchors,
        delimiter=delimiter,
        header=header,
        comment=comment,
        skip_rows=int(skip),
        time_unit=unit,
        origin=origin,  # type: ignore[arg-type]
        meta=meta,
        source=source,
    )


def _parse_table(name: str, value: Any, source: str) -> TableMap:
    where = f"tables.{name}"
    if name not in CONVERTIBLE_TABLES:
        raise ConfigError(
            f"{source}: key {where!r}: unknown table; expected one of {list(CONVERTIBLE_TABLES)}"
        )
    spec = TABLES[name]
    t = expect_table(value, where, source)
    check_keys(t, [*spec.columns, *_TABLE_EXTRA], where, source)
    columns = {k: _column_ref(v, f"{where}.{k}", source) for k, v in t.items() if k in spec.columns}
    constants: dict[str, str | float] = {}
    for col, v in expect_table(t.get("set", {}), f"{where}.set", source).items():
        if col not in spec.columns or col == "t":
            raise ConfigError(
                f"{source}: key '{where}.set.{col}': unknown column of table {name!r}"
            )
        if col in spec.ids:
            if isinstance(v, bool) or not isinstance(v, str | int):
                raise ConfigError(f"{source}: key '{where}.set.{col}': expected an id, got {v!r}")
            constants[col] = str(v)
        else:
            constants[col] = expect_number(v, f"{where}.set.{col}", source)
    scale: dict[str, float] = {}
    for col, v in expect_table(t.get("scale", {}), f"{where}.scale", source).items():
        if col not in spec.columns or col in spec.ids:
            raise ConfigError(
                f"{source}: key '{where}.scale.{col}': not a numeric column of table {name!r}"
            )
        scale[col] = expect_number(v, f"{where}.scale.{col}", source)
    wh: dict[Column, str] = {}
    for col, v in expect_table(t.get("where", {}), f"{where}.where", source).items():
        if isinstance(v, bool) or not isinstance(v, str | int | float):
            raise ConfigError(f"{source}: key '{where}.where.{col}': expected a value, got {v!r}")
        wh[col] = str(v)
    wide: dict[str, Column] = {}
    if "wide" in t:
        if name not in _VALUE_COLUMN:
            raise ConfigError(
                f"{source}: key '{where}.wide': only for tables {sorted(_VALUE_COLUMN)}"
            )
        for ident, col in expect_table(t["wide"], f"{where}.wide", source).items():
            if name == "uwb_tdoa" and len(ident.split("-")) != 2:
                raise ConfigError(
                    f"{source}: key '{where}.wide.{ident}': expected an anchor pair 'A-B'"
                )
            wide[ident] = _column_ref(col, f"{where}.wide.{ident}", source)
        filled = [c for c in (*spec.key, _VALUE_COLUMN[name]) if c in columns or c in constants]
        if filled:
            raise ConfigError(
                f"{source}: key '{where}.wide': gives {filled} already; drop them from {where}"
            )
    if "t" not in columns:
        raise ConfigError(f"{source}: key '{where}.t': missing; name the time column")
    have = set(columns) | set(constants)
    if wide:
        have |= {*spec.key, _VALUE_COLUMN[name]}
    missing = [c for c in spec.required if c not in have]
    if missing:
        raise ConfigError(
            f"{source}: key {where!r}: no source for column(s) {missing}; give a CSV column "
            f'({missing[0]} = "...") or a fixed value (set = {{ {missing[0]} = ... }})'
        )
    other = expect_str(t["file"], f"{where}.file", source) if "file" in t else None
    return TableMap(name, columns, constants, scale, wh, wide, other)


def load_column_map(path: str | Path) -> ColumnMap:
    """Read and validate a column map file (strict TOML).

    The file::

        [csv]                   # all optional
        delimiter = ","
        header = true           # false: columns are 0-based indices
        comment = "#"
        skip_rows = 0           # lines before the header
        time_unit = "s"         # s, ms, us, ns or iso
        origin = "first"        # or "absolute"

        [meta]                  # optional: scenario, dims, tag_height
        dims = 2

        [anchors]
        A1 = [0.0, 0.0, 2.0]

        [tables.truth]
        t = "time"
        x = "pos_x"
        y = "pos_y"

        [tables.uwb_range]      # one column per anchor
        t = "time"
        wide = { A1 = "d1", A2 = "d2" }
        scale = { range_m = 0.001 }
    """
    p = Path(path)
    return parse_column_map(load_toml(p, "column map"), p.name, p.parent)


# ------------------------------------------------------------------------------- reading
def _read_text_table(path: Path, cmap: ColumnMap) -> pd.DataFrame:
    if not path.is_file():
        raise DataError(f"{path}: file not found")
    try:
        raw = pd.read_csv(
            path,
            sep=cmap.delimiter,
            header=0 if cmap.header else None,
            dtype=str,
            keep_default_na=False,
            na_filter=False,
            comment=cmap.comment,
            skiprows=cmap.skip_rows,
            skipinitialspace=True,
        )
    except pd.errors.EmptyDataError as exc:
        raise DataError(f"{path}: empty file") from exc
    except (pd.errors.ParserError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: malformed CSV: {str(exc).splitlines()[0]}") from exc
    raw.columns = [str(c).strip() if cmap.header else int(c) for c in raw.columns]
    return raw


def _pick(raw: pd.DataFrame, ref: Column, key: str, cmap: ColumnMap, path: Path) -> pd.Series:
    if isinstance(ref, int) and not cmap.header:
        if ref >= raw.shape[1]:
            raise ConfigError(
                f"{cmap.source}: key {key!r}: column {ref} not in {path.name} "
                f"({raw.shape[1]} columns)"
            )
        return raw[ref]
    if isinstance(ref, int):
        if ref >= raw.shape[1]:
            raise ConfigError(
                f"{cmap.source}: key {key!r}: column {ref} not in {path.name} "
                f"({raw.shape[1]} columns)"
            )
        return raw.iloc[:, ref]
    if ref not in raw.columns:
        raise ConfigError(
            f"{cmap.source}: key {key!r}: column {ref!r} not in {path.name}; it has "
            f"{list(raw.columns)}"
        )
    return raw[ref]


def _numbers(
    s: pd.Series, rows: np.ndarray, path: Path, col: Column, cmap: ColumnMap
) -> np.ndarray:
    text = s.to_numpy(dtype=object)
    stripped = np.asarray([str(v).strip() for v in text], dtype=object)
    empty = stripped == ""
    v = pd.to_numeric(pd.Series(np.where(empty, "nan", stripped)), errors="coerce")
    out = v.to_numpy(dtype=np.float64, na_value=np.nan)
    bad = np.isnan(out) & ~empty & ~np.asarray([x.lower() in ("nan", "-nan") for x in stripped])
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise DataError(
            f"{path.name} row {int(rows[i])} column {col!r}: expected a number, got "
            f"{text[i]!r} (file {path})"
        )
    return out


def _times(s: pd.Series, rows: np.ndarray, path: Path, col: Column, cmap: ColumnMap) -> np.ndarray:
    """Times as float64 seconds on the file's clock (NaN where empty). Unix-epoch times in s
    keep about 0.2 us resolution in float64, which ``origin = "first"`` does not restore."""
    if cmap.time_unit == "iso":
        text = s.astype(str).str.strip()
        dt = pd.to_datetime(text, errors="coerce", utc=True, format="ISO8601")
        bad = dt.isna().to_numpy() & (text != "").to_numpy()
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise DataError(
                f"{path.name} row {int(rows[i])} column {col!r}: expected an ISO 8601 "
                f"date-time, got {s.iloc[i]!r} (file {path})"
            )
        ns = dt.to_numpy(dtype="datetime64[ns]").astype(np.int64).astype(np.float64)
        ns[dt.isna().to_numpy()] = np.nan
        return ns * 1e-9
    return _numbers(s, rows, path, col, cmap) * TIME_UNITS[cmap.time_unit]


def read_csv_log(
    file: str | Path,
    mapping: ColumnMap | str | Path,
    *,
    on_progress: ProgressFn | None = None,
) -> Log:
    """Convert a CSV export into a :class:`~roboloc.io.log.Log` with a column map.

    Parameters
    ----------
    file : path
        The CSV file.
    mapping : ColumnMap or path
        The column map (:func:`load_column_map`).
    on_progress : callable, optional
        ``on_progress(tables_done, tables_total)``.

    Raises
    ------
    ConfigError
        A mapped column the file lacks (named with its key), or a problem of the map.
    DataError
        A cell that is not a number (file, row, column), a UWB id not in ``[anchors]``,
        nothing left to convert.
    """
    cmap = mapping if isinstance(mapping, ColumnMap) else load_column_map(mapping)
    path = Path(file)
    first_row = cmap.skip_rows + (2 if cmap.header else 1)  # CSV line of data row 0
    cache: dict[Path, pd.DataFrame] = {}
    per_table: dict[str, dict[str, np.ndarray]] = {}
    for k, tm in enumerate(cmap.tables):
        where = f"tables.{tm.table}"
        tpath = path if tm.file is None else path.parent / tm.file
        if tpath not in cache:
            if tm.file is not None and not tpath.is_file():
                raise ConfigError(f"{cmap.source}: key '{where}.file': {tpath}: file not found")
            cache[tpath] = _read_text_table(tpath, cmap)
        raw = cache[tpath]
        line = np.arange(len(raw)) + first_row
        keep = np.ones(len(raw), dtype=bool)
        for col, value in tm.where.items():
            ref: Column = int(col) if not cmap.header and str(col).isdigit() else col
            s = _pick(raw, ref, f"{where}.where.{col}", cmap, tpath)
            keep &= (s.astype(str).str.strip() == value).to_numpy()
        sub = raw.loc[keep]
        rows = line[keep]
        cols: dict[str, np.ndarray] = {}
        spec = TABLES[tm.table]
        t = _times(
            _pick(sub, tm.columns["t"], f"{where}.t", cmap, tpath),
            rows,
            tpath,
            tm.columns["t"],
            cmap,
        )
        for c, ref in tm.columns.items():
            if c == "t":
                continue
            s = _pick(sub, ref, f"{where}.{c}", cmap, tpath)
            if c in spec.ids:
                cols[c] = np.asarray([str(v).strip() for v in s.to_numpy()], dtype=object)
            else:
                cols[c] = _numbers(s, rows, tpath, ref, cmap) * tm.scale.get(c, 1.0)
        n = len(sub)
        for c, v in tm.constants.items():
            cols[c] = np.asarray([v] * n, dtype=object if c in spec.ids else np.float64)
        if tm.wide:
            value_col = _VALUE_COLUMN[tm.table]
            parts: list[dict[str, np.ndarray]] = []
            for ident, ref in tm.wide.items():
                vals = _numbers(
                    _pick(sub, ref, f"{where}.wide.{ident}", cmap, tpath), rows, tpath, ref, cmap
                )
                present = ~np.isnan(vals)  # an empty cell: no reading of this id
                part = {c: v[present] for c, v in cols.items()}
                part["t"] = t[present]
                part[value_col] = vals[present] * tm.scale.get(value_col, 1.0)
                if tm.table == "uwb_tdoa":
                    a, b = ident.split("-")
                    part["anchor_a"] = np.asarray([a] * int(present.sum()), dtype=object)
                    part["anchor_b"] = np.asarray([b] * int(present.sum()), dtype=object)
                else:
                    part[spec.key[0]] = np.asarray([ident] * int(present.sum()), dtype=object)
                parts.append(part)
            merged = {c: np.concatenate([p[c] for p in parts]) for c in parts[0]}
        else:
            merged = {"t": t, **cols}
        prev = per_table.get(tm.table)
        if prev is not None:
            if set(prev) != set(merged):
                raise ConfigError(
                    f"{cmap.source}: table {tm.table!r} mapped twice with different columns"
                )
            merged = {c: np.concatenate([prev[c], merged[c]]) for c in prev}
        per_table[tm.table] = merged
        if on_progress is not None:
            on_progress(k + 1, len(cmap.tables))
    finite_t = [v["t"][np.isfinite(v["t"])] for v in per_table.values()]
    starts = [float(x.min()) for x in finite_t if x.size]
    if not starts:
        raise DataError(f"{path.name}: no row with a time to convert (file {path})")
    t0 = min(starts) if cmap.origin == "first" else 0.0
    dropped: Dropped = {}
    tables: dict[str, pd.DataFrame] = {}
    for name, cols in per_table.items():
        cols = dict(cols)
        cols["t"] = cols["t"] - t0
        tables[name] = assemble_table(name, cols, dropped, path.name)
    check_anchor_ids(tables, cmap.anchors, {n: f"[tables.{n}]" for n in tables}, cmap.source)
    truth = tables.pop("truth", pd.DataFrame({"t": [], "x": [], "y": []}))
    meta: dict[str, Any] = {
        "scenario": cmap.meta.get("scenario", path.stem),
        "simulated": False,
        **{k: v for k, v in cmap.meta.items() if k != "scenario"},
        "source": {
            "kind": "csv",
            "files": sorted(p.name for p in cache),
            "t0_s": float(t0),
            "time_unit": cmap.time_unit,
        },
    }
    if dropped:
        meta["dropped"] = dropped
    return Log(meta=meta, anchors=cmap.anchors, truth=truth, tables=dict(sorted(tables.items())))


def convert_csv(
    file: str | Path,
    mapping: ColumnMap | str | Path,
    out: str | Path,
    *,
    fmt: Literal["csv", "parquet"] = "csv",
    overwrite: bool = False,
    on_progress: ProgressFn | None = None,
) -> Path:
    """:func:`read_csv_log` then :func:`~roboloc.io.log.write_log` (atomic, ``overwrite``)."""
    target = Path(out)
    if target.exists() and not overwrite:
        raise ConfigError(f"{target}: already exists; pass --overwrite to replace it")
    log = read_csv_log(file, mapping, on_progress=on_progress)
    return write_log(log, target, fmt, overwrite=overwrite)
