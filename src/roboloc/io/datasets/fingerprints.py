"""Loaders of the RSSI fingerprint sets: UJIIndoorLoc WiFi (building 0, floor 1) and UCI BLE.

Fingerprint sets are collections of labelled scans, not time series of one run, so they are
returned as tidy DataFrames (one row per scan: label / position columns, then one RSSI column
per access point or beacon in dBm, the "not detected" sentinel replaced by NaN) rather than as
logs.
"""

from __future__ import annotations

import os
import re
from typing import Literal

import numpy as np
import pandas as pd

from roboloc.errors import ConfigError, DataError
from roboloc.io.datasets._common import locate_folder, read_numeric_csv

__all__ = [
    "UCI_BLE_BEACONS",
    "UCI_BLE_FOLDER",
    "UJI_FOLDER",
    "fingerprints_long",
    "load_uci_ble",
    "load_uji_wifi",
]

UJI_FOLDER = "ujiindoorloc_wifi_b0f1_subset"
"""Folder name of the UJIIndoorLoc subset."""

UCI_BLE_FOLDER = "uci_ble_rssi_ibeacon"
"""Folder name of the UCI BLE set."""

UCI_BLE_BEACONS = tuple(f"b{3001 + i}" for i in range(13))
"""Beacon columns ``b3001`` ... ``b3013``."""

_UJI_FILES = {"train": "trainingData_B0_F1.csv", "validation": "validationData_B0_F1.csv"}
_UJI_LABELS = {
    "LONGITUDE": "x",
    "LATITUDE": "y",
    "FLOOR": "floor",
    "BUILDINGID": "building",
    "SPACEID": "space_id",
    "RELATIVEPOSITION": "relative_position",
    "USERID": "user_id",
    "PHONEID": "phone_id",
    "TIMESTAMP": "timestamp",
}
_UJI_NOT_DETECTED = 100.0
_BLE_NOT_HEARD = -198.0  # -200 (and a few -199 / -198) mean "not heard"
_CELL = re.compile(r"^([A-Z])(\d{2})$")


def load_uji_wifi(
    split: Literal["train", "validation"] = "train",
    root: str | os.PathLike[str] | None = None,
) -> pd.DataFrame:
    """Load the UJIIndoorLoc building-0 floor-1 subset (WiFi RSSI fingerprints).

    Parameters
    ----------
    split : {"train", "validation"}
        ``trainingData_B0_F1.csv`` (1,356 scans at 67 reference points) or
        ``validationData_B0_F1.csv`` (208 scans, the standard test split).
    root : path, optional
        Folder holding the dataset folders.

    Returns
    -------
    pandas.DataFrame
        One row per scan: ``scan`` (0-based data row, file line ``scan + 2``), ``x``, ``y``
        (m, the projected LONGITUDE / LATITUDE), ``floor``, ``building``, ``space_id``,
        ``relative_position`` (1 inside / 2 outside), ``user_id``, ``phone_id`` (int),
        ``timestamp`` (int, unix s), then the 167 ``WAPnnn`` columns: RSSI in dBm (float), NaN
        where the file has 100 ("not detected"). ``df.attrs["rssi_columns"]`` lists them.

    Raises
    ------
    ConfigError
        Unknown ``split``.
    DataError
        Missing folder or file, a missing label column, a non-numeric cell, or an RSSI outside
        [-110, 0] dBm that is not the sentinel 100 (file, line and column named).
    """
    if split not in _UJI_FILES:
        raise ConfigError(f"split: expected 'train' or 'validation', got {split!r}")
    folder = locate_folder(UJI_FOLDER, root)
    path = folder / _UJI_FILES[split]
    try:
        header = pd.read_csv(path, nrows=0).columns.tolist()
    except FileNotFoundError as exc:
        raise DataError(f"{path}: file not found") from exc
    except (pd.errors.EmptyDataError, pd.errors.ParserError) as exc:
        raise DataError(f"{path}: cannot read the header: {exc}") from exc
    missing = [c for c in _UJI_LABELS if c not in header]
    if missing:
        raise DataError(f"{path} line 1: missing column(s) {missing}")
    waps = [c for c in header if c.startswith("WAP")]
    other = [c for c in header if c not in waps and c not in _UJI_LABELS]
    if other or not waps:
        raise DataError(f"{path} line 1: unexpected column(s) {other or 'no WAPnnn columns'}")
    raw = read_numeric_csv(path, header)
    out: dict[str, np.ndarray] = {"scan": np.arange(len(raw), dtype=np.int64)}
    for src, dst in _UJI_LABELS.items():
        v = raw[src].to_numpy()
        out[dst] = v if dst in ("x", "y") else _as_int(v, path, src)
    rssi = raw[waps].to_numpy()
    absent = rssi == _UJI_NOT_DETECTED
    bad = ~absent & ((rssi > 0.0) | (rssi < -110.0))
    if bad.any():
        i, j = (int(k[0]) for k in np.nonzero(bad))
        raise DataError(
            f"{path} line {i + 2} column {waps[j]!r}: RSSI {rssi[i, j]!r} dBm outside "
            "[-110, 0] and not the 'not detected' value 100"
        )
    rssi = np.where(absent, np.nan, rssi)
    df = pd.DataFrame(out)
    df = pd.concat([df, pd.DataFrame(rssi, columns=waps)], axis=1)
    df.attrs["rssi_columns"] = waps
    df.attrs["source"] = str(path)
    return df


