"""Compiled (numba) kernels of the block adjustments' hot loops, observation by observation or point by
point: one pass over the data, nothing materialised between the steps of a linearisation.

* :func:`dlt_image_terms`: eq. 2.2 and its derivatives (``pipeline.core.block.dlt.jacobians``), whitened:
  the triangulate stage's observation equations 2.6;
* :func:`selfcal_image_terms`: the self-calibrating observation equations 3.1
  (``pipeline.core.block.selfcal.SelfCalibrationModel.image_terms_numpy``): the projection, the adjusted image
  coordinates by Newton's method (``selfcal.adjusted_coordinates``) or the correction at the measured
  ones, the derivatives by the DLT parameters, the globals (K1..P2, the camera's principal point) and the
  point, whitened;
* :func:`reduce_points`, :func:`back_substitute`: the reduced normal equations of
  :mod:`pipeline.core.block.normals` (eq. 2.11, 2.12; 3.6-3.8); the precision's (covariances, leverages)
  are :mod:`pipeline.core.block.precision_kernels`.

The linearisations' numpy forms stay, and ``tests/test_kernels.py`` holds the kernels to them to
rounding; ``tests/test_normals.py`` holds the reduction, the covariances and the leverages to the dense
inverse of random blocks.  The fit's kernels are :mod:`pipeline.core.shell.fit_kernels`.

Why compiled: the numpy form of one self-calibrating linearisation runs some 200 passes over arrays of
the observations' length and allocates their temporaries (0.85 s per linearisation of 527,000 image
points, docs/benchmarks.md); the kernel reads each observation once and writes its three outputs.
``fastmath`` is off: the results round as IEEE operations in the order written.

On several threads (``PARALLEL_JIT``): the linearisations and the back-substitution split the observations
(points) into one contiguous range per thread, each entry computed as on one thread; the reduction splits the
points into :func:`reduction_parts` ranges, a number the block's size sets and not the machine's threads, each
range summed apart and the sums added in range order, so the results are the same at any thread count
(``tests/test_kernels.py``, ``tests/test_normals.py``).
"""

from __future__ import annotations

import numba
import numpy as np

from ..compiled import JIT, PARALLEL_JIT, chunk



@numba.njit(**JIT)
def _project(a, X, s, j):
    """Eq. 2.2 for station s, point j: x, y, 1/den."""
    den = a[s, 8] * X[j, 0] + a[s, 9] * X[j, 1] + a[s, 10] * X[j, 2] + 1.0
    inv = 1.0 / den
    x = (a[s, 0] * X[j, 0] + a[s, 1] * X[j, 1] + a[s, 2] * X[j, 2] + a[s, 3]) * inv
    y = (a[s, 4] * X[j, 0] + a[s, 5] * X[j, 1] + a[s, 6] * X[j, 2] + a[s, 7]) * inv
    return x, y, inv


@numba.njit(**JIT)
def _fill_dlt_jacobians(a, X, s, j, x, y, inv, Ja, JX):
    """d(x, y)/d(a1..a11) into Ja (2, 11) and d(x, y)/d(X, Y, Z) into JX (2, 3) (eq. 2.6's B, B-bar)."""
    for c in range(11):
        Ja[0, c] = 0.0
        Ja[1, c] = 0.0
    for k in range(3):
        xs = X[j, k] * inv
        Ja[0, k] = xs
        Ja[1, 4 + k] = xs
        Ja[0, 8 + k] = -x * xs
        Ja[1, 8 + k] = -y * xs
        JX[0, k] = (a[s, k] - x * a[s, 8 + k]) * inv
        JX[1, k] = (a[s, 4 + k] - y * a[s, 8 + k]) * inv
    Ja[0, 3] = inv
    Ja[1, 7] = inv


