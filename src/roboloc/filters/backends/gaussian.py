"""The compiled Gaussian backend: KF, EKF and UKF over the one schedule in one numba call.

:func:`supports` accepts a :class:`~roboloc.filters.kalman.KalmanFilter`,
:class:`~roboloc.filters.ekf.ExtendedKalmanFilter` (analytic Jacobians) or
:class:`~roboloc.filters.ukf.UnscentedKalmanFilter` whose motion model and every sensor model
have a compiled form (``compiled_spec()``, :mod:`roboloc.models._spec`), with a Gaussian prior
of the model's dimension. :func:`run` then walks the whole
:class:`~roboloc.core.schedule.Schedule` in one compiled loop
(:mod:`roboloc.filters.backends._gaussian_kernels`) and returns the same
:class:`~roboloc.core.result.FilterResult` as the reference path, to round-off: the same
predictions (eq. 25/27 generalised; sigma-point form for the UKF), the Joseph-form update of
the KF/EKF (eq. 18, 23, 24 generalised) and P' = P - K S K^T for the UKF, the same gating,
angle wrapping, traces and RTS cross covariances. A numerical failure raises
:class:`~roboloc.errors.NumericalError` with the reference's text, prefixed with the stream
position of the measurement.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from roboloc.core.belief import Gaussian
from roboloc.core.result import FilterResult
from roboloc.core.schedule import Schedule, numerical_error_at, sensor_traces, update_buffers
from roboloc.errors import RobolocError, ShapeError
from roboloc.filters.ekf import ExtendedKalmanFilter
from roboloc.filters.kalman import KalmanFilter, _as_gaussian
from roboloc.filters.robust import numerical_events, repair_covariance
from roboloc.filters.ukf import UnscentedKalmanFilter

__all__ = ["handles", "model_specs", "run", "supports"]

Array = NDArray[np.float64]

_FAMILIES = (KalmanFilter, ExtendedKalmanFilter, UnscentedKalmanFilter)


def handles(filt: Any) -> bool:
    """True for the Kalman-type filters (KF, EKF, UKF)."""
    return isinstance(filt, _FAMILIES)


def _spec_of(obj: Any) -> Any:
    fn = getattr(obj, "compiled_spec", None)
    return fn() if callable(fn) else None


def model_specs(model: Any) -> tuple[Any, dict[str, Any]] | str:
    """``(motion spec, {sensor name: spec})`` of a state-space model, or the reason (str)
    naming the first piece without a compiled form."""
    motion = model.motion
    ms = _spec_of(motion)
    if ms is None:
        return f"motion {type(motion).__name__} has no compiled form"
    if int(ms.dim) != int(model.dim):
        return f"motion {type(motion).__name__}: compiled form has dimension {ms.dim}"
    specs: dict[str, Any] = {}
    for name, s in model.sensors.items():
        sp = _spec_of(s)
        if sp is None:
            return f"sensor {name!r} ({type(s).__name__}) has no compiled form"
        if callable(getattr(s, "residual", None)):
            return f"sensor {name!r} ({type(s).__name__}) has a residual function"
        if int(sp.dim) != int(s.dim):
            return f"sensor {name!r} ({type(s).__name__}): compiled form has dimension {sp.dim}"
        specs[name] = sp
    return ms, specs


def supports(filt: Any, model: Any, prior: Any) -> str | None:
    """None if :func:`run` can take the run, else the reason naming the unsupported piece."""
    if type(filt) not in _FAMILIES:
        return f"filter {type(filt).__name__} is not one of KF, EKF, UKF"
    if isinstance(filt, ExtendedKalmanFilter) and filt.jacobian != "analytic":
        return f"ExtendedKalmanFilter(jacobian={filt.jacobian!r}) needs the reference path"
    got = model_specs(model)
    if isinstance(got, str):
        return got
    ms, _specs = got
    if isinstance(filt, KalmanFilter):
        if not (ms.is_linear and getattr(model.motion, "is_linear", False) is True):
            return f"KalmanFilter: motion {type(model.motion).__name__} is not linear"
        for name, s in model.sensors.items():
            if getattr(s, "is_linear", False) is not True:
                return f"KalmanFilter: sensor {name!r} ({type(s).__name__}) is not linear"
    if isinstance(filt, UnscentedKalmanFilter):
        try:
            filt.weights(int(model.dim))
        except RobolocError as exc:
            return f"UnscentedKalmanFilter: {exc}"
    if not isinstance(prior, (Gaussian, tuple)):
        return f"prior {type(prior).__name__} is not a Gaussian"
    try:
        g = _as_gaussian(prior, "prior")
    except RobolocError as exc:
        return f"prior: {exc}"
    if g.dim != int(model.dim):
        return f"prior has dimension {g.dim}, the model {model.dim}"
    return None


def _controls(ms: Any, sched: Schedule, u0: Array | None) -> tuple[int, Array, Array]:
    """Control length k, the schedule's controls as (C, max(k, 1)) and u0 as (k,)."""
    k = int(ms.n_control)
    width = max(k, 1)
    if k == 0:  # the model ignores its control
        return 0, np.zeros((max(sched.ctrl_u.shape[0], 1), 1)), np.zeros(0)
    bad = np.flatnonzero(sched.ctrl_dim != k)
    if bad.size:
        raise ShapeError(
            f"u: expected a control of shape ({k},), got ({int(sched.ctrl_dim[bad[0]])},)"
        )
    if u0 is not None and u0.shape != (k,):
        raise ShapeError(f"u: expected a control of shape ({k},), got {u0.shape}")
    cu = np.zeros((max(sched.ctrl_u.shape[0], 1), width))
    if sched.ctrl_u.shape[0]:
        cu[: sched.ctrl_u.shape[0], :k] = sched.ctrl_u[:, :k]
    return k, cu, (np.zeros(0) if u0 is None else np.ascontiguousarray(u0, dtype=np.float64))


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
    keep: str = "all",
) -> FilterResult:
    """Run the KF / EKF / UKF ``filt`` over ``schedule`` in one compiled loop.

    Parameters are those of the backend interface (:mod:`roboloc.filters.backends`);
    ``rng`` is unused (the Gaussian filters are deterministic). ``keep`` is that of
    :func:`~roboloc.filters.run.run_filter`: the stacks not kept are never allocated (0 rows
    in the result) and the kernel skips writing them.
    """
    from roboloc.filters.backends import _gaussian_kernels as gk
    from roboloc.filters.run import kept_stacks

    got = model_specs(model)
    if isinstance(got, str):  # pragma: no cover - select_backend checked it
        raise ShapeError(got)
    ms, specs = got
    g = _as_gaussian(prior, "prior")
    sched = schedule
    n = int(model.dim)
    names = sched.sensor_names
    S = len(names)
    mm = int(sched.upd_z.shape[1])
    P_len = max((specs[nm].params.shape[0] for nm in names), default=1)
    skind = np.zeros(max(S, 1), dtype=np.int64)
    sp = np.zeros((max(S, 1), max(P_len, 1)))
    sdim = np.ones(max(S, 1), dtype=np.int64)
    sR = np.zeros((max(S, 1), mm, mm))
    sRinv = np.zeros((max(S, 1), mm, mm))
    rob_dof = np.full(max(S, 1), np.inf)
    rob_it = np.zeros(max(S, 1), dtype=np.int64)
    gate = np.full(max(S, 1), np.inf)
    for i, nm in enumerate(names):
        spec = specs[nm]
        skind[i] = spec.kind
        sp[i, : spec.params.shape[0]] = spec.params
        sdim[i] = spec.dim
        sR[i, : spec.dim, : spec.dim] = spec.R
        rob = filt.robust_for(nm) if filt.robust else None
        if rob is not None:
            sRinv[i, : spec.dim, : spec.dim] = np.linalg.inv(np.asarray(spec.R, dtype=float))
            rob_dof[i] = float(rob.dof)
            rob_it[i] = int(rob.iterations)
        if gates and nm in gates:
            gate[i] = float(gates[nm])
    nu, ctrl_u, u0_ = _controls(ms, sched, u0)
    angle = np.asarray(
        [int(i) for i in getattr(model.motion, "angle_indices", ()) or ()], dtype=np.int64
    )
    T = sched.n_epochs
    mean = np.empty((T, n))
    cov = np.empty((T, n, n))
    keep_pred, keep_cross = kept_stacks(keep)
    Tp, Tc = (T if keep_pred else 0), (T if keep_cross else 0)
    mean_p = np.empty((Tp, n))
    cov_p = np.empty((Tp, n, n))
    cross = np.full((Tc, n, n), np.nan)
    innov, S_out, nis, ll, acc = update_buffers(sched, mm)
    jit = np.zeros(acc.shape[0])
    rep = np.zeros(T, dtype=np.bool_)
    status = np.zeros(3, dtype=np.int64)
    fail_S = np.zeros((mm, mm))
    mp = np.ascontiguousarray(ms.params)
    m0 = np.ascontiguousarray(g.mean, dtype=np.float64)
    P_start, rep0 = repair_covariance(np.asarray(g.cov, dtype=np.float64))
    P0 = np.ascontiguousarray(P_start)
    common_in = (
        sched.t,
        sched.upd_ptr,
        sched.upd_sensor,
        sched.upd_z,
        sched.ctrl_row,
        ctrl_u,
        float(t0),
        u0_,
        m0,
        P0,
    )
    outs = (mean, cov, mean_p, cov_p, cross, innov, S_out, nis, ll, acc, jit, rep, status, fail_S)
    start = time.perf_counter()
    if isinstance(filt, UnscentedKalmanFilter):
        Wm, Wc, c = filt.weights(n)
        gk.run_unscented(
            int(ms.kind),
            mp,
            nu,
            angle,
            skind,
            sp,
            sdim,
            sR,
            sRinv,
            rob_dof,
            rob_it,
            gate,
            *common_in,
            np.ascontiguousarray(Wm),
            np.ascontiguousarray(Wc),
            float(c),
            *outs,
        )
    else:
        gk.run_linearized(
            isinstance(filt, KalmanFilter),
            int(ms.kind),
            mp,
            nu,
            angle,
            skind,
            sp,
            sdim,
            sR,
            sRinv,
            rob_dof,
            rob_it,
            gate,
            *common_in,
            *outs,
        )
    if status[0] != 0:
        j, k = int(status[1]), int(status[2])
        mdim = int(sdim[sched.upd_sensor[j]])
        raise numerical_error_at(sched, k, j, _kernel_error(int(status[0]), fail_S[:mdim, :mdim]))
    traces = sensor_traces(sched, innov, S_out, nis, ll, acc)
    runtime = time.perf_counter() - start
    rep[0] |= rep0 and T > 0
    events = numerical_events(sched, jit, rep)
    return FilterResult(
        t=sched.t.copy(),
        mean=mean,
        cov=cov,
        mean_pred=mean_p,
        cov_pred=cov_p,
        cross=cross,
        traces=traces,
        n_skipped=dict(sched.n_skipped),
        filter_name=type(filt).__name__,
        runtime_s=runtime,
        events=events,
    )


def _kernel_error(code: int, S: Array) -> Exception:
    """The reference filters' message for a kernel status code."""
    if code == 1:
        lo = float(np.linalg.eigvalsh(S)[0]) if np.all(np.isfinite(S)) else float("nan")
        return Exception(
            f"z: innovation covariance S is not positive definite (smallest eigenvalue "
            f"{lo:.3g}); check R and the predicted covariance"
        )
    return Exception("z: the update produced a non-finite mean or covariance")
