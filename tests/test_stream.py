"""roboloc.online and `roboloc stream`: the streaming session equals the offline run on the
same rows (the oracle is `localize` with the reference engine), reorders within its window,
drops and counts what is older, and survives any malformed line."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import REPO
from roboloc.core.stream import tie_rank
from roboloc.errors import DataError
from roboloc.io import read_log
from roboloc.online import StreamSession, parse_row
from roboloc.pipeline import RunConfig, localize
from roboloc.sim import load_scenario, simulate

pytestmark = pytest.mark.xdist_group("stream")

TABLES = ("uwb_range", "qr")


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    from roboloc.io.log import write_log

    log = simulate(load_scenario(REPO / "examples" / "paper_lab.toml"), 2)
    path = tmp_path_factory.mktemp("stream") / "log"
    write_log(log, path)
    return read_log(path), path


def _rows(log, tables=TABLES, t_max=None):
    rows = []
    for name in tables:
        df = log.tables[name]
        for r in df.to_dict("records"):
            r = {k: (float(v) if isinstance(v, np.floating) else v) for k, v in r.items()}
            r["table"] = name
            if t_max is None or r["t"] <= t_max:
                rows.append(r)
    rows.sort(key=lambda r: (r["t"], tie_rank(r["table"])))  # the offline stream's order
    return rows


def _config():
    return RunConfig.load(
        overrides={"sensors": list(TABLES), "filter": "ekf", "backend": "reference"}
    )


def _last_per_time(estimates):
    last = {}
    for e in estimates:
        last[e.t] = e.position
    t = np.array(sorted(last))
    return t, np.array([last[x] for x in t])


@pytest.fixture(scope="module")
def in_order(lab):
    log, _ = lab
    s = StreamSession(log, _config(), window_s=0.0, warmup_s=1.0)
    return s, s.run(_rows(log))


def test_stream_equals_the_offline_run(lab, in_order):
    log, _ = lab
    session, out = in_order
    est = localize(log, _config())
    t, pos = _last_per_time(out)
    np.testing.assert_array_equal(t, est.t)  # every epoch of the offline run, no other
    np.testing.assert_allclose(pos, est.position, rtol=0, atol=1e-9)
    gated = sum(tr.n_gated for tr in est.traces.values())
    assert session.counts.gated == gated
    assert session.counts.accepted == sum(tr.t.shape[0] for tr in est.traces.values())
    assert session.counts.malformed == session.counts.dropped_late == 0


def test_rows_shuffled_within_the_window_give_the_in_order_answer(lab, in_order):
    log, _ = lab
    rows = _rows(log)
    rng = np.random.default_rng(5)
    # deliver each epoch (the rows of one time stamp, in their order: sequential EKF updates
    # of one epoch do not commute) up to 0.3 s late; the warm-up rows arrive in order
    times = np.unique([r["t"] for r in rows])
    lag = dict(
        zip(times, np.where(times < 1.5, 0.0, rng.uniform(0.0, 0.3, times.size)), strict=True)
    )
    order = np.argsort([r["t"] + lag[r["t"]] for r in rows], kind="stable")
    s = StreamSession(log, _config(), window_s=0.5, warmup_s=1.0)
    out = s.run([rows[i] for i in order])
    assert s.counts.reordered > 100 and s.counts.dropped_late == 0
    t_ref, p_ref = _last_per_time(in_order[1])
    # the estimate after the last row equals the in-order run's final estimate
    assert out[-1].t == t_ref[-1]
    np.testing.assert_allclose(out[-1].position, p_ref[-1], rtol=0, atol=1e-9)


def test_rows_older_than_the_window_are_dropped_and_counted(lab):
    log, _ = lab
    rows = _rows(log, t_max=20.0)
    late = dict(rows[300])  # re-sent 10 s after its time: beyond a 0.5 s window
    s = StreamSession(log, _config(), window_s=0.5, warmup_s=1.0)
    s.run([*rows, late])
    assert s.counts.dropped_late == 1


def test_a_delayed_qr_fix_is_applied_at_its_time(lab, in_order):
    log, _ = lab
    rows = _rows(log)
    qr = [i for i, r in enumerate(rows) if r["table"] == "qr" and r["t"] > 5.0]
    i = qr[0]
    delayed = rows[:i] + rows[i + 1 : i + 15] + [rows[i]] + rows[i + 15 :]
    span = rows[i + 14]["t"] - rows[i]["t"]
    assert 0.0 < span < 0.5
    s = StreamSession(log, _config(), window_s=0.5, warmup_s=1.0)
    out = s.run(delayed)
    assert s.counts.reordered >= 1
    np.testing.assert_allclose(out[-1].position, _last_per_time(in_order[1])[1][-1], atol=1e-9)


@pytest.mark.parametrize(
    ("row", "needle"),
    [
        ([1, 2], "JSON object"),
        ({"table": "gps", "t": 1.0}, "'table'"),
        ({"table": "uwb_range", "t": 1.0, "anchor_id": "A1"}, "range_m"),
        ({"table": "uwb_range", "t": "x", "anchor_id": "A1", "range_m": 2.0}, "'t'"),
        ({"table": "uwb_range", "t": 1.0, "anchor_id": "A1", "range_m": float("nan")}, "finite"),
        ({"table": "uwb_range", "t": 1.0, "anchor_id": "A1", "range_m": 2.0, "q": 1}, "'q'"),
    ],
)
def test_malformed_rows_are_refused_with_a_reason(row, needle):
    with pytest.raises(DataError, match=needle):
        parse_row(row)


def test_cli_stream_reports_bad_lines_and_never_dies(lab, tmp_path):
    log, path = lab
    rows = _rows(log, t_max=8.0)
    rng = np.random.default_rng(11)
    lines = [json.dumps(r) for r in rows]
    garbage = ["{", "null", "[]", '{"table": "uwb_range"}', "\x00\x01", '{"table": 3}', "1e999"]
    bad_at = sorted(rng.choice(np.arange(50, len(lines)), size=len(garbage), replace=False))
    for k, pos in enumerate(bad_at):
        lines.insert(pos + k, garbage[k])
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "roboloc.cli.main",
            "stream",
            "--setup",
            str(path),
            "--sensors",
            "uwb_range,qr",
            "--window",
            "0.5",
        ],
        input="\n".join(lines) + "\n",
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    reported = [ln for ln in proc.stderr.splitlines() if ln.startswith("roboloc: stdin line")]
    assert [int(ln.split()[3].rstrip(":")) for ln in reported] == [
        p + k + 1 for k, p in enumerate(bad_at)
    ]
    out = [json.loads(x) for x in proc.stdout.splitlines()]
    assert len(out) == len(rows)
    assert f"malformed {len(garbage)}" in proc.stderr.splitlines()[-1]
