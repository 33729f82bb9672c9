"""Throughput of ``roboloc compare``: local executor vs serial, Dask overhead, paper campaign.

Usage::

    python benchmarks/campaign.py                  # serial vs local (2 workers) vs Dask
    python benchmarks/campaign.py --seeds 8 --workers 2 --paper-seeds 1
    python benchmarks/campaign.py --json bench-campaign.json

Measures, on one fixed small campaign (the paper lab, EKF and UKF on UWB ranges and on
IMU + UWB, ``--seeds`` replicates):

* wall time and runs / min of the serial executor (``workers = 1``, in this process) and of
  the local process pool (``--workers``), and the speed-up (target >= 1.8x on 2 cores);
  the pool's time includes starting its worker processes (imports, numba cache loads);
* the Dask executor on a LocalCluster of ``--workers`` single-threaded processes: the
  cluster start-up, and the per-run overhead against the local pool
  ``(wall_dask - wall_local) / runs``;
* with ``--paper-seeds N``, runs / min of ``examples/paper_campaign.toml`` with N seeds.

It prints the machine's load average before each measurement: on a shared machine the
numbers are only as good as the cores that were free. Not a test (no assertions).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def _load() -> str:
    try:
        return " ".join(f"{v:.1f}" for v in os.getloadavg())
    except OSError:  # pragma: no cover
        return "n/a"


def _timed(campaign: Any, out: Path, **kw: Any) -> tuple[float, int]:
    from roboloc.compare import run_campaign

    if out.exists():
        shutil.rmtree(out)
    t0 = time.perf_counter()
    res = run_campaign(campaign, out, figures=False, **kw)
    return time.perf_counter() - t0, len(res.runs)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=6, help="replicates of the small campaign (6)")
    ap.add_argument("--workers", type=int, default=2, help="local / Dask workers (2)")
    ap.add_argument("--no-dask", action="store_true", help="skip the Dask measurement")
    ap.add_argument(
        "--paper-seeds", type=int, default=0, help="also run the paper campaign with N seeds"
    )
    ap.add_argument("--json", type=Path, default=None, help="write the numbers here")
    args = ap.parse_args(argv)

    from roboloc.compare import Campaign, load_campaign, plan, run_one

    camp = Campaign.from_axes(
        ROOT / "examples" / "paper_lab.toml",
        filters="ekf,ukf",
        sensors="uwb_range,imu+uwb_range",
        seeds=args.seeds,
        name="bench",
    )
    n = len(plan(camp)[0])
    # warm this process (imports, numba cache) so serial is not charged for it
    run_one(plan(Campaign.from_axes(ROOT / "examples" / "paper_lab.toml", seeds=1))[0][0])
    tmp = Path(tempfile.mkdtemp(prefix="roboloc-bench-campaign-"))
    out: dict[str, Any] = {"runs": n, "workers": args.workers, "cpu_count": os.cpu_count()}
    try:
        print(f"small campaign: {n} runs; load average {_load()}", flush=True)
        t_serial, _ = _timed(camp, tmp / "serial", workers=1)
        out["serial_s"] = t_serial
        print(f"serial:          {t_serial:7.1f} s  {60 * n / t_serial:6.1f} runs/min", flush=True)
        print(f"  load average {_load()}", flush=True)
        t_local, _ = _timed(camp, tmp / "local", workers=args.workers)
        out["local_s"] = t_local
        out["speedup"] = t_serial / t_local
        print(
            f"local x{args.workers}:       {t_local:7.1f} s  {60 * n / t_local:6.1f} runs/min  "
            f"speed-up {t_serial / t_local:.2f}x",
            flush=True,
        )
        if not args.no_dask:
            from distributed import Client, LocalCluster

            print(f"  load average {_load()}", flush=True)
            t0 = time.perf_counter()
            cluster = LocalCluster(
                n_workers=args.workers, threads_per_worker=1, processes=True,
                dashboard_address=None,
            )  # fmt: skip
            client = Client(cluster)
            t_start = time.perf_counter() - t0
            try:
                t_dask, _ = _timed(
                    camp, tmp / "dask", executor="dask", scheduler=cluster.scheduler_address
                )
            finally:
                client.close()
                cluster.close()
            out.update(
                dask_cluster_start_s=t_start,
                dask_s=t_dask,
                dask_overhead_per_run_s=(t_dask - t_local) / n,
            )
            print(
                f"dask x{args.workers}:        {t_dask:7.1f} s  {60 * n / t_dask:6.1f} runs/min  "
                f"(cluster start {t_start:.1f} s; overhead vs local "
                f"{(t_dask - t_local) / n:+.2f} s/run)",
                flush=True,
            )
        if args.paper_seeds:
            paper = load_campaign(ROOT / "examples" / "paper_campaign.toml").with_axes(
                seeds=args.paper_seeds
            )
            print(f"  load average {_load()}", flush=True)
            t_p, n_p = _timed(paper, tmp / "paper", workers=args.workers)
            out.update(paper_runs=n_p, paper_s=t_p, paper_runs_per_min=60 * n_p / t_p)
            print(
                f"paper campaign ({args.paper_seeds} seed): {n_p} runs in {t_p:.1f} s = "
                f"{60 * n_p / t_p:.1f} runs/min",
                flush=True,
            )
        out["load_average_end"] = _load()
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if args.json:
        args.json.write_text(json.dumps(out, indent=2) + "\n", encoding="utf-8")
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
