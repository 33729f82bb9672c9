"""The benchmark harness at tiny sizes: every case runs, the peers agree, bench.json is complete.

No timing assertions: the figures of a smoke run are meaningless and timings never gate tests.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from roboloc import bench
from roboloc.bench import CASES, KERNEL_CASES, PRODUCT_CASES, format_table, run_benchmarks
from roboloc.errors import ConfigError


@pytest.fixture(scope="module")
def smoke_report(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, Path]:
    out = tmp_path_factory.mktemp("bench")
    cases = [c for c in CASES if c != "compile"]
    return run_benchmarks(out, smoke=True, cases=cases), out


def test_smoke_agreement_and_json(smoke_report: tuple[dict, Path]) -> None:
    report, out = smoke_report
    assert report["agreement_ok"] is True
    saved = json.loads((out / "bench.json").read_text())
    assert set(saved["cases"]) == {c for c in CASES if c != "compile"}
    for name, case in saved["cases"].items():
        for peer, entry in case.get("peers", {}).items():
            assert entry["agree"] is True, (name, peer, entry)
            assert entry["ratio"] > 0.0
    for peer in ("filterpy", "pykalman", "roboloc_reference"):
        assert peer in saved["cases"]["kf"]["peers"]
    assert "simdkalman" in saved["cases"]["kf_batch"]["peers"]
    assert {"numpy", "particles", "roboloc_reference"} <= set(saved["cases"]["pf"]["peers"])
    assert saved["cases"]["memory"]["peak_mb"] > 0.0
    m = saved["machine"]
    assert m["cores"] >= 1 and m["versions"]["numba"] and m["versions"]["numpy"]
    assert "agreement checks" in format_table(report)


def test_compile_case_reports_first_call_times(tmp_path: Path) -> None:
    report = run_benchmarks(tmp_path, smoke=True, cases=["compile"])
    warm = report["cases"]["compile"]["warm_cache"]
    assert {"kf_filter_arrays", "BootstrapUnicycleUwb", "total_s"} <= set(warm)
    assert json.loads((tmp_path / "bench.json").read_text())["cases"]["compile"]


def test_unknown_case_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError):
        run_benchmarks(tmp_path, smoke=True, cases=["nope"])


def test_product_path_cases_agree_and_are_labelled(smoke_report: tuple[dict, Path]) -> None:
    report, _ = smoke_report
    cases = report["cases"]
    for name in ("product_ekf", "product_ukf", "product_pf"):
        r = cases[name]
        assert r["group"] == "product"
        assert r["epochs"] >= 2 and r["roboloc_wall_s"] > 0.0
        assert "localize" in r["entry_point"]
    # the same log and model through FilterPy: means equal to 1e-9
    for name in ("product_ekf", "product_ukf"):
        fp = cases[name]["peers"]["filterpy"]
        assert fp["agree"] is True and fp["max_abs_diff"] <= 1e-9, (name, fp)
    pf = cases["product_pf"]["peers"]["numpy"]
    assert pf["agree"] is True and pf["steps_compared"] == cases["product_pf"]["epochs"]
    for name in KERNEL_CASES:
        if name in cases:
            assert cases[name]["group"] == "kernel"
    scripts = cases["product_scripts"]
    assert scripts["group"] == "product" and "skipped" in scripts  # minutes each: full runs only
    on_disk = {p.name for p in bench._scripts_dir().glob("product_*.py")}
    assert set(scripts["found"]) == on_disk & set(bench.PRODUCT_SCRIPTS)
    table = format_table(report)
    assert table.index("PRODUCT PATH") < table.index("KERNEL ONLY")


def test_group_names_select_cases(tmp_path: Path) -> None:
    assert bench._expand(["product"]) == list(PRODUCT_CASES)
    assert bench._expand(["grid", "product_pf"]) == ["product_pf", "grid"]
    with pytest.raises(ConfigError, match="groups"):
        run_benchmarks(tmp_path, smoke=True, cases=["products"])


def test_pf_agreement_check_detects_a_wrong_model(tmp_path: Path) -> None:
    """The statistical check has power: the numpy PF on ranges shifted by 0.3 m disagrees."""
    api = bench._product_api()
    ctx = {"tmp": str(tmp_path)}
    folder = bench._product_log(ctx, 30, 22)
    cfg = bench._product_config(api, "pf", 2000)
    _, est, plan, arr = bench._run_product(api, folder, cfg)
    ours = {"mean": est.mean, "ess": est.ess}
    right = bench.numpy_pf_cv(plan, arr, 2000, seed=5)
    assert bench._pf_agreement(ours, right, right["var"], 2000)["agree"] is True
    shifted = {**arr, "z": arr["z"] + 0.3}
    wrong = bench.numpy_pf_cv(plan, shifted, 2000, seed=5)
    assert bench._pf_agreement(ours, wrong, wrong["var"], 2000)["agree"] is False


def test_failed_agreement_is_reported(smoke_report: tuple[dict, Path]) -> None:
    report, _ = smoke_report
    bad = json.loads(json.dumps(report))
    bad["cases"]["product_ekf"]["peers"]["filterpy"]["agree"] = False
    assert bench._disagreements(bad["cases"]) == ["product_ekf/filterpy"]
    bad["agreement_ok"], bad["disagreements"] = False, ["product_ekf/filterpy"]
    assert "FAILED: product_ekf/filterpy" in format_table(bad)


def test_cli_bench_exits_non_zero_when_an_agreement_check_fails(
    smoke_report: tuple[dict, Path], monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    from roboloc.cli.main import main

    report, _ = smoke_report
    bad = json.loads(json.dumps(report))
    bad["agreement_ok"], bad["disagreements"] = False, ["product_ekf/filterpy"]
    monkeypatch.setattr(bench, "run_benchmarks", lambda *a, **k: bad)
    assert main(["bench", "--smoke", "--out", str(tmp_path), "--cases", "kf"]) == 1
