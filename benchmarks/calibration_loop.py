"""calibrate -> run on a scenario (optionally with a stated range-proportional error).

Per seed s: ``simulate-campaign uwb --scenario S`` (seed 100 + s), ``calibrate uwb``,
``simulate S`` (seed s), then ``run`` with no noise file / with the noise file (its range
model used) / with the file's constant-bias description only (range models stripped);
``evaluate`` with the true-model bound. docs/calibration.md "Measured gain of the loop".

Usage::

    python benchmarks/calibration_loop.py EXAMPLE SCALES_JSON SEEDS [FILTER] [SENSORS] [TAG]
    python benchmarks/calibration_loop.py paper_lab '{"A1": 0.01}' 0,1,2 ekf uwb_range s
    python benchmarks/calibration_loop.py paper_lab '{}' 0,1,2 ekf "" plain
"""

from __future__ import annotations

import dataclasses
import json
import logging
import sys
import tempfile
from pathlib import Path

import numpy as np

from roboloc.calibrate.cli import calibrate_from_cli, simulate_campaign_to_dir
from roboloc.calibrate.noisefile import NoiseModel
from roboloc.eval.run import evaluate_estimate
from roboloc.io.estimate import write_estimate
from roboloc.pipeline import RunConfig, localize
from roboloc.sim import simulate_to_dir
from roboloc.sim.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str]) -> int:
    logging.disable(logging.WARNING)
    ex, scales = argv[0], json.loads(argv[1])
    seeds = [int(v) for v in argv[2].split(",")]
    filt = argv[3] if len(argv) > 3 else "ekf"
    sensors = argv[4].split(",") if len(argv) > 4 and argv[4] else None
    tag = argv[5] if len(argv) > 5 else "x"
    sc = load_scenario(ROOT / "examples" / f"{ex}.toml")
    if scales:
        sp = sc.sensors["uwb_range"]
        sp = dataclasses.replace(sp, options={**sp.options, "range_scale": scales})
        sc = dataclasses.replace(sc, sensors={**sc.sensors, "uwb_range": sp})
    root = Path(tempfile.gettempdir()) / f"roboloc_loop_{ex}_{tag}"
    root.mkdir(exist_ok=True, parents=True)
    rows: dict[str, list[tuple[float, float, float]]] = {
        k: [] for k in ("default", "constant", "range_model")
    }
    for s in seeds:
        camp = root / f"camp{s}"
        if not camp.exists():
            simulate_campaign_to_dir("uwb", camp, 100 + s, scenario=sc)
        nf = root / f"noise{s}.toml"
        if not nf.exists():
            calibrate_from_cli("uwb", camp, nf, n_boot=200)
        nm = NoiseModel.load(nf)
        plain = {k: dataclasses.replace(v, range_model=None) for k, v in nm.sensors.items()}
        cf = NoiseModel(sensors=plain).save(root / f"const{s}.toml")
        log = root / f"log{s}"
        if not log.exists():
            simulate_to_dir(sc, log, s)
        variants = (
            ("default", {}),
            ("constant", {"noise_file": str(cf)}),
            ("range_model", {"noise_file": str(nf)}),
        )
        for name, ov in variants:
            o: dict[str, object] = {"filter": filt, **ov}
            if sensors:
                o["sensors"] = sensors
            est = localize(log, RunConfig.load(overrides=o))
            out = write_estimate(est, root / f"est_{name}_{s}", overwrite=True)
            m = evaluate_estimate(out, log, bound=True).metrics
            rows[name].append((m["rmse_m"], m["nees_in_bounds_frac"], m["pcrlb_rmse_m"]))
        if s == seeds[0]:
            for k, v in nm.sensors.items():
                rm = v.range_model
                if rm is not None:
                    print(
                        f"  {k}: {rm.selected} offset {rm.offset:+.4f} scale {rm.scale:+.5f} "
                        f"ci {rm.scale_ci} sigma {rm.sigma:.4f}"
                    )
    for k, v in rows.items():
        a = np.array(v)
        print(
            f"{ex} {filt} {k:12s} rmse {a[:, 0].mean():.4f} nees_in {a[:, 1].mean():.2f} "
            f"pcrlb {a[:, 2].mean():.4f} ratio {np.mean(a[:, 0] / a[:, 2]):.2f} n={len(v)}",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
