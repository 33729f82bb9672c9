"""The compiled engine of a streaming session: one measurement per compiled step.

:class:`CompiledGaussian` keeps the belief of a KF / EKF / UKF as two arrays and applies each
measurement with one call of :func:`roboloc.filters.backends._step.linearized_step` (or
:func:`~roboloc.filters.backends._step.unscented_step`), which is one epoch of the offline
compiled run. It behaves as :class:`roboloc.filters.online.OnlineFilter` (the Python path that
models without a compiled form keep): measurements with the time of the current belief join
its epoch (no prediction), a control takes effect on the interval after it, and a measurement
older than the belief is inserted within the reordering window (roll back to the state before
the first later event, apply it, replay the later ones) or refused with
:class:`~roboloc.errors.TimeOrderError`. A step that fails numerically raises
:class:`~roboloc.errors.NumericalError` and leaves the belief as it was.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from roboloc.filters.backends._step import StepTables

from roboloc.core.stream import insertion_index, outranked, tie_rank
from roboloc.errors import (
    ConfigError,
    DataError,
    NumericalError,
    ShapeError,
    TimeOrderError,
    UnknownSensorError,
)
from roboloc.filters.kalman import KalmanFilter, _as_gaussian
from roboloc.filters.robust import repair_covariance
from roboloc.filters.ukf import UnscentedKalmanFilter
from roboloc.models._spec import MOTION_INERTIAL3D
from roboloc.models.inertial3d import missing_control_error

__all__ = ["CONTROL", "GATED", "CompiledGaussian", "compiled_engine"]

Array = NDArray[np.float64]

#: :meth:`CompiledGaussian.process` results: a control input, a gated (rejected) update.
CONTROL = -1
GATED = 0
_ACCEPTED = 1
_PREDICT = -2  # event kind of a prediction without a measurement

#: (t, sensor index or CONTROL / _PREDICT, z, noise scale)
_Event = tuple[float, int, "Array | None", float]


def compiled_engine(
    filt: Any,
    model: Any,
    prior: Any,
    t0: float,
    *,
    u0: Array | None = None,
    gates: dict[str, float] | None = None,
    window_s: float = 0.0,
) -> CompiledGaussian | str:
    """A :class:`CompiledGaussian` for the run, or the reason (str) it needs the Python path."""
    from roboloc.filters.backends.gaussian import supports

    why = supports(filt, model, prior)
    if why is not None:
        return why
    try:
        from roboloc.filters.backends import _step

        _step.warm(unscented=isinstance(filt, UnscentedKalmanFilter))
    except Exception as exc:  # the compiled step could not be built: the Python path
        return f"the compiled single step is unavailable ({type(exc).__name__}: {exc})"
    tables = _step.step_tables(filt, model, gates)
    if isinstance(tables, str):  # pragma: no cover - supports() checked the specs
        return tables
    return CompiledGaussian(filt, model, prior, t0, tables, u0=u0, window_s=window_s)


class CompiledGaussian:
    """A Gaussian filter's belief, advanced one measurement at a time by compiled steps.

    Parameters
    ----------
    filt : KalmanFilter, ExtendedKalmanFilter or UnscentedKalmanFilter
    model : StateSpaceModel
    prior : Gaussian (or ``(mean, cov)``) at ``t0``
    t0 : float
        Time of the prior, s.
    tables : StepTables
        :func:`~roboloc.filters.backends._step.step_tables` of ``filt`` and ``model``.
    u0 : array_like, optional
        Control held until the first control input.
    window_s : float
        Reordering window, s (as :class:`roboloc.filters.online.OnlineFilter`); 0 disables it.
    """

    def __init__(
        self,
        filt: Any,
        model: Any,
        prior: Any,
        t0: float,
        tables: StepTables,
        *,
        u0: Array | None = None,
        window_s: float = 0.0,
    ) -> None:
        if not (math.isfinite(window_s) and window_s >= 0.0):
            raise ConfigError(f"window_s: expected a time >= 0 s, got {window_s}")
        from roboloc.filters.backends._step import linearized_step, unscented_step

        self._lin: Any = linearized_step
        self._unsc: Any = unscented_step
        g = _as_gaussian(prior, "prior")
        P0, _ = repair_covariance(np.asarray(g.cov, dtype=np.float64))
        self._tables = tables
        self._controls = frozenset(model.controls)
        self._nu = int(tables.n_control)
        self._m = np.array(g.mean, dtype=np.float64)
        self._P = np.ascontiguousarray(P0, dtype=np.float64).copy()
        # each bias state's link P(NLOS), the LOS / NLOS mode's state (BiasJump.nlos_scale)
        self._mu = np.full(self._m.shape[0], float(tables.args[15][2]))
        self._t = float(t0)
        self._u = np.zeros(max(self._nu, 1))
        # the 3-D strapdown motion has no zero control (the reference raises): NaN = none held
        self._needs_u = int(tables.args[0]) == MOTION_INERTIAL3D
        if self._needs_u and u0 is None:
            self._u = np.full(max(self._nu, 1), np.nan)
        if u0 is not None and self._nu:
            self._u = self._control(np.asarray(u0, dtype=np.float64), "u0")
        self._pending: Array | None = None
        self._window = float(window_s)
        self._out = np.zeros(6)
        self._z = np.zeros(tables.mm)
        self._nul = np.zeros(tables.mm)
        self._args = tables.args
        if isinstance(filt, UnscentedKalmanFilter):
            Wm, Wc, c = filt.weights(int(model.dim))
            self._ukf: tuple[Array, Array, float] | None = (
                np.array(Wm, dtype=np.float64),  # writable copies: the types warm() compiles
                np.array(Wc, dtype=np.float64),
                float(c),
            )
        else:
            self._ukf = None
        self._is_kf = isinstance(filt, KalmanFilter)
        # same-time measurements in the offline stream's order (roboloc.core.stream.TIE_RANK)
        self._ranks = [tie_rank(str(nm)) for nm in tables.names]
        # processed events (t, kind, z) in processing order, the state just before each
        self._events: list[_Event] = []
        self._before: list[tuple[float, Array, Array, Array, Array | None, Array]] = []
        self.n_repaired = 0

    # ------------------------------------------------------------------ state
    @property
    def t(self) -> float:
        """Time of the current belief, s."""
        return self._t

    @property
    def mean(self) -> Array:
        """Mean of the current belief (n,) (a view: copy to keep it)."""
        return self._m

    @property
    def cov(self) -> Array:
        """Covariance of the current belief (n, n) (a view: copy to keep it)."""
        return self._P

    @property
    def tables(self) -> StepTables:
        """The compiled tables (sensor names and indices)."""
        return self._tables

    # ------------------------------------------------------------------ input
    def sensor_index(self, sensor: str) -> int:
        """Index of a sensor name, :data:`CONTROL` for a control.

        Raises
        ------
        UnknownSensorError
            Neither a sensor nor a control of the model.
        """
        i = self._tables.index.get(sensor)
        if i is not None:
            return i
        if sensor in self._controls:
            return CONTROL
        raise UnknownSensorError(
            f"sensor: unknown sensor {sensor!r}; the model has sensors "
            f"{sorted(self._tables.names)} and controls {sorted(self._controls)}"
        )

    def _rscale(self, s: int, sigma: float, t: float) -> float:
        name = self._tables.names[s]
        if int(self._tables.dims[s]) != 1:
            raise DataError(
                f"sigma for {name!r} at t={t:.6f} s: only scalar sensors take a sigma (this one "
                f"has dimension {int(self._tables.dims[s])})"
            )
        if not (math.isfinite(sigma) and sigma > 0.0):
            raise DataError(
                f"sigma for {name!r} at t={t:.6f} s: expected a number > 0, got {sigma}"
            )
        r0 = float(self._tables.args[7][s, 0, 0])  # sR: the sensor's nominal R
        return sigma * sigma / r0

    def _control(self, z: Array, name: str) -> Array:
        if not np.all(np.isfinite(z)):
            raise DataError(f"{name}: expected finite values, got {z.tolist()}")
        if z.shape != (self._nu,):
            raise ShapeError(f"{name}: expected a control of shape ({self._nu},), got {z.shape}")
        out = np.zeros(max(self._nu, 1))
        out[: self._nu] = z
        return out

    def process(self, t: float, sensor: str | int, z: Any, sigma: float = math.nan) -> int:
        """Apply one measurement (or control input) that refers to time ``t``.

        ``sensor`` is a name or an index from :meth:`sensor_index`. ``sigma`` (units of z,
        > 0; NaN = none) is the measurement's own noise standard deviation: the update uses
        the sensor's noise with its variance scaled by ``sigma**2 / R[0, 0]`` (scalar sensors
        only, as :attr:`roboloc.core.schedule.Schedule.upd_rscale`). Returns 1 (accepted),
        :data:`GATED` (rejected by the gate) or :data:`CONTROL`.

        Raises
        ------
        UnknownSensorError, ShapeError, DataError
            An unknown sensor, a ``z`` of the wrong shape, a non-finite value, a sigma that is
            not > 0 or on a sensor of dimension > 1.
        TimeOrderError
            Older than the reordering window allows.
        NumericalError
            The update failed (the belief is unchanged).
        """
        s = self.sensor_index(sensor) if isinstance(sensor, str) else int(sensor)
        t = float(t)
        rscale = 1.0
        if s == CONTROL:
            zz: Array | None = (
                self._control(np.asarray(z, dtype=np.float64), "control")
                if self._nu
                else np.zeros(1)
            )
        else:
            zz = np.asarray(z, dtype=np.float64).reshape(-1)
            d = int(self._tables.dims[s])
            if zz.shape[0] != d:
                raise ShapeError(
                    f"z for {self._tables.names[s]!r}: expected shape ({d},), got {zz.shape}"
                )
            if not (math.isfinite(zz[0]) if d == 1 else np.all(np.isfinite(zz))):
                raise DataError(
                    f"z for {self._tables.names[s]!r} at t={t:.6f} s: measurement is not finite"
                )
            if sigma == sigma:  # not NaN
                rscale = self._rscale(s, float(sigma), t)
        ev = (t, s, zz, float(rscale))
        if t < self._t or self._outranked(t, s):
            return self._insert_late(ev)
        r = self._apply(ev)
        self._prune()
        return r

    def predict_to(self, t: float) -> None:
        """Predict the belief to time ``t`` without a measurement."""
        t = float(t)
        if t < self._t:
            raise TimeOrderError(f"t: {t:.6f} s precedes the current belief at {self._t:.6f} s")
        if t > self._t:
            self._apply((t, _PREDICT, None, 1.0))

    # ------------------------------------------------------------------ steps
    def _apply(self, ev: _Event) -> int:
        t, s, z, rscale = ev
        if self._window > 0.0:
            self._events.append(ev)
            self._before.append(
                (self._t, self._m.copy(), self._P.copy(), self._u, self._pending, self._mu.copy())
            )
        if s in (CONTROL, _PREDICT):
            if t > self._t:
                self._step(t, -1, self._nul, 1.0)
            if s == CONTROL:
                self._pending = z
            return CONTROL
        assert z is not None
        return self._step(t, s, z, rscale)

    def _step(self, t: float, s: int, z: Array, rscale: float) -> int:
        if t > self._t and self._pending is not None:
            self._u, self._pending = self._pending, None
        if self._needs_u and t > self._t and not math.isfinite(float(self._u[0])):
            raise missing_control_error(t - self._t)
        zz = self._z
        zz[: z.shape[0]] = z
        out = self._out
        if self._ukf is None:
            self._lin(self._is_kf, *self._args, s, zz, rscale, t, self._t, self._u,
                            self._m, self._P, self._mu, out)  # fmt: skip
        else:
            Wm, Wc, c = self._ukf
            self._unsc(*self._args, s, zz, rscale, t, self._t, self._u, self._m, self._P,
                           self._mu, Wm, Wc, c, out)  # fmt: skip
        if out[0] != 0.0:
            if self._window > 0.0:  # the failed event is not part of the history
                self._events.pop()
                self._before.pop()
            name = self._tables.names[s] if s >= 0 else "prediction"
            what = (
                "innovation covariance S is not positive definite"
                if out[0] == 1.0
                else "the update produced a non-finite mean or covariance"
            )
            raise NumericalError(f"z for {name!r} at t={t:.6f} s: {what}; measurement skipped")
        if out[4] != 0.0:
            self.n_repaired += 1
        self._t = t
        if s < 0:
            return CONTROL
        return _ACCEPTED if out[2] != 0.0 else GATED

    def _rank(self, s: int) -> int:
        """The tie rank of sensor index ``s`` (controls and predictions: 2)."""
        return self._ranks[s] if s >= 0 else 2

    def _outranked(self, t: float, s: int) -> bool:
        """Whether an event of time ``t`` with a higher tie rank was already applied, so that
        this one goes before it (the offline stream's order; needs the reordering window)."""
        if self._window <= 0.0 or t != self._t:
            return False
        return outranked(
            t, self._rank(s), ((e[0], self._rank(e[1])) for e in reversed(self._events))
        )

    def _insert_late(self, ev: _Event) -> int:
        t, s = ev[0], ev[1]
        oldest = self._before[0][0] if self._before else self._t
        if self._window <= 0.0 or t < oldest or t < self._t - self._window:
            name = (
                self._tables.names[s] if s >= 0 else ("control" if s == CONTROL else "prediction")
            )
            raise TimeOrderError(
                f"t: measurement of {name!r} at t={t:.6f} s precedes the current belief at "
                f"t={self._t:.6f} s by {self._t - t:.6f} s, more than the reordering window "
                f"window_s={self._window} s"
            )
        i = insertion_index(t, self._rank(s), ((e[0], self._rank(e[1])) for e in self._events))
        later = self._events[i:]
        t_b, m_b, P_b, u_b, pend_b, mu_b = self._before[i]
        saved = (self._t, self._m.copy(), self._P.copy(), self._u, self._pending, self._mu.copy())
        saved_hist = (list(self._events), list(self._before))
        self._t, self._u, self._pending = t_b, u_b, pend_b
        self._m[:] = m_b
        self._P[:] = P_b
        self._mu[:] = mu_b
        del self._events[i:], self._before[i:]
        try:
            r = self._apply(ev)
            for e in later:
                self._apply(e)
        except NumericalError:
            # the late measurement (or a replayed one) failed: back to the state before it
            self._t, self._u, self._pending = saved[0], saved[3], saved[4]
            self._m[:] = saved[1]
            self._P[:] = saved[2]
            self._mu[:] = saved[5]
            self._events, self._before = saved_hist
            raise
        return r

    def _prune(self) -> None:
        if self._window <= 0.0:
            return
        horizon = self._t - self._window
        ev = self._events
        k = 0
        # keep every event newer than the horizon and the state before the oldest of them
        while k < len(ev) - 1 and ev[k + 1][0] < horizon:
            k += 1
        if k:
            del ev[:k], self._before[:k]
