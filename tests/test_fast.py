"""Compiled fast paths (roboloc.filters.fast) against the reference filters and FilterPy.

The deterministic kernels (KF, batched KF, EKF / UKF with ranges, grid update) must reproduce
the reference implementations run through ``run_filter`` to 1e-9, and the KF / EKF FilterPy
too. The fused particle filter uses its own random streams, so it is compared statistically
with the reference ``ParticleFilter`` on the same data (posterior means within a Monte Carlo
bound), and checked for bit-identical reproducibility for a fixed seed (also across thread
counts).
"""

from __future__ import annotations

import numba
import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter as FpEKF
from filterpy.kalman import KalmanFilter as FpKF

from roboloc.core import Gaussian, StateSpaceModel, Stream
from roboloc.errors import ModelError, ShapeError
from roboloc.filters.ekf import ExtendedKalmanFilter
from roboloc.filters.fast import (
    BootstrapUnicycleUwb,
    ekf_ranges_arrays,
    grid_ranges_update,
    kf_filter_arrays,
    kf_filter_batch,
    ukf_ranges_arrays,
)
from roboloc.filters.grid import Grid, GridBelief, GridFilter
from roboloc.filters.kalman import KalmanFilter
from roboloc.filters.particle import ParticleFilter
from roboloc.filters.run import run_filter
from roboloc.filters.ukf import UnscentedKalmanFilter
from roboloc.models import Gaussian1D, LinearSensor
from roboloc.models.motion import ConstantVelocity, RandomWalk, Unicycle
from roboloc.models.sensors import UwbRange

DT = 0.1
ANCHORS = [(0.0, 0.0), (8.692, 0.0), (8.692, 5.866), (0.0, 5.866, 2.5)]
CV = ConstantVelocity(2, 0.5)
F = CV.F(None, None, DT)
Q = CV.Q(None, None, DT)
H = np.eye(2, 4)
R = np.diag([0.04, 0.09])
M0 = np.array([4.0, 3.0, 0.3, -0.2])
P0 = np.diag([0.5, 0.5, 0.2, 0.2])


