"""The particle kernels' fast pieces against their general forms.

* :func:`~roboloc.filters.backends._fastexp.exp_fast` against ``numpy.exp`` (within 1 ulp over
  the normal range; libm's values outside it).
* The particle backend's range update without a call per particle (Gaussian noise) against
  the general sensor / density path: a Gaussian range noise and the same Gaussian written as
  a one-component mixture (which the backend evaluates through the general path) give the
  same arithmetic, so the two runs must agree to the last bit, with range-bias states, in
  2-D and 3-D, and with a planar tag against 3-D anchors.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from numba import njit

from roboloc.core.belief import Gaussian
from roboloc.core.model import StateSpaceModel
from roboloc.core.stream import Measurement, Stream
from roboloc.filters.backends._fastexp import exp_fast, exp_minus
from roboloc.filters.particle import ParticleFilter
from roboloc.filters.run import run_filter
from roboloc.models.augment import BiasedRange, RangeBiasMotion
from roboloc.models.motion import ConstantVelocity
from roboloc.models.noise import Gaussian1D, GaussianMixture2
from roboloc.models.sensors import UwbRange


@njit(cache=True)
def _exp_many(x: np.ndarray) -> np.ndarray:
    out = np.empty(x.shape[0])
    for i in range(x.shape[0]):
        out[i] = exp_fast(x[i])
    return out


def test_exp_fast_is_within_one_ulp_of_numpy() -> None:
    rng = np.random.default_rng(3)
    x = np.concatenate(
        [
            np.linspace(-707.9, 708.9, 400_001),
            -np.abs(rng.standard_normal(200_000)) * 40.0,  # log-weight differences
            rng.uniform(-1e-3, 1e-3, 50_000),
            [0.0, -0.0, 1.0, -1.0, math.log(2.0), -math.log(2.0)],
        ]
    )
    got = _exp_many(x)
    want = np.exp(x)
    ulps = np.abs(got - want) / np.spacing(want)
    assert ulps.max() <= 1.0, f"max error {ulps.max()} ulp at x = {x[np.argmax(ulps)]}"
    assert got[-6] == 1.0 and got[-5] == 1.0


def test_exp_fast_edges_are_libm() -> None:
    # -746 is where exp_fast returns +0 itself; around it libm's subnormal / zero results
    x = np.array(
        [
            *(-np.inf, -1e4, -746.5, -746.0, np.nextafter(-746.0, 0.0), -745.2, -745.1332),
            *(-745.0, -720.0, -708.5, 709.5, 709.78, 710.0, np.inf),
        ]
    )
    with np.errstate(over="ignore"):
        want = np.exp(x)
    np.testing.assert_array_equal(_exp_many(x), want)
    assert math.isnan(_exp_many(np.array([np.nan]))[0])


@njit(cache=True)
def _exp_minus_many(x: np.ndarray, c: float) -> np.ndarray:
    out = np.empty(x.shape[0])
    exp_minus(x, c, out)
    return out


def test_exp_minus_equals_exp_fast_elementwise() -> None:
    """The vectorised loop gives exp_fast's bits, with arguments outside the fast range (NaN,
    infinities, subnormal and zero results) mixed into the same array, and without any."""
    rng = np.random.default_rng(5)
    inside = -np.abs(rng.standard_normal(5000)) * 50.0
    edges = np.array(
        [
            *(np.nan, -np.inf, np.inf, -1e4, -746.0, -745.5, -720.0, -708.0, -707.999),
            *(708.9, 709.0, 709.5, 800.0),
        ]
    )
    mixed = inside.copy()
    mixed[rng.choice(mixed.size, edges.size, replace=False)] = edges
    low = np.linspace(-712.0, -690.0, 2201)  # across the fast range's lower edge
    for x, c in ((inside, 0.0), (mixed, 0.0), (mixed, -3.25), (inside + 700.0, 1.5), (low, 0.0)):
        want = _exp_many(x - c)
        got = _exp_minus_many(x, c)
        np.testing.assert_array_equal(got, want)


# --------------------------------------------------------------------------------------------
# the range update without a call per particle
# --------------------------------------------------------------------------------------------


def _as_mixture(g: Gaussian1D) -> GaussianMixture2:
    return GaussianMixture2(g.sigma, 1.0, 0.0, g.bias)


def _case(kind: str, noise_of):  # type: ignore[no-untyped-def]
    """(model, prior, stream) for one geometry; ``noise_of(Gaussian1D) -> noise``."""
    g = Gaussian1D(0.15)
    if kind == "2d":
        anchors = [(0.0, 0.0), (8.0, 0.0), (8.0, 6.0), (0.0, 6.0)]
        sens = {f"a{i}": UwbRange(a, state_dim=4, noise=noise_of(g)) for i, a in enumerate(anchors)}
        motion = ConstantVelocity(2, 0.4)
        x0 = np.array([3.0, 2.0, 0.4, 0.1])
    elif kind == "3d":
        anchors = [(0.0, 0.0, 2.5), (8.0, 0.0, 0.3), (8.0, 6.0, 2.5), (0.0, 6.0, 0.3)]
        sens = {
            f"a{i}": UwbRange(a, state_dim=6, dims=3, noise=noise_of(g))
            for i, a in enumerate(anchors)
        }
        motion = ConstantVelocity(3, 0.4)
        x0 = np.array([3.0, 2.0, 1.0, 0.4, 0.1, 0.0])
    elif kind == "tag_height":  # planar state, anchors at their heights
        anchors = [(0.0, 0.0, 2.5), (8.0, 0.0, 2.4), (8.0, 6.0, 2.6), (0.0, 6.0, 2.5)]
        sens = {
            f"a{i}": UwbRange(a, state_dim=4, tag_height=0.4, noise=noise_of(g))
            for i, a in enumerate(anchors)
        }
        motion = ConstantVelocity(2, 0.4)
        x0 = np.array([3.0, 2.0, 0.4, 0.1])
    else:  # "bias": per-anchor range-bias states
        anchors = [(0.0, 0.0), (8.0, 0.0), (8.0, 6.0), (0.0, 6.0)]
        base = [UwbRange(a, state_dim=4, noise=noise_of(g)) for a in anchors]
        motion = RangeBiasMotion(ConstantVelocity(2, 0.4), 4, 0.02)
        sens = {f"a{i}": BiasedRange(s, 4 + i, 8) for i, s in enumerate(base)}
        x0 = np.array([3.0, 2.0, 0.4, 0.1, 0.1, -0.05, 0.0, 0.2])
    model = StateSpaceModel(motion, sens)
    n = x0.shape[0]
    rng = np.random.default_rng(11)
    x = x0.copy()
    ms = []
    for k in range(1, 31):
        x = model.motion.sample(x[None], None, 0.1, rng)[0]
        for name, s in model.sensors.items():
            if k % 7 == 3 and name == "a1":
                continue  # a missing range now and then
            ms.append(Measurement(0.1 * k, name, np.atleast_1d(s.sample(x[None], rng)[0])))
    stream = Stream(ms)
    prior = Gaussian(x0, np.diag([0.3] * n) ** 2)
    return model, prior, stream


@pytest.mark.parametrize("kind", ["2d", "3d", "tag_height", "bias"])
def test_range_fast_path_equals_general_path(kind: str) -> None:
    fast, prior, stream = _case(kind, lambda g: g)  # the data come from this model
    general = _case(kind, _as_mixture)[0]
    pf = ParticleFilter(n_particles=3000)
    a = run_filter(pf, fast, prior, stream, rng=5, backend="compiled")
    b = run_filter(pf, general, prior, stream, rng=5, backend="compiled")
    assert a.backend == b.backend == "particle"
    assert a.resampled.any()
    for x, y in ((a.mean, b.mean), (a.cov, b.cov), (a.ess, b.ess)):
        np.testing.assert_array_equal(x, y)
    for name in a.traces:
        np.testing.assert_array_equal(a.traces[name].loglik, b.traces[name].loglik)
