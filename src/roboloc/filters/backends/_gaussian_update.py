"""The one compiled Gaussian measurement update (private; shared by every Gaussian kernel).

:func:`kalman_update` is the measurement-update block of the compiled linear KF, EKF, UKF
(:mod:`roboloc.filters.backends._gaussian_kernels`) and error-state EKF
(:mod:`roboloc.filters.backends._eskf_kernels`): noise scaling, innovation covariance, guarded
Cholesky, NIS / log-likelihood, gate, Student-t (VB) noise weight, gain, mean increment and the
covariance update (Joseph form, or P - K S K^T for the sigma-point form), as the reference
updates ``_linearized_update`` / ``_gain_update`` of :mod:`roboloc.filters.kalman`. It takes
and returns plain arrays, allocates nothing (the scratch space is an :class:`UpdateWorkspace`
made once by :func:`update_workspace`) and can be called from any numba function (LLVM
inlines it there, ``forceinline``), or from Python, on its own: a single-step EKF is
:func:`linearized_predict`, then per measurement ``sensor_h`` / ``sensor_H``
(:mod:`roboloc.models._blocks`), :func:`linearized_moments`, :func:`kalman_update` and
``m += dx``.

Shared by the kernels too: :func:`scheduled_update` (one schedule update through
:func:`kalman_update`, recorded in the per-update trace buffers), :func:`end_epoch`,
:func:`stop_at`, and the compiled forms of :mod:`roboloc.filters.robust` (:func:`sym`,
:func:`guarded_chol`, :func:`student_t_weight`, :func:`repair_covariance`,
:func:`needs_repair`).

numba's on-disk cache keys a kernel on its own source file only: after editing this module,
delete the cache files of the kernels that call it (``__pycache__/_gaussian_kernels.*``,
``__pycache__/_eskf_kernels.*`` and those of any other caller, e.g. the online single-step
kernels), otherwise a cached kernel keeps its old copy of these functions.
"""

from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple

import numpy as np
from numba import njit

from roboloc.models._blocks import (
    LOG_2PI,
    cho_solve_vec,
    chol,
    motion_F,
    motion_f,
    motion_Q,
    wrap_angle,
)

__all__ = [
    "NOT_FINITE",
    "S_NOT_PD",
    "UpdateWorkspace",
    "end_epoch",
    "finite_vec",
    "guarded_chol",
    "jump_update",
    "jumped_moments",
    "kalman_update",
    "linearized_moments",
    "linearized_predict",
    "log_ndtr",
    "mode_update",
    "needs_repair",
    "nlos_moments",
    "predictive_loglik",
    "record_update",
    "repair_covariance",
    "scheduled_update",
    "stop_at",
    "student_t_weight",
    "sym",
    "truncated_normal_moments",
    "update_workspace",
]

#: ``@_nonrt``: compiled without numba's reference counting (these functions allocate nothing).
_nonrt: Any = functools.partial(njit, cache=True, _nrt=False)
#: ``@_inline_nonrt``: the same, inlined by LLVM into the calling numba function
#: (``forceinline``: no call with a long argument list per update; numba's IR inlining,
#: ``inline="always"``, would instead compile the body with the caller's reference counting,
#: measured 1.6x slower per epoch).
_inline_nonrt: Any = functools.partial(njit, cache=True, forceinline=True, _nrt=False)

#: :func:`kalman_update` status codes (0 = done: accepted or gated).
S_NOT_PD = 1
NOT_FINITE = 2
JITTER_STEPS = 7  # roboloc.filters.robust.JITTER_STEPS
REPAIR_REL = 1e-9  # roboloc.filters.robust._REPAIR_REL
FLOOR_REL = 1e-12  # roboloc.filters.robust._FLOOR_REL


class UpdateWorkspace(NamedTuple):
    """Scratch arrays of :func:`kalman_update` for states of dimension ``n`` and measurements
    of dimension at most ``mm`` (made by :func:`update_workspace`; contents are scratch).

    Four stacks rather than one array per quantity: a compiled call passes every array as
    several machine words, so a short argument list keeps the per-update call cheap.
    """

    nm: np.ndarray  # (3, n, mm): gain K, A H^T (or K S), K Ru
    nn: np.ndarray  # (n, n): A = (I - K H) P
    mmm: np.ndarray  # (9, mm, mm): R rscale, R^-1 / rscale, Ru, Su, L, jittered S, Student-t
    #                  sweep S and its factor, S^-1 Szz
    vm: np.ndarray  # (6, mm): solves and Student-t sweep vectors


# slots of UpdateWorkspace.nm / .mmm / .vm
_K, _AHT, _KR = 0, 1, 2
_RR, _RINV, _RU, _SU, _L, _SJ, _SW, _LW, _B = 0, 1, 2, 3, 4, 5, 6, 7, 8
_W, _WK, _VA, _VR, _VC, _VB = 0, 1, 2, 3, 4, 5


@njit(cache=True)
def update_workspace(n: int, mm: int) -> UpdateWorkspace:
    """A fresh :class:`UpdateWorkspace` for state dimension ``n`` and measurement dimension
    ``mm`` (at least 1)."""
    mm = max(mm, 1)
    return UpdateWorkspace(
        np.zeros((3, n, mm)), np.zeros((n, n)), np.zeros((9, mm, mm)), np.zeros((6, mm))
    )


