"""The resolved model of a run as data: what ``roboloc evaluate`` needs without re-planning.

:func:`model_to_dict` turns the state-space model a run used (motion model, every named sensor
model with its noise family, the control names), its prior and the start ``t0`` / ``u0`` into a
JSON-ready dict of plain values; :func:`model_from_dict` rebuilds equal model objects from it.
Only the model classes listed in :data:`STORABLE` are stored (every class ``roboloc run``
builds); a model with callables (``FunctionMotion``) raises :class:`~roboloc.errors.DataError`.
:func:`save_stream` / :func:`load_stream` store the measurement stream columnar (``.npz``).
Floats go through ``repr`` (JSON), so a round trip is bit-exact.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from roboloc.core.belief import Gaussian
from roboloc.core.model import StateSpaceModel
from roboloc.core.stream import Stream
from roboloc.errors import DataError, RobolocError
from roboloc.models import augment, imu, inertial3d, motion, noise, sensors

__all__ = [
    "MODEL_FORMAT",
    "STORABLE",
    "StoredModel",
    "load_stream",
    "model_from_dict",
    "model_to_dict",
    "read_model",
    "save_stream",
    "write_model",
]

Array = NDArray[np.float64]

MODEL_FORMAT = "roboloc.model/1"
"""Value of ``format`` in a stored model."""

STORABLE: dict[str, type] = {
    c.__name__: c
    for c in (
        motion.ConstantVelocity,
        motion.RandomWalk,
        motion.Unicycle,
        motion.DifferentialDrive,
        motion.ConstantTurnRate,
        imu.InertialPlanar,
        imu.InertialPlanarBias,
        inertial3d.Inertial3D,
        inertial3d.Tdoa3D,
        augment.RangeBiasMotion,
        augment.BiasedRange,
        augment.BiasWalkMotion,
        augment.GaussMarkovBiasMotion,
        augment.BiasedTdoa,
        sensors.UwbRange,
        sensors.UwbTdoa,
        sensors.PositionFix,
        sensors.Rssi,
        sensors.Barometer,
        sensors.Gyro,
        sensors.WheelOdometry,
        noise.Gaussian1D,
        noise.StudentT,
        noise.Nlos,
        noise.GaussianMixture2,
        noise.Dropout,
    )
}
"""Class name -> class of every model and noise family a stored model may hold."""


@dataclass(frozen=True, eq=False)
class StoredModel:
    """A run's model as rebuilt from storage.

    Attributes
    ----------
    model : StateSpaceModel
    prior : Gaussian
        Belief at ``t0`` (or at the first stream time).
    t0 : float or None
    u0 : ndarray or None
        As passed to ``run_filter``.
    """

    model: StateSpaceModel
    prior: Gaussian
    t0: float | None
    u0: Array | None


def _enc(v: Any, where: str) -> Any:
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        name = type(v).__name__
        if STORABLE.get(name) is not type(v):
            raise DataError(
                f"{where}: a {name} cannot be stored as data (storable classes: {sorted(STORABLE)})"
            )
        out: dict[str, Any] = {"type": name}
        for f in dataclasses.fields(v):
            if f.init:
                out[f.name] = _enc(getattr(v, f.name), f"{where}.{f.name}")
        return out
    if isinstance(v, np.ndarray):
        return {"array": v.tolist()}
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, tuple):
        return {"tuple": [_enc(e, where) for e in v]}
    if isinstance(v, list):
        return [_enc(e, where) for e in v]
    if isinstance(v, Mapping):
        return {"map": {str(k): _enc(e, f"{where}.{k}") for k, e in v.items()}}
    if v is None or isinstance(v, bool | int | float | str):
        return v
    raise DataError(f"{where}: a {type(v).__name__} value cannot be stored as data")


def _dec(v: Any, where: str) -> Any:
    if isinstance(v, list):
        return [_dec(e, where) for e in v]
    if not isinstance(v, dict):
        return v
    if "type" in v:
        name = v["type"]
        cls = STORABLE.get(name) if isinstance(name, str) else None
        if cls is None:
            raise DataError(
                f"{where}: unknown model type {name!r}; expected one of {sorted(STORABLE)}"
            )
        kw = {k: _dec(e, f"{where}.{k}") for k, e in v.items() if k != "type"}
        try:
            return cls(**kw)
        except (TypeError, RobolocError) as exc:
            raise DataError(f"{where}: cannot rebuild {name}: {exc}") from None
    if set(v) == {"array"}:
        return np.asarray(v["array"], dtype=np.float64)
    if set(v) == {"tuple"}:
        return tuple(_dec(e, where) for e in v["tuple"])
    if set(v) == {"map"} and isinstance(v["map"], dict):
        return {k: _dec(e, f"{where}.{k}") for k, e in v["map"].items()}
    raise DataError(f"{where}: unexpected table with keys {sorted(v)}")


def model_to_dict(
    model: StateSpaceModel,
    prior: Gaussian,
    *,
    t0: float | None = None,
    u0: Any = None,
) -> dict[str, Any]:
    """The model, prior and start of a run as a JSON-ready dict (see the module docstring).

    Raises
    ------
    DataError
        A model class outside :data:`STORABLE` (naming where it sits).
    """
    return {
        "format": MODEL_FORMAT,
        "motion": _enc(model.motion, "motion"),
        "sensors": {k: _enc(s, f"sensors.{k}") for k, s in model.sensors.items()},
        "controls": sorted(model.controls),
        "prior": {"mean": prior.mean.tolist(), "cov": np.asarray(prior.cov).tolist()},
        "t0": None if t0 is None else float(t0),
        "u0": None if u0 is None else np.asarray(u0, dtype=np.float64).tolist(),
    }


def model_from_dict(d: Mapping[str, Any], where: str = "model") -> StoredModel:
    """Rebuild the model objects stored by :func:`model_to_dict`.

    Raises
    ------
    DataError
        Wrong format, an unknown class, a value a class refuses (naming the key path).
    """
    if not isinstance(d, Mapping) or d.get("format") != MODEL_FORMAT:
        got = d.get("format") if isinstance(d, Mapping) else type(d).__name__
        raise DataError(f"{where}: key 'format': expected {MODEL_FORMAT!r}, got {got!r}")
    for k in ("motion", "sensors", "controls", "prior"):
        if k not in d:
            raise DataError(f"{where}: missing key {k!r}")
    mot = _dec(d["motion"], f"{where}: motion")
    sens = {str(k): _dec(s, f"{where}: sensors.{k}") for k, s in dict(d["sensors"]).items()}
    try:
        model = StateSpaceModel(mot, sens, frozenset(d["controls"]))
        pr = d["prior"]
        prior = Gaussian(np.asarray(pr["mean"], float), np.asarray(pr["cov"], float))
    except (RobolocError, KeyError, TypeError) as exc:
        raise DataError(f"{where}: {exc}") from None
    t0 = d.get("t0")
    u0 = d.get("u0")
    return StoredModel(
        model,
        prior,
        None if t0 is None else float(t0),
        None if u0 is None else np.asarray(u0, dtype=np.float64),
    )


def write_model(spec: Mapping[str, Any], path: str | Path) -> Path:
    """Write a stored-model dict as JSON (floats by ``repr``: bit-exact)."""
    p = Path(path)
    p.write_text(json.dumps(spec, indent=1, allow_nan=True) + "\n", encoding="utf-8")
    return p


def read_model(path: str | Path) -> dict[str, Any]:
    """Read a stored-model JSON file (the dict; :func:`model_from_dict` builds the objects)."""
    p = Path(path)
    if not p.is_file():
        raise DataError(f"{p}: missing file")
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise DataError(f"{p}: invalid JSON: {exc}") from None
    if not isinstance(d, dict):
        raise DataError(f"{p}: expected a JSON object")
    return d


def save_stream(stream: Stream, path: str | Path) -> Path:
    """Store a stream by columns: t (K,), sensor code (K,), names, z padded to (K, m_max)
    (NaN beyond each row's width) and the width of each row."""
    np.savez(
        Path(path),
        t=stream.times,
        sensor=stream.codes,
        names=np.asarray(stream.names, dtype=str),
        width=stream.widths,
        z=stream.values,
    )
    return Path(path)


def load_stream(path: str | Path) -> Stream:
    """Read a stream written by :func:`save_stream`.

    Raises
    ------
    DataError
        Missing file, missing arrays or inconsistent columns (naming the file).
    """
    p = Path(path)
    if not p.is_file():
        raise DataError(f"{p}: missing file")
    try:
        with np.load(p, allow_pickle=False) as f:
            t, code, names, width, z = (f[k] for k in ("t", "sensor", "names", "width", "z"))
        return Stream.from_arrays(
            t, code.astype(np.int64), z, names=[str(n) for n in names.tolist()], width=width
        )
    except (OSError, KeyError, ValueError, RobolocError) as exc:
        raise DataError(f"{p}: not a stored stream: {exc}") from None
