"""Ground-truth robot trajectories for the simulator, sampled on one uniform clock.

Every generator returns a :class:`Trajectory`: time ``t (K,)`` on the grid ``k / rate``,
position, velocity and acceleration ``(K, 3)`` in the world frame (x east, y north, z up), yaw
and yaw rate, and what an ideal body-mounted IMU measures: the specific force
``f_b = R(yaw)^T (a + g e_z)`` (so a robot at rest reads ``(0, 0, +g)``) and the angular rate
``(0, 0, yaw_rate)`` in the body frame (x forward, y left, z up; the robot stays level).

Motions are built from segments with smooth speed profiles (raised-cosine acceleration ramps,
so acceleration is continuous and the IMU has something to measure, paper Section VI: "fast
movements are better for estimation ... when there is a distinct acceleration"):

- :func:`straight_line` -- the process-error protocol of Fig. 2 (constant speed along a line).
- :func:`polar_pattern` -- Fig. 4 / 7: out and back along ``n_rays`` radial lines of a circle
  of radius 0.5 m, stopping and turning in place at each decision point (QR code).
- :func:`waypoints` -- stop-and-turn through a list of points.
- :func:`smooth_random` -- a smooth random closed curve inside a box, at constant cruise speed.

Stops are aligned to the sampling grid, so each decision point is reached exactly at a sample
(``decision_times`` are grid times and the sampled position equals the planned point).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.integrate import cumulative_simpson

from roboloc.core.validate import wrap_angle as _wrap
from roboloc.errors import ConfigError, ShapeError

__all__ = [
    "GRAVITY",
    "SpeedProfile",
    "Trajectory",
    "polar_pattern",
    "smooth_random",
    "straight_line",
    "waypoints",
]

logger = logging.getLogger(__name__)

Array = NDArray[np.float64]

GRAVITY = 9.80665
"""Standard gravity (m/s^2) used for the specific force."""


def _pos(x: float, name: str, *, allow_zero: bool = False) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise ConfigError(f"{name}: expected a number, got {x!r}") from None
    if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise ConfigError(f"{name}: expected a number {'>=' if allow_zero else '>'} 0, got {x!r}")
    return v


def _point3(p: ArrayLike, name: str, z: float = 0.0) -> Array:
    a = np.asarray(p, dtype=np.float64)
    if a.ndim != 1 or a.shape[0] not in (2, 3):
        raise ShapeError(f"{name}: expected a point of length 2 or 3, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ConfigError(f"{name}: expected finite coordinates, got {a.tolist()}")
    return a if a.shape[0] == 3 else np.array([a[0], a[1], z])


@dataclass(frozen=True)
class SpeedProfile:
    """Rest-to-rest motion over a distance ``D`` with raised-cosine acceleration ramps.

    Accelerating phase (duration ``Ta``): ``v = vp (1 - cos(pi t / Ta)) / 2``, peak
    acceleration ``a_max = vp pi / (2 Ta)``; then cruise at ``vp``; then the mirror image.
    If ``D`` is too short to reach ``v_max`` the peak speed is lowered to
    ``vp = sqrt(2 a_max D / pi)`` (no cruise). Works for lengths (m) and angles (rad) alike.

    Parameters
    ----------
    distance : float
        D >= 0 (m or rad).
    v_max : float
        Cruise speed (m/s or rad/s), > 0.
    a_max : float
        Peak acceleration (m/s^2 or rad/s^2), > 0.
    """

    distance: float
    v_max: float
    a_max: float
    vp: float = field(init=False)
    ta: float = field(init=False)
    tc: float = field(init=False)

    def __post_init__(self) -> None:
        D = float(self.distance)
        vp = min(self.v_max, math.sqrt(2.0 * self.a_max * D / math.pi)) if D > 0 else 0.0
        ta = vp * math.pi / (2.0 * self.a_max)
        tc = (D - vp * ta) / vp if vp > 0 else 0.0
        object.__setattr__(self, "vp", vp)
        object.__setattr__(self, "ta", ta)
        object.__setattr__(self, "tc", max(tc, 0.0))

    @property
    def duration(self) -> float:
        """Total time 2 Ta + Tc (s)."""
        return 2.0 * self.ta + self.tc

    @property
    def reaches_speed(self) -> bool:
        """Whether the cruise speed ``v_max`` is reached."""
        return self.vp >= self.v_max * (1 - 1e-12)

    def __call__(self, tau: ArrayLike) -> tuple[Array, Array, Array]:
        """Distance, speed and acceleration at times ``tau`` (s) since the start (clamped)."""
        tau = np.clip(np.asarray(tau, dtype=np.float64), 0.0, self.duration)
        D, vp, ta, tc = float(self.distance), self.vp, self.ta, self.tc
        if vp == 0.0:
            z = np.zeros_like(tau)
            return z + D, z, z

        def ramp(t: Array) -> tuple[Array, Array, Array]:
            w = math.pi / ta
            return (
                0.5 * vp * (t - np.sin(w * t) / w),
                0.5 * vp * (1.0 - np.cos(w * t)),
                0.5 * vp * w * np.sin(w * t),
            )

        s = np.empty_like(tau)
        v = np.empty_like(tau)
        a = np.empty_like(tau)
        p1 = tau < ta
        p3 = tau > ta + tc
        p2 = ~p1 & ~p3
        s[p1], v[p1], a[p1] = ramp(tau[p1])
        s[p2] = 0.5 * vp * ta + vp * (tau[p2] - ta)
        v[p2] = vp
        a[p2] = 0.0
        s3, v3, a3 = ramp(self.duration - tau[p3])
        s[p3], v[p3], a[p3] = D - s3, v3, -a3
        return s, v, a


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A sampled ground-truth trajectory.

    Attributes
    ----------
    t : ndarray, shape (K,)
        Sample times ``k / rate`` (s), starting at 0.
    position, velocity, acceleration : ndarray, shape (K, 3)
        World-frame position (m), velocity (m/s), acceleration (m/s^2).
    yaw : ndarray, shape (K,)
        Heading (rad) from the x axis, wrapped to [-pi, pi).
    yaw_rate : ndarray, shape (K,)
        d yaw / dt (rad/s).
    specific_force : ndarray, shape (K, 3)
        Body-frame specific force ``R(yaw)^T (a + g e_z)`` (m/s^2): an ideal accelerometer.
    angular_rate : ndarray, shape (K, 3)
        Body-frame angular rate ``(0, 0, yaw_rate)`` (rad/s): an ideal gyroscope.
    decision_times : ndarray, shape (D,)
        Times (s, on the grid) at which the robot is at a decision point.
    decision_points : ndarray, shape (D, 3)
        The planned decision points (m).
    speed : float
        Configured cruise speed (m/s).
    kind : str
        Generator name.
    rate : float
        Sampling rate (Hz); ``t = arange(K) / rate``.
    """

    t: Array
    position: Array
    velocity: Array
    acceleration: Array
    yaw: Array
    yaw_rate: Array
    specific_force: Array
    angular_rate: Array
    decision_times: Array
    decision_points: Array
    speed: float
    kind: str

    rate: float = 100.0

    @property
    def dt(self) -> float:
        """Sample interval 1 / rate (s)."""
        return 1.0 / self.rate

    @property
    def duration(self) -> float:
        """Last sample time (s)."""
        return float(self.t[-1])

    @property
    def decision_index(self) -> NDArray[np.int64]:
        """Sample index of each decision time, shape (D,)."""
        return np.rint(self.decision_times / self.dt).astype(np.int64)

    def clip(self, duration: float) -> Trajectory:
        """Truncate to ``duration`` s, or extend by holding the final state at rest."""
        dt = self.dt
        n = round(float(duration) / dt) + 1
        K = self.t.size
        if n <= K:
            idx = np.arange(n)
        else:
            if np.linalg.norm(self.velocity[-1]) > 1e-9 or abs(self.yaw_rate[-1]) > 1e-9:
                raise ConfigError(
                    f"duration: the trajectory ends in motion at {self.duration} s; cannot "
                    f"extend it to {duration} s"
                )
            idx = np.minimum(np.arange(n), K - 1)
        keep = self.decision_times <= (n - 1) * dt + 1e-9
        return Trajectory(
            t=np.arange(n) / self.rate,
            position=self.position[idx],
            velocity=self.velocity[idx],
            acceleration=self.acceleration[idx],
            yaw=self.yaw[idx],
            yaw_rate=self.yaw_rate[idx],
            specific_force=self.specific_force[idx],
            angular_rate=self.angular_rate[idx],
            decision_times=self.decision_times[keep],
            decision_points=self.decision_points[keep],
            speed=self.speed,
            kind=self.kind,
            rate=self.rate,
        )


