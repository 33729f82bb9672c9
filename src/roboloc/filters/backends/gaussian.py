"""The compiled Gaussian backend: KF, EKF and UKF over the one schedule in compiled blocks.

:func:`supports` accepts a :class:`~roboloc.filters.kalman.KalmanFilter`,
:class:`~roboloc.filters.ekf.ExtendedKalmanFilter` (analytic Jacobians) or
:class:`~roboloc.filters.ukf.UnscentedKalmanFilter` whose motion model and every sensor model
have a compiled form (``compiled_spec()``, :mod:`roboloc.models._spec`), with a Gaussian prior
of the model's dimension. :func:`run` then walks the whole
:class:`~roboloc.core.schedule.Schedule` with the compiled loops of
:mod:`roboloc.filters.backends._gaussian_kernels`, block of epochs by block of epochs
(:func:`run_blocks`: the filter state is carried between blocks, so the result does not depend
on the blocks, bit for bit; Python runs between blocks, so Ctrl-C interrupts a long run and
``on_progress`` reports it), and returns the same :class:`~roboloc.core.result.FilterResult`
as the reference path, to round-off: the same predictions (eq. 25/27 generalised; sigma-point
form for the UKF), the one measurement update
(:func:`~roboloc.filters.backends._gaussian_update.kalman_update`: Joseph form for the KF/EKF,
eq. 18, 23, 24 generalised, P' = P - K S K^T for the UKF), the same gating, Student-t
updates, per-measurement noise scale (``schedule.upd_rscale``), angle wrapping, the UKF's
rotation-vector unwrapping of :class:`~roboloc.models.inertial3d.Inertial3D`'s attitude
(``unwrap_rotvec``), traces and RTS cross covariances. A 3-D strapdown run without a control
before its first prediction raises the reference's :class:`~roboloc.errors.ModelError`. A
numerical failure raises :class:`~roboloc.errors.NumericalError` with the reference's text,
prefixed with the stream position of the measurement.

:func:`run_blocks`, :func:`finish`, :func:`initial_state` and :func:`update_rscale` are the
result-assembly glue shared with the error-state backend (:mod:`roboloc.filters.backends.eskf`).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray

from roboloc.core.belief import Gaussian
from roboloc.core.result import FilterResult
from roboloc.core.schedule import (
    Schedule,
    numerical_error_at,
    sensor_traces,
    sensor_traces_inplace,
    update_buffers,
)
from roboloc.errors import ConfigError, RobolocError, ShapeError
from roboloc.filters.ekf import ExtendedKalmanFilter
from roboloc.filters.kalman import KalmanFilter, _as_gaussian
from roboloc.filters.robust import (
    merge_events,
    nlos_table,
    numerical_events,
    reacquire_events,
    repair_covariance,
)
from roboloc.filters.ukf import UnscentedKalmanFilter, rotvec_indices
from roboloc.models._spec import MOTION_INERTIAL3D
from roboloc.models.inertial3d import missing_control_error

__all__ = [
    "BLOCK_SECONDS",
    "PRED_CHUNK",
    "finish",
    "handles",
    "initial_state",
    "model_specs",
    "run",
    "run_blocks",
    "supports",
    "update_rscale",
]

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
        rv = rotvec_indices(model.motion)
        if rv and (rv != (6,) or int(ms.kind) != MOTION_INERTIAL3D):
            return (
                f"UnscentedKalmanFilter: motion {type(model.motion).__name__} has rotation-vector "
                f"states at {list(rv)}, compiled only as Inertial3D's attitude (6:9)"
            )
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


def _needs_held_control(sched: Schedule, t0: float) -> None:
    """The reference's error for a 3-D strapdown run (it has no zero control): the first
    prediction (dt > 0) must come after a control has been taken up."""
    dts = np.diff(np.concatenate([[t0], sched.t]))
    first = np.flatnonzero(dts > 0.0)
    if first.size and not np.any(sched.ctrl_row[: int(first[0])] >= 0):
        raise missing_control_error(float(dts[first[0]]))


@dataclass(frozen=True)
class _Buffers:
    """The output arrays a Gaussian kernel fills in place, in the kernels' argument order."""

    mean: Array
    cov: Array
    mean_p: Array
    cov_p: Array
    cross: Array
    innov: Array
    S: Array
    nis: Array
    ll: Array
    acc: NDArray[np.bool_]
    jit: Array
    rep: NDArray[np.bool_]
    status: NDArray[np.int64]
    fail_S: Array

    @classmethod
    def allocate(
        cls, sched: Schedule, n: int, mm: int, keep_pred: bool = True, keep_cross: bool = True
    ) -> _Buffers:
        """Zeroed / empty outputs for ``sched``; a stack not kept gets 0 rows."""
        T = sched.n_epochs
        Tp, Tc = (T if keep_pred else 0), (T if keep_cross else 0)
        innov, S_out, nis, ll, acc = update_buffers(sched, mm)
        return cls(
            mean=np.empty((T, n)),
            cov=np.empty((T, n, n)),
            mean_p=np.empty((Tp, n)),
            cov_p=np.empty((Tp, n, n)),
            cross=np.full((Tc, n, n), np.nan),
            innov=innov,
            S=S_out,
            nis=nis,
            ll=ll,
            acc=acc,
            jit=np.zeros(acc.shape[0]),
            rep=np.zeros(T, dtype=np.bool_),
            status=np.zeros(3, dtype=np.int64),
            fail_S=np.zeros((mm, mm)),
        )

    def arrays(self) -> tuple[Any, ...]:
        """The arrays in the kernels' order (``mean`` ... ``fail_S``)."""
        return tuple(getattr(self, f.name) for f in fields(self))


