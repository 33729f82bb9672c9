"""OnlineFilter equals run_filter measurement by measurement (oracle: the batch loop)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from roboloc.core import Gaussian, StateSpaceModel, Stream
from roboloc.core.stream import tie_rank
from roboloc.errors import TimeOrderError, UnknownSensorError
from roboloc.filters import ExtendedKalmanFilter, KalmanFilter, ParticleFilter, run_filter
from roboloc.filters.online import OnlineFilter
from roboloc.models import LinearMotion, LinearSensor
from roboloc.models.motion import Unicycle
from roboloc.models.sensors import UwbRange


def _linear_case(rng):
    dt = 0.1
    F = np.array([[1, dt], [0, 1]])
    model = StateSpaceModel(
        LinearMotion(
            F, 0.01 * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]]), B_mat=[[0.0], [dt]]
        ),
        {"pos": LinearSensor([[1.0, 0.0]], [[0.04]]), "vel": LinearSensor([[0.0, 1.0]], [[0.01]])},
        controls={"acc"},
    )
    t = np.round(np.arange(0, 5, dt), 10)
    stream = Stream.merge(
        {
            "acc": (t[::5], rng.normal(size=(t[::5].size, 1))),
            "pos": (t[1::2], rng.normal(size=(t[1::2].size, 1))),
            "vel": (t[::3], rng.normal(size=(t[::3].size, 1))),
        }
    )
    return model, stream


def test_online_equals_batch_kf():
    model, stream = _linear_case(np.random.default_rng(0))
    prior = Gaussian([0.0, 0.0], np.eye(2))
    batch = run_filter(KalmanFilter(), model, prior, stream)
    online = OnlineFilter(KalmanFilter(), model, prior, t0=float(stream.times[0]))
    rows = []
    for _t, items in stream.epochs():
        for m in items:
            online.process(m.t, m.sensor, m.z)
        rows.append((online.mean.copy(), online.cov.copy()))
    np.testing.assert_allclose(np.array([r[0] for r in rows]), batch.mean, atol=1e-12)
    np.testing.assert_allclose(np.array([r[1] for r in rows]), batch.cov, atol=1e-12)


def test_online_particle_filter_is_bit_identical_to_batch():
    rng = np.random.default_rng(1)
    anchors = [(0, 0), (5, 0), (5, 5), (0, 5)]
    sensors = {f"a{i}": UwbRange(anchor=a, state_dim=3) for i, a in enumerate(anchors)}
    model = StateSpaceModel(Unicycle(sigma_v=0.05, sigma_omega=0.05), sensors, controls={"odo"})
    t = np.arange(0, 3, 0.1)
    per = {"odo": (t, np.tile([0.5, 0.1], (t.size, 1)))}
    for i, name in enumerate(sensors):
        per[name] = (t[i::4] + 0.05, rng.normal(3.0, 0.1, size=(t[i::4].size, 1)))
    stream = Stream.merge(per)
    prior = Gaussian([2.5, 2.5, 0.0], np.diag([0.1, 0.1, 0.05]))
    pf = ParticleFilter(n_particles=300)
    batch = run_filter(pf, model, prior, stream, rng=np.random.default_rng(5), backend="reference")
    online = OnlineFilter(pf, model, prior, t0=0.0, rng=np.random.default_rng(5))
    for m in stream:
        online.process(m.t, m.sensor, m.z)
    assert np.array_equal(online.mean, batch.mean[-1])


def test_online_particle_filter_keeps_arrival_order_of_same_time_fixes():
    """The particle filter takes same-time measurements as they come (ranges, then a fix of
    the same instant; ``core.stream.tie_ranks``), as its offline run keeps table order: with a
    reordering window the session still equals the batch run of the stream in arrival order
    (oracle), bit for bit, where a Gaussian filter would roll the ranges back for the fix."""
    from roboloc.core.stream import Measurement
    from roboloc.models.sensors import PositionFix

    rng = np.random.default_rng(4)
    anchors = [(0, 0), (5, 0), (5, 5), (0, 5)]
    sensors: dict[str, object] = {
        f"a{i}": UwbRange(anchor=a, state_dim=3) for i, a in enumerate(anchors)
    }
    sensors["qr"] = PositionFix(state_dim=3, sigma=0.02)
    model = StateSpaceModel(Unicycle(sigma_v=0.05, sigma_omega=0.05), sensors, controls={"odo"})
    ms = []
    for k in range(30):
        t = round(0.1 * k, 10)
        ms.append(Measurement(t, "odo", np.array([0.5, 0.1])))
        ms.append(Measurement(t + 0.05, f"a{k % 4}", rng.normal(3.0, 0.1, size=1)))
        if k % 5 == 0:  # a fix at the range's instant, after it
            ms.append(Measurement(t + 0.05, "qr", np.array([2.5, 2.5]) + rng.normal(0, 0.02, 2)))
    stream = Stream(ms)
    prior = Gaussian([2.5, 2.5, 0.0], np.diag([0.1, 0.1, 0.05]))
    pf = ParticleFilter(n_particles=300)
    batch = run_filter(pf, model, prior, stream, rng=np.random.default_rng(5), backend="reference")
    online = OnlineFilter(pf, model, prior, t0=0.0, rng=np.random.default_rng(5), window_s=0.5)
    for m in stream:
        online.process(m.t, m.sensor, m.z)
    assert np.array_equal(online.mean, batch.mean[-1])


def test_online_rejects_out_of_order_and_unknown():
    model, _ = _linear_case(np.random.default_rng(2))
    of = OnlineFilter(ExtendedKalmanFilter(), model, Gaussian([0.0, 0.0], np.eye(2)), t0=1.0)
    of.process(1.5, "pos", [0.3])
    with pytest.raises(TimeOrderError, match="precedes"):
        of.process(1.2, "pos", [0.3])
    with pytest.raises(UnknownSensorError, match="lidar"):
        of.process(2.0, "lidar", [0.3])
    g = of.predict_to(3.0)
    assert of.t == 3.0 and g.cov[0, 0] > 0


def test_late_measurements_within_the_window_equal_the_sorted_batch():
    """QR-like fixes arriving up to 0.35 s late are inserted where they belong: the result is
    exactly run_filter on the time-sorted stream (oracle)."""
    rng = np.random.default_rng(3)
    model, stream = _linear_case(rng)
    prior = Gaussian([0.0, 0.0], np.eye(2))
    batch = run_filter(KalmanFilter(), model, prior, stream)
    # arrival order: each 'pos' measurement is delivered up to 0.35 s after its time
    arrival = np.array([m.t + (rng.uniform(0, 0.35) if m.sensor == "pos" else 0.0) for m in stream])
    order = np.argsort(arrival, kind="stable")
    of = OnlineFilter(KalmanFilter(), model, prior, t0=float(stream.times[0]), window_s=0.5)
    for i in order:
        m = stream[int(i)]
        of.process(m.t, m.sensor, m.z)
    np.testing.assert_allclose(of.mean, batch.mean[-1], atol=1e-12)
    np.testing.assert_allclose(of.cov, batch.cov[-1], atol=1e-12)
    # a prediction to 5.5 s, then a fix that refers to 5.2 s, replays exactly too
    of.predict_to(5.5)
    of.process(5.2, "pos", [0.1])
    ref = run_filter(
        KalmanFilter(), model, prior, Stream([*stream, *Stream.merge({"pos": ([5.2], [[0.1]])})])
    )
    u_last = [m for m in stream if m.sensor == "acc"][-1].z
    pred, _ = KalmanFilter().predict(Gaussian(ref.mean[-1], ref.cov[-1]), model.motion, u_last, 0.3)
    assert of.t == pytest.approx(5.5)
    np.testing.assert_allclose(of.mean, pred.mean, atol=1e-12)
    np.testing.assert_allclose(of.cov, pred.cov, atol=1e-12)


def test_too_late_is_refused_with_the_window_in_the_message():
    model, _ = _linear_case(np.random.default_rng(4))
    of = OnlineFilter(KalmanFilter(), model, Gaussian([0.0, 0.0], np.eye(2)), t0=0.0, window_s=0.2)
    for k in range(10):
        of.process(0.1 * k, "pos", [0.0])
    with pytest.raises(TimeOrderError, match=r"window_s=0\.2"):
        of.process(0.3, "pos", [0.0])


# ---- the compiled streaming engine (roboloc.online) -------------------------------------------
#
# Oracles: the Python OnlineFilter on the same events (engine level), and the offline run
# `localize` on the reference engine (session level), as in tests/test_stream.py.


def test_compiled_engine_equals_the_python_online_filter_with_late_events():
    """KF on the linear case: every event in (shuffled within 0.35 s) arrival order, controls
    included; the compiled engine's belief equals OnlineFilter's after every event."""
    from roboloc.filters.run import gate_thresholds
    from roboloc.online._engine import compiled_engine

    rng = np.random.default_rng(7)
    model, stream = _linear_case(rng)
    prior = Gaussian([0.0, 0.0], np.eye(2))
    arrival = np.array([m.t + (rng.uniform(0, 0.35) if m.sensor == "pos" else 0.0) for m in stream])
    order = np.argsort(arrival, kind="stable")
    t0 = float(stream.times[0])
    gp = {"pos": 0.99}
    eng = compiled_engine(
        KalmanFilter(), model, prior, t0, gates=gate_thresholds(gp, model), window_s=0.5
    )
    assert not isinstance(eng, str), eng
    of = OnlineFilter(KalmanFilter(), model, prior, t0=t0, window_s=0.5, gate_prob=gp)
    n_late = 0
    for i in order:
        m = stream[int(i)]
        n_late += m.t < of.t
        r = eng.process(m.t, m.sensor, m.z)
        info = of.process(m.t, m.sensor, m.z)
        assert (r == -1) == (info is None)
        if info is not None:
            assert bool(r) == info.accepted
        assert eng.t == of.t
        np.testing.assert_allclose(eng.mean, of.mean, rtol=0, atol=1e-12)
        np.testing.assert_allclose(eng.cov, of.cov, rtol=0, atol=1e-12)
    assert n_late > 5
    with pytest.raises(TimeOrderError, match=r"window_s=0\.5"):
        eng.process(of.t - 2.0, "pos", [0.0])
    with pytest.raises(UnknownSensorError, match="lidar"):
        eng.process(of.t, "lidar", [0.0])


def test_compiled_engine_numerical_failure_keeps_the_belief_and_goes_on():
    """An update whose innovation covariance overflows (H P H^T = inf) raises NumericalError
    as the Python filter does, leaves the belief (and its time) as it was, and the next
    measurement is applied from it (oracle: the same measurement on a fresh engine)."""
    import warnings

    from roboloc.errors import NumericalError
    from roboloc.online._engine import compiled_engine

    model = StateSpaceModel(
        LinearMotion(np.eye(2), 0.01 * np.eye(2)),
        {"big": LinearSensor([[1e5, 0.0]], [[1.0]]), "v": LinearSensor([[0.0, 1.0]], [[1.0]])},
    )
    prior = Gaussian([0.0, 0.0], np.diag([1e300, 1.0]))
    eng = compiled_engine(KalmanFilter(), model, prior, 0.0)
    fresh = compiled_engine(KalmanFilter(), model, prior, 0.0)
    assert not isinstance(eng, str) and not isinstance(fresh, str)
    with pytest.raises(NumericalError, match=r"'big' at t=1\.000000 s"):
        eng.process(1.0, "big", [1.0])
    of = OnlineFilter(KalmanFilter(), model, prior, t0=0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        with pytest.raises(NumericalError, match="not positive definite"):
            of.process(1.0, "big", [1.0])
    assert eng.t == 0.0
    np.testing.assert_array_equal(eng.mean, prior.mean)
    np.testing.assert_array_equal(eng.cov, prior.cov)
    assert eng.process(1.0, "v", [1.0]) == 1 and fresh.process(1.0, "v", [1.0]) == 1
    np.testing.assert_array_equal(eng.mean, fresh.mean)
    assert eng.mean[1] > 0.1


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    from conftest import REPO
    from roboloc.io import read_log
    from roboloc.io.log import write_log
    from roboloc.sim import load_scenario, simulate

    log = simulate(load_scenario(REPO / "examples" / "paper_lab.toml"), 2)
    path = tmp_path_factory.mktemp("online") / "log"
    write_log(log, path)
    return read_log(path), path


def _rows(log, tables=("uwb_range", "qr"), t_max=None, offline_order=True):
    rows = []
    for name in tables:
        for r in log.tables[name].to_dict("records"):
            r = {k: (float(v) if isinstance(v, np.floating) else v) for k, v in r.items()}
            r = {k: v for k, v in r.items() if not (isinstance(v, float) and np.isnan(v))}
            r["table"] = name
            if t_max is None or r["t"] <= t_max:
                rows.append(r)
    if offline_order:  # the offline stream's order; else table order within a time stamp
        rows.sort(key=lambda r: (r["t"], tie_rank(r["table"])))
    else:
        rows.sort(key=lambda r: r["t"])
    return rows


def _cfg(filt="ekf", backend="auto", **kw):
    from roboloc.pipeline import RunConfig

    return RunConfig.load(
        overrides={"sensors": ["uwb_range", "qr"], "filter": filt, "backend": backend, **kw}
    )


def _last_per_time(estimates):
    last = {}
    for e in estimates:
        last[e.t] = e.position
    t = np.array(sorted(last))
    return t, np.array([last[x] for x in t])


@pytest.fixture(scope="module")
def compiled_in_order(lab):
    from roboloc.online import StreamSession

    log, _ = lab
    s = StreamSession(log, _cfg(), window_s=0.0, warmup_s=1.0)
    return s, s.run(_rows(log))


@pytest.mark.parametrize("filt", ["ekf", "ukf"])
def test_compiled_stream_equals_the_offline_reference_run(lab, compiled_in_order, filt):
    from roboloc.online import StreamSession
    from roboloc.pipeline import localize

    log, _ = lab
    if filt == "ekf":
        session, out = compiled_in_order
        t_max = None
    else:  # the UKF on the first 20 s (the same code path; keeps the test short)
        t_max = 20.0
        session = StreamSession(log, _cfg(filt), window_s=0.0, warmup_s=1.0)
        out = session.run(_rows(log, t_max=t_max))
    assert session.engine == "compiled", session.engine_reason
    ref_log = log
    if t_max is not None:
        ref_log = dataclasses.replace(
            log, tables={k: v[v["t"] <= t_max] for k, v in log.tables.items()}
        )
    est = localize(ref_log, _cfg(filt, backend="reference"))
    t, pos = _last_per_time(out)
    np.testing.assert_array_equal(t, est.t)
    np.testing.assert_allclose(pos, est.position, rtol=0, atol=1e-9)
    assert session.counts.gated == sum(tr.n_gated for tr in est.traces.values())
    assert session.counts.accepted == sum(tr.t.shape[0] for tr in est.traces.values())
    assert session.counts.malformed == session.counts.dropped_late == 0


def test_compiled_stream_student_t_equals_the_offline_reference_run(lab):
    """The Student-t (VB) update of the ranges runs in the compiled step as offline."""
    from roboloc.online import StreamSession
    from roboloc.pipeline import localize

    log, _ = lab
    kw = {"sensor": {"uwb_range": {"robust": "student_t", "robust_dof": 3.0}}}
    cfg = _cfg(**kw)
    assert cfg.sensor["uwb_range"].robust == "student_t"
    rows = _rows(log, t_max=30.0)
    s = StreamSession(log, cfg, window_s=0.0, warmup_s=1.0)
    out = s.run(rows)
    assert s.engine == "compiled", s.engine_reason
    ref = dataclasses.replace(log, tables={k: v[v["t"] <= 30.0] for k, v in log.tables.items()})
    est = localize(ref, _cfg(backend="reference", **kw))
    t, pos = _last_per_time(out)
    np.testing.assert_array_equal(t, est.t)
    np.testing.assert_allclose(pos, est.position, rtol=0, atol=1e-9)
    plain = localize(ref, _cfg(backend="reference"))  # the option does change the answer
    assert np.max(np.abs(plain.position - est.position)) > 1e-4


def test_compiled_stream_shuffled_within_the_window_gives_the_in_order_answer(
    lab, compiled_in_order
):
    from roboloc.online import StreamSession

    log, _ = lab
    rows = _rows(log)
    rng = np.random.default_rng(5)
    times = np.unique([r["t"] for r in rows])
    lag = dict(
        zip(times, np.where(times < 1.5, 0.0, rng.uniform(0.0, 0.3, times.size)), strict=True)
    )
    order = np.argsort([r["t"] + lag[r["t"]] for r in rows], kind="stable")
    s = StreamSession(log, _cfg(), window_s=0.5, warmup_s=1.0)
    out = s.run([rows[i] for i in order])
    assert s.engine == "compiled"
    assert s.counts.reordered > 100 and s.counts.dropped_late == 0
    t_ref, p_ref = _last_per_time(compiled_in_order[1])
    assert out[-1].t == t_ref[-1]
    np.testing.assert_allclose(out[-1].position, p_ref[-1], rtol=0, atol=1e-9)


def test_compiled_stream_goes_on_after_malformed_rows(lab, compiled_in_order):
    """Malformed rows (bad JSON objects, unknown anchor, non-numbers) are counted and skipped;
    the estimates equal the clean stream's."""
    from roboloc.errors import DataError
    from roboloc.online import StreamSession

    log, _ = lab
    rows = _rows(log)
    garbage = [
        [1, 2],
        {"table": "uwb_range", "t": 5.0, "anchor_id": "NOPE", "range_m": 3.0},
        {"table": "uwb_range", "t": "x", "anchor_id": "A1", "range_m": 2.0},
        {"table": "qr", "t": 6.0},
        {"table": "gps", "t": 7.0},
    ]
    mixed = list(rows)
    for k, g in enumerate(garbage):
        mixed.insert(200 + 150 * k, g)
    s = StreamSession(log, _cfg(), window_s=0.0, warmup_s=1.0)
    out = []
    n_err = 0
    for r in mixed:
        try:
            out.extend(s.feed(r))
        except DataError:
            n_err += 1
    out.extend(s.close())
    assert n_err == len(garbage) and s.counts.malformed == len(garbage)
    t_ref, p_ref = _last_per_time(compiled_in_order[1])
    t, p = _last_per_time(out)
    np.testing.assert_array_equal(t, t_ref)
    np.testing.assert_allclose(p, p_ref, rtol=0, atol=0)


