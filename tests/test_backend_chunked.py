"""Chunked compiled runs of the Gaussian and error-state backends (issue 13 Ctrl-C, progress).

A backend's ``run`` drives its kernel over blocks of epochs with the filter state (mean,
covariance, held control, the error-state filter's control flags, the time of the last epoch)
carried between calls. Independent answer: the same backend run as one kernel call over the
whole schedule; every block size (1 epoch, odd sizes, the adaptive default) must give the
same result bit for bit, on logs with controls, gating, NaN skipping, Student-t updates and a
prior earlier than the log. ``on_progress`` sees every block. A real ``roboloc run``
subprocess on a long simulated log (compiled EKF) is interrupted with SIGINT while it filters
and exits 130 with "interrupted" and no output folder.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

import test_signals
from roboloc.core import StateSpaceModel
from roboloc.core.result import FilterResult
from roboloc.core.schedule import compile_stream
from roboloc.errors import ConfigError
from roboloc.filters.backends import eskf as eskf_backend
from roboloc.filters.backends import gaussian as gauss_backend
from roboloc.filters.ekf import ExtendedKalmanFilter
from roboloc.filters.eskf import ErrorStateEKF
from roboloc.filters.kalman import KalmanFilter
from roboloc.filters.run import gate_thresholds, run_filter
from roboloc.filters.ukf import UnscentedKalmanFilter
from test_backend_eskf import GATES as ESKF_GATES
from test_backend_eskf import _consider_model, _consider_prior, _flight, _model
from test_backend_gaussian import CASES, ROBUST, _with_outliers, prior_for, simulate

BLOCKS = (1, 3, 7, None)


def assert_identical(a: FilterResult, b: FilterResult) -> None:
    """Every array, trace and event of two results equal to the bit."""
    for f in ("t", "mean", "cov", "mean_pred", "cov_pred", "cross"):
        x, y = getattr(a, f), getattr(b, f)
        assert x.shape == y.shape and x.tobytes() == y.tobytes(), f
    assert list(a.traces) == list(b.traces)
    for s in a.traces:
        for f in ("t", "row", "innovation", "S", "nis", "loglik", "accepted"):
            x, y = getattr(a.traces[s], f), getattr(b.traces[s], f)
            assert x.shape == y.shape and x.tobytes() == y.tobytes(), (s, f)
    assert a.events == b.events
    assert a.n_skipped == b.n_skipped


def _gaussian_case(name: str, filt: Any, **kw: Any) -> tuple[Any, ...]:
    model, x0, rates, control = CASES[name]()
    stream = simulate(model, x0, rates, 60, 0.1, 5, control, nan_every=kw.pop("nan_every", 0))
    if kw.pop("outliers", False):
        stream = _with_outliers(stream, 7, 0.8)
    return filt, model, prior_for(x0), stream, kw


GAUSSIAN = {
    "ekf_cv2_qr_t0_early": lambda: _gaussian_case(
        "cv2_ranges_qr", ExtendedKalmanFilter(), t0=-0.05
    ),
    "ekf_unicycle_control": lambda: _gaussian_case(
        "unicycle_odometry_ranges", ExtendedKalmanFilter()
    ),
    "ukf_inertial_imu_tdoa": lambda: _gaussian_case("inertial_imu_tdoa", UnscentedKalmanFilter()),
    "ukf_diffdrive_gated_nan": lambda: _gaussian_case(
        "diffdrive_wheels_ranges_qr", UnscentedKalmanFilter(), nan_every=5, gate_prob={"qr": 0.5}
    ),
    "ekf_robust_biased_ranges": lambda: _gaussian_case(
        "biased_ranges_cv", ExtendedKalmanFilter(robust=ROBUST), outliers=True
    ),
    "ukf_robust_student_t": lambda: _gaussian_case(
        "student_t_ranges", UnscentedKalmanFilter(robust=ROBUST), outliers=True
    ),
}


def _linear_kf() -> tuple[Any, ...]:
    model, x0, rates, _ = CASES["cv3_ranges3d_qr_baro"]()
    lin = {k: s for k, s in model.sensors.items() if s.is_linear}
    m = StateSpaceModel(model.motion, lin)
    stream = simulate(
        m, x0, {k: v for k, v in rates.items() if k in lin}, 60, 0.1, 6, None, 0.05, 4
    )
    return KalmanFilter(), m, prior_for(x0), stream, {"gate_prob": {"qr": 0.95}}


GAUSSIAN["kf_cv3_qr_baro_nan"] = _linear_kf


def _direct(
    backend: Any, filt: Any, model: Any, prior: Any, stream: Any, kw: dict[str, Any], **run_kw: Any
) -> FilterResult:
    """The backend's ``run`` on the schedule ``run_filter`` would build."""
    sched = compile_stream(stream, model, "skip")
    t0 = kw.get("t0", float(sched.t[0]))
    gates = gate_thresholds(kw.get("gate_prob"), model)
    return backend.run(
        filt, model, prior, sched, rng=None, gates=gates, t0=t0, u0=kw.get("u0"), **run_kw
    )


