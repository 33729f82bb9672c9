"""Schmidt ("consider") update of the error-state EKF and the Gauss-Markov bias process.

Independent answers: the partitioned Schmidt-Kalman equations written out by hand (Zanetti &
D'Souza 2013), a Monte Carlo of the filter's actual estimation error on a linear-Gaussian toy
(position + one correlated measurement bias) against chi-square bounds, the plain ESKF (zero
consider variance), and the closed-form stationary variance / autocorrelation of a first-order
Gauss-Markov process.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
from scipy import stats

from roboloc.core.belief import Gaussian
from roboloc.errors import ConfigError, ModelError
from roboloc.filters.backends import eskf as eskf_backend
from roboloc.filters.eskf import ErrorStateEKF, schmidt_update
from roboloc.models.augment import GaussMarkovBiasMotion
from roboloc.pipeline import RunConfig

# ------------------------------------------------------------------------------- toy model
# x = [phi (3, untouched attitude), p (1)], appended consider bias b: z = p + b + v.
Q_P = 0.01  # m^2/s, position random-walk rate
R_Z = 0.05**2  # m^2, white measurement noise
TAU, SIG_B = 2.0, 0.5  # s, m: the correlated bias
DT = 0.1


@dataclass(frozen=True)
class _Base:
    """Random-walk position with three inert attitude entries (the ESKF needs them)."""

    dim: int = 4
    is_linear: bool = True

    def f(self, x: Any, u: Any, dt: float) -> Any:
        return np.asarray(x, dtype=np.float64)

    def F(self, x: Any, u: Any, dt: float) -> Any:
        return np.eye(4)

    def Q(self, x: Any, u: Any, dt: float) -> Any:
        q = np.zeros((4, 4))
        q[3, 3] = Q_P * dt
        return q

    def sample(self, x: Any, u: Any, dt: float, rng: np.random.Generator) -> Any:
        xs = np.array(x, dtype=np.float64)
        xs[..., 3] += math.sqrt(Q_P * dt) * rng.standard_normal(xs.shape[:-1])
        return xs


@dataclass(frozen=True)
class _Z:
    """z = p + b + v."""

    dim: int = 1

    def h(self, x: Any) -> Any:
        return np.array([x[3] + x[4]])

    def H(self, x: Any) -> Any:
        return np.array([[0.0, 0.0, 0.0, 1.0, 1.0]])

    def R(self, x: Any = None) -> Any:
        return np.array([[R_Z]])


def _motion(sig_b: float = SIG_B) -> GaussMarkovBiasMotion:
    return GaussMarkovBiasMotion(_Base(), (TAU,), (sig_b,))


def _prior(sig_b: float = SIG_B) -> Gaussian:
    return Gaussian(np.zeros(5), np.diag([1e-6, 1e-6, 1e-6, 0.2**2, sig_b**2]))


def _filters() -> tuple[ErrorStateEKF, ErrorStateEKF]:
    kw: dict[str, Any] = {"attitude": (0, 3), "divergence": None}
    return ErrorStateEKF(**kw, consider=(4, 5)), ErrorStateEKF(**kw)


def _random_spd(rng: np.random.Generator, n: int) -> np.ndarray:
    A = rng.standard_normal((n, n))
    return A @ A.T + n * np.eye(n)


# -------------------------------------------------------------------- (a) the update itself
def test_schmidt_update_equals_partitioned_schmidt_kalman_equations() -> None:
    """Gain rows of the consider states zero; estimated block P_xx - K_x S K_x^T, cross
    block P_xc - K_x (H_x P_xc + H_c P_cc), consider block unchanged (Zanetti & D'Souza
    2013, eqs. for the Schmidt-Kalman filter), written here independently of the Joseph form."""
    rng = np.random.default_rng(3)
    n, m, c0 = 9, 2, 6
    P = _random_spd(rng, n)
    H = rng.standard_normal((m, n))
    R = _random_spd(rng, m) * 0.1
    y = rng.standard_normal(m)
    x0 = rng.standard_normal(n)
    mean, cov, info = schmidt_update(x0, P, H, R, y, None, (c0, n))
    assert info.accepted
    x, c = slice(0, c0), slice(c0, n)
    S = H @ P @ H.T + R
    Kx = (P[x, x] @ H[:, x].T + P[x, c] @ H[:, c].T) @ np.linalg.inv(S)
    np.testing.assert_allclose(mean[x], x0[x] + Kx @ y, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(mean[c], x0[c])
    np.testing.assert_allclose(cov[x, x], P[x, x] - Kx @ S @ Kx.T, rtol=0, atol=1e-11)
    cross = P[x, c] - Kx @ (H[:, x] @ P[x, c] + H[:, c] @ P[c, c])
    np.testing.assert_allclose(cov[x, c], cross, rtol=0, atol=1e-11)
    np.testing.assert_allclose(cov[c, c], P[c, c], rtol=0, atol=1e-12)
    np.testing.assert_allclose(info.S, S, rtol=1e-13)
    assert info.nis == pytest.approx(float(y @ np.linalg.solve(S, y)), rel=1e-12)


def test_schmidt_gate_uses_the_estimated_part() -> None:
    """The gate tests y^T S_x^-1 y, S_x = H_x P_xx H_x^T + R: an innovation inside the full
    S's gate but outside S_x's is rejected, the belief returned unchanged."""
    P = np.diag([1.0, 4.0])
    H = np.array([[1.0, 1.0]])
    R = np.array([[1.0]])
    y = np.array([3.0])  # NIS 9 / 2 (estimated part) vs 9 / 6 (full)
    _, c, ok = schmidt_update(np.zeros(2), P, H, R, y, 4.0, (1, 2))
    assert not ok.accepted and ok.nis == pytest.approx(9.0 / 6.0)
    np.testing.assert_array_equal(c, P)
    _, _, ok2 = schmidt_update(np.zeros(2), P, H, R, np.array([1.5]), 4.0, (1, 2))
    assert ok2.accepted


def _run(filt: ErrorStateEKF, zs: np.ndarray, sig_b: float = SIG_B) -> tuple[Any, Any]:
    """Filter one measurement sequence; (T, 5) means and (T, 5, 5) covariances."""
    mot, sen = _motion(sig_b), _Z()
    b = _prior(sig_b)
    means, covs = [], []
    for z in zs:
        b, _ = filt.predict(b, mot, None, DT)
        b, _ = filt.update(b, sen, np.array([z]))
        means.append(b.mean)
        covs.append(b.cov)
    return np.array(means), np.array(covs)


def _simulate(rng: np.random.Generator, M: int, T: int) -> tuple[np.ndarray, np.ndarray]:
    """M independent truths (p, b) (M, T, 2) and their measurements (M, T)."""
    p = 0.2 * rng.standard_normal(M)
    b = SIG_B * rng.standard_normal(M)
    phi = math.exp(-DT / TAU)
    truth = np.empty((M, T, 2))
    zs = np.empty((M, T))
    for k in range(T):
        p = p + math.sqrt(Q_P * DT) * rng.standard_normal(M)
        b = phi * b + SIG_B * math.sqrt(1 - phi * phi) * rng.standard_normal(M)
        truth[:, k, 0], truth[:, k, 1] = p, b
        zs[:, k] = p + b + math.sqrt(R_Z) * rng.standard_normal(M)
    return truth, zs


def test_schmidt_covariance_is_the_actual_error_covariance_monte_carlo() -> None:
    """Monte Carlo (400 truths of position + Gauss-Markov bias): the sample variance of the
    consider filter's position error matches its reported variance within the two-sided
    99.9 % chi-square interval at every checked epoch, and so do the bias variance and the
    position-bias covariance (Fisher z); the filter that ignores the bias (white model) fails
    the same check (overconfident), so the check can fail."""
    rng = np.random.default_rng(11)
    M, T = 400, 40
    truth, zs = _simulate(rng, M, T)
    sch, _ = _filters()
    err = np.empty((M, T, 2))
    P = None
    for i in range(M):
        mean, cov = _run(sch, zs[i])
        assert np.all(mean[:, 4] == 0.0)  # the consider state is never estimated
        err[i] = mean[:, 3:5] - truth[i]
        P = cov if P is None else P
        np.testing.assert_allclose(cov, P, rtol=0, atol=1e-15)  # data-independent
    assert P is not None
    lo, hi = stats.chi2.ppf([0.0005, 0.9995], M)
    for k in (4, 14, 39):
        for j in (0, 1):  # position, bias
            s2 = float(np.sum(err[:, k, j] ** 2))  # zero-mean errors: M dof
            var = float(P[k, 3 + j, 3 + j])
            assert lo <= s2 / var <= hi, (k, j, s2 / M, var)
        r_hat = float(np.corrcoef(err[:, k, 0], err[:, k, 1])[0, 1])
        r = float(P[k, 3, 4] / math.sqrt(P[k, 3, 3] * P[k, 4, 4]))
        zscore = (math.atanh(r_hat) - math.atanh(r)) * math.sqrt(M - 3)
        assert abs(zscore) < 3.3, (k, r_hat, r)
    # the white model (no bias state, R only) on the same data is far outside the interval
    white = ErrorStateEKF(attitude=(0, 3), divergence=None)
    e_w = np.empty(M)
    for i in range(M):
        b = Gaussian(np.zeros(4), np.diag([1e-6, 1e-6, 1e-6, 0.2**2]))
        for z in zs[i, :15]:
            b, _ = white.predict(b, _Base(), None, DT)
            b, _ = white.update(b, _WhiteZ(), np.array([z]))
        e_w[i] = b.mean[3] - truth[i, 14, 0]
    assert float(np.sum(e_w**2)) / float(b.cov[3, 3]) > hi


@dataclass(frozen=True)
class _WhiteZ:
    dim: int = 1

    def h(self, x: Any) -> Any:
        return np.array([x[3]])

    def H(self, x: Any) -> Any:
        return np.array([[0.0, 0.0, 0.0, 1.0]])

    def R(self, x: Any = None) -> Any:
        return np.array([[R_Z]])


# ------------------------------------------------------------- consider covariance analysis
def _plain_run(zs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The ESKF without the bias (white model) on one sequence: (T, 4) means, (T, 4, 4)."""
    plain = ErrorStateEKF(attitude=(0, 3), divergence=None)
    b = Gaussian(np.zeros(4), np.diag([1e-6, 1e-6, 1e-6, 0.2**2]))
    means, covs = [], []
    for z in zs:
        b, _ = plain.predict(b, _Base(), None, DT)
        b, _ = plain.update(b, _WhiteZ(), np.array([z]))
        means.append(b.mean)
        covs.append(b.cov)
    return np.array(means), np.array(covs)


