"""ROS bags -> roboloc logs: ROS 1 ``.bag`` and ROS 2 (sqlite3 and mcap) through ``rosbags``.

A **topic map** (TOML, ``docs/convert.md``) names, for each topic to convert, the log table it
fills and, where the message type has no built-in mapping, which message field gives which
column. Built in (:data:`DEFAULT_FIELDS`):

===============================================  ===============================================
message type                                     tables
===============================================  ===============================================
``sensor_msgs/msg/Imu``                          ``imu``
``sensor_msgs/msg/Range``                        ``uwb_range`` (anchor id: ``header.frame_id``)
``geometry_msgs/msg/PoseStamped``                ``truth``, ``reference``, ``qr`` (position fix)
``geometry_msgs/msg/PoseWithCovarianceStamped``  ``truth``, ``reference``, ``qr``
``geometry_msgs/msg/PointStamped``               ``truth``, ``reference``, ``qr``
``nav_msgs/msg/Odometry``                        ``odometry``, ``truth``, ``reference``, ``qr``
===============================================  ===============================================

Any other message (a UWB range or TDOA message of a vendor driver) is mapped field by field;
its ``.msg`` definition can be given in the map's ``[types]`` table and is registered with
``rosbags.typesys`` (needed when the bag does not embed it: ROS 2 sqlite3 bags before format 9).

Time: ``t`` is the message's ``header.stamp`` (``stamp = "receive"``: the bag's record time),
in seconds from the first converted message (``origin = "first"``, default; the absolute
origin in ns is ``meta.toml``'s ``source.t0_ns``) or since the Unix epoch
(``origin = "absolute"``). Rows whose numbers are not finite (a ``Range`` of +inf means "no
return") and rows that repeat the ``t`` and id of an earlier row are dropped and counted in
``meta.toml``'s ``[dropped]``.
"""

from __future__ import annotations

import logging
import math
import operator
import re
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import pandas as pd

from roboloc.errors import ConfigError, DataError
from roboloc.io._convert import (
    CONVERTIBLE_TABLES,
    Dropped,
    assemble_table,
    check_anchor_ids,
    check_keys,
    expect_number,
    expect_str,
    expect_table,
    load_toml,
    parse_anchors,
)
from roboloc.io.log import TABLES, Log, write_log

__all__ = [
    "DEFAULT_FIELDS",
    "BagMap",
    "BagTopic",
    "TopicMap",
    "bag_topics",
    "convert_bag",
    "load_bag_map",
    "parse_bag_map",
    "read_bag",
    "suggest_map",
]

logger = logging.getLogger(__name__)

ProgressFn = Callable[[int, int], None]

_POSE = {"x": "pose.position.x", "y": "pose.position.y", "z": "pose.position.z"}
_POSE_COV = {k: "pose." + v for k, v in _POSE.items()}
_POINT = {"x": "point.x", "y": "point.y", "z": "point.z"}


def _truthlike(pos: dict[str, str], orientation: str | None) -> dict[str, dict[str, str]]:
    truth = dict(pos)
    if orientation is not None:
        truth["yaw"] = f"yaw({orientation})"
    fix = {"x": pos["x"], "y": pos["y"], "marker_id": "header.frame_id"}
    return {"truth": truth, "reference": dict(truth), "qr": fix}


DEFAULT_FIELDS: dict[str, dict[str, dict[str, str]]] = {
    "sensor_msgs/msg/Imu": {
        "imu": {
            "ax": "linear_acceleration.x",
            "ay": "linear_acceleration.y",
            "az": "linear_acceleration.z",
            "gx": "angular_velocity.x",
            "gy": "angular_velocity.y",
            "gz": "angular_velocity.z",
        }
    },
    "sensor_msgs/msg/Range": {"uwb_range": {"anchor_id": "header.frame_id", "range_m": "range"}},
    "geometry_msgs/msg/PoseStamped": _truthlike(_POSE, "pose.orientation"),
    "geometry_msgs/msg/PoseWithCovarianceStamped": _truthlike(_POSE_COV, "pose.pose.orientation"),
    "geometry_msgs/msg/PointStamped": _truthlike(_POINT, None),
    "nav_msgs/msg/Odometry": {
        "odometry": {"v": "twist.twist.linear.x", "omega": "twist.twist.angular.z"},
        **_truthlike(_POSE_COV, "pose.pose.orientation"),
    },
}
"""Built-in field maps: message type -> table -> column -> field expression.

A field expression is a dotted attribute path with optional indices (``pose.position.x``,
``ranges[2]``) or ``yaw(PATH)``: the yaw angle (rad) of the quaternion at PATH. Entries of a
topic's ``fields`` replace the defaults column by column (``yaw = ""`` removes one). Units are
ROS's (REP 103: m, m/s^2, rad/s, body frame x forward, y left, z up), which are roboloc's."""

