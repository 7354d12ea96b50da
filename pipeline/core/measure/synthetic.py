"""Simulated photographs of circular flat targets, with the true image of every target's centre.

A deterministic, off-screen renderer for testing a sub-pixel target measurement (to 0.01 px): each target
is a flat filled disc (a point, the unit outward normal of its plane, a diameter in m) photographed by a
camera of eq. 2.1 with the lens distortion of eq. 3.1 (``docs/conventions.md``).

Geometry
--------
A pixel position ``(col, row)`` (origin at the top-left corner of the top-left pixel, column right, row
down: pixel (i, j) covers ``col in [j, j + 1]``, ``row in [i, i + 1]``) is a *measured* plate position
(:func:`~pipeline.core.camera.geometry.px_to_mm`); adding the correction of eq. 3.1 gives the ideal
(projective) one, ``ideal = measured + correction(measured)``.  Eq. 2.1 says that the object point seen there
lies, in the camera frame ``T (X - Xc)``, on the line through the projection centre along
``r = (x - xp, y - yp, c)``; a point is in front of the camera where its third camera coordinate (the
denominator of eq. 2.1) is negative.  That ray meets the plane of a target (centre ``p``, normal ``m``, both in
the camera frame) at ``s r`` with ``s = (m . p) / (m . r)``, and the pixel position sees the target when
``|s r - p| <= D / 2``.  The disc's image is so found by back-projection, through perspective *and* distortion,
with no approximation of its shape (it is an ellipse only without distortion).

Coverage
--------
The grey value of a pixel follows the exact share of its area the disc's image covers.  Pixels whose centre
is further from the disc's rim, in the plane, than the pixel's half-diagonal times a bound on the gradient of
that distance (m per px) are entirely inside or outside.  The others (the rim's pixels) are split into
``SUBSAMPLES x SUBSAMPLES`` sub-squares; each sub-square's centre is back-projected as above, and its covered
share is the exact area of the sub-square on the disc's side of the rim's tangent there (the in-plane
distance to the rim ``D/2 - |s r - p|``, over its image gradient, is the signed distance in the image; a
straight line cuts a square in closed form, :func:`square_share_below_line`).  The one approximation is the
rim's curvature inside a sub-square of ``h = 1/16`` px: at most ``kappa h^3 / sqrt(2)`` of area per
sub-square, a centroid error bounded by about 1e-3 px for discs of 10 to 40 px and found below 1e-6 px
against exact areas and the conic of a tilted disc's image (``tests/test_synthetic_photographs.py``); an
inside-or-outside test at the same 16 x 16 points would err by up to 1e-3 px.

Note that the coverage-weighted centroid over pixel centres is not the centroid of the covered area even for
exact coverage (each covered piece of a rim pixel counts at its pixel's centre): for an ellipse of
semi-extent ``sigma`` px that bias reaches ``zeta(5/2) / (pi^3 sigma^1.5)``, 1.4e-3 px at ``sigma = 10``.
That is the estimator's, not the renderer's; the tests predict it in closed form.

Photograph
----------
``grey = background + (target - background) * coverage``, optionally times a smooth illumination gain, then
a Gaussian blur (optical), then Gaussian noise, rounded and clipped to uint8.  The truth of each target is
the image of the disc's *centre* (projected, then distorted: measured coordinates), which is not the centroid
of its image: perspective moves the centroid of a tilted disc's ellipse off the image of its centre.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pandas as pd

from ..camera import distortion, geometry
from .layout import plane_basis

SUBSAMPLES = 16  # sub-squares per side of a rim pixel
RIM_BLOCK = 32  # rim pixels worked on at once
ROW_BLOCK = 256  # image rows finished (illumination, noise, rounding) at once
RIM_POINTS = 72  # points of a disc's rim projected for its bounding box and its image's size
LEVELS = {"dark": (200.0, 40.0), "bright": (40.0, 230.0)}  # (background, target) grey levels by polarity
MAX_INCIDENCE_DEG = 80.0  # a target seen more obliquely than this is edge-on: not drawn
MIN_DIAMETER_PX = 2.0  # a target whose image is smaller than this (major axis) is not drawn
HALF_DIAGONAL = np.sqrt(0.5)  # px, from a pixel's centre to its corners
GRADIENT_SAFETY = 1.25  # the largest gradient met in the patch, times this, bounds it inside each pixel


@dataclass(frozen=True, eq=False)
class PlateCamera:
    """A digital camera of eq. 2.1 and eq. 3.1.

    image_size : (W, H) px; pixel_size : mm; T : (3, 3) rotation of eq. 2.1 (rows -right, -up, -view);
    centre : (3,) projection centre, m; c, xp, yp : mm; coefficients : K1..P2 of eq. 3.1 (mm-based).
    """

    image_size: tuple
    pixel_size: float
    T: np.ndarray
    centre: np.ndarray
    c: float
    xp: float
    yp: float
    coefficients: dict

    def camera_frame(self, points: np.ndarray) -> np.ndarray:
        """(n, 3) camera-frame coordinates ``T (X - Xc)`` of (n, 3) object points, m."""
        return (np.asarray(points, float) - self.centre) @ self.T.T

    def rays(self, col: np.ndarray, row: np.ndarray) -> np.ndarray:
        """(n, 3) camera-frame ray directions ``(x - xp, y - yp, c)`` (mm) of (n,) measured pixel positions.

        The pixel position is a measured plate position; the correction of eq. 3.1 added to it gives the
        ideal one, whose ray eq. 2.1 defines (the object point is at ``s r`` with ``s < 0``).
        """
        x, y = geometry.px_to_mm(col, row, self.pixel_size, self.image_size)
        rays = np.empty((len(x), 3))
        rays[:, 0], rays[:, 1], rays[:, 2] = x, y, self.c
        if any(self.coefficients.get(term, 0.0) for term in distortion.TERMS):
            # eq. 3.1 through distortion's own evaluation (its derivatives by K1..P2 are not needed here)
            corr, _ = distortion.correction_and_principal_point_derivatives(
                rays[:, :2], self.xp, self.yp, distortion.coefficient_array(self.coefficients))
            rays[:, :2] += corr
        rays[:, 0] -= self.xp
        rays[:, 1] -= self.yp
        return rays

    def measured_px(self, cam: np.ndarray) -> np.ndarray:
        """(n, 2) measured pixel positions (col, row) of (n, 3) camera-frame points in front of the camera.

        Ideal plate coordinates by eq. 2.1, distorted by inverting eq. 3.1 (:func:`distortion.distort`);
        NaN where the inversion does not converge (far outside the image, where eq. 3.1 means nothing).
        """
        with np.errstate(all="ignore"):
            ideal = np.column_stack([self.xp + self.c * cam[:, 0] / cam[:, 2],
                                     self.yp + self.c * cam[:, 1] / cam[:, 2]])
            measured = distortion.distort(ideal, self.xp, self.yp, self.coefficients)
            back = measured + distortion.correction(measured[:, 0], measured[:, 1], self.xp, self.yp,
                                                    self.coefficients)
            converged = np.abs(back - ideal).max(axis=1, initial=0.0) < 1e-4 * self.pixel_size
            ok = np.all(np.isfinite(back), axis=1) & converged
        col, row = geometry.mm_to_px(measured[:, 0], measured[:, 1], self.pixel_size, self.image_size)
        out = np.column_stack([col, row])
        out[~ok] = np.nan
        return out


def square_share_below_line(d: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Share of a unit square's area on the side ``n . u <= d`` of a line, ``u`` from the square's centre.

    Parameters
    ----------
    d : (...) ndarray, the line's offset from the square's centre along the unit normal ``n``, in side lengths
    a, b : (...) ndarrays, ``|n_x|`` and ``|n_y|`` (``a^2 + b^2 = 1``)

    Returns
    -------
    (...) ndarray in [0, 1]: the distribution function of ``a U + b V``, U and V uniform on [-1/2, 1/2]
    (a trapezoidal density: quadratic where the line cuts a corner, linear where it cuts two opposite sides).
    """
    hi, lo = np.maximum(a, b), np.maximum(np.minimum(a, b), 1e-12)
    t = -np.abs(d)  # the share is odd-symmetric about one half: work on the lower half
    corner = (t + 0.5 * (hi + lo)) ** 2 / (2.0 * hi * lo)
    lower = np.where(t <= -0.5 * (hi + lo), 0.0, np.where(t <= -0.5 * (hi - lo), corner, 0.5 + t / hi))
    return np.where(d <= 0.0, lower, 1.0 - lower)