@_nonrt
def sym(A: np.ndarray, k: int) -> None:
    """A[:k, :k] <- (A + A^T) / 2 in place."""
    for i in range(k):
        for j in range(i + 1, k):
            a = 0.5 * (A[i, j] + A[j, i])
            A[i, j] = a
            A[j, i] = a


@_nonrt
def guarded_chol(S: np.ndarray, L: np.ndarray, A: np.ndarray, ms: int) -> float:
    """Lower Cholesky factor of S[:ms, :ms] into L, else of S + d I for
    d = 1e-12 * mean(diag S) * 10^i, i = 0 .. 6 (as
    :func:`roboloc.filters.robust.guarded_cholesky`; A is scratch). Returns the d used (0.0
    for S itself), or -1.0 when S is not finite or every try failed."""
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
def student_t_weight(
    y: np.ndarray,
    Szz: np.ndarray,
    R: np.ndarray,
    Rinv: np.ndarray,
    dof: float,
    iters: int,
    ms: int,
    ws: UpdateWorkspace,
) -> float:
    """The variational-Bayes Student-t precision scale lambda (as
    :func:`roboloc.filters.robust.student_t_weight`, Agamennoni et al. 2012): ``iters``
    fixed-point sweeps of lambda = (nu + m) / (nu + tr(R^-1 D)) with
    D = Re S^-1 y y^T S^-1 Re + Szz - Szz S^-1 Szz, Re = R / lambda, S = Szz + Re; starts at
    1 and stops early (returning the last lambda) when S has no Cholesky factor."""
    M, V = ws.mmm, ws.vm
    Sw, Lw, B = M[_SW], M[_LW], M[_B]
    a, r, col, bcol = V[_VA], V[_VR], V[_VC], V[_VB]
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
def linearized_moments(
    P: np.ndarray, H: np.ndarray, ms: int, Pxz: np.ndarray, Szz: np.ndarray
) -> None:
    """Pxz = P H^T (n, ms) and Szz = H P H^T (ms, ms) of a linearised sensor with Jacobian
    ``H[:ms]`` (eq. 23 generalised); n = P.shape[0]."""
    n = P.shape[0]
    for i in range(n):
        for j in range(ms):
            s = 0.0
            for p in range(n):
                s += P[i, p] * H[j, p]
            Pxz[i, j] = s
    for i in range(ms):
        for j in range(ms):
            s = 0.0
            for p in range(n):
                s += H[i, p] * Pxz[p, j]
            Szz[i, j] = s


@_nonrt
def linearized_predict(
    is_kf: bool,
    mkind: int,
    mp: np.ndarray,
    angle: np.ndarray,
    m: np.ndarray,
    P: np.ndarray,
    u: np.ndarray,
    dt: float,
    F: np.ndarray,
    Q: np.ndarray,
    C: np.ndarray,
    mn: np.ndarray,
    bu: np.ndarray,
) -> None:
    """KF / EKF prediction over ``dt`` in place (eq. 25 / 27 generalised).

    ``F``, ``Q`` = the motion kind's Jacobian and process noise at the old ``m``
    (:mod:`roboloc.models._blocks`); the mean ``m <- F m + f(0, u, dt)`` (``is_kf``) or
    ``f(m, u, dt)`` with the ``angle`` entries wrapped (EKF); ``C = P F^T`` (the RTS cross
    covariance, left in ``C``) and ``P <- sym(F C + Q)``. ``mn``, ``bu`` (n,) are scratch.
    """
    n = m.shape[0]
    motion_F(mkind, mp, m, u, dt, F)
    motion_Q(mkind, mp, m, u, dt, Q)
    if is_kf:
        for i in range(n):
            mn[i] = 0.0
        motion_f(mkind, mp, mn, u, dt, bu)
        for i in range(n):
            s = 0.0
            for j in range(n):
                s += F[i, j] * m[j]
            mn[i] = s + bu[i]
    else:
        motion_f(mkind, mp, m, u, dt, mn)
        for a in range(angle.shape[0]):
            mn[angle[a]] = wrap_angle(mn[angle[a]])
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
    sym(P, n)
    for i in range(n):
        m[i] = mn[i]


@_inline_nonrt
def joseph_form(
    P: np.ndarray,
    Pxz: np.ndarray,
    H: np.ndarray,
    K: np.ndarray,
    Ru: np.ndarray,
    n: int,
    ms: int,
    A: np.ndarray,
    AHt: np.ndarray,
    KR: np.ndarray,
) -> None:
    """P <- (I - K H) P (I - K H)^T + K Ru K^T in place, for any gain ``K`` (n, ms), in
    O(n^2 ms): with P symmetric and ``Pxz = P H^T``, A = (I - K H) P = P - K Pxz^T and
    (I - K H) P (I - K H)^T = A - (A H^T) K^T. ``A`` (n, n), ``AHt``, ``KR`` (n, ms) are
    scratch; P is not symmetrised."""
    for i in range(n):
        for j in range(n):
            s = P[i, j]
            for p in range(ms):
                s -= K[i, p] * Pxz[j, p]
            A[i, j] = s
    for i in range(n):
        for j in range(ms):
            s = 0.0
            for p in range(n):
                s += A[i, p] * H[j, p]
            AHt[i, j] = s
            r = 0.0
            for p in range(ms):
                r += K[i, p] * Ru[p, j]
            KR[i, j] = r
    for i in range(n):
        for j in range(n):
            s = A[i, j]
            for p in range(ms):
                s += (KR[i, p] - AHt[i, p]) * K[j, p]
            P[i, j] = s