_TOP_KEYS = ("bag", "anchors", "types", "topics")
_BAG_KEYS = ("stamp", "origin", "scenario", "dims", "tag_height")
_TOPIC_KEYS = ("table", "type", "fields", "set", "scale", "stamp")


def _no_anchors() -> pd.DataFrame:
    return pd.DataFrame({"anchor_id": pd.Series([], dtype=object), "x": [], "y": [], "z": []})


@dataclass(frozen=True)
class TopicMap:
    """How one topic becomes rows of one log table.

    Attributes
    ----------
    topic : str
        Topic name as recorded (``/uwb/range``).
    table : str
        Log table it fills (``imu``, ``uwb_range``, ``uwb_tdoa``, ``truth``, ``qr`` ...).
    msgtype : str or None
        Expected message type (``sensor_msgs/msg/Imu``; ROS 1 spelling ``sensor_msgs/Imu``
        accepted); None: whatever the bag holds.
    fields : mapping of str to str
        Column -> field expression, replacing the built-in ones (an empty string removes a
        built-in column).
    constants : mapping of str to str or float
        Column -> fixed value (``anchor_id = "A1"`` for a topic of one anchor).
    scale : mapping of str to float
        Column -> factor applied to the field (``range_m = 0.001`` for millimetres).
    stamp : str or None
        ``"header"``, ``"receive"`` or a field expression of a time (``sec`` / ``nanosec``)
        or of seconds; None: the map's ``[bag] stamp``.
    """

    topic: str
    table: str
    msgtype: str | None = None
    fields: Mapping[str, str] = field(default_factory=dict)
    constants: Mapping[str, str | float] = field(default_factory=dict)
    scale: Mapping[str, float] = field(default_factory=dict)
    stamp: str | None = None


@dataclass(frozen=True)
class BagMap:
    """A parsed topic map (see :func:`load_bag_map` for the file format).

    Attributes
    ----------
    topics : tuple of TopicMap
        In file order.
    types : mapping of str to str
        Message type -> ``.msg`` definition text, registered before reading.
    anchors : pandas.DataFrame
        ``anchor_id``, ``x``, ``y``, ``z`` (m); empty when the map has none.
    stamp : {"header", "receive"}
        Default time source.
    origin : {"first", "absolute"}
        ``t = 0`` at the first converted message, or seconds since the Unix epoch.
    meta : dict
        ``scenario``, ``dims``, ``tag_height`` for ``meta.toml`` (those given).
    source : str
        File name for messages.
    """

    topics: tuple[TopicMap, ...]
    types: Mapping[str, str] = field(default_factory=dict)
    anchors: pd.DataFrame = field(default_factory=lambda: _no_anchors())
    stamp: Literal["header", "receive"] = "header"
    origin: Literal["first", "absolute"] = "first"
    meta: Mapping[str, Any] = field(default_factory=dict)
    source: str = "topics.toml"


@dataclass(frozen=True)
class BagTopic:
    """One topic of a bag: name, message type, message count."""

    topic: str
    msgtype: str
    count: int


def normalize_type(name: str) -> str:
    """``sensor_msgs/Imu`` -> ``sensor_msgs/msg/Imu`` (rosbags' spelling of both ROS versions)."""
    parts = name.strip().split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name.strip()


# ------------------------------------------------------------------------------- the map file
def parse_bag_map(
    data: Mapping[str, Any], source: str = "topics.toml", base: Path | None = None
) -> BagMap:
    """Validate a topic map given as a parsed TOML document.

    Parameters
    ----------
    data : mapping
        The document (top-level tables ``bag``, ``anchors``, ``types``, ``topics``).
    source : str
        File name used in messages.
    base : Path, optional
        Folder against which ``anchors.file`` is resolved.

    Raises
    ------
    ConfigError
        An unknown key (named with its path), a wrong type, an unknown table, an unknown
        column, a ``.msg`` definition that does not parse.
    """
    check_keys(data, _TOP_KEYS, "", source)
    bag = expect_table(data.get("bag", {}), "bag", source)
    check_keys(bag, _BAG_KEYS, "bag", source)
    stamp = expect_str(bag.get("stamp", "header"), "bag.stamp", source, ("header", "receive"))
    origin = expect_str(bag.get("origin", "first"), "bag.origin", source, ("first", "absolute"))
    meta: dict[str, Any] = {}
    if "scenario" in bag:
        meta["scenario"] = expect_str(bag["scenario"], "bag.scenario", source)
    if "dims" in bag:
        if bag["dims"] not in (2, 3) or isinstance(bag["dims"], bool):
            raise ConfigError(f"{source}: key 'bag.dims': expected 2 or 3, got {bag['dims']!r}")
        meta["dims"] = int(bag["dims"])
    if "tag_height" in bag:
        meta["tag_height"] = expect_number(bag["tag_height"], "bag.tag_height", source)
    anchors = parse_anchors(data["anchors"], source, base) if "anchors" in data else _no_anchors()
    types_raw = expect_table(data.get("types", {}), "types", source)
    types: dict[str, str] = {}
    for name, text in types_raw.items():
        types[normalize_type(name)] = expect_str(text, f"types.{name}", source)
    _parse_types(types, source)  # fail early on a bad definition
    topics_raw = expect_table(data.get("topics", {}), "topics", source)
    if not topics_raw:
        raise ConfigError(f"{source}: key 'topics': no topic to convert; add [topics.\"/name\"]")
    topics = tuple(_parse_topic(name, value, source) for name, value in topics_raw.items())
    return BagMap(
        topics=topics,
        types=types,
        anchors=anchors,
        stamp=stamp,  # type: ignore[arg-type]
        origin=origin,  # type: ignore[arg-type]
        meta=meta,
        source=source,
    )


