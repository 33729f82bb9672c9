"""IMU error model, dead reckoning with resets, and IMU-driven motion models against closed
forms, ODE integration, finite differences and Monte Carlo."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats
from scipy.integrate import solve_ivp

from roboloc.errors import DataError, ModelError, ShapeError, TimeOrderError
from roboloc.models.base import MotionModel, numerical_jacobian
from roboloc.models.imu import Imu, InertialPlanar, InertialPlanarBias, integrate_imu
from roboloc.models.motion import wrap_angle

# ---- integrate_imu -------------------------------------------------------------------------


def test_constant_acceleration_is_exact():
    t = np.linspace(0.0, 3.0, 301)
    yaw0 = 0.3
    ab = np.array([0.5, -0.2])
    acc = np.tile([*ab, 9.81], (t.size, 1))
    gyro = np.zeros((t.size, 3))
    v0 = np.array([0.2, 0.1])
    tr = integrate_imu(t, acc, gyro, yaw0=yaw0, v0=v0, p0=(1.0, 2.0))
    c, s = math.cos(yaw0), math.sin(yaw0)
    aw = np.array([c * ab[0] - s * ab[1], s * ab[0] + c * ab[1]])
    want = np.array([1.0, 2.0]) + v0 * t[:, None] + 0.5 * aw * t[:, None] ** 2
    np.testing.assert_allclose(tr.position, want, atol=1e-11)
    np.testing.assert_allclose(tr.velocity, v0 + aw * t[:, None], atol=1e-12)
    np.testing.assert_allclose(tr.yaw, yaw0)
    np.testing.assert_allclose(tr.displacement[0], want[-1] - want[0], atol=1e-11)


def circle(t, V, w, yaw0):
    yaw = yaw0 + w * t
    p = (V / w) * np.stack([np.sin(yaw) - math.sin(yaw0), -(np.cos(yaw) - math.cos(yaw0))], -1)
    v = V * np.stack([np.cos(yaw), np.sin(yaw)], -1)
    return p, v, yaw


@pytest.mark.parametrize("dt", [2e-3, 1e-3])
def test_constant_turn_reproduced_to_integration_accuracy(dt):
    V, w, yaw0, T = 1.0, 0.5, -0.4, 4.0
    t = np.arange(0.0, T + dt / 2, dt)
    acc = np.column_stack([np.zeros_like(t), np.full_like(t, V * w)])  # centripetal, body y
    gyro = np.full_like(t, w)
    p, v, yaw = circle(t, V, w, yaw0)
    tr = integrate_imu(t, acc, gyro, yaw0=yaw0, v0=v[0])
    # trapezoid rule: global error O(dt^2); constant from the rotating-acceleration curvature
    tol = 2.0 * V * w**2 * T**2 * dt**2 + 1e-12
    assert np.max(np.abs(tr.position - p)) < tol
    np.testing.assert_allclose(tr.heading_change, [w * T], rtol=1e-12)
    np.testing.assert_allclose(wrap_angle(tr.yaw - yaw), 0.0, atol=1e-12)


def test_halving_dt_quarters_the_error():
    V, w, yaw0, T = 1.0, 0.8, 0.0, 3.0
    errs = []
    for dt in (4e-3, 2e-3):
        t = np.arange(0.0, T + dt / 2, dt)
        acc = np.column_stack([np.zeros_like(t), np.full_like(t, V * w)])
        p, v, _ = circle(t, V, w, yaw0)
        tr = integrate_imu(t, acc, np.full_like(t, w), yaw0=yaw0, v0=v[0])
        errs.append(np.max(np.abs(tr.position - p)))
    assert 3.5 < errs[0] / errs[1] < 4.5


def test_resets_restart_each_segment_error_from_zero():
    V, w, yaw0, dt = 1.0, 0.4, 0.2, 1e-2
    t = np.arange(0.0, 8.0 + dt / 2, dt)
    p, v, _ = circle(t, V, w, yaw0)
    bias = np.array([0.05, -0.03])  # body-frame accelerometer bias, m/s^2
    acc = np.column_stack([np.zeros_like(t), np.full_like(t, V * w)]) + bias
    gyro = np.full_like(t, w)
    resets = np.array([2.0, 4.0, 6.0])
    idx = np.searchsorted(t, resets)
    tr = integrate_imu(t, acc, gyro, yaw0=yaw0, v0=v[0], reset_times=resets, reset_velocity=v[idx])
    free = integrate_imu(t, acc, gyro, yaw0=yaw0, v0=v[0])
    bounds = [0, *idx, t.size - 1]
    assert tr.displacement.shape == (4, 2)
    np.testing.assert_allclose(tr.seg_t0, t[bounds[:-1]])
    np.testing.assert_allclose(tr.seg_t1, t[bounds[1:]])
    b = float(np.linalg.norm(bias))
    for s in range(4):
        i0, i1 = bounds[s], bounds[s + 1]
        # relative position and velocity error start from zero at each segment start
        assert np.all(tr.rel_position[i0] == 0.0)
        np.testing.assert_allclose(tr.velocity[i0], v[i0], atol=1e-12)
        rel_true = p[i0 : i1 + 1] - p[i0]
        rel_err = np.linalg.norm(tr.rel_position[i0 : i1 + 1] - rel_true, axis=1)
        rel_err[-1] = np.linalg.norm(tr.displacement[s] - (p[i1] - p[i0]))
        tau = t[i0 : i1 + 1] - t[i0]
        # the error of a segment is the bias double-integrated over that segment only
        assert np.all(rel_err <= 0.5 * b * tau**2 * 1.01 + 1e-6)
        assert rel_err[-1] == pytest.approx(0.5 * b * 2.0**2, rel=0.05)
    # without resets the error keeps growing quadratically over the whole run
    err_free = np.linalg.norm(free.position[-1] - p[-1])
    assert err_free > 5 * np.linalg.norm(tr.displacement[-1] - (p[-1] - p[idx[-1]]))


def test_paper_style_stop_and_go_segments():
    """Robot at rest at each decision point (default zero reset velocity): a sin-shaped
    acceleration pulse per segment moves it A T^2 / (2 pi) forward."""
    dt, Tseg, A = 1e-3, 2.0, 0.6
    t = np.arange(0.0, 3 * Tseg + dt / 2, dt)
    tau = np.mod(t, Tseg)
    acc = np.column_stack([A * np.sin(2 * np.pi * tau / Tseg), np.zeros_like(t)])
    gyro = np.zeros_like(t)
    tr = integrate_imu(t, acc, gyro, yaw0=0.5, reset_times=[Tseg, 2 * Tseg])
    d = A * Tseg**2 / (2 * np.pi)
    want = d * np.array([math.cos(0.5), math.sin(0.5)])
    np.testing.assert_allclose(tr.displacement, np.tile(want, (3, 1)), atol=1e-6)
    np.testing.assert_allclose(tr.position[-1], 3 * want, atol=3e-6)
    np.testing.assert_allclose(tr.velocity[np.searchsorted(t, [Tseg, 2 * Tseg])], 0.0)


def test_reset_yaw_is_applied():
    t = np.linspace(0.0, 2.0, 201)
    acc = np.zeros((t.size, 2))
    acc[:, 0] = 1.0
    gyro = np.full(t.size, 0.3)
    tr = integrate_imu(t, acc, gyro, reset_times=[1.0], reset_yaw=[0.0])
    assert tr.yaw[100] == 0.0
    assert tr.heading_change == pytest.approx([0.3, 0.3])


def test_integrate_imu_bad_input():
    t = np.linspace(0, 1, 11)
    acc = np.zeros((11, 3))
    g = np.zeros((11, 3))
    with pytest.raises(TimeOrderError, match="t"):
        integrate_imu(t[::-1], acc, g)
    with pytest.raises(ShapeError, match="acc"):
        integrate_imu(t, acc[:5], g)
    with pytest.raises(ShapeError, match="gyro"):
        integrate_imu(t, acc, g[:, :2])
    with pytest.raises(DataError, match="reset_times"):
        integrate_imu(t, acc, g, reset_times=[1.5])
    with pytest.raises(ShapeError, match="reset_velocity"):
        integrate_imu(t, acc, g, reset_times=[0.5], reset_velocity=np.zeros((2, 2)))


# ---- Imu error model -----------------------------------------------------------------------


def test_imu_sample_bias_scale_sigma():
    imu = Imu(
        accel_sigma=0.05,
        gyro_sigma=0.01,
        accel_bias=(0.1, -0.2, 0.05),
        gyro_bias=(0.0, 0.01, -0.02),
        accel_scale=(1.02, 0.99, 1.0),
        gyro_scale=(1.0, 1.0, 1.05),
    )
    K = 40_000
    f = np.tile([1.0, 2.0, 9.81], (K, 1))
    w = np.tile([0.1, -0.2, 0.5], (K, 1))
    acc, gyr = imu.sample(f, w, None, np.random.default_rng(3))
    want_a = np.array([1.02 * 1.0 + 0.1, 0.99 * 2.0 - 0.2, 9.81 + 0.05])
    want_g = np.array([0.1, -0.2 + 0.01, 1.05 * 0.5 - 0.02])
    np.testing.assert_allclose(acc.mean(0), want_a, atol=5 * 0.05 / math.sqrt(K))
    np.testing.assert_allclose(gyr.mean(0), want_g, atol=5 * 0.01 / math.sqrt(K))
    np.testing.assert_allclose(acc.std(0), 0.05, rtol=0.02)
    np.testing.assert_allclose(gyr.std(0), 0.01, rtol=0.02)
    for j in range(3):
        assert stats.kstest((acc[:, j] - want_a[j]) / 0.05, "norm").pvalue > 1e-3
    assert imu.accel_noise_density == pytest.approx(0.005)


def test_imu_bias_random_walk_increments():
    imu = Imu(0.02, 0.001, accel_bias_walk=0.01, gyro_bias_walk=0.002, rate_hz=200.0)
    K = 20_000
    acc, gyr, ba, bg = imu.sample_with_bias(
        np.zeros((K, 3)), np.zeros((K, 3)), None, np.random.default_rng(5)
    )
    np.testing.assert_allclose(ba[0], 0.0)
    np.testing.assert_allclose(np.diff(ba, axis=0).std(0), 0.01 * math.sqrt(1 / 200), rtol=0.03)
    np.testing.assert_allclose(np.diff(bg, axis=0).std(0), 0.002 * math.sqrt(1 / 200), rtol=0.03)
    np.testing.assert_allclose((acc - ba).std(0), 0.02, rtol=0.03)
    np.testing.assert_allclose((gyr - bg).std(0), 0.001, rtol=0.03)
    a2, _ = imu.sample(np.zeros((K, 3)), np.zeros((K, 3)), None, np.random.default_rng(5))
    np.testing.assert_array_equal(a2, acc)


@pytest.mark.parametrize(
    ("kw", "exc", "field"),
    [
        ({"accel_sigma": -0.1}, ModelError, "accel_sigma"),
        ({"rate_hz": 0.0}, ModelError, "rate_hz"),
        ({"accel_bias": (0.0, 0.0)}, ShapeError, "accel_bias"),
        ({"gyro_scale": (1.0, 0.0, 1.0)}, ModelError, "gyro_scale"),
        ({"gyro_bias_walk": -1.0}, ModelError, "gyro_bias_walk"),
    ],
)
def test_imu_bad_parameters(kw, exc, field):
    args = {"accel_sigma": 0.1, "gyro_sigma": 0.01, **kw}
    with pytest.raises(exc, match=field):
        Imu(**args)


def test_imu_sample_shape_errors():
    imu = Imu(0.1, 0.01)
    with pytest.raises(ShapeError, match="specific_force_body"):
        imu.sample(np.zeros((5, 2)), np.zeros((5, 3)), None, np.random.default_rng(0))
    with pytest.raises(ShapeError, match="omega_body"):
        imu.sample(np.zeros((5, 3)), np.zeros((4, 3)), None, np.random.default_rng(0))


# ---- IMU-driven motion models ------------------------------------------------------------


@pytest.mark.parametrize(
    "m", [InertialPlanar(0.05, 0.01), InertialPlanarBias(0.05, 0.01, 100.0, 1e-3, 1e-4)]
)
def test_inertial_F_matches_finite_differences(m):
    assert isinstance(m, MotionModel)
    rng = np.random.default_rng(0)
    for _ in range(10):
        x = rng.uniform(-2, 2, m.dim)
        x[4] = rng.uniform(-3, 3)
        u = rng.normal(size=3)
        dt = rng.uniform(0.005, 0.5)
        np.testing.assert_allclose(
            m.F(x, u, dt),
            numerical_jacobian(lambda xx, u=u, dt=dt: m.f(xx, u, dt), x),
            rtol=1e-6,
            atol=1e-8,
        )


@pytest.mark.parametrize(
    "m", [InertialPlanar(0.05, 0.01, 50.0), InertialPlanarBias(0.05, 0.01, 50.0, 1e-3, 1e-4)]
)
def test_inertial_Q_equals_G_sigma_G(m):
    x = np.array([0.1, 0.2, 0.5, -0.3, 0.7, 0.02, -0.01, 0.003])[: m.dim]
    u = np.array([0.4, -0.2, 0.6])
    dt = 0.3
    G = numerical_jacobian(lambda uu: m.f(x, uu, dt), u)
    Su = np.diag([0.05**2, 0.05**2, 0.01**2]) / (50.0 * dt)
    want = G @ Su @ G.T
    if m.dim == 8:
        want[5:, 5:] += np.diag([1e-6, 1e-6, 1e-8]) * dt
    np.testing.assert_allclose(m.Q(x, u, dt), want, rtol=1e-6, atol=1e-14)


def test_inertial_f_matches_ode_for_constant_readings():
    m = InertialPlanar(0.05, 0.01)
    x0 = np.array([1.0, -1.0, 0.5, 0.2, 0.4])
    ax, ay, gz = 0.8, -0.3, 0.9
    dt = 0.02

    def rhs(_t, s):
        c, sn = math.cos(s[4]), math.sin(s[4])
        return [s[2], s[3], c * ax - sn * ay, sn * ax + c * ay, gz]

    want = solve_ivp(rhs, (0, dt), x0, rtol=1e-12, atol=1e-13).y[:, -1]
    got = m.f(x0, np.array([ax, ay, gz]), dt)
    # centred headings: the velocity misses the chord factor sin(gz dt/2) / (gz dt/2), a local
    # error |a| dt (gz dt)^2 / 24; the position error is an order of dt smaller
    a = math.hypot(ax, ay)
    np.testing.assert_allclose(got[2:4], want[2:4], atol=1.1 * a * dt * (gz * dt) ** 2 / 24)
    np.testing.assert_allclose(got[:2], want[:2], atol=a * dt**2 * (gz * dt) ** 2 / 24)
    np.testing.assert_allclose(got[4], want[4], atol=1e-12)


def test_inertial_bias_state_corrects_readings():
    mb = InertialPlanarBias(0.05, 0.01)
    m = InertialPlanar(0.05, 0.01)
    x5 = np.array([0.0, 1.0, 0.3, 0.1, 0.2])
    b = np.array([0.1, -0.05, 0.02])
    u = np.array([0.5, 0.4, 0.3])
    out = mb.f(np.concatenate([x5, b]), u, 0.1)
    np.testing.assert_allclose(out[:5], m.f(x5, u - b, 0.1))
    np.testing.assert_allclose(out[5:], b)
    assert mb.angle_indices == (4,) and mb.dim == 8


def test_inertial_q_consistent_with_imu_noise_at_the_imu_rate():
    """One step of the IMU rate driven by Imu.sample readings spreads like Q."""
    imu = Imu(accel_sigma=0.2, gyro_sigma=0.05, rate_hz=100.0)
    m = InertialPlanar.from_imu(imu)
    dt = 1.0 / imu.rate_hz
    x = np.array([0.0, 0.0, 1.0, 0.5, 0.3])
    true_u = np.array([0.5, 2.0, 1.0])
    N = 40_000
    f_true = np.tile([true_u[0], true_u[1], 9.81], (N, 1))
    w_true = np.tile([0.0, 0.0, true_u[2]], (N, 1))
    acc, gyr = imu.sample(f_true, w_true, None, np.random.default_rng(1))
    u = np.column_stack([acc[:, 0], acc[:, 1], gyr[:, 2]])
    out = m.f(np.tile(x, (N, 1)), u, dt)
    Q = m.Q(x, true_u, dt)
    C = np.cov(out[:, :4].T)
    scale = np.sqrt(np.outer(np.diag(Q[:4, :4]), np.diag(Q[:4, :4])))
    np.testing.assert_allclose(C / scale, Q[:4, :4] / scale, atol=0.04)
    assert out[:, 4].std() == pytest.approx(math.sqrt(Q[4, 4]), rel=0.03)


@pytest.mark.parametrize(
    "m", [InertialPlanar(0.02, 0.005), InertialPlanarBias(0.02, 0.005, 100.0, 0.01, 0.002)]
)
def test_inertial_sample_matches_f_and_Q(m):
    x = np.array([0.0, 0.0, 1.0, 0.5, 3.1, 0.01, 0.0, 0.001])[: m.dim]
    u = np.array([0.3, -0.1, 0.4])
    dt = 0.5
    N = 40_000
    s = m.sample(np.tile(x, (N, 1)), u, dt, np.random.default_rng(2))
    r = s - m.f(x, u, dt)
    r[:, 4] = wrap_angle(r[:, 4])
    Q = m.Q(x, u, dt)
    assert np.all(np.abs(r.mean(0)) < 5 * np.sqrt(np.diag(Q) / N) + 1e-9)
    scale = np.sqrt(np.outer(np.diag(Q), np.diag(Q)))
    np.testing.assert_allclose(np.cov(r.T) / scale, Q / scale, atol=0.04)
    lp = m.logpdf(s[:10], np.tile(x, (10, 1)), u, dt)
    assert lp.shape == (10,) and np.all(np.isfinite(lp))


def test_inertial_bad_parameters():
    with pytest.raises(ModelError, match="gyro_sigma"):
        InertialPlanar(0.1, -0.1)
    with pytest.raises(ModelError, match="accel_bias_walk"):
        InertialPlanarBias(0.1, 0.1, 100.0, -1.0)
