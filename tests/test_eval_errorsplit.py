"""Table I error split: the paper's scalar identities hold exactly per step, and the error
variances match P, C, Q, R within chi-square bounds."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from roboloc.core.belief import Gaussian
from roboloc.core.model import StateSpaceModel
from roboloc.core.stream import Stream
from roboloc.errors import ConfigError, DataError, ShapeError
from roboloc.eval import error_split, error_split_from_run, error_split_scalar
from roboloc.filters import KalmanFilter, ScalarKalman, run_filter
from roboloc.models import ConstantVelocity, PositionFix


def _chi2_ok(stat: float, dof: int, p: float = 1e-3) -> bool:
    lo, hi = chi2.ppf([p / 2, 1 - p / 2], dof)
    return bool(lo < stat < hi)


@pytest.mark.parametrize("convention", ["truth_minus_estimate", "estimate_minus_truth"])
def test_scalar_identities_exact(convention):
    kf = ScalarKalman(phi=1.0, Q=0.04, R=0.25, drive=1.5)
    sim = kf.simulate(0.0, 60, np.random.default_rng(0), P0=0.5)
    sp = error_split_scalar(sim.x, sim.x_m, sim.history, phi=1.0, drive=1.5, convention=convention)
    sign = 1.0 if convention == "truth_minus_estimate" else -1.0
    # the simulator's own Table I errors (truth minus estimate, eq. 26)
    np.testing.assert_allclose(sp.e_r[:, 0], sim.e_r, atol=1e-12)
    np.testing.assert_allclose(sp.e_m["x_m"][:, 0], sim.e_m, atol=1e-12)
    np.testing.assert_allclose(sp.e_p[:, 0], sign * sim.e_p, atol=1e-12)
    np.testing.assert_allclose(sp.e[:, 0], sign * sim.e, atol=1e-12)
    # eq. 18 / 21: e = (1 - K) e_p -/+ K e_m, per step, written out independently
    K = sim.history.K
    em = sim.x_m - sim.x
    if convention == "truth_minus_estimate":
        expect = (1 - K) * (sim.x - sim.history.x_p) - K * em
    else:
        expect = (1 - K) * (sim.history.x_p - sim.x) + K * em
    np.testing.assert_allclose(sp.e[:, 0], expect, atol=1e-12)
    np.testing.assert_allclose(sp.fused_error()[:, 0], expect, atol=1e-12)
    # eq. 26: e_p(t+1) = Phi e(t) +- e_r
    np.testing.assert_allclose(sp.propagated_error(), sp.e_p[1:], atol=1e-12)


def test_scalar_variances_match_P_C_Q_R():
    phi, Q, R = 0.9, 0.04, 0.25
    kf = ScalarKalman(phi=phi, Q=Q, R=R)
    rng = np.random.default_rng(1)
    M, T = 3000, 12
    e_p = np.empty((M, T))
    e = np.empty((M, T))
    e_r, e_m = [], []
    for i in range(M):
        sim = kf.simulate(2.0, T, rng, P0=1.0)
        sp = error_split_scalar(sim.x, sim.x_m, sim.history, phi=phi)
        e_p[i], e[i] = sp.e_p[:, 0], sp.e[:, 0]
        e_r.append(sp.e_r[:, 0])
        e_m.append(sp.e_m["x_m"][:, 0])
    h = sim.history  # deterministic: P, C, K do not depend on the data
    # eq. 22 = eq. 24 at the optimal gain
    np.testing.assert_allclose((1 - h.K) ** 2 * h.P + h.K**2 * R, (1 - h.K) * h.P, rtol=1e-12)
    for t in (0, 3, T - 1):
        assert _chi2_ok(np.sum(e_p[:, t] ** 2) / h.P[t], M)  # E[e_p^2] = P(t) (eq. 27)
        assert _chi2_ok(np.sum(e[:, t] ** 2) / h.C[t], M)  # E[e^2] = C(t) (eq. 24)
    er, em = np.concatenate(e_r), np.concatenate(e_m)
    assert _chi2_ok(np.sum(er**2) / Q, er.size)
    assert _chi2_ok(np.sum(em**2) / R, em.size)
    # statistics of one long run: achieved reduction ~ the predicted (1 - K) at steady state
    sim = kf.simulate(0.0, 20_000, np.random.default_rng(2), P0=1.0)
    st = error_split_scalar(sim.x, sim.x_m, sim.history, phi=phi).statistics()
    ss = kf.steady_state()
    assert st.predicted_reduction[0] == pytest.approx(1 - ss.K, rel=1e-3)
    # the ratio of two correlated mean squares: ~2 % relative error at N = 20000
    assert st.reduction[0] == pytest.approx(1 - ss.K, rel=0.06)
    assert st.e_r.var[0] == pytest.approx(Q, rel=0.05)
    assert st.e_m["x_m"].var[0] == pytest.approx(R, rel=0.05)
    assert abs(st.e.mean[0]) < 4 * np.sqrt(ss.C / 20_000 * 20)  # unbiased (correlated samples)


def _cv_run(rng, T=80, dt=0.1):
    motion = ConstantVelocity(dims=2, accel_psd=0.4)
    sens = PositionFix(state_dim=4, dims=2, sigma=0.2)
    model = StateSpaceModel(motion, {"pos": sens})
    P0 = np.diag([0.3, 0.3, 0.1, 0.1])
    t = dt * np.arange(T)
    x = np.empty((T, 4))
    x[0] = np.linalg.cholesky(P0) @ rng.standard_normal(4)
    for k in range(1, T):
        x[k] = motion.sample(x[k - 1][None], None, dt, rng)[0]
    stream = Stream.merge({"pos": (t, sens.sample(x, rng))})
    res = run_filter(KalmanFilter(), model, Gaussian(np.zeros(4), P0), stream)
    return model, stream, t, x, res


def test_split_from_run_identities_and_chi2():
    rng = np.random.default_rng(3)
    M = 40
    nees_p, nees_f, qstat, rstat, n_r, n_m = [], [], 0.0, 0.0, 0, 0
    for _ in range(M):
        model, stream, t, x, res = _cv_run(rng)
        sp = error_split_from_run(res, model, stream, t, x)
        F = model.motion.F(None, None, 0.1)
        Q = model.motion.Q(None, None, 0.1)
        R = model.sensors["pos"].R()
        # eq. 26 in matrix form (truth minus estimate): e_p(k+1) = F e(k) + e_r(k), exactly
        np.testing.assert_allclose(sp.e_p[1:], sp.e[:-1] @ F.T + sp.e_r, atol=1e-12)
        # e_m = z - H x, e_r = x(k+1) - F x(k)
        z = np.array([m.z for m in stream])
        np.testing.assert_allclose(sp.e_m["pos"], z - x[:, :2], atol=1e-12)
        np.testing.assert_allclose(sp.e_r, x[1:] - x[:-1] @ F.T, atol=1e-12)
        qstat += float(np.sum(sp.e_r * np.linalg.solve(Q, sp.e_r.T).T))
        rstat += float(np.sum(sp.e_m["pos"] ** 2) / R[0, 0])
        n_r += sp.e_r.size
        n_m += sp.e_m["pos"].size
        nees_p.append(sp.nees_pred())
        nees_f.append(sp.nees())
    assert _chi2_ok(qstat, n_r)
    assert _chi2_ok(rstat, n_m)
    # NEES at a fixed epoch summed over independent runs ~ chi2(4 M)
    nees_p, nees_f = np.array(nees_p), np.array(nees_f)
    for k in (5, 40, 79):
        assert _chi2_ok(nees_p[:, k].sum(), 4 * M)
        assert _chi2_ok(nees_f[:, k].sum(), 4 * M)
    st = sp.statistics()
    assert np.all(st.predicted_reduction < 1.0)


def test_split_with_commanded_trajectory_and_array_api():
    rng = np.random.default_rng(4)
    model, stream, t, x, res = _cv_run(rng, T=30)
    planned = np.cumsum(np.full((30, 2), 0.05), axis=0)
    sp = error_split_from_run(res, model, stream, t, x, commanded=planned, state_slice=slice(0, 2))
    np.testing.assert_allclose(sp.e_r, np.diff(x[:, :2], axis=0) - 0.05, atol=1e-12)
    assert sp.P.shape == (30, 2, 2)
    a = error_split(
        x[:, :2],
        res.mean_pred[:, :2],
        res.mean[:, :2],
        commanded=planned,
        convention="estimate_minus_truth",
    )
    np.testing.assert_allclose(a.e, -sp.e, atol=1e-12)
    np.testing.assert_allclose(a.e_r, sp.e_r, atol=1e-12)


def test_split_bad_inputs():
    rng = np.random.default_rng(5)
    model, stream, t, x, res = _cv_run(rng, T=20)
    with pytest.raises(ShapeError, match="truth_states"):
        error_split_from_run(res, model, stream, t, x[:, :3])
    bad = x.copy()
    bad[4, 2] = np.nan
    with pytest.raises(DataError, match="non-finite"):
        error_split_from_run(res, model, stream, t, bad)
    with pytest.raises(DataError, match="epochs"):
        error_split_from_run(res, model, stream[:10], t, x)
    with pytest.raises(DataError, match="cover"):
        error_split_from_run(res, model, stream, t[5:], x[5:])
    with pytest.raises(ConfigError, match="convention"):
        error_split(x, x, x, convention="other")
    with pytest.raises(ShapeError, match="predicted"):
        error_split(x, x[:-1], x)
    nan = x.copy()
    nan[3, 0] = np.nan
    with pytest.raises(DataError, match="truth: row 3"):
        error_split(nan, x, x)


def test_split_from_run_nonlinear_equals_model_methods(monkeypatch: pytest.MonkeyPatch) -> None:
    """Unicycle driven by odometry, UWB ranges at half rate with one NaN: the compiled e_r and
    e_m equal the models' own f and h applied epoch by epoch (the Python path)."""
    import roboloc.eval.errorsplit as es
    from roboloc.filters import ExtendedKalmanFilter
    from roboloc.models import Gaussian1D, Unicycle, UwbRange

    motion = Unicycle(sigma_v=0.05, sigma_omega=0.02, sigma_pos=0.01)
    anchors = [(0.0, 0.0), (10.0, 0.0), (10.0, 8.0)]
    sensors = {
        f"uwb{i}": UwbRange(anchor=a, state_dim=3, dims=2, noise=Gaussian1D(0.1, bias=0.02))
        for i, a in enumerate(anchors)
    }
    model = StateSpaceModel(motion, sensors, controls={"odometry"})
    rng = np.random.default_rng(4)
    t = 0.05 * np.arange(60)
    u = np.column_stack([0.5 + 0.1 * np.sin(t), 0.3 * np.cos(0.5 * t)])
    x = np.empty((t.size, 3))
    x[0] = [2.0, 3.0, 0.4]
    for k in range(1, t.size):
        x[k] = motion.sample(x[k - 1][None], u[k - 1], t[k] - t[k - 1], rng)[0]
    per = {k: (t[1::2], s.sample(x[1::2], rng)) for k, s in sensors.items()}
    z = np.array(per["uwb1"][1], dtype=float)
    z[4] = np.nan
    per["uwb1"] = (t[1::2], z)
    per["odometry"] = (t, u)
    stream = Stream.merge(per)
    res = run_filter(
        ExtendedKalmanFilter(), model, Gaussian(x[0], np.eye(3) * 0.1), stream, on_nan="skip"
    )
    fast = error_split_from_run(res, model, stream, t, x)
    monkeypatch.setattr(es, "_compiled", lambda name: None)
    slow = error_split_from_run(res, model, stream, t, x)
    np.testing.assert_allclose(fast.e_r, slow.e_r, rtol=1e-12, atol=1e-14)
    assert list(fast.e_m) == list(slow.e_m) == ["uwb0", "uwb1", "uwb2"]
    for k in fast.e_m:
        np.testing.assert_allclose(fast.e_m[k], slow.e_m[k], rtol=1e-12, atol=1e-14)
    assert fast.e_m["uwb1"].shape == (t[1::2].size - 1, 1)  # the NaN is left out
    # and e_m is z - (|p - a| + bias) at the truth, by hand
    want = per["uwb0"][1][:, 0] - (np.linalg.norm(x[1::2, :2] - anchors[0], axis=1) + 0.02)
    np.testing.assert_allclose(fast.e_m["uwb0"][:, 0], want, atol=1e-12)
