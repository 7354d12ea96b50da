"""Compiled (numba) kernels of the hyperboloid's Gauss-Helmert adjustment (:mod:`pipeline.core.shell.hyperboloid`,
eq. 4.6-4.13): the normal sums, the correction step and the corrections for fixed parameters, point by point; and
the propagation of the targets' covariance (:mod:`pipeline.core.shell.correlated`): quadratic forms per target and
the variances of weighted sums of targets, row by row.

Written with scalars throughout: the first version kept each point's row of A in a small array, whose stores
the compiler had to assume might alias the parameters, so it re-read them and repeated three divisions per
point (0.10 s per sum over 1,000,000 points; with the constants hoisted as scalars, 0.03 s).
``tests/test_hyperboloid.py`` holds them to the same formulas written with numpy, and the derivatives to central
differences of the condition.
"""

from __future__ import annotations

import numba
import numpy as np

from ..compiled import JIT, PARALLEL_JIT, chunk

@numba.njit(**JIT)
def _shape_constants(p, n, dn_da, dn_do):
    """Per-adjustment constants of eq. 4.6 and 4.9, as scalars: X0 (3), r, k = 1 + r^2 / c^2, 2r / c^2,
    2r^2 / c^3, the axis n and its derivatives by alpha and omega (3 each)."""
    r, c = p[3], p[4]
    return (p[0], p[1], p[2], r, 1.0 + r * r / (c * c), 2.0 * r / (c * c), 2.0 * r * r / (c * c * c),
            n[0], n[1], n[2], dn_da[0], dn_da[1], dn_da[2], dn_do[0], dn_do[1], dn_do[2])


@numba.njit(**JIT)
def _surface(y0, y1, y2, K):
    """Eq. 4.6 at (y0, y1, y2) with the constants K of :func:`_shape_constants`: e, de/dX (B), z and
    S = X - X0 (for the angle derivatives)."""
    s0, s1, s2 = y0 - K[0], y1 - K[1], y2 - K[2]
    r, k, n0, n1, n2 = K[3], K[4], K[7], K[8], K[9]
    z = s0 * n0 + s1 * n1 + s2 * n2
    e = s0 * s0 + s1 * s1 + s2 * s2 - r * r - k * z * z
    return e, 2.0 * s0 - 2.0 * k * z * n0, 2.0 * s1 - 2.0 * k * z * n1, 2.0 * s2 - 2.0 * k * z * n2, z, s0, s1, s2


@numba.njit(**JIT)
def _linearised(X, cov, i, y0, y1, y2, K):
    """Point i's condition linearised at (y0, y1, y2), its corrected point (eq. 4.8, 4.9): the misclosure
    ``w = e + B (X - Xbar)``, ``G = B Sigma B'``, ``Sigma B'`` (3), B (3), and z and S for A's last rows."""
    e, b0, b1, b2, z, s0, s1, s2 = _surface(y0, y1, y2, K)
    w = e + b0 * (X[i, 0] - y0) + b1 * (X[i, 1] - y1) + b2 * (X[i, 2] - y2)
    sb0 = cov[i, 0, 0] * b0 + cov[i, 0, 1] * b1 + cov[i, 0, 2] * b2
    sb1 = cov[i, 1, 0] * b0 + cov[i, 1, 1] * b1 + cov[i, 1, 2] * b2
    sb2 = cov[i, 2, 0] * b0 + cov[i, 2, 1] * b1 + cov[i, 2, 2] * b2
    return w, b0 * sb0 + b1 * sb1 + b2 * sb2, sb0, sb1, sb2, b0, b1, b2, z, s0, s1, s2


@numba.njit(**JIT)
def _gauss_helmert_row(X, Xbar, cov, i, K):
    """Point i's condition linearised at its corrected point ``Xbar[i]``: w, G, ``Sigma B'`` (3) and A (7)."""
    w, G, sb0, sb1, sb2, b0, b1, b2, z, s0, s1, s2 = _linearised(X, cov, i, Xbar[i, 0], Xbar[i, 1], Xbar[i, 2], K)
    r, k = K[3], K[4]
    a3 = -2.0 * r - K[5] * z * z
    a4 = K[6] * z * z
    a5 = -2.0 * k * z * (s0 * K[10] + s1 * K[11] + s2 * K[12])
    a6 = -2.0 * k * z * (s0 * K[13] + s1 * K[14] + s2 * K[15])
    return w, G, sb0, sb1, sb2, -b0, -b1, -b2, a3, a4, a5, a6


