"""Compiled bootstrap particle filter over the one schedule (eq. 46-51).

The backend runs :class:`~roboloc.filters.particle.ParticleFilter` (bootstrap proposal,
``proposal=None``) for every motion and sensor with a compiled form, with the reference
filter's semantics:

* prediction (eq. 50) draws ``x_k ~ p(x_k | x_{k-1}, u, dt)`` exactly as the motion model's
  ``sample`` does: ``f + L eps`` with ``L L^T = Q`` for the additive-noise kinds (constant
  velocity, random walk: one Cholesky factor per epoch; constant turn rate: ``Q(x) + 1e-10 I``
  per particle), perturbed controls ``u + N(0, Sigma_u / dt)`` propagated through ``f`` for the
  unicycle / differential drive and the planar inertial kinds (plus ``sigma_pos`` position
  diffusion and bias random walks), appended random-walk states ``N(0, q dt)``; skipped at
  ``dt = 0``. The 3-D strapdown motion :class:`~roboloc.models.inertial3d.Inertial3D` with
  ``error_state=False`` (15 states, 9 without biases; alone or with appended random-walk
  states, :class:`~roboloc.models.augment.RangeBiasMotion` or a one-rate
  :class:`~roboloc.models.augment.BiasWalkMotion`) is recognised by type, before its
  ``compiled_spec`` (kind ``MOTION_INERTIAL3D``, the Gaussian backends' f / F / Q), and
  gets a particle-local kind: ``substeps`` sub-intervals ``h = dt / M``, each with its own
  accelerometer and gyro draw ``u + sigma / sqrt(h) eps`` propagated through ``f`` over h
  (mid-interval attitude, ``Log(R Exp(delta))`` with ``so3_log``'s branches, its quaternion
  route near a half turn included) and bias steps ``sigma_b sqrt(h) eps``, as
  ``Inertial3D.sample``. The error-state form (``error_state=True``) is not sampled here: it
  is the ESKF's;
* each update (eq. 51) adds ``log p(z | x_i) = sum_c noise_c.logpdf(z_c - h_c(x_i) +
  noise_c.mean)`` (the sensor's ``h`` from :mod:`._blocks`, the family's density from
  :mod:`._noise`: heavy-tailed Student-t, Gamma NLOS and two-component mixtures included) to
  the log weights; before it, the innovation ``z - E_w[h]``, ``S = Cov_w[h] + R`` and the NIS
  are formed with the previous weights, and a gated sensor whose NIS exceeds its threshold is
  rejected (the weights stay);
* after every accepted update the ESS ``1 / sum w^2`` is tested and, when ``ESS <
  ess_threshold N`` (always for ``ess_threshold = 1``), the set is resampled with the filter's
  resampler (:mod:`._random`); ``ess`` and ``resampled`` of the result follow the reference;
* the summary per epoch is the weighted mean and covariance, with a circular mean and wrapped
  deviations for the filter's ``angle_indices``.

Work is fused: one parallel pass per epoch moves every particle, evaluates all of the epoch's
updates and accumulates, per weight level, the sums that the decisions need (online
max-rescaled exponentials, so nothing underflows). Only a gate rejection or a resampling
between two updates of an epoch costs extra passes. The particles are cut into fixed blocks
with their own random streams keyed by (seed, block), and every reduction adds block partial
sums in block order, so a run is bit-identical for a seed whatever the thread count. Random
numbers are not numpy's: results agree with the reference filter statistically, not bit for
bit.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numba
import numpy as np
from numba import njit, prange
from numpy.typing import NDArray

from roboloc.core.belief import Gaussian, ParticleSet
from roboloc.core.result import FilterResult, RunEvent
from roboloc.core.schedule import numerical_error_at, sensor_traces, update_buffers
from roboloc.errors import ConfigError, DataError, NumericalError, ShapeError
from roboloc.filters.backends import _random
from roboloc.filters.backends._eskf_kernels import _log
from roboloc.filters.backends._fastexp import exp_minus
from roboloc.filters.backends._noise import noise_logpdf_row_scaled
from roboloc.filters.backends.gaussian import run_blocks
from roboloc.filters.particle import ParticleFilter, regularization_bandwidth
from roboloc.filters.robust import merge_events, reacquire_events
from roboloc.models import _blocks, _spec
from roboloc.models._blocks import cho_solve_vec, chol, wrap_angle
from roboloc.models.augment import BiasWalkMotion, RangeBiasMotion
from roboloc.models.inertial3d import Inertial3D
from roboloc.models.noise import NOISE_GAUSSIAN, NOISE_PARAMS, Gaussian1D

__all__ = ["handles", "run", "supports"]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

#: Motion kinds the sampler implements.
_SAMPLED_KINDS = (
    _spec.MOTION_CONSTANT_VELOCITY,
    _spec.MOTION_RANDOM_WALK,
    _spec.MOTION_UNICYCLE,
    _spec.MOTION_CONSTANT_TURN_RATE,
    _spec.MOTION_INERTIAL,
    _spec.MOTION_INERTIAL_BIAS,
)

_K_CV = _spec.MOTION_CONSTANT_VELOCITY
_K_RW = _spec.MOTION_RANDOM_WALK
_K_UNI = _spec.MOTION_UNICYCLE
_K_CTRV = _spec.MOTION_CONSTANT_TURN_RATE
_K_INS = _spec.MOTION_INERTIAL
_K_INSB = _spec.MOTION_INERTIAL_BIAS
_K_POS = _spec.SENSOR_POSITION
_K_RANGE = _spec.SENSOR_RANGE
_N_GAUSS = NOISE_GAUSSIAN
#: Particle-backend-local motion kind (not a ``_spec`` code: the Gaussian backends must not
#: see it; they take the model's own ``MOTION_INERTIAL3D``, which has no sampler):
#: :class:`~roboloc.models.inertial3d.Inertial3D` with ``error_state=False``, params
#: ``[n_base, aug_q, sigma_a, sigma_g, sigma_ba, sigma_bg, gravity, substeps, bias (0 / 1)]``.
_K_INS3 = -3

# The shared building blocks (compiled without reference counting in _blocks, so a call per
# particle with array arguments is cheap).
sensor_h = _blocks.sensor_h
motion_f = _blocks.motion_f
motion_Q = _blocks.motion_Q

#: roboloc.models.motion.LOGPDF_JITTER, added to the CTRV Q before its Cholesky (as sample).
_JITTER = 1e-10

# kernel status codes
_OK = 0
_ERR_ZERO_LIK = 1
_ERR_BAD_LL = 2
_ERR_BAD_X = 3

# per-epoch flags (bit set)
_F_COLLAPSE = 1  # every particle had zero likelihood for an update
_F_RECOVER = 2  # the set was broadened (divergence recovery)
_F_TEMPERED = 4  # an update was applied by progressive correction

#: Most stages of one progressive correction.
_PC_MAX = 16


# --------------------------------------------------------------------------------------------
# numerical helpers
# --------------------------------------------------------------------------------------------


@njit(cache=True)
def _psd_chol(A, L, k):
    """Lower factor L with L L^T = A[:k, :k] for a positive semi-definite A: columns whose
    pivot is not positive (relative to the diagonal scale) are set to zero."""
    scale = 0.0
    for i in range(k):
        if A[i, i] > scale:
            scale = A[i, i]
    tol = 1e-14 * scale
    for j in range(k):
        s = A[j, j]
        for p in range(j):
            s -= L[j, p] * L[j, p]
        if s > tol:
            d = math.sqrt(s)
            L[j, j] = d
            for i in range(j + 1, k):
                t = A[i, j]
                for p in range(j):
                    t -= L[i, p] * L[j, p]
                L[i, j] = t / d
        else:
            for i in range(j, k):
                L[i, j] = 0.0
        for i in range(j):
            L[i, j] = 0.0


@njit(cache=True)
def _solve_spd(S, b, out, tmpL, m):
    """out = S^-1 b for a small SPD S (m, m) by Cholesky; returns False if S is not PD."""
    if not chol(S, tmpL, m):
        return False
    cho_solve_vec(tmpL, b, out, m)
    return True


# --------------------------------------------------------------------------------------------
# the per-particle pieces
# --------------------------------------------------------------------------------------------


def _n_draws(kind: int, params: Array, n: int) -> int:
    """Number of standard normals one particle's motion draw uses."""
    nb = int(params[0])
    aug = n - nb if params[1] > 0.0 else 0
    if kind == _K_INS3:  # the sub-step draws are taken inline (see _ins3_sample)
        return aug
    if kind in (_K_CV, _K_RW, _K_CTRV):
        return n
    if kind == _K_UNI:
        return 2 + (2 if params[8] > 0.0 else 0) + aug
    return 3 + (3 if kind == _K_INSB else 0) + aug


# --------------------------------------------------------------------------------------------
# the 3-D strapdown inertial motion (Inertial3D, error_state=False)
# --------------------------------------------------------------------------------------------


