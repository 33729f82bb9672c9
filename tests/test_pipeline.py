"""roboloc.pipeline: strict config, build_run, localize with every filter, oracles.

Independent answers: a hand-built ``run_filter(KalmanFilter(), ...)`` (the KF path), the true
trajectory of a log simulated here with the filter's own models (NEES against chi-square
bounds), closed-form geometry for the multilateration prior, a known simulated range bias.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from roboloc.calibrate.noisefile import NoiseModel, SensorNoise
from roboloc.core import Gaussian, StateSpaceModel, Stream
from roboloc.errors import ConfigError, DataError, ObservabilityError
from roboloc.eval.consistency import chi2_bounds, nees
from roboloc.filters import KalmanFilter, run_filter
from roboloc.io.log import Log, read_log, write_log
from roboloc.models.motion import ConstantVelocity
from roboloc.models.sensors import PositionFix
from roboloc.pipeline import (
    RunConfig,
    build_run,
    localize,
    multilaterate,
    multilaterate_tdoa,
    plan_run,
    run_from_cli,
)
from roboloc.sim import simulate_to_dir

ANCHORS = {
    "A1": (0.0, 0.0, 2.0),
    "A2": (8.0, 0.0, 2.0),
    "A3": (8.0, 6.0, 2.0),
    "A4": (0.0, 6.0, 2.0),
}
TAG = 0.3
Q = 0.01  # m^2/s^3, white-acceleration PSD of the simulated truth (and of the filters)
#: The filter's own (exact) model on the bias-free logs below: no bias states and no gate
#: (the packaged defaults turn both on for uncalibrated data; tests of those are further down).
# the model the test logs are simulated from: Gaussian ranges without biases, so no bias
# states, no gate and the plain Gaussian update (the defaults add all three)
EXACT = {
    "bias": {"uwb_range": False},
    "sensor": {"uwb_range": {"gate_prob": 1.0, "robust": "none"}},
}


def exact(d: dict | None = None) -> RunConfig:
    """RunConfig of ``d`` on top of :data:`EXACT` (``d`` wins, section by section)."""
    d = dict(d or {})
    merged = {**EXACT, **d}
    merged["bias"] = {**EXACT["bias"], **d.get("bias", {})}
    sens = {k: dict(v) for k, v in EXACT["sensor"].items()}
    for k, v in d.get("sensor", {}).items():
        sens[k] = {**sens.get(k, {}), **v}
    merged["sensor"] = sens
    return RunConfig.from_dict(merged)


def _cv_truth(seed: int, T: float = 30.0, rate: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """Positions sampled exactly from the constant-velocity model the filters use."""
    rng = np.random.default_rng(seed)
    cv = ConstantVelocity(2, Q)
    dt = 1.0 / rate
    n = round(T * rate) + 1
    x = np.array([3.0, 2.5, 0.15, 0.1])
    L = np.linalg.cholesky(cv.Q(None, None, dt))
    out = np.empty((n, 4))
    for k in range(n):
        out[k] = x
        x = cv.f(x, None, dt) + L @ rng.standard_normal(4)
    return np.arange(n) * dt, out


def _anchors_df() -> pd.DataFrame:
    return pd.DataFrame(
        {
            "anchor_id": list(ANCHORS),
            "x": [a[0] for a in ANCHORS.values()],
            "y": [a[1] for a in ANCHORS.values()],
            "z": [a[2] for a in ANCHORS.values()],
        }
    )


def range_log(
    seed: int, *, sigma: float = 0.1, bias: dict[str, float] | None = None, T: float = 30.0
) -> Log:
    """A 2-D log: CV truth at 10 Hz, ranges to all four anchors every epoch."""
    t, X = _cv_truth(seed, T)
    rng = np.random.default_rng(seed + 1000)
    rows_t, rows_a, rows_r = [], [], []
    for k in range(t.size):
        for a, p in ANCHORS.items():
            d = math.sqrt((X[k, 0] - p[0]) ** 2 + (X[k, 1] - p[1]) ** 2 + (TAG - p[2]) ** 2)
            rows_t.append(t[k])
            rows_a.append(a)
            rows_r.append(d + (bias or {}).get(a, 0.0) + sigma * rng.standard_normal())
    uwb = pd.DataFrame({"t": rows_t, "anchor_id": rows_a, "range_m": rows_r})
    truth = pd.DataFrame({"t": t, "x": X[:, 0], "y": X[:, 1]})
    return Log(
        meta={"scenario": "test", "tag_height": TAG, "dims": 2},
        anchors=_anchors_df(),
        truth=truth,
        tables={"uwb_range": uwb},
    )


def _pos_nees(est, log: Log, every: int = 1) -> np.ndarray:
    tr = log.truth
    truth = np.column_stack([np.interp(est.t, tr["t"], tr[c]) for c in ("x", "y")])
    e = est.position - truth
    return nees(e[::every], est.position_cov[::every])


def _rmse(est, log: Log) -> float:
    tr = log.truth
    truth = np.column_stack([np.interp(est.t, tr["t"], tr[c]) for c in ("x", "y")])
    return float(np.sqrt(np.mean(np.sum((est.position - truth) ** 2, axis=1))))


# --------------------------------------------------------------------------------------------
# filters on simulated ranges


@pytest.mark.parametrize("filt", ["ekf", "ukf"])
def test_gaussian_filters_consistent_on_ranges(filt: str) -> None:
    # Monte Carlo NEES: 6 logs, every 3 s (the filter forgets within ~1 s at 10 Hz, so
    # subsampled epochs are close to independent); the mean of K chi2(2) values must lie in
    # the two-sided 99 % bounds.
    vals, rmses = [], []
    for seed in range(6):
        log = range_log(seed)
        cfg = exact({"filter": filt, "motion": {"accel_psd": Q}, "prior": {"velocity_sigma": 0.3}})
        est = localize(log, cfg)
        vals.append(_pos_nees(est, log)[10::30])
        rmses.append(_rmse(est, log))
    v = np.concatenate(vals)
    lo, hi = chi2_bounds(2, v.size, 0.99)
    assert lo <= v.mean() <= hi, (v.mean(), lo, hi)
    assert max(rmses) < 0.7 * 0.1  # below the range sigma (single-epoch GDOP ~ sigma / sqrt 2)


def test_particle_filter_consistent_on_ranges() -> None:
    log = range_log(3)
    cfg = exact(
        {
            "filter": "pf",
            "seed": 7,
            "motion": {"accel_psd": Q},
            "prior": {"velocity_sigma": 0.3},
            "particles": {"n_particles": 2000},
        }
    )
    est = localize(log, cfg)
    v = _pos_nees(est, log)[10::30]
    lo, hi = chi2_bounds(2, v.size, 0.999)
    assert lo <= v.mean() <= hi, (v.mean(), lo, hi)
    assert _rmse(est, log) < 0.8 * 0.1
    assert est.ess is not None and np.all(est.ess > 0)
    # same seed -> same bytes
    again = localize(log, cfg)
    np.testing.assert_array_equal(again.mean, est.mean)


def test_grid_filter_runs_random_walk_on_ranges() -> None:
    log = range_log(4, T=10.0)
    cfg = RunConfig.from_dict({"filter": "grid", "grid": {"resolution": 0.1}})
    plan = plan_run(log, cfg)
    assert plan.resolved["motion"] == "random_walk" and plan.state_names == ("x", "y")
    est = localize(log, cfg)
    assert _rmse(est, log) < 0.15


def test_kf_path_equals_hand_built_run_filter() -> None:
    # QR position fixes + constant velocity: linear, so the KF; oracle = the direct call
    t, X = _cv_truth(5, 20.0, rate=2.0)
    rng = np.random.default_rng(9)
    z = X[:, :2] + 0.02 * rng.standard_normal((t.size, 2))
    qr = pd.DataFrame({"t": t, "marker_id": "Q", "x": z[:, 0], "y": z[:, 1]})
    log = Log({}, _anchors_df(), pd.DataFrame({"t": t, "x": X[:, 0], "y": X[:, 1]}), {"qr": qr})
    cfg = RunConfig.from_dict(
        {
            "filter": "kf",
            "sensors": ["qr"],
            "motion": {"accel_psd": 0.05},
            "sensor": {"qr": {"sigma": 0.02}},
            "prior": {"kind": "given", "position": [3.0, 2.5], "position_sigma": 0.5},
        }
    )
    est = localize(log, cfg)
    model = StateSpaceModel(ConstantVelocity(2, 0.05), {"qr": PositionFix(state_dim=4, sigma=0.02)})
    prior = Gaussian(np.array([3.0, 2.5, 0.0, 0.0]), np.diag([0.25, 0.25, 0.25, 0.25]))
    stream = Stream.merge({"qr": (t, z)})
    ref = run_filter(KalmanFilter(), model, prior, stream)
    np.testing.assert_allclose(est.mean, ref.mean, rtol=0, atol=1e-12)
    np.testing.assert_allclose(est.cov, ref.cov, rtol=0, atol=1e-12)
    # kf refuses the non-linear range model
    with pytest.raises(ConfigError, match="ekf"):
        plan_run(range_log(0, T=2.0), RunConfig.from_dict({"filter": "kf"}))


def test_paper_lab_simulated_log_ekf(tmp_path) -> None:
    # the shipped scenario through simulate_to_dir; A2 is behind a metal cabinet (NLOS), so
    # bias estimation must find its extra path (0.25 m + NLOS mean ~0.3 m), the others ~0.05
    scenario = Path(__file__).resolve().parents[1] / "examples" / "paper_lab.toml"
    out = simulate_to_dir(scenario, tmp_path / "log", seed=1)
    # constant biases here (the default bias random walk would let them wander)
    cfg = RunConfig.from_dict(
        {"sensors": ["uwb_range"], "bias": {"uwb_range": True, "range_walk": 0.0}}
    )
    est = localize(out, cfg)
    b = dict(zip(est.state_names, est.mean[-1], strict=True))
    assert b["b_A2"] > 0.35 and all(abs(b[k]) < 0.2 for k in ("b_A1", "b_A3", "b_A4"))
    assert est.resolved["prior"] == "multilateration"


# --------------------------------------------------------------------------------------------
# bias augmentation


def test_range_bias_augmentation_recovers_bias_and_restores_consistency() -> None:
    true_bias = {"A1": 0.3, "A2": -0.2, "A3": 0.0, "A4": 0.15}
    log = range_log(11, sigma=0.05, bias=true_bias, T=60.0)
    x0 = [float(log.truth["x"].iloc[0]), float(log.truth["y"].iloc[0])]
    base = {
        "motion": {"accel_psd": Q},
        "prior": {"kind": "given", "position": x0, "position_sigma": 0.05, "velocity_sigma": 0.3},
        "sensor": {"uwb_range": {"sigma": 0.05}},
    }
    # constant biases, the exact model: no walk and no jumps
    aug = exact(
        {
            **base,
            "bias": {"uwb_range": True, "range_sigma0": 0.5, "range_walk": 0.0, "jump_time": 0.0},
        }
    )
    est = localize(log, aug)
    names = list(est.state_names)
    for a, b in true_bias.items():
        i = names.index(f"b_{a}")
        sd = math.sqrt(est.cov[-1, i, i])
        assert abs(est.mean[-1, i] - b) < 3.0 * sd, (a, est.mean[-1, i], b, sd)
        assert sd < 0.05
    v_aug = _pos_nees(est, log)[100::30]
    lo, hi = chi2_bounds(2, v_aug.size, 0.99)
    assert lo <= v_aug.mean() <= hi, v_aug.mean()
    # ignoring the bias (assumed 0) or assuming a wrong one: the NEES is far too large
    for wrong in (0.0, -0.15):
        cfg = exact({**base, "sensor": {"uwb_range": {"sigma": 0.05, "bias": wrong}}})
        v = _pos_nees(localize(log, cfg), log)[100::30]
        assert v.mean() > 3.0 * hi, (wrong, v.mean())


# --------------------------------------------------------------------------------------------
# gating


def test_gate_rejects_outlier_and_matches_deleted_row() -> None:
    log = range_log(2, T=10.0)
    uwb = log.tables["uwb_range"].copy()
    i = 4 * 50 + 1  # epoch 50, anchor A2 (three other ranges in the same epoch)
    bad = uwb.copy()
    bad.loc[i, "range_m"] += 5.0
    cfg = exact({"sensor": {"uwb_range": {"gate_prob": 0.99999}}})
    est = localize(Log(log.meta, log.anchors, log.truth, {"uwb_range": bad}), cfg)
    assert est.n_gated == {
        "uwb_range/A1": 0,
        "uwb_range/A2": 1,
        "uwb_range/A3": 0,
        "uwb_range/A4": 0,
    }
    tr = est.traces["uwb_range/A2"]
    assert not tr.accepted[50] and tr.nis[50] > 1000
    dropped = uwb.drop(index=i).reset_index(drop=True)
    ref = localize(Log(log.meta, log.anchors, log.truth, {"uwb_range": dropped}), cfg)
    np.testing.assert_allclose(est.mean, ref.mean, rtol=0, atol=1e-12)
    np.testing.assert_allclose(est.cov, ref.cov, rtol=0, atol=1e-12)
    # without the gate the outlier pulls the estimate away
    free = localize(Log(log.meta, log.anchors, log.truth, {"uwb_range": bad}), exact())
    assert np.max(np.abs(free.mean[50, :2] - ref.mean[50, :2])) > 0.05


# --------------------------------------------------------------------------------------------
# multilateration prior


def test_multilateration_exact_on_noise_free_ranges() -> None:
    A = np.array(list(ANCHORS.values()))
    for p in ([3.1, 2.2], [0.5, 5.0], [7.2, 1.0]):
        d = np.sqrt(np.sum((np.array(p) - A[:, :2]) ** 2, axis=1) + (TAG - A[:, 2]) ** 2)
        g = multilaterate(A, d + 0.07, 0.1, dims=2, tag_height=TAG, bias=0.07)
        np.testing.assert_allclose(g.mean, p, rtol=0, atol=1e-9)
        # TDOA with A1 as reference: z = |p - b| - |p - a|
        g2 = multilaterate_tdoa(
            A[[0, 0, 0]], A[[1, 2, 3]], d[1:] - d[0], 0.1, dims=2, tag_height=TAG, x0=[4.0, 3.0]
        )
        np.testing.assert_allclose(g2.mean, p, rtol=0, atol=1e-9)
    # 3-D with 5 anchors
    A3 = np.array([[0, 0, 0], [8, 0, 2.5], [8, 6, 0.2], [0, 6, 2.8], [4, 3, 3.0]], float)
    p3 = np.array([2.0, 4.0, 1.1])
    d3 = np.linalg.norm(p3 - A3, axis=1)
    np.testing.assert_allclose(multilaterate(A3, d3, dims=3).mean, p3, rtol=0, atol=1e-9)
    with pytest.raises(ObservabilityError):
        multilaterate(A[:2], d[:2], dims=2, tag_height=TAG)


def test_multilateration_noisy_within_covariance() -> None:
    A = np.array(list(ANCHORS.values()))
    rng = np.random.default_rng(0)
    p = np.array([2.5, 4.0])
    d = np.sqrt(np.sum((p - A[:, :2]) ** 2, axis=1) + (TAG - A[:, 2]) ** 2)
    vals = []
    for _ in range(400):
        g = multilaterate(A, d + 0.1 * rng.standard_normal(4), 0.1, dims=2, tag_height=TAG)
        e = g.mean - p
        vals.append(e @ np.linalg.solve(g.cov, e))
    lo, hi = chi2_bounds(2, len(vals), 0.99)
    assert lo <= np.mean(vals) <= hi


def test_prior_from_multilateration_in_build_run() -> None:
    log = range_log(1, sigma=0.1)
    model, prior, stream, filt = build_run(log, exact())
    assert isinstance(filt, type(filt)) and prior.dim == 4
    assert set(model.sensors) == {f"uwb_range/{a}" for a in ANCHORS}
    x0 = log.truth[["x", "y"]].iloc[0].to_numpy()
    e = prior.mean[:2] - x0
    assert e @ np.linalg.solve(prior.cov[:2, :2], e) < 13.8  # chi2(2) 99.9 %
    assert len(stream) == len(log.tables["uwb_range"])


# --------------------------------------------------------------------------------------------
# unicycle with odometry as control, TUM via evo


def unicycle_log(seed: int, T: float = 20.0) -> Log:
    rng = np.random.default_rng(seed)
    dt = 0.02
    t = np.arange(int(T / dt) + 1) * dt
    v = 0.4 + 0.1 * np.sin(0.3 * t)
    w = 0.3 * np.sin(0.2 * t)
    yaw = np.concatenate([[0.5], 0.5 + np.cumsum(w[:-1] * dt)])
    x = np.concatenate([[2.0], 2.0 + np.cumsum(v[:-1] * np.cos(yaw[:-1]) * dt)])
    y = np.concatenate([[2.0], 2.0 + np.cumsum(v[:-1] * np.sin(yaw[:-1]) * dt)])
    odo = pd.DataFrame(
        {
            "t": t,
            "v": v + 0.01 * rng.standard_normal(t.size),
            "omega": w + 0.01 * rng.standard_normal(t.size),
        }
    )
    rows = []
    for k in range(0, t.size, 5):
        for a, p in ANCHORS.items():
            d = math.sqrt((x[k] - p[0]) ** 2 + (y[k] - p[1]) ** 2 + (TAG - p[2]) ** 2)
            rows.append((t[k], a, d + 0.1 * rng.standard_normal()))
    uwb = pd.DataFrame(rows, columns=["t", "anchor_id", "range_m"])
    truth = pd.DataFrame({"t": t, "x": x, "y": y, "yaw": yaw})
    return Log({"tag_height": TAG}, _anchors_df(), truth, {"uwb_range": uwb, "odometry": odo})


def test_unicycle_auto_motion_and_tum_matches_evo(tmp_path) -> None:
    from evo.tools.file_interface import read_tum_trajectory_file

    from roboloc.io.estimate import write_estimate

    log = unicycle_log(0)
    cfg = exact({"prior": {"heading": 0.5, "heading_sigma": 0.2}})
    est = localize(log, cfg)
    assert est.resolved["motion"] == "unicycle" and est.state_names == ("x", "y", "yaw")
    assert _rmse(est, log) < 0.1
    out = write_estimate(est, tmp_path / "est")
    traj = read_tum_trajectory_file(out / "trajectory.tum")
    np.testing.assert_allclose(traj.timestamps, est.t, rtol=0, atol=1e-9)
    np.testing.assert_allclose(traj.positions_xyz[:, :2], est.position, rtol=0, atol=1e-9)
    np.testing.assert_allclose(traj.positions_xyz[:, 2], 0.0, atol=0)
    q = traj.orientations_quat_wxyz  # w x y z
    yaw = 2.0 * np.arctan2(q[:, 3], q[:, 0])
    d = (yaw - est.yaw + np.pi) % (2 * np.pi) - np.pi
    np.testing.assert_allclose(d, 0.0, atol=1e-9)


# --------------------------------------------------------------------------------------------
# strict configuration and layout errors


def test_config_unknown_key_wrong_type_unknown_filter(tmp_path) -> None:
    f = tmp_path / "run.toml"
    f.write_text('filter = "ekf"\n[motion]\naccel_psdd = 0.1\n')
    with pytest.raises(ConfigError, match=r"run\.toml.*'motion\.accel_psdd': unknown key"):
        RunConfig.load(f)
    f.write_text('[particles]\nn_particles = "many"\n')
    with pytest.raises(ConfigError, match=r"run\.toml.*'particles\.n_particles'.*integer"):
        RunConfig.load(f)
    f.write_text('filter = "kalman"\n')
    with pytest.raises(ConfigError, match=r"'filter'.*\['kf', 'ekf', 'ukf', 'grid', 'pf'\]"):
        RunConfig.load(f)
    f.write_text("[sensor.uwb_range]\ngate_prob = 1.5\n")
    with pytest.raises(ConfigError, match=r"sensor\.uwb_range\.gate_prob"):
        RunConfig.load(f)
    with pytest.raises(ConfigError, match=r"overrides: key 'sensors'.*'lidar'"):
        RunConfig.load(overrides={"sensors": ["lidar"]})
    # flags override the file
    f.write_text('filter = "ukf"\nseed = 3\n')
    cfg = RunConfig.load(f, overrides={"filter": "pf", "seed": None})
    assert cfg.filter == "pf" and cfg.seed == 3


def test_requested_sensor_missing_from_log() -> None:
    log = range_log(0, T=2.0)
    with pytest.raises(DataError, match=r"'imu' requested.*it has \['uwb_range'\]"):
        plan_run(log, RunConfig.load(overrides={"sensors": ["uwb_range", "imu"]}))


def test_noise_model_for_a_different_layout(tmp_path) -> None:
    log = range_log(0, T=2.0)
    nm = NoiseModel(
        sensors={
            "uwb_range": SensorNoise(sigma=0.12, bias=0.05),
            "uwb_range.A9": SensorNoise(bias=0.2),
        }
    )
    p = nm.save(tmp_path / "noise.toml")
    with pytest.raises(ConfigError, match=r"'uwb_range\.A9'.*anchor 'A9' is not in this log"):
        plan_run(log, RunConfig.load(overrides={"noise_file": str(p)}))
    plain = tmp_path / "plain.toml"
    plain.write_text("[uwb_tdoa]\nsigma = 0.1\n")
    with pytest.raises(ConfigError, match=r"no 'uwb_tdoa' table"):
        plan_run(log, RunConfig.load(overrides={"noise_file": str(plain)}))
    # a matching noise model is applied: per-anchor bias on top of the parent family
    good = NoiseModel(
        sensors={
            "uwb_range": SensorNoise(sigma=0.12, bias=0.05),
            "uwb_range.A2": SensorNoise(bias=0.2),
        }
    )
    pg = good.save(tmp_path / "good.toml")
    plan = plan_run(log, RunConfig.load(overrides={"noise_file": str(pg)}))
    a1, a2 = plan.model.sensors["uwb_range/A1"], plan.model.sensors["uwb_range/A2"]
    assert (a1.noise.sigma, a1.noise.bias) == (0.12, 0.05)
    assert (a2.noise.sigma, a2.noise.bias) == (0.12, 0.2)
    plain.write_text("[uwb_range]\nsigma = 0.2\nbias = 0.01\n[uwb_range.A3]\nbias = -0.1\n")
    plan = plan_run(log, RunConfig.load(overrides={"noise_file": str(plain)}))
    a3 = plan.model.sensors["uwb_range/A3"]
    assert (a3.noise.sigma, a3.noise.bias) == (0.2, -0.1)


def test_run_from_cli_writes_folder(tmp_path) -> None:
    from roboloc.io.estimate import read_estimate

    logdir = write_log(range_log(0, T=3.0), tmp_path / "log")
    out = run_from_cli(logdir, filter="ukf", sensors="uwb_range", out=tmp_path / "est", seed=1)
    est = read_estimate(out)
    assert est.result.filter_name == "UnscentedKalmanFilter"
    assert est.config["filter"] == "ukf" and est.config["seed"] == 1
    with pytest.raises(ConfigError, match="already exists"):
        run_from_cli(logdir, out=out)


def test_wheels_differential_drive_takes_wheel_base_from_meta() -> None:
    log = unicycle_log(1, T=10.0)
    odo, b = log.tables["odometry"], 0.3
    wheels = pd.DataFrame(
        {
            "t": odo["t"],
            "v_left": odo["v"] - 0.5 * b * odo["omega"],
            "v_right": odo["v"] + 0.5 * b * odo["omega"],
        }
    )
    tables = {"uwb_range": log.tables["uwb_range"], "wheels": wheels}
    cfg = exact({"prior": {"heading": 0.5, "heading_sigma": 0.2}})
    with pytest.raises(ConfigError, match=r"motion\.wheel_base: required"):
        plan_run(Log({"tag_height": TAG}, log.anchors, log.truth, tables), cfg)
    meta = {"tag_height": TAG, "wheel_base": b}
    est = localize(Log(meta, log.anchors, log.truth, tables), cfg)
    assert est.resolved["motion"] == "differential_drive"
    assert est.resolved["controls"] == ["wheels"]
    assert _rmse(est, log) < 0.1


def test_bias_augmentation_with_other_sensors_reads_full_state() -> None:
    log = range_log(0, T=5.0)
    tr = log.truth.iloc[::10]
    qr = pd.DataFrame({"t": tr["t"], "marker_id": "Q", "x": tr["x"], "y": tr["y"]})
    log = Log(log.meta, log.anchors, log.truth, {**log.tables, "qr": qr})
    plan = plan_run(log, RunConfig.from_dict({"bias": {"uwb_range": True}}))
    assert plan.model.dim == 4 + 4
    assert plan.model.sensors["qr"].state_dim == 8
    H = plan.model.sensors["uwb_range/A3"].H(plan.prior.mean)
    assert H.shape == (1, 8) and H[0, 6] == 1.0 and np.all(H[0, [4, 5, 7]] == 0.0)


# --------------------------------------------------------------------------------------------
# backend, dims, stored model, 3-D inertial kind


def qr3d_log(meta: dict, T: float = 10.0) -> Log:
    """QR fixes (x, y, z) of a CV truth at 2 Hz (z = 1 + 0.1 t)."""
    t, X = _cv_truth(5, T, rate=2.0)
    rng = np.random.default_rng(9)
    zc = 1.0 + 0.1 * t
    z = np.column_stack([X[:, :2], zc]) + 0.02 * rng.standard_normal((t.size, 3))
    qr = pd.DataFrame({"t": t, "marker_id": "Q", "x": z[:, 0], "y": z[:, 1], "z": z[:, 2]})
    truth = pd.DataFrame({"t": t, "x": X[:, 0], "y": X[:, 1], "z": zc})
    return Log(meta, _anchors_df(), truth, {"qr": qr})


def test_backend_key_validated_passed_and_recorded(tmp_path, monkeypatch) -> None:
    import importlib
    import tomllib

    from roboloc.io.estimate import write_estimate

    # the module (roboloc.pipeline.localize is also the name of the function it exports)
    plmod = importlib.import_module("roboloc.pipeline.localize")

    with pytest.raises(ConfigError, match=r"overrides: key 'backend'.*'reference'"):
        RunConfig.load(overrides={"backend": "fast"})
    f = tmp_path / "run.toml"
    f.write_text("backend = 3\n")
    with pytest.raises(ConfigError, match=r"run\.toml: key 'backend'"):
        RunConfig.load(f)
    seen: list[str] = []
    real = plmod.run_filter

    def spy(*args, backend="auto", **kw):
        seen.append(backend)
        return real(*args, backend=backend, **kw) if _has_backend(real) else real(*args, **kw)

    monkeypatch.setattr(plmod, "run_filter", spy)
    log = range_log(0, T=3.0)
    ref = localize(log, RunConfig.from_dict({"backend": "reference"}))
    auto = localize(log, RunConfig.from_dict({}))
    assert seen == ["reference", "auto"]
    # whichever engine ran, the Gaussian result is the reference's (1e-9)
    np.testing.assert_allclose(auto.mean, ref.mean, rtol=0, atol=1e-9)
    np.testing.assert_allclose(auto.cov, ref.cov, rtol=0, atol=1e-9)
    out = write_estimate(ref, tmp_path / "est")
    run = tomllib.loads((out / "run.toml").read_text())
    assert run["backend"] == getattr(ref.result, "backend", "reference") == "reference"
    assert run["config"]["backend"] == "reference"


def _has_backend(fn) -> bool:
    import inspect

    return "backend" in inspect.signature(fn).parameters


def test_dims_from_meta_config_and_flag(tmp_path) -> None:
    from roboloc.cli.main import main
    from roboloc.io.estimate import read_estimate
    from roboloc.pipeline import resolve_dims

    cfg = RunConfig.from_dict({"filter": "kf", "sensors": ["qr"]})
    assert cfg.dims is None and "dims" not in cfg.to_dict()
    log3 = qr3d_log({"dims": 3})
    plan = plan_run(log3, cfg)
    assert plan.state_names == ("x", "y", "z", "vx", "vy", "vz")
    assert plan.resolved["dims"] == 3 and plan.resolved["dims_from"] == "log"
    # the config (or --dims) wins over meta.toml
    plan2 = plan_run(log3, cfg.with_overrides({"dims": 2}))
    assert plan2.state_names == ("x", "y", "vx", "vy") and plan2.resolved["dims_from"] == "config"
    assert resolve_dims(cfg, qr3d_log({})) == 2  # no dims in meta.toml: 2
    with pytest.raises(ConfigError, match=r"meta\.toml: key 'dims'.*5"):
        resolve_dims(cfg, qr3d_log({"dims": 5}))
    # 3-D KF on the z fixes tracks the height (the 2-D run cannot)
    est = localize(log3, cfg)
    z_true = np.interp(est.t, log3.truth["t"], log3.truth["z"])
    assert np.sqrt(np.mean((est.mean[:, 2] - z_true) ** 2)) < 0.05
    # the CLI flag
    logdir = write_log(log3, tmp_path / "log")
    args = ["run", str(logdir), "--filter", "kf", "--sensors", "qr"]
    assert main([*args, "--out", str(tmp_path / "e3")]) == 0
    assert (
        main([*args, "--dims", "2", "--backend", "reference", "--out", str(tmp_path / "e2")]) == 0
    )
    e3, e2 = read_estimate(tmp_path / "e3"), read_estimate(tmp_path / "e2")
    assert e3.state_names[:3] == ("x", "y", "z") and e2.state_names == ("x", "y", "vx", "vy")
    assert e2.config["dims"] == 2 and e2.config["backend"] == "reference"
    # --dims takes 2 or 3: anything else is a usage error
    assert main([*args, "--dims", "4", "--out", str(tmp_path / "e4")]) == 2


def test_stored_model_round_trip_equals_planned_model() -> None:
    import json

    from roboloc.io.modelspec import model_from_dict, model_to_dict
    from roboloc.models.base import FunctionMotion

    log = range_log(0, T=3.0)
    tr = log.truth.iloc[::10]
    qr = pd.DataFrame({"t": tr["t"], "marker_id": "Q", "x": tr["x"], "y": tr["y"]})
    log = Log(log.meta, log.anchors, log.truth, {**log.tables, "qr": qr})
    cfg = RunConfig.from_dict(
        {
            "bias": {"uwb_range": True, "range_walk": 0.01},
            "sensor": {"uwb_range": {"noise": {"family": "student_t", "scale": 0.1, "nu": 5}}},
        }
    )
    plans = [plan_run(log, cfg), plan_run(unicycle_log(1, T=3.0), RunConfig.from_dict({}))]
    rng = np.random.default_rng(3)
    for plan in plans:
        spec = json.loads(json.dumps(model_to_dict(plan.model, plan.prior)))
        back = model_from_dict(spec)
        assert set(back.model.sensors) == set(plan.model.sensors)
        assert back.model.controls == plan.model.controls
        np.testing.assert_array_equal(back.prior.cov, plan.prior.cov)
        x = plan.prior.mean + 0.1 * rng.standard_normal(plan.model.dim)
        u = np.array([0.3, 0.1]) if plan.model.controls else None
        m0, m1 = plan.model.motion, back.model.motion
        for fn in ("f", "F", "Q"):
            np.testing.assert_array_equal(getattr(m1, fn)(x, u, 0.1), getattr(m0, fn)(x, u, 0.1))
        for k, s0 in plan.model.sensors.items():
            s1 = back.model.sensors[k]
            assert type(s1) is type(s0)
            np.testing.assert_array_equal(s1.h(x), s0.h(x))
            np.testing.assert_array_equal(s1.H(x), s0.H(x))
            np.testing.assert_array_equal(s1.R(x), s0.R(x))
            z = s0.h(x)
            np.testing.assert_array_equal(s1.logpdf(z, x), s0.logpdf(z, x))
    fm = FunctionMotion(lambda x, u, dt: x, 2, np.eye(2))
    with pytest.raises(DataError, match=r"motion: a FunctionMotion cannot be stored"):
        model_to_dict(StateSpaceModel(fm, {}), Gaussian(np.zeros(2), np.eye(2)))


def test_evaluate_reads_stored_model_not_the_noise_file(tmp_path) -> None:
    import json
    import subprocess
    import sys

    from roboloc.eval.run import evaluate_from_cli

    log = range_log(2, T=6.0)
    logdir = write_log(log, tmp_path / "log")
    noise = tmp_path / "noise.toml"
    noise.write_text("[uwb_range]\nsigma = 0.12\nbias = 0.0\n[uwb_range.A2]\nsigma = 0.3\n")
    est_dir = run_from_cli(logdir, sensors="uwb_range", noise=noise, out=tmp_path / "est")
    m1 = json.loads(evaluate_from_cli(est_dir, logdir, tmp_path / "m1.json").read_text())
    # the bound comes from the log's true model (truth_model.json), never from the run's
    # noise file: this written log has none, so there is no bound and the reason is given
    assert m1["metrics"]["pcrlb_rmse_m"] is None
    assert "no truth_model.json" in json.dumps(m1["details"]["bound"])
    # the A2 override is in the stored model (sigma 0.3), so it is not the config's default
    spec = json.loads((est_dir / "model.json").read_text())
    assert spec["sensors"]["uwb_range/A2"]["noise"]["sigma"] == 0.3
    # move the noise file away: evaluation gives the same metrics
    noise.rename(tmp_path / "moved.toml")
    m2 = json.loads(evaluate_from_cli(est_dir, logdir, tmp_path / "m2.json").read_text())
    assert m2["metrics"] == m1["metrics"]
    # evaluation imports neither the pipeline nor the filters
    code = (
        "import sys, roboloc.eval.run, roboloc.eval; "
        "bad = [m for m in sys.modules if m.startswith(('roboloc.pipeline', 'roboloc.filters'))]; "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_models_do_not_import_filters() -> None:
    import subprocess
    import sys

    code = (
        "import sys, roboloc.models, roboloc.models.inertial3d, roboloc.models.augment; "
        "bad = [m for m in sys.modules if m.startswith('roboloc.filters')]; "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


LEVER = (0.05, 0.0, 0.1)
ANCHORS3D = {
    "B0": (0.0, 0.0, 0.2),
    "B1": (6.0, 0.0, 2.8),
    "B2": (6.0, 5.0, 0.3),
    "B3": (0.0, 5.0, 2.7),
    "B4": (3.0, -1.0, 1.5),
    "B5": (3.0, 6.0, 0.5),
}


def inertial3d_log(seed: int = 0, T: float = 6.0) -> Log:
    """A 3-D flight sampled from the noise-free Inertial3D model at 100 Hz (level, turning at
    0.2 rad/s, accelerating forward at 0.2 m/s^2), noisy 6-axis IMU readings, TDOA of the
    antenna at LEVER every 0.04 s cycling through the pairs (B0, Bk)."""
    from roboloc.models.inertial3d import GRAVITY, Inertial3D, so3_exp

    rng = np.random.default_rng(seed)
    mot = Inertial3D(bias=False)
    dt = 0.01
    n = round(T / dt) + 1
    t = np.arange(n) * dt
    u = np.array([0.2, 0.0, GRAVITY, 0.0, 0.0, 0.2])
    X = np.empty((n, 9))
    X[0] = [2.0, 2.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.3]
    for k in range(1, n):
        X[k] = mot.f(X[k - 1], u, dt)
    imu = pd.DataFrame(
        {
            "t": t,
            **{c: u[i] + 0.05 * rng.standard_normal(n) for i, c in enumerate(["ax", "ay", "az"])},
            **{
                c: u[3 + i] + 0.005 * rng.standard_normal(n)
                for i, c in enumerate(["gx", "gy", "gz"])
            },
        }
    )
    q = X[:, :3] + np.einsum("kij,j->ki", so3_exp(X[:, 6:9]), np.asarray(LEVER))
    A = {k: np.asarray(v) for k, v in ANCHORS3D.items()}
    rows = []
    for j, k in enumerate(range(2, n, 4)):
        b = f"B{1 + j % 5}"
        d = np.linalg.norm(q[k] - A[b]) - np.linalg.norm(q[k] - A["B0"])
        rows.append((t[k], "B0", b, d + 0.05 * rng.standard_normal()))
    tdoa = pd.DataFrame(rows, columns=["t", "anchor_a", "anchor_b", "tdoa_m"])
    anchors = pd.DataFrame(
        {
            "anchor_id": list(ANCHORS3D),
            **{c: [a[i] for a in ANCHORS3D.values()] for i, c in enumerate("xyz")},
        }
    )
    truth = pd.DataFrame({"t": t, "x": q[:, 0], "y": q[:, 1], "z": q[:, 2]})  # the antenna
    meta = {"dims": 3, "tag_lever_arm": list(LEVER)}
    return Log(meta, anchors, truth, {"imu": imu, "uwb_tdoa": tdoa})


INERTIAL3D_CFG = {
    "sensors": ["imu", "uwb_tdoa"],
    "motion": {"accel_sigma": 0.05, "gyro_sigma": 0.005, "control_rate_hz": 50.0},
    "sensor": {"uwb_tdoa": {"sigma": 0.05, "robust": "none"}},  # Gaussian, as simulated
    "prior": {"heading": 0.3, "heading_sigma": 0.1, "velocity_sigma": 0.1, "reduce": "median"},
    "bias": {"imu": True, "accel_bias_walk": 1e-3, "gyro_bias_walk": 1e-4},
}


def test_inertial3d_kind_equals_hand_built_eskf_run() -> None:
    from roboloc.filters.eskf import ErrorStateEKF
    from roboloc.models.inertial3d import Inertial3D, Tdoa3D, imu_controls, so3_exp
    from roboloc.models.noise import Gaussian1D

    log = inertial3d_log()
    cfg = RunConfig.from_dict(INERTIAL3D_CFG)
    plan = plan_run(log, cfg)  # dims = 3 from meta.toml, motion auto -> inertial3d
    assert plan.resolved["motion"] == "inertial3d" and plan.resolved["dims"] == 3
    assert isinstance(plan.filt, ErrorStateEKF) and plan.model.controls == {"imu"}
    # hand-built from the model definitions: densities sigma / sqrt(100 Hz), lever arm from
    # meta.toml, IMU averaged to 50 Hz increments, one Tdoa3D per pair
    mot = Inertial3D(0.005, 0.0005, 1e-3, 1e-4, bias=True, error_state=True)
    imu = log.tables["imu"]
    tu, u = imu_controls(
        imu["t"], imu[["ax", "ay", "az"]].to_numpy(), imu[["gx", "gy", "gz"]].to_numpy(), 50.0
    )
    td = log.tables["uwb_tdoa"]
    anc = {k: np.asarray(v) for k, v in ANCHORS3D.items()}
    per: dict = {"imu": (tu, u)}
    sensors = {}
    for b in sorted(set(td["anchor_b"])):
        m = (td["anchor_b"] == b).to_numpy()
        per[f"uwb_tdoa/B0-{b}"] = (td["t"][m].to_numpy(), td["tdoa_m"][m].to_numpy())
        sensors[f"uwb_tdoa/B0-{b}"] = Tdoa3D(
            anc["B0"], anc[b], LEVER, Gaussian1D(0.05), 15, error_state=True
        )
    model = StateSpaceModel(mot, sensors, frozenset({"imu"}))
    ref = run_filter(
        ErrorStateEKF(), model, plan.prior, Stream.merge(per), t0=float(tu[0]), u0=u[0]
    )
    est = localize(log, cfg)
    np.testing.assert_allclose(est.mean, ref.mean, rtol=0, atol=1e-9)
    np.testing.assert_allclose(est.cov, ref.cov, rtol=0, atol=1e-9)
    # the prior: attitude levelled on the mean accelerometer (the body accelerates forward at
    # 0.2 m/s^2, which the levelling reads as pitch -atan(0.2 / g)), yaw = prior.heading, body
    # origin = antenna - R l within its covariance of the truth
    from roboloc.models.inertial3d import GRAVITY

    x0 = plan.prior.mean
    R0 = so3_exp(x0[6:9])  # R = Rz(yaw) Ry(pitch) Rx(roll)
    assert math.atan2(R0[2, 1], R0[2, 2]) == pytest.approx(0.0, abs=0.003)  # roll
    assert -math.asin(R0[2, 0]) == pytest.approx(-math.atan2(0.2, GRAVITY), abs=0.003)
    assert math.atan2(R0[1, 0], R0[0, 0]) == pytest.approx(0.3, abs=1e-9)  # yaw
    p_true = np.array([2.0, 2.0, 1.0])
    e = x0[:3] - p_true
    assert e @ np.linalg.solve(plan.prior.cov[:3, :3], e) < 16.27  # chi2(3) 99.9 %
    # and the run tracks the antenna
    q = est.mean[:, :3] + np.einsum("kij,j->ki", so3_exp(est.mean[:, 6:9]), np.asarray(LEVER))
    tr = log.truth
    truth = np.column_stack([np.interp(est.t, tr["t"], tr[c]) for c in "xyz"])
    assert np.sqrt(np.mean(np.sum((q - truth) ** 2, axis=1))) < 0.1


def test_inertial3d_kind_choices_and_refusals() -> None:
    log = inertial3d_log(T=1.0)
    with pytest.raises(ConfigError, match=r"dims: motion 'inertial' is planar"):
        plan_run(log, RunConfig.from_dict({**INERTIAL3D_CFG, "motion": {"kind": "inertial"}}))
    with pytest.raises(ConfigError, match=r"dims: motion 'inertial3d' is 3-D"):
        plan_run(
            log,
            RunConfig.from_dict({**INERTIAL3D_CFG, "dims": 2, "motion": {"kind": "inertial3d"}}),
        )
    with pytest.raises(ConfigError, match=r"'kf' needs linear models"):
        plan_run(log, RunConfig.from_dict({**INERTIAL3D_CFG, "filter": "kf"}))
    with pytest.raises(ConfigError, match=r"grid filter needs the position-only random walk"):
        plan_run(
            log,
            RunConfig.from_dict(
                {**INERTIAL3D_CFG, "filter": "grid", "motion": {"kind": "inertial3d"}}
            ),
        )
    # the plain EKF on the rotation vector, and the UKF
    from roboloc.filters import ExtendedKalmanFilter, UnscentedKalmanFilter
    from roboloc.filters.eskf import ErrorStateEKF

    cfg = {**INERTIAL3D_CFG, "motion": {**INERTIAL3D_CFG["motion"], "error_state": False}}
    p = plan_run(log, RunConfig.from_dict(cfg))
    assert type(p.filt) is ExtendedKalmanFilter and not p.model.motion.error_state
    assert not isinstance(p.filt, ErrorStateEKF)
    p = plan_run(log, RunConfig.from_dict({**INERTIAL3D_CFG, "filter": "ukf"}))
    assert isinstance(p.filt, UnscentedKalmanFilter) and not p.model.motion.error_state
    # an unknown heading: refused for inertial3d (the ESKF cannot start from it) ...
    unknown = {**INERTIAL3D_CFG, "prior": {**INERTIAL3D_CFG["prior"], "heading_sigma": 3.14}}
    with pytest.raises(ConfigError, match=r"prior\.heading_sigma: motion 'inertial3d' needs"):
        plan_run(log, RunConfig.from_dict(unknown))
    # ... and auto over every table then runs constant velocity without the imu
    p = plan_run(log, RunConfig.from_dict({**unknown, "sensors": [], "bias": {"imu": False}}))
    assert p.resolved["motion"] == "constant_velocity" and p.resolved["sensors_unused"] == ["imu"]
    # without bias.imu: 9 states
    p = plan_run(log, RunConfig.from_dict({**INERTIAL3D_CFG, "bias": {"imu": False}}))
    assert p.model.dim == 9 and p.state_names[-1] == "phiz"


def test_shipped_examples_plan_with_no_flags(tmp_path) -> None:
    # corridor has odometry AND wheels: the unicycle runs on the odometry, wheels left out
    # (naming them explicitly is refused); two_floor (dims = 3 in meta.toml) runs in 3-D, on
    # its IMU from the start heading its data give (pipeline.prior.heading_from_imu_3d)
    root = Path(__file__).resolve().parents[1] / "examples"
    expect = {
        "corridor": ("unicycle", 2),
        "self_navigation": ("inertial", 2),
        "two_floor": ("inertial3d", 3),  # the heading from the data, not the config
    }
    for name, (motion, dims) in expect.items():
        logdir = simulate_to_dir(root / f"{name}.toml", tmp_path / name, seed=0)
        plan = plan_run(read_log(logdir), RunConfig.load())
        assert (plan.resolved["motion"], plan.resolved["dims"]) == (motion, dims)
        if name == "corridor":
            assert plan.resolved["sensors_unused"] == ["wheels"]
            with pytest.raises(ConfigError, match=r"\['wheels'\] are control inputs"):
                plan_run(
                    read_log(logdir),
                    RunConfig.load(overrides={"sensors": ["uwb_range", "odometry", "wheels"]}),
                )


# --------------------------------------------------------------------------------------------
# defaults of roboloc run (issue 10): gate, online biases, 3-D prior


def test_default_gate_on_and_counted_in_run_toml(tmp_path) -> None:
    import tomllib

    from roboloc.io.estimate import write_estimate

    log = range_log(2, T=10.0)
    bad = log.tables["uwb_range"].copy()
    i = 4 * 50 + 1  # epoch 50, anchor A2
    bad.loc[i, "range_m"] += 5.0
    lg = Log(log.meta, log.anchors, log.truth, {"uwb_range": bad})
    plan = plan_run(lg, RunConfig.load())
    assert plan.gate_prob == {f"uwb_range/{a}": 0.999 for a in ANCHORS}
    est = localize(lg, RunConfig.load())
    tr = est.traces["uwb_range/A2"]
    # the 5 m outlier lies far beyond the 99.9 % chi-square(1) quantile 10.83 and is gated
    assert not tr.accepted[50] and tr.nis[50] > 10.83
    assert est.n_gated["uwb_range/A2"] >= 1
    # a gated measurement is exactly one whose NIS exceeds the quantile
    for s, t in est.traces.items():
        np.testing.assert_array_equal(~t.accepted, t.nis > 10.827566170662733, err_msg=s)
    out = write_estimate(est, tmp_path / "est")
    run = tomllib.loads((out / "run.toml").read_text())
    assert run["n_gated"] == est.n_gated
    assert run["resolved"]["gate_prob"]["uwb_range/A2"] == 0.999
    # the documented switch: gate_prob = 1 (or --gate 1 via run_from_cli) turns it off
    free = localize(lg, RunConfig.load(overrides={"sensor.uwb_range.gate_prob": 1.0}))
    assert sum(free.n_gated.values()) == 0


def test_bias_states_by_default_without_noise_file_not_with_one(tmp_path) -> None:
    log = range_log(4, T=3.0)
    plan = plan_run(log, RunConfig.load())
    assert plan.state_names[4:] == tuple(f"b_{a}" for a in ANCHORS)
    assert plan.resolved["range_bias_from"] == "auto: no noise file gives the range biases"
    # the bias walk makes the bias variance grow: Q's bias block is walk^2 dt, the walk between
    # jumps for a filter that takes them (bias.jump_walk), else bias.range_walk
    from roboloc.pipeline.build import bias_walk

    walk = bias_walk(plan.config, plan.model.motion)
    assert walk == RunConfig.load().bias.jump_walk > 0
    Qb = plan.model.motion.Q(plan.prior.mean, None, 0.1)[4:, 4:]
    np.testing.assert_allclose(Qb, walk**2 * 0.1 * np.eye(4), rtol=1e-12)
    # a kind-level entry describes every anchor alike (sigma, a common bias): the states stay,
    # started at its bias (a file with the true sigmas only took paper_lab's EKF from 0.023 to
    # 0.126 m when it turned them off, docs/run.md)
    nm = NoiseModel(sensors={"uwb_range": SensorNoise(sigma=0.1, bias=0.05)})
    p = nm.save(tmp_path / "noise.toml")
    cal = plan_run(log, RunConfig.load(overrides={"noise_file": str(p)}))
    assert cal.state_names[4:] == tuple(f"b_{a}" for a in ANCHORS)
    np.testing.assert_allclose(cal.prior.mean[4:], 0.05)
    assert cal.resolved["range_bias_from"] == "auto: no noise file gives the range biases"
    # a per-anchor entry is a calibration of the anchors (one anchor's sigma here): no states
    nq = NoiseModel(sensors={"uwb_range.A1": SensorNoise(sigma=0.1)}).save(tmp_path / "a1.toml")
    calq = plan_run(log, RunConfig.load(overrides={"noise_file": str(nq)}))
    assert len(calq.state_names) == 4
    assert calq.resolved["range_bias_from"] == "auto: the noise file gives the biases"
    # the grid holds them in its likelihood, not as states, under the same switch: on
    # without a noise file, off with one that gives the biases (its means are then the
    # biases) and when forced off; forcing them on is allowed for the grid too
    from roboloc.filters.grid import RangeBias

    def grid_bias(over: dict[str, object]) -> object:
        g = plan_run(log, RunConfig.load(overrides={"filter": "grid", **over}))
        assert g.state_names == ("x", "y")
        return g.filt.range_bias

    assert isinstance(grid_bias({}), RangeBias)
    assert isinstance(grid_bias({"noise_file": str(p)}), RangeBias)  # kind-level: kept
    assert grid_bias({"bias.uwb_range": False}) is None
    assert isinstance(grid_bias({"noise_file": str(p), "bias.uwb_range": True}), RangeBias)
    assert grid_bias({"noise_file": str(nq)}) is None  # as the Gaussian filters' 4 states
    off = plan_run(log, RunConfig.load(overrides={"bias.uwb_range": False}))
    assert off.state_names == ("x", "y", "vx", "vy")
    with pytest.raises(ConfigError, match=r"bias\.uwb_range.*true, false or"):
        RunConfig.load(overrides={"bias.uwb_range": "yes"})


@pytest.fixture(scope="module")
def two_floor_log(tmp_path_factory):
    root = Path(__file__).resolve().parents[1] / "examples"
    out = tmp_path_factory.mktemp("tf") / "log"
    return read_log(simulate_to_dir(root / "two_floor.toml", out, 0))


def test_3d_prior_on_the_right_side_of_the_anchors(two_floor_log) -> None:
    log = two_floor_log
    z_true = float(log.truth["z"].iloc[0])
    plan = plan_run(log, RunConfig.load())
    assert plan.resolved["dims"] == 3
    z, sd = plan.prior.mean[2], math.sqrt(plan.prior.cov[2, 2])
    assert abs(z - z_true) < 0.3 and abs(z - z_true) < 3.0 * sd, (z, sd, z_true)
    xy_true = log.truth[["x", "y"]].iloc[0].to_numpy(float)
    e = plan.prior.mean[:2] - xy_true
    assert e @ np.linalg.solve(plan.prior.cov[:2, :2], e) < 13.8  # chi2(2) 99.9 %
    # the single least-squares fix of the first epoch (the former default) lands below the
    # floor (NLOS through the slab), with a sigma that excludes the truth
    one = plan_run(log, RunConfig.load(overrides={"prior.hypotheses": False}))
    z1, sd1 = one.prior.mean[2], math.sqrt(one.prior.cov[2, 2])
    assert z1 < z_true - 0.5 and abs(z1 - z_true) > 5.0 * sd1, (z1, sd1, z_true)


def test_imu_bias_states_auto_with_inertial_motion() -> None:
    root = Path(__file__).resolve().parents[1] / "examples"
    import tempfile

    with tempfile.TemporaryDirectory() as td:
        lg = read_log(simulate_to_dir(root / "self_navigation.toml", Path(td) / "s", 0))
    plan = plan_run(lg, RunConfig.load())
    assert plan.resolved["motion"] == "inertial" and plan.resolved["imu_bias"]
    assert plan.state_names[-3:] == ("bax", "bay", "bgz")
    off = plan_run(lg, RunConfig.load(overrides={"bias.imu": False}))
    assert off.state_names == ("x", "y", "vx", "vy", "yaw")
    with pytest.raises(ConfigError, match=r"bias\.imu: needs motion"):
        plan_run(range_log(0, T=2.0), RunConfig.load(overrides={"bias.imu": True}))


def test_noise_file_range_model_reaches_the_run(tmp_path: Path) -> None:
    """A noise file whose per-anchor entries carry a range model (offset + scale d, own sigma):
    roboloc run models the anchor as z = (1 + s) d + offset + e, run exactly as z / (1 + s)
    with the noise N(offset, sigma^2) / (1 + s) (the compiled range block has no scale); on a
    log simulated with that scale it beats the same file's constant-bias description."""
    import dataclasses

    from roboloc.calibrate.noisefile import RangeModel
    from roboloc.eval.run import evaluate_estimate
    from roboloc.io.estimate import write_estimate
    from roboloc.pipeline import RunConfig, localize
    from roboloc.pipeline.noise import resolve_noise
    from roboloc.sim import load_scenario

    ex = Path(__file__).resolve().parents[1] / "examples" / "paper_lab.toml"
    sc = load_scenario(ex)
    sp = sc.sensors["uwb_range"]
    s = 0.04
    sc = dataclasses.replace(
        sc,
        duration=30.0,
        sensors={
            "uwb_range": dataclasses.replace(
                sp, options={**sp.options, "range_scale": s}, nlos=None
            )
        },
    )
    log = simulate_to_dir(sc, tmp_path / "log", seed=4)
    ids = ("A1", "A2", "A3", "A4")
    mean = float(sp.noise["noise"].mean)
    ent = {
        f"uwb_range.{a}": SensorNoise(
            unit="m",
            bias=mean,
            sigma=0.1,
            range_model=RangeModel(selected="linear", offset=mean, scale=s, sigma=0.1),
        )
        for a in ids
    }
    ent["uwb_range"] = SensorNoise(unit="m", bias=mean, sigma=0.1)
    nf = NoiseModel(sensors=ent).save(tmp_path / "noise.toml")
    cf = NoiseModel(
        sensors={k: dataclasses.replace(v, range_model=None) for k, v in ent.items()}
    ).save(tmp_path / "const.toml")
    lg = read_log(log)
    cfg = RunConfig.load(overrides={"filter": "ekf", "noise_file": str(nf)})
    rn = resolve_noise(cfg, lg)
    assert rn.scale_of("uwb_range", "A3") == s
    est = localize(log, cfg)
    from roboloc.io.modelspec import model_from_dict
    from roboloc.models.noise import Gaussian1D

    sens = model_from_dict(est.model).model.sensors["uwb_range/A2"]
    assert sens.scale == 0.0
    assert isinstance(sens.noise, Gaussian1D)
    assert sens.noise.sigma == pytest.approx(0.1 / (1 + s), rel=1e-14)
    assert sens.noise.bias == pytest.approx(mean / (1 + s), rel=1e-14)
    st = est.stream
    code = st.names.index("uwb_range/A2")
    z_run = st.values[st.codes == code, 0]
    z_log = lg.tables["uwb_range"].query("anchor_id == 'A2'")["range_m"].to_numpy()
    np.testing.assert_allclose(z_run, z_log / (1 + s), rtol=1e-14)
    rm = {}
    for name, f in (("range_model", nf), ("constant", cf)):
        e = localize(log, RunConfig.load(overrides={"filter": "ekf", "noise_file": str(f)}))
        out = write_estimate(e, tmp_path / f"est_{name}", overwrite=True)
        rm[name] = evaluate_estimate(out, log, bound=False).metrics["rmse_m"]
    assert rm["range_model"] < 0.8 * rm["constant"]


