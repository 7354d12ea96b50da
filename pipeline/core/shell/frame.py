"""The tower frame of a fitted shell: azimuths about the axis and the shell's global form.

Azimuth 0 is a direction perpendicular to the fitted axis (``[fit]``: towards a target, a
station's projection centre, or a bearing in the object frame); azimuths increase clockwise or
anticlockwise seen from above (from the top of the axis looking down). The render stage reads
the published reference (``azimuth_zero_direction``, ``azimuth_clockwise`` in
``fit/shape.json``) and can call :func:`azimuths` with it.

Global form: the tilt of the axis against the object frame's Z (:func:`axis_tilt`) and circles
with ovalization fitted ring by ring (:func:`ring_fits`).  Vectors at the targets (a displacement) in the tower
frame's radial, vertical and circumferential components: :func:`tower_components`.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse

from ...errors import PipelineError
from . import hyperboloid as hb
from ..covariance import numeric_jacobian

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


def throat_above_base(height_above_base_m, height_m) -> float | None:
    """The design throat's height above the base (m), from targets' heights above the base and from the throat
    (the median of their differences), None where no target has a height above the base (no design)."""
    offset = np.asarray(height_above_base_m, float) - np.asarray(height_m, float)
    offset = offset[np.isfinite(offset)]
    return float(np.median(offset)) if len(offset) else None


TOWER_COMPONENTS = ("radial", "vertical", "circumferential")


def tower_components(X: np.ndarray, d: np.ndarray, cov: np.ndarray, centre: np.ndarray, axis: np.ndarray,
                     clockwise: bool) -> tuple[np.ndarray, np.ndarray]:
    """Vectors at the targets in the tower frame: radial (horizontal, away from the axis: outward), vertical
    (along the axis, up) and circumferential (along the ring, towards increasing azimuth), with their sigmas.

    Parameters
    ----------
    X : (n, 3) ndarray, m, where the vectors are (the targets, object frame)
    d : (n, 3) ndarray, any unit, the vectors in the object frame (a displacement)
    cov : (n, 3, 3) ndarray, their covariances (the unit squared)
    centre, axis : (3,) ndarrays, a point of the axis and its unit direction towards the top
    clockwise : bool, azimuths increase clockwise seen from above (``fit/shape.json`` ``azimuth_clockwise``)

    Returns
    -------
    (n, 3) components and (n, 3) sigmas, in the order of :data:`TOWER_COMPONENTS`
    """
    S = np.asarray(X, float) - centre
    horizontal = S - np.outer(S @ axis, axis)
    radial = horizontal / np.linalg.norm(horizontal, axis=1, keepdims=True)
    ring = np.cross(axis, radial) * (-1.0 if clockwise else 1.0)  # anticlockwise seen from above: axis x radial
    E = np.stack([radial, np.broadcast_to(axis, radial.shape), ring], axis=1)  # (n, 3 components, 3)
    values = np.einsum("nki,ni->nk", E, d)
    sigmas = np.sqrt(np.einsum("nki,nij,nkj->nk", E, cov, E))
    return values, sigmas


def lean_per_metre(params: np.ndarray) -> np.ndarray:
    """The lean of the shell: the horizontal offset (m per m of height, object X and Y) of the centres of its
    horizontal sections.

    For the surface of eq. 4.6 the centre of the section at height ``Z`` (where the gradient's horizontal part
    vanishes) moves by ``L = k n_z n_h / (1 - k |n_h|^2)`` per metre, ``k = 1 + r^2 / c^2``, ``n_h`` the
    horizontal part of the axis: for small tilts ``k`` times the axis's own tilt.  The sections' centres are what
    a plumb line or a total station measures on the tower (the top centre's offset from the base centre), and
    what a tower built ring by ring off the vertical drifts by: its fitted axis of revolution leans ``1 / k`` as
    much (:func:`axis_tilt` gives both).
    """
    n = hb.axis_direction(params[5], params[6])
    n = n if n[2] >= 0 else -n
    k = 1.0 + (params[3] / params[4]) ** 2
    return k * n[2] * n[0:2] / (1.0 - k * (n[0:2] @ n[0:2]))


def axis_tilt(params: np.ndarray, cov: np.ndarray, design, z: np.ndarray, u: np.ndarray, clockwise: bool) -> dict:
    """The lean of the shell against the object frame's vertical (a control frame, levelled), with sigmas.

    Parameters
    ----------
    params : (7,) ndarray, the fit; cov : (7, 7) ndarray, its covariance with the shared errors (the control's
        datum among them: the vertical's own uncertainty)
    design : :class:`pipeline.io.settings.Design` (throat, bottom and top heights, m)
    z : (n,) ndarray, m, heights from the throat of the points on the shell (the span without design heights)
    u, clockwise : the azimuth reference (:func:`azimuths`)

    Returns
    -------
    dict: ``tilt_mm_per_m`` (:func:`lean_per_metre`) and ``sigma_tilt_mm_per_m``, ``lean_azimuth_deg`` (the
    direction the top leans towards, in the tower's azimuth convention) and ``sigma_lean_azimuth_deg``,
    ``top_offset_from_base_mm`` and its sigma over ``between_heights_m`` (from the throat),
    ``axis_tilt_mm_per_m`` (the fitted axis of revolution), ``lean_vector_mm_per_m`` and
    ``lean_covariance`` ((mm/m)^2, object X and Y, for the comparison of epochs), ``determinable``, ``vertical``
    """
    L = lean_per_metre(params) * 1e3
    J = numeric_jacobian(lambda p: lean_per_metre(p) * 1e3, np.asarray(params, float))
    C = J @ cov @ J.T
    size = float(np.linalg.norm(L))
    direction = L / size if size > 0 else np.array([1.0, 0.0])
    across = np.array([-direction[1], direction[0]])
    sigma = float(np.sqrt(max(direction @ C @ direction, 0.0)))
    sigma_az = float(np.degrees(np.sqrt(max(across @ C @ across, 0.0)) / size)) if size > 0 else 180.0
    centre, axis = params[0:3], hb.axis_direction(params[5], params[6])
    lean_az = float(azimuths(centre + np.r_[direction, 0.0][None, :], centre, axis, u, clockwise)[0])
    if design.bottom_height is not None and design.top_height is not None:
        z_lo = float(design.bottom_height) - float(design.throat_height)
        z_hi = float(design.top_height) - float(design.throat_height)
    else:
        z_lo, z_hi = float(z.min()), float(z.max())
    n = axis if axis[2] >= 0 else -axis
    return {"determinable": True, "vertical": "the object frame's +Z (the control frame, taken as levelled)",
            "tilt_mm_per_m": size, "sigma_tilt_mm_per_m": sigma,
            "lean_azimuth_deg": lean_az, "sigma_lean_azimuth_deg": min(sigma_az, 180.0),
            "top_offset_from_base_mm": size * (z_hi - z_lo), "sigma_top_offset_mm": sigma * (z_hi - z_lo),
            "axis_tilt_mm_per_m": float(np.linalg.norm(n[0:2]) / n[2] * 1e3),
            "lean_vector_mm_per_m": L.tolist(), "lean_covariance": C.tolist(),
            "between_heights_m": [z_lo, z_hi],
            "definition": "the offset of the centres of the shell's horizontal sections per metre of height (the top "
                          "centre's offset from the base centre over the shell's height); axis_tilt_mm_per_m is the "
                          "fitted axis of revolution's, 1 / (1 + r^2/c^2) of it"}


def ring_fits(azimuth_deg: np.ndarray, z: np.ndarray, radial_mm: np.ndarray, keep: np.ndarray, bands: int,
              covariance_of=None) -> list:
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
    covariance_of : callable or None: ``W`` (5, n) -> (5, 5) covariance (mm^2) of ``W`` times the radial
        deviations (:meth:`pipeline.core.shell.correlated.Propagation.covariance`); None: no sigmas

    Returns
    -------
    list of dict per band: heights, points, the centre offset (a, b) from the axis (mm) and its
    azimuth, the radius change dR (mm), the ovalization amplitude sqrt(p^2 + q^2) (mm) and the
    azimuth of its major axis, and the band's d_max - d_min (mm); with ``covariance_of`` the sigmas of dR,
    the centre offset and the ovalization (the shared errors included)
    """
    rows = []
    edges = np.quantile(z[keep], np.linspace(0, 1, bands + 1)) if keep.sum() >= bands * 6 else np.array([])
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = keep & (z >= lo) & (z <= hi)
        if sel.sum() < 6:
            continue
        t = np.radians(azimuth_deg[sel])
        A = np.column_stack([np.ones_like(t), np.cos(t), np.sin(t), np.cos(2 * t), np.sin(2 * t)])
        pinv = np.linalg.pinv(A)
        coef = pinv @ radial_mm[sel]
        row = {"z_from_m": float(lo), "z_to_m": float(hi), "points": int(sel.sum()),
               "radius_change_mm": float(coef[0]),
               "centre_offset_mm": float(np.hypot(coef[1], coef[2])),
               "centre_offset_azimuth_deg": float(np.mod(np.degrees(np.arctan2(coef[2], coef[1])), 360)),
               "ovalization_mm": float(np.hypot(coef[3], coef[4])),
               "ovalization_azimuth_deg": float(np.mod(0.5 * np.degrees(np.arctan2(coef[4], coef[3])), 180)),
               "range_mm": float(np.ptp(radial_mm[sel]))}
        if covariance_of is not None:
            cols = np.flatnonzero(sel)
            W = scipy.sparse.csr_matrix((pinv.ravel(), (np.repeat(np.arange(5), len(cols)), np.tile(cols, 5))),
                                        shape=(5, len(z)))
            C = covariance_of(W)
            row["sigma_radius_change_mm"] = float(np.sqrt(max(C[0, 0], 0.0)))
            for name, (i, j) in (("centre_offset", (1, 2)), ("ovalization", (3, 4))):
                g = coef[[i, j]] / max(float(np.hypot(coef[i], coef[j])), 1e-12)
                row[f"sigma_{name}_mm"] = float(np.sqrt(max(g @ C[np.ix_([i, j], [i, j])] @ g, 0.0)))
        rows.append(row)
    return rows
