"""``roboloc convert dataset NAME``: the recorded datasets as log folders, on the real files.

Oracles: the folder read back equals the loader's in-memory log bit for bit (the loaders are
checked against the raw files in test_datasets.py); the TU Chemnitz range count is parsed from
the raw file here; ``roboloc run`` on the converted folder gives the estimate that the library
gives on the loader's log. Skipped with a message where ../shared/datasets is absent.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from roboloc.cli.main import main
from roboloc.errors import ConfigError, DataError
from roboloc.io import read_log
from roboloc.io.datasets import DATASETS, load_dataset
from roboloc.io.datasets.convert import NOT_CONVERTIBLE, convert_dataset, dataset_options

pytestmark = pytest.mark.dataset

TIME_SERIES = ("tuc_labyrinth", "util_flight_const3", "lias_planar")


def _need(datasets_dir: Path, name: str) -> Path:
    folder = datasets_dir / DATASETS[name].folder
    if not folder.is_dir():
        pytest.skip(f"dataset folder {DATASETS[name].folder} not found in {datasets_dir}")
    return datasets_dir


def test_every_dataset_is_convertible_or_has_a_reason() -> None:
    for name, info in DATASETS.items():
        assert (info.returns == "Log") == (name in TIME_SERIES)
        assert (name in NOT_CONVERTIBLE) != (name in TIME_SERIES), name
    assert dataset_options("lias_planar") == {"session": "dynamic_fast", "tag": 0}
    assert dataset_options("util_flight_const3") == {"truth_point": "antenna"}


@pytest.mark.parametrize("name", TIME_SERIES)
def test_converted_folder_equals_the_loader(name: str, datasets_dir: Path, tmp_path: Path) -> None:
    root = _need(datasets_dir, name)
    steps: list[tuple[int, int]] = []
    out = convert_dataset(
        name, tmp_path / "log", root=root, on_progress=lambda a, b: steps.append((a, b))
    )
    assert steps == [(0, 2), (1, 2), (2, 2)]
    got, ref = read_log(out), load_dataset(name, root)
    assert set(got.all_tables()) == set(ref.all_tables())
    for table, df in ref.all_tables().items():
        g = got[table]
        assert list(g.columns) == list(df.columns), table
        for c in df.columns:
            if df[c].dtype == object or str(df[c].dtype) in ("str", "string"):
                assert g[c].astype(str).tolist() == df[c].astype(str).tolist(), (table, c)
            else:
                np.testing.assert_array_equal(
                    g[c].to_numpy(), df[c].to_numpy(), err_msg=f"{table}.{c}"
                )
    assert got.meta["dims"] == ref.meta["dims"]
    assert got.meta["dataset"] == name
    for p in out.iterdir():
        assert p.stat().st_mode & 0o777 == 0o644


def test_tuc_range_count_from_the_raw_file(datasets_dir: Path, tmp_path: Path) -> None:
    root = _need(datasets_dir, "tuc_labyrinth")
    raw = (root / DATASETS["tuc_labyrinth"].folder / "Data_Indoor_UWB.txt").read_text()
    ranges = [ln.split() for ln in raw.splitlines() if ln.startswith("range2")]
    out = convert_dataset("tuc_labyrinth", tmp_path / "tuc", root=root)
    r = read_log(out)["uwb_range"]
    assert len(r) == len(ranges) == 7273
    np.testing.assert_array_equal(r["range_m"].to_numpy(), [float(x[2]) for x in ranges])
    assert r["anchor_id"].tolist() == [x[6] for x in ranges]


def test_cli_convert_dataset_then_run_equals_library(
    datasets_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The README's 'your own data' step: convert, then roboloc run on the folder."""
    from roboloc.io.estimate import read_estimate
    from roboloc.pipeline import RunConfig, localize

    root = _need(datasets_dir, "tuc_labyrinth")
    log_dir, est_dir = tmp_path / "tuc", tmp_path / "est"
    argv = ["convert", "dataset", "tuc_labyrinth", "--path", str(root), "--out", str(log_dir)]
    assert main(argv) == 0
    assert f"wrote log {log_dir}" in capsys.readouterr().out
    assert main(argv) == 1
    assert "--overwrite" in capsys.readouterr().err
    assert main(["--quiet", "run", str(log_dir), "--filter", "ekf", "--out", str(est_dir)]) == 0
    est = read_estimate(est_dir)
    lib = localize(load_dataset("tuc_labyrinth", root), RunConfig.load(overrides={"filter": "ekf"}))
    np.testing.assert_allclose(est.mean, lib.mean, rtol=0, atol=1e-9)
    assert np.all(np.isfinite(est.mean))
    # the README's no-flag figure of the labyrinth: 0.083 m (the gate 0.99 rows: 0.078 m)
    import json

    m_file = tmp_path / "m.json"
    ev = ["--quiet", "evaluate", str(est_dir), "--truth", str(log_dir), "--out", str(m_file)]
    assert main(ev) == 0
    assert json.loads(m_file.read_text())["metrics"]["rmse_m"] == pytest.approx(0.0830, abs=0.0015)


