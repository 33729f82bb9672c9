"""The noise-model file: calibrated error statistics per sensor, as TOML (paper Section V).

Section V of the paper argues that a localization system is defined by how it establishes its
model parameters. This module stores the outcome of a calibration so that it travels with the
data: per sensor key (``process``, ``imu.accel``, ``imu.gyro``, ``uwb_range``,
``uwb_range.<anchor_id>`` for a per-anchor bias, ``uwb_tdoa``, ...) the bias, sigma or
covariance, their confidence intervals and n, the chosen noise family with its parameters,
the normality test results and verdict, and the protocol and data source. The format is
documented in ``docs/noise_model.md``. :meth:`NoiseModel.save` writes atomically (temporary
file + rename) with a small TOML serialiser of its own; :meth:`NoiseModel.load` is strict:
an unknown key raises :class:`~roboloc.errors.ConfigError` naming its key path.
:meth:`NoiseModel.noise_for` returns the :mod:`roboloc.models.noise` family of a sensor.
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from roboloc.calibrate.fit import FitReport
from roboloc.calibrate.stats import ErrorStatistics, ErrorStatisticsND
from roboloc.core.belief import Gaussian
from roboloc.errors import ConfigError, ModelError, UnknownSensorError
from roboloc.io.atomic import atomic_write_text
from roboloc.io.toml_write import dumps as toml_dumps
from roboloc.models.noise import NoiseFamily, noise_from_dict

__all__ = [
    "RANGE_MODEL_KEYS",
    "SCHEMA_VERSION",
    "NoiseModel",
    "RangeModel",
    "SensorNoise",
    "dumps_toml",
]

SCHEMA_VERSION = 1
_SENSOR_KEY = re.compile(r"^[A-Za-z0-9_-]+(\.[A-Za-z0-9_-]+)*$")
_BARE = re.compile(r"^[A-Za-z0-9_-]+$")
_TEST_KEYS = {"statistic": float, "p_value": float, "reject": bool, "alpha": float, "n_used": int}


# --------------------------------------------------------------------------------------------
# a small TOML writer (str, bool, int, float, arrays, tables); None values are omitted
# --------------------------------------------------------------------------------------------


def _drop_none(v: Any) -> Any:
    if isinstance(v, Mapping):
        return {k: _drop_none(e) for k, e in v.items() if e is not None}
    return v


def dumps_toml(data: Mapping[str, Any]) -> str:
    """Serialise nested mappings to TOML (``None`` values are omitted) with roboloc's one TOML
    writer, :func:`roboloc.io.toml_write.dumps`.

    Raises
    ------
    ConfigError
        A value TOML cannot hold, naming its key path.
    """
    return toml_dumps(_drop_none(data))


# --------------------------------------------------------------------------------------------
# strict readers
# --------------------------------------------------------------------------------------------


def _num(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ConfigError(f"{where}: expected a number, got {type(v).__name__} {v!r}")
    return float(v)


def _int(v: Any, where: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise ConfigError(f"{where}: expected an integer, got {type(v).__name__} {v!r}")
    return int(v)


def _str(v: Any, where: str) -> str:
    if not isinstance(v, str):
        raise ConfigError(f"{where}: expected a string, got {type(v).__name__} {v!r}")
    return v


def _pair(v: Any, where: str) -> tuple[float, float]:
    if not isinstance(v, list) or len(v) != 2:
        raise ConfigError(f"{where}: expected [low, high], got {v!r}")
    return (_num(v[0], f"{where}[0]"), _num(v[1], f"{where}[1]"))


def _vec(v: Any, where: str) -> tuple[float, ...]:
    if not isinstance(v, list) or not v:
        raise ConfigError(f"{where}: expected a non-empty array of numbers, got {v!r}")
    return tuple(_num(e, f"{where}[{i}]") for i, e in enumerate(v))


def _mat(v: Any, where: str) -> tuple[tuple[float, ...], ...]:
    if not isinstance(v, list) or not v:
        raise ConfigError(f"{where}: expected an array of rows, got {v!r}")
    rows = tuple(_vec(r, f"{where}[{i}]") for i, r in enumerate(v))
    if any(len(r) != len(rows) for r in rows):
        raise ConfigError(f"{where}: expected a square matrix, got row lengths "
                          f"{[len(r) for r in rows]}")  # fmt: skip
    return rows


def _strs(v: Any, where: str) -> tuple[str, ...]:
    if not isinstance(v, list):
        raise ConfigError(f"{where}: expected an array of strings, got {v!r}")
    return tuple(_str(e, f"{where}[{i}]") for i, e in enumerate(v))


def _table(v: Any, where: str) -> Mapping[str, Any]:
    if not isinstance(v, Mapping):
        raise ConfigError(f"{where}: expected a table, got {type(v).__name__} {v!r}")
    return v


def _check_keys(d: Mapping[str, Any], allowed: set[str] | dict[str, Any], where: str) -> None:
    for k in d:
        if k not in allowed:
            raise ConfigError(f"{where}.{k}: unknown key; allowed keys are {sorted(allowed)}")


# --------------------------------------------------------------------------------------------
# data model
# --------------------------------------------------------------------------------------------


def _test_dicts(tests: Any) -> dict[str, dict[str, Any]]:
    return {
        t.name: {
            "statistic": float(t.statistic),
            "p_value": float(t.p_value),
            "reject": bool(t.reject),
            "alpha": float(t.alpha),
            "n_used": int(t.n_used),
        }
        for t in tests
    }


RANGE_MODEL_KEYS = {
    "selected", "criterion", "offset", "offset_ci", "scale", "scale_ci", "sigma", "sigma_ci",
    "n", "n_eff", "rho1", "d_min", "d_max", "confidence", "aic", "bic",
}  # fmt: skip
"""Keys of a ``[sensors."uwb_range.<anchor>".range_model]`` table."""

_RANGE_SELECTED = ("none", "constant", "linear")


@dataclass(frozen=True)
class RangeModel:
    """Range-dependent error of one anchor: ``e = offset + scale d + N(0, sigma^2)``.

    ``e = measured - reference`` (m) at the reference (true) distance ``d`` (m), so a range
    reads ``(1 + scale) d + offset`` plus noise. Fitted by
    :func:`roboloc.calibrate.rangemodel.fit_range_error` and selected against a constant bias
    and no bias by AIC / BIC.

    Attributes
    ----------
    selected : {"none", "constant", "linear"}
        The model chosen: ``none`` (offset = scale = 0), ``constant`` (scale = 0) or ``linear``.
    criterion : {"bic", "aic"}
        How it was chosen.
    offset : float
        m.
    scale : float
        Dimensionless (m of error per m of distance).
    sigma : float
        Residual standard deviation of the selected model (m), ``sqrt(RSS / (n - p))``.
    offset_ci, scale_ci, sigma_ci : (low, high) or None
        Intervals at ``confidence`` (t for offset and scale, chi-square for sigma; None where
        the selected model has no such term).
    n : int
        Samples (after outlier and NLOS screening).
    n_eff : float
        Effective sample size the intervals and criteria use (serial correlation).
    rho1 : float
        Lag-1 autocorrelation of the residuals.
    d_min, d_max : float
        Distance range of the calibration data (m): outside it the model is extrapolated.
    confidence : float
    aic, bic : dict of str to float
        Criterion of every model fitted (``none``, ``constant``, ``linear``).
    """

    selected: str = "constant"
    criterion: str = "bic"
    offset: float = 0.0
    scale: float = 0.0
    sigma: float = 0.0
    offset_ci: tuple[float, float] | None = None
    scale_ci: tuple[float, float] | None = None
    sigma_ci: tuple[float, float] | None = None
    n: int = 0
    n_eff: float = 0.0
    rho1: float = 0.0
    d_min: float = 0.0
    d_max: float = 0.0
    confidence: float = 0.95
    aic: dict[str, float] = field(default_factory=dict)
    bic: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.selected not in _RANGE_SELECTED:
            raise ConfigError(
                f"range_model.selected: expected one of {list(_RANGE_SELECTED)}, got "
                f"{self.selected!r}"
            )
        if not (self.sigma > 0.0 and math.isfinite(self.sigma)):
            raise ConfigError(f"range_model.sigma: expected a number > 0 (m), got {self.sigma!r}")

    def mean(self, d: Any) -> Any:
        """Expected error ``offset + scale d`` (m) at distances ``d`` (m), shape of ``d``."""
        return self.offset + self.scale * np.asarray(d, dtype=np.float64)

    def to_dict(self) -> dict[str, Any]:
        """TOML-ready table (None fields omitted)."""
        return {
            "selected": self.selected,
            "criterion": self.criterion,
            "offset": self.offset,
            "offset_ci": list(self.offset_ci) if self.offset_ci else None,
            "scale": self.scale,
            "scale_ci": list(self.scale_ci) if self.scale_ci else None,
            "sigma": self.sigma,
            "sigma_ci": list(self.sigma_ci) if self.sigma_ci else None,
            "n": self.n,
            "n_eff": self.n_eff,
            "rho1": self.rho1,
            "d_min": self.d_min,
            "d_max": self.d_max,
            "confidence": self.confidence,
            "aic": dict(self.aic) if self.aic else None,
            "bic": dict(self.bic) if self.bic else None,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str) -> RangeModel:
        """Strict parse of a table written by :meth:`to_dict`."""
        d = _table(d, where)
        _check_keys(d, RANGE_MODEL_KEYS, where)
        kw: dict[str, Any] = {}
        for k in ("selected", "criterion"):
            if k in d:
                kw[k] = _str(d[k], f"{where}.{k}")
        for k in ("offset", "scale", "sigma", "n_eff", "rho1", "d_min", "d_max", "confidence"):
            if k in d:
                kw[k] = _num(d[k], f"{where}.{k}")
        if "n" in d:
            kw["n"] = _int(d["n"], f"{where}.n")
        for k in ("offset_ci", "scale_ci", "sigma_ci"):
            if k in d:
                kw[k] = _pair(d[k], f"{where}.{k}")
        for k in ("aic", "bic"):
            if k in d:
                t = _table(d[k], f"{where}.{k}")
                _check_keys(t, set(_RANGE_SELECTED), f"{where}.{k}")
                kw[k] = {str(m): _num(v, f"{where}.{k}.{m}") for m, v in t.items()}
        if "sigma" not in kw:
            raise ConfigError(f"{where}.sigma: missing (the residual sigma of the range model, m)")
        try:
            return cls(**kw)
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from None


@dataclass(frozen=True)
class SensorNoise:
    """Calibrated error statistics of one sensor key.

    Attributes
    ----------
    unit : str
        Unit of the errors (``"m"``, ``"rad"``, ``"m/s^2"``).
    n : int
        Sample size the statistics rest on (0 if unknown).
    bias : float or tuple of float
        Mean error (scalar, or a vector for a multivariate entry).
    sigma : float or None
        Standard deviation (scalar entries).
    covariance : tuple of tuples or None
        Covariance (d, d) for multivariate entries (e.g. ``process`` in x and y).
    bias_ci, sigma_ci : (low, high) or None
        Confidence intervals at level ``confidence`` (scalar entries).
    confidence : float
        Interval level.
    noise : dict or None
        The chosen noise family as a :func:`roboloc.models.noise.noise_from_dict` table.
    selected_by : str
        How the family was chosen (``"bic"``, ``"aic"``, ``"manual"``), ``""`` if not.
    tests : dict
        ``{test name: {statistic, p_value, reject, alpha, n_used}}``.
    verdict : str
        Plain-words verdict.
    warnings : tuple of str
        Caveats carried over from the calibration.
    protocol, data_source : str
        How and from what the statistics were established (e.g. "25 points x 100 ranges,
        laser reference +-1.5 mm", "logs/uwb_2024-05-02.parquet").
    range_model : RangeModel or None
        Range-dependent error ``offset + scale d`` with its own sigma (per-anchor UWB entries).
        ``bias`` / ``sigma`` / ``noise`` stay the constant-bias description of the same
        samples, for consumers without a range-proportional term.
    """

    unit: str = ""
    n: int = 0
    bias: float | tuple[float, ...] = 0.0
    sigma: float | None = None
    covariance: tuple[tuple[float, ...], ...] | None = None
    bias_ci: tuple[float, float] | None = None
    sigma_ci: tuple[float, float] | None = None
    confidence: float = 0.95
    noise: dict[str, Any] | None = None
    selected_by: str = ""
    tests: dict[str, dict[str, Any]] = field(default_factory=dict)
    verdict: str = ""
    warnings: tuple[str, ...] = ()
    protocol: str = ""
    data_source: str = ""
    range_model: RangeModel | None = None

    @classmethod
    def from_statistics(
        cls,
        stats: ErrorStatistics,
        fit: FitReport | None = None,
        *,
        criterion: str = "bic",
        protocol: str = "",
        data_source: str = "",
    ) -> SensorNoise:
        """Entry from :func:`~roboloc.calibrate.stats.describe_errors` (+ a fit report).

        Without ``fit`` the family is the biased normal ``Gaussian1D(std, mean)``.
        """
        if fit is None:
            noise = {"family": "gaussian", "sigma": stats.std, "bias": stats.mean}
            sel = "normal (no fit report)"
        else:
            if criterion not in ("bic", "aic"):
                raise ConfigError(f"criterion: expected 'bic' or 'aic', got {criterion!r}")
            fam = fit.selected_bic if criterion == "bic" else fit.selected_aic
            noise = fit.fits[fam].to_noise().to_dict()
            sel = criterion
        warns = list(stats.warnings) + (list(fit.warnings) if fit else [])
        return cls(
            unit=stats.unit,
            n=stats.n,
            bias=stats.mean,
            sigma=stats.std,
            bias_ci=stats.mean_ci_t.as_tuple(),
            sigma_ci=stats.std_ci_chi2.as_tuple(),
            confidence=stats.confidence,
            noise=noise,
            selected_by=sel,
            tests=_test_dicts(stats.tests),
            verdict=stats.verdict,
            warnings=tuple(warns),
            protocol=protocol,
            data_source=data_source,
        )

    @classmethod
    def from_statistics_nd(
        cls, stats: ErrorStatisticsND, *, unit: str = "", protocol: str = "", data_source: str = ""
    ) -> SensorNoise:
        """Multivariate entry from :func:`~roboloc.calibrate.stats.describe_errors_nd`."""
        return cls(
            unit=unit,
            n=stats.n,
            bias=tuple(float(v) for v in stats.mean),
            covariance=tuple(tuple(float(v) for v in row) for row in stats.cov),
            confidence=stats.confidence,
            tests=_test_dicts(stats.tests),
            verdict=stats.verdict,
            warnings=stats.warnings,
            protocol=protocol,
            data_source=data_source,
        )

    # ---- TOML ---------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """TOML-ready table (None fields omitted)."""
        d: dict[str, Any] = {
            "unit": self.unit,
            "n": self.n,
            "bias": list(self.bias) if isinstance(self.bias, tuple) else self.bias,
            "sigma": self.sigma,
            "covariance": [list(r) for r in self.covariance] if self.covariance else None,
            "bias_ci": list(self.bias_ci) if self.bias_ci else None,
            "sigma_ci": list(self.sigma_ci) if self.sigma_ci else None,
            "confidence": self.confidence,
            "selected_by": self.selected_by,
            "verdict": self.verdict,
            "warnings": list(self.warnings),
            "protocol": self.protocol,
            "data_source": self.data_source,
            "noise": dict(self.noise) if self.noise else None,
            "tests": {k: dict(v) for k, v in self.tests.items()} if self.tests else None,
            "range_model": self.range_model.to_dict() if self.range_model else None,
        }
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str) -> SensorNoise:
        """Strict parse of a table written by :meth:`to_dict`."""
        d = _table(d, where)
        fields = {
            "unit", "n", "bias", "sigma", "covariance", "bias_ci", "sigma_ci", "confidence",
            "selected_by", "verdict", "warnings", "protocol", "data_source", "noise", "tests",
            "range_model",
        }  # fmt: skip
        _check_keys(d, fields, where)
        kw: dict[str, Any] = {}
        for k in ("unit", "selected_by", "verdict", "protocol", "data_source"):
            if k in d:
                kw[k] = _str(d[k], f"{where}.{k}")
        if "n" in d:
            kw["n"] = _int(d["n"], f"{where}.n")
        if "bias" in d:
            b = d["bias"]
            bw = f"{where}.bias"
            kw["bias"] = _vec(b, bw) if isinstance(b, list) else _num(b, bw)
        for k in ("sigma", "confidence"):
            if k in d:
                kw[k] = _num(d[k], f"{where}.{k}")
        if "covariance" in d:
            kw["covariance"] = _mat(d["covariance"], f"{where}.covariance")
        for k in ("bias_ci", "sigma_ci"):
            if k in d:
                kw[k] = _pair(d[k], f"{where}.{k}")
        if "warnings" in d:
            kw["warnings"] = _strs(d["warnings"], f"{where}.warnings")
        if "noise" in d:
            nt = dict(_table(d["noise"], f"{where}.noise"))
            noise_from_dict(nt, where=f"{where}.noise")  # validates family and keys
            kw["noise"] = nt
        if "tests" in d:
            tests: dict[str, dict[str, Any]] = {}
            for name, tv in _table(d["tests"], f"{where}.tests").items():
                tw = f"{where}.tests.{name}"
                tv = _table(tv, tw)
                _check_keys(tv, _TEST_KEYS, tw)
                rec: dict[str, Any] = {}
                for k, typ in _TEST_KEYS.items():
                    if k in tv:
                        if typ is bool:
                            if not isinstance(tv[k], bool):
                                raise ConfigError(f"{tw}.{k}: expected true / false, got {tv[k]!r}")
                            rec[k] = tv[k]
                        elif typ is int:
                            rec[k] = _int(tv[k], f"{tw}.{k}")
                        else:
                            rec[k] = _num(tv[k], f"{tw}.{k}")
                tests[str(name)] = rec
            kw["tests"] = tests
        if "range_model" in d:
            kw["range_model"] = RangeModel.from_dict(d["range_model"], f"{where}.range_model")
        entry = cls(**kw)
        if entry.covariance is not None:
            dim = len(entry.covariance)
            if not isinstance(entry.bias, tuple) or len(entry.bias) != dim:
                raise ConfigError(
                    f"{where}.bias: expected {dim} values to match the {dim}x{dim} covariance, "
                    f"got {entry.bias!r}"
                )
        return entry

    # ---- noise family -----------------------------------------------------------------------

    def to_noise(self, where: str = "noise") -> NoiseFamily | Gaussian:
        """The noise family (scalar) or a :class:`~roboloc.core.belief.Gaussian` (vector)."""
        if self.covariance is not None:
            return Gaussian(np.asarray(self.bias, dtype=np.float64), np.asarray(self.covariance))
        if self.noise is not None:
            return noise_from_dict(self.noise, where=f"{where}.noise")
        if self.sigma is not None and isinstance(self.bias, float):
            return noise_from_dict(
                {"family": "gaussian", "sigma": self.sigma, "bias": self.bias}, where=where
            )
        raise ModelError(f"{where}: the entry has neither a noise family, a sigma nor a covariance")


@dataclass(frozen=True)
class NoiseModel:
    """All calibrated sensors of a setup (the noise-model file).

    Attributes
    ----------
    sensors : dict of str to SensorNoise
        By sensor key: ``process``, ``imu.accel``, ``imu.gyro``, ``uwb_range``,
        ``uwb_range.<anchor_id>``, ``uwb_tdoa``, ...
    protocol : str
        The calibration protocol (e.g. Section V-D: 5 x 5 points, 100 ranges each).
    data_source : str
        Where the data came from.
    reference : str
        The reference measurement system (e.g. "Bosch laser distance meter, +-1.5 mm").
    created : str
        ISO timestamp or date (free text).
    notes : str
        Free text.
    data_sha256 : str
        SHA-256 (hex) of the calibration input file the statistics were computed from
        (``""``: not recorded).
    """

    sensors: dict[str, SensorNoise] = field(default_factory=dict)
    protocol: str = ""
    data_source: str = ""
    reference: str = ""
    created: str = ""
    notes: str = ""
    data_sha256: str = ""

    def __post_init__(self) -> None:
        for k, v in self.sensors.items():
            if not isinstance(k, str) or not _SENSOR_KEY.match(k):
                raise ConfigError(
                    f"sensors: key {k!r} is not a sensor key like 'uwb_range' or 'uwb_range.A1'"
                )
            if not isinstance(v, SensorNoise):
                raise ConfigError(f"sensors.{k}: expected a SensorNoise, got {type(v).__name__}")

    def with_sensor(self, key: str, entry: SensorNoise) -> NoiseModel:
        """A new model with ``key`` added or replaced."""
        return replace(self, sensors={**self.sensors, key: entry})

    # ---- TOML ---------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """TOML-ready nested dict."""
        return {
            "version": SCHEMA_VERSION,
            "protocol": self.protocol,
            "data_source": self.data_source,
            "reference": self.reference,
            "created": self.created,
            "notes": self.notes,
            "data_sha256": self.data_sha256 or None,
            "sensors": {k: v.to_dict() for k, v in self.sensors.items()},
        }

    def dumps(self) -> str:
        """The TOML document."""
        return dumps_toml(self.to_dict())

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "noise_model") -> NoiseModel:
        """Strict parse (unknown keys -> :class:`ConfigError` with the key path)."""
        allowed = {
            "version", "protocol", "data_source", "reference", "created", "notes", "sensors",
            "data_sha256",
        }  # fmt: skip
        _check_keys(d, allowed, where)
        ver = d.get("version")
        if ver != SCHEMA_VERSION:
            raise ConfigError(f"{where}.version: expected {SCHEMA_VERSION}, got {ver!r}")
        kw = {k: _str(d[k], f"{where}.{k}") for k in allowed - {"version", "sensors"} if k in d}
        sensors = {
            str(k): SensorNoise.from_dict(v, f"{where}.sensors.{k}")
            for k, v in _table(d.get("sensors", {}), f"{where}.sensors").items()
        }
        return cls(sensors=sensors, **kw)

    def save(self, path: str | Path) -> Path:
        """Write the TOML file atomically (temporary file in the same folder + rename).

        The document is serialised completely before anything touches the disk, so a value
        that cannot be written raises :class:`ConfigError` and leaves no (partial) file; an
        existing file is replaced only by a complete one.
        """
        text = self.dumps()
        return atomic_write_text(path, text)

    @classmethod
    def load(cls, path: str | Path) -> NoiseModel:
        """Read and strictly validate a noise-model file.

        Raises
        ------
        ConfigError
            Invalid TOML, an unknown key (message ``"<file>: sensors.uwb_range.sigmaa: unknown
            key ..."``), a wrong type, an invalid noise family.
        """
        p = Path(path)
        try:
            d = tomllib.loads(p.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ConfigError(f"{p}: noise-model file not found") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{p}: invalid TOML: {exc}") from None
        try:
            return cls.from_dict(d, where=str(p))
        except ConfigError as exc:  # "<file>.sensors.x" -> "<file>: sensors.x"
            msg = str(exc)
            if msg.startswith(f"{p}."):
                msg = f"{p}: {msg[len(str(p)) + 1 :]}"
            raise ConfigError(msg) from None

    # ---- lookup -------------------------------------------------------------------------

    def noise_for(self, sensor_key: str) -> NoiseFamily | Gaussian:
        """The noise family of ``sensor_key``.

        A per-anchor entry (``uwb_range.A1``) that stores only a bias takes its family from the
        parent (``uwb_range``) with the location moved to the anchor's bias (Gaussian and
        Student-t: ``bias`` replaced; mixture: both components shifted so that its mean is the
        anchor's bias). A vector entry (``process`` in x, y) returns a
        :class:`~roboloc.core.belief.Gaussian` (mean = bias, cov = covariance).

        Raises
        ------
        UnknownSensorError
            No entry for ``sensor_key`` (an absent anchor does not silently fall back to the
            parent; ask for the parent key explicitly).
        """
        if sensor_key not in self.sensors:
            raise UnknownSensorError(
                f"sensor_key: {sensor_key!r} is not in the noise model; available keys are "
                f"{sorted(self.sensors)}"
            )
        e = self.sensors[sensor_key]
        where = f"sensors.{sensor_key}"
        if e.noise is not None or e.covariance is not None or e.sigma is not None:
            return e.to_noise(where)
        parent = sensor_key.rsplit(".", 1)[0] if "." in sensor_key else None
        if parent is None or parent not in self.sensors:
            raise ModelError(
                f"{where}: stores only a bias and has no parent entry {parent!r} to take the "
                "family from"
            )
        base = self.noise_for(parent)
        if not isinstance(e.bias, float):
            raise ModelError(f"{where}.bias: expected a scalar per-anchor bias, got {e.bias!r}")
        d = base.to_dict() if not isinstance(base, Gaussian) else None
        if d is None:
            raise ModelError(f"{where}: per-anchor bias on a vector parent {parent!r}")
        if d["family"] in ("gaussian", "student_t"):
            d["bias"] = e.bias
        elif d["family"] == "gaussian_mixture":
            shift = e.bias - float(base.mean)
            d["bias1"] += shift
            d["bias2"] += shift
        else:
            raise ModelError(
                f"{where}: a per-anchor bias cannot be applied to the {d['family']!r} family"
            )
        return noise_from_dict(d, where=where)

    def range_model_for(self, sensor_key: str) -> RangeModel | None:
        """The range-dependent error model of ``sensor_key`` (None if the entry has none).

        Raises
        ------
        UnknownSensorError
            No entry for ``sensor_key``.
        """
        if sensor_key not in self.sensors:
            raise UnknownSensorError(
                f"sensor_key: {sensor_key!r} is not in the noise model; available keys are "
                f"{sorted(self.sensors)}"
            )
        return self.sensors[sensor_key].range_model