def _analysis() -> ErrorStateEKF:
    return ErrorStateEKF(
        attitude=(0, 3), divergence=None, consider=(4, 5), consider_mode="analysis"
    )


def test_analysis_estimate_is_the_plain_filter() -> None:
    """Consider analysis (sigma_b = 0.5 m): mean and carried filter covariance equal the
    plain ESKF without the bias state to 1e-12; the reported covariance is larger."""
    rng = np.random.default_rng(5)
    _, zs = _simulate(rng, 1, 30)
    filt, mot, sen = _analysis(), _motion(), _Z()
    b: Any = _prior()
    pm, pc = _plain_run(zs[0])
    for k, z in enumerate(zs[0]):
        b, _ = filt.predict(b, mot, None, DT)
        b, info = filt.update(b, sen, np.array([z]))
        assert info.accepted
        np.testing.assert_allclose(b.mean[:4], pm[k], rtol=0, atol=1e-12)
        assert b.mean[4] == 0.0
        np.testing.assert_allclose(b.filter_cov, pc[k], rtol=0, atol=1e-12)
        assert b.cov[3, 3] > 2.0 * pc[k][3, 3]


def test_analysis_covariance_is_the_actual_error_covariance_monte_carlo() -> None:
    """Monte Carlo as for the Schmidt update: the plain filter's estimate, whose own variance
    is overconfident (fails), has the analysis' reported variance (within 99.9 %)."""
    rng = np.random.default_rng(13)
    M, T = 400, 25
    truth, zs = _simulate(rng, M, T)
    filt, mot, sen = _analysis(), _motion(), _Z()
    err = np.empty((M, T))
    P = Pf = None
    for i in range(M):
        b: Any = _prior()
        for k, z in enumerate(zs[i]):
            b, _ = filt.predict(b, mot, None, DT)
            b, _ = filt.update(b, sen, np.array([z]))
            err[i, k] = b.mean[3] - truth[i, k, 0]
            if i == 0 and k == T - 1:
                P, Pf = b.cov, b.filter_cov
    assert P is not None and Pf is not None
    lo, hi = stats.chi2.ppf([0.0005, 0.9995], M)
    s2 = float(np.sum(err[:, -1] ** 2))
    assert lo <= s2 / float(P[3, 3]) <= hi
    assert s2 / float(Pf[3, 3]) > hi  # the plain filter's own covariance is overconfident


