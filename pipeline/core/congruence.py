"""Has the tower moved between two surveys?  The congruence test of two epochs (the Hannover / Pelzer
approach of geodetic deformation analysis), for the compare stage.

Each epoch is an adjusted block with its own datum (inner constraints, or control) and its points'
a-posteriori 3x3 covariances.  The comparison:

1. **Datum by the stable targets.**  The displacements ``d_i = X2_i - X1_i`` (the later epoch first
   moved onto the earlier by the similarity of the common targets) are freed of a small similarity ``t``
   (three shifts, three rotations about the common targets' centroid, the scale) fitted to the datum
   targets in the weights of their displacements' cofactors: the S-transformation onto the datum targets.
   The scale is part of it: each epoch's scale comes from two or three distances whose end points are
   intersected to about 1e-3 of their length, so a scale difference of that order is survey noise, not a
   uniform growth of the shell (a growth below about 0.3 % cannot be told from it).
2. **Global test.**  ``Omega = sum over the datum targets of (d_i - G_i t)' Q_i^-1 (d_i - G_i t)``, the
   quadratic form of the displacements in their (pseudo-)inverse cofactors, with ``h = 3 n_D - 7``
   degrees of freedom; ``T = Omega / (h s0^2)`` against F(h, f) at alpha, ``s0^2`` the epochs' pooled
   variance factor ``(r1 s1^2 + r2 s2^2) / (r1 + r2)`` and ``f = r1 + r2``.
3. **Localisation.**  While the datum targets are not congruent, or the target whose leaving the datum
   lowers Omega most lowers it by more than a single target's test allows (chi-square(3) at alpha0: the
   global test alone misses the last few of a local movement), that target is taken out of the datum
   (it moved); the test is repeated on the rest.
4. **Per target.**  Every target's displacement after the final datum, with its covariance (its own plus
   the datum's, or minus it for a datum target), tested alone: ``T_i = d_i' C_i^-1 d_i / 3`` against
   F(3, f) at alpha0; the displacement along the outward shell normal with its sigma; the minimal
   detectable displacement along the normal (Baarda: the non-centrality of the 3-dof test at alpha0 and
   the power, ``delta0 = sqrt(lambda0 / (n' C_i^-1 n))``).

The covariances between targets are not part of the blocks' outputs (3x3 per target): they are taken as
zero.  What they mostly carry, the datum and scale of each epoch, the S-transformation removes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.optimize
import scipy.stats

from .geometry import similarity

HELMERT = 7  # the datum defect removed: three shifts, three rotations, the scale
MIN_DATUM_SHARE = 0.25  # the datum needs at least this share of the common targets (and three)


@dataclass
class Epoch:
    """One survey's adjusted targets: X (n, 3) m, cov (n, 3, 3) m^2 a posteriori, sigma0, redundancy."""

    X: np.ndarray
    cov: np.ndarray
    sigma0: float
    redundancy: float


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


def _fit(d, W, G, use):
    """The similarity t (7,) fitted to the displacements of ``use`` in weights W; its normal matrix."""
    N = np.einsum("nji,njk,nkl->il", G[use], W[use], G[use])
    b = np.einsum("nji,njk,nk->i", G[use], W[use], d[use])
    return np.linalg.solve(N, b), N


def _omega(d, W, G, use):
    t, N = _fit(d, W, G, use)
    e = d[use] - np.einsum("nij,j->ni", G[use], t)
    return float(np.einsum("ni,nij,nj->", e, W[use], e)), t, N


def _leave_one_out_omegas(d, W, G, use):
    """Omega of the datum without each of its targets, for all of them at once (downdated normals)."""
    idx = np.flatnonzero(use)
    GtW = np.einsum("nji,njk->nik", G[idx], W[idx])  # (m, 6, 3)
    Nj = np.einsum("nik,nkl->nil", GtW, G[idx])
    bj = np.einsum("nik,nk->ni", GtW, d[idx])
    dd = np.einsum("ni,nij,nj->n", d[idx], W[idx], d[idx])
    N, b, total = Nj.sum(0), bj.sum(0), dd.sum()
    Nm, bm = N[None] - Nj, b[None] - bj
    tm = np.linalg.solve(Nm, bm[:, :, None])[:, :, 0]
    return idx, total - dd - np.einsum("ni,ni->n", bm, tm)


