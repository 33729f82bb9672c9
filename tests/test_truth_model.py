"""The log's true generative model (truth_model.json) and the bound computed from it.

Independent answers: the scenario's own noise objects, chi-square / normal bounds on the
simulated errors, the closed-form Fisher information of a Gaussian (mixture with equal
components), the estimator's own PCRLB (which does move with R) as the contrast.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy import stats

from roboloc.errors import DataError
from roboloc.eval.bounds import pcrlb_for_run, pcrlb_position_rmse
from roboloc.eval.metrics import evaluate
from roboloc.eval.truth import (
    LABEL_GIVEN,
    LABEL_TRUE,
    Q_BIAS,
    Q_BIAS_STATES,
    Q_FISHER,
    Q_MOTION,
    Q_MOTION_IMU,
    Q_MOTION_IMU_BIAS,
    Q_NLOS,
    Q_NLOS_FISHER,
    REASON_NO_TRUTH,
    bound_model_for,
    fisher_equivalent,
    fisher_information,
    fisher_of_sum,
    pcrlb_for_estimate,
    read_truth,
    true_bound,
    true_model,
)
from roboloc.io import read_log
from roboloc.io.modelspec import model_from_dict, model_to_dict
from roboloc.models.noise import Gaussian1D, GaussianMixture2, Nlos, StudentT
from roboloc.pipeline import RunConfig, localize
from roboloc.sim import TRUTH_FILE, load_scenario, parse_scenario, simulate_to_dir

LAB = """
name = "lab_short"
dims = 2
tag_height = 0.3
duration = 20.0
[world]
preset = "paper_lab"
anchor_height = 2.0
[[world.obstacles]]
kind = "box"
name = "cabinet"
min = [7.6, 2.3, 0.0]
max = [8.0, 3.6, 2.2]
nlos_bias = 0.25
[trajectory]
kind = "polar_pattern"
speed = 1.0
rate_hz = 100.0
outer_radius = 0.5
n_rays = 8
accel = 4.0
dwell = 0.5
[sensors.uwb_range]
rate_hz = 10.0
dropout = 0.02
noise = { family = "gaussian", sigma = 0.1, bias = 0.05 }
nlos = { family = "nlos", bias_mean = 0.3 }
[sensors.imu]
rate_hz = 100.0
accel_sigma = 0.05
gyro_sigma = 0.005
accel_bias = [0.02, -0.01, 0.0]
gyro_bias = [0.0, 0.0, 0.001]
"""


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory):
    d = tmp_path_factory.mktemp("truth")
    (d / "lab.toml").write_text(LAB, encoding="utf-8")
    out = simulate_to_dir(d / "lab.toml", d / "log", seed=3)
    return d / "lab.toml", out


def test_file_written_and_round_trips(lab) -> None:
    _, out = lab
    p = out / TRUTH_FILE
    assert p.is_file()
    d = read_truth(out)
    assert d is not None and d["seed"] == 3 and d["dims"] == 2
    stored = true_model(out)
    assert stored is not None
    again = model_from_dict(
        json.loads(json.dumps(model_to_dict(stored.model, stored.prior, t0=stored.t0)))
    )
    assert again.model.sensors.keys() == stored.model.sensors.keys()
    for k, s in stored.model.sensors.items():
        assert again.model.sensors[k] == s
    assert again.model.motion == stored.model.motion
    np.testing.assert_array_equal(again.prior.cov, stored.prior.cov)
    # the log itself still reads (the JSON file is not a table)
    lg = read_log(out)
    assert len(lg.tables["uwb_range"]) > 0 and lg.meta["truth_model"] == TRUTH_FILE
    with pytest.raises(DataError, match="pass the log folder"):
        true_model(lg)
    bad = dict(d, format="roboloc.truth/0")
    with pytest.raises(DataError, match="format"):
        true_model(bad)


def test_stored_noise_equals_scenario(lab) -> None:
    path, out = lab
    sc = load_scenario(path)
    spec = sc.sensors["uwb_range"]
    stored = true_model(out)
    assert stored is not None
    names = sorted(k for k in stored.model.sensors if k.startswith("uwb_range/"))
    assert names == [f"uwb_range/{a}" for a in sorted(spec.options["anchors"])]
    for nm in names:
        assert stored.model.sensors[nm].noise == spec.noise["noise"]
        a = sc.world.anchor(nm.split("/")[1]).position
        np.testing.assert_array_equal(stored.model.sensors[nm].anchor, a)
    d = read_truth(out)
    assert d is not None
    entry = d["sensors"]["uwb_range"]
    assert entry["nlos"] == spec.nlos.to_dict()
    assert entry["dropout"] == spec.dropout
    assert entry["per_anchor"]["A2"]["nlos_epochs"] > 0  # the cabinet blocks A2


def _range_errors(out, anchor: str) -> tuple[np.ndarray, np.ndarray]:
    lg = read_log(out)
    r = lg.tables["uwb_range"]
    r = r[r["anchor_id"] == anchor]
    clean = lg.tables["truth_clean"]
    t = r["t"].to_numpy()
    k = np.searchsorted(clean["t"].to_numpy(), t - 1e-9)
    p = clean[["x", "y", "z"]].to_numpy()[k]
    a = lg.anchors.set_index("anchor_id").loc[anchor, ["x", "y", "z"]].to_numpy(float)
    return t, r["range_m"].to_numpy() - np.linalg.norm(p - a, axis=1)


def _blocked(d: dict, anchor: str, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    iv = d["sensors"]["uwb_range"]["per_anchor"][anchor]["nlos_intervals_s"]
    m = np.zeros(t.size, dtype=bool)
    extra = np.zeros(t.size)
    for t0, t1, b in iv:
        s = (t >= t0 - 1e-9) & (t <= t1 + 1e-9)
        m |= s
        extra[s] = b
    return m, extra


def test_simulated_errors_match_true_noise(lab) -> None:
    _, out = lab
    d = read_truth(out)
    stored = true_model(out)
    assert d is not None and stored is not None
    los: list[np.ndarray] = []
    nlos: list[np.ndarray] = []
    for a in ("A1", "A2", "A3", "A4"):
        t, e = _range_errors(out, a)
        m, extra = _blocked(d, a, t)
        los.append(e[~m])
        nlos.append(e[m] - extra[m])
    fam = stored.model.sensors["uwb_range/A1"].noise
    e = np.concatenate(los)
    n = e.size
    assert n > 300
    s2 = np.var(e, ddof=1)
    lo, hi = stats.chi2.ppf([0.0005, 0.9995], n - 1) / (n - 1)
    assert lo * fam.var <= s2 <= hi * fam.var
    assert abs(e.mean() - fam.mean) <= 3.5 * math.sqrt(fam.var / n)
    # NLOS epochs: noise + Gamma(mean 0.3, sd 0.3) on top of the obstacle's 0.25 m
    g = np.concatenate(nlos)
    nl = d["sensors"]["uwb_range"]["nlos"]
    mean = fam.mean + nl["bias_mean"]
    var = fam.var + nl["bias_sigma"] ** 2
    assert g.size > 100
    assert abs(g.mean() - mean) <= 3.5 * math.sqrt(var / g.size)


def _est(out, sigma: float):
    cfg = RunConfig.from_dict(
        {
            "filter": "ekf",
            "sensors": ["uwb_range"],
            "sensor": {"uwb_range": {"sigma": sigma, "gate_prob": 1.0}},
            "prior": {"velocity_sigma": 0.5},
            # the estimator's plain 4-state model (no online bias states), so that its own
            # bound is the classic one that moves with R
            "bias": {"uwb_range": False},
        }
    )
    return localize(out, cfg)


def test_true_bound_does_not_move_with_the_filters_R(lab) -> None:
    _, out = lab
    e1, e2 = _est(out, 0.1), _est(out, 1.0)
    # contrast: the estimator's own model gives a bound that moves with R (the old behaviour)
    lg = read_log(out)
    own = []
    for est in (e1, e2):
        st = model_from_dict(est.model)
        clean = lg.tables["truth_clean"]
        tt = clean["t"].to_numpy()
        X = np.column_stack(
            [
                clean[nm].to_numpy() if nm in ("x", "y") else np.interp(tt, est.t, est.mean[:, j])
                for j, nm in enumerate(est.state_names)
            ]
        )
        B = pcrlb_for_run(
            st.model, est.stream, tt, X, st.prior.cov, t0=st.t0, u0=st.u0, backend="reference"
        )
        own.append(pcrlb_position_rmse(B))
    assert own[1] > 3.0 * own[0]
    got = []
    for est in (e1, e2):
        B, label = pcrlb_for_estimate(
            out, est.stream, est.t, len(est.state_names), est.position_columns
        )
        assert B is not None
        assert label.startswith(LABEL_TRUE)
        got.append(B)
    np.testing.assert_array_equal(got[0], got[1])
    ev = evaluate(
        e1.result,
        lg.truth["t"].to_numpy(),
        lg.truth[["x", "y"]].to_numpy(),
        pos_idx=np.asarray(e1.position_columns),
        pcrlb=got[0],
    )
    b_states = ev.metrics["pcrlb_rmse_m"]
    Bk, label_k = pcrlb_for_estimate(
        out, e1.stream, e1.t, len(e1.state_names), e1.position_columns, bias="known"
    )
    assert Bk is not None and Q_BIAS in label_k and Q_BIAS_STATES not in label_k
    evk = evaluate(
        e1.result,
        lg.truth["t"].to_numpy(),
        lg.truth[["x", "y"]].to_numpy(),
        pos_idx=np.asarray(e1.position_columns),
        pcrlb=Bk,
    )
    b = evk.metrics["pcrlb_rmse_m"]
    assert np.isfinite(b) and 0.0 < b < 0.1  # known biases: below the true range sigma
    # unknown biases (one state per anchor) can only lose information: a larger bound at
    # every epoch; here 4 anchors' constant biases (A2 NLOS throughout, +0.6 m) are nearly
    # inseparable from the position on a 0.5 m pattern, so it is several times larger
    p = np.asarray(e1.position_columns)
    tr_s = np.trace(got[0][:, p][:, :, p], axis1=1, axis2=2)
    tr_k = np.trace(Bk[:, p][:, :, p], axis1=1, axis2=2)
    assert np.all(tr_s >= tr_k * (1.0 - 1e-9))
    assert b_states > 2.0 * b


def test_true_bound_equals_bound_of_true_model_directly(lab) -> None:
    """The bound is the PCRLB of the stored true sensors (Gaussian: no substitution)."""
    _, out = lab
    est = _est(out, 0.3)
    tb = true_bound(out, est.stream, nlos="los", bias="known")
    assert not isinstance(tb, str)
    stored = true_model(out)
    assert stored is not None
    lg = read_log(out)
    clean = lg.tables["truth_clean"]
    tt = clean["t"].to_numpy()
    p = clean[["x", "y"]].to_numpy()
    X = np.hstack([p, np.gradient(p, tt, axis=0)])
    sens = {k: v for k, v in stored.model.sensors.items() if k.startswith("uwb_range/")}
    from roboloc.core.model import StateSpaceModel

    m = StateSpaceModel(stored.model.motion, sens)
    B = pcrlb_for_run(m, est.stream, tt, X, stored.prior.cov, t0=stored.t0, backend="reference")
    np.testing.assert_allclose(tb.bound, B, rtol=1e-9, atol=1e-15)
    assert Q_BIAS in tb.label and Q_NLOS in tb.label and Q_MOTION in tb.label
    # the exact NLOS treatment: less information on the blocked A2 epochs, never more
    ex = true_bound(out, est.stream, bias="known")
    assert not isinstance(ex, str) and Q_NLOS_FISHER in ex.label and Q_NLOS not in ex.label
    np.testing.assert_array_equal(ex.t, tb.t)
    tr_los = np.trace(tb.bound[:, :2, :2], axis1=1, axis2=2)
    tr_ex = np.trace(ex.bound[:, :2, :2], axis1=1, axis2=2)
    assert np.all(tr_ex >= tr_los * (1 - 1e-12))
    assert np.mean(tr_ex) > 1.05 * np.mean(tr_los)
    # at the epochs the bound is read off; between them it is predicted and only grows
    np.testing.assert_array_equal(ex.position_at(ex.t), ex.bound[:, :2, :2])
    mid = 0.5 * (ex.t[:-1] + ex.t[1:])
    tr_mid = np.trace(ex.position_at(mid), axis1=1, axis2=2)
    assert np.all(tr_mid >= tr_ex[:-1])


def test_imu_run_gets_the_imu_driven_bound(lab) -> None:
    """A run that uses the IMU: the bound's motion is the planar inertial model driven by the
    log's IMU readings with the true IMU noise; it covers every result row and, with 100 Hz
    inertial information added, lies below the UWB-only bound on average."""
    _, out = lab
    cfg = RunConfig.from_dict({"filter": "ekf", "sensors": ["imu", "uwb_range"]})
    est = localize(out, cfg)
    B, label = pcrlb_for_estimate(
        out, est.stream, est.t, len(est.state_names), est.position_columns
    )
    assert B is not None and Q_MOTION_IMU_BIAS in label and Q_MOTION not in label
    assert "without imu" not in label
    # the IMU biases unknown (default) vs known: never less error allowed
    Bk, label_k = pcrlb_for_estimate(
        out, est.stream, est.t, len(est.state_names), est.position_columns, bias="known"
    )
    assert Bk is not None and Q_MOTION_IMU in label_k
    pp = np.asarray(est.position_columns)
    tr_s = np.trace(B[:, pp][:, :, pp], axis1=1, axis2=2)
    tr_k = np.trace(Bk[:, pp][:, :, pp], axis1=1, axis2=2)
    assert np.all(tr_s >= tr_k * (1.0 - 1e-9)) and np.mean(tr_s) > np.mean(tr_k)
    pos = list(est.position_columns)
    P = B[:, pos][:, :, pos]
    assert np.all(np.isfinite(P))
    tb = true_bound(out, est.stream)
    assert not isinstance(tb, str)
    assert np.isin(est.t, tb.t).all()
    uwb = true_bound(out, est.stream, sensors_used=["uwb_range"])
    assert not isinstance(uwb, str) and Q_MOTION in uwb.label
    assert pcrlb_position_rmse(P) < pcrlb_position_rmse(uwb.bound[:, :2, :2])


def test_fisher_of_gaussian_plus_exponential_delay() -> None:
    """Noise N(0, s^2) + an exponential NLOS delay: the exponentially modified Gaussian of
    scipy, its score by finite differences of scipy's logpdf, integrated independently."""
    s, mean = 0.1, 0.3
    got = fisher_of_sum([(1.0, Gaussian1D(s)), (1.0, Nlos(mean))])
    dist = stats.exponnorm(K=mean / s, loc=0.0, scale=s)
    e = np.linspace(-1.5, 6.0, 300001)
    h = 1e-6
    score = (dist.logpdf(e + h) - dist.logpdf(e - h)) / (2 * h)
    ref = np.trapezoid(score**2 * dist.pdf(e), e)
    assert got == pytest.approx(ref, rel=1e-4)
    # Stam: 1/J(X+Y) >= 1/J(X) + 1/J(Y); with J(Gamma k=100) finite
    j = fisher_of_sum([(1.0, Gaussian1D(s)), (1.0, Nlos(1.0, 0.1))])
    assert j <= 1.0 / (s**2 + 1.0 / fisher_information(Nlos(1.0, 0.1)))
    # Gaussian + Gaussian is Gaussian with the summed variance; the sign does not matter
    assert fisher_of_sum([(1.0, Gaussian1D(s)), (-1.0, Gaussian1D(0.2, 1.0))]) == pytest.approx(
        1.0 / (s**2 + 0.04), rel=1e-7
    )


