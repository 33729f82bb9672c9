"""Self-navigation on the polar pattern with IMU dead reckoning reset at QR decision points.

The paper's Section VI (Fig. 7-8): the robot navigates the polar pattern of Fig. 4 / 7 (out
and back along radial lines between the centre and the 0.5 m outer circle, a QR code at each
end) while a Kalman filter estimates its trajectory from the IMU, "the IMU was reset between
any two decision (sampling) points", at 1 m/s (Fig. 8 left) and 0.5 m/s (right). This module
simulates that experiment with :func:`roboloc.sim.simulate`, runs the library's
:class:`~roboloc.filters.ExtendedKalmanFilter` over :class:`~roboloc.models.imu.InertialPlanar`
(IMU readings as the control input) through :func:`~roboloc.filters.run_filter`, the one run
loop, on each seed's log (compiled backend when the engine has one for the model), measures
the accumulated dead-reckoning error of every segment just before the next decision-point
fix, and compares speeds under two IMU error models (time-drift dominated and acceleration
dependent) to ask which model property makes "fast movements better for estimation than slow
movements". ``docs/self_navigation.md`` reports the results.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from roboloc.core import Gaussian, StateSpaceModel, Stream
from roboloc.core.lazy import lazy_module
from roboloc.errors import ConfigError, DataError
from roboloc.filters import ExtendedKalmanFilter, run_filter
from roboloc.models.base import LinearSensor
from roboloc.models.imu import InertialPlanar
from roboloc.models.motion import wrap_angle
from roboloc.models.sensors import PositionFix
from roboloc.rng import as_generator
from roboloc.sim.scenario import Scenario, SensorSpec, TrajectorySpec, load_scenario, parse_scenario
from roboloc.sim.simulate import simulate
from roboloc.sim.trajectory import Trajectory

stats = lazy_module("scipy.stats")  # 0.55 s to import: on first use

__all__ = [
    "ACCEL_COMPONENTS",
    "ACCEL_DEPENDENT",
    "FILTERS",
    "PROFILES",
    "RESETS",
    "TIME_DRIFT",
    "ImuErrorModel",
    "QrHeading",
    "SelfNavRun",
    "SelfNavStudy",
    "SpeedComparison",
    "SpeedQuestion",
    "plot_self_navigation",
    "self_navigation_run",
    "self_navigation_scenario",
    "self_navigation_study",
    "speed_question",
    "speed_question_markdown",
]

logger = logging.getLogger(__name__)

Array = NDArray[np.float64]

FILTERS = ("ekf", "reference")
"""Both run the library's :class:`~roboloc.filters.ExtendedKalmanFilter` through
:func:`run_filter`, one seed at a time: ``"ekf"`` with ``backend="auto"`` (the compiled
Gaussian backend when it supports the model, e.g. the IMU-only legs of the decision-point
reset), ``"reference"`` with ``backend="reference"`` (the Python filter step by step; slow).
The two agree to round-off (see the tests)."""

RESETS = ("decision_points", "ekf_updates", "none")
"""``"decision_points"``: the paper's reset at every decision point (the dead reckoning restarts
from the decision point's known state, see :func:`self_navigation_run`); ``"ekf_updates"``: the
same information as Kalman measurement updates (QR position, zero velocity, QR heading); with
an unmodelled accelerometer bias the zero-velocity updates leak into the heading through the
EKF's cross covariances (see :func:`self_navigation_run`); ``"none"``: only the start point
is used, then IMU-only dead reckoning over the whole pattern (for contrast)."""

#: Tag mixed into the seed for the randomness this module adds on top of the simulator
#: (acceleration-dependent IMU errors, QR heading readings); keeps it independent of the
#: simulator's streams, which are children of ``SeedSequence(seed)``.
_EXTRA_STREAM = 0x5E1F


# --------------------------------------------------------------------------------------------
# IMU error models
# --------------------------------------------------------------------------------------------


def _num(value: Any, name: str, *, ge: float | None = 0.0) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name}: expected a number, got {value!r}") from None
    if not math.isfinite(v) or (ge is not None and v < ge):
        raise ConfigError(f"{name}: expected a finite number >= {ge}, got {value!r}")
    return v


def _trip(value: Any, name: str, *, positive: bool = False) -> tuple[float, float, float]:
    a = np.asarray(value, dtype=np.float64)
    if a.ndim == 0:
        a = np.full(3, float(a))
    if a.shape != (3,) or not np.all(np.isfinite(a)) or (positive and np.any(a <= 0)):
        raise ConfigError(
            f"{name}: expected 3 finite values{' > 0' if positive else ''}, got {value!r}"
        )
    return (float(a[0]), float(a[1]), float(a[2]))


@dataclass(frozen=True)
class ImuErrorModel:
    """IMU error model of a self-navigation run: the simulator's :class:`~roboloc.models.imu.Imu`
    terms plus acceleration-dependent terms applied by this module.

    The simulator produces ``scale * f + bias + sigma * N(0, 1)`` per sample. On top of that,
    for the body x / y accelerometer axes (true body acceleration ``a`` per axis, m/s^2):

    1. ``+ accel_prop_sigma * |a| * N(0, 1)``: noise proportional to the acceleration;
    2. a dead zone: a reading with ``|reading| < accel_threshold`` is reported as 0 (the sensor
       does not resolve accelerations below the threshold);
    3. quantisation to multiples of ``accel_quantum``.

    Parameters
    ----------
    name : str
        Label used in tables.
    accel_sigma, gyro_sigma : float
        White noise per sample (m/s^2, rad/s), >= 0; the filter's noise model uses them.
    accel_bias, gyro_bias : 3 floats
        Constant biases (m/s^2, rad/s), body frame; not modelled by the filter.
    accel_scale, gyro_scale : 3 floats
        Scale factors (1 = none), > 0; not modelled by the filter.
    accel_prop_sigma : float
        Acceleration-proportional noise (dimensionless, per sample), >= 0.
    accel_threshold : float
        Dead-zone half width (m/s^2), >= 0.
    accel_quantum : float
        Quantisation step (m/s^2), >= 0 (0: none).
    """

    name: str = "custom"
    accel_sigma: float = 0.05
    gyro_sigma: float = 0.005
    accel_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gyro_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    accel_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    gyro_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    accel_prop_sigma: float = 0.0
    accel_threshold: float = 0.0
    accel_quantum: float = 0.0

    def __post_init__(self) -> None:
        for k in (
            "accel_sigma",
            "gyro_sigma",
            "accel_prop_sigma",
            "accel_threshold",
            "accel_quantum",
        ):
            object.__setattr__(self, k, _num(getattr(self, k), k))
        for k in ("accel_bias", "gyro_bias"):
            object.__setattr__(self, k, _trip(getattr(self, k), k))
        for k in ("accel_scale", "gyro_scale"):
            object.__setattr__(self, k, _trip(getattr(self, k), k, positive=True))

    @classmethod
    def from_scenario(cls, scenario: Scenario, name: str = "scenario") -> ImuErrorModel:
        """The error model of a scenario's ``[sensors.imu]`` table (no extra terms)."""
        spec = _imu_spec(scenario)
        o = spec.options
        keys = ("accel_sigma", "gyro_sigma", "accel_bias", "gyro_bias", "accel_scale", "gyro_scale")
        return cls(name=name, **{k: o[k] for k in keys if k in o})

    @property
    def imu_options(self) -> dict[str, Any]:
        """Keyword arguments of :class:`~roboloc.models.imu.Imu` (the simulator's part)."""
        return {
            "accel_sigma": self.accel_sigma,
            "gyro_sigma": self.gyro_sigma,
            "accel_bias": self.accel_bias,
            "gyro_bias": self.gyro_bias,
            "accel_scale": self.accel_scale,
            "gyro_scale": self.gyro_scale,
            "accel_bias_walk": 0.0,
            "gyro_bias_walk": 0.0,
        }

    @property
    def has_extra(self) -> bool:
        """Whether any acceleration-dependent term is active."""
        return self.accel_prop_sigma > 0 or self.accel_threshold > 0 or self.accel_quantum > 0

    def apply_extra(self, acc_xy: Array, true_xy: Array, rng: np.random.Generator) -> Array:
        """Apply the acceleration-dependent terms to readings ``acc_xy (K, 2)`` (m/s^2) given
        the true body accelerations ``true_xy (K, 2)``; returns a new array."""
        out = np.array(acc_xy, dtype=np.float64)
        noise = rng.standard_normal(out.shape)  # drawn always: stable streams
        if self.accel_prop_sigma > 0:
            out += self.accel_prop_sigma * np.abs(true_xy) * noise
        if self.accel_threshold > 0:
            out[np.abs(out) < self.accel_threshold] = 0.0
        if self.accel_quantum > 0:
            out = np.round(out / self.accel_quantum) * self.accel_quantum
        return out