def test_analysis_gate_is_the_plain_filters() -> None:
    """A measurement the plain filter's gate rejects is rejected, the belief unchanged."""
    filt = _analysis()
    g = _prior()
    plain_S = 0.2**2 + R_Z
    z = np.array([3.0 * math.sqrt(plain_S)])  # NIS 9 for the plain filter, ~0.3 with the bias
    post, info = filt.update(g, _Z(), z, gate=6.63)
    assert not info.accepted and info.nis == pytest.approx(9.0, rel=1e-12)
    assert post is g


# --------------------------------------------------------- (b) zero consider variance = plain
def test_zero_consider_variance_equals_the_plain_filter() -> None:
    """With sigma_b = 0 (and a zero prior variance) the consider state carries nothing: the
    estimated block equals the plain ESKF (no bias in h) to 1e-12."""
    rng = np.random.default_rng(5)
    _, zs = _simulate(rng, 1, 30)
    sch, _ = _filters()
    mean, cov = _run(sch, zs[0], sig_b=0.0)
    plain = ErrorStateEKF(attitude=(0, 3), divergence=None)
    b = Gaussian(np.zeros(4), np.diag([1e-6, 1e-6, 1e-6, 0.2**2]))
    for k, z in enumerate(zs[0]):
        b, _ = plain.predict(b, _Base(), None, DT)
        b, _ = plain.update(b, _WhiteZ(), np.array([z]))
        np.testing.assert_allclose(mean[k, :4], b.mean, rtol=0, atol=1e-12)
        np.testing.assert_allclose(cov[k, :4, :4], b.cov, rtol=0, atol=1e-12)
        assert np.all(cov[k, 4, :] == 0.0)


