"""A Ceres baseline for the self-calibrating adjustment (the calibrate stage), bench-only.

:func:`ceres_selfcal` runs COLMAP's bundle adjustment (Ceres Solver, through ``pycolmap``) on the
observations and start values of the project's self-calibrating block, with ONE camera whose focal
length, principal point and radial and tangential distortion are refined with the poses (6 per
station) and the points (3 each).  Nothing in ``pipeline/`` uses this module.

How the two models differ (the comparison must be read with these in mind)
---------------------------------------------------------------------------

1. **Direction of the distortion.**  Ours (eq. 3.1, ``pipeline.core.camera.distortion``) *corrects the
   measured* plate coordinates: ``x_measured + d(x_measured) = x_projective``, ``d`` a polynomial in
   mm about the principal point.  COLMAP's ``OPENCV`` model *distorts the ideal* normalised
   coordinates ``(X/Z, Y/Z)`` of the camera frame: ``x_measured = f D(x_ideal) + c``.  One is the
   inverse of the other to first order only; what the other model cannot express is second order in
   the distortion (terms such as ``3 K1^2 r^5`` and ``K1 P1 r^4``).  COLMAP can absorb the largest of
   these in its own coefficients (k2 takes ``3 K1^2 c^4``), but not all: :func:`best_opencv_fit`
   measures, on the observations themselves, how far the best OPENCV camera stays from a given
   eq. 3.1 camera.  Coefficients, to first order (COLMAP's y axis points down, ours up; ``c`` the
   principal distance, mm)::

       k1 = -K1 c^2,   k2 = (3 K1^2 - K2) c^4,   p1 = P2 c,   p2 = -P1 c      (opencv_from_eq31)

2. **Where the residual is taken.**  Ours, with eq. 3.1 on the adjusted image coordinates (the default,
   ``docs/calibrate.md``), is ``x_measured - l`` with ``l + d(l) = x_projective``: in the measured image, as
   COLMAP's ``x_predicted - x_measured``.  :func:`eq31_measured_cost` evaluates our solution in that metric
   independently (eq. 3.1 inverted by the simulator's fixed point), and equals our own objective to rounding.
   With ``distortion_at = "measured"`` ours is ``x_measured + d(x_measured) - x_projective``, in the corrected
   image and weighted by ``(I + dd/dx)``: the objectives then differ to first order in the distortion, and
   only :func:`eq31_measured_cost` compares them.

3. **Parameters.**  Ours, ``interior = "per-camera"``: ``c, xp, yp`` and K1, K2, K3, P1, P2 (8), square
   pixels and orthogonal axes enforced through F1, F2 (and F3..F5 tie each station's DLT to the
   camera's c, xp, yp) as pseudo-observations of weight k = 1e8.  COLMAP's ``OPENCV``: ``fx, fy, cx,
   cy, k1, k2, p1, p2`` (8): an aspect ratio ``fy/fx`` we do not have, no ``r^6`` term (K3) that we
   have.  Six parameters in common.  COLMAP has no model with one focal length and tangential terms;
   ``FULL_OPENCV`` adds k3 but also the rational k4..k6, whose near-degeneracy with k1..k3 makes a
   poorly conditioned problem (a fit of it on the simulated camera returns coefficients of +-6 that
   cancel), and ``refine_extra_params`` cannot hold some of them constant.  A parameter that is zero
   in the truth lowers the minimum by chi^2(1)/2, 0.5 on average: negligible against costs of 1e4-1e6.

4. **Datum.**  Ours: seven minimal constraints on three points (``choose_minimal_datum``); COLMAP's
   ``TWO_CAMS_FROM_WORLD`` gauge (the first image's pose and one coordinate of a second image's
   translation, here the station farthest from the first).  Both are minimal: the same minimum.

5. **Optimiser.**  Ours: Gauss-Newton with step halving over the DLT parameters, converged when the
   largest point correction is below 1e-8 of the object's spread and the sum of squares is steady to
   1e-10.  Ceres: Levenberg-Marquardt, stopped by its function, gradient and parameter tolerances
   (1e-10 each by default here; COLMAP's own are looser).

Units: plate mm as in ``pipeline`` (x right, y up, origin at the plate centre); the reconstruction has
``units_per_mm`` image units per mm (default :data:`bench.baselines.PIXELS_PER_MM`, 1 unit = 1 um),
``u = k x + cx0``, ``v = -k y + cy0``.  Costs are ``0.5 * sum((residual / sigma)^2)`` over the image
residuals (dimensionless), as in :mod:`bench.baselines`.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import tempfile
import time

import numpy as np
import scipy.optimize

from pipeline.core.camera import distortion

from .baselines import PIXELS_PER_MM, _check_indices, _pose_to_colmap, add_tracks, poses_and_points, set_solver

OPENCV_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")


# ---------------------------------------------------------------------------------------------
# the OPENCV camera in numpy


def opencv_distort(u, v, k1, k2, p1, p2):
    """COLMAP's OPENCV distortion of normalised coordinates (x right, y down): ``(u_d, v_d)``."""
    u2, v2, uv = u * u, v * v, u * v
    r2 = u2 + v2
    radial = k1 * r2 + k2 * r2 * r2
    return (u + u * radial + 2 * p1 * uv + p2 * (r2 + 2 * u2),
            v + v * radial + 2 * p2 * uv + p1 * (r2 + 2 * v2))


