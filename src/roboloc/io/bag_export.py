"""roboloc log -> ROS bag (``roboloc convert to-bag``), with the topic map that reads it back.

The inverse of :func:`roboloc.io.bag.read_bag`, for looking at a log in ROS tools (rviz,
Foxglove, ``ros2 bag play``) and for trying the bag path end to end on a simulated run. Tables
with a standard ROS message use it; the others get a plain message type ``roboloc_msgs/msg/NAME``
(a header and one field per column), whose definition is embedded in the bag and repeated in the
map's ``[types]``:

=============  ==================  ===============================================
table          topic               message
=============  ==================  ===============================================
``imu``        ``/imu``            ``sensor_msgs/msg/Imu``
``uwb_range``  ``/uwb/range``      ``sensor_msgs/msg/Range`` (frame_id = anchor id;
                                   ``range`` is float32 in ROS)
``truth``      ``/truth``          ``geometry_msgs/msg/PoseStamped``
``reference``  ``/reference``      ``geometry_msgs/msg/PoseStamped``
``qr``         ``/qr``             ``geometry_msgs/msg/PoseStamped`` (frame_id = marker)
``odometry``   ``/odom``           ``nav_msgs/msg/Odometry``
other          ``/roboloc/NAME``   ``roboloc_msgs/msg/Name`` (float64 / string fields)
=============  ==================  ===============================================

Stamps are the log's ``t`` in ns (rounded to 1 ns; ``t`` must be >= 0) and the map reads them
with ``origin = "absolute"``, so the read-back ``t`` equals the log's to 1 ns.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd

from roboloc.errors import ConfigError, DataError
from roboloc.io.atomic import replace_directory
from roboloc.io.log import TABLES, Log
from roboloc.io.toml_write import dumps as toml_dumps

__all__ = ["STORAGES", "export_bag", "export_map"]

ProgressFn = Callable[[int, int], None]

STORAGES = ("mcap", "sqlite3", "rosbag1")
"""Bag formats :func:`export_bag` writes: ROS 2 mcap, ROS 2 sqlite3, ROS 1 ``.bag``."""

_STANDARD = {
    "imu": ("/imu", "sensor_msgs/msg/Imu"),
    "uwb_range": ("/uwb/range", "sensor_msgs/msg/Range"),
    "truth": ("/truth", "geometry_msgs/msg/PoseStamped"),
    "reference": ("/reference", "geometry_msgs/msg/PoseStamped"),
    "qr": ("/qr", "geometry_msgs/msg/PoseStamped"),
    "odometry": ("/odom", "nav_msgs/msg/Odometry"),
}


def _custom_type(name: str) -> str:
    return "roboloc_msgs/msg/" + "".join(p.capitalize() for p in name.split("_"))


def _custom_msg(name: str, df: pd.DataFrame) -> str:
    spec = TABLES[name]
    lines = ["std_msgs/Header header"]
    for c in df.columns:
        if c == "t":
            continue
        lines.append(f"{'string' if c in spec.ids else 'float64'} {c}")
    return "\n".join(lines) + "\n"


def _standard(name: str, df: pd.DataFrame) -> bool:
    """Whether table ``name`` goes out as its standard ROS message (a ``uwb_range`` with a
    per-measurement ``sigma`` column does not fit sensor_msgs/Range: it gets a roboloc_msgs
    type so the column survives)."""
    return name in _STANDARD and not (name == "uwb_range" and "sigma" in df.columns)


def _tables(log: Log) -> dict[str, pd.DataFrame]:
    return {
        n: df
        for n, df in log.all_tables().items()
        if n not in ("anchors", "truth_clean") and len(df)
    }


def export_map(log: Log) -> str:
    """The topic map (TOML text) that reads :func:`export_bag`'s bag back into ``log``."""
    doc: dict[str, Any] = {"bag": {"origin": "absolute"}}
    for key in ("scenario", "dims", "tag_height"):
        if key in log.meta:
            doc["bag"][key] = log.meta[key]
    if len(log.anchors):
        has_kind = "kind" in log.anchors.columns
        doc["anchors"] = {
            str(r.anchor_id): (
                {"x": float(r.x), "y": float(r.y), "z": float(r.z), "kind": str(r.kind)}
                if has_kind
                else [float(r.x), float(r.y), float(r.z)]
            )
            for r in log.anchors.itertuples(index=False)
        }
    types: dict[str, str] = {}
    topics: dict[str, Any] = {}
    for name, df in _tables(log).items():
        if _standard(name, df):
            topic, _ = _STANDARD[name]
            entry: dict[str, Any] = {"table": name}
            if name in ("truth", "reference"):
                drop = {c: "" for c in ("z", "yaw") if c not in df.columns}
                if drop:
                    entry["fields"] = drop
            if name == "qr" and "z" in df.columns:
                entry["fields"] = {"z": "pose.position.z"}
            topics[topic] = entry
        else:
            msgtype = _custom_type(name)
            types[msgtype] = _custom_msg(name, df)
            topics[f"/roboloc/{name}"] = {
                "table": name,
                "fields": {c: c for c in df.columns if c != "t"},
            }
    if types:
        doc["types"] = types
    doc["topics"] = topics
    return toml_dumps(doc)


