"""The reduced normal equations (eq. 2.11, 2.12; 3.6-3.8) against the dense normal matrix of the same
observations: solution, point covariances and observation leverages.

The block is random (random Jacobians, random station sets per point, points seen by up to all
stations, global parameters, two points kept in the reduced system as distance ends do), so every
path of the reduction is exercised; the dense inverse is the reference."""

from __future__ import annotations

import numba
import numpy as np
import pytest

from pipeline.core.block import kernels, normals


def _random_block(seed, g, n_reduced):
    rng = np.random.default_rng(seed)
    m, n_pts, p = 7, 60, 4
    station, point = [], []
    for j in range(n_pts):
        k = rng.integers(2, m + 1)  # 2 rays up to every station
        for s in np.sort(rng.choice(m, k, replace=False)):
            station.append(s)
            point.append(j)
    station, point = np.array(station), np.array(point)
    order = np.argsort(station, kind="stable")
    station, point = station[order], point[order]
    n_obs = len(station)
    reduced = np.array([3, 11])[:n_reduced]
    topo = normals.Topology(station, point, m, n_pts, p=p, g=g, reduced_points=reduced)
    q = p + g
    terms = normals.Terms(Jr=rng.normal(size=(n_obs, 2, q)), Jp=rng.normal(size=(n_obs, 2, 3)),
                          r=rng.normal(size=(n_obs, 2)),
                          station_N=np.array([np.eye(p) * 0.5 for _ in range(m)]),
                          station_b=rng.normal(size=(m, p)),
                          point_N=np.array([np.eye(3) * 0.2 for _ in range(n_pts)]),
                          point_b=rng.normal(size=(n_pts, 3)))
    if g:  # a prior on the globals through the reduced system's extra terms
        terms.reduced_N = np.zeros((topo.dim, topo.dim))
        gc = slice(p * m, p * m + g)
        terms.reduced_N[gc, gc] = np.eye(g) * 0.3
        terms.reduced_b = np.zeros(topo.dim)
        terms.reduced_b[gc] = rng.normal(size=g)
    return topo, terms


def _dense(topo, t):
    """The full normal matrix over stations, globals and every point, and each observation's rows."""
    p, g, m = topo.p, topo.g, topo.n_stations
    n = p * m + g + 3 * topo.n_points
    A = np.zeros((topo.n_obs, 2, n))
    for o in range(topo.n_obs):
        s, j = topo.station[o], topo.point[o]
        A[o, :, p * s:p * s + p] = t.Jr[o, :, :p]
        A[o, :, p * m:p * m + g] = t.Jr[o, :, p:]
        A[o, :, p * m + g + 3 * j:p * m + g + 3 * j + 3] = t.Jp[o]
    rows = A.reshape(-1, n)
    N = rows.T @ rows
    b = rows.T @ t.r.ravel()
    for s in range(m):
        N[p * s:p * s + p, p * s:p * s + p] += t.station_N[s]
        b[p * s:p * s + p] += t.station_b[s]
    for j in range(topo.n_points):
        c = slice(p * m + g + 3 * j, p * m + g + 3 * j + 3)
        N[c, c] += t.point_N[j]
        b[c] += t.point_b[j]
    if t.reduced_N is not None:  # the reduced system's columns in the full vector
        full = np.r_[np.arange(p * m + g),
                     [p * m + g + 3 * j + i for j in topo.reduced_points for i in range(3)]].astype(int)
        N[np.ix_(full, full)] += t.reduced_N
        b[full] += t.reduced_b
    return N, b, A


@pytest.mark.parametrize("g, n_reduced", [(0, 0), (3, 0), (3, 2), (0, 2)])
def test_reduction_equals_the_dense_normal_equations(g, n_reduced):
    topo, t = _random_block(seed=10 + g + n_reduced, g=g, n_reduced=n_reduced)
    assert max(np.bincount(topo.point)) == topo.n_stations  # some point is seen by every station
    N, b, A = _dense(topo, t)
    Q = np.linalg.inv(N)
    x = Q @ b
    red = normals.reduce_and_solve(topo, t)
    p, m = topo.p, topo.n_stations
    np.testing.assert_allclose(red.x_reduced[:p * m + g], x[:p * m + g], rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(red.x_points.ravel(), x[p * m + g:], rtol=1e-9, atol=1e-11)

    C = normals.reduced_inverse(red)
    cov, h = normals.point_covariances_and_leverage(topo, t, red, C)
    off = p * m + g
    cov_dense = np.array([Q[off + 3 * j:off + 3 * j + 3, off + 3 * j:off + 3 * j + 3] for j in range(topo.n_points)])
    np.testing.assert_allclose(cov, cov_dense, rtol=1e-9, atol=1e-12)
    h_dense = np.einsum("oan,nk,obk->oab", A, Q, A)
    np.testing.assert_allclose(h, h_dense, rtol=1e-9, atol=1e-12)

    only_cov, zeros = normals.point_covariances_and_leverage(topo, t, red, C, leverage=False)
    np.testing.assert_array_equal(only_cov, cov)
    assert not zeros.any()

    # more right-hand sides through the same factorisation (the shape modes' products)
    rng = np.random.default_rng(1)
    b_red, b_pts = rng.normal(size=(p * m + g + 3 * n_reduced, 4)), rng.normal(size=(topo.n_points, 3, 4))
    x_red, x_pts = normals.solve_more(topo, red, b_red, b_pts)
    full = np.zeros((len(b), 4))
    full[:p * m + g] = b_red[:p * m + g]
    full[off:] = b_pts.reshape(-1, 4)
    for k, j in enumerate(topo.reduced_points):  # a reduced point's right-hand side: either input
        full[off + 3 * j:off + 3 * j + 3] += b_red[p * m + g + 3 * k:p * m + g + 3 * k + 3]
    x_dense = Q @ full
    np.testing.assert_allclose(x_red[:p * m + g], x_dense[:p * m + g], rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(x_pts.reshape(-1, 4), x_dense[off:], rtol=1e-9, atol=1e-11)


@pytest.mark.parametrize("parts", [1, 2, 3, 7])
def test_the_reduction_gives_the_same_in_any_number_of_threads(parts, monkeypatch):
    """The parallel kernels (pipeline.core.block.kernels) give the same numbers whatever the machine's threads,
    so that a report does not depend on its cores: the linearisations' observations and the back-substitution's
    points split into 1, 2, 3 or 7 ranges, the reduction's points into its own fixed number of ranges, run on
    one thread and on two; the reduction in 1, 2, 3 or 7 ranges (a property of the block) agrees with the dense
    normal equations' solution to rounding."""
    topo, t = _random_block(seed=21, g=3, n_reduced=0)
    N, b, _ = _dense(topo, t)
    x = np.linalg.solve(N, b)
    monkeypatch.setattr(kernels, "REDUCTION_PARTS", parts)
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        monkeypatch.setattr(numba, "get_num_threads", lambda: 1)
        one = normals.reduce_and_solve(topo, t)
        numba.set_num_threads(min(2, numba.config.NUMBA_NUM_THREADS))
        monkeypatch.setattr(numba, "get_num_threads", lambda: parts)
        many = normals.reduce_and_solve(topo, t)
    finally:
        numba.set_num_threads(before)
    for name in ("x_reduced", "x_points", "Linv", "Zg", "bp"):
        np.testing.assert_array_equal(getattr(many, name), getattr(one, name), err_msg=name)
    p, m, g = topo.p, topo.n_stations, topo.g
    np.testing.assert_allclose(one.x_reduced, x[:p * m + g], rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(one.x_points.ravel(), x[p * m + g:], rtol=1e-9, atol=1e-11)
