"""The grid (histogram) Bayes filter: the recursion eq. 38-39 evaluated on a regular grid.

The belief p(x_t | D_t) is represented by the probability of each cell of a regular 1-D, 2-D or
3-D grid over the *full* state of the motion model (e.g. a position-only random walk in x-y, or
the paper's 1-D model). The prediction (eq. 38) sums over the previous cells with a transition
kernel, either by a convolution for translation-invariant motion (x' = x + d(u, dt) + w, w ~
N(0, Q)) or with an explicit transition matrix for any motion model on a small grid. The update
(eq. 39) multiplies by the likelihood p(z_t | x_t) at the cell centres in the log domain and
normalises; the normaliser is p(z_t | D_{t-1}).

Cells are treated as point masses at their centres: the belief's mean and covariance are the
moments of that discrete distribution (no within-cell variance is added), which reproduces a
Kalman filter to the accuracy of the midpoint rule when the densities are resolved by the grid
(standard deviations of at least about one cell). The covariance the filter *reports*
(:meth:`GridFilter.summary`, the compiled backend's result) is never smaller than one cell
allows, ``resolution^2 / 12`` per axis (:func:`cell_covariance_floor`; the backend records a
``covariance_floor`` RunEvent where it applies), so a belief concentrated in one cell does
not claim a precision the grid cannot have. Probability mass that the motion carries
across the grid boundary is lost; the remaining mass is renormalised and the lost fraction is
reported in :attr:`GridBelief.mass_lost`. Make the grid cover the whole region the state can
reach (e.g. the room) so that this stays negligible.

Online per-anchor range and TDOA biases are estimated by default (:class:`RangeBias`): the
biases are held as a Gaussian given the position, ``N(m + G x, P)``, marginalised out of the
likelihood at each cell and updated from the posterior residuals, so an anchor in NLOS does
not pull the position by its bias, and the position-bias correlation is kept (the reported
covariance admits what the biases leave unknown).

Both steps work on the belief's support box (the cells with non-zero probability), so the cost
follows the cells the belief occupies, not the grid: the 3-D ``two_floor`` example at 0.1 m
(739,200 cells) localizes in 4.4 s of CPU through the compiled backend
(:mod:`roboloc.filters.backends.grid`, which ``run_filter`` picks by default and which equals
this reference to round-off; the whole ``roboloc run`` 8.2 s of CPU, docs/grid.md), against
about 480 s when every step touched every cell.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import logsumexp

from roboloc.core.belief import Gaussian
from roboloc.core.validate import as_vector
from roboloc.errors import (
    ConfigError,
    DataError,
    ModelError,
    NumericalError,
    RobolocError,
    ShapeError,
)
from roboloc.filters.base import BayesFilter, UpdateInfo
from roboloc.models.noise import Gaussian1D
from roboloc.models.sensors import UwbRange, UwbTdoa

__all__ = [
    "DEFAULT_MAX_BYTES",
    "Grid",
    "GridBelief",
    "GridFilter",
    "RangeBias",
    "cell_covariance_floor",
    "grid_bytes_per_cell",
    "range_bias_key",
]

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

_MAX_DIM = 3
_MODES = ("auto", "convolution", "dense")
_DENSE_BLOCK = 1 << 20  # entries of the transition matrix evaluated at once


@dataclass(frozen=True)
class Grid:
    """A regular axis-aligned grid of cells in 1, 2 or 3 dimensions.

    Cell ``i`` along axis ``a`` covers ``[lo[a] + i res[a], lo[a] + (i + 1) res[a])`` and has
    its centre in the middle. Build it with :meth:`regular`.

    Parameters
    ----------
    lo : tuple of float, length d
        Lower corner, state units (m).
    resolution : tuple of float, length d
        Cell size per axis (> 0), state units (m).
    shape : tuple of int, length d
        Number of cells per axis (>= 1).
    """

    lo: tuple[float, ...]
    resolution: tuple[float, ...]
    shape: tuple[int, ...]

    def __post_init__(self) -> None:
        lo = tuple(float(v) for v in self.lo)
        res = tuple(float(v) for v in self.resolution)
        shp = tuple(int(v) for v in self.shape)
        d = len(lo)
        if not 1 <= d <= _MAX_DIM:
            raise ShapeError(f"lo: expected 1 to {_MAX_DIM} axes, got {d}")
        if len(res) != d or len(shp) != d:
            raise ShapeError(
                f"resolution, shape: expected {d} entries like lo, got {len(res)} and {len(shp)}"
            )
        if not all(np.isfinite(lo)):
            raise ConfigError(f"lo: expected finite values, got {lo}")
        if not all(np.isfinite(r) and r > 0.0 for r in res):
            raise ConfigError(f"resolution: expected cell sizes > 0, got {res}")
        if not all(s >= 1 for s in shp):
            raise ConfigError(f"shape: expected >= 1 cell per axis, got {shp}")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "resolution", res)
        object.__setattr__(self, "shape", shp)

    @classmethod
    def regular(cls, lo: ArrayLike, hi: ArrayLike, resolution: ArrayLike) -> Grid:
        """A grid of cells of size ``resolution`` covering the box ``[lo, hi]``.

        Parameters
        ----------
        lo, hi : float or array_like, shape (d,)
            Corners of the region (m), ``lo < hi`` on every axis; d in 1..3.
        resolution : float or array_like, shape (d,)
            Cell size (m), > 0; a scalar applies to every axis.

        Returns
        -------
        Grid
            ``ceil((hi - lo) / resolution)`` cells per axis starting at ``lo``; the last cell
            may extend past ``hi`` by less than one cell. The paper's lab (8.692 m x 5.866 m)
            at 0.05 m has 174 x 118 = 20,532 cells.

        Raises
        ------
        ConfigError
            If a resolution is not positive or ``lo >= hi`` on an axis.
        """
        lo_a = np.atleast_1d(np.asarray(lo, dtype=np.float64))
        hi_a = np.atleast_1d(np.asarray(hi, dtype=np.float64))
        if lo_a.ndim != 1 or hi_a.shape != lo_a.shape:
            raise ShapeError(
                f"lo, hi: expected equal shapes (d,), got {lo_a.shape} and {hi_a.shape}"
            )
        if not 1 <= lo_a.shape[0] <= _MAX_DIM:
            raise ShapeError(f"lo: expected 1 to {_MAX_DIM} axes, got {lo_a.shape[0]}")
        res_a = np.asarray(resolution, dtype=np.float64)
        if res_a.ndim == 0:
            res_a = np.full(lo_a.shape, float(res_a))
        if res_a.shape != lo_a.shape:
            raise ShapeError(
                f"resolution: expected a scalar or shape {lo_a.shape}, got {res_a.shape}"
            )
        if not (np.all(np.isfinite(lo_a)) and np.all(np.isfinite(hi_a))):
            raise ConfigError(f"lo, hi: expected finite corners, got lo={lo_a} hi={hi_a}")
        if np.any(~np.isfinite(res_a) | (res_a <= 0.0)):
            raise ConfigError(f"resolution: expected cell sizes > 0, got {res_a.tolist()}")
        if np.any(lo_a >= hi_a):
            a = int(np.flatnonzero(lo_a >= hi_a)[0])
            raise ConfigError(
                f"lo, hi: expected lo < hi on every axis, got lo[{a}]={lo_a[a]} >= "
                f"hi[{a}]={hi_a[a]}"
            )
        n = np.ceil((hi_a - lo_a) / res_a - 1e-9).astype(np.int64)
        n = np.maximum(n, 1)
        return cls(tuple(lo_a.tolist()), tuple(res_a.tolist()), tuple(int(v) for v in n))

    @property
    def ndim(self) -> int:
        """Number of axes d (the state dimension the grid represents)."""
        return len(self.shape)

    @property
    def n_cells(self) -> int:
        """Total number of cells."""
        return int(np.prod(self.shape))

    @property
    def cell_volume(self) -> float:
        """Cell length / area / volume, prod(resolution) (m^d)."""
        return float(np.prod(self.resolution))

    @property
    def hi(self) -> tuple[float, ...]:
        """Upper corner of the last cell, lo + shape * resolution."""
        return tuple(
            lo + n * r for lo, n, r in zip(self.lo, self.shape, self.resolution, strict=True)
        )

    @cached_property
    def axes(self) -> tuple[Array, ...]:
        """Cell-centre coordinates per axis, shapes (shape[a],)."""
        return tuple(
            np.asarray(lo + (np.arange(n, dtype=np.float64) + 0.5) * r, dtype=np.float64)
            for lo, n, r in zip(self.lo, self.shape, self.resolution, strict=True)
        )

    @cached_property
    def centres(self) -> Array:
        """All cell centres, shape (n_cells, d), in C order of ``shape``."""
        mesh = np.meshgrid(*self.axes, indexing="ij")
        c = np.stack([m.ravel() for m in mesh], axis=-1)
        c.setflags(write=False)
        return c

    def contains(self, x: ArrayLike) -> NDArray[np.bool_]:
        """Whether points ``x (..., d)`` lie inside the grid's extent [lo, hi)."""
        x = np.asarray(x, dtype=np.float64)
        lo = np.asarray(self.lo)
        hi = np.asarray(self.hi)
        return np.asarray(np.all((x >= lo) & (x < hi), axis=-1))


