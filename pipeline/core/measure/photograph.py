"""One photograph measured: its blobs, their centres, which targets they are, the corrected image points.

:func:`measure_photograph` chains :mod:`.detect`, :mod:`.centres` and :mod:`.identify` for one
photograph and returns what the measure stage writes of it: the image points (the ellipse centres
plus the perspective eccentricity, pipeline pixel convention), every blob with what became of it, and
the photograph's counts.  No I/O: the photograph comes as an array.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from . import centres as centre_fit
from . import detect, identify
from .layout import Layout

@dataclass(frozen=True)
class Interior:
    """The nominal interior orientation in pixels: principal distance, principal point (OpenCV's pixel
    centres at integers), image size."""

    focal_px: float
    principal_px: tuple
    image_size: tuple

    @classmethod
    def from_camera(cls, principal_distance_mm, principal_point_mm, pixel_size_mm, image_size):
        width, height = image_size
        xp, yp = principal_point_mm
        # the plate frame's y is up, the pixel rows down (docs/conventions.md)
        return cls(principal_distance_mm / pixel_size_mm,
                   (width / 2 - 0.5 + xp / pixel_size_mm, height / 2 - 0.5 - yp / pixel_size_mm),
                   (int(width), int(height)))


@dataclass
class PhotographResult:
    observations: pd.DataFrame  # point, x, y, sigma_x, sigma_y, rho_xy, eccentricity_x, eccentricity_y (px)
    detections: pd.DataFrame  # every blob: x, y, semi_major, semi_minor, orientation, contrast, point, rejected
    summary: dict
    orientation: identify.Orientation  # the photograph's final resection (pose, c, lens) in the layout's frame


NOT_A_TARGET = "not where a target is projected"
AMBIGUOUS = "ambiguous: near two targets' projections, or claimed by two"
CHECKED_OUT = "off its neighbours in the photograph's resection"


def measure_photograph(gray: np.ndarray, polarity: str, limits: detect.DetectionLimits, layout: Layout,
                       seed_index: np.ndarray, seed_xy: np.ndarray, interior: Interior) -> PhotographResult:
    """Detect, measure and identify the targets of one photograph.

    Parameters
    ----------
    gray : (H, W) grey values (0-255 scale)
    seed_index : (k,) indices into ``layout`` of the seeded targets; ``seed_xy`` (k, 2) their picks (px)

    Raises
    ------
    identify.OrientationFailed where the seeds cannot orient the photograph.
    """
    blobs = detect.find_blobs(gray, polarity, limits)
    candidates = blobs[blobs["rejected"] == ""].reset_index(drop=True)
    others = blobs[blobs["rejected"] != ""].reset_index(drop=True)
    measured = centre_fit.measure_centres(gray, candidates, polarity)
    usable = np.flatnonzero(measured["rejected"].to_numpy() == "")
    xy = measured[["x", "y"]].to_numpy()[usable]

    seeds = _snap_seeds(seed_xy, xy, candidates["a"].to_numpy()[usable])
    first = identify.first_orientation(layout.xyz[seed_index], seeds, interior.focal_px, interior.principal_px)
    normals = None if np.isnan(layout.normals).all() else layout.normals
    found = identify.identify(xy, layout.xyz, normals, first, interior.image_size)

    matches = found.matches
    target = matches["point"].to_numpy()
    row = usable[matches["centre"].to_numpy()]
    offsets = identify.eccentricity_offsets(found.orientation, layout.xyz[target], layout.normals[target],
                                            layout.diameters[target])
    corrected = np.where(np.isfinite(offsets), offsets, 0.0)
    m = measured.iloc[row]
    observations = pd.DataFrame({
        "point": layout.points[target], "x": m["x"].to_numpy() + corrected[:, 0],
        "y": m["y"].to_numpy() + corrected[:, 1], "sigma_x": m["sigma_x"].to_numpy(),
        "sigma_y": m["sigma_y"].to_numpy(), "rho_xy": m["rho_xy"].to_numpy(),
        "eccentricity_x": offsets[:, 0], "eccentricity_y": offsets[:, 1]})

    # every blob with what became of it
    point_of = np.full(len(candidates), "", dtype=object)
    point_of[row] = layout.points[target]
    fate = measured["rejected"].to_numpy().astype(object)
    unassigned = (fate == "") & (point_of == "")
    fate[unassigned] = NOT_A_TARGET
    for targets, reason in ((found.ambiguous, AMBIGUOUS), (found.checked_out, CHECKED_OUT)):
        for r in _rows_near(xy, found.orientation.project(layout.xyz[targets])[0]) if targets else []:
            if unassigned[usable[r]]:
                fate[usable[r]] = reason
    has_centre = measured["rejected"].to_numpy() == ""
    detections = pd.concat([
        pd.DataFrame({"x": np.where(has_centre, measured["x"], candidates["x"] + 0.5),
                      "y": np.where(has_centre, measured["y"], candidates["y"] + 0.5),
                      "semi_major": np.where(has_centre, measured["semi_major"], candidates["a"]),
                      "semi_minor": np.where(has_centre, measured["semi_minor"], candidates["b"]),
                      "orientation": np.where(has_centre, measured["orientation"], candidates["angle"]),
                      "sigma_x": measured["sigma_x"].to_numpy(), "sigma_y": measured["sigma_y"].to_numpy(),
                      "contrast": candidates["contrast"].to_numpy(), "method": measured["method"].to_numpy(),
                      "point": point_of.astype(str), "rejected": fate.astype(str)}),
        pd.DataFrame({"x": others["x"] + 0.5, "y": others["y"] + 0.5, "semi_major": others["a"],
                      "semi_minor": others["b"], "orientation": others["angle"], "sigma_x": np.nan, "sigma_y": np.nan,
                      "contrast": others["contrast"],
                      "method": "", "point": "", "rejected": others["rejected"]}),
    ], ignore_index=True)
    summary = {"blobs": int(len(blobs)), "found": int(len(usable)), "projected": int(found.projected),
               "identified": int(len(observations)), "ambiguous": int(len(found.ambiguous)),
               "rejected_by_check": int(len(found.checked_out)), "resection_rms_px": found.rms_px,
               "eccentricity_max_px": float(np.nanmax(np.hypot(offsets[:, 0], offsets[:, 1])))
               if np.isfinite(offsets).any() else None,
               "eccentricity_not_corrected": int((~np.isfinite(offsets).all(axis=1)).sum()),
               "focal_px": float(found.orientation.focal_px)}
    return PhotographResult(observations=observations, detections=detections, summary=summary,
                            orientation=found.orientation)


def _snap_seeds(seed_xy: np.ndarray, xy: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Each seed moved to the nearest measured centre within ``SEED_GATE_PX`` or that blob's semi-axis."""
    if not len(xy):
        return np.asarray(seed_xy, float)
    d = np.hypot(seed_xy[:, None, 0] - xy[None, :, 0], seed_xy[:, None, 1] - xy[None, :, 1])
    nearest = d.argmin(axis=1)
    near = d[np.arange(len(seed_xy)), nearest] <= np.maximum(identify.SEED_GATE_PX, size[nearest])
    return np.where(near[:, None], xy[nearest], seed_xy)


def _rows_near(xy: np.ndarray, at: np.ndarray) -> list:
    """Index of the centre nearest each position."""
    if not len(xy) or not len(at):
        return []
    d = np.hypot(at[:, None, 0] - xy[None, :, 0], at[:, None, 1] - xy[None, :, 1])
    return d.argmin(axis=1).tolist()
