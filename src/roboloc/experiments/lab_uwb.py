"""2-D UWB localisation in the paper's lab with every technique (Sections IV-V).

A robot drives a smooth closed path through the paper's lab (8.692 m x 5.866 m) at 0.3 to
0.7 m/s; four UWB anchors, one in the middle of each wall, give two-way ranges in turn at
10 Hz with a biased Gaussian error (the paper's Fig. 6: normal, not centred at zero). The same
sensor models drive the EKF, UKF, bootstrap particle filter with resampling (SIR), the same
particle filter without resampling (pure SIS, eq. 49-51, to show weight degeneracy) and the
grid filter. The filters use the calibrated bias, so the comparison is about the techniques.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from roboloc.core import Gaussian, StateSpaceModel, Stream
from roboloc.eval.consistency import consistency_summary, nees
from roboloc.filters import (
    ExtendedKalmanFilter,
    Grid,
    GridFilter,
    ParticleFilter,
    UnscentedKalmanFilter,
    run_filter,
)
from roboloc.models.motion import ConstantVelocity, RandomWalk
from roboloc.models.noise import Gaussian1D
from roboloc.models.sensors import UwbRange
from roboloc.rng import SeedLike, spawn

__all__ = ["LAB_ANCHORS", "LAB_SIZE", "LabRun", "LabUwbStudy", "lab_uwb_study"]

Array = NDArray[np.float64]

#: The paper's lab (m) and one anchor in the middle of each wall (x, y).
LAB_SIZE = (8.692, 5.866)
LAB_ANCHORS = np.array(
    [
        [LAB_SIZE[0] / 2, 0.0],
        [LAB_SIZE[0], LAB_SIZE[1] / 2],
        [LAB_SIZE[0] / 2, LAB_SIZE[1]],
        [0.0, LAB_SIZE[1] / 2],
    ]
)


@dataclass(frozen=True, eq=False)
class LabRun:
    """One technique's run: position estimate, covariance and its metrics."""

    name: str
    t: Array
    position: Array
    cov: Array
    rmse_m: float
    nees_mean: float
    nees_in_bounds_frac: float
    runtime_s: float
    ess: Array | None = None


@dataclass(frozen=True, eq=False)
class LabUwbStudy:
    """Truth, ranges and every technique's run."""

    t: Array
    truth: Array
    runs: dict[str, LabRun] = field(default_factory=dict)


def _truth(t: Array) -> tuple[Array, Array]:
    cx, cy = LAB_SIZE[0] / 2, LAB_SIZE[1] / 2
    w1, w2 = 2 * np.pi / 60.0, 2 * np.pi / 40.0
    p = np.stack([cx + 2.8 * np.sin(w1 * t), cy + 1.9 * np.sin(w2 * t)], axis=1)
    v = np.stack([2.8 * w1 * np.cos(w1 * t), 1.9 * w2 * np.cos(w2 * t)], axis=1)
    return p, v


def lab_uwb_study(
    *,
    duration: float = 60.0,
    rate_hz: float = 10.0,
    sigma: float = 0.10,
    bias: float = 0.05,
    n_particles: int = 2000,
    grid_resolution: float = 0.05,
    seed: SeedLike = 0,
) -> LabUwbStudy:
    """Simulate the lab run and filter it with EKF, UKF, PF (SIR), PF (SIS) and grid."""
    rng_meas, rng_pf, rng_sis = spawn(seed, 3)
    t = np.arange(0.0, duration, 1.0 / rate_hz)
    p, v = _truth(t)
    noise = Gaussian1D(sigma=sigma, bias=bias)
    cv = ConstantVelocity(dims=2, accel_psd=0.02)
    sensors4 = {
        f"uwb/{i}": UwbRange(anchor=a, state_dim=4, noise=noise) for i, a in enumerate(LAB_ANCHORS)
    }
    k = np.arange(t.size) % len(LAB_ANCHORS)
    per: dict[str, tuple[Array, Array]] = {}
    for i, (name, s) in enumerate(sensors4.items()):
        sel = k == i
        z = s.sample(np.hstack([p[sel], v[sel]]), rng_meas)
        per[name] = (t[sel], z.reshape(-1, 1))
    stream = Stream.merge(per)
    prior = Gaussian(
        np.array([p[0, 0] + 0.2, p[0, 1] - 0.2, 0.0, 0.0]),
        np.diag([0.3**2, 0.3**2, 0.5**2, 0.5**2]),
    )
    model = StateSpaceModel(cv, sensors4)
    study = LabUwbStudy(t=t, truth=p)
    techniques = {
        "EKF": (ExtendedKalmanFilter(), model, prior, None),
        "UKF": (UnscentedKalmanFilter(alpha=1.0, beta=2.0, kappa=0.0), model, prior, None),
        "PF (SIR)": (
            ParticleFilter(n_particles=n_particles, ess_threshold=0.5),
            model,
            prior,
            rng_pf,
        ),
        "PF (SIS, no resampling)": (
            ParticleFilter(n_particles=n_particles, ess_threshold=0.0),
            model,
            prior,
            rng_sis,
        ),
    }
    rw = RandomWalk(dims=2, sigma_rate=0.7)
    sensors2 = {
        f"uwb/{i}": UwbRange(anchor=a, state_dim=2, noise=noise) for i, a in enumerate(LAB_ANCHORS)
    }
    grid = Grid.regular([0.0, 0.0], list(LAB_SIZE), grid_resolution)
    techniques["Grid (5 cm)"] = (
        GridFilter(grid),
        StateSpaceModel(rw, sensors2),
        Gaussian(prior.mean[:2], prior.cov[:2, :2]),
        None,
    )
    for name, (filt, mdl, pri, rng) in techniques.items():
        start = time.perf_counter()
        res = run_filter(filt, mdl, pri, stream, rng=rng)
        runtime = time.perf_counter() - start
        pos = res.mean[:, :2]
        cov = res.cov[:, :2, :2]
        err = pos - p[: len(res.t)]
        ne = nees(err, cov + 1e-12 * np.eye(2))
        cs = consistency_summary(ne, 2)
        study.runs[name] = LabRun(
            name=name,
            t=res.t,
            position=pos,
            cov=cov,
            rmse_m=float(np.sqrt(np.mean(np.sum(err**2, axis=1)))),
            nees_mean=cs.mean,
            nees_in_bounds_frac=cs.in_bounds_frac,
            runtime_s=runtime,
            ess=res.ess,
        )
    return study
