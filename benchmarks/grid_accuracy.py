"""Accuracy of the grid filter on the shipped examples over seeds (issue 10, grid row).

Usage::

    python benchmarks/grid_accuracy.py [--work DIR] [--cases corridor,paper_lab,...]
                                       [--seeds 10] [--config run.toml] [--tag NAME]
                                       [--json out.json]

For every case and seed ``s`` it runs, exactly as a user would::

    roboloc simulate examples/<case>.toml --out WORK/<case>/L<s> --seed <s>   (reused)
    roboloc run WORK/<case>/L<s> --out WORK/<tag>/<case>/E<s> --filter grid [--config FILE]
    roboloc --json evaluate WORK/<tag>/<case>/E<s> --truth WORK/<case>/L<s>

and prints, per case, the mean over seeds of the RMSE (m), of RMSE / PCRLB (the true-model
bound that ``evaluate`` computes from the log's ``truth_model.json``) and of the fraction of
epochs whose NEES is inside its 95 % bounds (targets: <= 1.5 and >= 0.85). Each log is run in
its own dimension (``two_floor`` is 3-D). The runs go through ``subprocess`` so that nothing of
one run leaks into the next.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shlex
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["main", "run_one"]

logger = logging.getLogger("grid_accuracy")

HERE = Path(__file__).resolve().parent
EXAMPLES = HERE.parent / "examples"
CASES = ("corridor", "paper_lab", "self_navigation", "two_floor")
#: The command that runs roboloc (``--roboloc``, e.g. another checkout's entry point).
ROBOLOC = ["roboloc"]


def _sim(case: str, seed: int, work: Path) -> Path:
    out = work / case / f"L{seed}"
    if not (out / "meta.toml").exists():
        subprocess.run(
            [
                *ROBOLOC,
                *("simulate", str(EXAMPLES / f"{case}.toml"), "--out", str(out)),
                *("--seed", str(seed), "--overwrite"),
            ],
            check=True,
            capture_output=True,
        )
    return out


def run_one(case: str, seed: int, work: Path, tag: str, config: Path | None) -> dict[str, Any]:
    """Simulate (or reuse), run the grid filter and evaluate one seed; the metrics dict."""
    log_dir = _sim(case, seed, work)
    est = work / tag / case / f"E{seed}"
    cmd = [*ROBOLOC, "run", str(log_dir), "--out", str(est), "--filter", "grid", "--overwrite"]
    if config is not None:
        cmd += ["--config", str(config)]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        return {"error": (r.stderr.strip().splitlines() or ["?"])[-1]}
    ev = subprocess.run(
        [*ROBOLOC, "--json", "evaluate", str(est), "--truth", str(log_dir), "--overwrite"],
        capture_output=True,
        text=True,
    )
    if ev.returncode != 0:
        return {"error": (ev.stderr.strip().splitlines() or ["?"])[-1]}
    m = json.loads(ev.stdout)["metrics"]
    return {
        "rmse_m": m["rmse_m"],
        "rmse_over_pcrlb": m["rmse_over_pcrlb"],
        "nees_in_bounds_frac": m["nees_in_bounds_frac"],
        "runtime_s": m["runtime_s"],
    }


def main(argv: list[str] | None = None) -> int:
    """Command-line entry (see the module docstring)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "roboloc_gridacc")
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--config", type=Path, default=None)
    ap.add_argument("--tag", default="default")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--roboloc", default="roboloc", help="command prefix that runs roboloc")
    args = ap.parse_args(argv)
    ROBOLOC[:] = shlex.split(args.roboloc)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    rows: dict[str, list[dict[str, Any]]] = {}
    for case in [c.strip() for c in args.cases.split(",") if c.strip()]:
        rows[case] = []
        for s in range(args.seeds):
            r = run_one(case, s, args.work, args.tag, args.config)
            r["seed"] = s
            rows[case].append(r)
            logger.debug("%s seed %d: %s", case, s, r)
        ok = [r for r in rows[case] if "error" not in r]
        bad = [r for r in rows[case] if "error" in r]
        if ok:
            logger.info(
                "%-16s %2d seeds: RMSE %.3f m  RMSE/PCRLB %.2f  NEES in bounds %.2f  (%d failed)",
                case,
                len(ok),
                float(np.mean([r["rmse_m"] for r in ok])),
                float(np.mean([r["rmse_over_pcrlb"] for r in ok])),
                float(np.mean([r["nees_in_bounds_frac"] for r in ok])),
                len(bad),
            )
        for r in bad:
            logger.info("%-16s seed %d failed: %s", case, r["seed"], r["error"])
    logger.info("load average %s", " ".join(f"{v:.1f}" for v in os.getloadavg()))
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
