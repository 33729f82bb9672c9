"""Compiled grid (histogram) filter over the one schedule (eq. 38-39), 1-D to 3-D.

The backend runs :class:`~roboloc.filters.grid.GridFilter` in its convolution mode, i.e. for
the position-only random walk (``x' = x + u dt + w``, ``w ~ N(0, sigma_rate^2 dt I)``, the
only motion the grid filter offers through ``roboloc run``), with every sensor that has a
compiled form (:mod:`._blocks` for ``h``, :mod:`._noise` for the noise family's exact log
density, heavy tails included). It reproduces the reference filter's numbers to round-off,
step by step:

* the belief is held on its *support box*, the smallest box of cells with non-zero
  probability (every other cell is exactly zero and contributes nothing to any sum);
* prediction (eq. 38): the Gaussian kernel of ``Q`` in cell units is the outer product of one
  normalised 1-D kernel per axis (sub-cell shift for a resolved noise, bilinear interpolation
  of the fractional shift otherwise, ``truncate`` standard deviations wide), applied as one
  direct 1-D convolution per axis on the box, clipped to the grid; when the reference's
  whole-grid convolution would use the FFT (``scipy.signal.choose_conv_method``'s rule,
  reproduced here), its round-off floor (cells below 1e-13 of the peak set to zero) is
  applied; the mass carried off the grid is renormalised away;
* update (eq. 39): one pass over the box evaluates ``h`` and ``log p(z | x)`` at each cell
  centre and the innovation moments ``E[h]``, ``S = Cov[h] + R`` under the predicted belief,
  a chi-square gate rejects on the NIS, the posterior is normalised by log-sum-exp;
* the summary per epoch is the mean and covariance of the cell masses (point masses at the
  centres), before (predicted) and after the epoch's updates;
* online range / TDOA biases (:class:`~roboloc.filters.grid.RangeBias`, on by default): the
  biases given the position, ``b | x ~ N(m + G x, P)`` (one slot per anchor or pair),
  marginalised in the update (``h + m_a + G_a x``, variance ``sigma^2 + P_aa``), refitted from
  the posterior afterwards and moment-matched through the prediction, as the reference does;
* per-measurement sigma (``schedule.upd_rscale``, issue 12): an update with ``rscale != 1``
  uses its noise family with every scale times ``sqrt(rscale)`` and ``R * rscale``
  (:func:`_scale_noise`); ``rscale == 1`` runs the unchanged arithmetic.

The run goes over blocks of epochs (about ``_BLOCK_S`` s each) with the whole state carried,
so the result does not depend on the block size to the bit; between blocks Python runs
(SIGINT, ``on_progress``).

Work per epoch is proportional to the cells in the support box, without Python in the loop.
The kernel is single-threaded: the box is usually a few thousand cells, too small to share.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from numba import njit
from numpy.typing import NDArray

from roboloc.core.belief import Gaussian
from roboloc.core.result import FilterResult, RunEvent
from roboloc.core.schedule import sensor_traces, update_buffers
from roboloc.errors import ConfigError, DataError, NumericalError, ShapeError
from roboloc.filters.backends._noise import noise_logpdf
from roboloc.filters.grid import (
    _BIAS_REG,
    GridBelief,
    GridFilter,
    cell_covariance_floor,
    range_bias_key,
)
from roboloc.models import _spec
from roboloc.models._blocks import cho_solve_vec, chol, motion_f, motion_Q, sensor_h
from roboloc.models.noise import (
    NOISE_GAUSSIAN,
    NOISE_MIXTURE2,
    NOISE_NLOS,
    NOISE_PARAMS,
    NOISE_STUDENT_T,
    Gaussian1D,
)

__all__ = ["handles", "run", "supports"]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

_OK = 0
_ERR_LEFT_GRID = 1
_ERR_BAD_LL = 2
_ERR_ZERO_LIK = 3
_ERR_S_NOT_PD = 4
_ERR_BIAS = 5  # a range-bias moment matrix (position covariance + D) not positive definite

_FFT_FLOOR = 1e-13  # roboloc.filters.grid._FFT_FLOOR
_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
#: Wall time (s) a block of epochs aims at between returns to Python (SIGINT, progress).
_BLOCK_S = 0.2
#: Epochs of the first block (before the cost per epoch is known).
_FIRST_BLOCK = 1


# --------------------------------------------------------------------------------------------
# prediction
# --------------------------------------------------------------------------------------------


@njit(cache=True)
def _fft_would_be_used(shape, klen, nd):
    """scipy.signal.choose_conv_method(grid, kernel, mode="full") == "fft" for float input
    (the operation-count rule of scipy's ``_fftconv_faster``)."""
    prod_x = 1.0
    prod_h = 1.0
    n_out = 1.0
    for a in range(nd):
        prod_x *= shape[a]
        prod_h *= klen[a]
        n_out *= shape[a] + klen[a] - 1
    fft_ops = 3.0 * n_out * math.log(n_out)
    if nd == 1:
        direct_ops = prod_x * prod_h
        return 1.7649070e-9 * fft_ops < 2.1414831e-10 * direct_ops - 1e-3
    direct_ops = min(prod_x, prod_h) * n_out
    return 1.99817e-9 * fft_ops < 1.66174e-8 * direct_ops - 1e-4


@njit(cache=True)
def _axis_kernel(dc, q, resolved, truncate, out):
    """One axis of GridFilter._make_kernel (separable case): taps into ``out``; returns
    (number of taps, offset of the first tap in cells)."""
    sig = math.sqrt(max(q, 0.0))
    half = math.ceil(truncate * sig) + 1
    if resolved:
        centre = dc
        lo = math.floor(centre - half)
        hi = math.ceil(centre + half)
        base = 0.0
        frac = 0.0
        qr = q
    else:
        base = math.floor(dc)
        frac = dc - base
        centre = 0.0
        lo = -half
        hi = half
        qr = q + 1e-12
    L = int(hi - lo) + 1
    emax = -math.inf
    for i in range(L):
        off = (lo + i) - centre
        e = -0.5 * off * off / qr
        out[i] = e
        if e > emax:
            emax = e
    s = 0.0
    for i in range(L):
        out[i] = math.exp(out[i] - emax)
        s += out[i]
    for i in range(L):
        out[i] /= s
    if not resolved:
        # convolve with the tent [1 - frac, frac]: L + 1 taps
        out[L] = out[L - 1] * frac
        for i in range(L - 1, 0, -1):
            out[i] = out[i] * (1.0 - frac) + out[i - 1] * frac
        out[0] = out[0] * (1.0 - frac)
        L += 1
    return L, int(lo + base)


@njit(cache=True)
def _conv_axis(src, dst, axis, lo, hi, k, L, g0, n_grid):
    """dst = full convolution of src[box] with k along ``axis``, clipped to [0, n_grid).

    The box is ``lo``/``hi`` (3,); full-output index i sits at grid index g0 + i. On return
    lo/hi hold the output box; returns False if none of it is on the grid. Taps are summed in
    ascending order, like the reference's per-tap accumulation.
    """
    n = hi[axis] - lo[axis]
    out_lo = max(0, g0)
    out_hi = min(n_grid, g0 + n + L - 1)
    if out_hi <= out_lo:
        return False
    b0 = lo[axis]
    olo = [lo[0], lo[1], lo[2]]
    ohi = [hi[0], hi[1], hi[2]]
    olo[axis] = out_lo
    ohi[axis] = out_hi
    for i0 in range(olo[0], ohi[0]):
        for i1 in range(olo[1], ohi[1]):
            for i2 in range(olo[2], ohi[2]):
                dst[i0, i1, i2] = 0.0
    for g in range(out_lo, out_hi):
        # output grid index g receives src[b0 + i] k[j] with g = g0 + i + j
        for j in range(L):
            i = g - g0 - j
            if i < 0 or i >= n:
                continue
            kj = k[j]
            s_ = b0 + i
            if axis == 0:
                for i1 in range(olo[1], ohi[1]):
                    for i2 in range(olo[2], ohi[2]):
                        dst[g, i1, i2] += kj * src[s_, i1, i2]
            elif axis == 1:
                for i0 in range(olo[0], ohi[0]):
                    for i2 in range(olo[2], ohi[2]):
                        dst[i0, g, i2] += kj * src[i0, s_, i2]
            else:
                for i0 in range(olo[0], ohi[0]):
                    for i1 in range(olo[1], ohi[1]):
                        dst[i0, i1, g] += kj * src[i0, i1, s_]
    lo[axis] = out_lo
    hi[axis] = out_hi
    return True


@njit(cache=True)
def _predict(lp, A, B, lo, hi, nd, shape, mkind, mp, u, dt, res, truncate, kbuf):
    """Eq. 38 on the box, in place on lp/lo/hi; returns the retained mass (0: all left)."""
    x0 = np.zeros(nd)
    disp = np.empty(nd)
    Q = np.empty((nd, nd))
    motion_f(mkind, mp, x0, u, dt, disp)
    motion_Q(mkind, mp, x0, u, dt, Q)
    qmin = math.inf
    anyq = False
    for a in range(nd):
        qa = Q[a, a] / (res[a] * res[a])
        if qa != 0.0:
            anyq = True
        if qa < qmin:
            qmin = qa
    resolved = anyq and qmin >= 0.25
    for i0 in range(lo[0], hi[0]):
        for i1 in range(lo[1], hi[1]):
            for i2 in range(lo[2], hi[2]):
                A[i0, i1, i2] = math.exp(lp[i0, i1, i2])
    klen = np.ones(3, dtype=np.int64)
    src = A
    dst = B
    for a in range(nd):
        L, off = _axis_kernel(
            disp[a] / res[a], Q[a, a] / (res[a] * res[a]), resolved, truncate, kbuf
        )
        klen[a] = L
        if not _conv_axis(src, dst, a, lo, hi, kbuf, L, lo[a] + off, shape[a]):
            return 0.0
        src, dst = dst, src
    out = src
    floor = _fft_would_be_used(shape, klen, nd)
    peak = 0.0
    for i0 in range(lo[0], hi[0]):
        for i1 in range(lo[1], hi[1]):
            for i2 in range(lo[2], hi[2]):
                v = out[i0, i1, i2]
                if v < 0.0:
                    v = 0.0
                    out[i0, i1, i2] = 0.0
                if v > peak:
                    peak = v
    cut = _FFT_FLOOR * peak if floor else 0.0
    total = 0.0
    nlo = [hi[0], hi[1], hi[2]]
    nhi = [lo[0], lo[1], lo[2]]
    for i0 in range(lo[0], hi[0]):
        for i1 in range(lo[1], hi[1]):
            for i2 in range(lo[2], hi[2]):
                v = out[i0, i1, i2]
                if v < cut:
                    v = 0.0
                    out[i0, i1, i2] = 0.0
                if v > 0.0:
                    total += v
                    nlo[0] = min(nlo[0], i0)
                    nhi[0] = max(nhi[0], i0 + 1)
                    nlo[1] = min(nlo[1], i1)
                    nhi[1] = max(nhi[1], i1 + 1)
                    nlo[2] = min(nlo[2], i2)
                    nhi[2] = max(nhi[2], i2 + 1)
    if not total > 0.0:
        return 0.0
    lt = math.log(total)
    for a in range(3):
        lo[a] = nlo[a]
        hi[a] = nhi[a]
    for i0 in range(lo[0], hi[0]):
        for i1 in range(lo[1], hi[1]):
            for i2 in range(lo[2], hi[2]):
                v = out[i0, i1, i2]
                lp[i0, i1, i2] = (math.log(v) if v > 0.0 else -math.inf) - lt
    return total


# --------------------------------------------------------------------------------------------
# update and summary
# --------------------------------------------------------------------------------------------


@njit(cache=True)
def _scale_noise(kind, p, c, out):
    """``out`` = the compiled parameters (NOISE_PARAMS,) of the family ``p`` with its variance
    multiplied by ``c^2`` and its bias / mean unchanged (per-measurement sigma, issue 12).

    Gaussian, Student-t: the scale times c. Mixture: both components' sigmas times c (the
    weights and component biases kept). NLOS Gamma(k, theta): its standard deviation times c
    at the same mean, k / c^2 and theta c^2. Dropout (a binary reading): unchanged.
    """
    for i in range(p.shape[0]):
        out[i] = p[i]
    lc = math.log(c)
    if kind == NOISE_GAUSSIAN:
        out[1] = p[1] / c
        out[2] = p[2] - lc
    elif kind == NOISE_STUDENT_T:
        out[1] = p[1] / c
        out[3] = p[3] - lc
    elif kind == NOISE_MIXTURE2:
        out[3] = p[3] / c
        out[4] = p[4] - lc
        out[8] = p[8] / c
        out[9] = p[9] - lc
    elif kind == NOISE_NLOS:
        k = (p[0] + 1.0) / (c * c)
        theta = c * c / p[1]
        out[0] = k - 1.0
        out[1] = 1.0 / theta
        out[2] = -math.lgamma(k) - k * math.log(theta)


@njit(cache=True)
def _update(
    lp,
    lo,
    hi,
    nd,
    ax0,
    ax1,
    ax2,
    skind,
    spar,
    m,
    R,
    nkind,
    npar,
    nmean,
    z,
    gate,
    hbuf,
    llbuf,
    wbuf,
    innov,
    S,
    status,
    boff,
    bg,
):
    """Eq. 39 on the box, in place on lp; returns (nis, loglik, accepted). ``boff + bg . x``
    is added to h at cell x (a range bias's mean given the position; 0.0 adds nothing)."""
    x = np.zeros(nd)
    h = np.zeros(max(m, 1))
    zhat = np.zeros(m)
    jmax = -math.inf
    c = 0
    for i0 in range(lo[0], hi[0]):
        x[0] = ax0[i0]
        for i1 in range(lo[1], hi[1]):
            if nd > 1:
                x[1] = ax1[i1]
            for i2 in range(lo[2], hi[2]):
                v = lp[i0, i1, i2]
                if v == -math.inf:  # a cell of probability zero contributes nothing
                    wbuf[c] = 0.0
                    llbuf[c] = -math.inf
                    c += 1
                    continue
                if nd > 2:
                    x[2] = ax2[i2]
                sensor_h(skind, spar, x, h)
                off = boff
                for a in range(nd):
                    off += bg[a] * x[a]
                if off != 0.0:
                    for r in range(m):
                        h[r] += off
                ll = 0.0
                for r in range(m):
                    hbuf[c, r] = h[r]
                    ll += noise_logpdf(nkind[r], npar[r], z[r] - h[r] + nmean[r])
                if math.isnan(ll) or ll == math.inf:
                    status[0] = _ERR_BAD_LL
                    return 0.0, 0.0, False
                w = math.exp(v)
                wbuf[c] = w
                for r in range(m):
                    zhat[r] += w * h[r]
                jt = v + ll
                llbuf[c] = jt
                if jt > jmax:
                    jmax = jt
                c += 1
    for r in range(m):
        for q in range(m):
            S[r, q] = 0.0
    for q in range(c):
        w = wbuf[q]
        if w == 0.0:
            continue
        for r in range(m):
            dr = hbuf[q, r] - zhat[r]
            for r2 in range(r + 1):
                S[r, r2] += w * dr * (hbuf[q, r2] - zhat[r2])
    for r in range(m):
        for q in range(r + 1):
            S[r, q] += R[r, q]
            S[q, r] = S[r, q]
        innov[r] = z[r] - zhat[r]
    Lc = np.zeros((m, m))
    sol = np.zeros(m)
    if not chol(S, Lc, m):
        status[0] = _ERR_S_NOT_PD
        return 0.0, 0.0, False
    cho_solve_vec(Lc, innov, sol, m)
    nis = 0.0
    for r in range(m):
        nis += innov[r] * sol[r]
    if jmax == -math.inf:
        loglik = -math.inf
    else:
        acc = 0.0
        for q in range(c):
            if llbuf[q] > -math.inf:
                acc += math.exp(llbuf[q] - jmax)
        loglik = jmax + math.log(acc)
    if nis > gate:
        return nis, loglik, False
    if not math.isfinite(loglik):
        status[0] = _ERR_ZERO_LIK
        return nis, loglik, True
    c = 0
    for i0 in range(lo[0], hi[0]):
        for i1 in range(lo[1], hi[1]):
            for i2 in range(lo[2], hi[2]):
                lp[i0, i1, i2] = llbuf[c] - loglik
                c += 1
    return nis, loglik, True


@njit(cache=True)
def _post_regress(lp, lo, hi, nd, ax0, ax1, ax2, hbuf, z0, dvar, xb, Sw, cxr):
    """Posterior moments for the range-bias update (GridFilter._updated_bias): mean ``xb``
    (nd,) and covariance plus the regulariser ``dvar`` ``Sw`` (nd, nd) of x, ``cxr`` (nd,)
    = Cov[x, r] with the residual r = z0 - hbuf[:, 0]; returns (E[r], Var[r])."""
    x = np.zeros(3)
    rb = 0.0
    for q in range(nd):
        xb[q] = 0.0
    c = 0
    for i0 in range(lo[0], hi[0]):
        x[0] = ax0[i0]
        for i1 in range(lo[1], hi[1]):
            x[1] = ax1[i1]
            for i2 in range(lo[2], hi[2]):
                x[2] = ax2[i2]
                v = lp[i0, i1, i2]
                if v != -math.inf:
                    w = math.exp(v)
                    rb += w * (z0 - hbuf[c, 0])
                    for q in range(nd):
                        xb[q] += w * x[q]
                c += 1
    vr = 0.0
    for q in range(nd):
        cxr[q] = 0.0
        for q2 in range(nd):
            Sw[q, q2] = 0.0
    c = 0
    for i0 in range(lo[0], hi[0]):
        x[0] = ax0[i0] - xb[0]
        for i1 in range(lo[1], hi[1]):
            x[1] = ax1[i1] - (xb[1] if nd > 1 else 0.0)
            for i2 in range(lo[2], hi[2]):
                x[2] = ax2[i2] - (xb[2] if nd > 2 else 0.0)
                v = lp[i0, i1, i2]
                if v != -math.inf:
                    w = math.exp(v)
                    d = (z0 - hbuf[c, 0]) - rb
                    vr += w * d * d
                    for q in range(nd):
                        cxr[q] += w * x[q] * d
                        for q2 in range(q + 1):
                            Sw[q, q2] += w * x[q] * x[q2]
                c += 1
    for q in range(nd):
        Sw[q, q] += dvar[q]
        for q2 in range(q):
            Sw[q2, q] = Sw[q, q2]
    return rb, vr


@njit(cache=True)
def _bias_update(b_mu, b_G, b_P, b_seen, a, sig2, rb, vr, xb, Sw, cxr, nd):
    """GridFilter._updated_bias: the biases after an accepted range of slot ``a``."""
    nb = b_mu.shape[0]
    L = np.zeros((nd, nd))
    g = np.zeros(nd)
    if not chol(Sw, L, nd):
        return False
    cho_solve_vec(L, cxr, g, nd)
    gx = 0.0
    gc = 0.0
    for q in range(nd):
        gx += g[q] * xb[q]
        gc += g[q] * cxr[q]
    v = vr - gc
    s2 = sig2 + b_P[a, a]
    K = np.empty(nb)
    Pa = np.empty(nb)
    for i in range(nb):
        K[i] = b_P[i, a] / s2
        Pa[i] = b_P[a, i]
    for i in range(nb):
        b_mu[i] = b_mu[i] + K[i] * (rb - gx)
        for q in range(nd):
            b_G[i, q] = b_G[i, q] + K[i] * g[q]
        for j in range(nb):
            b_P[i, j] = b_P[i, j] - K[i] * Pa[j] + v * (K[i] * K[j])
    for i in range(nb):
        for j in range(i):
            sym = 0.5 * (b_P[i, j] + b_P[j, i])
            b_P[i, j] = sym
            b_P[j, i] = sym
    b_seen[a] = 1
    return True


@njit(cache=True)
def _bias_predict(b_mu, b_G, b_P, x0, c0, x1, c1, dvar, nd):
    """GridFilter._predicted_bias without the walk: the biases given the predicted position
    (``G' = G S0 S1^-1``, ``m' = m + G x0 - G' x1``, ``P' = P + G S0 G^T - G' S1 G'^T``)."""
    nb = b_mu.shape[0]
    S0 = c0.copy()
    S1 = c1.copy()
    for q in range(nd):
        S0[q, q] += dvar[q]
        S1[q, q] += dvar[q]
    L = np.zeros((nd, nd))
    if not chol(S1, L, nd):
        return False
    GS = np.zeros((nb, nd))
    G1 = np.zeros((nb, nd))
    row = np.zeros(nd)
    sol = np.zeros(nd)
    for i in range(nb):
        for q in range(nd):
            acc = 0.0
            for q2 in range(nd):
                acc += b_G[i, q2] * S0[q2, q]
            GS[i, q] = acc
            row[q] = acc
        cho_solve_vec(L, row, sol, nd)
        for q in range(nd):
            G1[i, q] = sol[q]
    for i in range(nb):
        acc = b_mu[i]
        for q in range(nd):
            acc += b_G[i, q] * x0[q] - G1[i, q] * x1[q]
        b_mu[i] = acc
    GSG = np.zeros((nb, nb))
    for i in range(nb):
        for j in range(nb):
            a0 = 0.0
            a1 = 0.0
            for q in range(nd):
                a0 += GS[i, q] * b_G[j, q]
                t1 = 0.0
                for q2 in range(nd):
                    t1 += G1[i, q2] * S1[q2, q]
                a1 += t1 * G1[j, q]
            GSG[i, j] = a0 - a1
    for i in range(nb):
        for j in range(nb):
            b_P[i, j] = b_P[i, j] + GSG[i, j]
    for i in range(nb):
        for j in range(i):
            sym = 0.5 * (b_P[i, j] + b_P[j, i])
            b_P[i, j] = sym
            b_P[j, i] = sym
        for q in range(nd):
            b_G[i, q] = G1[i, q]
    return True


@njit(cache=True)
def _moments(lp, lo, hi, nd, ax0, ax1, ax2, mean, cov):
    """Mean (nd,) and covariance (nd, nd) of the cell masses exp(lp) on the box."""
    x = np.zeros(3)
    for a in range(nd):
        mean[a] = 0.0
    for i0 in range(lo[0], hi[0]):
        x[0] = ax0[i0]
        for i1 in range(lo[1], hi[1]):
            x[1] = ax1[i1]
            for i2 in range(lo[2], hi[2]):
                x[2] = ax2[i2]
                w = math.exp(lp[i0, i1, i2])
                for a in range(nd):
                    mean[a] += w * x[a]
    for a in range(nd):
        for b in range(nd):
            cov[a, b] = 0.0
    for i0 in range(lo[0], hi[0]):
        x[0] = ax0[i0] - mean[0]
        for i1 in range(lo[1], hi[1]):
            x[1] = ax1[i1] - (mean[1] if nd > 1 else 0.0)
            for i2 in range(lo[2], hi[2]):
                x[2] = ax2[i2] - (mean[2] if nd > 2 else 0.0)
                w = math.exp(lp[i0, i1, i2])
                for a in range(nd):
                    for b in range(a + 1):
                        cov[a, b] += w * x[a] * x[b]
    for a in range(nd):
        for b in range(a):
            cov[b, a] = cov[a, b]


@njit(cache=True)
def _run(
    lp,
    A,
    B,
    lo,
    hi,
    nd,
    shape,
    ax0,
    ax1,
    ax2,
    res,
    truncate,
    mkind,
    mp,
    u,
    ctrl_row,
    ctrl_u,
    t,
    t_prev_io,
    upd_ptr,
    upd_sensor,
    upd_z,
    s_kind,
    s_par,
    s_dim,
    s_R,
    s_gate,
    n_kind,
    n_par,
    n_mean,
    hbuf,
    llbuf,
    wbuf,
    kbuf,
    mean,
    cov,
    mean_p,
    cov_p,
    tr_innov,
    tr_S,
    tr_nis,
    tr_ll,
    tr_acc,
    status,
    k0,
    k1,
    upd_rscale,
    npar_buf,
    R_buf,
    b_slot,
    b_mu,
    b_G,
    b_P,
    b_seen,
    b_var0,
    b_q,
    dvar,
):
    """Epochs k0 <= k < k1 of the run; the state (lp, lo, hi, the held control ``u`` and
    ``t_prev[0]``, the biases) is read and written in place, so consecutive blocks equal one
    call."""
    t_prev = t_prev_io[0]
    x0 = np.zeros(nd)
    c0 = np.zeros((nd, nd))
    xb = np.zeros(nd)
    Sw = np.zeros((nd, nd))
    cxr = np.zeros(nd)
    bg = np.zeros(nd)
    for k in range(k0, k1):
        dt = t[k] - t_prev
        any_seen = False
        for b in range(b_mu.shape[0]):
            if b_seen[b]:
                any_seen = True
        if dt > 0.0:
            for b in range(b_mu.shape[0]):
                if b_seen[b]:
                    b_P[b, b] += b_q * dt
            if any_seen:
                _moments(lp, lo, hi, nd, ax0, ax1, ax2, x0, c0)
            kept = _predict(lp, A, B, lo, hi, nd, shape, mkind, mp, u, dt, res, truncate, kbuf)
            if not kept > 0.0:
                status[0] = _ERR_LEFT_GRID
                status[1] = k
                status[2] = -1
                return
        _moments(lp, lo, hi, nd, ax0, ax1, ax2, mean_p[k], cov_p[k])
        ok = True
        if dt > 0.0 and any_seen:
            ok = _bias_predict(b_mu, b_G, b_P, x0, c0, mean_p[k], cov_p[k], dvar, nd)
        if not ok:
            status[0] = _ERR_BIAS
            status[1] = k
            status[2] = -1
            return
        for j in range(upd_ptr[k], upd_ptr[k + 1]):
            s = upd_sensor[j]
            m = s_dim[s]
            npar = n_par[s]
            Rs = s_R[s]
            rs = upd_rscale[j]
            if rs != 1.0:  # per-measurement sigma: scale c = sqrt(rscale), R * rscale
                c = math.sqrt(rs)
                for r in range(m):
                    _scale_noise(n_kind[s, r], n_par[s, r], c, npar_buf[r])
                    for q in range(m):
                        R_buf[r, q] = s_R[s, r, q] * rs
                npar = npar_buf
                Rs = R_buf
            b = b_slot[s]
            boff = 0.0
            for q in range(nd):
                bg[q] = 0.0
            sig2 = 0.0
            if b >= 0:  # a range bias given x: N(h + m + G x, sigma^2 + P) (RangeBias)
                if not b_seen[b]:
                    b_mu[b] = 0.0
                    b_P[b, b] = b_var0
                    for q in range(nd):
                        b_G[b, q] = 0.0
                boff = b_mu[b]
                for q in range(nd):
                    bg[q] = b_G[b, q]
                sig2 = Rs[0, 0]
                for q in range(NOISE_PARAMS):
                    npar_buf[0, q] = npar[0, q]
                s_new = math.sqrt(sig2 + b_P[b, b])
                npar_buf[0, 1] = 1.0 / s_new
                npar_buf[0, 2] = -math.log(s_new) - _LOG_SQRT_2PI
                R_buf[0, 0] = sig2 + b_P[b, b]
                npar = npar_buf
                Rs = R_buf
            nis, ll, acc = _update(
                lp,
                lo,
                hi,
                nd,
                ax0,
                ax1,
                ax2,
                s_kind[s],
                s_par[s],
                m,
                Rs,
                n_kind[s],
                npar,
                n_mean[s],
                upd_z[j],
                s_gate[s],
                hbuf,
                llbuf,
                wbuf,
                tr_innov[j],
                tr_S[j],
                status,
                boff,
                bg,
            )
            if status[0] != _OK:
                status[1] = k
                status[2] = j
                return
            tr_nis[j] = nis
            tr_ll[j] = ll
            tr_acc[j] = acc
            if b >= 0 and acc:
                rb, vr = _post_regress(
                    lp, lo, hi, nd, ax0, ax1, ax2, hbuf, upd_z[j, 0], dvar, xb, Sw, cxr
                )
                if not _bias_update(b_mu, b_G, b_P, b_seen, b, sig2, rb, vr, xb, Sw, cxr, nd):
                    status[0] = _ERR_BIAS
                    status[1] = k
                    status[2] = j
                    return
        _moments(lp, lo, hi, nd, ax0, ax1, ax2, mean[k], cov[k])
        r = ctrl_row[k]
        if r >= 0:
            for i in range(u.shape[0]):
                u[i] = ctrl_u[r, i]
        t_prev = t[k]
        t_prev_io[0] = t_prev


# --------------------------------------------------------------------------------------------
# the backend contract
# --------------------------------------------------------------------------------------------


def handles(filt: Any) -> bool:
    """True for :class:`~roboloc.filters.grid.GridFilter`."""
    return isinstance(filt, GridFilter)


def _noise_families(sensor: Any, spec: Any) -> list[Any] | None:
    """The noise family of each measurement component, or None if unknown."""
    if spec.kind == _spec.SENSOR_POSITION:
        return [Gaussian1D(float(sensor.sigma))] * int(spec.dim)
    noise = getattr(sensor, "noise", None)
    if noise is None or int(spec.dim) != 1:
        return None
    return [noise]


def _motion(filt: GridFilter, model: Any) -> tuple[Any, str | None]:
    name = type(model.motion).__name__
    fn = getattr(model.motion, "compiled_spec", None)
    spec = fn() if callable(fn) else None
    if spec is None:
        return None, f"motion {name} has no compiled form"
    if spec.kind != _spec.MOTION_RANDOM_WALK or int(spec.params[0]) != int(spec.dim):
        return None, (
            f"motion {name} (kind {_spec.MOTION_KINDS.get(spec.kind, spec.kind)}): the compiled "
            "grid filter runs the position-only random walk (convolution mode)"
        )
    if int(spec.dim) != filt.grid.ndim:
        return None, f"motion {name} has dimension {spec.dim}, the grid {filt.grid.ndim} axes"
    return spec, None


def _sensor_tables(
    model: Any, names: tuple[str, ...], nd: int
) -> tuple[dict[str, Any] | None, str | None]:
    """Flat sensor and noise tables in ``names`` order, or the reason they cannot be built."""
    specs, noises = [], []
    for nm in names:
        s = model.sensors[nm]
        cls = type(s).__name__
        if getattr(s, "residual", None) is not None:
            return None, f"sensor {nm!r} ({cls}) has a circular residual, not compiled"
        sd = getattr(s, "state_dim", None)
        if sd is not None and int(sd) != nd:
            return None, f"sensor {nm!r} ({cls}) reads a state of dimension {sd}, the grid has {nd}"
        fn = getattr(s, "compiled_spec", None)
        spec = fn() if callable(fn) else None
        if spec is None:
            return None, f"sensor {nm!r} ({cls}) has no compiled form"
        fam = _noise_families(s, spec)
        if fam is None:
            return None, f"sensor {nm!r} ({cls}) has no compiled noise family"
        ns = []
        for f in fam:
            g = getattr(f, "compiled_spec", None)
            nsp = g() if callable(g) else None
            if nsp is None:
                return None, f"sensor {nm!r} ({cls}): noise {type(f).__name__} has no compiled form"
            ns.append(nsp)
        if not np.all(np.isfinite(spec.R)):
            return None, f"sensor {nm!r} ({cls}) has a non-finite R"
        specs.append(spec)
        noises.append(ns)
    S = len(names)
    mm = max([int(sp.dim) for sp in specs] + [1])
    P = max([sp.params.shape[0] for sp in specs] + [1])
    tab: dict[str, Any] = {
        "s_kind": np.array([sp.kind for sp in specs], dtype=np.int64).reshape(S),
        "s_par": np.zeros((S, P)),
        "s_dim": np.array([int(sp.dim) for sp in specs], dtype=np.int64).reshape(S),
        "s_R": np.zeros((S, mm, mm)),
        "n_kind": np.zeros((S, mm), dtype=np.int64),
        "n_par": np.zeros((S, mm, NOISE_PARAMS)),
        "n_mean": np.zeros((S, mm)),
        "mm": mm,
    }
    for i, (sp, ns) in enumerate(zip(specs, noises, strict=True)):
        tab["s_par"][i, : sp.params.shape[0]] = sp.params
        m = int(sp.dim)
        tab["s_R"][i, :m, :m] = sp.R
        for c, nsc in enumerate(ns):
            tab["n_kind"][i, c] = nsc.kind
            tab["n_par"][i, c] = nsc.params
            tab["n_mean"][i, c] = nsc.mean
    return tab, None


def supports(filt: Any, model: Any, prior: Any) -> str | None:
    """None if this backend can run ``filt`` on ``model`` from ``prior``, else the reason."""
    if not isinstance(filt, GridFilter):
        return f"filter {type(filt).__name__} is not a GridFilter"
    if filt.mode == "dense":
        return "mode='dense': the compiled grid filter runs the convolution mode only"
    _, why = _motion(filt, model)
    if why is not None:
        return why
    _, why = _sensor_tables(model, tuple(model.sensors), filt.grid.ndim)
    if why is not None:
        return why
    if not isinstance(prior, (Gaussian, GridBelief)):
        return f"prior {type(prior).__name__} is neither a Gaussian nor a GridBelief"
    return None


def run(
    filt: GridFilter,
    model: Any,
    prior: Any,
    schedule: Any,
    *,
    rng: np.random.Generator | None = None,
    gates: dict[str, float] | None = None,
    t0: float | None = None,
    u0: Any = None,
    on_progress: Callable[[int, int], None] | None = None,
    block_epochs: int | None = None,
) -> FilterResult:
    """Run the compiled grid filter over ``schedule`` (see the module docstring).

    The kernel runs over blocks of consecutive epochs with its state (belief, support box,
    held control, last epoch time) carried from one block to the next, so the result is
    identical to the bit to one call over every epoch; between blocks control returns to
    Python, so SIGINT raises :class:`KeyboardInterrupt` within about ``_BLOCK_S`` s, and
    ``on_progress`` is called.

    Parameters
    ----------
    filt : GridFilter
        Its grid and ``truncate`` are used.
    model : StateSpaceModel
        Random-walk motion of the grid's dimension; sensors with compiled forms.
    prior : Gaussian or GridBelief
        Belief at ``t0`` (``filt.initialize`` evaluates a Gaussian at the cells).
    schedule : Schedule
        The run's epochs and updates (:func:`~roboloc.core.schedule.compile_stream`).
    rng : ignored (the grid filter is deterministic)
    gates : mapping sensor -> NIS threshold, optional
    t0 : float, optional
        Prior time (s); the first epoch's time by default.
    u0 : array_like, optional
        Velocity held until the first control measurement (zeros if None).
    on_progress : callable, optional
        ``on_progress(epochs_done, epochs_total)`` after each block.
    block_epochs : int, optional
        Epochs per block; by default the block is sized to take about ``_BLOCK_S`` s of wall
        time (starting at ``_FIRST_BLOCK`` epochs, at most doubling per block).

    Returns
    -------
    FilterResult
        ``cross`` is NaN (the grid filter is not smoothable).

    Raises
    ------
    ConfigError
        The combination is not supported (the message names the piece).
    NumericalError
        All the mass left the grid, a log density is NaN or +inf, a measurement has zero
        likelihood wherever the belief has mass, or S is not positive definite (naming the
        stream position).
    """
    why = supports(filt, model, prior)
    if why is not None:
        raise ConfigError(f"backend 'grid': {why}")
    spec, _ = _motion(filt, model)
    names = tuple(schedule.sensor_names)
    grid = filt.grid
    nd = grid.ndim
    tab, why = _sensor_tables(model, names, nd)
    if tab is None:
        raise ConfigError(f"backend 'grid': {why}")
    belief = filt.initialize(prior)
    box, sub = belief._boxed()
    shape3 = np.ones(3, dtype=np.int64)
    shape3[:nd] = grid.shape
    lp = np.full(tuple(int(v) for v in shape3), -np.inf)
    lo = np.zeros(3, dtype=np.int64)
    hi = np.ones(3, dtype=np.int64)
    for a, (b0, b1) in enumerate(box):
        lo[a], hi[a] = b0, b1
    lp[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]] = sub.reshape(tuple(hi - lo))
    A = np.empty_like(lp)
    B = np.empty_like(lp)
    axes = [np.asarray(grid.axes[a], dtype=np.float64) if a < nd else np.zeros(1) for a in range(3)]
    res = np.asarray(grid.resolution, dtype=np.float64)

    k_u = max(int(spec.n_control), 1)
    u_init = np.zeros(k_u)
    if u0 is not None:
        a0 = np.asarray(u0, dtype=np.float64).reshape(-1)
        if a0.shape[0] != int(spec.n_control):
            raise ShapeError(f"u0: expected a control of shape ({spec.n_control},), got {a0.shape}")
        u_init[:] = a0
    ctrl_u = np.zeros((max(schedule.ctrl_u.shape[0], 1), k_u))
    if schedule.ctrl_u.shape[0]:
        bad = np.flatnonzero(schedule.ctrl_dim != int(spec.n_control))
        if bad.size:
            row = int(bad[0])
            raise ShapeError(
                f"control row {row}: expected a control of shape ({spec.n_control},), got "
                f"({int(schedule.ctrl_dim[row])},)"
            )
        ctrl_u[: schedule.ctrl_u.shape[0]] = schedule.ctrl_u[:, :k_u]
    gates = gates or {}
    s_gate = np.array([float(gates.get(nm, math.inf)) for nm in names]).reshape(len(names))
    b_slot, b_keys = _bias_slots(filt, model, names)
    nb = max(len(b_keys), 1)
    b_mu = np.zeros(nb)
    b_G = np.zeros((nb, nd))
    b_P = np.zeros((nb, nb))
    b_seen = np.zeros(nb, dtype=np.int64)
    rb = filt.bias_model
    b_var0 = float(rb.sigma0) ** 2 if rb is not None else 0.0
    b_q = float(rb.walk) ** 2 if rb is not None else 0.0

    T = schedule.n_epochs
    U = int(schedule.upd_sensor.shape[0])
    mm = int(tab["mm"])
    upd_z = np.zeros((U, mm))
    zc = min(mm, schedule.upd_z.shape[1])
    upd_z[:, :zc] = schedule.upd_z[:, :zc]
    t_sched = np.asarray(schedule.t, dtype=np.float64)
    t_start = float(t_sched[0]) if t0 is None else float(t0)
    n_cells = grid.n_cells
    hbuf = np.empty((n_cells, mm))
    llbuf = np.empty(n_cells)
    # taps per axis: 2 ceil(truncate sigma) + 4 at most; sigma from the largest dt
    dts = np.diff(np.concatenate([[t_start], t_sched]))
    q = np.empty((nd, nd))
    motion_Q(int(spec.kind), np.asarray(spec.params), np.zeros(nd), u_init, float(dts.max()), q)
    s_max = float(np.sqrt(np.max(np.diag(q) / res**2)))
    kbuf = np.empty(2 * math.ceil(filt.truncate * s_max) + 8)

    mean = np.empty((T, nd))
    cov = np.empty((T, nd, nd))
    mean_p = np.empty((T, nd))
    cov_p = np.empty((T, nd, nd))
    tr_innov, tr_S, tr_nis, tr_ll, tr_acc = update_buffers(schedule, mm)
    status = np.zeros(3, dtype=np.int64)
    wbuf = np.empty(n_cells)
    u = u_init.copy()
    t_prev_io = np.array([t_start])
    rscale = _rscale(schedule, U)
    npar_buf = np.zeros((mm, NOISE_PARAMS))
    R_buf = np.zeros((mm, mm))
    start = time.perf_counter()
    k0 = 0
    block = int(block_epochs) if block_epochs is not None else _FIRST_BLOCK
    while k0 < T:
        k1 = min(T, k0 + max(1, block))
        w0 = time.perf_counter()
        _run(
            lp,
            A,
            B,
            lo,
            hi,
            nd,
            shape3,
            axes[0],
            axes[1],
            axes[2],
            res,
            float(filt.truncate),
            int(spec.kind),
            spec.params,  # read-only, as every compiled backend gets it (_runtime)
            u,
            np.asarray(schedule.ctrl_row, dtype=np.int64),
            ctrl_u,
            t_sched,
            t_prev_io,
            np.asarray(schedule.upd_ptr, dtype=np.int64),
            np.asarray(schedule.upd_sensor, dtype=np.int64),
            upd_z,
            tab["s_kind"],
            tab["s_par"],
            tab["s_dim"],
            tab["s_R"],
            s_gate,
            tab["n_kind"],
            tab["n_par"],
            tab["n_mean"],
            hbuf,
            llbuf,
            wbuf,
            kbuf,
            mean,
            cov,
            mean_p,
            cov_p,
            tr_innov,
            tr_S,
            tr_nis,
            tr_ll,
            tr_acc,
            status,
            k0,
            k1,
            rscale,
            npar_buf,
            R_buf,
            b_slot,
            b_mu,
            b_G,
            b_P,
            b_seen,
            b_var0,
            b_q,
            _BIAS_REG * res * res / 12.0,
        )
        if status[0] != _OK:
            break
        if block_epochs is None:  # aim at ~_BLOCK_S of wall time per block
            per = (time.perf_counter() - w0) / (k1 - k0)
            block = int(min(max(1.0, 2.0 * block), _BLOCK_S / max(per, 1e-9)))
        k0 = k1
        if on_progress is not None:
            on_progress(k0, T)
    runtime = time.perf_counter() - start
    if status[0] != _OK:
        _raise(status, schedule, names)
    floored = cell_covariance_floor(cov, res) | cell_covariance_floor(cov_p, res)
    events = tuple(
        RunEvent(
            "covariance_floor",
            float(t_sched[a]),
            int(a),
            f"covariance raised to one cell (resolution^2 / 12 per axis) on epochs {a}-{b} "
            f"({b - a + 1} epochs)",
        )
        for a, b in _runs(floored)
    )
    traces = sensor_traces(schedule, tr_innov, tr_S, tr_nis, tr_ll, tr_acc)
    log.debug("grid backend: %d cells, %d epochs in %.3f s", n_cells, T, runtime)
    return FilterResult(
        t=t_sched.copy(),
        mean=mean,
        cov=cov,
        mean_pred=mean_p,
        cov_pred=cov_p,
        cross=np.full((T, nd, nd), np.nan),
        traces=traces,
        n_skipped=dict(schedule.n_skipped),
        filter_name=type(filt).__name__,
        runtime_s=runtime,
        events=events,
    )


