"""The self-calibrating DLT block of section 3 (the paper's ETALON), vectorised.

Observation equations 3.1: the measured plate coordinates plus the lens
correction equal the projective ones of eq. 2.2::

    x + xbar (K1 r^2 + K2 r^4 + K3 r^6) + P1 (r^2 + 2 xbar^2) + 2 P2 xbar ybar = (m/n)
    y + ybar (K1 r^2 + K2 r^4 + K3 r^6) + 2 P1 xbar ybar + P2 (r^2 + 2 ybar^2) = (n/q)

with ``xbar = x - xp``, ``ybar = y - yp`` and the principal point of the
observation's station.

Where the correction is evaluated (``[calibration] distortion_at``, docs/calibrate.md):

* ``adjusted`` (the default): eq. 3.1 holds for the *adjusted* image coordinates
  ``l = x + v``, a condition of the Gauss-Helmert model.  Each image point has two
  conditions for two observations, so ``l`` is a function of the parameters
  (:func:`adjusted_coordinates`), the residual is ``x - l`` and its Jacobian
  ``(I + dd/dl)^-1`` times that of the computed side.  The maximum-likelihood
  estimate: no bias from the noise inside the correction.
* ``measured``: the correction at the measured coordinates, a Gauss-Markov model
  with the observations on both sides (the paper's ETALON and DBAT).  Its score
  at the truth is not zero (the derivative by K1, ``xbar r^2``, is taken at noisy
  coordinates and correlates with the residual), a bias of order sigma^2 per
  observation: 1.5 sigma of K1 on a 50,000-observation digital block
  (docs/calibrate.md).  One set K1..P2 per camera, shared by its stations
(the *global* parameters of :mod:`pipeline.core.block.normals`, reduced with the
stations: the (5 + 11m) system of eq. 3.7).

Interior orientation, two ways (``[calibration] interior``):

* ``per-station`` (the paper): only F1, F2 of eq. 2.4 are enforced; c, xp, yp
  of every photograph are free, absorbed in its eleven parameters, and
  recovered by eq. 3.10, 3.11.  The principal point in ``xbar`` is the
  station's own, so the correction depends on the projective parameters
  (through ``xp = Q4/Q3``, ``yp = Q5/Q3``) and the Jacobian carries that term.
  A-priori c, xp, yp (camera sigmas) enter as F3..F5 with finite weights.
* ``per-camera``: c, xp, yp are three more global parameters per camera, and
  F3..F5 of each station tie its DLT to them (weight k); a-priori values are
  direct observations of the globals.

A-priori K1..P2 (camera sigmas) are direct observations of the globals; terms
not estimated are held at the camera's values (default 0).

Units: normalised as in :mod:`pipeline.core.block.dlt` (image coordinates over c0), so
``K1_n = K1 c0^2``, ``K2_n = K2 c0^4``, ``K3_n = K3 c0^6``, ``P_n = P c0``.
"""

from __future__ import annotations

import numpy as np

from ..camera.distortion import (coefficient_derivatives, correction_and_derivatives,
                                 correction_and_principal_point_derivatives)
from . import kernels
from .dlt import DLTModel, constraints, image_arrays, jacobians, project, q_values

INTERIOR = ("c", "xp", "yp")
# Newton's method for the adjusted image coordinates (:func:`adjusted_coordinates`): misclosure relative to
# 1 + |projective| at which a point has converged, and the most iterations
ADJUSTED_TOL = 1e-14
ADJUSTED_ITERATIONS = 12


def global_column(camera: int, k: int, terms, per_camera: bool, interior: bool = False) -> int:
    """Index within the global parameters of a camera's distortion term ``k`` (0..4 into TERMS), or with
    ``interior`` of its c (0), xp (1), yp (2) (per-camera mode): each camera's block is its estimated terms,
    then c, xp, yp."""
    block = len(terms) + (3 if per_camera else 0)
    return camera * block + (len(terms) + k if interior else tuple(terms).index(k))


