"""Side-by-side performance benchmarks of roboloc's compiled filters against peer libraries.

:func:`run_benchmarks` runs each case on identical inputs in one process: roboloc's fast path
(:mod:`roboloc.filters.fast`), roboloc's reference filter and the peers (FilterPy, pykalman,
simdkalman, ``particles``, a plain vectorised numpy particle filter). It first checks that they
agree (means to 1e-9 for the deterministic filters, within Monte Carlo error for particle
filters), then reports the time per step or the particle throughput, the ratio to each peer,
the peak memory of a 10^6-particle filter (in a subprocess), the JIT first-call times and the
machine, and writes everything to ``bench.json``. The peers are optional imports (the
``bench`` extra); a missing peer is reported, not fatal. Timings never gate anything: only the
agreement checks have a pass / fail status.
"""

from __future__ import annotations

import json
import logging
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from roboloc.errors import ConfigError

__all__ = [
    "CASES",
    "GROUPS",
    "KERNEL_CASES",
    "PRODUCT_CASES",
    "format_table",
    "numpy_pf_cv",
    "run_benchmarks",
]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

#: Product-path cases: what a user runs (read the log, plan the run, filter), timed end to end.
PRODUCT_CASES = ("product_ekf", "product_ukf", "product_pf", "product_scripts")
#: Kernel-only cases: roboloc.filters.fast called directly on arrays, not what `roboloc run` does.
KERNEL_CASES = ("kf", "kf_batch", "ekf", "ukf", "pf", "grid", "memory", "compile")
#: Benchmark cases in run order: the product path first, then the kernels alone.
CASES = PRODUCT_CASES + KERNEL_CASES
#: Names that select a group of cases in ``run_benchmarks(cases=...)`` / ``--cases``.
GROUPS = {"product": PRODUCT_CASES, "kernel": KERNEL_CASES}


#: Lab of the paper (m) and its 4 UWB anchors at the corners, 2.5 m high; tag at 0.3 m.
ROOM = (8.692, 5.866)
ANCHORS = ((0.0, 0.0, 2.5), (8.692, 0.0, 2.5), (8.692, 5.866, 2.5), (0.0, 5.866, 2.5))
TAG_HEIGHT = 0.3
#: Throughput (M particle-updates/s) that the fused PF kernel's arithmetic allows on the
#: reference 2-core machine; the report gives the achieved fraction of it.
PF_COMPUTE_LIMIT = 40.0

_SIZES = {
    False: {
        "kf_T": 10_000,
        "batch_B": 1000,
        "batch_T": 1000,
        "ekf_T": 5000,
        "ukf_T": 2000,
        "pf_N": 1_000_000,
        "pf_T": 200,
        "pf_T_numpy": 20,
        "pf_T_particles": 10,
        "pf_T_ref": 5,
        "grid_res": 0.02,
        "grid_steps": 10,
        "mem_N": 1_000_000,
        "mem_T": 20,
        "repeat": 5,
        "product_T": 100_000,
        "product_pf_N": 100_000,
        "product_pf_T": 200,
        "product_peer_T": {"ukf": 20_000},
        "product_cli": True,
    },
    True: {
        "kf_T": 300,
        "batch_B": 16,
        "batch_T": 60,
        "ekf_T": 60,
        "ukf_T": 40,
        "pf_N": 4000,
        "pf_T": 12,
        "pf_T_numpy": 12,
        "pf_T_particles": 12,
        "pf_T_ref": 12,
        "grid_res": 0.2,
        "grid_steps": 3,
        "mem_N": 20_000,
        "mem_T": 3,
        "repeat": 2,
        "product_T": 200,
        "product_pf_N": 2000,
        "product_pf_T": 30,
        "product_peer_T": {},
        "product_cli": False,  # a subprocess start-up costs seconds; the full run times it
    },
}


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------


def _best(fn: Callable[[], Any], repeat: int) -> tuple[float, Any]:
    """Best wall time of ``repeat`` calls (s) and the last result."""
    best = math.inf
    out = None
    for _ in range(max(1, repeat)):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def _maxdiff(a: Any, b: Any) -> float:
    return float(np.max(np.abs(np.asarray(a, float) - np.asarray(b, float))))


def _peer(name: str) -> Any:
    """Import a peer library or return None (reported as missing)."""
    try:
        if name == "filterpy":
            import filterpy.kalman as mod
        elif name == "pykalman":
            import pykalman as mod
        elif name == "simdkalman":
            import simdkalman as mod
        elif name == "particles":
            import particles as mod
        else:  # pragma: no cover
            raise ConfigError(f"unknown peer {name!r}")
    except ImportError:
        log.warning("peer %s is not installed; skipped", name)
        return None
    return mod


def machine_info() -> dict[str, Any]:
    """CPU model, core count, threads and library versions."""
    import numba
    import scipy

    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    versions = {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "numba": numba.__version__,
    }
    for name in ("filterpy", "pykalman", "simdkalman", "particles"):
        try:
            from importlib.metadata import version

            versions[name] = version(name)
        except Exception:
            versions[name] = None
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "numba_threads": numba.get_num_threads(),
        "numba_threading_layer": _threading_layer(),
        "platform": platform.platform(),
        "env": {k: os.environ[k] for k in sorted(os.environ) if k.startswith("OPENBLAS")},
        "versions": versions,
    }


def _threading_layer() -> str | None:
    import numba

    try:
        return str(numba.threading_layer())
    except ValueError:
        return None


def _cv_problem(T: int, seed: int) -> dict[str, Any]:
    """2-D constant velocity, dt = 0.1 s, truth, position fixes and 4 UWB ranges."""
    from roboloc.models import Gaussian1D
    from roboloc.models.motion import ConstantVelocity
    from roboloc.models.sensors import UwbRange

    dt = 0.1
    cv = ConstantVelocity(2, 0.5)
    F, Q = cv.F(None, None, dt), cv.Q(None, None, dt)
    rng = np.random.default_rng(seed)
    m0 = np.array([ROOM[0] / 2, ROOM[1] / 2, 0.3, -0.2])
    P0 = np.diag([0.25, 0.25, 0.1, 0.1])
    x = np.empty((T, 4))
    x[0] = m0
    Lq = np.linalg.cholesky(Q)
    e = rng.standard_normal((T, 4)) @ Lq.T
    for k in range(1, T):
        x[k] = F @ x[k - 1] + e[k]
    H = np.eye(2, 4)
    R = np.diag([0.05**2, 0.05**2])
    zpos = x[:, :2] + rng.standard_normal((T, 2)) * 0.05
    sensors = [
        UwbRange(a, state_dim=4, tag_height=TAG_HEIGHT, noise=Gaussian1D(0.1, 0.05))
        for a in ANCHORS
    ]
    zr = np.stack([s.sample(x, rng)[:, 0] for s in sensors], axis=1)
    return {
        "dt": dt,
        "motion": cv,
        "F": F,
        "Q": Q,
        "H": H,
        "R": R,
        "m0": m0,
        "P0": P0,
        "x": x,
        "zpos": zpos,
        "sensors": sensors,
        "zr": zr,
    }


# --------------------------------------------------------------------------------------------
# linear KF
# --------------------------------------------------------------------------------------------


def _filterpy_kf(fp: Any, p: dict[str, Any], z: Array) -> Array:
    kf = fp.KalmanFilter(dim_x=4, dim_z=2)
    kf.x, kf.P = p["m0"].copy(), p["P0"].copy()
    kf.F, kf.Q, kf.H, kf.R = p["F"], p["Q"], p["H"], p["R"]
    out = np.empty((z.shape[0], 4))
    for k in range(z.shape[0]):
        if k > 0:
            kf.predict()
        kf.update(z[k])
        out[k] = kf.x
    return out


