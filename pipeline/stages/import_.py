"""Stage 1, import: validated image measurements in plate millimetres.

Reads ``project.toml``, ``observations.csv`` and, where present,
``distances.csv`` and ``control.csv`` from the project folder; checks every
cell; converts pixel measurements to plate millimetres (x right, y up, origin
at the image centre: :func:`pipeline.core.camera.geometry.px_to_mm`); and writes to
``<build>/import/``:

* ``observations.parquet``: station, point, camera, x, y, sigma_x, sigma_y (mm),
  rho_xy, line (of observations.csv); station-major.
* ``stations.parquet``, ``cameras.parquet``, ``points.parquet``,
  ``distances.parquet``, ``control.parquet``.
* ``project.json`` (the resolved configuration, defaults filled in) and
  ``summary.json`` (counts, dropped points and distances, warnings).

A point seen by one station only cannot be intersected: it is dropped with a
warning, unless it is a control point (its coordinates still help to orient
the station).  Every other problem is a :class:`PipelineError`.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
import pandas as pd

from ..core.camera import geometry
from ..io.settings import Settings, load_settings
from ..io.csvfiles import first_bad, is_in, read_csv_strict, require_positive, require_text
from ..errors import PipelineError
from ..io.paths import BuildPaths
from ..io.photographs import IMAGES, uses_photographs
from ..io.tables import StageOutputs, provenance, sha256_of

log = logging.getLogger("pipeline.import")

SETTINGS = ("camera", "stations")  # the tables of project.toml this stage reads

MIN_POINTS_PER_STATION = 6  # eleven DLT parameters need at least 6 points (eq. 2.2)

# a row's image sigma against its camera's: beyond a factor of 1000 either way it is a typing error
SIGMA_SPREAD = 1e3
# a distance's sigma against its length: 1e-8 is ten times better than the best interferometer in the
# field; above a tenth the distance carries no scale worth the name
DISTANCE_SIGMA_SHARE = (1e-8, 0.1)
OBSERVATIONS = "observations.csv"
DISTANCES = "distances.csv"
CONTROL = "control.csv"


def input_files(project_dir: Path, build_dir: Path | None = None) -> dict[str, Path]:
    """The project's input files that exist (project.toml and observations.csv always listed): the project's
    own observations.csv, or the measure stage's for a project of photographs (``images/``)."""
    project_dir = Path(project_dir)
    observations = project_dir / OBSERVATIONS
    if uses_photographs(project_dir):
        if build_dir is None:
            raise PipelineError(f"a project of photographs ({IMAGES}/) is imported from its build folder's "
                                "measure stage", file=project_dir)
        observations = BuildPaths(build_dir).measure.require().observations
    files = {"project.toml": project_dir / "project.toml", OBSERVATIONS: observations}
    for name in (DISTANCES, CONTROL):
        if (project_dir / name).is_file():
            files[name] = project_dir / name
    return files


def _station_cameras(stations: pd.Series, settings: Settings) -> pd.Series:
    """Camera name of each station from [stations]; an unassigned station is an error."""
    unknown = sorted(set(settings.stations.camera_of) - set(stations))
    if unknown:
        raise PipelineError(f"names a station that has no observations in {OBSERVATIONS}",
                            file="project.toml", column=f"stations.camera_of.{unknown[0]}")
    cams = stations.map(settings.camera_of_station)
    if cams.isna().any():
        station = stations[cams.isna()].iat[0]
        raise PipelineError(f"station '{station}' has no camera: set stations.camera or list it in "
                            "[stations.camera_of]", file="project.toml", column="stations.camera")
    return cams