Box = tuple[tuple[int, int], ...]

#: Probabilities below this fraction of the peak after an FFT convolution are FFT round-off,
#: not probabilities, and are set to zero (as ``scipy.signal.fftconvolve`` gives ~1e-16 noise).
_FFT_FLOOR = 1e-13
#: Kernels longer than this (taps per axis) are applied by FFT along the axis.
_DIRECT_TAPS = 64
#: Default memory limit of a grid filter (bytes): see :attr:`GridFilter.max_bytes`.
DEFAULT_MAX_BYTES = 4 * 1024**3


def _slices(box: Box) -> tuple[slice, ...]:
    return tuple(slice(lo, hi) for lo, hi in box)


def _support_box(mask: NDArray[np.bool_]) -> Box | None:
    """Smallest box (lo, hi) per axis holding every True entry of ``mask``; None if none."""
    d = mask.ndim
    box: list[tuple[int, int]] = []
    for a in range(d):
        other = tuple(b for b in range(d) if b != a)
        line = mask.any(axis=other) if other else mask
        idx = np.flatnonzero(line)
        if idx.size == 0:
            return None
        box.append((int(idx[0]), int(idx[-1]) + 1))
    return tuple(box)


def _logsumexp(x: Array) -> float:
    """log(sum(exp(x))) of a flat array, -inf if every entry is -inf."""
    mx = float(x.max()) if x.size else -math.inf
    if not math.isfinite(mx):
        return mx
    return mx + math.log(float(np.exp(x - mx).sum()))


def cell_covariance_floor(cov: Array, resolution: Any) -> NDArray[np.bool_]:
    """Raise covariances (T, d, d) in place so that none is smaller than a cell allows.

    A belief held on cells of size ``r_a`` cannot resolve a position better than a uniform
    distribution over one cell, variance ``r_a^2 / 12`` per axis. With ``D = diag(r^2 / 12)``
    each covariance ``C`` whose whitened form ``M = D^-1/2 C D^-1/2`` has an eigenvalue below 1
    is replaced by ``D^1/2 (M + (1 - lambda_min) I) D^1/2``, the smallest lift along the
    identity that makes ``C >= D`` in the positive semi-definite order.

    Parameters
    ----------
    cov : ndarray, shape (T, d, d) or (d, d)
        Modified in place.
    resolution : array_like, shape (d,)
        Cell sizes (m).

    Returns
    -------
    ndarray of bool, shape (T,) (or a 0-d array for one covariance)
        Where the floor applied.
    """
    c = cov if cov.ndim == 3 else cov[None]
    r = np.asarray(resolution, dtype=np.float64).reshape(-1)
    sd = r / math.sqrt(12.0)
    hit = np.zeros(c.shape[0], dtype=np.bool_)
    for a in range(0, c.shape[0], 8192):
        blk = c[a : a + 8192]
        M = blk / sd[None, :, None] / sd[None, None, :]
        M = 0.5 * (M + np.swapaxes(M, 1, 2))
        lam = np.linalg.eigvalsh(M)[:, 0]
        bad = ~(lam >= 1.0 - 1e-12)
        if np.any(bad):
            idx = np.flatnonzero(bad)
            lift = 1.0 - np.where(np.isfinite(lam[idx]), lam[idx], 0.0)
            blk[idx] += lift[:, None, None] * np.diag(sd * sd)[None]
            hit[a + idx] = True
    return hit if cov.ndim == 3 else hit.reshape(())


def grid_bytes_per_cell(ndim: int) -> int:
    """Working memory of :class:`GridFilter` per grid cell (bytes), used by its memory check.

    At its peak (the prior and the first updates, before any prediction has narrowed the
    belief's support box to the cells it occupies) a run holds, per cell, float64 log
    probabilities of the predicted and the posterior belief, the probabilities (or weights),
    the likelihood, the joint and two convolution work arrays, and up to four arrays of ndim
    values (the grid's and the box's cell centres, the prior's deviations from its mean, the
    sensor's expected measurement): 8 (8 + 4 ndim) bytes, 160 bytes in 3-D. (Measured: the
    3-D two_floor run at 0.1 m, 835,200 cells, peaks about 190 bytes per cell above the
    interpreter's baseline, the log and stream included.)
    """
    return 8 * (8 + 4 * int(ndim))