def _case_kf(sz: dict[str, Any]) -> dict[str, Any]:
    from roboloc.core import Gaussian, StateSpaceModel, Stream
    from roboloc.filters.fast import kf_filter_arrays
    from roboloc.filters.kalman import KalmanFilter
    from roboloc.filters.run import run_filter
    from roboloc.models import LinearSensor

    T = sz["kf_T"]
    p = _cv_problem(T, 1)
    z = p["zpos"]
    args = (p["F"], p["Q"], p["H"], p["R"], p["m0"], p["P0"], z)
    kf_filter_arrays(*args)  # warm
    t_fast, (mean, _, _, _) = _best(lambda: kf_filter_arrays(*args), sz["repeat"] * 4)
    res: dict[str, Any] = {
        "T": T,
        "n": 4,
        "m": 2,
        "unit": "us/step",
        "roboloc_fast": 1e6 * t_fast / T,
        "peers": {},
    }
    fp = _peer("filterpy")
    if fp is not None:
        # best of 3 for the peer too: both sides get their fastest run
        t, m = _best(lambda: _filterpy_kf(fp, p, z), 3)
        res["peers"]["filterpy"] = _peer_entry(1e6 * t / T, res["roboloc_fast"], mean, m, 1e-9)
    pk = _peer("pykalman")
    if pk is not None:
        kfp = pk.KalmanFilter(
            transition_matrices=p["F"],
            observation_matrices=p["H"],
            transition_covariance=p["Q"],
            observation_covariance=p["R"],
            initial_state_mean=p["m0"],
            initial_state_covariance=p["P0"],
        )
        t, out = _best(lambda: kfp.filter(z), 1)
        res["peers"]["pykalman"] = _peer_entry(1e6 * t / T, res["roboloc_fast"], mean, out[0], 1e-9)
    model = StateSpaceModel(p["motion"], {"pos": LinearSensor(p["H"], p["R"])})
    stream = Stream.merge({"pos": (np.arange(T) * p["dt"], z)})
    t, r = _best(lambda: run_filter(KalmanFilter(), model, Gaussian(p["m0"], p["P0"]), stream), 1)
    res["peers"]["roboloc_reference"] = _peer_entry(
        1e6 * t / T, res["roboloc_fast"], mean, r.mean, 1e-9
    )
    res["target"] = {"peer": "filterpy", "min_ratio": 40.0}
    return res


def _peer_entry(peer_cost: float, our_cost: float, ours: Any, theirs: Any, tol: float) -> dict:
    d = _maxdiff(ours, theirs)
    return {
        "cost": peer_cost,
        "ratio": peer_cost / our_cost,
        "max_abs_diff": d,
        "tol": tol,
        "agree": bool(d <= tol),
    }


