"""The paper's scalar Kalman filter (eq. 7-8, 18, 20-27) against a hand recursion, FilterPy,
the closed-form steady state and Monte Carlo mean-square errors."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from scipy.stats import chi2

from roboloc.errors import DataError, ModelError, ShapeError
from roboloc.filters.scalar import ScalarKalman


def _hand(phi, Q, R, drive, x0, P0, z):
    """Independent transcription of eq. 23, 18, 24, 25, 27."""
    xp, P = x0, P0
    rows = []
    for zt in z:
        if np.isnan(zt):
            K, xh, C = 0.0, xp, P
        else:
            K = P / (P + R)
            xh = xp + K * (zt - xp)
            C = (1 - K) ** 2 * P + K**2 * R  # eq. 22 (equals eq. 24 at the optimal K)
        rows.append((xp, P, K, xh, C))
        xp = phi * xh + drive
        P = phi**2 * C + Q
    return np.array(rows).T


@pytest.mark.parametrize(
    ("phi", "Q", "R", "drive"),
    [(1.0, 0.01, 0.25, 1.5), (0.8, 0.3, 0.1, 0.0), (1.2, 0.0, 1.0, -0.2)],
)
def test_recursion_matches_hand_computation(phi, Q, R, drive) -> None:
    rng = np.random.default_rng(3)
    z = rng.normal(size=30).cumsum()
    z[[4, 11]] = np.nan
    kf = ScalarKalman(phi=phi, Q=Q, R=R, drive=drive)
    h = kf.run(0.3, 2.0, z)
    xp, P, K, xh, C = _hand(phi, Q, R, drive, 0.3, 2.0, z)
    np.testing.assert_allclose(h.x_p, xp, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(h.P, P, rtol=1e-13)
    np.testing.assert_allclose(h.K, K, rtol=1e-13)
    np.testing.assert_allclose(h.x_hat, xh, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(h.C, C, rtol=1e-12)
    np.testing.assert_allclose(h.x_p_next[:-1], h.x_p[1:], rtol=1e-15)
    np.testing.assert_allclose(h.P_next[:-1], h.P[1:], rtol=1e-15)
    assert h.n_missing == 2
    assert h.K[4] == 0.0 and h.C[4] == h.P[4]


def test_agrees_with_filterpy() -> None:
    phi, Q, R, drive = 0.95, 0.04, 0.2, 0.3
    rng = np.random.default_rng(11)
    z = rng.normal(size=60) + np.linspace(0, 10, 60)
    z[[7, 8, 30]] = np.nan
    h = ScalarKalman(phi, Q, R, drive).run(1.0, 3.0, z)
    fp = KalmanFilter(dim_x=1, dim_z=1)
    fp.x = np.array([[1.0]])
    fp.P = np.array([[3.0]])
    fp.F = np.array([[phi]])
    fp.B = np.array([[1.0]])
    fp.H = np.array([[1.0]])
    fp.Q = np.array([[Q]])
    fp.R = np.array([[R]])
    for t, zt in enumerate(z):
        assert fp.x[0, 0] == pytest.approx(h.x_p[t], abs=1e-12)
        assert fp.P[0, 0] == pytest.approx(h.P[t], abs=1e-12)
        fp.update(None if np.isnan(zt) else np.array([[zt]]))
        assert fp.x[0, 0] == pytest.approx(h.x_hat[t], abs=1e-12)
        assert fp.P[0, 0] == pytest.approx(h.C[t], abs=1e-12)
        if not np.isnan(zt):
            assert fp.K[0, 0] == pytest.approx(h.K[t], abs=1e-12)
        fp.predict(u=np.array([[drive]]))
        assert fp.x[0, 0] == pytest.approx(h.x_p_next[t], abs=1e-12)
        assert fp.P[0, 0] == pytest.approx(h.P_next[t], abs=1e-12)


@pytest.mark.parametrize(
    ("phi", "Q", "R"),
    [(1.0, 0.01, 0.25), (0.5, 1.0, 2.0), (1.5, 0.1, 0.3), (1.3, 0.0, 0.5), (0.9, 0.0, 1.0)],
)
def test_converges_to_closed_form_steady_state(phi, Q, R) -> None:
    kf = ScalarKalman(phi, Q, R)
    ss = kf.steady_state()
    h = kf.run(0.0, 5.0, np.zeros(3000))
    assert h.P[-1] == pytest.approx(ss.P, rel=1e-6, abs=1e-4 if Q == 0 and phi < 1 else 1e-12)
    assert h.K[-1] == pytest.approx(ss.K, rel=1e-6, abs=1e-4 if Q == 0 and phi < 1 else 1e-12)
    assert h.C[-1] == pytest.approx(ss.C, rel=1e-6, abs=1e-4 if Q == 0 and phi < 1 else 1e-12)
    # The fixed point satisfies eq. 23, 24, 27 with P(t+1) = P(t).
    assert phi**2 * ss.C + Q == pytest.approx(ss.P, rel=1e-12, abs=1e-15)


def test_simulation_error_split_and_eq26_identity() -> None:
    kf = ScalarKalman(phi=1.0, Q=0.02, R=0.3, drive=1.5)
    sim = kf.simulate(0.0, 50, np.random.default_rng(5), P0=0.1)
    h = sim.history
    np.testing.assert_allclose(sim.x_m - sim.x, sim.e_m, atol=1e-13)
    np.testing.assert_allclose(sim.x[1:] - (sim.x[:-1] + 1.5), sim.e_r, atol=1e-12)
    np.testing.assert_allclose(sim.e_p, sim.x - h.x_p, atol=1e-15)
    np.testing.assert_allclose(sim.e, sim.x - h.x_hat, atol=1e-15)
    # eq. 26: e_p(t+1) = Phi e(t) + e_r(t)
    np.testing.assert_allclose(sim.e_p[1:], kf.phi * sim.e[:-1] + sim.e_r, atol=1e-12)
    # Same seed, same bytes.
    sim2 = kf.simulate(0.0, 50, np.random.default_rng(5), P0=0.1)
    assert np.array_equal(sim.x_m, sim2.x_m)


def test_C_matches_monte_carlo_mean_square_error() -> None:
    """eq. 20 / 22: C(t) = E[e^2(t)] and P(t) = E[e_p^2(t)], checked with chi-square bounds."""
    kf = ScalarKalman(phi=0.9, Q=0.05, R=0.4, drive=0.2)
    M, T = 3000, 15
    rng = np.random.default_rng(123)
    e = np.empty((M, T))
    e_p = np.empty((M, T))
    for i in range(M):
        sim = kf.simulate(1.0, T, rng, P0=2.0)
        e[i] = sim.e
        e_p[i] = sim.e_p
    C = sim.history.C
    P = sim.history.P
    alpha = 1e-3 / (2 * T)  # Bonferroni over the time steps, two-sided
    lo, hi = chi2.ppf(alpha, M), chi2.ppf(1 - alpha, M)
    stat_e = np.sum(e**2, axis=0) / C  # ~ chi2(M): e(t) ~ N(0, C(t)) exactly
    stat_p = np.sum(e_p**2, axis=0) / P
    assert np.all((lo < stat_e) & (stat_e < hi)), stat_e / M
    assert np.all((lo < stat_p) & (stat_p < hi)), stat_p / M
    # The filter reduces the error below the measurement error (Sec. III).
    assert np.all(C < kf.R)


def test_model_conversion_matches_parameters() -> None:
    kf = ScalarKalman(phi=0.7, Q=0.1, R=0.2, drive=0.5)
    mot = kf.motion_model()
    sen = kf.sensor_model()
    x = np.array([[1.0], [2.0]])
    np.testing.assert_allclose(mot.f(x, np.array([0.5]), 1.0), 0.7 * x + 0.5)
    np.testing.assert_allclose(mot.Q(x[0], None, 1.0), [[0.1]])
    np.testing.assert_allclose(sen.R(), [[0.2]])


def test_bad_inputs() -> None:
    with pytest.raises(ModelError, match="R"):
        ScalarKalman(1.0, 0.1, 0.0)
    with pytest.raises(ModelError, match="Q"):
        ScalarKalman(1.0, -0.1, 1.0)
    with pytest.raises(ModelError, match="phi"):
        ScalarKalman(np.nan, 0.1, 1.0)
    kf = ScalarKalman(1.0, 0.1, 1.0)
    with pytest.raises(ModelError, match="P0"):
        kf.run(0.0, -1.0, [1.0])
    with pytest.raises(DataError, match="x_m"):
        kf.run(0.0, 1.0, [1.0, np.inf])
    with pytest.raises(ShapeError, match="x_m"):
        kf.run(0.0, 1.0, np.zeros((3, 2)))
    with pytest.raises(ModelError, match="n"):
        kf.simulate(0.0, 0, np.random.default_rng(0))
