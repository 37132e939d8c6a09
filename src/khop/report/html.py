"""The HTML building blocks of khop's reports: escaping, numbers, verdicts, tables, figures.

Everything here returns HTML text; :mod:`khop.report.run` puts the pieces
together.  Text from the scenario is escaped, and figures are embedded as
``data:`` URIs, so a report references nothing outside itself.
"""

from __future__ import annotations

import base64
import html
from collections.abc import Mapping
from pathlib import Path

from khop import __version__
from khop.plotting import figure_png

__all__ = [
    "CSS",
    "VERDICT_CLASS",
    "escape",
    "figure_section",
    "gain_verdict",
    "html_page",
    "html_table",
    "number",
    "png_bytes",
    "verdict_tag",
]


CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", Roboto, sans-serif;
       margin: 2em auto; max-width: 1200px; padding: 0 1em; color: #222; }
h1 { font-size: 1.5em; margin-bottom: 0.2em; }
h2 { font-size: 1.2em; border-bottom: 1px solid #ccc; padding-bottom: 0.2em; margin-top: 1.6em; }
p.meta { color: #555; margin-top: 0; }
table { border-collapse: collapse; margin: 0.6em 0; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.5em; text-align: right; }
td { white-space: nowrap; }
div.wide { overflow-x: auto; }
th { background: #f0f0f0; }
td.l, th.l { text-align: left; }
.ok { color: #17692a; font-weight: 600; }
.bad { color: #b00020; font-weight: 600; }
.na { color: #888; }
figure { margin: 1em 0; }
figure img { max-width: 100%; height: auto; border: 1px solid #eee; }
figcaption { color: #555; font-size: 0.9em; }
pre { background: #f7f7f7; border: 1px solid #ddd; padding: 0.8em; overflow-x: auto;
      font-size: 0.85em; }
ul.warn li { color: #8a5a00; }
p.warn { background: #fff4e0; border: 1px solid #e0b060; padding: 0.5em 0.8em; }
"""


# ------------------------------------------------------------------ pieces
def escape(value) -> str:
    """Escape text for HTML; ``://`` becomes ``&#58;//`` so no text reads as a live URL."""
    return html.escape(str(value), quote=True).replace("://", "&#58;//")


def number(value, digits: int = 4) -> str:
    if value is None:
        return '<span class="na">&ndash;</span>'
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return escape(f"{value:.{digits}g}")
    return escape(value)


VERDICT_CLASS = {
    "holds": "ok",
    "violated": "bad",
    "open": "na",
    "at": "na",
    "below": "bad",
    "met": "ok",
    "broken": "bad",
    "unknown": "na",
}


def verdict_tag(verdict: str | bool | None, reason: str | None = None) -> str:
    """A verdict word (``holds``, ``violated``, ``open``, ...), with its reason on hover."""
    if isinstance(verdict, bool):
        verdict = "holds" if verdict else "violated"
    if verdict is None:
        return '<span class="na">n/a</span>'
    title = f' title="{escape(reason)}"' if reason else ""
    return f'<span class="{VERDICT_CLASS.get(verdict, "na")}"{title}>{escape(verdict)}</span>'


def gain_verdict(value, bound, *, strict: bool) -> str | None:
    """``holds`` above the bound, ``at`` on a strict bound, ``below`` under it."""
    if value is None or bound is None:
        return None
    if value > bound or (value == bound and not strict):
        return "holds"
    return "at" if value == bound else "below"


def html_table(header: list[str], rows: list[list[str]], left: int = 1) -> str:
    """An HTML table; cells are already HTML, the first ``left`` columns align left."""

    def cls(k: int) -> str:
        return ' class="l"' if k < left else ""

    head = "".join(f"<th{cls(k)}>{h}</th>" for k, h in enumerate(header))
    body = "".join(
        "<tr>" + "".join(f"<td{cls(k)}>{c}</td>" for k, c in enumerate(r)) + "</tr>" for r in rows
    )
    # Wide tables scroll inside their box rather than widening the page.
    table = f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"
    return f'<div class="wide">{table}</div>'


def png_bytes(item) -> bytes:
    if isinstance(item, bytes):
        return item
    if isinstance(item, (str, Path)):
        return Path(item).read_bytes()
    return figure_png(item)


def figure_section(figures: Mapping, captions: Mapping[str, str]) -> str:
    out = []
    for name, item in figures.items():
        data = base64.b64encode(png_bytes(item)).decode("ascii")
        short = str(name).rsplit("/", 1)[-1]
        caption = captions.get(short, short)
        out.append(
            f'<figure><img alt="{escape(short)}" src="data:image/png;base64,{data}">'
            f"<figcaption>{escape(caption)}</figcaption></figure>"
        )
    return "\n".join(out) if out else '<p class="na">No figures (skipped).</p>'


def html_page(title: str, body: str) -> str:
    return (
        "<!DOCTYPE html>\n"
        '<html lang="en"><head><meta charset="utf-8">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>{escape(title)}</title><style>{CSS}</style></head>\n"
        f"<body>\n{body}\n"
        f'<p class="meta">Written by khop {escape(__version__)}. Self-contained: '
        "figures are embedded, nothing is loaded from elsewhere.</p>\n"
        "</body></html>\n"
    )
