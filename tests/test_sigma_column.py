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
from typing import Any

import numpy as np
import pandas as pd
import pytest

from roboloc.core import Gaussian, Measurement, StateSpaceModel, Stream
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


# --------------------------------------------------------------------------------------------
# the noise families and sensors with a variance factor


def test_noise_families_scale_the_variance_and_keep_the_mean() -> None:
    from roboloc.models.noise import Dropout, GaussianMixture2, Nlos

    k = 2.7
    fams = [
        Gaussian1D(0.2, bias=0.05),
        StudentT(0.1, nu=5.0, bias=-0.02),
        GaussianMixture2(0.1, 0.4, 0.2, bias1=0.03, bias2=0.03),
        Nlos(0.3, 0.2),
    ]
    for f in fams:
        g = f.scaled(k)
        assert type(g) is type(f)
        assert g.mean == pytest.approx(f.mean, abs=1e-15)
        assert g.var == pytest.approx(k * f.var, rel=1e-12)
        assert f.scaled(1.0) is f
    # location-scale families: the density of the scaled family is the rescaled density
    e = np.linspace(-1.0, 1.0, 41)
    for f in fams[:3]:
        r = math.sqrt(k)
        g = f.scaled(k)
        want = f.logpdf(f.mean + (e - f.mean) / r) - math.log(r)
        np.testing.assert_allclose(g.logpdf(e), want, rtol=0, atol=1e-12)
    assert fams[1].scaled(4.0).scale == pytest.approx(0.2, rel=1e-15)
    assert Dropout(0.1).scaled(1.0) == Dropout(0.1)
    from roboloc.errors import ModelError

    with pytest.raises(ModelError, match="dropout"):
        Dropout(0.1).scaled(2.0)
    with pytest.raises(ModelError, match="k: expected a finite variance factor"):
        fams[0].scaled(0.0)


def test_scaled_sensor_is_the_same_object_at_one_and_r_times_k_otherwise() -> None:
    from roboloc.models.augment import BiasedRange
    from roboloc.models.inertial3d import Tdoa3D
    from roboloc.models.sensors import scaled_sensor

    rng = UwbRange(ANCHORS["A1"], state_dim=4, tag_height=TAG, noise=Gaussian1D(0.2, 0.1))
    base = UwbRange(ANCHORS["A2"], state_dim=4, tag_height=TAG, noise=Gaussian1D(0.2))
    sensors = [
        rng,
        UwbTdoa(ANCHORS["A1"], ANCHORS["A3"], state_dim=4, noise=StudentT(0.1, 4.0)),
        BiasedRange(base, 4, 5),
        Tdoa3D(ANCHORS["A1"], ANCHORS["A2"], np.zeros(3), Gaussian1D(0.1), 9, error_state=False),
    ]
    for s in sensors:
        assert scaled_sensor(s, 1.0) is s
        g = scaled_sensor(s, 6.25)
        assert type(g) is type(s)
        np.testing.assert_allclose(g.R(None), 6.25 * np.asarray(s.R(None)), rtol=1e-14)
    x = np.array([3.0, 2.0, 0.1, -0.1])
    g = scaled_sensor(rng, 6.25)
    np.testing.assert_array_equal(g.h(x), rng.h(x))  # the bias stays in h
    np.testing.assert_allclose(
        g.logpdf(np.array([4.0]), x), Gaussian1D(0.5, 0.1).logpdf(4.0 - rng.distance(x)), 1e-13
    )
    from roboloc.errors import ModelError

    with pytest.raises(ModelError, match="PositionFix"):
        scaled_sensor(PositionFix(state_dim=4), 2.0)


# --------------------------------------------------------------------------------------------
# the reference loop


