"""Automatic initial values for a block: no station positions and no control needed.

From the nominal interior orientation of each camera:

1. the relative orientation of a well-conditioned pair of stations: the
   essential matrix from normalised image coordinates (eight-point algorithm
   inside RANSAC), the one of its four decompositions that puts the points in
   front of both cameras, and the triangulation of their common points;
2. every further station by resection on the points already known (linear DLT
   on six or more points inside RANSAC, the pose refined by Gauss-Newton), in
   the order of most known points first, each followed by the triangulation of
   the points that now have two well-intersecting rays;
3. scale from the known distances, or the frame of the control points (a
   similarity) when at least three are given.

Internally the camera frame is the computer-vision one (x right, y down, z
forward: ``p = R (X - C)``), so normalised coordinates are ``u = (x - xp)/c``,
``v = -(y - yp)/c``; the rotation T of eq. 2.1 is ``[-R0; R1; -R2]``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import pandas as pd

from .errors import PipelineError

log = logging.getLogger("pipeline.orientation")

MIN_RESECTION_POINTS = 6
MIN_RAY_ANGLE = np.radians(2.0)  # a point needs rays meeting at least this much to be triangulated


@dataclass
class InitialValues:
    R: np.ndarray  # (m, 3, 3) computer-vision rotations
    C: np.ndarray  # (m, 3) projection centres
    X: np.ndarray  # (n, 3) points
    order: list  # station indices in the order they were oriented
    pair: tuple  # the initial pair


def rotation_T(R):
    """T of eq. 2.1 from computer-vision rotations (rows right, down, forward)."""
    return np.stack([-R[..., 0, :], R[..., 1, :], -R[..., 2, :]], axis=-2)


def _conditioning(rays):
    """Hartley's normalisation: shift to the centroid, scale to RMS distance sqrt(2)."""
    uv = rays[:, :2] / rays[:, 2:3]
    mean = uv.mean(0)
    scale = np.sqrt(2.0) / max(np.sqrt(np.mean(np.sum((uv - mean) ** 2, 1))), 1e-300)
    H = np.array([[scale, 0, -scale * mean[0]], [0, scale, -scale * mean[1]], [0, 0, 1.0]])
    return np.column_stack([uv, np.ones(len(uv))]) @ H.T, H


def _essential_candidates(a, b):
    """Essential matrices with b^T E a = 0 from >= 7 normalised rays (n, 3), Hartley-conditioned.

    Besides the eight-point solution (the last right singular vector), the
    seven-point candidates: the matrices of the two-dimensional near-null space
    that are singular (roots of a cubic).  A scene close to a critical surface,
    such as a hyperboloidal shell, leaves the eight-point solution undetermined
    within that plane; the seven-point roots still find the right one.
    """
    an, Ha = _conditioning(a)
    bn, Hb = _conditioning(b)
    A = np.einsum("ni,nj->nij", bn, an).reshape(len(a), 9)
    _, _, Vt = np.linalg.svd(A)
    F1, F2 = Vt[-1].reshape(3, 3), Vt[-2].reshape(3, 3)
    candidates = [F1]
    # det(F1 + x F2) = c0 + c1 x + c2 x^2 + c3 x^3, from four samples
    xs = np.array([-1.0, 0.0, 1.0, 2.0])
    dets = [np.linalg.det(F1 + x * F2) for x in xs]
    coeffs = np.polyfit(xs, dets, 3)
    for root in np.roots(coeffs):
        if abs(root.imag) < 1e-9 * max(1.0, abs(root.real)):
            candidates.append(F1 + root.real * F2)
    out = []
    for F in candidates:
        E = Hb.T @ F @ Ha
        U, _, Vt2 = np.linalg.svd(E)
        out.append(U @ np.diag([1.0, 1.0, 0.0]) @ Vt2)
    return out


def _sampson(E, a, b):
    Ea = a @ E.T
    Etb = b @ E
    num = np.einsum("ni,ni->n", b, Ea) ** 2
    den = Ea[:, 0] ** 2 + Ea[:, 1] ** 2 + Etb[:, 0] ** 2 + Etb[:, 1] ** 2
    return num / np.maximum(den, 1e-300)


def _triangulate_two(R1, t1, R2, t2, a, b):
    """Linear two-view triangulation of rays a (camera 1) and b (camera 2); (n, 3)."""
    P1 = np.hstack([R1, t1[:, None]])
    P2 = np.hstack([R2, t2[:, None]])
    A = np.stack([a[:, 0:1] * P1[2] - P1[0], a[:, 1:2] * P1[2] - P1[1],
                  b[:, 0:1] * P2[2] - P2[0], b[:, 1:2] * P2[2] - P2[1]], axis=1)
    _, _, Vt = np.linalg.svd(A)
    Xh = Vt[:, -1]
    return Xh[:, :3] / Xh[:, 3:4]


