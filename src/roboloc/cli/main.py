"""The ``roboloc`` command: thin adapters over library functions.

Each command parses its arguments, calls one library function, writes files and returns an
exit code: 0 on success, 1 on a :class:`~roboloc.errors.RobolocError` (printed as one line),
2 on a usage error. Library modules are imported inside the commands so that ``roboloc --help``
starts fast.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer

__all__ = ["app", "main"]


def _usage_name(self: Any) -> str:
    """Usage lines read ``LOG_DIR`` / ``[LOG_DIR]``, as in most Unix tools (typer 0.29 writes
    required arguments as ``{LOG_DIR}``)."""
    name = str(self.display_name_raw)
    name = name if self.required else f"[{name}]"
    return name + ("..." if self.nargs != 1 else "")


typer.core.TyperArgument._usage_display_name = _usage_name  # type: ignore[method-assign]

app = typer.Typer(
    name="roboloc",
    help="Indoor localization of mobile robots with recursive Bayesian estimation.",
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # plain click help: paragraphs re-wrapped to the terminal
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
    max_memory: Annotated[
        str | None,
        typer.Option(
            "--max-memory",
            metavar="SIZE",
            show_default="$ROBOLOC_MAX_MEMORY, else 50% of RAM",
            help="Refuse work estimated above SIZE (bytes, 800MB, 4GiB, 50%, none) before "
            "allocating it: grid cells, particles, kept moments, simulated samples.",
        ),
    ] = None,
) -> None:
    """Indoor localization of mobile robots with recursive Bayesian estimation."""
    from roboloc.cli._common import STATE

    STATE.quiet, STATE.json, STATE.debug = quiet, json, debug
    if max_memory is not None:
        from roboloc.limits import set_memory_limit

        set_memory_limit(max_memory)


def _register_command_modules() -> None:
    """Add every ``roboloc.cli.cmd_*`` module's commands (each has ``register(app)``)."""
    import importlib
    import pkgutil

    import roboloc.cli

    for info in sorted(pkgutil.iter_modules(roboloc.cli.__path__), key=lambda m: m.name):
        if info.name.startswith("cmd_"):
            importlib.import_module(f"roboloc.cli.{info.name}").register(app)


# The valid values are written out here so that ``roboloc --help`` does not import the library;
# tests/test_cli_help.py checks that they equal the library's registries.
FILTER_CHOICES = ("kf", "ekf", "ukf", "grid", "pf")
BACKEND_CHOICES = ("auto", "reference", "compiled")
SENSOR_CHOICES = ("uwb_range", "uwb_tdoa", "imu", "odometry", "wheels", "qr", "rssi", "baro")
CALIBRATION_KINDS = ("process", "imu", "uwb")


def _check_choice(value: Any, valid: tuple[Any, ...], option: str) -> None:
    """A usage error (exit 2) naming the option and its valid values."""
    if value is not None and value not in valid:
        raise typer.BadParameter(
            f"{value!r} is not one of {', '.join(map(str, valid))}", param_hint=f"'{option}'"
        )


@app.command()
def simulate(
    scenario: Annotated[Path, typer.Argument(metavar="SCENARIO", help="Scenario TOML file.")],
    out: Annotated[Path, typer.Option("--out", metavar="LOG_DIR", help="Log folder to write.")],
    seed: Annotated[int, typer.Option("--seed", help="Random seed.")] = 0,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing log folder.")] = False,
) -> None:
    """Simulate SCENARIO into the log folder LOG_DIR (`roboloc docs show log_format`).

    The log holds every sensor table, truth.csv, meta.toml and truth_model.json (the true
    generative model, from which `roboloc evaluate` computes the bound).

    Example: roboloc simulate examples/paper_lab.toml --out lab --seed 1
    """
    from roboloc.cli._common import emit
    from roboloc.sim import simulate_to_dir

    path = simulate_to_dir(scenario, out, seed, overwrite=overwrite)
    emit({"log": str(path)}, f"wrote log {path}")


