"""The compiled error-state EKF backend (``roboloc.filters.backends.eskf``).

Independent answer: the reference :class:`ErrorStateEKF` stepped in Python through
``run_filter(..., backend="reference")`` on the same schedule. The logs are simulated from the
models' own sample functions: a truth trajectory drawn with ``Inertial3D.sample`` under a
commanded 100 Hz IMU, and ~400 Hz TDOA (``Tdoa3D.sample``) of 8 anchor pairs taken at the truth
propagated to each measurement time; one measurement is an outlier (gated) and one is NaN
(skipped).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from roboloc.core.belief import Gaussian, ParticleSet
from roboloc.core.model import StateSpaceModel
from roboloc.core.stream import Stream
from roboloc.errors import ConfigError, ModelError, NumericalError, ShapeError
from roboloc.filters.backends import select_backend
from roboloc.filters.ekf import ExtendedKalmanFilter
from roboloc.filters.eskf import ErrorStateEKF
from roboloc.filters.robust import StudentT
from roboloc.filters.run import run_filter
from roboloc.models import Barometer, FunctionSensor, PositionFix
from roboloc.models.augment import BiasedTdoa, GaussMarkovBiasMotion
from roboloc.models.inertial3d import GRAVITY, Inertial3D, Tdoa3D
from roboloc.models.noise import Gaussian1D

ANCHORS = np.array(
    [
        [-3, -3, 0.2],
        [3, -3, 2.8],
        [3, 3, 0.2],
        [-3, 3, 2.8],
        [0, -3.5, 1.5],
        [0, 3.5, 0.3],
        [-3.5, 0, 2.6],
        [3.5, 0, 0.4],
    ],
    float,
)
LEVER = np.array([0.01, -0.02, 0.09])
NAMES = [f"tdoa/{i}" for i in range(8)]
GATES = {nm: 0.999 for nm in NAMES}
NAN_AT, OUTLIER_AT = 7, 50


def _model(
    bias: bool = True, error_state: bool = True, gyro_noise: float = 0.005, extra: bool = False
) -> StateSpaceModel:
    """Inertial3D + 8 Tdoa3D (+ a barometer and a 3-D position fix with ``extra``)."""
    motion = Inertial3D(
        0.05, gyro_noise, 1e-3, 1e-4, bias=bias, error_state=error_state, substeps=2
    )
    sensors: dict[str, Any] = {
        nm: Tdoa3D(
            ANCHORS[i],
            ANCHORS[(i + 3) % 8],
            LEVER,
            Gaussian1D(0.05, 0.01 * (i % 2)),
            motion.dim,
            error_state=error_state,
        )
        for i, nm in enumerate(NAMES)
    }
    if extra:
        sensors["baro"] = Barometer(motion.dim, 2, Gaussian1D(0.1, 0.05))
        sensors["qr"] = PositionFix(motion.dim, dims=3, sigma=0.05)
    return StateSpaceModel(motion, sensors, frozenset({"imu"}))


def _flight(
    model: StateSpaceModel,
    duration: float,
    phi0: tuple[float, float, float],
    seed: int,
    yaw_rate: float = 0.3,
    yaw_error: float = 0.02,
) -> tuple[Gaussian, Stream, np.ndarray]:
    """Truth from ``Inertial3D.sample``, each measurement from its sensor's ``sample`` at the
    truth carried to its time (400 Hz TDOA; 50 Hz barometer, 5 Hz position fix when the model
    has them); (prior, stream, u0)."""
    rng = np.random.default_rng(seed)
    motion = model.motion
    n = motion.dim
    dt = 0.01
    tu = np.arange(0.0, duration, dt)
    u = np.column_stack(
        [
            0.3 * np.sin(0.7 * tu),
            0.2 * np.cos(0.5 * tu),
            GRAVITY + 0.1 * np.sin(tu),
            0.05 * np.sin(0.9 * tu),
            -0.04 * np.cos(0.6 * tu),
            np.full(tu.size, yaw_rate),
        ]
    )
    x = np.zeros(n)
    x[2] = 1.0
    x[6:9] = phi0
    if motion.bias:
        x[9:15] = [0.05, -0.03, 0.02, 0.003, -0.002, 0.001]
    xs = [x]
    for k in range(tu.size - 1):
        x = motion.sample(x, u[k], dt, rng)
        xs.append(x)
    tz = np.arange(0.5 / 400.0, duration - dt, 1.0 / 400.0)
    names = [NAMES[j % 8] for j in range(tz.size)]
    for nm, rate, off in (("baro", 50.0, 0.0031), ("qr", 5.0, 0.0057)):
        if nm in model.sensors:
            te = np.arange(off, duration - dt, 1.0 / rate)
            tz = np.r_[tz, te]
            names += [nm] * te.size
    Z = np.full((tu.size + tz.size, 6), np.nan)
    width = np.r_[np.full(tu.size, 6), np.zeros(tz.size, dtype=int)]
    for j, (t, nm) in enumerate(zip(tz, names, strict=True)):
        k = int(np.floor(t / dt))
        xt = motion.sample(xs[k], u[k], t - tu[k], rng)
        z = model.sensors[nm].sample(xt, rng)
        Z[tu.size + j, : z.size] = z
        width[tu.size + j] = z.size
    Z[tu.size + NAN_AT, 0] = np.nan
    Z[tu.size + OUTLIER_AT, 0] += 3.0
    Z[: tu.size] = u
    t_all = np.r_[tu, tz]
    s_all = np.asarray(["imu"] * tu.size + names)
    o = np.argsort(t_all, kind="stable")
    stream = Stream.from_arrays(t_all[o], s_all[o], Z[o], width=width[o])
    x0 = xs[0].copy()
    x0[:3] += 0.1
    x0[6:9] += [0.02, 0.02, yaw_error]
    if motion.bias:
        x0[9:15] = 0.0
    sd = np.r_[[0.2] * 3, [0.1] * 3, [0.05] * 3, [0.1] * 3, [0.01] * 3][:n]
    return Gaussian(x0, np.diag(sd**2)), stream, u[0]


#: case -> (bias states, gyro noise density rad/s/sqrt(Hz), true initial attitude rad,
#: duration s, commanded yaw rate rad/s, prior yaw error rad, barometer + position fix)
#: ("Student-t": the same flight as "15-state" with the robust update on the TDOA)
CASES: dict[str, tuple[bool, float, tuple[float, float, float], float, float, float, bool]] = {
    "Student-t": (True, 0.005, (0.02, -0.03, 0.4), 2.0, 0.3, 0.02, False),
    "15-state": (True, 0.005, (0.02, -0.03, 0.4), 2.0, 0.3, 0.02, False),
    "9-state": (False, 0.005, (0.02, -0.03, 0.4), 1.0, 0.3, 0.02, False),
    "15-state + barometer + position fix": (True, 0.005, (0.02, -0.03, 0.4), 1.0, 0.3, 0.02, True),
    # A half turn about z stays a half turn under roll / pitch, where Log wraps phi to -phi.
    # The yaw is held there (the commanded rate cancels the true gyro bias, a quiet gyro).
    "yaw near a half turn": (True, 1e-5, (0.0, 0.0, np.pi - 2e-4), 1.0, 0.001, 0.0, False),
}


@pytest.fixture(scope="module", params=sorted(CASES))
def pair(request: Any) -> tuple[str, Any, Any]:
    bias, gyro_noise, phi0, duration, yaw_rate, yaw_error, extra = CASES[request.param]
    model = _model(bias, gyro_noise=gyro_noise, extra=extra)
    prior, stream, u0 = _flight(model, duration, phi0, 1, yaw_rate, yaw_error)
    kw: dict[str, Any] = dict(u0=u0, on_nan="skip", gate_prob=GATES)
    robust = {"tdoa": StudentT(4.0, 10)} if request.param == "Student-t" else None
    ref = run_filter(ErrorStateEKF(robust=robust), model, prior, stream, backend="reference", **kw)
    fast = run_filter(ErrorStateEKF(robust=robust), model, prior, stream, backend="compiled", **kw)
    return str(request.param), ref, fast


def test_compiled_equals_reference(pair: tuple[str, Any, Any]) -> None:
    case, ref, fast = pair
    assert ref.backend == "reference" and fast.backend == "eskf" and fast.backend_reason == ""
    assert fast.filter_name == ref.filter_name == "ErrorStateEKF"
    np.testing.assert_array_equal(fast.t, ref.t)
    for f in ("mean", "cov", "mean_pred", "cov_pred", "cross"):
        a, b = getattr(fast, f), getattr(ref, f)
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9, equal_nan=True, err_msg=f)
    assert list(fast.traces) == list(ref.traces)
    for nm, tr in ref.traces.items():
        tf = fast.traces[nm]
        np.testing.assert_array_equal(tf.t, tr.t)
        np.testing.assert_array_equal(tf.row, tr.row)
        np.testing.assert_array_equal(tf.accepted, tr.accepted)
        for f in ("innovation", "S", "nis", "loglik"):
            np.testing.assert_allclose(
                getattr(tf, f), getattr(tr, f), rtol=1e-9, atol=1e-9, err_msg=f"{nm} {f}"
            )
    # the NaN was skipped and the outlier gated, on both paths
    assert fast.n_skipped == ref.n_skipped == {NAMES[NAN_AT % 8]: 1}
    assert fast.n_gated == ref.n_gated
    assert sum(fast.n_gated.values()) >= 1
    # the updates corrected the attitude (the injection ran) and the covariance stays PD
    assert np.abs(fast.mean[:, 6:9] - fast.mean_pred[:, 6:9]).max() > 1e-6
    assert np.all(np.linalg.eigvalsh(fast.cov[-1]) > 0)
    if "position fix" in case:  # sensors through the shared compiled blocks, m = 1 and 3
        assert fast.traces["qr"].innovation.shape[1] == 3 and fast.traces["baro"].nis.size > 0
    if case == "Student-t":  # the robust weights changed the estimate (not a plain run)
        bias, gyro_noise, phi0, duration, yaw_rate, yaw_error, _ = CASES[case]
        model = _model(bias, gyro_noise=gyro_noise)
        prior, stream, u0 = _flight(model, duration, phi0, 1, yaw_rate, yaw_error)
        plain = run_filter(
            ErrorStateEKF(), model, prior, stream, u0=u0, on_nan="skip", gate_prob=GATES
        )
        assert np.abs(plain.mean - fast.mean).max() > 1e-4
    if case == "yaw near a half turn":  # every epoch within 1e-3 rad of a half turn
        angle = np.linalg.norm(ref.mean[:, 6:9], axis=1)
        assert np.all(angle > np.pi - 1e-3)


def _consider_model(model: StateSpaceModel) -> StateSpaceModel:
    """``model`` with one Gauss-Markov bias state per TDOA sensor (``BiasedTdoa``): the
    consider states of ``bias.uwb_tdoa = "consider"``."""
    base = model.motion
    k = len(NAMES)
    gm = GaussMarkovBiasMotion(base, tuple(0.3 + 0.1 * j for j in range(k)), (0.08,) * k)
    sensors: dict[str, Any] = {
        nm: BiasedTdoa(model.sensors[nm], base.dim + j, gm.dim) for j, nm in enumerate(NAMES)
    }
    return StateSpaceModel(gm, sensors, frozenset({"imu"}))


def _consider_prior(prior0: Gaussian, model: StateSpaceModel) -> Gaussian:
    """``prior0`` of the base state with the consider biases at their stationary N(0, s^2)."""
    n0, n = prior0.dim, model.motion.dim
    cov = np.zeros((n, n))
    cov[:n0, :n0] = prior0.cov
    cov[n0:, n0:] = np.diag(np.asarray(model.motion.sigmas) ** 2)
    return Gaussian(np.r_[prior0.mean, np.zeros(n - n0)], cov)


@pytest.mark.parametrize("robust", [False, True])
def test_consider_analysis_compiled_equals_reference(robust: bool) -> None:
    """The consider covariance analysis (``consider_mode = "analysis"``, the UTIL flight's
    default) through the compiled backend: the same mean, actual error covariance, traces and
    gating as the reference, with and without the Student-t update; and the estimate is the
    plain filter's (the analysis changes the covariance only)."""
    base_model = _model()
    prior0, stream, u0 = _flight(base_model, 2.0, (0.02, -0.03, 0.4), 3)
    model = _consider_model(base_model)
    n0, n = base_model.motion.dim, model.motion.dim
    prior = _consider_prior(prior0, model)
    rob = {"tdoa": StudentT(4.0, 10)} if robust else None
    filt = ErrorStateEKF(consider=(n0, n), consider_mode="analysis", robust=rob)
    kw: dict[str, Any] = dict(u0=u0, on_nan="skip", gate_prob=GATES)
    assert select_backend(filt, model, prior, "auto").name == "eskf"
    ref = run_filter(filt, model, prior, stream, backend="reference", **kw)
    fast = run_filter(filt, model, prior, stream, backend="compiled", **kw)
    assert ref.backend == "reference" and fast.backend == "eskf"
    for f in ("mean", "cov", "mean_pred", "cov_pred", "cross"):
        np.testing.assert_allclose(
            getattr(fast, f), getattr(ref, f), rtol=1e-9, atol=1e-9, equal_nan=True, err_msg=f
        )
    for nm, tr in ref.traces.items():
        tf = fast.traces[nm]
        np.testing.assert_array_equal(tf.accepted, tr.accepted)
        for f in ("innovation", "S", "nis", "loglik"):
            np.testing.assert_allclose(getattr(tf, f), getattr(tr, f), rtol=1e-9, atol=1e-9)
    assert fast.n_gated == ref.n_gated and sum(fast.n_gated.values()) >= 1
    plain = run_filter(ErrorStateEKF(robust=rob), base_model, prior0, stream, **kw)
    np.testing.assert_allclose(fast.mean[:, :n0], plain.mean, rtol=0, atol=1e-9)
    # the actual error covariance is larger than the plain filter's where the biases enter
    assert np.trace(fast.cov[-1, :3, :3]) > np.trace(plain.cov[-1, :3, :3]) * 1.01
    np.testing.assert_array_equal(fast.mean[:, n0:], 0.0)  # consider means stay at 0
    schmidt = ErrorStateEKF(consider=(n0, n))
    why = select_backend(schmidt, model, prior, "auto").reason
    assert "consider_mode='schmidt'" in why


