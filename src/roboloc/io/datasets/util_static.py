"""Loader of the UTIL static (identification) tests: UWB TDOA samples with Vicon geometry.

Each test folder holds ``<name>_data.csv`` (TDOA, SNR and power columns, NaN-padded, **not
row-aligned** across the two log streams, no time stamps) and ``<name>_pose.txt`` (Vicon
positions of the two anchors and the tag). This is calibration input, not a trajectory, so
:func:`load_util_static` returns a tidy table (one row per TDOA sample, with the Vicon reference
and the test's distance / angle / NLOS labels) rather than a log.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from roboloc.errors import DataError
from roboloc.io.datasets._common import locate_folder, read_numeric_csv

__all__ = [
    "UTIL_STATIC_COLUMNS",
    "UTIL_STATIC_FOLDER",
    "load_util_static",
    "load_util_static_features",
    "load_util_static_tests",
    "read_util_pose",
]

UTIL_STATIC_FOLDER = "util_static_tdoa"
"""Folder name of the dataset."""

UTIL_STATIC_COLUMNS = (
    "tdoa12",
    "tdoa21",
    "snr_an1",
    "power_dif_an1",
    "snr_an2",
    "power_dif_an2",
    "an1_rx_snr",
    "an1_rx_powerdif",
    "an1_tof",
    "an2_rx_snr",
    "an2_rx_powerdif",
    "an2_tof",
)
"""Header of every ``<name>_data.csv``."""

_POSE_LEN = {"an1_p": 3, "an2_p": 3, "tag_p": 3, "an1_quat": 4, "an2_quat": 4, "tag_quat": 4}


def read_util_pose(path: Path) -> dict[str, np.ndarray]:
    """Parse a ``<name>_pose.txt``: ``key,v1,v2,...`` per line.

    Returns
    -------
    dict of str to ndarray
        ``an1_p``, ``an2_p``, ``tag_p`` (3,) in m; ``*_quat`` (4,) x, y, z, w; optional
        ``obs_m1`` ... ``obs_m4`` (3,) obstacle markers (m).

    Raises
    ------
    DataError
        Missing file, a malformed line, a missing key (file and line named).
    """
    if not path.is_file():
        raise DataError(f"{path}: file not found")
    out: dict[str, np.ndarray] = {}
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        if not line.strip():
            continue
        key, *vals = (s.strip() for s in line.split(","))
        want = _POSE_LEN.get(key, 3 if key.startswith("obs_m") else None)
        if want is None:
            raise DataError(f"{path} line {n}: unknown key {key!r}; expected {sorted(_POSE_LEN)}")
        if len(vals) != want:
            raise DataError(f"{path} line {n}: {key} needs {want} numbers, got {len(vals)}")
        try:
            arr = np.asarray([float(v) for v in vals])
        except ValueError:
            raise DataError(f"{path} line {n}: {key}: expected numbers, got {vals}") from None
        if not np.all(np.isfinite(arr)):
            raise DataError(f"{path} line {n}: {key}: non-finite value in {vals}")
        if key in out:
            raise DataError(f"{path} line {n}: key {key!r} appears twice")
        out[key] = arr
    missing = [k for k in ("an1_p", "an2_p", "tag_p") if k not in out]
    if missing:
        raise DataError(f"{path}: missing key(s) {missing}")
    return out


def _test_dirs(folder: Path) -> list[Path]:
    return sorted({p.parent for p in folder.rglob("*_data.csv")})


def _labels(rel: str) -> dict[str, str]:
    parts = rel.split("/")
    condition = parts[0]
    setup = parts[1] if len(parts) > 1 else ""
    material = parts[2] if condition == "nlos" and setup in ("anTag", "anAn") else ""
    return {
        "test": rel,
        "condition": condition,
        "setup": setup,
        "material": material,
        "run": parts[-1],
    }


def _geometry(pose: dict[str, np.ndarray]) -> dict[str, float]:
    a1, a2, tag = pose["an1_p"], pose["an2_p"], pose["tag_p"]
    d1 = float(np.linalg.norm(a1 - tag))
    d2 = float(np.linalg.norm(a2 - tag))
    cosang = float(np.dot(a1 - tag, a2 - tag) / (d1 * d2))
    return {
        "d_an1_tag_m": d1,
        "d_an2_tag_m": d2,
        "d_an1_an2_m": float(np.linalg.norm(a1 - a2)),
        "angle_deg": float(np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0)))),
        "tdoa12_ref_m": d2 - d1,
    }


def _files(test_dir: Path) -> tuple[Path, Path]:
    data = sorted(test_dir.glob("*_data.csv"))
    if len(data) != 1:
        raise DataError(f"{test_dir}: expected one *_data.csv, found {[p.name for p in data]}")
    pose = data[0].with_name(data[0].name[: -len("_data.csv")] + "_pose.txt")
    return data[0], pose


def _selected(folder: Path, tests: Sequence[str] | None) -> list[Path]:
    dirs = _test_dirs(folder)
    if not dirs:
        raise DataError(f"{folder}: no test folders (*_data.csv) found")
    if tests is None:
        return dirs
    by_name = {d.relative_to(folder).as_posix(): d for d in dirs}
    unknown = [t for t in tests if t not in by_name]
    if unknown:
        raise DataError(f"tests: unknown test(s) {unknown}; available {sorted(by_name)}")
    return [by_name[t] for t in tests]


def load_util_static_tests(
    root: str | os.PathLike[str] | None = None, *, tests: Sequence[str] | None = None
) -> pd.DataFrame:
    """One row per static test: labels and Vicon geometry.

    Parameters
    ----------
    root : path, optional
        Folder holding the dataset folders.
    tests : sequence of str, optional
        Test folders relative to the dataset (``"los/distTest/distT1"`` ...); default all.

    Returns
    -------
    pandas.DataFrame
        ``test``, ``condition`` (``"los"`` / ``"nlos"``), ``setup`` (``"distTest"``,
        ``"angleTest"``, ``"los-data"``, ``"anTag"``: obstacle between an anchor and the tag,
        ``"anAn"``: between the anchors), ``material`` (``""`` for LOS), ``run``,
        ``an1_x/y/z``, ``an2_x/y/z``, ``tag_x/y/z`` (m), ``d_an1_tag_m``, ``d_an2_tag_m``,
        ``d_an1_an2_m`` (m), ``angle_deg`` (angle An1-tag-An2 at the tag, degrees),
        ``tdoa12_ref_m`` = d(An2, tag) - d(An1, tag) (m), ``n_obstacle_markers``.
    """
    folder = locate_folder(UTIL_STATIC_FOLDER, root)
    rows = []
    for d in _selected(folder, tests):
        _, pose_path = _files(d)
        pose = read_util_pose(pose_path)
        row: dict[str, object] = dict(_labels(d.relative_to(folder).as_posix()))
        for k in ("an1", "an2", "tag"):
            for j, ax in enumerate("xyz"):
                row[f"{k}_{ax}"] = float(pose[f"{k}_p"][j])
        row.update(_geometry(pose))
        row["n_obstacle_markers"] = sum(k.startswith("obs_m") for k in pose)
        rows.append(row)
    return pd.DataFrame(rows)


def load_util_static(
    root: str | os.PathLike[str] | None = None, *, tests: Sequence[str] | None = None
) -> pd.DataFrame:
    """TDOA calibration table of the static tests: one row per TDOA sample.

    Parameters
    ----------
    root : path, optional
        Folder holding the dataset folders.
    tests : sequence of str, optional
        Test folders relative to the dataset (``"los/distTest/distT1"`` ...); default all 24.

    Returns
    -------
    pandas.DataFrame
        Columns: the labels and geometry of :func:`load_util_static_tests` (``test``,
        ``condition``, ``setup``, ``material``, ``run``, ``d_an1_tag_m``, ``d_an2_tag_m``,
        ``d_an1_an2_m``, ``angle_deg``), then

        * ``pair``: ``"12"`` (column ``tdoa12`` = d(An2, tag) - d(An1, tag)) or ``"21"``
          (``tdoa21``, the reverse pair);
        * ``row``: 0-based data row in the CSV (file line ``row + 2``);
        * ``tdoa_m``: measured TDOA (m), as logged;
        * ``tdoa_ref_m``: the Vicon value of the same pair, +(d2 - d1) for ``"12"`` and
          -(d2 - d1) for ``"21"`` (m);
        * ``err_m`` = ``tdoa_m - tdoa_ref_m`` (m), upstream's err12 / err21;
        * ``snr_an1``, ``snr_an2``: SNR (linear) of the same row (these four columns of the
          first log stream line up; NaN where absent).

        NaN padding is dropped per column (as upstream ``deleteNAN``); gross outliers are kept.

    Raises
    ------
    DataError
        Missing folder or file, a wrong header, a non-numeric cell, a malformed pose file
        (file and line named), an unknown test name.
    """
    folder = locate_folder(UTIL_STATIC_FOLDER, root)
    frames = []
    for d in _selected(folder, tests):
        data_path, pose_path = _files(d)
        geo = _geometry(read_util_pose(pose_path))
        df = read_numeric_csv(data_path, list(UTIL_STATIC_COLUMNS), allow_missing=True)
        labels = _labels(d.relative_to(folder).as_posix())
        for pair, col, sign in (("12", "tdoa12", 1.0), ("21", "tdoa21", -1.0)):
            v = df[col].to_numpy()
            rows = np.flatnonzero(~np.isnan(v))
            ref = sign * geo["tdoa12_ref_m"]
            part = pd.DataFrame(
                {
                    **{k: np.asarray([s] * rows.size, dtype=object) for k, s in labels.items()},
                    "d_an1_tag_m": geo["d_an1_tag_m"],
                    "d_an2_tag_m": geo["d_an2_tag_m"],
                    "d_an1_an2_m": geo["d_an1_an2_m"],
                    "angle_deg": geo["angle_deg"],
                    "pair": np.asarray([pair] * rows.size, dtype=object),
                    "row": rows.astype(np.int64),
                    "tdoa_m": v[rows],
                    "tdoa_ref_m": np.full(rows.size, ref),
                    "err_m": v[rows] - ref,
                    "snr_an1": df["snr_an1"].to_numpy()[rows],
                    "snr_an2": df["snr_an2"].to_numpy()[rows],
                }
            )
            frames.append(part)
    return pd.concat(frames, ignore_index=True)


def load_util_static_features(
    root: str | os.PathLike[str] | None = None, *, tests: Sequence[str] | None = None
) -> pd.DataFrame:
    """Every column of every static test as an independent sample set (long format).

    The data columns are not row-aligned across the two log streams, so each is returned on
    its own, NaN padding dropped: use this for SNR / power-difference NLOS features.

    Returns
    -------
    pandas.DataFrame
        ``test``, ``condition``, ``setup``, ``material``, ``run``, ``column`` (one of
        :data:`UTIL_STATIC_COLUMNS`), ``row`` (0-based data row), ``value`` (unit of the column:
        m for TDOA / ToF, linear SNR, dB for power differences).
    """
    folder = locate_folder(UTIL_STATIC_FOLDER, root)
    frames = []
    for d in _selected(folder, tests):
        data_path, _ = _files(d)
        df = read_numeric_csv(data_path, list(UTIL_STATIC_COLUMNS), allow_missing=True)
        labels = _labels(d.relative_to(folder).as_posix())
        for col in UTIL_STATIC_COLUMNS:
            v = df[col].to_numpy()
            rows = np.flatnonzero(~np.isnan(v))
            frames.append(
                pd.DataFrame(
                    {
                        **{k: np.asarray([s] * rows.size, dtype=object) for k, s in labels.items()},
                        "column": np.asarray([col] * rows.size, dtype=object),
                        "row": rows.astype(np.int64),
                        "value": v[rows],
                    }
                )
            )
    return pd.concat(frames, ignore_index=True)
