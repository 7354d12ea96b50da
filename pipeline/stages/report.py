"""Stage 6, report: the PDF inspection report (Jinja2 HTML from ``templates/``, printed by WeasyPrint),
and beside it the per-target table and the gridded deviation field as CSV.

Reads the outputs of every earlier stage (:mod:`pipeline.io.results`), the assess stage's findings (every
verdict it prints), the render stage's figures and the settings of ``project.toml`` (printed as read, defaults
filled in); writes
``<build>/targets.csv``, with ``[monitoring] previous`` ``<build>/displacements.csv`` (every compared target's
movement in the tower frame, :func:`pipeline.render.document.displacements_table`), ``<build>/deviation_grid.csv``, ``<build>/deviation_surface.vtu`` and
``<build>/profiles.dxf`` (the render stage's, copied) and, last (the Make target),
``<build>/report.pdf``, all or none through :func:`pipeline.io.files.write_all_atomically`
(the temporaries first, then the renames, the PDF last).  The PDF is reproducible: the figures
are named ``figures:/<file>`` in the HTML (no build path in the PDF), the "Processed" time is
``SOURCE_DATE_EPOCH`` when set (:func:`pipeline.render.document.processed_at`).
What the template prints is :mod:`pipeline.render.document`; the printing is :mod:`pipeline.render.pdf`.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

from ..io.paths import BuildPaths
from ..io.results import Results, read_figures, read_findings, read_results
from ..io.settings import Settings, load_settings
from ..io.files import write_all_atomically
from ..render import document, pdf

log = logging.getLogger("pipeline.report")

STAGE = "report"
# the tables of project.toml this stage reads: every one (the report prints them all)
SETTINGS = ("project", "camera", "stations", "calibration", "adjustment", "design", "tolerance", "fit", "monitoring",
            "conclusions", "measure")


def report_html(results: Results, settings: Settings, figures: list[dict], findings: dict,
                render_dir: Path) -> tuple[str, dict]:
    """The report's HTML, as it is printed to the PDF, and the context the template printed (arguments as
    :func:`run`)."""
    ctx = document.context(results, settings.table_records(), figures, findings, Path(render_dir).resolve())
    ctx["render_dir"] = pdf.FIGURES_URL  # the images by name, not by the build folder's path
    return pdf.render_html(ctx), ctx


def run(results: Results, settings: Settings, figures: list[dict], findings: dict, render_dir: Path) -> dict:
    """The report's files as bytes (``targets.csv``, ``report.pdf``) and the context the template printed.

    Parameters
    ----------
    results : the earlier stages' outputs; settings : the project's settings
    figures : the render stage's ``figures.json`` records; findings : ``assess/findings.json``
    render_dir : the folder of the figures' PNG files
    """
    html, ctx = report_html(results, settings, figures, findings, render_dir)
    targets = document.targets_table(results).to_csv(index=False, float_format="%.4f")
    out = {"targets.csv": targets.encode(), "report.pdf": pdf.pdf_bytes(html, render_dir), "context": ctx}
    if results.comparison is not None:
        out["displacements.csv"] = document.displacements_table(results).to_csv(index=False, float_format="%.4f").encode()
    return out


def read_inputs(project_dir: Path, build_dir: Path) -> tuple:
    """What the report reads, as :func:`run` takes it: results, settings, figures, findings, render folder."""
    paths = BuildPaths(build_dir)
    settings = load_settings(Path(project_dir) / "project.toml", SETTINGS)
    results = read_results(paths, with_comparison=settings.monitoring.previous is not None)
    return results, settings, read_figures(paths), read_findings(paths), paths.render.folder


def main(project_dir: Path, build_dir: Path) -> dict:
    start = time.perf_counter()
    paths = BuildPaths(build_dir)
    results, settings, figures, findings, render_dir = read_inputs(project_dir, build_dir)
    out = run(results, settings, figures, findings, render_dir)
    files = paths.report
    written = {files.targets_csv: out["targets.csv"]}
    if "displacements.csv" in out:
        written[files.displacements_csv] = out["displacements.csv"]
    write_all_atomically(written | {files.deviation_grid_csv: paths.render.deviation_grid.read_bytes(),
                                    files.deviation_surface_vtu: paths.render.deviation_surface.read_bytes(),
                                    files.profiles_dxf: paths.render.profiles_dxf.read_bytes(),
                                    files.pdf: out["report.pdf"]})  # the Make target, last
    if "displacements.csv" not in out:
        files.displacements_csv.unlink(missing_ok=True)  # a comparison no longer asked for ([monitoring] removed)
    listed = out["context"]["listed"]
    log.info("report: %s (%d figures, %d targets, %s) in %.1f s", files.pdf, len(figures), len(results.deviations),
             f"{len(listed['rows'])} that matter listed" if listed["large"] else "all listed",
             time.perf_counter() - start)
    return out