TIME_DRIFT = ImuErrorModel(
    name="time_drift",
    accel_sigma=0.05,
    gyro_sigma=0.005,
    accel_bias=(0.02, -0.01, 0.0),
    gyro_bias=(0.0, 0.0, 0.001),
)
"""Model (a), drift dominated: examples/paper_lab.toml's IMU (white noise 0.05 m/s^2 and
0.005 rad/s per sample at 100 Hz, accelerometer bias (0.02, -0.01) m/s^2, gyro bias
0.001 rad/s). Its error grows with the time spent between fixes (0.5 b T^2 for the bias)."""

ACCEL_DEPENDENT = ImuErrorModel(
    name="accel_dependent",
    accel_sigma=0.01,
    gyro_sigma=0.005,
    accel_scale=(1.02, 1.02, 1.0),
    accel_prop_sigma=0.05,
    accel_threshold=0.5,
)
"""Model (b), acceleration dependent: a small white floor (0.01 m/s^2), no bias, 2 % scale
factor, noise 5 % of |a| per sample and a 0.5 m/s^2 dead zone (low accelerations are not
resolved). Its error comes from the accelerating phases, not from the elapsed time."""


ACCEL_COMPONENTS = (
    ImuErrorModel("b_scale_only", accel_sigma=0.01, accel_scale=(1.02, 1.02, 1.0)),
    ImuErrorModel("b_prop_noise_only", accel_sigma=0.01, accel_prop_sigma=0.05),
    ImuErrorModel("b_dead_zone_only", accel_sigma=0.01, accel_threshold=0.5),
)
"""The terms of :data:`ACCEL_DEPENDENT` one at a time (same white floor), to attribute a speed
effect to a model property."""


# --------------------------------------------------------------------------------------------
# scenario
# --------------------------------------------------------------------------------------------


def _imu_spec(scenario: Scenario) -> SensorSpec:
    if "imu" not in scenario.sensors or "qr" not in scenario.sensors:
        raise ConfigError(
            f"scenario {scenario.name!r}: self-navigation needs [sensors.imu] and [sensors.qr], "
            f"got sensors {sorted(scenario.sensors)}"
        )
    return scenario.sensors["imu"]


def self_navigation_scenario(
    speed: float = 1.0,
    *,
    imu: ImuErrorModel | None = None,
    qr_sigma: float = 0.002,
    n_rays: int = 8,
    accel: float = 4.0,
    dwell: float = 0.5,
) -> Scenario:
    """The built-in scenario, equal to ``examples/self_navigation.toml`` for the defaults.

    Parameters
    ----------
    speed : float
        Cruise speed (m/s).
    imu : ImuErrorModel, optional
        IMU terms of ``[sensors.imu]``; default :data:`TIME_DRIFT` (the example file's values).
    qr_sigma : float
        QR position-fix standard deviation per axis (m).
    n_rays : int
        Radial lines of the polar pattern (8 in Fig. 7).
    accel : float
        Peak acceleration of the start / stop ramps (m/s^2).
    dwell : float
        Stop at each decision point (s).

    Returns
    -------
    Scenario
    """
    m = TIME_DRIFT if imu is None else imu
    doc = {
        "name": "self_navigation",
        "description": "Polar pattern with IMU + QR decision points (Sec. VI)",
        "dims": 2,
        "tag_height": 0.3,
        "world": {"preset": "paper_lab"},
        "trajectory": {
            "kind": "polar_pattern",
            "speed": float(speed),
            "rate_hz": 100.0,
            "outer_radius": 0.5,
            "n_rays": int(n_rays),
            "accel": float(accel),
            "dwell": float(dwell),
        },
        "reference": {"sigma": 0.0005},
        "sensors": {
            "imu": {
                "rate_hz": 100.0,
                "accel_sigma": m.accel_sigma,
                "gyro_sigma": m.gyro_sigma,
                "accel_bias": list(m.accel_bias),
                "gyro_bias": list(m.gyro_bias),
                "accel_scale": list(m.accel_scale),
                "gyro_scale": list(m.gyro_scale),
            },
            "qr": {"source": "decision_points", "sigma": float(qr_sigma)},
        },
    }
    return parse_scenario(doc, file="<self_navigation>")


def _prepare(
    scenario: Scenario | str | Path | None,
    speed: float,
    imu: ImuErrorModel | None,
    ramp_time: float | None,
) -> tuple[Scenario, ImuErrorModel]:
    if scenario is None:
        sc = self_navigation_scenario(speed)
    elif isinstance(scenario, Scenario):
        sc = scenario
    else:
        sc = load_scenario(scenario)
    spec = _imu_spec(sc)
    qr = sc.sensors["qr"]
    if sc.trajectory.kind != "polar_pattern":
        raise ConfigError(
            f"scenario {sc.name!r}: trajectory.kind: expected 'polar_pattern', got "
            f"{sc.trajectory.kind!r}"
        )
    if sc.duration is not None:
        raise ConfigError(f"scenario {sc.name!r}: duration: expected unset (the whole pattern)")
    if spec.dropout > 0 or qr.dropout > 0:
        raise ConfigError(
            f"scenario {sc.name!r}: sensors.imu / sensors.qr dropout: expected 0 (every IMU "
            f"sample and every decision-point fix), got {spec.dropout}, {qr.dropout}"
        )
    if spec.rate_hz != sc.trajectory.rate_hz or qr.options.get("source") != "decision_points":
        raise ConfigError(
            f"scenario {sc.name!r}: expected the IMU at the trajectory rate "
            f"{sc.trajectory.rate_hz:g} Hz (got {spec.rate_hz:g}) and sensors.qr.source = "
            f"'decision_points' (got {qr.options.get('source')!r})"
        )
    speed = _num(speed, "speed", ge=None)
    if speed <= 0:
        raise ConfigError(f"speed: expected > 0 m/s, got {speed}")
    params = dict(sc.trajectory.params)
    if ramp_time is not None:
        rt = _num(ramp_time, "ramp_time", ge=None)
        if rt <= 0:
            raise ConfigError(f"ramp_time: expected > 0 s, got {ramp_time}")
        params["accel"] = speed * math.pi / (2.0 * rt)
    tspec = TrajectorySpec(sc.trajectory.kind, speed, sc.trajectory.rate_hz, params)
    model = ImuErrorModel.from_scenario(sc) if imu is None else imu
    sensors = dict(sc.sensors)
    sensors["imu"] = dataclasses.replace(spec, options=model.imu_options)
    sc = dataclasses.replace(sc, trajectory=tspec, sensors=sensors)
    return sc, model


