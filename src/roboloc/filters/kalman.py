"""The linear Kalman filter as pure predict / update functions and a :class:`BayesFilter`.

The paper derives the scalar filter: the gain K = P / (P + R) (eq. 23), the posterior variance
C = (1 - K) P (eq. 24) and the propagation P(t+1) = Phi^2 C + Q (eq. 27). This module
implements their matrix generalisation, K = P H^T S^-1 with S = H P H^T + R, the Joseph-form
posterior (I - K H) P (I - K H)^T + K R K^T (equal to eq. 24 for the optimal gain, and PSD for
any gain), and P' = F P F^T + Q. :func:`kf_predict` and :func:`kf_update` validate their
inputs and never modify them; :class:`KalmanFilter` applies them to the linear models of a
:class:`~roboloc.core.model.StateSpaceModel` inside :func:`~roboloc.filters.run.run_filter`.
The private helpers here (Gaussian update from an innovation, Cholesky with a clear error,
angle wrapping) are shared by the EKF and the UKF.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg as sla
from numpy.typing import ArrayLike, NDArray

from roboloc.core.belief import Gaussian
from roboloc.core.validate import as_covariance, as_matrix, as_vector
from roboloc.core.validate import wrap_angle as _wrap
from roboloc.errors import ConfigError, ModelError, NumericalError, ShapeError
from roboloc.filters.base import BayesFilter, UpdateInfo
from roboloc.filters.robust import DivergenceCheck, StudentT, guarded_cholesky

__all__ = ["KalmanFilter", "kf_predict", "kf_update"]

Array = NDArray[np.float64]
Residual = Callable[[Array, Array], Array]

_LOG_2PI = float(np.log(2.0 * np.pi))


# --------------------------------------------------------------------------------------------
# shared helpers (also used by ekf.py / ukf.py)
# --------------------------------------------------------------------------------------------


def _sym(a: Array) -> Array:
    """Symmetric part of a square matrix."""
    return np.asarray(0.5 * (a + a.T))


def _as_gaussian(prior: Any, name: str = "prior") -> Gaussian:
    """A validated :class:`Gaussian` from a Gaussian or a ``(mean, cov)`` pair."""
    if isinstance(prior, Gaussian):
        return prior
    if isinstance(prior, tuple) and len(prior) == 2:
        mean = as_vector(prior[0], f"{name} mean")
        return Gaussian(mean, as_covariance(prior[1], f"{name} cov", mean.shape[0]))
    raise ConfigError(
        f"{name}: expected a Gaussian or a (mean (n,), cov (n, n)) tuple, "
        f"got {type(prior).__name__}"
    )


def _shaped(a: Any, name: str, shape: tuple[int, ...]) -> Array:
    """``a`` as float64 with exactly ``shape`` (cheap per-step check of model outputs).

    Missing leading axes of length 1 are added (a scalar R for m = 1, an H row of shape (n,)).
    """
    out = np.asarray(a, dtype=np.float64)
    if out.shape == shape:
        return out
    k = len(shape) - out.ndim
    if k > 0 and all(d == 1 for d in shape[:k]) and out.shape == shape[k:]:
        return out.reshape(shape)
    raise ShapeError(f"{name}: expected shape {shape}, got {out.shape}")


def _require_linear(model: Any, role: str) -> None:
    if getattr(model, "is_linear", False) is not True:
        raise ModelError(
            f"{role}: KalmanFilter needs a linear model (is_linear=True), got "
            f"{type(model).__name__} with is_linear={getattr(model, 'is_linear', None)!r}; "
            "use ExtendedKalmanFilter or UnscentedKalmanFilter for nonlinear models"
        )


def _angle_indices(motion: Any) -> tuple[int, ...]:
    return tuple(int(i) for i in getattr(motion, "angle_indices", ()) or ())


def _wrap_entries(x: Array, idx: tuple[int, ...]) -> Array:
    """Copy of ``x (..., n)`` with the entries ``idx`` wrapped to [-pi, pi)."""
    if not idx:
        return x
    out = np.array(x, dtype=np.float64, copy=True)
    out[..., list(idx)] = _wrap(out[..., list(idx)])
    return out


def _residual_fn(sensor: Any) -> Residual | None:
    r = getattr(sensor, "residual", None)
    return r if callable(r) else None


def _cho(S: Array, name: str) -> tuple[tuple[Array, bool], float]:
    """Guarded Cholesky factor of the innovation covariance and the jitter it needed
    (:func:`~roboloc.filters.robust.guarded_cholesky`); NumericalError if it still fails."""
    cho, jitter = guarded_cholesky(S)
    if cho is None:
        lo = float(np.linalg.eigvalsh(S)[0]) if np.all(np.isfinite(S)) else float("nan")
        raise NumericalError(
            f"{name}: innovation covariance S is not positive definite (smallest eigenvalue "
            f"{lo:.3g}); check R and the predicted covariance"
        )
    return cho, jitter


def _innovation_stats(
    y: Array, S: Array, name: str
) -> tuple[tuple[Array, bool], float, float, float]:
    """Cholesky of S (guarded), NIS y' S^-1 y, log N(y; 0, S) and the jitter used."""
    cho, jitter = _cho(S, name)
    nis = float(y @ sla.cho_solve(cho, y, check_finite=False))
    logdet = 2.0 * float(np.sum(np.log(np.diag(cho[0]))))
    loglik = -0.5 * (nis + logdet + y.shape[0] * _LOG_2PI)
    return cho, nis, loglik, jitter


