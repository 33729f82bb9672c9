"""Linear Kalman filter: against the paper's scalar closed form, FilterPy and pykalman.

Every test compares roboloc's KF with an independent answer (eq. 23/24/27 by hand, FilterPy's
``KalmanFilter`` step by step, pykalman's ``filter`` / ``smooth``, a run with the outlier
removed), or checks that bad input raises the right :class:`RobolocError` naming the argument.
"""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter as FpKalmanFilter
from pykalman import KalmanFilter as PkKalmanFilter
from scipy.stats import multivariate_normal

from roboloc.core import Gaussian, Measurement, StateSpaceModel, Stream
from roboloc.errors import DataError, ModelError, ShapeError, UnknownSensorError
from roboloc.filters.ekf import ExtendedKalmanFilter
from roboloc.filters.kalman import KalmanFilter, kf_predict, kf_update
from roboloc.filters.run import run_filter
from roboloc.filters.smoother import rts_smooth
from roboloc.filters.ukf import UnscentedKalmanFilter
from roboloc.models.base import FunctionSensor, LinearMotion, LinearSensor

TOL = {"rtol": 1e-8, "atol": 1e-8}


def _spd(rng: np.random.Generator, n: int, scale: float = 1.0) -> np.ndarray:
    A = rng.standard_normal((n, n))
    return scale * (A @ A.T / n + 0.1 * np.eye(n))


def random_system(rng: np.random.Generator, n: int, ms: list[int], k: int = 0):
    """Random stable F (n, n), Q, H_i (m_i, n), R_i, B (n, k), prior (m0, P0)."""
    A = rng.standard_normal((n, n))
    F = np.eye(n) + 0.3 * A / max(1.0, float(np.max(np.abs(np.linalg.eigvals(A)))))
    Q = _spd(rng, n, 0.1)
    Hs = [rng.standard_normal((m, n)) for m in ms]
    Rs = [_spd(rng, m, 0.5) for m in ms]
    B = rng.standard_normal((n, k)) if k else None
    return F, Q, Hs, Rs, B, rng.standard_normal(n), _spd(rng, n, 2.0)


def simulate(rng, F, Q, Hs, Rs, B, x0, T, u=None):
    """Truth and measurements of a linear-Gaussian system (T steps after x0)."""
    n = F.shape[0]
    x = x0.copy()
    zs = [np.empty((T, H.shape[0])) for H in Hs]
    for k in range(T):
        x = F @ x + rng.multivariate_normal(np.zeros(n), Q)
        if B is not None and u is not None:
            x = x + B @ u[k]
        for z, H, R in zip(zs, Hs, Rs, strict=True):
            z[k] = H @ x + rng.multivariate_normal(np.zeros(H.shape[0]), R)
    return zs


# --------------------------------------------------------------------------------------------
# the paper's scalar filter
# --------------------------------------------------------------------------------------------


def test_scalar_kf_matches_paper_eq_23_24_27():
    """K = P / (P + R) (eq. 23), C = (1 - K) P (eq. 24), P(t+1) = Phi^2 C + Q (eq. 27)."""
    P, R, Q, Phi, x, z = 2.0, 0.5, 0.1, 0.9, 1.0, 1.7
    post, info = kf_update(Gaussian([x], [[P]]), [[1.0]], [[R]], [z])
    K = P / (P + R)
    assert post.mean[0] == pytest.approx(x + K * (z - x), rel=1e-14)  # eq. 18
    assert post.cov[0, 0] == pytest.approx((1 - K) * P, rel=1e-14)  # eq. 24
    assert info.S[0, 0] == pytest.approx(P + R, rel=1e-14)
    assert info.nis == pytest.approx((z - x) ** 2 / (P + R), rel=1e-14)
    pred = kf_predict(post, [[Phi]], [[Q]])
    assert pred.mean[0] == pytest.approx(Phi * post.mean[0], rel=1e-14)  # eq. 25
    assert pred.cov[0, 0] == pytest.approx(Phi**2 * (1 - K) * P + Q, rel=1e-14)  # eq. 27


