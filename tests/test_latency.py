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


def test_streamed_late_fixes_are_applied_at_their_true_time():
    """The same late-stamped fixes streamed row by row in arrival order through the compiled
    engine: each fix is moved back by the configured latency and inserted within the
    reordering window (oracle: the offline reference run on the fixes stamped at their true
    time; the epochs equal to the bit, the positions to 1e-9)."""
    from roboloc.online import StreamSession

    log = simulate(load_scenario(REPO / "examples" / "paper_lab.toml"), 2)
    late, t_max = 0.35, 40.0
    tables = {k: v[v["t"] <= t_max].reset_index(drop=True) for k, v in log.tables.items()}
    on_time_log = dataclasses.replace(log, tables=tables)
    qr = tables["qr"].copy()
    qr["t"] = qr["t"] + late
    rows = []
    for name, df in (("uwb_range", tables["uwb_range"]), ("qr", qr)):
        for r in df.to_dict("records"):
            r = {k: (float(v) if isinstance(v, np.floating) else v) for k, v in r.items()}
            r = {k: v for k, v in r.items() if not (isinstance(v, float) and np.isnan(v))}
            rows.append({**r, "table": name})
    rows.sort(key=lambda r: r["t"])  # arrival order: each fix 0.35 s after its time
    base = {"filter": "ekf", "sensors": ["uwb_range", "qr"]}
    cfg = RunConfig.from_dict({**base, "sensor": {"qr": {"latency": late}}})
    s = StreamSession(log, cfg, window_s=0.5, warmup_s=1.0)
    out = s.run(rows)
    assert s.engine == "compiled", s.engine_reason
    assert s.counts.reordered >= 10 and s.counts.dropped_late == 0
    ref = localize(on_time_log, RunConfig.from_dict({**base, "backend": "reference"}))
    # the offline run of the same late-stamped fixes: the stream's epoch times, to the bit
    late_log = dataclasses.replace(on_time_log, tables={**tables, "qr": qr})
    ref_late = localize(late_log, RunConfig.from_dict({**cfg.to_dict(), "backend": "reference"}))
    last: dict[float, np.ndarray] = {}
    for e in out:
        last[e.t] = e.position
    t = np.array(sorted(last))
    # a late fix's estimate is reported at the newest time after the replay, so the epochs of
    # the reordered fixes are the only ones without an estimate of their own
    assert set(t) <= set(ref_late.t.tolist())
    missing = set(ref_late.t.tolist()) - set(t)
    assert 1 <= len(missing) <= s.counts.reordered
    assert missing <= set((qr["t"] - late).tolist())
    # (an estimate given before a fix arrived is of course without it: only the newest one
    # has seen every fix)
    assert t[-1] == ref_late.t[-1] == ref.t[-1]
    np.testing.assert_allclose(last[t[-1]], ref_late.position[-1], rtol=0, atol=1e-9)
    np.testing.assert_allclose(last[t[-1]], ref.position[-1], rtol=0, atol=1e-9)