def _check_posterior(mean: Array, cov: Array, name: str) -> None:
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))):
        raise NumericalError(f"{name}: the update produced a non-finite mean or covariance")


def _robust_noise(
    y: Array, Szz: Array, R: Array, jitter: float, robust: StudentT | None
) -> tuple[Array, float]:
    """The noise covariance an update uses, R / lambda + jitter I, and lambda."""
    lam = 1.0 if robust is None else robust.weight(y, Szz, R)
    Ru = R if lam == 1.0 else R / lam
    if jitter > 0.0:
        Ru = Ru + jitter * np.eye(R.shape[0])
    return Ru, lam


def _linearized_update(
    mean: Array,
    cov: Array,
    H: Array,
    R: Array,
    y: Array,
    gate: float | None,
    name: str = "update",
    robust: StudentT | None = None,
) -> tuple[Array, Array, UpdateInfo]:
    """Kalman update from the innovation ``y`` with a (linearised) ``H``, Joseph form.

    eq. 18 / 23 generalised: S = H P H^T + R, K = P H^T S^-1, m' = m + K y;
    eq. 24 in Joseph form: P' = (I - K H) P (I - K H)^T + K R K^T. NIS, gate and the recorded
    S use the nominal R; with ``robust`` the update itself uses R / lambda
    (:mod:`roboloc.filters.robust`).
    """
    PHt = cov @ H.T
    Szz = H @ PHt
    S = _sym(Szz + R)
    cho, nis, loglik, jit = _innovation_stats(y, S, name)
    if gate is not None and nis > gate:
        return mean, cov, UpdateInfo(y, S, nis, loglik, False, jitter=jit)
    return _joseph_step(mean, cov, H, PHt, Szz, R, y, (S, cho, nis, loglik, jit), name, robust)


