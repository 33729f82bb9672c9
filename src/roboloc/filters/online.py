"""A thin stateful wrapper for online use, on top of the pure filter steps.

FilterPy users expect ``kf.predict(); kf.update(z)`` on a live object. :class:`OnlineFilter`
offers that on a robot (one measurement at a time, as it arrives), while every computation is
still the pure ``step`` of the wrapped filter: feeding it a stream measurement by measurement
gives exactly what :func:`~roboloc.filters.run.run_filter` gives for the whole stream.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from roboloc.core.model import StateSpaceModel
from roboloc.core.stream import Measurement
from roboloc.errors import ConfigError, DataError, ShapeError, TimeOrderError, UnknownSensorError
from roboloc.filters.base import BayesFilter, UpdateInfo
from roboloc.filters.run import gate_thresholds
from roboloc.rng import SeedLike, as_generator

__all__ = ["OnlineFilter"]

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

    Notes
    -----
    Measurements with the same timestamp are applied as one epoch: the prediction to a new
    time happens when the first measurement with that time arrives. Measurements must arrive
    in time order (a reordering buffer for late data is a separate component). Because the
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
    ) -> None:
        self._filt = filt
        self._model = model
        self._rng = as_generator(rng if rng is not None else 0, name="rng")
        if getattr(filt, "stochastic", False) and rng is None:
            raise ConfigError(f"rng: {type(filt).__name__} is stochastic; pass a seed or Generator")
        self._gates = gate_thresholds(gate_prob, model)
        self._belief = filt.initialize(prior, self._rng)
        self._t = float(t0)
        self._u = None if u0 is None else np.asarray(u0, dtype=np.float64)
        self._pending_u: Array | None = None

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
    def process(self, t: float, sensor: str, z: ArrayLike) -> UpdateInfo | None:
        """Apply one measurement (or control input) at time ``t``.

        Returns the update's :class:`UpdateInfo`, or ``None`` for a control input.
        """
        m = Measurement(t, sensor, np.asarray(z, dtype=np.float64))
        if m.t < self._t:
            raise TimeOrderError(
                f"t: measurement of {sensor!r} at t={m.t:.6f} s precedes the current belief at "
                f"t={self._t:.6f} s; measurements must arrive in time order"
            )
        if m.t > self._t:
            self._advance(m.t)
        if sensor in self._model.controls:
            if not np.all(np.isfinite(m.z)):
                raise DataError(f"control {sensor!r} at t={m.t:.6f} s: expected finite values")
            self._pending_u = m.z
            return None
        if sensor not in self._model.sensors:
            raise UnknownSensorError(
                f"sensor: unknown sensor {sensor!r}; the model has sensors "
                f"{sorted(self._model.sensors)} and controls {sorted(self._model.controls)}"
            )
        s = self._model.sensors[sensor]
        if m.z.shape != (int(s.dim),):
            raise ShapeError(f"z for {sensor!r}: expected shape ({s.dim},), got {m.z.shape}")
        if not np.all(np.isfinite(m.z)):
            raise DataError(f"z for {sensor!r} at t={m.t:.6f} s: measurement is not finite")
        _, _, self._belief, infos = self._filt.step(
            self._belief,
            self._model.motion,
            self._u,
            0.0,
            [(sensor, s, m.z)],
            self._rng,
            self._gates,
        )
        return infos[0]

    def predict_to(self, t: float) -> Any:
        """Predict the belief to time ``t`` (no measurement) and return it."""
        if t < self._t:
            raise TimeOrderError(f"t: {t:.6f} s precedes the current belief at {self._t:.6f} s")
        if t > self._t:
            self._advance(float(t))
        return self._belief

    def _advance(self, t: float) -> None:
        if self._pending_u is not None:
            self._u, self._pending_u = self._pending_u, None
        _, _, self._belief, _ = self._filt.step(
            self._belief, self._model.motion, self._u, t - self._t, [], self._rng, self._gates
        )
        self._t = t
