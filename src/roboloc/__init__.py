"""roboloc: indoor localization of mobile robots with recursive Bayesian estimation."""

from roboloc._jitcache import refresh as _refresh_kernel_caches

__version__ = "0.1.0"
__all__ = ["__version__"]

_refresh_kernel_caches()  # before any kernel module loads a cached kernel (see _jitcache)
