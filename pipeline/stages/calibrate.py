"""Stage 3, calibrate: simultaneous self-calibration and block triangulation (section 3, ETALON).

The triangulate stage's block, adjusted again with the observation equations
3.1: lens distortion K1, K2, K3 (radial) and P1, P2 (decentering) per camera,
shared by its stations, and only the constraints F1, F2 per station, so that
c, xp, yp of every photograph are free and absorbed in its projective
parameters (``[calibration] interior = "per-station"``, the paper's and the
default: it assumes nothing about the camera staying unchanged between
exposures).  ``interior = "per-camera"`` ties all stations of a camera to one
c, xp, yp (F3..F5 of each station hold them, weight k) for a camera that was
not refocused.  The normal equations are reduced to the (5 + 11m) system of
eq. 3.7 (5 or 8 global parameters per camera) over the 3x3 point blocks
(:mod:`pipeline.normals`), back-substituted (eq. 3.8); sigma0 from eq. 3.9.

A-priori knowledge enters as observations (eq. 3.3): control coordinates with
their sigmas, and the camera's a-priori K1..P2, c, xp, yp where the camera
table gives their sigmas.  Interior and exterior orientation per station are
recovered from the projective parameters (eq. 3.10-3.12).

Starts from the triangulate stage's solution; blunder rounds, datum and
precision as there (:mod:`pipeline.adjust`).

Reads ``<build>/import/`` and ``<build>/triangulate/``; writes
``<build>/calibrate/``: points.parquet, stations.parquet,
station_covariance.parquet, residuals.parquet, summary.json.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
import pandas as pd
import threadpoolctl

from ..core import geometry

from ..core import orientation

from ..core import selfcal

from . import triangulate
from ..errors import PipelineError
from ..io.tables import read_parquet

log = logging.getLogger("pipeline.calibrate")

STAGE = "calibrate"


def settings_of(block: triangulate.Block) -> dict:
    """Cameras (in station order of first use), terms, interior mode and a-priori values from the config."""
    cal = block.config["calibration"]
    cameras = list(pd.unique(block.interior["camera"]))
    terms = [selfcal.TERMS.index(t) for t in selfcal.TERMS if t in cal["distortion"]]
    return {"cameras": cameras, "terms": terms, "per_camera": cal["interior"] == "per-camera",
            "camera": {name: block.config["camera"][name] for name in cameras},
            "correlation_limit": float(cal["correlation_limit"])}


def model_factory(block: triangulate.Block, settings: dict):
    """A ``make_model`` for :func:`pipeline.triangulate.adjust_block`: the self-calibration model."""
    cam_index = {name: k for k, name in enumerate(settings["cameras"])}
    station_camera = block.interior["camera"].map(cam_index).to_numpy()

    def make_model(block, norm, keep, point_map):
        base = triangulate.build_model(block, norm, (0, 1), keep, point_map)
        scales = selfcal.term_scales(norm.c0)
        held = np.zeros((len(cam_index), 5))
        interior_sigma = np.full((len(block.station_ids), 3), np.inf)
        priors = []
        for name, k in cam_index.items():
            cam = settings["camera"][name]
            held[k] = [cam[t] * scales[i] for i, t in enumerate(selfcal.TERMS)]
            rows = station_camera == k
            if cam["sigma_principal_distance"] is not None:
                interior_sigma[rows, 0] = cam["sigma_principal_distance"] / norm.c0
            if cam["sigma_principal_point"] is not None:
                interior_sigma[rows, 1:] = cam["sigma_principal_point"] / norm.c0
        model = selfcal.SelfCalibrationModel(
            base.xy, base.whiten, base.interior, base.constraint_sigma, station_camera, len(cam_index),
            settings["terms"], settings["per_camera"], held,
            interior_sigma=None if settings["per_camera"] else interior_sigma,
            control=base.control, distances=base.distances)
        for name, k in cam_index.items():
            cam = settings["camera"][name]
            for i, t in enumerate(selfcal.TERMS):
                if i in settings["terms"] and cam[f"sigma_{t}"] is not None:
                    priors.append((model.term_column(k, i), cam[t] * scales[i], cam[f"sigma_{t}"] * scales[i]))
            if settings["per_camera"]:  # the nominal interior of the import's camera table, as per station
                nominal = block.interior.loc[station_camera == k, ["c", "xp", "yp"]].to_numpy()[0]
                sig = [cam["sigma_principal_distance"]] + [cam["sigma_principal_point"]] * 2
                for i in range(3):
                    if sig[i] is not None:
                        priors.append((model.interior_column(k, i), nominal[i] / norm.c0, sig[i] / norm.c0))
        model.priors = priors
        model.n_prior_observations = len(priors)
        return model

    return make_model


def start_globals(block: triangulate.Block, settings: dict, a_mm: np.ndarray) -> tuple[np.ndarray, float]:
    """Initial global parameters (normalised): a-priori distortion, the stations' mean interior."""
    c0 = float(np.median(block.interior["c"]))
    scales = selfcal.term_scales(c0)
    out = []
    for name in settings["cameras"]:
        cam = settings["camera"][name]
        out += [cam[selfcal.TERMS[t]] * scales[t] for t in settings["terms"]]
        if settings["per_camera"]:
            rows = np.flatnonzero(block.interior["camera"].to_numpy() == name)
            phys = [geometry.physical_from_dlt(a_mm[i]) for i in rows]
            out += [np.mean([p["c"] for p in phys]) / c0, np.mean([p["xp"] for p in phys]) / c0,
                    np.mean([p["yp"] for p in phys]) / c0]
    return np.array(out, float), c0


