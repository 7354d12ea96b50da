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
import scipy.linalg

from . import normals
from ..camera.geometry import similarity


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


def _s_transformed_points(sol, with_scale: bool):
    """The point covariances S-transformed to the inner constraints of the points' similarity motions
    (``S C S^T``, ``S = I - E (E_p^T E_p)^-1 [0 E_p^T]``, whitened units), and what the reduced parameters'
    transformation needs: ``C [0; E_p]`` (its reduced part), ``(E_p^T E_p)^-1`` and ``E_p^T C E_p``."""
    topo = sol.topo
    E_p = null_space_of_points(sol.X, with_scale)
    d = E_p.shape[2]
    F_r, F_p = normals.solve_more(topo, sol.reduced, np.zeros((topo.dim, d)), E_p)  # C [0; E_p], whitened
    M = np.linalg.inv(np.einsum("nid,nie->de", E_p, E_p))
    EtF = np.einsum("nid,nie->de", E_p, F_p)
    EM = np.matmul(E_p, M)
    point_cov = (sol.point_cov / sol.sigma0 ** 2 - np.matmul(EM, F_p.transpose(0, 2, 1))
                 - np.matmul(F_p, EM.transpose(0, 2, 1)) + np.matmul(np.matmul(EM, EtF), EM.transpose(0, 2, 1)))
    return point_cov, F_r, M, EtF


def shape_covariance(sol) -> np.ndarray:
    """(n, 3, 3) point covariances of the block's *shape*: S-transformed to the datum of inner constraints
    by shifts, rotations and the scale over all object points (scaled by sigma0^2, in the solution's frame).

    What a similarity transformation of the block cannot change.  The comparison of two epochs removes
    the epochs' datum and scale by a similarity fitted to the stable targets; the contract's covariances
    keep those parts in every target's 3x3 block (with distances, the scale's uncertainty is most of a
    radial sigma), and the covariances between targets that would cancel them are not written.  These
    blocks have them removed (``S C S^T`` with ``S = I - E (E^T E)^-1 E^T``, E the 7 similarity motions of
    the points, ``C E`` from the factorised normal equations), whatever the block's own datum.
    Requires :func:`precision` or :func:`point_covariances` first.
    """
    inner, _, _, _ = _s_transformed_points(sol, with_scale=True)
    return sol.sigma0 ** 2 * 0.5 * (inner + inner.transpose(0, 2, 1))


SHAPE_MODES = 60  # the shape modes calibrate writes: on cet-iasi, zones' shares of Omega then at their chi-square level
MODE_OVERSAMPLING = 8  # extra random directions of the subspace iteration
MODE_POWER_STEPS = 2  # its power steps (the spectrum falls fast: the first mode carries about 30 %)
RHS_ELEMENTS = 2e7  # right-hand sides are solved in groups of at most this many (observations x 3 x columns)


def _orthonormal(Y: np.ndarray) -> np.ndarray:
    """An orthonormal basis of the columns of a tall Y: Cholesky QR twice (two products with the small Y'Y
    instead of a Householder QR of the tall matrix; the second pass restores the orthogonality the first
    loses when Y is ill-conditioned)."""
    for _ in range(2):
        R = scipy.linalg.cholesky(Y.T @ Y, lower=False, check_finite=False)
        Y = scipy.linalg.solve_triangular(R, Y.T, trans="T", lower=False, check_finite=False).T
    return Y


