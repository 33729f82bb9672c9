"""What the converters (ROS bags, generic CSV, recorded datasets) share.

* strict reading of a mapping file (TOML): unknown keys are refused, naming the key path and
  the file (:func:`check_keys`, :func:`load_toml`);
* the ``[anchors]`` table of a mapping file (:func:`parse_anchors`);
* turning collected columns into valid log tables (:func:`assemble_table`): rows sorted by
  ``t`` (stable), rows with a non-finite number dropped, rows repeating the ``(t, id)`` of an
  earlier row dropped (the first is kept), every drop counted;
* the anchor-id check of the UWB tables (:func:`check_anchor_ids`), so that a converted log
  always reads back with :func:`~roboloc.io.log.read_log`.
"""

from __future__ import annotations

import logging
import tomllib
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from roboloc.errors import ConfigError, DataError
from roboloc.io.log import TABLES

__all__ = [
    "CONVERTIBLE_TABLES",
    "Dropped",
    "assemble_table",
    "check_anchor_ids",
    "check_keys",
    "load_toml",
    "parse_anchors",
]

logger = logging.getLogger(__name__)

CONVERTIBLE_TABLES = tuple(t for t in TABLES if t not in ("anchors", "truth_clean"))
"""Log tables a converter may fill from a recording (``anchors`` comes from the mapping)."""

Dropped = dict[str, dict[str, int]]
"""``{table: {"nonfinite": n, "repeated_t": m}}``: rows a converter left out, by reason."""


def load_toml(path: str | Path, what: str) -> dict[str, Any]:
    """Read a TOML mapping file; a missing file or bad TOML is a one-line ConfigError."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{what} {p}: file not found")
    try:
        return tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p.name}: invalid TOML: {exc} (file {p})") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p.name}: not UTF-8 text: {exc} (file {p})") from exc


def check_keys(table: Mapping[str, Any], allowed: Iterable[str], where: str, source: str) -> None:
    """Refuse a key of ``table`` that is not in ``allowed``.

    Parameters
    ----------
    table : mapping
        One TOML table.
    allowed : iterable of str
        Its allowed keys.
    where : str
        Key path of ``table`` (``"topics./imu"``); ``""`` for the top level.
    source : str
        File name for the message.
    """
    allowed = list(allowed)
    for key in table:
        if key not in allowed:
            path = f"{where}.{key}" if where else key
            raise ConfigError(f"{source}: key {path!r}: unknown key; allowed keys are {allowed}")


def expect_table(value: Any, where: str, source: str) -> dict[str, Any]:
    """``value`` must be a TOML table."""
    if not isinstance(value, dict):
        raise ConfigError(
            f"{source}: key {where!r}: expected a table, got {type(value).__name__} {value!r}"
        )
    return value


def expect_str(value: Any, where: str, source: str, choices: Iterable[str] | None = None) -> str:
    """``value`` must be a string (one of ``choices`` when given)."""
    if not isinstance(value, str):
        raise ConfigError(f"{source}: key {where!r}: expected a string, got {value!r}")
    if choices is not None:
        choices = list(choices)
        if value not in choices:
            raise ConfigError(f"{source}: key {where!r}: expected one of {choices}, got {value!r}")
    return value


def expect_number(value: Any, where: str, source: str) -> float:
    """``value`` must be a finite int or float (not a bool)."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value):
        raise ConfigError(f"{source}: key {where!r}: expected a finite number, got {value!r}")
    return float(value)


