"""The noise a run uses: config values, then a noise-model file on top, as noise-family objects.

:func:`load_noise_model` reads either form of noise file into a
:class:`~roboloc.calibrate.noisefile.NoiseModel`; :func:`resolve_noise` combines it with the
config's ``[sensor.*]`` tables into a :class:`ResolvedNoise`: one
:mod:`roboloc.models.noise` family per measurement kind and per anchor / pair / beacon, plus
the motion-noise values the file sets. Families stay objects throughout (a bias or sigma
override is :func:`dataclasses.replace` on the family), never tables.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from roboloc.calibrate.noisefile import NoiseModel, SensorNoise
from roboloc.core.belief import Gaussian
from roboloc.errors import ConfigError, DataError
from roboloc.filters.grid import RangeBias
from roboloc.io.log import Log
from roboloc.models.noise import (
    Gaussian1D,
    GaussianMixture2,
    NoiseFamily,
    StudentT,
    noise_from_dict,
)
from roboloc.pipeline.config import (
    _POS,
    ID_TABLE,
    MEASUREMENT_TABLES,
    SENSOR_TABLES,
    RunConfig,
    _leaf,
)

__all__ = [
    "PF_STUDENT_T_KINDS",
    "ResolvedNoise",
    "load_noise_model",
    "median_rate",
    "relocate",
    "resolve_noise",
    "robust_likelihood",
    "shift_family",
    "table_ids",
]


@dataclass(frozen=True)
class ResolvedNoise:
    """Effective per-sensor noise of a run.

    Attributes
    ----------
    family : mapping kind -> noise family
        Default family of each measurement kind (``uwb_range``, ``qr`` ...).
    per_id : mapping kind -> {id: noise family}
        Overrides per anchor / anchor pair (``"A1-A2"``) / beacon.
    motion : mapping
        Motion-noise values set by the noise file (``sigma_rate``, ``accel_sigma``,
        ``accel_bias`` ...), overriding ``[motion]``.
    applied : tuple of str
        The noise-file keys used.
    bias_given : frozenset of str
        The kinds (``uwb_range``, ``uwb_tdoa``, ``imu``) whose biases the noise file gives:
        for UWB a per-anchor / per-pair entry (``uwb_range.A1``) or a range model (the kind's
        own ``[uwb_range]`` entry describes every link alike: its bias becomes the online
        states' prior mean); for the IMU a nonzero bias. A file that sets only sigmas gives
        none, so ``bias.* = "auto"`` keeps the online bias states for that kind.
    scale : mapping kind -> {id: float}
        Range-proportional error per anchor (``uwb_range``) from the noise file's range
        models: the anchor's ranges read ``(1 + scale) d + offset + e``
        (:attr:`roboloc.models.sensors.UwbRange.scale`); absent = 0.
    bias_state_sigma : mapping kind -> (sigma, ids)
        ``uwb_tdoa`` with ``sigma = "auto"``
        (:attr:`~roboloc.pipeline.config.SensorConfig.sigma_with_bias_states`): the sigma of a
        pair measured through a pair-bias state, and the pairs excluded because their sigma is
        given (a per-pair config override or noise-file entry). Absent when the kind's sigma is
        given (a number, a ``noise`` table, a kind-level noise-file entry).
    """

    family: Mapping[str, NoiseFamily]
    per_id: Mapping[str, Mapping[str, NoiseFamily]]
    motion: Mapping[str, Any] = field(default_factory=dict)
    applied: tuple[str, ...] = ()
    scale: Mapping[str, Mapping[str, float]] = field(default_factory=dict)
    bias_given: frozenset[str] = frozenset()
    bias_state_sigma: Mapping[str, tuple[float, frozenset[str]]] = field(default_factory=dict)

    def scale_of(self, kind: str, ident: str) -> float:
        """The range-proportional error of anchor ``ident`` (0 without a range model)."""
        return float(self.scale.get(kind, {}).get(ident, 0.0))

    def of(self, kind: str, ident: str | None = None) -> NoiseFamily:
        """The family of ``kind`` for anchor / pair / beacon ``ident`` (or the kind's own)."""
        if ident is not None and ident in self.per_id.get(kind, {}):
            return self.per_id[kind][ident]
        return self.family[kind]

    def with_bias_state(self, kind: str, ident: str) -> NoiseFamily:
        """The family of ``ident`` when its measurement model carries a bias state: as
        :meth:`of`, with the ``auto`` sigma of :attr:`bias_state_sigma` where it applies."""
        fam = self.of(kind, ident)
        auto = self.bias_state_sigma.get(kind)
        if auto is None or ident in auto[1] or not isinstance(fam, Gaussian1D):
            return fam
        return dataclasses.replace(fam, sigma=auto[0])


def load_noise_model(path: str | Path) -> NoiseModel:
    """A :class:`~roboloc.calibrate.noisefile.NoiseModel` from either form of noise file.

    The calibration form (``version = 1`` and ``[sensors."uwb_range.A1"]`` tables) is read by
    ``NoiseModel.load``; the plain form (``[uwb_range] family/sigma/bias``,
    ``[uwb_range.A1] bias``, ``[imu.accel] sigma``, ``[process] sigma``) is converted.

    Raises
    ------
    ConfigError
        Missing file, invalid TOML, an unknown key or a bad value (naming the file and key).
    """
    p = Path(path)
    try:
        d = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{p}: noise-model file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: invalid TOML: {exc}") from None
    if "version" in d or "sensors" in d:
        return NoiseModel.load(p)
    entries: dict[str, SensorNoise] = {}

    def walk(t: Mapping[str, Any], key: str) -> None:
        fam = {k: v for k, v in t.items() if not isinstance(v, Mapping)}
        subs = {k: v for k, v in t.items() if isinstance(v, Mapping)}
        if fam:
            w = f"{p}: [{key}]"
            kw: dict[str, Any] = {}
            if "family" in fam:
                noise_from_dict(fam, where=w)  # validate here, naming the file
                kw["noise"] = dict(fam)
            else:
                bad = set(fam) - {"sigma", "bias"}
                if bad:
                    raise ConfigError(
                        f"{w}: unknown keys {sorted(bad)}; expected family / sigma / bias"
                    )
                if "sigma" in fam:
                    kw["sigma"] = _leaf(fam["sigma"], ("float", _POS), f"{key}.sigma", str(p))
                if "bias" in fam:
                    b = fam["bias"]
                    kw["bias"] = (
                        tuple(float(x) for x in b)
                        if isinstance(b, list)
                        else _leaf(b, ("float", None), f"{key}.bias", str(p))
                    )
            entries[key] = SensorNoise(**kw)
        for k, v in subs.items():
            walk(v, f"{key}.{k}" if key else k)

    walk(d, "")
    return NoiseModel(sensors=entries)


def _scalar_family(nm: NoiseModel, key: str, where: str) -> NoiseFamily:
    noise = nm.noise_for(key)
    if isinstance(noise, Gaussian):
        raise ConfigError(f"{where}: {key!r} is a vector entry; expected a scalar noise family")
    return noise


def _scalar_sigma_bias(nm: NoiseModel, key: str, where: str) -> tuple[float | None, Any]:
    entry = nm.sensors[key]
    sigma = entry.sigma
    if sigma is None and entry.noise is not None:
        sigma = math.sqrt(float(_scalar_family(nm, key, where).var))
    return sigma, entry.bias


def relocate(fam: NoiseFamily, mean: float, where: str = "bias") -> NoiseFamily:
    """``fam`` with its mean moved to ``mean`` (Gaussian / Student t: the bias; mixture: both
    component means shifted).

    Raises
    ------
    ConfigError
        The family has no location parameter.
    """
    if isinstance(fam, Gaussian1D | StudentT):
        return dataclasses.replace(fam, bias=float(mean))
    if isinstance(fam, GaussianMixture2):
        s = float(mean) - float(fam.mean)
        return dataclasses.replace(fam, bias1=fam.bias1 + s, bias2=fam.bias2 + s)
    raise ConfigError(
        f"{where}: the {fam.family!r} family has no location parameter to set a bias on"
    )


def shift_family(
    base: NoiseFamily, bias: float | None, sigma: float | None, where: str = "sensor"
) -> NoiseFamily:
    """``base`` with its location moved to ``bias`` and (Gaussian) scale set to ``sigma``."""
    out = base
    if sigma is not None:
        if not isinstance(out, Gaussian1D):
            raise ConfigError(
                f"{where}: a sigma override needs the gaussian family; the sensor uses "
                f"{out.family!r} (set its noise table instead)"
            )
        out = dataclasses.replace(out, sigma=float(sigma))
    if bias is not None:
        out = relocate(out, float(bias), where)
    return out


def median_rate(df: pd.DataFrame) -> float:
    """1 / median positive interval of a table's ``t`` column (Hz)."""
    t = df["t"].to_numpy(dtype=np.float64)
    dt = np.diff(t)
    dt = dt[dt > 0]
    if dt.size == 0:
        raise DataError("control table: fewer than two distinct times; cannot infer its rate")
    return float(1.0 / np.median(dt))


def table_ids(log: Log, kind: str) -> list[str]:
    """Anchor ids (uwb_range), pair keys ``a-b`` (uwb_tdoa) or beacon ids (rssi), in order."""
    df = log.tables[kind]
    if kind == "uwb_range":
        return list(dict.fromkeys(df["anchor_id"].astype(str).tolist()))
    if kind == "uwb_tdoa":
        return list(
            dict.fromkeys(
                f"{a}-{b}"
                for a, b in zip(df["anchor_a"].astype(str), df["anchor_b"].astype(str), strict=True)
            )
        )
    if kind == "rssi":
        return list(dict.fromkeys(df["beacon_id"].astype(str).tolist()))
    return []


def _per_id(cfg: RunConfig, kind: str, base: NoiseFamily) -> dict[str, NoiseFamily]:
    return {
        i: shift_family(
            base,
            over.get("bias"),
            over.get("sigma"),
            f"config: key 'sensor.{kind}.{ID_TABLE[kind]}.{i}'",
        )
        for i, over in cfg.sensor[kind].ids.items()
    }


#: Measurement kinds whose Gaussian noise the particle filter runs as the Student t of
#: ``robust = "student_t"`` (:func:`robust_likelihood`). uwb_range: paper_lab, 10 seeds, 0.060
#: -> 0.054 m, NEES in bounds 0.81 -> 0.89; uwb_tdoa as well was worse on it (0.056 m, 0.86),
#: so TDOA keeps the Gaussian (docs/particle.md); re-measured with the PF's pair-bias states,
#: 10 seeds: 0.022 -> 0.027 m, worse on 10 of 10. The 3-D grid: two_floor, 5 seeds, 1.81 ->
#: 0.79 m (docs/grid.md).
PF_STUDENT_T_KINDS = ("uwb_range",)


def robust_likelihood(cfg: RunConfig, noise: ResolvedNoise, dims: int) -> ResolvedNoise:
    """The noise of a particle-filter or 3-D grid run under ``robust = "student_t"``.

    A Gaussian family of a kind in :data:`PF_STUDENT_T_KINDS` (the kind's own and each
    anchor's) becomes the Student t of the same location and scale with ``robust_dof``
    degrees of freedom: the model the Gaussian filters approximate by variational Bayes
    (:class:`~roboloc.filters.robust.StudentT`), here evaluated exactly, and the one the
    run's prior (multilateration) then uses too. For the particle filter in any dimension;
    for the grid in 3-D, where it holds no range biases (``RangeBias.max_dims = 2``; in 2-D
    its marginalised biases need the Gaussian, docs/grid.md). Other families (a noise file's
    Student t or mixture), other kinds, ``robust = "none"`` and the other filters keep
    ``noise``.
    """
    grid_unbiased = cfg.filter == "grid" and int(dims) > RangeBias.max_dims
    if not (cfg.filter == "pf" or grid_unbiased):
        return noise
    family = dict(noise.family)
    per_id = {k: dict(v) for k, v in noise.per_id.items()}
    for kind in PF_STUDENT_T_KINDS:
        sc = cfg.sensor.get(kind)
        if sc is None or sc.robust != "student_t":
            continue
        nu = float(sc.robust_dof)

        def t_of(f: NoiseFamily, nu: float = nu) -> NoiseFamily:
            if not isinstance(f, Gaussian1D):
                return f
            return StudentT(scale=float(f.sigma), nu=nu, bias=float(f.bias))

        if kind in family:
            family[kind] = t_of(family[kind])
        if kind in per_id:
            per_id[kind] = {i: t_of(f) for i, f in per_id[kind].items()}
    return dataclasses.replace(noise, family=family, per_id=per_id)


def resolve_noise(cfg: RunConfig, log: Log, noise_model: NoiseModel | None = None) -> ResolvedNoise:
    """Per-sensor noise families: config values, then ``noise_model`` on top.

    ``noise_model`` defaults to :func:`load_noise_model` (``cfg.noise_file``) when the config
    names one. Keys are applied in sorted order, so a per-anchor entry (``uwb_range.A1``)
    refines its kind's entry (``uwb_range``).

    Raises
    ------
    ConfigError
        A key for a sensor the log does not have, an anchor / pair / beacon not in the log, a
        vector entry where a scalar family is needed, a control key roboloc run does not use.
    """
    family: dict[str, NoiseFamily] = {k: s.noise for k, s in cfg.sensor.items()}
    per_id: dict[str, dict[str, NoiseFamily]] = {
        k: (_per_id(cfg, k, s.noise) if k in ID_TABLE else {}) for k, s in cfg.sensor.items()
    }
    motion: dict[str, Any] = {}
    applied: list[str] = []
    given: set[str] = set()  # ResolvedNoise.bias_given
    scale: dict[str, dict[str, float]] = {}
    # SensorConfig.sigma_with_bias_states: kind -> (sigma, ids whose sigma is given)
    auto: dict[str, tuple[float, set[str]]] = {
        k: (s.sigma_with_bias_states, {i for i, o in s.ids.items() if "sigma" in o})
        for k, s in cfg.sensor.items()
        if s.sigma_with_bias_states is not None
    }
    nm = noise_model
    where = "noise model"
    if nm is None and cfg.noise_file is not None:
        nm = load_noise_model(cfg.noise_file)
        where = str(cfg.noise_file)
    elif cfg.noise_file is not None:
        where = str(cfg.noise_file)
    if nm is None:
        return ResolvedNoise(family, per_id, bias_state_sigma=_frozen(auto))
    tables = set(log.tables)
    anchors = set(log.anchors["anchor_id"].astype(str).tolist())
    for key in sorted(nm.sensors):
        head, _, sub = key.partition(".")
        entry = nm.sensors[key]
        sig: float | None
        if head == "process":
            if entry.covariance is not None:
                sig = math.sqrt(float(np.mean(np.diag(np.asarray(entry.covariance)))))
            else:
                sig, _ = _scalar_sigma_bias(nm, key, where)
            if sig is not None:
                motion["sigma_rate"] = float(sig)
            applied.append(key)
            continue
        if head not in SENSOR_TABLES:
            raise ConfigError(
                f"{where}: sensor key {key!r}: unknown sensor {head!r}; this log's sensor "
                f"tables are {sorted(tables & set(SENSOR_TABLES))}"
            )
        if head not in tables:
            raise ConfigError(
                f"{where}: sensor key {key!r}: the noise model is for a different sensor "
                f"layout; the log has no {head!r} table (it has "
                f"{sorted(tables & set(SENSOR_TABLES))})"
            )
        if head in MEASUREMENT_TABLES:
            if sub:
                ids = table_ids(log, head)
                if sub not in ids:
                    what = {"uwb_range": "anchor", "uwb_tdoa": "anchor pair"}.get(head, "beacon")
                    raise ConfigError(
                        f"{where}: sensor key {key!r}: the noise model is for a different "
                        f"layout; {what} {sub!r} is not in this log (it has {sorted(ids)}; "
                        f"anchors.csv lists {sorted(anchors)})"
                    )
                if head in ("uwb_range", "uwb_tdoa"):
                    given.add(head)  # a per-anchor / per-pair calibration
                if head in auto:
                    auto[head][1].add(sub)
                rm = nm.range_model_for(key) if head == "uwb_range" else None
                if rm is not None:
                    # the selected range model (offset + scale d, its own sigma) replaces the
                    # constant-bias description of the same samples
                    per_id[head][sub] = Gaussian1D(float(rm.sigma), float(rm.offset))
                    if rm.scale != 0.0:
                        scale.setdefault(head, {})[sub] = float(rm.scale)
                else:
                    per_id[head][sub] = _scalar_family(nm, key, where)
            elif head == "qr":
                sig, _ = _scalar_sigma_bias(nm, key, where)
                if sig is not None:
                    family["qr"] = Gaussian1D(float(sig))
            else:
                if head == "uwb_range" and nm.range_model_for(key) is not None:
                    given.add(head)
                if head == "baro":
                    given.add("baro")  # a calibrated barometer: its offset is known
                auto.pop(head, None)  # the file's sigma, for every id
                family[head] = _scalar_family(nm, key, where)
                # keys are sorted, so per-id entries (head.<id>) are applied after this
                per_id[head] = _per_id(cfg, head, family[head])
        else:
            sig, bias = _scalar_sigma_bias(nm, key, where)
            b = np.atleast_1d(np.asarray(bias, dtype=np.float64))
            if head == "imu" and np.any(b != 0.0):
                given.add("imu")
            rate = median_rate(log.tables[head])
            if key == "imu.accel":
                if sig is not None:
                    motion["accel_sigma"] = float(sig)
                motion["accel_bias"] = (float(b[0]), float(b[1] if b.size > 1 else b[0]))
            elif key == "imu.gyro":
                if sig is not None:
                    motion["gyro_sigma"] = float(sig)
                motion["gyro_bias"] = float(b[-1])
            elif key in ("odometry.v", "odometry.omega") and sig is not None:
                name = "sigma_v" if key.endswith(".v") else "sigma_omega"
                motion[name] = float(sig) / math.sqrt(rate)  # per sample -> intensity
            elif key == "wheels" and sig is not None:
                motion["sigma_wheel"] = float(sig) / math.sqrt(rate)
            else:
                raise ConfigError(
                    f"{where}: sensor key {key!r}: not used by roboloc run; control noise keys "
                    "are imu.accel, imu.gyro, odometry.v, odometry.omega, wheels"
                )
        applied.append(key)
    return ResolvedNoise(
        family, per_id, motion, tuple(applied), scale, frozenset(given), _frozen(auto)
    )


def _frozen(
    auto: Mapping[str, tuple[float, set[str]]],
) -> dict[str, tuple[float, frozenset[str]]]:
    return {k: (float(v), frozenset(ids)) for k, (v, ids) in auto.items()}
