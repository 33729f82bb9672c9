"""The end-of-command summaries of ``roboloc run``: read from the estimate's run.toml."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

from roboloc.cli._common import warn

__all__ = ["offset_lines", "print_run_summary", "read_run_summary"]

_GATED_WARN = 0.10  # a sensor with more than this fraction gated out is worth a warning


def _hint(sensor: str) -> str:
    if sensor.startswith(("uwb_range", "uwb_tdoa")):
        return "NLOS, or a wrong anchor position?"
    if sensor.split("/", 1)[0] == "qr":
        return "a marker misplaced in the map, or the filter overconfident where it was read?"
    return "outliers, or a noise model tighter than the data?"


def _at(rows: list[list[float]]) -> str:
    """`` at t = 15.21 s (NIS 49.1), ...`` of ``[time, NIS]`` rows (run.toml ``gated_at``)."""
    return " at " + ", ".join(f"t = {t:.2f} s (NIS {nis:.3g})" for t, nis in rows) if rows else ""


def read_run_summary(est_dir: Path) -> dict[str, Any]:
    """The headline facts of a run, from ``EST_DIR/run.toml`` (what ``--json`` prints)."""
    run = tomllib.loads((est_dir / "run.toml").read_text(encoding="utf-8"))
    updates: dict[str, int] = dict(run.get("n_updates", {}))
    gated: dict[str, int] = dict(run.get("n_gated", {}))
    skipped: dict[str, int] = dict(run.get("n_skipped", {}))
    per_sensor = {
        s: {
            "updates": int(n),
            "accepted": int(n) - int(gated.get(s, 0)),
            "gated": int(gated.get(s, 0)),
            "skipped": int(skipped.get(s, 0)),
        }
        for s, n in updates.items()
    }
    resolved = run.get("resolved", {})
    gated_at = {k: list(v) for k, v in dict(run.get("gated_at", {})).items()}
    warnings = [
        f"{s}: {v['gated']} of {v['updates']} measurements gated out{_at(gated_at.get(s, []))} "
        f"({100.0 * v['gated'] / v['updates']:.0f} %; {_hint(s)})"
        for s, v in per_sensor.items()
        if v["updates"] and v["gated"] / v["updates"] > _GATED_WARN
    ]
    events = dict(run.get("events", {}))
    for kind in ("divergence", "weight_collapse", "recovery", "numerical", "covariance_floor"):
        if events.get(kind):
            warnings.append(f"{events[kind]} {kind.replace('_', ' ')} event(s); see run.toml")
    if events.get("inconsistency"):
        warnings.append(
            f"{events['inconsistency']} window(s) where the innovations were too large for the "
            "filter's covariance (overconfident, track not lost); see run.toml"
        )
    if resolved.get("filter") == "pf" and resolved.get("motion") == "inertial3d":
        warnings.append(
            "the particle filter on the 3-D strapdown model is a bootstrap PF over 15 states and "
            "loses the track between sparse fixes (the default campaign: metres to tens of "
            "metres, docs/comparison.md); use --filter ekf for 3-D inertial runs"
        )
    plaus = dict(resolved.get("plausibility", {}))
    for line in plaus.get("warnings", []):
        warnings.append(f"implausible data: {line}")
    return {
        "estimate": str(est_dir),
        "filter": resolved.get("filter", run.get("filter")),
        "dims": resolved.get("dims"),
        "motion": resolved.get("motion"),
        "backend": run.get("backend"),
        "backend_reason": run.get("backend_reason", ""),
        "epochs": int(run.get("n_epochs", 0)),
        "runtime_s": float(run.get("runtime_s", math.nan)),
        "final_position_sd_m": float(run.get("final_position_sd_m", math.nan)),
        "final_offsets": {k: tuple(v) for k, v in dict(run.get("final_offsets", {})).items()},
        "sensors": per_sensor,
        "events": events,
        "implausible_dropped": dict(plaus.get("dropped", {})),
        "warnings": warnings,
    }


def offset_lines(offsets: dict[str, tuple[float, float]]) -> list[str]:
    """What a run learnt of its sensors' offsets, at its end: the barometer's offset, and the
    range / TDOA biases that differ from 0 by more than 2 sd (an anchor or pair in NLOS, or
    one whose position is off), largest first; nothing when there are none."""
    lines = []
    if "baro" in offsets:
        b, sd = offsets["baro"]
        lines.append(f"barometer offset {b:+.3f} +- {sd:.3f} m (learnt, bias.baro)")
    big = sorted(
        ((k, b, sd) for k, (b, sd) in offsets.items() if k != "baro" and abs(b) > 2.0 * sd),
        key=lambda r: -abs(r[1]),
    )
    if big:
        shown = ", ".join(f"{k} {b:+.2f} +- {sd:.2f}" for k, b, sd in big[:6])
        more = f" and {len(big) - 6} more (run.toml)" if len(big) > 6 else ""
        lines.append(f"range / TDOA biases at the end, beyond 2 sd (m): {shown}{more}")
    return lines


def print_run_summary(summary: dict[str, Any]) -> None:
    """A short table on stdout, warnings on stderr."""
    from rich.console import Console
    from rich.table import Table

    console = Console()
    head = (
        f"{summary['filter']} ({summary['dims']}-D, {summary['motion']}) on "
        f"{summary['epochs']} epochs in {summary['runtime_s']:.2f} s, backend "
        f"{summary['backend']}"
    )
    if summary["backend_reason"]:
        head += f" ({summary['backend_reason']})"
    console.print(head)
    table = Table()
    for col in ("sensor", "accepted", "gated", "skipped"):
        table.add_column(col, justify="left" if col == "sensor" else "right")
    for name, v in summary["sensors"].items():
        table.add_row(name, str(v["accepted"]), str(v["gated"]), str(v["skipped"]))
    console.print(table)
    sd = summary["final_position_sd_m"]
    if math.isfinite(sd):
        console.print(f"final position sd {sd:.3f} m")
    for line in offset_lines(summary["final_offsets"]):
        console.print(line)
    n_re = int(summary["events"].get("reacquisition", 0))
    if n_re:
        console.print(
            f"{n_re} bias re-acquisition(s): a bias state re-learnt after "
            "repeated gated measurements (bias.reacquire_after); see run.toml"
        )
    console.print(f"wrote estimate {summary['estimate']}")
    for line in summary["warnings"]:
        warn(line)
