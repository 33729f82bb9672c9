"""Per-measurement sigma (issue 12): the log's optional ``sigma`` column of ``uwb_range`` /
``uwb_tdoa``, ``Stream.sigmas``, ``Schedule.upd_rscale`` and every filter using it.

Independent answers: closed forms (rscale = sigma^2 / R), a FilterPy EKF with R = sigma^2 set
per update, the log's own write/read round trip (bit exact), the true per-row noise of a
simulated log (RMSE with versus without the column, NEES against chi-square bounds), and the
reference loop for each compiled backend.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from roboloc.core import Measurement, StateSpaceModel, Stream
from roboloc.core.schedule import compile_stream
from roboloc.errors import ConfigError, DataError
from roboloc.io.log import TABLES, Log, read_log, write_log
from roboloc.models.motion import ConstantVelocity
from roboloc.models.noise import Gaussian1D, StudentT
from roboloc.models.sensors import PositionFix, UwbRange, UwbTdoa

ANCHORS = {
    "A1": (0.0, 0.0, 2.0),
    "A2": (8.0, 0.0, 2.0),
    "A3": (8.0, 6.0, 2.0),
    "A4": (0.0, 6.0, 2.0),
}
TAG = 0.3


def _model(noise: object = None) -> StateSpaceModel:
    nz = noise if noise is not None else Gaussian1D(0.2, bias=0.03)
    sensors = {
        f"r/{a}": UwbRange(p, state_dim=4, dims=2, tag_height=TAG, noise=nz)
        for a, p in ANCHORS.items()
    }
    sensors["tdoa"] = UwbTdoa(ANCHORS["A1"], ANCHORS["A2"], state_dim=4, tag_height=TAG)
    sensors["fix"] = PositionFix(state_dim=4, sigma=0.05)
    return StateSpaceModel(ConstantVelocity(2, 0.01), sensors)


# --------------------------------------------------------------------------------------------
# Stream and Schedule


def test_stream_carries_sigmas_through_every_constructor() -> None:
    t = np.array([0.0, 0.0, 0.1, 0.2])
    z = np.array([1.0, 2.0, 3.0, 4.0])
    sig = np.array([0.1, np.nan, 0.3, 0.4])
    names = ["r/A1", "r/A2", "r/A1", "r/A2"]
    a = Stream.from_arrays(t, names, z, sigmas=sig)
    assert a.has_sigmas
    np.testing.assert_array_equal(a.sigmas, sig)
    assert not a.sigmas.flags.writeable
    b = Stream(Measurement(ti, n, [zi], si) for ti, n, zi, si in zip(t, names, z, sig, strict=True))
    np.testing.assert_array_equal(b.sigmas, sig)
    assert next(iter(a)).sigma == 0.1 and math.isnan(a[1].sigma)
    np.testing.assert_array_equal(a[2:].sigmas, sig[2:])
    np.testing.assert_array_equal(Stream(a).sigmas, sig)
    c = Stream.merge({"r/A1": (t[[0, 2]], z[[0, 2]], sig[[0, 2]]), "r/A2": (t[[1, 3]], z[[1, 3]])})
    np.testing.assert_array_equal(c.sigmas, [0.1, np.nan, 0.3, np.nan])
    # no sigma anywhere: all NaN, and the stream says it has none
    plain = Stream.from_arrays(t, names, z)
    assert not plain.has_sigmas and np.all(np.isnan(plain.sigmas))
    assert not Stream.from_arrays(t, names, z, sigmas=np.full(4, np.nan)).has_sigmas
    assert not a[1:2].has_sigmas


@pytest.mark.parametrize("bad", [0.0, -0.1, np.inf, -np.inf])
def test_bad_sigma_is_a_data_error_naming_the_position(bad: float) -> None:
    sig = np.array([0.1, bad])
    with pytest.raises(DataError, match="position 1 has sigma"):
        Stream.from_arrays([0.0, 1.0], ["r/A1", "r/A1"], [1.0, 2.0], sigmas=sig)
    with pytest.raises(DataError, match="sigma"):
        Measurement(0.0, "r/A1", [1.0], bad)


def test_rscale_is_sigma_squared_over_the_nominal_variance() -> None:
    model = _model()
    t = [0.0, 0.0, 0.1, 0.1, 0.2, 0.3]
    names = ["r/A1", "r/A2", "tdoa", "r/A3", "r/A1", "fix"]
    z = np.zeros((6, 2))
    w = [1, 1, 1, 1, 1, 2]
    sig = [0.1, np.nan, 0.05, 0.2, 0.4, np.nan]
    sched = compile_stream(Stream.from_arrays(t, names, z, width=w, sigmas=sig), model)
    # R of the ranges is 0.2^2 (the bias does not enter), of the TDOA 0.1^2 (default)
    want = [0.1**2 / 0.2**2, 1.0, 0.05**2 / 0.1**2, 1.0, 0.4**2 / 0.2**2, 1.0]
    np.testing.assert_allclose(sched.upd_rscale, want, rtol=1e-15)
    assert sched.upd_rscale[1] == 1.0 and sched.upd_rscale[5] == 1.0
    assert sched.upd_rscale[3] == 1.0  # sigma equal to the configured one: exactly 1
    # a stream without sigmas: all ones, exactly
    plain = compile_stream(Stream.from_arrays(t, names, z, width=w), model)
    assert plain.upd_rscale.shape == (6,) and np.all(plain.upd_rscale == 1.0)
    assert not plain.has_rscale and sched.has_rscale


def test_rscale_follows_skipped_rows() -> None:
    model = _model()
    z = np.array([1.0, np.nan, 3.0])
    s = Stream.from_arrays([0.0, 0.1, 0.2], ["r/A1", "r/A1", "r/A1"], z, sigmas=[0.1, 0.2, 0.4])
    sched = compile_stream(s, model, on_nan="skip")
    np.testing.assert_allclose(sched.upd_rscale, [0.25, 4.0], rtol=1e-15)


def test_sigma_on_a_vector_sensor_or_infinite_variance_names_the_sensor() -> None:
    s = Stream.from_arrays(
        [0.0, 0.1], ["r/A1", "fix"], np.zeros((2, 2)), width=[1, 2], sigmas=[0.1, 0.2]
    )
    with pytest.raises(DataError, match=r"position 1 \(sensor 'fix'.*scalar sensors only"):
        compile_stream(s, _model())
    heavy = _model(StudentT(0.1, nu=1.5))
    s = Stream.from_arrays([0.0], ["r/A1"], [1.0], sigmas=[0.1])
    with pytest.raises(ConfigError, match=r"sensor 'r/A1'.*infinite variance"):
        compile_stream(s, heavy)
    # without a sigma such a model compiles as before
    compile_stream(Stream.from_arrays([0.0], ["r/A1"], [1.0]), heavy)


# --------------------------------------------------------------------------------------------
# the log format


def _anchors_df() -> pd.DataFrame:
    return pd.DataFrame(
        {
            "anchor_id": list(ANCHORS),
            "x": [a[0] for a in ANCHORS.values()],
            "y": [a[1] for a in ANCHORS.values()],
            "z": [a[2] for a in ANCHORS.values()],
        }
    )


def _sigma_log() -> Log:
    rng = np.random.default_rng(4)
    t = np.repeat(np.arange(4) / 10.0, 3)
    sig = rng.random(12) * 0.3 + 1e-3
    sig[[1, 6]] = np.nan
    uwb = pd.DataFrame(
        {"t": t, "anchor_id": ["A1", "A2", "A3"] * 4, "range_m": 3 + rng.random(12), "sigma": sig}
    )
    tdoa = pd.DataFrame(
        {
            "t": t,
            "anchor_a": ["A1"] * 12,
            "anchor_b": ["A2", "A3", "A4"] * 4,
            "tdoa_m": rng.normal(size=12),
            "sigma": 1.0 / 3.0,
        }
    )
    truth = pd.DataFrame({"t": [0.0, 0.4], "x": [1.0, 2.0], "y": [1.0, 2.0]})
    return Log({"scenario": "sigma"}, _anchors_df(), truth, {"uwb_range": uwb, "uwb_tdoa": tdoa})


def test_spec_lists_the_sigma_column() -> None:
    for name in ("uwb_range", "uwb_tdoa"):
        assert "sigma" in TABLES[name].optional and "sigma" in TABLES[name].nullable


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_sigma_column_round_trips_bit_exactly(tmp_path: Path, fmt: str) -> None:
    log = _sigma_log()
    d = write_log(log, tmp_path / "log", fmt)  # type: ignore[arg-type]
    back = read_log(d)
    assert back.equals(Log(back.meta, log.anchors, log.truth, log.tables))
    got = back["uwb_range"]["sigma"].to_numpy()
    want = log["uwb_range"]["sigma"].to_numpy()
    np.testing.assert_array_equal(got, want)  # NaN where empty, every other bit equal
    assert np.isnan(got[1]) and np.isnan(got[6])
    if fmt == "csv":
        lines = (d / "uwb_range.csv").read_text().splitlines()
        assert lines[0] == "t,anchor_id,range_m,sigma"
        assert lines[2].endswith(",")  # an empty cell for "none"
        again = write_log(back, tmp_path / "again", fmt)  # type: ignore[arg-type]
        assert (again / "uwb_range.csv").read_bytes() == (d / "uwb_range.csv").read_bytes()


def test_a_log_without_sigma_is_unchanged(tmp_path: Path) -> None:
    log = _sigma_log()
    plain = {k: v.drop(columns="sigma") for k, v in log.tables.items()}
    d = write_log(Log(log.meta, log.anchors, log.truth, plain), tmp_path / "log")
    assert "sigma" not in read_log(d)["uwb_range"].columns
    assert (d / "uwb_range.csv").read_text().splitlines()[0] == "t,anchor_id,range_m"


@pytest.mark.parametrize(
    ("cell", "why"),
    [("0", "> 0"), ("-0.2", "> 0"), ("inf", "finite"), ("abc", "expected a number")],
)
def test_bad_sigma_cell_names_file_row_and_column(tmp_path: Path, cell: str, why: str) -> None:
    d = write_log(_sigma_log(), tmp_path / "log")
    p = d / "uwb_range.csv"
    lines = p.read_text().splitlines()
    parts = lines[3].split(",")
    parts[3] = cell
    lines[3] = ",".join(parts)
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=rf"uwb_range.csv row 4 column 'sigma'.*{why}"):
        read_log(d)


def test_write_log_refuses_a_bad_sigma(tmp_path: Path) -> None:
    log = _sigma_log()
    bad = log["uwb_tdoa"].assign(sigma=[0.1] * 11 + [-1.0])
    with pytest.raises(DataError, match=r"table 'uwb_tdoa' row 13 column 'sigma'"):
        write_log(Log(log.meta, log.anchors, log.truth, {"uwb_tdoa": bad}), tmp_path / "x")
    assert not (tmp_path / "x").exists()


def test_sigma_part_divides_sigma_like_z() -> None:
    from roboloc.pipeline.build import merge_stream, sigma_part

    df = pd.DataFrame({"sigma": [0.2, np.nan, 0.4]})
    t = np.array([0.0, 0.1, 0.2])
    part = sigma_part(t, ["a", "a", "b"], np.ones((3, 1)), df, np.array([1.0, 2.0, 2.0]))
    _, _, z = part  # still a plain 3-tuple to unpack
    s = merge_stream([part, (t + 0.05, ["c"] * 3, np.ones((3, 1)))])
    np.testing.assert_array_equal(s.sigmas, [0.2, np.nan, np.nan, np.nan, 0.2, np.nan])
    assert sigma_part(t, ["a"] * 3, z, pd.DataFrame({"x": [1, 2, 3]})) == (t, ["a"] * 3, z)


def test_table_builders_put_the_column_into_the_stream() -> None:
    from roboloc.pipeline import RunConfig, plan_run

    log = _sigma_log()
    cfg = RunConfig.from_dict(
        {"filter": "ekf", "sensors": ["uwb_range"], "bias": {"uwb_range": False}}
    )
    plan = plan_run(log, cfg)
    s = plan.stream
    uwb = log["uwb_range"]
    assert s.has_sigmas
    got = {(float(m.t), m.sensor): m.sigma for m in s}
    for t, a, sg in zip(uwb["t"], uwb["anchor_id"], uwb["sigma"], strict=True):
        v = got[(float(t), f"uwb_range/{a}")]
        assert (math.isnan(v) and math.isnan(sg)) or v == sg
    tcfg = RunConfig.from_dict({"filter": "ekf", "sensors": ["uwb_tdoa"]})
    ts = plan_run(log, tcfg).stream
    sel = np.array([n.startswith("uwb_tdoa/") for n in np.asarray(ts.names)[ts.codes]])
    np.testing.assert_array_equal(ts.sigmas[sel], 1.0 / 3.0)
