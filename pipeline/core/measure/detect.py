"""Candidate targets in a photograph: compact blobs darker (or brighter) than their surroundings.

A target is a filled disc on a uniform ground; its image is a filled ellipse of 5 to 100 px. The
detection works on the *contrast image*, the photograph's departure from its local background:

1. The background is the photograph with every blob smaller than the largest target removed: a
   morphological closing (dark targets) or opening (bright ones) with a square of the largest
   target's size, on a copy reduced 4 times (the background is smooth; the reduction makes the
   large window cheap), brought back to full size.
2. The contrast image is thresholded at ``max(k sigma_noise, min_contrast)``, sigma_noise the robust
   (MAD) spread of the contrast image; its 8-connected components are the blobs.
3. Each blob is described by its area and the ellipse of its second moments (centre, semi-axes,
   orientation); it is a candidate when the area fits a target of 5 to 100 px, the blob fills its
   moment ellipse (a filled ellipse fills it exactly; an arc, a letter or a streak of wood grain
   does not), it is not too elongated, and it keeps clear of the image border.

Every blob that passes the size test is returned, with the reason it was rejected (or none):
the measure stage lists them all (``detections.parquet``), so that what was not taken for a target
can be seen.  Coordinates here are OpenCV's: pixel centres at integers (the pipeline's pixel
convention adds 0.5, :mod:`pipeline.core.measure.centres`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pandas as pd

BACKGROUND_REDUCTION = 4  # the background is estimated on a copy this many times smaller


@dataclass(frozen=True)
class DetectionLimits:
    """What a target's image may look like (px, grey levels)."""

    min_diameter: float = 5.0  # px, smallest target image (its minor axis)
    max_diameter: float = 100.0  # px, largest target image (its major axis)
    min_contrast: float = 20.0  # grey levels between target and ground, at least
    noise_k: float = 8.0  # the threshold is at least this many noise sigmas
    min_fill: float = 0.80  # blob area over its moment ellipse's area, at least (a filled ellipse: 1)
    max_fill: float = 1.15
    min_axis_ratio: float = 0.2  # minor over major axis: about 78 degrees of incidence at most
    border: float = 3.0  # px between the blob's ellipse and the image edge, at least


