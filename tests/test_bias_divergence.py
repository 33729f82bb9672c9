"""A filter whose range-bias states have absorbed its position error is lost, and is caught.

With four anchors in 2-D and a free bias per anchor, a drifting IMU position can be explained
by the biases: every range still fits, no update is gated, and neither the NIS test nor the
particle filter's gate-rejection count sees anything. The campaign's particle filter on the lab
(IMU + UWB, 0.5 m/s, replicate 3) ended 27 m from the truth that way, far outside the 8.7 m x
5.9 m room, its four bias estimates at -17 to -27 m, and no divergence was reported. The bias
limits of :class:`~roboloc.filters.robust.DivergenceCheck` (a range is never much shorter than
the distance, and NLOS excess indoors stays below a few metres) fire on such a run, and the
multilateration re-initialisation brings it back.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from roboloc.errors import ConfigError
from roboloc.filters.robust import DivergenceCheck, divergence_hits
from roboloc.pipeline import RunConfig

ROOT = Path(__file__).resolve().parents[1]
ROOM_DIAGONAL = float(np.hypot(8.692, 5.866))


def _result(mean: np.ndarray) -> SimpleNamespace:
    T, n = mean.shape
    return SimpleNamespace(mean=mean, cov=np.broadcast_to(np.eye(n), (T, n, n)).copy(), traces={})


def test_bias_limits_fire_where_the_estimate_first_leaves_them() -> None:
    T = 200
    t = np.arange(T, dtype=np.float64)
    mean = np.zeros((T, 4))
    mean[:, 2] = 0.3 - 0.02 * t  # leaves [-1, 3] + 0.1 below at -0.9: epoch 61
    mean[120:, 2] = 0.0  # back inside, then out again at 150
    mean[150:, 2] = -2.0
    mean[:, 3] = 0.05 * t  # TDOA-like +-4 about 0: leaves above at epoch 81
    mean[170, :] = np.nan  # a non-finite row is its own hit, not a bias hit
    check = DivergenceCheck(
        window=0, bias_indices=(2, 3), bias_low=(-0.9, -4.0), bias_high=(3.1, 4.0)
    )
    sched = SimpleNamespace(n_epochs=T, upd_sensor=np.zeros(0, dtype=np.int64))
    hits = divergence_hits(_result(mean), sched, check, check.thresholds(1))
    bias_rows = {
        i: [k for k, why, hard in hits if why.startswith(f"bias state {i} ") and hard]
        for i in (2, 3)
    }
    # the oracle: rising edges of "outside" on the finite rows, by brute force
    for i, lo, hi in ((2, -0.9, 3.1), (3, -4.0, 4.0)):
        b = mean[:, i]
        out = [bool(np.isfinite(b[k]) and (b[k] < lo or b[k] > hi)) for k in range(T)]
        want = [k for k in range(T) if out[k] and (k == 0 or not out[k - 1])]
        assert bias_rows[i] == want
    assert bias_rows[2][:2] == [61, 150]
    assert bias_rows[3][0] == 81
    assert [k for k, why, _ in hits if why.startswith("non-finite")] == [170]
    assert not divergence_hits(
        _result(mean[:60]),
        SimpleNamespace(n_epochs=60, upd_sensor=sched.upd_sensor),
        DivergenceCheck(window=0, bias_indices=(2,), bias_low=(-0.9,), bias_high=(3.1,)),
        check.thresholds(1),
    )


def test_bad_bias_limits() -> None:
    with pytest.raises(ConfigError, match="bias_indices, bias_low and bias_high"):
        DivergenceCheck(bias_indices=(1, 2), bias_low=(-1.0,), bias_high=(3.0, 3.0))
    with pytest.raises(ConfigError, match="bias_low < bias_high"):
        DivergenceCheck(bias_indices=(1,), bias_low=(1.0,), bias_high=(0.5,))
    for key, value, what in (("bias_min", 0.5, "< 0"), ("bias_max", -1.0, "> 0")):
        with pytest.raises(ConfigError, match=rf"divergence\.{key}.*expected a number {what}"):
            RunConfig.from_dict(None, overrides={"divergence": {key: value}})


def _campaign_run(overrides: dict[str, object]) -> dict[str, object]:
    """The campaign's particle filter, lab, IMU + UWB, 0.5 m/s, replicate 3."""
    import dataclasses

    from roboloc.compare.campaign import Configuration, load_campaign
    from roboloc.compare.runner import run_one

    camp = load_campaign(ROOT / "examples" / "paper_campaign.toml")
    conf = Configuration("paper_lab", "pf", "imu+uwb_range", 2, 0.5)
    (spec,) = camp.with_axes(seeds=[3]).run_specs([conf])
    # the velocity prior of that run (0.5 m/s; since 50ff406 a run starting at rest gets
    # 0.05 m/s and this replicate no longer drifts): the limits are tested on the drift
    ov = {**spec.run_overrides, "prior.velocity_sigma_at_rest": 0.0, **overrides}
    return run_one(dataclasses.replace(spec, run_overrides=ov))


def test_a_particle_filter_lost_into_its_biases_is_caught_and_recovered() -> None:
    free = _campaign_run({"divergence": {"bias_min": -1e3, "bias_max": 1e3}})
    assert free["status"] == "ok", free["reason"]
    # the failure is real: without the limits the track leaves the room and nothing says so
    assert float(free["rmse_m"]) > ROOM_DIAGONAL / 2
    assert int(free["n_divergence"]) == 0
    default = _campaign_run({})
    assert default["status"] == "ok", default["reason"]
    assert int(default["n_divergence"]) >= 1
    assert int(default["n_recovery"]) == int(default["n_divergence"])
    # recovered: within the spread of the other replicates of this configuration (0.10 -
    # 0.60 m in docs/comparison/paper_campaign_runs.csv), far from the lost run
    assert float(default["rmse_m"]) < 0.6
