"""Compiled grid backend (roboloc.filters.backends.grid) against the reference GridFilter.

The reference path (``backend="reference"``: the GridFilter's own Python steps, itself tested
against a whole-grid recursion, Kalman filters and brute-force Bayes' rule in test_grid.py)
is the independent answer. Both evaluate the same sums in different orders, so they agree to
round-off: we demand 1e-9 of a cell for the means, 1e-9 cell^2 for the covariances and 1e-9
for the innovation statistics and log-likelihoods, identical gate decisions.
"""

from __future__ import annotations

import numpy as np
import pytest

from roboloc.core.belief import Gaussian
from roboloc.core.model import StateSpaceModel
from roboloc.core.stream import Stream
from roboloc.errors import ConfigError, NumericalError
from roboloc.filters.backends import grid as backend
from roboloc.filters.grid import Grid, GridBelief, GridFilter, RangeBias
from roboloc.filters.run import run_filter
from roboloc.models.base import FunctionSensor, LinearMotion
from roboloc.models.motion import ConstantVelocity, RandomWalk
from roboloc.models.noise import Gaussian1D, GaussianMixture2, Nlos, StudentT
from roboloc.models.sensors import Barometer, PositionFix, Rssi, UwbRange, UwbTdoa


def _stream(model, truth, rates, rng, t_end, controls=None):
    """Measurements of every sensor at its rate (s between samples) from truth(t)."""
    parts = {}
    for name, dt in rates.items():
        t = np.arange(0.0, t_end, dt) + 0.013 * (sum(map(ord, name)) % 7)
        z = np.array([model.sensors[name].sample(truth(tt), rng) for tt in t])
        parts[name] = (t, z.reshape(t.shape[0], -1))
    for name, (t, u) in (controls or {}).items():
        parts[name] = (t, u)
    return Stream.merge(parts)


def _scenario_3d():
    rng = np.random.default_rng(5)
    anchors = [(0.0, 0.0, 2.4), (3.0, 0.0, 0.6), (3.0, 2.5, 2.4), (0.0, 2.5, 0.6)]
    sensors = {
        "r0": UwbRange(anchors[0], dims=3),
        "r1": UwbRange(anchors[1], dims=3, noise=StudentT(0.08, 4.0)),
        "r2": UwbRange(anchors[2], dims=3, noise=GaussianMixture2(0.1, 0.4, 0.2, 0.0, 0.3)),
        "r3": UwbRange(anchors[3], dims=3, noise=Gaussian1D(0.1, bias=0.05)),
        "td": UwbTdoa(anchors[0], anchors[2], dims=3),
        "baro": Barometer(state_dim=3, z_index=2, noise=Gaussian1D(0.15, bias=0.1)),
        "rssi": Rssi((1.5, 1.2, 2.0), dims=3, path_loss_exponent=2.5),
        "fix": PositionFix(dims=3, sigma=0.1),
    }
    model = StateSpaceModel(RandomWalk(dims=3, sigma_rate=0.3), sensors)
    rates = {"r0": 0.1, "r1": 0.1, "r2": 0.1, "r3": 0.1, "td": 0.2, "baro": 0.1, "rssi": 0.2}
    rates["fix"] = 0.7
    stream = _stream(
        model, lambda t: np.array([0.8 + 0.5 * t, 0.9 + 0.2 * t, 0.9 + 0.1 * t]), rates, rng, 2.0
    )
    grid = Grid.regular([-0.5, -0.5, -0.2], [3.5, 3.0, 2.2], 0.1)
    prior = Gaussian([0.9, 1.0, 1.0], np.diag([0.3, 0.3, 0.2]))
    return GridFilter(grid), model, prior, stream, {"r1": 0.99, "r2": 0.5, "fix": 0.9}


def _scenario_2d_controls():
    """Velocity controls (sub-cell shifts) and a fine random walk (unresolved kernel)."""
    rng = np.random.default_rng(8)
    sensors = {
        "a": UwbRange((0.0, 0.0, 2.0), dims=2, tag_height=0.3),
        "b": UwbRange((4.0, 0.0, 2.0), dims=2, tag_height=0.3, noise=Nlos(0.1)),
        "c": UwbRange((2.0, 3.0), dims=2),
    }
    model = StateSpaceModel(RandomWalk(dims=2, sigma_rate=0.05), sensors, controls={"vel"})
    tc = np.arange(0.0, 3.0, 0.05)
    u = np.column_stack([0.4 + 0.1 * np.sin(tc), -0.2 + 0.05 * np.cos(tc)])
    truth = lambda t: np.array([1.0 + 0.4 * t, 1.5 - 0.2 * t])  # noqa: E731
    stream = _stream(model, truth, {"a": 0.1, "b": 0.1, "c": 0.15}, rng, 3.0, {"vel": (tc, u)})
    grid = Grid.regular([-0.5, -0.5], [4.5, 3.5], 0.05)
    filt = GridFilter(grid)
    prior = GridBelief.from_gaussian(grid, Gaussian([1.1, 1.4], np.diag([0.1, 0.1])))
    return filt, model, prior, stream, {}


def _scenario_1d():
    rng = np.random.default_rng(2)
    sensors = {"h": Barometer(state_dim=1, z_index=0, noise=StudentT(0.2, 3.0))}
    model = StateSpaceModel(RandomWalk(dims=1, sigma_rate=0.2), sensors)
    stream = _stream(model, lambda t: np.array([0.5 * t]), {"h": 0.1}, rng, 3.0)
    return GridFilter(Grid.regular(-3.0, 4.0, 0.01)), model, Gaussian([0.0], [[1.0]]), stream, {}


