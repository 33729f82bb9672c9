"""Time the product path's I/O and evaluation on the 10^6-range log (issue 9, Performance).

Usage::

    python benchmarks/product_io.py [--work DIR] [--filter ekf] [--skip run,evaluate]
                                    [--repeat 3] [--json out.json]

Steps, each in a fresh Python process so peak memory is that step's own:

1. ``roboloc simulate benchmarks/long_ranges.toml`` into ``WORK/log`` (once; reused when present),
2. ``read``: :func:`roboloc.io.read_log` on it, wall time inside the process (best of
   ``--repeat``) and the process's peak RSS,
3. ``run``: ``roboloc run WORK/log --filter F --out WORK/est`` wall time and peak RSS,
4. ``evaluate``: ``roboloc evaluate WORK/est --truth WORK/log`` wall time and peak RSS, then
   in one process the share of ``read_estimate`` and ``read_log`` in ``evaluate_estimate``.

CPU seconds (user + system of the child) are printed next to wall times: on a loaded machine
they are the steadier figure.

``--arrow-system-pool`` runs the ``run`` step with ``ARROW_DEFAULT_MEMORY_POOL=system`` in its
environment (pyarrow's C++ default pool is the system allocator from the start, so the pages
its mimalloc pool keeps after reading the log are not resident): what the command would
measure if it set that itself before pyarrow is imported.

Peak RSS comes from :func:`os.wait4` on the child (``ru_maxrss``, KiB on Linux). The targets
are those of issue 9: read <= 2 s, run <= 600 MB, evaluate <= 15 s and <= 1 GB. Times are on
a shared machine: read the load average printed with them.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

__all__ = ["main", "measure"]

logger = logging.getLogger("product_io")

HERE = Path(__file__).resolve().parent
SCENARIO = HERE / "long_ranges.toml"
TARGETS = {
    "read_s": 2.0,
    "run_peak_mb": 600.0,
    "evaluate_s": 15.0,
    "evaluate_peak_mb": 1000.0,
}

_BREAKDOWN_SNIPPET = """
import json, sys, time
from roboloc.io import read_log
from roboloc.io.estimate import read_estimate
from roboloc.eval.run import evaluate_estimate
out = {}
t0 = time.perf_counter(); c0 = time.process_time()
read_estimate(sys.argv[1])
out["read_estimate_s"] = time.perf_counter() - t0
out["read_estimate_cpu_s"] = time.process_time() - c0
t0 = time.perf_counter(); c0 = time.process_time()
read_log(sys.argv[2])
out["read_log_s"] = time.perf_counter() - t0
t0 = time.perf_counter(); c0 = time.process_time()
evaluate_estimate(sys.argv[1], sys.argv[2])
out["evaluate_estimate_s"] = time.perf_counter() - t0
out["evaluate_estimate_cpu_s"] = time.process_time() - c0
print(json.dumps(out))
"""

_READ_SNIPPET = """
import json, sys, time
from roboloc.io import read_log
best = float("inf")
for _ in range({repeat}):
    t0 = time.perf_counter()
    lg = read_log(sys.argv[1])
    best = min(best, time.perf_counter() - t0)
    n = sum(len(v) for v in lg.tables.values()) + len(lg.truth)
    del lg
