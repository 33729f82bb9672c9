"""Importance sampling (eq. 42-46) against closed forms.

Targets are Gaussians with known mean, covariance and normalising constant; proposals are a
wider Gaussian and a Student-t (scipy's densities are the independent reference). The reported
standard error is checked against the empirical spread of the estimate over repeated runs.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from roboloc.errors import ConfigError, NumericalError, ShapeError
from roboloc.filters.importance import ImportanceResult, importance_sample

MU = np.array([1.0, -2.0])
SIG = np.array([[1.0, 0.6], [0.6, 2.0]])
LOG_Z = 3.7  # the target is exp(LOG_Z) * N(MU, SIG)
TARGET = stats.multivariate_normal(MU, SIG)


def log_target(x: np.ndarray) -> np.ndarray:
    return TARGET.logpdf(x) + LOG_Z


GAUSS_Q = stats.multivariate_normal(np.array([0.5, -1.5]), 4.0 * np.eye(2))
T_Q = stats.multivariate_t(np.zeros(2), 3.0 * np.eye(2), df=4)


def _gauss_sample(n: int, rng: np.random.Generator) -> np.ndarray:
    return GAUSS_Q.rvs(size=n, random_state=rng).reshape(n, 2)


def _t_sample(n: int, rng: np.random.Generator) -> np.ndarray:
    return T_Q.rvs(size=n, random_state=rng).reshape(n, 2)


PROPOSALS = {
    "gaussian": (_gauss_sample, GAUSS_Q.logpdf),
    "student-t": (_t_sample, T_Q.logpdf),
}


@pytest.mark.parametrize("qname", sorted(PROPOSALS))
def test_moments_and_normaliser_match_closed_form(qname: str) -> None:
    sample, logq = PROPOSALS[qname]
    res = importance_sample(log_target, sample, logq, 20000, np.random.default_rng(1))
    assert isinstance(res, ImportanceResult)
    assert res.x.shape == (20000, 2) and res.log_w.shape == (20000,)
    assert np.isclose(res.weights.sum(), 1.0)
    assert 1.0 <= res.ess <= 20000
    # mean within 4 reported standard errors of the truth
    assert np.all(np.abs(res.mean - MU) < 4.0 * res.mean_se), (res.mean, res.mean_se)
    # covariance: delta-method SE of the self-normalised second moments
    d = res.x - res.mean
    for i, j in [(0, 0), (0, 1), (1, 1)]:
        g = d[:, i] * d[:, j] - res.cov[i, j]
        se = np.sqrt(np.sum(res.weights**2 * g**2))
        assert abs(res.cov[i, j] - SIG[i, j]) < 4.0 * se
    # log Z within 4 standard errors
    assert abs(res.log_z - LOG_Z) < 4.0 * res.log_z_se
    assert res.log_z_se < 0.05


def test_reported_se_matches_spread_over_repeats() -> None:
    sample, logq = PROPOSALS["student-t"]
    reps, n = 300, 2000
    rng = np.random.default_rng(7)
    means = np.empty((reps, 2))
    ses = np.empty((reps, 2))
    log_z = np.empty(reps)
    log_z_se = np.empty(reps)
    for r in range(reps):
        res = importance_sample(log_target, sample, logq, n, rng)
        means[r], ses[r] = res.mean, res.mean_se
        log_z[r], log_z_se[r] = res.log_z, res.log_z_se
    spread = means.std(axis=0, ddof=1)
    # sample sd of 300 estimates has relative SE ~ 1/sqrt(600) ~ 4 %; allow 20 %
    assert np.all(np.abs(np.median(ses, axis=0) / spread - 1.0) < 0.2), (ses.mean(0), spread)
    assert abs(np.median(log_z_se) / log_z.std(ddof=1) - 1.0) < 0.2
    # estimates are centred on the truth (bias of self-normalised IS is O(1/N))
    assert np.all(np.abs(means.mean(axis=0) - MU) < 4.0 * spread / np.sqrt(reps))
    # Zhat is unbiased for Z (log Zhat is biased low by ~ se^2 / 2)
    zhat = np.exp(log_z - LOG_Z)
    assert abs(zhat.mean() - 1.0) < 4.0 * zhat.std(ddof=1) / np.sqrt(reps)


def test_one_dimensional_samples_and_exact_proposal() -> None:
    # proposal == target (normalised): all weights equal, ESS = N, log Z = 0 exactly
    res = importance_sample(
        lambda x: stats.norm.logpdf(x[:, 0], 2.0, 0.5),
        lambda n, rng: rng.normal(2.0, 0.5, size=n),
        lambda x: stats.norm.logpdf(x[:, 0], 2.0, 0.5),
        500,
        np.random.default_rng(3),
    )
    assert res.x.shape == (500, 1)
    assert np.isclose(res.ess, 500.0)
    assert np.isclose(res.log_z, 0.0, atol=1e-12)
    assert np.isclose(res.mean_se[0], res.x[:, 0].std() / np.sqrt(500))


def test_determinism() -> None:
    sample, logq = PROPOSALS["gaussian"]
    a = importance_sample(log_target, sample, logq, 100, np.random.default_rng(5))
    b = importance_sample(log_target, sample, logq, 100, np.random.default_rng(5))
    c = importance_sample(log_target, sample, logq, 100, np.random.default_rng(6))
    assert np.array_equal(a.x, b.x) and np.array_equal(a.log_w, b.log_w)
    assert not np.array_equal(a.x, c.x)


def test_bad_input() -> None:
    sample, logq = PROPOSALS["gaussian"]
    rng = np.random.default_rng(0)
    for n in (0, -3, 2.5, True):
        with pytest.raises(ConfigError, match=rf"n: expected an int >= 1.*{n!r}"):
            importance_sample(log_target, sample, logq, n, rng)  # type: ignore[arg-type]
    with pytest.raises(NumericalError, match="all 10 weights are zero"):
        importance_sample(lambda x: np.full(len(x), -np.inf), sample, logq, 10, rng)
    with pytest.raises(NumericalError, match="log_target: returned NaN"):
        importance_sample(lambda x: np.full(len(x), np.nan), sample, logq, 10, rng)
    with pytest.raises(ShapeError, match="log_target"):
        importance_sample(lambda x: np.zeros(3), sample, logq, 10, rng)
    with pytest.raises(ShapeError, match="proposal_sample"):
        importance_sample(log_target, lambda n, r: np.zeros((n + 1, 2)), logq, 10, rng)
    with pytest.raises(NumericalError, match="proposal_logpdf"):
        importance_sample(log_target, sample, lambda x: np.full(len(x), -np.inf), 10, rng)
