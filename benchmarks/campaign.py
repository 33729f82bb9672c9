"""Throughput of ``roboloc compare``: local executor vs serial, Dask overhead, paper campaign.

Usage::

    python benchmarks/campaign.py                  # serial vs local (2 workers) vs Dask
    python benchmarks/campaign.py --seeds 8 --workers 2 --paper-seeds 1
    python benchmarks/campaign.py --json bench-campaign.json

Measures, on one fixed small campaign (the paper lab, EKF and UKF on UWB ranges and on
IMU + UWB, ``--seeds`` replicates):

* wall time and runs / min of the serial executor (``workers = 1``, in this process) and of
  the local process pool (``--workers``), and the speed-up (target >= 1.8x on 2 cores);
  the pool's time includes starting its worker processes (imports, numba cache loads), so
  it is split from the completion times: the **start-up** (first completion minus the
  median run's wall time: what the pool spent before its first run began) and the
  **steady-state** throughput (runs completed per second between the first and the last
  completion), and the speed-up they predict for ``--predict`` runs (80):
  ``serial_per_run * N / (start_up + N / steady)``;
* ``--no-preload``: the same without the fork server's preloaded imports
  (:data:`roboloc.compare.runner.WORKER_PRELOAD`), i.e. each worker importing roboloc,
  numba, scipy and pandas itself (the start-up that preloading removes);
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
    wall, n, _ = _timed_split(campaign, out, **kw)
    return wall, n


def _timed_split(campaign: Any, out: Path, **kw: Any) -> tuple[float, int, dict[str, float]]:
    """Wall time, runs, and the start-up / steady-state split of the completion times."""
    from roboloc.compare import run_campaign

    if out.exists():
        shutil.rmtree(out)
    stamps: list[float] = []
    t0 = time.perf_counter()
    res = run_campaign(
        campaign, out, figures=False, on_progress=lambda d, n: stamps.append(time.perf_counter()),
        **kw,
    )  # fmt: skip
    wall = time.perf_counter() - t0
    done = [t - t0 for t in stamps[1:]]  # stamps[0]: the (0, n) call before any run
    run_wall = float(res.runs["wall_s"].median())
    split: dict[str, float] = {"median_run_wall_s": run_wall}
    if len(done) >= 3:
        split["start_up_s"] = max(done[0] - run_wall, 0.0)
        split["steady_runs_per_s"] = (len(done) - 1) / (done[-1] - done[0])
    return wall, len(res.runs), split


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=6, help="replicates of the small campaign (6)")
    ap.add_argument("--workers", type=int, default=2, help="local / Dask workers (2)")
    ap.add_argument("--no-dask", action="store_true", help="skip the Dask measurement")
    ap.add_argument(
        "--paper-seeds", type=int, default=0, help="also run the paper campaign with N seeds"
    )
    ap.add_argument("--json", type=Path, default=None, help="write the numbers here")
    ap.add_argument("--predict", type=int, default=80, help="runs of the predicted speed-up")
    ap.add_argument("--no-preload", action="store_true", help="workers import everything")
    ap.add_argument("--no-serial", action="store_true", help="skip serial (give --serial-per-run)")
    ap.add_argument("--serial-per-run", type=float, default=None, help="s per serial run")
    args = ap.parse_args(argv)
    if args.no_preload:
        import roboloc.compare.runner as runner

        runner.WORKER_PRELOAD = ()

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
        if args.no_serial:
            t_serial = float(args.serial_per_run) * n
        else:
            t_serial, _ = _timed(camp, tmp / "serial", workers=1)
        out["serial_s"] = t_serial
        out["serial_per_run_s"] = t_serial / n
        print(f"serial:          {t_serial:7.1f} s  {60 * n / t_serial:6.1f} runs/min", flush=True)
        print(f"  load average {_load()}", flush=True)
        t_local, _, split = _timed_split(camp, tmp / "local", workers=args.workers)
        out["local_s"] = t_local
        out["speedup"] = t_serial / t_local
        out["preload"] = not args.no_preload
        out.update({f"local_{k}": v for k, v in split.items()})
        print(
            f"local x{args.workers}:       {t_local:7.1f} s  {60 * n / t_local:6.1f} runs/min  "
            f"speed-up {t_serial / t_local:.2f}x",
            flush=True,
        )
        if "steady_runs_per_s" in split:
            per = t_serial / n
            steady = split["steady_runs_per_s"]
            big = args.predict
            pred = per * big / (split["start_up_s"] + big / steady)
            out.update(steady_speedup=steady * per, predicted_runs=big, predicted_speedup=pred)
            print(
                f"  start-up {split['start_up_s']:.1f} s (before the first run began), steady "
                f"{60 * steady:.1f} runs/min = {steady * per:.2f}x serial; predicted for "
                f"{big} runs: {pred:.2f}x",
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
