"""Compiled grid backend: chunked runs (issue 13) and per-measurement sigma (issue 12).

* Blocks: the kernel runs over blocks of epochs with its state carried; every block size
  gives the same numbers to the bit as one block over the whole run, ``on_progress`` sees
  every block, and a real SIGINT sent while the kernel runs stops the run between blocks.
* Per-measurement sigma: an update with ``upd_rscale = c^2`` must equal the reference grid
  filter given the same sensor with its noise scaled (the independent answer: a second
  sensor of the model, identical but for a noise family of scale times c, which the
  reference GridFilter evaluates with its own Python likelihood); ``upd_rscale = 1`` is
  identical to the bit to a schedule without the field.
"""

from __future__ import annotations

import os
import signal
import threading

import numpy as np
import pytest

from roboloc.core.belief import Gaussian
from roboloc.core.model import StateSpaceModel
from roboloc.core.schedule import compile_stream
from roboloc.core.stream import Stream
from roboloc.filters.backends import grid as backend
from roboloc.filters.grid import Grid, GridFilter
from roboloc.filters.run import gate_thresholds, run_filter
from roboloc.models.motion import RandomWalk
from roboloc.models.noise import Gaussian1D, GaussianMixture2, Nlos, StudentT
from roboloc.models.sensors import UwbRange


class _WithRscale:
    """A schedule with ``upd_rscale`` replaced (attribute access only, as the backend uses)."""

    def __init__(self, sched, rscale):
        self._s = sched
        self.upd_rscale = rscale

    def __getattr__(self, name):
        return getattr(self._s, name)


def _controls_case():
    """2-D random walk with velocity controls (the held control is carried across blocks)."""
    rng = np.random.default_rng(3)
    sensors = {
        "a": UwbRange((0.0, 0.0, 2.0), dims=2, tag_height=0.3),
        "b": UwbRange((4.0, 0.0, 2.0), dims=2, tag_height=0.3, noise=StudentT(0.1, 4.0)),
        "c": UwbRange((2.0, 3.0), dims=2),
    }
    model = StateSpaceModel(RandomWalk(dims=2, sigma_rate=0.1), sensors, controls={"vel"})
    parts = {}
    truth = lambda t: np.array([1.0 + 0.3 * t, 1.5 - 0.1 * t])  # noqa: E731
    for i, nm in enumerate(sensors):
        t = np.arange(0.0, 4.0, 0.1) + 0.03 * i
        parts[nm] = (t, np.array([[sensors[nm].sample(truth(tt), rng)[0]] for tt in t]))
    tc = np.arange(0.0, 4.0, 0.25)
    parts["vel"] = (tc, np.column_stack([0.3 + 0.0 * tc, -0.1 + 0.02 * np.sin(tc)]))
    stream = Stream.merge(parts)
    filt = GridFilter(Grid.regular([-0.5, -0.5], [4.5, 3.5], 0.05))
    prior = Gaussian([1.1, 1.4], np.diag([0.1, 0.1]))
    return filt, model, prior, stream


@pytest.fixture(scope="module")
def case():
    filt, model, prior, stream = _controls_case()
    sched = compile_stream(stream, model)
    gates = {"a": 9.0, "b": 9.0, "c": 9.0}
    whole = backend.run(filt, model, prior, sched, gates=gates, block_epochs=sched.n_epochs)
    return filt, model, prior, sched, gates, whole


