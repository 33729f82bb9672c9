"""Self-navigation on the polar pattern (paper Sec. VI, Fig. 7-8): the IMU-only EKF between QR
decision points, checked against a noise-free plan, closed forms, chi-square bounds and a plain
run_filter (reference backend) over each seed's simulated log."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from roboloc.core import Gaussian, StateSpaceModel, Stream
from roboloc.errors import ConfigError
from roboloc.experiments import self_navigation as sn
from roboloc.experiments.self_navigation import (
    ACCEL_DEPENDENT,
    TIME_DRIFT,
    ImuErrorModel,
    self_navigation_run,
    self_navigation_scenario,
    self_navigation_study,
)
from roboloc.filters import ExtendedKalmanFilter, run_filter
from roboloc.models.base import LinearSensor
from roboloc.models.imu import InertialPlanar
from roboloc.models.motion import wrap_angle
from roboloc.models.sensors import PositionFix
from roboloc.rng import as_generator
from roboloc.sim import SpeedProfile, load_scenario, simulate

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "self_navigation.toml"
NOISE_FREE = ImuErrorModel("noise_free", accel_sigma=0.0, gyro_sigma=0.0)
#: what the filter assumes when the simulated IMU is noise-free (paper-like sigmas)
FILTER_SIGMA = (0.05, 0.005)


def _move_time(speed: float, accel: float = 4.0, rate: float = 100.0) -> float:
    """Duration of one 0.5 m rest-to-rest ray from the speed profile, on the sample grid."""
    return math.ceil(SpeedProfile(0.5, speed, accel).duration * rate - 1e-9) / rate


@pytest.mark.parametrize("speed", [1.0, 0.5])
def test_noise_free_imu_follows_the_plan(speed: float) -> None:
    # Noise-free IMU and (nearly) exact QR fixes: the only error left is the integration of the
    # sampled acceleration with the run loop's zero-order hold. Its O(dt) lag, -(dt/2) v(t), is
    # up to 5 mm while moving at 1 m/s but vanishes at rest, so at the decision points only the
    # O(dt^2) remainder is left (0.1-0.3 mm measured); 1 mm bounds it with margin.
    sc = self_navigation_scenario(speed, imu=NOISE_FREE, qr_sigma=1e-7)
    r = self_navigation_run(speed, 0, scenario=sc, heading_sigma=1e-7, filter_sigma=FILTER_SIGMA)
    assert r.error.shape == (16,)
    assert np.max(np.abs(r.dp_error)) < 1e-3
    assert np.max(np.abs(r.heading)) < 1e-5
    # while moving, the estimate stays within the ZOH lag (dt / 2) * v_max of the plan
    assert np.max(np.linalg.norm(r.estimated - r.planned, axis=1)) < 0.5 * 0.01 * speed + 1e-3
    # the planned polar pattern: decision points alternate centre / 0.5 m outer circle
    rad = np.linalg.norm(r.decision_points - r.decision_points[0], axis=1)
    np.testing.assert_allclose(rad[1::2], 0.5, atol=1e-12)
    np.testing.assert_allclose(rad[2::2], 0.0, atol=1e-12)


def test_predicted_segment_variance_matches_monte_carlo() -> None:
    # The filter's noise model equals the simulator's (white noise only, no bias / scale):
    # the covariance predicted just before each fix must describe the Monte Carlo errors.
    white = ImuErrorModel("white", accel_sigma=0.05, gyro_sigma=0.005)
    s = self_navigation_study((1.0, 0.5), n_seeds=30, seed=7, imu=white)
    for p in range(2):
        nees = s.nees[p]  # (N, S) position NEES, chi-square with 2 dof each
        dof = 2 * nees.size
        lo, hi = stats.chi2.ppf([0.005, 0.995], dof)
        assert lo < nees.sum() < hi, (p, nees.sum(), lo, hi)
        # along-track component on its own: sum e^2 / P ~ chi-square(N S)
        z2 = s.along[p] ** 2 / s.pred_var_along[p]
        lo1, hi1 = stats.chi2.ppf([0.005, 0.995], z2.size)
        assert lo1 < z2.sum() < hi1, (p, z2.sum(), lo1, hi1)
    # the IMU-only variance grows with the segment duration: 0.5 m/s is predicted worse
    assert np.mean(s.pred_var_along[1]) > np.mean(s.pred_var_along[0])


@pytest.mark.parametrize("speed", [1.0, 0.5])
def test_time_drift_along_track_error_is_half_b_t_squared(speed: float) -> None:
    # A constant forward accelerometer bias b integrated over the IMU-only time T of a segment
    # (rest to rest, heading fixed at departure) puts the robot 0.5 b T^2 ahead.
    b = 0.02
    biased = ImuErrorModel("bias", accel_sigma=0.0, gyro_sigma=0.0, accel_bias=(b, 0.0, 0.0))
    kw = dict(heading_sigma=1e-7, filter_sigma=FILTER_SIGMA)
    r = self_navigation_run(
        speed, 0, scenario=self_navigation_scenario(speed, imu=biased, qr_sigma=1e-7), **kw
    )
    r0 = self_navigation_run(
        speed, 0, scenario=self_navigation_scenario(speed, imu=NOISE_FREE, qr_sigma=1e-7), **kw
    )
    T = _move_time(speed)
    np.testing.assert_allclose(r.seg_time, T, atol=1e-9)
    expected = 0.5 * b * T**2  # 8.1 mm at 1 m/s, 14.4 mm at 0.5 m/s
    # against the closed form within the integration accuracy of the noise-free test
    np.testing.assert_allclose(r.along, expected, atol=1e-3)
    # and exactly once the deterministic integration error is taken out
    np.testing.assert_allclose(r.along - r0.along, expected, rtol=1e-3)
    np.testing.assert_allclose(r.cross - r0.cross, 0.0, atol=1e-5)


def test_study_seeds_cis_and_determinism() -> None:
    sc = self_navigation_scenario(n_rays=2)
    s1 = self_navigation_study((1.0, 0.5), n_seeds=30, seed=3, scenario=sc, n_perm=2000)
    s2 = self_navigation_study((1.0, 0.5), n_seeds=30, seed=3, scenario=sc, n_perm=2000)
    assert s1.run_seeds.shape == (2, 30) and s1.error.shape == (2, 30, 4)
    assert len(np.unique(s1.run_seeds)) == 60  # independent runs across speeds
    for ci in (s1.ci_t, s1.ci_boot):
        assert np.all(ci[:, 0] < s1.mean) and np.all(s1.mean < ci[:, 1])
    for ci in (s1.dp_ci_t, s1.dp_ci_boot):
        assert np.all(ci[..., 0] <= s1.dp_mean) and np.all(s1.dp_mean <= ci[..., 1])
    # t-interval against scipy's one-sample t-test interval
    for p in range(2):
        ci = stats.ttest_1samp(s1.run_mean[p], 0.0).confidence_interval(0.95)
        np.testing.assert_allclose(s1.ci_t[p], [ci.low, ci.high], rtol=1e-12)
    w = stats.ttest_ind(s1.run_mean[0], s1.run_mean[1], equal_var=False)
    assert s1.comparisons[0].welch_p == pytest.approx(w.pvalue, rel=1e-12)
    # determinism: same seed, identical numbers
    for name in ("run_seeds", "error", "along", "heading", "ci_boot", "dp_ci_boot", "nees"):
        assert np.array_equal(getattr(s1, name), getattr(s2, name)), name
    assert s1.comparisons == s2.comparisons
    s3 = self_navigation_study((1.0,), n_seeds=2, seed=4, scenario=sc)
    assert not np.array_equal(s3.error[0], s1.error[0, :2])


def test_permutation_test_matches_scipy() -> None:
    g = np.random.default_rng(11)
    a, b = g.normal(0.0, 1.0, 25), g.normal(0.6, 1.2, 30)
    mine = sn._permutation_p(a, b, np.random.default_rng(1), 20000)
    ref = stats.permutation_test(
        (a, b),
        lambda x, y: np.mean(x) - np.mean(y),
        permutation_type="independent",
        n_resamples=20000,
        rng=np.random.default_rng(2),
    ).pvalue
    assert mine == pytest.approx(ref, abs=0.01)


def _plain_estimates(sc, seed: int, reset: str, hs: float = 0.005, qs: float = 0.002,
                     zs: float = 1e-4):  # fmt: skip
    """Predicted state and covariance at every arrival after DP0, by a plain run_filter (the
    reference backend) over the seed's simulated log: per segment from the departure reset
    (``decision_points``), or once over the whole log with the QR fixes, zero-velocity and
    QR heading readings as measurements (``ekf_updates``)."""
    plan = sn._plan(sc)  # the navigator's schedule: arrival / departure sample of each DP
    log = simulate(sc, seed)
    imu, qr = log.tables["imu"], log.tables["qr"][["x", "y"]].to_numpy()
    t = imu["t"].to_numpy()
    imu_stream = {"imu": (t, imu[["ax", "ay", "gz"]].to_numpy())}
    D = plan.arrive.size
    # the QR heading reading at each departure: true yaw + N(0, hs^2), from the seed's stream
    g = np.random.SeedSequence(seed, spawn_key=(sn._EXTRA_STREAM,)).spawn(2)[1]
    heading = wrap_angle(log.tables["truth_clean"]["yaw"].to_numpy()[plan.depart] +
                         hs * as_generator(g).standard_normal(D))  # fmt: skip
    motion = InertialPlanar(TIME_DRIFT.accel_sigma, TIME_DRIFT.gyro_sigma, 100.0)
    ekf = ExtendedKalmanFilter()
    if reset == "decision_points":
        model = StateSpaceModel(motion, controls=frozenset({"imu"}))
        stream = Stream.merge(imu_stream)
        out = []
        for d in range(D - 1):
            a, b = int(plan.depart[d]), int(plan.arrive[d + 1])
            prior = Gaussian(np.r_[qr[d], 0.0, 0.0, heading[d]],
                             np.diag([qs**2, qs**2, zs**2, zs**2, hs**2]))  # fmt: skip
            res = run_filter(ekf, model, prior, stream[a : b + 1], t0=float(t[a]),
                             backend="reference")  # fmt: skip
            out.append((res.mean_pred[-1], res.cov_pred[-1]))
        return plan, log, out
    sensors = {
        "qr": PositionFix(state_dim=5, dims=2, sigma=qs),
        "zupt": LinearSensor(np.eye(2, 5, k=2), zs**2 * np.eye(2)),
        "qr_heading": sn.QrHeading(hs),
    }
    model = StateSpaceModel(motion, sensors=sensors, controls=frozenset({"imu"}))
    kz = np.concatenate(
        [np.arange(a, b + 1) for a, b in zip(plan.arrive, plan.depart, strict=True)]
    )
    stream = Stream.merge({
        "qr": (log.tables["qr"]["t"].to_numpy(), qr),
        "zupt": (t[kz], np.zeros((kz.size, 2))),
        "qr_heading": (t[plan.depart[:-1]], heading[:-1, None]),
        **imu_stream,
    })  # fmt: skip
    tc = log.tables["truth_clean"]
    x0 = np.array([tc["x"].iloc[0], tc["y"].iloc[0], 0.0, 0.0, tc["yaw"].iloc[0]])
    prior = Gaussian(x0, np.diag([0.05**2, 0.05**2, 0.01**2, 0.01**2, 0.05**2]))
    res = run_filter(ekf, model, prior, stream, t0=float(t[0]), backend="reference")
    return plan, log, [(res.mean_pred[k], res.cov_pred[k]) for k in plan.arrive[1:]]


@pytest.mark.parametrize("reset", ["decision_points", "ekf_updates"])
def test_study_equals_a_plain_run_filter_over_each_seeds_log(reset: str) -> None:
    speed = 0.5
    sc = self_navigation_scenario(speed, n_rays=1, imu=TIME_DRIFT)
    s = self_navigation_study((speed,), n_seeds=2, seed=2, scenario=sc, reset=reset,
                              n_boot=10, n_perm=10)  # fmt: skip
    for n, seed in enumerate(s.run_seeds[0].tolist()):
        plan, log, pred = _plain_estimates(sc, seed, reset)
        truth = log.tables["truth_clean"][["x", "y"]].to_numpy()  # the noise-free trajectory
        yaw = log.tables["truth_clean"]["yaw"].to_numpy()
        u = plan.direction
        assert len(pred) == s.error.shape[2] == 2
        for j, (m, P) in enumerate(pred):
            k = plan.arrive[j + 1]
            e = m[:2] - truth[k]
            assert s.error[0, n, j] == pytest.approx(np.linalg.norm(e), abs=1e-9)
            assert s.along[0, n, j] == pytest.approx(e @ u[j], abs=1e-9)
            assert s.cross[0, n, j] == pytest.approx(u[j, 0] * e[1] - u[j, 1] * e[0], abs=1e-9)
            assert s.heading[0, n, j] == pytest.approx(wrap_angle(m[4] - yaw[k]), abs=1e-9)
            assert s.pred_var_along[0, n, j] == pytest.approx(u[j] @ P[:2, :2] @ u[j], rel=1e-9)
            assert s.nees[0, n, j] == pytest.approx(e @ np.linalg.solve(P[:2, :2], e), rel=1e-9)


def test_engine_backends_agree_on_the_whole_trajectory() -> None:
    sc = self_navigation_scenario(n_rays=1, imu=TIME_DRIFT)
    for reset in ("decision_points", "none"):
        a = self_navigation_run(0.5, 5, scenario=sc, filter="ekf", reset=reset)
        b = self_navigation_run(0.5, 5, scenario=sc, filter="reference", reset=reset)
        np.testing.assert_allclose(a.estimated, b.estimated, rtol=0, atol=1e-9)
        np.testing.assert_allclose(a.estimated_yaw, b.estimated_yaw, rtol=0, atol=1e-9)
        np.testing.assert_allclose(a.estimated_std, b.estimated_std, rtol=0, atol=1e-9)
        np.testing.assert_allclose(a.pred_cov, b.pred_cov, rtol=0, atol=1e-12)
        np.testing.assert_allclose(a.dp_error, b.dp_error, rtol=0, atol=1e-9)


def test_standing_samples_hold_the_reset_and_integrate_the_gyro() -> None:
    # While standing, p = QR fix and v = 0 with the reset's variances at every sample; the
    # heading integrates the gyro (zero-order hold) from the arrival's prediction.
    sc = self_navigation_scenario(n_rays=1, imu=TIME_DRIFT)
    r = self_navigation_run(1.0, 4, scenario=sc)
    plan = sn._plan(sc)
    log = simulate(sc, int(r.seed))
    qr = log.tables["qr"][["x", "y"]].to_numpy()
    gz = log.tables["imu"]["gz"].to_numpy()
    for d in range(1, plan.arrive.size):
        a, b = int(plan.arrive[d]), int(plan.depart[d])
        last = b if d == plan.arrive.size - 1 else b - 1  # the departure resets the heading
        np.testing.assert_allclose(r.estimated[a : b + 1], np.tile(qr[d], (b - a + 1, 1)))
        np.testing.assert_allclose(r.estimated_std[a : b + 1], 0.002)
        yaw = wrap_angle(r.estimated_yaw[a] + np.r_[0.0, np.cumsum(gz[a:last]) * 0.01])
        np.testing.assert_allclose(wrap_angle(r.estimated_yaw[a : last + 1] - yaw), 0.0,
                                   atol=1e-12)  # fmt: skip


def test_acceleration_dependent_terms() -> None:
    g = np.random.default_rng(0)
    a = np.repeat(np.array([[0.0, 0.3], [2.0, -4.0]]), 20000, axis=0)
    m = ImuErrorModel("p", accel_prop_sigma=0.05)
    out = m.apply_extra(a, a, g)
    np.testing.assert_allclose(out[:20000, 0], 0.0)  # no noise at zero acceleration
    np.testing.assert_allclose(np.std(out[20000:] - a[20000:], axis=0), [0.1, 0.2], rtol=0.03)
    dz = ImuErrorModel("d", accel_threshold=0.5).apply_extra(a, a, g)
    assert np.all(dz[:20000] == 0.0) and np.array_equal(dz[20000:], a[20000:])
    q = ImuErrorModel("q", accel_quantum=0.25).apply_extra(np.array([[0.3, -0.9]]), a[:1], g)
    np.testing.assert_allclose(q, [[0.25, -1.0]])


def test_reset_is_what_bounds_the_error() -> None:
    sc = self_navigation_scenario(n_rays=2)
    reset = self_navigation_run(1.0, 1, scenario=sc)
    free = self_navigation_run(1.0, 1, scenario=sc, reset="none")
    # without the reset, errors accumulate across segments (bias integrated over the run)
    assert free.error[-1] > 10 * reset.error.max()
    assert np.all(np.diff(free.pred_cov[:, 0, 0]) > 0)


def test_example_scenario_loads_and_simulates() -> None:
    sc = load_scenario(EXAMPLE)
    assert sc.trajectory.kind == "polar_pattern" and set(sc.sensors) == {"imu", "qr"}
    builtin = self_navigation_scenario()
    assert sc.trajectory.params.keys() == builtin.trajectory.params.keys()
    assert sc.trajectory.params == builtin.trajectory.params
    assert ImuErrorModel.from_scenario(sc).imu_options == TIME_DRIFT.imu_options
    assert ImuErrorModel.from_scenario(builtin).imu_options == TIME_DRIFT.imu_options
    assert sc.sensors["qr"].options == builtin.sensors["qr"].options
    log = simulate(sc, 0)
    assert len(log.tables["qr"]) == 17 and len(log.tables["imu"]) == log.truth.shape[0]
    r = self_navigation_run(0.5, 0, scenario=EXAMPLE)
    assert r.speed == 0.5 and np.all(np.isfinite(r.error)) and r.error.max() < 0.1


def test_bad_arguments_are_config_errors() -> None:
    with pytest.raises(ConfigError, match="reset"):
        self_navigation_run(1.0, 0, reset="sometimes")
    with pytest.raises(ConfigError, match="filter"):
        self_navigation_run(1.0, 0, filter="ukf")
    with pytest.raises(ConfigError, match="filter_sigma"):
        self_navigation_run(1.0, 0, imu=NOISE_FREE)
    with pytest.raises(ConfigError, match="n_seeds"):
        self_navigation_study(n_seeds=1)
    with pytest.raises(ConfigError, match="qr_sigmaa"):
        self_navigation_study(n_seeds=2, qr_sigmaa=0.01)
    assert ACCEL_DEPENDENT.has_extra and not TIME_DRIFT.has_extra