@_inline_nonrt
def kalman_update(
    P: np.ndarray,
    y: np.ndarray,
    Pxz: np.ndarray,
    Szz: np.ndarray,
    H: np.ndarray,
    R: np.ndarray,
    Rinv: np.ndarray,
    rscale: float,
    dof: float,
    iters: int,
    gate: float,
    joseph: bool,
    ms: int,
    ws: UpdateWorkspace,
    S: np.ndarray,
    dx: np.ndarray,
) -> tuple[int, bool, float, float, float]:
    """One Gaussian measurement update of the covariance ``P`` from an innovation ``y``.

    Signature (float64 C-contiguous arrays; n = ``P.shape[0]``, only the leading ``ms``
    rows / columns of the measurement-sized arrays are read or written)::

        kalman_update(P (n, n), y (ms,), Pxz (n, ms), Szz (ms, ms), H (ms, n), R (ms, ms),
                      Rinv (ms, ms), rscale, dof, iters, gate, joseph, ms, ws, S (ms, ms),
                      dx (n,)) -> (code, accepted, nis, loglik, jitter)

    Inputs: the innovation ``y = z - zhat``, the cross covariance ``Pxz`` (P H^T for a
    linearised sensor) and the predicted-measurement covariance ``Szz`` (H P H^T; symmetrised
    in place), the sensor's nominal noise ``R`` and, for the Student-t update, its inverse
    ``Rinv``; ``rscale`` > 0 multiplies the noise of this measurement (per-measurement sigma:
    the row's R is ``R * rscale``, its inverse ``Rinv / rscale``; 1.0 changes nothing, bit for
    bit); ``dof``, ``iters`` the Student-t (VB) robust update (off when ``iters`` is 0 or
    ``dof`` is infinite); ``gate`` the NIS threshold (``inf``: no gate); ``joseph`` selects the
    covariance form (``H`` is read only when True); ``ws`` from :func:`update_workspace`.

    Semantics (eq. 18, 23, 24 generalised; :mod:`roboloc.filters.kalman`): ``S = sym(Szz +
    R rscale)`` is written to ``S``; its guarded Cholesky factor (:func:`guarded_chol`, jitter
    d) gives ``nis = y^T (S + d I)^-1 y`` and ``loglik = log N(y; 0, S + d I)``. When
    ``nis > gate`` the update is rejected: ``P`` unchanged, ``dx = 0``, ``accepted`` False.
    Otherwise ``Ru = R rscale / lambda + d I`` (lambda the Student-t weight, else 1) and
    ``Su = sym(Szz + Ru)`` (S itself when Ru is the nominal R), ``K = Pxz Su^-1``,
    ``dx = K y`` and, with ``joseph``, ``P <- (I - K H) P (I - K H)^T + K Ru K^T`` (computed in
    O(n^2 ms) as ``A - (A H^T) K^T + K Ru K^T`` with ``A = P - K Pxz^T``), else
    ``P <- P - K Su K^T``; then ``P`` is symmetrised. The caller applies ``dx`` (``m += dx``,
    or the error-state injection).

    Returns ``(code, accepted, nis, loglik, jitter)``: code 0 = done (accepted or gated),
    :data:`S_NOT_PD` = S (or Su) has no Cholesky factor even with jitter (``S`` then holds the
    matrix that failed; ``P`` unchanged), :data:`NOT_FINITE` = ``dx`` or the new ``P`` is not
    finite (``P`` then holds that non-finite update).
    """
    n = P.shape[0]
    M, V = ws.mmm, ws.vm
    Rr = M[_RR]
    for i in range(ms):
        for j in range(ms):
            Rr[i, j] = R[i, j] * rscale
            S[i, j] = Szz[i, j] + Rr[i, j]
    sym(S, ms)
    L, w = M[_L], V[_W]
    jit = guarded_chol(S, L, M[_SJ], ms)
    if jit < 0.0:
        return S_NOT_PD, False, math.nan, math.nan, jit
    cho_solve_vec(L, y, w, ms)
    nis = 0.0
    logdet = 0.0
    for i in range(ms):
        nis += y[i] * w[i]
        logdet += math.log(L[i, i])
    loglik = -0.5 * (nis + 2.0 * logdet + ms * LOG_2PI)
    if nis > gate:
        for i in range(n):
            dx[i] = 0.0
        return 0, False, nis, loglik, jit
    # the noise this update uses: Ru = R / lambda + jitter I, and Su = Szz + Ru
    sym(Szz, ms)
    lam = 1.0
    if iters > 0 and math.isfinite(dof):
        Ri = M[_RINV]
        for i in range(ms):
            for j in range(ms):
                Ri[i, j] = Rinv[i, j] / rscale
        lam = student_t_weight(y, Szz, Rr, Ri, dof, iters, ms, ws)
    Ru, Su = M[_RU], M[_SU]
    for i in range(ms):
        for j in range(ms):
            Ru[i, j] = Rr[i, j] if lam == 1.0 else Rr[i, j] / lam
        if jit > 0.0:
            Ru[i, i] += jit
    if lam != 1.0 or jit > 0.0:
        for i in range(ms):
            for j in range(ms):
                Su[i, j] = Szz[i, j] + Ru[i, j]
        sym(Su, ms)
        if guarded_chol(Su, L, M[_SJ], ms) < 0.0:
            for i in range(ms):
                for j in range(ms):
                    S[i, j] = Su[i, j]
            return S_NOT_PD, True, nis, loglik, jit
    else:
        for i in range(ms):
            for j in range(ms):
                Su[i, j] = S[i, j]
    # K = Pxz Su^-1 row by row, dx = K y
    K, wk = ws.nm[_K], V[_WK]
    for i in range(n):
        for j in range(ms):
            wk[j] = Pxz[i, j]
        cho_solve_vec(L, wk, w, ms)
        for j in range(ms):
            K[i, j] = w[j]
    ok = True
    for i in range(n):
        s = 0.0
        for j in range(ms):
            s += K[i, j] * y[j]
        dx[i] = s
        if not math.isfinite(s):
            ok = False
    A, AHt = ws.nn, ws.nm[_AHT]
    if joseph:
        joseph_form(P, Pxz, H, K, Ru, n, ms, A, AHt, ws.nm[_KR])
    else:
        for i in range(n):  # K Su into AHt
            for j in range(ms):
                s = 0.0
                for p in range(ms):
                    s += K[i, p] * Su[p, j]
                AHt[i, j] = s
        for i in range(n):
            for j in range(n):
                s = 0.0
                for p in range(ms):
                    s += AHt[i, p] * K[j, p]
                P[i, j] = P[i, j] - s
    sym(P, n)
    for i in range(n):
        for j in range(n):
            if not math.isfinite(P[i, j]):
                ok = False
    if not ok:
        return NOT_FINITE, True, nis, loglik, jit
    return 0, True, nis, loglik, jit


