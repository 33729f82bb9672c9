"""The bias-state bound with the step process of the true bias path (issue 10: an honest
yardstick when a link goes NLOS).

Independent answers:

* a linear-Gaussian model, where the PCRLB is the Kalman filter's covariance: FilterPy's
  ``KalmanFilter`` given Q plus the step variances at the step epochs;
* the simulator's own record of the true bias path: ``bias_process.walk_rate_m2_s`` is the
  mean of (b_{k+1} - b_k)^2 / dt over the sensor's epochs (``sim.truthmodel._walk_rate`` on the
  path the simulator computed from the geometry), so the steps the bound reads back from the
  stored NLOS intervals must sum to rate x N x dt on those epochs. Two overlapping obstacles of
  different material make the excess change *within* a blocked run, which a record of one mean
  per blocked run gets wrong;
* a filter that holds a bias constant between the steps beats the former random-walk stand-in
  but not the step bound.
"""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest

from conftest import linear_bias_case
from roboloc.errors import DataError, ShapeError
from roboloc.eval import pcrlb
from roboloc.eval.truth import Q_BIAS_STATES, Q_BIAS_WALK, bias_step_variances, true_bound
from roboloc.pipeline import RunConfig, localize
from roboloc.sim import simulate_to_dir

# --------------------------------------------------------------------------------------------
# linear-Gaussian: the step bound == FilterPy's KF covariance with Q + steps at the step epochs
# --------------------------------------------------------------------------------------------


def _linear_case():
    motion, sched, P0, dt = linear_bias_case((0.0, 0.0), 120)
    jumps = np.zeros((len(sched), motion.dim))
    jumps[30, 4] = 0.6**2  # bias 1 steps by 0.6 m, later bias 2 by 1.0 m and back
    jumps[55, 5] = 1.0
    jumps[90, 5] = 1.0
    return motion, sched, P0, dt, jumps


@pytest.mark.parametrize("form", ["auto", "covariance"])
def test_step_bound_equals_filterpy_kf_covariance(form):
    from filterpy.kalman import KalmanFilter as FPKF

    motion, sched, P0, dt, jumps = _linear_case()
    n = motion.dim
    B = pcrlb(
        motion, sched, np.zeros((len(sched), n)), np.linalg.inv(P0), form=form, jump_var=jumps
    )
    kf = FPKF(dim_x=n, dim_z=2)
    kf.P = P0.copy()
    kf.F = motion.F(None, None, dt)
    Q = motion.Q(None, None, dt)
    for k, (_, _, sensors) in enumerate(sched):
        kf.predict(Q=Q + np.diag(jumps[k]))
        for s in sensors:
            kf.update(np.zeros(2), R=s.R(None), H=s.H(None))
        np.testing.assert_allclose(B[k], kf.P, rtol=1e-8, atol=1e-12)
    # the step is felt: bias 1's bound jumps at epoch 30, and without the steps it never does
    B0 = pcrlb(motion, sched, np.zeros((len(sched), n)), np.linalg.inv(P0), form=form)
    assert B[30, 4, 4] > 3.0 * B0[30, 4, 4]
    np.testing.assert_allclose(B[:30], B0[:30], rtol=1e-12, atol=0.0)


def test_step_variances_are_checked():
    motion, sched, P0, _, jumps = _linear_case()
    X = np.zeros((len(sched), motion.dim))
    with pytest.raises(ShapeError, match="jump_var: expected shape"):
        pcrlb(motion, sched, X, np.linalg.inv(P0), jump_var=jumps[:-1])
    bad = jumps.copy()
    bad[3, 4] = -1.0
    with pytest.raises(DataError, match="jump_var: expected finite variances"):
        pcrlb(motion, sched, X, np.linalg.inv(P0), jump_var=bad)


# --------------------------------------------------------------------------------------------
# the steps read back from the truth == the simulator's bias path
# --------------------------------------------------------------------------------------------

