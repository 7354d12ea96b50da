"""Has the tower moved between two surveys?  The congruence test of two epochs (the Hannover / Pelzer
approach of geodetic deformation analysis), for the compare stage.

Each epoch is an adjusted block with its own datum (inner constraints, or control): its targets, their
*shape* covariances (3x3 per target, the block's datum and scale removed: ``datum.shape_covariance``) and
the largest modes of that covariance, ``V`` (n, 3, k): the few smooth patterns (a flare of the meridians,
a bending) in which a block's targets err together.  Per epoch ``C = D + V V'`` over all targets, D
block-diagonal (what the modes leave per target).  The comparison:

1. **Datum by the stable targets.**  The displacements ``d_i = X2_i - X1_i`` (the later epoch first
   moved onto the earlier by the similarity of the common targets) are fitted, over the datum targets,
   by a small similarity ``t`` (three shifts, three rotations about the common targets' centroid, the
   scale) and the amplitudes ``a`` of both epochs' modes, the amplitudes with a unit prior (random
   effects), in the weights ``D^-1``: the S-transformation onto the datum targets, in the full
   covariance ``D + V V'`` (Woodbury).  The scale is part of it: each epoch's scale comes from two or three
   distances whose end points are intersected to about 1e-3 of their length, so a scale difference of
   that order is survey noise, not a uniform growth of the shell.
2. **Global test.**  ``Omega = e' D^-1 e + a' a`` of the datum targets' residuals e (the quadratic form
   of the displacements in their full covariance), ``h = 3 n_D - 7`` degrees of freedom;
   ``T = Omega / (h s0^2)`` against F(h, f) at alpha, ``s0^2`` the epochs' pooled variance factor
   ``(r1 s1^2 + r2 s2^2) / (r1 + r2)`` and ``f = r1 + r2``.  Without the modes T scattered from 0.75
   to 1.5 over pairs of the same shell (one mode counted as hundreds of independent target errors).
3. **Localisation.**  Zones first, once the first global test has found a change (parts of the
   shell, given by the caller): while the zone that the similarity alone ranks first (its share of
   Omega, in each target's whole covariance, over chi-square(3 k) at alpha0) lowers that Omega by more
   than chi-square(3 k) allows, it leaves the datum.  Then targets: while the datum is not congruent or
   the first-ranked target's share of Omega (modes included) exceeds chi-square(3) at alpha0, it leaves.
   The ranking and the zones' decisions leave the modes out because they would absorb a part of the
   shell that moved as a whole while it is still in the datum; the targets' decisions keep them.
4. **Per target.**  Every target's displacement after the final datum (``d - G t - V a``), with its
   covariance (its own D plus the datum's and the modes' estimation error ``[G V] N^-1 [G V]'``, or minus
   it for a datum target), tested alone: ``T_i = d_i' C_i^-1 d_i / 3`` against F(3, f) at alpha0; the
   displacement along the outward shell normal with its sigma; the minimal detectable displacement along
   the normal (Baarda: the non-centrality of the 3-dof test at alpha0 and the power,
   ``delta0 = sqrt(lambda0 / (n' C_i^-1 n))``).

The correlations the modes leave out are taken as zero (with 60 modes per epoch on cet-iasi, the zones'
shares of Omega are at their chi-square level: docs/compare.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.special

from ..camera.geometry import similarity

HELMERT = 7  # the datum defect removed: three shifts, three rotations, the scale
MIN_DATUM_SHARE = 0.25  # the datum needs at least this share of the common targets (and three)


# the tests' critical values from scipy.special, which scipy.stats calls for these (importing scipy.stats costs
# every compare process some 0.4 s)
def f_isf(alpha, dfn, dfd) -> float:
    """The F distribution's upper ``alpha`` quantile (``scipy.stats.f.isf``)."""
    return float(scipy.special.fdtri(dfn, dfd, 1.0 - alpha))


def chi2_isf(alpha, dof):
    """The chi-square distribution's upper ``alpha`` quantile (``scipy.stats.chi2.isf``); ``dof`` may be an
    array."""
    return scipy.special.chdtri(dof, alpha)


@dataclass
class Epoch:
    """One survey's adjusted targets: X (n, 3) m, cov (n, 3, 3) m^2 a posteriori, sigma0, redundancy, and
    optionally the largest modes of the block's covariance, modes (n, 3, k) m (``cov`` includes their part)."""

    X: np.ndarray
    cov: np.ndarray
    sigma0: float
    redundancy: float
    modes: np.ndarray | None = None


