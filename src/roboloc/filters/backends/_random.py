"""Random-number and resampling blocks shared by the compiled particle kernels.

Streams
    Particles are cut into fixed blocks of :data:`BLOCK` consecutive indices. Block ``b`` owns
    its own xoshiro256++ generator, seeded by ``SeedSequence(seed, spawn_key=(b,))``, and one
    extra stream (index ``n_blocks``) serves the draws shared by all particles (the systematic
    comb offset). Threads pick up whole blocks, so which thread runs a block never changes the
    numbers it draws, and every reduction adds the per-block partial sums in block order: a run
    is bit-identical for a seed whatever ``numba.set_num_threads`` says. State rows are padded
    to 64 bytes so that neighbouring streams do not share a cache line.

Normals
    The 128-layer ziggurat of Marsaglia and Tsang (2000) with Doornik's table construction:
    about 97 % of the draws cost one 64-bit word and one multiply.

Resampling
    The four schemes of :mod:`roboloc.filters.resampling` (systematic, stratified, multinomial,
    residual) over unnormalised weights ``exp(lw - gmax)``, parallel over output blocks, with
    the same distribution of offspring counts as the reference functions. Cumulative weights
    are built per block and offset by the block prefix sums, so the result does not depend on
    the thread count either.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange
from numpy.typing import NDArray

from roboloc.filters.backends._fastexp import exp_fast, exp_minus
from roboloc.filters.backends._runtime import runtime_int

__all__ = [
    "BLOCK",
    "RESAMPLER_CODES",
    "block_bounds",
    "normal",
    "normals",
    "normals_into",
    "resample",
    "stream_states",
    "uniform",
    "zig_tables",
]

#: Particles per block (the unit of work and of random streams).
BLOCK = 2048

#: Resampler name -> kernel code.
RESAMPLER_CODES: dict[str, int] = {
    "systematic": 0,
    "stratified": 1,
    "multinomial": 2,
    "residual": 3,
}

_INV53 = 1.0 / 9007199254740992.0


def block_bounds(n: int) -> NDArray[np.int64]:
    """Block edges ``[0, BLOCK, 2 BLOCK, ..., n]`` for n particles, shape (B + 1,)."""
    return np.append(np.arange(0, int(n), BLOCK, dtype=np.int64), np.int64(n))


def stream_states(seed: int, n_streams: int) -> NDArray[np.uint64]:
    """xoshiro256++ states for streams ``0 .. n_streams - 1`` keyed by (seed, stream index).

    Returns
    -------
    ndarray of uint64, shape (n_streams, 8)
        Columns 0-3 hold the state (never all zero), 4-7 are padding.
    """
    out = np.zeros((int(n_streams), 8), dtype=np.uint64)
    for b in range(int(n_streams)):
        st = np.random.SeedSequence(int(seed), spawn_key=(b,)).generate_state(4, np.uint64)
        if not np.any(st):
            st[0] = np.uint64(0x9E3779B97F4A7C15)
        out[b, :4] = st
    return out


def zig_tables() -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Layer edges ``x (129,)`` (x[1] = R = 3.4426..., x[128] = 0) and ``x[i+1] / x[i]``."""
    layers = 128
    r = 3.442619855899
    v = 9.91256303526217e-3
    x = np.zeros(layers + 1)
    f = math.exp(-0.5 * r * r)
    x[0] = v / f
    x[1] = r
    for i in range(2, layers):
        x[i] = math.sqrt(-2.0 * math.log(v / x[i - 1] + f))
        f = math.exp(-0.5 * x[i] * x[i])
    x[layers] = 0.0
    return x, x[1:] / x[:-1]


@njit(cache=True, inline="always")
def _rotl(x, k):
    return (x << np.uint64(k)) | (x >> np.uint64(64 - k))


@njit(cache=True, inline="always")
def _xoshiro(s0, s1, s2, s3):
    """One xoshiro256++ step: (64 random bits, the next state s0 .. s3)."""
    result = _rotl(s0 + s3, 23) + s0
    t = s1 << np.uint64(17)
    s2 ^= s0
    s3 ^= s1
    s1 ^= s2
    s0 ^= s3
    s2 ^= t
    s3 = _rotl(s3, 45)
    return result, s0, s1, s2, s3


