"""Sub-pixel centres of target images: an ellipse through edge points found along rays, or a centroid.

For a target image of 8 px and more (its moment ellipse's minor axis, :mod:`.detect`):

1. ``RAYS`` rays leave the blob's moment centre at equal angles; along each the photograph is sampled
   (bilinear) from 0.4 to 1.6 times the moment ellipse's radius in that direction.
2. The target's level and the ground's are the medians, over the rays, of each ray's innermost and
   outermost samples; on each ray the edge is where the profile crosses their mean, the half level,
   found by linear interpolation between samples (the half level of a blurred step lies on the step for
   any symmetric blur).  A ray whose own ground departs from the blob's by more than a quarter of the
   contrast (a neighbouring mark, a shadow) or that crosses no half level is dropped.
3. A direct least-squares ellipse (Fitzgibbon's, OpenCV's ``fitEllipseDirect``) through the edge points;
   points more than 3 robust sigmas off it are dropped and the ellipse fitted again.
4. The centre's covariance is the geometric fit's: ``s0^2 (J^T J)^-1``, J the derivatives of each edge
   point's distance from the ellipse by the five parameters, s0 the RMS of those distances, each
   distance's variance inflated by the rays' oversampling of the edge (neighbouring rays closer than
   ``EDGE_CORRELATION_PX`` along it do not measure independent edge points).

Below 8 px an ellipse through so few pixels' edges is poorer than the intensity-weighted centroid of
the background-subtracted contrast in a window of 1.5 times the blob; its covariance follows from the
ground's pixel noise.

Coordinates are returned in the pipeline's pixel convention (CONTRACT.md: the origin at the top-left
corner of the first pixel, so a pixel's centre is at +0.5), the OpenCV ones of the blobs plus 0.5.
"""

from __future__ import annotations

import cv2
import numpy as np
import pandas as pd

RAYS = 64
SAMPLES = 49  # per ray, from 0.4 to 1.6 times the approximate radius
RAY_START, RAY_END = 0.4, 1.6
MIN_EDGE_POINTS = 12
EDGE_CORRELATION_PX = 2.0  # edge points closer than this along the edge share their errors (blur, JPEG blocks)
CENTROID_BELOW_PX = 8.0  # minor axis below which the centroid is used
MAX_EDGE_RMS_SHARE = 0.08  # an edge whose RMS departure from the ellipse exceeds this share of its minor axis
PIXEL_CONVENTION_SHIFT = 0.5  # OpenCV's pixel centres are at integers, the pipeline's at +0.5


def measure_centres(gray: np.ndarray, blobs: pd.DataFrame, polarity: str) -> pd.DataFrame:
    """Sub-pixel centres, ellipses and covariances of the candidate blobs.

    Parameters
    ----------
    gray : (H, W) array, the photograph
    blobs : candidates of :func:`pipeline.core.measure.detect.find_blobs` (``x``, ``y``, ``a``, ``b``,
        ``angle`` in OpenCV's pixel convention)
    polarity : "dark" or "bright"

    Returns
    -------
    DataFrame aligned with ``blobs``: ``x``, ``y`` (px, the pipeline's convention), ``sigma_x``,
    ``sigma_y``, ``rho_xy``, ``semi_major``, ``semi_minor`` (px), ``orientation`` (rad, major axis from +x
    towards +y), ``edge_rms`` (px), ``edge_points``, ``method`` ("ellipse" or "centroid") and ``rejected``
    (empty, or why no centre could be measured).
    """
    image = np.asarray(gray, np.float32)
    sign = -1.0 if polarity == "dark" else 1.0
    n = len(blobs)
    out = {name: np.full(n, np.nan) for name in ("x", "y", "sigma_x", "sigma_y", "rho_xy", "semi_major",
                                                  "semi_minor", "orientation", "edge_rms")}
    out["edge_points"] = np.zeros(n, int)
    out["method"] = np.full(n, "", dtype=object)
    out["rejected"] = np.full(n, "", dtype=object)
    if not n:
        return pd.DataFrame(out)
    small = (2 * blobs["b"].to_numpy() < CENTROID_BELOW_PX)
    if small.any():
        _centroids(image, blobs[small], sign, np.flatnonzero(small), out)
    if (~small).any():
        _ellipses(image, blobs[~small], sign, np.flatnonzero(~small), out)
    frame = pd.DataFrame(out)
    frame["method"] = frame["method"].astype(str)
    frame["rejected"] = frame["rejected"].astype(str)
    return frame


