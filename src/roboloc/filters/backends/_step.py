"""Compiled single steps of the Gaussian filters, for measurements that arrive one at a time.

The streaming session (:mod:`roboloc.online`) applies one measurement (or one control change)
per call: predict from the belief's time to the measurement's time, then update with it.

* :func:`linearized_step` (KF / EKF) is built from the shared pieces: the prediction
  :func:`~roboloc.filters.backends._gaussian_update.linearized_predict` (m' = f(m, u, dt),
  P' = F P F^T + Q, eq. 25, 27 generalised, on the motion blocks of
  :mod:`roboloc.models._blocks`), the sensor blocks ``sensor_h`` / ``sensor_H`` for the
  linearisation, and the one Gaussian update
  :func:`~roboloc.filters.backends._gaussian_update.kalman_update` (eq. 18, 23, 24
  generalised, Joseph form; gate, Student-t noise, per-measurement noise scale), then the angle
  wrap and the covariance repair of an epoch's end, in the order of the offline kernel
  (:func:`~roboloc.filters.backends._gaussian_kernels.run_linearized`).
* :func:`unscented_step` (UKF) runs the offline kernel
  :func:`~roboloc.filters.backends._gaussian_kernels.run_unscented` over a one-epoch schedule.

So a streamed step is an epoch of the offline compiled run with one measurement (without the
bias re-acquisition of :class:`~roboloc.filters.robust.BiasReacquire`, whose count of gate
rejections is the offline run's: a streaming session does not re-acquire). The bias jumps of
:class:`~roboloc.filters.robust.BiasJump` are per measurement and are applied (``sbias`` the
bias state of each sensor, -1 for none; ``jp_prob``, ``jp_var`` as in the offline kernels).

Calling convention (float64 C-contiguous arrays; ``m``, ``P`` and ``u`` are the caller's
state and are written only when the step succeeds)::

    linearized_step(is_kf, mkind, mp, nu, angle, skind, sp, sdim, sR, sRinv, rob_dof, rob_it,
                    gate, sbias, jp_prob, jp_var, jp_nlos, s, z (mm,), rscale, t, t_prev,
                    u (max(nu, 1),), m (n,), P (n, n), nl_mu (n,), out (6,))
    unscented_step(mkind, ... the same after is_kf ..., P, nl_mu, Wm, Wc, c, out)

``s`` is the sensor index (a row of the tables), ``-1`` for a prediction without an update;
``rscale`` multiplies the sensor's noise variance (1.0: the configured noise). ``jp_nlos``
and ``nl_mu`` are the LOS / NLOS mode's table and each bias state's link P(NLOS), the caller's
state like ``m`` and ``P`` (:func:`~roboloc.filters.backends._gaussian_update.mode_update`).
``out``
receives ``[status, nis, accepted, jitter, repaired, loglik]``: status 0 = done,
1 = the innovation covariance is not positive definite, 2 = a non-finite update.

numba's on-disk cache keys a kernel on its own source file only, while these kernels carry
compiled copies of the functions they call; :mod:`roboloc._jitcache` drops every cached
kernel when any kernel source changes, so a step is never loaded beside kernels built from
newer sources.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit
from numpy.typing import NDArray

from roboloc.filters.backends import _gaussian_kernels as gk
from roboloc.filters.backends._gaussian_update import (
    finite_vec,
    jump_update,
    kalman_update,
    linearized_moments,
    linearized_predict,
    mode_update,
    needs_repair,
    repair_covariance,
    update_workspace,
)
from roboloc.filters.backends._runtime import runtime_int
from roboloc.models._blocks import sensor_H, sensor_h, wrap_angle

__all__ = ["StepTables", "linearized_step", "step_tables", "unscented_step", "warm"]

Array = NDArray[np.float64]


@njit(cache=True, nogil=True)
def linearized_step(
    is_kf,
    mkind,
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
    sbias,
    jp_prob,
    jp_var,
    jp_nlos,
    s,
    z,
    rscale,
    t,
    t_prev,
    u,
    m,
    P,
    nl_mu,
    out,
):
    """One KF (``is_kf``) / EKF step: predict to ``t``, update with sensor ``s`` (module
    docstring)."""
    n = m.shape[0]
    mm = sR.shape[1]
    na = angle.shape[0]
    mw = m.copy()
    Pw = P.copy()
    muw = nl_mu.copy()
    for i in range(6):
        out[i] = 0.0
    dt = t - t_prev
    if dt > 0.0:
        F = np.empty((n, n))
        Q = np.empty((n, n))
        C = np.empty((n, n))
        linearized_predict(
            is_kf, mkind, mp, angle, mw, Pw, u, dt, F, Q, C, np.empty(n), np.empty(n)
        )
    if s >= 0:
        ms = sdim[s]
        ws = update_workspace(n, mm)
        H = np.zeros((mm, n))
        zhat = np.empty(mm)
        y = np.empty(mm)
        PHt = np.empty((n, mm))
        Szz = np.empty((mm, mm))
        S = np.empty((mm, mm))
        dx = np.empty(n)
        prow = sp[s]
        sensor_h(skind[s], prow, mw, zhat)
        sensor_H(skind[s], prow, mw, H)
        for i in range(ms):
            y[i] = z[i] - zhat[i]
        linearized_moments(Pw, H, ms, PHt, Szz)
        b_ = sbias[s]
        if jp_var > 0.0 and b_ >= 0 and jp_prob[s] > 0.0:  # the bias-jump mixture
            cb = np.empty(mm)
            for i in range(ms):
                cb[i] = H[i, b_]
            tr = (
                np.zeros((1, mm)), np.zeros((1, mm, mm)), np.zeros(1), np.zeros(1),
                np.zeros(1, dtype=np.bool_), np.zeros(1),
            )  # fmt: skip
            st = np.zeros(3, dtype=np.int64)
            zero = runtime_int(0)  # int64, as the offline kernels' indices (_runtime)
            tabs = (sR, sRinv, rob_dof, rob_it, gate)
            if ms == 1 and jp_nlos[0] > 0.0:  # with the LOS / NLOS mode per link
                scr = (
                    np.empty((n, n)), np.empty((n, n)), np.empty((n, n)), np.empty((n, mm)),
                    np.empty((mm, mm)), np.empty((mm, mm)), np.empty(n), np.empty(n),
                    np.empty(n), np.empty(n),
                )  # fmt: skip
                _ok, accepted, _w = mode_update(
                    zero, zero, s, ms, mw, Pw, y, PHt, Szz, H, tabs, rscale, True,
                    ws, S, dx, tr,
                    st, np.zeros((mm, mm)), b_, jp_prob[s], jp_var, cb, scr, jp_nlos[0],
                    jp_nlos[1], muw,
                )  # fmt: skip
            else:
                _ok, accepted, _w = jump_update(
                    zero, zero, s, ms, mw, Pw, y, PHt, Szz, H, tabs, rscale, True, ws, S, dx,
                    tr, st, np.zeros((mm, mm)), b_, jp_prob[s], jp_var, cb, np.empty((n, n)),
                    np.empty((n, mm)), np.empty((mm, mm)), np.empty((mm, mm)), np.empty(n),
                )  # fmt: skip
            code, nis, ll, jit = st[0], tr[2][0], tr[3][0], tr[5][0]
            dx[:] = 0.0  # jump_update applied its increment to mw
        else:
            code, accepted, nis, ll, jit = kalman_update(
                Pw, y, PHt, Szz, H, sR[s], sRinv[s], rscale, rob_dof[s], rob_it[s], gate[s],
                True, ms, ws, S, dx,
            )  # fmt: skip
        out[1] = nis
        out[3] = jit
        out[5] = ll
        if code != 0:
            out[0] = code
            return
        if accepted:
            out[2] = 1.0
            for i in range(n):
                mw[i] += dx[i]
            if not finite_vec(mw, n):
                out[0] = 2.0
                return
        for a in range(na):
            mw[angle[a]] = wrap_angle(mw[angle[a]])
    Lp = np.zeros((n, n))
    if needs_repair(Pw, Lp, n) and repair_covariance(Pw, n):
        out[4] = 1.0
    for i in range(n):
        m[i] = mw[i]
        nl_mu[i] = muw[i]
        for j in range(n):
            P[i, j] = Pw[i, j]


@njit(cache=True, nogil=True)
def unscented_step(
    mkind,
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
    sbias,
    jp_prob,
    jp_var,
    jp_nlos,
    s,
    z,
    rscale,
    t,
    t_prev,
    u,
    m,
    P,
    nl_mu,
    Wm,
    Wc,
    c,
    out,
):
    """One UKF step: one epoch of the offline kernel with at most one update (module
    docstring)."""
    n = m.shape[0]
    mm = sR.shape[1]
    tt = np.empty(1)
    tt[0] = t
    ptr = np.zeros(2, dtype=np.int64)
    us = np.zeros(1, dtype=np.int64)
    uz = np.zeros((1, mm))
    rs = np.ones(1)
    if s >= 0:
        ptr[1] = 1
        us[0] = s
        rs[0] = rscale
        for i in range(mm):
            uz[0, i] = z[i]
    crow = np.full(1, -1, dtype=np.int64)
    cu = np.zeros((1, max(nu, 1)))
    mw = m.copy()
    Pw = P.copy()
    uw = u.copy()
    muw = nl_mu.copy()
    tp = np.empty(1)
    tp[0] = t_prev
    mean = np.empty((1, n))
    cov = np.empty((1, n, n))
    none_m = np.empty((0, n))
    none_P = np.empty((0, n, n))
    innov = np.zeros((1, mm))
    S_out = np.zeros((1, mm, mm))
    nis = np.zeros(1)
    ll = np.zeros(1)
    acc = np.zeros(1, dtype=np.bool_)
    jit = np.zeros(1)
    rep = np.zeros(1, dtype=np.bool_)
    status = np.zeros(3, dtype=np.int64)
    fail_S = np.zeros((mm, mm))
    gk.run_unscented(
        mkind,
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
        sbias,  # the bias states, for the bias jumps (no re-acquisition in a step)
        runtime_int(0),  # int64, as the offline call's: one compiled version (_runtime)
        0.0,
        jp_prob,
        jp_var,
        jp_nlos,
        tt,
        ptr,
        us,
        uz,
        rs,
        crow,
        cu,
        runtime_int(0),
        runtime_int(1),
        mw,
        Pw,
        uw,
        tp,
        np.zeros(n, dtype=np.int64),
        muw,
        Wm,
        Wc,
        c,
        mean,
        cov,
        none_m,
        none_P,
        none_P,
        innov,
        S_out,
        nis,
        ll,
        acc,
        jit,
        rep,
        np.zeros(1, dtype=np.bool_),
        np.zeros(1),
        status,
        fail_S,
    )
    out[0] = status[0]
    out[1] = nis[0]
    out[2] = 1.0 if acc[0] else 0.0
    out[3] = jit[0]
    out[4] = 1.0 if rep[0] else 0.0
    out[5] = ll[0]
    if status[0] != 0:
        return
    for i in range(n):
        m[i] = mw[i]
        nl_mu[i] = muw[i]
        for j in range(n):
            P[i, j] = Pw[i, j]


@dataclass(frozen=True, eq=False)
class StepTables:
    """The per-sensor tables a compiled step reads, built once per run.

    Attributes
    ----------
    names : tuple of str
        Sensor names; index ``s`` of a step is a position in this tuple.
    index : dict str -> int
        ``names`` inverted.
    dims : (S,) int, measurement dimension per sensor
    args : tuple
        ``(mkind, mp, nu, angle, skind, sp, sdim, sR, sRinv, rob_dof, rob_it, gate, sbias,
        jp_prob, jp_var, jp_nlos)``, the
        leading arguments of :func:`linearized_step` / :func:`unscented_step` after ``is_kf``.
    n_control : int
        Length of the control ``u`` (0 when the motion ignores it).
    mm : int
        Largest measurement dimension (the width of ``z``).
    """

    names: tuple[str, ...]
    index: dict[str, int]
    dims: NDArray[np.int64]
    args: tuple[Any, ...]
    n_control: int
    mm: int


def step_tables(filt: Any, model: Any, gates: dict[str, float] | None) -> StepTables | str:
    """The compiled tables of ``model`` for ``filt``, or the reason (str) it has none.

    Parameters
    ----------
    filt : KalmanFilter, ExtendedKalmanFilter or UnscentedKalmanFilter
    model : StateSpaceModel
    gates : mapping sensor name -> chi-square NIS threshold, optional
    """
    from roboloc.filters.backends.gaussian import model_specs

    got = model_specs(model)
    if isinstance(got, str):
        return got
    ms, specs = got
    names = tuple(model.sensors)
    S = max(len(names), 1)
    mm = max((int(specs[nm].dim) for nm in names), default=1)
    p_len = max((specs[nm].params.shape[0] for nm in names), default=1)
    skind = np.zeros(S, dtype=np.int64)
    sp = np.zeros((S, max(p_len, 1)))
    sdim = np.ones(S, dtype=np.int64)
    sR = np.zeros((S, mm, mm))
    sRinv = np.zeros((S, mm, mm))
    rob_dof = np.full(S, np.inf)
    rob_it = np.zeros(S, dtype=np.int64)
    gate = np.full(S, np.inf)
    for i, nm in enumerate(names):
        spec = specs[nm]
        skind[i] = spec.kind
        sp[i, : spec.params.shape[0]] = spec.params
        sdim[i] = spec.dim
        sR[i, : spec.dim, : spec.dim] = spec.R
        rob = filt.robust_for(nm) if getattr(filt, "robust", ()) else None
        if rob is not None:
            sRinv[i, : spec.dim, : spec.dim] = np.linalg.inv(np.asarray(spec.R, dtype=float))
            rob_dof[i] = float(rob.dof)
            rob_it[i] = int(rob.iterations)
        if gates and nm in gates:
            gate[i] = float(gates[nm])
    angle = np.asarray(
        [int(i) for i in getattr(model.motion, "angle_indices", ()) or ()], dtype=np.int64
    )
    from roboloc.filters.robust import nlos_table
    from roboloc.filters.run import bias_states, jump_spec

    sbias = bias_states(model, names)
    jp = jump_spec(filt)
    jp_prob = np.full(S, 0.0 if jp is None else jp.prob)
    jp_var = 0.0 if jp is None else float(jp.variance)
    jp_nlos = nlos_table(jp)
    nu = int(ms.n_control)
    args = (
        int(ms.kind),
        ms.params,  # read-only, as the offline kernels get it (one compiled type)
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
        sbias,
        jp_prob,
        jp_var,
        jp_nlos,
    )
    return StepTables(names, {nm: i for i, nm in enumerate(names)}, sdim, args, nu, mm)


def _read_only(a: Array) -> Array:
    a.setflags(write=False)
    return a


def warm(unscented: bool = False) -> None:
    """Load (or compile) :func:`linearized_step` (and :func:`unscented_step`) now, on a
    2-state random walk, so that a session's first measurement does not pay for it."""
    from roboloc.models._spec import MOTION_RANDOM_WALK, SENSOR_POSITION

    n = 2
    args = (
        MOTION_RANDOM_WALK,
        _read_only(np.array([2.0, 0.0, 2.0, 1.0])),  # as step_tables gives it
        2,  # the random walk's n_control (its velocity input, zeros here)
        np.zeros(0, dtype=np.int64),
        np.full(1, SENSOR_POSITION, dtype=np.int64),
        np.array([[2.0]]),
        np.full(1, 2, dtype=np.int64),
        np.eye(2)[None].copy(),
        np.eye(2)[None].copy(),
        np.full(1, np.inf),
        np.zeros(1, dtype=np.int64),
        np.full(1, np.inf),
        np.full(1, -1, dtype=np.int64),
        np.zeros(1),
        0.0,
        np.zeros(3),
    )
    # u as long as the motion reads it (n_control = 2): a 1-entry u made motion_f read past
    # its end, and the garbage that read could be NaN, which failed the warm-up now and then
    z, u, out = np.zeros(2), np.zeros(2), np.zeros(6)
    mu = np.zeros(n)
    linearized_step(False, *args, 0, z, 1.0, 1.0, 0.0, u, np.zeros(n), np.eye(n), mu, out)
    if unscented:
        w = np.full(2 * n + 1, 1.0 / (2 * n + 1))
        unscented_step(*args, 0, z, 1.0, 1.0, 0.0, u, np.zeros(n), np.eye(n), mu, w, w, 1.0, out)