def _cv_track(T: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = np.empty((T, 4))
    x[0] = M0
    for k in range(1, T):
        x[k] = CV.sample(x[k - 1][None], None, DT, rng)[0]
    return x


def _position_data(T: int, seed: int) -> np.ndarray:
    x = _cv_track(T, seed)
    rng = np.random.default_rng(seed + 1)
    return x[:, :2] + rng.standard_normal((T, 2)) * np.sqrt(np.diag(R))


def _uwb(state_dim: int, sigma: float = 0.1, bias: float = 0.05) -> list[UwbRange]:
    return [
        UwbRange(a, state_dim=state_dim, tag_height=0.3, noise=Gaussian1D(sigma, bias))
        for a in ANCHORS
    ]


def _ranges(x: np.ndarray, sensors: list[UwbRange], seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack([s.sample(x, rng)[:, 0] for s in sensors], axis=1)


def _range_stream(t: np.ndarray, z: np.ndarray) -> Stream:
    return Stream.merge({f"uwb{j}": (t, z[:, j]) for j in range(z.shape[1])})


# ------------------------------------------------------------------------------- linear KF


def test_kf_matches_reference_run_filter() -> None:
    T = 300
    z = _position_data(T, 0)
    mean, cov, nis, ll = kf_filter_arrays(F, Q, H, R, M0, P0, z)
    model = StateSpaceModel(CV, {"pos": LinearSensor(H, R)})
    t = np.arange(T) * DT
    res = run_filter(KalmanFilter(), model, Gaussian(M0, P0), Stream.merge({"pos": (t, z)}))
    np.testing.assert_allclose(mean, res.mean, rtol=0, atol=1e-9)
    np.testing.assert_allclose(cov, res.cov, rtol=0, atol=1e-9)
    np.testing.assert_allclose(nis, res.traces["pos"].nis, rtol=1e-9)
    assert ll == pytest.approx(float(res.traces["pos"].loglik.sum()), rel=1e-9)


def test_kf_matches_filterpy_predict_first_and_nan_rows() -> None:
    T = 200
    z = _position_data(T, 1)
    z[17] = np.nan
    mask = np.ones(T, dtype=bool)
    mask[40] = False
    mean, cov, _, _ = kf_filter_arrays(F, Q, H, R, M0, P0, z, mask, predict_first=True)
    kf = FpKF(dim_x=4, dim_z=2)
    kf.x, kf.P, kf.F, kf.Q, kf.H, kf.R = M0.copy(), P0.copy(), F, Q, H, R
    for k in range(T):
        kf.predict()
        if mask[k] and np.all(np.isfinite(z[k])):
            kf.update(z[k])
        np.testing.assert_allclose(mean[k], kf.x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(cov[k], kf.P, rtol=0, atol=1e-9)


def test_kf_batch_equals_per_series() -> None:
    B, T = 7, 60
    z = np.stack([_position_data(T, 10 + b) for b in range(B)])
    m0 = M0 + 0.1 * np.arange(B)[:, None]
    means, covs, nis, ll = kf_filter_batch(F, Q, H, R, m0, P0, z)
    assert covs is not None
    for b in range(B):
        m1, c1, n1, l1 = kf_filter_arrays(F, Q, H, R, m0[b], P0, z[b])
        np.testing.assert_allclose(means[b], m1, rtol=0, atol=1e-12)
        np.testing.assert_allclose(covs[b], c1, rtol=0, atol=1e-12)
        np.testing.assert_allclose(nis[b], n1, rtol=1e-12)
        assert ll[b] == pytest.approx(l1, rel=1e-12)
    m2, c2, _, _ = kf_filter_batch(F, Q, H, R, m0, P0, z, return_cov=False)
    assert c2 is None
    np.testing.assert_array_equal(m2, means)
    # the general path (per-series covariances: a missing value, or one P0 per series)
    z[2, 5] = np.nan
    m3, c3, _, _ = kf_filter_batch(F, Q, H, R, m0, np.broadcast_to(P0, (B, 4, 4)), z)
    assert c3 is not None
    for b in range(B):
        m1, c1, _, _ = kf_filter_arrays(F, Q, H, R, m0[b], P0, z[b])
        np.testing.assert_allclose(m3[b], m1, rtol=0, atol=1e-12)
        np.testing.assert_allclose(c3[b], c1, rtol=0, atol=1e-12)


def test_kf_shape_errors() -> None:
    with pytest.raises(ShapeError):
        kf_filter_arrays(F, Q, H, R, M0, P0, np.zeros((5, 3)))
    with pytest.raises(ShapeError):
        kf_filter_batch(F, Q, H, R, M0, P0, np.zeros((5, 3)))


# ------------------------------------------------------------------------------- EKF / UKF


def _ekf_ukf_case(T: int = 120, seed: int = 3):
    sensors = _uwb(4)
    x = _cv_track(T, seed)
    z = _ranges(x, sensors, seed + 5)
    z[11, 2] = np.nan  # a missing range
    t = np.arange(T) * DT
    model = StateSpaceModel(CV, {f"uwb{j}": s for j, s in enumerate(sensors)})
    return sensors, z, t, model


def test_ekf_ranges_matches_reference_and_filterpy() -> None:
    sensors, z, t, model = _ekf_ukf_case()
    mean, cov, nis, ll = ekf_ranges_arrays(F, Q, sensors, M0, P0, z)
    res = run_filter(
        ExtendedKalmanFilter(), model, Gaussian(M0, P0), _range_stream(t, z), on_nan="skip"
    )
    np.testing.assert_allclose(mean, res.mean, rtol=0, atol=1e-9)
    np.testing.assert_allclose(cov, res.cov, rtol=0, atol=1e-9)
    ref_ll = sum(float(tr.loglik.sum()) for tr in res.traces.values())
    assert ll == pytest.approx(ref_ll, rel=1e-9)
    np.testing.assert_allclose(nis[:, 0], res.traces["uwb0"].nis, rtol=1e-9)
    # FilterPy's EKF, one scalar update per range
    ekf = FpEKF(dim_x=4, dim_z=1)
    ekf.x, ekf.P, ekf.F, ekf.Q = M0.copy(), P0.copy(), F, Q
    for k in range(z.shape[0]):
        if k > 0:
            ekf.predict()
        for j, s in enumerate(sensors):
            if np.isfinite(z[k, j]):
                ekf.R = s.R()
                ekf.update(np.array([z[k, j]]), HJacobian=s.H, Hx=s.h)
        np.testing.assert_allclose(mean[k], ekf.x, rtol=0, atol=1e-9)


@pytest.mark.parametrize("alpha", [1.0, 0.5])
def test_ukf_ranges_matches_reference(alpha: float) -> None:
    sensors, z, t, model = _ekf_ukf_case(seed=4)
    mean, cov, _, ll = ukf_ranges_arrays(F, Q, sensors, M0, P0, z, alpha=alpha)
    res = run_filter(
        UnscentedKalmanFilter(alpha=alpha),
        model,
        Gaussian(M0, P0),
        _range_stream(t, z),
        on_nan="skip",
    )
    np.testing.assert_allclose(mean, res.mean, rtol=0, atol=1e-9)
    np.testing.assert_allclose(cov, res.cov, rtol=0, atol=1e-9)
    ref_ll = sum(float(tr.loglik.sum()) for tr in res.traces.values())
    assert ll == pytest.approx(ref_ll, rel=1e-9)


# ------------------------------------------------------------------------------- particle filter

UNI = Unicycle(sigma_v=0.08, sigma_omega=0.1, sigma_pos=0.02)
U = np.array([0.6, 0.25])
PF_PRIOR = Gaussian(np.array([3.0, 2.0, 0.4]), np.diag([0.05, 0.05, 0.02]))


def _pf_case(T: int = 25, seed: int = 7):
    sensors = _uwb(3, sigma=0.15, bias=0.05)
    rng = np.random.default_rng(seed)
    x = PF_PRIOR.mean.copy()
    xs = []
    for _ in range(T):
        x = UNI.sample(x[None], U, DT, rng)[0]
        xs.append(x)
    z = _ranges(np.array(xs), sensors, seed + 1)
    return sensors, z, np.array(xs)


def test_fused_pf_agrees_with_reference_particle_filter() -> None:
    sensors, z, truth = _pf_case()
    T = z.shape[0]
    N = 20_000
    fast = BootstrapUnicycleUwb(UNI, sensors, n_particles=N, n_chunks=16).run(
        PF_PRIOR, U, DT, z, seed=11
    )
    t = (np.arange(T) + 1) * DT
    model = StateSpaceModel(UNI, {f"uwb{j}": s for j, s in enumerate(sensors)})
    ref = run_filter(
        ParticleFilter(n_particles=N, angle_indices=(2,)),
        model,
        PF_PRIOR,
        _range_stream(t, z),
        rng=12,
        t0=0.0,
        u0=U,
    )
    sd = np.sqrt(np.diagonal(ref.cov, axis1=1, axis2=2))  # posterior std (T, 3)
    diff = np.abs(fast.mean - ref.mean)
    diff[:, 2] = np.abs((fast.mean[:, 2] - ref.mean[:, 2] + np.pi) % (2 * np.pi) - np.pi)
    # both estimates carry Monte Carlo error ~ sd / sqrt(ESS); ESS >= N / 20 here
    bound = 6.0 * sd * np.sqrt(2.0 * 20.0 / N)
    assert np.all(diff <= bound + 1e-4), (diff / bound).max()
    assert np.all(fast.ess > 0.0) and np.all(fast.ess <= N + 1e-6)
    # both track the truth to a few posterior standard deviations
    err = np.linalg.norm(fast.mean[:, :2] - truth[:, :2], axis=1)
    assert np.median(err) < 0.3
    # the log likelihood estimates agree on the whole run
    ref_ll = sum(float(tr.loglik.sum()) for tr in ref.traces.values())
    assert float(fast.loglik.sum()) == pytest.approx(ref_ll, abs=1.0)


def test_fused_pf_reproducible_and_thread_count_independent() -> None:
    sensors, z, _ = _pf_case(T=15)
    pf = BootstrapUnicycleUwb(UNI, sensors, n_particles=5000, n_chunks=8, ess_threshold=0.8)
    a = pf.run(PF_PRIOR, U, DT, z, seed=3)
    b = pf.run(PF_PRIOR, U, DT, z, seed=3)
    np.testing.assert_array_equal(a.mean, b.mean)
    np.testing.assert_array_equal(a.particles, b.particles)
    assert a.resampled.any()
    old = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        c = pf.run(PF_PRIOR, U, DT, z, seed=3)
    finally:
        numba.set_num_threads(old)
    np.testing.assert_array_equal(a.mean, c.mean)
    np.testing.assert_array_equal(a.particles, c.particles)
    d = pf.run(PF_PRIOR, U, DT, z, seed=4)
    assert not np.array_equal(a.particles, d.particles)


def test_fused_pf_prediction_matches_unicycle_sample_moments() -> None:
    # no ranges: the particle cloud after one step must have the moments of Unicycle.sample
    N = 200_000
    z = np.full((1, 4), np.nan)
    sensors = _uwb(3)
    x0 = np.tile(PF_PRIOR.mean, (N, 1))
    from roboloc.core import ParticleSet

    out = BootstrapUnicycleUwb(UNI, sensors, n_particles=N).run(
        ParticleSet.uniform(x0), U, 0.5, z, seed=1
    )
    ref = UNI.sample(x0, U, 0.5, np.random.default_rng(2))
    se = ref.std(axis=0) / np.sqrt(N)
    assert np.all(np.abs(out.particles.mean(axis=0) - ref.mean(axis=0)) < 6 * np.sqrt(2) * se)
    np.testing.assert_allclose(out.particles.std(axis=0), ref.std(axis=0), rtol=0.02)


def test_fused_pf_rejects_non_gaussian_noise() -> None:
    from roboloc.models import StudentT

    with pytest.raises(ModelError):
        BootstrapUnicycleUwb(UNI, [UwbRange((0.0, 0.0), noise=StudentT(0.1, 4.0))])


# ------------------------------------------------------------------------------- grid


def test_grid_ranges_update_equals_sequential_grid_updates() -> None:
    grid = Grid.regular((0.0, 0.0), (8.692, 5.866), 0.1)
    sensors = [UwbRange(a, tag_height=0.3, noise=Gaussian1D(0.15, 0.05)) for a in ANCHORS]
    filt = GridFilter(grid, range_bias=None)  # the plain recursion the fused update computes
    prior = GridBelief.from_gaussian(grid, Gaussian(np.array([4.0, 3.0]), 0.5 * np.eye(2)))
    pred, _ = filt.predict(prior, RandomWalk(2, 0.3), None, DT)
    z = np.array([s.h(np.array([4.3, 2.8]))[0] for s in sensors]) + 0.05
    post, ll = grid_ranges_update(pred, sensors, z)
    ref = pred
    ref_ll = 0.0
    for s, zj in zip(sensors, z, strict=True):
        ref, info = filt.update(ref, s, np.array([zj]))
        ref_ll += info.loglik
    fin = np.isfinite(ref.log_p) & (ref.log_p > -600)
    np.testing.assert_allclose(post.log_p[fin], ref.log_p[fin], rtol=0, atol=1e-9)
    assert ll == pytest.approx(ref_ll, rel=1e-10)
    np.testing.assert_allclose(post.mean, ref.mean, atol=1e-10)
