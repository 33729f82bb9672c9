"""Fusion of independent Gaussian estimates by inverse-variance weighting (paper Sec. II-III).

Two (or n) statistically independent, unbiased estimates of the same quantity are combined
linearly with weights proportional to their confidence, the inverse of their variance. With
equal variances the weights are equal (eq. 6) and the fused variance is sigma^2 / n (eq. 13-15);
with two different variances the weights are those of eq. 16-17, which rewritten as a correction
of the prediction give the Kalman form eq. 18 with the gain eq. 19. The vector form fuses
Gaussians ``N(m_i, P_i)`` in information form: ``P = (sum P_i^-1)^-1``,
``m = P sum P_i^-1 m_i``, the generalised-least-squares solution of the stacked system.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import cho_factor, cho_solve

from roboloc.core.belief import Gaussian
from roboloc.core.validate import as_covariance
from roboloc.errors import DataError, ModelError, ShapeError

__all__ = [
    "fuse_gaussians",
    "fuse_scalar",
    "fusion_weights",
    "kalman_blend_scalar",
    "kalman_gain_scalar",
]

Array = NDArray[np.float64]


def _positive_variances(variances: ArrayLike, name: str) -> Array:
    v = np.asarray(variances, dtype=np.float64)
    if v.ndim == 0:
        v = v.reshape(1)
    if v.ndim != 1 or v.shape[0] < 1:
        raise ShapeError(f"{name}: expected shape (k,) with k >= 1, got {v.shape}")
    if not np.all(np.isfinite(v)):
        i = int(np.flatnonzero(~np.isfinite(v))[0])
        raise DataError(f"{name}: expected finite variances, got {v[i]} at index {i}")
    if np.any(v <= 0.0):
        i = int(np.flatnonzero(v <= 0.0)[0])
        raise ModelError(f"{name}: expected variances > 0, got {v[i]} at index {i}")
    return v


def fusion_weights(variances: ArrayLike) -> Array:
    """Inverse-variance weights of ``k`` independent estimates (eq. 16-17 generalised).

    Parameters
    ----------
    variances : array_like, shape (k,)
        Variances sigma_i^2 > 0 of the estimates (units of the estimate squared).

    Returns
    -------
    ndarray, shape (k,)
        ``w_i = (1 / sigma_i^2) / sum_j (1 / sigma_j^2)``; they sum to one (eq. 17). For
        ``k = 2`` they are ``sigma_m^2 / (sigma_p^2 + sigma_m^2)`` and
        ``sigma_p^2 / (sigma_p^2 + sigma_m^2)`` (eq. 16); for equal variances ``1 / k`` (eq. 6).
    """
    v = _positive_variances(variances, "variances")
    # Scale by the smallest variance first so that very small / large variances do not overflow.
    info = v.min() / v
    return np.asarray(info / info.sum())


def fuse_scalar(means: ArrayLike, variances: ArrayLike) -> tuple[Any, float]:
    """Fuse ``k`` independent scalar estimates by inverse-variance weighting.

    Parameters
    ----------
    means : array_like, shape (k,) or (k, ...)
        The estimates x_i (e.g. ``[x_p(t), x_m(t)]``). Extra trailing axes are fused
        independently with the same variances (e.g. many Monte Carlo draws at once).
    variances : array_like, shape (k,)
        Their variances sigma_i^2 > 0.

    Returns
    -------
    mean : float or ndarray of shape (...)
        ``sum_i w_i x_i`` with the weights of :func:`fusion_weights` (eq. 6 / eq. 16).
    variance : float
        ``1 / sum_i (1 / sigma_i^2)``; ``sigma^2 / k`` for equal variances (eq. 13-15) and
        ``sigma_p^2 sigma_m^2 / (sigma_p^2 + sigma_m^2)`` for two (= eq. 24 with K of eq. 19).

    Raises
    ------
    ShapeError
        If ``means`` does not have ``k`` rows.
    ModelError
        If a variance is not positive.
    DataError
        If a mean or variance is not finite.
    """
    v = _positive_variances(variances, "variances")
    x = np.asarray(means, dtype=np.float64)
    if x.ndim == 0:
        x = x.reshape(1)
    if x.shape[0] != v.shape[0]:
        raise ShapeError(
            f"means: expected {v.shape[0]} estimates (one per variance) on axis 0, got shape "
            f"{x.shape}"
        )
    if not np.all(np.isfinite(x)):
        raise DataError("means: expected finite estimates, got NaN or inf")
    w = fusion_weights(v)
    mean = np.tensordot(w, x, axes=(0, 0))
    var = float(v.min() / np.sum(v.min() / v))
    return (float(mean) if np.ndim(mean) == 0 else np.asarray(mean)), var


def kalman_gain_scalar(sigma_p2: float, sigma_m2: float) -> float:
    """The scalar Kalman gain, eq. 19: ``K = sigma_p^2 / (sigma_p^2 + sigma_m^2)``.

    Parameters
    ----------
    sigma_p2 : float
        Variance of the prediction x_p(t) (>= 0).
    sigma_m2 : float
        Variance of the measurement x_m(t) (> 0).

    Returns
    -------
    float
        K in [0, 1); the weight of the measurement in eq. 16 and of the innovation in eq. 18.
    """
    sp = float(sigma_p2)
    sm = float(sigma_m2)
    if not (np.isfinite(sp) and sp >= 0.0):
        raise ModelError(f"sigma_p2: expected a finite variance >= 0, got {sigma_p2!r}")
    if not (np.isfinite(sm) and sm > 0.0):
        raise ModelError(f"sigma_m2: expected a finite variance > 0, got {sigma_m2!r}")
    return sp / (sp + sm)


def kalman_blend_scalar(
    x_p: float, sigma_p2: float, x_m: float, sigma_m2: float
) -> tuple[float, float]:
    """Two-input fusion in the Kalman form, eq. 18-19 (and the variance eq. 24).

    Parameters
    ----------
    x_p, sigma_p2 : float
        Prediction and its variance.
    x_m, sigma_m2 : float
        Measurement and its variance.

    Returns
    -------
    x_hat : float
        ``x_p + K (x_m - x_p)`` (eq. 18), equal to the weighted mean of eq. 16.
    variance : float
        ``(1 - K) sigma_p^2`` (eq. 24), equal to the fused variance of :func:`fuse_scalar`.
    """
    K = kalman_gain_scalar(sigma_p2, sigma_m2)
    if not (np.isfinite(x_p) and np.isfinite(x_m)):
        raise DataError(f"x_p, x_m: expected finite values, got x_p={x_p!r}, x_m={x_m!r}")
    return float(x_p) + K * (float(x_m) - float(x_p)), (1.0 - K) * float(sigma_p2)


def fuse_gaussians(estimates: Any, covs: ArrayLike | None = None) -> Gaussian:
    """Fuse ``k`` independent Gaussian estimates of the same n-vector in information form.

    Parameters
    ----------
    estimates : sequence of Gaussian, or array_like of shape (k, n)
        Either the ``k`` Gaussian estimates, or their means when ``covs`` is given.
    covs : array_like, shape (k, n, n), optional
        Positive-definite covariances of the means (required with an array of means).

    Returns
    -------
    Gaussian
        ``N(m, P)`` with ``P = (sum_i P_i^-1)^-1`` and ``m = P sum_i P_i^-1 m_i`` (eq. 16 and
        13 in matrix form), computed with Cholesky solves. It equals the generalised
        least-squares solution of the stacked system ``m_i = x + v_i``, ``v_i ~ N(0, P_i)``.

    Raises
    ------
    ShapeError
        If the means and covariances do not have matching shapes.
    ModelError
        If a covariance is not symmetric positive definite; the message names ``covs[i]``.
    """
    if covs is None:
        if isinstance(estimates, Gaussian):
            estimates = [estimates]
        if not isinstance(estimates, Sequence) or not all(
            isinstance(g, Gaussian) for g in estimates
        ):
            raise ShapeError(
                "estimates: expected a sequence of Gaussian, or an array of means (k, n) "
                f"together with covs (k, n, n); got {type(estimates).__name__} and covs=None"
            )
        if len(estimates) == 0:
            raise ShapeError("estimates: expected at least one Gaussian, got an empty sequence")
        n0 = estimates[0].dim
        for i, g in enumerate(estimates):
            if g.dim != n0:
                raise ShapeError(
                    f"estimates[{i}]: expected dimension {n0} like estimates[0], got {g.dim}"
                )
        means = np.stack([g.mean for g in estimates])
        cov_arr = np.stack([g.cov for g in estimates])
    else:
        means = np.asarray(estimates, dtype=np.float64)
        cov_arr = np.asarray(covs, dtype=np.float64)
        if means.ndim == 1:
            means = means[:, None]
        if means.ndim != 2 or means.shape[0] < 1:
            raise ShapeError(f"means: expected shape (k, n) with k >= 1, got {means.shape}")
        k, n = means.shape
        if cov_arr.ndim == 1 and n == 1:
            cov_arr = cov_arr[:, None, None]
        if cov_arr.shape != (k, n, n):
            raise ShapeError(
                f"covs: expected shape ({k}, {n}, {n}) to match means {means.shape}, "
                f"got {cov_arr.shape}"
            )
        if not np.all(np.isfinite(means)):
            raise DataError("means: expected finite values, got NaN or inf")
    k, n = means.shape
    info = np.zeros((n, n))
    info_vec = np.zeros(n)
    eye = np.eye(n)
    for i in range(k):
        Pi = as_covariance(cov_arr[i], f"covs[{i}]", n, allow_singular=False)
        try:
            cf = cho_factor(Pi, lower=True)
        except np.linalg.LinAlgError:  # pragma: no cover - as_covariance already checked
            raise ModelError(f"covs[{i}]: expected a positive definite matrix") from None
        info += cho_solve(cf, eye)
        info_vec += cho_solve(cf, means[i])
    info = 0.5 * (info + info.T)
    cf = cho_factor(info, lower=True)
    P = cho_solve(cf, eye)
    P = 0.5 * (P + P.T)
    m = cho_solve(cf, info_vec)
    return Gaussian.trusted(np.asarray(m), np.asarray(P))