def test_labels_and_fisher() -> None:
    assert fisher_information(Gaussian1D(0.2)) == pytest.approx(25.0)
    # equal components: the mixture is that Gaussian
    assert fisher_information(GaussianMixture2(0.2, 0.2, 0.3)) == pytest.approx(25.0, rel=1e-6)
    # Student-t closed form vs quadrature of the score
    t = StudentT(scale=0.1, nu=4.0)
    e = np.linspace(-40, 40, 400001)
    r = e / t.scale
    score = -(t.nu + 1) * r / (t.scale * (t.nu + r**2))
    quad = np.trapezoid(score**2 * np.exp(t.logpdf(e)), e)
    assert fisher_information(t) == pytest.approx(quad, rel=1e-6)
    assert fisher_equivalent(t).sigma == pytest.approx(1 / math.sqrt(quad), rel=1e-6)
    sc = parse_scenario(
        {
            "name": "t",
            "world": {"preset": "paper_lab"},
            "trajectory": {"kind": "polar_pattern", "speed": 1.0, "rate_hz": 100.0},
            "duration": 5.0,
            "sensors": {"uwb_range": {"noise": {"family": "student_t", "scale": 0.1, "nu": 4}}},
        }
    )
    from roboloc.sim import simulate_with_truth

    _, truth = simulate_with_truth(sc, 0)
    m, label = bound_model_for(truth, ["uwb_range"])
    assert m is not None and Q_FISHER in label and Q_BIAS not in label
    assert m.sensors["uwb_range/A1"].noise.sigma == pytest.approx(fisher_equivalent(t).sigma)