def read_observations(path: Path, settings: Settings) -> pd.DataFrame:
    """observations.csv validated and converted to plate millimetres."""
    file = path.name
    raw = read_csv_strict(path, ("station", "point", "x", "y"), ("sigma_x", "sigma_y", "rho_xy"),
                          numeric=("x", "y", "sigma_x", "sigma_y", "rho_xy"))
    if raw.empty:
        raise PipelineError("has no observations", file=file)
    require_text(raw, ("station", "point"), file)

    stations = pd.Series(pd.unique(raw["station"]))
    cam_of_station = dict(zip(stations, _station_cameras(stations, settings)))
    camera = raw["station"].map(cam_of_station)

    x = raw["x"].to_numpy()
    y = raw["y"].to_numpy()
    out = pd.DataFrame({"station": raw["station"], "point": raw["point"], "camera": camera})
    sx = np.empty(len(raw))
    sy = np.empty(len(raw))
    rho = np.zeros(len(raw))
    xs = np.empty(len(raw))
    ys = np.empty(len(raw))
    for name, cam in settings.camera.items():
        rows = (camera == name).to_numpy()
        if not rows.any():
            continue
        half_w, half_h = cam.format_mm[0] / 2.0, cam.format_mm[1] / 2.0
        if cam.units == "px":
            width, height = cam.image_size
            first_bad(raw, rows & ((x < 0) | (x > width)), file, "x",
                      f"pixel column outside the image (0 to {width:g}) of camera '{name}'")
            first_bad(raw, rows & ((y < 0) | (y > height)), file, "y",
                      f"pixel row outside the image (0 to {height:g}) of camera '{name}'")
            xs[rows], ys[rows] = geometry.px_to_mm(x[rows], y[rows], cam.pixel_size, cam.image_size)
        else:
            first_bad(raw, rows & (np.abs(x) > half_w), file, "x",
                      f"outside the plate format (|x| <= {half_w:g} mm) of camera '{name}'")
            first_bad(raw, rows & (np.abs(y) > half_h), file, "y",
                      f"outside the plate format (|y| <= {half_h:g} mm) of camera '{name}'")
            xs[rows], ys[rows] = x[rows], y[rows]
        scale = cam.unit_mm
        sx[rows] = sy[rows] = cam.sigma_mm
        if "sigma_x" in raw:
            sx[rows] = raw["sigma_x"].to_numpy()[rows] * scale
        if "sigma_y" in raw:
            sy[rows] = raw["sigma_y"].to_numpy()[rows] * scale
    for col, values in (("sigma_x", sx), ("sigma_y", sy)):
        if col in raw:
            require_positive(raw, col, file)
            _check_sigma_spread(raw, values, camera, settings, col, file)
    if "rho_xy" in raw:
        rho = raw["rho_xy"].to_numpy()
        first_bad(raw, np.abs(rho) >= 1.0, file, "rho_xy", "correlation must lie strictly between -1 and 1")
    if ("sigma_x" in raw) != ("sigma_y" in raw):
        raise PipelineError("sigma_x and sigma_y come together", file=file, line=1,
                            column="sigma_y" if "sigma_x" in raw else "sigma_x")
    out["x"], out["y"], out["sigma_x"], out["sigma_y"], out["rho_xy"] = xs, ys, sx, sy, rho
    out["line"] = raw["line"].to_numpy()

    dup = out.duplicated(["station", "point"], keep=False).to_numpy()
    if dup.any():
        rows = out.loc[dup]
        first = rows.iloc[0]
        twin = rows[(rows["station"] == first["station"]) & (rows["point"] == first["point"])].iloc[1]
        raise PipelineError(f"station '{first['station']}' measures point '{first['point']}' twice "
                            f"(also line {first['line']})", file=file, line=int(twin["line"]),
                            column="point", value=first["point"])
    out.attrs["ignored_columns"] = raw.attrs["ignored_columns"]
    return out


def _check_sigma_spread(raw: pd.DataFrame, sigma_mm: np.ndarray, camera: pd.Series, settings: Settings, col: str,
                        file: str):
    """A row's sigma within :data:`SIGMA_SPREAD` of its camera's: beyond, it is a typing error (a weight
    1e6 times the others' makes the normal equations singular in float64)."""
    for name, cam in settings.camera.items():
        rows = (camera == name).to_numpy()
        ratio = sigma_mm[rows] / cam.sigma_mm
        bad = np.zeros(len(raw), bool)
        bad[rows] = (ratio > SIGMA_SPREAD) | (ratio < 1.0 / SIGMA_SPREAD)
        first_bad(raw, bad, file, col, f"more than {SIGMA_SPREAD:g} times off the sigma of camera '{name}' "
                                       f"({cam.sigma:g} {cam.units}): a typing error?")


def read_distances(path: Path) -> pd.DataFrame:
    file = path.name
    raw = read_csv_strict(path, ("from", "to", "distance", "sigma"), numeric=("distance", "sigma"))
    require_text(raw, ("from", "to"), file)
    first_bad(raw, (raw["from"] == raw["to"]).to_numpy(), file, "to", "a distance needs two different points")
    out = pd.DataFrame({"from": raw["from"], "to": raw["to"], "distance": require_positive(raw, "distance", file),
                        "sigma": require_positive(raw, "sigma", file), "line": raw["line"]})
    out.attrs["ignored_columns"] = raw.attrs["ignored_columns"]
    share = out["sigma"].to_numpy() / out["distance"].to_numpy()
    low, high = DISTANCE_SIGMA_SHARE
    first_bad(raw, share < low, file, "sigma", f"below {low:g} of its distance: no instrument measures so well (a "
                                               "typing error in the distance or its sigma?)")
    first_bad(raw, share > high, file, "sigma", f"above {high:g} of its distance: such a distance gives no scale "
                                                "(a typing error in the distance or its sigma?)")
    _check_pairs_once(out, file)
    return out


