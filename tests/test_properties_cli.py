"""Property-based bad input (issue 13, item 6): random malformed logs, scenarios and
configurations fed to the library and to the CLI in-process.

Properties: the only exceptions escaping a library call are RobolocError subclasses with a
non-empty one-line message; ``roboloc.cli.main.main`` returns 0, 1 or 2 and never prints a
traceback. Hypothesis runs derandomized (a fixed seed) with small ``max_examples`` so the module
takes well under 30 s; ``ROBOLOC_MAX_MEMORY`` is set low so that a mutated size (a duration of
1e300 s, 10^9 particles) is refused at once instead of run.
"""

from __future__ import annotations

import copy
import shutil
import tomllib
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from roboloc.cli.main import main
from roboloc.errors import RobolocError
from roboloc.io.log import read_log
from roboloc.io.toml_write import dumps as toml_dumps
from roboloc.pipeline.config import RunConfig, default_config_dict
from roboloc.sim import parse_scenario

TINY = """\
name = "tiny"
dims = 2
tag_height = 0.3
[world]
preset = "paper_lab"
anchor_height = 2.0
[trajectory]
kind = "straight_line"
start = [2.0, 2.0]
heading = 0.3
length = 3.0
speed = 1.0
rate_hz = 10.0
[sensors.uwb_range]
rate_hz = 10.0
[sensors.odometry]
rate_hz = 10.0
"""

SETTINGS = settings(
    max_examples=20,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)

NASTY_TEXT = st.sampled_from(
    ["", " ", "nan", "inf", "-inf", "1e308", "-1e308", "1e-320", "0", "-1", "abc", '"', ",",
     "\t", "é", "\x00", "1,2", "NaN", "null", "true", "A1", "9" * 40]
)  # fmt: skip
NASTY_VALUE = st.one_of(
    st.integers(min_value=-(10**12), max_value=10**12),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8),
    st.booleans(),
    st.lists(st.floats(allow_nan=False, allow_infinity=False, width=32), max_size=4),
    st.dictionaries(st.text(max_size=4), st.integers(), max_size=2),
)


def _one_line_robo(exc: BaseException) -> None:
    assert isinstance(exc, RobolocError), f"{type(exc).__name__}: {exc}"
    msg = str(exc)
    assert msg.strip() and "\n" not in msg.strip(), repr(msg)


def _cli(capsys: pytest.CaptureFixture[str], argv: list[str]) -> None:
    capsys.readouterr()
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc in (0, 1, 2), (rc, err)
    assert "Traceback" not in err, err
    if rc == 1:
        assert any(ln.startswith("roboloc: error: ") for ln in err.splitlines()), err


@pytest.fixture(scope="module")
def tiny_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("prop")
    sc = d / "tiny.toml"
    sc.write_text(TINY, encoding="utf-8")
    log = d / "log"
    assert main(["-q", "simulate", str(sc), "--out", str(log)]) == 0
    assert main(["-q", "run", str(log), "--out", str(d / "warm")]) == 0  # compile once
    return log


