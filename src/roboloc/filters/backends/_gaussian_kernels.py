"""Compiled loops of the Gaussian backend (private; see :mod:`roboloc.filters.backends.gaussian`).

Two kernels walk a block of epochs ``[k_lo, k_hi)`` of the
:class:`~roboloc.core.schedule.Schedule` per call: :func:`run_linearized` (the linear KF and
the EKF: the Kalman equations on the models' analytic Jacobians, Joseph-form covariance update,
as :mod:`roboloc.filters.kalman` and :mod:`roboloc.filters.ekf`) and :func:`run_unscented` (the
UKF with sigma points redrawn before every update, circular means for angle states,
P' = P - K S K^T, as :mod:`roboloc.filters.ukf`). Both read the models through the shared
blocks of :mod:`roboloc.models._blocks` and update through the one
:func:`~roboloc.filters.backends._gaussian_update.kalman_update`.

The filter state between blocks lives in the caller's arrays: ``m`` (n,), ``P`` (n, n), the
held control ``u`` (max(nu, 1),) and ``tp`` (1,) = the time of the last epoch done (the
prior's time before the first block); the kernels update them in place, so consecutive calls
over ``[0, k1)``, ``[k1, k2)``, ... give the same numbers, bit for bit, as one call over
``[0, T)``. Outputs are written at their global epoch / update indices. A numerical failure
is reported through ``status = (code, update index, epoch)``: code 1 = the innovation
covariance is not positive definite (S copied to ``fail_S``), code 2 = an update produced a
non-finite mean or covariance. A predicted-moment stack (``mean_p``, ``cov_p``) or the
cross-covariance stack (``cross``) passed with 0 rows is not kept and never written.
``upd_rscale`` (U,) scales each update's noise (per-measurement sigma; 1.0 = the sensor's R).
Bias re-acquisition (:class:`~roboloc.filters.robust.BiasReacquire`; off when ``rq_after`` is
0): ``sbias`` (S,) is each sensor's bias state (-1: none), ``rq_cnt`` (n,) the consecutive
gate rejections per state (carried between blocks like ``m``, ``P``), ``rq_out`` (U,) flags the
updates that triggered one; at the end of such an epoch ``rq_var`` is added to the flagged
bias states' variances (before the angle wrap and the covariance repair).
Bias jumps (:class:`~roboloc.filters.robust.BiasJump`; off when ``jp_var`` is 0): an update of
a sensor ``s`` with a bias state and ``jp_prob[s]`` > 0 goes through
:func:`~roboloc.filters.backends._gaussian_update.jump_update` (walk-only and jumped
hypotheses merged), its jump's posterior probability written to ``jp_out`` (U,).
The kernels release the GIL (``nogil``), so independent runs (Monte Carlo campaigns) can share
a process's threads.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import numpy as np
from numba import njit

from roboloc.filters.backends._gaussian_update import (
    end_epoch,
    jump_update,
    linearized_moments,
    linearized_predict,
    mode_update,
    scheduled_update,
    sym,
    update_workspace,
)
from roboloc.models._blocks import (
    chol,
    motion_f,
    motion_Q,
    sensor_H,
    sensor_h,
    wrap_angle,
)
from roboloc.models._spec import MOTION_INERTIAL3D

__all__: list[str] = []

_nonrt: Any = functools.partial(njit, cache=True, _nrt=False)
_inline: Any = functools.partial(njit, cache=True, forceinline=True)


@njit(cache=True, nogil=True)
def _unwrap_rotvec(Y, r, ns):
    """Each propagated sigma point's rotation vector ``Y[q, r:r+3]`` replaced by its
    equivalent ``phi (1 + 2 pi j / |phi|)``, j in -2..2, nearest ``Y[0, r:r+3]``: the
    reference UKF's ``unwrap_rotvec`` (one chart about the predicted attitude)."""
    r0, r1, r2 = Y[0, r], Y[0, r + 1], Y[0, r + 2]
    for q in range(ns):
        p0, p1, p2 = Y[q, r], Y[q, r + 1], Y[q, r + 2]
        t = math.sqrt(p0 * p0 + p1 * p1 + p2 * p2)
        if not t > 1e-12:
            continue
        b0, b1, b2 = p0, p1, p2
        best = (p0 - r0) ** 2 + (p1 - r1) ** 2 + (p2 - r2) ** 2
        for j in (-2, -1, 1, 2):
            f = 1.0 + 2.0 * math.pi * j / t
            c0, c1, c2 = p0 * f, p1 * f, p2 * f
            d = (c0 - r0) ** 2 + (c1 - r1) ** 2 + (c2 - r2) ** 2
            if d < best:
                b0, b1, b2, best = c0, c1, c2, d
        Y[q, r], Y[q, r + 1], Y[q, r + 2] = b0, b1, b2