def _case_kf_batch(sz: dict[str, Any]) -> dict[str, Any]:
    from roboloc.filters.fast import kf_filter_batch

    B, T = sz["batch_B"], sz["batch_T"]
    p = _cv_problem(8, 2)
    rng = np.random.default_rng(3)
    # B independent noisy position series around random walks
    z = np.cumsum(rng.standard_normal((B, T, 2)) * 0.05, axis=1) + 4.0
    args = (p["F"], p["Q"], p["H"], p["R"], p["m0"], p["P0"], z)
    kf_filter_batch(*(a if i < 6 else a[:2] for i, a in enumerate(args)))  # warm
    t_fast, (means, covs, _, _) = _best(lambda: kf_filter_batch(*args), sz["repeat"])
    steps = B * T
    res: dict[str, Any] = {
        "B": B,
        "T": T,
        "unit": "us/series-step",
        "roboloc_fast": 1e6 * t_fast / steps,
        "roboloc_fast_total_s": t_fast,
        "peers": {},
    }
    sk = _peer("simdkalman")
    if sk is not None:
        kf = sk.KalmanFilter(
            state_transition=p["F"],
            process_noise=p["Q"],
            observation_model=p["H"],
            observation_noise=p["R"],
        )

        def run() -> Any:
            return kf.compute(
                z,
                0,
                initial_value=p["m0"],
                initial_covariance=p["P0"],
                filtered=True,
                smoothed=False,
            )

        t, r = _best(run, max(1, sz["repeat"] // 2))
        e = _peer_entry(1e6 * t / steps, res["roboloc_fast"], means, r.filtered.states.mean, 1e-9)
        e["cov_max_abs_diff"] = _maxdiff(covs, r.filtered.states.cov)
        res["peers"]["simdkalman"] = e
    res["target"] = {"peer": "simdkalman", "min_ratio": 5.0}
    return res


# --------------------------------------------------------------------------------------------
# EKF / UKF with ranges
# --------------------------------------------------------------------------------------------


def _range_model(p: dict[str, Any]) -> tuple[Any, Any]:
    from roboloc.core import StateSpaceModel, Stream

    T = p["zr"].shape[0]
    t = np.arange(T) * p["dt"]
    model = StateSpaceModel(p["motion"], {f"uwb{j}": s for j, s in enumerate(p["sensors"])})
    stream = Stream.merge({f"uwb{j}": (t, p["zr"][:, j]) for j in range(p["zr"].shape[1])})
    return model, stream


def _filterpy_ekf(fp: Any, p: dict[str, Any]) -> Array:
    z = p["zr"]
    ekf = fp.ExtendedKalmanFilter(dim_x=4, dim_z=1)
    ekf.x, ekf.P, ekf.F, ekf.Q = p["m0"].copy(), p["P0"].copy(), p["F"], p["Q"]
    out = np.empty((z.shape[0], 4))
    for k in range(z.shape[0]):
        if k > 0:
            ekf.predict()
        for j, s in enumerate(p["sensors"]):
            ekf.R = s.R()
            ekf.update(z[k, j : j + 1], HJacobian=s.H, Hx=s.h)
        out[k] = ekf.x
    return out


def _filterpy_ukf(fp: Any, p: dict[str, Any]) -> Array:
    z = p["zr"]
    F = p["F"]
    pts = fp.MerweScaledSigmaPoints(4, alpha=1.0, beta=2.0, kappa=0.0)
    ukf = fp.UnscentedKalmanFilter(
        dim_x=4, dim_z=1, dt=p["dt"], hx=p["sensors"][0].h, fx=lambda x, dt: F @ x, points=pts
    )
    ukf.x, ukf.P, ukf.Q = p["m0"].copy(), p["P0"].copy(), p["Q"]
    out = np.empty((z.shape[0], 4))
    for k in range(z.shape[0]):
        if k > 0:
            ukf.predict()
        for j, s in enumerate(p["sensors"]):
            # roboloc redraws the sigma points before every update (see roboloc.filters.ukf)
            ukf.sigmas_f = ukf.points_fn.sigma_points(ukf.x, ukf.P)
            ukf.update(z[k, j : j + 1], R=s.R(), hx=s.h)
        out[k] = ukf.x
    return out


def _case_ekf_ukf(sz: dict[str, Any], which: str) -> dict[str, Any]:
    from roboloc.core import Gaussian
    from roboloc.filters.ekf import ExtendedKalmanFilter
    from roboloc.filters.fast import ekf_ranges_arrays, ukf_ranges_arrays
    from roboloc.filters.run import run_filter
    from roboloc.filters.ukf import UnscentedKalmanFilter

    T = sz["ekf_T"] if which == "ekf" else sz["ukf_T"]
    p = _cv_problem(T, 4)
    fn = ekf_ranges_arrays if which == "ekf" else ukf_ranges_arrays
    args = (p["F"], p["Q"], p["sensors"], p["m0"], p["P0"], p["zr"])
    fn(*args)
    t_fast, (mean, _, _, _) = _best(lambda: fn(*args), sz["repeat"] * 2)
    res: dict[str, Any] = {
        "T": T,
        "n": 4,
        "anchors": len(ANCHORS),
        "unit": "us/step",
        "roboloc_fast": 1e6 * t_fast / T,
        "peers": {},
    }
    fp = _peer("filterpy")
    if fp is not None:
        runner = _filterpy_ekf if which == "ekf" else _filterpy_ukf
        t, m = _best(lambda: runner(fp, p), 1)
        res["peers"]["filterpy"] = _peer_entry(1e6 * t / T, res["roboloc_fast"], mean, m, 1e-9)
    model, stream = _range_model(p)
    filt = ExtendedKalmanFilter() if which == "ekf" else UnscentedKalmanFilter()
    t, r = _best(lambda: run_filter(filt, model, Gaussian(p["m0"], p["P0"]), stream), 1)
    res["peers"]["roboloc_reference"] = _peer_entry(
        1e6 * t / T, res["roboloc_fast"], mean, r.mean, 1e-9
    )
    res["target"] = {"peer": "filterpy", "min_ratio": 20.0}
    return res


# --------------------------------------------------------------------------------------------
# particle filters
# --------------------------------------------------------------------------------------------


def _pf_problem(T: int, seed: int) -> dict[str, Any]:
    from roboloc.core import Gaussian
    from roboloc.models import Gaussian1D
    from roboloc.models.motion import Unicycle
    from roboloc.models.sensors import UwbRange

    dt = 0.1
    uni = Unicycle(sigma_v=0.05, sigma_omega=0.05, sigma_pos=0.01)
    u = np.array([0.5, 0.3])
    prior = Gaussian(np.array([4.3, 1.5, 0.0]), np.diag([0.1, 0.1, 0.05]))
    sensors = [
        UwbRange(a, state_dim=3, tag_height=TAG_HEIGHT, noise=Gaussian1D(0.1, 0.05))
        for a in ANCHORS
    ]
    rng = np.random.default_rng(seed)
    x = prior.mean.copy()
    xs = np.empty((T, 3))
    for k in range(T):
        x = uni.sample(x[None], u, dt, rng)[0]
        xs[k] = x
    z = np.stack([s.sample(xs, rng)[:, 0] for s in sensors], axis=1)
    return {"dt": dt, "motion": uni, "u": u, "prior": prior, "sensors": sensors, "x": xs, "z": z}


def _np_propagate(x: Array, u: Array, dt: float, uni: Any, rng: np.random.Generator) -> Array:
    """Plain numpy unicycle sampling (noise in control space), x (N, 3) -> (N, 3)."""
    N = x.shape[0]
    du = rng.standard_normal((N, 2))
    v = u[0] + du[:, 0] * (uni.sigma_v / math.sqrt(dt))
    w = u[1] + du[:, 1] * (uni.sigma_omega / math.sqrt(dt))
    a = w * dt
    S = np.sinc(a / np.pi)
    C = np.sin(0.5 * a) * np.sinc(0.5 * a / np.pi)
    ct, st = np.cos(x[:, 2]), np.sin(x[:, 2])
    out = np.empty_like(x)
    vd = v * dt
    out[:, 0] = x[:, 0] + vd * (ct * S - st * C)
    out[:, 1] = x[:, 1] + vd * (st * S + ct * C)
    out[:, 2] = (x[:, 2] + a + np.pi) % (2 * np.pi) - np.pi
    if uni.sigma_pos > 0:
        out[:, :2] += uni.sigma_pos * math.sqrt(dt) * rng.standard_normal((N, 2))
    return out


def _np_loglik(x: Array, z: Array, rp: Any) -> Array:
    """sum_j log N(z_j; |p - a_j| + b_j, sigma_j^2), x (N, 3) -> (N,)."""
    dx = x[:, None, 0] - rp.anchors[None, :, 0]
    dy = x[:, None, 1] - rp.anchors[None, :, 1]
    d = np.sqrt(dx * dx + dy * dy + rp.dz**2)
    r = (z - d - rp.bias) / np.sqrt(rp.var)
    return np.asarray(np.sum(-0.5 * r * r - 0.5 * np.log(2 * np.pi * rp.var), axis=1))


def numpy_pf(p: dict[str, Any], N: int, T: int, seed: int, thr: float = 0.5) -> dict[str, Array]:
    """A plain vectorised numpy bootstrap PF (the 'numpy' peer), same model and resampler."""
    from roboloc.filters.fast import range_params

    rp = range_params(p["sensors"])
    rng = np.random.default_rng(seed)
    x = p["prior"].sample(N, rng)
    lw = np.zeros(N)
    mean = np.empty((T, 3))
    var = np.empty((T, 3))
    ess = np.empty(T)
    for k in range(T):
        x = _np_propagate(x, p["u"], p["dt"], p["motion"], rng)
        lw = lw + _np_loglik(x, p["z"][k], rp)
        w = np.exp(lw - lw.max())
        w /= w.sum()
        ess[k] = 1.0 / np.sum(w * w)
        mean[k] = w @ x
        var[k] = w @ (x - mean[k]) ** 2
        if ess[k] < thr * N:
            c = np.cumsum(w)
            c /= c[-1]
            idx = np.minimum(np.searchsorted(c, (np.arange(N) + rng.random()) / N, "right"), N - 1)
            x = x[idx]
            lw = np.zeros(N)
    return {"mean": mean, "var": var, "ess": ess}


def _particles_pf(pk: Any, p: dict[str, Any], N: int, T: int, seed: int) -> dict[str, Array]:
    """Chopin's ``particles`` bootstrap filter on the same model (global np.random seeded)."""
    from particles import collectors

    from roboloc.filters.fast import range_params

    rp = range_params(p["sensors"])
    rng = np.random.default_rng(seed)
    prior = p["prior"]

    class UnicycleUwb(pk.FeynmanKac):
        def M0(self, N: int) -> Array:
            return _np_propagate(prior.sample(N, rng), p["u"], p["dt"], p["motion"], rng)

        def M(self, t: int, xp: Array) -> Array:
            return _np_propagate(xp, p["u"], p["dt"], p["motion"], rng)

        def logG(self, t: int, xp: Array, x: Array) -> Array:
            return _np_loglik(x, p["z"][t], rp)

    # the peer draws its resampling uniforms from numpy's global generator: seed it explicitly
    np.random.seed(seed)  # noqa: NPY002
    alg = pk.SMC(
        fk=UnicycleUwb(T=T),
        N=N,
        resampling="systematic",
        ESSrmin=0.5,
        collect=[collectors.Moments()],
    )
    alg.run()
    mom = alg.summaries.moments
    return {"mean": np.array([m["mean"] for m in mom]), "ess": np.array(alg.summaries.ESSs)}


#: Ratio of the Monte Carlo standard deviation of a particle filter's posterior mean (measured
#: across seeds on the benchmark model) to the naive sd / sqrt(ESS): resampling noise
#: accumulates along the run, so the error is a few times larger than one step's ESS implies.
PF_MC_INFLATION = 4.0


def _pf_agreement(ours: dict[str, Array], theirs: dict[str, Array], var: Array, N: int) -> dict:
    """Max z-score of the position-mean differences of two particle filters.

    z = |mean_a - mean_b| / se with se = PF_MC_INFLATION * sd * sqrt(1/ESS_a + 1/ESS_b + 1/N),
    sd the posterior standard deviation; the filters agree when max z < 6 over the compared
    steps and both coordinates.
    """
    T = min(len(ours["mean"]), len(theirs["mean"]))
    d = ours["mean"][:T, :2] - theirs["mean"][:T, :2]
    mc = var[:T, :2] * (1.0 / ours["ess"][:T, None] + 1.0 / theirs["ess"][:T, None] + 1.0 / N)
    zmax = float(np.max(np.abs(d) / (PF_MC_INFLATION * np.sqrt(mc))))
    return {
        "steps_compared": T,
        "max_abs_diff_m": float(np.max(np.abs(d))),
        "max_z": zmax,
        "agree": bool(zmax < 6.0),
    }


def _case_pf(sz: dict[str, Any]) -> dict[str, Any]:
    from roboloc.core import StateSpaceModel, Stream
    from roboloc.filters.fast import BootstrapUnicycleUwb
    from roboloc.filters.particle import ParticleFilter
    from roboloc.filters.run import run_filter

    N, T = sz["pf_N"], sz["pf_T"]
    p = _pf_problem(T, 5)
    pf = BootstrapUnicycleUwb(p["motion"], p["sensors"], n_particles=N)
    pf.run(p["prior"], p["u"], p["dt"], p["z"][:2], seed=0)  # warm
    runs = [pf.run(p["prior"], p["u"], p["dt"], p["z"], seed=1) for _ in range(2)]
    fast = min(runs, key=lambda r: r.runtime_s)
    mups = N * T / fast.runtime_s / 1e6
    ours = {"mean": fast.mean, "ess": fast.ess}
    res: dict[str, Any] = {
        "N": N,
        "T": T,
        "unit": "M particle-updates/s",
        "roboloc_fast": mups,
        "compute_limit": PF_COMPUTE_LIMIT,
        "fraction_of_limit": mups / PF_COMPUTE_LIMIT,
        "resampled_steps": int(fast.resampled.sum()),
        "peers": {},
    }
    Tn = min(T, sz["pf_T_numpy"])
    t, ref = _best(lambda: numpy_pf(p, N, Tn, seed=2), 1)
    var = ref["var"]
    e = {"cost": N * Tn / t / 1e6, "steps": Tn}
    e["ratio"] = mups / e["cost"]
    e.update(_pf_agreement(ours, ref, var, N))
    res["peers"]["numpy"] = e
    pk = _peer("particles")
    if pk is not None:
        Tp = min(T, sz["pf_T_particles"])
        t, out = _best(lambda: _particles_pf(pk, p, N, Tp, seed=3), 1)
        e = {"cost": N * Tp / t / 1e6, "steps": Tp}
        e["ratio"] = mups / e["cost"]
        e.update(_pf_agreement(ours, out, var, N))
        res["peers"]["particles"] = e
    Tr = min(T, sz["pf_T_ref"])
    model = StateSpaceModel(p["motion"], {f"uwb{j}": s for j, s in enumerate(p["sensors"])})
    tt = (np.arange(Tr) + 1) * p["dt"]
    stream = Stream.merge({f"uwb{j}": (tt, p["z"][:Tr, j]) for j in range(len(ANCHORS))})
    filt = ParticleFilter(n_particles=N, angle_indices=(2,))
    t, r = _best(lambda: run_filter(filt, model, p["prior"], stream, rng=4, t0=0.0, u0=p["u"]), 1)
    e = {"cost": N * Tr / t / 1e6, "steps": Tr}
    e["ratio"] = mups / e["cost"]
    e.update(_pf_agreement(ours, {"mean": r.mean, "ess": r.ess}, var, N))
    res["peers"]["roboloc_reference"] = e
    res["targets"] = {"particles": 10.0, "numpy": 3.0}
    return res


# --------------------------------------------------------------------------------------------
# grid filter
# --------------------------------------------------------------------------------------------


def _case_grid(sz: dict[str, Any]) -> dict[str, Any]:
    from roboloc.core import Gaussian
    from roboloc.filters.fast import grid_ranges_step
    from roboloc.filters.grid import Grid, GridFilter
    from roboloc.models import Gaussian1D
    from roboloc.models.motion import RandomWalk
    from roboloc.models.sensors import UwbRange

    grid = Grid.regular((0.0, 0.0), ROOM, sz["grid_res"])
    filt = GridFilter(grid, range_bias=None)  # the plain recursion the fast kernel computes
    motion = RandomWalk(2, 0.3)
    sensors = [UwbRange(a, tag_height=TAG_HEIGHT, noise=Gaussian1D(0.1, 0.05)) for a in ANCHORS]
    rng = np.random.default_rng(6)
    steps = sz["grid_steps"]
    truth = np.array([4.3, 2.9]) + np.cumsum(rng.standard_normal((steps, 2)) * 0.03, axis=0)
    z = np.stack([s.sample(truth, rng)[:, 0] for s in sensors], axis=1)
    b0 = filt.initialize(Gaussian(np.array([4.3, 2.9]), 0.3 * np.eye(2)))
    grid_ranges_step(filt, b0, motion, None, 0.1, sensors, z[0])  # warm
    fast_t, ref_t = [], []
    bf = br = b0
    maxd = 0.0
    for k in range(steps):
        t = time.perf_counter()
        bf, _ = grid_ranges_step(filt, bf, motion, None, 0.1, sensors, z[k])
        fast_t.append(time.perf_counter() - t)
        t = time.perf_counter()
        br, _ = filt.predict(br, motion, None, 0.1)
        for j, s in enumerate(sensors):
            br, _ = filt.update(br, s, z[k, j : j + 1])
        ref_t.append(time.perf_counter() - t)
        maxd = max(maxd, _maxdiff(bf.mean, br.mean))
    # best step, as the other cases report the best of repeated runs (the median is kept too)
    fast_ms = 1e3 * float(np.min(fast_t))
    ref_ms = 1e3 * float(np.min(ref_t))
    medians = {"fast_ms": 1e3 * float(np.median(fast_t)), "ref_ms": 1e3 * float(np.median(ref_t))}
    return {
        "cells": grid.n_cells,
        "shape": list(grid.shape),
        "resolution_m": sz["grid_res"],
        "unit": "ms/step",
        "roboloc_fast": fast_ms,
        "median": medians,
        "peers": {
            "roboloc_reference": {
                "cost": ref_ms,
                "ratio": ref_ms / fast_ms,
                "max_abs_diff": maxd,
                "tol": 1e-9,
                "agree": bool(maxd <= 1e-9),
            }
        },
        "target": {"max_ms": 20.0},
    }


# --------------------------------------------------------------------------------------------
# memory and compilation (subprocesses)
# --------------------------------------------------------------------------------------------

_MEM_SCRIPT = """
import json, sys
from roboloc.bench import _pf_problem
from roboloc.filters.fast import BootstrapUnicycleUwb


def hwm_mb():
    # VmHWM: this process's own peak RSS (ru_maxrss would include the parent's at fork)
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


N, T = int(sys.argv[1]), int(sys.argv[2])
p = _pf_problem(T, 5)
pf = BootstrapUnicycleUwb(p["motion"], p["sensors"], n_particles=10)
pf.run(p["prior"], p["u"], p["dt"], p["z"][:1], seed=0)
base = hwm_mb()
pf = BootstrapUnicycleUwb(p["motion"], p["sensors"], n_particles=N)
pf.run(p["prior"], p["u"], p["dt"], p["z"], seed=0)
print(json.dumps({"baseline_mb": base, "peak_mb": hwm_mb()}))
"""

_COMPILE_SCRIPT = """
import json, time
t = time.perf_counter()
from roboloc.filters.fast import compile_kernels
out = compile_kernels()
out["total_s"] = time.perf_counter() - t
print(json.dumps(out))
"""


def _subprocess_json(code: str, args: Sequence[str], env: dict[str, str] | None = None) -> Any:
    proc = subprocess.run(
        [sys.executable, "-c", code, *args],
        capture_output=True,
        text=True,
        check=False,
        env={**os.environ, **(env or {})},
        timeout=1800,
    )
    if proc.returncode != 0:
        raise RuntimeError(f"benchmark subprocess failed: {proc.stderr.strip()[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _case_memory(sz: dict[str, Any]) -> dict[str, Any]:
    out = _subprocess_json(_MEM_SCRIPT, [str(sz["mem_N"]), str(sz["mem_T"])])
    out["increment_mb"] = out["peak_mb"] - out["baseline_mb"]
    return {
        "N": sz["mem_N"],
        "T": sz["mem_T"],
        "unit": "MB (VmHWM: peak RSS of the whole process)",
        **out,
        "target": {"max_peak_mb": 300.0},
    }


def _case_compile(smoke: bool) -> dict[str, Any]:
    res: dict[str, Any] = {"unit": "s", "warm_cache": _subprocess_json(_COMPILE_SCRIPT, [])}
    if not smoke:
        with tempfile.TemporaryDirectory(prefix="roboloc-numba-") as d:
            res["cold_compile"] = _subprocess_json(_COMPILE_SCRIPT, [], {"NUMBA_CACHE_DIR": d})
    return res


# --------------------------------------------------------------------------------------------
# product path: the same log through roboloc's run entry point and through the peers
# --------------------------------------------------------------------------------------------

#: The product-path log: the paper's lab and its 4 UWB anchors, a smooth random drive and all
#: four ranges at 10 Hz (one epoch = 4 ranges), 2-D constant velocity (scenario format:
#: docs/scenario_format.md). ``duration`` is set per size.
PRODUCT_SCENARIO: dict[str, Any] = {
    "name": "product_ranges",
    "description": "benchmark log: 4 UWB anchors at 10 Hz along a smooth random drive",
    "dims": 2,
    "tag_height": 0.3,
    "world": {"preset": "paper_lab", "anchor_height": 2.0},
    "trajectory": {
        "kind": "smooth_random",
        "speed": 0.8,
        "rate_hz": 10.0,
        "accel": 2.0,
        "margin": 0.5,
    },
    "reference": {"sigma": 0.0005, "decision_fixes": False},
    "sensors": {
        "uwb_range": {
            "rate_hz": 10.0,
            "dropout": 0.0,
            "noise": {"family": "gaussian", "sigma": 0.1},
        }
    },
}
PRODUCT_RATE_HZ = 10.0
#: A product run shorter than this (s) is timed twice and the faster run kept.
_PRODUCT_REPEAT_BELOW_S = 30.0


def _product_api() -> Any:
    """The run entry point: ``roboloc.pipeline`` when present, else ``roboloc.localize``."""
    import importlib

    for name in ("roboloc.pipeline", "roboloc.localize"):
        try:
            mod = importlib.import_module(name)
        except ImportError:
            continue
        if all(hasattr(mod, a) for a in ("RunConfig", "localize", "plan_run")):
            return mod
    raise ConfigError("product benchmark: neither roboloc.pipeline nor roboloc.localize is usable")


def _product_log(ctx: dict[str, Any], epochs: int, seed: int) -> Path:
    """Simulate (once per run) and write the product-path log of ``epochs`` epochs; its folder."""
    from roboloc.sim.scenario import parse_scenario
    from roboloc.sim.simulate import simulate_to_dir

    key = f"log_{epochs}_{seed}"
    if key not in ctx:
        data = {**PRODUCT_SCENARIO, "duration": (epochs - 1) / PRODUCT_RATE_HZ}
        scen = parse_scenario(data, file="<bench product scenario>")
        folder = Path(ctx["tmp"]) / f"log_{epochs}_{seed}"
        t = time.perf_counter()
        simulate_to_dir(scen, folder, seed)
        ctx.setdefault("simulate_s", {})[str(epochs)] = time.perf_counter() - t
        ctx[key] = folder
    return Path(ctx[key])


def _product_config(api: Any, filt: str, n_particles: int | None = None) -> dict[str, Any]:
    """Run-config mapping: ``filt`` over the UWB ranges, 2-D constant velocity, default rest."""
    d: dict[str, Any] = {
        "filter": filt,
        "sensors": ["uwb_range"],
        "seed": 11,
        "motion": {"kind": "constant_velocity"},
    }
    if n_particles is not None:
        d["particles"] = {"n_particles": int(n_particles)}
    defaults = api.default_config_dict() if hasattr(api, "default_config_dict") else {}
    if "backend" in defaults:
        d["backend"] = "auto"  # the default: what a user gets
    # the benchmark model is plain 2-D CV + 4 ranges, the peers' model: no per-anchor bias
    # states, no innovation gate and the Gaussian update (all on by default in
    # roboloc.pipeline, the robust Student-t update among them)
    if "uwb_range" in defaults.get("bias", {}):
        d["bias"] = {"uwb_range": False}
    range_defaults = defaults.get("sensor", {}).get("uwb_range", {})
    sensor: dict[str, Any] = {}
    if "gate_prob" in range_defaults:
        sensor["gate_prob"] = 1.0
    if "robust" in range_defaults:
        sensor["robust"] = "none"
    if sensor:
        d["sensor"] = {"uwb_range": sensor}
    return d


def _toml_config(d: dict[str, Any]) -> str:
    """The run-config mapping of :func:`_product_config` as TOML text."""
    from roboloc.io.toml_write import dumps

    return dumps(d)


def _run_product(
    api: Any, folder: Path, cfg_dict: dict[str, Any]
) -> tuple[float, Any, Any, dict[str, Any]]:
    """Time ``localize(folder, config)`` (read + plan + filter); also the plan for the peers.

    A run shorter than ``_PRODUCT_REPEAT_BELOW_S`` is repeated and the faster one kept.

    Returns ``(wall_s, estimate, plan, arrays)``; ``arrays`` holds the log's ranges as
    ``z`` (T, 4) in the model's sensor order and the epoch times ``t`` (T,).
    """
    from roboloc.io.log import read_log

    cfg = api.RunConfig.from_dict(cfg_dict)
    wall = math.inf
    for _ in range(2):  # best of 2 when a run is short, as the kernel cases take their best
        t0 = time.perf_counter()
        est = api.localize(folder, cfg)
        wall = min(wall, time.perf_counter() - t0)
        if wall > _PRODUCT_REPEAT_BELOW_S:
            break
    log_ = read_log(folder)
    plan = api.plan_run(log_, cfg)
    df = log_.tables["uwb_range"]
    names = [str(n) for n in plan.model.sensors]
    ids = [n.split("/", 1)[1] for n in names]
    t_all = df["t"].to_numpy(dtype=np.float64)
    t = np.unique(t_all)
    z = np.full((t.size, len(ids)), np.nan)
    for j, a in enumerate(ids):
        sel = (df["anchor_id"].astype(str) == a).to_numpy()
        z[np.searchsorted(t, t_all[sel]), j] = df["range_m"].to_numpy(dtype=np.float64)[sel]
    if np.isnan(z).any():
        raise ConfigError(f"{folder}: product benchmark log must hold every range at every epoch")
    return wall, est, plan, {"z": z, "t": t, "names": names}


def _cli_run(folder: Path, cfg_dict: dict[str, Any], work: Path) -> float:
    """Wall time (s) of ``roboloc run`` in a subprocess on ``folder`` (start-up and writing too)."""
    cfg = work / f"run_{cfg_dict['filter']}.toml"
    cfg.write_text(_toml_config(cfg_dict), encoding="utf-8")
    est = work / f"est_{cfg_dict['filter']}"
    cmd = [sys.executable, "-m", "roboloc.cli.main", "run", str(folder), "--out", str(est)]
    cmd += ["--config", str(cfg), "--overwrite"]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False, timeout=7200)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"roboloc run failed: {proc.stderr.strip()[-2000:]}")
    return wall


def _filterpy_ekf_loop(fp: Any, plan: Any, arr: dict[str, Any]) -> Array:
    """FilterPy EKF: predict + one scalar update per range, on the plan's model and prior."""
    model, z, t = plan.model, arr["z"], arr["t"]
    sens = [model.sensors[n] for n in arr["names"]]
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.1
    ekf = fp.ExtendedKalmanFilter(dim_x=plan.prior.mean.size, dim_z=1)
    ekf.x, ekf.P = plan.prior.mean.copy(), plan.prior.cov.copy()
    m0 = plan.prior.mean
    ekf.F, ekf.Q = model.motion.F(m0, None, dt), model.motion.Q(m0, None, dt)
    R = [s.R() for s in sens]
    out = np.empty((z.shape[0], ekf.x.size))
    for k in range(z.shape[0]):
        if k > 0:
            ekf.predict()
        for j, s in enumerate(sens):
            ekf.R = R[j]
            ekf.update(z[k, j : j + 1], HJacobian=s.H, Hx=s.h)
        out[k] = ekf.x
    return out


def _filterpy_ukf_loop(fp: Any, plan: Any, arr: dict[str, Any]) -> Array:
    """FilterPy UKF (Merwe points with the run's alpha, beta, kappa) on the same model."""
    model, z, t = plan.model, arr["z"], arr["t"]
    sens = [model.sensors[n] for n in arr["names"]]
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.1
    n = plan.prior.mean.size
    F = model.motion.F(plan.prior.mean, None, dt)
    f = plan.filt
    pts = fp.MerweScaledSigmaPoints(n, alpha=f.alpha, beta=f.beta, kappa=f.kappa)
    ukf = fp.UnscentedKalmanFilter(
        dim_x=n, dim_z=1, dt=dt, hx=sens[0].h, fx=lambda x, dt: F @ x, points=pts
    )
    ukf.x, ukf.P = plan.prior.mean.copy(), plan.prior.cov.copy()
    ukf.Q = model.motion.Q(plan.prior.mean, None, dt)
    R = [s.R() for s in sens]
    out = np.empty((z.shape[0], n))
    for k in range(z.shape[0]):
        if k > 0:
            ukf.predict()
        for j, s in enumerate(sens):
            # roboloc redraws the sigma points before every update (see roboloc.filters.ukf)
            ukf.sigmas_f = ukf.points_fn.sigma_points(ukf.x, ukf.P)
            ukf.update(z[k, j : j + 1], R=R[j], hx=s.h)
        out[k] = ukf.x
    return out


def numpy_pf_cv(
    plan: Any, arr: dict[str, Any], N: int, seed: int, thr: float = 0.5
) -> dict[str, Array]:
    """A plain vectorised numpy bootstrap PF on the plan's linear-Gaussian motion and ranges.

    x_k = F x_{k-1} + L e (L L^T = Q, e ~ N(0, I)); weights multiplied by
    prod_j N(z_j; sqrt(|p - a_j|^2 + (a_zj - h_tag)^2) + b_j, sigma_j^2); systematic
    resampling after an epoch's updates when ESS < thr N (eq. 46-51 with the prior as
    proposal).
    """
    model, z, t = plan.model, arr["z"], arr["t"]
    sens = [model.sensors[n] for n in arr["names"]]
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.1
    F, Q = model.motion.F(plan.prior.mean, None, dt), model.motion.Q(plan.prior.mean, None, dt)
    L = np.linalg.cholesky(Q)
    anchors = np.array([np.asarray(s.anchor, float)[:2] for s in sens])
    dz2 = np.array([(np.asarray(s.anchor, float)[2] - s.tag_height) ** 2 for s in sens])
    bias = np.array([float(s.noise.bias) for s in sens])
    var = np.array([float(s.noise.sigma) ** 2 for s in sens])
    rng = np.random.default_rng(seed)
    x = plan.prior.sample(N, rng)
    n = x.shape[1]
    lw = np.zeros(N)
    T = z.shape[0]
    mean, pvar, ess = np.empty((T, n)), np.empty((T, n)), np.empty(T)
    for k in range(T):
        if k > 0:
            x = x @ F.T + rng.standard_normal((N, n)) @ L.T
        dx = x[:, None, 0] - anchors[None, :, 0]
        dy = x[:, None, 1] - anchors[None, :, 1]
        r = (z[k] - np.sqrt(dx * dx + dy * dy + dz2) - bias) / np.sqrt(var)
        lw = lw - 0.5 * np.sum(r * r, axis=1)
        w = np.exp(lw - lw.max())
        w /= w.sum()
        ess[k] = 1.0 / np.sum(w * w)
        mean[k] = w @ x
        pvar[k] = w @ (x - mean[k]) ** 2
        if ess[k] < thr * N:
            c = np.cumsum(w)
            c /= c[-1]
            u = (np.arange(N) + rng.random()) / N
            x = x[np.minimum(np.searchsorted(c, u, "right"), N - 1)]
            lw = np.zeros(N)
    return {"mean": mean, "var": pvar, "ess": ess}


def _warm_product(api: Any, ctx: dict[str, Any], cfg: dict[str, Any]) -> float:
    """Wall time (s) of a first run on a 20-epoch log: JIT compile or cache load, imports.

    Timed separately so the product figures are steady-state, as a user's second run is.
    """
    folder = _product_log(ctx, 20, 99)
    t0 = time.perf_counter()
    api.localize(folder, api.RunConfig.from_dict(cfg))
    return time.perf_counter() - t0


#: Standalone product-path scripts in ``benchmarks/`` and the arguments the full run passes
#: (``{work}`` is a temporary folder); each writes its figures with ``--json``.
PRODUCT_SCRIPTS: dict[str, tuple[str, ...]] = {
    "product_gaussian.py": ("--repeat", "1"),
    "product_particle.py": ("--repeat", "1"),
    "product_grid.py": ("--work", "{work}", "--backends", "compiled", "--repeat", "1"),
    "product_io.py": ("--work", "{work}", "--repeat", "1"),
    "product_eskf.py": (),
}


def _scripts_dir() -> Path:
    """``benchmarks/`` of the source tree (absent in an installed, non-editable package)."""
    return Path(__file__).resolve().parents[2] / "benchmarks"


def _case_product_scripts(smoke: bool, ctx: dict[str, Any]) -> dict[str, Any]:
    """Run the standalone product scripts (full runs only) and collect their JSON figures.

    A script that exits non-zero counts as a failed check (``agree`` False).
    """
    where = _scripts_dir()
    found = [n for n in PRODUCT_SCRIPTS if (where / n).is_file()]
    res: dict[str, Any] = {
        "group": "product",
        "unit": "s (wall of each script)",
        "dir": str(where),
        "found": found,
        "missing": [n for n in PRODUCT_SCRIPTS if n not in found],
        "peers": {},
        "scripts": {},
    }
    if smoke:
        res["skipped"] = "smoke run: the scripts take minutes each; run without --smoke"
        return res
    for name in found:
        work = Path(ctx["tmp"]) / name.removesuffix(".py")
        work.mkdir(parents=True, exist_ok=True)
        out = work / "figures.json"
        args = [a.replace("{work}", str(work)) for a in PRODUCT_SCRIPTS[name]]
        cmd = [sys.executable, str(where / name), *args, "--json", str(out)]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False, timeout=7200)
        entry: dict[str, Any] = {
            "cmd": " ".join(cmd[1:]),
            "wall_s": time.perf_counter() - t0,
            "exit_code": proc.returncode,
            "stdout_tail": proc.stdout.strip()[-3000:],
        }
        if proc.returncode != 0:
            entry["stderr_tail"] = proc.stderr.strip()[-2000:]
        if out.is_file():
            entry["figures"] = json.loads(out.read_text(encoding="utf-8"))
        res["scripts"][name] = entry
        res["peers"][name] = {
            "cost": entry["wall_s"],
            "ratio": math.nan,
            "agree": proc.returncode == 0,
        }
    return res


