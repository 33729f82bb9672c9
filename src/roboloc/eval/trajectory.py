"""Trajectories for evaluation: TUM files, CSV files, roboloc estimates and roboloc logs as one
:class:`Trajectory` value.

``roboloc evaluate EST --truth REF`` accepts for EST and REF each of

- a **TUM** file (``t x y z qx qy qz qw`` per line, space separated, ``#`` comments; the
  format of the TUM RGB-D benchmark and of ``evo``); z = 0 on every line makes it 2-D;
- a **CSV** file with a header row: ``t`` (or ``time``, ``timestamp``), ``x``, ``y``, optionally
  ``z``, and optionally the heading as ``yaw`` (rad) or as a quaternion ``qx, qy, qz, qw``;
- a roboloc **estimate** folder (``roboloc run``: ``run.toml``), with its covariances, NIS
  traces, stored model and measurement stream;
- a roboloc **log** folder (``meta.toml``): its ``truth.csv``.

:func:`read_trajectory` tells them apart (:func:`detect_kind`) and reads them through one
registry of readers (:data:`READERS`); :func:`write_tum` writes a trajectory as TUM (the file
``evo_ape`` / ``evo_rpe`` read). Times are seconds, positions metres, angles radians.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from roboloc.errors import DataError, RobolocError, TimeOrderError
from roboloc.io.atomic import atomic_write_text

__all__ = [
    "CSV_COLUMNS",
    "READERS",
    "TRAJECTORY_KINDS",
    "Trajectory",
    "detect_kind",
    "quat_from_yaw",
    "read_trajectory",
    "rotations",
    "write_tum",
]

Array = NDArray[np.float64]

#: The kinds :func:`read_trajectory` knows.
TRAJECTORY_KINDS = ("tum", "csv", "estimate", "log")

#: Accepted CSV header names (case-insensitive) -> canonical column.
CSV_COLUMNS: dict[str, str] = {
    "t": "t",
    "time": "t",
    "timestamp": "t",
    "t_s": "t",
    "x": "x",
    "y": "y",
    "z": "z",
    "yaw": "yaw",
    "qx": "qx",
    "qy": "qy",
    "qz": "qz",
    "qw": "qw",
}


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Positions (and headings, covariances where known) over time.

    Attributes
    ----------
    t : (N,) s
        Strictly increasing times.
    position : (N, d) m
        d = 2 or 3.
    quat : (N, 4) or None
        Orientation as a unit quaternion (qx, qy, qz, qw), when the source has headings.
    cov : (N, d, d) m^2 or None
        Position covariance (a roboloc estimate).
    kind : one of :data:`TRAJECTORY_KINDS`
    source : str
        The path it was read from.
    estimate : Estimate or None
        The roboloc estimate it came from (kind ``"estimate"``).
    """

    t: Array
    position: Array
    quat: Array | None = None
    cov: Array | None = None
    kind: str = "tum"
    source: str = ""
    estimate: Any = field(default=None, repr=False)

    @property
    def dims(self) -> int:
        """Position dimension."""
        return int(self.position.shape[1])

    @property
    def has_heading(self) -> bool:
        """True when the trajectory carries orientations."""
        return self.quat is not None

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def shifted(self, dt: float) -> Trajectory:
        """The same trajectory with ``dt`` seconds added to every time."""
        return replace(self, t=self.t + float(dt))

    def in_dims(self, d: int) -> Trajectory:
        """The first ``d`` position coordinates (covariance block likewise)."""
        if d == self.dims:
            return self
        cov = None if self.cov is None else self.cov[:, :d, :d]
        return replace(self, position=self.position[:, :d], cov=cov)


def quat_from_yaw(yaw: NDArray[np.float64]) -> Array:
    """Quaternions (N, 4) ``(0, 0, sin(yaw/2), cos(yaw/2))`` of rotations about z by ``yaw``."""
    y = np.asarray(yaw, dtype=np.float64)
    q = np.zeros((y.shape[0], 4))
    q[:, 2] = np.sin(0.5 * y)
    q[:, 3] = np.cos(0.5 * y)
    return q


def rotations(quat: Array | None, n: int) -> Array:
    """Rotation matrices (N, 3, 3) of unit quaternions (qx, qy, qz, qw); identity for None.

    The quaternions are normalised first (TUM files are written with a few digits).
    """
    R = np.tile(np.eye(3), (n, 1, 1))
    if quat is None:
        return R
    q = np.asarray(quat, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - z * w)
    R[:, 0, 2] = 2 * (x * z + y * w)
    R[:, 1, 0] = 2 * (x * y + z * w)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - x * w)
    R[:, 2, 0] = 2 * (x * z - y * w)
    R[:, 2, 1] = 2 * (y * z + x * w)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R


