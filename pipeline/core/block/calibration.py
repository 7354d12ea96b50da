"""The self-calibrating block of section 3 (ETALON): its setup, starting values and results.

:class:`CalibrationSetup` says, per camera, which terms of eq. 3.1 are
estimated, their a-priori values and sigmas, and whether c, xp, yp are per camera
or per station.  :func:`selfcal_model` builds the observation model of
:mod:`pipeline.core.block.selfcal` for all observations of a block, with the a-priori
values as observations (eq. 3.3); :func:`start_globals` gives the starting
global parameters; :func:`calibration_results` reads K1..P2, the camera
interior, their sigmas and correlations off an adjusted block and says which
the network does not determine; :func:`station_interior_sigmas` propagates each
station's DLT covariance to c, xp, yp (eq. 3.10, 3.11).

Units: the setup is in the mm-based units of eq. 3.1; the model works in the
normalised units of :mod:`pipeline.core.block.dlt` (:func:`pipeline.core.camera.distortion.term_scales`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..camera import geometry
from .adjustment import Block, BlockResult, model_inputs
from ..covariance import numeric_jacobian, propagate
from ..camera.distortion import TERMS, term_scales
from .selfcal import INTERIOR, SelfCalibrationModel, global_column


@dataclass(frozen=True)
class CalibrationSetup:
    """What the calibration estimates, per camera (cameras in station order of first use).

    terms : indices into :data:`pipeline.core.camera.distortion.TERMS` of the terms estimated
    per_camera : one c, xp, yp per camera (True) or per photograph (False, the paper's)
    apriori : (n_cameras, 5) a-priori K1..P2 (mm-based); held at these when not estimated
    apriori_sigma : (n_cameras, 5) their sigmas, NaN where free
    interior_sigma : (n_cameras, 3) a-priori sigmas of c, xp, yp (mm), NaN where free
    correlation_limit : warn when two calibration parameters correlate beyond this
    at_adjusted : eq. 3.1 on the adjusted image coordinates (True) or at the measured ones
        (:class:`pipeline.core.block.selfcal.SelfCalibrationModel`, ``adjusted``)
    """

    cameras: tuple
    terms: tuple
    per_camera: bool
    apriori: np.ndarray
    apriori_sigma: np.ndarray
    interior_sigma: np.ndarray
    correlation_limit: float
    at_adjusted: bool = True

    def station_cameras(self, block: Block) -> np.ndarray:
        """(m,) camera index of every station."""
        index = {name: k for k, name in enumerate(self.cameras)}
        return np.array([index[c] for c in block.station_camera], np.int64)


def _priors(block: Block, setup: CalibrationSetup, station_camera: np.ndarray, c0: float) -> list:
    """A-priori observations of the global parameters: (column, value, sigma), normalised."""
    scales = term_scales(c0)
    priors = []
    for k in range(len(setup.cameras)):
        for i in range(len(TERMS)):
            if i in setup.terms and np.isfinite(setup.apriori_sigma[k, i]):
                priors.append((global_column(k, i, setup.terms, setup.per_camera), setup.apriori[k, i] * scales[i],
                               setup.apriori_sigma[k, i] * scales[i]))
        if setup.per_camera:  # the nominal interior of the import's camera table, as per station
            nominal = block.interior[station_camera == k][0]
            for i in range(3):
                if np.isfinite(setup.interior_sigma[k, i]):
                    priors.append((global_column(k, i, setup.terms, True, interior=True), nominal[i] / c0,
                                   setup.interior_sigma[k, i] / c0))
    return priors


def selfcal_model(block: Block, norm, setup: CalibrationSetup) -> SelfCalibrationModel:
    """The self-calibration model (eq. 3.1, F1 and F2, or F1..F5 per camera) for all observations."""
    base = model_inputs(block, norm)
    station_camera = setup.station_cameras(block)
    scales = term_scales(norm.c0)
    held = setup.apriori * scales
    interior_sigma = np.full((len(block.station_ids), 3), np.inf)
    for k in range(len(setup.cameras)):
        rows = station_camera == k
        for i in range(3):
            if np.isfinite(setup.interior_sigma[k, i]):
                interior_sigma[rows, i] = setup.interior_sigma[k, i] / norm.c0
    return SelfCalibrationModel(
        base["xy"], base["whiten"], base["interior"], base["constraint_sigma"], station_camera, len(setup.cameras),
        setup.terms, setup.per_camera, held, priors=_priors(block, setup, station_camera, norm.c0),
        interior_sigma=None if setup.per_camera else interior_sigma, control=base["control"],
        distances=base["distances"], adjusted=setup.at_adjusted)


def start_globals(block: Block, setup: CalibrationSetup, a_mm: np.ndarray) -> np.ndarray:
    """Initial global parameters (normalised): a-priori distortion, the stations' mean interior (per camera)."""
    scales = term_scales(block.nominal_c)
    out = []
    for k, name in enumerate(setup.cameras):
        out += [setup.apriori[k, t] * scales[t] for t in setup.terms]
        if setup.per_camera:
            rows = np.flatnonzero(block.station_camera == name)
            phys = [geometry.physical_from_dlt(a_mm[i]) for i in rows]
            c0 = block.nominal_c
            out += [np.mean([p["c"] for p in phys]) / c0, np.mean([p["xp"] for p in phys]) / c0,
                    np.mean([p["yp"] for p in phys]) / c0]
    return np.array(out, float)


def _camera_entry(model, extra, sig, k, setup, c0, names, values, sigmas, prefix):
    """K1..P2 (and c, xp, yp per camera) of camera ``k`` with sigmas; appends the estimated ones to the lists."""
    scales = term_scales(c0)
    entry = {}
    coef = model.coefficients(extra)[k] / scales
    for i, t in enumerate(TERMS):
        estimated = i in setup.terms
        col = model.term_column(k, i) if estimated else None
        entry[t] = float(coef[i])
        entry[f"sigma_{t}"] = float(sig[col] / scales[i]) if estimated else None
        entry[f"{t}_estimated"] = estimated
        if estimated:
            names.append(prefix + t)
            values.append(coef[i])
            sigmas.append(sig[col] / scales[i])
    if setup.per_camera:
        interior = model.camera_interior(extra)[k] * c0
        for i, q in enumerate(INTERIOR):
            col = model.interior_column(k, i)
            entry[q] = float(interior[i])
            entry[f"sigma_{q}"] = float(sig[col] * c0)
            names.append(prefix + q)
            values.append(interior[i])
            sigmas.append(sig[col] * c0)
    return entry


def _determinability_warnings(names, values, sigmas, corr, limit) -> list[str]:
    warnings = []
    g = len(names)
    for i in range(g):
        for j in range(i + 1, g):
            if abs(corr[i, j]) > limit:
                warnings.append(f"{names[i]} and {names[j]} correlate at {corr[i, j]:+.3f} (limit {limit}): the "
                                "network does not separate them; consider removing one from [calibration] "
                                "distortion (K3, or P1 and P2)")
    for name, v, s in zip(names, values, sigmas):
        if name.split(".")[-1] in TERMS and s > abs(v):
            warnings.append(f"{name} = {v:.3e} is smaller than its sigma {s:.1e}: not determined by the network "
                            "(not significant); consider removing it from [calibration] distortion")
    return warnings


def calibration_results(result: BlockResult, setup: CalibrationSetup, c0: float) -> dict:
    """K1..P2, camera interior, their sigmas, correlation matrix and determinability warnings.

    Returns
    -------
    dict with ``cameras`` (name -> values and sigmas, mm-based units), ``parameters`` (names of the
    estimated globals), ``correlation`` (their correlation matrix, nested lists) and ``warnings``.
    """
    sol, model = result.solution, result.model
    m, p = sol.topo.n_stations, model.p
    g = model.g
    C = sol.C_reduced[p * m:p * m + g, p * m:p * m + g] * sol.sigma0 ** 2
    sig = np.sqrt(np.diag(C))
    corr = C / np.outer(sig, sig)
    names, values, sigmas = [], [], []
    cameras = {}
    for k, cam in enumerate(setup.cameras):
        prefix = f"{cam}." if len(setup.cameras) > 1 else ""
        cameras[cam] = _camera_entry(model, sol.extra, sig, k, setup, c0, names, values, sigmas, prefix)
    warnings = _determinability_warnings(names, values, sigmas, corr, setup.correlation_limit)
    return {"cameras": cameras, "parameters": names, "correlation": corr.tolist(), "warnings": warnings}


def _interior_of(a: np.ndarray) -> np.ndarray:
    phys = geometry.physical_from_dlt(a)
    return np.array([phys[q] for q in INTERIOR])


def station_interior_sigmas(a_mm: np.ndarray, cov_mm: np.ndarray) -> np.ndarray:
    """(m, 3) sigma of c, xp, yp per station from its (11, 11) DLT covariance (eq. 3.10, 3.11 differentiated).

    Parameters
    ----------
    a_mm : (m, 11) DLT parameters, mm / m; cov_mm : (m, 11, 11) their covariances
    """
    sig = np.empty((len(a_mm), 3))
    for s in range(len(a_mm)):
        J = numeric_jacobian(_interior_of, a_mm[s])
        sig[s] = np.sqrt(np.maximum(np.diag(propagate(J, cov_mm[s])), 0.0))
    return sig
