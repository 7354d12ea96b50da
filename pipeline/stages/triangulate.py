"""Stage 2, triangulate: the DLT block adjustment of section 2 (the paper's PROIECT5).

Unknowns: the eleven projective parameters of eq. 2.2 per station and X, Y, Z
per target.  Observation equations 2.6; the five constraints 2.4 per station as
pseudo-observations of weight k (eq. 2.7, 2.10) holding the nominal interior
orientation; normal equations 2.11 reduced to the 11m x 11m station system
2.12 and back-substituted point by point (:mod:`pipeline.normals`).

Scaling for conditioning (:mod:`pipeline.dlt`): image coordinates are divided
by the nominal principal distance, object coordinates centred on their
centroid and divided by their RMS spread, and the reduced normal matrix is
scaled by its diagonal before the Cholesky factorisation.

Initial values come from the images alone (:mod:`pipeline.orientation`).
Datum, convergence, precision and blunder rounds: :mod:`pipeline.adjust`.

Reads ``<build>/import/``; writes ``<build>/triangulate/``: points.parquet,
stations.parquet, station_covariance.parquet, residuals.parquet, summary.json.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import threadpoolctl

from ..core import gauss_newton as adjust

from ..core import dlt

from ..core import geometry

from ..core import normals

from ..core import orientation
from ..errors import PipelineError
from ..progress import progress
from ..io.tables import StageOutputs, provenance, read_json, read_parquet, read_provenance

log = logging.getLogger("pipeline.triangulate")

STAGE = "triangulate"

# RANSAC tolerances of the orientation, in units of 5 image sigmas: the first for a calibrated camera, the
# next when that fails (unmodelled distortion of tens of sigmas at the image edge)
ORIENTATION_TOLERANCES = (1.0, 30.0)


@dataclass
class Block:
    """Observations and settings of one block, indexed; what an adjustment stage starts from."""

    obs: pd.DataFrame  # import observations + station_index, point_index
    station_ids: np.ndarray
    point_ids: np.ndarray
    interior: pd.DataFrame  # per station: c, xp, yp (mm), camera
    distances: pd.DataFrame
    control: pd.DataFrame
    config: dict


def load_block(tables: dict) -> Block:
    """Index the import tables: stations in import order, points in order of first appearance."""
    obs = tables["observations"].reset_index(drop=True)
    stations = tables["stations"]
    cameras = tables["cameras"].set_index("camera")
    station_ids = stations["station"].to_numpy()
    point_ids = pd.unique(obs["point"])
    obs = obs.assign(station_index=pd.Categorical(obs["station"], categories=station_ids).codes.astype(np.int64),
                     point_index=pd.Categorical(obs["point"], categories=point_ids).codes.astype(np.int64))
    if np.any(np.diff(obs["station_index"].to_numpy()) < 0):
        obs = obs.sort_values("station_index", kind="stable").reset_index(drop=True)
    cam = cameras.loc[stations["camera"]]
    interior = pd.DataFrame({"station": station_ids, "camera": stations["camera"].to_numpy(),
                             "c": cam["principal_distance"].to_numpy(), "xp": cam["xp"].to_numpy(),
                             "yp": cam["yp"].to_numpy()})
    return Block(obs=obs, station_ids=station_ids, point_ids=np.asarray(point_ids), interior=interior,
                 distances=tables["distances"], control=tables["control"], config=tables["config"])


def approximate(block: Block) -> tuple[np.ndarray, np.ndarray, dict]:
    """Initial DLT parameters (mm / m) and points from the images, scaled or placed in the control frame."""
    sigma_n = float(np.median(block.obs["sigma_x"].to_numpy() / block.interior["c"].to_numpy()[
        block.obs["station_index"].to_numpy()]))
    init = None
    for widen in ORIENTATION_TOLERANCES:
        # a camera whose nominal interior orientation and (zero) distortion are far from the truth puts
        # the edge of the image tens of sigmas off: orientation then needs a wider tolerance (the
        # adjustment, not the approximations, decides what fits)
        try:
            init = orientation.initial_values(block.obs, block.station_ids, block.point_ids, block.interior,
                                              threshold_px=max(5 * sigma_n * widen, 1e-6))
            break
        except PipelineError as exc:
            if widen == ORIENTATION_TOLERANCES[-1]:
                raise
            wider = ORIENTATION_TOLERANCES[ORIENTATION_TOLERANCES.index(widen) + 1]
            log.warning("orientation with a tolerance of %g sigma failed (%s); trying %g sigma (lens not "
                        "calibrated?)", 5 * widen, exc, 5 * wider)
    R, C, X = init.R, init.C, init.X
    info = {"initial_pair": [str(block.station_ids[i]) for i in init.pair], "scale": "arbitrary",
            "points_not_intersectable": int((~init.known).sum()),
            "points_not_intersectable_first": [str(p) for p in block.point_ids[~init.known][:20]]}
    X = np.where(init.known[:, None], X, np.nan)
    index = {p: i for i, p in enumerate(block.point_ids)}
    if len(block.control) >= 3:
        ci = np.array([index[p] for p in block.control["point"]])
        ok = init.known[ci]
        s, Rt, t = adjust.similarity(X[ci[ok]], block.control[["X", "Y", "Z"]].to_numpy()[ok], with_scale=True)
        X = s * X @ Rt.T + t
        C = s * C @ Rt.T + t
        R = R @ Rt.T
        info["scale"] = "control"
    elif len(block.distances):
        ia = np.array([index[p] for p in block.distances["from"]])
        ib = np.array([index[p] for p in block.distances["to"]])
        ratio = block.distances["distance"].to_numpy() / np.linalg.norm(X[ia] - X[ib], axis=1)
        s = float(np.median(ratio[np.isfinite(ratio)])) if np.isfinite(ratio).any() else 1.0
        X, C = X * s, C * s
        info["scale"] = "distances"
    if info["scale"] != "control":
        # origin at the points' centroid: the DLT divides by D Xc + E Yc + F Zc (eq. 2.3),
        # which vanishes when the origin is at a projection centre
        shift = np.nanmean(X, axis=0)
        X, C = X - shift, C - shift
    T = orientation.rotation_T(R)
    a = np.stack([geometry.dlt_from_physical(T[i], C[i], *block.interior.loc[i, ["c", "xp", "yp"]])
                  for i in range(len(C))])
    return a, X, info


def datum_of(block: Block) -> adjust.Datum:
    """Control datum with three or more non-collinear control points, else a free network."""
    n = len(block.control)
    if n == 0:
        return adjust.Datum(kind="free", fix_scale=len(block.distances) == 0)
    P = block.control[["X", "Y", "Z"]].to_numpy()
    spread = np.linalg.svd(P - P.mean(0), compute_uv=False) if n >= 3 else np.zeros(3)
    if n < 3 or spread[1] < 1e-6 * max(spread[0], 1e-300):
        raise PipelineError(f"{n} control point(s) cannot define the datum (at least 3, not on one line, are "
                            "needed); remove control.csv for a free network", file="control.csv")
    return adjust.Datum(kind="control", fix_scale=False)


def build_model(block: Block, norm: dlt.Normalisation, which, keep: np.ndarray, point_map: np.ndarray):
    """The DLT model of the kept observations, in normalised units."""
    obs = block.obs
    c0 = norm.c0
    xy = obs[["x", "y"]].to_numpy()[keep] / c0
    L = dlt.whitening(obs["sigma_x"].to_numpy()[keep] / c0, obs["sigma_y"].to_numpy()[keep] / c0,
                      obs["rho_xy"].to_numpy()[keep])
    interior = block.interior[["c", "xp", "yp"]].to_numpy() / c0
    k = float(block.config["adjustment"]["constraint_weight"])
    sigma_ref = float(np.median(obs["sigma_x"].to_numpy() / c0))
    index = {p: i for i, p in enumerate(block.point_ids)}
    control = None
    if len(block.control):
        ci = point_map[[index[p] for p in block.control["point"]]]
        Xc = norm.points_to_normal(block.control[["X", "Y", "Z"]].to_numpy())
        sig = block.control[["sigma_X", "sigma_Y", "sigma_Z"]].to_numpy() / norm.scale
        Lc = np.zeros((len(ci), 3, 3))
        Lc[:, [0, 1, 2], [0, 1, 2]] = 1.0 / sig
        ok = ci >= 0
        control = (ci[ok], Xc[ok], Lc[ok])
    distances = None
    if len(block.distances):
        ia = point_map[[index[p] for p in block.distances["from"]]]
        ib = point_map[[index[p] for p in block.distances["to"]]]
        ok = (ia >= 0) & (ib >= 0)
        distances = (ia[ok], ib[ok], block.distances["distance"].to_numpy()[ok] / norm.scale,
                     block.distances["sigma"].to_numpy()[ok] / norm.scale)
    return dlt.DLTModel(xy, L, interior, sigma_ref / np.sqrt(k), which, control, distances)


def adjust_block(block: Block, a_mm: np.ndarray, X_m: np.ndarray, make_model=None, extra=None,
                 quadratic_stop=True):
    """Adjust the block with rounds of blunder rejection; returns the solution and bookkeeping.

    ``make_model(block, norm, keep, point_map)`` builds the model of the kept
    observations (default: the DLT of section 2, :func:`build_model` with F1..F5);
    ``extra`` starts its global parameters (the calibrate stage's distortion).
    """
    if make_model is None:
        def make_model(block, norm, keep, point_map):
            return build_model(block, norm, (0, 1, 2, 3, 4), keep, point_map)
    extra = np.zeros(0) if extra is None else np.asarray(extra, float)
    settings = block.config["adjustment"]
    options = adjust.Options(max_iterations=int(settings["max_iterations"]), alpha=float(settings["alpha"]),
                             quadratic_stop=quadratic_stop)
    c0 = float(np.median(block.interior["c"]))
    intersected = np.all(np.isfinite(X_m), axis=1)
    norm = dlt.Normalisation.from_points(X_m[intersected], c0)
    a = norm.dlt_to_normal(a_mm)
    X = norm.points_to_normal(X_m)
    X_ref = X.copy()
    datum = datum_of(block)
    n_obs = len(block.obs)
    s_idx = block.obs["station_index"].to_numpy()
    p_idx = block.obs["point_index"].to_numpy()
    active = intersected[p_idx].copy()  # points that could not be intersected stay out
    rejected_round = np.zeros(n_obs, np.int64)
    control_points = set(block.control["point"])
    is_control = np.isin(block.point_ids, list(control_points))
    critical = adjust.critical_value(options.alpha)
    rounds = []
    readmitted = 0
    exhausted = False
    for rnd in progress(range(1, options.max_rounds + 2), "blunder rounds"):
        used_points = np.unique(p_idx[active])
        point_map = np.full(len(block.point_ids), -1, np.int64)
        point_map[used_points] = np.arange(len(used_points))
        model = make_model(block, norm, active, point_map)
        reduced = np.unique(np.concatenate(model.distances[:2])) if model.distances is not None else \
            np.zeros(0, int)
        topo = normals.Topology(s_idx[active], point_map[p_idx[active]], len(block.station_ids),
                                len(used_points), p=model.p, g=model.g, reduced_points=reduced)
        if datum.kind == "free":
            # a distance whose end point was rejected no longer gives the scale
            scaled = model.distances is not None and len(model.distances[0]) > 0
            if len(block.distances) and not scaled:
                log.warning("no distance has both end points left in the block: the scale is arbitrary")
            datum = adjust.choose_minimal_datum(X[used_points], np.arange(len(used_points)), not scaled)
        sol = adjust.adjust(model, a, X[used_points], extra, topo, datum, options)
        a, extra = sol.params, sol.extra
        X[used_points] = sol.X
        adjust.precision(sol)  # the point covariances too: the round that rejects nothing is the final one
        T, robust_sigma0, testable = adjust.test_statistics(sol)
        rounds.append({"round": rnd, "observations": int(active.sum()), "sigma0": sol.sigma0,
                       "robust_sigma0": robust_sigma0, "iterations": len(sol.iterations)})
        log.info("round %d: %d observations, sigma0 %.3f (robust %.3f), %d iterations", rnd, int(active.sum()),
                 sol.sigma0, robust_sigma0, len(sol.iterations))
        if not settings["reject_blunders"]:
            break
        if rnd > options.max_rounds:
            exhausted = True
            log.warning("blunder rejection stopped after %d rounds with observations still failing the test: "
                        "a systematic error (the model, the control or the sigmas) rather than blunders?",
                        options.max_rounds)
            break
        stat = T / robust_sigma0 ** 2
        worst = _worst_per_point(stat, topo.point, topo.n_points)
        # the largest errors first: a gross error swamps the residuals of its neighbours, so
        # each round rejects (per point, the worst) down to 1/25 of the round's largest statistic
        level = max(critical, stat.max() / 25.0)
        flag = worst & (stat > level)
        if not flag.any():
            # converged: give back every rejected observation the final block accepts
            back = _readmit(block, sol, model, norm, active, rejected_round, point_map, robust_sigma0, critical)
            if not back.any() or readmitted >= 2:
                break
            active |= back
            rejected_round[back] = 0
            readmitted += 1
            continue
        idx = np.flatnonzero(active)[flag]
        active[idx] = False
        rejected_round[idx] = rnd
        centres = np.stack([geometry.physical_from_dlt(row)["centre"] for row in a])
        active = _drop_unintersectable(active, s_idx, p_idx, is_control, rejected_round, rnd, centres, X)
        _check_stations(block, active, s_idx)
    # the loop always ends on an adjustment of the active observations, with its precision and test
    sol.stat = T
    sol.robust_sigma0 = robust_sigma0
    if datum.kind == "free":
        sol = adjust.inner_constraint_datum(sol, model, X_ref[used_points], with_scale=datum.fix_scale)
    return {"solution": sol, "norm": norm, "active": active, "rejected_round": rejected_round,
            "used_points": used_points, "rounds": rounds, "datum": datum, "model": model,
            "critical": critical, "rounds_exhausted": exhausted}


def _readmit(block, sol, model, norm, active, rejected_round, point_map, sigma0, critical):
    """Rejected observations whose residual at the final solution passes the test again.

    The statistic of an observation outside the adjustment is its whitened
    residual against its prediction (``v^T (I + h)^-1 v`` with ``h`` ignored: the
    image sigma dominates), scaled by the robust sigma0.
    """
    out = np.flatnonzero(~active & (rejected_round > 0))
    back = np.zeros(len(active), bool)
    if not len(out):
        return back
    obs = block.obs.iloc[out]
    pj = point_map[obs["point_index"].to_numpy()]
    have = pj >= 0
    if not have.any():
        return back
    v = model.image_residuals(sol.params, sol.extra, obs["station_index"].to_numpy()[have], sol.X[pj[have]],
                              obs[["x", "y"]].to_numpy()[have] / norm.c0)
    L = dlt.whitening(obs["sigma_x"].to_numpy()[have] / norm.c0, obs["sigma_y"].to_numpy()[have] / norm.c0,
                      obs["rho_xy"].to_numpy()[have])
    T = np.sum(np.einsum("nij,nj->ni", L, v) ** 2, axis=1) / sigma0 ** 2
    back[out[have][T < critical]] = True
    return back


def _worst_per_point(stat, point, n_points):
    """True for the observation with the largest statistic of its point."""
    order = np.lexsort((-stat, point))
    first = np.r_[True, point[order][1:] != point[order][:-1]]
    worst = np.zeros(len(stat), bool)
    worst[order[first]] = True
    return worst


def ray_spread(X, centres, s_idx, p_idx, n_points):
    """Per point, the largest angle (rad) between one of its rays and their mean direction; 0 for a
    point without coordinates. Rays meeting at less than ``orientation.MIN_RAY_ANGLE`` (twice this
    spread) do not intersect."""
    d = X[p_idx] - centres[s_idx]
    d = np.nan_to_num(d / np.linalg.norm(d, axis=1, keepdims=True))
    mean = np.zeros((n_points, 3))
    np.add.at(mean, p_idx, d)
    mean /= np.maximum(np.linalg.norm(mean, axis=1, keepdims=True), 1e-300)
    spread = np.zeros(n_points)
    np.maximum.at(spread, p_idx, np.arccos(np.clip(np.einsum("ni,ni->n", d, mean[p_idx]), -1, 1)))
    return spread


def _drop_unintersectable(active, s_idx, p_idx, is_control, rejected_round, rnd, centres, X):
    """A non-control point left with fewer than two rays, or rays that meet at less than
    ``orientation.MIN_RAY_ANGLE``, cannot be intersected: reject it whole."""
    rays = np.bincount(p_idx[active], minlength=len(is_control))
    spread = ray_spread(X, centres, s_idx[active], p_idx[active], len(is_control))
    lonely = ((rays < 2) | (spread < orientation.MIN_RAY_ANGLE / 2)) & ~is_control
    hit = active & lonely[p_idx]
    rejected_round[hit] = rnd
    active = active & ~hit
    return active


def _check_stations(block, active, s_idx):
    counts = np.bincount(s_idx[active], minlength=len(block.station_ids))
    weak = np.flatnonzero(counts < 6)
    if len(weak):
        s = block.station_ids[weak[0]]
        raise PipelineError(f"station '{s}' keeps only {counts[weak[0]]} point(s) after blunder rejection; at "
                            "least 6 are needed to orient it", file="observations.csv", column="station", value=s)


def station_table(a_mm: np.ndarray, station_ids, block: Block) -> pd.DataFrame:
    """Contract columns: a1..a11, the projection centre and T (eq. 3.12), c, xp, yp (eq. 3.10, 3.11)."""
    rows = []
    for sid, a in zip(station_ids, a_mm):
        phys = geometry.physical_from_dlt(a)
        T = phys["T"]
        az, el, sw = geometry.terrestrial_angles(T)
        row = {"station": sid}
        row |= {f"a{i + 1}": a[i] for i in range(11)}
        row |= {"Xc": phys["centre"][0], "Yc": phys["centre"][1], "Zc": phys["centre"][2]}
        row |= {f"r{i + 1}{j + 1}": T[i, j] for i in range(3) for j in range(3)}
        row |= {"c": phys["c"], "xp": phys["xp"], "yp": phys["yp"], "cy": phys["cy"],
                "azimuth_deg": np.degrees(az), "elevation_deg": np.degrees(el), "swing_deg": np.degrees(sw)}
        rows.append(row)
    table = pd.DataFrame(rows)
    table.insert(1, "camera", block.interior["camera"].to_numpy())
    return table


def dlt_covariance_mm(C_norm: np.ndarray, a_norm: np.ndarray, norm: dlt.Normalisation) -> np.ndarray:
    """(m, 11, 11) covariance of the DLT parameters in mm / m units (the Jacobian of the unit change)."""
    m = len(a_norm)
    out = np.empty((m, 11, 11))
    eps = 1e-7
    for s in range(m):
        J = np.empty((11, 11))
        for i in range(11):
            ap = a_norm[s:s + 1].copy()
            am = ap.copy()
            step = eps * max(1.0, abs(ap[0, i]))
            ap[0, i] += step
            am[0, i] -= step
            J[:, i] = (norm.dlt_from_normal(ap)[0] - norm.dlt_from_normal(am)[0]) / (2 * step)
        out[s] = J @ C_norm[11 * s:11 * s + 11, 11 * s:11 * s + 11] @ J.T
    return out


def outputs(block: Block, result: dict, extra_summary: dict) -> dict:
    """The stage's tables (contract columns first) from an adjusted block."""
    sol, norm = result["solution"], result["norm"]
    used = result["used_points"]
    active = result["active"]
    s0 = sol.sigma0
    X = norm.points_from_normal(sol.X)
    cov = sol.point_cov * norm.scale ** 2
    n_rays = np.bincount(block.obs["point_index"].to_numpy()[active], minlength=len(block.point_ids))[used]
    points = pd.DataFrame({"point": block.point_ids[used], "X": X[:, 0], "Y": X[:, 1], "Z": X[:, 2],
                           "cov_XX": cov[:, 0, 0], "cov_XY": cov[:, 0, 1], "cov_XZ": cov[:, 0, 2],
                           "cov_YY": cov[:, 1, 1], "cov_YZ": cov[:, 1, 2], "cov_ZZ": cov[:, 2, 2],
                           "n_rays": n_rays})
    points["sigma_X"] = np.sqrt(points["cov_XX"])
    points["sigma_Y"] = np.sqrt(points["cov_YY"])
    points["sigma_Z"] = np.sqrt(points["cov_ZZ"])
    a_mm = norm.dlt_from_normal(sol.params)
    stations = station_table(a_mm, block.station_ids, block)
    Cs = dlt_covariance_mm(sol.C_reduced * s0 ** 2, sol.params, norm)
    names = [f"a{i + 1}" for i in range(11)]
    cov_rows = [{"station": sid, "parameter": names[i]} | {n: Cs[k, i, j] for j, n in enumerate(names)}
                for k, sid in enumerate(block.station_ids) for i in range(11)]
    station_cov = pd.DataFrame(cov_rows)
    stations = stations.join(pd.DataFrame(np.sqrt(np.diagonal(Cs, axis1=1, axis2=2)),
                                          columns=[f"sigma_{n}" for n in names]))

    # residuals of every observation at the final parameters, rejected ones included
    obs = block.obs
    point_map = np.full(len(block.point_ids), -1, np.int64)
    point_map[used] = np.arange(len(used))
    pj = point_map[obs["point_index"].to_numpy()]
    have = pj >= 0
    v = np.full((len(obs), 2), np.nan)
    v[have] = result["model"].image_residuals(sol.params, sol.extra, obs["station_index"].to_numpy()[have],
                                              sol.X[pj[have]], obs[["x", "y"]].to_numpy()[have] / norm.c0) * norm.c0
    w = np.full(len(obs), np.nan)
    w[active] = np.sqrt(np.maximum(sol.stat, 0.0)) / sol.robust_sigma0
    L = dlt.whitening(obs["sigma_x"].to_numpy(), obs["sigma_y"].to_numpy(), obs["rho_xy"].to_numpy())
    white = np.einsum("nij,nj->ni", L, v)
    out = ~active & have
    w[out] = np.linalg.norm(white[out], axis=1) / sol.robust_sigma0
    redundancy_number = np.full(len(obs), np.nan)
    redundancy_number[active] = 1.0 - 0.5 * np.trace(sol.leverage, axis1=1, axis2=2)
    residuals = pd.DataFrame({"station": obs["station"], "point": obs["point"], "vx": v[:, 0], "vy": v[:, 1],
                              "w": w, "outlier": ~active, "rejected_in_round": result["rejected_round"],
                              "redundancy_number": redundancy_number, "sigma_x": obs["sigma_x"],
                              "sigma_y": obs["sigma_y"], "line": obs["line"]})
    rms = float(np.sqrt(np.mean(v[active] ** 2)) * 1e3)
    datum = result["datum"]
    model = result["model"]
    n_dist = 0 if model.distances is None else len(model.distances[0])
    if datum.kind == "control":
        datum_text = f"control: {len(block.control)} points as weighted observations (eq. 3.3)"
    else:
        datum_text = (f"free network: inner constraints over {len(used)} object points"
                      + (f"; scale from {n_dist} distance(s)" if n_dist else "; scale arbitrary (no distances)"))
    f, _ = dlt.constraints(sol.params, model.station_interior(sol.extra), model.hard)
    lost = [str(p) for p in block.point_ids[np.setdiff1d(np.arange(len(block.point_ids)), used)]]
    summary = {
        "sigma0": s0,
        "iterations": len(sol.iterations),
        "redundancy": int(sol.redundancy),
        "rms_residual_um": rms,
        "datum": datum_text,
        "datum_kind": datum.kind,
        "observations": int(len(obs)),
        "observations_used": int(active.sum()),
        "observations_rejected": int((~active).sum()),
        "points": int(len(used)),
        "points_rejected": lost,
        "stations": int(len(block.station_ids)),
        "constraint_weight_k": float(block.config["adjustment"]["constraint_weight"]),
        "constraints": [f"F{i + 1}" for i in model.hard],
        "max_constraint_violation": float(np.abs(f).max()),
        "convergence": "largest point correction below 1e-8 of the object's RMS spread (or a full step below "
                       "1e-4, after which the next is of the order of 1e-8) and the weighted sum of squares "
                       "steady to 1e-10",
        "iteration_history": [{"iteration": i.number, "sum_squares": i.sum_squares,
                               "max_point_correction_m": i.max_point_correction * norm.scale, "step": i.step}
                              for i in sol.iterations],
        "blunder_test": {"statistic": "T = v' R^-1 v / sigma0_robust^2, chi-square 2 dof per image point",
                         "alpha": float(block.config["adjustment"]["alpha"]), "critical_value": result["critical"],
                         "rounds": result["rounds"],
                         "converged": not result["rounds_exhausted"]},
        "point_sigma_mean_mm": float(np.sqrt((cov[:, 0, 0] + cov[:, 1, 1] + cov[:, 2, 2]) / 3).mean() * 1e3),
        "point_sigma_max_mm": float(np.sqrt((cov[:, 0, 0] + cov[:, 1, 1] + cov[:, 2, 2]) / 3).max() * 1e3),
    }
    summary |= extra_summary
    for k in ("K1", "K2", "K3", "P1", "P2"):
        summary.setdefault(k, 0.0)
        summary.setdefault(f"sigma_{k}", None)
    return {"points": points, "stations": stations, "station_covariance": station_cov, "residuals": residuals,
            "summary": summary}


def read_import(build_dir: Path) -> dict:
    folder = Path(build_dir) / "import"
    if not (folder / "observations.parquet").is_file():
        raise PipelineError("the import stage has not run (make import)", file=folder / "observations.parquet")
    tables = {name: read_parquet(folder / f"{name}.parquet")
              for name in ("observations", "stations", "cameras", "points", "distances", "control")}
    tables["config"] = read_json(folder / "project.json")
    tables["inputs"] = read_provenance(folder / "observations.parquet")["inputs"]
    return tables


def run(tables: dict) -> dict:
    """Triangulate a block from the import tables; returns the output tables.

    BLAS runs on one thread: the work is many small products, where two busy-waiting
    thread pools on two cores cost far more than they give (PERFORMANCE.md).
    """
    with threadpoolctl.threadpool_limits(1):
        return _run(tables)


def _run(tables: dict) -> dict:
    start = time.perf_counter()
    block = load_block(tables)
    a, X, info = approximate(block)
    t_init = time.perf_counter() - start
    result = adjust_block(block, a, X)
    info |= {"time_initial_values_s": t_init, "time_total_s": time.perf_counter() - start}
    return outputs(block, result, {"initial_values": info})


def write_outputs(build_dir: Path, stage: str, out: dict, inputs: dict):
    """The tables of an adjusted block (this stage's or the calibrate stage's), published together."""
    record = provenance(stage, inputs)
    with StageOutputs(Path(build_dir) / stage, record, last="points.parquet") as files:
        for name in ("stations", "station_covariance", "residuals", "points"):
            files.parquet(f"{name}.parquet", out[name])
        files.json("summary.json", out["summary"] | {"provenance": record})


def main(project_dir: Path, build_dir: Path) -> dict:
    tables = read_import(build_dir)
    out = run(tables)
    write_outputs(build_dir, STAGE, out, tables["inputs"])
    s = out["summary"]
    log.info("triangulate: sigma0 %.3f, %d iterations, RMS residual %.1f um, %d of %d observations rejected, "
             "%s", s["sigma0"], s["iterations"], s["rms_residual_um"], s["observations_rejected"],
             s["observations"], s["datum"])
    return out
