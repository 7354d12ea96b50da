"""Every figure of the report, in the order the report shows them, with its title and caption.

:func:`render_figures` draws them into a folder and returns the records of ``render/figures.json``
(number, file, title, caption, the data range each shows, pixels, share of drawn pixels) and the gridded
field of ``render/deviation_grid.csv``.

The deviation maps are *unrolled* (cylindrical development: azimuth against height); the field
between targets is :func:`pipeline.render.grid.deviation_grid`.  Above
:data:`pipeline.render.large.LARGE_SURVEY_TARGETS` targets no figure draws one mark per target: the maps
show the field greyed across gaps, the network plan a gridded mean of rays, the residuals a mean vector per
plate cell, the sections binned medians; the targets that matter stay marked one by one.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pandas as pd

from ..io.results import Results
from . import changes, histograms, large, local, maps, network, sections
from .frame import base_offset
from .grid import SMOOTH_M, coverage, grid_table, smoothed, used_grid
from .photograph import detections_thumbnail
from .plotting import tolerance_scale


class FigureList:
    """The figures drawn so far, numbered in the order they are added."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self.records: list[dict] = []

    def add(self, name: str, title: str, caption: str, draw, *args):
        """Draw ``draw(folder / name, *args) -> (img, range)`` and record it as the next figure."""
        img, rng = draw(self.folder / name, *args)
        self.records.append({"number": len(self.records) + 1, "file": name, "title": title, "caption": caption,
                             "range": rng, "pixels": [int(img.shape[1]), int(img.shape[0])],
                             "ink_share": float(np.mean(np.any(img < 245, axis=2)))})


def render_figures(results: Results, observations: pd.DataFrame, design, design_table: pd.DataFrame | None,
                   folder: Path, local_table: pd.DataFrame | None = None, photograph: tuple | None = None) -> dict:
    """Draw every figure into ``folder``.

    Parameters
    ----------
    results : the fit, calibrate and import outputs (:func:`pipeline.io.results.read_results`)
    observations : DataFrame, the imported image measurements (``station``, ``point``, ``x``, ``y``)
    design : :class:`pipeline.io.settings.Design`, the design shape (``shape`` None: no design)
    design_table : DataFrame ``height_m``, ``radius_m`` (shape = "meridian-table"), else None
    folder : where the PNG files go
    local_table : DataFrame, ``fit/local.parquet`` (the local imperfections' maps), or None
    photograph : (station, grey values, its detections) of a survey measured from its photographs, or None

    Returns
    -------
    dict with ``figures`` (list of figure records), ``large_survey`` (whether the figures draw fields instead of
    marks, and the threshold), ``time_s``, ``grid`` (DataFrame, deviation mm by height_m x azimuth) and
    ``sections`` (the sections' data, true scale, for the DXF)
    """
    start = time.perf_counter()
    dev = results.deviations
    dense = large.is_large(len(dev))
    figs = FigureList(folder)
    grid = used_grid(dev, "deviation_mm")
    cover = coverage(dev, grid, results.shape) if dense else None
    drawn = grid if not dense else smoothed(grid, results.shape)  # the field the maps show
    # numbered in the order the report shows them: the shell's first, the survey's (its appendices) last
    _best_fit_map(figs, dev, results.shape, drawn, cover)
    if dev["design_deviation_mm"].astype(float).notna().any():
        _design_map(figs, dev, results.shape, design, dense)
    figs.add("shell_views.png", "The shell coloured by its deviation",
             "The fitted surface coloured by the interpolated deviation from the best fit (the field of Figure 1), "
             f"seen horizontally from four azimuths; grey where no targets are; "
             f"{_scale_text(results.shape, contours=False)}.",
             maps.shell_views, dev["deviation_mm"].to_numpy(), results.shape, drawn)
    section_data = _sections(figs, dev, results.shape, sections.design_radius_of(design, design_table), dense,
                             results.comparison)
    if local_table is not None:
        local.add_figures(figs, local_table, results.shape, dense, base_offset(dev))
    if results.comparison is not None:
        _changes(figs, results.comparison, results.shape, dense)
    if photograph is not None:
        station, gray, detections = photograph
        figs.add("measurement.png", f"Photograph {station} as measured",
                 f"Photograph {station} ({gray.shape[1]} x {gray.shape[0]} px, reduced), the one with the most "
                 "targets: green circles, the targets found and identified; red crosses, blobs of a target's size "
                 "that are not targets (not where a target projects, ambiguous, off the photograph's resection, or "
                 "with no elliptical edge).", detections_thumbnail, gray, detections)
    _network_and_residuals(figs, results, observations, dense)
    figs.add("histograms.png", "Distributions",
             "Left: normalised residuals of the accepted image points (sqrt of the test statistic over sigma0) with "
             "the expected chi distribution with 2 degrees of freedom (red). Right: deviations from the best fit with "
             "the normal curve of their RMS sigma (black): wider means real deformation beyond the noise.",
             histograms.histograms, results.residuals, dev)
    return {"figures": figs.records, "large_survey": {"large": dense, "threshold": large.LARGE_SURVEY_TARGETS},
            "time_s": time.perf_counter() - start, "grid": grid_table(grid), "sections": section_data}


