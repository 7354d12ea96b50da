"""Compiled (numba) kernels of the block adjustments' precision, point by point: every observation's station
columns ``Zs_o`` (:func:`station_z`) and, from the inverse of the reduced system, the points' covariances and the
observations' leverages (:func:`covariances_and_leverages`; :mod:`pipeline.core.block.normals`, eq. 2.11, 2.12
and 3.6-3.8).  The reduction that gives their inputs is :mod:`pipeline.core.block.kernels`;
``tests/test_normals.py`` holds these to the dense inverse of random blocks.
"""

from __future__ import annotations

import numba
import numpy as np

from ..compiled import JIT
from .kernels import g_entries, observation_z


@numba.njit(**JIT)
def station_z(Jp, Jr, Linv, obs, point_of, p):
    """``Zs_o = L_j^-1 Jp_o^T Jr_o[:, :p]`` (n, 3, p) of the observations ``obs`` (n,: indices into Jp and Jr; point_of
    their points), in that order (the station columns of ``Z_o``, as
    :func:`pipeline.core.block.kernels.reduce_points` forms them point by point)."""
    n = obs.shape[0]
    Zs = np.empty((n, 3, p))
    for k in range(n):
        observation_z(Linv[point_of[k]], Jp, Jr, obs[k], p, Zs[k])
    return Zs


# ---------------------------------------------------------------------------------------------
# covariances and leverages from the inverse of the reduced system (pipeline.core.block.normals)


@numba.njit(**JIT)
def _cross_products(Zs, Zg, station_of, by_point, lo, hi, j, Cb, Csg, Cgg, p, V, U, inner):
    """Point j's ``U_j = Z_j C[:, globals]`` (3 x g), ``V_o = Z_j C[:, station of o]`` (3 x p) of each of
    its observations and ``inner = I + Z_j C Z_j^T`` (into the work arrays U, V, inner)."""
    g = Zg.shape[2]
    for a in range(3):  # U_j = Zg_j Cgg + sum_o Zs_o Csg[s(o)]
        for c in range(g):
            acc = 0.0
            for k in range(g):
                acc += Zg[j, a, k] * Cgg[k, c]
            U[a, c] = acc
    for e in range(lo, hi):
        o = by_point[e]
        s = station_of[o]
        for a in range(3):
            for k in range(p):
                z = Zs[o, a, k]
                for c in range(g):
                    U[a, c] += z * Csg[s, k, c]
    for i in range(hi - lo):  # V_o = Zg_j Csg[s]^T + sum_o' Zs_o' C[s', s]
        s = station_of[by_point[lo + i]]
        for a in range(3):
            for c in range(p):
                acc = 0.0
                for k in range(g):
                    acc += Zg[j, a, k] * Csg[s, c, k]
                V[i, a, c] = acc
        for e2 in range(lo, hi):
            o2 = by_point[e2]
            Cblk = Cb[station_of[o2], s]
            for a in range(3):
                for k in range(p):
                    z = Zs[o2, a, k]
                    for c in range(p):
                        V[i, a, c] += z * Cblk[k, c]
    for a in range(3):  # inner = I + sum_o V_o Zs_o^T + U_j Zg_j^T
        for b in range(3):
            acc = 1.0 if a == b else 0.0
            for k in range(g):
                acc += U[a, k] * Zg[j, b, k]
            inner[a, b] = acc
    for i in range(hi - lo):
        o = by_point[lo + i]
        for a in range(3):
            for b in range(3):
                acc = 0.0
                for k in range(p):
                    acc += V[i, a, k] * Zs[o, b, k]
                inner[a, b] += acc


