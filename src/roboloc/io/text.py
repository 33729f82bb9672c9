"""Reading text inputs so that every decoding or file-system problem is one clear error.

Every file roboloc reads as text (log tables, ``meta.toml``, scenarios, run configurations,
noise files) is UTF-8. :func:`read_text` reads one and turns a non-UTF-8 byte into a
:class:`~roboloc.errors.DataError` naming the file and the byte offset, and a missing file, a
folder where a file is expected or a permission problem into a one-line error.
:func:`utf8_error` locates the first bad byte of a file that a reader (pandas, pyarrow)
refused, without loading it whole.
"""

from __future__ import annotations

import codecs
import os
from pathlib import Path

from roboloc.errors import DataError, RobolocError

__all__ = ["check_utf8", "os_error", "read_text", "utf8_error"]

_CHUNK = 1 << 20


def utf8_error(path: str | os.PathLike[str]) -> DataError | None:
    """The :class:`DataError` for the first byte of ``path`` that is not UTF-8, or None.

    Reads the file in 1 MiB chunks through an incremental decoder, so the offset is that of
    the file (a reader's own ``UnicodeDecodeError`` gives the offset within its buffer).
    """
    p = Path(path)
    dec = codecs.getincrementaldecoder("utf-8")("strict")
    offset = 0
    try:
        with open(p, "rb") as fh:
            while True:
                chunk = fh.read(_CHUNK)
                final = not chunk
                try:
                    dec.decode(chunk, final=final)
                except UnicodeDecodeError as exc:
                    # exc.start is relative to the pending buffer (earlier partial bytes + chunk)
                    pending = len(exc.object) - len(chunk)
                    at = offset - pending + exc.start
                    bad = exc.object[exc.start : exc.start + 1]
                    return _decode_error(p, at, bad)
                if final:
                    return None
                offset += len(chunk)
    except OSError as exc:
        raise os_error(p, exc, "read") from None


def _decode_error(p: Path, at: int, bad: bytes) -> DataError:
    return DataError(
        f"{p}: byte offset {at}: byte 0x{bad.hex() or '??'} is not UTF-8 text; save the file "
        "as UTF-8"
    )


def check_utf8(path: str | os.PathLike[str]) -> None:
    """Raise the :func:`utf8_error` of ``path`` if it has one (a missing file is left to the
    caller's own check)."""
    p = Path(path)
    if not p.is_file():
        return
    err = utf8_error(p)
    if err is not None:
        raise err


def os_error(path: str | os.PathLike[str], exc: OSError, action: str) -> RobolocError:
    """A one-line :class:`DataError` for an ``OSError`` raised while ``action`` -ing ``path``."""
    p = Path(path)
    if isinstance(exc, IsADirectoryError):
        why = "is a folder, expected a file"
    elif isinstance(exc, NotADirectoryError):
        why = "a parent of this path is a regular file, not a folder"
    elif isinstance(exc, PermissionError):
        why = "permission denied"
    elif isinstance(exc, FileNotFoundError):
        why = "not found"
    else:
        why = exc.strerror or type(exc).__name__
    return DataError(f"{p}: cannot {action}: {why}")


def read_text(path: str | os.PathLike[str]) -> str:
    """The UTF-8 text of ``path`` (a leading byte-order mark is kept as ``\\ufeff``).

    Raises
    ------
    DataError
        A byte that is not UTF-8 (naming the file and the byte offset); the path is a folder;
        permission denied; any other ``OSError``.
    FileNotFoundError
        The file does not exist (callers raise their own "not found" error).
    """
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise
    except OSError as exc:
        raise os_error(p, exc, "read") from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise _decode_error(p, exc.start, data[exc.start : exc.start + 1]) from None
