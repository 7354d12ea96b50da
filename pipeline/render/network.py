"""The photogrammetric network: the plan of camera sites and targets, and the image residuals on the plates."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pyvista as pv

from .frame import azimuth_zero, clockwise
from .plotting import WIDTH, plotter, save


PLAN_CELLS = 100  # a large survey's plan: cells across the targets' extent


def network_plan(path, stations: pd.DataFrame, points: pd.DataFrame, dev: pd.DataFrame, shape: dict,
                 dense: bool = False):
    """Top view in the tower frame: targets coloured by their rays, stations and viewing directions.

    ``dense`` (a large survey): the targets are not drawn one by one; cells of the plan (:data:`PLAN_CELLS`
    across the targets' extent) are coloured by the mean number of rays of the targets in them.

    Parameters
    ----------
    path : where the PNG goes
    stations : DataFrame, one row per photograph: ``station``, ``Xc``, ``Yc``, ``Zc`` (m, object
        frame), ``r31``, ``r32``, ``r33`` (third row of the rotation, minus the viewing direction)
    points : DataFrame, one row per target: ``point``, ``n_rays``
    dev : DataFrame, one row per target: ``point``, ``X``, ``Y``, ``Z`` (m, object frame)
    shape : dict, ``fit/shape.json`` (``X0``, ``Y0``, ``Z0`` in m, ``axis_direction``, the azimuth reference)

    Returns
    -------
    img : (h, w, 3) uint8 ndarray; range : dict (with ``dense``: ``cell_m``, the cells' side)
    """
    X0 = np.array([shape["X0"], shape["Y0"], shape["Z0"]])
    n = np.array(shape["axis_direction"])
    u = azimuth_zero(shape)  # horizontal frame: u towards azimuth 0, w = n x u (90 deg anticlockwise from above)
    w = np.cross(n, u)

    def plan(Q):  # seen from above, azimuth 0 up (as the ring sections): anticlockwise from up is to the left
        Q = Q - X0
        return np.column_stack([-(Q @ w), Q @ u, np.zeros(len(Q))])

    p = plotter(size=(1200, 1200))
    rays = points.set_index("point").loc[dev["point"], "n_rays"].to_numpy()
    bar = dict(title="rays per target", fmt="%.0f", title_font_size=24, label_font_size=22,
               position_x=0.25, position_y=0.03, width=0.5, height=0.05)
    extra = {}
    if dense:
        extra["cell_m"] = _rays_in_cells(p, plan(dev[["X", "Y", "Z"]].to_numpy()), rays, bar)
    else:
        tp = pv.PolyData(plan(dev[["X", "Y", "Z"]].to_numpy()))
        tp.point_data["rays"] = rays
        p.add_mesh(tp, scalars="rays", cmap="viridis", point_size=6, render_points_as_spheres=True,
                   scalar_bar_args=bar)
    C = plan(stations[["Xc", "Yc", "Zc"]].to_numpy())
    view = -stations[["r31", "r32", "r33"]].to_numpy()  # T's third row is minus the viewing direction
    V = plan(view + X0)
    V[:, :2] /= np.maximum(np.linalg.norm(V[:, :2], axis=1, keepdims=True), 1e-12)
    p.add_mesh(pv.PolyData(C), color="red", point_size=12, render_points_as_spheres=True)
    segments = np.empty((2 * len(C), 3))
    segments[0::2], segments[1::2] = C, C + V * 30.0
    p.add_mesh(pv.line_segments_from_points(segments), color="red", line_width=2)
    # one label per camera site (the plates of a site share its centre)
    _, first = np.unique(np.round(C[:, :2], 0), axis=0, return_index=True)
    sites = np.sort(first)
    p.add_point_labels(C[sites], [f"{stations['station'].iloc[i]} ({int((np.linalg.norm(C - C[i], axis=1) < 1.0).sum())} plates)"
                                  for i in sites], font_size=18, point_size=1, shape_opacity=0.3, always_visible=True)
    p.add_text(f"seen from above; azimuth 0 up, increasing {'clockwise' if clockwise(shape) else 'anticlockwise'}",
               font_size=16, position="upper_left")
    _north(p, C, shape)
    p.show_bounds(xtitle=f"towards azimuth {90 if clockwise(shape) else 270} (m)", ytitle="towards azimuth 0 (m)",
                  font_size=20, use_2d=True, location="outer", fmt="%.0f", grid=False)
    p.view_xy()
    p.enable_parallel_projection()
    img = save(p, path)
    return img, {"stations": int(len(stations)), "rays": [int(rays.min()), int(rays.max())]} | extra


def _north(p: pv.Plotter, C: np.ndarray, shape: dict):
    """An arrow to north in the plan's upper right, where ``[fit] north_azimuth_deg`` names it
    (``fit/shape.json`` ``north_azimuth_deg``)."""
    north = shape.get("north_azimuth_deg")
    if north is None:
        return
    angle = np.radians(float(north)) * (1.0 if clockwise(shape) else -1.0)  # from up, clockwise on the screen
    direction = np.array([np.sin(angle), np.cos(angle), 0.0])
    span = float(np.max(np.ptp(C[:, :2], axis=0)))
    base = np.array([C[:, 0].max(), C[:, 1].max(), 0.0]) - 0.08 * span * np.array([1.0, 1.0, 0.0])
    p.add_mesh(pv.Arrow(start=base - 0.04 * span * direction, direction=direction, scale=0.08 * span), color="black")
    p.add_point_labels(base[None] + 0.06 * span * direction, ["N"], font_size=22, point_size=1, shape_opacity=0.0,
                       always_visible=True, show_points=False)


def _rays_in_cells(p: pv.Plotter, xy: np.ndarray, rays: np.ndarray, bar: dict) -> float:
    """The plan's cells coloured by the mean rays of their targets (``xy`` (n, 3) m in the plan); the cell side (m)."""
    lo, hi = xy[:, :2].min(axis=0), xy[:, :2].max(axis=0)
    cell = float(max(np.max(hi - lo), 1e-6) / PLAN_CELLS)
    n = np.maximum(np.ceil((hi - lo) / cell).astype(int), 1)
    edges = [lo[k] + cell * np.arange(n[k] + 1) for k in (0, 1)]
    count, _, _ = np.histogram2d(xy[:, 0], xy[:, 1], bins=edges)
    total, _, _ = np.histogram2d(xy[:, 0], xy[:, 1], bins=edges, weights=rays.astype(float))
    image = pv.ImageData(dimensions=(n[0] + 1, n[1] + 1, 1), spacing=(cell, cell, 1.0), origin=(lo[0], lo[1], 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        image.cell_data["rays"] = np.where(count > 0, total / count, np.nan).ravel(order="F")
    cells = image.threshold(value=(0.0, 1e9), scalars="rays")  # only the cells with targets
    bar = bar | {"title": f"mean rays per target ({cell:.1f} m cells)"}
    p.add_mesh(cells, scalars="rays", cmap="viridis", clim=(float(rays.min()), float(rays.max())),
               scalar_bar_args=bar)
    return cell


def residuals_on_plates(residuals: pd.DataFrame, observations: pd.DataFrame) -> pd.DataFrame:
    """The residuals with the measured plate coordinates ``x``, ``y`` of their observation, joined by
    (``station``, ``point``); the residuals' row order is kept."""
    return residuals.merge(observations[["station", "point", "x", "y"]], on=["station", "point"], how="left",
                           validate="one_to_one")


def residual_magnification(observations: pd.DataFrame, residuals: pd.DataFrame) -> float:
    """The factor the residual vectors are drawn magnified by: the 99th percentile draws as 12 % of the
    plate's half extent (rounded to tens)."""
    scale = float(np.nanmax(np.abs(observations[["x", "y"]].to_numpy())))
    vmax = float(np.nanpercentile(np.hypot(residuals["vx"], residuals["vy"]), 99))
    return float(np.round(0.12 * scale / max(vmax, 1e-9), -1) or 100.0)


RESIDUAL_CELLS = (16, 12)  # a large survey's plates: cells across and up the format, for the mean residuals
RESIDUAL_CELL_MIN = 10  # ... drawn where a cell has at least this many accepted observations
RESIDUAL_CELL_OBS = 2000  # ... when the busiest plate has at least this many (fewer: one vector each, readable)


def residual_cells(res: pd.DataFrame, cells: tuple[int, int] = RESIDUAL_CELLS) -> pd.DataFrame:
    """The mean residual vector of the accepted observations in each cell of each station's plate.

    The plate (the extent of every measured coordinate, 4:3) is cut into ``cells`` (across, up) cells.

    Parameters
    ----------
    res : DataFrame, one row per observation (:func:`residuals_on_plates`): ``station``, ``x``, ``y``,
        ``vx``, ``vy`` (plate units), ``outlier``

    Returns
    -------
    DataFrame, one row per station and cell with :data:`RESIDUAL_CELL_MIN` observations or more:
    ``station``, ``x``, ``y`` (the cell's centre), ``vx``, ``vy`` (the mean residual), ``n``
    (observations); ``attrs["cell_width"]``, the cells' width (plate units)
    """
    extent = float(np.nanmax(np.abs(res[["x", "y"]].to_numpy())))
    ok = res[~res["outlier"] & np.isfinite(res["vx"]) & np.isfinite(res["x"])]
    nx, ny = cells
    wx, wy = 2 * extent / nx, 1.5 * extent / ny
    i = np.clip(np.floor((ok["x"].to_numpy() + extent) / wx), 0, nx - 1).astype(int)
    j = np.clip(np.floor((ok["y"].to_numpy() + 0.75 * extent) / wy), 0, ny - 1).astype(int)
    g = ok.assign(i=i, j=j).groupby(["station", "i", "j"], sort=True)
    out = g[["vx", "vy"]].mean().join(g.size().rename("n")).reset_index()
    out = out[out["n"] >= RESIDUAL_CELL_MIN]
    out["x"] = -extent + (out["i"] + 0.5) * wx
    out["y"] = -0.75 * extent + (out["j"] + 0.5) * wy
    out = out[["station", "x", "y", "vx", "vy", "n"]]
    out.attrs["cell_width"] = wx
    return out


def cell_magnification(cells: pd.DataFrame) -> float:
    """The factor the mean residual vectors of :func:`residual_cells` are drawn magnified by: the 99th
    percentile draws as 80 % of a cell's width (rounded to tens)."""
    vmax = float(np.nanpercentile(np.hypot(cells["vx"], cells["vy"]), 99)) if len(cells) else 0.0
    return float(np.round(0.8 * cells.attrs["cell_width"] / max(vmax, 1e-9), -1) or 100.0)


def residual_vectors(path, res: pd.DataFrame, factor: float, cells: pd.DataFrame | None = None):
    """Image-plane residual vectors (magnified ``factor`` times) of up to 12 stations, on their plate formats.

    With ``cells`` (a large survey, :func:`residual_cells`) the mean residual vector of each cell is drawn
    from the cell's centre instead of one vector per observation; rejected observations stay marked.

    Parameters
    ----------
    path : where the PNG goes
    res : DataFrame, one row per observation (:func:`residuals_on_plates`): ``station``, ``x``, ``y``
        (measured, plate units), ``vx``, ``vy`` (residuals, plate units), ``outlier``
    factor : magnification of the vectors
    cells : DataFrame (:func:`residual_cells`), or None: one vector per observation

    Returns
    -------
    img : (h, w, 3) uint8 ndarray; range : dict (the stations shown, the factor)
    """
    counts = res[~res["outlier"]].groupby("station").size().sort_values(ascending=False)
    chosen = list(counts.index[:12])
    rows = 3 if len(chosen) > 8 else 2
    cols = int(np.ceil(len(chosen) / rows))
    p = plotter(shape=(rows, cols), size=(WIDTH, 330 * rows))
    extent = float(np.nanmax(np.abs(res[["x", "y"]].to_numpy())))
    for k, st in enumerate(chosen):
        p.subplot(k // cols, k % cols)
        r = res[(res["station"] == st) & ~res["outlier"]]
        drawn = r if cells is None else cells[cells["station"] == st]
        pts = np.column_stack([drawn["x"], drawn["y"], np.zeros(len(drawn))])
        vec = np.column_stack([drawn["vx"], drawn["vy"], np.zeros(len(drawn))]) * factor
        if len(pts):
            p.add_mesh(pv.PolyData(pts), color="black" if cells is None else "gray", point_size=4)
        if len(pts):
            segments = np.empty((2 * len(pts), 3))
            segments[0::2], segments[1::2] = pts, pts + vec
            p.add_mesh(pv.line_segments_from_points(segments), color="blue", line_width=2)
        bad = res[(res["station"] == st) & res["outlier"] & np.isfinite(res["vx"])]
        if len(bad):
            p.add_mesh(pv.PolyData(np.column_stack([bad["x"], bad["y"], np.zeros(len(bad))])), color="red",
                       point_size=8, render_points_as_spheres=True)
        p.add_mesh(pv.Box(bounds=(-extent, extent, -extent * 0.75, extent * 0.75, 0, 0)).extract_feature_edges(),
                   color="gray")
        p.add_text(f"{st}: {len(r)} points", font_size=12, position="upper_edge")
        p.view_xy()
        p.enable_parallel_projection()
    img = save(p, path)
    return img, {"stations": chosen, "factor": factor}
