"""The one epoch schedule of a run, as flat arrays shared by every backend.

:func:`compile_stream` turns a time-ordered :class:`~roboloc.core.stream.Stream` and the
state-space model into a :class:`Schedule`: the distinct timestamps (epochs), and for each
epoch the measurement updates in stream order and the control input that takes effect after
the epoch's prediction (zero-order hold: a control acts on the interval that follows it; the
last control of an epoch wins). Bad input is found here, before any filtering, with the same
messages as the reference loop always gave: an unknown stream name, a measurement of the wrong
shape, a non-finite control, a non-finite measurement (``on_nan="raise"``; with ``"skip"`` it is
dropped and counted per sensor). When several problems exist, the one at the earliest stream
position is reported.

Every backend (the reference loop, the compiled kernels, later EM and the PCRLB) walks this
same schedule::

    for k in range(T):                      # epoch k at time t[k]
        predict over t[k] - t_prev with the held control (skipped when dt == 0)
        for j in range(upd_ptr[k], upd_ptr[k + 1]):
            update with sensor sensor_names[upd_sensor[j]] and z = upd_z[j, :dim],
            its noise variance times upd_rscale[j]
        if ctrl_row[k] >= 0: u = ctrl_u[ctrl_row[k], :ctrl_dim[ctrl_row[k]]]

Per-measurement sigma (``Stream.sigmas``, the log's ``sigma`` column): update ``j`` of a row
with a finite sigma uses the sensor's configured noise with its variance multiplied by
``upd_rscale[j] = sigma**2 / R_nominal[0, 0]`` (Gaussian filters: ``R * rscale = sigma**2``;
particle and grid likelihoods: the family's scale parameter(s) times ``sqrt(rscale)``, the
mean unchanged; :func:`roboloc.models.sensors.scaled_sensor`). Rows without a sigma have
``upd_rscale`` exactly 1.0, so a schedule without any sigma has all ones. Only scalar sensors
take a sigma; one on a multi-dimensional sensor or a control is a :class:`DataError` naming
the stream position and the sensor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from operator import attrgetter
from typing import Any

import numpy as np
from numpy.typing import NDArray

from roboloc.core.result import SensorTrace
from roboloc.core.stream import Stream
from roboloc.errors import (
    ConfigError,
    DataError,
    ModelError,
    NumericalError,
    ShapeError,
    UnknownSensorError,
)

__all__ = [
    "Schedule",
    "compile_stream",
    "nominal_variance",
    "numerical_error_at",
    "sensor_traces",
    "sensor_traces_inplace",
    "update_buffers",
]

Array = NDArray[np.float64]
IArray = NDArray[np.int64]

_SENSOR = attrgetter("sensor")
_Z = attrgetter("z")


@dataclass(frozen=True, eq=False)
class Schedule:
    """The epochs, updates and control changes of one run (see the module docstring).

    Attributes
    ----------
    t : (T,) epoch times, s (distinct, increasing)
    epoch_pos : (T + 1,) int, stream position of each epoch's first measurement (the last
        entry is the stream length)
    upd_ptr : (T + 1,) int, epoch k's updates are ``upd_ptr[k]:upd_ptr[k + 1]``
    upd_sensor : (U,) int, index into ``sensor_names``
    upd_pos : (U,) int, stream position of each update
    upd_z : (U, m_max) measured values, zero padded beyond the sensor's dimension
    ctrl_row : (T,) int, row of ``ctrl_u`` taking effect after epoch k's prediction, or -1
    ctrl_u : (C, k_max) control values, zero padded
    ctrl_dim : (C,) int, length of each control value
    sensor_names : names of the model's sensors, in model order (the index space of
        ``upd_sensor``)
    sensor_dims : (S,) int, measurement dimension of each sensor
    n_skipped : sensor -> number of non-finite measurements skipped (``on_nan="skip"``)
    upd_rscale : (U,) noise-variance factor of each update, ``sigma**2 / R_nominal[0, 0]``
        for a row with its own sigma, exactly 1.0 otherwise (all ones when not given)
    """

    t: Array
    epoch_pos: IArray
    upd_ptr: IArray
    upd_sensor: IArray
    upd_pos: IArray
    upd_z: Array
    ctrl_row: IArray
    ctrl_u: Array
    ctrl_dim: IArray
    sensor_names: tuple[str, ...]
    sensor_dims: IArray
    n_skipped: dict[str, int] = field(default_factory=dict)
    upd_rscale: Array = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        U = int(self.upd_sensor.shape[0])
        rs = np.asarray(self.upd_rscale, dtype=np.float64)
        if rs.shape == (0,) and U:
            rs = np.ones(U)
        if rs.shape != (U,):
            raise ShapeError(f"upd_rscale: expected shape ({U},) like upd_sensor, got {rs.shape}")
        object.__setattr__(self, "upd_rscale", rs)

    @property
    def has_rscale(self) -> bool:
        """Whether any update has a per-measurement noise scale (``upd_rscale != 1``)."""
        return bool(np.any(self.upd_rscale != 1.0))

    @property
    def n_epochs(self) -> int:
        """Number of epochs T."""
        return int(self.t.shape[0])

    @property
    def upd_epoch(self) -> IArray:
        """(U,) int, the epoch of each update."""
        counts = np.diff(self.upd_ptr)
        return np.repeat(np.arange(self.n_epochs, dtype=np.int64), counts)

    def control(self, row: int) -> Array:
        """Control value of ``ctrl_u`` row ``row`` at its own length."""
        return self.ctrl_u[row, : int(self.ctrl_dim[row])]


def _first(mask: NDArray[np.bool_]) -> int:
    idx = np.flatnonzero(mask)
    return int(idx[0]) if idx.size else -1


def compile_stream(stream: Stream, model: Any, on_nan: str = "raise") -> Schedule:
    """Build the :class:`Schedule` of ``stream`` for ``model``.

    Parameters
    ----------
    stream : Stream
        Time-ordered measurements; every name must be a sensor or a control of ``model``.
    model : StateSpaceModel
    on_nan : {"raise", "skip"}

    Raises
    ------
    DataError
        An empty stream; a non-finite control; a non-finite measurement with
        ``on_nan="raise"`` (naming the stream position, sensor and time).
        A per-measurement sigma on a control or on a sensor whose dimension is not 1.
    ShapeError
        A measurement whose shape is not ``(sensor.dim,)``.
    UnknownSensorError
        A name that is neither a sensor nor a control of the model.
    ConfigError
        A per-measurement sigma for a sensor whose noise has no finite variance to scale.
    """
    if on_nan not in ("raise", "skip"):
        raise ConfigError(f"on_nan: expected 'raise' or 'skip', got {on_nan!r}")
    K = len(stream)
    if K == 0:
        raise DataError("stream: no measurements to run the filter on")
    sensors = model.sensors
    snames = tuple(sensors)
    S = len(snames)
    cnames = tuple(sorted(model.controls))
    lookup = {nm: i for i, nm in enumerate(snames)}
    lookup.update({nm: S + i for i, nm in enumerate(cnames)})
    sdims = np.array([int(sensors[nm].dim) for nm in snames], dtype=np.int64)

    t_all, s_code, s_names, Z, lens = _columns(stream)
    sig = _sigmas(stream, K)
    lut = np.array([lookup.get(nm, -1) for nm in s_names] or [-1], dtype=np.int64)
    code = lut[s_code]
    width = Z.shape[1]

    def names_at(pos: int) -> str:
        return s_names[int(s_code[pos])]

    def z_at(pos: int) -> Array:
        return np.asarray(Z[pos, : int(lens[pos])])

    # ---- errors, the earliest stream position first (as the reference loop met them)
    unknown = code < 0
    is_ctrl = code >= S
    is_sens = ~unknown & ~is_ctrl
    want = np.zeros(K, dtype=np.int64)
    want[is_sens] = sdims[code[is_sens]]
    bad_shape = is_sens & (lens != want)
    inside = np.arange(width)[None, :] < lens[:, None]
    nonfinite = np.any(~np.isfinite(Z) & inside, axis=1)
    bad_ctrl = is_ctrl & nonfinite
    bad_meas = is_sens & ~bad_shape & nonfinite
    has_sig = np.zeros(K, dtype=bool) if sig is None else ~np.isnan(sig)
    bad_sig = np.zeros(K, dtype=bool)
    if sig is not None:
        bad_sig = has_sig & ~(np.isfinite(sig) & (sig > 0.0))
    first = [
        (_first(unknown), "unknown"),
        (_first(bad_ctrl), "control"),
        (_first(bad_shape), "shape"),
        (_first(bad_meas) if on_nan == "raise" else -1, "nan"),
        (_first(bad_sig), "sigma"),
        (_first(has_sig & is_ctrl), "sigma_ctrl"),
        (_first(has_sig & is_sens & (want != 1)), "sigma_dim"),
    ]
    hits = [(p, what) for p, what in first if p >= 0]
    if hits:
        pos, what = min(hits)
        t = float(t_all[pos])
        nm = names_at(pos)
        if what == "unknown":
            raise UnknownSensorError(
                f"stream position {pos} (t={t:.6f} s): unknown sensor {nm!r}; the model "
                f"has sensors {sorted(sensors)} and controls {sorted(model.controls)}"
            )
        if what == "control":
            raise DataError(
                f"stream position {pos} (control {nm!r}, t={t:.6f} s): "
                f"control input must be finite, got {z_at(pos).tolist()}"
            )
        if what in ("sigma", "sigma_ctrl", "sigma_dim"):
            sv = float(sig[pos]) if sig is not None else math.nan
            why = {
                "sigma": "expected a finite standard deviation > 0 (or NaN for none)",
                "sigma_ctrl": "a control input takes no per-measurement sigma",
                "sigma_dim": (
                    f"a per-measurement sigma applies to scalar sensors only, and {nm!r} "
                    f"measures {int(want[pos])} values"
                ),
            }[what]
            kind = "control" if what == "sigma_ctrl" else "sensor"
            raise DataError(
                f"stream position {pos} ({kind} {nm!r}, t={t:.6f} s): sigma {sv!r}: {why}"
            )
        if what == "shape":
            raise ShapeError(
                f"stream position {pos} (sensor {nm!r}, t={t:.6f} s): expected a "
                f"measurement of shape ({sensors[nm].dim},), got {z_at(pos).shape}"
            )
        raise DataError(
            f"stream position {pos} (sensor {nm!r}, t={t:.6f} s): "
            f"measurement is not finite, got {z_at(pos).tolist()}; pass on_nan='skip' "
            "to skip such measurements"
        )

    # ---- epochs
    new_epoch = np.empty(K, dtype=bool)
    new_epoch[0] = True
    np.not_equal(t_all[1:], t_all[:-1], out=new_epoch[1:])
    starts = np.flatnonzero(new_epoch)
    T = starts.shape[0]
    epoch_pos = np.append(starts, K).astype(np.int64)
    epoch_of = np.cumsum(new_epoch) - 1

    # ---- updates
    skipped = is_sens & nonfinite
    use = is_sens & ~skipped
    upd_pos = np.flatnonzero(use).astype(np.int64)
    upd_sensor = code[upd_pos]
    m_max = int(sdims.max()) if S else 1
    upd_z = _padded(Z, lens, upd_pos, max(m_max, 1))
    upd_rscale = np.ones(upd_pos.shape[0])
    if sig is not None:
        us = sig[upd_pos]
        sel = np.flatnonzero(~np.isnan(us))
        if sel.size:
            nominal = np.ones(S)
            for c in np.unique(upd_sensor[sel]).tolist():
                nominal[c] = nominal_variance(sensors[snames[c]], snames[c], int(model.dim))
            upd_rscale[sel] = us[sel] ** 2 / nominal[upd_sensor[sel]]
    upd_ptr = np.searchsorted(epoch_of[upd_pos], np.arange(T + 1), side="left").astype(np.int64)
    n_skipped: dict[str, int] = {}
    if skipped.any():
        cnt = np.bincount(code[skipped], minlength=S)
        sk = np.flatnonzero(skipped)
        codes, first_at = np.unique(code[sk], return_index=True)
        for c in codes[np.argsort(first_at)]:
            n_skipped[snames[c]] = int(cnt[c])

    # ---- controls: the last one of each epoch takes effect after that epoch's prediction
    cpos = np.flatnonzero(is_ctrl)
    ctrl_row = np.full(T, -1, dtype=np.int64)
    if cpos.size:
        ce = epoch_of[cpos]
        last = np.ones(cpos.size, dtype=bool)
        last[:-1] = ce[1:] != ce[:-1]
        cpos = cpos[last]
        ctrl_row[ce[last]] = np.arange(cpos.size, dtype=np.int64)
        cdim = lens[cpos]
        ctrl_u = _padded(Z, lens, cpos, max(int(cdim.max()), 1))
    else:
        cdim = np.zeros(0, dtype=np.int64)
        ctrl_u = np.zeros((0, 1))
    return Schedule(
        t=t_all[starts].copy(),
        epoch_pos=epoch_pos,
        upd_ptr=upd_ptr,
        upd_sensor=upd_sensor,
        upd_pos=upd_pos,
        upd_z=upd_z,
        ctrl_row=ctrl_row,
        ctrl_u=ctrl_u,
        ctrl_dim=cdim.astype(np.int64),
        sensor_names=snames,
        sensor_dims=sdims,
        n_skipped=n_skipped,
        upd_rscale=upd_rscale,
    )


def nominal_variance(sensor: Any, name: str, n: int) -> float:
    """``R_nominal[0, 0]`` of a scalar sensor: its configured noise variance (units of z
    squared), the denominator of ``upd_rscale``.

    Raises
    ------
    ConfigError
        The noise has no finite, positive variance (e.g. Student-t with nu <= 2), so a
        per-measurement sigma cannot be expressed as a scale of it.
    """
    try:
        try:
            R = sensor.R(None)
        except TypeError:  # a sensor whose R needs a state
            R = sensor.R(np.zeros(n))
    except ModelError as exc:
        raise ConfigError(
            f"sensor {name!r}: a per-measurement sigma scales the noise variance, but {exc}"
        ) from None
    r = float(np.asarray(R, dtype=np.float64).reshape(-1)[0])
    if not (math.isfinite(r) and r > 0.0):
        raise ConfigError(
            f"sensor {name!r}: a per-measurement sigma scales the noise variance, but R[0, 0] "
            f"is {r!r}; expected a finite variance > 0"
        )
    return r


def _sigmas(stream: Any, K: int) -> Array | None:
    """The stream's per-measurement sigmas (K,), or None when it has none."""
    if hasattr(stream, "has_sigmas"):
        if not stream.has_sigmas:
            return None
        return np.asarray(stream.sigmas, dtype=np.float64)
    sig = getattr(stream, "sigmas", None)
    if sig is None:
        vals = [getattr(m, "sigma", math.nan) for m in stream]
        if not vals:
            return None
        sig = np.asarray(vals, dtype=np.float64)
    out = np.asarray(sig, dtype=np.float64).reshape(-1)
    if out.shape != (K,):
        raise ShapeError(f"stream sigmas: expected shape ({K},), got {out.shape}")
    return out if bool(np.any(~np.isnan(out))) else None


