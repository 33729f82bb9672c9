"""CLI adapters: simulate -> run, exit codes and one-line errors (the library is tested
elsewhere; here the oracle is the library call the command must equal)."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import REPO
from roboloc.cli.main import main
from roboloc.io import read_log
from roboloc.io.estimate import read_estimate
from roboloc.pipeline import RunConfig, localize
from roboloc.sim import load_scenario, simulate


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "log"
    assert (
        main(
            [
                "simulate",
                str(REPO / "examples" / "paper_lab.toml"),
                "--out",
                str(out),
                "--seed",
                "4",
            ]
        )
        == 0
    )
    return out


def test_simulate_equals_library(sim_log):
    lib = simulate(load_scenario(REPO / "examples" / "paper_lab.toml"), 4)
    got = read_log(sim_log)
    # write_log adds format_version and units to meta; the tables must be identical
    assert {k: v for k, v in got.meta.items() if k not in ("format_version", "units")} == {
        k: v for k, v in lib.meta.items() if k not in ("format_version", "units")
    }
    a, b = got.all_tables(), lib.all_tables()
    assert set(a) == set(b)
    for name in a:
        assert a[name].astype(str).equals(b[name].astype(str)), name


def test_run_equals_library_and_writes_estimate(sim_log, tmp_path):
    out = tmp_path / "est"
    argv = ["run", str(sim_log), "--filter", "ekf", "--sensors", "uwb_range,qr", "--out", str(out)]
    assert main(argv) == 0
    est = read_estimate(out)
    cfg = RunConfig.from_dict({}).with_overrides({"filter": "ekf", "sensors": ["uwb_range", "qr"]})
    lib = localize(read_log(sim_log), cfg)
    np.testing.assert_allclose(est.mean, lib.mean, atol=1e-12)


def test_run_errors_are_one_line_with_exit_1(sim_log, tmp_path, capsys):
    assert main(["run", str(sim_log), "--sensors", "rssi", "--out", str(tmp_path / "e")]) == 1
    err = capsys.readouterr().err
    assert "rssi" in err and err.count("\n") == 1
    assert not (tmp_path / "e").exists()
    assert main(["run", str(tmp_path / "missing"), "--out", str(tmp_path / "e")]) == 1
    capsys.readouterr()
    # a bad flag value is a usage error (2) that names the flag and lists the valid values
    assert main(["run", str(sim_log), "--filter", "kf9", "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err
    assert "'--filter'" in err and "kf, ekf, ukf, grid, pf" in err
    assert main(["run", str(sim_log), "--sensors", "uwb", "--out", str(tmp_path / "e")]) == 2
    assert "'--sensors'" in capsys.readouterr().err
    assert main(["simulate", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "l")]) == 1


def test_evaluate_writes_stable_keys_equal_to_library(sim_log, tmp_path):
    import json

    from roboloc.eval.metrics import METRIC_KEYS
    from roboloc.eval.run import evaluate_estimate

    est = tmp_path / "est"
    assert (
        main(["run", str(sim_log), "--filter", "ukf", "--sensors", "uwb_range", "--out", str(est)])
        == 0
    )
    out = tmp_path / "metrics.json"
    assert main(["evaluate", str(est), "--truth", str(sim_log), "--out", str(out)]) == 0
    m = json.loads(out.read_text())["metrics"]
    assert set(METRIC_KEYS) <= set(m)
    lib = evaluate_estimate(est, sim_log).to_json_dict()["metrics"]
    assert m["rmse_m"] == pytest.approx(lib["rmse_m"], rel=1e-12)
    # no estimator beats the posterior Cramer-Rao bound (margin for the approximation)
    assert m["rmse_over_pcrlb"] > 0.9
    assert main(["evaluate", str(est), "--truth", str(tmp_path / "nolog"), "--out", str(out)]) == 1


def test_bench_smoke_writes_report(tmp_path, capsys):
    import json

    assert main(["bench", "--smoke", "--out", str(tmp_path), "--cases", "kf,ekf"]) == 0
    rep = json.loads((tmp_path / "bench.json").read_text())
    assert set(rep["cases"]) == {"kf", "ekf"} and rep["agreement_ok"] is True
    assert "agreement checks: all passed" in capsys.readouterr().out
    assert main(["bench", "--smoke", "--out", str(tmp_path), "--cases", "nope"]) == 1


def test_evaluate_reports_the_table_one_split_on_simulated_logs(sim_log, tmp_path):
    """e (overall error) of the split equals the error against the noise-free truth computed
    here by hand; e_m of a range sensor equals its residuals against the noise-free geometry."""
    import json

    from roboloc.io import read_log
    from roboloc.io.estimate import read_estimate

    est = tmp_path / "est"
    # the range model without bias states (their value is not geometry) and without the
    # gate (every range enters the split): both on by default for uncalibrated data
    cfg = tmp_path / "plain.toml"
    cfg.write_text("[bias]\nuwb_range = false\n[sensor.uwb_range]\ngate_prob = 1.0\n")
    run = ["run", str(sim_log), "--filter", "ekf", "--sensors", "uwb_range", "--out", str(est)]
    assert main([*run, "--config", str(cfg)]) == 0
    out = tmp_path / "m.json"
    assert main(["evaluate", str(est), "--truth", str(sim_log), "--out", str(out)]) == 0
    split = json.loads(out.read_text())["details"]["error_split"]
    e_hat = read_estimate(est)
    lg = read_log(sim_log)
    clean = lg.tables["truth_clean"]
    tc = clean["t"].to_numpy()
    truth = np.column_stack([np.interp(e_hat.t, tc, clean[c].to_numpy()) for c in ("x", "y")])
    e = truth - e_hat.mean[:, :2]
    np.testing.assert_allclose(split["e"]["mean_square"], np.mean(e**2, axis=0), rtol=1e-9)
    rng = lg.tables["uwb_range"]
    a1 = rng[rng["anchor_id"] == "A1"]
    anc = lg.anchors.set_index("anchor_id").loc["A1"]
    p = np.column_stack([np.interp(a1["t"], tc, clean[c].to_numpy()) for c in ("x", "y")])
    z_tag = float(lg.meta.get("tag_height", 0.0))
    geo = np.sqrt((p[:, 0] - anc["x"]) ** 2 + (p[:, 1] - anc["y"]) ** 2 + (z_tag - anc["z"]) ** 2)
    em = a1["range_m"].to_numpy() - geo
    assert split["e_m"]["uwb_range/A1"]["mean"][0] == pytest.approx(em.mean(), abs=1e-9)


def test_calibrate_cli_equals_library(tmp_path, capsys):
    import json

    from roboloc.calibrate.cli import calibrate_from_cli
    from roboloc.calibrate.noisefile import NoiseModel

    camp = tmp_path / "camp"
    assert main(["simulate-campaign", "uwb", "--out", str(camp), "--seed", "5"]) == 0
    out = tmp_path / "a" / "noise.toml"
    out.parent.mkdir()
    assert main(["calibrate", "uwb", str(camp), "--out", str(out), "--seed", "1"]) == 0
    lib = tmp_path / "b" / "noise.toml"
    lib.parent.mkdir()
    calibrate_from_cli("uwb", camp, lib, None, 1)
    a, b = NoiseModel.load(out), NoiseModel.load(lib)
    assert a.sensors["uwb_range"].bias == b.sensors["uwb_range"].bias
    assert json.loads((out.parent / "calibration.json").read_text())
    assert main(["calibrate", "gps", str(camp), "--out", str(out)]) == 2  # usage error
    assert "gps" in capsys.readouterr().err


def test_simulate_campaign_scenario_calibrates_that_set_up(tmp_path):
    """`simulate-campaign uwb --scenario` lays the grid protocol in the scenario's room with its
    anchors: the campaign's anchor positions equal the scenario's, and the calibrated bias of a
    line-of-sight anchor recovers the scenario's UWB bias within its confidence interval (and
    its sigma within 4 standard errors)."""
    import pandas as pd

    from roboloc.calibrate.noisefile import NoiseModel

    scen_path = REPO / "examples" / "paper_lab.toml"
    camp = tmp_path / "camp"
    assert main(["simulate-campaign", "uwb", "--scenario", str(scen_path), "--out", str(camp)]) == 0
    data = pd.read_csv(camp / "data.csv")
    scen = load_scenario(scen_path)  # the A1 link is in line of sight of the whole grid
    want = {a.id: a.position for a in scen.world.anchors}
    got = data.groupby("anchor_id")[["anchor_x", "anchor_y", "anchor_z"]].first()
    assert set(got.index) == set(want)
    for aid, row in got.iterrows():
        np.testing.assert_allclose(row.to_numpy(), want[aid][:3], atol=1e-12)
    out = tmp_path / "noise.toml"
    assert main(["calibrate", "uwb", str(camp), "--out", str(out)]) == 0
    import tomllib

    a1 = tomllib.loads(out.read_text())["sensors"]["uwb_range.A1"]
    true = scen.sensors["uwb_range"].noise["noise"]
    assert a1["bias_ci"][0] <= true.bias <= a1["bias_ci"][1]
    # sigma: within 4 standard errors of the truth (se = sigma / sqrt(2 n))
    assert abs(a1["sigma"] - true.sigma) < 4 * true.sigma / np.sqrt(2 * a1["n"])
    assert "uwb_range.A1" in NoiseModel.load(out).sensors
    assert (
        main(
            [
                "simulate-campaign",
                "process",
                "--scenario",
                str(scen_path),
                "--out",
                str(tmp_path / "p"),
            ]
        )
        == 1
    )


def test_keyboard_interrupt_exits_130_with_a_message(monkeypatch, capfd):
    """Ctrl-C inside a command: exit code 130 and 'interrupted' on stderr, no traceback."""
    import roboloc.sim

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(roboloc.sim, "simulate_to_dir", boom)
    rc = main(["simulate", str(REPO / "examples" / "paper_lab.toml"), "--out", "x"])
    err = capfd.readouterr().err
    assert rc == 130
    assert "interrupted" in err and "Traceback" not in err
