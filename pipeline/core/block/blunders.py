"""The blunder test of the block adjustments: statistics, variance components, localisation, model misfit.

**Statistic.** Per image point the quadratic form ``q = v^T R^+ v`` of its whitened
residual ``v`` in the pseudo-inverse of its 2x2 redundancy matrix ``R = I - h``
(Baarda's w-test for two coordinates), chi-square with ``dof`` = rank(R) degrees of
freedom (2, or 1 for a point seen twice: the residual along the epipolar line is
checked by nothing) when the a-priori sigmas are right.

**Scale: variance components per station.** Images differ in precision (focus,
exposure, target size), so one sigma0 for the block is too small for some images and
too large for others; a test scaled by it cuts into the tails of the poorer images.
Each station gets its own variance factor, a robust Helmert estimate
``s_k^2 = sum q / sum dof`` over its observations, trimmed at the chi-square quantile
``1 - TRIM_ALPHA`` of the current estimate and corrected for the trimming
(:func:`variance_factors`).  The statistic tested is ``q / s_k^2``, mapped to the
chi-square(2) value of the same tail probability so that one critical value serves
(:func:`equivalent_chi2_2`).

**Localisation.** For a target whose worst observation fails, each of its rays is
left out in turn, the target intersected again from the others with the orientations
held, and the rest tested (:func:`localise`): the observation whose removal leaves the
rest consistent is the gross error.  Where no choice can be made (two rays; or two
alternatives both leave a consistent rest) the target's observations are all taken
out and the target is listed as not determinable, with the reason.

**Model misfit.** A systematic misfit (residuals growing towards the image edge, or a
share of failing observations far beyond alpha, most of them not gross) is not a set of blunders:
:func:`misfit` says so after the first round, and the rounds then stop after the
second, rejecting only what is gross beyond the largest statistic expected in the
block (:func:`gross_level`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.special

from . import dlt
from ..camera import geometry

CHI2_2_MEDIAN = 2.0 * np.log(2.0)
TRIM_ALPHA = 1e-4  # the variance factors leave out observations beyond this tail probability
MIN_GROUP_DOF = 20  # a station with fewer degrees of freedom takes the block's factor
MISFIT_EDGE_RATIO = 2.0  # median q/dof at the image edge over its median near the centre
MISFIT_SHARE_FACTOR = 10.0  # round 1: a share of failing observations this many times alpha ...
MISFIT_GROSS_SHARE = 0.5  # ... of which fewer than this part is gross (beyond the largest expected in the block)
EDGE_BANDS = (0.4, 0.75)  # fractions of each camera's largest image radius: inner below, edge above
CORNER_BAND = 0.9  # ... and the corners above this: a lens's distortion grows with r^3 and shows there first
MIN_BAND = 30  # observations in each band for the edge ratio to be assessed
MIN_CORNER_BAND = 300  # observations in the corners (the median of 300 chi-square(2) values: 10 % sd)


@dataclass(frozen=True)
class TestStatistics:
    """The test of every observation of one adjustment.

    q : (n,) quadratic forms (a-priori units); dof : (n,) their degrees of freedom (0: not testable)
    scale : (n,) the variance factor of each observation's station; factors : (m,) per station
    stat : (n,) equivalent chi-square(2) of ``q / scale``
    redundancy_min : (n,) the smaller eigenvalue of each observation's redundancy matrix R (0 to 1): a
        gross error in that direction shows in the residual by this part only (internal reliability)
    """

    q: np.ndarray
    dof: np.ndarray
    scale: np.ndarray
    factors: np.ndarray
    stat: np.ndarray
    redundancy_min: np.ndarray

    @property
    def w(self) -> np.ndarray:
        """(n,) the normalised residual: sqrt of the equivalent chi-square(2) statistic."""
        return np.sqrt(np.maximum(self.stat, 0.0))


def quadratic_forms(sol):
    """``q = v^T R^+ v`` and its degrees of freedom for every observation of a solution (with leverages).

    Returns
    -------
    q : (n,) ndarray; dof : (n,) int ndarray (eigenvalues of R below 1e-6 are not counted);
    lam_min : (n,) the smaller eigenvalue of R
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
    q = np.sum(np.where(keep, proj ** 2 / np.where(keep, lam, 1.0), 0.0), axis=1)
    return q, keep.sum(axis=1), np.clip(lam[:, 0], 0.0, 1.0)