def _columns(
    stream: Stream,
) -> tuple[Array, IArray, tuple[str, ...], Array, IArray]:
    """``(t (K,), code (K,), names, Z (K, w), widths (K,))`` of a stream: its own columns when
    it keeps them, else gathered from its measurements (Z padded with NaN)."""
    if all(hasattr(stream, a) for a in ("codes", "names", "values", "widths")):
        return (
            np.asarray(stream.times, dtype=np.float64),
            np.asarray(stream.codes, dtype=np.int64),
            tuple(stream.names),
            np.asarray(stream.values, dtype=np.float64),
            np.asarray(stream.widths, dtype=np.int64),
        )
    items = tuple(stream)
    K = len(items)
    names = list(map(_SENSOR, items))
    lookup: dict[str, int] = {}
    code = np.fromiter(
        (lookup.setdefault(nm, len(lookup)) for nm in names), dtype=np.int64, count=K
    )
    zs = list(map(_Z, items))
    lens = np.fromiter(map(len, zs), dtype=np.int64, count=K)
    w = max(int(lens.max()) if K else 1, 1)
    Z = np.full((K, w), np.nan)
    flat = np.concatenate(zs) if K else np.zeros(0)
    offs = np.zeros(K + 1, dtype=np.int64)
    np.cumsum(lens, out=offs[1:])
    for m in np.unique(lens):
        if m == 0:
            continue
        sel = np.flatnonzero(lens == m)
        Z[sel, : int(m)] = flat[offs[sel][:, None] + np.arange(int(m))[None, :]]
    return np.asarray(stream.times, dtype=np.float64), code, tuple(lookup), Z, lens


