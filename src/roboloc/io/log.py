"""The roboloc log format: one folder per run, one table per sensor, one clock.

A log is a folder holding ``meta.toml``, ``anchors.csv``, ``truth.csv`` and one table per
sensor (``uwb_range.csv``, ``imu.csv`` ...), each with a time column ``t`` in seconds on the
same clock. Every table may be stored as CSV or as Parquet with the same columns. The format is
specified in ``docs/log_format.md``; :data:`TABLES` is its machine-readable form.

:func:`read_log` validates a folder and returns a :class:`Log`; every problem is a
:class:`~roboloc.errors.DataError` naming the file, the row and the column. Rows are numbered
as lines of the CSV file: the header is row 1 and the first data row is row 2 (Parquet tables
use the same numbering, as if they were written as CSV). :func:`write_log` writes a log
atomically (temporary sibling folder, then rename) with exact, deterministic float formatting,
so identical inputs give byte-identical folders.
"""

from __future__ import annotations

import csv
import io
import logging
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd

from roboloc.errors import ConfigError, DataError, TimeOrderError
from roboloc.io.atomic import atomic_directory
from roboloc.io.text import os_error, read_text, utf8_error
from roboloc.io.toml_write import dumps as toml_dumps

__all__ = [
    "FORMAT_VERSION",
    "TABLES",
    "Log",
    "TableSpec",
    "read_log",
    "read_numeric_csv",
    "write_log",
]

logger = logging.getLogger(__name__)

FORMAT_VERSION = 1
"""Version of the on-disk format written by :func:`write_log` (``meta.toml: format_version``)."""


@dataclass(frozen=True)
class TableSpec:
    """Column layout of one log table.

    Attributes
    ----------
    required : tuple of str
        Columns that must be present, in the order they are written.
    optional : tuple of str
        Columns that may be present (written after the required ones).
    ids : tuple of str
        Identifier columns (read as text); all other columns are numeric.
    key : tuple of str
        Columns that, together with ``t``, must be unique: a repeated ``t`` is allowed only
        for different values of these (e.g. ranges to different anchors in one epoch). Empty:
        ``t`` must be strictly increasing.
    timed : bool
        Whether the table has a ``t`` column (all but ``anchors``).
    nullable : tuple of str
        Numeric columns whose cells may be empty (read as NaN, written as an empty cell);
        all other numeric cells must be finite. A ``sigma`` column must also be > 0 where
        given.
    """

    required: tuple[str, ...]
    optional: tuple[str, ...] = ()
    ids: tuple[str, ...] = ()
    key: tuple[str, ...] = ()
    timed: bool = True
    nullable: tuple[str, ...] = ()

    @property
    def columns(self) -> tuple[str, ...]:
        """All known columns, required first."""
        return self.required + self.optional


TABLES: dict[str, TableSpec] = {
    "anchors": TableSpec(
        ("anchor_id", "x", "y", "z"), ("kind",), ids=("anchor_id", "kind"), timed=False
    ),
    "truth": TableSpec(("t", "x", "y"), ("z", "yaw")),
    "truth_clean": TableSpec(("t", "x", "y"), ("z", "yaw")),
    "reference": TableSpec(("t", "x", "y"), ("z", "yaw")),
    "uwb_range": TableSpec(
        ("t", "anchor_id", "range_m"),
        ("sigma",),
        ids=("anchor_id",),
        key=("anchor_id",),
        nullable=("sigma",),
    ),
    "uwb_tdoa": TableSpec(
        ("t", "anchor_a", "anchor_b", "tdoa_m"),
        ("sigma",),
        ids=("anchor_a", "anchor_b"),
        key=("anchor_a", "anchor_b"),
        nullable=("sigma",),
    ),
    "imu": TableSpec(("t", "ax", "ay", "az", "gx", "gy", "gz")),
    "odometry": TableSpec(("t", "v", "omega")),
    "wheels": TableSpec(("t", "v_left", "v_right")),
    "qr": TableSpec(("t", "marker_id", "x", "y"), ("z",), ids=("marker_id",), key=("marker_id",)),
    "rssi": TableSpec(("t", "beacon_id", "rssi_dbm"), ids=("beacon_id",), key=("beacon_id",)),
    "baro": TableSpec(("t", "height_m")),
}
"""Every table a log may hold, by name (the file stem)."""

