"""The backend registry: which engine runs a filter over the one schedule.

:func:`~roboloc.filters.run.run_filter` is the only loop entry. It builds the run's
:class:`~roboloc.core.schedule.Schedule` and asks :func:`select_backend` which
engine takes the run: ``"reference"`` (the Python filters of :mod:`roboloc.filters`, step by
step) or one of the compiled backends registered in :data:`COMPILED_BACKENDS`, tried in order.

A compiled backend is a module under ``roboloc.filters.backends`` with::

    handles(filt) -> bool                       (optional) is this backend for that filter
                                                family at all; default True
    supports(filt, model, prior) -> str | None  None if it can run the combination, else the
                                                reason it cannot (naming the piece, e.g.
                                                "sensor 'uwb/0' (SomeClass) has no compiled form")
    run(filt, model, prior, schedule, *, rng, gates, t0, u0) -> FilterResult

``rng`` is a numpy Generator, ``gates`` maps sensor name -> chi-square NIS threshold, ``t0`` is
the prior's time (s), ``u0`` the initial control (array or None). The result must equal what
the reference path returns (to round-off for the Gaussian filters, statistically for particle
filters); :func:`run_filter` fills in ``backend`` and ``backend_reason``.

Selection, ``backend=``:

``"auto"`` (default)
    The first compiled backend that handles the filter and supports the model; otherwise the
    reference path, with the reasons kept in ``FilterResult.backend_reason``.
``"reference"``
    Always the reference path.
``"compiled"``
    As ``"auto"``, but a combination no compiled backend supports is a :class:`ConfigError`
    that names the unsupported piece.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable
from dataclasses import dataclass
from types import ModuleType
from typing import Any

from roboloc.errors import ConfigError

__all__ = ["BACKENDS", "COMPILED_BACKENDS", "Choice", "first_compile_note", "select_backend"]

#: Valid values of ``backend=`` (config key ``backend``, CLI ``--backend``).
BACKENDS: tuple[str, ...] = ("auto", "reference", "compiled")

#: Compiled backends in the order ``auto`` tries them: name -> module (imported lazily).
COMPILED_BACKENDS: dict[str, str] = {
    "gaussian": "roboloc.filters.backends.gaussian",
    "particle": "roboloc.filters.backends.particle",
    "grid": "roboloc.filters.backends.grid",
    "eskf": "roboloc.filters.backends.eskf",
}


#: The kernel whose on-disk numba cache stands for each backend's (module, function by
#: filter family), and the first-use compile time measured on a 2-core machine (AMD EPYC,
#: a cold ``NUMBA_CACHE_DIR``: PF ~90 s, EKF ~50 s, UKF ~30 s, grid ~15 s, ESKF ~24 s with
#: its Student-t and consider-analysis paths, ~12 s before them; the EKF / UKF 44 s / 27 s
#: before the LOS / NLOS mode update, 18 December, ``benchmarks/cold_compile.py``).
_ENTRY_KERNELS: dict[str, tuple[str, str, str]] = {
    "particle": ("roboloc.filters.backends.particle", "_run", "about 1.5 min"),
    "grid": ("roboloc.filters.backends.grid", "_run", "about 15 s"),
    "eskf": ("roboloc.filters.backends._eskf_kernels", "run_eskf", "about 25 s"),
    "gaussian": ("roboloc.filters.backends._gaussian_kernels", "run_linearized", "about 50 s"),
    "gaussian/ukf": ("roboloc.filters.backends._gaussian_kernels", "run_unscented", "about 30 s"),
}


def first_compile_note(choice: Choice, filt: Any) -> str | None:
    """A one-line notice when ``choice``'s compiled kernels are not in numba's on-disk cache.

    Their first use then compiles them (seconds to a minute and a half) before the first
    epoch, with nothing else on the terminal; later runs load them from the cache. The test
    is whether the cache index of the backend's entry kernel exists (numba's own locator,
    ``NUMBA_CACHE_DIR`` included); None when it does, or for the reference path.
    """
    if choice.runner is None:
        return None
    key = choice.name
    if key == "gaussian" and type(filt).__name__ == "UnscentedKalmanFilter":
        key = "gaussian/ukf"
    spec = _ENTRY_KERNELS.get(key)
    if spec is None:
        return None
    try:
        kernel = getattr(importlib.import_module(spec[0]), spec[1])
        index = kernel._cache._cache_file._index_path
    except (AttributeError, ImportError):  # numba internals moved: no notice, no failure
        return None
    if not isinstance(index, str) or os.path.exists(index):
        return None
    return (
        f"roboloc: compiling the {choice.name} backend's kernels for this machine ({spec[2]} on 2 "
        "cores, first run only; numba caches them for later runs)"
    )


@dataclass(frozen=True)
class Choice:
    """The engine chosen for a run.

    Attributes
    ----------
    name : str
        ``"reference"`` or a key of :data:`COMPILED_BACKENDS`.
    runner : callable or None
        The backend's ``run`` function; ``None`` for the reference path.
    reason : str
        Why the reference path was taken (empty when a compiled backend runs or the
        reference was requested).
    """

    name: str
    runner: Callable[..., Any] | None
    reason: str = ""


def _module(name: str) -> ModuleType | None:
    path = COMPILED_BACKENDS[name]
    try:
        return importlib.import_module(path)
    except ModuleNotFoundError as exc:
        if exc.name == path:
            return None
        raise


def select_backend(filt: Any, model: Any, prior: Any, backend: str = "auto") -> Choice:
    """Choose the engine for ``filt`` on ``model`` with ``prior``.

    Parameters
    ----------
    filt : BayesFilter
    model : StateSpaceModel
    prior : belief at t0
    backend : {"auto", "reference", "compiled"}

    Returns
    -------
    Choice

    Raises
    ------
    ConfigError
        An unknown ``backend``; ``backend="compiled"`` for a combination that no compiled
        backend supports (the message names the unsupported piece).
    """
    if backend not in BACKENDS:
        raise ConfigError(f"backend: expected one of {list(BACKENDS)}, got {backend!r}")
    if backend == "reference":
        return Choice("reference", None, "")
    reasons: list[tuple[str, str]] = []
    for name in COMPILED_BACKENDS:
        mod = _module(name)
        if mod is None:
            continue
        handles = getattr(mod, "handles", None)
        if callable(handles) and not handles(filt):
            continue
        why = mod.supports(filt, model, prior)
        if why is None:
            return Choice(name, mod.run, "")
        reasons.append((name, str(why)))
    if not reasons:
        reason = f"no compiled backend handles filter {type(filt).__name__}"
    elif len(reasons) == 1:
        reason = reasons[0][1]
    else:
        reason = "; ".join(f"{name}: {why}" for name, why in reasons)
    if backend == "compiled":
        raise ConfigError(f"backend='compiled': {reason}")
    return Choice("reference", None, reason)
