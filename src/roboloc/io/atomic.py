"""Atomic outputs: a file or a folder appears complete or not at all.

Everything roboloc writes (logs, estimates, demo folders, noise models) goes through these
helpers: content is written to a temporary sibling and renamed into place only when complete.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from roboloc.errors import ConfigError

__all__ = ["atomic_directory", "atomic_write_text", "replace_directory"]


def replace_directory(tmp: Path, target: Path, overwrite: bool) -> None:
    """Rename the finished folder ``tmp`` to ``target``.

    With ``overwrite`` an existing ``target`` is first renamed aside, the new folder renamed
    into place, then the old one deleted: at no time is a partial folder visible at ``target``.
    """
    if not target.exists():
        os.rename(tmp, target)
        return
    if not overwrite:
        raise ConfigError(f"{target}: already exists; pass overwrite=True to replace it")
    old = Path(tempfile.mkdtemp(prefix=f".{target.name}.old-", dir=target.parent))
    os.rmdir(old)
    os.rename(target, old)
    try:
        os.rename(tmp, target)
    except BaseException:
        os.rename(old, target)
        raise
    if old.is_dir() and not old.is_symlink():
        shutil.rmtree(old)
    else:
        old.unlink()


@contextmanager
def atomic_directory(target: str | os.PathLike[str], *, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary folder that becomes ``target`` when the block completes.

    If the block raises, the temporary folder is removed and ``target`` is untouched.

    Raises
    ------
    ConfigError
        ``target`` exists and ``overwrite`` is False (checked before any work is done).
    """
    target = Path(target)
    if target.exists() and not overwrite:
        raise ConfigError(f"{target}: already exists; pass overwrite=True to replace it")
    parent = target.parent if str(target.parent) else Path(".")
    parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.tmp-", dir=parent))
    try:
        yield tmp
        os.chmod(tmp, 0o755)
        replace_directory(tmp, target, overwrite)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` (UTF-8, ``\\n`` newlines) to ``path`` via a temporary file and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
