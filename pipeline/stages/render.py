"""Stage 5, render: the report's figures, off screen (PyVista/VTK through EGL; no X server, no display),
and the files for CAD and ParaView.

Reads the fit, calibrate and import outputs (:mod:`pipeline.io.results`), with ``[monitoring] previous``
the compare stage's, for a survey measured from its photographs the measure stage's detections and the
photograph with the most targets, and ``[design]`` and ``[monitoring]`` of ``project.toml``; writes
``<build>/render/``: one PNG per figure,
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
from ..io.photographs import IMAGES, find_photographs, read_photograph, uses_photographs
from ..io.results import Results, read_detections, read_observations, read_results
from ..io.settings import Settings, load_settings
from ..io.tables import StageOutputs, provenance
from ..render.figures import render_figures
from ..render.dxf import profiles_dxf
from ..render.vtu import write_deviation_surface

log = logging.getLogger("pipeline.render")

STAGE = "render"
SETTINGS = ("design", "monitoring")  # the tables of project.toml this stage reads


def run(results: Results, observations: pd.DataFrame, settings: Settings, design_table: pd.DataFrame | None,
        folder: Path, local_table: pd.DataFrame | None = None, photograph: tuple | None = None) -> dict:
    """Draw every figure into ``folder``; returns the figure records and the gridded field
    (:func:`pipeline.render.figures.render_figures`); ``local_table``: ``fit/local.parquet``, or None;
    ``photograph``: (station, grey values, detections) of a survey measured from its photographs, or None."""
    return render_figures(results, observations, settings.design, design_table, folder, local_table, photograph)


def most_targets_photograph(project_dir: Path, detections: pd.DataFrame) -> tuple:
    """The photograph with the most identified targets: (station, its grey values (the luma, for the eye),
    its detections)."""
    counts = detections[detections["point"] != ""].groupby("station").size()
    station = str(counts.idxmax()) if len(counts) else str(detections["station"].iat[0])
    path = find_photographs(Path(project_dir) / IMAGES)[station]
    return station, read_photograph(path, "luminance"), detections[detections["station"] == station]


def main(project_dir: Path, build_dir: Path) -> dict:
    paths = BuildPaths(build_dir)
    settings = load_settings(Path(project_dir) / "project.toml", SETTINGS)
    results = read_results(paths, with_comparison=settings.monitoring.previous is not None)
    observations = read_observations(paths)
    photograph = (most_targets_photograph(project_dir, read_detections(paths))
                  if uses_photographs(project_dir) else None)
    design = settings.design
    table = (read_meridian_table(Path(project_dir) / str(design.meridian_table))
             if design.shape == "meridian-table" else None)
    record = provenance(STAGE, results.inputs)
    out_dir = paths.render
    with StageOutputs(out_dir.folder, record, last=out_dir.figures.name) as files:
        out = run(results, observations, settings, table, files.scratch, results.local, photograph)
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