def compare(early: Epoch, late: Epoch, alpha: float = 0.001, alpha0: float = 0.001,
            stable: np.ndarray | None = None) -> Comparison:
    """Compare two epochs of the same targets (rows correspond).

    Parameters
    ----------
    early, late : the epochs
    alpha : the global test's level; alpha0 : the per-target test's level
    stable : (n,) bool, the targets known to be stable (the first datum; default all)
    """
    n = len(early.X)
    scale, R, t0 = similarity(late.X, early.X, with_scale=True)  # a first similarity of all common targets
    X2 = scale * late.X @ R.T + t0
    C2 = scale ** 2 * np.einsum("ij,njk,lk->nil", R, late.cov, R)
    f = float(early.redundancy + late.redundancy)
    s0sq = (early.redundancy * early.sigma0 ** 2 + late.redundancy * late.sigma0 ** 2) / f
    Q = early.cov / early.sigma0 ** 2 + C2 / late.sigma0 ** 2  # cofactors of the displacements
    W = np.linalg.inv(Q)
    d = X2 - early.X
    G = helmert_columns(early.X)
    use = np.ones(n, bool) if stable is None else np.asarray(stable, bool).copy()

    def global_test(mask):
        h = 3 * int(mask.sum()) - HELMERT
        omega, _, _ = _omega(d, W, G, mask)
        return omega / (h * s0sq), float(scipy.stats.f.isf(alpha, h, f))

    first_use = use.copy()
    first, first_critical = global_test(use)
    statistic, critical, removed = first, first_critical, []
    min_datum = max(3, int(np.ceil(MIN_DATUM_SHARE * n)))
    single = float(scipy.stats.chi2.isf(alpha0, 3)) * s0sq  # one target's share of Omega, tested alone
    while use.sum() > min_datum:
        idx, without = _leave_one_out_omegas(d, W, G, use)
        omega, _, _ = _omega(d, W, G, use)
        share = omega - without
        k = int(np.argmax(share))
        if statistic <= critical and share[k] <= single:
            break
        use[idx[k]] = False
        removed.append(int(idx[k]))
        statistic, critical = global_test(use)
    _, t, N = _omega(d, W, G, use)
    d_s = d - np.einsum("nij,j->ni", G, t)
    Ninv = np.linalg.inv(N)
    datum_part = np.einsum("nij,jk,nlk->nil", G, Ninv, G)
    cov = (Q + np.where(use[:, None, None], -1.0, 1.0) * datum_part) * s0sq
    Cinv = np.linalg.inv(cov)
    stat = np.einsum("ni,nij,nj->n", d_s, Cinv, d_s) / 3.0
    significant = stat > scipy.stats.f.isf(alpha0, 3, f)
    return Comparison(d=d_s, cov=cov, datum=use, statistic=stat, significant=significant,
                      global_statistic=float(statistic), global_critical=float(critical), first_statistic=float(first),
                      first_critical=float(first_critical), first_dof=3 * int(first_use.sum()) - HELMERT, congruent=bool(first <= first_critical), removed=removed, s0_pooled=float(np.sqrt(s0sq)), dof=int(round(f)), alpha=alpha, alpha0=alpha0)


def noncentrality(alpha0: float, power: float, dof: int) -> float:
    """lambda0: the non-centrality at which the chi-square test of ``dof`` at alpha0 has the power."""
    crit = scipy.stats.chi2.isf(alpha0, dof)
    return float(scipy.optimize.brentq(lambda lam: scipy.stats.ncx2.sf(crit, dof, lam) - power, 1e-6, 1e4))


def normal_components(comparison: Comparison, normals: np.ndarray, alpha0: float, power: float):
    """Per target: displacement along the outward normal, its sigma, and the minimal detectable displacement
    along the normal (m), for the per-target 3-dof test at alpha0 with the power."""
    dn = np.einsum("ni,ni->n", comparison.d, normals)
    sigma_n = np.sqrt(np.einsum("ni,nij,nj->n", normals, comparison.cov, normals))
    Cinv = np.linalg.inv(comparison.cov)
    mdd = np.sqrt(noncentrality(alpha0, power, 3) / np.einsum("ni,nij,nj->n", normals, Cinv, normals))
    return dn, sigma_n, mdd
