"""A minimal, deterministic TOML writer for roboloc's own files.

Python's standard library reads TOML (:mod:`tomllib`) but does not write it. roboloc only writes
small files (a log's ``meta.toml``, scenario snapshots), so this module serialises the subset it
needs: strings, booleans, integers, floats (shortest repr that round-trips exactly), arrays of
those, nested tables and arrays of tables. Keys are written in insertion order, so equal inputs
give byte-identical files, and ``tomllib.loads(dumps(d)) == d`` for every supported ``d``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from datetime import date, datetime, time
from pathlib import Path
from typing import Any

import numpy as np

from roboloc.errors import ConfigError

__all__ = ["dump", "dumps"]

_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")
_ESCAPES = {
    "\\": "\\\\",
    '"': '\\"',
    "\b": "\\b",
    "\t": "\\t",
    "\n": "\\n",
    "\f": "\\f",
    "\r": "\\r",
}


def _key(k: object, path: str) -> str:
    if not isinstance(k, str):
        raise ConfigError(f"{path}: TOML keys must be strings, got {type(k).__name__} {k!r}")
    return k if _BARE_KEY.match(k) else _string(k)


def _string(s: str) -> str:
    out = []
    for ch in s:
        if ch in _ESCAPES:
            out.append(_ESCAPES[ch])
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _float(x: float) -> str:
    if math.isnan(x):
        return "nan"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    r = repr(float(x))
    # repr always contains '.', 'e' or is like '1e+16'; both forms are valid TOML floats.
    return r


def _is_table(v: object) -> bool:
    return isinstance(v, Mapping)


def _is_table_array(v: object) -> bool:
    return (
        isinstance(v, Sequence)
        and not isinstance(v, str | bytes)
        and len(v) > 0
        and all(isinstance(e, Mapping) for e in v)
    )


def _value(v: Any, path: str) -> str:
    if isinstance(v, bool | np.bool_):
        return "true" if v else "false"
    if isinstance(v, int | np.integer):
        return str(int(v))
    if isinstance(v, float | np.floating):
        return _float(float(v))
    if isinstance(v, str):
        return _string(v)
    if isinstance(v, datetime | date | time):
        return v.isoformat()
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if isinstance(v, Path):
        return _string(str(v))
    if isinstance(v, Mapping):
        items = ", ".join(f"{_key(k, path)} = {_value(e, f'{path}.{k}')}" for k, e in v.items())
        return "{" + items + "}" if items else "{}"
    if isinstance(v, Sequence) and not isinstance(v, bytes):
        return "[" + ", ".join(_value(e, f"{path}[{i}]") for i, e in enumerate(v)) + "]"
    raise ConfigError(f"{path}: cannot write {type(v).__name__} {v!r} to TOML")


def _emit(table: Mapping[str, Any], prefix: list[str], lines: list[str], path: str) -> None:
    scalars = [(k, v) for k, v in table.items() if not (_is_table(v) or _is_table_array(v))]
    subtables = [(k, v) for k, v in table.items() if _is_table(v) or _is_table_array(v)]
    for k, v in scalars:
        if v is None:
            raise ConfigError(f"{path}{k}: TOML has no null; drop the key instead")
        lines.append(f"{_key(k, path)} = {_value(v, path + str(k))}")
    for k, v in subtables:
        name = [*prefix, _key(k, path)]
        if _is_table(v):
            if lines:
                lines.append("")
            lines.append("[" + ".".join(name) + "]")
            _emit(v, name, lines, f"{path}{k}.")
        else:
            for e in v:
                if lines:
                    lines.append("")
                lines.append("[[" + ".".join(name) + "]]")
                _emit(e, name, lines, f"{path}{k}[].")


def dumps(data: Mapping[str, Any]) -> str:
    """Serialise a mapping to a TOML document.

    Parameters
    ----------
    data : mapping
        Keys are strings; values are str, bool, int, float (also numpy scalars), arrays
        (lists, tuples, 1-D numpy arrays) of those, nested mappings (tables) and lists of
        mappings (arrays of tables). ``None`` is refused (TOML has no null).

    Returns
    -------
    str
        The document, ending with a newline. Floats use Python's shortest exact repr.

    Raises
    ------
    ConfigError
        For a value TOML cannot represent, naming its key path.
    """
    if not isinstance(data, Mapping):
        raise ConfigError(f"data: expected a mapping, got {type(data).__name__}")
    lines: list[str] = []
    _emit(data, [], lines, "")
    return "\n".join(lines) + "\n"


def dump(data: Mapping[str, Any], path: str | Path) -> None:
    """Write :func:`dumps` of ``data`` to ``path`` (UTF-8, ``\\n`` line endings)."""
    Path(path).write_text(dumps(data), encoding="utf-8", newline="\n")
