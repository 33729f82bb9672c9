"""The compiled particle sampler of the 3-D strapdown inertial motion against the reference.

Independent answers: ``Inertial3D.f`` (the numpy mean propagation, to 1e-12, near a half
turn included), ``Inertial3D.sample`` / ``RangeBiasMotion.sample`` with a numpy
Generator (one prediction step: means and covariances within Monte Carlo error), and the
reference particle filter on a short simulated 3-D flight (seed-averaged estimates within
Monte Carlo error). Reproducibility: same seed -> identical arrays, one thread vs two ->
identical arrays.
"""

from __future__ import annotations

import math
from typing import Any

import numba
import numpy as np
import pytest
from scipy.stats import norm

from roboloc.core.belief import Gaussian
from roboloc.core.model import StateSpaceModel
from roboloc.core.stream import Measurement, Stream
from roboloc.filters.backends import _random
from roboloc.filters.backends import particle as backend
from roboloc.filters.particle import ParticleFilter
from roboloc.filters.run import run_filter
from roboloc.models.augment import BiasedRange, RangeBiasMotion
from roboloc.models.inertial3d import Inertial3D
from roboloc.models.sensors import Barometer, UwbRange

G = 9.80665


def _random_case(rng: np.random.Generator, n: int, kind: int) -> tuple[np.ndarray, ...]:
    """A state, control and step; kind 0: |phi| near pi, 1: tiny |phi|, 2: anything."""
    x = rng.standard_normal(n) * np.r_[np.full(6, 2.0), np.ones(3), np.full(n - 9, 0.1)]
    ax = rng.standard_normal(3)
    ax /= np.linalg.norm(ax)
    if kind == 0:
        x[6:9] = ax * (math.pi - 10.0 ** rng.uniform(-9.0, 0.0))
    elif kind == 1:
        x[6:9] = ax * rng.uniform(0.0, 2e-4)
    else:
        x[6:9] = ax * rng.uniform(0.0, math.pi)
    u = np.r_[rng.standard_normal(3) * 3.0 + [0.0, 0.0, G], rng.standard_normal(3)]
    h = float(rng.uniform(1e-4, 0.05))
    return x, u, np.array([h])


@pytest.mark.parametrize("bias", [True, False])
def test_compiled_f_equals_reference_f(bias: bool) -> None:
    """One sub-step of the compiled f equals Inertial3D.f on 4000 random cases, every state to
    1e-12, within 1e-3 rad of a half turn included (``so3_log``'s quaternion route is well
    conditioned there; the arccos route it replaced needed 1e-14 / (pi - |phi|)^2)."""
    m = Inertial3D(bias=bias)
    n = m.dim
    rng = np.random.default_rng(11 if bias else 12)
    S = np.empty((5, 3, 3))
    out = np.empty(n)
    n_pi = 0
    for i in range(4000):
        x, u, hh = _random_case(rng, n, i % 3)
        h = float(hh[0])
        backend._ins3_f(G, bias, x, u, h, out, S)
        ref = m.f(x, u, h)
        keep = np.r_[0:6, 9:n]
        np.testing.assert_allclose(out[keep], ref[keep], rtol=0.0, atol=1e-12)
        n_pi += math.pi - float(np.linalg.norm(ref[6:9])) < 1e-3
        np.testing.assert_allclose(out[6:9], ref[6:9], rtol=0.0, atol=1e-12)
    assert n_pi > 50  # cases near a half turn were exercised


# --------------------------------------------------------------------------------------------
# one prediction step: the compiled draw against the numpy sample
# --------------------------------------------------------------------------------------------

#: Family-wise false-alarm probability of each moment comparison below.
ALPHA = 1e-4


def _compiled_draws(
    motion: Any, x0: np.ndarray, u: np.ndarray, dt: float, N: int, seed: int
) -> np.ndarray:
    """N draws of the compiled sampler (`_sample`, as the fused pass calls it) from x0."""
    model = StateSpaceModel(
        motion, {"baro": Barometer(int(motion.dim), 2)}, controls=frozenset({"imu"})
    )
    spec, why = backend._motion_spec(model)
    assert why is None
    n = int(spec.dim)
    mp = np.array(spec.params)
    nd = backend._n_draws(int(spec.kind), mp, n)
    st = _random.stream_states(seed, 1)
    zx, zr = _random.zig_tables()
    xin = np.asarray(x0, dtype=np.float64)
    uu = np.empty(6)
    Qb = np.zeros((n, n))
    Lb = np.zeros((n, n))
    S3 = np.empty((5, 3, 3))
    eps = np.empty(n + 8)
    out = np.empty((N, n))
    xi = np.empty(n)
    for i in range(N):
        backend._sample(
            int(spec.kind), mp, xin, u, uu, dt, math.sqrt(dt), Lb, Qb, Lb, S3, eps, nd, xi, st, 0,
            zx, zr,
        )  # fmt: skip
        out[i] = xi
    return out