def _finish(
    t: Array,
    pos: Array,
    vel: Array,
    acc: Array,
    yaw: Array,
    yaw_rate: Array,
    decision_idx: Sequence[int],
    decision_pts: Sequence[Array],
    speed: float,
    kind: str,
    rate: float,
) -> Trajectory:
    c, s = np.cos(yaw), np.sin(yaw)
    fw = acc + np.array([0.0, 0.0, GRAVITY])
    fb = np.stack([c * fw[:, 0] + s * fw[:, 1], -s * fw[:, 0] + c * fw[:, 1], fw[:, 2]], axis=1)
    om = np.zeros_like(pos)
    om[:, 2] = yaw_rate
    di = np.asarray(decision_idx, dtype=np.int64)
    return Trajectory(
        t=t,
        position=pos,
        velocity=vel,
        acceleration=acc,
        yaw=_wrap(yaw),
        yaw_rate=yaw_rate,
        specific_force=fb,
        angular_rate=om,
        decision_times=di / rate,
        decision_points=np.asarray(decision_pts, dtype=np.float64).reshape(-1, 3),
        speed=float(speed),
        kind=kind,
        rate=float(rate),
    )


class _Plan:
    """Stop-and-go segments on a grid of step ``1 / rate``; each segment starts on the grid."""

    def __init__(self, start: Array, yaw0: float, rate: float) -> None:
        self.rate = rate
        self.dt = 1.0 / rate
        self.p = start.copy()
        self.yaw = float(yaw0)
        self.step = 0
        self.segs: list[tuple[int, int, str, tuple]] = []  # (n0, n, kind, params)
        self.decision_idx: list[int] = [0]
        self.decision_pts: list[Array] = [start.copy()]

    def _steps(self, duration: float) -> int:
        return math.ceil(duration * self.rate - 1e-9)

    def move(self, p1: Array, speed: float, accel: float) -> None:
        d = p1 - self.p
        L = float(np.linalg.norm(d))
        if L < 1e-12:
            return
        prof = SpeedProfile(L, speed, accel)
        if not prof.reaches_speed:
            logger.info(
                "segment of %.3f m too short to reach %.3f m/s at %.3f m/s^2; peak %.3f m/s",
                L,
                speed,
                accel,
                prof.vp,
            )
        n = self._steps(prof.duration)
        self.segs.append((self.step, n, "move", (self.p.copy(), d / L, prof, self.yaw, p1.copy())))
        self.step += n
        self.p = p1.copy()

    def turn(self, yaw1: float, rate: float, accel: float) -> None:
        dyaw = float(_wrap(np.asarray(yaw1 - self.yaw)))
        if abs(dyaw) < 1e-12:
            return
        if abs(abs(dyaw) - np.pi) < 1e-12:
            dyaw = np.pi
        prof = SpeedProfile(abs(dyaw), rate, accel)
        n = self._steps(prof.duration)
        self.segs.append(
            (self.step, n, "turn", (self.p.copy(), self.yaw, math.copysign(1, dyaw), prof))
        )
        self.step += n
        self.yaw = self.yaw + dyaw

    def hold(self, duration: float) -> None:
        n = self._steps(duration)
        if n > 0:
            self.segs.append((self.step, n, "hold", (self.p.copy(), self.yaw)))
            self.step += n

    def decide(self) -> None:
        self.decision_idx.append(self.step)
        self.decision_pts.append(self.p.copy())

    def build(self, speed: float, kind: str) -> Trajectory:
        K = self.step + 1
        t = np.arange(K) / self.rate
        pos = np.empty((K, 3))
        vel = np.zeros((K, 3))
        acc = np.zeros((K, 3))
        yaw = np.empty(K)
        yr = np.zeros(K)
        pos[-1], yaw[-1] = self.p, self.yaw
        for n0, n, kind_, prm in self.segs:
            sl = slice(n0, n0 + n)
            tau = np.arange(n) / self.rate
            if kind_ == "move":
                p0, u, prof, y0, p1 = prm
                s, v, a = prof(tau)
                pos[sl] = p0 + s[:, None] * u
                at_end = tau >= prof.duration
                pos[sl][at_end] = p1
                vel[sl] = v[:, None] * u
                acc[sl] = a[:, None] * u
                yaw[sl] = y0
            elif kind_ == "turn":
                p0, y0, sgn, prof = prm
                s, v, _ = prof(tau)
                pos[sl] = p0
                yaw[sl] = y0 + sgn * s
                yr[sl] = sgn * v
            else:
                p0, y0 = prm
                pos[sl] = p0
                yaw[sl] = y0
        return _finish(
            t, pos, vel, acc, yaw, yr, self.decision_idx, self.decision_pts, speed, kind, self.rate
        )


