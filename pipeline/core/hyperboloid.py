"""The best-fitting hyperboloid of revolution of section 4 (the paper's CONFORM).

Tower frame (eq. 4.4, 4.5): ``s = T (X - X0)`` with the rotation T of eq. 4.5 at kappa = 0; its
third row, the axis direction in the object frame, is

    n = (D, E, F) = (sin alpha, -cos alpha sin omega, cos alpha cos omega)

and the surface (eq. 4.6) is

    e(X) = |X - X0|^2 - r^2 - (1 + r^2 / c^2) z^2 = 0,   z = n . (X - X0)

(x^2 + y^2) / r^2 - z^2 / c^2 = 1 in the tower frame: X0 is the throat centre, r the throat radius.

The adjustment is the Gauss-Helmert model of eq. 4.8-4.13: one condition per point, the point
coordinates as observations with their 3x3 covariance, the seven parameters unknown. At each
iteration the condition is linearised at the current corrected points ``Xbar = X + v`` (so that
the iterations converge to the least-squares solution, not only its first approximation); the
normal equations are summed point by point (eq. 4.13) in chunks, so memory does not grow with
the number of points beyond the points themselves.

To be free of the singularity of (alpha, omega) at an axis along X, the adjustment runs in an
internal frame whose z is the approximate axis (alpha, omega near 0 there); parameters and their
covariance are carried back to the object frame at the end.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PARAMETERS = ("X0", "Y0", "Z0", "r", "c", "alpha", "omega")
CHUNK = 200_000  # points per block of the normal-equation sums (eq. 4.13)


def axis_direction(alpha: float, omega: float) -> np.ndarray:
    """Third row of T (eq. 4.5): the tower axis in the object frame."""
    return np.array([np.sin(alpha), -np.cos(alpha) * np.sin(omega), np.cos(alpha) * np.cos(omega)])


def angles_of_axis(n: np.ndarray) -> tuple[float, float]:
    """(alpha, omega) with :func:`axis_direction` equal to the unit vector ``n``."""
    n = np.asarray(n, float) / np.linalg.norm(n)
    return float(np.arcsin(np.clip(n[0], -1.0, 1.0))), float(np.arctan2(-n[1], n[2]))


def rotation_T(alpha: float, omega: float) -> np.ndarray:
    """T of eq. 4.5 at kappa = 0 (object to tower axes)."""
    ca, sa, co, so = np.cos(alpha), np.sin(alpha), np.cos(omega), np.sin(omega)
    return np.array([[ca, sa * so, -sa * co],
                     [0.0, co, so],
                     [sa, -ca * so, ca * co]])


def condition(X: np.ndarray, p: np.ndarray):
    """Eq. 4.6 and its derivatives (eq. 4.9).

    Returns
    -------
    e : (n,) condition values; B : (n, 3) de/dX; A : (n, 7) de/d(X0, Y0, Z0, r, c, alpha, omega)
    """
    X0, r, c, alpha, omega = p[0:3], p[3], p[4], p[5], p[6]
    S = X - X0
    n = axis_direction(alpha, omega)
    z = S @ n
    k = 1.0 + r * r / (c * c)
    e = np.einsum("ij,ij->i", S, S) - r * r - k * z * z
    B = 2.0 * S - 2.0 * k * z[:, None] * n
    A = np.empty((len(X), 7))
    A[:, 0:3] = -B
    A[:, 3] = -2.0 * r - 2.0 * r / (c * c) * z * z
    A[:, 4] = 2.0 * r * r / c ** 3 * z * z
    dn_da = np.array([np.cos(alpha), np.sin(alpha) * np.sin(omega), -np.sin(alpha) * np.cos(omega)])
    dn_do = np.array([0.0, -np.cos(alpha) * np.cos(omega), -np.cos(alpha) * np.sin(omega)])
    A[:, 5] = -2.0 * k * z * (S @ dn_da)
    A[:, 6] = -2.0 * k * z * (S @ dn_do)
    return e, B, A


def algebraic_start(X: np.ndarray) -> np.ndarray:
    """Initial (X0, r, c, axis) from an algebraic quadric fit: the 10 coefficients of
    ``x'Mx + 2b'x + d = 0`` by SVD on centred, scaled coordinates; the axis is the eigenvector of M
    whose eigenvalue has the other sign, the centre ``-M^-1 b``.

    Returns (centre (3,), r, c, axis (3,)) in the object frame.
    """
    centroid = X.mean(axis=0)
    scale = float(np.sqrt(np.mean(np.sum((X - centroid) ** 2, axis=1))))
    x, y, z = ((X - centroid) / scale).T
    D = np.column_stack([x * x, y * y, z * z, 2 * x * y, 2 * x * z, 2 * y * z, 2 * x, 2 * y, 2 * z, np.ones_like(x)])
    _, _, Vt = np.linalg.svd(D, full_matrices=False)
    q = Vt[-1]
    M = np.array([[q[0], q[3], q[4]], [q[3], q[1], q[5]], [q[4], q[5], q[2]]])
    b, d = q[6:9], q[9]
    lam, vec = np.linalg.eigh(M)
    # a hyperboloid of one sheet: two eigenvalues of one sign, one of the other
    if np.sum(lam > 0) == 1:
        M, b, d, lam = -M, -b, -d, -lam[::-1]
        vec = vec[:, ::-1]
    if not (lam[0] < 0 < lam[1]):
        raise ValueError("the points do not lie on a hyperboloid of one sheet")
    axis = vec[:, 0]
    centre = -np.linalg.solve(M, b)
    level = float(b @ np.linalg.solve(M, b) - d)  # (x - centre)'M(x - centre) = level
    if level <= 0:
        raise ValueError("the points do not lie on a hyperboloid of one sheet")
    radial = 0.5 * (lam[1] + lam[2])
    r = np.sqrt(level / radial) * scale
    c = np.sqrt(level / -lam[0]) * scale
    return centre * scale + centroid, float(r), float(c), axis


@dataclass
class Fit:
    """The adjusted hyperboloid, in the object frame."""

    params: np.ndarray  # X0, Y0, Z0, r, c, alpha, omega
    cov: np.ndarray  # (7, 7), a posteriori (sigma0^2 N^-1)
    sigma0: float
    redundancy: int
    iterations: int
    corrections: np.ndarray  # (n, 3) v of eq. 4.10: Xbar = X + v lies on the surface
    sum_squares: float  # sum v' W v

    @property
    def axis(self) -> np.ndarray:
        return axis_direction(self.params[5], self.params[6])


def _frame(axis: np.ndarray) -> np.ndarray:
    """A rotation R with R @ axis = e_z (rows: two perpendiculars, then the axis)."""
    a = axis / np.linalg.norm(axis)
    helper = np.eye(3)[np.argmin(np.abs(a))]
    u = np.cross(helper, a)
    u /= np.linalg.norm(u)
    return np.stack([u, np.cross(a, u), a])


def gauss_helmert(X: np.ndarray, cov: np.ndarray, start: np.ndarray, max_iterations: int = 50,
                  tol: float = 1e-10):
    """Iterated Gauss-Helmert adjustment (eq. 4.8-4.13) in the frame of ``X``.

    ``B v + A Delta = -w`` with ``w = e(Xbar) + B (X - Xbar)`` linearised at the corrected points;
    ``G = B Sigma B'``, ``N = sum A'A / G``, ``Delta = -N^-1 sum A' w / G``,
    ``v = -Sigma B' (w + A Delta) / G``.  Stops when every parameter change is below ``tol``
    times its own scale (m for X0, r, c; rad for the angles).
    """
    p = np.asarray(start, float).copy()
    n = len(X)
    Xbar = X.copy()
    for it in range(1, max_iterations + 1):
        N = np.zeros((7, 7))
        C = np.zeros(7)
        for lo in range(0, n, CHUNK):
            hi = min(n, lo + CHUNK)
            e, B, A = condition(Xbar[lo:hi], p)
            w = e + np.einsum("ij,ij->i", B, X[lo:hi] - Xbar[lo:hi])
            G = np.einsum("ni,nij,nj->n", B, cov[lo:hi], B)
            N += (A / G[:, None]).T @ A
            C += (A / G[:, None]).T @ w
        delta = -np.linalg.solve(N, C)
        p = p + delta
        ss = 0.0
        for lo in range(0, n, CHUNK):
            hi = min(n, lo + CHUNK)
            e, B, A = condition(Xbar[lo:hi], p - delta)
            w = e + np.einsum("ij,ij->i", B, X[lo:hi] - Xbar[lo:hi])
            G = np.einsum("ni,nij,nj->n", B, cov[lo:hi], B)
            lam = -(w + A @ delta) / G
            Xbar[lo:hi] = X[lo:hi] + np.einsum("nij,nj->ni", cov[lo:hi], B) * lam[:, None]
            ss += float(np.sum(lam * lam * G))
        scale = np.array([p[3], p[3], p[3], p[3], p[3], 1.0, 1.0])  # lengths relative to the throat radius
        if np.all(np.abs(delta) < tol * scale):
            break
    # the normal matrix at the solution, for the covariance
    N = np.zeros((7, 7))
    for lo in range(0, n, CHUNK):
        hi = min(n, lo + CHUNK)
        _, B, A = condition(Xbar[lo:hi], p)
        G = np.einsum("ni,nij,nj->n", B, cov[lo:hi], B)
        N += (A / G[:, None]).T @ A
    return p, N, Xbar - X, ss, it


def fit(X: np.ndarray, cov: np.ndarray, up: np.ndarray | None = None, max_iterations: int = 50) -> Fit:
    """The best-fitting hyperboloid of revolution to points ``X`` (n, 3) with covariances ``cov`` (n, 3, 3).

    ``up``: a direction the tower axis should point along (default: the object frame's +Z when
    the axis is within 60 degrees of it, else the sense that puts most of the shell below the
    throat, as in every real tower).
    """
    X = np.asarray(X, float)
    cov = np.asarray(cov, float)
    if len(X) < 8:
        raise ValueError(f"{len(X)} points cannot determine a hyperboloid (7 parameters)")
    centre, r, c, axis = algebraic_start(X)
    R = _frame(axis)
    origin = centre
    Xi = (X - origin) @ R.T
    covi = np.matmul(np.matmul(R, cov), R.T)
    p, N, v_i, ss, iterations = gauss_helmert(Xi, covi, np.array([0.0, 0.0, 0.0, r, c, 0.0, 0.0]),
                                              max_iterations)
    redundancy = len(X) - 7
    sigma0 = float(np.sqrt(ss / redundancy)) if redundancy > 0 else float("nan")
    cov_i = np.linalg.inv(N) * sigma0 ** 2
    # back to the object frame: X0 = R' X0_i + origin, n = R' n_i, alpha and omega from n
    n_i = axis_direction(p[5], p[6])
    n_obj = R.T @ n_i
    if up is None:
        up = np.array([0.0, 0.0, 1.0]) if abs(n_obj[2]) > 0.5 else -n_obj * np.sign(np.mean((X - (R.T @ p[0:3] + origin)) @ n_obj))
    flip = float(np.sign(n_obj @ np.asarray(up, float))) or 1.0
    n_obj = flip * n_obj
    alpha, omega = angles_of_axis(n_obj)
    params = np.concatenate([R.T @ p[0:3] + origin, [abs(p[3]), abs(p[4]), alpha, omega]])
    J = np.zeros((7, 7))
    J[0:3, 0:3] = R.T
    J[3, 3] = np.sign(p[3])
    J[4, 4] = np.sign(p[4])
    h = 1e-7
    for k in (5, 6):  # d(alpha, omega)_object / d(alpha, omega)_internal, numerically (smooth away from |D| = 1)
        dp = np.zeros(2)
        dp[k - 5] = h
        plus = angles_of_axis(flip * R.T @ axis_direction(p[5] + dp[0], p[6] + dp[1]))
        minus = angles_of_axis(flip * R.T @ axis_direction(p[5] - dp[0], p[6] - dp[1]))
        J[5:7, k] = (np.array(plus) - np.array(minus)) / (2 * h)
    return Fit(params=params, cov=J @ cov_i @ J.T, sigma0=sigma0, redundancy=redundancy, iterations=iterations,
               corrections=v_i @ R, sum_squares=ss)


def corrections(X: np.ndarray, cov: np.ndarray, params: np.ndarray, iterations: int = 20) -> np.ndarray:
    """The correction vectors v of eq. 4.10 for fixed parameters: the smallest ``v' W v`` that puts
    ``X + v`` on the surface (``v = Sigma B' lambda``, iterated at the corrected point)."""
    X = np.asarray(X, float)
    v = np.zeros_like(X)
    for lo in range(0, len(X), CHUNK):
        hi = min(len(X), lo + CHUNK)
        Xbar = X[lo:hi].copy()
        for _ in range(iterations):
            e, B, _ = condition(Xbar, params)
            w = e + np.einsum("ij,ij->i", B, X[lo:hi] - Xbar)
            SB = np.einsum("nij,nj->ni", cov[lo:hi], B)
            new = X[lo:hi] - SB * (w / np.einsum("ni,ni->n", B, SB))[:, None]
            step = np.abs(new - Xbar).max()
            Xbar = new
            if step < 1e-12:
                break
        v[lo:hi] = Xbar - X[lo:hi]
    return v


def tower_coordinates(X: np.ndarray, params: np.ndarray):
    """(rho, z): distance from the axis and height along it (0 at the throat) of every point."""
    S = np.asarray(X, float) - params[0:3]
    n = axis_direction(params[5], params[6])
    z = S @ n
    rho = np.sqrt(np.maximum(np.einsum("ij,ij->i", S, S) - z * z, 0.0))
    return rho, z


def orthogonal_distance(rho: np.ndarray, z: np.ndarray, r: float, c: float, iterations: int = 30):
    """Signed shortest distance (outward positive) from meridian points (rho, z) to the hyperbola
    ``rho^2 / r^2 - z^2 / c^2 = 1``, and the foot point's parameter t (rho = r cosh t, z = c sinh t).

    Newton on the stationarity of the squared distance in t, from t = asinh(z / c).
    """
    t = np.arcsinh(z / c)
    for _ in range(iterations):
        ch, sh = np.cosh(t), np.sinh(t)
        dr, dz = rho - r * ch, z - c * sh
        f = -dr * r * sh - dz * c * ch
        fp = (r * sh) ** 2 - dr * r * ch + (c * ch) ** 2 - dz * c * sh
        step = f / fp
        t = t - step
        if np.all(np.abs(step) < 1e-15):
            break
    ch, sh = np.cosh(t), np.sinh(t)
    d = np.hypot(rho - r * ch, z - c * sh)
    outside = rho > r * np.sqrt(1.0 + (z / c) ** 2)
    return np.where(outside, d, -d), t


def radial_deviation(rho: np.ndarray, z: np.ndarray, r: float, c: float) -> np.ndarray:
    """Horizontal (perpendicular to the axis) deviation from the surface at the point's height, outward positive."""
    return rho - r * np.sqrt(1.0 + (z / c) ** 2)


def normal_deviation_sigma(X: np.ndarray, cov: np.ndarray, result: Fit) -> np.ndarray:
    """sigma of the normal deviation: the point's covariance along the surface normal plus the
    shape parameters' covariance through ``d = e / |grad e|`` (their correlation, which only lowers
    it for a point that took part in the fit, is left out: the figure is on the safe side)."""
    e, B, A = condition(np.asarray(X, float), result.params)
    g = np.linalg.norm(B, axis=1)
    normal = B / g[:, None]
    point_part = np.einsum("ni,nij,nj->n", normal, cov, normal)
    Ad = A / g[:, None]
    shape_part = np.einsum("ni,ij,nj->n", Ad, result.cov, Ad)
    return np.sqrt(point_part + shape_part)
