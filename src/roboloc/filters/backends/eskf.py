"""The compiled error-state EKF backend: :class:`ErrorStateEKF` on the 3-D inertial model.

:func:`supports` accepts an :class:`~roboloc.filters.eskf.ErrorStateEKF` (attitude slice
(6, 9)) on an :class:`~roboloc.models.inertial3d.Inertial3D` motion with ``error_state=True``
(15 states, or 9 without biases) whose sensors are
:class:`~roboloc.models.inertial3d.Tdoa3D` (``error_state=True``, the model's state dimension;
any noise family: ``h`` adds ``noise.mean``, ``R = noise.var``) or any sensor with a compiled
form (``compiled_spec()``, :mod:`roboloc.models._spec`: e.g. a
:class:`~roboloc.models.sensors.Barometer` or a 3-D
:class:`~roboloc.models.sensors.PositionFix`, through the shared blocks of
:mod:`roboloc.models._blocks`) and no residual function, with a Gaussian prior of the model's
dimension; the Student-t update of ``ErrorStateEKF(robust=...)`` (variational Bayes, the
Gaussian backend's) included. With ``consider`` under ``consider_mode = "analysis"`` the
motion may be a :class:`~roboloc.models.augment.GaussMarkovBiasMotion` over that
:class:`Inertial3D` whose appended states are exactly the consider slice, and a TDOA a
:class:`~roboloc.models.augment.BiasedTdoa` on one of them (``bias.uwb_tdoa = "consider"``):
the kernel then carries the plain filter's covariance ``P_f`` beside the actual error
covariance, takes gain, gate and Student-t weight from ``P_f`` and updates the actual
covariance with that gain in Joseph form (:class:`~roboloc.filters.eskf.ErrorStateEKF`).
Anything else gets the reason naming the piece (the Schmidt-Kalman consider update, runs on
the reference path). These are the models the
``inertial3d`` runs build (:mod:`roboloc.pipeline.build`: the IMU as control, UWB TDOA with
the tag's lever arm). :func:`run` walks the whole :class:`~roboloc.core.schedule.Schedule` with
the compiled loop of :mod:`roboloc.filters.backends._eskf_kernels`, in blocks of epochs with
the state carried between them (as the Gaussian backend,
:func:`~roboloc.filters.backends.gaussian.run_blocks`), and returns the same
:class:`~roboloc.core.result.FilterResult` as the reference path, to round-off: the EKF
prediction (nominal mean through ``f``, P' = F P F^T + Q on the local attitude error, eq. 27
generalised), the Joseph-form update of the error state (eq. 18, 23, 24 generalised; the one
:func:`~roboloc.filters.backends._gaussian_update.kalman_update`, noise scaled per measurement by
``schedule.upd_rscale``, with its Student-t weight where ``robust`` names the sensor), the
multiplicative attitude injection and the covariance reset (Sola 2017, eqs. 282-287), the same
gating, traces and cross covariances P F^T. A numerical failure raises
:class:`~roboloc.errors.NumericalError` with the reference's text, prefixed with the stream
position of the measurement; a prediction without an IMU control raises the model's
:class:`~roboloc.errors.ModelError`.

Agreement with the reference is to round-off (~1e-14 on means, ~1e-16 on covariances on the
UTIL flight and on simulated flights), through a half turn of the attitude too: both take
``Log`` by the same quaternion route, which is well conditioned at every angle.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from roboloc.core.belief import Gaussian
from roboloc.core.result import FilterResult
from roboloc.core.schedule import Schedule
from roboloc.errors import RobolocError, ShapeError
from roboloc.filters.backends.gaussian import (
    _Buffers,
    finish,
    initial_state,
    run_blocks,
    update_rscale,
)
from roboloc.filters.eskf import ErrorStateEKF
from roboloc.filters.kalman import _as_gaussian
from roboloc.models.augment import BiasedTdoa, GaussMarkovBiasMotion
from roboloc.models.inertial3d import Inertial3D, Tdoa3D, missing_control_error

__all__ = ["handles", "run", "supports"]

Array = NDArray[np.float64]


def handles(filt: Any) -> bool:
    """True for the error-state EKF."""
    return isinstance(filt, ErrorStateEKF)


def supports(filt: Any, model: Any, prior: Any) -> str | None:
    """None if :func:`run` can take the run, else the reason naming the unsupported piece."""
    if type(filt) is not ErrorStateEKF:
        return f"filter {type(filt).__name__} is not ErrorStateEKF"
    if tuple(filt.attitude) != (6, 9):
        return f"ErrorStateEKF(attitude={filt.attitude!r}): only the slice (6, 9) is compiled"
    consider = getattr(filt, "consider", None)
    if consider is not None and filt.consider_mode != "analysis":
        return (
            f"ErrorStateEKF(consider={consider!r}, consider_mode={filt.consider_mode!r}): the "
            "Schmidt consider update runs on the reference path"
        )
    motion = model.motion
    if consider is not None:
        if type(motion) is not GaussMarkovBiasMotion:
            return (
                f"ErrorStateEKF(consider={consider!r}): motion {type(motion).__name__}; only "
                "Gauss-Markov consider states (GaussMarkovBiasMotion) are compiled"
            )
        if tuple(consider) != (int(motion.base.dim), int(motion.dim)):
            return (
                f"ErrorStateEKF(consider={consider!r}): only the Gauss-Markov states "
                f"({int(motion.base.dim)}, {int(motion.dim)}) as the consider slice are compiled"
            )
        motion = motion.base
    if type(motion) is not Inertial3D:
        return f"motion {type(motion).__name__} has no compiled error-state form"
    if not motion.error_state:
        return "motion Inertial3D(error_state=False) has no compiled error-state form"
    n = int(model.motion.dim)
    if int(model.dim) != n:
        return f"model dimension {model.dim} differs from the motion's {n}"
    got = _sensor_specs(model)
    if isinstance(got, str):
        return got
    if not isinstance(prior, (Gaussian, tuple)):
        return f"prior {type(prior).__name__} is not a Gaussian"
    try:
        g = _as_gaussian(prior, "prior")
    except RobolocError as exc:
        return f"prior: {exc}"
    if g.dim != n:
        return f"prior has dimension {g.dim}, the model {n}"
    return None


def _sensor_specs(model: Any) -> dict[str, Any] | str:
    """``{name: None (a Tdoa3D) or its SensorSpec}``, or the reason (str) naming the first
    sensor without a compiled form."""
    n = int(model.motion.dim)
    gm = model.motion if type(model.motion) is GaussMarkovBiasMotion else None
    out: dict[str, Any] = {}
    for name, s in model.sensors.items():
        if gm is not None and type(s) is BiasedTdoa and type(s.base) is Tdoa3D:
            # a pair whose bias is a Gauss-Markov (consider) state: the TDOA3D block + x[b]
            n0 = int(gm.base.dim)
            if not (n0 <= int(s.bias_index) < n and int(s.state_dim) == n):
                return f"sensor {name!r} (BiasedTdoa): bias index {s.bias_index} not in [{n0}, {n})"
            s = s.base
            n_s = n0
        else:
            n_s = n
        if type(s) is Tdoa3D:
            if not s.error_state:
                return (
                    f"sensor {name!r} (Tdoa3D(error_state=False)) has no compiled error-state form"
                )
            if int(s.state_dim) != n_s:
                return f"sensor {name!r} (Tdoa3D): state_dim {s.state_dim} differs from {n_s}"
            if not np.isfinite(float(s.noise.mean)):
                return f"sensor {name!r} (Tdoa3D): noise mean {s.noise.mean!r} is not finite"
            out[name] = None
            continue
        fn = getattr(s, "compiled_spec", None)
        sp = fn() if callable(fn) else None
        if sp is None:
            return f"sensor {name!r} ({type(s).__name__}) has no compiled form"
        if callable(getattr(s, "residual", None)):
            return f"sensor {name!r} ({type(s).__name__}) has a residual function"
        if int(sp.dim) != int(s.dim):
            return f"sensor {name!r} ({type(s).__name__}): compiled form has dimension {sp.dim}"
        out[name] = sp
    return out


def _sensor_params(
    model: Any, names: tuple[str, ...], mm: int
) -> tuple[NDArray[np.int64], Array, NDArray[np.int64], Array]:
    """``(kind (S,), params (S, P), dim (S,), R (S, mm, mm))`` of the schedule's sensors.

    A :class:`Tdoa3D` is kind :data:`~roboloc.filters.backends._eskf_kernels.TDOA3D` with
    params ``[anchor_a (3), anchor_b (3), lever_arm (3), noise mean]``; any other sensor its
    :class:`~roboloc.models._spec.SensorSpec`.
    """
    from roboloc.filters.backends._eskf_kernels import TDOA3D

    specs = _sensor_specs(model)
    if isinstance(specs, str):  # pragma: no cover - select_backend checked it
        raise ShapeError(specs)
    S = max(len(names), 1)
    P = max([11] + [int(sp.params.shape[0]) for sp in specs.values() if sp is not None])
    kind = np.zeros(S, dtype=np.int64)
    par = np.zeros((S, P))
    dim = np.ones(S, dtype=np.int64)
    R = np.zeros((S, mm, mm))
    for i, nm in enumerate(names):
        s, sp = model.sensors[nm], specs[nm]
        bias_index = -1
        if type(s) is BiasedTdoa:  # a Gauss-Markov pair bias (_sensor_specs checked it)
            bias_index, s = int(s.bias_index), s.base
        if sp is None:
            kind[i] = TDOA3D
            par[i, 10] = bias_index
            par[i, 0:3] = np.asarray(s.anchor_a, dtype=np.float64)
            par[i, 3:6] = np.asarray(s.anchor_b, dtype=np.float64)
            par[i, 6:9] = np.asarray(s.lever_arm, dtype=np.float64)
            par[i, 9] = float(s.noise.mean)
            R[i, 0, 0] = float(s.R()[0, 0])
        else:
            kind[i] = int(sp.kind)
            par[i, : sp.params.shape[0]] = sp.params
            dim[i] = int(sp.dim)
            R[i, : sp.dim, : sp.dim] = sp.R
    return kind, par, dim, R


def run(
    filt: Any,
    model: Any,
    prior: Any,
    schedule: Schedule,
    *,
    rng: np.random.Generator | None = None,
    gates: dict[str, float] | None = None,
    t0: float,
    u0: Array | None = None,
    on_progress: Callable[[int, int], None] | None = None,
    block: int | None = None,
) -> FilterResult:
    """Run the :class:`ErrorStateEKF` ``filt`` over ``schedule`` in compiled blocks of epochs.

    Parameters are those of the backend interface (:mod:`roboloc.filters.backends`);
    ``rng`` is unused (the filter is deterministic). ``on_progress(epochs done, total)`` is
    called after each block; ``block`` fixes the epochs per kernel call (the result does not
    depend on it, bit for bit; :func:`~roboloc.filters.backends.gaussian.run_blocks`). Each
    update's noise is scaled by the schedule's ``upd_rscale``.
    """
    from roboloc.filters.backends import _eskf_kernels as ek

    gm = model.motion if type(model.motion) is GaussMarkovBiasMotion else None
    motion = model.motion.base if gm is not None else model.motion
    sched = schedule
    n = int(model.motion.dim)
    n0 = int(motion.dim)  # states n0 .. n - 1: Gauss-Markov biases (consider states)
    gm_tau = np.asarray(gm.taus if gm is not None else (1.0,), dtype=np.float64)
    gm_sigma = np.asarray(gm.sigmas if gm is not None else (0.0,), dtype=np.float64)
    analysis = filt.consider is not None  # supports(): the consider analysis
    names = sched.sensor_names
    mm = int(sched.upd_z.shape[1])
    skind, sp, sdim, sR = _sensor_params(model, names, mm)
    S = max(len(names), 1)
    gate = np.full(S, np.inf)
    sRinv = np.zeros_like(sR)
    rob_dof = np.full(S, np.inf)  # inf: the Gaussian update
    rob_it = np.zeros(S, dtype=np.int64)
    for i, nm in enumerate(names):
        if gates and nm in gates:
            gate[i] = float(gates[nm])
        rob = filt.robust_for(nm) if filt.robust else None
        if rob is not None:
            d = int(sdim[i])
            sRinv[i, :d, :d] = np.linalg.inv(sR[i, :d, :d])
            rob_dof[i] = float(rob.dof)
            rob_it[i] = int(rob.iterations)
    u = np.zeros(6)
    ustate = np.zeros(2, dtype=np.int64)  # (a control is held, its length)
    if u0 is not None:
        u0a = np.asarray(u0, dtype=np.float64)
        if u0a.ndim != 1:
            raise ShapeError(f"u: expected [f_b (3), omega_b (3)] of shape (6,), got {u0a.shape}")
        ustate[:] = (1, u0a.shape[0])
        u[: min(6, u0a.shape[0])] = u0a[:6]
    C = int(sched.ctrl_u.shape[0])
    ctrl_u = np.zeros((max(C, 1), 6))
    if C:
        w = min(6, int(sched.ctrl_u.shape[1]))
        ctrl_u[:C, :w] = sched.ctrl_u[:, :w]
    ctrl_dim = np.zeros(max(C, 1), dtype=np.int64)
    ctrl_dim[:C] = sched.ctrl_dim
    mp = np.array(
        [
            motion.accel_noise,
            motion.gyro_noise,
            motion.accel_bias_walk,
            motion.gyro_bias_walk,
            motion.gravity,
        ],
        dtype=np.float64,
    )
    buf = _Buffers.allocate(sched, n, mm)
    m, P, rep0 = initial_state(prior)
    # the covariance of the filter without the consider states starts as their prior block
    pf = np.ascontiguousarray(P[:n0, :n0]) if analysis else np.zeros((1, 1))
    tp = np.array([float(t0)])
    upd_z = np.ascontiguousarray(sched.upd_z)
    rscale = update_rscale(sched)
    outs = buf.arrays()
    start = time.perf_counter()

    def step(k_lo: int, k_hi: int) -> None:
        ek.run_eskf(
            mp, bool(motion.bias), skind, sp, sdim, sR, sRinv, rob_dof, rob_it, gate, sched.t,
            sched.upd_ptr, sched.upd_sensor, upd_z, rscale, sched.ctrl_row, ctrl_u, ctrl_dim,
            k_lo, k_hi, n0, gm_tau, gm_sigma, analysis, m, P, pf, u, tp, ustate, *outs,
        )  # fmt: skip

    run_blocks(step, sched.n_epochs, buf.status, on_progress, block)
    code = int(buf.status[0])
    if code in (ek.NO_CONTROL, ek.BAD_CONTROL):
        k = int(buf.status[2])
        t_prev = float(t0) if k == 0 else float(sched.t[k - 1])
        dt = float(sched.t[k]) - t_prev
        if code == ek.NO_CONTROL:
            raise missing_control_error(dt)
        raise ShapeError(
            f"u: expected [f_b (3), omega_b (3)] of shape (6,), got ({int(buf.status[1])},)"
        )
    return finish(filt, sched, buf, sdim, rep0, start)
