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

from ..errors import PipelineError

log = logging.getLogger("pipeline.orientation")

MIN_RESECTION_POINTS = 6
MIN_RAY_ANGLE = np.radians(2.0)  # a point needs rays meeting at least this much to be triangulated
# median whitened image error of a consistently oriented block: about 1.2 with the a-priori sigma right;
# a wrong relative orientation gives tens to hundreds; unmodelled lens distortion a few
MAX_BLOCK_ERROR = 5.0


@dataclass
class InitialValues:
    R: np.ndarray  # (m, 3, 3) computer-vision rotations
    C: np.ndarray  # (m, 3) projection centres
    X: np.ndarray  # (n, 3) points
    order: list  # station indices in the order they were oriented
    pair: tuple  # the initial pair
    known: np.ndarray  # (n,) points that could be intersected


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


def _decompose(E, a, b):
    """The decomposition of E (of its four) that puts most points in front of both cameras."""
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
            X = _triangulate_two(I, z, R, t, a, b)
            front = (X[:, 2] > 0) & ((X @ R.T + t)[:, 2] > 0)
            if choice is None or front.sum() > choice[0]:
                choice = (front.sum(), R, t)
    return choice[1], choice[2]


def relative_orientations(a, b, threshold, rng, iterations=400, keep=2, refine=True):
    """RANSAC relative orientations between two stations' rays, best first.

    Returns up to ``keep`` distinct solutions (R, t of camera 2, inliers).  Near a
    critical surface (a hyperboloidal shell seen from two sites is close to one)
    a second, wrong orientation can explain the images almost as well; only a
    third station tells them apart, so the caller gets both.
    """
    n = len(a)
    hypotheses = []
    for it in range(iterations):
        sample = rng.choice(n, size=min(n, 10), replace=False)
        for E in _essential_candidates(a[sample], b[sample]):
            inl = _sampson(E, a, b) < threshold ** 2
            hypotheses.append((int(inl.sum()), E, inl))
        if it >= 60 and max(h[0] for h in hypotheses) > 0.95 * n:
            break  # almost every ray agrees: more samples would only find the same solutions
    hypotheses.sort(key=lambda h: -h[0])
    solutions = []
    for count, E, inl in hypotheses:
        if count < 8:
            break
        R, t = _decompose(E, a[inl], b[inl])
        if refine:
            R, t = refine_relative(R, t, a[inl], b[inl])
            tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
            inl = _sampson(tx @ R, a, b) < threshold ** 2
            if inl.sum() >= 8:
                R, t = refine_relative(R, t, a[inl], b[inl])
        distinct = all(np.abs(R - R2).max() > 1e-3 or np.abs(t - t2).max() > 1e-3 for R2, t2, _ in solutions)
        if distinct:
            solutions.append((R, t, inl))
        if len(solutions) >= keep or len(solutions) and count < 0.5 * hypotheses[0][0]:
            break
        if len(solutions) == 0 and count < hypotheses[0][0]:
            break
    if not solutions:
        R, t = _decompose(hypotheses[0][1], a, b)
        solutions.append((R, t, hypotheses[0][2]))
    return solutions


def relative_orientation(a, b, threshold, rng, iterations=400, refine=True):
    """The best RANSAC relative orientation: R, t (camera 2) and the inliers."""
    return relative_orientations(a, b, threshold, rng, iterations, keep=1, refine=refine)[0]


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


def _pure_rotation(a, b, threshold):
    """True when the rays of two stations differ by a rotation only (one projection centre)."""
    ua = a / np.linalg.norm(a, axis=1, keepdims=True)
    ub = b / np.linalg.norm(b, axis=1, keepdims=True)
    U, _, Vt = np.linalg.svd(ub.T @ ua)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    err = np.linalg.norm(ua @ R.T - ub, axis=1)
    return bool(np.median(err) < 3 * threshold)


