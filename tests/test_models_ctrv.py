"""Constant-turn-rate model and the gyro measurement (the IMU as a measurement)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from roboloc.core import Gaussian, StateSpaceModel, Stream
from roboloc.errors import ModelError
from roboloc.filters import ExtendedKalmanFilter, UnscentedKalmanFilter, run_filter
from roboloc.models import ConstantTurnRate, Gyro, numerical_jacobian
from roboloc.models.noise import Gaussian1D
from roboloc.models.sensors import UwbRange, WheelOdometry


@pytest.mark.parametrize("w", [0.7, 1e-9, 0.0, -2.0])
def test_f_matches_ode_integration(w):
    m = ConstantTurnRate()
    x0 = np.array([1.0, -2.0, 0.4, 0.8, w])
    dt = 0.7

    def rhs(_t, s):
        return [s[3] * np.cos(s[2]), s[3] * np.sin(s[2]), s[4], 0.0, 0.0]

    ref = solve_ivp(rhs, (0, dt), x0, rtol=1e-12, atol=1e-12).y[:, -1]
    np.testing.assert_allclose(m.f(x0, None, dt), ref, atol=1e-9)


@pytest.mark.parametrize("w", [0.7, 1e-7, 0.0])
def test_jacobian_matches_finite_differences(w):
    m = ConstantTurnRate()
    x = np.array([0.3, 0.2, 2.9, 1.1, w])
    num = numerical_jacobian(lambda xx: m.f(xx, None, 0.4), x)
    # the yaw row wraps: compare away from the cut (yaw + omega dt < pi here)
    np.testing.assert_allclose(m.F(x, None, 0.4), num, atol=1e-7)
    g = Gyro(state_dim=5, omega_index=4)
    np.testing.assert_allclose(g.H(x), numerical_jacobian(g.h, x), atol=1e-9)


def test_q_is_the_exact_discretisation_for_straight_motion():
    """omega = 0: the model is linear along the heading; Q equals Van Loan's integral."""
    qa, qw, dt, yaw = 0.3, 0.2, 0.5, 0.6
    m = ConstantTurnRate(accel_psd=qa, yaw_accel_psd=qw)
    x = np.array([0.0, 0.0, yaw, 1.0, 0.0])
    c, s = np.cos(yaw), np.sin(yaw)
    A = np.zeros((5, 5))
    A[0, 3], A[1, 3], A[2, 4] = c, s, 1.0  # linearised about omega = 0, yaw fixed
    L = np.zeros((5, 2))
    L[3, 0], L[4, 1] = 1.0, 1.0
    Qc = np.diag([qa, qw])
    M = np.block([[-A, L @ Qc @ L.T], [np.zeros((5, 5)), A.T]]) * dt
    E = expm(M)
    Phi = E[5:, 5:].T
    Qd = Phi @ E[:5, 5:]
    np.testing.assert_allclose(m.Q(x, None, dt), Qd, atol=1e-12)


def test_sample_covariance_matches_q():
    m = ConstantTurnRate(accel_psd=0.4, yaw_accel_psd=0.3)
    x = np.tile([1.0, 2.0, 0.3, 0.9, 0.2], (40000, 1))
    s = m.sample(x, None, 0.2, np.random.default_rng(0))
    C = np.cov(s.T)
    Q = m.Q(x[0], None, 0.2)
    se = np.sqrt((Q**2 + np.outer(np.diag(Q), np.diag(Q))) / x.shape[0])
    assert np.all(np.abs(C - Q) < 5 * se + 1e-12)


