"""The report as HTML (Jinja2, ``templates/report.html.j2``) printed to PDF by WeasyPrint."""

from __future__ import annotations

import logging
from pathlib import Path

import jinja2
import weasyprint

from .listing import number

TEMPLATES = Path(__file__).resolve().parents[2] / "templates"
TEMPLATE = "report.html.j2"
FIGURES_URL = "figures:"  # the figures' URL in the HTML; WeasyPrint names an image by its URL's MD5


def _scientific(v, digits=3):
    """``v`` in exponent form with ``digits`` decimals, or an en dash when missing."""
    return "–" if v is None else f"{v:.{digits}e}"


def render_html(ctx: dict) -> str:
    """The report's HTML (``StrictUndefined``: a value the template names and ``ctx`` lacks is an error)."""
    env = jinja2.Environment(loader=jinja2.FileSystemLoader(str(TEMPLATES)), autoescape=jinja2.select_autoescape(),
                             undefined=jinja2.StrictUndefined, trim_blocks=True, lstrip_blocks=True)
    env.filters["f"] = number
    env.filters["e"] = _scientific
    return env.get_template(TEMPLATE).render(**ctx)


class _Fetcher(weasyprint.URLFetcher):
    """WeasyPrint's fetcher, with ``figures:/<file>`` read from the figures' folder."""

    def __init__(self, figures_dir: Path | None):
        super().__init__()
        self.figures_dir = figures_dir

    def fetch(self, url, headers=None):
        if url.startswith(FIGURES_URL) and self.figures_dir is not None:
            url = (Path(self.figures_dir) / url[len(FIGURES_URL):].lstrip("/")).resolve().as_uri()
        return super().fetch(url, headers)


def pdf_bytes(html: str, figures_dir: Path | None = None) -> bytes:
    """The HTML printed to PDF (the stylesheet resolved against ``templates/``, ``figures:/<file>`` in
    ``figures_dir``).

    Byte for byte the same for the same HTML and images: the images are named by their URL, which
    names no folder; WeasyPrint writes no creation or modification date unless the HTML's
    ``<meta name="dcterms.created">`` gives one (the template gives none), and no file ID.
    """
    for noisy in ("fontTools", "weasyprint"):  # font subsetting logs every table at INFO
        logging.getLogger(noisy).setLevel(logging.WARNING)
    return weasyprint.HTML(string=html, base_url=str(TEMPLATES), url_fetcher=_Fetcher(figures_dir)).write_pdf()
