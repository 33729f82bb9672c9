"""Noise families against scipy.stats, quadrature and Monte Carlo confidence intervals."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import integrate, stats

from roboloc.errors import ConfigError, ModelError
from roboloc.models.noise import (
    Dropout,
    Gaussian1D,
    GaussianMixture2,
    Nlos,
    StudentT,
    noise_from_dict,
)

N = 20_000

CONTINUOUS = [
    Gaussian1D(0.3, bias=0.12),
    StudentT(0.2, 4.0, bias=-0.05),
    StudentT(0.5, 1.5),
    Nlos(0.4),
    Nlos(0.5, bias_sigma=0.2),
    GaussianMixture2(0.1, 0.6, 0.2, bias1=0.0, bias2=0.8),
]

SCIPY = {
    0: stats.norm(0.12, 0.3),
    1: stats.t(4.0, loc=-0.05, scale=0.2),
    2: stats.t(1.5, loc=0.0, scale=0.5),
    3: stats.expon(scale=0.4),
    4: stats.gamma((0.5 / 0.2) ** 2, scale=0.2**2 / 0.5),
}


@pytest.mark.parametrize("i", sorted(SCIPY))
def test_logpdf_and_cdf_match_scipy(i):
    fam, ref = CONTINUOUS[i], SCIPY[i]
    e = np.linspace(-2.0, 3.0, 101)
    with np.errstate(divide="ignore"):
        want = ref.logpdf(e)
    np.testing.assert_allclose(fam.logpdf(e), want, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(fam.cdf(e), ref.cdf(e), rtol=1e-10, atol=1e-12)


def test_mixture_logpdf_matches_weighted_components():
    m = CONTINUOUS[5]
    e = np.linspace(-1.0, 2.0, 31)
    want = 0.8 * stats.norm(0.0, 0.1).pdf(e) + 0.2 * stats.norm(0.8, 0.6).pdf(e)
    np.testing.assert_allclose(np.exp(m.logpdf(e)), want, rtol=1e-10)


@pytest.mark.parametrize("fam", CONTINUOUS, ids=lambda f: repr(f))
def test_samples_pass_ks_against_cdf(fam):
    x = fam.sample(5000, np.random.default_rng(11))
    assert stats.kstest(x, fam.cdf).pvalue > 1e-3


@pytest.mark.parametrize("fam", CONTINUOUS, ids=lambda f: repr(f))
def test_logpdf_integrates_to_one(fam):
    lo = 0.0 if isinstance(fam, Nlos) else -np.inf
    total, _ = integrate.quad(lambda e: math.exp(float(fam.logpdf(e))), lo, np.inf, limit=200)
    assert total == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("fam", [f for f in CONTINUOUS if math.isfinite(f.var)], ids=repr)
def test_sample_mean_and_var_within_ci(fam):
    x = fam.sample(N, np.random.default_rng(5))
    se_mean = math.sqrt(fam.var / N)
    assert abs(x.mean() - fam.mean) < 4.5 * se_mean
    # variance CI from the sample fourth moment (distribution free)
    m4 = np.mean((x - x.mean()) ** 4)
    se_var = math.sqrt(max(m4 - fam.var**2, 0.0) / N)
    assert abs(x.var() - fam.var) < 5.0 * se_var


def test_mean_var_closed_forms_by_quadrature():
    for fam in CONTINUOUS:
        if not math.isfinite(fam.var):
            continue
        lo = 0.0 if isinstance(fam, Nlos) else -np.inf

        def pdf(e, fam=fam):
            return math.exp(float(fam.logpdf(e)))

        m1, _ = integrate.quad(lambda e, pdf=pdf: e * pdf(e), lo, np.inf, limit=200)
        m2, _ = integrate.quad(lambda e, pdf=pdf: e * e * pdf(e), lo, np.inf, limit=200)
        assert m1 == pytest.approx(fam.mean, abs=1e-7)
        assert m2 - m1**2 == pytest.approx(fam.var, rel=1e-6)


def test_biased_gaussian_has_configured_bias():
    g = Gaussian1D(0.1, bias=0.25)
    assert g.mean == 0.25
    x = g.sample((200, 50), np.random.default_rng(3))
    assert x.shape == (200, 50)
    assert abs(x.mean() - 0.25) < 4 * 0.1 / math.sqrt(x.size)


def test_nlos_bias_is_positive_with_configured_mean():
    nl = Nlos(0.35, bias_sigma=0.1)
    b = nl.sample(N, np.random.default_rng(8))
    assert np.all(b > 0.0)
    assert abs(b.mean() - 0.35) < 4.5 * 0.1 / math.sqrt(N)
    assert b.std() == pytest.approx(0.1, rel=0.05)
    assert np.all(np.isneginf(nl.logpdf([-1.0, -1e-9, 0.0])))  # k > 1: density 0 at 0
    assert Nlos(0.2).bias_sigma == 0.2  # exponential default


def test_dropout_rate_within_binomial_ci():
    d = Dropout(0.15)
    mask = d.sample(10_000, np.random.default_rng(2))
    assert mask.dtype == bool
    k = int(mask.sum())
    ci = stats.binomtest(k, mask.size, 0.15)
    assert ci.pvalue > 1e-3
    np.testing.assert_allclose(np.exp(d.logpdf([0, 1])), [0.85, 0.15])
    np.testing.assert_allclose(d.cdf([-0.5, 0.0, 0.5, 1.0]), [0.0, 0.85, 0.85, 1.0])
    assert np.isneginf(Dropout(0.0).logpdf(1.0))
    assert d.mean == 0.15 and d.var == pytest.approx(0.15 * 0.85)


def test_student_t_infinite_variance():
    assert StudentT(1.0, 2.0).var == math.inf
    assert StudentT(1.0, 0.8).var == math.inf
    assert StudentT(1.0, 5.0).var == pytest.approx(5.0 / 3.0)


@pytest.mark.parametrize(
    ("ctor", "field", "value"),
    [
        (lambda: Gaussian1D(-0.1), "sigma", "-0.1"),
        (lambda: Gaussian1D(0.0), "sigma", "0.0"),
        (lambda: Gaussian1D(float("nan")), "sigma", "nan"),
        (lambda: StudentT(1.0, 0.0), "nu", "0.0"),
        (lambda: StudentT(1.0, -3.0), "nu", "-3.0"),
        (lambda: StudentT(-1.0, 3.0), "scale", "-1.0"),
        (lambda: Nlos(-0.2), "bias_mean", "-0.2"),
        (lambda: Nlos(0.2, bias_sigma=0.0), "bias_sigma", "0.0"),
        (lambda: Dropout(1.5), "p", "1.5"),
        (lambda: GaussianMixture2(0.1, 0.2, -0.1), "weight2", "-0.1"),
        (lambda: Gaussian1D("a"), "sigma", "'a'"),  # type: ignore[arg-type]
    ],
)
def test_bad_parameters_name_the_field(ctor, field, value):
    with pytest.raises(ModelError, match=field) as exc:
        ctor()
    assert value in str(exc.value)


@pytest.mark.parametrize("fam", [*CONTINUOUS, Dropout(0.3)], ids=lambda f: type(f).__name__)
def test_dict_round_trip(fam):
    d = fam.to_dict()
    assert d["family"] == fam.family
    assert noise_from_dict(d) == fam


def test_noise_from_dict_errors_name_the_key():
    with pytest.raises(ConfigError, match="sigmaa"):
        noise_from_dict({"family": "gaussian", "sigmaa": 0.1})
    with pytest.raises(ConfigError, match="family"):
        noise_from_dict({"family": "cauchy", "scale": 1.0})
    with pytest.raises(ConfigError, match="family"):
        noise_from_dict({"sigma": 1.0})
    with pytest.raises(ConfigError, match="nu"):
        noise_from_dict({"family": "student_t", "scale": 1.0})
    with pytest.raises(ConfigError, match=r"uwb\.noise\.sigma"):
        noise_from_dict({"family": "gaussian", "sigma": -1.0}, where="uwb.noise")


def test_same_seed_same_samples():
    g = StudentT(0.3, 3.0)
    a = g.sample(100, np.random.default_rng(7))
    b = g.sample(100, np.random.default_rng(7))
    np.testing.assert_array_equal(a, b)


@settings(max_examples=30, deadline=None, derandomize=True)
@given(
    sigma=st.floats(1e-3, 1e3),
    bias=st.floats(-1e3, 1e3),
    e=st.floats(-1e3, 1e3),
)
def test_gaussian_matches_scipy_property(sigma, bias, e):
    g = Gaussian1D(sigma, bias)
    assert float(g.logpdf(e)) == pytest.approx(
        stats.norm(bias, sigma).logpdf(e), rel=1e-9, abs=1e-9
    )
    assert noise_from_dict(g.to_dict()) == g


@pytest.mark.parametrize(
    "fam",
    [
        Gaussian1D(0.1, 0.05),
        StudentT(0.08, 5.0, -0.02),
        GaussianMixture2(0.05, 0.3, 0.2, 0.0, 0.4),
        Nlos(0.3, 0.2),
    ],
)
def test_scale_family_is_the_law_of_c_times_e(fam):
    """p_{cE}(y) = p_E(y / c) / c, and the moments scale (mean c, var c^2)."""
    from roboloc.models.noise import scale_family

    c = 0.97
    g = scale_family(fam, c)
    y = np.linspace(fam.mean - 1.0, fam.mean + 1.0, 41) * c
    y = y[np.isfinite(np.asarray(fam.logpdf(y / c)))]
    np.testing.assert_allclose(g.logpdf(y), np.asarray(fam.logpdf(y / c)) - math.log(c), atol=1e-9)
    assert g.mean == pytest.approx(c * fam.mean) and g.var == pytest.approx(c**2 * fam.var)
    with pytest.raises(ModelError):
        scale_family(fam, 0.0)