@njit(cache=True, inline="always")
def next_u64(s, c):
    """Advance stream ``c`` of the states ``s`` (S, 8) and return 64 random bits."""
    result, s0, s1, s2, s3 = _xoshiro(s[c, 0], s[c, 1], s[c, 2], s[c, 3])
    s[c, 0] = s0
    s[c, 1] = s1
    s[c, 2] = s2
    s[c, 3] = s3
    return result


@njit(cache=True, inline="always")
def uniform(s, c):
    """U[0, 1) from stream c with 53 random bits."""
    return float(np.int64(next_u64(s, c) >> np.uint64(11))) * _INV53


@njit(cache=True, inline="always")
def normal(s, c, zx, zr):
    """One N(0, 1) deviate from stream c (ziggurat; one loop with a tail flag, which numba
    compiles much better than a nested slow path)."""
    tail = False
    neg = False
    while True:
        if tail:
            r = zx[1]
            xt = math.log(1.0 - uniform(s, c)) / r
            yt = math.log(1.0 - uniform(s, c))
            if -2.0 * yt >= xt * xt:
                return xt - r if neg else r - xt
            continue
        bits = next_u64(s, c)
        i = np.int64(bits & np.uint64(127))
        u = 2.0 * (float(np.int64(bits >> np.uint64(11))) * _INV53) - 1.0
        if abs(u) < zr[i]:
            return u * zx[i]
        if i == 0:
            tail = True
            neg = u < 0.0
            continue
        xx = u * zx[i]
        f0 = math.exp(-0.5 * (zx[i] * zx[i] - xx * xx))
        f1 = math.exp(-0.5 * (zx[i + 1] * zx[i + 1] - xx * xx))
        if f1 + uniform(s, c) * (f0 - f1) < 1.0:
            return xx


@njit(cache=True)
def _normal_after(s, c, zx, zr, i, u):
    """The rest of :func:`normal` after its first draw (layer ``i``, ``u`` in (-1, 1)) fell
    outside the layer's rectangle: the same draws from stream c as :func:`normal` makes."""
    if i == 0:
        r = zx[1]
        while True:
            xt = math.log(1.0 - uniform(s, c)) / r
            yt = math.log(1.0 - uniform(s, c))
            if -2.0 * yt >= xt * xt:
                return xt - r if u < 0.0 else r - xt
    xx = u * zx[i]
    f0 = math.exp(-0.5 * (zx[i] * zx[i] - xx * xx))
    f1 = math.exp(-0.5 * (zx[i + 1] * zx[i + 1] - xx * xx))
    if f1 + uniform(s, c) * (f0 - f1) < 1.0:
        return xx
    return normal(s, c, zx, zr)


@njit(cache=True, inline="always")
def normals_into(s, c, out, zx, zr):
    """``out[k]`` = the k-th of ``len(out)`` consecutive :func:`normal` draws from stream c,
    the same numbers; the generator state is held in registers over the rectangle draws
    (about 97 %), and stored for the rest (:func:`_normal_after`)."""
    n = out.shape[0]
    s0 = s[c, 0]
    s1 = s[c, 1]
    s2 = s[c, 2]
    s3 = s[c, 3]
    for k in range(n):
        bits, s0, s1, s2, s3 = _xoshiro(s0, s1, s2, s3)
        i = np.int64(bits & np.uint64(127))
        u = 2.0 * (float(np.int64(bits >> np.uint64(11))) * _INV53) - 1.0
        if abs(u) < zr[i]:
            out[k] = u * zx[i]
            continue
        s[c, 0] = s0
        s[c, 1] = s1
        s[c, 2] = s2
        s[c, 3] = s3
        out[k] = _normal_after(s, c, zx, zr, i, u)
        s0 = s[c, 0]
        s1 = s[c, 1]
        s2 = s[c, 2]
        s3 = s[c, 3]
    s[c, 0] = s0
    s[c, 1] = s1
    s[c, 2] = s2
    s[c, 3] = s3