def test_unknown_heading_from_ranges_against_odometry(tmp_path: Path) -> None:
    """prior.heading_sigma ~ pi (unknown, the default): a planar run with odometry and ranges
    takes its start heading from the data (no truth); on the corridor example it lands within
    its own stated sd (and 0.1 rad) of the true start yaw."""
    from roboloc.pipeline import RunConfig
    from roboloc.pipeline.build import BuildContext
    from roboloc.pipeline.noise import resolve_noise
    from roboloc.pipeline.prior import HEADING_UNKNOWN, heading_from_odometry

    ex = Path(__file__).resolve().parents[1] / "examples" / "corridor.toml"
    log = read_log(simulate_to_dir(ex, tmp_path / "log", seed=3))
    cfg = RunConfig.load(overrides={"sensors": ["uwb_range", "odometry"]})
    assert cfg.prior.heading_sigma >= HEADING_UNKNOWN
    ctx = BuildContext(
        cfg, log, 2, "unicycle", ("uwb_range", "odometry"), resolve_noise(cfg, log), {},
        float(log.meta.get("tag_height", 0.0)),
    )  # fmt: skip
    t0 = float(log.tables["odometry"]["t"].iloc[0])
    reg = heading_from_odometry(ctx, t0)
    assert reg is not None
    yaw0 = float(
        np.interp(t0, log.tables["truth_clean"]["t"], np.unwrap(log.tables["truth_clean"]["yaw"]))
    )
    err = math.atan2(math.sin(reg[0] - yaw0), math.cos(reg[0] - yaw0))
    assert abs(err) < min(reg[1], 0.1)
    # no odometry: no registration
    ctx2 = _without_odometry(ctx, log)
    assert heading_from_odometry(ctx2, t0) is None