_UWB_ID_COLUMNS = {"uwb_range": ("anchor_id",), "uwb_tdoa": ("anchor_a", "anchor_b")}
SIGMA = "sigma"
"""The optional per-measurement noise standard deviation column of ``uwb_range`` and
``uwb_tdoa`` (m, > 0; empty = the sensor's configured noise)."""
_NAN_TOKENS = {"", "nan", "-nan", "+nan", "na", "n/a", "null", "none"}
_EXTS = (".csv", ".parquet")
_HEADER_ROWS = 1  # data row i (0-based) is reported as row i + 2


def _row(i: int) -> int:
    return int(i) + _HEADER_ROWS + 1


@dataclass(frozen=True, eq=False)
class Log:
    """One run: metadata, anchor layout, ground truth and sensor tables.

    Attributes
    ----------
    meta : dict
        Contents of ``meta.toml`` (``scenario``, ``seed``, ``roboloc_version``, ``units`` ...).
    anchors : pandas.DataFrame
        Columns ``anchor_id`` (str), ``x``, ``y``, ``z`` in metres (optional ``kind``).
    truth : pandas.DataFrame
        Columns ``t`` (s), ``x``, ``y`` (m), optional ``z`` (m), ``yaw`` (rad). For simulated
        logs this is the truth as seen through the reference measurement system.
    tables : dict of str to pandas.DataFrame
        Every other table by name (``"uwb_range"``, ``"imu"``, ``"truth_clean"`` ...), columns
        as in :data:`TABLES`.
    """

    meta: dict[str, Any]
    anchors: pd.DataFrame
    truth: pd.DataFrame
    tables: dict[str, pd.DataFrame] = field(default_factory=dict)

    def __getitem__(self, name: str) -> pd.DataFrame:
        """Return table ``name`` (``"anchors"``, ``"truth"`` or a sensor table)."""
        if name == "anchors":
            return self.anchors
        if name == "truth":
            return self.truth
        if name not in self.tables:
            raise DataError(f"log has no table {name!r}; it has {sorted(self.all_tables())}")
        return self.tables[name]

    def all_tables(self) -> dict[str, pd.DataFrame]:
        """All tables including ``anchors`` and ``truth``, by name."""
        return {"anchors": self.anchors, "truth": self.truth, **self.tables}

    def equals(self, other: Log) -> bool:
        """True if meta and every table (names, columns, exact values) are equal."""
        if self.meta != other.meta:
            return False
        a, b = self.all_tables(), other.all_tables()
        if set(a) != set(b):
            return False
        for name in a:
            x, y = a[name], b[name]
            if [str(c) for c in x.columns] != [str(c) for c in y.columns] or len(x) != len(y):
                return False
            ids = TABLES[name].ids if name in TABLES else ()
            for c in x.columns:
                if str(c) in ids:
                    if [str(v) for v in x[c]] != [str(v) for v in y[c]]:
                        return False
                elif not np.array_equal(
                    np.asarray(x[c], dtype=np.float64),
                    np.asarray(y[c], dtype=np.float64),
                    equal_nan=name in TABLES and str(c) in TABLES[name].nullable,
                ):
                    return False
        return True


# --------------------------------------------------------------------------------------------
# reading


def _find_tables(folder: Path) -> dict[str, Path]:
    found: dict[str, Path] = {}
    try:
        entries = sorted(folder.iterdir())
    except OSError as exc:
        raise os_error(folder, exc, "list the log folder") from None
    for p in entries:
        if not p.is_file() or p.suffix not in _EXTS:
            continue
        name = p.stem
        if name not in TABLES:
            raise DataError(
                f"{p}: unknown table {name!r}; a log holds only {sorted(TABLES)} "
                "(see docs/log_format.md)"
            )
        if name in found:
            raise DataError(
                f"{p}: table {name!r} is stored twice, as {found[name].name} and {p.name}; "
                "keep exactly one of the CSV and Parquet forms"
            )
        found[name] = p
    return found


