"""Latency and soak of the streaming session (issue 13, item 4): what `roboloc stream` costs.

Usage::

    python benchmarks/stream.py [--n 1000000] [--scenario benchmarks/long_ranges.toml]
                                [--filter ekf] [--json out.json]

Simulates the scenario (the 10^6-range log by default: 4 anchors at 10 Hz, 2-D), then feeds
its first ``--n`` range rows one at a time to :class:`roboloc.online.StreamSession` (the code
behind `roboloc stream`, without the JSON parsing) and reports:

* latency: wall time per row (median, 99th percentile, max of per-row times) and the mean,
  and the mean CPU time of the process per row (what the mean would be on an idle core: on a
  loaded machine a row that waits for the processor carries the wait in its wall time);
* memory: the process's RSS sampled every 10 % of the rows (flat = no growth with n);
* consistency: the fraction of position NEES values (against truth) inside the two-sided
  95 % chi-square interval, per tenth of the run (bounded in time = no tenth collapses).

The target of issue 13 is <= 50 us per measurement on 2 cores. Times are on a shared machine:
the load average and ``uptime`` are printed with them. ``--backend reference`` times the
Python steps (the path of filters without a compiled form) instead of the compiled step.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import time
from pathlib import Path

import numpy as np
from scipy import stats

from roboloc.online import StreamSession
from roboloc.pipeline import RunConfig
from roboloc.sim import load_scenario, simulate

__all__ = ["main"]

REPO = Path(__file__).resolve().parents[1]


def _rss_mb() -> float:
    with open("/proc/self/status", encoding="ascii") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def _uptime() -> str:
    """``uptime``'s line (machine load while the benchmark ran), or empty."""
    import subprocess

    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--scenario", default=str(REPO / "benchmarks" / "long_ranges.toml"))
    ap.add_argument("--filter", default="ekf")
    ap.add_argument("--json", default=None)
    ap.add_argument("--backend", default="auto", help="auto (compiled step) or reference")
    a = ap.parse_args(argv)
    wall0 = time.perf_counter()
    log = simulate(load_scenario(a.scenario), 0)
    df = log.tables["uwb_range"]
    n = min(a.n, len(df))
    t, ids, r = (
        df["t"].to_numpy()[:n],
        df["anchor_id"].astype(str).tolist()[:n],
        df["range_m"].to_numpy()[:n],
    )
    truth = log.truth
    cfg = RunConfig.load(
        overrides={"sensors": ["uwb_range"], "filter": a.filter, "backend": a.backend}
    )
    session = StreamSession(log, cfg, window_s=0.5, warmup_s=1.0)
    per_row = np.empty(n)
    cpu = 0.0  # CPU time of the process inside feed (s): the mean without the machine's load
    rss = []
    nees = np.full(n, np.nan)
    tt, tx, ty = (truth[c].to_numpy() for c in ("t", "x", "y"))
    step = max(n // 10, 1)
    for k in range(n):
        row = {"table": "uwb_range", "t": float(t[k]), "anchor_id": ids[k], "range_m": float(r[k])}
        c0 = time.process_time()
        t0 = time.perf_counter()
        out = session.feed(row)
        per_row[k] = time.perf_counter() - t0
        cpu += time.process_time() - c0
        if out:
            e = out[-1]
            j = int(np.clip(np.searchsorted(tt, e.t), 0, tt.size - 1))
            if tt[j] == e.t:
                err = e.position - np.array([tx[j], ty[j]])
                with contextlib.suppress(np.linalg.LinAlgError):
                    nees[k] = float(err @ np.linalg.solve(e.position_cov, err))
        if k % step == 0:
            rss.append((k, _rss_mb()))
    lo, hi = stats.chi2.ppf([0.025, 0.975], 2)
    tenths = []
    for part in np.array_split(nees, 10):
        v = part[np.isfinite(part)]
        tenths.append(float(np.mean((v >= lo) & (v <= hi))) if v.size else float("nan"))
    report = {
        "n_rows": n,
        "filter": a.filter,
        "engine": session.engine,
        "engine_reason": session.engine_reason,
        "load_average": os.getloadavg(),
        "uptime": _uptime(),
        "latency_us": {
            "mean": float(per_row.mean() * 1e6),
            "median": float(np.median(per_row) * 1e6),
            "p99": float(np.percentile(per_row, 99) * 1e6),
            "max": float(per_row.max() * 1e6),
            "cpu_mean": float(cpu / n * 1e6),
        },
        "rss_mb": rss,
        "nees_in_95_per_tenth": tenths,
        "counts": session.counts.as_dict(),
        "implausible_by_rule": dict(session.implausible),
        "wall_s": time.perf_counter() - wall0,
    }
    print(json.dumps(report, indent=2))
    if a.json:
        Path(a.json).write_text(json.dumps(report, indent=2))
    return report


if __name__ == "__main__":
    main()
