"""Compiled log densities of the scalar noise families (particle and grid backends).

One function per family reads the family's :class:`~roboloc.models.noise.NoiseSpec`
(``kind`` code, ``params`` vector with the constants precomputed in Python) and returns
``log p(e)`` for the error ``e = z - h(x) + noise.mean`` (measurement units), equal to the
reference ``noise.logpdf(e)`` to rounding: heavy tails (Student-t), the positive Gamma NLOS
bias and the two-component mixture are honoured, never replaced by a Gaussian.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

from roboloc.models.noise import (
    NOISE_DROPOUT,
    NOISE_GAUSSIAN,
    NOISE_MIXTURE2,
    NOISE_NLOS,
    NOISE_STUDENT_T,
)

__all__ = ["noise_logpdf", "noise_logpdf_many", "noise_logpdf_row", "noise_logpdf_row_scaled"]

_GAUSS = NOISE_GAUSSIAN
_STUDENT = NOISE_STUDENT_T
_NLOS = NOISE_NLOS
_MIX = NOISE_MIXTURE2
_DROP = NOISE_DROPOUT


@njit(cache=True, inline="always")
def _gauss(p: NDArray[np.float64], row: int, o: int, e: float) -> float:
    r = (e - p[row, o]) * p[row, o + 1]
    return -0.5 * r * r + p[row, o + 2]


@njit(cache=True, inline="always")
def _mix_logsum(a: float, b: float, has1: bool, has2: bool) -> float:
    """log(exp(a) + exp(b)) of a two-component mixture's weighted component log-densities,
    either component possibly absent (``has1`` / ``has2``)."""
    if not has2:
        return a
    if not has1:
        return b
    m = a if a > b else b
    if m == -math.inf:
        return m
    return m + math.log(math.exp(a - m) + math.exp(b - m))


@njit(cache=True, inline="always")
def noise_logpdf_row(kind: int, p: NDArray[np.float64], row: int, e: float) -> float:
    """``log p(e)`` of the family ``kind`` with parameters ``p[row]`` of a table
    (rows, NOISE_PARAMS) (kernels index the table instead of slicing it, so no array view is
    created per particle).

    Gaussian: ``-r^2/2 - log sigma - log sqrt(2 pi)``, r = (e - bias) / sigma.
    Student-t: ``c - (nu + 1)/2 log1p(r^2 / nu)``, r = (e - bias) / scale.
    NLOS: Gamma(k, theta) ``xlogy(k - 1, e) - e / theta + c``, ``-inf`` for e < 0.
    Mixture: log-sum-exp of the weighted component log densities.
    Dropout: Bernoulli log P(d = e) (``-inf`` unless e is 0 or 1).
    Unknown kind: NaN (the caller reports it).
    """
    if kind == _GAUSS:
        return _gauss(p, row, 0, e)
    if kind == _STUDENT:
        r = (e - p[row, 0]) * p[row, 1]
        return p[row, 3] + p[row, 4] * math.log1p(r * r / p[row, 2])
    if kind == _NLOS:
        if not e >= 0.0:
            return -math.inf
        km1 = p[row, 0]
        t = 0.0 if km1 == 0.0 else km1 * math.log(e)
        return t - e * p[row, 1] + p[row, 2]
    if kind == _MIX:
        has1 = p[row, 0] != 0.0
        has2 = p[row, 5] != 0.0
        a = p[row, 1] + _gauss(p, row, 2, e) if has1 else -math.inf
        b = p[row, 6] + _gauss(p, row, 7, e) if has2 else -math.inf
        return _mix_logsum(a, b, has1, has2)
    if kind == _DROP:
        if e == 1.0:
            return p[row, 0]
        if e == 0.0:
            return p[row, 1]
        return -math.inf
    return math.nan


@njit(cache=True, inline="always")
def _gauss_s(p: NDArray[np.float64], row: int, o: int, e: float, sc: float, lsc: float) -> float:
    r = (e - p[row, o]) * p[row, o + 1] / sc
    return -0.5 * r * r + p[row, o + 2] - lsc


@njit(cache=True, inline="always")
def noise_logpdf_row_scaled(
    kind: int, p: NDArray[np.float64], row: int, e: float, sc: float
) -> float:
    """:func:`noise_logpdf_row` with the family's scale parameter(s) multiplied by ``sc > 0``
    (per-measurement sigma: ``sc = sqrt(rscale)``, the variance times ``rscale``); the bias
    and the mean are unchanged. ``sc == 1`` is :func:`noise_logpdf_row` exactly.

    Gaussian ``sigma sc``; Student-t ``scale sc``; NLOS Gamma ``theta sc`` (the normaliser
    gains ``-k log sc``); mixture: both components' ``sigma sc``; dropout: unchanged.
    """
    if sc == 1.0:
        return noise_logpdf_row(kind, p, row, e)
    lsc = math.log(sc)
    if kind == _GAUSS:
        return _gauss_s(p, row, 0, e, sc, lsc)
    if kind == _STUDENT:
        r = (e - p[row, 0]) * p[row, 1] / sc
        return p[row, 3] - lsc + p[row, 4] * math.log1p(r * r / p[row, 2])
    if kind == _NLOS:
        if not e >= 0.0:
            return -math.inf
        km1 = p[row, 0]
        t = 0.0 if km1 == 0.0 else km1 * math.log(e)
        return t - e * p[row, 1] / sc + p[row, 2] - (km1 + 1.0) * lsc
    if kind == _MIX:
        has1 = p[row, 0] != 0.0
        has2 = p[row, 5] != 0.0
        a = p[row, 1] + _gauss_s(p, row, 2, e, sc, lsc) if has1 else -math.inf
        b = p[row, 6] + _gauss_s(p, row, 7, e, sc, lsc) if has2 else -math.inf
        return _mix_logsum(a, b, has1, has2)
    return noise_logpdf_row(kind, p, row, e)


@njit(cache=True)
def noise_logpdf(kind: int, p: NDArray[np.float64], e: float) -> float:
    """``log p(e)`` of the family ``kind`` with parameters ``p`` (NOISE_PARAMS,).
    See :func:`noise_logpdf_row` for the formulas."""
    return noise_logpdf_row(kind, p.reshape(1, p.shape[0]), 0, e)


@njit(cache=True)
def noise_logpdf_many(
    kind: int, p: NDArray[np.float64], e: NDArray[np.float64]
) -> NDArray[np.float64]:
    """:func:`noise_logpdf` over an array of errors e (K,) -> (K,) (tests and tools)."""
    out = np.empty(e.shape[0])
    p2 = p.reshape(1, p.shape[0])
    for i in range(e.shape[0]):
        out[i] = noise_logpdf_row(kind, p2, 0, e[i])
    return out
