"""Accuracy of ``roboloc run`` with no flags on the shipped examples (docs/accuracy.md).

For every example x filter x seed: ``roboloc simulate examples/X.toml --seed N``, then
``roboloc run LOG --out EST --filter F`` (nothing else: the packaged defaults), then
``roboloc evaluate EST --truth LOG --no-bound`` (``--bound``: with the true-model PCRLB,
the ``rmse_over_pcrlb`` column); the table is the mean over seeds of the
position RMSE and of the fraction of epochs whose NEES lies inside its two-sided 95 % chi-square
bounds, plus the mean NEES and the gated share of the measurements.

Usage::

    python benchmarks/accuracy_examples.py --seeds 0 1 2 --out accuracy.json
    python benchmarks/accuracy_examples.py --set bias.uwb_range=false --set ...  # variants

``--set KEY=VALUE`` applies a dotted config override (TOML value syntax) to every run, so
the "before" column of docs/accuracy.md is the same script with the old defaults set.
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
FILTERS = ("ekf", "ukf", "pf")


def _parse_set(items: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for it in items:
        k, _, v = it.partition("=")
        out[k.strip()] = tomllib.loads(f"v = {v.strip()}")["v"]
    return out


def run_one(
    example: str, filt: str, seed: int, overrides: dict[str, Any], tmp: Path, bound: bool = False
) -> dict:
    log = tmp / f"{example}_{seed}"
    if not log.exists():
        simulate_to_dir(ROOT / "examples" / f"{example}.toml", log, seed)
    cfg = RunConfig.load(overrides={**overrides, "filter": filt})
    est = localize(log, cfg)
    out = tmp / f"est_{example}_{filt}_{seed}"
    write_estimate(est, out, overwrite=True)
    m = evaluate_estimate(out, log, bound=bound).metrics
    n_meas = sum(int(v.accepted.size) for v in est.traces.values())
    n_gated = sum(int(v) for v in est.n_gated.values())
    return {
        "rmse_m": float(m["rmse_m"]),
        "nees_mean": float(m["nees_mean"]),
        "nees_in_bounds_frac": float(m["nees_in_bounds_frac"]),
        "gated_frac": n_gated / max(n_meas, 1),
        "rmse_over_pcrlb": float(m["rmse_over_pcrlb"]) if bound else math.nan,
    }


def compare_table(before: Path, after: Path) -> str:
    """Markdown table: example x filter, RMSE and NEES-in-bounds fraction before -> after."""
    b = {(r["example"], r["filter"]): r for r in json.loads(before.read_text())["rows"]}
    a = {(r["example"], r["filter"]): r for r in json.loads(after.read_text())["rows"]}
    out = [
        "| example | filter | RMSE before (m) | RMSE after (m) | NEES in 95 % bounds before "
        "| after | NEES mean before | after | gated after | seeds |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for k, ra in a.items():
        rb = b.get(k)
        if rb is None:
            continue
        out.append(
            f"| {k[0]} | {k[1]} | {rb['rmse_m']:.3f} | {ra['rmse_m']:.3f} | "
            f"{rb['nees_in_bounds_frac']:.2f} | {ra['nees_in_bounds_frac']:.2f} | "
            f"{rb['nees_mean']:.3g} | {ra['nees_mean']:.3g} | {ra['gated_frac']:.3f} | "
            f"{min(rb['n_seeds'], ra['n_seeds'])} |"
        )
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--examples", nargs="+", default=list(EXAMPLES))
    ap.add_argument("--filters", nargs="+", default=list(FILTERS))
    ap.add_argument("--set", action="append", default=[], help="dotted override KEY=VALUE")
    ap.add_argument("--out", type=Path, default=None, help="write the rows as JSON")
    ap.add_argument(
        "--bound",
        action="store_true",
        help="also the true-model PCRLB (bias states, the evaluate default): rmse_over_pcrlb",
    )
    ap.add_argument(
        "--compare",
        nargs=2,
        type=Path,
        metavar=("BEFORE", "AFTER"),
        help="print the markdown before / after table of two --out files and exit",
    )
    a = ap.parse_args(argv)
    if a.compare is not None:
        print(compare_table(*a.compare))
        return 0
    logging.basicConfig(level=logging.WARNING)
    ov = _parse_set(a.set)
    rows = []
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        for ex in a.examples:
            for f in a.filters:
                per = []
                for s in a.seeds:
                    try:
                        per.append(run_one(ex, f, s, ov, tmp, a.bound))
                    except Exception as exc:  # a failed run is a table entry
                        print(f"{ex} {f} seed {s}: {type(exc).__name__}: {exc}", file=sys.stderr)
                keys = (
                    "rmse_m",
                    "nees_mean",
                    "nees_in_bounds_frac",
                    "gated_frac",
                    "rmse_over_pcrlb",
                )
                row = {"example": ex, "filter": f, "n_seeds": len(per)}
                for k in keys:
                    row[k] = float(np.mean([p[k] for p in per])) if per else math.nan
                rows.append(row)
                print(
                    f"| {ex} | {f} | {row['rmse_m']:.3f} | {row['nees_in_bounds_frac']:.2f} | "
                    f"{row['nees_mean']:.1f} | {row['gated_frac']:.3f} | "
                    f"{row['rmse_over_pcrlb']:.2f} | {len(per)} |",
                    flush=True,
                )
    if a.out is not None:
        a.out.write_text(json.dumps({"overrides": ov, "seeds": a.seeds, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
