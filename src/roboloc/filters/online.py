"""A thin stateful wrapper for online use, on top of the pure filter steps.

FilterPy users expect ``kf.predict(); kf.update(z)`` on a live object. :class:`OnlineFilter`
offers that on a robot (one measurement at a time, as it arrives), while every computation is
still the pure ``step`` of the wrapped filter: feeding it a stream measurement by measurement
gives exactly what :func:`~roboloc.filters.run.run_filter` gives for the whole stream. (A
particle filter with bias jumps, :class:`~roboloc.filters.robust.BiasJump`, draws a bias
state's jumps just before its measurement rather than at the end of its previous one's
epoch: the same jump process, so the same answer in distribution, not bit for bit.)
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from roboloc.core.model import StateSpaceModel
from roboloc.core.schedule import nominal_variance
from roboloc.core.stream import Measurement, insertion_index, outranked, tie_rank, tie_ranks
from roboloc.errors import ConfigError, DataError, ShapeError, TimeOrderError, UnknownSensorError
from roboloc.filters.base import BayesFilter, UpdateInfo
from roboloc.filters.run import _jump_bias, gate_thresholds, jump_spec
from roboloc.models.augment import bias_index_of
from roboloc.models.sensors import scaled_sensor
from roboloc.rng import SeedLike, as_generator

__all__ = ["OnlineFilter"]

#: Event name of a prediction without a measurement (not a valid sensor name).
_PREDICT = ""

Array = NDArray[np.float64]


class OnlineFilter:
    """Process measurements one at a time with any roboloc filter.

    Parameters
    ----------
    filt : BayesFilter
    model : StateSpaceModel
    prior : belief accepted by ``filt.initialize``
    t0 : float
        Time of the prior, s.
    rng : seed or Generator, optional
        Required for stochastic filters.
    u0 : array_like, optional
        Control input held until the first control measurement.
    gate_prob : mapping sensor -> probability, optional
        Chi-square gates, as in :func:`~roboloc.filters.run.run_filter`.
    window_s : float
        Reordering window, s. A measurement up to ``window_s`` older than the newest one
        processed (a QR fix that arrives late, stamped with the time it refers to) is inserted
        where it belongs: the filter rolls back to the state before the first later event,
        applies it, and replays the later events. With a deterministic filter the result is
        exactly :func:`~roboloc.filters.run.run_filter` on the time-sorted stream (a
        stochastic filter draws new random numbers for the replayed steps). 0 disables it.

    Notes
    -----
    Measurements with the same timestamp are applied as one epoch: the prediction to a new
    time happens when the first measurement with that time arrives. Measurements older than
    the current belief are accepted within ``window_s`` (see above), else refused. Because the
    prediction is made before the measurement is seen, a particle filter with a
    measurement-aware proposal (eq. 49) predicts with its motion model here (bootstrap); use
    :func:`~roboloc.filters.run.run_filter` for the proposal.
    """

    def __init__(
        self,
        filt: BayesFilter,
        model: StateSpaceModel,
        prior: Any,
        t0: float,
        *,
        rng: SeedLike | None = None,
        u0: ArrayLike | None = None,
        gate_prob: dict[str, float] | None = None,
        window_s: float = 0.0,
    ) -> None:
        self._filt = filt
        self._model = model
        self._rng = as_generator(rng if rng is not None else 0, name="rng")
        if getattr(filt, "stochastic", False) and rng is None:
            raise ConfigError(f"rng: {type(filt).__name__} is stochastic; pass a seed or Generator")
        self._gates = gate_thresholds(gate_prob, model)
        # the particle filter's bias jumps (the Gaussian filters' are in their update)
        self._jump = jump_spec(filt) if getattr(filt, "stochastic", False) else None
        self._belief = filt.initialize(prior, self._rng)
        # the Gaussian filters' LOS / NLOS mode: each bias state's link P(NLOS) (replaced,
        # never written in place, so that the saved states below keep theirs)
        gj = None if getattr(filt, "stochastic", False) else jump_spec(filt)
        self._modes: Array | None = (
            np.full(int(np.asarray(self.mean).shape[0]), gj.nlos_prior)
            if gj is not None and gj.nlos_scale > 0.0
            else None
        )
        self._t = float(t0)
        self._u = None if u0 is None else np.asarray(u0, dtype=np.float64)
        self._pending_u: Array | None = None
        if not (np.isfinite(window_s) and window_s >= 0.0):
            raise ConfigError(f"window_s: expected a time >= 0 s, got {window_s}")
        self._window = float(window_s)
        # same-time measurements in the offline stream's order (the particle filter keeps
        # arrival order)
        self._ties: Mapping[str, int] = tie_ranks(bool(getattr(filt, "stochastic", False)))
        # processed events (in processing order) and the state just before each of them
        self._events: list[Measurement] = []
        self._before: list[tuple[float, Any, Array | None, Array | None, Array | None]] = []

    # ------------------------------------------------------------------ state
    @property
    def t(self) -> float:
        """Time of the current belief, s."""
        return self._t

    @property
    def belief(self) -> Any:
        """The current (posterior) belief."""
        return self._belief

    @property
    def mean(self) -> Array:
        """Mean of the current belief, shape (n,)."""
        return self._filt.summary(self._belief)[0]

    @property
    def cov(self) -> Array:
        """Covariance of the current belief, shape (n, n)."""
        return self._filt.summary(self._belief)[1]

    # ------------------------------------------------------------------ processing
    def process(
        self, t: float, sensor: str, z: ArrayLike, sigma: float = math.nan
    ) -> UpdateInfo | None:
        """Apply one measurement (or control input) that refers to time ``t``.

        Returns the update's :class:`UpdateInfo`, or ``None`` for a control input. A
        measurement older than the current belief is inserted within the reordering window.
        ``sigma`` (units of z, scalar sensors only) is the measurement's own standard deviation:
        the update uses the sensor's noise with its variance scaled to ``sigma**2`` (as
        :func:`~roboloc.filters.run_filter` does with a stream's sigma column); NaN: the
        configured noise.
        """
        m = Measurement(t, sensor, np.asarray(z, dtype=np.float64), sigma)
        self._check(m)
        # a failed step (NumericalError ...) leaves the filter as it was before this call:
        # belief, time, held control and the reordering history
        state = (self._t, self._belief, self._u, self._pending_u, self._modes)
        late = m.t < self._t or self._outranked(m)
        history = (list(self._events), list(self._before)) if late else None
        n_events = len(self._events)
        try:
            if late:
                return self._insert_late(m)
            info = self._apply(m, record=True)
        except Exception:
            self._t, self._belief, self._u, self._pending_u, self._modes = state
            if history is not None:
                self._events, self._before = history
            else:
                del self._events[n_events:], self._before[n_events:]
            raise
        self._prune()
        return info

    def _check(self, m: Measurement) -> None:
        if m.sensor in self._model.controls:
            if not np.all(np.isfinite(m.z)):
                raise DataError(f"control {m.sensor!r} at t={m.t:.6f} s: expected finite values")
            return
        if m.sensor not in self._model.sensors:
            raise UnknownSensorError(
                f"sensor: unknown sensor {m.sensor!r}; the model has sensors "
                f"{sorted(self._model.sensors)} and controls {sorted(self._model.controls)}"
            )
        s = self._model.sensors[m.sensor]
        if m.z.shape != (int(s.dim),):
            raise ShapeError(f"z for {m.sensor!r}: expected shape ({s.dim},), got {m.z.shape}")
        if not np.all(np.isfinite(m.z)):
            raise DataError(f"z for {m.sensor!r} at t={m.t:.6f} s: measurement is not finite")

    def _apply(self, m: Measurement, *, record: bool) -> UpdateInfo | None:
        if record and self._window > 0.0:
            self._events.append(m)
            self._before.append((self._t, self._belief, self._u, self._pending_u, self._modes))
        if m.t > self._t:
            self._advance(m.t)
        if m.sensor == _PREDICT:
            return None
        if m.sensor in self._model.controls:
            self._pending_u = m.z
            return None
        s = self._model.sensors[m.sensor]
        b = bias_index_of(s) if self._jump is not None else None
        if b is not None and self._jump is not None:
            # the jumps since this bias state's previous measurement (the batch run draws them
            # at the end of that measurement's epoch: the same process, one step earlier)
            self._belief = _jump_bias(self._belief, [b], self._jump, self._rng)
        if m.sigma == m.sigma:  # a measurement with its own sigma
            k = m.sigma**2 / nominal_variance(s, m.sensor, self.mean.shape[0])
            s = scaled_sensor(s, k)
        mod = None if self._modes is None else self._modes.copy()
        _, _, self._belief, infos = self._filt.step(
            self._belief,
            self._model.motion,
            self._u,
            0.0,
            [(m.sensor, s, m.z)],
            self._rng,
            self._gates,
            **({} if mod is None else {"modes": mod}),
        )
        self._modes = mod
        return infos[0]

    def _rank(self, sensor: str) -> int:
        """The tie rank of a sensor name (``roboloc.core.stream.tie_ranks``; none for the PF)."""
        return tie_rank(sensor, self._ties)

    def _outranked(self, m: Measurement) -> bool:
        """Whether an event of ``m``'s time with a higher tie rank was already applied, so
        that ``m`` goes before it (the offline stream's order; needs the reordering window)."""
        if self._window <= 0.0 or m.t != self._t:
            return False
        return outranked(
            m.t, self._rank(m.sensor), ((e.t, self._rank(e.sensor)) for e in reversed(self._events))
        )

    def _insert_late(self, m: Measurement) -> UpdateInfo | None:
        oldest = self._before[0][0] if self._before else self._t
        if self._window <= 0.0 or m.t < oldest or m.t < self._t - self._window:
            raise TimeOrderError(
                f"t: measurement of {m.sensor!r} at t={m.t:.6f} s precedes the current belief at "
                f"t={self._t:.6f} s by {self._t - m.t:.6f} s, more than the reordering window "
                f"window_s={self._window} s"
            )
        i = insertion_index(
            m.t, self._rank(m.sensor), ((e.t, self._rank(e.sensor)) for e in self._events)
        )
        later = self._events[i:]
        self._t, self._belief, self._u, self._pending_u, self._modes = self._before[i]
        del self._events[i:], self._before[i:]
        info = self._apply(m, record=True)
        for e in later:
            self._apply(e, record=True)
        return info

    def _prune(self) -> None:
        if self._window <= 0.0:
            return
        horizon = self._t - self._window
        k = 0
        # keep every event newer than the horizon and the state before the oldest of them
        while k < len(self._events) - 1 and self._events[k + 1].t < horizon:
            k += 1
        if k:
            del self._events[:k], self._before[:k]

    def predict_to(self, t: float) -> Any:
        """Predict the belief to time ``t`` (no measurement) and return it."""
        if t < self._t:
            raise TimeOrderError(f"t: {t:.6f} s precedes the current belief at {self._t:.6f} s")
        if t > self._t:
            # recorded as an event without a measurement, so a late measurement can roll back
            self._apply(Measurement(float(t), _PREDICT, np.zeros(1)), record=True)
        return self._belief

    def _advance(self, t: float) -> None:
        if self._pending_u is not None:
            self._u, self._pending_u = self._pending_u, None
        _, _, self._belief, _ = self._filt.step(
            self._belief, self._model.motion, self._u, t - self._t, [], self._rng, self._gates
        )
        self._t = t