@numba.njit(**JIT)
def rotated_covariances(R, cov):
    """``R cov_i R'`` for every (3, 3) block of ``cov`` (m, 3, 3): the covariances in the fit's internal frame
    (numpy's batched ``matmul`` of (m, 3, 3) by (3, 3) took 0.52 s at 1,000,000 points, this 0.07 s)."""
    out = np.empty_like(cov)
    for i in range(cov.shape[0]):
        for a in range(3):
            t0 = R[a, 0] * cov[i, 0, 0] + R[a, 1] * cov[i, 1, 0] + R[a, 2] * cov[i, 2, 0]
            t1 = R[a, 0] * cov[i, 0, 1] + R[a, 1] * cov[i, 1, 1] + R[a, 2] * cov[i, 2, 1]
            t2 = R[a, 0] * cov[i, 0, 2] + R[a, 1] * cov[i, 1, 2] + R[a, 2] * cov[i, 2, 2]
            for b in range(3):
                out[i, a, b] = t0 * R[b, 0] + t1 * R[b, 1] + t2 * R[b, 2]
    return out


@numba.njit(**JIT)
def condition_rows(X, p, n, dn_da, dn_do):
    """Eq. 4.6 and its derivatives (eq. 4.9) at every point: e (m,), B = de/dX (m, 3) and
    A = de/d(X0, Y0, Z0, r, c, alpha, omega) (m, 7) (:func:`pipeline.core.shell.hyperboloid.condition`)."""
    K = _shape_constants(p, n, dn_da, dn_do)
    m = X.shape[0]
    e, B, A = np.empty(m), np.empty((m, 3)), np.empty((m, 7))
    r, k = K[3], K[4]
    for i in range(m):
        e[i], b0, b1, b2, z, s0, s1, s2 = _surface(X[i, 0], X[i, 1], X[i, 2], K)
        B[i, 0], B[i, 1], B[i, 2] = b0, b1, b2
        A[i, 0], A[i, 1], A[i, 2] = -b0, -b1, -b2
        A[i, 3] = -2.0 * r - K[5] * z * z
        A[i, 4] = K[6] * z * z
        A[i, 5] = -2.0 * k * z * (s0 * K[10] + s1 * K[11] + s2 * K[12])
        A[i, 6] = -2.0 * k * z * (s0 * K[13] + s1 * K[14] + s2 * K[15])
    return e, B, A


@numba.njit(**JIT)
def gauss_helmert_normals(X, Xbar, cov, p, n, dn_da, dn_do):
    """``N = sum A'A / G`` (7, 7) and ``C = sum A'w / G`` (7,) of eq. 4.13, linearised at ``Xbar``.

    The upper triangle is summed (28 independent sums per point) and mirrored."""
    K = _shape_constants(p, n, dn_da, dn_do)
    N = np.zeros((7, 7))
    C = np.zeros(7)
    A = np.empty(7)
    for i in range(X.shape[0]):
        w, G, _, _, _, A[0], A[1], A[2], A[3], A[4], A[5], A[6] = _gauss_helmert_row(X, Xbar, cov, i, K)
        inv = 1.0 / G
        for a in range(7):
            ag = A[a] * inv
            C[a] += ag * w
            for b in range(a, 7):
                N[a, b] += ag * A[b]
    for a in range(7):
        for b in range(a):
            N[a, b] = N[b, a]
    return N, C


@numba.njit(**JIT)
def gauss_helmert_correct(X, Xbar, cov, p, n, dn_da, dn_do, delta):
    """Eq. 4.12 for lambda and eq. 4.10 for v with the linearisation at ``Xbar`` (parameters ``p``, before
    the step ``delta``): ``Xbar = X + v`` in place; returns ``sum v'Wv``."""
    K = _shape_constants(p, n, dn_da, dn_do)
    d0, d1, d2, d3, d4, d5, d6 = delta[0], delta[1], delta[2], delta[3], delta[4], delta[5], delta[6]
    ss = 0.0
    for i in range(X.shape[0]):
        w, G, sb0, sb1, sb2, a0, a1, a2, a3, a4, a5, a6 = _gauss_helmert_row(X, Xbar, cov, i, K)
        lam = -(w + a0 * d0 + a1 * d1 + a2 * d2 + a3 * d3 + a4 * d4 + a5 * d5 + a6 * d6) / G
        Xbar[i, 0] = X[i, 0] + sb0 * lam
        Xbar[i, 1] = X[i, 1] + sb1 * lam
        Xbar[i, 2] = X[i, 2] + sb2 * lam
        ss += lam * lam * G
    return ss


@numba.njit(**JIT)
def surface_corrections(X, cov, p, n, tol, iterations):
    """The corrections v of eq. 4.10 for fixed parameters, point by point: ``v = Sigma B' lambda`` iterated at
    the corrected point until it moves less than ``tol`` (at most ``iterations`` times).

    Returns v (n, 3), the most iterations a point took, the largest last change of a point, and whether
    every point converged."""
    K = _shape_constants(p, n, n, n)
    m = X.shape[0]
    v = np.empty((m, 3))
    used, last, converged = 0, 0.0, True
    for i in range(m):
        y0, y1, y2 = X[i, 0], X[i, 1], X[i, 2]
        done = False
        step = 0.0
        it = 0
        for it in range(1, iterations + 1):
            w, G, sb0, sb1, sb2, _, _, _, _, _, _, _ = _linearised(X, cov, i, y0, y1, y2, K)
            f = w / G
            n0, n1, n2 = X[i, 0] - sb0 * f, X[i, 1] - sb1 * f, X[i, 2] - sb2 * f
            step = max(abs(n0 - y0), abs(n1 - y1), abs(n2 - y2))
            y0, y1, y2 = n0, n1, n2
            if step < tol:
                done = True
                break
        v[i, 0], v[i, 1], v[i, 2] = y0 - X[i, 0], y1 - X[i, 1], y2 - X[i, 2]
        used = max(used, it)
        last = max(last, step)
        converged = converged and done
    return v, used, last, converged