def _ray_profiles(image, cx, cy, a, b, angle):
    """Samples along ``RAYS`` rays of each blob: (m, RAYS, SAMPLES) values, positions and directions."""
    theta = np.linspace(0.0, 2 * np.pi, RAYS, endpoint=False)
    rel = theta[None, :] - angle[:, None]
    radius = a[:, None] * b[:, None] / np.hypot(b[:, None] * np.cos(rel), a[:, None] * np.sin(rel))
    t = np.linspace(RAY_START, RAY_END, SAMPLES)
    s = radius[:, :, None] * t[None, None, :]  # (m, R, S) distance from the centre, px
    ux, uy = np.cos(theta)[None, :, None], np.sin(theta)[None, :, None]
    px = (cx[:, None, None] + s * ux).astype(np.float32)
    py = (cy[:, None, None] + s * uy).astype(np.float32)
    m = len(cx)
    values = cv2.remap(image, px.reshape(m * RAYS, SAMPLES), py.reshape(m * RAYS, SAMPLES), cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_REPLICATE).reshape(m, RAYS, SAMPLES)
    return values, s, np.cos(theta), np.sin(theta)


def _edge_points(values, s, sign):
    """Half-level crossings along each ray: (m, R) distance from the centre (NaN where none) and contrast."""
    p = sign * values  # target higher than the ground
    inner = np.median(p[:, :, :3].mean(axis=2), axis=1)
    outer = np.median(p[:, :, -3:].mean(axis=2), axis=1)
    contrast = inner - outer
    half = (inner + outer) / 2
    ray_outer = p[:, :, -3:].mean(axis=2)
    above = p >= half[:, None, None]
    # the first sample below the half level, going outward, after the innermost one above it
    below = ~above
    below[:, :, 0] = False
    first_below = np.argmax(below, axis=2)
    found = below.any(axis=2) & above[:, :, 0]
    k = np.maximum(first_below, 1)
    m_idx, r_idx = np.indices(k.shape)
    p0, p1 = p[m_idx, r_idx, k - 1], p[m_idx, r_idx, k]
    s0, s1 = s[m_idx, r_idx, k - 1], s[m_idx, r_idx, k]
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = (p0 - half[:, None]) / (p0 - p1)
    edge = s0 + frac * (s1 - s0)
    # a ray whose inside dips below the half level again before the crossing is not a clean edge, nor one
    # whose ground is another's (a neighbouring mark)
    clean = found & (np.abs(ray_outer - outer[:, None]) < 0.25 * np.abs(contrast)[:, None])
    return np.where(clean, edge, np.nan), contrast


def _ellipses(image, blobs, sign, rows, out):
    cx, cy = blobs["x"].to_numpy(float), blobs["y"].to_numpy(float)
    a, b = blobs["a"].to_numpy(float), blobs["b"].to_numpy(float)
    angle = blobs["angle"].to_numpy(float)
    values, s, ux, uy = _ray_profiles(image, cx, cy, a, b, angle)
    edge, contrast = _edge_points(values, s, sign)
    for j, row in enumerate(rows):
        ok = np.isfinite(edge[j])
        if ok.sum() < MIN_EDGE_POINTS:
            out["rejected"][row] = "no clear edge"
            continue
        pts = np.column_stack([cx[j] + edge[j, ok] * ux[ok], cy[j] + edge[j, ok] * uy[ok]])
        fit = _fit_ellipse(pts)
        if fit is None:
            out["rejected"][row] = "edge not elliptical"
            continue
        params, residual = fit
        keep = np.abs(residual) <= max(3.0 * 1.4826 * np.median(np.abs(residual)), 1e-3)
        if keep.sum() < MIN_EDGE_POINTS:
            out["rejected"][row] = "edge not elliptical"
            continue
        if not keep.all():
            fit = _fit_ellipse(pts[keep])
            if fit is None:
                out["rejected"][row] = "edge not elliptical"
                continue
            params, residual = fit
            pts = pts[keep]
        xc, yc, major, minor, phi = params
        rms = float(np.sqrt(np.mean(residual ** 2)))
        if rms > MAX_EDGE_RMS_SHARE * minor:
            out["rejected"][row] = "edge not elliptical"
            continue
        cov = _centre_covariance(pts, params, residual, perimeter=_perimeter(major, minor))
        if cov is None:
            out["rejected"][row] = "edge not elliptical"
            continue
        sx, sy = np.sqrt(cov[0, 0]), np.sqrt(cov[1, 1])
        out["x"][row], out["y"][row] = xc + PIXEL_CONVENTION_SHIFT, yc + PIXEL_CONVENTION_SHIFT
        out["sigma_x"][row], out["sigma_y"][row], out["rho_xy"][row] = sx, sy, cov[0, 1] / (sx * sy)
        out["semi_major"][row], out["semi_minor"][row], out["orientation"][row] = major, minor, phi
        out["edge_rms"][row], out["edge_points"][row], out["method"][row] = rms, len(pts), "ellipse"


def _perimeter(a, b):
    """Ramanujan's approximation of an ellipse's perimeter."""
    return np.pi * (3 * (a + b) - np.sqrt((3 * a + b) * (a + 3 * b)))


