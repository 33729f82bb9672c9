"""Keep numba's on-disk kernel caches in step with every source they compile in.

roboloc's kernels are compiled with ``numba.njit(cache=True)``. numba keys a cached kernel on
its own file's modification time and size only, but a kernel inlines functions from other
files (``models/_blocks.py``, ``filters/backends/_gaussian_update.py`` ...). After one of
those changes (an edit in a checkout, or an upgrade that rewrites only some files) numba
would load a kernel compiled from the old code beside kernels compiled from the new: wrong
numbers at best, a segmentation fault at worst (seen in this project's tests).

:func:`refresh` hashes the content of every kernel source (:data:`KERNEL_SOURCES`) and, when
the digest differs from the one stamped beside the caches, deletes the cached kernels of all
of them, so numba recompiles everything once. It runs when :mod:`roboloc` is imported (before
any kernel module), reads about 0.5 MB and imports nothing but the standard library.

Caches numba keeps elsewhere (a read-only install, where it falls back to its user-wide
cache folder) are not touched; set ``NUMBA_CACHE_DIR`` to a fresh folder after an upgrade
there.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

__all__ = ["KERNEL_SOURCES", "refresh"]

#: Package-relative paths of every module with ``cache=True`` kernels (a test checks that
#: this is exactly the set of such files).
KERNEL_SOURCES: tuple[str, ...] = (
    "eval/_compiled.py",
    "eval/metrics.py",
    "filters/_kernels.py",
    "filters/backends/_eskf_kernels.py",
    "filters/backends/_fastexp.py",
    "filters/backends/_gaussian_kernels.py",
    "filters/backends/_gaussian_update.py",
    "filters/backends/_noise.py",
    "filters/backends/_random.py",
    "filters/backends/_runtime.py",
    "filters/backends/_step.py",
    "filters/backends/grid.py",
    "filters/backends/particle.py",
    "filters/fast.py",
    "models/_blocks.py",
)

_STAMP = "kernels.sha256"
_done = False


def digest(root: Path) -> str | None:
    """sha256 over the kernel sources under package folder ``root`` (None: one is missing)."""
    h = hashlib.sha256()
    try:
        for rel in KERNEL_SOURCES:
            h.update(rel.encode())
            h.update((root / rel).read_bytes())
    except OSError:
        return None
    return h.hexdigest()


def refresh(root: Path | None = None) -> bool:
    """Delete the cached kernels when a kernel source changed; True if it deleted any.

    Runs once per process (later calls return False at once). ``root`` is the package folder
    (default: this package's), for tests.
    """
    global _done
    if root is None:
        if _done:
            return False
        _done = True
        root = Path(__file__).resolve().parent
    new = digest(root)
    if new is None:  # pragma: no cover - an install without its sources
        return False
    stamp = root / "__pycache__" / _STAMP
    try:
        if stamp.read_text(encoding="ascii") == new:
            return False
    except OSError:
        pass
    deleted = False
    try:
        for rel in KERNEL_SOURCES:
            src = root / rel
            for f in (src.parent / "__pycache__").glob(f"{src.stem}.*.nb[ic]"):
                f.unlink(missing_ok=True)
                deleted = True
        stamp.parent.mkdir(exist_ok=True)
        tmp = stamp.with_name(f"{_STAMP}.{os.getpid()}.tmp")
        tmp.write_text(new, encoding="ascii")
        os.replace(tmp, stamp)
    except OSError:  # pragma: no cover - a read-only install: numba caches elsewhere
        pass
    return deleted
