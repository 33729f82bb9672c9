"""Input checks shared by beliefs, models and filters.

Each check raises a :class:`~roboloc.errors.RobolocError` subclass whose message names the
argument, the expected and the received value. They are called at the boundary (constructors,
public step functions); hot kernels skip them.
"""

from __future__ import annotations

import math
import numbers
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from roboloc.errors import DataError, ModelError, RobolocError, ShapeError

__all__ = ["as_covariance", "as_finite", "as_matrix", "as_real", "as_vector", "wrap_angle"]

_SYM_RTOL = 1e-9


def _floats(x: ArrayLike, name: str) -> NDArray[np.float64]:
    """``x`` as a float64 array; text, ragged nesting or objects are a :class:`DataError`
    naming ``name`` (not NumPy's ``ValueError`` / ``TypeError``)."""
    try:
        return np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as exc:
        shown = repr(x)
        shown = shown if len(shown) <= 60 else shown[:57] + "..."
        raise DataError(f"{name}: expected numbers, got {shown} ({exc})") from None


def as_vector(x: ArrayLike, name: str, n: int | None = None) -> NDArray[np.float64]:
    """Return ``x`` as a finite float64 vector of shape ``(n,)``."""
    a = _floats(x, name)
    if a.ndim == 0:
        a = a.reshape(1)
    if a.ndim != 1:
        raise ShapeError(f"{name}: expected shape ({n if n is not None else 'n'},), got {a.shape}")
    if n is not None and a.shape[0] != n:
        raise ShapeError(f"{name}: expected shape ({n},), got {a.shape}")
    if not np.all(np.isfinite(a)):
        bad = int(np.flatnonzero(~np.isfinite(a))[0])
        raise DataError(f"{name}: expected finite values, got {a[bad]} at index {bad}")
    return a


def as_matrix(
    x: ArrayLike, name: str, shape: tuple[int | None, int | None] = (None, None)
) -> NDArray[np.float64]:
    """Return ``x`` as a finite float64 matrix; ``None`` in ``shape`` accepts any size."""
    a = _floats(x, name)
    if a.ndim == 0 and shape == (1, 1):
        a = a.reshape(1, 1)
    want = tuple("?" if s is None else s for s in shape)
    if a.ndim != 2 or any(s is not None and a.shape[i] != s for i, s in enumerate(shape)):
        raise ShapeError(f"{name}: expected shape {want}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise DataError(f"{name}: expected finite values, got {a[~np.isfinite(a)][0]}")
    return a


def as_covariance(
    x: ArrayLike, name: str, n: int | None = None, *, allow_singular: bool = True
) -> NDArray[np.float64]:
    """Return ``x`` as a symmetric positive semi-definite ``(n, n)`` covariance.

    A scalar is accepted for ``n == 1``. Symmetry is checked to a relative tolerance of 1e-9;
    semi-definiteness by the smallest eigenvalue (``allow_singular``) or by a Cholesky
    factorisation (positive definite required).
    """
    a = _floats(x, name)
    if a.ndim == 0 and (n is None or n == 1):
        a = a.reshape(1, 1)
    a = as_matrix(a, name, (n, n))
    if a.shape[0] != a.shape[1]:
        raise ShapeError(f"{name}: expected a square matrix, got {a.shape}")
    scale = max(float(np.max(np.abs(a))), 1e-300)
    asym = float(np.max(np.abs(a - a.T)))
    if asym > _SYM_RTOL * scale:
        i, j = np.unravel_index(int(np.argmax(np.abs(a - a.T))), a.shape)
        raise ModelError(
            f"{name}: expected a symmetric matrix, got {name}[{i},{j}]={a[i, j]!r} but "
            f"{name}[{j},{i}]={a[j, i]!r}"
        )
    a = 0.5 * (a + a.T)
    if allow_singular:
        lo = float(np.linalg.eigvalsh(a)[0]) if a.size else 0.0
        if lo < -1e-10 * scale:
            raise ModelError(
                f"{name}: expected a positive semi-definite matrix, "
                f"got smallest eigenvalue {lo:.3g}"
            )
    else:
        try:
            np.linalg.cholesky(a)
        except np.linalg.LinAlgError:
            lo = float(np.linalg.eigvalsh(a)[0])
            raise ModelError(
                f"{name}: expected a positive definite matrix, got smallest eigenvalue {lo:.3g}"
            ) from None
    return a


def as_finite(x: ArrayLike, name: str) -> NDArray[np.float64]:
    """Return ``x`` as float64, raising :class:`DataError` on NaN / inf."""
    a = _floats(x, name)
    if not np.all(np.isfinite(a)):
        idx = tuple(int(i) for i in np.argwhere(~np.isfinite(a))[0])
        raise DataError(f"{name}: expected finite values, got {a[idx]} at index {idx}")
    return a


def as_real(
    value: Any,
    name: str,
    *,
    nonneg: bool = False,
    positive: bool = False,
    error: type[RobolocError] = ModelError,
) -> float:
    """Return ``value`` as a finite float, raising ``error`` (default :class:`ModelError`)
    naming ``name`` when it is not a real number, not finite, or violates ``nonneg`` /
    ``positive``. Booleans are refused."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise error(f"{name}: expected a real number, got {type(value).__name__} {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise error(f"{name}: expected a finite number, got {v}")
    if nonneg and v < 0.0:
        raise error(f"{name}: expected a value >= 0, got {v}")
    if positive and v <= 0.0:
        raise error(f"{name}: expected a value > 0, got {v}")
    return v


def wrap_angle(a: ArrayLike) -> NDArray[np.float64]:
    """Wrap angles (rad) to [-pi, pi)."""
    return np.asarray((np.asarray(a, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi)
