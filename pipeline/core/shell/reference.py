"""A reference surface the deformation cannot pull: the best fit of the shell outside its zones.

The 7-parameter best fit (eq. 4.7) weighs every target; a large bulge pulls the fitted axis towards it
and the design placed on that axis with it, so the bulge is reported too small (the unsafe side for an
FE model) and a false bulge appears opposite.  So the reference is found in rounds
(:func:`reference_fit`):

1. fit the targets not yet excluded (the isolated targets off the shell never take part,
   :func:`pipeline.core.shell.fit.robust_fit`);
2. every target's deviation from that fit, less the shell's global form that no local feature is: the
   ovalization and trefoil (n = 2, 3 Fourier terms whose amplitudes vary smoothly with height, fitted
   robustly, :func:`global_form`; over full rings they are orthogonal to the seven parameters, and a bulge on a
   lobe must not be taken for the whole lobe);
3. the features of what remains (:func:`features`): connected groups of one sign holding at least
   :data:`pipeline.core.shell.zones.ZONE_MIN_TARGETS` targets beyond :data:`SEED_SIGMA` sigma, grown over
   their neighbours beyond :data:`GROW_SIGMA` sigma of the same sign (the flanks of a bulge pull too);
4. fit again without them, until the features repeat (but for :data:`SETTLED_SHARE` of the targets; at most
   :data:`MAX_ROUNDS` rounds);
5. each feature is tested with the targets' whole covariance (:mod:`pipeline.core.shell.correlated`): its mean
   deviation from the final fit against that mean's sigma, shared errors included.  Below
   :data:`ZONE_TEST_SIGMA` it is a pattern of the network's errors (a weak mode), not of the shell: it is
   taken back into the fit, and it is no zone.

Breakdown: the rounds hold while the features cover less than :data:`MAX_FEATURE_SHARE` of the targets on
the shell; beyond that the shell has no undeformed part to refer to, the reference is the fit of all
targets, and ``broke_down`` says so (the report warns).  ``docs/fit.md`` gives the measured behaviour.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import hyperboloid as hb
from . import frame as shell_frame, precision as shell_precision, zones as shell_zones
from ..convergence import Convergence
from .correlated import Propagation, TargetCovariance

SEED_SIGMA = shell_zones.ZONE_SIGMA  # a feature's core: beyond 3 sigma
GROW_SIGMA = 2.0  # its flanks: neighbours beyond 2 sigma of the same sign
ZONE_TEST_SIGMA = 3.0  # a feature's mean deviation must exceed this many of its sigma (shared errors included)
MAX_FEATURE_SHARE = 0.4  # the breakdown point: features on more than this share of the targets
MAX_ROUNDS = 8
SETTLED_SHARE = 0.005  # the rounds end when the features change by at most this share of the targets (4 in 932)
HARMONICS = (2, 3)  # the global form taken off before features are sought
FORM_MIN_TARGETS = 48  # the global form needs this many targets (12 terms fitted) ...
FORM_MAX_GAP_DEG = 90.0  # ... and no gap in azimuth wider than this (else there is none)
TUKEY = 4.685  # the biweight's constant (95 % efficiency at the normal)
FORM_ITERATIONS = 6  # of the global form's reweighting
FORM_SAMPLE = 100_000  # the global form is fitted to at most this many targets, evenly taken
ROUND_CRITERION = ("the features of a round are those of the round before, but for 0.5 % of the targets at most "
                   "(at most 8 rounds)")


@dataclass(frozen=True)
class Reference:
    """The reference fit and what it left out.

    Attributes
    ----------
    fit : hb.Fit of the targets on the shell outside the zones
    used : (n,) bool, the targets in it
    zones : list of int ndarrays, the confirmed features (zones of deformation)
    zone_tests : list of dict per zone: ``mean_deviation_mm``, ``mean_sigma_mm``, ``statistic``
    rejected : list of dict, the features taken back (a pattern of the network's errors): the same keys, ``targets``
    d : (n,) ndarray, m, every target's orthogonal deviation from the final fit
    residual : (n,) ndarray, m, the deviations less the global form (what the features were sought in)
    sigma_d : (n,) ndarray, m, the deviations' sigmas with the shared errors (against the final fit)
    gain : :class:`pipeline.core.shell.correlated.Gain` of the final fit; propagation : its deviations' (linearised,
        :class:`pipeline.core.shell.correlated.Propagation`)
    rounds : list of dict (round, points, features, targets_in_features)
    broke_down : bool, the features covered more than :data:`MAX_FEATURE_SHARE`
    convergence : Convergence of the rounds
    """

    fit: hb.Fit
    used: np.ndarray
    zones: list
    zone_tests: list
    rejected: list
    d: np.ndarray
    residual: np.ndarray
    sigma_d: np.ndarray
    gain: object
    propagation: object
    rounds: list = field(default_factory=list)
    broke_down: bool = False
    convergence: Convergence | None = None


def form_basis(azimuth_deg: np.ndarray, z: np.ndarray, use: np.ndarray) -> np.ndarray | None:
    """The global form's 12 functions at every target: n = 2, 3 Fourier terms whose amplitudes are quadratic in
    height (Legendre-like in ``z`` scaled to [-1, 1] over the ``use`` targets); None where the targets do not go
    round the shell (a gap in azimuth wider than :data:`FORM_MAX_GAP_DEG`) or are too few.  Taken once per
    reference: the rounds move the axis by millimetres, which moves the functions by nothing that matters."""
    rows = np.flatnonzero(use)
    gaps = np.diff(np.sort(np.r_[azimuth_deg[rows], azimuth_deg[rows].min(initial=0.0) + 360.0]))
    if len(rows) < FORM_MIN_TARGETS or gaps.max(initial=0.0) > FORM_MAX_GAP_DEG:
        return None
    lo, hi = z[rows].min(), z[rows].max()
    t = (2.0 * z - lo - hi) / max(hi - lo, 1e-9)
    theta = np.radians(azimuth_deg)
    heights = np.column_stack([np.ones_like(t), t, t * t - 1.0 / 3.0])
    return np.column_stack([f(k * theta)[:, None] * heights for k in HARMONICS for f in (np.cos, np.sin)])


def global_form(basis: np.ndarray | None, d: np.ndarray, use: np.ndarray) -> np.ndarray:
    """The shell's global form (:func:`form_basis`) fitted to ``d`` by iteratively reweighted least squares
    (Tukey's biweight on the robust scale) over the ``use`` targets (at most :data:`FORM_SAMPLE` of them, evenly
    taken: 12 coefficients need no more), with no bins, so that a target more or less does not move the form
    elsewhere; zero without a basis.

    Returns
    -------
    (n,) ndarray, the form at every target (same unit as ``d``)
    """
    if basis is None:
        return np.zeros(len(d))
    rows = np.flatnonzero(use)
    rows = rows[::max(1, int(np.ceil(len(rows) / FORM_SAMPLE)))]
    A, y, w = basis[rows], d[rows], np.ones(len(rows))
    coef = np.zeros(A.shape[1])
    for _ in range(FORM_ITERATIONS):
        Aw = A * w[:, None]
        coef = np.linalg.lstsq(Aw.T @ A, Aw.T @ y, rcond=None)[0]  # the 12 x 12 normal equations
        res = y - A @ coef
        scale = shell_zones.MAD_TO_SIGMA * np.median(np.abs(res - np.median(res)))
        if not scale > 0:
            break
        u = np.clip(res / (TUKEY * scale), -1.0, 1.0)
        w = (1.0 - u * u) ** 2  # the biweight
    return basis @ coef


def features(residual: np.ndarray, sigma: np.ndarray, neighbours: np.ndarray, use: np.ndarray) -> list[np.ndarray]:
    """Connected groups of one sign beyond :data:`GROW_SIGMA` sigma, split at separate peaks
    (:func:`pipeline.core.shell.zones.split_at_peaks`), holding at least
    :data:`pipeline.core.shell.zones.ZONE_MIN_TARGETS` targets beyond :data:`SEED_SIGMA` sigma."""
    with np.errstate(invalid="ignore"):
        t = np.abs(residual) / sigma
    labels = shell_zones.group_labels(use & (t > GROW_SIGMA), np.sign(residual), neighbours)
    labels = shell_zones.split_at_peaks(labels, residual, sigma, neighbours)  # one feature per peak
    seeds = np.bincount(labels[(labels >= 0) & (t > SEED_SIGMA)], minlength=labels.max() + 1)
    return shell_zones.split_groups(labels, seeds >= shell_zones.ZONE_MIN_TARGETS)


def _azimuths(X: np.ndarray, params: np.ndarray) -> np.ndarray:
    """Azimuths (deg) about the fitted axis from an arbitrary zero: the global form's phase is its own."""
    axis = hb.axis_direction(params[5], params[6])
    u = np.cross(axis, np.eye(3)[np.argmin(np.abs(axis))])
    return shell_frame.azimuths(X, params[0:3], axis, u / np.linalg.norm(u), clockwise=False)


