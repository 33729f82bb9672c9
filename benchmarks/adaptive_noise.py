"""Prototype, not a feature: an online per-anchor noise estimate on the reference EKF / UKF.

docs/accuracy.md 3c. Each UWB range / TDOA sensor's noise variance is taken as
``max(R, m)``, where ``m`` is an exponentially forgetting mean of ``y^2 - H P H'`` over that
sensor's updates (covariance matching). ``y`` is the innovation and ``H P H' = S - R_used``.
The innovation is capped at ``--cap`` times S, and with ``--accepted-only`` the gated updates
are left out. It starts after ``--n-min`` updates. The reference filters' step is wrapped
(``roboloc.filters.kalman._GaussianFilter.step``), so the run uses ``backend = "reference"``,
which equals the compiled one to 1e-9 on these examples. Nothing of it is in the product.

Usage::

    python benchmarks/adaptive_noise.py --examples paper_lab_two_heights two_floor --seeds 0 1 2
    python benchmarks/adaptive_noise.py --rho 0.97 --cap 4 --accepted-only

It prints one row per run (RMSE, RMSE / PCRLB, NEES in bounds, the sensors whose learnt sd
exceeds 1.5 x their configured one), then the means. The defaults without the wrapper are
``benchmarks/accuracy.py``'s rows.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from roboloc.core.schedule import nominal_variance
from roboloc.eval.run import evaluate_estimate
from roboloc.filters import kalman
from roboloc.io.estimate import write_estimate
from roboloc.models.sensors import scaled_sensor
from roboloc.pipeline import RunConfig, localize

sys.path.insert(0, str(Path(__file__).resolve().parent))
from accuracy import simulate  # the same logs as benchmarks/accuracy.py

KINDS = ("uwb_range", "uwb_tdoa")


class Matching:
    """Per-sensor running sums ``[sum of (y^2 - H P H'), sum of weights, R]``."""

    def __init__(self, rho: float, cap: float, n_min: int, accepted_only: bool) -> None:
        self.rho, self.cap, self.n_min, self.accepted_only = rho, cap, n_min, accepted_only
        self.stats: dict[str, list[float]] = {}

    def scale(self, name: str, sensor: Any, n: int) -> float:
        st = self.stats.setdefault(name, [0.0, 0.0, nominal_variance(sensor, name, n)])
        return max(1.0, st[0] / st[1] / st[2]) if st[1] >= self.n_min else 1.0

    def learn(self, name: str, k: float, info: Any) -> None:
        st = self.stats[name]
        if self.accepted_only and not info.accepted:
            return
        y2 = float(np.asarray(info.innovation).ravel()[0]) ** 2
        S = float(np.asarray(info.S).ravel()[0])
        st[0] = self.rho * st[0] + min(y2, self.cap * S) - (S - k * st[2])
        st[1] = self.rho * st[1] + 1.0

    def learnt_sd(self) -> dict[str, float]:
        return {
            nm.split("/", 1)[1]: round(math.sqrt(a / w), 3)
            for nm, (a, w, r) in self.stats.items()
            if w > 0 and a / w > (1.5**2) * r
        }


def wrap(matching: Matching) -> None:
    """Route every Gaussian filter's step through ``matching``."""
    step = kalman._GaussianFilter.step

    def adaptive(self: Any, belief: Any, motion: Any, u: Any, dt: float, updates: Any,
                 rng: Any, gates: Any = None) -> Any:  # fmt: skip
        n = int(belief.mean.shape[0])
        used, ks = [], []
        for name, sensor, z in updates:
            k = 1.0
            if name.split("/", 1)[0] in KINDS and int(getattr(sensor, "dim", 1)) == 1:
                k = matching.scale(name, sensor, n)
                sensor = scaled_sensor(sensor, k) if k != 1.0 else sensor
            used.append((name, sensor, z))
            ks.append(k)
        out = step(self, belief, motion, u, dt, used, rng, gates)
        for (name, _s, _z), k, info in zip(used, ks, out[3], strict=True):
            if name in matching.stats:
                matching.learn(name, k, info)
        return out

    kalman._GaussianFilter.step = adaptive  # type: ignore[method-assign]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--examples", nargs="+", default=["paper_lab_two_heights", "two_floor"])
    ap.add_argument("--filters", nargs="+", default=["ekf"], choices=["ekf", "ukf"])
    ap.add_argument("--seeds", nargs="+", type=int, default=list(range(10)))
    ap.add_argument("--rho", type=float, default=0.99, help="forgetting per update")
    ap.add_argument("--cap", type=float, default=10.8, help="y^2 capped at cap * S")
    ap.add_argument("--n-min", type=int, default=20)
    ap.add_argument("--accepted-only", action="store_true")
    a = ap.parse_args(argv)
    matching = Matching(a.rho, a.cap, a.n_min, a.accepted_only)
    wrap(matching)
    work = Path(tempfile.mkdtemp(prefix="adaptive_noise_"))
    for ex in a.examples:
        for filt in a.filters:
            rows = []
            for seed in a.seeds:
                log = simulate(ex, seed, work)
                matching.stats.clear()
                cfg = RunConfig.load(overrides={"filter": filt, "backend": "reference"})
                out = write_estimate(localize(log, cfg), work / "est", overwrite=True)
                m = evaluate_estimate(out, log, bound=True).metrics
                r = (m["rmse_m"], m["rmse_m"] / m["pcrlb_rmse_m"], m["nees_in_bounds_frac"])
                rows.append(r)
                sd = matching.learnt_sd()
                print(f"{ex} {filt} seed {seed}: RMSE {r[0]:.4f} m, {r[1]:.3f}x, NEES in "
                      f"bounds {r[2]:.3f}, learnt sd {sd}", flush=True)  # fmt: skip
            mu = np.mean(rows, axis=0)
            print(f"{ex} {filt} mean of {len(rows)}: RMSE {mu[0]:.4f} m, {mu[1]:.3f}x, NEES in "
                  f"bounds {mu[2]:.3f}", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