def test_reasons_for_everything_else() -> None:
    model = _model()
    prior = Gaussian(np.zeros(15), np.eye(15))
    c = select_backend(ErrorStateEKF(), model, prior, "auto")
    assert c.name == "eskf" and c.reason == ""
    # the plain EKF on the error-state model (no injection or reset): the Gaussian backend's
    # local-error blocks, as the reference EKF on that model; the eskf backend is not asked
    c = select_backend(ExtendedKalmanFilter(), model, prior, "auto")
    assert c.name == "reference" and "sensor 'tdoa/0' (Tdoa3D) has no compiled form" in c.reason
    c = select_backend(ErrorStateEKF(), _model(error_state=False), prior, "auto")
    assert c.name == "reference" and "Inertial3D(error_state=False)" in c.reason
    odd = StateSpaceModel(
        model.motion,
        {**model.sensors, "t/x": Tdoa3D(ANCHORS[0], ANCHORS[1], error_state=False)},
        frozenset({"imu"}),
    )
    c = select_backend(ErrorStateEKF(), odd, prior, "auto")
    assert "sensor 't/x' (Tdoa3D(error_state=False))" in c.reason
    fs = StateSpaceModel(
        model.motion,
        {**model.sensors, "f": FunctionSensor(lambda x: x[..., :1], 1, [[1.0]])},
        frozenset({"imu"}),
    )
    c = select_backend(ErrorStateEKF(), fs, prior, "auto")
    assert "sensor 'f' (FunctionSensor) has no compiled form" in c.reason
    c = select_backend(ErrorStateEKF(attitude=(3, 6)), model, prior, "auto")
    assert "attitude=(3, 6)" in c.reason
    c = select_backend(ErrorStateEKF(), model, Gaussian(np.zeros(9), np.eye(9)), "auto")
    assert "prior has dimension 9" in c.reason
    ps = ParticleSet(np.zeros((4, 15)), np.full(4, -np.log(4.0)))
    c = select_backend(ErrorStateEKF(), model, ps, "auto")
    assert "prior ParticleSet is not a Gaussian" in c.reason
    with pytest.raises(ConfigError, match=r"backend='compiled': .*error_state=False"):
        select_backend(ErrorStateEKF(), odd, prior, "compiled")


