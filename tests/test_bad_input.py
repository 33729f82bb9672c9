"""Bad input through the CLI (issue 13, items 2 and 3; catalogue in docs/bad_input.md).

Every case runs ``roboloc.cli.main.main([...])`` in-process and checks the exit code, that
stderr is one ``roboloc: error:`` line naming the file (and byte offset / key) without a
traceback, and that no output was left behind.
"""

from __future__ import annotations

import os
import shutil
import tomllib
from pathlib import Path

import pytest

from roboloc.cli.main import main
from roboloc.errors import DataError
from roboloc.io.log import read_log
from roboloc.pipeline.config import RunConfig

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
LONG = Path(__file__).resolve().parents[1] / "benchmarks" / "long_ranges.toml"


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from roboloc.sim import simulate_to_dir

    return simulate_to_dir(EXAMPLES / "paper_lab.toml", tmp_path_factory.mktemp("bad") / "lab", 0)


@pytest.fixture(scope="module")
def lab_est(lab: Path) -> Path:
    out = lab.parent / "est"
    assert main(["-q", "run", str(lab), "--out", str(out)]) == 0
    return out


def _err(capsys: pytest.CaptureFixture[str], argv: list[str], code: int = 1) -> str:
    capsys.readouterr()
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == code, err
    if code == 1:
        lines = [ln for ln in err.splitlines() if ln.startswith("roboloc: error:")]
        assert len(lines) == 1, err
        assert "Traceback" not in err
        return lines[0]
    return err


