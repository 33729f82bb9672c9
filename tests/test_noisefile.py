"""Tests of the noise-model file: round trip, strict loading, atomic writes, lookups."""

from __future__ import annotations

import os
import re
import tomllib

import numpy as np
import pytest

from roboloc.calibrate.fit import fit_families
from roboloc.calibrate.noisefile import NoiseModel, SensorNoise, dumps_toml
from roboloc.calibrate.stats import describe_errors, describe_errors_nd
from roboloc.core.belief import Gaussian
from roboloc.errors import ConfigError, ModelError, UnknownSensorError
from roboloc.models.noise import Gaussian1D, GaussianMixture2, StudentT
from roboloc.rng import as_generator


@pytest.fixture(scope="module")
def model() -> NoiseModel:
    g = as_generator(1)
    uwb = 0.12 + 0.05 * g.standard_normal(400)
    gyro = 0.01 * g.standard_t(3, 400)
    proc = g.multivariate_normal([0.01, 0.0], [[4e-4, 1e-5], [1e-5, 9e-4]], 300)
    s_uwb = describe_errors(uwb, rng=g, n_boot=100, unit="m", name="uwb_range")
    s_gyro = describe_errors(gyro, rng=g, n_boot=100, unit="rad")
    s_proc = describe_errors_nd(proc, rng=g, n_boot=50, names=["x", "y"])
    return NoiseModel(
        sensors={
            "uwb_range": SensorNoise.from_statistics(
                s_uwb, fit_families(uwb), protocol="5 x 5 points, 100 ranges", data_source="a.csv"
            ),
            "uwb_range.A1": SensorNoise(unit="m", n=100, bias=0.2, bias_ci=(0.18, 0.22)),
            "imu.gyro": SensorNoise.from_statistics(s_gyro, fit_families(gyro)),
            "process": SensorNoise.from_statistics_nd(s_proc, unit="m"),
        },
        protocol="Section V",
        reference='Bosch laser, "+-1.5 mm"\nsecond line',
        created="2026-12-14",
    )


def test_round_trip_equal(model, tmp_path):
    p = model.save(tmp_path / "noise.toml")
    back = NoiseModel.load(p)
    assert back == model
    assert back.sensors["uwb_range"].bias == model.sensors["uwb_range"].bias  # exact floats
    # the file is plain TOML readable by the standard library
    d = tomllib.loads(p.read_text())
    assert d["sensors"]["uwb_range.A1"]["bias"] == 0.2
    assert d["version"] == 1
    assert [f.name for f in tmp_path.iterdir()] == ["noise.toml"]


def test_noise_for(model):
    base = model.noise_for("uwb_range")
    assert isinstance(base, Gaussian1D)
    anchor = model.noise_for("uwb_range.A1")
    assert isinstance(anchor, Gaussian1D)
    assert anchor.bias == 0.2 and anchor.sigma == base.sigma
    assert isinstance(model.noise_for("imu.gyro"), StudentT)
    proc = model.noise_for("process")
    assert isinstance(proc, Gaussian) and proc.cov.shape == (2, 2)
    with pytest.raises(UnknownSensorError, match=r"'uwb_range.A9' is not in the noise model"):
        model.noise_for("uwb_range.A9")
    mix = NoiseModel(
        {
            "uwb_range": SensorNoise(noise=GaussianMixture2(0.05, 0.2, 0.25, 0.0, 0.4).to_dict()),
            "uwb_range.B": SensorNoise(bias=0.3),
        }
    )
    shifted = mix.noise_for("uwb_range.B")
    assert isinstance(shifted, GaussianMixture2)
    assert shifted.mean == pytest.approx(0.3)
    with pytest.raises(ModelError, match="no parent"):
        NoiseModel({"lidar.X": SensorNoise(bias=0.1)}).noise_for("lidar.X")


@pytest.mark.parametrize(
    ("edit", "path"),
    [
        (lambda d: d.update(colour="red"), "colour"),
        (lambda d: d["sensors"]["uwb_range"].update(sigmaa=1.0), "sensors.uwb_range.sigmaa"),
        (lambda d: d["sensors"]["uwb_range"]["noise"].update(nu=3.0), "sensors.uwb_range.noise.nu"),
        (
            lambda d: d["sensors"]["uwb_range"]["tests"]["shapiro_wilk"].update(w=1.0),
            "sensors.uwb_range.tests.shapiro_wilk.w",
        ),
    ],
)
def test_strict_loader_names_unknown_key(model, tmp_path, edit, path):
    d = tomllib.loads(model.dumps())
    edit(d)
    p = tmp_path / "bad.toml"
    p.write_text(dumps_toml(d))
    with pytest.raises(ConfigError, match="bad.toml.*" + re.escape(path)):
        NoiseModel.load(p)


def test_strict_loader_types_and_version(tmp_path):
    p = tmp_path / "n.toml"
    p.write_text("version = 2\n")
    with pytest.raises(ConfigError, match="version: expected 1"):
        NoiseModel.load(p)
    p.write_text('version = 1\n[sensors.uwb]\nsigma = "big"\n')
    with pytest.raises(ConfigError, match=r"sensors\.uwb\.sigma: expected a number"):
        NoiseModel.load(p)
    p.write_text('version = 1\n[sensors.uwb.noise]\nfamily = "cauchy"\n')
    with pytest.raises(ConfigError, match=r"sensors\.uwb\.noise\.family"):
        NoiseModel.load(p)
    p.write_text("version = 1\n[sensors\n")
    with pytest.raises(ConfigError, match="invalid TOML"):
        NoiseModel.load(p)
    with pytest.raises(ConfigError, match="not found"):
        NoiseModel.load(tmp_path / "missing.toml")


def test_atomic_write_on_serialisation_failure(model, tmp_path):
    target = tmp_path / "noise.toml"
    model.save(target)
    before = target.read_bytes()
    bad = model.with_sensor("uwb_tdoa", SensorNoise(protocol=object()))  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"sensors\.uwb_tdoa\.protocol"):
        bad.save(target)
    assert target.read_bytes() == before
    assert sorted(f.name for f in tmp_path.iterdir()) == ["noise.toml"]
    with pytest.raises(ConfigError):
        bad.save(tmp_path / "new.toml")
    assert not (tmp_path / "new.toml").exists()


def test_atomic_write_on_rename_failure(model, tmp_path, monkeypatch):
    target = tmp_path / "noise.toml"
    target.write_text("old")

    def boom(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    # io.atomic (issue 13) turns an OS error into a one-line ConfigError naming the file
    with pytest.raises(ConfigError, match=r"noise\.toml: cannot write"):
        model.save(target)
    assert target.read_text() == "old"
    assert sorted(f.name for f in tmp_path.iterdir()) == ["noise.toml"]


def test_serialiser_round_trips_special_values():
    d = {"a": float("inf"), "b": -0.0, "c": 1e-300, "s": 'q"\\\t', "v": [1, 2.5], "t": {"x": True}}
    back = tomllib.loads(dumps_toml(d))
    assert back == d
    assert np.isnan(tomllib.loads(dumps_toml({"n": float("nan")}))["n"])
