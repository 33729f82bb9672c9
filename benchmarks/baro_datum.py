"""A barometer on another datum: ``roboloc run`` defaults on a simulated log, as simulated and
with its barometer moved up (docs/robust.md "A barometer on another datum").

For every seed: ``roboloc simulate examples/X.toml --seed N``, a copy of the log whose
``baro.csv`` heights are ``--shift`` m higher, ``roboloc run`` (EKF, packaged defaults) on both,
the 3-D RMSE against the simulated truth, the NEES-in-bounds fraction and where the barometer
offset prior came from (``config`` or ``data``). The library calls of those commands, one
process.

Usage::

    python benchmarks/baro_datum.py --example two_floor --seeds 0 1 2 --shift 150
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

import pandas as pd

from roboloc.eval.run import evaluate_estimate
from roboloc.io.estimate import write_estimate
from roboloc.pipeline import RunConfig, localize
from roboloc.sim import simulate_to_dir

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--example", default="two_floor")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--shift", type=float, default=150.0, help="m added to every baro height")
    ap.add_argument("--filter", default="ekf")
    a = ap.parse_args(argv)
    print(
        "| seed | RMSE (m), as simulated | NEES in bounds | RMSE (m), shifted | NEES in bounds "
        "| offset prior |"
    )
    print("|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        for seed in a.seeds:
            log = simulate_to_dir(ROOT / "examples" / f"{a.example}.toml", root / f"l{seed}", seed)
            moved = root / f"s{seed}"
            shutil.copytree(log, moved)
            b = pd.read_csv(moved / "baro.csv")
            b["height_m"] += a.shift
            b.to_csv(moved / "baro.csv", index=False)
            cells = []
            source = ""
            for run_log in (log, moved):
                est = localize(run_log, RunConfig.load(overrides={"filter": a.filter}))
                out = write_estimate(est, root / f"e{seed}_{run_log.name}", overwrite=True)
                m = evaluate_estimate(out, log, bound=False).metrics
                cells += [f"{m['rmse_m']:.4f}", f"{m['nees_in_bounds_frac']:.3f}"]
                details = est.resolved.get("motion_details", {})
                source = "data" if "baro_offset_from" in details else "config"
            print(f"| {seed} | {' | '.join(cells)} | {source} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
