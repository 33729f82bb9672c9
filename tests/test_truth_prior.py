"""The true-model bound shares the prior the run gave the filter, and a well-specified 3-D
inertial EKF does not beat it.

Independent answers: brute force over prior weights / random gains of the fixed-truth
mean-square error of a linear-Gaussian problem (the rank-one prior of ``_fixed_prior``),
the pipeline's own heading threshold, and a one-sided t-test of RMSE / PCRLB over seeds
(with the constant-velocity bound the 3-D runs had before, which the same EKF beats, as the
contrast that shows the test can fail).
"""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest
from scipy import stats

from roboloc.errors import ConfigError
from roboloc.eval.truth import (
    HEADING_GIVEN_BELOW,
    Q_FIXED_PRIOR,
    Q_MOTION_IMU3D,
    GivenPrior,
    _fixed_prior,
    given_prior,
    pcrlb_for_estimate,
    true_bound,
)
from roboloc.pipeline import RunConfig, localize
from roboloc.pipeline.prior import HEADING_UNKNOWN
from roboloc.sim import parse_scenario, simulate_to_dir

# A short 3-D polar pattern in the two-heights lab: no obstacle, unbiased Gaussian ranges at
# 2 Hz (sparse, so that the motion model matters), an IMU without biases; the EKF below is
# given exactly these settings (well specified).
LAB3D = """
name = "lab3d_short"
dims = 3
tag_height = 0.3
duration = 12.0
[world]
name = "lab3d"
[[world.rooms]]
name = "lab"
min = [0.0, 0.0]
max = [8.692, 5.866]
height = 3.0
[[world.anchors]]
id = "A1"
position = [4.346, 0.0, 2.5]
[[world.anchors]]
id = "A2"
position = [8.692, 2.933, 0.5]
[[world.anchors]]
id = "A3"
position = [4.346, 5.866, 2.5]
[[world.anchors]]
id = "A4"
position = [0.0, 2.933, 0.5]
[trajectory]
kind = "polar_pattern"
speed = 1.0
rate_hz = 100.0
outer_radius = 1.0
n_rays = 8
accel = 4.0
dwell = 0.5
[sensors.uwb_range]
rate_hz = 2.0
noise = { family = "gaussian", sigma = 0.1 }
[sensors.imu]
rate_hz = 100.0
accel_sigma = 0.05
gyro_sigma = 0.005
"""

_CFG = {
    "filter": "ekf",
    "sensors": ["imu", "uwb_range"],
    "dims": 3,
    "sensor": {"uwb_range": {"sigma": 0.1, "robust": "none", "gate_prob": 1.0}},
    "bias": {"uwb_range": False, "imu": False},
    "motion": {"accel_sigma": 0.05, "gyro_sigma": 0.005},
    # the experimenter's dock: the start heading to 0.3 rad (the campaign's 3-D override)
    "prior": {"heading": 0.0, "heading_sigma": 0.3},
}

N_SEEDS = 8


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    sc = parse_scenario(tomllib.loads(LAB3D))
    out = []
    for seed in range(N_SEEDS):
        d = tmp_path_factory.mktemp(f"lab3d_{seed}") / "log"
        simulate_to_dir(sc, d, 1000 + seed, fmt="parquet")
        est = localize(d, RunConfig.from_dict(_CFG))
        out.append((d, est))
    return out


def _ratio(d, est, *, sensors=None, given=None) -> float:
    from roboloc.io import read_log

    pos = list(est.position_columns)
    if sensors is None and given is None:
        B, label = pcrlb_for_estimate(
            d,
            est.stream,
            est.t,
            len(est.state_names),
            pos,
            given=given_prior(est.config, est.resolved, est.state_names),
        )
        assert B is not None, label
        bound = np.trace(B[:, pos][:, :, pos], axis1=1, axis2=2)
    else:
        tb = true_bound(d, est.stream, sensors_used=sensors, given=given)
        assert not isinstance(tb, str), tb
        bound = np.trace(tb.position_at(est.t), axis1=1, axis2=2)
    tr = read_log(d).truth
    tt = tr["t"].to_numpy()
    truth = np.column_stack([np.interp(est.t, tt, tr[c].to_numpy()) for c in ("x", "y", "z")])
    err2 = np.sum((est.mean[:, pos] - truth) ** 2, axis=1)
    return math.sqrt(float(np.mean(err2)) / float(np.mean(bound)))