@njit(cache=True)
def normals(s, c, n, zx, zr):
    """n standard normals from stream c (test hook)."""
    out = np.empty(n)
    for i in range(n):
        out[i] = normal(s, c, zx, zr)
    return out


# --------------------------------------------------------------------------------------------
# resampling
# --------------------------------------------------------------------------------------------


@njit(cache=True, parallel=True)
def _block_cumsum(lw, gmax, uniform_w, bounds, cw, bsum, blast):
    """Per-block inclusive cumulative sums of exp(lw - gmax) (or of ones) into cw; block
    totals into bsum and the last index with positive weight into blast (-1 if none)."""
    B = bounds.shape[0] - 1
    for b in prange(B):
        i0 = bounds[b]
        i1 = bounds[b + 1]
        if not uniform_w:
            exp_minus(lw[i0:i1], gmax, cw[i0:i1])
        acc = 0.0
        last = -1
        for i in range(i0, i1):
            e = 1.0 if uniform_w else cw[i]
            if e > 0.0:
                last = i
            acc += e
            cw[i] = acc
        bsum[b] = acc
        blast[b] = last


@njit(cache=True, parallel=True)
def _globalize(cw, off, bounds):
    """cw[i] += off[b] for the particles of block b: per-block sums to global cumulative
    weights (the same additions as ``off[b] + cw[i]`` at each look-up, done once)."""
    B = bounds.shape[0] - 1
    for b in prange(1, B):
        o = off[b]
        for i in range(bounds[b], bounds[b + 1]):
            cw[i] = o + cw[i]


@njit(cache=True, inline="always")
def _search(cw, n, t):
    """First index i with C_i > t (C the global cumulative weights), or n if none."""
    lo = 0
    hi = n
    while lo < hi:
        mid = (lo + hi) >> 1
        if cw[mid] > t:
            hi = mid
        else:
            lo = mid + 1
    return lo


@njit(cache=True, inline="always")
def _copy_row(x, i, xout, j):
    for r in range(x.shape[1]):
        xout[j, r] = x[i, r]


@njit(cache=True, parallel=True)
def _sorted_targets(x, xout, cw, off, total, last, code, u0, s, zx, bounds, anc):
    """Systematic (code 0: t_j = (j + u0) W / N) or stratified (code 1: t_j = (j + U_j) W / N,
    U_j from the output block's stream): sorted targets, one binary search per output block
    and a forward walk."""
    N = x.shape[0]
    B = bounds.shape[0] - 1
    step = total / N
    for b in prange(B):
        j0 = bounds[b]
        j1 = bounds[b + 1]
        t = (j0 + (u0 if code == 0 else uniform(s, b))) * step
        i = _search(cw, N, t)
        for j in range(j0, j1):
            if j > j0:
                t = (j + (u0 if code == 0 else uniform(s, b))) * step
                while i < N and cw[i] <= t:
                    i += 1
            k = i if i <= last else last
            anc[j] = k
            _copy_row(x, k, xout, j)


@njit(cache=True, parallel=True)
def _iid_targets(x, xout, cw, off, total, last, s, bounds, j_start, anc):
    """Independent draws for outputs j >= j_start: U_j from the output block's stream, one
    binary search each (multinomial, and the residual part of residual resampling)."""
    N = x.shape[0]
    B = bounds.shape[0] - 1
    for b in prange(B):
        for j in range(max(bounds[b], j_start), bounds[b + 1]):
            t = uniform(s, b) * total
            i = _search(cw, N, t)
            k = i if i <= last else last
            anc[j] = k
            _copy_row(x, k, xout, j)