def dlt_image_terms(a, X, station, point, xy, whiten, r, Jr, Jp):
    """Whitened residuals (n, 2), Jacobians by the station's 11 parameters (n, 2, 11) and by the point
    (n, 2, 3) of eq. 2.2 (``DLTModel.image_terms``), written into r, Jr, Jp (every entry)."""
    return _dlt_image_terms(a, X, station, point, xy, whiten, r, Jr, Jp, numba.get_num_threads())


@numba.njit(**PARALLEL_JIT)
def _dlt_image_terms(a, X, station, point, xy, whiten, r, Jr, Jp, parts):
    """:func:`dlt_image_terms` on ``parts`` threads."""
    n = station.shape[0]
    for t in numba.prange(parts):
        lo, hi = chunk(n, parts, t)
        _dlt_image_terms_range(a, X, station, point, xy, whiten, r, Jr, Jp, lo, hi)


@numba.njit(**JIT)
def _dlt_image_terms_range(a, X, station, point, xy, whiten, r, Jr, Jp, lo, hi):
    """:func:`dlt_image_terms` of the observations lo..hi-1."""
    Ja = np.empty((2, 11))
    JX = np.empty((2, 3))
    for o in range(lo, hi):
        s, j = station[o], point[o]
        x, y, inv = _project(a, X, s, j)
        _fill_dlt_jacobians(a, X, s, j, x, y, inv, Ja, JX)
        W = whiten[o]
        ex, ey = xy[o, 0] - x, xy[o, 1] - y
        r[o, 0] = W[0, 0] * ex + W[0, 1] * ey
        r[o, 1] = W[1, 0] * ex + W[1, 1] * ey
        for i in range(2):
            for c in range(11):
                Jr[o, i, c] = W[i, 0] * Ja[0, c] + W[i, 1] * Ja[1, c]
            for c in range(3):
                Jp[o, i, c] = W[i, 0] * JX[0, c] + W[i, 1] * JX[1, c]


@numba.njit(**JIT)
def _correction(lx, ly, xp, yp, k1, k2, k3, p1, p2):
    """Eq. 3.1's correction at (lx, ly) and its derivatives by the principal point (minus those by
    (lx, ly)), as ``distortion.correction_and_principal_point_derivatives``: dx, dy, d00, d01, d11."""
    xb, yb = lx - xp, ly - yp
    r2 = xb * xb + yb * yb
    radial = r2 * (k1 + r2 * (k2 + r2 * k3))
    slope = k1 + r2 * (2 * k2 + 3 * k3 * r2)
    dx = xb * radial + p1 * (r2 + 2 * xb * xb) + 2 * p2 * xb * yb
    dy = yb * radial + 2 * p1 * xb * yb + p2 * (r2 + 2 * yb * yb)
    cross = 2 * xb * yb * slope + 2 * p1 * yb + 2 * p2 * xb
    d00 = -(radial + 2 * xb * xb * slope + 6 * p1 * xb + 2 * p2 * yb)
    d11 = -(radial + 2 * yb * yb * slope + 2 * p1 * xb + 6 * p2 * yb)
    return dx, dy, d00, -cross, d11


@numba.njit(**JIT)
def _adjusted(mx, my, px, py, xp, yp, k1, k2, k3, p1, p2, tol, iterations):
    """``selfcal.adjusted_coordinates`` for one image point: Newton's method on ``l + d(l) = projective``
    from the measured (mx, my); a step that does not reduce the misclosure is undone and the point stops.
    Returns l and the correction's derivatives by the principal point at l."""
    lx, ly = mx, my
    scale = 1.0 + max(abs(px), abs(py))
    prev_x, prev_y = mx, my
    misfit = np.inf
    dx, dy, d00, d01, d11 = _correction(lx, ly, xp, yp, k1, k2, k3, p1, p2)
    stale = False
    for _ in range(iterations):
        if stale:
            dx, dy, d00, d01, d11 = _correction(lx, ly, xp, yp, k1, k2, k3, p1, p2)
            stale = False
        ex, ey = lx + dx - px, ly + dy - py
        new_misfit = max(abs(ex), abs(ey)) / scale
        if not new_misfit < misfit:  # no better (or NaN): back to the previous iterate, and stop
            lx, ly = prev_x, prev_y
            dx, dy, d00, d01, d11 = _correction(lx, ly, xp, yp, k1, k2, k3, p1, p2)
            return lx, ly, d00, d01, d11
        misfit = new_misfit
        if not misfit > tol:
            return lx, ly, d00, d01, d11
        prev_x, prev_y = lx, ly
        # (I - d_pp)^-1 misclosure, the 2x2 inverse in closed form as selfcal.inverse_of_identity_plus
        a, b, c, d = 1.0 - d00, -d01, -d01, 1.0 - d11
        det = a * d - b * c
        lx -= (d / det) * ex + (-b / det) * ey
        ly -= (-c / det) * ex + (a / det) * ey
        stale = True
    if stale:
        dx, dy, d00, d01, d11 = _correction(lx, ly, xp, yp, k1, k2, k3, p1, p2)
    return lx, ly, d00, d01, d11


