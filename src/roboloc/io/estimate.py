"""The estimate folder: what ``roboloc run`` writes, and the TUM trajectory export.

An :class:`Estimate` is the outcome of :func:`roboloc.pipeline.localize`: the filtered state
per epoch with its covariance, the state names and which of them are the position / heading,
every sensor's innovations, NIS and gating decisions, the particle filter's ESS, the run time,
the configuration used, the resolved model as data (motion, sensor models with their noise
families, prior; :mod:`roboloc.io.modelspec`), the measurement stream and the
:class:`~roboloc.core.result.FilterResult` itself. :func:`write_estimate` stores it as a folder
(``estimate.csv``, ``innovations_*.csv``, ``ess.csv``, ``result.npz``, ``model.json``,
``stream.npz``, ``run.toml``, ``trajectory.tum``; format in ``docs/run.md``)
atomically through :func:`~roboloc.io.atomic.atomic_directory`; :func:`read_estimate` reads it
back and validates it (:class:`~roboloc.errors.DataError` naming the file and row).
Floats are written column by column (Arrow's CSV writer) in their shortest round-trip text, so
a read-back is bit-exact.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import logging
import math
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from roboloc.core.result import FilterResult, SensorTrace
from roboloc.core.stream import Stream
from roboloc.errors import DataError
from roboloc.io.atomic import atomic_directory
from roboloc.io.log import read_numeric_csv
from roboloc.io.modelspec import load_stream, read_model, save_stream, write_model
from roboloc.io.toml_write import dumps as toml_dumps

__all__ = [
    "ESTIMATE_FORMAT",
    "Estimate",
    "innovation_filename",
    "read_estimate",
    "read_tum",
    "tum_rows",
    "write_estimate",
    "write_tum",
]

logger = logging.getLogger(__name__)

Array = NDArray[np.float64]

ESTIMATE_FORMAT = "roboloc.estimate/1"
"""Value of ``run.toml: format`` written by :func:`write_estimate`."""

_SAFE = re.compile(r"[^A-Za-z0-9_.-]")


@dataclass(frozen=True, eq=False)
class Estimate:
    """A localization run: filtered states, covariances, innovations and provenance.

    Attributes
    ----------
    t : ndarray (T,)
        Epoch times (s), one row per distinct measurement time of the stream.
    mean : ndarray (T, n)
        Filtered (posterior) state mean at each epoch, SI units (m, m/s, rad).
    cov : ndarray (T, n, n)
        Its covariance.
    state_names : tuple of str
        Name of each state entry (``x``, ``y``, ``z``, ``vx``, ``yaw``, ``b_A1`` ...).
    position_columns : tuple of int
        State indices of the position (x, y[, z]).
    yaw_column : int or None
        State index of the heading (rad), if the state has one.
    traces : mapping sensor -> SensorTrace
        Every update of each sensor model (``uwb_range/A1``, ``qr`` ...): time, innovation
        (K, m), S, NIS, log-likelihood and the gate's decision ``accepted``.
    n_skipped : dict sensor -> int
        Measurements skipped because they contained NaN (``on_nan = "skip"``).
    ess : ndarray (T,) or None
        Effective sample size per epoch (particle filter), else None.
    runtime_s : float
        Wall time of the filter loop (s).
    config : dict
        The configuration used (:meth:`roboloc.pipeline.RunConfig.to_dict`).
    resolved : dict
        What ``auto`` settings resolved to (motion model, sensors, prior, noise-model keys,
        backend and why).
    result : FilterResult
        The run loop's full output (predicted moments, cross covariances ...).
    model : dict or None
        The resolved model as data (:func:`roboloc.io.modelspec.model_to_dict`): what
        evaluation rebuilds the model from, without the config or the noise file.
    stream : Stream or None
        The measurements the filter processed.
    """

    t: Array
    mean: Array
    cov: Array
    state_names: tuple[str, ...]
    position_columns: tuple[int, ...]
    yaw_column: int | None
    traces: Mapping[str, SensorTrace]
    n_skipped: dict[str, int]
    ess: Array | None
    runtime_s: float
    config: dict[str, Any]
    resolved: dict[str, Any]
    result: FilterResult = field(repr=False)
    model: dict[str, Any] | None = field(default=None, repr=False)
    stream: Stream | None = field(default=None, repr=False)

    @property
    def position(self) -> Array:
        """Estimated position (T, dims) (m)."""
        return np.asarray(self.mean[:, list(self.position_columns)])

    @property
    def position_cov(self) -> Array:
        """Position covariance (T, dims, dims) (m^2)."""
        idx = list(self.position_columns)
        return np.asarray(self.cov[:, idx][:, :, idx])

    @property
    def yaw(self) -> Array | None:
        """Estimated heading (T,) (rad), or None without a yaw state."""
        return None if self.yaw_column is None else np.asarray(self.mean[:, self.yaw_column])

    @property
    def innovations(self) -> dict[str, Array]:
        """Innovation z - E[z | D_{k-1}] per sensor, (K, m)."""
        return {k: v.innovation for k, v in self.traces.items()}

    @property
    def nis(self) -> dict[str, Array]:
        """Normalised innovation squared per sensor, (K,)."""
        return {k: v.nis for k, v in self.traces.items()}

    @property
    def accepted(self) -> dict[str, NDArray[np.bool_]]:
        """Gate decisions per sensor, (K,) bool (False = rejected)."""
        return {k: v.accepted for k, v in self.traces.items()}

    @property
    def n_gated(self) -> dict[str, int]:
        """Number of measurements the chi-square gate rejected, per sensor."""
        return {k: v.n_gated for k, v in self.traces.items()}


_MAX_EVENT_LINES = 20  # run.toml lists the first events; result.npz holds every one


def _event_counts(result: FilterResult) -> dict[str, int]:
    counts: dict[str, int] = {}
    for e in getattr(result, "events", ()):
        counts[e.kind] = counts.get(e.kind, 0) + 1
    return counts


def _final_position_sd(estimate: Estimate) -> float:
    """sqrt(trace) of the last epoch's position covariance, m (NaN for an empty run)."""
    if estimate.t.shape[0] == 0 or not estimate.position_columns:
        return float("nan")
    idx = list(estimate.position_columns)
    last = np.asarray(estimate.cov[-1][np.ix_(idx, idx)])
    return float(np.sqrt(max(float(np.trace(last)), 0.0)))


