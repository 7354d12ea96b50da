"""Do the measured distances and the control points agree with the images?  Checked before the adjustment
(on the initial values) and in its first round, so that a contradiction is named with its values instead
of bending the block or breaking its normal equations.

* :func:`check_distances`: every distance's end points intersected from their rays alone, the ratios of
  measured to intersected lengths compared (they agree where the distances agree; their common value is
  the scale).
* :func:`check_control`: the control points' given coordinates against the image block's points by a
  similarity (seven parameters: the free block has its own datum and scale), each point judged by the
  similarity of the others where there are four or more.

Both raise a :class:`PipelineError` naming the file, the value and what the images say instead; the
stages judge the adjusted distances and control points in their sigmas at the end
(:mod:`pipeline.io.blocks`).
"""

from __future__ import annotations

import numpy as np
import scipy.special

from ...errors import PipelineError
from ..camera import geometry
from .intersection import intersect, intersection_sigma

# before the adjustment a control point contradicts the others only when it is this share of the control's
# extent off: the initial values carry the lens's uncorrected distortion (up to about 1 % of the block)
CONTROL_SHARE = 0.02


def check_distances(block, a_mm: np.ndarray, level: float, share: float):
    """Two measured distances that the images say cannot both be right: a PipelineError naming them.

    A distance is named when its ratio differs from the median of the others' by more than ``level`` (a
    chi-square(1) value) in the sigmas of the distance and of the intersection, and by a factor of more than
    ``1 + share`` either way; the largest such misfit is named, with the length the others' scale gives it.

    Parameters
    ----------
    a_mm : (m, 11) DLT parameters, mm / m (initial or adjusted)
    """
    if len(block.distance) < 2:
        return
    ends = np.unique(block.distance_ends)
    X = intersect(block, a_mm, ends)
    ia, ib = block.distance_ends[:, 0], block.distance_ends[:, 1]
    image = np.linalg.norm(X[ia] - X[ib], axis=1)
    ok = np.isfinite(image) & (image > 0)
    if ok.sum() < 2:
        return
    ratio = np.where(ok, block.distance / np.where(ok, image, 1.0), np.nan)
    # each distance against the scale of the others (with two, each against the other)
    others = np.array([np.nanmedian(np.delete(ratio, k)) if np.isfinite(np.delete(ratio, k)).any() else np.nan
                       for k in range(len(ratio))])
    sigma = np.hypot(block.distance_sigma,
                     np.sqrt(2.0) * intersection_sigma(block, a_mm, X, ends)[[ia, ib]].max(0) * others)
    off = block.distance - others * image
    apart = np.abs(np.log(np.where(ok, ratio / others, 1.0)))  # the distance and the others' scale, apart
    bad = np.flatnonzero(ok & np.isfinite(off) & ((off / sigma) ** 2 > level) & (apart > np.log1p(share)))
    if not len(bad):
        return
    k = int(bad[np.argmax(apart[bad])])
    names = [f"{block.point_ids[e[0]]}-{block.point_ids[e[1]]} {d:g} m" for e, d in zip(block.distance_ends,
                                                                                       block.distance)]
    listed = "; ".join(n for j, n in enumerate(names) if j != k)
    if len(names) == 2:  # which of two is wrong cannot be told: both are named as equals
        what = f"the distances {names[k]} (+- {block.distance_sigma[k]:g}) and {listed} contradict each other"
    else:
        what = f"the distance {names[k]} (+- {block.distance_sigma[k]:g}) contradicts the others ({listed})"
    raise PipelineError(f"{what}: with the scale of the other{'s' if len(names) > 2 else ''} the images make it "
                        f"{others[k] * image[k]:.4g} m ({off[k] / sigma[k]:+.0f} sigma); check the distances",
                        file="distances.csv", column="distance", value=float(block.distance[k]))


