"""The velocity prior of a run whose IMU shows the body at rest at the start.

The zero-velocity test on the first 0.2 s of IMU samples (Skog et al. 2010) against simulated
truth: at rest (noise and an uncalibrated bias only, level or tilted in 3-D) it passes; a body
accelerating at 0.5 m/s^2 or turning at 0.1 rad/s does not. Then what it is for: with the 0.5
m/s default velocity sd a particle filter on the paper's IMU + QR set-up spread its particles
over 0.6 m before the second QR fix (2 mm), kept a few with wrong velocities and accelerometer
biases and lost the track between fixes; with the at-rest sd of 0.05 m/s it follows it.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from roboloc.models.inertial3d import GRAVITY, so3_exp
from roboloc.pipeline.prior import imu_starts_at_rest

ROOT = Path(__file__).resolve().parents[1]
RATE = 100.0
ACC_SD, GYR_SD = 0.05, 0.005  # per sample, as the shipped examples


def _ctx(table: pd.DataFrame, dims: int) -> SimpleNamespace:
    motion = SimpleNamespace(
        accel_bias=(0.0, 0.0, 0.0), gyro_bias=0.0, accel_sigma=ACC_SD, gyro_sigma=GYR_SD
    )
    return SimpleNamespace(
        log=SimpleNamespace(tables={"imu": table}),
        sensors=("imu", "qr"),
        dims=dims,
        cfg=SimpleNamespace(motion=motion),
    )


def _imu(rng: np.random.Generator, accel: np.ndarray, rate: np.ndarray) -> pd.DataFrame:
    """(n, 3) true specific force and rate plus white noise and a bias of 0.08 m/s^2 (under
    the 0.1 m/s^2 the test allows an uncalibrated one) and 0.001 rad/s."""
    n = accel.shape[0]
    f = accel + np.array([0.06, -0.05, 0.05]) + ACC_SD * rng.normal(size=(n, 3))
    w = rate + np.array([0.0, 0.0, 0.001]) + GYR_SD * rng.normal(size=(n, 3))
    t = np.arange(n) / RATE
    cols = {"t": t, "ax": f[:, 0], "ay": f[:, 1], "az": f[:, 2]}
    cols |= {"gx": w[:, 0], "gy": w[:, 1], "gz": w[:, 2]}
    return pd.DataFrame(cols)


@pytest.mark.parametrize("dims", [2, 3])
def test_rest_is_told_from_motion(dims: int) -> None:
    rng = np.random.default_rng(11)
    n = 100
    up = np.array([0.0, 0.0, GRAVITY]) if dims == 3 else np.zeros(3)
    for trial in range(20):
        tilt = so3_exp(np.array([0.08, -0.05, 0.0])) if dims == 3 and trial % 2 else np.eye(3)
        still = np.tile(tilt.T @ up, (n, 1))
        assert imu_starts_at_rest(_ctx(_imu(rng, still, np.zeros((n, 3))), dims), 0.0)
        push = still + np.array([0.5, 0.0, 0.0]) * (np.arange(n)[:, None] >= 5)
        assert not imu_starts_at_rest(_ctx(_imu(rng, push, np.zeros((n, 3))), dims), 0.0)
        turn = np.tile([0.0, 0.0, 0.1], (n, 1))
        assert not imu_starts_at_rest(_ctx(_imu(rng, still, turn), dims), 0.0)


def test_without_the_imu_in_the_run_nothing_is_assumed() -> None:
    rng = np.random.default_rng(2)
    ctx = _ctx(_imu(rng, np.zeros((100, 3)), np.zeros((100, 3))), 2)
    ctx.sensors = ("uwb_range",)
    assert not imu_starts_at_rest(ctx, 0.0)


def _campaign_pf(replicate: int, overrides: dict[str, object]) -> float:
    from roboloc.compare.campaign import Configuration, load_campaign
    from roboloc.compare.runner import run_one

    camp = load_campaign(ROOT / "examples" / "paper_campaign.toml")
    conf = Configuration("paper_lab", "pf", "imu+qr", 2, 0.5)
    (spec,) = camp.with_axes(seeds=[replicate]).run_specs([conf])
    row = run_one(dataclasses.replace(spec, run_overrides={**spec.run_overrides, **overrides}))
    assert row["status"] == "ok", row["reason"]
    return float(row["rmse_m"])


def test_the_particle_filter_on_imu_and_qr_keeps_the_track() -> None:
    reps = (3, 7, 9)  # three replicates the 0.5 m/s velocity sd lost (0.69, 3.3, 1.4 m)
    wide = [_campaign_pf(r, {"prior.velocity_sigma_at_rest": 0.0}) for r in reps]
    rest = [_campaign_pf(r, {}) for r in reps]
    assert min(wide) > 0.3  # the failure is real
    # the EKF on the same runs: 0.04-0.05 m (docs/comparison.md, 30 seeds: 0.046 m)
    assert max(rest) < 0.1