_MAX_GATED_AT = 5  # a sensor with at most this many gated updates lists their times


def _gated_at(estimate: Estimate) -> dict[str, list[list[float]]]:
    """``[time s, NIS]`` of each gated update of a sensor with 1 to :data:`_MAX_GATED_AT` of
    them (a sparse position fix: which of its few fixes the run rejected, and by how much)."""
    out = {}
    for name, tr in estimate.traces.items():
        rej = np.flatnonzero(~np.asarray(tr.accepted, dtype=bool))
        if 0 < rej.size <= _MAX_GATED_AT:
            out[name] = [[float(tr.t[k]), float(tr.nis[k])] for k in rej]
    return out


def _final_offsets(estimate: Estimate) -> dict[str, list[float]]:
    """The last epoch's mean and sd of every offset state (``b_<anchor>``, ``b_<a>-<b>``,
    ``b_baro``), by the sensor key it belongs to: what the run learnt of its sensors'
    biases ({} for an empty run or one without them)."""
    if estimate.t.shape[0] == 0:
        return {}
    out = {}
    m, P = estimate.mean[-1], estimate.cov[-1]
    for i, nm in enumerate(estimate.state_names):
        if nm.startswith("b_") and math.isfinite(float(m[i])):
            out[nm[2:]] = [float(m[i]), float(np.sqrt(max(float(P[i, i]), 0.0)))]
    return out


# --------------------------------------------------------------------------------------------
# TUM


def tum_rows(estimate: Estimate) -> Array:
    """The TUM trajectory ``t x y z qx qy qz qw`` as an array (T, 8).

    z is the state's z when the position is 3-D, else 0. The orientation is the rotation
    about z by the yaw state, q = (0, 0, sin(yaw / 2), cos(yaw / 2)); without a yaw state the
    identity quaternion (0, 0, 0, 1).
    """
    T = estimate.t.shape[0]
    out = np.zeros((T, 8))
    out[:, 0] = estimate.t
    pos = estimate.position
    out[:, 1 : 1 + pos.shape[1]] = pos
    yaw = estimate.yaw
    if yaw is None:
        out[:, 7] = 1.0
    else:
        out[:, 6] = np.sin(0.5 * yaw)
        out[:, 7] = np.cos(0.5 * yaw)
    return out


