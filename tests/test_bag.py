"""``roboloc.io.bag``: real bags written here with ``rosbags`` (ROS 1 .bag, ROS 2 sqlite3 and
mcap) with known contents, converted to a log and compared with the values put in.

The expected tables are built in this file from the generating arrays (not through the
converter's code): times from the stamps minus the first stamp, yaw from the quaternion's
closed form of a pure z rotation, millimetres scaled by hand.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from roboloc.errors import ConfigError, DataError
from roboloc.io import read_log
from roboloc.io.bag import bag_topics, convert_bag, load_bag_map, read_bag

TDOA_MSG = """std_msgs/Header header
uint8 id_a
uint8 id_b
float64 tdoa
float32 quality
"""
RANGE_MM_MSG = """std_msgs/Header header
string anchor
int32 distance_mm
"""

ANCHORS = {"A1": (0.0, 0.0, 2.0), "A2": (5.0, 0.0, 2.0), "A3": (5.0, 4.0, 2.0), "1": (0, 4, 2)}
ANCHORS["2"] = (2.5, 2.0, 2.5)
T0_NS = 1_700_000_000_123_456_789
IMU_COLS = ("ax", "ay", "az", "gx", "gy", "gz")

MAP = """
[bag]
scenario = "bag_test"
dims = 2

[anchors]
A1 = [0.0, 0.0, 2.0]
A2 = [5.0, 0.0, 2.0]
A3 = [5.0, 4.0, 2.0]
1 = [0, 4, 2]
2 = [2.5, 2.0, 2.5]

[types]
"uwb_msgs/msg/Tdoa" = '''
std_msgs/Header header
uint8 id_a
uint8 id_b
float64 tdoa
float32 quality
'''
"uwb_msgs/RangeMm" = '''
std_msgs/Header header
string anchor
int32 distance_mm
'''

[topics."/imu"]
table = "imu"
type = "sensor_msgs/Imu"

[topics."/uwb/range"]
table = "uwb_range"

[topics."/uwb/range_mm"]
table = "uwb_range"
fields = { anchor_id = "anchor", range_m = "distance_mm" }
scale = { range_m = 0.001 }

[topics."/uwb/tdoa"]
table = "uwb_tdoa"
fields = { anchor_a = "id_a", anchor_b = "id_b", tdoa_m = "tdoa" }

[topics."/mocap"]
table = "truth"

[topics."/fix"]
table = "qr"
set = { marker_id = "gnss" }

