"""The true-model bound with bias states / NLOS-Fisher updates in one compiled loop.

Independent answer: the reference path of ``true_bound`` (``backend="reference"``): the
epoch-by-epoch Python recursion ``pcrlb`` over ``Epoch`` objects built by ``epoch_schedule``,
``_nlos_schedule`` and ``_augment_bias``, which the compiled path does not use.
"""

from __future__ import annotations

import numpy as np
import pytest

from roboloc.eval.truth import (
    Q_BIAS,
    Q_BIAS_OTHER,
    Q_BIAS_STATES,
    Q_BIAS_WALK,
    Q_NLOS_FISHER,
    true_bound,
)
from roboloc.io import read_log
from roboloc.pipeline import RunConfig, localize
from roboloc.sim import simulate_to_dir

_HEAD = """
name = "lab_compiled_bound"
dims = 2
tag_height = 0.3
duration = 12.0
[world]
preset = "paper_lab"
anchor_height = 2.0
[[world.obstacles]]
kind = "box"
name = "cabinet"
min = [7.6, 2.3, 0.0]
max = [8.0, 3.6, 2.2]
nlos_bias = 0.25
[trajectory]
kind = "polar_pattern"
speed = 1.0
rate_hz = 100.0
outer_radius = 0.5
n_rays = 8
accel = 4.0
dwell = 0.5
"""

RANGES = (
    _HEAD
    + """
[sensors.uwb_range]
rate_hz = 10.0
dropout = 0.05
noise = { family = "gaussian", sigma = 0.1, bias = 0.05 }
nlos = { family = "nlos", bias_mean = 0.3 }
"""
)

TDOA = (
    _HEAD
    + """
[sensors.uwb_tdoa]
rate_hz = 10.0
reference_anchor = "A2"
noise = { family = "gaussian", sigma = 0.08, bias = -0.02 }
nlos = { family = "nlos", bias_mean = 0.3 }
"""
)


IMU = (
    RANGES
    + """
[sensors.imu]
rate_hz = 100.0
accel_sigma = 0.05
gyro_sigma = 0.005
accel_bias = [0.02, -0.01, 0.0]
gyro_bias = [0.0, 0.0, 0.001]
"""
)


def _log(
    tmp_path_factory: pytest.TempPathFactory, text: str, kind: str, seed: int, imu: bool = False
):
    d = tmp_path_factory.mktemp(kind)
    (d / "s.toml").write_text(text, encoding="utf-8")
    out = simulate_to_dir(d / "s.toml", d / "log", seed=seed)
    sensors = ["imu", kind] if imu else [kind]
    cfg = RunConfig.from_dict({"filter": "ekf", "sensors": sensors, "bias": {kind: False}})
    return out, localize(out, cfg).stream


@pytest.fixture(scope="module")
def ranges(tmp_path_factory: pytest.TempPathFactory):
    return _log(tmp_path_factory, RANGES, "uwb_range", 5)


@pytest.fixture(scope="module")
def tdoa(tmp_path_factory: pytest.TempPathFactory):
    return _log(tmp_path_factory, TDOA, "uwb_tdoa", 7)


def _rates(out) -> list[float]:
    from roboloc.eval.truth import read_truth

    d = read_truth(out)
    assert d is not None
    bp = d["bias_process"]
    return [
        float(e["walk_rate_m2_s"])
        for k in ("uwb_range", "uwb_tdoa")
        for e in bp.get(k, {}).values()
    ]


def _check(out, stream, kind: str, n: int = 4, bias: str = "states") -> None:
    # every pair of treatments, the compiled loop against the Python recursion
    for nlos in ("fisher", "los"):
        ref = true_bound(out, stream, nlos=nlos, bias=bias, backend="reference")
        got = true_bound(out, stream, nlos=nlos, bias=bias, backend="compiled")
        assert not isinstance(ref, str) and not isinstance(got, str)
        q = Q_BIAS_STATES if bias == "states" else Q_BIAS_WALK
        assert q in got.label and got.label == ref.label
        np.testing.assert_array_equal(got.t, ref.t)
        assert got.bound.shape == ref.bound.shape == (ref.t.size, n, n)
        # 1e-9 relative to each epoch's matrix (entries that are round-off zeros included)
        scale = np.max(np.abs(ref.bound), axis=(1, 2))[:, None, None]
        err = np.abs(got.bound - ref.bound) / scale
        assert float(np.max(err)) <= 1e-9, float(np.max(err))
        dg, dr = (np.diagonal(b.bound, axis1=1, axis2=2) for b in (got, ref))
        np.testing.assert_allclose(dg, dr, rtol=1e-9, atol=0.0)
        # the default picks the compiled loop and reads an already-read log the same
        dflt = true_bound(out, stream, nlos=nlos, bias=bias, log=read_log(out))
        assert not isinstance(dflt, str)
        np.testing.assert_array_equal(dflt.bound, got.bound)
    fis = true_bound(out, stream, bias=bias, backend="compiled")
    assert not isinstance(fis, str)
    if Q_NLOS_FISHER in fis.label:  # the NLOS slots changed the bound
        los = true_bound(out, stream, nlos="los", bias=bias, backend="compiled")
        assert not isinstance(los, str)
        assert np.mean(np.trace(fis.bound[:, :2, :2], axis1=1, axis2=2)) > np.mean(
            np.trace(los.bound[:, :2, :2], axis1=1, axis2=2)
        )


