"""``roboloc evaluate``: accuracy, consistency and the true-model bound of an estimate."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

__all__ = ["register"]


def evaluate(
    est_dir: Annotated[Path, typer.Argument(help="Estimate folder written by roboloc run.")],
    truth: Annotated[Path, typer.Option("--truth", help="Log folder holding truth.csv.")],
    out: Annotated[Path, typer.Option("--out", help="metrics.json to write.")] = Path(
        "metrics.json"
    ),
    align: Annotated[str, typer.Option(help="ATE alignment: none, translation, se, sim.")] = "none",
    bound: Annotated[bool, typer.Option(help="Compute the PCRLB for the run.")] = True,
) -> None:
    """Evaluate EST_DIR against the truth of a log: accuracy, NEES/NIS, PCRLB (docs/metrics.md)."""
    from roboloc.pipeline.evaluate import evaluate_from_cli

    path = evaluate_from_cli(est_dir, truth, out, align=align, bound=bound)
    typer.echo(f"wrote {path}")


def register(app: typer.Typer) -> None:
    """Add ``evaluate`` to ``app``."""
    app.command()(evaluate)
