"""Performance bounds: the posterior Cramer-Rao lower bound (PCRLB) and anchor-geometry DOP.

The PCRLB (Tichavsky, Muravchik and Nehorai, 1998) bounds the mean-square error matrix of any
estimator of the state of a nonlinear filtering problem, E[(x_hat - x)(x_hat - x)'] >= J^-1.
For additive Gaussian motion noise Q and measurement noise R the Fisher information obeys

    J_{k+1} = D22 - D21 (J_k + D11)^-1 D12,
    D11 = F' Q^-1 F,  D12 = D21' = -F' Q^-1,  D22 = Q^-1 + E[H' R^-1 H],

with F and H the Jacobians of the motion and measurement functions. Here the expectations over
the state are replaced by evaluation along the TRUE trajectory (the standard approximation for
a single simulated truth; exact for linear models, where F and H are constant). By the matrix
inversion lemma the same recursion is J_{k+1} = (F J_k^-1 F' + Q)^-1 + sum H' R^-1 H, the
information-filter form, which also holds for a singular Q (e.g. a ``dt = 0`` step or a motion
model that cannot slide sideways): the predicted bound is propagated as a covariance. For a
linear-Gaussian model the bound equals the Kalman filter's covariance exactly.

:func:`pcrlb_for_run` walks the run's epochs on the engine's one schedule
(:func:`roboloc.core.schedule.compile_stream`, the schedule every filter backend
follows). When the motion and every sensor have a compiled form (``compiled_spec()``), the
whole recursion runs in one compiled loop over that schedule, evaluating F, Q and H with the
engine's own model building blocks (:mod:`roboloc.models._blocks`); otherwise the
reference recursion :func:`pcrlb` calls the models' Python methods epoch by epoch. Both give
the same bound to round-off.

The dilution of precision (DOP) maps an anchor layout to the factor by which it amplifies the
range (or range-difference) noise into position error: GDOP = sqrt(trace((G' G)^-1)) with G the
matrix of unit vectors from the anchors to the tag (TDOA: differences w.r.t. a reference
anchor).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from roboloc.core.schedule import Schedule, compile_stream
from roboloc.core.stream import Stream
from roboloc.errors import ConfigError, DataError, ModelError, ShapeError
from roboloc.eval.association import interpolate_states

__all__ = [
    "Dop",
    "Epoch",
    "dop",
    "epoch_schedule",
    "gdop_map",
    "pcrlb",
    "pcrlb_for_run",
    "pcrlb_position_rmse",
    "run_schedule",
]

Array = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Epoch:
    """One epoch of a run as :func:`~roboloc.filters.run.run_filter` processes it.

    Attributes
    ----------
    t : float
        Epoch time, s.
    dt : float
        Time since the previous epoch (or ``t0``), s; no prediction when 0.
    u : ndarray or None
        Control input held over the interval ending at ``t``.
    updates : list of (name, sensor model, z (m,))
        The epoch's finite measurements, in stream order.
    """

    t: float
    dt: float
    u: Array | None
    updates: list[tuple[str, Any, Array]]


_LAST_SCHEDULE: list[Any] = []


def run_schedule(model: Any, stream: Stream) -> Schedule:
    """The run's :class:`~roboloc.core.schedule.Schedule` (non-finite measurements left out,
    as with ``on_nan="skip"``): the schedule every filter backend follows."""
    if len(stream) == 0:
        raise DataError("stream: no measurements")
    last = _LAST_SCHEDULE
    if last and last[0] is stream and last[1] is model:
        return last[2]  # the bound and the error split of one evaluation share it
    sched = compile_stream(stream, model, on_nan="skip")
    _LAST_SCHEDULE[:] = [stream, model, sched]  # both immutable: identity is a safe key
    return sched


def _held_controls(sched: Any, u0: ArrayLike | None) -> list[Array | None]:
    """Per epoch, the control held over the interval ending at it (zero-order hold)."""
    u: Array | None = None if u0 is None else np.asarray(u0, dtype=np.float64)
    out: list[Array | None] = []
    rows = sched.ctrl_row.tolist()
    for r in rows:
        out.append(u)
        if r >= 0:
            u = sched.control(int(r))
    return out


def epoch_schedule(
    model: Any, stream: Stream, *, t0: float | None = None, u0: ArrayLike | None = None
) -> list[Epoch]:
    """The run loop's schedule: a predict per epoch, then the epoch's updates.

    The engine's schedule (:func:`~roboloc.core.schedule.compile_stream`) as a
    list of :class:`Epoch`: controls (``model.controls``) take effect after the prediction to
    their own timestamp (zero-order hold); non-finite measurements are left out (as with
    ``on_nan="skip"``). One object per epoch: long runs use :func:`run_schedule`.
    """
    sched = run_schedule(model, stream)
    te = sched.t
    t_prev = float(te[0]) if t0 is None else float(t0)
    if te[0] < t_prev:
        raise DataError(f"t0={t_prev:.6f} s is after the first epoch t={te[0]:.6f} s")
    held = _held_controls(sched, u0)
    names = sched.sensor_names
    sensors = [model.sensors[nm] for nm in names]
    dims = sched.sensor_dims.tolist()
    us = sched.upd_sensor.tolist()
    ptr = sched.upd_ptr.tolist()
    out: list[Epoch] = []
    for k, t in enumerate(te.tolist()):
        ups = [
            (names[us[j]], sensors[us[j]], sched.upd_z[j, : dims[us[j]]].copy())
            for j in range(ptr[k], ptr[k + 1])
        ]
        out.append(Epoch(t, float(t - t_prev), held[k], ups))
        t_prev = t
    return out


def _inv_spd(A: Array, what: str) -> Array:
    try:
        L = np.linalg.cholesky(0.5 * (A + A.T))
    except np.linalg.LinAlgError:
        raise ModelError(
            f"pcrlb: {what} is not positive definite (smallest eigenvalue "
            f"{float(np.linalg.eigvalsh(0.5 * (A + A.T))[0]):.3g}); the state is not observable "
            "from the prior, the motion noise and the measurements"
        ) from None
    Li = np.linalg.inv(L)
    return np.asarray(Li.T @ Li)


def pcrlb(
    motion: Any,
    schedule: Sequence[Any],
    truth_states: ArrayLike,
    J0: ArrayLike,
    *,
    x0: ArrayLike | None = None,
    form: str = "auto",
    jump_var: ArrayLike | None = None,
) -> Array:
    """Recursive posterior Cramer-Rao lower bound on the filtered covariance at each epoch.

    Parameters
    ----------
    motion : MotionModel
        ``F(x, u, dt)`` and ``Q(x, u, dt)`` are evaluated at the true state of the previous
        epoch.
    schedule : sequence of (dt, u, [sensor models]) or :class:`Epoch`
        Per epoch: the time since the previous epoch (no prediction when 0, as in the run
        loop), the control held over it, and the sensor models updated at that epoch.
    truth_states : array_like, shape (T, n)
        True state at each epoch (sensor Jacobians H(x) are evaluated there).
    J0 : array_like, shape (n, n)
        Prior Fisher information (the inverse of the prior covariance).
    x0 : array_like, shape (n,), optional
        True state at the prior time, for the first prediction's Jacobian; default
        ``truth_states[0]``.
    form : {"auto", "information", "covariance"}
        ``"information"``: the Tichavsky recursion J_{k+1} = D22 - D21 (J_k + D11)^-1 D12 (needs
        Q invertible); ``"covariance"``: J_{k+1}^-1 = F J_k^-1 F' + Q, then + H' R^-1 H (valid
        for singular Q); ``"auto"`` uses the information form when Q is well conditioned (cond(Q) <
        :data:`INFO_FORM_MAX_COND`).
    jump_var : array_like, shape (T, n), optional
        Variances added to the diagonal of Q at epoch k only (a prediction with ``dt > 0``):
        the increment of a step process over the interval ending at epoch k (a bias that jumps
        when a link goes NLOS, :func:`roboloc.eval.truth.bias_step_variances`). Default none.

    Returns
    -------
    ndarray, shape (T, n, n)
        The bound J_k^-1 on the filtered (posterior) covariance after each epoch's updates.
    """
    if form not in ("auto", "information", "covariance"):
        raise ConfigError(f"form: expected 'auto', 'information' or 'covariance', got {form!r}")
    X = np.asarray(truth_states, dtype=np.float64)
    n = int(motion.dim)
    if X.ndim != 2 or X.shape != (len(schedule), n):
        raise ShapeError(
            f"truth_states: expected shape ({len(schedule)}, {n}) (one true state per epoch), "
            f"got {X.shape}"
        )
    if not np.all(np.isfinite(X)):
        raise DataError("truth_states: contains non-finite values")
    J = np.asarray(J0, dtype=np.float64)
    if J.shape != (n, n):
        raise ShapeError(f"J0: expected shape ({n}, {n}), got {J.shape}")
    x_prev = X[0] if x0 is None else np.asarray(x0, dtype=np.float64)
    jv = _jump_var(jump_var, len(schedule), n)
    out = np.empty((len(schedule), n, n))
    for k, ep in enumerate(schedule):
        if isinstance(ep, Epoch):
            dt, u, sensors = ep.dt, ep.u, [s for _, s, _ in ep.updates]
        else:
            dt, u, sensors = ep
        if dt > 0.0:
            F = np.asarray(motion.F(x_prev, u, dt), dtype=np.float64)
            Q = np.asarray(motion.Q(x_prev, u, dt), dtype=np.float64)
            if jv.shape[0] and np.any(jv[k] != 0.0):
                Q = Q + np.diag(jv[k])
            use_info = form == "information"
            if form == "auto":
                c = np.linalg.cond(Q)
                use_info = bool(np.isfinite(c) and c < INFO_FORM_MAX_COND)
            if use_info:
                Qi = _inv_spd(Q, "Q")
                D11 = F.T @ Qi @ F
                D12 = -F.T @ Qi
                A = J + D11
                J = Qi - D12.T @ np.linalg.solve(A, D12)
            else:
                P = _inv_spd(J, "the information J")
                J = _inv_spd(F @ P @ F.T + Q, "the predicted bound F J^-1 F' + Q")
        x = X[k]
        for s in sensors:
            H = np.atleast_2d(np.asarray(s.H(x), dtype=np.float64))
            R = np.atleast_2d(np.asarray(s.R(x), dtype=np.float64))
            J = J + H.T @ np.linalg.solve(R, H)
        J = 0.5 * (J + J.T)
        out[k] = _inv_spd(J, "the information J")
        x_prev = x
    return out


#: Largest cond(Q) at which ``form="auto"`` takes the information form; above it the
#: covariance form. It was 1e8: on a 3-D strapdown bound with every anchor's bias walking at
#: 3e-3 m^2/s (cond(Q) between 1e5 and 1e8) the information form lost up to 1e-3 of the bound
#: (relative to each epoch's matrix), the compiled and the Python recursion then disagreed by
#: that much, and a change of 1e-10 in one walk rate moved the bound by 1.5e-3; at 1e5 both
#: agree to 2e-12 and the same change moves it by 2e-9 (``tests/test_truth_compiled.py``).
#: The compiled kernel (:mod:`roboloc.eval._compiled`) uses the same value.
INFO_FORM_MAX_COND = 1e5


def _motion_spec(motion: Any) -> tuple[Any, bool] | None:
    """The compiled form of ``motion`` and whether the recursion must take F and Q from the
    model's own ``F`` / ``Q`` once per epoch interval (the linear path of :func:`_linear_steps`).

    A :class:`~roboloc.models.augment.BiasWalkMotion` whose bias states have different walk
    rates has no compiled form of its own (the compiled kinds carry one appended-state rate);
    over a linear base it is still compiled here: its F and Q depend on dt only, so the
    per-interval matrices come from its own ``F`` / ``Q`` (each state its rate) and the kernel
    never evaluates the spec's motion blocks. Over a non-linear base with a compiled form (the
    3-D strapdown model) the spec's appended states walk at rate 0 and the kernel adds each
    state's rate to Q (:func:`_walk_rates`). None when there is no compiled form.
    """
    fn = getattr(motion, "compiled_spec", None)
    ms = fn() if callable(fn) else None
    if ms is not None:
        return ms, False
    from roboloc.models.augment import BiasWalkMotion

    if not isinstance(motion, BiasWalkMotion):
        return None
    fb = getattr(motion.base, "compiled_spec", None)
    base = fb() if callable(fb) else None
    if base is None:
        return None
    if getattr(motion, "is_linear", False) is True and bool(base.is_linear):
        aug = base.augmented(motion.n_bias, motion.rates[0])
        return None if aug is None else (aug, True)
    # a non-linear base: the spec's appended states walk at rate 0 and the kernel adds each
    # state's own rate (:func:`_walk_rates`)
    aug = base.augmented(motion.n_bias, 0.0)
    return None if aug is None else (aug, False)


def _walk_rates(motion: Any, n: int, force_linear: bool) -> Array:
    """Per-state variance rates (n,) the compiled recursion adds to Q's diagonal times dt: the
    walk rates of a :class:`~roboloc.models.augment.BiasWalkMotion` with unequal rates over a
    non-linear base (whose spec, :func:`_motion_spec`, carries rate 0), else zeros."""
    from roboloc.models.augment import BiasWalkMotion

    out = np.zeros(n)
    if force_linear or not isinstance(motion, BiasWalkMotion):
        return out
    fn = getattr(motion, "compiled_spec", None)
    if (fn() if callable(fn) else None) is not None:  # one rate: the spec carries it
        return out
    out[int(motion.base.dim) :] = np.asarray(motion.rates, dtype=np.float64)
    return out


def _jump_var(jump_var: ArrayLike | None, T: int, n: int) -> Array:
    """``jump_var`` as a (T, n) array of finite variances >= 0, or (0, n) for none."""
    if jump_var is None:
        return np.zeros((0, n))
    jv = np.ascontiguousarray(jump_var, dtype=np.float64)
    if jv.shape != (T, n):
        raise ShapeError(f"jump_var: expected shape ({T}, {n}) (one row per epoch), got {jv.shape}")
    if not np.all(np.isfinite(jv)) or np.any(jv < 0.0):
        raise DataError("jump_var: expected finite variances >= 0")
    return jv


def _specs(model: Any) -> tuple[Any, dict[str, Any]] | None:
    """Compiled forms of the motion and of every sensor of ``model``, or None if one lacks it."""
    fn = getattr(model.motion, "compiled_spec", None)
    ms = fn() if callable(fn) else None
    return _with_sensor_specs(model, ms)


def _with_sensor_specs(model: Any, ms: Any) -> tuple[Any, dict[str, Any]] | None:
    if ms is None or int(ms.dim) != int(model.dim):
        return None
    out: dict[str, Any] = {}
    for name, sensor in model.sensors.items():
        fs = getattr(sensor, "compiled_spec", None)
        sp = fs() if callable(fs) else None
        if sp is None or int(sp.dim) != int(sensor.dim):
            return None
        out[name] = sp
    return ms, out


def _bound_specs(model: Any) -> tuple[tuple[Any, dict[str, Any]], bool] | None:
    """:func:`_specs` for the PCRLB recursion, and whether F and Q must come from the model's
    own ``F`` / ``Q`` per epoch interval (:func:`_motion_spec`)."""
    got = _motion_spec(model.motion)
    if got is None:
        return None
    specs = _with_sensor_specs(model, got[0])
    return None if specs is None else (specs, got[1])


_FORMS = {"auto": 0, "information": 1, "covariance": 2}
_FAIL_WHAT = {
    1: "Q",
    2: "the information J",
    3: "the predicted bound F J^-1 F' + Q",
    4: "the information J",
}


def _kernel() -> Any:
    """The compiled recursion (:mod:`roboloc.eval._compiled`, imported on first use)."""
    from roboloc.eval._compiled import pcrlb_schedule

    return pcrlb_schedule


def _linear_steps(
    motion: Any, ms: Any, te: Array, t0: float, x0: Array, form: str, force: bool = False
) -> tuple[bool, NDArray[np.int64], Array, Array, Array, NDArray[np.bool_]]:
    """For a linear motion (F, Q depend on dt only): F, Q, Q^-1 and the form choice of
    :func:`pcrlb` once per distinct epoch interval, from the model's own ``F`` and ``Q``.
    ``force``: also for irregular epoch times (the spec cannot give F and Q itself)."""
    n = int(x0.shape[0])
    none = (
        False,
        np.zeros(1, dtype=np.int64),
        np.zeros((1, n, n)),
        np.zeros((1, n, n)),
        np.zeros((1, n, n)),
        np.zeros(1, dtype=np.bool_),
    )
    if not (getattr(motion, "is_linear", False) is True and bool(ms.is_linear)):
        return none
    dts = np.diff(np.concatenate([[float(t0)], te]))
    udt, inv = np.unique(dts, return_inverse=True)
    n_dt = udt.shape[0]
    if not force and n_dt > max(
        64, te.shape[0] // 8
    ):  # irregular times: computing per epoch is as cheap
        return none
    Fs, Qs, Qis = np.zeros((n_dt, n, n)), np.zeros((n_dt, n, n)), np.zeros((n_dt, n, n))
    infos = np.zeros(n_dt, dtype=np.bool_)
    for i, dt in enumerate(udt.tolist()):
        if not dt > 0.0:
            continue
        F = np.asarray(motion.F(x0, None, dt), dtype=np.float64)  # linear: x is not used
        Q = np.asarray(motion.Q(x0, None, dt), dtype=np.float64)
        use_info = form == "information"
        if form == "auto":
            c = np.linalg.cond(Q)
            use_info = bool(np.isfinite(c) and c < INFO_FORM_MAX_COND)
        Fs[i], Qs[i], infos[i] = F, Q, use_info
        if use_info:
            Qis[i] = _inv_spd(Q, "Q")
    return True, inv.astype(np.int64).ravel(), Fs, Qs, Qis, infos


def _pcrlb_compiled(
    model: Any,
    specs: tuple[Any, dict[str, Any]],
    sched: Any,
    Xe: Array,
    x0: Array,
    J0: Array,
    t0: float,
    u0: ArrayLike | None,
    form: str,
    *,
    force_linear: bool = False,
    extra_sensors: Sequence[Any] = (),
    upd_sensor: NDArray[np.int64] | None = None,
    jump_var: ArrayLike | None = None,
) -> Array | None:
    """The recursion of :func:`pcrlb` over ``sched`` in one compiled loop (None: unavailable).

    ``force_linear``: F and Q come from the model's own ``F`` / ``Q`` per epoch interval (the
    motion spec's blocks are not used; :func:`_bound_specs`), None when the motion is not
    linear. ``extra_sensors`` (compiled specs) are sensor slots after the schedule's
    ``sensor_names``, and ``upd_sensor`` (U,) replaces the schedule's slot of each update
    (e.g. an NLOS update with its own noise). ``jump_var``: as :func:`pcrlb`.
    """
    kernel = _kernel()
    if kernel is None:  # pragma: no cover
        return None
    ms, sspecs = specs
    names = sched.sensor_names
    slots = [sspecs[nm] for nm in names] + list(extra_sensors)
    S = max(len(slots), 1)
    mm = max([int(sp.dim) for sp in slots] + [1])
    plen = max([int(sp.params.shape[0]) for sp in slots] + [1])
    skind = np.zeros(S, dtype=np.int64)
    sp = np.zeros((S, plen))
    sdim = np.ones(S, dtype=np.int64)
    Rinv = np.zeros((S, mm, mm))
    for i, spec in enumerate(slots):
        skind[i] = int(spec.kind)
        sp[i, : spec.params.shape[0]] = spec.params
        sdim[i] = int(spec.dim)
        Rinv[i, : spec.dim, : spec.dim] = np.linalg.inv(np.asarray(spec.R, dtype=np.float64))
    us = sched.upd_sensor if upd_sensor is None else np.ascontiguousarray(upd_sensor)
    if us.shape != sched.upd_sensor.shape:
        raise ShapeError(
            f"upd_sensor: expected shape {sched.upd_sensor.shape} (one slot per update), "
            f"got {us.shape}"
        )
    nu = int(ms.n_control)
    width = max(nu, 1)
    ctrl_u = np.zeros((max(sched.ctrl_u.shape[0], 1), width))
    if nu and sched.ctrl_u.shape[0]:
        bad = np.flatnonzero(sched.ctrl_dim != nu)
        if bad.size:
            return None
        ctrl_u[: sched.ctrl_u.shape[0], :nu] = sched.ctrl_u[:, :nu]
    u0a = np.zeros(0) if u0 is None else np.ascontiguousarray(u0, dtype=np.float64).ravel()
    if nu == 0:
        u0a = np.zeros(0)
    elif u0a.shape[0] not in (0, nu):
        return None
    T, n = Xe.shape
    lin, dt_idx, Fs, Qs, Qis, infos = _linear_steps(
        model.motion, ms, sched.t, t0, x0, form, force=force_linear
    )
    if force_linear and not lin:
        return None
    out = np.empty((T, n, n))
    status = np.zeros(2, dtype=np.int64)
    fail = np.zeros((n, n))
    kernel(
        int(ms.kind),
        np.ascontiguousarray(ms.params),
        nu,
        sched.t,
        float(t0),
        np.ascontiguousarray(x0),
        np.ascontiguousarray(Xe),
        sched.ctrl_row,
        ctrl_u,
        u0a,
        sched.upd_ptr,
        us,
        skind,
        sp,
        sdim,
        Rinv,
        np.ascontiguousarray(J0),
        _FORMS[form],
        lin,
        dt_idx,
        Fs,
        Qs,
        Qis,
        infos,
        _walk_rates(model.motion, n, force_linear),
        _jump_var(jump_var, T, n),
        out,
        status,
        fail,
    )
    if status[0]:
        _inv_spd(fail, _FAIL_WHAT[int(status[0])])  # raises the reference's ModelError
        raise ModelError(  # pragma: no cover - _inv_spd raised
            f"pcrlb: {_FAIL_WHAT[int(status[0])]} is not positive definite at epoch "
            f"{int(status[1])}"
        )
    return out


def pcrlb_for_run(
    model: Any,
    stream: Stream,
    truth_t: ArrayLike,
    truth_states: ArrayLike,
    prior_cov: ArrayLike,
    *,
    t0: float | None = None,
    u0: ArrayLike | None = None,
    form: str = "auto",
    backend: str = "auto",
) -> Array:
    """PCRLB for the schedule ``run_filter(filt, model, prior, stream, t0=t0, u0=u0)`` follows.

    Parameters
    ----------
    model : StateSpaceModel
    stream : Stream
    truth_t : array_like, shape (K,)
        Times of the true states, s (strictly increasing; covering every epoch).
    truth_states : array_like, shape (K, n)
        True states, linearly interpolated to the epoch times (angles of
        ``model.motion.angle_indices`` on the circle).
    prior_cov : array_like, shape (n, n)
        Covariance of the prior at ``t0`` (J0 = prior_cov^-1).
    form : {"auto", "information", "covariance"}
        As :func:`pcrlb`.
    backend : {"auto", "reference", "compiled"}
        ``"auto"``: the compiled recursion over the engine's schedule when the motion and every
        sensor have a compiled form, else the reference :func:`pcrlb`; ``"reference"``: always
        :func:`pcrlb`; ``"compiled"``: a :class:`ConfigError` when it cannot be compiled.

    Returns
    -------
    ndarray, shape (T, n, n)
        One bound per result row of the run.
    """
    if form not in _FORMS:
        raise ConfigError(f"form: expected 'auto', 'information' or 'covariance', got {form!r}")
    if backend not in ("auto", "reference", "compiled"):
        raise ConfigError(f"backend: expected 'auto', 'reference' or 'compiled', got {backend!r}")
    sched = run_schedule(model, stream)
    te = sched.t
    tt = np.asarray(truth_t, dtype=np.float64)
    X = np.asarray(truth_states, dtype=np.float64)
    if X.ndim != 2 or X.shape[0] != tt.shape[0] or X.shape[1] != model.dim:
        raise ShapeError(
            f"truth_states: expected shape ({tt.shape[0]}, {model.dim}) to match truth_t and "
            f"the model, got {X.shape}"
        )
    t_first = float(te[0]) if t0 is None else float(t0)
    if te[0] < t_first:
        raise DataError(f"t0={t_first:.6f} s is after the first epoch t={te[0]:.6f} s")
    if tt[0] > t_first or tt[-1] < te[-1]:
        raise DataError(
            f"truth_t spans [{tt[0]:.6f}, {tt[-1]:.6f}] s but the run spans "
            f"[{t_first:.6f}, {te[-1]:.6f}] s; the truth must cover every epoch"
        )
    ang = tuple(getattr(model.motion, "angle_indices", ()) or ())
    Xe = interpolate_states(te, tt, X, ang)
    x0 = interpolate_states(np.array([t_first]), tt, X, ang)[0]
    J0 = _inv_spd(np.asarray(prior_cov, dtype=np.float64), "prior_cov")
    if backend != "reference":
        got = _bound_specs(model)
        if got is not None:
            if not np.all(np.isfinite(Xe)):
                raise DataError("truth_states: contains non-finite values")
            specs, force = got
            B = _pcrlb_compiled(
                model, specs, sched, Xe, x0, J0, t_first, u0, form, force_linear=force
            )
            if B is not None:
                return B
        if backend == "compiled":
            raise ConfigError(
                "backend='compiled': the PCRLB needs a compiled form (compiled_spec()) of the "
                f"motion {type(model.motion).__name__} and of every sensor of the model"
            )
    held = _held_controls(sched, u0)
    sensors = [model.sensors[nm] for nm in sched.sensor_names]
    us = sched.upd_sensor.tolist()
    ptr = sched.upd_ptr.tolist()
    prev = [t_first, *te[:-1].tolist()]
    steps = [
        (float(te[k] - prev[k]), held[k], [sensors[us[j]] for j in range(ptr[k], ptr[k + 1])])
        for k in range(te.shape[0])
    ]
    return pcrlb(model.motion, steps, Xe, J0, x0=x0, form=form)


def pcrlb_position_rmse(bound: ArrayLike, pos_idx: ArrayLike | slice = slice(0, 2)) -> float:
    """Lower bound on the position RMSE: sqrt(mean_k trace(bound_k[pos, pos])), m.

    Parameters
    ----------
    bound : array_like, shape (T, n, n)
    pos_idx : slice or index array
        Position entries of the state (default the first two).
    """
    B = np.asarray(bound, dtype=np.float64)
    if B.ndim != 3 or B.shape[1] != B.shape[2]:
        raise ShapeError(f"bound: expected shape (T, n, n), got {B.shape}")
    idx = np.atleast_1d(np.arange(B.shape[1])[pos_idx])  # type: ignore[index]
    d = np.diagonal(B[:, idx][:, :, idx], axis1=1, axis2=2)
    return float(np.sqrt(np.mean(np.sum(d, axis=1))))


# --------------------------------------------------------------------------------------------
# dilution of precision
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Dop:
    """Dilution of precision at one point (inf where the geometry is singular).

    gdop = sqrt(trace (G'G)^-1); hdop = sqrt of its horizontal (x, y) part; vdop = sqrt of its
    vertical part (NaN for a 2-D position).
    """

    gdop: float
    hdop: float
    vdop: float


def _anchors(anchors: ArrayLike, dims: int) -> Array:
    a = np.asarray(anchors, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] not in (2, 3) or a.shape[1] < dims or a.shape[0] < 1:
        raise ShapeError(
            f"anchors: expected shape (K, 2) or (K, 3) with >= {dims} columns, got {a.shape}"
        )
    if not np.all(np.isfinite(a)):
        raise DataError("anchors: expected finite coordinates")
    return a


def _geometry(
    anchors: Array, points: Array, kind: str, tag_height: float, dims: int, ref: int
) -> Array:
    """G for points (P, dims): (P, K or K-1, dims)."""
    if anchors.shape[1] == 3 and dims == 2:
        p3 = np.concatenate([points, np.full((points.shape[0], 1), tag_height)], axis=1)
        diff = p3[:, None, :] - anchors[None, :, :]
    elif anchors.shape[1] == 2 and dims == 2:
        diff = points[:, None, :] - anchors[None, :, :]
    else:
        diff = points[:, None, :] - anchors[None, :, :3]
    dist = np.linalg.norm(diff, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        U = diff[..., :dims] / dist
    U = np.where(dist > 0, U, np.nan)
    if kind == "range":
        return np.asarray(U)
    if kind == "tdoa":
        if not 0 <= ref < anchors.shape[0]:
            raise ConfigError(
                f"ref: expected an anchor index in [0, {anchors.shape[0]}), got {ref}"
            )
        others = [i for i in range(anchors.shape[0]) if i != ref]
        return np.asarray(U[:, others] - U[:, [ref]])
    raise ConfigError(f"kind: expected 'range' or 'tdoa', got {kind!r}")


def _dop_from_G(G: Array, dims: int, cond_max: float = 1e12) -> tuple[Array, Array, Array]:
    P = G.shape[0]
    g = np.full(P, np.inf)
    h = np.full(P, np.inf)
    v = np.full(P, np.inf if dims == 3 else np.nan)
    ok = np.all(np.isfinite(G), axis=(1, 2)) & (G.shape[1] >= dims)
    if not np.any(ok):
        return g, h, v
    A = np.einsum("pki,pkj->pij", G[ok], G[ok])
    w = np.linalg.eigvalsh(A)
    good = w[:, 0] > w[:, -1] / cond_max
    idx = np.flatnonzero(ok)[good]
    if idx.size:
        Ai = np.linalg.inv(A[good])
        dg = np.diagonal(Ai, axis1=1, axis2=2)
        g[idx] = np.sqrt(dg.sum(axis=1))
        h[idx] = np.sqrt(dg[:, :2].sum(axis=1))
        if dims == 3:
            v[idx] = np.sqrt(dg[:, 2])
    return g, h, v


def dop(
    anchors: ArrayLike,
    point: ArrayLike,
    *,
    kind: str = "range",
    tag_height: float = 0.0,
    ref: int = 0,
) -> Dop:
    """GDOP / HDOP / VDOP of an anchor layout at one tag position.

    Parameters
    ----------
    anchors : array_like, shape (K, 2) or (K, 3)
        Anchor positions, m.
    point : array_like, shape (2,) or (3,)
        Tag position; with 2 coordinates and 3-D anchors the tag is at ``tag_height``.
    kind : {"range", "tdoa"}
        Two-way ranging (rows u_i, the unit vectors anchor -> tag) or TDOA (rows u_i - u_ref).
    ref : int
        Reference anchor for TDOA.
    """
    p = np.asarray(point, dtype=np.float64).ravel()
    dims = p.shape[0]
    if dims not in (2, 3):
        raise ShapeError(f"point: expected shape (2,) or (3,), got {p.shape}")
    a = _anchors(anchors, dims)
    G = _geometry(a, p[None, :], kind, float(tag_height), dims, ref)
    g, h, v = _dop_from_G(G, dims)
    return Dop(float(g[0]), float(h[0]), float(v[0]))


def gdop_map(
    anchors: ArrayLike,
    grid_x: ArrayLike,
    grid_y: ArrayLike,
    kind: str = "range",
    tag_height: float = 0.0,
    *,
    ref: int = 0,
    which: str = "gdop",
    dims: int = 2,
) -> Array:
    """DOP of an anchor layout over a horizontal grid.

    Parameters
    ----------
    anchors : array_like, shape (K, 2) or (K, 3)
        Anchor positions, m.
    grid_x, grid_y : array_like, shapes (Nx,), (Ny,)
        Grid coordinates, m.
    kind : {"range", "tdoa"}
    tag_height : float
        Tag height z (m) for 3-D anchors.
    ref : int
        TDOA reference anchor.
    which : {"gdop", "hdop", "vdop"}
    dims : int
        2: solve for (x, y) with the tag at ``tag_height``; 3: solve for (x, y, z) at
        ``z = tag_height`` (needs 3-D anchors); ``"vdop"`` requires 3.

    Returns
    -------
    ndarray, shape (Ny, Nx)
        ``out[i, j]`` at ``(grid_x[j], grid_y[i])``; ``inf`` where G'G is singular (collinear /
        coplanar geometry, too few anchors, a tag on an anchor).
    """
    if which not in ("gdop", "hdop", "vdop"):
        raise ConfigError(f"which: expected 'gdop', 'hdop' or 'vdop', got {which!r}")
    if dims not in (2, 3):
        raise ConfigError(f"dims: expected 2 or 3, got {dims!r}")
    if which == "vdop" and dims != 3:
        raise ConfigError("which='vdop' needs dims=3 (a vertical position to solve for)")
    a = _anchors(anchors, dims)
    gx = np.asarray(grid_x, dtype=np.float64).ravel()
    gy = np.asarray(grid_y, dtype=np.float64).ravel()
    X, Y = np.meshgrid(gx, gy)
    pts = np.stack([X.ravel(), Y.ravel()], axis=1)
    if dims == 3:
        pts = np.concatenate([pts, np.full((pts.shape[0], 1), float(tag_height))], axis=1)
    G = _geometry(a, pts, kind, float(tag_height), dims, ref)
    g, h, v = _dop_from_G(G, dims)
    out = {"gdop": g, "hdop": h, "vdop": v}[which]
    return np.asarray(out.reshape(Y.shape))
