"""The deviation field w(azimuth, height) at any points on or near the shell: an FE model's nodes, and the
nodes of the maps' grid (:func:`pipeline.render.grid.deviation_grid`), one field for both.

Linear on the Delaunay triangulation of the targets in the unrolled (azimuth, height) plane, the targets repeated
at azimuth -/+ 360 (within :data:`PERIODIC_BAND_DEG` of the seam) so that 0 and 360 are the same field; nothing
beyond the triangulation.  Each point is located in its triangle by bucketing the points into cells and testing every triangle against the points of the cells
its bounding box covers (:func:`locate`; scipy's ``Delaunay.find_simplex`` spends 15-20 s building its
barycentric transforms for the 270 000 triangles of 100 000 targets, this about a second).

The Cartesian tower frame (:func:`tower_rotation`): origin at the throat centre X0, z up the fitted
axis, x towards azimuth 0, ``y = z x x`` (right-handed; with clockwise azimuths, the default, azimuth 90
lies along -y).  ``P = R (X - X0)`` maps the object frame into it.

Arrays in, arrays out: lengths in m, azimuths in degrees, deviations in whatever unit they come in (mm).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.spatial

from . import hyperboloid as hb

PERIODIC_BAND_DEG = 60.0  # targets repeated within this of 0 and 360 (as the maps' grid)
EPS = 1e-10  # a point on a triangle's edge, within this in barycentric coordinates, is inside it
GAP_FACTOR = 1.5  # a point farther than this many target spacings from every target is in a gap (as the maps)
CHUNK = 2_000_000  # (triangle, point) pairs tested at a time
LOO_SAMPLE = 2000  # targets left out one at a time for the interpolation error (a seeded sample above this)


def tower_rotation(axis: np.ndarray, zero_direction: np.ndarray) -> np.ndarray:
    """The rotation from the object frame to the Cartesian tower frame.

    Parameters
    ----------
    axis : (3,) ndarray, unit, object frame: the fitted axis towards the top (``shape.json``
        ``axis_direction``)
    zero_direction : (3,) ndarray, unit, object frame, perpendicular to the axis: azimuth 0
        (``azimuth_zero_direction``)

    Returns
    -------
    R : (3, 3) ndarray, rows the tower frame's x (azimuth 0), y (``z x x``) and z (the axis) in the
        object frame: ``P = R (X - X0)``
    """
    z = np.asarray(axis, float) / np.linalg.norm(axis)
    x = np.asarray(zero_direction, float) - (np.asarray(zero_direction, float) @ z) * z
    x /= np.linalg.norm(x)
    return np.vstack([x, np.cross(z, x), z])


def to_tower(X: np.ndarray, origin: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Object frame (n, 3) m to the tower frame (n, 3) m: ``R (X - origin)``."""
    return (np.asarray(X, float) - np.asarray(origin, float)) @ R.T


def cylindrical(P: np.ndarray, clockwise: bool):
    """Azimuth, height and distance from the axis of points in the Cartesian tower frame.

    Parameters
    ----------
    P : (n, 3) ndarray, m, tower frame
    clockwise : bool, azimuth increasing clockwise seen from above (from +z): then azimuth = -atan2(y, x)

    Returns
    -------
    azimuth : (n,) ndarray, deg in [0, 360); height : (n,) ndarray, m from the throat; rho : (n,) ndarray, m
    """
    P = np.asarray(P, float)
    ang = np.degrees(np.arctan2(P[:, 1], P[:, 0]))
    return np.mod(-ang if clockwise else ang, 360.0), P[:, 2].copy(), np.hypot(P[:, 0], P[:, 1])


def surface_offset(rho: np.ndarray, height: np.ndarray, r: float, c: float) -> np.ndarray:
    """Signed orthogonal distance (n,), m, of points from the hyperboloid (eq. 4.6), outward positive.

    ``rho``, ``height`` (n,) m as :func:`cylindrical`; ``r``, ``c`` m the fitted throat radius and semi-axis.
    """
    return hb.orthogonal_distance(np.asarray(rho, float), np.asarray(height, float), r, c)[0]


def outward_normal(P: np.ndarray, r: float, c: float) -> np.ndarray:
    """Outward unit normal (n, 3) of the best-fit hyperboloid, tower frame, at each point's azimuth and height.

    On the meridian ``R(z) = r sqrt(1 + z^2/c^2)`` the slope is ``dR/dz = r^2 z / (c^2 R)``; the normal at
    azimuth phi (``atan2(y, x)``) is ``(cos phi, sin phi, -dR/dz) / sqrt(1 + (dR/dz)^2)``.
    """
    P = np.asarray(P, float)
    phi = np.arctan2(P[:, 1], P[:, 0])
    R = hb.radius_at(P[:, 2], r, c)
    slope = r * r * P[:, 2] / (c * c * R)
    norm = np.sqrt(1.0 + slope ** 2)
    return np.column_stack([np.cos(phi) / norm, np.sin(phi) / norm, -slope / norm])