@dataclass
class Comparison:
    """The outcome (arrays over the common targets, in the earlier epoch's frame)."""

    d: np.ndarray  # (n, 3) displacements after the datum transformation, m
    cov: np.ndarray  # (n, 3, 3) their covariance with the pooled variance factor, m^2
    datum: np.ndarray  # (n,) bool: the targets that define the datum (congruent)
    statistic: np.ndarray  # (n,) per-target F statistic
    significant: np.ndarray  # (n,) bool
    global_statistic: float  # T of the datum targets (congruent by construction once localised)
    global_critical: float
    first_statistic: float  # T of all common targets (or of the given stable ones), before localisation
    first_critical: float
    first_dof: int  # h of the first test
    congruent: bool  # the first global test found no significant change
    removed: list  # target indices taken out of the datum, in order
    s0_pooled: float
    dof: int  # f = r1 + r2
    alpha: float
    alpha0: float


def helmert_columns(X: np.ndarray) -> np.ndarray:
    """(n, 3, 7) derivative of a point's displacement by a small similarity (shift, rotation about the
    points' centroid, scale): ``G_i = [I, -[x_i]x, x_i]``."""
    x = X - X.mean(0)
    G = np.zeros((len(X), 3, 7))
    G[:, :, 6] = x
    G[:, [0, 1, 2], [0, 1, 2]] = 1.0
    # w x x = (wy z - wz y, wz x - wx z, wx y - wy x)
    G[:, 0, 4], G[:, 0, 5] = x[:, 2], -x[:, 1]
    G[:, 1, 3], G[:, 1, 5] = -x[:, 2], x[:, 0]
    G[:, 2, 3], G[:, 2, 4] = x[:, 1], -x[:, 0]
    return G


def _fit(d, W, G, use, prior):
    """The similarity and the mode amplitudes t (7 + m,) fitted to the displacements of ``use`` in weights W,
    the amplitudes with their prior (unit variance: ``prior`` is 0 for the similarity, 1 for a mode);
    its normal matrix."""
    A = G[use]
    WA = np.matmul(W[use], A)
    p = A.shape[2]
    N = A.reshape(-1, p).T @ WA.reshape(-1, p) + np.diag(prior)
    b = WA.reshape(-1, p).T @ d[use].reshape(-1)
    return np.linalg.solve(N, b), N


def _omega(d, W, G, use, prior):
    """The quadratic form of the datum targets' displacements after the fit (the mode amplitudes' prior
    included: with them it is the form in the full covariance, by the Woodbury identity)."""
    t, N = _fit(d, W, G, use, prior)
    e = d[use] - np.einsum("nij,j->ni", G[use], t)
    return float(np.einsum("ni,nij,nj->", e, W[use], e) + np.sum(prior * t * t)), t, N


def _leave_group_out_omegas(d, W, G, use, groups, prior):
    """Omega of the datum without each group of its targets (``groups``: a label per target), for all groups
    at once (downdated normals); the labels present, their Omegas and their targets' counts."""
    idx = np.flatnonzero(use)
    labels, g = np.unique(groups[idx], return_inverse=True)
    GtW = np.einsum("nji,njk->nik", G[idx], W[idx])  # (m, 7 + modes, 3)
    p = G.shape[2]
    Nj = np.zeros((len(labels), p, p))
    bj = np.zeros((len(labels), p))
    dd = np.zeros(len(labels))
    np.add.at(Nj, g, np.einsum("nik,nkl->nil", GtW, G[idx]))
    np.add.at(bj, g, np.einsum("nik,nk->ni", GtW, d[idx]))
    np.add.at(dd, g, np.einsum("ni,nij,nj->n", d[idx], W[idx], d[idx]))
    N, b, total = Nj.sum(0) + np.diag(prior), bj.sum(0), dd.sum()
    Nm, bm = N[None] - Nj, b[None] - bj
    tm = np.linalg.solve(Nm, bm[:, :, None])[:, :, 0]
    return labels, total - dd - np.einsum("ni,ni->n", bm, tm), np.bincount(g)


