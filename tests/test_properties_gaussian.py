"""Hypothesis properties of the Gaussian filter steps for random valid shapes and scales.

For random dimensions (n <= 6, m <= 4), random matrices and covariance scales over many orders
of magnitude: outputs have the documented shapes, covariances are exactly symmetric and PSD,
an update never increases the covariance (P - P+ is PSD), the KF, EKF and UKF steps agree on
linear models, and no input array is modified.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from roboloc.core import Gaussian
from roboloc.filters.ekf import ExtendedKalmanFilter
from roboloc.filters.kalman import KalmanFilter, kf_predict, kf_update
from roboloc.filters.ukf import UnscentedKalmanFilter
from roboloc.models.base import FunctionSensor, LinearMotion, LinearSensor

SETTINGS = settings(max_examples=60, deadline=None, derandomize=True)
ELEM = st.floats(-3.0, 3.0, allow_nan=False, allow_infinity=False, width=64)
LOG_SCALE = st.floats(-4.0, 4.0)


@st.composite
def spd(draw: Any, n: int, log_scale: Any = LOG_SCALE) -> np.ndarray:
    """A symmetric positive definite (n, n) matrix s (A A^T / n + 1e-3 I), s in 1e-4 .. 1e4."""
    A = draw(hnp.arrays(np.float64, (n, n), elements=ELEM))
    s = 10.0 ** draw(log_scale)
    return s * (A @ A.T / n + 1e-3 * np.eye(n))


@st.composite
def linear_problem(draw):
    n = draw(st.integers(1, 6))
    m = draw(st.integers(1, 4))
    return {
        "n": n,
        "m": m,
        "mean": draw(hnp.arrays(np.float64, (n,), elements=ELEM)),
        "P": draw(spd(n)),
        "F": draw(hnp.arrays(np.float64, (n, n), elements=ELEM)),
        "Q": draw(spd(n)),
        "Bu": draw(hnp.arrays(np.float64, (n,), elements=ELEM)),
        "H": draw(hnp.arrays(np.float64, (m, n), elements=ELEM)),
        "R": draw(spd(m)),
        "z": draw(hnp.arrays(np.float64, (m,), elements=st.floats(-50, 50))),
    }


def _assert_cov(P: np.ndarray, n: int) -> None:
    assert P.shape == (n, n)
    np.testing.assert_array_equal(P, P.T)
    lo = float(np.linalg.eigvalsh(P)[0])
    assert lo >= -1e-9 * max(1.0, float(np.max(np.abs(P))))


def _copies(d: dict) -> dict:
    return {k: np.copy(v) for k, v in d.items() if isinstance(v, np.ndarray)}


def _unchanged(d: dict, before: dict) -> None:
    for k, v in before.items():
        np.testing.assert_array_equal(d[k], v, err_msg=f"input {k} was modified")


@SETTINGS
@given(linear_problem())
def test_kf_predict_update_shapes_symmetry_psd_and_purity(p):
    before = _copies(p)
    g = Gaussian(p["mean"], p["P"])
    pred = kf_predict(g, p["F"], p["Q"], p["Bu"])
    assert pred.mean.shape == (p["n"],)
    _assert_cov(pred.cov, p["n"])
    post, info = kf_update(pred, p["H"], p["R"], p["z"])
    assert post.mean.shape == (p["n"],)
    _assert_cov(post.cov, p["n"])
    assert info.innovation.shape == (p["m"],)
    assert info.S.shape == (p["m"], p["m"])
    assert info.nis >= 0.0 and np.isfinite(info.loglik) and info.accepted
    # conditioning never adds uncertainty: P_pred - P_post is PSD (up to round-off)
    diff = pred.cov - post.cov
    assert np.linalg.eigvalsh(0.5 * (diff + diff.T))[0] >= -1e-7 * max(1.0, np.abs(pred.cov).max())
    # the belief objects and all input arrays are untouched
    np.testing.assert_array_equal(g.mean, before["mean"])
    np.testing.assert_array_equal(g.cov, before["P"])
    _unchanged(p, before)


@SETTINGS
@given(linear_problem())
def test_ekf_ukf_steps_equal_kf_steps_on_linear_models(p):
    n = p["n"]
    before = _copies(p)
    motion = LinearMotion(p["F"], p["Q"])
    sensor = LinearSensor(p["H"], p["R"])
    g = Gaussian(p["mean"], p["P"])
    kf_pred, kf_cross = KalmanFilter().predict(g, motion, None, 1.0)
    kf_post, kf_info = KalmanFilter().update(kf_pred, sensor, p["z"])
    # Equal up to round-off, which cond(S) amplifies: the sigma-point sums of the UKF lose
    # about eps * cond(S) of S and the cross covariance (7e-5 relative at cond(S) = 6e11,
    # found by CI). The claim is made where that round-off is below the tolerance.
    assume(np.linalg.cond(kf_info.S) < 1e8)
    scale = max(1.0, float(np.abs(kf_pred.cov).max()))
    for filt in (ExtendedKalmanFilter(), UnscentedKalmanFilter()):
        pred, cross = filt.predict(g, motion, None, 1.0)
        assert cross is not None and cross.shape == (n, n)
        _assert_cov(pred.cov, n)
        np.testing.assert_allclose(pred.mean, kf_pred.mean, rtol=1e-7, atol=1e-7 * scale)
        np.testing.assert_allclose(pred.cov, kf_pred.cov, rtol=1e-7, atol=1e-7 * scale)
        np.testing.assert_allclose(cross, kf_cross, rtol=1e-7, atol=1e-7 * scale)
        post, info = filt.update(kf_pred, sensor, p["z"])
        _assert_cov(post.cov, n)
        assert info.nis >= 0.0
        np.testing.assert_allclose(post.mean, kf_post.mean, rtol=1e-6, atol=1e-6 * scale)
        np.testing.assert_allclose(post.cov, kf_post.cov, rtol=1e-6, atol=1e-6 * scale)
        np.testing.assert_allclose(
            info.S, kf_info.S, rtol=1e-7, atol=1e-7 * np.abs(kf_info.S).max()
        )
    _unchanged(p, before)


@SETTINGS
@given(
    st.integers(1, 3).flatmap(
        lambda n_anchor: st.tuples(
            hnp.arrays(np.float64, (n_anchor, 2), elements=st.floats(-20, 20)),
            hnp.arrays(np.float64, (4,), elements=st.floats(-5, 5)),
            spd(4, log_scale=st.floats(-3.0, 1.0)),
            st.floats(0.01, 2.0),
        )
    )
)
def test_nonlinear_update_outputs_valid_for_ekf_and_ukf(args):
    anchors, mean, P, sigma = args
    anchors = anchors + 100.0  # keep the anchors away from the state (ranges differentiable)
    k = anchors.shape[0]

    def hx(x):
        return np.linalg.norm(np.asarray(x)[..., None, :2] - anchors, axis=-1)

    sensor = FunctionSensor(hx, k, sigma**2 * np.eye(k))
    g = Gaussian(mean, P)
    z = hx(mean) + sigma
    before = (np.copy(mean), np.copy(P), np.copy(anchors), np.copy(z))
    for filt in (
        ExtendedKalmanFilter(),
        ExtendedKalmanFilter(jacobian="numeric"),
        UnscentedKalmanFilter(),
    ):
        post, info = filt.update(g, sensor, z)
        assert post.mean.shape == (4,)
        _assert_cov(post.cov, 4)
        assert info.innovation.shape == (k,) and info.S.shape == (k, k)
        assert np.trace(post.cov) <= np.trace(P) * (1 + 1e-9) + 1e-12
    for a, b in zip((g.mean, g.cov, anchors, z), before, strict=True):
        np.testing.assert_array_equal(a, b)