def _range_stream(seed: int, T: int, *, dt: float = 0.1) -> tuple[Stream, np.ndarray, np.ndarray]:
    """A drive inside the anchors: ranges to all four anchors each epoch; half of the rows
    (at random) with true noise sd 0.05 m, the others 0.5 m; the stream's sigma is that sd.
    Returns (stream with sigmas, the true positions (T, 2), the per-row sd)."""
    rng = np.random.default_rng(seed)
    t = np.arange(T) * dt
    pos = np.column_stack([4.0 + 2.5 * np.cos(0.11 * t), 3.0 + 1.8 * np.sin(0.17 * t)])
    A = np.array(list(ANCHORS.values()))
    d = np.sqrt(np.sum((pos[:, None, :] - A[None, :, :2]) ** 2, axis=-1) + (TAG - A[:, 2]) ** 2)
    sd = np.where(rng.random(d.shape) < 0.5, 0.05, 0.5)
    z = d + sd * rng.standard_normal(d.shape)
    names = [f"r/{a}" for a in ANCHORS]
    s = Stream.from_arrays(np.repeat(t, 4), np.tile(names, T), z.reshape(-1), sigmas=sd.reshape(-1))
    return s, pos, sd


def _range_model(sigma: float, q: float = 0.05) -> StateSpaceModel:
    sensors = {
        f"r/{a}": UwbRange(p, state_dim=4, tag_height=TAG, noise=Gaussian1D(sigma))
        for a, p in ANCHORS.items()
    }
    return StateSpaceModel(ConstantVelocity(2, q), sensors)


def _prior(pos0: np.ndarray) -> Gaussian:
    return Gaussian(np.array([pos0[0], pos0[1], 0.0, 0.0]), np.diag([0.1, 0.1, 0.3, 0.3]))


def test_reference_ekf_equals_filterpy_with_r_per_update() -> None:
    import filterpy.kalman as fp

    from roboloc.filters import ExtendedKalmanFilter, run_filter

    T = 150
    stream, pos, sd = _range_stream(1, T)
    model = _range_model(0.2)
    prior = _prior(pos[0])
    res = run_filter(ExtendedKalmanFilter(), model, prior, stream, backend="reference")
    assert res.backend == "reference"
    ekf = fp.ExtendedKalmanFilter(dim_x=4, dim_z=1)
    ekf.x, ekf.P = prior.mean.copy(), prior.cov.copy()
    ekf.F, ekf.Q = model.motion.F(None, None, 0.1), model.motion.Q(None, None, 0.1)
    sensors = list(model.sensors.values())
    z = np.asarray(stream.values[:, 0]).reshape(T, 4)
    peer, peer_cov = np.empty((T, 4)), np.empty((T, 4, 4))
    for k in range(T):
        if k:
            ekf.predict()
        for j, s in enumerate(sensors):
            ekf.update(z[k, j : j + 1], HJacobian=s.H, Hx=s.h, R=np.array([[sd[k, j] ** 2]]))
        peer[k], peer_cov[k] = ekf.x, ekf.P
    np.testing.assert_allclose(res.mean, peer, rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.cov, peer_cov, rtol=0, atol=1e-9)
    S = res.traces["r/A1"].S[:, 0, 0]
    assert np.all(sd[:, 0] ** 2 < S) and np.all(sd[:, 0] ** 2 + 0.2 > S)


