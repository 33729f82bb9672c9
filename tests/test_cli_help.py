"""The CLI's help and global flags: valid values equal the library's registries, every
command has an example, --version, --json and the run summary equal the estimate folder."""

from __future__ import annotations

import json
import tomllib

import pytest

from conftest import REPO
from roboloc.cli import main as cli
from roboloc.cli.main import app, main


def test_help_choices_equal_the_library_registries():
    from roboloc.calibrate.cli import KINDS
    from roboloc.pipeline.config import BACKENDS, FILTERS, SENSOR_TABLES

    assert cli.FILTER_CHOICES == FILTERS
    assert cli.BACKEND_CHOICES == BACKENDS
    assert cli.SENSOR_CHOICES == SENSOR_TABLES
    assert cli.CALIBRATION_KINDS == KINDS


def _commands() -> list[str]:
    import typer.main

    group = typer.main.get_command(app)
    return sorted(group.commands)  # type: ignore[attr-defined]


@pytest.mark.parametrize("command", _commands())
def test_every_command_help_has_an_example_and_plain_usage(command, capsys):
    assert main([command, "--help"]) == 0
    out = capsys.readouterr().out
    assert "Example: roboloc " in out, f"roboloc {command} --help shows no example"
    usage = out.splitlines()[0]
    assert "{" not in usage, usage


def test_version(capsys):
    from importlib.metadata import version

    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"roboloc {version('roboloc')}"


@pytest.fixture(scope="module")
def lab_log(tmp_path_factory):
    out = tmp_path_factory.mktemp("help") / "log"
    assert (
        main(["--quiet", "simulate", str(REPO / "examples" / "paper_lab.toml"), "--out", str(out)])
        == 0
    )
    return out


def test_run_json_summary_equals_run_toml(lab_log, tmp_path, capsys):
    est = tmp_path / "est"
    capsys.readouterr()
    assert main(["--json", "run", str(lab_log), "--out", str(est), "--sensors", "uwb_range"]) == 0
    summary = json.loads(capsys.readouterr().out)
    run = tomllib.loads((est / "run.toml").read_text())
    assert summary["epochs"] == run["n_epochs"]
    assert summary["backend"] == run["backend"]
    for name, n in run["n_updates"].items():
        s = summary["sensors"][name]
        assert s["updates"] == n
        assert s["gated"] == run["n_gated"][name]
        assert s["accepted"] + s["gated"] == n


def test_quiet_prints_nothing_and_text_summary_lists_sensors(lab_log, tmp_path, capsys):
    assert main(["--quiet", "run", str(lab_log), "--out", str(tmp_path / "q")]) == 0
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err == ""
    assert main(["run", str(lab_log), "--out", str(tmp_path / "t"), "--sensors", "uwb_range"]) == 0
    out = capsys.readouterr().out
    run = tomllib.loads((tmp_path / "t" / "run.toml").read_text())
    for name in run["n_updates"]:
        assert name in out
    assert "wrote estimate" in out


def test_calibrate_refuses_to_overwrite_without_flag(tmp_path, capsys):
    camp = tmp_path / "camp"
    assert main(["--quiet", "simulate-campaign", "uwb", "--out", str(camp)]) == 0
    noise = tmp_path / "noise.toml"
    assert main(["--quiet", "calibrate", "uwb", str(camp), "--out", str(noise)]) == 0
    before = noise.read_bytes()
    capsys.readouterr()
    assert main(["calibrate", "uwb", str(camp), "--out", str(noise), "--seed", "3"]) == 1
    assert "--overwrite" in capsys.readouterr().err
    assert noise.read_bytes() == before
    assert main(["--quiet", "calibrate", "uwb", str(camp), "--out", str(noise), "--overwrite"]) == 0


def test_max_memory_refuses_before_allocating_and_resets(tmp_path, capsys):
    scenario = str(REPO / "examples" / "paper_lab.toml")
    out = tmp_path / "log"
    assert main(["--max-memory", "1MB", "simulate", scenario, "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "--max-memory" in err and err.count("\n") == 1 and not out.exists()
    assert main(["--max-memory", "lots", "simulate", scenario, "--out", str(out)]) == 1
    assert "'lots'" in capsys.readouterr().err
    # the limit belongs to that invocation only
    assert main(["--quiet", "simulate", scenario, "--out", str(out)]) == 0
