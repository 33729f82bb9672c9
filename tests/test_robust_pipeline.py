"""``roboloc run`` configuration of the robust update and the divergence checks.

The ``[sensor.<kind>] robust`` / ``robust_dof`` / ``robust_iterations`` and ``[divergence]``
keys reach the built filter (checked on the filter object and against a direct
:func:`~roboloc.filters.run.run_filter` with the same options); bad values are one-line
ConfigErrors naming the key.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from roboloc.errors import ConfigError
from roboloc.filters.robust import StudentT
from roboloc.filters.run import run_filter
from roboloc.pipeline import RunConfig
from roboloc.pipeline.localize import plan_run, run_plan
from roboloc.sim import simulate_to_dir

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def lab_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("robust") / "lab"
    simulate_to_dir(ROOT / "examples" / "paper_lab.toml", out, 0)
    return out


@pytest.mark.parametrize("filt", ["ekf", "ukf"])
def test_robust_and_divergence_keys_reach_the_filter(lab_log: Path, filt: str) -> None:
    from roboloc.io import read_log

    log = read_log(lab_log)
    cfg = RunConfig.from_dict(
        overrides={
            "filter": filt,
            "sensors": ["uwb_range"],
            "sensor.uwb_range.robust": "student_t",
            "sensor.uwb_range.robust_dof": 3.0,
            "sensor.uwb_range.robust_iterations": 7,
            "divergence.window": 12,
            "divergence.max_sd": 25.0,
            "divergence.reinit_nis": 50.0,
        }
    )
    plan = plan_run(log, cfg)
    f = plan.filt
    assert f.robust_for("uwb_range/A1") == StudentT(3.0, 7)
    assert f.divergence.window == 12 and f.divergence.max_sd == 25.0
    assert f.divergence.reinit_nis == 50.0 and f.divergence.reinit is not None
    assert f.divergence.sd_indices == (0, 1)
    res = run_plan(plan)
    direct = run_filter(f, plan.model, plan.prior, plan.stream, t0=plan.t0, gate_prob=None)
    assert direct.mean.shape == res.mean.shape
    # auto max_sd: twice the anchors' bounding-box diagonal
    auto = plan_run(log, RunConfig.from_dict(overrides={"filter": filt}))
    assert math.isfinite(auto.filt.divergence.max_sd) and auto.filt.divergence.max_sd > 5.0
    none = plan_run(
        log,
        RunConfig.from_dict(
            overrides={"filter": filt, "sensors": ["uwb_range"], "sensor.uwb_range.robust": "none"}
        ),
    )
    assert none.filt.robust_for("uwb_range/A1") is None
    assert not np.allclose(run_plan(none).mean, res.mean)


@pytest.mark.parametrize(
    ("key", "value", "match"),
    [
        ("sensor.uwb_range.robust", "huber", "robust"),
        ("sensor.uwb_range.robust_dof", 0.0, "robust_dof"),
        ("sensor.uwb_range.robust_iterations", 0, "robust_iterations"),
        ("divergence.nis_prob", 2.0, "nis_prob"),
        ("divergence.reinit", "yes", "reinit"),
    ],
)
def test_bad_keys_are_config_errors(key: str, value: object, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        RunConfig.from_dict(overrides={key: value})


def test_pf_runs_the_student_t_of_the_robust_key(lab_log: Path) -> None:
    """``robust = "student_t"`` is one sensor model for every filter: the Gaussian filters
    approximate it by VB, the particle filter evaluates it (uwb_range; checked against
    scipy.stats.t); off, or for another filter, the Gaussian stays."""
    from scipy import stats

    from roboloc.io import read_log
    from roboloc.models.noise import Gaussian1D
    from roboloc.models.noise import StudentT as StudentTNoise

    log = read_log(lab_log)

    def noise(filt: str, **ov: object) -> dict[str, object]:
        cfg = RunConfig.from_dict(overrides={"filter": filt, **ov})
        sens = plan_run(log, cfg).model.sensors
        return {k: getattr(m, "base", m).noise for k, m in sens.items() if k.startswith("uwb")}

    pf = noise("pf")
    ranges = {k: v for k, v in pf.items() if k.startswith("uwb_range/")}
    assert len(ranges) == 4
    for fam in ranges.values():
        assert isinstance(fam, StudentTNoise)
        assert (fam.scale, fam.nu, fam.bias) == (0.1, 4.0, 0.0)
        e = np.linspace(-1.0, 1.0, 9)
        np.testing.assert_allclose(fam.logpdf(e), stats.t.logpdf(e, 4.0, scale=0.1), rtol=1e-12)
    tdoa = [v for k, v in pf.items() if k.startswith("uwb_tdoa/")]
    assert tdoa and all(isinstance(v, Gaussian1D) for v in tdoa)  # measured: stays Gaussian
    dof3 = noise("pf", **{"sensor.uwb_range.robust_dof": 3.0})
    assert all(v.nu == 3.0 for k, v in dof3.items() if k.startswith("uwb_range/"))  # type: ignore[attr-defined]
    for off in (noise("pf", **{"sensor.uwb_range.robust": "none"}), noise("ekf"), noise("grid")):
        assert all(isinstance(v, Gaussian1D) for k, v in off.items() if k.startswith("uwb_range/"))


def test_the_3d_grid_runs_the_student_t_the_2d_grid_the_gaussian() -> None:
    """The grid holds range biases only up to 2-D (their marginalisation needs a Gaussian);
    in 3-D it has none and takes the Student t of ``robust`` as the PF does."""
    from roboloc.models.noise import Gaussian1D
    from roboloc.models.noise import StudentT as StudentTNoise
    from roboloc.pipeline.noise import ResolvedNoise, robust_likelihood

    base = ResolvedNoise(
        family={"uwb_range": Gaussian1D(0.1), "qr": Gaussian1D(0.01)},
        per_id={"uwb_range": {"A1": Gaussian1D(0.2, 0.05)}},
    )
    for filt, dims, t in (
        ("grid", 3, True),
        ("grid", 2, False),
        ("pf", 2, True),
        ("ekf", 3, False),
    ):
        got = robust_likelihood(RunConfig.from_dict(overrides={"filter": filt}), base, dims)
        fam, a1 = got.family["uwb_range"], got.per_id["uwb_range"]["A1"]
        assert got.family["qr"] == Gaussian1D(0.01)  # other kinds untouched
        if t:
            assert fam == StudentTNoise(scale=0.1, nu=4.0, bias=0.0), (filt, dims)
            assert a1 == StudentTNoise(scale=0.2, nu=4.0, bias=0.05), (filt, dims)
        else:
            assert got is base, (filt, dims)


def test_the_run_records_its_bias_reacquisition(lab_log: Path) -> None:
    """``resolved.bias_reacquire`` (run.toml) says what the run does and why not."""
    from roboloc.io import read_log

    log = read_log(lab_log)

    def why(**ov: object) -> str:
        return str(plan_run(log, RunConfig.from_dict(overrides=ov)).resolved["bias_reacquire"])

    assert why(filter="ekf", sensors=["uwb_range"]).startswith(
        "after 4 consecutive gated measurements of one bias state, 0.09 m^2 added"
    )
    assert why(filter="ekf", **{"bias.reacquire_after": 0}) == "off (bias.reacquire_after = 0)"
    assert why(filter="grid", sensors=["uwb_range"]) == (
        "off: the GridFilter does not re-acquire biases"
    )
