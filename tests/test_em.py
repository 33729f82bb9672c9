"""Tests of EM estimation of Q and R: pykalman on the same data, direct MLE, recovery in CI."""

from __future__ import annotations

import math

import numpy as np
import pytest

from roboloc.calibrate.em import (
    LinearGaussianSSM,
    em_qr,
    kalman_loglik,
    kalman_smooth,
    qr_standard_errors,
)
from roboloc.errors import ConfigError, DataError, ShapeError
from roboloc.rng import as_generator

pykalman = pytest.importorskip("pykalman")


def _simulate(F, H, Q, R, x0, T, seed):
    g = as_generator(seed)
    n, m = F.shape[0], H.shape[0]
    x = np.array(x0, dtype=float)
    z = np.empty((T, m))
    for t in range(T):
        z[t] = H @ x + g.multivariate_normal(np.zeros(m), R)
        x = F @ x + g.multivariate_normal(np.zeros(n), Q)
    return z


@pytest.fixture(scope="module")
def cv():
    dt = 0.1
    F = np.array([[1.0, dt], [0.0, 1.0]])
    H = np.array([[1.0, 0.0], [0.0, 1.0]])
    Q = 0.5 * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
    R = np.diag([0.04, 0.09])
    z = _simulate(F, H, Q, R, [0.0, 1.0], 150, seed=1)
    m0 = LinearGaussianSSM(F, H, 0.1 * np.eye(2), 0.2 * np.eye(2), np.zeros(2), np.eye(2))
    return z, m0