@njit(cache=True, inline="always")
def _exp3(v0, v1, v2, S, k):
    """S[k] = Exp(v) (Rodrigues, ``[v]x^2 = v v^T - |v|^2 I``) with the reference's
    small-angle series below 1e-4 rad."""
    t2 = v0 * v0 + v1 * v1 + v2 * v2
    t = math.sqrt(t2)
    if t < 1e-4:
        a = 1.0 - t2 / 6.0
        c = 0.5 - t2 / 24.0
    else:
        a = math.sin(t) / t
        c = (1.0 - math.cos(t)) / t2
    S[k, 0, 0] = 1.0 - c * (v1 * v1 + v2 * v2)
    S[k, 0, 1] = -a * v2 + c * v0 * v1
    S[k, 0, 2] = a * v1 + c * v0 * v2
    S[k, 1, 0] = a * v2 + c * v0 * v1
    S[k, 1, 1] = 1.0 - c * (v0 * v0 + v2 * v2)
    S[k, 1, 2] = -a * v0 + c * v1 * v2
    S[k, 2, 0] = -a * v1 + c * v0 * v2
    S[k, 2, 1] = a * v0 + c * v1 * v2
    S[k, 2, 2] = 1.0 - c * (v0 * v0 + v1 * v1)


@njit(cache=True, inline="always")
def _mm3s(S, a, b, c):
    """S[c] = S[a] @ S[b] (c distinct from a and b)."""
    for i in range(3):
        for j in range(3):
            s = 0.0
            for p in range(3):
                s += S[a, i, p] * S[b, p, j]
            S[c, i, j] = s


@njit(cache=True)
def _log3s(S, k, out, o):
    """out[o:o+3] = Log(S[k]), ``|phi| <= pi``: ``so3_log``'s quaternion route (the ESKF
    kernels' ``_log``)."""
    _log(S[k], out[o : o + 3])


@njit(cache=True)
def _ins3_step(g, bias, x, u, h, out, S):
    """One ``Inertial3D.f`` step over h with the attitude carried as a matrix: ``S[0] = R``
    on entry (``Exp(phi)``), ``R' = R Exp(delta)`` on exit; writes p', v' and copies the
    states from 9 on (biases, appended random walks) into ``out`` (which may be ``x``); the
    rotation-vector entries of ``out`` are left alone. ``S`` (5, 3, 3) scratch."""
    n = x.shape[0]
    ba0 = ba1 = ba2 = bg0 = bg1 = bg2 = 0.0
    if bias:
        ba0 = x[9]
        ba1 = x[10]
        ba2 = x[11]
        bg0 = x[12]
        bg1 = x[13]
        bg2 = x[14]
    d0 = (u[3] - bg0) * h
    d1 = (u[4] - bg1) * h
    d2 = (u[5] - bg2) * h
    _exp3(0.5 * d0, 0.5 * d1, 0.5 * d2, S, 1)  # Exp(delta / 2)
    _mm3s(S, 0, 1, 3)  # mid-interval attitude R Exp(delta / 2)
    _mm3s(S, 3, 1, 4)  # R' = R Exp(delta / 2)^2 = R Exp(delta)
    w0 = u[0] - ba0
    w1 = u[1] - ba1
    w2 = u[2] - ba2
    a0 = S[3, 0, 0] * w0 + S[3, 0, 1] * w1 + S[3, 0, 2] * w2
    a1 = S[3, 1, 0] * w0 + S[3, 1, 1] * w1 + S[3, 1, 2] * w2
    a2 = S[3, 2, 0] * w0 + S[3, 2, 1] * w1 + S[3, 2, 2] * w2 - g
    hh = 0.5 * h * h
    out[0] = x[0] + x[3] * h + hh * a0
    out[1] = x[1] + x[4] * h + hh * a1
    out[2] = x[2] + x[5] * h + hh * a2
    out[3] = x[3] + a0 * h
    out[4] = x[4] + a1 * h
    out[5] = x[5] + a2 * h
    for i in range(9, n):
        out[i] = x[i]
    for i in range(3):
        for j in range(3):
            S[0, i, j] = S[4, i, j]


@njit(cache=True)
def _ins3_f(g, bias, x, u, h, out, S):
    """out = ``Inertial3D.f(x, u, h)`` (error_state=False; module docstring of
    :mod:`roboloc.models.inertial3d`): mid-interval attitude ``R Exp(delta / 2)`` for the
    specific force, ``phi' = Log(R Exp(delta))`` (``so3_log``'s branches), gravity
    ``(0, 0, -g)``; states from 9 on (biases, appended random walks) are copied. ``out`` may
    be ``x``; ``S`` (5, 3, 3) scratch."""
    _exp3(x[6], x[7], x[8], S, 0)
    _ins3_step(g, bias, x, u, h, out, S)
    _log3s(S, 0, out, 6)


@njit(cache=True)
def _ins3_sample(mp, xin, u, uu, dt, out, S, st, b, zx, zr):
    """out = one ``Inertial3D.sample`` draw over dt > 0 (appended random walks excluded):
    ``M = mp[7]`` sub-intervals ``h = dt / M``, each with its own accelerometer and gyro
    white-noise draw ``u + sigma / sqrt(h) eps`` through ``f`` over h, then (``mp[8] > 0``)
    bias random-walk steps ``sigma_b sqrt(h) eps``.

    The attitude crosses the sub-steps as a rotation matrix (``Exp`` once before the first,
    ``Log`` once after the last): the reference's ``Log`` / ``Exp`` round trip between two
    sub-steps returns the same rotation (its rotation vector is only re-charted to
    ``|phi| <= pi``), so the draw is the same one, up to rounding."""
    n = xin.shape[0]
    for i in range(n):
        out[i] = xin[i]
    M = int(mp[7])
    h = dt / M
    sh = math.sqrt(h)
    sa = mp[2] / sh
    sg = mp[3] / sh
    wa = mp[4] * sh
    wg = mp[5] * sh
    bias = mp[8] > 0.0
    _exp3(xin[6], xin[7], xin[8], S, 0)
    for _ in range(M):
        for a in range(3):
            uu[a] = u[a] + sa * _random.normal(st, b, zx, zr)
        for a in range(3):
            uu[3 + a] = u[3 + a] + sg * _random.normal(st, b, zx, zr)
        _ins3_step(mp[6], bias, out, uu, h, out, S)
        if bias:
            for a in range(3):
                out[9 + a] += wa * _random.normal(st, b, zx, zr)
            for a in range(3):
                out[12 + a] += wg * _random.normal(st, b, zx, zr)
    _log3s(S, 0, out, 6)


@njit(cache=True, inline="always")
def _add_lower_at(L, eps, o, out, n):
    """out += L eps[o : o + n] for a lower-triangular L (n, n)."""
    for i in range(n):
        acc = 0.0
        for j in range(i + 1):
            acc += L[i, j] * eps[o + j]
        out[i] += acc


@njit(cache=True, inline="always")
def _add_lower(L, eps, out, n):
    """out += L eps for a lower-triangular L (n, n)."""
    _add_lower_at(L, eps, 0, out, n)


@njit(cache=True, inline="always")
def _sample(mkind, mp, xin, u, uu, dt, sq, Lq, Qb, Lb, S3, eps, nd, out, st, b, zx, zr):
    """out = one draw of x_k ~ p(. | xin, u, dt) (the motion model's ``sample``), dt > 0, for
    the kinds other than constant velocity / random walk (whose draws :func:`_pass` makes a
    block at a time: f + L eps with the epoch's factor ``Lq`` of Q).

    ``sq`` = sqrt(dt); ``nd``
    standard normals are drawn into ``eps`` first; ``uu``, ``Qb``, ``Lb``, ``S3`` (5, 3, 3)
    are scratch.
    """
    n = xin.shape[0]
    nb = int(mp[0])
    for i in range(nd):
        eps[i] = _random.normal(st, b, zx, zr)
    if mkind == _K_INS3:
        # b as int64 from every caller (a prange index is uint64): one compile, not two
        _ins3_sample(mp, xin, u, uu, dt, out, S3, st, np.int64(b), zx, zr)
        if mp[1] > 0.0:
            sw = math.sqrt(mp[1] * dt)
            for i in range(nb, n):
                out[i] += sw * eps[i - nb]
        return
    if mkind == _K_CTRV:
        motion_f(mkind, mp, xin, u, dt, out)
        motion_Q(mkind, mp, xin, u, dt, Qb)
        for i in range(nb):
            Qb[i, i] += _JITTER
        _psd_chol(Qb, Lb, n)
        _add_lower(Lb, eps, out, n)
        out[2] = wrap_angle(out[2])
        return
    # control-perturbing kinds: u + N(0, Sigma_u / dt) held over the step, through f
    k = u.shape[0]
    for i in range(k):
        uu[i] = u[i]
    e = 0
    if mkind == _K_UNI:
        uu[0] += mp[6] / sq * eps[0]
        uu[1] += mp[7] / sq * eps[1]
        e = 2
        motion_f(mkind, mp, xin, uu, dt, out)
        if mp[8] > 0.0:
            sp = mp[8] * sq
            out[0] += sp * eps[2]
            out[1] += sp * eps[3]
            e = 4
    else:  # inertial kinds: sd = sigma^2 / rate per control
        for a in range(3):
            uu[a] += math.sqrt(mp[2 + a] / dt) * eps[a]
        e = 3
        motion_f(mkind, mp, xin, uu, dt, out)
        if mkind == _K_INSB:
            for a in range(3):
                out[5 + a] += math.sqrt(mp[5 + a] * dt) * eps[3 + a]
            e = 6
    if mp[1] > 0.0:
        sw = math.sqrt(mp[1] * dt)
        for i in range(nb, n):
            out[i] += sw * eps[e]
            e += 1


# --------------------------------------------------------------------------------------------
# the fused pass
# --------------------------------------------------------------------------------------------