def equivalent_chi2_2(q: np.ndarray, dof: np.ndarray) -> np.ndarray:
    """The chi-square(2) value with the tail probability of ``q`` under chi-square(``dof``); 0 where dof is 0.

    ``P(chi2_1 > t) = erfc(sqrt(t/2)) = P(chi2_2 > T) = exp(-T/2)``, so ``T = t - 2 ln erfcx(sqrt(t/2))``,
    stable far into the tail.
    """
    q = np.maximum(np.asarray(q, float), 0.0)
    out = np.where(dof == 2, q, 0.0)
    one = dof == 1
    if one.any():
        out[one] = q[one] - 2.0 * np.log(scipy.special.erfcx(np.sqrt(0.5 * q[one])))
    return out


def _chi2_trim_levels(alpha: float) -> tuple[dict, dict]:
    """The chi-square(1) and (2) quantiles ``c_d`` of upper tail ``alpha`` and ``F_{d+2}(c_d) / F_d(c_d)``
    (scipy.special's chi-square functions: scipy.stats costs half a second to import in every stage)."""
    c = {d: float(scipy.special.chdtri(d, alpha)) for d in (1, 2)}
    return c, {d: float(scipy.special.chdtr(d + 2, c[d]) / scipy.special.chdtr(d, c[d])) for d in (1, 2)}


_TRIM_LEVELS = _chi2_trim_levels(TRIM_ALPHA)


def _trimmed_factor(q: np.ndarray, dof: np.ndarray, s2: float, iterations: int = 8) -> float:
    """Robust Helmert variance factor of one group: trimmed at the 1 - TRIM_ALPHA quantile, corrected.

    For chi-square(d) truncated at c, ``E[q 1{q < c}] = d F_{d+2}(c)``: the kept sum over the kept
    ``d F_{d+2}(c) / F_d(c)`` estimates the factor without bias when the observations are normal.
    """
    c, corr = _TRIM_LEVELS
    limit = np.where(dof == 1, c[1], c[2])
    weight = np.where(dof == 1, corr[1], corr[2]) * dof
    for _ in range(iterations):
        keep = q < limit * s2
        if not keep.any():
            break
        new = float(np.sum(q[keep]) / np.sum(weight[keep]))
        if abs(new - s2) <= 1e-6 * s2:
            s2 = new
            break
        s2 = new
    return s2


def variance_factors(q: np.ndarray, dof: np.ndarray, group: np.ndarray, n_groups: int) -> np.ndarray:
    """(n_groups,) robust Helmert variance factors (s^2, a-priori units) of groups of observations.

    Start: the block's median-based factor; then, per group, the trimmed estimate of
    :func:`_trimmed_factor`.  A group with fewer than :data:`MIN_GROUP_DOF` degrees of freedom takes the
    block's trimmed factor.
    """
    ok = dof > 0
    start = float(np.median(equivalent_chi2_2(q[ok], dof[ok])) / CHI2_2_MEDIAN) if ok.any() else 1.0
    block = _trimmed_factor(q[ok], dof[ok], max(start, 1e-300))
    factors = np.full(n_groups, block)
    order = np.argsort(group[ok], kind="stable")
    g, qs, ds = group[ok][order], q[ok][order], dof[ok][order]
    bounds = np.searchsorted(g, np.arange(n_groups + 1))
    for k in range(n_groups):
        lo, hi = bounds[k], bounds[k + 1]
        if ds[lo:hi].sum() >= MIN_GROUP_DOF:
            factors[k] = _trimmed_factor(qs[lo:hi], ds[lo:hi], block)
    return factors


def statistics(sol, station: np.ndarray, n_stations: int) -> TestStatistics:
    """The test of every observation of an adjusted round, scaled by its station's variance factor."""
    q, dof, lam_min = quadratic_forms(sol)
    factors = variance_factors(q, dof, station, n_stations)
    scale = factors[station]
    return TestStatistics(q=q, dof=dof, scale=scale, factors=factors, stat=equivalent_chi2_2(q / scale, dof),
                          redundancy_min=lam_min)


def critical_value(alpha: float) -> float:
    """Critical value of chi-square with 2 degrees of freedom: P(T > c) = exp(-c/2) = alpha."""
    return float(-2.0 * np.log(alpha))


def gross_level(alpha: float, n: int) -> float:
    """The chi-square(2) level the largest of ``n`` statistics exceeds with probability alpha (Bonferroni)."""
    return critical_value(alpha / max(n, 1))


