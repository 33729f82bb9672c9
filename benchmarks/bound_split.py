"""How much of RMSE / PCRLB is the bound and how much the estimator (docs/accuracy.md).

Per example (seed 1 by default, ``--seeds``: the mean over several): ``roboloc simulate``,
``roboloc run LOG --filter F`` with the packaged defaults, then the true-model PCRLB two ways
(biases known / unknown as bias states, the default of ``roboloc evaluate``), and two more
runs of the same filter:

* ``oracle``: a noise file with the log's true noise (every anchor's / pair's mean bias from
  ``truth_model.json``, the true sigma and family, the true IMU biases): what the estimator
  reaches when told the constant part of the truth;
* ``matched``: the true sigma / family only, with online range-bias states whose prior sd and
  walk are the bound's (``bias_process``): the estimator given the bound's own model.

and two more bounds: ``walk``, the former bias-state bound (``true_bound(..., bias="walk")``:
each link's bias a random walk at its path's maximum-likelihood rate, where the default
``states`` holds it constant between the path's steps and adds each step at its epoch), and
``exchangeable``, that walk bound with every anchor's / pair's rate replaced by the mean over
the anchors / pairs (the prior sd already is the population RMS). The per-link steps / rate
tell the bound *which* links will go NLOS (and the steps *when*), which no estimator that is
not told the geometry of the obstacles knows; the exchangeable bound is the yardstick of an
estimator that treats the anchors alike (docs/accuracy.md).

Usage::

    python benchmarks/bound_split.py --examples corridor paper_lab two_floor self_navigation
    python benchmarks/bound_split.py --examples corridor two_floor --seeds 0 1 2 3 4
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from roboloc.eval.run import evaluate_estimate
from roboloc.eval.truth import read_truth, true_bound
from roboloc.io.estimate import read_estimate, write_estimate
from roboloc.pipeline import RunConfig, localize
from roboloc.sim import simulate_to_dir

ROOT = Path(__file__).resolve().parents[1]


def _noise_files(log: Path, tmp: Path) -> tuple[Path | None, Path | None, dict[str, Any]]:
    tr = read_truth(log)
    assert tr is not None
    S = tr["sensors"]
    oracle, matched = [], []
    for kind in ("uwb_range", "uwb_tdoa"):
        if kind not in S:
            continue
        nz = S[kind]["noise"]["noise"]
        body = "\n".join(f"{k} = {json.dumps(v)}" for k, v in nz.items())
        oracle.append(f"[{kind}]\n{body}\n")
        matched.append(f"[{kind}]\n{body}\n")
        for k, e in tr["bias_process"].get(kind, {}).items():
            oracle.append(f'[{kind}."{k}"]\nbias = {e["mean_bias_m"]}\n')
    if "imu" in S:
        o = S["imu"]["options"]
        ab, gb = o.get("accel_bias", [0, 0, 0]), o.get("gyro_bias", [0, 0, 0])
        oracle.append(f"[imu.accel]\nsigma = {o['accel_sigma']}\nbias = [{ab[0]}, {ab[1]}]\n")
        oracle.append(f"[imu.gyro]\nsigma = {o['gyro_sigma']}\nbias = {gb[2]}\n")
    if not oracle:
        return None, None, {}
    of, mf = tmp / "oracle.toml", tmp / "matched.toml"
    of.write_text("\n".join(oracle))
    mf.write_text("\n".join(matched))
    bp = list(tr["bias_process"].get("uwb_range", {}).values())
    over: dict[str, Any] = {}
    if bp:
        over = {
            "bias.uwb_range": True,
            "bias.range_sigma0": bp[0]["prior_sd_m"],
            "bias.range_walk": float(np.sqrt(np.mean([e["walk_rate_m2_s"] for e in bp]))),
        }
    return of, (mf if matched else None), over


def exchangeable_log(log: Path, tmp: Path) -> Path:
    """A copy of ``log`` whose truth_model.json has every link's walk rate set to the mean."""
    out = tmp / f"{log.name}_exchangeable"
    shutil.rmtree(out, ignore_errors=True)
    shutil.copytree(log, out)
    tm = json.loads((out / "truth_model.json").read_text())
    for links in tm.get("bias_process", {}).values():
        if not isinstance(links, dict):
            continue
        vals = [v for v in links.values() if isinstance(v, dict) and "walk_rate_m2_s" in v]
        if vals:
            m = float(np.mean([v["walk_rate_m2_s"] for v in vals]))
            for v in vals:
                v["walk_rate_m2_s"] = m
    (out / "truth_model.json").write_text(json.dumps(tm))
    return out


