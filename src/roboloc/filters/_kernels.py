"""Private numba kernels behind :mod:`roboloc.filters.fast` (import it, not this module).

Everything here is compiled with ``cache=True`` on first use; the compiled code is stored in
numba's ``__pycache__`` cache and reused by later processes. The kernels take and return plain
float64 arrays, do no input validation (the public wrappers in :mod:`roboloc.filters.fast` do
it) and report numerical failures through an integer status (0 = ok, < 0 = the epoch index,
minus one, where an innovation covariance was not positive definite).

Random numbers for the particle kernels come from xoshiro256++ streams, one per *chunk* of
particles (a fixed partition of the particle index range, independent of the number of
threads), seeded by the public wrapper from a :class:`numpy.random.SeedSequence`. The
generator, the ziggurat normals and the resampler are the compiled backends' one set
(:mod:`roboloc.filters.backends._random`); none is repeated here.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

# the shared building blocks of the compiled backends (one Cholesky, one solve, one RNG)
from roboloc.filters.backends._random import normal as _normal
from roboloc.models._blocks import cho_solve_vec as _cho_solve_vec
from roboloc.models._blocks import chol as _chol_inplace

__all__: list[str] = []

_LOG_2PI = math.log(2.0 * math.pi)
_TWO_PI = 2.0 * math.pi
_RANGE_EPS = 1e-9


# --------------------------------------------------------------------------------------------
# small dense linear algebra (n, m <= ~8) without temporaries
# --------------------------------------------------------------------------------------------


@njit(cache=True, inline="always")
def _predict_lin(F, Q, m, P, tmp_n, tmp_nn, n):
    """m <- F m, P <- sym(F P F^T + Q) (eq. 25, 27 generalised), in place."""
    for i in range(n):
        s = 0.0
        for j in range(n):
            s += F[i, j] * m[j]
        tmp_n[i] = s
    for i in range(n):
        m[i] = tmp_n[i]
    # tmp = P F^T
    for i in range(n):
        for j in range(n):
            s = 0.0
            for p in range(n):
                s += P[i, p] * F[j, p]
            tmp_nn[i, j] = s
    for i in range(n):
        for j in range(n):
            s = Q[i, j]
            for p in range(n):
                s += F[i, p] * tmp_nn[p, j]
            P[i, j] = s
    for i in range(n):
        for j in range(i + 1, n):
            a = 0.5 * (P[i, j] + P[j, i])
            P[i, j] = a
            P[j, i] = a


@njit(cache=True, inline="always")
def _joseph_update(m, P, H, R, y, PHt, S, L, K, IKH, A, wm, wk, n, mm):
    """Kalman update with innovation y (mm,), Joseph form, in place.

    S = H P H^T + R, K = P H^T S^-1, m += K y, P = (I-KH) P (I-KH)^T + K R K^T.
    Returns (nis, loglik, ok).
    """
    for i in range(n):
        for j in range(mm):
            s = 0.0
            for p in range(n):
                s += P[i, p] * H[j, p]
            PHt[i, j] = s
    for i in range(mm):
        for j in range(mm):
            s = R[i, j]
            for p in range(n):
                s += H[i, p] * PHt[p, j]
            S[i, j] = s
    for i in range(mm):
        for j in range(i + 1, mm):
            a = 0.5 * (S[i, j] + S[j, i])
            S[i, j] = a
            S[j, i] = a
    if not _chol_inplace(S, L, mm):
        return math.nan, math.nan, False
    _cho_solve_vec(L, y, wm, mm)
    nis = 0.0
    logdet = 0.0
    for i in range(mm):
        nis += y[i] * wm[i]
        logdet += 2.0 * math.log(L[i, i])
    loglik = -0.5 * (nis + logdet + mm * _LOG_2PI)
    # K rows: K[i, :] = S^-1 PHt[i, :]
    for i in range(n):
        for j in range(mm):
            wk[j] = PHt[i, j]
        _cho_solve_vec(L, wk, wm, mm)
        for j in range(mm):
            K[i, j] = wm[j]
    for i in range(n):
        s = 0.0
        for j in range(mm):
            s += K[i, j] * y[j]
        m[i] += s
    for i in range(n):
        for j in range(n):
            s = 1.0 if i == j else 0.0
            for p in range(mm):
                s -= K[i, p] * H[p, j]
            IKH[i, j] = s
    # A = IKH P
    for i in range(n):
        for j in range(n):
            s = 0.0
            for p in range(n):
                s += IKH[i, p] * P[p, j]
            A[i, j] = s
    # P = A IKH^T + K R K^T  (KR into PHt, reused as scratch (n, mm))
    for i in range(n):
        for j in range(mm):
            s = 0.0
            for p in range(mm):
                s += K[i, p] * R[p, j]
            PHt[i, j] = s
    for i in range(n):
        for j in range(n):
            s = 0.0
            for p in range(n):
                s += A[i, p] * IKH[j, p]
            for p in range(mm):
                s += PHt[i, p] * K[j, p]
            P[i, j] = s
    for i in range(n):
        for j in range(i + 1, n):
            a = 0.5 * (P[i, j] + P[j, i])
            P[i, j] = a
            P[j, i] = a
    return nis, loglik, True


@njit(cache=True, inline="always")
def _short_update(m, P, H, R, y, PHt, S, L, K, wm, wk, n, mm):
    """Kalman update in the short form P <- sym(P - K (P H^T)^T), in place.

    Algebraically equal to the Joseph form for the optimal gain (the difference is round-off,
    far below 1e-9 for well-conditioned S) at about a quarter of the flops; the reference
    filters keep the Joseph form. Returns (nis, loglik, ok).
    """
    for i in range(n):
        for j in range(mm):
            s = 0.0
            for p in range(n):
                s += P[i, p] * H[j, p]
            PHt[i, j] = s
    for i in range(mm):
        for j in range(mm):
            s = R[i, j]
            for p in range(n):
                s += H[i, p] * PHt[p, j]
            S[i, j] = s
    for i in range(mm):
        for j in range(i + 1, mm):
            a = 0.5 * (S[i, j] + S[j, i])
            S[i, j] = a
            S[j, i] = a
    if not _chol_inplace(S, L, mm):
        return math.nan, math.nan, False
    _cho_solve_vec(L, y, wm, mm)
    nis = 0.0
    logdet = 0.0
    for i in range(mm):
        nis += y[i] * wm[i]
        logdet += 2.0 * math.log(L[i, i])
    loglik = -0.5 * (nis + logdet + mm * _LOG_2PI)
    for i in range(n):
        for j in range(mm):
            wk[j] = PHt[i, j]
        _cho_solve_vec(L, wk, wm, mm)
        s = 0.0
        for j in range(mm):
            K[i, j] = wm[j]
            s += wm[j] * y[j]
        m[i] += s
    for i in range(n):
        for j in range(i, n):
            s = P[i, j]
            for p in range(mm):
                s -= K[i, p] * PHt[j, p]
            P[i, j] = s
    for i in range(n):
        for j in range(i + 1, n):
            P[j, i] = P[i, j]
    return nis, loglik, True


# --------------------------------------------------------------------------------------------
# linear Kalman filter
# --------------------------------------------------------------------------------------------


@njit(cache=True)
def _kf_series_impl(
    n, mm, F, Q, H, R, m0, P0, z, mask, predict_first, store_cov, mean_out, cov_out, nis_out
):
    """Filter one series; returns (loglik, status). n, mm: state / measurement dimension."""
    T = z.shape[0]
    m = m0.copy()
    P = P0.copy()
    tmp_n = np.empty(n)
    tmp_nn = np.empty((n, n))
    PHt = np.empty((n, mm))
    S = np.empty((mm, mm))
    L = np.empty((mm, mm))
    K = np.empty((n, mm))
    y = np.empty(mm)
    wm = np.empty(mm)
    wk = np.empty(mm)
    total = 0.0
    for k in range(T):
        if k > 0 or predict_first:
            _predict_lin(F, Q, m, P, tmp_n, tmp_nn, n)
        use = mask[k]
        if use:
            for j in range(mm):
                if not math.isfinite(z[k, j]):
                    use = False
        nis_out[k] = math.nan
        if use:
            for j in range(mm):
                s = z[k, j]
                for p in range(n):
                    s -= H[j, p] * m[p]
                y[j] = s
            nis, ll, ok = _short_update(m, P, H, R, y, PHt, S, L, K, wm, wk, n, mm)
            if not ok:
                return total, -(k + 1)
            nis_out[k] = nis
            total += ll
        for i in range(n):
            mean_out[k, i] = m[i]
        if store_cov:
            for i in range(n):
                for j in range(n):
                    cov_out[k, i, j] = P[i, j]
    return total, 0


@njit(cache=True)
def _kf_series(
    n, mm, F, Q, H, R, m0, P0, z, mask, predict_first, store_cov, mean_out, cov_out, nis_out
):
    """:func:`_kf_series_impl` with the common dimensions as compile-time constants (the small
    loops are then unrolled, about 3x faster); any other (n, mm) runs the generic code."""
    a = (F, Q, H, R, m0, P0, z, mask, predict_first, store_cov, mean_out, cov_out, nis_out)
    if n == 4 and mm == 2:
        return _kf_series_impl(4, 2, *a)
    if n == 4 and mm == 1:
        return _kf_series_impl(4, 1, *a)
    if n == 2 and mm == 1:
        return _kf_series_impl(2, 1, *a)
    if n == 6 and mm == 3:
        return _kf_series_impl(6, 3, *a)
    return _kf_series_impl(n, mm, *a)


@njit(cache=True, parallel=True)
def _kf_batch(
    n, mm, F, Q, H, R, m0, P0, z, predict_first, store_cov, mean_out, cov_out, nis_out, ll_out
):
    """Filter B independent series in parallel; returns the status per series (B,)."""
    B = z.shape[0]
    T = z.shape[1]
    status = np.zeros(B, dtype=np.int64)
    mask = np.ones(T, dtype=np.bool_)
    for b in prange(B):
        cb = cov_out[b] if store_cov else cov_out[0]
        ll, st = _kf_series(
            n,
            mm,
            F,
            Q,
            H,
            R,
            m0[b],
            P0[b],
            z[b],
            mask,
            predict_first,
            store_cov,
            mean_out[b],
            cb,
            nis_out[b],
        )
        ll_out[b] = ll
        status[b] = st
    return status


@njit(cache=True)
def _kf_gains_impl(n, mm, F, Q, H, R, P0, T, predict_first, covs, Ks, Ls, logdet):
    """The data-independent part of a time-invariant KF: P_k, K_k, chol(S_k), log det S_k.

    Runs exactly the covariance arithmetic of :func:`_kf_series_impl` (same helper calls), so a
    mean recursion driven by these gains reproduces it bit for bit. Returns the status.
    """
    m = np.zeros(n)
    P = P0.copy()
    tmp_n = np.empty(n)
    tmp_nn = np.empty((n, n))
    PHt = np.empty((n, mm))
    S = np.empty((mm, mm))
    L = np.empty((mm, mm))
    K = np.empty((n, mm))
    y = np.zeros(mm)
    wm = np.empty(mm)
    wk = np.empty(mm)
    for k in range(T):
        if k > 0 or predict_first:
            _predict_lin(F, Q, m, P, tmp_n, tmp_nn, n)
        for j in range(mm):
            y[j] = 0.0
        _, _, ok = _short_update(m, P, H, R, y, PHt, S, L, K, wm, wk, n, mm)
        if not ok:
            return -(k + 1)
        ld = 0.0
        for i in range(mm):
            ld += 2.0 * math.log(L[i, i])
        logdet[k] = ld
        for i in range(n):
            for j in range(mm):
                Ks[k, i, j] = K[i, j]
            for j in range(n):
                covs[k, i, j] = P[i, j]
        for i in range(mm):
            for j in range(mm):
                Ls[k, i, j] = L[i, j]
    return 0


@njit(cache=True)
def _kf_gains(n, mm, F, Q, H, R, P0, T, predict_first, covs, Ks, Ls, logdet):
    """:func:`_kf_gains_impl` with common (n, mm) as compile-time constants."""
    a = (F, Q, H, R, P0, T, predict_first, covs, Ks, Ls, logdet)
    if n == 4 and mm == 2:
        return _kf_gains_impl(4, 2, *a)
    return _kf_gains_impl(n, mm, *a)


@njit(cache=True, inline="always")
def _kf_means_series(n, mm, F, H, m0, z, Ks, Ls, logdet, predict_first, mean_out, nis_out):
    """Mean recursion of one series with precomputed gains; returns the log likelihood."""
    T = z.shape[0]
    m = m0.copy()
    tmp_n = np.empty(n)
    y = np.empty(mm)
    wm = np.empty(mm)
    total = 0.0
    for k in range(T):
        if k > 0 or predict_first:
            for i in range(n):
                s = 0.0
                for j in range(n):
                    s += F[i, j] * m[j]
                tmp_n[i] = s
            for i in range(n):
                m[i] = tmp_n[i]
        for j in range(mm):
            s = z[k, j]
            for p in range(n):
                s -= H[j, p] * m[p]
            y[j] = s
        _cho_solve_vec(Ls[k], y, wm, mm)
        nis = 0.0
        for i in range(mm):
            nis += y[i] * wm[i]
        total += -0.5 * (nis + logdet[k] + mm * _LOG_2PI)
        nis_out[k] = nis
        for i in range(n):
            s = 0.0
            for j in range(mm):
                s += Ks[k, i, j] * y[j]
            m[i] += s
        for i in range(n):
            mean_out[k, i] = m[i]
    return total


@njit(cache=True, parallel=True)
def _kf_batch_shared_impl(
    n, mm, F, H, m0, z, Ks, Ls, logdet, predict_first, mean_out, nis_out, ll_out
):
    """All series' mean recursions in parallel with the shared gains."""
    B = z.shape[0]
    for b in prange(B):
        ll_out[b] = _kf_means_series(
            n, mm, F, H, m0[b], z[b], Ks, Ls, logdet, predict_first, mean_out[b], nis_out[b]
        )