def _errors_of(model: StateSpaceModel, prior: Any, stream: Stream, **kw: Any) -> list[str]:
    out = []
    for backend in ("reference", "compiled"):
        with pytest.raises((ModelError, ShapeError)) as exc:
            run_filter(ErrorStateEKF(), model, prior, stream, backend=backend, **kw)
        out.append(f"{type(exc.value).__name__}: {exc.value}")
    return out


def test_control_errors_match_the_reference() -> None:
    model = _model()
    prior = Gaussian(np.r_[0.0, 0.0, 1.0, np.zeros(12)], 0.01 * np.eye(15))
    z = np.array([[0.1], [0.2]])
    stream = Stream.merge({"tdoa/0": (np.array([0.0, 0.01]), z)})
    ref, fast = _errors_of(model, prior, stream)  # no control before a prediction
    assert ref == fast and "ModelError: u: Inertial3D needs the IMU control" in ref
    bad = Stream.merge(
        {"imu": (np.array([0.0]), np.ones((1, 3))), "tdoa/0": (np.array([0.01]), z[:1])}
    )
    ref, fast = _errors_of(model, prior, bad, u0=np.r_[0, 0, GRAVITY, 0, 0, 0])
    assert ref == fast and "ShapeError: u: expected [f_b (3), omega_b (3)]" in ref


def test_numerical_failure_names_the_stream_position() -> None:
    """A prior so wide that S = H P H^T + R is lost to cancellation: both paths raise the
    reference's NumericalError prefixed with the measurement's stream position (the position
    itself is round-off dependent at this conditioning, so only the form is compared)."""
    model = _model()
    prior, stream, u0 = _flight(model, 0.3, (0.02, -0.03, 0.4), 1)
    bad = Gaussian(prior.mean, 1e200 * np.eye(15))
    pattern = (
        r"^stream position \d+ \(sensor 'tdoa/\d', t=\d+\.\d{6} s\): z: innovation covariance S "
        r"is not positive definite \(smallest eigenvalue .*\); check R and the predicted"
    )
    for backend in ("reference", "compiled"):
        with pytest.raises(NumericalError, match=pattern):
            run_filter(ErrorStateEKF(), model, bad, stream, backend=backend, u0=u0, on_nan="skip")