def parse_anchors(
    value: Any, source: str, base: Path | None, where: str = "anchors"
) -> pd.DataFrame:
    """The ``[anchors]`` table: ``ID = [x, y, z]`` (m) or ``ID = { x = ..., y = ..., z = ...,
    kind = "uwb" }``, or ``file = "anchors.csv"``.

    A file (relative to the mapping file's folder) has the log's ``anchors`` columns
    ``anchor_id, x, y, z`` (optional ``kind``).
    """
    table = expect_table(value, where, source)
    if "file" in table:
        check_keys(table, ["file"], where, source)
        name = expect_str(table["file"], f"{where}.file", source)
        p = Path(name)
        if not p.is_absolute() and base is not None:
            p = base / p
        if not p.is_file():
            raise ConfigError(f"{source}: key '{where}.file': {p}: file not found")
        raw = pd.read_csv(p, dtype={"anchor_id": str, "kind": str})
        need = ["anchor_id", "x", "y", "z"]
        missing = [c for c in need if c not in raw.columns]
        if missing:
            raise DataError(
                f"{p.name} row 1: missing column(s) {missing}; expected {need} (file {p})"
            )
        out = pd.DataFrame({"anchor_id": raw["anchor_id"].astype(str).to_numpy(dtype=object)})
        for c in ("x", "y", "z"):
            v = pd.to_numeric(raw[c], errors="coerce").to_numpy(dtype=np.float64)
            bad = np.flatnonzero(~np.isfinite(v))
            if bad.size:
                raise DataError(
                    f"{p.name} row {int(bad[0]) + 2} column {c!r}: expected a finite number "
                    f"(file {p})"
                )
            out[c] = v
        if "kind" in raw.columns:
            out["kind"] = raw["kind"].astype(str).to_numpy(dtype=object)
        return out
    ids, xyz, kinds = [], [], []
    for aid, pos in table.items():
        key = f"{where}.{aid}"
        kind = None
        if isinstance(pos, dict):  # A1 = { x = 0.0, y = 0.0, z = 2.0, kind = "uwb" }
            check_keys(pos, ["x", "y", "z", "kind"], key, source)
            if "x" not in pos or "y" not in pos:
                raise ConfigError(f"{source}: key {key!r}: needs x and y (m)")
            if "kind" in pos:
                kind = expect_str(pos["kind"], f"{key}.kind", source)
            pos = [pos["x"], pos["y"], *([pos["z"]] if "z" in pos else [])]
        if (
            not isinstance(pos, list)
            or len(pos) not in (2, 3)
            or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in pos)
        ):
            raise ConfigError(
                f"{source}: key {key!r}: expected [x, y] or [x, y, z] in m, got {pos!r}"
            )
        p3 = [float(v) for v in pos] + ([0.0] if len(pos) == 2 else [])
        if not all(np.isfinite(p3)):
            raise ConfigError(f"{source}: key {key!r}: expected finite coordinates, got {pos!r}")
        ids.append(str(aid))
        xyz.append(p3)
        kinds.append(kind)
    arr = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    out = pd.DataFrame(
        {
            "anchor_id": np.asarray(ids, dtype=object),
            "x": arr[:, 0],
            "y": arr[:, 1],
            "z": arr[:, 2],
        }
    )
    if any(k is not None for k in kinds):
        if any(k is None for k in kinds):
            lacking = ids[kinds.index(None)]
            raise ConfigError(
                f"{source}: key '{where}.{lacking}': give kind for every anchor or for none"
            )
        out["kind"] = np.asarray(kinds, dtype=object)
    return out


def assemble_table(
    name: str, columns: Mapping[str, Any], dropped: Dropped, what: str
) -> pd.DataFrame:
    """Build a valid log table from collected columns.

    Parameters
    ----------
    name : str
        Log table name (a key of :data:`~roboloc.io.log.TABLES`).
    columns : mapping
        Column name -> sequence (``t`` in s; ids as text).
    dropped : Dropped
        Updated with the rows left out: ``nonfinite`` (a number that is NaN or infinite, e.g.
        a ``sensor_msgs/Range`` reading of +inf for "no return") and ``repeated_t`` (same ``t``
        and id as an earlier row, or the same ``t`` in a table that needs strictly increasing
        times; the first row is kept).
    what : str
        Where the data came from (for the log message).

    Returns
    -------
    pandas.DataFrame
        Columns in the log's order, sorted by ``t`` (stable).
    """
    spec = TABLES[name]
    order = [c for c in spec.columns if c in columns]
    data: dict[str, np.ndarray] = {}
    for c in order:
        if c in spec.ids:
            data[c] = np.asarray([str(v) for v in columns[c]], dtype=object)
        else:
            data[c] = np.asarray(columns[c], dtype=np.float64)
    df = pd.DataFrame(data, columns=order)
    counts = {"nonfinite": 0, "repeated_t": 0}
    numeric = [c for c in order if c not in spec.ids]
    if numeric and len(df):
        ok = np.all(np.isfinite(df[numeric].to_numpy(dtype=np.float64)), axis=1)
        counts["nonfinite"] = int((~ok).sum())
        if counts["nonfinite"]:
            df = df.loc[ok]
    if spec.timed and len(df):
        df = df.sort_values("t", kind="stable")
        dup = df.duplicated(subset=["t", *spec.key], keep="first").to_numpy()
        counts["repeated_t"] = int(dup.sum())
        if counts["repeated_t"]:
            df = df.loc[~dup]
    df = df.reset_index(drop=True)
    if any(counts.values()):
        logger.info("%s -> %s: dropped %s", what, name, counts)
        prev = dropped.setdefault(name, {"nonfinite": 0, "repeated_t": 0})
        for k, v in counts.items():
            prev[k] += v
    return df


def check_anchor_ids(
    tables: Mapping[str, pd.DataFrame],
    anchors: pd.DataFrame,
    origin: Mapping[str, str],
    source: str,
) -> None:
    """Every id of ``uwb_range`` / ``uwb_tdoa`` must be an anchor of the mapping.

    ``origin`` maps a table name to the topics / columns it came from (for the message).
    """
    known = set(anchors["anchor_id"].tolist()) if len(anchors) else set()
    for name, cols in (("uwb_range", ("anchor_id",)), ("uwb_tdoa", ("anchor_a", "anchor_b"))):
        df = tables.get(name)
        if df is None or not len(df):
            continue
        for c in cols:
            bad = ~df[c].isin(sorted(known)).to_numpy()
            if bad.any():
                aid = df[c].to_numpy()[int(np.flatnonzero(bad)[0])]
                raise DataError(
                    f"{source}: {origin.get(name, name)}: {name} column {c!r} names anchor "
                    f"{aid!r}, which [anchors] does not list ({sorted(known)}); add it to "
                    "[anchors] of the mapping file"
                )