def _heading(d: Array, current: float) -> float:
    if float(np.hypot(d[0], d[1])) < 1e-12:
        return current
    return math.atan2(d[1], d[0])


def straight_line(
    start: ArrayLike,
    heading: float,
    speed: float,
    length: float | None = None,
    duration: float | None = None,
    rate: float = 100.0,
    *,
    accel: float = 2.0,
) -> Trajectory:
    """Drive straight from rest to rest (process-error protocol, paper Section V-A, Fig. 2).

    Parameters
    ----------
    start : array_like, shape (2,) or (3,)
        Start point (m); z defaults to 0.
    heading : float
        Direction of travel (rad from the x axis).
    speed : float
        Cruise speed (m/s), > 0 (the paper: 0.5 to 1.2 m/s).
    length : float, optional
        Distance driven (m). Exactly one of ``length`` and ``duration``.
    duration : float, optional
        Time from start to stop (s); the length is then ``speed * (duration - Ta)`` with the
        ramp time ``Ta = speed pi / (2 accel)``.
    rate : float
        Sampling rate (Hz).
    accel : float
        Peak acceleration of the start / stop ramps (m/s^2).

    Returns
    -------
    Trajectory
        Decision points: start and end.
    """
    speed = _pos(speed, "speed")
    rate = _pos(rate, "rate")
    accel = _pos(accel, "accel")
    if (length is None) == (duration is None):
        raise ConfigError("straight_line: give exactly one of length (m) and duration (s)")
    if length is None:
        ta = speed * math.pi / (2.0 * accel)
        dur = _pos(duration, "duration")  # type: ignore[arg-type]
        if dur < 2.0 * ta:
            raise ConfigError(
                f"duration: expected >= {2 * ta:.6g} s (two ramps to {speed} m/s at {accel} "
                f"m/s^2), got {dur}"
            )
        length = speed * (dur - ta)
    L = _pos(length, "length")
    p0 = _point3(start, "start")
    u = np.array([math.cos(heading), math.sin(heading), 0.0])
    plan = _Plan(p0, heading, rate)
    plan.move(p0 + L * u, speed, accel)
    plan.decide()
    return plan.build(speed, "straight_line")


