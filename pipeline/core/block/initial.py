"""Initial values of a block: every station oriented from the images alone (:mod:`pipeline.core.block.orientation`),
then placed in the frame of the control (a similarity) or scaled by the distances.

Returns DLT parameters in mm / m units (eq. 2.2, 2.3) and points in m, NaN where a point cannot be
intersected.
"""

from __future__ import annotations

import logging

import numpy as np

from ...errors import PipelineError
from ..camera import geometry
from . import orientation
from .adjustment import Block
from .consistency import check_control

log = logging.getLogger("pipeline.triangulate")

# RANSAC tolerances of the orientation, in units of 5 image sigmas: the first for a calibrated camera, the
# next when that fails (unmodelled distortion of tens of sigmas at the image edge)
ORIENTATION_TOLERANCES = (1.0, 30.0)


def _orient(block: Block) -> orientation.InitialValues:
    """Orientation at the tight tolerance, or at the wide one when that fails: from the stations already
    oriented when the block's errors say the lens is not calibrated (:mod:`pipeline.core.block.orientation.network`,
    ``UNMODELLED_ERROR``), else from the start."""
    sigma_n = float(np.median(block.obs.sigma[:, 0] / block.interior[block.obs.station_index, 0]))
    for widen in ORIENTATION_TOLERANCES:
        # a camera whose nominal interior orientation and (zero) distortion are far from the truth puts
        # the edge of the image tens of sigmas off: orientation then needs a wider tolerance (the
        # adjustment, not the approximations, decides what fits)
        last = widen == ORIENTATION_TOLERANCES[-1]
        wider = None if last else ORIENTATION_TOLERANCES[ORIENTATION_TOLERANCES.index(widen) + 1]
        try:
            return orientation.initial_values(block.obs, block.station_ids, block.point_ids, block.interior,
                                              threshold_px=max(5 * sigma_n * widen, 1e-6),
                                              wider_px=None if last else max(5 * sigma_n * wider, 1e-6))
        except PipelineError as exc:
            if last:
                raise
            log.warning("orientation with a tolerance of %g sigma failed (%s); trying %g sigma (lens not "
                        "calibrated?)", 5 * widen, exc, 5 * wider)


def approximate(block: Block, poses: tuple | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """Initial DLT parameters (m, 11; mm / m) and points (n, 3; m), scaled or placed in the control frame.

    ``poses``: (R (m, 3, 3) computer-vision rotations, C (m, 3) centres) of every station, in the frame of the
    targets' layout (a survey measured from its photographs: the measure stage's resections), or None: the
    stations oriented from the images alone.  Returns also a record of how they were found (the initial pair
    or the poses, the scale, points not intersectable).
    """
    if poses is not None:
        init = orientation.initial_values_from_poses(block.obs, block.interior, *poses)
    else:
        init = _orient(block)
    R, C, X = init.R, init.C, init.X
    info = {"initial_pair": [str(block.station_ids[i]) for i in init.pair] if poses is None else [],
            "initial_poses": "the measure stage's resections" if poses is not None else "the images alone",
            "scale": "arbitrary" if poses is None else "the targets' layout",
            "points_not_intersectable": int((~init.known).sum()),
            "points_not_intersectable_first": [str(p) for p in block.point_ids[~init.known][:20]]}
    X = np.where(init.known[:, None], X, np.nan)
    if len(block.control_index) >= 3:
        check_control(block, X)
        ci = block.control_index
        ok = init.known[ci]
        s, Rt, t = geometry.similarity(X[ci[ok]], block.control_X[ok], with_scale=True)
        X = s * X @ Rt.T + t
        C = s * C @ Rt.T + t
        R = R @ Rt.T
        info["scale"] = "control"
    elif len(block.distance):
        ia, ib = block.distance_ends[:, 0], block.distance_ends[:, 1]
        ratio = block.distance / np.linalg.norm(X[ia] - X[ib], axis=1)
        s = float(np.median(ratio[np.isfinite(ratio)])) if np.isfinite(ratio).any() else 1.0
        X, C = X * s, C * s
        info["scale"] = "distances"
    if info["scale"] != "control":
        # origin at the points' centroid: the DLT divides by D Xc + E Yc + F Zc (eq. 2.3),
        # which vanishes when the origin is at a projection centre
        shift = np.nanmean(X, axis=0)
        X, C = X - shift, C - shift
    T = orientation.rotation_T(R)
    a = np.stack([geometry.dlt_from_physical(T[i], C[i], *block.interior[i]) for i in range(len(C))])
    return a, X, info
