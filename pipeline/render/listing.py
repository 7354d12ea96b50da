"""A long table printed as a listing: one line of monospaced text per row, the columns aligned by padding.

WeasyPrint lays out every table cell as a box of its own, about 1 ms each: the sample's table of every target,
932 rows of 16 cells, was 15 of its report's 20 s.  As a listing each row is one box (one table cell holding a
preformatted line, so that the header line still repeats on every page and the rows keep their stripes), the
same table in about 1.4 s, and its numbers aligned on their decimal points by construction.  The report's short
tables stay HTML tables.

The font size is chosen so that the widest line fits the page's text width (:func:`listing`), never above
:data:`LARGEST_PT`: one decision, here, not a guess in the stylesheet.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

TEXT_WIDTH_MM = 210.0 - 2 * 16.0  # A4 portrait less the side margins of templates/report.css (@page margin)
ADVANCE_EM = 1233 / 2048  # the advance width of every glyph of DejaVu Sans Mono, in em
LARGEST_PT = 7.0  # the largest font size of a listing (the report's small tables are 7 pt)
PADDING_MM = 2.0  # the cell's padding left and right together (templates/report.css, table.listing)
POINT_MM = 25.4 / 72.0
WITHIN, BETWEEN = 1, 2  # spaces between two columns of one group, between two groups


def number(value, fmt: str = "%.1f") -> str:
    """``fmt % value``, or an en dash for a missing or non-finite number (the report's one way of printing a
    number: the template's ``f`` filter is this)."""
    return "–" if value is None or (isinstance(value, float) and not np.isfinite(value)) else fmt % value


@dataclass(frozen=True)
class Column:
    """One column of a listing: its name and unit (the two header lines), how a row prints in it, and whether
    it is aligned left (names, flags) or right (numbers)."""

    name: str
    unit: str
    text: Callable[[dict], str]
    left: bool = False


def _pad(text: str, width: int, left: bool) -> str:
    return text.ljust(width) if left else text.rjust(width)


def _line(cells: list[list[str]], widths: list[list[int]], columns: list[list[Column]]) -> str:
    groups = [(" " * WITHIN).join(_pad(c, w, col.left) for c, w, col in zip(cg, wg, colg))
              for cg, wg, colg in zip(cells, widths, columns)]
    return (" " * BETWEEN).join(groups).rstrip()


def listing(rows: list[dict], groups: list[list[Column]], rule: Callable[[dict], object] | None = None) -> dict:
    """The rows as a listing.

    Parameters
    ----------
    rows : the records to print, in order
    groups : the columns, in groups (:data:`WITHIN` spaces between the columns of a group, :data:`BETWEEN`
        between groups)
    rule : a key of a row; a rule is drawn above a row whose key differs from the row's before (the meridians
        of the table of every target), or None

    Returns
    -------
    dict with ``header`` (the names' line and the units' line), ``lines`` (one dict per row: ``text`` and
    ``rule``, bool) and ``font_pt`` (the font size at which the widest line fits :data:`TEXT_WIDTH_MM`)
    """
    cells = [[[col.text(r) for col in group] for group in groups] for r in rows]
    names = [[col.name for col in group] for group in groups]
    units = [[col.unit for col in group] for group in groups]
    widths = [[max(len(names[g][k]), len(units[g][k]), *(len(row[g][k]) for row in cells))
               for k in range(len(group))] for g, group in enumerate(groups)]
    lines = [_line(row, widths, groups) for row in cells]
    header = [_line(names, widths, groups), _line(units, widths, groups)]
    keys = [rule(r) for r in rows] if rule is not None else [None] * len(rows)
    chars = max(len(text) for text in header + lines)
    fits = (TEXT_WIDTH_MM - PADDING_MM) / POINT_MM / (chars * ADVANCE_EM)
    return {"header": header,
            "lines": [{"text": text, "rule": k > 0 and keys[k] != keys[k - 1]} for k, text in enumerate(lines)],
            "font_pt": float(np.floor(min(LARGEST_PT, fits) * 10.0) / 10.0)}
