"""Grid (histogram) Bayes filter, eq. 38-39, against Kalman filters (FilterPy, the scalar
filter), brute-force Bayes' rule on the same cells, and numerical integration.

Tolerances: cells are point masses at their centres, so a Gaussian resolved by the grid
(standard deviation of h = 10 or more cells) has grid moments equal to the continuous ones up
to the midpoint-rule (Poisson summation) error ~ exp(-2 pi^2 sigma^2 / h^2), negligible, plus
the mass truncated at the grid edges (>= 6 sigma away). We therefore demand agreement far below
the resolution: |mean error| < 1e-3 h and |variance error| < 1e-3 h^2.
"""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from scipy import integrate
from scipy.special import logsumexp
from scipy.stats import chi2, multivariate_normal, norm

from roboloc.core.belief import Gaussian
from roboloc.core.model import StateSpaceModel
from roboloc.core.stream import Stream
from roboloc.errors import ConfigError, DataError, ModelError, ShapeError
from roboloc.filters.grid import Grid, GridBelief, GridFilter
from roboloc.filters.run import run_filter
from roboloc.filters.scalar import ScalarKalman
from roboloc.models.base import FunctionMotion, FunctionSensor, LinearMotion, LinearSensor


def _run_scalar_grid(filt, kf: ScalarKalman, x0, P0, z):
    motion, sensor = kf.motion_model(), kf.sensor_model()
    u = np.array([kf.drive])
    b = filt.initialize(Gaussian([x0], [[P0]]), None)
    means, vars_ = [], []
    for t, zt in enumerate(z):
        if t > 0:
            b, _ = filt.predict(b, motion, u, 1.0, None)
        b, _ = filt.update(b, sensor, np.array([zt]), None)
        m, c = filt.summary(b)
        means.append(m[0])
        vars_.append(c[0, 0])
    return np.array(means), np.array(vars_)


@pytest.mark.parametrize(
    ("mode", "phi", "drive"), [("dense", 0.9, 0.3), ("convolution", 1.0, 0.37), ("auto", 1.0, 0.37)]
)
def test_1d_matches_scalar_kalman(mode: str, phi: float, drive: float) -> None:
    h = 0.02
    grid = Grid.regular(-8.0, 12.0, h) if mode == "dense" else Grid.regular(-6.0, 10.0, h)
    filt = GridFilter(grid, mode=mode, max_dense_cells=1200)
    kf = ScalarKalman(phi=phi, Q=0.09, R=0.25, drive=drive)
    z = np.array([0.2, 0.9, 0.7, 1.6, 1.9, 2.4, 2.5])
    m, v = _run_scalar_grid(filt, kf, 0.5, 1.0, z)
    ref = kf.run(0.5, 1.0, z)
    np.testing.assert_allclose(m, ref.x_hat, atol=1e-3 * h)
    np.testing.assert_allclose(v, ref.C, atol=1e-3 * h**2)
    expected = "dense" if mode == "dense" else "convolution"
    assert filt.transition_mode(kf.motion_model(), np.array([drive]), 1.0) == expected


def test_convolution_equals_dense_on_small_grid() -> None:
    grid = Grid.regular(-3.0, 3.0, 0.01)
    motion = LinearMotion([[1.0]], [[0.04]], [[1.0]])
    b = GridFilter(grid).initialize(Gaussian([-0.4], [[0.2]]), None)
    u = np.array([0.123])
    pc, _ = GridFilter(grid, mode="convolution").predict(b, motion, u, 1.0, None)
    pd, _ = GridFilter(grid, mode="dense", max_dense_cells=600).predict(b, motion, u, 1.0, None)
    np.testing.assert_allclose(pc.p, pd.p, atol=1e-9 * pc.p.max())


def test_under_resolved_noise_keeps_the_mean() -> None:
    """Process noise far below a cell: the fractional shift is interpolated, the mean exact."""
    grid = Grid.regular(0.0, 10.0, 0.1)
    b = GridFilter(grid).initialize(Gaussian([4.0], [[0.25]]), None)
    motion = LinearMotion([[1.0]], [[1e-6]], [[1.0]])
    pred, _ = GridFilter(grid).predict(b, motion, np.array([0.537]), 1.0, None)
    assert pred.mean[0] == pytest.approx(b.mean[0] + 0.537, abs=1e-12)
    assert pred.mass_lost < 1e-12