def _read_raw(path: Path) -> pd.DataFrame:
    """Return the table as read (CSV: every cell as text; Parquet: stored dtypes)."""
    if path.suffix == ".csv":
        try:
            df = pd.read_csv(
                path, dtype=str, keep_default_na=False, na_filter=False, skip_blank_lines=True
            )
        except pd.errors.EmptyDataError as exc:
            raise DataError(f"{path}: empty file; expected a header row (row 1)") from exc
        except pd.errors.ParserError as exc:
            raise DataError(f"{path}: malformed CSV: {exc}") from exc
        except UnicodeDecodeError:
            raise (utf8_error(path) or DataError(f"{path}: not UTF-8 text")) from None
        except OSError as exc:
            raise os_error(path, exc, "read") from None
        return df
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path)
    except Exception as exc:  # pyarrow raises several types for corrupt files
        raise DataError(f"{path}: cannot read Parquet file: {exc}") from exc
    try:
        return table.to_pandas()
    except UnicodeDecodeError:  # a string column with bytes that are not UTF-8
        raise DataError(f"{path}: a text column holds bytes that are not UTF-8") from None


def _csv_header(path: Path) -> list[str] | None:
    """The header row of a CSV file (first non-blank line), or None if there is none."""
    with open(path, encoding="utf-8-sig", newline="") as fh:
        for row in csv.reader(fh):
            if any(cell != "" for cell in row):
                return row
    return None


def _header_ok(cols: list[str], spec: TableSpec) -> bool:
    """True when the columns are a valid layout (so only cell checks remain)."""
    return (
        len(set(cols)) == len(cols)
        and all(c in cols for c in spec.required)
        and all(c in spec.columns for c in cols)
    )


def _arrow_ids(col: Any) -> pd.Series | None:
    """An Arrow id column as the pandas ``str`` column the checked path builds, or None if
    some id is missing (null or blank), which the checked path then reports."""
    import pyarrow as pa
    import pyarrow.compute as pc

    if not (pa.types.is_string(col.type) or pa.types.is_large_string(col.type)):
        return None
    if col.null_count:
        return None
    if len(col) and pc.any(pc.equal(pc.utf8_trim_whitespace(col), "")).as_py():
        return None
    return pd.Series(pd.array(col.combine_chunks(), dtype=pd.StringDtype(na_value=np.nan)))


def _arrow_floats(col: Any, nullable: bool = False) -> np.ndarray | None:
    """An Arrow numeric column as float64, or None when a cell is missing or not finite (the
    checked path then names it); with ``nullable`` a missing cell is NaN (inf still None)."""
    import pyarrow as pa

    if not (
        pa.types.is_floating(col.type)
        or pa.types.is_integer(col.type)
        or pa.types.is_null(col.type)
    ):
        return None
    if col.null_count and not nullable:
        return None
    if pa.types.is_null(col.type):
        return np.full(len(col), np.nan)
    if col.null_count:
        out = np.asarray(col.to_numpy(zero_copy_only=False), dtype=np.float64)
    else:
        out = np.asarray(col.to_numpy(), dtype=np.float64)
    ok = np.isfinite(out) | np.isnan(out) if nullable else np.isfinite(out)
    if not np.all(ok):
        return None
    return out


def _release_arrow_memory() -> None:
    """Hand the memory pyarrow's pool kept from the parsed tables back to the system."""
    import pyarrow as pa

    pa.default_memory_pool().release_unused()