def _product_common(api: Any, est: Any, wall: float, T: int) -> dict[str, Any]:
    resolved = dict(getattr(est, "resolved", {}) or {})
    return {
        "group": "product",
        "entry_point": f"{api.__name__}.localize (read log + plan + filter)",
        "epochs": T,
        "ranges": 4 * T,
        "roboloc_wall_s": wall,
        "roboloc_filter_s": float(getattr(est, "runtime_s", float("nan"))),
        "backend": resolved.get("backend", "reference (no backend choice in this version)"),
        "backend_reason": resolved.get("backend_reason"),
        "peers": {},
    }


def _case_product_gaussian(sz: dict[str, Any], ctx: dict[str, Any], which: str) -> dict[str, Any]:
    api = _product_api()
    T = sz["product_T"]
    folder = _product_log(ctx, T, 21)
    cfg = _product_config(api, which)
    warm = _warm_product(api, ctx, cfg)
    wall, est, plan, arr = _run_product(api, folder, cfg)
    res = _product_common(api, est, wall, T)
    res["first_call_s"] = warm
    res["unit"] = "us/epoch"
    res["roboloc_fast"] = 1e6 * wall / T
    res["simulate_s"] = ctx.get("simulate_s", {}).get(str(T))
    if which == "ekf" and sz["product_cli"]:
        cli = _cli_run(folder, cfg, Path(ctx["tmp"]))
        res["cli_wall_s"] = cli
        res["cli_us_per_epoch"] = 1e6 * cli / T
    fp = _peer("filterpy")
    if fp is not None:
        loop = _filterpy_ekf_loop if which == "ekf" else _filterpy_ukf_loop
        # the peer's cost per epoch is constant: a long log may time it on its first epochs
        Tp = min(T, sz["product_peer_T"].get(which, T))
        part = {**arr, "z": arr["z"][:Tp], "t": arr["t"][:Tp]}
        t, m = _best(lambda: loop(fp, plan, part), 1)
        e = _peer_entry(1e6 * t / Tp, res["roboloc_fast"], est.mean[:Tp], m, 1e-9)
        e["epochs"] = Tp
        e["what"] = "loop over in-memory arrays (no log reading), same model, prior and data"
        res["peers"]["filterpy"] = e
    res["target"] = {"peer": "filterpy", "min_ratio": 30.0 if which == "ekf" else 100.0}
    return res


