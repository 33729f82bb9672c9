"""Compiled loops of the Gaussian backend (private; see :mod:`roboloc.filters.backends.gaussian`).

Two kernels walk the whole :class:`~roboloc.core.schedule.Schedule` in one call:
:func:`run_linearized` (the linear KF and the EKF: the Kalman equations on the models'
analytic Jacobians, Joseph-form covariance update, as :mod:`roboloc.filters.kalman` and
:mod:`roboloc.filters.ekf`) and :func:`run_unscented` (the UKF with sigma points redrawn before
every update, circular means for angle states, as :mod:`roboloc.filters.ukf`). Both read the
models through the shared blocks of :mod:`roboloc.models._blocks` and report a
numerical failure through ``status = (code, update index, epoch)``: code 1 = the innovation
covariance is not positive definite (S copied to ``fail_S``), code 2 = an update produced a
non-finite mean or covariance. A predicted-moment stack (``mean_p``, ``cov_p``) or the
cross-covariance stack (``cross``) passed with 0 rows is not kept and never written. The
kernels release the GIL (``nogil``), so independent runs (Monte Carlo campaigns) can share a
process's threads.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import numpy as np
from numba import njit

from roboloc.models._blocks import (
    LOG_2PI,
    cho_solve_vec,
    chol,
    motion_F,
    motion_f,
    motion_Q,
    sensor_H,
    sensor_h,
    wrap_angle,
)

__all__: list[str] = []

_nonrt: Any = functools.partial(njit, cache=True, _nrt=False)

S_NOT_PD = 1
NOT_FINITE = 2
JITTER_STEPS = 7  # roboloc.filters.robust.JITTER_STEPS
REPAIR_REL = 1e-9  # roboloc.filters.robust._REPAIR_REL
FLOOR_REL = 1e-12  # roboloc.filters.robust._FLOOR_REL


@_nonrt
def _sym(A: np.ndarray, k: int) -> None:
    for i in range(k):
        for j in range(i + 1, k):
            a = 0.5 * (A[i, j] + A[j, i])
            A[i, j] = a
            A[j, i] = a


@_nonrt
def _finite(m: np.ndarray, P: np.ndarray, n: int) -> bool:
    for i in range(n):
        if not math.isfinite(m[i]):
            return False
        for j in range(n):
            if not math.isfinite(P[i, j]):
                return False
    return True


@_nonrt
def _innovation_stats(S, L, A, y, w, ms):
    """Guarded Cholesky of S (ms, ms) into L (:func:`_guarded_chol`), NIS and
    log N(y; 0, S + jitter I); the jitter, -1.0 when S could not be factored."""
    d = _guarded_chol(S, L, A, ms)
    if d < 0.0:
        return math.nan, math.nan, d
    cho_solve_vec(L, y, w, ms)
    nis = 0.0
    logdet = 0.0
    for i in range(ms):
        nis += y[i] * w[i]
        logdet += math.log(L[i, i])
    loglik = -0.5 * (nis + 2.0 * logdet + ms * LOG_2PI)
    return nis, loglik, d


@_nonrt
def _gain(L, Pxz, K, wk, w, n, ms):
    """K = Pxz S^-1 row by row, (n, ms)."""
    for i in range(n):
        for j in range(ms):
            wk[j] = Pxz[i, j]
        cho_solve_vec(L, wk, w, ms)
        for j in range(ms):
            K[i, j] = w[j]


@_nonrt
def _guarded_chol(S, L, A, ms):
    """Cholesky of S into L, else of S + d I for d = 1e-12 * mean(diag S) * 10^i,
    i = 0 .. 6 (as :func:`roboloc.filters.robust.guarded_cholesky`); the d used (0.0 for S
    itself) or -1.0 when every try failed."""
    for i in range(ms):
        for j in range(ms):
            if not math.isfinite(S[i, j]):
                return -1.0
    if chol(S, L, ms):
        return 0.0
    tr = 0.0
    for i in range(ms):
        tr += S[i, i]
    base = tr / ms
    if not base > 0.0:
        return -1.0
    for q in range(JITTER_STEPS):
        d = base * 1e-12 * 10.0**q
        for i in range(ms):
            for j in range(ms):
                A[i, j] = S[i, j]
            A[i, i] += d
        if chol(A, L, ms):
            return d
    return -1.0


@_nonrt
def _student_t_weight(y, Szz, R, Rinv, dof, iters, ms, Sw, Lw, a, r, col, bcol, B):
    """The VB Student-t precision scale lambda (as
    :func:`roboloc.filters.robust.student_t_weight`): ``iters`` fixed-point sweeps of
    lambda = (nu + m) / (nu + tr(R^-1 D)), D = Re S^-1 y y^T S^-1 Re + Szz - Szz S^-1 Szz."""
    lam = 1.0
    for _it in range(iters):
        for i in range(ms):
            for j in range(ms):
                Sw[i, j] = Szz[i, j] + R[i, j] / lam
        if not chol(Sw, Lw, ms):
            return lam
        cho_solve_vec(Lw, y, a, ms)
        for i in range(ms):
            s = 0.0
            for p in range(ms):
                s += (R[i, p] / lam) * a[p]
            r[i] = s
        for j in range(ms):  # B = S^-1 Szz, column by column
            for i in range(ms):
                col[i] = Szz[i, j]
            cho_solve_vec(Lw, col, bcol, ms)
            for i in range(ms):
                B[i, j] = bcol[i]
        tr = 0.0
        for i in range(ms):
            for j in range(ms):
                d = r[i] * r[j] + Szz[i, j]
                for p in range(ms):
                    d -= Szz[i, p] * B[p, j]
                tr += Rinv[j, i] * d
        lam = (dof + ms) / (dof + tr)
    return lam


@_nonrt
def _robust_noise(y, Szz, R, Rinv, dof, iters, jit, ms, Ru, S, L, A, Sw, Lw, a, r, col, bcol, B):
    """Ru = R / lambda + jit I (lambda of the Student-t update when ``iters`` > 0 and ``dof``
    is finite, else 1); when Ru differs from R, S = Szz + Ru and L its (guarded) Cholesky
    factor. Returns lambda, or -1.0 when S + Ru could not be factored."""
    _sym(Szz, ms)
    lam = 1.0
    if iters > 0 and math.isfinite(dof):
        lam = _student_t_weight(y, Szz, R, Rinv, dof, iters, ms, Sw, Lw, a, r, col, bcol, B)
    for i in range(ms):
        for j in range(ms):
            Ru[i, j] = R[i, j] if lam == 1.0 else R[i, j] / lam
        if jit > 0.0:
            Ru[i, i] += jit
    if lam != 1.0 or jit > 0.0:
        for i in range(ms):
            for j in range(ms):
                S[i, j] = Szz[i, j] + Ru[i, j]
        _sym(S, ms)
        if _guarded_chol(S, L, A, ms) < 0.0:
            return -1.0
    return lam


@njit(cache=True)
def _repair_P(P, n):
    """Raise the eigenvalues of an indefinite P to a floor (as
    :func:`roboloc.filters.robust.repair_covariance`); True when it was repaired."""
    for i in range(n):
        for j in range(n):
            if not math.isfinite(P[i, j]):
                return False
    A = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            A[i, j] = 0.5 * (P[i, j] + P[j, i])
    wv, V = np.linalg.eigh(A)
    top = 0.0
    for i in range(n):
        top = max(top, abs(wv[i]))
    if not wv[0] < -REPAIR_REL * top:
        return False
    floor = FLOOR_REL * max(wv[n - 1], 0.0)
    if not floor > 0.0:
        floor = 1e-300
    for i in range(n):
        wv[i] = max(wv[i], floor)
    for i in range(n):
        for j in range(n):
            s = 0.0
            for p in range(n):
                s += V[i, p] * wv[p] * V[j, p]
            A[i, j] = s
    for i in range(n):
        for j in range(n):
            P[i, j] = 0.5 * (A[i, j] + A[j, i])
    return True


@_nonrt
def _needs_repair(P, Lp, n):
    """True when P has no Cholesky factor (then :func:`_repair_P` decides)."""
    return not chol(P, Lp, n)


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
    t,
    upd_ptr,
    upd_sensor,
    upd_z,
    ctrl_row,
    ctrl_u,
    t0,
    u0,
    m0,
    P0,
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
    status,
    fail_S,
):
    """KF (``is_kf``) or EKF over the schedule; outputs filled in place (module docstring)."""
    n = m0.shape[0]
    mm = upd_z.shape[1]
    T = t.shape[0]
    keep_pred = mean_p.shape[0] > 0  # a (0, n) / (0, n, n) stack: not kept
    keep_cross = cross.shape[0] > 0
    m = m0.copy()
    P = P0.copy()
    u = np.zeros(max(nu, 1))
    for i in range(u0.shape[0]):
        u[i] = u0[i]
    F = np.empty((n, n))
    Q = np.empty((n, n))
    C = np.empty((n, n))
    A = np.empty((n, n))
    IKH = np.empty((n, mm))
    mn = np.empty(n)
    zero = np.zeros(n)
    bu = np.empty(n)
    H = np.zeros((mm, n))
    zhat = np.empty(mm)
    y = np.empty(mm)
    PHt = np.empty((n, mm))
    KR = np.empty((n, mm))
    K = np.empty((n, mm))
    S = np.empty((mm, mm))
    L = np.zeros((mm, mm))
    w = np.empty(mm)
    wk = np.empty(mm)
    Szz = np.empty((mm, mm))
    Ru = np.empty((mm, mm))
    Sj = np.empty((mm, mm))
    Sw = np.empty((mm, mm))
    Lw = np.zeros((mm, mm))
    va = np.empty(mm)
    vr = np.empty(mm)
    vc = np.empty(mm)
    vb = np.empty(mm)
    Bm = np.empty((mm, mm))
    Lp = np.zeros((n, n))
    na = angle.shape[0]
    prow = np.empty(sp.shape[1])
    t_prev = t0
    for k in range(T):
        dt = t[k] - t_prev
        if dt > 0.0:
            motion_F(mkind, mp, m, u, dt, F)
            motion_Q(mkind, mp, m, u, dt, Q)
            if is_kf:
                motion_f(mkind, mp, zero, u, dt, bu)
                for i in range(n):
                    s = 0.0
                    for j in range(n):
                        s += F[i, j] * m[j]
                    mn[i] = s + bu[i]
            else:
                motion_f(mkind, mp, m, u, dt, mn)
                for a in range(na):
                    mn[angle[a]] = wrap_angle(mn[angle[a]])
            # cross = P F^T, P' = F cross + Q
            for i in range(n):
                for j in range(n):
                    s = 0.0
                    for p in range(n):
                        s += P[i, p] * F[j, p]
                    C[i, j] = s
            for i in range(n):
                for j in range(n):
                    s = 0.0
                    for p in range(n):
                        s += F[i, p] * C[p, j]
                    P[i, j] = s + Q[i, j]
            _sym(P, n)
            for i in range(n):
                m[i] = mn[i]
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
            for i in range(n):
                for j in range(ms):
                    s = 0.0
                    for p in range(n):
                        s += P[i, p] * H[j, p]
                    PHt[i, j] = s
            for i in range(ms):
                for j in range(ms):
                    s = 0.0
                    for p in range(n):
                        s += H[i, p] * PHt[p, j]
                    Szz[i, j] = s
                    S[i, j] = s + sR[s_, i, j]
            _sym(S, ms)
            for i in range(ms):
                innov[jj, i] = y[i]
                for j in range(ms):
                    S_out[jj, i, j] = S[i, j]
            nis, ll, jit = _innovation_stats(S, L, Sj, y, w, ms)
            if jit < 0.0:
                for i in range(ms):
                    for j in range(ms):
                        fail_S[i, j] = S[i, j]
                status[0], status[1], status[2] = 1, jj, k
                return
            jit_out[jj] = jit
            nis_out[jj] = nis
            ll_out[jj] = ll
            if nis > gate[s_]:
                acc_out[jj] = False
                continue
            acc_out[jj] = True
            lam = _robust_noise(
                y,
                Szz,
                sR[s_],
                sRinv[s_],
                rob_dof[s_],
                rob_it[s_],
                jit,
                ms,
                Ru,
                S,
                L,
                Sj,
                Sw,
                Lw,
                va,
                vr,
                vc,
                vb,
                Bm,
            )
            if lam < 0.0:
                status[0], status[1], status[2] = 1, jj, k
                return
            _gain(L, PHt, K, wk, w, n, ms)
            for i in range(n):
                s = 0.0
                for j in range(ms):
                    s += K[i, j] * y[j]
                m[i] += s
            # Joseph form (I - K H) P (I - K H)^T + K R K^T in O(n^2 m): with P symmetric,
            # A = (I - K H) P = P - K (P H^T)^T and (I - K H) P (I - K H)^T = A - (A H^T) K^T
            for i in range(n):
                for j in range(n):
                    s = P[i, j]
                    for p in range(ms):
                        s -= K[i, p] * PHt[j, p]
                    A[i, j] = s
            for i in range(n):
                for j in range(ms):
                    s = 0.0
                    for p in range(n):
                        s += A[i, p] * H[j, p]
                    IKH[i, j] = s  # A H^T (n, ms)
                    r = 0.0
                    for p in range(ms):
                        r += K[i, p] * Ru[p, j]
                    KR[i, j] = r
            for i in range(n):
                for j in range(n):
                    s = A[i, j]
                    for p in range(ms):
                        s += (KR[i, p] - IKH[i, p]) * K[j, p]
                    P[i, j] = s
            _sym(P, n)
            if not _finite(m, P, n):
                status[0], status[1], status[2] = 2, jj, k
                return
        if na > 0 and hi > lo:
            for a in range(na):
                m[angle[a]] = wrap_angle(m[angle[a]])
        if _needs_repair(P, Lp, n) and _repair_P(P, n):
            rep_out[k] = True
        for i in range(n):
            mean[k, i] = m[i]
            for j in range(n):
                cov[k, i, j] = P[i, j]
        row = ctrl_row[k]
        if row >= 0:
            for i in range(nu):
                u[i] = ctrl_u[row, i]
        t_prev = t[k]


@njit(cache=True)
def _eig_sqrt(A, L, n):
    """L = V sqrt(max(w, 0)) from the eigen-decomposition of sym(A) (singular P fallback)."""
    _sym(A, n)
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
    t,
    upd_ptr,
    upd_sensor,
    upd_z,
    ctrl_row,
    ctrl_u,
    t0,
    u0,
    m0,
    P0,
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
    status,
    fail_S,
):
    """UKF over the schedule; outputs filled in place (module docstring)."""
    n = m0.shape[0]
    mm = upd_z.shape[1]
    T = t.shape[0]
    keep_pred = mean_p.shape[0] > 0  # a (0, n) / (0, n, n) stack: not kept
    keep_cross = cross.shape[0] > 0
    ns = 2 * n + 1
    m = m0.copy()
    P = P0.copy()
    u = np.zeros(max(nu, 1))
    for i in range(u0.shape[0]):
        u[i] = u0[i]
    X = np.empty((ns, n))
    Y = np.empty((ns, n))
    Z = np.empty((ns, mm))
    A = np.empty((n, n))
    Ln = np.zeros((n, n))
    Q = np.empty((n, n))
    mn = np.empty(n)
    zhat = np.empty(mm)
    y = np.empty(mm)
    Pxz = np.empty((n, mm))
    K = np.empty((n, mm))
    KS = np.empty((n, mm))
    S = np.empty((mm, mm))
    L = np.zeros((mm, mm))
    w = np.empty(mm)
    wk = np.empty(mm)
    na = angle.shape[0]
    prow = np.empty(sp.shape[1])
    xq = np.empty(n)
    yq = np.empty(n)
    zq = np.empty(mm)
    Szz = np.empty((mm, mm))
    Ru = np.empty((mm, mm))
    Sj = np.empty((mm, mm))
    Sw = np.empty((mm, mm))
    Lw = np.zeros((mm, mm))
    va = np.empty(mm)
    vr = np.empty(mm)
    vc = np.empty(mm)
    vb = np.empty(mm)
    Bm = np.empty((mm, mm))
    Lp = np.zeros((n, n))
    t_prev = t0
    for k in range(T):
        dt = t[k] - t_prev
        if dt > 0.0:
            _sigma_points(m, P, c, X, A, Ln, n)
            for q in range(ns):
                for j in range(n):
                    xq[j] = X[q, j]
                motion_f(mkind, mp, xq, u, dt, yq)
                for j in range(n):
                    Y[q, j] = yq[j]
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
            _sym(P, n)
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
                    S[i, j] = s + sR[s_, i, j]
            for i in range(n):
                for j in range(ms):
                    s = 0.0
                    for q in range(ns):
                        s += X[q, i] * Wc[q] * Z[q, j]
                    Pxz[i, j] = s
            _sym(S, ms)
            for i in range(ms):
                innov[jj, i] = y[i]
                for j in range(ms):
                    S_out[jj, i, j] = S[i, j]
            nis, ll, jit = _innovation_stats(S, L, Sj, y, w, ms)
            if jit < 0.0:
                for i in range(ms):
                    for j in range(ms):
                        fail_S[i, j] = S[i, j]
                status[0], status[1], status[2] = 1, jj, k
                return
            jit_out[jj] = jit
            nis_out[jj] = nis
            ll_out[jj] = ll
            if nis > gate[s_]:
                acc_out[jj] = False
                continue
            acc_out[jj] = True
            lam = _robust_noise(
                y,
                Szz,
                sR[s_],
                sRinv[s_],
                rob_dof[s_],
                rob_it[s_],
                jit,
                ms,
                Ru,
                S,
                L,
                Sj,
                Sw,
                Lw,
                va,
                vr,
                vc,
                vb,
                Bm,
            )
            if lam < 0.0:
                status[0], status[1], status[2] = 1, jj, k
                return
            _gain(L, Pxz, K, wk, w, n, ms)
            for i in range(n):
                s = 0.0
                for j in range(ms):
                    s += K[i, j] * y[j]
                m[i] += s
            for i in range(n):
                for j in range(ms):
                    s = 0.0
                    for p in range(ms):
                        s += K[i, p] * S[p, j]
                    KS[i, j] = s
            for i in range(n):
                for j in range(n):
                    s = 0.0
                    for p in range(ms):
                        s += KS[i, p] * K[j, p]
                    P[i, j] = P[i, j] - s
            _sym(P, n)
            if not _finite(m, P, n):
                status[0], status[1], status[2] = 2, jj, k
                return
        if na > 0 and hi > lo:
            for a in range(na):
                m[angle[a]] = wrap_angle(m[angle[a]])
        if _needs_repair(P, Lp, n) and _repair_P(P, n):
            rep_out[k] = True
        for i in range(n):
            mean[k, i] = m[i]
            for j in range(n):
                cov[k, i, j] = P[i, j]
        row = ctrl_row[k]
        if row >= 0:
            for i in range(nu):
                u[i] = ctrl_u[row, i]
        t_prev = t[k]