@dataclass(frozen=True)
class PeriodicTriangulation:
    """The Delaunay triangulation of targets in (azimuth, height), repeated at -/+ 360 deg.

    Attributes
    ----------
    points : (m, 2) ndarray, (deg, m): the repeated targets within :data:`PERIODIC_BAND_DEG` of the seam
    source : (m,) int ndarray, the target each point repeats
    copy : (m,) int ndarray, -1, 0, +1: the copy (azimuth - 360, as given, + 360)
    simplices : (k, 3) int ndarray, into ``points``
    delaunay : :class:`scipy.spatial.Delaunay`
    """

    points: np.ndarray
    source: np.ndarray
    copy: np.ndarray
    simplices: np.ndarray
    delaunay: object


def periodic_triangulation(azimuth: np.ndarray, height: np.ndarray) -> PeriodicTriangulation:
    """The triangulation the field is interpolated on; ``azimuth`` (n,) deg 0-360, ``height`` (n,) m."""
    n = len(azimuth)
    az = np.concatenate([azimuth - 360.0, azimuth, azimuth + 360.0])
    h = np.concatenate([height, height, height])
    keep = (az > -PERIODIC_BAND_DEG) & (az < 360.0 + PERIODIC_BAND_DEG)
    source = np.tile(np.arange(n), 3)[keep]
    copy = np.repeat([-1, 0, 1], n)[keep]
    points = np.column_stack([az[keep], h[keep]])
    tri = scipy.spatial.Delaunay(points)
    return PeriodicTriangulation(points, source, copy, tri.simplices, tri)


def surface_triangles(tri: PeriodicTriangulation) -> np.ndarray:
    """Each triangle of the closed surface once: (k', 3) target indices, the triangles whose centroid
    lies in azimuth [0, 360) (a triangle across the seam joins the targets on both sides)."""
    centroid = tri.points[tri.simplices, 0].mean(axis=1)
    one = (centroid >= 0.0) & (centroid < 360.0)
    return tri.source[tri.simplices[one]]


def _bary(P: np.ndarray, qx: np.ndarray, qy: np.ndarray, t: np.ndarray, det: np.ndarray):
    """Barycentric coordinates (3, p) of the points (qx, qy) in the triangles ``t`` of ``P`` (k, 3, 2)."""
    x0, y0, x1, y1, x2, y2 = P[t, 0, 0], P[t, 0, 1], P[t, 1, 0], P[t, 1, 1], P[t, 2, 0], P[t, 2, 1]
    l0 = ((y1 - y2) * (qx - x2) + (x2 - x1) * (qy - y2)) / det[t]
    l1 = ((y2 - y0) * (qx - x2) + (x0 - x2) * (qy - y2)) / det[t]
    return np.vstack([l0, l1, 1.0 - l0 - l1])


def _cells(P: np.ndarray, qx: np.ndarray, qy: np.ndarray):
    """The bucket grid over the query points: origin, cell size, shape, and each point's cell."""
    size = np.array([np.median(np.ptp(P[:, :, 0], axis=1)), np.median(np.ptp(P[:, :, 1], axis=1))])
    size = np.maximum(size, 1e-9)
    lo = np.array([qx.min(), qy.min()])
    span = np.array([qx.max(), qy.max()]) - lo
    while np.prod(np.floor(span / size) + 1) > 4 * (len(qx) + len(P)):  # not more cells than work
        size *= 2.0
    shape = (np.floor(span / size) + 1).astype(np.int64)
    ix = np.minimum(((qx - lo[0]) / size[0]).astype(np.int64), shape[0] - 1)
    iy = np.minimum(((qy - lo[1]) / size[1]).astype(np.int64), shape[1] - 1)
    return lo, size, shape, iy * shape[0] + ix