def _parse_topic(name: str, value: Any, source: str) -> TopicMap:
    where = f"topics.{name}"
    t = expect_table(value, where, source)
    check_keys(t, _TOPIC_KEYS, where, source)
    if "table" not in t:
        raise ConfigError(
            f"{source}: key '{where}.table': missing; expected one of {list(CONVERTIBLE_TABLES)}"
        )
    table = expect_str(t["table"], f"{where}.table", source, CONVERTIBLE_TABLES)
    spec = TABLES[table]
    msgtype = (
        normalize_type(expect_str(t["type"], f"{where}.type", source)) if "type" in t else None
    )
    fields: dict[str, str] = {}
    for col, expr in expect_table(t.get("fields", {}), f"{where}.fields", source).items():
        if col not in spec.columns or col == "t":
            raise ConfigError(
                f"{source}: key '{where}.fields.{col}': unknown column of table {table!r}; "
                f"its columns are {[c for c in spec.columns if c != 't']} (time: key 'stamp')"
            )
        fields[col] = expect_str(expr, f"{where}.fields.{col}", source)
        if expr:
            _compile(expr, f"{where}.fields.{col}", source)
    constants: dict[str, str | float] = {}
    for col, v in expect_table(t.get("set", {}), f"{where}.set", source).items():
        if col not in spec.columns or col == "t":
            raise ConfigError(
                f"{source}: key '{where}.set.{col}': unknown column of table {table!r}; "
                f"its columns are {[c for c in spec.columns if c != 't']}"
            )
        if col in spec.ids:
            if isinstance(v, bool) or not isinstance(v, str | int):
                raise ConfigError(f"{source}: key '{where}.set.{col}': expected an id, got {v!r}")
            constants[col] = str(v)
        else:
            constants[col] = expect_number(v, f"{where}.set.{col}", source)
    scale: dict[str, float] = {}
    for col, v in expect_table(t.get("scale", {}), f"{where}.scale", source).items():
        if col not in spec.columns or col in spec.ids or col == "t":
            raise ConfigError(
                f"{source}: key '{where}.scale.{col}': not a numeric column of table "
                f"{table!r} ({[c for c in spec.columns if c not in spec.ids and c != 't']})"
            )
        scale[col] = expect_number(v, f"{where}.scale.{col}", source)
    stamp = None
    if "stamp" in t:
        stamp = expect_str(t["stamp"], f"{where}.stamp", source)
        if stamp not in ("header", "receive"):
            _compile(stamp, f"{where}.stamp", source)
    return TopicMap(name, table, msgtype, fields, constants, scale, stamp)


def load_bag_map(path: str | Path) -> BagMap:
    """Read and validate a topic map file (strict TOML).

    The file::

        [bag]                      # optional
        stamp = "header"           # or "receive" (record time)
        origin = "first"           # or "absolute"
        scenario = "hall_run_3"    # meta.toml keys (optional): scenario, dims, tag_height
        dims = 2

        [anchors]                  # UWB anchors (m); or: file = "anchors.csv"
        A1 = [0.0, 0.0, 2.1]

        [types]                    # .msg definitions of custom messages (optional)
        "uwb_msgs/msg/Tdoa" = '''
        std_msgs/Header header
        uint8 id_a
        uint8 id_b
        float64 tdoa
        '''

        [topics."/imu/data"]
        table = "imu"

        [topics."/uwb/tdoa"]
        table = "uwb_tdoa"
        fields = { anchor_a = "id_a", anchor_b = "id_b", tdoa_m = "tdoa" }

    Raises
    ------
    ConfigError
        Missing file, invalid TOML, or any problem :func:`parse_bag_map` finds.
    """
    p = Path(path)
    return parse_bag_map(load_toml(p, "topic map"), p.name, p.parent)