def _joseph_step(
    mean: Array,
    cov: Array,
    H: Array,
    PHt: Array,
    Szz: Array,
    R: Array,
    y: Array,
    stats: tuple[Array, Any, float, float, float],
    name: str,
    robust: StudentT | None,
    zero_rows: tuple[int, int] | None = None,
) -> tuple[Array, Array, UpdateInfo]:
    """The accepted update of :func:`_linearized_update`: K = P H^T (Szz + R_u)^-1 (R_u =
    the robust noise), the rows ``zero_rows`` = [c0, c1) of K set to zero (the Schmidt
    consider states), m' = m + K y, P' in Joseph form (the exact error covariance for that
    gain). ``stats`` = (S, its Cholesky factor, NIS, log-likelihood, jitter)."""
    S, cho, nis, loglik, jit = stats
    Ru, lam = _robust_noise(y, _sym(Szz), R, jit, robust)
    if lam != 1.0 or jit > 0.0:
        cho, _ = _cho(_sym(Szz + Ru), name)
    K = sla.cho_solve(cho, PHt.T, check_finite=False).T  # (n, m)
    if zero_rows is not None:
        K[zero_rows[0] : zero_rows[1]] = 0.0
    new_mean = mean + K @ y
    IKH = np.eye(mean.shape[0]) - K @ H
    new_cov = _sym(IKH @ cov @ IKH.T + K @ Ru @ K.T)
    _check_posterior(new_mean, new_cov, name)
    return new_mean, new_cov, UpdateInfo(y, S, nis, loglik, True, lam, jit)


def _jump_merge(
    post: tuple[Array, Array, UpdateInfo],
    jumped: tuple[Array, Array, UpdateInfo],
    jump: Any,
    robust: StudentT | None,
) -> tuple[Array, Array]:
    """The moment-matched merge of an accepted update ``post`` (walk-only hypothesis) and
    ``jumped`` (the same measurement with the bias variance plus ``jump.variance``) of
    :class:`~roboloc.filters.robust.BiasJump`: weights from :func:`jump_weight`, mean
    ``w0 m0 + w1 m1``, covariance ``w0 P0 + w1 P1 + w0 w1 d d^T`` with ``d = m0 - m1``."""
    from roboloc.filters.robust import jump_weight

    m0, P0, i0 = post
    m1, P1, i1 = jumped
    dof = float(robust.dof) if robust is not None else math.inf
    w1 = jump_weight(jump.prob, (i0.nis, i0.loglik), (i1.nis, i1.loglik), len(i0.innovation), dof)
    if not w1 > 0.0:
        return m0, P0
    w0 = 1.0 - w1
    d = m0 - m1
    return m0 - w1 * d, _sym(w0 * P0 + w1 * P1 + (w0 * w1) * np.outer(d, d))


def _takes_modes(jump: Any, modes: Array | None, y: Array) -> bool:
    """Whether an update on a bias state takes the LOS / NLOS mode: a jump with
    ``nlos_scale`` > 0, the run's ``modes`` given and a scalar innovation."""
    return bool(
        jump is not None and modes is not None and jump.nlos_scale > 0.0 and y.shape[0] == 1
    )