def test_recorded_log_without_truth(tmp_path, lab) -> None:
    _, out = lab
    import shutil

    rec = tmp_path / "rec"
    shutil.copytree(out, rec)
    (rec / TRUTH_FILE).unlink()
    assert true_model(rec) is None
    m, reason = bound_model_for(rec, ["uwb_range"])
    assert m is None and reason == REASON_NO_TRUTH
    est = _est(rec, 0.1)
    B, why = pcrlb_for_estimate(rec, est.stream, est.t, 4, (0, 1))
    assert B is None and why == REASON_NO_TRUTH
    given = model_from_dict(est.model)
    m, label = bound_model_for(rec, ["uwb_range"], noise_model=given)
    assert m is not None and label == LABEL_GIVEN


def test_truth_states_heading_and_bias_process(lab) -> None:
    """The polar pattern's start heading is stated by the scenario: known to placement accuracy
    (not uniform); the bias process per anchor is the true bias path's summary, computed here
    independently from the world's own line-of-sight test."""
    from roboloc.sim.scenario import load_scenario as _load

    path, out = lab
    d = read_truth(out)
    assert d is not None
    hd = d["prior"]["heading"]
    assert hd["sd"] == pytest.approx(0.01) and "stated by the scenario" in hd["basis"]
    lg = read_log(out)
    assert hd["mean"] == pytest.approx(float(lg.tables["truth_clean"]["yaw"].iloc[0]))
    bp = d["bias_process"]["uwb_range"]
    sc = _load(path)
    clean = lg.tables["truth_clean"]
    tag = clean[["x", "y", "z"]].to_numpy()[::10]  # the 10 Hz UWB epochs of the 100 Hz path
    for a, e in bp.items():
        anchor = sc.world.anchor(a)
        blocked = ~sc.world.line_of_sight(tag, anchor)
        b = 0.05 + np.where(blocked, sc.world.nlos_bias(tag, anchor) + 0.3, 0.0)
        assert e["mean_bias_m"] == pytest.approx(float(np.mean(b)), abs=1e-9)
        assert e["start_bias_m"] == pytest.approx(float(b[0]), abs=1e-9)
        q = float(np.mean(np.diff(b) ** 2 / 0.1))
        assert e["walk_rate_m2_s"] == pytest.approx(q, rel=1e-6, abs=1e-12)
    assert bp["A2"]["mean_bias_m"] > 0.5  # the cabinet blocks A2 on this pattern
