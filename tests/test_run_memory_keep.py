"""Keeping only the position block of the predicted covariance (``pred_cov_states``) and the
traces without a second copy change no number a run writes or ``roboloc evaluate`` reports.

Oracles: the same run with the whole predicted covariance (``keep="predicted"`` without a
block; ``roboloc run`` with ``PRED_COV_KEPT = "all"``, what the command did before), bit for
bit; the reference path (the Python KF / EKF / UKF step by step) to 1e-9; and
:func:`~roboloc.core.schedule.sensor_traces` (the copying assembly) for the in-place one.
No memory is asserted here (the machine is shared); ``benchmarks/product_io.py`` measures it.
"""

from __future__ import annotations

import importlib
import json
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from roboloc.cli.main import main
from roboloc.core import Gaussian, Measurement, StateSpaceModel, Stream
from roboloc.core.result import FilterResult
from roboloc.core.schedule import (
    Schedule,
    compile_stream,
    sensor_traces,
    sensor_traces_inplace,
)
from roboloc.errors import ConfigError, NumericalError
from roboloc.eval.run import evaluate_estimate
from roboloc.filters.ekf import ExtendedKalmanFilter
from roboloc.filters.run import run_filter
from roboloc.filters.ukf import UnscentedKalmanFilter
from roboloc.io.estimate import read_estimate
from roboloc.models import ConstantVelocity, PositionFix, UwbRange
from roboloc.models.augment import BiasedRange, RangeBiasMotion
from roboloc.models.noise import Gaussian1D

REPO = Path(__file__).resolve().parents[1]
A2 = [(0.0, 0.0), (8.0, 0.0), (8.0, 6.0), (0.0, 6.0)]
TRACE_FIELDS = ("t", "row", "innovation", "S", "nis", "loglik", "accepted")
gaussian = importlib.import_module("roboloc.filters.backends.gaussian")
localize_mod = importlib.import_module("roboloc.pipeline.localize")


def _bits(a: Any) -> Any:
    a = np.ascontiguousarray(a)
    return a.view(np.uint8) if a.dtype != bool else a


def assert_bits(x: Any, y: Any, what: str) -> None:
    """Equal shape, dtype and bytes (signed zeros and NaN payloads too)."""
    x, y = np.asarray(x), np.asarray(y)
    assert x.shape == y.shape and x.dtype == y.dtype, (what, x.shape, y.shape)
    assert np.array_equal(_bits(x), _bits(y)), what


def assert_same_result(a: FilterResult, b: FilterResult, *, skip: tuple[str, ...] = ()) -> None:
    for f in ("t", "mean", "cov", "mean_pred", "cov_pred", "cross"):
        if f not in skip:
            assert_bits(getattr(a, f), getattr(b, f), f)
    assert list(a.traces) == list(b.traces)
    for s in a.traces:
        for f in TRACE_FIELDS:
            assert_bits(getattr(a.traces[s], f), getattr(b.traces[s], f), f"{s}.{f}")
    assert a.events == b.events and a.n_skipped == b.n_skipped


# --------------------------------------------------------------------------------------------
# the engine: a model with range-bias states (n = 6), ranges and a position fix at mixed rates
# --------------------------------------------------------------------------------------------


def _model() -> tuple[StateSpaceModel, np.ndarray]:
    motion = RangeBiasMotion(ConstantVelocity(2, 0.5), 2, 0.01)
    sensors: dict[str, Any] = {}
    for i, a in enumerate(A2):
        r = UwbRange(a, state_dim=4, noise=Gaussian1D(0.1))
        sensors[f"uwb/{i}"] = (
            BiasedRange(r, 4 + i, 6) if i < 2 else UwbRange(a, state_dim=6, noise=Gaussian1D(0.1))
        )
    sensors["qr"] = PositionFix(state_dim=6, sigma=0.05)
    return StateSpaceModel(motion, sensors), np.array([2.0, 3.0, 0.4, -0.2, 0.05, -0.05])