# --------------------------------------------------------------------------------------------
# the reset schedule, simulated data
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _Plan:
    """What the robot's navigator knows: its planned trajectory and the decision points."""

    tr: Trajectory
    arrive: NDArray[np.int64]  # (D,) sample of each decision point (D0 = start)
    depart: NDArray[np.int64]  # (D,) last sample standing on it (K - 1 for the last)
    standing: NDArray[np.bool_]  # (K,) on a decision point (arrive <= k <= depart)
    direction: Array  # (S,) x 2, unit direction of segment s (DP s -> DP s + 1)


def _plan(sc: Scenario) -> _Plan:
    tr = sc.trajectory.build(as_generator(0), sc.world, z=0.0)
    K = tr.t.size
    arrive = tr.decision_index
    moving = np.linalg.norm(tr.velocity[:, :2], axis=1) > 0.0
    depart = np.empty_like(arrive)
    for d, a in enumerate(arrive):
        nxt = np.flatnonzero(moving[a:])
        depart[d] = K - 1 if nxt.size == 0 else a + int(nxt[0]) - 1
    standing = np.zeros(K, dtype=bool)
    for a, b in zip(arrive, depart, strict=True):
        standing[a : b + 1] = True
    p = tr.decision_points[:, :2]
    seg = np.diff(p, axis=0)
    direction = seg / np.linalg.norm(seg, axis=1, keepdims=True)
    return _Plan(tr, arrive, depart, standing, direction)


@dataclass(frozen=True, eq=False)
class _Data:
    """Simulated readings of N seeds on one trajectory."""

    t: Array  # (K,)
    u: Array  # (N, K, 3) control (ax, ay, gz)
    qr: Array  # (N, D, 2) QR position fix at each arrival
    heading: Array  # (N, D) QR heading reading at each departure (rad)


def _simulate(
    sc: Scenario, plan: _Plan, model: ImuErrorModel, seeds: Sequence[int], heading_sigma: float
) -> _Data:
    tr = plan.tr
    K = tr.t.size
    D = plan.arrive.size
    N = len(seeds)
    u = np.empty((N, K, 3))
    qr = np.empty((N, D, 2))
    hd = np.empty((N, D))
    true_xy = tr.specific_force[:, :2]
    for i, s in enumerate(seeds):
        log = simulate(sc, int(s))
        imu: pd.DataFrame = log.tables["imu"]
        q: pd.DataFrame = log.tables["qr"]
        if len(imu) != K or len(q) != D:
            raise DataError(
                f"seed {s}: expected {K} IMU rows and {D} QR fixes, got {len(imu)} and {len(q)}"
            )
        g_extra, g_head = np.random.SeedSequence(int(s), spawn_key=(_EXTRA_STREAM,)).spawn(2)
        acc = imu[["ax", "ay"]].to_numpy()
        if model.has_extra:
            acc = model.apply_extra(acc, true_xy, as_generator(g_extra))
        u[i, :, :2] = acc
        u[i, :, 2] = imu["gz"].to_numpy()
        qr[i] = q[["x", "y"]].to_numpy()
        yaw_true = tr.yaw[plan.depart]
        hd[i] = wrap_angle(yaw_true + heading_sigma * as_generator(g_head).standard_normal(D))
    return _Data(t=tr.t, u=u, qr=qr, heading=hd)


# --------------------------------------------------------------------------------------------
# filters
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class QrHeading:
    """Heading read from the QR code the robot stands on: z = yaw + v, v ~ N(0, sigma^2).

    Linear with a wrapped residual (``residual(z, zhat)`` in [-pi, pi)).

    Parameters
    ----------
    sigma : float
        Standard deviation (rad), > 0.
    state_dim : int
        Dimension n of the state; yaw is entry 4 (as :class:`InertialPlanar`).
    """

    sigma: float
    state_dim: int = 5

    @property
    def dim(self) -> int:
        """m = 1."""
        return 1

    @property
    def is_linear(self) -> bool:
        """True."""
        return True

    def h(self, x: Array) -> Array:
        """x[..., 4:5]."""
        return np.array(np.asarray(x, dtype=np.float64)[..., 4:5])

    def H(self, x: Array | None = None) -> Array:
        """e_4^T, shape (1, n)."""
        out = np.zeros((1, self.state_dim))
        out[0, 4] = 1.0
        return out

    def R(self, x: Array | None = None) -> Array:
        """[[sigma^2]] (rad^2)."""
        return np.array([[self.sigma**2]])

    def residual(self, z: Array, zhat: Array) -> Array:
        """wrap(z - zhat)."""
        return np.asarray(wrap_angle(np.asarray(z) - np.asarray(zhat)))

    def logpdf(self, z: Array, x: Array) -> Array:
        """Gaussian log density of the wrapped residual."""
        r = self.residual(np.asarray(z), self.h(x))[..., 0]
        return np.asarray(
            -0.5 * (r / self.sigma) ** 2 - math.log(self.sigma * math.sqrt(2 * math.pi))
        )

    def sample(self, x: Array, rng: np.random.Generator) -> Array:
        """wrap(yaw + N(0, sigma^2))."""
        y = self.h(x)
        return np.asarray(wrap_angle(y + self.sigma * rng.standard_normal(y.shape)))


_H_VEL = np.eye(2, 5, k=2)

#: ``filter`` option -> ``backend`` of :func:`run_filter` (the estimate is the same).
_BACKENDS = {"ekf": "auto", "reference": "reference"}


@dataclass(frozen=True)
class _Settings:
    qr_sigma: float
    heading_sigma: float
    zupt_sigma: float
    prior_sigma: tuple[float, float, float]  # position (m), velocity (m/s), yaw (rad)
    reset: str
    filter_sigma: tuple[float, float] | None = None  # (accel, gyro) per sample


def _prior(plan: _Plan, st: _Settings) -> tuple[Array, Array]:
    tr = plan.tr
    x0 = np.array([tr.position[0, 0], tr.position[0, 1], 0.0, 0.0, tr.yaw[0]])
    sp, sv, sy = st.prior_sigma
    return x0, np.diag([sp**2, sp**2, sv**2, sv**2, sy**2])


def _schedule(
    plan: _Plan, st: _Settings
) -> tuple[NDArray[np.int64], dict[int, int], dict[int, int]]:
    """Where the decision-point information enters.

    Returns (standing (K,) of DP index or -1: samples at which the robot stands on a used
    decision point, arrival to departure; sample -> DP index of the QR position fix (arrivals);
    sample -> DP index of the QR heading reading (departures)). ``reset="none"`` uses DP0 only.
    """
    D = plan.arrive.size
    used = range(1) if st.reset == "none" else range(D)
    standing = np.full(plan.standing.size, -1, dtype=np.int64)
    for d in used:
        standing[plan.arrive[d] : plan.depart[d] + 1] = d
    qr = {int(plan.arrive[d]): d for d in used}
    head = {int(plan.depart[d]): d for d in used if d < D - 1}
    return standing, qr, head


def _reset_translation(x: Array, P: Array, qr: Array, st: _Settings) -> tuple[Array, Array]:
    """The belief with p := QR fix, v := 0, covariance diag(qr^2, qr^2, zupt^2, zupt^2) and no
    correlation with the heading (the robot stands on the code); the heading is kept."""
    x, P = x.copy(), P.copy()
    x[:2] = qr
    x[2:4] = 0.0
    P[:4, :] = 0.0
    P[:, :4] = 0.0
    P[0, 0] = P[1, 1] = st.qr_sigma**2
    P[2, 2] = P[3, 3] = st.zupt_sigma**2
    return x, P


