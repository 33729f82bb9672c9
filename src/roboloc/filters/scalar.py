"""The paper's scalar Kalman filter, in the paper's own notation (Sec. III-IV.A, Tables I-II).

The hidden position x(t) evolves as ``x(t+1) = Phi x(t) + drive + e_r`` (eq. 7, with an
optional known drive term) and is measured as ``x_m(t) = x(t) + e_m`` (eq. 8). The filter blends
the prediction x_p(t) and the measurement with the gain K(t) = P(t) / (P(t) + R) (eq. 23), giving
the estimate x_hat(t) (eq. 18) with mean-square error C(t) = (1 - K(t)) P(t) (eq. 24), and
predicts x_p(t+1) = Phi x_hat(t) + drive with P(t+1) = Phi^2 C(t) + Q (eq. 25, 27). This module
is the didactic one-dimensional filter (one position per step, arrays over time); the general
multivariate filters live in sibling modules.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from roboloc.errors import DataError, ModelError, ShapeError
from roboloc.models.base import LinearMotion, LinearSensor

__all__ = ["ScalarKalman", "ScalarKalmanHistory", "ScalarSimulation", "ScalarSteadyState"]

Array = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class ScalarKalmanHistory:
    """Time-stacked record of :meth:`ScalarKalman.run` (T measurement times).

    Attributes
    ----------
    x_p : ndarray (T,)
        Prediction x_p(t) before the measurement at t (``x_p[0] = x0``), m.
    P : ndarray (T,)
        Mean-square prediction error P(t) = E[(x(t) - x_p(t))^2], m^2 (eq. 27).
    K : ndarray (T,)
        Gain K(t) = P(t) / (P(t) + R) (eq. 23); 0 where the measurement is missing.
    x_hat : ndarray (T,)
        Estimate x_hat(t) = x_p(t) + K(t) (x_m(t) - x_p(t)) (eq. 18), m.
    C : ndarray (T,)
        Mean-square estimation error C(t) = (1 - K(t)) P(t) (eq. 24), m^2; ``C = P`` where the
        measurement is missing.
    x_p_next : ndarray (T,)
        Next prediction x_p(t+1) = Phi x_hat(t) + drive (eq. 25), m.
    P_next : ndarray (T,)
        Next mean-square prediction error P(t+1) = Phi^2 C(t) + Q (eq. 27), m^2.
    missing : ndarray (T,) bool
        True where x_m(t) was NaN and the measurement was skipped.
    """

    x_p: Array
    P: Array
    K: Array
    x_hat: Array
    C: Array
    x_p_next: Array
    P_next: Array
    missing: NDArray[np.bool_]

    @property
    def n_missing(self) -> int:
        """Number of skipped (NaN) measurements."""
        return int(np.count_nonzero(self.missing))


@dataclass(frozen=True, eq=False)
class ScalarSteadyState:
    """Fixed point of the scalar Riccati recursion (eq. 23, 24, 27).

    Attributes
    ----------
    P : float
        Steady-state mean-square prediction error, m^2.
    K : float
        Steady-state gain P / (P + R).
    C : float
        Steady-state mean-square estimation error (1 - K) P, m^2.
    """

    P: float
    K: float
    C: float


@dataclass(frozen=True, eq=False)
class ScalarSimulation:
    """A simulated run of the scalar model and its filter, with the error split of Table I.

    Sign convention: errors are "truth minus estimate" as in eq. 26, so that
    ``e_p(t+1) = Phi e(t) + e_r(t)`` holds exactly. (Eq. 9-10 write x_p = x + e_p and
    x_hat = x + e, i.e. the opposite sign; the squares, and hence P(t) and C(t), are the same.)

    Attributes
    ----------
    x : ndarray (T,)
        True positions x(t), m (eq. 7).
    x_m : ndarray (T,)
        Measurements x_m(t) = x(t) + e_m(t), m (eq. 8).
    e_r : ndarray (T - 1,)
        Driving errors, x(t+1) = Phi x(t) + drive + e_r(t), variance Q.
    e_m : ndarray (T,)
        Measurement errors, variance R.
    e_p : ndarray (T,)
        Prediction errors x(t) - x_p(t) (eq. 26); E[e_p^2(t)] = P(t).
    e : ndarray (T,)
        Estimation errors x(t) - x_hat(t) (eq. 10, 20); E[e^2(t)] = C(t).
    history : ScalarKalmanHistory
        The filter run on ``x_m`` from the prior ``(x0, P0)``.
    """

    x: Array
    x_m: Array
    e_r: Array
    e_m: Array
    e_p: Array
    e: Array
    history: ScalarKalmanHistory


def _finite_float(value: float, name: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ModelError(f"{name}: expected a real number, got {value!r}") from None
    if not np.isfinite(v):
        raise ModelError(f"{name}: expected a finite value, got {value!r}")
    return v


@dataclass(frozen=True)
class ScalarKalman:
    """The paper's one-dimensional Kalman filter (eq. 7-8, 18, 23-27; notation of Table II).

    Model: ``x(t+1) = phi x(t) + drive + e_r`` with ``E[e_r^2] = Q`` and
    ``x_m(t) = x(t) + e_m`` with ``E[e_m^2] = R``; e_r and e_m are zero-mean, independent of each
    other and over time (their statistics do not change with t, Table I).

    The paper's example "Phi = 1.5 m/s" (a robot configured to drive at 1.5 m/s along x) is a
    speed, whereas in eq. 7 Phi multiplies a position and must be dimensionless. Read
    physically, the example is ``x(t+1) = x(t) + v dt + e_r``: ``phi = 1`` and the known
    displacement per step ``drive = v dt`` (1.5 m for a 1 s step). Use ``phi != 1`` for a
    genuinely scaled state (e.g. a mean-reverting process, ``|phi| < 1``).

    Parameters
    ----------
    phi : float
        Phi, the dimensionless factor connecting x(t) and x(t+1).
    Q : float
        E[e_r^2] >= 0, variance of the driving error per step, m^2.
    R : float
        E[e_m^2] > 0, variance of the measurement error, m^2.
    drive : float
        Known displacement per step added by the drive, m (0 by default).
    """

    phi: float
    Q: float
    R: float
    drive: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "phi", _finite_float(self.phi, "phi"))
        object.__setattr__(self, "drive", _finite_float(self.drive, "drive"))
        q = _finite_float(self.Q, "Q")
        r = _finite_float(self.R, "R")
        if q < 0.0:
            raise ModelError(f"Q: expected E[e_r^2] >= 0, got {q}")
        if r <= 0.0:
            raise ModelError(f"R: expected E[e_m^2] > 0, got {r}")
        object.__setattr__(self, "Q", q)
        object.__setattr__(self, "R", r)

    # ------------------------------------------------------------------ filtering
    def run(self, x0: float, P0: float, x_m: ArrayLike) -> ScalarKalmanHistory:
        """Filter the measurements ``x_m`` (eq. 18, 23, 24, 25, 27).

        Parameters
        ----------
        x0 : float
            Prediction x_p(0) for the first measurement time, m.
        P0 : float
            Its mean-square error P(0) >= 0, m^2.
        x_m : array_like, shape (T,)
            Measurements x_m(t), m; NaN marks a missing measurement, which is skipped
            (K = 0, x_hat = x_p, C = P) and counted in ``history.n_missing``.

        Returns
        -------
        ScalarKalmanHistory

        Notes
        -----
        Eq. 21 as printed subtracts ``K^2 E[e_m^2]``; expanding
        ``x - x_hat = (1 - K)(x - x_p) + K e_m`` gives the sum, as in eq. 22,
        ``C = (1 - K)^2 P + K^2 R``, whose minimiser is eq. 23 and whose minimum is eq. 24.
        """
        xp = _finite_float(x0, "x0")
        P = _finite_float(P0, "P0")
        if P < 0.0:
            raise ModelError(f"P0: expected a mean-square error >= 0, got {P}")
        z = np.asarray(x_m, dtype=np.float64)
        if z.ndim == 0:
            z = z.reshape(1)
        if z.ndim != 1:
            raise ShapeError(f"x_m: expected shape (T,), got {z.shape}")
        if np.any(np.isinf(z)):
            i = int(np.flatnonzero(np.isinf(z))[0])
            raise DataError(f"x_m: expected finite values or NaN (missing), got {z[i]} at {i}")
        T = z.shape[0]
        out = {k: np.empty(T) for k in ("x_p", "P", "K", "x_hat", "C", "x_p_next", "P_next")}
        missing = np.isnan(z)
        phi, Q, R, drive = self.phi, self.Q, self.R, self.drive
        for t in range(T):
            out["x_p"][t] = xp
            out["P"][t] = P
            if missing[t]:
                K = 0.0
                xh = xp
                C = P
            else:
                K = P / (P + R)  # eq. 23
                xh = xp + K * (z[t] - xp)  # eq. 18
                C = (1.0 - K) * P  # eq. 24
            out["K"][t] = K
            out["x_hat"][t] = xh
            out["C"][t] = C
            xp = phi * xh + drive  # eq. 25
            P = phi * phi * C + Q  # eq. 27
            out["x_p_next"][t] = xp
            out["P_next"][t] = P
        return ScalarKalmanHistory(missing=missing, **out)

    def steady_state(self) -> ScalarSteadyState:
        """Fixed point of P(t+1) = Phi^2 (1 - K(t)) P(t) + Q with K(t) = P(t) / (P(t) + R).

        Substituting eq. 23-24 into eq. 27 gives the scalar algebraic Riccati equation
        ``P^2 + (R (1 - Phi^2) - Q) P - Q R = 0``, whose non-negative root is the limit of P(t)
        for any P(0) > 0 (for Q = 0 and |Phi| <= 1 the limit is P = 0). The root is computed in
        the cancellation-free form.

        Returns
        -------
        ScalarSteadyState
            ``P``, ``K = P / (P + R)`` and ``C = (1 - K) P = P R / (P + R)``.
        """
        Q, R = self.Q, self.R
        b = R * (1.0 - self.phi**2) - Q
        disc = np.sqrt(b * b + 4.0 * Q * R)
        P = 2.0 * Q * R / (b + disc) if b > 0.0 else 0.5 * (disc - b)
        P = float(P)
        K = P / (P + R)
        return ScalarSteadyState(P=P, K=K, C=P * R / (P + R))

    # ------------------------------------------------------------------ simulation
    def simulate(
        self, x0: float, n: int, rng: np.random.Generator, *, P0: float = 0.0
    ) -> ScalarSimulation:
        """Simulate the model (eq. 7-8) and filter the simulated measurements.

        Parameters
        ----------
        x0 : float
            Mean of the true initial position x(0) and the filter's prediction x_p(0), m.
        n : int
            Number of time steps T >= 1.
        rng : numpy.random.Generator
            Source of all randomness.
        P0 : float
            Variance of x(0) about x0 (the true initial position is drawn from N(x0, P0)), and
            the filter's P(0), m^2. With the default 0 the robot starts exactly at x0.

        Returns
        -------
        ScalarSimulation
            Truth, measurements, the filter history, and the errors e_r, e_m, e_p, e of Table I.
        """
        if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
            raise ModelError(f"n: expected an integer number of steps >= 1, got {n!r}")
        if not isinstance(rng, np.random.Generator):
            raise ModelError(f"rng: expected a numpy Generator, got {type(rng).__name__}")
        x0f = _finite_float(x0, "x0")
        p0 = _finite_float(P0, "P0")
        if p0 < 0.0:
            raise ModelError(f"P0: expected a variance >= 0, got {p0}")
        T = int(n)
        x = np.empty(T)
        x[0] = x0f + np.sqrt(p0) * rng.standard_normal()
        e_r = np.sqrt(self.Q) * rng.standard_normal(T - 1)
        e_m = np.sqrt(self.R) * rng.standard_normal(T)
        for t in range(T - 1):
            x[t + 1] = self.phi * x[t] + self.drive + e_r[t]  # eq. 7
        x_m = x + e_m  # eq. 8
        hist = self.run(x0f, p0, x_m)
        return ScalarSimulation(
            x=x,
            x_m=x_m,
            e_r=e_r,
            e_m=e_m,
            e_p=x - hist.x_p,
            e=x - hist.x_hat,
            history=hist,
        )

    # ------------------------------------------------------------------ models
    def motion_model(self) -> LinearMotion:
        """The same model as a roboloc :class:`LinearMotion` (state (1,), control u = [drive]).

        ``F = [[phi]]``, ``Q = [[Q]]``, ``B = [[1]]``: pass ``u = np.array([self.drive])``.
        """
        return LinearMotion(F_mat=[[self.phi]], Q_mat=[[self.Q]], B_mat=[[1.0]])

    def sensor_model(self) -> LinearSensor:
        """The measurement eq. 8 as a roboloc :class:`LinearSensor` (``H = [[1]]``, ``R``)."""
        return LinearSensor(H_mat=[[1.0]], R_mat=[[self.R]])
