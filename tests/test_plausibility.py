"""Plausibility rules (roboloc.pipeline.plausibility, docs/bad_input.md).

Each defect test plants a known defect in a clean simulated log and checks that the rule
finds it, names it, and drops exactly the planted rows (counted by the test from what it
changed, independently of the rule); the false-positive tests check that clean simulated logs
of every shipped example trigger nothing.
"""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from roboloc.errors import ConfigError, DataError
from roboloc.io.log import Log
from roboloc.pipeline.config import RunConfig
from roboloc.pipeline.localize import plan_run
from roboloc.pipeline.plausibility import (
    RULES,
    STUCK_MIN_READINGS,
    check_log,
)
from roboloc.sim import load_scenario, simulate

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
EXAMPLE_NAMES = sorted(  # every shipped scenario (campaign files have no [trajectory])
    p.stem for p in EXAMPLES.glob("*.toml") if "trajectory" in tomllib.loads(p.read_text("utf-8"))
)


@pytest.fixture(scope="module")
def clean() -> dict[str, Log]:
    return {e: simulate(load_scenario(EXAMPLES / f"{e}.toml"), 0) for e in EXAMPLE_NAMES}


def _copy(log: Log) -> Log:
    return Log(
        meta=copy.deepcopy(log.meta),
        anchors=log.anchors.copy(),
        truth=log.truth.copy(),
        tables={k: v.copy() for k, v in log.tables.items()},
    )


def _check(log: Log, **kw: object) -> tuple[Log, object]:
    kw.setdefault("dims", int(log.meta.get("dims", 2)))
    kw.setdefault("tag_height", float(log.meta.get("tag_height", 0.0)))
    return check_log(log, **kw)  # type: ignore[arg-type]


# ---- false positives ------------------------------------------------------------------------


@pytest.mark.parametrize("name", EXAMPLE_NAMES)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_clean_examples_trigger_nothing(name: str, seed: int, clean: dict[str, Log]) -> None:
    log = clean[name] if seed == 0 else simulate(load_scenario(EXAMPLES / f"{name}.toml"), seed)
    out, rep = _check(log)
    assert rep.findings == (), rep.warnings
    assert out is log  # untouched


def test_clean_run_records_zero_counts(clean: dict[str, Log]) -> None:
    plan = plan_run(clean["paper_lab"], RunConfig.load())
    p = plan.resolved["plausibility"]
    assert p["n_dropped"] == 0 and p["warnings"] == [] and p["policy"] == "drop"
    assert set(p["dropped"]) == set(RULES)


# ---- one test per rule ---------------------------------------------------------------------


def test_negative_range_dropped_and_counted(clean: dict[str, Log]) -> None:
    log = _copy(clean["paper_lab"])
    r = log.tables["uwb_range"]
    rows = [10, 11, 500, 1200, 2399]
    r.loc[rows, "range_m"] = -0.25
    out, rep = _check(log)
    assert [f.rule for f in rep.findings] == ["negative_range"]
    assert rep.counts()["negative_range"] == len(rows) == rep.n_dropped
    assert "row 12" in rep.findings[0].message  # first planted row, header = row 1
    expected = r.drop(index=rows).reset_index(drop=True)
    pd.testing.assert_frame_equal(out.tables["uwb_range"], expected)
    with pytest.raises(DataError, match=r"negative range.*row 12.*on_implausible"):
        _check(log, policy="raise")


def test_range_beyond_reach(clean: dict[str, Log]) -> None:
    log = _copy(clean["corridor"])
    rows = [3, 77, 4000]
    log.tables["uwb_range"].loc[rows, "range_m"] = 250.0  # corridor anchors span ~28 m
    out, rep = _check(log)
    assert rep.counts()["range_beyond_reach"] == 3 == rep.n_dropped
    assert len(out.tables["uwb_range"]) == len(log.tables["uwb_range"]) - 3
    assert "beyond the anchors' reach" in rep.findings[0].message


