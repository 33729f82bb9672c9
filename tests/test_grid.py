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
from roboloc.filters.grid import Grid, GridBelief, GridFilter, cell_covariance_floor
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
    filt = GridFilter(grid, mode=mode, max_dense_cells=1200, range_bias=None)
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
    b = GridFilter(grid, range_bias=None).initialize(Gaussian([-0.4], [[0.2]]), None)
    u = np.array([0.123])
    pc, _ = GridFilter(grid, mode="convolution").predict(b, motion, u, 1.0, None)
    pd, _ = GridFilter(grid, mode="dense", max_dense_cells=600).predict(b, motion, u, 1.0, None)
    np.testing.assert_allclose(pc.p, pd.p, atol=1e-9 * pc.p.max())


def test_under_resolved_noise_keeps_the_mean() -> None:
    """Process noise far below a cell: the fractional shift is interpolated, the mean exact."""
    grid = Grid.regular(0.0, 10.0, 0.1)
    b = GridFilter(grid, range_bias=None).initialize(Gaussian([4.0], [[0.25]]), None)
    motion = LinearMotion([[1.0]], [[1e-6]], [[1.0]])
    pred, _ = GridFilter(grid, range_bias=None).predict(b, motion, np.array([0.537]), 1.0, None)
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
    filt = GridFilter(grid, range_bias=None)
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
    res = run_filter(GridFilter(grid, range_bias=None), model, prior, stream)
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
    filt = GridFilter(grid, range_bias=None)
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
    filt = GridFilter(grid, range_bias=None)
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
    filt = GridFilter(grid, range_bias=None)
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
    filt = GridFilter(grid, range_bias=None)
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
    filt = GridFilter(grid, range_bias=None)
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


# ---------------------------------------------------------------------------------------------
# The support-box implementation against a whole-grid implementation of eq. 38-39
# ---------------------------------------------------------------------------------------------


def _whole_grid_predict(grid, p, disp, Q, truncate=6.0):
    """Eq. 38 on every cell: the d-D kernel of N(disp, Q) (sub-cell shift, bilinear for an
    unresolved Q), whole-grid scipy convolution, clipping and the FFT round-off floor."""
    from scipy import signal

    res = np.asarray(grid.resolution)
    dc, Qc = disp / res, Q / np.outer(res, res)
    nd = dc.shape[0]
    sig = np.sqrt(np.diag(Qc))
    resolved = np.linalg.eigvalsh(Qc)[0] >= 0.25
    half = np.ceil(truncate * sig).astype(int) + 1
    if resolved:
        centre, lo, hi, Qi = dc, np.floor(dc - half).astype(int), np.ceil(dc + half).astype(int), Qc
    else:
        base = np.floor(dc)
        centre, lo, hi, Qi = np.zeros(nd), -half, half, Qc + 1e-12 * np.eye(nd)
    mesh = np.meshgrid(*[np.arange(a, b + 1.0) for a, b in zip(lo, hi, strict=True)], indexing="ij")
    off = np.stack(mesh, axis=-1) - centre
    K = np.exp(-0.5 * np.einsum("...i,ij,...j->...", off, np.linalg.inv(Qi), off))
    K /= K.sum()
    if not resolved:
        f = dc - base
        tent = np.ones((2,) * nd)
        for a in range(nd):
            tent = tent * np.array([1 - f[a], f[a]]).reshape(
                [2 if b == a else 1 for b in range(nd)]
            )
        K = signal.convolve(K, tent, method="direct")
        lo = lo + base.astype(int)
    method = signal.choose_conv_method(p, K, mode="full")
    full = signal.convolve(p, K, mode="full", method=method)
    out = np.zeros(grid.shape)
    src, dst = [], []
    for a, n in enumerate(grid.shape):
        j0, j1 = max(0, lo[a]), min(n, lo[a] + full.shape[a])
        src.append(slice(j0 - lo[a], j1 - lo[a]))
        dst.append(slice(j0, j1))
    out[tuple(dst)] = full[tuple(src)]
    out = np.maximum(out, 0.0)
    if method == "fft":
        out[out < 1e-13 * out.max()] = 0.0
    return out


def _whole_grid_update(grid, lp, sensor, z):
    """Eq. 39 on every cell with scipy's logsumexp; returns (log posterior, zhat, S, loglik)."""
    c = grid.centres
    ll = sensor.logpdf(z, c)
    hx = sensor.h(c).reshape(c.shape[0], -1)
    w = np.exp(lp.ravel())
    zhat = w @ hx
    S = ((hx - zhat) * w[:, None]).T @ (hx - zhat) + sensor.R(None)
    joint = lp.ravel() + ll
    L = logsumexp(joint)
    return (joint - L).reshape(grid.shape), zhat, S, L


def _moments_whole(grid, lp):
    w = np.exp(lp.ravel())
    m = w @ grid.centres
    d = grid.centres - m
    return m, (d * w[:, None]).T @ d


