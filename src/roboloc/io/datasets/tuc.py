"""Loader of the TU Chemnitz "Labyrinth" run: UWB ranges, wheel odometry and 2-D ground truth.

The single text file ``Data_Indoor_UWB.txt`` (libRSF "Indoor UWB", commit ``472342e``) holds one
measurement per line, tagged ``range2``, ``odom2diff`` or ``gt2``. :func:`load_tuc_labyrinth`
converts it into a roboloc :class:`~roboloc.io.log.Log` following the dataset README's wheel
model: the file's "wheel_base" b is half the track and the yaw rate is
omega = (c4 - c3) / (2 b) with c3, c4 the columns labelled "v_right", "v_left".
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pandas as pd

from roboloc.errors import DataError, TimeOrderError
from roboloc.io.datasets._common import ids, locate_folder, log_meta
from roboloc.io.log import Log

__all__ = ["TUC_FILE", "TUC_FOLDER", "load_tuc_labyrinth"]

TUC_FOLDER = "tuc_labyrinth_uwb_wheel_odometry"
"""Folder name of the dataset."""

TUC_FILE = "Data_Indoor_UWB.txt"
"""The measurement file inside :data:`TUC_FOLDER`."""

# tag -> number of fields on the line (tag included)
_FIELDS = {"range2": 7, "odom2diff": 9, "gt2": 4}


def _parse(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Return, per tag, the float array of fields 1.. and the 1-based line numbers."""
    rows: dict[str, list[list[float]]] = {k: [] for k in _FIELDS}
    lines: dict[str, list[int]] = {k: [] for k in _FIELDS}
    with path.open(encoding="ascii", errors="replace") as fh:
        for n, line in enumerate(fh, start=1):
            parts = line.split()
            if not parts:
                continue
            tag = parts[0]
            if tag not in _FIELDS:
                raise DataError(
                    f"{path} line {n}: unknown measurement tag {tag!r}; expected one of "
                    f"{sorted(_FIELDS)}"
                )
            if len(parts) != _FIELDS[tag]:
                raise DataError(
                    f"{path} line {n}: {tag} lines have {_FIELDS[tag]} fields, got {len(parts)}"
                )
            try:
                vals = [float(s) for s in parts[1:]]
            except ValueError:
                bad_text = next(s for s in parts[1:] if not _is_float(s))
                raise DataError(
                    f"{path} line {n}: {tag}: expected a number, got {bad_text!r}"
                ) from None
            if not all(math.isfinite(v) for v in vals):
                raise DataError(f"{path} line {n}: {tag}: non-finite value in {parts[1:]}")
            rows[tag].append(vals)
            lines[tag].append(n)
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for tag, r in rows.items():
        if not r:
            raise DataError(f"{path}: no {tag} lines; expected range2, odom2diff and gt2 lines")
        arr = np.asarray(r, dtype=np.float64)
        ln = np.asarray(lines[tag])
        dt = np.diff(arr[:, 0])
        bad = np.flatnonzero(dt <= 0)
        if bad.size:
            i = int(bad[0]) + 1
            raise TimeOrderError(
                f"{path} line {ln[i]}: {tag} time {arr[i, 0]!r} s does not follow "
                f"{arr[i - 1, 0]!r} s (line {ln[i - 1]}); each measurement type must have "
                "strictly increasing time stamps"
            )
        out[tag] = (arr, ln)
    return out