@njit(cache=True, inline="always")
def _level_sums(row, nb, e, out):
    """Sums of one weight level of a block: ``out[0] = mx = max(row)``, ``out[1] = sum e``,
    ``out[2] = sum e^2`` with ``e = exp(row - mx)`` written to ``e`` (0 for ``-inf``); returns
    False (and zero sums) if every log weight is ``-inf``."""
    mx = -math.inf
    for i in range(nb):
        if row[i] > mx:
            mx = row[i]
    out[0] = mx
    if mx == -math.inf:
        out[1] = 0.0
        out[2] = 0.0
        for i in range(nb):
            e[i] = 0.0
        return False
    exp_minus(row[:nb], mx, e[:nb])
    s1 = 0.0
    s2 = 0.0
    for i in range(nb):
        ei = e[i]
        s1 += ei
        s2 += ei * ei
    out[1] = s1
    out[2] = s2
    return True


@njit(cache=True, inline="always")
def _weighted_sum(e, a, nb):
    s = 0.0
    for i in range(nb):
        s += e[i] * a[i]
    return s


@njit(cache=True, inline="always")
def _weighted_sum2(e, a, c, nb):
    s = 0.0
    for i in range(nb):
        s += e[i] * a[i] * c[i]
    return s


@njit(cache=True, inline="always")
def _range_gauss(
    c0, c1, c2, cb, nb, a0, a1, a2, z3, zc, off, biased, ze, zm, gb, gi, gc, tw, lo, hi, hrow
):
    """The Gaussian range update of a block from its state columns: ``h = |p - a| + off (+
    bias)`` into ``hrow``, ``hi = lo + tw log N(ze - h + zm; gb, 1 / gi^2)`` with the
    arithmetic of ``sensor_h`` and ``noise_logpdf_row_scaled`` in the same order; returns
    True if a log density is NaN or +inf. Branch-free loops over contiguous columns, which
    the compiler vectorises (sqrt included)."""
    bad = False
    if biased:
        for i in range(nb):
            dx = c0[i] - a0
            dy = c1[i] - a1
            dz = c2[i] - a2 if z3 else zc
            h = math.sqrt(dx * dx + dy * dy + dz * dz) + off
            h = h + cb[i]
            r = ((ze - h + zm) - gb) * gi
            ll = (-0.5 * r * r + gc) * tw
            bad |= (ll != ll) | (ll == math.inf)
            hi[i] = lo[i] + ll
            hrow[i] = h
    else:
        for i in range(nb):
            dx = c0[i] - a0
            dy = c1[i] - a1
            dz = c2[i] - a2 if z3 else zc
            h = math.sqrt(dx * dx + dy * dy + dz * dz) + off
            r = ((ze - h + zm) - gb) * gi
            ll = (-0.5 * r * r + gc) * tw
            bad |= (ll != ll) | (ll == math.inf)
            hi[i] = lo[i] + ll
            hrow[i] = h
    return bad


@njit(cache=True, inline="always")
def _x_moments(xc, nb, ecol, dcol, is_ang, shift, out, ox1, ox2, osn, ocs):
    """The e-weighted moments of ``d = x - shift`` (wrapped for angles) over a block's state
    columns ``xc`` (n, >= nb) into ``out``, and of sin / cos of the angles."""
    n = xc.shape[0]
    for r in range(n):
        dr = dcol[r]
        sh = shift[r]
        xr = xc[r]
        if is_ang[r]:
            ssn = 0.0
            scs = 0.0
            for i in range(nb):
                v = xr[i]
                dr[i] = wrap_angle(v - sh)
                ei = ecol[i]
                ssn += ei * math.sin(v)
                scs += ei * math.cos(v)
            out[osn + r] = ssn
            out[ocs + r] = scs
        else:
            for i in range(nb):
                dr[i] = xr[i] - sh
    for r in range(n):
        out[ox1 + r] = _weighted_sum(ecol, dcol[r], nb)
        for q in range(r + 1):
            out[ox2 + r * n + q] = _weighted_sum2(ecol, dcol[r], dcol[q], nb)


@njit(cache=True, parallel=True)
def _end_moments(x, row, L, is_ang, shift, mm, bounds, blk):
    """The state moments of weight level L (log weights ``row``) into ``blk[b, L]``, after a
    :func:`_pass` that left them out: the exponentials ``exp(lw - mx)`` with the block's
    maximum of that pass, so the sums are those the pass would have made, bit for bit."""
    nB = bounds.shape[0] - 1
    n = x.shape[1]
    ox1 = 3 + mm + mm * mm
    ox2 = ox1 + n
    osn = ox2 + n * n
    ocs = osn + n
    for b in prange(nB):
        out = blk[b, L]
        mx = out[0]
        if mx == -math.inf:
            continue
        i0 = bounds[b]
        nb = bounds[b + 1] - i0
        ecol = np.empty(nb)
        dcol = np.empty((n, nb))
        xc = np.empty((n, nb))
        for i in range(nb):
            for r in range(n):
                xc[r, i] = x[i0 + i, r]
        exp_minus(row[i0 : i0 + nb], mx, ecol)
        _x_moments(xc, nb, ecol, dcol, is_ang, shift, out, ox1, ox2, osn, ocs)


@njit(cache=True, parallel=True)
def _pass(
    x,
    lw_in,
    lw_out,
    uniform,
    predict,
    mkind,
    mp_g,
    nd,
    u_g,
    dt,
    Lq,
    U,
    nU,
    r0,
    want0,
    want_end,
    upd_sensor,
    upd_z,
    upd_tw,
    upd_rs,
    s_kind,
    s_par,
    s_dim,
    n_kind,
    n_par,
    n_mean,
    is_ang,
    shift,
    mm,
    st,
    zx,
    zr,
    bounds,
    levs,
    blk,
    err,
):
    """One parallel pass over the particles (see the module docstring).

    Optionally moves every particle (``predict``), then applies the updates ``U[:nU]`` (global
    update indices) to the log weights ``lw_in`` (ignored, taken as 0, when ``uniform``) and
    writes the result to ``lw_out``; the log weights of every level L = 0 .. nU (L = after the
    first L updates) are kept in ``levs[L]``. For every weight level L = r0 .. nU block b
    writes into ``blk[b, L]``: the maximum ``mx`` of the block's log weights, ``sum e``,
    ``sum e^2`` with ``e = exp(lw - mx)``, the e-weighted first and second moments of ``h`` of
    update ``U[L]`` (L < nU), and at L = r0 (if ``want0``) and L = nU (if ``want_end``; else
    :func:`_end_moments` adds them when the driver needs them) the e-weighted moments of
    ``d = x - shift`` (wrapped for angles) and of sin / cos of the angles.
    ``err[b] = (code, particle, update)`` flags a non-finite particle or log density.

    Within a block (L1 / L2 resident) the work is done in column passes: the particles are
    moved, then each update's log densities are added level by level into ``levs[L]`` (the
    update's parameters looked up once per block), keeping ``h`` per particle; then each
    level's exponentials and weighted sums are plain loops over contiguous columns.
    """
    nB = bounds.shape[0] - 1
    n = x.shape[1]
    W = blk.shape[2]
    oh1 = 3
    oh2 = oh1 + mm
    ox1 = oh2 + mm * mm
    ox2 = ox1 + n
    osn = ox2 + n * n
    ocs = osn + n
    sq = math.sqrt(dt) if dt > 0.0 else 0.0
    nH = max(nU - r0, 1)
    for b in prange(nB):
        # block-local copies: slicing shared arrays per particle would contend on their
        # reference counts across threads
        mp = mp_g.copy()
        u = u_g.copy()
        sp = s_par.copy()
        i0 = bounds[b]
        i1 = bounds[b + 1]
        nb = i1 - i0
        hcol = np.empty((nH, mm, nb))
        ecol = np.empty(nb)
        dcol = np.empty((n, nb))
        xc = np.empty((n, nb))  # the block's state columns (after the move)
        hscr = np.empty(nb)
        xin = np.empty(n)
        xi = np.empty(n)
        uu = np.empty(u.shape[0])
        Qb = np.zeros((n, n))
        Lb = np.zeros((n, n))
        S3 = np.empty((5, 3, 3))
        eps = np.empty(n + 8)
        hb = np.empty(mm)
        acc = np.empty(3)
        err[b, 0] = 0
        if predict:
            additive = mkind in (_K_CV, _K_RW)
            if additive:
                # the common case: the block's normals drawn at once, in the order the
                # per-particle sampler draws them (n per particle), then f + L eps
                epsb = np.empty(nb * n)
                _random.normals_into(st, b, epsb, zx, zr)
            for i in range(i0, i1):
                for r in range(n):
                    xin[r] = x[i, r]
                if additive:
                    motion_f(mkind, mp, xin, u, dt, xi)
                    _add_lower_at(Lq, epsb, (i - i0) * n, xi, n)
                else:
                    _sample(
                        mkind, mp, xin, u, uu, dt, sq, Lq, Qb, Lb, S3, eps, nd, xi, st, b, zx, zr
                    )
                ok = True
                for r in range(n):
                    v = xi[r]
                    if v - v != 0.0:  # NaN or inf
                        ok = False
                    x[i, r] = v
                    xc[r, i - i0] = v
                if not ok and err[b, 0] == 0:
                    err[b, 0] = _ERR_BAD_X
                    err[b, 1] = i
                    err[b, 2] = -1
        else:
            for i in range(nb):
                for r in range(n):
                    xc[r, i] = x[i0 + i, r]
        l0 = levs[0, i0:i1]
        if uniform:
            for i in range(nb):
                l0[i] = 0.0
        else:
            for i in range(nb):
                l0[i] = lw_in[i0 + i]
        for L in range(nU):
            j = U[L]
            s = upd_sensor[j]
            kind = s_kind[s]
            pS = sp[s]
            mj = s_dim[s]
            sc = math.sqrt(upd_rs[j])
            tw = upd_tw[j]
            keep = r0 <= L
            lo = levs[L, i0:i1]
            hi = levs[L + 1, i0:i1]
            if kind == _K_RANGE and n_kind[s, 0] == _N_GAUSS and sc == 1.0:
                # the common case, with the arithmetic of sensor_h (range) and the Gaussian
                # log density in the same order, without a call per particle
                a0 = pS[0]
                a1 = pS[1]
                a2 = pS[2]
                alen = int(pS[3])
                dims = int(pS[4])
                th = pS[5]
                off = pS[6]
                bi = int(pS[7])
                ze = upd_z[j, 0]
                zm = n_mean[s, 0]
                row = s * mm
                gb = n_par[row, 0]
                gi = n_par[row, 1]
                gc = n_par[row, 2]
                z3 = alen == dims and dims == 3
                zc = 0.0 if alen == dims else th - a2
                c2 = xc[2] if z3 else xc[0]
                cb = xc[bi] if bi >= 0 else xc[0]
                hrow = hcol[L - r0, 0] if keep else hscr
                bad = _range_gauss(
                    xc[0], xc[1], c2, cb, nb, a0, a1, a2, z3, zc, off, bi >= 0,
                    ze, zm, gb, gi, gc, tw, lo, hi, hrow,
                )  # fmt: skip
                if bad and err[b, 0] == 0:
                    for i in range(nb):
                        v = hi[i] - lo[i]
                        if v != v or v == math.inf:
                            err[b, 0] = _ERR_BAD_LL
                            err[b, 1] = i0 + i
                            err[b, 2] = j
                            break
                continue
            for i in range(nb):
                for r in range(n):
                    xi[r] = x[i0 + i, r]
                sensor_h(kind, pS, xi, hb)
                ll = 0.0
                for q in range(mj):
                    ll += noise_logpdf_row_scaled(
                        n_kind[s, q],
                        n_par,
                        s * mm + q,
                        upd_z[j, q] - hb[q] + n_mean[s, q],
                        sc,
                    )
                ll *= tw
                if (ll != ll or ll == math.inf) and err[b, 0] == 0:
                    err[b, 0] = _ERR_BAD_LL
                    err[b, 1] = i0 + i
                    err[b, 2] = j
                hi[i] = lo[i] + ll
                if keep:
                    for q in range(mj):
                        hcol[L - r0, q, i] = hb[q]
        for L in range(r0, nU + 1):
            out = blk[b, L]
            for w in range(W):
                out[w] = 0.0
            alive = _level_sums(levs[L, i0:i1], nb, ecol, acc)
            out[0] = acc[0]
            out[1] = acc[1]
            out[2] = acc[2]
            if not alive:
                continue
            if nU > L:
                mj = s_dim[upd_sensor[U[L]]]
                hL = hcol[L - r0]
                for p in range(mj):
                    out[oh1 + p] = _weighted_sum(ecol, hL[p], nb)
                    for q in range(p + 1):
                        v = _weighted_sum2(ecol, hL[p], hL[q], nb)
                        out[oh2 + p * mm + q] = v
                        out[oh2 + q * mm + p] = v
            if (want_end and nU == L) or (want0 and r0 == L):
                _x_moments(xc, nb, ecol, dcol, is_ang, shift, out, ox1, ox2, osn, ocs)
        ln = levs[nU, i0:i1]
        for i in range(nb):
            lw_out[i0 + i] = ln[i]


