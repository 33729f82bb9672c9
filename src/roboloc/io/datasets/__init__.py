"""Recorded datasets: a registry, folder lookup and loaders into roboloc's formats.

Each dataset lives in its own folder under a datasets root (``../shared/datasets`` beside the
repository by default; the files are never copied into the repository). :data:`DATASETS` maps a
short name to a :class:`DatasetInfo` (folder, sensors, ground truth, licence, upstream source
and the loader); :func:`find_dataset` locates the folder and :func:`load_dataset` calls the
loader. Time series (TU Chemnitz labyrinth, UTIL flight, LIAS) become a
:class:`~roboloc.io.log.Log` in the documented log format (t in seconds on one clock, SI units);
calibration tables (UTIL static) and fingerprint sets (UJIIndoorLoc, UCI BLE) become tidy
DataFrames. ``docs/datasets.md`` lists the conventions applied and the reference figures the
tests reproduce.

Root lookup order (first match wins): the ``root`` argument; else the environment variable
``ROBOLOC_DATASETS``; else ``shared/datasets`` beside the source checkout holding this package,
then ``../shared/datasets``, ``./shared/datasets`` and ``./datasets`` (the default target of
``roboloc datasets fetch``) relative to the working directory.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from roboloc.errors import DataError
from roboloc.io.datasets._common import (
    ENV_VAR,
    STANDARD_GRAVITY,
    DatasetInfo,
    candidate_roots,
    locate_folder,
)
from roboloc.io.datasets.fingerprints import (
    UCI_BLE_FOLDER,
    UJI_FOLDER,
    fingerprints_long,
    load_uci_ble,
    load_uji_wifi,
)
from roboloc.io.datasets.lias import (
    LIAS_ANCHORS,
    LIAS_FOLDER,
    LIAS_SESSIONS,
    LIAS_TAGS,
    lias_tag_world,
    load_lias,
    load_lias_calibration,
)
from roboloc.io.datasets.tuc import TUC_FOLDER, load_tuc_labyrinth
from roboloc.io.datasets.util_flight import (
    UTIL_FLIGHT_FOLDER,
    UTIL_TAG_LEVER_ARM,
    load_util_flight,
    quaternion_yaw,
)
from roboloc.io.datasets.util_static import (
    UTIL_STATIC_FOLDER,
    load_util_static,
    load_util_static_features,
    load_util_static_tests,
    read_util_pose,
)

__all__ = [
    "DATASETS",
    "ENV_VAR",
    "LIAS_ANCHORS",
    "LIAS_SESSIONS",
    "LIAS_TAGS",
    "STANDARD_GRAVITY",
    "UTIL_TAG_LEVER_ARM",
    "DatasetInfo",
    "candidate_roots",
    "find_dataset",
    "fingerprints_long",
    "lias_tag_world",
    "load_dataset",
    "load_lias",
    "load_lias_calibration",
    "load_tuc_labyrinth",
    "load_uci_ble",
    "load_uji_wifi",
    "load_util_flight",
    "load_util_static",
    "load_util_static_features",
    "load_util_static_tests",
    "quaternion_yaw",
    "read_util_pose",
]

DATASETS: dict[str, DatasetInfo] = {
    "tuc_labyrinth": DatasetInfo(
        name="tuc_labyrinth",
        folder=TUC_FOLDER,
        title="TU Chemnitz labyrinth: UWB ranges to 4 anchors + differential-drive wheel "
        "odometry, 15.5 min, 2-D",
        sensors=("uwb_range", "odometry", "wheels"),
        ground_truth="2-D position at every epoch (7.8 Hz), external tracking system; no heading",
        licence="CC BY-SA 4.0",
        source_repository="github.com/TUC-ProAut/libRSF",
        source_commit="472342e3f3383eb3728292257cd1a33e08b07d28",
        loader=load_tuc_labyrinth,
    ),
    "util_flight_const3": DatasetInfo(
        name="util_flight_const3",
        folder=UTIL_FLIGHT_FOLDER,
        title="UTIL flight const3-tdoa2-obs-log1: Crazyflie, UWB TDOA2 to 8 anchors, IMU "
        "1 kHz, barometer, obstacles",
        sensors=("uwb_tdoa", "imu", "baro", "tof (not converted)", "flow (not converted)"),
        ground_truth="Vicon pose at 200 Hz streamed to the drone, same on-board clock",
        licence="not stated (no LICENSE file); cite Zhao et al., UTIL, IJRR 2024",
        source_repository="github.com/utiasDSL/util-uwb-dataset",
        source_commit="1a0ab4be9669335222519abf9ce5fe2f344eee07",
        loader=load_util_flight,
    ),
    "util_static_tdoa": DatasetInfo(
        name="util_static_tdoa",
        folder=UTIL_STATIC_FOLDER,
        title="UTIL static identification tests: UWB TDOA, 2 anchors + tag, LOS distance / "
        "angle sweeps and NLOS materials (24 of 98 tests)",
        sensors=("uwb_tdoa", "snr", "power difference"),
        ground_truth="Vicon positions of the anchors and the tag (static, averaged)",
        licence="not stated (no LICENSE file); cite Zhao et al., UTIL, IJRR 2024",
        source_repository="github.com/utiasDSL/util-uwb-dataset",
        source_commit="1a0ab4be9669335222519abf9ce5fe2f344eee07",
        loader=load_util_static,
        returns="DataFrame",
    ),
    "lias_planar": DatasetInfo(
        name="lias_planar",
        folder=LIAS_FOLDER,
        title="LIAS-CUHKSZ planar UWB: two-way ranging, 8 anchors x 3 tags on a trolley, "
        "static and moving",
        sensors=("uwb_range",),
        ground_truth="motion capture (dynamic, ~120 Hz); surveyed pose (static)",
        licence="MIT",
        source_repository="github.com/LIAS-CUHKSZ/Efficient-Pose-Estimation-via-UWB-measurements",
        source_commit="cabd39232cb855d3c1160ed16692034f4d41a092",
        loader=load_lias,
    ),
    "ujiindoorloc_b0f1": DatasetInfo(
        name="ujiindoorloc_b0f1",
        folder=UJI_FOLDER,
        title="UJIIndoorLoc WiFi RSSI fingerprints, building 0 floor 1 (1,356 train + 208 "
        "validation scans, 167 APs)",
        sensors=("rssi",),
        ground_truth="surveyed reference point (projected metres), floor, space id",
        licence="CC BY 4.0",
        source_repository="github.com/QiNian2684/Transformer-SVR_TestCode",
        source_commit="c122c2f6580f4f75c9d570c723d8effc0cf35ec3",
        loader=load_uji_wifi,
        returns="DataFrame",
    ),
    "uci_ble": DatasetInfo(
        name="uci_ble",
        folder=UCI_BLE_FOLDER,
        title="UCI BLE RSSI (iBeacon): 13 beacons, 1,420 labelled scans, 105 grid cells",
        sensors=("rssi",),
        ground_truth="grid-cell label (cells, not metres)",
        licence="CC BY 4.0",
        source_repository="github.com/MDAyesha/BLE-RSSI-Dataset",
        source_commit="522415efff432fadddb358b4c1e7de1aea86b8f5",
        loader=load_uci_ble,
        returns="DataFrame",
    ),
}
"""Registry of the recorded datasets by short name."""


def _info(name: str) -> DatasetInfo:
    if name in DATASETS:
        return DATASETS[name]
    for info in DATASETS.values():
        if name == info.folder:
            return info
    raise DataError(
        f"dataset {name!r}: unknown; known names {sorted(DATASETS)} "
        f"(or folders {sorted(i.folder for i in DATASETS.values())})"
    )


def find_dataset(name: str, root: str | os.PathLike[str] | None = None) -> Path:
    """Locate the folder of dataset ``name``.

    Parameters
    ----------
    name : str
        A key of :data:`DATASETS` or a dataset folder name.
    root : path, optional
        The folder holding the dataset folders (or the dataset folder itself). When omitted:
        ``$ROBOLOC_DATASETS`` if set, else ``shared/datasets`` beside the source checkout,
        then ``../shared/datasets`` and ``./shared/datasets`` relative to the working
        directory.

    Returns
    -------
    Path
        The dataset folder.

    Raises
    ------
    DataError
        Unknown name, or the folder is absent; the message lists every path searched.
    """
    return locate_folder(_info(name).folder, root)


def load_dataset(name: str, root: str | os.PathLike[str] | None = None, **kwargs: Any) -> Any:
    """Call the loader of dataset ``name`` (``kwargs`` are passed on, e.g. ``session=``)."""
    return _info(name).loader(root=root, **kwargs)