def read_triangulated(build_dir: Path) -> dict:
    """The triangulate stage's stations and points tables."""
    folder = Path(build_dir) / "triangulate"
    if not (folder / "points.parquet").is_file():
        raise PipelineError("the triangulate stage has not run (make triangulate)", file=folder / "points.parquet")
    return {name: read_parquet(folder / f"{name}.parquet") for name in ("stations", "points")}


def start_values(block: triangulate.Block, stations: pd.DataFrame, points: pd.DataFrame,
                 where="triangulate/stations.parquet"):
    """DLT parameters (m, 11) and points (n, 3; NaN where not triangulated) in the block's order."""
    row = pd.Index(stations["station"]).get_indexer(block.station_ids)
    if (row < 0).any():
        raise PipelineError("station of the import is not in the triangulate stage's output (run make "
                            "triangulate again)", file=where, column="station", value=block.station_ids[row < 0][0])
    a = stations[[f"a{i + 1}" for i in range(11)]].to_numpy()[row]
    row = pd.Index(points["point"]).get_indexer(block.point_ids)
    have = row >= 0
    X = np.full((len(block.point_ids), 3), np.nan)
    X[have] = points[["X", "Y", "Z"]].to_numpy()[row[have]]
    # points the triangulate stage rejected whole (often at the image edges, where the lens
    # distortion it does not model is largest) are intersected again: this stage tests them itself
    missing = ~have
    if missing.any():
        X[missing] = intersect(a, block.obs, np.flatnonzero(missing), len(block.point_ids))[missing]
    return a, X


