"""The precision of what the fit derives (section 4), with the errors the targets share.

Every quantity of the fit stage is a function of the targets' coordinates X and of the fitted
parameters p (eq. 4.9), and p itself follows the targets through the Gauss-Helmert gain (eq. 4.12,
4.13).  Linearised, each per-target quantity is ``dy_j = b_j . e_j + a_j . dp``
(:class:`pipeline.core.shell.correlated.LinearField`), and its variance, or that of any linear combination
of them, is propagated with the targets' whole covariance (:mod:`pipeline.core.shell.correlated`): their own
3x3 blocks, the block's shape modes, its datum and its scale.  So the scale of a block that rests on
two distances shows in the throat radius and in every design deviation, and a pattern of the network
that moves a dozen neighbouring targets together is not taken for a zone.

The fields:

* :func:`best_fit_field`: the deviation from the fitted surface, ``d = e / |grad e|`` (eq. 4.6): ``b``
  the surface normal, ``a = A / |grad e|``;
* :func:`radial_field`: the horizontal (perpendicular to the axis) deviation from the fitted surface;
* :func:`design_field`: the deviation from the design meridian placed on the fitted throat and axis
  (only X0 and the axis enter through p: the design's radii are given).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse

from . import hyperboloid as hb
from .correlated import Gain, LinearField, Propagation, TargetCovariance, gain, gauss_helmert_gain
from .design import design_radius


def fit_gain(X: np.ndarray, blocks: np.ndarray, fit: hb.Fit, used: np.ndarray, sigma: TargetCovariance) -> Gain:
    """How the fitted parameters follow every target's error, and their covariance with the shared errors.

    Parameters
    ----------
    X : (n, 3) ndarray, m; blocks : (n, 3, 3) ndarray, m^2, the covariances the fit weighted the targets by
    fit : the fit of the ``used`` targets; sigma : the targets' whole covariance

    Returns
    -------
    :class:`pipeline.core.shell.correlated.Gain` over the seven parameters (object frame, :data:`hb.PARAMETERS`)
    """
    _, B, A = hb.condition(np.asarray(X, float), fit.params)
    N_inv = fit.cov / fit.sigma0 ** 2 if fit.sigma0 > 0 else fit.cov
    return gain(*gauss_helmert_gain(A, B, blocks, N_inv, np.asarray(used, bool)), sigma)


def best_fit_field(X: np.ndarray, params: np.ndarray) -> LinearField:
    """The deviation from the fitted surface, linearised (``d = e / |grad e|``, eq. 4.6, 4.9)."""
    _, B, A = hb.condition(np.asarray(X, float), params)
    g = np.linalg.norm(B, axis=1)[:, None]
    return LinearField(b=B / g, a=A / g)


def _axis_terms(X: np.ndarray, params: np.ndarray):
    S = np.asarray(X, float) - params[0:3]
    n, dn_da, dn_do = hb.axis_derivatives(params)
    z = S @ n
    radial = S - z[:, None] * n
    rho = np.linalg.norm(radial, axis=1)
    u = radial / np.where(rho > 0, rho, 1.0)[:, None]
    return S, n, dn_da, dn_do, z, rho, u


def _placed_field(X: np.ndarray, params: np.ndarray, slope: np.ndarray, d_rho_dr: np.ndarray,
                  d_rho_dc: np.ndarray) -> LinearField:
    """``dy = (d rho - s d z) / sqrt(1 + s^2)`` of a surface of revolution placed on the fitted throat and axis
    with meridian slope ``s`` at each target, radius derivatives by r and c given (zero for the design)."""
    S, n, dn_da, dn_do, z, rho, u = _axis_terms(X, params)
    norm = np.sqrt(1.0 + slope ** 2)[:, None]
    b = (u - slope[:, None] * n) / norm
    a = np.zeros((len(S), 7))
    a[:, 0:3] = -b
    for k, dn in ((5, dn_da), (6, dn_do)):
        dz = S @ dn  # d z / d angle; d rho / d angle = -z dz / rho
        a[:, k] = (-(z / np.where(rho > 0, rho, 1.0)) - slope) * dz / norm[:, 0]
    a[:, 3] = -d_rho_dr / norm[:, 0]
    a[:, 4] = -d_rho_dc / norm[:, 0]
    return LinearField(b=b, a=a)


def radial_field(X: np.ndarray, params: np.ndarray) -> LinearField:
    """The horizontal deviation ``rho - R(z)`` from the fitted surface, linearised (``R = r sqrt(1 + z^2/c^2)``)."""
    _, z = hb.tower_coordinates(X, params)
    r, c = float(params[3]), float(params[4])
    R = hb.radius_at(z, r, c)
    field = _placed_field(X, params, r * r * z / (c * c * R), R / r, -r * r * z * z / (c ** 3 * R))
    scale = np.sqrt(1.0 + (r * r * z / (c * c * R)) ** 2)[:, None]  # undo the normal's 1 / sqrt(1 + s^2)
    return LinearField(b=field.b * scale, a=field.a * scale)


def design_field(X: np.ndarray, params: np.ndarray, design, table_heights=None, table_radii=None) -> LinearField | None:
    """The deviation from the design placed on the fitted throat centre and axis, along the design's normal
    (as :func:`pipeline.core.shell.fit.design_deviations`), linearised; None without a design shape."""
    _, z = hb.tower_coordinates(X, params)
    R, slope = design_radius(design, z, table_heights, table_radii)
    if R is None:
        return None
    zero = np.zeros(len(z))
    return _placed_field(X, params, slope, zero, zero)


def mean_sigma(propagation: Propagation, rows: np.ndarray) -> float:
    """Sigma (m) of the mean of a propagated field over ``rows`` (bool or indices): the part the targets share."""
    rows = np.flatnonzero(rows) if np.asarray(rows).dtype == bool else np.asarray(rows)
    W = scipy.sparse.csr_matrix((np.full(len(rows), 1.0 / max(len(rows), 1)), (np.zeros(len(rows), int), rows)),
                                shape=(1, len(propagation.bob)))
    return float(np.sqrt(propagation.variances(W)[0]))