@njit(cache=True)
def _kf_batch_shared(n, mm, F, H, m0, z, Ks, Ls, logdet, predict_first, mean_out, nis_out, ll_out):
    """:func:`_kf_batch_shared_impl` with common (n, mm) as compile-time constants."""
    a = (F, H, m0, z, Ks, Ls, logdet, predict_first, mean_out, nis_out, ll_out)
    if n == 4 and mm == 2:
        _kf_batch_shared_impl(4, 2, *a)
    else:
        _kf_batch_shared_impl(n, mm, *a)


# --------------------------------------------------------------------------------------------
# EKF / UKF, linear motion + range measurements to anchors
# --------------------------------------------------------------------------------------------


@njit(cache=True, inline="always")
def _range_and_dir(x, anchors, dz, pdim, j, hrow):
    """Geometric range |p - a_j| and its gradient (into hrow[:pdim])."""
    d2 = dz[j] * dz[j]
    for k in range(pdim):
        dv = x[k] - anchors[j, k]
        hrow[k] = dv
        d2 += dv * dv
    d = math.sqrt(d2)
    inv = 1.0 / max(d, _RANGE_EPS)
    for k in range(pdim):
        hrow[k] *= inv
    return d


@njit(cache=True)
def _ekf_ranges_impl(
    n, F, Q, m0, P0, z, anchors, dz, bias, var, pdim, predict_first, mean_out, cov_out, nis_out
):
    """EKF over T epochs of ranges z (T, A) (NaN = missing); returns (loglik, status)."""
    T, nA = z.shape
    m = m0.copy()
    P = P0.copy()
    tmp_n = np.empty(n)
    tmp_nn = np.empty((n, n))
    H = np.zeros((1, n))
    R = np.empty((1, 1))
    PHt = np.empty((n, 1))
    S = np.empty((1, 1))
    L = np.empty((1, 1))
    K = np.empty((n, 1))
    IKH = np.empty((n, n))
    A = np.empty((n, n))
    y = np.empty(1)
    wm = np.empty(1)
    wk = np.empty(1)
    hrow = np.zeros(n)
    total = 0.0
    for k in range(T):
        if k > 0 or predict_first:
            _predict_lin(F, Q, m, P, tmp_n, tmp_nn, n)
        for j in range(nA):
            nis_out[k, j] = math.nan
            if not math.isfinite(z[k, j]):
                continue
            d = _range_and_dir(m, anchors, dz, pdim, j, hrow)
            for p in range(n):
                H[0, p] = hrow[p] if p < pdim else 0.0
            R[0, 0] = var[j]
            y[0] = z[k, j] - (d + bias[j])
            nis, ll, ok = _joseph_update(m, P, H, R, y, PHt, S, L, K, IKH, A, wm, wk, n, 1)
            if not ok:
                return total, -(k + 1)
            nis_out[k, j] = nis
            total += ll
        for i in range(n):
            mean_out[k, i] = m[i]
            for jj in range(n):
                cov_out[k, i, jj] = P[i, jj]
    return total, 0


