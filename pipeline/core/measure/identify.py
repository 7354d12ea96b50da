"""Which target each measured centre is: orientation from the seeds, projection, matching, a final check.

For each photograph:

1. **Seeds.** Each seed (an operator's approximate pick) is moved to the nearest measured centre within
   ``SEED_GATE_PX`` or its target's image's size; a seed with none there keeps its own position.
2. **First orientation**, from the seeds: the pose of a camera of the nominal interior orientation
   (c over the pixel size, the principal point) that best fits them (OpenCV's SQPnP, then
   Levenberg-Marquardt): four seeds suffice, coplanar or not, since the interior is known.
3. **Matching.** Every target of the layout in front of the camera (and, with a normal, facing it) is
   projected; each projection takes the nearest centre within the gate, unless a second centre lies
   within twice the gate (ambiguous) or another projection claims the same centre (both ambiguous):
   an ambiguous target is left out and counted.  The first gate is a third of the projected targets'
   median spacing (no target can be mistaken for its neighbour); the pose is refined on the matches,
   with the principal distance and two radial distortion terms once ``MIN_POINTS_FOR_LENS`` are matched
   (a robust soft-L1 loss), and the gate shrinks to ``GATE_K`` times the residuals' robust RMS (never
   below ``MIN_GATE_PX``, 4 px, never above the gate before), until the matches no longer change.
4. **Final check**: the photograph's own resection (pose, c, K1, K2, P1, P2) on its matches; a match
   whose residual exceeds ``CHECK_K`` robust sigmas (and ``MIN_GATE_PX``) is rejected.  The approximate
   target coordinates (a design layout) leave residuals of their own, which the robust sigma absorbs;
   a wrong identification is a target spacing off.

The camera model here (OpenCV's: pinhole, radial and tangential terms) only serves to find and check
the targets; the image coordinates written are the measured centres, corrected for the perspective
eccentricity (:func:`eccentricity_offsets`), and the adjustment models the lens itself (eq. 3.1).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import pandas as pd
from scipy.optimize import least_squares
from scipy.spatial import cKDTree

from .layout import plane_basis

SEED_GATE_PX = 8.0
MIN_SEEDS = 4
MIN_POINTS_FOR_LENS = 15  # matches before c and the radial terms are estimated too
GATE_K = 5.0
CHECK_K = 5.0
# the gate and the final check never go below this: a design layout's local errors (a sheet that is not flat, a
# shell that is not the design's) move a target by a few pixels against its neighbours (DBAT's sheet: 2 to 4 px,
# 19 of 2,074 points not identified at 2 px, 4 at 4 px), while a wrong identification is a target spacing off
MIN_GATE_PX = 4.0
MAX_ROUNDS = 8
AMBIGUITY_FACTOR = 2.0
RIM_SAMPLES = 90  # points of a disc's projected rim for the eccentricity


@dataclass
class Orientation:
    """A photograph's pose and lens for projecting the layout (OpenCV's camera model, pixel centres at
    integers, so the pipeline's pixel coordinates less 0.5)."""

    rvec: np.ndarray
    tvec: np.ndarray
    focal_px: float
    principal_px: tuple
    distortion: np.ndarray = field(default_factory=lambda: np.zeros(5))

    def matrix(self) -> np.ndarray:
        return np.array([[self.focal_px, 0.0, self.principal_px[0]], [0.0, self.focal_px, self.principal_px[1]],
                         [0.0, 0.0, 1.0]])

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n, 2) pipeline pixel coordinates of object points, and (n,) depth along the optical axis."""
        R, _ = cv2.Rodrigues(self.rvec)
        depth = (points @ R.T + self.tvec.reshape(1, 3))[:, 2]
        xy, _ = cv2.projectPoints(points.reshape(-1, 1, 3), self.rvec, self.tvec, self.matrix(), self.distortion)
        return xy.reshape(-1, 2) + 0.5, depth

    def centre(self) -> np.ndarray:
        R, _ = cv2.Rodrigues(self.rvec)
        return -R.T @ self.tvec.reshape(3)

    def record(self) -> dict:
        """The pose as a row of ``measure/orientations.parquet``: ``r11`` .. ``r33`` (the computer-vision rotation,
        rows right, down, forward: ``p = R (X - C)``), ``Xc``, ``Yc``, ``Zc`` (the layout's frame), ``focal_px``,
        ``k1``, ``k2``, ``p1``, ``p2`` (OpenCV's lens terms, normalised coordinates)."""
        R, _ = cv2.Rodrigues(self.rvec)
        centre = self.centre()
        row = {f"r{i + 1}{j + 1}": float(R[i, j]) for i in range(3) for j in range(3)}
        row |= {"Xc": float(centre[0]), "Yc": float(centre[1]), "Zc": float(centre[2]), "focal_px": self.focal_px}
        return row | dict(zip(("k1", "k2", "p1", "p2"), (float(v) for v in self.distortion[:4])))


@dataclass
class Identification:
    """One photograph's matches: ``matches`` (point, centre index, residual px) and what was left out."""

    orientation: Orientation
    matches: pd.DataFrame  # point, centre (index into the centres), dx, dy (resection residual, px)
    ambiguous: list  # targets left out as ambiguous
    checked_out: list  # targets rejected by the final check
    projected: int  # targets projected into the photograph
    rms_px: float  # RMS resection residual of the matches (per coordinate)


class OrientationFailed(Exception):
    """A photograph that its seeds cannot orient (the caller names it)."""


def first_orientation(seed_points: np.ndarray, seed_xy: np.ndarray, focal_px: float,
                      principal_px: tuple) -> Orientation:
    """Pose from >= 4 seeds (object (k, 3), pipeline pixels (k, 2)) with the nominal interior."""
    if len(seed_points) < MIN_SEEDS:
        raise OrientationFailed(f"{len(seed_points)} seed(s), at least {MIN_SEEDS} are needed")
    K = np.array([[focal_px, 0, principal_px[0]], [0, focal_px, principal_px[1]], [0, 0, 1.0]])
    obj = np.ascontiguousarray(seed_points, np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(seed_xy - 0.5, np.float64).reshape(-1, 1, 2)
    try:
        ok, rvec, tvec = cv2.solvePnP(obj, img, K, None, flags=cv2.SOLVEPNP_SQPNP)
        if ok:
            rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, None, rvec, tvec)
    except cv2.error:  # degenerate seeds: all at one place, or on one line
        ok = False
    if not ok:
        raise OrientationFailed("no camera pose fits the seeds (are they at distinct places, not on one line?)")
    orientation = Orientation(rvec.reshape(3), tvec.reshape(3), focal_px, principal_px)
    xy, depth = orientation.project(seed_points)
    if (depth <= 0).any():
        raise OrientationFailed("the seeds' pose puts targets behind the camera")
    return orientation


def refine(orientation: Orientation, points: np.ndarray, xy: np.ndarray, lens: bool,
           tangential: bool = False) -> Orientation:
    """The pose (and with ``lens`` c, K1, K2; with ``tangential`` P1, P2 too) fitted to matched points."""
    n_lens = (3 if lens else 0) + (2 if tangential else 0)
    start = np.concatenate([orientation.rvec, orientation.tvec,
                            [orientation.focal_px, orientation.distortion[0], orientation.distortion[1],
                             orientation.distortion[2], orientation.distortion[3]][:n_lens]])
    target = (xy - 0.5).reshape(-1)
    principal = orientation.principal_px
    scale = max(orientation.focal_px, 1.0)

    def unpack(p):
        dist = orientation.distortion.copy()
        focal = orientation.focal_px
        if lens:
            focal, dist[0], dist[1] = p[6], p[7], p[8]
        if tangential:
            dist[2], dist[3] = p[9], p[10]
        return Orientation(p[:3].copy(), p[3:6].copy(), float(focal), principal, dist)

    def residual(p):
        o = unpack(p)
        proj, _ = cv2.projectPoints(points.reshape(-1, 1, 3), o.rvec, o.tvec, o.matrix(), o.distortion)
        return proj.reshape(-1) - target

    x_scale = np.concatenate([np.full(3, 1e-3), np.full(3, 1e-3 * max(np.abs(orientation.tvec).max(), 1.0)),
                              [scale * 1e-3, 1e-2, 1e-2, 1e-3, 1e-3][:n_lens]])
    fit = least_squares(residual, start, loss="soft_l1", f_scale=1.0, x_scale=x_scale, max_nfev=200)
    return unpack(fit.x)


def robust_sigma(values: np.ndarray) -> float:
    """1.4826 times the median absolute value (the values are residuals about zero)."""
    return float(1.4826 * np.median(np.abs(values))) if len(values) else np.inf


def _facing(orientation: Orientation, points: np.ndarray, normals: np.ndarray | None) -> np.ndarray:
    if normals is None:
        return np.ones(len(points), bool)
    to_camera = orientation.centre()[None, :] - points
    with np.errstate(invalid="ignore"):
        ok = np.einsum("ij,ij->i", to_camera, normals) > 0
    return ok | ~np.isfinite(normals).all(axis=1)


def _match(projected: np.ndarray, centres: np.ndarray, gate: float):
    """Nearest centre of each projection within ``gate``: (index or -1, ambiguous flag) per projection."""
    if not len(centres) or not len(projected):
        return np.full(len(projected), -1), np.zeros(len(projected), bool)
    tree = cKDTree(centres)
    k = min(2, len(centres))
    dist, idx = tree.query(projected, k=k)
    if k == 1:
        dist, idx = dist[:, None], idx[:, None]
        dist = np.column_stack([dist, np.full(len(dist), np.inf)])
        idx = np.column_stack([idx, np.full(len(idx), -1)])
    near = dist[:, 0] <= gate
    ambiguous = near & (dist[:, 1] <= AMBIGUITY_FACTOR * gate)
    chosen = np.where(near & ~ambiguous, idx[:, 0], -1)
    taken = chosen[chosen >= 0]
    counts = np.bincount(taken, minlength=len(centres))
    shared = (chosen >= 0) & (counts[np.maximum(chosen, 0)] > 1)
    ambiguous |= shared
    chosen[shared] = -1
    return chosen, ambiguous


def identify(centres_xy: np.ndarray, layout: np.ndarray, normals: np.ndarray | None, orientation: Orientation,
             image_size: tuple) -> Identification:
    """Match measured centres (pipeline pixels, (k, 2)) to the layout's targets ((n, 3) object coordinates).

    The layout is approximate (a design): its errors leave resection residuals that vary smoothly over
    the photograph (a sheet that is not flat, a shell that is not the design's), several times the centres'
    own.  Each projection is therefore moved by the median residual of its ``NEIGHBOURS`` nearest matched
    targets before it is matched, and the gate and the final check judge a residual against that median:
    a wrong identification, a spacing off, stands out; a target where the layout is wrong does not.

    Parameters
    ----------
    orientation : the first orientation (:func:`first_orientation`)
    normals : (n, 3) outward normals (NaN rows: unknown), or None

    Returns
    -------
    :class:`Identification`; ``matches.point`` indexes ``layout``.
    """
    width, height = image_size
    gate = None
    previous = None
    local = np.zeros((len(layout), 2))
    for _ in range(MAX_ROUNDS):
        xy, depth = orientation.project(layout)
        inside = (depth > 0) & _facing(orientation, layout, normals) & (xy[:, 0] >= 0) & (xy[:, 0] <= width) \
            & (xy[:, 1] >= 0) & (xy[:, 1] <= height)
        if gate is None:
            gate = _first_gate(xy[inside])
        chosen = np.full(len(layout), -1)
        ambiguous = np.zeros(len(layout), bool)
        chosen[inside], ambiguous[inside] = _match(xy[inside] - local[inside], centres_xy, gate)
        matched = np.flatnonzero(chosen >= 0)
        if len(matched) < MIN_SEEDS:
            raise OrientationFailed(f"only {len(matched)} target(s) found where the seeds' orientation puts them")
        orientation = refine(orientation, layout[matched], centres_xy[chosen[matched]],
                             lens=len(matched) >= MIN_POINTS_FOR_LENS)
        xy = orientation.project(layout)[0]
        residual = xy[matched] - centres_xy[chosen[matched]]
        local = _local_residual(xy, xy[matched], residual)
        departure = residual - _local_residual(xy[matched], xy[matched], residual, skip_self=True)
        gate = min(gate, max(GATE_K * robust_sigma(departure.ravel()), MIN_GATE_PX))
        key = tuple(chosen)
        if key == previous:
            break
        previous = key
    # the final check: the photograph's own resection on its matches, each residual against its neighbours'
    matched = np.flatnonzero(chosen >= 0)
    lens = len(matched) >= MIN_POINTS_FOR_LENS
    orientation = refine(orientation, layout[matched], centres_xy[chosen[matched]], lens=lens, tangential=lens)
    xy = orientation.project(layout)[0]
    residual = xy[matched] - centres_xy[chosen[matched]]
    departure = residual - _local_residual(xy[matched], xy[matched], residual, skip_self=True)
    limit = max(CHECK_K * robust_sigma(departure.ravel()), MIN_GATE_PX)
    bad = np.hypot(departure[:, 0], departure[:, 1]) > limit * np.sqrt(2)
    checked_out = matched[bad].tolist()
    good = matched[~bad]
    residual = residual[~bad]
    matches = pd.DataFrame({"point": good, "centre": chosen[good], "dx": residual[:, 0], "dy": residual[:, 1]})
    rms = float(np.sqrt(np.mean(residual ** 2))) if len(residual) else np.nan
    return Identification(orientation=orientation, matches=matches, ambiguous=np.flatnonzero(ambiguous).tolist(),
                          checked_out=checked_out, projected=int(inside.sum()), rms_px=rms)


NEIGHBOURS = 6  # matched targets whose median residual is a projection's local correction


def _local_residual(at: np.ndarray, matched_xy: np.ndarray, residual: np.ndarray, skip_self: bool = False):
    """The median residual of the ``NEIGHBOURS`` matched targets nearest each position, (len(at), 2)."""
    k = min(NEIGHBOURS + (1 if skip_self else 0), len(matched_xy))
    if k <= (1 if skip_self else 0):
        return np.zeros((len(at), 2))
    _, idx = cKDTree(matched_xy).query(at, k=k)
    idx = idx.reshape(len(at), k)
    if skip_self:
        idx = idx[:, 1:]
    return np.median(residual[idx], axis=1)


def _first_gate(projected: np.ndarray) -> float:
    """A third of the projected targets' median nearest-neighbour spacing (px)."""
    if len(projected) < 2:
        return 50.0
    dist, _ = cKDTree(projected).query(projected, k=2)
    return float(np.median(dist[:, 1]) / 3.0)


def eccentricity_offsets(orientation: Orientation, points: np.ndarray, normals: np.ndarray,
                         diameters: np.ndarray) -> np.ndarray:
    """The image of each disc's centre less the centre of the ellipse fitted to its image, (n, 2) px.

    A circle's perspective image is an ellipse whose centre is not the image of the circle's centre; through
    a lens it is not even an ellipse, and the ellipse the measure fits to its outline has a centre of its own.
    Both are modelled here, as the measure sees them: the disc's plane through ``points`` with unit ``normals``
    and the pose give the plane's homography ``H = [R u, R v, R X0 + t]`` (u, v a basis of the plane); the
    disc's rim (``RIM_SAMPLES`` points of ``s^2 + t^2 = r^2``) is mapped by H and taken through the lens (the
    orientation's principal distance and distortion), and a direct ellipse fit to that outline is compared
    with the image of ``H (0, 0, 1)``, the disc's centre, taken through the same lens.  The measured ellipse
    centre plus this offset is the image of the target's centre.  On rendered photographs of 62 px targets
    through the simulator's 24 mm lens this took the centre error from 0.0060 to 0.0052 px RMS and err / sigma
    from 1.2-1.37 to 1.04-1.14 (the perspective alone, without the lens's curvature of the outline, left that).
    Rows with a NaN normal or diameter are NaN.
    """
    R, _ = cv2.Rodrigues(orientation.rvec)
    t = orientation.tvec.reshape(3)
    n = np.asarray(normals, float)
    u, v = plane_basis(n)  # NaN rows (no normal) stay NaN, and are left out below
    H = np.stack([u @ R.T, v @ R.T, points @ R.T + t], axis=2)  # (n, 3, 3), columns R u, R v, R X0 + t
    r = np.asarray(diameters, float) / 2
    out = np.full((len(points), 2), np.nan)
    ok = np.flatnonzero(np.isfinite(n).all(axis=1) & np.isfinite(r))
    if not len(ok):
        return out
    centre_px = np.empty((len(ok), 2))
    angle = np.linspace(0.0, 2 * np.pi, RIM_SAMPLES, endpoint=False)
    for k, i in enumerate(ok):
        # the disc's rim in the plane, projected (H) and taken through the lens: the outline the photograph
        # shows, whose fitted ellipse's centre is what the measure found
        rim = H[i] @ np.stack([r[i] * np.cos(angle), r[i] * np.sin(angle), np.ones_like(angle)])
        rays = np.vstack([rim[:2] / rim[2], np.ones(RIM_SAMPLES)]).T
        outline, _ = cv2.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), orientation.matrix(),
                                       orientation.distortion)
        outline = outline.reshape(-1, 2)
        mean = outline.mean(axis=0)  # (float32 coordinates about the outline's mean keep 1e-6 px)
        (cx, cy), _, _ = cv2.fitEllipseDirect((outline - mean).astype(np.float32))
        centre_px[k] = mean + (cx, cy)
    centres = H[ok][:, :, 2]  # the discs' centres, camera frame
    rays = np.column_stack([centres[:, :2] / centres[:, 2:], np.ones(len(ok))])
    image, _ = cv2.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), orientation.matrix(),
                                 orientation.distortion)
    out[ok] = image.reshape(-1, 2) - centre_px
    return out