def _fit_ellipse(pts):
    """Direct ellipse fit: (xc, yc, semi-major, semi-minor, orientation), and each point's signed distance."""
    if len(pts) < 6:
        return None
    (xc, yc), (w, h), deg = cv2.fitEllipseDirect(pts.astype(np.float32))
    if not (np.isfinite(w) and np.isfinite(h)) or min(w, h) <= 0:
        return None
    major, minor, phi = w / 2, h / 2, np.radians(deg)
    if minor > major:
        major, minor, phi = minor, major, phi + np.pi / 2
    params = np.array([xc, yc, major, minor, np.mod(phi + np.pi / 2, np.pi) - np.pi / 2])
    # the float32 fit refined by two Gauss-Newton steps of the geometric (Sampson) distance in float64
    for _ in range(2):
        residual, jac = _distance_and_jacobian(pts, params)
        step, *_ = np.linalg.lstsq(jac, -residual, rcond=None)
        params = params + step
    residual, _ = _distance_and_jacobian(pts, params)
    return params, residual


def _distance_and_jacobian(pts, params):
    """Sampson distance of each point from the ellipse ``params`` and its (n, 5) derivatives (numerical)."""
    def distance(p):
        xc, yc, a, b, phi = p
        cs, sn = np.cos(phi), np.sin(phi)
        dx, dy = pts[:, 0] - xc, pts[:, 1] - yc
        u, v = dx * cs + dy * sn, -dx * sn + dy * cs
        f = (u / a) ** 2 + (v / b) ** 2 - 1.0
        gu, gv = 2 * u / a ** 2, 2 * v / b ** 2
        return f / np.hypot(gu, gv)

    d0 = distance(params)
    steps = np.array([1e-4, 1e-4, 1e-4, 1e-4, 1e-6])
    jac = np.empty((len(pts), 5))
    for k in range(5):
        p = params.copy()
        p[k] += steps[k]
        jac[:, k] = (distance(p) - d0) / steps[k]
    return d0, jac


def _centre_covariance(pts, params, residual, perimeter):
    """(2, 2) covariance of the ellipse centre from the geometric fit, oversampling of the edge allowed for."""
    n = len(pts)
    _, jac = _distance_and_jacobian(pts, params)
    normal = jac.T @ jac
    try:
        inverse = np.linalg.inv(normal)
    except np.linalg.LinAlgError:
        return None
    s0_sq = float(residual @ residual) / max(n - 5, 1)
    independent = perimeter / EDGE_CORRELATION_PX
    oversampling = max(n / independent, 1.0)
    return s0_sq * oversampling * inverse[:2, :2]


def _centroids(image, blobs, sign, rows, out):
    height, width = image.shape
    for j, (row, blob) in enumerate(zip(rows, blobs.itertuples(index=False))):
        half = int(np.ceil(1.5 * blob.a + 2))
        x0, y0 = int(round(blob.x)), int(round(blob.y))
        xs = slice(max(x0 - half - 2, 0), min(x0 + half + 3, width))
        ys = slice(max(y0 - half - 2, 0), min(y0 + half + 3, height))
        patch = sign * image[ys, xs]
        gy, gx = np.mgrid[ys, xs]
        r = np.hypot(gx - blob.x, gy - blob.y)
        ring = (r > half) & (r <= half + 2)
        inside = r <= half
        if ring.sum() < 8 or inside.sum() < 4:
            out["rejected"][row] = "too close to the image border"
            continue
        ground = np.median(patch[ring])
        noise = 1.4826 * np.median(np.abs(patch[ring] - ground))
        w = np.clip(patch - ground, 0.0, None) * inside
        total = w.sum()
        if total <= 0:
            out["rejected"][row] = "no contrast"
            continue
        xc = float((w * gx).sum() / total)
        yc = float((w * gy).sum() / total)
        # each pixel's weight carries the ground's noise (and the ground level's own error, neglected)
        noise = max(noise, 0.5)
        var_x = noise ** 2 * float((((gx - xc) * inside) ** 2).sum()) / total ** 2
        var_y = noise ** 2 * float((((gy - yc) * inside) ** 2).sum()) / total ** 2
        cov_xy = noise ** 2 * float(((gx - xc) * (gy - yc) * inside).sum()) / total ** 2
        out["x"][row], out["y"][row] = xc + PIXEL_CONVENTION_SHIFT, yc + PIXEL_CONVENTION_SHIFT
        out["sigma_x"][row], out["sigma_y"][row] = np.sqrt(var_x), np.sqrt(var_y)
        out["rho_xy"][row] = cov_xy / np.sqrt(var_x * var_y)
        out["semi_major"][row], out["semi_minor"][row], out["orientation"][row] = blob.a, blob.b, blob.angle
        out["edge_points"][row], out["method"][row] = 0, "centroid"