def _case_product_pf(sz: dict[str, Any], ctx: dict[str, Any]) -> dict[str, Any]:
    api = _product_api()
    N, T = sz["product_pf_N"], sz["product_pf_T"]
    folder = _product_log(ctx, T, 22)
    cfg = _product_config(api, "pf", N)
    warm = _warm_product(api, ctx, cfg)
    wall, est, plan, arr = _run_product(api, folder, cfg)
    res = _product_common(api, est, wall, T)
    res["first_call_s"] = warm
    mups = N * T / wall / 1e6
    res.update({"N": N, "unit": "M particle-updates/s", "roboloc_fast": mups})
    res["roboloc_us_per_epoch"] = 1e6 * wall / T
    t, ref = _best(lambda: numpy_pf_cv(plan, arr, N, seed=23), 1)
    e: dict[str, Any] = {"cost": N * T / t / 1e6, "steps": T, "us_per_epoch": 1e6 * t / T}
    e["ratio"] = mups / e["cost"]
    ours = {"mean": np.asarray(est.mean), "ess": np.asarray(est.ess)}
    e.update(_pf_agreement(ours, ref, ref["var"], N))
    e["what"] = "vectorised numpy bootstrap PF on in-memory arrays, same model, prior and data"
    res["peers"]["numpy"] = e
    res["targets"] = {"min_mups": 10.0, "numpy": 3.0}
    return res