_SCENARIO = """
name = "two_materials"
dims = 2
tag_height = 0.3
duration = 20.0
[world]
preset = "paper_lab"
anchor_height = 2.0
[[world.obstacles]]
kind = "box"
name = "cabinet"
min = [6.0, 2.0, 0.0]
max = [8.0, 3.0, 2.2]
nlos_bias = 0.25
[[world.obstacles]]
kind = "box"
name = "pillar"
min = [6.8, 0.6, 0.0]
max = [7.2, 3.0, 2.2]
nlos_bias = 0.4
[trajectory]
kind = "polar_pattern"
speed = 1.0
rate_hz = 100.0
outer_radius = 1.5
n_rays = 8
accel = 4.0
dwell = 0.5
[sensors.uwb_range]
rate_hz = 10.0
dropout = 0.0
noise = { family = "gaussian", sigma = 0.1, bias = 0.05 }
nlos = { family = "nlos", bias_mean = 0.3 }
"""


@pytest.fixture(scope="module")
def steps_log(tmp_path_factory):
    d = tmp_path_factory.mktemp("steps")
    (d / "s.toml").write_text(_SCENARIO, encoding="utf-8")
    out = simulate_to_dir(d / "s.toml", d / "log", seed=3)
    truth = json.loads((out / "truth_model.json").read_text(encoding="utf-8"))
    cfg = RunConfig.from_dict({"filter": "ekf", "sensors": ["uwb_range"]})
    return out, truth, localize(out, cfg)


def test_steps_sum_to_the_simulated_paths_variation(steps_log):
    _, truth, _ = steps_log
    per = truth["sensors"]["uwb_range"]["per_anchor"]
    rate_hz = float(truth["sensors"]["uwb_range"]["rate_hz"])
    bp = truth["bias_process"]["uwb_range"]
    levels = 0
    for a, e in per.items():
        N = int(e["epochs"])
        te = np.arange(N) / rate_hz  # the sensor's epochs (the trajectory starts at 0)
        s = bias_step_variances(truth, [f"uwb_range/{a}"], te)[:, 0]
        want = float(bp[a]["walk_rate_m2_s"]) * (N - 1) / rate_hz
        assert float(np.sum(s)) == pytest.approx(want, rel=1e-9, abs=1e-12), a
        iv = e["nlos_intervals_s"]
        levels += sum(  # blocked runs split where the obstacles' excess changes
            1 for p, q in itertools.pairwise(iv) if q[0] - p[1] < 1.5 / rate_hz
        )
    assert levels >= 1  # the pillar changes the excess inside a blocked run
    assert sum(len(e["nlos_intervals_s"]) for e in per.values()) >= 3


def test_step_bound_is_between_the_known_bias_and_no_better_than_a_step_tracker(steps_log):
    out, truth, est = steps_log
    known = true_bound(out, est.stream, bias="known")
    steps = true_bound(out, est.stream, bias="states")
    walk = true_bound(out, est.stream, bias="walk")
    assert not isinstance(known, str) and not isinstance(steps, str)
    assert not isinstance(walk, str)
    assert Q_BIAS_STATES in steps.label and Q_BIAS_WALK in walk.label
    tr = [float(np.mean(np.trace(b.bound[:, :2, :2], axis1=1, axis2=2))) for b in (known, steps)]
    assert tr[0] < tr[1]  # unknown biases cost information
    # between the steps the step bound's bias is constant, the walk's keeps wandering: the
    # walk bound is larger wherever no step has happened since the start
    s0 = bias_step_variances(truth, [f"uwb_range/{a}" for a in ("A1", "A2", "A3", "A4")], steps.t)
    first = int(np.flatnonzero(np.any(s0 > 0, axis=1))[0])
    assert first > 20
    k = first - 1
    assert np.trace(steps.bound[k, :2, :2]) < np.trace(walk.bound[k, :2, :2])


def test_compiled_step_bound_equals_reference(steps_log):
    out, _, est = steps_log
    for bias in ("states", "walk"):
        ref = true_bound(out, est.stream, bias=bias, backend="reference")
        got = true_bound(out, est.stream, bias=bias, backend="compiled")
        assert not isinstance(ref, str) and not isinstance(got, str)
        assert got.label == ref.label
        scale = np.max(np.abs(ref.bound), axis=(1, 2))[:, None, None]
        assert float(np.max(np.abs(got.bound - ref.bound) / scale)) <= 1e-9
