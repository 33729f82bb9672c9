"""Simulate a scenario into a log: truth, reference readings and every configured sensor.

:func:`simulate` samples the trajectory at its rate (``truth_clean``: noise-free; ``truth``: as
seen through the reference measurement system, paper Section V: a laser meter of +-1.5 mm),
then every sensor at its own rate on the same clock, through the sensor models of
:mod:`roboloc.models` (``UwbRange``, ``UwbTdoa``, ``Rssi``, ``Barometer``, ``PositionFix``,
``Imu``). UWB links whose line of sight is blocked (:meth:`World.line_of_sight`) get the
obstacles' ``nlos_bias`` plus the sensor's random ``Nlos`` extra path; every scheduled
measurement may drop out. :func:`simulate_to_dir` writes the log atomically.

Randomness: the seed is expanded with :func:`roboloc.rng.spawn` into one independent generator
per role (trajectory, reference, and each sensor kind, in a fixed order), and each sensor splits
its generator into noise / NLOS / dropout streams. Adding or removing a sensor therefore does
not change what the other sensors measure, and the same scenario and seed give byte-identical
logs.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd

from roboloc import __version__
from roboloc.errors import ConfigError
from roboloc.io.atomic import atomic_directory
from roboloc.io.log import Log, write_log
from roboloc.io.modelspec import write_model
from roboloc.models.imu import Imu
from roboloc.models.noise import Dropout
from roboloc.models.sensors import Barometer, PositionFix, Rssi, UwbRange, UwbTdoa
from roboloc.rng import spawn
from roboloc.sim.scenario import SENSOR_KINDS, Scenario, SensorSpec, load_scenario
from roboloc.sim.trajectory import Trajectory
from roboloc.sim.truthmodel import TRUTH_FILE, range_scale_of, truth_model_dict
from roboloc.sim.world import World

__all__ = ["STREAMS", "simulate", "simulate_to_dir", "simulate_with_truth"]

logger = logging.getLogger(__name__)

STREAMS = ("trajectory", "reference", *SENSOR_KINDS)
"""Fixed order of the independent random streams spawned from the seed."""

Array = np.ndarray


class _Ctx:
    """What every sensor simulator needs."""

    def __init__(self, sc: Scenario, tr: Trajectory, tag: Array) -> None:
        self.sc = sc
        self.world: World = sc.world
        self.tr = tr
        self.tag = tag  # (K, 3) tag / IMU position (m)

    def epochs(self, spec: SensorSpec) -> Array:
        step = round(self.tr.rate / spec.rate_hz)
        return np.arange(0, self.tr.t.size, step)


def _streams(g: np.random.Generator) -> tuple[np.random.Generator, ...]:
    noise, nlos, drop, extra = spawn(g, 4)
    return noise, nlos, drop, extra


def _keep(spec: SensorSpec, n: int, rng: np.random.Generator) -> Array:
    return ~Dropout(spec.dropout).sample(n, rng)


def _link_extra(
    ctx: _Ctx, spec: SensorSpec, idx: Array, aid: str, rng: np.random.Generator
) -> tuple[Array, Array]:
    """NLOS extra path (m) and the blocked mask on the links tag(idx) -> anchor ``aid``."""
    p = ctx.tag[idx]
    anchor = ctx.world.anchor(aid)
    blocked = ~ctx.world.line_of_sight(p, anchor)
    extra = ctx.world.nlos_bias(p, anchor)
    if spec.nlos is not None:
        extra = extra + spec.nlos.sample(idx.size, rng)  # drawn for every epoch: stable streams
    return np.where(blocked, extra, 0.0), blocked


def _sim_uwb_range(ctx: _Ctx, spec: SensorSpec, g: np.random.Generator) -> pd.DataFrame:
    rn, rl, rd, _ = _streams(g)
    idx = ctx.epochs(spec)
    ids = spec.options["anchors"]
    t, aid, z, keep = [], [], [], []
    for a in ids:
        model = UwbRange(
            ctx.world.anchor(a).position,
            dims=3,
            noise=spec.noise["noise"],
            scale=range_scale_of(spec, a),  # (1 + scale) d: a stated range-proportional error
        )
        meas = model.sample(ctx.tag[idx], rn)[:, 0]
        extra, _ = _link_extra(ctx, spec, idx, a, rl)
        t.append(ctx.tr.t[idx])
        aid.append(np.full(idx.size, a, dtype=object))
        z.append(meas + extra)
        keep.append(_keep(spec, idx.size, rd))
    # epoch-major order: all anchors of one epoch, then the next epoch
    T, A, Z, M = (np.stack(v, axis=1).ravel() for v in (t, aid, z, keep))
    return pd.DataFrame({"t": T[M].astype(float), "anchor_id": A[M], "range_m": Z[M].astype(float)})


def _sim_uwb_tdoa(ctx: _Ctx, spec: SensorSpec, g: np.random.Generator) -> pd.DataFrame:
    rn, rl, rd, _ = _streams(g)
    idx = ctx.epochs(spec)
    ids = spec.options["anchors"]
    ref = spec.options["reference_anchor"]
    extra = {a: _link_extra(ctx, spec, idx, a, rl)[0] for a in ids}
    t, aa, ab, z, keep = [], [], [], [], []
    for b in ids:
        if b == ref:
            continue
        model = UwbTdoa(
            ctx.world.anchor(ref).position,
            ctx.world.anchor(b).position,
            dims=3,
            noise=spec.noise["noise"],
        )
        meas = model.sample(ctx.tag[idx], rn)[:, 0] + extra[b] - extra[ref]
        t.append(ctx.tr.t[idx])
        aa.append(np.full(idx.size, ref, dtype=object))
        ab.append(np.full(idx.size, b, dtype=object))
        z.append(meas)
        keep.append(_keep(spec, idx.size, rd))
    if not t:
        return pd.DataFrame({"t": [], "anchor_a": [], "anchor_b": [], "tdoa_m": []})
    T, A, B, Z, M = (np.stack(v, axis=1).ravel() for v in (t, aa, ab, z, keep))
    return pd.DataFrame(
        {"t": T[M].astype(float), "anchor_a": A[M], "anchor_b": B[M], "tdoa_m": Z[M].astype(float)}
    )


def _sim_imu(ctx: _Ctx, spec: SensorSpec, g: np.random.Generator) -> pd.DataFrame:
    rn, _, rd, _ = _streams(g)
    idx = ctx.epochs(spec)
    imu = Imu(rate_hz=spec.rate_hz, **spec.options)
    acc, gyr = imu.sample(
        ctx.tr.specific_force[idx], ctx.tr.angular_rate[idx], 1.0 / spec.rate_hz, rn
    )
    m = _keep(spec, idx.size, rd)
    return pd.DataFrame(
        {
            "t": ctx.tr.t[idx][m],
            "ax": acc[m, 0],
            "ay": acc[m, 1],
            "az": acc[m, 2],
            "gx": gyr[m, 0],
            "gy": gyr[m, 1],
            "gz": gyr[m, 2],
        }
    )


def _body_speed(tr: Trajectory, idx: Array) -> tuple[Array, Array]:
    v = tr.velocity[idx]
    yaw = tr.yaw[idx]
    return v[:, 0] * np.cos(yaw) + v[:, 1] * np.sin(yaw), tr.yaw_rate[idx]


def _sim_odometry(ctx: _Ctx, spec: SensorSpec, g: np.random.Generator) -> pd.DataFrame:
    rn, _, rd, _ = _streams(g)
    idx = ctx.epochs(spec)
    v, w = _body_speed(ctx.tr, idx)
    zv = v + spec.noise["noise_v"].sample(idx.size, rn)
    zw = w + spec.noise["noise_omega"].sample(idx.size, rn)
    m = _keep(spec, idx.size, rd)
    return pd.DataFrame({"t": ctx.tr.t[idx][m], "v": zv[m], "omega": zw[m]})


def _sim_wheels(ctx: _Ctx, spec: SensorSpec, g: np.random.Generator) -> pd.DataFrame:
    rn, _, rd, _ = _streams(g)
    idx = ctx.epochs(spec)
    v, w = _body_speed(ctx.tr, idx)
    half = 0.5 * spec.options["track_width"]
    noise = spec.noise["noise"]
    vl = v - w * half + noise.sample(idx.size, rn)
    vr = v + w * half + noise.sample(idx.size, rn)
    m = _keep(spec, idx.size, rd)
    return pd.DataFrame({"t": ctx.tr.t[idx][m], "v_left": vl[m], "v_right": vr[m]})


def _sim_rssi(ctx: _Ctx, spec: SensorSpec, g: np.random.Generator) -> pd.DataFrame:
    rn, _, rd, _ = _streams(g)
    idx = ctx.epochs(spec)
    o = spec.options
    t, bid, z, keep = [], [], [], []
    for b in o["beacons"]:
        model = Rssi(
            ctx.world.anchor(b).position,
            dims=3,
            p0_dbm=o["p0_dbm"],
            path_loss_exponent=o["path_loss_exponent"],
            d0=o["d0"],
            d_min=o["d_min"],
            noise=spec.noise["noise"],
        )
        z.append(model.sample(ctx.tag[idx], rn)[:, 0])
        t.append(ctx.tr.t[idx])
        bid.append(np.full(idx.size, b, dtype=object))
        keep.append(_keep(spec, idx.size, rd))
    T, B, Z, M = (np.stack(v, axis=1).ravel() for v in (t, bid, z, keep))
    return pd.DataFrame(
        {"t": T[M].astype(float), "beacon_id": B[M], "rssi_dbm": Z[M].astype(float)}
    )


def _sim_baro(ctx: _Ctx, spec: SensorSpec, g: np.random.Generator) -> pd.DataFrame:
    rn, _, rd, _ = _streams(g)
    idx = ctx.epochs(spec)
    z = Barometer(state_dim=3, z_index=2, noise=spec.noise["noise"]).sample(ctx.tag[idx], rn)
    m = _keep(spec, idx.size, rd)
    return pd.DataFrame({"t": ctx.tr.t[idx][m], "height_m": z[m, 0]})


def _qr_events(ctx: _Ctx, spec: SensorSpec) -> tuple[Array, Array]:
    """(sample index, marker id) of each QR reading, time-ordered."""
    idx = ctx.epochs(spec)
    if spec.options["source"] == "decision_points":
        di = ctx.tr.decision_index
        k = np.searchsorted(idx, di)  # first QR sample at or after the stop
        ok = k < idx.size
        return idx[k[ok]], np.array([f"DP{i}" for i in np.flatnonzero(ok)], dtype=object)
    base = ctx.tr.position[idx]
    ev_i: list[Array] = []
    ev_m: list[Array] = []
    for m in ctx.world.markers:
        d = np.hypot(base[:, 0] - m.position[0], base[:, 1] - m.position[1])
        inside = (d <= spec.options["radius"]) & (np.abs(base[:, 2] - m.position[2]) < 0.5)
        enter = inside & ~np.concatenate([[False], inside[:-1]])
        k = idx[enter]
        ev_i.append(k)
        ev_m.append(np.full(k.size, m.id, dtype=object))
    if not ev_i:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=object)
    i = np.concatenate(ev_i)
    ids = np.concatenate(ev_m)
    order = np.argsort(i, kind="stable")
    return i[order], ids[order]


def _sim_qr(ctx: _Ctx, spec: SensorSpec, g: np.random.Generator) -> pd.DataFrame:
    rn, _, rd, _ = _streams(g)
    k, ids = _qr_events(ctx, spec)
    dims = ctx.sc.dims
    fix = PositionFix(dims=dims, sigma=spec.options["sigma"])
    z = fix.sample(ctx.tag[k][:, :dims], rn).reshape(-1, dims)
    m = _keep(spec, k.size, rd)
    out: dict[str, Any] = {"t": ctx.tr.t[k][m], "marker_id": ids[m], "x": z[m, 0], "y": z[m, 1]}
    if dims == 3:
        out["z"] = z[m, 2]
    return pd.DataFrame(out)


_SIMULATORS = {
    "imu": _sim_imu,
    "uwb_range": _sim_uwb_range,
    "uwb_tdoa": _sim_uwb_tdoa,
    "odometry": _sim_odometry,
    "wheels": _sim_wheels,
    "qr": _sim_qr,
    "rssi": _sim_rssi,
    "baro": _sim_baro,
}


def _meta(sc: Scenario, seed: int, tr: Trajectory) -> dict[str, Any]:
    sensors: dict[str, Any] = {}
    for kind, spec in sc.sensors.items():
        entry: dict[str, Any] = {"rate_hz": spec.rate_hz, "dropout": spec.dropout}
        for role, fam in spec.noise.items():
            entry[role] = fam.to_dict()
        if spec.nlos is not None:
            entry["nlos"] = spec.nlos.to_dict()
        for k, v in spec.options.items():
            entry[k] = list(v) if isinstance(v, tuple) else v
        sensors[kind] = entry
    return {
        "roboloc_version": __version__,
        "scenario": sc.name,
        "description": sc.description,
        "simulated": True,
        "seed": int(seed),
        "dims": sc.dims,
        "tag_height": sc.tag_height,
        "duration": tr.duration,
        "trajectory": {
            "kind": sc.trajectory.kind,
            "speed": sc.trajectory.speed,
            "rate_hz": sc.trajectory.rate_hz,
        },
        "reference": {
            "sigma": sc.reference.sigma,
            "distribution": "gaussian",
            "decision_fixes": sc.reference.decision_fixes,
        },
        "sensors": sensors,
    }


def simulate(scenario: Scenario, seed: int) -> Log:
    """Simulate ``scenario`` with random seed ``seed`` (the log only; see
    :func:`simulate_with_truth` for its true generative model).

    Parameters
    ----------
    scenario : Scenario
        As from :func:`~roboloc.sim.scenario.load_scenario`.
    seed : int
        Seed (>= 0); the same scenario and seed give identical logs.

    Returns
    -------
    Log
        ``truth_clean`` (noise-free tag position and yaw at the trajectory rate), ``truth``
        (the same with the reference system's N(0, sigma^2) error on x, y, z; yaw unchanged),
        ``reference`` (the truth rows at the decision points, if enabled), ``anchors`` (UWB
        anchors and RSSI beacons, with ``kind``) and one table per configured sensor.
    """
    return simulate_with_truth(scenario, seed)[0]


def simulate_with_truth(scenario: Scenario, seed: int) -> tuple[Log, dict[str, Any]]:
    """Simulate ``scenario`` and describe the true generative model of the log.

    Returns
    -------
    Log
        As :func:`simulate`.
    dict
        The true model (:func:`roboloc.sim.truthmodel.truth_model_dict`), written by
        :func:`simulate_to_dir` as ``truth_model.json``.
    """
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
        raise ConfigError(f"seed: expected an int >= 0, got {type(seed).__name__} {seed!r}")
    gens = dict(zip(STREAMS, spawn(int(seed), len(STREAMS)), strict=True))
    tr = scenario.trajectory.build(gens["trajectory"], scenario.world, z=0.0)
    if scenario.duration is not None:
        tr = tr.clip(scenario.duration)
    tag = tr.position + np.array([0.0, 0.0, scenario.tag_height])
    clean = pd.DataFrame({"t": tr.t, "x": tag[:, 0], "y": tag[:, 1], "z": tag[:, 2], "yaw": tr.yaw})
    sigma = scenario.reference.sigma
    err = sigma * gens["reference"].standard_normal(tag.shape)
    seen = tag + err
    truth = pd.DataFrame(
        {"t": tr.t, "x": seen[:, 0], "y": seen[:, 1], "z": seen[:, 2], "yaw": tr.yaw}
    )
    tables: dict[str, pd.DataFrame] = {"truth_clean": clean}
    if scenario.reference.decision_fixes:
        di = tr.decision_index
        tables["reference"] = truth.iloc[di].reset_index(drop=True)
    ctx = _Ctx(scenario, tr, tag)
    for kind, spec in scenario.sensors.items():
        tables[kind] = _SIMULATORS[kind](ctx, spec, gens[kind]).reset_index(drop=True)
        logger.debug("simulated %s: %d rows", kind, len(tables[kind]))
    nodes = [*scenario.world.anchors, *scenario.world.beacons]
    anchors = pd.DataFrame(
        {
            "anchor_id": np.array([a.id for a in nodes], dtype=object),
            "x": np.array([a.position[0] for a in nodes], dtype=float),
            "y": np.array([a.position[1] for a in nodes], dtype=float),
            "z": np.array([a.position[2] for a in nodes], dtype=float),
            "kind": np.array([a.kind for a in nodes], dtype=object),
        }
    )
    meta = _meta(scenario, int(seed), tr)
    meta["truth_model"] = TRUTH_FILE
    log = Log(meta=meta, anchors=anchors, truth=truth, tables=tables)
    return log, truth_model_dict(scenario, int(seed), tr, tag)


def simulate_to_dir(
    scenario_path: str | Path | Scenario,
    out: str | Path,
    seed: int,
    overwrite: bool = False,
    *,
    fmt: Literal["csv", "parquet"] = "csv",
) -> Path:
    """Load a scenario, simulate it and write the log folder ``out`` atomically, with the log's
    true generative model in ``out/truth_model.json`` (written inside the same atomic folder).

    Parameters
    ----------
    scenario_path : str, Path or Scenario
        Scenario TOML file (or an already loaded :class:`Scenario`).
    out : str or Path
        Output log folder; refused if it exists unless ``overwrite``.
    seed : int
        Random seed.
    overwrite : bool
        Replace an existing ``out`` (atomically, see :func:`~roboloc.io.log.write_log`).
    fmt : {"csv", "parquet"}
        Table format.

    Returns
    -------
    Path
        ``out``.
    """
    target = Path(out)
    if target.exists() and not overwrite:
        raise ConfigError(f"{target}: already exists; pass overwrite=True (--overwrite) to replace")
    sc = scenario_path if isinstance(scenario_path, Scenario) else load_scenario(scenario_path)
    log, truth = simulate_with_truth(sc, seed)
    with atomic_directory(target, overwrite=overwrite) as tmp:
        write_log(log, tmp, fmt=fmt, overwrite=True)  # replaces the empty temporary folder
        write_model(truth, tmp / TRUTH_FILE)
    return target
