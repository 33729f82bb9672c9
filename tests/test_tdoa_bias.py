"""TDOA pair-bias states (issue 10 item 2).

* The compiled TDOA block with a bias index (``SENSOR_TDOA`` parameter 10) equals
  :class:`~roboloc.models.augment.BiasedTdoa`'s reference ``h`` / ``H`` (and ``H`` the finite
  differences of ``h``); a TDOA spec without a bias state carries index -1.
* The compiled Gaussian backend equals the reference EKF / UKF to 1e-9 on a run with one
  random-walk bias state per pair.
* A simulated constant pair bias is recovered inside its posterior 99 % interval.
* ``roboloc run``'s plan carries the pair biases by default and not when a noise file gives
  them, with the grid, or with ``bias.uwb_tdoa = false``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from roboloc.core.belief import Gaussian
from roboloc.core.model import StateSpaceModel
from roboloc.core.stream import Stream
from roboloc.errors import ConfigError, ModelError
from roboloc.filters import ExtendedKalmanFilter, UnscentedKalmanFilter
from roboloc.filters.run import run_filter
from roboloc.models import _blocks, _spec
from roboloc.models.augment import (
    BiasedRange,
    BiasedTdoa,
    BiasWalkMotion,
    RangeBiasMotion,
    _BiasedScalar,
)
from roboloc.models.inertial3d import Tdoa3D
from roboloc.models.motion import ConstantVelocity
from roboloc.models.noise import Gaussian1D
from roboloc.models.sensors import UwbTdoa

ROOT = Path(__file__).resolve().parents[1]

ANCHORS = np.array([[0.0, 0.0], [8.0, 0.5], [7.5, 6.0], [0.5, 5.5]])
PAIR_BIAS = np.array([0.25, -0.15, 0.1])  # m, the simulated constant pair biases
SIGMA = 0.05  # m, TDOA noise


def _tdoa_model(walk: float) -> StateSpaceModel:
    """CV (4 states) + 3 pair-bias states; pairs (A0, A1), (A0, A2), (A0, A3)."""
    n0, k = 4, 3
    motion = RangeBiasMotion(ConstantVelocity(2, 0.05), k, walk)
    sensors = {
        f"uwb_tdoa/A0-A{j + 1}": BiasedTdoa(
            UwbTdoa(ANCHORS[0], ANCHORS[j + 1], state_dim=n0, noise=Gaussian1D(SIGMA)),
            n0 + j,
            n0 + k,
        )
        for j in range(k)
    }
    return StateSpaceModel(motion, sensors)


def _tdoa_stream(seed: int, T: int = 300) -> tuple[Stream, np.ndarray]:
    """A circle at 0.5 m/s around (4, 3), TDOA to each pair at 10 Hz with PAIR_BIAS."""
    rng = np.random.default_rng(seed)
    t = np.arange(1, T + 1) * 0.1
    w = 0.5 / 2.0
    pos = np.column_stack([4.0 + 2.0 * np.cos(w * t), 3.0 + 2.0 * np.sin(w * t)])
    rows_t, rows_s, rows_z = [], [], []
    for i, ti in enumerate(t):
        da = np.linalg.norm(pos[i] - ANCHORS[0])
        for j in range(3):
            db = np.linalg.norm(pos[i] - ANCHORS[j + 1])
            rows_t.append(ti)
            rows_s.append(j)
            rows_z.append(db - da + PAIR_BIAS[j] + SIGMA * rng.standard_normal())
    names = [f"uwb_tdoa/A0-A{j + 1}" for j in range(3)]
    stream = Stream.from_arrays(
        np.asarray(rows_t), np.asarray(rows_s), np.asarray(rows_z)[:, None], names=names
    )
    return stream, pos


def _prior() -> Gaussian:
    mean = np.array([6.0, 3.0, 0.0, 0.5, 0.0, 0.0, 0.0])
    return Gaussian(mean, np.diag([0.3**2, 0.3**2, 0.5**2, 0.5**2, 0.3**2, 0.3**2, 0.3**2]))


# ------------------------------------------------------------------------------ the block


def test_tdoa_spec_carries_a_bias_index() -> None:
    s = UwbTdoa((0.0, 0.0), (4.0, 1.0), noise=Gaussian1D(0.1, bias=0.02))
    sp = s.compiled_spec()
    assert sp is not None and sp.params.shape == (11,)
    assert sp.params[9] == pytest.approx(0.02) and sp.params[10] == -1.0
    b = _spec.with_bias_index(sp, 5)
    assert b.params[10] == 5.0 and np.array_equal(b.params[:10], sp.params[:10])
    pos = _spec.sensor_spec(_spec.SENSOR_POSITION, [2], 2, np.eye(2))
    with pytest.raises(ModelError, match=r"bias_index.*position"):
        _spec.with_bias_index(pos, 3)
    with pytest.raises(ModelError, match="bias_index"):
        _spec.with_bias_index(sp, -2)


def test_range_and_tdoa_biases_share_one_base() -> None:
    assert issubclass(BiasedRange, _BiasedScalar) and issubclass(BiasedTdoa, _BiasedScalar)
    assert "h" not in vars(BiasedTdoa) and "H" not in vars(BiasedRange)
    with pytest.raises(ModelError, match="bias_index"):
        BiasedTdoa(UwbTdoa((0.0, 0.0), (1.0, 0.0), state_dim=4), 2, 6)


@pytest.mark.parametrize("dims", [2, 3])
def test_compiled_tdoa_block_equals_reference(dims: int) -> None:
    rng = np.random.default_rng(3)
    n0 = 2 * dims
    a, b = rng.uniform(-3, 3, dims), rng.uniform(-3, 3, dims)
    base = UwbTdoa(a, b, state_dim=n0, dims=dims, noise=Gaussian1D(0.1, bias=-0.03))
    s = BiasedTdoa(base, n0 + 1, n0 + 3)
    sp = s.compiled_spec()
    assert sp is not None and sp.kind == _spec.SENSOR_TDOA and sp.params[10] == n0 + 1
    for _ in range(20):
        x = rng.normal(size=n0 + 3)
        h = np.empty(1)
        H = np.empty((1, n0 + 3))
        _blocks.sensor_h(sp.kind, np.asarray(sp.params), x, h)
        _blocks.sensor_H(sp.kind, np.asarray(sp.params), x, H)
        np.testing.assert_allclose(h, s.h(x), rtol=0, atol=1e-12)
        np.testing.assert_allclose(H, s.H(x), rtol=0, atol=1e-12)
        eps = 1e-6
        fd = np.array(
            [(s.h(x + eps * e) - s.h(x - eps * e))[0] / (2 * eps) for e in np.eye(n0 + 3)]
        )
        np.testing.assert_allclose(H[0], fd, atol=1e-7)
    # no bias state: the same block adds nothing
    sp0 = base.compiled_spec()
    assert sp0 is not None
    x = rng.normal(size=n0)
    h0 = np.empty(1)
    _blocks.sensor_h(sp0.kind, np.asarray(sp0.params), x, h0)
    np.testing.assert_allclose(h0, base.h(x), atol=1e-12)


def test_biased_tdoa_on_the_3d_inertial_state() -> None:
    """BiasedTdoa over Tdoa3D: h adds the state, H has the 1 (the reference ESKF path)."""
    rng = np.random.default_rng(5)
    base = Tdoa3D((0.0, 0.0, 2.0), (4.0, 1.0, 0.3), (0.01, 0.0, 0.09), Gaussian1D(0.1), 15)
    s = BiasedTdoa(base, 16, 18)
    assert s.compiled_spec() is None
    x = np.concatenate([rng.normal(size=15) * 0.3, [0.1, -0.2, 0.3]])
    np.testing.assert_allclose(s.h(x), base.h(x[:15]) - 0.2, atol=1e-14)
    H = s.H(x)
    np.testing.assert_allclose(H[0, :15], base.H(x[:15])[0], atol=1e-14)
    assert H[0, 16] == 1.0 and H[0, 15] == 0.0 and H[0, 17] == 0.0


def test_appended_states_of_one_rate_stay_compiled() -> None:
    cv = ConstantVelocity(2, 0.1)
    inner = RangeBiasMotion(cv, 3, 0.05)
    both = RangeBiasMotion(inner, 4, 0.05)
    sp = both.compiled_spec()
    assert sp is not None and sp.dim == 11 and sp.params[0] == 4.0
    assert sp.params[1] == pytest.approx(0.05**2)
    assert RangeBiasMotion(inner, 4, 0.02).compiled_spec() is None
    assert BiasWalkMotion(cv, (0.01, 0.01)).compiled_spec() is not None
    assert BiasWalkMotion(cv, (0.01, 0.02)).compiled_spec() is None


# ------------------------------------------------------------------------------ the filters


@pytest.mark.parametrize("filt", [ExtendedKalmanFilter, UnscentedKalmanFilter])
def test_compiled_equals_reference_with_pair_bias_states(filt: type) -> None:
    model = _tdoa_model(walk=0.02)
    stream, _ = _tdoa_stream(1, T=120)
    ref = run_filter(filt(), model, _prior(), stream, t0=0.0, backend="reference")
    fast = run_filter(filt(), model, _prior(), stream, t0=0.0, backend="compiled")
    assert fast.backend != "reference"
    np.testing.assert_allclose(fast.mean, ref.mean, rtol=0, atol=1e-9)
    np.testing.assert_allclose(fast.cov, ref.cov, rtol=0, atol=1e-9)


def test_constant_pair_bias_is_recovered_in_its_posterior_interval() -> None:
    model = _tdoa_model(walk=0.0)
    stream, pos = _tdoa_stream(7)
    res = run_filter(ExtendedKalmanFilter(), model, _prior(), stream, t0=0.0)
    m, P = res.mean[-1], res.cov[-1]
    sd = np.sqrt(np.diag(P)[4:])
    z = (m[4:] - PAIR_BIAS) / sd
    assert np.all(np.abs(z) < 2.576), (m[4:], sd)  # inside the 99 % interval
    assert np.all(sd < 0.1)  # informative (prior sd 0.3 m)
    assert np.linalg.norm(m[:2] - pos[-1]) < 0.2
    # without the bias states the same data give a biased track
    plain = StateSpaceModel(
        ConstantVelocity(2, 0.05),
        {
            nm: UwbTdoa(ANCHORS[0], ANCHORS[j + 1], state_dim=4, noise=Gaussian1D(SIGMA))
            for j, nm in enumerate(stream.names)
        },
    )
    p0 = Gaussian(_prior().mean[:4], _prior().cov[:4, :4])
    res0 = run_filter(ExtendedKalmanFilter(), plain, p0, stream, t0=0.0)
    err_b = np.sqrt(np.mean(np.sum((res.mean[:, :2] - pos) ** 2, axis=1)[100:]))
    err_0 = np.sqrt(np.mean(np.sum((res0.mean[:, :2] - pos) ** 2, axis=1)[100:]))
    assert err_b < err_0


# ------------------------------------------------------------------------------ roboloc run


@pytest.fixture(scope="module")
def lab_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from roboloc.sim import simulate_to_dir

    out = tmp_path_factory.mktemp("tdoabias") / "lab"
    simulate_to_dir(ROOT / "examples" / "paper_lab.toml", out, 0)
    return out


def test_run_plan_carries_pair_biases_by_default(lab_log: Path, tmp_path: Path) -> None:
    from roboloc.io import read_log
    from roboloc.pipeline import RunConfig
    from roboloc.pipeline.localize import plan_run

    log = read_log(lab_log)
    plan = plan_run(log, RunConfig.from_dict(overrides={"filter": "ekf"}))
    names = list(plan.state_names)
    pairs = ["A1-A2", "A1-A3", "A1-A4"]
    idx = [names.index(f"b_{p}") for p in pairs]
    for p, i in zip(pairs, idx, strict=True):
        s = plan.model.sensors[f"uwb_tdoa/{p}"]
        assert isinstance(s, BiasedTdoa) and s.bias_index == i
        assert plan.prior.cov[i, i] == pytest.approx(0.3**2)
    assert isinstance(plan.model.sensors["uwb_range/A1"], BiasedRange)
    assert plan.model.motion.compiled_spec() is not None  # range + pair biases: one rate
    off = plan_run(log, RunConfig.from_dict(overrides={"filter": "ekf", "bias.uwb_tdoa": False}))
    assert not any(n.startswith("b_A1-") for n in off.state_names)
    assert type(off.model.sensors["uwb_tdoa/A1-A2"]) is UwbTdoa
    grid = plan_run(
        log,
        RunConfig.from_dict(
            overrides={"filter": "grid", "sensors": ["uwb_tdoa"], "grid.resolution": 0.5}
        ),
    )
    assert type(grid.model.sensors["uwb_tdoa/A1-A2"]) is UwbTdoa
    with pytest.raises(ConfigError, match=r"bias\.uwb_tdoa"):
        plan_run(
            log,
            RunConfig.from_dict(
                overrides={"filter": "grid", "sensors": ["uwb_tdoa"], "bias.uwb_tdoa": True}
            ),
        )
    # a noise file's kind-level entry (sigma, a common bias) describes every pair alike: the
    # pair states stay, started at its bias; per-pair entries calibrate the pairs: no states
    nf = tmp_path / "noise.toml"
    nf.write_text('[uwb_tdoa]\nfamily = "gaussian"\nsigma = 0.1\nbias = 0.0\n')
    cal = plan_run(log, RunConfig.from_dict(overrides={"filter": "ekf", "noise_file": str(nf)}))
    assert isinstance(cal.model.sensors["uwb_tdoa/A1-A2"], BiasedTdoa)
    assert "b_A1-A2" in cal.state_names
    nf.write_text('[uwb_tdoa]\nsigma = 0.1\n[uwb_tdoa."A1-A2"]\nbias = 0.02\n')
    cal = plan_run(log, RunConfig.from_dict(overrides={"filter": "ekf", "noise_file": str(nf)}))
    assert type(cal.model.sensors["uwb_tdoa/A1-A2"]) is UwbTdoa
    assert not any(n.startswith("b_A1-") for n in cal.state_names)
    assert isinstance(cal.model.sensors["uwb_range/A1"], BiasedRange)


def test_uwb_range_bias_does_not_leak_into_the_pair_prior(lab_log: Path) -> None:
    """The pair state's prior mean comes from full_prior's ``b_`` branch (the range noise
    mean); the sensor subtracts it, so the predicted TDOA at the prior is the configured
    one."""
    from roboloc.io import read_log
    from roboloc.pipeline import RunConfig
    from roboloc.pipeline.localize import plan_run

    log = read_log(lab_log)
    tdoa = {"filter": "ekf", "sensors": ["uwb_tdoa"]}
    a = plan_run(log, RunConfig.from_dict(overrides=tdoa))
    b = plan_run(log, RunConfig.from_dict(overrides={**tdoa, "sensor.uwb_range.bias": 0.07}))
    i = list(b.state_names).index("b_A1-A3")
    assert b.prior.mean[i] == pytest.approx(0.07)  # full_prior's b_ branch
    s_a, s_b = a.model.sensors["uwb_tdoa/A1-A3"], b.model.sensors["uwb_tdoa/A1-A3"]
    np.testing.assert_allclose(s_a.h(a.prior.mean), s_b.h(b.prior.mean), atol=1e-12)


def test_auto_is_off_in_3d_and_true_forces_it(lab_log: Path) -> None:
    from types import SimpleNamespace

    from roboloc.io import read_log
    from roboloc.pipeline import RunConfig
    from roboloc.pipeline.build import tdoa_bias_pairs
    from roboloc.pipeline.noise import ResolvedNoise

    log = read_log(lab_log)
    noise = ResolvedNoise({}, {})

    def ctx(dims: int, **over: object) -> SimpleNamespace:
        cfg = RunConfig.from_dict(overrides={"filter": "ekf", **over})
        return SimpleNamespace(cfg=cfg, log=log, dims=dims, sensors=("uwb_tdoa",), noise=noise)

    assert tdoa_bias_pairs(ctx(2)) == (
        ["A1-A2", "A1-A3", "A1-A4"],
        "auto: no noise file gives the pair biases",
    )
    pairs, why = tdoa_bias_pairs(ctx(3))
    assert pairs == [] and "3-D" in why
    assert tdoa_bias_pairs(ctx(3, **{"bias.uwb_tdoa": True}))[0] == ["A1-A2", "A1-A3", "A1-A4"]
    assert tdoa_bias_pairs(ctx(2, **{"bias.uwb_tdoa": False})) == ([], "config")
    # the PF takes them in 2-D (paper_lab, 10 seeds: 0.043 -> 0.022 m), not in 3-D
    assert tdoa_bias_pairs(ctx(2, filter="pf"))[0] == ["A1-A2", "A1-A3", "A1-A4"]
    pairs, why = tdoa_bias_pairs(ctx(3, filter="pf"))
    assert pairs == [] and "3-D" in why
    assert len(tdoa_bias_pairs(ctx(2, filter="pf", **{"bias.uwb_tdoa": False}))[0]) == 0


def test_error_state_backend_declines_pair_biases_by_name() -> None:
    """The compiled ESKF has no pair-bias states (docs/robust.md "Not done"): it names the
    augmented motion, so run_filter takes the reference ESKF instead of a wrong kernel."""
    from roboloc.filters.backends import eskf as eskf_backend
    from roboloc.filters.eskf import ErrorStateEKF
    from roboloc.models.inertial3d import Inertial3D

    mot = RangeBiasMotion(Inertial3D(error_state=True), 1, 0.05)
    base = Tdoa3D((0.0, 0.0, 2.0), (4.0, 1.0, 0.3), (0.0, 0.0, 0.0), Gaussian1D(0.1), 15, True)
    model = StateSpaceModel(mot, {"uwb_tdoa/A-B": BiasedTdoa(base, 15, 16)}, frozenset({"imu"}))
    prior = Gaussian(np.zeros(16), np.eye(16) * 0.01)
    why = eskf_backend.supports(ErrorStateEKF(), model, prior)
    assert why is not None and "RangeBiasMotion" in why


def test_auto_sigma_follows_the_pair_bias_states(lab_log: Path, tmp_path: Path) -> None:
    """``sensor.uwb_tdoa.sigma = "auto"``: 0.1 m for a pair measured through its bias state
    (the 2-D grid's marginalised pair bias included), 0.3 m for a pair without one (states
    off, the grid without biases) and in the multilateration prior; a given sigma (a number,
    a per-pair override, a noise file's entry) is used everywhere."""
    from roboloc.io import read_log
    from roboloc.pipeline import RunConfig
    from roboloc.pipeline.localize import plan_run

    log = read_log(lab_log)

    def sigmas(**over: object) -> dict[str, float]:
        plan = plan_run(log, RunConfig.from_dict(overrides=over))
        out = {}
        for p in ("A1-A2", "A1-A3", "A1-A4"):
            s = plan.model.sensors[f"uwb_tdoa/{p}"]
            base = s.base if isinstance(s, BiasedTdoa) else s
            out[p] = float(base.noise.sigma)
        assert plan.resolved["tdoa_sigma"] == out  # run.toml says what "auto" chose
        return out

    every = dict.fromkeys(("A1-A2", "A1-A3", "A1-A4"))
    assert sigmas(filter="ekf") == dict.fromkeys(every, 0.1)
    assert sigmas(filter="ukf") == dict.fromkeys(every, 0.1)
    assert sigmas(filter="ekf", **{"bias.uwb_tdoa": False}) == dict.fromkeys(every, 0.3)
    assert sigmas(filter="pf") == dict.fromkeys(every, 0.1)
    assert sigmas(filter="pf", **{"bias.uwb_tdoa": False}) == dict.fromkeys(every, 0.3)
    grid = {"filter": "grid", "sensors": ["uwb_tdoa"], "grid.resolution": 0.5}
    assert sigmas(**grid) == dict.fromkeys(every, 0.1)  # RangeBias: a bias per pair
    assert sigmas(**grid, **{"bias.uwb_range": False}) == dict.fromkeys(every, 0.3)
    # the defaults file's two numbers are what "auto" picks
    assert sigmas(
        filter="ekf",
        **{"sensor.uwb_tdoa.auto_sigma_with_bias_states": 0.05, "bias.uwb_tdoa": True},
    ) == dict.fromkeys(every, 0.05)
    no_states = {"sensor.uwb_tdoa.auto_sigma": 0.4, "bias.uwb_tdoa": False}
    assert sigmas(filter="pf", **no_states) == dict.fromkeys(every, 0.4)
    # a given sigma wins, with and without states
    for f in ("ekf", "pf"):
        assert sigmas(filter=f, **{"sensor.uwb_tdoa.sigma": 0.2}) == dict.fromkeys(every, 0.2)
    one = {"sensor.uwb_tdoa.pairs": {"A1-A3": {"sigma": 0.25}}}
    assert sigmas(filter="ekf", **one) == {"A1-A2": 0.1, "A1-A3": 0.25, "A1-A4": 0.1}
    nf = tmp_path / "noise.toml"
    nf.write_text('[uwb_tdoa]\nfamily = "gaussian"\nsigma = 0.08\nbias = 0.0\n')
    assert sigmas(filter="ekf", noise_file=str(nf)) == dict.fromkeys(every, 0.08)
    nf.write_text('[uwb_tdoa."A1-A4"]\nsigma = 0.07\nbias = 0.0\n')
    with_file = sigmas(filter="ekf", noise_file=str(nf), **{"bias.uwb_tdoa": True})
    assert with_file == {"A1-A2": 0.1, "A1-A3": 0.1, "A1-A4": 0.07}
    # the multilateration prior has no pair-bias states: the white sigma of a pair without one
    from roboloc.pipeline.noise import resolve_noise

    rn = resolve_noise(RunConfig.from_dict(overrides={"filter": "ekf"}), log)
    assert rn.of("uwb_tdoa", "A1-A2").sigma == 0.3
    assert rn.with_bias_state("uwb_tdoa", "A1-A2").sigma == 0.1
    # a noise table replaces sigma: no auto
    st = {"sensor.uwb_tdoa.noise": {"family": "student_t", "scale": 0.15, "nu": 5.0}}
    plan = plan_run(log, RunConfig.from_dict(overrides={"filter": "ekf", **st}))
    assert plan.model.sensors["uwb_tdoa/A1-A2"].base.noise.scale == 0.15


def test_tdoa_sigma_rejects_a_word_other_than_auto() -> None:
    from roboloc.pipeline import RunConfig

    with pytest.raises(ConfigError, match=r"sensor\.uwb_tdoa\.sigma.*\"auto\""):
        RunConfig.from_dict(overrides={"sensor.uwb_tdoa.sigma": "big"})
    with pytest.raises(ConfigError, match=r"sensor\.uwb_tdoa\.sigma.*> 0"):
        RunConfig.from_dict(overrides={"sensor.uwb_tdoa.sigma": -0.1})