@njit(cache=True)
def _close_epoch(k, updated, m, P, Lp, angle, ctrl_row, ctrl_u, nu, u, mean, cov, rep_out):
    """End of epoch ``k``: wrap the angle states after its updates, store the moments
    (:func:`~roboloc.filters.backends._gaussian_update.end_epoch`) and take up its control."""
    if updated:
        for a in range(angle.shape[0]):
            m[angle[a]] = wrap_angle(m[angle[a]])
    end_epoch(k, m, P, Lp, mean, cov, rep_out)
    row = ctrl_row[k]
    if row >= 0:
        for i in range(nu):
            u[i] = ctrl_u[row, i]


@_nonrt
def _count_gated(b, acc, after, cnt, rq_out, jj):
    """Bias re-acquisition count of update ``jj`` on bias state ``b`` (-1: none): an accepted
    update restarts ``cnt[b]``, a gated one adds one; the ``after``-th restarts it and flags
    ``rq_out[jj]``. Returns 1 when it flagged, else 0 (as
    :func:`roboloc.filters.run.reacquire_after_gating`)."""
    if b < 0:
        return 0
    if acc:
        cnt[b] = 0
        return 0
    cnt[b] += 1
    if cnt[b] >= after:
        cnt[b] = 0
        rq_out[jj] = True
        return 1
    return 0


@_nonrt
def _reacquire(lo, hi, upd_sensor, sbias, var, rq_out, P):
    """End of an epoch with re-acquisitions: ``var`` added to the variance of the bias state
    of each update ``lo .. hi - 1`` flagged in ``rq_out``, in update order."""
    for jj in range(lo, hi):
        if rq_out[jj]:
            b = sbias[upd_sensor[jj]]
            P[b, b] = P[b, b] + var


@njit(cache=True)
def _jump_tables(sbias, jp_prob, jp_var, jp_nlos, nl_mu, n, mm):
    """The bias-jump tables and scratch space of :func:`_update`: ``(sbias, jp_prob, jp_var,
    cb, P1, Pxz1, Szz1, S1, dx1, jp_nlos, nl_mu, modes)``, ``modes`` the further scratch of
    :func:`~roboloc.filters.backends._gaussian_update.mode_update`."""
    P1 = np.empty((n, n))
    Pxz1 = np.empty((n, mm))
    Szz1 = np.empty((mm, mm))
    S1 = np.empty((mm, mm))
    dx1 = np.empty(n)
    nm = n if jp_nlos[0] > 0.0 else 0
    modes = (
        P1, np.empty((nm, nm)), np.empty((nm, nm)), Pxz1, Szz1, S1, dx1, np.empty(nm),
        np.empty(nm), np.empty(nm),
    )  # fmt: skip
    return (sbias, jp_prob, jp_var, np.ones(mm), P1, Pxz1, Szz1, S1, dx1, jp_nlos, nl_mu, modes)


