"""Sensor models against direct geometry, finite differences, scipy.stats and KS tests."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from scipy import stats

from roboloc.core.model import StateSpaceModel
from roboloc.errors import ModelError, ObservabilityError, ShapeError
from roboloc.models.base import SensorModel, numerical_jacobian
from roboloc.models.motion import ConstantVelocity, Unicycle
from roboloc.models.noise import Dropout, Gaussian1D, GaussianMixture2, Nlos, StudentT
from roboloc.models.sensors import (
    Barometer,
    PositionFix,
    Rssi,
    UwbRange,
    UwbTdoa,
    WheelOdometry,
    anchors_layout_check,
)

# The paper's lab: 8.692 m x 5.866 m, one UWB anchor on each of the four walls (Section V-D).
LAB_W, LAB_H = 8.692, 5.866
PAPER_ANCHORS_2D = np.array(
    [[LAB_W / 2, 0.0], [LAB_W, LAB_H / 2], [LAB_W / 2, LAB_H], [0.0, LAB_H / 2]]
)

SENSORS = [
    PositionFix(state_dim=5, dims=2, sigma=0.02),
    PositionFix(state_dim=4, dims=3, sigma=0.02),
    UwbRange(anchor=(1.0, 2.0), state_dim=3, noise=Gaussian1D(0.1, bias=0.05)),
    UwbRange(anchor=(1.0, 2.0, 2.5), state_dim=3, tag_height=0.4),
    UwbRange(anchor=(1.0, 2.0, 2.5), state_dim=4, dims=3),
    UwbTdoa((0.0, 0.0, 2.0), (LAB_W, LAB_H, 2.4), state_dim=5, tag_height=0.3),
    UwbTdoa((0.0, 0.0), (4.0, 1.0), state_dim=2, noise=Gaussian1D(0.05, 0.02)),
    Rssi((2.0, -1.0, 1.0), state_dim=4, dims=3, path_loss_exponent=2.7),
    Rssi((2.0, -1.0), state_dim=2),
    Barometer(state_dim=4, z_index=2),
    WheelOdometry(state_dim=5, v_index=3, omega_index=4),
]


@pytest.mark.parametrize("s", SENSORS, ids=lambda s: type(s).__name__)
def test_protocol_and_shapes(s):
    assert isinstance(s, SensorModel)
    rng = np.random.default_rng(0)
    X = rng.uniform(-3, 3, (6, s.state_dim))
    assert s.h(X).shape == (6, s.dim)
    assert s.h(X[0]).shape == (s.dim,)
    assert s.H(X[0]).shape == (s.dim, s.state_dim)
    assert s.R().shape == (s.dim, s.dim)
    assert s.sample(X, rng).shape == (6, s.dim)
    assert s.logpdf(s.h(X[0]), X).shape == (6,)


@pytest.mark.parametrize("s", SENSORS, ids=lambda s: type(s).__name__)
def test_H_matches_finite_differences(s):
    rng = np.random.default_rng(1)
    for _ in range(10):
        x = rng.uniform(-4, 4, s.state_dim)
        np.testing.assert_allclose(s.H(x), numerical_jacobian(s.h, x), rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("dist", [1e-1, 1e-2, 1e-3])
def test_range_H_near_the_singularity(dist):
    s = UwbRange(anchor=(1.0, 2.0), state_dim=2)
    x = np.array([1.0, 2.0]) + dist * np.array([0.6, -0.8])
    Hn = numerical_jacobian(s.h, x, rel_step=1e-8)
    np.testing.assert_allclose(s.H(x), Hn, rtol=1e-5, atol=1e-6)
    assert np.linalg.norm(s.H(x)) == pytest.approx(1.0)


def test_range_H_at_the_anchor_is_finite_and_silent():
    s = UwbRange(anchor=(1.0, 2.0), state_dim=3)
    t = UwbTdoa((1.0, 2.0), (3.0, 2.0), state_dim=3)
    x = np.array([1.0, 2.0, 0.0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        H = s.H(x)
        Ht = t.H(x)
    np.testing.assert_array_equal(H, 0.0)
    np.testing.assert_allclose(Ht[0, :2], [-1.0, 0.0])  # only the b term remains
    # with a height offset the geometry is never singular
    s3 = UwbRange(anchor=(1.0, 2.0, 2.0), state_dim=3, tag_height=0.5)
    np.testing.assert_allclose(s3.H(x), numerical_jacobian(s3.h, x), atol=1e-7)
    np.testing.assert_array_equal(s3.H(x), 0.0)  # horizontal gradient vanishes under the anchor


def test_range_and_tdoa_h_match_geometry():
    rng = np.random.default_rng(2)
    a3, b3 = np.array([0.5, -1.0, 2.5]), np.array([6.0, 4.0, 1.0])
    r2 = UwbRange(anchor=a3, state_dim=3, tag_height=0.3, noise=Gaussian1D(0.1, bias=0.07))
    r3 = UwbRange(anchor=a3, state_dim=3, dims=3)
    td = UwbTdoa(a3, b3, state_dim=3, tag_height=0.3, noise=Gaussian1D(0.1, bias=-0.02))
    for _ in range(20):
        x = rng.uniform(-5, 5, 3)
        tag = (x[0], x[1], 0.3)
        assert r2.h(x)[0] == pytest.approx(math.dist(tag, a3) + 0.07, rel=1e-12)
        assert r3.h(x)[0] == pytest.approx(math.dist(x, a3), rel=1e-12)
        want = math.dist(tag, b3) - math.dist(tag, a3) - 0.02
        assert td.h(x)[0] == pytest.approx(want, rel=1e-12, abs=1e-12)


def test_rssi_h_matches_formula_and_clamps():
    s = Rssi(
        (1.0, 1.0, 2.0), state_dim=3, tag_height=0.5, p0_dbm=-45.0, path_loss_exponent=3.1, d0=2.0
    )
    x = np.array([4.0, -3.0, 0.0])
    d = math.dist((4.0, -3.0, 0.5), (1.0, 1.0, 2.0))
    assert s.h(x)[0] == pytest.approx(-45.0 - 31.0 * math.log10(d / 2.0))
    near = Rssi((0.0, 0.0), state_dim=2, d_min=0.2, p0_dbm=-59.0)
    assert near.h(np.array([0.05, 0.0]))[0] == pytest.approx(-59.0 - 20.0 * math.log10(0.2))
    np.testing.assert_array_equal(near.H(np.array([0.05, 0.0])), 0.0)
    np.testing.assert_array_equal(near.H(np.array([0.0, 0.0])), 0.0)


NOISES = [
    Gaussian1D(0.1, bias=0.05),
    StudentT(0.08, 3.0, bias=0.01),
    Nlos(0.3, 0.15),
    GaussianMixture2(0.05, 0.3, 0.25, 0.0, 0.4),
]


@pytest.mark.parametrize("noise", NOISES, ids=lambda n: type(n).__name__)
def test_range_sample_residual_follows_noise_family(noise):
    s = UwbRange(anchor=(2.0, 3.0, 2.2), state_dim=3, tag_height=0.2, noise=noise)
    rng = np.random.default_rng(9)
    X = rng.uniform(0, 5, (4000, 3))
    resid = s.sample(X, rng)[:, 0] - s.distance(X)
    assert stats.kstest(resid, noise.cdf).pvalue > 1e-3


@pytest.mark.parametrize("noise", NOISES, ids=lambda n: type(n).__name__)
def test_tdoa_sample_residual_and_logpdf(noise):
    s = UwbTdoa((0.0, 0.0), (5.0, 1.0), state_dim=2, noise=noise)
    rng = np.random.default_rng(10)
    X = rng.uniform(-2, 6, (4000, 2))
    geo = np.linalg.norm(X - [5.0, 1.0], axis=1) - np.linalg.norm(X, axis=1)
    resid = s.sample(X, rng)[:, 0] - geo
    assert stats.kstest(resid, noise.cdf).pvalue > 1e-3
    z = np.array([0.7])
    np.testing.assert_allclose(s.logpdf(z, X[:50]), noise.logpdf(0.7 - geo[:50]))


@pytest.mark.parametrize("noise", NOISES, ids=lambda n: type(n).__name__)
def test_range_logpdf_uses_noise_family(noise):
    s = UwbRange(anchor=(1.0, 1.0), state_dim=2, noise=noise)
    X = np.random.default_rng(4).uniform(-3, 3, (30, 2))
    d = np.linalg.norm(X - 1.0, axis=1)
    np.testing.assert_allclose(s.logpdf(np.array([2.0]), X), noise.logpdf(2.0 - d))
    np.testing.assert_allclose(s.h(X)[:, 0], d + noise.mean)
    assert s.R()[0, 0] == pytest.approx(noise.var)


def test_gaussian_range_logpdf_matches_scipy():
    s = UwbRange(anchor=(0.0, 0.0), state_dim=2, noise=Gaussian1D(0.2, bias=0.1))
    x = np.array([3.0, 4.0])
    assert float(s.logpdf(np.array([5.3]), x)) == pytest.approx(stats.norm(5.1, 0.2).logpdf(5.3))


def test_infinite_variance_refused_by_R_but_logpdf_works():
    s = UwbRange(anchor=(0.0, 0.0), state_dim=2, noise=StudentT(0.1, 1.5))
    with pytest.raises(ModelError, match="infinite variance"):
        s.R()
    assert np.isfinite(s.logpdf(np.array([1.0]), np.array([0.5, 0.5])))


def test_position_fix_linear_gaussian():
    s = PositionFix(state_dim=4, dims=2, sigma=0.05, latency=0.2)
    x = np.array([1.0, 2.0, 3.0, 4.0])
    np.testing.assert_allclose(s.h(x), [1.0, 2.0])
    np.testing.assert_allclose(s.H(x) @ x, s.h(x))
    z = np.array([1.03, 1.96])
    want = stats.multivariate_normal([1.0, 2.0], 0.0025 * np.eye(2)).logpdf(z)
    assert float(s.logpdf(z, x)) == pytest.approx(want)
    smp = s.sample(np.tile(x, (20_000, 1)), np.random.default_rng(0))
    assert np.std(smp[:, 0]) == pytest.approx(0.05, rel=0.03)
    assert s.latency == 0.2 and s.is_linear


def test_barometer_and_odometry():
    b = Barometer(state_dim=4, z_index=2, noise=Gaussian1D(0.1, bias=0.3))
    x = np.array([1.0, 2.0, 1.5, 0.2])
    assert b.h(x)[0] == pytest.approx(1.8)
    assert float(b.logpdf(np.array([1.7]), x)) == pytest.approx(stats.norm(1.8, 0.1).logpdf(1.7))
    w = WheelOdometry(5, 3, 4, Gaussian1D(0.05), Gaussian1D(0.02, bias=0.01))
    x = np.array([0.0, 0.0, 0.0, 1.2, -0.3])
    np.testing.assert_allclose(w.h(x), [1.2, -0.29])
    np.testing.assert_allclose(w.R(), np.diag([0.0025, 0.0004]))
    want = stats.norm(1.2, 0.05).logpdf(1.25) + stats.norm(-0.29, 0.02).logpdf(-0.3)
    assert float(w.logpdf(np.array([1.25, -0.3]), x)) == pytest.approx(want)


def test_state_dim_checked_by_state_space_model():
    StateSpaceModel(Unicycle(0.1, 0.1), {"uwb": UwbRange(anchor=(0, 0), state_dim=3)})
    with pytest.raises(ModelError, match="uwb"):
        StateSpaceModel(ConstantVelocity(2), {"uwb": UwbRange(anchor=(0, 0), state_dim=3)})


# ---- anchor layout -------------------------------------------------------------------------


def test_paper_four_wall_layout_is_accepted():
    anchors_layout_check(PAPER_ANCHORS_2D, 2, "range")
    anchors_layout_check(PAPER_ANCHORS_2D, 2, "tdoa")
    heights = np.array([2.0, 2.6, 1.4, 2.2])
    anchors_layout_check(np.column_stack([PAPER_ANCHORS_2D, heights]), 3, "range")
    anchors_layout_check(np.column_stack([PAPER_ANCHORS_2D, np.full(4, 2.5)]), 2, "range")


@pytest.mark.parametrize(
    ("anchors", "dims", "kind", "match"),
    [
        (PAPER_ANCHORS_2D[:2], 2, "range", ">= 3 anchors"),
        ([[0, 0], [1, 1], [2, 2], [5, 5]], 2, "range", "one line"),
        ([[0, 0], [1, 1], [2, 2.0000000001]], 2, "range", "one line"),
        (PAPER_ANCHORS_2D[:3], 2, "tdoa", ">= 4 anchors"),
        (np.column_stack([PAPER_ANCHORS_2D, np.full(4, 2.5)]), 3, "range", "one plane"),
        (np.column_stack([PAPER_ANCHORS_2D, [2.0, 2.6, 1.4, 2.2]]), 3, "tdoa", ">= 5 anchors"),
        ([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [9, 0, 0]], 3, "range", "one line"),
        ([[1, 1], [1, 1], [1, 1]], 2, "range", "coincide"),
    ],
)
def test_unobservable_layouts_rejected(anchors, dims, kind, match):
    with pytest.raises(ObservabilityError, match=match) as exc:
        anchors_layout_check(anchors, dims, kind)
    assert "unobservable" in str(exc.value) or "cannot fix" in str(exc.value)


def test_layout_check_bad_input():
    with pytest.raises(ShapeError, match="anchors"):
        anchors_layout_check(np.zeros((4, 2)), 3)
    with pytest.raises(ShapeError, match="anchors"):
        anchors_layout_check(np.zeros(4), 2)
    with pytest.raises(ModelError, match="kind"):
        anchors_layout_check(PAPER_ANCHORS_2D, 2, "aoa")


@pytest.mark.parametrize(
    ("ctor", "exc", "field"),
    [
        (lambda: UwbRange(anchor=(0, 0), dims=4), ModelError, "dims"),
        (lambda: UwbRange(anchor=(0, 0, 0, 0), state_dim=2), ShapeError, "anchor"),
        (lambda: UwbRange(anchor=(0, 0), state_dim=3, dims=3), ShapeError, "anchor"),
        (lambda: UwbRange(anchor=(0, 0), state_dim=1), ModelError, "state_dim"),
        (lambda: UwbRange(anchor=(0, 0), noise=Dropout(0.1)), ModelError, "noise"),
        (lambda: UwbTdoa((0, 0), (0, 0)), ModelError, "anchor_b"),
        (lambda: UwbTdoa((0, 0), (1, 0, 0)), ShapeError, "anchor_b"),
        (lambda: PositionFix(state_dim=2, dims=3), ModelError, "state_dim"),
        (lambda: PositionFix(sigma=-0.1), ModelError, "sigma"),
        (lambda: PositionFix(latency=-1.0), ModelError, "latency"),
        (lambda: Rssi((0, 0), path_loss_exponent=0.0), ModelError, "path_loss_exponent"),
        (lambda: Rssi((0, 0), d0=-1.0), ModelError, "d0"),
        (lambda: Barometer(state_dim=2, z_index=2), ModelError, "z_index"),
        (lambda: WheelOdometry(3, 1, 3), ModelError, "omega_index"),
    ],
)
def test_bad_parameters_name_the_field(ctor, exc, field):
    with pytest.raises(exc, match=field):
        ctor()


def test_wrong_state_shape():
    s = UwbRange(anchor=(0, 0), state_dim=3)
    with pytest.raises(ShapeError, match="x"):
        s.h(np.zeros(2))
    with pytest.raises(ShapeError, match="z"):
        s.logpdf(np.zeros(2), np.zeros(3))


def test_logpdf_from_h_equals_logpdf_for_scalar_noise_sensors():
    """logpdf_h(z, h(x)) is the particle filter's shortcut; it must equal logpdf(z, x)."""
    from roboloc.models.noise import Gaussian1D, StudentT
    from roboloc.models.sensors import Barometer, Rssi, UwbRange, UwbTdoa

    rng = np.random.default_rng(9)
    x = rng.normal([2.0, 1.0, 1.5], 0.5, size=(200, 3))
    for s in (
        UwbRange(anchor=(0.0, 0.0, 2.0), state_dim=3, dims=3, noise=StudentT(0.1, 4.0, 0.05)),
        UwbTdoa(anchor_a=(0, 0, 2), anchor_b=(5, 0, 2), state_dim=3, dims=3),
        Rssi(beacon=(1.0, 1.0, 2.0), state_dim=3, dims=3),
        Barometer(state_dim=3, noise=Gaussian1D(0.2, bias=0.3)),
    ):
        z = s.sample(x[0], rng)
        np.testing.assert_allclose(s.logpdf_h(z, s.h(x)), s.logpdf(z, x), rtol=1e-12, atol=1e-12)