def _fast_table(name: str, path: Path) -> pd.DataFrame | None:
    """Typed, multi-threaded read of a well-formed table with pyarrow.

    Returns None whenever the table is not plainly valid (bad header, a cell that is not a
    finite number, a missing id, a parse error ...): :func:`_read_raw` and
    :func:`_validate_table` then read it cell by cell and report the first problem with its
    file, row and column. Floats are parsed with correct rounding, so the values equal those
    of the checked path bit for bit.
    """
    import pyarrow as pa

    spec = TABLES[name]
    try:
        if path.suffix == ".csv":
            import pyarrow.csv as pacsv

            header = _csv_header(path)
            if header is None or not _header_ok(header, spec):
                return None
            types = {c: (pa.string() if c in spec.ids else pa.float64()) for c in header}
            table = pacsv.read_csv(
                path,
                convert_options=pacsv.ConvertOptions(
                    column_types=types,
                    strings_can_be_null=False,
                    quoted_strings_can_be_null=False,
                ),
            )
        else:
            import pyarrow.parquet as pq

            table = pq.read_table(path)
    except (pa.ArrowException, OSError, ValueError, UnicodeDecodeError):
        return None
    cols = [str(c) for c in table.column_names]
    if not _header_ok(cols, spec):
        return None
    out: dict[str, Any] = {}
    for c in spec.columns:
        if c not in cols:
            continue
        col = table.column(c)
        v = _arrow_ids(col) if c in spec.ids else _arrow_floats(col, c in spec.nullable)
        if v is None:
            return None
        out[c] = v
    del table
    return pd.DataFrame(out, copy=False)  # no consolidation copy of the float columns


def read_numeric_csv(
    path: str | Path,
    header: Sequence[str],
    *,
    bool_cols: Sequence[str] = (),
    nonfinite_ok: Sequence[str] = (),
) -> dict[str, np.ndarray] | None:
    """Fast typed read of a plain numeric CSV table (pyarrow, multi-threaded).

    For readers that also have a cell-by-cell checked path with exact messages (as
    :func:`read_log` does): returns the columns only when the file is plainly valid, else
    None, and the caller then runs its checked path to name the bad file / row / column.

    Parameters
    ----------
    path : str or Path
        The CSV file; its header row must be exactly ``header``.
    header : sequence of str
        Expected columns, in order.
    bool_cols : sequence of str
        Columns holding ``true`` / ``false`` (returned as bool).
    nonfinite_ok : sequence of str
        Numeric columns that may hold ``nan`` / ``inf`` (all others must be finite).

    Returns
    -------
    dict of str to ndarray, or None
        float64 (bool for ``bool_cols``) columns, values equal to Python's ``float`` of each
        cell (correctly rounded parsing).
    """
    import pyarrow as pa
    import pyarrow.csv as pacsv

    p = Path(path)
    try:
        got = _csv_header(p)
        if got != list(header):
            return None
        types = {c: (pa.bool_() if c in bool_cols else pa.float64()) for c in header}
        table = pacsv.read_csv(
            p,
            convert_options=pacsv.ConvertOptions(
                column_types=types,
                true_values=["true"],
                false_values=["false"],
                null_values=[] if not nonfinite_ok else ["nan", "NaN"],
                strings_can_be_null=False,
            ),
        )
    except (pa.ArrowException, OSError, ValueError, UnicodeDecodeError):
        return None
    out: dict[str, np.ndarray] = {}
    for c in header:
        col = table.column(c)
        if c in bool_cols:
            if col.null_count:
                return None
            out[c] = np.asarray(col.to_numpy(), dtype=bool)
            continue
        v = np.asarray(col.to_numpy(zero_copy_only=False), dtype=np.float64)
        if c not in nonfinite_ok and (col.null_count or not np.all(np.isfinite(v))):
            return None
        out[c] = v
    return out