def _state(X, blocks, cov: TargetCovariance, used, on_shell, form, basis, max_iterations, start=None, fit=None,
           sigma_d=None):
    """One round: the fit of the ``used`` targets less the global ``form`` (n, 3) found in the round before (the
    holes the zones leave must not let the ovalization pull the axis; ``fit`` given: that one), every target's
    deviation from it, the new global form (fitted robustly to every target on the shell: a lobe left out of the
    fit is still a lobe), the deviations less it, the form as a displacement along the normals, the form's
    functions (:func:`form_basis`, about the first round's axis), and the deviations' sigmas with the shared
    errors (given ``sigma_d``, those of the round before: they barely move between rounds, and only the features
    are sought with them; the precision of the final fit is :func:`_precision`)."""
    if fit is None:
        fit = hb.fit(X[used] - form[used], blocks[used], max_iterations=max_iterations, start=start)
    rho, z = hb.tower_coordinates(X, fit.params)
    d, _, _ = hb.orthogonal_distance(rho, z, fit.params[3], fit.params[4])
    if sigma_d is None:
        sigma_d = _precision(X, blocks, cov, used, fit)[2]
    if basis is None:
        basis = form_basis(_azimuths(X, fit.params), z, on_shell)
    h = global_form(basis, d, on_shell)
    return fit, d, sigma_d, d - h, h[:, None] * shell_precision.best_fit_field(X, fit.params).b, basis