[topics."/odom"]
table = "odometry"
"""


def _data(seed: int = 7) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    n_imu, n_r, n_t, n_p = 40, 12, 9, 15
    d: dict[str, Any] = {}
    d["imu_t"] = np.arange(n_imu) * 10_000_000  # 100 Hz, ns after T0
    d["imu"] = rng.normal(size=(n_imu, 6))
    d["r_t"] = 5_000_000 + np.arange(n_r) * 50_000_000
    d["r_id"] = [("A1", "A2", "A3")[i % 3] for i in range(n_r)]
    d["r"] = rng.uniform(1.0, 6.0, n_r)
    d["r"][4] = np.inf  # sensor_msgs/Range: +inf = no return -> dropped
    d["rmm_t"] = 7_000_000 + np.arange(5) * 80_000_000
    d["rmm"] = rng.integers(1000, 6000, 5)
    d["td_t"] = 3_000_000 + np.arange(n_t) * 40_000_000
    d["td_ab"] = [(1, 2) if i % 2 else (2, 1) for i in range(n_t)]
    d["td"] = rng.normal(0, 1, n_t)
    d["p_t"] = 1_000_000 + np.arange(n_p) * 30_000_000
    d["p"] = rng.uniform(0, 4, (n_p, 3))
    d["yaw"] = rng.uniform(-3.0, 3.0, n_p)
    d["odom"] = rng.normal(size=(n_p, 2))
    return d


def _stamp(store: Any, ns: int) -> Any:
    ns = T0_NS + int(ns)
    return store.types["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)


def _header(store: Any, ros1: bool, ns: int, frame: str = "map") -> Any:
    kw = {"seq": 0} if ros1 else {}
    return store.types["std_msgs/msg/Header"](stamp=_stamp(store, ns), frame_id=frame, **kw)


def _messages(store: Any, ros1: bool, d: dict[str, Any]) -> list[tuple[str, str, int, Any]]:
    T = store.types
    V3 = T["geometry_msgs/msg/Vector3"]
    Q = T["geometry_msgs/msg/Quaternion"]
    P = T["geometry_msgs/msg/Point"]
    zeros9 = np.zeros(9)
    out: list[tuple[str, str, int, Any]] = []
    for t, v in zip(d["imu_t"], d["imu"], strict=True):
        m = T["sensor_msgs/msg/Imu"](
            header=_header(store, ros1, t, "imu"),
            orientation=Q(x=0.0, y=0.0, z=0.0, w=1.0),
            orientation_covariance=zeros9,
            angular_velocity=V3(x=v[3], y=v[4], z=v[5]),
            angular_velocity_covariance=zeros9,
            linear_acceleration=V3(x=v[0], y=v[1], z=v[2]),
            linear_acceleration_covariance=zeros9,
        )
        out.append(("/imu", "sensor_msgs/msg/Imu", int(t) + 111, m))  # record time != stamp
    for t, aid, r in zip(d["r_t"], d["r_id"], d["r"], strict=True):
        m = T["sensor_msgs/msg/Range"](
            header=_header(store, ros1, t, aid),
            radiation_type=0,
            field_of_view=0.0,
            min_range=0.0,
            max_range=100.0,
            range=r,
        )
        out.append(("/uwb/range", "sensor_msgs/msg/Range", int(t), m))
    for t, mm in zip(d["rmm_t"], d["rmm"], strict=True):
        m = T["uwb_msgs/msg/RangeMm"](
            header=_header(store, ros1, t), anchor="A2", distance_mm=int(mm)
        )
        out.append(("/uwb/range_mm", "uwb_msgs/msg/RangeMm", int(t), m))
    for t, (a, b), v in zip(d["td_t"], d["td_ab"], d["td"], strict=True):
        m = T["uwb_msgs/msg/Tdoa"](
            header=_header(store, ros1, t), id_a=a, id_b=b, tdoa=v, quality=0.5
        )
        out.append(("/uwb/tdoa", "uwb_msgs/msg/Tdoa", int(t), m))
    for t, p, yaw, od in zip(d["p_t"], d["p"], d["yaw"], d["odom"], strict=True):
        q = Q(x=0.0, y=0.0, z=np.sin(yaw / 2), w=np.cos(yaw / 2))
        pose = T["geometry_msgs/msg/Pose"](position=P(x=p[0], y=p[1], z=p[2]), orientation=q)
        out.append(
            (
                "/mocap",
                "geometry_msgs/msg/PoseStamped",
                int(t),
                T["geometry_msgs/msg/PoseStamped"](header=_header(store, ros1, t), pose=pose),
            )
        )
        pwc = T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36))
        out.append(
            (
                "/fix",
                "geometry_msgs/msg/PoseWithCovarianceStamped",
                int(t) + 2_000_000,
                T["geometry_msgs/msg/PoseWithCovarianceStamped"](
                    header=_header(store, ros1, t + 2_000_000), pose=pwc
                ),
            )
        )
        tw = T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](
                linear=V3(x=od[0], y=0.0, z=0.0), angular=V3(x=0.0, y=0.0, z=od[1])
            ),
            covariance=np.zeros(36),
        )
        out.append(
            (
                "/odom",
                "nav_msgs/msg/Odometry",
                int(t) + 4_000_000,
                T["nav_msgs/msg/Odometry"](
                    header=_header(store, ros1, t + 4_000_000),
                    child_frame_id="base",
                    pose=pwc,
                    twist=tw,
                ),
            )
        )
    out.sort(key=lambda m: m[2])
    return out


def _store(ros1: bool) -> Any:
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    store.register(get_types_from_msg(TDOA_MSG, "uwb_msgs/msg/Tdoa"))
    store.register(get_types_from_msg(RANGE_MM_MSG, "uwb_msgs/msg/RangeMm"))
    return store


def write_bag(path: Path, kind: str, d: dict[str, Any], embed_custom: bool = True) -> Path:
    """Write the test messages as ``kind`` = rosbag1 / sqlite3 / mcap."""
    ros1 = kind == "rosbag1"
    store = _store(ros1)
    msgs = _messages(store, ros1, d)
    topics: dict[str, str] = {}
    for topic, msgtype, _, _ in msgs:
        topics.setdefault(topic, msgtype)
    if ros1:
        from rosbags.rosbag1 import Writer as Writer1

        with Writer1(path) as w:
            conns = {t: w.add_connection(t, m, typestore=store) for t, m in topics.items()}
            for topic, msgtype, t, m in msgs:
                w.write(conns[topic], T0_NS + t, store.serialize_ros1(m, msgtype))
        return path
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9 if embed_custom else 8, storage_plugin=plugin) as w:
        conns = {}
        for t, m in topics.items():
            if not embed_custom and m.startswith("uwb_msgs"):
                conns[t] = w.add_connection(t, m, msgdef="", rihs01="RIHS01_" + "0" * 64)
            else:
                conns[t] = w.add_connection(t, m, typestore=store)
        for topic, msgtype, t, m in msgs:
            w.write(conns[topic], T0_NS + t, store.serialize_cdr(m, msgtype))
    return path


@pytest.fixture(scope="module")
def data() -> dict[str, Any]:
    return _data()


@pytest.fixture
def mapfile(tmp_path: Path) -> Path:
    p = tmp_path / "topics.toml"
    p.write_text(MAP, encoding="utf-8")
    return p


def _expected(d: dict[str, Any]) -> dict[str, dict[str, np.ndarray]]:
    t0 = min(d["imu_t"][0], d["r_t"][0], d["td_t"][0], d["p_t"][0], d["rmm_t"][0])
    s = lambda ns: (np.asarray(ns, dtype=np.int64) - t0) * 1e-9  # noqa: E731
    r_t = np.concatenate([d["r_t"], d["rmm_t"]])
    r_v = np.concatenate([d["r"], d["rmm"] * 0.001])
    r_id = np.asarray(list(d["r_id"]) + ["A2"] * len(d["rmm_t"]), dtype=object)
    keep = np.isfinite(r_v)
    order = np.argsort(r_t[keep], kind="stable")
    yaw = d["yaw"]
    return {
        "imu": {
            "t": s(d["imu_t"]),
            **{c: d["imu"][:, i] for i, c in enumerate(IMU_COLS)},
        },
        "uwb_range": {
            "t": s(r_t[keep][order]),
            "anchor_id": r_id[keep][order],
            "range_m": r_v[keep][order],
        },
        "uwb_tdoa": {
            "t": s(d["td_t"]),
            "anchor_a": np.asarray([str(a) for a, _ in d["td_ab"]], dtype=object),
            "anchor_b": np.asarray([str(b) for _, b in d["td_ab"]], dtype=object),
            "tdoa_m": d["td"],
        },
        "truth": {
            "t": s(d["p_t"]),
            "x": d["p"][:, 0],
            "y": d["p"][:, 1],
            "z": d["p"][:, 2],
            "yaw": yaw,
        },
        "qr": {
            "t": s(d["p_t"] + 2_000_000),
            "marker_id": np.asarray(["gnss"] * len(yaw), dtype=object),
            "x": d["p"][:, 0],
            "y": d["p"][:, 1],
        },
        "odometry": {"t": s(d["p_t"] + 4_000_000), "v": d["odom"][:, 0], "omega": d["odom"][:, 1]},
    }


def _compare(log: Any, d: dict[str, Any]) -> None:
    exp = _expected(d)
    for name, cols in exp.items():
        got = log[name]
        assert list(got.columns) == list(cols), name
        for c, v in cols.items():
            g = got[c].to_numpy()
            if v.dtype == object:
                assert g.tolist() == v.tolist(), (name, c)
            elif c == "t":
                np.testing.assert_allclose(g, v, rtol=0, atol=1e-12, err_msg=f"{name}.{c}")
            elif c == "range_m":  # sensor_msgs/Range.range is float32: 2^-24 relative
                np.testing.assert_allclose(g, v, rtol=2**-23, atol=0, err_msg=f"{name}.{c}")
            else:  # float64 fields: bit-exact; yaw from the quaternion to rounding
                np.testing.assert_allclose(g, v, rtol=1e-13, atol=1e-13, err_msg=f"{name}.{c}")
    assert log.anchors["anchor_id"].tolist() == list(ANCHORS)
    assert log.meta["dropped"]["uwb_range"]["nonfinite"] == 1


@pytest.mark.parametrize("kind", ["rosbag1", "sqlite3", "mcap"])
def test_bag_roundtrip_every_storage(
    kind: str, tmp_path: Path, data: dict[str, Any], mapfile: Path
) -> None:
    bag = write_bag(tmp_path / ("b.bag" if kind == "rosbag1" else "b2"), kind, data)
    seen: list[tuple[int, int]] = []
    out = convert_bag(bag, mapfile, tmp_path / "log", on_progress=lambda a, b: seen.append((a, b)))
    log = read_log(out)
    _compare(log, data)
    assert log.meta["scenario"] == "bag_test"
    assert log.meta["dims"] == 2
    assert log.meta["source"]["kind"] == ("rosbag1" if kind == "rosbag1" else f"rosbag2-{kind}")
    t0 = min(data["imu_t"][0], data["r_t"][0], data["td_t"][0], data["p_t"][0])
    assert log.meta["source"]["t0_ns"] == T0_NS + t0
    n_msgs = sum(len(data[k]) for k in ("imu_t", "r_t", "rmm_t", "td_t")) + 3 * len(data["p_t"])
    assert seen[-1] == (n_msgs, n_msgs)
    for p in out.iterdir():
        assert p.stat().st_mode & 0o777 == 0o644, p


def test_custom_type_from_the_map_when_the_bag_has_no_definition(
    tmp_path: Path, data: dict[str, Any], mapfile: Path
) -> None:
    """ROS 2 format 8 sqlite3 bag without the custom .msg: the map's [types] decode it."""
    bag = write_bag(tmp_path / "b8", "sqlite3", data, embed_custom=False)
    from rosbags.rosbag2 import Reader

    with Reader(bag) as r:  # the bag really lacks the definition
        assert all(not c.msgdef.data for c in r.connections if c.msgtype.startswith("uwb_msgs"))
    _compare(read_bag(bag, mapfile), data)
    no_types = MAP.split("[types]")[0] + "[topics" + MAP.split("[topics", 1)[1]
    (tmp_path / "nt.toml").write_text(no_types, encoding="utf-8")
    with pytest.raises(ConfigError, match=r"message type 'uwb_msgs/msg/(Tdoa|RangeMm)' has no"):
        read_bag(bag, tmp_path / "nt.toml")


