"""``roboloc calibrate {process,imu,uwb}``: the library functions behind the command.

:func:`calibrate_from_cli` reads a campaign (a folder written by :func:`write_campaign` /
:func:`simulate_campaign_to_dir`, or a CSV in the calibration format of
``docs/calibration.md``), runs the protocol analysis of :mod:`roboloc.calibrate.protocols`
(paper Section V), and writes

* ``noise.toml`` -- :class:`~roboloc.calibrate.noisefile.NoiseModel` (atomic), readable by
  ``roboloc run --noise``;
* ``calibration.json`` beside it -- every statistic, interval, test and verdict, the fitted
  relation, the converted model parameters and the advisor's recommendation;
* figures (PNG) when a folder is given.

Input checks are strict (:func:`read_calibration_csv`): missing or non-numeric columns are named,
a NaN is reported with its line, unit suffixes (``_mm``) and implausible magnitudes (a reference
above 100 m) are refused, too-small groups say how many samples are needed. Unreliable
statistics (n < 20 per group, disagreeing tests) are listed under ``warnings`` in the JSON.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import re
import tomllib
from collections.abc import Mapping
from dataclasses import asdict, fields, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from roboloc import __version__
from roboloc.calibrate.advisor import ModelDescription, advise
from roboloc.calibrate.fit import FitReport
from roboloc.calibrate.noisefile import NoiseModel, dumps_toml
from roboloc.calibrate.protocols import (
    REFERENCE_TEXT,
    ImuCalibration,
    ImuTruth,
    ProcessCalibration,
    ProcessTruth,
    UwbCalibration,
    UwbTruth,
    analyse_imu,
    analyse_process,
    analyse_uwb,
    simulate_imu_campaign,
    simulate_process_campaign,
    simulate_scenario_uwb_campaign,
    simulate_static_imu,
    simulate_uwb_campaign,
    to_jsonable,
)
from roboloc.calibrate.rangemodel import (
    MAX_RANGE_M,
    RangeErrorFit,
    describe_reasons,
    reason_counts,
    screen_range_rows,
)
from roboloc.errors import ConfigError, DataError
from roboloc.io.atomic import (
    atomic_directory,
    atomic_write_text,
    check_output_file,
    check_output_folder,
)
from roboloc.io.text import os_error, read_text, utf8_error
from roboloc.models.imu import Imu
from roboloc.rng import spawn
from roboloc.sim.scenario import DEFAULT_REFERENCE_SIGMA
from roboloc.sim.world import Obstacle, World

__all__ = [
    "CAMPAIGN_FORMAT",
    "KINDS",
    "REQUIRED_COLUMNS",
    "calibrate_from_cli",
    "calibrate_table",
    "read_calibration_csv",
    "read_campaign",
    "simulate_campaign_to_dir",
    "validate_table",
    "write_campaign",
]

_log = logging.getLogger(__name__)

Kind = Literal["process", "imu", "uwb"]
KINDS = ("process", "imu", "uwb")
CAMPAIGN_FORMAT = "roboloc.calibration_campaign/1"
JSON_FORMAT = "roboloc.calibration/1"

REQUIRED_COLUMNS: dict[str, tuple[str, ...]] = {
    "process": ("reference", "measured", "speed", "axis"),
    "imu": ("sensor", "reference", "measured", "duration", "rate_hz"),
    "uwb": ("reference", "measured", "anchor_id"),
}
"""Columns each kind needs (see ``docs/calibration.md``)."""

_NUMERIC = (
    "reference", "measured", "speed", "distance", "duration", "rate_hz", "x", "y",
    "anchor_x", "anchor_y", "anchor_z", "reference_sigma", "repetition", "ray", "sample",
)  # fmt: skip
_LABELS = ("axis", "sensor", "anchor_id", "point_id", "reference_system")
_NON_SI = re.compile(r"_(mm|cm|km|deg|degree|degrees|mrad|ms|us|ns|mm_s|cm_s|kmh|km_h)$", re.I)
_MAX_METRES = 100.0
_MAX_RAD = 2.0 * math.pi


def _check_kind(kind: str) -> str:
    if kind not in KINDS:
        raise ConfigError(f"kind: expected one of {list(KINDS)}, got {kind!r}")
    return kind


# --------------------------------------------------------------------------------------------
# input validation
# --------------------------------------------------------------------------------------------


def validate_table(
    df: pd.DataFrame, kind: str, source: str = "<table>"
) -> tuple[pd.DataFrame, list[str]]:
    """Check and normalise a calibration table; return ``(table, warnings)``.

    Lines in messages count the header as line 1 (data row ``i`` is line ``i + 2``).

    Raises
    ------
    DataError
        A missing column (named), a column with a non-SI unit suffix (``reference_mm``), a
        non-numeric value (column, line, value), a NaN / empty cell in a required column (line),
        a reference or measurement above 100 m (metres expected) or an angle above 2 pi rad
        (radians expected), fewer than 8 rows.
    """
    _check_kind(kind)
    warns: list[str] = []
    suffixed = [str(c) for c in df.columns if _NON_SI.search(str(c))]
    if suffixed:
        raise DataError(
            f"{source}: column(s) {suffixed} carry a non-SI unit suffix; the calibration format "
            "expects SI units (m, rad, s, m/s) in columns named without a suffix, e.g. convert "
            "'reference_mm' to metres and name it 'reference'"
        )
    need = REQUIRED_COLUMNS[kind]
    missing = [c for c in need if c not in df.columns]
    if missing:
        raise DataError(
            f"{source}: missing column(s) {missing} for a {kind} calibration; required are "
            f"{list(need)}, the file has {list(map(str, df.columns))}"
        )
    if len(df) < 8:
        raise DataError(
            f"{source}: {len(df)} data rows; a calibration needs at least 8 samples per group "
            "(>= 20 for reliable statistics)"
        )
    out = df.copy()
    for c in _NUMERIC:
        if c not in out.columns:
            continue
        raw = out[c]
        num = pd.to_numeric(raw, errors="coerce")
        bad = num.isna() & raw.notna() & (raw.astype(str).str.strip() != "")
        if bad.any():
            i = int(np.flatnonzero(bad.to_numpy())[0])
            raise DataError(
                f"{source}: column {c!r} must be numeric; line {i + 2} has {raw.iloc[i]!r}"
            )
        tolerated = kind == "uwb" and c in ("reference", "measured")  # screened as outliers
        if num.isna().any() and not tolerated and (c in need or c in ("distance", "x", "y")):
            i = int(np.flatnonzero(num.isna().to_numpy())[0])
            raise DataError(
                f"{source}: column {c!r} has a NaN / empty value at line {i + 2} (data row "
                f"{i + 1}); drop or fill that row explicitly"
            )
        out[c] = num.astype(float)
    for c in _LABELS:
        if c in out.columns:
            if out[c].isna().any():
                i = int(np.flatnonzero(out[c].isna().to_numpy())[0])
                raise DataError(f"{source}: column {c!r} is empty at line {i + 2}")
            if c != "point_id":
                out[c] = out[c].astype(str).str.strip()
    usable = np.ones(len(out), dtype=bool)
    if kind == "uwb":
        usable = _uwb_rows(out, source, warns)
    for c in ("reference", "measured"):
        v = out[c].to_numpy(float)
        if kind != "uwb" and not np.all(np.isfinite(v)):
            i = int(np.flatnonzero(~np.isfinite(v))[0])
            raise DataError(f"{source}: column {c!r} is not finite at line {i + 2}")
    err = (out["measured"].to_numpy(float) - out["reference"].to_numpy(float))[usable]
    scale = max(float(np.max(np.abs(out["reference"].to_numpy(float)[usable]))), 1.0)
    if float(np.ptp(err)) <= 1e-12 * scale:
        raise DataError(
            f"{source}: all {err.size} errors measured - reference equal {float(err[0]):.6g} "
            "(up to rounding): constant data has no spread, so sigma and the normality tests "
            "are undefined (a copied column or a quantised sensor?)"
        )
    lengths = np.ones(len(out), dtype=bool) if kind != "uwb" else np.zeros(len(out), dtype=bool)
    if kind == "imu":
        lengths = (out["sensor"] == "accel").to_numpy()
        bad_s = sorted(set(out["sensor"]) - {"accel", "gyro"})
        if bad_s:
            raise DataError(f"{source}: column 'sensor' must be 'accel' or 'gyro', got {bad_s}")
        ang = out.loc[~lengths, ["reference", "measured"]].abs().to_numpy()
        if ang.size and float(ang.max()) > _MAX_RAD:
            r = int(np.flatnonzero(~lengths)[int(np.argmax(ang.max(axis=1)))])
            raise DataError(
                f"{source}: gyro angle {float(ang.max()):.4g} at line {r + 2} exceeds 2 pi: the "
                "format expects radians (degrees?)"
            )
        if (out["rate_hz"] <= 0).any() or (out["duration"] <= 0).any():
            raise DataError(f"{source}: 'rate_hz' and 'duration' must be > 0")
    for c in ("reference", "measured"):
        v = np.abs(out.loc[lengths, c].to_numpy(float))
        if v.size and float(v.max()) > _MAX_METRES:
            r = int(np.flatnonzero(lengths)[int(np.argmax(v))])
            raise DataError(
                f"{source}: column {c!r} has {float(v.max()):.6g} at line {r + 2}; above "
                f"{_MAX_METRES:g} m for an indoor calibration: mixed units (millimetres?); the "
                "format expects metres"
            )
    if kind == "process":
        fast = out["speed"] > 5.0
        if fast.any():
            raise DataError(
                f"{source}: speed {float(out['speed'].max()):g} at line "
                f"{int(np.argmax(fast.to_numpy())) + 2} is above 5 m/s: the format expects m/s "
                "(km/h or mm/s?)"
            )
        if (out["speed"] <= 0).any():
            raise DataError(f"{source}: column 'speed' must be > 0 m/s")
    return out, warns


def _uwb_rows(out: pd.DataFrame, source: str, warns: list[str]) -> NDArray[np.bool_]:
    """UWB rows that can be ranges; refuse the table when its bulk cannot (mixed units).

    Rows with a NaN, a value <= 0 m or above 100 m are kept in the table: ``analyse_uwb``
    excludes them with a reason each (and gross errors too). Only when more than half the rows
    are unusable is the file refused, naming the first offending line.
    """
    ref = out["reference"].to_numpy(float)
    mea = out["measured"].to_numpy(float)
    reasons = screen_range_rows(ref, mea)
    bad = reasons != ""
    n = reasons.size
    if bad.mean() > 0.5:
        counts = reason_counts(reasons)
        top = max(counts, key=lambda k: counts[k])
        i = int(np.flatnonzero(reasons == top)[0])
        col = "reference"
        more = f"{int(bad.sum())} of {n} rows are unusable ({describe_reasons(counts)})"
        if top == "nan":
            col = "reference" if not math.isfinite(ref[i]) else "measured"
            raise DataError(
                f"{source}: column {col!r} has a NaN / empty value at line {i + 2} (data row "
                f"{i + 1}); {more}: the file's bulk is not usable"
            )
        if top == "above_max":
            col = "reference" if ref[i] > MAX_RANGE_M else "measured"
            v = ref[i] if col == "reference" else mea[i]
            raise DataError(
                f"{source}: column {col!r} has {float(v):.6g} at line {i + 2}; {more}: above "
                f"{_MAX_METRES:g} m for an indoor calibration: mixed units (millimetres?); the "
                "format expects metres"
            )
        col = "reference" if ref[i] <= 0 else "measured"
        raise DataError(
            f"{source}: a range {col!r} must be > 0 m; line {i + 2} has "
            f"{float(ref[i] if col == 'reference' else mea[i]):.6g} and {more}"
        )
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        warns.append(
            f"{source}: {int(bad.sum())} of {n} rows are not plausible ranges and are excluded "
            f"({describe_reasons(reason_counts(reasons))}; first at line {i + 2}); see "
            "calibration.json: outliers"
        )
    return ~bad


def read_calibration_csv(path: str | Path, kind: str) -> tuple[pd.DataFrame, list[str]]:
    """Read and validate a calibration CSV (:func:`validate_table`)."""
    p = Path(path)
    if not p.is_file():
        raise DataError(f"{p}: calibration CSV not found")
    try:
        df = pd.read_csv(p, dtype=str, keep_default_na=True, skipinitialspace=True)
    except UnicodeDecodeError:
        raise (utf8_error(p) or DataError(f"{p}: not UTF-8 text")) from None
    except OSError as exc:
        raise os_error(p, exc, "read") from None
    except (pd.errors.ParserError, pd.errors.EmptyDataError) as exc:
        raise DataError(f"{p}: not a readable CSV: {exc}") from None
    df.columns = [str(c).strip() for c in df.columns]
    return validate_table(df, kind, str(p))


# --------------------------------------------------------------------------------------------
# campaign folders
# --------------------------------------------------------------------------------------------


def _truth_dict(kind: str, truth: Any) -> dict[str, Any]:
    if kind == "process":
        return asdict(truth)
    if kind == "imu":
        d = {f.name: getattr(truth, f.name) for f in fields(truth) if f.name != "imu"}
        d["imu"] = {f.name: getattr(truth.imu, f.name) for f in fields(truth.imu)}
        out: dict[str, Any] = to_jsonable(d)
        return out
    w: World = truth.world
    return to_jsonable(
        {
            "anchor_bias": dict(truth.anchor_bias),
            "anchor_scale": dict(truth.anchor_scale),
            "anchor_sigma": dict(truth.anchor_sigma),
            "sigma": truth.sigma,
            "tag_height": truth.tag_height,
            "nlos_extra_mean": truth.nlos_extra_mean,
            "reference_sigma": truth.reference_sigma,
            "world": w.name,
            "obstacles": [
                {
                    "kind": o.kind,
                    "a": o.a.tolist(),
                    "b": o.b.tolist(),
                    "nlos_bias": o.nlos_bias,
                    "material": o.material,
                    "name": o.name,
                }
                for o in w.obstacles
            ],
        }
    )


def _truth_from(kind: str, truth: Any) -> Any:
    """A truth object from None, the object itself or a dict of its fields."""
    cls = {"process": ProcessTruth, "imu": ImuTruth, "uwb": UwbTruth}[kind]
    if truth is None:
        return cls()
    if isinstance(truth, cls):
        return truth
    if not isinstance(truth, Mapping):
        raise ConfigError(f"truth: expected {cls.__name__} or a table of its fields, got {truth!r}")
    d = dict(truth)
    allowed = {f.name for f in fields(cls)} | ({"obstacles"} if kind == "uwb" else set())
    unknown = sorted(set(d) - allowed)
    if unknown:
        raise ConfigError(f"truth: unknown key(s) {unknown}; allowed are {sorted(allowed)}")
    if kind == "imu" and isinstance(d.get("imu"), Mapping):
        kw: dict[str, Any] = {
            k: tuple(v) if isinstance(v, list) else v for k, v in d["imu"].items()
        }
        d["imu"] = Imu(**kw)
    if kind == "uwb":
        obs = d.pop("obstacles", [])
        world = World.paper_lab()
        items = []
        for o in obs:
            if o.get("kind", "box") == "box":
                items.append(
                    Obstacle.box(o["a"], o["b"], nlos_bias=o.get("nlos_bias", 0.0),
                                 material=o.get("material", "generic"), name=o.get("name", ""))
                )  # fmt: skip
            else:
                items.append(
                    Obstacle.wall(o["a"], o["b"], nlos_bias=o.get("nlos_bias", 0.0),
                                  material=o.get("material", "generic"), name=o.get("name", ""))
                )  # fmt: skip
        d.pop("world", None)
        d["world"] = world.with_items(obstacles=items) if items else world
    return cls(**d)


def write_campaign(
    out: str | Path,
    kind: str,
    table: pd.DataFrame,
    *,
    meta: Mapping[str, Any] | None = None,
    static: pd.DataFrame | None = None,
    overwrite: bool = False,
) -> Path:
    """Write a campaign folder atomically: ``campaign.toml`` + ``data.csv`` (+ ``static.csv``).

    Parameters
    ----------
    out : str or Path
        Folder to create (refused if it exists unless ``overwrite``).
    kind : {"process", "imu", "uwb"}
    table : pandas.DataFrame
        The campaign in the calibration CSV format.
    meta : mapping, optional
        Extra keys for ``campaign.toml`` (``seed``, ``truth``, ``params``, ``reference_sigma``).
    static : pandas.DataFrame, optional
        IMU static record (``t, ax .. gz``) for the Allan deviation.
    """
    _check_kind(kind)
    validate_table(table, kind, "table")
    doc: dict[str, Any] = {"format": CAMPAIGN_FORMAT, "kind": kind, "roboloc_version": __version__}
    doc.update(to_jsonable(dict(meta or {})))
    doc["files"] = {"data": "data.csv", **({"static": "static.csv"} if static is not None else {})}
    text = dumps_toml(_drop_none(doc))
    with atomic_directory(out, overwrite=overwrite) as tmp:
        (tmp / "campaign.toml").write_text(text, encoding="utf-8")
        table.to_csv(tmp / "data.csv", index=False, float_format="%.17g")
        if static is not None:
            static.to_csv(tmp / "static.csv", index=False, float_format="%.17g")
    return Path(out)


def _drop_none(d: Any) -> Any:
    if isinstance(d, Mapping):
        return {k: _drop_none(v) for k, v in d.items() if v is not None}
    if isinstance(d, list):
        return [_drop_none(v) for v in d if v is not None]
    return d


def read_campaign(
    path: str | Path,
) -> tuple[str, pd.DataFrame, dict[str, Any], pd.DataFrame | None]:
    """Read a campaign folder: ``(kind, table, campaign.toml dict, static record or None)``."""
    p = Path(path)
    ct = p / "campaign.toml"
    if not ct.is_file():
        raise DataError(
            f"{p}: not a campaign folder (no campaign.toml); give a folder written by "
            "write_campaign / simulate_campaign_to_dir or a calibration CSV"
        )
    try:
        meta = tomllib.loads(read_text(ct))
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{ct}: invalid TOML: {exc}") from None
    if meta.get("format") != CAMPAIGN_FORMAT:
        raise ConfigError(f"{ct}: format: expected {CAMPAIGN_FORMAT!r}, got {meta.get('format')!r}")
    kind = _check_kind(str(meta.get("kind")))
    table, _ = read_calibration_csv(p / meta.get("files", {}).get("data", "data.csv"), kind)
    if meta.get("simulated") is True:
        camp = meta.get("campaign")
        if not isinstance(camp, Mapping):  # not recorded: the simulated protocol of its kind
            prm = meta.get("params", {})
            camp = {"simulated": True, "protocol": f"{kind}_grid" if kind == "uwb" else kind}
            camp.update({k: prm[k] for k in ("nx", "ny", "n_per_point") if k in prm})
        table.attrs["roboloc_campaign"] = dict(camp)
    static = None
    sname = meta.get("files", {}).get("static")
    if sname:
        sp = p / sname
        if not sp.is_file():
            raise DataError(f"{sp}: listed in campaign.toml but missing")
        try:
            static = pd.read_csv(sp)
        except UnicodeDecodeError:
            raise (utf8_error(sp) or DataError(f"{sp}: not UTF-8 text")) from None
        except OSError as exc:
            raise os_error(sp, exc, "read") from None
        except (pd.errors.ParserError, pd.errors.EmptyDataError) as exc:
            raise DataError(f"{sp}: not a readable CSV: {exc}") from None
    return kind, table, meta, static


def simulate_campaign_to_dir(
    kind: str, out: str | Path, seed: int, *, overwrite: bool = False, **params: Any
) -> Path:
    """Simulate a Section V campaign and write it as a campaign folder.

    Parameters
    ----------
    kind : {"process", "imu", "uwb"}
    out : str or Path
        Folder to create.
    seed : int
        Random seed (>= 0).
    overwrite : bool
        Replace an existing folder.
    **params
        ``process``: ``speeds``, ``repetitions``, ``duration``, ``distances``, ``accel``,
        ``truth`` (:class:`ProcessTruth` or a dict of its fields). ``imu``: ``repetitions``,
        ``truth`` (:class:`ImuTruth` or a dict; ``imu`` as a dict of :class:`Imu` fields),
        ``static_duration`` (s, 0 = no static record; default 600). ``uwb``: ``nx``, ``ny``,
        ``n_per_point``, ``truth`` (:class:`UwbTruth` or a dict; ``obstacles`` as a list of
        ``{kind, a, b, nlos_bias, material}``) or ``scenario`` (a scenario TOML file or
        :class:`~roboloc.sim.scenario.Scenario`: the grid protocol with that scenario's
        anchors, room, tag height, reference sigma and UWB noise / NLOS, so that
        calibrate -> run uses the same set-up; :func:`simulate_scenario_uwb_campaign`).
    """
    _check_kind(kind)
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ConfigError(f"seed: expected an int >= 0, got {seed!r}")
    p = dict(params)
    scenario = p.pop("scenario", None)
    if scenario is not None and kind != "uwb":
        raise ConfigError(f"scenario: only the uwb campaign has a scenario set-up, not {kind!r}")
    if scenario is not None and "truth" in p:
        raise ConfigError("scenario: give either a scenario or a truth, not both")
    truth = _truth_from(kind, p.pop("truth", None))
    static = None
    if kind == "process":
        table = simulate_process_campaign(truth=truth, seed=int(seed), **p)
    elif kind == "imu":
        sdur = float(p.pop("static_duration", 600.0))
        g_runs, g_static = spawn(int(seed), 2)
        table = simulate_imu_campaign(truth=truth, seed=g_runs, **p)
        if sdur > 0:
            static = simulate_static_imu(sdur, imu=truth.imu, seed=g_static)
    elif scenario is not None:
        table = simulate_scenario_uwb_campaign(scenario, seed=int(seed), **p)
    else:
        table = simulate_uwb_campaign(truth=truth, seed=int(seed), **p)
    meta = {
        "seed": int(seed),
        "simulated": True,
        "reference_sigma": float(
            table.attrs.get("roboloc_campaign", {}).get("reference_sigma", truth.reference_sigma)
        ),
        "params": p,
        "truth": _truth_dict(kind, truth) if scenario is None else None,
        "scenario": (
            table.attrs["roboloc_campaign"].get("scenario_file")
            or table.attrs["roboloc_campaign"].get("scenario")
            if scenario is not None
            else None
        ),
        "campaign": to_jsonable(table.attrs.get("roboloc_campaign", {})) or None,
    }
    return write_campaign(out, kind, table, meta=meta, static=static, overwrite=overwrite)


# --------------------------------------------------------------------------------------------
# calibration
# --------------------------------------------------------------------------------------------


def _fit_json(fr: FitReport | None) -> Any:
    if fr is None:
        return None
    return {
        "name": fr.name,
        "n": fr.n,
        "selected_bic": fr.selected_bic,
        "selected_aic": fr.selected_aic,
        "delta_bic": to_jsonable(fr.delta_bic()),
        "warnings": list(fr.warnings),
        "fits": {
            k: {
                "params": to_jsonable(f.params),
                "stderr": to_jsonable(f.stderr),
                "ci": to_jsonable(f.ci()),
                "loglik": to_jsonable(f.loglik),
                "aic": to_jsonable(f.aic),
                "bic": to_jsonable(f.bic),
                "k": f.k,
                "converged": f.converged,
                "note": f.note,
            }
            for k, f in fr.fits.items()
        },
    }


def _report(kind: str, calib: Any) -> dict[str, Any]:
    if kind == "process":
        c: ProcessCalibration = calib
        return {
            "statistics": {
                "merged": to_jsonable(c.merged),
                "per_group": to_jsonable(c.per_group),
                "groups": to_jsonable(c.groups.to_dict(orient="records")),
            },
            "fits": {k: _fit_json(v) for k, v in c.fits.items()},
            "relation": {
                "candidates": to_jsonable(c.relations),
                "selected": c.selected,
                "criterion": "AIC (Gamma likelihood of the group variances)",
                "bias": to_jsonable(c.bias_relation),
            },
            "parameters": {
                "v_ref": c.v_ref,
                "dt_ref": c.dt_ref,
                **to_jsonable(c.q),
                "assumptions": list(c.assumptions),
            },
        }
    if kind == "imu":
        i: ImuCalibration = calib
        imu = i.imu()
        ip = i.inertial_planar()
        return {
            "statistics": to_jsonable(i.stats),
            "per_ray": to_jsonable(i.per_ray.to_dict(orient="records")),
            "fits": {k: _fit_json(v) for k, v in i.fits.items()},
            "parameters": {
                "accel_bias": to_jsonable(i.accel_bias),
                "accel_bias_ci": to_jsonable(i.accel_bias_ci),
                "accel_sigma": i.accel_sigma,
                "accel_sigma_ci": to_jsonable(i.accel_sigma_ci),
                "gyro_bias": i.gyro_bias,
                "gyro_bias_ci": to_jsonable(i.gyro_bias_ci),
                "gyro_scale_error": to_jsonable(i.gyro_scale_error),
                "gyro_scale_error_ci": to_jsonable(i.gyro_scale_error_ci),
                "gyro_sigma": i.gyro_sigma,
                "gyro_sigma_ci": to_jsonable(i.gyro_sigma_ci),
                "rate_hz": i.rate_hz,
                "imu": to_jsonable({f.name: getattr(imu, f.name) for f in fields(imu)}),
                "inertial_planar": to_jsonable(
                    {
                        "accel_sigma": ip.accel_sigma,
                        "gyro_sigma": ip.gyro_sigma,
                        "rate_hz": ip.rate_hz,
                    }
                ),
            },
            "allan": to_jsonable(i.allan),
        }
    u: UwbCalibration = calib
    res = u.residual
    return {
        "statistics": {
            "pooled": to_jsonable(u.pooled),
            "per_anchor": to_jsonable(u.per_anchor),
            "residual": to_jsonable(res),
            "residual_mean_zero": bool(res.mean_ci_t.contains(0.0)),
            "residual_range_model": to_jsonable(u.residual_range),
            "spatial": to_jsonable(u.spatial.to_dict(orient="records")),
            "per_point_anchor": to_jsonable(u.per_point_anchor.to_dict(orient="records")),
            "per_distance_bin": to_jsonable(u.per_bin.to_dict(orient="records")),
        },
        "outliers": to_jsonable(u.outliers),
        "nlos": to_jsonable(u.nlos),
        "range_models": {a: _range_json(f) for a, f in u.range_fits.items()},
        "fits": {"pooled": _fit_json(u.pooled_fit), "residual": _fit_json(u.residual_fit)},
        "parameters": {
            "anchor_bias": {a: s.mean for a, s in u.per_anchor.items()},
            "anchor_bias_ci": {a: list(s.mean_ci_t.as_tuple()) for a, s in u.per_anchor.items()},
            "anchor_sigma": {a: s.std for a, s in u.per_anchor.items()},
            "anchor_sigma_ci": {a: list(s.std_ci_chi2.as_tuple()) for a, s in u.per_anchor.items()},
            "range_model": {
                a: to_jsonable(
                    {
                        "selected": f.selected,
                        "offset": f.best.offset,
                        "scale": f.best.scale,
                        "sigma": f.best.sigma,
                    }
                )
                for a, f in u.range_fits.items()
            },
            "sigma": res.std,
            "sigma_ci": list(res.std_ci_chi2.as_tuple()),
        },
    }


def _range_json(f: RangeErrorFit) -> dict[str, Any]:
    out: dict[str, Any] = to_jsonable(
        {
            "selected": f.selected,
            "criterion": f.criterion,
            "n": f.n,
            "n_eff": f.n_eff,
            "rho1": f.rho1,
            "d_min": f.d_min,
            "d_max": f.d_max,
            "confidence": f.confidence,
            "aic": f.criteria("aic"),
            "bic": f.criteria("bic"),
            "notes": list(f.notes),
            "fits": {
                m: {
                    "offset": x.offset,
                    "offset_ci": x.offset_ci,
                    "scale": x.scale,
                    "scale_ci": x.scale_ci,
                    "sigma": x.sigma,
                    "sigma_ci": x.sigma_ci,
                    "loglik": x.loglik,
                    "k": x.k,
                    "aic": x.aic,
                    "bic": x.bic,
                }
                for m, x in f.fits.items()
            },
        }
    )
    return out


_MODEL_DESC = {
    # process: the linear motion models (PaperScalar / RandomWalk / ConstantVelocity)
    "process": ModelDescription(linear=True, state_dim=2),
    # IMU: InertialPlanar (x, y, vx, vy, yaw), non-linear in the yaw
    "imu": ModelDescription(linear=False, state_dim=5),
    # UWB ranges with a constant-velocity state (x, y, vx, vy)
    "uwb": ModelDescription(linear=False, state_dim=4),
}


def calibrate_table(
    kind: str,
    table: pd.DataFrame,
    *,
    static: pd.DataFrame | None = None,
    reference_sigma: float = DEFAULT_REFERENCE_SIGMA,
    seed: int = 0,
    n_boot: int = 500,
    data_source: str = "",
    reference: str | None = None,
    data_sha256: str = "",
) -> tuple[Any, NoiseModel, dict[str, Any]]:
    """Analyse a validated campaign table: ``(calibration, noise model, report dict)``.

    ``data_source``, ``reference`` (the reference system; default: the paper's laser meter for
    a simulated campaign, i.e. a table whose ``attrs["roboloc_campaign"]["simulated"]`` is
    true, else ``"unspecified"``) and ``data_sha256`` are the provenance the noise model
    states.
    """
    _check_kind(kind)
    simulated = bool(table.attrs.get("roboloc_campaign", {}).get("simulated"))
    if kind == "process":
        calib: Any = analyse_process(
            table, reference_sigma=reference_sigma, seed=seed, n_boot=n_boot
        )
    elif kind == "imu":
        calib = analyse_imu(
            table, static=static, reference_sigma=reference_sigma, seed=seed, n_boot=n_boot
        )
    else:
        calib = analyse_uwb(table, seed=seed, n_boot=n_boot)
    if kind == "uwb":
        nm = calib.noise_model(data_source, reference=reference, data_sha256=data_sha256)
    else:
        nm = calib.noise_model(data_source=data_source)
        ref = reference or (f"simulated {REFERENCE_TEXT}" if simulated else "unspecified")
        nm = replace(nm, reference=ref, data_sha256=data_sha256)
    rep = _report(kind, calib)
    adv = advise(nm, _MODEL_DESC[kind])
    rep["advice"] = {
        "technique": adv.technique,
        "name": adv.name,
        "model_description": to_jsonable(_MODEL_DESC[kind]),
        **{
            k: to_jsonable(getattr(adv, k))
            for k in ("alternatives", "scores", "reasons", "actions", "findings")
        },
    }
    rep["warnings"] = list(calib.warnings)
    return calib, nm, rep


def calibrate_from_cli(
    kind: str,
    input: str | Path,
    out: str | Path = "noise.toml",
    figures: str | Path | None = None,
    seed: int = 0,
    *,
    n_boot: int = 500,
) -> Path:
    """``roboloc calibrate {process,imu,uwb} INPUT --out noise.toml [--figures DIR] [--seed N]``.

    Parameters
    ----------
    kind : {"process", "imu", "uwb"}
        The protocol (paper Section V-A, V-C, V-D).
    input : str or Path
        A campaign folder (``campaign.toml`` + ``data.csv``) or a calibration CSV.
    out : str or Path
        The noise-model file to write (``NoiseModel.save``, atomic); ``calibration.json`` is
        written in the same folder.
    figures : str or Path, optional
        Folder for the PNG figures.
    seed : int
        Seed of the bootstrap resamples.
    n_boot : int
        Bootstrap resamples per statistic.

    Returns
    -------
    Path
        ``out``.

    Raises
    ------
    ConfigError
        Unknown kind, a campaign folder of another kind, an output folder that does not exist.
    DataError
        Bad input (see :func:`validate_table`).
    """
    _check_kind(kind)
    src = Path(input)
    target = Path(out)
    if not target.parent.is_dir():
        raise ConfigError(f"out: folder {target.parent} does not exist")
    check_output_file(target, what="--out")
    check_output_file(target.parent / "calibration.json", what="--out")
    if figures is not None:
        check_output_folder(Path(figures), what="--figures")
    static = None
    ref_sigma = DEFAULT_REFERENCE_SIGMA
    ref_source = (
        "default (not given in the input): the paper's laser meter, +-1.5 mm read as 3 sigma"
    )
    meta: dict[str, Any] = {}
    ref_system: str | None = None
    ref_system_source = "not given in the input"
    if src.is_dir():
        ckind, table, meta, static = read_campaign(src)
        if ckind != kind:
            raise ConfigError(f"{src}: the campaign is a {ckind!r} campaign, not {kind!r}")
        if "reference_sigma" in meta:
            ref_sigma, ref_source = float(meta["reference_sigma"]), "campaign.toml"
        if isinstance(meta.get("reference_system"), str):
            ref_system, ref_system_source = meta["reference_system"], "campaign.toml"
        hashed = src / meta.get("files", {}).get("data", "data.csv")
        warns: list[str] = []
    elif src.is_file():
        table, warns = read_calibration_csv(src, kind)
        if "reference_sigma" in table.columns:
            vals = table["reference_sigma"].dropna().unique()
            if vals.size != 1:
                raise DataError(
                    f"{src}: column 'reference_sigma' must hold one value, got {vals.tolist()}"
                )
            ref_sigma, ref_source = float(vals[0]), "CSV column reference_sigma"
        hashed = src
    else:
        raise DataError(f"{src}: input not found (expected a campaign folder or a calibration CSV)")
    if "reference_system" in table.columns:
        vals = table["reference_system"].dropna().astype(str).unique()
        if vals.size != 1:
            raise DataError(
                f"{src}: column 'reference_system' must hold one value, got {vals.tolist()}"
            )
        ref_system, ref_system_source = str(vals[0]), "column reference_system"
    simulated = bool(table.attrs.get("roboloc_campaign", {}).get("simulated"))
    if ref_system is None:
        ref_system = f"simulated {REFERENCE_TEXT}" if simulated else "unspecified"
        ref_system_source = "simulated campaign" if simulated else ref_system_source
    sha = hashlib.sha256(hashed.read_bytes()).hexdigest()
    calib, nm, rep = calibrate_table(
        kind, table, static=static, reference_sigma=ref_sigma, seed=seed, n_boot=n_boot,
        data_source=str(src), reference=ref_system, data_sha256=sha,
    )  # fmt: skip
    provenance = {
        "input": str(src),
        "input_name": src.name,
        "sha256": sha,
        "sha256_of": str(hashed),
        "simulated": simulated,
        "reference_system": ref_system,
        "reference_system_source": ref_system_source,
        "protocol": nm.protocol,
    }
    if kind == "uwb":
        u: UwbCalibration = calib
        out_ = u.outliers
        if out_.get("n_excluded"):
            _log.warning(
                "%s: excluded %d of %d rows as outliers (%s); see calibration.json: outliers",
                src, out_["n_excluded"], out_["n_rows"], describe_reasons(out_["by_reason"]),
            )  # fmt: skip
        for a, info in u.nlos.items():
            if info.get("n_flagged"):
                _log.warning(
                    "%s: anchor %s: %d of %d samples flagged NLOS and excluded from its model",
                    src, a, info["n_flagged"], info["n"],
                )  # fmt: skip
    figs: list[str] = []
    if figures is not None:
        from roboloc.calibrate.figures import save_calibration_figures

        anchors = None
        if kind == "uwb" and {"anchor_x", "anchor_y"} <= set(table.columns):
            anchors = (
                table.groupby("anchor_id")[["anchor_x", "anchor_y"]].first()
                .rename(columns={"anchor_x": "x", "anchor_y": "y"}).reset_index()
            )  # fmt: skip
        figs = [
            str(p)
            for p in save_calibration_figures(
                kind, calib, table, figures, anchors=anchors, range_model=True
            )
        ]
    doc = {
        "format": JSON_FORMAT,
        "roboloc_version": __version__,
        "kind": kind,
        "input": str(src),
        "seed": int(seed),
        "n_boot": int(n_boot),
        "n_rows": len(table),
        "noise_file": str(target),
        "reference_sigma": ref_sigma,
        "reference_sigma_source": ref_source,
        "provenance": provenance,
        "campaign": to_jsonable(meta),
        **rep,
        "figures": figs,
    }
    doc["warnings"] = list(dict.fromkeys([*warns, *rep["warnings"]]))
    text = json.dumps(doc, indent=2, allow_nan=False)
    nm = replace(nm, created=pd.Timestamp.now(tz="UTC").isoformat(timespec="seconds"))
    nm.save(target)
    atomic_write_text(target.parent / "calibration.json", text + "\n")
    return target
