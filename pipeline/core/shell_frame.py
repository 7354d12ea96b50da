"""The tower frame of a fitted shell: azimuths about the axis and the shell's global form.

Azimuth 0 is a direction perpendicular to the fitted axis (``[fit]``: towards a target, a
station's projection centre, or a bearing in the object frame); azimuths increase clockwise or
anticlockwise seen from above (from the top of the axis looking down). The render stage reads
the published reference (``azimuth_zero_direction``, ``azimuth_clockwise`` in
``fit/shape.json``) and can call :func:`azimuths` with it.

Global form: the tilt of the axis against the object frame's Z (:func:`axis_tilt`) and circles
with ovalization fitted ring by ring (:func:`ring_fits`).
"""

from __future__ import annotations

import numpy as np

from ..errors import PipelineError

UP = np.array([0.0, 0.0, 1.0])


def azimuth_reference(fit_settings, X: np.ndarray, point_ids, station_centres: dict, centre: np.ndarray,
                      axis: np.ndarray):
    """The direction of azimuth 0, perpendicular to the axis, and a sentence saying what it is.

    Parameters
    ----------
    fit_settings : :class:`pipeline.io.settings.FitSettings` (the ``azimuth_reference_*`` keys; with
        none given, bearing 0)
    X : (n, 3) ndarray, m, the points
    point_ids : (n,) their identifiers
    station_centres : {station: (3,) ndarray, m}, projection centres
    centre : (3,) ndarray, m, the throat centre X0
    axis : (3,) ndarray, unit, the tower axis

    Returns
    -------
    u : (3,) ndarray, unit, object frame
    text : str

    Raises
    ------
    PipelineError for a target or station that is not there, or a reference on the axis.
    """
    if fit_settings.azimuth_reference_target is not None:
        name = str(fit_settings.azimuth_reference_target)
        where = np.flatnonzero(np.asarray(point_ids) == name)
        if not len(where):
            raise PipelineError("azimuth reference target is not among the calibrated points", file="project.toml",
                                column="fit.azimuth_reference_target", value=name)
        direction, text = X[where[0]] - centre, f"target {name}"
    elif fit_settings.azimuth_reference_station is not None:
        name = str(fit_settings.azimuth_reference_station)
        if name not in station_centres:
            raise PipelineError("azimuth reference station is not among the calibrated stations",
                                file="project.toml", column="fit.azimuth_reference_station", value=name)
        direction, text = np.asarray(station_centres[name], float) - centre, f"station {name}"
    else:
        bearing = float(fit_settings.azimuth_reference_bearing or 0.0)
        b = np.radians(bearing)
        direction = np.array([np.sin(b), np.cos(b), 0.0])  # clockwise from +Y seen from +Z
        text = f"bearing {bearing:g} deg in the object frame (clockwise from +Y seen from +Z)"
    u = direction - (direction @ axis) * axis
    if np.linalg.norm(u) < 1e-9 * max(np.linalg.norm(direction), 1e-300):
        raise PipelineError("the azimuth reference lies on the tower axis", file="project.toml", column="fit")
    return u / np.linalg.norm(u), text


def azimuths(X: np.ndarray, centre: np.ndarray, axis: np.ndarray, u: np.ndarray, clockwise: bool) -> np.ndarray:
    """Azimuths about the axis from the reference ``u``.

    Parameters
    ----------
    X : (n, 3) ndarray, m
    centre : (3,) ndarray, m, a point of the axis (the throat centre X0)
    axis : (3,) ndarray, unit, towards the top
    u : (3,) ndarray, unit, perpendicular to the axis: azimuth 0
    clockwise : bool, increasing clockwise seen from above (else anticlockwise)

    Returns
    -------
    (n,) ndarray, deg in [0, 360)
    """
    S = X - centre
    w = np.cross(axis, u)  # u rotated by +90 degrees about the axis: anticlockwise seen from above
    ang = np.degrees(np.arctan2(S @ w, S @ u))
    if clockwise:
        ang = -ang
    return np.mod(ang, 360.0)


