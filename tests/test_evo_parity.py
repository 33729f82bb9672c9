"""roboloc's ATE and RPE against evo's (the independent answer): ``evo_ape`` / ``evo_rpe`` run as
programs on the TUM files roboloc exports, and evo's Python API on TUM files with their own,
different timestamps (so evo does the association too)."""

from __future__ import annotations

import json
import shutil
import subprocess
import zipfile

import numpy as np
import pytest

from conftest import REPO
from roboloc.cli.main import main
from roboloc.eval.run import compare
from roboloc.eval.trajectory import Trajectory, quat_from_yaw, write_tum

evo = pytest.importorskip("evo")
from evo.core import metrics, sync  # noqa: E402
from evo.tools import file_interface  # noqa: E402

REL = 1e-9


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    """A simulated paper_lab log and an EKF estimate of it (UWB ranges)."""
    root = tmp_path_factory.mktemp("evo")
    log, est = root / "log", root / "est"
    assert main(["simulate", str(REPO / "examples" / "paper_lab.toml"), "--out", str(log)]) == 0
    run = ["run", str(log), "--filter", "ekf", "--sensors", "uwb_range", "--out", str(est)]
    assert main(run) == 0
    return log, est


def _stats(zip_path):
    with zipfile.ZipFile(zip_path) as z:
        return json.loads(z.read("stats.json"))


