"""The deviation surface as a VTK unstructured grid (``render/deviation_surface.vtu``) for ParaView.

Points: every target of ``fit/deviations.parquet``, in its row order, at its measured position in the
Cartesian tower frame (m; :func:`pipeline.core.shell.field.tower_rotation`: origin at the throat centre,
Z up the fitted axis, X towards azimuth 0, Y = Z x X).  Cells: the triangles of the periodic Delaunay
triangulation in (azimuth, height) of the targets used by the fit, the triangulation the maps interpolate
on (each once, the seam at 0/360 closed), less the slivers along the survey's top and bottom edges that the
triangulation's convex hull adds (an edge longer than :data:`SLIVER_SPACINGS` target spacings: chords across the
shell in 3-D); each excluded target a vertex cell.  Point data: the columns of
``deviations.parquet`` (mm, deg, m; ``design_deviation_mm`` NaN without a design; flags as 0/1), the target
names, and ``deviation_vector_mm``: the normal deviation along the best-fit hyperboloid's outward normal (for
ParaView's Warp By Vector); field data: the frame and the units in words.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pyvista as pv

from ..core.shell import field as sf

POINT_ARRAYS = ("deviation_mm", "sigma_deviation_mm", "radial_deviation_mm", "design_deviation_mm",
                "design_radial_deviation_mm", "azimuth_deg", "height_m", "exclusion_statistic")
FLAGS = ("excluded", "exceeds_tolerance", "possibly_beyond_tolerance")
SLIVER_SPACINGS = 3.0  # a triangle with an edge longer than this many target spacings is left out (a sliver)


def deviation_surface(dev: pd.DataFrame, shape: dict) -> pv.UnstructuredGrid:
    """The targets as a triangulated surface with their deviations.

    Parameters
    ----------
    dev : DataFrame, ``fit/deviations.parquet``: ``point``, ``X``, ``Y``, ``Z`` (m, object frame),
        ``azimuth_deg``, ``height_m``, ``excluded``, the columns of :data:`POINT_ARRAYS` and :data:`FLAGS`, ``zone``
    shape : dict, ``fit/shape.json`` (``X0``, ``Y0``, ``Z0``, ``axis_direction``, ``azimuth_zero_direction``)

    Returns
    -------
    :class:`pyvista.UnstructuredGrid`, n points (the rows of ``dev``), tower frame, m
    """
    origin = np.array([shape["X0"], shape["Y0"], shape["Z0"]], float)
    R = sf.tower_rotation(np.asarray(shape["axis_direction"], float), np.asarray(shape["azimuth_zero_direction"]))
    P = sf.to_tower(dev[["X", "Y", "Z"]].to_numpy(float), origin, R)
    used = np.flatnonzero(~dev["excluded"].to_numpy(bool))
    cells = {}
    if len(used) >= 3:
        az, h = dev["azimuth_deg"].to_numpy(float)[used], dev["height_m"].to_numpy(float)[used]
        triangles = used[sf.surface_triangles(sf.periodic_triangulation(az, h))]
        spacing = sf.nearest_targets(az, h, az[:1], h[:1], float(shape["r"]), float(shape["c"]))[2]
        edges = np.linalg.norm(P[triangles] - P[np.roll(triangles, 1, axis=1)], axis=2).max(axis=1)
        cells[pv.CellType.TRIANGLE] = triangles[edges <= SLIVER_SPACINGS * spacing]
    excluded = np.flatnonzero(dev["excluded"].to_numpy(bool))
    if len(excluded):
        cells[pv.CellType.VERTEX] = excluded[:, None]
    if not cells:  # fewer than three targets in the fit, none excluded: the points alone
        cells[pv.CellType.VERTEX] = np.arange(len(P))[:, None]
    grid = pv.UnstructuredGrid(cells, P)
    for name in POINT_ARRAYS:
        if name in dev:
            grid.point_data[name] = dev[name].astype(float).to_numpy()
    for name in FLAGS:
        grid.point_data[name] = dev[name].to_numpy(bool).astype(np.int8)
    grid.point_data["zone"] = dev["zone"].to_numpy(np.int64)
    normal = sf.outward_normal(P, float(shape["r"]), float(shape["c"]))
    grid.point_data["deviation_vector_mm"] = dev["deviation_mm"].to_numpy(float)[:, None] * normal
    grid.point_data["point"] = dev["point"].to_numpy(str)
    grid.field_data["frame"] = [("Cartesian tower frame, m: origin at the fitted throat centre, Z up the fitted axis, "
                                 f"X towards azimuth 0 ({shape['azimuth_reference']}), Y = Z x X; azimuth increases "
                                 f"{shape['azimuth_sense']}")]
    grid.field_data["units"] = ["deviations and sigmas in mm (outward positive), azimuth_deg in deg, height_m in m "
                                "from the throat; flags 0/1; zone -1 outside zones of deformation"]
    grid.field_data["rotation_object_to_tower"] = R
    grid.field_data["origin_object_m"] = origin
    return grid


def write_deviation_surface(path: Path, dev: pd.DataFrame, shape: dict) -> dict:
    """Write :func:`deviation_surface` to ``path`` (XML ``.vtu``); returns its points and triangles."""
    grid = deviation_surface(dev, shape)
    grid.save(str(path), binary=True)
    triangles = int(np.sum(grid.celltypes == pv.CellType.TRIANGLE))
    return {"points": int(grid.n_points), "triangles": triangles}
