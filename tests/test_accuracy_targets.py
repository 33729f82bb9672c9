"""Headline accuracy of ``roboloc run LOG --out EST`` (no flags) on shipped examples, pinned.

Each case runs exactly ``roboloc simulate examples/X.toml --seed N``, ``roboloc run LOG
--filter F`` with the packaged defaults and ``roboloc evaluate EST --truth LOG`` (the library
calls of those commands) on seeds 0, 1, 2, and judges the estimator against two independent
yardsticks: the PCRLB of the log's true generative model (``truth_model.json``, never the
estimator's settings) and the two-sided 95 % chi-square bounds of the NEES.

The reference values are the 10-seed means and seed-to-seed standard deviations of
docs/accuracy.md (``python benchmarks/accuracy.py --filters ekf ukf --seeds 0 1 2 3 4 5 6 7 8
9``, and ``--filters pf`` / ``grid`` for the other filters' rows). A regression is a 3-seed mean
worse than the 10-seed mean by more than two standard errors (sd / sqrt(3)): one-sided,
about a 2.3 % false alarm for a change that only reshuffles the noise, while the losses this
file exists for are 3x (self_navigation UKF before the IMU heading prior: RMSE / PCRLB 4.46)
or a NEES-in-bounds drop of 0.05 and more.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from roboloc.eval.run import evaluate_estimate
from roboloc.io.estimate import write_estimate
from roboloc.pipeline import RunConfig, localize
from roboloc.sim import simulate_to_dir

ROOT = Path(__file__).resolve().parents[1]
SEEDS = (0, 1, 2)

# (example, filter): 10-seed mean and sd of RMSE / PCRLB, of the NEES-in-bounds fraction
REFERENCE = {
    # the velocity prior of a run starting at rest (prior.velocity_sigma_at_rest; before it:
    # self_navigation EKF 1.364 +- 0.144, UKF 1.605 +- 0.173, PF 1.99, paper_lab EKF 2.060 +-
    # 0.276, PF 3.226 +- 0.345; the old code's seeds 0-2 give paper_lab EKF 2.117 against the
    # limit of 1.932 below and the self_navigation PF 1.843 against 1.611)
    ("self_navigation", "ekf"): (1.196, 0.166, 0.868, 0.043),
    ("self_navigation", "ukf"): (1.553, 0.173, 0.899, 0.024),
    # 2bfc23e: the bias jumps (before them the corridor was at 2.706 +- 0.235, 0.885 +- 0.044);
    # then the multilateration prior coupled to the bias states (before it: corridor 2.044 +-
    # 0.328, paper_lab 2.624 +- 0.849, whose seeds 0-2 give 3.13 against this limit of 2.38)
    # and (19 Dec) sensor.uwb_tdoa.robust = "none" (with Student-t TDOA: 1.369 +- 0.117,
    # 0.933 +- 0.029; UKF 1.376 +- 0.118, 0.935 +- 0.029)
    ("paper_lab", "ekf"): (1.351, 0.112, 0.933, 0.030),
    # sensor.uwb_tdoa.sigma = "auto": 0.1 m on a pair with a bias state (before it, 0.3 m for
    # every pair: paper_lab EKF 1.732 +- 0.173, 0.929 +- 0.035, UKF 1.75; the old default's
    # seeds 0-2 give EKF 1.721 / UKF 1.707 against these limits of 1.505 / 1.509)
    ("paper_lab", "ukf"): (1.3553, 0.114, 0.933, 0.029),
    # the step bound (the bias states constant between the true path's NLOS steps; before
    # it, the random-walk stand-in: corridor 1.988 +- 0.366, two_floor EKF / UKF 0.667 /
    # 0.666, PF 1.919, grid 4.180: the same runs, only the bound moved)
    ("corridor", "ekf"): (2.439, 0.449, 0.879, 0.065),
    # with the IMU since its start heading is fitted from the data (before: 1.716 +- 0.546,
    # 0.594 +- 0.155, against the bound without the IMU)
    # and (19 Dec) the barometer offset state on by default (bias.baro = "auto") with the
    # start's QR fix taken before the same instant's ranges (build.TIE_RANK; before both:
    # 4.070 +- 0.686, 0.592 +- 0.067; the order alone 3.51, 0.62)
    ("two_floor", "ekf"): (1.883, 0.244, 0.923, 0.037),
    # the 3-D start heading fitted from the data, so the IMU is used (before: the
    # constant-velocity model without it, 2.045 +- 0.047, 0.922 +- 0.010; its seeds 0-2 give
    # 2.03 against this limit of 1.699), and motion.error_state = "auto": the EKF on the
    # rotation vector, which takes the bias jumps (the error-state EKF: 1.672 +- 0.185)
    ("paper_lab_two_heights", "ekf"): (1.501, 0.172, 0.906, 0.027),
    # the 3-D UKF rows of the README, pinned since the compiled Gaussian backend runs the 3-D
    # strapdown model (a run went from about 16 s on the reference path to 5 s)
    ("two_floor", "ukf"): (1.829, 0.221, 0.927, 0.035),  # 4.066 before the state and order
    ("paper_lab_two_heights", "ukf"): (1.502, 0.172, 0.904, 0.028),
    # python benchmarks/accuracy.py --filters pf --seeds 0 .. 9 (24f388a: the gyro roughening
    # and 4470a70's bias jumps, on top of 039f850's re-acquisition and Student-t likelihood;
    # without the jumps the corridor is at 2.37, without the re-acquisition two_floor at 7.93;
    # paper_lab was at 3.468 +- 0.330, 0.881 +- 0.032 before the coupled prior)
    # bias.uwb_tdoa = "auto" on for the PF, with the pair sigma of 0.1 m (before: 2.939 +-
    # 0.343, 0.916 +- 0.035; seeds 0-2 2.961 against this limit of 1.682)
    # re-measured 19 Dec at 1.607 (pinned at 763fcd7 as 1.532 +- 0.130; the PF kernels are
    # unchanged since, the commits between moved its prior, e.g. the planar heading fit's
    # analytic Jacobian of 0757312; the commit that moved its draws is not isolated; a
    # +-1e-7 rad start heading moves one seed's ratio by up to 0.2, docs/accuracy.md 3b)
    ("paper_lab", "pf"): (1.607, 0.142, 0.938, 0.024),
    ("self_navigation", "pf"): (1.380, 0.200, 0.901, 0.031),
    # the barometer offset state (bias.baro = "auto"; before: 6.854 +- 2.164, 0.529 +- 0.185)
    ("two_floor", "pf"): (6.564, 2.753, 0.559, 0.262),
    # the corridor's PF and grid rows of the README (the step bound, 18 Dec)
    ("corridor", "pf"): (2.003, 0.488, 0.913, 0.038),
    ("corridor", "grid"): (3.265, 0.194, 0.955, 0.013),
    # --filters grid (22a6bc4: the 3-D Student-t likelihood, the bound shared with the EKF;
    # two_floor with the Gaussian likelihood is at 9.43)
    # the 2-D grid's pair sigma of 0.1 m under its marginalised pair biases (before: 2.685 +-
    # 0.119, 0.949 +- 0.012)
    ("paper_lab", "grid"): (1.968, 0.112, 0.955, 0.010),
    ("two_floor", "grid"): (6.161, 3.763, 0.854, 0.118),  # 15.307, 0.768 before the order
}
TARGET_RATIO, TARGET_NEES = 1.5, 0.85  # issue 10, for the record in the messages


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[tuple[str, int], Path]:
    root = tmp_path_factory.mktemp("accuracy")
    out = {}
    for ex in sorted({k[0] for k in REFERENCE}):
        for s in SEEDS:
            out[ex, s] = simulate_to_dir(ROOT / "examples" / f"{ex}.toml", root / f"{ex}_{s}", s)
    return out


@pytest.mark.parametrize(("example", "filt"), sorted(REFERENCE))
def test_defaults_hold_their_measured_accuracy(
    logs: dict[tuple[str, int], Path], tmp_path: Path, example: str, filt: str
) -> None:
    ratios, fracs = [], []
    for s in SEEDS:
        est = localize(logs[example, s], RunConfig.load(overrides={"filter": filt}))
        assert est.resolved["dims_from"] == "log"
        out = write_estimate(est, tmp_path / f"est_{s}", overwrite=True)
        m = evaluate_estimate(out, logs[example, s], bound=True).metrics
        assert math.isfinite(m["pcrlb_rmse_m"]) and m["pcrlb_rmse_m"] > 0
        ratios.append(m["rmse_m"] / m["pcrlb_rmse_m"])
        fracs.append(m["nees_in_bounds_frac"])
    mu_r, sd_r, mu_n, sd_n = REFERENCE[example, filt]
    k = math.sqrt(len(SEEDS))
    r, n = float(np.mean(ratios)), float(np.mean(fracs))
    assert r <= mu_r + 2.0 * sd_r / k, (
        f"{example} {filt}: RMSE / PCRLB {r:.3f} over seeds {SEEDS} (per seed "
        f"{np.round(ratios, 3)}), reference {mu_r} +- {sd_r} (10 seeds); target {TARGET_RATIO}"
    )
    assert n >= mu_n - 2.0 * sd_n / k, (
        f"{example} {filt}: NEES in 95 % bounds {n:.3f} over seeds {SEEDS} (per seed "
        f"{np.round(fracs, 3)}), reference {mu_n} +- {sd_n} (10 seeds); target {TARGET_NEES}"
    )


def test_readme_table_states_the_pinned_means() -> None:
    """The README's table of what a new user gets is the REFERENCE above (EKF, and the UKF
    where it is pinned), so a re-measurement that moves a pin moves the README too."""
    rows = {}
    for line in (ROOT / "README.md").read_text(encoding="utf-8").splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 6 and cells[0].split(" ")[0] in {k[0] for k in REFERENCE}:
            rows[cells[0].split(" ")[0]] = cells
    examples = sorted({ex for ex, f in REFERENCE if f == "ekf"})
    assert sorted(rows) == examples
    for ex in examples:
        ratio = [v.strip() for v in rows[ex][4].split(",")]
        nees = [v.strip() for v in rows[ex][5].split(",")]
        for i, f in enumerate(("ekf", "ukf")):
            if (ex, f) in REFERENCE:
                mu_r, _, mu_n, _ = REFERENCE[ex, f]
                assert ratio[i] == f"{mu_r:.2f}", f"README {ex} {f}: {ratio[i]} vs pin {mu_r}"
                assert nees[i] == f"{mu_n:.2f}", f"README {ex} {f}: {nees[i]} vs pin {mu_n}"
