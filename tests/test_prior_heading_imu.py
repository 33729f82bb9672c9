"""The unknown start heading of a planar IMU run from the data (prior.heading_from_imu).

Independent answer: a rigid rotation. The simulated self_navigation log (IMU + QR fixes,
the robot at rest on QR0 at t = 0) is turned about the origin by alpha: the world-frame QR
fixes rotate, the body-frame IMU does not, so the true start heading becomes yaw0 + alpha.
The registration must find it within its own stated sd (3 sigma) on every alpha, and give
None where the data cannot resolve it (no fixes; the robot not at rest at the start).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from conftest import check_heading_fit_jacobian
from roboloc.io.log import Log, read_log
from roboloc.pipeline import RunConfig
from roboloc.pipeline.build import BuildContext
from roboloc.pipeline.noise import resolve_noise
from roboloc.pipeline.prior import HEADING_UNKNOWN, _imu_at_rest, heading_from_imu
from roboloc.sim import simulate_to_dir

EX = Path(__file__).resolve().parents[1] / "examples" / "self_navigation.toml"
SENSORS = ("imu", "qr")


@pytest.fixture(scope="module")
def log(tmp_path_factory: pytest.TempPathFactory) -> Log:
    return read_log(simulate_to_dir(EX, tmp_path_factory.mktemp("selfnav") / "log", seed=3))


def _ctx(log: Log) -> BuildContext:
    cfg = RunConfig.load(overrides={"sensors": list(SENSORS), "motion.kind": "inertial"})
    assert cfg.prior.heading_sigma >= HEADING_UNKNOWN  # the default: heading unknown
    return BuildContext(
        cfg, log, 2, "inertial", SENSORS, resolve_noise(cfg, log), {},
        float(log.meta.get("tag_height", 0.0)),
    )  # fmt: skip


def _rotated(log: Log, alpha: float) -> Log:
    qr = log.tables["qr"].copy()
    c, s = math.cos(alpha), math.sin(alpha)
    x, y = qr["x"].to_numpy(), qr["y"].to_numpy()
    qr["x"], qr["y"] = c * x - s * y, s * x + c * y
    return dataclasses.replace(log, tables={**log.tables, "qr": qr})


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


@pytest.mark.parametrize("alpha", [0.0, 1.0, -2.5, 3.0])
def test_heading_found_within_its_sd_under_rotation(log: Log, alpha: float) -> None:
    lg = _rotated(log, alpha)
    t0 = float(lg.tables["qr"]["t"].iloc[0])
    reg = heading_from_imu(_ctx(lg), t0)
    assert reg is not None
    h0, sd = reg
    tc = log.tables["truth_clean"]
    yaw0 = float(np.interp(t0, tc["t"], np.unwrap(tc["yaw"]))) + alpha
    err = _wrap(h0 - yaw0)
    assert 0.0 < sd <= 0.5
    assert abs(err) <= 3.0 * sd, (h0, yaw0, sd)
    assert abs(err) <= 0.1  # and useful: the fixes 0.5 m apart pin it to ~0.05 rad


def test_no_fixes_no_heading(log: Log) -> None:
    tables = {k: v for k, v in log.tables.items() if k != "qr"}
    lg = dataclasses.replace(log, tables=tables)
    assert heading_from_imu(_ctx(lg), 0.0) is None


def test_not_at_rest_no_heading(log: Log) -> None:
    im = log.tables["imu"].copy()
    first = im["t"].to_numpy() <= im["t"].iloc[0] + 0.3
    im.loc[first, "ax"] = im.loc[first, "ax"] + 1.0  # accelerating at the start
    lg = dataclasses.replace(log, tables={**log.tables, "imu": im})
    assert heading_from_imu(_ctx(lg), 0.0) is None


def test_rest_detector_on_its_definition() -> None:
    rng = np.random.default_rng(0)
    n, sa, sg = 20, 0.05, 0.005
    ax, ay, gz = sa * rng.normal(size=n), sa * rng.normal(size=n), sg * rng.normal(size=n)
    assert _imu_at_rest(ax, ay, gz, sa, sg)
    assert not _imu_at_rest(ax + 0.5, ay, gz, sa, sg)  # 0.5 m/s^2 mean: moving
    assert not _imu_at_rest(ax, ay, gz + 0.1, sa, sg)  # turning
    assert not _imu_at_rest(ax[:3], ay[:3], gz[:3], sa, sg)  # too few samples


@pytest.mark.parametrize("which", ["self_navigation", "paper_lab"])
def test_analytic_jacobian_equals_finite_differences_and_the_fit(
    log: Log, tmp_path: Path, which: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The planar fit's analytic Jacobian (QR fixes; on paper_lab also the ranges, 2-D
    positions under 3-D anchors) against central differences of its residuals at random
    parameters, and the fit with it against the fit with scipy's forward differences (the
    code path before the Jacobian): the same heading to 1e-6 rad, the same sd to 1e-4."""
    if which == "self_navigation":
        ctx = _ctx(log)
    else:
        lg = read_log(simulate_to_dir(EX.with_name("paper_lab.toml"), tmp_path / "lab", seed=1))
        sensors = ("imu", "uwb_range", "qr")
        cfg = RunConfig.load(overrides={"sensors": list(sensors), "motion.kind": "inertial"})
        ctx = BuildContext(
            cfg, lg, 2, "inertial", sensors, resolve_noise(cfg, lg), {},
            float(lg.meta.get("tag_height", 0.0)),
        )  # fmt: skip
    check_heading_fit_jacobian(
        monkeypatch, heading_from_imu, ctx, lambda n: [0.5, 0.5, 0.0, 0.05, 0.05], 8
    )
