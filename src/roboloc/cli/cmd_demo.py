"""``roboloc demo``: the paper end to end (the README's main-job command)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

__all__ = ["register"]


def demo(
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("roboloc-demo"),
    seed: Annotated[int, typer.Option("--seed", help="Random seed.")] = 0,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing output folder.")] = False,
    quick: Annotated[bool, typer.Option(help="Smaller Monte Carlo sizes (seconds).")] = False,
) -> None:
    """Run the paper's examples end to end and write a summary, tables and figures to OUT."""
    from roboloc.cli._common import emit
    from roboloc.experiments.demo import run_demo

    summary = run_demo(out, seed=seed, overwrite=overwrite, quick=quick)
    emit(summary, lambda: _echo_summary(summary, out))


def _echo_summary(summary: dict[str, object], out: Path) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"roboloc demo -> {out}")
    table.add_column("result")
    table.add_column("value", justify="right")
    for key, value in summary.items():
        table.add_row(key, f"{value:.4g}" if isinstance(value, float) else str(value))
    Console().print(table)


def register(app: typer.Typer) -> None:
    """Add ``demo`` to ``app``."""
    app.command()(demo)
