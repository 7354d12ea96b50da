"""The deviation maps: the unrolled (cylindrical development) map and the shell seen from four sides."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pyvista as pv

from .frame import base_offset, sense_sign, shell_radius
from .plotting import WIDTH, plotter, save, tolerance_scale

DENSE_MARKS = 0.6  # a large survey's marks of the targets that matter, relative to a small survey's


def unrolled_map(path, dev: pd.DataFrame, column: str, reference: str, sense: str, grid, tolerance_mm: float,
                 gaps=None, outline: bool = False, zones=(), possibly=None):
    """Azimuth against height, the interpolated deviation, labelled contours, targets, exceedances.

    With ``gaps`` (a large survey, :mod:`pipeline.render.large`) the targets are not drawn one by one:
    the field is greyed where it is interpolated across a gap, and only the targets beyond or possibly
    beyond tolerance and those excluded from the fit are marked.

    Parameters
    ----------
    path : where the PNG goes
    dev : DataFrame, one row per target: ``azimuth_deg``, ``height_m`` (m from the throat),
        ``column`` (mm), ``excluded``, ``exceeds_tolerance``
    column : the deviation shown (``deviation_mm`` or ``design_deviation_mm``)
    reference, sense : what azimuth 0 is and which way it increases (printed on the map)
    grid : (azimuths (na,) deg, heights (nh,) m, field (nh, na) mm), :func:`pipeline.render.grid.deviation_grid`
    tolerance_mm : the tolerance: the colour scale and the contours (:func:`pipeline.render.plotting.tolerance_scale`)
    gaps : (nh, na) bool ndarray, the nodes of ``grid`` in a gap (:func:`pipeline.render.grid.coverage`), or
        None: every target drawn as a dot
    outline : draw the contours at -/+ the tolerance thick (the map of the deviation the tolerance applies to)
    zones : the zones of deformation (``fit/shape.json`` ``deformation_zones``), labelled Z1, ... beside their peak
    possibly : (k, sigma grid (nh, na) mm on the nodes of ``grid``), or None: with ``outline``, the edge of the
        areas possibly beyond the tolerance drawn in orange, where ``|deviation| + k sigma`` reaches it (the
        per-target rule of ``possibly_beyond_tolerance`` on the interpolated field and sigma)

    Returns
    -------
    img : (h, w, 3) uint8 ndarray; range : dict, what the map shows (for figures.json)
    """
    values = dev[column].astype(float).to_numpy()
    ok = np.isfinite(values) & ~dev["excluded"].to_numpy()
    az, h = dev["azimuth_deg"].to_numpy()[ok], dev["height_m"].to_numpy()[ok]
    ga, gh, G = grid
    limit, step = tolerance_scale(tolerance_mm)
    # x = azimuth (deg), y = height (m); the view stretches the height so that the map is about 3:1
    yscale = 360.0 / 3.0 / max(np.ptp(gh), 1e-9)
    A, H = np.meshgrid(ga, gh)
    mesh = pv.StructuredGrid(A, H * yscale, np.zeros_like(A))
    mesh.point_data["deviation"] = G.ravel(order="F")
    mesh = mesh.threshold(value=(-1e9, 1e9), scalars="deviation")  # drop the cells beyond the targets
    p = plotter(size=(WIDTH, 760))
    bar = dict(title="deviation (mm)", n_labels=int(round(2 * limit / step)) + 1, fmt="%.0f",
               vertical=True, position_x=0.87, position_y=0.2, height=0.6, width=0.035, title_font_size=24,
               label_font_size=22)
    p.add_mesh(mesh, scalars="deviation", cmap="RdBu_r", clim=(-limit, limit), scalar_bar_args=bar)
    if outline and possibly is not None:
        possibly_edge(p, (ga, gh, G), possibly, tolerance_mm, yscale)
    named = zone_names(p, zones, yscale)
    contour_lines(p, mesh, np.arange(-limit, limit + 1e-9, step), bold=(-tolerance_mm, tolerance_mm) if outline else (),
                  taken=named)
    if gaps is None:
        targets = pv.PolyData(np.column_stack([az, h * yscale, np.full(len(az), 0.2)]))
        p.add_mesh(targets, color="black", point_size=4, render_points_as_spheres=True)
    else:
        gap_cells(p, A, H * yscale, gaps)
        out = np.isfinite(values) & dev["excluded"].to_numpy()
        if out.any():
            p.add_mesh(pv.PolyData(np.column_stack([dev["azimuth_deg"].to_numpy()[out],
                                                    dev["height_m"].to_numpy()[out] * yscale,
                                                    np.full(out.sum(), 0.5)])),
                       color="black", point_size=9, render_points_as_spheres=True)
    size = 1.0 if gaps is None else DENSE_MARKS  # a large survey's marks are smaller: thousands may be marked
    if "possibly_beyond_tolerance" in dev:
        maybe = ok & dev["possibly_beyond_tolerance"].to_numpy(bool)
        if maybe.any():
            m = pv.PolyData(np.column_stack([dev["azimuth_deg"].to_numpy()[maybe],
                                             dev["height_m"].to_numpy()[maybe] * yscale, np.full(maybe.sum(), 0.3)]))
            p.add_mesh(m, color="orange", point_size=10 * size, render_points_as_spheres=True)
    over = ok & dev["exceeds_tolerance"].to_numpy()
    if over.any():
        o = pv.PolyData(np.column_stack([dev["azimuth_deg"].to_numpy()[over], dev["height_m"].to_numpy()[over] * yscale,
                                         np.full(over.sum(), 0.4 if gaps is not None else 0.3)]))
        p.add_mesh(o, color="yellow", point_size=14 * size, render_points_as_spheres=True)
    unrolled_frame(p, gh, yscale, reference, sense, base_offset(dev))
    img = save(p, path)
    return img, {"x": [0.0, 360.0], "y_m": [float(gh.min()), float(gh.max())],
                 "values_mm": [float(np.nanmin(values[ok])), float(np.nanmax(values[ok]))],
                 "colour_limit_mm": float(limit), "height_scale": float(yscale)}


def gap_cells(p: pv.Plotter, x: np.ndarray, y: np.ndarray, gaps: np.ndarray):
    """Grey over the cells of the map whose corners are all in a gap (``x``, ``y``, ``gaps``: (nh, na))."""
    if not gaps.any():
        return
    mesh = pv.StructuredGrid(x, y, np.full_like(x, 0.1))
    mesh.point_data["gap"] = gaps.astype(float).ravel(order="F")
    cells = mesh.threshold(value=(0.5, 1.5), scalars="gap", all_scalars=True)
    if cells.n_cells:
        p.add_mesh(cells, color="#b0b0b0", show_scalar_bar=False)


HEIGHT_TICK_M = 10.0  # the height ticks of the unrolled maps: every 10 m, at round heights


def unrolled_frame(p: pv.Plotter, heights: np.ndarray, yscale: float, reference: str, sense: str,
                   base_offset: float | None = None):
    """The axes of an unrolled map (azimuth 0-360 deg across, ``heights`` (m from the throat) up, drawn ``yscale``
    times), the azimuth convention printed, the camera set on the map.  With ``base_offset`` (m: the throat's
    height above the base, :func:`pipeline.render.frame.base_offset`) the heights are labelled above the base, the
    report's one height reference; the ticks are at round heights, every :data:`HEIGHT_TICK_M`."""
    offset = 0.0 if base_offset is None else float(base_offset)
    low = np.floor((float(np.min(heights)) + offset) / HEIGHT_TICK_M) * HEIGHT_TICK_M
    high = np.ceil((float(np.max(heights)) + offset) / HEIGHT_TICK_M) * HEIGHT_TICK_M
    ticks = int(round((high - low) / HEIGHT_TICK_M)) + 1
    p.show_bounds(bounds=[0, 360, (low - offset) * yscale, (high - offset) * yscale, 0, 0],
                  axes_ranges=[0, 360, low, high, 0, 0], xtitle="azimuth (deg)",
                  ytitle="height above the base (m)" if base_offset is not None else "height from the throat (m)",
                  n_xlabels=13, n_ylabels=ticks if ticks <= 12 else int(round((high - low) / 20.0)) + 1, fmt="%.0f",
                  font_size=25, location="outer", use_2d=True, grid=False)  # tick labels >= 7 pt at 88 % of the page
    p.add_text(f"azimuth 0 = {reference}, increasing {sense} -->", position="lower_left", font_size=16)
    p.view_xy()
    p.enable_parallel_projection()
    p.camera.zoom(1.55)


