"""PCRLB against the Kalman filter (exact for linear-Gaussian models) and nonlinear filters;
GDOP against closed forms and a brute-force least-squares Monte Carlo."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from conftest import linear_bias_case
from roboloc.core.belief import Gaussian
from roboloc.core.model import StateSpaceModel
from roboloc.core.stream import Stream
from roboloc.errors import ModelError, ShapeError
from roboloc.eval import (
    dop,
    epoch_schedule,
    evaluate,
    gdop_map,
    monte_carlo_summary,
    pcrlb,
    pcrlb_for_run,
    pcrlb_position_rmse,
)
from roboloc.filters import (
    ExtendedKalmanFilter,
    KalmanFilter,
    ParticleFilter,
    UnscentedKalmanFilter,
    run_filter,
)
from roboloc.models import ConstantVelocity, Gaussian1D, LinearSensor, PositionFix, UwbRange

P0 = np.diag([0.25, 0.25, 0.04, 0.04])
ANCHORS = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 8.0], [0.0, 8.0]])


def _truth(motion, t, x0, rng):
    x = np.empty((t.size, motion.dim))
    x[0] = x0
    for k in range(1, t.size):
        x[k] = motion.sample(x[k - 1][None], None, t[k] - t[k - 1], rng)[0]
    return x


# --------------------------------------------------------------------------------------------
# linear-Gaussian: PCRLB == KF covariance
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("form", ["auto", "information", "covariance"])
def test_pcrlb_equals_kf_covariance_multirate(form):
    rng = np.random.default_rng(0)
    motion = ConstantVelocity(dims=2, accel_psd=0.3)
    sensors = {
        "pos": PositionFix(state_dim=4, dims=2, sigma=0.2),
        "vel": LinearSensor(H_mat=[[0, 0, 1.0, 0], [0, 0, 0, 1.0]], R_mat=0.01 * np.eye(2)),
    }
    model = StateSpaceModel(motion, sensors)
    t = np.round(np.arange(0.0, 10.0001, 0.05), 10)
    x = _truth(motion, t, np.array([1.0, 2.0, 0.5, -0.2]), rng)
    tp, tv = t[2::4], t[3::10]  # 5 Hz and 2 Hz, interleaved, some epochs shared
    ip, iv = np.searchsorted(t, tp), np.searchsorted(t, tv)
    stream = Stream.merge(
        {
            "pos": (tp, sensors["pos"].sample(x[ip], rng)),
            "vel": (tv, sensors["vel"].sample(x[iv], rng)),
        }
    )
    prior = Gaussian(x[0] + rng.normal(size=4) * 0.3, P0)
    res = run_filter(KalmanFilter(), model, prior, stream, t0=0.0)
    B = pcrlb_for_run(model, stream, t, x, P0, t0=0.0, form=form)
    assert B.shape == res.cov.shape
    np.testing.assert_allclose(B, res.cov, rtol=1e-9, atol=1e-13)
    # generic entry point with the (dt, u, [sensors]) schedule
    sched = [
        (e.dt, e.u, [s for _, s, _ in e.updates]) for e in epoch_schedule(model, stream, t0=0.0)
    ]
    B2 = pcrlb(motion, sched, x[np.searchsorted(t, res.t)], np.linalg.inv(P0), form=form)
    np.testing.assert_allclose(B2, res.cov, rtol=1e-9, atol=1e-13)
    assert pcrlb_position_rmse(B, slice(0, 2)) == pytest.approx(
        np.sqrt(np.mean(res.cov[:, 0, 0] + res.cov[:, 1, 1]))
    )


def test_pcrlb_singular_q_uses_covariance_form():
    # accel_psd = 0: Q = 0 is singular, the information form is undefined
    motion = ConstantVelocity(dims=2, accel_psd=0.0)
    sens = {"pos": PositionFix(state_dim=4, dims=2, sigma=0.5)}
    model = StateSpaceModel(motion, sens)
    rng = np.random.default_rng(1)
    t = np.arange(30) * 0.1
    x = _truth(motion, t, np.array([0.0, 0.0, 1.0, 0.5]), rng)
    stream = Stream.merge({"pos": (t, sens["pos"].sample(x, rng))})
    res = run_filter(KalmanFilter(), model, Gaussian(x[0], P0), stream)
    B = pcrlb_for_run(model, stream, t, x, P0)
    np.testing.assert_allclose(B, res.cov, rtol=1e-9, atol=1e-13)
    with pytest.raises(ModelError, match="Q"):
        pcrlb_for_run(model, stream, t, x, P0, form="information")
    with pytest.raises(ShapeError, match="truth_states"):
        pcrlb(motion, [(0.1, None, [])] * 3, np.zeros((2, 4)), np.eye(4))


# --------------------------------------------------------------------------------------------
# nonlinear UWB ranging: no filter beats the PCRLB; EKF / UKF consistent
# --------------------------------------------------------------------------------------------


def _uwb_mc(filt, M, T, seed):
    motion = ConstantVelocity(dims=2, accel_psd=0.05)
    sensors = {
        f"uwb{i}": UwbRange(anchor=tuple(a), state_dim=4, dims=2, noise=Gaussian1D(0.1))
        for i, a in enumerate(ANCHORS)
    }
    model = StateSpaceModel(motion, sensors)
    rng = np.random.default_rng(seed)
    dt = 0.1
    t = dt * np.arange(T)
    evs = []
    for _ in range(M):
        x0 = np.array([5.0, 4.0, 0.3, -0.2])
        x = _truth(motion, t, x0 + np.linalg.cholesky(P0) @ rng.standard_normal(4), rng)
        stream = Stream.merge({k: (t, s.sample(x, rng)) for k, s in sensors.items()})
        pf_rng = rng if getattr(filt, "stochastic", False) else None
        res = run_filter(filt, model, Gaussian(x0, P0), stream, rng=pf_rng)
        B = pcrlb_for_run(model, stream, t, x, P0)
        evs.append(evaluate(res, t, x[:, :2], truth_state=x, pcrlb=B))
    return monte_carlo_summary(evs)


@pytest.mark.parametrize(
    "filt",
    # N = 5000: at N = 2000 the bootstrap PF's own covariance is overconfident on this 4-state
    # model (NEES 4.89, 74 % in bounds, seed 7, on either backend), a known weakness that
    # regularised resampling (issue "Accuracy without hand-tuning") addresses.
    [ExtendedKalmanFilter(), UnscentedKalmanFilter(), ParticleFilter(n_particles=5000)],
    ids=["ekf", "ukf", "pf"],
)
def test_uwb_filters_do_not_beat_pcrlb_and_are_consistent(filt):
    M, T = 20, 100
    mc = _uwb_mc(filt, M, T, seed=7)
    # RMSE^2 averaged over M*T steps: relative standard error of the RMSE ~ 1/sqrt(2 M T_eff);
    # errors are correlated over ~10 steps, so T_eff ~ T/10 -> margin 3 / sqrt(2 * 20 * 10) = 0.15
    assert mc.rmse_over_pcrlb >= 1.0 - 0.15
    assert mc.rmse_over_pcrlb < 1.3  # and the good filters come close to it
    lo, hi = chi2.ppf([0.0005, 0.9995], M * T * 4) / (M * T)
    # NEES is correlated over time, widen the grand-mean bounds by the same factor ~ sqrt(10)
    half = 0.5 * (hi - lo) * np.sqrt(10)
    assert 4.0 - half < mc.nees.mean < 4.0 + half
    assert mc.nees.in_bounds_frac > 0.8


@pytest.mark.exhaustive
@pytest.mark.parametrize("filt", [ExtendedKalmanFilter(), UnscentedKalmanFilter()])
def test_uwb_pcrlb_large(filt):
    mc = _uwb_mc(filt, 100, 200, seed=8)
    assert 1.0 - 0.06 <= mc.rmse_over_pcrlb < 1.15
    assert abs(mc.nees.mean - 4.0) < 0.4
    assert abs(mc.nees.in_bounds_frac - 0.95) < 0.1


# --------------------------------------------------------------------------------------------
# GDOP
# --------------------------------------------------------------------------------------------


def test_gdop_closed_form_square_centre():
    # four anchors on the axes: unit vectors (+-1, 0), (0, +-1) -> G'G = 2 I -> GDOP = 1
    a = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    d = dop(a, [0.0, 0.0])
    assert d.gdop == pytest.approx(1.0, rel=1e-12)
    assert d.hdop == pytest.approx(1.0, rel=1e-12)
    # square corners: diagonal unit vectors, the same G'G = 2 I
    sq = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
    g = gdop_map(sq, [0.0, 0.5], [0.0])
    assert g[0, 0] == pytest.approx(1.0, rel=1e-12)
    # 3-D anchors at height h, tag at 0 solving for (x, y): rows scaled by 1/sqrt(2 + h^2) * sqrt2
    h = 1.5
    sq3 = np.hstack([sq, np.full((4, 1), h)])
    r = np.sqrt(2.0 + h**2)  # range to each anchor; horizontal part of u has norm sqrt(2)/r
    assert dop(sq3, [0.0, 0.0]).gdop == pytest.approx(r / np.sqrt(2.0), rel=1e-12)


def test_gdop_collinear_and_too_few_is_inf():
    line = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
    assert np.isinf(dop(line, [1.5, 0.0]).gdop)  # on the line: all unit vectors parallel
    assert dop(line, [1.5, 1e-3]).gdop > 100.0  # near the line: very large
    assert np.isinf(dop(ANCHORS[:1], [3.0, 3.0]).gdop)
    g = gdop_map(ANCHORS, np.linspace(0, 10, 11), np.linspace(0, 8, 9))
    assert g.shape == (9, 11)
    assert np.isinf(g[0, 0])  # tag on an anchor
    assert np.all(np.isfinite(g[1:-1, 1:-1]))


@pytest.mark.parametrize("kind", ["range", "tdoa"])
def test_gdop_matches_monte_carlo_least_squares(kind):
    rng = np.random.default_rng(12)
    anchors = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 8.0], [0.0, 8.0], [5.0, 9.0]])
    p = np.array([3.0, 2.0])
    sigma = 0.05
    ref = 0

    def model(q):
        r = np.linalg.norm(q - anchors, axis=1)
        return r if kind == "range" else np.delete(r - r[ref], ref)

    def jac(q):
        U = (q - anchors) / np.linalg.norm(q - anchors, axis=1)[:, None]
        return U if kind == "range" else np.delete(U - U[ref], ref, axis=0)

    n = 4000
    est = np.empty((n, 2))
    for i in range(n):
        r = np.linalg.norm(p - anchors, axis=1) + sigma * rng.standard_normal(len(anchors))
        z = r if kind == "range" else np.delete(r - r[ref], ref)
        q = p.copy()
        for _ in range(5):  # Gauss-Newton; for TDOA with correlated differences use GLS
            G = jac(q)
            W = (
                np.eye(len(z))
                if kind == "range"
                else np.linalg.inv(np.eye(len(z)) + np.ones((len(z), len(z))))
            )
            q = q + np.linalg.solve(G.T @ W @ G, G.T @ W @ (z - model(q)))
        est[i] = q
    mc = np.sqrt(np.trace(np.cov(est.T))) / sigma
    g = dop(anchors, p, kind=kind, ref=ref).gdop
    if kind == "range":
        # white ranges: the LS covariance is sigma^2 (G'G)^-1
        assert mc == pytest.approx(g, rel=0.05)
    else:
        # differences share the reference range noise: Cov = sigma^2 (G' (I + 11')^-1 G)^-1.
        # GDOP as defined (sqrt trace (G'G)^-1 of the difference rows) ignores that correlation;
        # check the geometry matrix through the GLS covariance instead
        G = jac(p)
        k = G.shape[0]
        gls = np.sqrt(np.trace(np.linalg.inv(G.T @ np.linalg.inv(np.eye(k) + 1.0) @ G)))
        assert mc == pytest.approx(gls, rel=0.05)
        assert g == pytest.approx(np.sqrt(np.trace(np.linalg.inv(G.T @ G))), rel=1e-12)


def test_hdop_vdop_3d():
    rng = np.random.default_rng(2)
    anchors = np.array(
        [[0, 0, 0.5], [8, 0, 2.5], [8, 6, 0.3], [0, 6, 2.8], [4, 3, 3.0]], dtype=float
    )
    p = np.array([2.0, 2.5, 1.0])
    U = (p - anchors) / np.linalg.norm(p - anchors, axis=1)[:, None]
    C = np.linalg.inv(U.T @ U)
    d = dop(anchors, p)
    assert d.gdop == pytest.approx(np.sqrt(np.trace(C)), rel=1e-12)
    assert d.hdop == pytest.approx(np.sqrt(C[0, 0] + C[1, 1]), rel=1e-12)
    assert d.vdop == pytest.approx(np.sqrt(C[2, 2]), rel=1e-12)
    v = gdop_map(anchors, [p[0]], [p[1]], tag_height=p[2], dims=3, which="vdop")
    assert v[0, 0] == pytest.approx(d.vdop, rel=1e-12)
    del rng


# --------------------------------------------------------------------------------------------
# the compiled recursion over the engine's schedule equals the reference recursion
# --------------------------------------------------------------------------------------------


def _cv_uwb_case(seed: int):
    from roboloc.models import UwbTdoa

    motion = ConstantVelocity(dims=2, accel_psd=0.05)
    sensors = {
        f"uwb{i}": UwbRange(anchor=tuple(a), state_dim=4, dims=2, noise=Gaussian1D(0.1 + 0.05 * i))
        for i, a in enumerate(ANCHORS)
    }
    sensors["tdoa"] = UwbTdoa(
        anchor_a=(0.0, 0.0, 2.0),
        anchor_b=(10.0, 8.0, 2.5),
        state_dim=4,
        dims=2,
        tag_height=0.3,
        noise=Gaussian1D(0.2),
    )
    sensors["pos"] = PositionFix(state_dim=4, dims=2, sigma=0.3)
    model = StateSpaceModel(motion, sensors)
    rng = np.random.default_rng(seed)
    t = 0.1 * np.arange(80)
    x = _truth(motion, t, np.array([5.0, 4.0, 0.3, -0.2]), rng)
    per = {k: (t[1:], s.sample(x[1:], rng)) for k, s in sensors.items() if k.startswith("uwb")}
    per["tdoa"] = (t[::3], sensors["tdoa"].sample(x[::3], rng))  # multi-rate
    per["pos"] = (t[5::20], sensors["pos"].sample(x[5::20], rng))
    z = np.array(per["uwb2"][1], dtype=float)
    z[7] = np.nan  # skipped, as run_filter(on_nan="skip") does
    per["uwb2"] = (t[1:], z)
    return model, Stream.merge(per), t, x


def _unicycle_case(seed: int):
    from roboloc.models import Unicycle

    motion = Unicycle(sigma_v=0.05, sigma_omega=0.02, sigma_pos=0.01)
    sensors = {
        f"uwb{i}": UwbRange(anchor=tuple(a), state_dim=3, dims=2, noise=Gaussian1D(0.1))
        for i, a in enumerate(ANCHORS[:3])
    }
    model = StateSpaceModel(motion, sensors, controls={"odometry"})
    rng = np.random.default_rng(seed)
    t = 0.05 * np.arange(120)
    u = np.column_stack([0.5 + 0.1 * np.sin(t), 0.3 * np.cos(0.5 * t)])
    x = np.empty((t.size, 3))
    x[0] = [2.0, 3.0, 0.4]
    for k in range(1, t.size):
        x[k] = motion.f(x[k - 1], u[k - 1], t[k] - t[k - 1])
    per = {k: (t[1::2], s.sample(x[1::2], rng)) for k, s in sensors.items()}
    per["odometry"] = (t, u)
    return model, Stream.merge(per), t, x


def _bias_states_case(seed: int):
    """Constant velocity with one random-walk range-bias state per anchor (as roboloc run)."""
    from roboloc.models.augment import BiasedRange, RangeBiasMotion

    base = ConstantVelocity(dims=2, accel_psd=0.05)
    motion = RangeBiasMotion(base, 4, walk=0.01)
    sensors = {
        f"uwb{i}": BiasedRange(
            UwbRange(anchor=tuple(a), state_dim=4, dims=2, noise=Gaussian1D(0.1)), 4 + i, 8
        )
        for i, a in enumerate(ANCHORS)
    }
    model = StateSpaceModel(motion, sensors)
    rng = np.random.default_rng(seed)
    t = 0.1 * np.arange(60)
    x = np.zeros((t.size, 8))
    x[:, :4] = _truth(base, t, np.array([5.0, 4.0, 0.3, -0.2]), rng)
    x[:, 4:] = [0.05, -0.02, 0.0, 0.1]
    return model, Stream.merge({k: (t, s.sample(x, rng)) for k, s in sensors.items()}), t, x


@pytest.mark.parametrize(
    "case",
    [_cv_uwb_case, _unicycle_case, _bias_states_case],
    ids=["cv_uwb", "unicycle", "bias_states"],
)
@pytest.mark.parametrize("form", ["auto", "information", "covariance"])
def test_compiled_pcrlb_equals_reference_recursion(case, form):
    model, stream, t, x = case(3)
    if form == "information" and case is _unicycle_case:
        form = "auto"  # the unicycle's Q is singular in the heading-speed direction at rest
    n = model.dim
    P0 = np.eye(n) * 0.2
    kw = {"t0": float(t[0]), "form": form}
    if "odometry" in model.controls:
        kw["u0"] = np.array([0.5, 0.0])
    ref = pcrlb_for_run(model, stream, t, x, P0, backend="reference", **kw)
    got = pcrlb_for_run(model, stream, t, x, P0, backend="compiled", **kw)
    assert got.shape == ref.shape == (len(np.unique(stream.times)), n, n)
    np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-14)
    # the reference recursion fed by epoch_schedule gives the same bound
    sched = [
        (e.dt, e.u, [s for _, s, _ in e.updates])
        for e in epoch_schedule(model, stream, t0=kw["t0"], u0=kw.get("u0"))
    ]
    te = np.unique(stream.times)
    B2 = pcrlb(model.motion, sched, x[np.searchsorted(t, te)], np.linalg.inv(P0), form=form)
    np.testing.assert_allclose(B2, ref, rtol=1e-12, atol=1e-15)


def test_compiled_pcrlb_reports_what_is_not_positive_definite():
    motion = ConstantVelocity(dims=2, accel_psd=0.0)
    sens = {"pos": PositionFix(state_dim=4, dims=2, sigma=0.5)}
    model = StateSpaceModel(motion, sens)
    t = np.arange(5) * 0.1
    x = np.zeros((5, 4))
    stream = Stream.merge({"pos": (t, np.zeros((5, 2)))})
    with pytest.raises(ModelError, match="Q is not positive definite"):
        pcrlb_for_run(model, stream, t, x, np.eye(4), form="information", backend="compiled")


# --------------------------------------------------------------------------------------------
# bias states (BiasWalkMotion): PCRLB == FilterPy's KF covariance; attained by the KF (MC)
# --------------------------------------------------------------------------------------------


def _bias_case():
    # one walking, one constant bias; "ranges" linearised as x + b1, y + b2, a rare fix
    return linear_bias_case((0.01, 0.0), 100)


def test_bias_state_pcrlb_equals_filterpy_kf_covariance():
    from filterpy.kalman import KalmanFilter as FPKF

    motion, sched, P0, dt = _bias_case()
    n = motion.dim
    X = np.zeros((len(sched), n))
    B = pcrlb(motion, sched, X, np.linalg.inv(P0))
    kf = FPKF(dim_x=n, dim_z=2)
    kf.P = P0.copy()
    kf.F = motion.F(None, None, dt)
    kf.Q = motion.Q(None, None, dt)
    for k, (_, _, sensors) in enumerate(sched):
        kf.predict()
        for s in sensors:
            kf.update(np.zeros(2), R=s.R(None), H=s.H(None))
        np.testing.assert_allclose(B[k], kf.P, rtol=1e-8, atol=1e-12)


def test_bias_state_pcrlb_attained_by_kf_monte_carlo():
    """Linear-Gaussian: the KF is efficient, so e_k' B_k^-1 e_k summed over N runs is
    chi-square(N d); a bound off by 15 % fails (N = 2000, d = 2 at the last epoch)."""
    from filterpy.kalman import KalmanFilter as FPKF

    motion, sched, P0, dt = _bias_case()
    n = motion.dim
    F, Q = motion.F(None, None, dt), motion.Q(None, None, dt)
    B = pcrlb(motion, sched, np.zeros((len(sched), n)), np.linalg.inv(P0))
    rng = np.random.default_rng(7)
    N = 2000
    x = rng.multivariate_normal(np.zeros(n), P0, size=N)
    xh = np.zeros((N, n))
    kf = FPKF(dim_x=n, dim_z=2)  # the gains only (identical for every run of a linear model)
    kf.P, kf.F, kf.Q = P0.copy(), F, Q
    lam, V = np.linalg.eigh(Q)  # Q is singular (a constant bias): sample via its eigenbasis
    Sq = V * np.sqrt(np.maximum(lam, 0.0))
    for _, _, sensors in sched:
        kf.predict()
        w = rng.standard_normal((N, n))
        x = x @ F.T + w @ Sq.T
        xh = xh @ F.T
        for s in sensors:
            H, R = s.H(None), s.R(None)
            z = x @ H.T + rng.standard_normal((N, 2)) * np.sqrt(np.diag(R))
            kf.update(np.zeros(2), R=R, H=H)
            xh = xh + (z - xh @ H.T) @ kf.K.T
    e = (xh - x)[:, :2]
    stat = float(np.einsum("ni,ij,nj->", e, np.linalg.inv(B[-1][:2, :2]), e))
    lo, hi = chi2.ppf([0.0005, 0.9995], 2 * N)
    assert lo < stat < hi
    # the same statistic against a bound 15 % too small or too large falls outside
    assert not lo < stat * 1.15 < hi and not lo < stat / 1.15 < hi
