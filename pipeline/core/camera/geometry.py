"""Camera geometry shared by the simulator and the adjustment stages.

Frames and signs (see ``docs/conventions.md``):

* Object frame: right-handed, metres.
* Plate frame: millimetres, x right, y up, origin at the plate centre.
* ``T`` is the rotation matrix of eq. 2.1, rows ``(A, B, C)``, ``(A', B', C')``,
  ``(D, E, F)``, mapping object-frame directions to image axes.  With the paper's
  plus sign in eq. 2.1 and ``c > 0``, a proper rotation ``T`` has rows
  ``-right``, ``-up`` and ``-view`` (the camera looks along ``-(D, E, F)``), so that
  ``D (X - Xc) + E (Y - Yc) + F (Z - Zc) < 0`` for every point in front of the camera.

Arrays of stations carry the station on the first axis: ``T`` is ``(m, 3, 3)``,
``centre`` ``(m, 3)``, DLT parameters ``(m, 11)`` ordered ``a1 ... a11``.
"""

from __future__ import annotations

import numpy as np

def rotation_looking_along(view: np.ndarray, up_hint=(0.0, 0.0, 1.0), swing_rad=0.0) -> np.ndarray:
    """Rotation T of eq. 2.1 for a camera looking along ``view`` (object frame).

    ``up_hint`` fixes the image's up direction (the swing), to which an extra
    rotation ``swing_rad`` about the viewing direction is applied.

    Returns
    -------
    (3, 3) ndarray, rows -right, -up, -view.
    """
    view = np.asarray(view, float)
    view = view / np.linalg.norm(view)
    right = np.cross(view, np.asarray(up_hint, float))
    norm = np.linalg.norm(right)
    if norm < 1e-9:
        raise ValueError("viewing direction parallel to the up hint")
    right = right / norm
    up = np.cross(right, view)
    cs, sn = np.cos(swing_rad), np.sin(swing_rad)
    right, up = cs * right + sn * up, -sn * right + cs * up
    return np.stack([-right, -up, -view])


def terrestrial_angles(T: np.ndarray) -> np.ndarray:
    """Azimuth, elevation and swing (rad) of the optical axis from T of eq. 2.1.

    Azimuth is counted from the object +Y axis towards +X (clockwise seen from
    +Z), elevation above the XY plane, swing the rotation of the image's up
    direction away from the vertical plane (positive anticlockwise in the image).

    Parameters
    ----------
    T : (..., 3, 3) ndarray
    Returns
    -------
    (..., 3) ndarray
    """
    T = np.asarray(T, float)
    view = -T[..., 2, :]
    azimuth = np.mod(np.arctan2(view[..., 0], view[..., 1]), 2 * np.pi)
    elevation = np.arcsin(np.clip(view[..., 2], -1.0, 1.0))
    right = -T[..., 0, :]
    # swing: angle of the image's right axis below/above the horizontal
    horizontal_right = np.stack([np.cos(azimuth), -np.sin(azimuth), np.zeros_like(azimuth)], axis=-1)
    vertical_up = np.cross(horizontal_right, view)
    swing = np.arctan2(np.sum(right * vertical_up, axis=-1), np.sum(right * horizontal_right, axis=-1))
    return np.stack([azimuth, elevation, swing], axis=-1)


def project_physical(points, T, centre, c, xp, yp) -> np.ndarray:
    """Plate coordinates (mm) of object points by eq. 2.1 (no distortion).

    Parameters
    ----------
    points : (n, 3) ndarray, m
    T : (3, 3) ndarray, rotation of eq. 2.1
    centre : (3,) ndarray, projection centre, m
    c, xp, yp : float, mm
    Returns
    -------
    (n, 2) ndarray, mm, and the (n,) denominators ``D (X - Xc) + ...`` (negative in front).
    """
    d = np.asarray(points, float) - np.asarray(centre, float)
    cam = d @ np.asarray(T, float).T
    x = xp + c * cam[:, 0] / cam[:, 2]
    y = yp + c * cam[:, 1] / cam[:, 2]
    return np.column_stack([x, y]), cam[:, 2]


def dlt_from_physical(T, centre, c, xp, yp) -> np.ndarray:
    """The eleven projective parameters of eq. 2.2 from the physical ones (eq. 2.3).

    Dividing eq. 2.1 by the denominator's constant term
    ``L = -(D Xc + E Yc + F Zc)`` gives ``a9..a11 = (D, E, F) / L`` and
    ``a1..a3 = (xp D + c A, ...) / L``, which is eq. 2.3 with ``V = -L``.

    Returns
    -------
    (11,) ndarray, a1 ... a11 (mm plate, m object).
    """
    T = np.asarray(T, float)
    centre = np.asarray(centre, float)
    L = -T[2] @ centre
    row_x = xp * T[2] + c * T[0]
    row_y = yp * T[2] + c * T[1]
    a = np.empty(11)
    a[0:3] = row_x / L
    a[3] = -(row_x @ centre) / L
    a[4:7] = row_y / L
    a[7] = -(row_y @ centre) / L
    a[8:11] = T[2] / L
    return a