def polar_pattern(
    center: ArrayLike,
    outer_radius: float = 0.5,
    n_rays: int = 8,
    speed: float = 1.0,
    rate: float = 100.0,
    *,
    accel: float = 4.0,
    turn_rate: float = math.pi / 2,
    turn_accel: float = math.pi,
    dwell: float = 0.5,
    n_laps: int = 1,
    start_angle: float = 0.0,
) -> Trajectory:
    """The polar pattern of Fig. 4 / 7: out and back along radial lines.

    From the centre the robot turns to ray ``k`` (angle ``start_angle + 2 pi k / n_rays``),
    drives ``outer_radius`` to the outer circle, stops (decision point, QR code), turns in
    place by 180 deg, drives back to the centre, stops (decision point) and turns to the next
    ray. Each stop lasts ``dwell`` seconds.

    Parameters
    ----------
    center : array_like, shape (2,) or (3,)
        Pattern centre (m).
    outer_radius : float
        Radius of the outer circle (m); the paper uses 0.5 m.
    n_rays : int
        Number of radial lines (>= 1).
    speed : float
        Cruise speed (m/s). With the default ``accel`` 4 m/s^2 speeds up to ~1.1 m/s are
        reached on a 0.5 m ray; faster runs peak lower (logged).
    rate : float
        Sampling rate (Hz).
    accel : float
        Peak linear acceleration (m/s^2).
    turn_rate, turn_accel : float
        Peak yaw rate (rad/s) and yaw acceleration (rad/s^2) of the turns in place.
    dwell : float
        Stop duration at each decision point (s), >= 0.
    n_laps : int
        Number of times the whole pattern is driven.
    start_angle : float
        Angle of the first ray (rad).

    Returns
    -------
    Trajectory
        Decision points: the centre at t = 0, then alternately outer point and centre.
    """
    outer_radius = _pos(outer_radius, "outer_radius")
    if int(n_rays) < 1 or int(n_laps) < 1:
        raise ConfigError(f"n_rays, n_laps: expected >= 1, got {n_rays}, {n_laps}")
    speed, rate, accel = _pos(speed, "speed"), _pos(rate, "rate"), _pos(accel, "accel")
    turn_rate, turn_accel = _pos(turn_rate, "turn_rate"), _pos(turn_accel, "turn_accel")
    dwell = _pos(dwell, "dwell", allow_zero=True)
    c = _point3(center, "center")
    plan = _Plan(c, start_angle, rate)
    plan.hold(dwell)
    for _ in range(int(n_laps)):
        for k in range(int(n_rays)):
            ang = start_angle + 2.0 * math.pi * k / int(n_rays)
            plan.turn(ang, turn_rate, turn_accel)
            plan.move(
                c + outer_radius * np.array([math.cos(ang), math.sin(ang), 0.0]), speed, accel
            )
            plan.decide()
            plan.hold(dwell)
            plan.turn(ang + math.pi, turn_rate, turn_accel)
            plan.move(c, speed, accel)
            plan.decide()
            plan.hold(dwell)
    return plan.build(speed, "polar_pattern")