@numba.njit(**JIT)
def _leverage(Jp, Jr, Li, o, s, Vo, U, inner, Cb, Csg, Cgg, p, ho, G, JC, D):
    """The 2 x 2 leverage ``h_o`` of observation o (station s) into ho; G, JC, D are work arrays."""
    g = U.shape[1]
    q = p + g
    G[0, 0], G[0, 1], G[1, 0], G[1, 1], G[2, 0], G[2, 1] = g_entries(Li, Jp, o)
    for r in range(2):  # JC = Jr_o C[own, own]
        for c in range(p):
            acc = 0.0
            for k in range(p):
                acc += Jr[o, r, k] * Cb[s, s, k, c]
            for k in range(g):
                acc += Jr[o, r, p + k] * Csg[s, c, k]
            JC[r, c] = acc
        for c in range(g):
            acc = 0.0
            for k in range(p):
                acc += Jr[o, r, k] * Csg[s, k, c]
            for k in range(g):
                acc += Jr[o, r, p + k] * Cgg[k, c]
            JC[r, p + c] = acc
    # D = JC / 2 - G_o^T [V_o U_j]  (G_o is 3 x 2: its transpose maps the point's 3 rows to 2)
    for r in range(2):
        for c in range(p):
            D[r, c] = 0.5 * JC[r, c] - (G[0, r] * Vo[0, c] + G[1, r] * Vo[1, c] + G[2, r] * Vo[2, c])
        for c in range(g):
            D[r, p + c] = 0.5 * JC[r, p + c] - (G[0, r] * U[0, c] + G[1, r] * U[1, c] + G[2, r] * U[2, c])
    for r in range(2):
        for t in range(2):
            acc = 0.0  # G^T inner G
            for a in range(3):
                for b in range(3):
                    acc += G[a, r] * inner[a, b] * G[b, t]
            dj = 0.0
            jd = 0.0
            for c in range(q):
                dj += D[r, c] * Jr[o, t, c]
                jd += D[t, c] * Jr[o, r, c]
            ho[r, t] = acc + dj + jd


@numba.njit(**JIT)
def covariances_and_leverages(Zs, Zg, Jp, Jr, Linv, obs, station_of, by_point, point_start, Cb, Csg, Cgg, p,
                              want_points, want_leverage, cov, h):
    """Point covariances ``L^-T inner L^-1`` and observation leverages ``h_o`` (2 x 2), in whitened units,
    as ``normals.point_covariances_and_leverage`` defines them, point by point.

    For a point j, with ``Z_j`` its row block of ``L_j^-1 K`` (its observations' ``Zs_o`` and the sum
    ``Zg_j``) and C the inverse of the reduced system: ``V_o = Z_j C[:, station of o]`` (3 x p),
    ``U_j = Z_j C[:, globals]`` (3 x g), ``inner = I + Z_j C Z_j^T``; then for each observation
    ``D = Jr_o C[own, own] / 2 - G_o^T [V_o U_j]`` and ``h_o = G_o^T inner G_o + D Jr_o^T + (D Jr_o^T)^T``,
    with ``G_o = L_j^-1 Jp_o^T`` (3 x 2).  V is formed per point and used at once: nothing of size
    (observations x p) is kept.

    Parameters
    ----------
    Zs : (n, 3, p) of the eliminated observations (:func:`station_z`); obs : (n,) their indices into Jp and Jr;
    station_of, by_point, point_start : their stations, and their positions (0 .. n-1) point by point
    Cb : (m, m, p, p) C's station blocks; Csg : (m, p, g) its station-global blocks; Cgg : (g, g)
    cov : (n_points, 3, 3), h : (n, 2, 2) outputs, written for the points and observations asked for
    """
    n_points = point_start.shape[0] - 1
    g = Zg.shape[2]
    kmax = 0
    for j in range(n_points):
        kmax = max(kmax, point_start[j + 1] - point_start[j])
    V = np.empty((kmax, 3, p))
    U = np.empty((3, g))
    inner = np.empty((3, 3))
    T = np.empty((3, 3))
    G = np.empty((3, 2))
    JC = np.empty((2, p + g))
    D = np.empty((2, p + g))
    for j in range(n_points):
        lo, hi = point_start[j], point_start[j + 1]
        if hi == lo:
            continue
        _cross_products(Zs, Zg, station_of, by_point, lo, hi, j, Cb, Csg, Cgg, p, V, U, inner)
        Li = Linv[j]
        if want_points:  # L^-T inner L^-1
            for a in range(3):
                for b in range(3):
                    T[a, b] = inner[a, 0] * Li[0, b] + inner[a, 1] * Li[1, b] + inner[a, 2] * Li[2, b]
            for a in range(3):
                for b in range(3):
                    cov[j, a, b] = Li[0, a] * T[0, b] + Li[1, a] * T[1, b] + Li[2, a] * T[2, b]
        if want_leverage:
            for i in range(hi - lo):
                o = by_point[lo + i]
                _leverage(Jp, Jr, Li, obs[o], station_of[o], V[i], U, inner, Cb, Csg, Cgg, p, h[o], G, JC, D)

