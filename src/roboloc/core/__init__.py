"""Core value types: beliefs, measurements and streams, the state-space model, results."""

from roboloc.core.belief import Gaussian, ParticleSet
from roboloc.core.model import StateSpaceModel
from roboloc.core.result import FilterResult, RunEvent, SensorTrace
from roboloc.core.stream import Measurement, Stream

__all__ = [
    "FilterResult",
    "Gaussian",
    "Measurement",
    "ParticleSet",
    "RunEvent",
    "SensorTrace",
    "StateSpaceModel",
    "Stream",
]