def _reset_heading(x: Array, P: Array, yaw: float, st: _Settings) -> tuple[Array, Array]:
    """The belief with yaw := the QR heading reading, variance heading_sigma^2, uncorrelated."""
    x, P = x.copy(), P.copy()
    x[4] = yaw
    P[4, :] = 0.0
    P[:, 4] = 0.0
    P[4, 4] = st.heading_sigma**2
    return x, P


@dataclass(frozen=True, eq=False)
class _Estimate:
    """One seed's estimate: filtered means (K, 5) and variances (K, 5), and the predicted
    means (D, 5) and covariances (D, 5, 5) at every arrival (before the fix)."""

    mean: Array
    var: Array
    xp: Array
    Pp: Array


def _with_updates(
    plan: _Plan, data: _Data, i: int, motion: InertialPlanar, st: _Settings, backend: str
) -> _Estimate:
    """``reset="ekf_updates"``: one :func:`run_filter` over the seed's whole log (IMU as the
    control input; QR position at the arrivals, zero velocity while standing and QR heading at
    the departures as sensors)."""
    standing, qr, head = _schedule(plan, st)
    t = data.t
    x0, P0 = _prior(plan, st)
    model = StateSpaceModel(
        motion,
        sensors={
            "qr": PositionFix(state_dim=5, dims=2, sigma=st.qr_sigma),
            "zupt": LinearSensor(_H_VEL, st.zupt_sigma**2 * np.eye(2)),
            "qr_heading": QrHeading(st.heading_sigma),
        },
        controls=frozenset({"imu"}),
    )
    kq = np.array(sorted(qr), dtype=np.int64)
    kh = np.array(sorted(head), dtype=np.int64)
    kz = np.flatnonzero(standing >= 0)
    stream = Stream.merge(
        {
            "qr": (t[kq], data.qr[i, [qr[int(k)] for k in kq]]),
            "zupt": (t[kz], np.zeros((kz.size, 2))),
            "qr_heading": (t[kh], data.heading[i, [head[int(k)] for k in kh], None]),
            "imu": (t, data.u[i]),
        }
    )
    res = run_filter(
        ExtendedKalmanFilter(), model, Gaussian(x0, P0), stream, t0=float(t[0]), backend=backend
    )
    return _Estimate(
        res.mean,
        np.diagonal(res.cov, axis1=-2, axis2=-1),
        res.mean_pred[plan.arrive],
        res.cov_pred[plan.arrive],
    )


def _with_resets(
    plan: _Plan, data: _Data, i: int, motion: InertialPlanar, st: _Settings, backend: str
) -> _Estimate:
    """The hard reset (``"decision_points"``, or ``"none"``: DP0 only) through the engine.

    The log is cut at the departures (where the heading is reset, so the belief is known
    entirely) and every leg runs through one :func:`run_filter`: the EKF over the IMU readings
    as control input, no measurements, from the departure belief, i.e. IMU-only dead reckoning
    to the next used arrival, whose prediction is the segment's error, and on through the
    standing time to the next departure (the first leg starts from the prior at DP0). While
    the robot stands on a decision point the translation reset holds at every sample: p = the
    QR fix, v = 0, with fixed, uncorrelated covariance (:func:`_reset_translation`); those
    entries of the estimate are the reset's. The heading keeps integrating the gyro, and its
    prediction does not depend on p or v (f_yaw = yaw + gz dt, F_yaw = e_yaw^T,
    Q_yaw,yaw = var_gz dt), so the leg's heading is the reset filter's heading.
    """
    K, D = data.t.size, plan.arrive.size
    used = 1 if st.reset == "none" else D
    # leg d ends at the departure from DP d (standing on it from its arrival); without resets
    # after DP0 ("none") one more leg runs from there to the end of the log
    legs: list[tuple[int, int | None]] = [(int(plan.depart[d]), d) for d in range(used)]
    if used < D:
        legs.append((K - 1, None))
    stream = Stream.merge({"imu": (data.t, data.u[i])})  # one IMU row per sample
    model = StateSpaceModel(motion, sensors={}, controls=frozenset({"imu"}))
    ekf = ExtendedKalmanFilter()
    mean = np.empty((K, 5))
    var = np.empty((K, 5))
    xp = np.full((D, 5), np.nan)
    Pp = np.full((D, 5, 5), np.nan)
    x, P = _prior(plan, st)  # the belief at sample 0, the arrival at DP0
    xp[0], Pp[0] = x, P
    a = 0
    for b, d in legs:
        res = run_filter(
            ekf, model, Gaussian(x, P), stream[a : b + 1], t0=float(data.t[a]), backend=backend
        )
        mean[a : b + 1] = res.mean
        var[a : b + 1] = np.diagonal(res.cov, axis1=-2, axis2=-1)
        for dd in range(1, D):  # the predictions at the arrivals on this leg
            k = int(plan.arrive[dd])
            if a < k <= b:
                xp[dd], Pp[dd] = res.mean_pred[k - a], res.cov_pred[k - a]
        if d is None:
            break
        lo = int(plan.arrive[d])  # standing on DP d, lo .. b: the translation reset holds
        x, P = _reset_translation(res.mean[-1], res.cov[-1], data.qr[i, d], st)
        mean[lo : b + 1, :4] = x[:4]
        var[lo : b + 1, :4] = np.diag(P)[:4]
        if d < D - 1:  # departure: the heading is reset too; the next leg starts here
            x, P = _reset_heading(x, P, float(data.heading[i, d]), st)
            mean[b], var[b] = x, np.diag(P)
        a = b
    return _Estimate(mean, var, xp, Pp)


def _estimate(
    plan: _Plan, data: _Data, motion: InertialPlanar, st: _Settings, backend: str
) -> tuple[Array, Array, Array, Array]:
    """Every seed through the engine. Returns filtered means (N, K, 5), filtered variances
    (N, K, 5), and the predicted means (N, D, 5) and covariances (N, D, 5, 5) at every arrival
    (before the fix)."""
    one = _with_updates if st.reset == "ekf_updates" else _with_resets
    runs = [one(plan, data, i, motion, st, backend) for i in range(data.u.shape[0])]
    return (
        np.stack([r.mean for r in runs]),
        np.stack([r.var for r in runs]),
        np.stack([r.xp for r in runs]),
        np.stack([r.Pp for r in runs]),
    )