def _compare_runs(grid, sensors, prior, epochs):
    """GridFilter vs the whole-grid recursion; max |mean error| in cells and worst loglik."""
    filt = GridFilter(grid, range_bias=None)
    b = filt.initialize(prior, None)
    lp = b.log_p.copy()
    h = min(grid.resolution)
    worst_m = worst_c = worst_l = 0.0
    for k, (motion, u, dt, ups) in enumerate(epochs):
        if k > 0:
            b, _ = filt.predict(b, motion, u, dt, None)
            disp = motion.f(np.zeros(grid.ndim), u, dt)
            p = _whole_grid_predict(grid, np.exp(lp), disp, motion.Q(None, u, dt), filt.truncate)
            with np.errstate(divide="ignore"):
                lp = np.log(p) - np.log(p.sum())
            assert b.mass_lost == pytest.approx(max(0.0, 1 - p.sum()), abs=1e-12)
        for name, z in ups:
            b, info = filt.update(b, sensors[name], z, None)
            lp, zhat, S, L = _whole_grid_update(grid, lp, sensors[name], z)
            np.testing.assert_allclose(info.innovation, z - zhat, rtol=0, atol=1e-10)
            np.testing.assert_allclose(info.S, S, rtol=1e-9, atol=1e-12)
            worst_l = max(worst_l, abs(info.loglik - L))
        m, C = filt.summary(b)
        mr, Cr = _moments_whole(grid, lp)
        worst_m = max(worst_m, float(np.max(np.abs(m - mr))) / h)
        worst_c = max(worst_c, float(np.max(np.abs(C - Cr))) / h**2)
        # the support box holds all the mass: cells outside it are exactly impossible
        inside = np.zeros(grid.shape, dtype=bool)
        inside[b.support] = True
        assert np.all(np.exp(lp[~inside]) == 0.0)
        # probabilities equal to the whole-grid FFT's round-off (1e-16 of the peak)
        np.testing.assert_allclose(b.p, np.exp(lp), rtol=0, atol=1e-13 * np.exp(lp.max()))
        big = lp > lp.max() - 10.0
        np.testing.assert_allclose(b.log_p[big], lp[big], rtol=0, atol=1e-9)
    return worst_m, worst_c, worst_l


def test_3d_box_filter_equals_whole_grid_recursion() -> None:
    """3-D random walk with UWB ranges, barometer and a position fix on a 40x30x20 grid (the
    FFT path of the whole-grid convolution, so its 1e-13 floor bounds the support)."""
    from roboloc.models.motion import RandomWalk
    from roboloc.models.noise import StudentT
    from roboloc.models.sensors import Barometer, PositionFix, UwbRange

    grid = Grid.regular([0.0, 0.0, 0.0], [4.0, 3.0, 2.0], 0.1)
    anchors = {"a0": (0, 0, 2.5), "a1": (4, 0, 1.0), "a2": (4, 3, 2.5), "a3": (0, 3, 1.0)}
    sensors = {k: UwbRange(a, dims=3) for k, a in anchors.items()}
    sensors["t"] = UwbRange((2.0, -1.0, 1.0), dims=3, noise=StudentT(0.1, 4.0))
    sensors["baro"] = Barometer(state_dim=3, z_index=2)
    sensors["fix"] = PositionFix(dims=3, sigma=0.15)
    rng = np.random.default_rng(3)
    x = np.array([1.5, 1.2, 0.8])
    walk = RandomWalk(dims=3, sigma_rate=0.3)
    epochs = []
    for k in range(12):
        x = x + np.array([0.08, 0.05, 0.02]) + rng.normal(0, 0.02, 3)
        ups = [(n, s.sample(x, rng)) for n, s in sensors.items() if n != "fix" or k % 5 == 0]
        epochs.append((walk, None, 0.1 + 0.01 * (k % 3), ups))
    prior = Gaussian([1.4, 1.3, 0.9], np.diag([0.3, 0.3, 0.2]))
    wm, wc, wl = _compare_runs(grid, sensors, prior, epochs)
    assert wm < 1e-9 and wc < 1e-9 and wl < 1e-9


