"""The paper's worked examples as library functions (Sections III and IV).

Each function is a pure function of its parameters and a seed and returns a small result
object of arrays; the demo and the tests call the same functions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from roboloc.filters.fusion import fuse_scalar
from roboloc.filters.scalar import ScalarKalman
from roboloc.rng import SeedLike, as_generator

__all__ = ["FusionStudy", "ScalarKalmanStudy", "fusion_study", "scalar_kalman_study"]

Array = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class ScalarKalmanStudy:
    """Monte Carlo study of the paper's scalar Kalman filter (eq. 18-27, Table I).

    Attributes
    ----------
    filt : ScalarKalman
    K, P, C : (T,) gain and mean-square errors predicted by the recursion (eq. 23, 27, 24)
    mse_p, mse_e : (T,) empirical E[e_p^2(t)] and E[e^2(t)] over the runs
    mse_r, mse_m : float, empirical E[e_r^2] and E[e_m^2] (compare with Q and R)
    n_runs : int
    """

    filt: ScalarKalman
    K: Array
    P: Array
    C: Array
    mse_p: Array
    mse_e: Array
    mse_r: float
    mse_m: float
    n_runs: int


def scalar_kalman_study(
    *,
    speed: float = 1.0,
    dt: float = 0.5,
    sigma_r: float = 0.05,
    sigma_m: float = 0.10,
    P0: float = 0.25,
    n_steps: int = 40,
    n_runs: int = 2000,
    seed: SeedLike = 0,
) -> ScalarKalmanStudy:
    """Run the paper's 1-D example many times and compare the recursion with the errors.

    The robot drives along x at ``speed`` (m/s); a decision step lasts ``dt`` seconds, so the
    known drive per step is ``speed * dt`` and Phi = 1 (see :class:`ScalarKalman`). ``sigma_r``
    is the std of the driving error e_r per step and ``sigma_m`` of the measurement error e_m.
    The recursion's P(t), C(t) (eq. 27, 24) must match the empirical mean-square prediction and
    estimation errors E[e_p^2], E[e^2] (eq. 20).
    """
    rng = as_generator(seed)
    kf = ScalarKalman(phi=1.0, Q=sigma_r**2, R=sigma_m**2, drive=speed * dt)
    sq_p = np.zeros(n_steps)
    sq_e = np.zeros(n_steps)
    sq_r = 0.0
    sq_m = 0.0
    hist = None
    for _ in range(n_runs):
        sim = kf.simulate(0.0, n_steps, rng, P0=P0)
        sq_p += sim.e_p**2
        sq_e += sim.e**2
        sq_r += float(np.mean(sim.e_r**2))
        sq_m += float(np.mean(sim.e_m**2))
        hist = sim.history
    assert hist is not None  # n_runs >= 1 checked by the loop bounds below
    return ScalarKalmanStudy(
        filt=kf,
        K=hist.K,
        P=hist.P,
        C=hist.C,
        mse_p=sq_p / n_runs,
        mse_e=sq_e / n_runs,
        mse_r=sq_r / n_runs,
        mse_m=sq_m / n_runs,
        n_runs=n_runs,
    )


@dataclass(frozen=True, eq=False)
class FusionStudy:
    """Inverse-variance fusion of n equal-variance sources (eq. 6, 13-15).

    Attributes
    ----------
    n : (k,) number of sources
    predicted : (k,) fused variance sigma^2 / n (eq. 14-15)
    empirical : (k,) Monte Carlo variance of the fused estimate
    """

    n: NDArray[np.int64]
    predicted: Array
    empirical: Array


def fusion_study(
    *, sigma: float = 0.1, n_max: int = 8, n_draws: int = 20000, seed: SeedLike = 0
) -> FusionStudy:
    """Fuse 1..n_max independent estimates of one position and measure the variance."""
    rng = as_generator(seed)
    ns = np.arange(1, n_max + 1)
    pred = np.empty(ns.size)
    emp = np.empty(ns.size)
    for i, n in enumerate(ns):
        x = rng.normal(0.0, sigma, size=(n_draws, n))
        fused, var = fuse_scalar(x.T, np.full(n, sigma**2))
        pred[i] = var
        emp[i] = float(np.var(fused))
    return FusionStudy(n=ns, predicted=pred, empirical=emp)
