"""The README stays true: its example runs and its test command is what CI runs."""

from __future__ import annotations

import re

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
