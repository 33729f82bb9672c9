"""Accuracy and consistency of ``roboloc run`` with no flags on the shipped examples (issue 10).

For every example x filter x seed: ``roboloc simulate examples/X.toml --seed N --out LOG``,
``roboloc run LOG --out EST --filter F`` (the packaged defaults, in the log's own dimension;
``--set`` adds dotted overrides for ablations) and ``roboloc evaluate EST --truth LOG`` (the
PCRLB of the log's true generative model, ``truth_model.json``; ``--no-bound`` leaves it out).
The script calls the library functions of those three commands in one process.

The table is, per (example, filter), over the seeds that ran: the mean position RMSE, the mean
true-model PCRLB (RMSE of the bound), the mean of the per-seed ratios RMSE / PCRLB, the mean
fraction of epochs whose NEES lies inside its two-sided 95 % chi-square bounds, the mean NEES,
the share of measurements the gate rejected and the filter's RunEvents per run, against the
targets of issue 10 (RMSE <= 1.5 x PCRLB, NEES in bounds on >= 85 % of epochs).

Usage::

    python benchmarks/accuracy.py --filters ekf ukf --seeds 0 1 2 3 4 5 6 7 8 9 --out g.json
    python benchmarks/accuracy.py --filters pf grid --examples corridor --seeds 0 1 2
    python benchmarks/accuracy.py --set sensor.uwb_range.robust='"student_t"' --out t.json
    python benchmarks/accuracy.py --table g.json pf.json         # markdown table of files
    python benchmarks/accuracy.py --paired off.json on.json      # per-seed paired RMSE gain

Rows are written to ``--out`` after every run (a long benchmark can be stopped and its file
still tabulated). A run that raises is a table entry ("failed"), not a crash.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import tempfile
import time
import tomllib
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from roboloc.eval.run import evaluate_estimate
from roboloc.io.estimate import write_estimate
from roboloc.pipeline import RunConfig, localize
from roboloc.sim import simulate_to_dir

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ("paper_lab", "corridor", "self_navigation", "two_floor", "paper_lab_two_heights")
FILTERS = ("ekf", "ukf", "pf", "grid")
RMSE_TARGET = 1.5
NEES_TARGET = 0.85

log = logging.getLogger("accuracy")


def parse_set(items: list[str]) -> dict[str, Any]:
    """``KEY=VALUE`` strings (VALUE in TOML syntax) -> a dotted override dict."""
    out: dict[str, Any] = {}
    for it in items:
        k, _, v = it.partition("=")
        out[k.strip()] = tomllib.loads(f"v = {v.strip()}")["v"]
    return out


def simulate(example: str, seed: int, workdir: Path) -> Path:
    """``roboloc simulate examples/<example>.toml --seed <seed>``, once per workdir."""
    logdir = workdir / f"{example}_{seed}"
    if not (logdir / "meta.toml").exists():
        simulate_to_dir(ROOT / "examples" / f"{example}.toml", logdir, seed, overwrite=True)
    return logdir


def run_one(
    example: str,
    filt: str,
    seed: int,
    overrides: dict[str, Any],
    workdir: Path,
    bound: bool = True,
) -> dict[str, Any]:
    """One simulate -> run -> evaluate; the metrics of the table."""
    logdir = simulate(example, seed, workdir)
    cfg = RunConfig.load(overrides={**overrides, "filter": filt})
    t0 = time.perf_counter()
    est = localize(logdir, cfg)
    wall = time.perf_counter() - t0
    out = workdir / f"est_{example}_{filt}_{seed}"
    write_estimate(est, out, overwrite=True)
    m = evaluate_estimate(out, logdir, bound=bound).metrics
    n_meas = sum(int(v.accepted.size) for v in est.traces.values())
    n_gated = sum(int(v) for v in est.n_gated.values())
    return {
        "dims": int(est.resolved.get("dims", 0)),
        "rmse_m": float(m["rmse_m"]),
        "pcrlb_rmse_m": float(m.get("pcrlb_rmse_m", math.nan)),
        "rmse_over_pcrlb": float(m.get("rmse_over_pcrlb", math.nan)),
        "nees_mean": float(m["nees_mean"]),
        "nees_in_bounds_frac": float(m["nees_in_bounds_frac"]),
        "gated_frac": n_gated / max(n_meas, 1),
        "events": dict(Counter(e.kind for e in est.result.events)),
        "wall_s": wall,
    }


def run_rows(
    examples: list[str],
    filters: list[str],
    seeds: list[int],
    overrides: dict[str, Any],
    out: Path | None,
    prefix: str,
) -> list[dict[str, Any]]:
    """:func:`run_one` over examples x filters x seeds, one line printed per run and the rows
    written to ``out`` after each (the prototype scripts' loop; ``prefix`` names the work
    folder)."""
    work = Path(tempfile.mkdtemp(prefix=prefix))
    rows: list[dict[str, Any]] = []
    for ex in examples:
        for filt in filters:
            for seed in seeds:
                r = run_one(ex, filt, seed, overrides, work)
                rows.append({"example": ex, "filter": filt, "seed": seed, **r})
                print(f"{ex} {filt} seed {seed}: RMSE {r['rmse_m']:.4f} m, "
                      f"{r['rmse_over_pcrlb']:.3f}x, NEES in {r['nees_in_bounds_frac']:.3f}",
                      flush=True)  # fmt: skip
                if out is not None:
                    out.write_text(json.dumps({"rows": rows}, indent=1), encoding="utf-8")
    return rows


def aggregate(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per-(example, filter, overrides) means over the seeds that ran."""
    keys: list[tuple[str, str]] = []
    for r in rows:
        k = (r["example"], r["filter"])
        if k not in keys:
            keys.append(k)
    out = []
    for ex, f in keys:
        rs = [r for r in rows if r["example"] == ex and r["filter"] == f]
        ok = [r for r in rs if "error" not in r]
        agg: dict[str, Any] = {"example": ex, "filter": f, "n_seeds": len(ok), "n_failed": 0}
        agg["n_failed"] = len(rs) - len(ok)
        if rs and not ok:
            agg["error"] = rs[0]["error"]
        for key in (
            "rmse_m",
            "pcrlb_rmse_m",
            "rmse_over_pcrlb",
            "nees_in_bounds_frac",
            "nees_mean",
            "gated_frac",
            "wall_s",
        ):
            agg[key] = float(np.mean([r[key] for r in ok])) if ok else math.nan
        agg["dims"] = ok[0].get("dims") if ok else None
        agg["rmse_max_m"] = float(np.max([r["rmse_m"] for r in ok])) if ok else math.nan
        ev: Counter[str] = Counter()
        for r in ok:
            ev.update(r["events"])
        agg["events_per_run"] = {k: v / len(ok) for k, v in sorted(ev.items())} if ok else {}
        out.append(agg)
    return out


