"""Scenario parsing (strict, with key paths) and the simulator: determinism, stream independence,
noise distributions (KS tests against the configured families), NLOS placement against an
independent segment-box test, dropout rates (binomial), atomic output."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
from scipy import stats

import roboloc.io.log as logmod
from conftest import REPO
from roboloc.errors import ConfigError, ObservabilityError
from roboloc.io import read_log, toml_dumps
from roboloc.sim import (
    DEFAULT_REFERENCE_SIGMA,
    GRAVITY,
    load_scenario,
    parse_scenario,
    simulate,
    simulate_to_dir,
)

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
P_MIN = 1e-3  # KS / binomial p-value floor (fixed seeds: deterministic outcomes)


def base() -> dict[str, Any]:
    """A paper-lab scenario with every sensor kind (rssi needs beacons)."""
    return {
        "name": "unit",
        "dims": 2,
        "tag_height": 0.3,
        "world": {
            "preset": "paper_lab",
            "beacons": [{"id": "B1", "position": [1.0, 1.0, 2.5]}],
        },
        "trajectory": {"kind": "polar_pattern", "speed": 1.0, "rate_hz": 100.0, "n_laps": 2},
        "reference": {"sigma": DEFAULT_REFERENCE_SIGMA},
        "sensors": {
            "imu": {
                "rate_hz": 100.0,
                "accel_sigma": 0.05,
                "gyro_sigma": 0.004,
                "accel_bias": [0.03, -0.02, 0.01],
                "gyro_bias": [0.0, 0.0, 0.002],
            },
            "uwb_range": {
                "rate_hz": 10.0,
                "noise": {"family": "gaussian", "sigma": 0.1, "bias": 0.05},
            },
            "uwb_tdoa": {
                "rate_hz": 10.0,
                "reference_anchor": "A2",
                "noise": {"family": "gaussian", "sigma": 0.08, "bias": -0.02},
            },
            "odometry": {"rate_hz": 20.0},
            "wheels": {"rate_hz": 20.0, "track_width": 0.5},
            "qr": {"radius": 0.05, "sigma": 0.003},
            "rssi": {"rate_hz": 10.0, "noise": {"family": "gaussian", "sigma": 3.0, "bias": 1.0}},
            "baro": {
                "rate_hz": 10.0,
                "noise": {"family": "student_t", "scale": 0.1, "nu": 4.0, "bias": 0.2},
            },
        },
    }


def write_toml(tmp_path: Path, data: dict[str, Any], name: str = "sc.toml") -> Path:
    p = tmp_path / name
    p.write_text(toml_dumps(data))
    return p


def clean_at(log, t: np.ndarray) -> np.ndarray:  # type: ignore[no-untyped-def]
    """Noise-free tag positions (K, 3) at times t (exact grid times)."""
    tc = log["truth_clean"]
    idx = np.searchsorted(tc["t"].to_numpy(), t)
    np.testing.assert_array_equal(tc["t"].to_numpy()[idx], t)
    return tc[["x", "y", "z"]].to_numpy()[idx]


def anchor_pos(log, ids) -> np.ndarray:  # type: ignore[no-untyped-def]
    a = log.anchors.set_index("anchor_id")
    return a.loc[list(ids), ["x", "y", "z"]].to_numpy(dtype=float)


@pytest.fixture(scope="module")
def full_log():  # type: ignore[no-untyped-def]
    return simulate(parse_scenario(base()), seed=5)


# ------------------------------------------------------------------------------- examples


@pytest.mark.parametrize("name", ["paper_lab", "corridor", "two_floor"])
def test_examples_load_simulate_and_read_back(tmp_path: Path, name: str) -> None:
    sc = load_scenario(EXAMPLES / f"{name}.toml")
    out = simulate_to_dir(EXAMPLES / f"{name}.toml", tmp_path / name, seed=1)
    log = read_log(out)
    assert log.meta["scenario"] == sc.name and log.meta["seed"] == 1
    assert set(sc.sensors) <= set(log.tables)
    for kind in sc.sensors:
        assert len(log[kind]) > 0, kind
    assert log.truth.shape[0] == log["truth_clean"].shape[0]
    if name == "paper_lab":
        assert sc.trajectory.kind == "polar_pattern" and sc.trajectory.speed == 1.0
        assert {"imu", "uwb_range", "uwb_tdoa", "qr"} <= set(sc.sensors)
    if name == "two_floor":
        assert sc.dims == 3 and "baro" in sc.sensors
        z = log.truth["z"].to_numpy()
        assert z.min() < 1.0 and z.max() > 3.5  # both floors visited


def test_same_seed_same_bytes_other_seed_differs(tmp_path: Path) -> None:
    src = EXAMPLES / "paper_lab.toml"
    a = simulate_to_dir(src, tmp_path / "a", seed=3)
    b = simulate_to_dir(src, tmp_path / "b", seed=3)
    c = simulate_to_dir(src, tmp_path / "c", seed=4)
    names = sorted(p.name for p in a.iterdir())
    assert names == sorted(p.name for p in b.iterdir())
    for n in names:
        assert (a / n).read_bytes() == (b / n).read_bytes(), n
    for n in ("uwb_range.csv", "imu.csv", "truth.csv"):
        assert (a / n).read_bytes() != (c / n).read_bytes(), n
    # the noise-free truth does not depend on the seed (deterministic trajectory)
    assert (a / "truth_clean.csv").read_bytes() == (c / "truth_clean.csv").read_bytes()


def test_adding_a_sensor_leaves_other_streams_unchanged() -> None:
    full = simulate(parse_scenario(base()), seed=9)
    d = base()
    for k in ("uwb_tdoa", "imu", "rssi"):
        del d["sensors"][k]
    fewer = simulate(parse_scenario(d), seed=9)
    for k in ("uwb_range", "baro", "qr", "odometry", "truth_clean"):
        pd.testing.assert_frame_equal(full[k], fewer[k])
    pd.testing.assert_frame_equal(full.truth, fewer.truth)


# ----------------------------------------------------------------------- noise vs. config


def test_uwb_range_residuals_match_configured_gaussian(full_log) -> None:  # type: ignore[no-untyped-def]
    df = full_log["uwb_range"]
    p = clean_at(full_log, df["t"].to_numpy())
    a = anchor_pos(full_log, df["anchor_id"])
    r = df["range_m"].to_numpy() - np.linalg.norm(p - a, axis=1)
    assert stats.kstest(r, stats.norm(0.05, 0.1).cdf).pvalue > P_MIN
    half = 4 * 0.1 / np.sqrt(r.size)
    assert abs(r.mean() - 0.05) < half  # bias recovered
    lo, hi = stats.chi2.ppf([1e-4, 1 - 1e-4], r.size - 1) / (r.size - 1)
    assert lo < r.var(ddof=1) / 0.1**2 < hi


def test_uwb_tdoa_residuals_and_sign_convention(full_log) -> None:  # type: ignore[no-untyped-def]
    df = full_log["uwb_tdoa"]
    assert set(df["anchor_a"]) == {"A2"} and set(df["anchor_b"]) == {"A1", "A3", "A4"}
    p = clean_at(full_log, df["t"].to_numpy())
    pa = anchor_pos(full_log, df["anchor_a"])
    pb = anchor_pos(full_log, df["anchor_b"])
    r = df["tdoa_m"].to_numpy() - (np.linalg.norm(p - pb, axis=1) - np.linalg.norm(p - pa, axis=1))
    assert stats.kstest(r, stats.norm(-0.02, 0.08).cdf).pvalue > P_MIN
    assert abs(r.mean() + 0.02) < 4 * 0.08 / np.sqrt(r.size)


def test_baro_student_t_and_rssi(full_log) -> None:  # type: ignore[no-untyped-def]
    b = full_log["baro"]
    r = b["height_m"].to_numpy() - clean_at(full_log, b["t"].to_numpy())[:, 2]
    assert stats.kstest(r, stats.t(4.0, loc=0.2, scale=0.1).cdf).pvalue > P_MIN
    # and not Gaussian with the same variance (the test has power)
    s = 0.1 * np.sqrt(4.0 / 2.0)
    assert stats.kstest(r, stats.norm(0.2, s).cdf).pvalue < 0.5
    q = full_log["rssi"]
    d = np.linalg.norm(clean_at(full_log, q["t"].to_numpy()) - [1.0, 1.0, 2.5], axis=1)
    g = -59.0 - 10 * 2.0 * np.log10(np.maximum(d, 0.1) / 1.0)
    r = q["rssi_dbm"].to_numpy() - g
    assert stats.kstest(r, stats.norm(1.0, 3.0).cdf).pvalue > P_MIN


def test_imu_noise_at_rest_and_odometry(full_log) -> None:  # type: ignore[no-untyped-def]
    imu = full_log["imu"]
    tc = full_log["truth_clean"]
    pos = tc[["x", "y", "z"]].to_numpy()
    yaw = np.unwrap(tc["yaw"].to_numpy())
    # samples whose neighbours have the same position and yaw: at rest, f = (0, 0, g), w = 0
    still = np.zeros(len(tc), dtype=bool)
    still[1:-1] = (
        np.all(pos[2:] == pos[:-2], axis=1)
        & np.all(pos[1:-1] == pos[:-2], axis=1)
        & (yaw[2:] == yaw[:-2])
        & (yaw[1:-1] == yaw[:-2])
    )
    assert still.sum() > 500
    m = imu[still]
    for col, true, bias, sig in (
        ("ax", 0.0, 0.03, 0.05),
        ("ay", 0.0, -0.02, 0.05),
        ("az", GRAVITY, 0.01, 0.05),
        ("gz", 0.0, 0.002, 0.004),
        ("gx", 0.0, 0.0, 0.004),
    ):
        r = m[col].to_numpy() - true
        assert stats.kstest(r, stats.norm(bias, sig).cdf).pvalue > P_MIN, col
        assert abs(r.mean() - bias) < 4 * sig / np.sqrt(r.size), col
    # odometry: speed from finite differences of the clean truth (exact at rest)
    od = full_log["odometry"]
    i = np.searchsorted(tc["t"].to_numpy(), od["t"].to_numpy())
    rest = still[i]
    r = od["v"].to_numpy()[rest]
    assert stats.kstest(r, stats.norm(0.0, 0.02).cdf).pvalue > P_MIN
    wh = full_log["wheels"]
    j = np.searchsorted(tc["t"].to_numpy(), wh["t"].to_numpy())
    r = wh["v_left"].to_numpy()[still[j]]
    assert stats.kstest(r, stats.norm(0.0, 0.01).cdf).pvalue > P_MIN


def test_qr_fixes_at_markers(full_log) -> None:  # type: ignore[no-untyped-def]
    qr = full_log["qr"]
    # 2 laps x 8 rays: each outer marker is visited twice, the centre at the start and after
    # every ray (the robot stays within the radius while turning: one reading per visit)
    counts = qr["marker_id"].value_counts()
    assert all(counts[f"QR{k}"] == 2 for k in range(1, 9))
    assert counts["QR0"] == 1 + 2 * 8
    p = clean_at(full_log, qr["t"].to_numpy())
    r = (qr[["x", "y"]].to_numpy() - p[:, :2]).ravel()
    assert stats.kstest(r, stats.norm(0.0, 0.003).cdf).pvalue > P_MIN


def test_reference_system_error(full_log) -> None:  # type: ignore[no-untyped-def]
    e = (
        full_log.truth[["x", "y", "z"]].to_numpy()
        - full_log["truth_clean"][["x", "y", "z"]].to_numpy()
    ).ravel()
    assert stats.kstest(e, stats.norm(0.0, 0.0015 / 3).cdf).pvalue > P_MIN
    inside = np.mean(np.abs(e) <= 0.0015)  # +-1.5 mm read as 3 sigma: 99.73 %
    assert 0.995 < inside < 0.9995
    np.testing.assert_array_equal(full_log.truth["yaw"], full_log["truth_clean"]["yaw"])
    ref = full_log["reference"]
    assert len(ref) == 1 + 2 * 2 * 8  # one reading per decision point


def _independent_blocked(p: np.ndarray, q: np.ndarray, lo, hi, n: int = 2001) -> np.ndarray:  # type: ignore[no-untyped-def]
    """Segment vs box by dense sampling (an oracle independent of World.line_of_sight)."""
    s = np.linspace(0.0, 1.0, n)
    out = np.empty(p.shape[0], dtype=bool)
    for i in range(p.shape[0]):
        pts = p[i] + s[:, None] * (q[i] - p[i])
        out[i] = np.any(np.all((pts >= lo) & (pts <= hi), axis=1))
    return out


def test_nlos_bias_exactly_where_blocked() -> None:
    d = base()
    lo, hi = [4.8, 1.5, 0.0], [5.2, 4.5, 2.5]  # a wall-like cabinet east of the centre
    d["world"]["obstacles"] = [{"kind": "box", "min": lo, "max": hi, "nlos_bias": 0.2}]
    d["trajectory"] = {"kind": "smooth_random", "speed": 1.0, "rate_hz": 50.0, "duration": 120.0}
    d["sensors"] = {
        "uwb_range": {
            "rate_hz": 10.0,
            "noise": {"family": "gaussian", "sigma": 1e-6},
            "nlos": {"family": "nlos", "bias_mean": 0.3, "bias_sigma": 0.15},
        }
    }
    log = simulate(parse_scenario(d), seed=2)
    df = log["uwb_range"]
    p = clean_at(log, df["t"].to_numpy())
    a = anchor_pos(log, df["anchor_id"])
    r = df["range_m"].to_numpy() - np.linalg.norm(p - a, axis=1)
    blocked = _independent_blocked(p, a, np.array(lo), np.array(hi))
    assert 100 < blocked.sum() < len(df) - 100
    assert np.all(np.abs(r[~blocked]) < 1e-5)  # line of sight: only the 1 um noise
    assert np.all(r[blocked] > 0.2)  # positive shift: obstacle bias + positive NLOS draw
    extra = r[blocked] - 0.2  # ~ Gamma with mean 0.3, sigma 0.15
    k, theta = (0.3 / 0.15) ** 2, 0.15**2 / 0.3
    assert stats.kstest(extra, stats.gamma(k, scale=theta).cdf).pvalue > P_MIN


def test_dropout_rate_within_binomial_ci() -> None:
    d = base()
    d["sensors"] = {
        "uwb_range": {"rate_hz": 10.0, "dropout": 0.2},
        "baro": {"rate_hz": 20.0, "dropout": 0.05},
    }
    log = simulate(parse_scenario(d), seed=8)
    n_t = len(log["truth_clean"])
    n_epochs = len(range(0, n_t, 10))
    scheduled = 4 * n_epochs
    kept = len(log["uwb_range"])
    assert stats.binomtest(scheduled - kept, scheduled, 0.2).pvalue > P_MIN
    sched_b = len(range(0, n_t, 5))
    assert stats.binomtest(sched_b - len(log["baro"]), sched_b, 0.05).pvalue > P_MIN
    # and a different rate is rejected (power)
    assert stats.binomtest(scheduled - kept, scheduled, 0.25).pvalue < P_MIN


# ------------------------------------------------------------------------- strict parsing


def _bad(d: dict[str, Any], path: list[Any], value: Any) -> dict[str, Any]:
    out = copy.deepcopy(d)
    node = out
    for k in path[:-1]:
        node = node[k]
    if value is _DELETE:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return out


_DELETE = object()

STRICT = [
    (["trajectory", "sped"], 1.0, "trajectory.sped: unknown key"),
    (["sensors", "uwb_range", "sigmaa"], 0.1, "sensors.uwb_range.sigmaa: unknown key"),
    (["sensors", "lidar"], {"rate_hz": 10.0}, "sensors.lidar: unknown sensor"),
    (["colour"], "red", "colour: unknown key"),
    (["trajectory", "speed"], "fast", "trajectory.speed: expected a number > 0, got string 'fast'"),
    (["trajectory", "speed"], -1.0, "trajectory.speed: expected a number > 0, got -1.0"),
    (["trajectory", "kind"], "spiral", "trajectory.kind: expected one of"),
    (["trajectory", "speed"], _DELETE, "trajectory.speed: missing required key"),
    (["dims"], 4, "dims: expected one of 2, 3, got 4"),
    (["dims"], True, "dims: expected one of 2, 3, got boolean True"),
    (
        ["sensors", "uwb_range", "noise", "sigma"],
        -0.1,
        "sensors.uwb_range.noise.sigma: expected a number > 0, got -0.1",
    ),
    (["sensors", "uwb_range", "noise", "family"], "laplace", "sensors.uwb_range.noise.family"),
    (["sensors", "uwb_range", "noise", "nu"], 3.0, "sensors.uwb_range.noise.nu: unknown key"),
    (
        ["sensors", "imu", "accel_sigma"],
        -0.05,
        "sensors.imu.accel_sigma: expected a number >= 0, got -0.05",
    ),
    (["sensors", "imu", "accel_bias"], [1.0, 2.0], "sensors.imu.accel_bias: expected an array"),
    (["sensors", "baro", "dropout"], 1.5, "sensors.baro.dropout: expected a number >= 0 and <= 1"),
    (["sensors", "baro", "rate_hz"], 30.0, "sensors.baro.rate_hz: expected a rate that divides"),
    (["sensors", "uwb_range", "anchors"], ["A1", "A7", "A3"], "unknown anchor id 'A7'"),
    (["reference", "sigma"], -0.001, "reference.sigma: expected a number >= 0"),
    (
        ["world", "obstacles"],
        [{"kind": "box", "min": [0, 0, 0], "max": [1, 1, 1], "nlos_bias": -0.2}],
        "world.obstacles[0].nlos_bias: expected a number >= 0",
    ),
    (["world", "obstacles"], [{"kind": "cylinder"}], "world.obstacles[0].kind: expected one of"),
    (["world", "rooms"], [{"min": [0, 0], "max": [1]}], "world.rooms[0].max: expected an array"),
]


@pytest.mark.parametrize(("path", "value", "message"), STRICT)
def test_strict_parsing_names_file_and_key(
    tmp_path: Path, path: list[Any], value: Any, message: str
) -> None:
    f = write_toml(tmp_path, _bad(base(), path, value))
    with pytest.raises(ConfigError) as info:
        load_scenario(f)
    msg = str(info.value)
    assert message in msg, msg
    assert str(f) in msg


def _anchors(*pos: list[float]) -> list[dict[str, Any]]:
    return [{"id": f"X{i}", "position": p} for i, p in enumerate(pos)]


def _explicit(
    anchors: list[dict[str, Any]], dims: int = 2, kind: str = "uwb_range"
) -> dict[str, Any]:
    return {
        "dims": dims,
        "world": {"rooms": [{"min": [0, 0], "max": [10, 10]}], "anchors": anchors},
        "trajectory": {"kind": "waypoints", "speed": 1.0, "points": [[1, 1], [5, 5]]},
        "sensors": {kind: {"rate_hz": 10.0}},
    }


OBSERVABILITY = [
    (_explicit(_anchors([0, 0, 2], [5, 5, 2], [10, 10, 2])), "one line"),
    (_explicit(_anchors([0, 0, 2], [10, 0, 2])), "needs >= 3 anchors"),
    (_explicit(_anchors([0, 0, 2], [10, 0, 2], [0, 10, 2]), kind="uwb_tdoa"), "needs >= 4 anchors"),
    (_explicit(_anchors([0, 0, 2], [10, 0, 2], [0, 10, 2], [10, 10, 2]), dims=3), "one plane"),
    ({**base(), "dims": 3}, "one plane"),  # the paper lab's anchors share one height
]


@pytest.mark.parametrize(("data", "words"), OBSERVABILITY)
def test_anchor_layouts_that_cannot_fix_the_position(tmp_path: Path, data, words) -> None:  # type: ignore[no-untyped-def]
    f = write_toml(tmp_path, data)
    with pytest.raises(ObservabilityError) as info:
        load_scenario(f)
    msg = str(info.value)
    assert words in msg and str(f) in msg and "anchors" in msg, msg


def test_good_layouts_pass_and_defaults() -> None:
    sc = parse_scenario(_explicit(_anchors([0, 0, 2], [10, 0, 2.5], [0, 10, 2])))
    assert sc.reference.sigma == pytest.approx(0.0005)
    assert sc.sensors["uwb_range"].noise["noise"].sigma == 0.1
    assert sc.world.name == "world" and sc.dims == 2


def test_load_scenario_file_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_scenario(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n")
    with pytest.raises(ConfigError, match=r"bad\.toml: invalid TOML"):
        load_scenario(bad)


# -------------------------------------------------------------------------- atomic output


def test_failed_simulation_leaves_no_output(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls = {"n": 0}
    real = logmod._write_csv

    def flaky(*args, **kw):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        if calls["n"] == 4:
            raise RuntimeError("writer crashed mid-way")
        real(*args, **kw)

    monkeypatch.setattr(logmod, "_write_csv", flaky)
    out = tmp_path / "out"
    with pytest.raises(RuntimeError, match="mid-way"):
        simulate_to_dir(EXAMPLES / "paper_lab.toml", out, seed=0)
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


def test_simulate_to_dir_refuses_existing(tmp_path: Path) -> None:
    out = simulate_to_dir(EXAMPLES / "corridor.toml", tmp_path / "o", seed=0)
    with pytest.raises(ConfigError, match="already exists"):
        simulate_to_dir(EXAMPLES / "corridor.toml", out, seed=1)
    simulate_to_dir(EXAMPLES / "corridor.toml", out, seed=1, overwrite=True)
    assert read_log(out).meta["seed"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["o"]


def test_scenario_reads_a_calibrated_noise_model_file(tmp_path):
    """`noise_model = "noise.toml"` in a scenario: sensors without an explicit `noise` are
    simulated with the calibrated family (oracle: the file's own numbers)."""
    from roboloc.calibrate.noisefile import NoiseModel, SensorNoise
    from roboloc.models.noise import StudentT

    nm = NoiseModel(
        sensors={
            "uwb_range": SensorNoise(
                unit="m",
                n=500,
                bias=0.12,
                sigma=0.08,
                noise={"family": "student_t", "scale": 0.06, "nu": 5.0, "bias": 0.12},
            )
        }
    )
    nm.save(tmp_path / "noise.toml")
    text = (EXAMPLES / "paper_lab.toml").read_text()
    text = 'noise_model = "noise.toml"\n' + text
    # drop the example's explicit range noise so the file's family applies
    import re

    text = re.sub(
        r"(\[sensors\.uwb_range\][^\[]*?)\nnoise = \{[^}]*\}[^\n]*", r"\1", text, flags=re.S
    )
    (tmp_path / "sc.toml").write_text(text)
    sc = load_scenario(tmp_path / "sc.toml")
    fam = sc.sensors["uwb_range"].noise["noise"]
    assert isinstance(fam, StudentT) and fam.bias == pytest.approx(0.12) and fam.nu == 5.0
    bad = tmp_path / "bad.toml"
    bad.write_text('noise_model = "missing.toml"\n' + text.split("\n", 1)[1])
    with pytest.raises(ConfigError, match="noise_model"):
        load_scenario(bad)


def test_stated_range_scale_reaches_ranges_truth_model_and_campaign(tmp_path: Path) -> None:
    """A scenario whose uwb_range states ``range_scale`` (per anchor): the log's LOS ranges are
    (1 + s) d + noise (sample mean of z - (1 + s) d inside a 99.9 % interval of the noise mean,
    and outside it for s = 0), truth_model.json records s and its bound sensor carries it, and
    the scenario's calibration campaign adds s d too."""
    import dataclasses
    import json

    from roboloc.calibrate.protocols import simulate_scenario_uwb_campaign
    from roboloc.eval.truth import true_model

    sc = load_scenario(EXAMPLES / "paper_lab.toml")
    sp = sc.sensors["uwb_range"]
    scales = {"A1": 0.02, "A3": -0.01}
    sc = dataclasses.replace(
        sc,
        sensors={
            **sc.sensors,
            "uwb_range": dataclasses.replace(
                sp, options={**sp.options, "range_scale": scales}, nlos=None
            ),
        },
    )
    out = simulate_to_dir(sc, tmp_path / "log", seed=2)
    log = read_log(out)
    clean = log["truth_clean"]
    uwb = log["uwb_range"]
    mean, sd = float(sp.noise["noise"].mean), float(np.sqrt(sp.noise["noise"].var))
    for aid in ("A1", "A3", "A4"):  # (A2 is behind the cabinet throughout)
        g = uwb[uwb["anchor_id"] == aid]
        p = np.column_stack([np.interp(g["t"], clean["t"], clean[c]) for c in ("x", "y", "z")])
        a = anchor_pos(log, [aid])[0]
        los = sc.world.line_of_sight(p, sc.world.anchor(aid))
        d = np.linalg.norm(p - a, axis=1)[los]
        z = g["range_m"].to_numpy()[los]
        s = scales.get(aid, 0.0)
        half = 3.3 * sd / np.sqrt(z.size)
        assert abs(np.mean(z - (1 + s) * d) - mean) < half, aid
        if s:
            assert abs(np.mean(z - d) - mean) > half, aid
    truth = json.loads((out / "truth_model.json").read_text())
    per = truth["sensors"]["uwb_range"]["per_anchor"]
    assert per["A1"]["range_scale"] == 0.02 and per["A4"]["range_scale"] == 0.0
    tm = true_model(out)
    assert tm is not None and tm.model.sensors["uwb_range/A3"].scale == -0.01
    camp = simulate_scenario_uwb_campaign(sc, nx=3, ny=3, n_per_point=200, seed=1)
    for aid, s in (("A1", 0.02), ("A2", 0.0)):
        g = camp[(camp["anchor_id"] == aid) & camp["los"]]
        e = g["measured"] - g["reference"] * (1 + s)
        assert abs(e.mean() - mean) < 3.3 * sd / np.sqrt(len(g)) + 0.002  # + survey error


def test_range_scale_option_scales_the_true_distance_of_its_anchor(tmp_path):
    """`range_scale` in [sensors.uwb_range]: z = (1 + s) d + noise for the anchors it names;
    with the same seed the noise draws are the same, so the difference is exactly s d, with d
    the distance from the clean truth to the anchor (tag at the scenario's height)."""
    src = (REPO / "examples" / "corridor.toml").read_text()
    assert "[sensors.uwb_range]" in src
    scaled = tmp_path / "scaled.toml"
    scaled.write_text(
        src.replace("[sensors.uwb_range]", "[sensors.uwb_range]\nrange_scale = { S1 = 0.05 }", 1)
    )
    plain = simulate(load_scenario(REPO / "examples" / "corridor.toml"), 3)
    log = simulate(load_scenario(scaled), 3)
    a, b = plain.tables["uwb_range"], log.tables["uwb_range"]
    ids = a["anchor_id"].to_numpy()
    diff = b["range_m"].to_numpy() - a["range_m"].to_numpy()
    assert np.all(diff[ids != "S1"] == 0.0)
    clean = log.tables["truth_clean"]
    t = a["t"].to_numpy()[ids == "S1"]
    x = np.interp(t, clean["t"], clean["x"])
    y = np.interp(t, clean["t"], clean["y"])
    anc = log.anchors.set_index("anchor_id").loc["S1"]
    d = np.sqrt((x - anc.x) ** 2 + (y - anc.y) ** 2 + (float(log.meta["tag_height"]) - anc.z) ** 2)
    np.testing.assert_allclose(diff[ids == "S1"] / 0.05, d, rtol=1e-6, atol=1e-6)
    bad = tmp_path / "bad.toml"
    bad.write_text(src.replace("[sensors.uwb_range]", "[sensors.uwb_range]\nrange_scale = -1", 1))
    with pytest.raises(ConfigError, match="range_scale"):
        load_scenario(bad)


def test_a_campaign_file_given_to_simulate_says_what_it_is(tmp_path):
    from roboloc.cli.main import main

    with pytest.raises(ConfigError, match="roboloc compare"):
        load_scenario(REPO / "examples" / "paper_campaign.toml")
    assert (
        main(
            [
                "simulate",
                str(REPO / "examples" / "paper_campaign.toml"),
                "--out",
                str(tmp_path / "l"),
            ]
        )
        == 1
    )
    assert not (tmp_path / "l").exists()
