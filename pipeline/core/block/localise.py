"""Locating the gross error of a target before rejecting anything (issue: a good ray rejected, the blunder kept).

A target whose worst observation fails the test (:mod:`pipeline.core.block.blunders`) is
examined ray by ray: each of its ``n`` rays is left out in turn, the target is
intersected again from the other ``n - 1`` with the stations' orientations (and the
lens model) held, and those ``n - 1`` rays are tested together: their whitened
squared residuals, each scaled by its station's variance factor, summed, against
chi-square with ``2 (n - 1) - 3`` degrees of freedom at the test's alpha.

An alternative *explains* the misfit when the rest agree without the ray left out and that ray
disagrees with them (its prediction from the rest fails chi-square(2) at alpha):

* exactly one alternative explains it: that observation is the gross error;
* more than one does (a target seen twice always: nothing can tell which ray is wrong; three
  rays with the error along the epipolar line of the other two): where the failure is gross (its
  statistic above :data:`GROSS_FACTOR` critical values) the target's observations are all taken out
  and the target is *not determinable*, with the reason, since a wrong choice would misplace it by
  much; a small failure loses only its worst ray, as with the plain test;
* none does (two gross errors in one target, or a failure at the edge of significance): the worst
  observation is rejected, as the plain test would, and the next round looks again.

Control points are not examined: their coordinates are observations too; their worst ray goes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.special

from . import dlt

GAUSS_NEWTON_STEPS = 3  # re-intersection from the full solution's point: a few steps suffice
GROSS_FACTOR = 4.0  # a failure above this many critical values (w above twice its critical value) is gross
MAX_CONDITION = 1e10  # of a re-intersection's 3x3 normal matrix (normalised units): beyond, the rays do not meet


@dataclass
class Decisions:
    """What the localisation decided: observations to reject with their reasons, targets not determinable.

    ``located`` lists the rejections of a located gross error; the others (a control point's worst ray,
    the worst ray where no single ray explains the misfit) are the plain test's.
    """

    reject: list = field(default_factory=list)  # block observation indices
    reasons: dict = field(default_factory=dict)  # observation index -> reason
    located: set = field(default_factory=set)  # observation indices whose gross error was located
    undetermined: dict = field(default_factory=dict)  # point index -> reason
    rays: dict = field(default_factory=dict)  # point index -> its active observation indices (undetermined)


def _corrected_image(block, sol, model, norm, rows, X):
    """Image coordinates of observations ``rows`` corrected by the lens model (normalised units)."""
    st = block.obs.station_index[rows]
    v = model.image_residuals(sol.params, sol.extra, st, X, block.obs.xy[rows] / norm.c0)
    return v + dlt.project(sol.params[st], X)[0]


def _problems(groups):
    """For groups of rays (lists of observation indices), every leave-one-out problem.

    Returns the left-out ray of each problem, the group of each problem, and per member
    (ray of a problem) its observation index and problem index.
    """
    left, group, member, member_problem = [], [], [], []
    p = 0
    for g, rays in enumerate(groups):
        for e in rays:
            left.append(e)
            group.append(g)
            others = [o for o in rays if o != e]
            member += others
            member_problem += [p] * len(others)
            p += 1
    return np.array(left), np.array(group), np.array(member), np.array(member_problem)


def _reintersect(block, sol, c_img, L, s2, member, member_problem, X0):
    """Gauss-Newton intersection of every problem's point from its member rays, orientations held.

    Returns the points (P, 3), each member's scaled whitened residual (M, 2) and which problems could be
    solved (P,): their rays intersect.
    """
    X = X0.copy()
    a = sol.params[block.obs.station_index[member]]
    w = 1.0 / np.sqrt(s2)
    solvable = np.ones(len(X), bool)
    for _ in range(GAUSS_NEWTON_STEPS):
        proj, _, J_X = dlt.jacobians(a, X[member_problem])
        r = np.einsum("nij,nj->ni", L, c_img - proj) * w[:, None]
        J = np.matmul(L, J_X) * w[:, None, None]
        N = np.zeros((len(X), 3, 3))
        b = np.zeros((len(X), 3))
        np.add.at(N, member_problem, np.matmul(J.transpose(0, 2, 1), J))
        np.add.at(b, member_problem, np.einsum("nji,nj->ni", J, r))
        # the rest's rays may not intersect (all from one site: nearly one ray): such an alternative
        # cannot show that the rest agree
        solvable &= np.linalg.cond(N) < MAX_CONDITION
        X[solvable] += np.linalg.solve(N[solvable], b[solvable][:, :, None])[:, :, 0]
    proj, _ = dlt.project(a, X[member_problem])
    return X, np.einsum("nij,nj->ni", L, c_img - proj) * w[:, None], solvable


def _leave_one_out(block, sol, model, norm, point_map, groups, factors):
    """Every leave-one-out problem of the ``groups`` (a target's rays each): the ray left out and its group, the
    point intersected again from the rest (orientations held), the rest's scaled chi-square and ray count, and
    whether the rest intersect."""
    obs = block.obs
    left, group, member, member_problem = _problems(groups)
    X0 = sol.X[point_map[obs.point_index[left]]]
    c_img = _corrected_image(block, sol, model, norm, member, sol.X[point_map[obs.point_index[member]]])
    X, r, solvable = _reintersect(block, sol, c_img, _whitening(block, norm, member),
                                  factors[obs.station_index[member]], member, member_problem, X0)
    chi2 = np.bincount(member_problem, weights=np.sum(r * r, axis=1), minlength=len(left))
    return left, group, X, chi2, np.bincount(member_problem, minlength=len(left)), solvable


def _whitening(block, norm, rows):
    obs = block.obs
    return dlt.whitening(obs.sigma[rows, 0] / norm.c0, obs.sigma[rows, 1] / norm.c0, obs.rho[rows])


def localise(block, sol, model, norm, active, point_map, candidates, stat, factors, alpha, is_control) -> Decisions:
    """Decide, for the flagged observations ``candidates`` (block indices, one per target), what to reject.

    Parameters
    ----------
    block, sol, model, norm : the block and the round's solution, model (normalised units) and normalisation
    active : (n_obs,) observations in the round; point_map : block point index -> the round's (-1: none)
    candidates : block observation indices, the worst failing observation of each flagged target
    stat : their test statistics (chi-square(2) equivalent)
    factors : (m,) the stations' variance factors; alpha : the test's significance level
    is_control : (n_points,) control points (not examined: their worst observation goes)
    """
    out = Decisions()
    obs = block.obs
    cand_points = obs.point_index[candidates]
    order = np.argsort(obs.point_index[active], kind="stable")
    act = np.flatnonzero(active)[order]
    act_points = obs.point_index[act]
    groups, owners, cand_stat = [], [], []
    for cand, j, s_c in zip(candidates, cand_points, stat):
        lo, hi = np.searchsorted(act_points, [j, j + 1])
        rays = list(act[lo:hi])
        if is_control[j]:
            out.reject.append(cand)
            out.reasons[cand] = "worst ray of a control point"
        elif len(rays) <= 2:
            out.rays[j] = rays
            out.undetermined[j] = (f"seen by {len(rays)} photographs: which of its rays holds the gross error "
                                   "cannot be told")
        else:
            groups.append(rays)
            owners.append((cand, j))
            cand_stat.append(s_c)
    if not groups:
        return out
    left, group, X, chi2, n_rest, solvable = _leave_one_out(block, sol, model, norm, point_map, groups, factors)
    p_rest = scipy.special.chdtrc(2 * n_rest - 3, chi2)
    c_left = _corrected_image(block, sol, model, norm, left, X)
    proj, _ = dlt.project(sol.params[obs.station_index[left]], X)
    w_left = np.sqrt(np.sum(np.einsum("nij,nj->ni", _whitening(block, norm, left), c_left - proj) ** 2, axis=1)
                     / factors[obs.station_index[left]])
    # an alternative explains the misfit when the rest agree without the ray left out and that ray does not
    # agree with them (chi-square(2) at alpha: the prediction of a ray from the others)
    critical = -2.0 * np.log(alpha)
    explains = solvable & (p_rest > alpha) & (w_left ** 2 > critical)
    gross = {j: s_c > GROSS_FACTOR * critical for (c, j), s_c in zip(owners, cand_stat)}
    _decide(out, owners, group, left, explains, w_left, n_rest, gross)
    out.rays |= {j: groups[g] for g, (_, j) in enumerate(owners) if j in out.undetermined}
    return out


def under_misfit(block, sol, model, norm, active, point_map, candidates, factors, is_control) -> np.ndarray:
    """Under a model misfit (round 1 found the lens or the control not to fit: every residual is large, and the
    chi-square tests above mean nothing), which ray of each flagged target to take out: of its leave-one-out
    alternatives whose rest still intersect, the one whose rest agree best (the smallest scaled chi-square per
    degree of freedom).  A gross error pulls the point, and the largest residual is then often a good ray's:
    taking that one out of a target seen three times can leave two rays from one site, which do not intersect,
    and the target is lost with its two good rays.  A target of two rays, a control point, or one without an
    intersecting alternative keeps the flagged (worst) ray's rejection.

    Parameters
    ----------
    as :func:`localise`; ``candidates`` the worst failing observation of each flagged target

    Returns
    -------
    (k,) int ndarray, the observation to reject for each candidate
    """
    obs = block.obs
    choice = np.asarray(candidates, np.int64).copy()
    order = np.argsort(obs.point_index[active], kind="stable")
    act = np.flatnonzero(active)[order]
    act_points = obs.point_index[act]
    groups, slots = [], []
    for k, cand in enumerate(candidates):
        j = obs.point_index[cand]
        lo, hi = np.searchsorted(act_points, [j, j + 1])
        if hi - lo >= 3 and not is_control[j]:
            groups.append(list(act[lo:hi]))
            slots.append(k)
    if not groups:
        return choice
    left, group, _, chi2, n_rest, solvable = _leave_one_out(block, sol, model, norm, point_map, groups, factors)
    dof = 2 * n_rest - 3
    score = np.where(solvable, chi2 / np.maximum(dof, 1), np.inf)
    for g, k in enumerate(slots):
        mine = np.flatnonzero(group == g)
        best = mine[np.argmin(score[mine])]
        if np.isfinite(score[best]):
            choice[k] = left[best]
    return choice


def _decide(out: Decisions, owners, group, left, explains, w_left, n_rest, gross):
    """Per target: the one ray that explains the misfit, or not determinable (several do and the failure is
    gross), or the worst."""
    for g, (cand, j) in enumerate(owners):
        mine = np.flatnonzero(group == g)
        passing = mine[explains[mine]]
        n = int(n_rest[mine[0]]) + 1
        if len(passing) == 1:
            e = int(left[passing[0]])
            out.reject.append(e)
            out.located.add(e)
            out.reasons[e] = (f"gross error located: {w_left[passing[0]]:.1f} sigma off its prediction from the other "
                              f"{n - 1} rays, which agree")
        elif len(passing) > 1 and gross[j]:
            out.undetermined[j] = (f"{len(passing)} of its {n} rays could each hold the gross error (each disagrees "
                                   "with the others, which agree without it)")
        elif len(passing) > 1:
            out.reject.append(cand)
            out.reasons[cand] = (f"worst ray of its target; a small error that {len(passing)} of its {n} rays could "
                                 "each hold")
        else:
            out.reject.append(cand)
            out.reasons[cand] = f"worst ray of its target; no single ray explains the misfit ({n} rays)"
