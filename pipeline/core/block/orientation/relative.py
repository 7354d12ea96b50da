"""Relative orientation of two stations from normalised image rays: the essential matrix (eight-point
algorithm in RANSAC, Hartley's conditioning), its decomposition, and its refinement.

Rays are in the computer-vision camera frame (x right, y down, z forward; ``pipeline.core.block.orientation``).
"""

from __future__ import annotations

import numpy as np

from ...camera.geometry import rotation_fit, rotation_from_vector


def _conditioning(rays):
    """Hartley's normalisation: shift to the centroid, scale to RMS distance sqrt(2)."""
    uv = rays[:, :2] / rays[:, 2:3]
    mean = uv.mean(0)
    scale = np.sqrt(2.0) / max(np.sqrt(np.mean(np.sum((uv - mean) ** 2, 1))), 1e-300)
    H = np.array([[scale, 0, -scale * mean[0]], [0, scale, -scale * mean[1]], [0, 0, 1.0]])
    return np.column_stack([uv, np.ones(len(uv))]) @ H.T, H


def _essential_candidates(a, b):
    """Essential matrices with b^T E a = 0 from >= 7 normalised rays (n, 3), Hartley-conditioned.

    Besides the eight-point solution (the last right singular vector), the
    seven-point candidates: the matrices of the two-dimensional near-null space
    that are singular (roots of a cubic).  A scene close to a critical surface,
    such as a hyperboloidal shell, leaves the eight-point solution undetermined
    within that plane; the seven-point roots still find the right one.
    """
    an, Ha = _conditioning(a)
    bn, Hb = _conditioning(b)
    A = np.einsum("ni,nj->nij", bn, an).reshape(len(a), 9)
    _, _, Vt = np.linalg.svd(A, full_matrices=False)
    F1, F2 = Vt[-1].reshape(3, 3), Vt[-2].reshape(3, 3)
    candidates = [F1]
    # det(F1 + x F2) = c0 + c1 x + c2 x^2 + c3 x^3, from four samples
    xs = np.array([-1.0, 0.0, 1.0, 2.0])
    dets = [np.linalg.det(F1 + x * F2) for x in xs]
    coeffs = np.polyfit(xs, dets, 3)
    for root in np.roots(coeffs):
        if abs(root.imag) < 1e-9 * max(1.0, abs(root.real)):
            candidates.append(F1 + root.real * F2)
    out = []
    for F in candidates:
        E = Hb.T @ F @ Ha
        U, _, Vt2 = np.linalg.svd(E)
        out.append(U @ np.diag([1.0, 1.0, 0.0]) @ Vt2)
    return out


def _sampson(E, a, b):
    Ea = a @ E.T
    Etb = b @ E
    num = np.einsum("ni,ni->n", b, Ea) ** 2
    den = Ea[:, 0] ** 2 + Ea[:, 1] ** 2 + Etb[:, 0] ** 2 + Etb[:, 1] ** 2
    return num / np.maximum(den, 1e-300)


def triangulate_two(R1, t1, R2, t2, a, b):
    """Linear two-view triangulation of rays a (camera 1) and b (camera 2); (n, 3)."""
    P1 = np.hstack([R1, t1[:, None]])
    P2 = np.hstack([R2, t2[:, None]])
    A = np.stack([a[:, 0:1] * P1[2] - P1[0], a[:, 1:2] * P1[2] - P1[1],
                  b[:, 0:1] * P2[2] - P2[0], b[:, 1:2] * P2[2] - P2[1]], axis=1)
    _, _, Vt = np.linalg.svd(A)
    Xh = Vt[:, -1]
    return Xh[:, :3] / Xh[:, 3:4]


def _decompose(E, a, b):
    """The decomposition of E (of its four) that puts most points in front of both cameras."""
    U, _, Vt = np.linalg.svd(E)
    if np.linalg.det(U) < 0:
        U = -U
    if np.linalg.det(Vt) < 0:
        Vt = -Vt
    W = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    I, z = np.eye(3), np.zeros(3)
    choice = None
    for R in (U @ W @ Vt, U @ W.T @ Vt):
        for t in (U[:, 2], -U[:, 2]):
            X = triangulate_two(I, z, R, t, a, b)
            front = (X[:, 2] > 0) & ((X @ R.T + t)[:, 2] > 0)
            if choice is None or front.sum() > choice[0]:
                choice = (front.sum(), R, t)
    return choice[1], choice[2]