def _plane_radius(camera: PlateCamera, col, row, centre_cam: np.ndarray, normal_cam: np.ndarray) -> np.ndarray:
    """In-plane distance (m) from the target's centre of the points seen at measured pixel positions.

    ``col``, ``row`` : arrays of one shape (px); returns that shape (inf where the ray misses the plane).
    """
    col, row = np.asarray(col, float), np.asarray(row, float)
    r = camera.rays(col.ravel(), row.ravel())
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (normal_cam @ centre_cam) / (r @ normal_cam)
        q = s[:, None] * r - centre_cam
        rho = np.sqrt(np.einsum("ij,ij->i", q, q))
    return np.where(np.isfinite(rho), rho, np.inf).reshape(col.shape)


def _rim_coverage(camera, rows, cols, radius, centre_cam, normal_cam, n_sub: int) -> np.ndarray:
    """(m,) covered share of the rim pixels (rows, cols) by sub-squares, each cut by the rim's tangent.

    Every sub-square's centre is back-projected to the target's plane; the in-plane distance to the rim
    ``radius - rho`` over the image gradient of ``rho`` (central differences over the sub-grid, m per px) is
    the signed distance, in px, from the sub-square's centre to the rim's tangent line.  The pixels go in
    blocks of ``RIM_BLOCK`` (vectorised within a block: its arrays stay small and in the cache).
    """
    h = 1.0 / n_sub
    offsets = (np.arange(n_sub) + 0.5) * h
    share = np.empty(len(rows))
    for start in range(0, len(rows), RIM_BLOCK):
        block = slice(start, start + RIM_BLOCK)
        shape = (len(rows[block]), n_sub, n_sub)
        sub_col = np.broadcast_to(cols[block, None, None] + offsets[None, None, :], shape)
        sub_row = np.broadcast_to(rows[block, None, None] + offsets[None, :, None], shape)
        rho = _plane_radius(camera, sub_col, sub_row, centre_cam, normal_cam)
        g_row, g_col = np.gradient(rho, h, axis=(1, 2), edge_order=2)
        g = np.hypot(g_row, g_col)
        with np.errstate(divide="ignore", invalid="ignore"):
            d = (radius - rho) / (g * h)  # sub-square side lengths, positive inside
            sub = square_share_below_line(d, np.abs(g_col) / g, np.abs(g_row) / g)
        sub = np.where(np.isfinite(sub), sub, (rho <= radius).astype(float))
        share[block] = sub.mean(axis=(1, 2))
    return share