@dataclass(frozen=True, eq=False)
class GridBelief:
    """A belief on a :class:`Grid`: the log probability of each cell.

    Parameters
    ----------
    grid : Grid
    log_p : array_like, shape grid.shape (or (n_cells,))
        Log probabilities (masses, not densities) of the cells, not necessarily normalised;
        ``-inf`` marks an impossible cell. They are normalised on construction
        (logsumexp = 0).
    mass_lost : float
        Diagnostic set by :meth:`GridFilter.predict`: the fraction of the probability mass
        that the last prediction carried outside the grid (then renormalised away).

    Notes
    -----
    Internally the belief also knows its *support box*: the smallest box of cells outside
    which every ``log_p`` is ``-inf``. The filter works on that box only (a concentrated
    belief on a large 3-D grid touches a few thousand of its cells), which gives the same
    numbers as working on the whole grid, because cells of probability zero contribute
    exactly zero to every sum. Beliefs made by the filter hold only the box; the full
    ``log_p`` array is built on first access.
    """

    grid: Grid
    log_p: Array
    mass_lost: float = 0.0

    def __post_init__(self) -> None:
        if not isinstance(self.grid, Grid):
            raise ConfigError(f"grid: expected a Grid, got {type(self.grid).__name__}")
        lp = np.asarray(self.log_p, dtype=np.float64)
        if lp.shape == (self.grid.n_cells,):
            lp = lp.reshape(self.grid.shape)
        if lp.shape != self.grid.shape:
            raise ShapeError(f"log_p: expected shape {self.grid.shape}, got {lp.shape}")
        if np.any(np.isnan(lp)) or np.any(lp == np.inf):
            raise DataError("log_p: expected log probabilities in [-inf, inf), got NaN or +inf")
        total = float(logsumexp(lp))
        if not np.isfinite(total):
            raise DataError("log_p: every cell has probability zero (all log_p are -inf)")
        object.__setattr__(self, "log_p", lp - total)
        object.__setattr__(self, "mass_lost", float(self.mass_lost))

    def __getattr__(self, name: str) -> Any:
        # Only reached for attributes not set on the instance: the full log_p of a belief
        # held as a support box is materialised here on first access.
        if name == "log_p" and "_sub" in self.__dict__:
            full = np.full(self.grid.shape, -np.inf)
            full[_slices(self.__dict__["_box"])] = self.__dict__["_sub"]
            object.__setattr__(self, "log_p", full)
            return full
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    @classmethod
    def from_probabilities(cls, grid: Grid, p: ArrayLike) -> GridBelief:
        """Build from non-negative cell probabilities ``p`` (any positive total)."""
        pa = np.asarray(p, dtype=np.float64)
        if np.any(pa < 0.0) or not np.all(np.isfinite(pa)):
            raise DataError("p: expected finite probabilities >= 0")
        with np.errstate(divide="ignore"):
            return cls(grid, np.log(pa))

    @classmethod
    def from_gaussian(
        cls, grid: Grid, prior: Gaussian, *, min_mass: float = 1e-9, warn_mass: float = 0.99
    ) -> GridBelief:
        """Evaluate a Gaussian density at the cell centres (times the cell volume).

        A warning is logged when the mean is on the grid but less than ``warn_mass`` of the
        probability is.

        Raises
        ------
        ModelError
            If the dimensions differ or the covariance is singular.
        DataError
            If the Gaussian's mean is outside the grid and less than ``min_mass`` of its
            probability falls on the grid.
        """
        if prior.dim != grid.ndim:
            raise ModelError(
                f"prior: expected a Gaussian of dimension {grid.ndim} (the grid's axes), "
                f"got dimension {prior.dim}"
            )
        try:
            lp = prior.logpdf(grid.centres) + math.log(grid.cell_volume)
        except np.linalg.LinAlgError:
            raise ModelError(
                "prior: the grid filter needs a positive definite prior covariance, got "
                f"{prior.cov.tolist()}"
            ) from None
        mass = float(logsumexp(lp))
        inside = bool(grid.contains(prior.mean))
        if not inside and not mass > math.log(min_mass):
            raise DataError(
                f"prior: mean {prior.mean.tolist()} lies outside the grid [{grid.lo}, {grid.hi}] "
                f"and only {math.exp(mass):.3g} of its probability falls on the grid; enlarge the "
                "grid or move the prior"
            )
        if inside and mass < math.log(warn_mass) and np.isfinite(mass):
            log.warning("prior: only %.3g of the prior's mass falls on the grid", math.exp(mass))
        return cls(grid, lp.reshape(grid.shape))

    @classmethod
    def _trusted(cls, grid: Grid, log_p: Array, mass_lost: float = 0.0) -> GridBelief:
        b = object.__new__(cls)
        object.__setattr__(b, "grid", grid)
        object.__setattr__(b, "log_p", log_p)
        object.__setattr__(b, "mass_lost", mass_lost)
        return b

    @classmethod
    def _from_box(cls, grid: Grid, box: Box, sub: Array, mass_lost: float = 0.0) -> GridBelief:
        """A normalised belief that is -inf outside ``box``; ``sub`` = log_p[box]."""
        b = object.__new__(cls)
        object.__setattr__(b, "grid", grid)
        object.__setattr__(b, "mass_lost", mass_lost)
        object.__setattr__(b, "_box", box)
        object.__setattr__(b, "_sub", sub)
        return b

    def _boxed(self) -> tuple[Box, Array]:
        """(support box, log_p inside it); computed once from log_p if not known."""
        d = self.__dict__
        if "_sub" not in d:
            lp = d["log_p"]
            box = _support_box(lp > -np.inf)
            if box is None:  # unreachable for a normalised belief; keep the whole grid
                box = tuple((0, n) for n in self.grid.shape)
            object.__setattr__(self, "_box", box)
            object.__setattr__(self, "_sub", lp[_slices(box)])
        return d["_box"], d["_sub"]

    @property
    def range_bias(self) -> dict[tuple[Any, ...], tuple[float, float]]:
        """Online range-bias estimates (:class:`RangeBias`): bias slot (see
        :func:`range_bias_key`) -> marginal (mean (m), variance (m^2)) of the bias under this
        belief, ``m + G E[x]`` and ``P_aa + G_a Cov[x] G_a^T``; empty when none is
        estimated."""
        st: _BiasState | None = self.__dict__.get("_bias")
        if st is None:
            return {}
        mean, cov = self._moments()
        Sw = cov + _cell_var(self.grid)
        mu = st.m + st.G @ mean
        var = np.diag(st.P) + np.einsum("ai,ij,aj->a", st.G, Sw, st.G)
        return {k: (float(mu[i]), float(var[i])) for i, k in enumerate(st.keys)}

    def _with_bias(self, bias: _BiasState | None) -> GridBelief:
        """This belief (the same object) with its range-bias state set; returns self."""
        if bias is not None:
            object.__setattr__(self, "_bias", bias)
        return self

    @property
    def support(self) -> tuple[slice, ...]:
        """Slices of the smallest box of cells outside which every probability is zero."""
        return _slices(self._boxed()[0])

    @property
    def dim(self) -> int:
        """State dimension d."""
        return self.grid.ndim

    @property
    def p(self) -> Array:
        """Cell probabilities, shape grid.shape, summing to one."""
        return np.exp(self.log_p)

    @property
    def density(self) -> Array:
        """Density estimate p / cell_volume at the cell centres (1 / m^d), shape grid.shape."""
        return self.p / self.grid.cell_volume

    def _moments(self) -> tuple[Array, Array]:
        d = self.__dict__
        if "_mom" not in d:
            box, sub = self._boxed()
            object.__setattr__(self, "_mom", _box_moments(self.grid, box, np.exp(sub)))
        return d["_mom"]

    @property
    def mean(self) -> Array:
        """Mean of the cell distribution (paper eq. 40 as a sum), shape (d,)."""
        return self._moments()[0].copy()

    @property
    def cov(self) -> Array:
        """Covariance of the cell distribution (point masses at the centres), shape (d, d)."""
        return self._moments()[1].copy()

    def map_estimate(self) -> Array:
        """Centre of the most probable cell, shape (d,)."""
        box, sub = self._boxed()
        idx = np.unravel_index(int(np.argmax(sub)), sub.shape)
        return np.array(
            [self.grid.axes[a][box[a][0] + int(i)] for a, i in enumerate(idx)], dtype=np.float64
        )


def _box_moments(grid: Grid, box: Box, w: Array) -> tuple[Array, Array]:
    """Mean (d,) and covariance (d, d) of point masses ``w`` at the centres of ``box``.

    Sums over marginals: the 1-D marginals give the mean and the variances, the 2-D
    marginals the covariances; w is not renormalised (it sums to one up to round-off).
    """
    d = grid.ndim
    x = [grid.axes[a][lo:hi] for a, (lo, hi) in enumerate(box)]
    pair: dict[tuple[int, int], Array] = {}
    if d == 1:
        marg = [w]
    elif d == 2:
        pair[(0, 1)] = w
        marg = [w.sum(axis=1), w.sum(axis=0)]
    else:
        pair[(0, 1)] = w.sum(axis=2)
        pair[(0, 2)] = w.sum(axis=1)
        pair[(1, 2)] = w.sum(axis=0)
        marg = [pair[(0, 1)].sum(axis=1), pair[(0, 1)].sum(axis=0), pair[(0, 2)].sum(axis=0)]
    mean = np.array([float(marg[a] @ x[a]) for a in range(d)])
    dx = [x[a] - mean[a] for a in range(d)]
    cov = np.empty((d, d))
    for a in range(d):
        cov[a, a] = float(marg[a] @ (dx[a] * dx[a]))
        for b in range(a + 1, d):
            cov[a, b] = cov[b, a] = float(dx[a] @ pair[(a, b)] @ dx[b])
    return mean, cov


