"""Importance sampling (paper eq. 42-46): moments of a target known only up to a constant.

To estimate ``E_p[x]`` (eq. 40) when sampling ``p`` is hard, draw ``x_i ~ q`` from a proposal
and weight each sample by ``w_i = p(x_i) / q(x_i)`` (eq. 44), so that ``E_p[x] = E_q[w x]``
(eq. 45). With an unnormalised target ``p~ = Z p`` the weights are normalised,
``wbar_i = w_i / sum_j w_j`` (self-normalised importance sampling), which gives the weighted
particle approximation of eq. 46, and ``mean(w_i)`` estimates ``Z``. Everything is computed in
the log domain. This is the building block the particle filter applies recursively
(eq. 47-51, :mod:`roboloc.filters.particle`).
"""

from __future__ import annotations

import numbers
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import logsumexp

from roboloc.errors import ConfigError, NumericalError, ShapeError

__all__ = ["ImportanceResult", "importance_sample"]

Array = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class ImportanceResult:
    """Output of :func:`importance_sample`.

    Attributes
    ----------
    x : ndarray, shape (N, n)
        Samples drawn from the proposal q.
    log_w : ndarray, shape (N,)
        Unnormalised log weights ``log p~(x_i) - log q(x_i)`` (eq. 44).
    weights : ndarray, shape (N,)
        Normalised weights ``wbar_i`` (sum to one), the weights of eq. 46.
    mean : ndarray, shape (n,)
        Self-normalised estimate of ``E_p[x]``, ``sum_i wbar_i x_i`` (eq. 45).
    cov : ndarray, shape (n, n)
        Self-normalised estimate of ``Cov_p[x]``, ``sum_i wbar_i (x_i - mean)(x_i - mean)'``.
    ess : float
        Effective sample size ``1 / sum_i wbar_i^2``, in [1, N].
    log_z : float
        Log of the normalising-constant estimate ``Zhat = (1/N) sum_i w_i`` (unbiased for
        ``Z = int p~``); ``log_z = logsumexp(log_w) - log N``.
    log_z_se : float
        Standard error of ``log_z`` by the delta method, ``sd(w) / (sqrt(N) mean(w))``.
    mean_se : ndarray, shape (n,)
        Monte Carlo standard error of ``mean``: the square root of the diagonal of
        :attr:`mean_cov`.
    mean_cov : ndarray, shape (n, n)
        Delta-method covariance of the self-normalised mean,
        ``sum_i wbar_i^2 (x_i - mean)(x_i - mean)'`` (asymptotically exact as N grows).
    """

    x: Array
    log_w: Array
    weights: Array
    mean: Array
    cov: Array
    ess: float
    log_z: float
    log_z_se: float
    mean_se: Array
    mean_cov: Array

    @property
    def n(self) -> int:
        """Number of samples N."""
        return int(self.x.shape[0])


def _as_samples(x: ArrayLike, n: int) -> Array:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2 or a.shape[0] != n:
        raise ShapeError(
            f"proposal_sample: expected samples of shape ({n}, d) or ({n},), got {np.shape(x)}"
        )
    if not np.all(np.isfinite(a)):
        raise NumericalError("proposal_sample: returned non-finite samples (NaN or inf)")
    return a


def _as_logpdf(v: ArrayLike, n: int, name: str) -> Array:
    a = np.asarray(v, dtype=np.float64)
    if a.shape != (n,):
        a = a.reshape(-1) if a.size == n else a
    if a.shape != (n,):
        raise ShapeError(f"{name}: expected log densities of shape ({n},), got {np.shape(v)}")
    if np.any(np.isnan(a)):
        i = int(np.flatnonzero(np.isnan(a))[0])
        raise NumericalError(f"{name}: returned NaN at sample {i}")
    return a


def importance_sample(
    log_target: Callable[[Array], Array],
    proposal_sample: Callable[[int, np.random.Generator], Array],
    proposal_logpdf: Callable[[Array], Array],
    n: int,
    rng: np.random.Generator,
) -> ImportanceResult:
    """Self-normalised importance sampling of a (possibly unnormalised) target (eq. 42-46).

    Parameters
    ----------
    log_target : callable, x (N, d) -> (N,)
        ``log p~(x)``, the target log density up to an additive constant ``log Z``.
    proposal_sample : callable, (n, rng) -> (N, d) or (N,)
        Draws ``n`` samples from the proposal q using ``rng``.
    proposal_logpdf : callable, x (N, d) -> (N,)
        ``log q(x)``, normalised; must be finite wherever q draws samples.
    n : int
        Number of samples N >= 1.
    rng : numpy.random.Generator
        The only source of randomness.

    Returns
    -------
    ImportanceResult
        Samples, weights (eq. 44, 46), the mean estimate (eq. 45) with its delta-method
        standard error, the covariance, the ESS and ``log Zhat``.

    Raises
    ------
    ConfigError
        If ``n`` is not an int >= 1.
    ShapeError
        If a callable returns the wrong shape.
    NumericalError
        If a log density is NaN, the target is ``+inf``, the proposal density is ``-inf`` at
        one of its own samples, or every weight is zero (the target has no mass where q
        samples: use a wider proposal).
    """
    if isinstance(n, bool) or not isinstance(n, numbers.Integral) or int(n) < 1:
        raise ConfigError(f"n: expected an int >= 1 samples, got {n!r}")
    n = int(n)
    x = _as_samples(proposal_sample(n, rng), n)
    lp = _as_logpdf(log_target(x), n, "log_target")
    lq = _as_logpdf(proposal_logpdf(x), n, "proposal_logpdf")
    if np.any(lp == np.inf):
        raise NumericalError("log_target: returned +inf; the target must be a finite density")
    if np.any(~np.isfinite(lq)):
        i = int(np.flatnonzero(~np.isfinite(lq))[0])
        raise NumericalError(
            f"proposal_logpdf: got {lq[i]} at sample {i}, which the proposal itself drew; "
            "q must have a finite density on its samples"
        )
    log_w = lp - lq
    total = float(logsumexp(log_w))
    if not np.isfinite(total):
        raise NumericalError(
            f"importance weights: all {n} weights are zero (log_target is -inf at every "
            "sample); the proposal does not cover the target, use a wider proposal"
        )
    lwn = log_w - total
    w = np.exp(lwn)
    mean = w @ x
    d = x - mean
    cov = (d * w[:, None]).T @ d
    cov = 0.5 * (cov + cov.T)
    w2 = w * w
    mean_cov = (d * w2[:, None]).T @ d
    mean_cov = 0.5 * (mean_cov + mean_cov.T)
    ess = float(1.0 / np.sum(w2))
    log_z = total - float(np.log(n))
    # delta method on log(mean w): Var = Var(w) / (N mean(w)^2) = (N sum wbar^2 - 1) / N.
    log_z_se = float(np.sqrt(max(n * np.sum(w2) - 1.0, 0.0) / n))
    return ImportanceResult(
        x=x,
        log_w=log_w,
        weights=w,
        mean=mean,
        cov=cov,
        ess=ess,
        log_z=log_z,
        log_z_se=log_z_se,
        mean_se=np.sqrt(np.diag(mean_cov)),
        mean_cov=mean_cov,
    )