@njit(cache=True)
def _ekf_ranges(
    n, F, Q, m0, P0, z, anchors, dz, bias, var, pdim, predict_first, mean_out, cov_out, nis_out
):
    """:func:`_ekf_ranges_impl` with n = 4 or 6 as a compile-time constant."""
    a = (F, Q, m0, P0, z, anchors, dz, bias, var, pdim, predict_first, mean_out, cov_out, nis_out)
    if n == 4:
        return _ekf_ranges_impl(4, *a)
    if n == 6:
        return _ekf_ranges_impl(6, *a)
    return _ekf_ranges_impl(n, *a)


@njit(cache=True, inline="always")
def _sigma_points(m, P, c, X, Lw, Aw, n):
    """X (2n+1, n): m, m + L[:, i], m - L[:, i], L = chol(c P)."""
    for i in range(n):
        for j in range(n):
            Aw[i, j] = c * P[i, j]
    if not _chol_inplace(Aw, Lw, n):
        return False
    for j in range(n):
        X[0, j] = m[j]
    for i in range(n):
        for j in range(n):
            X[1 + i, j] = m[j] + Lw[j, i]
            X[1 + n + i, j] = m[j] - Lw[j, i]
    return True


@njit(cache=True)
def _ukf_ranges_impl(
    n,
    F,
    Q,
    m0,
    P0,
    z,
    anchors,
    dz,
    bias,
    var,
    pdim,
    Wm,
    Wc,
    c,
    predict_first,
    mean_out,
    cov_out,
    nis_out,
):
    """UKF (sigma points redrawn before every update) over ranges z (T, A)."""
    T, nA = z.shape
    ns = 2 * n + 1
    m = m0.copy()
    P = P0.copy()
    X = np.empty((ns, n))
    Y = np.empty((ns, n))
    Zs = np.empty(ns)
    Lw = np.empty((n, n))
    Aw = np.empty((n, n))
    Pxz = np.empty(n)
    hrow = np.zeros(n)
    total = 0.0
    for k in range(T):
        if k > 0 or predict_first:
            if not _sigma_points(m, P, c, X, Lw, Aw, n):
                return total, -(k + 1)
            for s in range(ns):
                for i in range(n):
                    acc = 0.0
                    for p in range(n):
                        acc += F[i, p] * X[s, p]
                    Y[s, i] = acc
            for i in range(n):
                acc = 0.0
                for s in range(ns):
                    acc += Wm[s] * Y[s, i]
                m[i] = acc
            for s in range(ns):
                for i in range(n):
                    Y[s, i] -= m[i]
            for i in range(n):
                for j in range(n):
                    acc = 0.0
                    for s in range(ns):
                        acc += Wc[s] * Y[s, i] * Y[s, j]
                    P[i, j] = acc + Q[i, j]
            for i in range(n):
                for j in range(i + 1, n):
                    a = 0.5 * (P[i, j] + P[j, i])
                    P[i, j] = a
                    P[j, i] = a
        for j in range(nA):
            nis_out[k, j] = math.nan
            if not math.isfinite(z[k, j]):
                continue
            if not _sigma_points(m, P, c, X, Lw, Aw, n):
                return total, -(k + 1)
            zhat = 0.0
            for s in range(ns):
                Zs[s] = _range_and_dir(X[s], anchors, dz, pdim, j, hrow) + bias[j]
                zhat += Wm[s] * Zs[s]
            S = var[j]
            for i in range(n):
                Pxz[i] = 0.0
            for s in range(ns):
                dzs = Zs[s] - zhat
                S += Wc[s] * dzs * dzs
                for i in range(n):
                    Pxz[i] += Wc[s] * (X[s, i] - m[i]) * dzs
            if not S > 0.0:
                return total, -(k + 1)
            yv = z[k, j] - zhat
            nis = yv * yv / S
            total += -0.5 * (nis + math.log(S) + _LOG_2PI)
            nis_out[k, j] = nis
            for i in range(n):
                m[i] += Pxz[i] / S * yv
            for i in range(n):
                for jj in range(n):
                    P[i, jj] -= (Pxz[i] / S) * S * (Pxz[jj] / S)
            for i in range(n):
                for jj in range(i + 1, n):
                    a = 0.5 * (P[i, jj] + P[jj, i])
                    P[i, jj] = a
                    P[jj, i] = a
        for i in range(n):
            mean_out[k, i] = m[i]
            for jj in range(n):
                cov_out[k, i, jj] = P[i, jj]
    return total, 0


