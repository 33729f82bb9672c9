"""roboloc: indoor localization of mobile robots with recursive Bayesian estimation."""

__version__ = "0.1.0"
__all__ = ["__version__"]
