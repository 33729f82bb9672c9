"""Robust Gaussian updates, divergence checks and covariance guards for KF / EKF / UKF.

Three pieces, each used by the reference filters and, with the same arithmetic, by the
compiled Gaussian backend (:mod:`roboloc.filters.backends._gaussian_kernels`):

Student-t measurement noise by variational Bayes (:class:`StudentT`)
    The measurement noise of one update is v ~ St(0, R, nu), written as the scale mixture
    v | lambda ~ N(0, R / lambda), lambda ~ Gamma(nu / 2, nu / 2). The mean-field variational
    Bayes update of Agamennoni, Nieto & Nebot (IEEE Trans. Signal Processing 60(10), 2012,
    the measurement step of their Algorithm 1; the Student-t filter of Roth, Ozkan &
    Gustafsson, ICASSP 2013, uses the same noise model) alternates

    * q(x) = N(m', P'): the Kalman update with R / E[lambda];
    * q(lambda) = Gamma((nu + m) / 2, (nu + tr(R^-1 D)) / 2), D = E_q(x)[(z - h(x))(z - h(x))^T],
      so E[lambda] = (nu + m) / (nu + tr(R^-1 D)).

    On the linear(ised) model with Szz = H P H^T (EKF) or the sigma-point covariance of the
    predicted measurement (UKF), Re = R / lambda and S = Szz + Re, the expectation is closed
    form in the innovation y alone: z - H m' = Re S^-1 y and H P' H^T = Szz - Szz S^-1 Szz, so

        D = Re S^-1 y y^T S^-1 Re + Szz - Szz S^-1 Szz .

    The fixed point for lambda is found on these m x m quantities (``iterations`` sweeps from
    lambda = 1), then one Kalman update is made with R / lambda. Each measurement (one scalar
    range, one anchor) has its own lambda, so one NLOS anchor is down-weighted while the
    others are not. nu -> inf gives lambda = 1, the plain filter.

Divergence checks (:class:`DivergenceCheck`)
    After each epoch: a windowed NIS test (the sum of the NIS of the last ``window`` updates
    against the ``nis_prob`` quantile of chi-square with their summed dimension; Bar-Shalom,
    Li & Kirubarajan 2001, sec. 5.4), a limit on the standard deviation of selected states
    (``max_sd``, m, sqrt of the summed variances) and non-finite moments. A hit is a
    ``divergence`` :class:`~roboloc.core.result.RunEvent`; with a ``reinit`` callable the
    filter restarts from the belief it returns (``recovery`` event).

Bias re-acquisition (:class:`BiasReacquire`)
    A measurement whose additive bias is a state (a UWB range's anchor bias, a TDOA pair's
    bias, :mod:`roboloc.models.augment`) that the chi-square gate rejects ``after`` times in a
    row is taken as a sign that its bias has jumped (an NLOS step the random walk cannot
    follow): at the end of that epoch ``variance`` is added to the diagonal entry of that bias
    state (P stays symmetric positive semi-definite), the count restarts, and the next
    measurement can pass the gate and re-estimate the bias. A jump detection followed by a
    covariance increase of the state that jumped: the maneuver detection with a switched
    process-noise level of Bar-Shalom, Li & Kirubarajan (2001, ch. 11), here per bias state
    and with a count of gate rejections as the detector (Willsky & Jones, IEEE TAC 21(1),
    1976, detect jumps in a linear system and then correct the state and its covariance).

Covariance guards
    :func:`guarded_cholesky` factors an innovation covariance, adding jitter (1e-12 of its mean
    diagonal, times 10 up to 1e-6) when it is not positive definite; the jitter is added to R
    (extra measurement noise), and a ``numerical`` event reports it. :func:`repair_covariance`
    clips the negative eigenvalues of an indefinite state covariance to a floor (``numerical``
    event). A failure that survives the guard raises :class:`~roboloc.errors.NumericalError`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg as sla
from numpy.typing import NDArray

from roboloc.core import chisq
from roboloc.core.belief import Gaussian
from roboloc.core.result import EVENT_KINDS, RunEvent
from roboloc.errors import ConfigError, ObservabilityError

__all__ = [
    "JITTER_STEPS",
    "REACQUIRE_EVENT",
    "ROBUST_KINDS",
    "BiasJump",
    "BiasReacquire",
    "DivergenceCheck",
    "Reinit",
    "StudentT",
    "divergence_hits",
    "guarded_cholesky",
    "jump_weight",
    "merge_events",
    "multilateration_reinit",
    "nlos_table",
    "numerical_events",
    "reacquire_events",
    "repair_covariance",
    "student_t_weight",
]

Array = NDArray[np.float64]

ROBUST_KINDS = ("none", "student_t")
"""Values of the configuration key ``robust`` of a measurement kind."""

JITTER_STEPS = 7
"""Jitter tries of :func:`guarded_cholesky`: 1e-12 .. 1e-6 of the mean diagonal."""

_REPAIR_REL = 1e-9
"""An eigenvalue below -_REPAIR_REL * max |eigenvalue| makes a covariance indefinite."""
_FLOOR_REL = 1e-12
"""Repaired eigenvalues are raised to _FLOOR_REL * the largest eigenvalue."""

Reinit = Callable[[float, Sequence[tuple[str, Array]]], Gaussian | None]
"""``reinit(t, recent) -> Gaussian | None``: a new belief at time ``t`` (s) from the recent
measurements ``[(sensor name, z (m,)), ...]`` (oldest first), or None when they do not fix
the state."""


@dataclass(frozen=True)
class StudentT:
    """Student-t measurement noise, updated by variational Bayes (module docstring).

    Parameters
    ----------
    dof : float
        Degrees of freedom nu > 0; ``inf`` is the Gaussian (plain) update. Small nu (2-5)
        means heavy tails: an innovation of k standard deviations gets the weight
        lambda ~ (nu + 1) / (nu + k^2).
    iterations : int
        Fixed-point sweeps for lambda (>= 1).
    """

    dof: float = 4.0
    iterations: int = 10

    def __post_init__(self) -> None:
        if not float(self.dof) > 0.0 or math.isnan(float(self.dof)):
            raise ConfigError(f"robust_dof: expected a value > 0 (or inf), got {self.dof!r}")
        if int(self.iterations) < 1 or int(self.iterations) != self.iterations:
            raise ConfigError(
                f"robust_iterations: expected an integer >= 1, got {self.iterations!r}"
            )

    def weight(self, y: Array, Szz: Array, R: Array) -> float:
        """E[lambda] at the VB fixed point (see :func:`student_t_weight`)."""
        return student_t_weight(y, Szz, R, float(self.dof), int(self.iterations))


def student_t_weight(y: Array, Szz: Array, R: Array, dof: float, iterations: int) -> float:
    """The variational-Bayes noise precision scale lambda of one Student-t update.

    Parameters
    ----------
    y : ndarray (m,)
        Innovation z - zhat.
    Szz : ndarray (m, m)
        Covariance of the predicted measurement without noise (H P H^T, or the UKF's
        sigma-point covariance).
    R : ndarray (m, m)
        Nominal noise scale matrix of the Student-t (positive definite).
    dof : float
        nu; ``inf`` returns 1.0.
    iterations : int
        Fixed-point sweeps from lambda = 1.

    Returns
    -------
    float
        lambda in (0, (nu + m) / nu]; the update then uses R / lambda.
    """
    if not math.isfinite(dof):
        return 1.0
    m = y.shape[0]
    if m == 1:  # a scalar measurement (range, TDOA, barometer): the same sweeps in floats
        return _student_t_weight_scalar(
            float(y[0]), float(Szz[0, 0]), float(R[0, 0]), dof, iterations
        )
    Rinv = np.linalg.inv(R)
    lam = 1.0
    for _ in range(iterations):
        Re = R / lam
        S = Szz + Re
        a = np.linalg.solve(S, y)
        r = Re @ a
        D = np.outer(r, r) + Szz - Szz @ np.linalg.solve(S, Szz)
        lam = (dof + m) / (dof + float(np.sum(Rinv * D.T)))
    return lam


def _student_t_weight_scalar(y: float, szz: float, r: float, dof: float, iterations: int) -> float:
    """:func:`student_t_weight` for m = 1: S = szz + r / lam, D = (r / lam)^2 y^2 / S^2 + szz
    - szz^2 / S, lam = (nu + 1) / (nu + D / r)."""
    lam = 1.0
    rinv = 1.0 / r
    for _ in range(iterations):
        re = r / lam
        s = szz + re
        rr = re * (y / s)
        d = rr * rr + szz - szz * (szz / s)
        lam = (dof + 1.0) / (dof + rinv * d)
    return lam


@dataclass(frozen=True)
class DivergenceCheck:
    """When a Gaussian filter has lost its target (module docstring).

    Parameters
    ----------
    window : int
        Number of most recent updates whose NIS are summed (0 = no NIS test). The test runs
        once ``window`` updates have been seen since the start or the last divergence.
    nis_prob : float
        The chi-square quantile the NIS sum is compared with, in (0, 1).
    max_sd : float
        Limit (state units, m for positions) on sqrt(sum of the variances of ``sd_indices``)
        (``inf`` = none). Reported once until it falls below the limit again.
    sd_indices : tuple of int
        State entries of the limit (empty = every entry).
    reinit : callable, optional
        :data:`Reinit`; on a divergence the filter restarts from its belief (a ``recovery``
        event), else the run goes on and the divergence is only reported.
    reinit_window : float
        The measurements of the last ``reinit_window`` s (and of the epoch) are passed to
        ``reinit``.
    reinit_nis : float
        A NIS-test hit re-initialises only when the window's mean NIS per degree of freedom
        exceeds this (innovations of ~sqrt(reinit_nis) standard deviations: the filter is
        lost, not merely inconsistent, e.g. through an NLOS bias); below it the hit is
        reported only. The sd limit, the bias limits and non-finite moments always
        re-initialise.
    bias_indices : tuple of int
        Sensor-bias states whose estimate must stay within physical limits (empty = no
        bias test).
    bias_low, bias_high : tuple of float
        The limits of each of ``bias_indices`` (state units, m for range biases). An epoch
        whose mean leaves them fires (once, until the mean is back inside): a range bias
        the filter has pushed far below zero or far above any NLOS excess is the position
        error absorbed into the biases, which no NIS test sees (the biased measurements fit).
    """

    window: int = 40
    nis_prob: float = 1.0 - 1e-6
    max_sd: float = math.inf
    sd_indices: tuple[int, ...] = ()
    reinit: Reinit | None = field(default=None, compare=False, repr=False)
    reinit_window: float = 1.0
    reinit_nis: float = 100.0
    bias_indices: tuple[int, ...] = ()
    bias_low: tuple[float, ...] = ()
    bias_high: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if int(self.window) < 0 or int(self.window) != self.window:
            raise ConfigError(f"divergence.window: expected an integer >= 0, got {self.window!r}")
        if not 0.0 < float(self.nis_prob) < 1.0:
            raise ConfigError(
                f"divergence.nis_prob: expected a probability in (0, 1), got {self.nis_prob!r}"
            )
        if not float(self.max_sd) > 0.0:
            raise ConfigError(f"divergence.max_sd: expected a value > 0, got {self.max_sd!r}")
        if not float(self.reinit_window) >= 0.0:
            raise ConfigError(
                f"divergence.reinit_window: expected a value >= 0, got {self.reinit_window!r}"
            )
        if not float(self.reinit_nis) > 0.0:
            raise ConfigError(
                f"divergence.reinit_nis: expected a value > 0, got {self.reinit_nis!r}"
            )
        object.__setattr__(self, "sd_indices", tuple(int(i) for i in self.sd_indices))
        bi = tuple(int(i) for i in self.bias_indices)
        lo = tuple(float(v) for v in self.bias_low)
        hi = tuple(float(v) for v in self.bias_high)
        if not len(bi) == len(lo) == len(hi):
            raise ConfigError(
                f"divergence: bias_indices, bias_low and bias_high need one entry each per "
                f"bias state, got {len(bi)}, {len(lo)} and {len(hi)}"
            )
        if any(not a < b for a, b in zip(lo, hi, strict=True)):
            raise ConfigError(
                f"divergence: expected bias_low < bias_high per bias state, got {lo} and {hi}"
            )
        object.__setattr__(self, "bias_indices", bi)
        object.__setattr__(self, "bias_low", lo)
        object.__setattr__(self, "bias_high", hi)

    def thresholds(self, max_dim: int) -> Array:
        """Chi-square ``nis_prob`` quantiles for summed dimensions 0 .. window * max_dim."""
        d = np.arange(int(self.window) * max(int(max_dim), 1) + 1, dtype=np.float64)
        out = np.full(d.shape, np.inf)
        out[1:] = chisq.ppf(float(self.nis_prob), d[1:])
        return out

    def indices(self, n: int) -> Array:
        """The state entries of the sd limit as an int array (all when ``sd_indices`` is ())."""
        idx = self.sd_indices or tuple(range(n))
        bad = [i for i in idx if not 0 <= i < n]
        if bad:
            raise ConfigError(f"divergence.sd_indices: {bad} outside the state of dimension {n}")
        return np.asarray(idx, dtype=np.int64)


# --------------------------------------------------------------------------------------------
# bias re-acquisition
# --------------------------------------------------------------------------------------------

REACQUIRE_EVENT = "reacquisition"
"""The :class:`~roboloc.core.result.RunEvent` kind of a bias re-acquisition."""
assert REACQUIRE_EVENT in EVENT_KINDS


@dataclass(frozen=True)
class BiasReacquire:
    """Re-acquisition of a measurement's bias state after consecutive gate rejections.

    Parameters
    ----------
    after : int
        k >= 1: the k-th consecutive gate rejection of the measurements on one bias state
        (an accepted update of one of them restarts the count) triggers a re-acquisition.
    variance : float
        Added to that bias state's variance at the end of the epoch (m^2, > 0; the pipeline
        gives the bias prior ``bias.range_sigma0 ** 2``).

    Notes
    -----
    The count is per bias state (x index), kept by the run (:func:`~roboloc.filters.run_filter`
    and the compiled Gaussian backend alike) and restarted after each re-acquisition and at a
    re-initialisation. Only sensors whose additive bias is a state
    (:func:`~roboloc.models.augment.bias_index_of`) take part. Each re-acquisition is a
    :data:`REACQUIRE_EVENT` event of the run.
    """

    after: int
    variance: float

    def __post_init__(self) -> None:
        a = self.after
        if isinstance(a, bool) or not isinstance(a, (int, np.integer)) or int(a) < 1:
            raise ConfigError(f"bias.reacquire_after: expected an integer >= 1, got {a!r}")
        v = self.variance
        if isinstance(v, bool) or not math.isfinite(float(v)) or not float(v) > 0.0:
            raise ConfigError(f"bias.reacquire variance: expected a value > 0 (m^2), got {v!r}")
        object.__setattr__(self, "after", int(a))
        object.__setattr__(self, "variance", float(v))


@dataclass(frozen=True)
class BiasJump:
    """A jump hypothesis at every measurement of a bias state (the bias-jump mixture update).

    Parameters
    ----------
    prob : float
        Prior probability, in (0, 1), that the bias jumped since its previous measurement
        (the pipeline gives 1 - exp(-dt / ``bias.jump_time``), dt the log's median interval
        between measurements of one biased sensor).
    variance : float
        Variance of a jump (m^2, > 0; the pipeline gives ``bias.range_sigma0 ** 2``).

    Notes
    -----
    The bias of a UWB link is a random walk (the motion model's bias states) plus rare jumps:
    an anchor that goes into or out of NLOS changes its bias by the NLOS excess within a
    fraction of a second. An EKF / UKF with a ``jump`` updates each accepted measurement on a
    bias state under both hypotheses, "walked only" (the predicted covariance) and "also
    jumped" (its bias variance plus ``variance``), weighs them by their predictive likelihoods
    (Student t under the robust update, else Gaussian) and the prior ``prob``, and merges them
    into one Gaussian by moment matching: the GPB1 estimator of a two-mode jump-Markov model
    (Bar-Shalom, Li and Kirubarajan 2001, sec. 11.6; the bias-jump detection of Willsky and
    Jones 1976 in its Bayesian, soft form). A gated measurement stays rejected (the gate is
    the walk-only hypothesis's); a jump the gate rejects is taken by :class:`BiasReacquire`.

    nlos_scale : float
        0 (default): the two hypotheses above. > 0 (m): each link also carries a LOS / NLOS
        mode, and the NLOS mode's measurement has a one-sided excess, z = h(x) + b + u + v
        with u ~ Exp(mean ``nlos_scale``). A link's P(NLOS) is carried from one of its
        scalar measurements to the next through a Markov chain that switches with ``prob``;
        each measurement is updated under the four (previous, new) mode pairs, the bias
        taking ``variance`` at a switch, the NLOS ones by variational Bayes over (x, u) (the
        skew-noise filter of Nurminen, Ardeshiri, Piche and Gustafsson, IEEE SPL 22(11),
        2015), weighed by their predictive densities (Gaussian, exponentially modified
        Gaussian) and merged by moment matching (GPB1). The gate is that of the likelier
        predicted mode (docs/robust.md "LOS / NLOS mode per link").
    nlos_gate : float
        With the mode: a measurement whose posterior P(NLOS) is at least this is taken even
        beyond the gate (its excess goes into u); 0 = the gate alone decides.
    nlos_prior : float
        With the mode: every link's P(NLOS) before its first measurement.
    """

    prob: float
    variance: float
    nlos_scale: float = 0.0
    nlos_gate: float = 0.99
    nlos_prior: float = 0.1

    def __post_init__(self) -> None:
        for name, top in (("nlos_gate", "1]"), ("nlos_prior", "1)")):
            v = getattr(self, name)
            ok = not isinstance(v, bool) and math.isfinite(float(v)) and float(v) >= 0.0
            if not ok or float(v) > 1.0 or (top == "1)" and float(v) == 1.0):
                raise ConfigError(f"bias jump {name}: expected a value in [0, {top}, got {v!r}")
            object.__setattr__(self, name, float(v))
        sc = self.nlos_scale
        if isinstance(sc, bool) or not math.isfinite(float(sc)) or float(sc) < 0.0:
            raise ConfigError(f"bias jump nlos_scale: expected a value >= 0 (m), got {sc!r}")
        object.__setattr__(self, "nlos_scale", float(sc))
        p = self.prob
        if isinstance(p, bool) or not math.isfinite(float(p)) or not 0.0 < float(p) < 1.0:
            raise ConfigError(f"bias jump probability: expected a value in (0, 1), got {p!r}")
        v = self.variance
        if isinstance(v, bool) or not math.isfinite(float(v)) or not float(v) > 0.0:
            raise ConfigError(f"bias jump variance: expected a value > 0 (m^2), got {v!r}")
        object.__setattr__(self, "prob", float(p))
        object.__setattr__(self, "variance", float(v))


def nlos_table(jump: BiasJump | None) -> Any:
    """The compiled kernels' LOS / NLOS mode table of a run's bias jumps: float64
    ``(nlos_scale, nlos_gate, nlos_prior)``, scale 0 = off."""
    if jump is None or jump.nlos_scale <= 0.0:
        return np.zeros(3)
    return np.array([jump.nlos_scale, jump.nlos_gate, jump.nlos_prior])


def _predictive_loglik(nis: float, ll: float, m: int, dof: float) -> float:
    """log t(y; 0, S, dof) from NIS and ll = log N(y; 0, S) (ll itself for an infinite dof):
    the compiled kernels' own function, called from Python."""
    from roboloc.filters.backends._gaussian_update import predictive_loglik

    return float(predictive_loglik(float(nis), float(ll), int(m), float(dof)))


def jump_weight(
    prob: float, stats0: tuple[float, float], stats1: tuple[float, float], m: int, dof: float
) -> float:
    """The posterior probability of the jump hypothesis of :class:`BiasJump` from the prior
    ``prob`` and each hypothesis's ``(nis, loglik)`` of an ``m``-dimensional innovation
    (``dof``: the Student-t degrees of freedom of the robust update, ``inf`` without)."""
    l0 = math.log1p(-prob) + _predictive_loglik(stats0[0], stats0[1], m, dof)
    l1 = math.log(prob) + _predictive_loglik(stats1[0], stats1[1], m, dof)
    if not (math.isfinite(l0) and math.isfinite(l1)):
        return 0.0
    return 1.0 / (1.0 + math.exp(l0 - l1)) if l0 - l1 < 700.0 else 0.0


def reacquire_events(
    sched: Any, flags: NDArray[np.bool_], bias: NDArray[np.int64], spec: BiasReacquire
) -> tuple[RunEvent, ...]:
    """The :data:`REACQUIRE_EVENT` events of a run: one per update flagged in ``flags (U,)``
    (schedule order; the update whose rejection triggered it), ``bias (S,)`` the bias state
    of each sensor of the schedule."""
    out: list[RunEvent] = []
    for j in np.flatnonzero(flags).tolist():
        k = int(np.searchsorted(sched.upd_ptr, j, side="right") - 1)
        s = int(sched.upd_sensor[j])
        out.append(
            RunEvent(
                REACQUIRE_EVENT,
                float(sched.t[k]),
                k,
                f"bias state {int(bias[s])} of {sched.sensor_names[s]!r} re-acquired after "
                f"{spec.after} consecutive gated updates: {spec.variance:.3g} added to its "
                "variance",
            )
        )
    return tuple(out)


def merge_events(first: tuple[RunEvent, ...], second: tuple[RunEvent, ...]) -> tuple[RunEvent, ...]:
    """``first`` and ``second`` (each in row order) as one tuple in row order, ``first``'s
    events of a row before ``second``'s."""
    if not second:
        return first
    tagged = [(e.row, 0, i, e) for i, e in enumerate(first)]
    tagged += [(e.row, 1, i, e) for i, e in enumerate(second)]
    tagged.sort(key=lambda x: (x[0], x[1], x[2]))
    return tuple(e for *_, e in tagged)


# --------------------------------------------------------------------------------------------
# covariance guards
# --------------------------------------------------------------------------------------------


def guarded_cholesky(S: Array) -> tuple[tuple[Array, bool] | None, float]:
    """Lower Cholesky factor of a symmetric ``S (m, m)``, with jitter when needed.

    Tries S, then S + d I with d = 1e-12 * mean(diag S) * 10^i, i = 0 .. 6 (only when the
    mean diagonal is positive: S = 0 is singular, not a round-off problem).

    Returns
    -------
    cho : (L, True) as scipy's ``cho_factor``, or None when every try failed (or S is not
        finite)
    jitter : float, the d added (0.0 when S itself is positive definite)
    """
    if not np.all(np.isfinite(S)):
        return None, 0.0
    try:
        return sla.cho_factor(S, lower=True, check_finite=False), 0.0
    except (np.linalg.LinAlgError, sla.LinAlgError):
        pass
    m = S.shape[0]
    base = float(np.trace(S)) / m
    if not base > 0.0:  # a zero (or negative) S is singular, not a round-off problem
        return None, 0.0
    eye = np.eye(m)
    for i in range(JITTER_STEPS):
        d = base * 1e-12 * 10.0**i
        try:
            return sla.cho_factor(S + d * eye, lower=True, check_finite=False), d
        except (np.linalg.LinAlgError, sla.LinAlgError):
            continue
    return None, 0.0


def repair_covariance(P: Array) -> tuple[Array, bool]:
    """``P`` made positive definite when it has become indefinite.

    A finite symmetric ``P`` whose Cholesky factorisation fails and whose smallest eigenvalue
    is below -1e-9 times the largest magnitude gets its eigenvalues raised to 1e-12 times the
    largest (eigen-decomposition of the symmetric part); a merely singular PSD ``P`` (exactly
    known states) is returned unchanged.

    Returns
    -------
    P : ndarray (n, n)
    repaired : bool
    """
    try:
        np.linalg.cholesky(P)
        return P, False
    except np.linalg.LinAlgError:
        pass
    if not np.all(np.isfinite(P)):
        return P, False
    w, V = np.linalg.eigh(0.5 * (P + P.T))
    top = float(np.max(np.abs(w)))
    if not float(w[0]) < -_REPAIR_REL * top:
        return P, False
    floor = _FLOOR_REL * max(float(w[-1]), 0.0)
    floor = floor if floor > 0.0 else 1e-300
    out = (V * np.maximum(w, floor)) @ V.T
    return np.asarray(0.5 * (out + out.T)), True


# --------------------------------------------------------------------------------------------
# re-initialisation from range multilateration
# --------------------------------------------------------------------------------------------


def _range_geometry(sensor: Any) -> tuple[Array, float, float, float, int] | None:
    """(anchor, sigma, bias, tag height, dims) of a range sensor (or a biased wrapper)."""
    base = getattr(sensor, "base", sensor)
    a = getattr(base, "anchor", None)
    if a is None or not hasattr(base, "noise") or type(base).__name__ != "UwbRange":
        return None
    nz = base.noise
    return (
        np.asarray(a, dtype=np.float64),
        math.sqrt(float(nz.var)),
        float(nz.mean),
        float(getattr(base, "tag_height", 0.0)),
        int(getattr(base, "dims", 2)),
    )


def multilateration_reinit(
    sensors: Mapping[str, Any], template: Gaussian, *, inflate: float = 4.0
) -> Reinit:
    """A :data:`Reinit` that multilaterates the recent range measurements.

    The position (state entries ``0 .. dims-1``) comes from
    :func:`~roboloc.filters.lsq.multilaterate` on the ranges among ``recent`` (sensors that
    are :class:`~roboloc.models.sensors.UwbRange` models, or wrap one as ``base``), with its
    covariance times ``inflate`` and the fit's reduced chi-square (at least 1), plus one
    range variance per axis; every other state entry takes ``template``'s mean and
    covariance (the run's prior: velocities, biases). None when fewer than dims + 1 distinct
    anchors were seen or the geometry does not fix the position.
    """
    from roboloc.filters.lsq import multilaterate

    geo = {name: g for name, s in sensors.items() if (g := _range_geometry(s)) is not None}

    def reinit(t: float, recent: Sequence[tuple[str, Array]]) -> Gaussian | None:
        rows = [(geo[name], float(z[0])) for name, z in recent if name in geo]
        if not rows:
            return None
        d = rows[0][0][4]
        if len({tuple(g[0]) for g, _ in rows}) < d + 1:
            return None
        try:
            g = multilaterate(
                np.stack([g[0] for g, _ in rows]),
                np.asarray([r for _, r in rows]),
                np.asarray([g[1] for g, _ in rows]),
                dims=d,
                tag_height=rows[0][0][3],
                bias=np.asarray([g[2] for g, _ in rows]),
            )
        except (ObservabilityError, np.linalg.LinAlgError):
            return None
        if not (np.all(np.isfinite(g.mean)) and np.all(np.isfinite(g.cov))):
            return None
        # the Gauss-Newton covariance assumes the nominal sigma: scale it by the reduced
        # chi-square of the fit (NLOS ranges, a moving robot within the window) and keep at
        # least one range's variance per axis
        A = np.stack([gg[0] for gg, _ in rows])
        r = np.asarray([zz for _, zz in rows])
        sig = np.asarray([gg[1] for gg, _ in rows])
        b = np.asarray([gg[2] for gg, _ in rows])
        p = np.zeros(A.shape[1])
        p[:d] = g.mean
        if A.shape[1] > d:
            p[d:] = rows[0][0][3]
        res = (np.linalg.norm(A - p, axis=1) + b - r) / sig
        dof = max(len(rows) - d, 1)
        scale = max(1.0, float(res @ res) / dof)
        pos_cov = inflate * scale * g.cov + float(np.min(sig)) ** 2 * np.eye(d)
        mean = template.mean.copy()
        cov = template.cov.copy()
        cov[:d, :] = 0.0
        cov[:, :d] = 0.0
        mean[:d] = g.mean
        cov[:d, :d] = pos_cov
        return Gaussian(mean, cov)

    return reinit


# --------------------------------------------------------------------------------------------
# events
# --------------------------------------------------------------------------------------------


def numerical_events(
    sched: Any, jitter: Array, repaired: NDArray[np.bool_]
) -> tuple[RunEvent, ...]:
    """``numerical`` events of a run: one per update whose S needed jitter (``jitter (U,)``
    in schedule order) and one per epoch whose covariance was repaired (``repaired (T,)``),
    in time order (an epoch's updates before its repair)."""
    out: list[tuple[int, int, RunEvent]] = []
    for j in np.flatnonzero(jitter > 0.0).tolist():
        k = int(np.searchsorted(sched.upd_ptr, j, side="right") - 1)
        name = sched.sensor_names[int(sched.upd_sensor[j])]
        out.append(
            (
                k,
                0,
                RunEvent(
                    "numerical",
                    float(sched.t[k]),
                    k,
                    f"innovation covariance of {name!r} not positive definite: "
                    f"{float(jitter[j]):.3g} added to its diagonal (to R)",
                ),
            )
        )
    for k in np.flatnonzero(repaired).tolist():
        out.append(
            (
                int(k),
                1,
                RunEvent(
                    "numerical",
                    float(sched.t[k]),
                    int(k),
                    "state covariance indefinite: eigenvalues raised to "
                    f"{_FLOOR_REL:g} of the largest",
                ),
            )
        )
    out.sort(key=lambda e: (e[0], e[1]))
    return tuple(e for _, _, e in out)


def divergence_hits(
    res: Any, sched: Any, check: DivergenceCheck, thresholds: Array
) -> list[tuple[int, str, bool]]:
    """Epochs (result rows) where ``check`` fires on a run's result, with the reason and
    whether the hit is hard (a re-initialisation is due, see ``reinit_nis``).

    The NIS of every update (gated ones included; NaN counts as 0 with 0 dof) in schedule
    order; after a hit of the NIS test the window restarts. A hit below ``reinit_nis`` (soft,
    an ``inconsistency``) counts only when the window's accepted updates alone also exceed the
    quantile for their own degrees of freedom: a window whose excess is all in measurements
    the gate rejected is outliers rejected (reported as gated counts), not a filter whose
    covariance is too small for its innovations. On the shipped 3-D examples every soft hit
    was of that kind (two_floor seed 7: 74 windows, 0 with the accepted updates). A hard hit
    counts all of them: a lost track gates everything. The sd limit fires where it is first
    exceeded (again only after it fell below); a row with a non-finite mean or covariance
    always fires.
    """
    T = int(sched.n_epochs)
    hits: list[tuple[int, int, str, bool]] = []
    W = int(check.window)
    us = sched.upd_sensor
    if W > 0 and us.shape[0] >= W:
        # running sums built in place, degrees of freedom in small integers: the check runs
        # after the result exists, so its temporaries add to the run's peak memory
        U = us.shape[0]
        cs = np.zeros(U + 1)
        nis = cs[1:]
        acc = np.zeros(U, dtype=np.bool_)
        for name, tr in res.traces.items():
            at = us == sched.sensor_names.index(name)
            nis[at] = tr.nis
            acc[at] = tr.accepted
        bad = ~np.isfinite(nis)
        nis[bad] = 0.0
        acc &= ~bad
        cs_a = np.zeros(U + 1)  # the accepted updates' running sums
        np.cumsum(np.where(acc, nis, 0.0), out=cs_a[1:])
        np.cumsum(nis, out=nis)
        cd = np.zeros(U + 1, dtype=np.int32)
        dim = cd[1:]
        np.take(sched.sensor_dims.astype(np.int32), us, out=dim)
        dim[bad] = 0
        del bad
        cd_a = np.zeros(U + 1, dtype=np.int32)
        np.cumsum(np.where(acc, dim, 0), out=cd_a[1:])
        del acc
        np.cumsum(dim, out=dim)
        e = sched.upd_ptr[1:].astype(np.int64)
        ok = e >= W
        eW = np.where(ok, e - W, 0)
        nsum = cs[e] - cs[eW]
        dsum = np.clip(cd[e] - cd[eW], 0, thresholds.shape[0] - 1)
        thr = thresholds[dsum]
        hard = nsum > float(check.reinit_nis) * np.maximum(dsum, 1)
        da = np.clip(cd_a[e] - cd_a[eW], 0, thresholds.shape[0] - 1)
        soft = (da > 0) & (cs_a[e] - cs_a[eW] > thresholds[da])
        cand = np.flatnonzero(ok & (nsum > thr) & (hard | soft))
        start = 0
        for k in cand.tolist():
            if e[k] - start < W:
                continue
            hits.append(
                (
                    k,
                    0,
                    f"NIS of the last {W} updates sums to {nsum[k]:.4g}, above the "
                    f"chi-square {check.nis_prob:g} quantile {thr[k]:.4g} ({int(dsum[k])} dof)",
                    bool(hard[k]),
                )
            )
            start = int(e[k])
    n = res.mean.shape[1]
    finite = np.all(np.isfinite(res.mean), axis=1)
    cov = res.cov.reshape(T, -1)
    for a in range(0, T, 8192):  # blocks: no (T, n * n) boolean temporary
        finite[a : a + 8192] &= np.all(np.isfinite(cov[a : a + 8192]), axis=1)
    for k in np.flatnonzero(~finite).tolist():
        hits.append((k, 2, "non-finite mean or covariance", True))
    if math.isfinite(float(check.max_sd)):
        ii = check.indices(n)
        var = np.where(finite[:, None], res.cov[:, ii, ii], 0.0)
        sd = np.sqrt(np.clip(var.sum(axis=1), 0.0, None))
        over = sd > float(check.max_sd)
        rise = over & ~np.concatenate([[False], over[:-1]])
        for k in np.flatnonzero(rise).tolist():
            hits.append(
                (k, 1, f"state sd {sd[k]:.4g} above max_sd {float(check.max_sd):.4g}", True)
            )
    for i, lo, hi in zip(check.bias_indices, check.bias_low, check.bias_high, strict=True):
        if not 0 <= i < n:
            raise ConfigError(f"divergence.bias_indices: {i} outside the state of dimension {n}")
        b = res.mean[:, i]
        out = finite & ((b < lo) | (b > hi))
        rise = out & ~np.concatenate([[False], out[:-1]])
        for k in np.flatnonzero(rise).tolist():
            hits.append(
                (
                    k,
                    1,
                    f"bias state {i} estimated at {b[k]:.4g}, outside its plausible range "
                    f"[{lo:.4g}, {hi:.4g}] (the position error absorbed into the biases)",
                    True,
                )
            )
    hits.sort(key=lambda h: (h[0], h[1]))
    return [(k, why, hard) for k, _, why, hard in hits]