def test_2d_box_filter_equals_whole_grid_shift_unresolved_and_full_covariance() -> None:
    """Velocity controls (sub-cell shifts), an unresolved kernel (sigma < 1/2 cell, bilinear)
    and a correlated Q (the d-D kernel, not a product of 1-D ones)."""
    from roboloc.models.motion import RandomWalk
    from roboloc.models.sensors import UwbRange

    grid = Grid.regular([-2.0, -1.5], [2.0, 1.5], 0.05)
    sensors = {"r0": UwbRange((-2.0, 0.0)), "r1": UwbRange((2.0, 1.0)), "r2": UwbRange((0.0, -2.0))}
    rng = np.random.default_rng(11)
    fine = RandomWalk(dims=2, sigma_rate=0.05)  # sigma = 0.016 m = 0.3 cell at dt = 0.1
    corr = LinearMotion(np.eye(2), np.array([[0.004, 0.002], [0.002, 0.003]]), np.eye(2))
    x = np.array([-0.5, 0.2])
    epochs = []
    for k in range(10):
        u = np.array([0.37, -0.21])
        x = x + 0.1 * u
        ups = [(n, s.sample(x, rng)) for n, s in sensors.items()]
        motion = corr if k % 2 else fine
        uu = 0.1 * u if motion is corr else u  # LinearMotion: B u with B = I
        epochs.append((motion, uu, 0.1, ups))
    prior = Gaussian([-0.4, 0.1], np.diag([0.2, 0.2]))
    wm, wc, wl = _compare_runs(grid, sensors, prior, epochs)
    assert wm < 1e-9 and wc < 1e-9 and wl < 1e-9


def test_grid_over_the_memory_limit_is_refused_with_the_estimate() -> None:
    lab = Grid.regular([-1.0, -1.0], [9.692, 6.866], 1e-4)  # the paper's lab at 0.1 mm
    with pytest.raises(ConfigError) as exc:
        GridFilter(lab)
    msg = str(exc.value)
    assert f"{lab.n_cells:,} cells" in msg and "x 128 bytes" in msg and "GiB" in msg
    assert "max_bytes" in msg
    small = Grid.regular([0.0, 0.0, 0.0], [1.0, 1.0, 1.0], 0.1)
    GridFilter(small, max_bytes=small.n_cells * 8 * 20)
    with pytest.raises(ConfigError, match="1,000 cells"):
        GridFilter(small, max_bytes=small.n_cells * 8 * 20 - 1)
    with pytest.raises(ConfigError, match="max_bytes"):
        GridFilter(small, max_bytes=0.0)


def test_belief_from_the_box_materialises_the_full_grid() -> None:
    grid = Grid.regular([0.0, 0.0], [3.0, 2.0], 0.05)
    filt = GridFilter(grid, range_bias=None)
    b = filt.initialize(Gaussian([1.0, 1.0], np.eye(2) * 0.01), None)
    walk = LinearMotion(np.eye(2), np.eye(2) * 0.001)
    pred, _ = filt.predict(b, walk, None, 1.0, None)
    box = pred.support
    assert all(s.stop - s.start < n for s, n in zip(box, grid.shape, strict=True))
    lp = pred.log_p
    assert lp.shape == grid.shape and logsumexp(lp) == pytest.approx(0.0, abs=1e-12)
    outside = np.ones(grid.shape, dtype=bool)
    outside[box] = False
    assert np.all(lp[outside] == -np.inf)
    np.testing.assert_allclose(pred.mean, pred.p.ravel() @ grid.centres, atol=1e-12)
    np.testing.assert_allclose(pred.map_estimate(), grid.centres[np.argmax(lp)], atol=0)


# ------------------------------------------------------------------ covariance floor (issue 10)


def test_cell_floor_is_a_uniform_cell() -> None:
    """All mass in one cell: the point-mass covariance is 0; the reported one is the variance
    of a uniform distribution over the cell, r^2 / 12 per axis (closed form), and a wider
    covariance is left alone; the lift makes C >= D in the PSD order."""
    r = np.array([0.1, 0.2])
    cov = np.zeros((3, 2, 2))
    cov[1] = np.array([[1e-3, 0.9e-3], [0.9e-3, 1e-3]])  # wide along (1, 1), thin across
    cov[2] = np.diag([0.5, 0.5])
    hit = cell_covariance_floor(cov, r)
    assert hit.tolist() == [True, True, False]
    assert np.allclose(cov[0], np.diag(r**2 / 12.0))
    D = np.diag(r**2 / 12.0)
    assert np.min(np.linalg.eigvalsh(cov[1] - D)) >= -1e-15
    assert np.array_equal(cov[2], np.diag([0.5, 0.5]))
    u = np.random.default_rng(0).uniform(-0.05, 0.05, 200_000)
    # the closed form itself: sd of a sample variance = sqrt((mu4 - s^4) / n), mu4 = r^4 / 80
    se = np.sqrt((0.1**4 / 80.0 - (0.1**2 / 12.0) ** 2) / u.size)
    assert abs(u.var() - 0.1**2 / 12.0) < 5 * se


def test_summary_never_below_the_cell() -> None:
    g = Grid.regular([0.0, 0.0], [1.0, 1.0], 0.1)
    filt = GridFilter(g, range_bias=None)
    lp = np.full(g.shape, -np.inf)
    lp[3, 4] = 0.0
    mean, cov = filt.summary(GridBelief(g, lp))
    assert np.allclose(mean, [0.35, 0.45])
    assert np.allclose(cov, np.diag([0.1**2 / 12.0] * 2))
