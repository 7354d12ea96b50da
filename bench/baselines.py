"""Two bundle-adjustment baselines for the adjustment benchmarks (bench-only; nothing in pipeline/ uses them).

Both take the same observations and the same start values as the project's own adjustment, and hold
the interior orientation (``c, xp, yp`` per station) fixed.

* :func:`ceres_bundle` -- COLMAP's bundle adjustment (Ceres Solver) through ``pycolmap``, on the
  collinearity model: 6 pose parameters per station, 3 per point.
* :func:`scipy_dlt` -- ``scipy.optimize.least_squares`` on the project's formulation: the eleven DLT
  parameters of eq. 2.2 per station in normalised units, the five constraints of eq. 2.4 (F1..F5, which
  with ``c, xp, yp`` fixed make the DLT exactly equivalent to the collinearity model) as heavily
  weighted pseudo-observations, and a minimal datum of seven pseudo-observations on point coordinates.
  The penalty weight (k = 1e8) makes the trust-region crawl; with penalty continuation
  (``k_schedule=K_SCHEDULE``: k = 1e2, 1e4, 1e6, 1e8, each stage from the last one's minimum) it reaches
  Ceres' minimum to about 1e-11 in cost.

Data convention (numpy arrays): ``station_index`` / ``point_index`` (n_obs,) int, ``xy`` (n_obs, 2)
plate mm (x right, y up, origin at the plate centre), ``sigma`` (n_obs,) a-priori sigma in mm
(isotropic), ``c, xp, yp`` (m,) mm, ``C`` (m, 3) m, ``T`` (m, 3, 3) the rotation of eq. 2.1 (rows
-right, -up, -view), ``X`` (n, 3) m.  Every point must have at least two rays, and the block must be
well posed: :func:`survey_arrays` drops the points seen from a single site of a simulated survey.

Costs are reported as ``0.5 * sum((residual / sigma)**2)`` over the image residuals (dimensionless), so
``sigma0 = sqrt(2 * cost / redundancy)``, with redundancy ``2 n_obs - 6 m - 3 n + 7``.

``python -m bench.baselines [N_POINTS ...] [--plain-max-nfev N]`` runs :func:`compare_at_size` (default
20,000 points).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import scipy.optimize
import scipy.sparse as sp

#: image units per plate millimetre in the pycolmap reconstruction (one "pixel" = 1 micrometre)
PIXELS_PER_MM = 1000.0

# ---------------------------------------------------------------------------------------------
# DLT helpers


def dlt_from_pose(T, C, c, xp, yp) -> np.ndarray:
    """The eleven DLT parameters (plate mm, object m) of stations with rotation ``T`` and centre ``C``.

    ``a9..a11 = T[2]/L``, ``a1..a3 = (xp T[2] + c T[0])/L``, ``a4 = -(a1..a3).C``,
    ``a5..a7 = (yp T[2] + c T[1])/L``, ``a8 = -(a5..a7).C``, with ``L = -T[2].C``.

    Parameters
    ----------
    T : (m, 3, 3) or (3, 3); C : (m, 3) or (3,); c, xp, yp : (m,) or scalars, mm
    Returns
    -------
    (m, 11) ndarray (or (11,) for a single station).
    """
    T = np.asarray(T, float)
    single = T.ndim == 2
    T = T.reshape(-1, 3, 3)
    C = np.asarray(C, float).reshape(-1, 3)
    m = len(T)
    c, xp, yp = (np.broadcast_to(np.asarray(v, float), (m,)) for v in (c, xp, yp))
    L = -np.einsum("ij,ij->i", T[:, 2], C)
    row_x = (xp[:, None] * T[:, 2] + c[:, None] * T[:, 0]) / L[:, None]
    row_y = (yp[:, None] * T[:, 2] + c[:, None] * T[:, 1]) / L[:, None]
    a = np.empty((m, 11))
    a[:, 0:3] = row_x
    a[:, 3] = -np.einsum("ij,ij->i", row_x, C)
    a[:, 4:7] = row_y
    a[:, 7] = -np.einsum("ij,ij->i", row_y, C)
    a[:, 8:11] = T[:, 2] / L[:, None]
    return a[0] if single else a


def _dlt_matrix(a) -> np.ndarray:
    a = np.asarray(a, float).reshape(-1, 11)
    P = np.empty((len(a), 3, 4))
    P[:, 0] = a[:, 0:4]
    P[:, 1] = a[:, 4:8]
    P[:, 2, :3] = a[:, 8:11]
    P[:, 2, 3] = 1.0
    return P


def _dlt_params(P) -> np.ndarray:
    P = P / P[:, 2:3, 3:4]
    return np.concatenate([P[:, 0], P[:, 1], P[:, 2, :3]], axis=1)


def normalisation(X0):
    """``Xbar`` (centroid of ``X0``) and ``s`` (RMS distance of ``X0`` from it) of the normalised units."""
    X0 = np.asarray(X0, float)
    Xbar = X0.mean(axis=0)
    s = float(np.sqrt(np.mean(np.sum((X0 - Xbar) ** 2, axis=1))))
    return Xbar, s


def normalise_dlt(a_mm_m, c0, Xbar, s) -> np.ndarray:
    """DLT parameters from plate-mm / metre units to normalised ones.

    ``P_n = diag(1/c0, 1/c0, 1) P H`` with ``H = [[s I, Xbar], [0, 1]]``, rescaled so that
    ``P_n[2, 3] = 1``; then ``x/c0 = P_n [(X - Xbar)/s; 1]`` (projectively).  (m, 11) or (11,).
    """
    a = np.asarray(a_mm_m, float)
    H = np.eye(4)
    H[:3, :3] *= s
    H[:3, 3] = Xbar
    P = np.diag([1.0 / c0, 1.0 / c0, 1.0]) @ _dlt_matrix(a) @ H
    out = _dlt_params(P)
    return out[0] if a.ndim == 1 else out


def denormalise_dlt(a_n, c0, Xbar, s) -> np.ndarray:
    """Inverse of :func:`normalise_dlt`: normalised DLT parameters back to plate mm / metres."""
    a = np.asarray(a_n, float)
    Hinv = np.eye(4)
    Hinv[:3, :3] /= s
    Hinv[:3, 3] = -np.asarray(Xbar, float) / s
    P = np.diag([c0, c0, 1.0]) @ _dlt_matrix(a) @ Hinv
    out = _dlt_params(P)
    return out[0] if a.ndim == 1 else out


# ---------------------------------------------------------------------------------------------
# Baseline 1: Ceres through pycolmap


def _check_indices(xy, sigma, station_index, point_index, m, n):
    station_index = np.asarray(station_index, np.int64)
    point_index = np.asarray(point_index, np.int64)
    xy = np.asarray(xy, float)
    sigma = np.broadcast_to(np.asarray(sigma, float), (len(xy),))
    if station_index.min() < 0 or station_index.max() >= m or point_index.min() < 0 or point_index.max() >= n:
        raise ValueError("station or point index out of range")
    rays = np.bincount(point_index, minlength=n)
    if rays.min() < 2:
        raise ValueError(f"{int(np.sum(rays < 2))} points have fewer than two rays")
    return xy, sigma, station_index, point_index


def _pose_to_colmap(T, C):
    """COLMAP cam_from_world (R, t): camera x right, y down, z forward; ``R = [-T0; T1; -T2]``, ``t = -R C``."""
    R = T * np.array([-1.0, 1.0, -1.0])[:, None]
    return R, -R @ C


def _pose_from_colmap(R, t):
    T = R * np.array([-1.0, 1.0, -1.0])[:, None]
    return T, -R.T @ t


def add_tracks(rec, station_index, point_index, n, image_id, point2D_idx, X0) -> np.ndarray:
    """Add every point to the pycolmap reconstruction ``rec`` with its track (the images that see it).

    ``image_id`` (m,) the image of each station, ``point2D_idx`` (n_obs,) each observation's keypoint in its
    image, ``X0`` (n, 3) the start; returns the (n,) point3D ids.
    """
    import pycolmap

    porder = np.argsort(point_index, kind="stable")
    pstarts = np.searchsorted(point_index[porder], np.arange(n + 1))
    point_ids = np.empty(n, np.int64)
    image_ids = image_id[station_index].tolist()
    p2d = point2D_idx.tolist()
    for p in range(n):
        rows = porder[pstarts[p]:pstarts[p + 1]].tolist()
        track = pycolmap.Track([pycolmap.TrackElement(image_ids[r], p2d[r]) for r in rows])
        point_ids[p] = rec.add_point3D(X0[p], track)
    return point_ids


def set_solver(options, linear_solver: str, num_threads: int, max_iterations: int, tolerances, progress: bool):
    """Ceres' solver settings of pycolmap bundle-adjustment ``options``: the linear solver by name, threads,
    iterations, (function, gradient, parameter) tolerances, and the per-iteration log when ``progress``."""
    import pycolmap.pyceres as pyceres

    options.ceres.auto_select_solver_type = False
    so = options.ceres.solver_options
    so.linear_solver_type = getattr(pyceres.LinearSolverType, linear_solver)
    so.num_threads = num_threads
    so.max_num_iterations = max_iterations
    so.function_tolerance, so.gradient_tolerance, so.parameter_tolerance = tolerances
    so.minimizer_progress_to_stdout = bool(progress)
    if progress:
        so.logging_type = pyceres.LoggingType.PER_MINIMIZER_ITERATION


def poses_and_points(rec, image_id, point_ids):
    """The adjusted stations (centres (m, 3), rotations (m, 3, 3) of eq. 2.1) and points (n, 3) of ``rec``."""
    m = len(image_id)
    C = np.empty((m, 3))
    T = np.empty((m, 3, 3))
    for j in range(m):
        pose = rec.image(int(image_id[j])).cam_from_world()
        T[j], C[j] = _pose_from_colmap(pose.rotation.matrix(), np.asarray(pose.translation))
    X = np.array([rec.point3D(int(pid)).xyz for pid in point_ids])
    return C, T, X


def ceres_bundle(xy, sigma, station_index, point_index, c, xp, yp, C0, T0, X0, max_iterations=100,
                 linear_solver="DENSE_SCHUR", num_threads=1, function_tolerance=1e-10,
                 gradient_tolerance=1e-10, parameter_tolerance=1e-10, verbose=False) -> dict:
    """Bundle adjustment of the collinearity model (eq. 2.1) by COLMAP / Ceres through ``pycolmap``.

    The reconstruction has one SIMPLE_PINHOLE camera (held constant) per distinct ``(c, xp, yp, sigma)``
    of the stations, in an image frame of ``k`` units per plate millimetre, ``u = k x + cx0``,
    ``v = -k y + cy0`` (y down), ``f = c k``, principal point ``(cx0 + k xp, cy0 - k yp)``;
    ``k = PIXELS_PER_MM * median(sigma) / sigma_station``, so one unit is one micrometre when sigma is
    uniform and the (unweighted) COLMAP reprojection error is the whitened residual up to one constant
    factor.  ``sigma`` must therefore be constant within each station (ValueError otherwise).

    Each station is an image in its own trivial rig/frame with the start pose; points carry their tracks.
    Ceres runs Levenberg-Marquardt with ``linear_solver`` (``DENSE_SCHUR`` by default; COLMAP's own
    automatic choice is switched off, it would pick SPARSE_SCHUR above 50 images), ``num_threads``
    threads, trivial loss, no intrinsics refined, and COLMAP's ``TWO_CAMS_FROM_WORLD`` gauge (the
    pose of the first image held, and one coordinate of the next image's cam_from_world translation,
    on the axis of the largest component of the baseline between them: a minimal 7-parameter datum,
    so the minimum is that of the free network).  The images are numbered
    so that those two are station 0 and the station farthest from it (``gauge_stations``): with the
    stations in their given order the second would be another exposure from the same site, a baseline
    of centimetres to decimetres that leaves the scale so badly conditioned that Levenberg-Marquardt
    crawls (hundreds of iterations instead of tens).  Tolerances are Ceres' own (relative cost
    decrease, gradient max-norm, relative step); COLMAP's defaults are 0, 1e-4 and 0.

    Returns
    -------
    dict with ``time_s`` (wall time of building the Ceres problem and solving it: what
    ``pycolmap.bundle_adjustment`` does), ``solve_time_s`` (the ``solve()`` call alone),
    ``ceres_time_s`` (Ceres' own total), ``iterations`` (Ceres' successful + unsuccessful steps),
    ``successful_steps``, ``gauge_stations``, ``C`` (m, 3), ``T`` (m, 3, 3), ``X`` (n, 3), ``initial_cost`` and
    ``final_cost`` (0.5 sum of squared whitened image residuals), ``initial_cost_px`` /
    ``final_cost_px`` (Ceres' costs in image units), ``termination``, ``message``,
    ``linear_solver`` (used), ``num_threads`` (used), ``pycolmap_version``, ``ceres_version``.
    """
    import pycolmap

    C0 = np.asarray(C0, float)
    T0 = np.asarray(T0, float)
    X0 = np.asarray(X0, float)
    m, n = len(C0), len(X0)
    xy, sigma, si, pi = _check_indices(xy, sigma, station_index, point_index, m, n)
    c, xp, yp = (np.broadcast_to(np.asarray(v, float), (m,)) for v in (c, xp, yp))

    # sigma per station
    sig_min = np.full(m, np.inf)
    sig_max = np.full(m, -np.inf)
    np.minimum.at(sig_min, si, sigma)
    np.maximum.at(sig_max, si, sigma)
    used = np.isfinite(sig_min)
    if np.any(sig_max[used] - sig_min[used] > 1e-12 * sig_max[used]):
        raise ValueError("ceres_bundle needs sigma constant within each station")
    sig_station = np.where(used, sig_min, 1.0)
    sigma_ref = float(np.median(sigma))
    k_station = PIXELS_PER_MM * sigma_ref / sig_station
    unit = PIXELS_PER_MM * sigma_ref  # image units per whitened unit

    half_w = float(np.max(np.abs(xy[:, 0]))) + 1.0
    half_h = float(np.max(np.abs(xy[:, 1]))) + 1.0

    rec = pycolmap.Reconstruction()
    cameras = {}
    camera_of_station = np.empty(m, np.int64)
    for j in range(m):
        key = (c[j], xp[j], yp[j], sig_station[j])
        if key not in cameras:
            cam_id = len(cameras) + 1
            k = k_station[j]
            width, height = int(np.ceil(2 * half_w * k)), int(np.ceil(2 * half_h * k))
            cam = pycolmap.Camera.create_from_model_name(cam_id, "SIMPLE_PINHOLE", c[j] * k, width, height)
            cam.params = [c[j] * k, width / 2.0 + k * xp[j], height / 2.0 - k * yp[j]]
            rec.add_camera_with_trivial_rig(cam)
            cameras[key] = (cam_id, width / 2.0, height / 2.0)
        camera_of_station[j] = cameras[key][0]

    # COLMAP's TWO_CAMS_FROM_WORLD gauge holds the pose of the first image (lowest id) and the largest
    # baseline coordinate of the next one: number the images so that these two are far apart (the
    # exposures of one site share their centre, and a short baseline makes a badly conditioned scale)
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
        cam_id = int(camera_of_station[j])
        key = (c[j], xp[j], yp[j], sig_station[j])
        _, cx0, cy0 = cameras[key]
        k = k_station[j]
        uv = np.column_stack([k * xy[rows, 0] + cx0, -k * xy[rows, 1] + cy0])
        image = pycolmap.Image(name=f"station{j}", keypoints=uv, camera_id=cam_id, image_id=int(image_id[j]))
        R, t = _pose_to_colmap(T0[j], C0[j])
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(R), t))

    point_ids = add_tracks(rec, si, pi, n, image_id, point2D_idx, X0)

    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = False
    options.refine_principal_point = False
    options.refine_extra_params = False
    options.refine_sensor_from_rig = False
    options.refine_rig_from_world = True
    options.refine_points3D = True
    options.print_summary = verbose
    set_solver(options, linear_solver, num_threads, max_iterations,
               (function_tolerance, gradient_tolerance, parameter_tolerance), verbose)
    config = pycolmap.BundleAdjustmentConfig()
    for j in station_order:
        config.add_image(int(image_id[j]))
    for cam_id, _, _ in cameras.values():
        config.set_constant_cam_intrinsics(cam_id)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)

    start = time.perf_counter()
    adjuster = pycolmap.create_default_ceres_bundle_adjuster(options, config, rec)
    start_solve = time.perf_counter()
    summary = adjuster.solve()
    end = time.perf_counter()
    cs = summary.ceres_summary

    C, T, X = poses_and_points(rec, image_id, point_ids)
    return {
        "time_s": end - start, "solve_time_s": end - start_solve, "ceres_time_s": cs.total_time_in_seconds,
        "iterations": int(cs.num_successful_steps + cs.num_unsuccessful_steps),
        "successful_steps": int(cs.num_successful_steps),
        "C": C, "T": T, "X": X,
        "initial_cost": cs.initial_cost / unit ** 2, "final_cost": cs.final_cost / unit ** 2,
        "initial_cost_px": cs.initial_cost, "final_cost_px": cs.final_cost,
        "termination": str(cs.termination_type), "message": cs.message, "gauge_stations": (j1, j2),
        "linear_solver": str(cs.linear_solver_type_used), "num_threads": int(cs.num_threads_used),
        "pycolmap_version": pycolmap.__version__, "ceres_version": pycolmap.__ceres_version__,
    }


# ---------------------------------------------------------------------------------------------
# Baseline 2: scipy.optimize.least_squares on the constrained DLT


def _datum_coordinates(Xn):
    """Seven (point, axis) pairs of a minimal datum: all three coordinates of two well-separated
    points and one coordinate of a third far from the line through them."""
    p1 = int(np.argmax(np.sum(Xn ** 2, axis=1)))
    p2 = int(np.argmax(np.sum((Xn - Xn[p1]) ** 2, axis=1)))
    u = (Xn[p2] - Xn[p1]) / np.linalg.norm(Xn[p2] - Xn[p1])
    rel = Xn - Xn[p1]
    perp = rel - np.outer(rel @ u, u)
    p3 = int(np.argmax(np.sum(perp ** 2, axis=1)))
    # a rotation about the line p1-p2 moves p3 along u x (p3 - p1): hold that direction's largest axis
    axis3 = int(np.argmax(np.abs(np.cross(u, rel[p3]))))
    return np.array([p1, p1, p1, p2, p2, p2, p3]), np.array([0, 1, 2, 0, 1, 2, axis3])


class _DLTProblem:
    """Residuals and analytic sparse Jacobian of the constrained, normalised DLT block."""

    def __init__(self, xn, sigma_n, si, pi, m, n, xp_n, yp_n, c_n, weight_c, datum_p, datum_a, datum_x, weight_d):
        self.xn, self.si, self.pi, self.m, self.n = xn, si, pi, m, n
        self.inv_sig = 1.0 / sigma_n
        self.xp_n, self.yp_n, self.c_n = xp_n, yp_n, c_n
        self.wc, self.wd = weight_c, weight_d
        self.datum_col = 11 * m + 3 * datum_p + datum_a
        self.datum_x = datum_x
        n_obs = len(si)
        self.n_res = 2 * n_obs + 5 * m + len(datum_p)
        self.n_par = 11 * m + 3 * n
        # CSR structure: rows x0, y0, x1, y1, ..., 5 constraint rows per station, datum rows;
        # column indices ascending within each row
        pc = 11 * m + 3 * pi[:, None] + np.arange(3)
        sc = 11 * si[:, None]
        cols_x = np.concatenate([sc + np.array([0, 1, 2, 3, 8, 9, 10]), pc], axis=1)
        cols_y = np.concatenate([sc + np.array([4, 5, 6, 7, 8, 9, 10]), pc], axis=1)
        cols_obs = np.stack([cols_x, cols_y], axis=1).reshape(-1)
        cols_con = (11 * np.arange(m)[:, None, None] + np.array([0, 1, 2, 4, 5, 6, 8, 9, 10])
                    + np.zeros((1, 5, 1), np.int64)).reshape(-1)
        self.indices = np.concatenate([cols_obs, cols_con, self.datum_col]).astype(np.int32)
        nnz = np.concatenate([np.full(2 * n_obs, 10), np.full(5 * m, 9), np.ones(len(datum_p), np.int64)])
        self.indptr = np.concatenate([[0], np.cumsum(nnz)]).astype(np.int32)

    def sparsity(self):
        return sp.csr_matrix((np.ones(len(self.indices)), self.indices, self.indptr),
                             shape=(self.n_res, self.n_par))

    def split(self, p):
        return p[:11 * self.m].reshape(self.m, 11), p[11 * self.m:].reshape(self.n, 3)

    @staticmethod
    def _q(A):
        r1, r2, r3 = A[:, 0:3], A[:, 4:7], A[:, 8:11]
        return (r1, r2, r3, np.sum(r1 * r1, 1), np.sum(r2 * r2, 1), np.sum(r3 * r3, 1),
                np.sum(r1 * r3, 1), np.sum(r2 * r3, 1), np.sum(r1 * r2, 1))

    def _project(self, A, X):
        a = A[self.si]
        Xo = X[self.pi]
        den = np.einsum("ij,ij->i", a[:, 8:11], Xo) + 1.0
        u = (np.einsum("ij,ij->i", a[:, 0:3], Xo) + a[:, 3]) / den
        v = (np.einsum("ij,ij->i", a[:, 4:7], Xo) + a[:, 7]) / den
        return a, Xo, den, u, v

    def constraints(self, A):
        _, _, _, q1, q2, q3, q4, q5, q6 = self._q(A)
        return np.stack([(q1 - q2) / q3 + (q5 ** 2 - q4 ** 2) / q3 ** 2,
                         q6 / q3 - q4 * q5 / q3 ** 2,
                         q4 / q3 - self.xp_n,
                         q5 / q3 - self.yp_n,
                         q1 / q3 - (q4 / q3) ** 2 - self.c_n ** 2], axis=1)

    def image_residuals(self, p):
        A, X = self.split(p)
        _, _, _, u, v = self._project(A, X)
        return np.column_stack([(self.xn[:, 0] - u) * self.inv_sig, (self.xn[:, 1] - v) * self.inv_sig])

    def fun(self, p):
        A, X = self.split(p)
        r_img = self.image_residuals(p).reshape(-1)
        r_con = self.wc * self.constraints(A).reshape(-1)
        r_dat = self.wd * (p[self.datum_col] - self.datum_x)
        return np.concatenate([r_img, r_con, r_dat])

    def jac(self, p):
        A, X = self.split(p)
        a, Xo, den, u, v = self._project(A, X)
        w = self.inv_sig / den  # d r / d (numerator) = -1/(sigma D)
        n_obs = len(w)
        jx = np.empty((n_obs, 10))
        jy = np.empty((n_obs, 10))
        jx[:, 0:3] = -w[:, None] * Xo
        jx[:, 3] = -w
        jx[:, 4:7] = (w * u)[:, None] * Xo
        jx[:, 7:10] = -w[:, None] * (a[:, 0:3] - u[:, None] * a[:, 8:11])
        jy[:, 0:3] = -w[:, None] * Xo
        jy[:, 3] = -w
        jy[:, 4:7] = (w * v)[:, None] * Xo
        jy[:, 7:10] = -w[:, None] * (a[:, 4:7] - v[:, None] * a[:, 8:11])
        obs = np.stack([jx, jy], axis=1).reshape(-1)

        r1, r2, r3, q1, q2, q3, q4, q5, q6 = self._q(A)
        z = np.zeros_like(q1)
        i3, i3s = 1.0 / q3, 1.0 / q3 ** 2
        i3c = 1.0 / q3 ** 3
        # partial derivatives of f1..f5 with respect to Q1..Q6: (m, 5, 6)
        dF = np.stack([
            np.stack([i3, -i3, -(q1 - q2) * i3s - 2 * (q5 ** 2 - q4 ** 2) * i3c, -2 * q4 * i3s, 2 * q5 * i3s, z], 1),
            np.stack([z, z, -q6 * i3s + 2 * q4 * q5 * i3c, -q5 * i3s, -q4 * i3s, i3], 1),
            np.stack([z, z, -q4 * i3s, i3, z, z], 1),
            np.stack([z, z, -q5 * i3s, z, i3, z], 1),
            np.stack([i3, z, -q1 * i3s + 2 * q4 ** 2 * i3c, -2 * q4 * i3s, z, z], 1),
        ], axis=1)
        g = lambda k: dF[:, :, k:k + 1]  # noqa: E731
        d_r1 = g(0) * 2 * r1[:, None] + g(3) * r3[:, None] + g(5) * r2[:, None]
        d_r2 = g(1) * 2 * r2[:, None] + g(4) * r3[:, None] + g(5) * r1[:, None]
        d_r3 = g(2) * 2 * r3[:, None] + g(3) * r1[:, None] + g(4) * r2[:, None]
        con = (self.wc * np.concatenate([d_r1, d_r2, d_r3], axis=2)).reshape(-1)
        data = np.concatenate([obs, con, np.full(len(self.datum_col), self.wd)])
        return sp.csr_matrix((data, self.indices, self.indptr), shape=(self.n_res, self.n_par))


LSMR_OPTIONS = {"atol": 1e-10, "btol": 1e-10}


def scipy_dlt(xy, sigma, station_index, point_index, c, xp, yp, A0, X0, c0, k=1e8, jac="analytic",
              max_nfev=None, tr_solver="lsmr", ftol=1e-10, xtol=1e-10, gtol=1e-10, tr_options=None,
              k_schedule=None, verbose=0) -> dict:
    """Bundle adjustment of the constrained DLT block by ``scipy.optimize.least_squares``.

    Normalised units: ``X_n = (X - Xbar)/s`` (``Xbar``, ``s``: centroid of ``X0`` and RMS distance
    from it, :func:`normalisation`), ``x_n = x/c0``, ``sigma_n = sigma/c0``; ``A0`` (m, 11) is in these
    units (:func:`normalise_dlt`).  Residuals, in this order:

    * the whitened image residuals ``(x_n_obs - x_n_model)/sigma_n`` (x, y interleaved per observation)
      of the DLT of eq. 2.2;
    * per station the five constraints of eq. 2.4, ``sqrt(k)/sigma_ref * f_i`` with ``sigma_ref`` the
      median of ``sigma_n``: f1 (equal scale), f2 (orthogonality), f3, f4 (principal point =
      ``xp/c0, yp/c0``) and f5 (principal distance = ``c/c0``), the interior held fixed;
    * the datum: the DLT block is a free network (rank defect 7), made well posed by seven
      pseudo-observations ``sqrt(k)/sigma_ref * (X_n - X_n0)`` holding seven coordinates of three
      well-separated points at their start values: all three coordinates of the point farthest from
      the centroid (p1) and of the point farthest from p1 (p2), and, of the point farthest from the
      line p1-p2 (p3), the one coordinate that a rotation about that line moves most (3 + 3 + 1 = 7).
      This is a minimal datum: the image cost at the minimum is that of the free network, and the
      points differ from another minimal datum's (e.g. COLMAP's gauge) by a similarity transform.

    ``jac="analytic"``: the sparse CSR Jacobian computed analytically (vectorised); ``jac="2-point"``:
    finite differences with ``jac_sparsity``.  ``method="trf"``, ``x_scale="jac"``, ``tr_solver``
    ``"lsmr"`` (default, with ``tr_options`` passed to LSMR, by default ``LSMR_OPTIONS``: atol = btol =
    1e-10; LSMR's own 1e-6 gives steps too poor to converge) or ``"exact"`` (dense Jacobian through
    ``toarray()``: small problems only, and slower there too); tolerances ``ftol``, ``xtol``, ``gtol``
    (1e-10 each by default).  BLAS is limited to one thread during the solve.

    The penalty makes the problem stiff: a step along the curved constraint surface violates it to
    second order, which the weight ``k`` punishes, so the trust region stays small and the number of
    iterations grows roughly tenfold per hundredfold ``k`` (on a small scene: ~30 at k = 1e2, ~100 at
    1e4, ~1700 at 1e6, thousands at 1e8).  ``k_schedule`` (e.g. ``(1e2, 1e4, 1e6, 1e8)``, ending at
    ``k``) runs penalty continuation: each stage starts from the previous stage's minimum; times and
    evaluation counts are totals over the stages, and ``max_nfev`` applies per stage.

    Returns
    -------
    dict with ``time_s`` (the ``least_squares`` call(s)), ``nfev``, ``njev``, ``A`` (m, 11,
    normalised), ``A_mm`` (m, 11, plate mm / metres), ``X`` (n, 3, metres), ``cost`` (scipy's, 0.5 sum
    of all squared residuals), ``image_cost`` (0.5 sum of squared whitened image residuals),
    ``constraint_rms`` (RMS of f1..f5), ``initial_cost``, ``status``, ``message``, ``Xbar``, ``s``,
    ``datum`` ((point, axis) pairs held), ``stages`` (per-stage k, time, nfev, njev, cost).
    """
    from threadpoolctl import threadpool_limits

    X0 = np.asarray(X0, float)
    A0 = np.asarray(A0, float)
    m, n = len(A0), len(X0)
    xy, sigma, si, pi = _check_indices(xy, sigma, station_index, point_index, m, n)
    c, xp, yp = (np.broadcast_to(np.asarray(v, float), (m,)) for v in (c, xp, yp))
    schedule = [float(v) for v in (k_schedule or (k,))]
    if schedule[-1] != k:
        raise ValueError("k_schedule must end at k")
    Xbar, s = normalisation(X0)
    Xn0 = (X0 - Xbar) / s
    sigma_n = sigma / c0
    sigma_ref = float(np.median(sigma_n))
    weight = np.sqrt(k) / sigma_ref
    datum_p, datum_a = _datum_coordinates(Xn0)
    problem = _DLTProblem(xy / c0, sigma_n, si, pi, m, n, xp / c0, yp / c0, c / c0, weight,
                          datum_p, datum_a, Xn0[datum_p, datum_a], weight)
    p = np.concatenate([A0.reshape(-1), Xn0.reshape(-1)])
    kwargs = dict(method="trf", x_scale="jac", ftol=ftol, xtol=xtol, gtol=gtol, max_nfev=max_nfev,
                  verbose=verbose)
    if tr_solver == "exact":
        jac_fun = (lambda q: problem.jac(q).toarray()) if jac == "analytic" else jac
        kwargs.update(tr_solver="exact")
    else:
        jac_fun = problem.jac if jac == "analytic" else jac
        kwargs.update(tr_solver=tr_solver, tr_options=dict(LSMR_OPTIONS if tr_options is None else tr_options))
        if jac != "analytic":
            kwargs["jac_sparsity"] = problem.sparsity()
    initial_cost = 0.5 * float(np.sum(problem.fun(p) ** 2))
    stages = []
    with threadpool_limits(1):
        for k_stage in schedule:
            problem.wc = np.sqrt(k_stage) / sigma_ref
            start = time.perf_counter()
            res = scipy.optimize.least_squares(problem.fun, p, jac=jac_fun, **kwargs)
            stages.append({"k": k_stage, "time_s": time.perf_counter() - start, "nfev": int(res.nfev),
                           "njev": int(res.njev) if res.njev is not None else 0, "cost": float(res.cost),
                           "status": int(res.status)})
            p = res.x
    A, Xn = problem.split(p)
    image_cost = 0.5 * float(np.sum(problem.image_residuals(p) ** 2))
    return {
        "time_s": sum(st["time_s"] for st in stages), "nfev": sum(st["nfev"] for st in stages),
        "njev": sum(st["njev"] for st in stages),
        "A": A.copy(), "A_mm": denormalise_dlt(A, c0, Xbar, s), "X": Xn * s + Xbar,
        "cost": float(res.cost), "image_cost": image_cost, "initial_cost": initial_cost,
        "constraint_rms": float(np.sqrt(np.mean(problem.constraints(A) ** 2))),
        "status": int(res.status), "message": res.message, "Xbar": Xbar, "s": s,
        "datum": list(zip(datum_p.tolist(), datum_a.tolist())), "stages": stages,
    }


# ---------------------------------------------------------------------------------------------
# scenes, start values, comparison


def similarity_transform(X, Y):
    """Least-squares similarity (scale, R, t) with ``Y ~ scale * X @ R.T + t`` (Umeyama)."""
    X, Y = np.asarray(X, float), np.asarray(Y, float)
    mx, my = X.mean(0), Y.mean(0)
    Xc, Yc = X - mx, Y - my
    U, S, Vt = np.linalg.svd(Yc.T @ Xc)
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    R = U @ D @ Vt
    scale = float(np.trace(np.diag(S) @ D) / np.sum(Xc ** 2))
    return scale, R, my - scale * mx @ R.T


def aligned_difference(X, Y):
    """``Y - similarity(X)`` after the least-squares similarity transform of X onto Y, (n, 3)."""
    scale, R, t = similarity_transform(X, Y)
    return Y - (scale * X @ R.T + t)


def survey_arrays(survey, min_points_per_station=6) -> dict:
    """The arrays of the data convention (truth for C, T, X) from a :class:`pipeline.simulate.Survey`.

    Keeps a well-posed block: points seen from at least two camera sites (the exposures of one site
    share their centre, so rays from a single site do not fix a point's depth) on stations with at least
    ``min_points_per_station`` kept points (a station seeing only a few points shared with a single other
    station leaves its pose and those points' depths undetermined), pruned alternately until stable.
    Stations left without points are dropped too; ``stations`` and ``points`` name those kept, in the
    order of the arrays.
    """
    st = survey.true_stations
    obs = survey.observations.merge(st[["station", "site"]], on="station", how="left")
    while True:
        sites = obs.groupby("point")["site"].nunique()
        obs2 = obs[obs["point"].map(sites).to_numpy() >= 2]
        per_station = obs2.groupby("station").size()
        obs2 = obs2[obs2["station"].map(per_station).to_numpy() >= min_points_per_station]
        if len(obs2) == len(obs):
            break
        obs = obs2
    pts = survey.true_points[survey.true_points["point"].isin(obs["point"].unique())].reset_index(drop=True)
    st = st[st["station"].isin(obs["station"].unique())].reset_index(drop=True)
    station_codes = {name: i for i, name in enumerate(st["station"])}
    point_codes = {name: i for i, name in enumerate(pts["point"])}
    T = np.stack([st[[f"r{i}{j}" for j in (1, 2, 3)]].to_numpy(float) for i in (1, 2, 3)], axis=1)
    sigma_mm = survey.spec.apriori_sigma * (1.0 if survey.spec.camera.units == "mm"
                                            else survey.spec.camera.pixel_size)
    return {
        "xy": obs[["x", "y"]].to_numpy(float),
        "sigma": np.full(len(obs), float(sigma_mm)),
        "station_index": obs["station"].map(station_codes).to_numpy(np.int64),
        "point_index": obs["point"].map(point_codes).to_numpy(np.int64),
        "c": st["c"].to_numpy(float), "xp": st["xp"].to_numpy(float), "yp": st["yp"].to_numpy(float),
        "C": st[["Xc", "Yc", "Zc"]].to_numpy(float), "T": T,
        "X": pts[["X", "Y", "Z"]].to_numpy(float), "stations": st["station"].to_numpy(),
        "points": pts["point"].to_numpy(),
    }


def _rotation(axis_angle):
    theta = np.linalg.norm(axis_angle)
    if theta == 0:
        return np.eye(3)
    k = axis_angle / theta
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * K @ K


def perturbed_start(C, T, X, rng, centre_sigma=0.2, angle_sigma_deg=0.1, point_sigma=0.05):
    """Start values: truth plus normal noise (m on centres and points, degrees about random axes)."""
    C0 = C + rng.normal(0.0, centre_sigma, C.shape)
    # T rows are image axes in object coordinates: T R^T turns the camera by R in the object frame
    T0 = np.stack([t @ _rotation(np.radians(rng.normal(0.0, angle_sigma_deg, 3))).T for t in T])
    X0 = X + rng.normal(0.0, point_sigma, X.shape)
    return C0, T0, X0


def redundancy(n_obs, m, n):
    """Redundancy of the free network with fixed interior: ``2 n_obs - (6 m + 3 n - 7)``."""
    return 2 * n_obs - (6 * m + 3 * n - 7)


K_SCHEDULE = (1e2, 1e4, 1e6, 1e8)


def _print_ceres(label, res, r):
    sigma0 = np.sqrt(2 * res["final_cost"] / r)
    print(f"{label} (pycolmap {res['pycolmap_version']}, Ceres {res['ceres_version']}, "
          f"{res['linear_solver']}, {res['num_threads']} thread(s)): {res['time_s']:.2f} s "
          f"(solve() {res['solve_time_s']:.2f} s, Ceres total {res['ceres_time_s']:.2f} s; building the "
          f"reconstruction {res['build_time_s']:.2f} s more), {res['iterations']} iterations "
          f"({res['successful_steps']} successful), cost {res['initial_cost']:.6g} -> {res['final_cost']:.10g}, "
          f"sigma0 {sigma0:.4f}; {res['termination']}: {res['message']}", flush=True)


def _print_scipy(label, res, r, reference=None):
    sigma0 = np.sqrt(2 * res["image_cost"] / r)
    gap = "" if reference is None else f", image cost / Ceres cost - 1 = {res['image_cost'] / reference - 1:.2e}"
    print(f"{label}: {res['time_s']:.2f} s, nfev {res['nfev']}, njev {res['njev']}, cost "
          f"{res['initial_cost']:.6g} -> {res['cost']:.10g} (image {res['image_cost']:.10g}, constraint RMS "
          f"{res['constraint_rms']:.2e}{gap}), sigma0 {sigma0:.4f}; status {res['status']}: {res['message']}",
          flush=True)
    if len(res["stages"]) > 1:
        for st in res["stages"]:
            print(f"    k = {st['k']:.0e}: {st['time_s']:.2f} s, nfev {st['nfev']}, njev {st['njev']}, "
                  f"cost {st['cost']:.10g}, status {st['status']}", flush=True)


def compare_at_size(n_points=100_000, noise_sigma=0.0026, seed=11, start_seed=5,
                    linear_solvers=("DENSE_SCHUR", "SPARSE_SCHUR"), run_ceres=True, run_scipy=True,
                    plain_max_nfev=50) -> dict:
    """Both baselines on the benchmark network of ``bench.scenes.ring_network(n_points)`` (64 stations).

    The camera's distortion is removed (the baselines have no distortion terms); interior orientation
    is the true one, held fixed; image noise ``noise_sigma`` mm, also the a-priori sigma; points seen
    from a single site are dropped (:func:`survey_arrays`).  Start values: truth perturbed by
    :func:`perturbed_start` (0.2 m on centres, 0.1 deg on rotations, 0.05 m on points), the same for
    both baselines.  Runs :func:`ceres_bundle` with each of ``linear_solvers``, :func:`scipy_dlt`
    (analytic Jacobian) with penalty continuation ``K_SCHEDULE`` to convergence, and, if
    ``plain_max_nfev``, the plain k = 1e8 run capped at that many evaluations (it would need thousands).
    Prints and returns the figures.
    """
    from pipeline import simulate

    from .scenes import ring_network

    spec = ring_network(n_points, seed=seed)
    spec = dataclasses.replace(spec, camera=dataclasses.replace(spec.camera, distortion={}),
                               noise_sigma=noise_sigma, apriori_sigma=noise_sigma)
    t0 = time.perf_counter()
    survey = simulate.simulate(spec)
    d = survey_arrays(survey)
    m, n, n_obs = len(d["C"]), len(d["X"]), len(d["xy"])
    r = redundancy(n_obs, m, n)
    print(f"ring_network({n_points}): {m} stations, {n} of {len(survey.true_points)} points kept (seen from 2+ "
          f"sites), {n_obs} observations ({n_obs / n:.2f} rays per point), redundancy {r}; simulated in "
          f"{time.perf_counter() - t0:.1f} s", flush=True)
    C0, T0, X0 = perturbed_start(d["C"], d["T"], d["X"], np.random.default_rng(start_seed))
    obs = (d["xy"], d["sigma"], d["station_index"], d["point_index"], d["c"], d["xp"], d["yp"])
    out = {"n_stations": m, "n_points": n, "n_obs": n_obs, "redundancy": r}
    reference = None
    if run_ceres:
        for solver in linear_solvers:
            t0 = time.perf_counter()
            res = ceres_bundle(*obs, C0, T0, X0, linear_solver=solver)
            res["build_time_s"] = time.perf_counter() - t0 - res["time_s"]
            _print_ceres("ceres_bundle", res, r)
            out[f"ceres_{solver}"] = res
            reference = res["final_cost"] if reference is None else min(reference, res["final_cost"])
    if run_scipy:
        Xbar, s = normalisation(X0)
        c0 = float(np.median(d["c"]))
        A0 = normalise_dlt(dlt_from_pose(T0, C0, d["c"], d["xp"], d["yp"]), c0, Xbar, s)
        res = scipy_dlt(*obs, A0, X0, c0, jac="analytic", k_schedule=K_SCHEDULE)
        _print_scipy(f"scipy_dlt (analytic, trf/lsmr, ftol=xtol=gtol=1e-10, k schedule {K_SCHEDULE})",
                     res, r, reference)
        out["scipy"] = res
        if plain_max_nfev:
            res = scipy_dlt(*obs, A0, X0, c0, jac="analytic", max_nfev=plain_max_nfev)
            _print_scipy(f"scipy_dlt (analytic, trf/lsmr, k = 1e8 from the start, max_nfev {plain_max_nfev})",
                         res, r, reference)
            out["scipy_plain"] = res
    if run_ceres and run_scipy:
        ceres_X = out[f"ceres_{linear_solvers[0]}"]["X"]
        diff = aligned_difference(out["scipy"]["X"], ceres_X)
        rms = float(np.sqrt(np.mean(np.sum(diff ** 2, axis=1))))
        truth = aligned_difference(ceres_X, d["X"])
        print(f"points, scipy_dlt vs Ceres after a similarity transform: RMS {rms * 1e3:.5f} mm, max "
              f"{np.max(np.linalg.norm(diff, axis=1)) * 1e3:.5f} mm (Ceres vs truth: RMS "
              f"{np.sqrt(np.mean(np.sum(truth ** 2, axis=1))) * 1e3:.3f} mm)", flush=True)
        out["point_rms_m"] = rms
    return out


def main(argv=None):
    import argparse

    parser = argparse.ArgumentParser(prog="python -m bench.baselines", description=compare_at_size.__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("sizes", nargs="*", type=int, default=[20_000], help="target counts (default 20000)")
    parser.add_argument("--plain-max-nfev", type=int, default=50,
                        help="cap of the plain k = 1e8 scipy run (0: skip it; default 50)")
    args = parser.parse_args(argv)
    for size in args.sizes:
        compare_at_size(size, plain_max_nfev=args.plain_max_nfev)


if __name__ == "__main__":
    main()