def opencv_project(params, C, T, X, station_index, point_index):
    """Image coordinates (n_obs, 2) of the OPENCV camera ``params`` (fx, fy, cx, cy, k1, k2, p1, p2)
    for stations of centre ``C`` (m, 3) and rotation ``T`` (m, 3, 3; eq. 2.1's) and points ``X``."""
    fx, fy, cx, cy, k1, k2, p1, p2 = params
    R = np.asarray(T, float) * np.array([-1.0, 1.0, -1.0])[None, :, None]
    Xc = np.einsum("nij,nj->ni", R[station_index], X[point_index] - C[station_index])
    u, v = Xc[:, 0] / Xc[:, 2], Xc[:, 1] / Xc[:, 2]
    ud, vd = opencv_distort(u, v, k1, k2, p1, p2)
    return np.column_stack([fx * ud + cx, fy * vd + cy])


def opencv_from_eq31(coef_mm, c):
    """First-order OPENCV ``(k1, k2, p1, p2)`` of eq. 3.1 coefficients ``coef_mm`` (K1..P2, mm units)
    for principal distance ``c`` (mm): ``k1 = -K1 c^2``, ``k2 = (3 K1^2 - K2) c^4``, ``p1 = P2 c``,
    ``p2 = -P1 c`` (module docstring, item 1; K3 has no counterpart)."""
    K1, K2, _, P1, P2 = (float(v) for v in coef_mm)
    return np.array([-K1 * c ** 2, (3 * K1 ** 2 - K2) * c ** 4, P2 * c, -P1 * c])


