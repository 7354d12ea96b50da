"""The shell's robust fit and every point's deviations from the fitted surface and the design.

* :func:`robust_fit`: rounds of the Gauss-Helmert fit (:func:`pipeline.core.shell.hyperboloid.fit`) and
  the neighbour test of :func:`pipeline.core.shell.zones.local_test`: only a target that disagrees
  with its neighbours on the shell is excluded, the worst first; a coherent group of large
  deviations is the deformation the survey is for, and stays in the fit.
* :func:`point_deviations`: radial, linearised (``e / |grad e|``) and eq. 4.10/4.14 deviations.
* :func:`design_deviations`, :func:`edge_radii`: against the design meridian
  (:func:`pipeline.core.shell.design.design_radius`), placed on the fitted throat and axis.
* :func:`tolerance`: the allowed deviation and where it comes from.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import scipy.special

from ...errors import PipelineError
from . import hyperboloid as hb
from . import zones as shell_zones
from .design import design_radius

MAX_ROUNDS = 10  # robust rounds at most
MIN_POINTS = 8  # on the shell, after the exclusions
ROUND_CRITERION = ("a round excludes no point and takes none back; last_step: points excluded or taken back in "
                   "the last round")


@dataclass(frozen=True)
class RobustFit:
    """The final fit of :func:`robust_fit` and, of every point against it, rho, z, d, sigma_d.

    Attributes
    ----------
    fit : :class:`pipeline.core.shell.hyperboloid.Fit`, of the points not excluded
    excluded : (n,) bool ndarray
    rounds : list of dict (round, points, sigma0, robust_scale_mm, floor_mm, excluded, taken_back)
    rho, z : (n,) ndarrays, m, :func:`pipeline.core.shell.hyperboloid.tower_coordinates`
    d : (n,) ndarray, m, orthogonal deviation, outward positive
    sigma : (n,) ndarray, m, its sigma
    neighbours : (n, m) int ndarray, :func:`pipeline.core.shell.zones.shell_neighbours`
    test : :class:`pipeline.core.shell.zones.LocalTest` of every point against the final fit
    convergence : Convergence of the rounds
    distance_convergence : Convergence of the orthogonal distances of the last round
    """

    fit: hb.Fit
    excluded: np.ndarray
    rounds: list
    rho: np.ndarray
    z: np.ndarray
    d: np.ndarray
    sigma: np.ndarray
    neighbours: np.ndarray
    test: shell_zones.LocalTest
    convergence: hb.Convergence
    distance_convergence: hb.Convergence


def robust_fit(X: np.ndarray, cov: np.ndarray, k: float, up=None, max_rounds: int = MAX_ROUNDS,
               max_iterations: int = hb.MAX_ITERATIONS) -> RobustFit:
    """Fit, exclude the isolated points off the shell, fit again, until the excluded are those failing.

    Each round fits the points not excluded, computes every point's deviation and
    :func:`pipeline.core.shell.zones.local_test` against its neighbours on the shell (found once,
    on the first fit); of the points in the fit that fail, the worst go (``|d - median|`` down to a
    quarter of the largest: a gross outlier tilts the fit, which moves the others' deviations), and
    an excluded point that passes against the new fit is taken back.

    Parameters
    ----------
    X : (n, 3) ndarray, m
    cov : (n, 3, 3) ndarray, m^2
    k : float, sigma level of the neighbour test (``[fit] outlier_k``; ``np.inf``: no exclusion)
    up : as :func:`pipeline.core.shell.hyperboloid.fit`
    max_rounds : int
    max_iterations : int, Gauss-Helmert iterations per round

    Returns
    -------
    RobustFit; ``convergence.converged`` is False when ``max_rounds`` ran out with the excluded
    still changing (those of the last round are then excluded but were in the fit).

    Raises
    ------
    PipelineError when fewer than 8 points remain; ValueError, LinAlgError from the fit.
    """
    excluded = np.zeros(len(X), bool)
    rounds, neighbours, converged = [], None, False
    for rnd in range(1, max_rounds + 1):
        keep = ~excluded
        on_shell = (X, cov) if keep.all() else (X[keep], cov[keep])  # no copy of 1e6 covariances
        result = hb.fit(*on_shell, up=up, max_iterations=max_iterations)
        rho, z = hb.tower_coordinates(X, result.params)
        d, _, distance_convergence = hb.orthogonal_distance(rho, z, result.params[3], result.params[4])
        sigma = hb.normal_deviation_sigma(X, cov, result)
        if neighbours is None:
            neighbours = shell_zones.shell_neighbours(X, result.params)
        test = shell_zones.local_test(d, sigma, neighbours, keep, k)
        new = test.fails & keep
        back = excluded & ~test.fails & (test.count > 0)
        if new.any():
            size = np.abs(test.residual)
            new &= size >= size[new].max() / 4  # the worst first
        rounds.append({"round": rnd, "points": int(keep.sum()), "sigma0": result.sigma0,
                       "robust_scale_mm": test.robust_scale * 1e3, "floor_mm": test.floor * 1e3,
                       "excluded": int(new.sum()), "taken_back": int(back.sum())})
        if not (new.any() or back.any()):
            converged = True
            break
        excluded = (excluded & ~back) | new
        if (~excluded).sum() < MIN_POINTS:
            raise PipelineError(f"fewer than {MIN_POINTS} points remain on the shell after excluding outliers",
                                file="calibrate/points.parquet")
    last = rounds[-1]
    convergence = hb.Convergence(converged, len(rounds), max_rounds, float(last["excluded"] + last["taken_back"]),
                                 ROUND_CRITERION)
    return RobustFit(fit=result, excluded=excluded, rounds=rounds, rho=rho, z=z, d=d, sigma=sigma,
                     neighbours=neighbours, test=test, convergence=convergence,
                     distance_convergence=distance_convergence)


def on_reference(robust: RobustFit, reference, X: np.ndarray) -> RobustFit:
    """The robust fit's record with the reference fit in its place
    (:func:`pipeline.core.shell.reference.reference_fit`): every point's tower coordinates and deviation from it,
    and the deviation's sigma with the shared errors; the exclusions and their test stay those of the rounds."""
    rho, z = hb.tower_coordinates(X, reference.fit.params)
    d, _, distance_convergence = hb.orthogonal_distance(rho, z, reference.fit.params[3], reference.fit.params[4])
    return dataclasses.replace(robust, fit=reference.fit, rho=rho, z=z, d=d, sigma=reference.sigma_d,
                               distance_convergence=distance_convergence)


@dataclass(frozen=True)
class PointDeviations:
    """Deviations of every point from the fitted surface beside the exact orthogonal one.

    Attributes
    ----------
    radial : (n,) ndarray, m, horizontal, outward positive
    linearised : (n,) ndarray, m, ``e / |grad e|`` (the first-order distance)
    v : (n, 3) ndarray, m, eq. 4.10: the smallest v'Wv that puts X + v on the surface
    correction_length : (n,) ndarray, m, eq. 4.14 signed outward
    convergence : Convergence of :func:`pipeline.core.shell.hyperboloid.corrections`
    """

    radial: np.ndarray
    linearised: np.ndarray
    v: np.ndarray
    correction_length: np.ndarray
    convergence: hb.Convergence


def point_deviations(X: np.ndarray, cov: np.ndarray, params: np.ndarray, rho: np.ndarray,
                     z: np.ndarray) -> PointDeviations:
    """Radial, linearised and eq. 4.10/4.14 deviations.

    Parameters
    ----------
    X : (n, 3) ndarray, m; cov : (n, 3, 3) ndarray, m^2; params : (7,) ndarray, the fit
    rho, z : (n,) ndarrays, m, the points' tower coordinates
    """
    radial = hb.radial_deviation(rho, z, params[3], params[4])
    e, B, _ = hb.condition(X, params)
    linear = e / np.linalg.norm(B, axis=1)  # first-order distance e / |grad e|
    v, convergence = hb.corrections(X, cov, params)  # eq. 4.10: X + v on the surface, v' W v smallest
    d_414 = np.sign(e) * np.linalg.norm(v, axis=1)  # eq. 4.14, signed outward (e > 0 outside)
    return PointDeviations(radial=radial, linearised=linear, v=v, correction_length=d_414, convergence=convergence)


def design_deviations(design, rho: np.ndarray, z: np.ndarray, table_heights=None, table_radii=None):
    """Deviations from the design meridian placed on the fitted throat centre and axis.

    Parameters
    ----------
    design : :class:`pipeline.io.settings.Design`
    rho, z : (n,) ndarrays, m, tower coordinates of the fitted surface
    table_heights, table_radii : (k,) ndarrays, m, the meridian table (shape = "meridian-table")

    Returns
    -------
    radial : (n,) ndarray, m, horizontal; normal : (n,) ndarray, m, along the design surface's
    normal (both outward positive); (None, None) without a design shape
    """
    R_design, slope = design_radius(design, z, table_heights, table_radii)
    if R_design is None:
        return None, None
    radial = rho - R_design
    return radial, radial / np.sqrt(1.0 + slope ** 2)


def edge_radii(params: np.ndarray, design, table_heights=None, table_radii=None) -> dict:
    """Radii (m) of the fitted surface, and of the design, at the design's bottom and top heights:
    ``base_radius_m``, ``design_base_radius_m``, ``top_radius_m``, ``design_top_radius_m`` (those
    the design's heights allow)."""
    out = {}
    if design.throat_height is None:
        return out
    for name, height in (("base", design.bottom_height), ("top", design.top_height)):
        if height is not None:
            zz = float(height) - float(design.throat_height)
            out[f"{name}_radius_m"] = float(hb.radius_at(zz, params[3], params[4]))
            R_design, _ = design_radius(design, np.array([zz]), table_heights, table_radii)
            if R_design is not None:
                out[f"design_{name}_radius_m"] = float(R_design[0])
    return out


def exceedance(deviation_mm: np.ndarray, sigma_mm: np.ndarray, tolerance_mm: float, confidence: float):
    """Beyond and possibly beyond the tolerance, with the deviation's uncertainty.

    ``k`` is the one-sided normal quantile of ``confidence`` (1.645 at 95 %).  A target is *beyond* where
    ``|d| - k sigma > tol`` (the tolerance is exceeded at that confidence), *possibly beyond* where the
    tolerance lies within ``|d| -+ k sigma``; else within.

    Returns
    -------
    beyond, possibly : (n,) bool arrays; k : float
    """
    k = float(scipy.special.ndtri(confidence))  # the normal quantile (scipy.stats: 0.35 s more to import)
    size = np.abs(np.asarray(deviation_mm, float))
    sigma = np.asarray(sigma_mm, float)
    beyond = size - k * sigma > tolerance_mm
    possibly = ~beyond & (size + k * sigma > tolerance_mm)
    return beyond, possibly, k


def tolerance(tolerance_settings, design) -> tuple[float, str]:
    """Allowed deviation from design (mm) and where it comes from.

    ``[tolerance] deviation_mm`` where given; else the smaller of half the wall thickness and
    100 mm (Gould & Kraetzig, Cooling Tower Structures); else 100 mm.

    Parameters
    ----------
    tolerance_settings : :class:`pipeline.io.settings.Tolerance`
    design : :class:`pipeline.io.settings.Design` (``wall_thickness``, m)
    """
    if tolerance_settings.deviation_mm is not None:
        return float(tolerance_settings.deviation_mm), (tolerance_settings.source
                                                         or "project.toml [tolerance] deviation_mm")
    if design.wall_thickness is not None:
        value = min(0.5 * float(design.wall_thickness) * 1e3, 100.0)
        return value, ("default: the smaller of half the wall thickness and 100 mm (Gould & Kraetzig, Cooling "
                       "Tower Structures); configurable in [tolerance]")
    return 100.0, "default: 100 mm (no wall thickness given; Gould & Kraetzig); configurable in [tolerance]"