def contrast_image(gray: np.ndarray, polarity: str, max_diameter: float) -> np.ndarray:
    """The photograph's departure from its local background, positive on targets (int16, grey levels).

    ``polarity`` "dark": targets darker than the ground (the background is a closing); "bright": brighter
    (an opening).  Worked in 8 bits (a 24-megapixel photograph in a few tenths of a second): the contrast
    image only finds the blobs; the centres are measured on the photograph itself.
    """
    image = gray if gray.dtype == np.uint8 else np.clip(np.rint(gray), 0, 255).astype(np.uint8)
    height, width = image.shape
    k = BACKGROUND_REDUCTION
    small = cv2.resize(image, (max(width // k, 1), max(height // k, 1)), interpolation=cv2.INTER_AREA)
    size = int(np.ceil(max_diameter / k)) + 2
    kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (size, size))
    op = cv2.MORPH_CLOSE if polarity == "dark" else cv2.MORPH_OPEN
    background = cv2.morphologyEx(small, op, kernel, borderType=cv2.BORDER_REPLICATE)
    # the reduced closing is a little below the true ground next to edges: a further dilation (erosion) of
    # one reduced pixel keeps it at or above (below) the ground everywhere a target can be
    grow = cv2.dilate if polarity == "dark" else cv2.erode
    background = grow(background, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE)
    background = cv2.resize(background, (width, height), interpolation=cv2.INTER_LINEAR)
    if polarity == "dark":
        return cv2.subtract(background, image, dtype=cv2.CV_16S)
    return cv2.subtract(image, background, dtype=cv2.CV_16S)


def noise_sigma(contrast: np.ndarray) -> float:
    """Robust standard deviation of the contrast image's ground (MAD of its pixel-to-pixel differences, on
    every eighth row: a million differences and more on a photograph of target size)."""
    step = contrast[::8, 1::2].astype(np.float32) - contrast[::8, :-1:2]
    mad = np.median(np.abs(step - np.median(step)))
    return float(1.4826 * mad / np.sqrt(2.0))


THRESHOLD_LEVELS = 4  # thresholds tried, each twice the one before
# rejections a higher threshold may undo: a target merged with a neighbouring mark or a shadow
MERGED = ("larger than the largest target", "not a filled ellipse", "too elongated for a target")


def find_blobs(gray: np.ndarray, polarity: str, limits: DetectionLimits = DetectionLimits()) -> pd.DataFrame:
    """Every blob of target size in a photograph, with its moment ellipse and why it is not a target.

    The contrast image is thresholded at ``max(k sigma_noise, min_contrast / 2)``; a blob rejected there for
    a shape that a merge explains (a target next to a shadow or a printed mark: too large, not a filled
    ellipse, too elongated) is thresholded again within its own pixels at twice the level, and so on
    ``THRESHOLD_LEVELS`` times: at a higher level the target stands alone.  A blob that passes the shape
    tests at some level is a candidate.  Rejected blobs are those of the lowest level that no candidate
    covers and that are at least as large as a round target of the smallest size.  (Only the first level
    works on the whole photograph: the others on a few blobs' boxes.)

    Parameters
    ----------
    gray : (H, W) array, the photograph's grey values
    polarity : "dark" or "bright"

    Returns
    -------
    DataFrame, one row per blob: ``x``, ``y`` (moment centre, OpenCV pixel convention), ``a``, ``b`` (semi-axes
    of the moment ellipse, px), ``angle`` (of the major axis, rad, from +x towards +y), ``area`` (px),
    ``contrast`` (the blob's 90th percentile of the contrast image, grey levels), ``fill``, ``threshold``
    (the level it was found at), ``rejected`` (empty text for a candidate, else the reason); and
    ``attrs["noise"]``.
    """
    contrast = contrast_image(gray, polarity, limits.max_diameter)
    noise = noise_sigma(contrast)
    level = max(limits.noise_k * noise, limits.min_contrast / 2.0)
    lowest, pixels = _blobs_at(contrast, level, limits, np.ones(contrast.shape, bool), (0, 0), contrast.shape)
    accepted = [lowest[lowest["rejected"] == ""]]
    pending = [(row, own) for row, own in zip(lowest.itertuples(index=False), pixels) if row.rejected in MERGED]
    for _ in range(1, THRESHOLD_LEVELS):
        level *= 2
        found = []
        for blob, own in pending:
            y0, x0 = int(blob.box_row), int(blob.box_col)
            crop = contrast[y0:y0 + own.shape[0], x0:x0 + own.shape[1]]
            blobs, parts = _blobs_at(crop, level, limits, own, (y0, x0), contrast.shape)
            accepted.append(blobs[blobs["rejected"] == ""])
            found += [(row, part) for row, part in zip(blobs.itertuples(index=False), parts) if row.rejected in MERGED]
        pending = found
    accepted = pd.concat(accepted, ignore_index=True)
    # (specks below a round target of the smallest size are not worth a row)
    rejected = lowest[(lowest["rejected"] != "") & (lowest["area"] >= np.pi / 4 * limits.min_diameter ** 2)]
    if len(accepted):
        rejected = rejected[~_covered(rejected, accepted, grow=1.5)]
    out = pd.concat([accepted, rejected], ignore_index=True).drop(columns=["box_row", "box_col"])
    out.attrs.update(noise=noise)
    return out


def _covered(blobs: pd.DataFrame, by: pd.DataFrame, grow: float = 1.0) -> np.ndarray:
    """True for each blob whose centre lies within ``grow`` times the moment ellipse of one of ``by``."""
    if not len(blobs) or not len(by):
        return np.zeros(len(blobs), bool)
    dx = blobs["x"].to_numpy()[:, None] - by["x"].to_numpy()[None]
    dy = blobs["y"].to_numpy()[:, None] - by["y"].to_numpy()[None]
    cs, sn = np.cos(by["angle"].to_numpy()), np.sin(by["angle"].to_numpy())
    u = (dx * cs + dy * sn) / (grow * by["a"].to_numpy())
    v = (-dx * sn + dy * cs) / (grow * np.maximum(by["b"].to_numpy(), 1e-9))
    return ((u * u + v * v) <= 1.0).any(axis=1)


COLUMNS = ["x", "y", "a", "b", "angle", "area", "contrast", "fill", "threshold", "rejected", "box_row", "box_col"]


def _blobs_at(contrast: np.ndarray, threshold: float, limits: DetectionLimits, within: np.ndarray, offset: tuple,
              shape: tuple) -> tuple[pd.DataFrame, list]:
    """The blobs of ``contrast`` above ``threshold`` among the pixels ``within`` (a crop of the photograph at
    ``offset`` (row, col) of a photograph of ``shape``): their table (columns as :func:`find_blobs`, coordinates
    in the photograph, and each blob's box corner ``box_row``, ``box_col``) and each blob's pixels in its box."""
    mask = ((contrast > threshold) & within).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    area = stats[:, cv2.CC_STAT_AREA].astype(float)
    min_area = 0.5 * np.pi / 4 * limits.min_diameter ** 2 * limits.min_axis_ratio
    max_area = 1.5 * np.pi / 4 * limits.max_diameter ** 2
    keep = (area >= min_area) & (area <= max_area)
    keep[0] = False  # the ground
    ids = np.flatnonzero(keep)
    if not len(ids):
        return pd.DataFrame({c: pd.Series(dtype=str if c == "rejected" else float) for c in COLUMNS}), []

    # moments of the kept blobs from their pixels only (a few per cent of the photograph)
    rows, cols = np.nonzero(mask)
    lab = labels[rows, cols]
    index = np.full(n, -1)
    index[ids] = np.arange(len(ids))
    sel = index[lab] >= 0
    rows, cols, lab = rows[sel], cols[sel], index[lab[sel]]
    m = len(ids)
    count = np.bincount(lab, minlength=m).astype(float)
    mx = np.bincount(lab, cols, m) / count
    my = np.bincount(lab, rows, m) / count
    dx, dy = cols - mx[lab], rows - my[lab]
    sxx = np.bincount(lab, dx * dx, m) / count + 1.0 / 12.0  # + a pixel's own spread
    syy = np.bincount(lab, dy * dy, m) / count + 1.0 / 12.0
    sxy = np.bincount(lab, dx * dy, m) / count
    half_trace = (sxx + syy) / 2
    root = np.sqrt(((sxx - syy) / 2) ** 2 + sxy ** 2)
    a = 2 * np.sqrt(half_trace + root)  # a filled ellipse of semi-axes a, b has variances a^2/4, b^2/4
    b = 2 * np.sqrt(np.maximum(half_trace - root, 0.0))
    angle = 0.5 * np.arctan2(2 * sxy, sxx - syy)
    fill = count / (np.pi * a * np.maximum(b, 1e-9))
    peak = _percentile_by_label(contrast[rows, cols], lab, m, 0.9)
    mx, my = mx + offset[1], my + offset[0]

    height, width = shape
    reason = np.full(m, "", dtype=object)

    def reject(condition, text):
        reason[(reason == "") & condition] = text

    reject(2 * a > limits.max_diameter, "larger than the largest target")
    reject(2 * b < limits.min_diameter, "smaller than the smallest target")
    reject(b < limits.min_axis_ratio * a, "too elongated for a target")
    reject((fill < limits.min_fill) | (fill > limits.max_fill), "not a filled ellipse")
    reject(peak < limits.min_contrast, "too faint")
    reject((mx - a < limits.border) | (my - a < limits.border) | (mx + a > width - 1 - limits.border)
           | (my + a > height - 1 - limits.border), "at the image border")
    top, left = stats[ids, cv2.CC_STAT_TOP], stats[ids, cv2.CC_STAT_LEFT]
    tall, wide = stats[ids, cv2.CC_STAT_HEIGHT], stats[ids, cv2.CC_STAT_WIDTH]
    merged = np.isin(reason, MERGED)
    pixels = [labels[t:t + h, c:c + w] == label if again else None
              for t, c, h, w, label, again in zip(top, left, tall, wide, ids, merged)]
    table = pd.DataFrame({"x": mx, "y": my, "a": a, "b": b, "angle": angle, "area": count, "contrast": peak,
                          "fill": fill, "threshold": threshold, "rejected": reason.astype(str),
                          "box_row": top + offset[0], "box_col": left + offset[1]})
    return table, pixels


def _percentile_by_label(values: np.ndarray, labels: np.ndarray, n: int, q: float) -> np.ndarray:
    """The q-quantile of ``values`` within each label 0..n-1 (every label present)."""
    order = np.lexsort((values, labels))
    sorted_values = values[order]
    starts = np.searchsorted(labels[order], np.arange(n))
    counts = np.bincount(labels, minlength=n)
    pick = starts + np.minimum((q * (counts - 1)).round().astype(int), counts - 1)
    return sorted_values[pick]