def _parse_types(types: Mapping[str, str], source: str) -> dict[str, Any]:
    from rosbags.typesys import get_types_from_msg

    out: dict[str, Any] = {}
    owner: dict[str, str] = {}
    for name, text in types.items():
        try:
            parsed = get_types_from_msg(text, name)
        except Exception as exc:  # rosbags raises TypesysError or a parser error
            lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
            raise ConfigError(
                f"{source}: key 'types.{name}': the .msg definition does not parse "
                f"({lines[-1] if lines else type(exc).__name__!s})"
            ) from exc
        out.update(parsed)
        owner.update(dict.fromkeys(parsed, name))
    if out:
        known = set(out) | _base_type_names()
        for typ, (_, fields) in out.items():
            for fname, desc in fields:
                ref = _referenced(desc)
                if ref is not None and ref not in known:
                    raise ConfigError(
                        f"{source}: key 'types.{owner[typ]}': field {fname!r} of {typ} has "
                        f"unknown type {ref!r}; define it in [types] too"
                    )
    return out


def _base_type_names() -> set[str]:
    from rosbags.typesys import Stores, get_typestore

    return set(get_typestore(Stores.ROS2_HUMBLE).fielddefs) | set(
        get_typestore(Stores.ROS1_NOETIC).fielddefs
    )


def _referenced(desc: Any) -> str | None:
    """The message type a field definition refers to (None for a base type)."""
    kind, detail = desc
    if int(kind) == 2:  # Nodetype.NAME
        return str(detail)
    if int(kind) in (3, 4):  # ARRAY / SEQUENCE: (element, length)
        return _referenced(detail[0])
    return None


# ----------------------------------------------------------------------- field expressions
_STEP = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)")


@dataclass(frozen=True)
class _Expr:
    text: str
    steps: tuple[str | int, ...]
    yaw: bool = False


def _compile(text: str, where: str, source: str) -> _Expr:
    body, yaw = text.strip(), False
    m = re.fullmatch(r"yaw\((.*)\)", body)
    if m:
        body, yaw = m.group(1).strip(), True
    steps: list[str | int] = []
    for part in body.split("."):
        sm = _STEP.fullmatch(part)
        if sm is None:
            raise ConfigError(
                f"{source}: key {where!r}: field expression {text!r} is not a dotted path "
                "such as 'pose.position.x', 'ranges[0]' or 'yaw(pose.orientation)'"
            )
        steps.append(sm.group(1))
        steps.extend(int(i) for i in re.findall(r"\[(\d+)\]", sm.group(2)))
    return _Expr(text, tuple(steps), yaw)


def _fields_of(obj: Any) -> list[str]:
    names = getattr(type(obj), "__dataclass_fields__", None)
    if names is None:
        return []
    return [n for n in names if n != "__msgtype__"]


class _BadField(Exception):
    def __init__(self, step: str | int, have: list[str] | int) -> None:
        super().__init__(step)
        self.step, self.have = step, have


def _walk(msg: Any, steps: tuple[str | int, ...]) -> Any:
    obj = msg
    for s in steps:
        if isinstance(s, int):
            try:
                obj = obj[s]
            except (IndexError, TypeError, KeyError):
                raise _BadField(s, len(obj) if hasattr(obj, "__len__") else 0) from None
        else:
            if s not in _fields_of(obj):
                raise _BadField(s, _fields_of(obj))
            obj = getattr(obj, s)
    return obj


def _quat_yaw(q: Any) -> float:
    x, y, z, w = float(q.x), float(q.y), float(q.z), float(q.w)
    n2 = x * x + y * y + z * z + w * w
    if n2 == 0.0:
        return math.nan
    return math.atan2(2.0 * (w * z + x * y) / n2, 1.0 - 2.0 * (y * y + z * z) / n2)


def _stamp_ns(value: Any) -> int:
    if hasattr(value, "sec") and hasattr(value, "nanosec"):
        return int(value.sec) * 1_000_000_000 + int(value.nanosec)
    return round(float(value) * 1e9)


# ------------------------------------------------------------------------------ bag reading
@contextmanager
def _open_reader(path: Path) -> Iterator[tuple[Any, str]]:
    """An open rosbags reader for ``path`` and the bag's kind (``rosbag1`` / ``rosbag2``)."""
    from rosbags.rosbag1 import Reader as Reader1
    from rosbags.rosbag2 import Reader as Reader2

    if not path.exists():
        raise DataError(f"{path}: bag not found")
    kind = "rosbag1" if path.is_file() and path.suffix == ".bag" else "rosbag2"
    target = path
    if kind == "rosbag2" and path.is_file() and (path.parent / "metadata.yaml").is_file():
        target = path.parent  # the .db3 / .mcap file of a bag folder
    try:
        reader = Reader1(target) if kind == "rosbag1" else Reader2(target)
        reader.open()
    except Exception as exc:
        raise DataError(
            f"{path}: not a readable ROS bag (a ROS 1 .bag file or a ROS 2 bag folder with "
            f"metadata.yaml): {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}"
        ) from exc
    try:
        yield reader, kind
    finally:
        reader.close()