def _with_rates(out, dest, rates: list[float]):
    """A copy of the log whose truth gives the range anchors these bias walk rates."""
    import json
    import shutil

    shutil.copytree(out, dest)
    p = dest / "truth_model.json"
    d = json.loads(p.read_text(encoding="utf-8"))
    for e, r in zip(d["bias_process"]["uwb_range"].values(), rates, strict=True):
        e["walk_rate_m2_s"] = r
    p.write_text(json.dumps(d), encoding="utf-8")
    return dest


def test_range_bias_states_compiled_equals_reference(ranges, tmp_path) -> None:
    out, stream = ranges
    assert len(_rates(out)) == 4
    _check(out, stream, "uwb_range")
    _check(out, stream, "uwb_range", bias="walk")
    # the walk stand-in, one walk rate per anchor: no compiled motion of its own (the spec
    # carries one rate); F and Q from the model's own F / Q per interval
    walk = _with_rates(out, tmp_path / "walk", [0.0, 1e-4, 4e-4, 9e-3])
    assert len(set(_rates(walk))) == 4
    fis = true_bound(walk, stream, bias="walk", backend="compiled")
    assert not isinstance(fis, str) and Q_NLOS_FISHER in fis.label  # A2 behind the cabinet
    _check(walk, stream, "uwb_range", bias="walk")


def test_tdoa_bias_states_compiled_equals_reference(tdoa) -> None:
    out, stream = tdoa
    assert len(_rates(out)) == 3  # one bias state per pair A2-A1, A2-A3, A2-A4
    _check(out, stream, "uwb_tdoa")
    _check(out, stream, "uwb_tdoa", bias="walk")


def test_imu_driven_bound_with_bias_states_compiled_equals_reference(tmp_path_factory) -> None:
    """The IMU-driven bound (planar inertial with accelerometer / gyro bias states, the IMU
    readings as controls) with range bias states: a nonlinear motion in the compiled loop."""
    out, stream = _log(tmp_path_factory, IMU, "uwb_range", 3, imu=True)
    got = true_bound(out, stream, backend="compiled")
    assert not isinstance(got, str) and "planar inertial" in got.label
    _check(out, stream, "uwb_range", n=5)


def test_3d_imu_bound_with_bias_states_compiled_equals_reference(tmp_path_factory, tmp_path):
    """The 3-D strapdown bound (Inertial3D over the local attitude error, kind
    MOTION_INERTIAL3D) with range bias states, on 15 s of two_floor: one walk rate (the spec
    carries it) and one rate per anchor (the kernel adds them to Q, ``_walk_rates``)."""
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "examples" / "two_floor.toml").read_text(
        encoding="utf-8"
    )
    assert "\nduration" not in text
    d = tmp_path_factory.mktemp("floors")
    (d / "s.toml").write_text(text.replace("dims = 3\n", "dims = 3\nduration = 15.0\n", 1))
    out = simulate_to_dir(d / "s.toml", d / "log", seed=1)
    cfg = RunConfig.from_dict(
        {
            "filter": "ekf",
            "sensors": ["imu", "uwb_range"],
            "bias": {"uwb_range": False},
            "prior": {"heading": 0.13, "heading_sigma": 0.1},  # only the stream is used
        }
    )
    stream = localize(out, cfg).stream
    assert len(set(_rates(out))) > 1  # the upper anchors' NLOS: rates per anchor
    got = true_bound(out, stream, backend="compiled")
    assert not isinstance(got, str) and "strapdown" in got.label, got
    _check(out, stream, "uwb_range", n=9)  # the slab's steps
    # the walk stand-in: one rate for all (two_floor's own fitted rate over the whole run):
    # the spec carries it
    one = _with_rates(out, tmp_path / "one", [0.0297] * 8)
    assert len(set(_rates(one))) == 1
    _check(one, stream, "uwb_range", n=9, bias="walk")
    mixed = _with_rates(out, tmp_path / "mixed", [0.0, 1e-4, 4e-4, 9e-3, 1e-3, 2e-3, 0.0, 5e-3])
    _check(mixed, stream, "uwb_range", n=9, bias="walk")
    # a slow common walk puts cond(Q) between 1e5 and 1e8, where the information form lost
    # up to 1e-3 of the bound (INFO_FORM_MAX_COND was 1e8): the two recursions agree, and a
    # change of 1e-10 in one rate moves the bound by no more than round-off allows
    slow = _with_rates(out, tmp_path / "slow", [3e-3] * 8)
    _check(slow, stream, "uwb_range", n=9, bias="walk")
    near = _with_rates(out, tmp_path / "near", [3e-3] * 7 + [3.0000001e-3])
    a, b = (true_bound(x, stream, bias="walk", backend="compiled") for x in (slow, near))
    assert not isinstance(a, str) and not isinstance(b, str)
    scale = np.max(np.abs(a.bound), axis=(1, 2))[:, None, None]
    assert float(np.max(np.abs(a.bound - b.bound) / scale)) < 1e-6
    # the barometer's simulated offset (0.2 m) has no bias state: the label says it is known
    assert Q_BIAS_OTHER.format(names="baro") not in got.label
    cfg = RunConfig.from_dict({"filter": "ekf", "sensors": ["uwb_range", "baro"]})
    lab = true_bound(out, localize(out, cfg).stream)
    assert not isinstance(lab, str)
    assert Q_BIAS_OTHER.format(names="baro") in lab.label and Q_BIAS not in lab.label


def test_information_form_threshold_is_one_value() -> None:
    from roboloc.eval import _compiled, bounds

    assert _compiled._MAX_COND == bounds.INFO_FORM_MAX_COND