def load_uci_ble(root: str | os.PathLike[str] | None = None) -> pd.DataFrame:
    """Load the UCI BLE iBeacon set (1,420 labelled scans, 13 beacons, 105 grid cells).

    Parameters
    ----------
    root : path, optional
        Folder holding the dataset folders.

    Returns
    -------
    pandas.DataFrame
        One row per scan: ``scan`` (0-based data row, file line ``scan + 2``), ``location``
        (cell label such as ``"K04"``), ``cell_col`` (int, letter A = 1), ``cell_row`` (int,
        counted top to bottom on the source map; positions are in cells, not metres),
        ``time`` (datetime64, local wall clock parsed as month-day-year; 115 rows of the file
        have no seconds, ``"10-04-2016 10:58"``, and are read at minute resolution, counted in
        ``df.attrs["dates_without_seconds"]``), then
        ``b3001`` ... ``b3013``: RSSI in dBm (float), NaN where the file has the "not heard"
        sentinel (-200, or -199 / -198). ``df.attrs["rssi_columns"]`` lists them.

    Raises
    ------
    DataError
        Missing folder or file, a wrong header, a malformed cell label or date, a non-numeric
        RSSI (file, line and column named).
    """
    folder = locate_folder(UCI_BLE_FOLDER, root)
    path = folder / "iBeacon_RSSI_Labeled.csv"
    columns = ["location", "date", *UCI_BLE_BEACONS]
    raw = read_numeric_csv(path, columns, text_columns=("location", "date"))
    loc = raw["location"].to_numpy()
    cols = np.empty(len(loc), dtype=np.int64)
    rows = np.empty(len(loc), dtype=np.int64)
    for i, s in enumerate(loc):
        m = _CELL.match(str(s).strip())
        if m is None:
            raise DataError(
                f"{path} line {i + 2} column 'location': expected a cell label like 'K04', "
                f"got {s!r}"
            )
        cols[i] = ord(m.group(1)) - ord("A") + 1
        rows[i] = int(m.group(2))
    date_text = pd.Series(raw["date"].to_numpy()).str.strip()
    date = pd.to_datetime(date_text, format="%m-%d-%Y %H:%M:%S", errors="coerce")
    no_sec = date.isna().to_numpy()
    if no_sec.any():  # some rows were re-saved without seconds: "10-04-2016 10:58"
        date[no_sec] = pd.to_datetime(date_text[no_sec], format="%m-%d-%Y %H:%M", errors="coerce")
    bad = np.flatnonzero(date.isna().to_numpy())
    if bad.size:
        i = int(bad[0])
        raise DataError(
            f"{path} line {i + 2} column 'date': expected 'month-day-year H:MM[:SS]', got "
            f"{raw['date'].iloc[i]!r}"
        )
    rssi = raw[list(UCI_BLE_BEACONS)].to_numpy()
    bad_r = (rssi > 0.0) | (rssi < -200.0)
    if bad_r.any():
        i, j = (int(k[0]) for k in np.nonzero(bad_r))
        raise DataError(
            f"{path} line {i + 2} column {UCI_BLE_BEACONS[j]!r}: RSSI {rssi[i, j]!r} dBm "
            "outside [-200, 0]"
        )
    rssi = np.where(rssi <= _BLE_NOT_HEARD, np.nan, rssi)
    df = pd.DataFrame(
        {
            "scan": np.arange(len(raw), dtype=np.int64),
            "location": np.asarray([str(s).strip() for s in loc], dtype=object),
            "cell_col": cols,
            "cell_row": rows,
            "time": date.to_numpy(dtype="datetime64[ns]"),
        }
    )
    df = pd.concat([df, pd.DataFrame(rssi, columns=list(UCI_BLE_BEACONS))], axis=1)
    df.attrs["rssi_columns"] = list(UCI_BLE_BEACONS)
    df.attrs["source"] = str(path)
    df.attrs["dates_without_seconds"] = int(no_sec.sum())
    return df


def fingerprints_long(df: pd.DataFrame, id_name: str = "beacon_id") -> pd.DataFrame:
    """Wide fingerprint table -> one row per (scan, heard transmitter).

    Parameters
    ----------
    df : pandas.DataFrame
        Output of :func:`load_uji_wifi` or :func:`load_uci_ble` (``attrs["rssi_columns"]``).
    id_name : str
        Name of the transmitter column in the result.

    Returns
    -------
    pandas.DataFrame
        The non-RSSI columns, ``id_name`` (str) and ``rssi_dbm`` (dBm); not-detected cells are
        omitted. Sorted by ``scan`` then transmitter.
    """
    rssi_cols = list(df.attrs.get("rssi_columns", ()))
    if not rssi_cols:
        raise ConfigError("df: expected a fingerprint table with attrs['rssi_columns']")
    keys = [c for c in df.columns if c not in rssi_cols]
    long = df.melt(id_vars=keys, value_vars=rssi_cols, var_name=id_name, value_name="rssi_dbm")
    long = long[long["rssi_dbm"].notna()]
    order = {c: i for i, c in enumerate(rssi_cols)}
    long = long.assign(_o=long[id_name].map(order)).sort_values(["scan", "_o"], kind="stable")
    return long.drop(columns="_o").reset_index(drop=True)


def _as_int(v: np.ndarray, path: os.PathLike[str], col: str) -> np.ndarray:
    bad = np.flatnonzero(v != np.round(v))
    if bad.size:
        i = int(bad[0])
        raise DataError(f"{path} line {i + 2} column {col!r}: expected an integer, got {v[i]!r}")
    return v.astype(np.int64)
