"""``roboloc evaluate`` as a user meets it: the headline table with its bounds, --json, the
overwrite policy, --plot, plain trajectories, one-line errors, and an estimate whose
covariance collapsed (NEES / NIS guarded, never a crash). Oracles: the library call, scipy's
chi-square quantiles, brute-force association and NEES computed here with explicit inverses."""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np
import pytest
from scipy.stats import chi2

from conftest import REPO
from roboloc.cli.main import main
from roboloc.eval.run import compare, evaluate_estimate
from roboloc.io import read_log
from roboloc.io.estimate import read_estimate, write_estimate

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    root = tmp_path_factory.mktemp("evalcli")
    log, est = root / "log", root / "est"
    argv = ["simulate", str(REPO / "examples" / "paper_lab.toml"), "--out", str(log), "--seed", "4"]
    assert main(argv) == 0
    run = ["run", str(log), "--filter", "ekf", "--sensors", "uwb_range", "--out", str(est)]
    assert main(run) == 0
    return log, est


def test_table_bounds_plots_and_json(sim, tmp_path, capsys):
    log, est = sim
    out, figs = tmp_path / "m.json", tmp_path / "figs"
    capsys.readouterr()
    assert (
        main(["evaluate", str(est), "--truth", str(log), "--out", str(out), "--plot", str(figs)])
        == 0
    )
    text = capsys.readouterr().out
    m = json.loads(out.read_text())
    lib = evaluate_estimate(est, log).to_json_dict()["metrics"]
    assert m["metrics"]["rmse_m"] == pytest.approx(lib["rmse_m"], rel=1e-12)
    assert m["metrics"]["pcrlb_rmse_m"] == pytest.approx(lib["pcrlb_rmse_m"], rel=1e-12)
    rows = {r["metric"]: r for r in m["headline"]}
    assert f"{m['metrics']['rmse_m']:.4g} m" == rows["RMSE"]["value"]
    assert rows["RMSE"]["bound"] == f"PCRLB {m['metrics']['pcrlb_rmse_m']:.4g} m"
    nees = rows["NEES (position, dof 2)"]
    lo, hi = chi2.ppf(0.025, 2), chi2.ppf(0.975, 2)
    assert nees["bound"] == f"[{lo:.3g}, {hi:.3g}] per epoch (95 %)"
    frac = m["details"]["nees"]["in_bounds_frac"]
    assert nees["out"] is (frac < 0.85)
    # every row printed, and the out-of-bounds summary lists exactly the flagged rows
    for r in m["headline"]:
        assert r["metric"].split()[0] in text and r["value"].split()[0] in text
    # which bound: the label of metrics.json, on the terminal too (rich wraps it)
    label = m["details"]["bound"]
    assert label.startswith("PCRLB of the log's true model")
    assert " ".join(text.split()).count("bound: " + " ".join(label.split())) == 1
    flagged = [r["metric"] for r in m["headline"] if r["out"]]
    summary = next(line for line in text.splitlines() if line.startswith("out of bounds:"))
    assert (summary == "out of bounds: nothing") is (not flagged)
    for name in ("trajectory.png", "error.png", "nees.png", "error_cdf.png"):
        f = figs / name
        assert f.read_bytes()[:8] == PNG, name
        assert (os.stat(f).st_mode & 0o777) == 0o644
    assert (os.stat(out).st_mode & 0o777) == 0o644
    # --json prints the same document (plus what was written), nothing else
    out2 = tmp_path / "m2.json"
    assert main(["--json", "evaluate", str(est), "--truth", str(log), "--out", str(out2)]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["written"] == {"metrics": str(out2)}
    del doc["written"]
    assert doc == json.loads(out2.read_text())
    assert doc["metrics"] == m["metrics"]


def test_overwrite_policy_refuses_before_any_work(sim, tmp_path, capsys):
    log, est = sim
    out = tmp_path / "m.json"
    out.write_text("keep")
    figs = tmp_path / "figs"
    argv = ["evaluate", str(est), "--truth", str(log), "--out", str(out)]
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--overwrite" in err and str(out) in err
    assert out.read_text() == "keep"
    figs.mkdir()
    other = ["evaluate", str(est), "--truth", str(log), "--out", str(tmp_path / "n.json")]
    assert main([*other, "--plot", str(figs)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--plot" in err and "--overwrite" in err
    assert not (tmp_path / "n.json").exists()
    assert main([*argv, "--overwrite", "--plot", str(figs)]) == 0
    assert json.loads(out.read_text())["schema"] == "roboloc.metrics/1"
    assert (figs / "error.png").read_bytes()[:8] == PNG


def test_plain_trajectories_tum_and_csv(sim, tmp_path, capsys):
    """The run's trajectory.tum against the log's truth as a CSV: nearest-timestamp pairs
    within 0.01 s (brute force here), no bound and no NEES, with the reason."""
    log, est = sim
    truth = read_log(log).truth
    ref = tmp_path / "truth.csv"
    truth[["t", "x", "y", "yaw"]].to_csv(ref, index=False)
    tum = est / "trajectory.tum"
    out = tmp_path / "m.json"
    capsys.readouterr()
    assert (
        main(
            [
                "evaluate",
                str(tum),
                "--truth",
                str(ref),
                "--out",
                str(out),
                "--plot",
                str(tmp_path / "f"),
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "no bound and no NEES: the estimate is a TUM file without covariances" in text
    assert not any(line.startswith("bound:") for line in text.splitlines())  # a note says why
    m = json.loads(out.read_text())
    assert m["metrics"]["nees_mean"] is None and m["metrics"]["pcrlb_rmse_m"] is None
    assert not (tmp_path / "f" / "nees.png").exists()
    assert (tmp_path / "f" / "error.png").exists()
    e = read_estimate(est)
    tt = truth["t"].to_numpy()
    sq = []
    for k, t in enumerate(e.t):
        j = int(np.argmin(np.abs(tt - t)))
        if abs(tt[j] - t) <= 0.01:
            d = e.mean[k, :2] - truth[["x", "y"]].to_numpy()[j]
            sq.append(d @ d)
    assert m["details"]["association"]["n_pairs"] == len(sq) > 100
    assert m["metrics"]["rmse_m"] == pytest.approx(np.sqrt(np.mean(sq)), rel=1e-12)
    # the TUM file (z = 0: planar) against the 3-D log: compared in x, y, said so; the epochs
    # fall on truth samples, so nearest-timestamp equals the library's interpolation
    c = compare(tum, log)
    assert "compared in 2-D: the estimate has 2, the reference 3" in c.notes
    lib = evaluate_estimate(est, log, bound=False).metrics["rmse_m"]
    assert c.evaluation.metrics["rmse_m"] == pytest.approx(lib, rel=1e-12)
    # the estimate folder against the same CSV: NEES and NIS are back, the bound is not
    c = compare(est, ref)
    assert np.isfinite(c.evaluation.metrics["nees_mean"])
    assert "no bound: the reference is a CSV file" in " ".join(c.notes)


def test_estimate_against_log_with_t_max_diff_keeps_the_bound(sim):
    """--t-max-diff on a roboloc log: nearest truth samples (brute force here) instead of the
    interpolation, and the bound, NEES and NIS are still there."""
    log, est = sim
    c = compare(est, log, t_max_diff=0.004)
    lg = read_log(log).truth
    tt, xy = lg["t"].to_numpy(), lg[["x", "y"]].to_numpy()
    e = read_estimate(est)
    sq = []
    for k, t in enumerate(e.t):
        j = int(np.argmin(np.abs(tt - t)))
        if abs(tt[j] - t) <= 0.004:
            d = e.mean[k, :2] - xy[j]
            sq.append(d @ d)
    m = c.evaluation.metrics
    assert c.evaluation.details["association"]["method"] == "nearest"
    assert m["rmse_m"] == pytest.approx(np.sqrt(np.mean(sq)), rel=1e-12)
    assert len(c.reference) == len(sq)
    assert np.isfinite(m["pcrlb_rmse_m"]) and np.isfinite(m["nees_mean"]) and m["nis_mean"]


@pytest.mark.parametrize(
    "setup, args, needle",
    [
        ("unknown_col", [], "unknown column 'speed'"),
        ("binary", [], "cannot read the file"),
        ("none", ["--t-max-diff", "0.01", "--t-offset", "1000"], "--t-max-diff 0.01 s"),
        ("none", ["--align", "rigidish"], "--align: expected one of"),
        ("none", ["--delta", "1km"], "--delta: unknown unit 'km'"),
        ("missing", [], "no such file or folder"),
    ],
)
def test_bad_input_is_one_line_naming_file_or_option(sim, tmp_path, capsys, setup, args, needle):
    log, est = sim
    ref = str(log)
    if setup == "unknown_col":
        f = tmp_path / "ref.csv"
        f.write_text("t,x,y,speed\n0,1,2,3\n")
        ref = str(f)
    elif setup == "binary":
        f = tmp_path / "ref.tum"
        f.write_bytes(b"\xff\xfe\x00\x81")
        ref = str(f)
    elif setup == "missing":
        ref = str(tmp_path / "nothing.tum")
    out = tmp_path / "m.json"
    capsys.readouterr()
    assert main(["evaluate", str(est), "--truth", ref, "--out", str(out), *args]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and needle in err, err
    if setup in ("unknown_col", "binary", "missing"):
        assert ref in err
    assert not out.exists()


def test_collapsed_covariance_is_counted_not_a_crash(sim, tmp_path, capsys):
    """A particle-filter-like estimate whose cloud collapsed at some epochs (position
    covariance zero, 1e-40 I, rank one) and whose innovation covariance S is zero there:
    evaluate succeeds, names the epochs, and the NEES of the other epochs equals e' P^-1 e
    computed here with an explicit inverse."""
    log, est = sim
    e = read_estimate(est)
    T, n = e.cov.shape[:2]
    cov = e.cov.copy()
    bad = np.array([5, 17, 40, 41, 90])
    cov[bad[:2]] = 0.0
    cov[bad[2:4]] = 1e-40 * np.eye(n)
    v = np.ones(n) / np.sqrt(n)
    cov[bad[4]] = 0.3 * np.outer(v, v)
    s_name = next(iter(e.result.traces))
    tr = e.result.traces[s_name]
    S = tr.S.copy()
    S[:3] = 0.0
    nis = tr.nis.copy()
    nis[:3] = np.inf
    tr2 = dataclasses.replace(tr, S=S, nis=nis)
    traces = {**e.result.traces, s_name: tr2}
    res = dataclasses.replace(e.result, cov=cov, traces=traces, filter_name="pf")
    est2 = dataclasses.replace(e, cov=cov, result=res, traces={**e.traces, s_name: tr2})
    folder = write_estimate(est2, tmp_path / "pf_est")
    out = tmp_path / "m.json"
    capsys.readouterr()
    assert main(["evaluate", str(folder), "--truth", str(log), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "degenerate covariance" in text
    m = json.loads(out.read_text())
    nd = m["details"]["nees"]
    assert nd["n_degenerate"] == bad.size
    np.testing.assert_array_equal(nd["degenerate_rows"], bad)
    np.testing.assert_array_equal(nd["degenerate_t"], e.t[bad])
    assert m["details"]["nis"][s_name]["n_degenerate"] == 3
    # the NEES over the usable epochs, by explicit inverse (association = interpolation)
    lg = read_log(log).truth
    tt = lg["t"].to_numpy()
    good = np.setdiff1d(np.arange(T), bad)
    truth = np.column_stack([np.interp(e.t, tt, lg[c].to_numpy()) for c in ("x", "y")])
    err = e.mean[:, :2] - truth
    ref = [err[k] @ np.linalg.inv(cov[k, :2, :2]) @ err[k] for k in good]
    assert m["metrics"]["nees_mean"] == pytest.approx(np.mean(ref), rel=1e-8)
    assert abs(m["metrics"]["nees_mean"]) < 1e3
    row = next(r for r in m["headline"] if r["metric"] == "degenerate covariance")
    assert row["out"] is True and row["value"] == f"{bad.size} of {T} epochs"


def test_help_states_defaults_values_and_an_example(capsys):
    assert main(["evaluate", "--help"]) == 0
    h = " ".join(capsys.readouterr().out.split())
    for s in (
        "Example: roboloc evaluate",
        "EST",
        "--truth REF",
        "none, translation, se",
        "[default: none]",
        "[default: 1m]",
        "--t-max-diff SECONDS",
        "--overwrite",
        "TUM",
        "CSV",
    ):
        assert s in h, s


def test_t_offset_shifts_the_estimate_clock_and_in_memory_estimate(sim):
    """--t-offset 0.05 on the interpolation path: the truth interpolated at t + 0.05 (numpy
    here); an Estimate already in memory gives the same numbers as its folder."""
    log, est = sim
    e = read_estimate(est)
    c = evaluate_estimate(est, log, t_offset=0.05, bound=False)
    lg = read_log(log).truth
    tt = lg["t"].to_numpy()
    keep = (e.t + 0.05 >= tt[0]) & (e.t + 0.05 <= tt[-1])
    truth = np.column_stack([np.interp(e.t[keep] + 0.05, tt, lg[k].to_numpy()) for k in "xy"])
    err = e.mean[keep, :2] - truth
    assert c.metrics["rmse_m"] == pytest.approx(np.sqrt(np.mean(np.sum(err**2, 1))), rel=1e-9)
    same = evaluate_estimate("in-memory", log, t_offset=0.05, bound=False, estimate=e)
    assert same.to_json_dict() == c.to_json_dict()  # (NaN != NaN in the raw dicts)
    fast = evaluate_estimate(est, log, bound=False, error_split=False)
    assert "error_split" not in fast.details


def test_position_block_evaluation_equals_the_full_estimate(sim, monkeypatch):
    """evaluate_estimate on the folder cuts the covariance stacks to the position block
    before the bound; every metric and the Table-I split equal the evaluation of the full,
    uncut estimate (passed in as ``estimate=``), bit for bit."""
    import roboloc.eval.run as er

    log, est = sim
    full = read_estimate(est)
    n = len(full.state_names)
    # bias states: a real cut (run keeps only the position block of the predicted covariance)
    assert n > 2 and full.cov.shape[1:] == (n, n) and full.result.cov_pred_states == (0, 1)
    cut = er._position_moments_only(full)
    assert cut.cov.shape[1:] == (2, 2) and cut.result.cov_pred.shape[1:] == (2, 2)
    np.testing.assert_array_equal(cut.cov, full.cov[:, :2, :2])
    np.testing.assert_array_equal(cut.result.cov_pred, full.result.cov_pred[:, :2, :2])
    a = evaluate_estimate(est, log).to_json_dict()
    b = evaluate_estimate(est, log, estimate=full).to_json_dict()
    assert json.dumps(a, sort_keys=True, default=str) == json.dumps(b, sort_keys=True, default=str)
    assert "variance_reduction" in a["details"]["error_split"]
    # the command's path (compare: trajectory + estimate) cuts too, with the same outcome
    c = compare(est, log).to_json_dict()
    monkeypatch.setattr(er, "_position_moments_only", lambda e: e)
    c_full = compare(est, log).to_json_dict()
    dump = json.dumps(c, sort_keys=True, default=str)
    assert dump == json.dumps(c_full, sort_keys=True, default=str)