@njit(cache=True, parallel=True)
def _residual_counts(lw, gmax, wsum, bounds, cnt, frac, csum):
    """floor(N w_i) copies per particle (cnt), the residual N w_i - floor(N w_i) (frac, stored
    as a log weight for the cumulative pass) and per-block copy totals (csum)."""
    N = lw.shape[0]
    B = bounds.shape[0] - 1
    for b in prange(B):
        acc = 0
        for i in range(bounds[b], bounds[b + 1]):
            sc = N * exp_fast(lw[i] - gmax) / wsum
            fl = math.floor(sc)
            cnt[i] = np.int64(fl)
            r = sc - fl
            frac[i] = math.log(r) if r > 0.0 else -math.inf
            acc += int(fl)
        csum[b] = acc


@njit(cache=True, parallel=True)
def _residual_place(x, xout, cnt, coff, bounds, anc):
    B = bounds.shape[0] - 1
    N = x.shape[0]
    for b in prange(B):
        j = coff[b]
        for i in range(bounds[b], bounds[b + 1]):
            for _ in range(cnt[i]):
                if j < N:
                    anc[j] = i
                    _copy_row(x, i, xout, j)
                j += 1


@njit(cache=True)
def _cumulative(lw, gmax, uniform_w, bounds, cw, off):
    """Global cumulative weights into cw (per-block sums plus the block offsets off (B + 1,),
    added in block order, so they do not depend on the thread count); returns (total, last
    positive index)."""
    B = bounds.shape[0] - 1
    bsum = np.empty(B)
    blast = np.empty(B, dtype=np.int64)
    _block_cumsum(lw, gmax, uniform_w, bounds, cw, bsum, blast)
    off[0] = 0.0
    last = -1
    for b in range(B):
        off[b + 1] = off[b] + bsum[b]
        if blast[b] >= 0:
            last = blast[b]
    _globalize(cw, off, bounds)
    return off[B], last


@njit(cache=True)
def resample(code, x, lw, gmax, xout, anc, s, zx, bounds, cw, off):
    """Resample the particles x (N, n) with weights proportional to exp(lw - gmax) into xout.

    Parameters
    ----------
    code : int
        0 systematic, 1 stratified, 2 multinomial, 3 residual (:data:`RESAMPLER_CODES`).
    x, xout : (N, n) float64
        Source and destination particles (distinct buffers).
    lw : (N,) float64
        Log weights; ``gmax`` >= their maximum (the scale of the exponentials).
    anc : (N,) int64
        Receives the ancestor index of each output particle.
    s : (B + 1, 8) uint64
        Stream states: block streams and the shared stream (row B).
    bounds : (B + 1,) int64
        Block edges.
    cw, off : (N,), (B + 1,) float64
        Work buffers.
    """
    N = x.shape[0]
    B = bounds.shape[0] - 1
    if code == 0 or code == 1:
        total, last = _cumulative(lw, gmax, False, bounds, cw, off)
        u0 = uniform(s, B) if code == 0 else 0.0
        _sorted_targets(x, xout, cw, off, total, last, code, u0, s, zx, bounds, anc)
    elif code == 2:
        total, last = _cumulative(lw, gmax, False, bounds, cw, off)
        _iid_targets(x, xout, cw, off, total, last, s, bounds, runtime_int(0), anc)
    else:
        total0, _ = _cumulative(lw, gmax, False, bounds, cw, off)
        cnt = np.empty(N, dtype=np.int64)
        frac = np.empty(N)
        csum = np.empty(B, dtype=np.int64)
        _residual_counts(lw, gmax, total0, bounds, cnt, frac, csum)
        coff = np.empty(B + 1, dtype=np.int64)
        coff[0] = 0
        for b in range(B):
            coff[b + 1] = coff[b] + csum[b]
        det = coff[B]
        _residual_place(x, xout, cnt, coff, bounds, anc)
        if det < N:
            fmax = -math.inf
            for i in range(N):
                if frac[i] > fmax:
                    fmax = frac[i]
            if fmax == -math.inf:  # round-off only: the residual mass vanished; use w
                total, last = _cumulative(lw, gmax, False, bounds, cw, off)
            else:
                total, last = _cumulative(frac, fmax, False, bounds, cw, off)
            _iid_targets(x, xout, cw, off, total, last, s, bounds, det, anc)
