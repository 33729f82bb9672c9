"""Particle filter (eq. 46-51) against FilterPy's Kalman filter on linear-Gaussian models.

On a linear-Gaussian model the exact posterior is the Kalman filter's, computed here by
FilterPy (an independent implementation). The particle filter's mean must converge to it at the
Monte Carlo rate 1/sqrt(N); the locally optimal proposal (eq. 49) must agree with it and with
the bootstrap filter (eq. 51) and keep a higher ESS; pure SIS must degenerate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from scipy import stats

from roboloc.core import Gaussian, ParticleSet, StateSpaceModel, Stream
from roboloc.errors import ConfigError, NumericalError
from roboloc.filters.particle import LinearGaussianProposal, ParticleFilter, Proposal
from roboloc.filters.run import run_filter
from roboloc.models import LinearMotion, LinearSensor

DT = 1.0
F = np.array([[1.0, DT], [0.0, 1.0]])
PRIOR = Gaussian(np.array([0.0, 1.0]), np.diag([1.0, 0.5]))


def _Q(q: float) -> np.ndarray:
    return q * np.array([[DT**3 / 3, DT**2 / 2], [DT**2 / 2, DT]])


def _scenario(
    T: int, q: float, r: float, seed: int, *, with_vel: float | None = None
) -> tuple[StateSpaceModel, Stream, dict[str, np.ndarray]]:
    """A constant-velocity model, position (and optionally velocity) measurements."""
    motion = LinearMotion(F, _Q(q))
    sensors = {"pos": LinearSensor([[1.0, 0.0]], [[r**2]])}
    if with_vel is not None:
        sensors["vel"] = LinearSensor([[0.0, 1.0]], [[with_vel**2]])
    rng = np.random.default_rng(seed)
    x = PRIOR.sample(1, rng)[0]
    t = np.arange(T) * DT
    zs: dict[str, list[np.ndarray]] = {k: [] for k in sensors}
    for k in range(T):
        if k > 0:
            x = motion.sample(x[None], None, DT, rng)[0]
        for name, s in sensors.items():
            zs[name].append(s.sample(x[None], rng)[0])
    data = {k: np.array(v) for k, v in zs.items()}
    stream = Stream.merge({k: (t, v) for k, v in data.items()})
    return StateSpaceModel(motion, sensors), stream, data


def _filterpy_kf(model: StateSpaceModel, data: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """FilterPy oracle: update-only at the first epoch, then predict + sequential updates."""
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.x = PRIOR.mean.reshape(2, 1).copy()
    kf.P = PRIOR.cov.copy()
    kf.F = F.copy()
    kf.Q = model.motion.Q(None, None, DT).copy()
    T = next(iter(data.values())).shape[0]
    mean, cov, y, S, ll = [], [], [], [], []
    for k in range(T):
        if k > 0:
            kf.predict()
        for name, s in model.sensors.items():
            kf.H = s.H_mat.copy()
            kf.R = s.R_mat.copy()
            kf.update(data[name][k].reshape(1, 1))
            if name == "pos":
                y.append(kf.y.ravel().copy())
                S.append(kf.S.copy())
                ll.append(kf.log_likelihood)
        mean.append(kf.x.ravel().copy())
        cov.append(kf.P.copy())
    return {
        "mean": np.array(mean),
        "cov": np.array(cov),
        "y": np.array(y),
        "S": np.array(S),
        "loglik": np.array(ll),
    }


# --------------------------------------------------------------------------- convergence
def test_pf_mean_converges_to_kf_at_monte_carlo_rate() -> None:
    model, stream, data = _scenario(T=8, q=0.5, r=0.7, seed=1)
    kf = _filterpy_kf(model, data)
    reps = 24
    rms = {}
    for N in (500, 5000, 50000):
        dev = []
        for r in range(reps):
            res = run_filter(ParticleFilter(n_particles=N), model, PRIOR, stream, rng=1000 + r)
            dev.append(res.mean - kf["mean"])
        d = np.array(dev)  # (reps, T, n)
        sd = np.sqrt(np.diagonal(kf["cov"], axis1=1, axis2=2))
        rms[N] = float(np.sqrt(np.mean((d / sd) ** 2)))
        # no systematic offset beyond Monte Carlo error at any N
        se = d.std(axis=0, ddof=1) / np.sqrt(reps)
        assert np.all(np.abs(d.mean(axis=0)) < 5.0 * se + 1e-12), N
    ratio1 = rms[500] / rms[5000]
    ratio2 = rms[5000] / rms[50000]
    for ratio in (ratio1, ratio2):
        assert np.sqrt(10) / 1.6 < ratio < np.sqrt(10) * 1.6, rms
    # absolute scale: a few posterior sds / sqrt(N) (resampling inflates iid variance)
    assert rms[50000] < 5.0 / np.sqrt(50000), rms


def test_update_info_and_loglik_match_kf() -> None:
    model, stream, data = _scenario(T=8, q=0.5, r=0.7, seed=2)
    kf = _filterpy_kf(model, data)
    res = run_filter(ParticleFilter(n_particles=100000), model, PRIOR, stream, rng=3)
    tr = res.traces["pos"]
    sqrt_s = np.sqrt(kf["S"][:, 0, 0])
    assert np.all(np.abs(tr.innovation[:, 0] - kf["y"][:, 0]) < 0.03 * sqrt_s)
    assert np.allclose(tr.S[:, 0, 0], kf["S"][:, 0, 0], rtol=0.05)
    assert np.allclose(tr.nis, kf["y"][:, 0] ** 2 / kf["S"][:, 0, 0], rtol=0.1, atol=0.02)
    assert np.allclose(tr.loglik, kf["loglik"], atol=0.03)
    assert np.allclose(res.cov, kf["cov"], rtol=0.05, atol=1e-3)
    assert res.ess is not None and res.resampled is not None
    assert np.all((res.ess >= 1.0) & (res.ess <= 100000))


# --------------------------------------------------------------------------- proposal (eq. 49)
def test_optimal_proposal_weights_are_the_predictive_likelihood() -> None:
    """With the locally optimal proposal the eq. 49 increment is N(z; H f(x_prev), HQH' + R)."""
    model, _, _ = _scenario(T=2, q=0.5, r=0.3, seed=4)
    sensor = model.sensors["pos"]
    rng = np.random.default_rng(5)
    prev = ParticleSet.uniform(PRIOR.sample(200, rng))
    filt = ParticleFilter(
        n_particles=200, ess_threshold=0.0, proposal=LinearGaussianProposal(model.motion)
    )
    assert isinstance(filt.proposal, Proposal)
    z = np.array([1.3])
    pred, cross, post, infos = filt.step(prev, model.motion, None, DT, [("pos", sensor, z)], rng)
    assert cross is None and len(infos) == 1 and not post.resampled
    fx = prev.x @ F.T
    S = (sensor.H_mat @ _Q(0.5) @ sensor.H_mat.T + sensor.R_mat)[0, 0]
    inc = stats.norm.logpdf(z[0], fx[:, 0], np.sqrt(S))
    want = inc - np.logaddexp.reduce(inc)
    assert np.allclose(post.log_weights, want, atol=1e-9)
    # the proposal's predicted set estimates the predictive p(x_k | D_{k-1})
    assert np.allclose(pred.x, post.x)


def test_optimal_proposal_matches_kf_and_bootstrap_with_higher_ess() -> None:
    # informative sensor (r << sqrt(q)): the bootstrap proposal wastes particles
    model, stream, data = _scenario(T=10, q=1.0, r=0.1, seed=6)
    kf = _filterpy_kf(model, data)
    sd = np.sqrt(np.diagonal(kf["cov"], axis1=1, axis2=2))
    N, reps = 1000, 12
    prop = LinearGaussianProposal(model.motion)
    out: dict[str, list[np.ndarray]] = {"opt": [], "boot": []}
    ess: dict[str, list[float]] = {"opt": [], "boot": []}
    for r in range(reps):
        for name, p in (("opt", prop), ("boot", None)):
            res = run_filter(
                ParticleFilter(n_particles=N, proposal=p), model, PRIOR, stream, rng=50 + r
            )
            out[name].append(res.mean)
            assert res.ess is not None
            ess[name].append(float(np.mean(res.ess[1:])))
    opt = np.array(out["opt"]) - kf["mean"]
    boot = np.array(out["boot"]) - kf["mean"]
    se_opt = opt.std(axis=0, ddof=1) / np.sqrt(reps)
    assert np.all(np.abs(opt.mean(axis=0)) < 5.0 * se_opt + 1e-12)
    assert np.sqrt(np.mean((opt / sd) ** 2)) < 0.1
    # and agrees with a large bootstrap filter
    big = run_filter(ParticleFilter(n_particles=100000), model, PRIOR, stream, rng=99).mean
    se_big = np.sqrt(np.mean(boot**2, axis=0) * N / 100000)
    assert np.all(np.abs(opt.mean(axis=0) + kf["mean"] - big) < 5.0 * (se_opt + se_big))
    # lower Monte Carlo error and a higher ESS than bootstrap at equal N
    assert np.mean(opt**2) < np.mean(boot**2)
    assert np.mean(ess["opt"]) > 2.0 * np.mean(ess["boot"]), ess


def test_proposal_with_two_sensors_per_epoch_matches_kf() -> None:
    """The proposal serves the first update; the second update is a plain reweighting."""
    model, stream, data = _scenario(T=8, q=1.0, r=0.2, seed=7, with_vel=0.5)
    kf = _filterpy_kf(model, data)
    sd = np.sqrt(np.diagonal(kf["cov"], axis1=1, axis2=2))
    filt = ParticleFilter(n_particles=20000, proposal=LinearGaussianProposal(model.motion))
    res = run_filter(filt, model, PRIOR, stream, rng=8)
    assert np.all(np.abs(res.mean - kf["mean"]) < 0.1 * sd)
    assert set(res.traces) == {"pos", "vel"}


# --------------------------------------------------------------------------- SIS / resampling
def test_sis_degenerates_and_resampling_keeps_ess_high() -> None:
    model, stream, _ = _scenario(T=40, q=0.5, r=0.7, seed=9)
    N = 500
    sis = run_filter(ParticleFilter(n_particles=N, ess_threshold=0.0), model, PRIOR, stream, rng=1)
    assert sis.ess is not None and sis.resampled is not None
    assert not sis.resampled.any()
    assert sis.ess[0] > 0.1 * N
    assert np.all(sis.ess[-10:] < 3.0)  # collapsed onto ~1 particle
    for name in ("systematic", "stratified", "residual", "multinomial"):
        sir = run_filter(ParticleFilter(n_particles=N, resampler=name), model, PRIOR, stream, rng=1)
        assert sir.ess is not None and sir.resampled is not None
        assert sir.resampled.any()
        assert np.median(sir.ess) > 0.25 * N, name
    every = run_filter(
        ParticleFilter(n_particles=N, ess_threshold=1.0), model, PRIOR, stream, rng=1
    )
    assert every.resampled is not None and every.resampled.all()


# --------------------------------------------------------------------------- determinism
def test_same_seed_bit_identical_different_seed_differs() -> None:
    model, stream, _ = _scenario(T=6, q=0.5, r=0.5, seed=10)
    for p in (None, LinearGaussianProposal(model.motion)):
        filt = ParticleFilter(n_particles=300, proposal=p)
        a = run_filter(filt, model, PRIOR, stream, rng=5)
        b = run_filter(filt, model, PRIOR, stream, rng=5)
        c = run_filter(filt, model, PRIOR, stream, rng=6)
        assert np.array_equal(a.mean, b.mean) and np.array_equal(a.cov, b.cov)
        assert np.array_equal(a.ess, b.ess)  # type: ignore[arg-type]
        assert not np.array_equal(a.mean, c.mean)
    with pytest.raises(ConfigError, match="stochastic"):
        run_filter(ParticleFilter(n_particles=10), model, PRIOR, stream)


# --------------------------------------------------------------------------- beliefs, summary
def test_initialize() -> None:
    rng = np.random.default_rng(0)
    ps = ParticleSet.uniform(np.zeros((7, 2)))
    filt = ParticleFilter(n_particles=20000)
    assert filt.initialize(ps, rng) is ps
    b = filt.initialize(PRIOR, rng)
    assert b.x.shape == (20000, 2)
    assert np.allclose(b.weights, 1 / 20000)
    assert np.all(np.abs(b.mean - PRIOR.mean) < 4.0 * np.sqrt(np.diag(PRIOR.cov) / 20000))
    with pytest.raises(ConfigError, match=r"prior.*ndarray"):
        filt.initialize(np.zeros(2), rng)


def test_summary_circular_mean_and_estimate() -> None:
    rng = np.random.default_rng(1)
    ang = np.pi + rng.normal(0.0, 0.3, size=999)  # straddles the +-pi cut
    ang = (ang + np.pi) % (2 * np.pi) - np.pi
    x = np.column_stack([rng.normal(size=999), ang])
    counts = rng.integers(1, 4, size=999)  # integer weights == replicated particles
    ps = ParticleSet(x, np.log(counts.astype(float)))
    filt = ParticleFilter(n_particles=10, angle_indices=(1,))
    mean, cov = filt.summary(ps)
    rep = np.repeat(x, counts, axis=0)
    cm = stats.circmean(rep[:, 1], high=np.pi, low=-np.pi)
    assert np.isclose(np.cos(mean[1] - cm), 1.0, atol=1e-12)
    assert np.isclose(mean[0], rep[:, 0].mean())
    dev = (rep[:, 1] - cm + np.pi) % (2 * np.pi) - np.pi
    assert np.isclose(cov[1, 1], np.mean(dev**2))
    assert np.isclose(cov[0, 1], np.mean((rep[:, 0] - rep[:, 0].mean()) * dev))
    assert 0.07 < cov[1, 1] < 0.11  # ~0.3^2, not the ~pi^2 of a linear mean
    # without angle_indices the linear mean is what ParticleSet reports
    m_lin, c_lin = ParticleFilter(n_particles=10).summary(ps)
    assert np.allclose(m_lin, ps.mean) and np.allclose(c_lin, ps.cov)
    assert np.array_equal(filt.estimate(ps, "mean"), mean)
    # MAP: largest total mass over identical particles (meaningful after resampling)
    dup = ParticleSet.uniform(np.array([[0.0], [1.0], [1.0], [2.0]]))
    assert filt.estimate(dup, "map").tolist() == [1.0]
    w = ParticleSet(np.array([[0.0], [1.0], [2.0]]), np.log([0.5, 0.2, 0.3]))
    assert filt.estimate(w, "map").tolist() == [0.0]
    with pytest.raises(ConfigError, match=r"kind.*'median'"):
        filt.estimate(w, "median")


# --------------------------------------------------------------------------- gating, collapse
@dataclass(frozen=True)
class BoundedNoiseSensor:
    """z = x_0 + v, v ~ U(-a, a): zero likelihood outside the band."""

    a: float = 0.1
    dim: int = 1
    is_linear: bool = True

    def h(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x)[..., :1]

    def R(self, x: np.ndarray | None = None) -> np.ndarray:
        return np.array([[self.a**2 / 3.0]])

    def logpdf(self, z: np.ndarray, x: np.ndarray) -> np.ndarray:
        inside = np.abs(z[0] - np.asarray(x)[..., 0]) <= self.a
        return np.where(inside, -np.log(2 * self.a), -np.inf)

    def sample(self, x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return self.h(x) + rng.uniform(-self.a, self.a, size=(*np.shape(x)[:-1], 1))


def test_collapse_raises_and_gate_rejects() -> None:
    rng = np.random.default_rng(0)
    ps = ParticleSet.uniform(rng.normal(size=(100, 2)))
    filt = ParticleFilter(n_particles=100)
    s = BoundedNoiseSensor()
    with pytest.raises(NumericalError, match=r"more particles.*larger.*gate"):
        filt.update(ps, s, np.array([50.0]), rng)
    post, info = filt.update(ps, s, np.array([50.0]), rng, gate=9.0)
    assert post is ps and not info.accepted and info.nis > 9.0
    post, info = filt.update(ps, s, np.array([0.0]), rng, gate=9.0)
    assert info.accepted and np.isfinite(info.loglik)
    # surviving particles are exactly those inside the band (a hard-likelihood oracle)
    inside = np.abs(ps.x[:, 0]) <= 0.1
    assert np.isclose(info.loglik, np.log(inside.mean() / 0.2))
    assert np.all(np.abs(post.x[:, 0]) <= 0.1)


def test_linear_sensor_update_is_bayes_rule() -> None:
    """One update without resampling: weights proportional to the Gaussian likelihood."""
    rng = np.random.default_rng(2)
    ps = ParticleSet(rng.normal(size=(50, 2)), rng.normal(size=50))
    s = LinearSensor([[1.0, -1.0]], [[0.25]])
    post, info = ParticleFilter(n_particles=50, ess_threshold=0.0).update(
        ps, s, np.array([0.4]), rng
    )
    lw = ps.log_weights + stats.norm.logpdf(0.4, ps.x[:, 0] - ps.x[:, 1], 0.5)
    assert np.allclose(post.log_weights, lw - np.logaddexp.reduce(lw))
    assert np.isclose(info.loglik, np.logaddexp.reduce(lw))
    assert np.isclose(post.ess_pre, 1.0 / np.sum(np.exp(2 * post.log_weights)))
    assert not post.resampled
    assert np.array_equal(post.x, ps.x)


# --------------------------------------------------------------------------- bad options
@pytest.mark.parametrize("n", [0, -5, 2.5, True, "100"])
def test_bad_n_particles(n) -> None:
    with pytest.raises(ConfigError, match=rf"n_particles: expected an int >= 1, got {n!r}"):
        ParticleFilter(n_particles=n)


@pytest.mark.parametrize("thr", [-0.1, 1.5, float("nan"), "half"])
def test_bad_ess_threshold(thr) -> None:
    with pytest.raises(ConfigError, match=r"ess_threshold: expected .* \[0, 1\]") as ei:
        ParticleFilter(ess_threshold=thr)
    assert repr(thr) in str(ei.value)


def test_bad_resampler_and_proposal() -> None:
    with pytest.raises(ConfigError, match=r"resampler: unknown name 'bogus'.*systematic"):
        ParticleFilter(resampler="bogus")
    with pytest.raises(ConfigError, match=r"proposal: .*object"):
        ParticleFilter(proposal=object())
    with pytest.raises(ConfigError, match="angle_indices"):
        ParticleFilter(angle_indices=("theta",))  # type: ignore[arg-type]
    ParticleFilter(n_particles=np.int64(5), ess_threshold=1)  # numpy ints / int fractions ok


# ------------------------------------------------------------------ regularisation (issue 10)


def test_bandwidth_closed_form() -> None:
    """Musso et al.'s h_opt = (4 / (n + 2))^(1/(n+4)) N^(-1/(n+4)): n = 2 gives N^(-1/6)."""
    from roboloc.filters.particle import regularization_bandwidth

    assert regularization_bandwidth(2, 1000) == pytest.approx(1000 ** (-1.0 / 6.0), rel=1e-12)
    assert regularization_bandwidth(4, 10**5) == pytest.approx(
        (4 / 6) ** 0.125 * 1e5**-0.125, rel=1e-12
    )


def test_regularize_keeps_mean_and_covariance_and_makes_copies_distinct() -> None:
    """Copies of 50 ancestors (a resampled set): after the moment-keeping kernel jitter every
    particle is distinct, the set's mean moves by no more than 5 Monte Carlo standard errors
    (the kernel noise h^2 C / N) and its covariance equals the input's within 5 standard
    errors of a sample covariance (sqrt(2 / N) relative on the diagonal)."""
    from roboloc.filters.particle import regularization_bandwidth, regularize

    rng = np.random.default_rng(5)
    C = np.array([[1.0, 0.6, 0.0], [0.6, 2.0, 0.3], [0.0, 0.3, 0.5]])
    anc = rng.multivariate_normal([1.0, -2.0, 0.5], C, 50)
    N = 40_000
    x = anc[rng.integers(0, 50, N)]
    m0 = x.mean(axis=0)
    C0 = np.cov(x.T, bias=True)
    out = regularize(x, (), np.random.default_rng(6))
    assert np.unique(out, axis=0).shape[0] == N
    h = regularization_bandwidth(3, N)
    se = np.sqrt(h * h * np.diag(C0) / N)
    assert np.all(np.abs(out.mean(axis=0) - m0) < 5 * se)
    C1 = np.cov(out.T, bias=True)
    assert np.all(np.abs(np.diag(C1) / np.diag(C0) - 1.0) < 5 * np.sqrt(2.0 / N))


def test_regularize_wraps_angles() -> None:
    from roboloc.filters.particle import regularize

    x = np.column_stack([np.zeros(1000), np.full(1000, np.pi - 1e-3)])
    x[::2, 1] = -np.pi + 1e-3
    out = regularize(x, (1,), np.random.default_rng(0))
    assert np.all(out[:, 1] >= -np.pi) and np.all(out[:, 1] < np.pi)
    assert np.max(np.abs(np.angle(np.exp(1j * (out[:, 1] - np.pi))))) < 0.05


@pytest.mark.parametrize(
    "kw",
    [{"recover_after": -1}, {"recover_sd": (1.0, float("nan"))}, {"progressive_ess": 1.5}],
)
def test_robustness_options_validated(kw: dict) -> None:
    with pytest.raises(ConfigError, match=next(iter(kw))):
        ParticleFilter(100, **kw)
