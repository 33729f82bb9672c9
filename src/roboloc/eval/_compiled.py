"""Compiled loops of the evaluation over the engine's schedule: the PCRLB recursion and the
noise-free motion and measurement predictions of the Table I error split.

:func:`pcrlb_schedule` is the recursion of :func:`roboloc.eval.bounds.pcrlb`.

One loop over the :class:`~roboloc.core.schedule.Schedule` of a run (the schedule
every filter backend follows), with F, Q and H evaluated at the true states by the engine's own
model building blocks (:mod:`roboloc.models._blocks`, dispatched on the models'
``compiled_spec()``), so the bound is computed for exactly the models the filters run. Per
epoch k (Tichavsky, Muravchik and Nehorai 1998; see :mod:`roboloc.eval.bounds`)::

    if dt_k > 0:
        Q = Q(dt_k) + diag(jump_var[k])     (a step of a bias path at epoch k; usually 0)
        information form (Q well conditioned): J <- Q^-1 - D21 (J + D11)^-1 D12,
            D11 = F' Q^-1 F, D12 = D21' = -F' Q^-1
        covariance form: J <- (F J^-1 F' + Q)^-1
    J <- J + sum over the epoch's updates of H' R^-1 H;   bound_k = J^-1

``form``: 0 = auto (information form when cond(Q) < 1e5, ``bounds.INFO_FORM_MAX_COND``), 1 =
information, 2 = covariance.
A matrix that is not positive definite stops the loop with ``status = (code, epoch)`` and the
matrix in ``fail``: code 1 Q, 2 J before a covariance-form prediction, 3 the predicted bound,
4 J after the updates. Compiled with ``cache=True``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from roboloc.models._blocks import motion_F, motion_f, motion_Q, sensor_H, sensor_h

#: ``roboloc.eval.bounds.INFO_FORM_MAX_COND`` (a test checks they are equal).
_MAX_COND = 1e5

__all__ = ["inv_spd", "measurement_predictions", "motion_predictions", "pcrlb_schedule"]


@njit(cache=True)
def inv_spd(A: np.ndarray, out: np.ndarray, L: np.ndarray, Li: np.ndarray) -> bool:
    """out = A^-1 through the Cholesky factor of (A + A') / 2; False if not positive definite."""
    n = A.shape[0]
    for i in range(n):
        for j in range(i + 1):
            s = 0.5 * (A[i, j] + A[j, i])
            for q in range(j):
                s -= L[i, q] * L[j, q]
            if i == j:
                if not s > 0.0:
                    return False
                L[i, i] = np.sqrt(s)
            else:
                L[i, j] = s / L[j, j]
        for j in range(i + 1, n):
            L[i, j] = 0.0
    for j in range(n):  # Li = L^-1 (lower triangular)
        for i in range(n):
            Li[i, j] = 0.0
        Li[j, j] = 1.0 / L[j, j]
        for i in range(j + 1, n):
            s = 0.0
            for q in range(j, i):
                s -= L[i, q] * Li[q, j]
            Li[i, j] = s / L[i, i]
    for i in range(n):  # out = Li' Li
        for j in range(i, n):
            s = 0.0
            for q in range(j, n):
                s += Li[q, i] * Li[q, j]
            out[i, j] = s
            out[j, i] = s
    return True


@njit(cache=True)
def pcrlb_schedule(
    mk,
    mp,
    nu,
    t,
    t0,
    x0,
    X,
    ctrl_row,
    ctrl_u,
    u0,
    upd_ptr,
    upd_sensor,
    skind,
    sp,
    sdim,
    Rinv,
    J0,
    form,
    lin,
    dt_idx,
    Fs,
    Qs,
    Qis,
    infos,
    walk_q,
    jump_var,
    out,
    status,
    fail,
):
    """Fill ``out[k]`` (T, n, n) with the bound after epoch k (module docstring).

    ``mk``, ``mp``: motion kind and params; ``nu``: control length; ``t`` (T,) epoch times,
    ``t0`` the prior's time, ``x0`` (n,) the true state there, ``X`` (T, n) the true states at
    the epochs; ``ctrl_row``, ``ctrl_u``, ``u0``: the schedule's control changes and the initial
    control; ``upd_ptr``, ``upd_sensor``: the schedule's updates; ``skind``, ``sp``, ``sdim``:
    kind, params and dimension per sensor; ``Rinv`` (S, m, m) the inverse noise covariances;
    ``J0`` (n, n) the prior information. ``lin``: the motion is linear and ``Fs``, ``Qs``,
    ``Qis`` (D, n, n) and ``infos`` (D,) hold F, Q, Q^-1 and the form choice per distinct
    epoch interval, ``dt_idx`` (T,) the interval of each epoch (computed once, by the model).
    ``walk_q`` (n,): variance rates added to Q's diagonal (times dt) on the non-linear path,
    the per-state walk rates of bias states whose spec carries rate 0 (zeros otherwise).
    ``jump_var`` (T, n) or (0, n): variances added to Q's diagonal at epoch k only (the step
    increments of a bias path over the interval ending at epoch k); an epoch with a step
    chooses its form on its own Q (not the interval's cached one).
    """
    T, n = X.shape
    J = J0.copy()
    F = np.empty((n, n))
    Q = np.empty((n, n))
    Qi = np.empty((n, n))
    P = np.empty((n, n))
    L = np.empty((n, n))
    Li = np.empty((n, n))
    mm = Rinv.shape[1]
    H = np.zeros((mm, n))
    RH = np.zeros((mm, n))
    u = np.zeros(max(nu, 1))
    for i in range(u0.shape[0]):
        u[i] = u0[i]
    x_prev = x0.copy()
    t_prev = t0
    has_jump = jump_var.shape[0] > 0
    for k in range(T):
        dt = t[k] - t_prev
        if dt > 0.0:
            step = False
            if has_jump:
                for i in range(n):
                    if jump_var[k, i] != 0.0:
                        step = True
            if lin:
                i_dt = dt_idx[k]
                F[:, :] = Fs[i_dt]
                Q[:, :] = Qs[i_dt]
                use_info = infos[i_dt]
            else:
                motion_F(mk, mp, x_prev, u, dt, F)
                motion_Q(mk, mp, x_prev, u, dt, Q)
                for i in range(n):
                    Q[i, i] += walk_q[i] * dt
            if step:
                for i in range(n):
                    Q[i, i] += jump_var[k, i]
            if step or not lin:
                use_info = form == 1
                if form == 0:
                    sv = np.linalg.svd(Q)[1]
                    use_info = sv[n - 1] > 0.0 and sv[0] / sv[n - 1] < _MAX_COND
            if use_info and lin and not step:
                Qi[:, :] = Qis[dt_idx[k]]
                D12 = -(F.T @ Qi)
                A = J + F.T @ Qi @ F
                J = Qi - D12.T @ np.linalg.solve(A, D12)
            elif use_info:
                if not inv_spd(Q, Qi, L, Li):
                    status[0] = 1
                    status[1] = k
                    fail[:, :] = Q
                    return
                D12 = -(F.T @ Qi)
                A = J + F.T @ Qi @ F
                J = Qi - D12.T @ np.linalg.solve(A, D12)
            else:
                if not inv_spd(J, P, L, Li):
                    status[0] = 2
                    status[1] = k
                    fail[:, :] = J
                    return
                M = F @ P @ F.T + Q
                if not inv_spd(M, J, L, Li):
                    status[0] = 3
                    status[1] = k
                    fail[:, :] = M
                    return
        x = X[k]
        for j in range(upd_ptr[k], upd_ptr[k + 1]):
            c = upd_sensor[j]
            m = sdim[c]
            sensor_H(skind[c], sp[c], x, H)
            for p in range(m):
                for b in range(n):
                    s = 0.0
                    for q in range(m):
                        s += Rinv[c, p, q] * H[q, b]
                    RH[p, b] = s
            for a in range(n):
                for b in range(n):
                    s = 0.0
                    for p in range(m):
                        s += H[p, a] * RH[p, b]
                    J[a, b] += s
        for a in range(n):
            for b in range(a + 1, n):
                v = 0.5 * (J[a, b] + J[b, a])
                J[a, b] = v
                J[b, a] = v
        if not inv_spd(J, out[k], L, Li):
            status[0] = 4
            status[1] = k
            fail[:, :] = J
            return
        x_prev[:] = x
        t_prev = t[k]
        r = ctrl_row[k]
        if r >= 0:
            for i in range(ctrl_u.shape[1]):
                u[i] = ctrl_u[r, i]


@njit(cache=True)
def motion_predictions(mk, mp, nu, t, X, ctrl_row, ctrl_u, u_first, out):
    """out[k - 1] = f(X[k - 1], u_k, t[k] - t[k - 1]) for k = 1..T-1, with u_k the control
    held over the interval ending at epoch k (``u_first`` before any control change)."""
    T, n = X.shape
    u = np.zeros(max(nu, 1))
    for i in range(u_first.shape[0]):
        u[i] = u_first[i]
    row = np.empty(n)
    for k in range(1, T):
        r = ctrl_row[k - 1]
        if r >= 0:
            for i in range(ctrl_u.shape[1]):
                u[i] = ctrl_u[r, i]
        motion_f(mk, mp, X[k - 1], u, t[k] - t[k - 1], row)
        for i in range(n):
            out[k - 1, i] = row[i]


@njit(cache=True)
def measurement_predictions(kind, p, X, rows, out):
    """out[i, :m] = h(X[rows[i]]) for one sensor (kind, params p)."""
    tmp = np.empty(out.shape[1])
    for i in range(rows.shape[0]):
        sensor_h(kind, p, X[rows[i]], tmp)
        for j in range(out.shape[1]):
            out[i, j] = tmp[j]