def _kf2(m0, P0, F, Q, H, R):
    kf = KalmanFilter(dim_x=2, dim_z=2)
    kf.x = np.asarray(m0, float).reshape(2, 1)
    kf.P = np.asarray(P0, float)
    kf.F = F
    kf.Q = Q
    kf.H = H
    kf.R = R
    kf.B = np.eye(2)
    return kf


def test_2d_room_grid_matches_kalman_with_correlated_Q() -> None:
    """The paper's lab (8.692 m x 5.866 m) at 5 cm, ~20,000 cells, convolution mode."""
    h = 0.05
    grid = Grid.regular([0.0, 0.0], [8.692, 5.866], h)
    assert grid.shape == (174, 118)
    Q = np.array([[0.04, 0.015], [0.015, 0.03]])
    R = np.diag([0.04, 0.09])
    motion = LinearMotion(np.eye(2), Q, np.eye(2))
    sensor = LinearSensor(np.eye(2), R)
    m0 = np.array([4.0, 3.0])
    P0 = np.array([[0.3, 0.1], [0.1, 0.2]])
    filt = GridFilter(grid)
    b = filt.initialize(Gaussian(m0, P0), None)
    kf = _kf2(m0, P0, np.eye(2), Q, np.eye(2), R)
    rng = np.random.default_rng(4)
    u = np.array([0.13, -0.07])
    for t in range(5):
        if t > 0:
            b, _ = filt.predict(b, motion, u, 1.0, None)
            kf.predict(u=u.reshape(2, 1))
            assert b.mass_lost < 1e-9
        z = kf.x[:, 0] + rng.normal(0, 0.3, 2)
        b, info = filt.update(b, sensor, z, None)
        kf.update(z.reshape(2, 1))
        np.testing.assert_allclose(info.innovation, kf.y[:, 0], atol=1e-3 * h)
        np.testing.assert_allclose(info.S, kf.S, atol=1e-3 * h**2)
        assert info.nis == pytest.approx(
            float(kf.y[:, 0] @ np.linalg.solve(kf.S, kf.y[:, 0])), rel=1e-3
        )
        assert info.loglik == pytest.approx(kf.log_likelihood, abs=1e-3)
        mean, cov = filt.summary(b)
        np.testing.assert_allclose(mean, kf.x[:, 0], atol=1e-3 * h)
        np.testing.assert_allclose(cov, kf.P, atol=1e-3 * h**2)


def test_run_filter_with_grid_matches_kalman() -> None:
    h = 0.05
    grid = Grid.regular([-4.0, -4.0], [4.0, 4.0], h)
    Q = np.array([[0.02, -0.008], [-0.008, 0.03]])
    R = np.diag([0.05, 0.05])
    model = StateSpaceModel(LinearMotion(np.eye(2), Q), {"pos": LinearSensor(np.eye(2), R)})
    rng = np.random.default_rng(9)
    t = np.arange(6.0)
    z = np.cumsum(rng.normal(0, 0.2, (6, 2)), axis=0)
    stream = Stream.merge({"pos": (t, z)})
    prior = Gaussian([0.0, 0.0], np.diag([0.4, 0.4]))
    res = run_filter(GridFilter(grid), model, prior, stream)
    kf = _kf2(prior.mean, prior.cov, np.eye(2), Q, np.eye(2), R)
    for k in range(6):
        if k > 0:
            kf.predict()
        kf.update(z[k].reshape(2, 1))
        np.testing.assert_allclose(res.mean[k], kf.x[:, 0], atol=1e-3 * h)
        np.testing.assert_allclose(res.cov[k], kf.P, atol=1e-3 * h**2)


def _range_sensor(anchor, sigma, d):
    a = np.asarray(anchor, float)
    return FunctionSensor(
        lambda x: np.linalg.norm(x[..., :d] - a, axis=-1, keepdims=True), 1, [[sigma**2]]
    )