def _mode_update(
    belief: Gaussian,
    Pxz: Array,
    Szz: Array,
    R: Array,
    y: Array,
    b: int,
    cb: float,
    jump: Any,
    modes: Array,
    gate: float | None,
    lstep: Callable[[Array, Array, Array], tuple[Array, Array, UpdateInfo]],
) -> tuple[Array, Array, UpdateInfo]:
    """The LOS / NLOS mode update of a scalar measurement on bias state ``b`` (bias
    coefficient ``cb``) of :class:`~roboloc.filters.robust.BiasJump` with ``nlos_scale`` > 0,
    as the compiled :func:`~roboloc.filters.backends._gaussian_update.mode_update`: the four
    (previous, new) mode pairs L-L, L-N, N-N, N-L, the L ones by ``lstep(P, Pxz, Szz)`` (the
    filter's own update, ungated), the N ones by the NLOS step in gain form; merged by moment
    matching. ``modes (n,)``, each bias state's link P(NLOS), is updated in place. Returns
    ``(mean, cov, info)``; a gated measurement returns the belief's moments."""
    from roboloc.filters.backends._gaussian_update import nlos_moments

    p, var, scale = float(jump.prob), float(jump.variance), float(jump.nlos_scale)
    mb = float(modes[b])
    mp = mb * (1.0 - p) + (1.0 - mb) * p
    r2, yy = float(R[0, 0]), float(y[0])
    szz0 = float(Szz[0, 0])
    szz1 = szz0 + var * cb * cb
    s0 = szz0 + r2
    eu1, vu1, ll_ln = nlos_moments(yy, szz1, r2, scale)
    eu0, vu0, ll_nn = nlos_moments(yy, szz0, r2, scale)

    def gll(v: float, s: float) -> float:
        return -0.5 * (v * v / s + math.log(s) + _LOG_2PI)

    lw = np.array(
        [
            math.log(max((1.0 - mb) * (1.0 - p), 1e-300)) + gll(yy, s0),
            math.log(max((1.0 - mb) * p, 1e-300)) + ll_ln,
            math.log(max(mb * (1.0 - p), 1e-300)) + ll_nn,
            math.log(max(mb * p, 1e-300)) + gll(yy, szz1 + r2),
        ]
    )
    w = np.exp(lw - lw.max())
    w = w / w.sum()
    w_nlos = float(w[1] + w[2])
    yg, sg = (yy - scale, s0 + scale * scale) if mp >= 0.5 else (yy, s0)
    nis = yg * yg / sg
    S = np.array([[sg]])
    beyond = gate is not None and nis > gate
    if beyond and not (jump.nlos_gate > 0.0 and w_nlos >= jump.nlos_gate):
        modes[b] = mp
        return belief.mean, belief.cov, UpdateInfo(y, S, nis, gll(yg, sg), False, jitter=0.0)
    P1 = np.array(belief.cov, dtype=np.float64, copy=True)
    P1[b, b] += var
    Pxz1 = np.array(Pxz, dtype=np.float64, copy=True)
    Pxz1[b, 0] += var * cb

    def nstep(P: Array, pxz: Array, eu: float, se: float) -> tuple[Array, Array]:
        K = pxz[:, 0] / se
        return belief.mean + K * (yy - eu), _sym(P - np.outer(K, pxz[:, 0]))

    m0, P0, i0 = lstep(belief.cov, Pxz, Szz)
    m3, P3, _ = lstep(P1, Pxz1, np.array([[szz1]]))
    m1, Pn1 = nstep(P1, Pxz1, eu1, szz1 + r2 + vu1)
    m2, Pn2 = nstep(belief.cov, Pxz, eu0, s0 + vu0)
    hyps = ((m0, P0), (m1, Pn1), (m2, Pn2), (m3, P3))
    mean = sum(float(wi) * mh for wi, (mh, _) in zip(w, hyps, strict=True))
    cov = np.zeros_like(P0)
    for wi, (mh, Ph) in zip(w, hyps, strict=True):
        d = mh - mean
        cov = cov + float(wi) * (Ph + np.outer(d, d))
    modes[b] = w_nlos
    new_mean = np.asarray(mean, dtype=np.float64)
    _check_posterior(new_mean, cov, "z")
    return new_mean, _sym(cov), UpdateInfo(y, S, nis, gll(yg, sg), True, i0.weight, i0.jitter)


def _gain_update(
    mean: Array,
    cov: Array,
    Pxz: Array,
    Szz: Array,
    R: Array,
    y: Array,
    gate: float | None,
    name: str = "update",
    robust: StudentT | None = None,
) -> tuple[Array, Array, UpdateInfo]:
    """Kalman update from the cross covariance ``Pxz (n, m)``, the predicted-measurement
    covariance ``Szz`` and the noise ``R`` (sigma-point form).

    S = Szz + R, K = Pxz S^-1, m' = m + K y, P' = P - K S K^T (with ``robust``, S and K from
    R / lambda; NIS, gate and the recorded S from the nominal R).
    """
    S = _sym(Szz + R)
    cho, nis, loglik, jit = _innovation_stats(y, S, name)
    if gate is not None and nis > gate:
        return mean, cov, UpdateInfo(y, S, nis, loglik, False, jitter=jit)
    Ru, lam = _robust_noise(y, _sym(Szz), R, jit, robust)
    Su = S
    if lam != 1.0 or jit > 0.0:
        Su = _sym(Szz + Ru)
        cho, _ = _cho(Su, name)
    K = sla.cho_solve(cho, Pxz.T, check_finite=False).T
    new_mean = mean + K @ y
    new_cov = _sym(cov - K @ Su @ K.T)
    _check_posterior(new_mean, new_cov, name)
    return new_mean, new_cov, UpdateInfo(y, S, nis, loglik, True, lam, jit)