#: Regulariser of the position covariance in the range-bias regressions, as a fraction of the
#: within-cell variance resolution^2 / 12: it only keeps the matrix invertible when the belief
#: sits in one cell. (The full within-cell variance would be wrong here: the belief is the
#: point masses, and with it the linear-Gaussian test drifted by 4 % of an sd in 4 epochs.)
_BIAS_REG = 1e-9


def _cell_var(grid: Grid) -> Array:
    """The regulariser diag(_BIAS_REG resolution^2 / 12), shape (d, d) (m^2)."""
    r = np.asarray(grid.resolution, dtype=np.float64)
    return np.diag(_BIAS_REG * r * r / 12.0)


@dataclass(frozen=True, eq=False)
class _BiasState:
    """Range biases given the position, ``b | x ~ N(m + G x, P)`` (:class:`RangeBias`).

    ``keys`` (B,) name the slots (:func:`range_bias_key`), ``m`` (B,) m, ``G`` (B, d) m/m,
    ``P`` (B, B) m^2. A slot is added at its first accepted range as ``N(0, sigma0^2)``,
    independent of the rest.
    """

    keys: tuple[tuple[Any, ...], ...]
    m: Array
    G: Array
    P: Array

    def with_slot(self, key: tuple[Any, ...], var0: float) -> tuple[_BiasState, int]:
        """This state with slot ``key`` present (added as N(0, var0)); and its index."""
        if key in self.keys:
            return self, self.keys.index(key)
        B, d = self.G.shape
        P = np.zeros((B + 1, B + 1))
        P[:B, :B] = self.P
        P[B, B] = var0
        G = np.vstack([self.G, np.zeros((1, d))])
        return _BiasState((*self.keys, key), np.append(self.m, 0.0), G, P), B


def _is_translation(motion: Any, d: int, u: Array | None, dt: float) -> bool:
    if not bool(getattr(motion, "is_linear", False)):
        return False
    try:
        F = np.asarray(motion.F(np.zeros(d), u, dt), dtype=np.float64)
    except (TypeError, ValueError, NotImplementedError, np.linalg.LinAlgError):
        return False  # a model without a usable F is simply not a translation
    return F.shape == (d, d) and bool(np.array_equal(F, np.eye(d)))


@dataclass(frozen=True, eq=False)
class _Kernel:
    """A prediction kernel on integer cell offsets (see :meth:`GridFilter._kernel`).

    ``axes`` holds one 1-D kernel per axis when the kernel is their outer product (diagonal
    noise covariance), else None and ``full`` the d-D kernel; ``lo`` (d,) is the offset of
    the first element; ``fft_floor`` whether the whole-grid FFT convolution (the method
    ``scipy.signal.choose_conv_method`` picks for this grid and kernel) would be used, whose
    round-off floor is then applied.
    """

    axes: tuple[Array, ...] | None
    full: Array
    lo: NDArray[np.int64]
    fft_floor: bool


def _conv_axis(arr: Array, axis: int, k: Array, g0: int, n_grid: int) -> tuple[Array, int] | None:
    """Full convolution of ``arr`` with ``k`` along ``axis``, clipped to the grid.

    Full-output index i sits at grid index g0 + i; the result covers grid indices
    [out_lo, out_lo + length) within [0, n_grid). Returns (result, out_lo), or None when
    nothing of it lies on the grid.
    """
    from scipy import signal  # 0.1 s to import, only for grid runs

    n = arr.shape[axis]
    L = k.shape[0]
    out_lo = max(0, g0)
    out_hi = min(n_grid, g0 + n + L - 1)
    if out_hi <= out_lo:
        return None
    m = out_hi - out_lo
    if L > _DIRECT_TAPS:
        shp = [1] * arr.ndim
        shp[axis] = L
        full = signal.fftconvolve(arr, k.reshape(shp), mode="full", axes=axis)
        sl = [slice(None)] * arr.ndim
        sl[axis] = slice(out_lo - g0, out_hi - g0)
        return np.ascontiguousarray(full[tuple(sl)]), out_lo
    shape = list(arr.shape)
    shape[axis] = m
    out = np.zeros(shape)
    tmp = np.empty_like(arr)
    src = [slice(None)] * arr.ndim
    dst = [slice(None)] * arr.ndim
    for j in range(L):
        # input i lands on grid index g0 + i + j, i.e. local output index g0 + i + j - out_lo
        i0 = max(0, out_lo - g0 - j)
        i1 = min(n, m + out_lo - g0 - j)
        if i1 <= i0:
            continue
        src[axis] = slice(i0, i1)
        dst[axis] = slice(i0 + g0 + j - out_lo, i1 + g0 + j - out_lo)
        t = tmp[tuple(src)]
        np.multiply(arr[tuple(src)], k[j], out=t)
        out[tuple(dst)] += t
    return out, out_lo


@dataclass(frozen=True)
class RangeBias:
    """Online per-anchor range bias of the grid filter, marginalised (not a grid axis).

    Each UWB anchor's ranges carry an unknown bias ``b_a``, ``z = h(x) + b_a + e``, with
    ``e ~ N(noise.bias, sigma^2)`` the sensor's Gaussian noise. The grid cannot hold one more
    axis per anchor, so the biases are held *given the position* as a linear-Gaussian
    conditional, ``b | x ~ N(m + G x, P)`` (``m`` (B,), ``G`` (B, d), ``P`` (B, B)): the
    position-bias correlation that the ranges create is kept (a Rao-Blackwellised point-mass
    filter, Smidl & Gasperin 2013, FUSION, with the conditional mean projected onto an affine
    function of x after every step, assumed-density filtering):

    * update likelihood (exact marginal over ``b_a`` given x): ``p(z | x) = N(z; h(x) + m_a +
      G_a x, sigma^2 + P_aa)`` at every cell, so ``S`` and the gate see the bias uncertainty;
    * bias update: given x the update is linear, ``K = P[:, a] / (sigma^2 + P_aa)``; the
      residual ``z - h(x) - m_a - G_a x`` is fitted by least squares under the posterior by
      an affine function of x, which updates ``m`` and ``G``; ``P <- P - K P[a, :]`` plus
      ``K K^T`` times the variance the fit leaves (the bias marginal has the exact posterior
      mean and variance);
    * prediction: the joint of (b, x') is moment-matched, ``G' = G S S'^-1`` with ``S``,
      ``S'`` the belief's covariance before and after, and a random walk ``P <- P + walk^2
      dt`` (off by default);
    * a Gaussian prior given to :meth:`GridFilter.initialize` is widened by ``sigma0^2`` per
      axis (``widen_prior``): a prior computed from the first ranges as if they had no bias
      (``roboloc run``'s multilateration) is otherwise overconfident by about the biases'
      effect on the position (paper_lab seed 0: 0.27 m off at sd 0.076 m, and the first QR
      fixes gated out).

    An earlier form kept the biases as a product of independent marginals ``N(b_a; mu_a,
    P_a)``, dropping the position-bias correlation: where the geometry confounds a bias with
    the position (the paper's lab, the robot near the centre: the bias of the east anchor
    against x), the position was reported about 0.07 m sd while 0.4 m off (NEES in bounds 0.03
    over the default campaign's 2-D UWB grid runs); keeping the correlation gives sd ~0.1 m,
    RMSE 0.22 m, NEES in bounds 0.72 (20 runs; tests/test_grid_consistency.py). ``walk``
    defaults to 0 here (static biases); ``roboloc run`` passes ``bias.range_walk`` (0.05
    m/sqrt(s), as for the Gaussian filters' bias states), which keeps the time-varying NLOS
    error of the paper's lab consistent (NEES in bounds 0.88, RMSE 0.29 m; the ``corridor``
    example 0.97 and 0.19 m against 0.33 and 0.32 m static). In 3-D, with the anchors above
    the tag, a bias common to all anchors is confounded with the height, and by default
    (``max_dims = 2``) a 3-D grid estimates no biases.

    A bias starts at ``N(0, sigma0^2)`` at the anchor's first accepted range (relative to the
    sensor's known ``noise.bias``); a gated range changes nothing. UWB ranges
    (:class:`~roboloc.models.sensors.UwbRange`, scale 0) and TDOA range differences
    (:class:`~roboloc.models.sensors.UwbTdoa`, one bias per pair: the NLOS excess of either
    anchor) with Gaussian noise carry a bias; sensors to the same anchor or pair (same
    positions, dims, tag height) share it.

    Parameters
    ----------
    sigma0 : float
        Prior standard deviation of each bias (m), > 0. Default 0.3 m, as ``[bias]
        range_sigma0`` of ``roboloc run``.
    walk : float
        Random-walk intensity (m/sqrt(s)), >= 0. Default 0 (static biases; see above).
    widen_prior : bool
        Widen a Gaussian prior by ``sigma0^2`` per axis (default True).
    max_dims : int
        Biases are estimated on grids of at most this many axes (default 2: off in 3-D, see
        above).
    """

    sigma0: float = 0.3
    walk: float = 0.0
    widen_prior: bool = True
    max_dims: int = 2

    def __post_init__(self) -> None:
        s0, w = float(self.sigma0), float(self.walk)
        if not (math.isfinite(s0) and s0 > 0.0):
            raise ConfigError(f"range_bias.sigma0: expected a standard deviation > 0 m, got {s0!r}")
        if not (math.isfinite(w) and w >= 0.0):
            raise ConfigError(f"range_bias.walk: expected an intensity >= 0, got {w!r}")
        object.__setattr__(self, "sigma0", s0)
        object.__setattr__(self, "walk", w)
        object.__setattr__(self, "widen_prior", bool(self.widen_prior))
        if int(self.max_dims) < 1:
            raise ConfigError(f"range_bias.max_dims: expected >= 1, got {self.max_dims!r}")
        object.__setattr__(self, "max_dims", int(self.max_dims))