def adjusted_coordinates(xy, projective, pp, coef, tol: float = ADJUSTED_TOL,
                         iterations: int = ADJUSTED_ITERATIONS):
    """The image coordinates whose eq. 3.1 correction gives the projective ones: ``l + d(l) = projective``.

    Newton's method from the measured coordinates: about three evaluations, the correction being smooth and
    the start one residual away.  A point far outside the image, where the polynomial of eq. 3.1 has no
    inverse nearby (a gross error's intersection, say), keeps its last iterate that reduced the misclosure:
    its residual stays large and the blunder test sees it.  The correction and its derivatives are returned
    at the coordinates returned.

    Parameters
    ----------
    xy : (n, 2) measured image coordinates (the start), normalised units
    projective : (n, 2) the projective coordinates (m/n, n/q of eq. 2.2) of the same observations
    pp : (n, 2) principal point of each observation's station
    coef : (n, 5) K1..P2 of each observation's camera, normalised
    tol : misclosure at which a point has converged, relative to ``1 + |projective|``

    Returns
    -------
    l : (n, 2) the adjusted image coordinates (measured plus the residual of the Gauss-Helmert model)
    d, d_pp, d_coef : the correction at ``l`` and its derivatives, as
        :func:`pipeline.core.camera.distortion.correction_and_derivatives` gives them
    """
    l = np.array(xy, float)
    previous = l.copy()
    scale = 1.0 + np.max(np.abs(projective), axis=1)
    misfit = np.full(len(l), np.inf)
    active = np.ones(len(l), bool)
    for _ in range(iterations):
        d, d_pp = correction_and_principal_point_derivatives(l, pp[:, 0], pp[:, 1], coef)
        misclosure = l + d - projective
        new_misfit = np.max(np.abs(misclosure), axis=1) / scale
        back = active & ~(new_misfit < misfit)  # a step that did not help (or NaN): undone, and the point stops
        if back.any():
            l[back] = previous[back]
            d, d_pp = correction_and_principal_point_derivatives(l, pp[:, 0], pp[:, 1], coef)
            misclosure = l + d - projective
            new_misfit[back] = misfit[back]
            active &= ~back
        misfit = new_misfit
        active &= misfit > tol
        if not active.any():
            break
        previous = l.copy()
        l[active] -= np.einsum("nij,nj->ni", inverse_of_identity_plus(-d_pp[active]), misclosure[active])
    else:
        d, d_pp = correction_and_principal_point_derivatives(l, pp[:, 0], pp[:, 1], coef)
    return l, d, d_pp, coefficient_derivatives(l, pp[:, 0], pp[:, 1])


def inverse_of_identity_plus(D: np.ndarray) -> np.ndarray:
    """(n, 2, 2) inverses of ``I + D`` for (n, 2, 2) ``D`` (closed form)."""
    a, b, c, d = 1.0 + D[:, 0, 0], D[:, 0, 1], D[:, 1, 0], 1.0 + D[:, 1, 1]
    det = a * d - b * c
    out = np.empty_like(D)
    out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = d / det, -b / det, -c / det, a / det
    return out


def principal_points(a):
    """xp = Q4/Q3, yp = Q5/Q3 (eq. 3.10) of (m, 11) parameters and their (m, 2, 11) Jacobian."""
    Q1, Q2, Q3, Q4, Q5, Q6 = q_values(a)
    r1, r2, r3 = a[:, 0:3], a[:, 4:7], a[:, 8:11]
    J = np.zeros((len(a), 2, 11))
    i3 = (1.0 / Q3)[:, None]
    J[:, 0, 0:3] = r3 * i3
    J[:, 0, 8:11] = r1 * i3 - 2 * (Q4 / Q3 ** 2)[:, None] * r3
    J[:, 1, 4:7] = r3 * i3
    J[:, 1, 8:11] = r2 * i3 - 2 * (Q5 / Q3 ** 2)[:, None] * r3
    return np.column_stack([Q4 / Q3, Q5 / Q3]), J


