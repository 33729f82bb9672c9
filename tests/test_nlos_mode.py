"""The LOS / NLOS mode per link of the EKF / UKF bias jumps (``BiasJump.nlos_scale``).

Mode L: z = h(x) + b + v; mode N: z = h(x) + b + u + v with u ~ Exp(mean s). Each link
carries P(N); a measurement is updated under the four (previous, new) mode pairs and the four
are merged by moment matching. Checked here against independent answers:

* the N mode's predictive density (exponentially modified Gaussian) against the numerical
  convolution of the normal and the exponential (scipy quad), far into its lower tail;
* q(u), the variational factor of the excess: its truncated-normal moments against scipy's,
  including the asymptotic branch where the tail underflows, and the fixed point where the
  variational sweeps converge;
* one update: P(N | z) against Bayes' rule with the four pairs' marginal likelihoods by
  quadrature (H by central differences), and the merged mean / covariance against the
  mixture of FilterPy Kalman updates (the N pairs: z - E[u] with R + Var[u]);
* the compiled backend equals the reference loop (EKF, UKF, with and without the Student-t
  update), and the compiled streaming session equals the offline reference run;
* the gate: a large positive excess on a link already believed NLOS is taken (P(N | z) >=
  ``nlos_gate``), and rejected with ``nlos_gate = 0``;
* on logs with an exponential NLOS excess on one link, the mode is more accurate than the
  two-hypothesis jumps on every one of 8 seeds (paired), and consistent;
* the pipeline: ``bias.nlos_scale`` builds the mode and ``run.toml`` says so; bad values are
  one-line errors.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy import integrate, stats

from roboloc.core.belief import Gaussian
from roboloc.core.stream import Measurement, Stream
from roboloc.errors import ConfigError
from roboloc.filters.backends._gaussian_update import nlos_moments
from roboloc.filters.ekf import ExtendedKalmanFilter
from roboloc.filters.robust import BiasJump, StudentT
from roboloc.filters.run import run_filter
from roboloc.filters.ukf import UnscentedKalmanFilter
from test_bias_reacquire import ANCHORS, GATES, model, prior

SCALE = 0.3
MODE = BiasJump(0.01, 0.09, SCALE, 0.99, 0.1)
PLAIN = BiasJump(0.01, 0.09)


def nlos_stream(seed: int, T: int = 150, link: int = 2, window: tuple[float, float] = (3.0, 11.0)):
    """The robot of tests/test_bias_reacquire.py; anchor ``link``'s ranges carry an
    exponential excess of mean SCALE while ``window[0] <= t < window[1]`` (NLOS), the others
    only white noise of 0.1 m. Returns (stream, truth positions per epoch)."""
    rng = np.random.default_rng(seed)
    ms, truth = [], []
    for k in range(T):
        t = k * 0.1
        p = np.array([2.0 + 0.3 * t, 2.0 + 0.1 * t])
        truth.append(p)
        for i, a in enumerate(ANCHORS):
            ti = t + 0.02 * i
            u = rng.exponential(SCALE) if i == link and window[0] <= ti < window[1] else 0.0
            z = float(np.hypot(*(p - np.asarray(a)))) + u + 0.1 * rng.standard_normal()
            ms.append(Measurement(ti, f"uwb/{i}", np.array([z])))
        if k % 10 == 0:
            ms.append(Measurement(t + 0.09, "qr", p + 0.05 * rng.standard_normal(2)))
    return Stream(ms), np.array(truth)


# ---- the N mode's density and q(u) -------------------------------------------------------


@pytest.mark.parametrize(
    ("y", "szz", "r2", "scale"),
    [(0.1, 0.02, 0.01, 0.3), (0.9, 0.05, 0.01, 0.3), (-0.4, 0.01, 0.01, 0.3),
     (-2.0, 0.01, 0.01, 0.3), (0.3, 0.001, 0.0004, 0.1), (2.5, 0.2, 0.05, 1.0)],
)  # fmt: skip
def test_the_nlos_density_is_the_convolution(y, szz, r2, scale) -> None:
    s = szz + r2
    f = lambda u: stats.norm.pdf(y - u, scale=math.sqrt(s)) * stats.expon.pdf(u, scale=scale)  # noqa: E731
    want, _ = integrate.quad(f, 0.0, np.inf, epsabs=0.0, epsrel=1e-12, limit=200)
    _, _, ll = nlos_moments(y, szz, r2, scale)
    assert ll == pytest.approx(math.log(want), abs=1e-8)


def test_the_nlos_density_far_in_its_lower_tail() -> None:
    """y = -3 m with S = 0.02: erfc underflows in the naive form; the log density is still
    the convolution's (log-space quadrature about the integrand's peak at u = 0)."""
    y, szz, r2, scale = -3.0, 0.01, 0.01, 0.3
    s = szz + r2
    lf = lambda u: stats.norm.logpdf(y - u, scale=math.sqrt(s)) + stats.expon.logpdf(u, scale=scale)  # noqa: E731
    peak = lf(0.0)
    rest, _ = integrate.quad(lambda u: math.exp(lf(u) - peak), 0.0, 1.0, epsabs=0.0, epsrel=1e-12)
    _, _, ll = nlos_moments(y, szz, r2, scale)
    assert ll == pytest.approx(peak + math.log(rest), abs=1e-8)
    assert ll < -200.0


@pytest.mark.parametrize("z", [-100.0, -30.0, -19.9, -3.0, -0.5, 0.0, 0.7, 4.0])
def test_the_truncated_normal_moments_are_scipys(z: float) -> None:
    """q(u)'s moments, down to mu / sd = -100 (the inverse Mills ratio's asymptotic branch,
    where the normal's tail underflows)."""
    from roboloc.filters.backends._gaussian_update import truncated_normal_moments

    sd = 0.1
    tn = stats.truncnorm(-z, np.inf, loc=z * sd, scale=sd)
    mean, var = truncated_normal_moments(z * sd, sd)
    assert mean == pytest.approx(float(tn.mean()), rel=1e-7)
    assert var == pytest.approx(float(tn.var()), rel=1e-4)


