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
normal equations are summed point by point (eq. 4.13) and the corrections formed point by point, in
compiled kernels (:mod:`pipeline.core.shell.fit_kernels`; :func:`condition` is their numpy reference): nothing of
the size of the points is stored between the two passes of an iteration.

To be free of the singularity of (alpha, omega) at an axis along X, the adjustment runs in an
internal frame whose z is the approximate axis (alpha, omega near 0 there); parameters and their
covariance are carried back to the object frame at the end.

Every iterative function here says whether it converged: :class:`Convergence` (the adjustment,
:func:`corrections`, :func:`orthogonal_distance`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import fit_kernels
from ..convergence import Convergence

from ..covariance import numeric_jacobian

PARAMETERS = ("X0", "Y0", "Z0", "r", "c", "alpha", "omega")
MAX_ITERATIONS = 50  # Gauss-Helmert iterations at most
TOLERANCE = 1e-10  # Gauss-Helmert: largest parameter change, lengths relative to r, angles in rad
STEP_UNIT = "largest parameter change of the last iteration: X0, Y0, Z0, r, c relative to r; alpha, omega in rad"
CORRECTION_TOLERANCE = 1e-12  # m, largest change of a corrected point (corrections)
DISTANCE_TOLERANCE = 1e-15  # Newton step in the hyperbola parameter t (orthogonal_distance)


def axis_direction(alpha: float, omega: float) -> np.ndarray:
    """Third row of T (eq. 4.5): the tower axis in the object frame.

    Parameters
    ----------
    alpha, omega : float, rad

    Returns
    -------
    (3,) ndarray, unit vector
    """
    return np.array([np.sin(alpha), -np.cos(alpha) * np.sin(omega), np.cos(alpha) * np.cos(omega)])


def angles_of_axis(n: np.ndarray) -> tuple[float, float]:
    """(alpha, omega) in rad with :func:`axis_direction` equal to the unit vector ``n`` (3,)."""
    n = np.asarray(n, float) / np.linalg.norm(n)
    return float(np.arcsin(np.clip(n[0], -1.0, 1.0))), float(np.arctan2(-n[1], n[2]))


def rotation_T(alpha: float, omega: float) -> np.ndarray:
    """T of eq. 4.5 at kappa = 0 (object to tower axes): (3, 3) ndarray from alpha, omega in rad."""
    ca, sa, co, so = np.cos(alpha), np.sin(alpha), np.cos(omega), np.sin(omega)
    return np.array([[ca, sa * so, -sa * co],
                     [0.0, co, so],
                     [sa, -ca * so, ca * co]])


def condition(X: np.ndarray, p: np.ndarray):
    """Eq. 4.6 and its derivatives (eq. 4.9), point by point (compiled:
    :func:`pipeline.core.shell.fit_kernels.condition_rows`).

    With S = X - X0, z = S . n (the axis n of eq. 4.5) and k = 1 + r^2 / c^2:
    ``e = S . S - r^2 - k z^2``, ``B = 2 S - 2 k z n``, ``A = (-B, -2r - 2r z^2 / c^2, 2 r^2 z^2 / c^3,
    -2 k z S . dn/dalpha, -2 k z S . dn/domega)``.

    Parameters
    ----------
    X : (n, 3) ndarray, m
    p : (7,) ndarray, X0, Y0, Z0, r, c (m), alpha, omega (rad)

    Returns
    -------
    e : (n,) ndarray, m^2, condition values
    B : (n, 3) ndarray, m, de/dX
    A : (n, 7) ndarray, de/d(X0, Y0, Z0, r, c, alpha, omega) (m; m^2/rad for the angles)
    """
    return fit_kernels.condition_rows(np.ascontiguousarray(X, float), np.asarray(p, float), *axis_derivatives(p))


def algebraic_start(X: np.ndarray):
    """Initial values from an algebraic quadric fit.

    The 10 coefficients of ``x'Mx + 2b'x + d = 0`` by SVD on centred, scaled coordinates; the axis
    is the eigenvector of M whose eigenvalue has the other sign, the centre ``-M^-1 b``.

    Parameters
    ----------
    X : (n, 3) ndarray, m

    Returns
    -------
    centre : (3,) ndarray, m; r, c : float, m; axis : (3,) ndarray, unit (all in the object frame)

    Raises
    ------
    ValueError when the points do not lie on a hyperboloid of one sheet.
    """
    centroid = X.mean(axis=0)
    scale = float(np.sqrt(np.mean(np.sum((X - centroid) ** 2, axis=1))))
    x, y, z = ((X - centroid) / scale).T
    D = np.column_stack([x * x, y * y, z * z, 2 * x * y, 2 * x * z, 2 * y * z, 2 * x, 2 * y, 2 * z, np.ones_like(x)])
    # D's right singular vectors are its triangular factor's (D = QR): the SVD of R, min(n, 10) x 10, not of D,
    # whose (n, 10) U numpy would form (0.15 s against 0.25 s at 1,000,000 points)
    _, _, Vt = np.linalg.svd(np.linalg.qr(D, mode="r"), full_matrices=False)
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
    """The adjusted hyperboloid, in the object frame.

    Attributes
    ----------
    params : (7,) ndarray, X0, Y0, Z0, r, c (m), alpha, omega (rad)
    cov : (7, 7) ndarray, a posteriori (sigma0^2 N^-1)
    sigma0 : float, a posteriori standard deviation of unit weight
    redundancy : int, n - 7
    corrections : (n, 3) ndarray, m, v of eq. 4.10: Xbar = X + v lies on the surface
    sum_squares : float, sum v' W v
    convergence : Convergence of the Gauss-Helmert iterations
    """

    params: np.ndarray
    cov: np.ndarray
    sigma0: float
    redundancy: int
    corrections: np.ndarray
    sum_squares: float
    convergence: Convergence

    @property
    def iterations(self) -> int:
        return self.convergence.iterations

    @property
    def axis(self) -> np.ndarray:
        return axis_direction(self.params[5], self.params[6])


def _frame(axis: np.ndarray) -> np.ndarray:
    """A rotation R (3, 3) with R @ axis = e_z (rows: two perpendiculars, then the axis)."""
    a = axis / np.linalg.norm(axis)
    helper = np.eye(3)[np.argmin(np.abs(a))]
    u = np.cross(helper, a)
    u /= np.linalg.norm(u)
    return np.stack([u, np.cross(a, u), a])


def axis_derivatives(p: np.ndarray):
    """The axis n of eq. 4.5 and its derivatives by alpha and omega, each (3,)."""
    alpha, omega = p[5], p[6]
    n = axis_direction(alpha, omega)
    dn_da = np.array([np.cos(alpha), np.sin(alpha) * np.sin(omega), -np.sin(alpha) * np.cos(omega)])
    dn_do = np.array([0.0, -np.cos(alpha) * np.cos(omega), -np.cos(alpha) * np.sin(omega)])
    return n, dn_da, dn_do


def _normal_sums(X: np.ndarray, Xbar: np.ndarray, cov: np.ndarray, p: np.ndarray):
    """``N = sum A'A / G`` (7, 7) and ``C = sum A'w / G`` (7,) of eq. 4.13, the condition linearised at the
    corrected points ``Xbar`` (eq. 4.8, 4.9: ``w = e(Xbar) + B (X - Xbar)``, ``G = B Sigma B'``), point by
    point (:func:`pipeline.core.shell.fit_kernels.gauss_helmert_normals`; :func:`condition` is its reference)."""
    return fit_kernels.gauss_helmert_normals(X, Xbar, cov, p, *axis_derivatives(p))


def _correct(X: np.ndarray, Xbar: np.ndarray, cov: np.ndarray, p: np.ndarray, delta: np.ndarray) -> float:
    """Eq. 4.12 for lambda and eq. 4.10 for v, linearised at ``Xbar`` with the parameters before the step
    ``delta``: updates ``Xbar = X + v`` in place; returns ``sum v'Wv``."""
    return fit_kernels.gauss_helmert_correct(X, Xbar, cov, p, *axis_derivatives(p), delta)


def gauss_helmert(X: np.ndarray, cov: np.ndarray, start: np.ndarray, max_iterations: int = MAX_ITERATIONS,
                  tol: float = TOLERANCE):
    """Iterated Gauss-Helmert adjustment (eq. 4.8-4.13) in the frame of ``X``.

    ``B v + A Delta = -w`` with ``w = e(Xbar) + B (X - Xbar)`` linearised at the corrected points;
    ``G = B Sigma B'``, ``N = sum A'A / G``, ``Delta = -N^-1 sum A' w / G``,
    ``v = -Sigma B' (w + A Delta) / G``.

    Parameters
    ----------
    X : (n, 3) ndarray, m
    cov : (n, 3, 3) ndarray, m^2
    start : (7,) ndarray, initial X0, Y0, Z0, r, c (m), alpha, omega (rad)
    max_iterations : int >= 1
    tol : converged when every parameter change is below ``tol`` times its own scale (r for
        X0, Y0, Z0, r, c; 1 rad for the angles)

    Returns
    -------
    p : (7,) ndarray, the parameters
    N : (7, 7) ndarray, the normal matrix at the solution (for the covariance)
    v : (n, 3) ndarray, m, the corrections
    sum_squares : float, sum v'Wv
    convergence : Convergence, ``last_step`` as :data:`STEP_UNIT` says
    """
    if max_iterations < 1:
        raise ValueError("max_iterations must be at least 1")
    p = np.asarray(start, float).copy()
    Xbar = X.copy()
    converged = False
    X = np.ascontiguousarray(X, float)
    cov = np.ascontiguousarray(cov, float)
    for it in range(1, max_iterations + 1):
        N, C = _normal_sums(X, Xbar, cov, p)
        delta = -np.linalg.solve(N, C)
        ss = _correct(X, Xbar, cov, p, delta)
        p = p + delta
        scale = np.array([p[3], p[3], p[3], p[3], p[3], 1.0, 1.0])  # lengths relative to the throat radius
        step = np.abs(delta) / np.abs(scale)
        if np.all(np.abs(delta) < tol * scale):
            converged = True
            break
    N, _ = _normal_sums(X, Xbar, cov, p)
    convergence = Convergence(converged, it, max_iterations, float(step.max()),
                              f"every parameter change below {tol:g} ({STEP_UNIT})")
    return p, N, Xbar - X, ss, convergence


def _angles_to_object(R: np.ndarray, flip: float):
    """(alpha, omega) internal -> object frame: the map whose Jacobian carries the covariance back."""
    return lambda a: np.array(angles_of_axis(flip * R.T @ axis_direction(a[0], a[1])))


def fit(X: np.ndarray, cov: np.ndarray, up: np.ndarray | None = None, max_iterations: int = MAX_ITERATIONS,
        start: np.ndarray | None = None) -> Fit:
    """The best-fitting hyperboloid of revolution (eq. 4.7: sum v'Wv smallest).

    Parameters
    ----------
    X : (n, 3) ndarray, m, n >= 8
    cov : (n, 3, 3) ndarray, m^2, the points' covariances
    up : (3,) ndarray or None, a direction the tower axis should point along (default: the object
        frame's +Z when the axis is within 60 degrees of it, else the sense that puts most of the
        shell below the throat, as in every real tower)
    max_iterations : int, Gauss-Helmert iterations at most
    start : (7,) ndarray or None, parameters to start from (a fit of nearly the same points); None: the
        algebraic quadric fit (:func:`algebraic_start`)

    Returns
    -------
    Fit in the object frame; ``convergence.converged`` is False when ``max_iterations`` ran out.

    Raises
    ------
    ValueError for fewer than 8 points or points on no hyperboloid of one sheet.
    """
    X = np.asarray(X, float)
    cov = np.asarray(cov, float)
    if len(X) < 8:
        raise ValueError(f"{len(X)} points cannot determine a hyperboloid (7 parameters)")
    if start is None:
        centre, r, c, axis = algebraic_start(X)
    else:
        centre, r, c, axis = np.asarray(start[0:3], float), float(start[3]), float(start[4]), \
            axis_direction(start[5], start[6])
    R = _frame(axis)
    origin = centre
    Xi = (X - origin) @ R.T
    covi = fit_kernels.rotated_covariances(R, np.ascontiguousarray(cov))
    p, N, v_i, ss, convergence = gauss_helmert(Xi, covi, np.array([0.0, 0.0, 0.0, r, c, 0.0, 0.0]),
                                               max_iterations)
    redundancy = len(X) - 7
    sigma0 = float(np.sqrt(ss / redundancy)) if redundancy > 0 else float("nan")
    cov_i = np.linalg.inv(N) * sigma0 ** 2
    # back to the object frame: X0 = R' X0_i + origin, n = R' n_i, alpha and omega from n
    n_i = axis_direction(p[5], p[6])
    n_obj = R.T @ n_i
    if up is None:
        below = np.sign(np.mean((X - (R.T @ p[0:3] + origin)) @ n_obj))  # most of the shell below the throat
        up = np.array([0.0, 0.0, 1.0]) if abs(n_obj[2]) > 0.5 else -n_obj * below
    flip = float(np.sign(n_obj @ np.asarray(up, float))) or 1.0
    n_obj = flip * n_obj
    alpha, omega = angles_of_axis(n_obj)
    params = np.concatenate([R.T @ p[0:3] + origin, [abs(p[3]), abs(p[4]), alpha, omega]])
    J = np.zeros((7, 7))
    J[0:3, 0:3] = R.T
    J[3, 3] = np.sign(p[3])
    J[4, 4] = np.sign(p[4])
    # d(alpha, omega)_object / d(alpha, omega)_internal (smooth away from |D| = 1)
    J[5:7, 5:7] = numeric_jacobian(_angles_to_object(R, flip), p[5:7])
    return Fit(params=params, cov=J @ cov_i @ J.T, sigma0=sigma0, redundancy=redundancy, corrections=v_i @ R,
               sum_squares=ss, convergence=convergence)


def corrections(X: np.ndarray, cov: np.ndarray, params: np.ndarray, iterations: int = 20):
    """The correction vectors v of eq. 4.10 for fixed parameters.

    The smallest ``v' W v`` that puts ``X + v`` on the surface (``v = Sigma B' lambda``, iterated
    at the corrected point, each point until it moves less than :data:`CORRECTION_TOLERANCE`;
    :func:`pipeline.core.shell.fit_kernels.surface_corrections`).

    Parameters
    ----------
    X : (n, 3) ndarray, m
    cov : (n, 3, 3) ndarray, m^2
    params : (7,) ndarray, as :attr:`Fit.params`
    iterations : int, per point at most

    Returns
    -------
    v : (n, 3) ndarray, m
    convergence : Convergence, ``last_step`` the largest change of a corrected point (m) in its last
        iteration, ``iterations`` the most any point took
    """
    X = np.ascontiguousarray(X, float)
    v, used, last, converged = fit_kernels.surface_corrections(X, np.ascontiguousarray(cov, float),
                                                           np.asarray(params, float),
                                                           axis_derivatives(params)[0], CORRECTION_TOLERANCE,
                                                           iterations)
    criterion = f"largest change of a corrected point below {CORRECTION_TOLERANCE:g} m"
    return v, Convergence(converged, used, iterations, last, criterion)


def tower_coordinates(X: np.ndarray, params: np.ndarray):
    """Distance from the axis and height along it of every point.

    Parameters
    ----------
    X : (n, 3) ndarray, m
    params : (7,) ndarray, as :attr:`Fit.params`

    Returns
    -------
    rho : (n,) ndarray, m, from the axis
    z : (n,) ndarray, m, along the axis, 0 at the throat, positive towards the top
    """
    S = np.asarray(X, float) - params[0:3]
    n = axis_direction(params[5], params[6])
    z = S @ n
    rho = np.sqrt(np.maximum(np.einsum("ij,ij->i", S, S) - z * z, 0.0))
    return rho, z


def radius_at(z, r: float, c: float):
    """Radius ``r sqrt(1 + (z / c)^2)`` (m) of the hyperboloid at heights ``z`` (m) from the throat."""
    return r * np.sqrt(1.0 + (z / c) ** 2)


def meridian_slope(z, r: float, c: float):
    """The meridian's slope ``d rho / dz = r z / (c^2 sqrt(1 + (z / c)^2))`` (dimensionless) at heights ``z``
    (m) from the throat: the derivative of :func:`radius_at` (eq. 4.6)."""
    return r * z / (c * c * np.sqrt(1.0 + (z / c) ** 2))


def orthogonal_distance(rho: np.ndarray, z: np.ndarray, r: float, c: float, iterations: int = 30):
    """Signed shortest distance from meridian points to the hyperbola ``rho^2 / r^2 - z^2 / c^2 = 1``.

    Newton on the stationarity of the squared distance in the foot point's parameter t
    (``rho = r cosh t, z = c sinh t``), from ``t = asinh(z / c)``.

    Parameters
    ----------
    rho, z : (n,) ndarrays, m, as :func:`tower_coordinates`
    r, c : float, m
    iterations : int, Newton steps at most

    Returns
    -------
    d : (n,) ndarray, m, outward positive
    t : (n,) ndarray, the foot points' parameters
    convergence : Convergence, ``last_step`` the largest Newton step in t (dimensionless)
    """
    t = np.arcsinh(z / c)
    converged = False
    for it in range(1, iterations + 1):
        ch, sh = np.cosh(t), np.sinh(t)
        dr, dz = rho - r * ch, z - c * sh
        f = -dr * r * sh - dz * c * ch
        fp = (r * sh) ** 2 - dr * r * ch + (c * ch) ** 2 - dz * c * sh
        step = f / fp
        t = t - step
        if np.all(np.abs(step) < DISTANCE_TOLERANCE):
            converged = True
            break
    ch, sh = np.cosh(t), np.sinh(t)
    d = np.hypot(rho - r * ch, z - c * sh)
    outside = rho > radius_at(z, r, c)
    last = float(np.abs(step).max()) if len(t) else 0.0
    convergence = Convergence(converged, it, iterations, last,
                              f"every Newton step in t below {DISTANCE_TOLERANCE:g} (t dimensionless)")
    return np.where(outside, d, -d), t, convergence


def radial_deviation(rho: np.ndarray, z: np.ndarray, r: float, c: float) -> np.ndarray:
    """Horizontal (perpendicular to the axis) deviation (n,), m, from the surface at the point's
    height, outward positive; ``rho``, ``z`` (n,) m as :func:`tower_coordinates`."""
    return rho - radius_at(z, r, c)


def normal_deviation_sigma(X: np.ndarray, cov: np.ndarray, result: Fit) -> np.ndarray:
    """sigma of the normal deviation.

    The point's covariance along the surface normal plus the shape parameters' covariance through
    ``d = e / |grad e|`` (their correlation, which only lowers it for a point that took part in the
    fit, is left out: the figure is on the safe side).

    Parameters
    ----------
    X : (n, 3) ndarray, m
    cov : (n, 3, 3) ndarray, m^2
    result : Fit

    Returns
    -------
    (n,) ndarray, m
    """
    e, B, A = condition(np.asarray(X, float), result.params)
    g = np.linalg.norm(B, axis=1)
    normal = B / g[:, None]
    point_part = np.einsum("ni,nij,nj->n", normal, cov, normal)
    Ad = A / g[:, None]
    shape_part = np.einsum("ni,ij,nj->n", Ad, result.cov, Ad)
    return np.sqrt(point_part + shape_part)
