"""Shared helpers of the dataset loaders: locating folders, strict CSV reading, log metadata.

Every loader reports malformed input as a :class:`~roboloc.errors.DataError` that names the
file and the line (line 1 is the first line of the file, so in a file with a header the first
data row is line 2).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from roboloc.errors import DataError, TimeOrderError
from roboloc.io.log import FORMAT_VERSION

__all__ = [
    "ENV_VAR",
    "STANDARD_GRAVITY",
    "DatasetInfo",
    "candidate_roots",
    "check_increasing",
    "drop_repeated_t",
    "ids",
    "locate_folder",
    "log_meta",
    "read_numeric_csv",
]

ENV_VAR = "ROBOLOC_DATASETS"
"""Environment variable naming the folder that holds the dataset folders."""

STANDARD_GRAVITY = 9.80665
"""Standard gravity (m/s^2): the value of one ``g`` (CGPM 1901); ``1 g`` reads as this."""

SI_UNITS = {
    "t": "s",
    "position": "m",
    "angle": "rad",
    "acceleration": "m/s^2",
    "angular_rate": "rad/s",
    "rssi": "dBm",
}


@dataclass(frozen=True)
class DatasetInfo:
    """Registry entry of one recorded dataset.

    Attributes
    ----------
    name : str
        Short registry name (``"tuc_labyrinth"`` ...).
    folder : str
        Folder name under the datasets root (``tuc_labyrinth_uwb_wheel_odometry`` ...).
    title : str
        One-line description.
    sensors : tuple of str
        Sensors recorded (roboloc table names where they map to one).
    ground_truth : str
        What the ground truth is and where it comes from.
    licence : str
        Licence as stated in the dataset README.
    source_repository : str
        Upstream repository (``github.com/owner/name``).
    source_commit : str
        Commit the files were copied from (40 hex digits), as given in the README.
    loader : callable
        The loader function; ``loader(root=None, ...)``.
    returns : str
        ``"Log"`` for time series converted to the roboloc log format, ``"DataFrame"`` for
        calibration tables and fingerprint sets.
    """

    name: str
    folder: str
    title: str
    sensors: tuple[str, ...]
    ground_truth: str
    licence: str
    source_repository: str
    source_commit: str
    loader: Any = field(repr=False, compare=False)
    returns: str = "Log"


def _repo_root() -> Path | None:
    """The source checkout holding this package (an ancestor with ``pyproject.toml``)."""
    here = Path(__file__).resolve()
    for parent in here.parents:
        if (parent / "pyproject.toml").is_file() and (parent / "src" / "roboloc").is_dir():
            return parent
    return None


def candidate_roots(root: str | os.PathLike[str] | None = None) -> list[Path]:
    """Folders searched for the dataset folders, in order.

    Parameters
    ----------
    root : path, optional
        An explicit root; when given it is the only candidate.

    Returns
    -------
    list of Path
        ``[root]`` if ``root`` is given; else ``[$ROBOLOC_DATASETS]`` if that variable is set
        and non-empty; else ``<repo>/../shared/datasets`` (the checkout holding this package),
        ``<cwd>/../shared/datasets``, ``<cwd>/shared/datasets`` and ``<cwd>/datasets`` (where
        ``roboloc datasets fetch`` puts them by default; duplicates removed).
    """
    if root is not None:
        return [Path(root).expanduser()]
    env = os.environ.get(ENV_VAR, "").strip()
    if env:
        return [Path(env).expanduser()]
    out: list[Path] = []
    repo = _repo_root()
    cwd = Path.cwd()
    for cand in (
        repo.parent / "shared" / "datasets" if repo is not None else None,
        cwd.parent / "shared" / "datasets",
        cwd / "shared" / "datasets",
        cwd / "datasets",
    ):
        if cand is None:
            continue
        cand = cand.resolve()
        if cand not in out:
            out.append(cand)
    return out


def locate_folder(folder: str, root: str | os.PathLike[str] | None = None) -> Path:
    """Return the path of dataset folder ``folder``.

    Parameters
    ----------
    folder : str
        Folder name (``"tuc_labyrinth_uwb_wheel_odometry"`` ...).
    root : path, optional
        Folder holding the dataset folders (or the dataset folder itself); see
        :func:`candidate_roots` for the lookup order when omitted.

    Raises
    ------
    DataError
        The folder is in none of the searched places; the message lists them.
    """
    searched: list[Path] = []
    for base in candidate_roots(root):
        for cand in (base / folder, base) if base.name == folder else (base / folder,):
            searched.append(cand)
            if cand.is_dir():
                return cand
    how = (
        "the given root"
        if root is not None
        else (f"${ENV_VAR}" if os.environ.get(ENV_VAR, "").strip() else "the default places")
    )
    raise DataError(
        f"dataset folder {folder!r} not found; searched ({how}): "
        + ", ".join(str(p) for p in searched)
        + f". Pass root=..., or set {ENV_VAR} to the folder holding the dataset folders."
    )


def log_meta(dataset: str, info: dict[str, Any]) -> dict[str, Any]:
    """Metadata of a converted log, complete so that it survives ``write_log`` / ``read_log``.

    Parameters
    ----------
    dataset : str
        Registry name.
    info : dict
        Dataset-specific keys (TOML-serialisable: str, int, float, bool, lists, dicts).
    """
    from roboloc import __version__

    meta: dict[str, Any] = {
        "format_version": FORMAT_VERSION,
        "roboloc_version": __version__,
        "scenario": dataset,
        "dataset": dataset,
        "simulated": False,
    }
    meta.update(info)
    meta["units"] = dict(SI_UNITS)
    return meta


def ids(values: Any) -> np.ndarray:
    """Identifiers as an object array of ``str`` (integers written without a decimal point)."""
    arr = np.asarray(values)
    if arr.dtype.kind == "f":
        if not np.all(np.isfinite(arr)) or not np.all(arr == np.round(arr)):
            raise DataError(f"expected integer ids, got {arr[:5].tolist()}")
        arr = arr.astype(np.int64)
    return np.asarray([str(v) for v in arr.tolist()], dtype=object)


def read_numeric_csv(
    path: Path,
    columns: Sequence[str] | None,
    *,
    n_columns: int | None = None,
    allow_missing: bool | Sequence[str] = False,
    text_columns: Sequence[str | int] = (),
) -> pd.DataFrame:
    """Read a CSV whose cells are numbers, naming the file and line of the first bad cell.

    Parameters
    ----------
    path : Path
        The file.
    columns : sequence of str or None
        The expected header, in order; ``None`` for a file without a header row (columns are
        then numbered 0, 1, ...).
    n_columns : int, optional
        Expected number of columns of a header-less file.
    allow_missing : bool or sequence of str
        Columns (or all, if True) in which empty cells are allowed (read as NaN).
    text_columns : sequence
        Columns kept as text (not converted).

    Returns
    -------
    pandas.DataFrame
        float64 columns (text columns as read).

    Raises
    ------
    DataError
        Unreadable file, wrong header or column count, a non-numeric, infinite or (where not
        allowed) missing cell; the message gives file, line and column.
    """
    if not path.is_file():
        raise DataError(f"{path}: file not found")
    header = 0 if columns is not None else None
    first_line = 2 if columns is not None else 1
    fast = _fast_numeric(path, header, columns, n_columns, allow_missing, text_columns)
    if fast is not None:
        return fast
    try:
        raw = pd.read_csv(
            path,
            header=header,
            dtype=str,
            keep_default_na=False,
            na_filter=False,
            skip_blank_lines=False,
        )
    except pd.errors.EmptyDataError as exc:
        raise DataError(f"{path}: empty file") from exc
    except pd.errors.ParserError as exc:
        raise DataError(f"{path}: malformed CSV: {exc}") from exc
    if columns is not None:
        got = [str(c) for c in raw.columns]
        if got != list(columns):
            raise DataError(f"{path} line 1: expected header {list(columns)}, got {got}")
    elif n_columns is not None and raw.shape[1] != n_columns:
        raise DataError(f"{path} line 1: expected {n_columns} columns, got {raw.shape[1]}")
    allowed = set(raw.columns) if allow_missing is True else set(allow_missing or ())
    out: dict[Any, Any] = {}
    for c in raw.columns:
        text = raw[c].to_numpy(dtype=object)
        if c in text_columns:
            blank = np.flatnonzero([s.strip() == "" for s in text])
            if blank.size:
                i = int(blank[0])
                raise DataError(f"{path} line {i + first_line} column {c!r}: missing value")
            out[c] = text
            continue
        stripped = np.char.strip(text.astype(str))
        empty = stripped == ""
        vals = pd.to_numeric(pd.Series(np.where(empty, "nan", stripped)), errors="coerce")
        v = vals.to_numpy(dtype=np.float64, na_value=np.nan)
        bad = np.isnan(v) & ~empty
        bad |= np.isinf(v)
        if c not in allowed:
            bad |= empty
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            what = "missing value" if empty[i] else f"expected a finite number, got {text[i]!r}"
            raise DataError(f"{path} line {i + first_line} column {c!r}: {what}")
        out[c] = v
    return pd.DataFrame(out, columns=raw.columns)


def _fast_numeric(
    path: Path,
    header: int | None,
    columns: Sequence[str] | None,
    n_columns: int | None,
    allow_missing: bool | Sequence[str],
    text_columns: Sequence[str | int],
) -> pd.DataFrame | None:
    """The C parser's float conversion; ``None`` when any check fails (slow path explains)."""
    try:
        df = pd.read_csv(
            path,
            header=header,
            dtype={c: str for c in text_columns} if text_columns else None,
            skip_blank_lines=False,
            na_values=[""],
            keep_default_na=False,
        )
    except (pd.errors.ParserError, pd.errors.EmptyDataError, ValueError):
        return None
    if columns is not None and [str(c) for c in df.columns] != list(columns):
        return None
    if columns is None and n_columns is not None and df.shape[1] != n_columns:
        return None
    allowed = set(df.columns) if allow_missing is True else set(allow_missing or ())
    out: dict[Any, Any] = {}
    for c in df.columns:
        s = df[c]
        if c in text_columns:
            if s.isna().any():
                return None
            out[c] = s.astype(str).to_numpy(dtype=object)
            continue
        if not pd.api.types.is_numeric_dtype(s.dtype) or pd.api.types.is_bool_dtype(s.dtype):
            return None
        v = s.to_numpy(dtype=np.float64, na_value=np.nan)
        if np.isinf(v).any() or (c not in allowed and np.isnan(v).any()):
            return None
        out[c] = v
    return pd.DataFrame(out, columns=df.columns)


def check_increasing(t: np.ndarray, path: Path, first_line: int, what: str) -> None:
    """Raise :class:`TimeOrderError` at the first sample whose time goes backwards."""
    back = np.flatnonzero(np.diff(t) < 0)
    if back.size:
        i = int(back[0]) + 1
        raise TimeOrderError(
            f"{path} line {i + first_line}: {what} time {t[i]!r} s precedes {t[i - 1]!r} s "
            "(previous row); the file must be time-ordered"
        )


def drop_repeated_t(df: pd.DataFrame, key: Sequence[str] = ()) -> tuple[pd.DataFrame, int]:
    """Drop rows that repeat the ``t`` (and ``key``) of an earlier row; keep the first.

    Returns
    -------
    (pandas.DataFrame, int)
        The frame (index reset) and the number of rows dropped.
    """
    dup = df.duplicated(subset=["t", *key], keep="first").to_numpy()
    n = int(dup.sum())
    if n:
        df = df.loc[~dup]
    return df.reset_index(drop=True), n