# --------------------------------------------------------------------------------------------
# checks shared by the readers


def _checked(
    path: Path,
    t: Array,
    pos: Array,
    quat: Array | None,
    kind: str,
    *,
    lines: NDArray[np.int64] | int,
    word: str = "row",
    cov: Array | None = None,
    estimate: Any = None,
) -> Trajectory:
    """Validate finiteness, time order, quaternion norms. ``lines`` are the file's line
    numbers of the rows (or the number of the first row), named ``word`` in messages."""
    nums = np.arange(t.size) + lines if isinstance(lines, int) else np.asarray(lines)
    if t.size == 0:
        raise DataError(f"{path}: no trajectory rows")
    cols = [t[:, None], pos] + ([] if quat is None else [quat])
    bad = np.flatnonzero(~np.all(np.isfinite(np.hstack(cols)), axis=1))
    if bad.size:
        i = int(bad[0])
        raise DataError(f"{path} {word} {nums[i]}: a value is not finite")
    back = np.flatnonzero(np.diff(t) <= 0)
    if back.size:
        i = int(back[0]) + 1
        raise TimeOrderError(
            f"{path} {word} {nums[i]}: t={float(t[i])!r} s does not follow "
            f"t={float(t[i - 1])!r} s; "
            "times must be strictly increasing"
        )
    if quat is not None:
        nq = np.linalg.norm(quat, axis=1)
        zero = np.flatnonzero(nq < 1e-9)
        if zero.size:
            i = int(zero[0])
            raise DataError(f"{path} {word} {nums[i]}: quaternion (qx, qy, qz, qw) is zero")
    return Trajectory(t, pos, quat, cov, kind, str(path), estimate)


def _text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: cannot read the file ({exc.__class__.__name__}: {exc})") from None


# --------------------------------------------------------------------------------------------
# readers