def test_q_u_is_the_variational_fixed_point_where_the_sweeps_converge() -> None:
    """With the state far more certain than the range (szz / S = 0.01) the 10 sweeps reach
    the fixed point: E[u] is the truncated mean about mu = y - szz / S (y - E[u]) - r2 /
    scale, the residual of the state's update less the exponential's pull."""
    y, szz, r2, scale = 0.5, 1e-4, 0.01, 0.3
    eu, vu, _ = nlos_moments(y, szz, r2, scale)
    mu = y - szz / (szz + r2) * (y - eu) - r2 / scale
    tn = stats.truncnorm(-mu / 0.1, np.inf, loc=mu, scale=0.1)
    assert eu == pytest.approx(float(tn.mean()), rel=1e-9)
    assert vu == pytest.approx(float(tn.var()), rel=1e-6)


# ---- one update ------------------------------------------------------------------------------


def _one_update_oracle(m, P, sensor, z, b, mu0, jump):
    """P(N | z), mean and covariance of the four-pair update from independent pieces."""
    from filterpy.kalman import KalmanFilter

    n = m.shape[0]
    zhat = float(sensor.h(m)[0])
    H = np.zeros((1, n))
    for j in range(n):  # central differences
        e = np.zeros(n)
        e[j] = 1e-6
        H[0, j] = (sensor.h(m + e)[0] - sensor.h(m - e)[0]) / 2e-6
    r2 = float(sensor.R(m)[0, 0])
    y = float(z[0]) - zhat
    p, v, s = jump.prob, jump.variance, jump.nlos_scale
    eb = np.eye(n)[b]
    covs = {"walk": P, "jump": P + v * np.outer(eb, eb)}
    pairs = [  # (prior, covariance, NLOS?)
        ((1 - mu0) * (1 - p), "walk", False),
        ((1 - mu0) * p, "jump", True),
        (mu0 * (1 - p), "walk", True),
        (mu0 * p, "jump", False),
    ]
    lik, posts = [], []
    for pr, c, nlos in pairs:
        Pi = covs[c]
        S = float((H @ Pi @ H.T)[0, 0]) + r2
        if nlos:

            def f(u: float, S: float = S) -> float:
                return stats.norm.pdf(y - u, scale=math.sqrt(S)) * stats.expon.pdf(u, scale=s)

            L, _ = integrate.quad(f, 0.0, np.inf, epsabs=0.0, epsrel=1e-12, limit=200)
            eu, vu, _ = nlos_moments(y, S - r2, r2, s)
            off, R = eu, r2 + vu
        else:
            L = stats.norm.pdf(y, scale=math.sqrt(S))
            off, R = 0.0, r2
        lik.append(pr * L)
        kf = KalmanFilter(dim_x=n, dim_z=1)
        kf.x, kf.P, kf.H, kf.R = m.copy(), Pi.copy(), H, np.array([[R]])
        kf.update(np.array([y - off]) + H @ m)
        posts.append((kf.x.copy(), kf.P.copy()))
    w = np.array(lik) / sum(lik)
    mean = sum(wi * x for wi, (x, _) in zip(w, posts, strict=True))
    cov = sum(
        wi * (Pi + np.outer(x - mean, x - mean)) for wi, (x, Pi) in zip(w, posts, strict=True)
    )
    return float(w[1] + w[2]), mean, cov


