"""The Section V protocols: simulated campaigns with known truth, recovered within their CIs.

Independent answers: the simulated true parameters (coverage over many seeds against binomial
bounds), closed forms (pooled variance, double-integration weights), the simulator's own LOS
flags.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
from scipy import stats

from roboloc.calibrate.protocols import (
    ImuTruth,
    ProcessTruth,
    UwbTruth,
    _double_trapz_weights,
    analyse_imu,
    analyse_process,
    analyse_static_imu,
    analyse_uwb,
    fit_variance_relation,
    grid_points,
    simulate_imu_campaign,
    simulate_process_campaign,
    simulate_static_imu,
    simulate_uwb_campaign,
)
from roboloc.calibrate.stats import describe_errors
from roboloc.errors import ConfigError, DataError
from roboloc.models.imu import Imu
from roboloc.sim.world import Obstacle, World


def _binom_ok(hits: int, n: int, p: float = 0.95, tail: float = 1e-3) -> bool:
    """hits within the two-sided (1 - tail) binomial range of n trials at rate p."""
    lo = stats.binom.ppf(tail / 2, n, p)
    hi = stats.binom.isf(tail / 2, n, p)
    return bool(lo <= hits <= hi)


TRUTH = ProcessTruth(
    bias_x_per_m=0.01,
    var0_x=1e-5,
    var_x_per_m=2e-4,
    var_x_per_m_speed=2e-4,
    var0_y=4e-6,
    var_y_per_m=1e-4,
)
DIST = (1.0, 2.0, 3.0)


@functools.cache
def _process_seed(seed: int) -> dict[str, tuple[int, int]]:
    """CI hits and trials of one simulated process campaign (cached: the nominal-rate test's
    seeds are the first ones of the many-seeds test, which then reuses them)."""
    hits: dict[str, list[int]] = {"bias": [0, 0], "sigma": [0, 0], "coef": [0, 0]}
    tab = simulate_process_campaign(repetitions=20, distances=DIST, truth=TRUTH, seed=10_000 + seed)
    cal = analyse_process(tab, n_boot=100, seed=seed, families=False)
    g = cal.groups[cal.groups["axis"] == "x"]
    for _, r in g.iterrows():
        b = TRUTH.bias_x_per_m * r["distance"]
        s = math.sqrt(float(TRUTH.var_x(r["speed"], r["distance"])))
        hits["bias"][0] += int(r["mean_low"] <= b <= r["mean_high"])
        hits["bias"][1] += 1
        hits["sigma"][0] += int(r["std_low"] <= s <= r["std_high"])
        hits["sigma"][1] += 1
    full = cal.relations["x"]["distance_and_speed_distance"]
    true = {
        "1": TRUTH.var0_x + TRUTH.reference_sigma**2,
        "d": TRUTH.var_x_per_m,
        "v*d": TRUTH.var_x_per_m_speed,
    }
    for t, v in true.items():
        hits["coef"][0] += int(full.ci[t].contains(v))
        hits["coef"][1] += 1
    return {k: (v[0], v[1]) for k, v in hits.items()}


def _process_coverage(n_seeds: int) -> dict[str, tuple[int, int]]:
    per_seed = [_process_seed(seed) for seed in range(n_seeds)]
    return {
        k: (sum(d[k][0] for d in per_seed), sum(d[k][1] for d in per_seed))
        for k in ("bias", "sigma", "coef")
    }


@pytest.mark.xdist_group("protocols_process_seeds")
def test_process_cis_cover_truth_at_nominal_rate() -> None:
    cov = _process_coverage(60)
    for key in ("bias", "sigma"):
        h, n = cov[key]
        assert _binom_ok(h, n), (key, h / n)
    # Wald intervals of the variance relation (12 groups) are asymptotic: allow 90 %
    h, n = cov["coef"]
    assert _binom_ok(h, n, p=0.93), h / n


@pytest.mark.exhaustive
@pytest.mark.xdist_group("protocols_process_seeds")
def test_process_cis_cover_truth_many_seeds() -> None:
    cov = _process_coverage(300)
    for key in ("bias", "sigma"):
        h, n = cov[key]
        assert _binom_ok(h, n), (key, h / n)
    h, n = cov["coef"]
    assert _binom_ok(h, n, p=0.93), h / n


def test_relation_recovers_coefficients_and_selects_distance() -> None:
    truth = ProcessTruth(var_x_per_m_speed=0.0, var_x_per_m=4e-4, bias_x_per_m=0.02)
    tab = simulate_process_campaign(
        speeds=(0.5, 0.7, 0.9, 1.1), repetitions=60, distances=(0.5, 1.5, 3.0), truth=truth, seed=3
    )
    cal = analyse_process(tab, n_boot=100, families=False)
    rel = cal.relations["x"]
    assert rel["distance"].ci["d"].contains(truth.var_x_per_m)
    assert rel["distance"].ci["1"].contains(truth.var0_x + truth.reference_sigma**2)
    # distance dependence is decisive against a constant variance
    assert rel["constant"].aic - rel["distance"].aic > 10
    assert cal.selected["x"] in ("distance", "distance_and_speed_distance")
    # the speed-distance term of the full model is consistent with 0
    assert rel["distance_and_speed_distance"].ci["v*d"].contains(0.0)
    # along-track bias per metre
    lo, hi = cal.bias_relation["x"]["slope_ci"]
    assert lo <= truth.bias_x_per_m <= hi
    # Q conversion: Var_x at (v_ref, dt_ref) from the relation minus the reference variance
    d_ref = cal.v_ref * cal.dt_ref
    expect = rel[cal.selected["x"]].variance(cal.v_ref, d_ref) - truth.reference_sigma**2
    assert cal.q["var_x"] == pytest.approx(float(expect))
    assert cal.q["unicycle_sigma_v"] == pytest.approx(math.sqrt(cal.q["var_x"] / cal.dt_ref))
    assert cal.q["cv_accel_psd"] == pytest.approx(3 * cal.q["var_x"] / cal.dt_ref**3)


def test_constant_relation_is_pooled_variance() -> None:
    rng = np.random.default_rng(0)
    s2 = rng.uniform(1e-4, 2e-4, 6)
    k = np.array([19, 19, 29, 9, 19, 39], dtype=float)
    rel = fit_variance_relation(s2, k, np.linspace(0.5, 1.1, 6), np.ones(6), models=["constant"])
    assert rel["constant"].coef["1"] == pytest.approx(float(np.sum(k * s2) / np.sum(k)), rel=1e-9)
    # Fisher standard error of a pooled chi-square variance: sigma^2 sqrt(2 / sum k)
    c = rel["constant"].coef["1"]
    assert rel["constant"].stderr["1"] == pytest.approx(c * math.sqrt(2 / k.sum()), rel=1e-6)
    with pytest.raises(ConfigError, match="models"):
        fit_variance_relation(s2, k, np.ones(6), np.ones(6), models=["cubic"])


def test_process_campaign_format_and_paper_defaults() -> None:
    tab = simulate_process_campaign(seed=1)
    assert sorted(tab["speed"].unique()) == [0.5, 0.7, 0.9, 1.1]
    assert tab.groupby(["speed", "axis"]).size().unique().tolist() == [20]
    assert set(tab.columns) >= {"speed", "repetition", "axis", "reference", "measured"}
    cal = analyse_process(tab, n_boot=100, families=False)
    # one duration: distance ~ speed, the relation still fits; Q values are finite and positive
    assert all(v > 0 for k, v in cal.q.items())
    with pytest.raises(DataError, match="at least 8"):
        analyse_process(tab[tab["repetition"] < 5], n_boot=100)


def test_double_integration_weights_closed_form() -> None:
    rate, T = 100.0, 1.5
    k = round(T * rate) + 1
    w = _double_trapz_weights(k, 1 / rate)
    # a constant acceleration a integrates to a T^2 / 2 (exact for the trapezoid rule)
    assert w.sum() == pytest.approx(T**2 / 2, rel=1e-9)
    # white noise of variance s^2 per sample: Var = s^2 sum w^2 ~ s^2 dt T^3 / 3
    assert (w**2).sum() == pytest.approx((1 / rate) * T**3 / 3, rel=0.02)


def _imu_coverage(n_seeds: int) -> dict[str, tuple[int, int]]:
    tr = ImuTruth()
    hits = {"accel_bias": [0, 0], "gyro_bias": [0, 0], "accel_sigma": [0, 0]}
    for seed in range(n_seeds):
        tab = simulate_imu_campaign(4, truth=tr, seed=20_000 + seed)
        cal = analyse_imu(tab, n_boot=100, seed=seed, families=False)
        for i in range(2):
            lo, hi = cal.accel_bias_ci[i]
            hits["accel_bias"][0] += int(lo <= tr.imu.accel_bias[i] <= hi)
            hits["accel_bias"][1] += 1
        lo, hi = cal.gyro_bias_ci
        hits["gyro_bias"][0] += int(lo <= tr.imu.gyro_bias[2] <= hi)
        hits["gyro_bias"][1] += 1
        lo, hi = cal.accel_sigma_ci
        hits["accel_sigma"][0] += int(lo <= tr.imu.accel_sigma <= hi)
        hits["accel_sigma"][1] += 1
    return {k: (v[0], v[1]) for k, v in hits.items()}


def test_imu_cis_cover_truth_at_nominal_rate() -> None:
    for key, (h, n) in _imu_coverage(150).items():
        assert _binom_ok(h, n), (key, h / n)


def test_imu_parameters_and_allan() -> None:
    tr = ImuTruth()
    tab = simulate_imu_campaign(20, truth=tr, seed=5)
    assert set(tab["sensor"]) == {"accel", "gyro"}
    assert tab["ray"].nunique() == 8
    static = simulate_static_imu(300.0, imu=tr.imu, seed=6)
    cal = analyse_imu(tab, static=static, n_boot=100)
    lo, hi = cal.gyro_scale_error_ci
    assert lo <= tr.imu.gyro_scale[2] - 1.0 <= hi
    imu = cal.imu()
    assert isinstance(imu, Imu)
    assert imu.accel_bias[:2] == pytest.approx(cal.accel_bias)
    ip = cal.inertial_planar()
    assert ip.accel_sigma == pytest.approx(cal.accel_sigma)
    # Allan: white-noise density N = sigma / sqrt(rate) within its interval, per axis
    for col, sigma in (("gz", tr.imu.gyro_sigma), ("ax", tr.imu.accel_sigma)):
        p = cal.allan[col]
        assert p.random_walk_ci.contains(sigma / math.sqrt(tr.imu.rate_hz)), col
        assert p.sigma_per_sample == pytest.approx(sigma, rel=0.05)
        assert col in cal.allan_curves
    # the protocol and the static record agree on the gyro white noise within a factor 2
    assert 0.5 < cal.allan["gz"].sigma_per_sample / cal.gyro_sigma < 2.0


def test_static_imu_validation() -> None:
    rec = simulate_static_imu(10.0, seed=1)
    with pytest.raises(DataError, match="t must increase"):
        analyse_static_imu(rec.iloc[::-1].reset_index(drop=True))
    with pytest.raises(DataError, match="no IMU column"):
        analyse_static_imu(rec[["t"]])


@functools.cache
def _uwb_seed(seed: int) -> tuple[int, int, int]:
    """Per-anchor CI hits, anchors and residual-mean hit of one UWB campaign (cached, as
    :func:`_process_seed`)."""
    tr = UwbTruth()
    tab = simulate_uwb_campaign(3, 3, 30, truth=tr, seed=30_000 + seed)
    cal = analyse_uwb(tab, nlos_method="none", n_boot=100, seed=seed, families=False)
    hit = tot = 0
    for a, s in cal.per_anchor.items():
        hit += int(s.mean_ci_t.contains(tr.anchor_bias[a]))
        tot += 1
    return hit, tot, int(cal.residual.mean_ci_t.contains(0.0))


def _uwb_coverage(n_seeds: int) -> tuple[int, int, int, int]:
    per_seed = [_uwb_seed(seed) for seed in range(n_seeds)]
    hit = sum(h for h, _, _ in per_seed)
    tot = sum(n for _, n, _ in per_seed)
    return hit, tot, sum(z for _, _, z in per_seed), n_seeds


@pytest.mark.xdist_group("protocols_uwb_seeds")
def test_uwb_anchor_bias_cis_cover_truth() -> None:
    hit, tot, _, _ = _uwb_coverage(80)
    assert _binom_ok(hit, tot), hit / tot


@pytest.mark.exhaustive
@pytest.mark.xdist_group("protocols_uwb_seeds")
def test_uwb_anchor_bias_cis_cover_truth_many_seeds() -> None:
    hit, tot, _, _ = _uwb_coverage(500)
    assert _binom_ok(hit, tot), hit / tot


def test_uwb_paper_grid_bias_removed() -> None:
    tab = simulate_uwb_campaign(seed=7)
    assert tab["point_id"].nunique() == 25
    assert tab.groupby(["point_id", "anchor_id"]).size().unique().tolist() == [100]
    pts = grid_points()
    assert pts[:, 0].max() < 8.692 and pts[:, 1].max() < 5.866
    cal = analyse_uwb(tab, n_boot=100)
    # the paper: normal but not centred at zero -> the pooled error is biased
    assert cal.pooled.biased
    for a, s in cal.per_anchor.items():
        assert s.biased, a  # every anchor has a non-zero bias
    # after removal the residual mean is ~0 within its CI, sigma close to the truth
    assert cal.residual.mean_ci_t.contains(0.0)
    assert cal.residual.std_ci_chi2.contains(0.05)
    assert set(cal.spatial.columns) >= {"x", "y", "bias", "spread", "bias_corrected"}
    assert len(cal.spatial) == 25
    # the spatial map's per-point bias is the mean of that point's errors (independent)
    e = tab["measured"] - tab["reference"]
    m0 = float(e[tab["point_id"] == 0].mean())
    assert float(cal.spatial.loc[cal.spatial["point_id"] == 0, "bias"].iloc[0]) == pytest.approx(m0)
    nm = cal.noise_model()
    assert nm.noise_for("uwb_range.A2").mean == pytest.approx(cal.per_anchor["A2"].mean)
    # on the calibration data the residual mean is 0 by construction; on a FRESH campaign the
    # errors minus the calibrated per-anchor biases are centred too (and raw errors are not)
    fresh = simulate_uwb_campaign(seed=8)
    ef = (fresh["measured"] - fresh["reference"]).to_numpy()
    corr = ef - fresh["anchor_id"].map({a: s.mean for a, s in cal.per_anchor.items()}).to_numpy()
    assert describe_errors(corr, rng=0, n_boot=100).mean_ci_t.contains(0.0)
    assert describe_errors(ef, rng=0, n_boot=100).biased


def test_uwb_nlos_obstacle_flags_match_geometry() -> None:
    world = World.paper_lab().with_items(
        obstacles=[Obstacle.box([3.0, 1.0, 0.0], [3.6, 4.8, 2.5], nlos_bias=0.3, material="metal")]
    )
    tr = UwbTruth(world=world)
    tab = simulate_uwb_campaign(5, 5, 60, truth=tr, seed=8)
    assert (~tab["los"]).mean() > 0.05
    cal = analyse_uwb(tab, n_boot=100, families=False)
    flagged = cal.per_point_anchor.set_index(["point_id", "anchor_id"])["flagged"]
    los = tab.groupby(["point_id", "anchor_id"])["los"].first()
    n_per = 60
    frac = flagged / n_per
    # blocked links are flagged (most samples), LOS links are not
    assert (frac[~los] > 0.8).mean() > 0.9
    assert (frac[los] < 0.1).mean() > 0.9
    for a, s in cal.per_anchor.items():
        assert abs(s.mean - tr.anchor_bias[a]) < 0.01, a
