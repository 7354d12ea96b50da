"""The fleet dashboard, ``BUILD_ROOT/index.html``: one static page from the index's rows (docs/operations.md).

One row per tower (its surveys grouped by ``[project] name``, the epochs in date order) with its latest epoch,
the latest report's recommendation and level (the report's own words, ``assess/findings.json``), the next survey
due, links to every epoch's report, CSV files and log, and four small trend plots over the epochs (the largest
deviation, the lean, the largest ovalization, the fastest displacement rate), each point with its one-sigma bar.
Below it, every survey as a row of the index.

The page works from the file system and offline: its style and script are in the page, the plots are inline SVG
drawn here, and it fetches nothing.  It is a function of the rows alone (no clock), so that a run that changes
nothing rewrites nothing; what depends on today (a survey overdue) the script marks in the browser.
"""

from __future__ import annotations

import dataclasses
import html
import math
import urllib.parse
from pathlib import Path

import jinja2

TEMPLATES = Path(__file__).resolve().parents[1] / "templates"
LEVELS = ("fe-recheck", "closer-survey", "shorter-interval", "regular")  # most urgent first (assess stage)
PLOT_WIDTH, PLOT_HEIGHT = 200, 84  # px of one trend plot
MARGIN_LEFT, MARGIN_RIGHT, MARGIN_TOP, MARGIN_BOTTOM = 34, 8, 16, 16


@dataclasses.dataclass(frozen=True)
class Trend:
    """One quantity over a tower's epochs: its title, unit, column names in the index and a reference line."""

    key: str
    title: str
    unit: str
    value: str
    sigma: str
    missing: str  # what the plot says where no epoch has the value
    absolute: bool = False  # plot the size (a signed largest deviation may change sign between epochs)
    limit: str = ""  # a column holding a limit to draw (the tolerance)


TRENDS = (
    Trend("deviation", "largest deviation", "mm", "largest_deviation_mm", "largest_deviation_sigma_mm",
          "no deviation in any report", absolute=True, limit="tolerance_mm"),
    Trend("lean", "lean", "mm/m", "lean_mm_per_m", "sigma_lean_mm_per_m",
          "not determinable: no survey in a levelled frame (control points)"),
    Trend("ovalization", "largest ovalization", "mm", "ovalization_mm", "sigma_ovalization_mm",
          "no ring fitted"),
    Trend("rate", "fastest displacement", "mm/yr", "fastest_rate_mm_per_year", "sigma_fastest_rate_mm_per_year",
          "no comparison with a previous epoch yet"),
)


def _float(text: str) -> float | None:
    try:
        value = float(text)
    except (TypeError, ValueError):
        return None
    return value if math.isfinite(value) else None


def _year(epoch: str) -> float | None:
    """An ISO date (or year) as a decimal year, for the plots' abscissa."""
    try:
        parts = [int(p) for p in str(epoch)[:10].split("-")]
    except ValueError:
        return None
    year, month, day = (parts + [1, 1])[:3]
    return year + (month - 1) / 12 + (day - 1) / 365.25


