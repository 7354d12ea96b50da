"""The maps of the local imperfections (``fit/local.parquet``): the deviation from a straight gauge along the
meridian and from a circular template along the ring, unrolled like the deviation maps (:mod:`.maps`).

The same development, colours and contour interval as the deviation maps (azimuth 0-360 across, height from the
throat up; ``RdBu_r`` symmetric about zero, outward red; contours every :data:`.plotting.CONTOUR_MM`, none at
zero, which on a local field only traces the noise), so that a dent is blue on both.  Targets above the local
limit are yellow, possibly above (the limit within the value's uncertainty) orange, as targets beyond and
possibly beyond tolerance on the deviation maps; targets where the value is not determinable are grey.  Above
:data:`.large.LARGE_SURVEY_TARGETS` targets the field is smoothed and greyed across gaps as the deviation maps
are (:func:`.grid.smoothed`, :func:`.grid.coverage`) and only the targets above or possibly above the limit are
marked.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pyvista as pv

from .grid import coverage, deviation_grid, smoothed
from .maps import DENSE_MARKS, contour_lines, gap_cells, unrolled_frame
from .plotting import CONTOUR_MM, plotter, save, symmetric_limit

# narrower than the deviation maps (WIDTH) at the same font sizes: printed 178 mm wide (A4 less the margins),
# the smallest text (the contour labels of maps.contour_lines, 20 px) is 7.4 pt
MAP_PX = 1400
TEXT_PX = 24  # the colour bar's text
QUANTITIES = {"meridian": "deviation from the straight meridian gauge",
              "ring": "deviation from the circular ring template"}


def local_frame(local: pd.DataFrame, name: str) -> pd.DataFrame:
    """The columns the map needs of one quantity (``meridian`` or ``ring``): ``azimuth_deg``, ``height_m``,
    ``value_mm`` and ``excluded`` (not determinable), the flags ``above`` and ``possibly``."""
    value = local[f"{name}_mm"].astype(float).to_numpy()
    return pd.DataFrame({"azimuth_deg": local["azimuth_deg"].to_numpy(float),
                         "height_m": local["height_m"].to_numpy(float), "value_mm": value,
                         "excluded": ~np.isfinite(value),
                         "above": local[f"{name}_above_limit"].to_numpy(bool),
                         "possibly": local[f"{name}_possibly_above_limit"].to_numpy(bool)})


def _marks(p: pv.Plotter, frame: pd.DataFrame, which: np.ndarray, yscale: float, colour: str, size: float,
           z: float):
    if which.any():
        points = np.column_stack([frame["azimuth_deg"].to_numpy()[which],
                                  frame["height_m"].to_numpy()[which] * yscale, np.full(which.sum(), z)])
        p.add_mesh(pv.PolyData(points), color=colour, point_size=size, render_points_as_spheres=True)


def local_map(path, local: pd.DataFrame, name: str, shape: dict, dense: bool, base_offset: float | None = None):
    """One unrolled map of the local imperfection ``name`` (``meridian`` or ``ring``), mm.

    Parameters
    ----------
    path : where the PNG goes
    local : DataFrame, ``fit/local.parquet`` (``azimuth_deg``, ``height_m``, ``<name>_mm``,
        ``<name>_above_limit``, ``<name>_possibly_above_limit``)
    name : "meridian" or "ring"
    shape : dict, ``fit/shape.json`` (``r``, ``c``, the azimuth reference and sense)
    dense : a large survey: the field smoothed and greyed across gaps, the targets not drawn one by one

    Returns
    -------
    img : (h, w, 3) uint8 ndarray; range : dict, what the map shows (for figures.json)
    """
    frame = local_frame(local, name)
    ok = ~frame["excluded"].to_numpy()
    values = frame["value_mm"].to_numpy()
    grid = deviation_grid(frame["azimuth_deg"].to_numpy()[ok], frame["height_m"].to_numpy()[ok], values[ok])
    gaps = coverage(frame, grid, shape)["gaps"] if dense else None
    ga, gh, G = smoothed(grid, shape) if dense else grid
    limit = symmetric_limit(values[ok])
    heights = frame["height_m"].to_numpy()  # the frame holds every target, determinable or not
    heights = np.array([min(gh.min(), heights.min()), max(gh.max(), heights.max())])
    yscale = 360.0 / 3.0 / max(np.ptp(heights), 1e-9)
    A, H = np.meshgrid(ga, gh)
    mesh = pv.StructuredGrid(A, H * yscale, np.zeros_like(A))
    mesh.point_data["deviation"] = G.ravel(order="F")
    mesh = mesh.threshold(value=(-1e9, 1e9), scalars="deviation")
    p = plotter(size=(MAP_PX, 660))
    bar = dict(title="local (mm)", n_labels=int(round(limit / CONTOUR_MM)) + 1, fmt="%.0f", vertical=True,
               position_x=0.87, position_y=0.2, height=0.6, width=0.035, title_font_size=TEXT_PX,
               label_font_size=TEXT_PX)
    p.add_mesh(mesh, scalars="deviation", cmap="RdBu_r", clim=(-limit, limit), scalar_bar_args=bar)
    levels = np.arange(-limit, limit + 1e-9, CONTOUR_MM)
    contour_lines(p, mesh, levels[np.abs(levels) > 1e-9])  # no zero line: on a local field it only traces the noise
    size = DENSE_MARKS if dense else 1.0
    if dense:
        gap_cells(p, A, H * yscale, gaps)
    else:
        _marks(p, frame, ok, yscale, "black", 4, 0.2)
        _marks(p, frame, ~ok, yscale, "#8c8c8c", 6, 0.2)
    _marks(p, frame, ok & frame["possibly"].to_numpy(), yscale, "orange", 10 * size, 0.3)
    _marks(p, frame, ok & frame["above"].to_numpy(), yscale, "yellow", 14 * size, 0.4)
    unrolled_frame(p, heights, yscale, shape["azimuth_reference"], shape["azimuth_sense"], base_offset)
    img = save(p, path)
    finite = values[ok]
    return img, {"x": [0.0, 360.0], "y_m": [float(heights[0]), float(heights[1])],
                 "values_mm": [float(np.min(finite)), float(np.max(finite))] if finite.size else [None, None],
                 "colour_limit_mm": float(limit), "height_scale": float(yscale),
                 "determinable": int(ok.sum()), "targets": int(len(ok))}


def caption(name: str, block: dict, dense: bool) -> str:
    """The caption of the map of ``name`` (shape.json ``local`` block)."""
    gauge = block[f"gauge_{name}_m"]
    limit = block[f"limit_{name}_mm"]
    counts = block["counts"][name]
    gauge_text = (f"a straight gauge of {gauge:.2f} m along the meridian" if name == "meridian" else
                  f"a circular template of {gauge:.2f} m (arc) of the ring's best-fit radius along the ring")
    targets = ("the targets are not drawn one by one; the field smoothed as Figure 1's, grey across gaps"
               if dense else "black dots: targets; grey dots: not determinable")
    return (f"Local imperfection along the {'meridians' if name == 'meridian' else 'rings'}: each target's "
            f"deviation from {gauge_text}, centred on it (the chord between the deviations at the gauge's ends "
            f"subtracted from its own; outward positive, a dent is blue), developed as Figure 1, contours every "
            f"{CONTOUR_MM:.0f} mm, none at zero; {targets}; yellow: above the {limit:.0f} mm local limit at "
            f"{100 * block['confidence']:.0f} % confidence ({counts['above_limit']}), orange: possibly above "
            f"({counts['possibly_above_limit']}). Determinable at {counts['determinable']} targets.")


def add_figures(figs, local: pd.DataFrame, shape: dict, dense: bool, base_offset: float | None = None):
    """The two maps as the next figures of ``figs`` (:class:`pipeline.render.figures.FigureList`), when the fit
    has written its local block (``shape.json`` ``local``) and some value is determinable."""
    block = shape.get("local")
    if block is None:
        return
    for name in QUANTITIES:
        if block["counts"][name]["determinable"] >= 3:
            figs.add(f"local_{name}.png", f"Local imperfection along the {name}s", caption(name, block, dense),
                     local_map, local, name, shape, dense, base_offset)
