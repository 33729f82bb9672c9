"""The compiled Gaussian backend equals the reference filters, and the backend registry.

Oracle: the reference path of the same loop (``run_filter(..., backend="reference")``: the
Python KF / EKF / UKF step by step). Every supported motion kind with representative sensor
sets (ranges with 2-D and 3-D anchors, per-anchor bias states, TDOA, QR + ranges, barometer +
gyro, wheel odometry, RSSI), gating, NaN skipping, mixed rates and controls is run through both
paths and compared to 1e-9 (means, covariances, predictions, cross covariances and every trace
field). The shared building blocks are also checked directly against the models' own
f / F / Q / h / H, and a property test compares both paths on random logs.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from roboloc.core import Gaussian, Measurement, StateSpaceModel, Stream
from roboloc.core.result import FilterResult
from roboloc.core.schedule import compile_stream
from roboloc.errors import ConfigError, NumericalError
from roboloc.filters.backends import BACKENDS, select_backend
from roboloc.filters.ekf import ExtendedKalmanFilter
from roboloc.filters.kalman import KalmanFilter
from roboloc.filters.robust import StudentT as RobustT
from roboloc.filters.run import run_filter
from roboloc.filters.ukf import UnscentedKalmanFilter
from roboloc.models import (
    Barometer,
    ConstantTurnRate,
    ConstantVelocity,
    DifferentialDrive,
    FunctionSensor,
    Gyro,
    InertialPlanar,
    InertialPlanarBias,
    PositionFix,
    RandomWalk,
    Rssi,
    Unicycle,
    UwbRange,
    UwbTdoa,
    WheelOdometry,
)
from roboloc.models.augment import BiasedRange, RangeBiasMotion
from roboloc.models.noise import Gaussian1D, StudentT

ATOL = 1e-9
EKF, UKF, KF = ExtendedKalmanFilter(), UnscentedKalmanFilter(), KalmanFilter()
A2 = [(0.0, 0.0), (8.0, 0.0), (8.0, 6.0), (0.0, 6.0)]
A3 = [(0.0, 0.0, 2.5), (8.0, 0.0, 0.3), (8.0, 6.0, 2.5), (0.0, 6.0, 0.3)]


# --------------------------------------------------------------------------------------------
# comparing two results
# --------------------------------------------------------------------------------------------


def assert_same(a: FilterResult, b: FilterResult, atol: float = ATOL) -> None:
    """Every array of two results equal to ``atol`` (NaN patterns exactly)."""
    for f in ("t", "mean", "cov", "mean_pred", "cov_pred", "cross"):
        x, y = getattr(a, f), getattr(b, f)
        assert x.shape == y.shape, f
        assert np.array_equal(np.isnan(x), np.isnan(y)), f
        np.testing.assert_allclose(np.nan_to_num(x), np.nan_to_num(y), rtol=0, atol=atol, err_msg=f)
    assert list(a.traces) == list(b.traces)
    for s in a.traces:
        for f in ("t", "row", "innovation", "S", "nis", "loglik", "accepted"):
            x, y = getattr(a.traces[s], f), getattr(b.traces[s], f)
            assert x.shape == y.shape and x.dtype.kind == y.dtype.kind, (s, f)
            if x.dtype.kind == "b":
                assert np.array_equal(x, y), (s, f)
            else:
                np.testing.assert_allclose(x, y, rtol=0, atol=atol, err_msg=f"{s}.{f}")
    assert a.n_skipped == b.n_skipped
    assert a.filter_name == b.filter_name


def both(filt: Any, model: Any, prior: Any, stream: Stream, **kw: Any) -> tuple[Any, Any]:
    ref = run_filter(filt, model, prior, stream, backend="reference", **kw)
    fast = run_filter(filt, model, prior, stream, backend="compiled", **kw)
    assert ref.backend == "reference" and fast.backend == "gaussian"
    return ref, fast


# --------------------------------------------------------------------------------------------
# logs: simulate a model (its own sample / h plus noise), with controls and mixed rates
# --------------------------------------------------------------------------------------------


def simulate(
    model: StateSpaceModel,
    x0: np.ndarray,
    rates: dict[str, int],
    T: int,
    dt: float,
    seed: int,
    control: tuple[str, Any] | None = None,
    noise: float = 0.05,
    nan_every: int = 0,
) -> Stream:
    """Truth x_{k+1} = f(x_k, u_k, dt) + small noise; sensor ``s`` measured every
    ``rates[s]`` epochs as h(x) + N(0, noise^2); an optional control stream (name, u(k))."""
    rng = np.random.default_rng(seed)
    x = np.array(x0, dtype=np.float64)
    ms: list[Measurement] = []
    u = None
    for k in range(T):
        t = k * dt
        if k:
            x = model.motion.f(x, u, dt) + 0.01 * rng.standard_normal(x.shape)
        for name, every in rates.items():
            if k % every == 0:
                s = model.sensors[name]
                z = np.atleast_1d(s.h(x)) + noise * rng.standard_normal(int(s.dim))
                if nan_every and (k + len(name)) % nan_every == 0:
                    z[0] = np.nan
                ms.append(Measurement(t, name, z))
        if control is not None:
            u = np.asarray(control[1](k), dtype=np.float64)
            ms.append(Measurement(t, control[0], u))
    return Stream(ms)


def prior_for(x0: Any, var: float = 0.2) -> Gaussian:
    x0 = np.asarray(x0, dtype=np.float64)
    return Gaussian(x0 + 0.1, var * np.eye(x0.shape[0]))


def ranges(n: int, anchors: Any = A2, dims: int = 2, **kw: Any) -> dict[str, Any]:
    return {
        f"uwb/{i}": UwbRange(a, state_dim=n, dims=dims, noise=Gaussian1D(0.1, 0.02 * i), **kw)
        for i, a in enumerate(anchors)
    }


def _cv2() -> tuple[StateSpaceModel, np.ndarray, dict[str, int], Any]:
    sens = {**ranges(4), "qr": PositionFix(state_dim=4, sigma=0.05)}
    m = StateSpaceModel(ConstantVelocity(2, 0.5), sens)
    rates = {**{f"uwb/{i}": 1 for i in range(4)}, "qr": 7}
    return m, np.array([3.0, 2.0, 0.4, 0.1]), rates, None


def _cv3() -> tuple[StateSpaceModel, np.ndarray, dict[str, int], Any]:
    sens = {
        **ranges(6, A3, dims=3),
        "qr": PositionFix(state_dim=6, dims=3, sigma=0.05),
        "baro": Barometer(state_dim=6, z_index=2, noise=Gaussian1D(0.2, 0.1)),
    }
    m = StateSpaceModel(ConstantVelocity(3, (0.5, 0.4, 0.1)), sens)
    rates = {**{f"uwb/{i}": 1 for i in range(4)}, "qr": 5, "baro": 2}
    return m, np.array([3.0, 2.0, 1.0, 0.3, 0.2, 0.0]), rates, None


def _rw_tag_height() -> tuple[StateSpaceModel, np.ndarray, dict[str, int], Any]:
    sens = {**ranges(2, A3, dims=2, tag_height=0.4), "qr": PositionFix(state_dim=2, sigma=0.05)}
    m = StateSpaceModel(RandomWalk(2, 0.3), sens, controls=frozenset({"vel"}))
    rates = {**{f"uwb/{i}": 2 for i in range(4)}, "qr": 3}
    return m, np.array([3.0, 2.0]), rates, ("vel", lambda k: (0.2, -0.1 + 0.01 * k))


def _unicycle() -> tuple[StateSpaceModel, np.ndarray, dict[str, int], Any]:
    m = StateSpaceModel(Unicycle(0.05, 0.02, 0.01), ranges(3), controls=frozenset({"odometry"}))
    rates = {f"uwb/{i}": 1 + i % 2 for i in range(4)}
    return m, np.array([3.0, 2.0, 3.0]), rates, ("odometry", lambda k: (0.5, 0.4))


def _diffdrive() -> tuple[StateSpaceModel, np.ndarray, dict[str, int], Any]:
    sens = {**ranges(3), "qr": PositionFix(state_dim=3, sigma=0.05)}
    m = StateSpaceModel(DifferentialDrive(0.4, 0.03, 0.01), sens, controls=frozenset({"wheels"}))
    rates = {**{f"uwb/{i}": 1 for i in range(4)}, "qr": 4}
    return m, np.array([3.0, 2.0, -3.0]), rates, ("wheels", lambda k: (0.4, 0.5 + 0.01 * k))


def _ctrv() -> tuple[StateSpaceModel, np.ndarray, dict[str, int], Any]:
    sens = {
        **ranges(5),
        "gyro": Gyro(state_dim=5, omega_index=4, noise=Gaussian1D(0.01, 0.002)),
        "odometry": WheelOdometry(5, 3, 4, Gaussian1D(0.05, 0.01), Gaussian1D(0.02)),
    }
    m = StateSpaceModel(ConstantTurnRate(0.5, 0.3, 0.01), sens)
    rates = {**{f"uwb/{i}": 2 for i in range(4)}, "gyro": 1, "odometry": 1}
    return m, np.array([3.0, 2.0, 2.9, 0.5, 0.3]), rates, None


def _inertial() -> tuple[StateSpaceModel, np.ndarray, dict[str, int], Any]:
    pairs = [(0, 1), (0, 2), (0, 3), (1, 2)]
    sens = {
        f"tdoa/{a}-{b}": UwbTdoa(A2[a], A2[b], state_dim=5, noise=Gaussian1D(0.1, 0.01))
        for a, b in pairs
    }
    m = StateSpaceModel(InertialPlanar(0.05, 0.01, 100.0), sens, controls=frozenset({"imu"}))
    rates = {nm: 1 for nm in sens}
    return m, np.array([3.0, 2.0, 0.3, 0.2, 3.1]), rates, ("imu", lambda k: (0.1, -0.05, 0.2))


def _inertial_bias() -> tuple[StateSpaceModel, np.ndarray, dict[str, int], Any]:
    sens = {**ranges(8), "qr": PositionFix(state_dim=8, sigma=0.05)}
    m = StateSpaceModel(
        InertialPlanarBias(0.05, 0.01, 100.0, 0.01, 0.001), sens, controls=frozenset({"imu"})
    )
    rates = {**{f"uwb/{i}": 1 for i in range(4)}, "qr": 5}
    x0 = np.array([3.0, 2.0, 0.3, 0.2, 1.0, 0.01, -0.02, 0.003])
    return m, x0, rates, ("imu", lambda k: (0.1, 0.05, -0.2))


def _biased_ranges() -> tuple[StateSpaceModel, np.ndarray, dict[str, int], Any]:
    motion = RangeBiasMotion(ConstantVelocity(2, 0.5), 4, 0.01)
    sens: dict[str, Any] = {
        f"uwb/{i}": BiasedRange(UwbRange(a, state_dim=4, noise=Gaussian1D(0.1)), 4 + i, 8)
        for i, a in enumerate(A2)
    }
    sens["qr"] = PositionFix(state_dim=8, sigma=0.05)
    m = StateSpaceModel(motion, sens)
    rates = {**{f"uwb/{i}": 1 for i in range(4)}, "qr": 6}
    return m, np.array([3.0, 2.0, 0.3, 0.1, 0.1, -0.05, 0.2, 0.0]), rates, None


def _biased_unicycle() -> tuple[StateSpaceModel, np.ndarray, dict[str, int], Any]:
    motion = RangeBiasMotion(Unicycle(0.05, 0.02), 4, 0.0)
    sens = {
        f"uwb/{i}": BiasedRange(UwbRange(a, state_dim=3, noise=Gaussian1D(0.1)), 3 + i, 7)
        for i, a in enumerate(A2)
    }
    m = StateSpaceModel(motion, sens, controls=frozenset({"odometry"}))
    rates = {f"uwb/{i}": 1 for i in range(4)}
    x0 = np.array([3.0, 2.0, 0.5, 0.1, -0.05, 0.2, 0.0])
    return m, x0, rates, ("odometry", lambda k: (0.3, -0.2))


def _rssi() -> tuple[StateSpaceModel, np.ndarray, dict[str, int], Any]:
    sens: dict[str, Any] = {
        f"rssi/{i}": Rssi(a, state_dim=4, noise=Gaussian1D(3.0, 0.5), d_min=0.2)
        for i, a in enumerate(A3)
    }
    sens["qr"] = PositionFix(state_dim=4, sigma=0.05)
    m = StateSpaceModel(ConstantVelocity(2, 0.5), sens)
    rates = {**{f"rssi/{i}": 1 for i in range(4)}, "qr": 3}
    return m, np.array([3.0, 2.0, 0.3, 0.1]), rates, None


def _student_ranges() -> tuple[StateSpaceModel, np.ndarray, dict[str, int], Any]:
    sens = {
        f"uwb/{i}": UwbRange(a, state_dim=4, noise=StudentT(0.1, 5.0, 0.03))
        for i, a in enumerate(A2)
    }
    m = StateSpaceModel(ConstantVelocity(2, 0.5), sens)
    return m, np.array([3.0, 2.0, 0.3, 0.1]), {f"uwb/{i}": 1 for i in range(4)}, None


CASES = {
    "cv2_ranges_qr": _cv2,
    "cv3_ranges3d_qr_baro": _cv3,
    "random_walk_tag_height_velocity": _rw_tag_height,
    "unicycle_odometry_ranges": _unicycle,
    "diffdrive_wheels_ranges_qr": _diffdrive,
    "ctrv_gyro_wheel_odometry_ranges": _ctrv,
    "inertial_imu_tdoa": _inertial,
    "inertial_bias_imu_ranges_qr": _inertial_bias,
    "biased_ranges_cv": _biased_ranges,
    "biased_ranges_unicycle": _biased_unicycle,
    "rssi_qr": _rssi,
    "student_t_ranges": _student_ranges,
}


@pytest.fixture(scope="module", params=sorted(CASES))
def case(request: Any) -> tuple[str, StateSpaceModel, Gaussian, Stream, Stream]:
    model, x0, rates, control = CASES[request.param]()
    seed = sorted(CASES).index(request.param)
    dt = 0.1
    stream = simulate(model, x0, rates, 40, dt, seed, control)
    nan_stream = simulate(model, x0, rates, 25, dt, seed + 100, control, nan_every=5)
    return request.param, model, prior_for(x0), stream, nan_stream


@pytest.mark.parametrize("filt", [EKF, UKF], ids=["ekf", "ukf"])
def test_compiled_equals_reference(case: Any, filt: Any) -> None:
    _name, model, prior, stream, _ = case
    ref, fast = both(filt, model, prior, stream)
    assert_same(ref, fast)
    # the log starts later than the prior: a first prediction over 0.05 s
    t0 = float(stream.times[0]) - 0.05
    ref, fast = both(filt, model, prior, stream, t0=t0)
    assert_same(ref, fast)
    assert np.all(np.isfinite(fast.cross[0]))


@pytest.mark.parametrize("filt", [EKF, UKF], ids=["ekf", "ukf"])
def test_gating_and_nan_skipping_equal_reference(case: Any, filt: Any) -> None:
    _name, model, prior, _, nan_stream = case
    gate = {s: 0.5 for s in list(model.sensors)[::2]}
    ref, fast = both(filt, model, prior, nan_stream, on_nan="skip", gate_prob=gate)
    assert_same(ref, fast)
    assert fast.n_skipped and sum(fast.n_skipped.values()) > 0
    assert sum(fast.n_gated.values()) > 0, "the 0.5 gates should reject some updates"


def _with_outliers(stream: Stream, every: int, size: float) -> Stream:
    """Every ``every``-th measurement (not a control) pushed by +``size`` (NLOS-like)."""
    out = []
    for i, ms in enumerate(stream):
        z = np.array(ms.z, dtype=np.float64)
        if i % every == 3 and ms.sensor not in ("imu", "odometry", "wheels", "vel"):
            z = z + size
        out.append(Measurement(ms.t, ms.sensor, z))
    return Stream(out)


ROBUST = {
    "uwb": RobustT(3.0, 8),
    "tdoa": RobustT(4.0, 5),
    "qr": RobustT(2.5, 6),
    "rssi": RobustT(5.0, 4),
    "baro": RobustT(3.0, 3),
}


@pytest.mark.parametrize("kind", ["ekf", "ukf"])
def test_robust_student_t_equals_reference(case: Any, kind: str) -> None:
    """The Student-t (VB) update on every compiled sensor kind, with NLOS-like outliers and
    a gate: both paths equal to 1e-9, and the outliers really got weights < 1."""
    _name, model, prior, stream, _ = case
    filt = (ExtendedKalmanFilter if kind == "ekf" else UnscentedKalmanFilter)(robust=ROBUST)
    bad = _with_outliers(stream, 7, 0.8)
    gate = {s: 0.9999 for s in list(model.sensors)[1::2]}
    ref, fast = both(filt, model, prior, bad, gate_prob=gate)
    assert_same(ref, fast)
    plain = run_filter(
        (ExtendedKalmanFilter if kind == "ekf" else UnscentedKalmanFilter)(),
        model,
        prior,
        bad,
        backend="compiled",
        gate_prob=gate,
    )
    assert np.max(np.abs(plain.mean - fast.mean)) > 1e-6, "the robust update changed nothing"


def test_robust_kf_equals_reference() -> None:
    model, x0, rates, _ = _cv3()
    lin = {k: s for k, s in model.sensors.items() if s.is_linear}
    m = StateSpaceModel(model.motion, lin)
    r = {k: v for k, v in rates.items() if k in lin}
    stream = _with_outliers(simulate(m, x0, r, 30, 0.1, 3), 5, 1.5)
    ref, fast = both(KalmanFilter(robust={"qr": RobustT(3.0)}), m, prior_for(x0), stream)
    assert_same(ref, fast)


def test_linear_kf_equals_reference() -> None:
    for make in (_cv2, _cv3):
        model, x0, rates, _ = make()
        lin = {k: s for k, s in model.sensors.items() if s.is_linear}
        m = StateSpaceModel(model.motion, lin)
        r = {k: v for k, v in rates.items() if k in lin}
        stream = simulate(m, x0, r, 30, 0.1, 3, nan_every=4)
        ref, fast = both(KF, m, prior_for(x0), stream, on_nan="skip", gate_prob={"qr": 0.95})
        assert_same(ref, fast)
    model, x0, rates, control = _rw_tag_height()
    m = StateSpaceModel(model.motion, {"qr": model.sensors["qr"]}, controls=frozenset({"vel"}))
    stream = simulate(m, x0, {"qr": 1}, 30, 0.2, 4, control)
    ref, fast = both(KF, m, prior_for(x0), stream, u0=(0.1, 0.1))
    assert_same(ref, fast)


def test_ukf_sigma_point_options_and_heading_wrap() -> None:
    """UKF alpha / beta / kappa and a heading that crosses +-pi (circular means)."""
    model, _, rates, control = _unicycle()
    x0 = np.array([3.0, 2.0, 3.1])
    stream = simulate(model, x0, rates, 40, 0.1, 11, control)
    # (alpha = 1e-3 makes Wm_0 ~ -1e6: both paths then agree only to the cancellation error)
    for filt in (UnscentedKalmanFilter(0.5, 2.0, 1.0), UnscentedKalmanFilter(0.3, 0.0, 0.0)):
        ref, fast = both(filt, model, prior_for(x0, 0.05), stream)
        assert_same(ref, fast)
    assert np.any(np.abs(fast.mean[:, 2]) > 3.0)
    assert np.all(fast.mean[:, 2] < math.pi) and np.all(fast.mean[:, 2] >= -math.pi)


# --------------------------------------------------------------------------------------------
# property test: random logs
# --------------------------------------------------------------------------------------------


@settings(
    max_examples=30, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow]
)
@given(
    seed=st.integers(0, 10_000),
    T=st.integers(1, 25),
    which=st.sampled_from(sorted(CASES)),
    use_ukf=st.booleans(),
    gate=st.booleans(),
)
def test_random_logs_equal_reference(
    seed: int, T: int, which: str, use_ukf: bool, gate: bool
) -> None:
    model, x0, _, control = CASES[which]()
    rng = np.random.default_rng(seed)
    names = list(model.sensors)
    ms: list[Measurement] = []
    t = 0.0
    x = x0.copy()
    for k in range(T):
        t += float(rng.choice([0.0, 0.01, 0.1, 0.37])) if k else 0.0
        for nm in rng.permutation(names)[: int(rng.integers(0, len(names) + 1))]:
            s = model.sensors[nm]
            z = np.atleast_1d(s.h(x)) + 0.1 * rng.standard_normal(int(s.dim))
            if rng.random() < 0.1:
                z[0] = np.nan
            ms.append(Measurement(t, str(nm), z))
        if control is not None and rng.random() < 0.5:
            ms.append(Measurement(t, control[0], np.asarray(control[1](k)) * rng.random()))
    if not ms:
        ms.append(Measurement(0.0, names[0], np.atleast_1d(model.sensors[names[0]].h(x))))
    stream = Stream(ms)
    filt = UKF if use_ukf else EKF
    gp = {names[0]: 0.8} if gate else None
    ref, fast = both(filt, model, prior_for(x0), stream, on_nan="skip", gate_prob=gp, t0=-0.1)
    assert_same(ref, fast)


# --------------------------------------------------------------------------------------------
# the building blocks against the models
# --------------------------------------------------------------------------------------------


def _motion_cases() -> list[tuple[Any, np.ndarray, Any]]:
    return [
        (ConstantVelocity(2, (0.5, 0.2)), np.array([1.0, 2.0, 0.3, -0.2]), np.array([0.1, 0.2])),
        (ConstantVelocity(3, 0.7), np.arange(6.0), None),
        (RandomWalk(3, 0.2), np.array([1.0, 2.0, 3.0]), np.array([0.1, 0.0, -0.1])),
        (Unicycle(0.1, 0.05, 0.02), np.array([1.0, 2.0, 3.1]), np.array([0.7, 1.5])),
        (Unicycle(0.1, 0.05), np.array([1.0, 2.0, -0.4]), np.array([0.7, 1e-4])),
        (DifferentialDrive(0.3, 0.04, 0.01), np.array([1.0, 2.0, 0.3]), np.array([0.4, 0.6])),
        (ConstantTurnRate(0.5, 0.2, 0.03), np.array([1.0, 2.0, 3.0, 0.6, 0.8]), None),
        (ConstantTurnRate(0.5, 0.2), np.array([1.0, 2.0, -3.0, 0.6, 1e-5]), None),
        (
            InertialPlanar(0.05, 0.01, 50.0),
            np.array([1.0, 2.0, 0.3, 0.2, 3.0]),
            np.array([0.2, -0.1, 0.5]),
        ),
        (
            InertialPlanarBias(0.05, 0.01, 50.0, 0.02, 0.003),
            np.array([1.0, 2.0, 0.3, 0.2, 3.0, 0.01, -0.02, 0.005]),
            np.array([0.2, -0.1, 0.5]),
        ),
        (RangeBiasMotion(ConstantVelocity(2, 0.5), 3, 0.05), np.arange(7.0) * 0.3, None),
        (
            RangeBiasMotion(Unicycle(0.1, 0.05), 2, 0.1),
            np.array([1.0, 2.0, 0.3, 0.1, 0.2]),
            np.array([0.5, 0.2]),
        ),
    ]


@pytest.mark.parametrize("i", range(12))
def test_motion_blocks_equal_models(i: int) -> None:
    from roboloc.models import _blocks as b

    motion, x, u = _motion_cases()[i]
    spec = motion.compiled_spec()
    n = motion.dim
    uu = np.zeros(max(spec.n_control, 1)) if u is None else u
    for dt in (0.0, 0.01, 0.3):
        out, F, Q = np.empty(n), np.empty((n, n)), np.empty((n, n))
        b.motion_f(spec.kind, spec.params, x, uu, dt, out)
        b.motion_F(spec.kind, spec.params, x, uu, dt, F)
        b.motion_Q(spec.kind, spec.params, x, uu, dt, Q)
        np.testing.assert_allclose(out, motion.f(x, u, dt), rtol=0, atol=1e-12)
        np.testing.assert_allclose(F, motion.F(x, u, dt), rtol=0, atol=1e-12)
        np.testing.assert_allclose(Q, motion.Q(x, u, dt), rtol=0, atol=1e-12)


def _sensor_cases() -> list[tuple[Any, np.ndarray]]:
    x4 = np.array([2.0, 1.5, 0.3, -0.2])
    x6 = np.array([2.0, 1.5, 1.1, 0.3, -0.2, 0.0])
    return [
        (UwbRange((0.0, 1.0), state_dim=4, noise=Gaussian1D(0.1, 0.05)), x4),
        (UwbRange((0.0, 1.0, 2.5), state_dim=4, tag_height=0.3), x4),
        (UwbRange((0.0, 1.0, 2.5), state_dim=6, dims=3), x6),
        (UwbRange((2.0, 1.5), state_dim=4), x4),  # at the anchor: H = 0
        (BiasedRange(UwbRange((4.0, 0.0), state_dim=4), 5, 6), np.r_[x4, 0.1, -0.3]),
        (UwbTdoa((0.0, 0.0), (5.0, 1.0), state_dim=4, noise=Gaussian1D(0.1, -0.02)), x4),
        (UwbTdoa((0.0, 0.0, 2.0), (5.0, 1.0, 0.5), state_dim=6, dims=3), x6),
        (PositionFix(state_dim=4, sigma=0.1), x4),
        (PositionFix(state_dim=6, dims=3, sigma=0.1), x6),
        (Barometer(state_dim=6, z_index=2, noise=Gaussian1D(0.3, 0.2)), x6),
        (Gyro(state_dim=4, omega_index=3, noise=Gaussian1D(0.01, 0.004)), x4),
        (WheelOdometry(4, 2, 3, Gaussian1D(0.05, 0.01), Gaussian1D(0.02, -0.01)), x4),
        (Rssi((0.0, 0.0, 2.0), state_dim=4, noise=Gaussian1D(3.0, 1.0)), x4),
        (Rssi((2.0, 1.55), state_dim=4, d_min=0.2), x4),  # clamped below d_min
    ]


@pytest.mark.parametrize("i", range(14))
def test_sensor_blocks_equal_models(i: int) -> None:
    from roboloc.models import _blocks as b

    sensor, x = _sensor_cases()[i]
    spec = sensor.compiled_spec()
    m, n = sensor.dim, x.shape[0]
    h, H = np.empty(m), np.empty((m, n))
    b.sensor_h(spec.kind, spec.params, x, h)
    b.sensor_H(spec.kind, spec.params, x, H)
    np.testing.assert_allclose(h, np.atleast_1d(sensor.h(x)), rtol=0, atol=1e-12)
    np.testing.assert_allclose(H, sensor.H(x), rtol=0, atol=1e-12)
    np.testing.assert_allclose(spec.R, sensor.R(), rtol=0, atol=0)


# --------------------------------------------------------------------------------------------
# registry, fallbacks, errors
# --------------------------------------------------------------------------------------------


def test_registry_choices_and_reasons() -> None:
    model, x0, rates, _ = _cv2()
    prior = prior_for(x0)
    assert BACKENDS == ("auto", "reference", "compiled")
    assert select_backend(EKF, model, prior, "auto").name == "gaussian"
    assert select_backend(EKF, model, prior, "reference").name == "reference"
    odd = StateSpaceModel(
        model.motion, {**model.sensors, "uwb/x": FunctionSensor(lambda x: x[..., :1], 1, [[1.0]])}
    )
    c = select_backend(EKF, odd, prior, "auto")
    assert c.name == "reference" and c.runner is None
    assert "sensor 'uwb/x' (FunctionSensor) has no compiled form" in c.reason
    with pytest.raises(
        ConfigError, match=r"backend='compiled': .*sensor 'uwb/x' \(FunctionSensor\)"
    ):
        select_backend(EKF, odd, prior, "compiled")
    with pytest.raises(ConfigError, match="backend: expected one of"):
        select_backend(EKF, model, prior, "gpu")
    c = select_backend(ExtendedKalmanFilter(jacobian="numeric"), model, prior, "auto")
    assert c.name == "reference" and "numeric" in c.reason
    stream = simulate(odd, x0, {**rates, "uwb/x": 3}, 10, 0.1, 0)
    res = run_filter(EKF, odd, prior, stream)
    assert res.backend == "reference" and "FunctionSensor" in res.backend_reason
    with pytest.raises(ConfigError, match="FunctionSensor"):
        run_filter(EKF, odd, prior, stream, backend="compiled")


def test_infinite_variance_noise_falls_back_to_the_reference_error() -> None:
    from roboloc.errors import ModelError

    sens = {"uwb/0": UwbRange((0.0, 0.0), state_dim=4, noise=StudentT(0.1, 2.0))}
    model = StateSpaceModel(ConstantVelocity(2, 0.5), sens)
    stream = Stream([Measurement(0.0, "uwb/0", np.array([1.0]))])
    c = select_backend(EKF, model, prior_for(np.zeros(4)), "auto")
    assert c.name == "reference" and "uwb/0" in c.reason
    with pytest.raises(ModelError, match="infinite variance"):
        run_filter(EKF, model, prior_for(np.zeros(4)), stream)


def test_result_records_backend_and_loads_old_files(tmp_path: Any) -> None:
    model, x0, rates, _ = _cv2()
    stream = simulate(model, x0, rates, 8, 0.1, 1)
    res = run_filter(EKF, model, prior_for(x0), stream)
    assert res.backend == "gaussian" and res.backend_reason == ""
    back = FilterResult.load(res.save(tmp_path / "r.npz"))
    assert back.backend == "gaussian" and back.backend_reason == ""
    assert_same(res, back, atol=0)
    # a file written before the backend fields existed
    import json

    data = dict(np.load(tmp_path / "r.npz"))
    meta = json.loads(str(data["meta"]))
    del meta["backend"], meta["backend_reason"]
    data["meta"] = np.array(json.dumps(meta))
    np.savez(tmp_path / "old.npz", **data)
    old = FilterResult.load(tmp_path / "old.npz")
    assert old.backend == "reference" and old.backend_reason == ""


def test_numerical_error_names_the_stream_position_on_both_paths() -> None:
    model, x0, _, _ = _cv2()
    ms = [
        Measurement(0.0, "uwb/0", np.array([3.0])),
        Measurement(0.1, "qr", np.array([3.0, 2.0])),
        Measurement(0.1, "uwb/1", np.array([1e308])),
        Measurement(0.2, "uwb/2", np.array([4.0])),
    ]
    stream = Stream(ms)
    # a huge innovation overflows the update: a non-finite posterior at position 2
    msgs = []
    for backend in ("reference", "compiled"):
        with (
            np.errstate(over="ignore", invalid="ignore"),
            pytest.raises(
                NumericalError, match=r"stream position 2 \(sensor 'uwb/1', t=0\.100000 s\)"
            ) as e,
        ):
            run_filter(EKF, model, Gaussian(x0, 1e300 * np.eye(4)), stream, backend=backend)
        msgs.append(str(e.value))
    assert msgs[0] == msgs[1]


def test_not_positive_definite_S_names_position_on_both_paths() -> None:
    bad = StateSpaceModel(
        ConstantVelocity(2, 0.5),
        {
            "qr": PositionFix(state_dim=4, sigma=0.05),
            "uwb/3": UwbRange(A2[3], state_dim=4, noise=Gaussian1D(1e-300)),
        },
    )
    # no uncertainty and the tag on the anchor (H = 0): S = R = 1e-600 underflows to 0
    prior = Gaussian(np.array([0.0, 6.0, 0.0, 0.0]), np.zeros((4, 4)))
    stream = Stream(
        [Measurement(0.5, "qr", np.array([0.0, 6.0])), Measurement(0.5, "uwb/3", np.array([0.0]))]
    )
    msgs = []
    for backend in ("reference", "compiled"):
        with pytest.raises(NumericalError, match=r"stream position 1 \(sensor 'uwb/3'") as e:
            run_filter(EKF, bad, prior, stream, t0=0.5, backend=backend)
        msgs.append(str(e.value))
    assert msgs[0] == msgs[1]
    assert "not positive definite" in msgs[0]


def test_control_shape_error_matches_model() -> None:
    from roboloc.errors import ShapeError

    model, x0, _rates, _ = _unicycle()
    stream = Stream(
        [
            Measurement(0.0, "uwb/0", np.array([3.0])),
            Measurement(0.0, "odometry", np.array([1.0, 2.0, 3.0])),
            Measurement(0.1, "uwb/1", np.array([3.0])),
        ]
    )
    for backend in ("reference", "compiled"):
        with pytest.raises(ShapeError, match=r"u: expected a control of shape \(2,\)"):
            run_filter(EKF, model, prior_for(x0), stream, backend=backend)


def test_schedule_of_a_long_stream_is_columnar() -> None:
    """10^5 measurements compile without per-measurement work in the loop: check content."""
    T = 25_000
    t = np.arange(T) * 0.1
    zr = np.random.default_rng(0).random((T, 4))
    model, _, _, _ = _cv2()
    stream = Stream.merge({f"uwb/{j}": (t, zr[:, j]) for j in range(4)})
    s = compile_stream(stream, model)
    assert s.n_epochs == T and s.upd_sensor.shape == (4 * T,)
    np.testing.assert_array_equal(s.upd_ptr, 4 * np.arange(T + 1))
    np.testing.assert_array_equal(s.upd_z[:8, 0], zr[:2].ravel())
    assert np.all(s.ctrl_row == -1)


# --------------------------------------------------------------------------------------------
# the generic linear kinds: LinearMotion / LinearSensor
# --------------------------------------------------------------------------------------------


def test_linear_kinds_equal_linear_models() -> None:
    from roboloc.models import LinearMotion, LinearSensor
    from roboloc.models import _blocks as b

    rng = np.random.default_rng(3)
    F = np.eye(3) + 0.1 * rng.standard_normal((3, 3))
    Q = np.diag([0.1, 0.2, 0.3])
    lm = LinearMotion(F, Q, B_mat=rng.standard_normal((3, 2)))
    ls = LinearSensor(rng.standard_normal((2, 3)), np.diag([0.5, 0.4]))
    ms, ss = lm.compiled_spec(), ls.compiled_spec()
    assert ms is not None
    x, u = rng.standard_normal(3), rng.standard_normal(2)
    out, Fo, Qo = np.empty(3), np.empty((3, 3)), np.empty((3, 3))
    b.motion_f(ms.kind, ms.params, x, u, 0.2, out)
    b.motion_F(ms.kind, ms.params, x, u, 0.2, Fo)
    b.motion_Q(ms.kind, ms.params, x, u, 0.2, Qo)
    np.testing.assert_allclose(out, lm.f(x, u, 0.2), rtol=0, atol=1e-12)
    np.testing.assert_allclose(Fo, lm.F(x, u, 0.2), rtol=0, atol=0)
    np.testing.assert_allclose(Qo, lm.Q(x, u, 0.2), rtol=0, atol=0)
    h, H = np.empty(2), np.empty((2, 3))
    b.sensor_h(ss.kind, ss.params, x, h)
    b.sensor_H(ss.kind, ss.params, x, H)
    np.testing.assert_allclose(h, ls.h(x), rtol=0, atol=1e-12)
    np.testing.assert_allclose(H, ls.H(x), rtol=0, atol=0)

    model = StateSpaceModel(lm, {"z": ls}, controls=frozenset({"u"}))
    ms_: list[Measurement] = []
    for k in range(30):
        ms_.append(Measurement(0.1 * k, "z", rng.standard_normal(2)))
        if k % 3 == 0:
            ms_.append(Measurement(0.1 * k, "u", rng.standard_normal(2)))
    stream = Stream(ms_)
    prior = Gaussian(np.zeros(3), np.eye(3))
    for filt in (KF, EKF, UKF):
        ref, fast = both(filt, model, prior, stream, gate_prob={"z": 0.9})
        assert_same(ref, fast)


@pytest.mark.parametrize("filt", [EKF, UKF, KF], ids=["ekf", "ukf", "kf"])
def test_keep_levels_drop_stacks_and_leave_the_rest_identical(filt: Any) -> None:
    """``keep="predicted"`` / ``"filtered"``: the dropped stacks have 0 rows on both paths,
    everything kept is bit-identical to ``keep="all"`` (which itself equals the reference)."""
    model, x0, rates, control = _biased_ranges()
    if filt is KF:  # the linear part of the constant-velocity case
        model, x0, rates, control = _cv2()
        model = StateSpaceModel(model.motion, {"qr": model.sensors["qr"]})
        rates = {"qr": 1}
    stream = simulate(model, x0, rates, 30, 0.1, 7, control, nan_every=6)
    prior = prior_for(x0)
    kw: dict[str, Any] = {"on_nan": "skip", "gate_prob": {next(iter(model.sensors)): 0.6}}
    for backend in ("compiled", "reference"):
        full = run_filter(filt, model, prior, stream, backend=backend, **kw)
        n = full.mean.shape[1]
        for keep, kept_pred in (("predicted", True), ("filtered", False)):
            part = run_filter(filt, model, prior, stream, backend=backend, keep=keep, **kw)
            assert part.backend == full.backend
            assert part.cross.shape == (0, n, n)
            for f in ("t", "mean", "cov"):
                assert getattr(part, f).tobytes() == getattr(full, f).tobytes(), (keep, f)
            if kept_pred:
                assert part.mean_pred.tobytes() == full.mean_pred.tobytes()
                assert part.cov_pred.tobytes() == full.cov_pred.tobytes()
            else:
                assert part.mean_pred.shape == (0, n) and part.cov_pred.shape == (0, n, n)
            for s in full.traces:
                for f in ("t", "row", "innovation", "S", "nis", "loglik", "accepted"):
                    a, b = getattr(part.traces[s], f), getattr(full.traces[s], f)
                    assert a.tobytes() == b.tobytes(), (keep, s, f)
    ref, fast = both(filt, model, prior, stream, **kw)
    assert_same(ref, fast)
    with pytest.raises(ConfigError, match=r"keep: expected one of .*'smoothed'"):
        run_filter(filt, model, prior, stream, keep="smoothed")