def _assert_identical(a, b) -> None:
    for f in ("t", "mean", "cov", "mean_pred", "cov_pred"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    assert list(a.traces) == list(b.traces)
    for nm, ta in a.traces.items():
        tb = b.traces[nm]
        for f in ("row", "innovation", "S", "nis", "loglik", "accepted"):
            np.testing.assert_array_equal(getattr(ta, f), getattr(tb, f), err_msg=f"{nm}.{f}")
    assert a.events == b.events


@pytest.mark.parametrize("block", [1, 2, 7, 50, None])
def test_every_block_size_gives_the_same_bits(case, block) -> None:
    filt, model, prior, sched, gates, whole = case
    seen: list[tuple[int, int]] = []
    res = backend.run(
        filt,
        model,
        prior,
        sched,
        gates=gates,
        block_epochs=block,
        on_progress=lambda d, n: seen.append((d, n)),
    )
    _assert_identical(res, whole)
    T = sched.n_epochs
    assert seen and seen[-1] == (T, T)
    done = [d for d, _ in seen]
    assert done == sorted(set(done)) and all(n == T for _, n in seen)
    if block is not None:
        assert len(seen) == -(-T // block)


def test_run_filter_equals_the_blocked_backend(case) -> None:
    filt, model, prior, sched, _, _ = case
    # the whole-run result through the one door equals the backend's own result
    _, _, _, stream = _controls_case()
    res = run_filter(filt, model, prior, stream, backend="compiled", gate_prob=None)
    ref = backend.run(filt, model, prior, sched, block_epochs=3)
    np.testing.assert_array_equal(res.mean, ref.mean)


def test_sigint_while_the_kernel_runs_stops_between_blocks(case) -> None:
    filt, model, prior, sched, _, _ = case
    first = threading.Event()
    seen: list[int] = []

    def progress(done: int, total: int) -> None:
        seen.append(done)
        first.set()

    def interrupter() -> None:
        first.wait(60.0)
        os.kill(os.getpid(), signal.SIGINT)

    th = threading.Thread(target=interrupter, daemon=True)
    th.start()
    with pytest.raises(KeyboardInterrupt):
        # one epoch per block: the signal lands while a later block is in the kernel
        backend.run(filt, model, prior, sched, block_epochs=1, on_progress=progress)
        for _ in range(100):  # pragma: no cover - only if the run ended before the signal
            threading.Event().wait(0.05)
    th.join(5.0)
    assert seen and seen[-1] < sched.n_epochs


# ---------------------------------------------------------------- per-measurement sigma

_ANCHOR = (0.2, 0.1, 2.0)
_FAMILIES = {
    "gaussian": lambda c: Gaussian1D(0.1 * c, bias=0.03),
    "student_t": lambda c: StudentT(0.08 * c, 4.0, bias=-0.02),
    "mixture": lambda c: GaussianMixture2(0.1 * c, 0.4 * c, 0.2),
    "nlos": lambda c: Nlos(0.05, 0.05 * c),
}


def _sigma_case(family: str):
    """Ranges to one anchor at distinct times; every third row has its own sigma (c = 1.7,
    every fifth c = 0.6); a second anchor with the plain noise keeps the fix observable."""
    rng = np.random.default_rng(11)
    make = _FAMILIES[family]
    other = UwbRange((3.5, 2.8, 2.0), dims=2, tag_height=0.3)
    plain = UwbRange(_ANCHOR, dims=2, tag_height=0.3, noise=make(1.0))
    t = np.arange(0.0, 3.0, 0.05)
    c = np.ones(t.shape[0])
    c[::3] = 1.7
    c[::5] = 0.6
    truth = lambda tt: np.array([1.0 + 0.3 * tt, 1.2 + 0.1 * tt])  # noqa: E731
    z = np.array([plain.sample(truth(tt), rng)[0] for tt in t])
    zo = np.array([other.sample(truth(tt), rng)[0] for tt in t + 0.025])
    # compiled: one sensor, upd_rscale = c^2 on its rows
    model1 = StateSpaceModel(RandomWalk(dims=2, sigma_rate=0.2), {"r": plain, "o": other})
    stream1 = Stream.merge({"r": (t, z[:, None]), "o": (t + 0.025, zo[:, None])})
    sched = compile_stream(stream1, model1)
    rs = np.ones(sched.upd_sensor.shape[0])
    r_rows = np.flatnonzero(sched.upd_sensor == sched.sensor_names.index("r"))
    rs[r_rows] = c**2
    # reference: a separate sensor per distinct c, with its noise scaled
    sensors2 = {"o": other}
    parts: dict = {"o": (t + 0.025, zo[:, None])}
    for cv in np.unique(c):
        nm = f"r{cv:g}"
        sensors2[nm] = UwbRange(_ANCHOR, dims=2, tag_height=0.3, noise=make(float(cv)))
        sel = c == cv
        parts[nm] = (t[sel], z[sel, None])
    model2 = StateSpaceModel(RandomWalk(dims=2, sigma_rate=0.2), sensors2)
    stream2 = Stream.merge(parts)
    filt = GridFilter(Grid.regular([-0.5, -0.5], [4.5, 3.5], 0.05))
    prior = Gaussian([1.1, 1.1], np.diag([0.2, 0.2]))
    return filt, model1, sched, rs, model2, stream2, prior


@pytest.mark.parametrize("family", sorted(_FAMILIES))
def test_rscale_equals_the_reference_with_a_scaled_noise(family) -> None:
    filt, model1, sched, rs, model2, stream2, prior = _sigma_case(family)
    gp = {nm: 0.99 for nm in model2.sensors}
    gates = gate_thresholds({"r": 0.99, "o": 0.99}, model1)
    comp = backend.run(filt, model1, prior, _WithRscale(sched, rs), gates=gates)
    ref = run_filter(filt, model2, prior, stream2, backend="reference", gate_prob=gp)
    assert ref.backend == "reference"
    h = min(filt.grid.resolution)
    np.testing.assert_array_equal(comp.t, ref.t)
    np.testing.assert_allclose(comp.mean, ref.mean, rtol=0, atol=1e-9 * h)
    np.testing.assert_allclose(comp.cov, ref.cov, rtol=0, atol=1e-9 * h**2)
    np.testing.assert_allclose(comp.cov_pred, ref.cov_pred, rtol=0, atol=1e-9 * h**2)
    # the range updates in time order: the same innovation statistics and gate decisions
    names = [nm for nm in ref.traces if nm != "o"]
    order = np.argsort(np.concatenate([ref.traces[nm].t for nm in names]), kind="stable")

    def cat(f):
        return np.concatenate([getattr(ref.traces[nm], f) for nm in names])[order]

    tc = comp.traces["r"]
    np.testing.assert_array_equal(tc.t, cat("t"))
    np.testing.assert_array_equal(tc.accepted, cat("accepted"))
    np.testing.assert_allclose(tc.S, cat("S"), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(tc.nis, cat("nis"), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(tc.loglik, cat("loglik"), rtol=0, atol=1e-9)
    # the per-row sigma changed the answer (the test is not vacuous)
    plain = backend.run(filt, model1, prior, sched, gates=gates)
    assert np.max(np.abs(plain.mean - comp.mean)) > 1e-3 * h


def test_rscale_one_is_identical_to_no_rscale(case) -> None:
    filt, model, prior, sched, gates, whole = case
    ones = np.ones(sched.upd_sensor.shape[0])
    res = backend.run(filt, model, prior, _WithRscale(sched, ones), gates=gates)
    _assert_identical(res, whole)


@pytest.mark.parametrize("family", ["gaussian", "student_t", "nlos"])
def test_stream_sigma_compiled_equals_reference(family) -> None:
    """Through the one door: a stream with per-row sigmas (Stream.merge's third entry), the
    compiled grid against the reference loop's scaled sensors."""
    rng = np.random.default_rng(4)
    make = _FAMILIES[family]
    sensors = {
        "r": UwbRange(_ANCHOR, dims=2, tag_height=0.3, noise=make(1.0)),
        "o": UwbRange((3.5, 2.8, 2.0), dims=2, tag_height=0.3),
    }
    model = StateSpaceModel(RandomWalk(dims=2, sigma_rate=0.2), sensors)
    t = np.arange(0.0, 2.0, 0.05)
    x = np.array([1.2, 1.3])
    z = np.array([[sensors["r"].sample(x, rng)[0]] for _ in t])
    zo = np.array([[sensors["o"].sample(x, rng)[0]] for _ in t])
    nominal = float(np.sqrt(sensors["r"].R(None)[0, 0]))
    sig = np.full(t.shape[0], np.nan)
    sig[::3] = 1.7 * nominal
    sig[1::4] = 0.6 * nominal
    stream = Stream.merge({"r": (t, z, sig), "o": (t + 0.025, zo)})
    filt = GridFilter(Grid.regular([-0.5, -0.5], [4.5, 3.5], 0.05))
    prior = Gaussian([1.1, 1.1], np.diag([0.2, 0.2]))
    gp = {"r": 0.99, "o": 0.99}
    c = run_filter(filt, model, prior, stream, backend="compiled", gate_prob=gp)
    r = run_filter(filt, model, prior, stream, backend="reference", gate_prob=gp)
    assert c.backend == "grid" and r.backend == "reference"
    h = min(filt.grid.resolution)
    np.testing.assert_allclose(c.mean, r.mean, rtol=0, atol=1e-9 * h)
    np.testing.assert_allclose(c.cov, r.cov, rtol=0, atol=1e-9 * h**2)
    for nm in ("r", "o"):
        np.testing.assert_array_equal(c.traces[nm].accepted, r.traces[nm].accepted)
        np.testing.assert_allclose(c.traces[nm].S, r.traces[nm].S, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(c.traces[nm].loglik, r.traces[nm].loglik, atol=1e-9)
    plain = run_filter(filt, model, prior, Stream.merge({"r": (t, z), "o": (t + 0.025, zo)}))
    assert np.max(np.abs(plain.mean - c.mean)) > 1e-3 * h