def _padded(Z: Array, lens: IArray, rows: IArray, width: int) -> Array:
    """Rows ``rows`` of Z as (len(rows), width), zero beyond each row's length."""
    out = np.zeros((rows.shape[0], width))
    w = min(width, Z.shape[1])
    block = Z[rows, :w]
    keep = np.arange(w)[None, :] < lens[rows][:, None]
    out[:, :w] = np.where(keep, block, 0.0)
    return out


def numerical_error_at(sched: Schedule, k: int, j: int | None, exc: Exception) -> NumericalError:
    """The :class:`NumericalError` of update ``j`` (or of the prediction, ``j=None``) of
    epoch ``k``: ``exc``'s message prefixed with the stream position, sensor and time."""
    t = float(sched.t[k])
    if j is None:
        where = f"stream position {int(sched.epoch_pos[k])} (prediction to t={t:.6f} s)"
    else:
        name = sched.sensor_names[int(sched.upd_sensor[j])]
        where = f"stream position {int(sched.upd_pos[j])} (sensor {name!r}, t={t:.6f} s)"
    return NumericalError(f"{where}: {exc}")


def update_buffers(
    sched: Schedule, mm: int
) -> tuple[Array, Array, Array, Array, NDArray[np.bool_]]:
    """Zeroed per-update outputs a compiled backend fills in schedule order: innovation
    ``(U, mm)``, S ``(U, mm, mm)``, NIS ``(U,)``, log-likelihood ``(U,)``, accepted ``(U,)``;
    :func:`sensor_traces` turns them into per-sensor traces."""
    U = int(sched.upd_sensor.shape[0])
    return (
        np.zeros((U, mm)),
        np.zeros((U, mm, mm)),
        np.zeros(U),
        np.zeros(U),
        np.zeros(U, dtype=np.bool_),
    )


