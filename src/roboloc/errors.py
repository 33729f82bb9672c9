"""One exception hierarchy for roboloc.

Every error roboloc raises on purpose is a :class:`RobolocError`. Messages name the offending
argument, file, row or key, what was expected and what was received, so that a user can fix the
input without reading roboloc's source. The CLI turns a ``RobolocError`` into a one-line message
and exit code 1.

The subclasses also derive from the matching built-in exception (``ValueError``, ``KeyError``
semantics are avoided on purpose because ``KeyError`` quotes its message) so that generic
``except ValueError`` code keeps working.
"""

from __future__ import annotations

__all__ = [
    "ConfigError",
    "DataError",
    "ModelError",
    "NumericalError",
    "ObservabilityError",
    "RobolocError",
    "ShapeError",
    "TimeOrderError",
    "UnknownSensorError",
]


class RobolocError(Exception):
    """Base class of every error roboloc raises deliberately."""


class ConfigError(RobolocError, ValueError):
    """A configuration or scenario file (TOML) or a function argument that configures behaviour
    has an unknown key, a wrong type or an out-of-range value."""


class DataError(RobolocError, ValueError):
    """Input data (a log, a measurement, a calibration table) is malformed: missing column,
    NaN / inf, duplicate or unsorted timestamps, an unknown id."""


class TimeOrderError(DataError):
    """Timestamps go backwards (or repeat where they must not)."""


class UnknownSensorError(DataError):
    """A measurement names a sensor the state-space model does not have."""


class ShapeError(RobolocError, ValueError):
    """An array has the wrong shape for its role (state, covariance, measurement)."""


class ModelError(RobolocError, ValueError):
    """A model parameter is invalid: negative sigma, non-symmetric or non-positive-definite
    covariance, inconsistent dimensions between models."""


class ObservabilityError(ModelError):
    """The sensor layout cannot determine the state (e.g. all anchors on one line)."""


class NumericalError(RobolocError, ArithmeticError):
    """A filter step produced a non-finite or non-positive-definite result."""
