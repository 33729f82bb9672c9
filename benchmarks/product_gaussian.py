"""Product-path benchmark of the Gaussian filters (issue 9, "One engine", Performance table).

A 2-D constant-velocity log with 4 UWB ranges per epoch (the paper lab's anchors A1..A4 at
10 Hz) goes through :func:`roboloc.filters.run.run_filter` -- the loop ``roboloc run`` uses --
on the compiled backend (``backend="auto"``) and on the reference Python path, and through
FilterPy EKF / UKF loops doing the same work per epoch (one predict, then 4 sequential scalar
range updates; the FilterPy UKF redraws its sigma points before each update as roboloc does).
Per-epoch cost and the ratio to FilterPy are printed (and written as JSON with ``--json``).
The slow loops (reference path, FilterPy) run on the first ``--slow-epochs`` epochs of the same
log; the compiled path on all ``--epochs``. Agreement: the compiled path's means against
FilterPy's and the reference's on the common epochs.

Run::

    python benchmarks/product_gaussian.py [--epochs 100000] [--slow-epochs 3000] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from roboloc.core import Gaussian, StateSpaceModel, Stream
from roboloc.filters.ekf import ExtendedKalmanFilter
from roboloc.filters.run import run_filter
from roboloc.filters.ukf import UnscentedKalmanFilter
from roboloc.models import ConstantVelocity, UwbRange
from roboloc.models.noise import Gaussian1D

ANCHORS = np.array([[0.0, 0.0], [6.0, 0.0], [6.0, 5.0], [0.0, 5.0]])
DT = 0.1
SIGMA = 0.1
Q_PSD = 0.5


def make_problem(T: int, seed: int = 0) -> dict[str, Any]:
    """A smooth drive inside the anchor rectangle and its noisy ranges, (T, 4)."""
    rng = np.random.default_rng(seed)
    t = np.arange(T) * DT
    w = 2 * math.pi / 60.0
    pos = np.column_stack([3.0 + 2.0 * np.cos(w * t), 2.5 + 1.5 * np.sin(1.3 * w * t)])
    d = np.linalg.norm(pos[:, None, :] - ANCHORS[None, :, :], axis=-1)
    zr = d + SIGMA * rng.standard_normal(d.shape)
    motion = ConstantVelocity(2, Q_PSD)
    sensors = [UwbRange(a, state_dim=4, noise=Gaussian1D(SIGMA)) for a in ANCHORS]
    m0 = np.array([pos[0, 0], pos[0, 1], 0.0, 0.0])
    P0 = np.diag([0.25, 0.25, 1.0, 1.0])
    return {"t": t, "zr": zr, "motion": motion, "sensors": sensors, "m0": m0, "P0": P0}


def roboloc_inputs(p: dict[str, Any], T: int) -> tuple[StateSpaceModel, Stream, Gaussian]:
    names = [f"uwb/A{j + 1}" for j in range(len(p["sensors"]))]
    model = StateSpaceModel(p["motion"], dict(zip(names, p["sensors"], strict=True)))
    stream = Stream.merge({nm: (p["t"][:T], p["zr"][:T, j]) for j, nm in enumerate(names)})
    return model, stream, Gaussian(p["m0"], p["P0"])


def filterpy_ekf(p: dict[str, Any], T: int) -> np.ndarray:
    import filterpy.kalman as fp

    ekf = fp.ExtendedKalmanFilter(dim_x=4, dim_z=1)
    F = p["motion"].F(None, None, DT)
    ekf.x, ekf.P, ekf.F, ekf.Q = p["m0"].copy(), p["P0"].copy(), F, p["motion"].Q(None, None, DT)
    out = np.empty((T, 4))
    z = p["zr"]
    for k in range(T):
        if k > 0:
            ekf.predict()
        for j, s in enumerate(p["sensors"]):
            ekf.R = s.R()
            ekf.update(z[k, j : j + 1], HJacobian=s.H, Hx=s.h)
        out[k] = ekf.x
    return out


def filterpy_ukf(p: dict[str, Any], T: int) -> np.ndarray:
    import filterpy.kalman as fp

    F = p["motion"].F(None, None, DT)
    pts = fp.MerweScaledSigmaPoints(4, alpha=1.0, beta=2.0, kappa=0.0)
    ukf = fp.UnscentedKalmanFilter(
        dim_x=4, dim_z=1, dt=DT, hx=p["sensors"][0].h, fx=lambda x, dt: F @ x, points=pts
    )
    ukf.x, ukf.P, ukf.Q = p["m0"].copy(), p["P0"].copy(), p["motion"].Q(None, None, DT)
    out = np.empty((T, 4))
    z = p["zr"]
    for k in range(T):
        if k > 0:
            ukf.predict()
        for j, s in enumerate(p["sensors"]):
            ukf.sigmas_f = ukf.points_fn.sigma_points(ukf.x, ukf.P)
            ukf.update(z[k, j : j + 1], R=s.R(), hx=s.h)
        out[k] = ukf.x
    return out


def best(fn: Callable[[], Any], repeat: int) -> tuple[float, float, Any]:
    """Best wall time and best process CPU time of ``repeat`` calls, and the last result.

    On a shared machine the CPU time is the steadier figure (other processes inflate the
    wall time of every contender alike, but not evenly); both are reported.
    """
    t_best, c_best, out = math.inf, math.inf, None
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        t_best = min(t_best, time.perf_counter() - t0)
        c_best = min(c_best, time.process_time() - c0)
    return t_best, c_best, out


def measure(T: int, T_slow: int, repeat: int = 3) -> dict[str, Any]:
    p = make_problem(T)
    model, stream, prior = roboloc_inputs(p, T)
    model_s, stream_s, _ = roboloc_inputs(p, T_slow)
    out: dict[str, Any] = {
        "epochs": T,
        "slow_epochs": T_slow,
        "ranges_per_epoch": 4,
        "cpus": os.cpu_count(),
        "load_average_before": list(os.getloadavg()),
    }
    peers: tuple[tuple[str, Any, Callable[[dict[str, Any], int], np.ndarray]], ...] = (
        ("ekf", ExtendedKalmanFilter(), filterpy_ekf),
        ("ukf", UnscentedKalmanFilter(), filterpy_ukf),
    )
    for which, filt, peer in peers:
        t_c0 = time.perf_counter()
        run_filter(filt, model_s, prior, stream_s)  # first call: compile or load the cache

        def compiled(f: Any = filt) -> Any:
            return run_filter(f, model, prior, stream)

        def reference(f: Any = filt) -> Any:
            return run_filter(f, model_s, prior, stream_s, backend="reference")

        def filterpy(pf: Callable[[dict[str, Any], int], np.ndarray] = peer) -> np.ndarray:
            return pf(p, T_slow)

        first_s = time.perf_counter() - t_c0
        t_c, c_c, res = best(compiled, repeat)
        t_r, c_r, ref = best(reference, 1)
        t_p, c_p, mp = best(filterpy, repeat)
        us_c = 1e6 * t_c / T
        us_r = 1e6 * t_r / T_slow
        us_p = 1e6 * t_p / T_slow
        out[which] = {
            "backend": res.backend,
            "compiled_us_per_epoch": us_c,
            "compiled_kernel_us_per_epoch": 1e6 * res.runtime_s / T,
            "reference_us_per_epoch": us_r,
            "filterpy_us_per_epoch": us_p,
            "ratio_vs_filterpy": us_p / us_c,
            "ratio_vs_reference": us_r / us_c,
            "cpu_compiled_us_per_epoch": 1e6 * c_c / T,
            "cpu_reference_us_per_epoch": 1e6 * c_r / T_slow,
            "cpu_filterpy_us_per_epoch": 1e6 * c_p / T_slow,
            "cpu_ratio_vs_filterpy": (c_p / T_slow) / (c_c / T),
            "first_call_s": first_s,
            "max_abs_diff_vs_reference": float(np.max(np.abs(res.mean[:T_slow] - ref.mean))),
            "max_abs_diff_vs_filterpy": float(np.max(np.abs(res.mean[:T_slow] - mp))),
        }
    out["load_average_after"] = list(os.getloadavg())
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--epochs", type=int, default=100_000)
    ap.add_argument("--slow-epochs", type=int, default=3_000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    res = measure(a.epochs, a.slow_epochs, a.repeat)
    print(
        f"{res['cpus']} CPUs; load average (1, 5, 15 min) before "
        f"{', '.join(f'{x:.1f}' for x in res['load_average_before'])}, after "
        f"{', '.join(f'{x:.1f}' for x in res['load_average_after'])}"
    )
    for which in ("ekf", "ukf"):
        r = res[which]
        print(
            f"{which.upper()}: run_filter compiled {r['compiled_us_per_epoch']:.2f} us/epoch "
            f"(kernel {r['compiled_kernel_us_per_epoch']:.2f}), reference "
            f"{r['reference_us_per_epoch']:.1f}, FilterPy {r['filterpy_us_per_epoch']:.1f} -> "
            f"{r['ratio_vs_filterpy']:.1f}x FilterPy, {r['ratio_vs_reference']:.0f}x reference; "
            f"max |diff| vs reference {r['max_abs_diff_vs_reference']:.1e}, vs FilterPy "
            f"{r['max_abs_diff_vs_filterpy']:.1e}; first call {r['first_call_s']:.1f} s"
        )
        print(
            f"     CPU time: compiled {r['cpu_compiled_us_per_epoch']:.2f}, reference "
            f"{r['cpu_reference_us_per_epoch']:.1f}, FilterPy "
            f"{r['cpu_filterpy_us_per_epoch']:.1f} us/epoch -> "
            f"{r['cpu_ratio_vs_filterpy']:.1f}x FilterPy"
        )
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(res, fh, indent=2)


if __name__ == "__main__":
    main()