@numba.njit(**JIT)
def _computed_side(xb, yb, d00, d01, d11, Ja, J_pp, s, per_station_pp, base, terms, per_camera, dcoef, J):
    """Into J (2, 11 + g): the derivatives of the computed side of eq. 3.1, (m/n) minus the correction, by
    the station's DLT parameters (with the principal point's dependence on them, per-station interior) and
    by the globals of the observation's camera (its block from ``base``); (xb, yb) is the adjusted point
    relative to the principal point, d00, d01, d11 the correction's derivatives by the principal point."""
    n_terms = terms.shape[0]
    # derivatives of the correction by K1..P2 (distortion.coefficient_derivatives)
    r2 = xb * xb + yb * yb
    r4 = r2 * r2
    xr2, yr2 = xb * r2, yb * r2
    dcoef[0, 0], dcoef[0, 1], dcoef[0, 2] = xr2, xr2 * r2, xr2 * r4
    dcoef[1, 0], dcoef[1, 1], dcoef[1, 2] = yr2, yr2 * r2, yr2 * r4
    dcoef[0, 3] = r2 + 2 * xb * xb
    dcoef[0, 4] = 2 * xb * yb
    dcoef[1, 3] = dcoef[0, 4]
    dcoef[1, 4] = r2 + 2 * yb * yb
    for c in range(J.shape[1]):
        J[0, c] = 0.0
        J[1, c] = 0.0
    for c in range(11):
        if per_station_pp:
            J[0, c] = Ja[0, c] - (d00 * J_pp[s, 0, c] + d01 * J_pp[s, 1, c])
            J[1, c] = Ja[1, c] - (d01 * J_pp[s, 0, c] + d11 * J_pp[s, 1, c])
        else:
            J[0, c] = Ja[0, c]
            J[1, c] = Ja[1, c]
    for t in range(n_terms):
        J[0, base + t] = -dcoef[0, terms[t]]
        J[1, base + t] = -dcoef[1, terms[t]]
    if per_camera:
        J[0, base + n_terms + 1] = -d00
        J[1, base + n_terms + 1] = -d01
        J[0, base + n_terms + 2] = -d01
        J[1, base + n_terms + 2] = -d11


def selfcal_image_terms(a, X, station, point, xy, whiten, station_camera, pp, J_pp, coef, terms, per_camera,
                        block, g, adjusted, tol, iterations, r, Jr, Jp):
    """Whitened residuals (n, 2) and Jacobians by the station's and the global parameters (n, 2, 11 + g)
    and by the point (n, 2, 3) of the self-calibrating observation equations 3.1.

    Parameters
    ----------
    a : (m, 11) DLT parameters; X : (n_points, 3); station, point : (n,) indices of each observation
    xy : (n, 2) measured coordinates; whiten : (n, 2, 2) their inverse Cholesky factors (normalised units)
    station_camera : (m,) camera of each station; pp : (m, 2) each station's principal point
    J_pp : (m, 2, 11) its derivatives by the station's parameters (per-station interior), or (0, 2, 11)
    coef : (n_cameras, 5) K1..P2 per camera; terms : (k,) the estimated ones (indices into K1..P2)
    per_camera : the camera's xp, yp are globals (after its k terms and its c); block : globals per camera
    adjusted : eq. 3.1 on the adjusted coordinates (Gauss-Helmert) or, False, on the measured ones
    tol, iterations : of the Newton solution for the adjusted coordinates
    r, Jr, Jp : (n, 2), (n, 2, 11 + g), (n, 2, 3) the outputs, every entry written
    """
    return _selfcal_image_terms(a, X, station, point, xy, whiten, station_camera, pp, J_pp, coef, terms, per_camera,
                                block, g, adjusted, tol, iterations, r, Jr, Jp, numba.get_num_threads())


