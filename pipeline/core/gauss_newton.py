"""Iterated least-squares adjustment of a photogrammetric block, datum, precision and blunder rounds.

The driver is model-agnostic: a *model* (``pipeline.dlt.DLTModel`` for the
triangulate stage) linearises the observation equations and the per-station
constraints; :mod:`pipeline.normals` forms and solves the reduced normal
equations.  This module adds what every block needs:

* **Datum.** With control (at least three non-collinear points), the control
  coordinates are weighted observations (eq. 3.3) and define the datum.
  Otherwise the network is free: during the iterations a minimal set of
  pseudo-observations (zero corrections on 6 or 7 coordinates of three
  well-spread points) keeps the normal matrix regular without changing the
  shape; after convergence the block is moved by the similarity transform
  (without scale when distances give it) that best fits the points to their
  approximate coordinates, which is the datum of inner constraints over the
  object points, and the covariances are S-transformed to that datum.
* **Convergence.** Gauss-Newton with step halving if the weighted sum of
  squares grows; stopped when the largest point correction is below
  ``tol`` (normalised units: object coordinates over their RMS spread) and the
  sum of squares changes by less than 1e-10 relative, or when a full step was
  below ``sqrt(tol)`` (the next, quadratically smaller one would be of the order of ``tol``).
* **Precision.** sigma0 from the weighted residuals and the redundancy
  (eq. 3.9), 3x3 covariances of all points, the covariance of the reduced
  parameters, the 2x2 leverage of every observation.
* **Blunders.** Rounds of adjustment and test: the statistic
  ``T = v^T R^-1 v / sigma0^2`` of each image point (``v`` whitened residual,
  ``R = I - h`` its redundancy matrix), chi-square with 2 degrees of freedom,
  sigma0 estimated robustly from the median T; in each round, every point's
  worst observation above the critical value is rejected, then the block is
  adjusted again.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import scipy.special

from . import normals

log = logging.getLogger("pipeline.adjust")

CHI2_2_MEDIAN = 2.0 * np.log(2.0)


@dataclass
class Options:
    max_iterations: int = 30
    tol: float = 1e-8  # largest point correction, normalised units (0.4 um on a 40 m object)
    alpha: float = 0.001  # significance level of the blunder test, per image point
    max_rounds: int = 12
    # stop after a full step below sqrt(tol), trusting quadratic convergence for the next (the DLT block);
    # False: always take steps until one is below tol (the self-calibration converges more slowly)
    quadratic_stop: bool = True


@dataclass
class Iteration:
    number: int
    sum_squares: float
    max_point_correction: float
    step: float


@dataclass
class Solution:
    """The result of :func:`adjust` in normalised units."""

    params: np.ndarray  # (m, p) station parameters
    X: np.ndarray  # (n_points, 3)
    extra: np.ndarray  # (g,) global parameters
    sigma0: float
    redundancy: int
    sum_squares: float
    iterations: list
    topo: normals.Topology
    terms: normals.Terms
    reduced: normals.Reduced
    C_reduced: np.ndarray | None = None
    point_cov: np.ndarray | None = None  # (n_points, 3, 3), scaled by sigma0^2
    leverage: np.ndarray | None = None  # (n_obs, 2, 2) whitened


@dataclass
class Datum:
    """How the datum is defined: ``kind`` is "control" or "free"."""

    kind: str
    fix_scale: bool  # free network: also fix the scale (no distances)
    points: np.ndarray = field(default_factory=lambda: np.zeros(0, int))  # minimal-constraint points
    directions: list = field(default_factory=list)  # per point: (k, 3) unit vectors held


def choose_minimal_datum(X: np.ndarray, candidates: np.ndarray, fix_scale: bool) -> Datum:
    """Three well-spread points and the coordinate directions to hold (6 or 7 in all).

    A: the candidate farthest from the centroid; B: farthest from A; C: farthest
    from the line AB.  Held: A entirely; B across AB (and along AB when the
    scale is fixed too); C normal to the plane ABC.
    """
    P = X[candidates]
    a = candidates[np.argmax(np.linalg.norm(P - P.mean(0), axis=1))]
    b = candidates[np.argmax(np.linalg.norm(P - X[a], axis=1))]
    ab = X[b] - X[a]
    if not np.linalg.norm(ab) > 0:
        raise np.linalg.LinAlgError("the points coincide: no datum")
    ab /= np.linalg.norm(ab)
    off = (P - X[a]) - np.outer((P - X[a]) @ ab, ab)
    c = candidates[np.argmax(np.linalg.norm(off, axis=1))]
    normal = np.cross(ab, X[c] - X[a])
    if not np.linalg.norm(normal) > 0:
        raise np.linalg.LinAlgError("the points are on one line: no datum")
    normal /= np.linalg.norm(normal)
    across = np.cross(normal, ab)
    b_dirs = [normal, across] + ([ab] if fix_scale else [])
    return Datum(kind="free", fix_scale=fix_scale, points=np.array([a, b, c]),
                 directions=[np.eye(3), np.array(b_dirs), normal[None, :]])


def datum_terms(datum: Datum, n_points: int, weight: float):
    """Point normal terms of the minimal-constraint pseudo-observations (zero corrections)."""
    N = np.zeros((n_points, 3, 3))
    for j, U in zip(datum.points, datum.directions):
        N[j] += weight * U.T @ U
    return N


def _linearise(model, params, X, extra, topo, datum_N):
    t = model.linearise(params, X, extra, topo)
    t.point_N = t.point_N + datum_N
    return t


def adjust(model, params, X, extra, topo: normals.Topology, datum: Datum, options: Options) -> Solution:
    """Iterate the linearised normal equations to convergence (eq. 2.11, 2.12)."""
    iterations = []
    datum_N = np.zeros((topo.n_points, 3, 3))
    t = model.linearise(params, X, extra, topo)
    if datum.kind == "free":  # any positive weight makes a minimal constraint; this one is of the data's size
        diag = np.einsum("nai,nai->n", t.Jp, t.Jp)
        datum_N = datum_terms(datum, topo.n_points, float(np.median(diag)))
        t.point_N = t.point_N + datum_N
    ss = model.sum_squares(t)
    red = None
    for it in range(1, options.max_iterations + 1):
        red = normals.reduce_and_solve(topo, t)
        d_params, d_X, d_extra = model.split(red.x_reduced, red.x_points, topo)
        step = 1.0
        for _ in range(12):
            p_new, X_new, e_new = model.update(params, X, extra, step * d_params, step * d_X, step * d_extra)
            t_new = _linearise(model, p_new, X_new, e_new, topo, datum_N)
            ss_new = model.sum_squares(t_new)
            if ss_new <= ss * (1 + 1e-12) or step < 1e-3:
                break
            step *= 0.5
        max_dx = float(np.abs(step * d_X).max()) if d_X.size else 0.0
        change = abs(ss - ss_new) / max(ss, 1e-300)
        params, X, extra, t, ss = p_new, X_new, e_new, t_new, ss_new
        iterations.append(Iteration(it, ss, max_dx, step))
        log.debug("iteration %d: sum of squares %.6g, max point correction %.3g, step %.3g", it, ss, max_dx,
                  step)
        if max_dx < options.tol and change < 1e-10:
            break
        if options.quadratic_stop and step == 1.0 and max_dx < np.sqrt(options.tol):
            # Gauss-Newton converges quadratically on these small-residual problems (measured: a full
            # step of 6e-5 is followed by one of 2e-8): after a step below sqrt(tol) the next would be
            # of the order of tol; no need to take it
            break
    if not (max_dx < 1e-6 and step == 1.0):
        red = normals.reduce_and_solve(topo, t)  # factorisation at the solution, for the precision
    # (else the last factorisation was formed a negligible step away: its precision is the solution's)
    redundancy = model.redundancy(topo, datum)
    sigma0 = float(np.sqrt(ss / redundancy)) if redundancy > 0 else float("nan")
    return Solution(params=params, X=X, extra=extra, sigma0=sigma0, redundancy=redundancy, sum_squares=ss,
                    iterations=iterations, topo=topo, terms=t, reduced=red)


def precision(sol: Solution, points: bool = True):
    """Observation leverages and (with ``points``) point covariances scaled by sigma0^2."""
    C = normals.reduced_inverse(sol.reduced)
    cov, h = normals.point_covariances_and_leverage(sol.topo, sol.terms, sol.reduced, C, points)
    sol.C_reduced = C
    sol.point_cov = cov * sol.sigma0 ** 2
    sol.leverage = h
    return sol


def test_statistics(sol: Solution):
    """Test statistic of every image point and the robust sigma0 used to scale it.

    ``T = v^T R^+ v`` with ``R = I - h`` the 2x2 redundancy matrix (whitened).
    Where R has rank 1 (a point seen twice: the residual along the epipolar line
    is not checked by anything), T has one degree of freedom; it is mapped to
    the chi-square(2) value of the same probability so that all observations
    share one critical value.  Returns T (equivalent chi-square 2), the robust
    sigma0 and the mask of observations that can be tested at all.
    """
    v = sol.terms.r
    R = np.eye(2) - sol.leverage
    # eigen-decomposition of the symmetric 2x2 blocks in closed form
    a, b, c = R[:, 0, 0], 0.5 * (R[:, 0, 1] + R[:, 1, 0]), R[:, 1, 1]
    mean, half = 0.5 * (a + c), np.sqrt(0.25 * (a - c) ** 2 + b * b)
    lam = np.stack([mean - half, mean + half], axis=1)
    theta = 0.5 * np.arctan2(2 * b, a - c)  # direction of the larger eigenvalue
    big = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    small = np.stack([-np.sin(theta), np.cos(theta)], axis=1)
    proj = np.stack([np.sum(small * v, 1), np.sum(big * v, 1)], axis=1)
    keep = lam > 1e-6
    T = np.sum(np.where(keep, proj ** 2 / np.where(keep, lam, 1.0), 0.0), axis=1)
    dof = keep.sum(axis=1)
    one = dof == 1
    if one.any():
        # same tail probability: P(chi2_1 > t) = erfc(sqrt(t/2)) = P(chi2_2 > T2) = exp(-T2/2), so
        # T2 = -2 ln erfc(sqrt(t/2)) = t - 2 ln erfcx(sqrt(t/2)), stable far into the tail
        t1 = np.maximum(T[one], 0.0)
        T[one] = t1 - 2.0 * np.log(scipy.special.erfcx(np.sqrt(0.5 * t1)))
    ok = dof > 0
    T[~ok] = 0.0
    robust_sigma0 = float(np.sqrt(np.median(T[ok]) / CHI2_2_MEDIAN)) if ok.any() else 1.0
    return T, robust_sigma0, ok


def critical_value(alpha: float) -> float:
    """Critical value of chi-square with 2 degrees of freedom: P(T > c) = exp(-c/2) = alpha."""
    return float(-2.0 * np.log(alpha))


# ---------------------------------------------------------------------------------------------
# datum of inner constraints: similarity onto the approximations, S-transformation


def similarity(source: np.ndarray, target: np.ndarray, with_scale: bool):
    """Least-squares similarity ``target ~ s R source + t`` (Horn / Umeyama closed form)."""
    cs, ct = source.mean(0), target.mean(0)
    A, B = source - cs, target - ct
    U, S, Vt = np.linalg.svd(B.T @ A)
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    R = U @ D @ Vt
    s = float(np.sum(S * np.diag(D)) / np.sum(A * A)) if with_scale else 1.0
    t = ct - s * R @ cs
    return s, R, t


def null_space_of_points(X: np.ndarray, with_scale: bool) -> np.ndarray:
    """(n, 3, d) infinitesimal similarity motions of the points: 3 shifts, 3 rotations (, scale)."""
    n = len(X)
    Xc = X - X.mean(0)
    cols = [np.broadcast_to(np.eye(3)[k], (n, 3)) for k in range(3)]
    cols += [np.cross(np.eye(3)[k], Xc) for k in range(3)]
    if with_scale:
        cols.append(Xc)
    return np.stack(cols, axis=2)


def inner_constraint_datum(sol: Solution, model, X_ref: np.ndarray, with_scale: bool):
    """Move a free-network solution to the datum of inner constraints over the object points.

    The adjusted points are fitted to their approximate coordinates ``X_ref`` by
    a similarity (no scale when distances give it) and the whole block follows;
    the point covariances and the reduced-parameter covariance are S-transformed
    to that datum (``C' = S C S^T``, ``S = I - E (E_p^T E_p)^-1 [0 E_p^T]``).
    Requires :func:`precision` first.
    """
    topo = sol.topo
    E_p = null_space_of_points(sol.X, with_scale)
    d = E_p.shape[2]
    E_r = model.null_space_of_reduced(sol.params, sol.X, sol.extra, topo, with_scale)  # (dim, d)
    x_red, F_p = normals.solve_more(topo, sol.reduced, np.zeros((topo.dim, d)), E_p)
    F_r = x_red  # C [0; E_p], reduced part (whitened units)
    M = np.linalg.inv(np.einsum("nid,nie->de", E_p, E_p))
    EtF = np.einsum("nid,nie->de", E_p, F_p)
    s2 = sol.sigma0 ** 2
    EM = np.matmul(E_p, M)
    point_cov = (sol.point_cov / s2 - np.matmul(EM, F_p.transpose(0, 2, 1)) - np.matmul(F_p, EM.transpose(0, 2, 1))
                 + np.matmul(np.matmul(EM, EtF), EM.transpose(0, 2, 1)))
    ErM = E_r @ M
    C_red = sol.C_reduced - ErM @ F_r.T - F_r @ ErM.T + ErM @ EtF @ ErM.T
    s, R, t = similarity(sol.X, X_ref, with_scale)
    sol.X = s * sol.X @ R.T + t
    sol.params = model.transform_params(sol.params, s, R, t)
    sol.point_cov = s2 * s * s * np.matmul(np.matmul(R, point_cov), R.T)
    sol.C_reduced = model.transform_reduced_cov(C_red, s, R, t, sol.params, topo)
    return sol
