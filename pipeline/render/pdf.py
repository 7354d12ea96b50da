"""The report as HTML (Jinja2, ``templates/report.html.j2``) printed to PDF by WeasyPrint."""

from __future__ import annotations

import logging
from pathlib import Path

import jinja2
import numpy as np
import weasyprint

TEMPLATES = Path(__file__).resolve().parents[2] / "templates"
TEMPLATE = "report.html.j2"


def _number(v, fmt="%.1f"):
    """``fmt % v``, or an en dash for a missing or non-finite number."""
    return "–" if v is None or (isinstance(v, float) and not np.isfinite(v)) else fmt % v


def _scientific(v, digits=3):
    """``v`` in exponent form with ``digits`` decimals, or an en dash when missing."""
    return "–" if v is None else f"{v:.{digits}e}"


def render_html(ctx: dict) -> str:
    """The report's HTML (``StrictUndefined``: a value the template names and ``ctx`` lacks is an error)."""
    env = jinja2.Environment(loader=jinja2.FileSystemLoader(str(TEMPLATES)), autoescape=jinja2.select_autoescape(),
                             undefined=jinja2.StrictUndefined, trim_blocks=True, lstrip_blocks=True)
    env.filters["f"] = _number
    env.filters["e"] = _scientific
    return env.get_template(TEMPLATE).render(**ctx)


def pdf_bytes(html: str) -> bytes:
    """The HTML printed to PDF (images and the stylesheet resolved against ``templates/``)."""
    for noisy in ("fontTools", "weasyprint"):  # font subsetting logs every table at INFO
        logging.getLogger(noisy).setLevel(logging.WARNING)
    return weasyprint.HTML(string=html, base_url=str(TEMPLATES)).write_pdf()