def _bias_slots(
    filt: GridFilter, model: Any, names: tuple[str, ...]
) -> tuple[NDArray[np.int64], list[tuple[Any, ...]]]:
    """Bias slot of each sensor (-1: none) under ``filt.bias_model``, and the slots' keys."""
    slot = np.full(len(names), -1, dtype=np.int64)
    keys: list[tuple[Any, ...]] = []
    if filt.bias_model is None:
        return slot, keys
    for i, nm in enumerate(names):
        key = range_bias_key(model.sensors[nm])
        if key is None:
            continue
        if key not in keys:
            keys.append(key)
        slot[i] = keys.index(key)
    return slot, keys


def _rscale(schedule: Any, U: int) -> Array:
    """``schedule.upd_rscale`` (U,) as float64 (all ones where the schedule has none).

    Raises
    ------
    DataError
        If it has another shape or a value that is not finite and > 0.
    """
    rs = getattr(schedule, "upd_rscale", None)
    if rs is None:
        return np.ones(U)
    a = np.ascontiguousarray(rs, dtype=np.float64)
    if a.shape != (U,):
        raise DataError(f"schedule.upd_rscale: expected shape ({U},), got {a.shape}")
    bad = np.flatnonzero(~(np.isfinite(a) & (a > 0.0)))
    if bad.size:
        j = int(bad[0])
        raise DataError(
            f"stream position {int(schedule.upd_pos[j])}: per-measurement variance scale "
            f"rscale={a[j]!r}; expected a finite value > 0"
        )
    return a