def check_control(block, X: np.ndarray):
    """The control points' given coordinates fit the image block's (``X``, any datum and scale), or a
    PipelineError naming the point that does not, with how far it is off.

    A point is off when, after the similarity of the others (of all, with three), it misses its given
    position by more than :data:`CONTROL_SHARE` of the control's extent and by more than ten times its
    sigma.
    """
    ci = block.control_index
    known = np.all(np.isfinite(X[ci]), axis=1)
    if known.sum() < 3:
        return
    ci, given, sigma = ci[known], block.control_X[known], block.control_sigma[known]
    image = X[ci]
    extent = float(np.sqrt(np.mean(np.sum((given - given.mean(0)) ** 2, axis=1))))
    miss = _similarity_misses(image, given, leave_out=len(ci) >= 4)
    limit = np.maximum(CONTROL_SHARE * extent, 10.0 * np.linalg.norm(sigma, axis=1))
    if np.all(miss <= limit):
        return
    names = [str(block.point_ids[j]) for j in ci]
    if len(ci) >= 4:
        k = int(np.argmax(miss / limit))
        rest = np.delete(np.arange(len(ci)), k)
        spread = _similarity_misses(image[rest], given[rest], leave_out=False).max()
        if spread <= CONTROL_SHARE * extent:
            raise PipelineError(
                f"control point {names[k]} does not fit the images: {miss[k]:.3g} m from where the other "
                f"{len(rest)} control points and the images put it (they agree within {spread:.2g} m); check "
                "its coordinates", file="control.csv", column="point", value=names[k])
    listed = ", ".join(f"{n} {m:.3g} m" for n, m in zip(names, miss))
    raise PipelineError(f"the control points do not fit the images: after a similarity they miss by {listed} "
                        f"(extent {extent:.3g} m); check their coordinates", file="control.csv")


def check_control_fit(block, X_adjusted: np.ndarray, X_initial: np.ndarray, alpha: float,
                      bend_share: float | None = None):
    """Round 1: the control points after the first adjustment lie within their sigmas of their given
    coordinates; else a PipelineError listing how far each is off, and which one the images alone (the
    initial values, by the similarity of the others) put furthest from its given place.

    Run before the blunder test acts: a control point with sigmas smaller than the block's own precision
    bends the block towards it and its rays take the blame, to be rejected until the point no longer holds
    the block.  The test statistic is sum((v / sigma)^2) over X, Y, Z, against chi-square(3) at alpha over
    the number of control points: its expectation is below 3 (a control point's redundancy is below one), so
    the test is conservative.

    Parameters
    ----------
    X_adjusted, X_initial : (n_points, 3) the block's points after round 1 and before it (any datum), m
    bend_share : with a misfit of the model in round 1 (a lens not yet calibrated bends the block), a point
        off by less than this share of the control's extent (RMS distance from its centroid) is not a
        contradiction; None: the sigmas alone judge
    """
    ci = block.control_index
    if not len(ci):
        return
    v = X_adjusted[ci] - block.control_X
    stat = np.sum((v / block.control_sigma) ** 2, axis=1)
    ok = np.isfinite(stat)
    failing = ok & (stat > scipy.special.chdtri(3, alpha / len(ci)))
    if bend_share is not None:
        given = block.control_X
        extent = float(np.sqrt(np.mean(np.sum((given - given.mean(0)) ** 2, axis=1))))
        failing &= np.linalg.norm(v, axis=1) > bend_share * extent
    if not failing.any():
        return
    names = [str(block.point_ids[j]) for j in ci]
    off = np.linalg.norm(v, axis=1)
    listed = ", ".join(f"{n} {m:.3g} m" for n, m in zip(names, off) if np.isfinite(m))
    hint = ""
    known = np.all(np.isfinite(X_initial[ci]), axis=1)
    if known.sum() >= 4:
        miss = _similarity_misses(X_initial[ci[known]], block.control_X[known], leave_out=True)
        k = int(np.argmax(miss))
        hint = (f"; the images alone put {np.array(names)[known][k]} {miss[k]:.3g} m from where the other control "
                "points do")
    raise PipelineError(f"the control points do not fit the images: the first adjustment leaves them {listed} off "
                        f"their given coordinates, beyond their sigmas (largest {np.abs(block.control_sigma).max():g} "
                        f"m){hint}; check control.csv", file="control.csv")


def _similarity_misses(image: np.ndarray, given: np.ndarray, leave_out: bool) -> np.ndarray:
    """(n,) distance of each given point from the image point moved by the similarity of all points, or
    (``leave_out``) of the others."""
    def misses(use, test):
        s, R, t = geometry.similarity(image[use], given[use], with_scale=True)
        return np.linalg.norm(s * image[test] @ R.T + t - given[test], axis=1)

    n = len(image)
    if not leave_out:
        return misses(np.arange(n), np.arange(n))
    return np.array([misses(np.delete(np.arange(n), k), [k])[0] for k in range(n)])