# --------------------------------------------------------------------------------------------
# results
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class SelfNavRun:
    """One self-navigation run (paper Section VI, one panel of Fig. 8).

    S = D - 1 segments; segment s runs from decision point s to s + 1, and its error is taken
    from the prediction at the arrival at decision point s + 1, just before the QR fix.

    Attributes
    ----------
    speed : float
        Cruise speed (m/s).
    seed : int
        Simulation seed.
    t : ndarray (K,)
        Sample times (s).
    planned : ndarray (K, 2)
        Planned (= true, noise-free) position (m).
    planned_yaw : ndarray (K,)
        Planned heading (rad).
    estimated : ndarray (K, 2)
        Filtered position (m).
    estimated_yaw : ndarray (K,)
        Filtered heading (rad).
    estimated_std : ndarray (K, 2)
        Filtered position standard deviations (m).
    decision_times : ndarray (D,)
        Arrival at each decision point (s); D0 is the start.
    decision_points : ndarray (D, 2)
        Planned decision points (m).
    dp_estimate : ndarray (S, 2)
        Predicted position at each arrival, before the fix (m).
    dp_error : ndarray (S, 2)
        dp_estimate minus the true position (m), world frame.
    error : ndarray (S,)
        |dp_error| (m).
    along, cross : ndarray (S,)
        dp_error along the segment direction and to its left (m).
    heading : ndarray (S,)
        Heading error at each arrival, wrap(estimated - true) (rad).
    seg_time : ndarray (S,)
        IMU-only time of each segment: departure from DP s to arrival at DP s + 1 (s).
    pred_cov : ndarray (S, 5, 5)
        Predicted state covariance at each arrival (the filter's own error prediction).
    nees : ndarray (S,)
        Position NEES dp_error' P_pos^-1 dp_error (chi-square, 2 dof, if consistent).
    filter : str
    reset : str
    """

    speed: float
    seed: int
    t: Array
    planned: Array
    planned_yaw: Array
    estimated: Array
    estimated_yaw: Array
    estimated_std: Array
    decision_times: Array
    decision_points: Array
    dp_estimate: Array
    dp_error: Array
    error: Array
    along: Array
    cross: Array
    heading: Array
    seg_time: Array
    pred_cov: Array
    nees: Array
    filter: str
    reset: str


@dataclass(frozen=True, eq=False)
class _Batch:
    plan: _Plan
    seeds: tuple[int, ...]
    mean: Array
    var: Array
    dp_estimate: Array  # (N, S, 2)
    dp_error: Array  # (N, S, 2)
    along: Array  # (N, S)
    cross: Array
    heading: Array
    seg_time: Array  # (S,)
    pred_cov: Array  # (N, S, 5, 5)
    nees: Array  # (N, S)


def _settings(
    qr_sigma: float | None,
    heading_sigma: float,
    zupt_sigma: float,
    prior_sigma: Sequence[float],
    reset: str,
    sc: Scenario,
    filter_sigma: Sequence[float] | None = None,
) -> _Settings:
    if reset not in RESETS:
        raise ConfigError(f"reset: expected one of {list(RESETS)}, got {reset!r}")
    qs = float(sc.sensors["qr"].options["sigma"]) if qr_sigma is None else qr_sigma
    ps = tuple(_num(v, "prior_sigma") for v in prior_sigma)
    if len(ps) != 3:
        raise ConfigError(f"prior_sigma: expected 3 values (m, m/s, rad), got {prior_sigma!r}")
    vals = {"qr_sigma": qs, "heading_sigma": heading_sigma, "zupt_sigma": zupt_sigma}
    for k, v in vals.items():
        if _num(v, k) <= 0:
            raise ConfigError(f"{k}: expected > 0, got {v}")
    fs = None
    if filter_sigma is not None:
        fs = tuple(_num(v, "filter_sigma") for v in filter_sigma)
        if len(fs) != 2:
            raise ConfigError(f"filter_sigma: expected (accel, gyro) sigmas, got {filter_sigma!r}")
    return _Settings(float(qs), float(heading_sigma), float(zupt_sigma), ps, reset, fs)  # type: ignore[arg-type]


def _run_batch(
    sc: Scenario, model: ImuErrorModel, seeds: Sequence[int], filt: str, st: _Settings
) -> _Batch:
    if filt not in FILTERS:
        raise ConfigError(f"filter: expected one of {list(FILTERS)}, got {filt!r}")
    plan = _plan(sc)
    data = _simulate(sc, plan, model, seeds, st.heading_sigma)
    sa, sg = (model.accel_sigma, model.gyro_sigma) if st.filter_sigma is None else st.filter_sigma
    if sa <= 0.0 or sg <= 0.0:
        raise ConfigError(
            f"filter_sigma: the filter needs accelerometer and gyro noise > 0, got ({sa}, {sg}); "
            "for a noise-free IMU pass the noise the filter should assume, e.g. (0.05, 0.005)"
        )
    motion = InertialPlanar(sa, sg, sc.sensors["imu"].rate_hz)
    mean, var, xp, Pp = _estimate(plan, data, motion, st, _BACKENDS[filt])
    tr = plan.tr
    a = plan.arrive[1:]
    truth = tr.position[a, :2]
    est = xp[:, 1:, :2]
    err = est - truth
    u = plan.direction
    along = np.einsum("nsi,si->ns", err, u)
    cross = u[:, 0] * err[..., 1] - u[:, 1] * err[..., 0]
    heading = wrap_angle(xp[:, 1:, 4] - tr.yaw[a])
    seg_time = tr.t[a] - tr.t[plan.depart[:-1]]
    Pc = Pp[:, 1:]
    sol = np.linalg.solve(Pc[..., :2, :2], err[..., None])[..., 0]
    nees = np.einsum("nsi,nsi->ns", err, sol)
    return _Batch(
        plan,
        tuple(int(s) for s in seeds),
        mean,
        var,
        est,
        err,
        along,
        cross,
        heading,
        seg_time,
        Pc,
        nees,
    )


def _as_run(b: _Batch, i: int, speed: float, filt: str, reset: str) -> SelfNavRun:
    tr = b.plan.tr
    return SelfNavRun(
        speed=float(speed),
        seed=b.seeds[i],
        t=tr.t,
        planned=tr.position[:, :2],
        planned_yaw=tr.yaw,
        estimated=b.mean[i, :, :2],
        estimated_yaw=b.mean[i, :, 4],
        estimated_std=np.sqrt(b.var[i, :, :2]),
        decision_times=tr.decision_times,
        decision_points=tr.decision_points[:, :2],
        dp_estimate=b.dp_estimate[i],
        dp_error=b.dp_error[i],
        error=np.linalg.norm(b.dp_error[i], axis=1),
        along=b.along[i],
        cross=b.cross[i],
        heading=b.heading[i],
        seg_time=b.seg_time,
        pred_cov=b.pred_cov[i],
        nees=b.nees[i],
        filter=filt,
        reset=reset,
    )


