"""roboloc.io.estimate: the estimate folder round trip, atomicity, validation, TUM rows."""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pandas as pd
import pytest

from roboloc.errors import ConfigError, DataError
from roboloc.io.estimate import (
    innovation_filename,
    read_estimate,
    read_tum,
    tum_rows,
    write_estimate,
)
from roboloc.io.log import Log
from roboloc.pipeline import RunConfig, localize

ANCHORS = {
    "A1": (0.0, 0.0, 2.0),
    "A2": (8.0, 0.0, 2.0),
    "A3": (8.0, 6.0, 2.0),
    "A4": (0.0, 6.0, 2.0),
}


def small_log(seed: int = 0, T: float = 3.0) -> Log:
    rng = np.random.default_rng(seed)
    t = np.arange(int(T * 10) + 1) * 0.1
    x, y = 3.0 + 0.2 * t, 2.0 + 0.1 * t
    rows = []
    for k in range(t.size):
        for a, p in ANCHORS.items():
            d = math.sqrt((x[k] - p[0]) ** 2 + (y[k] - p[1]) ** 2 + (0.3 - p[2]) ** 2)
            rows.append((t[k], a, d + 0.1 * rng.standard_normal()))
    anchors = pd.DataFrame(
        {
            "anchor_id": list(ANCHORS),
            **{c: [a[i] for a in ANCHORS.values()] for i, c in enumerate("xyz")},
        }
    )
    return Log(
        {"tag_height": 0.3},
        anchors,
        pd.DataFrame({"t": t, "x": x, "y": y}),
        {"uwb_range": pd.DataFrame(rows, columns=["t", "anchor_id", "range_m"])},
    )


def _same(a, b) -> None:
    np.testing.assert_array_equal(a.t, b.t)
    np.testing.assert_array_equal(a.mean, b.mean)
    np.testing.assert_array_equal(a.cov, b.cov)
    assert a.state_names == b.state_names and a.position_columns == b.position_columns
    assert a.yaw_column == b.yaw_column
    assert set(a.traces) == set(b.traces)
    for k in a.traces:
        np.testing.assert_array_equal(a.traces[k].innovation, b.traces[k].innovation)
        np.testing.assert_array_equal(a.traces[k].nis, b.traces[k].nis)
        np.testing.assert_array_equal(a.traces[k].accepted, b.traces[k].accepted)
    assert a.n_gated == b.n_gated and a.n_skipped == b.n_skipped
    assert a.runtime_s == b.runtime_s and a.config == b.config


@pytest.mark.parametrize("filt", ["ekf", "pf"])
def test_write_read_round_trip_is_exact(tmp_path, filt: str) -> None:
    cfg = RunConfig.from_dict(
        {
            "filter": filt,
            "particles": {"n_particles": 200},
            "sensor": {"uwb_range": {"gate_prob": 0.99}},
        }
    )
    est = localize(small_log(), cfg)
    out = write_estimate(est, tmp_path / "est")
    files = sorted(p.name for p in out.iterdir())
    expected = {"estimate.csv", "result.npz", "run.toml", "trajectory.tum"}
    expected |= {"model.json", "stream.npz"}  # what evaluation needs (no config re-planning)
    expected |= {innovation_filename(f"uwb_range/{a}") for a in ANCHORS}
    if filt == "pf":
        expected.add("ess.csv")
    assert set(files) == expected
    back = read_estimate(out)
    _same(est, back)
    # the resolved model and the stream come back exactly
    assert back.model == est.model
    assert est.stream is not None and back.stream is not None
    assert [(m.t, m.sensor) for m in back.stream] == [(m.t, m.sensor) for m in est.stream]
    for m1, m2 in zip(back.stream, est.stream, strict=True):
        np.testing.assert_array_equal(m1.z, m2.z)
    run = tomllib.loads((out / "run.toml").read_text())
    assert run["backend"] == getattr(est.result, "backend", "reference")
    assert run["resolved"]["backend"] == run["backend"]
    if filt == "pf":
        np.testing.assert_array_equal(back.ess, est.ess)
    # header: t, position, other states, upper-triangle covariance
    header = (out / "estimate.csv").read_text().splitlines()[0].split(",")
    n = len(est.state_names)  # 4 + the per-anchor range-bias states of the defaults
    assert header[: 1 + n] == ["t", *est.state_names] and header[1 + n] == "P_0_0"
    assert header[:5] == ["t", "x", "y", "vx", "vy"]
    assert len(header) == 1 + n + n * (n + 1) // 2
    # TUM rows: z = 0 and the identity quaternion for a state without yaw
    rows = read_tum(out / "trajectory.tum")
    np.testing.assert_array_equal(rows, tum_rows(est))
    np.testing.assert_array_equal(rows[:, 3:7], np.tile([0.0, 0, 0, 0], (rows.shape[0], 1)))
    np.testing.assert_array_equal(rows[:, 7], 1.0)
    with pytest.raises(ConfigError, match="already exists"):
        write_estimate(est, out)
    write_estimate(est, out, overwrite=True)