# --------------------------------------------------------------------------------------------
# regularisation after resampling (Musso, Oudjane and Le Gland 2001)
# --------------------------------------------------------------------------------------------


@njit(cache=True, parallel=True)
def _reg_sums(x, is_ang, ref, bounds, part):
    """Per block: sum of d = x - ref (wrapped for angles) and of d d^T (lower triangle)."""
    nB = bounds.shape[0] - 1
    n = x.shape[1]
    for b in prange(nB):
        d = np.empty(n)
        acc = np.zeros(n + n * n)
        for i in range(bounds[b], bounds[b + 1]):
            for r in range(n):
                v = x[i, r] - ref[r]
                d[r] = wrap_angle(v) if is_ang[r] else v
            for r in range(n):
                acc[r] += d[r]
                for q in range(r + 1):
                    acc[n + r * n + q] += d[r] * d[q]
        for w in range(n + n * n):
            part[b, w] = acc[w]


@njit(cache=True, parallel=True)
def _reg_move(x, is_ang, ref, dbar, a, hL, st, zx, zr, bounds):
    """x_i <- ref + dbar + a (d_i - dbar) + hL eps_i (the moment-keeping kernel jitter)."""
    nB = bounds.shape[0] - 1
    n = x.shape[1]
    for b in prange(nB):
        d = np.empty(n)
        eps = np.empty(n)
        for i in range(bounds[b], bounds[b + 1]):
            for r in range(n):
                v = x[i, r] - ref[r]
                d[r] = wrap_angle(v) if is_ang[r] else v
                eps[r] = _random.normal(st, b, zx, zr)
            for r in range(n):
                acc = 0.0
                for q in range(r + 1):
                    acc += hL[r, q] * eps[q]
                v = ref[r] + dbar[r] + a * (d[r] - dbar[r]) + acc
                x[i, r] = wrap_angle(v) if is_ang[r] else v


@njit(cache=True, parallel=True)
def _reinit_at(x, z, R, m, st, zx, zr, bounds):
    """x_i[:m] <- z + 3 sqrt(R_rr) eps (independent per axis): restart at a position fix."""
    nB = bounds.shape[0] - 1
    for b in prange(nB):
        for i in range(bounds[b], bounds[b + 1]):
            for r in range(m):
                x[i, r] = z[r] + 3.0 * math.sqrt(R[r, r]) * _random.normal(st, b, zx, zr)


@njit(cache=True, parallel=True)
def _broaden(x, sd, is_ang, st, zx, zr, bounds):
    """x_i += sd * eps_i (independent normals per entry with sd > 0, angles wrapped):
    divergence recovery."""
    nB = bounds.shape[0] - 1
    n = x.shape[1]
    for b in prange(nB):
        for i in range(bounds[b], bounds[b + 1]):
            for r in range(n):
                if sd[r] > 0.0:
                    v = x[i, r] + sd[r] * _random.normal(st, b, zx, zr)
                    x[i, r] = wrap_angle(v) if is_ang[r] else v


@njit(cache=True, parallel=True)
def _jump(x, b, prob, sd, st, zx, zr, bounds):
    """x_ib += sd * eps_i for the particles i whose uniform draw is below ``prob`` (the bias
    jumps of :class:`~roboloc.filters.robust.BiasJump`)."""
    nB = bounds.shape[0] - 1
    for blk in prange(nB):
        for i in range(bounds[blk], bounds[blk + 1]):
            if _random.uniform(st, blk) < prob:
                x[i, b] += sd * _random.normal(st, blk, zx, zr)


@njit(cache=True)
def _regularize(x, is_ang, h, st, zx, zr, bounds, part, ref, dbar, C, hL):
    """Jitter an equally weighted set with the kernel N(., h^2 C), mean and covariance kept
    (``a = sqrt(1 - h^2)``); block sums are added in block order (thread-count free)."""
    N = x.shape[0]
    n = x.shape[1]
    nB = bounds.shape[0] - 1
    if N < 2 or h <= 0.0:
        return
    for r in range(n):
        ref[r] = x[0, r]
    _reg_sums(x, is_ang, ref, bounds, part)
    for r in range(n):
        s = 0.0
        for b in range(nB):
            s += part[b, r]
        dbar[r] = s / N
    for r in range(n):
        for q in range(r + 1):
            s = 0.0
            for b in range(nB):
                s += part[b, n + r * n + q]
            v = s / N - dbar[r] * dbar[q]
            C[r, q] = v
            C[q, r] = v
    _psd_chol(C, hL, n)
    for r in range(n):
        for q in range(n):
            hL[r, q] *= h
    a = math.sqrt(max(1.0 - h * h, 0.0))
    _reg_move(x, is_ang, ref, dbar, a, hL, st, zx, zr, bounds)


# --------------------------------------------------------------------------------------------
# the run driver (serial over epochs)
# --------------------------------------------------------------------------------------------


@njit(cache=True)
def _combine(blk, L, out):
    """Block partial sums of level L added in block order, rescaled to the global maximum."""
    nB = blk.shape[0]
    W = blk.shape[2]
    gm = -math.inf
    for b in range(nB):
        if blk[b, L, 0] > gm:
            gm = blk[b, L, 0]
    out[0] = gm
    for w in range(1, W):
        out[w] = 0.0
    if gm == -math.inf:
        return
    for b in range(nB):
        mb = blk[b, L, 0]
        if mb == -math.inf:
            continue
        f = math.exp(mb - gm)
        out[1] += f * blk[b, L, 1]
        out[2] += f * f * blk[b, L, 2]
        for w in range(3, W):
            out[w] += f * blk[b, L, w]


