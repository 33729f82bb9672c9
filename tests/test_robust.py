"""The Student-t (variational Bayes) measurement update of the Gaussian filters.

Oracles, each independent of :func:`roboloc.filters.robust.student_t_weight`:

* the VB iteration written out on the state (the Kalman update with R / lambda, then
  E[(z - H x)(z - H x)^T] from the posterior moments) in numpy, and the fixed point found by
  root bracketing (scipy's brentq) of lambda - g(lambda);
* the limit nu -> inf: the plain EKF / UKF;
* the exact posterior of a scalar state with Student-t noise by numerical integration: the
  VB mean lies between the prior and the Gaussian update and is closer to the exact mean;
* a Monte Carlo NLOS simulation (one anchor with positive, heavy-tailed errors): the robust
  EKF beats the plain EKF by more than 3 standard errors of the paired difference.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate, optimize, stats

from roboloc.core import Gaussian, Measurement, StateSpaceModel, Stream
from roboloc.errors import ConfigError
from roboloc.filters.ekf import ExtendedKalmanFilter
from roboloc.filters.kalman import kf_update
from roboloc.filters.robust import StudentT, student_t_weight
from roboloc.filters.run import run_filter
from roboloc.filters.ukf import UnscentedKalmanFilter
from roboloc.models import ConstantVelocity, UwbRange
from roboloc.models.noise import Gaussian1D

A2 = [(0.0, 0.0), (8.0, 0.0), (8.0, 6.0), (0.0, 6.0)]


def _vb_on_state(m, P, H, R, z, nu, iters):
    """VB of Agamennoni et al. written on the state: q(x) by the Kalman update with R/lambda,
    lambda = (nu + d) / (nu + tr(R^-1 E[(z - Hx)(z - Hx)^T]))."""
    d = z.shape[0]
    lam = 1.0
    for _ in range(iters):
        Re = R / lam
        S = H @ P @ H.T + Re
        K = P @ H.T @ np.linalg.inv(S)
        mp = m + K @ (z - H @ m)
        Pp = (np.eye(m.shape[0]) - K @ H) @ P
        r = z - H @ mp
        E = np.outer(r, r) + H @ Pp @ H.T
        lam = (nu + d) / (nu + np.trace(np.linalg.solve(R, E)))
    return lam


@pytest.mark.parametrize("seed", range(6))
def test_weight_equals_vb_on_the_state_and_the_root(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n, d = 3, 1 + seed % 2
    A = rng.standard_normal((n, n))
    P = A @ A.T + 0.1 * np.eye(n)
    H = rng.standard_normal((d, n))
    B = rng.standard_normal((d, d))
    R = 0.05 * (B @ B.T + 0.5 * np.eye(d))
    m = rng.standard_normal(n)
    z = H @ m + rng.standard_normal(d) * (1.0 + 4.0 * (seed % 3))  # some large innovations
    nu = 2.0 + seed
    y = z - H @ m
    Szz = H @ P @ H.T
    ours = student_t_weight(y, Szz, R, nu, 300)
    assert ours == pytest.approx(_vb_on_state(m, P, H, R, z, nu, 300), rel=1e-10)

    def g(lam: float) -> float:
        Re = R / lam
        S = Szz + Re
        r = Re @ np.linalg.solve(S, y)
        D = np.outer(r, r) + Szz - Szz @ np.linalg.solve(S, Szz)
        return lam - (nu + d) / (nu + np.trace(np.linalg.solve(R, D)))

    root = optimize.brentq(g, 1e-8, (nu + d) / nu + 1e-9, xtol=1e-15, rtol=1e-14)
    assert ours == pytest.approx(root, rel=1e-9)
    # a handful of sweeps is already close (the default of StudentT is 10)
    assert StudentT(nu, 10).weight(y, Szz, R) == pytest.approx(root, rel=2e-2)


def test_weight_of_an_outlier_is_small_and_of_an_inlier_near_one() -> None:
    Szz, R = np.array([[0.01]]), np.array([[0.01]])
    small = student_t_weight(np.array([0.05]), Szz, R, 4.0, 50)
    big = student_t_weight(np.array([2.0]), Szz, R, 4.0, 50)
    assert 0.9 < small <= 5.0 / 4.0
    assert big < 0.05


def test_infinite_dof_is_the_plain_filter_and_large_dof_tends_to_it() -> None:
    sens = {f"uwb/{i}": UwbRange(a, state_dim=4, noise=Gaussian1D(0.1)) for i, a in enumerate(A2)}
    model = StateSpaceModel(ConstantVelocity(2, 0.5), sens)
    stream = _nlos_stream(np.random.default_rng(5), 60, p_nlos=0.3)
    prior = Gaussian(np.array([2.0, 1.0, 0.0, 0.0]), np.diag([0.3, 0.3, 0.2, 0.2]))
    for cls in (ExtendedKalmanFilter, UnscentedKalmanFilter):
        plain = run_filter(cls(), model, prior, stream)
        inf = run_filter(cls(robust={"uwb": StudentT(math.inf)}), model, prior, stream)
        np.testing.assert_array_equal(plain.mean, inf.mean)
        big = run_filter(cls(robust={"uwb": StudentT(1e12, 20)}), model, prior, stream)
        np.testing.assert_allclose(big.mean, plain.mean, atol=1e-6)
        small = run_filter(cls(robust={"uwb": StudentT(3.0)}), model, prior, stream)
        assert np.max(np.abs(small.mean - plain.mean)) > 1e-3


@pytest.mark.parametrize(("nu", "r", "z"), [(3.0, 0.5, 3.0), (2.0, 0.3, 5.0), (3.0, 0.3, 6.0)])
def test_scalar_vb_mean_is_closer_to_the_exact_posterior_mean(
    nu: float, r: float, z: float
) -> None:
    """x ~ N(0, 1), z = x + v, v ~ t_nu(0, r): exact posterior mean by quadrature. (Where the
    prior is broad against r and z is only ~2 sd out, the mean-field fixed point reached from
    lambda = 1 stays with the measurement, like the Gaussian update: docs/robust.md.)"""
    post = lambda x: stats.norm.pdf(x) * stats.t.pdf((z - x) / r, nu) / r  # noqa: E731
    Z = integrate.quad(post, -10, 10, points=[0.0, z], limit=200)[0]
    exact = integrate.quad(lambda x: x * post(x), -10, 10, points=[0.0, z], limit=200)[0] / Z
    g = Gaussian(np.array([0.0]), np.array([[1.0]]))
    gauss, _ = kf_update(g, [[1.0]], [[r * r]], [z])
    lam = student_t_weight(np.array([z]), np.array([[1.0]]), np.array([[r * r]]), nu, 200)
    vb, _ = kf_update(g, [[1.0]], [[r * r / lam]], [z])
    assert 0.0 < vb.mean[0] < gauss.mean[0]
    assert abs(vb.mean[0] - exact) < 0.5 * abs(gauss.mean[0] - exact)


def test_bad_robust_settings_are_config_errors() -> None:
    with pytest.raises(ConfigError, match="robust_dof"):
        StudentT(0.0)
    with pytest.raises(ConfigError, match="robust_iterations"):
        StudentT(3.0, 0)
    with pytest.raises(ConfigError, match="robust"):
        ExtendedKalmanFilter(robust={"uwb": 3.0})


def test_robust_spec_by_full_name_or_kind() -> None:
    f = ExtendedKalmanFilter(robust={"uwb_range": StudentT(3.0), "uwb_range/A2": StudentT(9.0)})
    assert f.robust_for("uwb_range/A2") == StudentT(9.0)
    assert f.robust_for("uwb_range/A1") == StudentT(3.0)
    assert f.robust_for("qr") is None


# --------------------------------------------------------------------------------------------
# Monte Carlo: one NLOS anchor
# --------------------------------------------------------------------------------------------


def _truth(T: int, dt: float) -> np.ndarray:
    k = np.arange(T) * dt
    return np.stack([4.0 + 2.5 * np.cos(0.2 * k), 3.0 + 1.8 * np.sin(0.2 * k)], axis=1)


def _nlos_stream(rng: np.random.Generator, T: int, p_nlos: float, dt: float = 0.1) -> Stream:
    """Ranges to the 4 anchors at 10 Hz, sigma 0.1 m; anchor 1's ranges carry, with
    probability ``p_nlos``, a positive NLOS excess ~ Exponential(mean 0.8 m)."""
    x = _truth(T, dt)
    ms = []
    for k in range(T):
        for i, a in enumerate(A2):
            r = float(np.hypot(*(x[k] - a))) + 0.1 * rng.standard_normal()
            if i == 1 and rng.random() < p_nlos:
                r += rng.exponential(0.8)
            ms.append(Measurement(k * dt, f"uwb/{i}", [r]))
    return Stream(ms)


def test_robust_ekf_beats_plain_ekf_under_nlos_beyond_monte_carlo_error() -> None:
    sens = {f"uwb/{i}": UwbRange(a, state_dim=4, noise=Gaussian1D(0.1)) for i, a in enumerate(A2)}
    model = StateSpaceModel(ConstantVelocity(2, 0.5), sens)
    T = 300
    truth = _truth(T, 0.1)
    diffs = []
    for seed in range(16):
        stream = _nlos_stream(np.random.default_rng(1000 + seed), T, p_nlos=0.3)
        prior = Gaussian(np.array([*truth[0], 0.0, 0.0]), np.diag([0.1, 0.1, 0.3, 0.3]))
        err = {}
        for key, filt in {
            "plain": ExtendedKalmanFilter(),
            "robust": ExtendedKalmanFilter(robust={"uwb": StudentT(3.0)}),
        }.items():
            res = run_filter(filt, model, prior, stream)
            err[key] = float(np.sqrt(np.mean(np.sum((res.mean[:, :2] - truth) ** 2, axis=1))))
        diffs.append(err["plain"] - err["robust"])
    d = np.asarray(diffs)
    se = d.std(ddof=1) / math.sqrt(d.size)
    assert d.mean() > 3.0 * se, (d.mean(), se)
    assert d.mean() > 0.02  # and by a margin that matters (m)
