"""The UKF on a rotation-vector attitude state (Inertial3D, error_state=False) near a half turn.

``Inertial3D.f`` returns the attitude as ``Log(R) (|phi| <= pi)``, so the sigma points of an
attitude near ``|phi| = pi`` land on both sides of the cut, 2 pi apart; the plain weighted mean
and deviations of those vectors are then meaningless (a mean a third of a turn off and a yaw
standard deviation of 1.5 rad instead of 0.08 here before the fix). The independent answers:

* a Monte Carlo of ``f`` over the prior, the attitude compared *on SO(3)* (local errors
  ``Log(Exp(m)^T Exp(phi_i))`` of the samples about the UKF's mean rotation, and the UKF
  covariance mapped to that local error through the right Jacobian ``J_r(m)``);
* the chi-square distribution of the NEES of a 15-state inertial filter over seeds on a body
  that keeps turning through the cut (truth from ``Inertial3D.sample``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from scipy import stats

from roboloc.core import Gaussian
from roboloc.filters.ukf import UnscentedKalmanFilter, rotvec_indices, unwrap_rotvec
from roboloc.models.augment import RangeBiasMotion
from roboloc.models.inertial3d import (
    GRAVITY,
    Inertial3D,
    right_jacobian,
    so3_exp,
    so3_log,
)


def test_unwrap_rotvec_same_rotation_nearest_reference() -> None:
    rng = np.random.default_rng(3)
    ref = np.array([0.01, -0.02, np.pi - 0.01])
    # points around ref, some pushed across the cut by Log (|phi| <= pi)
    raw = ref + 0.2 * rng.standard_normal((200, 3))
    phi = so3_log(so3_exp(raw))
    assert np.any(np.linalg.norm(phi - ref, axis=1) > 3.0)  # the cut is crossed
    out = unwrap_rotvec(phi, ref)
    np.testing.assert_allclose(so3_exp(out), so3_exp(phi), atol=1e-12)  # same rotations
    np.testing.assert_allclose(out, raw, atol=1e-9)  # the continuous chart about ref
    # nothing to do away from the cut, and the zero vector is kept
    small = 0.1 * rng.standard_normal((20, 3))
    np.testing.assert_array_equal(unwrap_rotvec(small, np.zeros(3)), small)
    np.testing.assert_array_equal(unwrap_rotvec(np.zeros((1, 3)), ref), np.zeros((1, 3)))


def test_rotvec_indices_found_through_bias_wrappers() -> None:
    mot = Inertial3D()
    assert rotvec_indices(mot) == (6,)
    assert rotvec_indices(RangeBiasMotion(mot, 4)) == (6,)
    assert rotvec_indices(RangeBiasMotion(RangeBiasMotion(mot, 2), 1)) == (6,)

    @dataclass(frozen=True)
    class Declared:
        rotvec_indices: tuple[int, ...] = (3, 9)

    assert rotvec_indices(Declared()) == (3, 9)
    assert rotvec_indices(object()) == ()


def test_predict_near_half_turn_matches_monte_carlo_on_so3() -> None:
    mot = Inertial3D(bias=False)
    m0 = np.array([0.0, 0.0, 1.0, 0.5, 0.0, 0.0, 0.02, -0.01, np.pi - 0.03])
    P0 = np.diag([0.01**2] * 3 + [0.05**2] * 3 + [0.02**2, 0.02**2, 0.08**2])
    u = np.array([0.1, 0.0, GRAVITY, 0.0, 0.0, 0.5])  # yaw rate 0.5 rad/s: crosses pi
    dt = 0.1
    pred, _ = UnscentedKalmanFilter().predict(Gaussian(m0, P0), mot, u, dt)
    m1, P1 = pred.mean, pred.cov
    Q = mot.Q(m0, u, dt)

    rng = np.random.default_rng(11)
    N = 100_000
    X = m0 + rng.standard_normal((N, 9)) @ np.linalg.cholesky(P0).T
    Y = mot.f(X, u, dt)
    # position / velocity: plain moments (MC standard error of the mean ~ 1.6e-4 m/s)
    np.testing.assert_allclose(Y[:, :6].mean(axis=0), m1[:6], atol=1e-3)
    sd_mc = np.sqrt(np.diag(np.cov(Y[:, :6].T) + Q[:6, :6]))
    np.testing.assert_allclose(np.sqrt(np.diag(P1[:6, :6])), sd_mc, rtol=0.02)
    # attitude on SO(3): local errors of the samples about the UKF mean rotation
    R1 = so3_exp(m1[6:9])
    E = so3_log(np.einsum("ji,njk->nik", R1, so3_exp(Y[:, 6:9])))
    # the mean rotation: MC standard error 0.08 / sqrt(N) = 2.5e-4 rad (was 0.35 rad off)
    np.testing.assert_allclose(E.mean(axis=0), 0.0, atol=2e-3)
    J = right_jacobian(m1[6:9])
    Ce = J @ (P1[6:9, 6:9] - Q[6:9, 6:9]) @ J.T
    C_mc = np.cov(E.T)
    # standard deviations to 2 % (yaw: 0.080 rad; was 1.47 rad) and the tilt-yaw couplings
    np.testing.assert_allclose(np.sqrt(np.diag(Ce)), np.sqrt(np.diag(C_mc)), rtol=0.02)
    corr = lambda C: C / np.sqrt(np.outer(np.diag(C), np.diag(C)))  # noqa: E731
    np.testing.assert_allclose(corr(Ce), corr(C_mc), atol=0.03)


# ------------------------------------------------------------------------------------------
# NEES over seeds: a level body turning at 1 rad/s (through the cut at yaw = pi every 2 pi s),
# ranged from 4 anchors at two heights, 15 states (biases included).
ANCHORS = np.array([[0.0, 0.0, 0.2], [8.0, 0.0, 2.5], [8.0, 6.0, 0.2], [0.0, 6.0, 2.5]])
SIGMA_R = 0.1  # m
DT = 0.04  # s, IMU control interval
RANGE_EVERY = 3  # a range to every anchor each 0.12 s
T_END = 8.0  # s
SEEDS = 24
CHECK_S = (1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0)


@dataclass(frozen=True)
class _Range3D:
    """|p - a| + e, e ~ N(0, SIGMA_R^2), on the first three states (test-local sensor)."""

    anchor: np.ndarray
    dim: int = 1

    def h(self, x: np.ndarray) -> np.ndarray:
        return np.linalg.norm(np.asarray(x)[..., 0:3] - self.anchor, axis=-1)[..., None]

    def R(self, x: np.ndarray | None = None) -> np.ndarray:
        return np.array([[SIGMA_R**2]])


def _nees_run(seed: int) -> np.ndarray:
    """NEES (15 states) at the CHECK_S times of one seeded run."""
    rng = np.random.default_rng(seed)
    mot = Inertial3D(accel_noise=0.02, gyro_noise=0.002, substeps=4)
    m0 = np.zeros(15)
    m0[0:3] = (4.0, 3.0, 1.0)
    m0[3:6] = (0.3, 0.0, 0.0)
    m0[8] = 2.6  # yaw: the first crossing of pi after ~0.5 s
    sd0 = np.array([0.1] * 3 + [0.05] * 3 + [0.02, 0.02, 0.1] + [0.02] * 3 + [0.002] * 3)
    P0 = np.diag(sd0**2)
    x = m0 + sd0 * rng.standard_normal(15)
    u = np.array([0.0, 0.0, GRAVITY, 0.0, 0.0, 1.0])
    sensors = [_Range3D(a) for a in ANCHORS]
    ukf = UnscentedKalmanFilter()
    bel = Gaussian(m0, P0)
    out = []
    steps = round(T_END / DT)
    checks = {round(c / DT) for c in CHECK_S}
    for k in range(1, steps + 1):
        x = mot.sample(x, u, DT, rng)
        bel, _ = ukf.predict(bel, mot, u, DT)
        if k % RANGE_EVERY == 0:
            for s in sensors:
                z = s.h(x) + SIGMA_R * rng.standard_normal(1)
                bel, _ = ukf.update(bel, s, z)
        if k in checks:
            e = x - bel.mean
            # the attitude error on SO(3), mapped into the filter's phi chart (first order)
            e[6:9] = np.linalg.solve(
                right_jacobian(bel.mean[6:9]),
                so3_log(so3_exp(bel.mean[6:9]).T @ so3_exp(x[6:9])),
            )
            out.append(float(e @ np.linalg.solve(bel.cov, e)))
    return np.asarray(out)


@pytest.fixture(scope="module")
def nees() -> np.ndarray:
    return np.stack([_nees_run(1000 + s) for s in range(SEEDS)])  # (SEEDS, checks)


def test_inertial3d_ukf_nees_within_chi_square_bounds(nees: np.ndarray) -> None:
    n, S, K = 15, SEEDS, len(CHECK_S)
    # SEEDS * ANEES ~ chi2(n * SEEDS) at each check time; two-sided 99 %, Bonferroni over K
    a = 0.01 / K
    lo = stats.chi2.ppf(a / 2, n * S) / S
    hi = stats.chi2.ppf(1 - a / 2, n * S) / S
    anees = nees.mean(axis=0)
    assert np.all((anees > lo) & (anees < hi)), (anees, lo, hi)


def test_compiled_ukf_unwraps_like_the_reference_through_the_cut() -> None:
    """The compiled UKF (Gaussian backend, kind MOTION_INERTIAL3D) equals the reference UKF on
    a body turning through the cut at yaw = pi twice, ranged from 4 anchors at two heights
    (without the kernel's unwrap the means part at the first crossing, by up to 5 rad); a model
    that declares rotation-vector states elsewhere keeps the reference path."""
    from roboloc.core import StateSpaceModel
    from roboloc.core.stream import Stream
    from roboloc.filters.backends import gaussian, select_backend
    from roboloc.filters.run import run_filter
    from roboloc.models.sensors import UwbRange

    rng = np.random.default_rng(5)
    mot = Inertial3D(accel_noise=0.02, gyro_noise=0.002, substeps=4)
    sens = {f"r/{i}": UwbRange(a, state_dim=15, dims=3) for i, a in enumerate(ANCHORS)}
    model = StateSpaceModel(mot, sens, controls=frozenset({"imu"}))
    m0 = np.zeros(15)
    m0[0:3] = (4.0, 3.0, 1.0)
    m0[3:6] = (0.3, 0.0, 0.0)
    m0[8] = 2.6
    sd0 = np.array([0.1] * 3 + [0.05] * 3 + [0.02, 0.02, 0.1] + [0.02] * 3 + [0.002] * 3)
    u = np.array([0.0, 0.0, GRAVITY, 0.0, 0.0, 1.0])
    x = m0 + sd0 * rng.standard_normal(15)
    tz, names, zs = [], [], []
    for k in range(1, round(T_END / DT) + 1):
        x = mot.sample(x, u, DT, rng)
        if k % RANGE_EVERY == 0:
            for nm, sn in sens.items():
                tz.append(k * DT)
                names.append(nm)
                zs.append(sn.h(x) + SIGMA_R * rng.standard_normal(1))
    tz_a, z_a = np.asarray(tz), np.asarray(zs).reshape(-1, 1)
    stream = Stream.merge(
        {
            "imu": (np.array([0.0]), u[None, :]),
            **{nm: (tz_a[np.asarray(names) == nm], z_a[np.asarray(names) == nm]) for nm in sens},
        }
    )
    prior = Gaussian(m0, np.diag(sd0**2))
    kw = {"t0": 0.0, "u0": u}
    fast = run_filter(UnscentedKalmanFilter(), model, prior, stream, backend="compiled", **kw)
    ref = run_filter(UnscentedKalmanFilter(), model, prior, stream, backend="reference", **kw)
    assert fast.backend == "gaussian"
    assert np.ptp(np.linalg.norm(ref.mean[:, 6:9], axis=1)) > 0.5  # it did cross the cut
    np.testing.assert_allclose(fast.mean, ref.mean, rtol=0, atol=1e-8)
    np.testing.assert_allclose(fast.cov, ref.cov, rtol=0, atol=1e-10)

    @dataclass(frozen=True)
    class Elsewhere(Inertial3D):
        rotvec_indices: tuple[int, ...] = (3,)

    odd = StateSpaceModel(Elsewhere(), sens, controls=frozenset({"imu"}))
    why = gaussian.supports(UnscentedKalmanFilter(), odd, prior)
    assert why is not None and "rotation-vector states at [3]" in why
    assert select_backend(UnscentedKalmanFilter(), odd, prior, "auto").name == "reference"
