"""Stage 3, calibrate: simultaneous self-calibration and block triangulation (section 3, ETALON).

The triangulate stage's block, adjusted again with the observation equations
3.1: lens distortion K1, K2, K3 (radial) and P1, P2 (decentering) per camera,
shared by its stations, and only the constraints F1, F2 per station, so that
c, xp, yp of every photograph are free and absorbed in its projective
parameters (``[calibration] interior = "per-station"``, the paper's and the
default).  ``interior = "per-camera"`` ties all stations of a camera to one
c, xp, yp (F3..F5 of each station hold them, weight k).  The normal equations
are reduced to the (5 + 11m) system of eq. 3.7 over the 3x3 point blocks,
back-substituted (eq. 3.8); sigma0 from eq. 3.9.  A-priori knowledge enters as
observations (eq. 3.3).  Model: :mod:`pipeline.core.block.selfcal`; setup and results:
:mod:`pipeline.core.block.calibration`; rounds: :mod:`pipeline.core.block.adjustment`.

Reads ``<build>/import/``, ``<build>/triangulate/`` and the ``[adjustment]``,
``[calibration]`` and ``[camera.*]`` settings; writes ``<build>/calibrate/``:
points.parquet, stations.parquet, station_covariance.parquet, residuals.parquet, summary.json.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
import pandas as pd
import threadpoolctl

from ..core.block import adjustment as blocks
from ..core.block import quality
from ..core.block import calibration, intersection
from ..core.block.datum import SHAPE_MODES
from ..core.camera.distortion import TERMS
from ..io import blocks as block_io
from ..io.paths import BuildPaths
from ..io.settings import Settings, load_settings

log = logging.getLogger("pipeline.calibrate")

SETTINGS = ("adjustment", "calibration", "camera")  # the tables of project.toml this stage reads


def setup_of(settings: Settings, station_camera: np.ndarray) -> calibration.CalibrationSetup:
    """The calibration's setup from the settings: cameras in station order of first use."""
    cameras = tuple(pd.unique(station_camera))
    cams = [settings.camera[name] for name in cameras]
    nan = float("nan")

    def value(v):
        return nan if v is None else v

    return calibration.CalibrationSetup(
        cameras=cameras, terms=tuple(i for i, t in enumerate(TERMS) if t in settings.calibration.distortion),
        per_camera=settings.calibration.interior == "per-camera",
        apriori=np.array([[getattr(c, t) for t in TERMS] for c in cams], float).reshape(-1, 5),
        apriori_sigma=np.array([[value(c.distortion_sigma(t)) for t in TERMS] for c in cams], float).reshape(-1, 5),
        interior_sigma=np.array([[value(c.sigma_principal_distance)] + [value(c.sigma_principal_point)] * 2
                                 for c in cams], float).reshape(-1, 3),
        correlation_limit=float(settings.calibration.correlation_limit),
        at_adjusted=settings.calibration.distortion_at == "adjusted")


def _summary(out: dict, cal: dict, setup: calibration.CalibrationSetup, start: float) -> dict:
    first = cal["cameras"][setup.cameras[0]]
    summary = out["summary"]
    for t in TERMS:
        summary[t] = first[t]
        summary[f"sigma_{t}"] = first[f"sigma_{t}"]
    return summary | {
        "interior": "per-camera" if setup.per_camera else "per-station",
        "distortion_terms": [TERMS[t] for t in setup.terms],
        "distortion_at": ("adjusted image coordinates (Gauss-Helmert)" if setup.at_adjusted
                          else "measured image coordinates (the paper's observation equations)"),
        "distortion_units": "eq. 3.1, correction added to measured plate coordinates (mm, x right, y up, "
                            "from the principal point): K1 mm^-2, K2 mm^-4, K3 mm^-6, P1 and P2 mm^-1",
        "cameras": cal["cameras"],
        "interior_over_stations": block_io.interior_spread(out["stations"]),
        "calibration_parameters": cal["parameters"],
        "correlation": cal["correlation"],
        "correlation_limit": setup.correlation_limit,
        "warnings": cal["warnings"],
        "time_total_s": time.perf_counter() - start,
    }


def run(tables: dict, triangulated: dict, settings: Settings) -> dict:
    """Calibrate a block from the import tables and the triangulate stage's tables; returns the output tables."""
    with threadpoolctl.threadpool_limits(1):
        start = time.perf_counter()
        block, obs = block_io.load_block(tables, settings.adjustment)
        a_mm, X_m = block_io.start_values(block, triangulated["stations"], triangulated["points"])
        # points the triangulate stage rejected whole (often at the image edges, where the lens
        # distortion it does not model is largest) are intersected again: this stage tests them itself
        missing = ~np.all(np.isfinite(X_m), axis=1)
        if missing.any():
            X_m[missing] = intersection.intersect(block, a_mm, np.flatnonzero(missing))[missing]
        setup = setup_of(settings, block.station_camera)
        norm = blocks.normalisation(block, X_m)
        result = blocks.adjust_block(block, norm, calibration.selfcal_model(block, norm, setup), a_mm, X_m,
                                     calibration.start_globals(block, setup, a_mm), quadratic_stop=False,
                                     shape_modes=SHAPE_MODES)
        cal = calibration.calibration_results(result, setup, block.nominal_c)
        out = block_io.block_tables("calibrate", block, obs, result, {})
        cal["warnings"] = out["summary"]["warnings"] + cal["warnings"]
        out["summary"] = _summary(out, cal, setup, start)
        stations = out["stations"]
        cov = out["station_covariance"][block_io.DLT_NAMES].to_numpy().reshape(len(stations), 11, 11)
        sig = calibration.station_interior_sigmas(stations[block_io.DLT_NAMES].to_numpy(), cov)
        out["stations"] = stations.assign(sigma_c=sig[:, 0], sigma_xp=sig[:, 1], sigma_yp=sig[:, 2])
        for w in cal["warnings"]:
            log.warning("%s", w)
        return out


def main(project_dir: Path, build_dir: Path) -> dict:
    paths = BuildPaths(build_dir)
    settings = load_settings(Path(project_dir) / "project.toml", SETTINGS)
    tables = block_io.read_import(paths.import_)
    out = run(tables, block_io.read_block(paths.triangulate), settings)
    quality.check_scale(out["summary"])
    block_io.write_block(paths.calibrate, out, tables["inputs"])
    s = out["summary"]
    block_io.warn_if_not_converged("calibrate", s, log)
    log.info("calibrate: sigma0 %.3f, %d iterations, RMS residual %.1f um, %d of %d observations rejected; "
             "K1 %.3e, K2 %.3e, K3 %.3e, P1 %.3e, P2 %.3e", s["sigma0"], s["iterations"], s["rms_residual_um"],
             s["observations_rejected"], s["observations"], *(s[t] for t in TERMS))
    return out
