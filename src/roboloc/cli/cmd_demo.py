"""``roboloc demo``: the paper end to end (the README's main-job command)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import typer

__all__ = ["register"]


def demo(
    out: Annotated[
        Path,
        typer.Option("--out", metavar="DIR", help="Output folder (written atomically)."),
    ] = Path("roboloc-demo"),
    seed: Annotated[
        int, typer.Option("--seed", metavar="N", help="Master random seed (>= 0).")
    ] = 0,
    overwrite: Annotated[
        bool,
        typer.Option("--overwrite", help="Replace an existing output folder. Default: refuse to."),
    ] = False,
    quick: Annotated[
        bool,
        typer.Option(
            "--quick",
            help="Small Monte Carlo sizes (a first look; the tests use it). Default: full sizes.",
        ),
    ] = False,
    workers: Annotated[
        int,
        typer.Option(
            "--workers",
            metavar="N",
            help="Worker processes of the comparison campaign (1: serial, in this process).",
        ),
    ] = 1,
) -> None:
    """Run the paper end to end on the built-in lab and write DIR/report.html.

    Calibration campaigns of Section V (process, IMU, UWB) -> noise models -> technique
    advisor -> self-navigation of Section VI at 1.0 and 0.5 m/s -> Table I error split ->
    techniques in the lab -> a run with the calibrated noise file (NEES, NIS) -> comparison
    campaign -> one self-contained report page, summary.json (every number of the page),
    noise.toml and figures/.

    Example: roboloc demo --out demo --quick
    """
    from roboloc.cli._common import STATE, emit
    from roboloc.errors import ConfigError
    from roboloc.experiments.demo import headline, run_demo

    if out.exists() and not overwrite:
        raise ConfigError(f"{out}: already exists; pass --overwrite to replace it")
    if seed < 0:
        raise ConfigError(f"--seed: expected an integer >= 0, got {seed}")
    with _display(not (STATE.quiet or STATE.json)) as (on_stage, on_progress):
        res = run_demo(
            out,
            seed=seed,
            overwrite=overwrite,
            quick=quick,
            workers=workers,
            on_stage=on_stage,
            on_progress=on_progress,
        )
    rows = headline(res.summary)
    result = {
        "report": str(res.report),
        "summary_json": str(res.out / "summary.json"),
        "elapsed_s": round(res.elapsed_s, 2),
        "headline": dict(rows),
        "summary": res.summary,
    }
    emit(result, lambda: _print(rows, res))


@contextmanager
def _display(
    wanted: bool,
) -> Iterator[tuple[Callable[[str, int, int], None], Callable[[int, int], None]]]:
    """Stage names (and the campaign's bar) on stderr when it is a terminal; else nothing."""
    import sys

    if not (wanted and sys.stderr.isatty()):
        yield (lambda name, i, n: None), (lambda done, total: None)
        return
    from roboloc.cli._common import progress_bar

    bar = progress_bar()
    with bar:
        stage_task = bar.add_task("starting", total=None)
        sub: dict[str, Any] = {}

        def on_stage(name: str, i: int, n: int) -> None:
            bar.update(stage_task, description=f"[{i + 1}/{n}] {name}", completed=i, total=n)
            if "task" in sub:
                bar.remove_task(sub.pop("task"))

        def on_progress(done: int, total: int) -> None:
            if "task" not in sub:
                sub["task"] = bar.add_task("  runs", total=total)
            bar.update(sub["task"], completed=done, total=total)

        yield on_stage, on_progress


def _print(rows: list[tuple[str, str]], res: Any) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"roboloc demo ({res.elapsed_s:.0f} s)", show_header=False)
    table.add_column("result")
    table.add_column("value")
    for k, v in rows:
        table.add_row(k, v)
    con = Console()
    con.print(table)
    con.print(f"report: {res.report}")


def register(app: typer.Typer) -> None:
    """Add ``demo`` to ``app``."""
    app.command()(demo)