def _predict_linear(
    mean: Array, cov: Array, F: Array, Q: Array, Bu: Array | None
) -> tuple[Array, Array, Array]:
    """m' = F m + B u (eq. 25), P' = F P F^T + Q (eq. 27); returns (m', P', P F^T)."""
    m = F @ mean
    if Bu is not None:
        m = m + Bu
    PFt = cov @ F.T
    P = _sym(F @ PFt + Q)
    return m, P, PFt


def _robust_table(value: Any) -> tuple[tuple[str, StudentT], ...]:
    """``robust=`` as a tuple of (sensor name or kind, StudentT) pairs, validated."""
    if value is None:
        return ()
    items = value.items() if isinstance(value, Mapping) else value
    out: list[tuple[str, StudentT]] = []
    for item in items:
        try:
            key, spec = item
        except (TypeError, ValueError):
            raise ConfigError(
                f"robust: expected a mapping sensor name (or kind) -> StudentT, got {value!r}"
            ) from None
        if not isinstance(spec, StudentT):
            raise ConfigError(
                f"robust[{key!r}]: expected a StudentT, got {type(spec).__name__} {spec!r}"
            )
        out.append((str(key), spec))
    return tuple(out)


@dataclass(frozen=True, kw_only=True)
class _GaussianFilter(BayesFilter):
    """``initialize`` / ``summary`` / ``step`` shared by the Gaussian (Kalman-type) filters.

    Parameters (keyword only, every Gaussian filter)
    ------------------------------------------------
    robust : mapping sensor name or kind -> StudentT, optional
        Student-t (variational Bayes) updates for these sensors
        (:mod:`roboloc.filters.robust`); a key is a full sensor name (``"uwb_range/A1"``) or
        the kind before the ``/`` (``"uwb_range"``). Others get the plain Gaussian update.
    divergence : DivergenceCheck or None
        The divergence checks :func:`~roboloc.filters.run.run_filter` applies after each
        epoch (None = none); default: the windowed NIS test, reported only.
    """

    robust: Any = ()
    divergence: DivergenceCheck | None = field(default_factory=DivergenceCheck)

    def __post_init__(self) -> None:
        object.__setattr__(self, "robust", _robust_table(self.robust))
        if self.divergence is not None and not isinstance(self.divergence, DivergenceCheck):
            raise ConfigError(
                f"divergence: expected a DivergenceCheck or None, got {self.divergence!r}"
            )

    def robust_for(self, name: str) -> StudentT | None:
        """The Student-t spec of sensor ``name`` (full name first, then its kind), or None."""
        table = dict(self.robust)
        spec = table.get(name)
        if spec is None:
            spec = table.get(name.split("/", 1)[0])
        return spec

    def initialize(self, prior: Any, rng: np.random.Generator | None = None) -> Gaussian:
        """Belief at t0 from a :class:`Gaussian` or a ``(mean (n,), cov (n, n))`` tuple."""
        return _as_gaussian(prior, "prior")

    def summary(self, belief: Gaussian) -> tuple[Array, Array]:
        """The belief's ``(mean (n,), cov (n, n))``."""
        return belief.mean, belief.cov

    def step(
        self,
        belief: Any,
        motion: Any,
        u: Array | None,
        dt: float,
        updates: Sequence[tuple[str, Any, Array]],
        rng: np.random.Generator,
        gates: Mapping[str, float] | None = None,
        *,
        modes: Array | None = None,
    ) -> tuple[Any, Array | None, Any, list[UpdateInfo]]:
        """:meth:`BayesFilter.step` with each sensor's robust spec (:meth:`robust_for`), then
        the motion model's angle states are wrapped to [-pi, pi) in the posterior mean (an
        update can push a heading across the cut). ``modes``: the links' P(NLOS) of the LOS /
        NLOS mode (EKF / UKF, :class:`~roboloc.filters.robust.BiasJump`), updated in place."""
        if dt > 0.0:
            predicted, cross = self.predict(belief, motion, u, dt, rng)
        else:
            predicted, cross = belief, None
        post = predicted
        infos: list[UpdateInfo] = []
        upd: Any = self.update  # KF / EKF / UKF / ESKF take robust=, EKF / UKF modes=
        for name, sensor, z in updates:
            gate = gates.get(name) if gates else None
            spec = self.robust_for(name) if self.robust else None
            if modes is not None:
                post, info = upd(post, sensor, z, rng, gate, robust=spec, modes=modes)
            elif spec is None:
                post, info = self.update(post, sensor, z, rng, gate)
            else:
                post, info = upd(post, sensor, z, rng, gate, robust=spec)
            infos.append(info)
        idx = tuple(getattr(motion, "angle_indices", ()))
        if idx and updates:
            post = Gaussian.trusted(_wrap_entries(post.mean, idx), post.cov)
        return predicted, cross, post, infos


