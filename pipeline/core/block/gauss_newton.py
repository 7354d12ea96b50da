"""Iterated least-squares adjustment of a photogrammetric block: the Gauss-Newton driver and its precision.

The driver is model-agnostic: a *model* (:class:`pipeline.core.block.dlt.DLTModel` of
section 2, :class:`pipeline.core.block.selfcal.SelfCalibrationModel` of section 3)
linearises the observation equations and the per-station constraints;
:mod:`pipeline.core.block.normals` forms and solves the reduced normal equations
(eq. 2.11, 2.12; 3.6-3.8).  This module adds:

* **Convergence**, as a value (:class:`Convergence`).  Gauss-Newton with step
  halving if the weighted sum of squares grows; converged when the largest point
  correction is below ``tol`` (normalised units: object coordinates over their
  RMS spread) and the sum of squares changes by less than 1e-10 relative, or when
  a full step was below ``sqrt(tol)`` (the next, quadratically smaller one would
  be of the order of ``tol``).  Where convergence is linear (the self-calibration), also
  when the corrections still to come, bounded from the ratio of successive full steps
  (``dx rho / (1 - rho)``), are below ``tol``.  Reaching ``max_iterations`` first is *not*
  converged, and the solution says so.
* **Precision.** sigma0 from the weighted residuals and the redundancy
  (eq. 3.9), 3x3 covariances of all points, the covariance of the reduced
  parameters, the 2x2 leverage of every observation (:func:`precision`).

The datum (minimal constraints, inner constraints) is :mod:`pipeline.core.block.datum`;
the blunder test, :mod:`pipeline.core.block.blunders`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from . import normals
from ..convergence import Convergence
from .datum import Datum, datum_terms

log = logging.getLogger("pipeline.adjust")

CONVERGENCE_CRITERION = ("largest point correction below 1e-8 of the object's RMS spread (or a full step below "
                         "1e-4, after which the next is of the order of 1e-8; or, converging linearly, the "
                         "corrections still to come below 1e-8 by the ratio of successive steps) and the "
                         "weighted sum of squares steady to 1e-10")


# A factorisation formed a full step shorter than this (normalised units) from the solution serves its precision:
# the Jacobians differ by the step's relative size.  Measured on the triangulate benchmark's block (a last step of
# 4.5e-5): point sigmas within 4.3e-5 of those of a new factorisation, leverages 8.3e-5, the reduced covariance's
# diagonal 1.1e-4, against 9.4e-4, the relative standard deviation of sigma0 itself at that redundancy (571,026);
# so every adjustment that stops on a step below sqrt(tol) (the quadratic stop) saves one reduction
PRECISION_REUSE_STEP = 1e-4


@dataclass(frozen=True)
class Options:
    """Settings of one adjustment.

    ``quadratic_stop``: stop after a full step below ``sqrt(tol)``, trusting quadratic
    convergence for the next (the DLT block); False: take steps until one is below ``tol``, or
    until the steps still to come are, by the ratio of successive full steps (the
    self-calibration converges linearly). ``linear_rate``: that ratio as measured in an earlier
    adjustment of the same block (the previous round): the first steps of a round can fall
    faster than its tail (measured on a digital block: 3e-4, 2e-7, then 1e-8, 6e-10), so the
    larger of the two ratios is taken.
    """

    max_iterations: int = 30
    tol: float = 1e-8  # largest point correction, normalised units (0.4 um on a 40 m object)
    alpha: float = 0.001  # significance level of the blunder test, per image point
    max_rounds: int = 12
    quadratic_stop: bool = True
    linear_rate: float = 0.0  # a ratio of successive steps seen before on this block (0: none)


@dataclass(frozen=True)
class Iteration:
    """One Gauss-Newton step: the sum of squares after it, its largest point correction (normalised) and
    the step length taken (1, or less after halving)."""

    number: int
    sum_squares: float
    max_point_correction: float
    step: float


@dataclass
class Solution:
    """The result of :func:`adjust` in normalised units (:class:`pipeline.core.block.dlt.Normalisation`).

    ``C_reduced``, ``point_cov`` and ``leverage`` are filled in by :func:`precision`.
    """

    params: np.ndarray  # (m, p) station parameters
    X: np.ndarray  # (n_points, 3)
    extra: np.ndarray  # (g,) global parameters
    sigma0: float
    redundancy: int
    sum_squares: float
    iterations: list
    convergence: Convergence
    topo: normals.Topology
    terms: normals.Terms
    reduced: normals.Reduced
    C_reduced: np.ndarray | None = None
    point_cov: np.ndarray | None = None  # (n_points, 3, 3), scaled by sigma0^2
    leverage: np.ndarray | None = None  # (n_obs, 2, 2) whitened
    shape_cov: np.ndarray | None = None  # (n_points, 3, 3) freed of the similarity motions (datum.shape_covariance)
    shape_modes: np.ndarray | None = None  # (n_points, 3, k) the largest modes of that covariance (datum.shape_modes)
    datum_part: object | None = None  # what the datum and scale add to that covariance (datum.DatumPart)
    linear_rate: float = 0.0  # the ratio of the last two full steps (0: fewer than two)


def _linearise(model, params, X, extra, topo, datum_N, out=None):
    t = model.linearise(params, X, extra, topo, out=out)
    t.point_N = t.point_N + datum_N
    return t


def _line_search(model, params, X, extra, delta, topo, datum_N, ss, out=None):
    """Take the Gauss-Newton step, halved while the weighted sum of squares grows (at most 12 times); each
    trial linearises into ``out`` (image arrays nothing refers to), or new arrays."""
    d_params, d_X, d_extra = delta
    step = 1.0
    for _ in range(12):
        p_new, X_new, e_new = model.update(params, X, extra, step * d_params, step * d_X, step * d_extra)
        t_new = _linearise(model, p_new, X_new, e_new, topo, datum_N, out)
        ss_new = model.sum_squares(t_new)
        if ss_new <= ss * (1 + 1e-12) or step < 1e-3:
            break
        step *= 0.5
    return p_new, X_new, e_new, t_new, ss_new, step


def adjust(model, params, X, extra, topo: normals.Topology, datum: Datum, options: Options) -> Solution:
    """Iterate the linearised normal equations to convergence (eq. 2.11, 2.12).

    Parameters
    ----------
    model : the observation model (linearise, update, split, sum_squares, redundancy)
    params : (m, p) station parameters; X : (n_points, 3); extra : (g,) global parameters (normalised)
    topo : the block's observation layout; datum : free (minimal constraints added here) or control

    Returns
    -------
    Solution, with ``convergence.converged`` False when ``max_iterations`` was reached first.
    """
    iterations = []
    datum_N = np.zeros((topo.n_points, 3, 3))
    t = model.linearise(params, X, extra, topo)
    if datum.kind == "free":  # any positive weight makes a minimal constraint; this one is of the data's size
        diag = np.einsum("nai,nai->n", t.Jp, t.Jp, dtype=float)
        datum_N = datum_terms(datum, topo.n_points, float(np.median(diag)))
        t.point_N = t.point_N + datum_N
    ss = model.sum_squares(t)
    red = None
    converged = False
    previous_dx, rate = np.inf, 0.0
    # Two sets of image arrays take turns (the Jacobians are some 200 MB at 500,000 image points, and fresh
    # memory costs a page fault per 4 kB): the line search writes into the set of the linearisation before
    # the current one, which the factorisation just formed no longer refers to; the current one stays intact
    # for that factorisation (and for the precision, when it is reused at the end)
    spare = None
    for it in range(1, options.max_iterations + 1):
        red = normals.reduce_and_solve(topo, t)
        delta = model.split(red.x_reduced, red.x_points, topo)
        current = (t.r, t.Jr, t.Jp)
        params, X, extra, t, ss_new, step = _line_search(model, params, X, extra, delta, topo, datum_N, ss, spare)
        spare = current
        max_dx = float(np.abs(step * delta[1]).max()) if delta[1].size else 0.0
        change = abs(ss - ss_new) / max(ss, 1e-300)
        ss = ss_new
        iterations.append(Iteration(it, ss, max_dx, step))
        log.debug("iteration %d: sum of squares %.6g, max point correction %.3g, step %.3g", it, ss, max_dx,
                  step)
        if max_dx < options.tol and change < 1e-10:
            converged = True
            break
        if options.quadratic_stop and step == 1.0 and max_dx < np.sqrt(options.tol):
            # Gauss-Newton converges quadratically on these small-residual problems (measured: a full
            # step of 6e-5 is followed by one of 2e-8): after a step below sqrt(tol) the next would be
            # of the order of tol; no need to take it
            converged = True
            break
        if step == 1.0 and np.isfinite(previous_dx):
            rate = max_dx / max(previous_dx, 1e-300)
            bound_rate = max(rate, options.linear_rate)
            if bound_rate < 1.0 and max_dx * bound_rate / (1.0 - bound_rate) < options.tol and change < 1e-10:
                # linear convergence: the steps to come sum to at most dx rho / (1 - rho)
                converged = True
                break
        previous_dx = max_dx if step == 1.0 else np.inf
    if not (max_dx < PRECISION_REUSE_STEP and step == 1.0):
        red = normals.reduce_and_solve(topo, t)  # factorisation at the solution, for the precision
    # (else the last factorisation was formed a negligible step away: its precision is the solution's to
    # the step's relative size, PRECISION_REUSE_STEP at most)
    redundancy = model.redundancy(topo, datum)
    sigma0 = float(np.sqrt(ss / redundancy)) if redundancy > 0 else float("nan")
    convergence = Convergence(converged=converged, iterations=len(iterations), max_iterations=options.max_iterations,
                              last_step=max_dx, criterion=CONVERGENCE_CRITERION)
    return Solution(params=params, X=X, extra=extra, sigma0=sigma0, redundancy=redundancy, sum_squares=ss,
                    iterations=iterations, convergence=convergence, topo=topo, terms=t, reduced=red,
                    linear_rate=rate)


def precision(sol: Solution, points: bool = True) -> Solution:
    """Observation leverages and (with ``points``) point covariances scaled by sigma0^2."""
    C = normals.reduced_inverse(sol.reduced)
    cov, h = normals.point_covariances_and_leverage(sol.topo, sol.terms, sol.reduced, C, points)
    sol.C_reduced = C
    sol.point_cov = cov * sol.sigma0 ** 2 if points else None
    sol.leverage = h
    return sol


def point_covariances(sol: Solution) -> Solution:
    """The point covariances (scaled by sigma0^2) of a solution whose :func:`precision` left them out."""
    cov, _ = normals.point_covariances_and_leverage(sol.topo, sol.terms, sol.reduced, sol.C_reduced, points=True,
                                                    leverage=False)
    sol.point_cov = cov * sol.sigma0 ** 2
    return sol
