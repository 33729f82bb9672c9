"""The prior of a run: where it starts.

:func:`position_prior` gives the position belief (dims,) from ``prior.kind``: a given
position, the first QR fix, or Gauss-Newton multilateration
(:func:`~roboloc.filters.lsq.multilaterate`, :func:`~roboloc.filters.lsq.multilaterate_tdoa`)
on the ranges / TDOA of the first ``prior.window`` seconds. :func:`full_prior` extends it to
the whole state by state name (velocities, heading, biases); for the 3-D inertial state
:func:`attitude_prior` levels the attitude on the accelerometer and moves the position from
the antenna to the body origin.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from roboloc.core.belief import Gaussian
from roboloc.errors import ConfigError
from roboloc.filters.lsq import multilaterate, multilaterate_tdoa
from roboloc.models.inertial3d import so3_exp, so3_log
from roboloc.pipeline.build import BuildContext, lever_arm

__all__ = ["attitude_prior", "first_window", "full_prior", "position_prior"]

Array = NDArray[np.float64]


def first_window(t: Array, keys: list[str], need: int, window: float) -> Array:
    """Row mask of the prior window: [t0, t0 + window], extended until ``need`` keys seen."""
    t0 = float(t[0])
    seen: set[str] = set()
    t_need = math.inf
    for ti, k in zip(t.tolist(), keys, strict=True):
        seen.add(k)
        if len(seen) >= need:
            t_need = ti
            break
    t_end = max(t0 + window, t_need if math.isfinite(t_need) else t0 + window)
    return np.asarray(t <= t_end)


def _reduce(mask: Array, keys: list[str], z: Array, how: str) -> tuple[list[int], Array]:
    """Rows of the window (``none``) or one row per key with the key's median (``median``)."""
    idx = np.flatnonzero(mask)
    if how == "none":
        return idx.tolist(), z[idx]
    first: dict[str, int] = {}
    for i in idx.tolist():
        first.setdefault(keys[i], i)
    rows = list(first.values())
    ka = np.asarray(keys, dtype=object)
    med = np.array([np.median(z[idx][ka[idx] == keys[i]]) for i in rows])
    return rows, med


def position_prior(
    kind: str, ctx: BuildContext, models: dict[str, Any]
) -> tuple[Gaussian, str, float]:
    """Prior of the position (dims,), the resolved kind and the time of the data it used.

    ``auto``: ``given`` with ``prior.position``, else multilateration with ranges / TDOA,
    else the first QR fix.

    Raises
    ------
    ConfigError
        No way to choose a prior, or the chosen kind's sensor is not selected.
    ObservabilityError
        The anchors of the prior window do not fix the position.
    """
    cfg, log, d, sensors = ctx.cfg, ctx.log, ctx.dims, ctx.sensors
    p = cfg.prior
    anchors = ctx.anchors
    if kind == "auto":
        if p.position is not None:
            kind = "given"
        elif "uwb_range" in sensors or "uwb_tdoa" in sensors:
            kind = "multilateration"
        elif "qr" in sensors:
            kind = "qr"
        else:
            raise ConfigError(
                "prior.kind: cannot choose a prior automatically without uwb_range / uwb_tdoa "
                "/ qr in the sensors; set prior.kind = 'given' and prior.position"
            )
    if kind == "given":
        if p.position is None:
            raise ConfigError("prior.position: required by prior.kind = 'given'")
        if len(p.position) != d:
            raise ConfigError(
                f"prior.position: expected {d} values for dims = {d}, got {list(p.position)}"
            )
        return (
            Gaussian(np.asarray(p.position, float), p.position_sigma**2 * np.eye(d)),
            kind,
            math.nan,
        )
    if kind == "qr":
        if "qr" not in sensors:
            raise ConfigError(f"prior.kind: 'qr' needs 'qr' in sensors (selected: {list(sensors)})")
        df = log.tables["qr"]
        fix = np.array([float(df[c].iloc[0]) for c in ["x", "y", "z"][:d]])
        qs = float(models["qr"].sigma)
        return Gaussian(fix, p.inflate * qs**2 * np.eye(d)), kind, float(df["t"].iloc[0])
    if kind != "multilateration":  # pragma: no cover - schema restricts
        raise ConfigError(f"prior.kind: unknown {kind!r}")
    if "uwb_range" in sensors:
        df = log.tables["uwb_range"]
        t = df["t"].to_numpy(np.float64)
        ids = df["anchor_id"].astype(str).tolist()
        mask = first_window(t, ids, d + 1, p.window)
        rows, z = _reduce(mask, ids, df["range_m"].to_numpy(np.float64), p.reduce)
        fams = [ctx.noise.of("uwb_range", ids[i]) for i in rows]
        g = multilaterate(
            np.stack([anchors[ids[i]] for i in rows]),
            z,
            np.array([math.sqrt(float(f.var)) for f in fams]),
            dims=d,
            tag_height=ctx.tag_height,
            bias=np.array([float(f.mean) for f in fams]),
        )
        return Gaussian(g.mean, p.inflate * g.cov), kind, float(t[mask][-1])
    if "uwb_tdoa" in sensors:
        df = log.tables["uwb_tdoa"]
        t = df["t"].to_numpy(np.float64)
        pa = df["anchor_a"].astype(str).tolist()
        pb = df["anchor_b"].astype(str).tolist()
        keys = [f"{a}-{b}" for a, b in zip(pa, pb, strict=True)]
        mask = first_window(t, keys, d + 1, p.window)
        rows, z = _reduce(mask, keys, df["tdoa_m"].to_numpy(np.float64), p.reduce)
        fams = [ctx.noise.of("uwb_tdoa", keys[i]) for i in rows]
        g = multilaterate_tdoa(
            np.stack([anchors[pa[i]] for i in rows]),
            np.stack([anchors[pb[i]] for i in rows]),
            z,
            np.array([math.sqrt(float(f.var)) for f in fams]),
            dims=d,
            tag_height=ctx.tag_height,
            bias=np.array([float(f.mean) for f in fams]),
        )
        return Gaussian(g.mean, p.inflate * g.cov), kind, float(t[mask][-1])
    raise ConfigError(
        f"prior.kind: 'multilateration' needs uwb_range or uwb_tdoa in sensors ({list(sensors)})"
    )


