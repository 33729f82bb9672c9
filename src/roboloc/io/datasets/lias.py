"""Loader of the LIAS-CUHKSZ planar UWB set: TWR ranges of 3 trolley tags to 8 anchors.

UWB files have no header: a wall-clock time ``YYYY-MM-DD H:MM:SS.mmm`` and 24 ranges ordered
``a0-t0, a0-t1, a0-t2, a1-t0, ...`` (column = 1 + 3 anchor + tag). The dynamic session has a
motion-capture file on the same wall clock; its rigid-body frame has z pointing down, so (as the
README prescribes) only its yaw is used to place the tags. :func:`load_lias` converts one
(session, tag) into a roboloc :class:`~roboloc.io.log.Log`.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pandas as pd

from roboloc.errors import ConfigError, DataError
from roboloc.io.datasets._common import (
    check_increasing,
    drop_repeated_t,
    ids,
    locate_folder,
    log_meta,
    read_numeric_csv,
)
from roboloc.io.log import Log

__all__ = [
    "LIAS_ANCHORS",
    "LIAS_FOLDER",
    "LIAS_SESSIONS",
    "LIAS_STATIC_POSES",
    "LIAS_STATIC_Z",
    "LIAS_TAGS",
    "lias_tag_world",
    "load_lias",
    "load_lias_calibration",
]

LIAS_FOLDER = "lias_planar_uwb_twr_mocap"
"""Folder name of the dataset."""

LIAS_ANCHORS: dict[str, tuple[float, float, float]] = {
    "a0": (-3.4203, 3.0053, 1.0442),
    "a1": (0.0016, 3.0110, 1.0446),
    "a2": (3.6056, 2.9795, 1.0463),
    "a3": (3.6011, -0.0008, 1.0422),
    "a4": (3.5674, -3.0087, 1.0443),
    "a5": (-0.0072, -2.9652, 1.0444),
    "a6": (-3.4673, -2.9587, 1.0445),
    "a7": (-3.4858, -0.0098, 1.0457),
}
"""Anchor positions (m, global frame) from the dataset README (upstream READMEs)."""

LIAS_TAGS: tuple[tuple[float, float, float], ...] = (
    (-0.0689, -0.1423, 0.0011),
    (-0.0750, 0.1402, 0.0016),
    (0.2034, 0.1451, -0.0008),
)
"""Tag positions t0, t1, t2 in the trolley frame (m), 2022-08-14/15."""

LIAS_SESSIONS: dict[str, tuple[str, str | None]] = {
    "dynamic_fast": (
        "Dynamic/UWB_dynamic_exp_fast.csv",
        "Dynamic/motion_capture_dynamic_exp_fast.csv",
    ),
    "static_8_14_pos1_deg_0": ("Static/8.14/UWB_static_exp_8_14_pos1_deg_0.csv", None),
    "static_8_14_pos5_deg_0": ("Static/8.14/UWB_static_exp_8_14_pos5_deg_0.csv", None),
}
"""Staged sessions: UWB file and motion-capture file (``None`` for static sessions)."""

LIAS_STATIC_POSES: dict[str, tuple[float, float, float]] = {
    "static_8_14_pos1_deg_0": (-1.9298, -1.2368, -0.019),
    "static_8_14_pos5_deg_0": (-0.0475, -0.0122, 0.233),
}
"""Trolley pose of the static sessions, (x m, y m, yaw deg), from the upstream table."""

LIAS_STATIC_Z = 0.964
"""Trolley centroid height (m) assumed for static sessions (the dynamic mocap's z; the README
gives no z for the static poses)."""

_TIME_FORMAT = "%Y-%m-%d %H:%M:%S.%f"
_REPO = "github.com/LIAS-CUHKSZ/Efficient-Pose-Estimation-via-UWB-measurements"


def lias_tag_world(
    x: np.ndarray, y: np.ndarray, z: np.ndarray, yaw: np.ndarray, tag: int
) -> np.ndarray:
    """World position of tag ``tag`` from the trolley pose, yaw-only rotation (README).

    Parameters
    ----------
    x, y, z : (T,) arrays
        Trolley centroid (m).
    yaw : (T,) array
        Trolley heading (rad), heading of the body x axis.
    tag : int
        0, 1 or 2.

    Returns
    -------
    (T, 3) array
        p + Rz(yaw) t_k for the x, y components, z + t_k,z (m).
    """
    tx, ty, tz = LIAS_TAGS[tag]
    c, s = np.cos(yaw), np.sin(yaw)
    return np.column_stack([x + c * tx - s * ty, y + s * tx + c * ty, z + tz])


def _parse_times(text: np.ndarray, path: Path, first_line: int) -> np.ndarray:
    """Wall-clock strings -> datetime64[ns]; DataError naming the first unparsable line."""
    times = pd.to_datetime(pd.Series(text), format=_TIME_FORMAT, errors="coerce")
    bad = times.isna().to_numpy()
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise DataError(
            f"{path} line {i + first_line} column 0: expected a time 'YYYY-MM-DD H:MM:SS.mmm', "
            f"got {text[i]!r}"
        )
    return times.to_numpy(dtype="datetime64[ns]")


def _seconds(t: np.ndarray, t0: np.datetime64) -> np.ndarray:
    return (t - t0).astype("timedelta64[ns]").astype(np.int64) / 1e9


def load_lias(
    session: str = "dynamic_fast",
    tag: int = 0,
    root: str | os.PathLike[str] | None = None,
) -> Log:
    """Load one tag of one LIAS session as a roboloc log.

    Parameters
    ----------
    session : str
        A key of :data:`LIAS_SESSIONS`: ``"dynamic_fast"`` (135 s, trolley pushed at ~0.5 m/s,
        motion-capture truth) or ``"static_8_14_pos1_deg_0"`` / ``"static_8_14_pos5_deg_0"``
        (~110 s, trolley still at a surveyed pose).
    tag : int
        Tag index 0, 1 or 2 (trolley-frame offsets :data:`LIAS_TAGS`).
    root : path, optional
        Folder holding the dataset folders (default lookup as :func:`find_dataset`).

    Returns
    -------
    Log
        ``t`` = seconds since the earliest stamp of the session's files (dynamic: min of the
        first UWB and first mocap stamp, as in the README; static: the first UWB stamp); the
        wall-clock origin is ``meta["t0"]``.

        * ``anchors``: ``"a0"`` ... ``"a7"`` at :data:`LIAS_ANCHORS`, ``kind = "uwb"``.
        * ``uwb_range``: ``t``, ``anchor_id``, ``range_m`` (m, 1 cm resolution) for this tag;
          empty cells are dropped.
        * ``truth``: ``t``, ``x``, ``y``, ``z`` (m) of **this tag** and ``yaw`` (rad) of the
          trolley. Dynamic: each mocap row, tag placed with the yaw-only rotation
          (:func:`lias_tag_world`; quaternion columns in file order qw, qx, qy, qz). Static: two
          rows (first and last UWB stamp) at the surveyed pose :data:`LIAS_STATIC_POSES`, centroid
          height :data:`LIAS_STATIC_Z`.

        Time stamps have 1 ms resolution and a few repeat; a row repeating the ``t`` of an
        earlier one (mocap), or the same (``t``, anchor) (UWB), is dropped (the first is kept)
        so the log is valid. The counts are ``meta["dropped_repeated_t"]``. The authors'
        calibration of this tag (bias_m, slope, sigma_m per anchor, model
        r = d + bias + slope d) is ``meta["calibration"]``.

    Raises
    ------
    ConfigError
        Unknown session or tag.
    DataError
        Missing folder or file, a malformed cell (file and line named).
    """
    if session not in LIAS_SESSIONS:
        raise ConfigError(f"session: expected one of {sorted(LIAS_SESSIONS)}, got {session!r}")
    if isinstance(tag, bool) or not isinstance(tag, int | np.integer) or not 0 <= tag <= 2:
        raise ConfigError(f"tag: expected 0, 1 or 2, got {tag!r}")
    tag = int(tag)
    folder = locate_folder(LIAS_FOLDER, root)
    uwb_name, mocap_name = LIAS_SESSIONS[session]
    upath = folder / uwb_name
    u = read_numeric_csv(upath, None, n_columns=25, allow_missing=True, text_columns=(0,))
    tu_abs = _parse_times(u[0].to_numpy(), upath, 1)
    check_increasing(tu_abs.astype(np.int64).astype(np.float64), upath, 1, "UWB")

    if mocap_name is not None:
        mpath = folder / mocap_name
        header = ["time", "x", "y", "z", "rotation", "Unnamed: 5", "Unnamed: 6", "Unnamed: 7"]
        m = read_numeric_csv(mpath, header, text_columns=("time",))
        tm_abs = _parse_times(m["time"].to_numpy(), mpath, 2)
        check_increasing(tm_abs.astype(np.int64).astype(np.float64), mpath, 2, "mocap")
        t0 = min(tu_abs[0], tm_abs[0])
        qw, qx, qy, qz = (m[c].to_numpy() for c in header[4:])
        # yaw = atan2(R[1, 0], R[0, 0]) of the (normalised) rotation matrix
        n2 = qw * qw + qx * qx + qy * qy + qz * qz
        r10 = 2.0 * (qx * qy + qw * qz) / n2
        r00 = 1.0 - 2.0 * (qy * qy + qz * qz) / n2
        yaw = np.arctan2(r10, r00)
        p = lias_tag_world(m["x"].to_numpy(), m["y"].to_numpy(), m["z"].to_numpy(), yaw, tag)
        truth = pd.DataFrame(
            {"t": _seconds(tm_abs, t0), "x": p[:, 0], "y": p[:, 1], "z": p[:, 2], "yaw": yaw}
        )
    else:
        t0 = tu_abs[0]
        x0, y0, yaw_deg = LIAS_STATIC_POSES[session]
        yaw_r = np.full(2, np.deg2rad(yaw_deg))
        p = lias_tag_world(np.full(2, x0), np.full(2, y0), np.full(2, LIAS_STATIC_Z), yaw_r, tag)
        t_end = _seconds(tu_abs[[0, -1]], t0)
        truth = pd.DataFrame({"t": t_end, "x": p[:, 0], "y": p[:, 1], "z": p[:, 2], "yaw": yaw_r})
    truth, n_truth = drop_repeated_t(truth)

    tu = _seconds(tu_abs, t0)
    names = list(LIAS_ANCHORS)
    cols = [1 + 3 * a + tag for a in range(len(names))]
    r = u[cols].to_numpy()  # (T, 8)
    t_rep = np.repeat(tu, len(names))
    a_rep = np.tile(np.asarray(names, dtype=object), len(tu))
    r_flat = r.reshape(-1)
    keep = ~np.isnan(r_flat)
    uwb = pd.DataFrame({"t": t_rep[keep], "anchor_id": a_rep[keep], "range_m": r_flat[keep]})
    uwb, n_uwb = drop_repeated_t(uwb, key=("anchor_id",))

    anchors = pd.DataFrame(
        {
            "anchor_id": ids(names),
            "x": [LIAS_ANCHORS[a][0] for a in names],
            "y": [LIAS_ANCHORS[a][1] for a in names],
            "z": [LIAS_ANCHORS[a][2] for a in names],
            "kind": np.asarray(["uwb"] * len(names), dtype=object),
        }
    )
    cal = load_lias_calibration(root)
    cal_tag = cal[cal["tag"] == tag]
    calibration = {
        f"a{int(row.anchor)}": {
            "bias_m": float(row.bias_m),
            "slope": float(row.slope),
            "sigma_m": float(row.sigma_m),
        }
        for row in cal_tag.itertuples()
    }
    meta = log_meta(
        "lias_planar",
        {
            "dims": 3,
            "session": session,
            "tag": tag,
            "tag_offset": list(LIAS_TAGS[tag]),
            "static": mocap_name is None,
            "t0": str(np.datetime_as_string(t0, unit="ms")),
            "time_base": "seconds since t0 (local wall clock of the recording PC)",
            "source": {
                "repository": _REPO,
                "commit": "cabd39232cb855d3c1160ed16692034f4d41a092",
                "file": "Planar_Dataset/" + uwb_name,
                "licence": "MIT",
            },
            "truth_model": "tag = centroid + Rz(yaw) tag_offset (yaw only; mocap z axis points "
            "down)"
            if mocap_name is not None
            else f"surveyed static pose, centroid z = {LIAS_STATIC_Z} m assumed",
            "dropped_repeated_t": {"truth": n_truth, "uwb_range": n_uwb},
            "empty_range_cells": int((~keep).sum()),
            "calibration": calibration,
        },
    )
    return Log(meta=meta, anchors=anchors, truth=truth, tables={"uwb_range": uwb})


def load_lias_calibration(root: str | os.PathLike[str] | None = None) -> pd.DataFrame:
    """The authors' per-link range model r = d + bias + slope d, sigma from static data.

    Parameters
    ----------
    root : path, optional
        Folder holding the dataset folders.

    Returns
    -------
    pandas.DataFrame
        24 rows, columns ``tag`` (int), ``anchor`` (int), ``bias_m`` (m), ``slope`` (-),
        ``sigma_m`` (m). Converted upstream from the authors' xlsx files (tag-major order).
    """
    folder = locate_folder(LIAS_FOLDER, root)
    path = folder / "calibration_authors_tag_anchor.csv"
    df = read_numeric_csv(path, ["tag", "anchor", "bias_m", "slope", "sigma_m"])
    for c in ("tag", "anchor"):
        v = df[c].to_numpy()
        bad = np.flatnonzero(v != np.round(v))
        if bad.size:
            raise DataError(f"{path} line {int(bad[0]) + 2} column {c!r}: expected an integer")
        df[c] = v.astype(np.int64)
    return df
