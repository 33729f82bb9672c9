"""``calibrate_from_cli``: files written, loadable by NoiseModel and the run pipeline, bad input
refused with the right error, and a calibrated UWB model is consistent on fresh data.

Independent answers: chi-square bounds of the NEES (:func:`roboloc.eval.consistency`), the
simulator's true anchor biases, the CSV values written by the test itself.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from roboloc.calibrate import NoiseModel, SensorNoise
from roboloc.calibrate.cli import (
    calibrate_from_cli,
    read_calibration_csv,
    simulate_campaign_to_dir,
    write_campaign,
)
from roboloc.calibrate.protocols import UwbTruth, simulate_uwb_log
from roboloc.errors import ConfigError, DataError
from roboloc.eval.consistency import nees
from roboloc.io.log import write_log
from roboloc.pipeline import RunConfig, build_run, localize
from roboloc.sim import load_scenario, simulate

BIASES = {"A1": 0.10, "A2": 0.18, "A3": 0.05, "A4": 0.14}
REPO = Path(__file__).resolve().parents[1]
UWB_TRUTH: dict[str, Any] = {"anchor_bias": BIASES, "sigma": 0.05}


@pytest.fixture(scope="module")
def uwb_calibrated(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("uwb")
    simulate_campaign_to_dir("uwb", d / "campaign", seed=11, truth=UWB_TRUTH)
    out = d / "out"
    out.mkdir()
    return calibrate_from_cli(
        "uwb", d / "campaign", out / "noise.toml", d / "figs", seed=1, n_boot=200
    )


def test_uwb_files_and_json(uwb_calibrated: Path) -> None:
    nm = NoiseModel.load(uwb_calibrated)
    assert set(nm.sensors) == {
        "uwb_range",
        "uwb_range.A1",
        "uwb_range.A2",
        "uwb_range.A3",
        "uwb_range.A4",
    }
    doc = json.loads((uwb_calibrated.parent / "calibration.json").read_text())
    assert doc["kind"] == "uwb" and doc["format"] == "roboloc.calibration/1"
    assert doc["statistics"]["residual_mean_zero"] is True
    assert doc["advice"]["technique"] in ("kf", "ekf", "ukf", "grid", "particle")
    for a, b in BIASES.items():
        lo, hi = doc["parameters"]["anchor_bias_ci"][a]
        assert lo - 0.002 <= b <= hi + 0.002
        # the noise file carries the bias: noise_for moves the parent family to it
        assert nm.noise_for(f"uwb_range.{a}").mean == pytest.approx(
            doc["parameters"]["anchor_bias"][a]
        )
    figs = sorted(Path(p).name for p in doc["figures"])
    assert "uwb_map_bias.png" in figs and "uwb_hist.png" in figs and "uwb_qq.png" in figs
    for p in doc["figures"]:
        assert Path(p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert doc["reference_sigma_source"] == "campaign.toml"


def _mean_nees(noise: Path, seeds: range, **over: object) -> tuple[float, int]:
    vals = []
    for s in seeds:
        log = simulate_uwb_log(UwbTruth(anchor_bias=BIASES, sigma=0.05), seed=s, duration=60.0)
        cfg = RunConfig.load(
            None,
            overrides={
                "filter": "ekf",
                "sensors": ["uwb_range"],
                "noise_file": str(noise),
                "seed": 0,
                "motion.accel_psd": 0.01,
                **over,
            },
        )
        est = localize(log, cfg)
        tc = log.tables["truth_clean"]
        pc = list(est.position_columns)
        idx = np.clip(np.searchsorted(tc["t"].to_numpy(), est.t), 0, len(tc) - 1)
        err = est.mean[:, pc] - tc[["x", "y"]].to_numpy()[idx]
        P = est.cov[:, pc][:, :, pc]
        # every 50th epoch (5 s at 10 Hz) after a 2 s start-up: nearly independent samples
        vals.append(nees(err[20::50], P[20::50]))
    v = np.concatenate(vals)
    return float(v.mean()), v.size


def test_calibrated_model_is_consistent_on_fresh_data(uwb_calibrated: Path, tmp_path: Path) -> None:
    """Calibrate on campaign seed 11, run on fresh logs (seeds 500..): NEES within bounds;
    the same model without the per-anchor biases (and without the online bias states that a
    kind-level entry alone leaves on) is far outside."""
    nm = NoiseModel.load(uwb_calibrated)
    par = nm.sensors["uwb_range"]
    assert par.noise is not None
    zero = NoiseModel(
        sensors={
            "uwb_range": SensorNoise(
                unit="m",
                sigma=par.sigma,
                bias=0.0,
                noise={"family": "gaussian", "sigma": par.noise["sigma"], "bias": 0.0},
            )
        }
    )
    z = zero.save(tmp_path / "noise_zero.toml")
    m_cal, n = _mean_nees(uwb_calibrated, range(500, 505))
    lo = stats.chi2.ppf(0.005, 2 * n) / n
    hi = stats.chi2.ppf(0.995, 2 * n) / n
    assert lo <= m_cal <= hi, (m_cal, lo, hi)
    m_zero, _ = _mean_nees(z, range(500, 505), **{"bias.uwb_range": False})
    assert m_zero > 3 * hi, m_zero


def test_process_and_imu_files_load_in_run_pipeline(tmp_path: Path) -> None:
    simulate_campaign_to_dir("process", tmp_path / "pc", seed=2, distances=(1.0, 2.0))
    simulate_campaign_to_dir("imu", tmp_path / "ic", seed=3, repetitions=10, static_duration=120)
    p = calibrate_from_cli(
        "process", tmp_path / "pc", tmp_path / "process.toml", tmp_path / "pf", seed=0, n_boot=100
    )
    nm = NoiseModel.load(p)
    doc = json.loads((tmp_path / "calibration.json").read_text())
    names = {Path(f).name for f in doc["figures"]}
    assert {"process_x_vs_speed.png", "process_x_hist.png", "process_y_qq.png"} <= names
    assert doc["relation"]["selected"]["x"] in doc["relation"]["candidates"]["x"]
    assert nm.sensors["process"].sigma == pytest.approx(doc["parameters"]["random_walk_sigma_rate"])
    # the run pipeline reads process.sigma as the random walk's sigma_rate
    log = simulate_uwb_log(seed=9, duration=8.0)
    over = {"filter": "grid", "sensors": ["uwb_range"], "noise_file": str(p), "seed": 0}
    cfg = RunConfig.load(None, overrides={**over, "grid.resolution": 0.25})
    est = localize(log, cfg)
    assert "process" in est.resolved["noise_keys_applied"]
    model, *_ = build_run(log, cfg)
    assert model.motion.sigma_rate == pytest.approx(nm.sensors["process"].sigma)

    pi = calibrate_from_cli(
        "imu", tmp_path / "ic", tmp_path / "imu.toml", tmp_path / "if", seed=0, n_boot=100
    )
    nmi = NoiseModel.load(pi)
    acc = nmi.sensors["imu.accel"]
    assert acc.unit == "m/s^2" and isinstance(acc.bias, tuple) and len(acc.bias) == 2
    doc = json.loads((tmp_path / "calibration.json").read_text())
    assert doc["kind"] == "imu" and "gz" in doc["allan"]
    names = {Path(f).name for f in doc["figures"]}
    assert {"imu_allan_gz.png", "imu_gyro_hist.png", "imu_accel_along_qq.png"} <= names
    assert acc.sigma == pytest.approx(doc["parameters"]["accel_sigma"])
    # the run pipeline applies imu.accel / imu.gyro to a log with an IMU
    sc = load_scenario(REPO / "examples" / "paper_lab.toml")
    ilog = simulate(dataclasses.replace(sc, duration=4.0), 1)
    over = {"filter": "ekf", "sensors": ["imu", "uwb_range"], "noise_file": str(pi), "seed": 0}
    est = localize(ilog, RunConfig.load(None, overrides=over))
    assert {"imu.accel", "imu.gyro"} <= set(est.resolved["noise_keys_applied"])


def _write(path: Path, df: pd.DataFrame) -> Path:
    df.to_csv(path, index=False)
    return path


def _uwb_csv(n: int = 40, seed: int = 0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    ref = rng.uniform(1.0, 6.0, n)
    return pd.DataFrame(
        {
            "point_id": np.arange(n) % 4,
            "anchor_id": np.where(np.arange(n) % 2 == 0, "A1", "A2"),
            "reference": ref,
            "measured": ref + 0.1 + 0.05 * rng.standard_normal(n),
        }
    )


def test_csv_input_and_warnings(tmp_path: Path) -> None:
    df = _uwb_csv(40)
    p = calibrate_from_cli(
        "uwb", _write(tmp_path / "u.csv", df), tmp_path / "noise.toml", n_boot=100
    )
    doc = json.loads((tmp_path / "calibration.json").read_text())
    # 20 samples per anchor pass, but the mixture fit and the verdicts need more: warned
    assert doc["n_rows"] == 40
    assert "default" in doc["reference_sigma_source"]
    nm = NoiseModel.load(p)
    e = df["measured"] - df["reference"]
    assert nm.sensors["uwb_range.A1"].bias == pytest.approx(
        float(e[df["anchor_id"] == "A1"].mean())
    )
    small = _uwb_csv(24)
    calibrate_from_cli(
        "uwb", _write(tmp_path / "s.csv", small), tmp_path / "noise.toml", n_boot=100
    )
    doc = json.loads((tmp_path / "calibration.json").read_text())
    assert any("n=12" in w for w in doc["warnings"]), doc["warnings"]


@pytest.mark.parametrize(
    ("mutate", "exc", "pattern"),
    [
        (lambda d: d.iloc[:5], DataError, "at least 8"),
        (lambda d: d.assign(measured=d["reference"] + 0.1), DataError, "constant"),
        (lambda d: d.drop(columns=["measured"]), DataError, r"missing column.*measured"),
        (lambda d: d.drop(columns=["anchor_id"]), DataError, r"missing column.*anchor_id"),
        (
            lambda d: d.astype({"measured": object}).assign(
                measured=lambda x: x["measured"].where(x.index != 3, "abc")
            ),
            DataError,
            r"'measured' must be numeric; line 5 has 'abc'",
        ),
        (
            # a file whose bulk is NaN (a few NaN rows are excluded: test_calib_robust.py)
            lambda d: d.assign(reference=d["reference"].where(d.index < 6, np.nan)),
            DataError,
            r"'reference' has a NaN / empty value at line 8",
        ),
        (lambda d: d.rename(columns={"reference": "reference_mm"}), DataError, "reference_mm"),
        (lambda d: d.assign(measured=d["measured"] * 1000.0), DataError, "mixed units"),
    ],
)
def test_bad_uwb_csv(tmp_path: Path, mutate, exc, pattern) -> None:  # type: ignore[no-untyped-def]
    p = _write(tmp_path / "bad.csv", mutate(_uwb_csv(40)))
    with pytest.raises(exc, match=pattern):
        calibrate_from_cli("uwb", p, tmp_path / "noise.toml", n_boot=100)
    assert not (tmp_path / "noise.toml").exists()
    assert not (tmp_path / "calibration.json").exists()


def test_bad_process_and_imu_input(tmp_path: Path) -> None:
    rows = [
        {"speed": v, "axis": ax, "repetition": r, "reference": 1.0 if ax == "x" else 0.0,
         "measured": (1.0 if ax == "x" else 0.0) + 0.01 * np.sin(7 * r + v)}
        for v in (0.5, 0.7) for ax in ("x", "y") for r in range(5)
    ]  # fmt: skip
    p = _write(tmp_path / "p.csv", pd.DataFrame(rows * 1))
    with pytest.raises(DataError, match="needs at least 8"):
        calibrate_from_cli("process", p, tmp_path / "n.toml", n_boot=100)
    df = pd.DataFrame(rows * 2).assign(speed=lambda d: d["speed"] * 3.6 * 10)
    with pytest.raises(DataError, match=r"speed .* above 5 m/s"):
        read_calibration_csv(_write(tmp_path / "q.csv", df), "process")
    simulate_campaign_to_dir("imu", tmp_path / "ic", seed=1, repetitions=2, static_duration=0)
    imu = pd.read_csv(tmp_path / "ic" / "data.csv")
    g = imu["sensor"] == "gyro"
    imu.loc[g, ["reference", "measured"]] = np.degrees(imu.loc[g, ["reference", "measured"]]) + 400
    with pytest.raises(DataError, match="expects radians"):
        read_calibration_csv(_write(tmp_path / "i.csv", imu), "imu")
    with pytest.raises(DataError, match=r"missing column.*duration"):
        read_calibration_csv(_write(tmp_path / "j.csv", imu.drop(columns=["duration"])), "imu")


def test_campaign_folder_errors(tmp_path: Path) -> None:
    simulate_campaign_to_dir("process", tmp_path / "pc", seed=1)
    with pytest.raises(ConfigError, match="a 'process' campaign, not 'uwb'"):
        calibrate_from_cli("uwb", tmp_path / "pc", tmp_path / "n.toml")
    with pytest.raises(ConfigError, match="kind"):
        calibrate_from_cli("lidar", tmp_path / "pc", tmp_path / "n.toml")
    with pytest.raises(ConfigError, match="already exists"):
        simulate_campaign_to_dir("process", tmp_path / "pc", seed=1)
    with pytest.raises(DataError, match="not found"):
        calibrate_from_cli("uwb", tmp_path / "nothing.csv", tmp_path / "n.toml")
    with pytest.raises(ConfigError, match="does not exist"):
        calibrate_from_cli("process", tmp_path / "pc", tmp_path / "no" / "n.toml")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match=r"campaign\.toml"):
        calibrate_from_cli("process", tmp_path / "empty", tmp_path / "n.toml")
    # a campaign round trip keeps the table exactly
    df = _uwb_csv(40)
    write_campaign(tmp_path / "uc", "uwb", df, meta={"seed": 0})
    back = pd.read_csv(tmp_path / "uc" / "data.csv")
    np.testing.assert_array_equal(back["measured"].to_numpy(), df["measured"].to_numpy())
    assert math.isfinite(float(back["reference"].sum()))


def test_fresh_log_writes(tmp_path: Path) -> None:
    log = simulate_uwb_log(seed=3, duration=5.0)
    write_log(log, tmp_path / "log")
    rng = log.tables["uwb_range"]
    assert set(rng["anchor_id"]) == {"A1", "A2", "A3", "A4"}
    assert log.meta["anchor_bias"]["A2"] == pytest.approx(0.18)