def _localise(rank, moved, use, groups, min_datum):
    """Take groups of targets out of the datum (``use``, in place): the group that ``rank(use, groups)``
    puts first (labels, scores, counts), while ``moved(use, members)`` says it moved; the labels taken out."""
    removed = []
    while use.sum() > min_datum:
        labels, score, counts = rank(use, groups)
        k = int(np.argmax(score))
        members = groups == labels[k]
        if use.sum() - counts[k] < min_datum or not moved(use, members):
            break
        use[members] = False
        removed.append(labels[k])
    return removed


@dataclass
class _Pair:
    """The displacements of two epochs in the earlier one's frame and what the tests weigh them with (cofactor
    units): d (n, 3); Q (n, 3, 3) what the modes leave per target and W its inverse; V (n, 3, m) both epochs'
    modes; G (n, 3, 7 + m) the similarity's and the modes' columns; prior (7 + m,) 0 for the similarity, 1 for
    a mode; s0sq the pooled variance factor, f its degrees of freedom."""

    d: np.ndarray
    Q: np.ndarray
    W: np.ndarray
    V: np.ndarray
    G: np.ndarray
    prior: np.ndarray
    s0sq: float
    f: float


def _pair(early: Epoch, late: Epoch) -> _Pair:
    n = len(early.X)
    scale, R, t0 = similarity(late.X, early.X, with_scale=True)  # a first similarity of all common targets
    X2 = scale * late.X @ R.T + t0
    C2 = scale ** 2 * np.einsum("ij,njk,lk->nil", R, late.cov, R)
    f = float(early.redundancy + late.redundancy)
    s0sq = (early.redundancy * early.sigma0 ** 2 + late.redundancy * late.sigma0 ** 2) / f
    modes = [np.zeros((n, 3, 0)) if e.modes is None else e.modes / e.sigma0 for e in (early, late)]
    modes[1] = scale * np.einsum("ij,njk->nik", R, modes[1])
    V = np.concatenate(modes, axis=2)
    Q = early.cov / early.sigma0 ** 2 + C2 / late.sigma0 ** 2 - np.einsum("nik,njk->nij", V, V)
    return _Pair(d=X2 - early.X, Q=Q, W=np.linalg.inv(Q), V=V,
                 G=np.concatenate([helmert_columns(early.X), V], axis=2),
                 prior=np.r_[np.zeros(HELMERT), np.ones(V.shape[2])], s0sq=s0sq, f=f)


def _global_test(p: _Pair, mask: np.ndarray, alpha: float) -> tuple[float, float]:
    """T of the datum ``mask`` and its critical value."""
    h = 3 * int(mask.sum()) - HELMERT
    omega, _, _ = _omega(p.d, p.W, p.G, mask, p.prior)
    return omega / (h * p.s0sq), f_isf(alpha, h, p.f)


def _estimate(p: _Pair, mask: np.ndarray):
    """Displacements after the datum ``mask`` (similarity and modes taken off), their covariances (a datum
    target's residual, any other's prediction) and the per-target statistics."""
    _, t, N = _omega(p.d, p.W, p.G, mask, p.prior)
    d_s = p.d - np.einsum("nij,j->ni", p.G, t)
    datum_part = np.einsum("nij,jk,nlk->nil", p.G, np.linalg.inv(N), p.G)
    cov = (p.Q + np.where(mask[:, None, None], -1.0, 1.0) * datum_part) * p.s0sq
    return d_s, cov, np.einsum("ni,nij,nj->n", d_s, np.linalg.inv(cov), d_s) / 3.0