LABEL_BOX = (22.0, 0.07)  # a contour label's room on a map: deg of azimuth, share of the height range


def possibly_edge(p: pv.Plotter, grid, possibly, tolerance_mm: float, yscale: float):
    """The edge of the areas possibly beyond the tolerance, in orange: where ``|deviation| + k sigma`` of the
    gridded field reaches it (``possibly`` = (k, the sigma on the nodes of ``grid``))."""
    ga, gh, G = grid
    k, S = possibly
    A, H = np.meshgrid(ga, gh)
    field = pv.StructuredGrid(A, H * yscale, np.zeros_like(A))
    field.point_data["reach"] = (np.abs(G) + float(k) * np.asarray(S, float)).ravel(order="F")
    field = field.threshold(value=(-1e9, 1e9), scalars="reach")
    edge = field.contour(isosurfaces=[float(tolerance_mm)], scalars="reach")
    if edge.n_points:
        edge.points[:, 2] = 0.05
        p.add_mesh(edge, color="darkorange", line_width=3.0)


ZONE_LABEL_OFFSET_DEG = 9.0  # a zone's name beside its peak, not on the targets there


def zone_names(p: pv.Plotter, zones, yscale: float) -> list:
    """The zones of deformation named on a map (Z1, ... as the summary's features), beside each peak; returns
    where the names are (for :func:`contour_labels` to keep clear of)."""
    where = [np.array([float(z["peak_azimuth_deg"]) % 360.0 + ZONE_LABEL_OFFSET_DEG,
                       float(z["peak_height_m"]) * yscale, 0.6]) for z in zones]
    if where:
        p.add_point_labels(np.array(where), [f"Z{z['zone']}" for z in zones], font_size=24, bold=True,
                           point_size=1, shape_opacity=0.85, shape_color="white", text_color="black",
                           always_visible=True, show_points=False)
    return where


