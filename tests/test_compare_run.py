"""Running campaigns: executors agree, resume after SIGKILL, dying workers, Dask, DuckDB.

Kept small (the paper lab cut to a few seconds, EKF / UKF on UWB ranges, three seeds); every
expectation is an independent answer: the serial in-process run for the executors and the
resume, ``roboloc.eval.run.evaluate_estimate`` on the written folder for the in-memory
evaluation, pandas for the DuckDB queries of docs/comparison.md.
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from roboloc.compare import TIMING_COLUMNS, Campaign, plan, run_campaign, run_one
from roboloc.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
LAB = ROOT / "examples" / "paper_lab.toml"
DURATION = 4.0
pytestmark = pytest.mark.xdist_group("compare_run")


def _campaign(seeds: int = 2) -> Campaign:
    return Campaign.from_axes(
        LAB, filters="ekf,ukf", sensors="uwb_range", seeds=seeds, duration=DURATION, n_boot=200
    )


def _stable(df: pd.DataFrame) -> pd.DataFrame:
    return df.drop(
        columns=[
            c for c in df.columns if c in TIMING_COLUMNS or c.startswith(("runtime_s", "wall_s"))
        ]
    )


@pytest.fixture(scope="module")
def serial(tmp_path_factory: pytest.TempPathFactory) -> object:
    out = tmp_path_factory.mktemp("serial") / "c"
    seen: list[tuple[int, int]] = []
    res = run_campaign(_campaign(), out, workers=1, on_progress=lambda d, n: seen.append((d, n)))
    assert seen[0] == (0, 4) and seen[-1] == (4, 4)
    assert [d for d, _ in seen] == sorted(d for d, _ in seen)
    return res


def test_outputs_are_written(serial: object) -> None:
    res = serial
    out = res.out_dir  # type: ignore[attr-defined]
    for name in (
        "runs.parquet",
        "summary.csv",
        "summary.json",
        "summary.md",
        "comparisons.csv",
        "not_applicable.csv",
    ):
        assert (out / name).is_file(), name
        assert (out / name).stat().st_mode & 0o777 == 0o644
    figs = sorted(p.name for p in (out / "figures").glob("*.png"))
    assert {"bars_rmse_m.png", "error_cdf.png", "rmse_over_pcrlb.png"} <= set(figs)
    runs = res.runs  # type: ignore[attr-defined]
    assert len(runs) == 4 and set(runs["status"]) == {"ok"}
    assert runs["rmse_over_pcrlb"].notna().all() and (runs["pcrlb_rmse_m"] > 0).all()
    assert len(res.summary) == 2  # type: ignore[attr-defined]
    assert len(res.comparisons) == 1  # type: ignore[attr-defined]
    pd.testing.assert_frame_equal(pd.read_parquet(out / "runs.parquet"), runs)


def test_in_memory_evaluation_equals_roboloc_evaluate(tmp_path: Path) -> None:
    # the adapter of run_one against the library's own path: simulate_to_dir, localize,
    # write_estimate, evaluate_estimate
    from roboloc.eval.run import evaluate_estimate
    from roboloc.io.estimate import write_estimate
    from roboloc.pipeline import RunConfig, localize
    from roboloc.sim import parse_scenario, simulate_to_dir

    spec = plan(_campaign(1))[0][0]
    row = run_one(spec)
    sc = parse_scenario(spec.scenario_data, file=spec.scenario_file)
    simulate_to_dir(sc, tmp_path / "log", spec.sim_seed)
    est = localize(tmp_path / "log", RunConfig.from_dict(None, overrides=spec.run_overrides))
    write_estimate(est, tmp_path / "est")
    m = evaluate_estimate(tmp_path / "est", tmp_path / "log").metrics
    for k in (
        "rmse_m",
        "cep95_m",
        "nees_in_bounds_frac",
        "nees_mean",
        "pcrlb_rmse_m",
        "rmse_over_pcrlb",
    ):
        np.testing.assert_allclose(row[k], m[k], rtol=1e-9, err_msg=k)
    assert row["n_gated_total"] == sum(m["n_gated"].values())


def test_two_local_workers_equal_serial(serial: object, tmp_path: Path) -> None:
    res = run_campaign(_campaign(), tmp_path / "c", workers=2)
    pd.testing.assert_frame_equal(_stable(res.runs), _stable(serial.runs))  # type: ignore[attr-defined]
    pd.testing.assert_frame_equal(_stable(res.summary), _stable(serial.summary))  # type: ignore[attr-defined]
    pd.testing.assert_frame_equal(res.comparisons, serial.comparisons)  # type: ignore[attr-defined]


def test_dask_local_cluster_equals_local(serial: object, tmp_path: Path) -> None:
    pytest.importorskip("distributed")
    res = run_campaign(_campaign(), tmp_path / "c", executor="dask", workers=2)
    pd.testing.assert_frame_equal(_stable(res.runs), _stable(serial.runs))  # type: ignore[attr-defined]
    pd.testing.assert_frame_equal(res.comparisons, serial.comparisons)  # type: ignore[attr-defined]


def test_unreachable_scheduler_is_one_line_and_writes_nothing(tmp_path: Path) -> None:
    pytest.importorskip("distributed")
    out = tmp_path / "c"
    t0 = time.monotonic()
    with pytest.raises(ConfigError, match=r"cannot reach the Dask scheduler within 2 s") as info:
        run_campaign(
            _campaign(1), out, executor="dask", scheduler="tcp://127.0.0.1:9", connect_timeout=2.0
        )
    assert "\n" not in str(info.value)
    assert not out.exists()
    assert time.monotonic() - t0 < 120  # a hang would be caught; not a timing assertion


def test_existing_folder_needs_overwrite_or_resume(serial: object) -> None:
    with pytest.raises(ConfigError, match="pass --overwrite to replace it or --resume"):
        run_campaign(_campaign(), serial.out_dir, workers=1)  # type: ignore[attr-defined]
    with pytest.raises(ConfigError, match="executor: unknown 'spark'; valid: local, dask"):
        run_campaign(_campaign(), serial.out_dir, executor="spark")  # type: ignore[attr-defined]


def test_resume_after_sigkill_equals_uninterrupted(serial: object, tmp_path: Path) -> None:
    out = tmp_path / "c"
    cmd = [
        sys.executable, "-m", "roboloc.cli.main", "compare", str(LAB), "--out", str(out),
        "--filters", "ekf,ukf", "--sensors", "uwb_range", "--seeds", "2",
        "--duration", str(DURATION), "--workers", "1", "--no-figures",
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    runs_dir = out / "runs"
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:
        if runs_dir.is_dir() and len(list(runs_dir.glob("*.parquet"))) >= 2:
            break
        time.sleep(0.05)
    assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = list(runs_dir.glob("*.parquet"))
    assert 2 <= len(done) < 4
    assert not (out / "runs.parquet").exists()
    # resume with the same matrix as a campaign object (n_boot as the CLI's default)
    camp = Campaign.from_axes(
        LAB, filters="ekf,ukf", sensors="uwb_range", seeds=2, duration=DURATION
    )
    calls: list[int] = []
    res = run_campaign(
        camp, out, workers=1, resume=True, figures=False, on_progress=lambda d, n: calls.append(d)
    )
    assert calls[0] == len(done)  # the finished runs were not redone
    ref = serial.runs  # type: ignore[attr-defined]
    pd.testing.assert_frame_equal(_stable(res.runs), _stable(ref))
    # the runs kept from before the kill are the very rows written then (not recomputed)
    kept = pd.read_parquet(done[0])
    row = res.runs[res.runs["run_id"] == kept["run_id"].iloc[0]]
    assert row["wall_s"].iloc[0] == kept["wall_s"].iloc[0]


_DYING = textwrap.dedent(
    """
    import os
    from pathlib import Path
    from roboloc.compare import run_one

    MARKER = Path(MARKER_PATH)

    def always(spec):
        if spec.replicate == 1:
            os._exit(3)
        return run_one(spec)

    def once(spec):
        if spec.replicate == 1 and not MARKER.exists():
            MARKER.write_text("died")
            os._exit(3)
        return run_one(spec)

    def mixed(spec):
        # ekf replicate 1 kills its worker once, ukf replicate 1 every time
        if spec.replicate == 1 and spec.config.filter == "ukf":
            os._exit(3)
        return once(spec) if spec.config.filter == "ekf" else run_one(spec)
    """
)


def test_a_dying_worker_is_retried_or_reported(
    serial: object, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    src = _DYING.replace("MARKER_PATH", repr(str(tmp_path / "marker")))
    (tmp_path / "dying_worker.py").write_text(src, encoding="utf-8")
    monkeypatch.syspath_prepend(str(tmp_path))
    import dying_worker  # type: ignore[import-not-found]

    camp = Campaign.from_axes(
        LAB, filters="ekf", sensors="uwb_range", seeds=2, duration=DURATION, n_boot=200
    )
    ref = serial.runs[serial.runs["filter"] == "ekf"].reset_index(drop=True)  # type: ignore[attr-defined]
    # dies once: retried, every run ok and equal to the serial rows
    res = run_campaign(camp, tmp_path / "a", workers=2, figures=False, _run_fn=dying_worker.once)
    assert (tmp_path / "marker").exists()
    pd.testing.assert_frame_equal(_stable(res.runs), _stable(ref))
    # dies every time: reported, the others kept
    res = run_campaign(camp, tmp_path / "b", workers=2, figures=False, _run_fn=dying_worker.always)
    bad = res.runs[res.runs["replicate"] == 1]
    assert list(bad["status"]) == ["worker_died"]
    assert "worker process died" in bad["reason"].iloc[0]
    good = res.runs[res.runs["replicate"] != 1].reset_index(drop=True)
    pd.testing.assert_frame_equal(
        _stable(good), _stable(ref[ref["replicate"] != 1].reset_index(drop=True))
    )
    assert res.summary["n_failed"].tolist() == [1]


def test_a_dying_dask_worker_is_retried_or_reported(
    serial: object, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A real LocalCluster of two worker processes; one run's worker process exits
    (os._exit) once, another's every time. The first is retried and equals the serial row,
    the second is reported worker_died with the reason, the others are all there and equal
    the serial rows. allowed-failures = 0: the scheduler gives up on a task at its first
    dead worker (so a bystander on the same worker is lost too, and must be retried)."""
    pytest.importorskip("distributed")
    import cloudpickle
    import dask

    src = _DYING.replace("MARKER_PATH", repr(str(tmp_path / "marker")))
    (tmp_path / "dying_worker_dask.py").write_text(src, encoding="utf-8")
    monkeypatch.syspath_prepend(str(tmp_path))
    import dying_worker_dask  # type: ignore[import-not-found]

    cloudpickle.register_pickle_by_value(dying_worker_dask)
    try:
        with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
            res = run_campaign(
                _campaign(), tmp_path / "c", executor="dask", workers=2, figures=False,
                _run_fn=dying_worker_dask.mixed,
            )  # fmt: skip
    finally:
        cloudpickle.unregister_pickle_by_value(dying_worker_dask)
    assert (tmp_path / "marker").exists()  # the ekf run did kill its worker once
    ref = serial.runs  # type: ignore[attr-defined]
    lost = (res.runs["filter"] == "ukf") & (res.runs["replicate"] == 1)
    bad = res.runs[lost]
    assert list(bad["status"]) == ["worker_died"]
    assert "worker process died" in bad["reason"].iloc[0]
    assert "KilledWorker" in bad["reason"].iloc[0]
    good = res.runs[~lost].reset_index(drop=True)
    want = ref[~((ref["filter"] == "ukf") & (ref["replicate"] == 1))].reset_index(drop=True)
    assert list(good["status"]) == ["ok"] * 3, list(good["reason"])
    pd.testing.assert_frame_equal(_stable(good), _stable(want))
    # every run has its row file; the summary counts the failure
    assert len(list((tmp_path / "c" / "runs").glob("*.parquet"))) == 4
    summ = res.summary.set_index("filter")
    assert summ.loc["ukf", "n_failed"] == 1 and summ.loc["ekf", "n_failed"] == 0


