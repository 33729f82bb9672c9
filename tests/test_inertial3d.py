"""3-D inertial motion model, TDOA sensor and error-state EKF (``roboloc.models.inertial3d``).

Independent answers: scipy's ``Rotation`` for SO(3) maps, central finite differences for every
analytic Jacobian, an analytic helix (with a constant body rate) whose noise-free IMU must
integrate back to it, and a Monte Carlo of the sub-stepped noisy strapdown integration for Q.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from roboloc.core.belief import Gaussian
from roboloc.core.model import StateSpaceModel
from roboloc.core.stream import Stream
from roboloc.errors import ConfigError, ModelError, ShapeError
from roboloc.filters.ekf import ExtendedKalmanFilter
from roboloc.filters.eskf import ErrorStateEKF
from roboloc.filters.run import run_filter
from roboloc.models.base import numerical_jacobian
from roboloc.models.inertial3d import (
    GRAVITY,
    Inertial3D,
    Tdoa3D,
    imu_controls,
    quat_to_rotvec,
    right_jacobian,
    right_jacobian_inv,
    rotvec_to_quat,
    skew,
    so3_exp,
    so3_log,
)
from roboloc.models.noise import Gaussian1D

RNG = np.random.default_rng(20261214)
PHIS = [np.array([0.3, -0.2, 0.5]), np.array([1e-6, 2e-6, -1e-6]), np.array([0.0, 0.0, 2.9])]


def _state(phi: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    x = np.r_[rng.normal(size=3), rng.normal(size=3), phi, 0.1 * rng.normal(size=6)]
    return x


def _u(rng: np.random.Generator) -> np.ndarray:
    return np.r_[rng.normal(size=3) + np.array([0.0, 0.0, GRAVITY]), rng.normal(size=3)]


# ------------------------------------------------------------------ SO(3)
@pytest.mark.parametrize("phi", PHIS)
def test_so3_maps_match_scipy(phi: np.ndarray) -> None:
    R = so3_exp(phi)
    np.testing.assert_allclose(R, Rotation.from_rotvec(phi).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(so3_log(R), phi, atol=1e-9)
    q = rotvec_to_quat(phi)
    np.testing.assert_allclose(q, Rotation.from_rotvec(phi).as_quat(), atol=1e-12)
    np.testing.assert_allclose(quat_to_rotvec(q), phi, atol=1e-12)
    # batched path agrees with the single-vector fast path
    np.testing.assert_allclose(so3_exp(np.stack([phi, phi]))[1], R, atol=1e-14)
    np.testing.assert_allclose(so3_log(np.stack([R, R]))[0], so3_log(R), atol=1e-12)
    np.testing.assert_allclose(skew(phi) @ np.ones(3), np.cross(phi, np.ones(3)), atol=1e-15)


def test_so3_log_near_half_turn() -> None:
    phi = np.array([0.0, 0.0, np.pi - 1e-5])
    np.testing.assert_allclose(so3_log(so3_exp(phi)), phi, atol=1e-8)
    np.testing.assert_allclose(so3_log(so3_exp(phi[None]))[0], phi, atol=1e-8)


def test_so3_log_is_well_conditioned_towards_a_half_turn() -> None:
    """Log of scipy's rotation matrices (an independent rounding of R) returns phi to a few ulp
    for every |phi| from pi - 0.3 to pi - 1e-6, as scipy's own as_rotvec does. The arccos route
    (theta / (2 sin theta) vee(R - R^T)) misses by up to 4e-10 rad on these matrices."""
    rng = np.random.default_rng(3)
    axis = rng.normal(size=(400, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    phi = axis * (np.pi - np.geomspace(0.3, 1e-6, 400))[:, None]
    R = Rotation.from_rotvec(phi).as_matrix()
    tol = 4 * np.finfo(float).eps
    np.testing.assert_allclose(Rotation.from_matrix(R).as_rotvec(), phi, atol=tol)  # the oracle
    np.testing.assert_allclose(so3_log(R), phi, atol=tol)
    np.testing.assert_allclose(np.array([so3_log(r) for r in R]), phi, atol=tol)


@pytest.mark.parametrize("phi", PHIS[:2])
def test_right_jacobian_finite_differences(phi: np.ndarray) -> None:
    def local(d: np.ndarray) -> np.ndarray:  # Log(Exp(phi)^T Exp(phi + d)) ~= J_r d
        return so3_log(np.swapaxes(so3_exp(phi), -1, -2) @ so3_exp(phi + d))

    J = numerical_jacobian(local, np.zeros(3))
    np.testing.assert_allclose(right_jacobian(phi), J, atol=1e-7)
    np.testing.assert_allclose(right_jacobian_inv(phi) @ right_jacobian(phi), np.eye(3), atol=1e-12)


# ------------------------------------------------------------------ Jacobians
@pytest.mark.parametrize("phi", PHIS)
@pytest.mark.parametrize("bias", [True, False])
def test_motion_jacobian_rotation_vector(phi: np.ndarray, bias: bool) -> None:
    m = Inertial3D(bias=bias)
    x = _state(phi, RNG)[: m.dim]
    u = _u(RNG)
    for dt in (0.002, 0.05):
        Fn = numerical_jacobian(lambda xx, dt=dt: m.f(xx, u, dt), x)
        np.testing.assert_allclose(m.F(x, u, dt), Fn, atol=1e-7)


@pytest.mark.parametrize("phi", PHIS)
def test_motion_jacobian_error_state(phi: np.ndarray) -> None:
    m = Inertial3D(error_state=True)
    x = _state(phi, RNG)
    u = _u(RNG)
    dt = 0.02
    y0 = m.f(x, u, dt)

    def local(dx: np.ndarray) -> np.ndarray:
        y = m.f(m.retract(x, dx), u, dt)
        d = y - y0
        d[..., 6:9] = so3_log(so3_exp(y0[6:9]).T @ so3_exp(y[..., 6:9]))
        return d

    np.testing.assert_allclose(m.F(x, u, dt), numerical_jacobian(local, np.zeros(15)), atol=1e-7)


@pytest.mark.parametrize("error_state", [False, True])
@pytest.mark.parametrize("phi", PHIS)
def test_tdoa_jacobian(phi: np.ndarray, error_state: bool) -> None:
    s = Tdoa3D(
        [0.1, -0.3, 2.5],
        [3.0, 1.0, 0.4],
        [-0.0125, 0.0013, 0.0908],
        Gaussian1D(0.1, 0.02),
        error_state=error_state,
    )
    x = _state(phi, RNG)
    m = Inertial3D(error_state=True)
    if error_state:
        Hn = numerical_jacobian(lambda dx: s.h(m.retract(x, dx)), np.zeros(15))
    else:
        Hn = numerical_jacobian(s.h, x)
    np.testing.assert_allclose(s.H(x), Hn, atol=1e-8)
    q = s.antenna(x)
    expect = np.linalg.norm(q - [3.0, 1.0, 0.4]) - np.linalg.norm(q - [0.1, -0.3, 2.5]) + 0.02
    assert s.h(x)[0] == pytest.approx(expect)
    assert s.R()[0, 0] == pytest.approx(0.01)


def test_tdoa_on_an_appended_state_depends_on_it_not_at_all() -> None:
    """With a barometer offset appended (16 states) the TDOA Jacobian is the 15-state one with
    a zero column, checked by finite differences; fewer than 9 states is a ConfigError."""
    args = ([0.1, -0.3, 2.5], [3.0, 1.0, 0.4], [-0.0125, 0.0013, 0.0908], Gaussian1D(0.1))
    s15, s16 = Tdoa3D(*args, state_dim=15), Tdoa3D(*args, state_dim=16)
    x = np.r_[_state(PHIS[1], RNG), 189.9]
    Hn = numerical_jacobian(s16.h, x)
    np.testing.assert_allclose(s16.H(x), Hn, atol=1e-8)
    np.testing.assert_array_equal(s16.H(x)[:, :15], s15.H(x[:15]))
    assert s16.H(x)[0, 15] == 0.0 and s16.h(x)[0] == s15.h(x[:15])[0]
    with pytest.raises(ConfigError, match="state_dim: expected 9 or more"):
        Tdoa3D(*args, state_dim=8)


# ------------------------------------------------------------------ helix integrates back
W_B = np.array([0.12, -0.07, 0.35])  # constant body rate (rad/s): R(t) = R0 Exp(W_B t)
PHI0 = np.array([0.05, -0.04, 0.3])
RAD, OM, VZ = 1.5, 0.6, 0.08


def _helix(t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Position, velocity, acceleration (world) and attitude R(t) of the analytic helix."""
    c, s = np.cos(OM * t), np.sin(OM * t)
    p = np.stack([RAD * c, RAD * s, 1.0 + VZ * t], -1)
    v = np.stack([-RAD * OM * s, RAD * OM * c, VZ + 0 * t], -1)
    a = np.stack([-RAD * OM**2 * c, -RAD * OM**2 * s, 0 * t], -1)
    R = so3_exp(PHI0) @ so3_exp(t[:, None] * W_B)
    return p, v, a, R