def trend_svg(trend: Trend, epochs: list[dict], years: tuple[float, float] | None = None) -> str:
    """A small SVG plot of ``trend`` over ``epochs`` (index rows, date order): points with one-sigma bars, the
    first and last year and the value range labelled, each point's value in its tooltip; where no epoch has the
    value, a line saying why.  ``years``: the abscissa's range (the tower's epochs: its four plots alike)."""
    points = []
    for row in epochs:
        x, value, sigma = _year(row["epoch"]), _float(row.get(trend.value)), _float(row.get(trend.sigma))
        if x is None or value is None:
            continue
        shown = abs(value) if trend.absolute else value
        points.append((x, shown, sigma or 0.0, row))
    if not points:
        return (f'<div class="trend-missing" data-trend="{trend.key}"><b>{html.escape(trend.title)}</b>: '
                f'{html.escape(trend.missing)}</div>')
    limit = _float(epochs[-1].get(trend.limit)) if trend.limit else None
    low = min(min(v - s for _, v, s, _ in points), 0.0)
    high = max(v + s for _, v, s, _ in points)
    if limit is not None:
        high = max(high, limit)
    if high - low <= 0:
        high = low + 1.0
    x0, x1 = years if years is not None else (points[0][0], points[-1][0])
    span = (x1 - x0) or 1.0
    inner_w = PLOT_WIDTH - MARGIN_LEFT - MARGIN_RIGHT
    inner_h = PLOT_HEIGHT - MARGIN_TOP - MARGIN_BOTTOM

    def px(x):
        return MARGIN_LEFT + (inner_w / 2 if x1 == x0 else (x - x0) / span * inner_w)

    def py(v):
        return MARGIN_TOP + (high - v) / (high - low) * inner_h

    e = html.escape
    parts = [f'<svg class="trend" data-trend="{trend.key}" data-points="{len(points)}" width="{PLOT_WIDTH}" '
             f'height="{PLOT_HEIGHT}" viewBox="0 0 {PLOT_WIDTH} {PLOT_HEIGHT}" role="img" '
             f'aria-label="{e(trend.title)} ({e(trend.unit)}) over the epochs, one sigma bars">',
             f'<text x="2" y="11" class="title">{e(trend.title)} ({e(trend.unit)}), ±1σ</text>',
             f'<line x1="{MARGIN_LEFT}" y1="{MARGIN_TOP}" x2="{MARGIN_LEFT}" y2="{MARGIN_TOP + inner_h}" class="axis"/>',
             f'<line x1="{MARGIN_LEFT}" y1="{MARGIN_TOP + inner_h}" x2="{PLOT_WIDTH - MARGIN_RIGHT}" '
             f'y2="{MARGIN_TOP + inner_h}" class="axis"/>',
             f'<text x="{MARGIN_LEFT - 3}" y="{MARGIN_TOP + 4}" class="tick" text-anchor="end">{high:.3g}</text>',
             f'<text x="{MARGIN_LEFT - 3}" y="{MARGIN_TOP + inner_h}" class="tick" text-anchor="end">{low:.3g}</text>',
             f'<text x="{MARGIN_LEFT}" y="{PLOT_HEIGHT - 3}" class="tick">{int(x0)}</text>']
    if x1 != x0:
        parts.append(f'<text x="{PLOT_WIDTH - MARGIN_RIGHT}" y="{PLOT_HEIGHT - 3}" class="tick" '
                     f'text-anchor="end">{int(x1)}</text>')
    if limit is not None:
        parts.append(f'<line x1="{MARGIN_LEFT}" y1="{py(limit):.1f}" x2="{PLOT_WIDTH - MARGIN_RIGHT}" '
                     f'y2="{py(limit):.1f}" class="limit"><title>tolerance {limit:g} {e(trend.unit)}</title></line>')
    if len(points) > 1:
        path = " ".join(f"{px(x):.1f},{py(v):.1f}" for x, v, _, _ in points)
        parts.append(f'<polyline points="{path}" class="line"/>')
    for x, v, s, row in points:
        raw = row.get(trend.value)
        tip = f"{row['epoch']}: {raw} ± {row.get(trend.sigma) or '?'} {trend.unit}"
        parts.append(f'<g class="point"><title>{e(tip)}</title>'
                     f'<line x1="{px(x):.1f}" y1="{py(v - s):.1f}" x2="{px(x):.1f}" y2="{py(v + s):.1f}" class="bar"/>'
                     f'<circle cx="{px(x):.1f}" cy="{py(v):.1f}" r="2.5"/></g>')
    parts.append("</svg>")
    return "".join(parts)


def _years(epochs: list[dict]) -> tuple[float, float] | None:
    years = [y for y in (_year(r["epoch"]) for r in epochs) if y is not None]
    return (min(years), max(years)) if years else None


def href(path: str) -> str:
    """A link relative to the page (BUILD_ROOT), its characters quoted."""
    return urllib.parse.quote(path)


def towers(rows: list[dict]) -> list[dict]:
    """The rows grouped by tower (``tower``, else the project for a survey whose name cannot be read), each with
    its epochs in date order, its latest epoch, its latest ok epoch and its trend plots; sorted by tower."""
    groups: dict[str, list[dict]] = {}
    for row in rows:
        groups.setdefault(row["tower"] or row["project"], []).append(row)
    out = []
    for name, epochs in sorted(groups.items()):
        epochs = sorted(epochs, key=lambda r: (r["epoch"], r["project"]))
        ok = [r for r in epochs if r["status"] == "ok"]
        latest, shown = epochs[-1], (ok[-1] if ok else None)
        level = shown["level"] if shown else ""
        years = _years(ok)  # one abscissa for the tower's four plots
        out.append({
            "name": name, "site": next((r["site"] for r in reversed(epochs) if r["site"]), ""),
            "epochs": epochs, "latest": latest, "shown": shown, "level": level,
            "level_rank": LEVELS.index(level) if level in LEVELS else len(LEVELS),
            "status": latest["status"], "due": shown["next_survey"] if shown else "",
            "deviation": abs(_float(shown["largest_deviation_mm"]) or 0.0) if shown else 0.0,
            "plots": [trend_svg(t, ok, years) for t in TRENDS] if ok else []})
    return out


def page_html(rows: list[dict], surveys_root: str) -> str:
    """index.html: the towers (sortable, filterable by level and due date) and every survey."""
    env = jinja2.Environment(loader=jinja2.FileSystemLoader(str(TEMPLATES)), autoescape=True,
                             undefined=jinja2.StrictUndefined, keep_trailing_newline=True)
    env.filters["href"] = href
    grouped = towers(rows)
    return env.get_template("dashboard.html.j2").render(
        towers=grouped, rows=rows, surveys_root=surveys_root, levels=LEVELS,
        failed=sum(r["status"] != "ok" for r in rows), trends=TRENDS)
