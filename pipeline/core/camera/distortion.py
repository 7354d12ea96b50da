"""Lens distortion, eq. 3.1: the one implementation.

The correction is *added to the measured* plate coordinate to give the
projective one (``docs/conventions.md``)::

    x + xbar (K1 r^2 + K2 r^4 + K3 r^6) + P1 (r^2 + 2 xbar^2) + 2 P2 xbar ybar = x_projective
    y + ybar (K1 r^2 + K2 r^4 + K3 r^6) + 2 P1 xbar ybar + P2 (r^2 + 2 ybar^2) = y_projective

with ``xbar = x - xp``, ``ybar = y - yp``, ``r^2 = xbar^2 + ybar^2``, in mm (K1 mm^-2,
K2 mm^-4, K3 mm^-6, P1 and P2 mm^-1) or in any other unit of length, the
coefficients scaled to match (:func:`term_scales`).
"""

from __future__ import annotations

import numpy as np

TERMS = ("K1", "K2", "K3", "P1", "P2")


def term_scales(c0: float) -> np.ndarray:
    """(5,) factors from the mm-based coefficients to image coordinates in units of ``c0`` mm."""
    return np.array([c0 ** 2, c0 ** 4, c0 ** 6, c0, c0])


def coefficient_array(coefficients: dict, n: int | None = None) -> np.ndarray:
    """(5,) K1..P2 from a mapping (missing terms 0), or (n, 5) repeated."""
    coef = np.array([float(coefficients.get(t, 0.0)) for t in TERMS])
    return coef if n is None else np.tile(coef, (n, 1))


def correction_and_derivatives(xy: np.ndarray, xp, yp, coef: np.ndarray):
    """The correction of eq. 3.1 at measured coordinates and its partial derivatives.

    Parameters
    ----------
    xy : (n, 2) ndarray, measured plate coordinates
    xp, yp : float or (n,) ndarray, principal point of each observation
    coef : (n, 5) ndarray, K1, K2, K3, P1, P2 of each observation (same length unit as xy)

    Returns
    -------
    d : (n, 2) correction (dx, dy)
    d_pp : (n, 2, 2) its derivatives by (xp, yp)
    d_coef : (n, 2, 5) its derivatives by K1..P2
    """
    d, d_pp = correction_and_principal_point_derivatives(xy, xp, yp, coef)
    return d, d_pp, coefficient_derivatives(xy, xp, yp)


def correction_and_principal_point_derivatives(xy: np.ndarray, xp, yp, coef: np.ndarray):
    """The correction of eq. 3.1 and its (n, 2, 2) derivatives by (xp, yp), which are minus those by (x, y)
    (arguments as :func:`correction_and_derivatives`)."""
    xb, yb = xy[:, 0] - xp, xy[:, 1] - yp
    k1, k2, k3, p1, p2 = coef.T
    r2 = xb * xb + yb * yb
    radial = r2 * (k1 + r2 * (k2 + r2 * k3))
    slope = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d radial / d r2
    n = len(xy)
    d = np.empty((n, 2))
    d[:, 0] = xb * radial + p1 * (r2 + 2 * xb * xb) + 2 * p2 * xb * yb
    d[:, 1] = yb * radial + 2 * p1 * xb * yb + p2 * (r2 + 2 * yb * yb)
    cross = 2 * xb * yb * slope + 2 * p1 * yb + 2 * p2 * xb
    d_pp = np.empty((n, 2, 2))  # d/dxp = -d/dxbar
    d_pp[:, 0, 0] = -(radial + 2 * xb * xb * slope + 6 * p1 * xb + 2 * p2 * yb)
    d_pp[:, 0, 1] = -cross
    d_pp[:, 1, 0] = -cross
    d_pp[:, 1, 1] = -(radial + 2 * yb * yb * slope + 2 * p1 * xb + 6 * p2 * yb)
    return d, d_pp


def coefficient_derivatives(xy: np.ndarray, xp, yp) -> np.ndarray:
    """(n, 2, 5) derivatives of the correction of eq. 3.1 by K1..P2 (it is linear in them)."""
    xb, yb = xy[:, 0] - xp, xy[:, 1] - yp
    r2 = xb * xb + yb * yb
    r4 = r2 * r2
    d_coef = np.empty((len(xy), 2, 5))
    xr2, yr2 = xb * r2, yb * r2
    d_coef[:, 0, 0], d_coef[:, 0, 1], d_coef[:, 0, 2] = xr2, xr2 * r2, xr2 * r4
    d_coef[:, 1, 0], d_coef[:, 1, 1], d_coef[:, 1, 2] = yr2, yr2 * r2, yr2 * r4
    d_coef[:, 0, 3] = r2 + 2 * xb * xb
    d_coef[:, 0, 4] = 2 * xb * yb
    d_coef[:, 1, 3] = d_coef[:, 0, 4]
    d_coef[:, 1, 4] = r2 + 2 * yb * yb
    return d_coef


def correction(x, y, xp, yp, coefficients: dict) -> np.ndarray:
    """The correction of eq. 3.1 added to measured plate coordinates.

    Parameters
    ----------
    x, y : (n,) ndarray, measured plate coordinates, mm
    xp, yp : float or (n,) ndarray, mm
    coefficients : mapping with K1, K2, K3 (mm^-2, mm^-4, mm^-6), P1, P2 (mm^-1); missing terms are 0

    Returns
    -------
    (n, 2) ndarray: (dx, dy) in mm
    """
    x = np.asarray(x, float)
    xy = np.column_stack([x, np.asarray(y, float)])
    d, _, _ = correction_and_derivatives(xy, xp, yp, coefficient_array(coefficients, len(x)))
    return d


def distort(ideal: np.ndarray, xp, yp, coefficients: dict, iterations: int = 20) -> np.ndarray:
    """Measured plate coordinates whose eq. 3.1 correction gives ``ideal``.

    Solves ``x + dx(x) = ideal`` by fixed-point iteration (the correction is a
    few tens of micrometres, so a handful of iterations reach 1e-12 mm).

    Parameters
    ----------
    ideal : (n, 2) ndarray, projective plate coordinates, mm
    """
    ideal = np.asarray(ideal, float)
    measured = ideal.copy()
    for _ in range(iterations):
        measured = ideal - correction(measured[:, 0], measured[:, 1], xp, yp, coefficients)
    return measured