def _helix_imu(t: np.ndarray) -> np.ndarray:
    _, _, a, R = _helix(t)
    f_b = np.einsum("tji,tj->ti", R, a - [0.0, 0.0, -GRAVITY])  # R^T (a - g)
    return np.hstack([f_b, np.broadcast_to(W_B, f_b.shape)])


@pytest.mark.parametrize("error_state", [False, True])
def test_noise_free_imu_integrates_back_to_helix(error_state: bool) -> None:
    """Mid-interval IMU samples (ZOH on [t_k, t_k+1]) reproduce the helix over 10 s."""
    m = Inertial3D(error_state=error_state)
    dt = 1e-3
    t = np.arange(0.0, 10.0 + dt / 2, dt)
    u = _helix_imu(t[:-1] + dt / 2)
    p, v, _, R = _helix(t)
    x = np.r_[p[0], v[0], so3_log(R[0]), np.zeros(6)]
    for k in range(t.size - 1):
        x = m.f(x, u[k], dt)
    assert np.linalg.norm(x[0:3] - p[-1]) < 1e-5  # second-order scheme: ~1e-7 m
    assert np.linalg.norm(x[3:6] - v[-1]) < 1e-6
    # the body rate is constant, so R' = R Exp(delta) is exact and only round-off is left: 5e-14
    # here (1e4 Exp/Log round trips, passing within 3e-5 rad of a half turn); the arccos Log
    # gathered 1.2e-9
    np.testing.assert_allclose(so3_log(R[-1].T @ so3_exp(x[6:9])), 0.0, atol=1e-11)


