"""Shared test fixtures and the set-up that lets the suite run in parallel (pytest-xdist).

- ``datasets_dir``: paths to the recorded datasets (skipped with a message when absent).
- Every test runs with its own empty ``tmp_path`` as the working directory, so a test that
  writes to a relative or default path (``bench-out``, ``metrics.json`` ...) cannot leave files
  in the repository or collide with a test running at the same time in another worker.
- numba's on-disk cache (``cache=True``) is shared by the xdist workers. numba writes a cache
  entry as "read the index, add a numbered entry, write the index, write the data file" without
  a lock between processes, so two workers compiling *different signatures of one function*
  at the same time can both take data file ``.1.nbc`` and leave an index entry that points at
  the other signature's code (and a reader can see the new index before its data file exists,
  loading a stale one). :func:`_serialise_numba_compiles` takes a per-function file lock
  around each compile-or-load, so each kernel is compiled once per cache and the other worker
  loads it instead of compiling it again (a lock is held only while that function is being
  compiled or loaded; workers never wait for kernels they do not use).
- On a cold cache the first two workers compile disjoint kernel sets side by side before
  their first tests (:func:`_compile_side_by_side`: worker 0 the particle filter's, about
  100 s, worker 1 the EKF's, UKF's and grid's, about 75 s); before, both workers' first tests
  needed the same kernels and one waited on the other's lock (cold suite 10:20 -> 9:47).
- Distribution (``--dist loadgroup`` in ``pyproject.toml``): tests are spread over the workers
  one by one, except that :func:`pytest_collection_modifyitems` puts the tests that share a
  module- or class-scoped fixture instance (a simulated log, a benchmark report, a fitted
  model) into one ``xdist_group``, so that fixture is built once, on one worker. Tests marked
  ``slow`` that share no fixture are collected first, so that the longest single tests start
  early instead of leaving one worker running alone at the end.
"""

from __future__ import annotations

import hashlib
import shutil
import signal
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[1]
DATASETS = (REPO.parent / "shared" / "datasets").resolve()


@pytest.fixture(scope="session")
def datasets_dir() -> Path:
    """``../shared/datasets`` beside the repository, or skip."""
    if not DATASETS.is_dir():
        pytest.skip(
            f"recorded datasets not found at {DATASETS}; place ../shared/datasets beside the repo"
        )
    return DATASETS


@pytest.fixture(scope="session", autouse=True)
def _sigint_as_a_user_sends_it() -> None:
    """Give SIGINT Python's handler if the suite inherited it ignored.

    A shell without job control starts a background command (``cmd &``, ``nohup``) with
    SIGINT ignored, and an ignored signal stays ignored across ``exec``: the Ctrl-C tests'
    subprocesses would then never see the signal, and the in-process ones would get no
    KeyboardInterrupt. With a handler installed here, children start with the default
    disposition (handlers are reset on exec), as from a terminal.
    """
    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


#: Filters whose 2-D kernels each xdist worker compiles first (see
#: :func:`_compile_side_by_side`): the particle filter's take about as long as the others'.
_WARM_UP = {0: ("pf",), 1: ("ekf", "ukf", "grid")}


@pytest.fixture(scope="session", autouse=True)
def _compile_side_by_side(request: pytest.FixtureRequest) -> None:
    """Compile disjoint sets of kernels on the first two xdist workers before their tests.

    On a cold numba cache (a fresh clone: CI) the particle filter's kernels take about 100 s
    to compile and the EKF's, UKF's and grid's about 75 s together. A worker that needs a
    kernel the other one is compiling waits for it (:func:`_serialise_numba_compiles`), and
    the first tests of both workers need the same ones; so worker 0 compiles the PF and
    worker 1 the others, side by side, through one short run each on a one-ray paper_lab
    log (every sensor set shares these kernels). With a warm cache this costs a second or
    two per worker; without xdist it does nothing.
    """
    worker = getattr(request.config, "workerinput", {}).get("workerid", "")
    if not worker.startswith("gw") or int(worker[2:]) not in _WARM_UP:
        return
    import tomllib

    from roboloc.pipeline import RunConfig, localize
    from roboloc.sim import simulate_to_dir
    from roboloc.sim.scenario import parse_scenario

    data = tomllib.loads((REPO / "examples" / "paper_lab.toml").read_text(encoding="utf-8"))
    data["trajectory"]["n_rays"] = 1
    sc = parse_scenario(data, file="examples/paper_lab.toml", base_dir=REPO / "examples")
    root = Path(tempfile.mkdtemp(prefix=f"roboloc-warm-up-{worker}-"))
    try:
        simulate_to_dir(sc, root / "log", 0, fmt="parquet")
        for filt in _WARM_UP[int(worker[2:])]:
            localize(root / "log", RunConfig.load(overrides={"filter": filt}))
    finally:
        shutil.rmtree(root, ignore_errors=True)