def _without_odometry(ctx, log):  # type: ignore[no-untyped-def]
    import dataclasses

    tables = {k: v for k, v in log.tables.items() if k != "odometry"}
    return dataclasses.replace(ctx, log=dataclasses.replace(log, tables=tables))


def test_on_progress_reaches_run_filter_and_results_do_not_change(monkeypatch) -> None:
    """localize(on_progress=...) hands the callback to run_filter when it takes the keyword
    (and not otherwise); the result is the run without a callback, bit for bit."""
    import importlib
    import inspect

    loc = importlib.import_module("roboloc.pipeline.localize")

    log = range_log(3)
    cfg = exact({"filter": "ekf"})
    plain = localize(log, cfg)
    real = loc.run_filter
    seen: list[tuple[int, int]] = []
    if "on_progress" in inspect.signature(real).parameters:
        # the engine reports itself: calls non-decreasing, ending at the total
        est = localize(log, cfg, on_progress=lambda d, n: seen.append((d, n)))
        np.testing.assert_array_equal(est.mean, plain.mean)
        if seen:
            assert [d for d, _ in seen] == sorted(d for d, _ in seen)
            assert seen[-1][0] == seen[-1][1]
        seen.clear()
    got: dict[str, object] = {}

    def with_progress(*args, on_progress=None, **kwargs):  # a run_filter that reports
        got["cb"] = on_progress
        res = real(*args, **{k: v for k, v in kwargs.items() if k != "on_progress"})
        if on_progress is not None:
            on_progress(len(res.t), len(res.t))
        return res

    monkeypatch.setattr(loc, "run_filter", with_progress)
    est = localize(log, cfg, on_progress=lambda d, n: seen.append((d, n)))
    assert callable(got["cb"]) and seen == [(len(plain.t), len(plain.t))]
    np.testing.assert_array_equal(est.mean, plain.mean)
    np.testing.assert_array_equal(est.cov, plain.cov)

    def without(*args, **kwargs):  # an older run_filter: no keyword, no reports, no error
        assert "on_progress" not in kwargs
        return real(*args, **kwargs)

    monkeypatch.setattr(loc, "run_filter", without)
    est = localize(log, cfg, on_progress=lambda d, n: seen.append((d, n)))
    np.testing.assert_array_equal(est.mean, plain.mean)