def _ray_angles(C1, C2, X):
    d1 = X - C1
    d2 = X - C2
    cos = np.einsum("ni,ni->n", d1, d2) / (np.linalg.norm(d1, axis=1) * np.linalg.norm(d2, axis=1))
    return np.arccos(np.clip(cos, -1, 1))


def _segment_sum(index, values, n):
    """Row sums of ``values`` (k, c) grouped by ``index`` into (n, c)."""
    return np.stack([np.bincount(index, weights=values[:, j], minlength=n) for j in range(values.shape[1])],
                    axis=1)


def triangulate_rays(C_obs, d_obs, point, n_points):
    """Least-squares intersection of rays (centre, unit direction) per point.

    Minimises the sum of squared perpendicular distances; returns X (n, 3),
    the largest angle between any ray and the mean ray direction, and a usable flag.
    """
    proj = np.eye(3)[None] - np.einsum("ni,nj->nij", d_obs, d_obs)
    A = _segment_sum(point, proj.reshape(-1, 9), n_points).reshape(-1, 3, 3)
    b = _segment_sum(point, np.einsum("nij,nj->ni", proj, C_obs), n_points)
    counts = np.bincount(point, minlength=n_points)
    mean_dir = _segment_sum(point, d_obs, n_points)
    mean_dir /= np.maximum(np.linalg.norm(mean_dir, axis=1, keepdims=True), 1e-300)
    ang = np.arccos(np.clip(np.einsum("ni,ni->n", d_obs, mean_dir[point]), -1, 1))
    order = np.lexsort((ang, point))
    last = np.r_[point[order][1:] != point[order][:-1], True]
    spread = np.zeros(n_points)
    spread[point[order][last]] = ang[order][last]
    ok = (counts >= 2) & (spread > MIN_RAY_ANGLE / 2)
    X = np.full((n_points, 3), np.nan)
    X[ok] = np.linalg.solve(A[ok], b[ok][..., None])[..., 0]
    return X, ok


def resection(rays, X, threshold, rng, iterations=200, guesses=()):
    """Pose (R, C) of a station from rays to known points.

    Candidates: the linear DLT on six or more points inside RANSAC, and the
    poses in ``guesses`` (neighbouring oriented stations: plates exposed from
    the same site share the centre); each refined by Gauss-Newton on the pose,
    the one with the smallest median reprojection error kept.  Returns
    R, C, the inliers and the DLT's conditioning (smallest / largest singular value).
    """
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
            if best.mean() > 0.9:
                break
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
    cond = s[-1] / s[0]
    best_fit = None
    starts = [(R, C)]
    for R0, C0 in guesses:  # a neighbour's pose, and its centre turned towards these points
        starts.append((R0, C0))
        view = X.mean(0) - C0
        down = R0[1]
        right = np.cross(down, view)
        if np.linalg.norm(right) > 1e-9:
            forward = view / np.linalg.norm(view)
            right /= np.linalg.norm(right)
            starts.append((np.stack([right, np.cross(forward, right), forward]), C0))
    starts = [st for st in starts if np.all(np.isfinite(st[0]))]
    first = [np.median(_reprojection(R0, C0, X, rays)) for R0, C0 in starts]
    starts = [starts[i] for i in np.argsort(first)[:2]]  # refine the two most promising
    for R0, C0 in starts:
        Rr, Cr = refine_pose(R0, C0, X, rays)
        err = _reprojection(Rr, Cr, X, rays)
        keep = err < max(5 * threshold, 3 * np.median(err))
        if keep.sum() >= MIN_RESECTION_POINTS:
            Rr, Cr = refine_pose(Rr, Cr, X[keep], rays[keep])
            err = _reprojection(Rr, Cr, X, rays)
        score = np.median(err)
        if best_fit is None or score < best_fit[0]:
            best_fit = (score, Rr, Cr, err < 5 * threshold)
    if best_fit[0] > threshold / 3:  # neither the DLT nor a neighbour's pose: three-point poses in RANSAC
        f = rays / np.linalg.norm(rays, axis=1, keepdims=True)
        best_p3p = None
        for _ in range(60):
            idx = rng.choice(n, size=3, replace=False)
            for Rp, tp in p3p(f[idx], X[idx]):
                Cp = -Rp.T @ tp
                count = int((_reprojection(Rp, Cp, X, rays) < threshold).sum())
                if best_p3p is None or count > best_p3p[0]:
                    best_p3p = (count, Rp, Cp)
        if best_p3p is not None:
            Rr, Cr = refine_pose(best_p3p[1], best_p3p[2], X, rays)
            err = _reprojection(Rr, Cr, X, rays)
            if np.median(err) < best_fit[0]:
                best_fit = (np.median(err), Rr, Cr, err < 5 * threshold)
    _, R, C, inliers = best_fit
    return R, C, inliers, cond


