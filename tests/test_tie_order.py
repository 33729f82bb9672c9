"""Measurements that share a time stamp: the linear direct ones first (``build.TIE_RANK``).

Independent answers: the order is checked row by row against the rule; on two_floor's start
(seed 7: the four upper anchors read ~1 m long through the slab at t = 0) the first QR fix,
3 mm in x, y, z, must be accepted with a NIS inside the chi-square gate, and with the former
order (table order, ranges first) the same fix is gated, so the test fails without the rule.
The particle filter keeps table order (``build.tie_rank_for``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import roboloc.core.stream as stream_mod
from roboloc.core.chisq import ppf as chi2_ppf
from roboloc.io.log import read_log
from roboloc.pipeline import RunConfig, localize, plan_run
from roboloc.pipeline.build import merge_stream
from roboloc.sim import simulate_to_dir

EX = Path(__file__).resolve().parents[1] / "examples" / "two_floor.toml"


def test_ties_put_fixes_then_barometer_first_and_keep_table_order_otherwise() -> None:
    t_r = np.array([0.0, 0.0, 0.1, 0.2])
    parts = [
        (t_r, ["uwb_range/A", "uwb_range/B", "uwb_range/A", "uwb_range/B"], np.ones((4, 1))),
        (np.array([0.0, 0.15]), ["rssi/B1", "rssi/B1"], 2 * np.ones((2, 1))),
        (np.array([0.0, 0.1]), ["qr", "qr"], 3 * np.ones((2, 3))),
        (np.array([0.0, 0.1, 0.2]), ["baro"] * 3, 4 * np.ones((3, 1))),
    ]
    s = merge_stream(parts)
    got = [(float(m.t), m.sensor) for m in s]
    want = [
        (0.0, "qr"),
        (0.0, "baro"),
        (0.0, "uwb_range/A"),  # the others in table order, then row order
        (0.0, "uwb_range/B"),
        (0.0, "rssi/B1"),
        (0.1, "qr"),
        (0.1, "baro"),
        (0.1, "uwb_range/A"),
        (0.15, "rssi/B1"),
        (0.2, "baro"),
        (0.2, "uwb_range/B"),
    ]
    assert got == want
    # the values travel with their rows
    z0 = {m.sensor: float(np.asarray(m.z)[0]) for m in s if float(m.t) == 0.0}
    assert z0 == {"qr": 3.0, "baro": 4.0, "uwb_range/A": 1.0, "uwb_range/B": 1.0, "rssi/B1": 2.0}


@pytest.fixture(scope="module")
def log_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return simulate_to_dir(EX, tmp_path_factory.mktemp("ties") / "log", seed=7)


def _first_fix(log_dir: Path) -> tuple[float, bool]:
    est = localize(log_dir, RunConfig.load(overrides={"filter": "ekf"}))
    tr = est.traces["qr"]
    return float(tr.nis[0]), bool(tr.accepted[0])


def test_the_start_fix_is_taken_before_the_same_epochs_ranges(log_dir: Path) -> None:
    nis, ok = _first_fix(log_dir)
    assert ok and nis <= chi2_ppf(0.999, 3), nis


def test_in_table_order_the_ranges_get_the_start_fix_gated(
    log_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(stream_mod, "TIE_RANK", {})  # what tie_ranks gives an EKF
    nis, ok = _first_fix(log_dir)
    assert not ok and nis > chi2_ppf(0.999, 3), nis


def test_the_particle_filter_keeps_table_order(log_dir: Path) -> None:
    # measured the other way it lost (build.tie_rank_for); its stream has the ranges of t = 0
    # before the fix, the EKF's the fix first
    lg = read_log(log_dir)
    first = {}
    for f in ("ekf", "pf"):
        s = plan_run(lg, RunConfig.load(overrides={"filter": f})).stream
        first[f] = [m.sensor.split("/")[0] for m in s if float(m.t) == 0.0]
    assert first["ekf"][:2] == ["qr", "baro"] and set(first["ekf"][2:]) >= {"uwb_range"}
    assert first["pf"].index("uwb_range") < first["pf"].index("qr") < first["pf"].index("baro")
