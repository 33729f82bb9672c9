"""The filter contract every technique implements, and the per-update record.

A filter is a small frozen object that stores options only (never state). Its methods are pure:

``predict(belief, motion, u, dt, rng) -> (predicted, cross)``
    Time update over ``dt`` seconds (paper eq. 25/27 for the KF, eq. 38 for Bayes filters).
    ``cross`` is Cov(x_k, x_{k+1} | D_k), shape (n, n), which the RTS smoother needs; filters
    that cannot smooth return ``None``.
``update(belief, sensor, z, rng, gate=None) -> (posterior, UpdateInfo)``
    Measurement update (eq. 18-24 / 39 / 51). With ``gate`` (a chi-square threshold on the
    NIS) a measurement whose NIS exceeds it is rejected and the belief returned unchanged.
``step(belief, motion, u, dt, updates, rng, gates) -> (predicted, cross, posterior, infos)``
    Predict, then the updates of one epoch in order. Particle filters with a measurement-aware
    proposal (eq. 49) override it; all others inherit it.
``summary(belief) -> (mean (n,), cov (n, n))``
``initialize(prior, rng) -> belief``
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["BayesFilter", "UpdateInfo"]

Array = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class UpdateInfo:
    """What one measurement update did.

    Attributes
    ----------
    innovation : ndarray (m,)
        z - E[z | D_{k-1}] (through the sensor's ``residual`` if it has one).
    S : ndarray (m, m)
        Innovation covariance.
    nis : float
        Normalised innovation squared, innovation' S^-1 innovation (chi-square, m dof, when
        the filter is consistent).
    loglik : float
        log p(z_k | D_{k-1}) (Gaussian approximation for Kalman-type filters, the weight
        normaliser for particle / grid filters).
    accepted : bool
        False when the measurement was gated out.
    weight : float
        Noise precision scale lambda of a robust (Student-t) update: the update used
        R / lambda (1.0 for the plain Gaussian update; :mod:`roboloc.filters.robust`).
    jitter : float
        Added to the diagonal of S (and so of R) because S was not positive definite
        (0.0 normally; :func:`roboloc.filters.robust.guarded_cholesky`).
    """

    innovation: Array
    S: Array
    nis: float
    loglik: float
    accepted: bool = True
    weight: float = 1.0
    jitter: float = 0.0


class BayesFilter:
    """Base class providing the default :meth:`step`; subclasses implement the rest."""

    #: True if :meth:`predict` returns the cross covariance needed by the RTS smoother.
    smoothable: bool = False

    def initialize(self, prior: Any, rng: np.random.Generator) -> Any:
        raise NotImplementedError

    def predict(
        self, belief: Any, motion: Any, u: Array | None, dt: float, rng: np.random.Generator
    ) -> tuple[Any, Array | None]:
        raise NotImplementedError

    def update(
        self,
        belief: Any,
        sensor: Any,
        z: Array,
        rng: np.random.Generator,
        gate: float | None = None,
    ) -> tuple[Any, UpdateInfo]:
        raise NotImplementedError

    def summary(self, belief: Any) -> tuple[Array, Array]:
        raise NotImplementedError

    def step(
        self,
        belief: Any,
        motion: Any,
        u: Array | None,
        dt: float,
        updates: Sequence[tuple[str, Any, Array]],
        rng: np.random.Generator,
        gates: Mapping[str, float] | None = None,
    ) -> tuple[Any, Array | None, Any, list[UpdateInfo]]:
        """Predict over ``dt`` (skipped when ``dt == 0``), then apply ``updates`` in order."""
        if dt > 0.0:
            predicted, cross = self.predict(belief, motion, u, dt, rng)
        else:
            predicted, cross = belief, None
        post = predicted
        infos: list[UpdateInfo] = []
        for name, sensor, z in updates:
            gate = gates.get(name) if gates else None
            post, info = self.update(post, sensor, z, rng, gate)
            infos.append(info)
        return predicted, cross, post, infos