@njit(cache=True)
def _summary(tot, n, mm, is_ang, shift, mean, cov):
    """Weighted mean and covariance from combined level sums (circular for angles)."""
    ox1 = 3 + mm + mm * mm
    ox2 = ox1 + n
    osn = ox2 + n * n
    ocs = osn + n
    s1 = tot[1]
    md = np.empty(n)
    cc = np.empty(n)
    for r in range(n):
        md[r] = tot[ox1 + r] / s1
        if is_ang[r]:
            mc = math.atan2(tot[osn + r] / s1, tot[ocs + r] / s1)
            mean[r] = mc
            cc[r] = wrap_angle(mc - shift[r])
        else:
            mean[r] = shift[r] + md[r]
            cc[r] = md[r]
    for r in range(n):
        for q in range(r + 1):
            v = tot[ox2 + r * n + q] / s1 - cc[r] * md[q] - md[r] * cc[q] + cc[r] * cc[q]
            cov[r, q] = v
            cov[q, r] = v


@njit(cache=True)
def _run(
    k0,
    k1,
    x,
    xr,
    lw_a,
    lw_b,
    ist,
    fst,
    u,
    t,
    mkind,
    mp,
    nd,
    ctrl_row,
    ctrl_u,
    upd_ptr,
    upd_sensor,
    upd_z,
    upd_tw,
    upd_rs,
    s_kind,
    s_par,
    s_dim,
    s_R,
    s_gate,
    n_kind,
    n_par,
    n_mean,
    is_ang,
    shift,
    mm,
    thr,
    rcode,
    h_reg,
    rec_after,
    rec_sd,
    rq_after,
    rq_var,
    sbias,
    rq_cnt,
    rq_out,
    jp_prob,
    jp_sd,
    pc_thr,
    flags,
    st,
    zx,
    zr,
    bounds,
    mean,
    cov,
    mean_p,
    cov_p,
    ess,
    resampled,
    tr_innov,
    tr_S,
    tr_nis,
    tr_ll,
    tr_acc,
    status,
):
    """Filter the epochs ``k0 .. k1 - 1`` of the schedule; outputs are written in place.

    The filter state that crosses epochs lives in the caller's arrays, so consecutive calls
    over ``[0, a), [a, b), ...`` give the numbers of one call over ``[0, T)``, bit for bit:
    the particle buffers ``x`` / ``xr`` and log-weight buffers ``lw_a`` / ``lw_b``, ``ist =
    (current particle buffer, weights uniform, current weight buffer, rejected-in-a-row
    count, speculation depth)``, ``fst = (previous epoch time,)``, the held control ``u``,
    ``shift`` (the previous mean), the stage weights ``upd_tw``, the random streams ``st`` and
    the bias re-acquisition counts ``rq_cnt (n,)``.
    ``status = (code, epoch, update, particle)``; code 0 on success.

    Each epoch runs passes of :func:`_pass` over the pending updates ``P``: a pass applies
    the first ``nE`` of them (at most the speculation depth ``ist[4]``, which follows how many
    updates the last passes got through before an event) and records their level sums; the
    decisions (gate, zero likelihood, ESS test, progressive correction) are then taken update
    by update on those sums. What a pass applied without an event is committed; an event
    re-decides from the level before it. How far a pass speculates changes only the work,
    never the numbers.
    """
    N = x.shape[0]
    n = x.shape[1]
    nB = bounds.shape[0] - 1
    W = 3 + mm + mm * mm + n + n * n + 2 * n
    Jmax = 1
    for k in range(k0, k1):
        if upd_ptr[k + 1] - upd_ptr[k] > Jmax:
            Jmax = upd_ptr[k + 1] - upd_ptr[k]
    Lcap = Jmax + (2 * _PC_MAX if pc_thr > 0.0 else 0) + 1
    blk = np.empty((nB, Lcap, W))
    levs = np.empty((Lcap, N))
    tot = np.empty((Lcap, W))
    err = np.zeros((nB, 3), dtype=np.int64)
    Pcap = Lcap - 1
    P = np.empty(Pcap, dtype=np.int64)
    Pc = np.empty(Pcap, dtype=np.int64)
    lw_c = np.empty(N)
    k_u = u.shape[0]
    Q = np.zeros((n, n))
    Lq = np.zeros((n, n))
    zero = np.zeros(n)
    anc = np.empty(N, dtype=np.int64)
    cw = np.empty(N)
    off = np.empty(nB + 1)
    innov = np.empty(mm)
    Sm = np.empty((mm, mm))
    sol = np.empty(mm)
    tmpL = np.zeros((mm, mm))
    rg_part = np.empty((nB, n + n * n))
    rg_ref = np.empty(n)
    rg_dbar = np.empty(n)
    rg_C = np.zeros((n, n))
    rg_L = np.zeros((n, n))
    rq_add = np.zeros(n)
    rq_sdv = np.zeros(n)
    cur = ist[0]
    uniform = ist[1] != 0
    swp = ist[2]
    if swp != 0:
        lw_a, lw_b = lw_b, lw_a
    n_rej = ist[3]
    depth = max(ist[4], 1)
    t_prev = fst[0]
    for k in range(k0, k1):
        dt = t[k] - t_prev
        predict = dt > 0.0
        if predict and (mkind in (_K_CV, _K_RW)):
            motion_Q(mkind, mp, zero, u, dt, Q)
            _psd_chol(Q, Lq, n)
        j0 = upd_ptr[k]
        nP = upd_ptr[k + 1] - j0
        for q in range(nP):
            P[q] = j0 + q
        # r0 / want0 start as int64 / bool values, not as the literals 0 / True: a literal
        # argument made numba compile the large parallel _pass twice (Literal[int](0) and
        # int64; about 50 s of a cold start)
        r0 = j0 - j0
        want0 = r0 == 0
        any_acc = False
        any_res = False
        ess_last = math.nan
        rec_done = False
        # updates committed since the base (epoch start or last resampling), kept for a
        # recovery, which re-decides them on the broadened set from the base weights
        nC = 0
        base_uniform = uniform
        while True:
            xs = x if cur == 0 else xr
            nE = min(nP, max(depth, r0 + 1))
            _pass(
                xs,
                lw_a,
                lw_b,
                uniform,
                predict,
                mkind,
                mp,
                nd,
                u,
                dt,
                Lq,
                P,
                nE,
                r0,
                want0,
                nE == 0,
                upd_sensor,
                upd_z,
                upd_tw,
                upd_rs,
                s_kind,
                s_par,
                s_dim,
                n_kind,
                n_par,
                n_mean,
                is_ang,
                shift,
                mm,
                st,
                zx,
                zr,
                bounds,
                levs,
                blk,
                err,
            )
            for b in range(nB):
                if err[b, 0] != 0:
                    status[0] = err[b, 0]
                    status[1] = k
                    status[2] = err[b, 2]
                    status[3] = err[b, 1]
                    return
            for L in range(r0, nE + 1):
                _combine(blk, L, tot[L])
            if want0:
                _summary(tot[r0], n, mm, is_ang, shift, mean_p[k], cov_p[k])
                want0 = False
            predict = False
            event = 0  # 0 none, 1 rejected, 2 resample, 3 tempered stages inserted
            qe = nE
            for q in range(r0, nE):
                j = P[q]
                s = upd_sensor[j]
                m = s_dim[s]
                lo = tot[q]
                hi = tot[q + 1]
                s1 = lo[1]
                stage = upd_tw[j] < 1.0
                if hi[0] == -math.inf:
                    ll = -math.inf
                else:
                    ll = (hi[0] + math.log(hi[1])) - (lo[0] + math.log(lo[1]))
                if stage:
                    # a stage of a progressive correction: the gate and the trace were
                    # decided on the whole update; the stages' normalisers add up
                    tr_ll[j] += ll
                else:
                    rs = upd_rs[j]
                    for p in range(m):
                        hbar = lo[3 + p] / s1
                        innov[p] = upd_z[j, p] - hbar
                        tr_innov[j, p] = innov[p]
                    for p in range(m):
                        for r in range(m):
                            hp = lo[3 + p] / s1
                            hr = lo[3 + r] / s1
                            Rpr = s_R[s, p, r] if rs == 1.0 else s_R[s, p, r] * rs
                            Sm[p, r] = lo[3 + mm + p * mm + r] / s1 - hp * hr + Rpr
                    for p in range(m):
                        for r in range(p):
                            v = 0.5 * (Sm[p, r] + Sm[r, p])
                            Sm[p, r] = v
                            Sm[r, p] = v
                    for p in range(m):
                        for r in range(m):
                            tr_S[j, p, r] = Sm[p, r]
                    if _solve_spd(Sm, innov, sol, tmpL, m):
                        nis = 0.0
                        for p in range(m):
                            nis += innov[p] * sol[p]
                    else:
                        nis = math.inf
                    tr_nis[j] = nis
                    tr_ll[j] = ll
                    if s_gate[s] < math.inf and not nis <= s_gate[s]:
                        tr_acc[j] = False
                        if s_kind[s] == _K_POS and rec_after > 0:
                            # an absolute position fix the set cannot explain: lost now
                            n_rej = rec_after - 1
                        event = 1
                        qe = q
                        break
                if not ll > -math.inf:
                    if rec_after <= 0:
                        tr_acc[j] = True
                        status[0] = _ERR_ZERO_LIK
                        status[1] = k
                        status[2] = j
                        status[3] = -1
                        return
                    # every weight underflowed: reject it and re-disperse the set now
                    tr_acc[j] = False
                    flags[k] |= _F_COLLAPSE
                    n_rej = rec_after
                    event = 1
                    qe = q
                    break
                tr_acc[j] = True
                n_rej = 0
                any_acc = True
                e_q = hi[1] * hi[1] / hi[2]
                ess_last = e_q
                if stage:
                    event = 2
                    qe = q
                    break
                if pc_thr > 0.0 and e_q < pc_thr * N:
                    # progressive correction: the update would leave too few particles;
                    # apply it as M tempered stages p(z | x)^(1 / M), each followed by a
                    # (regularised) resampling
                    M = math.ceil(math.log(e_q / N) / math.log(0.5))
                    room = Pcap - nP + 1
                    M = min(M, _PC_MAX, room)
                    if M >= 2:
                        upd_tw[j] = 1.0 / M
                        tr_ll[j] = 0.0
                        flags[k] |= _F_TEMPERED
                        for i in range(nP - 1, q, -1):
                            P[i + M - 1] = P[i]
                        for i in range(M):
                            P[q + i] = j
                        nP += M - 1
                        event = 3
                        qe = q
                        break
                if thr >= 1.0 or e_q < thr * N:
                    event = 2
                    qe = q
                    break
            # speculation depth: how far the passes get before an event
            if event == 0:
                depth = min(2 * depth, Lcap)
            elif event != 2 or qe < nE - 1:
                depth = max(qe - r0 + 1, 1)
            if event == 0:
                lw_a, lw_b = lw_b, lw_a
                swp = 1 - swp
                uniform = False
                if nE == nP:
                    if nE > 0:
                        _end_moments(xs, levs[nE], nE, is_ang, shift, mm, bounds, blk)
                        _combine(blk, nE, tot[nE])
                    _summary(tot[nP], n, mm, is_ang, shift, mean[k], cov[k])
                    break
                # commit the updates applied so far and go on with the rest
                if nC == 0 and not base_uniform:
                    for i in range(N):
                        lw_c[i] = lw_b[i]  # the base weights (lw_b after the swap)
                for q in range(nE):
                    Pc[nC + q] = P[q]
                nC += nE
                for q in range(nP - nE):
                    P[q] = P[nE + q]
                nP -= nE
                r0 = 0
                continue
            if event == 3:
                r0 = qe
                continue
            if event == 1:
                n_rej += 1
                if rec_after > 0 and n_rej >= rec_after and not rec_done:
                    # lost: rec_after updates in a row rejected (or zero likelihood, or a
                    # rejected fix): broaden the set and decide the epoch's updates again,
                    # the rejected one included (once per epoch)
                    jq = P[qe]
                    sq_ = upd_sensor[jq]
                    if s_kind[sq_] == _K_POS:
                        # re-initialise the position at the rejected fix (3 sigma wide)
                        _reinit_at(xs, upd_z[jq], s_R[sq_], s_dim[sq_], st, zx, zr, bounds)
                    _broaden(xs, rec_sd, is_ang, st, zx, zr, bounds)
                    if nC > 0:
                        # back to the base: the committed updates are decided again
                        for i in range(nP - 1, -1, -1):
                            P[i + nC] = P[i]
                        for i in range(nC):
                            P[i] = Pc[i]
                        nP += nC
                        nC = 0
                        if base_uniform:
                            uniform = True
                        else:
                            for i in range(N):
                                lw_a[i] = lw_c[i]
                    flags[k] |= _F_RECOVER
                    n_rej = 0
                    r0 = 0
                    rec_done = True
                    continue
                # drop the rejected update; re-evaluate from the level before it
                for q in range(qe, nP - 1):
                    P[q] = P[q + 1]
                nP -= 1
                r0 = qe
                continue
            # resampling after update qe, from the pass's log weights of level qe + 1
            any_res = True
            gmax = tot[qe + 1][0]
            xd = xr if cur == 0 else x
            _random.resample(rcode, xs, levs[qe + 1], gmax, xd, anc, st, zx, bounds, cw, off)
            if h_reg > 0.0:
                _regularize(
                    xd, is_ang, h_reg, st, zx, zr, bounds, rg_part, rg_ref, rg_dbar, rg_C, rg_L
                )
            cur = 1 - cur
            uniform = True
            nC = 0
            base_uniform = True
            rest = nP - (qe + 1)
            for q in range(rest):
                P[q] = P[qe + 1 + q]
            nP = rest
            r0 = 0
        if rq_after > 0 and upd_ptr[k + 1] > j0:
            # bias re-acquisition: the epoch's final gate decisions, in update order, advance
            # the count of each update's bias state (a recovery restarts them); the k-th
            # consecutive rejection spreads that state's particles by N(0, rq_var)
            if flags[k] & _F_RECOVER:
                for r in range(n):
                    rq_cnt[r] = 0
            fired = False
            for jj in range(j0, upd_ptr[k + 1]):
                b = sbias[upd_sensor[jj]]
                if b < 0:
                    continue
                if tr_acc[jj]:
                    rq_cnt[b] = 0
                    continue
                rq_cnt[b] += 1
                if rq_cnt[b] >= rq_after:
                    rq_cnt[b] = 0
                    rq_out[jj] = True
                    rq_add[b] += rq_var
                    fired = True
            if fired:
                for r in range(n):
                    rq_sdv[r] = math.sqrt(rq_add[r])
                _broaden(x if cur == 0 else xr, rq_sdv, is_ang, st, zx, zr, bounds)
                for r in range(n):
                    # the broadened set's expected covariance
                    cov[k, r, r] += rq_add[r]
                    rq_add[r] = 0.0
                    rq_sdv[r] = 0.0
        if jp_sd > 0.0 and upd_ptr[k + 1] > j0:
            # bias jumps: after the epoch, each bias state it measured jumps by
            # N(0, jp_sd^2) in a fraction jp_prob of the particles (the transition to its next
            # measurement; the epoch's own moments are those before)
            for jj in range(j0, upd_ptr[k + 1]):
                b = sbias[upd_sensor[jj]]
                first = b >= 0
                for j2 in range(j0, jj):
                    if sbias[upd_sensor[j2]] == b:
                        first = False
                if first:
                    _jump(x if cur == 0 else xr, b, jp_prob, jp_sd, st, zx, zr, bounds)
        ess[k] = ess_last if any_acc else tot[nP][1] * tot[nP][1] / tot[nP][2]
        resampled[k] = any_res
        for r in range(n):
            shift[r] = mean[k, r]
        if ctrl_row[k] >= 0:
            for r in range(k_u):
                u[r] = ctrl_u[ctrl_row[k], r]
        t_prev = t[k]
    ist[0] = cur
    ist[1] = 1 if uniform else 0
    ist[2] = swp
    ist[3] = n_rej
    ist[4] = depth
    fst[0] = t_prev