# --------------------------------------------------------------------------------------------
# driver
# --------------------------------------------------------------------------------------------


def _met(name: str, r: dict[str, Any]) -> bool | None:
    if name in ("kf", "kf_batch", "ekf", "ukf", "product_ekf", "product_ukf"):
        peer = r["peers"].get(r["target"]["peer"])
        return None if peer is None else bool(peer["ratio"] >= r["target"]["min_ratio"])
    if name == "product_pf":
        ok = [r["roboloc_fast"] >= r["targets"]["min_mups"]]
        ok += [r["peers"][k]["ratio"] >= v for k, v in r["targets"].items() if k in r["peers"]]
        return bool(all(ok))
    if name == "pf":
        ok = [r["peers"][k]["ratio"] >= v for k, v in r["targets"].items() if k in r["peers"]]
        return bool(all(ok)) if ok else None
    if name == "grid":
        return bool(r["roboloc_fast"] <= r["target"]["max_ms"])
    if name == "memory":
        return bool(r["peak_mb"] <= r["target"]["max_peak_mb"])
    return None


def _expand(cases: Sequence[str] | None) -> list[str]:
    """Case names with group names (:data:`GROUPS`) expanded, in :data:`CASES` order."""
    if cases is None:
        return list(CASES)
    want: list[str] = []
    for c in cases:
        want.extend(GROUPS.get(c, (c,)))
    bad = [c for c in want if c not in CASES]
    if bad:
        raise ConfigError(
            f"cases: unknown {bad}; expected names from {list(CASES)} or groups {list(GROUPS)}"
        )
    return [c for c in CASES if c in want]


