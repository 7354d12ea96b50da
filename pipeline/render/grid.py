"""The gridded deviation field: azimuth x height, the interpolation the maps and the shell views show.

The field between targets is interpolated linearly on the Delaunay triangulation of the targets in
(azimuth, height), with the targets repeated at azimuth -/+ 360 so that the map has no seam at
0/360; outside the triangulation (beyond the targets' extent) it is NaN.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import scipy.interpolate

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


def used_grid(dev: pd.DataFrame, column: str):
    """:func:`deviation_grid` of ``column`` (mm) over the targets used by the fit (not ``excluded``)."""
    used = ~dev["excluded"].to_numpy()
    return deviation_grid(dev["azimuth_deg"].to_numpy()[used], dev["height_m"].to_numpy()[used],
                          dev[column].astype(float).to_numpy()[used])


def grid_table(grid) -> pd.DataFrame:
    """The grid as a table: one row per height (index ``height_m``), one column per azimuth (``"0"`` ... ``"360"``)."""
    ga, gh, G = grid
    return pd.DataFrame(G, index=pd.Index(gh, name="height_m"), columns=[f"{a:g}" for a in ga])