def test_interrupted_write_leaves_no_folder(tmp_path, monkeypatch) -> None:
    import roboloc.io.estimate as mod

    est = localize(small_log(), RunConfig.load())

    def boom(*args, **kwargs):
        raise KeyboardInterrupt("interrupted")

    monkeypatch.setattr(mod, "write_tum", boom)
    with pytest.raises(KeyboardInterrupt):
        write_estimate(est, tmp_path / "est")
    assert list(tmp_path.iterdir()) == []


def test_corrupt_folder_raises_data_error_naming_file_and_row(tmp_path) -> None:
    est = localize(small_log(), RunConfig.load())
    out = write_estimate(est, tmp_path / "est")
    p = out / "estimate.csv"
    lines = p.read_text().splitlines()
    cells = lines[3].split(",")
    cells[2] = "abc"
    lines[3] = ",".join(cells)
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=r"estimate.csv row 4 column 'y': expected a number"):
        read_estimate(out)
    lines = lines[:3] + lines[4:]  # a missing row: times disagree with result.npz
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=r"estimate\.csv"):
        read_estimate(out)
    f = out / innovation_filename("uwb_range/A1")
    f.write_text("t,innov,nis,accepted\n")
    write_estimate(est, tmp_path / "est2")
    f2 = tmp_path / "est2" / innovation_filename("uwb_range/A1")
    text = f2.read_text().splitlines()
    text[2] = text[2].rsplit(",", 1)[0] + ",maybe"
    f2.write_text("\n".join(text) + "\n")
    with pytest.raises(DataError, match=r"row 3 column 'accepted'"):
        read_estimate(tmp_path / "est2")
    (tmp_path / "est2" / "run.toml").write_text('format = "other/1"\n')
    with pytest.raises(DataError, match="format"):
        read_estimate(tmp_path / "est2")
    with pytest.raises(DataError, match="not found"):
        read_estimate(tmp_path / "nope")


def _awkward_floats(rng: np.random.Generator, k: int) -> np.ndarray:
    """Doubles from random bit patterns (every exponent: subnormals, huge, tiny), the
    extremes and signed zeros; NaN / inf where ``nis`` may hold them is added by the caller."""
    bits = rng.integers(0, 2**64, size=k, dtype=np.uint64, endpoint=False)
    v = bits.view(np.float64)
    v = v[np.isfinite(v)]
    special = [
        0.0,
        -0.0,
        5e-324,
        -5e-324,
        2.2250738585072014e-308,
        1.7976931348623157e308,
        -1.7976931348623157e308,
        0.1,
        1 / 3,
        1e15,
        1e16,
        1e-5,
        1e-7,
        100.0,
        2.0**53 + 2,
    ]
    return np.concatenate(
        [np.asarray(special), v, rng.standard_normal(k) * 10.0 ** rng.integers(-30, 30, k)]
    )


def _cells_by_python(path, delimiter=","):
    """Every cell parsed by Python's ``float`` (an independent, correctly rounded parser)."""
    import csv

    with open(path, encoding="utf-8", newline="") as fh:
        rows = list(csv.reader(fh, delimiter=delimiter))
    return rows