@njit(cache=True)
def _ukf_ranges(
    n,
    F,
    Q,
    m0,
    P0,
    z,
    anchors,
    dz,
    bias,
    var,
    pdim,
    Wm,
    Wc,
    c,
    predict_first,
    mean_out,
    cov_out,
    nis_out,
):
    """:func:`_ukf_ranges_impl` with n = 4 or 6 as a compile-time constant."""
    a = (
        F,
        Q,
        m0,
        P0,
        z,
        anchors,
        dz,
        bias,
        var,
        pdim,
        Wm,
        Wc,
        c,
        predict_first,
        mean_out,
        cov_out,
        nis_out,
    )
    if n == 4:
        return _ukf_ranges_impl(4, *a)
    if n == 6:
        return _ukf_ranges_impl(6, *a)
    return _ukf_ranges_impl(n, *a)


# --------------------------------------------------------------------------------------------
# bootstrap particle filter: unicycle + UWB ranges
# particles are stored as (x, y, cos yaw, sin yaw): the heading is rotated, never wrapped
# --------------------------------------------------------------------------------------------


@njit(cache=True, inline="always")
def _arc_terms(a):
    """S = sin(a)/a and C = (1 - cos a)/a; series for |a| < 0.5 (error < 1e-17)."""
    if abs(a) < 0.5:
        a2 = a * a
        # Horner in a^2: S = sum (-1)^k a^2k / (2k+1)!, C / a = sum (-1)^k a^2k / (2k+2)!
        S = -1.0 / 1307674368000.0
        S = S * a2 + 1.0 / 6227020800.0
        S = S * a2 - 1.0 / 39916800.0
        S = S * a2 + 1.0 / 362880.0
        S = S * a2 - 1.0 / 5040.0
        S = S * a2 + 1.0 / 120.0
        S = S * a2 - 1.0 / 6.0
        S = S * a2 + 1.0
        C = -1.0 / 20922789888000.0
        C = C * a2 + 1.0 / 87178291200.0
        C = C * a2 - 1.0 / 479001600.0
        C = C * a2 + 1.0 / 3628800.0
        C = C * a2 - 1.0 / 40320.0
        C = C * a2 + 1.0 / 720.0
        C = C * a2 - 1.0 / 24.0
        C = C * a2 + 0.5
        return S, C * a
    return math.sin(a) / a, (1.0 - math.cos(a)) / a


