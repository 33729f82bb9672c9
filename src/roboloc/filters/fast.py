"""Compiled (numba) fast paths for the filters, for long logs and Monte Carlo campaigns.

The reference filters (:mod:`roboloc.filters.kalman`, :mod:`~roboloc.filters.ekf`,
:mod:`~roboloc.filters.ukf`, :mod:`~roboloc.filters.particle`, :mod:`~roboloc.filters.grid`)
are general and run one Python step per epoch. The functions here fuse a whole run of one
common, fixed-structure problem into one compiled kernel and reproduce the reference equations:

- :func:`kf_filter_arrays` / :func:`kf_filter_batch`: a time-invariant linear Kalman filter
  (eq. 18-27 generalised, short-form covariance update P - K (P H^T)^T, equal to the
  reference's Joseph form to round-off) over a uniformly sampled series, one series or
  many independent series in parallel. Same results as
  ``run_filter(KalmanFilter(), ...)`` to round-off (tested to 1e-9).
- :func:`ekf_ranges_arrays` / :func:`ukf_ranges_arrays`: a linear motion model (e.g.
  :class:`~roboloc.models.motion.ConstantVelocity`) with range measurements to anchors
  (:class:`~roboloc.models.sensors.UwbRange`), one scalar update per range in anchor order,
  as the reference EKF / UKF do for an epoch of range measurements.
- :class:`BootstrapUnicycleUwb`: a multi-threaded bootstrap particle filter (eq. 46, 50, 51)
  for the :class:`~roboloc.models.motion.Unicycle` with Gaussian UWB ranges, systematic
  resampling when the ESS drops below a threshold (random streams, normals and resampler are
  the compiled backends' one set, :mod:`roboloc.filters.backends._random`).
- :func:`grid_ranges_update` / :func:`grid_ranges_step`: the grid filter's update (eq. 39) for
  Gaussian range measurements fused into one pass over the cells.

numba is imported only when one of these functions is first called, and every kernel is
compiled with ``cache=True`` so later processes load machine code from numba's cache.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from roboloc.core.belief import Gaussian, ParticleSet
from roboloc.core.validate import as_covariance, as_finite, as_matrix, as_vector
from roboloc.errors import ConfigError, ModelError, NumericalError, ShapeError

__all__ = [
    "BootstrapUnicycleUwb",
    "FastPFResult",
    "RangeParams",
    "compile_kernels",
    "ekf_ranges_arrays",
    "grid_ranges_step",
    "grid_ranges_update",
    "kf_filter_arrays",
    "kf_filter_batch",
    "range_params",
    "ukf_ranges_arrays",
]

Array = NDArray[np.float64]


def _k() -> Any:
    """The compiled-kernel module (imports numba on first use)."""
    from roboloc.filters import _kernels

    return _kernels


_ZIG: tuple[Array, Array] | None = None


def _zig() -> tuple[Array, Array]:
    global _ZIG
    if _ZIG is None:
        from roboloc.filters.backends import _random

        _ZIG = _random.zig_tables()
    return _ZIG


def _status(st: int, what: str) -> None:
    if st < 0:
        raise NumericalError(
            f"{what}: epoch {-st - 1}: the innovation covariance (or the predicted covariance "
            "for the sigma points) is not positive definite; check R, Q and the prior"
        )


def _lin_system(
    F: ArrayLike, Q: ArrayLike, m0: ArrayLike, P0: ArrayLike
) -> tuple[Array, Array, Array, Array]:
    m0_ = as_vector(m0, "m0")
    n = m0_.shape[0]
    F_ = np.ascontiguousarray(as_matrix(F, "F", (n, n)))
    Q_ = np.ascontiguousarray(as_covariance(Q, "Q", n))
    P0_ = np.ascontiguousarray(as_covariance(P0, "P0", n))
    return F_, Q_, m0_, P0_


# --------------------------------------------------------------------------------------------
# linear Kalman filter
# --------------------------------------------------------------------------------------------


def kf_filter_arrays(
    F: ArrayLike,
    Q: ArrayLike,
    H: ArrayLike,
    R: ArrayLike,
    m0: ArrayLike,
    P0: ArrayLike,
    z: ArrayLike,
    mask: ArrayLike | None = None,
    *,
    predict_first: bool = False,
) -> tuple[Array, Array, Array, float]:
    """Linear Kalman filter over a uniformly sampled series, in one compiled loop.

    For each epoch k: predict m = F m, P = F P F^T + Q (eq. 25, 27; skipped at k = 0 unless
    ``predict_first``), then, if ``mask[k]`` and ``z[k]`` is finite, the update
    S = H P H^T + R, K = P H^T S^-1, m += K (z - H m), P = P - K (P H^T)^T (eq. 18, 23, 24):
    the short form, which for the optimal gain equals the Joseph form
    (I-KH) P (I-KH)^T + K R K^T of :class:`~roboloc.filters.kalman.KalmanFilter` up to
    round-off (tested to 1e-9) at a quarter of the flops.

    Parameters
    ----------
    F : array_like, shape (n, n)
        Transition matrix over one sampling interval.
    Q : array_like, shape (n, n)
        Process-noise covariance over one interval.
    H : array_like, shape (m, n)
        Measurement matrix.
    R : array_like, shape (m, m)
        Measurement-noise covariance.
    m0, P0 : array_like, shapes (n,), (n, n)
        Belief at the time of ``z[0]`` (or one interval before it with ``predict_first``).
    z : array_like, shape (T, m)
        Measurements; a row containing NaN is skipped (prediction only).
    mask : array_like of bool, shape (T,), optional
        False skips the update of that epoch.
    predict_first : bool
        Predict before the first update too (FilterPy's predict-then-update loop).

    Returns
    -------
    mean : ndarray (T, n)
        Filtered means.
    cov : ndarray (T, n, n)
        Filtered covariances.
    nis : ndarray (T,)
        Normalised innovation squared per epoch (NaN where skipped).
    loglik : float
        sum_k log N(y_k; 0, S_k) over the updated epochs.

    Raises
    ------
    ShapeError, ModelError, DataError
        Bad shapes or covariances.
    NumericalError
        S not positive definite at some epoch.
    """
    F_, Q_, m0_, P0_ = _lin_system(F, Q, m0, P0)
    n = m0_.shape[0]
    H_ = np.ascontiguousarray(as_matrix(np.atleast_2d(np.asarray(H, float)), "H", (None, n)))
    mdim = H_.shape[0]
    R_ = np.ascontiguousarray(as_covariance(R, "R", mdim))
    z_ = np.asarray(z, dtype=np.float64)
    if z_.ndim == 1 and mdim == 1:
        z_ = z_[:, None]
    if z_.ndim != 2 or z_.shape[1] != mdim:
        raise ShapeError(f"z: expected shape (T, {mdim}), got {z_.shape}")
    T = z_.shape[0]
    if mask is None:
        mk = np.ones(T, dtype=np.bool_)
    else:
        mk = np.asarray(mask, dtype=np.bool_)
        if mk.shape != (T,):
            raise ShapeError(f"mask: expected shape ({T},), got {mk.shape}")
    mean = np.empty((T, n))
    cov = np.empty((T, n, n))
    nis = np.empty(T)
    ll, st = _k()._kf_series(
        n,
        mdim,
        F_,
        Q_,
        H_,
        R_,
        m0_,
        P0_,
        np.ascontiguousarray(z_),
        mk,
        bool(predict_first),
        True,
        mean,
        cov,
        nis,
    )
    _status(int(st), "kf_filter_arrays")
    return mean, cov, nis, float(ll)


def kf_filter_batch(
    F: ArrayLike,
    Q: ArrayLike,
    H: ArrayLike,
    R: ArrayLike,
    m0: ArrayLike,
    P0: ArrayLike,
    z: ArrayLike,
    *,
    predict_first: bool = False,
    return_cov: bool = True,
) -> tuple[Array, Array | None, Array, Array]:
    """Many independent series through the same linear system, in parallel over series.

    Parameters
    ----------
    F, Q, H, R : array_like
        As :func:`kf_filter_arrays`, shared by every series.
    m0 : array_like, shape (n,) or (B, n)
        Prior mean per series (broadcast if (n,)).
    P0 : array_like, shape (n, n) or (B, n, n)
        Prior covariance per series.
    z : array_like, shape (B, T, m)
        Measurements; NaN rows are skipped.
    predict_first : bool
        As :func:`kf_filter_arrays`.
    return_cov : bool
        Store the (B, T, n, n) filtered covariances (False saves memory and time).

    Returns
    -------
    means : ndarray (B, T, n)
    covs : ndarray (B, T, n, n) or None
        With a common ``P0`` of shape (n, n) and no NaN in ``z`` every series has the same
        covariances; they are then computed once and returned as a read-only broadcast view.
    nis : ndarray (B, T)
    loglik : ndarray (B,)
        Per-series log likelihood.

    Notes
    -----
    The series are distributed over numba's threads (``parallel=True``). For a time-invariant
    system the covariance recursion (P_k, K_k, S_k) does not depend on the data, so with a
    common ``P0`` and no missing values it runs once and each series only runs its mean
    recursion m = F m, m += K_k (z_k - H m) (about 10x less arithmetic); otherwise each
    series runs the full filter. Either way the arithmetic is that of
    :func:`kf_filter_arrays`, so the results equal the per-series results bit for bit.
    """
    z_ = np.asarray(z, dtype=np.float64)
    if z_.ndim != 3:
        raise ShapeError(f"z: expected shape (B, T, m), got {z_.shape}")
    B, T, mdim = z_.shape
    m0a = np.asarray(m0, dtype=np.float64)
    n = m0a.shape[-1]
    F_, Q_, _, _ = _lin_system(F, Q, np.zeros(n), np.eye(n))
    H_ = np.ascontiguousarray(as_matrix(np.atleast_2d(np.asarray(H, float)), "H", (mdim, n)))
    R_ = np.ascontiguousarray(as_covariance(R, "R", mdim))
    if m0a.shape == (n,):
        m0a = np.broadcast_to(m0a, (B, n))
    if m0a.shape != (B, n):
        raise ShapeError(f"m0: expected shape ({n},) or ({B}, {n}), got {m0a.shape}")
    P0a = np.asarray(P0, dtype=np.float64)
    shared_P0 = P0a.shape == (n, n)
    if shared_P0:
        P0a = np.broadcast_to(as_covariance(P0a, "P0", n), (B, n, n))
    if P0a.shape != (B, n, n):
        raise ShapeError(f"P0: expected shape ({n}, {n}) or ({B}, {n}, {n}), got {P0a.shape}")
    as_finite(m0a, "m0")
    as_finite(P0a, "P0")
    k = _k()
    if shared_P0 and bool(np.all(np.isfinite(z_))):
        # every series sees the same P_k, K_k, S_k: compute them once, then only the means
        covT = np.empty((T, n, n))
        Ks = np.empty((T, n, mdim))
        Ls = np.empty((T, mdim, mdim))
        logdet = np.empty(T)
        st = k._kf_gains(
            n,
            mdim,
            F_,
            Q_,
            H_,
            R_,
            np.ascontiguousarray(P0a[0]),
            T,
            bool(predict_first),
            covT,
            Ks,
            Ls,
            logdet,
        )
        _status(int(st), "kf_filter_batch")
        means = np.empty((B, T, n))
        nis = np.empty((B, T))
        ll = np.empty(B)
        k._kf_batch_shared(
            n,
            mdim,
            F_,
            H_,
            np.ascontiguousarray(m0a),
            np.ascontiguousarray(z_),
            Ks,
            Ls,
            logdet,
            bool(predict_first),
            means,
            nis,
            ll,
        )
        covs_shared = np.broadcast_to(covT, (B, T, n, n)) if return_cov else None
        return means, covs_shared, nis, ll
    means = np.empty((B, T, n))
    covs = np.empty((B, T, n, n)) if return_cov else np.empty((1, T, n, n))
    nis = np.empty((B, T))
    ll = np.empty(B)
    status = k._kf_batch(
        n,
        mdim,
        F_,
        Q_,
        H_,
        R_,
        np.ascontiguousarray(m0a),
        np.ascontiguousarray(P0a),
        np.ascontiguousarray(z_),
        bool(predict_first),
        bool(return_cov),
        means,
        covs,
        nis,
        ll,
    )
    bad = np.flatnonzero(status < 0)
    if bad.size:
        _status(int(status[bad[0]]), f"kf_filter_batch series {int(bad[0])}")
    return means, (covs if return_cov else None), nis, ll


# --------------------------------------------------------------------------------------------
# range measurements
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class RangeParams:
    """Range-sensor constants in kernel form, for A anchors.

    Attributes
    ----------
    anchors : ndarray (A, 3)
        Anchor positions (m); the third coordinate is 0 for 2-D anchors.
    dz : ndarray (A,)
        Constant vertical offset tag - anchor (m) for a planar state and a 3-D anchor (0 else).
    bias : ndarray (A,)
        Known range bias (m), added to the geometric range.
    var : ndarray (A,)
        Range-error variance (m^2).
    pdim : int
        Number of position entries read from the state (2 or 3).
    gaussian : bool
        True when every noise is Gaussian (required by the particle and grid kernels).
    """

    anchors: Array
    dz: Array
    bias: Array
    var: Array
    pdim: int
    gaussian: bool


def range_params(sensors: Sequence[Any] | RangeParams) -> RangeParams:
    """Extract the constants of a sequence of :class:`~roboloc.models.sensors.UwbRange`.

    Raises
    ------
    ModelError
        If a sensor is not a range sensor with finite-variance additive noise, or the
        sensors disagree on ``dims`` / ``state_dim``.
    """
    if isinstance(sensors, RangeParams):
        return sensors
    sensors = list(sensors)
    A = len(sensors)
    anchors = np.zeros((A, 3))
    dz = np.zeros(A)
    bias = np.zeros(A)
    var = np.zeros(A)
    dims = None
    gaussian = True
    for j, s in enumerate(sensors):
        if not all(hasattr(s, a) for a in ("anchor", "dims", "tag_height", "noise")):
            raise ModelError(
                f"sensors[{j}]: expected a UwbRange (anchor, dims, tag_height, noise), got "
                f"{type(s).__name__}"
            )
        d = int(s.dims)
        if dims is None:
            dims = d
        elif d != dims:
            raise ModelError(f"sensors[{j}]: dims={d}, but sensors[0] has dims={dims}")
        a = np.asarray(s.anchor, dtype=np.float64)
        anchors[j, : a.shape[0]] = a
        if d == 2 and a.shape[0] == 3:
            dz[j] = float(s.tag_height) - a[2]
        bias[j] = float(s.noise.mean)
        var[j] = float(s.noise.var)
        if not (math.isfinite(var[j]) and var[j] > 0.0):
            raise ModelError(f"sensors[{j}]: noise variance must be finite and > 0, got {var[j]}")
        gaussian = gaussian and getattr(s.noise, "family", None) == "gaussian"
    return RangeParams(anchors, dz, bias, var, int(dims or 2), gaussian)


def _ranges_z(z: ArrayLike, A: int) -> Array:
    z_ = np.asarray(z, dtype=np.float64)
    if z_.ndim == 1 and A == 1:
        z_ = z_[:, None]
    if z_.ndim != 2 or z_.shape[1] != A:
        raise ShapeError(f"z: expected ranges of shape (T, {A}), got {z_.shape}")
    return np.ascontiguousarray(z_)


def ekf_ranges_arrays(
    F: ArrayLike,
    Q: ArrayLike,
    sensors: Sequence[Any] | RangeParams,
    m0: ArrayLike,
    P0: ArrayLike,
    z: ArrayLike,
    *,
    predict_first: bool = False,
) -> tuple[Array, Array, Array, float]:
    """EKF for linear motion with range measurements to anchors (fused kernel).

    Per epoch: predict with F, Q (eq. 25, 27), then one scalar Joseph-form update per finite
    range z[k, j], in anchor order, with h = |p - a_j| + bias_j and H = (p - a_j)^T / |p - a_j|
    evaluated at the current mean (as :class:`~roboloc.filters.ekf.ExtendedKalmanFilter` does
    with the :class:`~roboloc.models.sensors.UwbRange` models over one epoch).

    Parameters
    ----------
    F, Q : array_like, shape (n, n)
        Transition and process noise over one interval, e.g. ``ConstantVelocity.F(None, None,
        dt)``; the position is ``x[:pdim]``.
    sensors : sequence of UwbRange or RangeParams
        One per column of ``z``.
    m0, P0 : array_like, shapes (n,), (n, n)
        Belief at the time of ``z[0]`` (one interval before with ``predict_first``).
    z : array_like, shape (T, A)
        Ranges (m); NaN marks a missing range.
    predict_first : bool
        Predict before the first epoch's updates too.

    Returns
    -------
    mean (T, n), cov (T, n, n), nis (T, A) (NaN where missing), loglik : float
    """
    F_, Q_, m0_, P0_ = _lin_system(F, Q, m0, P0)
    rp = range_params(sensors)
    z_ = _ranges_z(z, rp.anchors.shape[0])
    T, A = z_.shape
    n = m0_.shape[0]
    mean = np.empty((T, n))
    cov = np.empty((T, n, n))
    nis = np.empty((T, A))
    ll, st = _k()._ekf_ranges(
        n,
        F_,
        Q_,
        m0_,
        P0_,
        z_,
        rp.anchors,
        rp.dz,
        rp.bias,
        rp.var,
        rp.pdim,
        bool(predict_first),
        mean,
        cov,
        nis,
    )
    _status(int(st), "ekf_ranges_arrays")
    return mean, cov, nis, float(ll)


def ukf_ranges_arrays(
    F: ArrayLike,
    Q: ArrayLike,
    sensors: Sequence[Any] | RangeParams,
    m0: ArrayLike,
    P0: ArrayLike,
    z: ArrayLike,
    *,
    alpha: float = 1.0,
    beta: float = 2.0,
    kappa: float = 0.0,
    predict_first: bool = False,
) -> tuple[Array, Array, Array, float]:
    """UKF for linear motion with range measurements to anchors (fused kernel).

    The scaled sigma points and weights of :class:`~roboloc.filters.ukf.UnscentedKalmanFilter`
    (same ``alpha``, ``beta``, ``kappa``): the prediction pushes the sigma points through F
    (P' = sum Wc dY dY^T + Q), and before every scalar range update the sigma points are
    redrawn from the current belief (zhat = sum Wm Z_i, S = sum Wc dZ_i^2 + R,
    K = P_xz / S, P' = P - K S K^T).

    Parameters and returns as :func:`ekf_ranges_arrays`.
    """
    F_, Q_, m0_, P0_ = _lin_system(F, Q, m0, P0)
    rp = range_params(sensors)
    z_ = _ranges_z(z, rp.anchors.shape[0])
    T, A = z_.shape
    n = m0_.shape[0]
    c = float(alpha) ** 2 * (n + float(kappa))
    if not (math.isfinite(c) and c > 0.0 and float(alpha) > 0.0):
        raise ConfigError(f"alpha, kappa: need alpha > 0 and n + kappa > 0, got {alpha}, {kappa}")
    lam = c - n
    Wm = np.full(2 * n + 1, 0.5 / c)
    Wc = Wm.copy()
    Wm[0] = lam / c
    Wc[0] = lam / c + 1.0 - float(alpha) ** 2 + float(beta)
    mean = np.empty((T, n))
    cov = np.empty((T, n, n))
    nis = np.empty((T, A))
    ll, st = _k()._ukf_ranges(
        n,
        F_,
        Q_,
        m0_,
        P0_,
        z_,
        rp.anchors,
        rp.dz,
        rp.bias,
        rp.var,
        rp.pdim,
        Wm,
        Wc,
        c,
        bool(predict_first),
        mean,
        cov,
        nis,
    )
    _status(int(st), "ukf_ranges_arrays")
    return mean, cov, nis, float(ll)


# --------------------------------------------------------------------------------------------
# bootstrap particle filter
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class FastPFResult:
    """Output of :meth:`BootstrapUnicycleUwb.run`.

    Attributes
    ----------
    mean : ndarray (T, 3)
        Posterior mean [x, y, yaw] after each epoch's update (weighted, before resampling;
        circular mean for yaw).
    ess : ndarray (T,)
        Effective sample size after the update, before resampling.
    resampled : ndarray of bool (T,)
    loglik : ndarray (T,)
        log p(z_k | D_{k-1}) estimate (the weight normaliser), nats.
    particles : ndarray (N, 3)
        Final particles.
    log_weights : ndarray (N,)
        Final normalised log weights.
    runtime_s : float
        Wall time of the filtering loop (excluding initialisation), s.
    """

    mean: Array
    ess: Array
    resampled: NDArray[np.bool_]
    loglik: Array
    particles: Array
    log_weights: Array
    runtime_s: float

    def particle_set(self) -> ParticleSet:
        """The final particles as a :class:`~roboloc.core.belief.ParticleSet`."""
        return ParticleSet(self.particles, self.log_weights)


@dataclass(frozen=True, eq=False)
class BootstrapUnicycleUwb:
    """Multi-threaded bootstrap particle filter: unicycle motion, Gaussian UWB ranges.

    Prediction (eq. 50): each particle draws its own control u + N(0, diag(sigma_v^2,
    sigma_omega^2) / dt), is moved along the exact arc over dt and gets N(0, sigma_pos^2 dt)
    position noise, exactly as :meth:`roboloc.models.motion.Unicycle.sample`. Update (eq. 51):
    log w += sum_j log N(z_j; |p - a_j| + bias_j, sigma_j^2) over the epoch's finite ranges
    (all ranges of an epoch at once). Then, if ESS < ``ess_threshold`` N (or at every epoch for
    ``ess_threshold = 1``), systematic resampling into the second of two preallocated particle
    buffers.

    Parameters
    ----------
    motion : Unicycle
        Provides ``sigma_v`` (m/sqrt(s)), ``sigma_omega`` (rad/sqrt(s)), ``sigma_pos``.
    sensors : sequence of UwbRange
        Planar (dims=2) range sensors with Gaussian noise, one per column of z.
    n_particles : int
        N >= 1.
    ess_threshold : float
        Resampling threshold as a fraction of N, in [0, 1].
    n_chunks : int
        Number of fixed particle chunks, each with its own random stream; the unit of work of
        the threads.

    Notes
    -----
    Reproducibility: with the same ``seed``, N, ``n_chunks``, inputs and compiled code, the
    output is bit-identical whatever the number of threads (chunks, not threads, own the
    random streams, and every reduction adds the per-chunk partial sums in chunk order).
    Different ``n_chunks`` give different (equally valid) random streams. The random numbers
    are not numpy's: results agree with :class:`~roboloc.filters.particle.ParticleFilter` only
    statistically (within Monte Carlo error), never bit for bit. Unlike the reference filter,
    which tests the ESS after each sensor update, this kernel tests it once per epoch, after
    all of the epoch's ranges.
    """

    motion: Any
    sensors: Sequence[Any]
    n_particles: int = 100_000
    ess_threshold: float = 0.5
    n_chunks: int = 64

    def __post_init__(self) -> None:
        for a in ("sigma_v", "sigma_omega", "sigma_pos"):
            if not hasattr(self.motion, a):
                raise ModelError(
                    f"motion: expected a Unicycle (sigma_v, sigma_omega, sigma_pos), got "
                    f"{type(self.motion).__name__}"
                )
        rp = range_params(self.sensors)
        if rp.pdim != 2:
            raise ModelError("sensors: the unicycle state is planar; expected UwbRange dims=2")
        if not rp.gaussian:
            raise ModelError("sensors: BootstrapUnicycleUwb needs Gaussian range noise")
        object.__setattr__(self, "sensors", tuple(self.sensors))
        n = self.n_particles
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or int(n) < 1:
            raise ConfigError(f"n_particles: expected an int >= 1, got {n!r}")
        thr = float(self.ess_threshold)
        if not 0.0 <= thr <= 1.0:
            raise ConfigError(f"ess_threshold: expected a fraction in [0, 1], got {thr}")
        c = self.n_chunks
        if isinstance(c, bool) or not isinstance(c, (int, np.integer)) or int(c) < 1:
            raise ConfigError(f"n_chunks: expected an int >= 1, got {c!r}")

    def run(
        self,
        prior: Gaussian | ParticleSet,
        u: ArrayLike,
        dt: ArrayLike,
        z: ArrayLike,
        seed: int | np.random.SeedSequence,
    ) -> FastPFResult:
        """Filter T epochs.

        Parameters
        ----------
        prior : Gaussian (3,) or ParticleSet (N, 3)
            Belief one interval before the first epoch.
        u : array_like, shape (2,) or (T, 2)
            Control (v m/s, omega rad/s) applied over the interval ending at epoch k.
        dt : float or array_like (T,)
            Interval lengths (s), >= 0 (0: no prediction).
        z : array_like, shape (T, A)
            Ranges (m); NaN marks a missing range.
        seed : int or SeedSequence
            Seeds the per-chunk xoshiro256++ streams (via ``SeedSequence.generate_state``).

        Returns
        -------
        FastPFResult
        """
        k = _k()
        rp = range_params(self.sensors)
        A = rp.anchors.shape[0]
        z_ = _ranges_z(z, A)
        T = z_.shape[0]
        u_ = np.asarray(u, dtype=np.float64)
        if u_.shape == (2,):
            u_ = np.broadcast_to(u_, (T, 2))
        if u_.shape != (T, 2):
            raise ShapeError(f"u: expected shape (2,) or ({T}, 2), got {u_.shape}")
        dt_ = np.broadcast_to(np.asarray(dt, dtype=np.float64), (T,))
        if np.any(~np.isfinite(dt_) | (dt_ < 0.0)):
            raise ConfigError("dt: expected finite time steps >= 0 s")
        as_finite(u_, "u")
        N = int(self.n_particles)
        C = min(int(self.n_chunks), N)
        bounds = (np.arange(C + 1, dtype=np.int64) * N) // C
        ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
        # one xoshiro256++ state per chunk (+ one for resampling), rows padded to 128 bytes so
        # that threads advancing neighbouring streams do not share a cache line
        state = np.zeros((C + 1, 16), dtype=np.uint64)
        state[:, :4] = ss.generate_state(4 * (C + 1), dtype=np.uint64).reshape(C + 1, 4)
        zx, zr = _zig()
        # buffers, allocated once: particles as (x, y, cos yaw, sin yaw), double-buffered
        xa = np.empty((N, 4))
        xb = np.empty((N, 4))
        lw = np.zeros(N)
        cstat = np.empty((C, 7))
        from roboloc.filters.backends import _random  # numba: imported on first use

        # resampling: the shared resampler of the compiled backends (backends._random) over
        # its own fixed blocks; its comb offset comes from this run's resampling stream
        rb = _random.block_bounds(N)
        nrb = rb.shape[0] - 1
        rstate = np.zeros((nrb + 1, 8), dtype=np.uint64)
        rstate[nrb, :4] = state[C, :4]
        anc = np.empty(N, dtype=np.int64)
        cw = np.empty(N)
        off = np.empty(nrb + 1)
        uniform = False
        if isinstance(prior, ParticleSet):
            if prior.x.shape != (N, 3):
                raise ShapeError(
                    f"prior: expected particles of shape ({N}, 3), got {prior.x.shape}"
                )
            k.pf_from_yaw(np.ascontiguousarray(prior.x), xa, bounds)
            lw[:] = prior.log_weights
        elif isinstance(prior, Gaussian):
            if prior.dim != 3:
                raise ShapeError(f"prior: expected a Gaussian of dimension 3, got {prior.dim}")
            try:
                L0 = np.linalg.cholesky(prior.cov)
            except np.linalg.LinAlgError:
                w_, V = np.linalg.eigh(prior.cov)
                L0 = V * np.sqrt(np.clip(w_, 0.0, None))
            k.pf_init(
                xa,
                np.ascontiguousarray(prior.mean),
                np.ascontiguousarray(L0),
                state,
                bounds,
                zx,
                zr,
            )
            uniform = True
        else:
            raise ConfigError(
                f"prior: expected a Gaussian or a ParticleSet, got {type(prior).__name__}"
            )
        inv_sig = 1.0 / np.sqrt(rp.var)
        logc = -np.log(np.sqrt(rp.var)) - 0.5 * math.log(2.0 * math.pi)
        sig_v = float(self.motion.sigma_v)
        sig_w = float(self.motion.sigma_omega)
        sig_p = float(self.motion.sigma_pos)
        thr = float(self.ess_threshold)
        mean = np.empty((T, 3))
        ess = np.empty(T)
        res = np.zeros(T, dtype=np.bool_)
        ll = np.empty(T)
        # log sum_i exp(lw_i) of the current weights
        lognorm = math.log(N) if uniform else float(np.logaddexp.reduce(lw))
        x, xo = xa, xb
        t0 = time.perf_counter()
        for t in range(T):
            zt = z_[t]
            k.pf_step(
                x,
                lw,
                uniform,
                float(u_[t, 0]),
                float(u_[t, 1]),
                float(dt_[t]),
                sig_v,
                sig_w,
                sig_p,
                rp.anchors,
                rp.dz,
                rp.bias,
                inv_sig,
                zt,
                state,
                bounds,
                zx,
                zr,
                cstat,
            )
            cm = cstat[:, 0]
            gmax = float(cm.max())
            if not math.isfinite(gmax):
                raise NumericalError(
                    f"BootstrapUnicycleUwb: epoch {t}: every particle has zero likelihood"
                )
            scale = np.exp(cm - gmax)
            s = (scale[:, None] * cstat[:, 1:]).sum(axis=0)  # deterministic order
            s[1] = float((scale * scale * cstat[:, 2]).sum())
            s1, s2 = float(s[0]), float(s[1])
            fin = np.isfinite(zt)
            ll[t] = gmax + math.log(s1) - lognorm + float(logc[fin].sum())
            ess[t] = s1 * s1 / s2
            mean[t, 0] = s[2] / s1
            mean[t, 1] = s[3] / s1
            mean[t, 2] = math.atan2(s[5], s[4])
            lognorm = gmax + math.log(s1)
            uniform = False
            if thr >= 1.0 or ess[t] < thr * N:
                _random.resample(0, x, lw, gmax, xo, anc, rstate, zx, rb, cw, off)
                x, xo = xo, x
                lognorm = math.log(N)
                uniform = True
                res[t] = True
        runtime = time.perf_counter() - t0
        # the (N, 3) output reuses the spare particle buffer (no new allocation at the peak)
        out3 = xo.reshape(-1)[: 3 * N].reshape(N, 3)
        k.pf_to_yaw(x, out3, bounds)
        if uniform:
            lw.fill(-math.log(N))
        else:
            lw -= lognorm
        return FastPFResult(
            mean=mean,
            ess=ess,
            resampled=res,
            loglik=ll,
            particles=out3,
            log_weights=lw,
            runtime_s=runtime,
        )


# --------------------------------------------------------------------------------------------
# grid filter
# --------------------------------------------------------------------------------------------


def grid_ranges_update(
    belief: Any, sensors: Sequence[Any] | RangeParams, z: ArrayLike
) -> tuple[Any, float]:
    """Grid-filter update (eq. 39) with all of an epoch's Gaussian ranges in one pass.

    p(x | D_t) = p(x | D_{t-1}) prod_j N(z_j; |c - a_j| + b_j, sigma_j^2) / p(z | D_{t-1}) at
    the cell centres c of a 2-D :class:`~roboloc.filters.grid.GridBelief`. Equal to the
    sequential :meth:`GridFilter.update <roboloc.filters.grid.GridFilter.update>` calls with
    the same sensors (to round-off), without their innovation statistics.

    Parameters
    ----------
    belief : GridBelief
        Predicted belief on a 2-D grid.
    sensors : sequence of UwbRange (dims=2, Gaussian noise) or RangeParams
    z : array_like, shape (A,)
        Ranges (m); NaN entries are ignored.

    Returns
    -------
    posterior : GridBelief
    loglik : float
        log p(z | D_{t-1}) = the sum of the sequential updates' log likelihoods.
    """
    from roboloc.filters.grid import GridBelief

    k = _k()
    rp = range_params(sensors)
    if belief.grid.ndim != 2 or rp.pdim != 2:
        raise ModelError("grid_ranges_update: needs a 2-D grid and planar range sensors")
    if not rp.gaussian:
        raise ModelError("grid_ranges_update: needs Gaussian range noise")
    zv = np.asarray(z, dtype=np.float64).reshape(-1)
    if zv.shape[0] != rp.anchors.shape[0]:
        raise ShapeError(f"z: expected {rp.anchors.shape[0]} ranges, got {zv.shape[0]}")
    fin = np.isfinite(zv)
    sd = np.sqrt(rp.var[fin])
    const = float(np.sum(-np.log(sd) - 0.5 * math.log(2.0 * math.pi)))
    ax0, ax1 = belief.grid.axes
    lp = np.ascontiguousarray(belief.log_p)
    out = np.empty_like(lp)
    rowmax = np.empty(lp.shape[0])
    k.grid_ranges_loglik(
        lp,
        ax0,
        ax1,
        np.ascontiguousarray(rp.anchors[fin]),
        rp.dz[fin].copy(),
        zv[fin].copy(),
        rp.bias[fin].copy(),
        1.0 / sd,
        const,
        out,
        rowmax,
    )
    gmax = float(rowmax.max())
    if not math.isfinite(gmax):
        raise NumericalError(
            f"grid_ranges_update: z={zv.tolist()} has zero likelihood on every cell with mass"
        )
    rowsum = np.empty(lp.shape[0])
    k.grid_normalise(out, gmax, rowsum)
    loglik = gmax + math.log(float(rowsum.sum()))
    k.grid_subtract(out, loglik)
    return GridBelief._trusted(belief.grid, out), loglik


def grid_ranges_step(
    filt: Any,
    belief: Any,
    motion: Any,
    u: ArrayLike | None,
    dt: float,
    sensors: Sequence[Any] | RangeParams,
    z: ArrayLike,
) -> tuple[Any, float]:
    """One grid-filter epoch: ``filt.predict`` (eq. 38, FFT convolution) then
    :func:`grid_ranges_update` (eq. 39). Returns (posterior GridBelief, loglik)."""
    pred, _ = filt.predict(belief, motion, None if u is None else np.asarray(u, float), dt)
    return grid_ranges_update(pred, sensors, z)


# --------------------------------------------------------------------------------------------
# compilation
# --------------------------------------------------------------------------------------------


def compile_kernels() -> dict[str, float]:
    """Call every kernel once on tiny inputs; returns the first-call time per kernel (s).

    With a warm numba cache (``cache=True``) this is the cache load time; in a fresh
    environment it is the compile time.
    """
    from roboloc.filters.grid import Grid, GridBelief
    from roboloc.models.motion import ConstantVelocity, Unicycle
    from roboloc.models.sensors import UwbRange

    out: dict[str, float] = {}
    cv = ConstantVelocity(2, 0.5)
    F, Q = cv.F(None, None, 0.1), cv.Q(None, None, 0.1)
    H = np.eye(2, 4)
    z = np.ones((3, 2))
    t = time.perf_counter()
    kf_filter_arrays(F, Q, H, np.eye(2), np.zeros(4), np.eye(4), z)
    out["kf_filter_arrays"] = time.perf_counter() - t
    t = time.perf_counter()
    kf_filter_batch(F, Q, H, np.eye(2), np.zeros(4), np.eye(4), z[None])
    out["kf_filter_batch"] = time.perf_counter() - t
    sensors = [UwbRange(a, state_dim=4) for a in ((0.0, 0.0), (5.0, 0.0), (0.0, 5.0))]
    zr = np.full((2, 3), 3.0)
    t = time.perf_counter()
    ekf_ranges_arrays(F, Q, sensors, np.ones(4), np.eye(4), zr)
    out["ekf_ranges_arrays"] = time.perf_counter() - t
    t = time.perf_counter()
    ukf_ranges_arrays(F, Q, sensors, np.ones(4), np.eye(4), zr)
    out["ukf_ranges_arrays"] = time.perf_counter() - t
    s3 = [UwbRange(a) for a in ((0.0, 0.0), (5.0, 0.0), (0.0, 5.0))]
    t = time.perf_counter()
    BootstrapUnicycleUwb(Unicycle(0.1, 0.1), s3, n_particles=64, n_chunks=4).run(
        Gaussian(np.ones(3), np.eye(3)), (0.5, 0.1), 0.1, zr, seed=0
    )
    out["BootstrapUnicycleUwb"] = time.perf_counter() - t
    g = Grid.regular((0.0, 0.0), (2.0, 2.0), 0.5)
    b = GridBelief.from_gaussian(g, Gaussian(np.ones(2), 0.1 * np.eye(2)))
    t = time.perf_counter()
    grid_ranges_update(b, s3, np.array([1.0, 1.0, 1.0]))
    out["grid_ranges_update"] = time.perf_counter() - t
    return out
