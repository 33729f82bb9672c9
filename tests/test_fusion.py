"""Inverse-variance fusion (paper eq. 6, 13-19) against closed forms, GLS and Monte Carlo."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import chi2, norm

from roboloc.core.belief import Gaussian
from roboloc.errors import DataError, ModelError, RobolocError, ShapeError
from roboloc.filters.fusion import (
    fuse_gaussians,
    fuse_scalar,
    fusion_weights,
    kalman_blend_scalar,
    kalman_gain_scalar,
)


@pytest.mark.parametrize("n", [1, 2, 3, 10, 100])
def test_equal_variances_give_mean_and_sigma2_over_n(n: int) -> None:
    rng = np.random.default_rng(n)
    x = rng.normal(2.0, 1.0, n)
    sigma2 = 0.36
    mean, var = fuse_scalar(x, np.full(n, sigma2))
    assert mean == pytest.approx(np.sum(x) / n, rel=1e-14)  # eq. 6
    assert var == pytest.approx(sigma2 / n, rel=1e-14)  # eq. 14-15
    np.testing.assert_allclose(fusion_weights(np.full(n, sigma2)), np.full(n, 1.0 / n))


def test_two_inputs_equal_eq16_and_eq18() -> None:
    x_p, s_p = 3.2, 0.5
    x_m, s_m = 2.7, 0.2
    by_eq16 = s_m / (s_p + s_m) * x_p + s_p / (s_p + s_m) * x_m
    mean, var = fuse_scalar([x_p, x_m], [s_p, s_m])
    assert mean == pytest.approx(by_eq16, rel=1e-14)
    assert var == pytest.approx(s_p * s_m / (s_p + s_m), rel=1e-14)
    w = fusion_weights([s_p, s_m])
    assert w.sum() == pytest.approx(1.0, abs=1e-15)  # eq. 17
    gain = kalman_gain_scalar(s_p, s_m)
    assert gain == pytest.approx(s_p / (s_p + s_m), rel=1e-15)  # eq. 19
    x_hat, c_var = kalman_blend_scalar(x_p, s_p, x_m, s_m)
    assert x_hat == pytest.approx(x_p + gain * (x_m - x_p), rel=1e-15)  # eq. 18
    assert x_hat == pytest.approx(by_eq16, rel=1e-14)
    assert c_var == pytest.approx(var, rel=1e-14)  # eq. 24 == fused variance


def test_monte_carlo_variance_matches_predicted_fused_variance() -> None:
    rng = np.random.default_rng(20260101)
    theta = 1.25
    variances = np.array([0.04, 0.25, 0.09, 1.0])
    M = 20_000
    draws = theta + np.sqrt(variances)[:, None] * rng.standard_normal((variances.size, M))
    fused, var = fuse_scalar(draws, variances)
    assert fused.shape == (M,)
    assert var == pytest.approx(1.0 / np.sum(1.0 / variances), rel=1e-14)
    # Unbiased (eq. 11): the sample mean is N(theta, var / M).
    z = (fused.mean() - theta) / np.sqrt(var / M)
    assert abs(z) < norm.ppf(1 - 1e-3 / 2)
    # (M - 1) s^2 / var ~ chi2(M - 1) for the fused estimates.
    stat = (M - 1) * fused.var(ddof=1) / var
    assert chi2.ppf(5e-4, M - 1) < stat < chi2.ppf(1 - 5e-4, M - 1)
    # The fused variance is below that of the best input (the point of eq. 13-16).
    assert var < variances.min()


def _gls(means: np.ndarray, covs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Stacked generalised least squares m_i = x + v_i, solved by whitening + lstsq."""
    k = means.shape[0]
    A_rows, b_rows = [], []
    for i in range(k):
        Linv = np.linalg.inv(np.linalg.cholesky(covs[i]))
        A_rows.append(Linv)
        b_rows.append(Linv @ means[i])
    A = np.vstack(A_rows)
    b = np.concatenate(b_rows)
    x, *_ = np.linalg.lstsq(A, b, rcond=None)
    cov = np.linalg.inv(A.T @ A)
    return x, cov


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_vector_fusion_equals_stacked_gls(seed: int) -> None:
    rng = np.random.default_rng(seed)
    k, n = 4, 3
    means = rng.normal(size=(k, n))
    covs = np.empty((k, n, n))
    for i in range(k):
        A = rng.normal(size=(n, n))
        covs[i] = A @ A.T + 0.1 * np.eye(n)
    g = fuse_gaussians(means, covs)
    x_ref, cov_ref = _gls(means, covs)
    np.testing.assert_allclose(g.mean, x_ref, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(g.cov, cov_ref, rtol=1e-9, atol=1e-12)
    # Same result from a sequence of Gaussian.
    g2 = fuse_gaussians([Gaussian(means[i], covs[i]) for i in range(k)])
    np.testing.assert_allclose(g2.mean, g.mean, rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(g2.cov, g.cov, rtol=1e-13, atol=1e-14)


def test_vector_fusion_reduces_to_scalar() -> None:
    means = np.array([[1.0], [2.0], [4.0]])
    variances = np.array([0.5, 1.0, 2.0])
    g = fuse_gaussians(means, variances[:, None, None])
    mean, var = fuse_scalar(means[:, 0], variances)
    assert g.mean[0] == pytest.approx(mean, rel=1e-14)
    assert g.cov[0, 0] == pytest.approx(var, rel=1e-14)


@settings(max_examples=50, deadline=None, derandomize=True)
@given(
    st.lists(st.floats(1e-3, 1e3), min_size=1, max_size=8),
    st.floats(-100, 100),
)
def test_property_fused_variance_below_each_input(variances: list[float], x: float) -> None:
    v = np.asarray(variances)
    mean, var = fuse_scalar(np.full(v.size, x), v)
    assert var <= v.min() * (1 + 1e-12)
    assert mean == pytest.approx(x, rel=1e-12, abs=1e-12)
    assert var == pytest.approx(1.0 / np.sum(1.0 / v), rel=1e-12)


def test_bad_inputs_name_the_argument() -> None:
    with pytest.raises(ModelError, match="variances"):
        fuse_scalar([1.0, 2.0], [1.0, 0.0])
    with pytest.raises(ModelError, match="variances"):
        fuse_scalar([1.0, 2.0], [1.0, -2.0])
    with pytest.raises(ShapeError, match="means"):
        fuse_scalar([1.0, 2.0, 3.0], [1.0, 2.0])
    with pytest.raises(DataError, match="variances"):
        fuse_scalar([1.0, 2.0], [1.0, np.nan])
    with pytest.raises(ModelError, match="sigma_m2"):
        kalman_gain_scalar(1.0, 0.0)
    with pytest.raises(ModelError, match="sigma_p2"):
        kalman_gain_scalar(-1.0, 1.0)
    bad = np.array([np.eye(2), [[1.0, 2.0], [2.0, 1.0]]])  # second is indefinite
    with pytest.raises(ModelError, match=r"covs\[1\]"):
        fuse_gaussians(np.zeros((2, 2)), bad)
    with pytest.raises(ShapeError, match="covs"):
        fuse_gaussians(np.zeros((2, 2)), np.stack([np.eye(3)] * 2))
    with pytest.raises(ShapeError, match="estimates"):
        fuse_gaussians([Gaussian([0.0], [[1.0]]), Gaussian([0.0, 1.0], np.eye(2))])
    with pytest.raises(RobolocError):
        fuse_gaussians([])
