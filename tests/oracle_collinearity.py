"""Independent test oracle: bundle adjustment in the physical (collinearity) parametrisation.

Written from first principles, separately from the production (DLT) adjustment, so that
its results can be checked against this one.  Nothing here imports the production
adjustment; only numpy, scipy, pandas (and threadpoolctl) are used.

Model (eq. 2.1 of the paper, the project's sign conventions): for a point P seen from a
station with projection centre C and rotation T (rows t0, t1, t2; T proper, rows minus the
image right, minus the image up and minus the viewing direction)::

    d = P - C,   u = T d,   x = xp + c u0 / u2,   y = yp + c u1 / u2     (u2 < 0 in front)

Interior orientation (c, xp, yp) per station is held fixed; no lens distortion.

Unknowns: per station the projection centre and a rotation vector w (increment from the start
rotation T0: ``T = exp([w]x) T0``), per point X, Y, Z.

Datum (minimal constraints): the 6 exterior orientation parameters of ``fixed_station``
(default: the first station) are held at their start values.  Without distances the scale is
held as well: the centre of the *scale station* is parametrised on the sphere about the fixed
centre whose radius is the start distance between the two centres (2 free parameters instead
of 3), so that this distance is held exactly.  The default scale station is the one whose
start centre is FARTHEST from the fixed one -- not "the second station": in this project's
surveys all plates of a camera site share (almost) the same centre, so the first two stations
are ~0 m apart and that distance cannot carry the scale.  With distances the scale comes
from them (rank defect 6).  Free unknowns: 6 (m - 1) + 3 n, less 1 without distances;
redundancy = 2 N_image + N_distances - free unknowns.

Weights: each image observation is whitened by the inverse Cholesky factor of its 2x2
covariance ``[[sx^2, rho sx sy], [rho sx sy, sy^2]]``, each distance by its sigma.

Solver: ``scipy.optimize.least_squares`` (method ``trf``, analytic sparse Jacobian, ``lsmr``
trust-region solver with tight inner tolerances, ftol = xtol = gtol = 1e-15) on block-
preconditioned variables (x = B z, each station's and each point's unknowns whitened by its
own normal-matrix block at the start -- a linear change of variables, same minimum; without
it lsmr needs thousands of inner iterations per step), then Gauss-Newton polishing with a
sparse direct solve of the normal equations until the remaining step, measured in the
unknowns' own a-priori sigma, is below 1e-8 (reached: ~1e-9 to 1e-10).

Before solving, the normal matrix at the start values is checked for a rank defect beyond the
datum (reduced station matrix, Jacobi-scaled: healthy networks ~1e-6, singular ones ~1e-11);
a singular network raises ValueError naming the stations of the weak mode.
"""

from __future__ import annotations

import time

import numpy as np
import pandas as pd
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.optimize import least_squares
from threadpoolctl import threadpool_limits