def write_tum(estimate: Estimate, path: str | Path) -> Path:
    """Write the TUM trajectory file (space separated, shortest round-trip floats).

    Readable by ``evo.tools.file_interface.read_tum_trajectory_file``.
    """
    p = Path(path)
    rows = tum_rows(estimate)
    _write_table(p, None, [rows[:, k] for k in range(rows.shape[1])], " ")
    return p


def read_tum(path: str | Path) -> Array:
    """Read a TUM trajectory file into an array (T, 8); ``#`` lines are comments.

    Raises
    ------
    DataError
        A line without 8 numbers, naming the file and the line (1-based).
    """
    p = Path(path)
    rows = []
    for i, line in enumerate(p.read_text(encoding="utf-8").splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        if len(parts) != 8:
            raise DataError(
                f"{p.name} row {i}: expected 8 values 't x y z qx qy qz qw', got "
                f"{len(parts)} (file {p})"
            )
        try:
            rows.append([float(v) for v in parts])
        except ValueError as exc:
            raise DataError(f"{p.name} row {i}: {exc} (file {p})") from None
    return np.asarray(rows, dtype=np.float64).reshape(-1, 8)


# --------------------------------------------------------------------------------------------
# writing


def innovation_filename(sensor: str) -> str:
    """File name of a sensor's innovations: ``innovations_<sensor>.csv`` with ``/`` -> ``.``.

    ``uwb_range/A1`` -> ``innovations_uwb_range.A1.csv``; any character other than letters,
    digits, ``_``, ``.`` and ``-`` becomes ``_`` (``run.toml`` maps names to files).
    """
    return "innovations_" + _SAFE.sub("_", sensor.replace("/", ".")) + ".csv"


_CHUNK_ROWS = 8192
"""Rows converted and written at a time by :func:`_write_csv` / :func:`write_tum` (bounds the
writer's memory to a few MB whatever the table's length)."""


def _write_table(
    path: Path, header: Sequence[str] | None, columns: Sequence[Any], delimiter: str = ","
) -> None:
    """Write equal-length columns as a text table, ``_CHUNK_ROWS`` rows at a time.

    The header row (if any) is written by :mod:`csv` (quoted only where a name needs it);
    the cells by Arrow's columnar CSV writer: floats in the shortest text that parses back to
    the same double (``0.1``, ``-0``, ``5e-324``, ``1e+300``, ``nan``, ``inf``), bools as
    ``true`` / ``false``, rows ending in a line feed.
    """
    import pyarrow as pa
    import pyarrow.csv as pacsv

    cols = [np.asarray(c) for c in columns]
    lengths = {int(c.shape[0]) for c in cols}
    if len(lengths) > 1:
        raise DataError(f"{path.name}: columns of different lengths {sorted(lengths)}")
    T = lengths.pop() if lengths else 0
    types = [pa.bool_() if c.dtype == bool else pa.float64() for c in cols]
    schema = pa.schema([pa.field(f"c{k}", ty) for k, ty in enumerate(types)])
    opts = pacsv.WriteOptions(
        include_header=False, delimiter=delimiter, quoting_style="none", batch_size=_CHUNK_ROWS
    )
    with path.open("wb") as fh:
        if header is not None:
            buf = io.StringIO()
            csv.writer(buf, lineterminator="\n", delimiter=delimiter).writerow(list(header))
            fh.write(buf.getvalue().encode("utf-8"))
        if T == 0 or not cols:
            return
        with pacsv.CSVWriter(fh, schema, write_options=opts) as w:
            for lo in range(0, T, _CHUNK_ROWS):
                hi = min(lo + _CHUNK_ROWS, T)
                arrays = [
                    pa.array(
                        np.ascontiguousarray(
                            c[lo:hi], dtype=bool if ty == pa.bool_() else np.float64
                        )
                    )
                    for c, ty in zip(cols, types, strict=True)
                ]
                w.write_batch(pa.record_batch(arrays, schema=schema))


def _write_csv(path: Path, header: Sequence[str], columns: Sequence[Any]) -> None:
    """Write a CSV table (header row, then one row per entry of the equal-length columns).

    Floats are written in their shortest round-trip text (read back bit for bit by
    :func:`_read_csv`, pandas' ``float_precision="round_trip"`` and Python's ``float``), bool
    columns as ``true`` / ``false``; see :func:`_write_table`.
    """
    _write_table(path, header, columns, ",")
    _release_arrow_memory()


def _estimate_columns(estimate: Estimate) -> tuple[list[str], list[int]]:
    """CSV column order: position, yaw, the other states (indices into the state)."""
    n = len(estimate.state_names)
    first = list(estimate.position_columns)
    if estimate.yaw_column is not None:
        first.append(estimate.yaw_column)
    order = first + [i for i in range(n) if i not in first]
    return [estimate.state_names[i] for i in order], order


def _cov_names(n: int) -> list[tuple[int, int]]:
    return [(i, j) for i in range(n) for j in range(i, n)]


def _check_estimate(estimate: Estimate) -> None:
    T = estimate.t.shape[0]
    n = len(estimate.state_names)
    if estimate.mean.shape != (T, n) or estimate.cov.shape != (T, n, n):
        raise DataError(
            f"estimate: expected mean ({T}, {n}) and cov ({T}, {n}, {n}) to match t and "
            f"state_names, got {estimate.mean.shape} and {estimate.cov.shape}"
        )
    if len(set(estimate.state_names)) != n:
        raise DataError(f"estimate.state_names: duplicate names in {list(estimate.state_names)}")


def _toml_clean(v: Any) -> Any:
    """Drop None values and convert numpy scalars / tuples for the TOML writer."""
    if isinstance(v, Mapping):
        return {str(k): _toml_clean(e) for k, e in v.items() if e is not None}
    if isinstance(v, tuple | list):
        return [_toml_clean(e) for e in v]
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    return v


def write_estimate(estimate: Estimate, out_dir: str | Path, overwrite: bool = False) -> Path:
    """Write ``estimate`` to the folder ``out_dir`` atomically.

    Files (``docs/run.md``): ``estimate.csv`` (t, position, yaw, other states, upper-triangle
    covariance ``P_i_j`` with i <= j state indices), ``innovations_<sensor>.csv`` (t,
    ``innovation_0..``, nis, accepted), ``ess.csv`` (particle filter), ``result.npz``
    (:meth:`FilterResult.save` of the result without its filtered ``mean`` / ``cov``, which
    are ``estimate.csv``'s; :func:`read_estimate` puts them back), ``model.json`` and
    ``stream.npz`` (the resolved model and the measurements, when the estimate has them),
    ``run.toml`` (format, roboloc version, backend and why, state layout, counts, runtime,
    files, resolved settings, config) and ``trajectory.tum``. Everything is written into a
    temporary sibling folder renamed into place when complete: an interrupted write
    leaves no folder.

    Parameters
    ----------
    estimate : Estimate
    out_dir : str or Path
        Target folder.
    overwrite : bool
        Replace an existing folder (atomically).

    Returns
    -------
    Path
        ``out_dir``.

    Raises
    ------
    ConfigError
        ``out_dir`` exists and ``overwrite`` is False.
    """
    from roboloc import __version__

    _check_estimate(estimate)
    target = Path(out_dir)
    names, order = _estimate_columns(estimate)
    n = len(estimate.state_names)
    pairs = _cov_names(n)
    header = ["t", *names, *[f"P_{i}_{j}" for i, j in pairs]]
    cols: list[Any] = [estimate.t]
    cols += [estimate.mean[:, i] for i in order]
    cols += [estimate.cov[:, i, j] for i, j in pairs]
    files: dict[str, str] = {}
    inn_tables: dict[str, tuple[list[str], list[Any]]] = {}
    for s, tr in estimate.traces.items():
        fname = innovation_filename(s)
        if fname in inn_tables:
            raise DataError(f"estimate.traces: sensors map to the same file {fname!r}")
        m = tr.innovation.shape[1] if tr.innovation.ndim == 2 else 1
        inn = tr.innovation.reshape(-1, m)
        inn_tables[fname] = (
            ["t", *[f"innovation_{k}" for k in range(m)], "nis", "accepted"],
            [tr.t, *[inn[:, k] for k in range(m)], tr.nis, tr.accepted],
        )
        files[s] = fname
    run: dict[str, Any] = {
        "format": ESTIMATE_FORMAT,
        "roboloc_version": __version__,
        "filter": estimate.result.filter_name,
        "backend": str(getattr(estimate.result, "backend", "reference")),
        "backend_reason": str(getattr(estimate.result, "backend_reason", "") or ""),
        "has_model": estimate.model is not None,
        "has_stream": estimate.stream is not None,
        "n_epochs": int(estimate.t.shape[0]),
        "runtime_s": float(estimate.runtime_s),
        "state_names": list(estimate.state_names),
        "position_columns": [int(i) for i in estimate.position_columns],
        "yaw_column": -1 if estimate.yaw_column is None else int(estimate.yaw_column),
        "has_ess": estimate.ess is not None,
        "result_moments": "estimate.csv",
        "n_updates": {s: int(tr.t.shape[0]) for s, tr in estimate.traces.items()},
        "n_gated": {s: int(v) for s, v in estimate.n_gated.items()},
        "n_skipped": {s: int(v) for s, v in estimate.n_skipped.items()},
        "gated_at": _gated_at(estimate),
        "final_position_sd_m": _final_position_sd(estimate),
        "final_offsets": _final_offsets(estimate),
        "events": _event_counts(estimate.result),
        "event_lines": [
            f"t={e.t:.3f} s {e.kind}: {e.detail}"
            for e in tuple(getattr(estimate.result, "events", ()))[:_MAX_EVENT_LINES]
        ],
        "innovation_files": files,
        "resolved": _toml_clean(estimate.resolved),
        "config": _toml_clean(estimate.config),
    }
    run_text = toml_dumps(run)
    with atomic_directory(target, overwrite=overwrite) as tmp:
        _write_csv(tmp / "estimate.csv", header, cols)
        for fname, (hdr, inn_cols) in inn_tables.items():
            _write_csv(tmp / fname, hdr, inn_cols)
        if estimate.ess is not None:
            _write_csv(tmp / "ess.csv", ["t", "ess"], [estimate.t, estimate.ess])
        # the filtered moments are estimate.csv's (read back bit for bit): result.npz holds the
        # rest of the run (predicted moments, traces, events), not a second, compressed copy
        # of the (T, n, n) covariance (half of the write's time on a 10^6-range log)
        n_st = len(estimate.state_names)
        dataclasses.replace(
            estimate.result, mean=np.zeros((0, n_st)), cov=np.zeros((0, n_st, n_st))
        ).save(tmp / "result.npz")
        if estimate.model is not None:
            write_model(estimate.model, tmp / "model.json")
        if estimate.stream is not None:
            save_stream(estimate.stream, tmp / "stream.npz")
        write_tum(estimate, tmp / "trajectory.tum")
        (tmp / "run.toml").write_text(run_text, encoding="utf-8", newline="\n")
    logger.debug("wrote estimate %s (%d epochs)", target, estimate.t.shape[0])
    return target


# --------------------------------------------------------------------------------------------
# reading


def _release_arrow_memory() -> None:
    """Hand the typed reader's freed table buffers back to the OS (pyarrow's allocator keeps
    them otherwise, and numpy's later allocations cannot reuse them)."""
    try:
        import pyarrow as pa

        pa.default_memory_pool().release_unused()
    except (ImportError, AttributeError):  # pragma: no cover - older pyarrow
        pass


def _read_csv(path: Path, header: Sequence[str], bool_cols: Sequence[str] = ()) -> dict[str, Any]:
    """Read a CSV written by :func:`_write_csv`, checking the header and every cell.

    The typed reader :func:`roboloc.io.log.read_numeric_csv` takes a plainly valid file (exact
    header, numbers everywhere, finite except ``nis``, ``true`` / ``false`` in ``bool_cols``;
    correctly rounded, so equal to Python's ``float`` of each cell); anything else goes
    through the cell-by-cell loop below, which names the bad row and column.
    """
    if not path.is_file():
        raise DataError(f"{path}: missing file")
    fast = read_numeric_csv(path, header, bool_cols=bool_cols, nonfinite_ok=("nis",))
    _release_arrow_memory()
    if fast is not None:
        return fast
    with path.open(encoding="utf-8", newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows:
        raise DataError(
            f"{path.name} row 1: empty file; expected header {list(header)} (file {path})"
        )
    if rows[0] != list(header):
        raise DataError(
            f"{path.name} row 1: expected columns {list(header)}, got {rows[0]} (file {path})"
        )
    out: dict[str, list[Any]] = {c: [] for c in header}
    for r, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise DataError(
                f"{path.name} row {r}: expected {len(header)} values, got {len(row)} (file {path})"
            )
        for c, cell in zip(header, row, strict=True):
            if c in bool_cols:
                if cell not in ("true", "false"):
                    raise DataError(
                        f"{path.name} row {r} column {c!r}: expected true / false, got "
                        f"{cell!r} (file {path})"
                    )
                out[c].append(cell == "true")
                continue
            try:
                v = float(cell)
            except ValueError:
                raise DataError(
                    f"{path.name} row {r} column {c!r}: expected a number, got {cell!r} "
                    f"(file {path})"
                ) from None
            if c != "nis" and not math.isfinite(v):
                raise DataError(
                    f"{path.name} row {r} column {c!r}: expected a finite number, got {cell!r} "
                    f"(file {path})"
                )
            out[c].append(v)
    return {c: np.asarray(v, dtype=bool if c in bool_cols else np.float64) for c, v in out.items()}


def _moments(
    data: dict[str, Any],
    cols: Sequence[str],
    order: Sequence[int],
    pairs: Sequence[tuple[int, int]],
    result: FilterResult,
) -> tuple[Array, Array]:
    """The filtered mean (T, n) and covariance (T, n, n) of ``estimate.csv``'s columns.

    When every column equals ``result.npz``'s filtered moments exactly (as written: the CSV
    is their shortest round-trip text), those arrays are returned rather than a second copy of
    the same numbers; otherwise the CSV's values are assembled.
    """
    T = int(data["t"].shape[0])
    n = len(cols)
    rm, rc = np.asarray(result.mean), np.asarray(result.cov)

    def same(a: Array, b: Array) -> bool:  # bit for bit (signed zeros too)
        return bool(np.array_equal(a.view(np.int64), b.view(np.int64)))

    if (
        rm.shape == (T, n)
        and rc.shape == (T, n, n)
        and rm.dtype == np.float64
        and rc.dtype == np.float64
        and all(same(data[c], rm[:, i]) for c, i in zip(cols, order, strict=True))
        and all(
            same(data[f"P_{i}_{j}"], rc[:, i, j]) and same(data[f"P_{i}_{j}"], rc[:, j, i])
            for i, j in pairs
        )
    ):
        return rm, rc
    mean = np.empty((T, n))
    for c, i in zip(cols, order, strict=True):
        mean[:, i] = data[c]
    cov = np.empty((T, n, n))
    for i, j in pairs:
        cov[:, i, j] = cov[:, j, i] = data[f"P_{i}_{j}"]
    return mean, cov


def _meta_get(run: Mapping[str, Any], key: str, typ: type | tuple[type, ...], path: Path) -> Any:
    if key not in run:
        raise DataError(f"{path}: missing key {key!r}")
    v = run[key]
    if not isinstance(v, typ) or (isinstance(v, bool) and typ in (int, float)):
        raise DataError(f"{path}: key {key!r}: expected {typ}, got {type(v).__name__} {v!r}")
    return v


def read_estimate(path: str | Path) -> Estimate:
    """Read and validate an estimate folder written by :func:`write_estimate`.

    Parameters
    ----------
    path : str or Path
        The folder.

    Returns
    -------
    Estimate
        Bit-exact copy of the written estimate (floats are written in shortest round-trip text).

    Raises
    ------
    DataError
        Missing folder or file, invalid ``run.toml``, an unknown format, a wrong header, a
        non-numeric or non-finite cell, a row count or time column that disagrees with
        ``result.npz``, a non-symmetric layout. Messages name the file and the row (the
        header is row 1).
    """
    folder = Path(path)
    if not folder.is_dir():
        raise DataError(f"{folder}: estimate folder not found (or not a folder)")
    rp = folder / "run.toml"
    if not rp.is_file():
        raise DataError(f"{rp}: missing run.toml; not a roboloc estimate folder")
    try:
        run = tomllib.loads(rp.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise DataError(f"{rp}: invalid TOML: {exc}") from None
    fmt = run.get("format")
    if fmt != ESTIMATE_FORMAT:
        raise DataError(f"{rp}: key 'format': expected {ESTIMATE_FORMAT!r}, got {fmt!r}")
    names = tuple(_meta_get(run, "state_names", list, rp))
    if not names or not all(isinstance(s, str) for s in names):
        raise DataError(f"{rp}: key 'state_names': expected a list of names, got {list(names)}")
    n = len(names)
    pos = tuple(int(i) for i in _meta_get(run, "position_columns", list, rp))
    yaw_i = int(_meta_get(run, "yaw_column", int, rp))
    if not pos or any(not 0 <= i < n for i in (*pos, *([yaw_i] if yaw_i >= 0 else []))):
        raise DataError(
            f"{rp}: position_columns {list(pos)} / yaw_column {yaw_i} outside the {n} states"
        )
    files = dict(_meta_get(run, "innovation_files", dict, rp))
    result = FilterResult.load(folder / "result.npz")

    # estimate.csv
    fake = Estimate(
        t=np.zeros(0),
        mean=np.zeros((0, n)),
        cov=np.zeros((0, n, n)),
        state_names=names,
        position_columns=pos,
        yaw_column=None if yaw_i < 0 else yaw_i,
        traces={},
        n_skipped={},
        ess=None,
        runtime_s=0.0,
        config={},
        resolved={},
        result=result,
    )
    cols, order = _estimate_columns(fake)
    pairs = _cov_names(n)
    header = ["t", *cols, *[f"P_{i}_{j}" for i, j in pairs]]
    ep = folder / "estimate.csv"
    data = _read_csv(ep, header)
    t = data["t"]
    T = t.shape[0]
    if result.t.shape[0] != T or not np.array_equal(t, result.t):
        bad = next((i for i in range(min(T, result.t.shape[0])) if t[i] != result.t[i]), None)
        where = f"row {bad + 2}" if bad is not None else f"{T} rows"
        raise DataError(
            f"estimate.csv {where}: times disagree with result.npz ({result.t.shape[0]} epochs) "
            f"(file {ep})"
        )
    if np.any(np.diff(t) < 0):
        i = int(np.flatnonzero(np.diff(t) < 0)[0]) + 1
        raise DataError(
            f"estimate.csv row {i + 2} column 't': t={t[i]!r} s precedes "
            f"t={t[i - 1]!r} s (file {ep})"
        )
    mean, cov = _moments(data, cols, order, pairs, result)
    if mean is not result.mean:  # result.npz without the moments (or edited cells)
        result = dataclasses.replace(result, mean=mean, cov=cov)
    del data

    traces: dict[str, SensorTrace] = {}
    for s, fname in files.items():
        if s not in result.traces:
            raise DataError(f"{rp}: innovation_files names sensor {s!r} that result.npz lacks")
        tr = result.traces[s]
        m = tr.innovation.shape[1] if tr.innovation.ndim == 2 else 1
        hdr = ["t", *[f"innovation_{k}" for k in range(m)], "nis", "accepted"]
        d = _read_csv(folder / str(fname), hdr, bool_cols=("accepted",))
        if d["t"].shape[0] != tr.t.shape[0] or not np.array_equal(d["t"], tr.t):
            raise DataError(
                f"{fname}: {d['t'].shape[0]} rows / times disagree with the "
                f"{tr.t.shape[0]} updates of {s!r} in result.npz"
            )
        inn = np.stack([d[f"innovation_{k}"] for k in range(m)], axis=1)
        traces[s] = SensorTrace(tr.t, tr.row, inn, tr.S, d["nis"], tr.loglik, d["accepted"])
    ess = None
    if bool(run.get("has_ess", False)):
        d = _read_csv(folder / "ess.csv", ["t", "ess"])
        if not np.array_equal(d["t"], t):
            raise DataError(f"ess.csv: times disagree with estimate.csv (file {folder})")
        ess = d["ess"]
    n_skipped = {str(k): int(v) for k, v in dict(run.get("n_skipped", {})).items()}
    model = read_model(folder / "model.json") if bool(run.get("has_model", False)) else None
    stream = load_stream(folder / "stream.npz") if bool(run.get("has_stream", False)) else None
    return Estimate(
        t=t,
        mean=mean,
        cov=cov,
        state_names=names,
        position_columns=pos,
        yaw_column=None if yaw_i < 0 else yaw_i,
        traces=traces,
        n_skipped=n_skipped,
        ess=ess,
        runtime_s=float(_meta_get(run, "runtime_s", (int, float), rp)),
        config=dict(run.get("config", {})),
        resolved=dict(run.get("resolved", {})),
        result=result,
        model=model,
        stream=stream,
    )