def locate(tri: PeriodicTriangulation, qx: np.ndarray, qy: np.ndarray):
    """The triangle holding each query point and its barycentric coordinates.

    Parameters
    ----------
    tri : :class:`PeriodicTriangulation`
    qx, qy : (q,) ndarrays, deg and m: azimuth (0-360) and height of the points

    Returns
    -------
    simplex : (q,) int ndarray, into ``tri.simplices``, -1 outside every triangle
    weights : (q, 3) ndarray, barycentric coordinates (NaN outside)
    """
    q = len(qx)
    simplex, weights = np.full(q, -1, np.int64), np.full((q, 3), np.nan)
    if q == 0 or len(tri.simplices) == 0:
        return simplex, weights
    P = tri.points[tri.simplices]  # (k, 3, 2)
    det = (P[:, 1, 1] - P[:, 2, 1]) * (P[:, 0, 0] - P[:, 2, 0]) + (P[:, 2, 0] - P[:, 1, 0]) * (P[:, 0, 1] - P[:, 2, 1])
    ok = np.abs(det) > 1e-12 * np.maximum(np.ptp(P[:, :, 0], axis=1) * np.ptp(P[:, :, 1], axis=1), 1e-300)
    lo, size, shape, cell = _cells(P, qx, qy)
    order = np.argsort(cell, kind="stable")
    start = np.searchsorted(cell[order], np.arange(shape[0] * shape[1] + 1))
    counts = np.diff(start).reshape(shape[1], shape[0])
    area = np.zeros((shape[1] + 1, shape[0] + 1), np.int64)  # summed-area table of the points per cell
    area[1:, 1:] = counts.cumsum(0).cumsum(1)
    i_lo = np.clip(np.floor((P[:, :, 0].min(1) - lo[0]) / size[0]), 0, shape[0]).astype(np.int64)
    i_hi = np.clip(np.floor((P[:, :, 0].max(1) - lo[0]) / size[0]), -1, shape[0] - 1).astype(np.int64)
    j_lo = np.clip(np.floor((P[:, :, 1].min(1) - lo[1]) / size[1]), 0, shape[1]).astype(np.int64)
    j_hi = np.clip(np.floor((P[:, :, 1].max(1) - lo[1]) / size[1]), -1, shape[1] - 1).astype(np.int64)
    empty = ~ok | (i_hi < i_lo) | (j_hi < j_lo)
    i_hi, j_hi = np.where(empty, i_lo - 1, i_hi), np.where(empty, j_lo - 1, j_hi)
    box = area[j_hi + 1, i_hi + 1] - area[j_lo, i_hi + 1] - area[j_hi + 1, i_lo] + area[j_lo, i_lo]
    pairs = np.where(empty, 0, box)  # (triangle, point) pairs per triangle
    ends = np.searchsorted(np.cumsum(pairs), np.arange(CHUNK, pairs.sum() + CHUNK, CHUNK), side="right")
    first = 0
    for last in np.unique(np.r_[np.maximum(ends, 1), len(pairs)]):
        if last > first:
            _locate_chunk(np.arange(first, last), (i_lo, i_hi, j_lo, j_hi), shape, start, order, P, det,
                          qx, qy, simplex, weights)
        first = max(first, last)
    return simplex, weights