# --------------------------------------------------------------------------------------------
# public pure functions
# --------------------------------------------------------------------------------------------


def kf_predict(g: Gaussian, F: ArrayLike, Q: ArrayLike, Bu: ArrayLike | None = None) -> Gaussian:
    """Kalman time update of a Gaussian belief.

    Generalises eq. 25 (x_p(t+1) = Phi x(t)) and eq. 27 (P(t+1) = Phi^2 C(t) + Q) to
    m' = F m + B u and P' = F P F^T + Q.

    Parameters
    ----------
    g : Gaussian
        Filtered belief at time k, mean (n,), cov (n, n) (or a ``(mean, cov)`` tuple).
    F : array_like, shape (n, n)
        State transition matrix over the step.
    Q : array_like, shape (n, n)
        Process-noise covariance added over the step (symmetric PSD).
    Bu : array_like, shape (n,), optional
        Control contribution B u (state units).

    Returns
    -------
    Gaussian
        Predicted belief at time k+1. ``g`` is not modified.

    Raises
    ------
    ShapeError, ModelError, DataError
        Wrong shapes, a non-symmetric / non-PSD ``Q``, non-finite values (the message names
        the argument).
    """
    g = _as_gaussian(g, "g")
    n = g.dim
    F_ = as_matrix(F, "F", (n, n))
    Q_ = as_covariance(Q, "Q", n)
    Bu_ = None if Bu is None else as_vector(Bu, "Bu", n)
    m, P, _ = _predict_linear(g.mean, g.cov, F_, Q_, Bu_)
    return Gaussian.trusted(m, P)


def kf_update(
    g: Gaussian,
    H: ArrayLike,
    R: ArrayLike,
    z: ArrayLike,
    *,
    residual: Residual | None = None,
    gate: float | None = None,
) -> tuple[Gaussian, UpdateInfo]:
    """Kalman measurement update of a Gaussian belief (Joseph form).

    Generalises eq. 18 (estimate = prediction + K (measurement - prediction)), eq. 23
    (K = P / (P + R)) and eq. 24 (C = (1 - K) P) to y = z - H m, S = H P H^T + R,
    K = P H^T S^-1, m' = m + K y and P' = (I - K H) P (I - K H)^T + K R K^T.

    Parameters
    ----------
    g : Gaussian
        Predicted belief, mean (n,), cov (n, n).
    H : array_like, shape (m, n)
        Measurement matrix.
    R : array_like, shape (m, m)
        Measurement-noise covariance (symmetric PSD; S must be positive definite).
    z : array_like, shape (m,)
        Measurement, finite.
    residual : callable (z, zhat) -> (m,), optional
        Innovation function (e.g. wrapping angles); default ``z - zhat``.
    gate : float, optional
        Chi-square threshold on the NIS; a measurement with NIS > gate is rejected and ``g``
        returned unchanged with ``accepted=False``.

    Returns
    -------
    posterior : Gaussian
    info : UpdateInfo
        Innovation (m,), S (m, m), NIS, log p(z | D_{k-1}) = log N(y; 0, S), accepted.

    Raises
    ------
    ShapeError, ModelError, DataError
        Wrong shapes, a bad ``R``, a non-finite ``z``.
    NumericalError
        S not positive definite.
    """
    g = _as_gaussian(g, "g")
    n = g.dim
    H_ = as_matrix(np.atleast_2d(np.asarray(H, dtype=np.float64)), "H", (None, n))
    m = H_.shape[0]
    R_ = as_covariance(R, "R", m)
    z_ = as_vector(z, "z", m)
    zhat = H_ @ g.mean
    y = _shaped(residual(z_, zhat), "residual(z, zhat)", (m,)) if residual else z_ - zhat
    mean, cov, info = _linearized_update(g.mean, g.cov, H_, R_, y, gate, "kf_update")
    return (g if not info.accepted else Gaussian.trusted(mean, cov)), info