def update_rscale(sched: Schedule) -> Array:
    """Per-update noise scale (U,) of a schedule: ``schedule.upd_rscale`` (per-measurement
    sigma: the row's R is the sensor's R times this), ones when the schedule has none."""
    got = getattr(sched, "upd_rscale", None)
    U = int(sched.upd_sensor.shape[0])
    if got is None:
        return np.ones(U)
    r = np.ascontiguousarray(got, dtype=np.float64)
    if r.shape != (U,):
        raise ShapeError(f"schedule.upd_rscale: expected shape ({U},), got {r.shape}")
    return r


#: Wall time aimed at per kernel call when ``block`` is None (s): a SIGINT waits at most about
#: this long before Python sees it, and progress is reported at this pace.
BLOCK_SECONDS = 0.05
_FIRST_BLOCK = 8  # then at most 8x the previous block: the pace is measured before it matters


def run_blocks(
    step: Callable[[int, int], None],
    T: int,
    status: NDArray[np.int64],
    on_progress: Callable[[int, int], None] | None = None,
    block: int | None = None,
) -> None:
    """Call the kernel ``step(k_lo, k_hi)`` over consecutive blocks of the ``T`` epochs.

    The kernel carries the filter state between calls in its own arrays, so the blocks give
    the same numbers as one call over ``[0, T)``, bit for bit. Python runs between blocks,
    so a SIGINT raises :class:`KeyboardInterrupt` here within about :data:`BLOCK_SECONDS`;
    ``on_progress(epochs done, T)`` is called after each block. ``block`` fixes the epochs
    per call (``>= 1``); None sizes the blocks from the measured pace (about
    :data:`BLOCK_SECONDS` each). Stops at the first block that sets ``status[0]``.
    """
    if block is not None and (isinstance(block, bool) or int(block) < 1):
        raise ConfigError(f"block: expected a whole number of epochs >= 1, got {block!r}")
    size = int(block) if block is not None else _FIRST_BLOCK
    k = 0
    while k < T:
        hi = min(T, k + size)
        tic = time.perf_counter()
        step(k, hi)
        took = time.perf_counter() - tic
        if status[0] != 0:
            return
        if block is None:
            pace = (hi - k) / max(took, 1e-9)
            size = max(1, min(int(pace * BLOCK_SECONDS), 8 * size))
        k = hi
        if on_progress is not None:
            on_progress(k, T)


def finish(
    filt: Any,
    sched: Schedule,
    buf: _Buffers,
    sdim: NDArray[np.int64],
    rep0: bool,
    start: float,
    *,
    inplace: bool = False,
) -> FilterResult:
    """The :class:`FilterResult` of a Gaussian kernel's outputs (``start``: the
    ``time.perf_counter()`` before the first block), or the reference's NumericalError for a
    kernel status 1 / 2 (named by stream position). Other status codes are the caller's.
    ``inplace``: the traces are views of ``buf``'s per-update arrays, reordered in place
    (:func:`~roboloc.core.schedule.sensor_traces_inplace`: the same numbers without a second
    copy; ``buf`` must not be used afterwards)."""
    code = int(buf.status[0])
    if code in (1, 2):
        j, k = int(buf.status[1]), int(buf.status[2])
        md = int(sdim[sched.upd_sensor[j]])
        raise numerical_error_at(sched, k, j, _kernel_error(code, buf.fail_S[:md, :md]))
    make = sensor_traces_inplace if inplace else sensor_traces
    traces = make(sched, buf.innov, buf.S, buf.nis, buf.ll, buf.acc)
    runtime = time.perf_counter() - start
    if sched.n_epochs:
        buf.rep[0] |= rep0
    return FilterResult(
        t=sched.t.copy(),
        mean=buf.mean,
        cov=buf.cov,
        mean_pred=buf.mean_p,
        cov_pred=buf.cov_p,
        cross=buf.cross,
        traces=traces,
        n_skipped=dict(sched.n_skipped),
        filter_name=type(filt).__name__,
        runtime_s=runtime,
        events=numerical_events(sched, buf.jit, buf.rep),
    )