def disc_coverage(camera: PlateCamera, box: tuple, radius: float, centre_cam: np.ndarray,
                  normal_cam: np.ndarray, n_sub: int = SUBSAMPLES) -> np.ndarray:
    """Share of each pixel of a box covered by one disc's image (perspective and distortion).

    Parameters
    ----------
    camera : PlateCamera
    box : (row0, row1, col0, col1) the pixels ``row0 <= i < row1``, ``col0 <= j < col1``
    radius : float, the disc's radius, m
    centre_cam, normal_cam : (3,) the disc's centre and unit normal in the camera frame ``T (X - Xc)``
    n_sub : sub-squares per side of a rim pixel

    Returns
    -------
    (row1 - row0, col1 - col0) float ndarray in [0, 1].  A pixel is entirely inside (outside) when the
    in-plane distance at its centre is below (above) the radius by more than the half-diagonal times a bound
    on that distance's gradient (Lipschitz); only the others are sub-sampled (:func:`_rim_coverage`).
    """
    row0, row1, col0, col1 = box
    rows, cols = np.mgrid[row0:row1, col0:col1].astype(float)
    rho = _plane_radius(camera, cols + 0.5, rows + 0.5, centre_cam, normal_cam)
    finite = np.where(np.isfinite(rho), rho, np.nan)
    g_row, g_col = np.gradient(finite) if min(finite.shape) > 1 else (np.zeros_like(finite),) * 2
    bound = GRADIENT_SAFETY * np.nanmax(np.hypot(g_row, g_col)) * HALF_DIAGONAL
    coverage = (rho < radius).astype(float)
    rim = ~(np.abs(rho - radius) > bound)  # NaN bound or distance: sub-sample
    if np.any(rim):
        coverage[rim] = _rim_coverage(camera, rows[rim], cols[rim], radius, centre_cam, normal_cam, n_sub)
    return coverage