@njit(cache=True, parallel=True)
def pf_init(x, m0, L0, state, bounds, zx, zr):
    """x[i] = (p, cos yaw, sin yaw) with (p, yaw) = m0 + L0 n_i, n_i ~ N(0, I)."""
    C = bounds.shape[0] - 1
    for c in prange(C):
        for i in range(bounds[c], bounds[c + 1]):
            e0 = _normal(state, c, zx, zr)
            e1 = _normal(state, c, zx, zr)
            e2 = _normal(state, c, zx, zr)
            px = m0[0] + L0[0, 0] * e0 + L0[0, 1] * e1 + L0[0, 2] * e2
            py = m0[1] + L0[1, 0] * e0 + L0[1, 1] * e1 + L0[1, 2] * e2
            th = m0[2] + L0[2, 0] * e0 + L0[2, 1] * e1 + L0[2, 2] * e2
            x[i, 0] = px
            x[i, 1] = py
            x[i, 2] = math.cos(th)
            x[i, 3] = math.sin(th)


@njit(cache=True, parallel=True)
def pf_from_yaw(x3, x, bounds):
    """(x, y, yaw) (N, 3) -> (x, y, cos, sin) (N, 4)."""
    C = bounds.shape[0] - 1
    for c in prange(C):
        for i in range(bounds[c], bounds[c + 1]):
            x[i, 0] = x3[i, 0]
            x[i, 1] = x3[i, 1]
            x[i, 2] = math.cos(x3[i, 2])
            x[i, 3] = math.sin(x3[i, 2])


