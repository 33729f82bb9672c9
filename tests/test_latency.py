"""Late QR fixes: a fix stamped at arrival with a configured latency is applied where it
belongs (oracle: the same log with the fixes stamped at their true time and no latency)."""

from __future__ import annotations

import dataclasses

import numpy as np

from conftest import REPO
from roboloc.pipeline import RunConfig, localize
from roboloc.sim import load_scenario, simulate


def test_latency_shifted_fixes_equal_on_time_fixes():
    log = simulate(load_scenario(REPO / "examples" / "paper_lab.toml"), 2)
    late = 0.35
    tables = dict(log.tables)
    qr = tables["qr"].copy()
    qr["t"] = qr["t"] + late
    tables["qr"] = qr
    late_log = dataclasses.replace(log, tables=tables)
    base = {"filter": "ekf", "sensors": ["uwb_range", "qr"]}
    on_time = localize(log, RunConfig.from_dict(base))
    shifted = localize(late_log, RunConfig.from_dict({**base, "sensor": {"qr": {"latency": late}}}))
    ignored = localize(late_log, RunConfig.from_dict(base))
    np.testing.assert_allclose(shifted.mean[-1], on_time.mean[-1], atol=1e-9)
    assert not np.allclose(ignored.mean[-1], on_time.mean[-1], atol=1e-6)