def _targets(points, normals, diameters) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The targets as (n, 3) points, (n, 3) unit normals and (n,) diameters, checked."""
    points = np.asarray(points, float).reshape(-1, 3)
    normals = np.asarray(normals, float).reshape(-1, 3)
    diameters = np.broadcast_to(np.asarray(diameters, float), (len(points),)).copy()
    if len(normals) != len(points):
        raise ValueError(f"{len(points)} points but {len(normals)} normals")
    length = np.linalg.norm(normals, axis=1)
    if not (np.all(np.isfinite(points)) and np.all(length > 0) and np.all(diameters > 0)):
        raise ValueError("every target needs finite coordinates, a non-zero normal and a positive diameter")
    return points, normals / length[:, None], diameters


def _rim_images(camera: PlateCamera, points, normals, diameters, front) -> np.ndarray:
    """(n, RIM_POINTS, 2) measured pixel positions of points on each disc's rim (NaN where not ``front``)."""
    e1, e2 = plane_basis(normals)
    angle = np.linspace(0.0, 2.0 * np.pi, RIM_POINTS, endpoint=False)
    rim = (points[:, None, :] + 0.5 * diameters[:, None, None]
           * (np.cos(angle)[None, :, None] * e1[:, None, :] + np.sin(angle)[None, :, None] * e2[:, None, :]))
    rim_px = np.full((len(points), RIM_POINTS, 2), np.nan)
    rim_px[front] = camera.measured_px(camera.camera_frame(rim[front].reshape(-1, 3))).reshape(-1, RIM_POINTS, 2)
    return rim_px


def target_images(camera: PlateCamera, points, normals, diameters, *, max_incidence_deg=MAX_INCIDENCE_DEG,
                  min_diameter_px=MIN_DIAMETER_PX) -> tuple[pd.DataFrame, np.ndarray]:
    """Where each target's centre and rim are imaged, and whether it is drawn and visible.

    A target is drawn when the whole disc is in front of the camera (its highest camera-frame coordinate
    below zero), its face is turned to the camera at most ``max_incidence_deg`` off its normal, the image of
    its rim (``RIM_POINTS`` points, distorted) touches the image and its major axis is ``min_diameter_px`` or
    more; it is visible when drawn and entirely inside the image, a pixel clear of the border.

    Parameters
    ----------
    camera : PlateCamera
    points : (n, 3) target centres, m; normals : (n, 3) unit outward normals; diameters : (n,) or scalar, m

    Returns
    -------
    truth : DataFrame, one row per target in input order: ``x``, ``y`` (px, measured: the centre projected
        by eq. 2.1 then distorted; NaN behind the camera or where eq. 3.1 cannot be inverted),
        ``diameter_px`` (the image's major axis, approximately: the longest of the rim's diameters),
        ``visible``, ``drawn``, ``reason`` (why not visible: "behind", "facing away", "edge-on", "outside",
        "small", "cut" (drawn, but cut by the image's border); "" when visible)
    boxes : (n, 4) int, (row0, row1, col0, col1) the pixels worked on for each drawn target (zeros if not)
    """
    points, normals, diameters = _targets(points, normals, diameters)
    cam = camera.camera_frame(points)
    normal_cam = normals @ camera.T.T
    front = cam[:, 2] + 0.5 * diameters * np.hypot(normal_cam[:, 0], normal_cam[:, 1]) < 0.0
    cos_incidence = -np.einsum("ij,ij->i", normal_cam, cam) / np.linalg.norm(cam, axis=1)
    centre_px = np.full((len(points), 2), np.nan)
    centre_px[front] = camera.measured_px(cam[front])
    rim_px = _rim_images(camera, points, normals, diameters, front)
    half = RIM_POINTS // 2
    with np.errstate(invalid="ignore"):
        diameter_px = np.max(np.linalg.norm(rim_px[:, :half] - rim_px[:, half:], axis=2), axis=1, initial=0.0)
        lo, hi = np.min(rim_px, axis=1), np.max(rim_px, axis=1)  # (n, 2): col, row
    width, height = camera.image_size
    inside = np.all(lo >= 1.0, axis=1) & (hi[:, 0] <= width - 1.0) & (hi[:, 1] <= height - 1.0)
    overlaps = np.all(hi >= 0.0, axis=1) & (lo[:, 0] < width) & (lo[:, 1] < height)
    reason = np.select(
        [~front, cos_incidence <= 0.0, cos_incidence < np.cos(np.radians(max_incidence_deg)),
         ~(np.all(np.isfinite(rim_px), axis=(1, 2)) & overlaps), ~(diameter_px >= min_diameter_px), ~inside],
        ["behind", "facing away", "edge-on", "outside", "small", "cut"], "")
    drawn = (reason == "") | (reason == "cut")
    # a pixel of margin, and the rim's bulge between its points (R (1 - cos(pi / RIM_POINTS)))
    pad = 1.0 + 0.5 * diameter_px[drawn, None] * (1.0 - np.cos(np.pi / RIM_POINTS))
    boxes = np.zeros((len(points), 4), int)
    boxes[drawn] = np.column_stack([np.floor(lo[drawn, 1] - pad[:, 0]), np.ceil(hi[drawn, 1] + pad[:, 0]),
                                    np.floor(lo[drawn, 0] - pad[:, 0]), np.ceil(hi[drawn, 0] + pad[:, 0])])
    boxes[:, 0:2] = np.clip(boxes[:, 0:2], 0, height)
    boxes[:, 2:4] = np.clip(boxes[:, 2:4], 0, width)
    truth = pd.DataFrame({"x": centre_px[:, 0], "y": centre_px[:, 1],
                          "diameter_px": np.where(front, diameter_px, np.nan),
                          "visible": reason == "", "drawn": drawn, "reason": reason})
    return truth, boxes


