"""Compiled loop of the error-state EKF backend (private; see :mod:`roboloc.filters.backends.eskf`).

:func:`run_eskf` walks the whole :class:`~roboloc.core.schedule.Schedule` of an
:class:`~roboloc.filters.eskf.ErrorStateEKF` run on
:class:`~roboloc.models.inertial3d.Inertial3D` (``error_state=True``, n = 15 or 9) with
:class:`~roboloc.models.inertial3d.Tdoa3D` sensors (kind :data:`TDOA3D`, computed here) and
any sensor with a compiled form (the ``SENSOR_*`` kinds, through
:func:`roboloc.models._blocks.sensor_h` / ``sensor_H``) in one call. It repeats the reference
equations (module docstring of :mod:`roboloc.models.inertial3d`): the strapdown mean
propagation with the mid-interval attitude, the local-error Jacobian F and process noise Q,
P' = F P F^T + Q, then per measurement the Joseph-form update of the error state, the multiplicative
attitude injection ``R <- R Exp(dtheta)`` and the reset ``P <- G P G^T`` with
``G = blockdiag(I, I - [dtheta / 2]x, I)`` (Sola 2017, eqs. 282-287), with the same SO(3)
branches (small-angle series, the quaternion route of ``Log`` near a half turn).

It runs a block of epochs ``[k_lo, k_hi)`` per call, the filter state carried in the caller's
arrays ``m``, ``P``, ``u`` (6,), ``tp`` (1,) (time of the last epoch done) and ``ustate``
(2,) = (a control is held, its length), so consecutive blocks equal one call bit for bit
(as the kernels of :mod:`roboloc.filters.backends._gaussian_kernels`); each update goes
through the one :func:`~roboloc.filters.backends._gaussian_update.kalman_update` (Joseph form,
noise scaled by ``upd_rscale``; the Student-t weight by variational Bayes for a sensor with a
finite ``rob_dof``).

``status = (code, index, epoch)``: 1 = innovation covariance not positive definite (S in
``fail_S``, index = update), 2 = non-finite update (index = update), 3 = a prediction without a
control (index unused), 4 = a control of the wrong length (index = its length).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from roboloc.filters.backends._gaussian_update import (
    _K,
    _RU,
    NOT_FINITE,
    end_epoch,
    joseph_form,
    linearized_moments,
    scheduled_update,
    stop_at,
    sym,
    update_workspace,
)
from roboloc.models._blocks import sensor_H, sensor_h, so3_log9

__all__: list[str] = []

NO_CONTROL = 3
BAD_CONTROL = 4

#: Sensor kind code of :class:`~roboloc.models.inertial3d.Tdoa3D` (the ``SENSOR_*`` codes of
#: :mod:`roboloc.models._spec` are positive).
TDOA3D = 0

_PI = math.pi


@njit(cache=True, nogil=True, inline="always")
def _skew(v0: float, v1: float, v2: float, K: np.ndarray) -> None:
    K[0, 0] = 0.0
    K[0, 1] = -v2
    K[0, 2] = v1
    K[1, 0] = v2
    K[1, 1] = 0.0
    K[1, 2] = -v0
    K[2, 0] = -v1
    K[2, 1] = v0
    K[2, 2] = 0.0


@njit(cache=True, nogil=True)
def _mm3(A: np.ndarray, B: np.ndarray, out: np.ndarray) -> None:
    """out = A @ B for 3x3 (out must not alias A or B)."""
    for i in range(3):
        for j in range(3):
            s = 0.0
            for p in range(3):
                s += A[i, p] * B[p, j]
            out[i, j] = s


@njit(cache=True, nogil=True)
def _exp(v0: float, v1: float, v2: float, out: np.ndarray) -> None:
    """Exp(phi) (Rodrigues) with the reference's small-angle series below 1e-4 rad."""
    t2 = v0 * v0 + v1 * v1 + v2 * v2
    t = math.sqrt(t2)
    K = np.empty((3, 3))
    K2 = np.empty((3, 3))
    _skew(v0, v1, v2, K)
    _mm3(K, K, K2)
    if t < 1e-4:
        a = 1.0 - t2 / 6.0
        b = 0.5 - t2 / 24.0
    else:
        a = math.sin(t) / t
        b = (1.0 - math.cos(t)) / t2
    for i in range(3):
        for j in range(3):
            out[i, j] = (1.0 if i == j else 0.0) + a * K[i, j] + b * K2[i, j]