def contour_labels(points: np.ndarray, values: np.ndarray, levels, first=(), taken=()) -> tuple[list, list]:
    """Where the contour labels go: at most one per level, at the point of its line farthest from the labels
    already placed, and none where every point of the line is within :data:`LABEL_BOX` of one (labels piled
    up on a small zone's nested contours) or of the map's edge (cut there).  ``first``: the levels placed first
    (the tolerance's outline); ``taken``: labels already on the map (the zones' names), kept clear of.

    Returns
    -------
    points : list of (3,) ndarrays (lifted above the map), labels : list of str
    """
    points = np.asarray(points, float)
    finite = np.all(np.isfinite(points[:, :2]), axis=1) & np.isfinite(values)
    points, values = points[finite], np.asarray(values, float)[finite]
    if not len(points):
        return [], []
    low, high = points[:, :2].min(axis=0), points[:, :2].max(axis=0)
    box = np.array([LABEL_BOX[0], LABEL_BOX[1] * max(float(high[1] - low[1]), 1e-9)])
    order = [lev for lev in levels if any(np.isclose(lev, f) for f in first)]
    order += [lev for lev in levels if lev not in order]
    placed, labels = [], []
    clear = [np.asarray(t, float) for t in taken]
    for lev in order:
        sel = np.flatnonzero(np.abs(values - lev) < 1e-6)
        if len(sel) < 8:
            continue
        candidates = points[sel[:: max(len(sel) // 200, 1)]]
        # a label is drawn up and to the right of its point: room for it inside the map that way
        inside = np.all((candidates[:, :2] > low + box / 4) & (candidates[:, :2] < high - box * [1.0, 1.5]), axis=1)
        if not inside.any():  # a label on the map's edge is cut: only a line reaching inside is labelled
            continue
        candidates = candidates[inside]
        if placed or clear:
            others = np.array(placed + clear)[:, :2]
            room = np.min(np.max(np.abs(candidates[:, None, :2] - others[None]) / box, axis=2), axis=1)
            best = int(np.argmax(room))
            if room[best] < 1.0:
                continue
        else:
            best = len(candidates) // 2
        placed.append(candidates[best] + [0, 0, 0.1])
        labels.append("0" if abs(lev) < 0.5 else f"{lev:+.0f}")
    return placed, labels


def contour_lines(p: pv.Plotter, mesh, levels: np.ndarray, bold=(), taken=()):
    """Contour lines of the mesh's ``deviation`` at ``levels`` (mm), each labelled once, near the middle
    of its points; those at ``bold`` (the tolerance) drawn thick: the outline of the areas beyond it."""
    lines = mesh.contour(isosurfaces=levels, scalars="deviation")
    if not lines.n_points:
        return
    p.add_mesh(lines, color="black", line_width=1.2)
    for level in bold:
        edge = mesh.contour(isosurfaces=[level], scalars="deviation")
        if edge.n_points:
            p.add_mesh(edge, color="black", line_width=4.0)
    label_pts, labels = contour_labels(lines.points, lines.point_data["deviation"], levels, bold, taken)
    if label_pts:
        p.add_point_labels(np.array(label_pts), labels, font_size=20, point_size=1, shape_opacity=0.6,
                           shape_color="white", always_visible=True, show_points=False)


def shell_views(path, deviation_mm: np.ndarray, shape: dict, grid):
    """The fitted shell coloured by the deviation field, seen horizontally from azimuths 0, 90, 180, 270.

    Parameters
    ----------
    path : where the PNG goes
    deviation_mm : (n,) ndarray, mm, every target's deviation (sets the colour limit)
    shape : dict, ``fit/shape.json`` (``r``, ``c`` in m; the azimuth sense)
    grid : (azimuths (na,) deg, heights (nh,) m, field (nh, na) mm)

    Returns
    -------
    img : (h, w, 3) uint8 ndarray; range : dict
    """
    ga, gh, G = grid
    A, H = np.meshgrid(np.radians(ga), gh)
    R = shell_radius(shape, H)
    # tower frame: x towards azimuth 0, y towards azimuth 90 (the sense of the maps)
    s = sense_sign(shape)
    mesh = pv.StructuredGrid(R * np.cos(A), s * R * np.sin(A), H)
    mesh.point_data["deviation"] = G.ravel(order="F")
    mesh = mesh.threshold(value=(-1e9, 1e9), scalars="deviation")
    limit, _ = tolerance_scale(shape["tolerance_mm"])
    p = plotter(shape=(1, 4), size=(WIDTH, 620))
    for k, view_az in enumerate((0, 90, 180, 270)):
        p.subplot(0, k)
        p.add_mesh(mesh, scalars="deviation", cmap="RdBu_r", clim=(-limit, limit), show_scalar_bar=(k == 3),
                   scalar_bar_args=dict(title="deviation (mm)", fmt="%.0f", title_font_size=22, label_font_size=20,
                                        position_x=0.1, position_y=0.02, width=0.8, height=0.1))
        t = np.radians(view_az)
        p.camera_position = [(300 * np.cos(t), s * 300 * np.sin(t), 0.0), (0, 0, -20.0), (0, 0, 1)]
        p.add_text(f"from azimuth {view_az}", font_size=12, position="upper_edge")
    img = save(p, path)
    return img, {"values_mm": [float(np.nanmin(G)), float(np.nanmax(G))], "colour_limit_mm": float(limit)}