@pytest.fixture(autouse=True)
def _cwd_in_tmp_path(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Run each test in its own empty working directory (tests use absolute paths)."""
    monkeypatch.chdir(tmp_path)


def _serialise_numba_compiles() -> None:
    """Wrap numba's ``Dispatcher.compile`` in a per-function inter-process file lock.

    Only dispatchers with an on-disk cache are locked; the lock file is keyed by the cache's
    index path, so the workers of one run (and concurrent runs in the same tree) share it.
    Re-entrant within a process (a kernel that compiles another signature of itself).
    """
    try:
        import fcntl

        from numba.core.dispatcher import Dispatcher
    except ImportError:  # pragma: no cover - non-POSIX or no numba
        return
    original: Callable[..., Any] = Dispatcher.compile
    if getattr(original, "_roboloc_locked", False):
        return
    lock_dir = Path(tempfile.gettempdir()) / "roboloc-numba-locks"
    held: set[str] = set()

    def compile(self: Any, sig: Any) -> Any:
        cache_file = getattr(getattr(self, "_cache", None), "_cache_file", None)
        index = getattr(cache_file, "_index_path", None)
        if not isinstance(index, str) or index in held:
            return original(self, sig)
        lock_dir.mkdir(parents=True, exist_ok=True)
        name = hashlib.sha1(index.encode("utf-8")).hexdigest()[:24] + ".lock"
        with open(lock_dir / name, "a", encoding="utf-8") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            held.add(index)
            try:
                return original(self, sig)
            finally:
                held.discard(index)
                fcntl.flock(fh, fcntl.LOCK_UN)

    compile._roboloc_locked = True  # type: ignore[attr-defined]
    Dispatcher.compile = compile  # type: ignore[method-assign]


def pytest_configure(config: pytest.Config) -> None:
    _serialise_numba_compiles()


_SHARED_SCOPES = ("module", "class", "package")


def _shared_fixtures(item: pytest.Item) -> list[str]:
    """``file::fixture[param]`` of each module/class-scoped fixture instance ``item`` uses."""
    info = getattr(item, "_fixtureinfo", None)
    if info is None:
        return []
    callspec = getattr(item, "callspec", None)
    used = []
    for name in item.fixturenames:  # type: ignore[attr-defined]
        defs = info.name2fixturedefs.get(name)
        if not defs or defs[-1].scope not in _SHARED_SCOPES:
            continue
        index = callspec.indices.get(name) if callspec is not None else None
        used.append(f"{item.path.name}::{name}" + ("" if index is None else f"[{index}]"))
    return used


def _find(parent: dict[str, str], key: str) -> str:
    while parent.setdefault(key, key) != key:
        parent[key] = parent[parent[key]]
        key = parent[key]
    return key


@pytest.hookimpl(tryfirst=True)  # before xdist reads the xdist_group marks
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    # tests linked by any shared fixture instance form one group (union-find over instances)
    parent: dict[str, str] = {}
    uses = {item.nodeid: _shared_fixtures(item) for item in items}
    for keys in uses.values():
        for k in keys[1:]:
            parent[_find(parent, k)] = _find(parent, keys[0])
    early = set()
    for item in items:
        keys = uses[item.nodeid]
        if keys and item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(_find(parent, keys[0])))
        # a test that shares a fixture stays beside its module's other tests (moving it
        # would tear the fixture down and build it again in a serial run)
        if not keys and item.get_closest_marker("slow") is not None:
            early.add(item.nodeid)
    # stable: file order is kept among the early tests and among the others
    items.sort(key=lambda it: it.nodeid not in early)


def check_heading_fit_jacobian(
    monkeypatch: pytest.MonkeyPatch,
    fit: Callable[[Any, float], Any],
    ctx: Any,
    spread: Callable[[int], list[float]],
    seed: int,
) -> None:
    """The analytic Jacobian an IMU heading fit (``fit(ctx, t0)``: ``pipeline.prior``'s
    ``heading_from_imu`` / ``heading_from_imu_3d``) hands to ``_heading_fit``, against central
    differences of its residuals at 5 random parameter vectors (a start heading plus normal
    offsets of sd ``spread(n)``), and the fit with it against the fit with scipy's forward
    differences: the same heading to 1e-6 rad, the same sd to 1e-4."""
    import math

    import numpy as np

    import roboloc.pipeline.prior as pr

    seen: dict[str, Any] = {}
    orig = pr._heading_fit

    def spy(resid: Any, start: Any, k: int, jac: Any = None) -> Any:
        seen.update(resid=resid, start=start, jac=jac)
        return orig(resid, start, k, jac)

    monkeypatch.setattr(pr, "_heading_fit", spy)
    got = fit(ctx, 0.0)
    assert got is not None and seen["jac"] is not None
    resid, jac, start = seen["resid"], seen["jac"], seen["start"]
    rng = np.random.default_rng(seed)
    for _ in range(5):
        q = start(rng.uniform(-math.pi, math.pi))
        q = q + rng.normal(0.0, spread(q.size))
        J = jac(q)
        h = 1e-6
        fd = np.column_stack(
            [(resid(q + h * e) - resid(q - h * e)) / (2 * h) for e in np.eye(q.size)]
        )
        np.testing.assert_allclose(J, fd, rtol=1e-5, atol=1e-5 * float(np.max(np.abs(fd))))
    monkeypatch.setattr(pr, "_heading_fit", lambda resid, start, k, jac=None: orig(resid, start, k))
    ref = fit(ctx, 0.0)
    assert ref is not None
    dh = math.atan2(math.sin(got[0] - ref[0]), math.cos(got[0] - ref[0]))
    assert abs(dh) <= 1e-6 and got[1] == pytest.approx(ref[1], rel=1e-4)


def linear_bias_case(walk: tuple[float, float], n_epochs: int) -> tuple[Any, list[Any], Any, float]:
    """A linear-Gaussian bias-state model for bound tests (``tests/test_eval_bounds.py``,
    ``tests/test_bias_steps.py``): constant velocity in 2-D plus two bias states walking at
    ``walk`` (m^2/s), measured as x + b1, y + b2 at 10 Hz (R = 0.04) with an unbiased fix
    (R = 0.01) every 25th epoch. Returns ``(motion, schedule, P0, dt)``."""
    import numpy as np

    from roboloc.models import ConstantVelocity, LinearSensor
    from roboloc.models.augment import BiasWalkMotion

    motion = BiasWalkMotion(ConstantVelocity(dims=2, accel_psd=0.2), walk)
    n = motion.dim
    Hb = np.zeros((2, n))
    Hb[0, 0] = Hb[0, 4] = 1.0
    Hb[1, 1] = Hb[1, 5] = 1.0
    biased = LinearSensor(H_mat=Hb, R_mat=0.04 * np.eye(2))
    fix = LinearSensor(H_mat=np.eye(2, n), R_mat=0.01 * np.eye(2))
    P0 = np.diag([1.0, 1.0, 0.1, 0.1, 0.09, 0.09])
    dt = 0.1
    sched = [(dt, None, [biased] + ([fix] if k % 25 == 24 else [])) for k in range(n_epochs)]
    return motion, sched, P0, dt