def _read_tum(path: Path) -> Trajectory:
    rows: list[list[float]] = []
    lines: list[int] = []
    for i, line in enumerate(_text(path).splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.replace(",", " ").split()
        if len(parts) != 8:
            raise DataError(
                f"{path} line {i}: expected 8 values 't x y z qx qy qz qw' (TUM), got {len(parts)}"
            )
        try:
            rows.append([float(v) for v in parts])
        except ValueError:
            raise DataError(f"{path} line {i}: not a number in {s[:60]!r}") from None
        lines.append(i)
    if not rows:
        raise DataError(f"{path}: no trajectory rows (TUM: 't x y z qx qy qz qw' per line)")
    a = np.asarray(rows, dtype=np.float64)
    nums = np.asarray(lines, dtype=np.int64)
    # z = 0 on every line: a planar trajectory (what roboloc writes for a 2-D estimate), so a
    # 3-D reference is compared in x, y rather than charged its height
    pos = a[:, 1:3] if np.all(a[:, 3] == 0.0) else a[:, 1:4]
    return _checked(path, a[:, 0], pos, a[:, 4:8], "tum", lines=nums, word="line")


def _read_csv(path: Path) -> Trajectory:
    text = _text(path)
    reader = csv.reader(text.splitlines())
    try:
        header = next(reader)
    except StopIteration:
        raise DataError(f"{path}: empty CSV file (expected a header t, x, y[, z])") from None
    names: list[str] = []
    for raw in header:
        key = raw.strip().lower()
        if key not in CSV_COLUMNS:
            raise DataError(
                f"{path}: unknown column {raw.strip()!r}; a trajectory CSV has t (or time, "
                "timestamp), x, y and optionally z, yaw or qx, qy, qz, qw"
            )
        names.append(CSV_COLUMNS[key])
    dup = sorted({c for c in names if names.count(c) > 1})
    if dup:
        raise DataError(f"{path}: column {dup[0]!r} appears more than once in the header")
    missing = [c for c in ("t", "x", "y") if c not in names]
    if missing:
        raise DataError(f"{path}: missing column {missing[0]!r} (header: {', '.join(header)})")
    q = [c for c in ("qx", "qy", "qz", "qw") if c in names]
    if q and len(q) != 4:
        raise DataError(f"{path}: a quaternion needs all of qx, qy, qz, qw; got {', '.join(q)}")
    if q and "yaw" in names:
        raise DataError(f"{path}: give the heading either as yaw or as qx, qy, qz, qw, not both")
    data: list[list[float]] = []
    rows: list[int] = []
    for i, row in enumerate(reader, start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(names):
            raise DataError(f"{path} row {i}: {len(row)} values for {len(names)} columns")
        try:
            data.append([float(c) for c in row])
            rows.append(i)
        except ValueError:
            raise DataError(f"{path} row {i}: not a number in {','.join(row)[:60]!r}") from None
    if not data:
        raise DataError(f"{path}: no trajectory rows below the header")
    a = np.asarray(data, dtype=np.float64)
    col = {c: a[:, j] for j, c in enumerate(names)}
    pos = np.column_stack([col[c] for c in ("x", "y", "z") if c in col])
    quat = None
    if q:
        quat = np.column_stack([col[c] for c in ("qx", "qy", "qz", "qw")])
    elif "yaw" in col:
        quat = quat_from_yaw(col["yaw"])
    return _checked(path, col["t"], pos, quat, "csv", lines=np.asarray(rows, dtype=np.int64))


def _read_estimate(path: Path) -> Trajectory:
    from roboloc.io.estimate import read_estimate

    est = read_estimate(path)
    yaw = est.yaw
    quat = None if yaw is None else quat_from_yaw(yaw)
    return _checked(
        path,
        np.asarray(est.t, dtype=np.float64),
        est.position,
        quat,
        "estimate",
        lines=2,
        cov=est.position_cov,
        estimate=est,
    )


def _read_log(path: Path) -> Trajectory:
    from roboloc.io import read_log

    truth = read_log(path).truth
    if truth is None or len(truth) == 0:
        raise DataError(f"{path}: the log has no truth.csv rows; nothing to evaluate against")
    t = np.asarray(truth["t"], dtype=np.float64)
    pos = np.column_stack(
        [np.asarray(truth[c], dtype=np.float64) for c in ("x", "y", "z") if c in truth.columns]
    )
    quat = None
    if "yaw" in truth.columns:
        quat = quat_from_yaw(np.asarray(truth["yaw"], dtype=np.float64))
    return _checked(path / "truth.csv", t, pos, quat, "log", lines=2)


#: kind -> reader of a path into a :class:`Trajectory`.
READERS: dict[str, Callable[[Path], Trajectory]] = {
    "tum": _read_tum,
    "csv": _read_csv,
    "estimate": _read_estimate,
    "log": _read_log,
}


def detect_kind(path: str | os.PathLike[str]) -> str:
    """The kind of trajectory at ``path``.

    A folder with ``run.toml`` is a roboloc estimate, a folder with ``meta.toml`` a roboloc
    log; a file ending in ``.csv`` is a CSV; any other file is read as TUM.

    Raises
    ------
    DataError
        The path does not exist, or is a folder that is neither an estimate nor a log.
    """
    p = Path(path)
    if p.is_dir():
        if (p / "run.toml").is_file():
            return "estimate"
        if (p / "meta.toml").is_file():
            return "log"
        raise DataError(
            f"{p}: a folder that is neither a roboloc estimate (run.toml) nor a roboloc log "
            "(meta.toml)"
        )
    if not p.exists():
        raise DataError(f"{p}: no such file or folder")
    return "csv" if p.suffix.lower() == ".csv" else "tum"


def read_trajectory(path: str | os.PathLike[str], *, kind: str | None = None) -> Trajectory:
    """Read a TUM file, a CSV file, a roboloc estimate folder or a roboloc log's truth.

    Parameters
    ----------
    path : str or path
    kind : {"tum", "csv", "estimate", "log"}, optional
        Default :func:`detect_kind`.

    Returns
    -------
    Trajectory

    Raises
    ------
    DataError
        Unreadable file, unknown CSV column, a malformed row, non-finite values, unsorted
        times (:class:`~roboloc.errors.TimeOrderError`); every message names the file and the
        row.
    """
    p = Path(path)
    k = detect_kind(p) if kind is None else kind
    if k not in READERS:
        raise DataError(f"{p}: unknown trajectory kind {k!r}; expected one of {TRAJECTORY_KINDS}")
    try:
        return READERS[k](p)
    except RobolocError:
        raise
    except (OSError, ValueError) as exc:  # pragma: no cover - defensive: name the file
        raise DataError(f"{p}: cannot read the {k} trajectory ({exc})") from None


def _fmt(v: float) -> str:
    return repr(float(v)) if math.isfinite(v) else "nan"


def write_tum(traj: Trajectory, path: str | os.PathLike[str]) -> Path:
    """Write ``traj`` as a TUM file ``t x y z qx qy qz qw``, atomically, mode 0644.

    z is 0 for a 2-D trajectory; without headings the identity quaternion (0, 0, 0, 1) is
    written. Floats are written with :func:`repr` (shortest round trip), so reading the file
    back gives the same numbers bit for bit.
    """
    n = len(traj)
    pos = np.zeros((n, 3))
    pos[:, : traj.dims] = traj.position
    q = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)) if traj.quat is None else traj.quat
    rows = np.column_stack([traj.t, pos, q]).tolist()
    text = "".join(" ".join(_fmt(v) for v in r) + "\n" for r in rows)
    out = atomic_write_text(path, text)
    os.chmod(out, 0o644)
    return out
