"""Online range biases of the grid filter (RangeBias) against independent answers.

* One update against brute-force Bayes' rule on the joint grid of (x, y, b): the position
  posterior is exact (the bias is marginalised analytically), and the bias estimate has the
  exact mean and variance of the joint posterior's b-marginal.
* The random walk grows the bias variance by walk^2 dt; a gated update changes nothing.
* A Gaussian prior is widened by sigma0^2 per axis.
* Over a run around a circle with one anchor in NLOS (+0.5 m), the biases are found to
  5 cm and the position error is less than half of that without bias estimation.
* Compiled = reference with biases (and with per-measurement sigma) is in test_backend_grid.py
  and test_backend_grid_blocks.py, whose scenarios carry Gaussian ranges and TDOA.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import logsumexp

from roboloc.core.belief import Gaussian
from roboloc.errors import ConfigError
from roboloc.filters.grid import Grid, GridBelief, GridFilter, RangeBias, range_bias_key
from roboloc.models.motion import RandomWalk
from roboloc.models.noise import Gaussian1D, StudentT
from roboloc.models.sensors import UwbRange, UwbTdoa

GRID = Grid.regular([0.0, 0.0], [4.0, 3.0], 0.1)
SENSOR = UwbRange((0.2, 0.1, 2.0), dims=2, tag_height=0.3, noise=Gaussian1D(0.1, bias=0.03))


def _brute(lp_x: np.ndarray, z: float, mu: float, P: float):
    """Joint grid over (cell, b): log p(x, b | z); b on a fine axis of +-8 sd."""
    sd = np.sqrt(P)
    b = mu + np.linspace(-8.0, 8.0, 801) * sd
    lb = -0.5 * ((b - mu) / sd) ** 2
    h = SENSOR.h(GRID.centres).reshape(-1)  # g(x) + noise bias
    e = z - h[:, None] - b[None, :]
    joint = lp_x.reshape(-1)[:, None] + lb[None, :] - 0.5 * (e / 0.1) ** 2
    joint -= logsumexp(joint)
    return joint, b


@pytest.mark.parametrize("z", [1.9, 2.6])
def test_one_update_equals_bayes_on_the_joint_grid(z) -> None:
    filt = GridFilter(GRID, range_bias=RangeBias(sigma0=0.3))
    prior = GridBelief.from_gaussian(GRID, Gaussian([1.5, 1.2], np.eye(2) * 0.1))
    post, info = filt.update(prior, SENSOR, np.array([z]))
    assert info.accepted
    joint, b = _brute(prior.log_p, z, 0.0, 0.09)
    px = np.exp(logsumexp(joint, axis=1)).reshape(GRID.shape)
    np.testing.assert_allclose(post.p, px, rtol=0, atol=1e-9)
    wb = np.exp(logsumexp(joint, axis=0))
    mean_b = float(wb @ b)
    var_b = float(wb @ (b - mean_b) ** 2)
    mu, var = post.range_bias[range_bias_key(SENSOR)]
    assert mu == pytest.approx(mean_b, abs=1e-9)
    assert var == pytest.approx(var_b, rel=1e-7)
    # the innovation covariance holds the bias variance
    h = SENSOR.h(GRID.centres).reshape(-1)
    w = prior.p.reshape(-1)
    var_h = float(w @ (h - w @ h) ** 2)
    assert info.S[0, 0] == pytest.approx(var_h + 0.01 + 0.09, rel=1e-12)


def test_walk_grows_the_variance_and_a_gated_update_changes_nothing() -> None:
    filt = GridFilter(GRID, range_bias=RangeBias(sigma0=0.3, walk=0.1))
    prior = GridBelief.from_gaussian(GRID, Gaussian([1.5, 1.2], np.eye(2) * 0.1))
    post, _ = filt.update(prior, SENSOR, np.array([2.0]))
    key = range_bias_key(SENSOR)
    mu, var = post.range_bias[key]
    pred, _ = filt.predict(post, RandomWalk(dims=2, sigma_rate=0.1), None, 2.0)
    mu2, var2 = pred.range_bias[key]
    assert mu2 == mu and var2 == pytest.approx(var + 0.1**2 * 2.0, rel=1e-14)
    gated, info = filt.update(pred, SENSOR, np.array([9.0]), gate=9.0)
    assert not info.accepted and gated is pred
    assert gated.range_bias[key] == (mu2, var2)


def test_prior_widened_and_keys() -> None:
    prior = Gaussian([1.5, 1.2], np.diag([0.01, 0.02]))
    b = GridFilter(GRID).initialize(prior)
    ref = GridBelief.from_gaussian(GRID, Gaussian([1.5, 1.2], np.diag([0.1, 0.11])))
    np.testing.assert_allclose(b.p, ref.p, rtol=0, atol=1e-15)
    plain = GridFilter(GRID, range_bias=RangeBias(widen_prior=False)).initialize(prior)
    np.testing.assert_allclose(plain.p, GridBelief.from_gaussian(GRID, prior).p, atol=1e-15)
    # which sensors carry a bias
    assert range_bias_key(UwbRange((0.0, 0.0), noise=StudentT(0.1, 4.0))) is None
    assert range_bias_key(UwbRange((0.0, 0.0), scale=0.01)) is None
    td = UwbTdoa((0.0, 0.0), (3.0, 0.0))
    assert range_bias_key(td) is not None and range_bias_key(td) != range_bias_key(SENSOR)
    for bad in ({"sigma0": 0.0}, {"walk": -1.0}):
        with pytest.raises(ConfigError, match="range_bias"):
            RangeBias(**bad)
    with pytest.raises(ConfigError, match="range_bias"):
        GridFilter(GRID, range_bias=0.3)  # type: ignore[arg-type]


def _nlos_run(range_bias):
    """The reference steps over a circle at 0.3 m/s in the room, 4 anchors at 5 Hz, anchor
    a1 in NLOS (+0.5 m) for the whole run; returns (final belief, position errors, sensors)."""
    rng = np.random.default_rng(21)
    anchors = [(0.2, 0.1, 2.0), (3.8, 0.2, 2.0), (3.7, 2.9, 2.0), (0.1, 2.8, 2.0)]
    sensors = {
        f"a{i}": UwbRange(a, dims=2, tag_height=0.3, noise=Gaussian1D(0.1))
        for i, a in enumerate(anchors)
    }
    motion = RandomWalk(dims=2, sigma_rate=0.2)
    filt = GridFilter(GRID, range_bias=range_bias)
    b = filt.initialize(Gaussian([3.0, 1.5], np.eye(2) * 0.1))
    errs = []
    for k in range(300):
        t = 0.2 * k
        x = np.array([2.0 + np.cos(0.3 * t), 1.5 + np.sin(0.3 * t)])
        if k:
            b, _ = filt.predict(b, motion, None, 0.2)
        for nm, sen in sensors.items():
            z = sen.sample(x, rng) + (0.5 if nm == "a1" else 0.0)
            b, _ = filt.update(b, sen, z, gate=10.8)
        errs.append(float(np.linalg.norm(b.mean - x)))
    return b, np.array(errs), sensors


def test_a_biased_anchor_is_found_and_the_position_improves() -> None:
    b, err_on, sensors = _nlos_run(RangeBias())
    _, err_off, _ = _nlos_run(None)
    rms_on = float(np.sqrt(np.mean(err_on[150:] ** 2)))
    rms_off = float(np.sqrt(np.mean(err_off[150:] ** 2)))
    assert rms_on < 0.5 * rms_off
    # the biases are found to a few cm (RangeBias holds them given the position)
    mu, _ = b.range_bias[range_bias_key(sensors["a1"])]
    assert abs(mu - 0.5) < 0.05
    for nm in ("a0", "a2", "a3"):
        m0, _ = b.range_bias[range_bias_key(sensors[nm])]
        assert abs(m0) < 0.05


def test_no_biases_on_a_3d_grid_by_default() -> None:
    g3 = Grid.regular([0.0, 0.0, 0.0], [2.0, 2.0, 2.0], 0.2)
    assert GridFilter(g3).bias_model is None
    assert GridFilter(g3, range_bias=RangeBias(max_dims=3)).bias_model is not None
    assert GridFilter(GRID).bias_model == RangeBias()
    prior = Gaussian([1.0, 1.0, 1.0], np.eye(3) * 0.1)
    np.testing.assert_array_equal(
        GridFilter(g3).initialize(prior).p, GridBelief.from_gaussian(g3, prior).p
    )