def _moments_agree(a: np.ndarray, b: np.ndarray) -> None:
    """Means and covariances of two independent samples agree within Monte Carlo error.

    Per coordinate ``z = (mean_a - mean_b) / sqrt(var_a / N_a + var_b / N_b)``; per entry of
    the covariance the same with the sample variances of the centred products
    ``(x_i - m_i)(x_j - m_j)`` (distribution free: the covariance entry is the mean of these
    products, its standard error their standard deviation / sqrt(N), to O(1/N) for the
    estimated centre). Two-sided, Bonferroni-corrected over the entries at ALPHA.
    """
    n = a.shape[1]
    zm = norm.isf(ALPHA / (2.0 * n))
    se = np.sqrt(a.var(axis=0, ddof=1) / a.shape[0] + b.var(axis=0, ddof=1) / b.shape[0])
    z = (a.mean(axis=0) - b.mean(axis=0)) / se
    assert np.all(np.abs(z) < zm), (np.abs(z).max(), zm)
    ca = a - a.mean(axis=0)
    cb = b - b.mean(axis=0)
    iu = np.tril_indices(n)
    pa = ca[:, iu[0]] * ca[:, iu[1]]
    pb = cb[:, iu[0]] * cb[:, iu[1]]
    zc = norm.isf(ALPHA / (2.0 * iu[0].size))
    sec = np.sqrt(pa.var(axis=0, ddof=1) / a.shape[0] + pb.var(axis=0, ddof=1) / b.shape[0])
    zz = (pa.mean(axis=0) - pb.mean(axis=0)) / sec
    assert np.all(np.abs(zz) < zc), (np.abs(zz).max(), zc)


def _state(n: int) -> np.ndarray:
    x = np.zeros(n)
    x[0:6] = [1.0, 2.0, 0.5, 0.6, -0.3, 0.1]
    x[6:9] = [0.4, -2.2, 1.9]  # |phi| = 2.93 rad: a turn of 0.2 rad reaches a half turn
    if n >= 15:
        x[9:15] = [0.05, -0.02, 0.1, 0.01, -0.02, 0.015]
    x[15:] = 0.3
    return x


MOTIONS = [
    Inertial3D(accel_noise=0.3, gyro_noise=0.2, accel_bias_walk=0.05, gyro_bias_walk=0.02),
    Inertial3D(accel_noise=0.3, gyro_noise=0.2, bias=False, substeps=5),
    RangeBiasMotion(Inertial3D(accel_noise=0.3, gyro_noise=0.2, accel_bias_walk=0.05), 2, 0.1),
]


@pytest.mark.parametrize("motion", MOTIONS, ids=["bias", "no_bias", "range_bias"])
def test_one_prediction_matches_numpy_sample(motion: Any) -> None:
    n = int(motion.dim)
    x0 = _state(n)
    u = np.array([0.4, -0.3, G + 0.2, 0.5, 1.5, -2.0])
    dt = 0.1
    N = 40_000
    a = _compiled_draws(motion, x0, u, dt, N, 3)
    b = motion.sample(np.tile(x0, (N, 1)), u, dt, np.random.default_rng(4))
    _moments_agree(a, b)
    # sensitivity: a single noise draw over dt (substeps = 1) is told apart
    if isinstance(motion, Inertial3D) and motion.bias:
        one = Inertial3D(0.3, 0.2, 0.05, 0.02, substeps=1)
        c = one.sample(np.tile(x0, (N, 1)), u, dt, np.random.default_rng(5))
        with pytest.raises(AssertionError):
            _moments_agree(a, c)


def test_supports_inertial3d_and_names_error_state() -> None:
    pf = ParticleFilter(n_particles=100)
    prior = Gaussian(np.zeros(15), np.eye(15))
    sens = {"baro": Barometer(15, 2)}
    ok = StateSpaceModel(Inertial3D(), sens, controls=frozenset({"imu"}))
    assert backend.supports(pf, ok, prior) is None
    es = StateSpaceModel(Inertial3D(error_state=True), sens, controls=frozenset({"imu"}))
    assert "error_state=True" in str(backend.supports(pf, es, prior))


# --------------------------------------------------------------------------------------------
# a short 3-D flight: compiled vs reference particle filter
# --------------------------------------------------------------------------------------------

ANCHORS3 = [(0.0, 0.0, 0.3), (8.0, 0.0, 2.5), (8.0, 6.0, 0.3), (0.0, 6.0, 2.5)]