def _run_case(name: str, sz: dict[str, Any], ctx: dict[str, Any], smoke: bool) -> dict[str, Any]:
    if name in ("product_ekf", "product_ukf"):
        return _case_product_gaussian(sz, ctx, name.split("_", 1)[1])
    if name == "product_pf":
        return _case_product_pf(sz, ctx)
    if name == "product_scripts":
        return _case_product_scripts(smoke, ctx)
    if name == "compile":
        return _case_compile(smoke)
    simple: dict[str, Callable[[dict[str, Any]], dict[str, Any]]] = {
        "kf": _case_kf,
        "kf_batch": _case_kf_batch,
        "ekf": lambda s: _case_ekf_ukf(s, "ekf"),
        "ukf": lambda s: _case_ekf_ukf(s, "ukf"),
        "pf": _case_pf,
        "grid": _case_grid,
        "memory": _case_memory,
    }
    r = simple[name](sz)
    r["group"] = "kernel"
    return r


def _disagreements(results: dict[str, Any]) -> list[str]:
    """``case/peer`` of every failed agreement check."""
    return [
        f"{name}/{peer}"
        for name, r in results.items()
        for peer, p in r.get("peers", {}).items()
        if not p.get("agree", True)
    ]


def run_benchmarks(
    out: Path, smoke: bool = False, cases: Sequence[str] | None = None
) -> dict[str, Any]:
    """Run the benchmark cases and write ``out / "bench.json"``.

    Parameters
    ----------
    out : Path
        Output folder (created if needed).
    smoke : bool
        Tiny sizes (seconds), for tests; the figures are then meaningless.
    cases : sequence of str, optional
        Subset of :data:`CASES`, or group names of :data:`GROUPS` (``"product"``: the
        product path, what ``roboloc run`` executes; ``"kernel"``: the compiled kernels
        alone). Default all.

    Returns
    -------
    dict
        ``{"machine": ..., "load": ..., "smoke": ..., "sizes": ..., "cases": {name: result},
        "agreement_ok": bool, "disagreements": [...]}``; each result has its ``group``
        (``"product"`` or ``"kernel"``), the roboloc cost, per-peer cost, ratio and agreement,
        and ``target_met`` (True / False / None when not measurable).

    Raises
    ------
    ConfigError
        If a case name is unknown.
    """
    names = _expand(cases)
    sz = _SIZES[bool(smoke)]
    results: dict[str, Any] = {}
    load_before = _loadavg()
    with tempfile.TemporaryDirectory(prefix="roboloc-bench-") as tmp:
        ctx: dict[str, Any] = {"tmp": tmp}
        for name in names:
            t0 = time.perf_counter()
            log.info("benchmark %s ...", name)
            r = _run_case(name, sz, ctx, smoke)
            r["target_met"] = _met(name, r)
            r["wall_s"] = time.perf_counter() - t0
            results[name] = r
    bad = _disagreements(results)
    report = {
        "machine": machine_info(),
        "load": {"before": load_before, "after": _loadavg()},
        "smoke": bool(smoke),
        "sizes": sz,
        "cases": results,
        "agreement_ok": not bad,
        "disagreements": bad,
    }
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tmpf = out / ".bench.json.tmp"
    tmpf.write_text(json.dumps(report, indent=2, default=float), encoding="utf-8")
    os.replace(tmpf, out / "bench.json")
    if bad:
        log.error("benchmark agreement check failed: %s", ", ".join(bad))
    return report


