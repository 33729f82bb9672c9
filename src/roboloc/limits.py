"""Memory limits of large requests: the public name of :mod:`roboloc.core.limits`.

The implementation lives in ``roboloc.core`` so that every layer (``sim``, ``filters``,
``pipeline``) may use it under the import rules of ``docs/architecture.md``.
"""

from __future__ import annotations

from roboloc.core.limits import (
    DEFAULT_FRACTION,
    ENV_VAR,
    ResourceLimitError,
    check_memory,
    format_bytes,
    grid_bytes,
    memory_limit,
    parse_size,
    physical_memory,
    run_bytes,
    set_memory_limit,
    simulation_bytes,
)

__all__ = [
    "DEFAULT_FRACTION",
    "ENV_VAR",
    "ResourceLimitError",
    "check_memory",
    "format_bytes",
    "grid_bytes",
    "memory_limit",
    "parse_size",
    "physical_memory",
    "run_bytes",
    "set_memory_limit",
    "simulation_bytes",
]
