"""Constants passed on to a cached numba kernel as run-time values, not as literals.

numba types a constant argument of a call inside compiled code as a literal
(``Literal[int](0)``), and a kernel with ``cache=True`` then compiles, and caches, one more
version of itself per literal it is called with. The online step kernels (``_step``) called
``jump_update`` with ``0, 0`` and ``run_unscented`` with ``0`` / ``1`` where the offline
kernels pass int64 loop indices, and gave them a writable copy of the motion parameters where
the offline kernels pass the read-only ``MotionSpec.params``, so a first online session
compiled both once more: 28 s of compiling, 11 s with this (``python
benchmarks/cold_compile.py``, 2 cores). A literal *flag* is kept where it is one on purpose:
the EKF's ``joseph = True`` / the UKF's ``False`` give each filter its own specialisation,
whose pruned branches make the EKF's loop 18-27 % faster than one compiled for a run-time
flag (measured on paper_lab / two_floor, 18 December).
"""

from __future__ import annotations

import functools
from typing import Any

from numba import njit

__all__ = ["runtime_int"]

_inline: Any = functools.partial(njit, cache=True, forceinline=True, _nrt=False)


@_inline
def runtime_int(v: int) -> int:
    """``v`` typed as a run-time ``int64`` (``v + 0`` is never a literal)."""
    return v + 0