def test_reference_kf_equals_filterpy_with_r_per_update() -> None:
    import filterpy.kalman as fp

    from roboloc.filters import KalmanFilter, run_filter
    from roboloc.models.sensors import Barometer

    rng = np.random.default_rng(5)
    T = 120
    t = np.arange(T) * 0.1
    sd = np.where(rng.random(T) < 0.5, 0.02, 0.3)
    z = 1.0 + 0.1 * t + sd * rng.standard_normal(T)
    model = StateSpaceModel(
        ConstantVelocity(3, 0.02), {"baro": Barometer(6, 2, Gaussian1D(0.1, bias=0.01))}
    )
    prior = Gaussian(np.zeros(6), np.eye(6))
    sig = np.where(np.arange(T) % 7 == 0, np.nan, sd)  # some rows use the configured noise
    stream = Stream.from_arrays(t, ["baro"] * T, z, sigmas=sig)
    res = run_filter(KalmanFilter(), model, prior, stream, backend="reference")
    kf = fp.KalmanFilter(dim_x=6, dim_z=1)
    kf.x, kf.P = np.zeros(6), np.eye(6)
    kf.F, kf.Q = model.motion.F(None, None, 0.1), model.motion.Q(None, None, 0.1)
    kf.H = np.eye(1, 6, 2)
    for k in range(T):
        if k:
            kf.predict()
        r = 0.1**2 if np.isnan(sig[k]) else sig[k] ** 2
        kf.update(z[k : k + 1] - 0.01, R=np.array([[r]]))
        np.testing.assert_allclose(res.mean[k], kf.x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(res.cov[k], kf.P, rtol=0, atol=1e-9)


@pytest.mark.parametrize("kind", ["ekf", "ukf", "pf", "grid"])
def test_reference_without_sigma_is_bit_identical(kind: str) -> None:
    """NaN sigmas (a column with no entry) give exactly the run without a column."""
    from roboloc.filters import (
        ExtendedKalmanFilter,
        Grid,
        GridFilter,
        ParticleFilter,
        UnscentedKalmanFilter,
        run_filter,
    )

    stream, pos, _ = _range_stream(2, 30)
    plain = Stream.from_arrays(stream.times, stream.codes, stream.values, names=stream.names)
    nan = Stream.from_arrays(
        stream.times,
        stream.codes,
        stream.values,
        names=stream.names,
        sigmas=np.full(len(stream), np.nan),
    )
    model = _range_model(0.2)
    prior = _prior(pos[0])
    if kind == "grid":
        from roboloc.models.motion import RandomWalk

        model = StateSpaceModel(
            RandomWalk(2, 0.05),
            {
                n: UwbRange(ANCHORS[n[2:]], tag_height=TAG, noise=Gaussian1D(0.2))
                for n in model.sensors
            },
        )
        prior = Gaussian(pos[0], 0.1 * np.eye(2))
        filt: Any = GridFilter(Grid.regular((0.0, 0.0), (8.0, 6.0), 0.1))
    else:
        filt = {
            "ekf": ExtendedKalmanFilter(),
            "ukf": UnscentedKalmanFilter(),
            "pf": ParticleFilter(n_particles=300),
        }[kind]
    a = run_filter(filt, model, prior, plain, backend="reference", rng=3)
    b = run_filter(filt, model, prior, nan, backend="reference", rng=3)
    np.testing.assert_array_equal(a.mean, b.mean)
    np.testing.assert_array_equal(a.cov, b.cov)
    c = run_filter(filt, model, prior, stream, backend="reference", rng=3)
    assert np.max(np.abs(c.mean - a.mean)) > 1e-4  # and a real sigma column changes the run


@pytest.mark.parametrize("kind", ["pf", "grid"])
def test_reference_particle_and_grid_use_the_scaled_family(kind: str) -> None:
    """A Student-t range: the run with sigma_row equals the run on a model whose noise is
    that family with its scale times sqrt(sigma_row^2 / var), built here by hand (rows
    alternate between two sigmas, so one model per sigma is one sensor per row kind)."""
    from roboloc.filters import Grid, GridFilter, ParticleFilter, run_filter
    from roboloc.models.motion import RandomWalk

    nz = StudentT(0.2, nu=4.0, bias=0.05)
    T = 12
    t = np.repeat(np.arange(T) * 0.1, 2)
    names = ["r/A1", "r/A2"] * T
    rng = np.random.default_rng(8)
    z = np.tile([3.6, 5.0], T) + 0.05 * rng.standard_normal(2 * T)
    sig = np.tile([0.05, np.nan], T)

    def model(n1: Any) -> StateSpaceModel:
        return StateSpaceModel(
            RandomWalk(2, 0.01),
            {
                "r/A1": UwbRange(ANCHORS["A1"], tag_height=TAG, noise=n1),
                "r/A2": UwbRange(ANCHORS["A2"], tag_height=TAG, noise=nz),
            },
        )

    k = 0.05**2 / nz.var
    by_hand = StudentT(0.2 * math.sqrt(k), nu=4.0, bias=0.05)
    prior = Gaussian(np.array([3.0, 2.0]), 0.3 * np.eye(2))
    filt: Any = (
        GridFilter(Grid.regular((0.0, 0.0), (8.0, 6.0), 0.1))
        if kind == "grid"
        else ParticleFilter(n_particles=500)
    )
    got = run_filter(
        filt,
        model(nz),
        prior,
        Stream.from_arrays(t, names, z, sigmas=sig),
        backend="reference",
        rng=4,
    )
    want = run_filter(
        filt, model(by_hand), prior, Stream.from_arrays(t, names, z), backend="reference", rng=4
    )
    np.testing.assert_allclose(got.mean, want.mean, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.cov, want.cov, rtol=0, atol=1e-9)
    plain = run_filter(
        filt, model(nz), prior, Stream.from_arrays(t, names, z), backend="reference", rng=4
    )
    assert np.max(np.abs(plain.cov - got.cov)) > 1e-4


# --------------------------------------------------------------------------------------------
# end to end: a log whose rows have their own true noise


def _cv_truth(seed: int, T: float, q: float, rate: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """Positions sampled exactly from the constant-velocity model the filter uses."""
    rng = np.random.default_rng(seed)
    cv = ConstantVelocity(2, q)
    dt = 1.0 / rate
    n = round(T * rate) + 1
    x = np.array([4.0, 3.0, 0.15, 0.1])
    L = np.linalg.cholesky(cv.Q(None, None, dt))
    out = np.empty((n, 4))
    for k in range(n):
        out[k] = x
        x = cv.f(x, None, dt) + L @ rng.standard_normal(4)
    return np.arange(n) * dt, out


def _varying_noise_log(seed: int, T: float = 30.0, q: float = 0.01) -> Log:
    """Ranges to the four anchors every 0.1 s; each row's true noise sd is 0.05 or 0.5 m (at
    random, half each) and the ``sigma`` column holds that sd."""
    t, X = _cv_truth(seed, T, q)
    rng = np.random.default_rng(seed + 500)
    A = np.array(list(ANCHORS.values()))
    d = np.sqrt(np.sum((X[:, None, :2] - A[None, :, :2]) ** 2, axis=-1) + (TAG - A[:, 2]) ** 2)
    sd = np.where(rng.random(d.shape) < 0.5, 0.05, 0.5)
    z = d + sd * rng.standard_normal(d.shape)
    uwb = pd.DataFrame(
        {
            "t": np.repeat(t, 4),
            "anchor_id": np.tile(list(ANCHORS), t.size),
            "range_m": z.reshape(-1),
            "sigma": sd.reshape(-1),
        }
    )
    truth = pd.DataFrame({"t": t, "x": X[:, 0], "y": X[:, 1]})
    meta = {"scenario": "sigma", "tag_height": TAG, "dims": 2}
    return Log(meta, _anchors_df(), truth, {"uwb_range": uwb})


def _errors(est: Any, log: Log) -> tuple[np.ndarray, np.ndarray]:
    tr = log.truth
    truth = np.column_stack([np.interp(est.t, tr["t"], tr[c]) for c in ("x", "y")])
    return est.position - truth, est.position_cov


def test_sigma_column_lowers_the_ekf_error_and_keeps_nees_in_bounds() -> None:
    """The statistical claim: with rows of true sd 0.05 m and 0.5 m (half each) and the column
    holding that sd, the EKF weights each range by its own variance (the best linear
    estimator for this noise), so its RMSE is below the run that gives every row the same
    variance (the rows' mean variance, so that run is matched on average): here by a factor
    of about 2, asserted per seed at 0.8. The run with the column is the filter of the true
    model, so its NEES (subsampled every 3 s, ~independent) lies in the two-sided 99 %
    chi-square bounds over the seeds."""
    from roboloc.eval.consistency import chi2_bounds, nees
    from roboloc.pipeline import RunConfig, localize

    q = 0.01
    nominal = math.sqrt((0.05**2 + 0.5**2) / 2.0)
    cfg = RunConfig.from_dict(
        {
            "filter": "ekf",
            "bias": {"uwb_range": False},
            "sensor": {"uwb_range": {"gate_prob": 1.0, "sigma": nominal, "robust": "none"}},
            "motion": {"accel_psd": q},
            "prior": {"velocity_sigma": 0.3},
        }
    )
    vals = []
    for seed in range(4):
        log = _varying_noise_log(seed, q=q)
        plain = Log(
            log.meta, log.anchors, log.truth, {"uwb_range": log["uwb_range"].drop(columns="sigma")}
        )
        e_sig, P_sig = _errors(localize(log, cfg), log)
        e_plain, _ = _errors(localize(plain, cfg), log)
        rmse_sig = float(np.sqrt(np.mean(np.sum(e_sig**2, axis=1))))
        rmse_plain = float(np.sqrt(np.mean(np.sum(e_plain**2, axis=1))))
        assert rmse_sig < 0.8 * rmse_plain, (seed, rmse_sig, rmse_plain)
        vals.append(nees(e_sig, P_sig)[10::30])
    v = np.concatenate(vals)
    lo, hi = chi2_bounds(2, v.size, 0.99)
    assert lo <= v.mean() <= hi, (v.mean(), lo, hi)


# --------------------------------------------------------------------------------------------
# every compiled backend equals the reference loop with the sigma column


def _with_sigmas(stream: Stream, model: StateSpaceModel, seed: int) -> Stream:
    """``stream`` with a sigma on 4 of 5 scalar-sensor rows (0.3 .. 3 times the configured
    sd, log-uniform), none on other rows."""
    rng = np.random.default_rng(seed)
    names = np.asarray(stream.names, dtype=object)[stream.codes]
    sd = np.full(len(stream), np.nan)
    for i, nm in enumerate(names):
        s = model.sensors.get(nm)
        if s is not None and int(s.dim) == 1 and i % 5:
            sd[i] = math.sqrt(float(s.R(None)[0, 0])) * math.exp(rng.uniform(-1.2, 1.1))
    return Stream.from_arrays(
        stream.times,
        stream.codes,
        stream.values,
        names=stream.names,
        width=stream.widths,
        sigmas=sd,
    )


def _both(filt: Any, model: Any, prior: Any, stream: Stream, **kw: Any) -> tuple[Any, Any]:
    from roboloc.filters import run_filter

    ref = run_filter(filt, model, prior, stream, backend="reference", **kw)
    fast = run_filter(filt, model, prior, stream, backend="compiled", **kw)
    return ref, fast


def _assert_close(ref: Any, fast: Any, atol: float = 1e-9) -> None:
    np.testing.assert_allclose(fast.mean, ref.mean, rtol=0, atol=atol)
    np.testing.assert_allclose(fast.cov, ref.cov, rtol=0, atol=atol)
    for nm in ref.traces:
        np.testing.assert_allclose(fast.traces[nm].S, ref.traces[nm].S, rtol=0, atol=atol)
        np.testing.assert_array_equal(fast.traces[nm].accepted, ref.traces[nm].accepted)


@pytest.mark.parametrize("kind", ["ekf", "ukf", "kf"])
def test_gaussian_backend_equals_reference_with_sigmas(kind: str) -> None:
    from roboloc.filters import ExtendedKalmanFilter, KalmanFilter, UnscentedKalmanFilter
    from roboloc.models.sensors import Barometer

    if kind == "kf":
        rng = np.random.default_rng(5)
        T = 120
        t = np.arange(T) * 0.1
        z = 1.0 + 0.1 * t + 0.1 * rng.standard_normal(T)
        model = StateSpaceModel(
            ConstantVelocity(3, 0.02), {"baro": Barometer(6, 2, Gaussian1D(0.1, bias=0.01))}
        )
        stream = _with_sigmas(Stream.from_arrays(t, ["baro"] * T, z), model, 1)
        prior: Any = Gaussian(np.zeros(6), np.eye(6))
        filt: Any = KalmanFilter()
        gate = None
    else:
        s, pos, _ = _range_stream(3, 120)
        model = _range_model(0.2)
        stream = _with_sigmas(s, model, 2)
        prior = _prior(pos[0])
        filt = ExtendedKalmanFilter() if kind == "ekf" else UnscentedKalmanFilter()
        gate = {"r/A2": 0.99}
    ref, fast = _both(filt, model, prior, stream, gate_prob=gate)
    assert fast.backend == "gaussian", fast.backend_reason
    _assert_close(ref, fast)


def test_eskf_backend_equals_reference_with_sigmas() -> None:
    from roboloc.filters.eskf import ErrorStateEKF
    from test_backend_eskf import GATES, _flight
    from test_backend_eskf import _model as eskf_model

    model = eskf_model(True)
    prior, stream, u0 = _flight(model, 0.4, (0.02, -0.03, 0.4), 1)
    stream = _with_sigmas(stream, model, 3)
    assert stream.has_sigmas
    ref, fast = _both(ErrorStateEKF(), model, prior, stream, u0=u0, on_nan="skip", gate_prob=GATES)
    assert fast.backend == "eskf", fast.backend_reason
    np.testing.assert_allclose(fast.mean, ref.mean, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(fast.cov, ref.cov, rtol=1e-9, atol=1e-9)
    assert fast.n_gated == ref.n_gated


def test_grid_backend_equals_reference_with_sigmas() -> None:
    from roboloc.filters import Grid, GridFilter
    from roboloc.models.motion import RandomWalk

    s, pos, _ = _range_stream(4, 40)
    nz = {"r/A1": Gaussian1D(0.2, 0.02), "r/A2": StudentT(0.15, 5.0), "r/A3": Gaussian1D(0.2)}
    model = StateSpaceModel(
        RandomWalk(2, 0.05),
        {
            n: UwbRange(ANCHORS[n[2:]], tag_height=TAG, noise=nz.get(n, Gaussian1D(0.3)))
            for n in (f"r/{a}" for a in ANCHORS)
        },
    )
    stream = _with_sigmas(s, model, 4)
    filt = GridFilter(Grid.regular((0.0, 0.0), (8.0, 6.0), 0.1))
    ref, fast = _both(filt, model, Gaussian(pos[0], 0.1 * np.eye(2)), stream)
    assert fast.backend == "grid", fast.backend_reason
    _assert_close(ref, fast)


def test_particle_backend_agrees_with_reference_with_sigmas() -> None:
    """Statistical: the compiled and reference particle filters draw different random
    numbers, so they agree only to Monte Carlo error. The test statistic is the posterior
    spread, which the sigma column changes several-fold here (half the rows 0.05 m against a
    configured 0.36 m): the time-averaged posterior variance of the two paths agrees within
    25 % (Monte Carlo error of 4000 particles averaged over 100 epochs: a few %), and both
    differ from the run without the column by more than a factor 2; the means differ by less
    than half the posterior sd (Monte Carlo error ~ sd / sqrt(ESS))."""
    from roboloc.filters import ParticleFilter, run_filter

    s, pos, _ = _range_stream(6, 100)
    model = _range_model(math.sqrt((0.05**2 + 0.5**2) / 2.0), q=0.05)
    prior = _prior(pos[0])
    pf = ParticleFilter(n_particles=4000)
    ref, fast = _both(pf, model, prior, s, rng=11)
    assert fast.backend == "particle", fast.backend_reason
    plain_s = Stream.from_arrays(s.times, s.codes, s.values, names=s.names)
    plain = run_filter(pf, model, prior, plain_s, backend="compiled", rng=11)

    def spread(r: Any) -> float:
        return float(np.mean(np.trace(r.cov[10:, :2, :2], axis1=1, axis2=2)))

    v_ref, v_fast, v_plain = spread(ref), spread(fast), spread(plain)
    assert 0.8 < v_fast / v_ref < 1.25, (v_fast, v_ref)
    assert v_plain > 2.0 * max(v_fast, v_ref), (v_plain, v_fast, v_ref)
    d = np.sqrt(np.mean(np.sum((fast.mean[10:, :2] - ref.mean[10:, :2]) ** 2, axis=1)))
    assert d < 0.5 * math.sqrt(v_ref), (d, v_ref)
