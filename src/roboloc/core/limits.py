"""Memory estimates of large requests, checked against a limit before anything is allocated.

A grid at 0.1 mm, ten million particles or a scenario lasting 10^9 s would otherwise fail deep
inside NumPy ("Unable to allocate 62.7 GiB") or take the machine down. The functions here
estimate the bytes a request needs from its sizes alone and :func:`check_memory` refuses it
with a one-line :class:`~roboloc.errors.ResourceLimitError` naming the request, the estimate and
the limit.

The limit, in order of precedence:

1. an explicit ``limit`` argument (``RunConfig.max_memory``, a ``--max-memory`` flag);
2. :func:`set_memory_limit` (process-wide, e.g. set once by the CLI);
3. the environment variable ``ROBOLOC_MAX_MEMORY``;
4. :data:`DEFAULT_FRACTION` (50 %) of the machine's physical RAM (``os.sysconf``).

Sizes are given as bytes or as text such as ``"4GiB"``, ``"512 MB"``, ``"50%"`` (of RAM) or
``"none"`` (no limit).
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Mapping

from roboloc.errors import ConfigError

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

DEFAULT_FRACTION = 0.5
"""Default limit: this fraction of the machine's physical RAM."""
ENV_VAR = "ROBOLOC_MAX_MEMORY"
"""Environment variable holding the limit (a size, see :func:`parse_size`)."""

_FLOAT = 8
#: Bytes per grid cell and position axis / per cell for the grid filter's working arrays
#: (cell centres (N, d), log-weights, predicted weights, likelihood, two scratch arrays).
_GRID_PER_CELL_AXIS, _GRID_PER_CELL = _FLOAT, 6 * _FLOAT
#: Particle filter: particles, resampled copy, process-noise draws, proposal (4 x (N, n)).
_PF_COPIES = 4
#: Simulation: bytes per CSV cell while the tables are built and formatted (float + text).
_SIM_PER_CELL = 80
#: Simulation: columns per truth sample (truth, truth_clean: t x y z yaw; the trajectory's
#: position, velocity, acceleration, attitude and rates).
_SIM_TRUTH_COLUMNS = 10 + 20
_SIM_COLUMNS = {
    "uwb_range": 3,
    "uwb_tdoa": 4,
    "imu": 7,
    "odometry": 3,
    "wheels": 3,
    "qr": 5,
    "rssi": 3,
    "baro": 2,
}

_override: int | None = None


class ResourceLimitError(ConfigError):
    """A request whose estimated memory exceeds the limit (a :class:`ConfigError`: the fix is
    a coarser grid, fewer particles, a shorter scenario or a higher ``--max-memory``)."""


def physical_memory() -> int | None:
    """Physical RAM of the machine in bytes (``os.sysconf``), or None where unknown."""
    try:
        pages = os.sysconf("SC_PHYS_PAGES")
        size = os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, OSError, ValueError):
        return None
    if pages <= 0 or size <= 0:
        return None
    return int(pages) * int(size)


_UNITS = {
    "": 1,
    "b": 1,
    "k": 1000,
    "kb": 1000,
    "m": 1000**2,
    "mb": 1000**2,
    "g": 1000**3,
    "gb": 1000**3,
    "t": 1000**4,
    "tb": 1000**4,
    "kib": 1024,
    "mib": 1024**2,
    "gib": 1024**3,
    "tib": 1024**4,
}
_SIZE = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:[eE][+-]?[0-9]+)?)\s*([A-Za-z%]*)\s*$")


def parse_size(value: str | float | int | None, *, where: str = "max_memory") -> int | None:
    """Bytes of a size given as a number of bytes or text (``"4GiB"``, ``"800MB"``, ``"50%"``
    of the physical RAM); None, ``"none"`` or ``"off"`` = no limit.

    Raises
    ------
    ConfigError
        Unparsable text, a negative or zero size, a percentage outside (0, 100], or a
        percentage on a machine whose RAM is unknown (naming ``where``).
    """
    if value is None:
        return None
    if isinstance(value, bool):
        raise ConfigError(f"{where}: expected a size such as '4GiB' or '50%', got {value!r}")
    if isinstance(value, (int, float)):
        if not math.isfinite(value) or value <= 0:
            raise ConfigError(f"{where}: expected a positive number of bytes, got {value!r}")
        return int(value)
    text = str(value).strip().lower()
    if text in ("none", "off", "unlimited"):
        return None
    m = _SIZE.match(text)
    if m is None or (m.group(2) not in _UNITS and m.group(2) != "%"):
        raise ConfigError(
            f"{where}: expected a size such as '4GiB', '800MB', '50%' or 'none', got {value!r}"
        )
    num, unit = float(m.group(1)), m.group(2)
    if unit == "%":
        ram = physical_memory()
        if not 0.0 < num <= 100.0:
            raise ConfigError(f"{where}: expected a percentage in (0, 100], got {value!r}")
        if ram is None:
            raise ConfigError(f"{where}: {value!r}: the machine's RAM is unknown; give bytes")
        return int(ram * num / 100.0)
    if num <= 0:
        raise ConfigError(f"{where}: expected a positive size, got {value!r}")
    return int(num * _UNITS[unit])


