"""``roboloc stream``: JSON lines of measurements in on stdin, estimates out on stdout."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

__all__ = ["register"]


def stream(
    setup: Annotated[
        Path,
        typer.Option(
            "--setup",
            metavar="LOG_DIR",
            help="Log folder whose meta.toml and anchors.csv describe the set-up.",
        ),
    ],
    config: Annotated[
        Path | None,
        typer.Option("--config", show_default="none", help="Run config TOML (as for run)."),
    ] = None,
    filter: Annotated[
        str | None,
        typer.Option("--filter", show_default="ekf", help="kf, ekf, ukf, grid or pf."),
    ] = None,
    sensors: Annotated[
        str | None,
        typer.Option("--sensors", show_default="every table that arrives", help="Tables to use."),
    ] = None,
    noise: Annotated[
        Path | None, typer.Option("--noise", show_default="built-in", help="Noise-model TOML.")
    ] = None,
    window: Annotated[
        float,
        typer.Option(
            "--window",
            help="Reordering window, s (late rows within it are "
            "applied at their time; older ones dropped).",
        ),
    ] = 0.5,
    warmup: Annotated[
        float, typer.Option("--warmup", help="Seconds of rows buffered to plan the run.")
    ] = 1.0,
    max_gap: Annotated[
        float,
        typer.Option(
            "--max-gap",
            help="Seconds: a row stamped more than this after the newest row is implausible "
            "(a clock jump); > 0.",
        ),
    ] = 3600.0,
    on_implausible: Annotated[
        str | None,
        typer.Option(
            "--on-implausible",
            show_default="the config's, drop",
            help="drop or raise: an implausible row (negative range, range beyond the "
            "anchors' reach, TDOA beyond its baseline, control beyond a physical bound) is "
            "dropped and counted, or reported on stderr like a malformed line.",
        ),
    ] = None,
) -> None:
    """Localize live: one JSON object per line on stdin, one estimate per line on stdout.

    An input line is a row of a log table plus its name, e.g.
    {"table": "uwb_range", "t": 12.3, "anchor_id": "A1", "range_m": 4.21}.
    An output line holds t, position, position_sd, position_cov, sensor, accepted and
    reordered. A malformed line is reported on stderr with its line number and skipped; at
    the end the counts (accepted, reordered, dropped late, malformed, gated, implausible by
    rule, numerical) go to stderr. A KF / EKF / UKF runs one compiled step per measurement.

    Example: roboloc stream --setup lab < rows.jsonl > estimates.jsonl
    """
    import json
    import sys

    from roboloc.errors import ConfigError, DataError, NumericalError
    from roboloc.online import StreamSession
    from roboloc.pipeline import RunConfig

    if on_implausible is not None and on_implausible not in ("drop", "raise"):
        raise ConfigError(
            f"--on-implausible: expected one of ['drop', 'raise'], got {on_implausible!r}"
        )
    overrides = {
        "filter": filter,
        "sensors": None if sensors is None else [s.strip() for s in sensors.split(",")],
        "noise_file": None if noise is None else str(noise),
        "on_implausible": on_implausible,
    }
    session = StreamSession(
        setup,
        RunConfig.load(config, overrides=overrides),
        window_s=window,
        warmup_s=warmup,
        max_gap_s=max_gap,
    )
    out = sys.stdout

    def write(estimates: list) -> None:
        for e in estimates:
            out.write(json.dumps(e.as_dict()) + "\n")
        if estimates:
            out.flush()

    for lineno, line in enumerate(sys.stdin, start=1):
        if not line.strip():
            continue
        try:
            try:
                row = json.loads(line)
            except json.JSONDecodeError as exc:
                session.counts.rows += 1
                session.counts.malformed += 1
                raise DataError(f"not JSON ({exc.msg} at column {exc.colno})") from None
            write(session.feed(row))
        except (DataError, NumericalError) as exc:
            print(f"roboloc: stdin line {lineno}: {exc}; skipped", file=sys.stderr)
    write(session.close())
    counts = session.counts.as_dict()
    parts = []
    for k, v in counts.items():
        text = f"{k.replace('_', ' ')} {v}"
        if k == "implausible" and v:
            by_rule = ", ".join(f"{r} {n}" for r, n in session.implausible.items() if n)
            text += f" ({by_rule})"
        parts.append(text)
    print("roboloc: stream: " + ", ".join(parts), file=sys.stderr)


def register(app: typer.Typer) -> None:
    """Add ``stream`` to ``app``."""
    app.command()(stream)