def test_1d_range_posterior_is_bimodal_and_equals_bayes_rule() -> None:
    h = 0.01
    grid = Grid.regular(-10.0, 10.0, h)
    filt = GridFilter(grid)
    prior = Gaussian([0.0], [[4.0]])
    a, sigma, z = 0.5, 0.1, 1.5
    b0 = filt.initialize(prior, None)
    post, info = filt.update(b0, _range_sensor([a], sigma, 1), np.array([z]), None)
    x = grid.axes[0]
    brute = norm.pdf(x, 0.0, 2.0) * norm.pdf(z, np.abs(x - a), sigma)
    brute /= brute.sum()
    np.testing.assert_allclose(post.p, brute, rtol=1e-9, atol=1e-15)
    # Two modes, at a - z = -1.0 and a + z = 2.0.
    p = post.p
    peaks = np.flatnonzero((p[1:-1] > p[:-2]) & (p[1:-1] >= p[2:]) & (p[1:-1] > 0.01 * p.max())) + 1
    np.testing.assert_allclose(np.sort(x[peaks]), [-1.0, 2.0], atol=2 * h)
    # log p(z | D) = log of the integral of the likelihood times the prior (eq. 39 normaliser).
    ev, _ = integrate.quad(
        lambda s: norm.pdf(z, abs(s - a), sigma) * norm.pdf(s, 0, 2),
        -10,
        10,
        points=[-1.0, 2.0],
        limit=200,
    )
    assert info.loglik == pytest.approx(np.log(ev), abs=1e-6)


def test_2d_range_posterior_bimodal_brute_force() -> None:
    grid = Grid.regular([-4.0, -3.0], [4.0, 3.0], 0.05)
    filt = GridFilter(grid)
    prior = Gaussian([0.0, 0.0], np.diag([4.0, 0.04]))
    sensor = _range_sensor([0.0, 0.0], 0.1, 2)
    z = np.array([2.0])
    b0 = filt.initialize(prior, None)
    post, info = filt.update(b0, sensor, z, None)
    c = grid.centres
    lp = multivariate_normal(prior.mean, prior.cov).logpdf(c)
    lp = lp - logsumexp(lp)
    ll = norm.logpdf(z[0], np.hypot(c[:, 0], c[:, 1]), 0.1)
    brute = lp + ll
    assert info.loglik == pytest.approx(logsumexp(brute), abs=1e-9)
    brute = np.exp(brute - logsumexp(brute))
    np.testing.assert_allclose(post.p.ravel(), brute, rtol=1e-8, atol=1e-14)
    # Two symmetric blobs at (+-2, 0): half the mass each, mean near 0, MAP at a blob.
    right = post.p.ravel()[c[:, 0] > 0].sum()
    assert right == pytest.approx(0.5, abs=1e-9)
    assert abs(post.mean[0]) < 1e-9
    assert abs(abs(post.map_estimate()[0]) - 2.0) < 0.1
    np.testing.assert_allclose(post.cov, np.cov(c.T, aweights=brute, bias=True), atol=1e-10)


def test_mass_leaving_the_grid_is_lost_and_renormalised() -> None:
    grid = Grid.regular(0.0, 10.0, 0.02)
    filt = GridFilter(grid)
    b = filt.initialize(Gaussian([9.0], [[0.09]]), None)
    motion = LinearMotion([[1.0]], [[0.01]], [[1.0]])
    pred, _ = filt.predict(b, motion, np.array([0.8]), 1.0, None)
    inside = norm.cdf(10.0, 9.0, 0.3)
    lost, _ = integrate.quad(
        lambda s: norm.pdf(s, 9.0, 0.3) / inside * norm.sf(10.0, s + 0.8, 0.1), 5.0, 10.0
    )
    assert pred.mass_lost == pytest.approx(lost, abs=2e-3)
    assert pred.p.sum() == pytest.approx(1.0, abs=1e-12)
    assert 0.2 < pred.mass_lost < 0.35


def test_gate_rejects_outlier() -> None:
    grid = Grid.regular([-3.0, -3.0], [3.0, 3.0], 0.05)
    filt = GridFilter(grid)
    b = filt.initialize(Gaussian([0.0, 0.0], np.eye(2) * 0.1), None)
    sensor = LinearSensor(np.eye(2), np.eye(2) * 0.01)
    post, info = filt.update(b, sensor, np.array([2.5, 2.5]), None, gate=chi2.ppf(0.99, 2))
    assert not info.accepted
    assert post is b
    post, info = filt.update(b, sensor, np.array([0.1, 0.0]), None, gate=chi2.ppf(0.99, 2))
    assert info.accepted


