"""The DLT observation model (eq. 2.2) and its five constraints (eq. 2.4, 2.5), vectorised.

Everything here works in *normalised units*, which keep the normal matrix
well conditioned:

* image coordinates divided by a nominal principal distance ``c0`` (mm), so
  that they are tangents of angles, of order 0.2;
* object coordinates centred on a reference centroid and divided by their
  RMS spread ``s`` (m), so that they are of order 1.

:class:`Normalisation` converts DLT parameters between these units and the
contract's (mm plate, m object).  The constraints are the paper's, with F1 and
F2 divided by Q3 so that all five are dimensionless (the same zero set):

    f1 = F1 / Q3 = (Q1 - Q2)/Q3 + (Q5^2 - Q4^2)/Q3^2   (equal scale in x and y)
    f2 = F2 / Q3 = Q6/Q3 - Q4 Q5/Q3^2                  (orthogonal image axes)
    f3 = Q4/Q3 - xp,   f4 = Q5/Q3 - yp,   f5 = Q1/Q3 - (Q4/Q3)^2 - c^2

with xp, yp, c in units of c0.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np

from ..camera import geometry
from . import kernels, normals


@dataclass(frozen=True)
class Normalisation:
    """Object centroid and scale (m) and the image unit c0 (mm)."""

    centroid: np.ndarray  # (3,)
    scale: float
    c0: float

    @classmethod
    def from_points(cls, points: np.ndarray, c0: float) -> "Normalisation":
        centroid = np.asarray(points, float).mean(axis=0)
        scale = float(np.sqrt(np.mean(np.sum((points - centroid) ** 2, axis=1))))
        return cls(centroid=centroid, scale=scale, c0=float(c0))

    def points_to_normal(self, X):
        return (np.asarray(X, float) - self.centroid) / self.scale

    def points_from_normal(self, Xn):
        return np.asarray(Xn, float) * self.scale + self.centroid

    def _H(self):
        H = np.eye(4)
        H[:3, :3] *= self.scale
        H[:3, 3] = self.centroid
        return H

    def dlt_to_normal(self, a):
        """(m, 11) DLT in mm / m units to normalised units."""
        P = _as_matrix(a)
        P = np.diag([1 / self.c0, 1 / self.c0, 1.0]) @ P @ self._H()
        return _as_vector(P)

    def dlt_from_normal(self, an):
        """(m, 11) normalised DLT to mm / m units."""
        P = _as_matrix(an)
        P = np.diag([self.c0, self.c0, 1.0]) @ P @ np.linalg.inv(self._H())
        return _as_vector(P)


def _as_matrix(a):
    a = np.atleast_2d(np.asarray(a, float))
    P = np.empty((a.shape[0], 3, 4))
    P[:, 0] = a[:, 0:4]
    P[:, 1] = a[:, 4:8]
    P[:, 2, :3] = a[:, 8:11]
    P[:, 2, 3] = 1.0
    return P


def _as_vector(P):
    P = P / P[:, 2:3, 3:4]
    return np.concatenate([P[:, 0], P[:, 1], P[:, 2, :3]], axis=1)


# The Jacobians are stored in single precision: the kernels compute every entry in double and round it once as they
# store it, and every sum over them is formed in double (two single entries multiply exactly in double). On the
# digital benchmark's block this changes no point's sigma by more than 1.7e-5 of itself, no iteration count and no
# rejected observation (docs/triangulate.md, "The Jacobians in single precision"), and halves the arrays that the
# linearisation writes and the reduction and back-substitution read again (the self-calibration's were 160 MB at
# 527,662 image points). The residuals stay double: the cost and the convergence test are formed from them.
JACOBIAN_DTYPE = np.float32


def image_arrays(n_obs: int, q: int, jacobian_dtype=JACOBIAN_DTYPE):
    """Empty arrays for a linearisation's whitened residuals (n, 2, double) and Jacobians by the station's and
    global parameters (n, 2, q) and by the point (n, 2, 3), of ``jacobian_dtype`` (:data:`JACOBIAN_DTYPE`; the
    tests give double to compare the kernels with their numpy references to rounding)."""
    return (np.empty((n_obs, 2)), np.empty((n_obs, 2, q), jacobian_dtype),
            np.empty((n_obs, 2, 3), jacobian_dtype))


def project(a_obs: np.ndarray, X_obs: np.ndarray):
    """Eq. 2.2 per observation.

    Parameters
    ----------
    a_obs : (n, 11) DLT parameters of each observation's station
    X_obs : (n, 3) object point of each observation
    Returns
    -------
    xy : (n, 2) projected image coordinates
    den : (n,) the denominators a9 X + a10 Y + a11 Z + 1
    """
    den = np.einsum("ij,ij->i", a_obs[:, 8:11], X_obs) + 1.0
    x = (np.einsum("ij,ij->i", a_obs[:, 0:3], X_obs) + a_obs[:, 3]) / den
    y = (np.einsum("ij,ij->i", a_obs[:, 4:7], X_obs) + a_obs[:, 7]) / den
    return np.column_stack([x, y]), den


def jacobians(a_obs: np.ndarray, X_obs: np.ndarray):
    """Partial derivatives of eq. 2.2 (the design matrices B and B-bar of eq. 2.6).

    Returns
    -------
    xy : (n, 2) projections
    J_a : (n, 2, 11) d(x, y)/d(a1 .. a11)
    J_X : (n, 2, 3) d(x, y)/d(X, Y, Z)
    """
    xy, den = project(a_obs, X_obs)
    inv = 1.0 / den
    n = len(X_obs)
    J_a = np.zeros((n, 2, 11))
    Xs = X_obs * inv[:, None]
    J_a[:, 0, 0:3] = Xs
    J_a[:, 0, 3] = inv
    J_a[:, 1, 4:7] = Xs
    J_a[:, 1, 7] = inv
    J_a[:, 0, 8:11] = -xy[:, 0:1] * Xs
    J_a[:, 1, 8:11] = -xy[:, 1:2] * Xs
    J_X = np.empty((n, 2, 3))
    J_X[:, 0] = (a_obs[:, 0:3] - xy[:, 0:1] * a_obs[:, 8:11]) * inv[:, None]
    J_X[:, 1] = (a_obs[:, 4:7] - xy[:, 1:2] * a_obs[:, 8:11]) * inv[:, None]
    return xy, J_a, J_X


def q_values(a):
    """Q1 .. Q6 of eq. 2.5 for (m, 11) parameters; each (m,)."""
    r1, r2, r3 = a[:, 0:3], a[:, 4:7], a[:, 8:11]
    return (np.sum(r1 * r1, 1), np.sum(r2 * r2, 1), np.sum(r3 * r3, 1), np.sum(r1 * r3, 1),
            np.sum(r2 * r3, 1), np.sum(r1 * r2, 1))


def constraints(a, interior, which=(0, 1, 2, 3, 4)):
    """The constraints of eq. 2.4 (scaled as in the module docstring) and their Jacobian.

    Parameters
    ----------
    a : (m, 11) normalised DLT parameters
    interior : (m, 3) c, xp, yp of each station in units of c0
    which : indices of the constraints to return (0..4 for F1..F5)
    Returns
    -------
    f : (m, len(which)) constraint values
    J : (m, len(which), 11) their derivatives
    """
    m = len(a)
    Q1, Q2, Q3, Q4, Q5, Q6 = q_values(a)
    r1, r2, r3 = a[:, 0:3], a[:, 4:7], a[:, 8:11]
    zero = np.zeros((m, 3))

    def grad(p1, p2, p3):
        out = np.zeros((m, 11))
        out[:, 0:3], out[:, 4:7], out[:, 8:11] = p1, p2, p3
        return out

    d1 = grad(2 * r1, zero, zero)
    d2 = grad(zero, 2 * r2, zero)
    d3 = grad(zero, zero, 2 * r3)
    d4 = grad(r3, zero, r1)
    d5 = grad(zero, r3, r2)
    d6 = grad(r2, r1, zero)
    c, xp, yp = interior[:, 0], interior[:, 1], interior[:, 2]
    i3 = (1.0 / Q3)[:, None]
    i3s = (1.0 / Q3 ** 2)[:, None]
    i3c = (1.0 / Q3 ** 3)[:, None]
    col = lambda v: v[:, None]  # noqa: E731
    f = np.empty((m, 5))
    J = np.empty((m, 5, 11))
    f[:, 0] = (Q1 - Q2) / Q3 + (Q5 ** 2 - Q4 ** 2) / Q3 ** 2
    J[:, 0] = ((d1 - d2) * i3 - col(Q1 - Q2) * d3 * i3s + (2 * col(Q5) * d5 - 2 * col(Q4) * d4) * i3s
               - 2 * col(Q5 ** 2 - Q4 ** 2) * d3 * i3c)
    f[:, 1] = Q6 / Q3 - Q4 * Q5 / Q3 ** 2
    J[:, 1] = d6 * i3 - col(Q6) * d3 * i3s - (d4 * col(Q5) + col(Q4) * d5) * i3s + 2 * col(Q4 * Q5) * d3 * i3c
    u4 = Q4 / Q3
    du4 = d4 * i3 - col(Q4) * d3 * i3s
    f[:, 2] = u4 - xp
    J[:, 2] = du4
    f[:, 3] = Q5 / Q3 - yp
    J[:, 3] = d5 * i3 - col(Q5) * d3 * i3s
    f[:, 4] = Q1 / Q3 - u4 ** 2 - c ** 2
    J[:, 4] = d1 * i3 - col(Q1) * d3 * i3s - 2 * col(u4) * du4
    which = list(which)
    return f[:, which], J[:, which]


def whitening(sigma_x, sigma_y, rho):
    """(n, 2, 2) matrices L with L Sigma L^T = I for each observation's 2x2 covariance."""
    n = len(sigma_x)
    s = np.sqrt(1.0 - rho ** 2)
    L = np.zeros((n, 2, 2))
    L[:, 0, 0] = 1.0 / sigma_x
    L[:, 1, 0] = -rho / (sigma_x * s)
    L[:, 1, 1] = 1.0 / (sigma_y * s)
    return L


