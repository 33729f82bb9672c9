"""Log format: round trips, determinism, strict validation with file / row / column, atomicity,
and the TOML writer (checked against the standard library's reader)."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import roboloc.io.log as logmod
from roboloc.errors import ConfigError, DataError, TimeOrderError
from roboloc.io import Log, read_log, toml_dumps, write_log


def make_log() -> Log:
    """A small log with every table kind; values chosen to stress float round trips."""
    rng = np.random.default_rng(3)
    t = np.arange(6) / 10.0
    anchors = pd.DataFrame(
        {
            "anchor_id": ["A1", "A2", "A3", "A4"],
            "x": [4.346, 8.692, 4.346, 0.0],
            "y": [0.0, 2.933, 5.866, 2.933],
            "z": [2.0, 2.0, 2.0, 2.0],
        }
    )
    truth = pd.DataFrame(
        {
            "t": t,
            "x": rng.random(6),
            "y": rng.random(6) * 1e-300,
            "z": np.full(6, 1 / 3),
            "yaw": rng.normal(size=6),
        }
    )
    tr = np.repeat(t, 2)
    tables = {
        "truth_clean": truth.copy(),
        "uwb_range": pd.DataFrame(
            {"t": tr, "anchor_id": ["A1", "A2"] * 6, "range_m": rng.random(12) * 7}
        ),
        "uwb_tdoa": pd.DataFrame(
            {
                "t": tr,
                "anchor_a": ["A1"] * 12,
                "anchor_b": ["A2", "A3"] * 6,
                "tdoa_m": rng.normal(size=12),
            }
        ),
        "imu": pd.DataFrame(
            {"t": t, **{c: rng.normal(size=6) for c in ("ax", "ay", "az", "gx", "gy", "gz")}}
        ),
        "odometry": pd.DataFrame({"t": t, "v": rng.random(6), "omega": rng.normal(size=6)}),
        "wheels": pd.DataFrame({"t": t, "v_left": rng.random(6), "v_right": rng.random(6)}),
        "qr": pd.DataFrame(
            {"t": [0.1, 0.4], "marker_id": ["QR0", "Q,1"], "x": [1.0, 2.0], "y": [3.0, 4.0]}
        ),
        "rssi": pd.DataFrame(
            {"t": tr, "beacon_id": ["B1", "B2"] * 6, "rssi_dbm": -60 + rng.normal(size=12)}
        ),
        "baro": pd.DataFrame({"t": t, "height_m": 0.3 + rng.normal(size=6) * 0.1}),
    }
    meta = {"scenario": "unit", "seed": 3, "units": {"t": "s"}}
    return Log(meta=meta, anchors=anchors, truth=truth, tables=tables)


def _written(tmp_path: Path, fmt: str = "csv") -> Path:
    return write_log(make_log(), tmp_path / "log", fmt=fmt)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------- round trip


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_round_trip_is_exact(tmp_path: Path, fmt: str) -> None:
    log = make_log()
    back = read_log(write_log(log, tmp_path / "log", fmt=fmt))  # type: ignore[arg-type]
    assert set(back.tables) == set(log.tables)
    for name, df in log.all_tables().items():
        got = back[name]
        assert list(got.columns) == list(df.columns), name
        for c in df.columns:
            if df[c].dtype == object or pd.api.types.is_string_dtype(df[c].dtype):
                assert [str(v) for v in got[c]] == [str(v) for v in df[c]]
            else:  # bit-exact floats
                a = np.asarray(df[c], dtype=np.float64)
                b = np.asarray(got[c], dtype=np.float64)
                assert a.tobytes() == b.tobytes(), (name, c)
    assert back.meta["scenario"] == "unit" and back.meta["seed"] == 3
    assert back.meta["format_version"] == 1 and back.meta["roboloc_version"]
    # the read-back log equals itself written again
    again = read_log(write_log(back, tmp_path / "again", fmt=fmt))  # type: ignore[arg-type]
    assert again.equals(back)


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_identical_inputs_give_identical_bytes(tmp_path: Path, fmt: str) -> None:
    a = write_log(make_log(), tmp_path / "a", fmt=fmt)  # type: ignore[arg-type]
    b = write_log(make_log(), tmp_path / "b", fmt=fmt)  # type: ignore[arg-type]
    fa = sorted(p.name for p in a.iterdir())
    assert fa == sorted(p.name for p in b.iterdir())
    for name in fa:
        assert (a / name).read_bytes() == (b / name).read_bytes(), name


def test_csv_floats_are_shortest_repr(tmp_path: Path) -> None:
    log = make_log()
    d = write_log(log, tmp_path / "log")
    lines = (d / "truth.csv").read_text().splitlines()
    assert lines[0] == "t,x,y,z,yaw"
    first = lines[1].split(",")
    assert first[0] == "0.0" and first[3] == repr(1 / 3)
    assert float(first[2]) == log.truth["y"].iloc[0]
    # an id with a comma is quoted, and read back intact
    assert '"Q,1"' in (d / "qr.csv").read_text()


# ------------------------------------------------------------------------- malformed logs


def _edit(path: Path, row: int, col: str, value: str) -> None:
    """Set cell (row as numbered in the docs: header = row 1) of a CSV file."""
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    cells = lines[row - 1].split(",")
    cells[header.index(col)] = value
    lines[row - 1] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")


def _swap_rows(path: Path, r1: int, r2: int) -> None:
    lines = path.read_text().splitlines()
    lines[r1 - 1], lines[r2 - 1] = lines[r2 - 1], lines[r1 - 1]
    path.write_text("\n".join(lines) + "\n")


def _drop_column(path: Path, col: str) -> None:
    df = pd.read_csv(path, dtype=str)
    df.drop(columns=[col]).to_csv(path, index=False)


def _add_column(path: Path, col: str) -> None:
    df = pd.read_csv(path, dtype=str)
    df[col] = "1.0"
    df.to_csv(path, index=False)


def test_missing_folder_and_meta(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="not found"):
        read_log(tmp_path / "nope")
    d = _written(tmp_path)
    (d / "meta.toml").unlink()
    with pytest.raises(DataError, match=r"meta\.toml"):
        read_log(d)


def test_bad_meta_toml(tmp_path: Path) -> None:
    d = _written(tmp_path)
    (d / "meta.toml").write_text("scenario = \n")
    with pytest.raises(DataError, match=r"meta\.toml: invalid TOML"):
        read_log(d)
    (d / "meta.toml").write_text("format_version = 7\n")
    with pytest.raises(DataError, match="format_version"):
        read_log(d)


CASES = [
    # (file, how to break it, expected row, column, error type, words)
    ("imu.csv", lambda p: _drop_column(p, "gz"), 1, "gz", DataError, "missing required column"),
    ("baro.csv", lambda p: _add_column(p, "temp"), 1, "temp", DataError, "unknown column"),
    ("imu.csv", lambda p: _edit(p, 3, "ax", "abc"), 3, "ax", DataError, "expected a number"),
    ("baro.csv", lambda p: _edit(p, 4, "height_m", "nan"), 4, "height_m", DataError, "finite"),
    ("baro.csv", lambda p: _edit(p, 5, "height_m", ""), 5, "height_m", DataError, "finite"),
    ("odometry.csv", lambda p: _edit(p, 2, "v", "inf"), 2, "v", DataError, "finite"),
    ("imu.csv", lambda p: _swap_rows(p, 4, 5), 5, "t", TimeOrderError, "precedes"),
    ("imu.csv", lambda p: _edit(p, 3, "t", "0.0"), 3, "t", TimeOrderError, "duplicate timestamp"),
    # same t and same anchor in uwb_range (row 3 is t=0.1 A1; make row 4 A1 too)
    (
        "uwb_range.csv",
        lambda p: _edit(p, 5, "anchor_id", "A1"),
        5,
        "t",
        TimeOrderError,
        "same anchor_id",
    ),
    (
        "uwb_range.csv",
        lambda p: _edit(p, 6, "anchor_id", "A9"),
        6,
        "anchor_id",
        DataError,
        "unknown anchor id 'A9'",
    ),
    (
        "uwb_tdoa.csv",
        lambda p: _edit(p, 7, "anchor_b", "Z1"),
        7,
        "anchor_b",
        DataError,
        "unknown anchor id 'Z1'",
    ),
    (
        "anchors.csv",
        lambda p: _edit(p, 4, "anchor_id", "A1"),
        4,
        "anchor_id",
        DataError,
        "duplicate anchor id",
    ),
    ("qr.csv", lambda p: _edit(p, 2, "marker_id", ""), 2, "marker_id", DataError, "missing id"),
    ("anchors.csv", lambda p: _edit(p, 2, "z", "2.0.1"), 2, "z", DataError, "expected a number"),
]


@pytest.mark.parametrize(("fname", "breaker", "row", "col", "exc", "words"), CASES)
def test_read_log_rejects_with_file_row_column(
    tmp_path: Path, fname: str, breaker, row: int, col: str, exc: type, words: str
) -> None:
    d = _written(tmp_path)
    breaker(d / fname)
    with pytest.raises(exc) as info:
        read_log(d)
    msg = str(info.value)
    assert f"{fname} row {row} column {col!r}" in msg, msg
    assert words in msg, msg
    assert str(d / fname) in msg


def test_duplicate_t_allowed_for_different_anchors(tmp_path: Path) -> None:
    log = read_log(_written(tmp_path))
    t = log["uwb_range"]["t"].to_numpy()
    assert np.any(np.diff(t) == 0)  # the fixture has two anchors per epoch


def test_table_in_both_csv_and_parquet(tmp_path: Path) -> None:
    d = _written(tmp_path)
    pd.read_csv(d / "baro.csv").to_parquet(d / "baro.parquet", index=False)
    with pytest.raises(DataError, match=r"stored twice, as baro\.csv and baro\.parquet"):
        read_log(d)


def test_unknown_table_file(tmp_path: Path) -> None:
    d = _written(tmp_path)
    (d / "lidar.csv").write_text("t,r\n0.0,1.0\n")
    with pytest.raises(DataError, match=r"lidar\.csv: unknown table"):
        read_log(d)
    (d / "lidar.csv").unlink()
    (d / "notes.txt").write_text("ignored\n")
    read_log(d)


def test_parquet_errors_use_csv_row_numbers(tmp_path: Path) -> None:
    d = _written(tmp_path, "parquet")
    df = pd.read_parquet(d / "baro.parquet")
    df.loc[3, "height_m"] = np.nan  # data row index 3 -> row 5 (header = row 1)
    df.to_parquet(d / "baro.parquet", index=False)
    with pytest.raises(DataError, match=r"baro\.parquet row 5 column 'height_m'"):
        read_log(d)
    df = pd.read_parquet(d / "imu.parquet")
    df.loc[2, "t"] = df.loc[1, "t"]
    df.to_parquet(d / "imu.parquet", index=False)
    (d / "baro.parquet").unlink()
    with pytest.raises(TimeOrderError, match=r"imu\.parquet row 4 column 't'"):
        read_log(d)


# ---------------------------------------------------------------------------------- writing


def test_write_refuses_existing_and_overwrites_atomically(tmp_path: Path) -> None:
    d = _written(tmp_path)
    with pytest.raises(ConfigError, match="already exists"):
        write_log(make_log(), d)
    log = make_log()
    log.tables["baro"] = log.tables["baro"].assign(height_m=42.0)
    write_log(log, d, overwrite=True)
    assert np.all(read_log(d)["baro"]["height_m"] == 42.0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["log"]  # no temporary leftovers


def test_failed_write_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls = {"n": 0}
    real = logmod._write_csv

    def flaky(df, path, *args):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        if calls["n"] == 3:
            raise OSError("disk full (simulated)")
        real(df, path, *args)

    monkeypatch.setattr(logmod, "_write_csv", flaky)
    with pytest.raises(OSError, match="disk full"):
        write_log(make_log(), tmp_path / "log")
    assert list(tmp_path.iterdir()) == []
    # overwrite that fails keeps the old log intact
    monkeypatch.setattr(logmod, "_write_csv", real)
    d = write_log(make_log(), tmp_path / "log")
    before = {p.name: p.read_bytes() for p in d.iterdir()}
    calls["n"] = 0
    monkeypatch.setattr(logmod, "_write_csv", flaky)
    log = make_log()
    log.tables["baro"] = log.tables["baro"].assign(height_m=1.0)
    with pytest.raises(OSError):
        write_log(log, d, overwrite=True)
    assert {p.name: p.read_bytes() for p in d.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["log"]


def test_write_rejects_bad_tables(tmp_path: Path) -> None:
    log = make_log()
    log.tables["imu"] = log.tables["imu"].drop(columns=["gz"])
    with pytest.raises(DataError, match=r"table 'imu'.*missing \['gz'\]"):
        write_log(log, tmp_path / "x")
    log = make_log()
    log.tables["baro"].loc[2, "height_m"] = np.nan
    with pytest.raises(DataError, match=r"table 'baro' row 4 column 'height_m'"):
        write_log(log, tmp_path / "x")
    with pytest.raises(ConfigError, match="fmt"):
        write_log(make_log(), tmp_path / "x", fmt="hdf5")  # type: ignore[arg-type]
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------ TOML writer


def test_toml_writer_round_trips_through_tomllib() -> None:
    data = {
        "name": 'lab "A"\\ \n tab\t',
        "seed": 7,
        "ok": True,
        "sigma": 0.0015 / 3,
        "tiny": 1e-300,
        "big": 1e16,
        "neg": -2.5,
        "inf": math.inf,
        "list": [1.0, 2.5, 1 / 3],
        "nested_list": [[1, 2], [3, 4]],
        "empty": [],
        "noise": {"family": "gaussian", "sigma": 0.1},
        "sensors": {
            "uwb range": {"rate_hz": 10.0, "anchors": ["A1", "A2"]},
            "imu": {"bias": [0.0, -0.0, 1e-3]},
        },
        "rooms": [{"name": "lab", "min": [0, 0]}, {"name": "hall", "min": [1, 2]}],
    }
    text = toml_dumps(data)
    back = tomllib.loads(text)
    assert back == data
    assert toml_dumps(back) == text  # deterministic
    assert repr(back["sigma"]) == repr(data["sigma"])


def test_toml_writer_refuses_none() -> None:
    with pytest.raises(ConfigError, match="null"):
        toml_dumps({"a": {"b": None}})


# ---------------------------------------------------------------------------------- fast path


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_fast_reader_equals_cell_by_cell_reader(tmp_path: Path, fmt: str) -> None:
    """The typed pyarrow read gives exactly the tables (values and dtypes) of the checked
    cell-by-cell path it falls back to."""
    d = _written(tmp_path, fmt)
    for p in sorted(d.iterdir()):
        if p.suffix not in (".csv", ".parquet"):
            continue
        fast = logmod._fast_table(p.stem, p)
        assert fast is not None, p.name
        slow = logmod._validate_table(p.stem, logmod._read_raw(p), p)
        assert list(fast.columns) == list(slow.columns)
        assert list(fast.dtypes) == list(slow.dtypes), p.name
        assert fast.equals(slow), p.name


def test_fast_reader_steps_aside_for_bad_cells(tmp_path: Path) -> None:
    d = _written(tmp_path)
    _edit(d / "baro.csv", 4, "height_m", "nan")
    _edit(d / "qr.csv", 2, "marker_id", "  ")
    _edit(d / "imu.csv", 3, "ax", "abc")
    for name in ("baro", "qr", "imu"):
        assert logmod._fast_table(name, d / f"{name}.csv") is None


def test_repeated_key_matches_pandas_duplicated() -> None:
    """The run-counting duplicate search against DataFrame.duplicated (brute force)."""
    rng = np.random.default_rng(5)
    for trial in range(200):
        n = int(rng.integers(1, 40))
        t = np.sort(rng.integers(0, 6, size=n)).astype(float)
        codes = rng.integers(0, 4, size=n)
        dup = pd.DataFrame({"t": t, "c": codes}).duplicated(keep="first").to_numpy()
        want = int(np.flatnonzero(dup)[0]) if dup.any() else None
        assert logmod._first_repeated_key(t, codes, 4) == want, trial


def test_repeated_pair_far_apart_in_tdoa(tmp_path: Path) -> None:
    """A pair repeated within one epoch but not on adjacent rows is still found."""
    d = _written(tmp_path)
    df = pd.read_csv(d / "uwb_tdoa.csv", dtype=str, keep_default_na=False)
    extra = df.iloc[[0]].copy()  # t=0.0 A1-A2 again, after A1-A3
    df = pd.concat([df.iloc[:2], extra, df.iloc[2:]], ignore_index=True)
    df.to_csv(d / "uwb_tdoa.csv", index=False)
    with pytest.raises(TimeOrderError, match=r"uwb_tdoa\.csv row 4 column 't'.*same anchor_a"):
        read_log(d)


def test_read_numeric_csv_equals_python_float_per_cell(tmp_path: Path) -> None:
    rng = np.random.default_rng(11)
    vals = np.concatenate([rng.normal(size=200) * 10.0 ** rng.integers(-300, 300, 200), [0.1]])
    vals = [float(v) for v in vals]
    lines = ["t,x,ok,nis"] + [
        f"{i / 10!r},{v!r},{'true' if i % 3 else 'false'},{'nan' if i == 5 else repr(v * 2)}"
        for i, v in enumerate(vals)
    ]
    p = tmp_path / "est.csv"
    p.write_text("\n".join(lines) + "\n")
    got = logmod.read_numeric_csv(
        p, ["t", "x", "ok", "nis"], bool_cols=["ok"], nonfinite_ok=["nis"]
    )
    assert got is not None
    rows = [ln.split(",") for ln in lines[1:]]
    assert got["x"].tolist() == [float(r[1]) for r in rows]  # bit-exact
    assert got["t"].tolist() == [float(r[0]) for r in rows]
    assert got["ok"].tolist() == [r[2] == "true" for r in rows]
    assert np.isnan(got["nis"][5]) and got["nis"][6] == float(rows[6][3])
    assert logmod.read_numeric_csv(p, ["t", "x", "ok"]) is None  # header differs
    assert logmod.read_numeric_csv(p, ["t", "x", "ok", "nis"], bool_cols=["ok"]) is None  # nan
    lines[3] = lines[3].replace("true", "yes").replace("false", "yes")
    p.write_text("\n".join(lines) + "\n")
    assert (
        logmod.read_numeric_csv(p, ["t", "x", "ok", "nis"], bool_cols=["ok"], nonfinite_ok=["nis"])
        is None
    )
