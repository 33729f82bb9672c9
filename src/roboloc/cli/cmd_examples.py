"""``roboloc examples`` and ``roboloc docs``: the shipped scenarios and documentation."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

__all__ = ["register"]

examples_app = typer.Typer(
    help="The shipped example scenarios and campaigns.\n\nExample: roboloc examples copy ex",
    no_args_is_help=True,
)
docs_app = typer.Typer(
    help="The shipped documentation.\n\nExample: roboloc docs show log_format",
    no_args_is_help=True,
)


@examples_app.command("list")
def examples_list() -> None:
    """List the shipped examples with their first comment line.

    Example: roboloc examples list
    """
    from roboloc.cli._common import emit
    from roboloc.resources import example_path, examples

    rows = {name: _first_comment(example_path(name)) for name in examples()}
    emit(rows, "\n".join(f"{n:<28} {d}" for n, d in rows.items()))


@examples_app.command("copy")
def examples_copy(
    folder: Annotated[Path, typer.Argument(metavar="DIR", help="Folder to copy them into.")],
    overwrite: Annotated[bool, typer.Option(help="Replace files that exist.")] = False,
) -> None:
    """Copy every shipped example into DIR (created), so the README's tour runs there.

    Example: roboloc examples copy examples && roboloc simulate examples/paper_lab.toml --out lab
    """
    from roboloc.cli._common import emit
    from roboloc.errors import ConfigError
    from roboloc.io.atomic import atomic_write_text
    from roboloc.resources import example_path, examples

    if folder.exists() and not folder.is_dir():
        raise ConfigError(f"{folder}: exists and is not a folder")
    names = examples()
    clash = [n for n in names if (folder / f"{n}.toml").exists()]
    if clash and not overwrite:
        raise ConfigError(
            f"{folder / (clash[0] + '.toml')}: already exists; pass --overwrite to replace it"
        )
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for n in names:
        target = folder / f"{n}.toml"
        atomic_write_text(target, example_path(n).read_text(encoding="utf-8"))
        written.append(str(target))
    emit({"copied": written}, f"copied {len(written)} examples to {folder}")


@docs_app.command("list")
def docs_list() -> None:
    """List the shipped documents.

    Example: roboloc docs list
    """
    from roboloc.cli._common import emit
    from roboloc.resources import doc_path, docs

    rows = {name: _title(doc_path(name)) for name in docs()}
    emit(rows, "\n".join(f"{n:<16} {d}" for n, d in rows.items()))


@docs_app.command("show")
def docs_show(
    name: Annotated[str, typer.Argument(metavar="NAME", help="A document, e.g. log_format.")],
    path: Annotated[bool, typer.Option("--path", help="Print the file's path only.")] = False,
) -> None:
    """Print document NAME (Markdown), or its path with --path.

    Example: roboloc docs show log_format
    """
    from roboloc.resources import doc_path

    p = doc_path(name)
    typer.echo(str(p) if path else p.read_text(encoding="utf-8"))


def _first_comment(path: Path) -> str:
    for line in path.read_text(encoding="utf-8").splitlines():
        text = line.strip()
        if text.startswith("#"):
            return text.lstrip("# ").strip()
    return ""


def _title(path: Path) -> str:
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.startswith("#"):
            return line.lstrip("# ").strip()
    return ""


def register(app: typer.Typer) -> None:
    """Add ``examples`` and ``docs`` to ``app``."""
    app.add_typer(examples_app, name="examples")
    app.add_typer(docs_app, name="docs")