R_COLS = [f"r{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)]


# ---------------------------------------------------------------------------------------------
# rotations


def skew(v):
    """[v]x for (..., 3) arrays: skew(v) @ a == cross(v, a)."""
    v = np.asarray(v, float)
    z = np.zeros(v.shape[:-1])
    return np.stack([np.stack([z, -v[..., 2], v[..., 1]], -1),
                     np.stack([v[..., 2], z, -v[..., 0]], -1),
                     np.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def rodrigues(w):
    """exp([w]x) for (m, 3) rotation vectors, (m, 3, 3)."""
    w = np.atleast_2d(np.asarray(w, float))
    th = np.linalg.norm(w, axis=1)
    K = skew(w)
    K2 = K @ K
    small = th < 1e-5
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th ** 2 / 6.0 + th ** 4 / 120.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th ** 2 / 24.0 + th ** 4 / 720.0, (1.0 - np.cos(ths)) / ths ** 2)
    return np.eye(3) + a[:, None, None] * K + b[:, None, None] * K2


def left_jacobian(w):
    """J_l(w) of SO(3): d(exp([w]x)) exp([w]x)^T = [J_l(w) dw]x, (m, 3, 3)."""
    w = np.atleast_2d(np.asarray(w, float))
    th = np.linalg.norm(w, axis=1)
    K = skew(w)
    K2 = K @ K
    small = th < 1e-4
    ths = np.where(small, 1.0, th)
    a = np.where(small, 0.5 - th ** 2 / 24.0 + th ** 4 / 720.0, (1.0 - np.cos(ths)) / ths ** 2)
    b = np.where(small, 1.0 / 6.0 - th ** 2 / 120.0 + th ** 4 / 5040.0, (ths - np.sin(ths)) / ths ** 3)
    return np.eye(3) + a[:, None, None] * K + b[:, None, None] * K2


def nearest_rotation(M):
    """Closest proper rotation (Frobenius) to each (3, 3) matrix; raises if det < 0."""
    u, _, vt = np.linalg.svd(np.asarray(M, float))
    R = u @ vt
    if np.any(np.linalg.det(R) < 0):
        raise ValueError("start rotation is not proper (det < 0): the rows of T must be "
                         "-right, -up, -view (det +1)")
    return R


# ---------------------------------------------------------------------------------------------
# similarity transform


def similarity_align(source_xyz, target_xyz, scale=True):
    """Least-squares similarity (Umeyama 1991) of ``source`` onto ``target``, both (n, 3).

    Minimises sum |s R source_i + t - target_i|^2 over the rotation R (proper), the
    translation t and (``scale=True``) the scale s; s = 1 with ``scale=False``.

    Returns
    -------
    aligned : (n, 3) ndarray, s R source + t
    params : dict with ``R`` (3, 3), ``t`` (3,), ``s``, ``rms`` (of aligned - target)
    """
    A = np.asarray(source_xyz, float)
    B = np.asarray(target_xyz, float)
    if A.shape != B.shape or A.ndim != 2 or A.shape[1] != 3:
        raise ValueError("source and target must both be (n, 3)")
    ma, mb = A.mean(0), B.mean(0)
    a, b = A - ma, B - mb
    H = b.T @ a / len(A)  # cross covariance
    U, S, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / np.mean(np.sum(a * a, 1))) if scale else 1.0
    t = mb - s * R @ ma
    aligned = s * A @ R.T + t
    rms = float(np.sqrt(np.mean(np.sum((aligned - B) ** 2, 1))))
    return aligned, {"R": R, "t": t, "s": s, "rms": rms}


# ---------------------------------------------------------------------------------------------
# the adjustment problem


class Problem:
    """Residuals and analytic sparse Jacobian of the whitened collinearity problem.

    The parameter vector x holds only the free unknowns: for each free station the centre
    (3) or, for the scale station, 2 tangent-plane coordinates of the centre on its sphere,
    then the rotation-vector increment (3); then X, Y, Z of every point.  x = 0 is the start.
    """

    def __init__(self, obs, interior, start_stations, start_points, distances=None, fixed_station=None,
                 scale_station=None):
        obs = obs.copy()
        obs["station"] = obs["station"].astype(str).str.strip()
        obs["point"] = obs["point"].astype(str).str.strip()
        st = start_stations.copy()
        st["station"] = st["station"].astype(str).str.strip()
        pts = start_points.copy()
        pts["point"] = pts["point"].astype(str).str.strip()
        inter = interior.copy()
        inter["station"] = inter["station"].astype(str).str.strip()

        self.station_ids = st["station"].to_numpy()
        self.point_ids = pts["point"].to_numpy()
        if len(set(self.station_ids)) != len(self.station_ids) or len(set(self.point_ids)) != len(self.point_ids):
            raise ValueError("duplicate station or point identifiers")
        m, n = len(self.station_ids), len(self.point_ids)
        s_index = pd.Index(self.station_ids)
        p_index = pd.Index(self.point_ids)
        self.si = s_index.get_indexer(obs["station"])
        self.pi = p_index.get_indexer(obs["point"])
        if (self.si < 0).any() or (self.pi < 0).any():
            raise ValueError("observations refer to stations or points without start values")
        rays = np.bincount(self.pi, minlength=n)
        if (rays < 2).any():
            raise ValueError(f"points seen on fewer than 2 images: {list(self.point_ids[rays < 2][:10])}")

        inter = inter.set_index("station").reindex(self.station_ids)
        if inter[["c", "xp", "yp"]].isna().any().any():
            raise ValueError("interior orientation missing for some station")
        self.c = inter["c"].to_numpy(float)
        self.xp = inter["xp"].to_numpy(float)
        self.yp = inter["yp"].to_numpy(float)

        self.xy_obs = obs[["x", "y"]].to_numpy(float)
        sx = obs["sigma_x"].to_numpy(float)
        sy = obs["sigma_y"].to_numpy(float)
        rho = obs["rho_xy"].to_numpy(float) if "rho_xy" in obs else np.zeros(len(obs))
        rho = np.nan_to_num(rho)
        if (sx <= 0).any() or (sy <= 0).any() or (np.abs(rho) >= 1).any():
            raise ValueError("need sigma_x, sigma_y > 0 and |rho_xy| < 1")
        q = np.sqrt(1.0 - rho ** 2)
        # W = L^-1 with L the Cholesky factor of the covariance: w = W v, w.w = v' Sigma^-1 v
        self.W = np.zeros((len(obs), 2, 2))
        self.W[:, 0, 0] = 1.0 / sx
        self.W[:, 1, 0] = -rho / (sx * q)
        self.W[:, 1, 1] = 1.0 / (sy * q)
        self.obs_station = obs["station"].to_numpy()
        self.obs_point = obs["point"].to_numpy()

        self.C0 = st[["Xc", "Yc", "Zc"]].to_numpy(float)
        self.T0 = nearest_rotation(st[R_COLS].to_numpy(float).reshape(m, 3, 3))
        self.P0 = pts[["X", "Y", "Z"]].to_numpy(float)

        if distances is not None and len(distances):
            d = distances.copy()
            ia = p_index.get_indexer(d["from"].astype(str).str.strip())
            ib = p_index.get_indexer(d["to"].astype(str).str.strip())
            if (ia < 0).any() or (ib < 0).any():
                raise ValueError("distances refer to unknown points")
            self.da, self.db = ia, ib
            self.d_obs = d["distance"].to_numpy(float)
            self.d_sigma = d["sigma"].to_numpy(float)
        else:
            self.da = self.db = np.zeros(0, int)
            self.d_obs = self.d_sigma = np.zeros(0)
        self.has_scale = len(self.d_obs) > 0

        fixed = self.station_ids[0] if fixed_station is None else str(fixed_station).strip()
        if fixed not in set(self.station_ids):
            raise ValueError(f"fixed_station {fixed!r} not among the stations")
        self.fixed = int(s_index.get_loc(fixed))
        self.scale_station = None
        if not self.has_scale:
            if scale_station is None:
                # farthest start centre from the fixed one: exposures from one camera site
                # share (nearly) the same centre, so "the second station" may be ~0 m away
                dist = np.linalg.norm(self.C0 - self.C0[self.fixed], axis=1)
                self.scale_station = int(np.argmax(dist))
            else:
                scale_station = str(scale_station).strip()
                if scale_station not in set(self.station_ids) or scale_station == fixed:
                    raise ValueError(f"scale_station {scale_station!r} invalid")
                self.scale_station = int(s_index.get_loc(scale_station))
            r = self.C0[self.scale_station] - self.C0[self.fixed]
            self.radius = float(np.linalg.norm(r))
            if self.radius == 0:
                raise ValueError("scale station coincides with the fixed station")
            self.u0 = r / self.radius
            # orthonormal tangent basis at u0
            e = np.eye(3)[np.argmin(np.abs(self.u0))]
            e1 = np.cross(self.u0, e)
            e1 /= np.linalg.norm(e1)
            self.E = np.column_stack([e1, np.cross(self.u0, e1)])

        # column layout
        self.centre_cols = -np.ones((m, 3), int)  # -1: not a free parameter
        self.rot_cols = -np.ones((m, 3), int)
        col = 0
        for k in range(m):
            if k == self.fixed:
                continue
            nc = 2 if k == self.scale_station else 3
            self.centre_cols[k, :nc] = np.arange(col, col + nc)
            col += nc
            self.rot_cols[k] = np.arange(col, col + 3)
            col += 3
        self.n_station_params = col
        self.point_cols = col + np.arange(3 * n).reshape(n, 3)
        self.n_params = col + 3 * n
        self.n_obs = 2 * len(self.xy_obs) + len(self.d_obs)
        self.m, self.n = m, n

    # -- parameters -> geometry -------------------------------------------------------------

    def unpack(self, x):
        """Centres (m, 3), rotations (m, 3, 3), rotation vectors (m, 3), points (n, 3)."""
        x = np.asarray(x, float)
        C = self.C0.copy()
        w = np.zeros((self.m, 3))
        free = [k for k in range(self.m) if k != self.fixed]
        for k in free:
            if k == self.scale_station:
                v = self.u0 + self.E @ x[self.centre_cols[k, :2]]
                C[k] = self.C0[self.fixed] + self.radius * v / np.linalg.norm(v)
            else:
                C[k] = self.C0[k] + x[self.centre_cols[k]]
            w[k] = x[self.rot_cols[k]]
        T = rodrigues(w) @ self.T0
        P = self.P0 + x[self.point_cols.ravel()].reshape(self.n, 3)
        return C, T, w, P

    def project(self, C, T, P):
        d = P[self.pi] - C[self.si]
        u = np.einsum("kij,kj->ki", T[self.si], d)
        cc = self.c[self.si]
        xy = np.column_stack([self.xp[self.si] + cc * u[:, 0] / u[:, 2],
                              self.yp[self.si] + cc * u[:, 1] / u[:, 2]])
        return xy, u

    def residuals(self, x):
        """Whitened residuals, computed minus observed (image rows x, y interleaved, then distances)."""
        C, T, w, P = self.unpack(x)
        xy, _ = self.project(C, T, P)
        f_img = np.einsum("kij,kj->ki", self.W, xy - self.xy_obs).ravel()
        if self.has_scale:
            dist = np.linalg.norm(P[self.da] - P[self.db], axis=1)
            return np.concatenate([f_img, (dist - self.d_obs) / self.d_sigma])
        return f_img

    def jacobian(self, x):
        """Analytic sparse Jacobian (csr) of :meth:`residuals`."""
        C, T, w, P = self.unpack(x)
        xy, u = self.project(C, T, P)
        N = len(u)
        cc = self.c[self.si]
        # d(x, y)/du, (N, 2, 3)
        dxy_du = np.zeros((N, 2, 3))
        dxy_du[:, 0, 0] = cc / u[:, 2]
        dxy_du[:, 0, 2] = -cc * u[:, 0] / u[:, 2] ** 2
        dxy_du[:, 1, 1] = cc / u[:, 2]
        dxy_du[:, 1, 2] = -cc * u[:, 1] / u[:, 2] ** 2
        Wd = self.W @ dxy_du  # whitened, (N, 2, 3)
        Ts = T[self.si]
        A_P = Wd @ Ts  # d f / d P
        A_C = -A_P  # d f / d C (cartesian)
        # u = exp([w]) T0 d: du = [J_l dw]x u = -[u]x J_l dw
        Jl = left_jacobian(w)[self.si]
        A_w = Wd @ (-skew(u) @ Jl)

        rows, cols, vals = [], [], []
        row_x = 2 * np.arange(N)

        def put(block, colidx):  # block (N, 2, k), colidx (N, k)
            ok = colidx >= 0
            for r in (0, 1):
                rr = np.broadcast_to((row_x + r)[:, None], colidx.shape)
                rows.append(rr[ok])
                cols.append(colidx[ok])
                vals.append(block[:, r, :][ok])

        put(A_P, self.point_cols[self.pi])
        # centres
        cen_cols = self.centre_cols[self.si]
        A_Cp = A_C.copy()
        if self.scale_station is not None:
            k = self.scale_station
            sel = self.si == k
            v = self.u0 + self.E @ x[self.centre_cols[k, :2]]
            nv = np.linalg.norm(v)
            nn = v / nv
            dC_dab = self.radius * (np.eye(3) - np.outer(nn, nn)) / nv @ self.E  # (3, 2)
            A_Cp[sel, :, :2] = A_C[sel] @ dC_dab
            A_Cp[sel, :, 2] = 0.0
        put(A_Cp, cen_cols)
        put(A_w, self.rot_cols[self.si])

        if self.has_scale:
            diff = P[self.da] - P[self.db]
            g = diff / np.linalg.norm(diff, axis=1)[:, None] / self.d_sigma[:, None]
            r0 = 2 * N + np.arange(len(self.d_obs))
            for sign, idx in ((1.0, self.da), (-1.0, self.db)):
                rows.append(np.repeat(r0, 3))
                cols.append(self.point_cols[idx].ravel())
                vals.append((sign * g).ravel())
        rows = np.concatenate(rows)
        cols = np.concatenate(cols)
        vals = np.concatenate(vals)
        return sp.csr_matrix((vals, (rows, cols)), shape=(self.n_obs, self.n_params))


# ---------------------------------------------------------------------------------------------


def _polish(problem, x, max_iter=30, tol=1e-8):
    """Finish what least_squares started: Gauss-Newton / Levenberg-Marquardt steps with a
    sparse direct solve of the normal equations ``(N + lam diag N) dx = -J'f``.

    A step is measured in the unknowns' own a-priori precision, ``sqrt(dx' N dx)`` (units of
    sigma).  Once the Gauss-Newton step is small (< 0.01 sigma: well inside the quadratic
    region) it is taken without comparing costs, which are at round-off there; iteration
    stops when it drops below ``tol`` or stops shrinking (round-off floor, typically 1e-9 to
    1e-8 sigma).  Farther out, Levenberg-Marquardt with cost comparison.

    Returns x, the number of iterations and the size of the last step (sigma units).
    """
    n_iter, lam, prev, step = 0, 0.0, np.inf, np.inf
    f = problem.residuals(x)
    cost = f @ f
    for _ in range(max_iter):
        J = problem.jacobian(x)
        N = (J.T @ J).tocsc()
        g = J.T @ f
        A = N + sp.diags(lam * N.diagonal()) if lam > 0 else N
        dx = -spla.splu(A.tocsc(), permc_spec="COLAMD").solve(g)
        n_iter += 1
        step = float(np.sqrt(max(dx @ (N @ dx), 0.0)))
        if lam == 0 and step < 1e-2:
            x = x + dx
            f = problem.residuals(x)
            cost = f @ f
            if step < tol or (step < 1e-6 and step > 0.5 * prev):
                break
            prev = step
            continue
        f_new = problem.residuals(x + dx)
        cost_new = f_new @ f_new
        if cost_new <= cost:
            x, f, cost = x + dx, f_new, cost_new
            lam = 0.0 if lam <= 1e-6 else lam / 10.0
        else:
            lam = 1e-6 if lam == 0 else lam * 10.0
    return x, n_iter, step


def network_rank_check(problem, J):
    """Smallest eigenvalues of the normal matrix, Jacobi-scaled, by blocks.

    N = [[A, B], [B', C]] (stations, points; C block-diagonal 3x3) is positive definite iff
    every point block C_k is and the reduced station matrix S = A - B C^-1 B' is.  Returns
    (smallest scaled eigenvalue of the point blocks, that of S, the eigenvector of S, the
    station unknowns' station indices); values near 1e-16 mean a rank defect beyond the datum.
    """
    N = (J.T @ J).tocsr()
    ns = problem.n_station_params
    pc = problem.point_cols
    Cb = np.stack([N[c][:, c].toarray() for c in pc])  # (n, 3, 3)
    dc = np.sqrt(np.einsum("kii->ki", Cb))
    Cs = Cb / dc[:, :, None] / dc[:, None, :]
    with threadpool_limits(1):
        point_min = float(np.linalg.eigvalsh(Cs)[:, 0].min())
        Cinv = np.linalg.inv(Cb)
        rows = np.repeat(pc - ns, 3, axis=1).ravel()
        cols = np.tile(pc - ns, (1, 3)).ravel()
        Ci = sp.csr_matrix((Cinv.reshape(len(pc), 9).ravel(), (rows, cols)), shape=(3 * len(pc),) * 2)
        A = N[:ns][:, :ns].toarray()
        B = N[:ns][:, ns:]
        S = A - (B @ Ci @ B.T).toarray()
        d = np.sqrt(np.clip(np.diag(S), 1e-300, None))
        lam, V = np.linalg.eigh(S / d[:, None] / d[None, :])
    owner = np.empty(ns, int)
    for k in range(problem.m):
        for c in np.concatenate([problem.centre_cols[k], problem.rot_cols[k]]):
            if c >= 0:
                owner[c] = k
    return point_min, float(lam[0]), V[:, 0], owner


RANK_TOLERANCE = 1e-9  # healthy simulated networks: ~1e-6; singular ones: ~1e-11 (round-off)


def _raise_if_singular(problem, J, where):
    point_min, station_min, v, owner = network_rank_check(problem, J)
    if point_min < RANK_TOLERANCE:
        raise ValueError(f"network singular {where}: a point is not intersected (rays without parallax)")
    if station_min < RANK_TOLERANCE:
        names = list(dict.fromkeys(problem.station_ids[owner[np.argsort(-np.abs(v))[:6]]]))
        raise ValueError(f"network singular beyond the datum {where} (scaled eigenvalue {station_min:.1e}); "
                         f"weak mode dominated by stations {names}")
    return point_min, station_min


def _block_preconditioner(problem, J):
    """Block-diagonal B with B_k' N_kk B_k = I for each station's and each point's unknowns."""
    N = (J.T @ J).tocsr()
    blocks = []
    for k in range(problem.m):
        cols = np.concatenate([problem.centre_cols[k], problem.rot_cols[k]])
        cols = cols[cols >= 0]
        if len(cols):
            blocks.append(cols)
    blocks += list(problem.point_cols)
    rows, cols, vals = [], [], []
    for c in blocks:
        Nkk = N[c][:, c].toarray()
        Nkk = Nkk + np.eye(len(c)) * 1e-12 * np.trace(Nkk)
        L = np.linalg.cholesky(Nkk)
        Bk = np.linalg.inv(L).T
        rows.append(np.repeat(c, len(c)))
        cols.append(np.tile(c, len(c)))
        vals.append(Bk.ravel())
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(problem.n_params, problem.n_params))