def relative_orientation(a, b, threshold, rng, iterations=400):
    """RANSAC essential matrix between two stations' rays; returns R, t (camera 2) and inliers."""
    n = len(a)
    best, best_E = None, None
    for _ in range(iterations):
        sample = rng.choice(n, size=min(n, 10), replace=False)
        for E in _essential_candidates(a[sample], b[sample]):
            inl = _sampson(E, a, b) < threshold ** 2
            if best is None or inl.sum() > best.sum():
                best, best_E = inl, E
    E = best_E
    U, _, Vt = np.linalg.svd(E)
    if np.linalg.det(U) < 0:
        U = -U
    if np.linalg.det(Vt) < 0:
        Vt = -Vt
    W = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    I, z = np.eye(3), np.zeros(3)
    choice = None
    for R in (U @ W @ Vt, U @ W.T @ Vt):
        for t in (U[:, 2], -U[:, 2]):
            X = _triangulate_two(I, z, R, t, a[best], b[best])
            front = (X[:, 2] > 0) & ((X @ R.T + t)[:, 2] > 0)
            if choice is None or front.sum() > choice[0]:
                choice = (front.sum(), R, t)
    # the linear estimate is weak when the scene is close to a critical (ruled) surface, as a
    # hyperboloidal shell is: refine on the RANSAC inliers, then take the inliers again
    R, t = refine_relative(choice[1], choice[2], a[best], b[best])
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    best = _sampson(tx @ R, a, b) < threshold ** 2
    R, t = refine_relative(R, t, a[best], b[best])
    return R, t, best