def _loadavg() -> list[float] | None:
    """The 1, 5 and 15 minute load averages (None where the platform has none)."""
    try:
        return [float(v) for v in os.getloadavg()]
    except OSError:
        return None


def _fmt_scripts(r: dict[str, Any]) -> list[str]:
    if "skipped" in r:
        return [f"{'product_scripts':<12} {', '.join(r['found']) or 'none found'}: {r['skipped']}"]
    lines = []
    for name, e in r["scripts"].items():
        lines.append(f"{'product_scripts':<12} {name}: exit {e['exit_code']}, {e['wall_s']:.1f} s")
        lines.extend("    " + ln for ln in e["stdout_tail"].splitlines()[-12:])
    if r["missing"]:
        lines.append(f"{'':<12} not present: {', '.join(r['missing'])}")
    return lines


def _fmt_product(name: str, r: dict[str, Any]) -> list[str]:
    lines = []
    cost = f"{r['roboloc_fast']:.4g}"
    first = True
    for pn, p in r["peers"].items():
        lines.append(
            f"{name if first else '':<12} {cost if first else '':>12} {pn:<18} "
            f"{p['cost']:>12.4g} {p['ratio']:>8.2f} {p.get('agree')!s:>6}  "
            f"{r['target_met'] if first else ''}"
        )
        first = False
    if first:
        lines.append(f"{name:<12} {cost:>12}  (peer not installed)  target met: {r['target_met']}")
    extra = f"    {r['epochs']} epochs x 4 ranges, backend: {r['backend']}"
    if "N" in r:
        extra += f", N = {r['N']}, {r['roboloc_us_per_epoch']:.4g} us/epoch"
    if "cli_us_per_epoch" in r:
        extra += f"; `roboloc run` subprocess {r['cli_us_per_epoch']:.4g} us/epoch"
    if "first_call_s" in r:
        extra += f"; first run on a 20-epoch log {r['first_call_s']:.2f} s (JIT compile or load)"
    short = [
        f"{pn} timed on its first {p['epochs']}"
        for pn, p in r["peers"].items()
        if p.get("epochs", r["epochs"]) < r["epochs"]
    ]
    if short:
        extra += "; " + ", ".join(short) + " epochs"
    lines.append(extra)
    return lines


def format_table(report: dict[str, Any]) -> str:
    """A plain-text table of a :func:`run_benchmarks` report (product path first)."""
    m = report["machine"]
    load = report.get("load", {}).get("before")
    lines = [
        f"machine: {m['cpu']}, {m['cores']} cores, numba threads {m['numba_threads']}, "
        f"numpy {m['versions']['numpy']}, numba {m['versions']['numba']}"
        + (f", load average {load[0]:.2f} at start" if load else "")
    ]
    if m["env"]:
        lines.append("env: " + ", ".join(f"{k}={v}" for k, v in m["env"].items()))
    head = (
        f"{'case':<12} {'roboloc':>12} {'peer':<18} {'peer cost':>12} {'ratio':>8} "
        f"{'agree':>6}  target met"
    )
    cases = report["cases"]
    prod = [n for n in cases if cases[n].get("group") == "product"]
    kern = [n for n in cases if n not in prod]
    if prod:
        lines.append(
            "PRODUCT PATH: the same log through localize (read + plan + filter, what "
            "`roboloc run` executes) and through the peer on identical data and model"
        )
        lines.append(head)
        for name in prod:
            if name == "product_scripts":
                lines.extend(_fmt_scripts(cases[name]))
            else:
                lines.extend(_fmt_product(name, cases[name]))
        lines.append(
            "units: product_ekf/product_ukf us/epoch (ratio = peer / roboloc), product_pf "
            "M particle-updates/s (ratio = roboloc / peer)"
        )
    if kern:
        lines.append(
            "KERNEL ONLY: roboloc.filters.fast called directly on arrays (not what "
            "`roboloc run` executes)"
        )
        lines.append(head)
    for name in kern:
        r = cases[name]
        if name == "memory":
            lines.append(
                f"{name:<12} {r['peak_mb']:>9.1f} MB  (baseline {r['baseline_mb']:.1f}"
                f" MB, N={r['N']})  target met: {r['target_met']}"
            )
            continue
        if name == "compile":
            w = r["warm_cache"]["total_s"]
            c = r.get("cold_compile", {}).get("total_s")
            cs = f", cold compile {c:.1f} s" if c is not None else ""
            lines.append(f"{name:<12} first call with warm cache {w:.2f} s{cs}")
            continue
        cost = f"{r['roboloc_fast']:.3g} {r['unit'].split('/')[0] if 'M ' in r['unit'] else ''}"
        first = True
        for pn, p in r["peers"].items():
            lines.append(
                f"{name if first else '':<12} {cost if first else '':>12} {pn:<18} "
                f"{p['cost']:>12.4g} {p['ratio']:>8.1f} {p.get('agree')!s:>6}  "
                f"{r['target_met'] if first else ''}"
            )
            first = False
        if first:
            lines.append(f"{name:<12} {cost:>12}  target met: {r['target_met']}")
    if kern:
        lines.append(
            "units: kf/ekf/ukf us/step, kf_batch us/series-step, pf M particle-updates/s "
            "(ratio = roboloc / peer), grid ms/step"
        )
    ok = report["agreement_ok"]
    lines.append(
        "agreement checks: "
        + ("all passed" if ok else "FAILED: " + ", ".join(report.get("disagreements", [])))
    )
    return "\n".join(lines)