def project_dlt(a, points) -> np.ndarray:
    """Plate coordinates (mm) by the DLT of eq. 2.2.

    Parameters
    ----------
    a : (11,) ndarray
    points : (n, 3) ndarray, m
    Returns
    -------
    (n, 2) ndarray, mm
    """
    a = np.asarray(a, float)
    X = np.asarray(points, float)
    den = X @ a[8:11] + 1.0
    x = (X @ a[0:3] + a[3]) / den
    y = (X @ a[4:7] + a[7]) / den
    return np.column_stack([x, y])


def physical_from_dlt(a):
    """Interior and exterior orientation recovered from the DLT parameters.

    ``xp = Q4/Q3``, ``yp = Q5/Q3``, ``c^2 = Q1/Q3 - xp^2`` (the quantities the
    constraints F3..F5 of eq. 2.4 hold fixed; eq. 3.10 in the paper's
    notation), the projection centre from eq. 3.12 and the rotation T from the
    normalised rows (eq. 3.11, 3.12), with the sign of ``(D, E, F)`` chosen so
    that T is a proper rotation.  With F1 and F2 not enforced (eq. 2.4, the
    calibrate stage) the y principal distance ``sqrt(Q2/Q3 - yp^2)`` may differ
    from c; ``cy`` returns it, and T is orthogonalised.

    Returns
    -------
    dict with ``T`` (3, 3), ``centre`` (3,), ``c``, ``cy``, ``xp``, ``yp``.
    """
    a = np.asarray(a, float)
    r1, r2, r3 = a[0:3], a[4:7], a[8:11]
    q1, q2, q3 = r1 @ r1, r2 @ r2, r3 @ r3
    q4, q5 = r1 @ r3, r2 @ r3
    xp, yp = q4 / q3, q5 / q3
    c = np.sqrt(q1 / q3 - xp * xp)
    cy = np.sqrt(q2 / q3 - yp * yp)
    M = np.stack([r1, r2, r3])
    centre = np.linalg.solve(M, -np.array([a[3], a[7], 1.0]))
    # a9..a11 = (D, E, F)/L with L = -(D, E, F).Xc; rows A = (a1..3/ (1/L) - xp D)/c
    inv_L = np.sqrt(q3)
    for sign in (1.0, -1.0):
        third = sign * r3 / inv_L
        L = 1.0 / (sign * inv_L)
        first = (r1 * L - xp * third) / c
        second = (r2 * L - yp * third) / cy
        T = np.stack([first, second, third])
        if np.linalg.det(T) > 0:
            break
    u, _, vt = np.linalg.svd(T)
    T = u @ vt
    return {"T": T, "centre": centre, "c": c, "cy": cy, "xp": xp, "yp": yp}


def px_to_mm(col, row, pixel_size, image_size):
    """Pixel coordinates to plate millimetres.

    Pixels: origin at the top-left corner of the top-left pixel, column to
    the right, row down.  Plate: origin at the image centre, x right, y up::

        x_mm = (col - width / 2) * pixel_size
        y_mm = (height / 2 - row) * pixel_size
    """
    width, height = image_size
    x = (np.asarray(col, float) - width / 2.0) * pixel_size
    y = (height / 2.0 - np.asarray(row, float)) * pixel_size
    return x, y


def mm_to_px(x, y, pixel_size, image_size):
    """Inverse of :func:`px_to_mm`."""
    width, height = image_size
    col = np.asarray(x, float) / pixel_size + width / 2.0
    row = height / 2.0 - np.asarray(y, float) / pixel_size
    return col, row


def rotation_from_vector(w):
    angle = np.linalg.norm(w)
    if angle < 1e-15:
        return np.eye(3)
    k = w / angle
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def rotation_fit(source: np.ndarray, target: np.ndarray):
    """The proper rotation that best maps ``source`` directions onto ``target`` (Kabsch, no centring).

    Parameters
    ----------
    source, target : (n, 3) ndarrays

    Returns
    -------
    R : (3, 3) ndarray with ``target ~ source @ R.T``
    trace : float, ``sum(S * diag(D))`` of the SVD (the numerator of the least-squares scale)
    """
    U, S, Vt = np.linalg.svd(target.T @ source)
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    return U @ D @ Vt, float(np.sum(S * np.diag(D)))