def _best_fit_map(figs: FigureList, dev: pd.DataFrame, shape: dict, grid, cover: dict | None):
    reference, sense = shape["azimuth_reference"], shape["azimuth_sense"]
    targets = "black dots: targets" if cover is None else _dense_targets(len(dev), cover)
    excluded = "" if cover is None else "; black: excluded from the fit"
    smooth = "" if cover is None else f", smoothed by a Gaussian of sigma {SMOOTH_M:g} m on the shell"
    judged_here = not dev["design_deviation_mm"].astype(float).notna().any()  # no design: the tolerance's map
    figs.add("map_best_fit.png", "Unrolled deviation map, best-fit hyperboloid",
             f"Signed normal deviation from the best-fitting hyperboloid (outward positive), developed "
             f"cylindrically: azimuth against height along the axis (above the base where the design gives the throat's height, else from the throat). Linear interpolation on the "
             f"Delaunay triangulation of the targets (periodic in azimuth){smooth}, nothing painted beyond the "
             f"targets; {_scale_text(shape, judged_here, possibly=judged_here and cover is None)}; {targets}; "
             f"yellow: beyond the "
             f"{float(shape['tolerance_mm']):.0f} mm tolerance at {100 * shape.get('tolerance_confidence', 0.95):.0f} % "
             f"confidence, orange: possibly beyond (the tolerance within the deviation's uncertainty){excluded}"
             f"{'; Z1, ...: the zones of deformation (the features of the summary), beside their peak' if shape.get('deformation_zones') else ''}. "
             f"Azimuth 0 = {reference}, increasing {sense}.",
             maps.unrolled_map, dev, "deviation_mm", reference, sense, grid, float(shape["tolerance_mm"]),
             None if cover is None else cover["gaps"], judged_here, shape.get("deformation_zones", []),
             _possibly(dev, shape, "sigma_deviation_mm") if judged_here and cover is None else None)


def _possibly(dev: pd.DataFrame, shape: dict, sigma_column: str):
    """(k, the gridded sigma) for the outline of the areas possibly beyond the tolerance
    (:func:`pipeline.render.maps.unrolled_map`), on the grid of the deviations (the same targets)."""
    return float(shape.get("tolerance_k") or 1.645), used_grid(dev, sigma_column)[2]


