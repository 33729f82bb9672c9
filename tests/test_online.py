"""OnlineFilter equals run_filter measurement by measurement (oracle: the batch loop)."""

from __future__ import annotations

import numpy as np
import pytest

from roboloc.core import Gaussian, StateSpaceModel, Stream
from roboloc.errors import TimeOrderError, UnknownSensorError
from roboloc.filters import ExtendedKalmanFilter, KalmanFilter, ParticleFilter, run_filter
from roboloc.filters.online import OnlineFilter
from roboloc.models import LinearMotion, LinearSensor
from roboloc.models.motion import Unicycle
from roboloc.models.sensors import UwbRange


def _linear_case(rng):
    dt = 0.1
    F = np.array([[1, dt], [0, 1]])
    model = StateSpaceModel(
        LinearMotion(
            F, 0.01 * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]]), B_mat=[[0.0], [dt]]
        ),
        {"pos": LinearSensor([[1.0, 0.0]], [[0.04]]), "vel": LinearSensor([[0.0, 1.0]], [[0.01]])},
        controls={"acc"},
    )
    t = np.round(np.arange(0, 5, dt), 10)
    stream = Stream.merge(
        {
            "acc": (t[::5], rng.normal(size=(t[::5].size, 1))),
            "pos": (t[1::2], rng.normal(size=(t[1::2].size, 1))),
            "vel": (t[::3], rng.normal(size=(t[::3].size, 1))),
        }
    )
    return model, stream


def test_online_equals_batch_kf():
    model, stream = _linear_case(np.random.default_rng(0))
    prior = Gaussian([0.0, 0.0], np.eye(2))
    batch = run_filter(KalmanFilter(), model, prior, stream)
    online = OnlineFilter(KalmanFilter(), model, prior, t0=float(stream.times[0]))
    rows = []
    for _t, items in stream.epochs():
        for m in items:
            online.process(m.t, m.sensor, m.z)
        rows.append((online.mean.copy(), online.cov.copy()))
    np.testing.assert_allclose(np.array([r[0] for r in rows]), batch.mean, atol=1e-12)
    np.testing.assert_allclose(np.array([r[1] for r in rows]), batch.cov, atol=1e-12)


def test_online_particle_filter_is_bit_identical_to_batch():
    rng = np.random.default_rng(1)
    anchors = [(0, 0), (5, 0), (5, 5), (0, 5)]
    sensors = {f"a{i}": UwbRange(anchor=a, state_dim=3) for i, a in enumerate(anchors)}
    model = StateSpaceModel(Unicycle(sigma_v=0.05, sigma_omega=0.05), sensors, controls={"odo"})
    t = np.arange(0, 3, 0.1)
    per = {"odo": (t, np.tile([0.5, 0.1], (t.size, 1)))}
    for i, name in enumerate(sensors):
        per[name] = (t[i::4] + 0.05, rng.normal(3.0, 0.1, size=(t[i::4].size, 1)))
    stream = Stream.merge(per)
    prior = Gaussian([2.5, 2.5, 0.0], np.diag([0.1, 0.1, 0.05]))
    pf = ParticleFilter(n_particles=300)
    batch = run_filter(pf, model, prior, stream, rng=np.random.default_rng(5), backend="reference")
    online = OnlineFilter(pf, model, prior, t0=0.0, rng=np.random.default_rng(5))
    for m in stream:
        online.process(m.t, m.sensor, m.z)
    assert np.array_equal(online.mean, batch.mean[-1])


def test_online_rejects_out_of_order_and_unknown():
    model, _ = _linear_case(np.random.default_rng(2))
    of = OnlineFilter(ExtendedKalmanFilter(), model, Gaussian([0.0, 0.0], np.eye(2)), t0=1.0)
    of.process(1.5, "pos", [0.3])
    with pytest.raises(TimeOrderError, match="precedes"):
        of.process(1.2, "pos", [0.3])
    with pytest.raises(UnknownSensorError, match="lidar"):
        of.process(2.0, "lidar", [0.3])
    g = of.predict_to(3.0)
    assert of.t == 3.0 and g.cov[0, 0] > 0


def test_late_measurements_within_the_window_equal_the_sorted_batch():
    """QR-like fixes arriving up to 0.35 s late are inserted where they belong: the result is
    exactly run_filter on the time-sorted stream (oracle)."""
    rng = np.random.default_rng(3)
    model, stream = _linear_case(rng)
    prior = Gaussian([0.0, 0.0], np.eye(2))
    batch = run_filter(KalmanFilter(), model, prior, stream)
    # arrival order: each 'pos' measurement is delivered up to 0.35 s after its time
    arrival = np.array([m.t + (rng.uniform(0, 0.35) if m.sensor == "pos" else 0.0) for m in stream])
    order = np.argsort(arrival, kind="stable")
    of = OnlineFilter(KalmanFilter(), model, prior, t0=float(stream.times[0]), window_s=0.5)
    for i in order:
        m = stream[int(i)]
        of.process(m.t, m.sensor, m.z)
    np.testing.assert_allclose(of.mean, batch.mean[-1], atol=1e-12)
    np.testing.assert_allclose(of.cov, batch.cov[-1], atol=1e-12)
    # a prediction to 5.5 s, then a fix that refers to 5.2 s, replays exactly too
    of.predict_to(5.5)
    of.process(5.2, "pos", [0.1])
    ref = run_filter(
        KalmanFilter(), model, prior, Stream([*stream, *Stream.merge({"pos": ([5.2], [[0.1]])})])
    )
    u_last = [m for m in stream if m.sensor == "acc"][-1].z
    pred, _ = KalmanFilter().predict(Gaussian(ref.mean[-1], ref.cov[-1]), model.motion, u_last, 0.3)
    assert of.t == pytest.approx(5.5)
    np.testing.assert_allclose(of.mean, pred.mean, atol=1e-12)
    np.testing.assert_allclose(of.cov, pred.cov, atol=1e-12)


def test_too_late_is_refused_with_the_window_in_the_message():
    model, _ = _linear_case(np.random.default_rng(4))
    of = OnlineFilter(KalmanFilter(), model, Gaussian([0.0, 0.0], np.eye(2)), t0=0.0, window_s=0.2)
    for k in range(10):
        of.process(0.1 * k, "pos", [0.0])
    with pytest.raises(TimeOrderError, match=r"window_s=0\.2"):
        of.process(0.3, "pos", [0.0])
