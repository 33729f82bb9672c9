"""Estimation techniques of the paper, all behind one contract and one run loop.

- fusion of independent Gaussian estimates (eq. 6, 16-17) and the scalar Kalman filter in the
  paper's notation (eq. 18-27);
- the linear Kalman filter, EKF and UKF, and the RTS smoother for all three;
- the grid (histogram) Bayes filter (eq. 38-39);
- importance sampling (eq. 42-46), resampling, and the particle filter (eq. 47-51).

Every filter runs through :func:`run_filter`.
"""

from roboloc.filters.base import BayesFilter, UpdateInfo
from roboloc.filters.ekf import ExtendedKalmanFilter
from roboloc.filters.fusion import (
    fuse_gaussians,
    fuse_scalar,
    fusion_weights,
    kalman_blend_scalar,
    kalman_gain_scalar,
)
from roboloc.filters.grid import Grid, GridBelief, GridFilter
from roboloc.filters.importance import ImportanceResult, importance_sample
from roboloc.filters.kalman import KalmanFilter, kf_predict, kf_update
from roboloc.filters.online import OnlineFilter
from roboloc.filters.particle import LinearGaussianProposal, ParticleFilter, Proposal
from roboloc.filters.resampling import (
    RESAMPLERS,
    Resampler,
    get_resampler,
    multinomial,
    residual,
    stratified,
    systematic,
)
from roboloc.filters.run import gate_thresholds, run_filter
from roboloc.filters.scalar import (
    ScalarKalman,
    ScalarKalmanHistory,
    ScalarSimulation,
    ScalarSteadyState,
)
from roboloc.filters.smoother import SmoothedResult, rts_smooth
from roboloc.filters.ukf import UnscentedKalmanFilter

__all__ = [
    "RESAMPLERS",
    "BayesFilter",
    "ExtendedKalmanFilter",
    "Grid",
    "GridBelief",
    "GridFilter",
    "ImportanceResult",
    "KalmanFilter",
    "LinearGaussianProposal",
    "OnlineFilter",
    "ParticleFilter",
    "Proposal",
    "Resampler",
    "ScalarKalman",
    "ScalarKalmanHistory",
    "ScalarSimulation",
    "ScalarSteadyState",
    "SmoothedResult",
    "UnscentedKalmanFilter",
    "UpdateInfo",
    "fuse_gaussians",
    "fuse_scalar",
    "fusion_weights",
    "gate_thresholds",
    "get_resampler",
    "importance_sample",
    "kalman_blend_scalar",
    "kalman_gain_scalar",
    "kf_predict",
    "kf_update",
    "multinomial",
    "residual",
    "rts_smooth",
    "run_filter",
    "stratified",
    "systematic",
]
