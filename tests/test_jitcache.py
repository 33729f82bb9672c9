"""The numba cache refresh (roboloc._jitcache): stale kernels are never loaded."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from roboloc import _jitcache

PKG = Path(_jitcache.__file__).resolve().parent


def test_kernel_sources_are_exactly_the_cached_kernel_modules():
    """Every module with cache=True kernels is hashed, and nothing else is listed."""
    found = sorted(
        p.relative_to(PKG).as_posix()
        for p in PKG.rglob("*.py")
        if re.search(r"cache\s*=\s*True", p.read_text(encoding="utf-8"))
        and p.name != "_jitcache.py"
    )
    assert found == sorted(_jitcache.KERNEL_SOURCES)


def _tree(tmp_path: Path) -> Path:
    root = tmp_path / "pkg"
    for rel in _jitcache.KERNEL_SOURCES:
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(f"# {rel}\n", encoding="utf-8")
    return root


def _fake_cache(root: Path, rel: str) -> list[Path]:
    src = root / rel
    cache = src.parent / "__pycache__"
    cache.mkdir(exist_ok=True)
    files = [cache / f"{src.stem}.kern-10.py311.nbi", cache / f"{src.stem}.kern-10.py311.1.nbc"]
    for f in files:
        f.write_bytes(b"x")
    return files


def test_a_change_in_one_source_drops_every_cached_kernel(tmp_path):
    """An edit of models/_blocks.py (inlined into other modules' kernels) deletes the cached
    kernels of all kernel modules; an unchanged tree deletes nothing; other files in
    __pycache__ stay."""
    root = _tree(tmp_path)
    assert _jitcache.refresh(root) is False  # first run: nothing cached yet, stamp written
    kept = root / "filters" / "backends" / "__pycache__" / "grid.cpython-311.pyc"
    cached = _fake_cache(root, "filters/backends/particle.py") + _fake_cache(
        root, "filters/fast.py"
    )
    kept.write_bytes(b"pyc")
    assert _jitcache.refresh(root) is False
    assert all(f.exists() for f in cached)
    (root / "models" / "_blocks.py").write_text("# changed\n", encoding="utf-8")
    assert _jitcache.refresh(root) is True
    assert not any(f.exists() for f in cached)
    assert kept.exists()
    assert _jitcache.refresh(root) is False  # the new digest is stamped


def test_the_package_stamp_matches_its_sources():
    """Importing roboloc stamped the digest of the sources as they are now."""
    stamp = PKG / "__pycache__" / "kernels.sha256"
    if not stamp.exists():  # pragma: no cover
        pytest.skip(f"no stamp at {stamp} (a read-only install: numba caches elsewhere)")
    assert stamp.read_text(encoding="ascii") == _jitcache.digest(PKG)