def intersect(a: np.ndarray, obs: pd.DataFrame, wanted: np.ndarray, n_points: int,
              max_condition: float = 1e8) -> np.ndarray:
    """Linear forward intersection (eq. 2.2 multiplied out) of the points ``wanted``; NaN where not possible.

    Each ray gives ``(a1 - x a9) X + (a2 - x a10) Y + (a3 - x a11) Z = x - a4`` and the same in y;
    the 3x3 normal equations of every point are summed and solved at once.
    """
    sel = obs["point_index"].isin(wanted).to_numpy()
    s_idx = obs["station_index"].to_numpy()[sel]
    p_idx = obs["point_index"].to_numpy()[sel]
    x, y = obs["x"].to_numpy()[sel], obs["y"].to_numpy()[sel]
    A = a[s_idx]
    rows = np.concatenate([A[:, 0:3] - x[:, None] * A[:, 8:11], A[:, 4:7] - y[:, None] * A[:, 8:11]])
    rhs = np.concatenate([x - A[:, 3], y - A[:, 7]])
    pts = np.concatenate([p_idx, p_idx])
    N = np.zeros((n_points, 3, 3))
    b = np.zeros((n_points, 3))
    np.add.at(N, pts, rows[:, :, None] * rows[:, None, :])
    np.add.at(b, pts, rows * rhs[:, None])
    rays = np.bincount(p_idx, minlength=n_points)
    X = np.full((n_points, 3), np.nan)
    ok = rays >= 2
    ok[ok] = np.linalg.cond(N[ok]) < max_condition
    X[ok] = np.linalg.solve(N[ok], b[ok][:, :, None])[:, :, 0]
    # rays meeting at too small an angle (one camera site) do not intersect
    centres = np.stack([geometry.physical_from_dlt(row)["centre"] for row in a])
    X[triangulate.ray_spread(X, centres, s_idx, p_idx, n_points) < orientation.MIN_RAY_ANGLE / 2] = np.nan
    return X


def calibration_results(result: dict, settings: dict, c0: float) -> dict:
    """K1..P2, camera interior, their sigmas, correlation matrix and determinability warnings."""
    sol, model = result["solution"], result["model"]
    m, p = sol.topo.n_stations, model.p
    scales = selfcal.term_scales(c0)
    g = model.g
    C = sol.C_reduced[p * m:p * m + g, p * m:p * m + g] * sol.sigma0 ** 2
    sig = np.sqrt(np.diag(C))
    corr = C / np.outer(sig, sig)
    names, values, sigmas = [], [], []
    cameras = {}
    warnings = []
    for k, cam in enumerate(settings["cameras"]):
        entry = {}
        coef = model.coefficients(sol.extra)[k] / scales
        for i, t in enumerate(selfcal.TERMS):
            estimated = i in settings["terms"]
            col = model.term_column(k, i) if estimated else None
            entry[t] = float(coef[i])
            entry[f"sigma_{t}"] = float(sig[col] / scales[i]) if estimated else None
            entry[f"{t}_estimated"] = estimated
            if estimated:
                names.append(f"{cam}.{t}" if len(settings["cameras"]) > 1 else t)
                values.append(coef[i])
                sigmas.append(sig[col] / scales[i])
        if settings["per_camera"]:
            interior = model.camera_interior(sol.extra)[k] * c0
            for i, q in enumerate(selfcal.INTERIOR):
                col = model.interior_column(k, i)
                entry[q] = float(interior[i])
                entry[f"sigma_{q}"] = float(sig[col] * c0)
                names.append(f"{cam}.{q}" if len(settings["cameras"]) > 1 else q)
                values.append(interior[i])
                sigmas.append(sig[col] * c0)
        cameras[cam] = entry
    limit = settings["correlation_limit"]
    for i in range(g):
        for j in range(i + 1, g):
            if abs(corr[i, j]) > limit:
                warnings.append(f"{names[i]} and {names[j]} correlate at {corr[i, j]:+.3f} (limit {limit}): the "
                                "network does not separate them; consider removing one from [calibration] "
                                "distortion (K3, or P1 and P2)")
    for name, v, s in zip(names, values, sigmas):
        if name.split(".")[-1] in selfcal.TERMS and s > abs(v):
            warnings.append(f"{name} = {v:.3e} is smaller than its sigma {s:.1e}: not determined by the network "
                            "(not significant); consider removing it from [calibration] distortion")
    return {"cameras": cameras, "parameters": names, "correlation": corr.tolist(), "warnings": warnings}


def interior_spread(stations: pd.DataFrame) -> dict:
    """Per camera: mean and spread (standard deviation) of c, xp, yp over its stations (eq. 3.10, 3.11)."""
    out = {}
    for cam, rows in stations.groupby("camera", sort=False):
        out[cam] = {f"{q}_{stat}": float(getattr(rows[q], stat)()) for q in selfcal.INTERIOR
                    for stat in ("mean", "std")}
        out[cam]["stations"] = int(len(rows))
    return out