def _with_implausible(rows):
    """``rows`` with 3 negative ranges (one in the warm-up) and 2 ranges of 500 m inserted;
    returns (mixed rows, the inserted rows)."""
    ranges = [i for i, r in enumerate(rows) if r["table"] == "uwb_range"]
    picks = [ranges[3], ranges[400], ranges[900], ranges[1300], ranges[1700]]
    values = [-0.5, -2.0, 500.0, -1e-3, 500.0]
    bad = [{**rows[i], "range_m": v} for i, v in zip(picks, values, strict=True)]
    mixed = list(rows)
    for k, (i, b) in enumerate(zip(picks, bad, strict=True)):
        mixed.insert(i + 1 + k, b)
    return mixed, bad


def test_stream_plausibility_drops_and_counts_as_the_offline_rules(lab, compiled_in_order):
    """Oracle for the counts: check_log (the offline rules) on a log holding the same
    inserted rows; the estimates equal the clean stream's, bit for bit."""
    import pandas as pd

    from roboloc.online import StreamSession
    from roboloc.pipeline.plausibility import check_log

    log, _ = lab
    rows = _rows(log)
    mixed, bad = _with_implausible(rows)
    s = StreamSession(log, _cfg(), window_s=0.0, warmup_s=1.0)
    out = s.run(mixed)
    rng = log.tables["uwb_range"]
    bad_df = pd.DataFrame([{c: b[c] for c in rng.columns if c in b} for b in bad])
    offline = dataclasses.replace(
        log, tables={**log.tables, "uwb_range": pd.concat([rng, bad_df], ignore_index=True)}
    )
    _, report = check_log(offline, policy="drop", tables=["uwb_range"])
    want = report.counts()
    assert want["negative_range"] == 3 and want["range_beyond_reach"] == 2
    for rule in ("negative_range", "range_beyond_reach"):
        assert s.implausible[rule] == want[rule]
    assert s.counts.implausible == 5 and s.counts.malformed == 0
    t_ref, p_ref = _last_per_time(compiled_in_order[1])
    t, p = _last_per_time(out)
    np.testing.assert_array_equal(t, t_ref)
    np.testing.assert_allclose(p, p_ref, rtol=0, atol=0)