@app.command()
def run(
    log_dir: Annotated[
        Path, typer.Argument(metavar="LOG_DIR", help="Log folder (roboloc log format).")
    ],
    out: Annotated[
        Path, typer.Option("--out", metavar="EST_DIR", help="Estimate folder to write.")
    ],
    filter: Annotated[
        str | None,
        typer.Option(
            "--filter",
            show_default="ekf, or the config file's",
            help="The technique: " + ", ".join(FILTER_CHOICES) + ".",
        ),
    ] = None,
    sensors: Annotated[
        str | None,
        typer.Option(
            "--sensors",
            show_default="every table in the log",
            help="Comma-separated tables, from: " + ", ".join(SENSOR_CHOICES) + ".",
        ),
    ] = None,
    noise: Annotated[
        Path | None,
        typer.Option(
            "--noise",
            show_default="built-in defaults + online bias states",
            help="Noise-model TOML (from `roboloc calibrate`).",
        ),
    ] = None,
    config: Annotated[
        Path | None,
        typer.Option(
            "--config", show_default="none", help="Run config TOML (`roboloc docs show run`)."
        ),
    ] = None,
    seed: Annotated[
        int | None, typer.Option("--seed", show_default="0", help="Random seed (pf).")
    ] = None,
    backend: Annotated[
        str | None,
        typer.Option(
            "--backend",
            show_default="auto",
            help="auto: compiled where supported; reference: the Python loop.",
        ),
    ] = None,
    dims: Annotated[
        int | None,
        typer.Option(
            "--dims",
            show_default="the log's meta.toml",
            help="Position dimension, 2 or 3.",
        ),
    ] = None,
    gate: Annotated[
        float | None,
        typer.Option(
            "--gate",
            show_default="0.999",
            help="Chi-square gate probability for every measurement kind (1 = no gate).",
        ),
    ] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing folder.")] = False,
) -> None:
    """Run a filter over LOG_DIR and write the estimate folder EST_DIR (`roboloc docs show run`).

    Ends with a summary: epochs, backend, accepted and gated measurements per sensor, and
    warnings (divergence, a gated-out anchor).

    Example: roboloc run lab --out est --filter ekf
    """
    import os

    # pyarrow's C++ pool (mimalloc) keeps the pages of reading the log for the whole run
    # (~40 MB on a 10^6-range log); it reads this variable once, when pyarrow loads
    os.environ.setdefault("ARROW_DEFAULT_MEMORY_POOL", "system")
    from roboloc.cli._common import emit, progress
    from roboloc.cli._summary import print_run_summary, read_run_summary
    from roboloc.pipeline import run_from_cli

    _check_choice(filter, FILTER_CHOICES, "--filter")
    _check_choice(backend, BACKEND_CHOICES, "--backend")
    _check_choice(dims, (2, 3), "--dims")
    sensor_list = None
    if sensors is not None:
        sensor_list = [x.strip() for x in sensors.split(",") if x.strip()]
        bad = [x for x in sensor_list if x not in SENSOR_CHOICES]
        if bad or not sensor_list:
            raise typer.BadParameter(
                f"unknown sensor {', '.join(map(repr, bad)) or '(none given)'}; "
                f"valid: {', '.join(SENSOR_CHOICES)}",
                param_hint="'--sensors'",
            )
    with progress("filtering") as on_progress:
        path = run_from_cli(
            log_dir,
            filter,
            sensor_list,
            noise,
            config,
            out,
            seed,
            overwrite,
            backend=backend,
            dims=dims,
            gate=gate,
            on_progress=on_progress,
        )
    summary = read_run_summary(path)
    emit(summary, lambda: print_run_summary(summary))


@app.command()
def calibrate(
    kind: Annotated[
        str,
        typer.Argument(
            metavar="KIND",
            help="process, imu or uwb (paper Section V).",
        ),
    ],
    input: Annotated[
        Path,
        typer.Argument(
            metavar="INPUT", help="Campaign folder (simulate-campaign) or calibration CSV."
        ),
    ],
    out: Annotated[Path, typer.Option("--out", help="noise.toml to write.")] = Path("noise.toml"),
    figures: Annotated[
        Path | None,
        typer.Option("--figures", show_default="none", help="Folder for figures (created)."),
    ] = None,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the bootstrap.")] = 0,
    overwrite: Annotated[
        bool, typer.Option(help="Replace an existing noise file / calibration.json / figures.")
    ] = False,
) -> None:
    """Calibrate model parameters: a noise.toml plus calibration.json.

    The protocols and the file format: `roboloc docs show calibration`.

    Example: roboloc simulate-campaign uwb --out camp && roboloc calibrate uwb camp --out noise.toml
    """
    from roboloc.calibrate.cli import calibrate_from_cli
    from roboloc.cli._common import emit
    from roboloc.errors import ConfigError

    _check_choice(kind, CALIBRATION_KINDS, "KIND")
    targets = [out, out.parent / "calibration.json"] + ([figures] if figures else [])
    existing = [str(t) for t in targets if t.exists()]
    if existing and not overwrite:
        raise ConfigError(f"{existing[0]}: already exists; pass --overwrite to replace it")
    if figures is not None and figures.exists() and not figures.is_dir():
        raise ConfigError(f"--figures {figures}: exists and is not a folder")
    path = calibrate_from_cli(kind, input, out, figures, seed)
    emit(
        {"noise": str(path), "calibration": str(path.parent / "calibration.json")},
        f"wrote {path} and {path.parent / 'calibration.json'}",
    )


