"""The package import rules of docs/architecture.md, checked on the source (static imports).

Each package may import only the roboloc packages listed for it; a violation names the file,
line and the forbidden import, so a new dependency that breaks the layering fails here.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "roboloc"

# package -> roboloc top-level modules/packages it may import (itself always allowed)
ALLOWED: dict[str, set[str]] = {
    "errors": set(),
    "rng": {"errors"},
    "_typing": set(),
    "core": {"errors", "rng", "_typing"},
    "models": {"errors", "rng", "_typing", "core"},
    "filters": {"errors", "rng", "_typing", "core", "models"},
    "io": {"errors", "rng", "_typing", "core", "models"},
    "eval": {"errors", "rng", "_typing", "core", "models", "io"},
    # The noise-model file type still lives in calibrate (DESIGN.md puts it in models).
    "sim": {"errors", "rng", "_typing", "core", "models", "io", "calibrate"},
    # Above the one door: the streaming session and the campaigns use the pipeline; the
    # report renders numbers it is given and never runs or evaluates anything itself.
    "online": {"errors", "rng", "_typing", "core", "models", "filters", "io", "pipeline"},
    "compare": {"errors", "rng", "_typing", "core", "models", "io", "eval", "sim", "pipeline"},
    "report": {"errors", "rng", "_typing", "core"},
}
THIRD_PARTY_CLI_ONLY = {"typer", "rich"}


def _imports(path: Path, src: Path = SRC) -> list[tuple[int, str]]:
    """(line, dotted module) of every import in ``path``, relative imports resolved."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    rel = path.relative_to(src.parent).with_suffix("")
    pkg_parts = list(rel.parts[:-1])  # the package a relative import starts from
    out: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.extend((node.lineno, a.name) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg_parts[: len(pkg_parts) - node.level + 1]
                mod = ".".join([*base, node.module] if node.module else base)
            else:
                mod = node.module or ""
            out.append((node.lineno, mod))
    return out


def _package_of(path: Path, src: Path = SRC) -> str:
    rel = path.relative_to(src)
    return rel.parts[0].removesuffix(".py")


def _violations(src: Path = SRC) -> list[str]:
    """The rule violations of every module under ``src`` (a ``roboloc`` package folder)."""
    bad: list[str] = []
    for path in sorted(src.rglob("*.py")):
        pkg = _package_of(path, src)
        for line, mod in _imports(path, src):
            top = mod.split(".")[0]
            where = f"{path.relative_to(src.parent)}:{line}"
            if top in THIRD_PARTY_CLI_ONLY and pkg not in ("cli",):
                bad.append(f"{where}: {pkg} imports {mod} (only cli may import typer/rich)")
            if top != "roboloc" or pkg not in ALLOWED:
                continue
            target = mod.split(".")[1] if "." in mod else ""
            if target and target != pkg and target not in ALLOWED[pkg]:
                bad.append(f"{where}: {pkg} imports {mod}")
    return bad


def test_rules_see_real_imports() -> None:
    """The checker finds a known import (so an empty violation list means something)."""
    mods = [m for _, m in _imports(SRC / "filters" / "run.py")]
    assert any(m.startswith("roboloc.core") for m in mods)


def test_checker_flags_a_forbidden_import(tmp_path: Path) -> None:
    """A synthetic eval module importing a filter is reported (in a copy of the layout under
    tmp_path: written into the source tree, it broke the rule check running beside it)."""
    fake = tmp_path / "roboloc" / "eval" / "_arch_probe_tmp.py"
    fake.parent.mkdir(parents=True)
    fake.write_text("from roboloc.filters import run_filter\n", encoding="utf-8")
    ok = tmp_path / "roboloc" / "eval" / "_arch_probe_ok.py"
    ok.write_text("from roboloc.io import read_log\n", encoding="utf-8")
    bad = _violations(tmp_path / "roboloc")
    assert bad == ["roboloc/eval/_arch_probe_tmp.py:1: eval imports roboloc.filters"]


@pytest.mark.parametrize("rule", ["layering"])
def test_import_rules_hold(rule: str) -> None:
    bad = _violations()
    assert not bad, "import rules of docs/architecture.md broken:\n" + "\n".join(bad)