def test_update_loglik_and_nis_match_closed_form():
    rng = np.random.default_rng(3)
    g = Gaussian(rng.standard_normal(3), _spd(rng, 3))
    H, R, z = rng.standard_normal((2, 3)), _spd(rng, 2), rng.standard_normal(2)
    _, info = kf_update(g, H, R, z)
    S = H @ g.cov @ H.T + R
    y = z - H @ g.mean
    np.testing.assert_allclose(info.innovation, y, rtol=1e-12)
    np.testing.assert_allclose(info.S, S, rtol=1e-12)
    assert info.nis == pytest.approx(float(y @ np.linalg.solve(S, y)), rel=1e-10)
    assert info.loglik == pytest.approx(multivariate_normal(np.zeros(2), S).logpdf(y), rel=1e-10)


# --------------------------------------------------------------------------------------------
# FilterPy, step by step through run_filter
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(6))
def test_kf_matches_filterpy_step_by_step(seed):
    rng = np.random.default_rng(100 + seed)
    n = int(rng.integers(1, 7))
    ma, mb, k = int(rng.integers(1, 5)), int(rng.integers(1, 5)), int(rng.integers(1, 3))
    F, Q, (Ha, Hb), (Ra, Rb), B, m0, P0 = random_system(rng, n, [ma, mb], k)
    T = 30
    times = 0.5 * np.arange(1, T + 1)
    u = rng.standard_normal((T, k))
    u0 = rng.standard_normal(k)
    za, zb = simulate(rng, F, Q, [Ha, Hb], [Ra, Rb], B, m0, T, np.vstack([u0, u[:-1]]))
    every_b = slice(None, None, 3)
    stream = Stream.merge({"a": (times, za), "b": (times[every_b], zb[every_b]), "u": (times, u)})
    model = StateSpaceModel(
        LinearMotion(F, Q, B),
        {"a": LinearSensor(Ha, Ra), "b": LinearSensor(Hb, Rb)},
        controls={"u"},
    )
    res = run_filter(KalmanFilter(), model, Gaussian(m0, P0), stream, t0=0.0, u0=u0)

    fp = FpKalmanFilter(dim_x=n, dim_z=ma)
    fp.x, fp.P, fp.F, fp.Q, fp.B = m0.copy(), P0.copy(), F, Q, B
    u_prev = u0
    b_rows = set(range(T)[every_b])
    for i in range(T):
        fp.predict(u=u_prev)
        np.testing.assert_allclose(res.mean_pred[i], fp.x, **TOL)
        np.testing.assert_allclose(res.cov_pred[i], fp.P, **TOL)
        fp.update(za[i], R=Ra, H=Ha)
        if i in b_rows:
            fp.update(zb[i], R=Rb, H=Hb)
        np.testing.assert_allclose(res.mean[i], fp.x, **TOL)
        np.testing.assert_allclose(res.cov[i], fp.P, **TOL)
        u_prev = u[i]
    assert res.traces["a"].innovation.shape == (T, ma)
    assert res.traces["b"].S.shape == (len(b_rows), mb, mb)


def test_time_varying_F_Q_from_dt_match_filterpy():
    """Irregular sampling: F(dt), Q(dt) of a 1-D constant-velocity model, per-step in FilterPy."""
    q, r = 0.3, 0.2

    def F_of(dt):
        return np.array([[1.0, dt], [0.0, 1.0]])

    def Q_of(dt):
        return q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])

    rng = np.random.default_rng(7)
    times = np.cumsum(rng.uniform(0.05, 1.5, size=25))
    z = np.sin(times) + 0.1 * rng.standard_normal(25)
    model = StateSpaceModel(LinearMotion(F_of, Q_of), {"pos": LinearSensor([[1.0, 0.0]], [[r]])})
    m0, P0 = np.array([0.0, 1.0]), np.diag([1.0, 0.5])
    res = run_filter(KalmanFilter(), model, (m0, P0), Stream.merge({"pos": (times, z)}), t0=0.0)
    fp = FpKalmanFilter(dim_x=2, dim_z=1)
    fp.x, fp.P, fp.H, fp.R = m0.copy(), P0.copy(), np.array([[1.0, 0.0]]), np.array([[r]])
    t_prev = 0.0
    for i, t in enumerate(times):
        fp.predict(F=F_of(t - t_prev), Q=Q_of(t - t_prev))
        fp.update(z[i : i + 1])
        np.testing.assert_allclose(res.mean[i], fp.x, **TOL)
        np.testing.assert_allclose(res.cov[i], fp.P, **TOL)
        t_prev = t