@app.command("simulate-campaign")
def simulate_campaign(
    kind: Annotated[
        str,
        typer.Argument(metavar="KIND", help="process, imu or uwb."),
    ],
    out: Annotated[
        Path, typer.Option("--out", metavar="CAMPAIGN_DIR", help="Campaign folder to create.")
    ],
    seed: Annotated[int, typer.Option("--seed", help="Random seed.")] = 0,
    overwrite: Annotated[bool, typer.Option(help="Replace an existing folder.")] = False,
    scenario: Annotated[
        Path | None,
        typer.Option(
            "--scenario",
            show_default="the paper's lab",
            help="uwb only: run the grid protocol in this scenario's set-up (anchors, room, "
            "tag height, UWB noise and NLOS), so calibrate -> run uses the same hardware.",
        ),
    ] = None,
) -> None:
    """Simulate a Section V calibration campaign (the paper's protocols) into a folder.

    Example: roboloc simulate-campaign uwb --scenario examples/paper_lab.toml --out camp
    """
    from roboloc.calibrate.cli import simulate_campaign_to_dir
    from roboloc.cli._common import emit

    _check_choice(kind, CALIBRATION_KINDS, "KIND")
    extra = {} if scenario is None else {"scenario": scenario}
    path = simulate_campaign_to_dir(kind, out, seed, overwrite=overwrite, **extra)
    emit({"campaign": str(path)}, f"wrote campaign {path}")


@app.command()
def bench(
    out: Annotated[Path, typer.Option("--out", help="Folder for bench.json.")] = Path("bench-out"),
    smoke: Annotated[bool, typer.Option(help="Tiny sizes (seconds); figures meaningless.")] = False,
    cases: Annotated[
        str | None,
        typer.Option(
            "--cases",
            show_default="all",
            help="Comma-separated cases or groups: product, kernel, product_ekf, kf, ...",
        ),
    ] = None,
) -> None:
    """Benchmark roboloc side by side with FilterPy, pykalman, simdkalman, particles.

    Exits 1 when a benchmark's agreement check (same answer as the peer) fails
    (`roboloc docs show performance`).

    Example: roboloc bench --cases product --out bench-out
    """
    from roboloc.bench import format_table, run_benchmarks
    from roboloc.cli._common import emit

    names = None if cases is None else [c.strip() for c in cases.split(",") if c.strip()]
    report = run_benchmarks(out, smoke=smoke, cases=names)
    emit(report, lambda: typer.echo(format_table(report) + f"\nwrote {out / 'bench.json'}"))
    if not report["agreement_ok"]:
        typer.echo("roboloc: error: a benchmark's agreement check failed (see the table)", err=True)
        raise typer.Exit(1)


_register_command_modules()


def _caused_by_interrupt(exc: BaseException) -> bool:
    """Whether a KeyboardInterrupt is in ``exc``'s cause / context chain: Ctrl-C during a
    command's lazy import can surface as another exception (Python wraps an exception raised
    while a class body's ``__set_name__`` runs, e.g. a dataclass, in a RuntimeError)."""
    seen: set[int] = set()
    cur: BaseException | None = exc
    while cur is not None and id(cur) not in seen:
        if isinstance(cur, KeyboardInterrupt):
            return True
        seen.add(id(cur))
        cur = cur.__cause__ or cur.__context__
    return False


def keep_swallowed_interrupts() -> Callable[[], None]:
    """Re-raise a Ctrl-C that Python swallowed; returns the function that undoes it.

    A KeyboardInterrupt raised while a ``__del__`` or a weakref callback runs is "ignored"
    (printed as "Exception ignored in ...") and the command ran on to its end: one Ctrl-C in
    some hundreds during ``roboloc demo`` was lost that way. ``sys.unraisablehook`` sees it;
    this hook interrupts the main thread again 10 ms later (``_thread.interrupt_main``), out
    of the callback, where the command's handlers take it. Other unraisable exceptions go
    to the previous hook.
    """
    import _thread
    import threading

    prev = sys.unraisablehook
    active = [True]

    def again() -> None:
        if active[0]:
            _thread.interrupt_main()

    def hook(unraisable: Any) -> None:
        if isinstance(unraisable.exc_value, KeyboardInterrupt) and active[0]:
            timer = threading.Timer(0.01, again)
            timer.daemon = True
            timer.start()
            return
        prev(unraisable)

    sys.unraisablehook = hook

    def undo() -> None:
        active[0] = False
        sys.unraisablehook = prev

    return undo


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the process exit code."""
    undo = keep_swallowed_interrupts()
    try:
        return _main(argv)
    except KeyboardInterrupt:  # one re-raised after the command's own handlers had run
        typer.echo("roboloc: interrupted", err=True)
        return 130
    finally:
        undo()


def _main(argv: list[str] | None) -> int:
    from roboloc.cli._common import STATE
    from roboloc.errors import RobolocError

    STATE.reset()
    if "roboloc.core.limits" in sys.modules:  # a previous in-process call may have set it
        sys.modules["roboloc.core.limits"].set_memory_limit(None)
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
        if _caused_by_interrupt(exc):
            typer.echo("roboloc: interrupted", err=True)
            return 130
        raise
    code = rc if isinstance(rc, int) and not isinstance(rc, bool) else 0
    if code == 130:  # typer turns Ctrl-C (KeyboardInterrupt) into exit code 130, silently
        typer.echo("roboloc: interrupted", err=True)
    return code


if __name__ == "__main__":
    sys.exit(main())