@numba.njit(**PARALLEL_JIT)
def _selfcal_image_terms(a, X, station, point, xy, whiten, station_camera, pp, J_pp, coef, terms, per_camera,
                         block, g, adjusted, tol, iterations, r, Jr, Jp, parts):
    """:func:`selfcal_image_terms` on ``parts`` threads."""
    n = station.shape[0]
    for t in numba.prange(parts):
        lo, hi = chunk(n, parts, t)
        _selfcal_image_terms_range(a, X, station, point, xy, whiten, station_camera, pp, J_pp, coef, terms,
                                   per_camera, block, g, adjusted, tol, iterations, r, Jr, Jp, lo, hi)


@numba.njit(**JIT)
def _selfcal_image_terms_range(a, X, station, point, xy, whiten, station_camera, pp, J_pp, coef, terms, per_camera,
                               block, g, adjusted, tol, iterations, r, Jr, Jp, lo, hi):
    """:func:`selfcal_image_terms` of the observations lo..hi-1."""
    q = 11 + g
    Ja = np.empty((2, 11))
    JX = np.empty((2, 3))
    J = np.empty((2, q))
    dcoef = np.empty((2, 5))
    per_station_pp = J_pp.shape[0] > 0
    for o in range(lo, hi):
        s, j = station[o], point[o]
        cam = station_camera[s]
        k1, k2, k3, p1, p2 = coef[cam, 0], coef[cam, 1], coef[cam, 2], coef[cam, 3], coef[cam, 4]
        xp, yp = pp[s, 0], pp[s, 1]
        x, y, inv = _project(a, X, s, j)
        _fill_dlt_jacobians(a, X, s, j, x, y, inv, Ja, JX)
        mx, my = xy[o, 0], xy[o, 1]
        if adjusted:
            lx, ly, d00, d01, d11 = _adjusted(mx, my, x, y, xp, yp, k1, k2, k3, p1, p2, tol, iterations)
            ex, ey = mx - lx, my - ly
        else:
            lx, ly = mx, my
            dx, dy, d00, d01, d11 = _correction(lx, ly, xp, yp, k1, k2, k3, p1, p2)
            ex, ey = mx + dx - x, my + dy - y
        _computed_side(lx - xp, ly - yp, d00, d01, d11, Ja, J_pp, s, per_station_pp, 11 + cam * block, terms,
                       per_camera, dcoef, J)
        W = whiten[o]
        r[o, 0] = W[0, 0] * ex + W[0, 1] * ey
        r[o, 1] = W[1, 0] * ex + W[1, 1] * ey
        if adjusted:  # d l / d theta = (I - d_pp)^-1 times the computed side's derivatives
            a_, b_, c_, d_ = 1.0 - d00, -d01, -d01, 1.0 - d11
            det = a_ * d_ - b_ * c_
            i00, i01, i10, i11 = d_ / det, -b_ / det, -c_ / det, a_ / det
            M00 = W[0, 0] * i00 + W[0, 1] * i10
            M01 = W[0, 0] * i01 + W[0, 1] * i11
            M10 = W[1, 0] * i00 + W[1, 1] * i10
            M11 = W[1, 0] * i01 + W[1, 1] * i11
        else:
            M00, M01, M10, M11 = W[0, 0], W[0, 1], W[1, 0], W[1, 1]
        for c in range(q):
            Jr[o, 0, c] = M00 * J[0, c] + M01 * J[1, c]
            Jr[o, 1, c] = M10 * J[0, c] + M11 * J[1, c]
        for c in range(3):
            Jp[o, 0, c] = M00 * JX[0, c] + M01 * JX[1, c]
            Jp[o, 1, c] = M10 * JX[0, c] + M11 * JX[1, c]


