"""Stage 0, measure: the image coordinates of the targets, found in the photographs themselves.

Reads ``images/<station>.<ext>``, ``targets.csv`` and ``seeds.csv`` of the project folder and the
``[camera]``, ``[stations]`` and ``[measure]`` tables; for each photograph detects the targets, measures
their sub-pixel centres and identifies them (:func:`pipeline.core.measure.photograph.measure_photograph`,
docs/measure.md); and writes to ``<build>/measure/``:

* ``observations.csv``: station, point, x, y, sigma_x, sigma_y, rho_xy (px, the import's pixel
  convention): the import reads it as it reads a project's own ``observations.csv``;
* ``detections.parquet``: every blob found, with its centre, semi-axes, orientation, contrast, the
  target it was identified as (or empty) and why it was rejected (or empty);
* ``orientations.parquet``: each photograph's pose in the layout's frame, from its final resection (the
  triangulate stage's initial values, docs/triangulate.md);
* ``summary.json``: per photograph the counts and the resection RMS, and the totals.

Every problem of the input is one located :class:`PipelineError`; nothing is written unless every
photograph was measured (or left out as ``[measure] leave_out_unoriented`` allows).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
import pandas as pd

from ..core.measure import detect
from ..core.measure.identify import OrientationFailed
from ..core.measure.photograph import Interior, measure_photograph
from ..errors import PipelineError
from ..io.paths import BuildPaths
from ..io.photographs import (IMAGES, SEEDS, TARGETS, find_photographs, read_photograph, read_seeds,
                              read_targets, uses_photographs)
from ..io.settings import load_settings
from ..io.tables import StageOutputs, provenance, sha256_of

log = logging.getLogger("pipeline.measure")

SETTINGS = ("camera", "stations", "measure")
MIN_SEEDS = 4
MIN_FOUND_SHARE = 0.5  # a photograph where fewer of the projected targets are found stops the stage
IMPORT_COLUMNS = ("station", "point", "x", "y", "sigma_x", "sigma_y", "rho_xy")  # measure/observations.csv


def _interior(settings, station: str, path: Path, image_shape) -> Interior:
    name = settings.camera_of_station(station)
    where = f"{IMAGES}/{path.name}"
    if name is None:
        raise PipelineError(f"photograph of station '{station}' has no camera: set stations.camera or list it in "
                            "[stations.camera_of]", file="project.toml", column="stations.camera")
    cam = settings.camera[name]
    if cam.units != "px":
        raise PipelineError(f"the photographs' camera must have units = \"px\" (photograph {where})",
                            file="project.toml", column=f"camera.{name}.units", value=cam.units)
    height, width = image_shape
    if (width, height) != tuple(int(v) for v in cam.image_size):
        raise PipelineError(f"is {width} x {height} px, camera '{name}' has image_size {int(cam.image_size[0])} x "
                            f"{int(cam.image_size[1])}", file=where)
    return Interior.from_camera(cam.principal_distance, cam.principal_point, cam.pixel_size, cam.image_size)


def run(project_dir: Path) -> dict:
    """Measure every photograph of a project; return observations, detections, summary and inputs."""
    project_dir = Path(project_dir)
    if not uses_photographs(project_dir):
        raise PipelineError(f"has no {IMAGES}/ folder: nothing to measure", file=project_dir)
    settings = load_settings(project_dir / "project.toml", SETTINGS)
    options = settings.measure
    photographs = find_photographs(project_dir / IMAGES)
    unknown = sorted(set(settings.stations.camera_of) - set(photographs))
    if unknown:
        raise PipelineError(f"names a station that has no photograph in {IMAGES}/", file="project.toml",
                            column=f"stations.camera_of.{unknown[0]}")
    layout = read_targets(project_dir / TARGETS, options.diameter)
    seeds = read_seeds(project_dir / SEEDS, layout, photographs)
    limits = detect.DetectionLimits(min_diameter=options.min_diameter_px, max_diameter=options.max_diameter_px,
                                    min_contrast=options.min_contrast)

    observations, detections, per_photo, left_out, poses = [], [], {}, [], []
    for station, path in photographs.items():
        start = time.perf_counter()
        gray = read_photograph(path, options.channel)
        interior = _interior(settings, station, path, gray.shape)
        mine = seeds[seeds["station"] == station]
        _check_seeds(mine, station, path, interior)
        try:
            result = measure_photograph(gray, options.polarity, limits, layout, mine["index"].to_numpy(),
                                        mine[["x", "y"]].to_numpy(float), interior)
        except OrientationFailed as exc:
            if not options.leave_out_unoriented:
                raise PipelineError(f"cannot be oriented from its seeds ({exc}); check seeds.csv, or set [measure] "
                                    "leave_out_unoriented = true", file=f"{IMAGES}/{path.name}") from None
            log.warning("%s left out: cannot be oriented from its seeds (%s)", path.name, exc)
            left_out.append({"station": station, "reason": str(exc)})
            continue
        s = result.summary
        if s["identified"] < MIN_FOUND_SHARE * s["projected"]:
            raise PipelineError(f"only {s['identified']} of the {s['projected']} targets projected into it were "
                                f"found (at least {MIN_FOUND_SHARE:.0%} are needed): check [measure] polarity and "
                                "the diameters, the seeds, the camera", file=f"{IMAGES}/{path.name}")
        observations.append(result.observations.assign(station=station))
        poses.append({"station": station} | result.orientation.record())
        detections.append(result.detections.assign(station=station))
        per_photo[station] = s | {"file": path.name, "seconds": round(time.perf_counter() - start, 3)}
        log.info("%s: %d blobs, %d centres, %d of %d projected targets identified (%d ambiguous, %d rejected), "
                 "resection RMS %.2f px, %.2f s", path.name, s["blobs"], s["found"], s["identified"], s["projected"],
                 s["ambiguous"], s["rejected_by_check"], s["resection_rms_px"], per_photo[station]["seconds"])
    if not observations:
        raise PipelineError("no photograph could be oriented from its seeds", file=SEEDS)
    observations = pd.concat(observations, ignore_index=True)
    own_sigma = np.r_[observations["sigma_x"], observations["sigma_y"]]
    camera_sigma = {station: settings.camera[settings.camera_of_station(station)].sigma for station in per_photo}
    observations = _with_camera_floor(observations, observations["station"].map(camera_sigma).to_numpy())
    observations = observations[["station", "point", "x", "y", "sigma_x", "sigma_y", "rho_xy", "eccentricity_x",
                                 "eccentricity_y"]]
    detections = pd.concat(detections, ignore_index=True)
    detections = detections.merge(observations[["station", "point", "eccentricity_x", "eccentricity_y"]],
                                  on=["station", "point"], how="left")
    detections = detections[["station"] + [c for c in detections.columns if c != "station"]]
    totals = {key: int(sum(p[key] for p in per_photo.values()))
              for key in ("blobs", "found", "projected", "identified", "ambiguous", "rejected_by_check")}
    residual_sq = sum(p["resection_rms_px"] ** 2 * p["identified"] for p in per_photo.values())
    summary = {"photographs": len(photographs), "measured": len(per_photo), "left_out": left_out,
               "totals": totals | {"resection_rms_px": float(np.sqrt(residual_sq / max(totals["identified"], 1)))},
               "median_sigma_px": float(np.median(own_sigma)),  # the centres' own (the fits'), before the floor
               "eccentricity_max_px": max((p["eccentricity_max_px"] for p in per_photo.values()
                                           if p["eccentricity_max_px"] is not None), default=None),
               "per_photograph": per_photo}
    inputs = {name: sha256_of(project_dir / name) for name in ("project.toml", TARGETS, SEEDS)}
    inputs |= {f"{IMAGES}/{p.name}": sha256_of(p) for p in photographs.values()}
    return {"observations": observations, "detections": detections, "orientations": pd.DataFrame(poses),
            "summary": summary, "inputs": inputs}


def _with_camera_floor(observations: pd.DataFrame, camera_sigma: np.ndarray) -> pd.DataFrame:
    """The image points' sigmas for the adjustment: the centre's own (the ellipse fit's), but not below the
    camera's a-priori ``sigma``, which stands for every error beyond the fit's noise (the target's print, the
    lens model's residuals; docs/measure.md).  Their covariance is kept: the correlation is rescaled."""
    sx = np.maximum(observations["sigma_x"].to_numpy(), camera_sigma)
    sy = np.maximum(observations["sigma_y"].to_numpy(), camera_sigma)
    cov = observations["rho_xy"].to_numpy() * observations["sigma_x"].to_numpy() * observations["sigma_y"].to_numpy()
    return observations.assign(sigma_x=sx, sigma_y=sy, rho_xy=cov / (sx * sy))


def _check_seeds(seeds: pd.DataFrame, station: str, path: Path, interior: Interior):
    where = f"{IMAGES}/{path.name}"
    if len(seeds) < MIN_SEEDS:
        raise PipelineError(f"has {len(seeds)} seed(s) in {SEEDS}; at least {MIN_SEEDS} are needed to orient it",
                            file=where)
    width, height = interior.image_size
    x, y = seeds["x"].to_numpy(), seeds["y"].to_numpy()
    x_out, y_out = (x < 0) | (x > width), (y < 0) | (y > height)
    if (x_out | y_out).any():
        i = int(np.flatnonzero(x_out | y_out)[0])
        row = seeds.iloc[i]
        column = "x" if x_out[i] else "y"
        raise PipelineError(f"seed of point '{row['point']}' lies outside photograph {path.name} ({width} x {height} "
                            "px)", file=SEEDS, line=int(row["line"]), column=column, value=f"{row[column]:g}")


def main(project_dir: Path, build_dir: Path) -> dict:
    """Run the measure stage and publish its outputs in ``<build_dir>/measure/``."""
    start = time.perf_counter()
    result = run(project_dir)
    folder = BuildPaths(build_dir).measure
    record = provenance(folder.stage, result["inputs"])
    with StageOutputs(folder.folder, record, last=folder.target) as out:
        result["observations"][list(IMPORT_COLUMNS)].to_csv(out.path(folder.observations.name), index=False, float_format="%.5f",
                                      lineterminator="\n")
        out.parquet(folder.detections.name, result["detections"])
        out.parquet(folder.orientations.name, result["orientations"])
        out.json(folder.summary.name, result["summary"] | {"provenance": record})
    t = result["summary"]["totals"]
    log.info("measure: %d image points in %d photographs (%d blobs, %d ambiguous, %d rejected) in %.1f s",
             t["identified"], result["summary"]["measured"], t["blobs"], t["ambiguous"], t["rejected_by_check"],
             time.perf_counter() - start)
    return result
