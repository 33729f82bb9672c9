"""The unscented Kalman filter with scaled (Van der Merwe) sigma points.

Instead of linearising, the UKF pushes 2n + 1 deterministic sigma points through the motion
and sensor models and recovers the moments from weighted sums, then applies the Kalman update
(eq. 18, 23, 24 generalised, K = P_xz S^-1, P' = P - K S K^T); the prediction is the
sigma-point form of eq. 27 (P' = sum_i Wc_i (X_i - m')(X_i - m')^T + Q).

Sigma points and weights (Van der Merwe's scaled unscented transform), for state dimension n::

    lambda = alpha^2 (n + kappa) - n
    X_0 = m,  X_i = m + L[:, i-1],  X_{n+i} = m - L[:, i-1],  L = chol_lower((n + lambda) P)
    Wm_0 = lambda / (n + lambda),  Wc_0 = Wm_0 + 1 - alpha^2 + beta,
    Wm_i = Wc_i = 1 / (2 (n + lambda)),  i = 1 .. 2n

The columns of the lower Cholesky factor are the rows of the upper factor, which is what
FilterPy's ``MerweScaledSigmaPoints`` uses, so the points are identical and in the same order.

Angles: state entries listed in the motion model's ``angle_indices`` get a circular weighted
mean (atan2 of the weighted sines and cosines) and wrapped residuals; a sensor ``residual``
defines measurement differences, and its mean is taken as ``Z_0 + sum_i Wm_i r(Z_i, Z_0)``.

Rotation vectors: a motion model's rotation-vector (SO(3)) blocks (:func:`rotvec_indices`;
``Inertial3D``'s attitude ``phi``) are returned by ``f`` as ``Log(R)``, ``|phi| <= pi``, so the
propagated sigma points of an attitude near a half turn land on both sides of the cut, 2 pi
apart. Before the weighted sums each is replaced by its equivalent rotation vector nearest
``Y_0 = f(m)`` (:func:`unwrap_rotvec`): the moments are then those of one smooth chart about
the predicted attitude, the covariance stays over ``phi`` itself (as the EKF's), and the mean
may have ``|phi|`` slightly above pi (the same rotation; the next ``f`` returns ``Log``).

Difference from FilterPy: roboloc redraws the sigma points from the current (mean, cov) before
*every* update (textbook / Särkkä form), so consecutive updates at one epoch see the
already-updated belief. FilterPy's ``UnscentedKalmanFilter.update`` uses its stored
``sigmas_f`` (drawn at the end of ``predict`` in FilterPy 1.4+, the propagated points in older
versions) and does not refresh them between updates. For a step-by-step comparison set
``ukf.sigmas_f = ukf.points_fn.sigma_points(ukf.x, ukf.P)`` before each FilterPy update.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from roboloc.core.belief import Gaussian
from roboloc.core.validate import as_vector
from roboloc.errors import ConfigError, ShapeError
from roboloc.filters.base import UpdateInfo
from roboloc.filters.kalman import (
    _angle_indices,
    _gain_update,
    _GaussianFilter,
    _jump_merge,
    _mode_update,
    _residual_fn,
    _shaped,
    _sym,
    _takes_modes,
    _wrap_entries,
)
from roboloc.filters.robust import BiasJump, BiasReacquire, StudentT
from roboloc.models.augment import bias_index_of
from roboloc.models.inertial3d import Inertial3D

__all__ = ["UnscentedKalmanFilter", "rotvec_indices", "unwrap_rotvec"]

Array = NDArray[np.float64]


def rotvec_indices(motion: Any) -> tuple[int, ...]:
    """First indices of the rotation-vector (SO(3)) blocks of a motion model's state.

    A model (or a wrapper on its ``.base`` chain, whose own states come first) declares them
    as ``rotvec_indices``; :class:`~roboloc.models.inertial3d.Inertial3D` (attitude ``phi`` at
    6:9) is recognised without the declaration.
    """
    m = motion
    for _ in range(16):  # the .base chain of bias augmentations is short
        declared = getattr(m, "rotvec_indices", None)
        if declared is not None:
            return tuple(int(i) for i in declared)
        if isinstance(m, Inertial3D):
            return (6,)
        m = getattr(m, "base", None)
        if m is None:
            break
    return ()


def unwrap_rotvec(phi: Array, ref: Array) -> Array:
    """The rotation vectors equivalent to ``phi (k, 3)`` nearest to ``ref (3,)`` (rad).

    ``phi`` and ``phi (1 + 2 pi j / |phi|)`` (any integer j) are the same rotation; a model's
    ``Log`` returns the one with ``|phi| <= pi``, so sigma points of an attitude near a half
    turn land on both sides of the cut, 2 pi apart. Choosing, for each, the representative
    nearest the reference (the image of the mean) puts them back in one smooth chart, where
    their weighted mean and deviations are meaningful (j in -2..2 covers ``|ref| < 3 pi``).
    """
    t = np.sqrt(np.sum(phi * phi, axis=-1))
    safe = np.where(t > 1e-12, t, 1.0)
    best = phi.copy()
    best_d = np.sum((phi - ref) ** 2, axis=-1)
    for j in (-2, -1, 1, 2):
        cand = phi * (1.0 + 2.0 * np.pi * j / safe)[:, None]
        d = np.sum((cand - ref) ** 2, axis=-1)
        take = (d < best_d) & (t > 1e-12)
        best[take] = cand[take]
        best_d = np.where(take, d, best_d)
    return best


@dataclass(frozen=True)
class UnscentedKalmanFilter(_GaussianFilter):
    """Unscented Kalman filter with scaled sigma points.

    Parameters
    ----------
    alpha : float
        Spread of the sigma points around the mean, > 0 (default 1.0; 1e-3 is the classic
        Van der Merwe choice, which makes Wm_0 large and negative).
    beta : float
        Prior-knowledge term in Wc_0 (2 is optimal for Gaussian priors).
    kappa : float
        Secondary scaling; ``n + kappa`` must be > 0.
    reacquire : BiasReacquire, optional
        Re-acquire a bias state (add its prior variance) after that many consecutive gate
        rejections of the measurements on it (:class:`~roboloc.filters.robust.BiasReacquire`;
        applied by :func:`~roboloc.filters.run_filter` and the compiled backend); None = off.
    jump : BiasJump, optional
        Update every accepted measurement on a bias state under a "walked only" and a
        "jumped" hypothesis and merge them (:class:`~roboloc.filters.robust.BiasJump`; the
        reference update and the compiled backend alike); None = off.

    Notes
    -----
    On a linear model the UKF equals the Kalman filter. ``predict`` returns the sigma-point
    cross covariance Cov(x_k, x_{k+1} | D_k) = sum_i Wc_i (X_i - m)(Y_i - m')^T for the RTS
    smoother.
    """

    alpha: float = 1.0
    beta: float = 2.0
    kappa: float = 0.0
    reacquire: BiasReacquire | None = None
    jump: BiasJump | None = None

    smoothable = True

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.reacquire is not None and not isinstance(self.reacquire, BiasReacquire):
            raise ConfigError(
                f"reacquire: expected a BiasReacquire or None, got {self.reacquire!r}"
            )
        if self.jump is not None and not isinstance(self.jump, BiasJump):
            raise ConfigError(f"jump: expected a BiasJump or None, got {self.jump!r}")
        for name in ("alpha", "beta", "kappa"):
            v = getattr(self, name)
            if not np.isfinite(float(v)):
                raise ConfigError(f"{name}: expected a finite number, got {v!r}")
        if not float(self.alpha) > 0.0:
            raise ConfigError(f"alpha: expected a value > 0, got {self.alpha!r}")

    # ---------------------------------------------------------------- sigma points
    def weights(self, n: int) -> tuple[Array, Array, float]:
        """Mean and covariance weights ``Wm (2n+1,)``, ``Wc (2n+1,)`` and ``n + lambda``."""
        c = float(self.alpha) ** 2 * (n + float(self.kappa))
        if not c > 0.0:
            raise ConfigError(
                f"kappa: n + kappa must be > 0 for state dimension n={n}, got kappa={self.kappa}"
            )
        lam = c - n
        Wm = np.full(2 * n + 1, 0.5 / c)
        Wc = Wm.copy()
        Wm[0] = lam / c
        Wc[0] = lam / c + 1.0 - float(self.alpha) ** 2 + float(self.beta)
        return Wm, Wc, c

    def sigma_points(self, mean: Array, cov: Array) -> Array:
        """Sigma points ``(2n+1, n)``: m, m + columns of L, m - columns of L.

        L is the lower Cholesky factor of (n + lambda) P; for a singular PSD P a symmetric
        square root (eigen-decomposition, negative round-off eigenvalues clipped) is used.
        """
        n = mean.shape[0]
        _, _, c = self.weights(n)
        A = c * cov
        try:
            L = np.linalg.cholesky(A)
        except np.linalg.LinAlgError:
            w, V = np.linalg.eigh(_sym(A))
            L = V * np.sqrt(np.clip(w, 0.0, None))
        return np.vstack([mean[None, :], mean + L.T, mean - L.T])

    # ---------------------------------------------------------------- steps
    def predict(
        self,
        belief: Gaussian,
        motion: Any,
        u: Array | None,
        dt: float,
        rng: np.random.Generator | None = None,
    ) -> tuple[Gaussian, Array]:
        """Time update over ``dt`` s by the unscented transform of ``motion.f``.

        Returns
        -------
        predicted : Gaussian
            m' = sum Wm_i Y_i (circular for angle states; rotation-vector blocks unwrapped
            to the chart about Y_0 first), P' = sum Wc_i dY_i dY_i^T + Q (sigma-point
            eq. 27), Y_i = f(X_i, u, dt).
        cross : ndarray (n, n)
            Cov(x_k, x_{k+1} | D_k) = sum_i Wc_i (X_i - m)(Y_i - m')^T.
        """
        n = belief.dim
        idx = _angle_indices(motion)
        Wm, Wc, _ = self.weights(n)
        X = self.sigma_points(belief.mean, belief.cov)
        Y = np.asarray(motion.f(X, u, dt), dtype=np.float64)
        if Y.shape != X.shape:
            raise ShapeError(
                f"motion.f(x, u, dt): expected shape {X.shape} for {X.shape[0]} sigma points, "
                f"got {Y.shape}; the motion model must broadcast over leading axes"
            )
        for r in rotvec_indices(motion):
            Y[:, r : r + 3] = unwrap_rotvec(Y[:, r : r + 3], Y[0, r : r + 3])
        m = Wm @ Y
        if idx:
            ii = list(idx)
            m[ii] = np.arctan2(Wm @ np.sin(Y[:, ii]), Wm @ np.cos(Y[:, ii]))
            m = _wrap_entries(m, idx)
        dY = _wrap_entries(Y - m, idx)
        dX = X - belief.mean
        Q = _shaped(motion.Q(belief.mean, u, dt), "motion.Q(x, u, dt)", (n, n))
        P = _sym(dY.T @ (Wc[:, None] * dY) + Q)
        cross = dX.T @ (Wc[:, None] * dY)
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
        modes: Array | None = None,
    ) -> tuple[Gaussian, UpdateInfo]:
        """Measurement update with ``z (m,)`` from sigma points redrawn from ``belief``.

        zhat = sum Wm_i Z_i, S = sum Wc_i dZ_i dZ_i^T + R, P_xz = sum Wc_i dX_i dZ_i^T,
        K = P_xz S^-1, m' = m + K y, P' = P - K S K^T. With ``gate``, NIS > gate returns the
        belief unchanged (accepted=False). With ``robust``, the Student-t (VB) update: S and K
        from R / lambda (:mod:`roboloc.filters.robust`). ``modes``: as
        :meth:`ExtendedKalmanFilter.update <roboloc.filters.ekf.ExtendedKalmanFilter.update>`.
        """
        n = belief.dim
        m = int(sensor.dim)
        z_ = as_vector(z, "z", m)
        Wm, Wc, _ = self.weights(n)
        X = self.sigma_points(belief.mean, belief.cov)
        Z = np.asarray(sensor.h(X), dtype=np.float64)
        if Z.shape != (X.shape[0], m):
            raise ShapeError(
                f"sensor.h(x): expected shape {(X.shape[0], m)} for {X.shape[0]} sigma points, "
                f"got {Z.shape}; the sensor model must broadcast over leading axes"
            )
        res = _residual_fn(sensor)
        if res is None:
            zhat = Wm @ Z
            dZ = Z - zhat
            y = z_ - zhat
        else:
            zhat = Z[0] + Wm @ np.asarray(res(Z, Z[0]), dtype=np.float64)
            dZ = np.asarray(res(Z, zhat), dtype=np.float64)
            y = _shaped(res(z_, zhat), "sensor.residual(z, zhat)", (m,))
        dX = X - belief.mean
        R = _shaped(sensor.R(belief.mean), "sensor.R(x)", (m, m))
        Szz = dZ.T @ (Wc[:, None] * dZ)
        Pxz = dX.T @ (Wc[:, None] * dZ)
        b = bias_index_of(sensor) if self.jump is not None else None
        if b is not None and _takes_modes(self.jump, modes, y):  # the LOS / NLOS mode
            assert modes is not None
            mean, cov, info = _mode_update(
                belief, Pxz, Szz, R, y, b, 1.0, self.jump, modes, gate,
                lambda P, pxz, szz: _gain_update(belief.mean, P, pxz, szz, R, y, None, "z", robust),
            )  # fmt: skip
            return (belief if not info.accepted else Gaussian.trusted(mean, cov)), info
        mean, cov, info = _gain_update(belief.mean, belief.cov, Pxz, Szz, R, y, gate, "z", robust)
        if b is not None and info.accepted and self.jump is not None:
            # the bias enters h additively (coefficient 1): the jump's moments in closed form
            v = self.jump.variance
            P1 = np.array(belief.cov, dtype=np.float64, copy=True)
            P1[b, b] += v
            Pxz1 = Pxz.copy()
            Pxz1[b] += v
            jumped = _gain_update(belief.mean, P1, Pxz1, Szz + v, R, y, None, "z", robust)
            mean, cov = _jump_merge((mean, cov, info), jumped, self.jump, robust)
        return (belief if not info.accepted else Gaussian.trusted(mean, cov)), info