# --------------------------------------------------------------------------------------------
# pykalman: filter and RTS smoother
# --------------------------------------------------------------------------------------------


def _pykalman(F, Q, H, R, m0, P0):
    return PkKalmanFilter(
        transition_matrices=F,
        observation_matrices=H,
        transition_covariance=Q,
        observation_covariance=R,
        initial_state_mean=m0,
        initial_state_covariance=P0,
    )


@pytest.mark.parametrize("seed", range(4))
def test_kf_and_rts_match_pykalman(seed):
    rng = np.random.default_rng(200 + seed)
    n, m = int(rng.integers(1, 7)), int(rng.integers(1, 5))
    F, Q, (H,), (R,), _, m0, P0 = random_system(rng, n, [m])
    T = 40
    (z,) = simulate(rng, F, Q, [H], [R], None, m0, T)
    pk = _pykalman(F, Q, H, R, m0, P0)
    fm, fc = pk.filter(z)
    sm, sc = pk.smooth(z)
    model = StateSpaceModel(LinearMotion(F, Q), {"z": LinearSensor(H, R)})
    # pykalman's first observation updates the initial state directly: prior at t0 = t[0]
    res = run_filter(
        KalmanFilter(), model, Gaussian(m0, P0), Stream.merge({"z": (np.arange(T), z)})
    )
    np.testing.assert_allclose(res.mean, fm, **TOL)
    np.testing.assert_allclose(res.cov, fc, **TOL)
    sm_r = rts_smooth(res)
    np.testing.assert_allclose(sm_r.mean, sm, **TOL)
    np.testing.assert_allclose(sm_r.cov, sc, **TOL)
    assert sm_r.gain.shape == (T - 1, n, n)
    # smoothing can only help: trace of the smoothed covariance <= filtered
    assert np.all(
        np.trace(sm_r.cov, axis1=1, axis2=2) <= np.trace(res.cov, axis1=1, axis2=2) + 1e-12
    )


def test_missing_measurements_nan_skip_match_pykalman_masked():
    rng = np.random.default_rng(11)
    n, m, T = 4, 2, 50
    F, Q, (H,), (R,), _, m0, P0 = random_system(rng, n, [m])
    (z,) = simulate(rng, F, Q, [H], [R], None, m0, T)
    missing = rng.random(T) < 0.3
    missing[[5, 6, 7, T - 1]] = True  # a gap and a missing last epoch
    zm = np.ma.array(z, mask=np.repeat(missing[:, None], m, axis=1))
    pk = _pykalman(F, Q, H, R, m0, P0)
    fm, fc = pk.filter(zm)
    sm, sc = pk.smooth(zm)
    z_nan = z.copy()
    z_nan[missing] = np.nan
    model = StateSpaceModel(LinearMotion(F, Q), {"z": LinearSensor(H, R)})
    stream = Stream.merge({"z": (np.arange(T), z_nan)})
    with pytest.raises(DataError, match="on_nan='skip'"):
        run_filter(KalmanFilter(), model, Gaussian(m0, P0), stream)
    res = run_filter(KalmanFilter(), model, Gaussian(m0, P0), stream, on_nan="skip")
    assert res.n_skipped == {"z": int(missing.sum())}
    np.testing.assert_allclose(res.mean, fm, **TOL)
    np.testing.assert_allclose(res.cov, fc, **TOL)
    s = rts_smooth(res)
    np.testing.assert_allclose(s.mean, sm, **TOL)
    np.testing.assert_allclose(s.cov, sc, **TOL)


