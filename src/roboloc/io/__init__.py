"""Reading and writing roboloc files: the log folder format and a small TOML writer."""

from roboloc.io.log import FORMAT_VERSION, TABLES, Log, TableSpec, read_log, write_log
from roboloc.io.toml_write import dump as toml_dump
from roboloc.io.toml_write import dumps as toml_dumps

__all__ = [
    "FORMAT_VERSION",
    "TABLES",
    "Log",
    "TableSpec",
    "read_log",
    "toml_dump",
    "toml_dumps",
    "write_log",
]
