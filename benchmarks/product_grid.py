"""Time the grid filter through the product path (issue 9, Performance: grid row).

Usage::

    python benchmarks/product_grid.py [--work DIR] [--cases two_floor,corridor]
                                      [--backends compiled,reference] [--repeat 2]
                                      [--resolution 0.1] [--cli] [--json out.json]

For each case the scenario is simulated once into ``WORK/<case>`` (``roboloc simulate
examples/<case>.toml``; reused when present); then the same log goes through
:func:`roboloc.pipeline.localize` with ``filter = "grid"`` (the log's dimension: 3-D for
``two_floor``, 2-D for ``corridor``; ``[grid] resolution``) once per backend:

* ``compiled``: the numba whole-run kernel (:mod:`roboloc.filters.backends.grid`),
* ``reference``: the GridFilter's own Python steps (support-box numpy code).

Per backend it prints the loop time (``Estimate.runtime_s``, best of ``--repeat``), the whole
``localize`` wall and CPU time (planning, prior, loop), the grid size and the largest
difference between the backends' filtered means (in cells). ``--cli`` also times ``roboloc
run`` end to end in a fresh process (imports, reading the log, writing the estimate). The
target is two_floor 3-D at 0.1 m, whole run <= 30 s (it took about 480 s before the grid
filter worked on the belief's support box). Times are on a shared machine: the load average
is printed with them, and CPU time is given next to wall time (the grid kernel is
single-threaded, so on a quiet machine wall ~ CPU; under load, CPU is the run's own cost).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["main", "run_case"]

logger = logging.getLogger("product_grid")

HERE = Path(__file__).resolve().parent
EXAMPLES = HERE.parent / "examples"
TARGET_S = {"two_floor": 30.0}


def _simulate(case: str, work: Path) -> Path:
    out = work / case
    if not (out / "meta.toml").exists():
        subprocess.run(
            ["roboloc", "simulate", str(EXAMPLES / f"{case}.toml"), "--out", str(out)],
            check=True,
            capture_output=True,
        )
    return out


def run_case(
    case: str, log_dir: Path, backends: list[str], repeat: int, resolution: float
) -> dict[str, Any]:
    """Localize ``log_dir`` with the grid filter on each backend; times and agreement."""
    from roboloc.io.log import read_log
    from roboloc.pipeline import RunConfig, localize

    log = read_log(log_dir)
    out: dict[str, Any] = {"case": case, "backends": {}}
    means: dict[str, np.ndarray] = {}
    for be in backends:
        cfg = RunConfig.load(
            overrides={"filter": "grid", "backend": be, "grid": {"resolution": resolution}}
        )
        best: dict[str, Any] = {}
        for _ in range(max(1, repeat)):
            w0, c0 = time.perf_counter(), time.process_time()
            est = localize(log, cfg)
            wall, cpu = time.perf_counter() - w0, time.process_time() - c0
            if not best or wall < best["localize_wall_s"]:
                best = {
                    "loop_s": float(est.runtime_s),
                    "localize_wall_s": wall,
                    "localize_cpu_s": cpu,
                    "backend_ran": str(est.result.backend),
                    "epochs": int(est.t.shape[0]),
                }
        grid = est.result.filter_name
        means[be] = np.asarray(est.mean)
        out["backends"][be] = best
        out["filter"] = grid
    cfg = RunConfig.load(overrides={"filter": "grid", "grid": {"resolution": resolution}})
    from roboloc.pipeline import plan_run

    g = plan_run(log, cfg).filt.grid
    out["grid_shape"] = list(g.shape)
    out["cells"] = int(g.n_cells)
    h = min(g.resolution)
    if len(means) >= 2:
        ref = next(iter(means.values()))
        out["max_mean_diff_cells"] = max(float(np.max(np.abs(m - ref))) / h for m in means.values())
    return out


def _cli_time(log_dir: Path, resolution: float) -> tuple[float, float]:
    """(wall, CPU) seconds of ``roboloc run`` in a fresh process."""
    with tempfile.TemporaryDirectory() as tmp:
        cfg = Path(tmp) / "run.toml"
        cfg.write_text(f'filter = "grid"\n\n[grid]\nresolution = {resolution}\n')
        r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        subprocess.run(
            ["roboloc", "run", str(log_dir), "--config", str(cfg), "--out", str(Path(tmp) / "e")],
            check=True,
            capture_output=True,
        )
        wall = time.perf_counter() - t0
        r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
        return wall, cpu


def main(argv: list[str] | None = None) -> int:
    """Command-line entry (see the module docstring)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "roboloc_grid")
    ap.add_argument("--cases", default="two_floor,corridor")
    ap.add_argument("--backends", default="compiled,reference")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--resolution", type=float, default=0.1)
    ap.add_argument("--cli", action="store_true", help="also time `roboloc run` end to end")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    args.work.mkdir(parents=True, exist_ok=True)
    rows = []
    for case in [c.strip() for c in args.cases.split(",") if c.strip()]:
        log_dir = _simulate(case, args.work)
        backends = [b.strip() for b in args.backends.split(",") if b.strip()]
        row = run_case(case, log_dir, backends, args.repeat, args.resolution)
        if args.cli:
            row["cli_wall_s"], row["cli_cpu_s"] = _cli_time(log_dir, args.resolution)
        row["load_avg"] = list(os.getloadavg())
        rows.append(row)
        logger.info(
            "%s: grid %s (%d cells), %d epochs, load %.1f",
            case,
            "x".join(map(str, row["grid_shape"])),
            row["cells"],
            next(iter(row["backends"].values()))["epochs"],
            row["load_avg"][0],
        )
        for be, r in row["backends"].items():
            logger.info(
                "  %-9s (ran %-9s) loop %7.3f s   localize wall %7.3f s  cpu %7.3f s",
                be,
                r["backend_ran"],
                r["loop_s"],
                r["localize_wall_s"],
                r["localize_cpu_s"],
            )
        if "max_mean_diff_cells" in row:
            logger.info(
                "  backends agree: max |mean difference| %.2e cells", row["max_mean_diff_cells"]
            )
        if "cli_wall_s" in row:
            logger.info(
                "  roboloc run (fresh process, auto backend): wall %.3f s  cpu %.3f s",
                row["cli_wall_s"],
                row["cli_cpu_s"],
            )
        if case in TARGET_S:
            best = min(r["localize_wall_s"] for r in row["backends"].values())
            cpu = min(r["localize_cpu_s"] for r in row["backends"].values())
            logger.info(
                "  target <= %.0f s: wall %s, CPU %s (load %.1f on %d cores)",
                TARGET_S[case],
                "met" if best <= TARGET_S[case] else "NOT met",
                "met" if cpu <= TARGET_S[case] else "NOT met",
                row["load_avg"][0],
                os.cpu_count() or 1,
            )
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