def test_dense_mode_nonlinear_motion_matches_brute_force() -> None:
    """Dense transition with a nonlinear motion vs a direct sum of eq. 38 over the cells."""
    grid = Grid.regular(-3.0, 3.0, 0.05)
    motion = FunctionMotion(lambda x, u, dt: x + 0.3 * np.sin(x), 1, [[0.04]])
    filt = GridFilter(grid)
    b = filt.initialize(Gaussian([0.5], [[0.3]]), None)
    pred, _ = filt.predict(b, motion, None, 1.0, None)
    x = grid.axes[0]
    T = norm.pdf(x[:, None], x[None, :] + 0.3 * np.sin(x[None, :]), 0.2) * 0.05
    brute = T @ b.p
    np.testing.assert_allclose(pred.p, brute / brute.sum(), rtol=1e-9, atol=1e-15)
    assert pred.mass_lost == pytest.approx(1.0 - brute.sum(), abs=1e-12)


def test_grid_geometry() -> None:
    g = Grid.regular([0.0, -1.0], [1.0, 1.0], [0.25, 0.5])
    assert g.shape == (4, 4)
    assert g.cell_volume == pytest.approx(0.125)
    np.testing.assert_allclose(g.axes[0], [0.125, 0.375, 0.625, 0.875])
    assert g.centres.shape == (16, 2)
    np.testing.assert_allclose(g.centres[1], [0.125, -0.25])
    g3 = Grid.regular([0, 0, 0], [1, 1, 1], 0.5)
    assert g3.n_cells == 8


def test_bad_inputs_name_the_argument() -> None:
    with pytest.raises(ConfigError, match="resolution"):
        Grid.regular(0.0, 1.0, 0.0)
    with pytest.raises(ConfigError, match="resolution"):
        Grid.regular([0.0, 0.0], [1.0, 1.0], [0.1, -0.1])
    with pytest.raises(ConfigError, match="lo, hi"):
        Grid.regular([0.0, 2.0], [1.0, 2.0], 0.1)
    with pytest.raises(ShapeError, match="lo"):
        Grid.regular(np.zeros(4), np.ones(4), 0.5)
    big = Grid.regular([0.0, 0.0], [5.0, 5.0], 0.05)
    walk = LinearMotion(np.eye(2), np.eye(2) * 0.01)
    nonlin = FunctionMotion(lambda x, u, dt: x, 2, np.eye(2) * 0.01)
    b = GridFilter(big).initialize(Gaussian([2.5, 2.5], np.eye(2)), None)
    with pytest.raises(ConfigError, match="convolution"):
        GridFilter(big).predict(b, nonlin, None, 1.0, None)
    with pytest.raises(ConfigError, match="max_dense_cells"):
        GridFilter(big, mode="dense").predict(b, walk, None, 1.0, None)
    with pytest.raises(ModelError, match="motion"):
        GridFilter(big, mode="convolution").predict(
            b, LinearMotion(np.eye(2) * 0.9, np.eye(2) * 0.01), None, 1.0, None
        )
    g1 = Grid.regular(0.0, 1.0, 0.01)
    b1 = GridFilter(g1).initialize(Gaussian([0.5], [[0.1]]), None)
    with pytest.raises(ModelError, match="motion"):
        GridFilter(g1).predict(b1, walk, None, 1.0, None)
    with pytest.raises(ModelError, match="sensor"):
        GridFilter(big).update(b, LinearSensor(np.ones((1, 3)), [[1.0]]), np.array([1.0]), None)
    with pytest.raises(ModelError, match="prior"):
        GridFilter(big).initialize(Gaussian([0.0], [[1.0]]), None)
    with pytest.raises(DataError, match="prior"):
        GridFilter(big).initialize(Gaussian([20.0, 20.0], np.eye(2) * 0.1), None)
    with pytest.raises(ShapeError, match="log_p"):
        GridBelief(big, np.zeros((3, 3)))
    with pytest.raises(ConfigError, match="mode"):
        GridFilter(big, mode="fft")
    with pytest.raises(ConfigError, match="prior"):
        GridFilter(big).initialize(GridBelief(g1, np.zeros(g1.shape)), None)
