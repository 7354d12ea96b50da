"""The targets' covariance with what they share, and its propagation to every derived quantity.

A block's targets do not err independently: the scale of the block (from a few distances or control
points), its datum and a few smooth patterns of the network (a flare of the meridians, a bending) move
hundreds of targets together.  The calibrate stage writes each target's 3x3 block of the covariance
(the contract's ``cov_*``) and, beside it, what the targets share: the largest modes of the shape
covariance (``shape_modes.parquet``, :func:`pipeline.core.block.datum.shape_modes`) and the signed modes of the
datum and scale (``datum_modes.parquet``, :func:`pipeline.core.block.datum.datum_part`).  So the covariance of
all n targets' errors is

    Sigma = blockdiag(own_j) + U diag(signs) U^T,

with U the (n, 3, m) modes and ``own_j = cov_j - (U diag(signs) U^T)_jj`` what is left to each target
(:class:`TargetCovariance`).  The fit weights each target by its 3x3 block (eq. 4.7), as the paper does;
the covariance of what it estimates is propagated with the whole Sigma:

* the shape parameters ``p`` (eq. 4.9): ``dp = sum_j K_j e_j``, the Gauss-Helmert gain
  ``K_j = -N^-1 A_j^T B_j / G_j`` (eq. 4.12, 4.13; rank one), so ``cov(p) = sum_j K_j own_j K_j^T + (K U) S (K U)^T``;
* every per-target quantity linearised as ``dy_j = b_j . e_j + a_j . dp`` (a deviation from the best fit
  or from the design placed on it; :class:`LinearField`), and every linear combination of them, ``W dy``
  (a zone's mean, the mean over the shell, a gauge's chord, a ring's Fourier terms): the variance of
  each row of ``W dy`` from the own blocks, the modes and their cross terms, without forming an n x n
  matrix (:class:`Propagation`).

Units are the caller's (m, m^2 here); nothing is scaled by a fit's own sigma0 (the deformation, not the
photogrammetry, makes the fit's residuals larger than the targets' sigmas).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse

from . import fit_kernels


@dataclass(frozen=True)
class TargetCovariance:
    """``Sigma = blockdiag(own) + U diag(signs) U^T`` of n targets' errors.

    Attributes
    ----------
    own : (n, 3, 3) ndarray, m^2, each target's own part
    modes : (n, 3, m) ndarray, m, what the targets share (m may be 0)
    signs : (m,) ndarray of +1 / -1
    """

    own: np.ndarray
    modes: np.ndarray
    signs: np.ndarray

    @classmethod
    def independent(cls, cov: np.ndarray) -> "TargetCovariance":
        """Targets taken as independent: their 3x3 blocks and no modes."""
        return cls(own=np.ascontiguousarray(cov, dtype=float), modes=np.zeros((len(cov), 3, 0)), signs=np.zeros(0))

    @classmethod
    def from_blocks_and_modes(cls, cov: np.ndarray, modes: np.ndarray, signs: np.ndarray) -> "TargetCovariance":
        """From each target's whole 3x3 block and the shared modes: the own part is the block less the
        modes' part of it (clipped to positive semi-definite, against rounding)."""
        shared = np.einsum("nik,k,njk->nij", modes, signs, modes)
        own = np.asarray(cov, float) - shared
        w, V = np.linalg.eigh(0.5 * (own + own.transpose(0, 2, 1)))
        own = np.einsum("nik,nk,njk->nij", V, np.clip(w, 0.0, None), V)
        return cls(own=np.ascontiguousarray(own), modes=np.asarray(modes, float), signs=np.asarray(signs, float))

    @property
    def n_modes(self) -> int:
        return self.modes.shape[2]

    def blocks(self) -> np.ndarray:
        """(n, 3, 3) each target's whole covariance block."""
        return self.own + np.einsum("nik,k,njk->nij", self.modes, self.signs, self.modes)


def quadratic(a: np.ndarray, M: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(n,) ``a_j' M_j b_j`` for (n, 3) a, b and (n, 3, 3) M (a compiled kernel,
    :func:`pipeline.core.shell.fit_kernels.quadratic_forms`)."""
    c = np.ascontiguousarray
    return fit_kernels.quadratic_forms(c(a, dtype=float), c(M, dtype=float), c(b, dtype=float))


@dataclass(frozen=True)
class Gain:
    """How the estimated parameters follow the targets' errors: ``dp = sum_j u_j (B_j . e_j)``.

    The Gauss-Helmert gain of a target is rank one (one condition per target, eq. 4.8): ``K_j = u_j B_j'``
    with ``u_j = -N^-1 A_j' / G_j``.

    Attributes
    ----------
    u : (n, q) ndarray (zero for targets that took no part); B : (n, 3) ndarray, de/dX
    KU : (q, m) ndarray, ``sum_j K_j U_j``
    own_cov : (q, q) ndarray, ``sum_j K_j own_j K_j^T``
    cov : (q, q) ndarray, the parameters' whole covariance
    """

    u: np.ndarray
    B: np.ndarray
    KU: np.ndarray
    own_cov: np.ndarray
    cov: np.ndarray


def gain(u: np.ndarray, B: np.ndarray, sigma: TargetCovariance) -> Gain:
    """The parameters' covariance ``cov(p) = sum_j K_j own_j K_j^T + (K U) S (K U)^T`` (module docstring) of the
    rank-one gains ``K_j = u_j B_j'``."""
    u, B = np.asarray(u, float), np.asarray(B, float)
    own_cov = (u * quadratic(B, sigma.own, B)[:, None]).T @ u
    KU = u.T @ np.einsum("ni,nik->nk", B, sigma.modes)
    cov = own_cov + (KU * sigma.signs) @ KU.T
    return Gain(u=u, B=B, KU=KU, own_cov=0.5 * (own_cov + own_cov.T), cov=0.5 * (cov + cov.T))