# --------------------------------------------------------------------------------------------
# the filter
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class KalmanFilter(_GaussianFilter):
    """Linear Kalman filter (paper eq. 18-27) for linear-Gaussian models.

    Motion and sensor models must have ``is_linear = True``. The transition matrix and process
    noise are the motion model's ``F(x, u, dt)`` / ``Q(x, u, dt)`` (so they may vary with
    ``dt``); the control contribution is ``f(0, u, dt)`` (B u, or any affine offset). The
    sensor's ``residual`` is honoured. ``predict`` returns the cross covariance
    Cov(x_k, x_{k+1} | D_k) = P F^T for :func:`~roboloc.filters.smoother.rts_smooth`.

    Examples
    --------
    >>> res = run_filter(KalmanFilter(), model, Gaussian(m0, P0), stream)  # doctest: +SKIP
    """

    smoothable = True

    def predict(
        self,
        belief: Gaussian,
        motion: Any,
        u: Array | None,
        dt: float,
        rng: np.random.Generator | None = None,
    ) -> tuple[Gaussian, Array]:
        """Time update over ``dt`` s: (predicted Gaussian, cross covariance P F^T (n, n))."""
        _require_linear(motion, "motion")
        n = belief.dim
        F = _shaped(motion.F(belief.mean, u, dt), "motion.F(x, u, dt)", (n, n))
        Q = _shaped(motion.Q(belief.mean, u, dt), "motion.Q(x, u, dt)", (n, n))
        Bu = _shaped(motion.f(np.zeros(n), u, dt), "motion.f(0, u, dt)", (n,))
        m, P, cross = _predict_linear(belief.mean, belief.cov, F, Q, Bu)
        return Gaussian.trusted(m, P), cross

    def update(
        self,
        belief: Gaussian,
        sensor: Any,
        z: Array,
        rng: np.random.Generator | None = None,
        gate: float | None = None,
        *,
        robust: StudentT | None = None,
    ) -> tuple[Gaussian, UpdateInfo]:
        """Measurement update with ``z (m,)``; gated out (belief unchanged) if NIS > gate;
        a Student-t (VB) update with ``robust`` (:mod:`roboloc.filters.robust`)."""
        _require_linear(sensor, "sensor")
        n = belief.dim
        m = int(sensor.dim)
        z_ = as_vector(z, "z", m)
        H = _shaped(sensor.H(belief.mean), "sensor.H(x)", (m, n))
        R = _shaped(sensor.R(belief.mean), "sensor.R(x)", (m, m))
        # h(x) = H x + c for a linear (affine) sensor: the offset c (a known bias) is kept
        zhat = _shaped(np.atleast_1d(sensor.h(belief.mean)), "sensor.h(x)", (m,))
        res = _residual_fn(sensor)
        y = _shaped(res(z_, zhat), "sensor.residual(z, zhat)", (m,)) if res else z_ - zhat
        mean, cov, info = _linearized_update(belief.mean, belief.cov, H, R, y, gate, "z", robust)
        return (belief if not info.accepted else Gaussian.trusted(mean, cov)), info