def test_consider_none_is_the_unchanged_update() -> None:
    """``consider=None`` (the default) is the plain ESKF bit for bit."""
    a = ErrorStateEKF(attitude=(0, 3), divergence=None)
    assert a.consider is None
    b = ErrorStateEKF(attitude=(0, 3), divergence=None, consider=None)
    g = _prior()
    ra, _ = a.update(g, _Z(), np.array([0.3]))
    rb, _ = b.update(g, _Z(), np.array([0.3]))
    np.testing.assert_array_equal(ra.mean, rb.mean)
    np.testing.assert_array_equal(ra.cov, rb.cov)


def test_consider_mode_validated() -> None:
    with pytest.raises(ConfigError, match="consider_mode"):
        ErrorStateEKF(consider=(15, 20), consider_mode="both")


def test_consider_slice_validated() -> None:
    with pytest.raises(ConfigError, match="consider"):
        ErrorStateEKF(consider=(8, 12))  # overlaps the attitude (6, 9)
    with pytest.raises(ConfigError, match="consider"):
        ErrorStateEKF(consider=(5, 5))
    f = ErrorStateEKF(attitude=(0, 3), consider=(4, 9))
    with pytest.raises(ConfigError, match="state dimension 5"):
        f.update(_prior(), _Z(), np.array([0.0]))


def test_compiled_backend_declines_consider() -> None:
    f = ErrorStateEKF(consider=(15, 23))
    why = eskf_backend.supports(f, None, None)
    assert why is not None and "consider" in why


# ----------------------------------------------------------------- (c) Gauss-Markov process
def test_gauss_markov_stationary_variance_and_autocorrelation() -> None:
    """Sampled chains from the stationary start: variance sigma^2 (chi-square 99.9 %) and
    autocorrelation exp(-lag / tau) (4 standard errors), two biases with different tau."""
    mot = GaussMarkovBiasMotion(_Base(), (0.5, 3.0), (0.3, 1.2))
    rng = np.random.default_rng(7)
    N, steps = 20000, 12
    x = np.zeros((N, 6))
    x[:, 4:] = np.array([0.3, 1.2]) * rng.standard_normal((N, 2))
    x0 = x.copy()
    for _ in range(steps):
        x = mot.sample(x, None, DT, rng)
    lo, hi = stats.chi2.ppf([0.0005, 0.9995], N)
    for j, (tau, sd) in enumerate(((0.5, 0.3), (3.0, 1.2))):
        s2 = float(np.sum(x[:, 4 + j] ** 2))
        assert lo <= s2 / sd**2 <= hi
        rho = float(np.mean(x0[:, 4 + j] * x[:, 4 + j]) / sd**2)
        assert rho == pytest.approx(math.exp(-steps * DT / tau), abs=4.0 / math.sqrt(N))