def best_opencv_fit(xy, sigma, c, xp, yp, coef_mm) -> dict:
    """How closely COLMAP's OPENCV camera can imitate an eq. 3.1 camera, on given measured points.

    The eq. 3.1 camera (``c, xp, yp`` mm, ``coef_mm`` = K1..P2) maps each measured plate point ``xy``
    (n, 2) to its projective point ``xy + d(xy)``, i.e. to the ray direction ``((x_p - xp)/c,
    -(y_p - yp)/c)`` in COLMAP's camera frame.  The eight OPENCV parameters (in plate mm, the focal
    lengths in mm, the principal point in plate coordinates) are fitted by least squares so that
    OPENCV maps those directions back to ``xy``.  The directions are held (the poses are not refitted),
    so the misfit is an upper bound of what the model difference costs an adjustment.

    Returns
    -------
    dict with ``params`` (fx, fy, xp, yp in mm, k1, k2, p1, p2), ``rms_mm`` and ``max_mm`` (over the 2n
    coordinates), ``rms_sigma`` and ``max_sigma`` (in units of ``sigma``, (n,) or scalar mm), and
    ``cost`` = 0.5 sum((misfit / sigma)^2): at most what the OPENCV model's minimum can lie above the
    eq. 3.1 model's on these points for want of its terms (plus a cross term with the noise of order
    ``sqrt(2 cost)``).
    """
    xy = np.asarray(xy, float)
    sigma = np.broadcast_to(np.asarray(sigma, float), (len(xy),))
    d = distortion.correction(xy[:, 0], xy[:, 1], xp, yp, dict(zip(distortion.TERMS, coef_mm)))
    ideal = xy + d
    u, v = (ideal[:, 0] - xp) / c, -(ideal[:, 1] - yp) / c

    def misfit(p):
        fx, fy, x0, y0, k1, k2, p1, p2 = p
        ud, vd = opencv_distort(u, v, k1, k2, p1, p2)
        return np.concatenate([(x0 + fx * ud - xy[:, 0]) / sigma, (y0 - fy * vd - xy[:, 1]) / sigma])

    k = opencv_from_eq31(coef_mm, c)
    p0 = np.array([c, c, xp, yp, *k])
    res = scipy.optimize.least_squares(misfit, p0, x_scale="jac", ftol=1e-15, xtol=1e-15, gtol=1e-15)
    r = res.fun
    r_mm = r * np.concatenate([sigma, sigma])
    return {"params": res.x, "rms_mm": float(np.sqrt(np.mean(r_mm ** 2))), "max_mm": float(np.abs(r_mm).max()),
            "rms_sigma": float(np.sqrt(np.mean(r ** 2))), "max_sigma": float(np.abs(r).max()),
            "cost": 0.5 * float(np.sum(r ** 2))}


def eq31_measured_cost(xy, sigma, station_index, point_index, a_mm, X, c, xp, yp, coef_mm) -> float:
    """Our solution in COLMAP's metric: ``0.5 sum(((x_measured - x_predicted) / sigma)^2)`` where
    ``x_predicted`` is the measured coordinate our model predicts, the projective point of the DLT
    ``a_mm`` (m, 11; mm / m) with the correction of eq. 3.1 inverted exactly
    (:func:`pipeline.core.camera.distortion.distort`).  ``c`` is not used by eq. 3.1 (it is in the DLT)."""
    from pipeline.core.block import dlt

    del c
    xy = np.asarray(xy, float)
    sigma = np.broadcast_to(np.asarray(sigma, float), (len(xy),))
    projective, _ = dlt.project(np.asarray(a_mm)[station_index], np.asarray(X)[point_index])
    predicted = distortion.distort(projective, xp, yp, dict(zip(distortion.TERMS, coef_mm)), iterations=50)
    return 0.5 * float(np.sum(((xy - predicted) / sigma[:, None]) ** 2))


# ---------------------------------------------------------------------------------------------
# capturing Ceres' per-iteration lines (printed by the C++ library on file descriptor 1)


@contextlib.contextmanager
def _captured_stdout(sink: list):
    libc = ctypes.CDLL(None)
    libc.fflush(None)
    saved = os.dup(1)
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        os.dup2(tmp.fileno(), 1)
        try:
            yield
        finally:
            libc.fflush(None)
            os.dup2(saved, 1)
            os.close(saved)
            tmp.seek(0)
            sink.append(tmp.read().decode(errors="replace"))


def _parse_trace(text: str) -> list[dict]:
    """Ceres' trust-region lines: ``iter cost cost_change |gradient| |step| tr_ratio tr_radius ls_iter
    iter_time total_time`` (cost in image units squared; total_time in seconds since Solve() began, its
    preprocessing included)."""
    out = []
    for line in text.splitlines():
        parts = line.split()
        if len(parts) == 10 and parts[0].isdigit():
            try:
                out.append({"iteration": int(parts[0]), "cost_px": float(parts[1]), "cumulative_s": float(parts[9])})
            except ValueError:
                continue
    return out


# ---------------------------------------------------------------------------------------------
# the baseline