def self_navigation_run(
    speed: float,
    seed: int,
    *,
    scenario: Scenario | str | Path | None = None,
    imu: ImuErrorModel | None = None,
    ramp_time: float | None = None,
    filter: str = "ekf",
    reset: str = "decision_points",
    qr_sigma: float | None = None,
    heading_sigma: float = 0.005,
    zupt_sigma: float = 1e-4,
    prior_sigma: Sequence[float] = (0.05, 0.01, 0.05),
    filter_sigma: Sequence[float] | None = None,
) -> SelfNavRun:
    """Simulate and estimate one self-navigation run of the polar pattern (Sec. VI, Fig. 8).

    The robot drives the polar pattern (centre -> outer circle -> centre along each radial
    line, stopping at a QR code at each end) at ``speed``; the simulator
    (:func:`roboloc.sim.simulate`) produces the IMU readings (with the error model's bias,
    scale and white noise; the acceleration-dependent terms of :class:`ImuErrorModel` are
    applied here) and one QR position fix per decision point. The library's EKF over
    :class:`~roboloc.models.imu.InertialPlanar` (state [x, y, vx, vy, yaw], the IMU reading
    as control input, zero-order hold), run by :func:`run_filter`, estimates the trajectory.

    The reset ("the IMU was reset between any two decision points"), as implemented: the
    robot stands on a decision point from its arrival to the last sample before it sets off
    (the dwell and the turn in place). During that time its velocity is known to be zero and
    its position is the QR code's fix, so the filter state is *reset* (not updated) at every
    standing sample: p := the QR reading taken at the arrival (simulator's QR table,
    covariance ``qr_sigma^2 I``), v := 0 (``zupt_sigma^2 I``), correlations with the heading
    removed; the heading keeps integrating the gyro through the turn. At the departure the
    heading is reset to the QR code's orientation read in the robot's new heading
    (``heading_sigma``; the simulator's QR table has no heading, so this reading is drawn
    here from a stream derived from ``seed``). Each segment's dead reckoning therefore restarts
    from the decision point's known state and, between decision points, only the IMU is used:
    the EKF only predicts. The log is therefore run as legs, one :func:`run_filter` from
    each departure's known belief to the next departure (see :func:`_with_resets`). The
    segment error is the prediction at the next arrival, just before the reset: the
    accumulated IMU-only error of one segment over its IMU-only time
    T = t_arrival - t_departure (the driving time of one 0.5 m ray).

    ``reset="ekf_updates"`` feeds the same information as Kalman updates instead (QR position
    at the arrival, zero-velocity updates while standing, QR heading at the departure), in one
    :func:`run_filter` over the seed's whole log. With
    an unmodelled accelerometer bias the zero-velocity updates then pull the heading through
    the EKF's velocity-heading cross covariance (mean heading error at the arrivals about
    11 mrad with :data:`TIME_DRIFT`, against 4 mrad with the hard reset): the filter explains
    part of the bias as a heading error. With the paper-like bias this happens to lower the
    cross-track error, but the heading estimate is wrong, so the default is the hard reset
    of the paper's wording. ``reset="none"`` uses only the start point.

    Parameters
    ----------
    speed : float
        Cruise speed (m/s); overrides the scenario's.
    seed : int
        Simulation seed (>= 0); the same seed gives identical numbers.
    scenario : Scenario, str, Path, optional
        A scenario (e.g. ``examples/self_navigation.toml``) with a ``polar_pattern``
        trajectory, ``[sensors.imu]`` and ``[sensors.qr]`` (``source = "decision_points"``);
        default :func:`self_navigation_scenario`.
    imu : ImuErrorModel, optional
        Replaces the scenario's IMU errors; default: the scenario's ``[sensors.imu]``.
    ramp_time : float, optional
        Duration of the start / stop ramps (s): peak acceleration ``speed pi / (2 ramp_time)``,
        so the acceleration scales with the speed. Default: the scenario's fixed peak
        acceleration (``trajectory.accel``, 4 m/s^2).
    filter : {"ekf", "reference"}
        See :data:`FILTERS`.
    reset : {"decision_points", "ekf_updates", "none"}
        See :data:`RESETS`.
    qr_sigma : float, optional
        Filter's QR position sigma (m); default the scenario's ``sensors.qr.sigma``.
    heading_sigma : float
        QR heading reading sigma (rad), simulated and assumed by the filter.
    zupt_sigma : float
        Zero-velocity pseudo-measurement sigma (m/s).
    prior_sigma : 3 floats
        Prior at the start point: position (m), velocity (m/s), heading (rad) sigmas.
    filter_sigma : (float, float), optional
        Accelerometer (m/s^2) and gyro (rad/s) white noise per sample assumed by the filter;
        default the error model's ``accel_sigma``, ``gyro_sigma`` (the filter knows the white
        noise, not the bias, scale or acceleration-dependent terms). Must be > 0.

    Returns
    -------
    SelfNavRun
    """
    sc, model = _prepare(scenario, speed, imu, ramp_time)
    st = _settings(qr_sigma, heading_sigma, zupt_sigma, prior_sigma, reset, sc, filter_sigma)
    b = _run_batch(sc, model, [int(seed)], filter, st)
    return _as_run(b, 0, sc.trajectory.speed, filter, reset)


# --------------------------------------------------------------------------------------------
# Monte Carlo study
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SpeedComparison:
    """Two-sample comparison of the per-run mean decision-point error between two speeds.

    Attributes
    ----------
    speed_a, speed_b : float
        Speeds (m/s).
    diff : float
        mean(a) - mean(b) (m); negative: speed a has the smaller error.
    welch_t, welch_df, welch_p : float
        Welch's t statistic, its degrees of freedom and two-sided p-value.
    perm_p : float
        Two-sided permutation-test p-value of the difference of means.
    n_perm : int
        Number of random permutations.
    """

    speed_a: float
    speed_b: float
    diff: float
    welch_t: float
    welch_df: float
    welch_p: float
    perm_p: float
    n_perm: int


@dataclass(frozen=True, eq=False)
class SelfNavStudy:
    """Decision-point errors over seeds at several speeds (paper Sec. VI, Fig. 8).

    P speeds, N seeds, S segments. The unit of the per-speed statistics is the run: a run's
    mean error over its S decision points (errors within a run share the IMU bias).

    Attributes
    ----------
    speeds : ndarray (P,)
        Speeds (m/s).
    run_seeds : ndarray (P, N) of int
        Simulation seed of every run (independent across speeds).
    imu : ImuErrorModel
    ramp_time : float or None
        Ramp duration (s), or None for the scenario's fixed peak acceleration.
    reset, filter : str
    seg_time : ndarray (P, S)
        IMU-only time of each segment (s).
    error, along, cross, heading : ndarray (P, N, S)
        Error norm (m), along / cross track (m) and heading error (rad) at each decision point.
    pred_var_along : ndarray (P, N, S)
        Filter-predicted variance of the along-track error (m^2).
    nees : ndarray (P, N, S)
        Position NEES at each arrival.
    dp_mean : ndarray (P, S)
        Mean error at each decision point over the seeds (m).
    dp_ci_t, dp_ci_boot : ndarray (P, S, 2)
        95 % t and percentile-bootstrap confidence intervals of dp_mean (m).
    run_mean : ndarray (P, N)
        Mean error of each run (m).
    mean, rms : ndarray (P,)
        Mean of run_mean and RMS over all decision-point errors (m).
    ci_t, ci_boot : ndarray (P, 2)
        95 % confidence intervals of ``mean`` (m).
    along_mean : ndarray (P,)
        Mean along-track error (m).
    along_closed_form : ndarray (P,)
        0.5 b_x T^2 averaged over the segments (m): the along-track error of the model's
        forward accelerometer bias b_x over the IMU-only time T.
    comparisons : tuple of SpeedComparison
        Every speed against ``speeds[0]``.
    examples : dict float -> SelfNavRun
        The first seed's run at each speed (for Fig. 8 style plots).
    """

    speeds: Array
    run_seeds: NDArray[np.int64]
    imu: ImuErrorModel
    ramp_time: float | None
    reset: str
    filter: str
    seg_time: Array
    error: Array
    along: Array
    cross: Array
    heading: Array
    pred_var_along: Array
    nees: Array
    dp_mean: Array
    dp_ci_t: Array
    dp_ci_boot: Array
    run_mean: Array
    mean: Array
    rms: Array
    ci_t: Array
    ci_boot: Array
    along_mean: Array
    along_closed_form: Array
    comparisons: tuple[SpeedComparison, ...]
    examples: dict[float, SelfNavRun] = field(default_factory=dict)

    @property
    def n_seeds(self) -> int:
        """N."""
        return int(self.run_seeds.shape[1])


def _ci_t(x: Array, level: float = 0.95) -> Array:
    """t-based CI of the mean along axis 0: (..., 2)."""
    n = x.shape[0]
    m = x.mean(axis=0)
    se = x.std(axis=0, ddof=1) / math.sqrt(n)
    h = float(stats.t.ppf(0.5 + level / 2, n - 1)) * se
    return np.stack([m - h, m + h], axis=-1)


