"""Resampling schemes for particle filters: draw ancestor indices from a weighted particle set.

Sequential importance sampling (paper eq. 47-51) degenerates: after a few updates one weight
dominates. Resampling replaces the weighted set ``{x_i, w_i}`` by an equally weighted set whose
particle ``i`` appears ``N_i`` times, with ``E[N_i] = N_out * w_i`` (unbiased). The schemes
here differ only in the variance of the offspring counts ``N_i``:

- :func:`multinomial` — ``N_out`` independent draws; ``Var N_i = N_out w_i (1 - w_i)``.
- :func:`stratified` — one uniform draw per stratum ``[j, j+1) / N_out``.
- :func:`systematic` — one shared uniform offset for all strata; ``N_i`` is always
  ``floor(N_out w_i)`` or ``ceil(N_out w_i)``.
- :func:`residual` — ``floor(N_out w_i)`` copies deterministically, the remainder multinomially.

All are vectorised (``searchsorted`` on the cumulative weights), take weights that need not be
normalised, and draw randomness only from the passed generator.
"""

from __future__ import annotations

import numbers
from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from roboloc.errors import ConfigError, DataError, ShapeError

__all__ = [
    "RESAMPLERS",
    "Resampler",
    "get_resampler",
    "multinomial",
    "residual",
    "stratified",
    "systematic",
]

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Signature shared by every resampler: ``(weights (N,), rng, n_out=None) -> indices (n_out,)``.
Resampler = Callable[..., IntArray]


def _check_weights(weights: ArrayLike) -> Array:
    """Validate and normalise weights: 1-D, finite, non-negative, positive sum."""
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim != 1 or w.shape[0] < 1:
        raise ShapeError(f"weights: expected a non-empty 1-D array of shape (N,), got {w.shape}")
    bad = ~np.isfinite(w)
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise DataError(f"weights: expected finite values, got weights[{i}]={w[i]}")
    neg = w < 0.0
    if np.any(neg):
        i = int(np.flatnonzero(neg)[0])
        raise DataError(f"weights: expected non-negative values, got weights[{i}]={w[i]}")
    total = float(np.sum(w))
    if not total > 0.0:
        raise DataError(f"weights: expected a positive sum, got sum(weights)={total}")
    return w / total


def _check_n_out(n_out: int | None, n: int) -> int:
    if n_out is None:
        return n
    if isinstance(n_out, bool) or not isinstance(n_out, numbers.Integral) or int(n_out) < 0:
        raise ConfigError(f"n_out: expected an int >= 0, got {n_out!r}")
    return int(n_out)


def _inverse_cdf(w: Array, u: Array) -> IntArray:
    """Indices ``i`` with ``C_{i-1} <= u < C_i`` for the cumulative weights ``C`` of ``w``.

    ``w`` is normalised, ``u`` in [0, 1). The cumulative sum is divided by its last entry so
    that it ends at exactly 1.0 (round-off guard); zero-weight particles are never selected
    (``side="right"``), and a ``u`` that rounded up to 1.0 maps to the last particle with
    positive weight.
    """
    c = np.cumsum(w)
    c /= c[-1]
    idx = np.searchsorted(c, u, side="right")
    last = int(np.flatnonzero(w > 0.0)[-1])
    return np.minimum(idx, last).astype(np.int64)


def multinomial(weights: ArrayLike, rng: np.random.Generator, n_out: int | None = None) -> IntArray:
    """Multinomial resampling: ``n_out`` independent draws from the categorical ``w``.

    Parameters
    ----------
    weights : array_like, shape (N,)
        Non-negative, finite, positive sum; normalised internally.
    rng : numpy.random.Generator
        The only source of randomness.
    n_out : int, optional
        Number of indices to draw (default N).

    Returns
    -------
    ndarray of int64, shape (n_out,)
        Ancestor indices; offspring counts are Multinomial(n_out, w), so
        ``E N_i = n_out w_i`` and ``Var N_i = n_out w_i (1 - w_i)``.

    Raises
    ------
    ShapeError, DataError, ConfigError
        Bad shape; NaN / inf / negative weights or zero sum; bad ``n_out``.
    """
    w = _check_weights(weights)
    m = _check_n_out(n_out, w.shape[0])
    return _inverse_cdf(w, rng.random(m))