def test_well_specified_3d_inertial_ekf_is_not_below_the_bound(runs) -> None:
    r = np.array([_ratio(d, est) for d, est in runs])
    # one-sided: H1 "mean ratio < 1"; a valid bound must not be rejected at 1 %
    t = stats.ttest_1samp(r, 1.0, alternative="less")
    assert t.pvalue > 0.01, (r, t)
    # contrast (the test can fail): the constant-velocity bound the 3-D runs had before,
    # without the IMU, is beaten by the same EKF on every seed
    r_cv = np.array([_ratio(d, est, sensors=["uwb_range"]) for d, est in runs])
    assert np.all(r_cv < 1.0), r_cv
    assert stats.ttest_1samp(r_cv, 1.0, alternative="less").pvalue < 0.01


def test_3d_imu_bound_label(runs) -> None:
    d, est = runs[0]
    _, label = pcrlb_for_estimate(
        d,
        est.stream,
        est.t,
        len(est.state_names),
        list(est.position_columns),
        given=given_prior(est.config, est.resolved, est.state_names),
    )
    assert Q_MOTION_IMU3D in label


def test_the_given_heading_prior_enters_the_bound(runs) -> None:
    d, est = runs[0]

    def rmse(g: GivenPrior | None) -> float:
        tb = true_bound(d, est.stream, given=g)
        assert not isinstance(tb, str)
        return math.sqrt(float(np.mean(np.trace(tb.bound[:, :3, :3], axis1=1, axis2=2))))

    none = rmse(None)  # the truth's heading prior (placement accuracy 0.01 rad)
    right = rmse(GivenPrior(heading=0.0, heading_sd=0.3))  # on the truth: floor 0.01
    wrong = rmse(GivenPrior(heading=0.4, heading_sd=0.3))  # 0.4 rad off the true start
    loose = rmse(GivenPrior(heading=0.4, heading_sd=1.0))
    assert right == pytest.approx(none, rel=1e-9)
    assert wrong > 1.05 * right
    # the prior mean's error, not the sd the filter believed, sets the information
    assert loose == pytest.approx(wrong, rel=1e-9)
    tb = true_bound(d, est.stream, given=GivenPrior(heading=0.4, heading_sd=0.3))
    assert not isinstance(tb, str)
    assert Q_FIXED_PRIOR.split("(")[0] in tb.label and "phiz" in tb.label


def test_bound_does_not_move_with_the_filters_R(runs) -> None:
    d, _ = runs[0]
    got = []
    for sigma in (0.1, 0.5):
        cfg = {**_CFG, "sensor": {"uwb_range": {**_CFG["sensor"]["uwb_range"], "sigma": sigma}}}
        est = localize(d, RunConfig.from_dict(cfg))
        g = given_prior(est.config, est.resolved, est.state_names)
        B, _ = pcrlb_for_estimate(
            d, est.stream, est.t, len(est.state_names), list(est.position_columns), given=g
        )
        got.append(B)
    np.testing.assert_array_equal(got[0], got[1])


def test_heading_threshold_is_the_pipelines() -> None:
    assert HEADING_GIVEN_BELOW == HEADING_UNKNOWN


def test_given_prior_reads_the_run() -> None:
    cfg = {"prior": {"heading": 0.2, "heading_sigma": 0.3, "attitude_sigma": 0.05}}
    names = ("x", "y", "yaw", "b_A1")
    res = {"prior_mean": [1.0, 2.0, 0.2, 0.05], "prior_std": [1.0, 1.0, 0.3, 0.3]}
    g = given_prior(cfg, res, names)
    assert (g.heading, g.heading_sd, g.attitude_sd) == (0.2, 0.3, 0.05)
    assert g.means["b_A1"] == 0.05 and g.sds["b_A1"] == 0.3
    assert given_prior({"prior": {"heading_sigma": 3.14159}}).heading_sd is None
    assert given_prior(None) == GivenPrior()
    with pytest.raises(ConfigError, match=r"prior\.heading_sigma"):
        given_prior({"prior": {"heading_sigma": -1.0}})