def _scale_text(shape: dict, outlined: bool = False, contours: bool = True, possibly: bool = False) -> str:
    """The colour scale (and contours) of a deviation or change map, as its caption says them; ``possibly``: the
    edge of the areas possibly beyond the tolerance is drawn."""
    limit, step = tolerance_scale(shape["tolerance_mm"])
    k = float(shape.get("tolerance_k") or 1.645)
    bold = (f", thick at -/+ the {float(shape['tolerance_mm']):.0f} mm tolerance (the outline of the areas beyond "
            "it)" + (f"; orange line: the edge of the areas possibly beyond it (where |deviation| + {k:.3f} sigma "
                     "reaches the tolerance, the field and its sigma interpolated between the targets)"
                     if possibly else ""))
    scale = (f"colours to -/+ {limit:.0f} mm, twice the tolerance, on every map of this tower at every epoch "
             "(beyond it the end colour)")
    return scale + (f"; contours every {step:g} mm{bold if outlined else ''}" if contours else "")


def _north_text(shape: dict) -> str:
    """Where north is on the plan, or that the project does not say (``[fit] north_azimuth_deg``)."""
    north = shape.get("north_azimuth_deg")
    return ("; north is not given ([fit] north_azimuth_deg)" if north is None else
            f"; N: north, at azimuth {float(north):.0f} deg")


def _dense_targets(n: int, cover: dict) -> str:
    """How a large survey's map shows its targets (for the caption)."""
    return (f"the {_count(n)} targets are not drawn one by one (one per {cover['area_per_target_m2']:.2g} m² of "
            f"shell, {cover['spacing_m']:.2g} m apart); grey: more than {cover['gap_m']:.2g} m from the nearest "
            f"target, the field interpolated across a gap")


def _count(n: int) -> str:
    """A count with its thousands apart: 98 035."""
    return f"{int(n):,}".replace(",", " ")


def _network_and_residuals(figs: FigureList, results: Results, observations: pd.DataFrame, dense: bool):
    targets = ("targets" if not dense else
               f"the {_count(len(results.deviations))} targets in cells of the plan ({network.PLAN_CELLS} across), "
               f"each cell")
    mean = "" if not dense else " (the mean over the cell's targets)"
    figs.add("network.png", "The photogrammetric network",
             f"Plan view in the tower frame, seen from above with azimuth 0 up (as the ring sections): camera sites "
             f"(red) with the viewing direction of every plate, {targets} coloured by the number of photographs that "
             f"measure them{mean}{_north_text(results.shape)}.",
             network.network_plan, results.stations, results.points, results.deviations, results.shape, dense)
    on_plates = network.residuals_on_plates(results.residuals, observations)
    busiest = int(on_plates[~on_plates["outlier"]].groupby("station").size().max())
    if not dense or busiest < network.RESIDUAL_CELL_OBS:
        factor = network.residual_magnification(observations, results.residuals)
        figs.add("residuals.png", "Image residuals",
                 f"Residual vectors on the plates of the 12 stations with the most points, magnified {factor:g} "
                 f"times; red: observations rejected by the blunder test.",
                 network.residual_vectors, on_plates, factor)
        return
    cells = network.residual_cells(on_plates)
    factor = network.cell_magnification(cells)
    nx, ny = network.RESIDUAL_CELLS
    figs.add("residuals.png", "Image residuals",
             f"Mean residual vector of the accepted observations in each of {nx} x {ny} cells of the plates of the "
             f"12 stations with the most points (grey dots: the centres of the cells with {network.RESIDUAL_CELL_MIN} "
             f"observations or more), magnified {factor:g} times: a "
             f"pattern is a systematic error the model leaves; red: observations rejected by the blunder test.",
             network.residual_vectors, on_plates, factor, cells)


def _design_map(figs: FigureList, dev: pd.DataFrame, shape: dict, design, dense: bool):
    grid = used_grid(dev, "design_deviation_mm")
    figs.add("map_design.png", "Unrolled deviation map, design shape",
             f"Deviation from the design shape ({design.shape}, throat on the fitted throat centre, axis "
             f"on the fitted axis), along the design normal, outward positive: the deviation the tolerance applies "
             f"to; {_scale_text(shape, True, possibly=not dense)}; otherwise as Figure 1.",
             maps.unrolled_map, dev, "design_deviation_mm", shape["azimuth_reference"], shape["azimuth_sense"],
             smoothed(grid, shape) if dense else grid, float(shape["tolerance_mm"]),
             coverage(dev, grid, shape)["gaps"] if dense else None, True, shape.get("deformation_zones", []),
             None if dense else _possibly(dev, shape, "sigma_design_deviation_mm"))