@_inline
def _update(
    jj, k, s_, ms, m, P, y, Pxz, Szz, H, tables, rscale, joseph, ws, S, dx, traces, status,
    fail_S, jumps, jp_out,
):  # fmt: skip
    """Update ``jj`` through :func:`jump_update` when its sensor has a bias state and the run
    takes bias jumps (its posterior jump probability into ``jp_out[jj]``; a scalar one
    through :func:`mode_update` when the jumps carry a LOS / NLOS mode, ``jp_nlos = (scale,
    gate_mix, prior)`` with scale > 0, the links' P(N) in ``nl_mu``), else through
    :func:`scheduled_update`; ``joseph`` (the EKF): the bias coefficients are the column
    ``H[:, b]``, else (the UKF's sigma-point form) 1. Returns ``(ok, accepted)``."""
    sbias, jp_prob, jp_var, cb, P1, Pxz1, Szz1, S1, dx1, jp_nlos, nl_mu, modes = jumps
    b = sbias[s_]
    if jp_var > 0.0 and b >= 0 and jp_prob[s_] > 0.0:
        for i in range(ms):
            cb[i] = H[i, b] if joseph else 1.0
        if ms == 1 and jp_nlos[0] > 0.0:
            ok, acc, jp_out[jj] = mode_update(
                jj, k, s_, ms, m, P, y, Pxz, Szz, H, tables, rscale, joseph, ws,
                S, dx, traces,
                status, fail_S, b, jp_prob[s_], jp_var, cb, modes, jp_nlos[0], jp_nlos[1],
                nl_mu,
            )  # fmt: skip
            return ok, acc
        ok, acc, jp_out[jj] = jump_update(
            jj, k, s_, ms, m, P, y, Pxz, Szz, H, tables, rscale, joseph, ws, S, dx, traces,
            status, fail_S, b, jp_prob[s_], jp_var, cb, P1, Pxz1, Szz1, S1, dx1,
        )  # fmt: skip
        return ok, acc
    return scheduled_update(
        jj, k, s_, ms, m, P, y, Pxz, Szz, H, tables, rscale, joseph, True, ws, S, dx, traces,
        status, fail_S,
    )  # fmt: skip


@njit(cache=True, nogil=True)
def run_linearized(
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
    rq_after,
    rq_var,
    jp_prob,
    jp_var,
    jp_nlos,
    t,
    upd_ptr,
    upd_sensor,
    upd_z,
    upd_rscale,
    ctrl_row,
    ctrl_u,
    k_lo,
    k_hi,
    m,
    P,
    u,
    tp,
    rq_cnt,
    nl_mu,
    mean,
    cov,
    mean_p,
    cov_p,
    cross,
    innov,
    S_out,
    nis_out,
    ll_out,
    acc_out,
    jit_out,
    rep_out,
    rq_out,
    jp_out,
    status,
    fail_S,
):
    """KF (``is_kf``) or EKF over epochs [k_lo, k_hi); state and outputs in place (module
    docstring)."""
    n = m.shape[0]
    mm = upd_z.shape[1]
    keep_pred = mean_p.shape[0] > 0  # a (0, n) / (0, n, n) stack: not kept
    keep_cross = cross.shape[0] > 0
    ws = update_workspace(n, mm)
    tables = (sR, sRinv, rob_dof, rob_it, gate)
    traces = (innov, S_out, nis_out, ll_out, acc_out, jit_out)
    F = np.empty((n, n))
    Q = np.empty((n, n))
    C = np.empty((n, n))
    mn = np.empty(n)
    bu = np.empty(n)
    dx = np.empty(n)
    H = np.zeros((mm, n))
    zhat = np.empty(mm)
    y = np.empty(mm)
    PHt = np.empty((n, mm))
    S = np.empty((mm, mm))
    Szz = np.empty((mm, mm))
    Lp = np.zeros((n, n))
    prow = np.empty(sp.shape[1])
    jumps = _jump_tables(sbias, jp_prob, jp_var, jp_nlos, nl_mu, n, mm)
    t_prev = tp[0]
    hits = 0
    for k in range(k_lo, k_hi):
        dt = t[k] - t_prev
        if dt > 0.0:
            linearized_predict(is_kf, mkind, mp, angle, m, P, u, dt, F, Q, C, mn, bu)
            if keep_cross:
                for i in range(n):
                    for j in range(n):
                        cross[k, i, j] = C[i, j]
        if keep_pred:
            for i in range(n):
                mean_p[k, i] = m[i]
                for j in range(n):
                    cov_p[k, i, j] = P[i, j]
        lo, hi = upd_ptr[k], upd_ptr[k + 1]
        for jj in range(lo, hi):
            s_ = upd_sensor[jj]
            ms = sdim[s_]
            for i in range(prow.shape[0]):
                prow[i] = sp[s_, i]
            sensor_h(skind[s_], prow, m, zhat)
            sensor_H(skind[s_], prow, m, H)
            for i in range(ms):
                y[i] = upd_z[jj, i] - zhat[i]
            linearized_moments(P, H, ms, PHt, Szz)
            ok, acc = _update(
                jj, k, s_, ms, m, P, y, PHt, Szz, H, tables, upd_rscale[jj], True, ws, S, dx,
                traces, status, fail_S, jumps, jp_out,
            )  # fmt: skip
            if not ok:
                return
            if rq_after > 0:
                hits += _count_gated(sbias[s_], acc, rq_after, rq_cnt, rq_out, jj)
        if hits > 0:
            _reacquire(lo, hi, upd_sensor, sbias, rq_var, rq_out, P)
            hits = 0
        _close_epoch(k, hi > lo, m, P, Lp, angle, ctrl_row, ctrl_u, nu, u, mean, cov, rep_out)
        t_prev = t[k]
    tp[0] = t_prev