def _runs(mask: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """Consecutive True stretches of mask as (first, last) index pairs."""
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    d = np.diff(m)
    return list(
        zip(np.flatnonzero(d == 1).tolist(), (np.flatnonzero(d == -1) - 1).tolist(), strict=True)
    )


def _raise(status: NDArray[np.int64], schedule: Any, names: tuple[str, ...]) -> None:
    code, k, j = (int(v) for v in status)
    t = float(schedule.t[k])
    if code == _ERR_BIAS:
        raise NumericalError(
            f"epoch {k} (t={t:.6f} s): the range-bias update met a position covariance that "
            "is not positive definite"
        )
    if j < 0:
        pos = int(schedule.epoch_pos[k])
        raise NumericalError(
            f"stream position {pos} (prediction to t={t:.6f} s): all probability mass left "
            "the grid; enlarge the grid"
        )
    pos = int(schedule.upd_pos[j])
    s = int(schedule.upd_sensor[j])
    z = schedule.upd_z[j, : int(schedule.sensor_dims[s])]
    where = f"stream position {pos} (sensor {names[s]!r}, t={t:.6f} s)"
    if code == _ERR_BAD_LL:
        raise NumericalError(f"{where}: sensor logpdf is NaN or +inf on the grid")
    if code == _ERR_S_NOT_PD:
        raise NumericalError(f"{where}: innovation covariance S is not positive definite")
    raise NumericalError(
        f"{where}: measurement z={z.tolist()} has zero likelihood on every cell with "
        "probability; the grid cannot represent this posterior"
    )