def similarity(source: np.ndarray, target: np.ndarray, with_scale: bool):
    """Least-squares similarity ``target ~ s R source + t`` (Horn / Umeyama closed form).

    Parameters
    ----------
    source, target : (n, 3) ndarrays of corresponding points
    with_scale : estimate ``s``; else ``s = 1`` (a rigid motion)

    Returns
    -------
    s : float; R : (3, 3) proper rotation; t : (3,) translation
    """
    cs, ct = source.mean(0), target.mean(0)
    A, B = source - cs, target - ct
    R, trace = rotation_fit(A, B)
    s = float(trace / np.sum(A * A)) if with_scale else 1.0
    t = ct - s * R @ cs
    return s, R, t


MIN_RAY_ANGLE = np.radians(2.0)  # a point needs rays meeting at least this much to be intersected


def ray_spread(X: np.ndarray, centres: np.ndarray, s_idx: np.ndarray, p_idx: np.ndarray, n_points: int):
    """Per point, the largest angle between one of its rays and their mean direction.

    Rays meeting at less than :data:`MIN_RAY_ANGLE` (twice this spread) do not intersect.

    Parameters
    ----------
    X : (n_points, 3) ndarray, m (NaN where a point has no coordinates: spread 0)
    centres : (m, 3) ndarray, projection centres, m
    s_idx, p_idx : (n_obs,) station and point index of every ray

    Returns
    -------
    (n_points,) ndarray, rad
    """
    d = X[p_idx] - centres[s_idx]
    d = np.nan_to_num(d / np.linalg.norm(d, axis=1, keepdims=True))
    mean = np.zeros((n_points, 3))
    np.add.at(mean, p_idx, d)
    mean /= np.maximum(np.linalg.norm(mean, axis=1, keepdims=True), 1e-300)
    spread = np.zeros(n_points)
    np.maximum.at(spread, p_idx, np.arccos(np.clip(np.einsum("ni,ni->n", d, mean[p_idx]), -1, 1)))
    return spread


def centre_jacobian(a: np.ndarray) -> np.ndarray:
    """(m, 3, 11) derivative of the projection centre by the DLT parameters, for (m, 11) parameters.

    The centre C solves ``M C = -b`` with ``M`` the rows (a1 a2 a3), (a5 a6 a7), (a9 a10 a11) and
    ``b = (a4, a8, 1)`` (eq. 2.2: the point whose ray has no direction); so ``dC = -M^-1 (dM C + db)``.
    """
    a = np.atleast_2d(a)
    M = a[:, [0, 1, 2, 4, 5, 6, 8, 9, 10]].reshape(-1, 3, 3)
    b = np.stack([a[:, 3], a[:, 7], np.ones(len(a))], axis=1)
    Minv = np.linalg.inv(M)
    C = -np.einsum("sij,sj->si", Minv, b)
    J = np.zeros((len(a), 3, 11))
    for row, cols in enumerate(((0, 1, 2), (4, 5, 6), (8, 9, 10))):
        J[:, :, list(cols)] = -Minv[:, :, row, None] * C[:, None, :]
    J[:, :, 3] = -Minv[:, :, 0]
    J[:, :, 7] = -Minv[:, :, 1]
    return J


# a station's targets are nearly on a line / a plane when the second / third singular value of their spread
# is below these shares of the first (the cet-iasi sample's 48 photographs: at least 0.63 and 0.09)
WEAK_SPREAD = (0.1, 0.02)


def target_spread(X: np.ndarray, station_index: np.ndarray, point_index: np.ndarray, n_stations: int):
    """Per station, how far its targets are from lying on a line and on a plane.

    Parameters
    ----------
    X : (n_points, 3) target coordinates (NaN: not known); station_index, point_index : (n,) of the rays

    Returns
    -------
    line, plane : (m,) second and third singular value of the station's centred targets over the first
    (0 with fewer than three known targets); count : (m,) its known targets
    """
    known = np.all(np.isfinite(X[point_index]), axis=1)
    s_idx, P = station_index[known], X[point_index[known]]
    count = np.bincount(s_idx, minlength=n_stations)
    safe = np.maximum(count, 1)
    mean = np.stack([np.bincount(s_idx, P[:, k], n_stations) for k in range(3)], axis=1) / safe[:, None]
    D = P - mean[s_idx]
    scatter = np.zeros((n_stations, 3, 3))
    np.add.at(scatter, s_idx, D[:, :, None] * D[:, None, :])
    ev = np.sqrt(np.maximum(np.linalg.eigvalsh(scatter), 0.0))[:, ::-1]  # singular values, largest first
    first = np.maximum(ev[:, 0], 1e-300)
    enough = count >= 3
    line, plane = np.where(enough, ev[:, 1] / first, 0.0), np.where(enough, ev[:, 2] / first, 0.0)
    return line, plane, count


def spread_text(line: float, plane: float) -> str | None:
    """What a station's target spread says (:func:`target_spread`), or None when it is sound."""
    if line < WEAK_SPREAD[0]:
        return "lie nearly on one line"
    if plane < WEAK_SPREAD[1]:
        return "lie nearly on one plane"
    return None