# ---------------------------------------------------------------------------------------------
# the reduction over 3x3 point blocks (pipeline.core.block.normals)


@numba.njit(**JIT)
def _point_factor(Jp, r, point_N, point_b, by_point, lo, hi, j, Li, bpj, N):
    """Point j's normal block ``N_j = sum Jp^T Jp + point_N`` (into the work array N) and right-hand side
    ``sum Jp^T r + point_b`` (into bpj); the inverse of N_j's closed-form Cholesky factor into Li.

    The products are formed in double whatever Jp's precision: two single entries multiply exactly in double,
    so a stored single Jacobian (``dlt.JACOBIAN_DTYPE``) gives the normal block of the rounded Jacobian to double
    rounding, positive semi-definite as that is (single products had made a near-singular point's block
    indefinite)."""
    for i in range(3):
        bpj[i] = 0.0
        for k in range(3):
            N[i, k] = 0.0
    for e in range(lo, hi):
        o = by_point[e]
        for i in range(3):
            a0, a1 = np.float64(Jp[o, 0, i]), np.float64(Jp[o, 1, i])
            for k in range(i, 3):
                N[i, k] += a0 * Jp[o, 0, k] + a1 * Jp[o, 1, k]
            bpj[i] += a0 * r[o, 0] + a1 * r[o, 1]
    for i in range(3):
        for k in range(i, 3):
            N[i, k] += point_N[j, i, k]
        bpj[i] += point_b[j, i]
    l11 = np.sqrt(N[0, 0])
    l21 = N[0, 1] / l11
    l31 = N[0, 2] / l11
    l22 = np.sqrt(N[1, 1] - l21 * l21)
    l32 = (N[1, 2] - l31 * l21) / l22
    l33 = np.sqrt(N[2, 2] - l31 * l31 - l32 * l32)
    Li[0, 0] = 1 / l11
    Li[1, 1] = 1 / l22
    Li[2, 2] = 1 / l33
    Li[1, 0] = -l21 / (l11 * l22)
    Li[2, 1] = -l32 / (l22 * l33)
    Li[2, 0] = (l21 * l32 - l22 * l31) / (l11 * l22 * l33)


@numba.njit(**JIT)
def g_entries(Li, Jp, o):
    """The six entries of ``G_o = L_j^-1 Jp_o^T`` (3 x 2), row by row."""
    g00 = Li[0, 0] * Jp[o, 0, 0] + Li[0, 1] * Jp[o, 0, 1] + Li[0, 2] * Jp[o, 0, 2]
    g01 = Li[0, 0] * Jp[o, 1, 0] + Li[0, 1] * Jp[o, 1, 1] + Li[0, 2] * Jp[o, 1, 2]
    g10 = Li[1, 0] * Jp[o, 0, 0] + Li[1, 1] * Jp[o, 0, 1] + Li[1, 2] * Jp[o, 0, 2]
    g11 = Li[1, 0] * Jp[o, 1, 0] + Li[1, 1] * Jp[o, 1, 1] + Li[1, 2] * Jp[o, 1, 2]
    g20 = Li[2, 0] * Jp[o, 0, 0] + Li[2, 1] * Jp[o, 0, 1] + Li[2, 2] * Jp[o, 0, 2]
    g21 = Li[2, 0] * Jp[o, 1, 0] + Li[2, 1] * Jp[o, 1, 1] + Li[2, 2] * Jp[o, 1, 2]
    return g00, g01, g10, g11, g20, g21