def relative_orientations(a, b, threshold, rng, iterations=400, keep=2, refine=True):
    """RANSAC relative orientations between two stations' rays, best first.

    Returns up to ``keep`` distinct solutions (R, t of camera 2, inliers).  Near a
    critical surface (a hyperboloidal shell seen from two sites is close to one)
    a second, wrong orientation can explain the images almost as well; only a
    third station tells them apart, so the caller gets both.
    """
    n = len(a)
    hypotheses = []
    for it in range(iterations):
        sample = rng.choice(n, size=min(n, 10), replace=False)
        for E in _essential_candidates(a[sample], b[sample]):
            inl = _sampson(E, a, b) < threshold ** 2
            hypotheses.append((int(inl.sum()), E, inl))
        if it >= 60 and max(h[0] for h in hypotheses) > 0.95 * n:
            break  # almost every ray agrees: more samples would only find the same solutions
    hypotheses.sort(key=lambda h: -h[0])
    solutions = []
    for count, E, inl in hypotheses:
        if count < 8:
            break
        R, t = _decompose(E, a[inl], b[inl])
        if refine:
            R, t = refine_relative(R, t, a[inl], b[inl])
            tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
            inl = _sampson(tx @ R, a, b) < threshold ** 2
            if inl.sum() >= 8:
                R, t = refine_relative(R, t, a[inl], b[inl])
        distinct = all(np.abs(R - R2).max() > 1e-3 or np.abs(t - t2).max() > 1e-3 for R2, t2, _ in solutions)
        if distinct:
            solutions.append((R, t, inl))
        if len(solutions) >= keep or len(solutions) and count < 0.5 * hypotheses[0][0]:
            break
        if len(solutions) == 0 and count < hypotheses[0][0]:
            break
    if not solutions:
        R, t = _decompose(hypotheses[0][1], a, b)
        solutions.append((R, t, hypotheses[0][2]))
    return solutions


def relative_orientation(a, b, threshold, rng, iterations=400, refine=True):
    """The best RANSAC relative orientation: R, t (camera 2) and the inliers."""
    return relative_orientations(a, b, threshold, rng, iterations, keep=1, refine=refine)[0]


def refine_relative(R, t, a, b):
    """Least-squares relative orientation (5 parameters) on the Sampson distances of all given rays."""
    import scipy.optimize

    t = t / np.linalg.norm(t)
    # t = cos(p) t0 + sin(p) (cos(q) e1 + sin(q) e2), around the starting direction
    e1 = np.cross(t, [1.0, 0, 0] if abs(t[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(t, e1)

    def unpack(x):
        Rx = rotation_from_vector(x[:3]) @ R
        tx = np.cos(x[3]) * t + np.sin(x[3]) * (np.cos(x[4]) * e1 + np.sin(x[4]) * e2)
        return Rx, tx

    def residual(x):
        Rx, tx = unpack(x)
        E = np.array([[0, -tx[2], tx[1]], [tx[2], 0, -tx[0]], [-tx[1], tx[0], 0]]) @ Rx
        return np.sqrt(_sampson(E, a, b))

    x = scipy.optimize.least_squares(residual, np.zeros(5), method="lm", xtol=1e-14, ftol=1e-14).x
    return unpack(x)


def pure_rotation(a, b, threshold):
    """True when the rays of two stations differ by a rotation only (one projection centre)."""
    ua = a / np.linalg.norm(a, axis=1, keepdims=True)
    ub = b / np.linalg.norm(b, axis=1, keepdims=True)
    R, _ = rotation_fit(ua, ub)
    err = np.linalg.norm(ua @ R.T - ub, axis=1)
    return bool(np.median(err) < 3 * threshold)


def ray_angles(C1, C2, X):
    d1 = X - C1
    d2 = X - C2
    cos = np.einsum("ni,ni->n", d1, d2) / (np.linalg.norm(d1, axis=1) * np.linalg.norm(d2, axis=1))
    return np.arccos(np.clip(cos, -1, 1))
