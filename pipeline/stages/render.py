"""Stage 5, render: the report's figures, off screen with PyVista/VTK (EGL; no X server, no display),
and the statistics the report prints.

Reads the fit, calibrate and import outputs; writes ``<build>/render/``: one PNG per figure,
``figures.json`` (number, file, title, caption, the data range each shows), ``stats.json`` (every
number of the report) and ``deviation_grid.csv`` (the gridded deviation field).

The deviation maps are *unrolled* (cylindrical development: azimuth against height). The field
between targets is interpolated linearly on the Delaunay triangulation of the targets in
(azimuth, height), with the targets repeated at azimuth -/+ 360 so that the map has no seam at
0/360; nothing is painted outside the triangulation (beyond the targets' extent).
"""

from __future__ import annotations

import os

os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")  # off screen, no X server

import logging  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import scipy.interpolate  # noqa: E402

from ..core import hyperboloid as hb  # noqa: E402
from ..errors import PipelineError  # noqa: E402
from ..io.csvfiles import read_meridian_table  # noqa: E402
from ..io.tables import StageOutputs, provenance, read_json, read_parquet, read_provenance  # noqa: E402

log = logging.getLogger("pipeline.render")

STAGE = "render"
GRID_AZIMUTH_STEP = 1.0  # deg
GRID_HEIGHT_STEP = 0.5  # m
CONTOUR_MM = 10.0  # contour interval of the maps
THROAT_ZONE_M = 10.0  # the throat zone of the statistics: within this height of the throat
WIDTH = 1600  # px, figure width


def read_results(build_dir: Path) -> dict:
    """What the fit and calibrate stages and the import left: the inputs of both render and report."""
    build = Path(build_dir)
    need = build / "fit" / "deviations.parquet"
    if not need.is_file():
        raise PipelineError("the fit stage has not run (make fit)", file=need)
    return {
        "deviations": read_parquet(need),
        "shape": read_json(build / "fit" / "shape.json"),
        "calibrate": read_json(build / "calibrate" / "summary.json"),
        "stations": read_parquet(build / "calibrate" / "stations.parquet"),
        "points": read_parquet(build / "calibrate" / "points.parquet"),
        "residuals": read_parquet(build / "calibrate" / "residuals.parquet"),
        "import_summary": read_json(build / "import" / "summary.json"),
        "config": read_json(build / "import" / "project.json"),
    }


def read_inputs(build_dir: Path) -> dict:
    build = Path(build_dir)
    results = read_results(build)
    return results | {"observations": read_parquet(build / "import" / "observations.parquet"),
                      "inputs": read_provenance(build / "fit" / "deviations.parquet")["inputs"]}


# ---------------------------------------------------------------------------------------------
# the gridded field


def deviation_grid(azimuth, height, values):
    """Linear interpolation on the periodic Delaunay triangulation; NaN outside the targets' extent.

    Returns (azimuths (na,), heights (nh,), grid (nh, na))."""
    az = np.concatenate([azimuth - 360.0, azimuth, azimuth + 360.0])
    h = np.concatenate([height, height, height])
    v = np.concatenate([values, values, values])
    keep = (az > -60) & (az < 420)
    interp = scipy.interpolate.LinearNDInterpolator(np.column_stack([az[keep], h[keep]]), v[keep])
    grid_az = np.arange(0.0, 360.0 + 1e-9, GRID_AZIMUTH_STEP)
    lo, hi = np.floor(height.min() / GRID_HEIGHT_STEP), np.ceil(height.max() / GRID_HEIGHT_STEP)
    grid_h = np.arange(lo, hi + 1) * GRID_HEIGHT_STEP
    A, H = np.meshgrid(grid_az, grid_h)
    return grid_az, grid_h, interp(A, H)


# ---------------------------------------------------------------------------------------------
# figures


def _plotter(shape=(1, 1), size=(WIDTH, 900)):
    import pyvista as pv

    pv.global_theme.font.family = "arial"
    return pv.Plotter(off_screen=True, shape=shape, window_size=size, border=False)


