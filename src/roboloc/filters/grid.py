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
(standard deviations of at least about one cell). Probability mass that the motion carries
across the grid boundary is lost; the remaining mass is renormalised and the lost fraction is
reported in :attr:`GridBelief.mass_lost`. Make the grid cover the whole region the state can
reach (e.g. the room) so that this stays negligible.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import signal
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

__all__ = ["Grid", "GridBelief", "GridFilter"]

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

    @classmethod
    def from_probabilities(cls, grid: Grid, p: ArrayLike) -> GridBelief:
        """Build from non-negative cell probabilities ``p`` (any positive total)."""
        pa = np.asarray(p, dtype=np.float64)
        if np.any(pa < 0.0) or not np.all(np.isfinite(pa)):
            raise DataError("p: expected finite probabilities >= 0")
        with np.errstate(divide="ignore"):
            return cls(grid, np.log(pa))

    @classmethod
    def from_gaussian(cls, grid: Grid, prior: Gaussian, *, min_mass: float = 1e-9) -> GridBelief:
        """Evaluate a Gaussian density at the cell centres (times the cell volume).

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
        if inside and mass < math.log(0.99) and np.isfinite(mass):
            log.warning("prior: only %.3g of the prior's mass falls on the grid", math.exp(mass))
        return cls(grid, lp.reshape(grid.shape))

    @classmethod
    def _trusted(cls, grid: Grid, log_p: Array, mass_lost: float = 0.0) -> GridBelief:
        b = object.__new__(cls)
        object.__setattr__(b, "grid", grid)
        object.__setattr__(b, "log_p", log_p)
        object.__setattr__(b, "mass_lost", mass_lost)
        return b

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

    @property
    def mean(self) -> Array:
        """Mean of the cell distribution (paper eq. 40 as a sum), shape (d,)."""
        return np.asarray(self.p.ravel() @ self.grid.centres)

    @property
    def cov(self) -> Array:
        """Covariance of the cell distribution (point masses at the centres), shape (d, d)."""
        w = self.p.ravel()
        c = self.grid.centres
        dlt = c - w @ c
        out = (dlt * w[:, None]).T @ dlt
        return np.asarray(0.5 * (out + out.T))

    def map_estimate(self) -> Array:
        """Centre of the most probable cell, shape (d,)."""
        return np.asarray(self.grid.centres[int(np.argmax(self.log_p))].copy())


def _is_translation(motion: Any, d: int, u: Array | None, dt: float) -> bool:
    if not bool(getattr(motion, "is_linear", False)):
        return False
    try:
        F = np.asarray(motion.F(np.zeros(d), u, dt), dtype=np.float64)
    except (TypeError, ValueError, NotImplementedError, np.linalg.LinAlgError):
        return False  # a model without a usable F is simply not a translation
    return F.shape == (d, d) and bool(np.array_equal(F, np.eye(d)))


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
        accuracy and convolved with the Gaussian kernel of Q (full covariance) by FFT or direct
        convolution, O(N log N). ``"dense"``: an explicit N x N transition matrix from
        ``motion.logpdf(x_new_cells, x_old_cells, u, dt)``, for any motion model on a small
        grid, O(N^2). ``"auto"`` uses convolution when the motion is a translation and dense
        otherwise.
    max_dense_cells : int
        Largest grid (number of cells) for which the dense mode is allowed.
    truncate : float
        Half-width of the convolution kernel in standard deviations.
    """

    grid: Grid
    mode: str = "auto"
    max_dense_cells: int = 2500
    truncate: float = 6.0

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

    # ------------------------------------------------------------------ contract
    def initialize(self, prior: Any, rng: np.random.Generator | None = None) -> GridBelief:
        """The belief on the grid from a Gaussian (its density at the cells) or a GridBelief.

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
            p_new = self._predict_convolution(belief, motion, u, dt)
            total = float(p_new.sum())
            if not total > 0.0:
                raise NumericalError(
                    "predict: all probability mass left the grid; enlarge the grid"
                )
            with np.errstate(divide="ignore"):
                lp = np.log(p_new) - math.log(total)
            lost = max(0.0, 1.0 - total)
        else:
            lp_un = self._predict_dense(belief, motion, u, dt)
            total_log = float(logsumexp(lp_un))
            if not np.isfinite(total_log):
                raise NumericalError(
                    "predict: all probability mass left the grid; enlarge the grid"
                )
            lp = lp_un - total_log
            lost = max(0.0, 1.0 - math.exp(total_log))
        if lost > 1e-3:
            log.debug("predict: %.3g of the probability mass left the grid", lost)
        return GridBelief._trusted(self.grid, lp, lost), None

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
            give the innovation statistics.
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
            If the measurement has zero likelihood wherever the belief has mass.
        """
        self._check_belief(belief)
        sd = getattr(sensor, "state_dim", None)
        if sd is not None and int(sd) != self.grid.ndim:
            raise ModelError(
                f"sensor: expects a state of dimension {sd}, the grid has {self.grid.ndim} axes"
            )
        m = int(sensor.dim)
        zv = as_vector(z, "z", m)
        c = self.grid.centres
        try:
            ll = np.asarray(sensor.logpdf(zv, c), dtype=np.float64)
            hx = np.asarray(sensor.h(c), dtype=np.float64).reshape(c.shape[0], m)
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
        lp = belief.log_p.ravel()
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
        loglik = float(logsumexp(joint))
        if gate is not None and nis > gate:
            return belief, UpdateInfo(innov, S, nis, loglik, accepted=False)
        if not np.isfinite(loglik):
            raise NumericalError(
                f"update: measurement z={zv.tolist()} has zero likelihood on every cell with "
                "probability; the grid cannot represent this posterior"
            )
        post = GridBelief._trusted(self.grid, (joint - loglik).reshape(self.grid.shape))
        return post, UpdateInfo(innov, S, nis, loglik, accepted=True)

    def summary(self, belief: GridBelief) -> tuple[Array, Array]:
        """Mean (d,) and covariance (d, d) of the cell distribution."""
        return belief.mean, belief.cov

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
        if belief.grid != self.grid:
            raise ConfigError(
                f"belief: lives on grid {belief.grid}, the filter's grid is {self.grid}"
            )

    def _kernel(self, d_cells: Array, Q_cells: Array) -> tuple[Array, NDArray[np.int64]]:
        """Transition kernel on integer cell offsets and the offset of its first element.

        ``d_cells`` (d,) is the displacement and ``Q_cells`` (d, d) the noise covariance in cell
        units. When the noise is resolved (every standard deviation >= 1/2 cell) the Gaussian
        N(delta - d, Q) is sampled at the offsets and normalised, which keeps the mean and
        covariance to the accuracy of the midpoint rule. Otherwise the Gaussian is sampled
        around the integer part of d and the fractional part is applied by (multi)linear
        interpolation, which preserves the mean exactly.
        """
        nd = d_cells.shape[0]
        sig = np.sqrt(np.maximum(np.diag(Q_cells), 0.0))
        lam_min = float(np.linalg.eigvalsh(Q_cells)[0]) if np.any(Q_cells) else 0.0
        resolved = lam_min >= 0.25
        half = np.ceil(self.truncate * sig).astype(np.int64) + 1
        if resolved:
            centre = d_cells
            lo = np.floor(centre - half).astype(np.int64)
            hi = np.ceil(centre + half).astype(np.int64)
            Qi = np.linalg.inv(Q_cells)
        else:
            base = np.floor(d_cells)
            frac = d_cells - base
            centre = np.zeros(nd)
            lo = -half
            hi = half.copy()
            Qr = Q_cells + 1e-12 * np.eye(nd)
            Qi = np.linalg.inv(Qr)
        grids = np.meshgrid(
            *[np.arange(a, b + 1, dtype=np.float64) for a, b in zip(lo, hi, strict=True)],
            indexing="ij",
        )
        off = np.stack(grids, axis=-1) - centre
        expo = -0.5 * np.einsum("...i,ij,...j->...", off, Qi, off)
        K = np.exp(expo - expo.max())
        K /= K.sum()
        if resolved:
            return K, lo
        tent = np.ones((2,) * nd)
        for a in range(nd):
            shp = [1] * nd
            shp[a] = 2
            tent = tent * np.array([1.0 - frac[a], frac[a]]).reshape(shp)
        K = signal.convolve(K, tent, mode="full", method="direct")
        return np.asarray(K), (lo + base.astype(np.int64))

    def _predict_convolution(
        self, belief: GridBelief, motion: Any, u: Array | None, dt: float
    ) -> Array:
        nd = self.grid.ndim
        res = np.asarray(self.grid.resolution)
        disp = np.asarray(motion.f(np.zeros(nd), u, dt), dtype=np.float64).reshape(nd)
        Q = np.asarray(motion.Q(np.zeros(nd), u, dt), dtype=np.float64).reshape(nd, nd)
        K, off_lo = self._kernel(disp / res, Q / np.outer(res, res))
        p = belief.p
        method = signal.choose_conv_method(p, K, mode="full")
        full = signal.convolve(p, K, mode="full", method=method)
        out = np.zeros(self.grid.shape)
        src: list[slice] = []
        dst: list[slice] = []
        for a, n in enumerate(self.grid.shape):
            # predicted cell j receives full[j - off_lo]
            j0 = max(0, int(off_lo[a]))
            j1 = min(n, int(off_lo[a]) + full.shape[a])
            if j1 <= j0:
                return out
            src.append(slice(j0 - int(off_lo[a]), j1 - int(off_lo[a])))
            dst.append(slice(j0, j1))
        out[tuple(dst)] = full[tuple(src)]
        np.maximum(out, 0.0, out=out)
        if method == "fft":
            # FFT round-off is ~1e-16 of the peak; values below that are not probabilities.
            out[out < 1e-13 * out.max()] = 0.0
        return out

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
