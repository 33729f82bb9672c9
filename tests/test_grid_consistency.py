"""The grid filter's reported mean and covariance are consistent when the ranges are biased.

Issue 10: the grid's 2-D UWB runs of the default campaign were reported about 0.07 m sd while
0.4 m off (NEES in bounds 0.03): the per-anchor range biases (:class:`RangeBias`) were held
as independent marginals, which drops the position-bias correlation the ranges create. They
are now held given the position, ``b | x ~ N(m + G x, P)``. Against independent answers:

* a linear-Gaussian problem (anchors 1e6 m away, so ``h`` is affine over the grid to 1e-6 m;
  static biases, random-walk position, measurements drawn from the model): the grid's mean
  and covariance equal the Kalman filter on the augmented state ``[x, y, b_1, b_2, b_3]``.
  With ``G`` in the belief, every step is exact for a Gaussian belief, so what is left is the
  grid's midpoint rule (a Gaussian of sd ``s`` sampled at cells of ``h``: relative error of
  order ``exp(-2 pi^2 s^2 / h^2)``, nil at s / h ~ 7) and the convolution kernel's
  truncation, both far below the 1e-4 (mean, in sds) and 1e-4 (covariance, relative) allowed;
  the product-of-marginals form is off by ~2 sd there;
* a Monte Carlo over seeds of a small 2-D room with the biases drawn from their prior: the
  seed-average NEES at the last epoch lies in its two-sided chi-square 95 % interval (the
  product-of-marginals form: 34, against the interval [1.35, 2.78]);
* the compiled backend equals the reference with walking biases (1e-9 of a cell).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from roboloc.core.belief import Gaussian
from roboloc.filters.grid import Grid, GridFilter, RangeBias
from roboloc.models.motion import RandomWalk
from roboloc.models.noise import Gaussian1D
from roboloc.models.sensors import UwbRange

SIG = 0.1  # range noise sd (m)
S0 = 0.3  # bias prior sd (m)
Q_RATE = 0.1  # random-walk intensity (m / sqrt(s))


def _kf_update(m, P, z, h0, J, slot):
    """Kalman update of the augmented state [x, y, b...] with z = h0 + J (x - x_lin) + b + e."""
    H = np.zeros(m.shape[0])
    H[:2] = J
    H[2 + slot] = 1.0
    S = H @ P @ H + SIG**2
    K = P @ H / S
    return m + K * (z - h0 - m[2 + slot]), P - np.outer(K, H @ P)


def test_linear_gaussian_biases_equal_the_kalman_filter() -> None:
    grid = Grid.regular([-3.0, -3.0], [3.0, 3.0], 0.025)
    anchors = [(-1e6, 0.0), (0.0, -1e6), (1e6, 1e6)]
    sens = [UwbRange(a, dims=2, noise=Gaussian1D(SIG, bias=0.02)) for a in anchors]
    motion = RandomWalk(dims=2, sigma_rate=Q_RATE)
    filt = GridFilter(grid, range_bias=RangeBias(sigma0=S0, widen_prior=False))
    P0 = np.diag([0.2**2, 0.25**2])
    x0 = np.array([0.1, -0.05])
    rng = np.random.default_rng(7)
    truth = x0 + np.sqrt(np.diag(P0)) * rng.standard_normal(2)
    bias = S0 * rng.standard_normal(3)
    belief = filt.initialize(Gaussian(x0, P0))
    m = np.concatenate([x0, np.zeros(3)])
    P = np.zeros((5, 5))
    P[:2, :2] = P0
    P[2:, 2:] = S0**2 * np.eye(3)
    dt = 0.5
    worst_m = worst_c = 0.0
    for k in range(12):
        if k:
            truth = truth + Q_RATE * np.sqrt(dt) * rng.standard_normal(2)
            belief, _ = filt.predict(belief, motion, None, dt)
            P[:2, :2] += Q_RATE**2 * dt * np.eye(2)
        for i, s in enumerate(sens[: 2 + k % 2]):
            z = float(s.h(truth)[0]) + bias[i] + SIG * float(rng.standard_normal())
            belief, info = filt.update(belief, s, np.array([z]))
            assert info.accepted
            d = m[:2] - np.asarray(s.anchor)
            m, P = _kf_update(m, P, z, float(s.h(m[:2])[0]), d / np.linalg.norm(d), i)
        sd = np.sqrt(np.diag(P[:2, :2]))
        worst_m = max(worst_m, float(np.max(np.abs(belief.mean - m[:2]) / sd)))
        worst_c = max(worst_c, float(np.max(np.abs(belief.cov - P[:2, :2])) / np.max(sd**2)))
    assert worst_m < 1e-4
    assert worst_c < 1e-4
    # the bias marginals too
    for i, s in enumerate(sens):
        mu, var = next(v for k_, v in belief.range_bias.items() if k_[1] == s.anchor)
        assert mu == pytest.approx(m[2 + i], abs=1e-4 * np.sqrt(P[2 + i, 2 + i]))
        assert var == pytest.approx(P[2 + i, 2 + i], rel=1e-4)


def _room_run(seed: int, n_epochs: int) -> float:
    """NEES of the grid (reference steps) at the last epoch of a random-walk run in a 4 m x 4 m
    room, 4 anchors at 2 m height, static biases drawn from N(0, S0^2)."""
    rng = np.random.default_rng(seed)
    grid = Grid.regular([-1.0, -1.0], [5.0, 5.0], 0.05)
    anchors = [(0.0, 0.0, 2.0), (4.0, 0.0, 2.0), (4.0, 4.0, 2.0), (0.0, 4.0, 2.0)]
    sens = [UwbRange(a, dims=2, tag_height=0.3, noise=Gaussian1D(SIG)) for a in anchors]
    motion = RandomWalk(dims=2, sigma_rate=Q_RATE)
    filt = GridFilter(grid, range_bias=RangeBias(sigma0=S0, widen_prior=False))
    P0 = np.diag([0.3**2, 0.3**2])
    x0 = np.array([2.0, 2.0])
    x = x0 + 0.3 * rng.standard_normal(2)
    bias = S0 * rng.standard_normal(4)
    belief = filt.initialize(Gaussian(x0, P0))
    dt = 0.2
    for k in range(n_epochs):
        if k:
            x = x + Q_RATE * np.sqrt(dt) * rng.standard_normal(2)
            belief, _ = filt.predict(belief, motion, None, dt)
        for i, s in enumerate(sens):
            z = float(s.h(x)[0]) + bias[i] + SIG * float(rng.standard_normal())
            belief, _ = filt.update(belief, s, np.array([z]))
    e = belief.mean - x
    return float(e @ np.linalg.solve(belief.cov, e))


def test_monte_carlo_nees_inside_its_chi_square_interval() -> None:
    n_seeds = 30
    nees = np.array([_room_run(1000 + s, 25) for s in range(n_seeds)])
    lo, hi = chi2.ppf([0.025, 0.975], 2 * n_seeds) / n_seeds
    assert lo < float(nees.mean()) < hi, (float(nees.mean()), lo, hi)


def test_compiled_equals_reference_with_walking_biases() -> None:
    """The compiled backend keeps the same b | x ~ N(m + G x, P) through a random walk of the
    biases (what ``roboloc run`` uses), ranges and a TDOA pair, a gate: 1e-9 of a cell."""
    from roboloc.core.model import StateSpaceModel
    from roboloc.core.stream import Stream
    from roboloc.filters.run import run_filter
    from roboloc.models.sensors import UwbTdoa

    rng = np.random.default_rng(11)
    anchors = [(0.0, 0.0, 2.0), (4.0, 0.0, 2.0), (4.0, 4.0, 2.0), (0.0, 4.0, 2.0)]
    sensors: dict = {
        f"r{i}": UwbRange(a, dims=2, tag_height=0.3, noise=Gaussian1D(SIG, bias=0.03))
        for i, a in enumerate(anchors)
    }
    sensors["td"] = UwbTdoa(anchors[0], anchors[2], dims=2, tag_height=0.3)
    model = StateSpaceModel(RandomWalk(dims=2, sigma_rate=0.2), sensors)
    off = {"r1": 0.4}  # an anchor in NLOS
    parts = {}
    for name, s in sensors.items():
        t = np.arange(0.0, 6.0, 0.1) + 0.01 * (sum(map(ord, name)) % 7)
        x = np.column_stack([1.5 + 0.2 * t, 2.0 + 0.3 * np.sin(t)])
        z = np.array([s.sample(xx, rng) for xx in x]).reshape(t.shape[0], -1) + off.get(name, 0.0)
        parts[name] = (t, z)
    stream = Stream.merge(parts)
    grid = Grid.regular([-1.0, -1.0], [5.0, 5.0], 0.05)
    filt = GridFilter(grid, range_bias=RangeBias(sigma0=S0, walk=0.05))
    prior = Gaussian(np.array([1.6, 2.1]), np.diag([0.1, 0.1]))
    gp = {"r1": 0.99}
    c = run_filter(filt, model, prior, stream, gate_prob=gp, backend="compiled")
    r = run_filter(filt, model, prior, stream, gate_prob=gp, backend="reference")
    assert c.backend == "grid" and r.backend == "reference"
    h = 0.05
    np.testing.assert_allclose(c.mean, r.mean, rtol=0, atol=1e-9 * h)
    np.testing.assert_allclose(c.cov, r.cov, rtol=0, atol=1e-9 * h**2)
    np.testing.assert_allclose(c.mean_pred, r.mean_pred, rtol=0, atol=1e-9 * h)
    for name, tc in c.traces.items():
        tr = r.traces[name]
        np.testing.assert_array_equal(tc.accepted, tr.accepted)
        np.testing.assert_allclose(tc.nis, tr.nis, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(tc.loglik, tr.loglik, rtol=1e-9, atol=1e-9)