def render_coverage(camera: PlateCamera, points, normals, diameters, *, max_incidence_deg=MAX_INCIDENCE_DEG,
                    min_diameter_px=MIN_DIAMETER_PX, n_sub: int = SUBSAMPLES) -> tuple[np.ndarray, pd.DataFrame]:
    """The share of every pixel covered by the targets' images, before grey levels, blur and noise.

    Parameters as :func:`target_images`; only the pixels of each drawn target's bounding box (its rim's
    image plus a pixel) are worked on (:func:`disc_coverage`).  Where two targets' images overlap, a pixel
    takes the larger share (occlusion is not modelled).

    Returns
    -------
    coverage : (H, W) float32 ndarray in [0, 1]; truth : DataFrame of :func:`target_images`
    """
    points, normals, diameters = _targets(points, normals, diameters)
    truth, boxes = target_images(camera, points, normals, diameters, max_incidence_deg=max_incidence_deg,
                                 min_diameter_px=min_diameter_px)
    width, height = camera.image_size
    coverage = np.zeros((height, width), np.float32)
    centre_cam, normal_cam = camera.camera_frame(points), normals @ camera.T.T
    for k in np.flatnonzero(truth["drawn"].to_numpy()):
        row0, row1, col0, col1 = boxes[k]
        if row1 <= row0 or col1 <= col0:
            continue
        patch = disc_coverage(camera, tuple(boxes[k]), 0.5 * diameters[k], centre_cam[k], normal_cam[k], n_sub)
        window = coverage[row0:row1, col0:col1]
        np.maximum(window, patch.astype(np.float32), out=window)
    return coverage, truth


def render_photograph(*, image_size, pixel_size: float, T, centre, c: float, xp: float = 0.0, yp: float = 0.0,
                      coefficients: dict | None = None, points, normals, diameters, polarity: str = "dark",
                      background: float | None = None, target: float | None = None, blur_sigma_px: float = 0.7,
                      noise_sigma: float = 2.0, illumination: tuple = (0.0, 0.0), seed=0,
                      max_incidence_deg: float = MAX_INCIDENCE_DEG, min_diameter_px: float = MIN_DIAMETER_PX,
                      n_sub: int = SUBSAMPLES) -> tuple[np.ndarray, pd.DataFrame]:
    """A simulated photograph of flat circular targets and the truth of every target's centre.

    Parameters
    ----------
    image_size : (W, H) px; pixel_size : mm
    T : (3, 3) rotation of eq. 2.1 (rows -right, -up, -view); centre : (3,) projection centre, m
    c, xp, yp : principal distance and point, mm
    coefficients : K1, K2, K3 (mm^-2, mm^-4, mm^-6), P1, P2 (mm^-1) of eq. 3.1; missing terms 0; None: none
    points : (n, 3) target centres, m; normals : (n, 3) unit outward normals of the targets' planes;
    diameters : (n,) or scalar, m
    polarity : "dark" (targets darker than the ground, default levels 200 and 40) or "bright"
        (retro-reflective, default levels 40 and 230)
    background, target : grey levels (default by polarity); the polarity must agree with them
    blur_sigma_px : standard deviation of the Gaussian optical blur, px (0: none)
    noise_sigma : standard deviation of the Gaussian noise, grey levels (0: none)
    illumination : (gx, gy) relative change of a linear illumination gain across the width and the height
        (gain ``1 + gx (col / W - 1/2) + gy (row / H - 1/2)``, applied before the blur); (0, 0): none
    seed : int, None or numpy Generator, for the noise
    max_incidence_deg, min_diameter_px, n_sub : see :func:`target_images`, :func:`disc_coverage`

    Returns
    -------
    image : (H, W) uint8
    truth : DataFrame, one row per target in input order: ``x``, ``y`` (px, pixel convention of
        ``docs/conventions.md``: the measured image of the disc's centre), ``diameter_px``, ``visible``,
        ``drawn``, ``reason`` (:func:`target_images`)
    """
    if polarity not in LEVELS:
        raise ValueError(f"polarity must be 'dark' or 'bright', not {polarity!r}")
    default_background, default_target = LEVELS[polarity]
    background = default_background if background is None else float(background)
    target = default_target if target is None else float(target)
    if (target < background) != (polarity == "dark") or target == background:
        raise ValueError(f"{polarity} targets need target level {'<' if polarity == 'dark' else '>'} "
                         f"background level (got {target} and {background})")
    camera = PlateCamera(tuple(int(v) for v in image_size), float(pixel_size), np.asarray(T, float),
                         np.asarray(centre, float), float(c), float(xp), float(yp), dict(coefficients or {}))
    coverage, truth = render_coverage(camera, points, normals, diameters, max_incidence_deg=max_incidence_deg,
                                      min_diameter_px=min_diameter_px, n_sub=n_sub)
    image = _finish(coverage, background, target, illumination, blur_sigma_px, noise_sigma, seed)
    return image, truth


