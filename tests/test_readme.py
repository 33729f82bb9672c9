"""The README stays true: its example runs and its test command is what CI runs."""

from __future__ import annotations

import re

import pytest

from conftest import REPO


def _blocks(lang: str) -> list[str]:
    text = (REPO / "README.md").read_text(encoding="utf-8")
    return re.findall(rf"```{lang}\n(.*?)```", text, flags=re.S)


def test_readme_python_example_runs(tmp_path, monkeypatch, capsys):
    (code,) = _blocks("python")
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "README.md", "exec"), {})
    out = capsys.readouterr().out
    m = re.search(r"EKF ([0-9.]+) m, PF ([0-9.]+) m, RTS ([0-9.]+) m", out)
    assert m, out
    ekf, pf, rts = map(float, m.groups())
    # 0.1 m ranging from four anchors: sub-decimetre filtering, and smoothing helps
    assert ekf < 0.15 and pf < 0.15 and rts < ekf


def test_readme_has_exactly_two_setup_commands_and_ci_runs_the_test_one():
    cmds = [b.strip() for b in _blocks("bash")]
    assert len(cmds) == 2
    assert "roboloc demo" in cmds[0]
    ci = (REPO / ".ci" / "run").read_text(encoding="utf-8").splitlines()
    # the README's test command is one line of .ci/run, word for word; the lines before it
    # only install Debian packages that tests need (and skip without)
    assert cmds[1] in ci
    assert ci[-1] == cmds[1]


def _tour() -> list[str]:
    (block,) = _blocks("console")
    return [ln[2:] for ln in block.splitlines() if ln.startswith("$ ")]


@pytest.mark.xdist_group("readme_tour")
def test_readme_tour_runs_command_by_command(tmp_path, monkeypatch):
    """Every command of the README's tour, in order, in a fresh folder (the examples come from
    the installed package via `roboloc examples copy`), each exiting 0."""
    import json
    import shlex

    from roboloc.cli.main import main

    cmds = _tour()
    assert cmds and all(c.startswith("roboloc ") for c in cmds)
    monkeypatch.chdir(tmp_path)
    for cmd in cmds:
        argv = shlex.split(cmd)[1:]
        assert main(["--quiet", *argv]) == 0, cmd
    # what the tour's text says each step leaves behind
    metrics = json.loads((tmp_path / "metrics.json").read_text())["metrics"]
    assert metrics["rmse_m"] < 1.0 and "pcrlb_rmse_m" in metrics
    assert sorted(p.name for p in (tmp_path / "figures").glob("*.png"))
    assert (tmp_path / "cmp" / "summary.md").is_file() and (
        tmp_path / "cmp" / "runs.parquet"
    ).is_file()
    bag = json.loads((tmp_path / "metrics_bag.json").read_text())["metrics"]
    assert bag["rmse_m"] < 1.0
    assert "rpe_trans_m" in json.loads((tmp_path / "metrics_tum.json").read_text())["metrics"]