def _to_float(values: pd.Series, path: Path, col: str, nullable: bool = False) -> np.ndarray:
    """Convert one numeric column, naming the first bad cell (``nullable``: an empty / NaN
    cell is NaN, an infinite one still an error)."""
    if values.dtype == object or pd.api.types.is_string_dtype(values.dtype):
        text = values.astype(str).to_numpy()
        try:
            out = np.asarray(text, dtype=np.float64)
        except ValueError:
            out = np.empty(len(text))
            for i, s in enumerate(text):
                try:
                    out[i] = float(s)
                except ValueError:
                    if s.strip().lower() in _NAN_TOKENS:
                        out[i] = np.nan
                        continue
                    raise DataError(
                        f"{path.name} row {_row(i)} column {col!r}: expected a number, "
                        f"got {s!r} (file {path})"
                    ) from None
    elif pd.api.types.is_bool_dtype(values.dtype) or not pd.api.types.is_numeric_dtype(
        values.dtype
    ):
        raise DataError(
            f"{path.name} row {_row(0)} column {col!r}: expected a numeric column, got dtype "
            f"{values.dtype} (file {path})"
        )
    else:
        out = values.to_numpy(dtype=np.float64, na_value=np.nan)
    bad = np.isinf(out) if nullable else ~np.isfinite(out)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        allowed = (
            "an empty cell means none; inf is not allowed"
            if nullable
            else "missing values, NaN and inf are not allowed"
        )
        raise DataError(
            f"{path.name} row {_row(i)} column {col!r}: expected a finite number, got "
            f"{out[i]!r} ({allowed}; file {path})"
        )
    return out


def _to_ids(values: pd.Series, path: Path, col: str) -> np.ndarray:
    if pd.api.types.is_float_dtype(values.dtype):
        raise DataError(
            f"{path.name} row {_row(0)} column {col!r}: expected text or integer ids, got "
            f"dtype {values.dtype} (file {path})"
        )
    null = np.asarray(values.isna().to_numpy(), dtype=bool)
    text = values.astype(object).where(~null, "").astype(str)
    missing = null | np.asarray((text.str.strip() == "").to_numpy(), dtype=bool)
    if missing.any():
        i = int(np.flatnonzero(missing)[0])
        raise DataError(f"{path.name} row {_row(i)} column {col!r}: missing id (file {path})")
    return np.asarray(text.to_numpy(dtype=object), dtype=object)


def _validate_table(name: str, raw: pd.DataFrame, path: Path) -> pd.DataFrame:
    spec = TABLES[name]
    cols = [str(c) for c in raw.columns]
    seen: set[str] = set()
    for c in cols:
        if c in seen:
            raise DataError(f"{path.name} row 1 column {c!r}: duplicate column (file {path})")
        seen.add(c)
    for c in spec.required:
        if c not in cols:
            raise DataError(
                f"{path.name} row 1 column {c!r}: missing required column; expected columns "
                f"{list(spec.required)} (optional {list(spec.optional)}), got {cols} "
                f"(file {path})"
            )
    for c in cols:
        if c not in spec.columns:
            raise DataError(
                f"{path.name} row 1 column {c!r}: unknown column; {name} tables have "
                f"{list(spec.required)} (optional {list(spec.optional)}) (file {path})"
            )
    out: dict[str, np.ndarray] = {}
    for c in spec.columns:
        if c not in cols:
            continue
        if c in spec.ids:
            out[c] = _to_ids(raw[c], path, c)
        else:
            out[c] = _to_float(raw[c], path, c, c in spec.nullable)
    return _check_table(name, pd.DataFrame(out), path)


def _check_table(name: str, df: pd.DataFrame, path: Path) -> pd.DataFrame:
    """Table-level checks of a table whose cells are valid: time order, unique keys and
    (anchors) unique ids."""
    spec = TABLES[name]
    if SIGMA in spec.nullable and SIGMA in df.columns:
        _check_sigma(df[SIGMA].to_numpy(dtype=np.float64), f"{path.name} row {{row}}", path)
    if spec.timed and len(df):
        _check_time(df, spec, path)
    if name == "anchors":
        ids = df["anchor_id"].to_numpy()
        _, first = np.unique(ids, return_index=True)
        if len(first) != len(ids):
            dup = sorted(set(range(len(ids))) - set(first.tolist()))[0]
            raise DataError(
                f"{path.name} row {_row(dup)} column 'anchor_id': duplicate anchor id "
                f"{ids[dup]!r} (file {path})"
            )
    return df