@numba.njit(**JIT)
def quadratic_forms(a, M, b):
    """(n,) ``a_i' M_i b_i`` for (n, 3) a, b and (n, 3, 3) M, point by point (the propagation of
    :mod:`pipeline.core.shell.correlated`; ``np.einsum("ni,nij,nj->n", a, M, b)`` is its reference)."""
    out = np.empty(a.shape[0])
    for i in range(a.shape[0]):
        s = 0.0
        for j in range(3):
            s += a[i, j] * (M[i, j, 0] * b[i, 0] + M[i, j, 1] * b[i, 1] + M[i, j, 2] * b[i, 2])
        out[i] = s
    return out


def row_variances(idx, w, bob, a, P, bU, own_cov, KU, signs):
    """(k,) the variances of the rows ``sum_e w[r, e] dy[idx[r, e]]`` of a linearised field (the propagation of
    :class:`pipeline.core.shell.correlated.Propagation`, its ``variances`` of the sparse W with these rows as
    reference): a target twice in a row has its weights added first, then

        var_r = sum_j W_rj^2 bob_j + 2 (W P)_r . (W a)_r + (W a)_r own_cov (W a)_r + g_r S g_r,
        g_r = (W bU)_r + (W a)_r KU,

    clipped at zero.  Row by row, nothing of the size of the rows times the parameters or the modes is formed
    (the sparse products formed three such arrays per call: 1.4 s of the fit of 1,000,000 targets).

    Parameters
    ----------
    idx, w : (k, e) int64 and float ndarrays, the targets and weights of each row
    bob : (n,) ``b_j own_j b_j``; a, P : (n, q) the field's dy/dp and ``K_j own_j b_j``; bU : (n, m) ``b_j U_j``
    own_cov : (q, q); KU : (q, m); signs : (m,)
    """
    out = np.empty(idx.shape[0])
    _row_variances(idx, w, bob, a, P, bU, own_cov, KU, signs, out, numba.get_num_threads())
    return out


@numba.njit(**PARALLEL_JIT)
def _row_variances(idx, w, bob, a, P, bU, own_cov, KU, signs, out, parts):
    """:func:`row_variances` into ``out``, its rows in ``parts`` contiguous ranges on numba's threads (each row's
    variance is computed as on one thread)."""
    k = idx.shape[0]
    for t in numba.prange(parts):
        lo, hi = chunk(k, parts, t)
        _row_variances_range(idx, w, bob, a, P, bU, own_cov, KU, signs, out, lo, hi)


@numba.njit(**JIT)
def _row_variances_range(idx, w, bob, a, P, bU, own_cov, KU, signs, out, lo, hi):
    """:func:`row_variances` of the rows lo..hi-1."""
    e = idx.shape[1]
    q, m = a.shape[1], bU.shape[1]
    ids = np.empty(e, np.int64)
    ws = np.empty(e)
    Wa, WP, g = np.empty(q), np.empty(q), np.empty(m)
    for r in range(lo, hi):
        u = 0  # the row's distinct targets, their weights summed
        for c in range(e):
            j = idx[r, c]
            found = False
            for t in range(u):
                if ids[t] == j:
                    ws[t] += w[r, c]
                    found = True
                    break
            if not found:
                ids[u] = j
                ws[u] = w[r, c]
                u += 1
        var = 0.0
        for t in range(q):
            Wa[t] = 0.0
            WP[t] = 0.0
        for t in range(m):
            g[t] = 0.0
        for s in range(u):
            j, wj = ids[s], ws[s]
            var += wj * wj * bob[j]
            for t in range(q):
                Wa[t] += wj * a[j, t]
                WP[t] += wj * P[j, t]
            for t in range(m):
                g[t] += wj * bU[j, t]
        cross = 0.0
        for t in range(q):
            cross += WP[t] * Wa[t]
            row = 0.0
            for t2 in range(q):
                row += own_cov[t, t2] * Wa[t2]
            var += Wa[t] * row
        var += 2.0 * cross
        for t in range(m):
            gt = g[t]
            for t2 in range(q):
                gt += Wa[t2] * KU[t2, t]
            var += gt * gt * signs[t]
        out[r] = max(var, 0.0)