def test_omitted_measurements_with_dt_dependent_model_match_pykalman_masked():
    """Epochs simply absent: F(dt) = F^dt, Q(dt) = sum_i F^i Q F^iT gives pykalman's marginals."""
    rng = np.random.default_rng(12)
    n, m, T = 3, 1, 40
    F, Q, (H,), (R,), _, m0, P0 = random_system(rng, n, [m])
    (z,) = simulate(rng, F, Q, [H], [R], None, m0, T)
    missing = rng.random(T) < 0.3
    missing[[0, T - 1]] = False
    zm = np.ma.array(z, mask=np.repeat(missing[:, None], m, axis=1))
    pk = _pykalman(F, Q, H, R, m0, P0)
    fm, fc = pk.filter(zm)
    sm, sc = pk.smooth(zm)

    def F_of(dt):
        return np.linalg.matrix_power(F, round(dt))

    def Q_of(dt):
        out = np.zeros((n, n))
        for i in range(round(dt)):
            Fi = np.linalg.matrix_power(F, i)
            out += Fi @ Q @ Fi.T
        return out

    keep = np.flatnonzero(~missing)
    model = StateSpaceModel(LinearMotion(F_of, Q_of), {"z": LinearSensor(H, R)})
    res = run_filter(
        KalmanFilter(), model, Gaussian(m0, P0), Stream.merge({"z": (keep.astype(float), z[keep])})
    )
    np.testing.assert_allclose(res.mean, fm[keep], **TOL)
    np.testing.assert_allclose(res.cov, fc[keep], **TOL)
    s = rts_smooth(res)
    np.testing.assert_allclose(s.mean, sm[keep], **TOL)
    np.testing.assert_allclose(s.cov, sc[keep], **TOL)


# --------------------------------------------------------------------------------------------
# gating
# --------------------------------------------------------------------------------------------