@njit(cache=True, nogil=True)
def _jr(v0: float, v1: float, v2: float, out: np.ndarray) -> None:
    """Right Jacobian J_r(phi) of SO(3)."""
    t2 = v0 * v0 + v1 * v1 + v2 * v2
    t = math.sqrt(t2)
    K = np.empty((3, 3))
    K2 = np.empty((3, 3))
    _skew(v0, v1, v2, K)
    _mm3(K, K, K2)
    if t < 1e-4:
        a = 0.5 - t2 / 24.0
        b = 1.0 / 6.0 - t2 / 120.0
    else:
        a = (1.0 - math.cos(t)) / t2
        b = (t - math.sin(t)) / (t2 * t)
    for i in range(3):
        for j in range(3):
            out[i, j] = (1.0 if i == j else 0.0) - a * K[i, j] + b * K2[i, j]


@njit(cache=True, nogil=True)
def _log(R: np.ndarray, out: np.ndarray) -> None:
    """Log(R), ``|phi| <= pi``: :func:`roboloc.models._blocks.so3_log9` (``so3_log``'s
    quaternion route) on the matrix's entries. Scalars only: it runs at every step, for every
    particle of the PF."""
    out[0], out[1], out[2] = so3_log9(
        (R[0, 0], R[0, 1], R[0, 2], R[1, 0], R[1, 1], R[1, 2], R[2, 0], R[2, 1], R[2, 2])
    )


@njit(cache=True, nogil=True)
def _predict(mp, bias, x, u, dt, xn, F, Q):
    """Inertial3D (error_state=True) ``f``, ``F`` and ``Q`` at x over dt (module docstring of
    :mod:`roboloc.models.inertial3d`); ``mp = [sigma_a, sigma_g, sigma_ba, sigma_bg, g]``."""
    n = x.shape[0]
    ba = np.zeros(3)
    bg = np.zeros(3)
    if bias:
        for i in range(3):
            ba[i] = x[9 + i]
            bg[i] = x[12 + i]
    R = np.empty((3, 3))
    _exp(x[6], x[7], x[8], R)
    d0 = (u[3] - bg[0]) * dt
    d1 = (u[4] - bg[1]) * dt
    d2 = (u[5] - bg[2]) * dt
    Eh = np.empty((3, 3))
    _exp(0.5 * d0, 0.5 * d1, 0.5 * d2, Eh)
    Ed = np.empty((3, 3))
    _exp(d0, d1, d2, Ed)
    Rm = np.empty((3, 3))
    _mm3(R, Eh, Rm)
    w = np.empty(3)
    for i in range(3):
        w[i] = u[i] - ba[i]
    a = np.empty(3)
    wm = np.empty(3)
    for i in range(3):
        s = 0.0
        r = 0.0
        for j in range(3):
            s += Rm[i, j] * w[j]
            r += Eh[i, j] * w[j]
        a[i] = s
        wm[i] = r
    a[2] += -mp[4]
    hdt2 = 0.5 * dt * dt
    for i in range(3):
        xn[i] = x[i] + x[3 + i] * dt + hdt2 * a[i]
        xn[3 + i] = x[3 + i] + a[i] * dt
    RE = np.empty((3, 3))
    _mm3(R, Ed, RE)
    phi2 = np.empty(3)
    _log(RE, phi2)
    for i in range(3):
        xn[6 + i] = phi2[i]
    for i in range(9, n):
        xn[i] = x[i]
    # ---- F
    for i in range(n):
        for j in range(n):
            F[i, j] = 1.0 if i == j else 0.0
    for i in range(3):
        F[i, 3 + i] = dt
    K = np.empty((3, 3))
    A = np.empty((3, 3))
    _skew(wm[0], wm[1], wm[2], K)
    _mm3(R, K, A)  # A = -R [wm]x
    for i in range(3):
        for j in range(3):
            F[i, 6 + j] = hdt2 * -A[i, j]
            F[3 + i, 6 + j] = dt * -A[i, j]
            F[6 + i, 6 + j] = Ed[j, i]
    Jd = np.empty((3, 3))
    _jr(d0, d1, d2, Jd)
    if bias:
        Jh = np.empty((3, 3))
        _jr(0.5 * d0, 0.5 * d1, 0.5 * d2, Jh)
        _skew(w[0], w[1], w[2], K)
        RmK = np.empty((3, 3))
        for i in range(3):
            for j in range(3):
                s = 0.0
                for p in range(3):
                    s += (0.5 * dt * Rm[i, p]) * K[p, j]
                RmK[i, j] = s
        Abg = np.empty((3, 3))
        _mm3(RmK, Jh, Abg)
        for i in range(3):
            for j in range(3):
                F[i, 9 + j] = -hdt2 * Rm[i, j]
                F[3 + i, 9 + j] = -dt * Rm[i, j]
                F[i, 12 + j] = hdt2 * Abg[i, j]
                F[3 + i, 12 + j] = dt * Abg[i, j]
                F[6 + i, 12 + j] = -dt * Jd[i, j]
    # ---- Q
    for i in range(n):
        for j in range(n):
            Q[i, j] = 0.0
    sa2 = mp[0] ** 2
    qpp = sa2 * dt**3 / 3.0
    qpv = sa2 * dt**2 / 2.0
    qvv = sa2 * dt
    qg = mp[1] ** 2 * dt
    for i in range(3):
        Q[i, i] = qpp
        Q[i, 3 + i] = qpv
        Q[3 + i, i] = qpv
        Q[3 + i, 3 + i] = qvv
        for j in range(3):
            s = 0.0
            for p in range(3):
                s += Jd[i, p] * Jd[j, p]
            Q[6 + i, 6 + j] = qg * s
    if bias:
        qa = mp[2] ** 2 * dt
        qb = mp[3] ** 2 * dt
        for i in range(3):
            Q[9 + i, 9 + i] = qa
            Q[12 + i, 12 + i] = qb


