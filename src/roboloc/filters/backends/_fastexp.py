"""A compiled ``exp`` for the particle kernels' weights, about twice as fast as libm's.

The particle and resampling kernels spend most of their arithmetic on ``exp(lw - max)``,
once per particle and weight level. numba lowers ``math.exp`` to a call into the C library,
which costs about 12 ns here and cannot be inlined or vectorised. :func:`exp_fast` is an
inlinable table-and-polynomial form (Tang's method, ACM TOMS 15(2), 1989):

    x = (64 m + j) ln2 / 64 + r,   |r| <= ln2 / 128
    exp(x) = 2^m 2^(j/64) (1 + r + r^2/2 + ... + r^5/120)

with ``k = 64 m + j`` rounded to nearest by the 1.5 * 2^52 shift, ``r`` from a two-part
(Cody and Waite) ``ln2 / 64`` so the reduction is exact to 2^-60, and ``2^m`` and
``2^(j/64)`` from two tables. The truncated series' error is below 4e-17 relative; the
result is within 1 ulp of the correctly rounded value over the whole normal range
(tests/test_particle_fast_paths.py checks it against ``numpy.exp``). The fast range is
``-708 < x < 709``. Below -746 the result is +0, as libm's (``exp(-746)`` is less than half
the least subnormal), returned without the call: far-off particles' weights land there, and
libm's underflow path is slow. The rest (subnormal results, overflow, infinities, NaN) goes
to libm's ``math.exp``, so those cases are exactly libm's.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["exp_fast", "exp_minus"]

_SHIFT = 6755399441055744.0  # 1.5 * 2^52: adding and subtracting it rounds to an integer
_INV_LN2_64 = 64.0 / math.log(2.0)
# ln2 / 64 in two parts: the high part has 32 significant bits, so k * hi is exact for |k| < 2^20
_LN2_64_HI = 0.693147180369123816490 / 64.0
_LN2_64_LO = 1.90821492927058770002e-10 / 64.0
_LO_X = -708.0  # below: subnormal results (libm)
_HI_X = 709.0  # above: near overflow (libm)
_ZERO_X = -746.0  # below: libm's result is +0 (exp(-746) < 2^-1075, half the least subnormal)
_M_MIN = -1030
#: 2^(j / 64), j = 0 .. 63.
_T64 = np.array([2.0 ** (j / 64.0) for j in range(64)])
#: 2^m for m = _M_MIN .. 1023.
_P2 = np.array([math.ldexp(1.0, m) for m in range(_M_MIN, 1024)])


@njit(cache=True)
def _edge(x: float) -> float:
    """exp outside the fast range (libm)."""
    return math.exp(x)


@njit(cache=True, inline="always")
def exp_fast(x: float) -> float:
    """``exp(x)`` within 1 ulp (see the module docstring); inlined into the caller."""
    if not (_LO_X < x < _HI_X):
        if x < _ZERO_X:
            return 0.0
        return _edge(x)
    return _exp_core(x)


@njit(cache=True, inline="always")
def _exp_core(x: float) -> float:
    """exp_fast's arithmetic without its range test: valid for ``_LO_X <= x <= _HI_X``."""
    kf = (x * _INV_LN2_64 + _SHIFT) - _SHIFT
    r = (x - kf * _LN2_64_HI) - kf * _LN2_64_LO
    k = int(kf)
    p = r * (1.0 + r * (0.5 + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0)))))
    s = _T64[k & 63] * _P2[(k >> 6) - _M_MIN]
    return s + s * p


@njit(cache=True, inline="always")
def exp_minus(src, c, out):
    """``out[i] = exp_fast(src[i] - c)`` for the 1-D arrays ``src``, ``out`` (same length),
    equal to it element by element.

    The main loop has no branch and no call, so the compiler vectorises it (the tables are
    gathered): an argument in the fast range goes through the same arithmetic, one outside
    it is replaced by 0 (not clamped to the range's edge, whose subnormal intermediates
    would cost ~100 cycles each); a second loop, run only if some argument was outside,
    gives those elements ``exp_fast``'s own result. 1.4 against 3.2 ns per element here.
    """
    n = src.shape[0]
    outside = False
    for i in range(n):
        v = src[i] - c
        inside = (v > _LO_X) & (v < _HI_X)  # no short circuit: keeps the loop vectorisable
        outside |= not inside
        out[i] = _exp_core(v if inside else 0.0)
    if outside:
        for i in range(n):
            v = src[i] - c
            if not (_LO_X < v < _HI_X):
                out[i] = exp_fast(v)