def initial_state(prior: Any) -> tuple[Array, Array, bool]:
    """``(m0, P0, repaired)`` of a Gaussian prior as fresh C-contiguous arrays the kernels
    update in place; an indefinite covariance is repaired first (as the reference)."""
    g = _as_gaussian(prior, "prior")
    P_start, rep0 = repair_covariance(np.asarray(g.cov, dtype=np.float64))
    m0 = np.array(g.mean, dtype=np.float64, order="C", copy=True)
    return m0, np.array(P_start, dtype=np.float64, order="C", copy=True), bool(rep0)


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
    on_progress: Callable[[int, int], None] | None = None,
    block: int | None = None,
    pred_cov_states: Sequence[int] | None = None,
) -> FilterResult:
    """Run the KF / EKF / UKF ``filt`` over ``schedule`` in compiled blocks of epochs.

    Parameters are those of the backend interface (:mod:`roboloc.filters.backends`);
    ``rng`` is unused (the Gaussian filters are deterministic). ``keep`` is that of
    :func:`~roboloc.filters.run.run_filter`: the stacks not kept are never allocated (0 rows
    in the result) and the kernel skips writing them. ``on_progress(epochs done, total)`` is
    called after each block; ``block`` fixes the epochs per kernel call (default: blocks of
    about :data:`BLOCK_SECONDS`); the result does not depend on it, bit for bit
    (:func:`run_blocks`). Each update's noise is scaled by the schedule's ``upd_rscale``.
    ``pred_cov_states`` (with the predicted moments kept): the result's ``cov_pred`` is only
    the block of these states, (T, d, d); the kernel writes each block of at most
    :data:`PRED_CHUNK` epochs' full predicted covariances into a scratch stack, from which
    the block is copied, so the (T, n, n) stack is never allocated. The per-sensor traces
    are views of the kernel's per-update outputs (no second copy). Every number is that of
    the full run, bit for bit.
    """
    from roboloc.filters.backends import _gaussian_kernels as gk
    from roboloc.filters.run import (
        _pred_states,
        bias_states,
        jump_spec,
        kept_stacks,
        reacquire_spec,
    )

    got = model_specs(model)
    if isinstance(got, str):  # pragma: no cover - select_backend checked it
        raise ShapeError(got)
    ms, specs = got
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
    if int(ms.kind) == MOTION_INERTIAL3D and u0 is None:
        _needs_held_control(sched, float(t0))
    angle = np.asarray(
        [int(i) for i in getattr(model.motion, "angle_indices", ()) or ()], dtype=np.int64
    )
    buf = _Buffers.allocate(sched, n, mm, *kept_stacks(keep))
    mp = np.ascontiguousarray(ms.params)
    m, P, rep0 = initial_state(prior)
    u = np.zeros(max(nu, 1))
    u[: u0_.shape[0]] = u0_
    tp = np.array([float(t0)])
    data = (sched.t, sched.upd_ptr, sched.upd_sensor, sched.upd_z, update_rscale(sched))
    rq_spec = reacquire_spec(filt)
    sbias = bias_states(model, names)
    rq_after = 0 if rq_spec is None else rq_spec.after
    rq_var = 0.0 if rq_spec is None else rq_spec.variance
    jp_spec = jump_spec(filt)
    jp_var = 0.0 if jp_spec is None else jp_spec.variance
    jp_prob = np.full(max(S, 1), 0.0 if jp_spec is None else jp_spec.prob)
    jp_nlos = nlos_table(jp_spec)
    sensors = (
        skind, sp, sdim, sR, sRinv, rob_dof, rob_it, gate, sbias, rq_after, rq_var, jp_prob,
        jp_var, jp_nlos,
    )  # fmt: skip
    rq_cnt = np.zeros(n, dtype=np.int64)  # consecutive gate rejections per bias state
    nl_mu = np.full(n, jp_nlos[2])  # each bias state's link P(NLOS) (the LOS / NLOS mode)
    rq_out = np.zeros(sched.upd_sensor.shape[0], dtype=np.bool_)
    jp_out = np.zeros(sched.upd_sensor.shape[0])  # each update's posterior jump probability
    keep_pred = buf.mean_p.shape[0] > 0
    states = _pred_states(pred_cov_states, n) if keep_pred else None
    if states is not None:  # the full predicted covariances of one chunk at a time only
        T = sched.n_epochs
        buf = dataclasses.replace(buf, cov_p=np.empty((min(T, PRED_CHUNK), n, n)))
        cov_pb = np.empty((T, len(states), len(states)))
    outs = buf.arrays()
    run_u: Any = gk.run_unscented  # numba dispatchers (any arity for the type checker)
    run_l: Any = gk.run_linearized
    start = time.perf_counter()
    if isinstance(filt, UnscentedKalmanFilter):
        Wm, Wc, c = filt.weights(n)
        w = (np.ascontiguousarray(Wm), np.ascontiguousarray(Wc), float(c))

        def kernel(d: Any, crow: Any, k_lo: int, k_hi: int, o: Any, rqo: Any, jpo: Any) -> None:
            run_u(
                int(ms.kind), mp, nu, angle, *sensors, *d, crow, ctrl_u,
                k_lo, k_hi, m, P, u, tp, rq_cnt, nl_mu, *w, *o[:12], rqo, jpo, *o[12:],
            )  # fmt: skip
    else:
        is_kf = isinstance(filt, KalmanFilter)

        def kernel(d: Any, crow: Any, k_lo: int, k_hi: int, o: Any, rqo: Any, jpo: Any) -> None:
            run_l(
                is_kf, int(ms.kind), mp, nu, angle, *sensors, *d, crow, ctrl_u,
                k_lo, k_hi, m, P, u, tp, rq_cnt, nl_mu, *o[:12], rqo, jpo, *o[12:],
            )  # fmt: skip

    if states is None:

        def step(k_lo: int, k_hi: int) -> None:
            kernel(data, sched.ctrl_row, k_lo, k_hi, outs, rq_out, jp_out)
    else:
        ix = np.asarray(states, dtype=np.int64)

        def step(k_lo: int, k_hi: int) -> None:
            for a in range(k_lo, k_hi, PRED_CHUNK):
                b = min(k_hi, a + PRED_CHUNK)
                _rebased_call(kernel, data, sched.ctrl_row, a, b, outs, rq_out, jp_out)
                if buf.status[0] != 0:
                    return
                cov_pb[a:b] = buf.cov_p[: b - a][:, ix][:, :, ix]

    run_blocks(step, sched.n_epochs, buf.status, on_progress, block)
    res = finish(filt, sched, buf, sdim, rep0, start, inplace=True)
    if rq_spec is not None:
        ev = merge_events(res.events, reacquire_events(sched, rq_out, sbias, rq_spec))
        res = dataclasses.replace(res, events=ev)
    if states is None:
        return res
    return dataclasses.replace(res, cov_pred=cov_pb, cov_pred_states=states)