def sensor_traces(
    sched: Schedule, innov: Array, S: Array, nis: Array, ll: Array, acc: NDArray[np.bool_]
) -> dict[str, SensorTrace]:
    """Per-sensor :class:`~roboloc.core.result.SensorTrace` from per-update arrays in schedule
    order (``innov (U, m_max)``, ``S (U, m_max, m_max)``, ``nis``, ``ll``, ``acc (U,)``),
    sensors in order of their first update, as the reference loop records them. Every
    compiled backend returns its traces through this one function."""
    us = sched.upd_sensor
    if us.size == 0:
        return {}
    ep = sched.upd_epoch
    order = np.argsort(us, kind="stable")
    codes, first, counts = np.unique(us, return_index=True, return_counts=True)
    bounds = np.concatenate([[0], np.cumsum(counts)])
    out: dict[str, SensorTrace] = {}
    for ci in np.argsort(first, kind="stable"):
        c = int(codes[ci])
        sel = order[bounds[ci] : bounds[ci + 1]]
        m = int(sched.sensor_dims[c])
        rows = ep[sel]
        out[sched.sensor_names[c]] = SensorTrace(
            t=sched.t[rows],
            row=rows.astype(np.int64),
            innovation=np.ascontiguousarray(innov[sel, :m]),
            S=np.ascontiguousarray(S[sel, :m, :m]),
            nis=nis[sel],
            loglik=ll[sel],
            accepted=acc[sel],
        )
    return out


