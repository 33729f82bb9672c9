"""``roboloc demo`` and the CLI contract (exit codes, one-line errors, atomic output)."""

from __future__ import annotations

import csv
import json

import pytest
from scipy.stats import chi2

from roboloc.cli.main import main


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "out"
    assert main(["demo", "--out", str(out), "--quick", "--seed", "3"]) == 0
    return out


def test_demo_writes_every_file(demo_dir):
    names = sorted(p.name for p in demo_dir.iterdir())
    assert names == sorted(
        [
            "README.md",
            "summary.json",
            "fusion.csv",
            "fusion.png",
            "scalar_kalman.csv",
            "scalar_kalman.png",
            "lab_uwb.csv",
            "lab_uwb.png",
            "pf_ess.png",
            "noise.toml",
            "calibration_uwb.csv",
            "advice.txt",
            "uwb_hist.png",
            "uwb_qq.png",
            "uwb_map_bias.png",
            "uwb_map_bias_corrected.png",
            "uwb_map_spread.png",
            "self_nav_trajectories.png",
            "self_nav_error_vs_speed.png",
        ]
    )
    for png in demo_dir.glob("*.png"):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_demo_numbers_agree_with_theory(demo_dir):
    s = json.loads((demo_dir / "summary.json").read_text())
    # fused variance of 8 sources vs sigma^2/8: ratio of a sample variance (4000 draws)
    lo, hi = chi2.ppf([0.0005, 0.9995], 3999) / 3999
    assert lo < s["fusion_var_ratio_n8"] < hi
    # the scalar recursion has converged to the closed-form steady state
    assert s["scalar_K_final"] == pytest.approx(s["scalar_K_steady"], rel=1e-9)
    # C(t) is the mean-square estimation error: 300 runs -> chi-square(300)/300 bounds
    ratio = s["scalar_mse_e_final_m2"] / s["scalar_C_final_m2"]
    lo, hi = chi2.ppf([0.0005, 0.9995], 300) / 300
    assert lo < ratio < hi
    # resampling matters: pure SIS degenerates, SIR tracks as well as the EKF (within 20 %)
    assert s["lab_rmse_m[PF (SIS, no resampling)]"] > 3 * s["lab_rmse_m[PF (SIR)]"]
    assert s["lab_rmse_m[PF (SIR)]"] < 1.2 * s["lab_rmse_m[EKF]"]
    with (demo_dir / "lab_uwb.csv").open(encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 5
    by_name = {r["technique"]: float(r["rmse_m"]) for r in rows}
    assert by_name["PF (SIR)"] == pytest.approx(s["lab_rmse_m[PF (SIR)]"], rel=1e-5)


def test_demo_refuses_to_overwrite_and_exit_codes(demo_dir, capsys):
    before = sorted(p.name for p in demo_dir.iterdir())
    assert main(["demo", "--out", str(demo_dir), "--quick"]) == 1
    err = capsys.readouterr().err
    assert "already exists" in err and err.count("\n") == 1
    assert sorted(p.name for p in demo_dir.iterdir()) == before
    assert main(["no-such-command"]) == 2
    assert main(["demo", "--seed", "x"]) == 2


def test_help_is_fast_to_import():
    """`roboloc --help` must not import the numeric stack (lazy imports)."""
    import subprocess
    import sys

    code = (
        "import sys; from roboloc.cli.main import app; "
        "print(any(m in sys.modules for m in ('scipy', 'numba', 'pandas', 'matplotlib')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_demo_calibration_recovers_the_simulated_anchor_biases(demo_dir):
    """The demo's Section V-D campaign simulates the UwbTruth default biases; the calibrated
    per-anchor biases must lie within 4 standard errors of them, and the noise file must carry
    them to the run pipeline."""
    from roboloc.calibrate.noisefile import NoiseModel
    from roboloc.calibrate.protocols import UwbTruth

    truth = UwbTruth().anchor_bias
    with (demo_dir / "calibration_uwb.csv").open(encoding="utf-8") as fh:
        rows = {r["anchor_id"]: r for r in csv.DictReader(fh)}
    assert set(rows) == set(truth)
    for a, b in truth.items():
        lo, hi = float(rows[a]["bias_ci_low_m"]), float(rows[a]["bias_ci_high_m"])
        se = (hi - lo) / (2 * 1.96)
        assert abs(float(rows[a]["bias_m"]) - b) < 4 * se + 1e-4, a
    nm = NoiseModel.load(demo_dir / "noise.toml")
    assert nm.noise_for("uwb_range.A2").mean == pytest.approx(float(rows["A2"]["bias_m"]), abs=1e-5)
    advice = (demo_dir / "advice.txt").read_text()
    assert advice.splitlines()[0] in ("recommended technique: ekf", "recommended technique: ukf")