def _localisation(p: _Pair, use: np.ndarray, zones, alpha: float, alpha0: float, min_datum: int):
    """Take the moved zones (``zones`` None: none), then the moved targets, out of the datum ``use`` (in
    place; module docstring, step 3).  Ranked by the similarity alone, in each target's whole cofactors
    (the modes, fitted to a datum that still holds a moving part of the shell, would take up part of its
    movement).  A target's decision keeps the modes, so that it is at its level; a zone's is made by the
    similarity alone too (with the modes, the neighbours of a zone that moved with it explain it away), so
    that once a change is found an unchanged zone may leave the datum more often than alpha0 says: the
    datum is then smaller, no target is called moved for it."""
    n = len(p.d)
    W_rank = np.linalg.inv(p.Q + np.einsum("nik,njk->nij", p.V, p.V))
    G_rank, no_prior = p.G[:, :, :HELMERT], np.zeros(HELMERT)

    def rank(mask, groups):
        labels, without, counts = _leave_group_out_omegas(p.d, W_rank, G_rank, mask, groups, no_prior)
        omega, _, _ = _omega(p.d, W_rank, G_rank, mask, no_prior)
        return labels, (omega - without) / chi2_isf(alpha0, 3 * counts), counts

    def zone_moved(mask, members):  # the zone's share of Omega (similarity alone) tested alone at alpha0
        share = (_omega(p.d, W_rank, G_rank, mask, no_prior)[0]
                 - _omega(p.d, W_rank, G_rank, mask & ~members, no_prior)[0])
        return share > chi2_isf(alpha0, 3 * int((mask & members).sum())) * p.s0sq

    def target_moved(mask, members):  # the datum is not congruent, or the target's share alone says so
        statistic, critical = _global_test(p, mask, alpha)
        share = _omega(p.d, p.W, p.G, mask, p.prior)[0] - _omega(p.d, p.W, p.G, mask & ~members, p.prior)[0]
        return statistic > critical or share > chi2_isf(alpha0, 3) * p.s0sq

    if zones is not None:
        _localise(rank, zone_moved, use, np.asarray(zones), min_datum)
    _localise(rank, target_moved, use, np.arange(n), min_datum)


def compare(early: Epoch, late: Epoch, alpha: float = 0.001, alpha0: float = 0.001,
            stable: np.ndarray | None = None, zones: np.ndarray | None = None) -> Comparison:
    """Compare two epochs of the same targets (rows correspond).

    Parameters
    ----------
    early, late : the epochs
    alpha : the global test's level; alpha0 : the per-target test's level
    stable : (n,) bool, the targets known to be stable (the first datum; default all)
    zones : (n,) labels of neighbouring targets (parts of the shell), for the zone step of the localisation
    """
    p = _pair(early, late)
    n = len(p.d)
    first_use = np.ones(n, bool) if stable is None else np.asarray(stable, bool).copy()
    use = first_use.copy()
    first, first_critical = _global_test(p, use, alpha)
    zones = zones if first > first_critical else None  # zones only once the global test found a change
    _localisation(p, use, zones, alpha, alpha0, max(3, int(np.ceil(MIN_DATUM_SHARE * n))))
    statistic, critical = _global_test(p, use, alpha)
    d_s, cov, stat = _estimate(p, use)
    removed = sorted((int(i) for i in np.flatnonzero(first_use & ~use)), key=lambda i: -stat[i])
    # a target is called moved only once the global test over all targets has found a change (a closed test: with
    # no change, a movement claim at any target has the chance alpha of that test, not alpha0 times the targets)
    everything = first > first_critical if stable is None else np.greater(*_global_test(p, np.ones(n, bool), alpha))
    significant = (stat > f_isf(alpha0, 3, p.f)) & bool(everything)
    return Comparison(d=d_s, cov=cov, datum=use, statistic=stat, significant=significant,
                      global_statistic=float(statistic), global_critical=float(critical), first_statistic=float(first),
                      first_critical=float(first_critical), first_dof=3 * int(first_use.sum()) - HELMERT,
                      congruent=bool(first <= first_critical), removed=removed, s0_pooled=float(np.sqrt(p.s0sq)),
                      dof=int(round(p.f)), alpha=alpha, alpha0=alpha0)


def noncentrality(alpha0: float, power: float, dof: int) -> float:
    """lambda0: the non-centrality at which the chi-square test of ``dof`` at alpha0 has the power (the
    non-central chi-square's distribution function inverted in its non-centrality)."""
    return float(scipy.special.chndtrinc(chi2_isf(alpha0, dof), dof, 1.0 - power))


def normal_components(comparison: Comparison, normals: np.ndarray, alpha0: float, power: float):
    """Per target: displacement along the outward normal, its sigma, and the minimal detectable displacement
    along the normal (m), for the per-target 3-dof test at alpha0 with the power."""
    dn = np.einsum("ni,ni->n", comparison.d, normals)
    sigma_n = np.sqrt(np.einsum("ni,nij,nj->n", normals, comparison.cov, normals))
    Cinv = np.linalg.inv(comparison.cov)
    mdd = np.sqrt(noncentrality(alpha0, power, 3) / np.einsum("ni,nij,nj->n", normals, Cinv, normals))
    return dn, sigma_n, mdd
