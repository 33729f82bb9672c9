"""The ``roboloc`` command: thin adapters over library functions.

Each command parses its arguments, calls one library function, writes files and returns an
exit code: 0 on success, 1 on a :class:`~roboloc.errors.RobolocError` (printed as one line),
2 on a usage error. Library modules are imported inside the commands so that ``roboloc --help``
starts fast.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

__all__ = ["app", "main"]

app = typer.Typer(
    name="roboloc",
    help="Indoor localization of mobile robots with recursive Bayesian estimation.",
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        from importlib.metadata import version

        typer.echo(f"roboloc {version('roboloc')}")
        raise typer.Exit(0)


@app.callback()
def _global(
    version: Annotated[
        bool,
        typer.Option(
            "--version", callback=_version, is_eager=True, help="Print the version and exit."
        ),
    ] = False,
    quiet: Annotated[
        bool, typer.Option("--quiet", "-q", help="No progress bars, summaries or warnings.")
    ] = False,
    json: Annotated[
        bool, typer.Option("--json", help="Print the command's result as one JSON document.")
    ] = False,
    debug: Annotated[bool, typer.Option("--debug", help="Show the traceback of an error.")] = False,
) -> None:
    """Indoor localization of mobile robots with recursive Bayesian estimation."""
    from roboloc.cli._common import STATE

    STATE.quiet, STATE.json, STATE.debug = quiet, json, debug


def _register_command_modules() -> None:
    """Add every ``roboloc.cli.cmd_*`` module's commands (each has ``register(app)``)."""
    import importlib
    import pkgutil

    import roboloc.cli

    for info in sorted(pkgutil.iter_modules(roboloc.cli.__path__), key=lambda m: m.name):
        if info.name.startswith("cmd_"):
            importlib.import_module(f"roboloc.cli.{info.name}").register(app)


@app.command()
def simulate(
    scenario: Annotated[Path, typer.Argument(help="Scenario TOML file.")],
    out: Annotated[Path, typer.Option("--out", help="Output log folder.")],
    seed: Annotated[int, typer.Option("--seed", help="Random seed.")] = 0,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing log folder.")] = False,
) -> None:
    """Simulate SCENARIO into a log folder OUT (the documented roboloc log format)."""
    from roboloc.sim import simulate_to_dir

    path = simulate_to_dir(scenario, out, seed, overwrite=overwrite)
    typer.echo(f"wrote log {path}")


@app.command()
def run(
    log_dir: Annotated[Path, typer.Argument(help="Log folder (roboloc log format).")],
    out: Annotated[Path, typer.Option("--out", help="Output estimate folder.")],
    filter: Annotated[
        str | None, typer.Option("--filter", help="kf, ekf, ukf, grid or pf.")
    ] = None,
    sensors: Annotated[
        str | None, typer.Option("--sensors", help="Comma-separated tables, e.g. uwb_range,qr.")
    ] = None,
    noise: Annotated[Path | None, typer.Option("--noise", help="Noise-model TOML.")] = None,
    config: Annotated[Path | None, typer.Option("--config", help="Run config TOML.")] = None,
    seed: Annotated[int | None, typer.Option("--seed", help="Random seed.")] = None,
    backend: Annotated[
        str | None,
        typer.Option("--backend", help="auto (default), reference or compiled."),
    ] = None,
    dims: Annotated[
        int | None,
        typer.Option("--dims", help="Position dimension 2 or 3 (default: the log's meta.toml)."),
    ] = None,
    gate: Annotated[
        float | None,
        typer.Option(
            "--gate",
            help="Chi-square gate probability for every measurement kind (default 0.999; "
            "1 = no gate).",
        ),
    ] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing folder.")] = False,
) -> None:
    """Run a filter over LOG_DIR and write the estimate folder OUT (docs/run.md)."""
    from roboloc.pipeline import run_from_cli

    path = run_from_cli(
        log_dir,
        filter,
        sensors,
        noise,
        config,
        out,
        seed,
        overwrite,
        backend=backend,
        dims=dims,
        gate=gate,
    )
    typer.echo(f"wrote estimate {path}")