def _is_float(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def load_tuc_labyrinth(root: str | os.PathLike[str] | None = None) -> Log:
    """Load the TU Chemnitz labyrinth run (15.5 min, 7,273 epochs at 7.8 Hz) as a roboloc log.

    Parameters
    ----------
    root : path, optional
        Folder holding the dataset folders (default lookup: ``$ROBOLOC_DATASETS``, then
        ``shared/datasets`` beside the repository / working directory).

    Returns
    -------
    Log
        * ``anchors``: ids ``"105"``, ``"107"``, ``"108"``, ``"109"``, ``x``, ``y`` (m) from the
          range lines, ``z = 0`` (the data are 2-D; heights not given), ``kind = "uwb"``.
        * ``truth``: ``t`` (s), ``x``, ``y`` (m); no heading in the data.
        * ``uwb_range``: ``t``, ``anchor_id``, ``range_m`` (one range per epoch, anchors cycle).
        * ``odometry``: ``t``, ``v = (c3 + c4) / 2`` (m/s), ``omega = (c4 - c3) / (2 b)``
          (rad/s), b = 0.0785 m the file's "wheel_base" (half the track).
        * ``wheels``: ``t``, ``v_left = c3``, ``v_right = c4`` (m/s): the upstream labels
          ("v_right", "v_left") swapped, so that with ``wheel_base = 2 b`` (``meta``)
          :class:`~roboloc.models.motion.DifferentialDrive` reproduces ``omega`` above.

        Each wheel-speed row stamped t_k drives the interval [t_k, t_k+1] (zero-order hold, as
        roboloc's run loop applies controls). ``meta`` records the wheel base, the placeholder
        standard deviations of the file and the source.

    Raises
    ------
    DataError
        Missing folder or file; a line with an unknown tag, a wrong number of fields or a
        non-number (file and line named); an anchor whose position changes between lines; a
        non-constant wheel base.
    TimeOrderError
        A measurement type whose time stamps do not strictly increase.
    """
    folder = locate_folder(TUC_FOLDER, root)
    path = folder / TUC_FILE
    if not path.is_file():
        raise DataError(f"{path}: file not found (dataset folder {folder})")
    parsed = _parse(path)
    R, r_lines = parsed["range2"]  # t, range, std, ax, ay, id
    O, o_lines = parsed["odom2diff"]  # t, vR, vL, vY, b, sR, sL, sY
    G, _ = parsed["gt2"]  # t, x, y

    anchor_ids = R[:, 5]
    if not np.all(anchor_ids == np.round(anchor_ids)):
        i = int(np.flatnonzero(anchor_ids != np.round(anchor_ids))[0])
        raise DataError(f"{path} line {r_lines[i]}: anchor id {anchor_ids[i]!r} is not an integer")
    pos: dict[int, tuple[float, float]] = {}
    for i, a in enumerate(anchor_ids.astype(np.int64).tolist()):
        p = (float(R[i, 3]), float(R[i, 4]))
        if pos.setdefault(a, p) != p:
            raise DataError(
                f"{path} line {r_lines[i]}: anchor {a} at {p}, but earlier lines put it at "
                f"{pos[a]}; an anchor position must be constant"
            )
    anchors = pd.DataFrame(
        {
            "anchor_id": ids(sorted(pos)),
            "x": [pos[a][0] for a in sorted(pos)],
            "y": [pos[a][1] for a in sorted(pos)],
            "z": np.zeros(len(pos)),
            "kind": np.asarray(["uwb"] * len(pos), dtype=object),
        }
    )

    b = O[:, 4]
    if not np.all(b == b[0]) or b[0] <= 0:
        i = int(np.flatnonzero(b != b[0])[0]) if not np.all(b == b[0]) else 0
        raise DataError(
            f"{path} line {o_lines[i]}: odom2diff wheel_base {b[i]!r} m; expected one positive "
            f"value for the whole run (first line has {b[0]!r})"
        )
    half_track = float(b[0])
    c3, c4 = O[:, 1], O[:, 2]
    odometry = pd.DataFrame(
        {"t": O[:, 0], "v": (c3 + c4) / 2.0, "omega": (c4 - c3) / (2.0 * half_track)}
    )
    wheels = pd.DataFrame({"t": O[:, 0], "v_left": c3, "v_right": c4})
    uwb = pd.DataFrame(
        {"t": R[:, 0], "anchor_id": ids(anchor_ids.astype(np.int64)), "range_m": R[:, 1]}
    )
    truth = pd.DataFrame({"t": G[:, 0], "x": G[:, 1], "y": G[:, 2]})

    meta = log_meta(
        "tuc_labyrinth",
        {
            "dims": 2,
            "source": {
                "repository": "github.com/TUC-ProAut/libRSF",
                "commit": "472342e3f3383eb3728292257cd1a33e08b07d28",
                "file": "datasets/Indoor UWB/Data_Indoor_UWB.txt",
                "licence": "CC BY-SA 4.0",
                "author": "Tim Pfeifer (TU Chemnitz)",
            },
            "time_base": "seconds on the robot's clock, as in the file (no offset applied)",
            "wheel_base": 2.0 * half_track,
            "half_track_file": half_track,
            "odometry_model": "v = (c3 + c4) / 2, omega = (c4 - c3) / (2 b), b = half_track_file",
            "wheels_columns": "v_left = c3 (labelled v_right upstream), v_right = c4 (labelled "
            "v_left upstream)",
            "control_hold": "the wheel speed stamped t_k drives [t_k, t_k+1] (zero-order hold)",
            "range_std_file": float(R[0, 2]),
            "wheel_std_file": float(O[0, 5]),
            "anchor_heights": "unknown; anchors.z = 0 and ranges are treated as 2-D",
        },
    )
    return Log(
        meta=meta,
        anchors=anchors,
        truth=truth,
        tables={"odometry": odometry, "uwb_range": uwb, "wheels": wheels},
    )