def set_memory_limit(value: str | float | int | None) -> None:
    """Set the process-wide limit (e.g. from a ``--max-memory`` flag); None restores the
    environment / RAM default."""
    global _override
    _override = None if value is None else parse_size(value, where="--max-memory")
    if value is not None and _override is None:  # "none": no limit
        _override = -1


def memory_limit(limit: str | float | int | None = None) -> int | None:
    """The limit in bytes (None: no limit), resolved as described in the module docstring."""
    if limit is not None:
        return parse_size(limit)
    if _override is not None:
        return None if _override < 0 else _override
    env = os.environ.get(ENV_VAR)
    if env is not None and env.strip():
        return parse_size(env, where=f"environment variable {ENV_VAR}")
    ram = physical_memory()
    return None if ram is None else int(ram * DEFAULT_FRACTION)


def format_bytes(n: float) -> str:
    """``1.5 GiB``, ``820 MiB``, ``12 KiB``, ``100 B``."""
    for unit, size in (("TiB", 1024**4), ("GiB", 1024**3), ("MiB", 1024**2), ("KiB", 1024)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{int(n)} B"


def _source(limit: str | float | int | None) -> str:
    if limit is not None:
        return "max_memory"
    if _override is not None:
        return "--max-memory"
    if os.environ.get(ENV_VAR, "").strip():
        return ENV_VAR
    return f"{DEFAULT_FRACTION:.0%} of RAM; set --max-memory or {ENV_VAR}"


def check_memory(what: str, nbytes: float, limit: str | float | int | None = None) -> None:
    """Refuse a request of ``nbytes`` estimated bytes above the limit.

    Parameters
    ----------
    what : str
        The request, with the sizes that drive it (e.g. ``"grid: 8.4e9 cells at resolution
        0.0001 m"``); the message starts with it.
    nbytes : float
        Estimated bytes.
    limit : size, optional
        Explicit limit (see :func:`memory_limit`).

    Raises
    ------
    ResourceLimitError
        ``nbytes`` exceeds the limit: "<what>: needs about 62.7 GiB, more than the memory
        limit 3.9 GiB (50 % of RAM; ...)".
    """
    cap = memory_limit(limit)
    if cap is None or nbytes <= cap:
        return
    raise ResourceLimitError(
        f"{what}: needs about {format_bytes(nbytes)}, more than the memory limit "
        f"{format_bytes(cap)} ({_source(limit)})"
    )


def grid_bytes(n_cells: float, dims: int) -> float:
    """Estimated bytes of a grid filter over ``n_cells`` cells in ``dims`` position axes."""
    return float(n_cells) * (dims * _GRID_PER_CELL_AXIS + _GRID_PER_CELL)


def run_bytes(n_epochs: int, n_state: int, n_particles: int = 0) -> float:
    """Estimated bytes of a run's kept moments (filtered and predicted mean and covariance per
    epoch) plus, for a particle filter, its working particle arrays."""
    n, t = int(n_state), int(n_epochs)
    kept = 2.0 * t * (n + n * n) * _FLOAT
    return kept + float(_PF_COPIES) * n_particles * n * _FLOAT


def simulation_bytes(
    duration: float, truth_rate_hz: float, sensors: Mapping[str, tuple[float, int]]
) -> float:
    """Estimated bytes of simulating ``duration`` seconds.

    Parameters
    ----------
    duration : float
        Simulated time (s).
    truth_rate_hz : float
        Rate of the trajectory (truth) samples.
    sensors : mapping kind -> (rate_hz, streams)
        Each sensor's rate and number of parallel streams (anchors, pairs, beacons; 1 else).
    """
    cells = duration * truth_rate_hz * _SIM_TRUTH_COLUMNS
    for kind, (rate, streams) in sensors.items():
        cells += duration * rate * max(int(streams), 1) * _SIM_COLUMNS.get(kind, 4)
    return cells * _SIM_PER_CELL