@app.command()
def calibrate(
    kind: Annotated[str, typer.Argument(help="process, imu or uwb (paper Section V).")],
    input: Annotated[
        Path, typer.Argument(help="Campaign folder (simulate-campaign) or calibration CSV.")
    ],
    out: Annotated[Path, typer.Option("--out", help="noise.toml to write.")] = Path("noise.toml"),
    figures: Annotated[Path | None, typer.Option("--figures", help="Folder for figures.")] = None,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the bootstrap.")] = 0,
) -> None:
    """Calibrate model parameters: noise.toml plus calibration.json (docs/calibration.md)."""
    from roboloc.calibrate.cli import calibrate_from_cli

    path = calibrate_from_cli(kind, input, out, figures, seed)
    typer.echo(f"wrote {path} and {path.parent / 'calibration.json'}")


@app.command("simulate-campaign")
def simulate_campaign(
    kind: Annotated[str, typer.Argument(help="process, imu or uwb.")],
    out: Annotated[Path, typer.Option("--out", help="Campaign folder to create.")],
    seed: Annotated[int, typer.Option("--seed", help="Random seed.")] = 0,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing folder.")] = False,
    scenario: Annotated[
        Path | None,
        typer.Option(
            "--scenario",
            help="uwb only: run the grid protocol in this scenario's set-up (anchors, room, "
            "tag height, UWB noise and NLOS), so calibrate -> run uses the same hardware.",
        ),
    ] = None,
) -> None:
    """Simulate a Section V calibration campaign (the paper's protocols) into a folder."""
    from roboloc.calibrate.cli import simulate_campaign_to_dir

    extra = {} if scenario is None else {"scenario": scenario}
    path = simulate_campaign_to_dir(kind, out, seed, overwrite=overwrite, **extra)
    typer.echo(f"wrote campaign {path}")


@app.command()
def bench(
    out: Annotated[Path, typer.Option("--out", help="Folder for bench.json.")] = Path("bench-out"),
    smoke: Annotated[bool, typer.Option(help="Tiny sizes (seconds); figures meaningless.")] = False,
    cases: Annotated[
        str | None, typer.Option("--cases", help="Comma-separated subset: kf,kf_batch,ekf,...")
    ] = None,
) -> None:
    """Benchmark roboloc against FilterPy, pykalman, simdkalman, particles (docs/performance.md)."""
    from roboloc.bench import format_table, run_benchmarks

    names = None if cases is None else [c.strip() for c in cases.split(",") if c.strip()]
    report = run_benchmarks(out, smoke=smoke, cases=names)
    typer.echo(format_table(report))
    typer.echo(f"wrote {out / 'bench.json'}")
    if not report["agreement_ok"]:
        typer.echo("roboloc: error: a benchmark's agreement check failed (see the table)", err=True)
        raise typer.Exit(1)


_register_command_modules()


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    from roboloc.cli._common import STATE
    from roboloc.errors import RobolocError

    STATE.reset()
    try:
        # Outside standalone mode click returns a command's typer.Exit code instead of raising
        # it; keep it, so a failed step (e.g. a bench agreement check) exits non-zero.
        rc = app(args=argv, standalone_mode=False)
    except KeyboardInterrupt:
        typer.echo("roboloc: interrupted", err=True)
        return 130
    except RobolocError as exc:
        if STATE.debug:
            import traceback

            traceback.print_exc()
        typer.echo(f"roboloc: error: {exc}", err=True)
        return 1
    except typer.Exit as exc:
        return int(exc.exit_code)
    except typer.Abort as exc:
        if isinstance(exc.__cause__, KeyboardInterrupt):  # click turns Ctrl-C into Abort
            typer.echo("roboloc: interrupted", err=True)
            return 130
        typer.echo("roboloc: aborted", err=True)
        return 1
    except Exception as exc:
        # typer vendors its own click; recognise its exceptions by their interface
        show, code = getattr(exc, "show", None), getattr(exc, "exit_code", None)
        if callable(show) and isinstance(code, int):
            show()
            return code  # 2 for usage errors
        raise
    code = rc if isinstance(rc, int) and not isinstance(rc, bool) else 0
    if code == 130:  # typer turns Ctrl-C (KeyboardInterrupt) into exit code 130, silently
        typer.echo("roboloc: interrupted", err=True)
    return code


if __name__ == "__main__":
    sys.exit(main())
