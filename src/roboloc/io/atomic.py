"""Atomic outputs: a file or a folder appears complete or not at all, with ordinary modes.

Everything roboloc writes (logs, estimates, demo folders, noise models) goes through these
helpers: content is written to a temporary sibling and renamed into place only when complete.
Files get mode 0644 and folders 0755 whatever the umask of the temporary-file functions (which
create 0600 / 0700). A path problem (the parent is a regular file, a read-only folder, a folder
where a file is to be written) is a :class:`~roboloc.errors.ConfigError` of one line naming
the path, raised before any work is done where it can be checked up front.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from roboloc.errors import ConfigError

__all__ = [
    "FILE_MODE",
    "FOLDER_MODE",
    "atomic_directory",
    "atomic_write_text",
    "check_output_file",
    "check_output_folder",
    "replace_directory",
]

FILE_MODE = 0o644
"""Mode of every file roboloc writes."""
FOLDER_MODE = 0o755
"""Mode of every folder roboloc writes."""


def _why(exc: OSError) -> str:
    if isinstance(exc, PermissionError):
        return "permission denied"
    if isinstance(exc, NotADirectoryError):
        return "a parent of this path is a regular file, not a folder"
    if isinstance(exc, IsADirectoryError):
        return "is a folder, expected a file"
    if isinstance(exc, FileExistsError):
        return "a parent of this path is a regular file, not a folder"
    return exc.strerror or type(exc).__name__


def _path_error(path: Path, exc: OSError, what: str) -> ConfigError:
    return ConfigError(f"{what}: {path}: cannot write: {_why(exc)}")


def _parent(target: Path) -> Path:
    return target.parent if str(target.parent) else Path(".")


def _check_parent(target: Path, what: str) -> None:
    """Refuse a target whose nearest existing ancestor is a regular file or not writable."""
    anc = _parent(target)
    while not anc.exists():
        if anc.parent == anc:
            break
        anc = anc.parent
    if anc.exists() and not anc.is_dir():
        raise ConfigError(f"{what}: {target}: cannot write: {anc} is a regular file, not a folder")
    if anc.is_dir() and not os.access(anc, os.W_OK | os.X_OK):
        raise ConfigError(f"{what}: {target}: cannot write: folder {anc} is not writable")


def check_output_file(path: str | os.PathLike[str], *, what: str = "output") -> None:
    """Raise a one-line :class:`ConfigError` if a file cannot be written at ``path``.

    ``what`` names the option or argument (e.g. ``"--out"``). Checks that ``path`` is not a
    folder and that its nearest existing parent is a writable folder.
    """
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"{what}: {p}: is a folder, expected a file name")
    _check_parent(p, what)


def check_output_folder(path: str | os.PathLike[str], *, what: str = "output") -> None:
    """Raise a one-line :class:`ConfigError` if a folder cannot be written at ``path`` (a
    regular file there, a non-writable parent)."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise ConfigError(f"{what}: {p}: is a regular file, expected a folder")
    if p.is_dir():
        if not os.access(p, os.W_OK | os.X_OK):
            raise ConfigError(f"{what}: {p}: cannot write: folder {p} is not writable")
        return
    _check_parent(p, what)


def _normalise_modes(root: Path) -> None:
    """Files 0644, folders 0755 below (and including) ``root``; symlinks untouched."""
    os.chmod(root, FOLDER_MODE)
    for dirpath, dirnames, filenames in os.walk(root):
        for d in dirnames:
            q = os.path.join(dirpath, d)
            if not os.path.islink(q):
                os.chmod(q, FOLDER_MODE)
        for f in filenames:
            q = os.path.join(dirpath, f)
            if not os.path.islink(q):
                os.chmod(q, FILE_MODE)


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

    If the block raises, the temporary folder is removed and ``target`` is untouched. Files
    written in the block end up 0644 and folders 0755.

    Raises
    ------
    ConfigError
        ``target`` exists and ``overwrite`` is False, or it cannot be created (a regular file
        on its path, a read-only parent): checked before any work is done.
    """
    target = Path(target)
    if target.exists() and not overwrite:
        raise ConfigError(f"{target}: already exists; pass overwrite=True to replace it")
    if target.exists() and not target.is_dir():
        raise ConfigError(f"{target}: is a regular file, expected a folder (not replaced)")
    _check_parent(target, "output folder")
    parent = _parent(target)
    try:
        parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.tmp-", dir=parent))
    except OSError as exc:
        raise _path_error(target, exc, "output folder") from None
    try:
        yield tmp
        _normalise_modes(tmp)
        try:
            replace_directory(tmp, target, overwrite)
        except OSError as exc:
            raise _path_error(target, exc, "output folder") from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` (UTF-8, ``\\n`` newlines) to ``path`` via a temporary file and a rename.

    The file gets mode 0644. An interrupted write leaves ``path`` as it was.

    Raises
    ------
    ConfigError
        ``path`` is a folder, a regular file is on its path, or its folder is not writable.
    """
    path = Path(path)
    check_output_file(path, what="output file")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as exc:
        raise _path_error(path, exc, "output file") from None
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, FILE_MODE)
        try:
            os.replace(tmp, path)
        except OSError as exc:
            raise _path_error(path, exc, "output file") from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