def misfit(ts: TestStatistics, radius: np.ndarray, camera: np.ndarray, alpha: float) -> dict | None:
    """A systematic misfit of round 1, or None.

    Parameters
    ----------
    ts : the round's test; radius : (n,) image radius of every observation from the principal point (mm)
    camera : (n,) camera index of every observation; alpha : the test's significance level

    Returns
    -------
    None, or a dict with ``edge_ratio`` (median q/dof/s^2 near the image edge, or in its corners where
    they hold enough observations, whichever is larger, over near the centre; None where not assessed),
    ``share`` (share of observations beyond the critical value), ``gross_share`` (the part of those
    beyond :func:`gross_level`) and ``reason``.  Blunders are few and gross; a share of failures far
    above alpha of which most are not gross is a misfit (or residuals that are not normal at the stated
    sigmas), and so are residuals growing towards the image edge.
    """
    ok = ts.dof > 0
    fail = ts.stat[ok] > critical_value(alpha)
    gross = ts.stat[ok] > gross_level(alpha, int(ok.sum()))
    share = float(np.mean(fail)) if ok.any() else 0.0
    gross_share = float(gross.sum() / max(fail.sum(), 1))
    largest = np.zeros(len(radius))
    for cam in np.unique(camera):
        rows = camera == cam
        largest[rows] = radius[rows].max()
    frac = radius / np.maximum(largest, 1e-300)
    norm_q = np.where(ok, ts.q / np.maximum(ts.dof, 1) / ts.scale, np.nan)
    inner, edge = ok & (frac < EDGE_BANDS[0]), ok & (frac > EDGE_BANDS[1])
    corner = ok & (frac > CORNER_BAND)
    ratio = None
    if inner.sum() >= MIN_BAND and edge.sum() >= MIN_BAND:
        centre = max(np.median(norm_q[inner]), 1e-300)
        ratio = float(np.median(norm_q[edge]) / centre)
        if corner.sum() >= MIN_CORNER_BAND:
            ratio = max(ratio, float(np.median(norm_q[corner]) / centre))
    reasons = []
    if ratio is not None and ratio > MISFIT_EDGE_RATIO:
        reasons.append(f"residuals near the image edge {ratio:.1f} times those near the centre")
    if share > MISFIT_SHARE_FACTOR * alpha and gross_share < MISFIT_GROSS_SHARE:
        reasons.append(f"{100 * share:.1f} % of the observations fail the test at alpha {alpha:g}, only "
                       f"{100 * gross_share:.0f} % of those grossly: the residuals are not normal at the stated "
                       "sigmas")
    if not reasons:
        return None
    return {"edge_ratio": ratio, "share": share, "gross_share": gross_share, "reason": "; ".join(reasons)}


def worst_per_point(stat: np.ndarray, point: np.ndarray) -> np.ndarray:
    """(n_obs,) True for the observation with the largest statistic of its point."""
    order = np.lexsort((-stat, point))
    first = np.r_[True, point[order][1:] != point[order][:-1]]
    worst = np.zeros(len(stat), bool)
    worst[order[first]] = True
    return worst


def readmit(block, sol, model, norm, active, rejected_round, point_map, factors, critical) -> np.ndarray:
    """Rejected observations whose residual at the final solution passes the test again.

    The statistic of an observation outside the adjustment is its whitened residual against its
    prediction (``v^T (I + h)^-1 v`` with ``h`` ignored: the image sigma dominates), chi-square(2),
    scaled by its station's variance factor.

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
    T = prediction_statistic(block, sol, model, norm, sel, sol.X[pj[have]]) / factors[block.obs.station_index[sel]]
    back[sel[T < critical]] = True
    return back


def prediction_statistic(block, sol, model, norm, rows: np.ndarray, X: np.ndarray) -> np.ndarray:
    """(k,) whitened squared residual (a-priori units) of observations ``rows`` against points ``X``."""
    obs = block.obs
    c0 = norm.c0
    v = model.image_residuals(sol.params, sol.extra, obs.station_index[rows], X, obs.xy[rows] / c0)
    L = dlt.whitening(obs.sigma[rows, 0] / c0, obs.sigma[rows, 1] / c0, obs.rho[rows])
    return np.sum(np.einsum("nij,nj->ni", L, v) ** 2, axis=1)


def drop_unintersectable(block, active, is_control, rejected_round, rnd, centres, X) -> np.ndarray:
    """A non-control point left with fewer than two rays, or rays that meet at less than
    :data:`pipeline.core.camera.geometry.MIN_RAY_ANGLE`, cannot be intersected: reject it whole (in round ``rnd``).

    Returns the new ``active`` mask; ``rejected_round`` is updated in place.
    """
    s_idx, p_idx = block.obs.station_index, block.obs.point_index
    rays = np.bincount(p_idx[active], minlength=len(is_control))
    spread = geometry.ray_spread(X, centres, s_idx[active], p_idx[active], len(is_control))
    lonely = ((rays < 2) | (spread < geometry.MIN_RAY_ANGLE / 2)) & ~is_control
    hit = active & lonely[p_idx]
    rejected_round[hit] = rnd
    return active & ~hit