def with_previous(dev: pd.DataFrame, comparison) -> pd.DataFrame:
    """``dev`` with ``previous_radial_shift_mm`` (the radial displacement since the previous epoch, NaN where not
    compared) when there is a comparison, for the sections' overlay of the previous epoch."""
    if comparison is None:
        return dev
    shift = comparison.displacements.set_index(comparison.displacements["point"].astype(str))["displacement_radial_mm"]
    return dev.assign(previous_radial_shift_mm=shift.reindex(dev["point"].astype(str)).to_numpy(float))


def _sections(figs: FigureList, dev: pd.DataFrame, shape: dict, radius_of, dense: bool, comparison=None) -> dict:
    """The meridian profiles and ring sections (:mod:`pipeline.render.sections`), with the previous epoch after a
    ``comparison``; returns their data (true scale, :func:`pipeline.render.sections.section_data`), which the DXF
    draws too."""
    data = sections.section_data(with_previous(dev, comparison), shape, radius_of, dense)
    k_meridian = sections.meridian_factor(data["meridians"], float(shape["tolerance_mm"]))
    k_ring, _ = sections.ring_factor(data["rings"], float(shape["tolerance_mm"]))
    offset = base_offset(dev)  # heights labelled above the base where the design gives the throat's height
    previous = None if comparison is None else comparison.summary.get("previous_epoch")
    meridian, ring = sections.captions(data["meridians"], data["rings"], k_meridian, k_ring, shape, dense, offset,
                                       previous)
    marked = dev if dense else None
    figs.add("meridians.png", "Meridian profiles", meridian, sections.meridian_figure, data["meridians"], k_meridian,
             marked, offset)
    figs.add("rings.png", "Ring sections", ring, sections.ring_figure, data["rings"], shape, marked, offset)
    return data


def _changes(figs: FigureList, comparison, shape: dict, dense: bool):
    disp, summary = comparison.displacements, comparison.summary
    level = changes.significance_level(summary)
    figs.add("map_changes.png", f"Displacements since {summary['previous_epoch']}",
             f"Displacement along the outward normal of the {summary['previous_epoch']} shell (later minus earlier, "
             f"outward positive) after the datum of the {summary['datum_points']} targets the comparison found "
             f"stable, developed as Figure 1; coloured where it exceeds {level:.2f} times its sigma (the normal "
             f"component's share of the per-target test at alpha0 = {summary['alpha0']:g}), grey where it does not; "
             f"{'the targets are not drawn one by one; ' if dense else ''}{_scale_text(shape, False)}; "
             f"magenta: the targets whose movement is significant (3-D test). Azimuth 0 = "
             f"{shape['azimuth_reference']}, increasing {shape['azimuth_sense']}.",
             changes.displacement_map, disp, shape["azimuth_reference"], shape["azimuth_sense"], level,
             float(shape["tolerance_mm"]), dense)
    figs.add("histogram_changes.png", "Displacements over their sigmas",
             "Displacement along the normal divided by its sigma: blue, the targets of the datum (stable by the "
             "test), which should follow the standard normal curve (black) if the sigmas are right; orange, "
             "the targets outside the datum.",
             changes.normalised_histogram, disp)
    history = comparison.history
    if history["epoch"].nunique() >= 3:
        epochs = ", ".join(sorted(history["epoch"].unique()))
        figs.add("history.png", "History of the largest movements",
                 f"Movement along the normal since the first epoch ({epochs}) of the "
                 f"{changes.HISTORY_TARGETS} targets that moved most, with one-sigma bars: each comparison's "
                 "normal displacement added to the last (their variances added).",
                 changes.history_chart, history, changes.largest_movers(history))