def stratified(weights: ArrayLike, rng: np.random.Generator, n_out: int | None = None) -> IntArray:
    """Stratified resampling: one uniform draw in each stratum ``[j, j + 1) / n_out``.

    Parameters
    ----------
    weights : array_like, shape (N,)
        Non-negative, finite, positive sum; normalised internally.
    rng : numpy.random.Generator
    n_out : int, optional
        Number of indices to draw (default N).

    Returns
    -------
    ndarray of int64, shape (n_out,)
        Ancestor indices in non-decreasing order; ``E N_i = n_out w_i`` and
        ``|N_i - n_out w_i| < 2``.
    """
    w = _check_weights(weights)
    m = _check_n_out(n_out, w.shape[0])
    u = (np.arange(m) + rng.random(m)) / max(m, 1)
    return _inverse_cdf(w, u)


def systematic(weights: ArrayLike, rng: np.random.Generator, n_out: int | None = None) -> IntArray:
    """Systematic resampling: points ``(j + U) / n_out``, ``U ~ U[0, 1)`` shared by all j.

    Parameters
    ----------
    weights : array_like, shape (N,)
        Non-negative, finite, positive sum; normalised internally.
    rng : numpy.random.Generator
    n_out : int, optional
        Number of indices to draw (default N).

    Returns
    -------
    ndarray of int64, shape (n_out,)
        Ancestor indices in non-decreasing order; ``E N_i = n_out w_i`` and ``N_i`` is
        ``floor(n_out w_i)`` or ``ceil(n_out w_i)``.
    """
    w = _check_weights(weights)
    m = _check_n_out(n_out, w.shape[0])
    u = (np.arange(m) + rng.random()) / max(m, 1)
    return _inverse_cdf(w, u)


def residual(weights: ArrayLike, rng: np.random.Generator, n_out: int | None = None) -> IntArray:
    """Residual resampling: ``floor(n_out w_i)`` copies, then multinomial on the residuals.

    Parameters
    ----------
    weights : array_like, shape (N,)
        Non-negative, finite, positive sum; normalised internally.
    rng : numpy.random.Generator
    n_out : int, optional
        Number of indices to draw (default N).

    Returns
    -------
    ndarray of int64, shape (n_out,)
        Ancestor indices; ``E N_i = n_out w_i`` and ``N_i >= floor(n_out w_i)``. The
        ``R = n_out - sum_i floor(n_out w_i)`` remaining draws are multinomial with weights
        proportional to ``n_out w_i - floor(n_out w_i)``.
    """
    w = _check_weights(weights)
    m = _check_n_out(n_out, w.shape[0])
    scaled = m * w
    base = np.floor(scaled)
    counts = base.astype(np.int64)
    rest = m - int(counts.sum())
    det = np.repeat(np.arange(w.shape[0], dtype=np.int64), counts)
    if rest <= 0:
        return det[:m]
    frac = scaled - base
    if not float(frac.sum()) > 0.0:  # round-off only: the residual mass vanished
        frac = w
    extra = _inverse_cdf(frac / frac.sum(), rng.random(rest))
    return np.concatenate([det, extra])


#: Resamplers by name, as accepted by ``ParticleFilter(resampler=...)``.
RESAMPLERS: dict[str, Resampler] = {
    "multinomial": multinomial,
    "residual": residual,
    "stratified": stratified,
    "systematic": systematic,
}


def get_resampler(name: str) -> Resampler:
    """Return the resampler called ``name``.

    Raises
    ------
    ConfigError
        If ``name`` is not a key of :data:`RESAMPLERS`; the message lists the valid names.
    """
    try:
        return RESAMPLERS[name]
    except (KeyError, TypeError):
        raise ConfigError(
            f"resampler: unknown name {name!r}; expected one of {sorted(RESAMPLERS)}"
        ) from None