def bag_topics(bag: str | Path) -> list[BagTopic]:
    """The topics of a bag with their message type and count (sorted by topic)."""
    path = Path(bag)
    with _open_reader(path) as (reader, _):
        counts: dict[tuple[str, str], int] = {}
        for c in reader.connections:
            key = (c.topic, c.msgtype)
            counts[key] = counts.get(key, 0) + int(getattr(c, "msgcount", 0) or 0)
    return [BagTopic(t, m, n) for (t, m), n in sorted(counts.items())]


_TRUTH_HINTS = ("vicon", "mocap", "optitrack", "ground_truth", "groundtruth", "truth", "gt")


def _leaf_paths(store: Any, msgtype: str, prefix: str = "", depth: int = 0) -> list[str]:
    """Field paths of a message type down to its base-type fields (arrays as ``[0]``)."""
    if msgtype not in store.fielddefs or depth > 6:
        return []
    out: list[str] = []
    for name, desc in store.fielddefs[msgtype][1]:
        path = f"{prefix}{name}"
        kind, detail = desc
        if int(kind) == 1:  # BASE
            out.append(path)
        elif int(kind) == 2:  # NAME: a nested message
            if str(detail) == "builtin_interfaces/msg/Time":
                out.append(path)
            else:
                out.extend(_leaf_paths(store, str(detail), path + ".", depth + 1))
        else:  # ARRAY / SEQUENCE of (element, length)
            elem = detail[0]
            if int(elem[0]) == 1:
                out.append(path + "[0]")
            elif int(elem[0]) == 2:
                out.extend(_leaf_paths(store, str(elem[1]), path + "[0].", depth + 1))
    return out


def suggest_map(bag: str | Path) -> str:
    """A starter topic map (TOML text with comments) for the topics of ``bag``.

    Topics of a built-in type are mapped (a pose topic whose name suggests a motion-capture or
    ground-truth source -> ``truth``, other poses -> ``qr``); every other topic is listed in
    comments with its message fields, to be filled in. The text parses as a topic map as it is.
    """
    from rosbags.interfaces import MessageDefinitionFormat
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    path = Path(bag)
    with _open_reader(path) as (reader, kind):
        store = get_typestore(Stores.ROS1_NOETIC if kind == "rosbag1" else Stores.ROS2_HUMBLE)
        typs: dict[str, Any] = dict(store.fielddefs)
        for c in reader.connections:
            if c.msgdef.format == MessageDefinitionFormat.MSG and c.msgdef.data:
                with suppress(Exception):  # a broken definition: no field list
                    typs.update(get_types_from_msg(c.msgdef.data, c.msgtype))
        full = get_typestore(Stores.EMPTY)
        full.register(typs)
    topics = bag_topics(path)
    lines = [
        f"# topic map for {path.name} (roboloc convert bag; format: docs/convert.md)",
        "",
        "[bag]",
        f'scenario = "{path.stem}"',
        "# dims = 2",
        "",
    ]
    if any(t.msgtype == "sensor_msgs/msg/Range" for t in topics):
        lines += [
            "[anchors]  # every anchor id the range topics name (header.frame_id), in m",
            "# A1 = [0.0, 0.0, 2.0]",
            "",
        ]
    mapped, other = [], []
    truth_taken = False
    for t in topics:
        tables = DEFAULT_FIELDS.get(t.msgtype)
        if tables is None:
            other.append(t)
            continue
        if "imu" in tables:
            table = "imu"
        elif "uwb_range" in tables:
            table = "uwb_range"
        elif "odometry" in tables:
            table = "odometry"
        else:
            name = t.topic.lower()
            table = "truth" if any(h in name for h in _TRUTH_HINTS) and not truth_taken else "qr"
            truth_taken = truth_taken or table == "truth"
        mapped.append((t, table, sorted(tables)))
    for t, table, choices in mapped:
        lines += [
            f'[topics."{t.topic}"]  # {t.msgtype}, {t.count} messages',
            f'table = "{table}"  # built in: {", ".join(choices)}',
            "",
        ]
    for t in other:
        fields = [p for p in _leaf_paths(full, t.msgtype) if not p.startswith("header.")]
        lines += [
            f'# [topics."{t.topic}"]  # {t.msgtype}, {t.count} messages',
            '# table = "..."  # e.g. uwb_range: fields anchor_id, range_m; uwb_tdoa: anchor_a, '
            "anchor_b, tdoa_m",
            '# fields = { COLUMN = "FIELD" }  # its fields: '
            + (", ".join(fields[:24]) + (" ..." if len(fields) > 24 else "") if fields else "?"),
            "",
        ]
    return "\n".join(lines).rstrip() + "\n"