def _evo(tool, *args, tmp_path, name):
    exe = shutil.which(tool)
    if exe is None:
        pytest.skip(f"{tool} is not on PATH")
    out = tmp_path / f"{name}.zip"
    cmd = [exe, "tum", *map(str, args), "--save_results", str(out), "--no_warnings", "--silent"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    return _stats(out)


def test_evo_ape_and_rpe_programs_on_roboloc_exports(sim, tmp_path):
    """roboloc evaluate EST --truth LOG --export-tum: the associated trajectories scored by
    the evo_ape / evo_rpe programs give roboloc's RMSE, ATE (se, sim) and RPE."""
    log, est = sim
    ms = {}
    for align in ("none", "se", "sim"):
        out, tum = tmp_path / f"m_{align}.json", tmp_path / f"tum_{align}"
        argv = ["evaluate", str(est), "--truth", str(log), "--out", str(out), "--align", align]
        argv += [] if align == "none" else ["--no-bound"]  # the bound is not what is compared
        assert main([*argv, "--export-tum", str(tum), "--delta", "1m"]) == 0
        ms[align] = json.loads(out.read_text())
    tum = tmp_path / "tum_none"
    ref, est_tum = tum / "reference.tum", tum / "estimate.tum"
    m = ms["none"]["metrics"]
    # APE translation part without alignment is roboloc's RMSE (and its ATE with align none)
    s = _evo("evo_ape", ref, est_tum, tmp_path=tmp_path, name="ape")
    assert s["rmse"] == pytest.approx(m["rmse_m"], rel=REL)
    assert s["rmse"] == pytest.approx(m["ate_m"], rel=REL)
    s = _evo("evo_ape", ref, est_tum, "-a", tmp_path=tmp_path, name="ape_se")
    assert s["rmse"] == pytest.approx(ms["se"]["metrics"]["ate_m"], rel=1e-7)
    s = _evo("evo_ape", ref, est_tum, "-as", tmp_path=tmp_path, name="ape_sim")
    assert s["rmse"] == pytest.approx(ms["sim"]["metrics"]["ate_m"], rel=1e-7)
    # the three exports are the same associated trajectories
    assert (tmp_path / "tum_se" / "estimate.tum").read_bytes() == est_tum.read_bytes()
    # the alignment changed the number (the comparison is not trivially equal)
    assert ms["se"]["metrics"]["ate_m"] < m["rmse_m"]
    rpe = ("--delta", "1", "--delta_unit", "m", "--pairs_from_reference")
    s = _evo("evo_rpe", ref, est_tum, *rpe, tmp_path=tmp_path, name="rpe")
    assert s["rmse"] == pytest.approx(m["rpe_trans_m"], rel=REL)
    assert ms["none"]["details"]["rpe"]["n_pairs"] >= 5
    # the CV model of this run has no heading: no rotation RPE, and the export has none either
    assert m["rpe_rot_deg"] is None
    assert set(np.loadtxt(est_tum)[:, 7]) == {1.0}


def test_evo_programs_associate_like_roboloc_with_an_offset(tum_pair, tmp_path):
    """evo_ape / evo_rpe on TUM files with their own timestamps and --t_offset, --t_max_diff:
    the same RMSEs as roboloc evaluate with --t-offset, --t-max-diff (rotation RPE included:
    both files carry headings)."""
    ref, est = tum_pair
    out = tmp_path / "m.json"
    argv = ["evaluate", str(est), "--truth", str(ref), "--out", str(out), "--align", "se"]
    assert main([*argv, "--t-offset", "0.2", "--t-max-diff", "0.01", "--delta", "2m"]) == 0
    m = json.loads(out.read_text())["metrics"]
    sync_args = ("--t_offset", "0.2", "--t_max_diff", "0.01")
    s = _evo("evo_ape", ref, est, "-a", *sync_args, tmp_path=tmp_path, name="ape")
    assert s["rmse"] == pytest.approx(m["ate_m"], rel=1e-7)
    rpe = ("--delta", "2", "--delta_unit", "m", "--pairs_from_reference", *sync_args)
    s = _evo("evo_rpe", ref, est, *rpe, tmp_path=tmp_path, name="rpe")
    assert s["rmse"] == pytest.approx(m["rpe_trans_m"], rel=1e-9)
    s = _evo("evo_rpe", ref, est, *rpe, "-r", "angle_deg", tmp_path=tmp_path, name="rot")
    assert s["rmse"] == pytest.approx(m["rpe_rot_deg"], rel=1e-7)
    assert m["rpe_rot_deg"] > 1.0  # the heading error is there to be measured


def _curve(t):
    """A smooth planar path (a lemniscate-like loop at ~1 m/s) and its heading."""
    x = 3.0 * np.sin(0.3 * t) + 0.2 * t
    y = 2.0 * np.sin(0.6 * t)
    yaw = np.arctan2(np.gradient(y, t), np.gradient(x, t))
    return np.column_stack([x, y, 0.1 * np.sin(0.2 * t)]), yaw


@pytest.fixture(scope="module")
def tum_pair(tmp_path_factory):
    """Reference at 100 Hz; estimate at 10 Hz on a shifted clock (t_est = t_ref - 0.2),
    with a 0.003 s stamp jitter, noise, a small rotation and a scale error (so se / sim
    alignments differ), a heading error; written as TUM."""
    root = tmp_path_factory.mktemp("tum")
    rng = np.random.default_rng(7)
    tr = np.round(np.arange(0.0, 30.0, 0.01), 6)
    pr, yr = _curve(tr)
    te_ref = np.arange(0.5, 29.5, 0.1) + 0.003  # the estimate's times on the reference clock
    pe, ye = _curve(te_ref)
    c, s = np.cos(0.05), np.sin(0.05)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    pe = 1.03 * pe @ R.T + [0.3, -0.2, 0.05] + 0.05 * rng.standard_normal(pe.shape)
    ye = ye + 0.05 + 0.02 * rng.standard_normal(ye.shape)
    ref = root / "ref.tum"
    est = root / "est.tum"
    write_tum(Trajectory(tr, pr, quat_from_yaw(yr)), ref)
    write_tum(Trajectory(te_ref - 0.2, pe, quat_from_yaw(ye)), est)
    return ref, est


def _evo_pair(ref, est, offset, max_diff):
    r = file_interface.read_tum_trajectory_file(str(ref))
    e = file_interface.read_tum_trajectory_file(str(est))
    return sync.associate_trajectories(r, e, max_diff=max_diff, offset_2=offset)


@pytest.mark.parametrize(
    "align, evo_align, evo_scale",
    [("none", False, False), ("se", True, False), ("sim", True, True)],
)
def test_ape_equals_evo_api_with_offset_and_association(tum_pair, align, evo_align, evo_scale):
    ref, est = tum_pair
    comp = compare(est, ref, align=align, t_offset=0.2, t_max_diff=0.01)
    r, e = _evo_pair(ref, est, 0.2, 0.01)
    assert len(comp.reference) == r.num_poses == 290
    if evo_align:
        e.align(r, correct_scale=evo_scale)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((r, e))
    assert comp.evaluation.metrics["ate_m"] == pytest.approx(
        ape.get_statistic(metrics.StatisticsType.rmse), rel=1e-7
    )
    assert comp.evaluation.metrics["nees_mean"] is not None  # NaN in Python, null in JSON
    assert np.isnan(comp.evaluation.metrics["nees_mean"])


def test_without_the_offset_nothing_associates(tum_pair, tmp_path):
    ref, est = tum_pair
    err = tmp_path / "err.json"
    rc = main(
        ["evaluate", str(est), "--truth", str(ref), "--out", str(err), "--t-max-diff", "0.001"]
    )
    assert rc == 1 and not err.exists()
    with pytest.raises(sync.SyncException):  # evo agrees: no pair within 1 ms
        _evo_pair(ref, est, 0.0, 0.001)


@pytest.mark.parametrize(
    "delta, unit, evo_delta, evo_unit",
    [
        ("1m", "m", 1.0, metrics.Unit.meters),
        ("2.5m", "m", 2.5, metrics.Unit.meters),
        ("0.5s", "s", 5, metrics.Unit.frames),
        ("2s", "s", 20, metrics.Unit.frames),
    ],
)
def test_rpe_equals_evo_api(tum_pair, delta, unit, evo_delta, evo_unit):
    """Metres along the reference = evo's meters with pairs_from_reference; seconds on the
    10 Hz estimate = evo's frames (evo has no time unit)."""
    ref, est = tum_pair
    comp = compare(est, ref, t_offset=0.2, t_max_diff=0.01, delta=delta)
    r, e = _evo_pair(ref, est, 0.2, 0.01)
    for rel, key in (
        (metrics.PoseRelation.translation_part, "rpe_trans_m"),
        (metrics.PoseRelation.rotation_angle_deg, "rpe_rot_deg"),
    ):
        rpe = metrics.RPE(rel, delta=evo_delta, delta_unit=evo_unit, pairs_from_reference=True)
        rpe.process_data((r, e))
        assert comp.evaluation.metrics[key] == pytest.approx(
            rpe.get_statistic(metrics.StatisticsType.rmse), rel=1e-7
        ), key
        assert comp.rpe is not None and comp.rpe.pairs.shape[0] == len(rpe.error)
