"""A simulated survey handed in as photographs: the cet-iasi tower's targets photographed by a digital camera.

:func:`write_photographs_project` writes a project folder of the measure stage (CONTRACT.md, "Photographs")
from a simulated survey (:mod:`pipeline.simulate`): ``project.toml`` (a pixel camera, ``[measure]``),
``targets.csv`` (the design layout: the targets' design places and normals, their diameter), ``seeds.csv``
(four picks per photograph near its corners, as an operator clicks them: the true centre a few pixels off,
rounded), ``distances.csv``, ``control.csv``, ``truth/`` (the simulator's, and ``centres.csv``: the true
image of every drawn target's centre) and ``truth/render.json``, the recipe of the photographs.  The
photographs themselves (tens of megabytes) are not written then: :func:`render_photographs` makes them from
the recipe (``make`` does, before the measure stage), deterministic to the byte.

Every photograph is rendered by :func:`pipeline.core.measure.synthetic.render_photograph` with the true
station, lens and target places: the targets the shell hides from a station (the simulator's ray test) are
not drawn; blur, noise and JPEG compression as the recipe says.  The shell itself is not drawn: the
targets lie on a uniform ground with a gentle illumination gradient.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pandas as pd

from . import simulate
from .io.files import write_atomically

TARGET_DIAMETER_M = 0.35  # about 18 px seen square on from 120 m with the 24 mm lens (19.5 mm per pixel)
RENDER = {"blur_sigma_px": 0.8, "noise_sigma": 2.0, "jpeg_quality": 92, "background": 185.0, "target": 35.0,
          "illumination": [0.15, -0.10]}
SEED_CORNER_SHARE = 0.15  # the seeds are the targets nearest points this share of the size in from each corner
SEED_PICK_PX = 3.0  # an operator's pick is this far off, at most, in each coordinate
RENDERED_STAMP = ".rendered"  # written into images/ last: the photographs are complete


def photographs_spec() -> simulate.SurveySpec:
    """cet-iasi's tower, targets and network, photographed by the simulator's 24-megapixel digital camera.

    The camera's a-priori sigma (0.005 px) is below every centre's own: it stands for the errors beyond the
    centre's fit (a target's print, its mounting), of which a simulation has none (docs/measure.md, "Sigmas")."""
    base = simulate.cet_iasi_spec()
    return dataclasses.replace(base, name="CET Iasi cooling tower, photographed (simulated)",
                               camera=simulate.digital_24mm(), noise_sigma=0.0, apriori_sigma=0.005)


def _camera_frame(station) -> tuple[np.ndarray, np.ndarray]:
    T = np.array([[station[f"r{i}{j}"] for j in (1, 2, 3)] for i in (1, 2, 3)])
    return T, np.array([station["Xc"], station["Yc"], station["Zc"]])


def _drawn(survey: simulate.Survey, station, normals: np.ndarray) -> np.ndarray:
    """The targets a station sees: not hidden by the shell (the simulator's test), facing it."""
    from .core.measure import synthetic

    T, centre = _camera_frame(station)
    X = survey.true_points[["X", "Y", "Z"]].to_numpy()
    cam = survey.spec.camera
    camera = synthetic.PlateCamera(tuple(cam.image_size), cam.pixel_size, T, centre, station["c"], station["xp"],
                                   station["yp"], dict(cam.distortion))
    truth, _ = synthetic.target_images(camera, X, normals, TARGET_DIAMETER_M)
    seen = truth["drawn"].to_numpy() & ~simulate.occluded(survey.spec.tower, centre, X)
    return truth.assign(drawn=seen, visible=truth["visible"].to_numpy() & seen)


def _normals(survey: simulate.Survey) -> np.ndarray:
    points = survey.true_points
    return survey.spec.tower.normal(np.radians(points["azimuth_deg"].to_numpy()), points["height_m"].to_numpy())


def _seeds(truth: pd.DataFrame, image_size, rng) -> pd.DataFrame:
    """Four visible targets nearest points in from the corners, picked a few pixels off and rounded."""
    width, height = image_size
    visible = np.flatnonzero(truth["visible"].to_numpy())
    xy = truth[["x", "y"]].to_numpy()[visible]
    k = SEED_CORNER_SHARE
    corners = np.array([[k * width, k * height], [(1 - k) * width, k * height], [k * width, (1 - k) * height],
                        [(1 - k) * width, (1 - k) * height]])
    chosen = []
    for corner in corners:
        order = np.argsort(np.hypot(*(xy - corner).T))
        chosen.append(next(i for i in order if i not in chosen))
    picks = np.round(xy[chosen] + rng.uniform(-SEED_PICK_PX, SEED_PICK_PX, (len(chosen), 2)))
    return pd.DataFrame({"index": visible[chosen], "x": picks[:, 0].astype(int), "y": picks[:, 1].astype(int)})


def write_photographs_project(folder: Path, spec: simulate.SurveySpec | None = None):
    """Write the project folder of a survey handed in as photographs (the photographs: :func:`render_photographs`)."""
    spec = photographs_spec() if spec is None else spec
    survey = simulate.with_total_station_control(simulate.simulate(spec), simulate.SAMPLE_CONTROL,
                                                 simulate.SAMPLE_CONTROL_SIGMA)
    folder = Path(folder)
    project = {"name": "CET Iasi cooling tower (simulated survey, from photographs)", "site": "CET Iasi, Romania",
               "tower": "natural-draught cooling tower", "epoch": "1979-06-14", "simulated": True,
               "description": (
                   "SIMULATED survey of the simulated cet-iasi tower handed in as photographs: 48 photographs of a "
                   "24-megapixel camera with a 24 mm lens (6000 x 4000 px of 3.9 um) from the eight camera sites of "
                   f"cet-iasi, {len(survey.true_points)} dark targets of {TARGET_DIAMETER_M * 1000:.0f} mm on a light "
                   "ground, rendered with blur, noise and JPEG compression; the image coordinates measured from "
                   "the photographs (the measure stage). Known truth in truth/.")}
    extra = {"measure": {"polarity": "dark", "diameter": TARGET_DIAMETER_M}} | simulate.sample_tables(spec.tower)
    simulate.write_project(survey, folder, project, extra, observations=False)
    normals = _normals(survey)
    points = survey.true_points
    design = points[["X_design", "Y_design", "Z_design"]].to_numpy()
    layout = pd.DataFrame({"point": points["point"], "X": design[:, 0], "Y": design[:, 1], "Z": design[:, 2],
                           "diameter": TARGET_DIAMETER_M, "nX": normals[:, 0], "nY": normals[:, 1],
                           "nZ": normals[:, 2]})
    layout.to_csv(folder / "targets.csv", index=False, float_format="%.4f", lineterminator="\n")
    rng = np.random.default_rng([spec.seed, 3])
    seeds, centres = [], []
    for _, station in survey.true_stations.iterrows():
        truth = _drawn(survey, station, normals)
        picked = _seeds(truth, spec.camera.image_size, rng)
        seeds.append(pd.DataFrame({"station": station["station"], "point": points["point"].to_numpy()[picked["index"]],
                                   "x": picked["x"], "y": picked["y"]}))
        drawn = truth["drawn"].to_numpy()
        centres.append(pd.DataFrame({"station": station["station"], "point": points["point"].to_numpy()[drawn],
                                     "x": truth["x"].to_numpy()[drawn], "y": truth["y"].to_numpy()[drawn],
                                     "diameter_px": truth["diameter_px"].to_numpy()[drawn],
                                     "visible": truth["visible"].to_numpy()[drawn]}))
    pd.concat(seeds).to_csv(folder / "seeds.csv", index=False, lineterminator="\n")
    pd.concat(centres).to_csv(folder / "truth" / "centres.csv", index=False, float_format="%.6f", lineterminator="\n")
    recipe = RENDER | {"spec": "cet-iasi-photos", "target_diameter_m": TARGET_DIAMETER_M, "seed": spec.seed}
    (folder / "truth" / "render.json").write_text(json.dumps(recipe, indent=2) + "\n")
    images = folder / "images"
    images.mkdir(exist_ok=True)
    (images / ".gitignore").write_text("# the photographs are made by make from ../truth/render.json\n*\n!.gitignore\n")


def render_photographs(folder: Path, spec: simulate.SurveySpec | None = None, first: int | None = None):
    """Render ``images/<station>.jpg`` of a project written by :func:`write_photographs_project`, from its recipe
    (``truth/render.json``) and the survey it was written from; ``images/.rendered`` last.  ``first``: only the
    first so many stations' (a benchmark's photograph)."""
    from .core.measure import synthetic

    folder = Path(folder)
    recipe = json.loads((folder / "truth" / "render.json").read_text())
    spec = photographs_spec() if spec is None else spec
    survey = simulate.simulate(spec)
    normals = _normals(survey)
    X = survey.true_points[["X", "Y", "Z"]].to_numpy()
    cam = spec.camera
    images = folder / "images"
    images.mkdir(exist_ok=True)
    (images / RENDERED_STAMP).unlink(missing_ok=True)
    for k, (_, station) in enumerate(survey.true_stations.iloc[:first].iterrows()):
        drawn = _drawn(survey, station, normals)["drawn"].to_numpy()
        T, centre = _camera_frame(station)
        image, _ = synthetic.render_photograph(
            image_size=cam.image_size, pixel_size=cam.pixel_size, T=T, centre=centre, c=station["c"],
            xp=station["xp"], yp=station["yp"], coefficients=cam.distortion, points=X[drawn], normals=normals[drawn],
            diameters=recipe["target_diameter_m"], polarity="dark", background=recipe["background"],
            target=recipe["target"], blur_sigma_px=recipe["blur_sigma_px"], noise_sigma=recipe["noise_sigma"],
            illumination=tuple(recipe["illumination"]), seed=np.random.default_rng([recipe["seed"], 4, k]))
        write_atomically(images / f"{station['station']}.jpg", synthetic.jpeg_bytes(image, recipe["jpeg_quality"]))
    (images / RENDERED_STAMP).write_text("")
