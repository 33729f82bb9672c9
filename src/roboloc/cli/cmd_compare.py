"""``roboloc compare``: a comparison campaign (filters x sensors x dims x speeds x seeds)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

__all__ = ["register"]


def compare(
    target: Annotated[
        Path,
        typer.Argument(
            help="A campaign TOML file (docs/campaign_format.md), or a scenario TOML file for a "
            "quick matrix given by the axis flags.",
            metavar="CAMPAIGN_OR_SCENARIO",
        ),
    ],
    out: Annotated[Path, typer.Option("--out", help="Campaign output folder.", metavar="DIR")],
    filters: Annotated[
        str | None,
        typer.Option(
            "--filters",
            help="Comma-separated filters: kf, ekf, ukf, grid, pf (default: the campaign's; "
            "ekf for a scenario).",
        ),
    ] = None,
    sensors: Annotated[
        str | None,
        typer.Option(
            "--sensors",
            help="Comma-separated sensor sets, sensors joined by '+', e.g. "
            "imu+qr,uwb_range,imu+uwb_range (default: the campaign's; uwb_range for a scenario).",
        ),
    ] = None,
    dims: Annotated[
        str | None,
        typer.Option("--dims", help="Comma-separated 2, 3 (default: the campaign's / scenario's)."),
    ] = None,
    speeds: Annotated[
        str | None,
        typer.Option(
            "--speeds", help="Comma-separated speeds in m/s (default: the campaign's / scenario's)."
        ),
    ] = None,
    seeds: Annotated[
        int | None,
        typer.Option("--seeds", help="Replicates per configuration (default: the campaign's; 10)."),
    ] = None,
    seed: Annotated[
        int | None,
        typer.Option(
            "--seed", help="Campaign seed every run seed derives from (default: the campaign's; 0)."
        ),
    ] = None,
    duration: Annotated[
        float | None,
        typer.Option(
            "--duration",
            help="Cut every scenario at this many seconds (default: the scenario's own length).",
        ),
    ] = None,
    executor: Annotated[
        str,
        typer.Option("--executor", help="local (default: processes on this machine) or dask."),
    ] = "local",
    scheduler: Annotated[
        str | None,
        typer.Option(
            "--scheduler",
            help="Dask scheduler address, e.g. tcp://host:8786 (default: a LocalCluster).",
            metavar="ADDRESS",
        ),
    ] = None,
    workers: Annotated[
        int | None,
        typer.Option(
            "--workers",
            help="Worker processes (default: all cores for local, 2 for a Dask LocalCluster; "
            "1 = serial).",
        ),
    ] = None,
    resume: Annotated[
        bool,
        typer.Option("--resume", help="Continue an interrupted campaign in DIR (default: off)."),
    ] = False,
    figures: Annotated[
        bool, typer.Option("--figures/--no-figures", help="Write DIR/figures/*.png (default: on).")
    ] = True,
    overwrite: Annotated[
        bool,
        typer.Option("--overwrite", help="Replace an existing campaign folder (default: off)."),
    ] = False,
) -> None:
    """Run a comparison campaign and write runs.parquet, summary, paired tests, figures.

    Every configuration (scenario x filter x sensor set x dims x speed) that can work runs on
    every seed; the others are listed with their reason in DIR/not_applicable.csv
    (docs/comparison.md).

    Example: roboloc compare examples/paper_campaign.toml --out campaign-out --seeds 5
    """
    import tomllib

    from roboloc.cli._common import emit, progress
    from roboloc.compare import Campaign, load_campaign, run_campaign
    from roboloc.errors import ConfigError

    try:
        doc = tomllib.loads(target.read_text(encoding="utf-8")) if target.is_file() else None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{target}: invalid TOML: {exc}") from None
    if doc is None:
        raise ConfigError(f"{target}: campaign or scenario file not found")
    if "scenarios" in doc:
        campaign = load_campaign(target).with_axes(
            filters=filters,
            sensors=sensors,
            dims=dims,
            speeds=speeds,
            seeds=seeds,
            seed=seed,
            duration=duration,
        )
    else:
        campaign = Campaign.from_axes(
            target,
            filters=filters or "ekf",
            sensors=sensors or "uwb_range",
            dims=dims,
            speeds=speeds,
            seeds=10 if seeds is None else seeds,
            seed=0 if seed is None else seed,
            duration=duration,
            name=target.stem,
        )
    with progress(f"compare {campaign.name}") as on_progress:
        res = run_campaign(
            campaign,
            out,
            executor=executor,
            workers=workers,
            scheduler=scheduler,
            resume=resume,
            overwrite=overwrite,
            on_progress=on_progress,
            figures=figures,
        )
    n_fail = int((res.runs["status"] != "ok").sum())
    n_sig = int(res.comparisons["significant"].sum()) if len(res.comparisons) else 0
    result = {
        "out": str(res.out_dir),
        "runs": len(res.runs),
        "failed": n_fail,
        "configurations": len(res.summary),
        "not_applicable": len(res.not_applicable),
        "comparisons": len(res.comparisons),
        "significant": n_sig,
    }
    text = (
        f"wrote {res.out_dir}: {len(res.runs)} runs ({n_fail} failed) over {len(res.summary)} "
        f"configurations, {len(res.not_applicable)} not applicable, {n_sig} of "
        f"{len(res.comparisons)} paired differences significant (Holm)"
    )
    cmp = res.comparisons
    if len(cmp):
        from roboloc.cli._common import warn

        for metric, g in cmp.groupby("metric"):
            best = float((g["min_p_attainable"] * len(g)).min())
            if best > res.campaign.alpha:
                warn(
                    f"{metric}: with these seeds no paired difference can be significant after "
                    f"Holm over {len(g)} comparisons (smallest attainable adjusted p "
                    f"{best:.3g} > alpha {res.campaign.alpha:g}); add seeds or narrow "
                    "statistics.compare_axes"
                )
    emit(result, text)


def register(app: typer.Typer) -> None:
    """Add ``compare`` to ``app``."""
    app.command()(compare)