@numba.njit(**JIT)
def observation_z(Li, Jp, Jr, o, p, Z):
    """``Z = G_o Jr_o[:, :p]`` (3 x p) with ``G_o = L_j^-1 Jp_o^T``; returns G_o's six entries."""
    g00, g01, g10, g11, g20, g21 = g_entries(Li, Jp, o)
    for c in range(p):
        Z[0, c] = g00 * Jr[o, 0, c] + g01 * Jr[o, 1, c]
        Z[1, c] = g10 * Jr[o, 0, c] + g11 * Jr[o, 1, c]
        Z[2, c] = g20 * Jr[o, 0, c] + g21 * Jr[o, 1, c]
    return g00, g01, g10, g11, g20, g21


@numba.njit(**JIT)
def _subtract_point(Z, k, station_of, by_point, lo, Zgj, y, p, gb, S, SG, GG, b):
    """One point's terms of the Schur complement (:func:`reduce_points`): its k observations' ``Zs`` in
    Z[:k], ``Zg_j``, ``y = L_j^-1 b_j``."""
    g = Zgj.shape[1]
    for i in range(k):
        s = station_of[by_point[lo + i]]
        A = Z[i]
        Sb = S[s, s]  # the observation with itself: the upper triangle of its symmetric block
        for c1 in range(p):
            z0, z1, z2 = A[0, c1], A[1, c1], A[2, c1]
            for c2 in range(c1, p):
                Sb[c1, c2] += z0 * A[0, c2] + z1 * A[1, c2] + z2 * A[2, c2]
        for i2 in range(i + 1, k):
            B = Z[i2]
            Sb = S[s, station_of[by_point[lo + i2]]]
            for c1 in range(p):
                z0, z1, z2 = A[0, c1], A[1, c1], A[2, c1]
                for c2 in range(p):
                    Sb[c1, c2] += z0 * B[0, c2] + z1 * B[1, c2] + z2 * B[2, c2]
        for c1 in range(p):
            z0, z1, z2 = A[0, c1], A[1, c1], A[2, c1]
            for c2 in range(g):
                SG[s, c1, c2] += z0 * Zgj[0, c2] + z1 * Zgj[1, c2] + z2 * Zgj[2, c2]
            b[p * s + c1] -= z0 * y[0] + z1 * y[1] + z2 * y[2]
    for c1 in range(g):
        for c2 in range(g):
            GG[c1, c2] += Zgj[0, c1] * Zgj[0, c2] + Zgj[1, c1] * Zgj[1, c2] + Zgj[2, c1] * Zgj[2, c2]
        b[gb + c1] -= Zgj[0, c1] * y[0] + Zgj[1, c1] * y[1] + Zgj[2, c1] * y[2]


def reduce_points(Jp, Jr, r, point_N, point_b, station_of, by_point, point_start, p, m, S, SG, GG, b):
    """Eliminate every point from the normal equations, point by point (eq. 2.11 / 3.6).

    For point j: its normal block and right-hand side, the inverse ``L_j^-1`` of its Cholesky factor;
    for its observations ``G_o = L_j^-1 Jp_o^T`` (3 x 2), the station columns ``Zs_o = G_o Jr_o[:, :p]``
    and the sum ``Zg_j`` of their global columns (``pipeline.core.block.normals``' notation); then the terms it
    subtracts from the reduced system: ``Zs_o^T Zs_o'`` for every pair of its observations into
    ``S[s, u]`` (p x p, their stations s < u; for s = u, an observation with itself, only the upper
    triangle), ``Zs_o^T Zg_j`` into ``SG[s]`` (p x g), ``Zg_j^T Zg_j`` into ``GG`` (g x g), and
    ``Z^T L_j^-1 b_j`` from the right-hand side b.  A point's ``Zs`` lives only while it is reduced
    (:func:`station_z` forms all of them again where the precision needs them).

    The station blocks are accumulated contiguous (an (m, m, p, p) array) and scattered into the reduced
    matrix afterwards: written into the dense matrix directly, each block's rows lie a matrix row apart, and
    the pair products took 1.8 times as long (measured on 527,000 image points).

    Parameters
    ----------
    Jp, Jr, r : (n, 2, 3), (n, 2, q), (n, 2) the eliminated observations' whitened Jacobians and residuals
    point_N, point_b : (n_points, 3, 3), (n_points, 3) the points' other normal terms (priors, datum)
    station_of : (n,) station of each observation; by_point : (n,) the observations ordered by point, and
        within a point by station; point_start : (n_points + 1,) each point's range in by_point
    p, m : parameters per station (the first p columns of Jr), stations
    Returns
    -------
    Linv (n_points, 3, 3), bp (n_points, 3), Zg (n_points, 3, g), active (n_points,): the points with
    observations (the others get the identity as Linv, a placeholder never used)
    """
    return _reduce_points(Jp, Jr, r, point_N, point_b, station_of, by_point, point_start, p, m, S, SG, GG, b,
                          reduction_parts(S.nbytes))


