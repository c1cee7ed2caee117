"""The HTML pieces every page of the package shares: one style sheet, one document frame, one
table and one number format (the accuracy report and the batch summary are built from them)."""

from __future__ import annotations

import html
from typing import Sequence

import numpy as np

_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,Helvetica,Arial,sans-serif;margin:0;color:#222;background:#fafafa}
main{max-width:1100px;margin:0 auto;padding:24px 28px 60px;background:#fff}
h1{font-size:1.7em;margin:0.2em 0}h2{font-size:1.25em;margin-top:1.8em;border-bottom:1px solid #ddd;padding-bottom:4px}
p.lead{font-size:1.08em;line-height:1.5}.muted{color:#666;font-size:0.9em}
table{border-collapse:collapse;margin:8px 0;font-size:0.9em}th,td{padding:4px 10px;border-bottom:1px solid #eee;text-align:right}
th:first-child,td:first-child{text-align:left}th{background:#f3f3f3}
figure{margin:18px 0}figure img{max-width:100%;height:auto;border:1px solid #eee}
figcaption{font-size:0.9em;color:#444;max-width:900px;line-height:1.4}
.bad{color:#b00020}.ok{color:#1b7f3b}code{background:#f3f3f3;padding:1px 4px;border-radius:3px}
tr.failed td{background:#fdecee}
"""


def _fmt(v, nd: int = 3) -> str:
    if v is None:
        return "-"
    if isinstance(v, (bool, np.bool_)):
        return "yes" if v else "no"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    try:
        f = float(v)
    except (TypeError, ValueError):
        return html.escape(str(v))
    if not np.isfinite(f):
        return "-"
    return f"{f:.{nd}f}"


def _table(header: Sequence[str], rows: Sequence[Sequence], row_classes: Sequence[str] | None = None) -> str:
    """A table of already-escaped cell strings; ``row_classes`` gives each row a CSS class ("" for none)."""
    cls = list(row_classes) if row_classes is not None else [""] * len(rows)
    start, end = _table_ends(header)
    return start + "".join(_table_row(r, c) for r, c in zip(rows, cls)) + end


def _table_ends(header: Sequence[str]) -> tuple[str, str]:
    """The HTML before and after a table's rows (to write the rows one at a time)."""
    h = "".join(f"<th>{html.escape(str(c))}</th>" for c in header)
    return f"<table><thead><tr>{h}</tr></thead><tbody>", "</tbody></table>"


def _table_row(cells: Sequence, cls: str = "") -> str:
    return (f"<tr class='{cls}'>" if cls else "<tr>") + "".join(f"<td>{x}</td>" for x in cells) + "</tr>"


def page(title: str, parts: Sequence[str]) -> str:
    """A self-contained HTML document: the shared style, ``title`` and the body ``parts`` (HTML)."""
    head = (f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            f"<meta name='viewport' content='width=device-width, initial-scale=1'><style>{_CSS}</style></head>"
            "<body><main>")
    return "\n".join([head, *parts, "</main></body></html>"]) + "\n"