def axis_tilt(centre: np.ndarray, axis: np.ndarray, design, z: np.ndarray, u: np.ndarray, clockwise: bool) -> dict:
    """Tilt of the fitted axis from the object frame's Z.

    Parameters
    ----------
    centre, axis, u, clockwise : as :func:`azimuths`
    design : :class:`pipeline.io.settings.Design` (throat, bottom and top heights, m)
    z : (n,) ndarray, m, heights from the throat of the points on the shell (the span without
        design heights)

    Returns
    -------
    dict: ``tilt_mm_per_m``, ``lean_azimuth_deg`` (the direction the top leans towards, in the
    tower's azimuth convention), ``top_offset_from_base_mm`` (the top centre's offset from the base
    centre over the shell's height), ``between_heights_m`` (from the throat), ``determinable``,
    ``vertical``
    """
    cosang = float(np.clip(axis @ UP, -1.0, 1.0))
    horizontal = axis - cosang * UP
    mm_per_m = float(np.linalg.norm(horizontal) / max(cosang, 1e-12) * 1e3)
    lean_az = float(azimuths(centre + horizontal[None, :], centre, axis, u, clockwise)[0]) \
        if np.linalg.norm(horizontal) > 1e-15 else 0.0
    if design.bottom_height is not None and design.top_height is not None:
        z_lo = float(design.bottom_height) - float(design.throat_height)
        z_hi = float(design.top_height) - float(design.throat_height)
    else:
        z_lo, z_hi = float(z.min()), float(z.max())
    offset = np.linalg.norm(horizontal) * (z_hi - z_lo) * 1e3
    return {"determinable": True, "vertical": "the object frame's +Z (the control frame, taken as levelled)",
            "tilt_mm_per_m": mm_per_m, "lean_azimuth_deg": lean_az, "top_offset_from_base_mm": float(offset),
            "between_heights_m": [z_lo, z_hi]}


def ring_fits(azimuth_deg: np.ndarray, z: np.ndarray, radial_mm: np.ndarray, keep: np.ndarray, bands: int) -> list:
    """Circles with ovalization fitted by height band to the radial deviations.

    ``d(theta) = dR + a cos theta + b sin theta + p cos 2 theta + q sin 2 theta`` by linear least
    squares in ``bands`` bands of equal point count (at least 6 points per band).

    Parameters
    ----------
    azimuth_deg : (n,) ndarray, deg
    z : (n,) ndarray, m from the throat
    radial_mm : (n,) ndarray, mm, radial deviations
    keep : (n,) bool ndarray, the points on the shell
    bands : int

    Returns
    -------
    list of dict per band: heights, points, the centre offset (a, b) from the axis (mm) and its
    azimuth, the radius change dR (mm), the ovalization amplitude sqrt(p^2 + q^2) (mm) and the
    azimuth of its major axis, and the band's d_max - d_min (mm)
    """
    rows = []
    edges = np.quantile(z[keep], np.linspace(0, 1, bands + 1)) if keep.sum() >= bands * 6 else np.array([])
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = keep & (z >= lo) & (z <= hi)
        if sel.sum() < 6:
            continue
        t = np.radians(azimuth_deg[sel])
        A = np.column_stack([np.ones_like(t), np.cos(t), np.sin(t), np.cos(2 * t), np.sin(2 * t)])
        coef, *_ = np.linalg.lstsq(A, radial_mm[sel], rcond=None)
        rows.append({"z_from_m": float(lo), "z_to_m": float(hi), "points": int(sel.sum()),
                     "radius_change_mm": float(coef[0]),
                     "centre_offset_mm": float(np.hypot(coef[1], coef[2])),
                     "centre_offset_azimuth_deg": float(np.mod(np.degrees(np.arctan2(coef[2], coef[1])), 360)),
                     "ovalization_mm": float(np.hypot(coef[3], coef[4])),
                     "ovalization_azimuth_deg": float(np.mod(0.5 * np.degrees(np.arctan2(coef[4], coef[3])), 180)),
                     "range_mm": float(np.ptp(radial_mm[sel]))})
    return rows
