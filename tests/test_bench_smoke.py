"""The benchmark harness at tiny sizes: every case runs, the peers agree, bench.json is complete.

No timing assertions: the figures of a smoke run are meaningless and timings never gate tests.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from roboloc.bench import CASES, format_table, run_benchmarks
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