def _gating_case(seed: int, linear: bool):
    """2-D constant velocity; sensor "a" measures x, sensor "b" is y (linear) or 3 ranges."""
    rng = np.random.default_rng(seed)
    dt, T = 0.5, 40
    F = np.array([[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    Q = 0.05 * np.diag([dt**3 / 3, dt**3 / 3, dt, dt])
    anchors = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])

    def hx(x):
        return np.linalg.norm(np.asarray(x)[..., None, :2] - anchors, axis=-1)

    if linear:
        sensor_b = LinearSensor([[0.0, 1.0, 0.0, 0.0]], [[0.01]])
    else:
        sensor_b = FunctionSensor(hx, 3, 0.01 * np.eye(3))
    x = np.array([2.0, 3.0, 0.5, 0.2])
    za, zb = np.empty((T, 1)), np.empty((T, sensor_b.dim))
    for k in range(T):
        x = F @ x + rng.multivariate_normal(np.zeros(4), Q)
        za[k] = x[0] + 0.1 * rng.standard_normal(1)
        zb[k] = sensor_b.h(x) + 0.1 * rng.standard_normal(sensor_b.dim)
    model = StateSpaceModel(
        LinearMotion(F, Q), {"a": LinearSensor([[1.0, 0.0, 0.0, 0.0]], [[0.01]]), "b": sensor_b}
    )
    return model, dt * np.arange(1, T + 1), za, zb


@pytest.mark.parametrize(
    "filt",
    [KalmanFilter(), ExtendedKalmanFilter(), UnscentedKalmanFilter()],
    ids=lambda f: type(f).__name__,
)
def test_gate_rejects_gross_outlier_like_removing_it(filt):
    model, times, za, zb = _gating_case(5, linear=isinstance(filt, KalmanFilter))
    prior = Gaussian([2.0, 3.0, 0.5, 0.2], np.diag([0.5, 0.5, 0.1, 0.1]))
    bad = 17
    zb_out = zb.copy()
    zb_out[bad] += 1e3
    with_out = Stream.merge({"a": (times, za), "b": (times, zb_out)})
    keep = np.arange(len(times)) != bad
    oracle = Stream.merge({"a": (times, za), "b": (times[keep], zb[keep])})
    res = run_filter(filt, model, prior, with_out, t0=0.0, gate_prob={"b": 0.9999})
    ref = run_filter(filt, model, prior, oracle, t0=0.0)
    assert res.n_gated == {"a": 0, "b": 1}
    assert not res.traces["b"].accepted[bad]
    assert res.traces["b"].nis[bad] > 1e4
    np.testing.assert_allclose(res.mean, ref.mean, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(res.cov, ref.cov, rtol=1e-12, atol=1e-12)
    # without the gate the outlier does corrupt the estimate (so the comparison can fail)
    raw = run_filter(filt, model, prior, with_out, t0=0.0)
    assert np.max(np.abs(raw.mean - ref.mean)) > 1.0


def test_kf_update_gate_returns_input_unchanged():
    g = Gaussian([0.0, 0.0], np.eye(2))
    post, info = kf_update(g, [[1.0, 0.0]], [[1.0]], [100.0], gate=9.0)
    assert post is g and not info.accepted
    assert info.nis == pytest.approx(100.0**2 / 2.0)
    post2, info2 = kf_update(g, [[1.0, 0.0]], [[1.0]], [1.0], gate=9.0)
    assert info2.accepted and post2.mean[0] == pytest.approx(0.5)


# --------------------------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------------------------


def test_bad_shapes_name_the_argument():
    g = Gaussian(np.zeros(3), np.eye(3))
    with pytest.raises(ShapeError, match="F"):
        kf_predict(g, np.eye(2), np.eye(3))
    with pytest.raises(ShapeError, match="Q"):
        kf_predict(g, np.eye(3), np.eye(2))
    with pytest.raises(ShapeError, match="Bu"):
        kf_predict(g, np.eye(3), np.eye(3), Bu=np.zeros(2))
    with pytest.raises(ShapeError, match="H"):
        kf_update(g, np.ones((2, 4)), np.eye(2), np.zeros(2))
    with pytest.raises(ShapeError, match="R"):
        kf_update(g, np.ones((2, 3)), np.eye(3), np.zeros(2))
    with pytest.raises(ShapeError, match="z"):
        kf_update(g, np.ones((2, 3)), np.eye(2), np.zeros(3))
    with pytest.raises(ShapeError, match="prior cov"):
        KalmanFilter().initialize((np.zeros(3), np.eye(2)))


def test_bad_covariances_and_values_name_the_argument():
    g = Gaussian(np.zeros(2), np.eye(2))
    with pytest.raises(ModelError, match=r"Q.*symmetric"):
        kf_predict(g, np.eye(2), [[1.0, 0.5], [0.0, 1.0]])
    with pytest.raises(ModelError, match=r"Q.*positive semi-definite"):
        kf_predict(g, np.eye(2), [[1.0, 0.0], [0.0, -1.0]])
    with pytest.raises(ModelError, match=r"R.*positive semi-definite"):
        kf_update(g, np.eye(2), [[1.0, 2.0], [2.0, 1.0]], np.zeros(2))
    with pytest.raises(ModelError, match="cov"):
        KalmanFilter().initialize((np.zeros(2), [[1.0, 0.2], [0.3, 1.0]]))
    with pytest.raises(DataError, match="z"):
        kf_update(g, np.eye(2), np.eye(2), [np.nan, 0.0])
    with pytest.raises(DataError, match="F"):
        kf_predict(g, [[np.inf, 0.0], [0.0, 1.0]], np.eye(2))
    with pytest.raises(DataError, match="z"):
        KalmanFilter().update(g, LinearSensor(np.eye(2), np.eye(2)), np.array([0.0, np.nan]))
    with pytest.raises(ModelError, match="R_mat"):
        LinearSensor(np.eye(2), np.zeros((2, 2)))


def test_kf_refuses_nonlinear_models_and_points_to_ekf_ukf():
    motion = LinearMotion(np.eye(2), 0.1 * np.eye(2))
    range_sensor = FunctionSensor(lambda x: np.linalg.norm(x, axis=-1, keepdims=True), 1, [[0.1]])
    model = StateSpaceModel(motion, {"r": range_sensor})
    stream = Stream([Measurement(1.0, "r", [1.0])])
    with pytest.raises(ModelError, match=r"sensor.*ExtendedKalmanFilter or UnscentedKalmanFilter"):
        run_filter(KalmanFilter(), model, Gaussian([1.0, 1.0], np.eye(2)), stream, t0=0.0)

    class Curved(LinearMotion):
        @property
        def is_linear(self) -> bool:
            return False

    model2 = StateSpaceModel(Curved(np.eye(2), 0.1 * np.eye(2)), {})
    with pytest.raises(ModelError, match=r"motion.*ExtendedKalmanFilter"):
        KalmanFilter().predict(Gaussian([1.0, 1.0], np.eye(2)), model2.motion, None, 1.0)


def test_unknown_sensor_and_bad_prior():
    model = StateSpaceModel(LinearMotion(np.eye(1), [[0.1]]), {"z": LinearSensor([[1.0]], [[1.0]])})
    stream = Stream([Measurement(0.0, "z", [1.0]), Measurement(1.0, "lidar", [1.0])])
    with pytest.raises(UnknownSensorError, match="lidar"):
        run_filter(KalmanFilter(), model, Gaussian([0.0], [[1.0]]), stream)
    from roboloc.errors import ConfigError

    with pytest.raises(ConfigError, match="prior"):
        run_filter(KalmanFilter(), model, np.zeros(1), stream)


def test_pure_functions_do_not_mutate_inputs():
    rng = np.random.default_rng(0)
    m0, P0 = rng.standard_normal(3), _spd(rng, 3)
    F, Q, H, R, z = (
        rng.standard_normal((3, 3)),
        _spd(rng, 3),
        rng.standard_normal((2, 3)),
        _spd(rng, 2),
        rng.standard_normal(2),
    )
    copies = [a.copy() for a in (m0, P0, F, Q, H, R, z)]
    g = Gaussian(m0, P0)
    kf_update(kf_predict(g, F, Q), H, R, z)
    for a, c in zip((g.mean, g.cov, F, Q, H, R, z), copies, strict=True):
        np.testing.assert_array_equal(a, c)


def test_kf_keeps_the_offset_of_an_affine_sensor():
    """A biased linear sensor (h = H x + b) equals the unbiased one on z - b (oracle)."""
    from roboloc.models.noise import Gaussian1D
    from roboloc.models.sensors import Barometer

    motion = LinearMotion(np.eye(3), 0.01 * np.eye(3))
    biased = Barometer(state_dim=3, z_index=2, noise=Gaussian1D(0.1, bias=0.7))
    plain = LinearSensor([[0.0, 0.0, 1.0]], [[0.01]])
    z = np.array([1.3, 1.1, 1.25])
    prior = Gaussian(np.zeros(3), np.eye(3))
    s_b = Stream([Measurement(float(i), "baro", [zi]) for i, zi in enumerate(z)])
    s_p = Stream([Measurement(float(i), "baro", [zi - 0.7]) for i, zi in enumerate(z)])
    r_b = run_filter(KalmanFilter(), StateSpaceModel(motion, {"baro": biased}), prior, s_b)
    r_p = run_filter(KalmanFilter(), StateSpaceModel(motion, {"baro": plain}), prior, s_p)
    np.testing.assert_allclose(r_b.mean, r_p.mean, atol=1e-12)
    np.testing.assert_allclose(r_b.cov, r_p.cov, atol=1e-12)
