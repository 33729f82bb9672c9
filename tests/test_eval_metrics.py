"""Accuracy / consistency metrics against hand computations, evo, and chi-square bounds."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2, kstest

from roboloc.core.belief import Gaussian
from roboloc.core.model import StateSpaceModel
from roboloc.core.result import FilterResult, SensorTrace
from roboloc.core.stream import Stream
from roboloc.errors import DataError, RobolocError, ShapeError, TimeOrderError
from roboloc.eval import (
    METRIC_KEYS,
    accuracy_metrics,
    align_positions,
    associate,
    evaluate,
    gaussian_cep,
    innovation_whiteness,
    ljung_box,
    monte_carlo_summary,
    nis_summary,
    pcrlb_for_run,
    position_errors,
    sample_autocorrelation,
    umeyama,
)
from roboloc.filters import KalmanFilter, run_filter
from roboloc.models import ConstantVelocity, PositionFix

# --------------------------------------------------------------------------------------------
# hand-computed fixtures
# --------------------------------------------------------------------------------------------

# 5-point trajectory with known errors: (3, 4) -> 5, (0, 1) -> 1, (-1, 0) -> 1, (0, -2) -> 2,
# (6, 8) -> 10
TRUTH5 = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 1.0], [3.0, 1.0], [4.0, 2.0]])
ERR5 = np.array([[3.0, 4.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -2.0], [6.0, 8.0]])


def test_five_point_metrics_by_hand():
    m = accuracy_metrics(TRUTH5 + ERR5, TRUTH5)
    norms = np.array([5.0, 1.0, 1.0, 2.0, 10.0])
    np.testing.assert_allclose(m.error_over_time, norms)
    assert m.rmse_m == pytest.approx(np.sqrt((25 + 1 + 1 + 4 + 100) / 5))
    assert m.mean_m == pytest.approx(19 / 5)
    assert m.median_m == pytest.approx(2.0)
    assert m.max_m == pytest.approx(10.0)
    # sorted 1, 1, 2, 5, 10: the 95th percentile lies 0.8 of the way from 5 to 10
    assert m.p95_m == pytest.approx(5.0 + 0.8 * 5.0)
    assert m.cep50_m == pytest.approx(2.0)
    np.testing.assert_allclose(m.rmse_axis_m, np.sqrt([46 / 5, 85 / 5]))
    np.testing.assert_allclose(m.bias_axis_m, [8 / 5, 11 / 5])
    assert m.ate_m == pytest.approx(m.rmse_m)  # no alignment
    # translation alignment removes the bias: ATE^2 = RMSE^2 - |bias|^2
    mt = accuracy_metrics(TRUTH5 + ERR5, TRUTH5, align="translation")
    assert mt.ate_m == pytest.approx(np.sqrt(m.rmse_m**2 - np.sum(m.bias_axis_m**2)))


def test_gaussian_cep_closed_forms():
    s = 0.7
    P = s**2 * np.eye(2)
    assert gaussian_cep(P, 0.5) == pytest.approx(s * np.sqrt(2 * np.log(2)), rel=1e-10)
    assert gaussian_cep(P, 0.95) == pytest.approx(s * np.sqrt(-2 * np.log(0.05)), rel=1e-10)
    # degenerate (1-D) error: CEP50 = sigma * z_{0.75}
    P1 = np.diag([s**2, 0.0])
    assert gaussian_cep(P1, 0.5) == pytest.approx(s * 0.6744897501960817, rel=1e-6)
    # anisotropic: compare with a large Monte Carlo sample
    rng = np.random.default_rng(3)
    A = np.array([[1.0, 0.4], [0.4, 0.3]])
    r = np.linalg.norm(rng.multivariate_normal([0, 0], A, size=400_000), axis=1)
    for p in (0.5, 0.95):
        assert gaussian_cep(A, p) == pytest.approx(np.quantile(r, p), rel=5e-3)


def _cep_by_brentq(cov: np.ndarray, prob: float, n_angles: int = 256) -> float:
    """Brute force: the mixture's radial CDF on every quadrature angle, solved with brentq."""
    from scipy.optimize import brentq

    w = np.clip(np.linalg.eigvalsh(0.5 * (cov + cov.transpose(0, 2, 1))), 0.0, None)
    th = 2.0 * np.pi * np.arange(n_angles) / n_angles
    g = np.maximum(w[:, :1] * np.cos(th) ** 2 + w[:, 1:] * np.sin(th) ** 2, 1e-300)

    def cdf(r: float) -> float:
        return float(np.mean(-np.expm1(-(r * r) / (2.0 * g))))

    hi = float(np.sqrt(w.max()) * 10.0)
    return float(brentq(lambda r: cdf(r) - prob, 0.0, hi, xtol=1e-300, rtol=1e-15))