def ceres_selfcal(xy, sigma, station_index, point_index, C0, T0, X0, c0, xp0, yp0, coef0=None,
                  max_iterations=100, linear_solver="DENSE_SCHUR", num_threads=1, function_tolerance=1e-10,
                  gradient_tolerance=1e-10, parameter_tolerance=1e-10, units_per_mm=PIXELS_PER_MM,
                  trace=False, verbose=False) -> dict:
    """Self-calibrating bundle adjustment by COLMAP / Ceres through ``pycolmap``: one OPENCV camera.

    Parameters
    ----------
    xy, sigma, station_index, point_index : the observations, as in :mod:`bench.baselines` (plate mm,
        sigma in mm, the same for every observation)
    C0 (m, 3), T0 (m, 3, 3), X0 (n, 3) : start poses (eq. 2.1's T) and points
    c0, xp0, yp0 : start interior of the one camera, mm
    coef0 : start eq. 3.1 coefficients K1..P2 (mm units), mapped by :func:`opencv_from_eq31`;
        None: zero distortion
    linear_solver : ``DENSE_SCHUR`` or ``SPARSE_SCHUR`` (COLMAP's automatic choice is switched off);
    num_threads : Ceres threads (-1: COLMAP's default, every core)
    tolerances : Ceres' function (relative cost decrease), gradient and parameter (relative step)
    units_per_mm : image units per plate mm
    trace : capture Ceres' per-iteration lines (cost and cumulative time of every iteration)

    The camera's ``fx = fy = c0 k``, ``cx = cx0 + k xp0``, ``cy = cy0 - k yp0`` at the start, all eight
    parameters refined (``refine_focal_length``, ``refine_principal_point``, ``refine_extra_params``);
    every station is an image in its own trivial rig; ``TWO_CAMS_FROM_WORLD`` gauge with station 0 and
    the station farthest from it as its two images (as :func:`bench.baselines.ceres_bundle`, whose
    reasons apply); trivial loss.

    Returns
    -------
    dict with ``time_s`` (building Ceres' problem and solving it), ``solve_time_s`` (``solve()``),
    ``ceres_time_s`` (Ceres' own total), ``iterations`` (successful + unsuccessful steps),
    ``successful_steps``, ``C``, ``T``, ``X``, ``params`` (the OPENCV parameters in image units),
    ``interior_mm`` (fx/k, fy/k, and the principal point in plate mm), ``initial_cost``,
    ``final_cost`` (whitened, as our image cost), ``num_residuals``, ``termination``, ``message``,
    ``linear_solver``, ``num_threads``, ``trace`` (list of dicts: iteration, cost (whitened),
    seconds since ``solve()`` began) when asked, versions.
    """
    import pycolmap

    C0, T0, X0 = (np.asarray(v, float) for v in (C0, T0, X0))
    m, n = len(C0), len(X0)
    xy, sigma, si, pi = _check_indices(xy, sigma, station_index, point_index, m, n)
    if np.ptp(sigma) > 1e-12 * sigma.max():
        raise ValueError("ceres_selfcal needs one sigma for every observation")
    k = float(units_per_mm)
    unit = k * float(sigma[0])  # image units per whitened unit
    half_w = float(np.max(np.abs(xy[:, 0]))) + 1.0
    half_h = float(np.max(np.abs(xy[:, 1]))) + 1.0
    width, height = int(np.ceil(2 * half_w * k)), int(np.ceil(2 * half_h * k))
    cx0, cy0 = width / 2.0, height / 2.0
    kd = np.zeros(4) if coef0 is None else opencv_from_eq31(coef0, c0)

    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera.create_from_model_name(1, "OPENCV", c0 * k, width, height)
    cam.params = [c0 * k, c0 * k, cx0 + k * xp0, cy0 - k * yp0, *kd]
    rec.add_camera_with_trivial_rig(cam)

    j1 = 0
    j2 = int(np.argmax(np.linalg.norm(C0 - C0[j1], axis=1)))
    station_order = [j1, j2] + [j for j in range(m) if j not in (j1, j2)]
    image_id = np.empty(m, np.int64)
    image_id[station_order] = np.arange(1, m + 1)
    order = np.argsort(si, kind="stable")
    starts = np.searchsorted(si[order], np.arange(m + 1))
    point2D_idx = np.empty(len(xy), np.int64)
    for j in range(m):
        rows = order[starts[j]:starts[j + 1]]
        point2D_idx[rows] = np.arange(len(rows))
        uv = np.column_stack([k * xy[rows, 0] + cx0, -k * xy[rows, 1] + cy0])
        image = pycolmap.Image(name=f"station{j}", keypoints=uv, camera_id=1, image_id=int(image_id[j]))
        R, t = _pose_to_colmap(T0[j], C0[j])
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(R), t))
    point_ids = add_tracks(rec, si, pi, n, image_id, point2D_idx, X0)

    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = True
    options.refine_principal_point = True
    options.refine_extra_params = True
    options.refine_sensor_from_rig = False
    options.refine_rig_from_world = True
    options.refine_points3D = True
    options.min_track_length = 0
    options.print_summary = verbose
    set_solver(options, linear_solver, num_threads, max_iterations,
               (function_tolerance, gradient_tolerance, parameter_tolerance), trace or verbose)
    config = pycolmap.BundleAdjustmentConfig()
    for j in station_order:
        config.add_image(int(image_id[j]))
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)

    captured: list[str] = []
    capture = _captured_stdout(captured) if trace and not verbose else contextlib.nullcontext()
    with capture:
        start = time.perf_counter()
        adjuster = pycolmap.create_default_ceres_bundle_adjuster(options, config, rec)
        start_solve = time.perf_counter()
        summary = adjuster.solve()
        end = time.perf_counter()
    cs = summary.ceres_summary

    C, T, X = poses_and_points(rec, image_id, point_ids)
    params = np.array(rec.camera(1).params, float)
    out = {
        "time_s": end - start, "solve_time_s": end - start_solve, "build_time_s": start_solve - start,
        "ceres_time_s": cs.total_time_in_seconds,
        "preprocessor_time_s": cs.preprocessor_time_in_seconds,
        "iterations": int(cs.num_successful_steps + cs.num_unsuccessful_steps),
        "successful_steps": int(cs.num_successful_steps),
        "C": C, "T": T, "X": X, "params": params,
        "interior_mm": {"fx": params[0] / k, "fy": params[1] / k, "xp": (params[2] - cx0) / k,
                        "yp": -(params[3] - cy0) / k},
        "distortion": dict(zip(OPENCV_NAMES[4:], params[4:].tolist())),
        "image_origin": (cx0, cy0), "units_per_mm": k,
        "initial_cost": cs.initial_cost / unit ** 2, "final_cost": cs.final_cost / unit ** 2,
        "num_residuals": int(cs.num_residuals), "num_parameters": int(cs.num_effective_parameters),
        "termination": str(cs.termination_type), "message": cs.message,
        "linear_solver": str(cs.linear_solver_type_used).split(".")[-1], "num_threads": int(cs.num_threads_used),
        "pycolmap_version": pycolmap.__version__, "ceres_version": pycolmap.__ceres_version__,
    }
    if trace and captured:
        lines = _parse_trace(captured[0])
        # Ceres' cumulative time already counts its preprocessor: it runs from the start of Solve()
        out["trace"] = [{"iteration": it["iteration"], "cost": it["cost_px"] / unit ** 2,
                         "since_solve_s": it["cumulative_s"]} for it in lines]
    return out


def opencv_cost(res: dict, xy, sigma, station_index, point_index) -> float:
    """The whitened cost of a :func:`ceres_selfcal` result recomputed in numpy from its poses, points
    and camera (a check of the conventions: it equals ``res["final_cost"]``)."""
    k = res["units_per_mm"]
    cx0, cy0 = res["image_origin"]
    xy = np.asarray(xy, float)
    uv = np.column_stack([k * xy[:, 0] + cx0, -k * xy[:, 1] + cy0])
    pred = opencv_project(res["params"], res["C"], res["T"], res["X"], np.asarray(station_index),
                          np.asarray(point_index))
    sigma = np.broadcast_to(np.asarray(sigma, float), (len(xy),))
    return 0.5 * float(np.sum(((pred - uv) / (k * sigma[:, None])) ** 2))
