"""The blunder test of the block adjustments: data snooping in rounds (Baarda), its statistics and bookkeeping.

Per image point the statistic ``T = v^T R^-1 v / sigma0^2`` (``v`` whitened
residual, ``R = I - h`` its 2x2 redundancy matrix), chi-square with 2 degrees of
freedom, sigma0 estimated robustly from the median T (:func:`test_statistics`).
The rounds themselves (which observation to reject, re-admission) are driven by
:func:`pipeline.core.block.adjust_block`; the helpers they use are here.
"""

from __future__ import annotations

import numpy as np
import scipy.special

from . import dlt, geometry

CHI2_2_MEDIAN = 2.0 * np.log(2.0)


def test_statistics(sol):
    """Test statistic of every image point and the robust sigma0 used to scale it.

    ``T = v^T R^+ v`` with ``R = I - h`` the 2x2 redundancy matrix (whitened).
    Where R has rank 1 (a point seen twice: the residual along the epipolar line
    is not checked by anything), T has one degree of freedom; it is mapped to
    the chi-square(2) value of the same probability so that all observations
    share one critical value.  Returns T (equivalent chi-square 2), the robust
    sigma0 and the mask of observations that can be tested at all.
    """
    v = sol.terms.r
    R = np.eye(2) - sol.leverage
    # eigen-decomposition of the symmetric 2x2 blocks in closed form
    a, b, c = R[:, 0, 0], 0.5 * (R[:, 0, 1] + R[:, 1, 0]), R[:, 1, 1]
    mean, half = 0.5 * (a + c), np.sqrt(0.25 * (a - c) ** 2 + b * b)
    lam = np.stack([mean - half, mean + half], axis=1)
    theta = 0.5 * np.arctan2(2 * b, a - c)  # direction of the larger eigenvalue
    big = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    small = np.stack([-np.sin(theta), np.cos(theta)], axis=1)
    proj = np.stack([np.sum(small * v, 1), np.sum(big * v, 1)], axis=1)
    keep = lam > 1e-6
    T = np.sum(np.where(keep, proj ** 2 / np.where(keep, lam, 1.0), 0.0), axis=1)
    dof = keep.sum(axis=1)
    one = dof == 1
    if one.any():
        # same tail probability: P(chi2_1 > t) = erfc(sqrt(t/2)) = P(chi2_2 > T2) = exp(-T2/2), so
        # T2 = -2 ln erfc(sqrt(t/2)) = t - 2 ln erfcx(sqrt(t/2)), stable far into the tail
        t1 = np.maximum(T[one], 0.0)
        T[one] = t1 - 2.0 * np.log(scipy.special.erfcx(np.sqrt(0.5 * t1)))
    ok = dof > 0
    T[~ok] = 0.0
    robust_sigma0 = float(np.sqrt(np.median(T[ok]) / CHI2_2_MEDIAN)) if ok.any() else 1.0
    return T, robust_sigma0, ok


def critical_value(alpha: float) -> float:
    """Critical value of chi-square with 2 degrees of freedom: P(T > c) = exp(-c/2) = alpha."""
    return float(-2.0 * np.log(alpha))




def worst_per_point(stat: np.ndarray, point: np.ndarray) -> np.ndarray:
    """(n_obs,) True for the observation with the largest statistic of its point."""
    order = np.lexsort((-stat, point))
    first = np.r_[True, point[order][1:] != point[order][:-1]]
    worst = np.zeros(len(stat), bool)
    worst[order[first]] = True
    return worst


def readmit(block, sol, model, norm, active, rejected_round, point_map, sigma0, critical) -> np.ndarray:
    """Rejected observations whose residual at the final solution passes the test again.

    The statistic of an observation outside the adjustment is its whitened
    residual against its prediction (``v^T (I + h)^-1 v`` with ``h`` ignored: the
    image sigma dominates), scaled by the robust sigma0.

    Returns
    -------
    (n_obs,) bool, the observations to give back
    """
    out = np.flatnonzero(~active & (rejected_round > 0))
    back = np.zeros(len(active), bool)
    if not len(out):
        return back
    pj = point_map[block.obs.point_index[out]]
    have = pj >= 0
    if not have.any():
        return back
    sel = out[have]
    obs = block.obs
    c0 = norm.c0
    v = model.image_residuals(sol.params, sol.extra, obs.station_index[sel], sol.X[pj[have]], obs.xy[sel] / c0)
    L = dlt.whitening(obs.sigma[sel, 0] / c0, obs.sigma[sel, 1] / c0, obs.rho[sel])
    T = np.sum(np.einsum("nij,nj->ni", L, v) ** 2, axis=1) / sigma0 ** 2
    back[sel[T < critical]] = True
    return back


def drop_unintersectable(block, active, is_control, rejected_round, rnd, centres, X) -> np.ndarray:
    """A non-control point left with fewer than two rays, or rays that meet at less than
    :data:`pipeline.core.geometry.MIN_RAY_ANGLE`, cannot be intersected: reject it whole (in round ``rnd``).

    Returns the new ``active`` mask; ``rejected_round`` is updated in place.
    """
    s_idx, p_idx = block.obs.station_index, block.obs.point_index
    rays = np.bincount(p_idx[active], minlength=len(is_control))
    spread = geometry.ray_spread(X, centres, s_idx[active], p_idx[active], len(is_control))
    lonely = ((rays < 2) | (spread < geometry.MIN_RAY_ANGLE / 2)) & ~is_control
    hit = active & lonely[p_idx]
    rejected_round[hit] = rnd
    return active & ~hit
