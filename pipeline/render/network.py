"""The photogrammetric network: the plan of camera sites and targets, and the image residuals on the plates."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pyvista as pv

from .frame import azimuth_zero, clockwise, sense_sign
from .plotting import WIDTH, plotter, save


def network_plan(path, stations: pd.DataFrame, points: pd.DataFrame, dev: pd.DataFrame, shape: dict):
    """Top view in the tower frame: targets coloured by their rays, stations and viewing directions.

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
    img : (h, w, 3) uint8 ndarray; range : dict
    """
    X0 = np.array([shape["X0"], shape["Y0"], shape["Z0"]])
    n = np.array(shape["axis_direction"])
    u = azimuth_zero(shape)  # horizontal frame: u towards azimuth 0, w = n x u
    w = np.cross(n, u)
    s = sense_sign(shape)

    def plan(Q):
        Q = Q - X0
        return np.column_stack([Q @ u, s * (Q @ w), np.zeros(len(Q))])

    p = plotter(size=(1200, 1200))
    rays = points.set_index("point").loc[dev["point"], "n_rays"].to_numpy()
    tp = pv.PolyData(plan(dev[["X", "Y", "Z"]].to_numpy()))
    tp.point_data["rays"] = rays
    p.add_mesh(tp, scalars="rays", cmap="viridis", point_size=6, render_points_as_spheres=True,
               scalar_bar_args=dict(title="rays per target", fmt="%.0f", title_font_size=24, label_font_size=22,
                                    position_x=0.25, position_y=0.03, width=0.5, height=0.05))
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
    p.add_text(f"azimuth 0 to the right, increasing {'clockwise' if clockwise(shape) else 'anticlockwise'}",
               font_size=16, position="upper_left")
    p.show_bounds(xtitle="towards azimuth 0 (m)", ytitle="towards azimuth 90 (m)", font_size=20, use_2d=True,
                  location="outer", fmt="%.0f", grid=False)
    p.view_xy()
    p.enable_parallel_projection()
    img = save(p, path)
    return img, {"stations": int(len(stations)), "rays": [int(rays.min()), int(rays.max())]}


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


def residual_vectors(path, res: pd.DataFrame, factor: float):
    """Image-plane residual vectors (magnified ``factor`` times) of up to 12 stations, on their plate formats.

    Parameters
    ----------
    path : where the PNG goes
    res : DataFrame, one row per observation (:func:`residuals_on_plates`): ``station``, ``x``, ``y``
        (measured, plate units), ``vx``, ``vy`` (residuals, plate units), ``outlier``
    factor : magnification of the vectors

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
        pts = np.column_stack([r["x"], r["y"], np.zeros(len(r))])
        vec = np.column_stack([r["vx"], r["vy"], np.zeros(len(r))]) * factor
        p.add_mesh(pv.PolyData(pts), color="black", point_size=4)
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