@njit(cache=True, nogil=True)
def _tdoa(sp, x, zhat_H):
    """Tdoa3D (error_state=True) h(x) and H(x) into zhat_H[0] and zhat_H[1:]:
    ``sp = [anchor_a (3), anchor_b (3), lever_arm (3), noise mean]``."""
    n = x.shape[0]
    R = np.empty((3, 3))
    _exp(x[6], x[7], x[8], R)
    q = np.empty(3)
    for i in range(3):
        s = 0.0
        for j in range(3):
            s += R[i, j] * sp[6 + j]
        q[i] = x[i] + s
    da = np.empty(3)
    db = np.empty(3)
    for i in range(3):
        da[i] = q[i] - sp[i]
        db[i] = q[i] - sp[3 + i]
    na = math.sqrt(da[0] * da[0] + da[1] * da[1] + da[2] * da[2])
    nb = math.sqrt(db[0] * db[0] + db[1] * db[1] + db[2] * db[2])
    zhat_H[0] = (nb - na) + sp[9]
    na_ = max(na, 1e-12)
    nb_ = max(nb, 1e-12)
    g = np.empty(3)
    for i in range(3):
        g[i] = db[i] / nb_ - da[i] / na_
    K = np.empty((3, 3))
    _skew(sp[6], sp[7], sp[8], K)
    dq = np.empty((3, 3))
    _mm3(R, K, dq)  # dq = -R [l]x
    for i in range(n):
        zhat_H[1 + i] = 0.0
    for i in range(3):
        zhat_H[1 + i] = g[i]
        s = 0.0
        for p in range(3):
            s += g[p] * -dq[p, i]
        zhat_H[7 + i] = s


@njit(cache=True, nogil=True)
def _f_pattern(n):
    """Column indices ``fcol[i, :fcnt[i]]`` of the structural non-zeros of row i of the
    error-state F (:func:`_predict`): p <- (p, v, theta, b_a, b_g), v <- (v, theta, b_a, b_g),
    theta <- (theta, b_g), biases <- themselves."""
    fcol = np.zeros((n, n), dtype=np.int64)
    fcnt = np.zeros(n, dtype=np.int64)
    for i in range(n):
        c = 0
        for j in range(n):
            if i < 3:
                use = j == i or j == 3 + i or j >= 6
            elif i < 6:
                use = j == i or j >= 6
            elif i < 9:
                use = (6 <= j < 9) or j >= 12
            else:
                use = j == i
            if use:
                fcol[i, c] = j
                c += 1
        fcnt[i] = c
    return fcol, fcnt


