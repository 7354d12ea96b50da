"""Independent test oracle: self-calibrating bundle adjustment, physical (collinearity) model.

Written from first principles, separately from the production adjustment; only numpy, scipy
and pandas are used (nothing from ``pipeline``).

Model
-----
Projection (eq. 2.1, the project's sign conventions): for a point P seen from a station with
centre C and proper rotation T (rows: minus image right, minus image up, minus viewing
direction)::

    d = P - C,   u = T d,   x_proj = xp + c u0 / u2,   y_proj = yp + c u1 / u2   (u2 < 0 in front)

Lens distortion (eq. 3.1): the correction is ADDED TO THE MEASURED plate coordinates (x, y)
to give the projective ones; with xb = x - xp, yb = y - yp, r2 = xb^2 + yb^2,
R = K1 r2 + K2 r2^2 + K3 r2^3::

    dx = xb R + P1 (r2 + 2 xb^2) + 2 P2 xb yb
    dy = yb R + 2 P1 xb yb + P2 (r2 + 2 yb^2)
    x + dx = x_proj,   y + dy = y_proj

so the distortion is evaluated at the MEASURED coordinates and depends on xp, yp.  The
residual reported is ``v = (x + dx) - x_proj`` (corrected observation minus computed).
One set K1..P2 for all stations; terms not listed in ``terms`` are held at 0.

Interior: ``"per-camera"`` -- one c, xp, yp for all stations; ``"per-station"`` -- c, xp, yp
free for every station.  Both estimated.

Unknowns (x = 0 is the start): per free station the centre (3; 2 for the scale station, see
below) and a rotation-vector increment w (``T = exp([w]x) T0``); per point X, Y, Z; the
interior (3 or 3 m); the listed distortion terms.

Datum (minimal): the 6 EO parameters of the first station are held.  Without distances the
distance from the first station's centre to the centre FARTHEST from it is held too (that
centre moves on a sphere: 2 tangent-plane parameters).  Not "the second station": all plates
of a camera site share a centre.  With distances the scale comes from them.

Weights: image observations whitened by the inverse Cholesky factor of their 2x2 covariance
``[[sx^2, rho sx sy], [rho sx sy, sy^2]]``; distances by their sigma.

Solver: scipy.optimize.least_squares (trf, analytic sparse Jacobian, lsmr, tolerances 1e-15)
on block-preconditioned variables, then Gauss-Newton polishing with a sparse direct (LU)
solve of the normal equations until the step (in a-priori sigma units) is < 1e-9 or stops
shrinking.  Standard deviations: sigma0^2 * diag(N^-1), N = J'J of the free unknowns (the
datum is removed by construction: held parameters are not in J).
"""

from __future__ import annotations

import time

import numpy as np
import pandas as pd
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.optimize import least_squares

