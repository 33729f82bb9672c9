"""The unknown start heading of a 3-D IMU run from the data (prior.heading_from_imu_3d), and
the motion choice it enables (a 3-D log with an IMU runs the inertial model by default).

Independent answers:
* a rigid rotation: the simulated paper_lab_two_heights log (IMU + ranges + QR fixes, the
  robot at rest on QR0 at t = 0) is turned about the vertical through the origin by alpha:
  anchors and fixes rotate, the ranges and the body-frame IMU do not, so the true start
  heading becomes yaw0 + alpha. The fit must find it within 3 of its stated sd on every
  alpha, and give None where the data cannot resolve it (the robot not at rest);
* closed forms for the strapdown integration (constant body acceleration; a tilted body at
  rest).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from conftest import check_heading_fit_jacobian
from roboloc.filters import ExtendedKalmanFilter
from roboloc.filters.eskf import ErrorStateEKF
from roboloc.io.log import Log, read_log
from roboloc.models.inertial3d import GRAVITY, so3_exp
from roboloc.pipeline import RunConfig, plan_run
from roboloc.pipeline.build import BuildContext
from roboloc.pipeline.noise import resolve_noise
from roboloc.pipeline.prior import HEADING_UNKNOWN, _dead_reckon_3d, heading_from_imu_3d
from roboloc.sim import simulate_to_dir

EX = Path(__file__).resolve().parents[1] / "examples" / "paper_lab_two_heights.toml"
TWO_FLOOR = EX.with_name("two_floor.toml")
SENSORS = ("imu", "uwb_range", "qr")


@pytest.fixture(scope="module")
def log_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return simulate_to_dir(EX, tmp_path_factory.mktemp("heights") / "log", seed=3)


@pytest.fixture(scope="module")
def log(log_dir: Path) -> Log:
    return read_log(log_dir)


@pytest.fixture(scope="module")
def two_floor(tmp_path_factory: pytest.TempPathFactory) -> Log:
    """Four of its eight anchors (the upper floor's) behind the slab at the start: +1.0 m of
    NLOS bias on half the ranges of the fit's window."""
    return read_log(simulate_to_dir(TWO_FLOOR, tmp_path_factory.mktemp("floors") / "log", seed=1))


def _ctx(log: Log) -> BuildContext:
    cfg = RunConfig.load(overrides={"sensors": list(SENSORS), "dims": 3})
    assert cfg.prior.heading_sigma >= HEADING_UNKNOWN  # the default: heading unknown
    return BuildContext(
        cfg, log, 3, "inertial3d", SENSORS, resolve_noise(cfg, log), {},
        float(log.meta.get("tag_height", 0.0)),
    )  # fmt: skip


def _rotated(log: Log, alpha: float) -> Log:
    c, s = math.cos(alpha), math.sin(alpha)
    qr = log.tables["qr"].copy()
    x, y = qr["x"].to_numpy(), qr["y"].to_numpy()
    qr["x"], qr["y"] = c * x - s * y, s * x + c * y
    an = log.anchors.copy()
    x, y = an["x"].to_numpy(), an["y"].to_numpy()
    an["x"], an["y"] = c * x - s * y, s * x + c * y
    return dataclasses.replace(log, anchors=an, tables={**log.tables, "qr": qr})


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


@pytest.mark.parametrize("alpha", [0.0, 1.0, -2.5, 3.0])
def test_heading_found_within_its_sd_under_rotation(log: Log, alpha: float) -> None:
    lg = _rotated(log, alpha)
    reg = heading_from_imu_3d(_ctx(lg), 0.0)
    assert reg is not None
    h0, sd = reg
    tc = log.tables["truth_clean"]
    yaw0 = float(tc["yaw"].iloc[0]) + alpha
    err = _wrap(h0 - yaw0)
    assert 0.0 < sd <= 0.5
    assert abs(err) <= 3.0 * sd, (h0, yaw0, sd)
    assert abs(err) <= 0.2  # and useful: the inertial filter's linearisation holds from it


@pytest.mark.parametrize("alpha", [0.0, 2.0])
def test_heading_found_under_nlos_biases(two_floor: Log, alpha: float) -> None:
    """The per-anchor bias unknowns of the fit take a constant NLOS offset (without them the
    residual scale is 4.4 and the fit is refused): the heading within 3 sd, sd above the floor
    (it is honestly less certain than on a clean start)."""
    reg = heading_from_imu_3d(_ctx(_rotated(two_floor, alpha)), 0.0)
    assert reg is not None
    h0, sd = reg
    yaw0 = float(two_floor.tables["truth_clean"]["yaw"].iloc[0]) + alpha
    assert abs(_wrap(h0 - yaw0)) <= 3.0 * sd, (h0, yaw0, sd)
    assert 0.05 < sd <= 0.5


def test_not_at_rest_no_heading(log: Log) -> None:
    im = log.tables["imu"].copy()
    first = im["t"].to_numpy() <= im["t"].iloc[0] + 0.3
    im.loc[first, "gz"] = im.loc[first, "gz"] + 0.1  # turning at the start
    lg = dataclasses.replace(log, tables={**log.tables, "imu": im})
    assert heading_from_imu_3d(_ctx(lg), 0.0) is None


def test_dead_reckoning_closed_forms() -> None:
    t = np.arange(0.0, 2.0 + 1e-12, 0.01)
    n = t.size
    # a constant body acceleration a along x, level, no rotation: x = a t^2 / 2 exactly
    a = 0.3
    f = np.tile([a, 0.0, GRAVITY], (n, 1))
    R, p = _dead_reckon_3d(t, f, np.zeros((n, 3)), np.eye(3))
    np.testing.assert_allclose(p[:, 0], 0.5 * a * t**2, atol=1e-12)
    np.testing.assert_allclose(p[:, 1:], 0.0, atol=1e-12)
    np.testing.assert_allclose(R, np.broadcast_to(np.eye(3), R.shape), atol=1e-15)
    # a tilted body at rest measures R0^T (0, 0, g): it does not move
    R0 = so3_exp(np.array([0.1, -0.05, 0.0]))
    f = np.tile(R0.T @ np.array([0.0, 0.0, GRAVITY]), (n, 1))
    _, p = _dead_reckon_3d(t, f, np.zeros((n, 3)), R0)
    np.testing.assert_allclose(p, 0.0, atol=1e-10)
    # a constant yaw rate w turns the attitude by w t about z
    w = 0.4
    R, _ = _dead_reckon_3d(t, np.tile([0.0, 0.0, GRAVITY], (n, 1)), np.tile([0.0, 0.0, w], (n, 1)),
                           np.eye(3))  # fmt: skip
    np.testing.assert_allclose(np.arctan2(R[:, 1, 0], R[:, 0, 0]), _wrapv(w * t), atol=1e-10)


def _wrapv(a: np.ndarray) -> np.ndarray:
    return np.arctan2(np.sin(a), np.cos(a))


def test_run_uses_the_imu_when_the_data_give_the_heading(log_dir: Path, log: Log) -> None:
    """``roboloc run LOG`` with no flags on a 3-D log with an IMU (its plan): the inertial
    model with the data's heading (recorded in run.toml's [resolved]) as the prior's yaw; the
    particle filter keeps the constant-velocity model without the IMU."""
    lg = read_log(log_dir)
    plan = plan_run(lg, RunConfig.load())
    assert plan.resolved["motion"] == "inertial3d"
    assert "imu" in plan.resolved["sensors"]
    md = plan.resolved["motion_details"]
    h0, sd = md["heading_from_data"]
    assert abs(_wrap(h0 - float(log.tables["truth_clean"]["yaw"].iloc[0]))) <= 3.0 * sd
    i = list(plan.state_names).index("phiz")
    assert plan.prior.cov[i, i] == pytest.approx(sd**2)  # the prior carries the fit's sd
    assert plan.prior.mean[i] == pytest.approx(h0, abs=0.05)  # levelled: yaw ~ the heading
    # with range-bias states (on by default) the EKF on the rotation vector, which takes their
    # bias jumps; without them the error-state EKF (motion.error_state = "auto")
    assert md["error_state"] is False and "range-bias states" in md["error_state_from"]
    assert type(plan.filt) is ExtendedKalmanFilter
    no_bias = plan_run(lg, RunConfig.load(overrides={"bias.uwb_range": False}))
    assert isinstance(no_bias.filt, ErrorStateEKF)
    assert no_bias.resolved["motion_details"]["error_state"] is True
    pf = plan_run(lg, RunConfig.load(overrides={"filter": "pf", "particles.n_particles": 200}))
    assert pf.resolved["motion"] == "constant_velocity"
    assert "imu" in pf.resolved["sensors_unused"]


@pytest.mark.parametrize("which", ["heights", "two_floor"])
def test_analytic_jacobian_equals_finite_differences_and_the_fit(
    log: Log, two_floor: Log, which: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The fit's analytic Jacobian (QR fixes and ranges with per-anchor biases) against
    central differences of its residuals at random parameters, and the fit with it against
    the fit with scipy's forward differences (the code path before the Jacobian): the same
    heading to 1e-6 rad, the same sd to 1e-4."""
    lg = log if which == "heights" else _rotated(two_floor, 2.0)
    check_heading_fit_jacobian(
        monkeypatch,
        heading_from_imu_3d,
        _ctx(lg),
        lambda n: [0.5, 0.5, 0.3, 0.0, 0.05, 0.05, 0.05] + [0.2] * (n - 7),
        5,
    )
