"""Streamed rows to ``(t, sensor, z)`` without a table per row.

A log table's builder (:data:`roboloc.pipeline.build.TABLE_BUILDERS`, or the motion kind's
own) is the one definition of how its rows become measurements. Every builder that
``roboloc run`` uses maps one row to one measurement whose time is the row's time plus a
constant (a QR fix's latency) and whose value is an affine function of the row's numbers (a
calibrated range divided by its scale, an IMU reading minus its bias, ...), the same for every
row with the same ids. :class:`RowConverter` learns that map once per stream key (table, ids
and the columns present) by running the builder on probe rows, checks it on one more probe,
and then converts each row with a few multiplications. A builder that is not of that form (one
that merges rows, e.g. the 3-D inertial kind's averaged IMU controls) fails the check and its
rows go through the builder one at a time, as before.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from roboloc.errors import DataError, RobolocError
from roboloc.io.log import TABLES

__all__ = ["Column", "RowConverter", "Rows", "frame"]

logger = logging.getLogger(__name__)

Array = NDArray[np.float64]
Converted = list[tuple[float, str, Array, float]]
"""Measurements of a row: (t, sensor name, z, sigma (NaN = none))."""

_REL = 1e-12  # tolerance of the affine check, relative to the values' size


class Column:
    """The part of a pandas Series the table builders use, over one small list."""

    __slots__ = ("_v",)

    def __init__(self, values: Any) -> None:
        self._v = values

    def to_numpy(self, dtype: Any = None) -> Any:
        return np.asarray(self._v, dtype=dtype)

    def astype(self, kind: Any) -> Column:
        return Column([kind(x) for x in self._v])

    def tolist(self) -> list[Any]:
        return list(self._v)


class Rows:
    """The part of a DataFrame the table builders use, for the rows of one table."""

    __slots__ = ("_cols",)

    def __init__(self, cols: dict[str, list[Any]]) -> None:
        self._cols = cols

    @property
    def columns(self) -> list[str]:
        return list(self._cols)

    def __getitem__(self, name: str) -> Column:
        return Column(self._cols[name])

    def __len__(self) -> int:
        return len(self._cols["t"])


def frame(rows: list[dict[str, Any]]) -> Rows:
    """A :class:`Rows` of rows that have the same columns."""
    return Rows({c: [r[c] for r in rows] for c in rows[0]})


@dataclass(frozen=True)
class _Affine:
    name: str
    shift: float  # t_measurement - t_row, s
    cols: tuple[str, ...]  # numeric columns the value depends on (t excluded)
    A: Array  # (m, len(cols))
    b: Array  # (m,)
    scalar: tuple[float, float] | None  # (a, b) when m == 1 and one column
    sigma: float  # the measurement's sigma = the row's sigma times this (NaN: not used)


Builder = Callable[[Any, Any, dict[str, Any]], list[tuple[Any, Any, Any]]]


class RowConverter:
    """Convert rows of the run's tables with the run's builders (see the module docstring).

    Parameters
    ----------
    builders : mapping table -> builder
    ctx : BuildContext
        What the builders were given when the run was planned.
    """

    def __init__(self, builders: Mapping[str, Builder], ctx: Any) -> None:
        self._builders = builders
        self._ctx = ctx
        self._maps: dict[tuple[Any, ...], _Affine | None] = {}
        self.n_slow = 0

    def through_builder(self, table: str, rows: list[dict[str, Any]]) -> Converted:
        """The rows' measurements from the table's builder (the reference conversion)."""
        try:
            parts = self._builders[table](self._ctx, frame(rows), {})
        except RobolocError as exc:
            raise DataError(f"{table}: {exc}") from None
        except (KeyError, ValueError, TypeError, IndexError) as exc:
            raise DataError(
                f"{table}: row cannot be converted ({type(exc).__name__}: {exc})"
            ) from None
        out: Converted = []
        for part in parts:
            t_part, names, z = part
            zz = np.asarray(z, dtype=np.float64)
            sig = getattr(part, "sigma", None)  # a builder's per-row sigmas (sigma_part)
            for k in range(len(names)):
                sk = math.nan if sig is None else float(sig[k])
                out.append((float(t_part[k]), str(names[k]), np.array(zz[k], dtype=np.float64), sk))
        return out

    def convert(self, table: str, row: dict[str, Any]) -> Converted:
        """The measurements of one parsed row (``parse_row``'s columns)."""
        spec = TABLES[table]
        key = (table, tuple(row.get(c) for c in spec.ids), frozenset(row))
        try:
            aff = self._maps[key]
        except KeyError:
            aff = self._maps[key] = self._learn(table, row)
        if aff is None:
            self.n_slow += 1
            return self.through_builder(table, [row])
        t = row["t"] + aff.shift
        sig = math.nan if aff.sigma != aff.sigma else row["sigma"] * aff.sigma
        if aff.scalar is not None:
            a, b = aff.scalar
            return [(t, aff.name, np.array([a * row[aff.cols[0]] + b]), sig)]
        v = np.array([row[c] for c in aff.cols], dtype=np.float64)
        return [(t, aff.name, aff.A @ v + aff.b, sig)]

    @staticmethod
    def _shift(t_in: list[float], t_out: list[float]) -> float | None:
        """The constant c of t_out = t_in + c: the shift written with 12 significant digits
        when it reproduces every probe exactly (a latency of 0.35 s gives t - 0.35, bit for
        bit), else the raw one within round-off; None when the time map is not a shift."""
        raw = t_out[0] - t_in[0]
        for c in (float(f"{raw:.12g}"), raw):
            if all(a + c == b for a, b in zip(t_in, t_out, strict=True)):
                return c
        if all(abs(a + raw - b) <= _REL * (1.0 + abs(b)) for a, b in zip(t_in, t_out, strict=True)):
            return raw
        return None

    def _learn(self, table: str, row: dict[str, Any]) -> _Affine | None:
        spec = TABLES[table]
        cols = tuple(c for c in row if c != "t" and c not in spec.ids)
        base = dict(row)
        probes = [base, {**base, "t": base["t"] + 1.0}]
        for c in cols:
            probes.append({**base, c: base[c] + 1.0})
        check = {**base, "t": base["t"] + 0.375}
        for k, c in enumerate(cols):
            check[c] = base[c] + 0.5 + 0.25 * k
        probes.append(check)
        out = self.through_builder(table, probes)
        if len(out) != len(probes) or len({o[1] for o in out}) != 1:
            logger.debug("stream: %s rows go through the builder (not one row per row)", table)
            return None
        name = out[0][1]
        z0 = out[0][2]
        shift = self._shift([p["t"] for p in probes], [o[0] for o in out])
        if shift is None or not np.array_equal(out[1][2], z0):
            logger.debug("stream: %s rows go through the builder (time map)", table)
            return None
        A = np.column_stack([out[2 + k][2] - z0 for k in range(len(cols))]) if cols else None
        A = np.zeros((z0.shape[0], 0)) if A is None else A
        v0 = np.array([base[c] for c in cols], dtype=np.float64)
        b = z0 - A @ v0
        vc = np.array([check[c] for c in cols], dtype=np.float64)
        zc = out[-1][2]
        scale = 1.0 + float(np.max(np.abs(zc), initial=0.0)) + float(np.max(np.abs(z0)))
        if np.max(np.abs(A @ vc + b - zc), initial=0.0) > _REL * scale:
            logger.debug("stream: %s rows go through the builder (not affine)", table)
            return None
        sig = self._sigma_factor(row, probes, out)
        if sig is None:
            logger.debug("stream: %s rows go through the builder (sigma map)", table)
            return None
        used = tuple(c for k, c in enumerate(cols) if np.any(A[:, k] != 0.0))
        A = A[:, [cols.index(c) for c in used]] if used else np.zeros((z0.shape[0], 0))
        scalar = (float(A[0, 0]), float(b[0])) if A.shape == (1, 1) else None
        return _Affine(name, shift, used, np.ascontiguousarray(A), b, scalar, sig)

    @staticmethod
    def _sigma_factor(
        row: dict[str, Any], probes: list[dict[str, Any]], out: Converted
    ) -> float | None:
        """f of sigma_out = f sigma_row (NaN when the builder gives no sigma: none is used),
        None when the builder's sigmas are not of that form."""
        outs = [o[3] for o in out]
        if all(x != x for x in outs):
            return math.nan
        if "sigma" not in row:
            return None
        f = outs[0] / row["sigma"]
        for p, o in zip(probes, outs, strict=True):
            if not abs(p["sigma"] * f - o) <= _REL * (1.0 + abs(o)):
                return None
        return f
