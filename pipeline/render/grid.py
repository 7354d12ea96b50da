"""The gridded deviation field: azimuth x height, the interpolation the maps and the shell views show.

The field between targets is interpolated linearly on the Delaunay triangulation of the targets in
(azimuth, height), with the targets repeated at azimuth -/+ 360 so that the map has no seam at
0/360; outside the triangulation (beyond the targets' extent) it is NaN.  Each triangle sets the nodes
inside it (:func:`_linear_on_grid`): the values of :class:`scipy.interpolate.LinearNDInterpolator`, in a
second for 100 000 targets rather than up to a minute.

For the maps of a large survey (:mod:`pipeline.render.large`): :func:`coverage` (where the field is
interpolated across a gap in the targets) and :func:`smoothed` (the field the maps show).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import scipy.ndimage
import scipy.spatial

GRID_AZIMUTH_STEP = 1.0  # deg
GRID_HEIGHT_STEP = 0.5  # m
EPS = 1e-10  # a node on a triangle's edge, within this in barycentric coordinates, is inside it
CHUNK = 2_000_000  # (triangle, node) pairs at a time


def deviation_grid(azimuth: np.ndarray, height: np.ndarray, values: np.ndarray):
    """Linear interpolation on the periodic Delaunay triangulation; NaN outside the targets' extent.

    Parameters
    ----------
    azimuth : (n,) ndarray, deg 0-360 of the targets
    height : (n,) ndarray, m along the axis from the throat
    values : (n,) ndarray, mm, the deviation at each target

    Returns
    -------
    azimuths : (na,) ndarray, deg, 0 to 360 in steps of :data:`GRID_AZIMUTH_STEP`
    heights : (nh,) ndarray, m, in steps of :data:`GRID_HEIGHT_STEP` covering the targets
    grid : (nh, na) ndarray, mm
    """
    az = np.concatenate([azimuth - 360.0, azimuth, azimuth + 360.0])
    h = np.concatenate([height, height, height])
    v = np.concatenate([values, values, values])
    keep = (az > -60) & (az < 420)
    grid_az = np.arange(0.0, 360.0 + 1e-9, GRID_AZIMUTH_STEP)
    lo, hi = np.floor(height.min() / GRID_HEIGHT_STEP), np.ceil(height.max() / GRID_HEIGHT_STEP)
    grid_h = np.arange(lo, hi + 1) * GRID_HEIGHT_STEP
    grid = _linear_on_grid(np.column_stack([az[keep], h[keep]]), v[keep], grid_az, grid_h)
    # 360 is azimuth 0: along the top and bottom rows the copies' triangulations may differ at the two seams
    # (the hull's slivers), and the field is one field
    grid[:, grid_az >= 360.0 - 1e-9] = grid[:, [0]]
    return grid_az, grid_h, grid


def _linear_on_grid(points: np.ndarray, values: np.ndarray, grid_x: np.ndarray, grid_y: np.ndarray) -> np.ndarray:
    """Linear interpolation on the Delaunay triangulation of ``points`` (n, 2) at the nodes of the grid
    ``grid_x`` (nx,) x ``grid_y`` (ny,), both evenly spaced: each triangle finds the nodes of its bounding box
    and sets those inside it from its barycentric coordinates; (ny, nx), NaN outside every triangle.

    What :class:`scipy.interpolate.LinearNDInterpolator` gives, without its point location: scipy's
    barycentric transforms cost seconds per 100 000 triangles (a minute on a loaded machine for the
    300 000 triangles of a block of 100 000 targets), this a fraction of a second.
    """
    tri = scipy.spatial.Delaunay(points)
    P, V = points[tri.simplices], values[tri.simplices]  # (m, 3, 2), (m, 3)
    (x0, y0), (x1, y1), (x2, y2) = P[:, 0].T, P[:, 1].T, P[:, 2].T
    det = (y1 - y2) * (x0 - x2) + (x2 - x1) * (y0 - y2)
    ok = np.abs(det) > 1e-12 * np.maximum(np.ptp(P[:, :, 0], axis=1) * np.ptp(P[:, :, 1], axis=1), 1e-300)
    dx, dy = grid_x[1] - grid_x[0] if len(grid_x) > 1 else 1.0, grid_y[1] - grid_y[0] if len(grid_y) > 1 else 1.0
    i_lo = np.maximum(np.ceil((P[:, :, 0].min(axis=1) - grid_x[0]) / dx - 1e-9), 0).astype(np.int64)
    i_hi = np.minimum(np.floor((P[:, :, 0].max(axis=1) - grid_x[0]) / dx + 1e-9), len(grid_x) - 1).astype(np.int64)
    j_lo = np.maximum(np.ceil((P[:, :, 1].min(axis=1) - grid_y[0]) / dy - 1e-9), 0).astype(np.int64)
    j_hi = np.minimum(np.floor((P[:, :, 1].max(axis=1) - grid_y[0]) / dy + 1e-9), len(grid_y) - 1).astype(np.int64)
    nx, ny = np.maximum(i_hi - i_lo + 1, 0), np.maximum(j_hi - j_lo + 1, 0)
    count = np.where(ok, nx * ny, 0)
    out = np.full((len(grid_y), len(grid_x)), np.nan)
    # the triangles in runs of at most CHUNK entries (triangle, node of its box): a triangle across a wide gap
    # has thousands of nodes in its box, and all of them at once could take gigabytes
    ends = np.searchsorted(np.cumsum(count), np.arange(CHUNK, count.sum() + CHUNK, CHUNK), side="right")
    start = 0
    for end in np.unique(np.r_[np.maximum(ends, 1), len(count)]):
        if end <= start:
            continue
        c = count[start:end]
        t = start + np.repeat(np.arange(len(c)), c)  # one entry per (triangle, node of its box)
        k = np.arange(len(t)) - np.repeat(np.cumsum(c) - c, c)
        i, j = i_lo[t] + k % nx[t], j_lo[t] + k // nx[t]
        qx, qy = grid_x[i], grid_y[j]
        l0 = ((y1[t] - y2[t]) * (qx - x2[t]) + (x2[t] - x1[t]) * (qy - y2[t])) / det[t]
        l1 = ((y2[t] - y0[t]) * (qx - x2[t]) + (x0[t] - x2[t]) * (qy - y2[t])) / det[t]
        l2 = 1.0 - l0 - l1
        inside = (l0 >= -EPS) & (l1 >= -EPS) & (l2 >= -EPS)
        t, i, j, l0, l1, l2 = t[inside], i[inside], j[inside], l0[inside], l1[inside], l2[inside]
        out[j, i] = l0 * V[t, 0] + l1 * V[t, 1] + l2 * V[t, 2]
        start = end
    return out


def used_grid(dev: pd.DataFrame, column: str):
    """:func:`deviation_grid` of ``column`` (mm) over the targets used by the fit (not ``excluded``)."""
    used = ~dev["excluded"].to_numpy()
    return deviation_grid(dev["azimuth_deg"].to_numpy()[used], dev["height_m"].to_numpy()[used],
                          dev[column].astype(float).to_numpy()[used])


def grid_table(grid) -> pd.DataFrame:
    """The grid as a table: one row per height (index ``height_m``), one column per azimuth (``"0"`` ... ``"360"``)."""
    ga, gh, G = grid
    return pd.DataFrame(G, index=pd.Index(gh, name="height_m"), columns=[f"{a:g}" for a in ga])


def _shell_radius(shape: dict, z):
    """Radius (m) of the best-fit hyperboloid at heights ``z`` (m from the throat), eq. 4.6."""
    return shape["r"] * np.sqrt(1.0 + (np.asarray(z, float) / shape["c"]) ** 2)


GAP_FACTOR = 1.5  # a node of the grid is in a gap beyond this many target spacings from the nearest target


def coverage(dev: pd.DataFrame, grid, shape: dict) -> dict:
    """Where the gridded field of a large survey is measured and where it is interpolated across a gap.

    Distances are on the shell, in metres: the azimuth developed on the best-fit radius at each height
    (eq. 4.6), periodic in azimuth.  The target spacing is the median over the targets used of the
    distance to their fourth nearest neighbour (on a grid of meridians and rings: the larger of the two
    spacings); a node farther than :data:`GAP_FACTOR` spacings from every target is in a gap.

    Parameters
    ----------
    dev : DataFrame, one row per target: ``azimuth_deg``, ``height_m`` (m from the throat), ``excluded``
    grid : (azimuths (na,) deg, heights (nh,) m, field (nh, na) mm), :func:`deviation_grid`
    shape : dict, ``fit/shape.json`` (``r``, ``c`` in m)

    Returns
    -------
    dict with ``gaps`` ((nh, na) bool ndarray, nodes in a gap, only where the field is painted),
    ``spacing_m`` (the target spacing), ``gap_m`` (the distance beyond which a node is in a gap),
    ``area_per_target_m2`` (the shell's area over the targets, on the development)
    """
    used = ~dev["excluded"].to_numpy(bool)
    az, h = dev["azimuth_deg"].to_numpy(float)[used], dev["height_m"].to_numpy(float)[used]
    circ = 2.0 * np.pi * _shell_radius(shape, h)
    x = np.radians(az) * _shell_radius(shape, h)
    points = np.column_stack([np.concatenate([x - circ, x, x + circ]), np.tile(h, 3)])
    tree = scipy.spatial.cKDTree(points)
    spacing = float(np.median(tree.query(np.column_stack([x, h]), k=5)[0][:, 4])) if len(x) > 5 else 0.0
    ga, gh, field = grid
    A, H = np.meshgrid(ga, gh)
    nodes = np.column_stack([(np.radians(A) * _shell_radius(shape, H)).ravel(), H.ravel()])
    nearest = tree.query(nodes, k=1)[0].reshape(A.shape)
    gap = GAP_FACTOR * spacing
    dz = np.diff(np.sort(h))
    area = float(np.sum(circ[np.argsort(h)][1:] * dz)) if len(h) > 1 else 0.0  # the developed shell's area
    return {"gaps": (nearest > gap) & np.isfinite(field), "spacing_m": spacing, "gap_m": gap,
            "area_per_target_m2": area / max(len(h), 1)}


SMOOTH_M = 0.5  # a large survey's maps: the gridded field smoothed by a Gaussian of this sigma (m on the shell)


def smoothed(grid, shape: dict, sigma_m: float = SMOOTH_M):
    """The gridded field smoothed by a Gaussian of ``sigma_m`` (m on the shell), for the maps of a large survey.

    A block of 100 000 targets has several targets per node of the grid, and their noise (a few mm, like the
    contour interval) makes the linear interpolation a speckle with a contour around every grain; smoothed
    over half a metre it shows the shape of the shell.  Normalised convolution: the Gaussian of the field
    over the Gaussian of its mask, so that the edges and the nodes beyond the targets (NaN, kept NaN) do
    not pull the values; along the height in steps of :data:`GRID_HEIGHT_STEP`, around the azimuth
    periodically in degrees of the best-fit radius at each height (eq. 4.6).

    Parameters
    ----------
    grid : (azimuths (na,) deg, 0 to 360, heights (nh,) m, field (nh, na) mm), :func:`deviation_grid`
    shape : dict, ``fit/shape.json`` (``r``, ``c`` in m)

    Returns
    -------
    the grid with the smoothed field, same shapes
    """
    ga, gh, field = grid
    inside = np.isfinite(field[:, :-1])  # 0 to 359 deg: column 360 is column 0
    value = np.where(inside, field[:, :-1], 0.0)
    weight = inside.astype(float)
    step_h = gh[1] - gh[0] if len(gh) > 1 else GRID_HEIGHT_STEP
    value = scipy.ndimage.gaussian_filter1d(value, sigma_m / step_h, axis=0, mode="constant", truncate=3.0)
    weight = scipy.ndimage.gaussian_filter1d(weight, sigma_m / step_h, axis=0, mode="constant", truncate=3.0)
    for j, r in enumerate(_shell_radius(shape, gh)):
        s = sigma_m / (r * np.radians(ga[1] - ga[0]))
        value[j] = scipy.ndimage.gaussian_filter1d(value[j], s, mode="wrap", truncate=3.0)
        weight[j] = scipy.ndimage.gaussian_filter1d(weight[j], s, mode="wrap", truncate=3.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(inside, value / weight, np.nan)
    return ga, gh, np.column_stack([out, out[:, :1]])