def _copy_log(lab: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "log"
    shutil.copytree(lab, dst)
    return dst


def _plant_byte(path: Path, offset: int, byte: bytes = b"\xff") -> int:
    data = bytearray(path.read_bytes())
    data[offset : offset + 1] = byte
    path.write_bytes(bytes(data))
    return offset


# ---- decoding ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "where"),
    [("uwb_range.csv", 0.6), ("anchors.csv", 0.5), ("imu.csv", 0.99), ("meta.toml", 0.3)],
)
def test_non_utf8_byte_in_a_log_file(
    name: str, where: float, lab: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = _copy_log(lab, tmp_path)
    f = log / name
    at = _plant_byte(f, int(where * (f.stat().st_size - 2)))
    line = _err(capsys, ["run", str(log), "--out", str(tmp_path / "est")])
    assert f"{f}: byte offset {at}: byte 0xff is not UTF-8" in line
    assert not (tmp_path / "est").exists()
    with pytest.raises(DataError, match=f"byte offset {at}"):
        read_log(log)


def test_incomplete_utf8_sequence_at_a_chunk_boundary(tmp_path: Path) -> None:
    from roboloc.io.text import utf8_error

    f = tmp_path / "x.csv"
    head = b"a" * ((1 << 20) - 1)
    f.write_bytes(head + "é".encode()[:1] + b"z")  # first byte of a 2-byte sequence, then z
    err = utf8_error(f)
    assert err is not None and f"byte offset {len(head)}:" in str(err)
    f.write_bytes(head + "é".encode() + b"z")  # the same sequence split over two chunks: valid
    assert utf8_error(f) is None


def test_non_utf8_scenario(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    sc = tmp_path / "s.toml"
    text = (EXAMPLES / "paper_lab.toml").read_bytes()
    at = text.index(b"\n") + 1
    sc.write_bytes(text[:at] + b"# caf\xe9\n" + text[at:])
    line = _err(capsys, ["simulate", str(sc), "--out", str(tmp_path / "log")])
    assert f"{sc}: byte offset {at + 5}: byte 0xe9" in line


def test_non_utf8_config_and_noise_file(
    lab: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "run.toml"
    cfg.write_bytes(b'filter = "ekf"\n# \xc3\x28\n')
    line = _err(capsys, ["run", str(lab), "--config", str(cfg), "--out", str(tmp_path / "e")])
    assert f"{cfg}: byte offset 17: byte 0xc3" in line
    with pytest.raises(DataError, match="byte offset 17"):
        RunConfig.load(cfg)
    noise = tmp_path / "noise.toml"
    noise.write_bytes(b"[uwb_range]\nsigma = 0.1 # \xff\n")
    line = _err(capsys, ["run", str(lab), "--noise", str(noise), "--out", str(tmp_path / "e")])
    assert f"{noise}: byte offset 26: byte 0xff" in line


def test_non_utf8_calibration_csv(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    camp = tmp_path / "camp"
    assert main(["-q", "simulate-campaign", "uwb", "--out", str(camp)]) == 0
    data = camp / "data.csv"
    at = _plant_byte(data, data.stat().st_size // 2)
    line = _err(capsys, ["calibrate", "uwb", str(data), "--out", str(tmp_path / "n.toml")])
    assert f"{data}: byte offset {at}" in line
    line = _err(capsys, ["calibrate", "uwb", str(camp), "--out", str(tmp_path / "n.toml")])
    assert f"{data}: byte offset {at}" in line
    assert not (tmp_path / "n.toml").exists()


# ---- paths ---------------------------------------------------------------------------------


def _read_only_dir(tmp_path: Path) -> Path:
    """A folder this process cannot write to (root ignores modes: /sys is read-only)."""
    if os.geteuid() == 0:
        return Path("/sys")
    d = tmp_path / "ro"
    d.mkdir()
    d.chmod(0o555)
    return d


def test_out_under_a_regular_file(
    lab: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = tmp_path / "file"
    f.write_text("x", encoding="utf-8")
    line = _err(capsys, ["run", str(lab), "--out", str(f / "est")])
    assert "is a regular file" in line and str(f) in line
    line = _err(capsys, ["simulate", str(EXAMPLES / "corridor.toml"), "--out", str(f / "l")])
    assert "is a regular file" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_out_under_a_read_only_folder(
    lab: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ro = _read_only_dir(tmp_path)
    line = _err(capsys, ["run", str(lab), "--out", str(ro / "roboloc-est")])
    assert "not writable" in line or "permission denied" in line
    line = _err(capsys, ["simulate", str(EXAMPLES / "corridor.toml"), "--out", str(ro / "l")])
    assert "not writable" in line or "permission denied" in line


def test_evaluate_out_an_existing_folder(
    lab: Path, lab_est: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    d = tmp_path / "metrics"
    d.mkdir()
    line = _err(
        capsys,
        ["evaluate", str(lab_est), "--truth", str(lab), "--out", str(d), "--overwrite"],
    )
    assert "is a folder" in line and str(d) in line
    assert list(d.iterdir()) == []


def test_calibrate_figures_an_existing_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    camp = tmp_path / "camp"
    assert main(["-q", "simulate-campaign", "uwb", "--out", str(camp)]) == 0
    fig = tmp_path / "figs"
    fig.write_text("x", encoding="utf-8")
    out = tmp_path / "n.toml"
    argv = ["calibrate", "uwb", str(camp), "--out", str(out), "--figures", str(fig)]
    line = _err(capsys, [*argv, "--overwrite"])
    assert str(fig) in line
    assert not out.exists() and fig.read_text(encoding="utf-8") == "x"
    line = _err(capsys, ["calibrate", "uwb", str(camp), "--out", str(tmp_path), "--overwrite"])
    assert "is a folder" in line


def test_output_modes_are_ordinary(lab_est: Path, tmp_path: Path) -> None:
    from roboloc.io.atomic import atomic_write_text

    old = os.umask(0o077)  # a strict umask must not leak into roboloc's outputs
    try:
        p = atomic_write_text(tmp_path / "a.txt", "x\n")
    finally:
        os.umask(old)
    assert p.stat().st_mode & 0o777 == 0o644
    assert lab_est.stat().st_mode & 0o777 == 0o755
    for f in lab_est.rglob("*"):
        assert f.stat().st_mode & 0o777 == (0o755 if f.is_dir() else 0o644), f


# ---- memory --------------------------------------------------------------------------------


def test_grid_at_a_tenth_of_a_millimetre(
    lab: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "g.toml"
    cfg.write_text('filter = "grid"\n[grid]\nresolution = 0.0001\n', encoding="utf-8")
    line = _err(capsys, ["run", str(lab), "--config", str(cfg), "--out", str(tmp_path / "e")])
    assert "GiB" in line and "cells" in line


def test_grid_above_a_configured_limit(
    lab: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "g.toml"
    cfg.write_text(
        'filter = "grid"\nmax_memory = "2MB"\n[grid]\nresolution = 0.01\n', encoding="utf-8"
    )
    line = _err(capsys, ["run", str(lab), "--config", str(cfg), "--out", str(tmp_path / "e")])
    # the lab + 1 m margins: (8.692 + 2) x (5.866 + 2) m at 1 cm = 1070 x 787 cells
    assert f"{1070 * 787:.3g} cells" in line and "memory limit 1.91 MiB (max_memory)" in line


def test_particles_above_the_limit_from_the_environment(
    lab: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("ROBOLOC_MAX_MEMORY", "100MB")
    cfg = tmp_path / "pf.toml"
    cfg.write_text('filter = "pf"\n[particles]\nn_particles = 10000000\n', encoding="utf-8")
    line = _err(capsys, ["run", str(lab), "--config", str(cfg), "--out", str(tmp_path / "e")])
    assert "10000000 particles" in line and "ROBOLOC_MAX_MEMORY" in line


def test_bad_memory_limit(lab: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "m.toml"
    cfg.write_text('max_memory = "lots"\n', encoding="utf-8")
    line = _err(capsys, ["run", str(lab), "--config", str(cfg), "--out", str(tmp_path / "e")])
    assert "max_memory" in line and "'lots'" in line


def test_scenario_lasting_1e9_seconds(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    sc = tmp_path / "long.toml"
    text = LONG.read_text(encoding="utf-8").replace("duration = 25000.0", "duration = 1e9")
    sc.write_text(text, encoding="utf-8")
    line = _err(capsys, ["simulate", str(sc), "--out", str(tmp_path / "log")])
    assert "1e+09 s" in line and "TiB" in line and "memory limit" in line
    assert not (tmp_path / "log").exists()


def test_scenario_dropout_one(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    sc = tmp_path / "d.toml"
    text = LONG.read_text(encoding="utf-8").replace("dropout = 0.0", "dropout = 1.0")
    sc.write_text(text, encoding="utf-8")
    line = _err(capsys, ["simulate", str(sc), "--out", str(tmp_path / "log")])
    assert "sensors.uwb_range.dropout" in line and "empty" in line


# ---- implausible data through the CLI -------------------------------------------------------


def _plausibility(est: Path) -> dict:
    run = tomllib.loads((est / "run.toml").read_text(encoding="utf-8"))
    return run["resolved"]["plausibility"]


def test_negative_range_dropped_and_reported(
    lab: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import pandas as pd

    log = _copy_log(lab, tmp_path)
    r = pd.read_csv(log / "uwb_range.csv", dtype={"anchor_id": str})
    r.loc[[7, 8], "range_m"] = -0.4
    r.to_csv(log / "uwb_range.csv", index=False, float_format="%.17g")
    est = tmp_path / "est"
    assert main(["-q", "run", str(log), "--out", str(est)]) == 0
    p = _plausibility(est)
    assert p["dropped"]["negative_range"] == 2 and p["n_dropped"] == 2
    assert "row 9" in p["warnings"][0]
    cfg = tmp_path / "raise.toml"
    cfg.write_text('on_implausible = "raise"\n', encoding="utf-8")
    line = _err(capsys, ["run", str(log), "--config", str(cfg), "--out", str(tmp_path / "e2")])
    assert "negative range" in line and "row 9" in line


def test_millimetre_ranges_refused(
    lab: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import pandas as pd

    log = _copy_log(lab, tmp_path)
    r = pd.read_csv(log / "uwb_range.csv", dtype={"anchor_id": str})
    r["range_m"] *= 1000.0
    r.to_csv(log / "uwb_range.csv", index=False, float_format="%.17g")
    line = _err(capsys, ["run", str(log), "--sensors", "uwb_range", "--out", str(tmp_path / "e")])
    assert "every measurement" in line and "millimetres" in line


def test_millisecond_clock_refused(
    lab: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import pandas as pd

    log = _copy_log(lab, tmp_path)
    for name in ("uwb_range", "uwb_tdoa", "imu", "qr", "truth", "truth_clean", "reference"):
        f = log / f"{name}.csv"
        df = pd.read_csv(f, dtype=str)
        df["t"] = [repr(float(v) * 1000.0) for v in df["t"]]
        df.to_csv(f, index=False)
    line = _err(capsys, ["run", str(log), "--out", str(tmp_path / "e")])
    assert "every measurement" in line and "milliseconds" in line


# ---- the catalogue -------------------------------------------------------------------------


def test_every_catalogue_row_names_an_existing_test() -> None:
    import re

    root = Path(__file__).resolve().parent
    doc = (root.parent / "docs" / "bad_input.md").read_text(encoding="utf-8")
    refs = re.findall(r"`(test_[a-z0-9_]+\.py)::(test_[a-z0-9_]+)`", doc)
    assert len(refs) > 40
    missing = [
        f"{f}::{t}"
        for f, t in refs
        if not (root / f).is_file()
        or not re.search(rf"^\s*def {t}\(", (root / f).read_text(encoding="utf-8"), re.M)
    ]
    assert missing == []


_UNSAFE = (
    r"\bimport pickle\b",
    r"\bpickle\.load",
    r"(?<![\w.])eval\(",
    r"(?<![\w.])exec\(",
    r"yaml\.load\(",
    r"read_pickle\(",
    r"\bjoblib\b",
)


def test_nothing_reads_pickles_or_evaluates_configuration() -> None:
    """Every np.load passes allow_pickle=False; no pickle / eval / exec / yaml.load in src."""
    import re

    src = Path(__file__).resolve().parents[1] / "src" / "roboloc"
    bad = []
    for f in src.rglob("*.py"):
        text = f.read_text(encoding="utf-8")
        for m in re.finditer(r"np\.load\(([^)]*)\)", text):
            if "allow_pickle=False" not in m.group(1):
                bad.append(f"{f.name}: {m.group(0)}")
        for pat in _UNSAFE:
            if re.search(pat, text):
                bad.append(f"{f.name}: {pat}")
    assert bad == []


@pytest.mark.parametrize("bad", ["abc", [[1.0], [2.0, 3.0]], object(), {"x": 1}])
def test_array_checks_refuse_non_numbers_as_data_errors(bad: object) -> None:
    from roboloc.core.validate import as_covariance, as_finite, as_matrix, as_vector

    for check in (as_vector, as_matrix, as_covariance, as_finite):
        with pytest.raises(DataError, match=r"^z: expected numbers, got "):
            check(bad, "z")  # type: ignore[operator]


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads any file")
def test_unreadable_log_file(lab: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = _copy_log(lab, tmp_path)
    (log / "uwb_range.csv").chmod(0)
    line = _err(capsys, ["run", str(log), "--out", str(tmp_path / "est")])
    assert f"{log / 'uwb_range.csv'}: cannot read: permission denied" in line
