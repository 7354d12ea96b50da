"""The gridded deviation field: azimuth x height, the interpolation the maps and the shell views show.

The field between targets is the one deviation field of the package, :mod:`pipeline.core.shell.field`: linear on
the Delaunay triangulation of the targets in (azimuth, height), with the targets repeated at azimuth -/+ 360 so
that the map has no seam at 0/360; outside the triangulation (beyond the targets' extent) it is NaN.  Here it is
evaluated at the nodes of a regular grid (the FE export evaluates it at an FE model's nodes).

For the maps of a large survey (:mod:`pipeline.render.large`): :func:`coverage` (where the field is
interpolated across a gap in the targets) and :func:`smoothed` (the field the maps show).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import scipy.ndimage
import scipy.spatial

from ..core.shell import field as shell_field
from .frame import shell_radius

GRID_AZIMUTH_STEP = 1.0  # deg
GRID_HEIGHT_STEP = 0.5  # m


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
    grid_az = np.arange(0.0, 360.0 + 1e-9, GRID_AZIMUTH_STEP)
    lo, hi = np.floor(height.min() / GRID_HEIGHT_STEP), np.ceil(height.max() / GRID_HEIGHT_STEP)
    grid_h = np.arange(lo, hi + 1) * GRID_HEIGHT_STEP
    A, H = np.meshgrid(grid_az, grid_h)
    tri = shell_field.periodic_triangulation(np.asarray(azimuth, float), np.asarray(height, float))
    values = np.asarray(values, float)
    field = shell_field.interpolate(tri, values[:, None], np.zeros(len(values)), A.ravel(), H.ravel())["values"]
    grid = field[:, 0].reshape(A.shape)
    # 360 is azimuth 0: along the top and bottom rows the copies' triangulations may differ at the two seams
    # (the hull's slivers), and the field is one field
    grid[:, grid_az >= 360.0 - 1e-9] = grid[:, [0]]
    return grid_az, grid_h, grid


def used_grid(dev: pd.DataFrame, column: str):
    """:func:`deviation_grid` of ``column`` (mm) over the targets used by the fit (not ``excluded``)."""
    used = ~dev["excluded"].to_numpy()
    return deviation_grid(dev["azimuth_deg"].to_numpy()[used], dev["height_m"].to_numpy()[used],
                          dev[column].astype(float).to_numpy()[used])


def grid_table(grid) -> pd.DataFrame:
    """The grid as a table: one row per height (index ``height_m``), one column per azimuth (``"0"`` ... ``"360"``)."""
    ga, gh, G = grid
    return pd.DataFrame(G, index=pd.Index(gh, name="height_m"), columns=[f"{a:g}" for a in ga])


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
    circ = 2.0 * np.pi * shell_radius(shape, h)
    x = np.radians(az) * shell_radius(shape, h)
    points = np.column_stack([np.concatenate([x - circ, x, x + circ]), np.tile(h, 3)])
    tree = scipy.spatial.cKDTree(points)
    spacing = float(np.median(tree.query(np.column_stack([x, h]), k=5)[0][:, 4])) if len(x) > 5 else 0.0
    ga, gh, field = grid
    A, H = np.meshgrid(ga, gh)
    nodes = np.column_stack([(np.radians(A) * shell_radius(shape, H)).ravel(), H.ravel()])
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
    for j, r in enumerate(shell_radius(shape, gh)):
        s = sigma_m / (r * np.radians(ga[1] - ga[0]))
        value[j] = scipy.ndimage.gaussian_filter1d(value[j], s, mode="wrap", truncate=3.0)
        weight[j] = scipy.ndimage.gaussian_filter1d(weight[j], s, mode="wrap", truncate=3.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(inside, value / weight, np.nan)
    return ga, gh, np.column_stack([out, out[:, :1]])
