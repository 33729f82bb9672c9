"""The warnings of ``roboloc run``'s summary, read from run.toml.

The particle filter on the 3-D strapdown model is the one technique the default campaign shows
failing on every replicate (docs/comparison.md: 1-50 m in a 9 m x 6 m room), so its summary
says so whatever the run's own events were, and only for that combination.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from roboloc.cli._summary import read_run_summary


def _run_toml(folder: Path, filt: str, motion: str) -> Path:
    folder.mkdir()
    (folder / "run.toml").write_text(
        f'[resolved]\nfilter = "{filt}"\nmotion = "{motion}"\ndims = 3\n'
        "[n_updates]\nqr = 17\n[n_gated]\nqr = 0\n",
        encoding="utf-8",
    )
    return folder


@pytest.mark.parametrize(
    ("filt", "motion", "warned"),
    [
        ("pf", "inertial3d", True),
        ("ekf", "inertial3d", False),
        ("pf", "inertial", False),
        ("pf", "constant_velocity", False),
    ],
)
def test_pf_on_the_strapdown_model_is_flagged(
    tmp_path: Path, filt: str, motion: str, warned: bool
) -> None:
    s = read_run_summary(_run_toml(tmp_path / "est", filt, motion))
    flagged = [w for w in s["warnings"] if "3-D strapdown model" in w]
    assert bool(flagged) is warned
    assert s["warnings"] == flagged  # nothing else in this clean run.toml is worth a warning


def test_offset_lines_show_the_barometer_and_the_biases_beyond_two_sd() -> None:
    from roboloc.cli._summary import offset_lines

    assert offset_lines({}) == []
    assert offset_lines({"A1": (0.05, 0.04)}) == []  # within 2 sd: nothing to report
    lines = offset_lines(
        {"baro": (0.2114, 0.0331), "A1": (0.05, 0.04), "A2": (-0.61, 0.05), "A3": (0.9, 0.1)}
    )
    assert lines[0] == "barometer offset +0.211 +- 0.033 m (learnt, bias.baro)"
    assert (
        lines[1]
        == "range / TDOA biases at the end, beyond 2 sd (m): A3 +0.90 +- 0.10, A2 -0.61 +- 0.05"
    )
    many = {f"P{i}": (1.0 + i, 0.1) for i in range(8)}
    (line,) = offset_lines(many)
    assert line.endswith("and 2 more (run.toml)") and line.count(" +- ") == 6
    assert "P7 +8.00" in line and "P0" not in line  # largest first


def test_the_run_summary_reports_the_learnt_barometer_offset(tmp_path: Path) -> None:
    # two_floor simulates a barometer offset of 0.2 m; the run learns it (bias.baro = "auto")
    import math

    from roboloc.io.estimate import write_estimate
    from roboloc.pipeline import RunConfig, localize
    from roboloc.sim import simulate_to_dir

    ex = Path(__file__).resolve().parents[1] / "examples" / "two_floor.toml"
    log = simulate_to_dir(ex, tmp_path / "log", seed=0)
    est = localize(log, RunConfig.load(overrides={"filter": "ekf"}))
    s = read_run_summary(write_estimate(est, tmp_path / "est"))
    i = list(est.state_names).index("b_baro")
    b, sd = s["final_offsets"]["baro"]
    assert b == float(est.mean[-1, i]) and sd == math.sqrt(float(est.cov[-1, i, i]))
    assert abs(b - 0.2) <= 3.0 * sd, (b, sd)  # the scenario's barometer bias
    for k, (bk, sdk) in s["final_offsets"].items():
        if k != "baro":
            j = list(est.state_names).index(f"b_{k}")
            assert (bk, sdk) == (float(est.mean[-1, j]), math.sqrt(float(est.cov[-1, j, j])))


def test_a_gated_position_fix_is_reported_with_its_time_and_nis(tmp_path: Path) -> None:
    """The corridor's seed 3 gates one of its four QR fixes (the partition's step, the filter
    overconfident there). The warning names when and by how much, read back here from the
    estimate's own innovations file; sensors with more than five gated updates list none."""
    import tomllib

    import pandas as pd

    from roboloc.io.estimate import write_estimate
    from roboloc.pipeline import RunConfig, localize
    from roboloc.sim import simulate_to_dir

    ex = Path(__file__).resolve().parents[1] / "examples" / "corridor.toml"
    log = simulate_to_dir(ex, tmp_path / "log", seed=3)
    out = write_estimate(localize(log, RunConfig.load()), tmp_path / "est")
    qr = pd.read_csv(out / "innovations_qr.csv")
    rej = qr[~qr["accepted"].astype(bool)]
    assert len(rej) == 1, qr
    (warning,) = [w for w in read_run_summary(out)["warnings"] if w.startswith("qr:")]
    t, nis = float(rej["t"].iloc[0]), float(rej["nis"].iloc[0])
    assert f"gated out at t = {t:.2f} s (NIS {nis:.3g})" in warning
    assert "marker misplaced" in warning
    run = tomllib.loads((out / "run.toml").read_text(encoding="utf-8"))
    for name, n in run["n_gated"].items():
        assert (name in run["gated_at"]) is (0 < n <= 5), name