@njit(cache=True, nogil=True)
def _propagate(P, F, Q, fcol, fcnt, k, C):
    """The leading k x k block in place: C = P F^T, P <- F C + Q (symmetrised), over F's
    structural non-zeros ``fcol[i, :fcnt[i]]`` of columns below k (the skipped terms are exact
    zeros, so the sums equal the dense products of the block)."""
    for i in range(k):
        for j in range(k):
            s = 0.0
            for q in range(fcnt[j]):
                p = fcol[j, q]
                if p < k:
                    s += P[i, p] * F[j, p]
            C[i, j] = s
    for i in range(k):
        for j in range(k):
            s = 0.0
            for q in range(fcnt[i]):
                p = fcol[i, q]
                if p < k:
                    s += F[i, p] * C[p, j]
            P[i, j] = s + Q[i, j]
    sym(P, k)


@njit(cache=True, nogil=True)
def _reset(P, G, n, GP):
    """P[:n, :n] <- G P G^T with G the identity but for its attitude block G[6:9, 6:9]."""
    for i in range(3):
        for j in range(n):
            s = 0.0
            for p in range(3):
                s += G[i, p] * P[6 + p, j]
            GP[i, j] = s
    for i in range(3):
        for j in range(n):
            P[6 + i, j] = GP[i, j]
    for i in range(n):
        for j in range(3):
            s = 0.0
            for p in range(3):
                s += P[i, 6 + p] * G[j, p]
            GP[j, i] = s
    for i in range(n):
        for j in range(3):
            P[i, 6 + j] = GP[j, i]
    sym(P, n)


