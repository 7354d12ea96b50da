"""The design meridian of the shell: radius and slope at heights along the axis.

Shapes (``[design] shape``): a hyperboloid ``R(z) = rt sqrt(1 + (z / c)^2)``; two
hyperbolas (``c_lower`` below the throat, ``c_upper`` above); or a meridian table
of heights above the base and radii, interpolated linearly.  ``z`` is the height
along the fitted axis from the throat (m), as in ``fit/deviations.parquet``.
"""

from __future__ import annotations

import numpy as np

from . import hyperboloid as hb


def design_radius(design, z: np.ndarray, table_heights: np.ndarray | None = None,
                  table_radii: np.ndarray | None = None):
    """Design radius and its slope dR/dz at heights ``z``.

    Parameters
    ----------
    design : :class:`pipeline.io.settings.Design` (shape, throat_radius, c, c_lower, c_upper, throat_height)
    z : (n,) ndarray, m along the axis from the throat
    table_heights, table_radii : (k,) ndarrays, m, the meridian table (shape = "meridian-table")

    Returns
    -------
    radius, slope : (n,) ndarrays (m, m/m), or (None, None) without a design shape
    """
    z = np.asarray(z, float)
    if design.shape is None:
        return None, None
    if design.shape == "meridian-table":
        h = z + float(design.throat_height)
        H, R = np.asarray(table_heights, float), np.asarray(table_radii, float)
        radius = np.interp(h, H, R)
        slope = np.interp(h, 0.5 * (H[1:] + H[:-1]), np.diff(R) / np.diff(H))
        return radius, slope
    rt = float(design.throat_radius)
    if design.shape == "hyperboloid":
        c = np.full_like(z, float(design.c))
    else:
        c = np.where(z < 0, float(design.c_lower), float(design.c_upper))
    radius = hb.radius_at(z, rt, c)
    return radius, rt * rt * z / (c * c * radius)
