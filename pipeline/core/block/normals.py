"""Normal equations of a photogrammetric block, reduced over 3x3 point blocks (eq. 2.11, 2.12; 3.6-3.8).

The unknowns are split in two:

* *reduced* parameters, kept in the dense reduced system: ``p`` per station
  (11 DLT parameters), ``g`` global ones (the distortion terms of eq. 3.1 in
  the calibrate stage), and the coordinates of the few points that distance
  observations couple to each other;
* *eliminated* parameters: X, Y, Z of every other point, whose 3x3 normal
  blocks are inverted in closed form and eliminated (the Schur complement),
  then recovered point by point (back-substitution, eq. 2.12 / 3.8).

All inputs are *whitened* (each observation pre-multiplied by the inverse
Cholesky factor of its covariance), so every normal matrix is ``J^T J``.
Observations are stored station-major, so that each station's rows form one
contiguous block and its direct terms are single matrix multiplications.  The
elimination of the points, the back-substitution and the covariances and
leverages run point by point in compiled kernels (:mod:`pipeline.core.block.kernels`),
which accumulate the station blocks of the Schur complement in a contiguous
(m, m, p, p) array; the further solves (:func:`solve_more`) are one matrix
product per station.

Notation per observation o (station s, point j, both 2-row blocks):
``Jr_o`` (2, q) derivatives by the station's and the global parameters
(q = p + g), ``Jp_o`` (2, 3) by the point.  For a point, ``N_j = sum Jp^T Jp``
(+ priors) = ``L_j L_j^T``; ``K_o = Jp_o^T Jr_o`` (3, q); ``Z_o = L_j^-1 K_o``.
The reduced matrix is ``sum Jr^T Jr - sum_j sum_{o,o' in j} Z_o^T Z_o'``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from . import kernels, precision_kernels


# ---------------------------------------------------------------------------------------------
# topology: who sees what, computed once per set of observations


@dataclass
class Topology:
    """Index structure of a block; observations must be sorted by station.

    Parameters
    ----------
    station, point : (n_obs,) int indices of each observation
    n_stations, n_points : counts
    p : parameters per station; g : global parameters
    reduced_points : point indices kept in the reduced system (distance ends)
    """

    station: np.ndarray
    point: np.ndarray
    n_stations: int
    n_points: int
    p: int
    g: int = 0
    reduced_points: np.ndarray = field(default_factory=lambda: np.zeros(0, int))

    def __post_init__(self):
        self.station = np.asarray(self.station, np.int64)
        self.point = np.asarray(self.point, np.int64)
        if np.any(np.diff(self.station) < 0):
            raise ValueError("observations must be sorted by station")
        n_obs = len(self.station)
        self.n_obs = n_obs
        self.reduced_points = np.asarray(self.reduced_points, np.int64)
        k = len(self.reduced_points)
        self.dim = self.p * self.n_stations + self.g + 3 * k
        # reduced-system position of each reduced point (or -1)
        self.reduced_slot = np.full(self.n_points, -1, np.int64)
        self.reduced_slot[self.reduced_points] = np.arange(k)
        on_reduced = self.reduced_slot[self.point] >= 0
        self.elim = np.flatnonzero(~on_reduced)  # observations of eliminated points (station-major)
        self.red = np.flatnonzero(on_reduced)
        self.station_start = np.searchsorted(self.station, np.arange(self.n_stations + 1))
        es = self.station[self.elim]
        self.elim_station_start = np.searchsorted(es, np.arange(self.n_stations + 1))
        # the eliminated observations point by point (within a point in station order), for the kernels
        self.elim_station = np.ascontiguousarray(self.station[self.elim])
        self.elim_point = np.ascontiguousarray(self.point[self.elim])
        self.elim_by_point = np.argsort(self.elim_point, kind="stable")
        self.elim_point_start = np.searchsorted(self.elim_point[self.elim_by_point], np.arange(self.n_points + 1))
        # ... as indices of the observations themselves: the reduction and the back-substitution read the whole
        # linearisation's arrays through them (no copy of the eliminated observations' rows)
        self.elim_obs_by_point = np.ascontiguousarray(self.elim[self.elim_by_point])
        ps, ss = self.elim_point[self.elim_by_point], self.elim_station[self.elim_by_point]
        if np.any((ps[1:] == ps[:-1]) & (ss[1:] == ss[:-1])):
            raise ValueError("a station observes a point more than once")

    def station_cols(self, s):
        """Reduced-system columns of station s followed by the global ones."""
        base = np.arange(self.p) + self.p * s
        return np.concatenate([base, self.p * self.n_stations + np.arange(self.g)])

    def point_cols(self, j):
        slot = self.reduced_slot[j]
        start = self.p * self.n_stations + self.g + 3 * slot
        return np.arange(start, start + 3)


# ---------------------------------------------------------------------------------------------
# one linear system


@dataclass
class Terms:
    """Whitened Jacobians and residuals of one linearisation.

    Jr : (n_obs, 2, q) by station (+ global) parameters; Jp : (n_obs, 2, 3) by the point;
    r : (n_obs, 2) whitened residuals (observed - computed).
    station_N, station_b : (m, p, p), (m, p) extra normal terms per station (constraints).
    point_N, point_b : (n_points, 3, 3), (n_points, 3) extra terms per point (priors, datum).
    reduced_N, reduced_b : (dim, dim), (dim,) extra terms on the reduced system, or None
    (distances, global priors).
    """

    Jr: np.ndarray
    Jp: np.ndarray
    r: np.ndarray
    station_N: np.ndarray
    station_b: np.ndarray
    point_N: np.ndarray
    point_b: np.ndarray
    reduced_N: np.ndarray | None = None
    reduced_b: np.ndarray | None = None
    extra_sum_squares: float = 0.0  # weighted squares of the non-image observations


@dataclass
class Reduced:
    """A factorised reduced system and what back-substitution needs."""

    cho: tuple
    scale: np.ndarray  # Jacobi scaling of the reduced system
    Linv: np.ndarray  # (n_points, 3, 3) inverse Cholesky factors of the point blocks
    Jp: np.ndarray  # (n_obs, 2, 3) point Jacobians of the observations (the eliminated ones at topo.elim)
    Jr: np.ndarray  # (n_obs, 2, q) their reduced-parameter Jacobians
    Zg: np.ndarray  # (n_points, 3, g) per point, the sum of its observations' global columns
    bp: np.ndarray  # (n_points, 3) point right-hand sides
    x_reduced: np.ndarray
    x_points: np.ndarray
    Zs: np.ndarray | None = None  # (n_elim, 3, p) the station columns of Z_o, formed by station_z when needed


def station_z(topo: Topology, red: Reduced) -> np.ndarray:
    """The station columns ``Zs_o = L_j^-1 Jp_o^T Jr_o[:, :p]`` of every eliminated observation (n_elim, 3, p),
    formed on the first call and kept in ``red``: the precision and further solves need them, the iterations
    do not (the reduction forms each point's while it eliminates the point)."""
    if red.Zs is None:
        red.Zs = precision_kernels.station_z(red.Jp, red.Jr, red.Linv, topo.elim, topo.elim_point, topo.p)
    return red.Zs


def _add_block(R, rows, cols, M):
    R[np.ix_(rows, cols)] += M


def _direct_terms(topo: Topology, t: Terms, R: np.ndarray, b: np.ndarray):
    """Every observation's direct terms on its station (+ global) parameters, and the station terms."""
    p, q = topo.p, topo.p + topo.g
    for s in range(topo.n_stations):
        lo, hi = topo.station_start[s], topo.station_start[s + 1]
        if hi == lo:
            continue
        J = t.Jr[lo:hi].reshape(-1, q).astype(float)  # the sums in double (dlt.JACOBIAN_DTYPE)
        cols = topo.station_cols(s)
        _add_block(R, cols, cols, J.T @ J)
        b[cols] += J.T @ t.r[lo:hi].reshape(-1)
        R[p * s:p * s + p, p * s:p * s + p] += t.station_N[s]
        b[p * s:p * s + p] += t.station_b[s]


def _eliminate_points(topo: Topology, t: Terms, R: np.ndarray, b: np.ndarray):
    """Subtract the eliminated points' terms from the reduced system (the Schur complement,
    :func:`pipeline.core.block.kernels.reduce_points`): every pair of a point's observations (their stations'
    block), the stations' blocks with the globals, the globals' block, and the right-hand side.

    A point's row block of ``Z`` is its stations' ``Zs_o`` side by side and, for the globals, the sum
    ``Zg_j`` of its observations' global parts; the pair products run over the station columns only
    (p x p per pair of a point's observations, not (p + g) squared).  The kernel sums the upper triangle
    of the station part (blocks s < u, and the upper triangles of the diagonal blocks); the lower one is
    its transpose.

    The kernel reads the linearisation's whole arrays through the eliminated observations' indices
    (``topo.elim_obs_by_point``): a copy of their rows, some 100 MB at 500,000 image points, was most of this
    function's own time when the block keeps points in the reduced system (distance ends).

    Returns the points' right-hand sides, which points have observations, the inverse Cholesky factors of their
    blocks and ``Zg`` per point.
    """
    p, m, g = topo.p, topo.n_stations, topo.g
    S, SG, GG = np.zeros((m, m, p, p)), np.zeros((m, p, g)), np.zeros((g, g))
    Linv, bp, Zg, active = kernels.reduce_points(
        t.Jp, t.Jr, t.r, np.ascontiguousarray(t.point_N, float), np.ascontiguousarray(t.point_b, float),
        topo.station, topo.elim_obs_by_point, topo.elim_point_start, p, m, S, SG, GG, b)
    pm = p * m
    upper = S.transpose(0, 2, 1, 3).reshape(pm, pm)
    diagonal = np.arange(pm)
    R[:pm, :pm] -= upper + upper.T
    R[diagonal, diagonal] += upper[diagonal, diagonal]  # counted twice above
    SG = SG.reshape(pm, g)
    R[:pm, pm:pm + g] -= SG
    R[pm:pm + g, :pm] -= SG.T
    R[pm:pm + g, pm:pm + g] -= GG
    return bp, active, Linv, Zg


def _reduced_point_terms(topo: Topology, t: Terms, R: np.ndarray, b: np.ndarray):
    """Reduced points: their observations enter the reduced system directly (the station-station part is
    already in the direct terms), then their own terms and the extra reduced terms (distances, priors)."""
    for o in topo.red:
        cs = topo.station_cols(topo.station[o])
        cp = topo.point_cols(topo.point[o])
        Jr, Jp = t.Jr[o].astype(float), t.Jp[o].astype(float)  # the products in double (dlt.JACOBIAN_DTYPE)
        cross = Jr.T @ Jp
        _add_block(R, cs, cp, cross)
        _add_block(R, cp, cs, cross.T)
        _add_block(R, cp, cp, Jp.T @ Jp)
        b[cp] += Jp.T @ t.r[o]
    for j in topo.reduced_points:
        cp = topo.point_cols(j)
        _add_block(R, cp, cp, t.point_N[j])
        b[cp] += t.point_b[j]
    if t.reduced_N is not None:
        R += t.reduced_N
        b += t.reduced_b


def reduce_and_solve(topo: Topology, t: Terms) -> Reduced:
    """Form the reduced normal equations (eq. 2.12 / 3.7), solve, back-substitute (eq. 3.8)."""
    p, g, m = topo.p, topo.g, topo.n_stations
    R = np.zeros((topo.dim, topo.dim))
    b = np.zeros(topo.dim)
    _direct_terms(topo, t, R, b)
    bp, active, Linv, Zg = _eliminate_points(topo, t, R, b)
    _reduced_point_terms(topo, t, R, b)

    # Jacobi-scaled Cholesky of the reduced system
    d = np.sqrt(np.diag(R))
    d[d == 0] = 1.0
    scale = 1.0 / d
    cho = scipy.linalg.cho_factor(R * scale[:, None] * scale[None, :], lower=False, check_finite=False)
    x_red = scipy.linalg.cho_solve(cho, b * scale, check_finite=False) * scale

    x_pts = np.zeros((topo.n_points, 3))
    x_pts[topo.reduced_points] = x_red[p * m + g:].reshape(-1, 3)
    # back-substitution: dX_j = N_j^-1 (b_j - sum_o K_o dx_r(o))
    solved = kernels.back_substitute(t.Jp, t.Jr, Linv, bp, topo.elim_obs_by_point, topo.elim_point_start,
                                     topo.station, x_red, p, m)
    x_pts[active] = solved[active]
    return Reduced(cho=cho, scale=scale, Linv=Linv, Jp=t.Jp, Jr=t.Jr, Zg=Zg, bp=bp, x_reduced=x_red, x_points=x_pts)


def reduced_inverse(red: Reduced) -> np.ndarray:
    """The inverse of the reduced normal matrix (the covariance of the reduced parameters, unscaled)."""
    n = len(red.scale)
    inv = scipy.linalg.cho_solve(red.cho, np.eye(n), check_finite=False)
    return inv * red.scale[:, None] * red.scale[None, :]


def point_covariances_and_leverage(topo: Topology, t: Terms, red: Reduced, C: np.ndarray, points: bool = True,
                                   leverage: bool = True):
    """3x3 covariance blocks of all points and the 2x2 leverage ``h_o = A_o Q A_o^T`` of every observation
    (each only where asked for: ``points``, ``leverage``; the other is returned as zeros).

    ``C`` is :func:`reduced_inverse`.  Both are in whitened units (multiply the covariances by sigma0^2).

    With ``Z_j`` the point's row block of ``L_j^-1 K`` (3, dim) and ``inner = I + Z_j C Z_j^T``, the
    point's covariance is ``L^-T inner L^-1``; for an observation o of station s (``G_o = Jp_o L^-T``,
    2x3; ``own`` its station's and the global columns) the leverage of the full inverse ``Q`` expands to
    ``h_o = Jr_o C[own, own] Jr_o^T - G_o (Z_j C)[:, own] Jr_o^T - (...)^T + G_o inner G_o^T``.
    :func:`pipeline.core.block.precision_kernels.covariances_and_leverages` evaluates it point by point from C's
    blocks; nothing of the size (observations x dim) is formed.

    Returns
    -------
    cov : (n_points, 3, 3); h : (n_obs, 2, 2)
    """
    p, g, m = topo.p, topo.g, topo.n_stations
    pm = p * m
    e = topo.elim
    cov = np.zeros((topo.n_points, 3, 3))
    h = np.zeros((topo.n_obs, 2, 2))
    Cb = np.ascontiguousarray(C[:pm, :pm].reshape(m, p, m, p).transpose(0, 2, 1, 3))
    Csg = np.ascontiguousarray(C[:pm, pm:pm + g].reshape(m, p, g))
    Cgg = np.ascontiguousarray(C[pm:pm + g, pm:pm + g])
    h_elim = h if len(e) == topo.n_obs else np.zeros((len(e), 2, 2))
    precision_kernels.covariances_and_leverages(
        station_z(topo, red), red.Zg, red.Jp, red.Jr, red.Linv, topo.elim, topo.elim_station, topo.elim_by_point,
        topo.elim_point_start, Cb, Csg, Cgg, p, points, leverage, cov, h_elim)
    if h_elim is not h:
        h[e] = h_elim
    for j in topo.reduced_points:
        cp = topo.point_cols(j)
        cov[j] = C[np.ix_(cp, cp)]
    for o in (topo.red if leverage else ()):
        cols = np.concatenate([topo.station_cols(topo.station[o]), topo.point_cols(topo.point[o])])
        A = np.concatenate([t.Jr[o], t.Jp[o]], axis=1).astype(float)
        h[o] = A @ C[np.ix_(cols, cols)] @ A.T
    return cov, h


def solve_more(topo: Topology, red: Reduced, b_reduced: np.ndarray, bp: np.ndarray):
    """Solve the factorised system again for other right-hand sides (columns).

    The sums over observations are one matrix product per station (its eliminated observations are
    contiguous, and a station sees a point once): nothing of the size of the observations times the
    right-hand sides is formed.

    Parameters
    ----------
    b_reduced : (dim, r) right-hand sides of the reduced parameters (before reduction)
    bp : (n_points, 3, r) right-hand sides of the points
    Returns
    -------
    x_reduced (dim, r), x_points (n_points, 3, r)
    """
    p, g, m = topo.p, topo.g, topo.n_stations
    e = topo.elim
    Zs = station_z(topo, red)
    b = b_reduced.copy()
    for j in topo.reduced_points:
        b[topo.point_cols(j)] += bp[j]
    y = np.matmul(red.Linv, bp)  # (n_points, 3, r)
    r = b.shape[1]
    point_of = topo.point[e]
    starts = topo.elim_station_start
    for s in range(m):  # sum over the station's observations of Zs_o' y_j(o)
        lo, hi = starts[s], starts[s + 1]
        if hi > lo:
            b[p * s:p * s + p] -= Zs[lo:hi].reshape(-1, p).T @ y[point_of[lo:hi]].reshape(-1, r)
    if g:  # and over the points of Zg_j' y_j
        b[p * m:p * m + g] -= red.Zg.reshape(-1, g).T @ y.reshape(-1, r)
    x_red = scipy.linalg.cho_solve(red.cho, b * red.scale[:, None], check_finite=False) * red.scale[:, None]
    # back-substitution: x_j = N_j^-1 (b_j - sum_o K_o x) = L_j^-T (y_j - sum_o Z_o x), one product per station
    w = np.zeros_like(y)
    for s in range(m):  # a station sees a point once
        lo, hi = starts[s], starts[s + 1]
        if hi > lo:
            w[point_of[lo:hi]] += (Zs[lo:hi].reshape(-1, p) @ x_red[p * s:p * s + p]).reshape(-1, 3, r)
    if g:
        w += np.matmul(red.Zg, x_red[p * m:p * m + g])
    x_pts = np.matmul(red.Linv.transpose(0, 2, 1), y - w)
    x_pts[topo.reduced_points] = x_red[p * m + g:].reshape(-1, 3, r)
    return x_red, x_pts
