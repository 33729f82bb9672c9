"""Beliefs as values: a Gaussian ``(mean, cov)`` and a weighted particle set.

A filter step takes a belief and returns a new one; beliefs are never mutated. Both expose the
same summary (``mean``, ``cov``) so the run loop and evaluation treat every filter alike.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import logsumexp

from roboloc.core.validate import as_covariance, as_vector
from roboloc.errors import DataError, ShapeError

__all__ = ["Gaussian", "ParticleSet"]

Array = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Gaussian:
    """A Gaussian belief N(mean, cov).

    Parameters
    ----------
    mean : array_like, shape (n,)
        State mean, SI units.
    cov : array_like, shape (n, n)
        Symmetric positive semi-definite covariance.
    """

    mean: Array
    cov: Array

    def __post_init__(self) -> None:
        mean = as_vector(self.mean, "mean")
        cov = as_covariance(self.cov, "cov", mean.shape[0])
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "cov", cov)

    @classmethod
    def trusted(cls, mean: Array, cov: Array) -> Gaussian:
        """Build without validation (filters use this for their own, already valid outputs)."""
        g = object.__new__(cls)
        object.__setattr__(g, "mean", mean)
        object.__setattr__(g, "cov", cov)
        return g

    @property
    def dim(self) -> int:
        """State dimension n."""
        return int(self.mean.shape[0])

    def logpdf(self, x: ArrayLike) -> Array:
        """Log density at ``x`` of shape (..., n)."""
        x = np.asarray(x, dtype=np.float64)
        d = x - self.mean
        L = np.linalg.cholesky(self.cov)
        sol = np.linalg.solve(L, d[..., None])[..., 0] if d.ndim > 1 else np.linalg.solve(L, d)
        maha = np.sum(sol**2, axis=-1)
        logdet = 2.0 * np.sum(np.log(np.diag(L)))
        return np.asarray(-0.5 * (maha + logdet + self.dim * np.log(2.0 * np.pi)))

    def sample(self, n: int, rng: np.random.Generator) -> Array:
        """Draw ``n`` samples, shape (n, dim), from the passed generator."""
        return rng.multivariate_normal(self.mean, self.cov, size=n, method="cholesky")


@dataclass(frozen=True, eq=False)
class ParticleSet:
    """A weighted particle approximation of a belief (paper eq. 46).

    Parameters
    ----------
    x : array_like, shape (N, n)
        Particle states.
    log_w : array_like, shape (N,)
        Log weights, not necessarily normalised; ``-inf`` marks a dead particle.
    ess_pre : float
        Diagnostic set by particle filters: the effective sample size after the last weight
        update and before any resampling (NaN if not set). Its history shows SIS degeneracy.
    resampled : bool
        Diagnostic set by particle filters: whether this set was produced by resampling.
    """

    x: Array
    log_w: Array
    ess_pre: float = float("nan")
    resampled: bool = False
    _lw_norm: Array = field(init=False, repr=False)

    def __post_init__(self) -> None:
        x = np.asarray(self.x, dtype=np.float64)
        if x.ndim == 1:
            x = x[:, None]
        if x.ndim != 2:
            raise ShapeError(f"x: expected particles of shape (N, n), got {x.shape}")
        lw = np.asarray(self.log_w, dtype=np.float64)
        if lw.shape != (x.shape[0],):
            raise ShapeError(f"log_w: expected shape ({x.shape[0]},), got {lw.shape}")
        if np.any(np.isnan(lw)) or np.any(lw == np.inf):
            raise DataError("log_w: expected log weights in [-inf, inf), got NaN or +inf")
        total = logsumexp(lw) if lw.size else -np.inf
        if not np.isfinite(total):
            raise DataError("log_w: every particle has weight zero (all log weights are -inf)")
        object.__setattr__(self, "x", x)
        object.__setattr__(self, "log_w", lw)
        object.__setattr__(self, "_lw_norm", lw - total)

    @classmethod
    def trusted(
        cls,
        x: Array,
        log_w_normalised: Array,
        ess_pre: float = float("nan"),
        resampled: bool = False,
    ) -> ParticleSet:
        """Build without validation from log weights that already sum to one in the linear
        domain (particle filters use this for their own outputs)."""
        ps = object.__new__(cls)
        object.__setattr__(ps, "x", x)
        object.__setattr__(ps, "log_w", log_w_normalised)
        object.__setattr__(ps, "ess_pre", ess_pre)
        object.__setattr__(ps, "resampled", resampled)
        object.__setattr__(ps, "_lw_norm", log_w_normalised)
        return ps

    @classmethod
    def uniform(cls, x: ArrayLike) -> ParticleSet:
        """Equally weighted particles."""
        x = np.asarray(x, dtype=np.float64)
        n = x.shape[0]
        return cls(x, np.full(n, -np.log(n)))

    @property
    def n(self) -> int:
        """Number of particles N."""
        return int(self.x.shape[0])

    @property
    def dim(self) -> int:
        """State dimension n."""
        return int(self.x.shape[1])

    @property
    def log_weights(self) -> Array:
        """Normalised log weights (logsumexp = 0), shape (N,)."""
        return self._lw_norm

    @property
    def weights(self) -> Array:
        """Normalised weights, shape (N,), summing to one."""
        return np.exp(self._lw_norm)

    def ess(self) -> float:
        """Effective sample size 1 / sum(w_i^2), in [1, N]."""
        return float(np.exp(-logsumexp(2.0 * self._lw_norm)))

    @property
    def mean(self) -> Array:
        """Weighted mean (paper eq. 45 with self-normalised weights), shape (n,)."""
        return self.weights @ self.x

    @property
    def cov(self) -> Array:
        """Weighted covariance (biased, 1/sum(w) normalisation), shape (n, n)."""
        w = self.weights
        d = self.x - w @ self.x
        c = (d * w[:, None]).T @ d
        return np.asarray(0.5 * (c + c.T))

    def map_estimate(self) -> Array:
        """The particle with the largest weight, shape (n,)."""
        return np.asarray(self.x[int(np.argmax(self.log_w))].copy())