def test_columnar_writer_round_trips_every_float_bit_for_bit(tmp_path, monkeypatch) -> None:
    import roboloc.io.estimate as mod

    monkeypatch.setattr(mod, "_CHUNK_ROWS", 7)  # several chunks and a partial last one
    rng = np.random.default_rng(11)
    v = _awkward_floats(rng, 2000)
    T = v.size
    assert T % 7 != 0
    w = rng.permutation(v)
    nis = v.copy()
    nis[::5] = np.nan
    nis[1::17] = np.inf
    nis[2::19] = -np.inf
    acc = rng.random(T) < 0.5
    hdr = ["t", "v", "w", "nis", "accepted"]
    p = tmp_path / "t.csv"
    mod._write_csv(p, hdr, [np.arange(T, dtype=float), v, w, nis, acc])
    rows = _cells_by_python(p)
    assert rows[0] == hdr and len(rows) == T + 1
    got = {c: np.array([float(r[k]) for r in rows[1:]]) for k, c in enumerate(hdr[:-1])}
    assert [r[-1] for r in rows[1:]] == ["true" if a else "false" for a in acc]
    for c, want in (("v", v), ("w", w)):
        np.testing.assert_array_equal(got[c].view(np.int64), want.view(np.int64))
    fin = np.isfinite(nis)
    np.testing.assert_array_equal(got["nis"][fin].view(np.int64), nis[fin].view(np.int64))
    np.testing.assert_array_equal(np.isnan(got["nis"]), np.isnan(nis))
    np.testing.assert_array_equal(got["nis"][~np.isnan(nis)], nis[~np.isnan(nis)])
    # the typed reader and pandas read the same bits
    back = mod._read_csv(p, hdr, bool_cols=("accepted",))
    np.testing.assert_array_equal(back["v"].view(np.int64), v.view(np.int64))
    np.testing.assert_array_equal(back["accepted"], acc)
    np.testing.assert_array_equal(back["nis"], nis)
    df = pd.read_csv(p)
    np.testing.assert_array_equal(df["w"].to_numpy().view(np.int64), w.view(np.int64))
    np.testing.assert_array_equal(df["nis"].to_numpy(), nis)
    # an empty table is the header alone
    mod._write_csv(tmp_path / "empty.csv", ["t", "ess"], [np.zeros(0), np.zeros(0)])
    assert (tmp_path / "empty.csv").read_bytes() == b"t,ess\n"
    with pytest.raises(DataError, match="different lengths"):
        mod._write_csv(tmp_path / "bad.csv", ["a", "b"], [np.zeros(2), np.zeros(3)])


def test_estimate_files_read_back_exactly_by_pandas_and_evo(tmp_path, monkeypatch) -> None:
    import roboloc.io.estimate as mod

    monkeypatch.setattr(mod, "_CHUNK_ROWS", 7)
    est = localize(small_log(T=4.0), RunConfig.load())
    out = write_estimate(est, tmp_path / "est")
    df = pd.read_csv(out / "estimate.csv")
    assert df.shape[0] == est.t.shape[0] and est.t.shape[0] % 7 != 0
    np.testing.assert_array_equal(df["t"].to_numpy(), est.t)
    for i, name in enumerate(est.state_names):
        np.testing.assert_array_equal(
            df[name].to_numpy().view(np.int64), est.mean[:, i].view(np.int64)
        )
    for s, tr in est.traces.items():
        d = pd.read_csv(out / innovation_filename(s))
        np.testing.assert_array_equal(d["innovation_0"].to_numpy(), tr.innovation[:, 0])
        np.testing.assert_array_equal(d["nis"].to_numpy(), tr.nis)
        np.testing.assert_array_equal(d["accepted"].to_numpy(), tr.accepted)
    rows = tum_rows(est)
    text = [[float(c) for c in r] for r in _cells_by_python(out / "trajectory.tum", " ")]
    np.testing.assert_array_equal(np.asarray(text).view(np.int64), rows.view(np.int64))
    evo_io = pytest.importorskip("evo.tools.file_interface")
    traj = evo_io.read_tum_trajectory_file(str(out / "trajectory.tum"))
    np.testing.assert_array_equal(traj.timestamps, rows[:, 0])
    np.testing.assert_array_equal(traj.positions_xyz, rows[:, 1:4])


