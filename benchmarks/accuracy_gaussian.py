"""EKF / UKF accuracy and consistency on the shipped examples against the true-model bound.

For every example x filter x seed: ``roboloc simulate examples/X.toml --seed N --out LOG``,
``roboloc run LOG --out EST --filter F`` (packaged defaults, plus ``--set`` overrides) and
``roboloc evaluate EST --truth LOG`` (the library calls of those commands, in one process);
the table is the mean over seeds of RMSE / PCRLB (the bound from the log's
``truth_model.json``), of the fraction of epochs whose NEES lies inside its two-sided 95 %
bounds, the position RMSE and the divergence / recovery events. ``two_floor`` runs in its own
dimension (3) and, with ``--dims 2 3``, also in 2-D.

Usage::

    python benchmarks/accuracy_gaussian.py --seeds 0 1 2 3 4 5 6 7 8 9 --out after.json
    python benchmarks/accuracy_gaussian.py --set sensor.uwb_range.robust=none --out off.json
    python benchmarks/accuracy_gaussian.py --table after.json     # markdown table of a file
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import tempfile
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from roboloc.eval.run import evaluate_estimate
from roboloc.io.estimate import write_estimate
from roboloc.pipeline import RunConfig, localize
from roboloc.sim import simulate_to_dir

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ("paper_lab", "corridor", "self_navigation", "two_floor")
KEYS = ("rmse_m", "pcrlb_rmse_m", "rmse_over_pcrlb", "nees_in_bounds_frac", "nees_mean")


def _parse_set(items: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for it in items:
        k, _, v = it.partition("=")
        out[k.strip()] = tomllib.loads(f"v = {v.strip()}")["v"]
    return out


def run_one(
    example: str, filt: str, seed: int, dims: int | None, ov: dict[str, Any], tmp: Path
) -> dict[str, Any]:
    log = tmp / f"{example}_{seed}"
    if not log.exists():
        simulate_to_dir(ROOT / "examples" / f"{example}.toml", log, seed)
    extra: dict[str, Any] = {"filter": filt}
    if dims is not None:
        extra["dims"] = dims
    cfg = RunConfig.load(overrides={**ov, **extra})
    est = localize(log, cfg)
    out = tmp / f"est_{example}_{filt}_{seed}"
    write_estimate(est, out, overwrite=True)
    m = evaluate_estimate(out, log, bound=True).metrics
    row = {k: float(m.get(k, math.nan)) for k in KEYS}
    ev = est.result.events if hasattr(est, "result") else getattr(est, "events", ())
    row["n_divergence"] = sum(1 for e in ev if e.kind == "divergence")
    row["n_recovery"] = sum(1 for e in ev if e.kind == "recovery")
    return row


def table(rows: list[dict[str, Any]]) -> str:
    out = [
        "| example | dims | filter | RMSE (m) | PCRLB (m) | RMSE / PCRLB | NEES in 95 % bounds "
        "| NEES mean | divergences | recoveries | seeds |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        out.append(
            f"| {r['example']} | {r['dims']} | {r['filter']} | {r['rmse_m']:.3f} | "
            f"{r['pcrlb_rmse_m']:.3f} | {r['rmse_over_pcrlb']:.2f} | "
            f"{r['nees_in_bounds_frac']:.3f} | {r['nees_mean']:.3g} | "
            f"{r['n_divergence']:.1f} | {r['n_recovery']:.1f} | {r['n_seeds']} |"
        )
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    ap.add_argument("--examples", nargs="+", default=list(EXAMPLES))
    ap.add_argument("--filters", nargs="+", default=["ekf", "ukf"])
    ap.add_argument("--dims", type=int, nargs="+", default=[3], help="two_floor dims")
    ap.add_argument("--set", action="append", default=[], help="dotted override KEY=VALUE")
    ap.add_argument("--out", type=Path, default=None, help="write the rows as JSON")
    ap.add_argument("--logs", type=Path, default=None, help="keep simulated logs here")
    ap.add_argument("--table", type=Path, default=None, help="print the table of a file")
    a = ap.parse_args(argv)
    if a.table is not None:
        print(table(json.loads(a.table.read_text())["rows"]))
        return 0
    logging.basicConfig(level=logging.ERROR)
    ov = _parse_set(a.set)
    rows = []
    with tempfile.TemporaryDirectory() as td:
        tmp = a.logs or Path(td)
        tmp.mkdir(parents=True, exist_ok=True)
        for ex in a.examples:
            for d in a.dims if ex == "two_floor" else [None]:
                for f in a.filters:
                    per = []
                    for s in a.seeds:
                        try:
                            per.append(run_one(ex, f, s, d, ov, tmp))
                        except Exception as exc:  # a failed run is a table entry
                            print(
                                f"{ex} {f} seed {s}: {type(exc).__name__}: {exc}", file=sys.stderr
                            )
                    row: dict[str, Any] = {
                        "example": ex,
                        "dims": d if d is not None else 2,
                        "filter": f,
                        "n_seeds": len(per),
                        "per_seed": per,
                    }
                    for k in (*KEYS, "n_divergence", "n_recovery"):
                        row[k] = float(np.mean([p[k] for p in per])) if per else math.nan
                    rows.append(row)
                    print(table([row]).splitlines()[-1], flush=True)
    if a.out is not None:
        a.out.write_text(json.dumps({"overrides": ov, "seeds": a.seeds, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