def _kind(path: Path, base: str) -> str:
    if base == "rosbag1":
        return base
    folder = path if path.is_dir() else path.parent
    meta = folder / "metadata.yaml"
    text = meta.read_text(encoding="utf-8", errors="replace") if meta.is_file() else ""
    m = re.search(r"storage_identifier:\s*'?\"?([A-Za-z0-9_]+)", text)
    sid = m.group(1) if m else ("mcap" if any(folder.glob("*.mcap")) else "sqlite3")
    return f"rosbag2-{sid}"


def _typestore(reader: Any, kind: str, mapping: BagMap, used: list[Any]) -> Any:
    """Base definitions of the ROS version < the map's [types] < definitions in the bag."""
    from rosbags.interfaces import MessageDefinitionFormat
    from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

    base = get_typestore(Stores.ROS1_NOETIC if kind == "rosbag1" else Stores.ROS2_HUMBLE)
    typs: dict[str, Any] = dict(base.fielddefs)
    typs.update(_parse_types(mapping.types, mapping.source))
    for c in used:
        fmt, text = c.msgdef.format, c.msgdef.data
        try:
            if fmt == MessageDefinitionFormat.MSG and text:
                typs.update(get_types_from_msg(text, c.msgtype))
            elif fmt == MessageDefinitionFormat.IDL and text:
                typs.update(get_types_from_idl(text))
        except Exception as exc:  # a broken embedded definition: fall back to the map's
            logger.warning(
                "topic %s: embedded definition of %s unusable: %s", c.topic, c.msgtype, exc
            )
    store = get_typestore(Stores.EMPTY)
    store.register(typs)
    return store


@dataclass
class _Plan:
    tm: TopicMap
    msgtype: str
    exprs: dict[str, _Expr]
    checked: bool = False
    cols: dict[str, list[Any]] = field(default_factory=dict)
    fast: list[tuple[list[Any], Callable[[Any], Any], bool, bool, float]] = field(
        default_factory=list
    )  # (column list, getter, yaw, is_id, scale) for messages after the first
    stamp_getter: Callable[[Any], Any] | None = None


def _getter(steps: tuple[str | int, ...]) -> Callable[[Any], Any]:
    """An unchecked accessor for a path already validated on the first message."""
    if all(isinstance(s, str) for s in steps):
        return operator.attrgetter(".".join(str(s) for s in steps))

    def get(msg: Any) -> Any:
        obj = msg
        for s in steps:
            obj = obj[s] if isinstance(s, int) else getattr(obj, s)
        return obj

    return get


def _take_fast(plan: _Plan, msg: Any, rec_ns: int) -> bool:
    """Append one message through the compiled getters; False if a path fails (then the
    checked path explains)."""
    try:
        t_ns = int(rec_ns) if plan.stamp_getter is None else _stamp_ns(plan.stamp_getter(msg))
        values: list[Any] = []
        for _, get, yaw, is_id, scale in plan.fast:
            v = get(msg)
            if yaw:
                v = _quat_yaw(v)
            if is_id:
                values.append(v.decode() if isinstance(v, bytes) else str(v))
            else:
                values.append(float(v) * scale)
    except (AttributeError, IndexError, TypeError, ValueError):
        return False
    plan.cols["t"].append(t_ns)
    for (col, *_), v in zip(plan.fast, values, strict=True):
        col.append(v)
    for c, v in plan.tm.constants.items():
        plan.cols[c].append(v)
    return True


def _plan(tm: TopicMap, msgtype: str, mapping: BagMap) -> _Plan:
    src = mapping.source
    where = f"topics.{tm.topic}"
    spec = TABLES[tm.table]
    base = DEFAULT_FIELDS.get(msgtype, {})
    if tm.table in base:
        fields = dict(base[tm.table])
    elif base and not tm.fields:
        raise ConfigError(
            f"{src}: topic {tm.topic!r} ({msgtype}): no built-in mapping to table {tm.table!r} "
            f"(built in: {sorted(base)}); give its columns in {where}.fields"
        )
    else:
        fields = {}
    fields.update(tm.fields)
    exprs = {c: _compile(e, f"{where}.fields.{c}", src) for c, e in fields.items() if e}
    for c in tm.constants:
        exprs.pop(c, None)
    missing = [c for c in spec.required if c != "t" and c not in exprs and c not in tm.constants]
    if missing:
        raise ConfigError(
            f"{src}: topic {tm.topic!r} ({msgtype}) -> {tm.table}: no field for column(s) "
            f"{missing}; give them in {where}.fields (message field) or {where}.set (a fixed value)"
        )
    return _Plan(tm, msgtype, exprs, cols={c: [] for c in ["t", *exprs, *tm.constants]})


