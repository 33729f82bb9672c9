"""Tests of roboloc.calibrate.fit: MLE against scipy, recovery within CI, model selection."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import optimize, stats

from roboloc.calibrate.fit import (
    fit_families,
    fit_mixture2,
    fit_normal,
    fit_skew_normal,
    fit_student_t,
    flag_outliers,
)
from roboloc.errors import ConfigError, DataError
from roboloc.models.noise import Gaussian1D, GaussianMixture2, StudentT
from roboloc.rng import as_generator, spawn

Z = 3.3  # ~ 99.9 % two-sided Wald band


def _mixture(g, n, w2=0.2, m=(0.0, 0.5), s=(0.05, 0.1)):
    second = g.random(n) < w2
    return np.where(second, g.normal(m[1], s[1], n), g.normal(m[0], s[0], n)), second


@pytest.mark.parametrize("truth", ["normal", "student_t", "mixture2"])
def test_selection_picks_generating_family(truth):
    hits = 0
    reps = 5
    for g in spawn({"normal": 1, "student_t": 2, "mixture2": 3}[truth], reps):
        if truth == "normal":
            x = g.normal(0.1, 0.05, 2000)
        elif truth == "student_t":
            x = 0.1 + 0.05 * g.standard_t(3, 2000)
        else:
            x = _mixture(g, 2000)[0]
        hits += fit_families(x).selected_bic == truth
    assert hits >= 4


def test_student_t_matches_scipy_and_recovers_truth():
    g = as_generator(5)
    x = 0.1 + 0.05 * g.standard_t(3.0, 2000)
    fit = fit_student_t(x)
    nu, loc, scale = stats.t.fit(x)
    assert fit.params["nu"] == pytest.approx(nu, rel=1e-3)
    assert fit.params["loc"] == pytest.approx(loc, abs=1e-5)
    assert fit.params["scale"] == pytest.approx(scale, rel=1e-3)
    assert fit.loglik >= np.sum(stats.t.logpdf(x, nu, loc, scale)) - 1e-6
    for k, v in {"loc": 0.1, "scale": 0.05, "nu": 3.0}.items():
        assert abs(fit.params[k] - v) < Z * fit.stderr[k], k
    assert fit.ci(0.999)["nu"].contains(3.0)


def test_skew_normal_matches_scipy_and_recovers_truth():
    g = as_generator(6)
    x = stats.skewnorm.rvs(4.0, loc=-0.05, scale=0.1, size=2000, random_state=g)
    fit = fit_skew_normal(x)
    a, loc, scale = stats.skewnorm.fit(x)
    assert fit.loglik == pytest.approx(np.sum(stats.skewnorm.logpdf(x, a, loc, scale)))
    for k, v in {"shape": 4.0, "loc": -0.05, "scale": 0.1}.items():
        assert abs(fit.params[k] - v) < Z * fit.stderr[k], k
    noise = fit.to_noise()  # moment-matched normal
    assert not fit.noise_exact
    assert noise.mean == pytest.approx(stats.skewnorm.mean(a, loc, scale))
    assert math.sqrt(noise.var) == pytest.approx(stats.skewnorm.std(a, loc, scale))


def test_normal_fit_closed_form_and_se():
    x = as_generator(7).normal(0.3, 0.2, 1000)
    fit = fit_normal(x)
    assert fit.params == {"loc": pytest.approx(x.mean()), "scale": pytest.approx(x.std())}
    assert fit.loglik == pytest.approx(np.sum(stats.norm.logpdf(x, x.mean(), x.std())))
    assert fit.aic == pytest.approx(4 - 2 * fit.loglik)
    assert fit.bic == pytest.approx(2 * math.log(1000) - 2 * fit.loglik)


def test_mixture_em_is_a_likelihood_maximum_and_recovers_truth():
    g = as_generator(8)
    x, _ = _mixture(g, 2000)
    fit = fit_mixture2(x)
    assert fit.converged
    truth = {"weight2": 0.2, "loc1": 0.0, "scale1": 0.05, "loc2": 0.5, "scale2": 0.1}
    for k, v in truth.items():
        assert abs(fit.params[k] - v) < Z * fit.stderr[k], k

    # independent answer: a quasi-Newton maximisation of the same likelihood from the truth
    def nll(th):
        w, m1, ls1, m2, ls2 = th
        w = 1 / (1 + math.exp(-w))
        p = (1 - w) * stats.norm.pdf(x, m1, math.exp(ls1)) + w * stats.norm.pdf(
            x, m2, math.exp(ls2)
        )
        return -np.sum(np.log(p))

    th0 = [math.log(0.2 / 0.8), 0.0, math.log(0.05), 0.5, math.log(0.1)]
    res = optimize.minimize(nll, th0, method="Nelder-Mead", options={"maxiter": 4000,
                            "xatol": 1e-8, "fatol": 1e-10})  # fmt: skip
    assert fit.loglik >= -res.fun - 1e-4
    assert fit.loglik == pytest.approx(-res.fun, abs=1e-2)


def test_to_noise_densities_agree_with_fits():
    g = as_generator(9)
    e = np.linspace(-0.5, 1.0, 31)
    x, _ = _mixture(g, 1000)
    rep = fit_families(x)
    for fam, cls in (
        ("normal", Gaussian1D),
        ("student_t", StudentT),
        ("mixture2", GaussianMixture2),
    ):
        fit = rep.fits[fam]
        noise = fit.to_noise()
        assert isinstance(noise, cls) and fit.noise_exact
        np.testing.assert_allclose(noise.logpdf(e), fit.logpdf(e), rtol=1e-10)
    assert isinstance(rep.to_noise(), GaussianMixture2)


def test_flag_outliers_mad_and_mixture():
    g = as_generator(10)
    x, nlos = _mixture(g, 1000, w2=0.15, m=(0.0, 0.6), s=(0.05, 0.15))
    res = flag_outliers(x, "mad")
    med = np.median(x)
    mad = np.median(np.abs(x - med))
    np.testing.assert_array_equal(res.mask, np.abs(0.6745 * (x - med) / mad) > 3.5)
    assert "MAD > 3.5" in res.rule
    mix = flag_outliers(x, "mixture")
    assert "larger-mean component" in mix.rule
    assert np.mean(mix.mask == nlos) > 0.97
    clean = flag_outliers(g.normal(0.0, 0.05, 1000), "mixture")
    assert clean.n_flagged == 0 and "nothing flagged" in clean.rule
    with pytest.raises(ConfigError, match="method"):
        flag_outliers(x, "zscore")  # type: ignore[arg-type]


def test_fit_bad_inputs():
    with pytest.raises(DataError, match="mixture2 fit needs at least 20 samples, got 10"):
        fit_mixture2(np.arange(10.0))
    with pytest.raises(DataError, match="all 50 errors equal"):
        fit_families(np.ones(50))
    with pytest.raises(DataError, match="index 3"):
        fit_normal([0.1, 0.2, 0.3, np.nan, 0.2])
    with pytest.raises(ConfigError, match="families"):
        fit_families(np.arange(30.0), families=["cauchy"])
