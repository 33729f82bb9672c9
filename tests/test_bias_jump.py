"""The bias-jump mixture of the EKF / UKF (:class:`~roboloc.filters.robust.BiasJump`).

Each accepted measurement on a bias state is updated under "the bias only walked" (the
predicted covariance) and "it also jumped by N(0, v)" (its variance plus v), weighted by the
two predictive likelihoods and the prior probability of a jump, and merged by moment matching
(GPB1). Checked here:

* one update against an independent answer: the exact posterior of the two-component prior
  mixture under a linear-Gaussian measurement, built from FilterPy's ``KalmanFilter`` (each
  component's update and its log-likelihood) and merged by hand;
* the predictive density of the robust weights against scipy's multivariate t;
* the compiled Gaussian backend equals the reference loop (EKF, UKF) with jumps and
  re-acquisition both firing;
* a 0.35 m bias step, below the gate, is learnt within a second with the jumps and not
  without them (the walk alone follows it at 0.01 m/sqrt(s));
* the particle filter's sampled jumps: the number of particles that jump in an epoch is
  binomial and the jump sizes normal of the stated variance (compiled kernel and reference
  loop), and the PF learns the same sub-gate step with them and not without;
* the pipeline: the jump probability is 1 - exp(-dt / jump_time) with dt the log's median
  interval, computed here from the log's table; the EKF / PF bias states walk at
  ``bias.jump_walk``, the grid's at ``bias.range_walk``; ``run.toml`` records it; bad values
  are one-line errors.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from roboloc.core.belief import Gaussian
from roboloc.core.stream import Stream
from roboloc.errors import ConfigError
from roboloc.filters.ekf import ExtendedKalmanFilter
from roboloc.filters.robust import BiasJump, BiasReacquire, _predictive_loglik
from roboloc.filters.run import run_filter
from roboloc.filters.ukf import UnscentedKalmanFilter
from roboloc.pipeline import RunConfig
from roboloc.pipeline.localize import plan_run
from roboloc.sim import simulate_to_dir
from test_bias_reacquire import GATES, model, prior
from test_bias_reacquire import stream as reacquire_stream

ROOT = Path(__file__).resolve().parents[1]
JUMP = BiasJump(0.01, 0.09)


def stream(steps: dict[int, tuple[float, float]], seed: int = 5, T: int = 120) -> Stream:
    """The log of tests/test_bias_reacquire.py with its bias ``steps`` (anchor -> (time s,
    its bias from then on, m))."""
    return reacquire_stream(seed=seed, T=T, steps=steps)


# ---- one update against the exact mixture posterior -----------------------------------


@pytest.mark.parametrize("z_offset", [0.0, 0.25, -0.3])
def test_one_update_is_the_moment_matched_mixture_posterior(z_offset: float) -> None:
    """EKF update with a jump = the exact two-component posterior's mean and covariance,
    from FilterPy's Kalman update of each prior component (H the finite-difference Jacobian
    of h at the mean, the innovation z - h(m)) and its log-likelihood."""
    from filterpy.kalman import KalmanFilter

    mdl = model()
    sensor = mdl.sensors["uwb/1"]
    rng = np.random.default_rng(2)
    A = rng.standard_normal((8, 8))
    P = 0.01 * A @ A.T + np.diag([0.04, 0.04, 0.1, 0.1, 0.02, 0.03, 0.02, 0.02])
    m = np.array([3.0, 2.5, 0.2, 0.1, 0.05, -0.04, 0.02, 0.0])
    zhat = float(sensor.h(m)[0])
    z = np.array([zhat + z_offset])
    H = np.zeros((1, 8))
    for j in range(8):  # central differences, independent of the model's Jacobian
        e = np.zeros(8)
        e[j] = 1e-6
        H[0, j] = (sensor.h(m + e)[0] - sensor.h(m - e)[0]) / 2e-6
    comps = []
    for Pi in (P, P + JUMP.variance * np.outer(np.eye(8)[5], np.eye(8)[5])):
        kf = KalmanFilter(dim_x=8, dim_z=1)
        kf.x, kf.P, kf.H, kf.R = m.copy(), Pi.copy(), H, np.array([[0.01]])
        kf.update(z - zhat + H @ m)  # the linearised measurement: its innovation is z - h(m)
        comps.append((kf.x.copy(), kf.P.copy(), float(kf.log_likelihood)))
    lw = np.array([math.log1p(-JUMP.prob) + comps[0][2], math.log(JUMP.prob) + comps[1][2]])
    w = np.exp(lw - lw.max())
    w /= w.sum()
    mean = w[0] * comps[0][0] + w[1] * comps[1][0]
    cov = sum(
        wi * (Pi + np.outer(xi - mean, xi - mean)) for wi, (xi, Pi, _) in zip(w, comps, strict=True)
    )
    post, info = ExtendedKalmanFilter(jump=JUMP).update(Gaussian(m, P), sensor, z)
    assert info.accepted
    np.testing.assert_allclose(post.mean, mean, rtol=0, atol=1e-9)
    np.testing.assert_allclose(post.cov, cov, rtol=0, atol=1e-9)
    if abs(z_offset) > 0.2:  # a large innovation moves the bias further than the walk alone
        walk_only, _ = ExtendedKalmanFilter().update(Gaussian(m, P), sensor, z)
        assert abs(post.mean[5] - m[5]) > abs(walk_only.mean[5] - m[5])
        assert post.cov[5, 5] > walk_only.cov[5, 5]


@pytest.mark.parametrize("dim", [1, 2, 3])
@pytest.mark.parametrize("dof", [3.0, 4.0, 30.0])
def test_the_robust_weight_density_is_the_multivariate_t(dim: int, dof: float) -> None:
    rng = np.random.default_rng(dim)
    A = rng.standard_normal((dim, dim))
    S = A @ A.T + 0.5 * np.eye(dim)
    y = rng.standard_normal(dim)
    nis = float(y @ np.linalg.solve(S, y))
    ll = float(stats.multivariate_normal(np.zeros(dim), S).logpdf(y))
    want = float(stats.multivariate_t(np.zeros(dim), S, df=dof).logpdf(y))
    assert _predictive_loglik(nis, ll, dim, dof) == pytest.approx(want, abs=1e-10)
    assert _predictive_loglik(nis, ll, dim, math.inf) == ll


# ---- compiled = reference ----------------------------------------------------------------


@pytest.mark.parametrize("robust", [False, True])
@pytest.mark.parametrize("cls", [ExtendedKalmanFilter, UnscentedKalmanFilter])
def test_compiled_equals_reference_with_jumps(cls: type, robust: bool) -> None:
    """With and without the Student-t update (the defaults run both: its t densities weigh
    the two hypotheses)."""
    from roboloc.filters.robust import StudentT

    mdl, st = model(), stream({1: (4.0, 0.35), 3: (7.0, -1.2)})
    rob = {"uwb": StudentT(4.0, 10)} if robust else None
    filt = cls(jump=JUMP, reacquire=BiasReacquire(3, 0.09), robust=rob)
    ref = run_filter(filt, mdl, prior(), st, gate_prob=GATES, backend="reference")
    fast = run_filter(filt, mdl, prior(), st, gate_prob=GATES, backend="compiled")
    assert fast.backend == "gaussian"
    for f in ("mean", "cov", "mean_pred", "cov_pred"):
        np.testing.assert_allclose(getattr(fast, f), getattr(ref, f), rtol=0, atol=1e-9)
    assert [e.row for e in fast.events] == [e.row for e in ref.events]
    # the jumps did something: the run differs from the walk-only one
    off = run_filter(cls(reacquire=BiasReacquire(3, 0.09)), mdl, prior(), st, gate_prob=GATES)
    assert np.max(np.abs(off.mean[:, 5] - fast.mean[:, 5])) > 0.05


# ---- a step below the gate -----------------------------------------------------------------


def test_a_step_below_the_gate_is_learnt_with_jumps_and_not_without() -> None:
    """Anchor 1's bias steps by 0.35 m at t = 4 s (about 3 sigma of a range: mostly not
    gated). One second later the jump filter has it within 0.12 m; the walk-only filter
    (0.01 m/sqrt(s)) is still more than 0.2 m off."""
    mdl, st = model(), stream({1: (4.0, 0.35)})
    on = run_filter(ExtendedKalmanFilter(jump=JUMP), mdl, prior(), st, gate_prob=GATES)
    off = run_filter(ExtendedKalmanFilter(), mdl, prior(), st, gate_prob=GATES)
    k = np.searchsorted(on.t, 5.0)
    assert abs(on.mean[k, 5] - 0.35) < 0.12
    assert abs(off.mean[k, 5] - 0.35) > 0.2
    late = on.t > 5.0  # and the jump filter's bias error is consistent with its variance
    err = on.mean[late, 5] - 0.35
    nees = err**2 / on.cov[late, 5, 5]
    assert float(np.mean(nees)) < 3.0


# ---- the pipeline --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def lab_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("jump") / "lab"
    simulate_to_dir(ROOT / "examples" / "corridor.toml", out, 0)
    return out


def test_the_pipeline_builds_the_jump_from_the_log(lab_log: Path) -> None:
    from roboloc.io import read_log

    log = read_log(lab_log)
    rng_t = log["uwb_range"]
    dts = [
        float(np.median(np.diff(np.sort(g["t"].to_numpy())))) for _, g in rng_t.groupby("anchor_id")
    ]
    dt = float(np.median(dts))
    plan = plan_run(log, RunConfig.from_dict(overrides={"filter": "ekf", "sensors": ["uwb_range"]}))
    spec = plan.filt.jump
    assert isinstance(spec, BiasJump)
    assert spec.prob == pytest.approx(1.0 - math.exp(-dt / 30.0), rel=1e-12)
    assert spec.variance == pytest.approx(0.3**2)
    assert plan.model.motion.walk == pytest.approx(0.01)
    assert plan.resolved["bias_jump"].startswith(f"jump probability {spec.prob:.3g}")
    pf = plan_run(log, RunConfig.from_dict(overrides={"filter": "pf", "sensors": ["uwb_range"]}))
    assert pf.filt.jump == spec and pf.model.motion.walk == pytest.approx(0.01)
    grid = plan_run(
        log, RunConfig.from_dict(overrides={"filter": "grid", "sensors": ["uwb_range"]})
    )
    assert grid.filt.range_bias.walk == pytest.approx(0.05)  # the walk that folds jumps in
    assert grid.resolved["bias_jump"] == "off: the GridFilter does not take bias jumps"
    off = plan_run(
        log,
        RunConfig.from_dict(
            overrides={"filter": "ukf", "sensors": ["uwb_range"], "bias.jump_time": 0.0}
        ),
    )
    assert off.filt.jump is None and off.model.motion.walk == pytest.approx(0.05)
    assert off.resolved["bias_jump"] == "off (bias.jump_time = 0)"


@pytest.mark.parametrize("key", ["bias.jump_time", "bias.jump_walk"])
def test_bad_values_are_config_errors(key: str) -> None:
    with pytest.raises(ConfigError, match=key.split(".")[1]):
        RunConfig.from_dict(overrides={key: -1.0})


@pytest.mark.parametrize("prob, var", [(0.0, 0.09), (1.0, 0.09), (0.1, 0.0), (0.1, math.nan)])
def test_bad_jump_specs(prob: float, var: float) -> None:
    with pytest.raises(ConfigError, match="bias jump"):
        BiasJump(prob, var)


def test_the_error_state_ekf_refuses_jumps() -> None:
    from roboloc.filters.eskf import ErrorStateEKF
    from roboloc.filters.run import _check_jump

    with pytest.raises(ConfigError, match="ErrorStateEKF does not take bias jumps"):
        _check_jump(ErrorStateEKF(jump=JUMP))


# ---- the particle filter ---------------------------------------------------------------------


def _jump_counts(x0: np.ndarray, x1: np.ndarray, b: int) -> tuple[int, np.ndarray]:
    d = x1[:, b] - x0[:, b]
    moved = d != 0.0
    others = np.delete(np.arange(x0.shape[1]), b)
    assert np.array_equal(x1[:, others], x0[:, others])  # only that state moves
    return int(moved.sum()), d[moved]


@pytest.mark.parametrize("path", ["compiled", "reference"])
def test_the_particle_jump_draws_are_binomial_and_normal(path: str) -> None:
    """One epoch's jumps of a bias state: the number of particles that jump is within the
    99.9 % interval of Binomial(N, prob), and the jump sizes' variance within the 99.9 %
    chi-square interval of ``variance`` (compiled kernel and reference alike)."""
    from roboloc.core.belief import ParticleSet
    from roboloc.filters.backends import _random
    from roboloc.filters.backends.particle import _jump
    from roboloc.filters.run import _jump_bias

    N, b, spec = 200_000, 5, BiasJump(0.02, 0.09)
    rng = np.random.default_rng(4)
    x0 = rng.standard_normal((N, 8))
    if path == "compiled":
        x1 = x0.copy()
        bounds = _random.block_bounds(N)
        st = _random.stream_states(9, bounds.shape[0] - 1)
        zx, zr = _random.zig_tables()
        _jump(x1, b, spec.prob, math.sqrt(spec.variance), st, zx, zr, bounds)
    else:
        x1 = _jump_bias(ParticleSet(x0.copy(), np.zeros(N)), [b], spec, rng).x
    k, d = _jump_counts(x0, x1, b)
    lo, hi = stats.binom(N, spec.prob).ppf([0.0005, 0.9995])
    assert lo <= k <= hi, (k, lo, hi)
    v_lo, v_hi = spec.variance * stats.chi2(k).ppf([0.0005, 0.9995]) / k
    assert v_lo <= float(np.mean(d**2)) <= v_hi


@pytest.mark.parametrize("path", ["compiled", "reference"])
def test_the_particle_filter_learns_a_step_below_the_gate_with_jumps(path: str) -> None:
    """The 0.35 m step of anchor 1 (as for the EKF above), 4000 particles: with the jumps the
    PF has it within 0.12 m one second later, with the walk alone it is still > 0.2 m off."""
    from roboloc.filters.particle import ParticleFilter

    mdl, st = model(), stream({1: (4.0, 0.35)}, T=55)

    def go(jump: BiasJump | None) -> np.ndarray:
        filt = ParticleFilter(4000, regularize=True, jump=jump)
        res = run_filter(filt, mdl, prior(), st, rng=3, gate_prob=GATES, backend=path)
        assert res.backend == ("reference" if path == "reference" else "particle")
        return res.mean[np.searchsorted(res.t, 5.0) :, 5]

    on, off = go(JUMP), go(None)
    assert abs(on[0] - 0.35) < 0.12
    assert abs(off[0] - 0.35) > 0.2


def test_the_online_particle_filter_takes_the_jumps() -> None:
    """The streaming (Python) particle filter draws the jumps too: fed the stream one
    measurement at a time it learns the 0.35 m sub-gate step, and without them it does not."""
    from roboloc.filters.online import OnlineFilter
    from roboloc.filters.particle import ParticleFilter

    mdl, st = model(), stream({1: (4.0, 0.35)}, T=60)

    def bias_at_5s(jump: BiasJump | None) -> float:
        of = OnlineFilter(
            ParticleFilter(4000, regularize=True, jump=jump), mdl, prior(), 0.0, rng=3,
            gate_prob=GATES,
        )  # fmt: skip
        for m in st:
            if m.t > 5.0:
                break
            of.process(m.t, m.sensor, m.z)
        return float(of.mean[5])

    assert abs(bias_at_5s(JUMP) - 0.35) < 0.12
    assert abs(bias_at_5s(None) - 0.35) > 0.2