def read_bag(
    bag: str | Path,
    mapping: BagMap | str | Path,
    *,
    on_progress: ProgressFn | None = None,
) -> Log:
    """Convert the mapped topics of a bag into a :class:`~roboloc.io.log.Log`.

    Parameters
    ----------
    bag : path
        A ROS 1 ``.bag`` file, or a ROS 2 bag folder (``metadata.yaml`` + ``.db3`` or
        ``.mcap``; the storage file itself is accepted too).
    mapping : BagMap or path
        The topic map (:func:`load_bag_map`).
    on_progress : callable, optional
        ``on_progress(messages_done, messages_total)``, every 1,000 messages and at the end.

    Returns
    -------
    Log
        ``meta`` holds ``scenario`` (the map's, else the bag's name), ``simulated = false``,
        the map's ``dims`` / ``tag_height``, ``[source]`` (``kind``, ``bag``, ``t0_ns``,
        ``stamp``, ``topics`` = topic -> table) and ``[dropped]`` (rows left out per table).

    Raises
    ------
    ConfigError
        A topic the bag lacks, a message type that is not the map's ``type``, a field the
        message does not have (each message named by topic and column), a message type
        without definition.
    DataError
        Not a bag; a UWB id that ``[anchors]`` does not list; nothing converted.
    """
    bmap = mapping if isinstance(mapping, BagMap) else load_bag_map(mapping)
    path = Path(bag)
    src = bmap.source
    with _open_reader(path) as (reader, base_kind):
        kind = _kind(path, base_kind)
        by_topic: dict[str, list[Any]] = {}
        for c in reader.connections:
            by_topic.setdefault(c.topic, []).append(c)
        plans: dict[int, _Plan] = {}
        used: list[Any] = []
        for tm in bmap.topics:
            conns = by_topic.get(tm.topic)
            if not conns:
                raise ConfigError(
                    f"{src}: topic {tm.topic!r}: not in bag {path.name}; it has {sorted(by_topic)}"
                )
            for c in conns:
                if tm.msgtype is not None and c.msgtype != tm.msgtype:
                    raise ConfigError(
                        f"{src}: topic {tm.topic!r}: type {tm.msgtype!r} in the map, but the "
                        f"bag records {c.msgtype!r}"
                    )
                plan = _plan(tm, c.msgtype, bmap)
                plans[id(c)] = plan
                used.append(c)
        store = _typestore(reader, kind, bmap, used)
        for c in used:
            if c.msgtype not in store.fielddefs:
                raise ConfigError(
                    f"{src}: topic {c.topic!r}: message type {c.msgtype!r} has no definition in "
                    f'the bag; give its .msg text in [types."{c.msgtype}"]'
                )
        deser = store.deserialize_ros1 if kind == "rosbag1" else store.deserialize_cdr
        total = sum(int(getattr(c, "msgcount", 0) or 0) for c in used)
        done = 0
        for conn, rec_ns, raw in reader.messages(connections=used):
            plan = plans[id(conn)]
            try:
                msg = deser(raw, conn.msgtype)
            except Exception as exc:
                raise DataError(
                    f"{path.name}: topic {conn.topic!r} message {done + 1}: cannot decode as "
                    f"{conn.msgtype}: {exc}; check the definition in [types]"
                ) from exc
            _take(plan, msg, rec_ns, bmap)
            done += 1
            if on_progress is not None and done % 1000 == 0:
                on_progress(done, max(total, done))
        if on_progress is not None:
            on_progress(done, max(total, done))
    return _to_log(path, kind, list(plans.values()), bmap)