def adjust_collinearity(obs, interior, start_stations, start_points, distances=None, fixed_station=None,
                        *, scale_station=None, check_rank=True, max_nfev=None, verbose=0) -> dict:
    """Weighted least-squares bundle adjustment in the physical parametrisation (see module doc).

    Parameters
    ----------
    obs : DataFrame station, point, x, y, sigma_x, sigma_y[, rho_xy] (mm)
    interior : DataFrame station, c, xp, yp (mm), held fixed
    start_stations : DataFrame station, Xc, Yc, Zc, r11..r33
    start_points : DataFrame point, X, Y, Z (every point must be seen on >= 2 images)
    distances : optional DataFrame from, to, distance, sigma (m)
    fixed_station : station whose 6 exterior orientation parameters are held (default: first)
    scale_station : (keyword; no distances only) station whose centre's distance from the
        fixed centre is held (default: the farthest start centre)
    check_rank : raise ValueError if the network is singular beyond the datum (default True)
    max_nfev : cap for least_squares (default 100)

    Start rotations are replaced by the nearest proper rotation (SVD) before use.

    Returns
    -------
    dict with ``points`` (point, X, Y, Z; start_points order), ``stations`` (station, Xc,
    Yc, Zc, r11..r33; start_stations order), ``sigma0`` (sqrt(2 cost / redundancy)),
    ``redundancy``, ``nfev`` (of least_squares), ``cost`` (0.5 * sum of squared whitened
    residuals, image and distance observations), ``residuals`` (station, point, vx, vy, mm,
    observed - computed; obs order), plus ``distance_residuals`` (from, to, v, m, observed -
    computed), ``jacobian`` (whitened, scipy.sparse, at the solution; rows x0, y0, x1, y1, ...
    then distances; columns = free unknowns), ``point_columns`` ((n, 3) column indices of the
    points' X, Y, Z), ``gradient_norm`` (max |J' f|), ``gn_iterations`` and
    ``last_step_sigma`` of the polishing, ``fixed_station``, ``scale_station`` (None with
    distances), ``status``/``message`` of least_squares, ``rank_check`` (smallest scaled
    eigenvalues: point blocks, reduced station matrix), ``seconds``.
    """
    t0 = time.perf_counter()
    pb = Problem(obs, interior, start_stations, start_points, distances, fixed_station, scale_station)
    redundancy = pb.n_obs - pb.n_params
    if redundancy <= 0:
        raise ValueError(f"no redundancy ({pb.n_obs} observations, {pb.n_params} unknowns)")
    # least_squares works on z, x = B z, B block-diagonal (each station's and each point's
    # unknowns whitened by their own normal-matrix block at the start): a linear change of
    # variables that leaves the minimum unchanged and makes lsmr's inner solves converge
    J0 = pb.jacobian(np.zeros(pb.n_params))
    if check_rank:
        _raise_if_singular(pb, J0, "at the start values")
    B = _block_preconditioner(pb, J0)
    res = least_squares(lambda z: pb.residuals(B @ z), np.zeros(pb.n_params),
                        jac=lambda z: (pb.jacobian(B @ z) @ B).tocsr(), method="trf",
                        ftol=1e-15, xtol=1e-15, gtol=1e-15, tr_solver="lsmr",
                        tr_options={"atol": 1e-12, "btol": 1e-12, "maxiter": 10 * pb.n_params},
                        max_nfev=max_nfev if max_nfev is not None else 100, verbose=verbose)
    x, gn_iter, last_step = _polish(pb, B @ res.x)
    f = pb.residuals(x)
    J = pb.jacobian(x)
    rank = network_rank_check(pb, J)[:2] if check_rank else (np.nan, np.nan)
    cost = 0.5 * float(f @ f)
    C, T, _, P = pb.unpack(x)
    xy, u = pb.project(C, T, P)
    if (u[:, 2] >= 0).any():
        raise RuntimeError("solution has points behind a camera")
    v = pb.xy_obs - xy
    points = pd.DataFrame({"point": pb.point_ids, "X": P[:, 0], "Y": P[:, 1], "Z": P[:, 2]})
    stations = pd.DataFrame({"station": pb.station_ids, "Xc": C[:, 0], "Yc": C[:, 1], "Zc": C[:, 2]})
    for k, name in enumerate(R_COLS):
        stations[name] = T[:, k // 3, k % 3]
    residuals = pd.DataFrame({"station": pb.obs_station, "point": pb.obs_point, "vx": v[:, 0], "vy": v[:, 1]})
    if pb.has_scale:
        dist = np.linalg.norm(P[pb.da] - P[pb.db], axis=1)
        dres = pd.DataFrame({"from": pb.point_ids[pb.da], "to": pb.point_ids[pb.db], "v": pb.d_obs - dist})
    else:
        dres = pd.DataFrame(columns=["from", "to", "v"])
    return {
        "points": points,
        "stations": stations,
        "sigma0": float(np.sqrt(2 * cost / redundancy)),
        "redundancy": int(redundancy),
        "nfev": int(res.nfev),
        "cost": cost,
        "residuals": residuals,
        "distance_residuals": dres,
        "jacobian": J,
        "point_columns": pb.point_cols,
        "gradient_norm": float(np.max(np.abs(J.T @ f))),
        "gn_iterations": gn_iter,
        "last_step_sigma": last_step,
        "fixed_station": pb.station_ids[pb.fixed],
        "scale_station": None if pb.scale_station is None else pb.station_ids[pb.scale_station],
        "status": int(res.status),
        "message": res.message,
        "rank_check": rank,
        "seconds": time.perf_counter() - t0,
    }


def point_covariance(result, sigma0=1.0):
    """Covariance (3n, 3n) of the adjusted points in the minimal-constraint datum.

    ``sigma0**2 * [(J' J)^-1]`` restricted to the points (ordered X1, Y1, Z1, X2, ...), with J
    the whitened Jacobian in ``result``; ``sigma0 = 1`` uses the a-priori weights.
    Dense; meant for test-sized problems (a few thousand unknowns).
    """
    J = result["jacobian"]
    cols = result["point_columns"].ravel()
    with threadpool_limits(1):  # BLAS threads only contend on these sizes
        if J.shape[1] <= 4000:
            Q = np.linalg.inv((J.T @ J).toarray())[np.ix_(cols, cols)]
        else:
            N = (J.T @ J).tocsc()
            E = np.zeros((N.shape[0], len(cols)))
            E[cols, np.arange(len(cols))] = 1.0
            Q = spla.splu(N, permc_spec="COLAMD").solve(E)[cols]
    return sigma0 ** 2 * 0.5 * (Q + Q.T)


def similarity_projector(xyz, scale=True):
    """Projector (3n, 3n) onto the complement of the similarity directions at ``xyz``.

    To first order, aligning a perturbed copy xyz + e of ``xyz`` onto ``xyz`` by
    :func:`similarity_align` leaves the residual ``P e``; hence the expected sum of squared
    aligned errors is ``trace(P Sigma P)`` for an error covariance Sigma.
    """
    X = np.asarray(xyz, float)
    n = len(X)
    Xc = X - X.mean(0)
    cols = []
    for k in range(3):  # translations
        t = np.zeros((n, 3))
        t[:, k] = 1.0
        cols.append(t.ravel())
    for k in range(3):  # rotations: e_k x X
        cols.append(np.cross(np.eye(3)[k], Xc).ravel())
    if scale:
        cols.append(Xc.ravel())
    H = np.column_stack(cols)
    Qh, _ = np.linalg.qr(H)
    return np.eye(3 * n) - Qh @ Qh.T
