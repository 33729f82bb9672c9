"""Where the shipped examples and documentation are, in an installed copy or a checkout.

A built package carries them in ``roboloc/_bundled/{examples,docs}`` (see ``setup.py``); an
editable install or a source checkout reads them from the repository's ``examples/`` and
``docs/`` folders, so both give the same files.
"""

from __future__ import annotations

from pathlib import Path

from roboloc.errors import ConfigError

__all__ = ["doc_path", "docs", "example_path", "examples", "resource_dir"]

_PACKAGE = Path(__file__).resolve().parent
_PATTERNS = {"examples": "*.toml", "docs": "*.md"}


def resource_dir(kind: str) -> Path:
    """The folder holding the ``"examples"`` or the ``"docs"``."""
    if kind not in _PATTERNS:
        raise ConfigError(f"resource kind {kind!r}: expected one of {sorted(_PATTERNS)}")
    bundled = _PACKAGE / "_bundled" / kind
    if bundled.is_dir():
        return bundled
    checkout = _PACKAGE.parents[1] / kind  # src/roboloc -> the repository
    if checkout.is_dir():
        return checkout
    raise ConfigError(f"this roboloc installation has no {kind} (looked in {bundled})")


def _names(kind: str) -> list[str]:
    return sorted(p.stem for p in resource_dir(kind).glob(_PATTERNS[kind]))


def examples() -> list[str]:
    """Names of the shipped example scenarios and campaigns (without ``.toml``)."""
    return _names("examples")


def docs() -> list[str]:
    """Names of the shipped documents (without ``.md``)."""
    return _names("docs")


def _path(kind: str, name: str) -> Path:
    suffix = _PATTERNS[kind][1:]
    stem = name[: -len(suffix)] if name.endswith(suffix) else name
    path = resource_dir(kind) / f"{stem}{suffix}"
    if not path.is_file():
        raise ConfigError(f"{kind[:-1]} {name!r}: not found; available: {', '.join(_names(kind))}")
    return path


def example_path(name: str) -> Path:
    """The file of example ``name`` (e.g. ``"paper_lab"``)."""
    return _path("examples", name)


def doc_path(name: str) -> Path:
    """The file of document ``name`` (e.g. ``"log_format"``)."""
    return _path("docs", name)