R_COLS = [f"r{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)]
ALL_TERMS = ("K1", "K2", "K3", "P1", "P2")


# ---------------------------------------------------------------------------------------------
# SO(3) helpers


def _skew(v):
    v = np.asarray(v, float)
    z = np.zeros(v.shape[:-1])
    return np.stack([np.stack([z, -v[..., 2], v[..., 1]], -1),
                     np.stack([v[..., 2], z, -v[..., 0]], -1),
                     np.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def _expm_so3(w):
    w = np.atleast_2d(np.asarray(w, float))
    th = np.linalg.norm(w, axis=1)
    K = _skew(w)
    small = th < 1e-5
    t = np.where(small, 1.0, th)
    a = np.where(small, 1 - th ** 2 / 6 + th ** 4 / 120, np.sin(t) / t)
    b = np.where(small, 0.5 - th ** 2 / 24 + th ** 4 / 720, (1 - np.cos(t)) / t ** 2)
    return np.eye(3) + a[:, None, None] * K + b[:, None, None] * (K @ K)


def _left_jac_so3(w):
    """J_l(w): d exp([w]x) exp([w]x)' = [J_l dw]x."""
    w = np.atleast_2d(np.asarray(w, float))
    th = np.linalg.norm(w, axis=1)
    K = _skew(w)
    small = th < 1e-4
    t = np.where(small, 1.0, th)
    a = np.where(small, 0.5 - th ** 2 / 24 + th ** 4 / 720, (1 - np.cos(t)) / t ** 2)
    b = np.where(small, 1 / 6 - th ** 2 / 120 + th ** 4 / 5040, (t - np.sin(t)) / t ** 3)
    return np.eye(3) + a[:, None, None] * K + b[:, None, None] * (K @ K)


def _proper(M):
    u, _, vt = np.linalg.svd(np.asarray(M, float))
    R = u @ vt
    if np.any(np.linalg.det(R) < 0):
        raise ValueError("start rotation not proper (det < 0)")
    return R


# ---------------------------------------------------------------------------------------------


def distortion_correction(x, y, xp, yp, coef):
    """(dx, dy) of eq. 3.1 at measured (x, y); coef: mapping of K1..P2 (missing = 0)."""
    k1, k2, k3, p1, p2 = (float(coef.get(k, 0.0)) for k in ALL_TERMS)
    xb, yb = np.asarray(x, float) - xp, np.asarray(y, float) - yp
    r2 = xb * xb + yb * yb
    R = r2 * (k1 + r2 * (k2 + r2 * k3))
    return (xb * R + p1 * (r2 + 2 * xb * xb) + 2 * p2 * xb * yb,
            yb * R + 2 * p1 * xb * yb + p2 * (r2 + 2 * yb * yb))


class SelfCalProblem:
    """Whitened residuals f = W (x_proj - (x_meas + d)) and their analytic sparse Jacobian."""

    def __init__(self, obs, start_stations, start_points, start_interior, distances, terms, interior):
        if interior not in ("per-camera", "per-station"):
            raise ValueError("interior must be 'per-camera' or 'per-station'")
        terms = tuple(terms)
        if any(t not in ALL_TERMS for t in terms) or len(set(terms)) != len(terms):
            raise ValueError(f"terms must be distinct names among {ALL_TERMS}")
        self.terms = terms
        self.term_idx = [ALL_TERMS.index(t) for t in terms]
        self.mode = interior

        obs = obs.copy()
        obs["station"] = obs["station"].astype(str).str.strip()
        obs["point"] = obs["point"].astype(str).str.strip()
        st = start_stations.copy()
        st["station"] = st["station"].astype(str).str.strip()
        pts = start_points.copy()
        pts["point"] = pts["point"].astype(str).str.strip()
        self.station_ids = st["station"].to_numpy()
        self.point_ids = pts["point"].to_numpy()
        if len(set(self.station_ids)) < len(self.station_ids) or len(set(self.point_ids)) < len(self.point_ids):
            raise ValueError("duplicate station or point identifiers")
        m, n = len(self.station_ids), len(self.point_ids)
        self.m, self.n = m, n
        s_index, p_index = pd.Index(self.station_ids), pd.Index(self.point_ids)
        self.si = s_index.get_indexer(obs["station"])
        self.pi = p_index.get_indexer(obs["point"])
        if (self.si < 0).any() or (self.pi < 0).any():
            raise ValueError("observations refer to stations or points without start values")
        if (np.bincount(self.pi, minlength=n) < 2).any():
            raise ValueError("some points are seen on fewer than 2 images")
        if (np.bincount(self.si, minlength=m) == 0).any():
            raise ValueError("some stations have no observations")

        self.xy = obs[["x", "y"]].to_numpy(float)
        sx = obs["sigma_x"].to_numpy(float)
        sy = obs["sigma_y"].to_numpy(float)
        rho = np.nan_to_num(obs["rho_xy"].to_numpy(float)) if "rho_xy" in obs else np.zeros(len(obs))
        if (sx <= 0).any() or (sy <= 0).any() or (np.abs(rho) >= 1).any():
            raise ValueError("need sigma_x, sigma_y > 0 and |rho_xy| < 1")
        q = np.sqrt(1 - rho ** 2)
        self.W = np.zeros((len(obs), 2, 2))
        self.W[:, 0, 0] = 1 / sx
        self.W[:, 1, 0] = -rho / (sx * q)
        self.W[:, 1, 1] = 1 / (sy * q)
        self.obs_station = obs["station"].to_numpy()
        self.obs_point = obs["point"].to_numpy()

        self.C0 = st[["Xc", "Yc", "Zc"]].to_numpy(float)
        self.T0 = _proper(st[R_COLS].to_numpy(float).reshape(m, 3, 3))
        self.P0 = pts[["X", "Y", "Z"]].to_numpy(float)

        # interior start values
        if interior == "per-camera":
            if isinstance(start_interior, pd.DataFrame):
                raise ValueError("per-camera interior wants scalars c, xp, yp (dict or tuple)")
            if isinstance(start_interior, dict):
                i0 = [start_interior["c"], start_interior["xp"], start_interior["yp"]]
            else:
                i0 = list(start_interior)
            self.I0 = np.asarray(i0, float).reshape(1, 3)
            self.cam_of = np.zeros(len(obs), int)
        else:
            si0 = start_interior.copy()
            si0["station"] = si0["station"].astype(str).str.strip()
            si0 = si0.set_index("station").reindex(self.station_ids)[["c", "xp", "yp"]]
            if si0.isna().any().any():
                raise ValueError("start interior missing for some station")
            self.I0 = si0.to_numpy(float)
            self.cam_of = self.si
        self.n_cam = len(self.I0)

        if distances is not None and len(distances):
            ia = p_index.get_indexer(distances["from"].astype(str).str.strip())
            ib = p_index.get_indexer(distances["to"].astype(str).str.strip())
            if (ia < 0).any() or (ib < 0).any():
                raise ValueError("distances refer to unknown points")
            self.da, self.db = ia, ib
            self.d_obs = distances["distance"].to_numpy(float)
            self.d_sig = distances["sigma"].to_numpy(float)
        else:
            self.da = self.db = np.zeros(0, int)
            self.d_obs = self.d_sig = np.zeros(0)
        self.has_scale = len(self.d_obs) > 0

        self.fixed = 0
        self.scale_station = None
        if not self.has_scale:
            dist = np.linalg.norm(self.C0 - self.C0[0], axis=1)
            self.scale_station = int(np.argmax(dist))
            self.radius = float(dist[self.scale_station])
            if self.radius <= 0:
                raise ValueError("all station centres coincide: no scale")
            self.u0 = (self.C0[self.scale_station] - self.C0[0]) / self.radius
            e = np.eye(3)[np.argmin(np.abs(self.u0))]
            e1 = np.cross(self.u0, e)
            e1 /= np.linalg.norm(e1)
            self.E = np.column_stack([e1, np.cross(self.u0, e1)])

        # columns
        self.cen_cols = -np.ones((m, 3), int)
        self.rot_cols = -np.ones((m, 3), int)
        col = 0
        for k in range(m):
            if k == self.fixed:
                continue
            nc = 2 if k == self.scale_station else 3
            self.cen_cols[k, :nc] = np.arange(col, col + nc)
            col += nc
            self.rot_cols[k] = np.arange(col, col + 3)
            col += 3
        self.n_station_params = col
        self.pt_cols = col + np.arange(3 * n).reshape(n, 3)
        col += 3 * n
        self.int_cols = col + np.arange(3 * self.n_cam).reshape(self.n_cam, 3)
        col += 3 * self.n_cam
        self.dist_cols = col + np.arange(len(terms))
        col += len(terms)
        self.n_params = col
        self.n_obs = 2 * len(self.xy) + len(self.d_obs)

    # -- unpacking ---------------------------------------------------------------------------

    def unpack(self, x):
        x = np.asarray(x, float)
        C = self.C0.copy()
        w = np.zeros((self.m, 3))
        for k in range(self.m):
            if k == self.fixed:
                continue
            if k == self.scale_station:
                v = self.u0 + self.E @ x[self.cen_cols[k, :2]]
                C[k] = self.C0[0] + self.radius * v / np.linalg.norm(v)
            else:
                C[k] = self.C0[k] + x[self.cen_cols[k]]
            w[k] = x[self.rot_cols[k]]
        T = _expm_so3(w) @ self.T0
        P = self.P0 + x[self.pt_cols.ravel()].reshape(self.n, 3)
        I = self.I0 + x[self.int_cols.ravel()].reshape(self.n_cam, 3)
        coef = np.zeros(5)
        coef[self.term_idx] = x[self.dist_cols]
        return C, T, w, P, I, coef

    def _model(self, x):
        C, T, w, P, I, coef = self.unpack(x)
        d = P[self.pi] - C[self.si]
        u = np.einsum("kij,kj->ki", T[self.si], d)
        c, xp, yp = (I[self.cam_of, j] for j in range(3))
        proj = np.column_stack([xp + c * u[:, 0] / u[:, 2], yp + c * u[:, 1] / u[:, 2]])
        dx, dy = distortion_correction(self.xy[:, 0], self.xy[:, 1], xp, yp, dict(zip(ALL_TERMS, coef)))
        corrected = self.xy + np.column_stack([dx, dy])
        return C, T, w, P, I, coef, u, proj, corrected

    def residuals(self, x):
        C, T, w, P, I, coef, u, proj, corrected = self._model(x)
        f = np.einsum("kij,kj->ki", self.W, proj - corrected).ravel()
        if self.has_scale:
            dist = np.linalg.norm(P[self.da] - P[self.db], axis=1)
            f = np.concatenate([f, (dist - self.d_obs) / self.d_sig])
        return f

    def jacobian(self, x):
        C, T, w, P, I, coef, u, proj, corrected = self._model(x)
        N = len(u)
        c, xp, yp = (I[self.cam_of, j] for j in range(3))
        k1, k2, k3, p1, p2 = coef
        # projection part
        dp_du = np.zeros((N, 2, 3))
        dp_du[:, 0, 0] = c / u[:, 2]
        dp_du[:, 0, 2] = -c * u[:, 0] / u[:, 2] ** 2
        dp_du[:, 1, 1] = c / u[:, 2]
        dp_du[:, 1, 2] = -c * u[:, 1] / u[:, 2] ** 2
        Wd = self.W @ dp_du
        A_P = Wd @ T[self.si]
        A_C = -A_P
        A_w = Wd @ (-_skew(u) @ _left_jac_so3(w)[self.si])
        # interior: d proj / d(c, xp, yp) and -d(corr)/d(xp, yp) = +d(corr)/d(xb, yb)
        xb, yb = self.xy[:, 0] - xp, self.xy[:, 1] - yp
        r2 = xb * xb + yb * yb
        R = r2 * (k1 + r2 * (k2 + r2 * k3))
        Rp = k1 + 2 * k2 * r2 + 3 * k3 * r2 * r2  # dR/dr2
        ddx_dxb = R + 2 * xb * xb * Rp + 6 * p1 * xb + 2 * p2 * yb
        ddx_dyb = 2 * xb * yb * Rp + 2 * p1 * yb + 2 * p2 * xb
        ddy_dxb = ddx_dyb
        ddy_dyb = R + 2 * yb * yb * Rp + 2 * p1 * xb + 6 * p2 * yb
        G = np.zeros((N, 2, 3))
        G[:, 0, 0] = u[:, 0] / u[:, 2]
        G[:, 1, 0] = u[:, 1] / u[:, 2]
        G[:, 0, 1] = 1 + ddx_dxb
        G[:, 1, 1] = ddy_dxb
        G[:, 0, 2] = ddx_dyb
        G[:, 1, 2] = 1 + ddy_dyb
        A_I = self.W @ G
        # distortion: f = ... - corr, d corr / d term
        D = np.zeros((N, 2, 5))
        D[:, 0, 0], D[:, 1, 0] = xb * r2, yb * r2
        D[:, 0, 1], D[:, 1, 1] = xb * r2 ** 2, yb * r2 ** 2
        D[:, 0, 2], D[:, 1, 2] = xb * r2 ** 3, yb * r2 ** 3
        D[:, 0, 3], D[:, 1, 3] = r2 + 2 * xb * xb, 2 * xb * yb
        D[:, 0, 4], D[:, 1, 4] = 2 * xb * yb, r2 + 2 * yb * yb
        A_D = -(self.W @ D[:, :, self.term_idx])

        rows, cols, vals = [], [], []
        rx = 2 * np.arange(N)

        def put(block, colidx):
            ok = colidx >= 0
            for r in (0, 1):
                rr = np.broadcast_to((rx + r)[:, None], colidx.shape)
                rows.append(rr[ok])
                cols.append(colidx[ok])
                vals.append(block[:, r, :][ok])

        put(A_P, self.pt_cols[self.pi])
        A_Cp = A_C.copy()
        if self.scale_station is not None:
            k = self.scale_station
            sel = self.si == k
            v = self.u0 + self.E @ x[self.cen_cols[k, :2]]
            nv = np.linalg.norm(v)
            nn = v / nv
            dC = self.radius * (np.eye(3) - np.outer(nn, nn)) / nv @ self.E
            A_Cp[sel, :, :2] = A_C[sel] @ dC
            A_Cp[sel, :, 2] = 0.0
        put(A_Cp, self.cen_cols[self.si])
        put(A_w, self.rot_cols[self.si])
        put(A_I, self.int_cols[self.cam_of])
        if len(self.terms):
            put(A_D, np.broadcast_to(self.dist_cols, (N, len(self.terms))))
        if self.has_scale:
            diff = P[self.da] - P[self.db]
            g = diff / np.linalg.norm(diff, axis=1)[:, None] / self.d_sig[:, None]
            r0 = 2 * N + np.arange(len(self.d_obs))
            for sign, idx in ((1.0, self.da), (-1.0, self.db)):
                rows.append(np.repeat(r0, 3))
                cols.append(self.pt_cols[idx].ravel())
                vals.append((sign * g).ravel())
        return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                             shape=(self.n_obs, self.n_params))

    def blocks(self):
        """Column groups for the block preconditioner."""
        out = []
        for k in range(self.m):
            c = np.concatenate([self.cen_cols[k], self.rot_cols[k]])
            c = c[c >= 0]
            if len(c):
                out.append(c)
        out += list(self.pt_cols)
        out += list(self.int_cols)
        if len(self.terms):
            out.append(self.dist_cols)
        return out


def _preconditioner(pb, J):
    N = (J.T @ J).tocsr()
    rows, cols, vals = [], [], []
    for c in pb.blocks():
        Nkk = N[c][:, c].toarray()
        d = np.sqrt(np.maximum(np.diag(Nkk), 1e-300))
        Ns = Nkk / d[:, None] / d[None, :] + 1e-12 * np.eye(len(c))
        Li = np.linalg.inv(np.linalg.cholesky(Ns))
        Bk = (Li.T) / d[:, None]  # Bk' Nkk Bk ~ I
        rows.append(np.repeat(c, len(c)))
        cols.append(np.tile(c, len(c)))
        vals.append(Bk.ravel())
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(pb.n_params, pb.n_params))


def _solve_normal(N, rhs):
    """Solve N z = rhs (N s.p.d., sparse) with Jacobi scaling and a sparse LU."""
    d = np.sqrt(N.diagonal())
    Ds = sp.diags(1 / d)
    lu = spla.splu((Ds @ N @ Ds).tocsc(), permc_spec="COLAMD")
    if rhs.ndim == 1:
        return lu.solve(rhs / d) / d
    return lu.solve(rhs / d[:, None]) / d[:, None]


def _polish(pb, x, max_iter=40, tol=1e-9):
    f = pb.residuals(x)
    cost = f @ f
    lam, prev, step, it = 0.0, np.inf, np.inf, 0
    for _ in range(max_iter):
        J = pb.jacobian(x)
        N = (J.T @ J).tocsc()
        g = J.T @ f
        A = N + sp.diags(lam * N.diagonal()) if lam > 0 else N
        dx = -_solve_normal(A.tocsc(), g)
        it += 1
        step = float(np.sqrt(max(dx @ (N @ dx), 0.0)))
        if lam == 0 and step < 1e-2:
            x = x + dx
            f = pb.residuals(x)
            cost = f @ f
            if step < tol or (step < 1e-6 and step > 0.5 * prev):
                break
            prev = step
            continue
        f_new = pb.residuals(x + dx)
        c_new = f_new @ f_new
        if c_new <= cost:
            x, f, cost = x + dx, f_new, c_new
            lam = 0.0 if lam <= 1e-6 else lam / 10
        else:
            lam = 1e-6 if lam == 0 else lam * 10
    return x, it, step


def adjust_selfcal(obs, start_stations, start_points, start_interior, distances=None,
                   terms=("K1", "K2", "K3", "P1", "P2"), interior="per-camera", *, max_nfev=100) -> dict:
    """Self-calibrating bundle adjustment (see module docstring).

    Parameters
    ----------
    obs : DataFrame station, point, x, y, sigma_x, sigma_y[, rho_xy]; plate mm (x right, y up,
        origin plate centre)
    start_stations : DataFrame station, Xc, Yc, Zc, r11..r33 (the first row is the datum station)
    start_points : DataFrame point, X, Y, Z (every point on >= 2 images)
    start_interior : per-camera: dict {"c", "xp", "yp"} or tuple (c, xp, yp);
        per-station: DataFrame station, c, xp, yp
    distances : optional DataFrame from, to, distance, sigma (m)
    terms : distortion terms estimated (others held at 0); starting value 0 for all
    interior : "per-camera" or "per-station"

    Returns
    -------
    dict: points, stations, interior (dict c, xp, yp or DataFrame station, c, xp, yp),
    sigma_interior (same shape, a-posteriori), distortion (all five terms), sigma_distortion
    (a-posteriori; 0.0 for held terms), sigma0, redundancy, residuals (station, point, vx, vy,
    mm; v = (x + dx) - x_proj), distance_residuals, cost, nfev, gn_iterations,
    last_step_sigma, gradient_norm (max over unknowns of |J_k' f| / (|J_k| |f|), the cosine
    between the residual vector and each Jacobian column: ~1e-10 at convergence), scale_station, status, message, seconds, jacobian,
    columns (dict of column indices: points, interior, distortion).
    """
    t0 = time.perf_counter()
    pb = SelfCalProblem(obs, start_stations, start_points, start_interior, distances, terms, interior)
    redundancy = pb.n_obs - pb.n_params
    if redundancy <= 0:
        raise ValueError(f"no redundancy ({pb.n_obs} observations, {pb.n_params} unknowns)")
    x0 = np.zeros(pb.n_params)
    J0 = pb.jacobian(x0)
    B = _preconditioner(pb, J0)
    res = least_squares(lambda z: pb.residuals(B @ z), np.zeros(pb.n_params),
                        jac=lambda z: (pb.jacobian(B @ z) @ B).tocsr(), method="trf",
                        ftol=1e-15, xtol=1e-15, gtol=1e-15, tr_solver="lsmr",
                        tr_options={"atol": 1e-12, "btol": 1e-12, "maxiter": 10 * pb.n_params},
                        max_nfev=max_nfev)
    x, gn_it, last_step = _polish(pb, B @ res.x)

    f = pb.residuals(x)
    J = pb.jacobian(x)
    cost = 0.5 * float(f @ f)
    colnorm = np.sqrt(np.asarray(J.multiply(J).sum(axis=0)).ravel())
    sigma0 = float(np.sqrt(2 * cost / redundancy))
    C, T, w, P, I, coef, u, proj, corrected = pb._model(x)
    if (u[:, 2] >= 0).any():
        raise RuntimeError("solution has points behind a camera")

    # a-posteriori sigmas of interior and distortion: columns of N^-1
    N = (J.T @ J).tocsc()
    want = np.concatenate([pb.int_cols.ravel(), pb.dist_cols])
    E = np.zeros((pb.n_params, len(want)))
    E[want, np.arange(len(want))] = 1.0
    Q = _solve_normal(N, E)[want]
    sig = sigma0 * np.sqrt(np.diag(Q))
    sig_int = sig[:pb.int_cols.size].reshape(pb.n_cam, 3)
    sig_dist = dict.fromkeys(ALL_TERMS, 0.0)
    for t, s in zip(pb.terms, sig[pb.int_cols.size:]):
        sig_dist[t] = float(s)

    v = corrected - proj
    points = pd.DataFrame({"point": pb.point_ids, "X": P[:, 0], "Y": P[:, 1], "Z": P[:, 2]})
    stations = pd.DataFrame({"station": pb.station_ids, "Xc": C[:, 0], "Yc": C[:, 1], "Zc": C[:, 2]})
    for k, name in enumerate(R_COLS):
        stations[name] = T[:, k // 3, k % 3]
    if pb.mode == "per-camera":
        interior_out = {"c": float(I[0, 0]), "xp": float(I[0, 1]), "yp": float(I[0, 2])}
        sigma_interior = {"c": float(sig_int[0, 0]), "xp": float(sig_int[0, 1]), "yp": float(sig_int[0, 2])}
    else:
        interior_out = pd.DataFrame({"station": pb.station_ids, "c": I[:, 0], "xp": I[:, 1], "yp": I[:, 2]})
        sigma_interior = pd.DataFrame({"station": pb.station_ids, "c": sig_int[:, 0], "xp": sig_int[:, 1],
                                       "yp": sig_int[:, 2]})
    if pb.has_scale:
        dist = np.linalg.norm(P[pb.da] - P[pb.db], axis=1)
        dres = pd.DataFrame({"from": pb.point_ids[pb.da], "to": pb.point_ids[pb.db], "v": pb.d_obs - dist})
    else:
        dres = pd.DataFrame(columns=["from", "to", "v"])
    return {
        "points": points,
        "stations": stations,
        "interior": interior_out,
        "sigma_interior": sigma_interior,
        "distortion": {k: float(val) for k, val in zip(ALL_TERMS, coef)},
        "sigma_distortion": sig_dist,
        "sigma0": sigma0,
        "redundancy": int(redundancy),
        "residuals": pd.DataFrame({"station": pb.obs_station, "point": pb.obs_point,
                                   "vx": v[:, 0], "vy": v[:, 1]}),
        "distance_residuals": dres,
        "cost": cost,
        "nfev": int(res.nfev),
        "gn_iterations": gn_it,
        "last_step_sigma": last_step,
        "gradient_norm": float(np.max(np.abs(J.T @ f) / np.maximum(colnorm, 1e-300)) / max(np.linalg.norm(f), 1e-300)),
        "scale_station": None if pb.scale_station is None else pb.station_ids[pb.scale_station],
        "status": int(res.status),
        "message": res.message,
        "seconds": time.perf_counter() - t0,
        "jacobian": J,
        "columns": {"points": pb.pt_cols, "interior": pb.int_cols, "distortion": pb.dist_cols},
    }