def _check_sigma(sig: np.ndarray, where: str, path: Path | None = None) -> None:
    """A DataError naming the first ``sigma`` cell that is given but not a finite number > 0
    (``where`` has a ``{row}`` placeholder)."""
    bad = np.flatnonzero(~(np.isnan(sig) | (np.isfinite(sig) & (sig > 0.0))))
    if bad.size:
        i = int(bad[0])
        tail = f"; file {path})" if path is not None else ")"
        raise DataError(
            f"{where.format(row=_row(i))} column {SIGMA!r}: expected a standard deviation > 0 "
            f"in metres, got {sig[i]!r} (an empty cell means none{tail}"
        )


def _first_repeated_key(t: np.ndarray, codes: np.ndarray, n_codes: int) -> int | None:
    """Index of the first row (in file order) whose ``(t, code)`` occurred on an earlier row,
    as ``DataFrame.duplicated(keep="first")`` finds it; None if every pair is unique.

    ``t`` is non-decreasing, so equal times form runs; ``codes`` lie in ``[0, n_codes)``.
    """
    group = np.concatenate(([0], np.cumsum(t[1:] != t[:-1])))
    n_groups = int(group[-1]) + 1 if group.size else 0
    if n_groups * n_codes <= 8 * t.size + 1024:  # one counter per (run, code): no sort
        counts = np.bincount(group * n_codes + codes, minlength=n_groups * n_codes)
        if counts.max(initial=0) <= 1:
            return None
    order = np.lexsort((codes, t))  # stable: equal pairs keep their file order
    ts, cs = t[order], codes[order]
    rep = (ts[1:] == ts[:-1]) & (cs[1:] == cs[:-1])
    if not rep.any():
        return None
    return int(order[1:][rep].min())


def _check_time(df: pd.DataFrame, spec: TableSpec, path: Path) -> None:
    t = df["t"].to_numpy()
    dt = np.diff(t)
    back = np.flatnonzero(dt < 0)
    if back.size:
        i = int(back[0]) + 1
        raise TimeOrderError(
            f"{path.name} row {_row(i)} column 't': t={t[i]!r} s precedes t={t[i - 1]!r} s "
            f"(row {_row(i - 1)}); tables must be time-ordered (file {path})"
        )
    same = np.flatnonzero(dt == 0)
    if not same.size:
        return
    if not spec.key:
        i = int(same[0]) + 1
        raise TimeOrderError(
            f"{path.name} row {_row(i)} column 't': duplicate timestamp t={t[i]!r} s "
            f"(also row {_row(i - 1)}); {path.stem} timestamps must be strictly increasing "
            f"(file {path})"
        )
    codes = np.zeros(t.size, dtype=np.int64)
    n_codes = 1
    for k in spec.key:
        c, uniq = pd.factorize(df[k], sort=False)
        codes = codes * max(len(uniq), 1) + c.astype(np.int64)
        n_codes *= max(len(uniq), 1)
    first = _first_repeated_key(t, codes, n_codes)
    if first is not None:
        i = first
        what = ", ".join(f"{k}={str(df[k].iloc[i])!r}" for k in spec.key)
        raise TimeOrderError(
            f"{path.name} row {_row(i)} column 't': duplicate timestamp t={t[i]!r} s for the "
            f"same {what}; a repeated t is allowed only for different {list(spec.key)} "
            f"(file {path})"
        )


def read_meta(folder: str | Path) -> dict[str, Any]:
    """``meta.toml`` of the log folder ``folder``, checked as :func:`read_log` checks it (a
    DataError naming the file: missing, invalid TOML, another format version)."""
    mp = Path(folder) / "meta.toml"
    if not mp.is_file():
        raise DataError(f"{mp}: missing meta.toml; every log folder needs one (docs/log_format.md)")
    try:
        meta = tomllib.loads(read_text(mp))
    except tomllib.TOMLDecodeError as exc:
        raise DataError(f"{mp}: invalid TOML: {exc}") from exc
    fv = meta.get("format_version", FORMAT_VERSION)
    if fv != FORMAT_VERSION:
        raise DataError(
            f"{mp}: key 'format_version': this roboloc reads format {FORMAT_VERSION}, got {fv!r}"
        )
    return meta