def _scenario_3d_biased():
    """The 3-D scenario with the online range / TDOA biases forced on (off by default in 3-D)."""
    filt, model, prior, stream, gp = _scenario_3d()
    return GridFilter(filt.grid, range_bias=RangeBias(max_dims=3)), model, prior, stream, gp


def _scenario_2d_plain():
    """As 2d_controls with the online range biases off (the plain recursion eq. 38-39)."""
    filt, model, prior, stream, gp = _scenario_2d_controls()
    return GridFilter(filt.grid, range_bias=None), model, prior, stream, gp


SCENARIOS = {
    "3d": _scenario_3d,
    "3d_biased": _scenario_3d_biased,
    "2d_controls": _scenario_2d_controls,
    "2d_plain": _scenario_2d_plain,
    "1d": _scenario_1d,
}


@pytest.fixture(scope="module", params=sorted(SCENARIOS))
def both(request):
    filt, model, prior, stream, gp = SCENARIOS[request.param]()
    out = {}
    for be in ("compiled", "reference"):
        out[be] = run_filter(filt, model, prior, stream, gate_prob=gp or None, backend=be)
    return filt, out["compiled"], out["reference"]


def test_compiled_grid_equals_reference(both) -> None:
    filt, c, r = both
    assert c.backend == "grid" and r.backend == "reference"
    n_rejected = sum(int((~tr.accepted).sum()) for tr in c.traces.values())
    assert n_rejected > 0 or filt.grid.ndim != 3  # the 3-D run exercises the gates
    h = min(filt.grid.resolution)
    np.testing.assert_array_equal(c.t, r.t)
    np.testing.assert_allclose(c.mean, r.mean, rtol=0, atol=1e-9 * h)
    np.testing.assert_allclose(c.mean_pred, r.mean_pred, rtol=0, atol=1e-9 * h)
    np.testing.assert_allclose(c.cov, r.cov, rtol=0, atol=1e-9 * h**2)
    np.testing.assert_allclose(c.cov_pred, r.cov_pred, rtol=0, atol=1e-9 * h**2)
    assert np.all(np.isnan(c.cross))
    assert list(c.traces) == list(r.traces)
    for name, tc in c.traces.items():
        tr = r.traces[name]
        np.testing.assert_array_equal(tc.row, tr.row)
        np.testing.assert_array_equal(tc.accepted, tr.accepted)
        np.testing.assert_allclose(tc.innovation, tr.innovation, rtol=0, atol=1e-9)
        np.testing.assert_allclose(tc.S, tr.S, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(tc.nis, tr.nis, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(tc.loglik, tr.loglik, rtol=0, atol=1e-9)


def test_the_gates_reject_in_the_3d_scenario() -> None:
    filt, model, prior, stream, _ = _scenario_3d()
    res = run_filter(filt, model, prior, stream, gate_prob={"r2": 0.5}, backend="compiled")
    acc = res.traces["r2"].accepted
    assert acc.any() and not acc.all()


def test_supports_names_the_unsupported_piece() -> None:
    filt, model, prior, _, _ = _scenario_3d()
    assert backend.supports(filt, model, prior) is None
    dense = GridFilter(filt.grid, mode="dense")
    assert "dense" in str(backend.supports(dense, model, prior))
    cv = StateSpaceModel(ConstantVelocity(dims=3), {})
    assert "ConstantVelocity" in str(backend.supports(filt, cv, prior))
    lin = StateSpaceModel(LinearMotion(np.eye(3), np.eye(3) * 0.01), model.sensors)
    assert "LinearMotion" in str(backend.supports(filt, lin, prior))
    fs = FunctionSensor(lambda x: x[..., :1], 1, [[0.01]])
    odd = StateSpaceModel(model.motion, {**model.sensors, "odd": fs})
    why = backend.supports(filt, odd, prior)
    assert "'odd'" in str(why) and "FunctionSensor" in str(why)
    assert "prior" in str(backend.supports(filt, model, np.zeros(3)))
    assert not backend.handles(object())
    stream = Stream.merge({"odd": (np.array([0.0]), np.array([[1.0]]))})
    with pytest.raises(ConfigError, match="'odd'"):
        run_filter(filt, odd, prior, stream, backend="compiled")
    res = run_filter(filt, odd, prior, stream, backend="auto")
    assert res.backend == "reference" and "'odd'" in res.backend_reason


def test_mass_leaving_the_grid_names_the_prediction() -> None:
    grid = Grid.regular(0.0, 1.0, 0.05)
    model = StateSpaceModel(RandomWalk(dims=1, sigma_rate=0.01), {}, controls={"v"})
    stream = Stream.merge({"v": (np.array([0.0, 1.0, 2.0]), np.array([[5.0], [5.0], [5.0]]))})
    for be in ("compiled", "reference"):
        with pytest.raises(NumericalError, match="left the grid"):
            run_filter(GridFilter(grid), model, Gaussian([0.5], [[0.01]]), stream, backend=be)


def test_zero_likelihood_names_the_stream_position() -> None:
    grid = Grid.regular([0.0, 0.0], [2.0, 2.0], 0.05)
    sensors = {"nlos": UwbRange((1.0, 1.0), dims=2, noise=Nlos(0.05))}
    model = StateSpaceModel(RandomWalk(dims=2, sigma_rate=0.1), sensors)
    # a range of -1 m is impossible under a positive NLOS error
    stream = Stream.merge({"nlos": (np.array([0.0, 0.1]), np.array([[0.5], [-1.0]]))})
    prior = Gaussian([1.0, 1.0], np.eye(2) * 0.1)
    msgs = []
    for be in ("compiled", "reference"):
        with pytest.raises(NumericalError, match="zero likelihood") as exc:
            run_filter(GridFilter(grid), model, prior, stream, backend=be)
        msgs.append(str(exc.value))
    assert all("stream position 1" in m and "'nlos'" in m for m in msgs)
