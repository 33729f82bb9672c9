"""Accuracy and consistency of the particle and grid filters with the defaults (issue 10).

For every shipped example x filter x seed: ``roboloc simulate examples/X.toml --seed N``,
``roboloc run LOG --out EST --filter F`` (no other flag), ``roboloc evaluate EST --truth LOG``
(the bound is the PCRLB of the log's true model, ``truth_model.json``). The table is the mean
over the seeds of the position RMSE, of the true-model PCRLB RMSE, of their ratio and of the
fraction of epochs whose NEES lies inside its two-sided 95 % chi-square bounds, against the
targets of issue 10 (RMSE <= 1.5 x PCRLB, NEES in bounds on >= 85 % of epochs). The filters'
RunEvents are counted per kind.

Usage::

    python benchmarks/accuracy_pf.py --seeds 0 1 2 3 4 5 6 7 8 9 --out accuracy_pf.json
    python benchmarks/accuracy_pf.py --table accuracy_pf.json     # the markdown table
    python benchmarks/accuracy_pf.py --examples corridor --filters pf \
        --set particles.n_particles=5000
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
import time
import tomllib
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from roboloc.errors import RobolocError
from roboloc.eval.run import evaluate_estimate
from roboloc.io.estimate import write_estimate
from roboloc.pipeline import RunConfig, localize
from roboloc.sim import simulate_to_dir

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ("paper_lab", "corridor", "self_navigation", "two_floor")
FILTERS = ("pf", "grid")
RMSE_TARGET = 1.5
NEES_TARGET = 0.85

log = logging.getLogger("accuracy_pf")


def _parse_set(items: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for it in items:
        k, _, v = it.partition("=")
        out[k.strip()] = tomllib.loads(f"v = {v.strip()}")["v"]
    return out


def run_one(example: str, filt: str, seed: int, overrides: dict[str, Any], tmp: Path) -> dict:
    """One simulate -> run -> evaluate; the metrics the table needs."""
    logdir = tmp / f"{example}_{seed}"
    if not logdir.exists():
        simulate_to_dir(ROOT / "examples" / f"{example}.toml", logdir, seed)
    cfg = RunConfig.load(overrides={**overrides, "filter": filt})
    t0 = time.perf_counter()
    est = localize(logdir, cfg)
    wall = time.perf_counter() - t0
    out = tmp / f"est_{example}_{filt}_{seed}"
    write_estimate(est, out, overwrite=True)
    m = evaluate_estimate(out, logdir).metrics
    events = Counter(e.kind for e in est.result.events)
    return {
        "rmse_m": float(m["rmse_m"]),
        "pcrlb_rmse_m": float(m.get("pcrlb_rmse_m", float("nan"))),
        "rmse_over_pcrlb": float(m.get("rmse_over_pcrlb", float("nan"))),
        "nees_mean": float(m["nees_mean"]),
        "nees_in_bounds_frac": float(m["nees_in_bounds_frac"]),
        "events": dict(events),
        "backend": str(getattr(est.result, "backend", "")),
        "wall_s": wall,
    }


def table(rows: list[dict]) -> str:
    """Markdown table of the per-(example, filter) means."""
    out = [
        "| example | filter | seeds | RMSE (m) | PCRLB (m) | RMSE / PCRLB | target <= 1.5 "
        "| NEES in 95 % bounds | target >= 0.85 | NEES mean | events (per run) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    keys = sorted({(r["example"], r["filter"]) for r in rows}, key=lambda k: (k[0], k[1]))
    for ex, f in keys:
        rs = [r for r in rows if r["example"] == ex and r["filter"] == f]
        ok = [r for r in rs if "error" not in r]
        if not ok:
            out.append(f"| {ex} | {f} | {len(rs)} | failed: {rs[0]['error'][:80]} |||||||| |")
            continue
        rmse = float(np.mean([r["rmse_m"] for r in ok]))
        bound = float(np.mean([r["pcrlb_rmse_m"] for r in ok]))
        ratio = rmse / bound if bound > 0 else float("nan")
        frac = float(np.mean([r["nees_in_bounds_frac"] for r in ok]))
        nees = float(np.mean([r["nees_mean"] for r in ok]))
        ev: Counter[str] = Counter()
        for r in ok:
            ev.update(r["events"])
        evs = ", ".join(f"{k} {v / len(ok):.1f}" for k, v in sorted(ev.items())) or "none"
        out.append(
            f"| {ex} | {f} | {len(ok)} | {rmse:.3f} | {bound:.3f} | {ratio:.2f} | "
            f"{'yes' if ratio <= RMSE_TARGET else 'no'} | {frac:.2f} | "
            f"{'yes' if frac >= NEES_TARGET else 'no'} | {nees:.3g} | {evs} |"
        )
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--examples", nargs="+", default=list(EXAMPLES))
    ap.add_argument("--filters", nargs="+", default=list(FILTERS))
    ap.add_argument("--seeds", nargs="+", type=int, default=list(range(10)))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--table", type=Path, default=None, help="print the table of a JSON file")
    ap.add_argument("--workdir", type=Path, default=None)
    a = ap.parse_args(argv)
    if a.table is not None:
        print(table(json.loads(a.table.read_text())["rows"]))
        return 0
    logging.basicConfig(level=logging.ERROR)
    ov = _parse_set(a.set)
    rows: list[dict] = []
    with tempfile.TemporaryDirectory() as td:
        tmp = a.workdir or Path(td)
        tmp.mkdir(parents=True, exist_ok=True)
        for ex in a.examples:
            for f in a.filters:
                for s in a.seeds:
                    row: dict[str, Any] = {"example": ex, "filter": f, "seed": s}
                    try:
                        row.update(run_one(ex, f, s, ov, tmp))
                    except RobolocError as exc:
                        row["error"] = f"{type(exc).__name__}: {exc}"
                    rows.append(row)
                    print(json.dumps(row), file=sys.stderr, flush=True)
                    if a.out is not None:
                        a.out.write_text(json.dumps({"overrides": ov, "rows": rows}, indent=1))
    print(table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
