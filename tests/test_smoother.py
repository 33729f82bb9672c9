"""RTS smoother: against a brute-force batch posterior, across filters, and on bad results.

pykalman's ``smooth`` is the peer-library oracle in ``test_kalman.py``; here the smoothed
moments of a small linear system are checked against the joint Gaussian posterior of all
states given all measurements (dense conditioning), the EKF / UKF smoothers against the KF's on
linear models, and on a nonlinear range-only problem the smoothed RMSE over Monte Carlo runs
must beat the filtered one by a statistical margin.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from roboloc.core import FilterResult, Gaussian, StateSpaceModel, Stream
from roboloc.errors import ModelError, ShapeError
from roboloc.filters.ekf import ExtendedKalmanFilter
from roboloc.filters.kalman import KalmanFilter, kf_update
from roboloc.filters.run import run_filter
from roboloc.filters.smoother import SmoothedResult, rts_smooth
from roboloc.filters.ukf import UnscentedKalmanFilter
from roboloc.models.base import FunctionSensor, LinearMotion, LinearSensor
from roboloc.rng import spawn


def _cv(dt: float, q: float):
    F = np.array([[1.0, dt], [0.0, 1.0]])
    Q = q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
    return F, Q


def _linear_case(seed: int, T: int = 12):
    rng = np.random.default_rng(seed)
    F, Q = _cv(1.0, 0.2)
    H, R = np.array([[1.0, 0.0]]), np.array([[0.5]])
    m0, P0 = np.array([0.0, 1.0]), np.diag([1.0, 0.4])
    x = rng.multivariate_normal(m0, P0)
    z = np.empty((T, 1))
    for k in range(T):
        if k:
            x = F @ x + rng.multivariate_normal(np.zeros(2), Q)
        z[k] = H @ x + rng.normal(0.0, np.sqrt(R[0, 0]), 1)
    model = StateSpaceModel(LinearMotion(F, Q), {"z": LinearSensor(H, R)})
    return model, Stream.merge({"z": (np.arange(T, dtype=float), z)}), Gaussian(m0, P0), z


def _batch_posterior(F, Q, H, R, m0, P0, z):
    """Joint N(X | Z) of all states X = (x_0 .. x_{T-1}) by dense Gaussian conditioning."""
    T, n = z.shape[0], F.shape[0]
    mu = np.zeros((T, n))
    S = np.zeros((T * n, T * n))
    mu[0] = m0
    blocks = [[None] * T for _ in range(T)]
    P = [P0]
    for k in range(1, T):
        mu[k] = F @ mu[k - 1]
        P.append(F @ P[-1] @ F.T + Q)
    for i in range(T):
        for j in range(i, T):
            blocks[i][j] = P[i] @ np.linalg.matrix_power(F, j - i).T  # Cov(x_i, x_j)
            blocks[j][i] = blocks[i][j].T
    S = np.block(blocks)
    Hbig = np.kron(np.eye(T), H)
    Rbig = np.kron(np.eye(T), R)
    Szz = Hbig @ S @ Hbig.T + Rbig
    K = np.linalg.solve(Szz, Hbig @ S).T
    post_mu = mu.reshape(-1) + K @ (z.reshape(-1) - Hbig @ mu.reshape(-1))
    post_S = S - K @ Hbig @ S
    covs = np.array([post_S[i * n : (i + 1) * n, i * n : (i + 1) * n] for i in range(T)])
    return post_mu.reshape(T, n), covs


@pytest.mark.parametrize(
    "filt",
    [KalmanFilter(), ExtendedKalmanFilter(), UnscentedKalmanFilter()],
    ids=["kf", "ekf", "ukf"],
)
def test_rts_equals_batch_posterior_on_linear_model(filt):
    model, stream, prior, z = _linear_case(1)
    s = rts_smooth(run_filter(filt, model, prior, stream))
    F, Q = model.motion.F_mat, model.motion.Q_mat
    H, R = model.sensors["z"].H_mat, model.sensors["z"].R_mat
    mean, cov = _batch_posterior(F, Q, H, R, prior.mean, prior.cov, z)
    assert isinstance(s, SmoothedResult)
    np.testing.assert_allclose(s.mean, mean, rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(s.cov, cov, rtol=1e-8, atol=1e-9)


@pytest.mark.parametrize(
    "filt",
    [ExtendedKalmanFilter(), UnscentedKalmanFilter(alpha=0.5, kappa=1.0)],
    ids=["ekf", "ukf"],
)
def test_ekf_ukf_rts_equal_kf_rts_on_linear_model(filt):
    rng = np.random.default_rng(9)
    n, m, T = 4, 2, 30
    A = rng.standard_normal((n, n))
    F = np.eye(n) + 0.2 * A / np.max(np.abs(np.linalg.eigvals(A)))
    Q = 0.1 * np.eye(n) + 0.05 * np.ones((n, n))
    H = rng.standard_normal((m, n))
    R = 0.3 * np.eye(m)
    z = rng.standard_normal((T, m))
    model = StateSpaceModel(LinearMotion(F, Q), {"z": LinearSensor(H, R)})
    stream = Stream.merge({"z": (0.1 * np.arange(1, T + 1), z)})
    prior = Gaussian(np.zeros(n), np.eye(n))
    ref = rts_smooth(run_filter(KalmanFilter(), model, prior, stream, t0=0.0))
    got = rts_smooth(run_filter(filt, model, prior, stream, t0=0.0))
    np.testing.assert_allclose(got.mean, ref.mean, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(got.cov, ref.cov, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(got.gain, ref.gain, rtol=1e-8, atol=1e-9)


ANCHORS = np.array([[0.0, 0.0], [30.0, 0.0], [15.0, 25.0]])


def _range_only_run(rng: np.random.Generator, T: int = 40, dt: float = 0.5):
    F = np.eye(4)
    F[0, 2] = F[1, 3] = dt
    q = 0.2
    Q = q * np.kron(np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]]), np.eye(2))

    def hx(x):
        return np.linalg.norm(np.asarray(x)[..., None, :2] - ANCHORS, axis=-1)

    def jac(x):
        d = np.asarray(x)[:2] - ANCHORS
        J = np.zeros((3, 4))
        J[:, :2] = d / np.linalg.norm(d, axis=-1)[:, None]
        return J

    motion = LinearMotion(F, Q)
    sensor = FunctionSensor(hx, 3, 0.5**2 * np.eye(3), jac)
    P0 = np.diag([4.0, 4.0, 1.0, 1.0])
    m0 = np.array([10.0, 8.0, 1.0, 0.5])
    x = rng.multivariate_normal(m0, P0)
    truth, z = np.empty((T, 4)), np.empty((T, 3))
    for k in range(T):
        x = motion.sample(x[None], None, dt, rng)[0]
        truth[k] = x
        z[k] = sensor.sample(x, rng)
    model = StateSpaceModel(motion, {"r": sensor})
    stream = Stream.merge({"r": (dt * np.arange(1, T + 1), z)})
    return model, stream, Gaussian(m0, P0), truth


@pytest.mark.parametrize(
    "filt", [ExtendedKalmanFilter(), UnscentedKalmanFilter()], ids=["ekf", "ukf"]
)
def test_rts_lowers_rmse_on_nonlinear_problem_monte_carlo(filt):
    n_runs = 30
    d, rf, rs = [], [], []
    for rng in spawn(2024, n_runs):
        model, stream, prior, truth = _range_only_run(rng)
        res = run_filter(filt, model, prior, stream, t0=0.0)
        s = rts_smooth(res)
        e_f = np.sqrt(np.mean(np.sum((res.mean[:, :2] - truth[:, :2]) ** 2, axis=1)))
        e_s = np.sqrt(np.mean(np.sum((s.mean[:, :2] - truth[:, :2]) ** 2, axis=1)))
        rf.append(e_f)
        rs.append(e_s)
        d.append(e_f - e_s)
    d = np.asarray(d)
    # paired difference: mean improvement more than 3 standard errors above zero
    assert d.mean() > 3.0 * d.std(ddof=1) / np.sqrt(n_runs), (np.mean(rf), np.mean(rs))
    assert np.mean(rs) < 0.9 * np.mean(rf)


def test_repeated_time_rows_use_identity_prediction():
    """Two rows at one time (cross NaN, prediction = identity) smooth like one combined epoch."""
    rng = np.random.default_rng(4)
    F, Q = _cv(0.5, 0.3)
    Ha, Hb = np.array([[1.0, 0.0]]), np.array([[0.0, 1.0]])
    model = StateSpaceModel(
        LinearMotion(F, Q), {"a": LinearSensor(Ha, [[0.2]]), "b": LinearSensor(Hb, [[0.3]])}
    )
    T = 10
    times = 0.5 * np.arange(1, T + 1)
    za, zb = rng.standard_normal((T, 1)), rng.standard_normal((T, 1))
    prior = Gaussian([0.0, 0.0], np.eye(2))
    res = run_filter(
        KalmanFilter(), model, prior, Stream.merge({"a": (times, za), "b": (times, zb)}), t0=0.0
    )
    j = 4  # split epoch j into "after a" and "after a and b"
    after_a, _ = kf_update(Gaussian(res.mean_pred[j], res.cov_pred[j]), Ha, [[0.2]], za[j])
    nan = np.full((1, 2, 2), np.nan)

    split = FilterResult(
        t=np.concatenate([res.t[: j + 1], res.t[j : j + 1], res.t[j + 1 :]]),
        mean=np.concatenate([res.mean[:j], after_a.mean[None], res.mean[j:]]),
        cov=np.concatenate([res.cov[:j], after_a.cov[None], res.cov[j:]]),
        mean_pred=np.concatenate(
            [res.mean_pred[: j + 1], after_a.mean[None], res.mean_pred[j + 1 :]]
        ),
        cov_pred=np.concatenate([res.cov_pred[: j + 1], after_a.cov[None], res.cov_pred[j + 1 :]]),
        cross=np.concatenate([res.cross[: j + 1], nan, res.cross[j + 1 :]]),
    )
    ref = rts_smooth(res)
    got = rts_smooth(split)
    keep = np.r_[0:j, j + 1 : T + 1]
    np.testing.assert_allclose(got.mean[keep], ref.mean, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(got.cov[keep], ref.cov, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(got.mean[j], ref.mean[j], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(got.cov[j], ref.cov[j], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(got.gain[j], np.eye(2), atol=1e-10)


@dataclass(frozen=True)
class _NoCross(KalmanFilter):
    """A KF that (like particle / grid filters) provides no cross covariance."""

    smoothable = False

    def predict(self, belief, motion, u, dt, rng=None):
        return super().predict(belief, motion, u, dt, rng)[0], None


def test_non_smoothable_result_raises_model_error():
    model, stream, prior, _ = _linear_case(2)
    res = run_filter(_NoCross(), model, prior, stream)
    with pytest.raises(ModelError, match=r"row 1 .*_NoCross.*not smoothable"):
        rts_smooth(res)


def test_bad_result_shapes_and_angle_indices():
    model, stream, prior, _ = _linear_case(3)
    res = run_filter(KalmanFilter(), model, prior, stream)
    broken = FilterResult(
        t=res.t,
        mean=res.mean,
        cov=res.cov[:-1],
        mean_pred=res.mean_pred,
        cov_pred=res.cov_pred,
        cross=res.cross,
    )
    with pytest.raises(ShapeError, match=r"result\.cov"):
        rts_smooth(broken)
    with pytest.raises(ShapeError, match="angle_indices"):
        rts_smooth(res, angle_indices=(2,))


def test_single_epoch_and_inputs_untouched():
    model, stream, prior, _ = _linear_case(5, T=1)
    res = run_filter(KalmanFilter(), model, prior, stream)
    s = rts_smooth(res)
    np.testing.assert_array_equal(s.mean, res.mean)
    assert s.gain.shape == (0, 2, 2)
    model, stream, prior, _ = _linear_case(5)
    res = run_filter(KalmanFilter(), model, prior, stream)
    before = [np.copy(getattr(res, k)) for k in ("mean", "cov", "mean_pred", "cov_pred", "cross")]
    rts_smooth(res)
    for k, b in zip(("mean", "cov", "mean_pred", "cov_pred", "cross"), before, strict=True):
        np.testing.assert_array_equal(getattr(res, k), b)


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


@dataclass(frozen=True)
class _Heading:
    """Heading (rad) turning at 0.4 rad/s, wrapped to [-pi, pi)."""

    angle_indices: tuple[int, ...] = (0,)
    dim = 1
    is_linear = False

    def f(self, x, u, dt):
        return _wrap(np.asarray(x) + 0.4 * dt)

    def F(self, x, u, dt):
        return np.eye(1)

    def Q(self, x, u, dt):
        return np.array([[0.01 * dt]])


@dataclass(frozen=True)
class _Compass:
    dim = 1
    is_linear = False

    def h(self, x):
        return np.asarray(x)[..., :1]

    def H(self, x):
        return np.eye(1)

    def R(self, x=None):
        return np.array([[0.01]])

    def residual(self, z, zhat):
        return _wrap(np.asarray(z) - zhat)


@pytest.mark.parametrize(
    "filt", [ExtendedKalmanFilter(), UnscentedKalmanFilter()], ids=["ekf", "ukf"]
)
def test_smoothing_angles_across_the_cut_equals_rotated_problem(filt):
    rng = np.random.default_rng(3)
    T, dt = 20, 0.5
    times = dt * np.arange(1, T + 1)
    z = 2.9 + 0.4 * times + 0.1 * rng.standard_normal(T)  # crosses +pi
    model = StateSpaceModel(_Heading(), {"c": _Compass()})

    def smooth(offset):
        stream = Stream.merge({"c": (times, _wrap(z + offset))})
        res = run_filter(filt, model, Gaussian([_wrap(2.9 + offset)], [[0.2]]), stream, t0=0.0)
        return rts_smooth(res, angle_indices=(0,))

    near, far = smooth(0.0), smooth(-np.pi)
    np.testing.assert_allclose(_wrap(near.mean + np.pi - far.mean), 0.0, atol=1e-9)
    np.testing.assert_allclose(near.cov, far.cov, rtol=1e-9)
    assert np.all(np.abs(near.mean) <= np.pi)