def test_receive_stamp_and_absolute_origin(tmp_path: Path, data: dict[str, Any]) -> None:
    bag = write_bag(tmp_path / "b.bag", "rosbag1", data)
    m = tmp_path / "m.toml"
    m.write_text(
        '[bag]\norigin = "absolute"\n[topics."/imu"]\ntable = "imu"\nstamp = "receive"\n',
        encoding="utf-8",
    )
    log = read_bag(bag, m)
    exp = (T0_NS + data["imu_t"] + 111) * 1e-9
    np.testing.assert_allclose(log["imu"]["t"].to_numpy(), exp, rtol=0, atol=1e-6)
    assert log.meta["source"]["t0_ns"] == 0
    assert bag_topics(bag)[0].topic == "/fix"
    assert {t.topic: t.count for t in bag_topics(bag)}["/imu"] == len(data["imu_t"])


def _map_with(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "bad.toml"
    p.write_text(text, encoding="utf-8")
    return p


@pytest.mark.parametrize(
    ("text", "pattern"),
    [
        (
            '[bag]\nstampp = "header"\n[topics."/imu"]\ntable="imu"\n',
            r"key 'bag\.stampp': unknown key",
        ),
        (
            '[topics."/imu"]\ntable = "imu"\nfeilds = {}\n',
            r"key 'topics\./imu\.feilds': unknown key",
        ),
        ('[topics."/imu"]\ntable = "imus"\n', r"key 'topics\./imu\.table': expected one of"),
        (
            '[topics."/imu"]\ntable = "imu"\nfields = { ax2 = "a" }\n',
            r"'topics\./imu\.fields\.ax2': unknown column",
        ),
        ('[topics."/imu"]\ntable = "imu"\nfields = { ax = "a..b" }\n', r"not a dotted path"),
        ('[types]\n"a/msg/B" = "flot64 x y z"\n[topics."/imu"]\ntable="imu"\n', r"types\.a/msg/B"),
        ('extra = 1\n[topics."/imu"]\ntable="imu"\n', r"key 'extra': unknown key"),
        ("[bag]\n", r"no topic to convert"),
    ],
)
def test_map_file_is_strict(tmp_path: Path, text: str, pattern: str) -> None:
    with pytest.raises(ConfigError, match=pattern) as info:
        load_bag_map(_map_with(tmp_path, text))
    assert "\n" not in str(info.value)
    assert "bad.toml" in str(info.value)


@pytest.mark.parametrize(
    ("text", "pattern", "error"),
    [
        (
            '[topics."/nope"]\ntable = "imu"\n',
            r"topic '/nope': not in bag b\.bag; it has \[",
            ConfigError,
        ),
        (
            '[topics."/imu"]\ntable = "imu"\nfields = { ax = "linear_acceleration.q" }\n',
            r"topic '/imu' \(sensor_msgs/msg/Imu\) field 'ax' = 'linear_acceleration\.q': "
            r"no field 'q'",
            ConfigError,
        ),
        (
            '[topics."/imu"]\ntable = "imu"\ntype = "sensor_msgs/Range"\n',
            r"type 'sensor_msgs/msg/Range' in the map",
            ConfigError,
        ),
        (
            '[topics."/imu"]\ntable = "odometry"\n',
            r"no built-in mapping to table 'odometry'",
            ConfigError,
        ),
        (
            '[topics."/uwb/tdoa"]\ntable = "uwb_tdoa"\n'
            'fields = { anchor_a = "id_a", tdoa_m = "tdoa" }\n',
            r"no field for column\(s\) \['anchor_b'\]",
            ConfigError,
        ),
        (
            '[topics."/uwb/range"]\ntable = "uwb_range"\n',
            r"names anchor 'A\d'.*\[anchors\] does not list",
            DataError,
        ),
    ],
)
def test_bad_topic_or_field_one_line(
    tmp_path: Path, data: dict[str, Any], text: str, pattern: str, error: type
) -> None:
    bag = write_bag(tmp_path / "b.bag", "rosbag1", data)
    with pytest.raises(error, match=pattern) as info:
        read_bag(bag, _map_with(tmp_path, text))
    assert "\n" not in str(info.value)


def test_not_a_bag_and_overwrite(tmp_path: Path, data: dict[str, Any], mapfile: Path) -> None:
    junk = tmp_path / "x.bag"
    junk.write_bytes(b"not a bag")
    with pytest.raises(DataError, match="not a readable ROS bag"):
        read_bag(junk, mapfile)
    bag = write_bag(tmp_path / "b.bag", "rosbag1", data)
    out = tmp_path / "log"
    convert_bag(bag, mapfile, out)
    with pytest.raises(ConfigError, match="--overwrite"):
        convert_bag(bag, mapfile, out)
    convert_bag(bag, mapfile, out, overwrite=True, fmt="parquet")
    assert (out / "imu.parquet").is_file() and not (out / "imu.csv").exists()
    _compare(read_log(out), data)


def test_cli_convert_bag_lists_topics_and_converts(
    tmp_path: Path, data: dict[str, Any], mapfile: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from roboloc.cli.main import main

    bag = write_bag(tmp_path / "b2", "mcap", data)
    assert main(["convert", "bag", str(bag)]) == 0
    listing = capsys.readouterr().out
    rows = {ln.split()[0]: ln.split()[1:] for ln in listing.splitlines()[1:]}
    assert rows["/uwb/tdoa"] == ["uwb_msgs/msg/Tdoa", str(len(data["td_t"]))]
    assert rows["/imu"] == ["sensor_msgs/msg/Imu", str(len(data["imu_t"]))]
    out = tmp_path / "log"
    assert main(["convert", "bag", str(bag), "--map", str(mapfile), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert f"wrote log {out}" in text and "uwb_range: left out {'nonfinite': 1" in text
    _compare(read_log(out), data)
    assert main(["convert", "bag", str(bag), "--map", str(mapfile), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "--overwrite" in err and err.count("\n") == 1
    bad = tmp_path / "bad.toml"
    bad.write_text('[topics."/imu"]\ntable = "imu"\nfields = { ax = "nope" }\n', encoding="utf-8")
    assert main(["convert", "bag", str(bag), "--map", str(bad), "--out", str(tmp_path / "x")]) == 1
    err = capsys.readouterr().err
    assert "topic '/imu'" in err and "field 'ax'" in err and err.count("\n") == 1
    assert not (tmp_path / "x").exists()


def test_the_documented_maps_are_valid(tmp_path: Path) -> None:
    """Every TOML example of docs/convert.md parses with the strict readers."""
    import re
    import tomllib

    from conftest import REPO
    from roboloc.io.bag import parse_bag_map
    from roboloc.io.csvmap import parse_column_map

    text = (REPO / "docs" / "convert.md").read_text(encoding="utf-8")
    blocks = re.findall(r"```toml\n(.*?)```", text, flags=re.S)
    assert len(blocks) == 4
    for i, block in enumerate(blocks):
        data = tomllib.loads(block)
        if "filter" in data:  # the documented run configuration of a converted dataset
            from roboloc.experiments.realdata import util_flight_config
            from roboloc.pipeline import RunConfig

            run_toml = tmp_path / f"run{i}.toml"
            run_toml.write_text(block, encoding="utf-8")
            assert RunConfig.load(run_toml).to_dict()["motion"]["kind"] == "inertial3d"
            # it is what util_flight_config() builds, key for key
            ref = util_flight_config().to_dict()

            def same(doc: dict[str, Any], code: dict[str, Any], at: str) -> None:
                for k, v in doc.items():
                    if isinstance(v, dict):
                        same(v, code[k], f"{at}{k}.")
                    else:
                        assert code[k] == v, f"docs/convert.md {at}{k} = {v!r}, code {code[k]!r}"

            same(data, ref, "")
        elif "tables" in data:
            parse_column_map(data, "convert.md")
        else:
            parse_bag_map(data, "convert.md")


@pytest.mark.parametrize("storage", ["mcap", "sqlite3", "rosbag1"])
def test_export_then_read_back_is_the_log(
    storage: str, tmp_path: Path, data: dict[str, Any], mapfile: Path
) -> None:
    """log -> export_bag -> read_bag with export_map's map gives the log back (t to 1 ns,
    float32 Range.range to float32 precision, everything else exact), custom tables included."""
    from roboloc.io import Log
    from roboloc.io.bag_export import export_bag, export_map

    src = read_bag(write_bag(tmp_path / "b.bag", "rosbag1", data), mapfile)
    n = 6
    extra = {
        "wheels": pd.DataFrame(
            {"t": np.arange(n) * 0.1, "v_left": np.linspace(0, 1, n), "v_right": np.ones(n)}
        ),
        "rssi": pd.DataFrame(
            {
                "t": np.arange(n) * 0.2,
                "beacon_id": [f"B{i % 2}" for i in range(n)],
                "rssi_dbm": -60.0 - np.arange(n),
            }
        ),
        "baro": pd.DataFrame({"t": np.arange(n) * 0.3 + 0.05, "height_m": 100.0 + np.arange(n)}),
    }
    anchors = src.anchors.assign(kind=["uwb"] * len(src.anchors))
    log = Log(
        meta={"scenario": "x", "dims": 2},
        anchors=anchors,
        truth=src.truth,
        tables={**src.tables, **extra},
    )
    out = tmp_path / ("e.bag" if storage == "rosbag1" else "e")
    export_bag(log, out, storage=storage)  # type: ignore[arg-type]
    m = tmp_path / "e.topics.toml"
    m.write_text(export_map(log), encoding="utf-8")
    back = read_bag(out, m)
    assert back.meta["source"]["kind"] == (
        storage if storage == "rosbag1" else f"rosbag2-{storage}"
    )
    assert set(back.all_tables()) == set(log.all_tables())
    for name, df in log.all_tables().items():
        g = back[name]
        assert list(g.columns) == list(df.columns), name
        for c in df.columns:
            if c in ("anchor_id", "anchor_a", "anchor_b", "marker_id", "beacon_id", "kind"):
                assert g[c].astype(str).tolist() == df[c].astype(str).tolist(), (name, c)
            elif c == "t":
                np.testing.assert_allclose(g[c], df[c], rtol=0, atol=1e-9, err_msg=name)
            elif c == "range_m":
                np.testing.assert_allclose(g[c], df[c], rtol=2**-23, atol=0)
            else:
                np.testing.assert_allclose(
                    g[c], df[c], rtol=1e-15, atol=1e-15, err_msg=f"{name}.{c}"
                )
    for p in out.rglob("*") if out.is_dir() else [out]:
        assert p.stat().st_mode & 0o777 == (0o755 if p.is_dir() else 0o644), p
    with pytest.raises(ConfigError, match="--overwrite"):
        export_bag(log, out, storage=storage)  # type: ignore[arg-type]


def test_cli_to_bag_then_convert_bag(tmp_path: Path, data: dict[str, Any], mapfile: Path) -> None:
    from roboloc.cli.main import main

    src = tmp_path / "src"
    convert_bag(write_bag(tmp_path / "b.bag", "rosbag1", data), mapfile, src)
    bag = tmp_path / "lab_bag"
    assert main(["convert", "to-bag", str(src), "--out", str(bag)]) == 0
    assert (tmp_path / "lab_bag.topics.toml").is_file()
    out = tmp_path / "again"
    assert (
        main(
            [
                "convert",
                "bag",
                str(bag),
                "--map",
                str(tmp_path / "lab_bag.topics.toml"),
                "--out",
                str(out),
            ]
        )
        == 0
    )
    a, b = read_log(src), read_log(out)
    for name, df in a.all_tables().items():
        assert len(b[name]) == len(df), name
    assert main(["convert", "to-bag", str(src), "--out", str(bag)]) == 1
    assert (
        main(["convert", "to-bag", str(src), "--out", str(tmp_path / "x"), "--storage", "zip"]) == 2
    )


def test_sigma_column_from_a_custom_field_and_through_export(
    tmp_path: Path, data: dict[str, Any], mapfile: Path
) -> None:
    """Per-measurement sigma (a UWB quality figure) once the log format has the column."""
    from roboloc.io import TABLES
    from roboloc.io.bag_export import export_bag, export_map

    assert "sigma" in TABLES["uwb_tdoa"].columns and "sigma" in TABLES["uwb_range"].columns
    text = mapfile.read_text(encoding="utf-8").replace(
        'tdoa_m = "tdoa" }', 'tdoa_m = "tdoa", sigma = "quality" }'
    )
    m = tmp_path / "sigma.toml"
    m.write_text(text, encoding="utf-8")
    log = read_bag(write_bag(tmp_path / "b.bag", "rosbag1", data), m)
    np.testing.assert_array_equal(log["uwb_tdoa"]["sigma"].to_numpy(), 0.5)  # float32 0.5 exact
    ranges = log["uwb_range"].assign(sigma=0.1 + 0.01 * np.arange(len(log["uwb_range"])))
    log = type(log)(log.meta, log.anchors, log.truth, {**log.tables, "uwb_range": ranges})
    export_bag(log, tmp_path / "s", storage="mcap")
    (tmp_path / "s.toml").write_text(export_map(log), encoding="utf-8")
    back = read_bag(tmp_path / "s", tmp_path / "s.toml")
    np.testing.assert_array_equal(back["uwb_range"]["sigma"].to_numpy(), ranges["sigma"].to_numpy())
    np.testing.assert_array_equal(
        back["uwb_range"]["range_m"].to_numpy(), ranges["range_m"].to_numpy()
    )


def test_ros2_storage_file_path_is_accepted(
    tmp_path: Path, data: dict[str, Any], mapfile: Path
) -> None:
    bag = write_bag(tmp_path / "b2", "sqlite3", data)
    (db3,) = bag.glob("*.db3")
    _compare(read_bag(db3, mapfile), data)
    with pytest.raises(DataError, match="bag not found"):
        read_bag(tmp_path / "missing", mapfile)


def test_init_map_is_a_valid_starting_point(
    tmp_path: Path, data: dict[str, Any], capsys: pytest.CaptureFixture[str]
) -> None:
    """--init-map: built-in types mapped (pose named /mocap -> truth, the other -> qr), custom
    ones listed in comments with their fields; with the anchors added it converts."""
    from roboloc.cli.main import main

    bag = write_bag(tmp_path / "b2", "sqlite3", data)
    m = tmp_path / "start.toml"
    assert main(["convert", "bag", str(bag), "--init-map", str(m)]) == 0
    text = m.read_text(encoding="utf-8")
    assert '# fields = { COLUMN = "FIELD" }  # its fields: id_a, id_b, tdoa, quality' in text
    bmap = load_bag_map(m)
    assert {t.topic: t.table for t in bmap.topics} == {
        "/fix": "qr",
        "/imu": "imu",
        "/mocap": "truth",
        "/odom": "odometry",
        "/uwb/range": "uwb_range",
    }
    anchors = "\n".join(f"{k} = {list(v)}" for k, v in ANCHORS.items())
    m.write_text(text.replace("# A1 = [0.0, 0.0, 2.0]", anchors), encoding="utf-8")
    log = read_bag(bag, m)
    exp = _expected(data)
    np.testing.assert_array_equal(log["imu"]["ax"].to_numpy(), exp["imu"]["ax"])
    np.testing.assert_array_equal(log.truth["x"].to_numpy(), exp["truth"]["x"])
    assert log["qr"]["marker_id"].tolist() == ["map"] * len(exp["qr"]["x"])  # header.frame_id
    assert main(["convert", "bag", str(bag), "--init-map", str(m)]) == 1  # exists
    assert "--overwrite" in capsys.readouterr().err


def test_unstamped_messages_ask_for_receive_time(tmp_path: Path) -> None:
    from rosbags.rosbag2 import Writer

    store = _store(False)
    T = store.types
    with Writer(tmp_path / "b", version=9) as w:
        c = w.add_connection("/uwb/range", "sensor_msgs/msg/Range", typestore=store)
        for i in range(3):
            m = T["sensor_msgs/msg/Range"](
                header=T["std_msgs/msg/Header"](
                    stamp=T["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id="A1"
                ),
                radiation_type=0,
                field_of_view=0.0,
                min_range=0.0,
                max_range=9.0,
                range=1.0 + i,
            )
            w.write(
                c, 5_000_000_000 + i * 100_000_000, store.serialize_cdr(m, "sensor_msgs/msg/Range")
            )
    m = tmp_path / "m.toml"
    m.write_text(
        '[anchors]\nA1 = [0, 0, 0]\n[topics."/uwb/range"]\ntable = "uwb_range"\n', encoding="utf-8"
    )
    with pytest.raises(DataError, match=r"every header\.stamp is 0.*stamp = \"receive\""):
        read_bag(tmp_path / "b", m)
    m.write_text(m.read_text() + 'stamp = "receive"\n', encoding="utf-8")
    log = read_bag(tmp_path / "b", m)
    np.testing.assert_allclose(log["uwb_range"]["t"], [0.0, 0.1, 0.2], atol=1e-12)
    np.testing.assert_array_equal(log["uwb_range"]["range_m"], [1.0, 2.0, 3.0])