def attitude_prior(ctx: BuildContext, t0: float) -> Array:
    """Rotation vector (3,) of the start attitude: roll and pitch from the mean specific force
    of the IMU over [t0, t0 + max(prior.window, 1 s)) (the body at rest measures +g along its
    z axis), yaw ``prior.heading``; R = Rz(yaw) Ry(pitch) Rx(roll)."""
    imu = ctx.log.tables["imu"]
    ti = imu["t"].to_numpy(np.float64)
    w = ti < t0 + max(ctx.cfg.prior.window, 1.0)
    if not np.any(w):
        w = np.zeros(ti.size, dtype=bool)
        w[0] = True
    f0 = imu.loc[w, ["ax", "ay", "az"]].to_numpy(np.float64).mean(axis=0)
    roll = math.atan2(f0[1], f0[2])
    pitch = math.atan2(-f0[0], math.hypot(f0[1], f0[2]))
    Rz = so3_exp(np.array([0.0, 0.0, ctx.cfg.prior.heading]))
    Ry = so3_exp(np.array([0.0, pitch, 0.0]))
    Rx = so3_exp(np.array([roll, 0.0, 0.0]))
    return np.asarray(so3_log(Rz @ Ry @ Rx))


def full_prior(pos: Gaussian, names: list[str], ctx: BuildContext, t0: float) -> Gaussian:
    """The prior of the whole state from the position prior, by state name.

    Velocities ``vx, vy, vz, v``: 0 +- ``prior.velocity_sigma``; ``yaw``: ``prior.heading`` +-
    ``prior.heading_sigma``; ``omega``: 0 +- ``prior.heading_sigma`` (rad/s); ``phix, phiy,
    phiz`` (3-D attitude): :func:`attitude_prior`, roll / pitch +- ``prior.attitude_sigma``,
    yaw +- ``prior.heading_sigma``, and the position moved from the antenna to the body
    origin (p = q - R l); accelerometer / gyro biases: 0 +- ``bias.accel_sigma0`` /
    ``bias.gyro_sigma0``; range biases ``b_<anchor>``: the anchor's noise mean +-
    ``bias.range_sigma0``.
    """
    cfg, d = ctx.cfg, ctx.dims
    p = cfg.prior
    n = len(names)
    mean = np.zeros(n)
    cov = np.zeros((n, n))
    cov[:d, :d] = pos.cov
    mean[:d] = pos.mean
    for i, nm in enumerate(names):
        if i < d:
            continue
        if nm in ("vx", "vy", "vz", "v"):
            var = p.velocity_sigma**2
        elif nm == "omega":
            var = p.heading_sigma**2  # rad/s: as unknown as the heading (rad) by default
        elif nm == "yaw":
            mean[i] = p.heading
            var = p.heading_sigma**2
        elif nm in ("phix", "phiy"):
            var = p.attitude_sigma**2
        elif nm == "phiz":
            var = p.heading_sigma**2
        elif nm in ("bax", "bay", "baz"):
            var = cfg.bias.accel_sigma0**2
        elif nm in ("bgx", "bgy", "bgz"):
            var = cfg.bias.gyro_sigma0**2
        elif nm.startswith("b_"):
            mean[i] = float(ctx.noise.of("uwb_range", nm[2:]).mean)
            var = cfg.bias.range_sigma0**2
        else:  # pragma: no cover - every builder's names are listed above
            raise ConfigError(f"prior: no prior for state {nm!r}")
        cov[i, i] = var
    if "phix" in names:
        i = names.index("phix")
        phi0 = attitude_prior(ctx, t0)
        mean[i : i + 3] = phi0
        mean[:3] = mean[:3] - so3_exp(phi0) @ lever_arm(ctx)
    return Gaussian(mean, cov)