def read_log(path: str | Path) -> Log:
    """Read and validate a log folder.

    Parameters
    ----------
    path : str or Path
        The log folder.

    Returns
    -------
    Log
        With ``anchors`` and ``truth`` empty (columns only) when their files are absent.

    Raises
    ------
    DataError
        Missing folder or ``meta.toml``; unknown table file; a table present as both CSV and
        Parquet; a missing, duplicate or unknown column; a non-numeric, NaN or infinite value;
        a missing id; duplicate anchor ids; an anchor id in ``uwb_range`` / ``uwb_tdoa`` that
        ``anchors`` does not list. Messages give file, row (header = row 1) and column.
    TimeOrderError
        Unsorted timestamps, or a repeated ``t`` (allowed only in ``uwb_range``, ``uwb_tdoa``,
        ``rssi`` and ``qr`` for different anchor / pair / beacon / marker ids).
    """
    folder = Path(path)
    if not folder.is_dir():
        raise DataError(f"{folder}: log folder not found (or not a folder)")
    meta = read_meta(folder)
    files = _find_tables(folder)
    frames: dict[str, pd.DataFrame] = {}
    for name, p in files.items():
        fast = _fast_table(name, p)
        if fast is not None:
            frames[name] = _check_table(name, fast, p)
        else:
            frames[name] = _validate_table(name, _read_raw(p), p)
    for name in ("anchors", "truth"):
        if name not in frames:
            spec = TABLES[name]
            empty = {
                c: pd.Series([], dtype=object if c in spec.ids else np.float64)
                for c in spec.required
            }
            frames[name] = pd.DataFrame(empty)
    known = set(frames["anchors"]["anchor_id"].tolist())
    for name, cols in _UWB_ID_COLUMNS.items():
        if name not in frames:
            continue
        df = frames[name]
        for c in cols:
            unknown = ~df[c].isin(sorted(known)).to_numpy()
            if unknown.any():
                ids = df[c].to_numpy()
                i = int(np.flatnonzero(unknown)[0])
                src = files.get("anchors")
                raise DataError(
                    f"{files[name].name} row {_row(i)} column {c!r}: unknown anchor id "
                    f"{ids[i]!r}; {src.name if src else 'anchors.csv (absent)'} lists "
                    f"{sorted(known)} (file {files[name]})"
                )
    _release_arrow_memory()
    anchors = frames.pop("anchors")
    truth = frames.pop("truth")
    return Log(meta=meta, anchors=anchors, truth=truth, tables=dict(sorted(frames.items())))


# --------------------------------------------------------------------------------------------
# writing


def _fmt_float(x: float) -> str:
    return repr(float(x))


def _table_for_write(name: str, df: pd.DataFrame) -> pd.DataFrame:
    if name not in TABLES:
        raise DataError(f"table {name!r}: unknown; a log holds only {sorted(TABLES)}")
    spec = TABLES[name]
    cols = [str(c) for c in df.columns]
    missing = [c for c in spec.required if c not in cols]
    extra = [c for c in cols if c not in spec.columns]
    if missing or extra:
        raise DataError(
            f"table {name!r}: expected columns {list(spec.required)} (optional "
            f"{list(spec.optional)}), got {cols} (missing {missing}, unknown {extra})"
        )
    out: dict[str, Any] = {}
    for c in spec.columns:
        if c not in cols:
            continue
        if c in spec.ids:
            out[c] = np.asarray([str(v) for v in df[c].to_numpy()], dtype=object)
        else:
            v = np.asarray(df[c].to_numpy(dtype=np.float64, na_value=np.nan))
            if c == SIGMA and c in spec.nullable:
                _check_sigma(v, f"table {name!r} row {{row}}")
            elif not np.all(np.isfinite(v)):
                i = int(np.flatnonzero(~np.isfinite(v))[0])
                raise DataError(
                    f"table {name!r} row {_row(i)} column {c!r}: expected a finite number, "
                    f"got {v[i]!r}"
                )
            out[c] = v
    return pd.DataFrame(out, columns=list(out))


