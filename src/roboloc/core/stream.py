"""Measurements and the time-ordered, multi-rate stream the run loop consumes.

A :class:`Measurement` names its sensor; the filter looks the sensor model up by that name in
the state-space model. A :class:`Stream` is an immutable, validated, time-ordered sequence of
measurements from any number of sensors at any rates. Measurements with equal timestamps keep
the order they were given in.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import overload

import numpy as np
from numpy.typing import ArrayLike, NDArray

from roboloc.errors import DataError, ShapeError, TimeOrderError

__all__ = ["Measurement", "Stream"]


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
    """

    t: float
    sensor: str
    z: NDArray[np.float64]

    def __post_init__(self) -> None:
        t = float(self.t)
        if not np.isfinite(t):
            raise DataError(f"Measurement t: expected a finite time in seconds, got {self.t!r}")
        z = np.asarray(self.z, dtype=np.float64)
        if z.ndim == 0:
            z = z.reshape(1)
        if z.ndim != 1:
            raise ShapeError(
                f"Measurement z for sensor {self.sensor!r}: expected shape (m,), got {z.shape}"
            )
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "z", z)


class Stream(Sequence[Measurement]):
    """A time-ordered sequence of measurements.

    Parameters
    ----------
    measurements : iterable of Measurement
        Must be in non-decreasing time order; :class:`TimeOrderError` names the first
        offending position otherwise. Use :meth:`merge` to combine per-sensor arrays.
    """

    __slots__ = ("_items", "_t")

    def __init__(self, measurements: Iterable[Measurement]):
        items = tuple(measurements)
        t = np.fromiter((m.t for m in items), dtype=np.float64, count=len(items))
        if t.size > 1:
            back = np.flatnonzero(np.diff(t) < 0)
            if back.size:
                i = int(back[0]) + 1
                raise TimeOrderError(
                    f"stream position {i} (sensor {items[i].sensor!r}): t={t[i]:.6f} s precedes "
                    f"t={t[i - 1]:.6f} s of position {i - 1}; measurements must be time-ordered"
                )
        self._items = items
        self._t = t

    @classmethod
    def merge(
        cls, per_sensor: Mapping[str, tuple[ArrayLike, ArrayLike]], *, sort: bool = True
    ) -> Stream:
        """Merge per-sensor arrays into one stream.

        Parameters
        ----------
        per_sensor : mapping sensor name -> (t (K,), z (K, m) or (K,))
            Each sensor's own times must be non-decreasing.
        sort : bool
            Stable-sort the merged stream by time (ties keep the mapping's order).
        """
        out: list[Measurement] = []
        for name, (t, z) in per_sensor.items():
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
            back = np.flatnonzero(np.diff(t) < 0)
            if back.size:
                i = int(back[0]) + 1
                raise TimeOrderError(
                    f"{name} row {i}: t={t[i]:.6f} s precedes t={t[i - 1]:.6f} s; "
                    "a sensor's measurements must be time-ordered"
                )
            out.extend(Measurement(float(ti), name, zi) for ti, zi in zip(t, z, strict=True))
        if sort:
            order = np.argsort(np.array([m.t for m in out]), kind="stable")
            out = [out[i] for i in order]
        return cls(out)

    @property
    def times(self) -> NDArray[np.float64]:
        """Times of all measurements, shape (K,)."""
        return self._t

    @property
    def sensors(self) -> tuple[str, ...]:
        """Distinct sensor names in order of first appearance."""
        return tuple(dict.fromkeys(m.sensor for m in self._items))

    def epochs(self) -> Iterator[tuple[float, list[Measurement]]]:
        """Yield ``(t, measurements at t)`` for each distinct timestamp in order."""
        i, n = 0, len(self._items)
        while i < n:
            j = i + 1
            while j < n and self._t[j] == self._t[i]:
                j += 1
            yield float(self._t[i]), list(self._items[i:j])
            i = j

    def __len__(self) -> int:
        return len(self._items)

    @overload
    def __getitem__(self, i: int) -> Measurement: ...
    @overload
    def __getitem__(self, i: slice) -> Stream: ...
    def __getitem__(self, i: int | slice) -> Measurement | Stream:
        if isinstance(i, slice):
            return Stream(self._items[i])
        return self._items[i]

    def __iter__(self) -> Iterator[Measurement]:
        return iter(self._items)

    def __repr__(self) -> str:
        span = f"{self._t[0]:.3f}..{self._t[-1]:.3f} s" if len(self) else "empty"
        return f"Stream({len(self)} measurements, sensors={list(self.sensors)}, {span})"