def test_gauss_markov_covariance_closed_form() -> None:
    """F, Q over n steps of dt compose to one step of n dt (the exact discretisation) and the
    propagated variance tends to sigma^2 from any start."""
    mot = GaussMarkovBiasMotion(_Base(), (2.0,), (0.4,))
    P = np.zeros((5, 5))
    for _ in range(10):
        F, Q = mot.F(None, None, 0.05), mot.Q(None, None, 0.05)
        P = F @ P @ F.T + Q
    Q1 = mot.Q(None, None, 0.5)
    assert P[4, 4] == pytest.approx(Q1[4, 4], rel=1e-12)
    assert P[4, 4] == pytest.approx(0.4**2 * (1 - math.exp(-2 * 0.5 / 2.0)), rel=1e-12)
    assert mot.F(None, None, 0.5)[4, 4] == pytest.approx(math.exp(-0.25), rel=1e-15)
    P = np.zeros((5, 5))
    P[4, 4] = 9.0
    for _ in range(2000):
        F, Q = mot.F(None, None, 0.05), mot.Q(None, None, 0.05)
        P = F @ P @ F.T + Q
    assert P[4, 4] == pytest.approx(0.16, rel=1e-9)
    x = np.array([0, 0, 0, 1.0, 0.8])
    np.testing.assert_allclose(mot.f(x, None, 0.5), [0, 0, 0, 1.0, 0.8 * math.exp(-0.25)])


def test_gauss_markov_validation() -> None:
    with pytest.raises(ModelError, match="taus"):
        GaussMarkovBiasMotion(_Base(), (0.0,), (0.1,))
    with pytest.raises(ModelError, match="sigmas"):
        GaussMarkovBiasMotion(_Base(), (1.0, 2.0), (0.1,))
    with pytest.raises(ModelError, match="sigmas"):
        GaussMarkovBiasMotion(_Base(), (1.0,), (-0.1,))


# ------------------------------------------------------------------------------ configuration
def test_config_keys_validated() -> None:
    c = RunConfig.load(overrides={"bias.uwb_tdoa": "consider", "bias.tdoa_tau": 2.0})
    assert c.bias.uwb_tdoa == "consider" and c.bias.tdoa_tau == 2.0 and c.bias.tdoa_sigma == 0.0
    assert c.bias.tdoa_consider == "analysis"
    with pytest.raises(ConfigError, match="tdoa_consider"):
        RunConfig.load(overrides={"bias.tdoa_consider": "both"})
    assert dict(RunConfig.load().bias.tdoa_pair_sigma) == {}
    with pytest.raises(ConfigError, match=r'"auto" or "consider"'):
        RunConfig.load(overrides={"bias.uwb_tdoa": "schmidt"})
    with pytest.raises(ConfigError, match="tdoa_tau"):
        RunConfig.load(overrides={"bias.tdoa_tau": 0.0})
    with pytest.raises(ConfigError, match=r"tdoa_pair_sigma\.0-1"):
        RunConfig.load(overrides={"bias.tdoa_pair_sigma": {"0-1": -1.0}})
    with pytest.raises(ConfigError, match='expected true, false or "auto"'):
        RunConfig.load(overrides={"bias.uwb_range": "consider"})


def test_gauss_markov_motion_is_stored_as_data() -> None:
    """A consider run writes its model as data (``roboloc evaluate`` reads it back): the
    Gauss-Markov bias motion round-trips bit for bit without importing the filter."""
    import subprocess
    import sys

    code = (
        "import numpy as np\n"
        "from roboloc.core import Gaussian, StateSpaceModel\n"
        "from roboloc.io.modelspec import model_from_dict, model_to_dict\n"
        "from roboloc.models.augment import GaussMarkovBiasMotion\n"
        "from roboloc.models.motion import ConstantVelocity\n"
        "from roboloc.models.sensors import PositionFix\n"
        "m = GaussMarkovBiasMotion(ConstantVelocity(2, 0.5), (0.5, 3.0), (0.3, 1.2))\n"
        "model = StateSpaceModel(m, {'qr': PositionFix(state_dim=6, sigma=0.05)})\n"
        "prior = Gaussian(np.zeros(6), np.eye(6))\n"
        "back = model_from_dict(model_to_dict(model, prior)).model.motion\n"
        "x = np.arange(6.0) / 7.0\n"
        "assert type(back) is type(m) and repr(back) == repr(m), (back, m)\n"
        "assert np.array_equal(back.Q(x, None, 0.1), m.Q(x, None, 0.1))\n"
        "assert np.array_equal(back.f(x, None, 0.1), m.f(x, None, 0.1))\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