def _precision(X, blocks, cov: TargetCovariance, used, fit):
    """The fit's gain, its deviations' propagation and their sigmas with the shared errors."""
    gain = shell_precision.fit_gain(X, blocks, fit, used, cov)
    propagation = Propagation(shell_precision.best_fit_field(X, fit.params), cov, gain)
    return gain, propagation, np.sqrt(propagation.variances())


def reference_fit(X: np.ndarray, blocks: np.ndarray, cov: TargetCovariance, on_shell: np.ndarray,
                  neighbours: np.ndarray, first: hb.Fit, max_iterations: int = hb.MAX_ITERATIONS) -> Reference:
    """The best fit of the shell outside its zones, and the zones (module docstring).

    Parameters
    ----------
    X : (n, 3) ndarray, m; blocks : (n, 3, 3) ndarray, m^2, the targets' covariance blocks (the fit's weights)
    cov : the targets' whole covariance; on_shell : (n,) bool, not excluded as isolated
    neighbours : (n, m) int ndarray, :func:`pipeline.core.shell.zones.shell_neighbours`
    first : the fit of every target on the shell (the first round's: :func:`pipeline.core.shell.fit.robust_fit`'s)

    Returns
    -------
    Reference
    """
    used, previous, rounds, converged, broke = on_shell.copy(), None, [], False, False
    form, basis, sigma_d = np.zeros_like(X), None, None
    for rnd in range(1, MAX_ROUNDS + 1):
        fit, d, sigma_d, residual, form, basis = _state(X, blocks, cov, used, on_shell, form, basis, max_iterations,
                                                        fit.params if rnd > 1 else None,
                                                        first if rnd == 1 else None, sigma_d)
        found = features(residual, sigma_d, neighbours, on_shell)
        inside = np.zeros(len(X), bool)
        for g in found:
            inside[g] = True
        rounds.append({"round": rnd, "points": int(used.sum()), "features": len(found),
                       "targets_in_features": int(inside.sum())})
        if inside.sum() > MAX_FEATURE_SHARE * on_shell.sum():
            broke, used, found = True, on_shell.copy(), []
            fit, d, _, residual, form, basis = _state(X, blocks, cov, used, on_shell, np.zeros_like(X), basis,
                                                      max_iterations, fit.params, first, sigma_d)
            break
        if previous is not None and np.sum(inside != previous) <= SETTLED_SHARE * on_shell.sum():
            converged = True
            break
        previous, used = inside, on_shell & ~inside
    gain, propagation, sigma_d = _precision(X, blocks, cov, used, fit)
    tests = shell_zones.mean_tests(found, d, propagation)
    keep = [t["statistic"] >= ZONE_TEST_SIGMA for t in tests]
    rejected = [t for t, k in zip(tests, keep) if not k]
    if rejected:  # a pattern of the network's errors: back into the fit, and no zone
        found = [g for g, k in zip(found, keep) if k]
        used = on_shell.copy()
        for g in found:
            used[g] = False
        fit, d, _, residual, form, basis = _state(X, blocks, cov, used, on_shell, form, basis, max_iterations,
                                                  fit.params, None, sigma_d)
        gain, propagation, sigma_d = _precision(X, blocks, cov, used, fit)
        tests = shell_zones.mean_tests(found, d, propagation)
    convergence = Convergence(converged or broke, len(rounds), MAX_ROUNDS, float(rounds[-1]["targets_in_features"]),
                              ROUND_CRITERION)
    return Reference(fit=fit, used=used, zones=found, zone_tests=tests, rejected=rejected, d=d, residual=residual,
                     sigma_d=sigma_d, gain=gain, propagation=propagation, rounds=rounds, broke_down=broke,
                     convergence=convergence)


def zone_rule() -> dict:
    """The zone rule and its numbers (``shape.json`` ``deformation_zone_rule``)."""
    return {"rule": (f"connected groups of neighbouring targets on the shell (each among the other's "
                     f"{shell_zones.NEIGHBOURS} nearest) deviating from the best fit, less its global form, by more "
                     f"than {GROW_SIGMA:g} sigma with one sign, with at least {shell_zones.ZONE_MIN_TARGETS} of them "
                     f"beyond {SEED_SIGMA:g} sigma, and a mean deviation beyond {ZONE_TEST_SIGMA:g} of its sigma with "
                     "the errors the targets share"),
            "sigma_level": SEED_SIGMA, "grow_sigma": GROW_SIGMA, "test_sigma": ZONE_TEST_SIGMA,
            "min_targets": shell_zones.ZONE_MIN_TARGETS, "neighbours": shell_zones.NEIGHBOURS}