class SelfCalibrationModel(DLTModel):
    """Observation equations 3.1 and constraints F1, F2 (+ F3..F5) in normalised units.

    Parameters (beyond :class:`pipeline.core.block.dlt.DLTModel`'s)
    ----------
    station_camera : (m,) camera index of every station
    n_cameras : number of cameras
    terms : indices (into :data:`TERMS`) of the distortion terms estimated
    per_camera : one c, xp, yp per camera (True) or per station (False)
    held : (n_cameras, 5) normalised values of the terms not estimated
    priors : list of (global column, value, sigma) a-priori observations of globals
    interior_sigma : (m, 3) a-priori sigmas of each station's c, xp, yp (normalised;
        inf where none), used with ``per_camera = False``
    adjusted : eq. 3.1 as a condition on the adjusted image coordinates (Gauss-Helmert, the default) or,
        False, evaluated at the measured ones (the paper's and DBAT's observation equations)
    """

    def __init__(self, xy, whiten, interior, constraint_sigma, station_camera, n_cameras, terms, per_camera,
                 held, priors=(), interior_sigma=None, control=None, distances=None, adjusted=True):
        which = (0, 1, 2, 3, 4) if per_camera else (0, 1)
        self.interior_sigma = (np.full((len(interior), 3), np.inf) if interior_sigma is None
                               else np.asarray(interior_sigma, float))
        soft = () if per_camera else tuple(f for f, i in ((2, 1), (3, 2), (4, 0))
                                           if np.isfinite(self.interior_sigma[:, i]).any())
        super().__init__(xy, whiten, interior, constraint_sigma, tuple(sorted(which + soft)), control, distances)
        self.hard = which
        self.station_camera = np.asarray(station_camera, np.int64)
        self.n_cameras = int(n_cameras)
        self.terms = tuple(int(t) for t in terms)
        self.per_camera = bool(per_camera)
        self.held = np.asarray(held, float)
        self.block = len(self.terms) + (3 if per_camera else 0)
        self.g = self.block * self.n_cameras
        self.adjusted = bool(adjusted)
        self.priors = list(priors)
        self.n_prior_observations = len(self.priors)

    # --- the layout of the global parameters --------------------------------------------------

    def term_column(self, camera: int, term: int) -> int:
        """Index within the globals of distortion term ``term`` (0..4) of a camera."""
        return global_column(camera, term, self.terms, self.per_camera)

    def interior_column(self, camera: int, k: int) -> int:
        """Index within the globals of c (k = 0), xp (1), yp (2) of a camera (per-camera mode)."""
        return global_column(camera, k, self.terms, self.per_camera, interior=True)

    def coefficients(self, extra) -> np.ndarray:
        """(n_cameras, 5) K1..P2 per camera (normalised), estimated or held."""
        coef = self.held.copy()
        for k in range(self.n_cameras):
            for t in self.terms:
                coef[k, t] = extra[self.term_column(k, t)]
        return coef

    def camera_interior(self, extra) -> np.ndarray:
        """(n_cameras, 3) c, xp, yp per camera (per-camera mode)."""
        cols = [[self.interior_column(k, i) for i in range(3)] for k in range(self.n_cameras)]
        return np.asarray(extra)[np.array(cols, np.int64)]

    def station_interior(self, extra):
        if self.per_camera:
            return self.camera_interior(extra)[self.station_camera]
        return self.interior

    def _principal_point_obs(self, a, extra, station):
        """(n, 2) principal point of each observation's station, and the per-station Jacobian (or None)."""
        if self.per_camera:
            return self.camera_interior(extra)[self.station_camera[station], 1:3], None
        pp, J = principal_points(a)
        return pp[station], J

    # --- observation equations 3.1 ---------------------------------------------------------------

    def image_terms(self, a, X, extra, topo, out=None):
        """Whitened residuals and Jacobians of eq. 3.1, by the compiled kernel
        (:func:`pipeline.core.block.kernels.selfcal_image_terms`; :meth:`image_terms_numpy` is its reference),
        into ``out`` (r, Jr, Jp) when given."""
        if self.per_camera:
            pp, J_pp = self.camera_interior(extra)[self.station_camera, 1:3], np.zeros((0, 2, 11))
        else:
            pp, J_pp = principal_points(a)
        coef = self.coefficients(extra)
        r, Jr, Jp = out if out is not None else image_arrays(topo.n_obs, self.p + self.g)
        kernels.selfcal_image_terms(
            np.ascontiguousarray(a, float), np.ascontiguousarray(X, float), topo.station, topo.point,
            np.ascontiguousarray(self.xy, float), np.ascontiguousarray(self.whiten, float), self.station_camera,
            np.ascontiguousarray(pp, float), np.ascontiguousarray(J_pp, float), np.ascontiguousarray(coef, float),
            np.array(self.terms, np.int64), self.per_camera, self.block, self.g, self.adjusted,
            ADJUSTED_TOL, ADJUSTED_ITERATIONS, r, Jr, Jp)
        return r, Jr, Jp

    def image_terms_numpy(self, a, X, extra, topo, out=None):
        """:meth:`image_terms` array by array (the reference of the compiled kernel; ``out`` is not used)."""
        st = topo.station
        xy_p, J_a, J_X = jacobians(a[st], X[topo.point])
        cam = self.station_camera[st]
        pp, J_pp = self._principal_point_obs(a, extra, st)
        coef = self.coefficients(extra)[cam]
        if self.adjusted:
            l, d, d_pp, d_coef = adjusted_coordinates(self.xy, xy_p, pp, coef)
        else:
            d, d_pp, d_coef = correction_and_derivatives(self.xy, pp[:, 0], pp[:, 1], coef)
        n = len(st)
        J = np.zeros((n, 2, self.p + self.g))
        J[:, :, :self.p] = J_a  # the computed side is (m/n) - correction
        if J_pp is not None:
            J[:, :, :self.p] -= np.matmul(d_pp, J_pp[st])
        k = len(self.terms)
        if self.n_cameras == 1:  # one camera: plain slices
            J[:, :, self.p:self.p + k] = -d_coef[:, :, list(self.terms)]
            if self.per_camera:
                J[:, :, self.p + k + 1:self.p + k + 3] = -d_pp
        else:
            rows = np.arange(n)
            base = self.p + cam * self.block
            for j, t in enumerate(self.terms):
                J[rows, :, base + j] = -d_coef[:, :, t]
            if self.per_camera:
                J[rows, :, base + k + 1] = -d_pp[:, :, 0]
                J[rows, :, base + k + 2] = -d_pp[:, :, 1]
        L = self.whiten
        if self.adjusted:  # residuals of the measured coordinates; d l / d theta = (I + d d/d l)^-1 J
            r = np.einsum("nij,nj->ni", L, self.xy - l)
            L = np.matmul(L, inverse_of_identity_plus(-d_pp))
            return r, np.matmul(L, J), np.matmul(L, J_X)
        r = np.einsum("nij,nj->ni", L, self.xy + d - xy_p)
        return r, np.matmul(L, J), np.matmul(L, J_X)

    def image_residuals(self, a, extra, station, X_obs, xy_obs):
        xy, _ = project(a[station], X_obs)
        pp, _ = self._principal_point_obs(a, extra, station)
        coef = self.coefficients(extra)[self.station_camera[station]]
        if self.adjusted:
            return xy_obs - adjusted_coordinates(xy_obs, xy, pp, coef)[0]
        d, _, _ = correction_and_derivatives(xy_obs, pp[:, 0], pp[:, 1], coef)
        return xy_obs + d - xy

    # --- constraints and a-priori observations --------------------------------------------------

    def constraint_sigmas(self) -> np.ndarray:
        """(m, len(which)) sigma of every constraint pseudo-observation.

        F1, F2 (and F3..F5 per camera): ``sigma_ref / sqrt(k)``.  Per-station
        a-priori interior: F3 = xp - xp0 and F4 = yp - yp0 with the sigmas of xp, yp;
        F5 = c^2 - c0^2 linearised as ``2 c sigma_c``.
        """
        m = len(self.interior)
        out = np.full((m, len(self.which)), float(self.constraint_sigma))
        for col, f in enumerate(self.which):
            if f in self.hard:
                continue
            k = {2: 1, 3: 2, 4: 0}[f]
            sig = self.interior_sigma[:, k]
            out[:, col] = 2 * self.interior[:, 0] * sig if f == 4 else sig
        return out

    def constraint_terms(self, a, extra, topo):
        interior = self.station_interior(extra)
        f, Jf = constraints(a, interior, self.which)
        sig = self.constraint_sigmas()
        w = np.where(np.isfinite(sig), 1.0 / sig, 0.0)
        fw, Jw = f * w, Jf * w[:, :, None]
        ss = float(np.sum(fw ** 2))
        m, p = topo.n_stations, self.p
        reduced_N = np.zeros((topo.dim, topo.dim))
        reduced_b = np.zeros(topo.dim)
        if self.per_camera:
            # F3..F5 also depend on the camera's c, xp, yp: d f3/d xp = -1, d f4/d yp = -1, d f5/d c = -2c
            for s in range(m):
                k = self.station_camera[s]
                cols = np.r_[np.arange(p * s, p * s + p), p * m + np.array([self.interior_column(k, i)
                                                                              for i in range(3)])]
                J = np.zeros((len(self.which), p + 3))
                J[:, :p] = Jw[s]
                J[2, p + 1] = -w[s, 2]
                J[3, p + 2] = -w[s, 3]
                J[4, p + 0] = -2 * interior[s, 0] * w[s, 4]
                reduced_N[np.ix_(cols, cols)] += J.T @ J
                reduced_b[cols] -= J.T @ fw[s]
            station_N = np.zeros((m, p, p))
            station_b = np.zeros((m, p))
        else:
            station_N = np.matmul(Jw.transpose(0, 2, 1), Jw)
            station_b = -np.einsum("mci,mc->mi", Jw, fw)
        for col, value, sigma in self.priors:
            i = p * m + col
            res = (value - extra[col]) / sigma
            reduced_N[i, i] += 1.0 / sigma ** 2
            reduced_b[i] += res / sigma
            ss += res * res
        return station_N, station_b, reduced_N, reduced_b, ss

    def redundancy(self, topo, datum) -> int:
        n_constraints = int(np.isfinite(self.constraint_sigmas()).sum())
        return super().redundancy(topo, datum) - len(self.which) * topo.n_stations + n_constraints
