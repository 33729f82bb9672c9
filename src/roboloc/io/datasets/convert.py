"""Recorded datasets -> roboloc log folders (``roboloc convert dataset NAME --out LOG``).

The time-series datasets (TU Chemnitz labyrinth, UTIL flight, LIAS) are loaded by their
loaders (:mod:`roboloc.io.datasets`) into a :class:`~roboloc.io.log.Log` and written with
:func:`~roboloc.io.log.write_log`, so a converted folder runs through ``roboloc run`` like any
log. The others are not trajectories of one moving device and are refused with the reason
(:data:`NOT_CONVERTIBLE`): their loaders return tidy tables for calibration or fingerprinting.
"""

from __future__ import annotations

import inspect
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Literal

from roboloc.errors import ConfigError, DataError
from roboloc.io.log import Log, write_log

__all__ = ["NOT_CONVERTIBLE", "convert_dataset", "dataset_log", "dataset_options"]

NOT_CONVERTIBLE: dict[str, str] = {
    "util_static_tdoa": (
        "static identification tests (two anchors and a tag standing still, one test per "
        "folder): a calibration table, not a trajectory; use roboloc.io.datasets."
        "load_util_static() or roboloc calibrate"
    ),
    "ujiindoorloc_b0f1": (
        "WiFi fingerprints taken at surveyed points by several users and phones, not a time "
        "series of one device (and no access-point positions); use roboloc.io.datasets."
        "load_uji_wifi() / fingerprints_long()"
    ),
    "uci_ble": (
        "BLE scans labelled with grid cells (cells, not metres; beacon positions only on a map "
        "image), not a trajectory; use roboloc.io.datasets.load_uci_ble() / fingerprints_long()"
    ),
}
"""Datasets that have no trajectory-log form, with the reason (shown by ``convert`` / ``info``)."""

ProgressFn = Callable[[int, int], None]


def _info(name: str) -> Any:
    from roboloc.io.datasets import _info as info

    return info(name)


def dataset_options(name: str) -> dict[str, Any]:
    """The loader options of dataset ``name`` and their defaults (``root`` excluded)."""
    info = _info(name)
    sig = inspect.signature(info.loader)
    return {
        p.name: p.default
        for p in sig.parameters.values()
        if p.name != "root" and p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
    }


def _coerce(name: str, key: str, value: Any, default: Any) -> Any:
    if isinstance(value, str) and isinstance(default, int) and not isinstance(default, bool):
        try:
            return int(value)
        except ValueError:
            raise ConfigError(
                f"--option {key}={value}: dataset {name!r} expects an integer for {key!r}"
            ) from None
    return value


def dataset_log(name: str, root: str | os.PathLike[str] | None = None, **options: Any) -> Log:
    """Load a time-series dataset as a log (options are the loader's, e.g. ``session=``).

    Raises
    ------
    DataError
        Unknown dataset, a dataset without a trajectory-log form (the reason is given), or a
        missing dataset folder.
    ConfigError
        An option the loader does not take (the valid ones are listed) or a bad value.
    """
    info = _info(name)
    if info.name in NOT_CONVERTIBLE or info.returns != "Log":
        reason = NOT_CONVERTIBLE.get(info.name, "its loader does not return a log")
        raise DataError(f"dataset {info.name!r}: not convertible to a trajectory log: {reason}")
    allowed = dataset_options(info.name)
    for key in options:
        if key not in allowed:
            raise ConfigError(
                f"--option {key}: dataset {info.name!r} takes options {sorted(allowed)} "
                f"(defaults {allowed})"
            )
    kwargs = {k: _coerce(info.name, k, v, allowed[k]) for k, v in options.items()}
    log: Log = info.loader(root=root, **kwargs)
    return log


def convert_dataset(
    name: str,
    out: str | os.PathLike[str],
    *,
    root: str | os.PathLike[str] | None = None,
    fmt: Literal["csv", "parquet"] = "csv",
    overwrite: bool = False,
    options: Mapping[str, Any] | None = None,
    on_progress: ProgressFn | None = None,
) -> Path:
    """Convert dataset ``name`` into the log folder ``out`` (atomic; ``overwrite`` policy).

    Parameters
    ----------
    name : str
        Registry name (``roboloc datasets list``) or dataset folder name.
    out : path
        Log folder to write.
    root : path, optional
        Folder holding the dataset folders (or the dataset folder itself); default lookup as
        :func:`roboloc.io.datasets.find_dataset`.
    fmt : {"csv", "parquet"}
        Table format.
    overwrite : bool
        Replace an existing ``out``.
    options : mapping, optional
        Loader options (LIAS: ``session``, ``tag``; UTIL flight: ``truth_point``).
    on_progress : callable, optional
        ``on_progress(done, 2)``: after loading and after writing.

    Returns
    -------
    Path
        ``out``.
    """
    target = Path(out)
    if target.exists() and not overwrite:
        raise ConfigError(f"{target}: already exists; pass --overwrite to replace it")
    if on_progress is not None:
        on_progress(0, 2)
    log = dataset_log(name, root, **dict(options or {}))
    if on_progress is not None:
        on_progress(1, 2)
    path = write_log(log, target, fmt, overwrite=overwrite)
    if on_progress is not None:
        on_progress(2, 2)
    return path