def test_ranges_in_millimetres_drop_the_table(clean: dict[str, Log]) -> None:
    log = _copy(clean["paper_lab"])
    log.tables["uwb_range"]["range_m"] *= 1000.0
    out, rep = _check(log)
    assert [f.rule for f in rep.findings] == ["range_units"]
    assert rep.n_dropped == len(log.tables["uwb_range"])
    assert "millimetres" in rep.findings[0].message
    assert "uwb_range" not in out.tables and rep.tables_dropped == ("uwb_range",)
    assert "uwb_tdoa" in out.tables  # the other tables carry on


def test_only_implausible_measurements_refused(clean: dict[str, Log]) -> None:
    log = _copy(clean["paper_lab"])
    log.tables["uwb_range"]["range_m"] *= 1000.0
    with pytest.raises(DataError, match="every measurement of the log is implausible"):
        _check(log, tables=["uwb_range"])


def test_anchors_in_millimetres(clean: dict[str, Log]) -> None:
    log = _copy(clean["corridor"])
    for c in ("x", "y", "z"):
        log.anchors[c] = log.anchors[c] * 1000.0
    _, rep = _check(log)
    assert rep.findings[0].rule == "range_units"
    assert "anchors.csv in millimetres" in rep.findings[0].message


def test_timestamps_in_milliseconds_against_stated_rate(clean: dict[str, Log]) -> None:
    log = _copy(clean["corridor"])
    for name in ("uwb_range", "odometry"):
        log.tables[name]["t"] *= 1000.0
    out, rep = _check(log)
    found = {f.table for f in rep.findings if f.rule == "time_units"}
    assert found == {"uwb_range", "odometry"}  # wheels (on seconds) and its QR fixes stay
    assert all("milliseconds" in f.message for f in rep.findings)
    assert rep.counts()["time_units"] == sum(len(log.tables[n]) for n in found)
    assert {"wheels", "qr"} <= set(out.tables)


def test_one_millisecond_clock_takes_the_qr_fixes_too(clean: dict[str, Log]) -> None:
    log = _copy(clean["corridor"])
    for name in ("uwb_range", "odometry", "wheels"):
        log.tables[name]["t"] *= 1000.0
    with pytest.raises(DataError, match="every measurement of the log is implausible"):
        _check(log)


def test_timestamps_in_milliseconds_without_stated_rate(clean: dict[str, Log]) -> None:
    log = _copy(clean["paper_lab"])
    del log.meta["sensors"]
    log.tables["imu"]["t"] *= 1000.0  # 100 Hz -> 10 "s" apart: above 1 s for a control
    log.tables["uwb_range"]["t"] *= 1000.0  # 10 Hz -> 100 "s": above 60 s
    _, rep = _check(log)
    assert {f.table for f in rep.findings if f.rule == "time_units"} == {"imu", "uwb_range"}
    clean_log = _copy(clean["paper_lab"])
    del clean_log.meta["sensors"]
    assert _check(clean_log)[1].findings == ()


def test_stuck_range_stream(clean: dict[str, Log]) -> None:
    log = _copy(clean["corridor"])
    r = log.tables["uwb_range"]
    idx = np.flatnonzero((r["anchor_id"] == "S2").to_numpy())[100:130]  # 30 readings, ~3 s
    r.loc[idx, "range_m"] = 7.5
    out, rep = _check(log)
    assert [f.rule for f in rep.findings] == ["stuck_sensor"]
    assert rep.n_dropped == len(idx) - 1  # the first reading of the run is kept
    assert "'S2'" in rep.findings[0].message
    kept = out.tables["uwb_range"]
    assert int(((kept["anchor_id"] == "S2") & (kept["range_m"] == 7.5)).sum()) == 1


def test_stuck_below_the_window_is_kept(clean: dict[str, Log]) -> None:
    log = _copy(clean["corridor"])
    r = log.tables["uwb_range"]
    idx = np.flatnonzero((r["anchor_id"] == "S2").to_numpy())[100 : 100 + STUCK_MIN_READINGS - 1]
    r.loc[idx, "range_m"] = 7.5
    assert _check(log)[1].findings == ()


