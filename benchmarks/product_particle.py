"""Product-path benchmark of the particle filter (issue 9, "One engine", Performance table).

A 2-D constant-velocity log with 4 UWB ranges per epoch (anchors at the corners of a 6 m x 5 m
room, 10 Hz, as ``product_gaussian.py``) goes through :func:`roboloc.filters.run.run_filter` --
the loop ``roboloc run`` uses -- with a bootstrap :class:`~roboloc.filters.particle.ParticleFilter`
(systematic resampling at ESS < N/2) on the compiled backend (``backend="auto"``), and through a
plain vectorised numpy bootstrap filter doing the same work per epoch (predict, 4 sequential
range updates each with its own ESS test and resampling, weighted mean and covariance), in the
same process. The reference Python path runs on the first ``--slow-epochs`` epochs.

Reported: particle-updates per second ``N * epochs / wall`` (one update = one particle moved
and weighted by the epoch's 4 ranges), for the product path (wall time of the whole
``run_filter`` call: schedule, backend choice, prior sampling, kernel, result) and for the
kernel alone (``FilterResult.runtime_s``), the numpy filter's rate and the ratio, the
position RMSE of each against the truth (agreement: equal within Monte Carlo error), and the
compile time of the backend in a fresh process with an empty numba cache.

Run::

    python benchmarks/product_particle.py [--n 100000] [--n-kernel 1000000] [--epochs 300]
        [--slow-epochs 20] [--repeat 3] [--json out.json] [--no-compile-time]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from typing import Any

import numba
import numpy as np

from roboloc.core import Gaussian, StateSpaceModel, Stream
from roboloc.filters.particle import ParticleFilter
from roboloc.filters.run import run_filter
from roboloc.models import ConstantVelocity, UwbRange
from roboloc.models.noise import Gaussian1D

ANCHORS = np.array([[0.0, 0.0], [6.0, 0.0], [6.0, 5.0], [0.0, 5.0]])
DT = 0.1
SIGMA = 0.1
Q_PSD = 0.5
ESS_FRACTION = 0.5


def make_problem(T: int, seed: int = 0) -> dict[str, Any]:
    """A smooth drive inside the anchor rectangle and its noisy ranges (T, 4)."""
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
    return {"t": t, "pos": pos, "zr": zr, "motion": motion, "sensors": sensors, "m0": m0, "P0": P0}


def roboloc_inputs(p: dict[str, Any], T: int) -> tuple[StateSpaceModel, Stream, Gaussian]:
    names = [f"uwb/A{j + 1}" for j in range(len(p["sensors"]))]
    model = StateSpaceModel(p["motion"], dict(zip(names, p["sensors"], strict=True)))
    stream = Stream.merge({nm: (p["t"][:T], p["zr"][:T, j]) for j, nm in enumerate(names)})
    return model, stream, Gaussian(p["m0"], p["P0"])


def numpy_pf(p: dict[str, Any], T: int, N: int, seed: int) -> np.ndarray:
    """A plain vectorised numpy bootstrap PF with the reference filter's per-update ESS test
    and systematic resampling; returns the weighted means (T, 4)."""
    rng = np.random.default_rng(seed)
    motion = p["motion"]
    F = motion.F(None, None, DT)
    L = np.linalg.cholesky(motion.Q(None, None, DT))
    x = p["m0"] + rng.standard_normal((N, 4)) @ np.linalg.cholesky(p["P0"]).T
    lw = np.full(N, -math.log(N))
    out = np.empty((T, 4))
    c = -math.log(SIGMA) - 0.5 * math.log(2 * math.pi)
    for k in range(T):
        if k > 0:
            x = x @ F.T + rng.standard_normal((N, 4)) @ L.T
        for j in range(ANCHORS.shape[0]):
            d = np.hypot(x[:, 0] - ANCHORS[j, 0], x[:, 1] - ANCHORS[j, 1])
            r = (p["zr"][k, j] - d) / SIGMA
            lw = lw + (c - 0.5 * r * r)
            m = lw.max()
            w = np.exp(lw - m)
            s = w.sum()
            lw = lw - (m + math.log(s))
            w /= s
            if 1.0 / np.dot(w, w) < ESS_FRACTION * N:
                cw = np.cumsum(w)
                cw /= cw[-1]
                idx = np.searchsorted(cw, (np.arange(N) + rng.random()) / N, side="right")
                x = x[np.minimum(idx, N - 1)]
                lw = np.full(N, -math.log(N))
        w = np.exp(lw)
        mu = w @ x
        dx = x - mu
        _cov = (dx * w[:, None]).T @ dx
        out[k] = mu
    return out


def _best(fn: Any, repeat: int) -> tuple[float, Any, float]:
    """(best wall s, result, process CPU s of that run: all threads, so under load the
    CPU time shows the work and the wall time the share of the machine it got)."""
    best = math.inf
    cpu = math.nan
    res = None
    for _ in range(repeat):
        c0 = time.process_time()
        t0 = time.perf_counter()
        res = fn()
        w = time.perf_counter() - t0
        if w < best:
            best = w
            cpu = time.process_time() - c0
    return best, res, cpu


def _rmse(mean: np.ndarray, pos: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((mean[:, :2] - pos[: mean.shape[0]]) ** 2, axis=1))))


def compile_time() -> float:
    """Seconds to compile the backend in a fresh process with an empty numba cache."""
    code = (
        "import time, numpy as np\n"
        "import benchmarks.product_particle as b\n"
        "p = b.make_problem(20)\n"
        "model, stream, prior = b.roboloc_inputs(p, 20)\n"
        "from roboloc.filters.particle import ParticleFilter\n"
        "from roboloc.filters.run import run_filter\n"
        "f = ParticleFilter(n_particles=3000)\n"
        "t0 = time.perf_counter(); run_filter(f, model, prior, stream, rng=0, backend='compiled')\n"
        "t1 = time.perf_counter(); run_filter(f, model, prior, stream, rng=0, backend='compiled')\n"
        "t2 = time.perf_counter(); print((t1 - t0) - (t2 - t1))\n"
    )
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, NUMBA_CACHE_DIR=tmp, PYTHONPATH=root)
        out = subprocess.run(
            [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
        )
    return float(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100_000, help="particles on the product path")
    ap.add_argument("--n-kernel", type=int, default=1_000_000, help="particles, kernel case")
    ap.add_argument("--epochs", type=int, default=300)
    ap.add_argument("--slow-epochs", type=int, default=20, help="epochs on the reference path")
    ap.add_argument("--repeat", type=int, default=3, help="best of this many runs")
    ap.add_argument("--json", default=None)
    ap.add_argument("--no-compile-time", action="store_true")
    a = ap.parse_args(argv)
    T = a.epochs
    p = make_problem(T)
    model, stream, prior = roboloc_inputs(p, T)
    out: dict[str, Any] = {
        "machine": {
            "cpus": os.cpu_count(),
            "numba_threads": numba.get_num_threads(),
            "load_avg_1min": os.getloadavg()[0],
        },
        "epochs": T,
        "ranges_per_epoch": ANCHORS.shape[0],
    }
    # warm-up (compiles or loads the cached kernels)
    run_filter(ParticleFilter(n_particles=2000), model, prior, stream, rng=0)

    for label, N in (("product_path", a.n), ("kernel", a.n_kernel)):
        filt = ParticleFilter(n_particles=N)
        load0 = os.getloadavg()[0]
        wall, res, cpu = _best(lambda f=filt: run_filter(f, model, prior, stream, rng=1), a.repeat)
        assert res.backend == "particle", res.backend_reason
        np_wall, np_mean, np_cpu = _best(lambda n=N: numpy_pf(p, T, n, 2), max(1, a.repeat - 1))
        row = {
            "N": N,
            "load_avg_1min": load0,
            "wall_s": wall,
            "cpu_s": cpu,
            "numpy_cpu_s": np_cpu,
            "roboloc_M_per_cpu_s": N * T / cpu / 1e6,
            "numpy_M_per_cpu_s": N * T / np_cpu / 1e6,
            "kernel_s": res.runtime_s,
            "roboloc_M_per_s": N * T / wall / 1e6,
            "kernel_M_per_s": N * T / res.runtime_s / 1e6,
            "numpy_s": np_wall,
            "numpy_M_per_s": N * T / np_wall / 1e6,
            "ratio_vs_numpy": np_wall / wall,
            "resampled_fraction": float(np.mean(res.resampled)),
            "rmse_roboloc_m": _rmse(res.mean, p["pos"]),
            "rmse_numpy_m": _rmse(np_mean, p["pos"]),
        }
        out[label] = row
        print(
            f"{label:13s} N={N:>8d}: roboloc run_filter {row['roboloc_M_per_s']:6.2f} M/s "
            f"(kernel {row['kernel_M_per_s']:6.2f} M/s), numpy {row['numpy_M_per_s']:5.2f} M/s, "
            f"ratio {row['ratio_vs_numpy']:5.2f}x; per CPU-s {row['roboloc_M_per_cpu_s']:.2f} "
            f"vs {row['numpy_M_per_cpu_s']:.2f} M; RMSE {row['rmse_roboloc_m']:.4f} m "
            f"vs numpy {row['rmse_numpy_m']:.4f} m; load {load0:.1f}",
            flush=True,
        )

    Ts = min(a.slow_epochs, T)
    model_s, stream_s, prior_s = roboloc_inputs(p, Ts)
    filt = ParticleFilter(n_particles=a.n)
    t0 = time.perf_counter()
    ref = run_filter(filt, model_s, prior_s, stream_s, rng=1, backend="reference")
    ref_wall = time.perf_counter() - t0
    out["reference_path"] = {
        "N": a.n,
        "epochs": Ts,
        "wall_s": ref_wall,
        "M_per_s": a.n * Ts / ref_wall / 1e6,
        "rmse_m": _rmse(ref.mean, p["pos"]),
    }
    print(
        f"reference     N={a.n:>8d}: {out['reference_path']['M_per_s']:6.2f} M/s on {Ts} epochs",
        flush=True,
    )
    if not a.no_compile_time:
        out["compile_s"] = compile_time()
        print(f"compile time (fresh cache): {out['compile_s']:.1f} s", flush=True)
    out["machine"]["load_avg_1min_end"] = os.getloadavg()[0]
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=2)
    return out


if __name__ == "__main__":
    main()