# --------------------------------------------------------------------------------------------
# the backend contract
# --------------------------------------------------------------------------------------------


def handles(filt: Any) -> bool:
    """True for :class:`~roboloc.filters.particle.ParticleFilter`."""
    return isinstance(filt, ParticleFilter)


def _sensor_noises(sensor: Any, spec: Any) -> list[Any] | None:
    """The noise family of each measurement component, or None if unknown."""
    if spec.kind == _spec.SENSOR_POSITION:
        return [Gaussian1D(float(sensor.sigma))] * int(spec.dim)
    if spec.kind == _spec.SENSOR_WHEEL:
        return [sensor.noise_v, sensor.noise_omega]
    noise = getattr(sensor, "noise", None)
    if noise is None:
        noise = getattr(getattr(sensor, "base", None), "noise", None)
    if noise is None or int(spec.dim) != 1:
        return None
    return [noise]


def _inertial3d_spec(motion: Any) -> tuple[Any, str | None]:
    """The particle-local spec (kind ``_K_INS3``) of an :class:`Inertial3D`, plain or with
    appended random-walk states (:class:`RangeBiasMotion`, :class:`BiasWalkMotion` with one
    rate), or (None, None) if the motion is not one of these, or (None, reason)."""
    base, extra, rate = motion, 0, 0.0
    if type(motion) is RangeBiasMotion:
        base, extra, rate = motion.base, int(motion.n_bias), float(motion.walk) ** 2
    elif type(motion) is BiasWalkMotion:
        base, extra = motion.base, int(motion.n_bias)
        if type(base) is Inertial3D and len(set(motion.rates)) != 1:
            return None, "motion BiasWalkMotion(Inertial3D) with unequal rates is not compiled"
        rate = float(motion.rates[0])
    if type(base) is not Inertial3D:
        return None, None
    if base.error_state:
        return None, (
            "motion Inertial3D(error_state=True) has no compiled particle sampler "
            "(the particle filter samples the rotation vector: error_state=False)"
        )
    own = [
        base.accel_noise,
        base.gyro_noise,
        base.accel_bias_walk,
        base.gyro_bias_walk,
        base.gravity,
        float(int(base.substeps)),
        1.0 if base.bias else 0.0,
    ]
    n0 = int(base.dim)
    spec = _spec.MotionSpec(_K_INS3, np.concatenate([[float(n0), 0.0], own]), n0, 6)
    if extra:
        aug = spec.augmented(extra, rate)
        if aug is None:  # pragma: no cover - a fresh spec takes any rate
            return None, f"motion {type(motion).__name__}: appended states not compiled"
        spec = aug
    return spec, None


def _motion_spec(model: Any) -> tuple[Any, str | None]:
    spec, why = _inertial3d_spec(model.motion)
    if spec is not None or why is not None:
        return spec, why
    fn = getattr(model.motion, "compiled_spec", None)
    name = type(model.motion).__name__
    if not callable(fn):
        return None, f"motion {name} has no compiled form"
    spec = fn()
    if spec is None:
        return None, f"motion {name} has no compiled form"
    if spec.kind not in _SAMPLED_KINDS:
        return None, f"motion {name} (kind {spec.kind}) has no compiled particle sampler"
    return spec, None


