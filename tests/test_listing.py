"""The listing of a long table (pipeline/render/listing.py): columns aligned by padding, missing numbers as a
dash, rules between groups of rows, a font size at which the widest line fits the page."""

from __future__ import annotations

import numpy as np

from pipeline.render import listing
from pipeline.render.listing import Column


def _value(key, fmt):
    return lambda r: listing.number(r[key], fmt)


GROUPS = [[Column("name", "", lambda r: r["name"], left=True)],
          [Column("x", "m", _value("x", "%.3f")), Column("s", "mm", _value("s", "%.1f"))],
          [Column("flags", "", lambda r: r["flags"], left=True)]]
ROWS = [{"name": "A1", "x": -1.5, "s": 12.25, "flags": "x", "group": 0},
        {"name": "B22", "x": 123.4567, "s": float("nan"), "flags": "", "group": 0},
        {"name": "C3", "x": 0.0, "s": 3.0, "flags": "!?", "group": 1}]


def test_columns_are_aligned_and_a_missing_number_is_a_dash():
    out = listing.listing(ROWS, GROUPS)
    lines = [line["text"] for line in out["lines"]]
    assert out["header"] == ["name        x    s  flags", "            m   mm"]
    assert lines == ["A1     -1.500 12.2  x", "B22   123.457    –", "C3      0.000  3.0  !?"]
    # the numbers end in one column (right-aligned), the names and flags start in one (left-aligned)
    assert len({line.index(".") for line in lines[:1] + lines[2:]}) == 1
    assert {line.index(f) for line, f in zip(lines, ("x", "!")) if f in line} == {out["header"][0].index("flags")}


def test_a_rule_where_the_key_changes():
    out = listing.listing(ROWS, GROUPS, rule=lambda r: r["group"])
    assert [line["rule"] for line in out["lines"]] == [False, False, True]
    assert not any(line["rule"] for line in listing.listing(ROWS, GROUPS)["lines"])


def test_the_font_size_fits_the_widest_line():
    narrow = listing.listing(ROWS, GROUPS)
    assert narrow["font_pt"] == listing.LARGEST_PT
    wide = [[Column(f"c{k}", "", lambda r: "1234567.8") for k in range(20)]]
    out = listing.listing(ROWS, wide)
    chars = max(len(line["text"]) for line in out["lines"])
    width_mm = chars * listing.ADVANCE_EM * out["font_pt"] * listing.POINT_MM + listing.PADDING_MM
    assert out["font_pt"] < listing.LARGEST_PT
    assert width_mm <= listing.TEXT_WIDTH_MM < width_mm + chars * listing.ADVANCE_EM * 0.1 * listing.POINT_MM
    assert np.isclose(out["font_pt"] * 10, round(out["font_pt"] * 10))
