"""The tower frame of the figures: where azimuth 0 points, which way azimuth increases, the fitted radius.

The fit stage publishes both in ``fit/shape.json``: ``azimuth_zero_direction`` (unit vector,
object frame, perpendicular to the axis) and ``azimuth_clockwise`` (seen from above).
"""

from __future__ import annotations

import numpy as np

from ..core.shell import hyperboloid as hb
from ..core.shell.frame import throat_above_base


def clockwise(shape: dict) -> bool:
    """Whether azimuth increases clockwise seen from above (from the top of the axis looking down)."""
    return bool(shape["azimuth_clockwise"])


def sense_sign(shape: dict) -> float:
    """-1 when azimuth increases clockwise, +1 anticlockwise: the sign of sin(azimuth) along ``w = n x u``."""
    return -1.0 if clockwise(shape) else 1.0


def azimuth_zero(shape: dict) -> np.ndarray:
    """The direction of azimuth 0: (3,) unit vector in the object frame, perpendicular to the axis."""
    return np.asarray(shape["azimuth_zero_direction"], float)


def shell_radius(shape: dict, z) -> np.ndarray:
    """Radius (m) of the best-fit hyperboloid of ``fit/shape.json`` at heights ``z`` (m from the throat), eq. 4.6
    (:func:`pipeline.core.shell.hyperboloid.radius_at`)."""
    return hb.radius_at(np.asarray(z, float), float(shape["r"]), float(shape["c"]))


def base_offset(table) -> float | None:
    """The design throat's height above the base (m) of a table with ``height_m`` (from the throat) and
    ``height_above_base_m`` (a fit's deviations, a comparison's displacements), None without the latter
    (:func:`pipeline.core.shell.frame.throat_above_base`)."""
    if "height_above_base_m" not in table:
        return None
    return throat_above_base(table["height_above_base_m"].astype(float), table["height_m"].astype(float))
