"""``roboloc datasets list|info|fetch``: the recorded-dataset registry (docs/datasets.md)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

__all__ = ["register"]

datasets_app = typer.Typer(
    name="datasets",
    help="The recorded datasets: list them, show source / licence / checksums, fetch them."
    "\n\nExample: roboloc datasets fetch tuc_labyrinth --to datasets",
    no_args_is_help=True,
)


def _mb(n: int) -> str:
    return f"{n / 1e6:.1f} MB"


@datasets_app.command("list")
def list_() -> None:
    """List the registered datasets, whether each is present, and if it converts to a log.

    Example: roboloc datasets list
    """
    from roboloc.cli._common import emit
    from roboloc.errors import DataError
    from roboloc.io.datasets import find_dataset
    from roboloc.io.datasets.convert import NOT_CONVERTIBLE
    from roboloc.io.registry import REGISTRY

    rows: list[dict[str, Any]] = []
    for name, entry in REGISTRY.items():
        try:
            where: str | None = str(find_dataset(name))
        except DataError:
            where = None
        rows.append(
            {
                "name": name,
                "title": entry.title,
                "licence": entry.licence,
                "size_bytes": entry.size,
                "path": where,
                "convert": name not in NOT_CONVERTIBLE,
            }
        )

    def text() -> None:
        from rich.console import Console
        from rich.table import Table

        table = Table(title="roboloc datasets")
        for col in ("name", "size", "licence", "to a log", "present"):
            table.add_column(col)
        for r in rows:
            table.add_row(
                r["name"],
                _mb(r["size_bytes"]),
                r["licence"].split(";")[0],
                "yes" if r["convert"] else "no",
                "yes" if r["path"] else "no",
            )
        Console().print(table)
        print("details: roboloc datasets info NAME; get one: roboloc datasets fetch NAME --to DIR")

    emit({"datasets": rows}, text)


@datasets_app.command("info")
def info(
    name: Annotated[str, typer.Argument(metavar="NAME", help="Dataset name (datasets list).")],
) -> None:
    """Show the source, licence, what is derived, and every file with its size and sha256.

    Example: roboloc datasets info tuc_labyrinth
    """
    from roboloc.cli._common import emit
    from roboloc.io.datasets.convert import NOT_CONVERTIBLE
    from roboloc.io.registry import describe, registry_entry

    entry = registry_entry(name)
    result = describe(entry)
    result["convertible"] = entry.name not in NOT_CONVERTIBLE
    if entry.name in NOT_CONVERTIBLE:
        result["not_convertible_reason"] = NOT_CONVERTIBLE[entry.name]

    def text() -> None:
        print(f"{entry.name}: {entry.title}")
        print(f"  folder   {entry.folder} ({_mb(entry.size)}, {len(entry.files)} files)")
        print(f"  source   {entry.source} at {entry.commit}")
        print(f"  licence  {entry.licence}")
        if entry.derived:
            print(f"  derived  {entry.derived}")
        if entry.name in NOT_CONVERTIBLE:
            print(f"  convert  no: {NOT_CONVERTIBLE[entry.name]}")
        else:
            print(f"  convert  roboloc convert dataset {entry.name} --out LOG_DIR")
        for f in entry.files:
            src = f.url or "(mirror only)"
            print(f"  {f.sha256}  {f.size:>9}  {f.path}  {src}")

    emit(result, text)


@datasets_app.command("verify")
def verify(
    name: Annotated[str, typer.Argument(metavar="NAME", help="Dataset name (datasets list).")],
    path: Annotated[
        Path | None,
        typer.Option(
            "--path",
            metavar="DIR",
            show_default="$ROBOLOC_DATASETS, else ../shared/datasets, ./datasets",
            help="Folder holding the dataset folders (or the dataset folder itself).",
        ),
    ] = None,
) -> None:
    """Check a local copy of NAME against the registry: every file present, size and sha256.

    Example: roboloc datasets verify tuc_labyrinth
    """
    from roboloc.cli._common import emit
    from roboloc.errors import DataError
    from roboloc.io.datasets import find_dataset
    from roboloc.io.registry import registry_entry, verify_folder

    entry = registry_entry(name)
    folder = find_dataset(entry.name, path)
    problems = verify_folder(entry, folder)
    if problems:
        more = f" ({len(problems) - 1} more)" if len(problems) > 1 else ""
        raise DataError(f"{folder}: does not match the registry: {problems[0]}{more}")
    emit(
        {"path": str(folder), "files": len(entry.files), "verified": True},
        f"{folder}: {len(entry.files)} files, every size and sha256 as registered",
    )


@datasets_app.command("fetch")
def fetch(
    name: Annotated[str, typer.Argument(metavar="NAME", help="Dataset name (datasets list).")],
    to: Annotated[
        Path | None,
        typer.Option(
            "--to",
            metavar="DIR",
            show_default="$ROBOLOC_DATASETS, else ./datasets",
            help="Folder holding the dataset folders; the dataset lands in DIR/FOLDER, where "
            "roboloc's loaders and `convert dataset` find it (./datasets is searched by "
            "default; elsewhere pass --path DIR or set ROBOLOC_DATASETS).",
        ),
    ] = None,
    mirror: Annotated[
        str | None,
        typer.Option(
            "--mirror",
            metavar="URL",
            show_default="none: the original sources",
            help="Base URL of a copy of the collection (URL/FOLDER/PATH); needed for derived "
            "files. http://, https:// or file://.",
        ),
    ] = None,
    overwrite: Annotated[
        bool,
        typer.Option(
            "--overwrite",
            help="Replace an existing folder that fails verification (default: refuse).",
        ),
    ] = False,
    timeout: Annotated[
        float, typer.Option("--timeout", metavar="S", help="Socket timeout per request, seconds.")
    ] = 30.0,
) -> None:
    """Download dataset NAME into DIR, verify every sha256, resume a partial download.

    Example: roboloc datasets fetch tuc_labyrinth --to datasets
    """
    import os

    from roboloc.cli._common import emit, progress
    from roboloc.io.datasets.convert import NOT_CONVERTIBLE
    from roboloc.io.registry import fetch_dataset, registry_entry

    entry = registry_entry(name)
    if to is None:
        to = Path(os.environ.get("ROBOLOC_DATASETS", "").strip() or "datasets")
    with progress(f"fetching {entry.name}", total=entry.size) as on_progress:
        res = fetch_dataset(
            entry, to, mirror=mirror, overwrite=overwrite, timeout=timeout, on_progress=on_progress
        )
    result = {
        "path": str(res.path),
        "downloaded_bytes": res.downloaded_bytes,
        "resumed": list(res.resumed),
        "skipped": list(res.skipped),
        "already_present": res.already_present,
    }

    def text() -> None:
        if res.already_present:
            print(f"{res.path}: already present, every file verified")
        else:
            print(f"fetched {entry.name} into {res.path} ({_mb(res.downloaded_bytes)}), verified")
        if res.resumed:
            print(f"  resumed: {', '.join(res.resumed)}")
        if res.skipped:
            print(f"  not fetched (documentation, from a mirror only): {', '.join(res.skipped)}")
        if entry.name not in NOT_CONVERTIBLE:
            print(f"  next: roboloc convert dataset {entry.name} --path {to} --out LOG_DIR")

    emit(result, text)


def register(app: typer.Typer) -> None:
    """Add ``datasets list|info|fetch`` to ``app``."""
    app.add_typer(datasets_app, name="datasets")