# --------------------------------------------------------------------------------------------
# range-proportional error: z = (1 + scale) d + offset + e
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("noise", [Gaussian1D(0.1, 0.04), StudentT(0.08, 4.0, -0.02)])
def test_uwb_range_scale_model_and_its_unit_scale_equivalent(noise):
    from roboloc.models.augment import BiasedRange

    s = 0.015
    m = UwbRange((1.0, 2.0, 2.5), state_dim=4, dims=2, tag_height=0.3, noise=noise, scale=s)
    x = np.array([4.0, -1.0, 0.2, 0.1])
    d = math.dist((4.0, -1.0, 0.3), (1.0, 2.0, 2.5))  # independent geometry
    assert m.distance(x) == pytest.approx(d)
    assert m.h(x)[0] == pytest.approx((1 + s) * d + noise.mean)
    np.testing.assert_allclose(m.H(x), numerical_jacobian(m.h, x), atol=1e-7)
    assert m.compiled_spec() is None  # the compiled block has no scale: unit_scale() runs
    u, c = m.unit_scale()
    assert c == pytest.approx(1 + s) and u.scale == 0.0 and u.compiled_spec() is not None
    z = np.linspace((1 + s) * d - 0.5, (1 + s) * d + 0.5, 11)
    # same likelihood up to the Jacobian constant log c (location-scale family)
    lp = np.array([m.logpdf(np.array([zi]), x) for zi in z])
    lu = np.array([u.logpdf(np.array([zi / c]), x) for zi in z])
    np.testing.assert_allclose(lp - lu, -math.log(c), atol=1e-12)
    # the expected measurement of the equivalent model is h / c
    assert u.h(x)[0] == pytest.approx(m.h(x)[0] / c)
    # sampling: mean (1 + s) d + offset, inside a 99.9 % normal interval of the sample mean
    rng = np.random.default_rng(4)
    zs = m.sample(np.tile(x, (20000, 1)), rng)[:, 0]
    se = math.sqrt(noise.var / zs.size)
    assert abs(zs.mean() - ((1 + s) * d + noise.mean)) < 3.3 * se
    # the bias-state range carries the scale too
    br = BiasedRange(UwbRange((1.0, 2.0, 2.5), state_dim=4, dims=2, tag_height=0.3, scale=s), 4, 5)
    xb = np.concatenate([x, [0.3]])
    assert br.h(xb)[0] == pytest.approx((1 + s) * d + 0.3)
    e = 0.07
    assert float(br.logpdf(np.array([(1 + s) * d + 0.3 + e]), xb)) == pytest.approx(
        float(Gaussian1D(0.1).logpdf(e))
    )
    with pytest.raises(ModelError, match="scale"):
        UwbRange((0.0, 0.0), scale=-1.0)