def p3p(f, P):
    """Grunert's three-point pose (in the form of Haralick et al., 1994).

    Parameters: f (3, 3) bearing vectors in the camera frame, P (3, 3) object points.
    Returns the poses (R, t) with ``s_i f_i = R P_i + t`` (up to four).
    """
    f = f / np.linalg.norm(f, axis=1, keepdims=True)
    a = np.linalg.norm(P[1] - P[2]); b = np.linalg.norm(P[0] - P[2]); c = np.linalg.norm(P[0] - P[1])
    ca, cb, cg = f[1] @ f[2], f[0] @ f[2], f[0] @ f[1]
    a2, b2, c2 = a*a, b*b, c*c
    k1 = (a2 - c2) / b2; k2 = (a2 + c2) / b2
    A4 = (k1 - 1)**2 - 4*c2/b2*ca**2
    A3 = 4*(k1*(1 - k1)*cb - (1 - k2)*ca*cg + 2*c2/b2*ca**2*cb)
    A2 = 2*(k1**2 - 1 + 2*k1**2*cb**2 + 2*(b2 - c2)/b2*ca**2 - 4*k2*ca*cb*cg + 2*(b2 - a2)/b2*cg**2)
    A1 = 4*(-k1*(1 + k1)*cb + 2*a2/b2*cg**2*cb - (1 - k2)*ca*cg)
    A0 = (1 + k1)**2 - 4*a2/b2*cg**2
    out = []
    for v in np.roots([A4, A3, A2, A1, A0]):
        if abs(v.imag) > 1e-8 or v.real <= 0: continue
        v = v.real
        den = 2*(cg - v*ca)
        if abs(den) < 1e-12: continue
        u = ((-1 + k1)*v*v - 2*k1*cb*v + 1 + k1) / den
        if u <= 0: continue
        s1 = np.sqrt(c2 / (1 + u*u - 2*u*cg)); s = np.array([s1, u*s1, v*s1])
        Q = s[:, None] * f
        cp, cq = P.mean(0), Q.mean(0)
        U, S, Vt = np.linalg.svd((Q - cq).T @ (P - cp))
        D = np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]); R = U @ D @ Vt
        out.append((R, cq - R @ cp))
    return out


def _reprojection(R, C, X, rays):
    p = (X - C) @ R.T
    with np.errstate(divide="ignore", invalid="ignore"):
        e = np.linalg.norm(p[:, :2] / p[:, 2:3] - rays[:, :2] / rays[:, 2:3], axis=1)
    e[~np.isfinite(e) | (p[:, 2] <= 0)] = np.inf
    return e


