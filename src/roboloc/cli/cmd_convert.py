"""``roboloc convert bag|csv|dataset|to-bag``: recordings <-> log folders."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

import typer

__all__ = ["register"]

convert_app = typer.Typer(
    name="convert",
    help="Convert a ROS bag, a CSV export or a recorded dataset into a roboloc log folder "
    "(and a log into a ROS bag)."
    "\n\nExample: roboloc convert bag run1.bag --map topics.toml --out run1",
    no_args_is_help=True,
)

FORMAT_CHOICES = ("csv", "parquet")

_Out = Annotated[
    Path, typer.Option("--out", metavar="LOG_DIR", help="Log folder to write (atomic).")
]
_Format = Annotated[
    str,
    typer.Option("--format", metavar="FORMAT", help="Table format: csv or parquet."),
]
_Overwrite = Annotated[
    bool, typer.Option("--overwrite", help="Replace an existing LOG_DIR (default: refuse).")
]


def _check_format(fmt: str) -> None:
    if fmt not in FORMAT_CHOICES:
        raise typer.BadParameter(
            f"{fmt!r} is not one of {', '.join(FORMAT_CHOICES)}", param_hint="'--format'"
        )


def _refuse_existing(out: Path, overwrite: bool) -> None:
    from roboloc.errors import ConfigError

    if out.exists() and not overwrite:
        raise ConfigError(f"{out}: already exists; pass --overwrite to replace it")


def _summary(path: Path) -> dict[str, object]:
    from roboloc.io import read_log

    log = read_log(path)
    tables = {name: len(df) for name, df in log.all_tables().items() if len(df)}
    span = [
        float(df["t"].min()) for n, df in log.all_tables().items() if len(df) and n != "anchors"
    ]
    end = [float(df["t"].max()) for n, df in log.all_tables().items() if len(df) and n != "anchors"]
    return {
        "log": str(path),
        "rows": tables,
        "duration_s": (max(end) - min(span)) if span else 0.0,
        "dropped": log.meta.get("dropped", {}),
    }


def _print_summary(result: dict[str, object]) -> None:
    rows = result["rows"]
    assert isinstance(rows, dict)
    parts = ", ".join(f"{k} {v}" for k, v in rows.items())
    print(f"wrote log {result['log']}: {parts} rows, spanning {result['duration_s']:.1f} s")
    dropped = result.get("dropped")
    if isinstance(dropped, dict):
        for table, counts in dropped.items():
            print(f"  {table}: left out {counts}")


def _print_topics(topics: list[Any], bag: Path) -> None:
    width = max((len(t.topic) for t in topics), default=5)
    wtype = max((len(t.msgtype) for t in topics), default=4)
    print(f"{'topic':<{width}}  {'type':<{wtype}}  messages")
    for t in topics:
        print(f"{t.topic:<{width}}  {t.msgtype:<{wtype}}  {t.count}")
    print(f"next: roboloc convert bag {bag} --init-map topics.toml (a starter map to edit)")


def _fmt(fmt: str) -> Literal["csv", "parquet"]:
    _check_format(fmt)
    return "parquet" if fmt == "parquet" else "csv"


@convert_app.command("bag")
def bag(
    bag_path: Annotated[
        Path,
        typer.Argument(
            metavar="BAG", help="ROS 1 .bag file or ROS 2 bag folder (sqlite3 or mcap)."
        ),
    ],
    mapping: Annotated[
        Path | None,
        typer.Option(
            "--map",
            metavar="TOPICS_TOML",
            show_default="none: list the bag's topics",
            help="Topic map: topic -> table and fields (docs/convert.md).",
        ),
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            metavar="LOG_DIR",
            show_default="required with --map",
            help="Log folder to write (atomic).",
        ),
    ] = None,
    init_map: Annotated[
        Path | None,
        typer.Option(
            "--init-map",
            metavar="TOPICS_TOML",
            show_default="none",
            help="Write a starter topic map for BAG (built-in types mapped, the others listed "
            "with their fields) and stop.",
        ),
    ] = None,
    fmt: _Format = "csv",
    overwrite: _Overwrite = False,
) -> None:
    """Convert the mapped topics of BAG into the log folder LOG_DIR.

    Without --map, list the bag's topics, message types and counts; --init-map FILE writes a
    starter map to edit.

    Example: roboloc convert bag run1.bag --map topics.toml --out run1
    """
    from roboloc.cli._common import emit, progress
    from roboloc.errors import ConfigError
    from roboloc.io.bag import bag_topics, convert_bag, suggest_map

    _check_format(fmt)
    if init_map is not None:
        from roboloc.io.atomic import atomic_write_text

        _refuse_existing(init_map, overwrite)
        atomic_write_text(init_map, suggest_map(bag_path))
        init_map.chmod(0o644)
        emit(
            {"map": str(init_map)},
            f"wrote {init_map}: edit it, then --map {init_map} --out LOG_DIR",
        )
        return
    if mapping is None:
        topics = bag_topics(bag_path)
        emit(
            {"bag": str(bag_path), "topics": [t.__dict__ for t in topics]},
            lambda: _print_topics(topics, bag_path),
        )
        return
    if out is None:
        raise ConfigError("--out: missing; give the log folder to write (--out LOG_DIR)")
    _refuse_existing(out, overwrite)
    with progress(f"converting {bag_path.name}") as on_progress:
        path = convert_bag(
            bag_path, mapping, out, fmt=_fmt(fmt), overwrite=overwrite, on_progress=on_progress
        )
    result = _summary(path)
    emit(result, lambda: _print_summary(result))


@convert_app.command("csv")
def csv(
    file: Annotated[Path, typer.Argument(metavar="FILE", help="CSV export to convert.")],
    mapping: Annotated[
        Path,
        typer.Option(
            "--map", metavar="COLUMNS_TOML", help="Column map: table -> columns (docs/convert.md)."
        ),
    ],
    out: _Out,
    fmt: _Format = "csv",
    overwrite: _Overwrite = False,
) -> None:
    """Convert the CSV export FILE into the log folder LOG_DIR with a column map.

    Example: roboloc convert csv export.csv --map columns.toml --out run1
    """
    from roboloc.cli._common import emit, progress
    from roboloc.io.csvmap import convert_csv

    _check_format(fmt)
    _refuse_existing(out, overwrite)
    with progress(f"converting {file.name}") as on_progress:
        path = convert_csv(
            file, mapping, out, fmt=_fmt(fmt), overwrite=overwrite, on_progress=on_progress
        )
    result = _summary(path)
    emit(result, lambda: _print_summary(result))


@convert_app.command("dataset")
def dataset(
    name: Annotated[
        str,
        typer.Argument(
            metavar="NAME",
            help="Dataset name (roboloc datasets list): tuc_labyrinth, util_flight_const3, "
            "lias_planar.",
        ),
    ],
    out: _Out,
    path: Annotated[
        Path | None,
        typer.Option(
            "--path",
            metavar="DIR",
            show_default="$ROBOLOC_DATASETS, else ../shared/datasets",
            help="Folder holding the dataset folders (or the dataset folder itself).",
        ),
    ] = None,
    option: Annotated[
        list[str] | None,
        typer.Option(
            "--option",
            metavar="KEY=VALUE",
            show_default="the loader's defaults",
            help="Loader option, repeatable: lias_planar session=dynamic_fast|"
            "static_8_14_pos1_deg_0|static_8_14_pos5_deg_0, tag=0|1|2; util_flight_const3 "
            "truth_point=antenna|body.",
        ),
    ] = None,
    fmt: _Format = "csv",
    overwrite: _Overwrite = False,
) -> None:
    """Convert the recorded dataset NAME into the log folder LOG_DIR.

    Example: roboloc convert dataset tuc_labyrinth --out tuc && roboloc run tuc --out est
    """
    from roboloc.cli._common import emit, progress
    from roboloc.errors import ConfigError
    from roboloc.io.datasets.convert import convert_dataset

    _check_format(fmt)
    _refuse_existing(out, overwrite)
    options: dict[str, str] = {}
    for item in option or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--option {item!r}: expected KEY=VALUE")
        options[key.strip()] = value.strip()
    with progress(f"converting {name}", total=2) as on_progress:
        written = convert_dataset(
            name,
            out,
            root=path,
            fmt=_fmt(fmt),
            overwrite=overwrite,
            options=options,
            on_progress=on_progress,
        )
    result = _summary(written)
    emit(result, lambda: _print_summary(result))


STORAGE_CHOICES = ("mcap", "sqlite3", "rosbag1")


@convert_app.command("to-bag")
def to_bag(
    log_dir: Annotated[
        Path, typer.Argument(metavar="LOG_DIR", help="Log folder (roboloc log format).")
    ],
    out: Annotated[
        Path,
        typer.Option(
            "--out",
            metavar="BAG",
            help="Bag to write: a ROS 2 bag folder, or a .bag file with --storage rosbag1.",
        ),
    ],
    storage: Annotated[
        str,
        typer.Option("--storage", metavar="STORAGE", help="mcap, sqlite3 (ROS 2) or rosbag1."),
    ] = "mcap",
    overwrite: _Overwrite = False,
) -> None:
    """Write LOG_DIR as a ROS bag BAG plus BAG.topics.toml, the map that reads it back.

    Standard messages where ROS has one (Imu, Range, PoseStamped, Odometry), else
    roboloc_msgs/msg/* with the definition embedded (docs/convert.md).

    Example: roboloc convert to-bag lab --out lab_bag
    """
    from roboloc.cli._common import emit, progress
    from roboloc.io import read_log
    from roboloc.io.atomic import atomic_write_text
    from roboloc.io.bag_export import export_bag, export_map

    if storage not in STORAGE_CHOICES:
        raise typer.BadParameter(
            f"{storage!r} is not one of {', '.join(STORAGE_CHOICES)}", param_hint="'--storage'"
        )
    map_path = out.with_name(out.name + ".topics.toml")
    for p in (out, map_path):
        _refuse_existing(p, overwrite)
    log = read_log(log_dir)
    with progress(f"writing {out.name}") as on_progress:
        bag = export_bag(
            log,
            out,
            storage=storage,  # type: ignore[arg-type]
            overwrite=overwrite,
            on_progress=on_progress,
        )
    atomic_write_text(map_path, export_map(log))
    map_path.chmod(0o644)
    emit(
        {"bag": str(bag), "map": str(map_path), "storage": storage},
        f"wrote bag {bag} ({storage}) and its topic map {map_path}",
    )


def register(app: typer.Typer) -> None:
    """Add ``convert bag|csv|dataset|to-bag`` to ``app``."""
    app.add_typer(convert_app, name="convert")
