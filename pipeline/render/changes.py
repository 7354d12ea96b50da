"""The figures of the comparison with the previous epoch: the unrolled map of the displacements along the
normal (significant targets marked, the area where nothing is significant greyed) and the histogram of
the normalised displacements against their expected distribution."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pyvista as pv
import scipy.special

from .grid import deviation_grid
from .frame import base_offset
from .maps import unrolled_frame
from .plotting import WIDTH, chart, plotter, save, tolerance_scale


def significance_level(summary: dict) -> float:
    """|displacement| / sigma along the normal above which a target is drawn as significant on the map: the
    one-dimensional counterpart of the per-target test (two-sided at alpha0)."""
    return float(-scipy.special.ndtri(summary["alpha0"] / 2))  # the normal's upper quantile (no scipy.stats: 0.4 s)


def displacement_grids(disp: pd.DataFrame):
    """The gridded normal displacement (mm) and its ratio to its sigma, over azimuth x height."""
    az, h = disp["azimuth_deg"].to_numpy(float), disp["height_m"].to_numpy(float)
    ok = np.isfinite(az) & np.isfinite(h)
    d = disp["displacement_normal_mm"].to_numpy(float)[ok]
    z = d / disp["sigma_displacement_normal_mm"].to_numpy(float)[ok]
    return deviation_grid(az[ok], h[ok], d), deviation_grid(az[ok], h[ok], z)


def displacement_map(path, disp: pd.DataFrame, reference: str, sense: str, level: float, tolerance_mm: float,
                     dense: bool = False):
    """Azimuth against height, the interpolated displacement along the normal where it is significant
    (|d| / sigma above ``level``), grey elsewhere; targets as dots, the significant ones ringed.

    ``tolerance_mm``: the colour scale is the deviation maps' (:func:`pipeline.render.plotting.tolerance_scale`);
    ``dense`` (a large survey): the targets are not drawn one by one, only the significant ones.

    Returns
    -------
    img : (h, w, 3) uint8 ndarray; range : dict, what the map shows (for figures.json)
    """
    (ga, gh, D), (_, _, Z) = displacement_grids(disp)
    values = disp["displacement_normal_mm"].to_numpy(float)
    limit, step = tolerance_scale(tolerance_mm)
    yscale = 360.0 / 3.0 / max(np.ptp(gh), 1e-9)
    A, H = np.meshgrid(ga, gh)
    mesh = pv.StructuredGrid(A, H * yscale, np.zeros_like(A))
    mesh.point_data["displacement"] = D.ravel(order="F")
    mesh.point_data["ratio"] = np.abs(Z).ravel(order="F")
    mesh = mesh.threshold(value=(-1e9, 1e9), scalars="displacement")  # nothing beyond the targets
    p = plotter(size=(WIDTH, 760))
    quiet = mesh.threshold(value=(0.0, level), scalars="ratio", all_scalars=True)
    if quiet.n_cells:
        p.add_mesh(quiet, color="#d0d0d0")
    moved = mesh.threshold(value=(level, 1e9), scalars="ratio")
    bar = dict(title="displacement (mm)", n_labels=int(round(2 * limit / step)) + 1, fmt="%.0f",
               vertical=True, position_x=0.87, position_y=0.2, height=0.6, width=0.035, title_font_size=24,
               label_font_size=22)
    if moved.n_cells:
        p.add_mesh(moved, scalars="displacement", cmap="RdBu_r", clim=(-limit, limit), scalar_bar_args=bar)
    az, h = disp["azimuth_deg"].to_numpy(float), disp["height_m"].to_numpy(float)
    ok = np.isfinite(az) & np.isfinite(h)
    if not dense:
        p.add_mesh(pv.PolyData(np.column_stack([az[ok], h[ok] * yscale, np.full(ok.sum(), 0.2)])), color="black",
                   point_size=4, render_points_as_spheres=True)
    sig = ok & disp["significant"].to_numpy(bool)
    if sig.any():
        p.add_mesh(pv.PolyData(np.column_stack([az[sig], h[sig] * yscale, np.full(sig.sum(), 0.3)])),
                   color="magenta", point_size=10, render_points_as_spheres=True)
    unrolled_frame(p, gh, yscale, reference, sense, base_offset(disp))
    img = save(p, path)
    return img, {"values_mm": [float(np.nanmin(values)), float(np.nanmax(values))], "colour_limit_mm": float(limit),
                 "significance_level": level, "significant_targets": int(sig.sum())}


def normalised_histogram(path, disp: pd.DataFrame):
    """Displacement along the normal over its sigma, for the targets of the datum (stable by the test) and
    for the others, with the standard normal curve the datum targets should follow.

    Returns
    -------
    img : (h, w, 3) uint8 ndarray; range : dict
    """
    z = (disp["displacement_normal_mm"] / disp["sigma_displacement_normal_mm"]).to_numpy(float)
    datum = disp["datum"].to_numpy(bool) if "datum" in disp else np.ones(len(z), bool)
    lim = max(5.0, float(np.ceil(np.nanmax(np.abs(z)))))
    edges = np.linspace(-lim, lim, int(4 * lim) + 1)
    mid, width = 0.5 * (edges[1:] + edges[:-1]), edges[1] - edges[0]
    p = plotter(size=(WIDTH, 560))
    ch = chart(p, 0, 0, "displacement along the normal / its sigma", "d / sigma", "targets")
    c_datum, _ = np.histogram(z[datum], edges)
    c_other, _ = np.histogram(z[~datum], edges)
    ch.bar(mid, [c_datum, c_other], color=["steelblue", "darkorange"], label=["datum (stable)", "outside the datum"])
    t = np.linspace(-lim, lim, 300)
    normal_pdf = np.exp(-0.5 * t ** 2) / np.sqrt(2 * np.pi)
    ch.line(t, datum.sum() * width * normal_pdf, color="black", width=2, label="N(0, 1)")
    img = save(p, path)
    return img, {"ratio": [float(np.nanmin(z)), float(np.nanmax(z))],
                 "datum_rms": float(np.sqrt(np.mean(z[datum] ** 2)))}


HISTORY_TARGETS = 6  # the largest movers drawn in the history


def largest_movers(history: pd.DataFrame, k: int = HISTORY_TARGETS) -> list[str]:
    """The ``k`` targets that moved most (in size) since the first epoch, at the last epoch."""
    last = history[history["years"] == history["years"].max()]
    return last.assign(size=last["displacement_normal_mm"].abs()).nlargest(k, "size")["point"].astype(str).tolist()


def history_chart(path, history: pd.DataFrame, points: list[str]):
    """Movement along the normal since the first epoch against the years, with one-sigma bars, for
    ``points``.

    Returns
    -------
    img : (h, w, 3) uint8 ndarray; range : dict
    """
    colours = ["tab:red", "tab:blue", "tab:green", "tab:orange", "tab:purple", "tab:brown"]
    p = plotter(size=(WIDTH, 640))
    ch = chart(p, 0, 0, "movement along the normal since the first epoch", "years since the first epoch",
               "displacement (mm)")
    for point, colour in zip(points, colours):
        rows = history[history["point"].astype(str) == point].sort_values("years")
        t, d, s = (rows[c].to_numpy(float) for c in ("years", "displacement_normal_mm", "sigma_mm"))
        ch.line(t, d, color=colour, width=3, label=point)
        ch.scatter(t, d, color=colour, size=12, style="o")
        for ti, di, si in zip(t, d, s):
            if si > 0:
                ch.line([ti, ti], [di - si, di + si], color=colour, width=2)
    img = save(p, path)
    return img, {"targets": points, "years": [float(history["years"].min()), float(history["years"].max())]}