def _sensor_tables(model: Any, names: tuple[str, ...]) -> tuple[dict[str, Any] | None, str | None]:
    """Flat sensor and noise tables in ``names`` order, or the reason they cannot be built."""
    S = len(names)
    specs = []
    noises = []
    for nm in names:
        s = model.sensors[nm]
        cls = type(s).__name__
        if getattr(s, "residual", None) is not None:
            return None, f"sensor {nm!r} ({cls}) has a circular residual, not compiled"
        fn = getattr(s, "compiled_spec", None)
        spec = fn() if callable(fn) else None
        if spec is None:
            return None, f"sensor {nm!r} ({cls}) has no compiled form"
        fam = _sensor_noises(s, spec)
        if fam is None:
            return None, f"sensor {nm!r} ({cls}) has no compiled noise family"
        nspecs = []
        for f in fam:
            g = getattr(f, "compiled_spec", None)
            ns = g() if callable(g) else None
            if ns is None:
                return None, f"sensor {nm!r} ({cls}): noise {type(f).__name__} has no compiled form"
            nspecs.append(ns)
        R = np.asarray(spec.R, dtype=np.float64)
        if not np.all(np.isfinite(R)):
            return None, f"sensor {nm!r} ({cls}) has a non-finite R"
        specs.append(spec)
        noises.append(nspecs)
    mm = max([int(sp.dim) for sp in specs] + [1])
    P = max([sp.params.shape[0] for sp in specs] + [1])
    s_par = np.zeros((S, P))
    s_R = np.zeros((S, mm, mm))
    n_kind = np.zeros((S, mm), dtype=np.int64)
    n_par = np.zeros((S, mm, NOISE_PARAMS))
    n_mean = np.zeros((S, mm))
    for i, (sp, ns) in enumerate(zip(specs, noises, strict=True)):
        s_par[i, : sp.params.shape[0]] = sp.params
        m = int(sp.dim)
        s_R[i, :m, :m] = sp.R
        for c, nsc in enumerate(ns):
            n_kind[i, c] = nsc.kind
            n_par[i, c] = nsc.params
            n_mean[i, c] = nsc.mean
    tab = {
        "s_kind": np.array([sp.kind for sp in specs], dtype=np.int64).reshape(S),
        "s_par": s_par,
        "s_dim": np.array([int(sp.dim) for sp in specs], dtype=np.int64).reshape(S),
        "s_R": s_R,
        "n_kind": n_kind,
        "n_par": n_par,
        "n_mean": n_mean,
        "mm": mm,
    }
    return tab, None


def supports(filt: Any, model: Any, prior: Any) -> str | None:
    """None if this backend can run ``filt`` on ``model`` from ``prior``, else the reason."""
    if not isinstance(filt, ParticleFilter):
        return f"filter {type(filt).__name__} is not a ParticleFilter"
    if filt.proposal is not None:
        return f"proposal {type(filt.proposal).__name__}: only the bootstrap proposal is compiled"
    if filt.resampler not in _random.RESAMPLER_CODES:
        return f"resampler {filt.resampler!r} has no compiled form"
    spec, why = _motion_spec(model)
    if why is not None:
        return why
    if int(spec.dim) != int(model.dim):
        return f"motion spec dimension {spec.dim} differs from the model's {model.dim}"
    _, why = _sensor_tables(model, tuple(model.sensors))
    if why is not None:
        return why
    if not isinstance(prior, (Gaussian, ParticleSet)):
        return f"prior {type(prior).__name__} is neither a Gaussian nor a ParticleSet"
    return None


def _recovery(filt: ParticleFilter, n: int) -> tuple[int, Array]:
    """(rec_after, rec_sd (n,)) of the filter's divergence recovery; rec_after 0 = off."""
    sd = np.zeros(n)
    given = tuple(float(v) for v in filt.recover_sd)
    if int(filt.recover_after) <= 0 or not given:
        return 0, sd
    if len(given) != n:
        raise ShapeError(f"recover_sd: expected {n} standard deviations, got {len(given)}")
    sd[:] = given
    return int(filt.recover_after), sd


#: Covariance floor (variance per state entry) of the reported particle covariances.
COV_FLOOR = 1e-8


def _reacquisition(
    filt: ParticleFilter, model: Any, names: tuple[str, ...]
) -> tuple[int, float, NDArray[np.int64]]:
    """(after, variance, bias state per sensor (S,)) of the filter's bias re-acquisition
    (:class:`~roboloc.filters.robust.BiasReacquire`); after 0 = off."""
    from roboloc.filters.run import bias_states

    spec = filt.reacquire
    if spec is None:
        return 0, 0.0, np.full(max(len(names), 1), -1, dtype=np.int64)
    return int(spec.after), float(spec.variance), bias_states(model, names)


def floor_covariance(cov: Array, floor: float = COV_FLOOR) -> NDArray[np.bool_]:
    """Raise every covariance of the stack (T, n, n) to ``floor * I`` in place.

    Eigenvalues below ``floor`` are lifted to it (``C + (floor - lambda_min) I`` for the
    epochs whose smallest eigenvalue is below the floor, the diagonal first), so a set whose
    particles coincide in some direction still reports a positive definite covariance and
    NEES / likelihoods stay finite.

    Returns
    -------
    ndarray of bool, shape (T,)
        The epochs where the floor applied.
    """
    T = cov.shape[0]
    if T == 0:
        return np.zeros(0, dtype=np.bool_)
    hit = np.zeros(T, dtype=np.bool_)
    chunk = 8192
    for a in range(0, T, chunk):
        c = cov[a : a + chunk]
        lam = np.linalg.eigvalsh(c)[:, 0]
        bad = ~(lam >= floor)
        if np.any(bad):
            idx = np.flatnonzero(bad)
            lift = floor - np.where(np.isfinite(lam[idx]), lam[idx], 0.0)
            n = c.shape[1]
            c[idx] += lift[:, None, None] * np.eye(n)[None]
            hit[a + idx] = True
    return hit


