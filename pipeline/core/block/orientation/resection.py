"""A station from rays to known points (linear DLT and three-point poses in RANSAC, the pose refined by
Gauss-Newton), and the least-squares intersection of rays.

Rays are in the computer-vision camera frame (x right, y down, z forward; ``pipeline.core.block.orientation``).
"""

from __future__ import annotations

import numpy as np

from ...camera.geometry import MIN_RAY_ANGLE, rotation_from_vector, similarity

MIN_RESECTION_POINTS = 6


def _segment_sum(index, values, n):
    """Row sums of ``values`` (k, c) grouped by ``index`` into (n, c), float (numpy's bincount of no rows is
    integer, whatever the weights)."""
    return np.stack([np.bincount(index, weights=values[:, j], minlength=n) for j in range(values.shape[1])],
                    axis=1).astype(float, copy=False)


def triangulate_rays(C_obs, d_obs, point, n_points):
    """Least-squares intersection of rays (centre, unit direction) per point.

    Minimises the sum of squared perpendicular distances; returns X (n, 3),
    the largest angle between any ray and the mean ray direction, and a usable flag.
    """
    if not len(point):  # no usable ray (a block grown from a wrong pair can lose them all)
        return np.full((n_points, 3), np.nan), np.zeros(n_points, bool)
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


def _starting_poses(R, C, guesses, X):
    """The DLT's pose, and per neighbouring pose in ``guesses`` that pose and its centre turned towards X."""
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
    return [st for st in starts if np.all(np.isfinite(st[0]))]


def _p3p_pose(rays, X, threshold, rng, best_fit):
    """Three-point poses in RANSAC, the best refined; kept where its median error beats ``best_fit``'s."""
    n = len(X)
    f = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    best_p3p = None
    for _ in range(60):
        idx = rng.choice(n, size=3, replace=False)
        for Rp, tp in p3p(f[idx], X[idx]):
            Cp = -Rp.T @ tp
            count = int((reprojection_errors(Rp, Cp, X, rays) < threshold).sum())
            if best_p3p is None or count > best_p3p[0]:
                best_p3p = (count, Rp, Cp)
    if best_p3p is not None:
        Rr, Cr = refine_pose(best_p3p[1], best_p3p[2], X, rays)
        err = reprojection_errors(Rr, Cr, X, rays)
        if np.median(err) < best_fit[0]:
            best_fit = (np.median(err), Rr, Cr, err < 5 * threshold)
    return best_fit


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
        _, s, Vt = np.linalg.svd(A, full_matrices=False)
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
    starts = _starting_poses(R, C, guesses, X)
    first = [np.median(reprojection_errors(R0, C0, X, rays)) for R0, C0 in starts]
    starts = [starts[i] for i in np.argsort(first)[:2]]  # refine the two most promising
    for R0, C0 in starts:
        Rr, Cr = refine_pose(R0, C0, X, rays)
        err = reprojection_errors(Rr, Cr, X, rays)
        keep = err < max(5 * threshold, 3 * np.median(err))
        if keep.sum() >= MIN_RESECTION_POINTS:
            Rr, Cr = refine_pose(Rr, Cr, X[keep], rays[keep])
            err = reprojection_errors(Rr, Cr, X, rays)
        score = np.median(err)
        if best_fit is None or score < best_fit[0]:
            best_fit = (score, Rr, Cr, err < 5 * threshold)
    if best_fit[0] > threshold / 3:  # neither the DLT nor a neighbour's pose: three-point poses in RANSAC
        best_fit = _p3p_pose(rays, X, threshold, rng, best_fit)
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
        _, R, t = similarity(P, Q, with_scale=False)
        out.append((R, t))
    return out


def reprojection_errors(R, C, X, rays):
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
            R_new = rotation_from_vector(delta[:3]) @ R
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