def _ci_boot(x: Array, rng: np.random.Generator, n_boot: int = 2000, level: float = 0.95) -> Array:
    """Percentile-bootstrap CI of the mean along axis 0: (..., 2)."""
    n = x.shape[0]
    idx = rng.integers(0, n, size=(n_boot, n))
    means = x[idx].mean(axis=1)  # (B, ...)
    lo, hi = np.quantile(means, [0.5 - level / 2, 0.5 + level / 2], axis=0)
    return np.stack([lo, hi], axis=-1)


def _permutation_p(a: Array, b: Array, rng: np.random.Generator, n_perm: int) -> float:
    """Two-sided permutation p-value of mean(a) - mean(b) (with the +1 correction)."""
    pooled = np.concatenate([a, b])
    obs = abs(a.mean() - b.mean())
    keys = rng.random((n_perm, pooled.size))
    perm = pooled[np.argsort(keys, axis=1)]
    d = np.abs(perm[:, : a.size].mean(axis=1) - perm[:, a.size :].mean(axis=1))
    return float((1 + np.count_nonzero(d >= obs - 1e-15)) / (n_perm + 1))


def self_navigation_study(
    speeds: Sequence[float] = (1.0, 0.5),
    n_seeds: int = 30,
    seed: int = 0,
    *,
    scenario: Scenario | str | Path | None = None,
    imu: ImuErrorModel | None = None,
    ramp_time: float | None = None,
    filter: str = "ekf",
    reset: str = "decision_points",
    n_boot: int = 2000,
    n_perm: int = 10000,
    **settings: Any,
) -> SelfNavStudy:
    """Decision-point errors at each speed over ``n_seeds`` runs, with CIs and speed tests.

    Parameters
    ----------
    speeds : sequence of float
        Cruise speeds (m/s); the paper: 1.0 and 0.5.
    n_seeds : int
        Runs per speed (>= 2; the paper's question is asked with >= 30).
    seed : int
        Master seed: the run seeds (independent across speeds), bootstrap and permutations
        derive from it; the same seed gives identical numbers.
    scenario, imu, ramp_time, filter, reset :
        As :func:`self_navigation_run`.
    n_boot : int
        Bootstrap resamples.
    n_perm : int
        Random permutations of the permutation test.
    **settings :
        ``qr_sigma``, ``heading_sigma``, ``zupt_sigma``, ``prior_sigma``, ``filter_sigma`` of
        :func:`self_navigation_run`.

    Returns
    -------
    SelfNavStudy
    """
    sp = np.asarray([_num(s, "speeds") for s in speeds], dtype=np.float64)
    if sp.size < 1 or np.any(sp <= 0):
        raise ConfigError(f"speeds: expected speeds > 0 m/s, got {list(speeds)}")
    if isinstance(n_seeds, bool) or int(n_seeds) < 2:
        raise ConfigError(f"n_seeds: expected an integer >= 2, got {n_seeds!r}")
    known = {"qr_sigma", "heading_sigma", "zupt_sigma", "prior_sigma", "filter_sigma"}
    unknown = sorted(set(settings) - known)
    if unknown:
        raise ConfigError(f"{unknown[0]}: unknown setting; expected one of {sorted(known)}")
    N = int(n_seeds)
    P = sp.size
    as_generator(seed)  # validates the seed
    ss = np.random.SeedSequence(int(seed))
    run_seeds = ss.generate_state(P * N, dtype=np.uint32).astype(np.int64).reshape(P, N)
    g_stats = as_generator(np.random.SeedSequence(int(seed), spawn_key=(_EXTRA_STREAM, 1)))
    fields: dict[str, list[Array]] = {
        k: [] for k in ("seg_time", "error", "along", "cross", "heading", "pvar", "nees")
    }
    examples: dict[float, SelfNavRun] = {}
    model: ImuErrorModel | None = None
    for p, v in enumerate(sp):
        sc, model = _prepare(scenario, float(v), imu, ramp_time)
        st = _settings(
            settings.get("qr_sigma"),
            settings.get("heading_sigma", 0.005),
            settings.get("zupt_sigma", 1e-4),
            settings.get("prior_sigma", (0.05, 0.01, 0.05)),
            reset,
            sc,
            settings.get("filter_sigma"),
        )
        b = _run_batch(sc, model, run_seeds[p].tolist(), filter, st)
        u = b.plan.direction
        pv = np.einsum("si,nsij,sj->ns", u, b.pred_cov[..., :2, :2], u)
        fields["seg_time"].append(b.seg_time)
        fields["error"].append(np.linalg.norm(b.dp_error, axis=-1))
        fields["along"].append(b.along)
        fields["cross"].append(b.cross)
        fields["heading"].append(b.heading)
        fields["pvar"].append(pv)
        fields["nees"].append(b.nees)
        examples[float(v)] = _as_run(b, 0, float(v), filter, reset)
        logger.info("speed %.2f m/s: %d runs", v, N)
    if model is None:  # pragma: no cover - speeds is non-empty (checked above)
        raise ConfigError("speeds: expected at least one speed")
    seg_time = np.stack(fields["seg_time"])
    error = np.stack(fields["error"])
    dp_mean = error.mean(axis=1)
    dp_ci_t = np.stack([_ci_t(error[p]) for p in range(P)])
    dp_ci_boot = np.stack([_ci_boot(error[p], g_stats, n_boot) for p in range(P)])
    run_mean = error.mean(axis=2)
    ci_t = np.stack([_ci_t(run_mean[p]) for p in range(P)])
    ci_boot = np.stack([_ci_boot(run_mean[p], g_stats, n_boot) for p in range(P)])
    along = np.stack(fields["along"])
    comps = []
    for p in range(1, P):
        a, c = run_mean[0], run_mean[p]
        w = stats.ttest_ind(a, c, equal_var=False)
        va, vc = a.var(ddof=1) / a.size, c.var(ddof=1) / c.size
        df = (va + vc) ** 2 / (va**2 / (a.size - 1) + vc**2 / (c.size - 1))
        comps.append(
            SpeedComparison(
                speed_a=float(sp[0]),
                speed_b=float(sp[p]),
                diff=float(a.mean() - c.mean()),
                welch_t=float(w.statistic),
                welch_df=float(df),
                welch_p=float(w.pvalue),
                perm_p=_permutation_p(a, c, g_stats, int(n_perm)),
                n_perm=int(n_perm),
            )
        )
    bx = model.accel_bias[0]
    return SelfNavStudy(
        speeds=sp,
        run_seeds=run_seeds,
        imu=model,
        ramp_time=ramp_time,
        reset=reset,
        filter=filter,
        seg_time=seg_time,
        error=error,
        along=along,
        cross=np.stack(fields["cross"]),
        heading=np.stack(fields["heading"]),
        pred_var_along=np.stack(fields["pvar"]),
        nees=np.stack(fields["nees"]),
        dp_mean=dp_mean,
        dp_ci_t=dp_ci_t,
        dp_ci_boot=dp_ci_boot,
        run_mean=run_mean,
        mean=run_mean.mean(axis=1),
        rms=np.sqrt(np.mean(error**2, axis=(1, 2))),
        ci_t=ci_t,
        ci_boot=ci_boot,
        along_mean=along.mean(axis=(1, 2)),
        along_closed_form=np.mean(0.5 * bx * seg_time**2, axis=1),
        comparisons=tuple(comps),
        examples=examples,
    )


# --------------------------------------------------------------------------------------------
# the speed question
# --------------------------------------------------------------------------------------------

#: Acceleration profiles of the speed question: the scenario's fixed peak acceleration
#: (4 m/s^2 at every speed) and a fixed 0.4 s ramp (peak acceleration proportional to speed).
PROFILES: dict[str, float | None] = {"fixed_peak_accel": None, "fixed_ramp_time": 0.4}


