"""Motion models against finite differences, Van Loan, ODE integration and Monte Carlo."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from roboloc.errors import ModelError, ShapeError
from roboloc.models.base import MotionModel
from roboloc.models.motion import (
    LOGPDF_JITTER,
    ConstantVelocity,
    DifferentialDrive,
    PaperScalar,
    RandomWalk,
    Unicycle,
    Unicycle3D,
    wrap_angle,
)


def fd_jacobian(fun, x, angle_out=(), step=1e-6):
    """Central differences; output differences of angle entries are wrapped."""
    x = np.asarray(x, dtype=np.float64)
    cols = []
    for i in range(x.shape[0]):
        h = step * max(1.0, abs(x[i]))
        e = np.zeros_like(x)
        e[i] = h
        d = fun(x + e) - fun(x - e)
        for j in angle_out:
            d[..., j] = wrap_angle(d[..., j])
        cols.append(d / (2 * h))
    return np.stack(cols, axis=-1)


def assert_cov_close(C, Q, tol=0.04):
    """Sample covariance vs Q, normalised by the standard deviations (N = 40 000 gives a
    standard error of about 0.005 to 0.007 on each normalised entry)."""
    scale = np.sqrt(np.outer(np.diag(Q), np.diag(Q)))
    np.testing.assert_allclose(C / scale, Q / scale, atol=tol)


def unicycle_states(rng, n):
    x = rng.uniform(-5, 5, (n, 3))
    x[:, 2] = rng.uniform(-3.0, 3.0, n)
    return x


MODELS = [
    PaperScalar(phi=0.9, velocity=1.5, sigma_r=0.2),
    ConstantVelocity(2, 0.5),
    ConstantVelocity(3, (0.1, 0.2, 0.3)),
    RandomWalk(1, 0.1),
    RandomWalk(3, 0.3),
    Unicycle(0.1, 0.05, 0.01),
    DifferentialDrive(0.45, 0.05),
    Unicycle3D(0.1, 0.05, 0.02),
]


@pytest.mark.parametrize("m", MODELS, ids=lambda m: type(m).__name__)
def test_protocol(m):
    assert isinstance(m, MotionModel)
    assert all(0 <= i < m.dim for i in getattr(m, "angle_indices", ()))


# ---- Jacobians ---------------------------------------------------------------------------


def _controls(m, rng):
    if isinstance(m, PaperScalar):
        return rng.normal(size=1)
    if isinstance(m, ConstantVelocity):
        return rng.normal(size=m.dims)
    if isinstance(m, RandomWalk):
        return rng.normal(size=m.dims)
    if isinstance(m, Unicycle3D):
        return np.array([rng.uniform(0.2, 2), rng.uniform(-1, 1), rng.normal()])
    return np.array([rng.uniform(0.2, 2), rng.uniform(-1, 1)])


@pytest.mark.parametrize("m", MODELS, ids=lambda m: type(m).__name__)
def test_F_matches_finite_differences(m):
    rng = np.random.default_rng(0)
    ang = tuple(getattr(m, "angle_indices", ()))
    for _ in range(10):
        x = rng.uniform(-3, 3, m.dim)
        u = _controls(m, rng)
        dt = rng.uniform(0.01, 1.5)
        F = m.F(x, u, dt)
        Fn = fd_jacobian(lambda xx, u=u, dt=dt: m.f(xx, u, dt), x, ang)
        np.testing.assert_allclose(F, Fn, rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("omega", [0.0, 1e-12, 1e-7, 1e-4, 5e-3, 0.02, 1.3, -2.0])
def test_unicycle_F_near_straight_line(omega):
    m = Unicycle(0.1, 0.05)
    x = np.array([1.0, -2.0, 0.7])
    u = np.array([1.2, omega])
    F = m.F(x, u, 0.8)
    Fn = fd_jacobian(lambda xx: m.f(xx, u, 0.8), x, (2,))
    np.testing.assert_allclose(F, Fn, rtol=1e-6, atol=1e-9)


def _G_fd(m, x, u, dt):
    return fd_jacobian(lambda uu: m.f(x, uu, dt), u, tuple(m.angle_indices))


@pytest.mark.parametrize("omega", [0.0, 1e-6, 3e-3, 0.011, 0.9])
@pytest.mark.parametrize(
    "m",
    [
        Unicycle(0.1, 0.05, 0.02),
        DifferentialDrive(0.4, 0.07, 0.01),
        Unicycle3D(0.1, 0.2, 0.3, 0.01),
    ],
    ids=lambda m: type(m).__name__,
)
def test_Q_equals_G_sigma_G_with_numerical_G(m, omega):
    x = np.array([0.5, 1.0, 0.3, -1.1])[: m.dim]
    dt = 0.7
    if isinstance(m, DifferentialDrive):
        u = np.array([1.0 - omega * 0.2, 1.0 + omega * 0.2])
        sig = np.array([m.sigma_wheel, m.sigma_wheel])
    elif isinstance(m, Unicycle3D):
        u = np.array([1.0, omega, 0.4])
        sig = np.array([m.sigma_v, m.sigma_omega, m.sigma_vz])
    else:
        u = np.array([1.0, omega])
        sig = np.array([m.sigma_v, m.sigma_omega])
    G = _G_fd(m, x, u, dt)
    npos = 3 if isinstance(m, Unicycle3D) else 2
    want = G @ np.diag(sig**2 / dt) @ G.T
    want[:npos, :npos] += m.sigma_pos**2 * dt * np.eye(npos)
    np.testing.assert_allclose(m.Q(x, u, dt), want, rtol=1e-6, atol=1e-12)


# ---- Constant velocity: Van Loan and composition -----------------------------------------


def van_loan(A, Lq, dt):
    n = A.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -A
    M[:n, n:] = Lq
    M[n:, n:] = A.T
    E = expm(M * dt)
    F = E[n:, n:].T
    return F, F @ E[:n, n:]


@pytest.mark.parametrize("dims", [2, 3])
@pytest.mark.parametrize("dt", [0.01, 0.3, 2.5])
def test_cv_matches_van_loan(dims, dt):
    q = np.array([0.3, 1.7, 0.9])[:dims]
    m = ConstantVelocity(dims, tuple(q))
    A = np.zeros((2 * dims, 2 * dims))
    A[:dims, dims:] = np.eye(dims)
    L = np.vstack([np.zeros((dims, dims)), np.eye(dims)])
    F, Q = van_loan(A, L @ np.diag(q) @ L.T, dt)
    np.testing.assert_allclose(m.F(None, None, dt), F, atol=1e-12)
    np.testing.assert_allclose(m.Q(None, None, dt), Q, rtol=1e-9, atol=1e-14)


def test_cv_Q_composition():
    m = ConstantVelocity(3, (0.2, 0.5, 1.0))
    dt1, dt2 = 0.37, 1.21
    F2 = m.F(None, None, dt2)
    lhs = F2 @ m.Q(None, None, dt1) @ F2.T + m.Q(None, None, dt2)
    np.testing.assert_allclose(lhs, m.Q(None, None, dt1 + dt2), rtol=1e-12)


def test_cv_acceleration_control_is_exact_kinematics():
    m = ConstantVelocity(2, 1.0)
    x = np.array([1.0, 2.0, 0.5, -0.3])
    a = np.array([0.2, -1.0])
    dt = 1.7
    out = m.f(x, a, dt)
    np.testing.assert_allclose(out[:2], x[:2] + x[2:] * dt + 0.5 * a * dt**2)
    np.testing.assert_allclose(out[2:], x[2:] + a * dt)
    np.testing.assert_allclose(m.f(x, a, dt), m.F(x, a, dt) @ x + m.B(dt) @ a)
    assert m.is_linear


def test_cv_logpdf_matches_scipy_and_sample_cov():
    m = ConstantVelocity(2, (0.4, 0.9))
    rng = np.random.default_rng(1)
    x = rng.normal(size=4)
    xn = rng.normal(size=(5, 4))
    Q = m.Q(None, None, 0.5) + LOGPDF_JITTER * np.eye(4)
    want = stats.multivariate_normal(m.f(x, None, 0.5), Q).logpdf(xn)
    np.testing.assert_allclose(m.logpdf(xn, x, None, 0.5), want, rtol=1e-10)
    s = m.sample(np.tile(x, (40_000, 1)), None, 0.5, rng)
    np.testing.assert_allclose(s.mean(axis=0), m.f(x, None, 0.5), atol=0.02)
    assert_cov_close(np.cov(s.T), m.Q(None, None, 0.5))


# ---- Paper scalar and random walk ------------------------------------------------------


def test_paper_scalar_variance_linear_in_dt():
    m = PaperScalar(phi=1.0, velocity=1.5, sigma_r=0.2, dt_ref=0.5)
    for dt in (0.1, 0.5, 2.0):
        assert m.Q(None, None, dt)[0, 0] == pytest.approx(0.04 * dt / 0.5)
    assert m.Q(None, None, 0.3)[0, 0] + m.Q(None, None, 0.9)[0, 0] == pytest.approx(
        m.Q(None, None, 1.2)[0, 0]
    )
    rng = np.random.default_rng(4)
    x = np.zeros((50_000, 1))
    for dt in (0.25, 2.0):
        s = m.sample(x, None, dt, rng)[:, 0]
        assert abs(s.mean() - 1.5 * dt) < 5 * math.sqrt(0.04 * dt / 0.5 / s.size)
        assert s.var() == pytest.approx(0.04 * dt / 0.5, rel=0.03)


def test_paper_scalar_eq7():
    m = PaperScalar(phi=0.8, velocity=1.5, sigma_r=0.1)
    np.testing.assert_allclose(m.f(np.array([2.0]), None, 1.0), [0.8 * 2.0 + 1.5])
    np.testing.assert_allclose(m.f(np.array([2.0]), np.array([0.5]), 2.0), [0.8 * 2.0 + 1.0])
    lp = m.logpdf(np.array([[3.0]]), np.array([[2.0]]), None, 1.0)
    np.testing.assert_allclose(lp, stats.norm(3.1, math.sqrt(0.01 + 1e-10)).logpdf(3.0))


def test_random_walk():
    m = RandomWalk(2, 0.3)
    x = np.array([1.0, 2.0])
    u = np.array([0.5, -1.0])
    np.testing.assert_allclose(m.f(x, u, 2.0), x + 2.0 * u)
    np.testing.assert_allclose(m.f(x, u, 2.0), m.F(x, u, 2.0) @ x + m.B(2.0) @ u)
    np.testing.assert_allclose(m.Q(x, None, 2.0), 0.09 * 2.0 * np.eye(2))
    s = m.sample(np.tile(x, (40_000, 1)), None, 2.0, np.random.default_rng(0))
    assert_cov_close(np.cov(s.T), 0.18 * np.eye(2))


# ---- Unicycle kinematics vs ODE -----------------------------------------------------------


def ode_unicycle(x0, v, w, dt, vz=None):
    def rhs(_t, s):
        out = [v * math.cos(s[-1]), v * math.sin(s[-1])]
        if vz is not None:
            out.append(vz)
        return [*out, w]

    sol = solve_ivp(rhs, (0.0, dt), x0, rtol=1e-11, atol=1e-12)
    return sol.y[:, -1]


@pytest.mark.parametrize("omega", [0.0, 1e-10, 1e-6, 1e-3, 0.01, 0.5, -1.7, 4.0])
def test_unicycle_matches_ode(omega):
    m = Unicycle(0.1, 0.1)
    x0 = np.array([0.3, -1.0, 2.9])
    got = m.f(x0, np.array([1.3, omega]), 1.4)
    want = ode_unicycle(x0, 1.3, omega, 1.4)
    np.testing.assert_allclose(got[:2], want[:2], atol=1e-8)
    assert abs(wrap_angle(got[2] - want[2])) < 1e-9
    assert -math.pi <= got[2] < math.pi


def test_unicycle3d_and_differential_drive_match_ode():
    m3 = Unicycle3D(0.1, 0.1, 0.1)
    x0 = np.array([0.0, 1.0, 2.0, -0.4])
    got = m3.f(x0, np.array([0.8, 0.6, -0.2]), 2.0)
    want = ode_unicycle(x0, 0.8, 0.6, 2.0, vz=-0.2)
    np.testing.assert_allclose(got, want, atol=1e-8)
    dd = DifferentialDrive(0.5, 0.05)
    x0 = np.array([1.0, 1.0, 0.2])
    vl, vr = 0.9, 1.2
    got = dd.f(x0, np.array([vl, vr]), 1.5)
    want = ode_unicycle(x0, (vl + vr) / 2, (vr - vl) / 0.5, 1.5)
    np.testing.assert_allclose(got, want, atol=1e-8)
    np.testing.assert_allclose(dd.wheel_to_unicycle([vl, vr]), [(vl + vr) / 2, 0.6])


def test_unicycle_broadcasts_over_particles():
    m = Unicycle(0.1, 0.1)
    rng = np.random.default_rng(3)
    X = unicycle_states(rng, 7)
    u = np.array([1.0, 0.3])
    out = m.f(X, u, 0.5)
    assert out.shape == (7, 3)
    for i in range(7):
        np.testing.assert_allclose(out[i], m.f(X[i], u, 0.5))
    U = rng.normal(size=(7, 2))
    out2 = m.f(X, U, 0.5)
    for i in range(7):
        np.testing.assert_allclose(out2[i], m.f(X[i], U[i], 0.5))
    lp = m.logpdf(out, X, u, 0.5)
    assert lp.shape == (7,)


@pytest.mark.parametrize(
    ("m", "x", "u"),
    [
        (Unicycle(0.02, 0.01, 0.005), np.array([1.0, 2.0, 0.4]), np.array([1.0, 0.5])),
        (Unicycle(0.02, 0.01), np.array([1.0, 2.0, -3.0]), np.array([0.7, 0.0])),
        (DifferentialDrive(0.4, 0.01, 0.003), np.array([0.0, 0.0, 1.0]), np.array([0.8, 1.0])),
        (Unicycle3D(0.02, 0.01, 0.03), np.array([0.0, 0.0, 1.0, 2.0]), np.array([1.0, 0.3, 0.1])),
    ],
    ids=["unicycle", "straight", "diffdrive", "unicycle3d"],
)
def test_sample_mean_cov_match_f_and_Q(m, x, u):
    dt = 0.6
    rng = np.random.default_rng(12)
    N = 40_000
    s = m.sample(np.tile(x, (N, 1)), u, dt, rng)
    mean = m.f(x, u, dt)
    resid = s - mean
    yi = m.angle_indices[0]
    resid[:, yi] = wrap_angle(resid[:, yi])
    Q = m.Q(x, u, dt)
    se = np.sqrt(np.diag(Q) / N)
    # first order: bias O(sigma^2) is far below the Monte Carlo error with small noise
    assert np.all(np.abs(resid.mean(axis=0)) < 5 * se + 1e-7)
    assert_cov_close(np.cov(resid.T), Q)


def test_unicycle_logpdf_gaussian_approximation():
    m = Unicycle(0.1, 0.05, 0.02)
    x = np.array([0.0, 1.0, 3.1])
    u = np.array([1.0, 0.2])
    mean = m.f(x, u, 0.5)
    Q = m.Q(x, u, 0.5) + LOGPDF_JITTER * np.eye(3)
    xn = mean + np.array([0.01, -0.02, 0.03])
    want = stats.multivariate_normal(mean, Q).logpdf(xn)
    assert float(m.logpdf(xn, x, u, 0.5)) == pytest.approx(want, rel=1e-9)
    # yaw residual is wrapped: adding 2 pi to the new yaw does not change the density
    xw = xn + np.array([0.0, 0.0, 2 * math.pi])
    assert float(m.logpdf(xw, x, u, 0.5)) == pytest.approx(want, rel=1e-9)


def test_zero_dt_adds_no_noise():
    rng = np.random.default_rng(0)
    for m in MODELS:
        x = rng.uniform(-1, 1, (4, m.dim))
        u = _controls(m, rng)
        np.testing.assert_allclose(m.Q(x[0], u, 0.0), 0.0, atol=0)
        np.testing.assert_allclose(m.sample(x, u, 0.0, rng), m.f(x, u, 0.0))
        assert np.all(np.isfinite(m.logpdf(m.f(x, u, 0.0), x, u, 0.0)))


def test_wrap_angle_range():
    a = np.array([-math.pi, math.pi, 3 * math.pi, -7.0, 0.0, 1e-12])
    w = wrap_angle(a)
    assert np.all(w >= -math.pi) and np.all(w < math.pi)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-12)
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)


@pytest.mark.parametrize(
    ("ctor", "exc", "field"),
    [
        (lambda: ConstantVelocity(4), ModelError, "dims"),
        (lambda: ConstantVelocity(2, -1.0), ModelError, "accel_psd"),
        (lambda: ConstantVelocity(2, (1.0, 2.0, 3.0)), ShapeError, "accel_psd"),
        (lambda: RandomWalk(0), ModelError, "dims"),
        (lambda: RandomWalk(2, -0.1), ModelError, "sigma_rate"),
        (lambda: PaperScalar(sigma_r=-1.0), ModelError, "sigma_r"),
        (lambda: PaperScalar(dt_ref=0.0), ModelError, "dt_ref"),
        (lambda: Unicycle(-0.1, 0.1), ModelError, "sigma_v"),
        (lambda: Unicycle(0.1, float("inf")), ModelError, "sigma_omega"),
        (lambda: DifferentialDrive(0.0, 0.1), ModelError, "wheel_base"),
        (lambda: Unicycle3D(0.1, 0.1, -2.0), ModelError, "sigma_vz"),
    ],
)
def test_bad_parameters(ctor, exc, field):
    with pytest.raises(exc, match=field):
        ctor()


def test_bad_call_arguments():
    m = Unicycle(0.1, 0.1)
    with pytest.raises(ModelError, match="dt"):
        m.f(np.zeros(3), np.zeros(2), -0.1)
    with pytest.raises(ShapeError, match="u"):
        m.f(np.zeros(3), np.zeros(3), 0.1)
    with pytest.raises(ShapeError, match="x"):
        m.f(np.zeros(4), np.zeros(2), 0.1)


@settings(max_examples=40, deadline=None, derandomize=True)
@given(
    i=st.integers(0, len(MODELS) - 1),
    seed=st.integers(0, 2**31),
    dt=st.floats(0.0, 5.0),
)
def test_Q_symmetric_psd_property(i, seed, dt):
    m = MODELS[i]
    rng = np.random.default_rng(seed)
    x = rng.uniform(-10, 10, m.dim)
    u = 3 * _controls(m, rng)
    Q = m.Q(x, u, dt)
    assert Q.shape == (m.dim, m.dim)
    np.testing.assert_allclose(Q, Q.T, atol=1e-15)
    assert np.linalg.eigvalsh(Q)[0] >= -1e-12 * max(1.0, float(np.max(np.abs(Q))))
