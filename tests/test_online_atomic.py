"""OnlineFilter: a failed step leaves the filter exactly as it was before the call."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from roboloc.core import Gaussian, StateSpaceModel
from roboloc.errors import NumericalError
from roboloc.filters import KalmanFilter
from roboloc.filters.online import OnlineFilter
from roboloc.models import LinearMotion, LinearSensor


def _model() -> StateSpaceModel:
    return StateSpaceModel(
        LinearMotion(np.eye(2), 0.01 * np.eye(2)),
        {"big": LinearSensor([[1e5, 0.0]], [[1.0]]), "v": LinearSensor([[0.0, 1.0]], [[1.0]])},
    )


@pytest.mark.parametrize("window", [0.0, 5.0])
def test_failed_update_keeps_belief_time_and_history(window):
    """H P H^T overflows: NumericalError; afterwards the belief, its time and the reordering
    history are those before the call, so the following measurements give what a filter that
    never saw the bad one gives (oracle: a second OnlineFilter fed only the good rows)."""
    prior = Gaussian([0.0, 0.0], np.diag([1e300, 1.0]))
    of = OnlineFilter(KalmanFilter(), _model(), prior, t0=0.0, window_s=window)
    clean = OnlineFilter(KalmanFilter(), _model(), prior, t0=0.0, window_s=window)
    for f in (of, clean):
        f.process(0.5, "v", [0.3])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        with pytest.raises(NumericalError):
            of.process(1.0, "big", [1.0])
    assert of.t == clean.t == 0.5
    np.testing.assert_array_equal(of.mean, clean.mean)
    np.testing.assert_array_equal(of.cov, clean.cov)
    rows = [(2.0, "v", [1.0]), (3.0, "v", [0.5])]
    if window:
        rows.append((2.5, "v", [0.8]))  # a late row replays the history after the failure
    for t, s, z in rows:
        of.process(t, s, z)
        clean.process(t, s, z)
        assert of.t == clean.t
        np.testing.assert_array_equal(of.mean, clean.mean)
        np.testing.assert_array_equal(of.cov, clean.cov)


def test_failed_late_update_restores_the_replayed_history():
    """A late measurement whose replay fails restores the events it had rolled back."""
    prior = Gaussian([0.0, 0.0], np.diag([1.0, 1.0]))
    of = OnlineFilter(KalmanFilter(), _model(), prior, t0=0.0, window_s=5.0)
    clean = OnlineFilter(KalmanFilter(), _model(), prior, t0=0.0, window_s=5.0)
    for f in (of, clean):
        f.process(1.0, "v", [0.2])
        f.process(2.0, "v", [0.4])
    bad = Gaussian([0.0, 0.0], np.diag([1e300, 1.0]))
    of._before[0] = (of._before[0][0], bad, *of._before[0][2:])  # the rolled-back state
    clean._before[0] = (clean._before[0][0], bad, *clean._before[0][2:])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        with pytest.raises(NumericalError):
            of.process(0.5, "big", [1.0])
    assert of.t == clean.t == 2.0
    assert len(of._events) == len(clean._events)
    np.testing.assert_array_equal(of.mean, clean.mean)
    np.testing.assert_array_equal(of.cov, clean.cov)