def _stream(model: StateSpaceModel, x0: np.ndarray, T: int = 157, seed: int = 3) -> Stream:
    rng = np.random.default_rng(seed)
    x = x0.copy()
    ms = []
    for k in range(T):
        t = 0.1 * k
        if k:
            x = model.motion.f(x, None, 0.1) + 0.01 * rng.standard_normal(6)
        for name, s in model.sensors.items():
            every = 5 if name == "qr" else (1 if name != "uwb/3" else 2)
            if k % every == 0:
                z = np.atleast_1d(s.h(x)) + 0.05 * rng.standard_normal(int(s.dim))
                ms.append(Measurement(t, name, z))
    return Stream(ms)


@pytest.fixture(scope="module")
def case() -> tuple[StateSpaceModel, Gaussian, Stream]:
    model, x0 = _model()
    return model, Gaussian(x0 + 0.1, 0.2 * np.eye(6)), _stream(model, x0)


@pytest.mark.parametrize("filt", [ExtendedKalmanFilter(), UnscentedKalmanFilter()])
@pytest.mark.parametrize("chunk", [1, 7, 2048])
def test_block_run_equals_full_run_bit_for_bit(
    case: Any, filt: Any, chunk: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Compiled: the block of the predicted covariance is the full run's block, bit for bit,
    and every other array is the full run's, whatever the chunk of epochs per kernel call."""
    model, prior, stream = case
    full = run_filter(filt, model, prior, stream, backend="compiled", keep="predicted")
    monkeypatch.setattr(gaussian, "PRED_CHUNK", chunk)
    cut = run_filter(
        filt,
        model,
        prior,
        stream,
        backend="compiled",
        keep="predicted",
        pred_cov_states=(0, 1),
        gate_prob={"uwb/2": 0.99},
    )
    ref_full = run_filter(
        filt,
        model,
        prior,
        stream,
        backend="compiled",
        keep="predicted",
        gate_prob={"uwb/2": 0.99},
    )
    assert full.cov_pred_states is None and cut.cov_pred_states == (0, 1)
    assert cut.backend == "gaussian" and cut.cov_pred.shape == (full.t.shape[0], 2, 2)
    assert_same_result(cut, ref_full, skip=("cov_pred",))
    assert_bits(cut.cov_pred, np.ascontiguousarray(ref_full.cov_pred[:, :2, :2]), "cov_pred")
    assert_bits(cut.mean_pred, ref_full.mean_pred, "mean_pred")


@pytest.mark.parametrize("filt", [ExtendedKalmanFilter(), UnscentedKalmanFilter()])
def test_block_run_equals_reference(case: Any, filt: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    """Compiled block run against the reference loop (which stores the block itself), 1e-9;
    the reference's block equals its own full run's block bit for bit."""
    model, prior, stream = case
    monkeypatch.setattr(gaussian, "PRED_CHUNK", 5)
    states = (1, 0, 4)  # any order, any states
    kw: dict[str, Any] = {"keep": "all", "pred_cov_states": states}
    ref = run_filter(filt, model, prior, stream, backend="reference", **kw)
    fast = run_filter(filt, model, prior, stream, backend="compiled", **kw)
    ref_full = run_filter(filt, model, prior, stream, backend="reference", keep="all")
    ix = list(states)
    assert ref.cov_pred_states == fast.cov_pred_states == states
    assert_bits(ref.cov_pred, np.ascontiguousarray(ref_full.cov_pred[:, ix][:, :, ix]), "ref")
    for f in ("mean", "cov", "mean_pred", "cov_pred", "cross"):
        x, y = getattr(ref, f), getattr(fast, f)
        assert x.shape == y.shape, f
        np.testing.assert_allclose(np.nan_to_num(x), np.nan_to_num(y), rtol=0, atol=1e-9, err_msg=f)
    for s in ref.traces:
        for f in TRACE_FIELDS:
            x, y = getattr(ref.traces[s], f), getattr(fast.traces[s], f)
            assert x.shape == y.shape, (s, f)
            np.testing.assert_allclose(x, y, rtol=0, atol=1e-9, err_msg=f"{s}.{f}")


def test_filtered_keep_ignores_the_block_and_bad_states_raise(case: Any) -> None:
    model, prior, stream = case
    ekf = ExtendedKalmanFilter()
    r = run_filter(ekf, model, prior, stream, keep="filtered", pred_cov_states=(0, 1))
    assert r.cov_pred.shape == (0, 6, 6) and r.cov_pred_states is None
    bads: list[Any] = [(), (0, 0), (0, 6), (-1,), ("x",)]
    for bad in bads:
        with pytest.raises(ConfigError, match="pred_cov_states"):
            run_filter(ekf, model, prior, stream, keep="predicted", pred_cov_states=bad)


def test_numerical_error_names_the_same_position_in_a_later_chunk(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A failure inside a later chunk names the whole schedule's stream position, as the
    full run (and the reference) do."""
    model = StateSpaceModel(
        ConstantVelocity(2, 0.5),
        {f"uwb/{i}": UwbRange(a, state_dim=4, noise=Gaussian1D(0.1)) for i, a in enumerate(A2)},
    )
    ms = [Measurement(0.1 * k, f"uwb/{k % 4}", np.array([4.0])) for k in range(40)]
    ms[29] = Measurement(ms[29].t, ms[29].sensor, np.array([1e308]))
    stream = Stream(ms)
    prior = Gaussian(np.array([3.0, 2.0, 0.0, 0.0]), 1e300 * np.eye(4))
    monkeypatch.setattr(gaussian, "PRED_CHUNK", 4)
    msgs = []
    for kw in ({}, {"pred_cov_states": (0, 1)}, {"backend": "reference"}):
        with (
            np.errstate(over="ignore", invalid="ignore"),
            pytest.raises(NumericalError, match=r"stream position 29 \(sensor 'uwb/1'") as e,
        ):
            run_filter(ExtendedKalmanFilter(), model, prior, stream, keep="predicted", **kw)
        msgs.append(str(e.value))
    assert msgs[0] == msgs[1] == msgs[2]


def test_inplace_traces_equal_copied_traces() -> None:
    """Mixed sensor dimensions (views for the widest, copies for the others), sensors in
    order of first update, epochs with several updates of one sensor."""
    rng = np.random.default_rng(5)
    U, T = 60, 25
    upd_sensor = rng.integers(0, 3, U).astype(np.int64)
    upd_sensor[:3] = [2, 0, 1]
    ptr = np.concatenate([[0], np.sort(rng.integers(0, U, T - 1)), [U]]).astype(np.int64)
    sched = Schedule(
        t=np.cumsum(rng.uniform(0.05, 0.2, T)),
        epoch_pos=np.arange(T + 1, dtype=np.int64),
        upd_ptr=ptr,
        upd_sensor=upd_sensor,
        upd_pos=np.arange(U, dtype=np.int64),
        upd_z=np.zeros((U, 2)),
        ctrl_row=np.full(T, -1, dtype=np.int64),
        ctrl_u=np.zeros((0, 1)),
        ctrl_dim=np.zeros(0, dtype=np.int64),
        sensor_names=("a", "b", "c"),
        sensor_dims=np.array([1, 2, 1], dtype=np.int64),
    )
    bufs: tuple[Any, ...] = (
        rng.standard_normal((U, 2)),
        rng.standard_normal((U, 2, 2)),
        rng.standard_normal(U),
        rng.standard_normal(U),
        rng.random(U) < 0.5,
    )
    want = sensor_traces(sched, *bufs)
    innov, S, nis, ll, acc = (np.array(b) for b in bufs)
    got = sensor_traces_inplace(sched, innov, S, nis, ll, acc)
    assert list(got) == list(want) == ["c", "a", "b"]
    for s in want:
        for f in TRACE_FIELDS:
            assert_bits(getattr(got[s], f), getattr(want[s], f), f"{s}.{f}")


def test_result_with_a_block_saves_and_loads(case: Any, tmp_path: Path) -> None:
    model, prior, stream = case
    r = run_filter(
        ExtendedKalmanFilter(), model, prior, stream, keep="predicted", pred_cov_states=(0, 1)
    )
    back = FilterResult.load(r.save(tmp_path / "r.npz"))
    assert back.cov_pred_states == (0, 1)
    assert_same_result(back, r)
    plain = FilterResult.load(
        run_filter(ExtendedKalmanFilter(), model, prior, stream).save(tmp_path / "p.npz")
    )
    assert plain.cov_pred_states is None


def test_schedule_of_the_case_has_interleaved_sensors(case: Any) -> None:
    """(The in-place reordering is exercised: the sensors' updates interleave.)"""
    model, _, stream = case
    us = compile_stream(stream, model).upd_sensor
    assert np.any(np.diff(us) < 0)


# --------------------------------------------------------------------------------------------
# the command: roboloc run + roboloc evaluate, the old full mode against the new default
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def folders(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    root = tmp_path_factory.mktemp("runmem")
    log = root / "log"
    sim = ["simulate", str(REPO / "examples" / "paper_lab.toml"), "--out", str(log), "--seed", "2"]
    assert main(sim) == 0
    mp = pytest.MonkeyPatch()
    try:
        mp.setattr(localize_mod, "PRED_COV_KEPT", "all")
        assert main(["run", str(log), "--filter", "ekf", "--out", str(root / "full")]) == 0
    finally:
        mp.undo()
    assert localize_mod.PRED_COV_KEPT == "position"
    assert main(["run", str(log), "--filter", "ekf", "--out", str(root / "block")]) == 0
    return log, root / "full", root / "block"


_TIMINGS = ("runtime_s", "build_s")


def _drop_timings(d: Any) -> Any:
    if isinstance(d, dict):
        return {k: _drop_timings(v) for k, v in d.items() if k not in _TIMINGS}
    if isinstance(d, list):
        return [_drop_timings(v) for v in d]
    return d


def test_run_writes_the_same_folder_but_the_predicted_block(folders: Any) -> None:
    _log, full, block = folders
    names = sorted(p.name for p in full.iterdir())
    assert names == sorted(p.name for p in block.iterdir())
    for name in names:
        a, b = full / name, block / name
        if name.endswith((".csv", ".tum", ".json")):
            assert a.read_bytes() == b.read_bytes(), name
        elif name == "run.toml":
            ta, tb = tomllib.loads(a.read_text()), tomllib.loads(b.read_text())
            assert _drop_timings(ta) == _drop_timings(tb)
        elif name == "stream.npz":
            with np.load(a) as za, np.load(b) as zb:
                assert sorted(za.files) == sorted(zb.files)
                for k in za.files:
                    assert_bits(za[k], zb[k], f"stream.npz {k}")
    ra, rb = FilterResult.load(full / "result.npz"), FilterResult.load(block / "result.npz")
    n = ra.mean_pred.shape[1]
    assert n > 2 and ra.cov_pred.shape[1:] == (n, n) and rb.cov_pred.shape[1:] == (2, 2)
    assert ra.cov_pred_states is None and rb.cov_pred_states == (0, 1)
    assert_bits(rb.cov_pred, np.ascontiguousarray(ra.cov_pred[:, :2, :2]), "cov_pred block")
    assert_same_result(ra, rb, skip=("cov_pred",))
    ea, eb = read_estimate(full), read_estimate(block)
    assert_bits(ea.mean, eb.mean, "mean")
    assert_bits(ea.cov, eb.cov, "cov")


def test_evaluate_gives_the_same_metrics_both_ways(folders: Any, tmp_path: Path) -> None:
    log, full, block = folders
    a = evaluate_estimate(full, log).to_json_dict()
    b = evaluate_estimate(block, log).to_json_dict()
    assert "variance_reduction" in a["details"]["error_split"]
    ja = json.dumps(_drop_timings(a), sort_keys=True, default=str)
    jb = json.dumps(_drop_timings(b), sort_keys=True, default=str)
    assert ja == jb
    outs = []
    for est in (full, block):
        out = tmp_path / f"{est.name}.json"
        assert main(["evaluate", str(est), "--truth", str(log), "--out", str(out)]) == 0
        got = _drop_timings(json.loads(out.read_text()))
        assert got["details"]["inputs"]["estimate"].pop("path") == str(est)
        outs.append(got)
    assert outs[0] == outs[1]
