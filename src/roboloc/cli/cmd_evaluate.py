"""``roboloc evaluate``: accuracy, drift, consistency and the true-model bound of an estimate."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any

import typer

__all__ = ["register"]

_INPUTS = (
    "a TUM file (t x y z qx qy qz qw), a CSV file (header t, x, y[, z][, yaw | qx, qy, qz, "
    "qw]), a roboloc estimate folder or a roboloc log folder (its truth.csv)"
)


def evaluate(
    est: Annotated[
        Path,
        typer.Argument(metavar="EST", help=f"The estimate: {_INPUTS}.", show_default=False),
    ],
    truth: Annotated[
        Path,
        typer.Option(
            "--truth", metavar="REF", help=f"The reference: {_INPUTS}.", show_default=False
        ),
    ],
    out: Annotated[
        Path,
        typer.Option("--out", metavar="FILE", help="metrics.json to write."),
    ] = Path("metrics.json"),
    align: Annotated[
        str,
        typer.Option(
            "--align",
            metavar="MODE",
            help="ATE alignment: none, translation, se (rigid; evo -a) or sim "
            "(with scale; evo -as).",
        ),
    ] = "none",
    delta: Annotated[
        str,
        typer.Option(
            "--delta",
            metavar="SPACING",
            help="RPE pair spacing along the reference: metres (1m) or seconds (0.5s).",
        ),
    ] = "1m",
    t_offset: Annotated[
        float,
        typer.Option(
            "--t-offset", metavar="SECONDS", help="Seconds added to the estimate's times."
        ),
    ] = 0.0,
    t_max_diff: Annotated[
        float | None,
        typer.Option(
            "--t-max-diff",
            metavar="SECONDS",
            help="Nearest-timestamp association within this many seconds, like evo_ape "
            "(default: 0.01 for a TUM / CSV reference; a roboloc log's truth is interpolated).",
            show_default=False,
        ),
    ] = None,
    window: Annotated[
        str | None,
        typer.Option(
            "--window",
            metavar="T0:T1",
            help="Score only the reference's times in [T0, T1] s (e.g. 6.4:60: a recording's "
            "flight, or the part a calibration did not use); default: all.",
            show_default=False,
        ),
    ] = None,
    bound: Annotated[
        bool,
        typer.Option(
            "--bound/--no-bound",
            help="Compute the true-model PCRLB (a roboloc estimate against a simulated log only).",
        ),
    ] = True,
    plot: Annotated[
        Path | None,
        typer.Option(
            "--plot",
            metavar="DIR",
            help="Write trajectory, error, NEES and error-CDF figures (PNG) to this new folder "
            "(default: none).",
            show_default=False,
        ),
    ] = None,
    export_tum: Annotated[
        Path | None,
        typer.Option(
            "--export-tum",
            metavar="DIR",
            help="Write the associated estimate.tum and reference.tum (for evo_ape / evo_rpe) "
            "to this new folder (default: none).",
            show_default=False,
        ),
    ] = None,
    overwrite: Annotated[
        bool,
        typer.Option(
            "--overwrite", help="Replace an existing --out file, --plot or --export-tum folder."
        ),
    ] = False,
) -> None:
    """Score the estimate EST against the reference REF: RMSE, ATE, RPE, NEES / NIS and the
    bound, printed as a table with what is out of bounds, and written to metrics.json
    (docs/metrics.md).

    Example: roboloc evaluate est --truth log --plot figures
    """
    from roboloc.cli._common import emit
    from roboloc.eval.run import parse_window, run_evaluate

    comp, written = run_evaluate(
        est,
        truth,
        out,
        align=align,
        bound=bound,
        t_offset=t_offset,
        t_max_diff=t_max_diff,
        delta=delta,
        plot_dir=plot,
        export_tum=export_tum,
        overwrite=overwrite,
        window=None if window is None else parse_window(window),
    )
    result = comp.to_json_dict()
    result["written"] = {k: str(v) for k, v in written.items()}
    from roboloc.eval.metrics import _json_value

    emit(_json_value(result), lambda: _print(comp, written))


def _print(comp: Any, written: dict[str, Path]) -> None:
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    ev = comp.evaluation
    inp = ev.details["inputs"]
    win = ev.details.get("window_s")
    within = "" if win is None else f" in {win[0]:g}..{win[1]:g} s"
    title = (
        f"{inp['estimate']['path']} vs {inp['reference']['path']} "
        f"({ev.details['association']['n_pairs']} epochs{within})"
    )
    table = Table(title=escape(title))
    for col, just in (
        ("metric", "left"),
        ("value", "right"),
        ("bound", "left"),
        ("status", "left"),
    ):
        table.add_column(col, justify=just)  # type: ignore[arg-type]
    for row in comp.headline():
        status = f"[bold red]{escape(row.status)}[/]" if row.out else escape(row.status)
        table.add_row(escape(row.metric), escape(row.value), escape(row.bound), status)
    con = Console()
    con.print(table)
    label = ev.details.get("bound")
    pcrlb = ev.metrics.get("pcrlb_rmse_m")
    if isinstance(label, str) and isinstance(pcrlb, float) and math.isfinite(pcrlb):
        con.print(f"bound: {label}", highlight=False)  # what the ratio is against
    for note in comp.notes:
        con.print(f"note: {note}", highlight=False)
    bad = comp.out_of_bounds()
    if bad:
        con.print(
            "out of bounds: " + "; ".join(f"{r.metric} ({r.status})" for r in bad), highlight=False
        )
    else:
        con.print("out of bounds: nothing", highlight=False)
    for key, path in written.items():
        con.print(f"wrote {key}: {path}", highlight=False)


def register(app: typer.Typer) -> None:
    """Add ``evaluate`` to ``app``."""
    app.command()(evaluate)