def sensor_traces_inplace(
    sched: Schedule, innov: Array, S: Array, nis: Array, ll: Array, acc: NDArray[np.bool_]
) -> dict[str, SensorTrace]:
    """:func:`sensor_traces` without a second copy of the per-update buffers.

    The buffers (schedule order, as :func:`update_buffers` made them) are reordered in place,
    one at a time, so that each sensor's updates are consecutive, and every trace's
    ``innovation``, ``S``, ``nis``, ``loglik`` and ``accepted`` is a slice (a view) of them;
    only ``innovation`` / ``S`` of a sensor of lower dimension than the buffers' width are
    copies. The traces hold the same numbers, in the same order, as :func:`sensor_traces`'s,
    bit for bit; the buffers must not be used afterwards except through the traces. The extra
    memory is one buffer's reordered copy at a time (freed before the next) instead of all of
    them.
    """
    us = sched.upd_sensor
    if us.size == 0:
        return {}
    order = np.argsort(us, kind="stable")
    counts = np.bincount(us, minlength=len(sched.sensor_names))  # (np.unique: 3 (U,) copies)
    bounds = np.concatenate([[0], np.cumsum(counts)])
    codes = np.flatnonzero(counts)
    first = order[bounds[codes]]  # a stable sort puts each sensor's first update first
    bounds = np.concatenate([bounds[codes], [us.shape[0]]])
    # the epoch of each update in the new order (upd_epoch[order], without upd_epoch)
    rows_all = np.searchsorted(sched.upd_ptr, order, side="right")
    np.subtract(rows_all, 1, out=rows_all)
    for buf in (innov, S, nis, ll, acc):
        buf[...] = buf[order]  # one reordered temporary at a time
    del order
    out: dict[str, SensorTrace] = {}
    for ci in np.argsort(first, kind="stable"):
        c = int(codes[ci])
        a, b = int(bounds[ci]), int(bounds[ci + 1])
        m = int(sched.sensor_dims[c])
        rows = rows_all[a:b]
        out[sched.sensor_names[c]] = SensorTrace(
            t=sched.t[rows],
            row=rows,
            innovation=np.ascontiguousarray(innov[a:b, :m]),
            S=np.ascontiguousarray(S[a:b, :m, :m]),
            nis=nis[a:b],
            loglik=ll[a:b],
            accepted=acc[a:b],
        )
    return out