#: Epochs per kernel call when only a block of the predicted covariance is kept
#: (``pred_cov_states``): the size of the (PRED_CHUNK, n, n) scratch stack.
PRED_CHUNK = 2048


def _rebased_call(
    kernel: Callable[..., None],
    data: tuple[Any, ...],
    ctrl_row: NDArray[np.int64],
    a: int,
    b: int,
    outs: tuple[Any, ...],
    rq_out: NDArray[np.bool_],
    jp_out: NDArray[np.float64],
) -> None:
    """Run the kernel over epochs ``[a, b)`` on views of the schedule and the outputs that
    start at epoch ``a`` (and its first update), the predicted covariances into the scratch
    stack ``outs[3]`` from its row 0. The kernels index only by epoch / update, so the
    numbers are those of the call over ``[a, b)`` on the whole arrays; a failure's update and
    epoch in ``status`` are shifted back to the whole schedule's."""
    t, ptr, usens, uz, rs = data
    lo, hi = int(ptr[a]), int(ptr[b])
    d = (t[a:b], ptr[a : b + 1] - lo, usens[lo:hi], uz[lo:hi], rs[lo:hi])
    mean, cov, mean_p, cov_s, cross, innov, S, nis, ll, acc, jit, rep, status, fail_S = outs
    o = (
        mean[a:b], cov[a:b], mean_p[a:b], cov_s,
        cross[a:b] if cross.shape[0] else cross,
        innov[lo:hi], S[lo:hi], nis[lo:hi], ll[lo:hi], acc[lo:hi], jit[lo:hi], rep[a:b],
        status, fail_S,
    )  # fmt: skip
    kernel(d, ctrl_row[a:b], 0, b - a, o, rq_out[lo:hi], jp_out[lo:hi])
    if status[0] != 0:
        status[1] += lo
        status[2] += a


def _kernel_error(code: int, S: Array) -> Exception:
    """The reference filters' message for a kernel status code."""
    if code == 1:
        lo = float(np.linalg.eigvalsh(S)[0]) if np.all(np.isfinite(S)) else float("nan")
        return Exception(
            f"z: innovation covariance S is not positive definite (smallest eigenvalue "
            f"{lo:.3g}); check R and the predicted covariance"
        )
    return Exception("z: the update produced a non-finite mean or covariance")