def waypoints(
    points: ArrayLike,
    speed: float,
    rate: float = 100.0,
    *,
    accel: float = 2.0,
    turn_rate: float = math.pi / 2,
    turn_accel: float = math.pi,
    dwell: float = 0.0,
    z: float = 0.0,
) -> Trajectory:
    """Stop-and-turn through ``points``: straight legs, turning in place at each waypoint.

    Parameters
    ----------
    points : array_like, shape (P, 2) or (P, 3)
        Waypoints (m), P >= 2; 2-D points get height ``z``. A purely vertical leg (same x, y)
        models a lift: the heading is kept.
    speed : float
        Cruise speed (m/s).
    rate : float
        Sampling rate (Hz).
    accel : float
        Peak linear acceleration (m/s^2).
    turn_rate, turn_accel : float
        Peak yaw rate (rad/s) and yaw acceleration (rad/s^2).
    dwell : float
        Stop at each waypoint (s).
    z : float
        Height (m) of 2-D points.

    Returns
    -------
    Trajectory
        Decision points: the waypoints.
    """
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[0] < 2 or P.shape[1] not in (2, 3):
        raise ShapeError(f"points: expected shape (P >= 2, 2 or 3), got {P.shape}")
    if not np.all(np.isfinite(P)):
        raise ConfigError("points: expected finite coordinates")
    if P.shape[1] == 2:
        P = np.column_stack([P, np.full(P.shape[0], float(z))])
    speed, rate, accel = _pos(speed, "speed"), _pos(rate, "rate"), _pos(accel, "accel")
    turn_rate, turn_accel = _pos(turn_rate, "turn_rate"), _pos(turn_accel, "turn_accel")
    dwell = _pos(dwell, "dwell", allow_zero=True)
    plan = _Plan(P[0], _heading(P[1] - P[0], 0.0), rate)
    plan.hold(dwell)
    for p in P[1:]:
        plan.turn(_heading(p - plan.p, plan.yaw), turn_rate, turn_accel)
        plan.move(p, speed, accel)
        plan.decide()
        plan.hold(dwell)
    return plan.build(speed, "waypoints")