def _runs(mask: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """Consecutive True stretches of mask as (first, last) index pairs."""
    if not np.any(mask):
        return []
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    d = np.diff(m)
    starts = np.flatnonzero(d == 1)
    ends = np.flatnonzero(d == -1) - 1
    return list(zip(starts.tolist(), ends.tolist(), strict=True))


def _events(
    t: Array,
    flags: NDArray[np.int64],
    ess: Array,
    floored: NDArray[np.bool_],
    N: int,
    rec_after: int,
) -> tuple[RunEvent, ...]:
    """The run's RunEvents: one per stretch of consecutive epochs of one kind."""
    out: list[RunEvent] = []
    collapse = ((flags & _F_COLLAPSE) != 0) | (np.nan_to_num(ess, nan=np.inf) < 1.5)
    for a, b in _runs(collapse):
        out.append(
            RunEvent(
                "weight_collapse",
                float(t[a]),
                a,
                f"ESS < 1.5 of N = {N} (or every weight underflowed) on epochs {a}-{b} "
                f"({b - a + 1} epochs); updates with zero likelihood were rejected",
            )
        )
    for a in np.flatnonzero((flags & _F_RECOVER) != 0).tolist():
        out.append(
            RunEvent(
                "divergence",
                float(t[a]),
                a,
                f"{rec_after} updates in a row rejected by the gate or of zero likelihood",
            )
        )
        out.append(RunEvent("recovery", float(t[a]), a, "particle set broadened by recover_sd"))
    for a, b in _runs(floored):
        out.append(
            RunEvent(
                "covariance_floor",
                float(t[a]),
                a,
                f"covariance raised to {COV_FLOOR:g} I on epochs {a}-{b} ({b - a + 1} epochs)",
            )
        )
    out.sort(key=lambda e: (e.row, e.kind))
    return tuple(out)


#: Below this many particles the kernels run on the calling thread alone: a parallel region
#: costs a few microseconds on an idle machine but up to milliseconds when the cores are
#: shared (the threads wait for each other at every barrier, thousands of times per run),
#: and a few blocks of particles leave little to share. The numbers do not change (block
#: streams, block-ordered sums).
PARALLEL_MIN_PARTICLES = 16 * _random.BLOCK


@contextmanager
def _threads_for(N: int) -> Iterator[int]:
    """Run the enclosed kernels on one thread when ``N < PARALLEL_MIN_PARTICLES``."""
    prev = numba.get_num_threads()
    use = 1 if N < PARALLEL_MIN_PARTICLES else prev
    if use != prev:
        numba.set_num_threads(use)
    try:
        yield use
    finally:
        if use != prev:
            numba.set_num_threads(prev)


def _seed_from(rng: Any) -> int:
    return int(rng.integers(0, 2**63 - 1))


def run(
    filt: ParticleFilter,
    model: Any,
    prior: Any,
    schedule: Any,
    *,
    rng: np.random.Generator,
    gates: dict[str, float] | None = None,
    t0: float | None = None,
    u0: Any = None,
    on_progress: Callable[[int, int], None] | None = None,
    block: int | None = None,
) -> FilterResult:
    """Run the compiled particle filter over ``schedule`` (see the module docstring).

    Parameters
    ----------
    filt : ParticleFilter
        Bootstrap filter: N, resampler, ess_threshold and angle_indices are used.
    model : StateSpaceModel
    prior : Gaussian or ParticleSet
        Belief at ``t0`` (``filt.initialize`` draws the particles with ``rng``).
    schedule : Schedule
        The run's epochs and updates (:func:`~roboloc.core.schedule.compile_stream`).
    rng : numpy.random.Generator
        Draws the prior particles and the seed of the per-block streams.
    gates : mapping sensor -> NIS threshold, optional
    t0 : float, optional
        Prior time (s); the first epoch's time by default.
    u0 : array_like, optional
        Control held until the first control measurement (zeros if None).
    on_progress : callable, optional
        ``on_progress(epochs done, epochs total)`` after each block of epochs.
    block : int, optional
        Epochs per kernel call (>= 1); None sizes the blocks from the measured pace (about
        ``gaussian.BLOCK_SECONDS`` of wall time each). The filter state crosses the blocks in
        arrays, so every block size gives the same numbers, bit for bit; Python runs between
        blocks, so a SIGINT (``KeyboardInterrupt``) is honoured promptly.

    Returns
    -------
    FilterResult
        With ``ess`` and ``resampled``; ``cross`` is NaN (particle filters give none).

    Raises
    ------
    ConfigError
        The combination is not supported (the message names the piece).
    NumericalError
        Every particle has zero likelihood for an accepted measurement, a log density is NaN
        or +inf, or a moved particle is not finite (naming the stream position).
    """
    why = supports(filt, model, prior)
    if why is not None:
        raise ConfigError(f"backend 'particle': {why}")
    spec, _ = _motion_spec(model)
    names = tuple(schedule.sensor_names)
    tab, why = _sensor_tables(model, names)
    if tab is None:
        raise ConfigError(f"backend 'particle': {why}")
    n = int(model.dim)
    gen = rng
    ps = filt.initialize(prior, gen)
    if ps.x.shape[1] != n:
        raise ShapeError(f"prior: expected particles of dimension {n}, got {ps.x.shape[1]}")
    N = int(ps.x.shape[0])
    x = np.ascontiguousarray(ps.x, dtype=np.float64).copy()
    lw = np.ascontiguousarray(ps.log_weights, dtype=np.float64).copy()
    uniform = bool(isinstance(prior, Gaussian))
    seed = _seed_from(gen)
    bounds = _random.block_bounds(N)
    nB = bounds.shape[0] - 1
    st = _random.stream_states(seed, nB + 1)
    zx, zr = _random.zig_tables()

    k_u = max(int(spec.n_control), 1)
    u_init = np.zeros(k_u)
    if u0 is not None and int(spec.n_control) > 0:
        a = np.asarray(u0, dtype=np.float64).reshape(-1)
        if a.shape[0] != int(spec.n_control):
            raise ShapeError(f"u0: expected a control of shape ({spec.n_control},), got {a.shape}")
        u_init[:] = a
    ctrl_u = np.zeros((max(schedule.ctrl_u.shape[0], 1), k_u))
    if int(spec.n_control) > 0 and schedule.ctrl_u.shape[0]:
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

    T = schedule.n_epochs
    U = int(schedule.upd_sensor.shape[0])
    mm = int(tab["mm"])
    upd_z = np.zeros((U, mm))
    zc = min(mm, schedule.upd_z.shape[1])
    upd_z[:, :zc] = schedule.upd_z[:, :zc]
    is_ang = np.zeros(n, dtype=np.bool_)
    for i in filt.angle_indices:
        if -n <= i < n:
            is_ang[i] = True
    shift = np.asarray(ps.x[0], dtype=np.float64).copy()
    t_sched = np.array(schedule.t, dtype=np.float64)
    t_start = float(t_sched[0]) if t0 is None else float(t0)

    mean = np.empty((T, n))
    cov = np.empty((T, n, n))
    mean_p = np.empty((T, n))
    cov_p = np.empty((T, n, n))
    ess = np.full(T, np.nan)
    resampled = np.zeros(T, dtype=np.bool_)
    tr_innov, tr_S, tr_nis, tr_ll, tr_acc = update_buffers(schedule, mm)
    status = np.zeros(4, dtype=np.int64)
    xr = np.empty_like(x)
    lw_b = np.empty_like(lw)
    mp = np.array(spec.params, dtype=np.float64)
    nd = _n_draws(int(spec.kind), mp, n)
    n_par = np.ascontiguousarray(tab["n_par"].reshape(-1, NOISE_PARAMS))
    rec_after, rec_sd = _recovery(filt, n)
    rq_after, rq_var, sbias = _reacquisition(filt, model, names)
    jspec = getattr(filt, "jump", None)
    jp_prob = 0.0 if jspec is None else float(jspec.prob)
    jp_sd = 0.0 if jspec is None else math.sqrt(float(jspec.variance))
    if jspec is not None and rq_after == 0:
        from roboloc.filters.run import bias_states

        sbias = bias_states(model, names)
    rq_cnt = np.zeros(n, dtype=np.int64)
    rq_out = np.zeros(U, dtype=np.bool_)
    flags = np.zeros(T, dtype=np.int64)
    rs = getattr(schedule, "upd_rscale", None)
    upd_rs = np.ones(U) if rs is None else np.array(rs, dtype=np.float64).reshape(U)
    bad = np.flatnonzero(~(upd_rs > 0.0) | ~np.isfinite(upd_rs))
    if bad.size:
        j = int(bad[0])
        raise DataError(
            f"stream position {int(schedule.upd_pos[j])}: per-measurement noise factor "
            f"upd_rscale[{j}] = {upd_rs[j]!r}; expected a finite number > 0"
        )
    upd_tw = np.ones(U)
    ist = np.array([0, 1 if uniform else 0, 0, 0, 4], dtype=np.int64)
    fst = np.array([t_start])
    u = u_init.copy()
    ctrl_row = np.array(schedule.ctrl_row, dtype=np.int64)
    upd_ptr = np.array(schedule.upd_ptr, dtype=np.int64)
    upd_sensor = np.array(schedule.upd_sensor, dtype=np.int64)
    rcode = _random.RESAMPLER_CODES[filt.resampler]
    h_reg = regularization_bandwidth(n, N) if filt.regularize else 0.0

    def step(k0: int, k1: int) -> None:
        _run(
            k0,
            k1,
            x,
            xr,
            lw,
            lw_b,
            ist,
            fst,
            u,
            t_sched,
            int(spec.kind),
            mp,
            nd,
            ctrl_row,
            ctrl_u,
            upd_ptr,
            upd_sensor,
            upd_z,
            upd_tw,
            upd_rs,
            tab["s_kind"],
            tab["s_par"],
            tab["s_dim"],
            tab["s_R"],
            s_gate,
            tab["n_kind"],
            n_par,
            tab["n_mean"],
            is_ang,
            shift,
            mm,
            float(filt.ess_threshold),
            rcode,
            h_reg,
            rec_after,
            rec_sd,
            rq_after,
            rq_var,
            sbias,
            rq_cnt,
            rq_out,
            jp_prob,
            jp_sd,
            float(filt.progressive_ess),
            flags,
            st,
            zx,
            zr,
            bounds,
            mean,
            cov,
            mean_p,
            cov_p,
            ess,
            resampled,
            tr_innov,
            tr_S,
            tr_nis,
            tr_ll,
            tr_acc,
            status,
        )

    start = time.perf_counter()
    with _threads_for(N):
        run_blocks(step, T, status, on_progress, block)
    runtime = time.perf_counter() - start
    if status[0] != _OK:
        _raise(status, schedule, N)
    floored = floor_covariance(cov) | floor_covariance(cov_p)
    events = _events(t_sched, flags, ess, floored, N, rec_after)
    if rq_after > 0:
        spec = filt.reacquire
        assert spec is not None
        events = merge_events(events, reacquire_events(schedule, rq_out, sbias, spec))
    for ev in events:
        if ev.kind != "covariance_floor":
            log.warning("particle filter: %s at t = %.3f s: %s", ev.kind, ev.t, ev.detail)
    traces = sensor_traces(schedule, tr_innov, tr_S, tr_nis, tr_ll, tr_acc)
    log.debug("particle backend: N=%d, %d epochs in %.3f s", N, T, runtime)
    return FilterResult(
        t=t_sched.copy(),
        mean=mean,
        cov=cov,
        mean_pred=mean_p,
        cov_pred=cov_p,
        cross=np.full((T, n, n), np.nan),
        traces=traces,
        ess=ess,
        resampled=resampled,
        n_skipped=dict(schedule.n_skipped),
        filter_name=type(filt).__name__,
        runtime_s=runtime,
        events=events,
    )


def _raise(status: NDArray[np.int64], schedule: Any, N: int) -> None:
    code, k, j, i = (int(v) for v in status)
    jj = j if j >= 0 else None
    if code == _ERR_ZERO_LIK:
        z = schedule.upd_z[j, : int(schedule.sensor_dims[int(schedule.upd_sensor[j])])]
        msg = (
            f"ParticleFilter.update: every one of the {N} particles has zero likelihood for "
            f"z={z.tolist()}; use more particles, a larger measurement noise R, or a gate "
            "(gate_prob) to reject outliers"
        )
    elif code == _ERR_BAD_LL:
        msg = f"sensor.logpdf: got NaN or +inf for particle {i}; expected a log density"
    else:
        msg = f"motion.sample: particle {i} is not finite"
    raise numerical_error_at(schedule, k, jj, NumericalError(msg))