def test_averaged_controls_through_run_filter() -> None:
    """1 kHz samples averaged to 100 Hz by imu_controls, integrated by run_filter's EKF."""
    dt = 1e-3
    t = np.arange(0.0, 5.0, dt)
    u_hi = _helix_imu(t + dt / 2)
    tu, u = imu_controls(t, u_hi[:, :3], u_hi[:, 3:], 100.0)
    assert u.shape == (500, 6) and tu[1] == pytest.approx(0.01)
    np.testing.assert_allclose(u[0], u_hi[:10].mean(axis=0))
    m = Inertial3D()
    model = StateSpaceModel(m, {}, {"imu"})
    p, v, _, R = _helix(np.array([0.0, 5.0]))
    x0 = np.r_[p[0], v[0], so3_log(R[0]), np.zeros(6)]
    stream = Stream.merge({"imu": (np.r_[tu, 5.0], np.vstack([u, u[-1]]))})
    res = run_filter(ExtendedKalmanFilter(), model, Gaussian(x0, 1e-6 * np.eye(15)), stream)
    assert np.linalg.norm(res.mean[-1, 0:3] - p[1]) < 5e-4  # ~3e-5 m after 5 s
    # the covariance grows as the model says
    assert np.all(np.diag(res.cov[-1])[:6] > np.diag(res.cov[0])[:6])


# ------------------------------------------------------------------ Q by Monte Carlo
@pytest.mark.parametrize("error_state", [False, True])
def test_Q_matches_monte_carlo(error_state: bool) -> None:
    m = Inertial3D(
        accel_noise=0.2,
        gyro_noise=0.02,
        accel_bias_walk=0.05,
        gyro_bias_walk=0.01,
        error_state=error_state,
        substeps=16,
    )
    rng = np.random.default_rng(7)
    x = np.r_[0.1, 0.2, 1.0, 0.3, -0.2, 0.1, 0.2, -0.1, 0.4, 0.05, -0.02, 0.03, 0.01, 0.0, -0.01]
    u = np.r_[0.3, -0.2, GRAVITY + 0.1, 0.2, -0.3, 0.5]
    dt = 0.05
    N = 20000
    xs = m.sample(np.broadcast_to(x, (N, 15)), u, dt, rng)
    mu = m.f(x, u, dt)
    d = xs - mu
    if error_state:
        d[:, 6:9] = so3_log(so3_exp(mu[6:9]).T @ so3_exp(xs[:, 6:9]))
    Q = m.Q(x, u, dt)
    C = np.cov(d.T)
    sd = np.sqrt(np.diag(Q))
    np.testing.assert_allclose(np.sqrt(np.diag(C)), sd, rtol=0.03)
    corr = C / np.outer(sd, sd)
    np.testing.assert_allclose(corr, Q / np.outer(sd, sd), atol=0.03)
    # NEES of the samples: mean of chi-square(15) within its 99.9 % Monte Carlo band
    nz = np.einsum("ti,ij,tj->t", d, np.linalg.inv(Q), d)
    lo, hi = chi2.ppf([0.0005, 0.9995], 15 * N) / N
    assert lo < nz.mean() < hi
    # logpdf is the Gaussian of (f, Q)
    lp = m.logpdf(xs[:3], x, u, dt)
    L = np.linalg.cholesky(Q + 1e-15 * np.eye(15))
    zz = np.linalg.solve(L, (xs[:3] - mu).T)
    ref = -0.5 * (np.sum(zz**2, 0) + 2 * np.log(np.diag(L)).sum() + 15 * np.log(2 * np.pi))
    np.testing.assert_allclose(lp, ref, rtol=1e-10)


