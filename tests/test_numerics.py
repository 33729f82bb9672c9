"""Numerical robustness of the Gaussian filters (issue 13 item 5), each case provoked.

A covariance that lost positive definiteness, a singular innovation covariance, a gap of
minutes between measurements and outliers: the run finishes without NaN on both the reference
and the compiled path (equal to 1e-9), repairs are reported as ``numerical`` RunEvents, and a
failure the guard cannot rescue is a NumericalError naming the stream position. Oracles: numpy's
eigen-decomposition and Cholesky, chi-square gating counts, the reference path.
"""

from __future__ import annotations

import numpy as np
import pytest

from roboloc.core import Gaussian, Measurement, StateSpaceModel, Stream
from roboloc.filters.ekf import ExtendedKalmanFilter
from roboloc.filters.kalman import KalmanFilter
from roboloc.filters.robust import (
    DivergenceCheck,
    guarded_cholesky,
    multilateration_reinit,
    repair_covariance,
)
from roboloc.filters.run import run_filter
from roboloc.filters.ukf import UnscentedKalmanFilter
from roboloc.models import ConstantVelocity, PositionFix, UwbRange
from roboloc.models.noise import Gaussian1D

A2 = [(0.0, 0.0), (8.0, 0.0), (8.0, 6.0), (0.0, 6.0)]
FILTERS = {"ekf": ExtendedKalmanFilter(), "ukf": UnscentedKalmanFilter(), "kf": KalmanFilter()}


def _range_model(extra: dict | None = None) -> StateSpaceModel:
    sens = {f"uwb/{i}": UwbRange(a, state_dim=4, noise=Gaussian1D(0.1)) for i, a in enumerate(A2)}
    return StateSpaceModel(ConstantVelocity(2, 0.5), {**sens, **(extra or {})})


def _truth(t: float) -> np.ndarray:
    return np.array([4.0 + 1.5 * np.sin(0.1 * t), 3.0 + np.cos(0.1 * t)])


def _ranges(times: np.ndarray, rng: np.random.Generator, glitch: dict | None = None) -> Stream:
    ms = []
    for k, t in enumerate(times):
        x = _truth(t)
        for i, a in enumerate(A2):
            r = float(np.hypot(*(x - a))) + 0.1 * rng.standard_normal()
            if glitch and (k, i) in glitch:
                r = glitch[(k, i)]
            ms.append(Measurement(float(t), f"uwb/{i}", [r]))
    return Stream(ms)


def _both(filt, model, prior, stream, rtol=0.0, **kw):
    ref = run_filter(filt, model, prior, stream, backend="reference", **kw)
    fast = run_filter(filt, model, prior, stream, backend="compiled", **kw)
    np.testing.assert_allclose(fast.mean, ref.mean, atol=1e-9, rtol=rtol)
    np.testing.assert_allclose(fast.cov, ref.cov, atol=1e-9, rtol=rtol)
    assert [(e.kind, e.row) for e in fast.events] == [(e.kind, e.row) for e in ref.events]
    return ref, fast


# --------------------------------------------------------------------------------------------
# the guards themselves
# --------------------------------------------------------------------------------------------