def one(example: str, filt: str, seed: int, tmp: Path) -> dict[str, Any]:
    log = simulate_to_dir(
        ROOT / "examples" / f"{example}.toml", tmp / f"{example}_{seed}_log", seed, overwrite=True
    )
    row: dict[str, Any] = {"example": example, "filter": filt, "seed": seed}
    of, mf, over = _noise_files(log, tmp)
    runs: list[tuple[str, dict[str, Any]]] = [("default", {})]
    if of is not None:
        runs.append(("oracle", {"noise_file": str(of)}))
    if mf is not None and over:
        runs.append(("matched", {"noise_file": str(mf), **over}))
    for name, ov in runs:
        est = localize(log, RunConfig.load(overrides={"filter": filt, **ov}))
        out = write_estimate(est, tmp / f"est_{example}_{seed}_{name}", overwrite=True)
        m = evaluate_estimate(out, log, bound=True).metrics
        row[f"rmse_{name}"] = float(m["rmse_m"])
        row[f"nees_in_{name}"] = float(m["nees_in_bounds_frac"])
        if name == "default":
            e = read_estimate(out)
            assert e.stream is not None
            xlog = exchangeable_log(log, tmp)
            for b, lg, mode in (
                ("known", log, "known"),
                ("states", log, "states"),
                ("walk", log, "walk"),
                ("exchangeable", xlog, "walk"),
            ):
                tb = true_bound(lg, e.stream, bias=mode)
                if isinstance(tb, str):
                    row[f"pcrlb_{b}"] = float("nan")
                    continue
                P = tb.position_at(e.t)
                row[f"pcrlb_{b}"] = float(np.sqrt(np.mean(np.trace(P, axis1=1, axis2=2))))
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--examples", nargs="+", default=["corridor", "paper_lab", "two_floor"])
    ap.add_argument("--filter", default="ekf")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1], help="mean over these seeds")
    a = ap.parse_args(argv)
    logging.disable(logging.WARNING)
    print(
        "| example | seeds | RMSE default | PCRLB biases known | PCRLB bias states | ratio known | "
        "ratio states | PCRLB walk | PCRLB exchangeable | ratio exchangeable | RMSE oracle | "
        "RMSE matched |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    nan = float("nan")
    with tempfile.TemporaryDirectory() as td:
        for ex in a.examples:
            rs = [one(ex, a.filter, s, Path(td)) for s in a.seeds]
            r = {
                k: float(np.mean([x.get(k, nan) for x in rs]))
                for k in rs[0]
                if k.startswith(("rmse_", "pcrlb_"))
            }
            d = r["rmse_default"]
            ratio = {
                b: float(np.mean([x["rmse_default"] / x[f"pcrlb_{b}"] for x in rs]))
                for b in ("known", "states", "exchangeable")
            }
            print(
                f"| {ex} | {len(rs)} | {d:.3f} | {r['pcrlb_known']:.4f} | "
                f"{r['pcrlb_states']:.4f} | "
                f"{ratio['known']:.2f} | {ratio['states']:.2f} | {r['pcrlb_walk']:.4f} | "
                f"{r['pcrlb_exchangeable']:.4f} | {ratio['exchangeable']:.2f} | "
                f"{r.get('rmse_oracle', nan):.3f} | {r.get('rmse_matched', nan):.3f} |",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