def _sql_blocks() -> list[str]:
    text = (ROOT / "docs" / "comparison.md").read_text(encoding="utf-8")
    return re.findall(r"```sql\n(.*?)```", text, flags=re.S)


def test_duckdb_queries_of_the_docs(serial: object, monkeypatch: pytest.MonkeyPatch) -> None:
    duckdb = pytest.importorskip("duckdb")
    q1, q2 = _sql_blocks()
    monkeypatch.chdir(serial.out_dir)  # type: ignore[attr-defined]
    runs = serial.runs  # type: ignore[attr-defined]
    ok = runs[runs["status"] == "ok"]
    got1 = duckdb.sql(q1).df()
    want1 = (
        ok.groupby(["filter", "sensors", "dims"])
        .agg(n=("rmse_m", "size"), rmse_mean=("rmse_m", "mean"))
        .reset_index()
        .sort_values(["dims", "filter", "sensors"])
    )
    assert list(got1["filter"]) == list(want1["filter"])
    np.testing.assert_allclose(got1["rmse_mean"], want1["rmse_mean"])
    np.testing.assert_array_equal(got1["n"], want1["n"])
    got2 = duckdb.sql(q2).df()
    e = ok[ok["filter"] == "ekf"].set_index("replicate")["rmse_m"]
    u = ok[ok["filter"] == "ukf"].set_index("replicate")["rmse_m"]
    assert got2["n"].tolist() == [2]
    np.testing.assert_allclose(got2["ukf_minus_ekf"], [(u - e).mean()])


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "roboloc.cli.main", *args], capture_output=True, text=True
    )


def test_cli_errors_are_one_line(tmp_path: Path) -> None:
    r = _cli("compare", str(LAB), "--out", str(tmp_path / "x"), "--filters", "ekf,kalman")
    assert r.returncode == 1
    lines = r.stderr.strip().splitlines()
    assert (
        len(lines) == 1
        and "unknown value 'kalman'; valid values: kf, ekf, ukf, grid, pf" in lines[0]
    )
    r = _cli("compare", str(LAB), "--out", str(tmp_path / "x"), "--filters", "kf", "--seeds", "1")
    assert r.returncode == 1 and "no configuration is applicable" in r.stderr
    assert not (tmp_path / "x").exists()
    r = _cli("compare", "--help")
    assert r.returncode == 0 and "Example: roboloc compare" in r.stdout
