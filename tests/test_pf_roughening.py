"""The particle filter's gyro-bias roughening (``particles.gyro_roughening``).

A static parameter carried by particles loses its diversity at every resampling; an
artificial random walk (roughening, Gordon, Salmond and Smith 1993) keeps it. Checked here:

* the pipeline gives the PF's gyro bias states the walk hypot(``bias.gyro_bias_walk``,
  ``particles.gyro_roughening``) and the EKF / UKF the configured walk alone;
* on the seed of ``examples/self_navigation.toml`` where the PF without it lost its heading
  (seed 5: 0.329 m, 11 recoveries; docs/particle.md) it stays on track (< 0.12 m, no
  recovery);
* a negative value is a one-line error naming the key.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from roboloc.errors import ConfigError
from roboloc.eval.run import evaluate_estimate
from roboloc.io import read_log
from roboloc.io.estimate import write_estimate
from roboloc.pipeline import RunConfig, localize
from roboloc.pipeline.localize import plan_run
from roboloc.sim import simulate_to_dir

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def nav_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("rough") / "nav5"
    simulate_to_dir(ROOT / "examples" / "self_navigation.toml", out, 5)
    return out


def _gyro_walk(plan: object) -> float:
    motion = plan.model.motion  # type: ignore[attr-defined]
    while not hasattr(motion, "gyro_bias_walk") and hasattr(motion, "base"):
        motion = motion.base
    return float(motion.gyro_bias_walk)


@pytest.mark.parametrize(
    ("filt", "walk", "want"),
    [("pf", 0.0, 3e-4), ("pf", 4e-4, 5e-4), ("ekf", 0.0, 0.0), ("ukf", 4e-4, 4e-4)],
)
def test_the_pf_gyro_walk_adds_the_roughening(
    nav_log: Path, filt: str, walk: float, want: float
) -> None:
    log = read_log(nav_log)
    cfg = RunConfig.from_dict(overrides={"filter": filt, "bias.gyro_bias_walk": walk})
    assert cfg.particles.gyro_roughening == 3e-4
    assert _gyro_walk(plan_run(log, cfg)) == pytest.approx(want, rel=1e-12)


def test_the_pf_keeps_the_heading_on_the_seed_it_lost(nav_log: Path, tmp_path: Path) -> None:
    est = localize(nav_log, RunConfig.load(overrides={"filter": "pf"}))
    out = write_estimate(est, tmp_path / "est", overwrite=True)
    m = evaluate_estimate(out, nav_log, bound=False).metrics
    assert m["rmse_m"] < 0.12, m["rmse_m"]
    assert not [e for e in est.result.events if e.kind == "recovery"]
    assert math.isfinite(m["nees_mean"])


def test_a_negative_roughening_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="gyro_roughening"):
        RunConfig.from_dict(overrides={"particles.gyro_roughening": -1e-4})
