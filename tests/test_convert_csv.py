"""``roboloc convert csv``: a generic CSV export with a column map -> a roboloc log.

The export is generated here from known arrays (a mixed file: truth rows and UWB rows told
apart by a ``kind`` column, ranges one column per anchor in millimetres, times in ms); the
converted tables are compared with the arrays, reshaped by hand.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from roboloc.cli.main import main
from roboloc.errors import ConfigError, DataError
from roboloc.io import read_log
from roboloc.io.csvmap import convert_csv, load_column_map, read_csv_log

MAP = """
[csv]
time_unit = "ms"

[meta]
scenario = "csv_test"
dims = 2

[anchors]
A1 = [0.0, 0.0, 2.0]
A2 = [6.0, 0.0, 2.0]
A3 = [6.0, 5.0]

[tables.truth]
t = "stamp_ms"
x = "px"
y = "py"
where = { kind = "pose" }

[tables.uwb_range]
t = "stamp_ms"
wide = { A1 = "d1_mm", A2 = "d2_mm", A3 = "d3_mm" }
scale = { range_m = 0.001 }
where = { kind = "uwb" }

[tables.odometry]
t = "stamp_ms"
v = "speed"
omega = "yaw_rate"
where = { kind = "pose" }
"""


def _export(path: Path, seed: int = 3) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    n_pose, n_uwb = 20, 15
    tp = 1000 + 50 * np.arange(n_pose)
    tu = 1010 + 60 * np.arange(n_uwb)
    xy = rng.uniform(0, 5, (n_pose, 2))
    od = rng.normal(size=(n_pose, 2))
    d = rng.integers(500, 7000, (n_uwb, 3)).astype(float)
    missing = np.zeros_like(d, dtype=bool)
    missing[2, 1] = missing[7, 0] = missing[7, 2] = True
    lines = ["kind,stamp_ms,px,py,speed,yaw_rate,d1_mm,d2_mm,d3_mm"]
    rows = []
    for i in range(n_pose):
        rows.append(
            (
                tp[i],
                "pose,"
                + ",".join([str(tp[i]), *(repr(float(v)) for v in (*xy[i], *od[i]))])
                + ",,,",
            )
        )
    for i in range(n_uwb):
        cells = ["" if missing[i, j] else f"{d[i, j]:.0f}" for j in range(3)]
        rows.append((tu[i], f"uwb,{tu[i]},,,,," + ",".join(cells)))
    rows.sort(key=lambda r: r[0])
    lines += [r[1] for r in rows]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return {"tp": tp, "tu": tu, "xy": xy, "od": od, "d": d, "missing": missing}


@pytest.fixture
def files(tmp_path: Path) -> tuple[Path, Path, dict[str, np.ndarray]]:
    m = tmp_path / "columns.toml"
    m.write_text(MAP, encoding="utf-8")
    f = tmp_path / "export.csv"
    return f, m, _export(f)


def test_csv_export_converts_to_the_known_tables(files, tmp_path: Path) -> None:
    f, m, d = files
    out = convert_csv(f, m, tmp_path / "log")
    log = read_log(out)
    t0 = min(d["tp"][0], d["tu"][0])
    np.testing.assert_allclose(log.truth["t"], (d["tp"] - t0) * 1e-3, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(log.truth[["x", "y"]].to_numpy(), d["xy"])
    np.testing.assert_array_equal(log["odometry"][["v", "omega"]].to_numpy(), d["od"])
    # ranges: one row per non-empty cell, sorted by time (stable: A1, A2, A3 within an epoch)
    exp_t, exp_id, exp_r = [], [], []
    for i, t in enumerate(d["tu"]):
        for j, aid in enumerate(("A1", "A2", "A3")):
            if not d["missing"][i, j]:
                exp_t.append((t - t0) * 1e-3)
                exp_id.append(aid)
                exp_r.append(d["d"][i, j] * 0.001)
    r = log["uwb_range"]
    np.testing.assert_allclose(r["t"], exp_t, rtol=0, atol=1e-12)
    assert r["anchor_id"].tolist() == exp_id
    np.testing.assert_allclose(r["range_m"], exp_r, rtol=1e-15)
    assert log.anchors["anchor_id"].tolist() == ["A1", "A2", "A3"]
    assert log.anchors["z"].tolist() == [2.0, 2.0, 0.0]
    assert log.meta["scenario"] == "csv_test" and log.meta["dims"] == 2
    assert log.meta["source"]["t0_s"] == pytest.approx(t0 * 1e-3)
    assert "dropped" not in log.meta


def test_cli_convert_csv(files, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f, m, _ = files
    out = tmp_path / "cli_log"
    assert main(["convert", "csv", str(f), "--map", str(m), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert f"wrote log {out}" in text and "uwb_range 42" in text
    lib = read_csv_log(f, m)
    got = read_log(out)
    for name, df in lib.all_tables().items():
        assert got[name].astype(str).equals(df.astype(str)), name
    assert main(["convert", "csv", str(f), "--map", str(m), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "--overwrite" in err and err.count("\n") == 1
    argv = ["convert", "csv", str(f), "--map", str(m), "--out", str(out), "--overwrite"]
    assert main([*argv, "--format", "parquet"]) == 0
    assert (out / "truth.parquet").is_file()


@pytest.mark.parametrize(
    ("text", "pattern"),
    [
        (
            "[csv]\ntime_units = 's'\n[tables.truth]\nt='a'\nx='b'\ny='c'\n",
            r"'csv\.time_units': unknown key",
        ),
        ("[tables.truth]\nt='a'\nx='b'\ny='c'\nyaw2='d'\n", r"'tables\.truth\.yaw2': unknown key"),
        ("[tables.truths]\nt='a'\n", r"'tables\.truths': unknown table"),
        ("[tables.truth]\nt='a'\nx='b'\n", r"no source for column\(s\) \['y'\]"),
        ("[tables.imu]\nax='a'\n", r"'tables\.imu\.t': missing"),
        (
            "[csv]\ntime_unit='h'\n[tables.truth]\nt='a'\nx='b'\ny='c'\n",
            r"'csv\.time_unit': expected one of",
        ),
        (
            "[tables.truth]\nt='a'\nx='b'\ny='c'\nwide={A1='d'}\n",
            r"'tables\.truth\.wide': only for",
        ),
    ],
)
def test_column_map_is_strict(tmp_path: Path, text: str, pattern: str) -> None:
    p = tmp_path / "bad.toml"
    p.write_text(text, encoding="utf-8")
    with pytest.raises(ConfigError, match=pattern) as info:
        load_column_map(p)
    assert "bad.toml" in str(info.value) and "\n" not in str(info.value)


def test_bad_column_and_bad_cell_are_named(files, tmp_path: Path) -> None:
    f, m, _ = files
    bad = tmp_path / "bad.toml"
    bad.write_text(MAP.replace('x = "px"', 'x = "pos_x"'), encoding="utf-8")
    with pytest.raises(
        ConfigError, match=r"key 'tables\.truth\.x': column 'pos_x' not in export\.csv"
    ):
        read_csv_log(f, bad)
    lines = f.read_text(encoding="utf-8").splitlines()
    lines[3] = lines[3].replace(lines[3].split(",")[2], "abc", 1)  # row 4 is a pose row
    assert lines[3].startswith("pose")
    f.write_text("\n".join(lines) + "\n", encoding="utf-8")
    with pytest.raises(
        DataError, match=r"export\.csv row 4 column 'px': expected a number, got 'abc'"
    ):
        read_csv_log(f, m)
    nomap = tmp_path / "noanchor.toml"
    nomap.write_text(MAP.replace("A3 = [6.0, 5.0]\n", ""), encoding="utf-8")
    _export(f)
    with pytest.raises(DataError, match=r"names anchor 'A3'"):
        read_csv_log(f, nomap)


def test_headerless_iso_times_and_dropped_rows(tmp_path: Path) -> None:
    f = tmp_path / "x.csv"
    f.write_text(
        "# exported by a logger\n"
        "2024-05-01T10:00:00.000Z;1.5;2.0\n"
        "2024-05-01T10:00:00.250Z;1.6;nan\n"
        "2024-05-01T10:00:00.250Z;1.7;2.2\n"
        "2024-05-01T10:00:00.500Z;1.8;2.3\n",
        encoding="utf-8",
    )
    m = tmp_path / "m.toml"
    m.write_text(
        '[csv]\nheader = false\ndelimiter = ";"\ncomment = "#"\ntime_unit = "iso"\n'
        "[tables.truth]\nt = 0\nx = 1\ny = 2\n",
        encoding="utf-8",
    )
    log = read_csv_log(f, m)
    # the NaN row is left out, so the second 0.25 s row is no longer a repeat
    np.testing.assert_allclose(log.truth["t"], [0.0, 0.25, 0.5], atol=1e-9)
    assert log.truth["x"].tolist() == [1.5, 1.7, 1.8]
    assert log.meta["dropped"] == {"truth": {"nonfinite": 1, "repeated_t": 0}}


def test_one_file_per_sensor(tmp_path: Path) -> None:
    """Tables may come from other files beside the converted one (``file = ...``)."""
    (tmp_path / "pose.csv").write_text("time,x,y\n0.5,1.0,2.0\n1.0,1.5,2.5\n", encoding="utf-8")
    (tmp_path / "imu.csv").write_text(
        "time,ax,ay,az,gx,gy,gz\n0.25,0,0,9.8,0,0,0.1\n0.75,0.1,0,9.8,0,0,0.2\n", encoding="utf-8"
    )
    m = tmp_path / "m.toml"
    m.write_text(
        "[tables.truth]\nt='time'\nx='x'\ny='y'\n"
        "[tables.imu]\nfile='imu.csv'\nt='time'\nax='ax'\nay='ay'\naz='az'\ngx='gx'\ngy='gy'\ngz='gz'\n",
        encoding="utf-8",
    )
    log = read_csv_log(tmp_path / "pose.csv", m)
    np.testing.assert_array_equal(log.truth["t"], [0.25, 0.75])  # t0 = first row of any file
    np.testing.assert_array_equal(log["imu"]["gz"], [0.1, 0.2])
    assert log.meta["source"]["files"] == ["imu.csv", "pose.csv"]
    m.write_text(m.read_text().replace("imu.csv", "nope.csv"), encoding="utf-8")
    with pytest.raises(ConfigError, match=r"key 'tables\.imu\.file': .*nope\.csv: file not found"):
        read_csv_log(tmp_path / "pose.csv", m)