def test_fast_read_equals_the_checked_cell_loop(tmp_path, monkeypatch) -> None:
    """The typed reader and the cell-by-cell loop give the same arrays, bit for bit, on
    awkward values (signed zero, subnormals, extremes, NaN / inf in ``nis``)."""
    import roboloc.io.estimate as mod

    vals = [0.0, -0.0, 5e-324, 1e-310, 1.7976931348623157e308, 0.1, 1 / 3, -2.5e-17]
    nis = [float("nan"), float("inf"), float("-inf"), 3.0, 0.0, -0.0, 7e-300, 1e300]
    p = tmp_path / "t.csv"
    mod._write_csv(
        p, ["t", "v", "nis", "accepted"], [np.arange(8.0), vals, nis, np.arange(8) % 3 == 0]
    )
    hdr = ["t", "v", "nis", "accepted"]
    fast = mod._read_csv(p, hdr, bool_cols=("accepted",))
    monkeypatch.setattr(mod, "read_numeric_csv", lambda *a, **k: None)
    slow = mod._read_csv(p, hdr, bool_cols=("accepted",))
    for c in hdr:
        assert fast[c].dtype == slow[c].dtype
        assert fast[c].tobytes() == slow[c].tobytes() or (
            c == "nis"
            and np.array_equal(fast[c], slow[c], equal_nan=True)
            and np.array_equal(np.signbit(fast[c]), np.signbit(slow[c]))
        )
    np.testing.assert_array_equal(fast["v"].view(np.int64), np.asarray(vals).view(np.int64))
    # a non-finite value outside 'nis' is refused by the fast path and named by the loop
    monkeypatch.undo()
    p.write_text("t,v,nis,accepted\n0.0,inf,1.0,true\n")
    with pytest.raises(DataError, match=r"t\.csv row 2 column 'v': expected a finite number"):
        mod._read_csv(p, hdr, bool_cols=("accepted",))


def test_read_moments_equal_an_independent_parse_and_follow_the_csv(tmp_path) -> None:
    """read_estimate's mean / cov equal pandas' parse of estimate.csv; a (valid) edited cell
    is what comes back, not result.npz's number."""
    est = localize(small_log(), RunConfig.load())
    out = write_estimate(est, tmp_path / "est")
    df = pd.read_csv(out / "estimate.csv")
    back = read_estimate(out)
    n = len(est.state_names)
    for i, name in enumerate(est.state_names):
        np.testing.assert_array_equal(back.mean[:, i], df[name].to_numpy())
    for i in range(n):
        for j in range(i, n):
            np.testing.assert_array_equal(back.cov[:, i, j], df[f"P_{i}_{j}"].to_numpy())
            np.testing.assert_array_equal(back.cov[:, j, i], df[f"P_{i}_{j}"].to_numpy())
    p = out / "estimate.csv"
    lines = p.read_text().splitlines()
    cells = lines[4].split(",")
    cells[1] = "123.25"  # x of the 4th epoch
    cells[1 + n] = "7.5"  # P_0_0
    lines[4] = ",".join(cells)
    p.write_text("\n".join(lines) + "\n")
    edited = read_estimate(out)
    assert edited.mean[3, 0] == 123.25 and edited.cov[3, 0, 0] == 7.5
    np.testing.assert_array_equal(np.delete(edited.mean, 3, axis=0), np.delete(est.mean, 3, 0))


def test_result_npz_leaves_the_moments_to_the_csv_and_read_restores_them(tmp_path) -> None:
    from roboloc.core.result import FilterResult

    est = localize(small_log(), RunConfig.load())
    out = write_estimate(est, tmp_path / "est")
    raw = FilterResult.load(out / "result.npz")
    n = len(est.state_names)
    assert raw.mean.shape == (0, n) and raw.cov.shape == (0, n, n)
    np.testing.assert_array_equal(raw.cov_pred, est.result.cov_pred)
    back = read_estimate(out)
    for name in ("t", "mean", "cov", "mean_pred", "cov_pred"):
        np.testing.assert_array_equal(getattr(back.result, name), getattr(est.result, name))
    assert back.result.mean is back.mean and back.result.cov is back.cov