def _locate_chunk(tris, box, shape, start, order, P, det, qx, qy, simplex, weights):
    """:func:`locate` for the triangles ``tris``: their (triangle, cell) pairs, then (triangle, point)."""
    i_lo, i_hi, j_lo, j_hi = (b[tris] for b in box)
    nx, ny = np.maximum(i_hi - i_lo + 1, 0), np.maximum(j_hi - j_lo + 1, 0)
    nc = nx * ny
    t = np.repeat(tris, nc)
    k = np.arange(len(t)) - np.repeat(np.cumsum(nc) - nc, nc)
    rep = np.repeat(np.arange(len(tris)), nc)
    c = (j_lo[rep] + k // nx[rep]) * shape[0] + i_lo[rep] + k % nx[rep]
    n_pts = start[c + 1] - start[c]
    t2 = np.repeat(t, n_pts)
    offset = np.arange(len(t2)) - np.repeat(np.cumsum(n_pts) - n_pts, n_pts)
    pts = order[np.repeat(start[c], n_pts) + offset]
    lam = _bary(P, qx[pts], qy[pts], t2, det)
    inside = (lam >= -EPS).all(axis=0)
    simplex[pts[inside]] = t2[inside]
    weights[pts[inside]] = lam[:, inside].T


def interpolate(tri: PeriodicTriangulation, values: np.ndarray, sigma: np.ndarray, azimuth: np.ndarray,
                height: np.ndarray):
    """The linear interpolation of the targets' values and the sigma it carries.

    sigma at a point: ``sum_i |l_i| sigma_i`` over its triangle's targets (l the barycentric weights),
    the standard deviation of the interpolated value when the three targets' errors are fully
    correlated, the largest for any correlation (Cauchy-Schwarz): neighbouring targets share the shape
    parameters' and the network's errors, so the uncorrelated ``sqrt(sum l_i^2 sigma_i^2)`` (up to
    1/sqrt(3) of it, at a centroid) would be optimistic.  At a target it is that target's sigma.

    Parameters
    ----------
    tri : :class:`PeriodicTriangulation` of the targets
    values : (n, k) ndarray, per target, any unit (NaN allowed: it spreads to the points of its triangles)
    sigma : (n,) ndarray, same unit, the targets' sigmas
    azimuth, height : (q,) ndarrays, deg (0-360) and m, the points

    Returns
    -------
    dict: ``values`` (q, k), ``sigma`` (q,) (NaN outside the triangulation), ``simplex`` (q,) (-1 outside),
    ``targets`` (q, 3) target indices (-1 outside), ``weights`` (q, 3)
    """
    simplex, lam = locate(tri, np.asarray(azimuth, float), np.asarray(height, float))
    inside = simplex >= 0
    targets = np.full((len(simplex), 3), -1, np.int64)
    targets[inside] = tri.source[tri.simplices[simplex[inside]]]
    out = np.full((len(simplex), values.shape[1]), np.nan)
    out[inside] = np.einsum("qi,qik->qk", lam[inside], values[targets[inside]])
    s = np.full(len(simplex), np.nan)
    s[inside] = np.sum(np.abs(lam[inside]) * sigma[targets[inside]], axis=1)
    return {"values": out, "sigma": s, "simplex": simplex, "targets": targets, "weights": lam}


def developed(azimuth: np.ndarray, height: np.ndarray, r: float, c: float) -> np.ndarray:
    """(n, 2) m: the arc along the best-fit ring (``radians(azimuth) R(height)``, eq. 4.6) and the height."""
    return np.column_stack([np.radians(azimuth) * hb.radius_at(height, r, c), height])


def nearest_targets(t_az: np.ndarray, t_h: np.ndarray, q_az: np.ndarray, q_h: np.ndarray, r: float, c: float):
    """The nearest target of each point on the developed shell (periodic in azimuth), and the spacing.

    Parameters
    ----------
    t_az, t_h : (n,) ndarrays, deg and m, the targets; q_az, q_h : (q,) the points
    r, c : float, m, the best-fit hyperboloid

    Returns
    -------
    index : (q,) int ndarray, into the targets; distance : (q,) ndarray, m on the shell
    spacing : float, m, the median over the targets of the distance to their fourth nearest target
        (the larger spacing of a grid of meridians and rings), as :func:`pipeline.render.grid.coverage`
    """
    xy = developed(t_az, t_h, r, c)
    circ = 2.0 * np.pi * hb.radius_at(t_h, r, c)
    rep = np.vstack([xy - np.column_stack([circ, 0 * circ]), xy, xy + np.column_stack([circ, 0 * circ])])
    tree = scipy.spatial.cKDTree(rep)
    spacing = float(np.median(tree.query(xy, k=5)[0][:, 4])) if len(xy) > 5 else 0.0
    distance, index = tree.query(developed(q_az, q_h, r, c), k=1)
    return index % len(xy), distance, spacing


def leave_one_out(tri: PeriodicTriangulation, values: np.ndarray, sample: int = LOO_SAMPLE, seed: int = 0):
    """The linear interpolation at targets left out one at a time, against their values.

    Removing a target from a Delaunay triangulation re-triangulates only its star: the triangle that then
    holds it is one of the Delaunay triangulation of its neighbours.  So each left-out target is
    interpolated from the triangulation of its Delaunay neighbours (exact, not an approximation).
    Targets on the edge of the survey (outside their neighbours' hull) are skipped: there it would be
    extrapolation.  Above ``sample`` targets a seeded random sample of that many is used.

    Parameters
    ----------
    tri : :class:`PeriodicTriangulation`; values : (n,) ndarray (mm), per target
    sample : int, targets at most; seed : int

    Returns
    -------
    (s,) ndarray, interpolated minus measured at the interior targets of the sample
    """
    n = len(values)
    middle = np.full(n, -1, np.int64)
    middle[tri.source[tri.copy == 0]] = np.flatnonzero(tri.copy == 0)
    chosen = np.arange(n) if n <= sample else np.sort(np.random.default_rng(seed).choice(n, sample, replace=False))
    indptr, indices = tri.delaunay.vertex_neighbor_vertices
    out = []
    for i in chosen:
        v = middle[i]
        nb = indices[indptr[v]:indptr[v + 1]]
        if len(nb) < 3:
            continue
        pts = tri.points[nb]
        try:
            local = scipy.spatial.Delaunay(pts)
        except scipy.spatial.QhullError:
            continue
        s = int(local.find_simplex(tri.points[v][None, :], tol=EPS)[0])
        if s < 0:
            continue
        T = local.transform[s]
        b = T[:2] @ (tri.points[v] - T[2])
        lam = np.r_[b, 1.0 - b.sum()]
        out.append(lam @ values[tri.source[nb[local.simplices[s]]]] - values[i])
    return np.asarray(out, float)
