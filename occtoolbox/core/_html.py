"""A small HTML table for the notebook reprs (``_repr_html_``) of the toolbox's objects."""

from __future__ import annotations

import html
from collections.abc import Iterable


def html_table(title: str, rows: Iterable[tuple[str, object]]) -> str:
    """``title`` over a two-column table of ``(name, value)`` rows, every text escaped."""
    body = "".join(f"<tr><th style=\"text-align:left\">{html.escape(str(name))}</th>"
                   f"<td style=\"text-align:left\">{html.escape(str(value))}</td></tr>"
                   for name, value in rows)
    return (f"<table><caption style=\"text-align:left\"><b>{html.escape(title)}</b></caption>"
            f"{body}</table>")