def test_agrees_with_pykalman_em(cv):
    z, m0 = cv
    res = em_qr(z, m0, n_iter=8)
    kf = pykalman.KalmanFilter(
        transition_matrices=m0.F,
        observation_matrices=m0.H,
        transition_covariance=m0.Q,
        observation_covariance=m0.R,
        initial_state_mean=m0.x0,
        initial_state_covariance=m0.P0,
        em_vars=["transition_covariance", "observation_covariance"],
    ).em(z, n_iter=8)
    np.testing.assert_allclose(res.model.Q, kf.transition_covariance, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(res.model.R, kf.observation_covariance, rtol=1e-8, atol=1e-12)
    assert res.loglik[-1] == pytest.approx(kf.loglikelihood(z), rel=1e-10)
    assert np.all(np.diff(res.loglik) > -1e-9)  # EM never decreases the likelihood
    # the smoother itself against pykalman's
    xs, Ps, _, _ = kalman_smooth(z, m0)
    ref_x, ref_P = pykalman.KalmanFilter(
        transition_matrices=m0.F, observation_matrices=m0.H, transition_covariance=m0.Q,
        observation_covariance=m0.R, initial_state_mean=m0.x0, initial_state_covariance=m0.P0,
    ).smooth(z)  # fmt: skip
    np.testing.assert_allclose(xs, ref_x, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(Ps, ref_P, rtol=1e-9, atol=1e-12)


def test_position_only_measurements_agree_with_pykalman_em(cv):
    # a 2-D state seen through one row of H (velocity unobserved), full Q and R estimated
    z, m0 = cv
    m1 = LinearGaussianSSM(m0.F, [[1.0, 0.0]], m0.Q, [[0.2]], m0.x0, m0.P0)
    res = em_qr(z[:, :1], m1, n_iter=6)
    kf = pykalman.KalmanFilter(
        transition_matrices=m1.F, observation_matrices=m1.H, transition_covariance=m1.Q,
        observation_covariance=m1.R, initial_state_mean=m1.x0, initial_state_covariance=m1.P0,
        em_vars=["transition_covariance", "observation_covariance"],
    ).em(z[:, :1], n_iter=6)  # fmt: skip
    np.testing.assert_allclose(res.model.Q, kf.transition_covariance, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(res.model.R, kf.observation_covariance, rtol=1e-8, atol=1e-12)
    assert res.loglik[-1] == pytest.approx(kf.loglikelihood(z[:, :1]), rel=1e-10)


def test_returns_new_model_and_respects_constraints(cv):
    z, m0 = cv
    Q0, R0 = m0.Q.copy(), m0.R.copy()
    res = em_qr(z, m0, n_iter=3, fix_r=True)
    np.testing.assert_array_equal(m0.Q, Q0)  # input untouched
    np.testing.assert_array_equal(res.model.R, R0)
    assert not np.allclose(res.model.Q, Q0)
    full_r = m0.with_(R=np.array([[0.2, 0.05], [0.05, 0.2]]))
    res = em_qr(z, full_r, n_iter=3, diagonal_r=True, fix_q=True)
    assert res.model.R[0, 1] == 0.0 and res.model.R[1, 0] == 0.0
    np.testing.assert_array_equal(res.model.Q, full_r.Q)
    with pytest.raises(ConfigError, match="nothing to estimate"):
        em_qr(z, m0, fix_q=True, fix_r=True)


def _dense_loglik(z, q, r, p0):
    """Brute-force log-likelihood of the local-level model x_t = x_{t-1} + w_t, z_t = x_t + v_t,
    x_0 ~ N(0, p0): z ~ N(0, p0 + q min(i, j) + r delta_ij), by a dense Cholesky (no filter)."""
    i = np.arange(z.shape[0])
    C = p0 + q * np.minimum.outer(i, i) + r * np.eye(i.size)
    L = np.linalg.cholesky(C)
    a = np.linalg.solve(L, z[:, 0])
    return -0.5 * (a @ a) - np.log(np.diag(L)).sum() - 0.5 * i.size * math.log(2 * math.pi)


def test_recovers_known_q_r_within_asymptotic_ci():
    q, r, T = 0.05, 0.2, 800
    z = _simulate(np.eye(1), np.eye(1), q * np.eye(1), r * np.eye(1), [0.0], T, seed=7)
    m0 = LinearGaussianSSM(np.eye(1), np.eye(1), [[0.5]], [[0.5]], [0.0], [[10.0]])
    # the engine's likelihood (run_filter's prediction-error decomposition) equals the dense one
    ll = kalman_loglik(z, m0.with_(Q=[[q]], R=[[r]]))
    assert ll == pytest.approx(_dense_loglik(z, q, r, 10.0), rel=1e-10)
    res = em_qr(z, m0, n_iter=300, tol=1e-7)
    assert res.converged
    q_hat, r_hat = float(res.model.Q[0, 0]), float(res.model.R[0, 0])

    # independent answer: the dense likelihood (no Kalman filter) is maximal at the EM estimate.
    # Its score g and expected information I (0.5 tr(C^-1 dC_a C^-1 dC_b)) at (q_hat, r_hat)
    # give the Newton step to its maximum, I^-1 g; it must be a small fraction of the SE.
    i = np.arange(T)
    dC = (np.minimum.outer(i, i).astype(float), np.eye(T))
    Ci = np.linalg.inv(10.0 + q_hat * dC[0] + r_hat * dC[1])
    a = Ci @ z[:, 0]
    g = np.array([0.5 * (a @ d @ a - np.sum(Ci * d)) for d in dC])
    CiD = [Ci @ d for d in dC]
    info = np.array([[0.5 * np.sum(x * y.T) for y in CiD] for x in CiD])
    step = np.linalg.solve(info, g)
    se = qr_standard_errors(z, res.model)
    sq, sr = float(se["Q"][0]), float(se["R"][0])
    assert abs(step[0]) < 0.05 * sq
    assert abs(step[1]) < 0.05 * sr
    assert abs(q_hat - q) < 3.3 * sq
    assert abs(r_hat - r) < 3.3 * sr


def test_bad_measurements(cv):
    z, m0 = cv
    bad = z.copy()
    bad[5, 1] = np.nan
    with pytest.raises(DataError, match="row 5, column 1"):
        em_qr(bad, m0)
    with pytest.raises(ShapeError, match=r"\(T, 2\)"):
        em_qr(z[:, 0], m0)
    with pytest.raises(DataError, match="at least 2"):
        em_qr(z[:1], m0)


def test_scalar_model_agrees_with_pykalman():
    z = _simulate(np.eye(1), np.eye(1), 0.05 * np.eye(1), 0.2 * np.eye(1), [0.0], 150, seed=9)
    m0 = LinearGaussianSSM([[0.9]], [[2.0]], [[0.5]], [[0.5]], [0.0], [[10.0]])
    res = em_qr(z, m0, n_iter=10)
    kf = pykalman.KalmanFilter(
        transition_matrices=m0.F, observation_matrices=m0.H, transition_covariance=m0.Q,
        observation_covariance=m0.R, initial_state_mean=m0.x0, initial_state_covariance=m0.P0,
        em_vars=["transition_covariance", "observation_covariance"],
    ).em(z, n_iter=10)  # fmt: skip
    np.testing.assert_allclose(res.model.Q, kf.transition_covariance, rtol=1e-9)
    np.testing.assert_allclose(res.model.R, kf.observation_covariance, rtol=1e-9)
    assert res.loglik[-1] == pytest.approx(kf.loglikelihood(z), rel=1e-12)