class DLTModel:
    """Observation equations 2.6 and constraints 2.7 of the DLT block, in normalised units.

    Parameters
    ----------
    xy : (n_obs, 2) observed image coordinates (normalised), station-major
    whiten : (n_obs, 2, 2) whitening matrices (:func:`whitening` of the normalised sigmas)
    interior : (m, 3) c, xp, yp per station (normalised) held by F3..F5
    constraint_sigma : the standard deviation given to each constraint pseudo-observation,
        ``sigma_ref / sqrt(k)`` (eq. 2.10: weight k relative to an image coordinate)
    which : constraints enforced (0..4 = F1..F5)
    control : (idx, X, whiten) of control points: point indices, normalised
        coordinates and (k, 3, 3) whitening matrices, or None
    distances : (ia, ib, d, sigma) point indices, normalised distance and sigma, or None
    """

    p = 11
    g = 0
    n_prior_observations = 0  # a-priori observations of global parameters (the calibrate stage)

    def __init__(self, xy, whiten, interior, constraint_sigma, which=(0, 1, 2, 3, 4), control=None,
                 distances=None):
        self.xy = xy
        self.whiten = whiten
        self.interior = interior
        self.constraint_sigma = constraint_sigma
        self.which = tuple(which)
        self.hard = self.which  # the constraints enforced exactly after each step (retract)
        self.control = control
        self.distances = distances

    def restricted(self, keep: np.ndarray, point_map: np.ndarray) -> "DLTModel":
        """The model of the observations ``keep`` (boolean, over this model's observations).

        ``point_map`` renumbers the points (-1: not in the adjustment); control points and distances
        whose points are not in it are left out.
        """
        out = copy.copy(self)
        out.xy, out.whiten = self.xy[keep], self.whiten[keep]
        if self.control is not None:
            idx, Xc, Lc = self.control
            ci = point_map[idx]
            ok = ci >= 0
            out.control = (ci[ok], Xc[ok], Lc[ok])
        if self.distances is not None:
            ia, ib, d, sigma = self.distances
            ia, ib = point_map[ia], point_map[ib]
            ok = (ia >= 0) & (ib >= 0)
            out.distances = (ia[ok], ib[ok], d[ok], sigma[ok])
        return out

    def linearise(self, a, X, extra, topo, out=None) -> "normals.Terms":
        """Whitened observation equations 2.6, constraints 2.7 and the a-priori observations (3.3).

        ``out``: the image arrays (r, Jr, Jp) of an earlier linearisation of the same block that nothing
        refers to any more, overwritten instead of allocating new ones (:func:`image_arrays`)."""
        r, Jr, Jp = self.image_terms(a, X, extra, topo, out)
        station_N, station_b, reduced_N, reduced_b, ss = self.constraint_terms(a, extra, topo)
        point_N, point_b, ss_control = self.control_terms(X, topo)
        reduced_N, reduced_b, ss_dist = self.distance_terms(X, topo, reduced_N, reduced_b)
        return normals.Terms(Jr=Jr, Jp=Jp, r=r, station_N=station_N, station_b=station_b, point_N=point_N,
                             point_b=point_b, reduced_N=reduced_N, reduced_b=reduced_b,
                             extra_sum_squares=ss + ss_control + ss_dist)

    def image_terms(self, a, X, extra, topo, out=None):
        """Whitened residuals (observed - computed) and Jacobians of every image observation, by the compiled
        kernel (:func:`pipeline.core.block.kernels.dlt_image_terms`; :meth:`image_terms_numpy` is its reference),
        into ``out`` (r, Jr, Jp) when given."""
        r, Jr, Jp = out if out is not None else image_arrays(topo.n_obs, 11)
        kernels.dlt_image_terms(np.ascontiguousarray(a, float), np.ascontiguousarray(X, float), topo.station,
                                topo.point, np.ascontiguousarray(self.xy, float),
                                np.ascontiguousarray(self.whiten, float), r, Jr, Jp)
        return r, Jr, Jp

    def image_terms_numpy(self, a, X, extra, topo, out=None):
        """:meth:`image_terms` array by array (the reference of the compiled kernel; ``out`` is not used)."""
        xy, J_a, J_X = jacobians(a[topo.station], X[topo.point])
        L = self.whiten
        r = np.einsum("nij,nj->ni", L, self.xy - xy)
        return r, np.matmul(L, J_a), np.matmul(L, J_X)

    def image_residuals(self, a, extra, station, X_obs, xy_obs):
        """Residuals (observed - computed, normalised, not whitened) of any observations."""
        xy, _ = project(a[station], X_obs)
        return xy_obs - xy

    def station_interior(self, extra):
        """(m, 3) c, xp, yp per station held by F3..F5 (normalised)."""
        return self.interior

    def constraint_terms(self, a, extra, topo):
        """Normal terms of the constraints as observations of weight k (eq. 2.7, 2.10)."""
        f, Jf = constraints(a, self.station_interior(extra), self.which)
        w = 1.0 / self.constraint_sigma
        station_N = w * w * np.matmul(Jf.transpose(0, 2, 1), Jf)
        station_b = -w * w * np.einsum("mci,mc->mi", Jf, f)
        return station_N, station_b, None, None, float(np.sum((w * f) ** 2))

    def control_terms(self, X, topo):
        """Control coordinates as weighted observations of the points (eq. 3.3)."""
        point_N = np.zeros((topo.n_points, 3, 3))
        point_b = np.zeros((topo.n_points, 3))
        ss = 0.0
        if self.control is not None:
            idx, Xc, Lc = self.control
            Wc = np.matmul(Lc.transpose(0, 2, 1), Lc)
            point_N[idx] += Wc
            dc = Xc - X[idx]
            point_b[idx] += np.einsum("kij,kj->ki", Wc, dc)
            ss = float(np.sum(np.einsum("kij,kj->ki", Lc, dc) ** 2))
        return point_N, point_b, ss

    def distance_terms(self, X, topo, reduced_N, reduced_b):
        """Measured distances between points (reduced points of the system)."""
        if self.distances is None or not len(self.distances[0]):
            return reduced_N, reduced_b, 0.0
        if reduced_N is None:
            reduced_N = np.zeros((topo.dim, topo.dim))
            reduced_b = np.zeros(topo.dim)
        ia, ib, d_obs, sigma = self.distances
        diff = X[ia] - X[ib]
        d = np.linalg.norm(diff, axis=1)
        u = diff / d[:, None]
        res = (d_obs - d) / sigma
        for k in range(len(ia)):
            cols = np.concatenate([topo.point_cols(ia[k]), topo.point_cols(ib[k])])
            J = np.concatenate([u[k], -u[k]]) / sigma[k]
            reduced_N[np.ix_(cols, cols)] += np.outer(J, J)
            reduced_b[cols] += J * res[k]
        return reduced_N, reduced_b, float(np.sum(res ** 2))

    @staticmethod
    def sum_squares(t) -> float:
        return float(np.sum(t.r ** 2)) + t.extra_sum_squares

    def split(self, x_reduced, x_points, topo):
        m = topo.n_stations
        return x_reduced[:self.p * m].reshape(m, self.p), x_points, x_reduced[self.p * m:self.p * m + self.g]

    def update(self, a, X, extra, da, dX, dextra):
        extra = extra + dextra
        return self.retract(a + da, self.station_interior(extra)), X + dX, extra

    def retract(self, a, interior=None):
        """The nearest parameters that satisfy the enforced constraints exactly.

        The constraints are quadratic in the parameters, and with weight k a full
        Gauss-Newton step would overshoot on their curvature; so after each step
        the parameters are decomposed (eq. 3.10-3.12), the rotation
        orthogonalised (F2), the two principal distances made equal (F1) and,
        with F3..F5, the interior orientation reset to the held values, and the
        DLT is formed again (eq. 2.3).  The normal equations keep the
        constraints as weighted observations, as in the paper.
        """
        out = np.empty_like(a)
        held = self.interior if interior is None else interior
        for i in range(len(a)):
            phys = geometry.physical_from_dlt(a[i])
            c, xp, yp = 0.5 * (phys["c"] + phys["cy"]), phys["xp"], phys["yp"]
            if 4 in self.hard:
                c = held[i, 0]
            if 2 in self.hard:
                xp = held[i, 1]
            if 3 in self.hard:
                yp = held[i, 2]
            out[i] = geometry.dlt_from_physical(phys["T"], phys["centre"], c, xp, yp)
        return out

    def redundancy(self, topo, datum) -> int:
        n_control = 0 if self.control is None else 3 * len(self.control[0])
        n_dist = 0 if self.distances is None else len(self.distances[0])
        observations = (2 * topo.n_obs + len(self.which) * topo.n_stations + n_control + n_dist
                        + self.n_prior_observations)
        unknowns = self.p * topo.n_stations + 3 * topo.n_points + self.g
        defect = 0 if datum.kind == "control" else (7 if datum.fix_scale else 6)
        return observations - (unknowns - defect)

    # --- the datum: how the parameters follow a similarity of the object frame -----------------

    @staticmethod
    def transform_params(a, s, R, t):
        """DLT parameters after the object frame moves by ``X' = s R X + t`` (P' = P H^-1)."""
        H = np.eye(4)
        H[:3, :3] = s * R
        H[:3, 3] = t
        return _as_vector(_as_matrix(a) @ np.linalg.inv(H))

    @staticmethod
    def _motions(X, with_scale):
        """4x4 generators of the similarity motions used by the null space (about the centroid)."""
        centre = X.mean(0)
        gens = []
        for k in range(3):
            G = np.zeros((4, 4))
            G[k, 3] = 1.0
            gens.append(G)
        for k in range(3):
            w = np.zeros((3, 3))
            e = np.eye(3)[k]
            w[:] = np.cross(e, np.eye(3)).T  # skew(e): w @ v = e x v
            G = np.zeros((4, 4))
            G[:3, :3] = w
            G[:3, 3] = -w @ centre
            gens.append(G)
        if with_scale:
            G = np.zeros((4, 4))
            G[:3, :3] = np.eye(3)
            G[:3, 3] = -centre
            gens.append(G)
        return gens

    def null_space_of_reduced(self, a, X, extra, topo, with_scale):
        """(dim, d): the change of every reduced parameter under each infinitesimal similarity."""
        gens = self._motions(X, with_scale)
        E = np.zeros((topo.dim, len(gens)))
        m, p = topo.n_stations, self.p
        P = _as_matrix(a)
        for k, G in enumerate(gens):
            # P' = P (I + eps G)^-1 = P - eps P G, then renormalised so that P'[2, 3] = 1
            dP = -P @ G
            P_ = P + 0.0
            d33 = dP[:, 2, 3]
            dvec = (np.concatenate([dP[:, 0], dP[:, 1], dP[:, 2, :3]], axis=1)
                    - _as_vector(P_) * d33[:, None])
            E[:p * m, k] = dvec.ravel()
            if len(topo.reduced_points):
                Xr = X[topo.reduced_points]
                motion = Xr @ G[:3, :3].T + G[:3, 3]
                base = p * m + self.g
                E[base:base + 3 * len(Xr), k] = motion.ravel()
        return E

    def transform_reduced_cov(self, C, s, R, t, a_new, topo):
        """Covariance of the reduced parameters carried through ``X' = s R X + t``."""
        m, p = topo.n_stations, self.p
        T = np.eye(topo.dim)
        H = np.eye(4)
        H[:3, :3] = s * R
        H[:3, 3] = t
        Hinv = np.linalg.inv(H)
        P_old = _as_matrix(self.transform_params(a_new, 1.0 / s, R.T, -R.T @ t / s))
        for st in range(m):
            # a' = vec(P Hinv / (P Hinv)[2,3]): the Jacobian d a' / d a, by columns
            Pm = P_old[st]
            base = Pm @ Hinv
            n33 = base[2, 3]
            Jst = np.zeros((p, p))
            for i in range(p):
                dP = np.zeros((3, 4))
                if i < 4:
                    dP[0, i] = 1.0
                elif i < 8:
                    dP[1, i - 4] = 1.0
                else:
                    dP[2, i - 8] = 1.0
                dB = dP @ Hinv
                dvec = (dB * n33 - base * dB[2, 3]) / n33 ** 2
                Jst[:, i] = np.concatenate([dvec[0], dvec[1], dvec[2, :3]])
            T[p * st:p * st + p, p * st:p * st + p] = Jst
        base = p * m + self.g
        for k in range(len(topo.reduced_points)):
            T[base + 3 * k:base + 3 * k + 3, base + 3 * k:base + 3 * k + 3] = s * R
        return T @ C @ T.T