def _check_blocks(backend: Any, filt: Any, model: Any, prior: Any, stream: Any, kw: Any) -> None:
    T = compile_stream(stream, model, "skip").n_epochs
    one = _direct(backend, filt, model, prior, stream, kw, block=T)
    for block in BLOCKS:
        seen: list[tuple[int, int]] = []

        def record(done: int, total: int, seen: list[tuple[int, int]] = seen) -> None:
            seen.append((done, total))

        res = _direct(backend, filt, model, prior, stream, kw, block=block, on_progress=record)
        assert_identical(one, res)
        done = [d for d, _ in seen]
        assert seen[-1] == (T, T) and all(t == T for _, t in seen), block
        assert done == sorted(set(done)), block
        if block is not None:
            assert done == [*range(block, T, block), T], block
    # run_filter (adaptive blocks, on the same schedule) is the same run; its post-run
    # divergence check only adds events (and restarts nothing on these logs)
    via = run_filter(filt, model, prior, stream, backend="compiled", on_nan="skip", **kw)
    assert not any(e.kind == "recovery" for e in via.events)
    checks = ("divergence", "inconsistency")
    assert_identical(
        one,
        dataclasses.replace(via, events=tuple(e for e in via.events if e.kind not in checks)),
    )


@pytest.mark.parametrize("case", sorted(GAUSSIAN))
def test_gaussian_blocks_equal_one_call(case: str) -> None:
    filt, model, prior, stream, kw = GAUSSIAN[case]()
    _check_blocks(gauss_backend, filt, model, prior, stream, kw)


@pytest.mark.parametrize("extra", [False, True], ids=["tdoa", "tdoa_baro_qr"])
def test_eskf_blocks_equal_one_call(extra: bool) -> None:
    model = _model(True, extra=extra)
    prior, stream, u0 = _flight(model, 0.4, (0.02, -0.03, 0.4), 1)
    kw = {"u0": u0, "gate_prob": ESKF_GATES}
    _check_blocks(eskf_backend, ErrorStateEKF(), model, prior, stream, kw)


def test_eskf_consider_analysis_blocks_equal_one_call() -> None:
    """The consider analysis carries the plain filter's covariance between blocks too."""
    base = _model(True)
    prior0, stream, u0 = _flight(base, 0.4, (0.02, -0.03, 0.4), 1)
    model = _consider_model(base)
    prior = _consider_prior(prior0, model)
    filt = ErrorStateEKF(consider=(base.motion.dim, model.motion.dim), consider_mode="analysis")
    kw = {"u0": u0, "gate_prob": ESKF_GATES}
    _check_blocks(eskf_backend, filt, model, prior, stream, kw)


def test_eskf_held_control_state_crosses_blocks() -> None:
    """No u0: the first IMU row sets the held control inside a block; with 1-epoch blocks the
    'a control is held' flag must survive the block boundary (else: the no-control error)."""
    model = _model(False)
    prior, stream, _u0 = _flight(model, 0.2, (0.0, 0.0, 0.1), 2)
    kw = {"gate_prob": ESKF_GATES}
    _check_blocks(eskf_backend, ErrorStateEKF(), model, prior, stream, kw)