@njit(cache=True, parallel=True)
def pf_to_yaw(x, out, bounds):
    """(x, y, cos, sin) (N, 4) -> (x, y, yaw in [-pi, pi)) (N, 3)."""
    C = bounds.shape[0] - 1
    for c in prange(C):
        for i in range(bounds[c], bounds[c + 1]):
            out[i, 0] = x[i, 0]
            out[i, 1] = x[i, 1]
            th = math.atan2(x[i, 3], x[i, 2])
            out[i, 2] = -math.pi if th >= math.pi else th


@njit(cache=True, parallel=True, fastmath={"contract", "nsz", "arcp"})
def pf_step(
    x,
    lw,
    uniform,
    v,
    w,
    dt,
    sig_v,
    sig_w,
    sig_pos,
    anchors,
    dz,
    bias,
    inv_sig,
    z,
    state,
    bounds,
    zx,
    zr,
    cstat,
):
    """Move particles by the unicycle with control noise and reweight by the ranges.

    Per particle: (v', w') = (v, w) + N(0, diag(sig_v^2, sig_w^2) / dt) held over dt, the
    exact arc, N(0, sig_pos^2 dt) position noise (eq. 50); lw += sum_j -0.5 ((z_j - |p - a_j|
    - b_j) / sigma_j)^2 over the finite z_j (eq. 51; the constant -log(sigma sqrt(2 pi)) is
    added by the caller). ``uniform`` means lw is currently all zeros (just resampled; lw is not
    read). Per chunk c, cstat[c] = (m_c, sum e, sum e^2, sum e x, sum e y, sum e cos, sum e sin)
    with e = exp(lw - m_c) and m_c the chunk maximum (one-pass, rescaled when it grows).
    Compiled with fused multiply-adds and reciprocal multiplication allowed (about 20 %
    faster); the code is still the same for every chunk, so results stay reproducible.
    """
    C = bounds.shape[0] - 1
    nA = z.shape[0]
    sq = 1.0 / math.sqrt(dt) if dt > 0.0 else 0.0
    sv = sig_v * sq
    sw = sig_w * sq
    spd = sig_pos * math.sqrt(dt)
    for c in prange(C):
        mx = -np.inf
        s1 = 0.0
        s2 = 0.0
        sx = 0.0
        sy = 0.0
        sc = 0.0
        ss = 0.0
        for i in range(bounds[c], bounds[c + 1]):
            px = x[i, 0]
            py = x[i, 1]
            ct = x[i, 2]
            st = x[i, 3]
            if dt > 0.0:
                vi = v + sv * _normal(state, c, zx, zr)
                wi = w + sw * _normal(state, c, zx, zr)
                a = wi * dt
                S, Cc = _arc_terms(a)
                vd = vi * dt
                px += vd * (ct * S - st * Cc)
                py += vd * (st * S + ct * Cc)
                if spd > 0.0:
                    px += spd * _normal(state, c, zx, zr)
                    py += spd * _normal(state, c, zx, zr)
                sa = a * S
                ca = 1.0 - a * Cc
                c2 = ct * ca - st * sa
                s2n = st * ca + ct * sa
                g = 1.5 - 0.5 * (c2 * c2 + s2n * s2n)  # one Newton step back to the unit circle
                ct = c2 * g
                st = s2n * g
                x[i, 0] = px
                x[i, 1] = py
                x[i, 2] = ct
                x[i, 3] = st
            acc = 0.0 if uniform else lw[i]
            for j in range(nA):
                zj = z[j]
                if zj == zj:  # not NaN
                    ddx = px - anchors[j, 0]
                    ddy = py - anchors[j, 1]
                    r = zj - math.sqrt(ddx * ddx + ddy * ddy + dz[j] * dz[j]) - bias[j]
                    r *= inv_sig[j]
                    acc -= 0.5 * r * r
            lw[i] = acc
            if acc > mx:
                f = math.exp(mx - acc)
                s1 *= f
                s2 *= f * f
                sx *= f
                sy *= f
                sc *= f
                ss *= f
                mx = acc
            e = math.exp(acc - mx)
            s1 += e
            s2 += e * e
            sx += e * px
            sy += e * py
            sc += e * ct
            ss += e * st
        cstat[c, 0] = mx
        cstat[c, 1] = s1
        cstat[c, 2] = s2
        cstat[c, 3] = sx
        cstat[c, 4] = sy
        cstat[c, 5] = sc
        cstat[c, 6] = ss


