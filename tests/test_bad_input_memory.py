"""Memory limits (roboloc.limits) and the pipeline's release of what a run no longer needs."""

from __future__ import annotations

import gc
import importlib
import weakref
from pathlib import Path

import numpy as np
import pytest

from roboloc import limits
from roboloc.errors import ConfigError, RobolocError
from roboloc.limits import (
    ResourceLimitError,
    check_memory,
    format_bytes,
    grid_bytes,
    memory_limit,
    parse_size,
    run_bytes,
    set_memory_limit,
    simulation_bytes,
)

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@pytest.fixture(autouse=True)
def _no_process_limit(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(limits.ENV_VAR, raising=False)
    set_memory_limit(None)
    yield
    set_memory_limit(None)


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("4GiB", 4 * 1024**3),
        ("800MB", 800 * 10**6),
        ("1.5 gb", 1_500_000_000),
        ("512k", 512_000),
        ("2e3", 2000),
        (1234, 1234),
        (1e9, 1_000_000_000),
    ],
)
def test_parse_size(text: object, expected: int) -> None:
    assert parse_size(text) == expected  # type: ignore[arg-type]


def test_parse_size_percent_and_none() -> None:
    ram = limits.physical_memory()
    assert ram is not None and ram > 0
    assert parse_size("25%") == int(ram * 0.25)
    assert parse_size("none") is None and parse_size(None) is None


@pytest.mark.parametrize("bad", ["lots", "-1GB", "0", "150%", "", True, float("nan"), -5])
def test_parse_size_refuses(bad: object) -> None:
    with pytest.raises(ConfigError, match="max_memory"):
        parse_size(bad)  # type: ignore[arg-type]


def test_limit_precedence(monkeypatch: pytest.MonkeyPatch) -> None:
    ram = limits.physical_memory()
    assert ram is not None
    assert memory_limit() == int(ram * limits.DEFAULT_FRACTION)
    monkeypatch.setenv(limits.ENV_VAR, "3GB")
    assert memory_limit() == 3 * 10**9
    set_memory_limit("2GB")  # the CLI's --max-memory
    assert memory_limit() == 2 * 10**9
    assert memory_limit("1GB") == 10**9  # a run's max_memory key
    set_memory_limit("none")
    assert memory_limit() is None
    monkeypatch.setenv(limits.ENV_VAR, "garbage")
    set_memory_limit(None)
    with pytest.raises(ConfigError, match=limits.ENV_VAR):
        memory_limit()


def test_check_memory_message() -> None:
    check_memory("small", 10.0, "1KB")
    with pytest.raises(ResourceLimitError) as info:
        check_memory("grid: 8e9 cells", 62.7 * 1024**3, "4GiB")
    msg = str(info.value)
    assert (
        msg
        == "grid: 8e9 cells: needs about 62.7 GiB, more than the memory limit 4 GiB (max_memory)"
    )
    assert isinstance(info.value, RobolocError)


def test_format_bytes() -> None:
    assert format_bytes(100) == "100 B"
    assert format_bytes(1536) == "1.5 KiB"
    assert format_bytes(3 * 1024**4) == "3 TiB"


def test_estimates_bound_the_real_arrays() -> None:
    """The estimates are upper bounds of what the pipeline really holds (a small run)."""
    from roboloc.pipeline import localize
    from roboloc.pipeline.config import RunConfig
    from roboloc.sim import load_scenario, simulate

    sc = load_scenario(EXAMPLES / "paper_lab.toml")
    log = simulate(sc, 0)
    cells = sum(df.shape[0] * df.shape[1] for df in log.all_tables().values())
    streams = {
        k: (s.rate_hz, len(s.options.get("anchors", s.options.get("beacons", ()))) or 1)
        for k, s in sc.sensors.items()
    }
    assert simulation_bytes(float(log.meta["duration"]), sc.trajectory.rate_hz, streams) >= (
        8 * cells
    )
    est = localize(log, RunConfig.load())
    r = est.result
    kept = sum(
        getattr(r, k).nbytes
        for k in ("mean", "cov", "mean_pred", "cov_pred")
        if getattr(r, k, None) is not None
    )
    assert r.cov_pred is not None  # the pipeline keeps the predicted moments
    assert r.cov_pred_states == tuple(est.position_columns)  # only the position block
    assert kept == 2 * r.mean.nbytes + r.cov.nbytes + r.cov_pred.nbytes
    assert run_bytes(len(est.stream), est.mean.shape[1]) >= kept
    assert grid_bytes(1000, 2) == 1000 * 8 * (2 + 6)


def test_localize_releases_the_log_it_read(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Given a folder, localize drops the Log once planned (the run needs the stream only)."""
    from roboloc.pipeline.config import RunConfig
    from roboloc.sim import simulate_to_dir

    loc = importlib.import_module("roboloc.pipeline.localize")
    folder = simulate_to_dir(EXAMPLES / "paper_lab.toml", tmp_path / "log", 0)
    seen: list[weakref.ref] = []
    real = loc.read_log

    def spy(path: object) -> object:
        log = real(path)
        seen.append(weakref.ref(log))
        return log

    monkeypatch.setattr(loc, "read_log", spy)
    alive: list[bool] = []
    real_run = loc.run_plan

    def run_spy(plan: object, **kw: object) -> object:
        gc.collect()
        alive.append(seen[0]() is not None)
        return real_run(plan, **kw)

    monkeypatch.setattr(loc, "run_plan", run_spy)
    est = loc.localize(folder, RunConfig.load())
    assert alive == [False]  # released before the run allocated its results
    assert np.all(np.isfinite(est.mean))