def test_interrupt_between_blocks_propagates() -> None:
    filt, model, prior, stream, kw = GAUSSIAN["ekf_unicycle_control"]()
    calls: list[int] = []

    def stop(done: int, total: int) -> None:
        calls.append(done)
        if len(calls) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        _direct(gauss_backend, filt, model, prior, stream, kw, block=5, on_progress=stop)
    assert calls == [5, 10]


def test_bad_block_is_a_config_error() -> None:
    filt, model, prior, stream, kw = GAUSSIAN["ekf_unicycle_control"]()
    for bad in (0, -3, True):
        with pytest.raises(ConfigError, match="block: expected a whole number of epochs >= 1"):
            _direct(gauss_backend, filt, model, prior, stream, kw, block=bad)


# --------------------------------------------------------------------------------------------
# SIGINT to a real `roboloc run` while the compiled EKF filters a long log
# --------------------------------------------------------------------------------------------

LONG_SCENARIO = """
name = "long_ranges_test"
dims = 2
duration = {duration}
tag_height = 0.3
[world]
preset = "paper_lab"
anchor_height = 2.0
[trajectory]
kind = "smooth_random"
speed = 0.8
rate_hz = 10.0
accel = 2.0
margin = 0.5
[reference]
sigma = 0.0005
decision_fixes = false
[sensors.uwb_range]
rate_hz = 10.0
dropout = 0.0
noise = {{ family = "gaussian", sigma = 0.1 }}
"""
# The compiled EKF with a Student-t update of 20,000 VB sweeps per range: ~1 ms of kernel
# work per range, so filtering the 6,000-epoch log takes ~30 s of CPU while reading and
# planning it take ~2 s; the signal is sent after SIGNAL_AFTER_CPU s of the child's CPU time.
HEAVY_EKF = (
    'filter = "ekf"\nbackend = "compiled"\n[sensor.uwb_range]\nrobust = "student_t"\n'
    "robust_iterations = 20000\n"
)
SIGNAL_AFTER_CPU = 7.0
GIVE_UP = 600.0  # s of wall time for anything the machine is slow at (not an assertion)
CLI = [sys.executable, "-c", "import sys; from roboloc.cli.main import main; sys.exit(main())"]


@pytest.mark.slow
@pytest.mark.skipif(
    not Path("/proc/self/stat").exists() or sys.platform == "win32",
    reason="needs /proc and POSIX signals",
)
def test_sigint_during_compiled_ekf_exits_130(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from roboloc.sim import simulate_to_dir

    logs = {}
    for name, duration in (("warm", 2.0), ("long", 600.0)):
        scen = tmp_path / f"{name}.toml"
        scen.write_text(LONG_SCENARIO.format(duration=duration), encoding="utf-8")
        logs[name] = simulate_to_dir(scen, tmp_path / f"{name}_log", 0)
    cfg = tmp_path / "heavy.toml"
    cfg.write_text(HEAVY_EKF, encoding="utf-8")
    # warm the numba cache: the same kernels on a 20-epoch log
    warm = subprocess.run(
        [*CLI, "-q", "run", str(logs["warm"]), "--config", str(cfg), "--out", "w"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=GIVE_UP,
    )
    assert warm.returncode == 0, warm.stderr
    monkeypatch.setattr(test_signals, "CPU_BEFORE_SIGNAL", SIGNAL_AFTER_CPU)
    monkeypatch.setattr(test_signals, "GIVE_UP", GIVE_UP)
    rc, err = test_signals._interrupt(
        ["-q", "run", str(logs["long"]), "--config", str(cfg), "--out", "est"], tmp_path
    )
    assert rc == 130, err
    assert "interrupted" in err and "Traceback" not in err
    test_signals._no_partial_output(tmp_path, "est")