@njit(cache=True)
def _eig_sqrt(A, L, n):
    """L = V sqrt(max(w, 0)) from the eigen-decomposition of sym(A) (singular P fallback)."""
    sym(A, n)
    wv, V = np.linalg.eigh(A)
    for i in range(n):
        for j in range(n):
            L[i, j] = V[i, j] * math.sqrt(max(wv[j], 0.0))


@_nonrt
def _scaled_chol(P, c, A, L, n):
    """A = c P and its lower Cholesky factor L; False if c P is not positive definite."""
    for i in range(n):
        for j in range(n):
            A[i, j] = c * P[i, j]
    return chol(A, L, n)


@_nonrt
def _fill_sigma(m, L, X, n):
    """X (2n+1, n): m, m + L[:, i], m - L[:, i]."""
    for j in range(n):
        X[0, j] = m[j]
    for i in range(n):
        for j in range(n):
            X[1 + i, j] = m[j] + L[j, i]
            X[1 + n + i, j] = m[j] - L[j, i]


@njit(cache=True)
def _sigma_points(m, P, c, X, A, L, n):
    """Sigma points of (m, P): L L^T = c P by Cholesky, or the symmetric square root of the
    clipped eigen-decomposition when c P is not positive definite (as the reference)."""
    if not _scaled_chol(P, c, A, L, n):
        _eig_sqrt(A, L, n)
    _fill_sigma(m, L, X, n)


