"""The tower frame of the figures: where azimuth 0 points and which way azimuth increases.

The fit stage publishes both in ``fit/shape.json``: ``azimuth_zero_direction`` (unit vector,
object frame, perpendicular to the axis) and ``azimuth_clockwise`` (seen from above).
"""

from __future__ import annotations

import numpy as np


def clockwise(shape: dict) -> bool:
    """Whether azimuth increases clockwise seen from above (from the top of the axis looking down)."""
    return bool(shape["azimuth_clockwise"])


def sense_sign(shape: dict) -> float:
    """-1 when azimuth increases clockwise, +1 anticlockwise: the sign of sin(azimuth) along ``w = n x u``."""
    return -1.0 if clockwise(shape) else 1.0


def azimuth_zero(shape: dict) -> np.ndarray:
    """The direction of azimuth 0: (3,) unit vector in the object frame, perpendicular to the axis."""
    return np.asarray(shape["azimuth_zero_direction"], float)
