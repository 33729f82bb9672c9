"""The 3-D strapdown motion on the compiled Gaussian backend (kind ``MOTION_INERTIAL3D``).

Independent answers: ``Inertial3D.f`` / ``F`` / ``Q`` in numpy (themselves checked against
finite differences and ``Inertial3D.sample`` in ``tests/test_inertial3d.py``) on random states
up to a half turn, and the reference EKF / UKF stepped in Python (``backend="reference"``) on
the run ``roboloc run`` plans for a simulated two_floor log: the 3-D inertial model with one
bias state per anchor (``RangeBiasMotion``), Student-t updates, gates, bias jumps and
re-acquisition, barometer, QR fixes and RSSI; and the Python ``OnlineFilter`` for the compiled
single steps of a streaming session.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from roboloc.core.belief import Gaussian
from roboloc.core.model import StateSpaceModel
from roboloc.core.stream import Stream
from roboloc.errors import ModelError
from roboloc.filters.backends import select_backend
from roboloc.filters.ekf import ExtendedKalmanFilter
from roboloc.filters.particle import ParticleFilter
from roboloc.filters.run import run_filter
from roboloc.filters.ukf import UnscentedKalmanFilter
from roboloc.io.log import Log, read_log
from roboloc.models import UwbRange
from roboloc.models._blocks import motion_F, motion_f, motion_Q
from roboloc.models._spec import MOTION_INERTIAL3D
from roboloc.models.augment import RangeBiasMotion
from roboloc.models.inertial3d import GRAVITY, Inertial3D
from roboloc.pipeline import RunConfig, plan_run
from roboloc.sim import simulate_to_dir

TWO_FLOOR = Path(__file__).resolve().parents[1] / "examples" / "two_floor.toml"
#: Seconds of the simulated log the backends are compared on (the lift to the upper floor,
#: its eight 1 m bias steps and their re-acquisition included).
CLIP_S = 40.0


@pytest.mark.parametrize("error_state", [False, True])
@pytest.mark.parametrize("bias", [True, False])
def test_blocks_equal_the_numpy_model(bias: bool, error_state: bool) -> None:
    """f, F and Q of the compiled kind equal Inertial3D's on 600 random cases (attitudes from
    1e-6 rad to near a half turn, with appended random-walk states), to round-off, over the
    rotation vector and over the local attitude error (the PCRLB's 3-D IMU model)."""
    rng = np.random.default_rng(11)
    base = Inertial3D(0.03, 0.004, 2e-3, 3e-4, bias=bias, error_state=error_state)
    motion = RangeBiasMotion(base, 3, 0.05)
    spec = motion.compiled_spec()
    assert spec is not None and spec.kind == MOTION_INERTIAL3D and spec.dim == base.dim + 3
    n = spec.dim
    for _ in range(600):
        x = rng.normal(size=n)
        ax = rng.normal(size=3)
        x[6:9] = ax / np.linalg.norm(ax) * rng.choice([1e-6, 0.3, 1.5, 3.1])
        u = rng.normal(size=6)
        u[2] += GRAVITY
        dt = float(rng.choice([1e-3, 0.01, 0.1]))
        for fn, ref, shape in (
            (motion_f, motion.f, (n,)),
            (motion_F, motion.F, (n, n)),
            (motion_Q, motion.Q, (n, n)),
        ):
            out = np.full(shape, np.nan)
            fn(spec.kind, spec.params, x, u, dt, out)
            want = ref(x, u, dt)
            np.testing.assert_allclose(out, want, rtol=0, atol=1e-12 * max(1.0, np.abs(want).max()))


def _clip(log: Log, t_max: float) -> Log:
    """The log's first ``t_max`` seconds (every table, the truth included)."""

    def cut(df):  # type: ignore[no-untyped-def]
        return df[df["t"] <= t_max].reset_index(drop=True) if "t" in df.columns else df

    return dataclasses.replace(
        log, truth=cut(log.truth), tables={k: cut(v) for k, v in log.tables.items()}
    )


@pytest.fixture(scope="module")
def two_floor(tmp_path_factory: pytest.TempPathFactory) -> Log:
    log = read_log(simulate_to_dir(TWO_FLOOR, tmp_path_factory.mktemp("floors") / "log", seed=1))
    return _clip(log, CLIP_S)


@pytest.mark.parametrize("filt", ["ekf", "ukf"])
def test_planned_two_floor_run_equals_the_reference(two_floor: Log, filt: str) -> None:
    """The default ``roboloc run`` plan of a 3-D log (inertial3d with range-bias states): the
    compiled run equals the reference to round-off, gates and re-acquisitions included."""
    plan = plan_run(two_floor, RunConfig.load(overrides={"filter": filt}))
    assert type(plan.model.motion) is RangeBiasMotion
    assert type(plan.model.motion.base) is Inertial3D
    cfg = plan.config
    kw = {"t0": plan.t0, "u0": plan.u0, "gate_prob": plan.gate_prob, "on_nan": cfg.on_nan}
    fast = run_filter(plan.filt, plan.model, plan.prior, plan.stream, backend="compiled", **kw)
    ref = run_filter(plan.filt, plan.model, plan.prior, plan.stream, backend="reference", **kw)
    assert fast.backend == "gaussian" and ref.backend == "reference"
    # measured: 3.5e-14 (EKF) / 1.3e-13 (UKF) on the means, 1.4e-15 on the covariances
    np.testing.assert_allclose(fast.mean, ref.mean, rtol=0, atol=1e-9)
    np.testing.assert_allclose(fast.cov, ref.cov, rtol=0, atol=1e-12)
    assert fast.n_gated == ref.n_gated and sum(fast.n_gated.values()) >= 5
    for name in ref.traces:
        np.testing.assert_allclose(fast.traces[name].nis, ref.traces[name].nis, atol=1e-6)
    # the lift's bias steps were re-acquired on both paths, at the same updates
    events = [(e.kind, e.row) for e in ref.events]
    assert [(e.kind, e.row) for e in fast.events] == events
    assert any(kind == "reacquisition" for kind, _ in events)


def _range_model() -> StateSpaceModel:
    anchors = [(0.0, 0.0, 2.5), (5.0, 0.0, 0.5), (5.0, 4.0, 2.5), (0.0, 4.0, 0.5)]
    motion = Inertial3D(0.05, 0.005, 1e-3, 1e-4)
    sensors = {f"r/{i}": UwbRange(a, motion.dim, dims=3) for i, a in enumerate(anchors)}
    return StateSpaceModel(motion, sensors, frozenset({"imu"}))


def test_backend_choice() -> None:
    model = _range_model()
    prior = Gaussian(np.r_[1.0, 1.0, 1.0, np.zeros(12)], 0.01 * np.eye(15))
    for filt in (ExtendedKalmanFilter(), UnscentedKalmanFilter()):
        assert select_backend(filt, model, prior, "auto").name == "gaussian"
    # the particle filter keeps its own sampler of the 3-D motion
    assert select_backend(ParticleFilter(200), model, prior, "auto").name == "particle"


def test_missing_control_is_the_reference_error() -> None:
    model = _range_model()
    prior = Gaussian(np.r_[1.0, 1.0, 1.0, np.zeros(12)], 0.01 * np.eye(15))
    stream = Stream.merge({"r/0": (np.array([0.0, 0.01]), np.array([[2.0], [2.0]]))})
    msgs = []
    for backend in ("reference", "compiled"):
        with pytest.raises(ModelError) as exc:
            run_filter(ExtendedKalmanFilter(), model, prior, stream, backend=backend)
        msgs.append(str(exc.value))
    assert msgs[0] == msgs[1] and "Inertial3D needs the IMU control" in msgs[0]


@pytest.mark.parametrize("filt_cls", [ExtendedKalmanFilter, UnscentedKalmanFilter])
def test_streamed_steps_equal_the_python_online_filter(filt_cls: type) -> None:
    """The compiled single steps of a streaming session (roboloc.online) on the 3-D strapdown
    model equal the Python OnlineFilter, and without a control before the first prediction
    both raise the reference's ModelError."""
    from roboloc.filters.online import OnlineFilter
    from roboloc.online._engine import compiled_engine

    model = _range_model()
    prior = Gaussian(np.r_[1.0, 1.0, 1.0, np.zeros(12)], np.diag([0.01] * 6 + [1e-4] * 9))
    rng = np.random.default_rng(2)
    u = np.r_[0.2, -0.1, GRAVITY, 0.01, 0.02, 0.8]
    events = [(0.01 * k, "imu", u + 0.05 * rng.normal(size=6)) for k in range(1, 200, 5)]
    events += [(0.01 * k + 0.003, f"r/{k % 4}", np.array([2.5 + 0.05 * k])) for k in range(200)]
    events.sort(key=lambda e: e[0])
    fast = compiled_engine(filt_cls(), model, prior, 0.0, u0=u)
    assert not isinstance(fast, str), fast
    ref = OnlineFilter(filt_cls(), model, prior, t0=0.0, u0=u)
    for t, name, z in events:
        fast.process(t, name, z)
        ref.process(t, name, z)
        np.testing.assert_allclose(fast.mean, ref.mean, rtol=0, atol=1e-9)
    np.testing.assert_allclose(fast.mean, ref.mean, rtol=0, atol=1e-9)
    np.testing.assert_allclose(fast.cov, ref.cov, rtol=0, atol=1e-12)
    msgs = []
    for eng in (
        compiled_engine(filt_cls(), model, prior, 0.0),
        OnlineFilter(filt_cls(), model, prior, t0=0.0),
    ):
        assert not isinstance(eng, str)
        with pytest.raises(ModelError) as exc:
            eng.process(0.05, "r/0", np.array([2.0]))
        msgs.append(str(exc.value))
    assert msgs[0] == msgs[1] and "Inertial3D needs the IMU control" in msgs[0]