REDUCTION_PARTS = 2  # the points' ranges reduced at once (this machine's cores), each into its own sums
REDUCTION_COPY_BYTES = 64 * 2 ** 20  # ... where one more copy of the station blocks S takes no more than this


def reduction_parts(s_bytes: int) -> int:
    """Into how many ranges of points :func:`reduce_points` splits the reduction: a property of the block (the
    size of its station blocks), not of the machine's threads, so that every machine sums alike."""
    return REDUCTION_PARTS if s_bytes <= REDUCTION_COPY_BYTES else 1


@numba.njit(**PARALLEL_JIT)
def _reduce_points(Jp, Jr, r, point_N, point_b, station_of, by_point, point_start, p, m, S, SG, GG, b, parts):
    """:func:`reduce_points` in ``parts`` ranges of points, run on numba's threads: the first range adds into
    S, SG, GG and b, each other into sums of its own, which are added to them after, in range order."""
    q = Jr.shape[2]
    g = q - p
    n_points = point_start.shape[0] - 1
    kmax = 0
    for j in range(n_points):
        kmax = max(kmax, point_start[j + 1] - point_start[j])
    Linv = np.zeros((n_points, 3, 3))
    bp = np.zeros((n_points, 3))
    Zg = np.zeros((n_points, 3, g))
    active = np.zeros(n_points, np.bool_)
    more = max(parts - 1, 0)
    S_more = np.zeros((more,) + S.shape)
    SG_more = np.zeros((more,) + SG.shape)
    GG_more = np.zeros((more,) + GG.shape)
    b_more = np.zeros((more,) + b.shape)
    for part in numba.prange(parts):
        lo, hi = chunk(n_points, parts, part)
        if part == 0:
            _reduce_range(Jp, Jr, r, point_N, point_b, station_of, by_point, point_start, p, m, kmax, lo, hi,
                          S, SG, GG, b, Linv, bp, Zg, active)
        else:
            _reduce_range(Jp, Jr, r, point_N, point_b, station_of, by_point, point_start, p, m, kmax, lo, hi,
                          S_more[part - 1], SG_more[part - 1], GG_more[part - 1], b_more[part - 1], Linv, bp, Zg,
                          active)
    for k in range(more):
        S += S_more[k]
        SG += SG_more[k]
        GG += GG_more[k]
        b += b_more[k]
    return Linv, bp, Zg, active