def _rotvec_matrix(w):
    angle = np.linalg.norm(w)
    if angle < 1e-15:
        return np.eye(3)
    k = w / angle
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def refine_relative(R, t, a, b):
    """Least-squares relative orientation (5 parameters) on the Sampson distances of all given rays."""
    import scipy.optimize

    t = t / np.linalg.norm(t)
    # t = cos(p) t0 + sin(p) (cos(q) e1 + sin(q) e2), around the starting direction
    e1 = np.cross(t, [1.0, 0, 0] if abs(t[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(t, e1)

    def unpack(x):
        Rx = _rotvec_matrix(x[:3]) @ R
        tx = np.cos(x[3]) * t + np.sin(x[3]) * (np.cos(x[4]) * e1 + np.sin(x[4]) * e2)
        return Rx, tx

    def residual(x):
        Rx, tx = unpack(x)
        E = np.array([[0, -tx[2], tx[1]], [tx[2], 0, -tx[0]], [-tx[1], tx[0], 0]]) @ Rx
        return np.sqrt(_sampson(E, a, b))

    x = scipy.optimize.least_squares(residual, np.zeros(5), method="lm", xtol=1e-14, ftol=1e-14).x
    return unpack(x)


def _ray_angles(C1, C2, X):
    d1 = X - C1
    d2 = X - C2
    cos = np.einsum("ni,ni->n", d1, d2) / (np.linalg.norm(d1, axis=1) * np.linalg.norm(d2, axis=1))
    return np.arccos(np.clip(cos, -1, 1))


def triangulate_rays(C_obs, d_obs, point, n_points):
    """Least-squares intersection of rays (centre, unit direction) per point.

    Minimises the sum of squared perpendicular distances; returns X (n, 3),
    the largest angle between any ray and the mean ray direction, and a usable flag.
    """
    proj = np.eye(3)[None] - np.einsum("ni,nj->nij", d_obs, d_obs)
    A = np.zeros((n_points, 3, 3))
    b = np.zeros((n_points, 3))
    np.add.at(A, point, proj)
    np.add.at(b, point, np.einsum("nij,nj->ni", proj, C_obs))
    counts = np.bincount(point, minlength=n_points)
    mean_dir = np.zeros((n_points, 3))
    np.add.at(mean_dir, point, d_obs)
    mean_dir /= np.maximum(np.linalg.norm(mean_dir, axis=1, keepdims=True), 1e-300)
    spread = np.zeros(n_points)
    ang = np.arccos(np.clip(np.einsum("ni,ni->n", d_obs, mean_dir[point]), -1, 1))
    np.maximum.at(spread, point, ang)
    ok = (counts >= 2) & (spread > MIN_RAY_ANGLE / 2)
    X = np.full((n_points, 3), np.nan)
    X[ok] = np.linalg.solve(A[ok], b[ok][..., None])[..., 0]
    return X, ok


def resection(rays, X, threshold, rng, iterations=200):
    """Pose (R, C) of a station from rays to known points: DLT-6 in RANSAC, then Gauss-Newton."""
    n = len(X)
    u = rays[:, :2] / rays[:, 2:3]
    centre = X.mean(0)
    scale = np.sqrt(np.mean(np.sum((X - centre) ** 2, 1)))
    Xn = (X - centre) / scale
    Xh = np.hstack([Xn, np.ones((n, 1))])

    def dlt(idx):
        A = np.zeros((2 * len(idx), 12))
        A[0::2, 0:4] = Xh[idx]
        A[0::2, 8:12] = -u[idx, 0:1] * Xh[idx]
        A[1::2, 4:8] = Xh[idx]
        A[1::2, 8:12] = -u[idx, 1:2] * Xh[idx]
        _, s, Vt = np.linalg.svd(A)
        return Vt[-1].reshape(3, 4), s

    def errors(P):
        proj = Xh @ P.T
        with np.errstate(divide="ignore", invalid="ignore"):
            e = proj[:, :2] / proj[:, 2:3] - u
        return np.where(np.isfinite(e), e, np.inf)

    best = None
    k = min(MIN_RESECTION_POINTS, n)
    for _ in range(iterations if n > k else 1):
        idx = rng.choice(n, size=k, replace=False)
        P, _ = dlt(idx)
        inl = np.sum(errors(P) ** 2, 1) < threshold ** 2
        if best is None or inl.sum() > best.sum():
            best = inl
    if best.sum() < MIN_RESECTION_POINTS:
        best = np.ones(n, bool)
    P, s = dlt(np.flatnonzero(best))
    M = P[:, :3]
    U, S, Vt = np.linalg.svd(M)
    R = U @ Vt
    lam = S.mean()
    if np.linalg.det(R) < 0:
        R, lam = -R, -lam
    t = P[:, 3] / lam  # the sign of lam follows det(M), so the points lie in front
    C = -R.T @ t * scale + centre
    R, C = refine_pose(R, C, X[best], rays[best])
    return R, C, best, s[-1] / s[0]


def refine_pose(R, C, X, rays, iterations=8):
    """Gauss-Newton on the normalised reprojection error of one station (rotation vector, centre)."""
    u = rays[:, :2] / rays[:, 2:3]
    for _ in range(iterations):
        p = (X - C) @ R.T
        z = p[:, 2]
        proj = p[:, :2] / z[:, None]
        r = (u - proj).ravel()
        # d proj / d p
        dp = np.zeros((len(X), 2, 3))
        dp[:, 0, 0] = 1 / z
        dp[:, 1, 1] = 1 / z
        dp[:, 0, 2] = -p[:, 0] / z ** 2
        dp[:, 1, 2] = -p[:, 1] / z ** 2
        # p = R (X - C); rotation increment R <- exp([w]) R: dp/dw = -[p]x ; dp/dC = -R
        skew = np.zeros((len(X), 3, 3))
        skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -p[:, 2], p[:, 1], -p[:, 0]
        skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = p[:, 2], -p[:, 1], p[:, 0]
        J = np.concatenate([np.matmul(dp, -skew), np.matmul(dp, -R[None])], axis=2).reshape(-1, 6)
        delta = np.linalg.lstsq(J, r, rcond=None)[0]
        w = delta[:3]
        angle = np.linalg.norm(w)
        if angle > 0:
            k = w / angle
            K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
            R = (np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K) @ R
        C = C + delta[3:]
        if np.abs(delta).max() < 1e-12:
            break
    return R, C


def initial_values(obs: pd.DataFrame, station_ids, point_ids, interior: pd.DataFrame, threshold_px: float,
                   seed: int = 0) -> InitialValues:
    """Orient every station and triangulate every point from image coordinates alone.

    Parameters
    ----------
    obs : columns station_index, point_index, x, y (plate mm)
    interior : per station (index order) c, xp, yp (mm), the nominal values
    threshold_px : RANSAC inlier threshold in normalised image units
    """
    rng = np.random.default_rng(seed)
    m, n = len(station_ids), len(point_ids)
    s_idx = obs["station_index"].to_numpy()
    p_idx = obs["point_index"].to_numpy()
    c = interior["c"].to_numpy()[s_idx]
    u = (obs["x"].to_numpy() - interior["xp"].to_numpy()[s_idx]) / c
    v = -(obs["y"].to_numpy() - interior["yp"].to_numpy()[s_idx]) / c
    rays = np.column_stack([u, v, np.ones_like(u)])
    dirs = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    by_station = [np.flatnonzero(s_idx == s) for s in range(m)]
    ray_of = [dict(zip(p_idx[o], o)) for o in by_station]

    pair = _best_pair(by_station, p_idx, rays, threshold_px, rng, m)
    s1, s2 = pair
    common = np.intersect1d(p_idx[by_station[s1]], p_idx[by_station[s2]])
    a = rays[[ray_of[s1][j] for j in common]]
    b = rays[[ray_of[s2][j] for j in common]]
    R2, t2, inl = relative_orientation(a, b, threshold_px, rng)
    R = np.full((m, 3, 3), np.nan)
    C = np.full((m, 3), np.nan)
    R[s1], C[s1] = np.eye(3), np.zeros(3)
    R[s2], C[s2] = R2, -R2.T @ t2
    oriented = [s1, s2]
    X = np.full((n, 3), np.nan)
    X, known = _triangulate_all(oriented, R, C, dirs, s_idx, p_idx, n)
    log.info("initial pair %s / %s: %d common points, %d inliers", station_ids[s1], station_ids[s2], len(common),
             int(inl.sum()))
    while len(oriented) < m:
        todo = [s for s in range(m) if s not in oriented]
        counts = [int(known[p_idx[by_station[s]]].sum()) for s in todo]
        best = int(np.argmax(counts))
        s = todo[best]
        if counts[best] < MIN_RESECTION_POINTS:
            raise PipelineError(f"station '{station_ids[s]}' cannot be oriented: it shares only "
                                f"{counts[best]} intersected point(s) with the oriented stations (6 needed)",
                                file="observations.csv", column="station", value=station_ids[s])
        o = by_station[s]
        sel = known[p_idx[o]]
        Rs, Cs, inliers, cond = resection(rays[o][sel], X[p_idx[o][sel]], 3 * threshold_px, rng)
        if cond < 1e-9:
            raise PipelineError(f"station '{station_ids[s]}' cannot be oriented: its known points are "
                                "nearly coplanar or collinear", file="observations.csv", column="station",
                                value=station_ids[s])
        R[s], C[s] = Rs, Cs
        oriented.append(s)
        X, known = _triangulate_all(oriented, R, C, dirs, s_idx, p_idx, n)
    missing = np.flatnonzero(~known)
    if len(missing):
        raise PipelineError(f"point '{point_ids[missing[0]]}' cannot be intersected: its rays meet at less "
                            f"than {np.degrees(MIN_RAY_ANGLE):.0f} degrees ({len(missing)} such point(s))",
                            file="observations.csv", column="point", value=point_ids[missing[0]])
    return InitialValues(R=R, C=C, X=X, order=oriented, pair=pair)


def _triangulate_all(oriented, R, C, dirs, s_idx, p_idx, n):
    use = np.isin(s_idx, oriented)
    world = np.einsum("nji,nj->ni", R[s_idx[use]], dirs[use])  # R^T d
    return triangulate_rays(C[s_idx[use]], world, p_idx[use], n)


def _best_pair(by_station, p_idx, rays, threshold, rng, m, candidates=8):
    """The station pair with many common points and strong intersection angles."""
    sets = [set(p_idx[o]) for o in by_station]
    scored = []
    for i in range(m):
        for j in range(i + 1, m):
            k = len(sets[i] & sets[j])
            if k >= 12:
                scored.append((k, i, j))
    if not scored:
        raise PipelineError("no two stations share 12 points: the block cannot be oriented",
                            file="observations.csv")
    scored.sort(reverse=True)
    best, best_score = None, -1.0
    ray_of = {}
    for k, i, j in scored[:candidates]:
        for s in (i, j):
            if s not in ray_of:
                ray_of[s] = dict(zip(p_idx[by_station[s]], by_station[s]))
        common = sorted(sets[i] & sets[j])
        a = rays[[ray_of[i][q] for q in common]]
        b = rays[[ray_of[j][q] for q in common]]
        R, t, inl = relative_orientation(a, b, threshold, rng, iterations=40)
        X = _triangulate_two(np.eye(3), np.zeros(3), R, t, a[inl], b[inl])
        angle = np.median(_ray_angles(np.zeros(3), -R.T @ t, X)) if inl.sum() else 0.0
        score = inl.sum() * min(angle, np.radians(15.0))
        if score > best_score:
            best, best_score = (i, j), score
    return best
