"""NEES / NIS helpers against closed forms and chi-square sampling."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from roboloc.errors import ShapeError
from roboloc.eval import chi2_bounds, consistency_summary, nees


def test_nees_matches_explicit_inverse():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(5, 3, 3))
    P = A @ A.transpose(0, 2, 1) + np.eye(3)
    e = rng.normal(size=(5, 3))
    ref = [ei @ np.linalg.inv(Pi) @ ei for ei, Pi in zip(e, P, strict=True)]
    np.testing.assert_allclose(nees(e, P), ref, rtol=1e-10)
    with pytest.raises(ShapeError, match="nees"):
        nees(e, P[:, :2, :2])


def test_consistent_errors_stay_in_bounds_at_nominal_rate():
    rng = np.random.default_rng(1)
    M, T, d = 20, 400, 2
    P = np.tile(np.diag([0.5, 2.0]), (T, 1, 1))
    L = np.linalg.cholesky(P[0])
    vals = np.stack([nees(rng.normal(size=(T, d)) @ L.T, P) for _ in range(M)])
    s = consistency_summary(vals, d)
    assert s.lower == pytest.approx(chi2.ppf(0.025, M * d) / M)
    # fraction inside: binomial(T, 0.95) -> within 4 standard errors
    assert abs(s.in_bounds_frac - 0.95) < 4 * np.sqrt(0.95 * 0.05 / T)
    assert abs(s.mean - d) < 4 * np.sqrt(2 * d / (M * T))
    # an overconfident filter (covariance 4x too small) is caught
    bad = consistency_summary(vals * 4.0, d)
    assert bad.in_bounds_frac < 0.2


def test_bounds_single_run():
    lo, hi = chi2_bounds(3, 1, 0.9)
    assert (lo, hi) == pytest.approx((chi2.ppf(0.05, 3), chi2.ppf(0.95, 3)))
