"""The state-space model: one motion model plus named sensor models and control inputs."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

from roboloc.errors import ConfigError, ModelError

__all__ = ["StateSpaceModel"]


@dataclass(frozen=True, eq=False)
class StateSpaceModel:
    """A motion model, the sensor models by name, and the names used as control inputs.

    Parameters
    ----------
    motion : MotionModel
        Transition model of the state.
    sensors : mapping name -> SensorModel
        The measurement of a :class:`~roboloc.core.stream.Measurement` with ``sensor == name``
        is processed by ``sensors[name]``.
    controls : iterable of str
        Names of streams that are control inputs (e.g. wheel odometry ``(v, omega)`` or an IMU
        used as input): their value is held (zero-order hold) and passed as ``u`` to the motion
        model from their timestamp on.
    """

    motion: Any
    sensors: Mapping[str, Any] = field(default_factory=dict)
    controls: frozenset[str] = frozenset()

    def __post_init__(self) -> None:
        sensors = dict(self.sensors)
        controls = frozenset(self.controls)
        both = controls & set(sensors)
        if both:
            raise ConfigError(
                f"controls: {sorted(both)} are also sensor names; a stream is either a sensor "
                "or a control input"
            )
        n = int(self.motion.dim)
        for name, s in sensors.items():
            sd = getattr(s, "state_dim", None)
            if sd is not None and int(sd) != n:
                raise ModelError(
                    f"sensors[{name!r}]: expects a state of dimension {sd}, "
                    f"the motion model has {n}"
                )
        object.__setattr__(self, "sensors", MappingProxyType(sensors))
        object.__setattr__(self, "controls", controls)

    @property
    def dim(self) -> int:
        """State dimension n."""
        return int(self.motion.dim)
