"""One photograph of a survey measured from its photographs, with what the measure stage found drawn on it."""

from __future__ import annotations

import cv2
import numpy as np
import pandas as pd

THUMBNAIL_WIDTH = 1800  # px of the figure
IDENTIFIED = (0, 150, 0)  # BGR: green circles
REJECTED = (0, 0, 220)  # red crosses: target-sized blobs that are not targets, or whose centre failed
LABELLED = 12  # identified targets whose names are written (spread over the photograph)
SHAPE_REASONS = ("smaller than the smallest target",)  # specks: not drawn


def detections_thumbnail(path, gray: np.ndarray, detections: pd.DataFrame):
    """The photograph reduced to :data:`THUMBNAIL_WIDTH`, every identified target circled (its ellipse's size,
    at least a few pixels) and every rejected candidate crossed; a few targets named.

    Parameters
    ----------
    path : where the PNG goes
    gray : (H, W) the photograph's grey values
    detections : its rows of ``measure/detections.parquet`` (``x``, ``y`` px in the pipeline's convention,
        ``semi_major``, ``point``, ``rejected``)

    Returns
    -------
    img : (h, w, 3) uint8 RGB; range : dict (the counts drawn)
    """
    height, width = gray.shape
    scale = THUMBNAIL_WIDTH / width
    small = cv2.resize(np.clip(gray, 0, 255).astype(np.uint8), (THUMBNAIL_WIDTH, int(round(height * scale))),
                       interpolation=cv2.INTER_AREA)
    img = cv2.cvtColor(small, cv2.COLOR_GRAY2BGR)
    xy = (detections[["x", "y"]].to_numpy(float) - 0.5) * scale  # OpenCV's pixel centres
    identified = (detections["point"] != "").to_numpy()
    rejected = (~identified & ~detections["rejected"].isin(SHAPE_REASONS)).to_numpy()
    radius = np.maximum(detections["semi_major"].to_numpy(float) * scale * 1.8, 4.0)
    for (x, y), r in zip(xy[identified], radius[identified]):
        cv2.circle(img, (int(round(x)), int(round(y))), int(round(r)), IDENTIFIED, 2, cv2.LINE_AA)
    for x, y in xy[rejected]:
        cv2.drawMarker(img, (int(round(x)), int(round(y))), REJECTED, cv2.MARKER_TILTED_CROSS, 10, 2, cv2.LINE_AA)
    named = np.flatnonzero(identified)
    for i in named[np.linspace(0, len(named) - 1, min(LABELLED, len(named))).astype(int)] if len(named) else []:
        x, y = xy[i]
        cv2.putText(img, str(detections["point"].iat[i]), (int(x) + 8, int(y) - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.9,
                    (0, 0, 0), 4, cv2.LINE_AA)
        cv2.putText(img, str(detections["point"].iat[i]), (int(x) + 8, int(y) - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.9,
                    (255, 255, 255), 2, cv2.LINE_AA)
    cv2.imwrite(str(path), img)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB), {"identified": int(identified.sum()), "rejected": int(rejected.sum())}
