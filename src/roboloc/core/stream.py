"""Measurements and the time-ordered, multi-rate stream the run loop consumes.

A :class:`Measurement` names its sensor; the filter looks the sensor model up by that name in
the state-space model. A :class:`Stream` is an immutable, validated, time-ordered sequence of
measurements from any number of sensors at any rates. Measurements with equal timestamps keep
the order they were given in.

A stream is stored by columns (times, sensor codes, values padded to the widest measurement),
about 30 bytes per scalar measurement, so a log of millions of ranges costs tens of megabytes;
the :class:`Measurement` objects it yields are made on the fly. Code that walks millions of
measurements reads the columns (:attr:`Stream.times`, :attr:`Stream.codes`,
:attr:`Stream.names`, :attr:`Stream.values`, :attr:`Stream.widths`) instead, and
:meth:`Stream.from_arrays` builds a stream from such columns without any per-row object.

A measurement may carry its own noise standard deviation ``sigma`` (a UWB quality figure, in
the measurement's units; NaN = none): :attr:`Stream.sigmas`. Every filter then uses the
sensor's configured noise with its variance scaled to ``sigma**2``
(:attr:`roboloc.core.schedule.Schedule.upd_rscale`). Only scalar sensors take one.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from itertools import islice
from typing import Any, overload

import numpy as np
from numpy.typing import ArrayLike, NDArray

from roboloc.errors import DataError, ShapeError, TimeOrderError

__all__ = [
    "TIE_RANK",
    "Measurement",
    "Stream",
    "insertion_index",
    "outranked",
    "tie_rank",
    "tie_ranks",
]

TIE_RANK: Mapping[str, int] = {"qr": 0, "baro": 1}
"""The order in which measurement kinds that share a time stamp are processed, lower first;
every other kind ranks 2 (``pipeline.build.merge_stream``, and the streaming engines, which
roll back within their reordering window to keep it). The linear direct measurements come
first: a position fix (``qr``), then the barometer's height. An EKF / UKF takes a linear
update exactly wherever it linearises, and the nonlinear ones after it (ranges, TDOA, RSSI)
then linearise at the corrected state and are gated against it. In the other order one
epoch's ranges could move the state far enough from a 3 mm fix taken at the same instant for
the gate to reject the fix (two_floor's start: its four upper anchors read 1 m long through
the slab, and the first QR fix was gated at NIS 22.8). A linear Kalman filter without a gate
gives the same answer in any order. The particle filter keeps table order (:func:`tie_ranks`)."""


def tie_ranks(stochastic: bool) -> Mapping[str, int]:
    """The tie order of a filter's stream: :data:`TIE_RANK`, or for a stochastic filter (the
    particle filter) none, i.e. table order offline and arrival order online (ranges before
    the fix). The particle filter does not linearise, and measured the other way it lost:
    two_floor PF, 10 seeds, NEES in bounds 0.56 -> 0.33, 6.6x -> 7.6x the bound. Why was not
    isolated: its updates resample as they go, so a 3 mm fix first leaves few distinct
    survivors for the ranges after it, and a fix rejected after the ranges re-initialises it
    around the fix (docs/particle.md). The one rule for ``pipeline.build.tie_rank_for`` (by
    filter name, before the filter is built) and ``filters.online.OnlineFilter`` (by the
    filter's ``stochastic`` flag)."""
    return {} if stochastic else TIE_RANK


def tie_rank(name: str, ranks: Mapping[str, int] = TIE_RANK) -> int:
    """The tie rank of a sensor name (``kind`` or ``kind/key``) in ``ranks`` (others: 2)."""
    return ranks.get(name.split("/", 1)[0], 2)


def outranked(t: float, rank: int, newest_first: Iterable[tuple[float, int]]) -> bool:
    """Whether an event of time ``t`` and tie rank ``rank`` belongs before one already
    applied: among the applied events ``(time, rank)``, newest first, one of time ``t`` ranks
    higher (the streaming engines' rollback for the offline order)."""
    for te, re in newest_first:
        if te != t:
            return False
        if re > rank:
            return True
    return False


def insertion_index(t: float, rank: int, oldest_first: Iterable[tuple[float, int]]) -> int:
    """The index, among the applied events ``(time, rank)`` oldest first, of the first one an
    event of time ``t`` and tie rank ``rank`` goes before (later, or as early and ranked
    higher)."""
    return next(k for k, (te, re) in enumerate(oldest_first) if te > t or (te == t and re > rank))


@dataclass(frozen=True, eq=False)
class Measurement:
    """One measurement (or control input) at time ``t``.

    Parameters
    ----------
    t : float
        Time in seconds on the stream's clock.
    sensor : str
        Name of the sensor model (or control input) in the state-space model.
    z : array_like, shape (m,)
        Measured value; may contain NaN (a missing value, raising or skipped per run option).
    sigma : float, optional
        This measurement's own noise standard deviation (units of ``z``), > 0; NaN (default)
        means none: the sensor's configured noise applies. Scalar sensors only.
    """

    t: float
    sensor: str
    z: NDArray[np.float64]
    sigma: float = math.nan

    def __post_init__(self) -> None:
        t = float(self.t)
        if not np.isfinite(t):
            raise DataError(f"Measurement t: expected a finite time in seconds, got {self.t!r}")
        try:
            sig = float(self.sigma)
        except (TypeError, ValueError):
            raise DataError(
                f"Measurement sigma for sensor {self.sensor!r}: expected a number, got "
                f"{self.sigma!r}"
            ) from None
        if not (math.isnan(sig) or (math.isfinite(sig) and sig > 0.0)):
            raise DataError(
                f"Measurement sigma for sensor {self.sensor!r} at t={t:.6f} s: expected a "
                f"finite standard deviation > 0 (or NaN for none), got {self.sigma!r}"
            )
        object.__setattr__(self, "sigma", sig)
        z = np.asarray(self.z, dtype=np.float64)
        if z.ndim == 0:
            z = z.reshape(1)
        if z.ndim != 1:
            raise ShapeError(
                f"Measurement z for sensor {self.sensor!r}: expected shape (m,), got {z.shape}"
            )
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "z", z)