@pytest.fixture(scope="module")
def flight() -> tuple[Any, ...]:
    """Inertial3D (15 states) with 4 range-bias states, biased 3-D UWB ranges and a
    barometer, 25 epochs of 0.05 s: the IMU first, then every sensor, each epoch."""
    n0, K = 15, 4
    n = n0 + K
    motion = RangeBiasMotion(Inertial3D(accel_noise=0.05, gyro_noise=0.01), K, 0.01)
    sens: dict = {
        f"uwb{i}": BiasedRange(UwbRange(a, state_dim=n0, dims=3), n0 + i, n)
        for i, a in enumerate(ANCHORS3)
    }
    sens["baro"] = Barometer(n, 2)
    model = StateSpaceModel(motion, sens, controls=frozenset({"imu"}))
    rng = np.random.default_rng(8)
    x = np.zeros(n)
    x[0:6] = [3.0, 2.0, 1.0, 0.5, 0.2, 0.0]
    x[6:9] = [0.0, 0.0, 0.3]
    x[n0:] = [0.05, -0.05, 0.1, 0.0]
    dt = 0.05
    ms = []
    truth = []
    for k in range(1, 26):
        t = k * dt
        u = np.array([0.3 * math.sin(t), 0.2, G, 0.0, 0.05, 0.4])
        ms.append(Measurement((k - 1) * dt, "imu", u))
        x = motion.sample(x[None], u, dt, rng)[0]
        truth.append(x.copy())
        for nm, s in sens.items():
            ms.append(Measurement(t, nm, np.atleast_1d(s.sample(x[None], rng)[0])))
    sd = np.r_[[0.2] * 3, [0.1] * 3, [0.05] * 3, [0.02] * 6, [0.1] * K]
    m0 = np.r_[[3.0, 2.0, 1.0, 0.5, 0.2, 0.0, 0.0, 0.0, 0.3], np.zeros(6 + K)]
    prior = Gaussian(m0, np.diag(sd**2))
    return model, Stream(ms), prior, np.array(truth), ms[0].z


def _run(model: Any, prior: Any, stream: Any, seed: int, name: str, u0: Any, N: int = 1000) -> Any:
    pf = ParticleFilter(n_particles=N)
    return run_filter(pf, model, prior, stream, rng=seed, t0=0.0, backend=name, u0=u0)


def _agreement(a: list, b: list) -> float:
    """Mean over entries of z^2, z = (mean_a - mean_b) / sqrt(var_a / M + var_b / M) over M
    seeds per side; about 1.25 (t with 2(M - 1) dof) when both estimate the same thing."""
    A = np.asarray(a)
    B = np.asarray(b)
    M = A.shape[0]
    se2 = (A.var(axis=0, ddof=1) + B.var(axis=0, ddof=1)) / M
    return float(np.mean((A.mean(axis=0) - B.mean(axis=0)) ** 2 / np.maximum(se2, 1e-300)))


def test_flight_matches_reference_particle_filter(flight: tuple[Any, ...]) -> None:
    """6 seeds of each filter: the seed-averaged position / velocity / attitude track and the
    ESS agree within Monte Carlo error (mean z^2 < 3, as the planar backend tests), and the
    position error is of the same size."""
    model, stream, prior, truth, u0 = flight
    stats: dict[str, list] = {"reference": [], "compiled": []}
    err: dict[str, list] = {"reference": [], "compiled": []}
    for name in stats:
        for seed in range(6):
            r = _run(model, prior, stream, 200 + seed, name, u0)
            assert r.backend == ("particle" if name == "compiled" else "reference")
            stats[name].append(np.concatenate([r.mean[:, :9].ravel(), r.ess / 1000.0]))
            err[name].append(np.linalg.norm(r.mean[1:, :3] - truth[:, :3], axis=1).mean())
    assert _agreement(stats["compiled"], stats["reference"]) < 3.0
    ec, er = np.asarray(err["compiled"]), np.asarray(err["reference"])
    se = math.sqrt((ec.var(ddof=1) + er.var(ddof=1)) / ec.size)
    assert abs(ec.mean() - er.mean()) < 4.0 * se + 1e-9


def _arrays(res: Any) -> list[np.ndarray]:
    out = [res.mean, res.cov, res.mean_pred, res.cov_pred, res.ess, res.resampled]
    for tr in res.traces.values():
        out += [tr.innovation, tr.S, tr.nis, tr.loglik, tr.accepted]
    return out


def test_flight_same_seed_same_result_any_thread_count(
    flight: tuple[Any, ...], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(backend, "PARALLEL_MIN_PARTICLES", 0)  # force the parallel kernels
    model, stream, prior, _, u0 = flight
    old = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        a = _run(model, prior, stream, 42, "compiled", u0, N=2000)
        numba.set_num_threads(min(2, int(getattr(numba.config, "NUMBA_NUM_THREADS", 1))))
        b = _run(model, prior, stream, 42, "compiled", u0, N=2000)
        c = _run(model, prior, stream, 42, "compiled", u0, N=2000)
    finally:
        numba.set_num_threads(old)
    d = _run(model, prior, stream, 43, "compiled", u0, N=2000)
    assert a.resampled.any()
    for x, y, z in zip(_arrays(a), _arrays(b), _arrays(c), strict=True):
        np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(x, z)
    assert not np.array_equal(a.mean, d.mean)
