"""Modules imported on first use.

``scipy.stats`` takes about 0.55 s to import (``python -X importtime``), a tenth of a 3-D
``roboloc run``, and most commands never call it: the calibration, statistics and report
modules that do are imported by every command through their packages. :func:`lazy_module`
defers the import to the first attribute access (:class:`importlib.util.LazyLoader`, the
standard library's recipe), so ``sps = lazy_module("scipy.stats")`` at the top of a module
costs nothing until ``sps.norm`` is used.
"""

from __future__ import annotations

import importlib.util
import sys
from types import ModuleType

__all__ = ["lazy_module"]


def lazy_module(name: str) -> ModuleType:
    """The module ``name``, executed on its first attribute access (at once if imported)."""
    have = sys.modules.get(name)
    if have is not None:
        return have
    spec = importlib.util.find_spec(name)
    if spec is None or spec.loader is None:  # pragma: no cover - an installed dependency
        raise ImportError(f"no module named {name!r}")
    loader = importlib.util.LazyLoader(spec.loader)
    spec.loader = loader
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    loader.exec_module(module)
    return module