def test_stream_plausibility_raise_refuses_each_row_and_goes_on(lab, compiled_in_order):
    from roboloc.errors import DataError
    from roboloc.online import StreamSession

    log, _ = lab
    mixed, _ = _with_implausible(_rows(log))
    s = StreamSession(log, _cfg(on_implausible="raise"), window_s=0.0, warmup_s=1.0)
    out, msgs = [], []
    for r in mixed:
        try:
            out.extend(s.feed(r))
        except DataError as exc:
            msgs.append(str(exc))
    out.extend(s.close())
    assert len(msgs) == 5 and s.counts.implausible == 5
    assert sum("negative range" in m for m in msgs) == 3
    assert sum("beyond the anchors' reach" in m for m in msgs) == 2
    assert all("on_implausible = 'raise'" in m for m in msgs)
    _, p = _last_per_time(out)
    np.testing.assert_allclose(p, _last_per_time(compiled_in_order[1])[1], rtol=0, atol=0)


def test_cli_stream_counts_implausible_rows_by_rule(lab):
    import json
    import subprocess
    import sys

    log, path = lab
    mixed, _ = _with_implausible(_rows(log, t_max=60.0))
    proc = subprocess.run(
        [sys.executable, "-m", "roboloc.cli.main", "stream", "--setup", str(path),
         "--sensors", "uwb_range,qr"],
        input="\n".join(json.dumps(r) for r in mixed) + "\n",
        capture_output=True,
        text=True,
        timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    last = proc.stderr.splitlines()[-1]
    assert "implausible 5 (negative_range 3, range_beyond_reach 2)" in last, last
    assert len(proc.stdout.splitlines()) == len(mixed) - 5


def test_compiled_stream_applies_per_measurement_sigma_as_offline(lab):
    """Rows with their own ``sigma`` (issue 12): the compiled stream scales the noise as the
    offline run does (oracle: localize over the same sigma column, on the offline compiled
    kernel, and on the reference engine where that honours sigma)."""
    from roboloc.online import StreamSession
    from roboloc.pipeline import build, localize

    if not hasattr(build, "sigma_part"):
        pytest.skip("the per-measurement sigma plumbing (issue 12) is not in this tree")
    log, _ = lab
    t_max = 30.0
    tables = {k: v[v["t"] <= t_max].reset_index(drop=True) for k, v in log.tables.items()}
    rng = np.random.default_rng(3)
    sig = rng.uniform(0.05, 0.5, len(tables["uwb_range"]))
    sig[rng.uniform(size=sig.size) < 0.3] = np.nan  # rows without one: the configured noise
    tables["uwb_range"] = tables["uwb_range"].assign(sigma=sig)
    slog = dataclasses.replace(log, tables=tables)
    s = StreamSession(log, _cfg(), window_s=0.0, warmup_s=1.0)
    out = s.run(_rows(slog))
    assert s.engine == "compiled", s.engine_reason
    t, pos = _last_per_time(out)
    plain_tables = {**tables, "uwb_range": tables["uwb_range"].drop(columns="sigma")}
    plain = localize(dataclasses.replace(log, tables=plain_tables), _cfg(backend="reference"))
    oracles = [localize(slog, _cfg(backend="compiled"))]
    ref = localize(slog, _cfg(backend="reference"))
    if np.max(np.abs(ref.position - plain.position)) > 0.0:  # the reference honours sigma
        oracles.append(ref)
    for est in oracles:
        np.testing.assert_array_equal(t, est.t)
        np.testing.assert_allclose(pos, est.position, rtol=0, atol=1e-9)
    assert np.max(np.abs(plain.position - pos)) > 1e-3


def test_a_clock_jump_is_implausible_and_the_stream_goes_on(lab, compiled_in_order):
    """A row stamped hours ahead (a clock jump / milliseconds) would move the belief so far
    that every later row is dropped as late: it is refused as ``time_jump`` instead, and the
    stream's answer is the clean stream's, bit for bit."""
    from roboloc.online import StreamSession

    log, _ = lab
    rows = _rows(log)
    jump = {**rows[700], "t": rows[700]["t"] * 1000.0 + 4000.0}
    mixed = [*rows[:701], jump, *rows[701:]]
    s = StreamSession(log, _cfg(), window_s=0.0, warmup_s=1.0)
    out = s.run(mixed)
    assert s.implausible["time_jump"] == 1 and s.counts.implausible == 1
    assert s.counts.dropped_late == 0
    t_ref, p_ref = _last_per_time(compiled_in_order[1])
    t, p = _last_per_time(out)
    np.testing.assert_array_equal(t, t_ref)
    np.testing.assert_allclose(p, p_ref, rtol=0, atol=0)
    # without the rule (max_gap_s = inf) the jump swallows the rest of the stream
    s2 = StreamSession(log, _cfg(), window_s=0.0, warmup_s=1.0, max_gap_s=float("inf"))
    s2.run(mixed)
    assert s2.counts.dropped_late == len(rows) - 701


def test_random_stream_rows_only_raise_roboloc_errors(lab):
    """Property: any JSON-like row fed to a planned compiled session either gives estimates
    with finite positions or raises DataError / NumericalError; the session goes on and
    every row is counted (hypothesis, derandomized)."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    from roboloc.errors import DataError, NumericalError
    from roboloc.online import StreamSession

    log, _ = lab
    rows = _rows(log, t_max=3.0)
    s = StreamSession(log, _cfg(), window_s=0.5, warmup_s=1.0)
    s.run(rows[:-1])
    assert s.planned and s.engine == "compiled"
    t_end = rows[-1]["t"]
    num = st.one_of(
        st.floats(allow_nan=True, allow_infinity=True),
        st.floats(min_value=-5.0, max_value=60.0),
        st.integers(-(10**20), 10**20),
        st.just(True),
        st.text(max_size=3),
        st.none(),
    )
    ids = st.one_of(st.sampled_from(["A1", "A2", "A3", "A4", "ZZ", ""]), st.integers(), num)
    row = st.fixed_dictionaries(
        {
            "table": st.sampled_from(["uwb_range", "qr", "imu", "gps", 3]),
            "t": st.one_of(st.floats(min_value=t_end - 2.0, max_value=t_end + 5.0), num),
        },
        optional={
            "anchor_id": ids,
            "range_m": num,
            "x": num,
            "y": num,
            "marker_id": ids,
            "sigma": num,
            "junk": num,
        },
    )
    anything = st.one_of(row, st.lists(num, max_size=3), num)

    @settings(
        max_examples=150,
        deadline=None,
        derandomize=True,
        suppress_health_check=[HealthCheck.function_scoped_fixture],
    )
    @given(anything)
    def feed(r):
        before = s.counts.rows
        try:
            out = s.feed(r)
        except (DataError, NumericalError) as exc:
            assert str(exc)
            out = []
        assert s.counts.rows == before + 1
        for e in out:
            assert np.all(np.isfinite(e.position)) and np.all(np.isfinite(e.position_cov))

    feed()
    c = s.counts
    handled = c.accepted + c.controls + c.dropped_late + c.malformed + c.implausible
    assert handled + c.numerical <= c.rows


@pytest.mark.parametrize("backend", ["auto", "reference"])
def test_same_time_rows_in_table_order_are_put_in_the_offline_order(lab, backend):
    """Within its reordering window the session rolls back to put a QR fix before the ranges
    of its own time stamp that arrived first (core.stream.TIE_RANK), so it still equals the
    offline run; without a window it takes them as they come. Both engines: the compiled one
    and the Python steps of OnlineFilter (``backend = "reference"``)."""
    from roboloc.online import StreamSession
    from roboloc.pipeline import localize

    log, _ = lab
    rows = _rows(log, offline_order=False)
    t_range = {r["t"] for r in rows if r["table"] == "uwb_range"}
    shared = [r for r in rows if r["table"] == "qr" and r["t"] in t_range]
    assert len(shared) >= 2  # fixes that share a time stamp with ranges, after them
    est = localize(log, _cfg(backend="reference"))
    s = StreamSession(log, _cfg(backend=backend), window_s=0.5, warmup_s=1.0)
    t, pos = _last_per_time(s.run(rows))
    assert s.engine == ("compiled" if backend == "auto" else "reference"), s.engine_reason
    np.testing.assert_array_equal(t, est.t)
    np.testing.assert_allclose(pos, est.position, rtol=0, atol=1e-9)
    s0 = StreamSession(log, _cfg(backend=backend), window_s=0.0, warmup_s=1.0)
    _, pos0 = _last_per_time(s0.run(rows))
    assert np.max(np.abs(pos0 - est.position)) > 1e-9  # the order matters on this log