def test_gyro_and_odometry_as_measurements_track_a_turning_robot():
    """The IMU's gyro and the wheel odometry as measurements of (v, omega), UWB for position:
    the EKF/UKF estimate of the turn rate converges to the truth within its covariance."""
    rng = np.random.default_rng(2)
    m = ConstantTurnRate(accel_psd=0.05, yaw_accel_psd=0.05)
    truth = [np.array([2.0, 2.0, 0.0, 0.5, 0.3])]
    dt = 0.05
    for _ in range(399):
        truth.append(m.f(truth[-1], None, dt))
    X = np.array(truth)
    t = np.arange(X.shape[0]) * dt
    anchors = [(0, 0), (6, 0), (6, 6), (0, 6)]
    sensors = {
        f"uwb/{i}": UwbRange(anchor=a, state_dim=5, noise=Gaussian1D(0.1))
        for i, a in enumerate(anchors)
    }
    gyro = Gyro(state_dim=5, omega_index=4, noise=Gaussian1D(0.01, bias=0.02))
    odo = WheelOdometry(state_dim=5, v_index=3, omega_index=4)
    sensors.update({"gyro": gyro, "odo": odo})
    per = {
        name: (t[i::4], s.sample(X[i::4], rng))
        for i, (name, s) in enumerate(list(sensors.items())[:4])
    }
    per["gyro"] = (t, gyro.sample(X, rng))
    per["odo"] = (t[::2], odo.sample(X[::2], rng))
    stream = Stream.merge(per)
    prior = Gaussian([2.0, 2.0, 0.0, 0.0, 0.0], np.diag([0.1, 0.1, 0.1, 0.5, 0.5]))
    for filt in (ExtendedKalmanFilter(), UnscentedKalmanFilter()):
        res = run_filter(filt, StateSpaceModel(m, sensors), prior, stream)
        err = res.mean[-1, 4] - 0.3
        assert abs(err) < 4 * np.sqrt(res.cov[-1, 4, 4])
        assert abs(err) < 0.01  # the gyro's 0.02 rad/s bias is known to the model and removed


def test_bad_parameters():
    with pytest.raises(ModelError, match="accel_psd"):
        ConstantTurnRate(accel_psd=-1.0)
    with pytest.raises(ModelError, match="omega_index"):
        Gyro(state_dim=3, omega_index=4)


def test_run_pipeline_uses_imu_and_odometry_as_measurements_with_ctrv():
    """`motion.kind = "ctrv"`: the IMU's gyro and the odometry become sensor models (not
    controls), and on the simulated corridor log (odometry + UWB with NLOS and Student-t
    errors) the CTRV EKF tracks as well as the unicycle EKF that uses the odometry as control
    (within 25 %). (Neither is consistent there with the default, uncalibrated range noise:
    that is the calibration issue's point, tested there.)"""
    import tomllib

    from conftest import REPO
    from roboloc.pipeline import RunConfig, localize, plan_run
    from roboloc.sim import parse_scenario, simulate

    data = tomllib.loads((REPO / "examples" / "corridor.toml").read_text())
    sc = parse_scenario(data)
    log = simulate(sc, 3)
    tables = set(log.tables)
    if not {"odometry", "uwb_range"} <= tables:
        pytest.skip(f"corridor example lacks odometry/uwb_range ({sorted(tables)})")
    # both without the online range-bias states (a default since the robust-defaults change):
    # this compares the two motion structures on equal terms; with those states the CTRV EKF
    # is worse here (0.34 m against 0.19 m), which the accuracy work has to explain
    base = {"filter": "ekf", "sensors": ["uwb_range", "odometry"], "bias": {"uwb_range": False}}
    ctrv_cfg = RunConfig.from_dict({**base, "motion": {"kind": "ctrv"}})
    plan = plan_run(log, ctrv_cfg)
    assert "odometry" in plan.model.sensors and not plan.model.controls
    est_c = localize(log, ctrv_cfg)
    est_u = localize(log, RunConfig.from_dict(base))
    truth = log.truth
    tt = truth["t"].to_numpy()
    pos = np.column_stack([np.interp(est_c.t, tt, truth[c].to_numpy()) for c in ("x", "y")])

    def rmse(e):
        return float(np.sqrt(np.mean(np.sum((e.mean[:, :2] - pos) ** 2, axis=1))))

    assert rmse(est_c) < 1.25 * rmse(est_u) + 0.01
