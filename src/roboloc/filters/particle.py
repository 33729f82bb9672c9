"""Particle filters: sequential importance sampling with optional resampling (eq. 46-51).

The belief is a :class:`~roboloc.core.belief.ParticleSet`, ``p(x_k | D_k) ~ sum_i w_i
delta(x - x_i)`` (eq. 46). Each epoch the particles are moved by a proposal
``q(x_k | x_{k-1}, z_k)`` and reweighted by eq. 49,

    log w_i += log p(z_k | x_i) + log p(x_i | x_{k-1,i}) - log q(x_i | x_{k-1,i}, z_k),

which for the bootstrap proposal ``q = p(x_k | x_{k-1})`` (eq. 50) reduces to eq. 51,
``log w_i += log p(z_k | x_i)``. When the effective sample size falls below
``ess_threshold * N`` the set is resampled (:mod:`roboloc.filters.resampling`):
``ess_threshold=1`` gives SIR (resample every update), ``0`` pure SIS. Weights are kept in the
log domain throughout and every operation is vectorised over the particles.

:class:`LinearGaussianProposal` is the locally optimal proposal ``p(x_k | x_{k-1}, z_k)`` for a
linear-Gaussian sensor and a motion model with additive Gaussian noise (exact in that case; a
valid, linearised proposal otherwise).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray
from scipy.special import logsumexp

from roboloc.core.belief import Gaussian, ParticleSet
from roboloc.errors import ConfigError, ModelError, NumericalError, ShapeError
from roboloc.filters.base import BayesFilter, UpdateInfo
from roboloc.filters.resampling import RESAMPLERS, get_resampler
from roboloc.filters.robust import BiasJump, BiasReacquire, DivergenceCheck
from roboloc.models.base import gaussian_logpdf

__all__ = [
    "LinearGaussianProposal",
    "ParticleFilter",
    "Proposal",
    "regularization_bandwidth",
    "regularize",
]

Array = NDArray[np.float64]

_TWO_PI = 2.0 * np.pi


def _wrap(a: Array) -> Array:
    """Wrap angles to [-pi, pi)."""
    return np.asarray((a + np.pi) % _TWO_PI - np.pi)


@runtime_checkable
class Proposal(Protocol):
    """Contract of a measurement-aware proposal ``q(x_k | x_{k-1}, z_k)`` (eq. 48-49)."""

    def sample(
        self,
        x_prev: Array,
        u: Array | None,
        dt: float,
        sensor: Any,
        z: Array,
        rng: np.random.Generator,
    ) -> Array:
        """Draw ``x_k ~ q(. | x_{k-1}, z_k)`` for each particle, x_prev (N, n) -> (N, n)."""
        ...

    def logpdf(
        self, x_new: Array, x_prev: Array, u: Array | None, dt: float, sensor: Any, z: Array
    ) -> Array:
        """``log q(x_new | x_prev, z)`` per particle, shape (N,)."""
        ...


@dataclass(frozen=True, eq=False)
class LinearGaussianProposal:
    """Locally optimal proposal ``p(x_k | x_{k-1}, z_k)`` for a linear-Gaussian sensor.

    For motion ``x_k = f(x_{k-1}, u, dt) + w``, ``w ~ N(0, Q)`` and sensor ``z = H x + v``,
    ``v ~ N(0, R)``, the optimal proposal is Gaussian per particle:

        K = Q H' (H Q H' + R)^-1,  m_i = f_i + K (z - H f_i),  Sigma = (I - K H) Q,

    with ``f_i = f(x_{k-1,i}, u, dt)``. With it the eq. 49 weight increment
    ``p(z|x) p(x|x_prev) / q(x|x_prev, z) = N(z; H f_i, H Q H' + R)`` does not depend on the
    sampled ``x_k``, which minimises the weight variance. For a nonlinear sensor ``h`` is
    linearised once per call at the mean of the ``f_i`` (``z - H f_i`` is replaced by
    ``z - h(f_i)``); the proposal is then approximate but the eq. 49 weights keep the filter
    consistent.

    Parameters
    ----------
    motion : MotionModel
        The motion model the filter runs with (its ``f`` and ``Q`` are used; ``Q`` must be
        positive definite).
    """

    motion: Any

    def __post_init__(self) -> None:
        for attr in ("f", "Q"):
            if not callable(getattr(self.motion, attr, None)):
                raise ModelError(
                    f"motion: LinearGaussianProposal needs a motion model with f and Q, "
                    f"{type(self.motion).__name__} has no {attr!r}"
                )

    def _moments(
        self, x_prev: Array, u: Array | None, dt: float, sensor: Any, z: Array
    ) -> tuple[Array, Array]:
        fx = np.asarray(self.motion.f(x_prev, u, dt), dtype=np.float64)
        if fx.ndim == 1:
            fx = fx[:, None]
        fbar = fx.mean(axis=0)
        Q = np.asarray(self.motion.Q(fbar, u, dt), dtype=np.float64)
        H = np.atleast_2d(np.asarray(sensor.H(fbar), dtype=np.float64))
        R = np.atleast_2d(np.asarray(sensor.R(fbar), dtype=np.float64))
        S = H @ Q @ H.T + R
        K = np.linalg.solve(S, H @ Q).T  # Q H' S^-1 (S, Q symmetric)
        zhat = np.asarray(sensor.h(fx), dtype=np.float64).reshape(fx.shape[0], -1)
        res = sensor.residual(z, zhat) if hasattr(sensor, "residual") else z - zhat
        mean = fx + np.asarray(res) @ K.T
        cov = Q - K @ H @ Q
        return mean, 0.5 * (cov + cov.T)

    def sample(
        self,
        x_prev: Array,
        u: Array | None,
        dt: float,
        sensor: Any,
        z: Array,
        rng: np.random.Generator,
    ) -> Array:
        """Draw ``x_k ~ N(m_i, Sigma)`` per particle, x_prev (N, n) -> (N, n)."""
        mean, cov = self._moments(x_prev, u, dt, sensor, z)
        try:
            L = np.linalg.cholesky(cov)
        except np.linalg.LinAlgError:
            raise NumericalError(
                "LinearGaussianProposal: the proposal covariance (I - K H) Q is not positive "
                "definite; the motion Q must be positive definite"
            ) from None
        return np.asarray(mean + rng.standard_normal(mean.shape) @ L.T)

    def logpdf(
        self, x_new: Array, x_prev: Array, u: Array | None, dt: float, sensor: Any, z: Array
    ) -> Array:
        """``log N(x_new; m_i, Sigma)``, shape (N,)."""
        mean, cov = self._moments(x_prev, u, dt, sensor, z)
        return gaussian_logpdf(np.asarray(x_new) - mean, cov)


def regularization_bandwidth(n: int, N: int) -> float:
    """Musso, Oudjane and Le Gland's (2001) optimal Gaussian-kernel bandwidth.

    ``h_opt = A N^(-1 / (n + 4))`` with ``A = (4 / (n + 2))^(1 / (n + 4))``: the bandwidth that
    minimises the mean integrated squared error of the kernel density estimate of a Gaussian
    density in ``n`` dimensions from ``N`` equally weighted samples, with the kernel covariance
    ``h^2 C`` (C the empirical covariance of the particles).

    Parameters
    ----------
    n : int
        State dimension.
    N : int
        Number of particles.
    """
    n = max(int(n), 1)
    A = (4.0 / (n + 2.0)) ** (1.0 / (n + 4.0))
    return float(A * max(int(N), 1) ** (-1.0 / (n + 4.0)))


def regularize(x: Array, angles: Sequence[int], rng: np.random.Generator) -> Array:
    """Kernel-jitter an equally weighted (resampled) particle set, moments kept.

    The regularised particle filter of Musso, Oudjane and Le Gland (2001) draws the resampled
    set from a Gaussian kernel density ``sum_i N(x; x_i, h^2 C) / N`` instead of the bare
    empirical measure, so that copies of one ancestor become distinct particles and the set
    cannot collapse to a point. Here the kernel is centred on the shrunk location
    ``m + a (x_i - m)``, ``a = sqrt(1 - h^2)`` (Liu and West's 2001 correction in the same
    volume), which keeps the set's mean ``m`` and covariance ``C``: the jitter restores
    diversity without adding spread. ``h`` is :func:`regularization_bandwidth`.

    Parameters
    ----------
    x : ndarray, shape (N, n)
        Resampled particles (equal weights).
    angles : sequence of int
        Angle entries: deviations wrapped to [-pi, pi) and the result wrapped.
    rng : numpy.random.Generator

    Returns
    -------
    ndarray, shape (N, n)
    """
    N, n = x.shape
    if N < 2:
        return x
    h = regularization_bandwidth(n, N)
    a = math.sqrt(max(1.0 - h * h, 0.0))
    ref = x[0].copy()
    d = x - ref
    ang = [i for i in angles if -n <= i < n]
    if ang:
        d[:, ang] = _wrap(d[:, ang])
    dbar = d.mean(axis=0)
    dc = d - dbar
    C = dc.T @ dc / N
    L = _psd_factor(0.5 * (C + C.T))
    out = ref + dbar + a * dc + h * (rng.standard_normal((N, n)) @ L.T)
    if ang:
        out[:, ang] = _wrap(out[:, ang])
    return np.asarray(out)


def _psd_factor(C: Array) -> Array:
    """A factor L with L L^T = C for a positive semi-definite C (eigen-decomposition)."""
    vals, vecs = np.linalg.eigh(C)
    return np.asarray(vecs * np.sqrt(np.clip(vals, 0.0, None)))


def _logsumexp(a: Array) -> float:
    """log(sum(exp(a))) for a 1-D array, stable; -inf if every entry is -inf."""
    m = float(np.max(a))
    if not np.isfinite(m):
        return m
    return m + float(np.log(np.sum(np.exp(a - m))))


def _check_ll(ll: Any, n: int, what: str) -> Array:
    a = np.asarray(ll, dtype=np.float64)
    if a.shape != (n,):
        raise ShapeError(f"{what}: expected log densities of shape ({n},), got {a.shape}")
    if np.any(np.isnan(a)) or np.any(a == np.inf):
        i = int(np.flatnonzero(np.isnan(a) | (a == np.inf))[0])
        raise NumericalError(f"{what}: got {a[i]} for particle {i}; expected a log density")
    return a


def _check_particles(x: Any, shape: tuple[int, ...], what: str) -> Array:
    a = np.asarray(x, dtype=np.float64)
    if a.shape != shape:
        raise ShapeError(f"{what}: expected particles of shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        i = int(np.flatnonzero(~np.all(np.isfinite(a), axis=1))[0])
        raise NumericalError(f"{what}: particle {i} is not finite ({a[i].tolist()})")
    return a


@dataclass(frozen=True, eq=False)
class ParticleFilter(BayesFilter):
    """Sequential importance sampling / resampling particle filter (eq. 46-51).

    Parameters
    ----------
    n_particles : int
        Number of particles N >= 1 drawn by :meth:`initialize` from a Gaussian prior.
    resampler : str
        Name in :data:`~roboloc.filters.resampling.RESAMPLERS` ("systematic", "stratified",
        "residual", "multinomial").
    ess_threshold : float
        Resample after an update when ``ESS < ess_threshold * N``; in [0, 1]. 1 resamples at
        every update (SIR), 0 never (pure SIS, eq. 47-49 without resampling).
    proposal : Proposal, optional
        ``None`` for the bootstrap proposal ``p(x_k | x_{k-1})`` (eq. 50-51), or an object with
        ``sample(x_prev, u, dt, sensor, z, rng)`` and ``logpdf(x_new, x_prev, u, dt, sensor,
        z)``, used for the first measurement of each epoch with the weights of eq. 49 (the
        motion model must provide ``logpdf``).
    angle_indices : tuple of int
        State entries that are angles (rad): :meth:`summary` uses a circular mean and wrapped
        deviations for them. Usually the motion model's ``angle_indices``.
    regularize : bool
        After each resampling, jitter the particles with the moment-preserving Gaussian kernel
        of the regularised particle filter (:func:`regularize`; Musso, Oudjane and Le Gland
        2001), so that the set never collapses onto a few ancestors.
    recover_after : int
        Compiled backend only: after this many updates in a row rejected by the gate (or one
        update with zero likelihood at every particle, or one rejected absolute position fix)
        the filter is taken as lost (a rejected fix re-initialises the position around it,
        3 sigma wide), the set is
        broadened by ``recover_sd`` and the epoch's updates are decided again; a
        ``divergence`` and a ``recovery`` RunEvent are recorded. 0 (default) = off, and zero
        likelihood raises a NumericalError.
    recover_sd : tuple of float
        Standard deviation added to each state entry when recovering (state units).
    progressive_ess : float
        Compiled backend only: an update that would leave an ESS below ``progressive_ess * N``
        is applied by progressive correction (Oudjane and Musso 2000; Musso, Oudjane and Le
        Gland 2001): as M tempered stages ``p(z | x)^(1/M)``, ``M = ceil(log2(N / ESS))`` (at
        most 16), each followed by a resampling (regularised if ``regularize``). Its gate
        decision, innovation and NIS are those of the whole update; its log-likelihood is the
        sum of the stages'. 0 (default) = off.
    reacquire : BiasReacquire, optional
        Bias re-acquisition (:class:`~roboloc.filters.robust.BiasReacquire`), as in the EKF /
        UKF: after ``reacquire.after`` consecutive gate rejections of the measurements on one
        range / TDOA-pair bias state, every particle's entry of that state gets an independent
        ``N(0, reacquire.variance)`` draw at the end of the epoch (the set's spread in it grows
        by that variance, the weights stay), so the next measurements re-estimate a bias that
        jumped (a NLOS step). None (default) = off.
    jump : BiasJump, optional
        Bias jumps (:class:`~roboloc.filters.robust.BiasJump`): after each epoch, every
        range / TDOA-pair bias state it measured jumps by ``N(0, jump.variance)`` in each
        particle with probability ``jump.prob`` (part of the transition to that state's next
        measurement, which weighs the jumped particles; the epoch's moments are those before).
        The sampled form of the EKF / UKF's two-hypothesis update. None (default) = off.
    divergence : DivergenceCheck, optional
        The checks :func:`~roboloc.filters.run.run_filter` applies to the run's moments after
        it, as for the Gaussian filters (:class:`~roboloc.filters.robust.DivergenceCheck`):
        non-finite moments, a position sd limit, sensor-bias states outside their physical
        limits, and (``window`` > 0) the windowed NIS test. A hit is a ``divergence`` event;
        with ``reinit`` the run restarts after that epoch from a fresh particle set drawn
        from the Gaussian it returns (a ``recovery`` event). These see what the in-kernel
        recovery (``recover_after``, which counts gate rejections) cannot: a set whose bias
        particles have absorbed the position error fits every measurement. None (default) =
        off.

    Notes
    -----
    The belief between steps is a :class:`~roboloc.core.belief.ParticleSet`. Its ``ess_pre`` is
    the ESS after the epoch's last accepted update and before resampling; ``resampled`` is
    True if any update of the epoch resampled.
    """

    n_particles: int = 1000
    resampler: str = "systematic"
    ess_threshold: float = 0.5
    proposal: Any = None
    angle_indices: tuple[int, ...] = ()
    regularize: bool = False
    recover_after: int = 0
    recover_sd: tuple[float, ...] = ()
    progressive_ess: float = 0.0
    reacquire: BiasReacquire | None = None
    jump: BiasJump | None = None
    divergence: DivergenceCheck | None = None

    stochastic: ClassVar[bool] = True

    def __post_init__(self) -> None:
        n = self.n_particles
        if isinstance(n, bool) or not isinstance(n, numbers.Integral) or int(n) < 1:
            raise ConfigError(f"n_particles: expected an int >= 1, got {n!r}")
        object.__setattr__(self, "n_particles", int(n))
        get_resampler(self.resampler)
        thr = self.ess_threshold
        if (
            isinstance(thr, bool)
            or not isinstance(thr, numbers.Real)
            or not np.isfinite(float(thr))
            or not 0.0 <= float(thr) <= 1.0
        ):
            raise ConfigError(f"ess_threshold: expected a fraction of N in [0, 1], got {thr!r}")
        object.__setattr__(self, "ess_threshold", float(thr))
        if self.proposal is not None and not (
            callable(getattr(self.proposal, "sample", None))
            and callable(getattr(self.proposal, "logpdf", None))
        ):
            raise ConfigError(
                f"proposal: expected None (bootstrap) or an object with sample(x_prev, u, dt, "
                f"sensor, z, rng) and logpdf(x_new, x_prev, u, dt, sensor, z), got "
                f"{type(self.proposal).__name__}"
            )
        try:
            angles = tuple(int(i) for i in self.angle_indices)
        except (TypeError, ValueError):
            raise ConfigError(
                f"angle_indices: expected a tuple of state indices, got {self.angle_indices!r}"
            ) from None
        object.__setattr__(self, "angle_indices", angles)
        object.__setattr__(self, "regularize", bool(self.regularize))
        ra = self.recover_after
        if isinstance(ra, bool) or not isinstance(ra, numbers.Integral) or int(ra) < 0:
            raise ConfigError(f"recover_after: expected an int >= 0, got {ra!r}")
        object.__setattr__(self, "recover_after", int(ra))
        try:
            sd = tuple(float(v) for v in self.recover_sd)
        except (TypeError, ValueError):
            raise ConfigError(
                f"recover_sd: expected a tuple of standard deviations, got {self.recover_sd!r}"
            ) from None
        if any(not (math.isfinite(v) and v >= 0.0) for v in sd):
            raise ConfigError(f"recover_sd: expected finite values >= 0, got {sd}")
        object.__setattr__(self, "recover_sd", sd)
        pe = self.progressive_ess
        if isinstance(pe, bool) or not isinstance(pe, numbers.Real) or not 0.0 <= float(pe) <= 1.0:
            raise ConfigError(f"progressive_ess: expected a fraction of N in [0, 1], got {pe!r}")
        object.__setattr__(self, "progressive_ess", float(pe))
        if self.reacquire is not None and not isinstance(self.reacquire, BiasReacquire):
            raise ConfigError(
                f"reacquire: expected a BiasReacquire or None, got {self.reacquire!r}"
            )
        if self.jump is not None and not isinstance(self.jump, BiasJump):
            raise ConfigError(f"jump: expected a BiasJump or None, got {self.jump!r}")
        if self.divergence is not None and not isinstance(self.divergence, DivergenceCheck):
            raise ConfigError(
                f"divergence: expected a DivergenceCheck or None, got {self.divergence!r}"
            )

    # ------------------------------------------------------------------ contract
    def initialize(self, prior: Any, rng: np.random.Generator) -> ParticleSet:
        """Particle belief at the prior time.

        Parameters
        ----------
        prior : ParticleSet or Gaussian
            A ``ParticleSet`` is used as is (its own N); from a ``Gaussian`` ``n_particles``
            equally weighted samples are drawn with ``rng``.
        rng : numpy.random.Generator
        """
        if isinstance(prior, ParticleSet):
            return prior
        if isinstance(prior, Gaussian):
            return ParticleSet.uniform(prior.sample(self.n_particles, rng))
        raise ConfigError(
            f"prior: ParticleFilter expects a ParticleSet or a Gaussian, got {type(prior).__name__}"
        )

    def predict(
        self,
        belief: ParticleSet,
        motion: Any,
        u: Array | None,
        dt: float,
        rng: np.random.Generator,
    ) -> tuple[ParticleSet, None]:
        """Move every particle by ``x_k ~ p(x_k | x_{k-1}, u, dt)`` (eq. 50); weights unchanged.

        Returns
        -------
        (ParticleSet, None)
            The predicted set (x (N, n)); particle filters provide no cross covariance.
        """
        x = _check_particles(motion.sample(belief.x, u, dt, rng), belief.x.shape, "motion.sample")
        return ParticleSet(x, belief.log_w), None

    def update(
        self,
        belief: ParticleSet,
        sensor: Any,
        z: Array,
        rng: np.random.Generator,
        gate: float | None = None,
    ) -> tuple[ParticleSet, UpdateInfo]:
        """Reweight by the likelihood (eq. 51) and resample if the ESS is low.

        Parameters
        ----------
        belief : ParticleSet
            Predicted particles (N, n) with their weights ``w_{k-1}``.
        sensor : SensorModel
            Provides ``logpdf(z, x)``, ``h(x)``, ``R(x)`` and optionally ``residual``.
        z : ndarray, shape (m,)
        rng : numpy.random.Generator
            Used by the resampler.
        gate : float, optional
            Chi-square threshold on the NIS; above it the measurement is rejected.

        Returns
        -------
        (ParticleSet, UpdateInfo)
            ``UpdateInfo``: innovation ``z - sum_i w_i h(x_i)`` (m,), ``S = Cov_w[h(x)] + R``
            (m, m), NIS, ``loglik = log sum_i w_i p(z | x_i)`` (the incremental normaliser,
            an estimate of log p(z_k | D_{k-1})).

        Raises
        ------
        NumericalError
            If every particle has zero likelihood (all weights -inf).
        """
        z = np.asarray(z, dtype=np.float64).reshape(-1)
        x = belief.x
        N = belief.n
        lw_prev = belief.log_weights
        w_prev = belief.weights
        zhat = np.asarray(sensor.h(x), dtype=np.float64).reshape(N, -1)
        resid = getattr(sensor, "residual", None)
        if resid is None:
            zbar = w_prev @ zhat
            dz = zhat - zbar
            innov = z - zbar
        else:
            # circular-safe weighted mean: start at the heaviest particle's prediction
            z0 = zhat[int(np.argmax(lw_prev))]
            zbar = z0 + w_prev @ np.asarray(resid(zhat, z0))
            dz = np.asarray(resid(zhat, zbar))
            innov = np.asarray(resid(z, zbar), dtype=np.float64)
        R = np.atleast_2d(np.asarray(sensor.R(self._mean(w_prev, x)), dtype=np.float64))
        S = (dz * w_prev[:, None]).T @ dz + R
        S = 0.5 * (S + S.T)
        nis = float(innov @ np.linalg.solve(S, innov))
        # additive-noise sensors give log p(z | x) from the h(x) just computed (no second
        # geometry pass); others evaluate logpdf(z, x)
        from_h = getattr(sensor, "logpdf_h", None)
        ll_raw = from_h(z, zhat) if from_h is not None else sensor.logpdf(z, x)
        ll = _check_ll(ll_raw, N, "sensor.logpdf")
        lw = lw_prev + ll
        loglik = _logsumexp(lw)
        if gate is not None and not nis <= gate:
            return belief, UpdateInfo(innov, S, nis, loglik, accepted=False)
        if not np.isfinite(loglik):
            raise NumericalError(
                f"ParticleFilter.update: every one of the {N} particles has zero likelihood "
                f"for z={z.tolist()} (NIS={nis:.3g}); use more particles, a larger "
                "measurement noise R, or a gate (gate_prob) to reject outliers"
            )
        lw = lw - loglik
        w = np.exp(lw)
        ess = float(1.0 / np.dot(w, w))
        info = UpdateInfo(innov, S, nis, loglik, accepted=True)
        if self.ess_threshold >= 1.0 or ess < self.ess_threshold * N:
            idx = RESAMPLERS[self.resampler](w, rng)
            xr = x[idx]
            if self.regularize:
                xr = regularize(xr, self._angles(x.shape[1]), rng)
            post = ParticleSet.trusted(xr, np.full(N, -np.log(N)), ess, True)
        else:
            post = ParticleSet.trusted(x, lw, ess, False)
        return post, info

    def step(
        self,
        belief: ParticleSet,
        motion: Any,
        u: Array | None,
        dt: float,
        updates: Sequence[tuple[str, Any, Array]],
        rng: np.random.Generator,
        gates: Mapping[str, float] | None = None,
    ) -> tuple[ParticleSet, None, ParticleSet, list[UpdateInfo]]:
        """One epoch: propose or predict, then the epoch's updates in order.

        With a measurement-aware ``proposal`` and ``dt > 0`` the first measurement's proposal
        ``x_i ~ q(x | x_{k-1,i}, z)`` replaces the motion prediction; the predicted set carries
        the weights ``w_{k-1} p(x|x_{k-1}) / q(x|x_{k-1}, z)`` (an importance-sampling estimate
        of the predictive ``p(x_k | D_{k-1})``), and the update then multiplies by
        ``p(z|x)``: together eq. 49. Further measurements of the epoch are plain weight
        updates (eq. 51). Without a proposal this is predict-then-update as in the base class.
        """
        if self.proposal is not None and dt > 0.0 and updates:
            _, sensor0, z0 = updates[0]
            x_prev = belief.x
            x = _check_particles(
                self.proposal.sample(x_prev, u, dt, sensor0, z0, rng),
                x_prev.shape,
                "proposal.sample",
            )
            N = x.shape[0]
            lp = _check_ll(motion.logpdf(x, x_prev, u, dt), N, "motion.logpdf")
            lq = _check_ll(
                self.proposal.logpdf(x, x_prev, u, dt, sensor0, z0), N, "proposal.logpdf"
            )
            if np.any(lq == -np.inf):
                raise NumericalError(
                    "proposal.logpdf: -inf at a particle the proposal itself drew; q must have "
                    "a finite density on its samples"
                )
            lw = belief.log_weights + lp - lq
            if not np.isfinite(logsumexp(lw)):
                raise NumericalError(
                    "ParticleFilter.step: the motion density p(x|x_prev) is zero at every "
                    "proposed particle; the proposal does not overlap the motion model"
                )
            predicted = ParticleSet(x, lw)
        elif dt > 0.0:
            predicted, _ = self.predict(belief, motion, u, dt, rng)
        else:
            predicted = belief
        post = predicted
        infos: list[UpdateInfo] = []
        any_resampled = False
        for name, sensor, z in updates:
            gate = gates.get(name) if gates else None
            post, info = self.update(post, sensor, z, rng, gate)
            any_resampled = any_resampled or (info.accepted and post.resampled)
            infos.append(info)
        if any_resampled and not post.resampled:
            post = ParticleSet(post.x, post.log_w, ess_pre=post.ess_pre, resampled=True)
        return predicted, None, post, infos

    def _angles(self, n: int) -> list[int]:
        return [i for i in self.angle_indices if -n <= i < n]

    def _mean(self, w: Array, x: Array) -> Array:
        """Weighted mean (n,), circular for ``angle_indices``."""
        mean = w @ x
        ang = self._angles(x.shape[1])
        if ang:
            mean[ang] = np.arctan2(w @ np.sin(x[:, ang]), w @ np.cos(x[:, ang]))
        return np.asarray(mean)

    def summary(self, belief: ParticleSet) -> tuple[Array, Array]:
        """Weighted mean (eq. 45) and covariance of the particles.

        Angle entries (``angle_indices``) use the circular mean ``atan2(sum w sin, sum w cos)``
        and deviations wrapped to [-pi, pi).

        Returns
        -------
        mean : ndarray, shape (n,)
        cov : ndarray, shape (n, n)
        """
        w = belief.weights
        x = belief.x
        mean = self._mean(w, x)
        ang = self._angles(x.shape[1])
        d = x - mean
        if ang:
            d[:, ang] = _wrap(d[:, ang])
        cov = (d * w[:, None]).T @ d
        return mean, 0.5 * (cov + cov.T)

    def estimate(self, belief: ParticleSet, kind: str = "mean") -> Array:
        """Point estimate of the state, shape (n,).

        Parameters
        ----------
        kind : {"mean", "map"}
            "mean": the weighted (circular for angles) mean of :meth:`summary`. "map": the
            particle with the largest posterior mass, summing the weights of identical
            particles (so it is meaningful after resampling too).
        """
        if kind == "mean":
            return self.summary(belief)[0]
        if kind == "map":
            uniq, inv = np.unique(belief.x, axis=0, return_inverse=True)
            mass = np.bincount(inv.reshape(-1), weights=belief.weights, minlength=uniq.shape[0])
            return np.asarray(uniq[int(np.argmax(mass))].copy())
        raise ConfigError(f"kind: expected 'mean' or 'map', got {kind!r}")