def table(rows: list[dict[str, Any]]) -> str:
    """Markdown table of :func:`aggregate` of per-seed rows."""
    out = [
        "| example | dims | filter | seeds | RMSE (m) | worst seed (m) | PCRLB (m) | RMSE / PCRLB "
        "| <= 1.5 | NEES in 95 % bounds | >= 0.85 | NEES mean | gated | events per run |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for a in aggregate(rows):
        if a["n_seeds"] == 0:
            out.append(
                f"| {a['example']} | | {a['filter']} | 0 | failed: {a.get('error', '')[:70]} "
                "| | | | | | | | | |"
            )
            continue
        ratio, frac = a["rmse_over_pcrlb"], a["nees_in_bounds_frac"]
        ev = ", ".join(f"{k} {v:.1f}" for k, v in a["events_per_run"].items()) or "none"
        failed = f" ({a['n_failed']} failed)" if a["n_failed"] else ""
        out.append(
            f"| {a['example']} | {a['dims']} | {a['filter']} | {a['n_seeds']}{failed} | "
            f"{a['rmse_m']:.3f} | {a['rmse_max_m']:.3f} | {a['pcrlb_rmse_m']:.3f} | "
            f"{ratio:.2f} | {'yes' if ratio <= RMSE_TARGET else 'no'} | {frac:.3f} | "
            f"{'yes' if frac >= NEES_TARGET else 'no'} | {a['nees_mean']:.3g} | "
            f"{a['gated_frac']:.3f} | {ev} |"
        )
    return "\n".join(out)


def paired(off: list[dict[str, Any]], on: list[dict[str, Any]]) -> str:
    """Per-(example, filter) paired RMSE gain off - on over common seeds (mean, s.e., wins)."""
    key = lambda r: (r["example"], r["filter"], r["seed"])  # noqa: E731
    a = {key(r): r for r in off if "error" not in r}
    b = {key(r): r for r in on if "error" not in r}
    groups: dict[tuple[str, str], list[tuple[float, float, float, float]]] = {}
    for k in a.keys() & b.keys():
        groups.setdefault(k[:2], []).append(
            (
                a[k]["rmse_m"],
                b[k]["rmse_m"],
                a[k]["nees_in_bounds_frac"],
                b[k]["nees_in_bounds_frac"],
            )
        )
    out = [
        "| example | filter | seeds | RMSE A (m) | RMSE B (m) | gain A - B (mm) | s.e. (mm) "
        "| B better on | NEES in bounds A | B |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for (ex, f), g in sorted(groups.items()):
        x = np.array(g)
        d = (x[:, 0] - x[:, 1]) * 1e3
        se = float(d.std(ddof=1) / math.sqrt(len(d))) if len(d) > 1 else math.nan
        out.append(
            f"| {ex} | {f} | {len(d)} | {x[:, 0].mean():.3f} | {x[:, 1].mean():.3f} | "
            f"{d.mean():+.1f} | {se:.1f} | {int((d > 0).sum())}/{len(d)} | "
            f"{x[:, 2].mean():.3f} | {x[:, 3].mean():.3f} |"
        )
    return "\n".join(out)


def _rows(paths: list[Path]) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    for p in paths:
        rows.extend(json.loads(p.read_text())["rows"])
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--examples", nargs="+", default=list(EXAMPLES), choices=EXAMPLES)
    ap.add_argument("--filters", nargs="+", default=["ekf", "ukf", "pf"], choices=FILTERS)
    ap.add_argument("--seeds", nargs="+", type=int, default=list(range(10)))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--no-bound", action="store_true", help="leave the PCRLB out (faster)")
    ap.add_argument("--out", type=Path, default=None, help="per-seed rows as JSON")
    ap.add_argument("--workdir", type=Path, default=None, help="keep logs / estimates here")
    ap.add_argument("--table", nargs="+", type=Path, default=None, help="tabulate JSON files")
    ap.add_argument("--paired", nargs=2, type=Path, default=None, metavar=("A", "B"))
    a = ap.parse_args(argv)
    if a.table is not None:
        print(table(_rows(a.table)))
        return 0
    if a.paired is not None:
        print(paired(_rows([a.paired[0]]), _rows([a.paired[1]])))
        return 0
    logging.basicConfig(level=logging.ERROR)
    ov = parse_set(a.set)
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as td:
        work = a.workdir or Path(td)
        work.mkdir(parents=True, exist_ok=True)
        for ex in a.examples:
            for f in a.filters:
                for s in a.seeds:
                    row: dict[str, Any] = {"example": ex, "filter": f, "seed": s}
                    try:
                        row.update(run_one(ex, f, s, ov, work, bound=not a.no_bound))
                    except Exception as exc:  # a failed run is a table entry
                        row["error"] = f"{type(exc).__name__}: {exc}"
                    rows.append(row)
                    print(json.dumps(row), file=sys.stderr, flush=True)
                    if a.out is not None:
                        a.out.write_text(
                            json.dumps({"overrides": ov, "rows": rows}, indent=1, default=str)
                        )
    print(table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
