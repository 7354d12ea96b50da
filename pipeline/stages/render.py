"""Stage 5, render: the report's figures, off screen (PyVista/VTK through EGL; no X server, no display),
and the files for CAD and ParaView.

Reads the fit, calibrate and import outputs (:mod:`pipeline.io.results`), with ``[monitoring] previous``
the compare stage's, and ``[design]`` and ``[monitoring]`` of ``project.toml``; writes ``<build>/render/``: one PNG per figure,
``figures.json`` (number, file, title, caption, the data range each shows; whether the survey is drawn as a
large one), ``deviation_grid.csv`` (the gridded deviation field) and ``deviation_surface.vtu`` (the triangulated targets with
their deviations, for ParaView: :mod:`pipeline.render.vtu`) and ``profiles.dxf`` (the sections' meridians and rings,
true scale, for CAD: :mod:`pipeline.render.dxf`).  The figures themselves are drawn by
:mod:`pipeline.render.figures`.
"""

from __future__ import annotations

import logging
from pathlib import Path

import pandas as pd

from ..io.csvfiles import read_meridian_table
from ..io.paths import BuildPaths
from ..io.results import Results, read_observations, read_results
from ..io.settings import Settings, load_settings
from ..io.tables import StageOutputs, provenance
from ..render.figures import render_figures
from ..render.dxf import profiles_dxf
from ..render.vtu import write_deviation_surface

log = logging.getLogger("pipeline.render")

STAGE = "render"
SETTINGS = ("design", "monitoring")  # the tables of project.toml this stage reads


def run(results: Results, observations: pd.DataFrame, settings: Settings, design_table: pd.DataFrame | None,
        folder: Path, local_table: pd.DataFrame | None = None) -> dict:
    """Draw every figure into ``folder``; returns the figure records and the gridded field
    (:func:`pipeline.render.figures.render_figures`); ``local_table``: ``fit/local.parquet``, or None."""
    return render_figures(results, observations, settings.design, design_table, folder, local_table)


def main(project_dir: Path, build_dir: Path) -> dict:
    paths = BuildPaths(build_dir)
    settings = load_settings(Path(project_dir) / "project.toml", SETTINGS)
    results = read_results(paths, with_comparison=settings.monitoring.previous is not None)
    observations = read_observations(paths)
    design = settings.design
    table = (read_meridian_table(Path(project_dir) / str(design.meridian_table))
             if design.shape == "meridian-table" else None)
    record = provenance(STAGE, results.inputs)
    out_dir = paths.render
    with StageOutputs(out_dir.folder, record, last=out_dir.figures.name) as files:
        out = run(results, observations, settings, table, files.scratch, results.local)
        for fig in out["figures"]:
            files.adopt(fig["file"])
        out["grid"].to_csv(files.path(out_dir.deviation_grid.name), float_format="%.2f", na_rep="")
        write_deviation_surface(files.path(out_dir.deviation_surface.name), results.deviations, results.shape)
        files.path(out_dir.profiles_dxf.name).write_bytes(profiles_dxf(out["sections"]["meridians"],
                                                                       out["sections"]["rings"],
                                                                       bool(results.shape["azimuth_clockwise"])))
        files.json(out_dir.figures.name, {"figures": out["figures"], "large_survey": out["large_survey"],
                                          "provenance": record})
    log.info("render: %d figures in %.1f s", len(out["figures"]), out["time_s"])
    return out
