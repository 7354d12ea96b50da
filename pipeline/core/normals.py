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
contiguous block and its products are single matrix multiplications; the
products between two stations are formed once per pair of stations over
their common points (no Python loop over observations).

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
import scipy.sparse as sp


# ---------------------------------------------------------------------------------------------
# closed-form 3x3 algebra, vectorised over (n, 3, 3)


def cholesky3(N):
    """Lower Cholesky factors of (n, 3, 3) symmetric positive definite matrices."""
    a11, a21, a22 = N[:, 0, 0], N[:, 1, 0], N[:, 1, 1]
    a31, a32, a33 = N[:, 2, 0], N[:, 2, 1], N[:, 2, 2]
    l11 = np.sqrt(a11)
    l21 = a21 / l11
    l31 = a31 / l11
    l22 = np.sqrt(a22 - l21 * l21)
    l32 = (a32 - l31 * l21) / l22
    l33 = np.sqrt(a33 - l31 * l31 - l32 * l32)
    L = np.zeros_like(N)
    L[:, 0, 0], L[:, 1, 0], L[:, 2, 0] = l11, l21, l31
    L[:, 1, 1], L[:, 2, 1], L[:, 2, 2] = l22, l32, l33
    return L


def inv_lower3(L):
    """Inverses of (n, 3, 3) lower-triangular matrices."""
    l11, l21, l31 = L[:, 0, 0], L[:, 1, 0], L[:, 2, 0]
    l22, l32, l33 = L[:, 1, 1], L[:, 2, 1], L[:, 2, 2]
    M = np.zeros_like(L)
    M[:, 0, 0] = 1 / l11
    M[:, 1, 1] = 1 / l22
    M[:, 2, 2] = 1 / l33
    M[:, 1, 0] = -l21 / (l11 * l22)
    M[:, 2, 1] = -l32 / (l22 * l33)
    M[:, 2, 0] = (l21 * l32 - l22 * l31) / (l11 * l22 * l33)
    return M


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
        n_elim = len(self.elim)
        # per-point / per-station sums through sparse indicator matrices
        self.point_sum = sp.csr_matrix((np.ones(n_elim), (self.point[self.elim], np.arange(n_elim))),
                                       shape=(self.n_points, n_elim))
        self.station_sum = sp.csr_matrix((np.ones(n_elim), (self.station[self.elim], np.arange(n_elim))),
                                         shape=(self.n_stations, n_elim))
        self._pairs()

    def station_cols(self, s):
        """Reduced-system columns of station s followed by the global ones."""
        base = np.arange(self.p) + self.p * s
        return np.concatenate([base, self.p * self.n_stations + np.arange(self.g)])

    def point_cols(self, j):
        slot = self.reduced_slot[j]
        start = self.p * self.n_stations + self.g + 3 * slot
        return np.arange(start, start + 3)

    def _pairs(self):
        """Pairs (o, o') of eliminated observations of one point, grouped by station pair s < t."""
        e = self.elim
        order = np.lexsort((self.station[e], self.point[e]))
        pts = self.point[e][order]
        obs = np.arange(len(e))[order]  # positions within the eliminated list
        first, second = [], []
        for d in range(1, len(obs)):  # d-th neighbour in the point-sorted list: up to the most rays a point has
            same = pts[:-d] == pts[d:]
            if not same.any():
                break
            first.append(obs[:-d][same])
            second.append(obs[d:][same])
        a = np.concatenate(first) if first else np.zeros(0, np.int64)
        b = np.concatenate(second) if second else np.zeros(0, np.int64)
        sa, sb = self.station[e][a], self.station[e][b]
        key = sa * self.n_stations + sb
        srt = np.argsort(key, kind="stable")
        a, b, key = a[srt], b[srt], key[srt]
        cuts = np.flatnonzero(np.diff(key)) + 1
        bounds = np.concatenate([[0], cuts, [len(key)]])
        self.pair_groups = [(int(key[i] // self.n_stations), int(key[i] % self.n_stations), a[i:j], b[i:j])
                            for i, j in zip(bounds[:-1], bounds[1:]) if j > i]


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
    Jp: np.ndarray  # (n_elim, 2, 3) point Jacobians of the eliminated observations
    Jr: np.ndarray  # (n_elim, 2, q) their reduced-parameter Jacobians
    Zs: np.ndarray  # (n_elim, 3, p) the station columns of Z_o (contiguous: the pair products gather its rows)
    Zg: np.ndarray  # (n_points, 3, g) per point, the sum of its observations' global columns
    bp: np.ndarray  # (n_points, 3) point right-hand sides
    x_reduced: np.ndarray
    x_points: np.ndarray


def _add_block(R, rows, cols, M):
    R[np.ix_(rows, cols)] += M


def _direct_terms(topo: Topology, t: Terms, R: np.ndarray, b: np.ndarray):
    """Every observation's direct terms on its station (+ global) parameters, and the station terms."""
    p, q = topo.p, topo.p + topo.g
    for s in range(topo.n_stations):
        lo, hi = topo.station_start[s], topo.station_start[s + 1]
        if hi == lo:
            continue
        J = t.Jr[lo:hi].reshape(-1, q)
        cols = topo.station_cols(s)
        _add_block(R, cols, cols, J.T @ J)
        b[cols] += J.T @ t.r[lo:hi].reshape(-1)
        R[p * s:p * s + p, p * s:p * s + p] += t.station_N[s]
        b[p * s:p * s + p] += t.station_b[s]


def _point_blocks(topo: Topology, t: Terms):
    """The eliminated observations' Jacobians, the point blocks' inverse Cholesky factors and Z_o."""
    e = topo.elim
    if len(e) == topo.n_obs:  # no reduced points: views, not copies
        Jp, Jr, r = t.Jp, t.Jr, t.r
    else:
        Jp, Jr, r = t.Jp[e], t.Jr[e], t.r[e]
    JtJ = _gram2(Jp)
    N = (topo.point_sum @ JtJ).reshape(-1, 3, 3) + t.point_N
    bp = (topo.point_sum @ (Jp[:, 0] * r[:, 0:1] + Jp[:, 1] * r[:, 1:2])) + t.point_b
    active = np.zeros(topo.n_points, bool)
    active[topo.point[e]] = True
    N[~active] = np.eye(3)  # reduced or unobserved points: placeholders, never used
    Linv = inv_lower3(cholesky3(N))
    # G_o = L_j^-1 Jp_o^T (3, 2); Z_o = G_o Jr_o = L_j^-1 K_o, with K_o = Jp_o^T Jr_o never formed.
    # G stays a batched matmul: written out it rounds differently (1e-16), and the initial orientation of the
    # DBAT camcal block then fails (docs/benchmarks.md)
    G = np.matmul(Linv[topo.point[e]], Jp.transpose(0, 2, 1))
    p = topo.p
    Zs = np.multiply(G[:, :, 0:1], Jr[:, 0:1, :p])
    Zs += G[:, :, 1:2] * Jr[:, 1:2, :p]
    Zg = np.multiply(G[:, :, 0:1], Jr[:, 0:1, p:])
    Zg += G[:, :, 1:2] * Jr[:, 1:2, p:]
    # per point: all the globals need (a point's row block of Z has the sum of its observations' global parts)
    Zg = (topo.point_sum @ Zg.reshape(len(e), 3 * topo.g)).reshape(-1, 3, topo.g) if topo.g else \
        np.zeros((topo.n_points, 3, 0))
    return Jp, Jr, bp, active, Linv, G, Zs, Zg


def _subtract_pair(R, p, s, u, M):
    """``R[station s, station u] -= M`` and its transpose (slices: an index array per block cost more than the
    products at 150 photographs)."""
    sc, uc = slice(p * s, p * s + p), slice(p * u, p * u + p)
    R[sc, uc] -= M
    if s != u:
        R[uc, sc] -= M.T


def _schur(topo: Topology, Jr, bp, Linv, G, Zs, Zg, R: np.ndarray, b: np.ndarray):
    """Subtract the eliminated points' terms: diagonal station blocks, every station pair, right-hand side.

    A point's row block of ``Z`` is its stations' ``Zs_o`` side by side and, for the globals, the sum
    ``Zg_j`` of its observations' global parts; the pair products run over the station columns only
    (p x p per pair of a point's observations, not (p + g) squared), the globals' blocks are one product
    per station (``Zs^T Zg_j``) and one over the points (``Zg^T Zg``).
    """
    p, g, m = topo.p, topo.g, topo.n_stations
    e = topo.elim
    starts = topo.elim_station_start
    point_of = topo.point[e]
    gc = slice(p * m, p * m + g)
    if g:
        R[gc, gc] -= Zg.reshape(-1, g).T @ Zg.reshape(-1, g)
    for s in range(m):
        lo, hi = starts[s], starts[s + 1]
        if hi > lo:
            Zsub = Zs[lo:hi].reshape(-1, p)
            _subtract_pair(R, p, s, s, Zsub.T @ Zsub)
            if g:
                M = Zsub.T @ Zg[point_of[lo:hi]].reshape(-1, g)
                R[p * s:p * s + p, gc] -= M
                R[gc, p * s:p * s + p] -= M.T
    for s, u, ia, ib in topo.pair_groups:
        _subtract_pair(R, p, s, u, np.take(Zs, ia, axis=0).reshape(-1, p).T @ np.take(Zs, ib, axis=0).reshape(-1, p))
    y = np.einsum("nij,nj->ni", Linv, bp)  # L^-1 b_p per point
    w = np.einsum("nia,ni->na", G, y[topo.point[e]])  # G_o^T y_j (2,) per observation
    u = Jr[:, 0] * w[:, 0:1] + Jr[:, 1] * w[:, 1:2]  # Z_o^T y_j = Jr_o^T G_o^T y_j
    sums = topo.station_sum @ u
    b[:p * m] -= sums[:, :p].ravel()
    if g:
        b[p * m + np.arange(g)] -= sums[:, p:].sum(axis=0)


def _reduced_point_terms(topo: Topology, t: Terms, R: np.ndarray, b: np.ndarray):
    """Reduced points: their observations enter the reduced system directly (the station-station part is
    already in the direct terms), then their own terms and the extra reduced terms (distances, priors)."""
    for o in topo.red:
        cs = topo.station_cols(topo.station[o])
        cp = topo.point_cols(topo.point[o])
        cross = t.Jr[o].T @ t.Jp[o]
        _add_block(R, cs, cp, cross)
        _add_block(R, cp, cs, cross.T)
        _add_block(R, cp, cp, t.Jp[o].T @ t.Jp[o])
        b[cp] += t.Jp[o].T @ t.r[o]
    for j in topo.reduced_points:
        cp = topo.point_cols(j)
        _add_block(R, cp, cp, t.point_N[j])
        b[cp] += t.point_b[j]
    if t.reduced_N is not None:
        R += t.reduced_N
        b += t.reduced_b


def reduce_and_solve(topo: Topology, t: Terms) -> Reduced:
    """Form the reduced normal equations (eq. 2.12 / 3.7), solve, back-substitute (eq. 3.8)."""
    p, g, q, m = topo.p, topo.g, topo.p + topo.g, topo.n_stations
    e = topo.elim
    R = np.zeros((topo.dim, topo.dim))
    b = np.zeros(topo.dim)
    _direct_terms(topo, t, R, b)
    Jp, Jr, bp, active, Linv, G, Zs, Zg = _point_blocks(topo, t)
    _schur(topo, Jr, bp, Linv, G, Zs, Zg, R, b)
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
    xr = np.empty((len(e), q))
    xr[:, :p] = x_red[:p * m].reshape(m, p)[topo.station[e]]
    if g:
        xr[:, p:] = x_red[p * m + np.arange(g)]
    Jx = np.einsum("naq,nq->na", Jr, xr)
    Kx = Jp[:, 0] * Jx[:, 0:1] + Jp[:, 1] * Jx[:, 1:2]  # K_o dx_r = Jp_o^T (Jr_o dx_r)
    rhs = bp - topo.point_sum @ Kx
    Ninv = np.matmul(Linv.transpose(0, 2, 1), Linv)
    solved = np.einsum("nij,nj->ni", Ninv, rhs)
    x_pts[active] = solved[active]
    return Reduced(cho=cho, scale=scale, Linv=Linv, Jp=Jp, Jr=Jr, Zs=Zs, Zg=Zg, bp=bp, x_reduced=x_red, x_points=x_pts)


def _gram2(J):
    """Per observation J^T J of (n, 2, 3) blocks, flattened to (n, 9)."""
    a, b = J[:, 0], J[:, 1]
    out = np.empty((len(J), 3, 3))
    for i in range(3):
        for k in range(i, 3):
            out[:, i, k] = out[:, k, i] = a[:, i] * a[:, k] + b[:, i] * b[:, k]
    return out.reshape(len(J), 9)


def reduced_inverse(red: Reduced) -> np.ndarray:
    """The inverse of the reduced normal matrix (the covariance of the reduced parameters, unscaled)."""
    n = len(red.scale)
    inv = scipy.linalg.cho_solve(red.cho, np.eye(n), check_finite=False)
    return inv * red.scale[:, None] * red.scale[None, :]


def _point_cross_products(topo: Topology, red: Reduced, C: np.ndarray):
    """``V_o = Z_j C[:, station cols of o]`` (n_elim, 3, p) and ``U_j = Z_j C[:, global cols]`` (n_points, 3, g),
    with ``Z_j`` the point's whole row block of ``L_j^-1 K`` (its stations' ``Z_o`` side by side, their
    global parts summed): one product per station and two per pair of stations over their common points."""
    p, g, m = topo.p, topo.g, topo.n_stations
    n_elim = len(topo.elim)
    Zs = red.Zs
    point_of = topo.point[topo.elim]
    starts = topo.elim_station_start
    V = np.zeros((n_elim, 3, p))
    gc = slice(p * m, p * m + g)
    Zg = red.Zg
    U = np.matmul(Zg, C[gc, gc])
    to_global = np.empty((n_elim, 3, g))
    for s in range(m):
        lo, hi = starts[s], starts[s + 1]
        if hi == lo:
            continue
        sc = slice(p * s, p * s + p)
        Zsub = Zs[lo:hi].reshape(-1, p)
        V[lo:hi] = (Zsub @ C[sc, sc]).reshape(-1, 3, p)
        if g:
            V[lo:hi] += np.matmul(Zg[point_of[lo:hi]], C[gc, sc])
            to_global[lo:hi] = (Zsub @ C[sc, gc]).reshape(-1, 3, g)
    for s, u, ia, ib in topo.pair_groups:  # a station pair's common points: each once in ia and in ib
        sc, uc = slice(p * s, p * s + p), slice(p * u, p * u + p)
        V[ib] += (np.take(Zs, ia, axis=0).reshape(-1, p) @ C[sc, uc]).reshape(-1, 3, p)
        V[ia] += (np.take(Zs, ib, axis=0).reshape(-1, p) @ C[uc, sc]).reshape(-1, 3, p)
    if g:
        U += (topo.point_sum @ to_global.reshape(n_elim, 3 * g)).reshape(-1, 3, g)
    # inner_j = I + Z_j C Z_j^T = I + sum_o V_o Zs_o^T + U_j Zg_j^T
    VZ = np.matmul(V, Zs.transpose(0, 2, 1)).reshape(n_elim, 9)
    inner = (topo.point_sum @ VZ).reshape(-1, 3, 3) + np.matmul(U, Zg.transpose(0, 2, 1))
    inner[:, [0, 1, 2], [0, 1, 2]] += 1.0
    return V, U, inner


def point_covariances_and_leverage(topo: Topology, t: Terms, red: Reduced, C: np.ndarray, points: bool = True,
                                   leverage: bool = True):
    """3x3 covariance blocks of all points and the 2x2 leverage ``h_o = A_o Q A_o^T`` of every observation
    (each only where asked for: ``points``, ``leverage``; the other is returned as zeros).

    ``C`` is :func:`reduced_inverse`.  Both are in whitened units (multiply the covariances by sigma0^2).

    With ``Z_j`` the point's row block of ``L_j^-1 K`` (3, dim) and ``inner = I + Z_j C Z_j^T``, the
    point's covariance is ``L^-T inner L^-1``; for an observation o of station s (``G_o = Jp_o L^-T``,
    2x3; ``own`` its station's and the global columns) the leverage of the full inverse ``Q`` expands to
    ``h_o = Jr_o C[own, own] Jr_o^T - G_o (Z_j C)[:, own] Jr_o^T - (...)^T + G_o inner G_o^T``.
    ``(Z_j C)[:, own]`` is :func:`_point_cross_products`' ``V_o`` and ``U_j``: built from one product per
    station and two per station pair, nothing of the size (observations x dim) is formed, and no loop
    runs over points or over the sets of stations that see them.

    Returns
    -------
    cov : (n_points, 3, 3); h : (n_obs, 2, 2)
    """
    q, m = topo.p + topo.g, topo.n_stations
    e = topo.elim
    cov = np.zeros((topo.n_points, 3, 3))
    h = np.zeros((topo.n_obs, 2, 2))
    V, U, inner = _point_cross_products(topo, red, C)
    Linv = red.Linv
    point_of = topo.point[e]
    active = np.zeros(topo.n_points, bool)
    active[point_of] = True
    if points:
        cov[active] = np.matmul(np.matmul(Linv[active].transpose(0, 2, 1), inner[active]), Linv[active])
    starts = topo.elim_station_start
    for s in range(m if leverage else 0):
        lo, hi = starts[s], starts[s + 1]
        if hi == lo:
            continue
        own = topo.station_cols(s)
        j = point_of[lo:hi]
        Jr = red.Jr[lo:hi]  # (n, 2, q)
        G = np.matmul(red.Jp[lo:hi], Linv[j].transpose(0, 2, 1))  # (n, 2, 3)
        JC = (Jr.reshape(-1, q) @ C[np.ix_(own, own)]).reshape(-1, 2, q)
        ZC = np.concatenate([V[lo:hi], U[j]], axis=2)  # (n, 3, q)
        D = 0.5 * JC - np.matmul(G, ZC)  # the first three terms are D Jr^T + Jr D^T
        hb = np.matmul(np.matmul(G, inner[j]), G.transpose(0, 2, 1))
        DJ = np.matmul(D, Jr.transpose(0, 2, 1))
        hb += DJ + DJ.transpose(0, 2, 1)
        h[e[lo:hi]] = hb
    for j in topo.reduced_points:
        cp = topo.point_cols(j)
        cov[j] = C[np.ix_(cp, cp)]
    for o in (topo.red if leverage else ()):
        cols = np.concatenate([topo.station_cols(topo.station[o]), topo.point_cols(topo.point[o])])
        A = np.concatenate([t.Jr[o], t.Jp[o]], axis=1)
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
            b[p * s:p * s + p] -= red.Zs[lo:hi].reshape(-1, p).T @ y[point_of[lo:hi]].reshape(-1, r)
    if g:  # and over the points of Zg_j' y_j
        b[p * m:p * m + g] -= red.Zg.reshape(-1, g).T @ y.reshape(-1, r)
    x_red = scipy.linalg.cho_solve(red.cho, b * red.scale[:, None], check_finite=False) * red.scale[:, None]
    # back-substitution: x_j = N_j^-1 (b_j - sum_o K_o x) = L_j^-T (y_j - sum_o Z_o x), one product per station
    w = np.zeros_like(y)
    for s in range(m):  # a station sees a point once
        lo, hi = starts[s], starts[s + 1]
        if hi > lo:
            w[point_of[lo:hi]] += (red.Zs[lo:hi].reshape(-1, p) @ x_red[p * s:p * s + p]).reshape(-1, 3, r)
    if g:
        w += np.matmul(red.Zg, x_red[p * m:p * m + g])
    x_pts = np.matmul(red.Linv.transpose(0, 2, 1), y - w)
    x_pts[topo.reduced_points] = x_red[p * m + g:].reshape(-1, 3, r)
    return x_red, x_pts