def test_repair_covariance_against_numpy_eigendecomposition() -> None:
    rng = np.random.default_rng(0)
    V = np.linalg.qr(rng.standard_normal((5, 5)))[0]
    w = np.array([-1e-3, 1e-6, 0.5, 1.0, 2.0])
    P = (V * w) @ V.T
    fixed, repaired = repair_covariance(P)
    assert repaired
    wf = np.linalg.eigvalsh(fixed)
    assert wf[0] > 0.0 and np.linalg.cholesky(fixed) is not None
    np.testing.assert_allclose(wf[1:], np.sort(w)[1:], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(fixed, fixed.T, rtol=0, atol=0)
    # positive definite: untouched; singular PSD (an exactly known state): untouched
    Q = (V * np.abs(w)) @ V.T
    assert repair_covariance(Q)[0] is Q and not repair_covariance(Q)[1]
    S = np.diag([1.0, 0.0])
    assert not repair_covariance(S)[1]


def test_guarded_cholesky_jitters_round_off_and_refuses_the_hopeless() -> None:
    S = np.array([[1.0, 1.0], [1.0, 1.0]]) + 1e-20 * np.eye(2)  # rank 1 after rounding
    with pytest.raises(np.linalg.LinAlgError):
        np.linalg.cholesky(S)
    cho, jitter = guarded_cholesky(S)
    assert cho is not None and 0.0 < jitter <= 1e-6
    L = np.tril(cho[0])
    np.testing.assert_allclose(L @ L.T, S + jitter * np.eye(2), atol=1e-15)
    assert guarded_cholesky(np.zeros((2, 2)))[0] is None
    assert guarded_cholesky(np.array([[-1.0]]))[0] is None
    assert guarded_cholesky(np.array([[np.nan]]))[0] is None


# --------------------------------------------------------------------------------------------
# provoked in runs, both paths
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["ekf", "ukf"])
def test_indefinite_covariance_is_repaired_and_reported(kind: str) -> None:
    model = _range_model()
    stream = _ranges(np.arange(0.0, 3.0, 0.1), np.random.default_rng(1))
    bad = np.diag([0.2, 0.2, 0.1, 0.1])
    bad[0, 1] = bad[1, 0] = 0.5  # |rho| > 1: indefinite (what round-off can produce)
    assert np.linalg.eigvalsh(bad)[0] < 0
    prior = Gaussian.trusted(np.array([4.0, 4.0, 0.15, 0.0]), bad)
    _ref, fast = _both(FILTERS[kind], model, prior, stream, t0=-0.1)
    ev = fast.events_of("numerical")
    assert ev and ev[0].row == 0 and "indefinite" in ev[0].detail
    for P in fast.cov:
        np.linalg.cholesky(P)
    assert np.all(np.isfinite(fast.mean))


@pytest.mark.parametrize("kind", ["kf", "ekf", "ukf"])
def test_singular_innovation_covariance_is_jittered_and_reported(kind: str) -> None:
    """A position fix with R ~ 0 on a prior whose x and y are perfectly correlated: S is
    singular to round-off. It is factored with jitter (added to R), reported, no error."""
    qr = PositionFix(state_dim=4, sigma=1e-10)
    model = StateSpaceModel(ConstantVelocity(2, 0.5), {"qr": qr})
    P = np.zeros((4, 4))
    P[:2, :2] = 1.0
    P[2:, 2:] = 0.1 * np.eye(2)
    prior = Gaussian.trusted(np.array([1.0, 1.0, 0.0, 0.0]), P)
    stream = Stream(
        [Measurement(0.0, "qr", [1.5, 1.5])]
        + [Measurement(0.1 * k, "qr", [1.5 + 0.01 * k, 1.5]) for k in range(1, 10)]
    )
    _ref, fast = _both(FILTERS[kind], model, prior, stream)
    ev = fast.events_of("numerical")
    assert ev and ev[0].row == 0 and "'qr'" in ev[0].detail and "added" in ev[0].detail
    assert np.all(np.isfinite(fast.mean)) and np.all(np.isfinite(fast.cov))
    np.testing.assert_allclose(fast.mean[0, :2], [1.5, 1.5], atol=1e-6)