def refine_pose(R, C, X, rays, iterations=15):
    """Levenberg-Marquardt on the normalised reprojection error of one station (rotation vector, centre)."""
    u = rays[:, :2] / rays[:, 2:3]
    lam = 1e-6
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
        if not np.all(np.isfinite(J)) or not np.all(np.isfinite(r)) or np.any(z <= 0):
            break
        cost = r @ r
        N = J.T @ J
        g = J.T @ r
        while lam < 1e12:  # Levenberg-Marquardt: a step must lower the cost
            delta = np.linalg.solve(N + lam * np.diag(np.diag(N)), g)
            R_new = _rotvec_matrix(delta[:3]) @ R
            C_new = C + delta[3:]
            p_new = (X - C_new) @ R_new.T
            if np.all(p_new[:, 2] > 0):
                r_new = (u - p_new[:, :2] / p_new[:, 2:3]).ravel()
                if r_new @ r_new < cost:
                    break
            lam *= 10.0
        else:
            break
        R, C = R_new, C_new
        lam = max(lam / 10.0, 1e-9)
        if np.abs(delta).max() < 1e-12:
            break
    return R, C


MAX_ORIENTATION_POINTS = 5000  # points used to orient the stations; all are intersected afterwards


def initial_values(obs: pd.DataFrame, station_ids, point_ids, interior: pd.DataFrame, threshold_px: float,
                   seed: int = 0) -> InitialValues:
    """Orient every station and intersect every point from image coordinates alone.

    Large blocks are oriented on a random subset of points (a few hundred per
    station are plenty for initial values); every point is then intersected
    with all of its rays from the oriented stations.
    """
    n = len(point_ids)
    if n <= MAX_ORIENTATION_POINTS:
        return _initial_values(obs, station_ids, point_ids, interior, threshold_px, seed)
    subset = _orientation_subset(obs, n, MAX_ORIENTATION_POINTS, np.random.default_rng(seed))
    sub_obs = obs[subset[obs["point_index"].to_numpy()]]
    kept = np.flatnonzero(subset)
    remap = np.full(n, -1)
    remap[kept] = np.arange(len(kept))
    sub_obs = sub_obs.assign(point_index=remap[sub_obs["point_index"].to_numpy()])
    init = _initial_values(sub_obs, station_ids, point_ids[kept], interior, threshold_px, seed)
    s_idx = obs["station_index"].to_numpy()
    p_idx = obs["point_index"].to_numpy()
    dirs = _unit_rays(obs, interior)
    X, known = _triangulate_all(init.order, init.R, init.C, dirs, s_idx, p_idx, n)
    return InitialValues(R=init.R, C=init.C, X=X, order=init.order, pair=init.pair, known=known)


def _orientation_subset(obs, n, budget, rng, per_station=300):
    """Points to orient on: those with the most rays first, and at least ``per_station`` of every station's."""
    p_idx = obs["point_index"].to_numpy()
    s_idx = obs["station_index"].to_numpy()
    score = np.bincount(p_idx, minlength=n) + rng.random(n)  # ray count, ties broken at random
    subset = np.zeros(n, bool)
    subset[np.argsort(-score)[:budget]] = True
    for s in np.unique(s_idx):
        pts = p_idx[s_idx == s]
        if subset[pts].sum() < per_station:
            subset[pts[np.argsort(-score[pts])[:per_station]]] = True
    return subset