@pytest.mark.parametrize(("excess", "mu0"), [(0.0, 0.1), (0.6, 0.1), (0.6, 0.8), (-0.2, 0.8)])
def test_one_update_is_bayes_over_the_four_mode_pairs(excess: float, mu0: float) -> None:
    mdl = model()
    sensor = mdl.sensors["uwb/2"]
    rng = np.random.default_rng(4)
    A = rng.standard_normal((8, 8))
    P = 0.005 * A @ A.T + np.diag([0.02, 0.02, 0.1, 0.1, 0.02, 0.03, 0.02, 0.02])
    m = np.array([3.0, 2.5, 0.2, 0.1, 0.05, -0.04, 0.02, 0.0])
    z = np.array([float(sensor.h(m)[0]) + excess])
    modes = np.full(8, 0.1)
    modes[6] = mu0  # anchor 2's bias state is state 6
    p_nlos, mean, cov = _one_update_oracle(m, P, sensor, z, 6, mu0, MODE)
    post, info = ExtendedKalmanFilter(jump=MODE).update(Gaussian(m, P), sensor, z, modes=modes)
    assert info.accepted
    assert modes[6] == pytest.approx(p_nlos, abs=1e-7)
    np.testing.assert_allclose(post.mean, mean, rtol=0, atol=1e-8)
    np.testing.assert_allclose(post.cov, cov, rtol=0, atol=1e-8)
    predicted = mu0 * (1 - MODE.prob) + (1 - mu0) * MODE.prob
    if excess > 0.5:  # a large positive innovation makes NLOS likelier, a negative one less
        assert modes[6] > predicted
    if excess < 0.0:
        assert modes[6] < predicted


def test_a_large_excess_on_an_nlos_link_is_taken_beyond_the_gate() -> None:
    """+1.5 m (about 10 sd of the range) on a link at P(N) = 0.9: the L mode's gate rejects
    it, but the N mode explains it (P(N | z) >= 0.99), so it is taken and its excess goes
    into u, moving the position by less than the plain update would; with nlos_gate = 0 the
    gate rejects it."""
    mdl = model()
    sensor = mdl.sensors["uwb/2"]
    m = np.array([3.0, 2.5, 0.2, 0.1, 0.0, 0.0, 0.0, 0.0])
    P = np.diag([0.01, 0.01, 0.1, 0.1, 0.01, 0.01, 0.01, 0.01])
    z = np.array([float(sensor.h(m)[0]) + 1.5])
    gate = float(stats.chi2.ppf(0.999, 1))
    for g, want in ((0.99, True), (0.0, False)):
        jump = dataclasses.replace(MODE, nlos_gate=g)
        modes = np.full(8, 0.9)
        post, info = ExtendedKalmanFilter(jump=jump).update(
            Gaussian(m, P), sensor, z, gate=gate, modes=modes
        )
        assert info.accepted is want and info.nis > gate
        if want:
            assert modes[6] > 0.99
            assert np.hypot(*(post.mean[:2] - m[:2])) < 0.1
        else:
            np.testing.assert_array_equal(post.mean, m)
            assert modes[6] == pytest.approx(0.9 * 0.99 + 0.1 * 0.01)


# ---- compiled = reference, streaming = offline -----------------------------------------------