@pytest.fixture(autouse=True)
def _small_memory_limit(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ROBOLOC_MAX_MEMORY", "200MB")


# ---- logs ----------------------------------------------------------------------------------

_FILES = ["uwb_range.csv", "odometry.csv", "anchors.csv", "truth.csv", "meta.toml"]


@st.composite
def _mutation(draw: st.DrawFn) -> tuple[str, str, Any]:
    name = draw(st.sampled_from(_FILES))
    kind = draw(st.sampled_from(["byte", "truncate", "cell", "line", "dropline", "header"]))
    return name, kind, draw(st.integers(min_value=0, max_value=10**6))


def _apply(path: Path, kind: str, k: int, draw_text: str) -> None:
    data = path.read_bytes()
    n = max(len(data), 1)
    if kind == "byte":
        i = k % n
        data = data[:i] + bytes([k % 256]) + data[i + 1 :]
    elif kind == "truncate":
        data = data[: k % n]
    else:
        lines = data.decode("utf-8", "surrogateescape").split("\n")
        i = k % max(len(lines), 1)
        if kind == "cell":
            cells = lines[i].split(",")
            cells[k % len(cells)] = draw_text
            lines[i] = ",".join(cells)
        elif kind == "line":
            lines.insert(i, draw_text)
        elif kind == "dropline":
            del lines[i]
        else:  # header
            lines[0] = lines[0].replace(
                lines[0].split(",")[k % len(lines[0].split(","))], draw_text
            )
        data = "\n".join(lines).encode("utf-8", "surrogateescape")
    path.write_bytes(data)


@SETTINGS
@given(muts=st.lists(st.tuples(_mutation(), NASTY_TEXT), min_size=1, max_size=3))
def test_malformed_logs(
    muts: list[tuple[tuple[str, str, int], str]],
    tiny_log: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    log = tmp_path / "log"
    shutil.rmtree(log, ignore_errors=True)
    shutil.copytree(tiny_log, log)
    for (name, kind, k), text in muts:
        _apply(log / name, kind, k, text)
    try:
        read_log(log)
    except Exception as exc:
        _one_line_robo(exc)
    out = tmp_path / "est"
    shutil.rmtree(out, ignore_errors=True)
    _cli(capsys, ["-q", "run", str(log), "--out", str(out)])


# ---- scenarios ------------------------------------------------------------------------------

_BASE_SCENARIO = tomllib.loads(TINY)


def _paths(d: dict[str, Any], prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    out = []
    for k, v in d.items():
        out.append((*prefix, k))
        if isinstance(v, dict):
            out.extend(_paths(v, (*prefix, k)))
    return out


_SCENARIO_PATHS = _paths(_BASE_SCENARIO)


def _set(d: dict[str, Any], path: tuple[str, ...], value: Any, delete: bool) -> None:
    for k in path[:-1]:
        if not isinstance(d.get(k), dict):
            return
        d = d[k]
    if delete:
        d.pop(path[-1], None)
    else:
        d[path[-1]] = value


@SETTINGS
@given(
    edits=st.lists(
        st.tuples(st.sampled_from(_SCENARIO_PATHS), NASTY_VALUE, st.booleans()),
        min_size=1,
        max_size=3,
    )
)
def test_malformed_scenarios(
    edits: list[tuple[tuple[str, ...], Any, bool]],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    data = copy.deepcopy(_BASE_SCENARIO)
    for path, value, delete in edits:
        _set(data, path, value, delete)
    try:
        parse_scenario(data, file="s.toml")
    except Exception as exc:
        _one_line_robo(exc)
    try:
        text = toml_dumps(data)
    except Exception:
        return
    sc = tmp_path / "s.toml"
    sc.write_text(text, encoding="utf-8")
    out = tmp_path / "log"
    shutil.rmtree(out, ignore_errors=True)
    _cli(capsys, ["-q", "simulate", str(sc), "--out", str(out)])


# ---- configurations ---------------------------------------------------------------------------

_CONFIG_PATHS = [p for p in _paths(default_config_dict()) if p[0] != "sensor" or len(p) <= 3]


@SETTINGS
@given(
    edits=st.lists(
        st.tuples(
            st.one_of(st.sampled_from(_CONFIG_PATHS), st.tuples(st.text(min_size=1, max_size=6))),
            NASTY_VALUE,
            st.booleans(),
        ),
        min_size=1,
        max_size=3,
    )
)
def test_malformed_configurations(
    edits: list[tuple[tuple[str, ...], Any, bool]],
    tiny_log: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    data = default_config_dict()
    for path, value, delete in edits:
        _set(data, path, value, delete)
    try:
        RunConfig.from_dict(data)
    except Exception as exc:
        _one_line_robo(exc)
    try:
        text = toml_dumps(data)
    except Exception:
        return
    cfg = tmp_path / "run.toml"
    cfg.write_text(text, encoding="utf-8")
    out = tmp_path / "est"
    shutil.rmtree(out, ignore_errors=True)
    _cli(capsys, ["-q", "run", str(tiny_log), "--config", str(cfg), "--out", str(out)])