def _quat(yaw: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0))


def export_bag(
    log: Log,
    out: str | os.PathLike[str],
    *,
    storage: Literal["mcap", "sqlite3", "rosbag1"] = "mcap",
    overwrite: bool = False,
    on_progress: ProgressFn | None = None,
) -> Path:
    """Write ``log`` as a ROS bag at ``out`` (atomic) and return ``out``.

    Parameters
    ----------
    log : Log
        The log (every table with rows except ``truth_clean``; anchors go into the map).
    out : path
        ROS 2: the bag folder; ROS 1: the ``.bag`` file (the suffix is required).
    storage : {"mcap", "sqlite3", "rosbag1"}
        Bag format.
    overwrite : bool
        Replace an existing ``out``.
    on_progress : callable, optional
        ``on_progress(messages_done, messages_total)``.

    Notes
    -----
    :func:`export_map` gives the topic map that reads the bag back; ``roboloc convert to-bag``
    writes it beside the bag as ``OUT.topics.toml``.
    """
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    if storage not in STORAGES:
        raise ConfigError(f"--storage: expected one of {list(STORAGES)}, got {storage!r}")
    target = Path(out)
    ros1 = storage == "rosbag1"
    if ros1 and target.suffix != ".bag":
        raise ConfigError(f"--out {target}: a ROS 1 bag is a file ending in .bag")
    if target.exists() and not overwrite:
        raise ConfigError(f"{target}: already exists; pass --overwrite to replace it")
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    tables = _tables(log)
    if not tables:
        raise DataError("log: no table with rows to export")
    for name, df in tables.items():
        if not _standard(name, df):
            store.register(get_types_from_msg(_custom_msg(name, df), _custom_type(name)))
    events: list[tuple[int, int, str, int]] = []  # (ns, table order, table, row)
    for k, (name, df) in enumerate(tables.items()):
        ns = np.rint(df["t"].to_numpy(dtype=np.float64) * 1e9).astype(np.int64)
        if ns.size and int(ns.min()) < 0:
            raise DataError(
                f"table {name!r}: negative time {df['t'].min()} s cannot be a ROS stamp"
            )
        events.extend((int(v), k, name, i) for i, v in enumerate(ns))
    events.sort()
    T = store.types
    Time, V3, Q, P = (
        T["builtin_interfaces/msg/Time"],
        T["geometry_msgs/msg/Vector3"],
        T["geometry_msgs/msg/Quaternion"],
        T["geometry_msgs/msg/Point"],
    )
    z9, z36 = np.zeros(9), np.zeros(36)
    seq = {"seq": 0} if ros1 else {}

    def header(ns: int, frame: str = "map") -> Any:
        return T["std_msgs/msg/Header"](
            stamp=Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000), frame_id=frame, **seq
        )

    def make(name: str, row: Any, ns: int) -> Any:
        if not _standard(name, tables[name]):
            cls = T[_custom_type(name)]
            spec = TABLES[name]
            kw = {
                c: (str(getattr(row, c)) if c in spec.ids else float(getattr(row, c)))
                for c in tables[name].columns
                if c != "t"
            }
            return cls(header=header(ns), **kw)
        if name == "imu":
            return T["sensor_msgs/msg/Imu"](
                header=header(ns, "base_link"),
                orientation=Q(x=0.0, y=0.0, z=0.0, w=1.0),
                orientation_covariance=np.r_[-1.0, np.zeros(8)],  # REP 145: no orientation
                angular_velocity=V3(x=row.gx, y=row.gy, z=row.gz),
                angular_velocity_covariance=z9,
                linear_acceleration=V3(x=row.ax, y=row.ay, z=row.az),
                linear_acceleration_covariance=z9,
            )
        if name == "uwb_range":
            return T["sensor_msgs/msg/Range"](
                header=header(ns, str(row.anchor_id)),
                radiation_type=0,
                field_of_view=0.0,
                min_range=0.0,
                max_range=float("inf"),
                range=row.range_m,
            )
        if name in ("truth", "reference", "qr"):
            _, _, qz, qw = _quat(float(getattr(row, "yaw", 0.0)))
            pose = T["geometry_msgs/msg/Pose"](
                position=P(x=row.x, y=row.y, z=float(getattr(row, "z", 0.0))),
                orientation=Q(x=0.0, y=0.0, z=qz, w=qw),
            )
            frame = str(row.marker_id) if name == "qr" else "map"
            return T["geometry_msgs/msg/PoseStamped"](header=header(ns, frame), pose=pose)
        # odometry
        pose = T["geometry_msgs/msg/PoseWithCovariance"](
            pose=T["geometry_msgs/msg/Pose"](
                position=P(x=0.0, y=0.0, z=0.0), orientation=Q(x=0.0, y=0.0, z=0.0, w=1.0)
            ),
            covariance=z36,
        )
        twist = T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](
                linear=V3(x=row.v, y=0.0, z=0.0), angular=V3(x=0.0, y=0.0, z=row.omega)
            ),
            covariance=z36,
        )
        return T["nav_msgs/msg/Odometry"](
            header=header(ns, "odom"), child_frame_id="base_link", pose=pose, twist=twist
        )

    rows = {name: list(df.itertuples(index=False)) for name, df in tables.items()}
    serialize = store.serialize_ros1 if ros1 else store.serialize_cdr
    parent = target.parent if str(target.parent) else Path(".")
    parent.mkdir(parents=True, exist_ok=True)
    tmpdir = Path(tempfile.mkdtemp(prefix=f".{target.name}.tmp-", dir=parent))
    tmp = tmpdir / target.name
    try:
        if ros1:
            from rosbags.rosbag1 import Writer as Writer1

            writer: Any = Writer1(tmp)
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer

            plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
            writer = Writer(tmp, version=9, storage_plugin=plugin)
        with writer:
            conns = {}
            for name in tables:
                topic, msgtype = (
                    _STANDARD[name]
                    if _standard(name, tables[name])
                    else (f"/roboloc/{name}", _custom_type(name))
                )
                conns[name] = (writer.add_connection(topic, msgtype, typestore=store), msgtype)
            for done, (ns, _, name, i) in enumerate(events, start=1):
                conn, msgtype = conns[name]
                writer.write(conn, ns, serialize(make(name, rows[name][i], ns), msgtype))
                if on_progress is not None and done % 1000 == 0:
                    on_progress(done, len(events))
        for dirpath, _, files in os.walk(tmpdir):
            os.chmod(dirpath, 0o755)
            for f in files:
                os.chmod(os.path.join(dirpath, f), 0o644)
        if ros1:
            os.replace(tmp, target)  # atomic for a file
        else:
            replace_directory(tmp, target, overwrite=True)  # old folder renamed aside first
    finally:
        shutil.rmtree(tmpdir, ignore_errors=True)
    if on_progress is not None:
        on_progress(len(events), len(events))
    return target
