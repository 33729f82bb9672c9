"""Loader of the UTIL flight ``const3-tdoa2-obs-log1``: UWB TDOA2, IMU, barometer, Vicon truth.

The CSV files were decoded from the Crazyflie's SD-card log (UTIL dataset, Zhao et al., IJRR
2024, commit ``1a0ab4b``); every file's ``t_s`` is seconds since the first logged event on the
on-board clock. :func:`load_util_flight` converts them into a roboloc
:class:`~roboloc.io.log.Log` in SI units (accelerometer g -> m/s^2, gyro deg/s -> rad/s).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

import numpy as np
import pandas as pd

from roboloc.errors import ConfigError, DataError
from roboloc.io.datasets._common import (
    STANDARD_GRAVITY,
    check_increasing,
    ids,
    locate_folder,
    log_meta,
    read_numeric_csv,
)
from roboloc.io.log import Log

__all__ = [
    "UTIL_FLIGHT_FOLDER",
    "UTIL_TAG_LEVER_ARM",
    "load_util_flight",
    "quaternion_yaw",
]

UTIL_FLIGHT_FOLDER = "util_flight_const3_tdoa2_obstacles"
"""Folder name of the dataset."""

UTIL_TAG_LEVER_ARM = (-0.01245, 0.00127, 0.0908)
"""UWB antenna position in the body frame (m), t_uv of upstream ``visual_tdoa2_csv.py``."""

_IMU_PAIR_TOL = 5e-4  # s; accel / gyro rows of one IMU sample are < 0.2 ms apart at 1 kHz


def quaternion_yaw(qx: np.ndarray, qy: np.ndarray, qz: np.ndarray, qw: np.ndarray) -> np.ndarray:
    """Yaw (rad, ZYX Euler, in [-pi, pi]) of body->world quaternions (normalised), shape (T,).

    yaw = atan2(R[1, 0], R[0, 0]) with R the rotation matrix of q / |q|.
    """
    n2 = qx * qx + qy * qy + qz * qz + qw * qw
    return np.arctan2(2.0 * (qw * qz + qx * qy) / n2, 1.0 - 2.0 * (qy * qy + qz * qz) / n2)


def _read(folder: Path, name: str, columns: list[str]) -> pd.DataFrame:
    path = folder / name
    df = read_numeric_csv(path, columns)
    if "t_s" in df.columns:
        check_increasing(df["t_s"].to_numpy(), path, 2, name)
    return df


def load_util_flight(
    root: str | os.PathLike[str] | None = None,
    *,
    truth_point: Literal["antenna", "body"] = "antenna",
) -> Log:
    """Load the UTIL flight (constellation 3, TDOA2, obstacles; ~68 s) as a roboloc log.

    Parameters
    ----------
    root : path, optional
        Folder holding the dataset folders (default lookup: ``$ROBOLOC_DATASETS``, then
        ``shared/datasets`` beside the repository / working directory).
    truth_point : {"antenna", "body"}
        Which point ``truth`` follows: the UWB antenna (the README's derived ``tag_*_m``
        columns, p + R(q) t_uv with t_uv = :data:`UTIL_TAG_LEVER_ARM`; the point the TDOA
        measures, default) or the Vicon body origin ``x_m, y_m, z_m``.

    Returns
    -------
    Log
        All tables on the on-board clock (``t`` = the files' ``t_s``, seconds since the first
        logged event):

        * ``anchors``: ids ``"0"`` ... ``"7"``, ``x, y, z`` (m, Vicon frame), ``kind = "uwb"``.
        * ``uwb_tdoa``: ``anchor_a = idA``, ``anchor_b = idB``, ``tdoa_m`` (m) unchanged: the
          file's convention tdoa = |p - b| - |p - a| is roboloc's. All 29,349 rows, including the
          3 with a stray pair ((4, 6), (7, 1)).
        * ``imu``: 68,483 samples; ``ax, ay, az`` = acc [g] x 9.80665 (m/s^2, specific force,
          body frame), ``gx, gy, gz`` = gyro [deg/s] x pi / 180 (rad/s). Accelerometer row k and
          gyro row k are one IMU sample (stamps differ by < 0.2 ms); ``t`` is the mean of the
          two stamps.
        * ``baro``: ``height_m`` = barometric altitude above sea level (m), as logged.
        * ``truth``: ``t``, ``x``, ``y``, ``z`` (m) of ``truth_point``, ``yaw`` (rad) of the
          Vicon attitude (200 Hz; ~8 % of rows repeat the previous pose, kept as logged).

        The ToF ranger (``tof.csv``) and optical flow (``flow.csv``) have no roboloc table and
        are not converted (``meta["not_converted"]``).

    Raises
    ------
    ConfigError
        Unknown ``truth_point``.
    DataError
        Missing folder or file, wrong header, non-numeric cell (file and line named), an anchor
        id in ``tdoa.csv`` not in ``anchors.csv``, accelerometer and gyro files that do not
        pair row by row.
    TimeOrderError
        A file whose ``t_s`` decreases.
    """
    if truth_point not in ("antenna", "body"):
        raise ConfigError(f"truth_point: expected 'antenna' or 'body', got {truth_point!r}")
    folder = locate_folder(UTIL_FLIGHT_FOLDER, root)
    anc = _read(folder, "anchors.csv", ["anchor_id", "x_m", "y_m", "z_m", "qx", "qy", "qz", "qw"])
    td = _read(folder, "tdoa.csv", ["t_s", "idA", "idB", "tdoa_m"])
    anchor_ids = ids(anc["anchor_id"].to_numpy())
    known = set(anchor_ids.tolist())
    for col in ("idA", "idB"):
        col_ids = ids(td[col].to_numpy())
        unknown = np.flatnonzero([a not in known for a in col_ids])
        if unknown.size:
            i = int(unknown[0])
            raise DataError(
                f"{folder / 'tdoa.csv'} line {i + 2} column {col!r}: anchor {col_ids[i]!r} is not "
                f"in anchors.csv ({sorted(known)})"
            )
    acc = _read(folder, "accel.csv", ["t_s", "acc_x_g", "acc_y_g", "acc_z_g"])
    gyr = _read(folder, "gyro.csv", ["t_s", "gyro_x_dps", "gyro_y_dps", "gyro_z_dps"])
    pose = _read(
        folder,
        "pose_vicon.csv",
        ["t_s", "x_m", "y_m", "z_m", "qx", "qy", "qz", "qw", "tag_x_m", "tag_y_m", "tag_z_m"],
    )
    baro = _read(folder, "baro.csv", ["t_s", "asl_m"])
    anchors = pd.DataFrame(
        {
            "anchor_id": anchor_ids,
            "x": anc["x_m"].to_numpy(),
            "y": anc["y_m"].to_numpy(),
            "z": anc["z_m"].to_numpy(),
            "kind": np.asarray(["uwb"] * len(anc), dtype=object),
        }
    )
    tdoa = pd.DataFrame(
        {
            "t": td["t_s"].to_numpy(),
            "anchor_a": ids(td["idA"].to_numpy()),
            "anchor_b": ids(td["idB"].to_numpy()),
            "tdoa_m": td["tdoa_m"].to_numpy(),
        }
    )

    if len(acc) != len(gyr):
        raise DataError(
            f"{folder / 'accel.csv'}: {len(acc)} rows but gyro.csv has {len(gyr)}; the loader "
            "pairs accelerometer and gyro samples row by row"
        )
    ta, tg = acc["t_s"].to_numpy(), gyr["t_s"].to_numpy()
    gap = np.abs(ta - tg)
    if gap.size and gap.max() > _IMU_PAIR_TOL:
        i = int(np.argmax(gap))
        raise DataError(
            f"{folder / 'accel.csv'} line {i + 2}: t_s={ta[i]!r} s but gyro.csv line {i + 2} has "
            f"t_s={tg[i]!r} s; rows of one IMU sample must be within {_IMU_PAIR_TOL} s"
        )
    t_imu = 0.5 * (ta + tg)
    deg = np.pi / 180.0
    imu = pd.DataFrame(
        {
            "t": t_imu,
            "ax": acc["acc_x_g"].to_numpy() * STANDARD_GRAVITY,
            "ay": acc["acc_y_g"].to_numpy() * STANDARD_GRAVITY,
            "az": acc["acc_z_g"].to_numpy() * STANDARD_GRAVITY,
            "gx": gyr["gyro_x_dps"].to_numpy() * deg,
            "gy": gyr["gyro_y_dps"].to_numpy() * deg,
            "gz": gyr["gyro_z_dps"].to_numpy() * deg,
        }
    )
    cols = ("tag_x_m", "tag_y_m", "tag_z_m") if truth_point == "antenna" else ("x_m", "y_m", "z_m")
    truth = pd.DataFrame(
        {
            "t": pose["t_s"].to_numpy(),
            "x": pose[cols[0]].to_numpy(),
            "y": pose[cols[1]].to_numpy(),
            "z": pose[cols[2]].to_numpy(),
            "yaw": quaternion_yaw(
                pose["qx"].to_numpy(),
                pose["qy"].to_numpy(),
                pose["qz"].to_numpy(),
                pose["qw"].to_numpy(),
            ),
        }
    )
    baro_t = pd.DataFrame({"t": baro["t_s"].to_numpy(), "height_m": baro["asl_m"].to_numpy()})

    meta = log_meta(
        "util_flight_const3",
        {
            "dims": 3,
            "source": {
                "repository": "github.com/utiasDSL/util-uwb-dataset",
                "commit": "1a0ab4be9669335222519abf9ce5fe2f344eee07",
                "file": "dataset/flight-dataset/binary-data/const3/const3-tdoa2-obs-log1",
                "licence": "not stated (no LICENSE file); cite Zhao et al., UTIL, IJRR 2024",
            },
            "time_base": "on-board clock, seconds since the first logged event (t_s)",
            "truth_point": truth_point,
            "tag_lever_arm": list(UTIL_TAG_LEVER_ARM),
            "tdoa_convention": "tdoa_m = |p - anchor_b| - |p - anchor_a| (anchor_a = idA, "
            "anchor_b = idB)",
            "imu_conversion": f"acc [g] x {STANDARD_GRAVITY} m/s^2; gyro [deg/s] x pi/180",
            "imu_pairing": "accel row k + gyro row k; t = mean of the two stamps",
            "imu_pair_max_gap": float(gap.max()) if gap.size else 0.0,
            "baro_datum": "above sea level (asl_m as logged)",
            "not_converted": ["tof.csv", "flow.csv"],
        },
    )
    return Log(
        meta=meta,
        anchors=anchors,
        truth=truth,
        tables={"baro": baro_t, "imu": imu, "uwb_tdoa": tdoa},
    )