@pytest.mark.parametrize("name", sorted(NOT_CONVERTIBLE))
def test_not_convertible_datasets_say_why(
    name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(
        DataError, match=rf"dataset '{name}': not convertible to a trajectory log: "
    ):
        convert_dataset(name, tmp_path / "x")
    assert main(["convert", "dataset", name, "--out", str(tmp_path / "x")]) == 1
    err = capsys.readouterr().err
    assert "not convertible" in err and err.count("\n") == 1
    assert not (tmp_path / "x").exists()


def test_loader_options(
    datasets_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = _need(datasets_dir, "lias_planar")
    with pytest.raises(ConfigError, match=r"--option sesion: dataset 'lias_planar' takes options"):
        convert_dataset("lias_planar", tmp_path / "x", root=root, options={"sesion": "a"})
    out = tmp_path / "static"
    argv = ["convert", "dataset", "lias_planar", "--path", str(root), "--out", str(out)]
    assert main([*argv, "--option", "session=static_8_14_pos1_deg_0", "--option", "tag=2"]) == 0
    log = read_log(out)
    assert log.meta["session"] == "static_8_14_pos1_deg_0" and log.meta["tag"] == 2
    assert main(["convert", "dataset", "nope", "--out", str(tmp_path / "y")]) == 1
    assert "unknown; known names" in capsys.readouterr().err


def test_util_flight_with_no_flags_takes_its_barometer_on_its_own_datum(
    datasets_dir: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    caplog: pytest.LogCaptureFixture,
) -> None:
    """``roboloc convert dataset util_flight_const3`` then ``roboloc run LOG --out EST``: the
    Crazyflie's barometer logs height above sea level (~190 m; the anchors stand at 0-3 m).
    The offset state starts from the data, so every reading is used (all 3,424 were gated
    before) and the run says so; the IMU is left out with the reason and the fix (the start
    heading is unknown). Whole-flight RMSE 0.205 m (0.289 m before), NEES in bounds 0.64
    (0.57), no divergence (819 before)."""
    import json
    import tomllib

    root = _need(datasets_dir, "util_flight_const3")
    log_dir, est = tmp_path / "uf", tmp_path / "est"
    conv = ["convert", "dataset", "util_flight_const3", "--path", str(root), "--out", str(log_dir)]
    assert main(conv) == 0
    capsys.readouterr()
    with caplog.at_level("WARNING"):
        assert main(["run", str(log_dir), "--out", str(est)]) == 0
    err = caplog.text  # the CLI prints these warnings on stderr
    assert "baro: offset prior 190." in err and "above sea level" in err
    assert "imu: not used" in err and "prior.heading" in err
    run = tomllib.loads((est / "run.toml").read_text())
    res = run["resolved"]
    assert res["motion"] == "constant_velocity" and res["sensors_unused"] == ["imu"]
    assert res["motion_details"]["baro_offset_from"].startswith("data: median of the first")
    assert run["n_gated"]["baro"] == 0 and run["n_updates"]["baro"] == 3424
    assert not any("divergence" in e for e in run.get("event_lines", []))
    metrics = tmp_path / "m.json"
    ev = ["--quiet", "evaluate", str(est), "--truth", str(log_dir), "--out", str(metrics)]
    assert main(ev) == 0
    m = json.loads(metrics.read_text())["metrics"]
    assert m["rmse_m"] == pytest.approx(0.2048, abs=0.002)
    assert m["nees_in_bounds_frac"] == pytest.approx(0.640, abs=0.02)
