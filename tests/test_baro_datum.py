"""A barometer on another datum (above sea level, above the pressure at power-on).

Real barometers report height above their own datum: the UTIL flight's Crazyflie logs about
190 m above sea level in a room whose anchors stand at 0-3 m. With the configured offset prior
(0 +- 0.5 m) every reading was gated and the multilateration prior was pulled towards the
barometer (``pipeline.prior.baro_datum_refuted``, ``_baro_offset_from_data``).
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from roboloc.io.log import read_log
from roboloc.pipeline import RunConfig, localize
from roboloc.pipeline.localize import plan_run
from roboloc.pipeline.prior import BARO_DATUM_MARGIN
from roboloc.sim import simulate_to_dir

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def two_floor(tmp_path_factory: pytest.TempPathFactory) -> dict[float, Path]:
    """two_floor seed 1 as simulated, and with its barometer on datums 150 m and 400 m up."""
    root = tmp_path_factory.mktemp("baro_datum")
    log = simulate_to_dir(ROOT / "examples" / "two_floor.toml", root / "log", 1)
    out = {0.0: log}
    for shift in (150.0, 400.0):
        d = root / f"shift{shift:g}"
        shutil.copytree(log, d)
        b = pd.read_csv(d / "baro.csv")
        b["height_m"] += shift
        b.to_csv(d / "baro.csv", index=False)
        out[shift] = d
    return out


def _cfg() -> RunConfig:
    return RunConfig.load(overrides={"filter": "ekf"})


def test_offset_prior_from_the_data_in_closed_form(two_floor: dict[float, Path]) -> None:
    """b0 = median of the first readings - the prior height; var(b0) = var(z) + (pi / 2)
    sigma^2 / k; cov(b0, x) = -cov(z, x): recomputed here from the CSV and the plan's own
    position prior."""
    plan = plan_run(read_log(two_floor[150.0]), _cfg())
    names = list(plan.state_names)
    i, z = names.index("b_baro"), 2
    assert "baro_offset_from" in plan.resolved["motion_details"]
    b = pd.read_csv(two_floor[150.0] / "baro.csv")
    t0 = float(plan.stream.times[0])
    b = b[b["t"] >= t0 - 1e-8]
    window = plan.config.prior.window
    k = max(int((b["t"] <= t0 + window).sum()), min(10, len(b)))
    med = float(np.median(b["height_m"].to_numpy()[:k]))
    m, P = plan.prior.mean, plan.prior.cov
    assert m[i] == pytest.approx(med - m[z], abs=1e-9)
    sig2 = float(plan.build_context.noise.family["baro"].var)
    assert P[i, i] == pytest.approx(P[z, z] + 0.5 * math.pi * sig2 / k, rel=1e-12)
    others = [j for j in range(len(names)) if j != i]
    np.testing.assert_allclose(P[i, others], -P[z, others], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(P, P.T)
    np.linalg.cholesky(P)  # positive definite
    # the position prior did not take the barometer's 150 m: it lies among the anchors
    anchors_z = [float(a[2]) for a in plan.build_context.anchors.values()]
    assert min(anchors_z) - BARO_DATUM_MARGIN < m[z] < max(anchors_z) + BARO_DATUM_MARGIN


def test_a_barometer_on_the_anchors_datum_keeps_the_configured_prior(
    two_floor: dict[float, Path],
) -> None:
    plan = plan_run(read_log(two_floor[0.0]), _cfg())
    i = list(plan.state_names).index("b_baro")
    assert "baro_offset_from" not in plan.resolved.get("motion_details", {})
    assert plan.prior.mean[i] == plan.build_context.noise.family["baro"].mean == 0.0
    assert plan.prior.cov[i, i] == plan.config.bias.baro_sigma0**2


def test_the_estimate_does_not_depend_on_the_barometer_datum(
    two_floor: dict[float, Path],
) -> None:
    """Two datums 250 m apart, both refuted: the offset state takes the difference, the
    trajectory and its covariance are the same (the barometer is linear in z + b)."""
    a = localize(two_floor[150.0], _cfg())
    b = localize(two_floor[400.0], _cfg())
    i = list(a.state_names).index("b_baro")
    np.testing.assert_allclose(b.result.mean[:, :3], a.result.mean[:, :3], atol=1e-6)
    np.testing.assert_allclose(b.result.cov[:, :3, :3], a.result.cov[:, :3, :3], atol=1e-8)
    np.testing.assert_allclose(b.result.mean[:, i] - a.result.mean[:, i], 250.0, atol=1e-6)
    acc = a.result.traces["baro"].accepted
    assert acc.mean() > 0.95  # with the configured prior: none accepted


def test_a_refuted_datum_costs_little_accuracy(two_floor: dict[float, Path]) -> None:
    """Seed 1: the run with the barometer 150 m up is within 5 mm of the run on the
    anchors' datum (0.0698 against 0.0693 m; 0.637 m when the configured prior was kept)."""
    log = read_log(two_floor[0.0])
    truth = log.truth
    errs = []
    for shift in (0.0, 150.0):
        est = localize(two_floor[shift], _cfg())
        t = est.result.t
        tr = np.c_[[np.interp(t, truth["t"], truth[c]) for c in ("x", "y", "z")]].T
        errs.append(float(np.sqrt(np.mean(np.sum((est.result.mean[:, :3] - tr) ** 2, axis=1)))))
    assert errs[1] < errs[0] + 0.005


def test_without_an_offset_state_a_refuted_barometer_is_left_out(
    two_floor: dict[float, Path], caplog: pytest.LogCaptureFixture
) -> None:
    """With no offset state (here ``bias.baro = false``; before 19 Dec the error-state EKF
    had none) a barometer on another datum would be gated throughout (the UTIL flight: 3,424
    of 3,424, 819 "divergence" windows). With every table selected it is left out with a
    warning; asked for by name it is a one-line error."""
    from roboloc.errors import ConfigError

    over = {"filter": "ekf", "motion.error_state": True, "bias.jump_time": 0.0, "bias.baro": False}
    with caplog.at_level("WARNING"):
        plan = plan_run(read_log(two_floor[150.0]), RunConfig.load(overrides=over))
    assert "baro" not in plan.resolved["sensors"] and "baro" in plan.resolved["sensors_unused"]
    assert plan.resolved["baro_bias_from"].startswith("left out: its first readings")
    with_state = plan_run(
        read_log(two_floor[150.0]), RunConfig.load(overrides={**over, "bias.baro": "auto"})
    )
    assert "b_baro" in with_state.state_names  # the error-state EKF takes the offset state
    assert "baro: left out" in caplog.text and "bias.baro = true" in caplog.text
    kept = plan_run(read_log(two_floor[0.0]), RunConfig.load(overrides=over))
    assert "baro" in kept.resolved["sensors"]  # on the anchors' datum it is used
    # (named sensors: the start-heading fit is not tried, so a heading is given)
    named = {**over, "sensors": ["uwb_range", "imu", "qr", "baro"], "prior.heading_sigma": 0.5}
    with pytest.raises(ConfigError, match="sensors: 'baro' cannot be used: its first readings"):
        plan_run(read_log(two_floor[150.0]), RunConfig.load(overrides=named))