def run(tables: dict, triangulated: dict) -> dict:
    """Calibrate a block from the import tables and the triangulate stage's tables; returns the output tables."""
    with threadpoolctl.threadpool_limits(1):
        start = time.perf_counter()
        block = triangulate.load_block(tables)
        a_mm, X_m = start_values(block, triangulated["stations"], triangulated["points"])
        settings = settings_of(block)
        extra, c0 = start_globals(block, settings, a_mm)
        result = triangulate.adjust_block(block, a_mm, X_m, model_factory(block, settings), extra,
                                          quadratic_stop=False)
        cal = calibration_results(result, settings, c0)
        if result["rounds_exhausted"]:
            cal["warnings"].append("the blunder rounds stopped at their limit with observations still failing the "
                                   "test: look for a systematic error (control that does not fit, a lens model "
                                   "too simple, sigmas too small) before trusting the rejections")
        out = triangulate.outputs(block, result, {})
        first = cal["cameras"][settings["cameras"][0]]
        summary = out["summary"]
        for t in selfcal.TERMS:
            summary[t] = first[t]
            summary[f"sigma_{t}"] = first[f"sigma_{t}"]
        summary |= {
            "interior": "per-camera" if settings["per_camera"] else "per-station",
            "distortion_terms": [selfcal.TERMS[t] for t in settings["terms"]],
            "distortion_units": "eq. 3.1, correction added to measured plate coordinates (mm, x right, y up, "
                                "from the principal point): K1 mm^-2, K2 mm^-4, K3 mm^-6, P1 and P2 mm^-1",
            "cameras": cal["cameras"],
            "interior_over_stations": interior_spread(out["stations"]),
            "calibration_parameters": cal["parameters"],
            "correlation": cal["correlation"],
            "correlation_limit": settings["correlation_limit"],
            "warnings": cal["warnings"],
            "time_total_s": time.perf_counter() - start,
        }
        out["stations"] = _interior_sigmas(out["stations"], out["station_covariance"])
        for w in cal["warnings"]:
            log.warning("%s", w)
        return out


def _interior_sigmas(stations: pd.DataFrame, station_cov: pd.DataFrame) -> pd.DataFrame:
    """sigma of c, xp, yp per station from its 11x11 DLT covariance (eq. 3.10, 3.11 differentiated)."""
    names = [f"a{i + 1}" for i in range(11)]
    cov = station_cov[names].to_numpy().reshape(len(stations), 11, 11)
    a = stations[names].to_numpy()
    sig = np.empty((len(a), 3))
    for s in range(len(a)):
        J = np.empty((3, 11))
        for i in range(11):
            h = 1e-7 * max(1.0, abs(a[s, i]))
            ap, am = a[s].copy(), a[s].copy()
            ap[i] += h
            am[i] -= h
            pp, pm = geometry.physical_from_dlt(ap), geometry.physical_from_dlt(am)
            J[:, i] = [(pp[q] - pm[q]) / (2 * h) for q in selfcal.INTERIOR]
        sig[s] = np.sqrt(np.maximum(np.diag(J @ cov[s] @ J.T), 0.0))
    return stations.assign(sigma_c=sig[:, 0], sigma_xp=sig[:, 1], sigma_yp=sig[:, 2])


def main(project_dir: Path, build_dir: Path) -> dict:
    tables = triangulate.read_import(build_dir)
    out = run(tables, read_triangulated(build_dir))
    triangulate.write_outputs(build_dir, STAGE, out, tables["inputs"])
    s = out["summary"]
    log.info("calibrate: sigma0 %.3f, %d iterations, RMS residual %.1f um, %d of %d observations rejected; "
             "K1 %.3e, K2 %.3e, K3 %.3e, P1 %.3e, P2 %.3e", s["sigma0"], s["iterations"], s["rms_residual_um"],
             s["observations_rejected"], s["observations"], *(s[t] for t in selfcal.TERMS))
    return out