def range_bias_key(sensor: Any) -> tuple[Any, ...] | None:
    """The bias slot of ``sensor`` under :class:`RangeBias`, or None if it carries none:
    ``("range", anchor, dims, tag_height)`` of a :class:`UwbRange` with scale 0, ``("tdoa",
    anchor_a, anchor_b, dims, tag_height)`` of a :class:`UwbTdoa`, each with Gaussian noise."""
    if not isinstance(getattr(sensor, "noise", None), Gaussian1D):
        return None
    if isinstance(sensor, UwbRange) and float(sensor.scale) == 0.0:
        return ("range", tuple(sensor.anchor), int(sensor.dims), float(sensor.tag_height))
    if isinstance(sensor, UwbTdoa):
        a, b = tuple(sensor.anchor_a), tuple(sensor.anchor_b)
        return ("tdoa", a, b, int(sensor.dims), float(sensor.tag_height))
    return None


@dataclass(frozen=True, eq=False)
class GridFilter(BayesFilter):
    """Grid (histogram) Bayes filter, eq. 38 (prediction) and eq. 39 (update).

    Parameters
    ----------
    grid : Grid
        The cells; their axes are the full state of the motion model.
    mode : {"auto", "convolution", "dense"}
        Transition kernel for eq. 38. ``"convolution"``: the motion must be linear with
        ``F = I`` (x' = x + d(u, dt) + w, w ~ N(0, Q)); the belief is shifted by d with sub-cell
        accuracy and convolved with the Gaussian kernel of Q (full covariance). ``"dense"``: an
        explicit N x N transition matrix from ``motion.logpdf(x_new_cells, x_old_cells, u,
        dt)``, for any motion model on a small grid, O(N^2). ``"auto"`` uses convolution when
        the motion is a translation and dense otherwise.
    max_dense_cells : int
        Largest grid (number of cells) for which the dense mode is allowed.
    truncate : float
        Half-width of the convolution kernel in standard deviations.
    max_bytes : float
        Memory limit (bytes): a grid whose working memory, ``n_cells`` x
        :func:`grid_bytes_per_cell` (``ndim``), exceeds it is refused with a
        :class:`~roboloc.errors.ConfigError` stating the estimate. Default 4 GiB.
    range_bias : RangeBias or None
        Online per-anchor range biases, marginalised (see :class:`RangeBias`); on by default
        for 1-D and 2-D grids (an uncalibrated UWB anchor in NLOS is biased by decimetres,
        which a position-only grid otherwise turns into a position error it is confident
        about). None: off, the plain recursion eq. 38-39.

    Notes
    -----
    Cost. Both steps work on the belief's support box (the smallest box of cells with
    non-zero probability, see :class:`GridBelief`), so a concentrated belief on a large 3-D
    grid costs in proportion to the cells it occupies, not to the grid. The convolution with a
    diagonal noise covariance is applied as one 1-D convolution per axis (the Gaussian kernel
    is their outer product), O(N_box sum_a L_a) for L_a taps; kernels are cached per (shift,
    covariance). A kernel whose whole-grid convolution would be done by FFT (the method
    ``scipy.signal.choose_conv_method`` picks) keeps that path's round-off floor: cells below
    1e-13 of the peak are set to zero, which is what bounds the support box.
    """

    grid: Grid
    mode: str = "auto"
    max_dense_cells: int = 2500
    truncate: float = 6.0
    max_bytes: float = DEFAULT_MAX_BYTES
    range_bias: RangeBias | None = field(default_factory=RangeBias)

    def __post_init__(self) -> None:
        if not isinstance(self.grid, Grid):
            raise ConfigError(f"grid: expected a Grid, got {type(self.grid).__name__}")
        if self.mode not in _MODES:
            raise ConfigError(f"mode: expected one of {_MODES}, got {self.mode!r}")
        if int(self.max_dense_cells) < 1:
            raise ConfigError(f"max_dense_cells: expected >= 1, got {self.max_dense_cells}")
        if not (np.isfinite(self.truncate) and self.truncate > 0):
            raise ConfigError(
                f"truncate: expected a positive number of sigmas, got {self.truncate}"
            )
        if not (math.isfinite(float(self.max_bytes)) and float(self.max_bytes) > 0):
            raise ConfigError(f"max_bytes: expected a positive number, got {self.max_bytes}")
        per = grid_bytes_per_cell(self.grid.ndim)
        need = self.grid.n_cells * per
        if need > float(self.max_bytes):
            raise ConfigError(
                f"grid: {self.grid.n_cells:,} cells ({' x '.join(map(str, self.grid.shape))} at "
                f"{', '.join(f'{r:g}' for r in self.grid.resolution)} m) x {per} bytes = "
                f"{need / 1024**3:.3g} GiB exceeds the grid filter's memory limit max_bytes = "
                f"{float(self.max_bytes) / 1024**3:.3g} GiB; use a coarser resolution or "
                "smaller bounds"
            )
        if self.range_bias is not None and not isinstance(self.range_bias, RangeBias):
            raise ConfigError(
                f"range_bias: expected a RangeBias or None, got {type(self.range_bias).__name__}"
            )
        object.__setattr__(self, "_kernels", {})
        object.__setattr__(self, "_centres", {})

    @property
    def bias_model(self) -> RangeBias | None:
        """:attr:`range_bias` where it applies (a grid of at most ``range_bias.max_dims``
        axes), else None."""
        rb = self.range_bias
        return rb if rb is not None and self.grid.ndim <= rb.max_dims else None

    # ------------------------------------------------------------------ contract
    def initialize(self, prior: Any, rng: np.random.Generator | None = None) -> GridBelief:
        """The belief on the grid from a Gaussian (its density at the cells) or a GridBelief.

        With :attr:`range_bias` (``widen_prior``) a Gaussian's covariance is first widened by
        ``sigma0^2`` per axis (see :class:`RangeBias`).

        Raises
        ------
        ModelError
            If the prior's dimension is not the grid's.
        DataError
            If the prior puts (essentially) no mass on the grid.
        ConfigError
            If a GridBelief lives on another grid, or the prior is of another type.
        """
        if isinstance(prior, GridBelief):
            if prior.grid != self.grid:
                raise ConfigError(
                    f"prior: GridBelief is on grid {prior.grid}, the filter's grid is {self.grid}"
                )
            return prior
        if isinstance(prior, Gaussian):
            rb = self.bias_model
            if rb is not None and rb.widen_prior:
                widened = prior.cov + rb.sigma0**2 * np.eye(prior.dim)
                # the widening itself may put a few % of the mass beyond a 1 m margin
                wide = Gaussian(prior.mean, widened)
                return GridBelief.from_gaussian(self.grid, wide, warn_mass=0.9)
            return GridBelief.from_gaussian(self.grid, prior)
        raise ConfigError(f"prior: expected a Gaussian or a GridBelief, got {type(prior).__name__}")

    def transition_mode(self, motion: Any, u: Array | None, dt: float) -> str:
        """The kernel :meth:`predict` uses for ``motion``: ``"convolution"`` or ``"dense"``.

        Raises
        ------
        ModelError
            If ``mode="convolution"`` but the motion is not linear with F = I.
        ConfigError
            If the dense mode is needed but the grid exceeds ``max_dense_cells``.
        """
        d = self.grid.ndim
        self._check_motion(motion)
        translation = _is_translation(motion, d, u, dt)
        if self.mode == "convolution":
            if not translation:
                raise ModelError(
                    f"motion: mode='convolution' needs a linear motion with F = I on the grid's "
                    f"{d} states (x' = x + B u + w); {type(motion).__name__} is not; use "
                    "mode='dense' on a small grid"
                )
            return "convolution"
        if self.mode == "auto" and translation:
            return "convolution"
        N = self.grid.n_cells
        limit = int(self.max_dense_cells)
        if limit < N:
            raise ConfigError(
                f"grid: {N} cells exceed max_dense_cells={self.max_dense_cells} for the dense "
                f"transition matrix ({N}x{N}) that {type(motion).__name__} needs; use "
                "mode='convolution' with a translation-invariant motion (linear, F = I, e.g. a "
                "random walk) or a coarser grid"
            )
        return "dense"

    def predict(
        self,
        belief: GridBelief,
        motion: Any,
        u: Array | None,
        dt: float,
        rng: np.random.Generator | None = None,
    ) -> tuple[GridBelief, None]:
        """Prediction eq. 38: p(x_t | D_{t-1}) = sum_cells p(x_t | x_{t-1}) p(x_{t-1} | D_{t-1}).

        Parameters
        ----------
        belief : GridBelief
        motion : MotionModel
            Dimension equal to the grid's.
        u : ndarray (k,) or None
            Control input.
        dt : float
            Time step, s.
        rng : ignored (the grid filter is deterministic)

        Returns
        -------
        predicted : GridBelief
            With ``mass_lost`` = the fraction carried outside the grid (renormalised away).
        cross : None
            The grid filter is not smoothable.

        Raises
        ------
        NumericalError
            If all the probability mass leaves the grid.
        """
        self._check_belief(belief)
        mode = self.transition_mode(motion, u, dt)
        if mode == "convolution":
            conv = self._predict_convolution(belief, motion, u, dt)
            if conv is None:
                raise NumericalError(
                    "predict: all probability mass left the grid; enlarge the grid"
                )
            box, p_sub = conv
            total = float(p_sub.sum())
            if not total > 0.0:
                raise NumericalError(
                    "predict: all probability mass left the grid; enlarge the grid"
                )
            inner = _support_box(p_sub > 0.0)
            assert inner is not None  # total > 0
            if any(lo > 0 or hi < n for (lo, hi), n in zip(inner, p_sub.shape, strict=True)):
                p_sub = np.ascontiguousarray(p_sub[_slices(inner)])
                box = tuple(
                    (b0 + lo, b0 + hi) for (b0, _), (lo, hi) in zip(box, inner, strict=True)
                )
            with np.errstate(divide="ignore"):
                lp = np.log(p_sub)
            lp -= math.log(total)
            lost = max(0.0, 1.0 - total)
            if lost > 1e-3:
                log.debug("predict: %.3g of the probability mass left the grid", lost)
            out = GridBelief._from_box(self.grid, box, lp, lost)
            return out._with_bias(self._predicted_bias(belief, out, dt)), None
        lp_un = self._predict_dense(belief, motion, u, dt)
        total_log = float(logsumexp(lp_un))
        if not np.isfinite(total_log):
            raise NumericalError("predict: all probability mass left the grid; enlarge the grid")
        lost = max(0.0, 1.0 - math.exp(total_log))
        if lost > 1e-3:
            log.debug("predict: %.3g of the probability mass left the grid", lost)
        out = GridBelief._trusted(self.grid, lp_un - total_log, lost)
        return out._with_bias(self._predicted_bias(belief, out, dt)), None

    def _predicted_bias(self, belief: GridBelief, pred: GridBelief, dt: float) -> _BiasState | None:
        """The range biases given the predicted position (:class:`RangeBias`).

        With ``b | x ~ N(m + G x, P)`` before and ``x' = x + d + w`` (w independent of b),
        the joint of (b, x') is matched by a Gaussian: ``Cov(b, x') = G S`` with ``S`` the
        belief's covariance, so ``G' = G S S'^-1``, ``m' = m + G E[x] - G' E[x']`` and ``P' =
        P + G S G^T - G' S' G'^T + walk^2 dt I`` (S, S' the cell moments plus the tiny
        regulariser ``D = diag(1e-9 resolution^2 / 12)``, which keeps them invertible).
        """
        st: _BiasState | None = belief.__dict__.get("_bias")
        rb = self.bias_model
        if st is None or rb is None:
            return None
        D = _cell_var(self.grid)
        x0, c0 = belief._moments()
        x1, c1 = pred._moments()
        S0 = c0 + D
        S1 = c1 + D
        GS = st.G @ S0
        G1 = np.asarray(np.linalg.solve(S1, GS.T).T, dtype=np.float64)
        m1 = st.m + st.G @ x0 - G1 @ x1
        P1 = st.P + GS @ st.G.T - G1 @ S1 @ G1.T
        P1 = 0.5 * (P1 + P1.T)
        P1[np.diag_indices_from(P1)] += rb.walk * rb.walk * float(dt)
        return _BiasState(st.keys, m1, G1, P1)

    def update(
        self,
        belief: GridBelief,
        sensor: Any,
        z: Array,
        rng: np.random.Generator | None = None,
        gate: float | None = None,
    ) -> tuple[GridBelief, UpdateInfo]:
        """Update eq. 39: p(x_t | D_t) = p(z_t | x_t) p(x_t | D_{t-1}) / p(z_t | D_{t-1}).

        Parameters
        ----------
        belief : GridBelief
            Predicted belief.
        sensor : SensorModel
            ``logpdf(z, x (N, d))`` gives the likelihood at the cell centres; ``h`` and ``R``
            give the innovation statistics. Both are evaluated on the cells of the belief's
            support box only (every other cell has probability zero).
        z : ndarray (m,)
        rng : ignored
        gate : float, optional
            Chi-square threshold on the NIS; a measurement above it is rejected and the belief
            returned unchanged.

        Returns
        -------
        posterior : GridBelief
        info : UpdateInfo
            ``innovation = z - E[h(x)]`` (through ``sensor.residual`` if defined),
            ``S = Cov[h(x)] + R`` under the predicted belief, the NIS, and
            ``loglik = log p(z | D_{t-1}) = log sum_cells p(z | c_i) P_i``, a density in z
            (the cell probabilities P_i are density times cell volume).

        Raises
        ------
        ModelError
            If the sensor expects another state dimension.
        NumericalError
            If the measurement has zero likelihood wherever the belief has mass, or the
            sensor's logpdf is NaN or +inf on a cell of the support box.
        """
        self._check_belief(belief)
        rb = self.bias_model
        key = range_bias_key(sensor) if rb is not None else None
        st: _BiasState | None = belief.__dict__.get("_bias")
        if key is None:
            post, info, _ = self._update(belief, sensor, z, gate)
            return (post._with_bias(st) if post is not belief else post), info
        assert rb is not None
        if st is None:
            st = _BiasState((), np.zeros(0), np.zeros((0, self.grid.ndim)), np.zeros((0, 0)))
        st1, a = st.with_slot(key, rb.sigma0**2)
        sig2 = float(sensor.noise.sigma) ** 2
        Paa = float(st1.P[a, a])
        # p(z | x) = N(z; h(x) + m_a + G_a x, sigma^2 + P_aa), h(x) holding the noise bias
        off = (float(st1.m[a]), st1.G[a].copy())
        eff = dataclasses.replace(
            sensor, noise=Gaussian1D(math.sqrt(sig2 + Paa), float(sensor.noise.bias))
        )
        post, info, hx = self._update(belief, eff, z, gate, off)
        if not info.accepted:
            return post, info
        post._with_bias(self._updated_bias(post, st1, a, sig2, hx[:, 0], z))
        return post, info

    def _updated_bias(
        self, post: GridBelief, st: _BiasState, a: int, sig2: float, e: Array, z: Array
    ) -> _BiasState:
        """The biases after an accepted range of slot ``a`` (:class:`RangeBias`).

        Given x the update of b is linear: ``K = P[:, a] / (sigma^2 + P_aa)``, ``mu(x) <-
        mu(x) + K r(x)`` with the residual ``r(x) = z - e(x)``, ``e(x) = h(x) + m_a + G_a x``,
        ``P <- P - K P[a, :]``. The residual is projected onto an affine function of x by
        least squares under the posterior, ``r ~ r_bar + g (x - x_bar)`` with ``g = (Cov[x] +
        D)^-1 Cov[x, r]``, and the variance it leaves, ``Var[r] - g Cov[x, r]``, is added as
        ``K K^T``: the bias marginal keeps the exact posterior mean and variance.
        """
        box, sub = post._boxed()
        w = np.exp(sub.reshape(-1))
        c = self._box_centres(box)
        zf = float(np.asarray(z, dtype=np.float64).reshape(-1)[0])
        r = zf - e
        xb = w @ c
        rb_ = float(w @ r)
        dx = c - xb
        dr = r - rb_
        Sw = (dx * w[:, None]).T @ dx + _cell_var(self.grid)
        cxr = (w * dr) @ dx
        vr = float(w @ (dr * dr))
        g = np.linalg.solve(Sw, cxr)
        v = vr - float(g @ cxr)
        K = st.P[:, a] / (sig2 + st.P[a, a])
        m = st.m + K * (rb_ - float(g @ xb))
        G = st.G + np.outer(K, g)
        P = st.P - np.outer(K, st.P[a, :]) + v * np.outer(K, K)
        P = 0.5 * (P + P.T)
        return _BiasState(st.keys, m, G, P)

    def _update(
        self,
        belief: GridBelief,
        sensor: Any,
        z: Array,
        gate: float | None,
        off: tuple[float, Array] | None = None,
    ) -> tuple[GridBelief, UpdateInfo, Array]:
        """Eq. 39 with ``sensor`` as given; also returns h at the box's cells (n_box, m).

        ``off = (m_a, G_a)`` adds ``m_a + G_a x`` to the (scalar) h at each cell, the sensor's
        logpdf then being that of its noise at ``z - h(x) - m_a - G_a x`` (a range bias given
        the position, :class:`RangeBias`)."""
        sd = getattr(sensor, "state_dim", None)
        if sd is not None and int(sd) != self.grid.ndim:
            raise ModelError(
                f"sensor: expects a state of dimension {sd}, the grid has {self.grid.ndim} axes"
            )
        m = int(sensor.dim)
        zv = as_vector(z, "z", m)
        box, sub = belief._boxed()
        c = self._box_centres(box)
        try:
            hx = np.asarray(sensor.h(c), dtype=np.float64).reshape(c.shape[0], m)
            if off is None:
                ll = np.asarray(sensor.logpdf(zv, c), dtype=np.float64)
            else:
                hx = hx + (off[0] + c @ off[1])[:, None]
                mean = float(sensor.noise.mean)  # h holds the noise mean
                ll = np.asarray(sensor.noise.logpdf(zv[0] - hx[:, 0] + mean), dtype=np.float64)
        except RobolocError:
            raise
        except (ValueError, IndexError) as exc:
            raise ModelError(
                f"sensor: {type(sensor).__name__} cannot be evaluated on the grid's "
                f"{self.grid.ndim}-D cell centres (shape {c.shape}): {exc}"
            ) from exc
        if ll.shape != (c.shape[0],):
            raise ModelError(
                f"sensor: logpdf(z, x) returned shape {ll.shape} for x of shape {c.shape}; "
                f"expected ({c.shape[0]},) (is the sensor for a {self.grid.ndim}-D state?)"
            )
        if np.any(np.isnan(ll)) or np.any(ll == np.inf):
            raise NumericalError("update: sensor.logpdf returned NaN or +inf on the grid")
        lp = sub.reshape(-1)
        w = np.exp(lp)
        zhat = w @ hx
        dh = hx - zhat
        S = (dh * w[:, None]).T @ dh + np.asarray(sensor.R(None), dtype=np.float64).reshape(m, m)
        S = 0.5 * (S + S.T)
        resid = getattr(sensor, "residual", None)
        innov = np.asarray(resid(zv, zhat) if resid is not None else zv - zhat, dtype=np.float64)
        try:
            nis = float(innov @ np.linalg.solve(S, innov))
        except np.linalg.LinAlgError:
            raise NumericalError(
                f"update: innovation covariance S is singular: {S.tolist()}"
            ) from None
        joint = lp + ll
        loglik = _logsumexp(joint)
        if gate is not None and nis > gate:
            return belief, UpdateInfo(innov, S, nis, loglik, accepted=False), hx
        if not np.isfinite(loglik):
            raise NumericalError(
                f"update: measurement z={zv.tolist()} has zero likelihood on every cell with "
                "probability; the grid cannot represent this posterior"
            )
        joint -= loglik
        post = GridBelief._from_box(self.grid, box, joint.reshape(sub.shape))
        return post, UpdateInfo(innov, S, nis, loglik, accepted=True), hx

    def summary(self, belief: GridBelief) -> tuple[Array, Array]:
        """Mean (d,) and covariance (d, d) of the cell distribution, the covariance no smaller
        than one cell allows (:func:`cell_covariance_floor`)."""
        cov = np.array(belief.cov, dtype=np.float64)
        cell_covariance_floor(cov, self.grid.resolution)
        return belief.mean, cov

    # ------------------------------------------------------------------ kernels
    def _check_motion(self, motion: Any) -> None:
        md = int(motion.dim)
        if md != self.grid.ndim:
            raise ModelError(
                f"motion: {type(motion).__name__} has state dimension {md}, the grid has "
                f"{self.grid.ndim} axes; the grid must span the motion model's full state"
            )

    def _check_belief(self, belief: Any) -> None:
        if not isinstance(belief, GridBelief):
            raise ConfigError(f"belief: expected a GridBelief, got {type(belief).__name__}")
        if belief.grid is not self.grid and belief.grid != self.grid:
            raise ConfigError(
                f"belief: lives on grid {belief.grid}, the filter's grid is {self.grid}"
            )

    def _box_centres(self, box: Box) -> Array:
        """Cell centres of ``box``, shape (n_box, d), C order; the last few are cached."""
        cache: dict[Box, Array] = self.__dict__["_centres"]
        c = cache.get(box)
        if c is None:
            ax = [self.grid.axes[a][lo:hi] for a, (lo, hi) in enumerate(box)]
            mesh = np.meshgrid(*ax, indexing="ij")
            c = np.stack([g.ravel() for g in mesh], axis=-1)
            c.setflags(write=False)
            if len(cache) >= 4:
                cache.clear()
            cache[box] = c
        return c

    def _kernel(self, d_cells: Array, Q_cells: Array) -> _Kernel:
        """Transition kernel on integer cell offsets (cached per shift and covariance).

        ``d_cells`` (d,) is the displacement and ``Q_cells`` (d, d) the noise covariance in cell
        units. When the noise is resolved (every standard deviation >= 1/2 cell) the Gaussian
        N(delta - d, Q) is sampled at the offsets and normalised, which keeps the mean and
        covariance to the accuracy of the midpoint rule. Otherwise the Gaussian is sampled
        around the integer part of d and the fractional part is applied by (multi)linear
        interpolation, which preserves the mean exactly. With a diagonal Q the kernel is the
        outer product of one normalised 1-D kernel per axis.
        """
        key = (d_cells.tobytes(), Q_cells.tobytes())
        cache: dict[tuple[bytes, bytes], _Kernel] = self.__dict__["_kernels"]
        kern = cache.get(key)
        if kern is None:
            kern = self._make_kernel(d_cells, Q_cells)
            if len(cache) >= 64:
                cache.clear()
            cache[key] = kern
        return kern

    def _make_kernel(self, d_cells: Array, Q_cells: Array) -> _Kernel:
        from scipy import signal  # 0.1 s to import, only for grid runs

        nd = d_cells.shape[0]
        sig = np.sqrt(np.maximum(np.diag(Q_cells), 0.0))
        lam_min = float(np.linalg.eigvalsh(Q_cells)[0]) if np.any(Q_cells) else 0.0
        resolved = lam_min >= 0.25
        half = np.ceil(self.truncate * sig).astype(np.int64) + 1
        if resolved:
            centre = d_cells
            lo = np.floor(centre - half).astype(np.int64)
            hi = np.ceil(centre + half).astype(np.int64)
            Qr = Q_cells
            base = np.zeros(nd)
            frac = np.zeros(nd)
        else:
            base = np.floor(d_cells)
            frac = d_cells - base
            centre = np.zeros(nd)
            lo = -half
            hi = half.copy()
            Qr = Q_cells + 1e-12 * np.eye(nd)
        separable = bool(np.all(Qr[~np.eye(nd, dtype=bool)] == 0.0))
        axes: tuple[Array, ...] | None = None
        if separable:
            ks = []
            for a in range(nd):
                off = np.arange(lo[a], hi[a] + 1, dtype=np.float64) - centre[a]
                e = -0.5 * off * off / Qr[a, a]
                k = np.exp(e - e.max())
                k /= k.sum()
                if not resolved:
                    k = np.convolve(k, np.array([1.0 - frac[a], frac[a]]))
                ks.append(k)
            axes = tuple(ks)
            full = axes[0]
            for k in axes[1:]:
                full = np.multiply.outer(full, k)
        else:
            grids = np.meshgrid(
                *[np.arange(a, b + 1, dtype=np.float64) for a, b in zip(lo, hi, strict=True)],
                indexing="ij",
            )
            off = np.stack(grids, axis=-1) - centre
            expo = -0.5 * np.einsum("...i,ij,...j->...", off, np.linalg.inv(Qr), off)
            full = np.exp(expo - expo.max())
            full /= full.sum()
            if not resolved:
                tent = np.ones((2,) * nd)
                for a in range(nd):
                    shp = [1] * nd
                    shp[a] = 2
                    tent = tent * np.array([1.0 - frac[a], frac[a]]).reshape(shp)
                full = np.asarray(signal.convolve(full, tent, mode="full", method="direct"))
        zero = np.float64(0.0)
        method = signal.choose_conv_method(
            np.broadcast_to(zero, self.grid.shape),
            np.broadcast_to(zero, full.shape),
            mode="full",
        )
        off_lo = lo + base.astype(np.int64)
        return _Kernel(axes, np.asarray(full), off_lo, method == "fft")

    def _predict_convolution(
        self, belief: GridBelief, motion: Any, u: Array | None, dt: float
    ) -> tuple[Box, Array] | None:
        """Predicted probabilities on their box (unnormalised), or None if all left the grid."""
        from scipy import signal  # 0.1 s to import, only for grid runs

        nd = self.grid.ndim
        res = np.asarray(self.grid.resolution)
        disp = np.asarray(motion.f(np.zeros(nd), u, dt), dtype=np.float64).reshape(nd)
        Q = np.asarray(motion.Q(np.zeros(nd), u, dt), dtype=np.float64).reshape(nd, nd)
        kern = self._kernel(disp / res, Q / np.outer(res, res))
        box, sub = belief._boxed()
        p = np.exp(sub)
        new_box: list[tuple[int, int]] = []
        if kern.axes is not None:
            out = p
            for a in range(nd):
                g0 = box[a][0] + int(kern.lo[a])
                r = _conv_axis(out, a, kern.axes[a], g0, self.grid.shape[a])
                if r is None:
                    return None
                out, o_lo = r
                new_box.append((o_lo, o_lo + out.shape[a]))
        else:
            method = signal.choose_conv_method(p, kern.full, mode="full")
            full = signal.convolve(p, kern.full, mode="full", method=method)
            src: list[slice] = []
            for a, n in enumerate(self.grid.shape):
                g0 = box[a][0] + int(kern.lo[a])  # full index i sits at grid index g0 + i
                j0 = max(0, g0)
                j1 = min(n, g0 + full.shape[a])
                if j1 <= j0:
                    return None
                src.append(slice(j0 - g0, j1 - g0))
                new_box.append((j0, j1))
            out = np.ascontiguousarray(full[tuple(src)])
        np.maximum(out, 0.0, out=out)
        if kern.fft_floor:
            # the whole-grid FFT path's round-off is ~1e-16 of the peak; values below this
            # floor are not probabilities
            out[out < _FFT_FLOOR * out.max()] = 0.0
        return tuple(new_box), out

    def _predict_dense(self, belief: GridBelief, motion: Any, u: Array | None, dt: float) -> Array:
        c = self.grid.centres
        N, nd = c.shape
        lp_old = belief.log_p.ravel()
        out = np.empty(N)
        rows = max(1, _DENSE_BLOCK // N)  # bound the memory of one block of the N x N matrix
        for r0 in range(0, N, rows):
            r1 = min(N, r0 + rows)
            x_new = np.broadcast_to(c[r0:r1, None, :], (r1 - r0, N, nd))
            x_old = np.broadcast_to(c[None, :, :], (r1 - r0, N, nd))
            try:
                logT = np.asarray(motion.logpdf(x_new, x_old, u, dt), dtype=np.float64)
            except RobolocError:
                raise
            except (ValueError, IndexError) as exc:
                raise ModelError(
                    f"motion: {type(motion).__name__}.logpdf cannot be evaluated on the grid's "
                    f"{nd}-D cell centres: {exc}"
                ) from exc
            if logT.shape != (r1 - r0, N):
                raise ModelError(
                    f"motion: logpdf(x_new, x_old) returned shape {logT.shape} for inputs of "
                    f"shape {x_new.shape}; expected ({r1 - r0}, {N})"
                )
            if np.any(np.isnan(logT)) or np.any(logT == np.inf):
                raise NumericalError("predict: motion.logpdf returned NaN or +inf on the grid")
            out[r0:r1] = logsumexp(logT + lp_old[None, :], axis=1)
        return np.asarray(out + math.log(self.grid.cell_volume)).reshape(self.grid.shape)