@njit(cache=True, nogil=True)
def run_unscented(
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
    rq_after,
    rq_var,
    jp_prob,
    jp_var,
    jp_nlos,
    t,
    upd_ptr,
    upd_sensor,
    upd_z,
    upd_rscale,
    ctrl_row,
    ctrl_u,
    k_lo,
    k_hi,
    m,
    P,
    u,
    tp,
    rq_cnt,
    nl_mu,
    Wm,
    Wc,
    c,
    mean,
    cov,
    mean_p,
    cov_p,
    cross,
    innov,
    S_out,
    nis_out,
    ll_out,
    acc_out,
    jit_out,
    rep_out,
    rq_out,
    jp_out,
    status,
    fail_S,
):
    """UKF over epochs [k_lo, k_hi); state and outputs in place (module docstring)."""
    n = m.shape[0]
    mm = upd_z.shape[1]
    keep_pred = mean_p.shape[0] > 0  # a (0, n) / (0, n, n) stack: not kept
    keep_cross = cross.shape[0] > 0
    ns = 2 * n + 1
    ws = update_workspace(n, mm)
    tables = (sR, sRinv, rob_dof, rob_it, gate)
    traces = (innov, S_out, nis_out, ll_out, acc_out, jit_out)
    X = np.empty((ns, n))
    Y = np.empty((ns, n))
    Z = np.empty((ns, mm))
    A = np.empty((n, n))
    Ln = np.zeros((n, n))
    Q = np.empty((n, n))
    mn = np.empty(n)
    dx = np.empty(n)
    H = np.zeros((mm, n))  # not read: the sigma-point update is not in Joseph form
    zhat = np.empty(mm)
    y = np.empty(mm)
    Pxz = np.empty((n, mm))
    S = np.empty((mm, mm))
    na = angle.shape[0]
    prow = np.empty(sp.shape[1])
    xq = np.empty(n)
    yq = np.empty(n)
    zq = np.empty(mm)
    Szz = np.empty((mm, mm))
    Lp = np.zeros((n, n))
    jumps = _jump_tables(sbias, jp_prob, jp_var, jp_nlos, nl_mu, n, mm)
    t_prev = tp[0]
    hits = 0
    for k in range(k_lo, k_hi):
        dt = t[k] - t_prev
        if dt > 0.0:
            _sigma_points(m, P, c, X, A, Ln, n)
            for q in range(ns):
                for j in range(n):
                    xq[j] = X[q, j]
                motion_f(mkind, mp, xq, u, dt, yq)
                for j in range(n):
                    Y[q, j] = yq[j]
            if mkind == MOTION_INERTIAL3D:  # the attitude phi at 6:9 (rotvec_indices)
                _unwrap_rotvec(Y, 6, ns)
            for j in range(n):
                s = 0.0
                for q in range(ns):
                    s += Wm[q] * Y[q, j]
                mn[j] = s
            for a in range(na):
                ia = angle[a]
                ss = 0.0
                sc = 0.0
                for q in range(ns):
                    ss += Wm[q] * math.sin(Y[q, ia])
                    sc += Wm[q] * math.cos(Y[q, ia])
                mn[ia] = wrap_angle(math.atan2(ss, sc))
            # dY into Y, dX into X
            for q in range(ns):
                for j in range(n):
                    Y[q, j] -= mn[j]
                    X[q, j] -= m[j]
                for a in range(na):
                    Y[q, angle[a]] = wrap_angle(Y[q, angle[a]])
            motion_Q(mkind, mp, m, u, dt, Q)
            for i in range(n):
                for j in range(n):
                    s = 0.0
                    r = 0.0
                    for q in range(ns):
                        s += Y[q, i] * Wc[q] * Y[q, j]
                        r += X[q, i] * Wc[q] * Y[q, j]
                    P[i, j] = s + Q[i, j]
                    if keep_cross:
                        cross[k, i, j] = r
            sym(P, n)
            for i in range(n):
                m[i] = mn[i]
        if keep_pred:
            for i in range(n):
                mean_p[k, i] = m[i]
                for j in range(n):
                    cov_p[k, i, j] = P[i, j]
        lo, hi = upd_ptr[k], upd_ptr[k + 1]
        for jj in range(lo, hi):
            s_ = upd_sensor[jj]
            ms = sdim[s_]
            for i in range(prow.shape[0]):
                prow[i] = sp[s_, i]
            _sigma_points(m, P, c, X, A, Ln, n)
            for q in range(ns):
                for j in range(n):
                    xq[j] = X[q, j]
                sensor_h(skind[s_], prow, xq, zq)
                for i in range(ms):
                    Z[q, i] = zq[i]
            for i in range(ms):
                s = 0.0
                for q in range(ns):
                    s += Wm[q] * Z[q, i]
                zhat[i] = s
            for q in range(ns):
                for i in range(ms):
                    Z[q, i] -= zhat[i]
                for j in range(n):
                    X[q, j] -= m[j]
            for i in range(ms):
                y[i] = upd_z[jj, i] - zhat[i]
                for j in range(ms):
                    s = 0.0
                    for q in range(ns):
                        s += Z[q, i] * Wc[q] * Z[q, j]
                    Szz[i, j] = s
            for i in range(n):
                for j in range(ms):
                    s = 0.0
                    for q in range(ns):
                        s += X[q, i] * Wc[q] * Z[q, j]
                    Pxz[i, j] = s
            ok, acc = _update(
                jj, k, s_, ms, m, P, y, Pxz, Szz, H, tables, upd_rscale[jj], False, ws, S, dx,
                traces, status, fail_S, jumps, jp_out,
            )  # fmt: skip
            if not ok:
                return
            if rq_after > 0:
                hits += _count_gated(sbias[s_], acc, rq_after, rq_cnt, rq_out, jj)
        if hits > 0:
            _reacquire(lo, hi, upd_sensor, sbias, rq_var, rq_out, P)
            hits = 0
        _close_epoch(k, hi > lo, m, P, Lp, angle, ctrl_row, ctrl_u, nu, u, mean, cov, rep_out)
        t_prev = t[k]
    tp[0] = t_prev