def _save(plotter, path, margin=12):
    """Screenshot, cropped to what is drawn (plus a margin), written as PNG; returns the image."""
    from PIL import Image

    img = plotter.screenshot(return_img=True)
    plotter.close()
    ink = np.any(img < 250, axis=2)
    rows, cols = np.flatnonzero(ink.any(axis=1)), np.flatnonzero(ink.any(axis=0))
    if len(rows) and len(cols):
        img = img[max(rows[0] - margin, 0):rows[-1] + margin + 1, max(cols[0] - margin, 0):cols[-1] + margin + 1]
    Image.fromarray(img).save(path)
    return img


def _symmetric_limit(values):
    """The colour limit: the next multiple of the contour interval above the largest |value|."""
    m = float(np.nanmax(np.abs(values))) if np.isfinite(values).any() else 1.0
    return CONTOUR_MM * np.ceil(max(m, 1e-3) / CONTOUR_MM)


def unrolled_map(path, dev: pd.DataFrame, column: str, title: str, tolerance_mm: float, reference: str,
                 sense: str, grid=None):
    """Azimuth against height, the interpolated deviation, labelled contours, targets, exceedances."""
    import pyvista as pv

    values = dev[column].to_numpy(float)
    ok = np.isfinite(values) & ~dev["excluded"].to_numpy()
    az, h = dev["azimuth_deg"].to_numpy()[ok], dev["height_m"].to_numpy()[ok]
    ga, gh, G = grid if grid is not None else deviation_grid(az, h, values[ok])
    limit = _symmetric_limit(values[ok])
    # x = azimuth (deg), y = height (m); the view stretches the height so that the map is about 3:1
    yscale = 360.0 / 3.0 / max(np.ptp(gh), 1e-9)
    A, H = np.meshgrid(ga, gh)
    mesh = pv.StructuredGrid(A, H * yscale, np.zeros_like(A))
    mesh.point_data["deviation"] = G.ravel(order="F")
    mesh = mesh.threshold(value=(-1e9, 1e9), scalars="deviation")  # drop the cells beyond the targets
    p = _plotter(size=(WIDTH, 760))
    bar = dict(title="deviation (mm)", n_labels=int(round(2 * limit / CONTOUR_MM / 2)) + 1, fmt="%.0f",
               vertical=True, position_x=0.87, position_y=0.2, height=0.6, width=0.035, title_font_size=24,
               label_font_size=22)
    p.add_mesh(mesh, scalars="deviation", cmap="RdBu_r", clim=(-limit, limit), scalar_bar_args=bar)
    levels = np.arange(-limit, limit + 1e-9, CONTOUR_MM)
    lines = mesh.contour(isosurfaces=levels, scalars="deviation")
    if lines.n_points:
        p.add_mesh(lines, color="black", line_width=1.2)
        # label each level once, at its point nearest the middle of its longest run
        pts = lines.points
        vals = lines.point_data["deviation"]
        label_pts, labels = [], []
        for lev in levels:
            sel = np.flatnonzero(np.abs(vals - lev) < 1e-6)
            if len(sel) < 8:
                continue
            k = sel[len(sel) // 2]
            label_pts.append(pts[k] + [0, 0, 0.1])
            labels.append(f"{lev:+.0f}")
        if label_pts:
            p.add_point_labels(np.array(label_pts), labels, font_size=20, point_size=1, shape_opacity=0.6,
                               shape_color="white", always_visible=True, show_points=False)
    targets = pv.PolyData(np.column_stack([az, h * yscale, np.full(len(az), 0.2)]))
    p.add_mesh(targets, color="black", point_size=4, render_points_as_spheres=True)
    over = ok & dev["exceeds_tolerance"].to_numpy()
    if over.any():
        o = pv.PolyData(np.column_stack([dev["azimuth_deg"].to_numpy()[over], dev["height_m"].to_numpy()[over] * yscale,
                                         np.full(over.sum(), 0.3)]))
        p.add_mesh(o, color="yellow", point_size=14, render_points_as_spheres=True)
    p.show_bounds(bounds=[0, 360, gh.min() * yscale, gh.max() * yscale, 0, 0],
                  axes_ranges=[0, 360, gh.min(), gh.max(), 0, 0], xtitle="azimuth (deg)",
                  ytitle="height from the throat (m)", n_xlabels=13, n_ylabels=6, fmt="%.0f",
                  font_size=22, location="outer", use_2d=True, grid=False)
    p.add_text(f"azimuth 0 = {reference}, increasing {sense} -->", position="lower_left", font_size=16)
    p.view_xy()
    p.enable_parallel_projection()
    p.camera.zoom(1.55)
    img = _save(p, path)
    return img, {"x": [0.0, 360.0], "y_m": [float(gh.min()), float(gh.max())], "values_mm": [float(np.nanmin(values[ok])),
                                                                                     float(np.nanmax(values[ok]))],
                 "colour_limit_mm": float(limit), "height_scale": float(yscale)}


def shell_views(path, dev: pd.DataFrame, shape: dict, grid):
    """The fitted shell coloured by the deviation, seen from four azimuths (0, 90, 180, 270)."""
    import pyvista as pv

    ga, gh, G = grid
    r, c = shape["r"], shape["c"]
    A, H = np.meshgrid(np.radians(ga), gh)
    R = r * np.sqrt(1 + (H / c) ** 2)
    # tower frame: x towards azimuth 0, azimuth clockwise seen from above (the sense of the maps)
    clockwise = shape["azimuth_sense"].startswith("clockwise")
    s = -1.0 if clockwise else 1.0
    mesh = pv.StructuredGrid(R * np.cos(A), s * R * np.sin(A), H)
    mesh.point_data["deviation"] = G.ravel(order="F")
    mesh = mesh.threshold(value=(-1e9, 1e9), scalars="deviation")
    limit = _symmetric_limit(dev["deviation_mm"].to_numpy())
    p = _plotter(shape=(1, 4), size=(WIDTH, 620))
    for k, view_az in enumerate((0, 90, 180, 270)):
        p.subplot(0, k)
        p.add_mesh(mesh, scalars="deviation", cmap="RdBu_r", clim=(-limit, limit), show_scalar_bar=(k == 3),
                   scalar_bar_args=dict(title="deviation (mm)", fmt="%.0f", title_font_size=22, label_font_size=20,
                                        position_x=0.1, position_y=0.02, width=0.8, height=0.1))
        t = np.radians(view_az)
        p.camera_position = [(300 * np.cos(t), s * 300 * np.sin(t), 0.0), (0, 0, -20.0), (0, 0, 1)]
        p.add_text(f"from azimuth {view_az}", font_size=12, position="upper_edge")
    img = _save(p, path)
    return img, {"values_mm": [float(np.nanmin(G)), float(np.nanmax(G))], "colour_limit_mm": float(limit)}


def _chart(p, row, col, title, xlabel, ylabel):
    import pyvista as pv

    p.subplot(row, col)
    ch = pv.Chart2D(x_label=xlabel, y_label=ylabel)
    ch.title = title
    p.add_chart(ch)
    return ch


def meridian_sections(path, dev: pd.DataFrame, shape: dict, design_radius, factor: float):
    """Radius against height at 8 azimuths: best fit, design, measured (deviation x factor)."""
    p = _plotter(shape=(2, 4), size=(WIDTH, 1000))
    z_all = dev["height_m"].to_numpy()
    z = np.linspace(z_all.min(), z_all.max(), 200)
    fitted = shape["r"] * np.sqrt(1 + (z / shape["c"]) ** 2)
    ranges = []
    for k, az0 in enumerate(range(0, 360, 45)):
        ch = _chart(p, k // 4, k % 4, f"azimuth {az0} deg", "radius (m)", "height from the throat (m)")
        ch.line(fitted, z, color="gray", width=2.0, label="best fit")
        if design_radius is not None:
            ch.line(design_radius(z), z, color="green", width=1.5, style="--", label="design")
        near = np.abs(((dev["azimuth_deg"].to_numpy() - az0 + 180) % 360) - 180) < 5.0
        if near.any():
            zz = z_all[near]
            order = np.argsort(zz)
            rr = shape["r"] * np.sqrt(1 + (zz / shape["c"]) ** 2) + factor * dev["radial_deviation_mm"].to_numpy()[near] / 1e3
            ch.line(rr[order], zz[order], color="red", width=1.5, label=f"measured, deviation x {factor:g}")
            ch.scatter(rr[order], zz[order], color="red", size=6, style="o")
            ranges.append([float(rr.min()), float(rr.max())])
        ch.x_range = [shape["r"] - 2, float(fitted.max()) + 4]
        if k == 0:
            ch.legend_visible = True
    img = _save(p, path)
    return img, {"radius_m": [float(min(r[0] for r in ranges)), float(max(r[1] for r in ranges))] if ranges else None}


def ring_sections(path, dev: pd.DataFrame, shape: dict, heights: dict, design_radius, factor: float):
    """Polar plots at key heights: best-fit circle, design circle, measured (radial deviation x factor)."""
    p = _plotter(shape=(1, len(heights)), size=(WIDTH, WIDTH // len(heights) + 30))  # square panels: true circles
    t = np.radians(np.linspace(0, 360, 361))
    clockwise = shape["azimuth_sense"].startswith("clockwise")
    s = -1.0 if clockwise else 1.0
    out = {}
    for k, (name, z0) in enumerate(heights.items()):
        ch = _chart(p, 0, k, f"{name}: {z0:+.1f} m", "towards azimuth 0 (m)", "towards azimuth 90 (m)")
        R = shape["r"] * np.sqrt(1 + (z0 / shape["c"]) ** 2)
        ch.line(R * np.cos(t), s * R * np.sin(t), color="gray", width=2)
        if design_radius is not None:
            Rd = float(design_radius(np.array([z0]))[0])
            ch.line(Rd * np.cos(t), s * Rd * np.sin(t), color="green", width=1.5, style="--")
        near = np.abs(dev["height_m"].to_numpy() - z0) < 2.0
        if near.any():
            a = np.radians(dev["azimuth_deg"].to_numpy()[near])
            order = np.argsort(a)
            rr = R + factor * dev["radial_deviation_mm"].to_numpy()[near][order] / 1e3
            ch.line(np.r_[rr, rr[:1]] * np.cos(np.r_[a[order], a[order][:1]]),
                    s * np.r_[rr, rr[:1]] * np.sin(np.r_[a[order], a[order][:1]]), color="red", width=1.5)
            out[name] = int(near.sum())
        lim = R * 1.25
        ch.x_range = [-lim, lim]
        ch.y_range = [-lim, lim]
    img = _save(p, path)
    return img, {"points_per_ring": out}


def network_plan(path, stations: pd.DataFrame, points: pd.DataFrame, dev: pd.DataFrame, shape: dict):
    """Top view in the tower frame: targets coloured by their rays, stations and viewing directions."""
    import pyvista as pv

    X0 = np.array([shape["X0"], shape["Y0"], shape["Z0"]])
    n = np.array(shape["axis_direction"])
    # a horizontal frame: u towards azimuth 0 (recovered from the points' azimuths), w = n x u
    P = dev[["X", "Y", "Z"]].to_numpy() - X0
    a = np.radians(dev["azimuth_deg"].to_numpy())
    clockwise = shape["azimuth_sense"].startswith("clockwise")
    s = -1.0 if clockwise else 1.0
    flat = P - np.outer(P @ n, n)
    # least squares for u: flat_i = rho_i (cos a u + s sin a w)
    rho = np.linalg.norm(flat, axis=1)
    M = np.column_stack([np.cos(a), s * np.sin(a)]) * rho[:, None]
    coef, *_ = np.linalg.lstsq(M, flat, rcond=None)
    u = coef[0] / np.linalg.norm(coef[0])
    w = np.cross(n, u)

    def plan(Q):
        Q = Q - X0
        return np.column_stack([Q @ u, s * (Q @ w), np.zeros(len(Q))])

    p = _plotter(size=(1200, 1200))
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
    p.add_text(f"azimuth 0 to the right, increasing {'clockwise' if clockwise else 'anticlockwise'}",
               font_size=16, position="upper_left")
    p.show_bounds(xtitle="towards azimuth 0 (m)", ytitle="towards azimuth 90 (m)", font_size=20, use_2d=True,
                  location="outer", fmt="%.0f", grid=False)
    p.view_xy()
    p.enable_parallel_projection()
    img = _save(p, path)
    return img, {"stations": int(len(stations)), "rays": [int(rays.min()), int(rays.max())]}


def residual_vectors(path, residuals: pd.DataFrame, obs: pd.DataFrame, stations: pd.DataFrame, factor: float):
    """Image-plane residual vectors (exaggerated) of up to 12 stations, on their plate formats."""
    import pyvista as pv

    res = residuals.assign(x=obs["x"].to_numpy(), y=obs["y"].to_numpy())
    counts = res[~res["outlier"]].groupby("station").size().sort_values(ascending=False)
    chosen = list(counts.index[:12])
    rows = 3 if len(chosen) > 8 else 2
    cols = int(np.ceil(len(chosen) / rows))
    p = _plotter(shape=(rows, cols), size=(WIDTH, 330 * rows))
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
    img = _save(p, path)
    return img, {"stations": chosen, "factor": factor}


def histograms(path, residuals: pd.DataFrame, dev: pd.DataFrame):
    """Normalised residuals with the expected (Rayleigh) curve; deviations with the normal curve of their sigma."""
    p = _plotter(shape=(1, 2), size=(WIDTH, 560))
    w = residuals.loc[~residuals["outlier"], "w"].to_numpy(float)
    w = w[np.isfinite(w)]
    edges = np.linspace(0, max(4.5, np.ceil(w.max() * 2) / 2), 37)
    counts, _ = np.histogram(w, edges)
    mid = 0.5 * (edges[1:] + edges[:-1])
    width = edges[1] - edges[0]
    ch = _chart(p, 0, 0, "normalised image residuals (accepted observations)", "w = sqrt(T) / sigma0 (per image point)",
                "observations")
    ch.bar(mid, counts, color="steelblue")
    t = np.linspace(0, edges[-1], 200)
    ch.line(t, len(w) * width * t * np.exp(-t * t / 2), color="red", width=2)  # chi with 2 dof (Rayleigh)
    d = dev.loc[~dev["excluded"], "deviation_mm"].to_numpy()
    sig = float(np.sqrt(np.mean(dev.loc[~dev["excluded"], "sigma_deviation_mm"] ** 2)))
    lim = max(np.abs(d).max(), 3 * sig)
    e2 = np.linspace(-lim, lim, 41)
    c2, _ = np.histogram(d, e2)
    m2 = 0.5 * (e2[1:] + e2[:-1])
    ch2 = _chart(p, 0, 1, "deviations from the best fit", "deviation (mm, outward positive)", "targets")
    ch2.bar(m2, c2, color="darkorange")
    tt = np.linspace(-lim, lim, 200)
    ch2.line(tt, len(d) * (e2[1] - e2[0]) * np.exp(-0.5 * (tt / sig) ** 2) / (sig * np.sqrt(2 * np.pi)),
             color="black", width=2)
    img = _save(p, path)
    return img, {"w": [float(w.min()), float(w.max())], "deviation_mm": [float(d.min()), float(d.max())]}


# ---------------------------------------------------------------------------------------------


def summary_stats(inputs: dict) -> dict:
    """Every number of the report, from the stage outputs (the report prints these and nothing else)."""
    dev, shape, cal = inputs["deviations"], inputs["shape"], inputs["calibrate"]
    used = dev[~dev["excluded"]]
    d = used["deviation_mm"].to_numpy()
    i_out, i_in = int(np.argmax(dev["deviation_mm"].where(~dev["excluded"], -np.inf))), \
        int(np.argmin(dev["deviation_mm"].where(~dev["excluded"], np.inf)))

    def where(i):
        row = dev.iloc[i]
        return {"point": str(row["point"]), "deviation_mm": float(row["deviation_mm"]),
                "sigma_mm": float(row["sigma_deviation_mm"]), "azimuth_deg": float(row["azimuth_deg"]),
                "height_m": float(row["height_m"]),
                "height_above_base_m": None if pd.isna(row["height_above_base_m"]) else float(row["height_above_base_m"])}

    design = dev["design_deviation_mm"].astype(float)
    has_design = bool(design.notna().any())
    against = design if has_design else dev["deviation_mm"]
    beyond = int(dev["exceeds_tolerance"].sum())
    tol = float(shape["tolerance_mm"])
    sigma_rms = float(np.sqrt(np.mean(used["sigma_deviation_mm"] ** 2)))
    verdict = ("within tolerance: every target is within {:.0f} mm of the {}".format(
        tol, "design" if has_design else "best-fit surface") if beyond == 0 else
        "{} of {} targets ({:.1f} %) are beyond the {:.0f} mm tolerance: see the maps".format(
            beyond, len(dev), 100.0 * beyond / len(dev), tol))
    accuracy_goal = 0.2 * tol
    stats = {
        "largest_outward": where(i_out), "largest_inward": where(i_in),
        "rms_deviation_mm": float(np.sqrt(np.mean(d ** 2))), "sigma_deviation_rms_mm": sigma_rms,
        "mean_deviation_mm": float(d.mean()), "sd_deviation_mm": float(d.std(ddof=1)),
        "percentiles_mm": {str(q): float(np.percentile(d, q)) for q in (1, 5, 25, 50, 75, 95, 99)},
        "design_rms_mm": float(np.sqrt(np.nanmean(design ** 2))) if has_design else None,
        "design_max_mm": float(design.abs().max()) if has_design else None,
        "targets": int(len(dev)), "targets_used": int(len(used)), "beyond_tolerance": beyond,
        "beyond_tolerance_share": beyond / len(dev), "tolerance_mm": tol, "tolerance_source": shape["tolerance_source"],
        "tolerance_against": shape["tolerance_against"], "verdict": verdict,
        "accuracy_goal_mm": accuracy_goal, "accuracy_met": sigma_rms <= accuracy_goal,
        "sigma0": cal["sigma0"], "iterations": cal["iterations"], "rms_residual_um": cal["rms_residual_um"],
        "redundancy": cal["redundancy"], "observations": cal["observations"],
        "observations_rejected": cal["observations_rejected"], "points": cal["points"], "stations": cal["stations"],
        "point_sigma_mean_mm": cal["point_sigma_mean_mm"], "point_sigma_max_mm": cal["point_sigma_max_mm"],
        "by_zone": {},
    }
    z = used["height_m"].to_numpy()
    zones = {"lower shell": z < -THROAT_ZONE_M, "throat zone": np.abs(z) <= THROAT_ZONE_M, "upper shell": z > THROAT_ZONE_M}
    for name, m in zones.items():
        if m.any():
            stats["by_zone"][name] = {"targets": int(m.sum()), "rms_mm": float(np.sqrt(np.mean(d[m] ** 2))),
                                      "min_mm": float(d[m].min()), "max_mm": float(d[m].max())}
    # eight sectors of 45 deg centred on azimuth 0, 45, ... (every target, excluded ones counted apart)
    sector = np.round(dev["azimuth_deg"].to_numpy() / 45.0).astype(int) % 8
    stats["by_sector"] = []
    for k in range(8):
        m = (sector == k) & ~dev["excluded"].to_numpy()
        if m.any():
            dk = dev["deviation_mm"].to_numpy()[m]
            stats["by_sector"].append({"centre_deg": 45 * k, "targets": int(m.sum()),
                                       "rms_mm": float(np.sqrt(np.mean(dk ** 2))), "min_mm": float(dk.min()),
                                       "max_mm": float(dk.max()),
                                       "beyond_tolerance": int(dev["exceeds_tolerance"].to_numpy()[m].sum())})
    return stats


def run(inputs: dict, folder: Path) -> dict:
    """Render every figure into ``folder``; returns figures.json and stats.json records."""
    start = time.perf_counter()
    dev, shape, config = inputs["deviations"], inputs["shape"], inputs["config"]
    folder = Path(folder)
    used = ~dev["excluded"].to_numpy()
    grid = deviation_grid(dev["azimuth_deg"].to_numpy()[used], dev["height_m"].to_numpy()[used],
                          dev["deviation_mm"].to_numpy()[used])
    reference, sense = shape["azimuth_reference"], shape["azimuth_sense"]
    tol = float(shape["tolerance_mm"])
    figures = []

    def add(name, title, caption, result):
        img, rng = result
        figures.append({"number": len(figures) + 1, "file": name, "title": title, "caption": caption,
                        "range": rng, "pixels": [int(img.shape[1]), int(img.shape[0])],
                        "ink_share": float(np.mean(np.any(img < 245, axis=2)))})

    add("map_best_fit.png", "Unrolled deviation map, best-fit hyperboloid",
        f"Signed normal deviation from the best-fitting hyperboloid (outward positive), developed "
        f"cylindrically: azimuth against height along the axis from the throat. Linear interpolation on the "
        f"Delaunay triangulation of the targets (periodic in azimuth), nothing painted beyond the targets; "
        f"contours every {CONTOUR_MM:.0f} mm; black dots: targets; yellow: beyond the {tol:.0f} mm tolerance. "
        f"Azimuth 0 = {reference}, increasing {sense}.",
        unrolled_map(folder / "map_best_fit.png", dev, "deviation_mm", "deviation from best fit", tol, reference,
                     sense, grid))
    add("network.png", "The photogrammetric network",
        "Plan view in the tower frame: camera sites (red) with the viewing direction of every plate, targets "
        "coloured by the number of photographs that measure them.",
        network_plan(folder / "network.png", inputs["stations"], inputs["points"], dev, shape))
    res = inputs["residuals"]
    scale_mm = float(np.nanmax(np.abs(inputs["observations"][["x", "y"]].to_numpy())))
    vmax = float(np.nanpercentile(np.hypot(res["vx"], res["vy"]), 99))
    rfactor = float(np.round(0.12 * scale_mm / max(vmax, 1e-9), -1) or 100.0)
    add("residuals.png", "Image residuals",
        f"Residual vectors on the plates of the 12 stations with the most points, magnified {rfactor:g} times; "
        f"red: observations rejected by the blunder test.",
        residual_vectors(folder / "residuals.png", res, inputs["observations"], inputs["stations"], rfactor))
    add("histograms.png", "Distributions",
        "Left: normalised residuals of the accepted image points (sqrt of the test statistic over sigma0) with the "
        "expected chi distribution with 2 degrees of freedom (red). Right: deviations from the best fit with the "
        "normal curve of their RMS sigma (black): wider means real deformation beyond the noise.",
        histograms(folder / "histograms.png", res, dev))
    design_col = dev["design_deviation_mm"].astype(float)
    if design_col.notna().any():
        dgrid = deviation_grid(dev["azimuth_deg"].to_numpy()[used], dev["height_m"].to_numpy()[used],
                               design_col.to_numpy()[used])
        d2 = dev.assign(design_deviation_mm=design_col)
        add("map_design.png", "Unrolled deviation map, design shape",
            f"Deviation from the design shape ({config['design']['shape']}, throat on the fitted throat centre, axis "
            f"on the fitted axis), along the design normal, outward positive; otherwise as Figure 1.",
            unrolled_map(folder / "map_design.png", d2, "design_deviation_mm", "deviation from design", tol,
                         reference, sense, dgrid))
    add("shell_views.png", "The shell coloured by its deviation",
        "The fitted surface coloured by the interpolated deviation from the best fit (the field of Figure 1), "
        "seen horizontally from four azimuths; grey where no targets are.",
        shell_views(folder / "shell_views.png", dev, shape, grid))
    design_radius = None
    if config["design"].get("shape") is not None:
        from . import fit as fit_stage

        table = None
        if config["design"]["shape"] == "meridian-table":
            table = inputs.get("design_table")

        def design_radius(z):
            return fit_stage.design_radius(config["design"], table, np.asarray(z, float))[0]

    factor = float(np.round(max(1.0, 2.0 / max(np.abs(dev["radial_deviation_mm"]).max() / 1e3, 1e-6)), -1) or 10.0)
    add("meridians.png", "Meridian sections",
        f"Radius against height at 8 azimuths: best fit (grey), design (green, dashed), and the targets within "
        f"5 deg of the azimuth at the best-fit radius plus their radial deviation magnified {factor:g} times (red).",
        meridian_sections(folder / "meridians.png", dev, shape, design_radius, factor))
    z = dev["height_m"].to_numpy()
    zmin, zmax = float(z.min()), float(z.max())
    # the base, the quarter heights of the shell, the throat, the top (a quarter height within 3 m of the
    # throat is the throat)
    heights = {"base": zmin + 1.0}
    for name, q in (("1/4 height", 0.25), ("1/2 height", 0.5), ("3/4 height", 0.75)):
        zq = zmin + q * (zmax - zmin)
        if abs(zq) > 3.0:
            heights[name] = zq
    heights |= {"throat": 0.0, "top": zmax - 1.0}
    heights = dict(sorted(heights.items(), key=lambda kv: kv[1]))
    add("rings.png", "Ring sections",
        f"Horizontal sections at the base, the quarter heights, the throat and the top (heights from the "
        f"throat): best-fit circle (grey), design (green, dashed), "
        f"targets within 2 m of the height at the best-fit radius plus their radial deviation magnified "
        f"{factor:g} times (red). Plan view, azimuth 0 along +x, increasing {sense}.",
        ring_sections(folder / "rings.png", dev, shape, heights, design_radius, factor))
    stats = summary_stats(inputs) | {"time_s": time.perf_counter() - start}
    ga, gh, G = grid
    grid_frame = pd.DataFrame(G, index=pd.Index(gh, name="height_m"), columns=[f"{a:g}" for a in ga])
    return {"figures": figures, "stats": stats, "grid": grid_frame}


def main(project_dir: Path, build_dir: Path) -> dict:
    inputs = read_inputs(build_dir)
    if inputs["config"]["design"].get("shape") == "meridian-table":
        from . import fit as fit_stage

        inputs["design_table"] = read_meridian_table(Path(project_dir) / inputs["config"]["design"]["meridian_table"])
    record = provenance(STAGE, inputs["inputs"])
    with StageOutputs(Path(build_dir) / STAGE, record, last="figures.json") as files:
        out = run(inputs, files.scratch)
        for fig in out["figures"]:
            files.adopt(fig["file"])
        out["grid"].to_csv(files.path("deviation_grid.csv"), float_format="%.2f", na_rep="")
        files.json("stats.json", out["stats"] | {"provenance": record})
        files.json("figures.json", {"figures": out["figures"], "provenance": record})
    log.info("render: %d figures in %.1f s", len(out["figures"]), out["stats"]["time_s"])
    return out