@njit(cache=True, nogil=True)
def run_eskf(
    mp,
    bias,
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
    upd_rscale,
    ctrl_row,
    ctrl_u,
    ctrl_dim,
    k_lo,
    k_hi,
    n0,
    gm_tau,
    gm_sigma,
    analysis,
    m,
    P,
    pf,
    u,
    tp,
    ustate,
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
    """ErrorStateEKF over epochs [k_lo, k_hi); state and outputs in place (module
    docstring). States ``n0`` .. n - 1 are first-order Gauss-Markov biases (time constants
    ``gm_tau``, stationary sds ``gm_sigma``; none when n0 = n); with ``analysis`` they are
    the consider states of the consider covariance analysis, ``pf`` (n0, n0) the covariance
    of the filter without them (carried between blocks like ``P``)."""
    n = m.shape[0]
    have_u = ustate[0] != 0
    u_len = ustate[1]
    F = np.empty((n, n))
    Q = np.empty((n, n))
    C = np.empty((n, n))
    mn = np.empty(n)
    dx = np.empty(n)
    mm = upd_z.shape[1]
    ws = update_workspace(n, mm)
    ws_f = update_workspace(n0, mm)  # the filter without consider states (analysis)
    PHt_f = np.empty((n0, mm))
    Szz_f = np.empty((mm, mm))
    Cf = np.empty((n0, n0))
    Kfull = np.zeros((n, mm))
    A_an = np.empty((n, n))
    AHt_an = np.empty((n, mm))
    KR_an = np.empty((n, mm))
    zH = np.empty(n + 1)
    zhat = np.empty(mm)
    y = np.empty(mm)
    H = np.zeros((mm, n))
    PHt = np.empty((n, mm))
    Szz = np.empty((mm, mm))
    S = np.empty((mm, mm))
    # noise tables: R, R^-1 / dof / iterations of the Student-t update (dof inf = Gaussian),
    # gates; the update is the Gaussian backend's (kalman_update)
    tables = (sR, sRinv, rob_dof, rob_it, gate)
    traces = (innov, S_out, nis_out, ll_out, acc_out, jit_out)
    Lp = np.zeros((n, n))
    prow = np.empty(sp.shape[1])
    G = np.empty((3, 3))
    E = np.empty((3, 3))
    Ed = np.empty((3, 3))
    RE = np.empty((3, 3))
    phi = np.empty(3)
    GP = np.empty((3, n))
    fcol, fcnt = _f_pattern(n)
    t_prev = tp[0]
    for k in range(k_lo, k_hi):
        dt = t[k] - t_prev
        if dt > 0.0:
            if not have_u:
                status[0], status[1], status[2] = NO_CONTROL, 0, k
                return
            if u_len != 6:
                status[0], status[1], status[2] = BAD_CONTROL, u_len, k
                return
            _predict(mp, bias, m, u, dt, mn, F, Q)
            for i in range(n - n0):  # Gauss-Markov biases: phi b, phi, sigma^2 (1 - phi^2)
                tau = gm_tau[i]
                ph = math.exp(-dt / tau)
                mn[n0 + i] = m[n0 + i] * ph
                F[n0 + i, n0 + i] = ph
                Q[n0 + i, n0 + i] = gm_sigma[i] ** 2 * -math.expm1(-2.0 * dt / tau)
            if analysis:  # pf <- F_x pf F_x^T + Q_x (the estimated states' blocks)
                _propagate(pf, F, Q, fcol, fcnt, n0, Cf)
            # cross = P F^T (in C), P' = F cross + Q
            _propagate(P, F, Q, fcol, fcnt, n, C)
            for i in range(n):
                m[i] = mn[i]
                for j in range(n):
                    cross[k, i, j] = C[i, j]
        for i in range(n):
            mean_p[k, i] = m[i]
            for j in range(n):
                cov_p[k, i, j] = P[i, j]
        for jj in range(upd_ptr[k], upd_ptr[k + 1]):
            s_ = upd_sensor[jj]
            ms = sdim[s_]
            if skind[s_] == TDOA3D:
                _tdoa(sp[s_], m, zH)
                zhat[0] = zH[0]
                for i in range(n):
                    H[0, i] = zH[1 + i]
                bi = int(sp[s_, 10])
                if bi >= 0:  # a pair-bias state (BiasedTdoa): h + b, dh/db = 1
                    zhat[0] += m[bi]
                    H[0, bi] = 1.0
            else:
                for i in range(prow.shape[0]):
                    prow[i] = sp[s_, i]
                sensor_h(skind[s_], prow, m, zhat)
                sensor_H(skind[s_], prow, m, H)
            for i in range(ms):
                y[i] = upd_z[jj, i] - zhat[i]
            if analysis:
                # gain, gate and mean of the filter without the consider states (its pf and
                # the columns of H before n0), then the actual error covariance with that gain
                linearized_moments(pf, H, ms, PHt_f, Szz_f)
                ok, acc = scheduled_update(
                    jj, k, s_, ms, m, pf, y, PHt_f, Szz_f, H, tables, upd_rscale[jj], True,
                    False, ws_f, S, dx, traces, status, fail_S,
                )  # fmt: skip
                if not ok:
                    return
                if not acc:
                    continue
                for i in range(n0, n):
                    dx[i] = 0.0
                Kf, Ru = ws_f.nm[_K], ws_f.mmm[_RU]
                for i in range(n0):
                    for j in range(ms):
                        Kfull[i, j] = Kf[i, j]
                # the actual error covariance with that gain (zero on the consider rows)
                linearized_moments(P, H, ms, PHt, Szz)
                joseph_form(P, PHt, H, Kfull, Ru, n, ms, A_an, AHt_an, KR_an)
                sym(P, n)
                for i in range(n):
                    for j in range(n):
                        if not math.isfinite(P[i, j]):
                            stop_at(NOT_FINITE, jj, k, S, ms, status, fail_S)
                            return
            else:
                linearized_moments(P, H, ms, PHt, Szz)
                ok, acc = scheduled_update(
                    jj, k, s_, ms, m, P, y, PHt, Szz, H, tables, upd_rscale[jj], True, False,
                    ws, S, dx, traces, status, fail_S,
                )  # fmt: skip
                if not ok:
                    return
                if not acc:
                    continue
            # injection: additive, attitude R <- R Exp(dtheta)
            _exp(m[6], m[7], m[8], E)
            _exp(dx[6], dx[7], dx[8], Ed)
            _mm3(E, Ed, RE)
            _log(RE, phi)
            for i in range(n):
                m[i] = m[i] + dx[i]
            for i in range(3):
                m[6 + i] = phi[i]
            # reset P <- G P G^T, G = I - [dtheta / 2]x on the attitude block
            _skew(0.5 * dx[6], 0.5 * dx[7], 0.5 * dx[8], G)
            for i in range(3):
                for j in range(3):
                    G[i, j] = (1.0 if i == j else 0.0) - G[i, j]
            _reset(P, G, n, GP)
            if analysis:
                _reset(pf, G, n0, GP)
        end_epoch(k, m, P, Lp, mean, cov, rep_out)
        row = ctrl_row[k]
        if row >= 0:
            have_u = True
            u_len = ctrl_dim[row]
            for i in range(min(u_len, 6)):
                u[i] = ctrl_u[row, i]
        t_prev = t[k]
    tp[0] = t_prev
    ustate[0] = 1 if have_u else 0
    ustate[1] = u_len