@numba.njit(**JIT)
def _reduce_range(Jp, Jr, r, point_N, point_b, station_of, by_point, point_start, p, m, kmax, j_lo, j_hi,
                  S, SG, GG, b, Linv, bp, Zg, active):
    """:func:`reduce_points` of the points j_lo..j_hi-1, their terms added into S, SG, GG and b."""
    g = Zg.shape[2]
    gb = p * m
    Z = np.empty((kmax, 3, p))
    N = np.empty((3, 3))
    y = np.empty(3)
    for j in range(j_lo, j_hi):
        lo, hi = point_start[j], point_start[j + 1]
        Li = Linv[j]
        if hi == lo:
            for i in range(3):
                Li[i, i] = 1.0
            continue
        active[j] = True
        _point_factor(Jp, r, point_N, point_b, by_point, lo, hi, j, Li, bp[j], N)
        for a in range(3):
            y[a] = Li[a, 0] * bp[j, 0] + Li[a, 1] * bp[j, 1] + Li[a, 2] * bp[j, 2]
        for i in range(hi - lo):
            o = by_point[lo + i]
            g00, g01, g10, g11, g20, g21 = observation_z(Li, Jp, Jr, o, p, Z[i])
            for c in range(g):
                j0, j1 = Jr[o, 0, p + c], Jr[o, 1, p + c]
                Zg[j, 0, c] += g00 * j0 + g01 * j1
                Zg[j, 1, c] += g10 * j0 + g11 * j1
                Zg[j, 2, c] += g20 * j0 + g21 * j1
        _subtract_point(Z, hi - lo, station_of, by_point, lo, Zg[j], y, p, gb, S, SG, GG, b)


def back_substitute(Jp, Jr, Linv, bp, by_point, point_start, station_of, x_reduced, p, m):
    """The points' corrections (eq. 2.12 / 3.8): ``dX_j = N_j^-1 (b_j - sum_o Jp_o^T Jr_o dx(o))`` with
    ``dx(o)`` the reduced solution's columns of observation o (its station's and the globals),
    ``N_j^-1 = L_j^-T L_j^-1``.  Points without observations are left at 0."""
    return _back_substitute(Jp, Jr, Linv, bp, by_point, point_start, station_of, x_reduced, p, m,
                            numba.get_num_threads())


@numba.njit(**PARALLEL_JIT)
def _back_substitute(Jp, Jr, Linv, bp, by_point, point_start, station_of, x_reduced, p, m, parts):
    """:func:`back_substitute` on ``parts`` threads."""
    n_points = point_start.shape[0] - 1
    out = np.zeros((n_points, 3))
    for t in numba.prange(parts):
        lo, hi = chunk(n_points, parts, t)
        _back_substitute_range(Jp, Jr, Linv, bp, by_point, point_start, station_of, x_reduced, p, m, out, lo, hi)
    return out


@numba.njit(**JIT)
def _back_substitute_range(Jp, Jr, Linv, bp, by_point, point_start, station_of, x_reduced, p, m, out, j_lo, j_hi):
    """:func:`back_substitute` of the points j_lo..j_hi-1, into ``out``."""
    q = Jr.shape[2]
    gb = p * m
    rhs = np.empty(3)
    for j in range(j_lo, j_hi):
        lo, hi = point_start[j], point_start[j + 1]
        if hi == lo:
            continue
        for a in range(3):
            rhs[a] = 0.0
        for e in range(lo, hi):
            o = by_point[e]
            base = p * station_of[o]
            j0 = 0.0
            j1 = 0.0
            for c in range(p):
                j0 += Jr[o, 0, c] * x_reduced[base + c]
                j1 += Jr[o, 1, c] * x_reduced[base + c]
            for c in range(p, q):
                j0 += Jr[o, 0, c] * x_reduced[gb + c - p]
                j1 += Jr[o, 1, c] * x_reduced[gb + c - p]
            for a in range(3):
                rhs[a] += Jp[o, 0, a] * j0 + Jp[o, 1, a] * j1
        for a in range(3):
            rhs[a] = bp[j, a] - rhs[a]
        Li = Linv[j]
        for a in range(3):  # y = L^-1 rhs, then L^-T y
            out[j, a] = Li[a, 0] * rhs[0] + Li[a, 1] * rhs[1] + Li[a, 2] * rhs[2]
        y0, y1, y2 = out[j, 0], out[j, 1], out[j, 2]
        for a in range(3):
            out[j, a] = Li[0, a] * y0 + Li[1, a] * y1 + Li[2, a] * y2
