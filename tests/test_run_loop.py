"""The one run loop: schedule of predicts/updates, control hold, and bad input.

A recording filter (a scalar "sum of everything" filter whose state is deterministic) makes the
loop's schedule observable, so these tests check the loop itself, independent of any technique.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest

from roboloc.core import Gaussian, Measurement, StateSpaceModel, Stream
from roboloc.errors import ConfigError, DataError, ShapeError, TimeOrderError, UnknownSensorError
from roboloc.filters.base import BayesFilter, UpdateInfo
from roboloc.filters.run import gate_thresholds, run_filter
from roboloc.models import LinearMotion, LinearSensor


@dataclass(frozen=True)
class Recorder(BayesFilter):
    """Logs every call; the 'belief' is a Gaussian left unchanged."""

    calls: list = field(default_factory=list)

    def initialize(self, prior, rng):
        return prior

    def predict(self, belief, motion, u, dt, rng):
        self.calls.append(("predict", round(dt, 9), None if u is None else tuple(u)))
        return belief, np.eye(belief.dim)

    def update(self, belief, sensor, z, rng, gate=None):
        self.calls.append(("update", tuple(z)))
        nis = float(z[0] ** 2)
        accepted = gate is None or nis <= gate
        return belief, UpdateInfo(z.copy(), np.eye(len(z)), nis, -nis, accepted)

    def summary(self, belief):
        return belief.mean, belief.cov


def _model():
    return StateSpaceModel(
        motion=LinearMotion(np.eye(1), np.eye(1) * 0.1, B_mat=np.eye(1)),
        sensors={
            "pos": LinearSensor(np.eye(1), np.eye(1)),
            "pos2": LinearSensor(np.eye(1), 2 * np.eye(1)),
        },
        controls={"odo"},
    )


PRIOR = Gaussian([0.0], [[1.0]])


def test_schedule_predicts_to_each_epoch_and_holds_controls():
    s = Stream(
        [
            Measurement(0.0, "pos", [1.0]),
            Measurement(0.5, "odo", [2.0]),
            Measurement(1.0, "pos", [3.0]),
            Measurement(1.0, "pos2", [4.0]),
            Measurement(1.5, "odo", [5.0]),
            Measurement(2.0, "pos", [6.0]),
        ]
    )
    f = Recorder()
    res = run_filter(f, _model(), PRIOR, s, u0=[9.0])
    assert f.calls == [
        ("update", (1.0,)),  # t0 = first measurement: no predict
        ("predict", 0.5, (9.0,)),  # u0 held until the first control
        ("predict", 0.5, (2.0,)),  # control at 0.5 acts on (0.5, 1.0]
        ("update", (3.0,)),
        ("update", (4.0,)),  # same epoch: sequential updates in stream order
        ("predict", 0.5, (2.0,)),
        ("predict", 0.5, (5.0,)),
        ("update", (6.0,)),
    ]
    assert list(res.t) == [0.0, 0.5, 1.0, 1.5, 2.0]
    assert list(res.traces["pos"].row) == [0, 2, 4]
    assert list(res.traces["pos2"].t) == [1.0]
    assert np.all(np.isnan(res.cross[0])) and np.all(res.cross[1] == np.eye(1))


def test_prior_time_before_stream_predicts_first():
    f = Recorder()
    run_filter(f, _model(), PRIOR, Stream([Measurement(2.0, "pos", [1.0])]), t0=0.5)
    assert f.calls[0] == ("predict", 1.5, None)
    with pytest.raises(TimeOrderError, match="t0"):
        run_filter(Recorder(), _model(), PRIOR, Stream([Measurement(0.0, "pos", [1.0])]), t0=0.5)


def test_unknown_sensor_names_it_and_lists_known():
    s = Stream([Measurement(0.0, "pos", [1.0]), Measurement(1.0, "lidar", [1.0])])
    with pytest.raises(UnknownSensorError, match=r"position 1.*'lidar'.*\['pos', 'pos2'\]"):
        run_filter(Recorder(), _model(), PRIOR, s)


def test_nan_measurement_raises_or_is_skipped_and_counted():
    s = Stream(
        [
            Measurement(0.0, "pos", [1.0]),
            Measurement(1.0, "pos", [np.nan]),
            Measurement(2.0, "pos", [2.0]),
        ]
    )
    with pytest.raises(DataError, match=r"position 1 .*'pos'.*not finite.*on_nan='skip'"):
        run_filter(Recorder(), _model(), PRIOR, s)
    f = Recorder()
    res = run_filter(f, _model(), PRIOR, s, on_nan="skip")
    assert res.n_skipped == {"pos": 1}
    assert [c for c in f.calls if c[0] == "update"] == [("update", (1.0,)), ("update", (2.0,))]
    with pytest.raises(ConfigError, match="on_nan"):
        run_filter(Recorder(), _model(), PRIOR, s, on_nan="drop")


def test_wrong_measurement_shape_names_sensor():
    s = Stream([Measurement(0.0, "pos", [1.0, 2.0])])
    with pytest.raises(ShapeError, match=r"'pos'.*shape \(1,\), got \(2,\)"):
        run_filter(Recorder(), _model(), PRIOR, s)


def test_gate_probability_becomes_chi2_quantile_and_counts():
    from scipy.stats import chi2

    m = _model()
    th = gate_thresholds({"pos": 0.95}, m)
    assert th["pos"] == pytest.approx(chi2.ppf(0.95, 1))
    s = Stream([Measurement(float(i), "pos", [z]) for i, z in enumerate([0.1, 3.0, -0.5, 2.5])])
    res = run_filter(Recorder(), m, PRIOR, s, gate_prob={"pos": 0.95})
    assert res.n_gated == {"pos": 2}  # 3.0^2 and 2.5^2 exceed 3.84
    with pytest.raises(UnknownSensorError):
        gate_thresholds({"nope": 0.9}, m)
    with pytest.raises(ConfigError, match="probability"):
        gate_thresholds({"pos": 3.84}, m)


def test_stochastic_filter_requires_explicit_seed():
    @dataclass(frozen=True)
    class Noisy(Recorder):
        stochastic = True

    with pytest.raises(ConfigError, match="rng"):
        run_filter(Noisy(), _model(), PRIOR, Stream([Measurement(0.0, "pos", [1.0])]))


def test_control_and_sensor_names_must_be_disjoint():
    with pytest.raises(ConfigError, match="controls"):
        StateSpaceModel(
            motion=LinearMotion(np.eye(1), np.eye(1)),
            sensors={"a": LinearSensor(np.eye(1), np.eye(1))},
            controls={"a"},
        )


def test_keep_levels_on_the_reference_loop_and_a_backend_without_keep():
    """``keep`` drops the smoothing stacks (0 rows) and changes nothing else: on the reference
    loop (custom filter) and on a compiled backend that allocates them anyway (particle)."""
    from roboloc.filters import ParticleFilter

    s = Stream([Measurement(0.1 * k, "pos", [0.01 * k]) for k in range(12)])
    full = run_filter(Recorder(), _model(), PRIOR, s)
    for keep, kept_pred in (("predicted", True), ("filtered", False)):
        part = run_filter(Recorder(), _model(), PRIOR, s, keep=keep)
        assert part.cross.shape == (0, 1, 1)
        assert full.keeps_cross and full.keeps_predicted and not part.keeps_cross
        assert part.keeps_predicted == kept_pred
        assert part.mean.tobytes() == full.mean.tobytes()
        assert part.cov.tobytes() == full.cov.tobytes()
        assert part.traces["pos"].nis.tobytes() == full.traces["pos"].nis.tobytes()
        if kept_pred:
            assert part.cov_pred.tobytes() == full.cov_pred.tobytes()
        else:
            assert part.mean_pred.shape == (0, 1) and part.cov_pred.shape == (0, 1, 1)
    pf = ParticleFilter(n_particles=64)
    full = run_filter(pf, _model(), PRIOR, s, rng=3)
    part = run_filter(pf, _model(), PRIOR, s, rng=3, keep="filtered")
    assert part.backend == full.backend
    assert part.mean.tobytes() == full.mean.tobytes()
    assert part.mean_pred.shape == (0, 1) and part.cross.shape == (0, 1, 1)
    with pytest.raises(ConfigError, match="keep: expected one of"):
        run_filter(Recorder(), _model(), PRIOR, s, keep="none")


def test_on_progress_from_the_reference_loop_and_a_compiled_backend():
    """About every 1 % of the epochs and at the end, in order; a compiled backend whose run
    accepts on_progress gets it (the callback changes nothing in the result)."""
    from roboloc.filters import KalmanFilter

    s = Stream([Measurement(0.01 * k, "pos", [0.001 * k]) for k in range(450)])
    seen: list[tuple[int, int]] = []
    res = run_filter(Recorder(), _model(), PRIOR, s, on_progress=lambda d, t: seen.append((d, t)))
    assert seen[-1] == (450, 450) and all(t == 450 for _, t in seen)
    done = [d for d, _ in seen]
    assert done == sorted(done) and len(done) == len(set(done))
    assert 90 <= len(seen) <= 151  # every 4 epochs here (450 // 100), plus the last
    plain = run_filter(Recorder(), _model(), PRIOR, s)
    assert plain.mean.tobytes() == res.mean.tobytes()
    seen.clear()
    fast = run_filter(
        KalmanFilter(),
        _model(),
        PRIOR,
        s,
        backend="compiled",
        on_progress=lambda d, t: seen.append((d, t)),
    )
    assert fast.backend != "reference"
    assert seen and seen[-1] == (450, 450)
    ref = run_filter(KalmanFilter(), _model(), PRIOR, s, backend="compiled")
    assert ref.mean.tobytes() == fast.mean.tobytes()