@pytest.mark.parametrize("kind", ["ekf", "ukf"])
def test_gap_of_minutes_grows_the_uncertainty_without_nan(kind: str) -> None:
    """10 s of ranges, 600 s of nothing, 10 s of ranges. The prediction over the gap is the
    closed form of the constant-velocity model; after it the position is unknown to ~6 km,
    the first updates linearise far from the truth and the divergence check fires; with the
    multilateration re-initialisation the run follows the truth again."""
    times = np.concatenate([np.arange(0.0, 10.0, 0.1), 610.0 + np.arange(0.0, 10.0, 0.1)])
    model = _range_model()
    stream = _ranges(times, np.random.default_rng(2))
    prior = Gaussian(np.array([4.0, 4.0, 0.15, 0.0]), np.diag([0.05, 0.05, 0.05, 0.05]))
    filt = FILTERS[kind]
    # P ~ 4e7 m^2 against R = 0.01 m^2 after the gap: the paths agree to the conditioning
    ref, fast = _both(filt, model, prior, stream, rtol=1e-5)
    np.testing.assert_allclose(fast.mean[:100], ref.mean[:100], atol=1e-9, rtol=0)
    assert np.all(np.isfinite(fast.mean)) and np.all(np.isfinite(fast.cov))
    k_gap = 100  # first epoch after the gap
    sd_pred = np.sqrt(np.trace(fast.cov_pred[k_gap, :2, :2]))
    sd_before = np.sqrt(np.trace(fast.cov[k_gap - 1, :2, :2]))
    assert sd_pred > 1000.0 * sd_before
    q, dt = 0.5, 610.0 - 9.9  # eq. 27 over the gap, per axis: P + dt^2 Pv + 2 dt Pxv + q dt^3/3
    c = fast.cov[k_gap - 1]
    expect = sum(c[i, i] + dt**2 * c[i + 2, i + 2] + 2 * dt * c[i, i + 2] for i in (0, 1))
    assert sd_pred**2 == pytest.approx(expect + 2 * q * dt**3 / 3, rel=1e-9)
    if kind == "ekf":
        # flagged: NIS far above its bound (an inconsistency; the track itself is not lost)
        flags = fast.events_of("divergence") + fast.events_of("inconsistency")
        assert flags, "the EKF linearised 50 m off must be flagged"
    else:  # issue 10's UKF: sd ~8 km, NIS ~0.33, every update accepted; the sd limit sees it
        sd = np.sqrt(np.trace(fast.cov[:, :2, :2], axis1=1, axis2=2))
        tr = fast.traces["uwb/0"]
        assert sd[-1] > 1000.0 and tr.accepted.all() and np.mean(tr.nis[tr.row >= k_gap]) < 0.5
    check = DivergenceCheck(max_sd=50.0, sd_indices=(0, 1))
    cls = type(filt)
    flagged = run_filter(cls(divergence=check), model, prior, stream)
    hit = sorted(
        flagged.events_of("divergence") + flagged.events_of("inconsistency"), key=lambda e: e.row
    )
    assert hit and hit[0].row == k_gap and "reported only" in hit[0].detail
    rec = run_filter(
        cls(divergence=check),
        model,
        prior,
        stream,
        reinit=multilateration_reinit(model.sensors, prior),
    )
    if kind == "ukf":  # the EKF is flagged (NIS) but finds the target itself: no reinit
        assert rec.events_of("recovery")[0].row == k_gap
    assert np.linalg.norm(rec.mean[-1, :2] - _truth(times[-1])) < 0.3
    assert np.sqrt(np.trace(rec.cov[-1, :2, :2])) < 0.2


@pytest.mark.parametrize("kind", ["ekf", "ukf"])
def test_outliers_are_gated_and_counted(kind: str) -> None:
    times = np.arange(0.0, 6.0, 0.1)
    glitch = {(10, 1): 216.0, (20, 2): -3.0, (30, 0): 50.0, (40, 3): 0.0, (45, 1): 30.0}
    model = _range_model()
    rng = np.random.default_rng(3)
    stream = _ranges(times, rng, glitch)
    clean = _ranges(times, np.random.default_rng(3))
    prior = Gaussian(np.array([4.0, 4.0, 0.15, 0.0]), np.diag([0.05, 0.05, 0.05, 0.05]))
    gate = {f"uwb/{i}": 0.999 for i in range(4)}
    _ref, fast = _both(FILTERS[kind], model, prior, stream, gate_prob=gate)
    assert sum(fast.n_gated.values()) >= len(glitch)
    for (k, i), _ in glitch.items():
        tr = fast.traces[f"uwb/{i}"]
        assert not tr.accepted[tr.row == k].any()
    good = run_filter(FILTERS[kind], model, prior, clean, gate_prob=gate)
    assert np.max(np.linalg.norm(fast.mean[:, :2] - good.mean[:, :2], axis=1)) < 0.1