_CHUNK = 65536  # measurements per block when converting between objects and columns


_NEW = object.__new__


def _measurement(
    t: float, sensor: str, z: NDArray[np.float64], sigma: float = math.nan
) -> Measurement:
    """A Measurement from already validated parts (no checks, no copy)."""
    m: Measurement = _NEW(Measurement)
    # frozen: bypass __setattr__, as __init__ does
    m.__dict__.update(t=t, sensor=sensor, z=z, sigma=sigma)
    return m


def _check_sigmas(sig: NDArray[np.float64], where: str) -> None:
    """DataError naming the first entry that is neither NaN nor a finite number > 0."""
    bad = np.flatnonzero(~(np.isnan(sig) | (np.isfinite(sig) & (sig > 0.0))))
    if bad.size:
        i = int(bad[0])
        raise DataError(
            f"{where}: position {i} has sigma {sig[i]!r}; expected a finite standard "
            "deviation > 0 (or NaN for none)"
        )


def _sigma_column(sig: NDArray[np.float64] | None) -> NDArray[np.float64] | None:
    """The stored form of a sigma column: None when every entry is NaN."""
    if sig is None or not bool(np.any(~np.isnan(sig))):
        return None
    return sig


def _readonly(a: NDArray[Any]) -> NDArray[Any]:
    a.setflags(write=False)
    return a


def _first_back(t: NDArray[np.float64]) -> int:
    """Position of the first time that precedes its predecessor, or -1."""
    if t.size < 2:
        return -1
    back = np.flatnonzero(t[1:] < t[:-1])
    return int(back[0]) + 1 if back.size else -1


