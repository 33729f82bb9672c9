"""EKF and UKF: against FilterPy step by step, against the KF on linear models, and on angles.

The nonlinear system is a 2-D constant-velocity (or quadratic-drag) target ranged from 4
anchors. FilterPy's ``ExtendedKalmanFilter`` (with ``predict_x`` overridden for the nonlinear
motion) and ``UnscentedKalmanFilter`` with ``MerweScaledSigmaPoints`` are the independent
answers; before each FilterPy UKF update its ``sigmas_f`` are redrawn from (x, P), the
textbook form roboloc uses (see the ``roboloc.filters.ukf`` module docstring).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter as FpEKF
from filterpy.kalman import MerweScaledSigmaPoints
from filterpy.kalman import UnscentedKalmanFilter as FpUKF

from roboloc.core import Gaussian, Measurement, StateSpaceModel, Stream
from roboloc.errors import ConfigError, ShapeError
from roboloc.filters.ekf import ExtendedKalmanFilter
from roboloc.filters.kalman import KalmanFilter
from roboloc.filters.run import run_filter
from roboloc.filters.ukf import UnscentedKalmanFilter
from roboloc.models.base import FunctionMotion, FunctionSensor, LinearMotion, LinearSensor

TOL = {"rtol": 1e-8, "atol": 1e-8}
ANCHORS = np.array([[0.0, 0.0], [20.0, 0.0], [20.0, 15.0], [0.0, 15.0]])
DRAG = 0.05  # 1/m, quadratic drag coefficient


def cv_matrices(dt: float, q: float = 0.1):
    F = np.eye(4)
    F[0, 2] = F[1, 3] = dt
    Q = q * np.array(
        [
            [dt**3 / 3, 0, dt**2 / 2, 0],
            [0, dt**3 / 3, 0, dt**2 / 2],
            [dt**2 / 2, 0, dt, 0],
            [0, dt**2 / 2, 0, dt],
        ]
    )
    return F, Q


def range_sensor(anchors: np.ndarray, sigma: float = 0.3) -> FunctionSensor:
    """Ranges (m) from the position x[:2] to each anchor, analytic Jacobian."""

    def hx(x):
        return np.linalg.norm(np.asarray(x)[..., None, :2] - anchors, axis=-1)

    def jac(x):
        d = np.asarray(x)[:2] - anchors
        J = np.zeros((len(anchors), 4))
        J[:, :2] = d / np.linalg.norm(d, axis=-1)[:, None]
        return J

    return FunctionSensor(hx, len(anchors), sigma**2 * np.eye(len(anchors)), jac)


def drag_f(x, u, dt):
    x = np.asarray(x, dtype=np.float64)
    p, v = x[..., :2], x[..., 2:]
    speed = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.concatenate([p + v * dt, v - DRAG * dt * speed * v], axis=-1)


def drag_jac(x, u, dt):
    v = np.asarray(x)[2:]
    s = np.linalg.norm(v)
    J = np.eye(4)
    J[:2, 2:] = dt * np.eye(2)
    J[2:, 2:] = np.eye(2) - DRAG * dt * (s * np.eye(2) + np.outer(v, v) / s)
    return J


def scenario(seed: int, nonlinear_motion: bool, T: int = 30, dt: float = 0.5):
    """Model, stream (ranges every epoch, an x-position fix every 3rd), prior and truth."""
    rng = np.random.default_rng(seed)
    F, Q = cv_matrices(dt)
    motion = FunctionMotion(drag_f, 4, Q, drag_jac) if nonlinear_motion else LinearMotion(F, Q)
    rs = range_sensor(ANCHORS)
    pos = LinearSensor([[1.0, 0.0, 0.0, 0.0]], [[0.2**2]])
    x = np.array([3.0, 4.0, 1.0, 0.5])
    truth, zr, zp = np.empty((T, 4)), np.empty((T, 4)), np.empty((T, 1))
    for k in range(T):
        x = motion.sample(x[None], None, dt, rng)[0]
        truth[k] = x
        zr[k] = rs.sample(x, rng)
        zp[k] = pos.sample(x, rng)
    times = dt * np.arange(1, T + 1)
    every = slice(None, None, 3)
    stream = Stream.merge({"range": (times, zr), "pos": (times[every], zp[every])})
    model = StateSpaceModel(motion, {"range": rs, "pos": pos})
    prior = Gaussian([3.2, 3.7, 0.8, 0.6], np.diag([1.0, 1.0, 0.3, 0.3]))
    return model, stream, prior, dict(dt=dt, F=F, Q=Q, zr=zr, zp=zp, T=T, every=every)


# --------------------------------------------------------------------------------------------
# FilterPy EKF
# --------------------------------------------------------------------------------------------


class _DragEKF(FpEKF):
    dt = 0.5

    def predict_x(self, u=0):
        self.x = drag_f(self.x, None, self.dt)


@pytest.mark.parametrize("nonlinear_motion", [False, True], ids=["cv", "drag"])
def test_ekf_matches_filterpy_step_by_step(nonlinear_motion):
    model, stream, prior, s = scenario(1, nonlinear_motion)
    res = run_filter(ExtendedKalmanFilter(), model, prior, stream, t0=0.0)
    rs, pos = model.sensors["range"], model.sensors["pos"]
    fp = (_DragEKF if nonlinear_motion else FpEKF)(dim_x=4, dim_z=4)
    fp.x, fp.P, fp.Q = prior.mean.copy(), prior.cov.copy(), s["Q"]
    fp.F = s["F"]
    pos_rows = set(range(s["T"])[s["every"]])
    for i in range(s["T"]):
        if nonlinear_motion:
            fp.F = drag_jac(fp.x, None, s["dt"])
        fp.predict()
        np.testing.assert_allclose(res.mean_pred[i], fp.x, **TOL)
        np.testing.assert_allclose(res.cov_pred[i], fp.P, **TOL)
        fp.update(s["zr"][i], rs.jac, rs.h, R=rs.R())
        np.testing.assert_allclose(res.traces["range"].innovation[i], fp.y, **TOL)
        np.testing.assert_allclose(res.traces["range"].S[i], fp.S, **TOL)
        if i in pos_rows:
            fp.update(s["zp"][i], pos.H, pos.h, R=pos.R())
        np.testing.assert_allclose(res.mean[i], fp.x, **TOL)
        np.testing.assert_allclose(res.cov[i], fp.P, **TOL)


# --------------------------------------------------------------------------------------------
# FilterPy UKF
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("nonlinear_motion", "alpha", "beta", "kappa"),
    [(False, 1.0, 2.0, 0.0), (True, 1.0, 2.0, 0.0), (True, 0.5, 2.0, -1.0), (False, 0.3, 0.0, 1.0)],
)
def test_ukf_matches_filterpy_step_by_step(nonlinear_motion, alpha, beta, kappa):
    model, stream, prior, s = scenario(2, nonlinear_motion)
    ukf = UnscentedKalmanFilter(alpha=alpha, beta=beta, kappa=kappa)
    res = run_filter(ukf, model, prior, stream, t0=0.0)
    rs, pos = model.sensors["range"], model.sensors["pos"]
    points = MerweScaledSigmaPoints(4, alpha=alpha, beta=beta, kappa=kappa)
    motion = model.motion
    fp = FpUKF(
        dim_x=4, dim_z=4, dt=s["dt"], hx=rs.h, fx=lambda x, dt: motion.f(x, None, dt), points=points
    )
    fp.x, fp.P, fp.Q = prior.mean.copy(), prior.cov.copy(), s["Q"]
    pos_rows = set(range(s["T"])[s["every"]])
    for i in range(s["T"]):
        fp.predict()
        np.testing.assert_allclose(res.mean_pred[i], fp.x, **TOL)
        np.testing.assert_allclose(res.cov_pred[i], fp.P, **TOL)
        fp.sigmas_f = points.sigma_points(fp.x, fp.P)
        fp.update(s["zr"][i], R=rs.R())
        np.testing.assert_allclose(res.traces["range"].innovation[i], fp.y, **TOL)
        np.testing.assert_allclose(res.traces["range"].S[i], fp.S, **TOL)
        if i in pos_rows:
            fp.sigmas_f = points.sigma_points(fp.x, fp.P)
            fp.update(s["zp"][i], R=pos.R(), hx=pos.h)
        np.testing.assert_allclose(res.mean[i], fp.x, **TOL)
        np.testing.assert_allclose(res.cov[i], fp.P, **TOL)


@pytest.mark.parametrize(
    ("alpha", "beta", "kappa"), [(1.0, 2.0, 0.0), (1e-3, 2.0, 0.0), (0.5, 0, 2)]
)
def test_sigma_points_and_weights_match_filterpy(alpha, beta, kappa):
    rng = np.random.default_rng(4)
    n = 5
    A = rng.standard_normal((n, n))
    P, m = A @ A.T + 0.1 * np.eye(n), rng.standard_normal(n)
    ukf = UnscentedKalmanFilter(alpha=alpha, beta=beta, kappa=kappa)
    ref = MerweScaledSigmaPoints(n, alpha=alpha, beta=beta, kappa=kappa)
    Wm, Wc, _ = ukf.weights(n)
    np.testing.assert_allclose(
        ukf.sigma_points(m, P), ref.sigma_points(m, P), rtol=1e-12, atol=1e-12
    )
    np.testing.assert_allclose(Wm, ref.Wm, rtol=1e-9)
    np.testing.assert_allclose(Wc, ref.Wc, rtol=1e-9)
    # the sigma points reproduce the moments they were drawn from
    X = ukf.sigma_points(m, P)
    np.testing.assert_allclose(Wm @ X, m, atol=1e-8)
    np.testing.assert_allclose((X - m).T @ (Wc[:, None] * (X - m)), P, atol=1e-6)


# --------------------------------------------------------------------------------------------
# EKF / UKF on linear models equal the KF
# --------------------------------------------------------------------------------------------


def _random_linear(seed: int):
    rng = np.random.default_rng(seed)
    n, m, k = int(rng.integers(1, 7)), int(rng.integers(1, 5)), int(rng.integers(1, 3))
    A = rng.standard_normal((n, n))
    F = np.eye(n) + 0.3 * A / max(1.0, float(np.max(np.abs(np.linalg.eigvals(A)))))
    Bq = rng.standard_normal((n, n))
    Q = 0.1 * (Bq @ Bq.T / n + 0.1 * np.eye(n))
    H = rng.standard_normal((m, n))
    Br = rng.standard_normal((m, m))
    R = 0.5 * (Br @ Br.T / m + 0.1 * np.eye(m))
    B = rng.standard_normal((n, k))
    T = 25
    times = np.arange(1.0, T + 1)
    z = rng.standard_normal((T, m)) * 2.0
    u = rng.standard_normal((T, k))
    model = StateSpaceModel(LinearMotion(F, Q, B), {"z": LinearSensor(H, R)}, controls={"u"})
    stream = Stream.merge({"z": (times, z), "u": (times, u)})
    P0 = np.eye(n) * 2.0
    return model, stream, Gaussian(rng.standard_normal(n), P0)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize(
    "filt",
    [
        ExtendedKalmanFilter(),
        UnscentedKalmanFilter(),
        UnscentedKalmanFilter(alpha=1e-2, beta=2.0, kappa=1.0),
    ],
    ids=["ekf", "ukf", "ukf-small-alpha"],
)
def test_ekf_ukf_equal_kf_on_linear_models(filt, seed):
    model, stream, prior = _random_linear(300 + seed)
    ref = run_filter(
        KalmanFilter(), model, prior, stream, t0=0.0, u0=np.zeros(model.motion.B_mat.shape[1])
    )
    res = run_filter(filt, model, prior, stream, t0=0.0, u0=np.zeros(model.motion.B_mat.shape[1]))
    for name in ("mean", "cov", "mean_pred", "cov_pred", "cross"):
        np.testing.assert_allclose(
            getattr(res, name)[1:], getattr(ref, name)[1:], rtol=1e-9, atol=1e-9
        )
    np.testing.assert_allclose(res.traces["z"].loglik, ref.traces["z"].loglik, rtol=1e-9, atol=1e-9)


def test_ukf_from_singular_prior_equals_kf():
    """A PSD but singular covariance (one state known exactly) still gives valid sigma points."""
    F, Q = cv_matrices(0.5)
    model = StateSpaceModel(
        LinearMotion(F, Q), {"pos": LinearSensor(np.eye(4)[:2], 0.1 * np.eye(2))}
    )
    prior = Gaussian([1.0, 2.0, 0.3, -0.2], np.diag([1.0, 0.5, 0.0, 0.2]))
    for filt in (UnscentedKalmanFilter(), UnscentedKalmanFilter(alpha=0.1)):
        pred, cross = filt.predict(prior, model.motion, None, 0.5)
        ref, ref_cross = KalmanFilter().predict(prior, model.motion, None, 0.5)
        np.testing.assert_allclose(pred.mean, ref.mean, atol=1e-12)
        np.testing.assert_allclose(pred.cov, ref.cov, atol=1e-12)
        np.testing.assert_allclose(cross, ref_cross, atol=1e-12)
        post, _ = filt.update(prior, model.sensors["pos"], np.array([1.1, 1.9]))
        ref_post, _ = KalmanFilter().update(prior, model.sensors["pos"], np.array([1.1, 1.9]))
        np.testing.assert_allclose(post.mean, ref_post.mean, atol=1e-12)
        np.testing.assert_allclose(post.cov, ref_post.cov, atol=1e-12)


def test_ekf_numeric_jacobian_agrees_with_analytic():
    model, stream, prior, _ = scenario(3, nonlinear_motion=True)
    a = run_filter(ExtendedKalmanFilter(jacobian="analytic"), model, prior, stream, t0=0.0)
    b = run_filter(ExtendedKalmanFilter(jacobian="numeric"), model, prior, stream, t0=0.0)
    np.testing.assert_allclose(b.mean, a.mean, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(b.cov, a.cov, rtol=1e-6, atol=1e-8)
    assert not np.allclose(a.mean[0], a.mean_pred[0])  # the updates did something


@dataclass(frozen=True)
class _NoJacobians:
    """Wraps a model; ``F`` / ``H`` raise NotImplementedError (EKF must fall back)."""

    inner: object

    def __getattr__(self, name):
        if name in ("F", "H"):

            def missing(*args, **kwargs):
                raise NotImplementedError(name)

            return missing
        return getattr(self.inner, name)


def test_ekf_analytic_falls_back_to_numeric_on_not_implemented():
    model, stream, prior, _ = scenario(3, nonlinear_motion=True)
    bare = StateSpaceModel(
        _NoJacobians(model.motion), {k: _NoJacobians(v) for k, v in model.sensors.items()}
    )
    a = run_filter(ExtendedKalmanFilter(jacobian="analytic"), bare, prior, stream, t0=0.0)
    b = run_filter(ExtendedKalmanFilter(jacobian="numeric"), model, prior, stream, t0=0.0)
    np.testing.assert_allclose(a.mean, b.mean, rtol=1e-12, atol=1e-12)
    with pytest.raises(NotImplementedError):
        bare.motion.F(prior.mean, None, 1.0)


# --------------------------------------------------------------------------------------------
# angles
# --------------------------------------------------------------------------------------------


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


@dataclass(frozen=True)
class Heading:
    """1-D heading (rad) turning at ``omega`` rad/s, wrapped; noise q rad^2/s."""

    omega: float = 0.4
    q: float = 0.01
    angle_indices: tuple[int, ...] = (0,)

    dim = 1
    is_linear = False

    def f(self, x, u, dt):
        return _wrap(np.asarray(x) + self.omega * dt)

    def F(self, x, u, dt):
        return np.eye(1)

    def Q(self, x, u, dt):
        return np.array([[self.q * dt]])


@dataclass(frozen=True)
class Compass:
    """Direct heading measurement (rad) with a wrapped residual."""

    sigma: float = 0.1
    dim = 1
    is_linear = False

    def h(self, x):
        return np.asarray(x)[..., :1]

    def H(self, x):
        return np.eye(1)

    def R(self, x=None):
        return np.array([[self.sigma**2]])

    def residual(self, z, zhat):
        return _wrap(np.asarray(z) - zhat)


@pytest.mark.parametrize(
    "filt", [ExtendedKalmanFilter(), UnscentedKalmanFilter()], ids=["ekf", "ukf"]
)
def test_angles_across_the_cut_equal_the_rotated_problem(filt):
    """Heading near +-pi gives the same answer as the same problem rotated away from the cut."""
    rng = np.random.default_rng(8)
    T, dt = 20, 0.5
    theta = 2.9 + 0.4 * dt * np.arange(1, T + 1)  # crosses +pi
    z = theta + 0.1 * rng.standard_normal(T)
    times = dt * np.arange(1, T + 1)
    model = StateSpaceModel(Heading(), {"c": Compass()})
    shift = -np.pi  # rotate: headings around 0 instead of around pi
    near = run_filter(
        filt, model, Gaussian([2.9], [[0.2]]), Stream.merge({"c": (times, _wrap(z))}), t0=0.0
    )
    far = run_filter(
        filt,
        model,
        Gaussian([2.9 + shift], [[0.2]]),
        Stream.merge({"c": (times, _wrap(z + shift))}),
        t0=0.0,
    )
    np.testing.assert_allclose(_wrap(near.mean - shift - far.mean), 0.0, atol=1e-9)
    np.testing.assert_allclose(near.cov, far.cov, rtol=1e-9)
    assert np.all(np.abs(near.traces["c"].innovation) < 0.5)
    # the closed form: on this (locally linear) model the covariance is the scalar KF's
    P = 0.2
    for k in range(T):
        P = P + 0.01 * dt
        P = P - P**2 / (P + 0.01)
        assert near.cov[k, 0, 0] == pytest.approx(P, rel=1e-9)


# --------------------------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------------------------


def test_bad_options_raise_config_error_naming_the_option():
    with pytest.raises(ConfigError, match="jacobian"):
        ExtendedKalmanFilter(jacobian="complex-step")
    with pytest.raises(ConfigError, match="alpha"):
        UnscentedKalmanFilter(alpha=0.0)
    with pytest.raises(ConfigError, match="beta"):
        UnscentedKalmanFilter(beta=float("nan"))
    with pytest.raises(ConfigError, match="kappa"):
        UnscentedKalmanFilter(kappa=-4.0).weights(4)


def test_model_output_shape_errors_name_the_model_function():
    g = Gaussian(np.zeros(4), np.eye(4))
    bad_motion = FunctionMotion(lambda x, u, dt: np.asarray(x)[..., :3], 4, np.eye(4))
    with pytest.raises(ShapeError, match=r"motion\.f"):
        ExtendedKalmanFilter().predict(g, bad_motion, None, 1.0)
    with pytest.raises(ShapeError, match=r"motion\.f"):
        UnscentedKalmanFilter().predict(g, bad_motion, None, 1.0)
    rs = range_sensor(ANCHORS)
    with pytest.raises(ShapeError, match="z"):
        ExtendedKalmanFilter().update(g, rs, np.zeros(3))
    with pytest.raises(ShapeError, match="z"):
        UnscentedKalmanFilter().update(g, rs, np.zeros(5))


@pytest.mark.parametrize("make", [lambda: ExtendedKalmanFilter(), lambda: UnscentedKalmanFilter()])
def test_heading_is_wrapped_after_an_update_across_the_cut(make):
    """A heading fix just across +-pi leaves the posterior yaw in [-pi, pi) (oracle: the same
    problem solved away from the cut, then wrapped)."""
    from roboloc.core.validate import wrap_angle
    from roboloc.models.motion import Unicycle

    def wrapped_residual(z, zhat):
        return wrap_angle(np.asarray(z) - np.asarray(zhat))

    yaw_sensor = FunctionSensor(
        lambda x: x[..., 2:3], 1, [[0.05**2]], jac=lambda x: np.array([[0, 0, 1.0]])
    )
    object.__setattr__(yaw_sensor, "residual", wrapped_residual)
    motion = Unicycle(sigma_v=0.01, sigma_omega=0.01)
    model = StateSpaceModel(motion, {"yaw": yaw_sensor}, controls={"odo"})
    stream = Stream([Measurement(0.0, "odo", [0.0, 0.0]), Measurement(1.0, "yaw", [-3.10])])
    res = run_filter(make(), model, Gaussian([0.0, 0.0, 3.10], np.diag([0.1, 0.1, 0.2**2])), stream)
    yaw = res.mean[-1, 2]
    assert -np.pi <= yaw < np.pi
    # the same problem rotated by -pi/2 (no cut crossing), rotated back
    shift = -np.pi / 2
    s2 = Stream(
        [Measurement(0.0, "odo", [0.0, 0.0]), Measurement(1.0, "yaw", [-3.10 + shift + 2 * np.pi])]
    )
    r2 = run_filter(
        make(), model, Gaussian([0.0, 0.0, 3.10 + shift], np.diag([0.1, 0.1, 0.2**2])), s2
    )
    assert wrap_angle(r2.mean[-1, 2] - shift) == pytest.approx(yaw, abs=1e-9)