def _take(plan: _Plan, msg: Any, rec_ns: int, bmap: BagMap) -> None:
    if plan.checked and _take_fast(plan, msg, rec_ns):
        return
    tm = plan.tm
    stamp = tm.stamp or bmap.stamp
    where = f"topic {tm.topic!r}"
    if stamp == "receive":
        t_ns = int(rec_ns)
    else:
        expr = "header.stamp" if stamp == "header" else stamp
        try:
            t_ns = _stamp_ns(_walk(msg, _compile(expr, "stamp", bmap.source).steps))
        except _BadField as bad:
            hint = (
                ' (this message has no header; set stamp = "receive")' if stamp == "header" else ""
            )
            raise ConfigError(
                f"{bmap.source}: {where} ({plan.msgtype}) stamp {expr!r}: no field "
                f"{bad.step!r}{hint}"
            ) from None
    plan.cols["t"].append(t_ns)
    spec = TABLES[tm.table]
    for col, ex in plan.exprs.items():
        try:
            v = _walk(msg, ex.steps)
        except _BadField as bad:
            have = (
                f"it has fields {bad.have}" if isinstance(bad.have, list) else f"length {bad.have}"
            )
            raise ConfigError(
                f"{bmap.source}: {where} ({plan.msgtype}) field {col!r} = {ex.text!r}: no "
                f"{'index' if isinstance(bad.step, int) else 'field'} {bad.step!r}; {have}"
            ) from None
        if ex.yaw:
            v = _quat_yaw(v)
        if col in spec.ids:
            v = v.decode() if isinstance(v, bytes) else str(v)
            if not plan.checked and not v.strip():
                logger.warning("%s: column %s is empty in the first message", where, col)
        else:
            try:
                v = float(v) * tm.scale.get(col, 1.0)
            except (TypeError, ValueError):
                raise ConfigError(
                    f"{bmap.source}: {where} ({plan.msgtype}) field {col!r} = {ex.text!r}: "
                    f"expected a number, got {type(v).__name__}"
                ) from None
        plan.cols[col].append(v)
    for col, v in tm.constants.items():
        plan.cols[col].append(v)
    if not plan.checked:
        plan.checked = True
        if stamp != "receive":
            expr = "header.stamp" if stamp == "header" else stamp
            plan.stamp_getter = _getter(_compile(expr, "stamp", bmap.source).steps)
        plan.fast = [
            (
                plan.cols[col],
                _getter(ex.steps),
                ex.yaw,
                col in spec.ids,
                tm.scale.get(col, 1.0),
            )
            for col, ex in plan.exprs.items()
        ]


def _to_log(path: Path, kind: str, plans: list[_Plan], bmap: BagMap) -> Log:
    starts = [min(p.cols["t"]) for p in plans if p.cols["t"]]
    if not starts:
        raise DataError(
            f"{path.name}: the mapped topics {[p.tm.topic for p in plans]} hold no message"
        )
    for p in plans:
        t = p.cols["t"]
        if (p.tm.stamp or bmap.stamp) == "header" and len(t) > 1 and max(t) == min(t) == 0:
            raise DataError(
                f"{path.name}: topic {p.tm.topic!r}: every header.stamp is 0 (the publisher does "
                f'not stamp its messages); set stamp = "receive" in [topics."{p.tm.topic}"]'
            )
    t0 = min(starts) if bmap.origin == "first" else 0
    merged: dict[str, dict[str, list[Any]]] = {}
    origin: dict[str, list[str]] = {}
    for p in plans:
        cols = dict(p.cols)
        cols["t"] = [(t - t0) * 1e-9 for t in cols["t"]]
        dst = merged.setdefault(p.tm.table, {})
        n_before = len(dst.get("t", []))
        for c in set(dst) | set(cols):
            if c not in cols or (c not in dst and n_before):
                raise ConfigError(
                    f"{bmap.source}: topics {origin[p.tm.table] + [p.tm.topic]} fill table "
                    f"{p.tm.table!r} with different columns ({sorted(dst)} vs {sorted(cols)})"
                )
            dst.setdefault(c, []).extend(cols[c])
        origin.setdefault(p.tm.table, []).append(p.tm.topic)
    dropped: Dropped = {}
    tables = {
        name: assemble_table(name, cols, dropped, f"{path.name} {origin[name]}")
        for name, cols in merged.items()
    }
    check_anchor_ids(
        tables, bmap.anchors, {k: f"topic(s) {v}" for k, v in origin.items()}, bmap.source
    )
    truth = tables.pop("truth", None)
    meta: dict[str, Any] = {
        "scenario": bmap.meta.get("scenario", path.stem),
        "simulated": False,
        **{k: v for k, v in bmap.meta.items() if k != "scenario"},
        "source": {
            "kind": kind,
            "bag": path.name,
            "t0_ns": int(t0),
            "stamp": bmap.stamp,
            "topics": {p.tm.topic: p.tm.table for p in plans},
        },
    }
    if dropped:
        meta["dropped"] = dropped
    empty_truth = pd.DataFrame({"t": [], "x": [], "y": []})
    return Log(
        meta=meta,
        anchors=bmap.anchors,
        truth=truth if truth is not None else empty_truth,
        tables=dict(sorted(tables.items())),
    )


def convert_bag(
    bag: str | Path,
    mapping: BagMap | str | Path,
    out: str | Path,
    *,
    fmt: Literal["csv", "parquet"] = "csv",
    overwrite: bool = False,
    on_progress: ProgressFn | None = None,
) -> Path:
    """:func:`read_bag` then :func:`~roboloc.io.log.write_log` (atomic, ``overwrite`` policy).

    The output is checked before the bag is read: an existing ``out`` without ``overwrite``
    is refused at once.
    """
    target = Path(out)
    if target.exists() and not overwrite:
        raise ConfigError(f"{target}: already exists; pass --overwrite to replace it")
    log = read_bag(bag, mapping, on_progress=on_progress)
    return write_log(log, target, fmt, overwrite=overwrite)
