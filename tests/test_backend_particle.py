"""The compiled particle-filter backend against the reference ParticleFilter.

Independent answers: the reference noise families' ``logpdf`` (compiled densities to 1e-12),
the reference resamplers' offspring-count laws, the exact Kalman filter on a linear-Gaussian
model, and the reference particle filter (means and covariances within Monte Carlo error over
seeds). Reproducibility: same seed -> identical arrays; one thread vs two -> identical arrays.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import pytest
from numba import njit

from roboloc.core.belief import Gaussian
from roboloc.core.model import StateSpaceModel
from roboloc.core.stream import Measurement, Stream
from roboloc.errors import ConfigError, NumericalError
from roboloc.filters.backends import _random
from roboloc.filters.backends import particle as backend
from roboloc.filters.backends._noise import noise_logpdf_many
from roboloc.filters.kalman import KalmanFilter
from roboloc.filters.particle import LinearGaussianProposal, ParticleFilter
from roboloc.filters.run import run_filter
from roboloc.models.augment import BiasedRange, RangeBiasMotion
from roboloc.models.base import FunctionMotion
from roboloc.models.imu import InertialPlanar, InertialPlanarBias
from roboloc.models.motion import (
    ConstantTurnRate,
    ConstantVelocity,
    DifferentialDrive,
    RandomWalk,
    Unicycle,
)
from roboloc.models.noise import Dropout, Gaussian1D, GaussianMixture2, Nlos, StudentT
from roboloc.models.sensors import Barometer, PositionFix, UwbRange

# --------------------------------------------------------------------------------------------
# compiled noise densities
# --------------------------------------------------------------------------------------------

FAMILIES = [
    Gaussian1D(0.3, 0.1),
    Gaussian1D(2.0),
    StudentT(0.2, 1.5, 0.05),
    StudentT(0.2, 5.0),
    StudentT(1.3, 0.7, -0.4),
    Nlos(0.3),
    Nlos(0.3, 0.1),
    Nlos(0.3, 0.5),
    GaussianMixture2(0.1, 1.0, 0.2, 0.0, 0.5),
    GaussianMixture2(0.1, 1.0, 0.0),
    GaussianMixture2(0.1, 1.0, 1.0, 0.3, -0.2),
]


@pytest.mark.parametrize("fam", FAMILIES, ids=lambda f: repr(f))
def test_noise_logpdf_equals_reference(fam: object) -> None:
    rng = np.random.default_rng(7)
    e = np.concatenate([rng.standard_normal(2000) * 3.0, rng.standard_t(1.0, 500), [0.0]])
    spec = fam.compiled_spec()  # type: ignore[attr-defined]
    got = noise_logpdf_many(spec.kind, np.asarray(spec.params), e)
    want = fam.logpdf(e)  # type: ignore[attr-defined]
    fin = np.isfinite(want)
    assert np.array_equal(np.isfinite(got), fin)
    assert np.array_equal(got[~fin], want[~fin])
    np.testing.assert_allclose(got[fin], want[fin], rtol=1e-12, atol=1e-12)
    assert spec.mean == fam.mean  # type: ignore[attr-defined]


def test_dropout_logpdf_equals_reference() -> None:
    for p in (0.0, 0.3, 1.0):
        fam = Dropout(p)
        e = np.array([0.0, 1.0, 0.5, -1.0, 2.0])
        spec = fam.compiled_spec()
        with np.errstate(divide="ignore"):
            want = fam.logpdf(e)
        got = noise_logpdf_many(spec.kind, np.asarray(spec.params), e)
        np.testing.assert_array_equal(got, want)


# --------------------------------------------------------------------------------------------
# random streams and resampling
# --------------------------------------------------------------------------------------------


def test_ziggurat_normals_moments() -> None:
    st = _random.stream_states(3, 2)
    zx, zr = _random.zig_tables()
    z = _random.normals(st, 1, 400_000, zx, zr)
    n = z.shape[0]
    # mean, variance and kurtosis within 5 standard errors of N(0, 1)
    assert abs(z.mean()) < 5.0 / math.sqrt(n)
    assert abs(z.var() - 1.0) < 5.0 * math.sqrt(2.0 / n)
    assert abs(np.mean(z**4) - 3.0) < 5.0 * math.sqrt(96.0 / n)
    # tail mass beyond the ziggurat base R = 3.44 (exercises the tail branch)
    p_tail = 2.0 * 0.5 * math.erfc(3.442619855899 / math.sqrt(2.0))
    k = np.count_nonzero(np.abs(z) > 3.442619855899)
    assert abs(k - n * p_tail) < 5.0 * math.sqrt(n * p_tail)


@njit(cache=True)
def _normals_into_many(st: np.ndarray, c: int, n: int, zx: np.ndarray, zr: np.ndarray):  # type: ignore[no-untyped-def]
    out = np.empty(n)
    _random.normals_into(st, c, out, zx, zr)
    return out


def test_block_normals_are_the_per_draw_sequence() -> None:
    """normals_into (state in registers, the wedge / tail draws through memory) gives the
    numbers and the final stream state of one normal() call per draw, in pieces too."""
    zx, zr = _random.zig_tables()
    for seed in (1, 7):
        a = _random.stream_states(seed, 3)
        b = a.copy()
        want = _random.normals(a, 2, 300_001, zx, zr)
        got = np.concatenate(
            [_normals_into_many(b, 2, k, zx, zr) for k in (1, 4, 100_000, 199_996)]
        )
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(a, b)
        assert np.count_nonzero(np.abs(want) > 3.442619855899) > 50  # the tail ran


def test_streams_keyed_by_seed_and_block() -> None:
    a = _random.stream_states(11, 5)
    b = _random.stream_states(11, 8)
    c = _random.stream_states(12, 5)
    np.testing.assert_array_equal(a, b[:5])
    assert not np.any(np.all(a[:, :4] == c[:, :4], axis=1))


@pytest.mark.parametrize("name", sorted(_random.RESAMPLER_CODES))
def test_resample_offspring_counts(name: str) -> None:
    rng = np.random.default_rng(2)
    N = 10_000
    lw = rng.standard_normal(N) * 1.5
    lw[::7] = -np.inf  # dead particles are never drawn
    w = np.exp(lw - lw.max())
    w /= w.sum()
    x = np.arange(N, dtype=np.float64)[:, None] * np.ones((1, 2))
    bounds = _random.block_bounds(N)
    st = _random.stream_states(5, bounds.shape[0])
    zx, _ = _random.zig_tables()
    reps = 30
    counts = np.zeros((reps, N))
    for r in range(reps):
        xo = np.empty_like(x)
        anc = np.full(N, -1, dtype=np.int64)
        cw = np.empty(N)
        off = np.empty(bounds.shape[0])
        _random.resample(
            _random.RESAMPLER_CODES[name],
            x,
            lw,
            float(lw.max()),
            xo,
            anc,
            st,
            zx,
            bounds,
            cw,
            off,
        )
        assert anc.min() >= 0
        np.testing.assert_array_equal(xo, x[anc])
        counts[r] = np.bincount(anc, minlength=N)
    assert np.all(counts[:, ::7] == 0)
    dev = counts - N * w
    if name == "systematic":
        assert np.all(np.abs(dev) < 1.0 + 1e-9)
    elif name == "stratified":
        assert np.all(np.abs(dev) < 2.0 + 1e-9)
    elif name == "residual":
        assert np.all(counts >= np.floor(N * w) - 1e-9)
    # unbiased: E N_i = N w_i, checked on the total count of the heaviest tenth
    heavy = np.argsort(w)[-N // 10 :]
    tot = counts[:, heavy].sum(axis=1)
    want = N * w[heavy].sum()
    # multinomial variance bounds every scheme's
    sd = math.sqrt(N * w[heavy].sum() * (1.0 - w[heavy].sum()) / reps)
    assert abs(tot.mean() - want) < 5.0 * sd + 1e-9


# --------------------------------------------------------------------------------------------
# the filter: shared scenario helpers
# --------------------------------------------------------------------------------------------

ANCHORS = [(0.0, 0.0), (10.0, 0.0), (10.0, 8.0), (0.0, 8.0)]


def _simulate(model: StateSpaceModel, x0: np.ndarray, T: int, dt: float, seed: int, u=None):
    """Truth and a stream: every sensor once per epoch (controls first, if any)."""
    rng = np.random.default_rng(seed)
    x = np.asarray(x0, dtype=np.float64)
    ms = []
    for k in range(1, T + 1):
        x = model.motion.sample(x[None], u, dt, rng)[0]
        if u is not None:
            ms.append(Measurement(k * dt, "odo", np.asarray(u, dtype=np.float64)))
        for nm, sen in model.sensors.items():
            ms.append(Measurement(k * dt, nm, np.atleast_1d(sen.sample(x[None], rng)[0])))
    return Stream(ms)


def _run(filt, model, prior, stream, seed, backend_name, **kw):
    return run_filter(filt, model, prior, stream, rng=seed, t0=0.0, backend=backend_name, **kw)


def _cv_ranges(noise) -> StateSpaceModel:
    sens = {f"uwb{i}": UwbRange(a, state_dim=4, noise=noise) for i, a in enumerate(ANCHORS)}
    return StateSpaceModel(ConstantVelocity(2, 0.5), sens)


PRIOR_CV = Gaussian(np.array([2.0, 3.0, 0.5, 0.2]), np.diag([0.3, 0.3, 0.2, 0.2]) ** 2)


def test_backend_is_chosen_and_records_itself() -> None:
    model = _cv_ranges(Gaussian1D(0.2))
    stream = _simulate(model, PRIOR_CV.mean, 5, 0.1, 0)
    res = _run(ParticleFilter(n_particles=500), model, PRIOR_CV, stream, 1, "auto")
    assert res.backend == "particle"
    assert res.ess is not None and res.resampled is not None
    assert np.all(np.isnan(res.cross))
    assert res.mean.shape == (5, 4) and res.cov_pred.shape == (5, 4, 4)


# --------------------------------------------------------------------------------------------
# linear-Gaussian: the exact Kalman filter
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("resampler", sorted(_random.RESAMPLER_CODES))
def test_linear_gaussian_matches_kalman(resampler: str) -> None:
    """CV motion with position fixes: the posterior is Gaussian and the KF is exact. Over 3
    seeds the PF's mean error, in units of the KF standard deviation, must have an RMS of at
    most 5 / sqrt(N) (ideal i.i.d. sampling gives 1 / sqrt(N); resampling inflates it by a
    small factor), and the variances must match to 5 sqrt(2 / N) relative RMS."""
    model = StateSpaceModel(ConstantVelocity(2, 0.5), {"fix": PositionFix(4, 2, sigma=0.3)})
    stream = _simulate(model, PRIOR_CV.mean, 25, 0.2, 3)
    kf = run_filter(KalmanFilter(), model, PRIOR_CV, stream, t0=0.0, backend="reference")
    N = 20_000
    e_mean = []
    e_var = []
    for seed in range(3):
        pf = ParticleFilter(n_particles=N, resampler=resampler)
        res = _run(pf, model, PRIOR_CV, stream, seed, "compiled")
        sd = np.sqrt(np.diagonal(kf.cov, axis1=1, axis2=2))
        e_mean.append((res.mean - kf.mean) / sd)
        e_var.append(np.diagonal(res.cov, axis1=1, axis2=2) / sd**2 - 1.0)
        sdp = np.sqrt(np.diagonal(kf.cov_pred, axis1=1, axis2=2))
        e_mean.append((res.mean_pred - kf.mean_pred) / sdp)
    rms_mean = float(np.sqrt(np.mean(np.square(e_mean))))
    rms_var = float(np.sqrt(np.mean(np.square(e_var))))
    assert rms_mean < 5.0 / math.sqrt(N)
    assert rms_var < 5.0 * math.sqrt(2.0 / N)


# --------------------------------------------------------------------------------------------
# nonlinear, heavy-tailed: the reference particle filter
# --------------------------------------------------------------------------------------------


def _agreement(a: list, b: list) -> float:
    """Mean over entries of z^2, z = (mean_a - mean_b) / sqrt(var_a / M + var_b / M) over M
    seeds per side; about 1.25 (t with 2(M - 1) dof) when both estimate the same thing."""
    A = np.asarray(a)
    B = np.asarray(b)
    M = A.shape[0]
    se2 = (A.var(axis=0, ddof=1) + B.var(axis=0, ddof=1)) / M
    z2 = (A.mean(axis=0) - B.mean(axis=0)) ** 2 / np.maximum(se2, 1e-300)
    return float(np.mean(z2))


NOISES = [
    StudentT(0.15, 3.0, 0.05),
    GaussianMixture2(0.1, 0.8, 0.15, 0.0, 0.4),
    Nlos(0.1, 0.05),
]


@pytest.mark.parametrize("noise", NOISES, ids=lambda f: type(f).__name__)
def test_unicycle_heavy_tails_match_reference(noise: object) -> None:
    """Unicycle with odometry controls and UWB ranges under a non-Gaussian error family:
    6 seeds of each filter; the seed-averaged means, log variances and ESS agree within Monte
    Carlo error (mean z^2 < 3; a real difference of one standard error per entry gives ~2x,
    a wrong likelihood gives z^2 in the hundreds)."""
    sens = {f"uwb{i}": UwbRange(a, state_dim=3, noise=noise) for i, a in enumerate(ANCHORS)}
    model = StateSpaceModel(Unicycle(0.05, 0.03, 0.01), sens, controls={"odo"})
    u = np.array([0.6, 0.15])
    stream = _simulate(model, np.array([3.0, 3.0, 0.2]), 20, 0.2, 11, u=u)
    prior = Gaussian(np.array([3.0, 3.0, 0.2]), np.diag([0.2, 0.2, 0.1]) ** 2)
    N = 1500
    stats: dict[str, list] = {"reference": [], "compiled": []}
    for name in stats:
        for seed in range(6):
            pf = ParticleFilter(n_particles=N, angle_indices=(2,))
            r = _run(pf, model, prior, stream, 100 + seed, name, u0=u)
            assert r.backend == ("particle" if name == "compiled" else "reference")
            lv = np.log(np.diagonal(r.cov, axis1=1, axis2=2))
            stats[name].append(np.concatenate([r.mean.ravel(), lv.ravel(), r.ess / N]))
    assert _agreement(stats["compiled"], stats["reference"]) < 3.0


def test_gate_and_nan_skip_follow_reference() -> None:
    """A gross outlier is rejected by the chi-square gate (accepted flags equal the
    reference's) and NaN measurements are skipped and counted."""
    model = _cv_ranges(StudentT(0.2, 4.0))
    stream = _simulate(model, PRIOR_CV.mean, 12, 0.1, 5)
    ms = list(stream)
    ms[9] = Measurement(ms[9].t, ms[9].sensor, ms[9].z + 25.0)  # outlier
    ms[14] = Measurement(ms[14].t, ms[14].sensor, np.array([np.nan]))
    stream = Stream(ms)
    kw = {"on_nan": "skip", "gate_prob": {f"uwb{i}": 0.999 for i in range(4)}}
    pf = ParticleFilter(n_particles=3000)
    c = _run(pf, model, PRIOR_CV, stream, 1, "compiled", **kw)
    r = _run(pf, model, PRIOR_CV, stream, 1, "reference", **kw)
    assert c.n_skipped == r.n_skipped == {ms[14].sensor: 1}
    for nm in r.traces:
        np.testing.assert_array_equal(c.traces[nm].accepted, r.traces[nm].accepted)
        np.testing.assert_array_equal(c.traces[nm].row, r.traces[nm].row)
    assert sum(tr.n_gated for tr in c.traces.values()) >= 1
    # the rejected update leaves the weights alone: the estimate stays with the reference
    assert np.max(np.abs(c.mean - r.mean)[:, :2]) < 0.1


# --------------------------------------------------------------------------------------------
# every motion kind: the predicted moments against the reference motion.sample
# --------------------------------------------------------------------------------------------

MOTIONS = [
    (ConstantVelocity(2, 0.7), None, [1.0, 2.0, 0.5, -0.3]),
    (RandomWalk(2, 0.2), None, [1.0, 2.0]),
    (Unicycle(0.1, 0.2, 0.05), [0.8, 0.4], [1.0, 2.0, 0.3]),
    (DifferentialDrive(0.4, 0.05, 0.02), [0.6, 0.9], [1.0, 2.0, -2.9]),
    (ConstantTurnRate(0.5, 0.3, 0.02), None, [1.0, 2.0, 0.3, 0.8, 0.4]),
    (InertialPlanar(0.05, 0.01, 100.0), [0.3, -0.1, 0.2], [1.0, 2.0, 0.4, 0.1, 0.5]),
    (
        InertialPlanarBias(0.05, 0.01, 100.0, 0.01, 0.002),
        [0.3, -0.1, 0.2],
        [1.0, 2.0, 0.4, 0.1, 0.5, 0.02, -0.01, 0.003],
    ),
    (RangeBiasMotion(Unicycle(0.1, 0.2, 0.05), 2, 0.05), [0.8, 0.4], [1.0, 2.0, 0.3, 0.1, -0.1]),
]


@pytest.mark.parametrize("motion,u,x0", MOTIONS, ids=lambda v: type(v).__name__)
def test_prediction_matches_motion_sample(motion, u, x0) -> None:
    """Three predictions without updates (NaN measurements skipped): the compiled sampler's
    predicted mean and covariance equal the reference filter's (motion.sample) within 7
    standard errors at N = 60,000."""
    n = int(motion.dim)
    controls = {"odo"} if u is not None else set()
    model = StateSpaceModel(motion, {"baro": Barometer(n, 0)}, controls=controls)
    ms = []
    for k in range(1, 4):
        if u is not None:
            ms.append(Measurement(0.25 * k - 0.25, "odo", np.asarray(u, dtype=np.float64)))
        ms.append(Measurement(0.25 * k, "baro", np.array([np.nan])))
    stream = Stream(ms)
    cov0 = np.diag(np.full(n, 0.05) ** 2)
    prior = Gaussian(np.asarray(x0, dtype=np.float64), cov0)
    N = 60_000
    ang = tuple(getattr(motion, "angle_indices", ()))
    pf = ParticleFilter(n_particles=N, angle_indices=ang)
    c = _run(pf, model, prior, stream, 4, "compiled", on_nan="skip")
    r = _run(pf, model, prior, stream, 5, "reference", on_nan="skip")
    assert c.backend == "particle"
    for k in range(3):
        P = r.cov_pred[k]
        sd = np.sqrt(np.diag(P))
        assert np.all(np.abs(c.mean_pred[k] - r.mean_pred[k]) < 7.0 * sd * math.sqrt(2.0 / N))
        se_cov = np.sqrt((np.outer(sd, sd) ** 2 + P**2) * 2.0 / N)
        assert np.all(np.abs(c.cov_pred[k] - P) < 7.0 * se_cov + 1e-15)


# --------------------------------------------------------------------------------------------
# reproducibility
# --------------------------------------------------------------------------------------------


def _arrays(res) -> list[np.ndarray]:
    out = [res.mean, res.cov, res.mean_pred, res.cov_pred, res.ess, res.resampled]
    for tr in res.traces.values():
        out += [tr.innovation, tr.S, tr.nis, tr.loglik, tr.accepted]
    return out


@pytest.fixture(scope="module")
def biased_model():
    base = {
        f"uwb{i}": UwbRange(a, state_dim=3, noise=Gaussian1D(0.1)) for i, a in enumerate(ANCHORS)
    }
    motion = RangeBiasMotion(Unicycle(0.05, 0.03, 0.01), 4, 0.01)
    sens = {nm: BiasedRange(s, 3 + i, 7) for i, (nm, s) in enumerate(base.items())}
    model = StateSpaceModel(motion, sens, controls={"odo"})
    u = np.array([0.5, 0.1])
    stream = _simulate(model, np.array([3.0, 3.0, 0.2, 0.1, 0.0, -0.1, 0.05]), 15, 0.1, 2, u=u)
    prior = Gaussian(np.array([3.0, 3.0, 0.2, 0, 0, 0, 0]), np.diag([0.2] * 3 + [0.1] * 4) ** 2)
    return model, stream, prior, u


def test_same_seed_same_result_any_thread_count(biased_model, monkeypatch) -> None:
    # N = 5000 runs on one thread by default; force the parallel kernels
    monkeypatch.setattr(backend, "PARALLEL_MIN_PARTICLES", 0)
    model, stream, prior, u = biased_model
    pf = ParticleFilter(n_particles=5000, resampler="stratified", angle_indices=(2,))
    a = _run(pf, model, prior, stream, 42, "compiled", u0=u)
    b = _run(pf, model, prior, stream, 42, "compiled", u0=u)
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        c = _run(pf, model, prior, stream, 42, "compiled", u0=u)
    finally:
        numba.set_num_threads(before)
    d = _run(pf, model, prior, stream, 43, "compiled", u0=u)
    assert a.resampled.any()
    for x, y, z in zip(_arrays(a), _arrays(b), _arrays(c), strict=True):
        np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(x, z)
    assert not np.array_equal(a.mean, d.mean)


# --------------------------------------------------------------------------------------------
# what is not compiled
# --------------------------------------------------------------------------------------------


def test_unsupported_pieces_are_named() -> None:
    model = _cv_ranges(Gaussian1D(0.2))
    stream = _simulate(model, PRIOR_CV.mean, 3, 0.1, 0)
    prop = ParticleFilter(n_particles=100, proposal=LinearGaussianProposal(model.motion))
    assert "proposal" in str(backend.supports(prop, model, PRIOR_CV))
    fm = FunctionMotion(lambda x, u, dt: x, 4, np.eye(4) * 0.01)
    model2 = StateSpaceModel(fm, dict(model.sensors))
    why = backend.supports(ParticleFilter(n_particles=100), model2, PRIOR_CV)
    assert why is not None and "FunctionMotion" in why
    with pytest.raises(ConfigError, match="FunctionMotion"):
        _run(ParticleFilter(n_particles=100), model2, PRIOR_CV, stream, 0, "compiled")
    res = _run(ParticleFilter(n_particles=100), model2, PRIOR_CV, stream, 0, "auto")
    assert res.backend == "reference" and "FunctionMotion" in res.backend_reason


# --------------------------------------------------------------------------------------------
# robustness (issue 10): regularisation, progressive correction, recovery, covariance floor
# --------------------------------------------------------------------------------------------


def _sharp_fix_errors(pf: ParticleFilter, seeds: range) -> tuple[float, float]:
    """CV motion, a 0.3 m position fix every epoch and a 0.01 m fix every 5th epoch: the
    posterior is Gaussian and the KF exact. Returns the RMS over seeds, epochs and axes of the
    PF's mean error in KF standard deviations, and of its variance ratio minus 1."""
    sens = {"fix": PositionFix(4, 2, sigma=0.3), "sharp": PositionFix(4, 2, sigma=0.01)}
    model = StateSpaceModel(ConstantVelocity(2, 0.5), sens)
    rng = np.random.default_rng(11)
    x = PRIOR_CV.mean.copy()
    ms = []
    for k in range(1, 21):
        x = model.motion.sample(x[None], None, 0.2, rng)[0]
        ms.append(Measurement(k * 0.2, "fix", sens["fix"].sample(x[None], rng)[0]))
        if k % 5 == 0:
            ms.append(Measurement(k * 0.2, "sharp", sens["sharp"].sample(x[None], rng)[0]))
    stream = Stream(ms)
    kf = run_filter(KalmanFilter(), model, PRIOR_CV, stream, t0=0.0, backend="reference")
    sd = np.sqrt(np.diagonal(kf.cov, axis1=1, axis2=2))
    e_mean, e_var = [], []
    for seed in seeds:
        res = _run(pf, model, PRIOR_CV, stream, seed, "compiled")
        e_mean.append((res.mean - kf.mean) / sd)
        e_var.append(np.diagonal(res.cov, axis1=1, axis2=2) / sd**2 - 1.0)
    return float(np.sqrt(np.mean(np.square(e_mean)))), float(np.sqrt(np.mean(np.square(e_var))))


def test_regularised_progressive_pf_matches_kalman_on_sharp_fixes() -> None:
    """A 0.01 m fix against a ~0.1 m predicted spread leaves a bootstrap PF of N = 4000 with an
    ESS of a few particles: its mean error is of the order of the posterior sd and its
    variance collapses. With progressive correction and the moment-keeping regularisation the
    PF must track the exact posterior: mean error RMS <= 10 / sqrt(N) KF sd (i.i.d. sampling
    gives 1 / sqrt(N); every stage's resampling and kernel draw add variance) and variance
    ratio RMS <= 0.25; the plain bootstrap must fail the same bounds (so the test can fail)."""
    N = 4000
    good = ParticleFilter(N, regularize=True, progressive_ess=0.05)
    m_good, v_good = _sharp_fix_errors(good, range(3))
    assert m_good <= 10.0 / math.sqrt(N)
    assert v_good <= 0.25
    m_bad, v_bad = _sharp_fix_errors(ParticleFilter(N), range(3))
    assert m_bad > 10.0 / math.sqrt(N) or v_bad > 0.25


def test_regularised_run_same_for_any_thread_count(monkeypatch) -> None:
    monkeypatch.setattr(backend, "PARALLEL_MIN_PARTICLES", 0)
    model = _cv_ranges(Gaussian1D(0.05))
    stream = _simulate(model, PRIOR_CV.mean, 15, 0.1, 4)
    pf = ParticleFilter(5000, regularize=True, progressive_ess=0.2)
    old = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        a = _run(pf, model, PRIOR_CV, stream, 9, "compiled")
        numba.set_num_threads(max(old, 2) if numba.config.NUMBA_NUM_THREADS >= 2 else 1)
        b = _run(pf, model, PRIOR_CV, stream, 9, "compiled")
    finally:
        numba.set_num_threads(old)
    assert np.array_equal(a.mean, b.mean) and np.array_equal(a.cov, b.cov)
    assert np.array_equal(a.ess, b.ess, equal_nan=True)


def test_lost_filter_is_recovered_and_reported() -> None:
    """A prior 4 m off with sd 0.05 m: every range is gated out. With recover_after = 8 the set
    is broadened, the filter finds the target again (final error < 0.3 m) and the result
    carries the divergence and recovery events; without recovery there are none."""
    model = _cv_ranges(Gaussian1D(0.1))
    stream = _simulate(model, PRIOR_CV.mean, 60, 0.1, 2)
    truth = _truth_of(model, PRIOR_CV.mean, 60, 0.1, 2)
    bad = Gaussian(
        PRIOR_CV.mean + np.array([4.0, -1.0, 0.0, 0.0]), np.diag([0.05, 0.05, 0.1, 0.1]) ** 2
    )
    gates = {nm: 0.999 for nm in model.sensors}
    sd = (2.0, 2.0, 0.5, 0.5)
    pf = ParticleFilter(3000, regularize=True, recover_after=8, recover_sd=sd)
    res = run_filter(pf, model, bad, stream, rng=3, t0=0.0, backend="compiled", gate_prob=gates)
    kinds = {e.kind for e in res.events}
    assert {"divergence", "recovery"} <= kinds
    assert np.linalg.norm(res.mean[-1, :2] - truth[-1, :2]) < 0.3
    lost = run_filter(
        ParticleFilter(3000, regularize=True),
        model,
        bad,
        stream,
        rng=3,
        t0=0.0,
        backend="compiled",
        gate_prob=gates,
    )
    assert not lost.events_of("divergence")


def _truth_of(model, x0, T, dt, seed):
    """The truth _simulate draws (same generator order)."""
    rng = np.random.default_rng(seed)
    x = np.asarray(x0, dtype=np.float64)
    out = []
    for _k in range(1, T + 1):
        x = model.motion.sample(x[None], None, dt, rng)[0]
        out.append(x.copy())
        for sen in model.sensors.values():
            sen.sample(x[None], rng)
    return np.asarray(out)


def test_zero_likelihood_is_an_event_with_recovery() -> None:
    """Nlos noise has zero density below its offset: a range 2 m shorter than every particle's
    is impossible. Without recovery that raises; with it the update is rejected, the set
    broadened and a weight_collapse event recorded."""
    model = _cv_ranges(Nlos(0.1))
    ms = [Measurement(0.1, "uwb0", np.array([0.2]))]
    stream = Stream(ms)
    with pytest.raises(NumericalError):
        _run(ParticleFilter(500), model, PRIOR_CV, stream, 0, "compiled")
    pf = ParticleFilter(500, recover_after=5, recover_sd=(1.0, 1.0, 0.0, 0.0))
    res = _run(pf, model, PRIOR_CV, stream, 0, "compiled")
    assert res.events_of("weight_collapse")
    assert not bool(res.traces["uwb0"].accepted[0])


def test_covariance_floor_lifts_degenerate_sets() -> None:
    """A set of identical particles has a zero covariance: the reported one is floor * I."""
    cov = np.zeros((3, 2, 2))
    cov[1] = np.diag([1.0, 0.0])
    cov[2] = np.eye(2)
    hit = backend.floor_covariance(cov, 1e-6)
    assert hit.tolist() == [True, True, False]
    assert np.allclose(cov[0], 1e-6 * np.eye(2))
    assert np.min(np.linalg.eigvalsh(cov[1])) >= 1e-6 * (1 - 1e-9)
    assert np.array_equal(cov[2], np.eye(2))