def test_fixed_prior_is_the_best_a_prior_mean_allows() -> None:
    """Scalar: min over the prior weight a of the fixed-truth MSE (a^2 d^2 + I) / (a + I)^2
    is 1 / (1 / d^2 + I). Matrix: for random gains A the fixed-truth MSE of A z + (I - A H) mu
    is never below the bound with the prior d d' (+ a tiny floor)."""
    a = np.logspace(-4, 4, 200001)
    for d, info in ((0.3, 2.0), (0.05, 50.0), (1.0, 0.1)):
        mse = (a**2 * d**2 + info) / (a + info) ** 2
        assert mse.min() == pytest.approx(1.0 / (1.0 / d**2 + info), rel=1e-6)
    rng = np.random.default_rng(3)
    n, m = 4, 3  # fewer measurements than states: the prior matters
    H = rng.normal(size=(m, n))
    R = np.diag(rng.uniform(0.5, 2.0, m))
    d = rng.normal(size=n)
    P0 = _fixed_prior(np.eye(n), [(i, float(d[i]), 1e-6) for i in range(n)])
    np.testing.assert_allclose(P0, np.outer(d, d) + 1e-12 * np.eye(n), atol=1e-15)
    bound = np.linalg.inv(np.linalg.inv(P0) + H.T @ np.linalg.solve(R, H))
    for _ in range(2000):
        A = rng.normal(size=(n, m)) * rng.uniform(0.01, 3.0)
        IA = np.eye(n) - A @ H
        mse = IA @ np.outer(d, d) @ IA.T + A @ R @ A.T  # error (AH - I) d' + A v, d' = -d
        assert np.trace(mse) >= np.trace(bound) - 1e-9
    # the optimum gain reaches it
    S = np.outer(d, d)
    A = S @ H.T @ np.linalg.inv(H @ S @ H.T + R)
    IA = np.eye(n) - A @ H
    assert np.trace(IA @ S @ IA.T + A @ R @ A.T) == pytest.approx(np.trace(bound), abs=1e-6)


def test_population_prior_ignores_the_filters_means(runs) -> None:
    d, est = runs[0]
    g = GivenPrior(heading=0.4, heading_sd=0.3, attitude_sd=0.05)
    pop = true_bound(d, est.stream, given=g, fixed_prior="population")
    bayes = true_bound(d, est.stream, given=GivenPrior(heading_sd=0.3, attitude_sd=0.05))
    assert not isinstance(pop, str) and not isinstance(bayes, str)
    np.testing.assert_array_equal(pop.bound, bayes.bound)
    assert Q_FIXED_PRIOR.split("(")[0] not in pop.label
    with pytest.raises(ConfigError, match="fixed_prior"):
        true_bound(d, est.stream, fixed_prior="oracle")


def test_one_bound_per_log_whatever_the_filter(tmp_path) -> None:
    """The issue-10 complaint: the grid got another bound on the same log and beat it. A
    filter without bias states assumes the configured bias (0), a prior mean with no spread,
    so it gets the prior of an EKF whose bias states start there: the position bound of the
    grid equals the EKF's on paper_lab (A2 0.6 m behind its cabinet on every seed). Without
    that (the population prior for the grid's biases) the two differ."""
    import dataclasses
    from pathlib import Path

    log = simulate_to_dir(
        Path(__file__).resolve().parents[1] / "examples" / "paper_lab.toml", tmp_path / "l", 0
    )
    got = {}
    for f in ("ekf", "grid"):
        est = localize(log, RunConfig.from_dict(overrides={"filter": f, "sensors": ["uwb_range"]}))
        g = given_prior(est.config, est.resolved, est.state_names)
        B, _ = pcrlb_for_estimate(
            log, est.stream, est.t, len(est.state_names), list(est.position_columns), given=g
        )
        got[f] = (np.asarray(B)[:, :2, :2], est, g)
    np.testing.assert_allclose(got["grid"][0], got["ekf"][0], rtol=1e-10, atol=0)
    _, est, g = got["grid"]
    pop, _ = pcrlb_for_estimate(
        log,
        est.stream,
        est.t,
        len(est.state_names),
        list(est.position_columns),
        given=dataclasses.replace(g, assumed={}),
    )
    assert np.mean(np.asarray(pop)[:, :2, :2]) > 1.5 * np.mean(got["ekf"][0])


def test_given_prior_reads_the_assumed_biases() -> None:
    cfg = {
        "sensor": {
            "uwb_range": {"bias": 0.05, "anchors": {"A2": {"bias": 0.6}}},
            "uwb_tdoa": {"bias": 0.0, "pairs": {"A1-A2": {"bias": -0.1}}},
        }
    }
    g = given_prior(cfg, {"noise_keys_applied": []}, ())
    assert g.assumed_bias("uwb_range", "A1") == 0.05
    assert g.assumed_bias("uwb_range", "A2") == 0.6
    assert g.assumed_bias("uwb_tdoa", "A1-A2") == -0.1
    assert g.assumed_bias("uwb_tdoa", "A2-A3") == 0.0
    # biases from a noise file are not recorded in the run: no assumed value
    g2 = given_prior(cfg, {"noise_keys_applied": ["uwb_range.A1"]}, ())
    assert g2.assumed_bias("uwb_range", "A1") is None
    assert g2.assumed_bias("uwb_tdoa", "A1-A2") == -0.1
    assert given_prior({**cfg, "noise_file": "n.toml"}).assumed_bias("uwb_tdoa", "x") is None