def gauss_helmert_gain(A: np.ndarray, B: np.ndarray, blocks: np.ndarray, N_inv: np.ndarray,
                       used: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``K_j = -N^-1 A_j^T B_j / G_j = u_j B_j'`` (eq. 4.12, 4.13 linearised in the observed coordinates), zero
    where ``used`` is False: returns u (n, q) and B.

    Parameters
    ----------
    A : (n, q) ndarray, de/dp; B : (n, 3) ndarray, de/dX; blocks : (n, 3, 3) the weights' covariances (eq. 4.7)
    N_inv : (q, q) ndarray, the inverse normal matrix of the fit; used : (n,) bool, the targets in the fit
    """
    G = quadratic(B, blocks, B)
    scale = np.where(used, -1.0 / G, 0.0)
    return (A * scale[:, None]) @ N_inv.T, B


@dataclass(frozen=True)
class LinearField:
    """Per-target quantities linearised in the targets' errors: ``dy_j = b_j . e_j + a_j . dp``, ``dp`` by
    :class:`Gain`.

    Attributes
    ----------
    b : (n, 3) ndarray, dy_j / dX_j; a : (n, q) ndarray, dy_j / dp
    """

    b: np.ndarray
    a: np.ndarray


class Propagation:
    """The variances and covariances of linear combinations ``W dy`` of one linearised field with the targets'
    whole covariance and a fit's gain; the per-target parts are formed once (a field is propagated for several
    W: the three gauges of the local imperfections, the bands of the ring fits).

    ``var_r = sum_j W_rj^2 b_j own_j b_j + 2 (W P)_r . (W a)_r + (W a)_r own_cov (W a)_r + g_r S g_r``, with
    ``P_j = K_j own_j b_j`` and ``g_r = (W (b U))_r + (W a)_r (K U)`` (module docstring).
    """

    def __init__(self, field: LinearField, sigma: TargetCovariance, g: Gain):
        self.field, self.signs, self.gain = field, sigma.signs, g
        self.bob = quadratic(field.b, sigma.own, field.b)  # b_j own_j b_j
        self.P = g.u * quadratic(g.B, sigma.own, field.b)[:, None]  # K_j own_j b_j
        self.bU = np.einsum("ni,nik->nk", field.b, sigma.modes)

    def _rows(self, W):
        """The parameter and mode coefficients of the rows of W (None: the identity)."""
        Wa = self.field.a if W is None else W @ self.field.a
        G = (self.bU if W is None else W @ self.bU) + Wa @ self.gain.KU
        return Wa, G

    def variances(self, W=None) -> np.ndarray:
        """(k,) variances of the rows of ``W dy`` (W: (k, n), sparse or dense; None: every target's own ``dy_j``)."""
        if W is None:
            Wa, G = self._rows(None)
            var = self.bob + 2.0 * np.einsum("nq,nq->n", self.P, Wa)
        else:
            W = scipy.sparse.csr_matrix(W)
            Wa, G = self._rows(W)
            var = W.multiply(W) @ self.bob + 2.0 * np.einsum("nq,nq->n", W @ self.P, Wa)
        var = var + np.einsum("nq,nq->n", Wa @ self.gain.own_cov, Wa) + np.einsum("nk,nk,k->n", G, G, self.signs)
        return np.clip(var, 0.0, None)

    def row_variances(self, idx: np.ndarray, w: np.ndarray) -> np.ndarray:
        """(k,) variances of the rows ``sum_e w[r, e] dy[idx[r, e]]`` (k, e): :meth:`variances` of the sparse W of
        those rows, a target twice in a row with its weights added (a compiled pass,
        :func:`pipeline.core.shell.fit_kernels.row_variances`)."""
        c = np.ascontiguousarray
        return fit_kernels.row_variances(c(idx, dtype=np.int64), c(w, dtype=float), c(self.bob, dtype=float),
                                         c(self.field.a, dtype=float), c(self.P, dtype=float), c(self.bU, dtype=float),
                                         c(self.gain.own_cov, dtype=float), c(self.gain.KU, dtype=float),
                                         c(self.signs, dtype=float))

    def covariance(self, W) -> np.ndarray:
        """(k, k) covariance of ``W dy`` for a few rows (a zone's targets, a ring's Fourier terms)."""
        W = scipy.sparse.csr_matrix(W)
        Wa, G = self._rows(W)
        WP = W @ self.P
        own = W.multiply(self.bob[None, :]).tocsr() @ W.T  # W diag(bob) W', W's columns scaled: no n x n diagonal
        C = (own.toarray() + WP @ Wa.T + Wa @ WP.T
             + Wa @ self.gain.own_cov @ Wa.T + (G * self.signs) @ G.T)
        return 0.5 * (C + C.T)