@pytest.mark.parametrize("n", [1, 7, 5000])
@pytest.mark.parametrize("n_angles", [256, 90])
def test_gaussian_cep_of_a_mixture_equals_brute_force(n: int, n_angles: int) -> None:
    """Many covariances (the pilot-started solve for n > 4096) against brentq over all angles."""
    rng = np.random.default_rng(n)
    A = rng.normal(size=(n, 2, 2)) * rng.uniform(0.01, 2.0, size=(n, 1, 1))
    P = A @ A.transpose(0, 2, 1) + 1e-6 * np.eye(2)
    for p in (0.01, 0.5, 0.95, 0.999):
        want = _cep_by_brentq(P, p, n_angles)
        assert gaussian_cep(P, p, n_angles) == pytest.approx(want, rel=1e-11), p


def test_empirical_cep_matches_gaussian_cep_for_consistent_errors():
    rng = np.random.default_rng(4)
    N = 20_000
    C = np.array([[0.04, 0.01], [0.01, 0.09]])
    e = rng.multivariate_normal([0, 0], C, size=N)
    m = accuracy_metrics(e, np.zeros_like(e), cov=np.tile(C, (N, 1, 1)))
    assert m.cep50_m == pytest.approx(m.cep50_gauss_m, rel=0.03)
    assert m.cep95_m == pytest.approx(m.cep95_gauss_m, rel=0.03)


# --------------------------------------------------------------------------------------------
# alignment / ATE against evo
# --------------------------------------------------------------------------------------------


def _random_rotation(rng, d):
    Q, R = np.linalg.qr(rng.normal(size=(d, d)))
    Q = Q * np.sign(np.diag(R))
    if np.linalg.det(Q) < 0:
        Q[:, 0] *= -1
    return Q


def _evo_ape(t_ref, p_ref, t_est, p_est, *, align, scale, max_diff=0.01):
    from evo.core import metrics, sync
    from evo.core.trajectory import PoseTrajectory3D

    q = np.tile([1.0, 0.0, 0.0, 0.0], (len(t_ref), 1))
    q2 = np.tile([1.0, 0.0, 0.0, 0.0], (len(t_est), 1))
    ref = PoseTrajectory3D(positions_xyz=p_ref, orientations_quat_wxyz=q, timestamps=t_ref)
    est = PoseTrajectory3D(positions_xyz=p_est, orientations_quat_wxyz=q2, timestamps=t_est)
    ref, est = sync.associate_trajectories(ref, est, max_diff=max_diff)
    if align or scale:
        est.align(ref, correct_scale=scale)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    return ape.get_statistic(metrics.StatisticsType.rmse), len(ref.timestamps)


@pytest.mark.parametrize(
    ("kind", "evo_align", "evo_scale"),
    [("none", False, False), ("se", True, False), ("sim", True, True)],
)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ate_matches_evo(kind, evo_align, evo_scale, seed):
    rng = np.random.default_rng(seed)
    N = 200
    t = np.arange(N) * 0.1
    p_ref = np.cumsum(rng.normal(scale=0.2, size=(N, 3)), axis=0)
    R = _random_rotation(rng, 3)
    s = 1.3 if kind == "sim" else 1.0
    p_est = s * p_ref @ R.T + rng.normal(size=3) + rng.normal(scale=0.05, size=(N, 3))
    ref_rmse, n = _evo_ape(t, p_ref, t, p_est, align=evo_align, scale=evo_scale)
    m = accuracy_metrics(p_est, p_ref, align=kind)
    assert n == N
    assert m.ate_m == pytest.approx(ref_rmse, rel=1e-9, abs=1e-12)


