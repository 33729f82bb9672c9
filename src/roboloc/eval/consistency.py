"""Filter consistency: NEES and NIS against their chi-square bounds.

A consistent filter's normalised estimation error squared (NEES) is chi-square distributed with
``d`` degrees of freedom (the state dimension compared); averaged over ``M`` Monte Carlo runs,
``M * mean NEES`` is chi-square with ``M d`` degrees of freedom. The same holds for the
normalised innovation squared (NIS) with the measurement dimension.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.stats import chi2

from roboloc.errors import ConfigError, ShapeError

__all__ = ["ConsistencySummary", "chi2_bounds", "consistency_summary", "nees"]

Array = NDArray[np.float64]


def nees(error: ArrayLike, cov: ArrayLike) -> Array:
    """Normalised estimation error squared e' P^-1 e per step.

    Parameters
    ----------
    error : array_like, shape (T, d)
        Estimate minus truth.
    cov : array_like, shape (T, d, d)
        The filter's covariance of that estimate.

    Returns
    -------
    ndarray, shape (T,)
    """
    e = np.asarray(error, dtype=np.float64)
    P = np.asarray(cov, dtype=np.float64)
    if e.ndim != 2 or P.shape != (*e.shape, e.shape[1]):
        raise ShapeError(
            f"nees: expected error (T, d) and cov (T, d, d), got {e.shape} and {P.shape}"
        )
    sol = np.linalg.solve(P, e[..., None])[..., 0]
    return np.asarray(np.einsum("ti,ti->t", e, sol))


def chi2_bounds(dof: int, n_runs: int = 1, prob: float = 0.95) -> tuple[float, float]:
    """Two-sided ``prob`` bounds on the average of ``n_runs`` chi-square(dof) variables."""
    if dof < 1 or n_runs < 1:
        raise ConfigError(f"chi2_bounds: expected dof >= 1 and n_runs >= 1, got {dof}, {n_runs}")
    if not 0.0 < prob < 1.0:
        raise ConfigError(f"prob: expected a probability in (0, 1), got {prob}")
    a = 0.5 * (1.0 - prob)
    k = dof * n_runs
    return float(chi2.ppf(a, k) / n_runs), float(chi2.ppf(1.0 - a, k) / n_runs)


@dataclass(frozen=True)
class ConsistencySummary:
    """Mean of a chi-square statistic, its expectation and the fraction inside the bounds."""

    mean: float
    expected: float
    lower: float
    upper: float
    in_bounds_frac: float


def consistency_summary(values: ArrayLike, dof: int, prob: float = 0.95) -> ConsistencySummary:
    """Summarise per-step NEES or NIS values (T,) or (M runs, T) against chi-square bounds.

    ``in_bounds_frac`` is the fraction of steps whose run-average lies within the two-sided
    ``prob`` bounds for ``M`` runs; about ``prob`` for a consistent filter.
    """
    v = np.asarray(values, dtype=np.float64)
    if v.ndim == 1:
        v = v[None, :]
    if v.ndim != 2 or v.size == 0:
        raise ShapeError(f"values: expected (T,) or (M, T) with T >= 1, got {v.shape}")
    lo, hi = chi2_bounds(dof, v.shape[0], prob)
    avg = v.mean(axis=0)
    inside = float(np.mean((avg >= lo) & (avg <= hi)))
    return ConsistencySummary(float(v.mean()), float(dof), lo, hi, inside)
