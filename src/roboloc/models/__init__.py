"""Motion and sensor models: one definition serving every filter and the simulator."""

from roboloc.models.base import (
    FunctionMotion,
    FunctionSensor,
    LinearMotion,
    LinearSensor,
    MotionModel,
    SensorModel,
    gaussian_logpdf,
    numerical_jacobian,
)

__all__ = [
    "FunctionMotion",
    "FunctionSensor",
    "LinearMotion",
    "LinearSensor",
    "MotionModel",
    "SensorModel",
    "gaussian_logpdf",
    "numerical_jacobian",
]
