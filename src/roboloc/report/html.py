"""A self-contained HTML page from numbers and figures (no network, no external JS / CSS).

Every number a page shows is looked up by its key in one nested summary mapping (the
``summary.json`` written next to the page): :meth:`Page.num` renders ``<span data-key="a.b.0">``
and :meth:`Page.table` renders ``<td data-key=...>`` cells, so a reader (and a test) can trace
each figure on the page back to the file. Figures are embedded as base64 PNG ``<img>`` data
URIs. Label cells (names, not numbers) carry ``class="label"``.
"""

from __future__ import annotations

import base64
import html
import io
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from roboloc.errors import ConfigError

__all__ = ["Cell", "Page", "fmt_number", "lookup", "png_bytes"]

_CSS = """
body{font-family:system-ui,-apple-system,'Segoe UI',sans-serif;max-width:1100px;margin:2em auto;
padding:0 1em;color:#222;line-height:1.45}
h1{font-size:1.6em;border-bottom:2px solid #446;padding-bottom:.2em}
h2{font-size:1.25em;margin-top:2em;border-bottom:1px solid #ccd}
h3{font-size:1.05em}
table{border-collapse:collapse;margin:.6em 0;font-size:.9em}
th,td{border:1px solid #ccd;padding:.25em .55em;text-align:right}
th{background:#eef}
td.label,th.label{text-align:left}
figure{margin:1em 0}
figure img{max-width:100%;height:auto;border:1px solid #ddd}
figcaption{font-size:.9em;color:#444}
p.finding{background:#f6f7fb;border-left:4px solid #669;padding:.4em .8em}
p.notrun{background:#fff4e5;border-left:4px solid #c80;padding:.4em .8em}
nav ul{columns:2}
code{background:#f2f2f2;padding:0 .2em}
"""


def lookup(summary: Mapping[str, Any], key: str) -> Any:
    """The value at dotted ``key`` (list items by index: ``"rows.3.rmse"``).

    Raises
    ------
    ConfigError
        A part of ``key`` is missing.
    """
    cur: Any = summary
    for part in key.split("."):
        if isinstance(cur, Mapping) and part in cur:
            cur = cur[part]
        elif isinstance(cur, Sequence) and not isinstance(cur, str) and part.isdigit():
            i = int(part)
            if i >= len(cur):
                raise ConfigError(f"summary key {key!r}: index {i} out of range ({len(cur)})")
            cur = cur[i]
        else:
            raise ConfigError(f"summary key {key!r}: no {part!r}")
    return cur


def fmt_number(value: Any, digits: int = 4) -> str:
    """A number as shown on the page: ``digits`` significant digits; None / NaN as ``n/a``;
    bools as yes / no; lists as ``[a, b]``."""
    if value is None:
        return "n/a"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            return "n/a"
        return f"{value:.{digits}g}"
    if isinstance(value, list | tuple):
        return "[" + ", ".join(fmt_number(v, digits) for v in value) + "]"
    return html.escape(str(value))


def png_bytes(fig: Any, dpi: int = 100) -> bytes:
    """A matplotlib Figure as PNG bytes (the figure is closed if pyplot made it)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    try:
        import matplotlib.pyplot as plt

        plt.close(fig)
    except Exception:  # a Figure not managed by pyplot: nothing to close
        pass
    return buf.getvalue()


@dataclass(frozen=True)
class Cell:
    """A table cell: a summary key (a number) or a label (text)."""

    key: str | None = None
    digits: int = 4
    label: str | None = None


@dataclass
class Page:
    """An HTML page under construction; numbers come from ``summary`` by key."""

    title: str
    summary: Mapping[str, Any]
    parts: list[str] = field(default_factory=list)
    toc: list[tuple[str, str]] = field(default_factory=list)
    n_figures: int = 0

    def num(self, key: str, digits: int = 4, unit: str = "") -> str:
        """``<span data-key=key>value</span>`` (HTML) for use inside sentences."""
        v = lookup(self.summary, key)
        u = f"&nbsp;{html.escape(unit)}" if unit else ""
        return f'<span class="num" data-key="{html.escape(key)}">{fmt_number(v, digits)}</span>{u}'

    def section(self, title: str, anchor: str) -> None:
        self.toc.append((anchor, title))
        self.parts.append(f'<h2 id="{html.escape(anchor)}">{html.escape(title)}</h2>')

    def heading(self, title: str) -> None:
        self.parts.append(f"<h3>{html.escape(title)}</h3>")

    def text(self, sentence_html: str, cls: str = "finding") -> None:
        """A paragraph; ``sentence_html`` is trusted HTML built with :meth:`num`."""
        self.parts.append(f'<p class="{cls}">{sentence_html}</p>')

    def plain(self, text: str) -> None:
        self.parts.append(f"<p>{html.escape(text)}</p>")

    def bullets(self, items: Sequence[str]) -> None:
        lis = "".join(f"<li>{html.escape(s)}</li>" for s in items)
        self.parts.append(f"<ul>{lis}</ul>")

    def figure(self, png: bytes, caption: str, name: str) -> None:
        """Embed ``png`` (bytes) as a data URI with a caption (plain text)."""
        b64 = base64.b64encode(png).decode("ascii")
        self.n_figures += 1
        self.parts.append(
            f'<figure id="fig-{html.escape(name)}"><img alt="{html.escape(caption)}" '
            f'data-name="{html.escape(name)}" src="data:image/png;base64,{b64}">'
            f"<figcaption>Figure {self.n_figures}. {html.escape(caption)}</figcaption></figure>"
        )

    def table(self, header: Sequence[str], rows: Sequence[Sequence[Cell]]) -> None:
        """A table; each cell is a :class:`Cell` (a summary key or a label)."""
        th = "".join(
            f'<th class="{"label" if i == 0 else ""}">{html.escape(h)}</th>'
            for i, h in enumerate(header)
        )
        body = []
        for row in rows:
            tds = []
            for c in row:
                if c.key is not None:
                    v = lookup(self.summary, c.key)
                    tds.append(
                        f'<td data-key="{html.escape(c.key)}">{fmt_number(v, c.digits)}</td>'
                    )
                else:
                    tds.append(f'<td class="label">{html.escape(c.label or "")}</td>')
            body.append("<tr>" + "".join(tds) + "</tr>")
        self.parts.append(
            f"<table><thead><tr>{th}</tr></thead><tbody>{''.join(body)}</tbody></table>"
        )

    def render(self, intro_html: str = "") -> str:
        """The whole page as one HTML document (UTF-8, inline CSS, no scripts)."""
        toc = "".join(f'<li><a href="#{a}">{html.escape(t)}</a></li>' for a, t in self.toc)
        return (
            '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            f"<title>{html.escape(self.title)}</title>"
            '<meta name="viewport" content="width=device-width, initial-scale=1">'
            f"<style>{_CSS}</style></head><body>"
            f"<h1>{html.escape(self.title)}</h1>{intro_html}"
            f"<nav><ul>{toc}</ul></nav>" + "\n".join(self.parts) + "</body></html>\n"
        )