@pytest.mark.parametrize("robust", [False, True])
@pytest.mark.parametrize("cls", [ExtendedKalmanFilter, UnscentedKalmanFilter])
def test_compiled_equals_reference_with_the_mode(cls: type, robust: bool) -> None:
    st, _ = nlos_stream(3)
    rob = {"uwb": StudentT(4.0, 10)} if robust else None
    filt = cls(jump=MODE, robust=rob)
    ref = run_filter(filt, model(), prior(), st, gate_prob=GATES, backend="reference")
    fast = run_filter(filt, model(), prior(), st, gate_prob=GATES, backend="compiled")
    assert fast.backend == "gaussian"
    for f in ("mean", "cov"):
        np.testing.assert_allclose(getattr(fast, f), getattr(ref, f), rtol=0, atol=1e-9)
    for name, tr in ref.traces.items():
        np.testing.assert_array_equal(fast.traces[name].accepted, tr.accepted)
        np.testing.assert_allclose(fast.traces[name].nis, tr.nis, rtol=0, atol=1e-9)
    plain = run_filter(cls(jump=PLAIN, robust=rob), model(), prior(), st, gate_prob=GATES)
    assert np.max(np.abs(plain.mean[:, :2] - fast.mean[:, :2])) > 0.01  # the mode does act


def test_the_python_online_filter_equals_the_offline_reference_run() -> None:
    from roboloc.filters.online import OnlineFilter

    st, _ = nlos_stream(5, T=60)
    filt = ExtendedKalmanFilter(jump=MODE)
    ref = run_filter(filt, model(), prior(), st, gate_prob=GATES, backend="reference")
    of = OnlineFilter(filt, model(), prior(), t0=0.0, gate_prob=GATES)
    last = {}
    for mm in st:
        of.process(mm.t, mm.sensor, mm.z)
        last[mm.t] = of.mean.copy()
    t = np.array(sorted(last))
    np.testing.assert_array_equal(t, ref.t)
    np.testing.assert_allclose(np.array([last[x] for x in t]), ref.mean, rtol=0, atol=1e-10)


def test_late_measurements_replay_the_links_modes_in_both_streaming_engines() -> None:
    """Ranges arriving up to 0.3 s late (window 0.5 s): the compiled engine and the Python
    OnlineFilter re-run from the state before the late one, P(NLOS) of every link included,
    and agree after every event; both end where the offline run in time order ends."""
    from roboloc.filters.online import OnlineFilter
    from roboloc.filters.run import gate_thresholds
    from roboloc.online._engine import compiled_engine

    st, _ = nlos_stream(9, T=80)
    filt, mdl = ExtendedKalmanFilter(jump=MODE), model()
    rng = np.random.default_rng(1)
    arrival = np.array([m.t + rng.uniform(0.0, 0.3) for m in st])
    order = np.argsort(arrival, kind="stable")
    eng = compiled_engine(filt, mdl, prior(), 0.0, gates=gate_thresholds(GATES, mdl), window_s=0.5)
    assert not isinstance(eng, str), eng
    of = OnlineFilter(filt, mdl, prior(), t0=0.0, window_s=0.5, gate_prob=GATES)
    n_late = 0
    for i in order:
        m = st[int(i)]
        n_late += m.t < of.t
        eng.process(m.t, m.sensor, m.z)
        of.process(m.t, m.sensor, m.z)
        np.testing.assert_allclose(eng.mean, of.mean, rtol=0, atol=1e-9)
    assert n_late > 50
    ref = run_filter(filt, mdl, prior(), st, gate_prob=GATES, backend="reference")
    np.testing.assert_allclose(eng.mean, ref.mean[-1], rtol=0, atol=1e-9)
    np.testing.assert_allclose(eng.cov, ref.cov[-1], rtol=0, atol=1e-9)


@pytest.mark.parametrize("filt", ["ekf", "ukf"])
def test_the_compiled_stream_equals_the_offline_reference_run(tmp_path, filt: str) -> None:
    """The streaming session (compiled single steps, P(N) carried between them) on the first
    15 s of the corridor example (its glass partition puts links into NLOS)."""
    from conftest import REPO
    from roboloc.io import read_log
    from roboloc.io.log import write_log
    from roboloc.online import StreamSession
    from roboloc.pipeline import RunConfig, localize
    from roboloc.sim import load_scenario, simulate
    from test_online import _last_per_time, _rows

    log = simulate(load_scenario(REPO / "examples" / "corridor.toml"), 1)
    log = dataclasses.replace(log, tables={k: v[v["t"] <= 15.0] for k, v in log.tables.items()})
    write_log(log, tmp_path / "log")
    log = read_log(tmp_path / "log")

    def cfg(backend: str = "auto", scale: float = SCALE) -> RunConfig:
        return RunConfig.load(
            overrides={"sensors": ["uwb_range", "qr"], "filter": filt, "backend": backend,
                       "bias.nlos_scale": scale}
        )  # fmt: skip

    s = StreamSession(log, cfg(), window_s=0.0, warmup_s=1.0)
    out = s.run(_rows(log))
    assert s.engine == "compiled", s.engine_reason
    est = localize(log, cfg("reference"))
    t, pos = _last_per_time(out)
    np.testing.assert_array_equal(t, est.t)
    np.testing.assert_allclose(pos, est.position, rtol=0, atol=1e-9)
    plain = localize(log, cfg("reference", 0.0))
    assert np.max(np.abs(plain.position - est.position)) > 1e-3