# ------------------------------------------------------------------ filters on a simulation
def test_ekf_and_eskf_track_simulated_helix() -> None:
    """IMU (noisy, biased) + TDOA of 6 anchors; EKF and ESKF agree and stay consistent."""
    rng = np.random.default_rng(3)
    anchors = np.array(
        [[-3, -3, 0.2], [3, -3, 2.8], [3, 3, 0.2], [-3, 3, 2.8], [0, -3.5, 1.5], [0, 3.5, 0.3]],
        float,
    )
    sa, sg = 0.05, 0.005
    dt = 0.01
    t = np.arange(0.0, 20.0, dt)
    u_true = _helix_imu(t + dt / 2)
    bias = np.r_[0.08, -0.05, 0.03, 0.004, -0.003, 0.002]
    u_meas = (
        u_true
        + bias
        + np.hstack(
            [
                sa / np.sqrt(dt) * rng.normal(size=(t.size, 3)),
                sg / np.sqrt(dt) * rng.normal(size=(t.size, 3)),
            ]
        )
    )
    lever = np.array([0.0, 0.0, 0.09])
    t_z = np.arange(0.005, 20.0, 0.02)
    p, _, _, R = _helix(t_z)
    q = p + np.einsum("tij,j->ti", R, lever)
    per: dict = {"imu": (t, u_meas)}
    results = {}
    for es in (False, True):
        sensors = {}
        for i in range(6):
            a, b = anchors[i], anchors[(i + 1) % 6]
            sensors[f"tdoa/{i}"] = Tdoa3D(a, b, lever, Gaussian1D(0.05), error_state=es)
        z_rng = np.random.default_rng(11)
        for i in range(6):
            a, b = anchors[i], anchors[(i + 1) % 6]
            z = np.linalg.norm(q - b, axis=1) - np.linalg.norm(q - a, axis=1)
            per[f"tdoa/{i}"] = (t_z[i::6], (z + 0.05 * z_rng.normal(size=z.size))[i::6])
        stream = Stream.merge(per)
        m = Inertial3D(sa, sg, 1e-3, 1e-4, error_state=es)
        p0, v0, _, R0 = _helix(np.array([0.0]))
        x0 = np.r_[p0[0] + 0.1, v0[0], so3_log(R0[0]) + 0.02, np.zeros(6)]
        P0 = np.diag(np.r_[[0.2**2] * 3, [0.1**2] * 3, [0.05**2] * 3, [0.1**2] * 3, [0.01**2] * 3])
        filt = ErrorStateEKF() if es else ExtendedKalmanFilter()
        model = StateSpaceModel(m, sensors, {"imu"})
        res = run_filter(filt, model, Gaussian(x0, P0), stream, u0=u_meas[0])
        pt, _, _, _ = _helix(res.t)
        e = res.mean[:, :3] - pt
        late = res.t > 5.0
        results[es] = res
        assert np.sqrt(np.mean(np.sum(e[late] ** 2, 1))) < 0.05
        nz = np.einsum("ti,tij,tj->t", e[late], np.linalg.inv(res.cov[late][:, :3, :3]), e[late])
        assert nz.mean() < 3 * 3.0  # consistent to within a factor 3 (time-averaged NEES)
        np.testing.assert_allclose(res.mean[-1, 9:12], bias[:3], atol=0.05)
    np.testing.assert_allclose(results[False].mean[:, :3], results[True].mean[:, :3], atol=0.02)


# ------------------------------------------------------------------ input checks
def test_input_errors() -> None:
    m = Inertial3D()
    with pytest.raises(ModelError, match="IMU control"):
        m.f(np.zeros(15), None, 0.01)
    with pytest.raises(ShapeError):
        m.f(np.zeros(14), np.zeros(6), 0.01)
    with pytest.raises(ConfigError):
        Inertial3D(accel_noise=-1.0)
    with pytest.raises(ModelError):
        Tdoa3D([0, 0, 0], [0, 0, 0])
    with pytest.raises(ConfigError):
        ErrorStateEKF(jacobian="numeric")
    with pytest.raises(ShapeError):
        imu_controls(np.arange(5.0), np.zeros((5, 3)), np.zeros((4, 3)))
    assert Inertial3D(bias=False).dim == 9
    assert not ErrorStateEKF.smoothable  # its cross covariance is of the error state
    assert len(Inertial3D().state_names) == 15
