"""The one way roboloc obtains random numbers.

All randomness in roboloc flows through a :class:`numpy.random.Generator` that the caller passes
in, or that :func:`as_generator` builds from an explicit integer seed. There is no global random
state: the same seed gives the same bytes out.
"""

from __future__ import annotations

import numbers

import numpy as np

from roboloc.errors import ConfigError

__all__ = ["SeedLike", "as_generator", "spawn"]

SeedLike = int | np.integer | np.random.Generator | np.random.SeedSequence


def as_generator(seed: SeedLike, *, name: str = "seed") -> np.random.Generator:
    """Return a ``numpy.random.Generator`` for ``seed``.

    Parameters
    ----------
    seed : int, numpy.random.SeedSequence or numpy.random.Generator
        An integer seed (>= 0), a ``SeedSequence``, or a ``Generator``, which is returned
        unchanged (so a caller can thread one generator through several calls).
    name : str
        Argument name used in error messages.

    Raises
    ------
    ConfigError
        If ``seed`` is ``None`` (roboloc never draws fresh OS entropy implicitly), negative,
        or of another type.
    """
    if isinstance(seed, np.random.Generator):
        return seed
    if isinstance(seed, np.random.SeedSequence):
        return np.random.Generator(np.random.PCG64(seed))
    if seed is None:
        raise ConfigError(
            f"{name}: got None; roboloc needs an explicit integer seed or numpy Generator "
            "so that runs are reproducible"
        )
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral):
        raise ConfigError(
            f"{name}: expected an int >= 0, a numpy SeedSequence or Generator, "
            f"got {type(seed).__name__} {seed!r}"
        )
    if int(seed) < 0:
        raise ConfigError(f"{name}: expected an int >= 0, got {int(seed)}")
    return np.random.Generator(np.random.PCG64(int(seed)))


def spawn(seed: SeedLike, n: int) -> list[np.random.Generator]:
    """Return ``n`` statistically independent generators derived from ``seed``.

    Used by Monte Carlo campaigns: run ``i`` of ``n`` always gets the same stream, whatever
    order or process the runs execute in. A ``Generator`` seed is advanced (its bit generator
    spawns children), an integer seed is expanded through ``SeedSequence.spawn``.
    """
    if n < 0:
        raise ConfigError(f"n: expected >= 0 generators, got {n}")
    if isinstance(seed, np.random.Generator):
        return list(seed.spawn(n))
    if isinstance(seed, np.random.SeedSequence):
        ss = seed
    else:
        as_generator(seed)  # validates
        ss = np.random.SeedSequence(int(seed))
    return [np.random.Generator(np.random.PCG64(child)) for child in ss.spawn(n)]