# ---- what it is for --------------------------------------------------------------------------


def test_the_mode_is_more_accurate_on_an_exponential_nlos_link() -> None:
    """Anchor 2 in NLOS for 8 s of 15 (excess Exp(0.3 m)): EKF position RMSE with the mode
    below that of the two bias hypotheses on each of 8 seeds, and NEES of the position within
    its 95 % bounds on most epochs."""
    gains, inside = [], []
    for seed in range(8):
        st, truth = nlos_stream(100 + seed)
        res = {}
        for name, jump in (("mode", MODE), ("plain", PLAIN)):
            r = run_filter(ExtendedKalmanFilter(jump=jump), model(), prior(), st, gate_prob=GATES)
            k = np.minimum(
                np.searchsorted(np.round(r.t, 9), np.arange(150) * 0.1 + 0.09), len(r.t) - 1
            )
            e = r.mean[k, :2] - truth
            res[name] = float(np.sqrt(np.mean(np.sum(e * e, axis=1))))
            if name == "mode":
                nees = np.einsum("ki,kij,kj->k", e, np.linalg.inv(r.cov[k][:, :2, :2]), e)
                inside.append(float(np.mean(nees <= stats.chi2.ppf(0.975, 2))))
        gains.append(res["plain"] - res["mode"])
    assert min(gains) > 0.0, gains
    assert float(np.mean(inside)) >= 0.85, inside


# ---- the pipeline ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def corridor_log(tmp_path_factory: pytest.TempPathFactory):
    from conftest import REPO
    from roboloc.sim import simulate_to_dir

    out = tmp_path_factory.mktemp("nlos") / "corridor"
    simulate_to_dir(REPO / "examples" / "corridor.toml", out, 0)
    return out


def test_the_pipeline_builds_the_mode(corridor_log) -> None:
    """``bias.nlos_*`` reach the EKF / UKF's BiasJump and ``run.toml``'s record; the PF (which
    samples the jumps) and the default do not take the mode."""
    from roboloc.io import read_log
    from roboloc.pipeline import RunConfig
    from roboloc.pipeline.localize import plan_run

    log = read_log(corridor_log)
    over = {"sensors": ["uwb_range"], "bias.nlos_scale": 0.25, "bias.nlos_gate": 0.9}
    for filt in ("ekf", "ukf"):
        plan = plan_run(log, RunConfig.from_dict(overrides={**over, "filter": filt}))
        spec = plan.filt.jump
        assert (spec.nlos_scale, spec.nlos_gate, spec.nlos_prior) == (0.25, 0.9, 0.1)
        assert (
            "LOS / NLOS mode per link, NLOS excess exponential with mean 0.25 m"
            in (plan.resolved["bias_jump"])
        )
    pf = plan_run(log, RunConfig.from_dict(overrides={**over, "filter": "pf"}))
    assert pf.filt.jump.nlos_scale == 0.0 and "NLOS" not in pf.resolved["bias_jump"]
    plain = plan_run(log, RunConfig.from_dict(overrides={"sensors": ["uwb_range"]}))
    assert plain.filt.jump.nlos_scale == 0.0  # off by default


@pytest.mark.parametrize(
    ("key", "value"),
    [("bias.nlos_scale", -0.1), ("bias.nlos_gate", 1.5), ("bias.nlos_prior", -0.2)],
)
def test_bad_values_are_config_errors(key: str, value: float) -> None:
    from roboloc.pipeline import RunConfig

    with pytest.raises(ConfigError, match=key.split(".")[1]):
        RunConfig.load(overrides={key: value})


@pytest.mark.parametrize(
    "kw", [{"nlos_scale": -1.0}, {"nlos_gate": 1.2}, {"nlos_prior": 1.0}, {"nlos_scale": math.nan}]
)
def test_bad_mode_specs(kw: dict[str, float]) -> None:
    with pytest.raises(ConfigError, match="nlos_"):
        BiasJump(0.01, 0.09, **kw)