class Stream(Sequence[Measurement]):
    """A time-ordered sequence of measurements.

    Parameters
    ----------
    measurements : iterable of Measurement
        Must be in non-decreasing time order; :class:`TimeOrderError` names the first
        offending position otherwise. Use :meth:`merge` to combine per-sensor arrays and
        :meth:`from_arrays` to build a stream from columns.

    Notes
    -----
    The stream keeps columns, not the measurement objects: ``stream[i]`` and iteration return
    new :class:`Measurement` objects whose ``z`` is a read-only view of the stream's values.
    """

    __slots__ = ("_code", "_names", "_sensors", "_sigma", "_t", "_width", "_z")

    _t: NDArray[np.float64]
    _code: NDArray[np.int64]
    _names: tuple[str, ...]
    _z: NDArray[np.float64]
    _width: NDArray[np.int64]
    _sigma: NDArray[np.float64] | None
    _sensors: tuple[str, ...] | None

    def __init__(self, measurements: Iterable[Measurement]):
        if isinstance(measurements, Stream):
            src = measurements
            self._set(src._t, src._code, src._names, src._z, src._width, src._sigma)
            return
        lookup: dict[str, int] = {}
        parts: list[tuple[NDArray[np.float64], NDArray[np.int64], list[NDArray[np.float64]]]]
        parts = []
        sigs: list[NDArray[np.float64]] = []
        it = iter(measurements)
        while True:  # in chunks, so a generator's objects need not all exist at once
            chunk = list(islice(it, _CHUNK))
            if not chunk:
                break
            t = np.fromiter((m.t for m in chunk), dtype=np.float64, count=len(chunk))
            code = np.fromiter(
                (lookup.setdefault(m.sensor, len(lookup)) for m in chunk),
                dtype=np.int64,
                count=len(chunk),
            )
            parts.append((t, code, [m.z for m in chunk]))
            sigs.append(
                np.fromiter(
                    (getattr(m, "sigma", math.nan) for m in chunk),
                    dtype=np.float64,
                    count=len(chunk),
                )
            )
            del chunk
        names = tuple(lookup)
        t_all = np.concatenate([p[0] for p in parts]) if parts else np.zeros(0)
        code_all = np.concatenate([p[1] for p in parts]) if parts else np.zeros(0, np.int64)
        i = _first_back(t_all)
        if i >= 0:
            raise TimeOrderError(
                f"stream position {i} (sensor {names[int(code_all[i])]!r}): t={t_all[i]:.6f} s "
                f"precedes t={t_all[i - 1]:.6f} s of position {i - 1}; measurements must be "
                "time-ordered"
            )
        K = t_all.shape[0]
        width = np.fromiter((z.shape[0] for p in parts for z in p[2]), dtype=np.int64, count=K)
        w = int(width.max()) if K else 0
        z_all = np.full((K, w), np.nan)
        row = 0
        for _, _, zs in parts:
            n = len(zs)
            wp = width[row : row + n]
            if n and w and bool(np.all(wp == w)):
                z_all[row : row + n] = np.concatenate(zs).reshape(n, w)
            else:
                for j, z in enumerate(zs):
                    z_all[row + j, : z.shape[0]] = z
            row += n
        sig = np.concatenate(sigs) if sigs else np.zeros(0)
        _check_sigmas(sig, "Stream")
        self._set(t_all, code_all, names, z_all, width, _sigma_column(sig))

    def _set(
        self,
        t: NDArray[np.float64],
        code: NDArray[np.int64],
        names: tuple[str, ...],
        z: NDArray[np.float64],
        width: NDArray[np.int64],
        sigma: NDArray[np.float64] | None = None,
    ) -> None:
        self._t = _readonly(t)
        self._code = _readonly(code)
        self._names = names
        self._z = _readonly(z)
        self._width = _readonly(width)
        self._sigma = None if sigma is None else _readonly(sigma)
        self._sensors = None

    @classmethod
    def _from_columns(
        cls,
        t: NDArray[np.float64],
        code: NDArray[np.int64],
        names: tuple[str, ...],
        z: NDArray[np.float64],
        width: NDArray[np.int64],
        sigma: NDArray[np.float64] | None = None,
    ) -> Stream:
        out = cls.__new__(cls)
        out._set(t, code, names, z, width, sigma)
        return out

    @classmethod
    def from_arrays(
        cls,
        t: ArrayLike,
        sensor: ArrayLike,
        z: ArrayLike,
        *,
        names: Sequence[str] | None = None,
        width: ArrayLike | None = None,
        sigmas: ArrayLike | None = None,
    ) -> Stream:
        """A stream from columns, without a Python object per measurement.

        Parameters
        ----------
        t : array_like, shape (K,)
            Times, s; finite and non-decreasing (:class:`TimeOrderError` names the first
            position that goes back).
        sensor : array_like, shape (K,)
            Sensor names (str), or integer codes into ``names``.
        z : array_like, shape (K, m) or (K,)
            Values; row i holds measurement i in its first ``width[i]`` entries (the rest is
            ignored). NaN marks a missing value, as in :class:`Measurement`.
        names : sequence of str, optional
            The names the integer codes index (required with codes).
        width : array_like of int, shape (K,), optional
            Length of each measurement, ``0 <= width[i] <= m``; default ``m`` for every row.
        sigmas : array_like, shape (K,), optional
            Per-measurement noise standard deviations (units of z), each > 0 and finite, or
            NaN for none (:attr:`sigmas`); default none.

        Raises
        ------
        ShapeError, DataError, TimeOrderError
            Mismatched lengths, codes outside ``names``, widths outside ``[0, m]``,
            non-finite times, a sigma that is neither NaN nor finite and > 0, time going
            backwards.
        """
        tt = np.array(t, dtype=np.float64)
        if tt.ndim != 1:
            raise ShapeError(f"Stream.from_arrays t: expected shape (K,), got {tt.shape}")
        K = tt.shape[0]
        bad = np.flatnonzero(~np.isfinite(tt))
        if bad.size:
            i = int(bad[0])
            raise DataError(
                f"Stream.from_arrays t: position {i} is not a finite time in seconds ({tt[i]!r})"
            )
        sens = np.asarray(sensor)
        if sens.shape != (K,):
            raise ShapeError(
                f"Stream.from_arrays sensor: expected shape ({K},) like t, got {sens.shape}"
            )
        if sens.dtype.kind in "iu":
            if names is None:
                raise ShapeError("Stream.from_arrays: integer sensor codes need names")
            nm = tuple(str(n) for n in names)
            code = sens.astype(np.int64)
            if K and (code.min() < 0 or code.max() >= len(nm)):
                i = int(np.flatnonzero((code < 0) | (code >= len(nm)))[0])
                raise DataError(
                    f"Stream.from_arrays sensor: position {i} has code {int(code[i])}, outside "
                    f"the {len(nm)} names {list(nm)}"
                )
        else:
            uniq, first, inv = np.unique(sens.astype(str), return_index=True, return_inverse=True)
            order = np.argsort(first, kind="stable")
            rank = np.empty(order.size, dtype=np.int64)
            rank[order] = np.arange(order.size)
            code = rank[inv.ravel()]
            nm = tuple(str(uniq[j]) for j in order)
        zz = np.array(z, dtype=np.float64)
        if zz.ndim == 1:
            zz = zz[:, None]
        if zz.ndim != 2 or zz.shape[0] != K:
            raise ShapeError(
                f"Stream.from_arrays z: expected shape ({K}, m) or ({K},) like t, got {zz.shape}"
            )
        m = zz.shape[1]
        if width is None:
            wd = np.full(K, m, dtype=np.int64)
        else:
            wd = np.array(width, dtype=np.int64)
            if wd.shape != (K,):
                raise ShapeError(
                    f"Stream.from_arrays width: expected shape ({K},) like t, got {wd.shape}"
                )
            out = np.flatnonzero((wd < 0) | (wd > m))
            if out.size:
                i = int(out[0])
                raise DataError(
                    f"Stream.from_arrays width: position {i} has width {int(wd[i])}, expected "
                    f"0..{m} (the columns of z)"
                )
        sg: NDArray[np.float64] | None = None
        if sigmas is not None:
            sg = np.array(sigmas, dtype=np.float64)
            if sg.shape != (K,):
                raise ShapeError(
                    f"Stream.from_arrays sigmas: expected shape ({K},) like t, got {sg.shape}"
                )
            _check_sigmas(sg, "Stream.from_arrays sigmas")
        i = _first_back(tt)
        if i >= 0:
            raise TimeOrderError(
                f"stream position {i} (sensor {nm[int(code[i])]!r}): t={tt[i]:.6f} s precedes "
                f"t={tt[i - 1]:.6f} s of position {i - 1}; measurements must be time-ordered"
            )
        return cls._from_columns(tt, code, nm, zz, wd, _sigma_column(sg))

    @classmethod
    def merge(
        cls,
        per_sensor: Mapping[
            str, tuple[ArrayLike, ArrayLike] | tuple[ArrayLike, ArrayLike, ArrayLike]
        ],
        *,
        sort: bool = True,
    ) -> Stream:
        """Merge per-sensor arrays into one stream.

        Parameters
        ----------
        per_sensor : mapping sensor name -> (t (K,), z (K, m) or (K,)[, sigma (K,)])
            Each sensor's own times must be non-decreasing; the optional third entry is the
            per-measurement noise standard deviation (NaN = none, see :attr:`sigmas`).
        sort : bool
            Stable-sort the merged stream by time (ties keep the mapping's order).
        """
        ts: list[NDArray[np.float64]] = []
        zs: list[NDArray[np.float64]] = []
        ss: list[NDArray[np.float64]] = []
        names = tuple(per_sensor)
        for name, item in per_sensor.items():
            if len(item) not in (2, 3):
                raise ShapeError(
                    f"{name}: expected (t, z) or (t, z, sigma), got a tuple of {len(item)}"
                )
            t, z = item[0], item[1]
            t = np.asarray(t, dtype=np.float64)
            z = np.asarray(z, dtype=np.float64)
            if t.ndim != 1:
                raise ShapeError(f"{name}: expected times of shape (K,), got {t.shape}")
            if z.ndim == 1:
                z = z[:, None]
            if z.shape[0] != t.shape[0]:
                raise ShapeError(
                    f"{name}: expected {t.shape[0]} measurement rows to match the times, "
                    f"got z of shape {z.shape}"
                )
            if z.ndim != 2:
                raise ShapeError(
                    f"Measurement z for sensor {name!r}: expected shape (m,), got {z.shape[1:]}"
                )
            bad = np.flatnonzero(~np.isfinite(t))
            if bad.size:
                raise DataError(
                    f"Measurement t: expected a finite time in seconds, got {t[int(bad[0])]!r}"
                )
            i = _first_back(t)
            if i >= 0:
                raise TimeOrderError(
                    f"{name} row {i}: t={t[i]:.6f} s precedes t={t[i - 1]:.6f} s; "
                    "a sensor's measurements must be time-ordered"
                )
            if len(item) == 3:
                sg = np.array(item[2], dtype=np.float64).reshape(-1)
                if sg.shape != t.shape:
                    raise ShapeError(
                        f"{name}: expected {t.shape[0]} sigmas to match the times, got "
                        f"shape {np.shape(item[2])}"
                    )
                _check_sigmas(sg, f"{name} sigma")
            else:
                sg = np.full(t.shape[0], np.nan)
            ts.append(t)
            zs.append(z)
            ss.append(sg)
        K = sum(t.shape[0] for t in ts)
        w = max((z.shape[1] for z in zs), default=0)
        t_all = np.concatenate(ts) if ts else np.zeros(0)
        code = np.repeat(np.arange(len(names), dtype=np.int64), [t.shape[0] for t in ts])
        width = np.repeat(
            np.array([z.shape[1] for z in zs], dtype=np.int64), [t.shape[0] for t in ts]
        )
        z_all = np.full((K, w), np.nan)
        row = 0
        for z in zs:
            z_all[row : row + z.shape[0], : z.shape[1]] = z
            row += z.shape[0]
        s_all = np.concatenate(ss) if ss else np.zeros(0)
        if sort and K:
            order = np.argsort(t_all, kind="stable")
            t_all, code, width, z_all = t_all[order], code[order], width[order], z_all[order]
            s_all = s_all[order]
        i = _first_back(t_all)
        if i >= 0:
            raise TimeOrderError(
                f"stream position {i} (sensor {names[int(code[i])]!r}): t={t_all[i]:.6f} s "
                f"precedes t={t_all[i - 1]:.6f} s of position {i - 1}; measurements must be "
                "time-ordered"
            )
        return cls._from_columns(
            t_all, code, names, z_all, width.astype(np.int64), _sigma_column(s_all)
        )

    @property
    def times(self) -> NDArray[np.float64]:
        """Times of all measurements, shape (K,) (read-only)."""
        return self._t

    @property
    def codes(self) -> NDArray[np.int64]:
        """Sensor of each measurement as an index into :attr:`names`, shape (K,) (read-only)."""
        return self._code

    @property
    def names(self) -> tuple[str, ...]:
        """The names :attr:`codes` index (may include names with no measurement)."""
        return self._names

    @property
    def values(self) -> NDArray[np.float64]:
        """Measured values, shape (K, m_max) (read-only): row i holds measurement i in its first
        ``widths[i]`` entries, NaN beyond."""
        return self._z

    @property
    def widths(self) -> NDArray[np.int64]:
        """Length of each measurement, shape (K,) (read-only)."""
        return self._width

    @property
    def sigmas(self) -> NDArray[np.float64]:
        """Per-measurement noise standard deviations, shape (K,) (read-only), NaN where a
        measurement has none (all NaN for a stream without a sigma column)."""
        if self._sigma is None:
            return _readonly(np.full(self._t.shape[0], np.nan))
        return self._sigma

    @property
    def has_sigmas(self) -> bool:
        """Whether any measurement carries its own sigma."""
        return self._sigma is not None

    @property
    def sensors(self) -> tuple[str, ...]:
        """Distinct sensor names in order of first appearance."""
        if self._sensors is None:
            if self._code.size:
                used, first = np.unique(self._code, return_index=True)
                order = used[np.argsort(first, kind="stable")]
                self._sensors = tuple(self._names[int(c)] for c in order)
            else:
                self._sensors = ()
        return self._sensors

    def _make(self, i: int) -> Measurement:
        sig = math.nan if self._sigma is None else float(self._sigma[i])
        return _measurement(
            float(self._t[i]), self._names[self._code[i]], self._z[i, : self._width[i]], sig
        )

    def _range(self, lo: int, hi: int) -> list[Measurement]:
        names, mk = self._names, _measurement
        ts = self._t[lo:hi].tolist()
        cs = self._code[lo:hi].tolist()
        wd = self._width[lo:hi]
        block = self._z[lo:hi]
        if wd.size and bool(np.all(wd == block.shape[1])):
            rows = list(block)  # every row at full width: plain row views
        else:
            rows = [r[:w] for r, w in zip(block, wd.tolist(), strict=True)]
        if self._sigma is None:
            return [mk(ts[j], names[cs[j]], rows[j]) for j in range(hi - lo)]
        sg = self._sigma[lo:hi].tolist()
        return [mk(ts[j], names[cs[j]], rows[j], sg[j]) for j in range(hi - lo)]

    def epoch_starts(self) -> NDArray[np.int64]:
        """Stream position of the first measurement of each distinct timestamp, shape (T,)."""
        t = self._t
        if t.size == 0:
            return np.zeros(0, dtype=np.int64)
        new = np.empty(t.size, dtype=bool)
        new[0] = True
        np.not_equal(t[1:], t[:-1], out=new[1:])
        return np.flatnonzero(new).astype(np.int64)

    def epochs(self) -> Iterator[tuple[float, list[Measurement]]]:
        """Yield ``(t, measurements at t)`` for each distinct timestamp in order."""
        starts = self.epoch_starts().tolist()
        ends = [*starts[1:], len(self)]
        for lo, hi in zip(starts, ends, strict=True):
            yield float(self._t[lo]), self._range(lo, hi)

    def __len__(self) -> int:
        return int(self._t.shape[0])

    @overload
    def __getitem__(self, i: int) -> Measurement: ...
    @overload
    def __getitem__(self, i: slice) -> Stream: ...
    def __getitem__(self, i: int | slice) -> Measurement | Stream:
        if isinstance(i, slice):
            lo, hi, step = i.indices(len(self))
            idx = np.arange(lo, hi, step)
            t = self._t[idx]
            if step < 0 and _first_back(t) >= 0:
                j = _first_back(t)
                raise TimeOrderError(
                    f"stream position {j} (sensor {self._names[int(self._code[idx[j]])]!r}): "
                    f"t={t[j]:.6f} s precedes t={t[j - 1]:.6f} s of position {j - 1}; "
                    "measurements must be time-ordered"
                )
            sig = None if self._sigma is None else _sigma_column(self._sigma[idx])
            return Stream._from_columns(
                t, self._code[idx], self._names, self._z[idx], self._width[idx], sig
            )
        k = len(self)
        j = int(i)
        if j < 0:
            j += k
        if not 0 <= j < k:
            raise IndexError(f"stream index {i} out of range for {k} measurements")
        return self._make(j)

    def __iter__(self) -> Iterator[Measurement]:
        step = _CHUNK
        for lo in range(0, len(self), step):
            yield from self._range(lo, min(lo + step, len(self)))

    def __repr__(self) -> str:
        span = f"{self._t[0]:.3f}..{self._t[-1]:.3f} s" if len(self) else "empty"
        return f"Stream({len(self)} measurements, sensors={list(self.sensors)}, {span})"