# --------------------------------------------------------------------------------------------
# grid filter: fused range likelihood
# --------------------------------------------------------------------------------------------


@njit(cache=True, parallel=True)
def grid_ranges_loglik(lp, ax0, ax1, anchors, dz, z, bias, inv_sig, const, out, rowmax):
    """out[i, j] = lp[i, j] + sum_k log N(z_k; |c_ij - a_k| + b_k, sigma_k^2) on a 2-D grid.

    lp (n0, n1) log cell probabilities, ax0 (n0,), ax1 (n1,) cell-centre coordinates, z (A,)
    finite ranges, const = sum_k -log(sigma_k sqrt(2 pi)). rowmax (n0,) gets the row maxima.
    """
    n0 = ax0.shape[0]
    n1 = ax1.shape[0]
    nA = z.shape[0]
    for i in prange(n0):
        best = -np.inf
        xi = ax0[i]
        for j in range(n1):
            yj = ax1[j]
            acc = lp[i, j] + const
            for k in range(nA):
                dx = xi - anchors[k, 0]
                dy = yj - anchors[k, 1]
                r = (z[k] - math.sqrt(dx * dx + dy * dy + dz[k] * dz[k]) - bias[k]) * inv_sig[k]
                acc -= 0.5 * r * r
            out[i, j] = acc
            if acc > best:
                best = acc
        rowmax[i] = best


@njit(cache=True, parallel=True)
def grid_normalise(out, gmax, rowsum):
    """rowsum[i] = sum_j exp(out[i, j] - gmax)."""
    n0, n1 = out.shape
    for i in prange(n0):
        s = 0.0
        for j in range(n1):
            s += math.exp(out[i, j] - gmax)
        rowsum[i] = s


@njit(cache=True, parallel=True)
def grid_subtract(out, c):
    """out -= c in place."""
    n0, n1 = out.shape
    for i in prange(n0):
        for j in range(n1):
            out[i, j] -= c
