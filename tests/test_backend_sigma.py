"""Per-measurement sigma in the compiled Gaussian kernels (``schedule.upd_rscale``, issue 12).

Update ``j``'s noise is the sensor's R times ``upd_rscale[j]`` (R_row = sigma_j^2 for a range).
Independent answers: a FilterPy EKF loop (predict, then one scalar range update per anchor
with ``R = sigma_j^2`` set for that update) on a range log whose rows have their own sigma,
to 1e-9; a constant factor per sensor against the reference filters on a model whose noise
sigma is scaled by its square root (UKF, linear KF, error-state EKF), to 1e-9; and
``upd_rscale`` all ones against a schedule without it, bit for bit, on every kernel.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest

from roboloc.core import Gaussian, StateSpaceModel, Stream
from roboloc.core.schedule import Schedule, compile_stream
from roboloc.filters.backends import eskf as eskf_backend
from roboloc.filters.backends import gaussian as gauss_backend
from roboloc.filters.ekf import ExtendedKalmanFilter
from roboloc.filters.eskf import ErrorStateEKF
from roboloc.filters.kalman import KalmanFilter
from roboloc.filters.run import gate_thresholds, run_filter
from roboloc.filters.ukf import UnscentedKalmanFilter
from roboloc.models import ConstantVelocity, UwbRange
from roboloc.models.inertial3d import Tdoa3D
from roboloc.models.noise import Gaussian1D
from test_backend_chunked import assert_identical
from test_backend_eskf import GATES as ESKF_GATES
from test_backend_eskf import _flight, _model
from test_backend_gaussian import CASES, prior_for, simulate

ATOL = 1e-9
ANCHORS = np.array([[0.0, 0.0], [6.0, 0.0], [6.0, 5.0], [0.0, 5.0]])
SIGMA = 0.1
DT = 0.1


class _WithRscale:
    """A schedule with ``upd_rscale`` (until :class:`Schedule` has the field on main)."""

    def __init__(self, sched: Schedule, rscale: np.ndarray) -> None:
        self._s = sched
        self.upd_rscale = rscale

    def __getattr__(self, name: str) -> Any:
        return getattr(self._s, name)


def with_rscale(sched: Schedule, rscale: np.ndarray) -> Any:
    if "upd_rscale" in {f.name for f in dataclasses.fields(Schedule)}:
        return dataclasses.replace(sched, upd_rscale=rscale)
    return _WithRscale(sched, rscale)


def _range_log(T: int, seed: int) -> tuple[Any, ...]:
    """A drive inside the anchors, 4 ranges per epoch, each row with its own sigma
    (0.02 .. 0.5 m) and noise of that sigma."""
    rng = np.random.default_rng(seed)
    t = np.arange(T) * DT
    pos = np.column_stack([3.0 + 2.0 * np.cos(0.1 * t), 2.5 + 1.5 * np.sin(0.13 * t)])
    d = np.linalg.norm(pos[:, None, :] - ANCHORS[None], axis=-1)
    sig = np.exp(rng.uniform(np.log(0.02), np.log(0.5), d.shape))
    zr = d + sig * rng.standard_normal(d.shape)
    names = [f"uwb/A{j + 1}" for j in range(4)]
    sensors = {
        nm: UwbRange(a, state_dim=4, noise=Gaussian1D(SIGMA))
        for nm, a in zip(names, ANCHORS, strict=True)
    }
    model = StateSpaceModel(ConstantVelocity(2, 0.5), sensors)
    stream = Stream.merge({nm: (t, zr[:, j]) for j, nm in enumerate(names)})
    prior = Gaussian(np.array([pos[0, 0], pos[0, 1], 0.0, 0.0]), np.diag([0.25, 0.25, 1.0, 1.0]))
    return model, stream, prior, zr, sig


def _run(backend: Any, filt: Any, model: Any, prior: Any, sched: Any, **kw: Any) -> Any:
    return backend.run(
        filt,
        model,
        prior,
        sched,
        rng=None,
        gates=gate_thresholds(kw.pop("gate_prob", None), model),
        t0=float(sched.t[0]),
        **kw,
    )


def _rscale_of_rows(sched: Schedule, sig: np.ndarray) -> np.ndarray:
    """upd_rscale = sigma_row^2 / R_nominal for the merged stream's updates (epoch k, anchor j
    in update order: the stream holds the 4 anchors of each epoch in sensor order)."""
    names = sched.sensor_names
    j = np.array([int(names[s].rsplit("A", 1)[1]) - 1 for s in sched.upd_sensor])
    k = sched.upd_epoch
    return sig[k, j] ** 2 / SIGMA**2


def test_ekf_equals_filterpy_with_r_per_update() -> None:
    import filterpy.kalman as fp

    T = 300
    model, stream, prior, zr, sig = _range_log(T, 1)
    sched = compile_stream(stream, model)
    assert np.array_equal(sched.upd_ptr, 4 * np.arange(T + 1))
    res = _run(
        gauss_backend,
        ExtendedKalmanFilter(),
        model,
        prior,
        with_rscale(sched, _rscale_of_rows(sched, sig)),
    )
    ekf = fp.ExtendedKalmanFilter(dim_x=4, dim_z=1)
    ekf.x, ekf.P = prior.mean.copy(), prior.cov.copy()
    ekf.F, ekf.Q = model.motion.F(None, None, DT), model.motion.Q(None, None, DT)
    sensors = list(model.sensors.values())
    order = [int(sched.sensor_names[s].rsplit("A", 1)[1]) - 1 for s in sched.upd_sensor[:4]]
    peer = np.empty((T, 4))
    peer_cov = np.empty((T, 4, 4))
    for k in range(T):
        if k:
            ekf.predict()
        for j in order:
            s = sensors[j]
            ekf.update(zr[k, j : j + 1], HJacobian=s.H, Hx=s.h, R=np.array([[sig[k, j] ** 2]]))
        peer[k], peer_cov[k] = ekf.x, ekf.P
    np.testing.assert_allclose(res.mean, peer, rtol=0, atol=ATOL)
    np.testing.assert_allclose(res.cov, peer_cov, rtol=0, atol=ATOL)
    # the recorded S is the row's: H P H^T + sigma^2
    S = np.concatenate([tr.S[:, 0, 0] for tr in res.traces.values()])
    assert S.min() > 0.02**2
    # and the per-row sigma mattered: the nominal-R run differs
    plain = _run(gauss_backend, ExtendedKalmanFilter(), model, prior, sched)
    assert np.max(np.abs(plain.mean - res.mean)) > 1e-3


def _scaled_sensor(s: Any, c: float) -> Any:
    """The sensor with its noise sigma times sqrt(c) (R times c)."""
    noise = dataclasses.replace(s.noise, sigma=s.noise.sigma * math.sqrt(c))
    return dataclasses.replace(s, noise=noise)


def _factors(names: tuple[str, ...]) -> dict[str, float]:
    return {nm: (0.25, 3.0, 0.6, 9.0, 1.7)[i % 5] for i, nm in enumerate(names)}


@pytest.mark.parametrize("kind", ["ukf", "ekf", "kf"])
def test_constant_factor_equals_scaled_noise_on_the_reference(kind: str) -> None:
    case = "cv2_ranges_qr" if kind != "kf" else "cv3_ranges3d_qr_baro"
    model, x0, rates, control = CASES[case]()
    if kind == "kf":
        model = StateSpaceModel(
            model.motion, {k: s for k, s in model.sensors.items() if s.is_linear}
        )
        rates = {k: v for k, v in rates.items() if k in model.sensors}
    stream = simulate(model, x0, rates, 40, 0.1, 3, control)
    filt = {"ukf": UnscentedKalmanFilter(), "ekf": ExtendedKalmanFilter(), "kf": KalmanFilter()}[
        kind
    ]
    sched = compile_stream(stream, model)
    fac = _factors(sched.sensor_names)
    scalar = [
        nm
        for nm in sched.sensor_names
        if int(model.sensors[nm].dim) == 1 and hasattr(model.sensors[nm], "noise")
    ]
    assert scalar, "no scalar sensor with a noise family"
    rs = np.array(
        [
            fac[sched.sensor_names[s]] if sched.sensor_names[s] in scalar else 1.0
            for s in sched.upd_sensor
        ]
    )
    fast = _run(gauss_backend, filt, model, prior_for(x0), with_rscale(sched, rs))
    scaled = StateSpaceModel(
        model.motion,
        {
            nm: (_scaled_sensor(s, fac[nm]) if nm in scalar else s)
            for nm, s in model.sensors.items()
        },
        controls=model.controls,
    )
    ref = run_filter(filt, scaled, prior_for(x0), stream, backend="reference")
    np.testing.assert_allclose(fast.mean, ref.mean, rtol=0, atol=ATOL)
    np.testing.assert_allclose(fast.cov, ref.cov, rtol=0, atol=ATOL)
    for nm in ref.traces:
        np.testing.assert_allclose(fast.traces[nm].S, ref.traces[nm].S, rtol=0, atol=ATOL)
        np.testing.assert_allclose(fast.traces[nm].nis, ref.traces[nm].nis, rtol=0, atol=ATOL)


def test_eskf_constant_factor_equals_scaled_noise_on_the_reference() -> None:
    model = _model(True)
    prior, stream, u0 = _flight(model, 0.4, (0.02, -0.03, 0.4), 1)
    sched = compile_stream(stream, model, "skip")
    fac = _factors(sched.sensor_names)
    rs = np.array([fac[sched.sensor_names[s]] for s in sched.upd_sensor])
    fast = _run(
        eskf_backend,
        ErrorStateEKF(),
        model,
        prior,
        with_rscale(sched, rs),
        u0=u0,
        gate_prob=ESKF_GATES,
    )
    sensors = {}
    for nm, s in model.sensors.items():
        assert isinstance(s, Tdoa3D)
        sensors[nm] = _scaled_sensor(s, fac[nm])
    scaled = StateSpaceModel(model.motion, sensors, model.controls)
    ref = run_filter(
        ErrorStateEKF(),
        scaled,
        prior,
        stream,
        backend="reference",
        u0=u0,
        on_nan="skip",
        gate_prob=ESKF_GATES,
    )
    np.testing.assert_allclose(fast.mean, ref.mean, rtol=1e-9, atol=ATOL)
    np.testing.assert_allclose(fast.cov, ref.cov, rtol=1e-9, atol=ATOL)
    assert fast.n_gated == ref.n_gated


def _all_kernels() -> list[tuple[str, Any, Any, Any, Any, dict[str, Any]]]:
    out: list[tuple[str, Any, Any, Any, Any, dict[str, Any]]] = []
    model, x0, rates, control = CASES["unicycle_odometry_ranges"]()
    stream = simulate(model, x0, rates, 30, 0.1, 4, control)
    for nm, f in (("ekf", ExtendedKalmanFilter()), ("ukf", UnscentedKalmanFilter())):
        out.append((nm, gauss_backend, f, model, prior_for(x0), {"stream": stream}))
    m, x0, rates, _ = CASES["cv2_ranges_qr"]()
    lin = StateSpaceModel(m.motion, {"qr": m.sensors["qr"]})
    out.append(
        (
            "kf",
            gauss_backend,
            KalmanFilter(),
            lin,
            prior_for(x0),
            {"stream": simulate(lin, x0, {"qr": 1}, 30, 0.1, 5)},
        )
    )
    em = _model(True, extra=True)
    prior, es, u0 = _flight(em, 0.3, (0.02, -0.03, 0.4), 1)
    out.append(
        (
            "eskf",
            eskf_backend,
            ErrorStateEKF(),
            em,
            prior,
            {"stream": es, "u0": u0, "gate_prob": ESKF_GATES},
        )
    )
    return out


@pytest.mark.parametrize("i", range(4), ids=["ekf", "ukf", "kf", "eskf"])
def test_rscale_one_changes_nothing_bit_for_bit(i: int) -> None:
    _name, backend, filt, model, prior, kw = _all_kernels()[i]
    stream = kw.pop("stream")
    sched = compile_stream(stream, model, "skip")
    base = _run(backend, filt, model, prior, _WithRscale(sched, None), **dict(kw))  # type: ignore[arg-type]
    ones = _run(
        backend,
        filt,
        model,
        prior,
        with_rscale(sched, np.ones(sched.upd_sensor.shape[0])),
        **dict(kw),
    )
    assert_identical(base, ones)
    twice = _run(
        backend,
        filt,
        model,
        prior,
        with_rscale(sched, np.full(sched.upd_sensor.shape[0], 2.0)),
        **dict(kw),
    )
    assert np.max(np.abs(twice.cov - base.cov)) > 1e-9, "upd_rscale was not read"


def _reference_takes_sigma() -> bool:
    """Whether measurements carry a sigma and the reference loop applies it (issue 12's
    plumbing, owned by the sigma work): probed on one range."""
    from roboloc.core import Measurement

    if "sigma" not in {f.name for f in dataclasses.fields(Measurement)}:
        return False
    model, _stream, prior, _zr, _sig = _range_log(1, 0)
    one = [Measurement(0.0, "uwb/A1", np.array([3.0]), sigma=1.0)]  # type: ignore[call-arg,unused-ignore]
    res = run_filter(ExtendedKalmanFilter(), model, prior, Stream(one), backend="reference")
    return bool(res.traces["uwb/A1"].S[0, 0, 0] > 1.0)


@pytest.mark.skipif(
    not _reference_takes_sigma(), reason="the reference loop does not apply sigma yet (issue 12)"
)
@pytest.mark.parametrize("kind", ["ekf", "ukf"])
def test_stream_sigmas_compiled_equal_reference(kind: str) -> None:
    """End to end: measurements carrying their own sigma through run_filter, compiled and
    reference paths equal to 1e-9 (some rows without a sigma, a gate)."""
    from roboloc.core import Measurement

    model, stream, prior, _zr, sig = _range_log(80, 2)
    ms = []
    for i, m in enumerate(stream):
        k, j = round(m.t / DT), int(m.sensor.rsplit("A", 1)[1]) - 1
        s = math.nan if i % 5 == 0 else float(sig[k, j])
        ms.append(Measurement(m.t, m.sensor, m.z, sigma=s))  # type: ignore[call-arg,unused-ignore]
    with_sig = Stream(ms)
    filt = ExtendedKalmanFilter() if kind == "ekf" else UnscentedKalmanFilter()
    gate = {"uwb/A2": 0.99}
    ref = run_filter(filt, model, prior, with_sig, backend="reference", gate_prob=gate)
    fast = run_filter(filt, model, prior, with_sig, backend="compiled", gate_prob=gate)
    assert fast.backend == "gaussian"
    np.testing.assert_allclose(fast.mean, ref.mean, rtol=0, atol=ATOL)
    np.testing.assert_allclose(fast.cov, ref.cov, rtol=0, atol=ATOL)
    for nm in ref.traces:
        np.testing.assert_allclose(fast.traces[nm].S, ref.traces[nm].S, rtol=0, atol=ATOL)
    plain = run_filter(filt, model, prior, stream, backend="compiled", gate_prob=gate)
    assert np.max(np.abs(plain.mean - fast.mean)) > 1e-3
