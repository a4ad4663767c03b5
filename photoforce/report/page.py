"""HTML building blocks of the report: escaping, tables, embedded images, the page.

The page is one self-contained file: CSS inline, every image a base64 ``data:`` URI,
no JavaScript, nothing fetched. Every piece of text that comes from outside the code
(file, frame and flag names, messages, config text) goes through :func:`esc`.
"""

from __future__ import annotations

import base64
import html
import math
import numbers

import numpy as np
import pandas as pd

CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", Helvetica, Arial, sans-serif;
       margin: 1.5em auto; max-width: 1400px; padding: 0 1em; color: #222; line-height: 1.4; }
h1 { font-size: 1.6em; margin-bottom: 0.2em; }
h2 { border-bottom: 2px solid #ccc; padding-bottom: 0.15em; margin-top: 1.8em; }
h3 { margin: 1.2em 0 0.4em; }
table { border-collapse: collapse; margin: 0.5em 0 1em; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.2em 0.55em; text-align: right; }
th { background: #f0f0f0; }
td.text, th.text { text-align: left; }
figure { margin: 0.6em 0 1.2em; display: table; }
.row { display: flex; flex-wrap: wrap; gap: 0 2em; align-items: flex-start; }
.cell { flex: 0 1 auto; min-width: 0; max-width: 100%; }
figure img { max-width: 100%; height: auto; border: 1px solid #ddd; }
figcaption { font-size: 0.88em; color: #444; display: table-caption; caption-side: bottom; }
pre { background: #f6f6f6; border: 1px solid #ddd; padding: 0.6em; overflow-x: auto; }
.notice { background: #fff4e0; border-left: 4px solid #f0a000; padding: 0.5em 0.8em; }
.error { background: #fde8e8; border-left: 4px solid #d33; padding: 0.5em 0.8em; }
.missing { color: #8a5a00; font-style: italic; }
.facts td:first-child { text-align: left; }
nav ul { columns: 3; font-size: 0.9em; }
.meta { color: #555; font-size: 0.9em; }
"""


def esc(value) -> str:
    """``value`` as text safe inside HTML elements and quoted attributes."""
    return html.escape(str(value), quote=True)


def number(value, spec: str = ".3g") -> str:
    """A number formatted with ``spec``; "–" for NaN or None; other values as text."""
    if value is None or (isinstance(value, numbers.Real) and math.isnan(value)):
        return "–"
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Real):
        return str(value)
    return format(value, spec)


def image(png: bytes, alt: str) -> str:
    """An ``<img>`` holding the PNG as a base64 data URI."""
    data = base64.b64encode(png).decode("ascii")
    return f'<img src="data:image/png;base64,{data}" alt="{esc(alt)}">'


def figure(png: bytes | None, caption: str, *, missing: str = "") -> str:
    """A figure with its caption (plain text), or a line saying it was left out and why."""
    if png is None:
        return f'<p class="missing">Figure left out ({esc(missing)}): {esc(caption)}</p>'
    return f"<figure>{image(png, caption)}<figcaption>{esc(caption)}</figcaption></figure>"


def table(df: pd.DataFrame, formats: dict[str, str] | None = None,
          headers: dict[str, str] | None = None) -> str:
    """An HTML table of ``df``: every cell escaped, numbers right-aligned and formatted.

    ``formats``: format spec per column (default ``d`` for integers, ``.3g`` otherwise);
    ``headers``: column titles (plain text) where they differ from the column names.
    """
    formats, headers = formats or {}, headers or {}
    text = [c for c in df.columns if df[c].dtype.kind not in "biuf"]
    head = "".join(f'<th class="{"text" if c in text else "num"}">{esc(headers.get(c, c))}</th>'
                   for c in df.columns)
    body = []
    for row in df.itertuples(index=False):
        cells = []
        for column, value in zip(df.columns, row, strict=True):
            if column in text:
                cells.append(f'<td class="text">{esc(value)}</td>')
            else:
                spec = formats.get(column, "d" if df[column].dtype.kind in "iu" else ".3g")
                cells.append(f"<td>{esc(number(value, spec))}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    return f"<table><tr>{head}</tr>{''.join(body)}</table>"


def facts(items: list[tuple[str, str]]) -> str:
    """A two-column table of (label, value) pairs, both plain text."""
    rows = "".join(f'<tr><td>{esc(k)}</td><td class="text">{esc(v)}</td></tr>' for k, v in items)
    return f'<table class="facts">{rows}</table>'


def row(*cells: str) -> str:
    """HTML pieces side by side, wrapping onto the next line when the page is narrow."""
    return '<div class="row">' + "".join(f'<div class="cell">{c}</div>' for c in cells) + "</div>"


def section(anchor: str, title: str, body: str) -> str:
    """A ``<section>`` with an ``id`` (code-made, not escaped) and an escaped ``<h2>`` title."""
    return f'<section id="{anchor}"><h2>{esc(title)}</h2>{body}</section>'


def document(title: str, body: str) -> str:
    """The whole HTML page: inline CSS, the escaped title, the body (HTML)."""
    return (
        "<!DOCTYPE html>\n"
        '<html lang="en"><head><meta charset="utf-8">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>{esc(title)}</title><style>{CSS}</style></head>\n"
        f"<body>{body}</body></html>\n"
    )