def shape_modes(sol, k: int = SHAPE_MODES, seed: int = 0) -> np.ndarray:
    """(n, 3, k) the k largest modes of the block's shape covariance (sigma0^2 included, solution frame):
    ``S C S^T ~ V V^T`` with ``V[:, :, i] = sqrt(lambda_i) u_i``, S as in :func:`shape_covariance`.

    The errors of a block's targets are correlated over the whole shell: a few smooth patterns (a flare
    of the meridians, a bending) carry much of each target's variance (on cet-iasi's calibration the
    first carries 30 % of the trace, the first ten two thirds).  The comparison of two epochs needs them
    (else its global test counts one such pattern as hundreds of independent target errors).  Found by
    a randomised subspace iteration on ``S C S^T``, each product a solve with the factorised normal
    equations; the Nystrom form of the result leaves ``S C S^T - V V^T`` positive semi-definite, so the
    3x3 blocks that remain beside the modes are covariances.
    """
    topo = sol.topo
    n = topo.n_points
    E, _ = np.linalg.qr(null_space_of_points(sol.X, with_scale=True).reshape(3 * n, -1))
    group = max(1, int(RHS_ELEMENTS // max(1, 3 * topo.n_obs)))

    def apply(Y, out):  # out = S C S^T Y, whitened, a group of columns at a time (no full-size temporaries)
        for j in range(0, Y.shape[1], group):
            part = np.ascontiguousarray(Y[:, j:j + group])
            part -= E @ (E.T @ part)
            _, F = normals.solve_more(topo, sol.reduced, np.zeros((topo.dim, part.shape[1])),
                                      part.reshape(n, 3, -1))
            F = F.reshape(3 * n, -1)
            F -= E @ (E.T @ F)
            out[:, j:j + group] = F
        return out

    # a small block keeps most of its shape beside the modes: at most a quarter of its dimensions are modes
    # (all of them would leave nothing per target, and the comparison's weights would be singular)
    k = min(k, max(0, (3 * n - E.shape[1]) // 4))
    if k == 0:
        return np.zeros((n, 3, 0))
    m = min(k + MODE_OVERSAMPLING, 3 * n - E.shape[1])
    Y = np.random.default_rng(seed).standard_normal((3 * n, m))
    Z = np.empty_like(Y)
    for _ in range(MODE_POWER_STEPS):
        Y = _orthonormal(apply(Y, Z))
    Z = apply(Y, Z)
    core = 0.5 * (Y.T @ Z + Z.T @ Y)
    w, U = np.linalg.eigh(core)
    keep = w > w.max() * 1e-12
    B = Z @ (U[:, keep] / np.sqrt(w[keep]))  # Nystrom: S C S^T ~ B B^T
    # B B^T's largest eigenvectors from the small B^T B = V s^2 V^T: B V = U s (cheaper than an SVD of B)
    s2, Vb = np.linalg.eigh(B.T @ B)
    order = np.argsort(s2)[::-1][:min(k, len(s2))]
    return (B @ Vb[:, order] * sol.sigma0).reshape(n, 3, len(order))


SIMILARITY = ("tX", "tY", "tZ", "rX", "rY", "rZ", "scale")  # the similarity coordinates of the points' errors


@dataclass(frozen=True)
class DatumPart:
    """What the block's datum and scale add to its shape covariance: ``C = S C S^T + W`` with
    ``W = sum_i sign_i u_i u_i^T`` (:func:`datum_part`).

    Attributes
    ----------
    modes : (n, 3, m) ndarray, the u_i (m <= 14), in the solution's frame and units, sigma0^2 included
    signs : (m,) ndarray of +1 / -1
    similarity_cov : (7, 7) ndarray, covariance of the points' errors' similarity coordinates
        :data:`SIMILARITY` (shifts and rotations about the centroid of the points, the relative scale), in
        the solution's units, sigma0^2 included
    """

    modes: np.ndarray
    signs: np.ndarray
    similarity_cov: np.ndarray

    def transformed(self, s: float, R: np.ndarray) -> "DatumPart":
        """The same part after the block is moved by ``x -> s R x + t``."""
        T = np.zeros((7, 7))
        T[0:3, 0:3], T[3:6, 3:6], T[6, 6] = s * R, R, 1.0
        return DatumPart(modes=s * np.einsum("ij,njk->nik", R, self.modes), signs=self.signs,
                         similarity_cov=T @ self.similarity_cov @ T.T)


def datum_part(sol, kind: str, inner_with_scale: bool) -> DatumPart:
    """The part of the point covariances that the block's datum and scale carry: ``W = C - S C S^T``.

    ``S C S^T`` is the shape covariance (:func:`shape_covariance`, :func:`shape_modes`); the contract's
    covariance C of the block's own datum (control, or inner constraints over the points) also holds the
    errors of the whole block's shift, rotation and scale, which every target shares.  With
    ``P = E M E^T`` (E the 7 similarity motions of the points, ``M = (E^T E)^-1``) and ``F = C E``:
    ``C = (S + P) C (S + P)^T = S C S^T + A E^T + E A^T + E B E^T``, ``A = S F M`` (the covariance of the
    shape with the similarity coordinates ``g = M E^T e`` of the errors), ``B = M E^T F M`` (that of g).
    The rank-14 part is written as signed modes by an eigen-decomposition of its 14 x 14 core in an
    orthonormal basis of ``[E A]``.  F comes from one solve with 7 right-hand sides.

    In the datum of inner constraints (a free network, ``inner_with_scale`` False: the distances give the
    scale) the errors have no shift or rotation, ``C E = [0, S6 C_min x]``: only the scale remains; with
    control, all seven (the tilt of the block against the control's vertical among them); with the scale
    in the inner constraints too (no distances, no control) there is nothing (the scale is arbitrary).

    Parameters
    ----------
    sol : the solution after :func:`precision` or :func:`point_covariances`, before the datum's move
    kind : "control" or "free"
    inner_with_scale : the free network's inner constraints include the scale

    Returns
    -------
    DatumPart in the solution's frame and units
    """
    topo, n = sol.topo, sol.topo.n_points
    E = null_space_of_points(sol.X, with_scale=True)  # (n, 3, 7)
    M = np.linalg.inv(np.einsum("nid,nie->de", E, E))
    _, F = normals.solve_more(topo, sol.reduced, np.zeros((topo.dim, 7)), E)  # C_min E, whitened
    if kind == "free":
        scale_column = F[:, :, 6].copy()
        F = np.zeros_like(F)
        if not inner_with_scale:  # C = S6 C_min S6^T, and S6^T E = [0, x]
            E6 = E[:, :, :6]
            M6 = np.linalg.inv(np.einsum("nid,nie->de", E6, E6))
            F[:, :, 6] = scale_column - E6 @ (M6 @ np.einsum("nid,ni->d", E6, scale_column))
    EtF = np.einsum("nid,nie->de", E, F)
    B = M @ EtF @ M
    A = np.matmul(F - np.matmul(E, M @ EtF), M)  # S F M
    Z = np.concatenate([E, A], axis=2).reshape(3 * n, 14)
    Q, Rq = np.linalg.qr(Z)
    core = np.block([[B, np.eye(7)], [np.eye(7), np.zeros((7, 7))]])
    lam, W = np.linalg.eigh(Rq @ core @ Rq.T)
    keep = np.abs(lam) > 1e-12 * max(np.abs(lam).max(), 1e-300)
    modes = (Q @ (W[:, keep] * np.sqrt(np.abs(lam[keep])))).reshape(n, 3, -1) * sol.sigma0
    return DatumPart(modes=modes, signs=np.sign(lam[keep]), similarity_cov=B * sol.sigma0 ** 2)


WEAK_RAYS = 2  # a distance's end seen by this many photographs or fewer is weakly determined
WEAK_SIGMA_SHARE = 1.5  # or one whose sigma along the distance is this many times the targets' median sigma
WEAK_SCALE_SHARE = 0.5  # the scale rests on weak distances when they carry this share of its weight or more


def scale_support(X: np.ndarray, shape_cov: np.ndarray, n_rays: np.ndarray, names: np.ndarray, ends: np.ndarray,
                  lengths: np.ndarray, sigmas: np.ndarray, block_names: np.ndarray, scale_sigma: float, kind: str,
                  n_control: int, n_distances: int) -> dict:
    """What the block's scale rests on, and a warning where it rests on weakly determined targets.

    Each measured distance fixes the scale to ``sqrt(s_shape^2 + s_d^2) / L``: ``s_shape`` is the block's own
    sigma of the distance from its two ends' shape covariances along it (the images alone, without the
    scale; the ends' correlation left out), ``s_d`` the measured distance's sigma.  Its share of the scale is
    its weight ``1 / (that)^2`` over their sum.  An end seen by :data:`WEAK_RAYS` photographs or fewer, or
    with a sigma along the distance :data:`WEAK_SIGMA_SHARE` times the targets' median or more, is weak; the
    scale rests on weak targets when it comes from distances alone and weak distances carry
    :data:`WEAK_SCALE_SHARE` of its weight, or when there is one distance only.

    Parameters
    ----------
    X : (n, 3) ndarray, m; shape_cov : (n, 3, 3) ndarray, m^2; n_rays : (n,) ints; names : (n,) the points
    ends : (k, 2) ints into ``block_names``; lengths, sigmas : (k,) ndarrays, m, the measured distances
    scale_sigma : float, the block's scale sigma (relative); kind : "control" or "free"
    n_control, n_distances : how many control points and used distances give the scale

    Returns
    -------
    dict: ``scale_from`` (words), ``distances`` (per distance: ends, rays, sigmas along it, ppm, share, weak),
    ``scale_rests_on_weak_targets``, ``warnings`` (one line or none)
    """
    row = {str(name): i for i, name in enumerate(names)}
    point_sigma = np.sqrt(np.trace(shape_cov, axis1=1, axis2=2) / 3.0)
    median_sigma = float(np.median(point_sigma)) if len(point_sigma) else 0.0
    records = []
    for (ia, ib), length, sigma in zip(ends, lengths, sigmas):
        a, b = row.get(str(block_names[ia])), row.get(str(block_names[ib]))
        if a is None or b is None:
            continue
        u = (X[b] - X[a]) / np.linalg.norm(X[b] - X[a])
        along = np.sqrt([u @ shape_cov[a] @ u, u @ shape_cov[b] @ u])
        total = float(np.sqrt(along @ along + sigma ** 2))
        weak = bool(min(n_rays[a], n_rays[b]) <= WEAK_RAYS or along.max() >= WEAK_SIGMA_SHARE * median_sigma)
        records.append({"from": str(names[a]), "to": str(names[b]), "length_m": float(length),
                        "ends_rays": [int(n_rays[a]), int(n_rays[b])], "ends_sigma_along_mm": (along * 1e3).tolist(),
                        "measured_sigma_mm": float(sigma * 1e3), "sigma_ppm": total / float(length) * 1e6,
                        "weak": weak})
    weights = np.array([1.0 / r["sigma_ppm"] ** 2 for r in records])
    for r, w in zip(records, weights):
        r["share"] = float(w / weights.sum())
    weak_share = float(sum(r["share"] for r in records if r["weak"]))
    from_distances = kind == "free" and n_distances > 0
    words = (f"control ({n_control} points)" + (f" and {n_distances} distance(s)" if n_distances else "")
             if kind == "control" else f"{n_distances} distance(s)" if n_distances else "nothing (arbitrary)")
    rests = bool(from_distances and records and (len(records) == 1 or weak_share >= WEAK_SCALE_SHARE))
    warnings = []
    if rests:
        carried = [r for r in records if r["weak"]] or records
        names_text = "; ".join(f"{r['from']}-{r['to']} ({r['length_m']:.2f} m, ends seen by {r['ends_rays'][0]} and "
                               f"{r['ends_rays'][1]} photographs, sigmas along it {r['ends_sigma_along_mm'][0]:.0f} "
                               f"and {r['ends_sigma_along_mm'][1]:.0f} mm)" for r in carried)
        one = "one distance only (unchecked)" if len(records) == 1 else "weakly determined targets"
        warnings.append(f"the block's scale (sigma {scale_sigma * 1e6:.0f} ppm) rests on {one}: {names_text}; "
                        "measure distances between well-intersected targets (seen by 4 or more photographs), or "
                        "give control points")
    return {"scale_from": words, "distances": records, "scale_rests_on_weak_targets": rests, "warnings": warnings}


def inner_constraint_datum(sol, model, X_ref: np.ndarray, with_scale: bool):
    """Move a free-network solution to the datum of inner constraints over the object points.

    The adjusted points are fitted to their approximate coordinates ``X_ref`` by
    a similarity (no scale when distances give it) and the whole block follows;
    the point covariances and the reduced-parameter covariance are S-transformed
    to that datum (``C' = S C S^T``, ``S = I - E (E_p^T E_p)^-1 [0 E_p^T]``).
    Requires :func:`precision` first.
    """
    topo = sol.topo
    E_r = model.null_space_of_reduced(sol.params, sol.X, sol.extra, topo, with_scale)  # (dim, d)
    point_cov, F_r, M, EtF = _s_transformed_points(sol, with_scale)
    s2 = sol.sigma0 ** 2
    ErM = E_r @ M
    C_red = sol.C_reduced - ErM @ F_r.T - F_r @ ErM.T + ErM @ EtF @ ErM.T
    s, R, t = similarity(sol.X, X_ref, with_scale)
    sol.X = s * sol.X @ R.T + t
    sol.params = model.transform_params(sol.params, s, R, t)
    sol.point_cov = s2 * s * s * np.matmul(np.matmul(R, point_cov), R.T)
    if sol.shape_cov is not None:
        sol.shape_cov = s * s * np.matmul(np.matmul(R, sol.shape_cov), R.T)
    if sol.shape_modes is not None:
        sol.shape_modes = s * np.einsum("ij,njk->nik", R, sol.shape_modes)
    if sol.datum_part is not None:
        sol.datum_part = sol.datum_part.transformed(s, R)
    sol.C_reduced = model.transform_reduced_cov(C_red, s, R, t, sol.params, topo)
    return sol