def _unit_rays(obs, interior):
    s_idx = obs["station_index"].to_numpy()
    c = interior["c"].to_numpy()[s_idx]
    u = (obs["x"].to_numpy() - interior["xp"].to_numpy()[s_idx]) / c
    v = -(obs["y"].to_numpy() - interior["yp"].to_numpy()[s_idx]) / c
    rays = np.column_stack([u, v, np.ones_like(u)])
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def _initial_values(obs: pd.DataFrame, station_ids, point_ids, interior: pd.DataFrame, threshold_px: float,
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

    sigma_n = threshold_px / 5
    attempts = []
    for pair in _ranked_pairs(by_station, p_idx, rays, threshold_px, rng, m)[:3]:
        s1, s2 = pair
        common = np.intersect1d(p_idx[by_station[s1]], p_idx[by_station[s2]])
        a = rays[[ray_of[s1][j] for j in common]]
        b = rays[[ray_of[s2][j] for j in common]]
        for R2, t2, inl in relative_orientations(a, b, threshold_px, rng):
            log.info("initial pair %s / %s: %d common points, %d inliers", station_ids[s1], station_ids[s2],
                     len(common), int(inl.sum()))
            grown = _grow(pair, R2, t2, obs, interior, rays, dirs, by_station, s_idx, p_idx, m, n, sigma_n,
                          threshold_px, rng, station_ids)
            attempts.append(grown)
            if grown["error"] is None and grown["median_error"] < MAX_BLOCK_ERROR:
                break
            log.info("orientation from this pair failed (%s); trying another",
                     grown["error"] or f"median error {grown['median_error']:.1f} sigma")
        if attempts[-1]["error"] is None and attempts[-1]["median_error"] < MAX_BLOCK_ERROR:
            break
    complete = [g for g in attempts if g["error"] is None]
    if not complete:
        raise max(attempts, key=lambda g: len(g["order"]))["error"]
    best = min(complete, key=lambda g: g["median_error"])
    if not best["median_error"] < MAX_BLOCK_ERROR:
        raise PipelineError(f"the block cannot be oriented consistently from the images (best median error "
                            f"{best['median_error']:.1f} sigma); check the interior orientation and the sigmas",
                            file="observations.csv")
    known, X = best["known"], best["X"]
    if not known.all():  # points whose only other ray looked bad: intersect with all rays; the adjustment tests them
        X_all, known_all = _triangulate_all(best["order"], best["R"], best["C"], dirs, s_idx, p_idx, n)
        X[~known] = X_all[~known]
        known = known | known_all
    missing = np.flatnonzero(~known)
    if len(missing):
        log.warning("%d point(s) cannot be intersected (rays meeting at less than %.0f degrees, e.g. seen from "
                    "one camera site only) and are left out; first: '%s'", len(missing),
                    np.degrees(MIN_RAY_ANGLE), point_ids[missing[0]])
    return InitialValues(R=best["R"], C=best["C"], X=X, order=best["order"], pair=best["pair"], known=known)


def _grow(pair, R2, t2, obs, interior, rays, dirs, by_station, s_idx, p_idx, m, n, sigma_n, threshold_px, rng,
          station_ids):
    """Orient the block outwards from a relatively oriented pair; checked after eight stations."""
    s1, s2 = pair
    R = np.full((m, 3, 3), np.nan)
    C = np.full((m, 3), np.nan)
    R[s1], C[s1] = np.eye(3), np.zeros(3)
    R[s2], C[s2] = R2, -R2.T @ t2
    oriented = [s1, s2]
    bad = np.zeros(len(s_idx), bool)  # rays found far off by a block refinement: kept out of intersections
    X, known = _triangulate_all(oriented, R, C, dirs, s_idx, p_idx, n)
    R, C, X, median_error = refine_block(oriented, R, C, X, known, obs, interior, sigma_n, bad)
    next_refinement = 4
    result = {"pair": pair, "error": None}
    postponed = {}  # station -> number of known points at its failed resection
    while len(oriented) < m:
        todo = [s for s in range(m) if s not in oriented]
        counts = [int(known[p_idx[by_station[s]]].sum()) for s in todo]
        counts = [-1 if postponed.get(s, -1) >= k else k for s, k in zip(todo, counts)]
        best = int(np.argmax(counts))
        s = todo[best]
        if counts[best] < MIN_RESECTION_POINTS:
            if counts[best] == -1:
                s = next(iter(postponed))
                result["error"] = PipelineError(
                    f"station '{station_ids[s]}' cannot be oriented: no pose fits its {postponed[s]} "
                    "intersected points", file="observations.csv", column="station", value=station_ids[s])
                break
            result["error"] = PipelineError(
                f"station '{station_ids[s]}' cannot be oriented: it shares only {counts[best]} intersected "
                "point(s) with the oriented stations (6 needed)", file="observations.csv", column="station",
                value=station_ids[s])
            break
        o = by_station[s]
        sel = known[p_idx[o]]
        shared = [(len(np.intersect1d(p_idx[o], p_idx[by_station[t]])), t) for t in oriented]
        guesses = [(R[t], C[t]) for _, t in sorted(shared, reverse=True)[:3]]
        Rs, Cs, inliers, cond = resection(rays[o][sel], X[p_idx[o][sel]], 3 * threshold_px, rng,
                                          guesses=guesses)
        # approximate points carry the orientation's own errors: a right pose fits them to some 5 to 10
        # sigma, a wrong one to hundreds
        fit = np.median(_reprojection(Rs, Cs, X[p_idx[o][sel]], rays[o][sel])) / sigma_n
        if fit > max(20.0, 5.0 * median_error):  # (median_error: of the block so far, whitened)
            postponed[s] = int(sel.sum())  # try again when more of its points are known
            continue
        postponed.pop(s, None)
        R[s], C[s] = Rs, Cs
        oriented.append(s)
        X, known = _triangulate_all(oriented, R, C, dirs, s_idx, p_idx, n, bad)
        if len(oriented) >= next_refinement or len(oriented) == m:
            R, C, X, median_error = refine_block(oriented, R, C, X, known, obs, interior, sigma_n, bad)
            X, known = _keep_refined(X, known, oriented, R, C, dirs, s_idx, p_idx, n, bad)
            next_refinement = 2 * len(oriented)
            if len(oriented) >= min(8, m) and median_error > MAX_BLOCK_ERROR:
                break  # this start does not lead to a consistent block
    result |= {"R": R, "C": C, "X": X, "known": known, "order": oriented, "median_error": median_error}
    return result


def _keep_refined(X, known, oriented, R, C, dirs, s_idx, p_idx, n, bad):
    """Points of the refined block, and fresh intersections for the rest (without the bad rays)."""
    X_new, known_new = _triangulate_all(oriented, R, C, dirs, s_idx, p_idx, n, bad)
    X_new[known] = X[known]
    return X_new, known | known_new


def refine_block(oriented, R, C, X, known, obs, interior, sigma_n, bad, iterations=4):
    """A few iterations of the block adjustment over the oriented stations and the known points.

    Keeps the incremental orientation from drifting (a relative orientation close
    to a critical surface bends the model; resections inherit the bend).  Uses the
    DLT adjustment of :mod:`pipeline.adjust` with a minimal datum; gross errors
    are not tested here, only damped: rays more than 20 sigma off after the
    first pass are left out of the second.
    """
    from . import gauss_newton as adjust
    from . import dlt
    from . import geometry
    from . import normals

    oriented = np.asarray(sorted(oriented))
    s_idx = obs["station_index"].to_numpy()
    p_idx = obs["point_index"].to_numpy()
    use = np.isin(s_idx, oriented) & known[p_idx]
    pts = np.unique(p_idx[use])
    if len(pts) < 7:
        return R, C, X, np.inf
    c0 = float(np.median(interior["c"]))
    shift = X[pts].mean(0)  # the DLT needs the origin away from every projection centre (eq. 2.3)
    X, C = X - shift, C - shift
    norm = dlt.Normalisation.from_points(X[pts], c0)
    T = rotation_T(R[oriented])
    inner = interior[["c", "xp", "yp"]].to_numpy()
    a = np.stack([geometry.dlt_from_physical(T[k], C[i], *inner[i]) for k, i in enumerate(oriented)])
    station_map = np.full(len(R), -1)
    station_map[oriented] = np.arange(len(oriented))
    point_map = np.full(len(X), -1)
    point_map[pts] = np.arange(len(pts))
    xy = obs[["x", "y"]].to_numpy() / c0
    for rnd in range(2):
        sel = np.flatnonzero(use)
        rays = np.bincount(point_map[p_idx[sel]], minlength=len(pts))
        sel = sel[rays[point_map[p_idx[sel]]] >= 2]
        sub_pts = np.unique(point_map[p_idx[sel]])
        remap = np.full(len(pts), -1)
        remap[sub_pts] = np.arange(len(sub_pts))
        sig = np.full(len(sel), sigma_n)
        model = dlt.DLTModel(xy[sel], dlt.whitening(sig, sig, np.zeros(len(sel))), inner[oriented] / c0,
                             sigma_n / 1e4)
        topo = normals.Topology(station_map[s_idx[sel]], remap[point_map[p_idx[sel]]], len(oriented),
                                len(sub_pts), p=11)
        Xn = norm.points_to_normal(X[pts[sub_pts]])
        if not np.all(np.isfinite(Xn)) or not np.all(np.isfinite(a)):
            return R, C + shift, X + shift, np.inf  # a degenerate refinement (e.g. a planar field) diverged
        try:
            datum = adjust.choose_minimal_datum(Xn, np.arange(len(sub_pts)), fix_scale=True)
            sol = adjust.adjust(model, norm.dlt_to_normal(a), Xn, np.zeros(0), topo, datum,
                                adjust.Options(max_iterations=iterations))
        except np.linalg.LinAlgError as exc:
            log.debug("block of %d stations not refined: %s", len(oriented), exc)
            return R, C + shift, X + shift, np.inf  # too weak to refine yet
        a = norm.dlt_from_normal(sol.params)
        X = X.copy()
        X[pts[sub_pts]] = norm.points_from_normal(sol.X)
        err = np.linalg.norm(sol.terms.r, axis=1)
        far = sel[err > 20]
        if rnd == 0 and len(far):
            use = use.copy()
            use[far] = False
            bad[far] = True  # updates the caller's mask
        else:
            break
    R, C = R.copy(), C.copy()
    for k, i in enumerate(oriented):
        phys = geometry.physical_from_dlt(a[k])
        T = phys["T"]
        R[i] = np.stack([-T[0], T[1], -T[2]])
        C[i] = phys["centre"]
    return R, C + shift, X + shift, float(np.median(err))


def _triangulate_all(oriented, R, C, dirs, s_idx, p_idx, n, bad=None):
    use = np.isin(s_idx, oriented)
    if bad is not None:
        use &= ~bad
    world = np.einsum("nji,nj->ni", R[s_idx[use]], dirs[use])  # R^T d
    return triangulate_rays(C[s_idx[use]], world, p_idx[use], n)


def _ranked_pairs(by_station, p_idx, rays, threshold, rng, m, candidates=6):
    """Station pairs with many common points and strong intersection angles, best first."""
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
    ranked = []
    ray_of = {}
    for k, i, j in scored:
        if len(ranked) >= candidates:
            break
        for s in (i, j):
            if s not in ray_of:
                ray_of[s] = dict(zip(p_idx[by_station[s]], by_station[s]))
        common = sorted(sets[i] & sets[j])
        a = rays[[ray_of[i][q] for q in common]]
        b = rays[[ray_of[j][q] for q in common]]
        if _pure_rotation(a, b, threshold):
            continue  # plates exposed from one site: no base, no relative orientation
        R, t, inl = relative_orientation(a, b, threshold, rng, iterations=40, refine=False)
        X = _triangulate_two(np.eye(3), np.zeros(3), R, t, a[inl], b[inl])
        angle = np.median(_ray_angles(np.zeros(3), -R.T @ t, X)) if inl.sum() else 0.0
        ranked.append((inl.sum() * min(angle, np.radians(15.0)), (i, j)))
    if not ranked:
        raise PipelineError("no two stations with common points are exposed from different places: the "
                            "block cannot be oriented", file="observations.csv")
    ranked.sort(key=lambda r: -r[0])
    return [pair for _, pair in ranked]