def _check_pairs_once(distances: pd.DataFrame, file: str):
    """A pair of targets measured twice is a contradiction to settle by the surveyor, not by the adjustment."""
    pair = [tuple(sorted(p)) for p in zip(distances["from"], distances["to"])]
    seen = {}
    for i, key in enumerate(pair):
        if key in seen:
            j = seen[key]
            raise PipelineError(f"the pair {key[0]}-{key[1]} is listed twice: {distances['distance'].iat[j]:g} m "
                                f"(line {distances['line'].iat[j]}) and {distances['distance'].iat[i]:g} m; keep "
                                "one measured distance per pair (their mean, if both are sound)", file=file,
                                line=int(distances["line"].iat[i]), column="to", value=key[1])
        seen[key] = i


def read_control(path: Path) -> pd.DataFrame:
    file = path.name
    names = ("point", "X", "Y", "Z", "sigma_X", "sigma_Y", "sigma_Z")
    raw = read_csv_strict(path, names, numeric=names[1:])
    require_text(raw, ("point",), file)
    out = pd.DataFrame({"point": raw["point"]})
    for col in ("X", "Y", "Z"):
        out[col] = raw[col].to_numpy()
    for col in ("sigma_X", "sigma_Y", "sigma_Z"):
        out[col] = require_positive(raw, col, file)
    out["line"] = raw["line"]
    first_bad(raw, out.duplicated("point").to_numpy(), file, "point", "control point listed twice")
    out.attrs["ignored_columns"] = raw.attrs["ignored_columns"]
    return out


def _check_known_points(frame: pd.DataFrame, columns, known: np.ndarray, file: str):
    for col in columns:
        first_bad(frame, ~is_in(frame[col], known), file, col,
                  f"point is not measured in {OBSERVATIONS}")


def _drop_single_ray_points(observations, distances, control, warnings):
    """Points seen by one station only (and not control) cannot be intersected: dropped, with their distances.

    Returns the observations and distances kept, the dropped points, the lines of the dropped distances
    and the number of observations read; ``warnings`` is appended to.
    """
    rays = observations.groupby("point", sort=False)["station"].size()
    single = rays.index[(rays < 2).to_numpy()]
    single = single[~is_in(single, control["point"])]
    read = int(len(observations))
    dropped_distances = []
    if len(single):
        msg = (f"{len(single)} point(s) seen by one station only were dropped "
               f"(first: '{single[0]}')")
        log.warning(msg)
        warnings.append(msg)
        observations = observations[~is_in(observations["point"], single)]
        bad_dist = is_in(distances["from"], single) | is_in(distances["to"], single)
        if bad_dist.any():
            msg = f"{int(bad_dist.sum())} distance(s) to dropped points were dropped"
            log.warning(msg)
            warnings.append(msg)
        dropped_distances = distances.loc[bad_dist, "line"].tolist()
        distances = distances[~bad_dist]
    return observations, distances, single, dropped_distances, read


def _cameras_table(settings: Settings) -> pd.DataFrame:
    """One row per camera: units, nominal interior (mm), plate format (mm), pixels, sigma (mm)."""
    return pd.DataFrame([
        {"camera": name, "units": cam.units, "principal_distance": cam.principal_distance,
         "xp": cam.principal_point[0], "yp": cam.principal_point[1],
         "format_width": cam.format_mm[0], "format_height": cam.format_mm[1],
         "pixel_size": np.nan if cam.pixel_size is None else cam.pixel_size,
         "image_width": np.nan if cam.image_size is None else cam.image_size[0],
         "image_height": np.nan if cam.image_size is None else cam.image_size[1],
         "sigma_mm": cam.sigma_mm} for name, cam in settings.camera.items()])


def settings_used(settings: Settings) -> dict:
    """The settings this stage reads (``camera``, ``stations``), resolved: import/project.json."""
    records = settings.table_records()
    return {name: records[name] for name in ("camera", "stations")}