def test_ate_with_nearest_association_matches_evo():
    rng = np.random.default_rng(7)
    N = 150
    t_ref = np.arange(N) * 0.1
    p_ref = np.cumsum(rng.normal(scale=0.2, size=(N, 3)), axis=0)
    # estimate: jittered stamps (< 5 ms), starts earlier and ends later than the truth
    t_est = np.concatenate([[-0.5, -0.4], t_ref + rng.uniform(-0.004, 0.004, N), [15.3, 15.4]])
    p_est = np.concatenate([rng.normal(size=(2, 3)), p_ref, rng.normal(size=(2, 3))])
    p_est = p_est @ _random_rotation(rng, 3).T + 0.02 * rng.normal(size=p_est.shape)
    ref_rmse, n = _evo_ape(t_ref, p_ref, t_est, p_est, align=True, scale=False, max_diff=0.01)
    a = associate(t_est, t_ref, p_ref, method="nearest", max_dt=0.01)
    assert a.index.size == n == N
    m = accuracy_metrics(p_est[a.index], a.position, align="se3")
    assert m.ate_m == pytest.approx(ref_rmse, rel=1e-9)


def test_umeyama_recovers_known_transform_2d_and_3d():
    rng = np.random.default_rng(5)
    for d in (2, 3):
        src = rng.normal(size=(50, d))
        R = _random_rotation(rng, d)
        t = rng.normal(size=d)
        for s, ws in ((1.0, False), (2.5, True)):
            al = umeyama(src, s * src @ R.T + t, with_scale=ws)
            np.testing.assert_allclose(al.rotation, R, atol=1e-12)
            np.testing.assert_allclose(al.translation, t, atol=1e-12)
            assert al.scale == pytest.approx(s, rel=1e-12)
    # a reflection is not a rotation: det stays +1
    src = rng.normal(size=(30, 2))
    al = align_positions(src, src * np.array([1.0, -1.0]), "se2")
    assert np.linalg.det(al.rotation) == pytest.approx(1.0)


# --------------------------------------------------------------------------------------------
# association
# --------------------------------------------------------------------------------------------


def test_interpolation_and_yaw_on_the_circle():
    t_truth = np.array([0.0, 1.0, 2.0])
    pos = np.array([[0.0, 0.0], [2.0, 4.0], [4.0, 0.0]])
    yaw = np.array([3.0, -3.0, 0.0])  # 3.0 -> -3.0 crosses +-pi (short way, 0.283 rad)
    a = associate([-1.0, 0.25, 0.5, 1.5, 3.0], t_truth, pos, truth_yaw=yaw)
    np.testing.assert_array_equal(a.index, [1, 2, 3])
    np.testing.assert_allclose(a.position, [[0.5, 1.0], [1.0, 2.0], [3.0, 2.0]])
    half = 3.0 + 0.5 * (2 * np.pi - 6.0)  # midpoint on the short arc
    expect = (half + np.pi) % (2 * np.pi) - np.pi
    assert a.yaw[1] == pytest.approx(expect)
    assert abs(a.yaw[1]) > 3.0  # not the long-way average 0


def test_no_overlap_names_both_spans():
    with pytest.raises(DataError, match=r"\[10\.000000, 12\.000000\].*\[0\.000000, 2\.000000\]"):
        associate([0.0, 1.0, 2.0], [10.0, 11.0, 12.0], np.zeros((3, 2)))


def test_bad_truth_inputs():
    t = np.arange(4.0)
    good = np.zeros((4, 2))
    bad = good.copy()
    bad[2, 1] = np.nan
    with pytest.raises(DataError, match="truth_pos: row 2"):
        associate(t, t, bad)
    with pytest.raises(ShapeError, match="truth_pos"):
        associate(t, t, np.zeros((3, 2)))
    with pytest.raises(ShapeError, match="truth_pos"):
        associate(t, t, np.zeros((4, 4)))
    with pytest.raises(TimeOrderError, match="t_truth row 2"):
        associate(t, [0.0, 1.0, 1.0, 2.0], good)
    with pytest.raises(ShapeError, match="position_errors"):
        position_errors(np.zeros((4, 2)), np.zeros((4, 3)))
    with pytest.raises(RobolocError, match="align"):
        accuracy_metrics(good, good, align="affine")


# --------------------------------------------------------------------------------------------
# whiteness helpers
# --------------------------------------------------------------------------------------------


def test_autocorrelation_and_ljung_box_by_hand():
    x = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    d = x - 3.0
    r1 = (d[:-1] @ d[1:]) / (d @ d)
    r2 = (d[:-2] @ d[2:]) / (d @ d)
    np.testing.assert_allclose(sample_autocorrelation(x, 2), [r1, r2])
    q, p = ljung_box(x, 2)
    assert q == pytest.approx(5 * 7 * (r1**2 / 4 + r2**2 / 3))
    assert p == pytest.approx(chi2.sf(q, 2))


