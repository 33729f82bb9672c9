"""Product-path benchmark of the error-state EKF (issue 9, "One engine", Performance table).

A simulated 3-D flight -- a 100 Hz IMU as control and ~400 Hz UWB TDOA of 8 anchor pairs with
a lever arm, the UTIL flight's rates -- goes through :func:`roboloc.filters.run.run_filter`
(the loop ``roboloc run`` uses) with :class:`~roboloc.filters.eskf.ErrorStateEKF` on
:class:`~roboloc.models.inertial3d.Inertial3D` (``error_state=True``, 15 states), once on the
compiled backend (``backend="compiled"``, the ``eskf`` backend) and once on the reference Python
path. The flight is a known trajectory (a slow circle inside the anchors, yaw ``--yaw0`` +- 1
rad): the IMU is its zero-order-hold reading plus biases and white noise of the model's
densities, each TDOA ``Tdoa3D.sample`` at the true state. Printed: loop times
(``FilterResult.runtime_s``; the compiled run is repeated after a warm-up call so numba's
compile / cache load is not counted), the speed-up and the largest differences of the two
paths (means, covariances, NIS). ``--yaw0 3.0`` sweeps the yaw through a half turn, where the
reference's ``so3_log`` amplifies round-off (see :mod:`roboloc.filters.backends.eskf`).

Run::

    python benchmarks/product_eskf.py [--seconds 60] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np

from roboloc.core import Gaussian, StateSpaceModel, Stream
from roboloc.filters.eskf import ErrorStateEKF
from roboloc.filters.run import run_filter
from roboloc.models.inertial3d import GRAVITY, Inertial3D, Tdoa3D, so3_exp, so3_log
from roboloc.models.noise import Gaussian1D

ANCHORS = np.array(
    [
        [-3, -3, 0.2],
        [3, -3, 2.8],
        [3, 3, 0.2],
        [-3, 3, 2.8],
        [0, -3.5, 1.5],
        [0, 3.5, 0.3],
        [-3.5, 0, 2.6],
        [3.5, 0, 0.4],
    ],
    float,
)
LEVER = np.array([0.01, -0.02, 0.09])


def _trajectory(t: np.ndarray, yaw0: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Known flight: position (T, 3) m on a slow circle inside the anchors, its acceleration
    (T, 3) m/s^2 and attitude rotation vectors (T, 3) rad (yaw ``yaw0`` +- 1 rad, small
    roll / pitch)."""
    w = 2 * np.pi / 20.0
    p = np.column_stack([1.5 * np.cos(w * t), 1.5 * np.sin(w * t), 1.2 + 0.3 * np.sin(0.5 * w * t)])
    a = np.column_stack(
        [
            -1.5 * w**2 * np.cos(w * t),
            -1.5 * w**2 * np.sin(w * t),
            -0.3 * (0.5 * w) ** 2 * np.sin(0.5 * w * t),
        ]
    )
    yaw = yaw0 + np.sin(0.3 * t)
    roll, pitch = 0.05 * np.sin(0.7 * t), 0.04 * np.cos(0.5 * t)
    R = np.stack([_rz(y) @ _ry(q) @ _rx(r) for y, q, r in zip(yaw, pitch, roll, strict=True)])
    return p, a, so3_log(R)


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def make_problem(
    seconds: float,
    imu_hz: float = 100.0,
    tdoa_hz: float = 400.0,
    yaw0: float = 0.0,
    seed: int = 0,
) -> tuple[StateSpaceModel, Gaussian, Stream, np.ndarray]:
    """``(model, prior, stream, u0)`` of a simulated flight along :func:`_trajectory`.

    The IMU is the model-consistent zero-order-hold reading of the known trajectory
    (``omega = Log(R_k^T R_k+1) / dt``, specific force at the mid-interval attitude) plus
    biases and white noise of the model's densities; each TDOA is ``Tdoa3D.sample`` at the
    true state at its time.
    """
    rng = np.random.default_rng(seed)
    sa, sg = 0.05, 0.005
    motion = Inertial3D(sa, sg, 1e-3, 1e-4, error_state=True)
    names = [f"uwb_tdoa/{i}" for i in range(8)]
    sensors = {
        nm: Tdoa3D(ANCHORS[i], ANCHORS[(i + 3) % 8], LEVER, Gaussian1D(0.05), 15, error_state=True)
        for i, nm in enumerate(names)
    }
    model = StateSpaceModel(motion, sensors, frozenset({"imu"}))
    dt = 1.0 / imu_hz
    tu = np.arange(0.0, seconds + dt / 2, dt)
    p, _, phi = _trajectory(tu, yaw0)
    _, a_mid, _ = _trajectory(tu[:-1] + dt / 2, yaw0)
    Rk = so3_exp(phi)
    delta = so3_log(np.einsum("tji,tjk->tik", Rk[:-1], Rk[1:]))
    Rm = Rk[:-1] @ so3_exp(0.5 * delta)
    f_b = np.einsum("tji,tj->ti", Rm, a_mid - np.array([0.0, 0.0, -GRAVITY]))
    bias = np.array([0.05, -0.03, 0.02, 3e-3, -2e-3, 1e-3])
    noise = np.hstack([sa, sa, sa, sg, sg, sg]) / np.sqrt(dt)
    u = np.hstack([f_b, delta / dt]) + bias + noise * rng.standard_normal((tu.size - 1, 6))
    tu = tu[:-1]
    tz = np.arange(0.5 / tdoa_hz, seconds - dt, 1.0 / tdoa_hz)
    pz, _, phiz = _trajectory(tz, yaw0)
    xz = np.hstack([pz, np.zeros_like(pz), phiz, np.broadcast_to(bias, (tz.size, 6))])
    z = np.array([float(sensors[names[j % 8]].sample(xz[j], rng)[0]) for j in range(tz.size)])
    t_all = np.r_[tu, tz]
    s_all = np.asarray(["imu"] * tu.size + [names[j % 8] for j in range(tz.size)])
    Z = np.full((t_all.size, 6), np.nan)
    Z[: tu.size] = u
    Z[tu.size :, 0] = z
    width = np.r_[np.full(tu.size, 6), np.ones(tz.size, dtype=np.int64)]
    o = np.argsort(t_all, kind="stable")
    stream = Stream.from_arrays(t_all[o], s_all[o], Z[o], width=width[o])
    v0 = np.array([0.0, 1.5 * 2 * np.pi / 20.0, 0.3 * 0.5 * 2 * np.pi / 20.0])
    x0 = np.r_[p[0] + 0.1, v0, phi[0] + 0.02, np.zeros(6)]
    sd = np.r_[[0.2] * 3, [0.1] * 3, [0.05] * 3, [0.1] * 3, [0.01] * 3]
    return model, Gaussian(x0, np.diag(sd**2)), stream, u[0]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument(
        "--yaw0", type=float, default=0.0, help="mean yaw (rad); 3.0 sweeps through a half turn"
    )
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    t_sim = time.perf_counter()
    model, prior, stream, u0 = make_problem(args.seconds, yaw0=args.yaw0)
    t_sim = time.perf_counter() - t_sim
    kw: dict[str, Any] = dict(u0=u0, gate_prob={nm: 0.999 for nm in model.sensors})
    filt = ErrorStateEKF()
    t_first = time.perf_counter()
    run_filter(filt, model, prior, stream, backend="compiled", **kw)  # compile / cache load
    t_first = time.perf_counter() - t_first
    t_fast = time.perf_counter()
    fast = run_filter(filt, model, prior, stream, backend="compiled", **kw)
    t_fast = time.perf_counter() - t_fast
    t_ref = time.perf_counter()
    ref = run_filter(filt, model, prior, stream, backend="reference", **kw)
    t_ref = time.perf_counter() - t_ref
    n_upd = sum(int(s.accepted.size) for s in ref.traces.values())
    nis = max(float(np.max(np.abs(fast.traces[k].nis - ref.traces[k].nis))) for k in ref.traces)
    out = {
        "seconds": args.seconds,
        "yaw0": args.yaw0,
        "n_epochs": int(ref.t.size),
        "n_updates": n_upd,
        "n_gated": int(sum(ref.n_gated.values())),
        "simulate_s": t_sim,
        "backend": fast.backend,
        "reference_loop_s": float(ref.runtime_s),
        "compiled_loop_s": float(fast.runtime_s),
        "reference_run_filter_s": t_ref,
        "compiled_run_filter_s": t_fast,
        "compiled_first_call_s": t_first,
        "speedup_loop": float(ref.runtime_s / fast.runtime_s),
        "max_abs_diff_mean": float(np.max(np.abs(fast.mean - ref.mean))),
        "max_abs_diff_cov": float(np.max(np.abs(fast.cov - ref.cov))),
        "max_abs_diff_nis": nis,
    }
    for k, v in out.items():
        print(f"{k:>24}: {v:.6g}" if isinstance(v, float) else f"{k:>24}: {v}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