def test_stuck_imu(clean: dict[str, Log]) -> None:
    log = _copy(clean["paper_lab"])
    imu = log.tables["imu"]
    cols = ["ax", "ay", "az", "gx", "gy", "gz"]
    imu.loc[2000:2299, cols] = imu.loc[2000, cols].to_numpy()  # 300 samples = 3 s at 100 Hz
    _, rep = _check(log)
    assert [f.rule for f in rep.findings] == ["stuck_sensor"]
    assert rep.n_dropped == 299


def test_anchor_with_wrong_position(clean: dict[str, Log]) -> None:
    log = _copy(clean["corridor"])
    a = log.anchors
    a.loc[a["anchor_id"] == "N2", "x"] += 4.0  # surveyed 4 m off
    out, rep = _check(log)
    assert [f.rule for f in rep.findings] == ["anchor_inconsistent"]
    assert "'N2'" in rep.findings[0].message
    n_n2 = int((log.tables["uwb_range"]["anchor_id"] == "N2").sum())
    assert rep.n_dropped == n_n2
    assert "N2" not in set(out.tables["uwb_range"]["anchor_id"])


def test_swapped_anchor_ids(clean: dict[str, Log]) -> None:
    log = _copy(clean["corridor"])
    a = log.anchors
    i, j = a.index[a["anchor_id"] == "S2"][0], a.index[a["anchor_id"] == "N3"][0]
    a.loc[[i, j], "anchor_id"] = ["N3", "S2"]  # ids swapped in anchors.csv
    _, rep = _check(log)
    flagged = {f.message.split("anchor ")[1].split(":")[0] for f in rep.findings}
    assert {f.rule for f in rep.findings} == {"anchor_inconsistent"}
    assert flagged == {"'S2'", "'N3'"}


def test_anchor_wrong_in_a_3d_log(clean: dict[str, Log]) -> None:
    log = _copy(clean["two_floor"])
    a = log.anchors
    a.loc[a["anchor_id"] == "G3", "y"] -= 3.0
    _, rep = _check(log)
    assert [f.rule for f in rep.findings] == ["anchor_inconsistent"]
    assert "'G3'" in rep.findings[0].message


def test_tdoa_beyond_baseline(clean: dict[str, Log]) -> None:
    log = _copy(clean["paper_lab"])
    t = log.tables["uwb_tdoa"]
    t.loc[[5, 6], "tdoa_m"] = 40.0  # the lab's baselines are < 11 m
    _, rep = _check(log)
    assert rep.counts()["tdoa_beyond_baseline"] == 2 == rep.n_dropped


def test_policy_raise_through_the_config(clean: dict[str, Log]) -> None:
    log = _copy(clean["paper_lab"])
    log.tables["uwb_range"].loc[3, "range_m"] = -1.0
    cfg = RunConfig.from_dict({"on_implausible": "raise"})
    with pytest.raises(DataError, match="negative range"):
        plan_run(log, cfg)
    plan = plan_run(log, RunConfig.load())  # default: drop, counted for run.toml
    assert plan.resolved["plausibility"]["dropped"]["negative_range"] == 1
    assert plan.resolved["plausibility"]["warnings"]


def test_unknown_policy() -> None:
    with pytest.raises(ConfigError, match="on_implausible"):
        RunConfig.from_dict({"on_implausible": "ignore"})


def test_control_readings_beyond_physical_bounds(clean: dict[str, Log]) -> None:
    log = _copy(clean["corridor"])
    log.tables["odometry"].loc[[1, 40], "v"] = [1e308, -75.0]  # m/s
    log.tables["odometry"].loc[41, "omega"] = 51.0  # rad/s
    log2 = _copy(clean["paper_lab"])
    log2.tables["imu"].loc[300, "az"] = 2000.0  # m/s^2, 200 g
    log2.tables["imu"].loc[301, "gx"] = -101.0  # rad/s
    for lg, table, n, row in ((log, "odometry", 3, 3), (log2, "imu", 2, 302)):
        out, rep = _check(lg)
        assert [f.rule for f in rep.findings] == ["control_out_of_range"]
        assert rep.n_dropped == n and f"first row {row}" in rep.findings[0].message
        assert len(out.tables[table]) == len(lg.tables[table]) - n