@njit(cache=True)
def repair_covariance(P: np.ndarray, n: int) -> bool:
    """Raise the eigenvalues of an indefinite (finite) P to a floor in place (as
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
def needs_repair(P: np.ndarray, Lp: np.ndarray, n: int) -> bool:
    """True when P has no Cholesky factor (then :func:`repair_covariance` decides; Lp is
    scratch (n, n))."""
    return not chol(P, Lp, n)


# --------------------------------------------------------------------------------------------
# kernel glue shared by the Gaussian kernels (per-update records, per-epoch end, stops)
# --------------------------------------------------------------------------------------------


@_nonrt
def finite_vec(x: np.ndarray, n: int) -> bool:
    """True when x[:n] is finite."""
    for i in range(n):  # noqa: SIM110 - no generators in numba's nopython mode
        if not math.isfinite(x[i]):
            return False
    return True


@_nonrt
def stop_at(
    code: int,
    jj: int,
    k: int,
    S: np.ndarray,
    ms: int,
    status: np.ndarray,
    fail_S: np.ndarray,
) -> None:
    """Record a failed update ``jj`` at epoch ``k``: ``status = (code, jj, k)`` and, for
    :data:`S_NOT_PD`, the matrix that failed in ``fail_S``."""
    if code == S_NOT_PD:
        for i in range(ms):
            for j in range(ms):
                fail_S[i, j] = S[i, j]
    status[0], status[1], status[2] = code, jj, k


@_nonrt
def record_update(
    jj: int,
    y: np.ndarray,
    S: np.ndarray,
    ms: int,
    nis: float,
    ll: float,
    acc: bool,
    jit: float,
    innov: np.ndarray,
    S_out: np.ndarray,
    nis_out: np.ndarray,
    ll_out: np.ndarray,
    acc_out: np.ndarray,
    jit_out: np.ndarray,
) -> None:
    """Write update ``jj``'s innovation, S, NIS, log-likelihood, acceptance and jitter to the
    schedule-indexed trace buffers."""
    for i in range(ms):
        innov[jj, i] = y[i]
        for j in range(ms):
            S_out[jj, i, j] = S[i, j]
    nis_out[jj] = nis
    ll_out[jj] = ll
    acc_out[jj] = acc
    jit_out[jj] = jit


@njit(cache=True)
def end_epoch(
    k: int,
    m: np.ndarray,
    P: np.ndarray,
    Lp: np.ndarray,
    mean: np.ndarray,
    cov: np.ndarray,
    rep_out: np.ndarray,
) -> None:
    """Close epoch ``k``: repair an indefinite P (``rep_out[k]`` set when repaired; Lp scratch
    (n, n)) and store the filtered moments in ``mean[k]``, ``cov[k]``."""
    n = m.shape[0]
    if needs_repair(P, Lp, n) and repair_covariance(P, n):
        rep_out[k] = True
    for i in range(n):
        mean[k, i] = m[i]
        for j in range(n):
            cov[k, i, j] = P[i, j]


@_inline_nonrt
def scheduled_update(
    jj: int,
    k: int,
    s_: int,
    ms: int,
    m: np.ndarray,
    P: np.ndarray,
    y: np.ndarray,
    Pxz: np.ndarray,
    Szz: np.ndarray,
    H: np.ndarray,
    tables: tuple[Any, ...],
    rscale: float,
    joseph: bool,
    additive: bool,
    ws: UpdateWorkspace,
    S: np.ndarray,
    dx: np.ndarray,
    traces: tuple[Any, ...],
    status: np.ndarray,
    fail_S: np.ndarray,
) -> tuple[bool, bool]:
    """Update ``jj`` of a schedule (sensor ``s_``, dimension ``ms``, epoch ``k``) through
    :func:`kalman_update`, recorded in the trace buffers.

    ``tables = (R (S, mm, mm), Rinv (S, mm, mm), dof (S,), iters (S,), gate (S,))`` are the
    per-sensor noise, Student-t and gate tables; ``traces = (innovation (U, mm), S (U, mm,
    mm), nis (U,), loglik (U,), accepted (U,), jitter (U,))`` the per-update outputs. With
    ``additive`` an accepted update is applied as ``m += dx`` and a non-finite ``m`` is a
    :data:`NOT_FINITE` failure; otherwise the caller applies ``dx``. Returns ``(ok, accepted)``;
    ``ok`` False: ``status`` / ``fail_S`` are set (:func:`stop_at`) and the run must stop.
    """
    sR, sRinv, dof, iters, gate = tables
    code, acc, nis, ll, jit = kalman_update(
        P, y, Pxz, Szz, H, sR[s_], sRinv[s_], rscale, dof[s_], iters[s_], gate[s_], joseph, ms,
        ws, S, dx,
    )  # fmt: skip
    if code != 0:
        stop_at(code, jj, k, S, ms, status, fail_S)
        return False, acc
    innov, S_out, nis_out, ll_out, acc_out, jit_out = traces
    record_update(jj, y, S, ms, nis, ll, acc, jit, innov, S_out, nis_out, ll_out, acc_out, jit_out)
    if acc and additive:
        n = m.shape[0]
        for i in range(n):
            m[i] += dx[i]
        if not finite_vec(m, n):
            stop_at(NOT_FINITE, jj, k, S, ms, status, fail_S)
            return False, acc
    return True, acc


@_nonrt
def predictive_loglik(nis: float, ll: float, ms: int, dof: float) -> float:
    """The log predictive density of an innovation, from its NIS and Gaussian ``ll = log
    N(y; 0, S)``: ``ll`` itself when ``dof`` is infinite, else the Student t of scale ``S``
    and ``dof`` degrees of freedom, log t(y; 0, S, nu) (the likelihood the robust update
    approximates)."""
    if not math.isfinite(dof):
        return ll
    logdet = -2.0 * ll - nis - ms * LOG_2PI
    return (
        math.lgamma(0.5 * (dof + ms))
        - math.lgamma(0.5 * dof)
        - 0.5 * ms * math.log(dof * math.pi)
        - 0.5 * logdet
        - 0.5 * (dof + ms) * math.log1p(nis / dof)
    )


@_nonrt
def jumped_moments(
    P: np.ndarray,
    Pxz: np.ndarray,
    Szz: np.ndarray,
    b: int,
    var: float,
    cb: np.ndarray,
    ms: int,
    P1: np.ndarray,
    Pxz1: np.ndarray,
    Szz1: np.ndarray,
) -> None:
    """The moments of a measurement's "the bias also jumped" hypothesis, into the scratch
    ``P1``, ``Pxz1``, ``Szz1``: P + var e_b e_b^T, Pxz + var e_b cb^T, Szz + var cb cb^T
    (``cb`` (ms,): the measurement's coefficients of bias state ``b``)."""
    n = P.shape[0]
    for i in range(n):
        for j in range(n):
            P1[i, j] = P[i, j]
        for j in range(ms):
            Pxz1[i, j] = Pxz[i, j]
    for j in range(ms):
        Pxz1[b, j] += var * cb[j]
        for i in range(ms):
            Szz1[i, j] = Szz[i, j] + var * cb[i] * cb[j]
    P1[b, b] += var


@_nonrt
def jump_update(
    jj: int,
    k: int,
    s_: int,
    ms: int,
    m: np.ndarray,
    P: np.ndarray,
    y: np.ndarray,
    Pxz: np.ndarray,
    Szz: np.ndarray,
    H: np.ndarray,
    tables: tuple[Any, ...],
    rscale: float,
    joseph: bool,
    ws: UpdateWorkspace,
    S: np.ndarray,
    dx: np.ndarray,
    traces: tuple[Any, ...],
    status: np.ndarray,
    fail_S: np.ndarray,
    b: int,
    prob: float,
    var: float,
    cb: np.ndarray,
    P1: np.ndarray,
    Pxz1: np.ndarray,
    Szz1: np.ndarray,
    S1: np.ndarray,
    dx1: np.ndarray,
) -> tuple[bool, bool, float]:
    """:func:`scheduled_update` of a measurement whose additive bias is state ``b``, under a
    two-hypothesis bias-jump model (:class:`~roboloc.filters.robust.BiasJump`; a GPB1
    step, Bar-Shalom, Li and Kirubarajan 2001, sec. 11.6): with probability ``1 - prob`` the
    bias only walked since its last measurement (the predicted ``P``), with probability
    ``prob`` it also jumped by N(0, ``var``) (``P + var e_b e_b^T``). Both are updated
    (``cb`` (ms,): the measurement's coefficients of the bias, the column ``H[:, b]``; the
    jump's moments are ``Pxz + var e_b cb^T`` and ``Szz + var cb cb^T``), weighted by their
    predictive likelihoods (:func:`predictive_loglik`) and merged into one Gaussian by moment
    matching. The gate, the recorded innovation, S, NIS and log-likelihood are those of the
    no-jump hypothesis, so a gated measurement is rejected as by :func:`scheduled_update`.
    Scratch: ``P1`` (n, n), ``Pxz1`` (n, mm), ``Szz1``, ``S1`` (mm, mm), ``dx1`` (n,).
    Returns ``(ok, accepted, w)``, ``w`` the jump's posterior probability (0 when gated)."""
    n = m.shape[0]
    sR, sRinv, dof, iters, gate = tables
    jumped_moments(P, Pxz, Szz, b, var, cb, ms, P1, Pxz1, Szz1)
    code, acc, nis, ll, jit = kalman_update(
        P, y, Pxz, Szz, H, sR[s_], sRinv[s_], rscale, dof[s_], iters[s_], gate[s_], joseph, ms,
        ws, S, dx,
    )  # fmt: skip
    if code != 0:
        stop_at(code, jj, k, S, ms, status, fail_S)
        return False, acc, 0.0
    innov, S_out, nis_out, ll_out, acc_out, jit_out = traces
    record_update(jj, y, S, ms, nis, ll, acc, jit, innov, S_out, nis_out, ll_out, acc_out, jit_out)
    if not acc:
        return True, False, 0.0
    code1, acc1, nis1, ll1, _ = kalman_update(
        P1, y, Pxz1, Szz1, H, sR[s_], sRinv[s_], rscale, dof[s_], iters[s_], math.inf, joseph,
        ms, ws, S1, dx1,
    )  # fmt: skip
    w1 = 0.0
    if code1 == 0 and acc1:
        nu = dof[s_] if iters[s_] > 0 else math.inf
        l0 = math.log1p(-prob) + predictive_loglik(nis, ll, ms, nu)
        l1 = math.log(prob) + predictive_loglik(nis1, ll1, ms, nu)
        if math.isfinite(l0) and math.isfinite(l1):
            w1 = 1.0 / (1.0 + math.exp(l0 - l1)) if l0 - l1 < 700.0 else 0.0
    if w1 > 0.0:
        w0 = 1.0 - w1
        for i in range(n):
            dx1[i] = dx[i] - dx1[i]  # d = dx0 - dx1, and dx <- w0 dx0 + w1 dx1 = dx0 - w1 d
        for i in range(n):
            for j in range(n):
                P[i, j] = w0 * P[i, j] + w1 * P1[i, j] + w0 * w1 * dx1[i] * dx1[j]
        for i in range(n):
            dx[i] -= w1 * dx1[i]
        sym(P, n)
    for i in range(n):
        m[i] += dx[i]
    if not finite_vec(m, n):
        stop_at(NOT_FINITE, jj, k, S, ms, status, fail_S)
        return False, True, w1
    return True, True, w1


_SQRT2 = math.sqrt(2.0)


@_nonrt
def log_ndtr(x: float) -> float:
    """log Phi(x), the standard normal's log CDF, accurate in the lower tail (erfc down to
    x = -20, below it the asymptotic series -x^2/2 - log(-x sqrt(2 pi)) + log(1 - 1/x^2 +
    3/x^4 - 15/x^6))."""
    if x > -20.0:
        return math.log(0.5 * math.erfc(-x / _SQRT2))
    x2 = x * x
    return (
        -0.5 * x2
        - math.log(-x)
        - 0.5 * LOG_2PI
        + math.log1p(-1.0 / x2 + 3.0 / (x2 * x2) - 15.0 / (x2 * x2 * x2))
    )


@_nonrt
def _inv_mills(a: float) -> float:
    """phi(a) / (1 - Phi(a)), the mean of a standard normal truncated below at ``a`` (the
    series a + 1/a - 2/a^3 + 10/a^5 - 74/a^7 + 706/a^9 above a = 20, where the tail underflows)."""
    if a < 20.0:
        return math.exp(-0.5 * a * a - 0.5 * LOG_2PI) / (0.5 * math.erfc(a / _SQRT2))
    b = 1.0 / (a * a)
    return a + (1.0 - b * (2.0 - b * (10.0 - b * (74.0 - b * 706.0)))) / a


#: Variational sweeps of :func:`nlos_moments`, from E[u] = scale. A fixed number, not the
#: fixed point: each sweep contracts by at most szz / (szz + r2), so where the state is much
#: less certain than the range E[u] stays nearer its prior mean. Measured on the examples
#: (docs/robust.md "LOS / NLOS mode per link"): 10 sweeps give two_floor 1.56x the bound, the
#: fixed point 1.75x and the exact moments of p(u | y) 1.73x; corridor 1.88x / 2.08x (exact).
NLOS_VB_ITERS = 10


@_nonrt
def nlos_moments(y: float, szz: float, r2: float, scale: float) -> tuple[float, float, float]:
    """The NLOS mode of a scalar measurement, z = h(x) + u + v with u ~ Exp(mean ``scale``)
    >= 0 and v ~ N(0, ``r2``), for an innovation ``y`` whose predicted-measurement variance
    is ``szz``.

    Returns ``(Eu, Vu, loglik)``: ``loglik`` = log p(y), the exponentially modified Gaussian
    density log(l) + l^2 S / 2 - l y + log Phi((y - l S) / sqrt(S)) with l = 1 / scale and
    S = szz + r2; ``Eu``, ``Vu`` the mean and variance of q(u), the normal N(r - r2 / scale,
    r2) truncated at 0 about the residual r = y - szz / S (y - Eu) of the state's update
    (the variational-Bayes fixed point over (x, u) of the skew-noise filter of Nurminen,
    Ardeshiri, Piche and Gustafsson, IEEE SPL 22(11), 2015: :data:`NLOS_VB_ITERS` sweeps from
    Eu = scale)."""
    s = szz + r2
    lam = 1.0 / scale
    ll = math.log(lam) + 0.5 * lam * lam * s - lam * y + log_ndtr((y - lam * s) / math.sqrt(s))
    sd = math.sqrt(r2)
    g = szz / s
    eu = scale
    vu = 0.0
    for _ in range(NLOS_VB_ITERS):
        eu, vu = truncated_normal_moments(y - g * (y - eu) - r2 * lam, sd)
    return eu, vu, ll


@_nonrt
def truncated_normal_moments(mu: float, sd: float) -> tuple[float, float]:
    """Mean and variance of N(mu, sd^2) truncated to [0, inf) (the variance floored at
    1e-12 sd^2)."""
    a = -mu / sd
    hz = _inv_mills(a)
    return mu + sd * hz, sd * sd * max(1.0 + a * hz - hz * hz, 1e-12)


@_nonrt
def _nlos_gain_update(
    P: np.ndarray, Pxz: np.ndarray, szz: float, y: float, eu: float, se: float, dx: np.ndarray
) -> None:
    """The NLOS mode's Kalman step of a scalar measurement in gain form, in place: K = Pxz /
    se, ``dx = K (y - eu)``, ``P <- P - K K^T se`` (se = szz + R + Var[u])."""
    n = P.shape[0]
    for i in range(n):
        dx[i] = Pxz[i, 0] / se * (y - eu)
    for i in range(n):
        ki = Pxz[i, 0] / se
        for j in range(n):
            P[i, j] = P[i, j] - ki * Pxz[j, 0]
    sym(P, n)


@_nonrt
def _gauss_ll(y: float, s: float) -> float:
    return -0.5 * (y * y / s + math.log(s) + LOG_2PI)


@_nonrt
def mode_update(
    jj: int,
    k: int,
    s_: int,
    ms: int,
    m: np.ndarray,
    P: np.ndarray,
    y: np.ndarray,
    Pxz: np.ndarray,
    Szz: np.ndarray,
    H: np.ndarray,
    tables: tuple[Any, ...],
    rscale: float,
    joseph: bool,
    ws: UpdateWorkspace,
    S: np.ndarray,
    dx: np.ndarray,
    traces: tuple[Any, ...],
    status: np.ndarray,
    fail_S: np.ndarray,
    b: int,
    prob: float,
    var: float,
    cb: np.ndarray,
    scratch: tuple[Any, ...],
    scale: float,
    gate_mix: float,
    mu: np.ndarray,
) -> tuple[bool, bool, float]:
    """:func:`jump_update` of a scalar measurement (``ms`` = 1, passed as the caller's run-time
    integer so that no literal-1 copies of the shared functions are compiled) on bias state
    ``b`` under a LOS / NLOS mode
    per link (:class:`~roboloc.filters.robust.BiasJump` with ``nlos_scale`` > 0): mode L,
    z = h(x) + b + v; mode N, z = h(x) + b + u + v, u ~ Exp(mean ``scale``) (the NLOS excess,
    :func:`nlos_moments`). ``mu[b]`` is the link's P(N) after its previous measurement; a
    Markov chain with switch probability ``prob`` predicts it, and the measurement is updated
    under the four (previous, new) mode pairs, the bias taking the jump variance ``var`` at a
    switch: L-L and N-L by :func:`kalman_update` (the sensor's Student-t update where it has
    one), L-N and N-N by the NLOS step in gain form; weights from the pair's prior and its
    predictive density (Gaussian for L, exponentially modified Gaussian for N); the four are
    merged by moment matching (GPB1) and ``mu[b]`` becomes the posterior P(N).

    The gate is the walk-only hypothesis of the likelier predicted mode: NIS of ``y`` on
    S = Szz + R (L), or of ``y - scale`` on S + scale^2 (N, the excess's mean and variance);
    with ``gate_mix`` > 0 a measurement whose posterior P(N) is at least ``gate_mix`` is
    taken even beyond the gate (the N mode explains it). Recorded: ``y``, the gate's S, NIS
    and log-likelihood. A gated measurement leaves ``m``, ``P`` unchanged and ``mu[b]`` at
    its prediction. ``scratch = (P1, P2, P3 (n, n), Pxz1 (n, mm), Szz1, S1 (mm, mm), dx1, dx2,
    dx3, dx4 (n,))``. Returns ``(ok, accepted, w)``, ``w`` the posterior probability of a switch.
    """
    n = m.shape[0]
    sR, sRinv, dof, iters, gate = tables
    P1, P2, P3, Pxz1, Szz1, S1, dx1, dx2, dx3, dx4 = scratch
    mb = mu[b]
    mp = mb * (1.0 - prob) + (1.0 - mb) * prob
    r2 = sR[s_][0, 0] * rscale
    yy = y[0]
    szz0 = Szz[0, 0]
    szz1 = szz0 + var * cb[0] * cb[0]
    s0 = szz0 + r2
    if not (s0 > 0.0 and math.isfinite(s0) and math.isfinite(yy)):
        return jump_update(
            jj, k, s_, ms, m, P, y, Pxz, Szz, H, tables, rscale, joseph, ws, S, dx, traces,
            status, fail_S, b, prob, var, cb, P1, Pxz1, Szz1, S1, dx1,
        )  # fmt: skip
    # the four pairs' priors and predictive log densities: L-L, L-N, N-N, N-L
    eu1, vu1, ll_ln = nlos_moments(yy, szz1, r2, scale)
    eu0, vu0, ll_nn = nlos_moments(yy, szz0, r2, scale)
    lw0 = math.log(max((1.0 - mb) * (1.0 - prob), 1e-300)) + _gauss_ll(yy, s0)
    lw1 = math.log(max((1.0 - mb) * prob, 1e-300)) + ll_ln
    lw2 = math.log(max(mb * (1.0 - prob), 1e-300)) + ll_nn
    lw3 = math.log(max(mb * prob, 1e-300)) + _gauss_ll(yy, szz1 + r2)
    top = max(max(lw0, lw1), max(lw2, lw3))
    w0 = math.exp(lw0 - top)
    w1 = math.exp(lw1 - top)
    w2 = math.exp(lw2 - top)
    w3 = math.exp(lw3 - top)
    tot = w0 + w1 + w2 + w3
    w0, w1, w2, w3 = w0 / tot, w1 / tot, w2 / tot, w3 / tot
    w_nlos = w1 + w2
    if mp >= 0.5:
        sg = s0 + scale * scale
        yg = yy - scale
    else:
        sg = s0
        yg = yy
    nis = yg * yg / sg
    ll = _gauss_ll(yg, sg)
    innov, S_out, nis_out, ll_out, acc_out, jit_out = traces
    S[0, 0] = sg
    acc = not (nis > gate[s_]) or (gate_mix > 0.0 and w_nlos >= gate_mix)
    if not acc:
        record_update(jj, y, S, ms, nis, ll, acc, 0.0, innov, S_out, nis_out, ll_out,
                      acc_out, jit_out)  # fmt: skip
        mu[b] = mp
        return True, False, 0.0
    # the jumped moments, and copies of P / P1 for the two NLOS pairs
    jumped_moments(P, Pxz, Szz, b, var, cb, ms, P1, Pxz1, Szz1)
    for i in range(n):
        for j in range(n):
            P2[i, j] = P[i, j]
            P3[i, j] = P1[i, j]
    _nlos_gain_update(P2, Pxz, szz0, yy, eu0, s0 + vu0, dx2)
    _nlos_gain_update(P3, Pxz1, szz1, yy, eu1, szz1 + r2 + vu1, dx3)
    # the L pairs through one call site of the inlined update (one copy of its code)
    code = 0
    jit = 0.0
    for h in range(2):
        Ph, Pxzh, Szzh, dxh = (P, Pxz, Szz, dx) if h == 0 else (P1, Pxz1, Szz1, dx1)
        code, _acc, _nis, _ll, jh = kalman_update(
            Ph, y, Pxzh, Szzh, H, sR[s_], sRinv[s_], rscale, dof[s_], iters[s_], math.inf,
            joseph, ms, ws, S1, dxh,
        )  # fmt: skip
        if h == 0:
            jit = jh
        if code != 0:
            break
    if code != 0:
        stop_at(code, jj, k, S1, ms, status, fail_S)
        return False, True, 0.0
    record_update(jj, y, S, ms, nis, ll, acc, jit, innov, S_out, nis_out, ll_out, acc_out,
                  jit_out)  # fmt: skip
    # moment matching, in the pairs' order L-L (P, dx), L-N (P3, dx3), N-N (P2, dx2),
    # N-L (P1, dx1); the merged increment into dx4, then dx
    for i in range(n):
        dx4[i] = w0 * dx[i] + w1 * dx3[i] + w2 * dx2[i] + w3 * dx1[i]
    for i in range(n):
        a0, a1, a2, a3 = dx[i] - dx4[i], dx3[i] - dx4[i], dx2[i] - dx4[i], dx1[i] - dx4[i]
        for j in range(n):
            P[i, j] = (
                w0 * (P[i, j] + a0 * (dx[j] - dx4[j]))
                + w1 * (P3[i, j] + a1 * (dx3[j] - dx4[j]))
                + w2 * (P2[i, j] + a2 * (dx2[j] - dx4[j]))
                + w3 * (P1[i, j] + a3 * (dx1[j] - dx4[j]))
            )
    for i in range(n):
        dx[i] = dx4[i]
    sym(P, n)
    mu[b] = w_nlos
    for i in range(n):
        m[i] += dx[i]
    if not finite_vec(m, n):
        stop_at(NOT_FINITE, jj, k, S, ms, status, fail_S)
        return False, True, w1 + w3
    return True, True, w1 + w3