def test_ljung_box_pvalues_uniform_for_white_and_tiny_for_ar1():
    rng = np.random.default_rng(11)
    p = [ljung_box(rng.standard_normal(300), 10)[1] for _ in range(400)]
    assert kstest(p, "uniform").pvalue > 1e-3
    e = rng.standard_normal(300)
    ar = np.empty_like(e)
    ar[0] = e[0]
    for k in range(1, e.size):
        ar[k] = 0.6 * ar[k - 1] + e[k]
    w = innovation_whiteness(ar[:, None], np.ones((300, 1, 1)))
    assert w.min_pvalue < 1e-10
    assert w.acf[0, 0] == pytest.approx(0.6, abs=0.1)
    assert w.frac_outside >= 0.15  # 0.6^l > 1.96/sqrt(300) for l <= 4 of 20 lags


def test_nis_summary_uses_accepted_only():
    nis = np.array([1.0, 2.0, 100.0, 3.0])
    s = nis_summary(nis, 1, accepted=[True, True, False, True])
    assert s.n == 3
    assert s.mean == pytest.approx(2.0)
    lo, hi = chi2.ppf([0.025, 0.975], 3) / 3
    assert (s.lower, s.upper) == pytest.approx((lo, hi))


# --------------------------------------------------------------------------------------------
# linear-Gaussian Monte Carlo: NEES / NIS / whiteness / PCRLB
# --------------------------------------------------------------------------------------------

DT = 0.1
P0 = np.diag([1.0, 1.0, 0.25, 0.25])


def _simulate(motion, sensors, T, rng, x0=None):
    n = motion.dim
    x = np.empty((T, n))
    m0 = np.zeros(n) if x0 is None else x0
    x[0] = m0 + np.linalg.cholesky(P0) @ rng.standard_normal(n)
    for k in range(1, T):
        x[k] = motion.sample(x[k - 1][None], None, DT, rng)[0]
    t = DT * np.arange(T)
    return t, x, Stream.merge({name: (t, s.sample(x, rng)) for name, s in sensors.items()})


def test_linear_gaussian_kf_is_consistent_and_meets_pcrlb():
    motion = ConstantVelocity(dims=2, accel_psd=0.5)
    sensors = {"pos": PositionFix(state_dim=4, dims=2, sigma=0.3)}
    model = StateSpaceModel(motion, sensors)
    rng = np.random.default_rng(2024)
    M, T = 60, 100
    evs, results, pvals = [], [], []
    for _ in range(M):
        t, x, stream = _simulate(motion, sensors, T, rng)
        res = run_filter(KalmanFilter(), model, Gaussian(np.zeros(4), P0), stream)
        B = pcrlb_for_run(model, stream, t, x, P0)
        np.testing.assert_allclose(B, res.cov, rtol=1e-9, atol=1e-12)  # PCRLB == KF cov
        ev = evaluate(res, t, x[:, :2], truth_state=x, pcrlb=B)
        assert set(ev.metrics) == set(METRIC_KEYS)
        evs.append(ev)
        results.append(res)
        pvals.append(ev.whiteness["pos"].min_pvalue)
    mc = monte_carlo_summary(evs, results)
    # run-averaged full-state NEES: mean inside the bounds on the grand average, ~95 % of steps
    lo, hi = chi2.ppf([0.0005, 0.9995], M * T * 4) / (M * T)
    assert lo < mc.nees.mean < hi
    assert mc.nees.in_bounds_frac > 0.85
    nis = mc.nis["pos"]
    assert nis.dof == 2 and nis.n == M * T
    # the grand mean against wide (99.9 %) bounds, so that a fixed seed is not a coin toss
    lo, hi = chi2.ppf([0.0005, 0.9995], M * T * 2) / (M * T)
    assert lo < nis.mean < hi
    assert nis.lower < 2.0 < nis.upper
    assert abs(nis.in_bounds_frac - 0.95) < 0.02
    # whiteness: per-run min p over 2 components; tiny p-values should be rare
    assert np.mean(np.asarray(pvals) < 0.01) < 0.1
    # RMSE meets the PCRLB: ratio ~ 1 within Monte Carlo error
    assert mc.rmse_over_pcrlb == pytest.approx(1.0, abs=0.05)


