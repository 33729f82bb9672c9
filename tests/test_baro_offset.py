"""The barometer offset state (``bias.baro``, models.sensors.Barometer ``offset_index``).

Independent answers: finite differences of h for H; the compiled form's H against the
model's; the compiled Gaussian backend against the reference loop on the same run; and the
recovery of the simulated barometer offset (examples/two_floor.toml: bias 0.2 m) within 3 of
the filter's own sd at the end of a run.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from roboloc.errors import ConfigError, ModelError
from roboloc.io.log import read_log
from roboloc.models import _spec
from roboloc.models.noise import Gaussian1D
from roboloc.models.sensors import Barometer
from roboloc.pipeline import RunConfig, localize, plan_run
from roboloc.sim import simulate_to_dir

EX = Path(__file__).resolve().parents[1] / "examples" / "two_floor.toml"
SENS = ["uwb_range", "baro"]


@pytest.fixture(scope="module")
def log_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return simulate_to_dir(EX, tmp_path_factory.mktemp("baro") / "log", seed=0)


def test_offset_model_against_finite_differences() -> None:
    b = Barometer(state_dim=8, z_index=2, noise=Gaussian1D(0.3), offset_index=7)
    x = np.arange(8.0) * 0.1
    assert b.h(x)[0] == pytest.approx(x[2] + x[7])
    eps = 1e-6
    fd = np.array([(b.h(x + eps * e)[0] - b.h(x - eps * e)[0]) / (2 * eps) for e in np.eye(8)])
    np.testing.assert_allclose(b.H(x)[0], fd, atol=1e-9)
    sp = b.compiled_spec()
    assert sp is not None and int(sp.kind) == _spec.SENSOR_LINEAR
    np.testing.assert_allclose(np.asarray(sp.params[2:10]), b.H(x)[0])
    # a known offset in the noise mean has no SENSOR_LINEAR form (h = H x has no constant)
    assert Barometer(8, 2, Gaussian1D(0.3, 0.2), offset_index=7).compiled_spec() is None
    assert Barometer(8, 2, Gaussian1D(0.3, 0.2)).h(x)[0] == pytest.approx(x[2] + 0.2)
    with pytest.raises(ModelError, match="offset_index"):
        Barometer(8, 2, Gaussian1D(0.3), offset_index=2)
    with pytest.raises(ModelError, match="offset_index"):
        Barometer(8, 2, Gaussian1D(0.3), offset_index=8)


def test_offset_state_recovers_the_simulated_offset(log_dir: Path) -> None:
    # the constant-velocity EKF on ranges and barometer (the compiled backend: fast); the
    # ranges fix z, so the barometer's offset is observable
    cfg = RunConfig.load(
        overrides={"bias.baro": True, "motion.kind": "constant_velocity", "sensors": SENS}
    )
    est = localize(log_dir, cfg)
    names = list(est.state_names)
    assert names[-1] == "b_baro" and est.resolved["baro_bias"] is True
    i = names.index("b_baro")
    # the prior: the configured bias (0) +- bias.baro_sigma0
    assert est.result.cov[0][i, i] <= cfg.bias.baro_sigma0**2 + 1e-12
    b, sd = float(est.mean[-1, i]), math.sqrt(float(est.cov[-1, i, i]))
    assert sd < 0.5 * cfg.bias.baro_sigma0  # learnt, not just the prior
    assert abs(b - 0.2) <= 3.0 * sd, (b, sd)  # the scenario's barometer bias


def test_compiled_equals_reference_with_the_offset_state(log_dir: Path) -> None:
    ov = {"bias.baro": True, "motion.kind": "constant_velocity", "sensors": SENS}
    fast = localize(log_dir, RunConfig.load(overrides={**ov, "backend": "compiled"}))
    ref = localize(log_dir, RunConfig.load(overrides={**ov, "backend": "reference"}))
    assert fast.resolved["backend"] != "reference"
    np.testing.assert_allclose(fast.mean, ref.mean, atol=1e-8)
    np.testing.assert_allclose(fast.cov, ref.cov, atol=1e-10)


def test_choice_and_refusals(log_dir: Path) -> None:
    lg = read_log(log_dir)
    off = plan_run(lg, RunConfig.load(overrides={"bias.baro": False, "sensors": SENS}))
    assert "b_baro" not in off.state_names and off.resolved["baro_bias_from"] == "config"
    auto = plan_run(lg, RunConfig.load(overrides={"sensors": SENS}))  # the default: "auto"
    assert auto.state_names[-1] == "b_baro"
    assert auto.resolved["baro_bias_from"] == "auto: no noise file gives the barometer's offset"
    # "auto" leaves it out where the state cannot go (the grid), and where a noise file
    # calibrates the barometer
    grid = plan_run(lg, RunConfig.load(overrides={"filter": "grid", "sensors": SENS}))
    assert "b_baro" not in grid.state_names
    assert grid.resolved["baro_bias_from"] == "auto: the grid filter"
    with pytest.raises(ConfigError, match=r"bias\.baro: the grid filter"):
        plan_run(
            lg, RunConfig.load(overrides={"bias.baro": True, "filter": "grid", "sensors": SENS})
        )
    with pytest.raises(ConfigError, match=r"bias\.baro: needs 'baro'"):
        plan_run(lg, RunConfig.load(overrides={"bias.baro": True, "sensors": ["uwb_range"]}))