def smooth_random(
    bounds: ArrayLike,
    duration: float,
    speed: float,
    rate: float,
    rng: np.random.Generator,
    *,
    accel: float = 2.0,
    margin: float = 0.3,
    n_harmonics: int = 3,
    z: float = 0.0,
    min_turn_radius: float = 0.5,
    max_attempts: int = 200,
) -> Trajectory:
    """A smooth random closed curve inside ``bounds``, driven at constant cruise speed.

    The curve is ``r(u) = c + S f(u)`` with ``f`` a random Fourier series of ``n_harmonics``
    harmonics (amplitudes ~ 1 / k^2), scaled per axis to stay ``margin`` inside the bounds and
    redrawn until its radius of curvature is at least ``min_turn_radius`` everywhere. The
    robot starts and ends at rest (raised-cosine ramps), travels along the curve by arc length
    at ``speed`` and heads along the tangent; the curve is re-traversed if the path is longer
    than one loop.

    Parameters
    ----------
    bounds : array_like, shape (2, 2)
        ``[[x_min, y_min], [x_max, y_max]]`` (m).
    duration : float
        Time from start to stop (s).
    speed : float
        Cruise speed (m/s).
    rate : float
        Sampling rate (Hz).
    rng : numpy.random.Generator
        Source of the random curve.
    accel : float
        Peak acceleration of the start / stop ramps (m/s^2).
    margin : float
        Clearance to the bounds (m).
    n_harmonics : int
        Number of Fourier harmonics (>= 1).
    z : float
        Height (m).
    min_turn_radius : float
        Smallest radius of curvature allowed (m); curves are redrawn from ``rng`` until it
        holds (at most ``max_attempts`` draws, then :class:`ConfigError`).
    max_attempts : int
        Number of draws before giving up.

    Returns
    -------
    Trajectory
        Decision points: start and stop.
    """
    B = np.asarray(bounds, dtype=np.float64)
    if B.shape != (2, 2):
        raise ShapeError(f"bounds: expected [[x_min, y_min], [x_max, y_max]], got shape {B.shape}")
    half = 0.5 * (B[1] - B[0]) - float(margin)
    if np.any(half <= 0):
        raise ConfigError(f"bounds: too small for margin {margin} m, got {B.tolist()}")
    speed, rate, accel = _pos(speed, "speed"), _pos(rate, "rate"), _pos(accel, "accel")
    duration = _pos(duration, "duration")
    if not isinstance(rng, np.random.Generator):
        raise ConfigError(f"rng: expected a numpy Generator, got {type(rng).__name__}")
    H = int(n_harmonics)
    if H < 1:
        raise ConfigError(f"n_harmonics: expected >= 1, got {n_harmonics}")
    k = np.arange(1, H + 1, dtype=np.float64)
    w = 2.0 * np.pi * k
    c = 0.5 * (B[0] + B[1])
    ug = np.linspace(0.0, 1.0, 20001)
    kappa_max = 1.0 / _pos(min_turn_radius, "min_turn_radius")

    def derivs(coef: Array, u: Array) -> tuple[Array, Array, Array]:
        ph = np.outer(u, w)  # (N, H)
        cs, sn = np.cos(ph), np.sin(ph)
        f = cs @ coef[0] + sn @ coef[1]
        f1 = (-sn * w) @ coef[0] + (cs * w) @ coef[1]
        f2 = (-cs * w**2) @ coef[0] + (-sn * w**2) @ coef[1]
        return f, f1, f2

    for _attempt in range(max_attempts):
        coef = rng.standard_normal((2, H, 2)) / (k**2)[None, :, None]  # (cos/sin, k, axis)
        fg, f1g, f2g = derivs(coef, ug)
        coef = coef * (half / np.max(np.abs(fg), axis=0))[None, None, :]
        f1g, f2g = f1g * half / np.max(np.abs(fg), axis=0), f2g * half / np.max(np.abs(fg), axis=0)
        n1g = np.linalg.norm(f1g, axis=1)
        kappa = np.abs(f1g[:, 0] * f2g[:, 1] - f1g[:, 1] * f2g[:, 0]) / np.maximum(n1g, 1e-300) ** 3
        if float(np.max(kappa)) <= kappa_max:
            break
    else:
        raise ConfigError(
            f"smooth_random: no curve with turn radius >= {min_turn_radius} m found in "
            f"{max_attempts} draws inside bounds {B.tolist()}; lower min_turn_radius or widen "
            "the bounds"
        )

    def curve(u: Array) -> tuple[Array, Array, Array]:
        f, f1, f2 = derivs(coef, u)
        return c + f, f1, f2

    _, r1g, _ = curve(ug)
    S = cumulative_simpson(np.linalg.norm(r1g, axis=1), x=ug, initial=0.0)
    perimeter = float(S[-1])
    ta = speed * math.pi / (2.0 * accel)
    if duration < 2.0 * ta:
        raise ConfigError(f"duration: expected >= {2 * ta:.6g} s for the ramps, got {duration}")
    prof = SpeedProfile(speed * (duration - ta), speed, accel)
    K = math.ceil(prof.duration * rate - 1e-9) + 1
    t = np.arange(K) / rate
    s, v, a = prof(t)
    loops = np.floor(s / perimeter)
    u = loops + np.interp(s - loops * perimeter, S, ug)
    r, r1, r2 = curve(u)
    n1 = np.linalg.norm(r1, axis=1)
    ud = v / n1
    udd = a / n1 - v * np.einsum("ij,ij->i", r1, r2) / n1**3 * ud
    pos = np.column_stack([r, np.full(K, float(z))])
    vel = np.column_stack([r1 * ud[:, None], np.zeros(K)])
    acc = np.column_stack([r2 * (ud**2)[:, None] + r1 * udd[:, None], np.zeros(K)])
    yaw = np.arctan2(r1[:, 1], r1[:, 0])
    yr = (r1[:, 0] * r2[:, 1] - r1[:, 1] * r2[:, 0]) / n1**2 * ud
    return _finish(
        t, pos, vel, acc, yaw, yr, [0, K - 1], [pos[0], pos[-1]], speed, "smooth_random", rate
    )