def _finish(grey: np.ndarray, background, target, illumination, blur_sigma_px, noise_sigma, seed) -> np.ndarray:
    """The uint8 photograph from the (H, W) float32 coverage, worked on in place (it is overwritten).

    Grey levels, then the illumination gain, the blur (the whole image), the noise, the rounding; the noise
    is drawn ``ROW_BLOCK`` rows at a time (one buffer, no second full-size array).
    """
    height, width = grey.shape
    grey *= np.float32(target - background)
    grey += np.float32(background)
    if any(illumination):
        gain_col = np.float32(illumination[0]) * ((np.arange(width, dtype=np.float32) + 0.5) / width - 0.5)
        gain_row = np.float32(illumination[1]) * ((np.arange(height, dtype=np.float32) + 0.5) / height - 0.5)
        for start in range(0, height, ROW_BLOCK):
            grey[start:start + ROW_BLOCK] *= 1.0 + gain_col[None, :] + gain_row[start:start + ROW_BLOCK, None]
    if blur_sigma_px > 0:
        cv2.GaussianBlur(grey, (0, 0), sigmaX=float(blur_sigma_px), sigmaY=float(blur_sigma_px), dst=grey,
                         borderType=cv2.BORDER_REPLICATE)
    rng = np.random.default_rng(seed)
    noise = np.empty((min(ROW_BLOCK, height), width), np.float32)
    image = np.empty((height, width), np.uint8)
    for start in range(0, height, ROW_BLOCK):
        rows = grey[start:start + ROW_BLOCK]
        if noise_sigma > 0:
            block = noise[:len(rows)]
            rng.standard_normal(dtype=np.float32, out=block)
            block *= np.float32(noise_sigma)
            rows += block
        np.rint(rows, out=rows)
        np.clip(rows, 0, 255, out=rows)
        image[start:start + ROW_BLOCK] = rows
    return image


def jpeg_bytes(image: np.ndarray, quality: int = 90) -> bytes:
    """The image as a JPEG file's bytes at ``quality`` (0-100); (H, W) or (H, W, 3) uint8."""
    ok, encoded = cv2.imencode(".jpg", np.ascontiguousarray(image), [int(cv2.IMWRITE_JPEG_QUALITY), int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return encoded.tobytes()


def jpeg_roundtrip(image: np.ndarray, quality: int = 90) -> np.ndarray:
    """The image after JPEG compression at ``quality`` (0-100) and decompression, in memory.

    Parameters
    ----------
    image : (H, W) uint8 (grey) or (H, W, 3) uint8
    Returns
    -------
    ndarray of the same shape, uint8
    """
    encoded = np.frombuffer(jpeg_bytes(image, quality), np.uint8)
    flag = cv2.IMREAD_GRAYSCALE if image.ndim == 2 else cv2.IMREAD_COLOR
    return cv2.imdecode(encoded, flag)
