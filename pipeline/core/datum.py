"""The datum of a photogrammetric block (eq. 3.3 and the free network of inner constraints).

* **Control datum.** With at least three non-collinear control points, their
  coordinates are weighted observations (eq. 3.3) and define the datum; nothing
  here is needed.
* **Free network.** During the iterations a minimal set of pseudo-observations
  (zero corrections on 6 or 7 coordinates of three well-spread points) keeps the
  normal matrix regular without changing the shape (:func:`choose_minimal_datum`,
  :func:`datum_terms`).  After convergence the block is moved by the similarity
  transform (without scale when distances give it) that best fits the points to
  their approximate coordinates, which is the datum of inner constraints over the
  object points, and the covariances are S-transformed to that datum
  (:func:`inner_constraint_datum`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import normals
from .geometry import similarity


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



def null_space_of_points(X: np.ndarray, with_scale: bool) -> np.ndarray:
    """(n, 3, d) infinitesimal similarity motions of the points: 3 shifts, 3 rotations (, scale)."""
    n = len(X)
    Xc = X - X.mean(0)
    cols = [np.broadcast_to(np.eye(3)[k], (n, 3)) for k in range(3)]
    cols += [np.cross(np.eye(3)[k], Xc) for k in range(3)]
    if with_scale:
        cols.append(Xc)
    return np.stack(cols, axis=2)


def inner_constraint_datum(sol, model, X_ref: np.ndarray, with_scale: bool):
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