def test_overconfident_filter_fails_nees():
    motion = ConstantVelocity(dims=2, accel_psd=0.5)
    sensors = {"pos": PositionFix(state_dim=4, dims=2, sigma=0.3)}
    model_true = StateSpaceModel(motion, sensors)
    model_bad = StateSpaceModel(motion, {"pos": PositionFix(state_dim=4, dims=2, sigma=0.05)})
    rng = np.random.default_rng(1)
    evs = []
    for _ in range(10):
        t, x, stream = _simulate(motion, model_true.sensors, 80, rng)
        res = run_filter(KalmanFilter(), model_bad, Gaussian(np.zeros(4), P0), stream)
        evs.append(evaluate(res, t, x[:, :2]))
    mc = monte_carlo_summary(evs)
    assert mc.nees.mean > mc.nees.upper
    assert mc.nees.in_bounds_frac < 0.2


def test_evaluate_json_nan_as_null_and_bad_inputs():
    T = 5
    res = FilterResult(
        t=np.arange(T, dtype=float),
        mean=np.hstack([TRUTH5 + ERR5, np.zeros((T, 2))]),
        cov=np.tile(np.eye(4), (T, 1, 1)),
        mean_pred=np.zeros((T, 4)),
        cov_pred=np.tile(np.eye(4), (T, 1, 1)),
        cross=np.full((T, 4, 4), np.nan),
        traces={
            "pos": SensorTrace(
                t=np.arange(T, dtype=float),
                row=np.arange(T),
                innovation=np.zeros((T, 2)),
                S=np.tile(np.eye(2), (T, 1, 1)),
                nis=np.array([1.0, 2.0, 3.0, 50.0, 1.0]),
                loglik=np.zeros(T),
                accepted=np.array([True, True, True, False, True]),
            )
        },
    )
    ev = evaluate(res, np.arange(T, dtype=float), TRUTH5)
    d = ev.to_json_dict()
    assert list(d["metrics"]) == list(METRIC_KEYS)
    assert d["metrics"]["rmse_m"] == pytest.approx(np.sqrt(131 / 5))
    assert d["metrics"]["pcrlb_rmse_m"] is None  # NaN -> null
    assert d["metrics"]["runtime_s"] is None
    assert d["metrics"]["n_gated"] == {"pos": 1}
    assert d["metrics"]["nis_mean"] == {"pos": pytest.approx(7 / 4)}
    # NEES with identity covariance = |e|^2
    np.testing.assert_allclose(ev.nees_pos, [25, 1, 1, 4, 100])
    with pytest.raises(DataError, match="do not overlap"):
        evaluate(res, np.arange(T) + 100.0, TRUTH5)
    bad = TRUTH5.copy()
    bad[1, 0] = np.nan
    with pytest.raises(DataError, match="row 1"):
        evaluate(res, np.arange(T, dtype=float), bad)
    with pytest.raises(ShapeError, match="truth_state"):
        evaluate(res, np.arange(T, dtype=float), TRUTH5, truth_state=np.zeros((T, 3)))
    with pytest.raises(ShapeError, match="pcrlb"):
        evaluate(res, np.arange(T, dtype=float), TRUTH5, pcrlb=np.zeros((T, 2, 2)))


def test_full_state_nees_wraps_angles_and_checks_dims():
    T = 3
    t = np.arange(T, dtype=float)
    mean = np.array([[0.0, 0.0, -3.1], [1.0, 0.0, 3.1], [2.0, 0.0, 0.0]])
    truth = np.array([[0.0, 0.0, 3.1], [1.0, 0.0, -3.1], [2.0, 0.0, 0.1]])
    res = FilterResult(
        t=t,
        mean=mean,
        cov=np.tile(np.diag([1.0, 1.0, 0.01]), (T, 1, 1)),
        mean_pred=mean,
        cov_pred=np.tile(np.eye(3), (T, 1, 1)),
        cross=np.full((T, 3, 3), np.nan),
    )
    ev = evaluate(res, t, truth[:, :2], truth_state=truth, angle_indices=(2,))
    d = 2 * np.pi - 6.2  # wrapped yaw error 0.0832 rad, not 6.2 rad
    np.testing.assert_allclose(ev.nees_state, [d**2 / 0.01, d**2 / 0.01, 0.1**2 / 0.01])
    with pytest.raises(ShapeError, match="pos_idx"):
        evaluate(res, t, truth[:, :2], pos_idx=[0, 1, 2])
