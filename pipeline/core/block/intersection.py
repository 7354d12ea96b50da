"""Forward intersection of targets from oriented photographs, and the rough sigma of an intersected point.

Used where the block's points are needed without an adjustment: the checks of the distances and the control
before and in round 1 (:mod:`pipeline.core.block.consistency`), and the calibrate stage's targets that the
triangulation left out.
"""

from __future__ import annotations

import numpy as np

from . import dlt
from ..camera import geometry


def station_centres(a_mm: np.ndarray) -> np.ndarray:
    """(m, 3) projection centres of DLT parameters (m, 11; mm / m), m."""
    return np.stack([geometry.physical_from_dlt(row)["centre"] for row in a_mm])


def ray_equations(block, a: np.ndarray, rows: np.ndarray):
    """The linear equations in X, Y, Z of the observations ``rows`` (eq. 2.2 multiplied out): each ray gives
    ``(a1 - x a9) X + (a2 - x a10) Y + (a3 - x a11) Z = x - a4`` and the same in y.  Returns the (2k, 3)
    coefficients (all x rows, then all y rows) and the (2k,) right-hand sides."""
    A = a[block.obs.station_index[rows]]
    x, y = block.obs.xy[rows, 0], block.obs.xy[rows, 1]
    eq = np.concatenate([A[:, 0:3] - x[:, None] * A[:, 8:11], A[:, 4:7] - y[:, None] * A[:, 8:11]])
    return eq, np.concatenate([x - A[:, 3], y - A[:, 7]])


def intersect(block, a: np.ndarray, wanted: np.ndarray, max_condition: float = 1e8) -> np.ndarray:
    """Linear forward intersection (eq. 2.2 multiplied out) of the points ``wanted``; NaN where not possible.

    The 3x3 normal equations of every point's rays (:func:`ray_equations`) are summed and solved at once.  Rays meeting at less than
    :data:`pipeline.core.camera.geometry.MIN_RAY_ANGLE` (one camera site) do not intersect.

    Parameters
    ----------
    a : (m, 11) DLT parameters, mm / m; wanted : point indices

    Returns
    -------
    (n_points, 3) ndarray, m (NaN for points not wanted or not intersectable)
    """
    n_points = len(block.point_ids)
    sel = np.isin(block.obs.point_index, wanted)
    s_idx, p_idx = block.obs.station_index[sel], block.obs.point_index[sel]
    rows, rhs = ray_equations(block, a, np.flatnonzero(sel))
    pts = np.concatenate([p_idx, p_idx])
    N = np.zeros((n_points, 3, 3))
    b = np.zeros((n_points, 3))
    np.add.at(N, pts, rows[:, :, None] * rows[:, None, :])
    np.add.at(b, pts, rows * rhs[:, None])
    rays = np.bincount(p_idx, minlength=n_points)
    X = np.full((n_points, 3), np.nan)
    ok = rays >= 2
    ok[ok] = np.linalg.cond(N[ok]) < max_condition
    X[ok] = np.linalg.solve(N[ok], b[ok][:, :, None])[:, :, 0]
    centres = station_centres(a)
    X[geometry.ray_spread(X, centres, s_idx, p_idx, n_points) < geometry.MIN_RAY_ANGLE / 2] = np.nan
    return X


def intersection_sigma(block, a_mm: np.ndarray, X: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(n_points,) rough sigma (m) of an intersected point: its rays' largest image sigma at its distance."""
    centres = station_centres(a_mm)
    out = np.zeros(len(block.point_ids))
    sel = np.isin(block.obs.point_index, points)
    s_idx, p_idx = block.obs.station_index[sel], block.obs.point_index[sel]
    rng = np.linalg.norm(X[p_idx] - centres[s_idx], axis=1)
    per_ray = block.obs.sigma[sel, 0] / block.interior[s_idx, 0] * rng
    np.maximum.at(out, p_idx, np.nan_to_num(per_ray))
    return out


def leave_one_out(block, a_mm: np.ndarray, rows: np.ndarray) -> tuple[int, float, float]:
    """The ray among ``rows`` (one target's observations, three or more) whose leaving out makes the others
    agree best: the target re-intersected from the others with the orientations held (linear, as
    :func:`intersect`).  Returns that row, its miss from the re-intersection and the others' largest miss,
    both in mm on the image.  Used for a few targets at a time (the gross errors before round 1)."""
    obs = block.obs
    A = a_mm[obs.station_index[rows]]
    eq, rhs = ray_equations(block, a_mm, rows)
    ray = np.tile(np.arange(len(rows)), 2)
    best = (int(rows[0]), np.nan, np.inf)
    for k in range(len(rows)):
        keep = ray != k
        try:
            X = np.linalg.solve(eq[keep].T @ eq[keep], eq[keep].T @ rhs[keep])
        except np.linalg.LinAlgError:
            continue
        xy, _ = dlt.project(A, np.tile(X, (len(rows), 1)))
        miss = np.linalg.norm(xy - obs.xy[rows], axis=1)
        others = float(np.max(np.delete(miss, k)))
        if others < best[2]:
            best = (int(rows[k]), float(miss[k]), others)
    return best