def _fmt_cell(x: float) -> str:
    """A nullable cell: empty for NaN, else the exact repr."""
    return "" if x != x else repr(float(x))


def _write_csv(
    df: pd.DataFrame, path: Path, ids: tuple[str, ...], nullable: tuple[str, ...] = ()
) -> None:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(list(df.columns))
    columns = []
    for c in df.columns:
        vals = df[c].to_numpy()
        if c in ids:
            columns.append([str(v) for v in vals])
        elif c in nullable:
            columns.append([_fmt_cell(v) for v in vals])
        else:
            columns.append([_fmt_float(v) for v in vals])
    w.writerows(zip(*columns, strict=True))
    path.write_text(buf.getvalue(), encoding="utf-8", newline="")


def _write_parquet(df: pd.DataFrame, path: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    arrays = []
    for c in df.columns:
        v = df[c].to_numpy()
        if v.dtype == object:
            arrays.append(pa.array([str(s) for s in v], type=pa.string()))
        else:  # NaN (a nullable column's "none") is stored as null
            arrays.append(pa.array(v, type=pa.float64(), from_pandas=True))
    table = pa.Table.from_arrays(arrays, names=[str(c) for c in df.columns])
    pq.write_table(table, path, compression="zstd", write_statistics=False)


def _default_meta(meta: Mapping[str, Any]) -> dict[str, Any]:
    from roboloc import __version__

    out: dict[str, Any] = {"format_version": FORMAT_VERSION, "roboloc_version": __version__}
    out.update(meta)
    out.setdefault(
        "units",
        {
            "t": "s",
            "position": "m",
            "angle": "rad",
            "acceleration": "m/s^2",
            "angular_rate": "rad/s",
            "rssi": "dBm",
        },
    )
    return out


def write_log(
    log: Log,
    path: str | Path,
    fmt: Literal["csv", "parquet"] = "csv",
    *,
    overwrite: bool = False,
) -> Path:
    """Write ``log`` to the folder ``path`` atomically.

    Everything is written into a temporary sibling folder (``.NAME.tmp-*``), which is renamed
    to ``path`` only when complete; if anything fails the temporary folder is removed and no
    partial log remains.

    Parameters
    ----------
    log : Log
        The log; ``meta`` gets ``format_version``, ``roboloc_version`` and ``units`` if absent.
    path : str or Path
        Target folder.
    fmt : {"csv", "parquet"}
        Table format. CSV floats are written with Python's shortest exact ``repr`` so a
        read-back is bit-exact and identical logs give identical bytes.
    overwrite : bool
        Replace an existing ``path``. The old folder is first renamed aside, the new one renamed
        into place, then the old one deleted; at no time is a partial log visible at ``path``.

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    ConfigError
        Unknown ``fmt``, or ``path`` exists and ``overwrite`` is False.
    DataError
        A table with unknown name, wrong columns or non-finite values.
    """
    if fmt not in ("csv", "parquet"):
        raise ConfigError(f"fmt: expected 'csv' or 'parquet', got {fmt!r}")
    target = Path(path)
    if target.exists() and not overwrite:
        raise ConfigError(f"{target}: already exists; pass overwrite=True to replace it")
    prepared = {name: _table_for_write(name, df) for name, df in log.all_tables().items()}
    meta_text = toml_dumps(_default_meta(log.meta))
    with atomic_directory(target, overwrite=overwrite) as tmp:
        (tmp / "meta.toml").write_text(meta_text, encoding="utf-8", newline="\n")
        for name, df in prepared.items():
            if fmt == "csv":
                _write_csv(df, tmp / f"{name}.csv", TABLES[name].ids, TABLES[name].nullable)
            else:
                _write_parquet(df, tmp / f"{name}.parquet")
    logger.debug("wrote log %s (%s, %d tables)", target, fmt, len(prepared))
    return target