def run(project_dir: Path, build_dir: Path | None = None) -> dict:
    """Validate a project folder; return the tables of the import stage.

    ``build_dir``: where the measure stage wrote the observations of a project of photographs.

    Returns
    -------
    dict with DataFrames ``observations``, ``stations``, ``cameras``, ``points``,
    ``distances``, ``control`` and dicts ``config``, ``summary``, ``inputs``
    (SHA-256 of each input file).
    """
    project_dir = Path(project_dir)
    if not project_dir.is_dir():
        raise PipelineError("project folder does not exist", file=project_dir)
    files = input_files(project_dir, build_dir)
    settings = load_settings(files["project.toml"], SETTINGS)
    observations = read_observations(files[OBSERVATIONS], settings)
    distances = read_distances(files[DISTANCES]) if DISTANCES in files else pd.DataFrame(
        {"from": pd.Series(dtype=str), "to": pd.Series(dtype=str), "distance": pd.Series(dtype=float),
         "sigma": pd.Series(dtype=float), "line": pd.Series(dtype=np.int64)})
    control = read_control(files[CONTROL]) if CONTROL in files else pd.DataFrame(
        {c: pd.Series(dtype=str if c == "point" else float)
         for c in ("point", "X", "Y", "Z", "sigma_X", "sigma_Y", "sigma_Z")} | {"line": pd.Series(dtype=np.int64)})

    measured = observations["point"].unique()
    _check_known_points(distances, ("from", "to"), measured, DISTANCES)
    _check_known_points(control, ("point",), measured, CONTROL)

    warnings = [f"{name}: column '{col}' is not one the pipeline reads; read past"
                for name, frame in ((OBSERVATIONS, observations), (DISTANCES, distances), (CONTROL, control))
                for col in frame.attrs.get("ignored_columns", ())]
    observations, distances, single, dropped_distances, read = _drop_single_ray_points(
        observations, distances, control, warnings)

    per_station = observations.groupby("station", sort=False).agg(
        camera=("camera", "first"), n_points=("point", "size"), first_line=("line", "min")).reset_index()
    weak = per_station[per_station["n_points"] < MIN_POINTS_PER_STATION]
    if len(weak):
        s = weak.iloc[0]
        raise PipelineError(f"station '{s['station']}' has {s['n_points']} usable point(s); at least "
                            f"{MIN_POINTS_PER_STATION} are needed to orient it", file=OBSERVATIONS,
                            line=int(s["first_line"]), column="station", value=s["station"])

    order = pd.Categorical(observations["station"], categories=per_station["station"], ordered=True)
    observations = observations.assign(_s=order.codes).sort_values(["_s", "line"], kind="stable").drop(
        columns="_s").reset_index(drop=True)
    points = observations.groupby("point", sort=False).size().rename("n_rays").reset_index()
    points["control"] = is_in(points["point"], control["point"])
    cameras = _cameras_table(settings)

    summary = {
        "stations": int(len(per_station)),
        "points": int(len(points)),
        "observations": int(len(observations)),
        "observations_read": read,
        "points_dropped_single_station": [str(p) for p in single],
        "distances": int(len(distances)),
        "distance_lines_dropped": [int(v) for v in dropped_distances],
        "control_points": int(len(control)),
        "rays_per_point_mean": float(points["n_rays"].mean()),
        "points_per_station_min": int(per_station["n_points"].min()),
        "warnings": warnings,
    }
    inputs = {name: sha256_of(path) for name, path in files.items()}
    return {"observations": observations, "stations": per_station, "cameras": cameras, "points": points,
            "distances": distances.reset_index(drop=True), "control": control.reset_index(drop=True),
            "config": settings_used(settings), "summary": summary, "inputs": inputs}


def main(project_dir: Path, build_dir: Path) -> dict:
    """Run the import stage and publish its outputs in ``<build_dir>/import/``."""
    start = time.perf_counter()
    result = run(project_dir, build_dir)
    folder = BuildPaths(build_dir).import_
    record = provenance(folder.stage, result["inputs"])
    with StageOutputs(folder.folder, record, last=folder.target) as out:
        for name in folder.TABLES:
            out.parquet(folder.table(name).name, result[name])
        out.json(folder.project.name, result["config"])
        out.json(folder.summary.name, result["summary"] | {"provenance": record})
    s = result["summary"]
    log.info("import: %d observations, %d stations, %d points, %d distances, %d control points in %.2f s",
             s["observations"], s["stations"], s["points"], s["distances"], s["control_points"],
             time.perf_counter() - start)
    return result
