"""The true generative model of a simulated log, as data (``truth_model.json``).

:func:`truth_model_dict` describes what the simulator actually did, so that a performance bound
can be computed from the log's own generative model and never from an estimator's settings
(issue 10, "honest yardsticks"). The file holds:

``model``
    A stored model in the run-model format of :mod:`roboloc.io.modelspec` (one format serves
    both): the bound's motion model, every position sensor with its TRUE noise family (named
    as ``roboloc run`` names them: ``uwb_range/A1``, ``uwb_tdoa/A1-A2``, ``qr``, ``rssi/B1``,
    ``baro``) and the prior. The trajectory of a scenario is a planned, deterministic path
    (``smooth_random`` draws one path, then drives it), so there is no white-noise motion
    process to copy: the motion model is a constant-velocity model whose acceleration PSD is
    the maximum-likelihood fit to the true path at the fastest position-sensor interval
    (labelled ``"fitted"`` in ``motion``). The prior is the simulator's ignorance of the start:
    a Gaussian with the variance of a uniform distribution over the floor plan (and, in 3-D,
    from the floor to the highest anchor); velocity mean 0 with standard deviation 0.01 m/s
    when the path starts at rest (every planned path does), else the cruise speed.
``motion``
    The trajectory generator, that the path is deterministic, the fitted PSD and its interval.
``sensors``
    Every configured sensor (also IMU, odometry, wheels, which the bound's state cannot hold):
    rate, dropout probability, noise family per role, the random NLOS extra-path family, and for
    UWB per anchor: the sensor bias, and which anchor-epochs are NLOS (time intervals on the
    sensor's schedule, with the obstacles' constant extra path on each interval).
``nlos``
    How an NLOS error arises: on a blocked link ``e = noise + obstacle_bias + b``,
    ``b ~ sensors.<kind>.nlos`` (Gamma); TDOA: the difference of the two links' extras.
``reference``
    The reference system's N(0, sigma^2) error on ``truth.csv`` (``truth_clean.csv`` is exact).

What :mod:`roboloc.io.modelspec` cannot hold (a per-anchor NLOS process, the schedule of NLOS
epochs) lives in the ``sensors`` / ``nlos`` sections.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from roboloc.core.belief import Gaussian
from roboloc.core.model import StateSpaceModel
from roboloc.io.modelspec import model_to_dict
from roboloc.models.motion import ConstantVelocity
from roboloc.models.sensors import Barometer, PositionFix, Rssi, UwbRange, UwbTdoa
from roboloc.sim.scenario import Scenario, SensorSpec
from roboloc.sim.trajectory import Trajectory

__all__ = [
    "BOUND_SENSOR_KINDS",
    "TRUTH_FILE",
    "TRUTH_FORMAT",
    "fit_accel_psd",
    "range_scale_of",
    "truth_model_dict",
]

TRUTH_FILE = "truth_model.json"
"""Name of the true-model file in a simulated log folder."""

TRUTH_FORMAT = "roboloc.truth/1"
"""Value of ``format`` in ``truth_model.json``."""

BOUND_SENSOR_KINDS = ("uwb_range", "uwb_tdoa", "qr", "rssi", "baro")
"""Sensor kinds the bound's position-velocity state can hold (the others need a heading or are
controls; they are described in ``sensors`` but left out of ``model``)."""

_PSD_FLOOR = 1e-9
"""Smallest fitted acceleration PSD (m^2/s^3): keeps Q positive definite on a straight line."""

_REST_SIGMA = 0.01
"""Prior velocity standard deviation (m/s) when the path starts from standstill (all planned
paths do; the estimators' prior mean 0 is then right, and a bound that ignored it would be
beaten)."""

_PLACE_SIGMA = 0.01
"""Prior heading standard deviation (rad) when the scenario fixes the start heading (a straight
line's ``heading``, the polar pattern's start angle, the first leg of a waypoint list): the
robot is placed on the start pose of the experiment, so the heading is known to placement
accuracy (0.6 deg); a randomly drawn path (``smooth_random``) starts at an unknown heading."""

_HEADING_FIXED = ("straight_line", "polar_pattern", "waypoints")
"""Trajectory kinds whose start heading is stated by the scenario."""

_BIAS_SD_FLOOR = 0.01
"""Smallest prior standard deviation (m) of a bias state in the bias-state bound."""

Array = np.ndarray


def range_scale_of(spec: SensorSpec, anchor_id: str) -> float:
    """The range-proportional error of ``anchor_id`` stated by a ``uwb_range`` sensor spec.

    ``spec.options["range_scale"]``: a number (every anchor) or a table anchor -> number; the
    anchor's ranges read ``(1 + scale) d + noise`` (a clock-frequency / antenna-delay scale
    error; :class:`roboloc.models.sensors.UwbRange`). Absent: 0.
    """
    v = spec.options.get("range_scale", 0.0)
    if isinstance(v, dict):
        v = v.get(anchor_id, 0.0)
    return float(v)


def fit_accel_psd(position: Array, velocity: Array, dt: float) -> tuple[float, ...]:
    """Maximum-likelihood white-acceleration PSD q_i per axis of a sampled path.

    Under the constant-velocity model with exact discretisation, the step residual
    ``r = (p_{k+1} - p_k - dt v_k, v_{k+1} - v_k)`` of axis i is N(0, q_i Qc(dt)) with
    ``Qc = [[dt^3/3, dt^2/2], [dt^2/2, dt]]``, so ``q_i = mean_k(r' Qc^-1 r) / 2``, with
    ``Qc^-1 = [[12/dt^3, -6/dt^2], [-6/dt^2, 4/dt]]``.

    Parameters
    ----------
    position, velocity : ndarray, shape (K, d)
        True positions (m) and velocities (m/s) every ``dt`` s.
    dt : float
        Sample interval (s), > 0.

    Returns
    -------
    tuple of float
        q_i (m^2/s^3), at least ``_PSD_FLOOR``.
    """
    rp = position[1:] - position[:-1] - dt * velocity[:-1]
    rv = velocity[1:] - velocity[:-1]
    m = 12.0 * rp**2 / dt**3 - 12.0 * rp * rv / dt**2 + 4.0 * rv**2 / dt
    q = 0.5 * np.mean(m, axis=0) if m.shape[0] else np.zeros(position.shape[1])
    return tuple(max(float(v), _PSD_FLOOR) for v in q)


def _intervals(t: Array, blocked: Array, extra: Array) -> list[list[float]]:
    """[t_first, t_last, obstacle extra path (m)] of each run of blocked epochs with one
    extra path (a run is split where the blocking obstacles' extra path changes, so that the
    bias path is a step function of the intervals; its mean when it varies within a run)."""
    out: list[list[float]] = []
    b = np.concatenate([[False], blocked, [False]])
    change = np.zeros(b.size, dtype=bool)
    change[2:-1] = blocked[1:] & blocked[:-1] & (extra[1:] != extra[:-1])
    starts = np.flatnonzero(b[1:-1] & (~b[:-2] | change[1:-1]))
    ends = np.flatnonzero(b[1:-1] & (~b[2:] | change[2:]))
    for s, e in zip(starts.tolist(), ends.tolist(), strict=True):
        out.append([float(t[s]), float(t[e]), float(np.mean(extra[s : e + 1]))])
    return out


def _epochs(tr: Trajectory, spec: SensorSpec) -> Array:
    step = round(tr.rate / spec.rate_hz)
    return np.arange(0, tr.t.size, step)


def _uwb_anchors(sc: Scenario, tr: Trajectory, tag: Array, spec: SensorSpec) -> dict[str, Any]:
    idx = _epochs(tr, spec)
    out: dict[str, Any] = {}
    fam = spec.noise["noise"]
    for a in spec.options["anchors"]:
        anchor = sc.world.anchor(a)
        p = tag[idx]
        blocked = ~sc.world.line_of_sight(p, anchor)
        extra = sc.world.nlos_bias(p, anchor)
        out[a] = {
            "bias_m": float(fam.mean),
            "range_scale": range_scale_of(spec, a),
            "noise": fam.to_dict(),
            "nlos_epochs": int(np.count_nonzero(blocked)),
            "epochs": int(idx.size),
            "nlos_intervals_s": _intervals(tr.t[idx], blocked, extra),
        }
    return out


def _sensor_entry(sc: Scenario, tr: Trajectory, tag: Array, spec: SensorSpec) -> dict[str, Any]:
    entry: dict[str, Any] = {
        "rate_hz": spec.rate_hz,
        "dropout": spec.dropout,
        "noise": {role: fam.to_dict() for role, fam in spec.noise.items()},
        "nlos": None if spec.nlos is None else spec.nlos.to_dict(),
        "in_bound_model": spec.kind in BOUND_SENSOR_KINDS
        and not (spec.kind == "baro" and sc.dims != 3),
        "options": {k: list(v) if isinstance(v, tuple) else v for k, v in spec.options.items()},
    }
    if spec.kind == "qr":
        entry["noise"] = {"noise": {"family": "gaussian", "sigma": spec.options["sigma"]}}
    if spec.kind in ("uwb_range", "uwb_tdoa"):
        entry["per_anchor"] = _uwb_anchors(sc, tr, tag, spec)
    return entry


def _bound_sensors(sc: Scenario, n: int) -> dict[str, Any]:
    """Every position sensor as ``roboloc run`` names and builds it, with the TRUE noise."""
    d, th, w = sc.dims, sc.tag_height, sc.world
    out: dict[str, Any] = {}
    for kind, spec in sc.sensors.items():
        if kind == "uwb_range":
            for a in spec.options["anchors"]:
                out[f"uwb_range/{a}"] = UwbRange(
                    w.anchor(a).position,
                    state_dim=n,
                    dims=d,
                    tag_height=th,
                    noise=spec.noise["noise"],
                    scale=range_scale_of(spec, a),
                )
        elif kind == "uwb_tdoa":
            ref = spec.options["reference_anchor"]
            for b in spec.options["anchors"]:
                if b != ref:
                    out[f"uwb_tdoa/{ref}-{b}"] = UwbTdoa(
                        w.anchor(ref).position,
                        w.anchor(b).position,
                        state_dim=n,
                        dims=d,
                        tag_height=th,
                        noise=spec.noise["noise"],
                    )
        elif kind == "qr":
            out["qr"] = PositionFix(state_dim=n, dims=d, sigma=spec.options["sigma"])
        elif kind == "rssi":
            o = spec.options
            for bcn in o["beacons"]:
                out[f"rssi/{bcn}"] = Rssi(
                    w.anchor(bcn).position,
                    state_dim=n,
                    dims=d,
                    tag_height=th,
                    p0_dbm=o["p0_dbm"],
                    path_loss_exponent=o["path_loss_exponent"],
                    d0=o["d0"],
                    d_min=o["d_min"],
                    noise=spec.noise["noise"],
                )
        elif kind == "baro" and d == 3:
            out["baro"] = Barometer(state_dim=n, z_index=2, noise=spec.noise["noise"])
    return out


def _prior(sc: Scenario, tr: Trajectory) -> Gaussian:
    """Room-uniform position prior (moment-matched Gaussian); velocity: mean 0, sd
    :data:`_REST_SIGMA` when the path starts at rest, else the cruise speed."""
    d = sc.dims
    lo, hi = sc.world.bounds
    mean = [0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1])]
    var = [(hi[0] - lo[0]) ** 2 / 12.0, (hi[1] - lo[1]) ** 2 / 12.0]
    if d == 3:
        top = max([a.position[2] for a in sc.world.anchors] + [float(np.max(tr.position[:, 2]))])
        top = max(top, 1.0)
        mean.append(0.5 * top)
        var.append(top**2 / 12.0)
    v0 = tr.velocity[0, :d]
    if float(np.linalg.norm(v0)) <= 1e-9:  # every generator starts from standstill
        mean += [0.0] * d
        var += [_REST_SIGMA**2] * d
    else:
        speed = max(float(tr.speed), 0.1)
        mean += [0.0] * d
        var += [speed**2] * d
    return Gaussian(np.asarray(mean, dtype=np.float64), np.diag(var))


def _heading_prior(sc: Scenario, tr: Trajectory) -> dict[str, Any]:
    """The start heading as the scenario states it: mean = the path's start yaw; sd
    :data:`_PLACE_SIGMA` when the scenario fixes it (:data:`_HEADING_FIXED`), else uniform on
    the circle (sd pi / sqrt(3))."""
    yaw0 = float(tr.yaw[0]) if getattr(tr, "yaw", None) is not None and tr.yaw.size else 0.0
    if sc.trajectory.kind in _HEADING_FIXED:
        return {
            "mean": yaw0,
            "sd": _PLACE_SIGMA,
            "basis": f"stated by the scenario ({sc.trajectory.kind}): placement accuracy",
        }
    return {
        "mean": yaw0,
        "sd": float(np.pi / np.sqrt(3.0)),
        "basis": "drawn with the path: uniform on the circle",
    }


def _bias_path(
    sc: Scenario, tr: Trajectory, tag: Array, spec: SensorSpec, idx: Array, aid: str
) -> Array:
    """Expected NLOS excess (m) of the link tag -> ``aid`` at the epochs ``idx``: the blocking
    obstacles' delay plus the mean of the random extra path, 0 on line of sight."""
    anchor = sc.world.anchor(aid)
    p = tag[idx]
    blocked = ~sc.world.line_of_sight(p, anchor)
    extra = sc.world.nlos_bias(p, anchor)
    if spec.nlos is not None:
        extra = extra + float(spec.nlos.mean)
    return np.where(blocked, extra, 0.0)


def _walk_rate(t: Array, b: Array) -> float:
    """Maximum-likelihood variance rate q (m^2/s) of a random walk through ``b`` at times ``t``:
    increments N(0, q dt), q = mean(db^2 / dt)."""
    if t.size < 2:
        return 0.0
    dt = np.diff(t)
    ok = dt > 0
    if not np.any(ok):
        return 0.0
    return float(np.mean(np.diff(b)[ok] ** 2 / dt[ok]))


def _bias_process(sc: Scenario, tr: Trajectory, tag: Array) -> dict[str, Any]:
    """Per anchor (``uwb_range``) / TDOA pair (``uwb_tdoa``) the true bias path's summary the
    bias-state bound is built from (see ``bias_process.method``)."""
    out: dict[str, Any] = {}
    for kind in ("uwb_range", "uwb_tdoa"):
        spec = sc.sensors.get(kind)
        if spec is None:
            continue
        idx = _epochs(tr, spec)
        t = tr.t[idx]
        mean = float(spec.noise["noise"].mean)
        paths: dict[str, Array] = {}
        ids = list(spec.options["anchors"])
        if kind == "uwb_range":
            for a in ids:
                paths[str(a)] = mean + _bias_path(sc, tr, tag, spec, idx, a)
        else:
            ref = spec.options["reference_anchor"]
            ex = {a: _bias_path(sc, tr, tag, spec, idx, a) for a in ids}
            for b in ids:
                if b != ref:
                    paths[f"{ref}-{b}"] = mean + ex[b] - ex[ref]
        b0 = np.array([p[0] for p in paths.values()]) if paths else np.zeros(0)
        sd = max(float(np.sqrt(np.mean(b0**2))) if b0.size else 0.0, _BIAS_SD_FLOOR)
        out[kind] = {
            k: {
                "prior_mean_m": 0.0,
                "prior_sd_m": sd,
                "walk_rate_m2_s": _walk_rate(t, p),
                "start_bias_m": float(p[0]),
                "mean_bias_m": float(np.mean(p)),
                "max_abs_bias_m": float(np.max(np.abs(p))),
            }
            for k, p in paths.items()
        }
    return out


def _fit_dt(sc: Scenario) -> float:
    rates = [
        s.rate_hz for k, s in sc.sensors.items() if k in BOUND_SENSOR_KINDS and k not in ("qr",)
    ]
    return 1.0 / max(rates) if rates else 0.1


def truth_model_dict(sc: Scenario, seed: int, tr: Trajectory, tag: Array) -> dict[str, Any]:
    """The true generative model of the log simulated from ``sc``, ``seed`` (module docstring).

    Parameters
    ----------
    sc : Scenario
    seed : int
    tr : Trajectory
        The (clipped) trajectory the log was sampled from.
    tag : ndarray, shape (K, 3)
        Tag positions (m) at the trajectory samples.

    Returns
    -------
    dict
        JSON-ready; ``format`` = :data:`TRUTH_FORMAT`.
    """
    d = sc.dims
    dt_fit = _fit_dt(sc)
    step = max(round(tr.rate * dt_fit), 1)
    dt_fit = step / tr.rate
    q = fit_accel_psd(tag[::step, :d], tr.velocity[::step, :d], dt_fit)
    motion = ConstantVelocity(dims=d, accel_psd=q)
    sensors = _bound_sensors(sc, motion.dim)
    prior = _prior(sc, tr)
    model = StateSpaceModel(motion, sensors, frozenset())
    start = np.concatenate([tag[0, :d], tr.velocity[0, :d]])
    return {
        "format": TRUTH_FORMAT,
        "scenario": sc.name,
        "seed": int(seed),
        "dims": d,
        "tag_height": sc.tag_height,
        "model": model_to_dict(model, prior, t0=float(tr.t[0])),
        "state_names": list(motion_state_names(d)),
        "motion": {
            "generator": sc.trajectory.kind,
            "deterministic_path": True,
            "bound_motion": "fitted",
            "accel_psd": list(q),
            "fit_dt_s": dt_fit,
            "method": "maximum-likelihood white-acceleration PSD of the true path (CV model)",
            "start_state": start.tolist(),
        },
        "prior": {
            "kind": "room_uniform",
            "note": "position: moment-matched uniform over the floor plan; velocity: mean 0, "
            f"sd {_REST_SIGMA} m/s when the path starts at rest (else the cruise speed); "
            "heading (IMU bound): see heading",
            "heading": _heading_prior(sc, tr),
        },
        "bias_process": {
            "method": "bias b(t) = the sensor's noise mean + the expected NLOS excess of the "
            "link (obstacle delay + mean random extra path; TDOA: extra(b) - extra(ref)); the "
            "bias-state bound holds each constant between the steps of that path (the "
            "sensors' nlos_intervals_s) and gives each step its square as variance "
            "(walk_rate_m2_s, the maximum-likelihood rate of a random walk through the path, "
            "is kept for the former walk stand-in), with a prior N(0, s^2), s = RMS "
            "over the anchors / pairs of their start bias (moment-matched to the population, "
            f"floor {_BIAS_SD_FLOOR} m)",
            **_bias_process(sc, tr, tag),
        },
        "sensors": {k: _sensor_entry(sc, tr, tag, s) for k, s in sc.sensors.items()},
        "nlos": {
            "process": "on a blocked link e = noise + obstacle_bias + b, b ~ sensors.KIND.nlos "
            "(Gamma); TDOA: extra(anchor_b) - extra(reference)",
            "obstacles": [
                {"name": o.name, "kind": o.kind, "nlos_bias_m": o.nlos_bias}
                for o in sc.world.obstacles
            ],
        },
        "reference": {"sigma": sc.reference.sigma, "distribution": "gaussian"},
    }


def motion_state_names(dims: int) -> tuple[str, ...]:
    """State names of the bound's constant-velocity state."""
    pos = ("x", "y", "z")[:dims]
    return (*pos, *(f"v{c}" for c in pos))