@dataclass(frozen=True, eq=False)
class SpeedQuestion:
    """Self-navigation studies for every (IMU error model, acceleration profile) pair.

    Attributes
    ----------
    studies : dict (model name, profile name) -> SelfNavStudy
    profiles : dict profile name -> ramp time (s) or None
    """

    studies: dict[tuple[str, str], SelfNavStudy]
    profiles: dict[str, float | None]


def speed_question(
    speeds: Sequence[float] = (1.0, 0.5),
    n_seeds: int = 30,
    seed: int = 0,
    *,
    models: Sequence[ImuErrorModel] = (TIME_DRIFT, ACCEL_DEPENDENT, *ACCEL_COMPONENTS),
    profiles: Mapping[str, float | None] | None = None,
    **kwargs: Any,
) -> SpeedQuestion:
    """Is fast motion better for estimation (paper Sec. VI)? Run the study per error model.

    Each model (default: :data:`TIME_DRIFT`, :data:`ACCEL_DEPENDENT` and its terms one at a
    time, :data:`ACCEL_COMPONENTS`) is run with each acceleration profile of ``profiles``
    (default :data:`PROFILES`), all with the same master ``seed``. About 20 s with the
    defaults on an idle machine.

    Returns
    -------
    SpeedQuestion
    """
    prof = dict(PROFILES if profiles is None else profiles)
    out: dict[tuple[str, str], SelfNavStudy] = {}
    for m in models:
        for pname, rt in prof.items():
            out[(m.name, pname)] = self_navigation_study(
                speeds, n_seeds, seed, imu=m, ramp_time=rt, **kwargs
            )
    return SpeedQuestion(out, prof)


def _mm(x: float) -> str:
    return f"{1000 * x:.2f}"


def speed_question_markdown(sq: SpeedQuestion) -> str:
    """Markdown tables of a :class:`SpeedQuestion` (the generated part of
    ``docs/self_navigation.md``)."""
    lines = [
        "| IMU model | accel. profile | speed (m/s) | IMU-only T (s) | peak accel (m/s^2) "
        "| mean error (mm) | 95 % CI t | 95 % CI bootstrap | RMS (mm) | along mean (mm) "
        "| 0.5 b T^2 (mm) | mean abs heading error (mrad) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for (mname, pname), s in sq.studies.items():
        for p, v in enumerate(s.speeds):
            ex = s.examples[float(v)]
            dv = np.gradient(np.linalg.norm(np.gradient(ex.planned, ex.t, axis=0), axis=1), ex.t)
            lines.append(
                f"| {mname} | {pname} | {v:.2f} | {s.seg_time[p].mean():.3f} "
                f"| {np.max(np.abs(dv)):.2f} | {_mm(s.mean[p])} "
                f"| [{_mm(s.ci_t[p, 0])}, {_mm(s.ci_t[p, 1])}] "
                f"| [{_mm(s.ci_boot[p, 0])}, {_mm(s.ci_boot[p, 1])}] | {_mm(s.rms[p])} "
                f"| {_mm(s.along_mean[p])} "
                f"| {_mm(s.along_closed_form[p]) if s.imu.accel_bias[0] else '-'} "
                f"| {1000 * np.abs(s.heading[p]).mean():.2f} |"
            )
    lines += [
        "",
        "| IMU model | accel. profile | comparison | mean diff (mm) | Welch t | df | Welch p "
        "| permutation p | faster better? |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for (mname, pname), s in sq.studies.items():
        for c in s.comparisons:
            fast_first = c.speed_a > c.speed_b
            better = (c.diff < 0) == fast_first
            sig = c.welch_p < 0.05 and c.perm_p < 0.05
            verdict = (
                ("yes" if better else "no, slower better") if sig else "no significant difference"
            )
            lines.append(
                f"| {mname} | {pname} | {c.speed_a:.2f} - {c.speed_b:.2f} m/s | {_mm(c.diff)} "
                f"| {c.welch_t:.2f} | {c.welch_df:.1f} | {c.welch_p:.2g} | {c.perm_p:.2g} "
                f"| {verdict} |"
            )
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------------
# figures
# --------------------------------------------------------------------------------------------


def plot_self_navigation(
    study: SelfNavStudy, out_dir: str | Path, *, prefix: str = ""
) -> list[Path]:
    """Fig. 8 style figures of a study, written as PNG files into ``out_dir``.

    1. ``{prefix}self_nav_trajectories.png``: planned vs estimated trajectory (first seed) at
       each speed, side by side, with the estimate just before each fix marked;
    2. ``{prefix}self_nav_error_vs_speed.png``: mean decision-point error vs speed with the
       95 % t and bootstrap CIs, and the error at each decision point per speed.

    Returns
    -------
    list of Path
        The files written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    P = study.speeds.size
    fig, axes = plt.subplots(1, P, figsize=(4.6 * P, 4.4), squeeze=False)
    for ax, v in zip(axes[0], study.speeds, strict=True):
        r = study.examples[float(v)]
        ax.plot(r.planned[:, 0], r.planned[:, 1], "k-", lw=2.0, label="planned (ideal)")
        ax.plot(r.estimated[:, 0], r.estimated[:, 1], "C3-", lw=0.9, label="estimated (EKF)")
        ax.plot(r.dp_estimate[:, 0], r.dp_estimate[:, 1], "C3o", ms=3, label="before QR fix")
        ax.plot(
            r.decision_points[:, 0],
            r.decision_points[:, 1],
            "ks",
            ms=5,
            mfc="none",
            label="QR decision points",
        )
        ax.set_aspect("equal")
        ax.set_title(f"{v:g} m/s (seed {r.seed}), mean error {1000 * r.error.mean():.1f} mm")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7, loc="lower left")
    fig.suptitle(f"Self-navigation on the polar pattern, IMU model '{study.imu.name}'")
    fig.tight_layout()
    p1 = out / f"{prefix}self_nav_trajectories.png"
    fig.savefig(p1, dpi=120)
    plt.close(fig)

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    m = 1000 * study.mean
    for ci, off, lab in (
        (study.ci_t, -0.01, "95 % CI (t)"),
        (study.ci_boot, 0.01, "95 % CI (bootstrap)"),
    ):
        a1.errorbar(
            study.speeds + off,
            m,
            yerr=[m - 1000 * ci[:, 0], 1000 * ci[:, 1] - m],
            fmt="o",
            capsize=4,
            label=lab,
        )
    a1.set_xlabel("speed (m/s)")
    a1.set_ylabel("mean decision-point error (mm)")
    a1.set_title(f"{study.n_seeds} runs per speed")
    a1.legend(fontsize=8)
    a1.grid(alpha=0.3)
    S = study.dp_mean.shape[1]
    for p, v in enumerate(study.speeds):
        mm = 1000 * study.dp_mean[p]
        a2.errorbar(
            np.arange(1, S + 1) + 0.1 * p,
            mm,
            yerr=[mm - 1000 * study.dp_ci_t[p, :, 0], 1000 * study.dp_ci_t[p, :, 1] - mm],
            fmt="o-",
            ms=3,
            capsize=2,
            label=f"{v:g} m/s",
        )
    a2.set_xlabel("decision point")
    a2.set_ylabel("error just before the fix (mm)")
    a2.legend(fontsize=8)
    a2.grid(alpha=0.3)
    fig.tight_layout()
    p2 = out / f"{prefix}self_nav_error_vs_speed.png"
    fig.savefig(p2, dpi=120)
    plt.close(fig)
    return [p1, p2]