print(json.dumps({{"seconds": best, "rows": n}}))
"""


def measure(cmd: list[str], env: dict[str, str] | None = None) -> dict[str, Any]:
    """Run ``cmd`` in a child process (``env``: extra environment variables); return wall
    seconds, stdout and stderr.

    Raises
    ------
    RuntimeError
        The command failed (its stderr tail is in the message).
    """
    t0 = time.perf_counter()
    full_env = None if env is None else {**os.environ, **env}
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=full_env
    )
    out, err = proc.communicate()
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}): {err[-2000:]}")
    return {"seconds": wall, "stdout": out, "stderr": err}


def _measure_isolated(cmd: list[str], env: dict[str, str] | None = None) -> dict[str, Any]:
    """Run ``cmd`` through a wrapper that reports the child's own ``ru_maxrss`` (``env``:
    extra environment variables for the child)."""
    wrapper = (
        "import json, os, subprocess, sys, time\n"
        "t0 = time.perf_counter()\n"
        "p = subprocess.Popen(sys.argv[1:], stdout=subprocess.PIPE)\n"
        "out = p.stdout.read()\n"
        "_, status, ru = os.wait4(p.pid, 0)\n"
        "wall = time.perf_counter() - t0\n"
        "rc = os.waitstatus_to_exitcode(status)\n"
        "print(json.dumps({'seconds': wall, 'maxrss_kb': ru.ru_maxrss, 'rc': rc,"
        " 'cpu_s': ru.ru_utime + ru.ru_stime, 'stdout': out.decode()}))\n"
        "sys.exit(rc)\n"
    )
    res = measure([sys.executable, "-c", wrapper, *cmd], env)
    info = json.loads(res["stdout"].strip().splitlines()[-1])
    info["peak_mb"] = info.pop("maxrss_kb") / 1024.0
    info["stderr"] = res["stderr"]
    return info


def _roboloc() -> list[str]:
    return [sys.executable, "-m", "roboloc.cli.main"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=Path("bench-out/product_io"))
    ap.add_argument("--filter", default="ekf", help="filter for roboloc run (default ekf)")
    ap.add_argument("--skip", default="", help="comma-separated steps to skip: run,evaluate")
    ap.add_argument("--repeat", type=int, default=3, help="read_log repetitions (best of)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None, help="write the figures here")
    ap.add_argument(
        "--arrow-system-pool",
        action="store_true",
        help="run `roboloc run` with ARROW_DEFAULT_MEMORY_POOL=system (default: unset)",
    )
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    skip = {s for s in args.skip.split(",") if s}
    work: Path = args.work
    work.mkdir(parents=True, exist_ok=True)
    log_dir, est_dir, metrics = work / "log", work / "est", work / "metrics.json"
    report: dict[str, Any] = {"load_avg": os.getloadavg(), "cpus": os.cpu_count()}

    if not (log_dir / "meta.toml").is_file():
        cmd = [*_roboloc(), "simulate", str(SCENARIO), "--out", str(log_dir)]
        res = _measure_isolated([*cmd, "--seed", str(args.seed)])
        logger.info("simulate: %.1f s, peak %.0f MB", res["seconds"], res["peak_mb"])
        report["simulate_s"] = res["seconds"]

    res = _measure_isolated(
        [sys.executable, "-c", _READ_SNIPPET.format(repeat=args.repeat), str(log_dir)]
    )
    inner = json.loads(res["stdout"].strip().splitlines()[-1])
    report["read_s"] = inner["seconds"]
    report["read_rows"] = inner["rows"]
    report["read_peak_mb"] = res["peak_mb"]
    report["read_cpu_s"] = res["cpu_s"]
    logger.info(
        "read_log: %.2f s (best of %d, %d rows), peak %.0f MB",
        inner["seconds"],
        args.repeat,
        inner["rows"],
        res["peak_mb"],
    )

    if "run" not in skip:
        cmd = [*_roboloc(), "run", str(log_dir), "--filter", args.filter]
        try:
            env = {"ARROW_DEFAULT_MEMORY_POOL": "system"} if args.arrow_system_pool else None
            report["run_env"] = env or {}
            res = _measure_isolated([*cmd, "--out", str(est_dir), "--overwrite"], env)
        except RuntimeError as exc:
            logger.error("roboloc run failed: %s", str(exc)[-600:])
            report["run_error"] = str(exc)[-600:]
        else:
            report["run_s"], report["run_peak_mb"] = res["seconds"], res["peak_mb"]
            report["run_cpu_s"] = res["cpu_s"]
            logger.info(
                "roboloc run (%s): %.1f s (cpu %.1f s), peak %.0f MB",
                args.filter,
                res["seconds"],
                res["cpu_s"],
                res["peak_mb"],
            )

    if "evaluate" not in skip:
        cmd = [*_roboloc(), "evaluate", str(est_dir), "--truth", str(log_dir)]
        try:
            res = _measure_isolated([*cmd, "--out", str(metrics), "--overwrite"])
        except RuntimeError as exc:
            logger.error("roboloc evaluate failed: %s", str(exc)[-600:])
            report["evaluate_error"] = str(exc)[-600:]
        else:
            report["evaluate_s"], report["evaluate_peak_mb"] = res["seconds"], res["peak_mb"]
            report["evaluate_cpu_s"] = res["cpu_s"]
            logger.info(
                "roboloc evaluate: %.1f s (cpu %.1f s), peak %.0f MB",
                res["seconds"],
                res["cpu_s"],
                res["peak_mb"],
            )
            snippet = [sys.executable, "-c", _BREAKDOWN_SNIPPET, str(est_dir), str(log_dir)]
            part = json.loads(_measure_isolated(snippet)["stdout"].strip().splitlines()[-1])
            report["evaluate_parts"] = part
            logger.info(
                "  of which read_estimate %.1f s (cpu %.1f s), read_log %.1f s; the whole "
                "evaluate_estimate in-process %.1f s (cpu %.1f s)",
                part["read_estimate_s"],
                part["read_estimate_cpu_s"],
                part["read_log_s"],
                part["evaluate_estimate_s"],
                part["evaluate_estimate_cpu_s"],
            )

    report["load_avg_after"] = os.getloadavg()
    report["targets"] = TARGETS
    report["met"] = {k: report[k] <= v for k, v in TARGETS.items() if k in report}
    logger.info("load average before %s, after %s", report["load_avg"], report["load_avg_after"])
    for k, ok in report["met"].items():
        logger.info(
            "  %-18s %8.2f  target <= %-7g %s", k, report[k], TARGETS[k], "met" if ok else "NOT met"
        )
    if args.json is not None:
        args.json.write_text(json.dumps(report, indent=2, sort_keys=True) + "\n")
    return 0


def res_pair(res: dict[str, Any]) -> tuple[float, float]:
    """``(seconds, peak_mb)`` of a measurement."""
    return float(res["seconds"]), float(res["peak_mb"])


if __name__ == "__main__":
    sys.exit(main())
