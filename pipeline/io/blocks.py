"""The tables of an adjusted block: from the import's tables to a :class:`pipeline.core.block.Block`, and from
a :class:`pipeline.core.block.BlockResult` to the tables both adjustment stages write
(``points``, ``stations``, ``station_covariance``, ``residuals`` and ``summary.json``; CONTRACT.md).

Units in the tables: object coordinates m, covariances m^2, image residuals and sigmas mm, DLT
parameters in mm plate and m object coordinates (eq. 2.2).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import scipy.special

from ..core import datum, dlt, geometry
from ..core.block import Block, BlockResult, ImageObservations
from ..core.covariance import numeric_jacobian, propagate
from ..core.distortion import TERMS
from ..core.gauss_newton import CONVERGENCE_CRITERION
from ..errors import PipelineError
from .paths import BlockFolder, ImportFolder
from .tables import (COV_INDEX, COV_NAMES, StageOutputs, point_covariance_matrices, provenance, read_json,
                     read_parquet, read_provenance)

DLT_NAMES = [f"a{i + 1}" for i in range(11)]
# a target whose observations all have redundancy above this in every direction is checked by the test: a
# gross error there shows in its residual by at least this part (minimal detectable error 4.1 / sqrt(0.1)
# = 13 sigma at alpha 0.001 and power 0.8)
MIN_REDUNDANCY = 0.1


# outside this range sigma0 says the stated image sigmas are wrong (the sample: 0.98; real surveys 0.8-1.3)
SIGMA0_RANGE = (0.5, 2.0)
WEAK_CENTRE_FACTOR = 10.0  # a projection centre this many times less precise than the median's is weak


def read_import(folder: ImportFolder) -> dict:
    """The import stage's tables (``observations``, ``stations``, ``cameras``, ``points``, ``distances``,
    ``control``), its ``summary`` and the SHA-256 of the project's inputs (``inputs``)."""
    folder.require()
    tables = {name: read_parquet(folder.table(name)) for name in ImportFolder.TABLES}
    tables["inputs"] = read_provenance(folder.observations)["inputs"]
    return tables


def read_block(folder: BlockFolder) -> dict:
    """An adjusted block's ``stations`` and ``points`` tables."""
    folder.require()
    return {"stations": read_parquet(folder.stations), "points": read_parquet(folder.points)}


def load_block(tables: dict, adjustment) -> tuple[Block, pd.DataFrame]:
    """Index the import tables: stations in import order, points in order of first appearance.

    Returns the block and the observation table in the block's (station-major) order, whose
    ``station``, ``point``, ``sigma_x``, ``sigma_y`` and ``line`` the residual table repeats.
    """
    obs = tables["observations"].reset_index(drop=True)
    stations = tables["stations"]
    cameras = tables["cameras"].set_index("camera")
    station_ids = stations["station"].to_numpy()
    point_ids = np.asarray(pd.unique(obs["point"]))
    obs = obs.assign(station_index=pd.Categorical(obs["station"], categories=station_ids).codes.astype(np.int64),
                     point_index=pd.Categorical(obs["point"], categories=point_ids).codes.astype(np.int64))
    if np.any(np.diff(obs["station_index"].to_numpy()) < 0):
        obs = obs.sort_values("station_index", kind="stable").reset_index(drop=True)
    cam = cameras.loc[stations["camera"]]
    index = pd.Index(point_ids)
    control, distances = tables["control"], tables["distances"]
    block = Block(
        station_ids=station_ids, point_ids=point_ids,
        obs=ImageObservations(obs["station_index"].to_numpy(), obs["point_index"].to_numpy(),
                              obs[["x", "y"]].to_numpy(), obs[["sigma_x", "sigma_y"]].to_numpy(),
                              obs["rho_xy"].to_numpy()),
        interior=np.column_stack([cam["principal_distance"].to_numpy(), cam["xp"].to_numpy(), cam["yp"].to_numpy()]),
        station_camera=stations["camera"].to_numpy(),
        control_index=index.get_indexer(control["point"]).astype(np.int64),
        control_X=control[["X", "Y", "Z"]].to_numpy(float),
        control_sigma=control[["sigma_X", "sigma_Y", "sigma_Z"]].to_numpy(float),
        distance_ends=np.column_stack([index.get_indexer(distances["from"]),
                                       index.get_indexer(distances["to"])]).astype(np.int64).reshape(-1, 2),
        distance=distances["distance"].to_numpy(float), distance_sigma=distances["sigma"].to_numpy(float),
        adjustment=adjustment)
    return block, obs


def start_values(block: Block, stations: pd.DataFrame, points: pd.DataFrame,
                 where: str = "triangulate/stations.parquet"):
    """DLT parameters (m, 11) and points (n, 3; NaN where a point has no coordinates) in the block's order,
    from an earlier stage's tables."""
    row = pd.Index(stations["station"]).get_indexer(block.station_ids)
    if (row < 0).any():
        raise PipelineError("station of the import is not in the triangulate stage's output (run make "
                            "triangulate again)", file=where, column="station", value=block.station_ids[row < 0][0])
    a = stations[DLT_NAMES].to_numpy()[row]
    row = pd.Index(points["point"]).get_indexer(block.point_ids)
    have = row >= 0
    X = np.full((len(block.point_ids), 3), np.nan)
    X[have] = points[["X", "Y", "Z"]].to_numpy()[row[have]]
    return a, X


def station_table(a_mm: np.ndarray, block: Block) -> pd.DataFrame:
    """Contract columns: a1..a11, the projection centre and T (eq. 3.12), c, xp, yp (eq. 3.10, 3.11)."""
    rows = []
    for sid, a in zip(block.station_ids, a_mm):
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
    table.insert(1, "camera", block.station_camera)
    return table


def dlt_covariance_mm(C_norm: np.ndarray, a_norm: np.ndarray, norm: dlt.Normalisation) -> np.ndarray:
    """(m, 11, 11) covariance of the DLT parameters in mm / m units (through the Jacobian of the unit change).

    Parameters
    ----------
    C_norm : (11 m, 11 m) or larger covariance of the normalised reduced parameters (stations first)
    a_norm : (m, 11) normalised DLT parameters
    """
    m = len(a_norm)
    out = np.empty((m, 11, 11))
    for s in range(m):
        J = numeric_jacobian(lambda a: norm.dlt_from_normal(a[None, :])[0], a_norm[s])
        out[s] = propagate(J, C_norm[11 * s:11 * s + 11, 11 * s:11 * s + 11])
    return out


def points_table(block: Block, result: BlockResult) -> pd.DataFrame:
    """The adjusted points (contract columns) with their a-posteriori covariances and ray counts."""
    sol, norm, used = result.solution, result.norm, result.used_points
    X = norm.points_from_normal(sol.X)
    cov = sol.point_cov * norm.scale ** 2
    n_rays = np.bincount(block.obs.point_index[result.active], minlength=len(block.point_ids))[used]
    points = pd.DataFrame({"point": block.point_ids[used], "X": X[:, 0], "Y": X[:, 1], "Z": X[:, 2],
                           "cov_XX": cov[:, 0, 0], "cov_XY": cov[:, 0, 1], "cov_XZ": cov[:, 0, 2],
                           "cov_YY": cov[:, 1, 1], "cov_YZ": cov[:, 1, 2], "cov_ZZ": cov[:, 2, 2],
                           "n_rays": n_rays})
    for axis in "XYZ":
        points[f"sigma_{axis}"] = np.sqrt(points[f"cov_{axis}{axis}"])
    if sol.shape_cov is not None:  # the covariance of the block's shape (datum.shape_covariance), for compare
        shape = sol.shape_cov * norm.scale ** 2
        for (i, k), name in zip(COV_INDEX, COV_NAMES):
            points[f"shape_{name}"] = shape[:, i, k]
    # internal reliability: the smallest redundancy of any of the target's observations in any direction
    least = np.ones(len(block.point_ids))
    np.minimum.at(least, block.obs.point_index[result.active], result.test.redundancy_min)
    points["min_redundancy"] = least[used]
    points["checked"] = points["min_redundancy"] >= MIN_REDUNDANCY
    return points


def station_tables(block: Block, result: BlockResult) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The stations (contract columns and sigmas of a1..a11) and their 11x11 covariances, one row per parameter."""
    sol, norm = result.solution, result.norm
    stations = station_table(norm.dlt_from_normal(sol.params), block)
    Cs = dlt_covariance_mm(sol.C_reduced * sol.sigma0 ** 2, sol.params, norm)
    cov_rows = [{"station": sid, "parameter": DLT_NAMES[i]} | {n: Cs[k, i, j] for j, n in enumerate(DLT_NAMES)}
                for k, sid in enumerate(block.station_ids) for i in range(11)]
    stations = stations.join(pd.DataFrame(np.sqrt(np.diagonal(Cs, axis1=1, axis2=2)),
                                          columns=[f"sigma_{n}" for n in DLT_NAMES]))
    J = geometry.centre_jacobian(stations[list(DLT_NAMES)].to_numpy())
    C_centre = np.einsum("sij,sjk,slk->sil", J, Cs, J)
    for i, n in enumerate(("Xc", "Yc", "Zc")):
        stations[f"sigma_{n}"] = np.sqrt(C_centre[:, i, i])
    return stations, pd.DataFrame(cov_rows)


def weak_stations(block: Block, result: BlockResult, stations: pd.DataFrame) -> list[str]:
    """A warning per station whose targets lie nearly on a line (:func:`pipeline.core.geometry.target_spread`)
    or whose projection centre's sigma is beyond :data:`WEAK_CENTRE_FACTOR` times the stations' median
    (then also saying whether its targets lie nearly on a plane): the photograph holds the block weakly."""
    X = np.full((len(block.point_ids), 3), np.nan)
    X[result.used_points] = result.norm.points_from_normal(result.solution.X)
    active = result.active
    line, plane, count = geometry.target_spread(X, block.obs.station_index[active], block.obs.point_index[active],
                                                len(block.station_ids))
    centre_sigma = np.sqrt(np.sum(stations[["sigma_Xc", "sigma_Yc", "sigma_Zc"]].to_numpy() ** 2, axis=1))
    median = float(np.median(centre_sigma))
    out = []
    for k, sid in enumerate(block.station_ids):
        shape = geometry.spread_text(line[k], plane[k])
        # a plane of targets is no weakness by itself (constraints 2.4 make the DLT a camera; a calibration
        # field is planar): it is said when the centre's sigma stands out, or when the targets lie on a line
        if not centre_sigma[k] > WEAK_CENTRE_FACTOR * median and not (shape and "line" in shape):
            continue
        out.append(f"station {sid}: its {count[k]} targets {shape or 'hold its orientation weakly'} (spread ratios "
                   f"{line[k]:.2g}, {plane[k]:.2g}): its projection centre is known to {centre_sigma[k]:.3g} m only "
                   f"(the stations' median {median:.2g} m); add targets spread across the photograph and in depth, "
                   "or leave it out")
    return out


def residuals_table(block: Block, obs: pd.DataFrame, result: BlockResult) -> pd.DataFrame:
    """Residuals of every observation at the final parameters, rejected ones included (mm), with w."""
    sol, norm, active = result.solution, result.norm, result.active
    point_map = np.full(len(block.point_ids), -1, np.int64)
    point_map[result.used_points] = np.arange(len(result.used_points))
    pj = point_map[block.obs.point_index]
    have = pj >= 0
    v = np.full((len(obs), 2), np.nan)
    v[have] = result.model.image_residuals(sol.params, sol.extra, block.obs.station_index[have], sol.X[pj[have]],
                                           block.obs.xy[have] / norm.c0) * norm.c0
    w = np.full(len(obs), np.nan)
    w[active] = result.test.w
    L = dlt.whitening(block.obs.sigma[:, 0], block.obs.sigma[:, 1], block.obs.rho)
    white = np.einsum("nij,nj->ni", L, v)
    out = ~active & have  # against the prediction, scaled by the station's variance factor
    w[out] = np.linalg.norm(white[out], axis=1) / np.sqrt(result.test.factors[block.obs.station_index[out]])
    redundancy_number = np.full(len(obs), np.nan)
    redundancy_number[active] = 1.0 - 0.5 * np.trace(sol.leverage, axis1=1, axis2=2)
    return pd.DataFrame({"station": obs["station"], "point": obs["point"], "vx": v[:, 0], "vy": v[:, 1],
                         "w": w, "outlier": ~active, "rejected_in_round": result.rejected_round,
                         "rejection_reason": pd.Categorical(result.reasons.astype(str)),
                         "redundancy_number": redundancy_number, "sigma_x": obs["sigma_x"],
                         "sigma_y": obs["sigma_y"], "line": obs["line"]})


def distance_check(block: Block, result: BlockResult, alpha: float) -> list[dict]:
    """Every measured distance against the adjusted block: measured, adjusted, residual in its sigmas.

    A distance whose residual exceeds the two-sided normal quantile of alpha (3.3 sigma at 0.001; times
    sigma0 where that is above one) is ``contradicts``: the distances disagree with each other or with the
    images.
    """
    sol, norm = result.solution, result.norm
    point_map = np.full(len(block.point_ids), -1, np.int64)
    point_map[result.used_points] = np.arange(len(result.used_points))
    X = norm.points_from_normal(sol.X)
    # a sigma0 above one says the images were weighted too high (the stated sigmas too small): the distances
    # are judged in the images' precision as it is, not as it was stated
    limit = float(np.sqrt(2.0) * scipy.special.erfcinv(alpha)) * max(1.0, float(sol.sigma0))
    out = []
    for (ia, ib), d, s in zip(block.distance_ends, block.distance, block.distance_sigma):
        a, b = point_map[ia], point_map[ib]
        record = {"from": str(block.point_ids[ia]), "to": str(block.point_ids[ib]), "measured_m": float(d),
                  "sigma_m": float(s), "adjusted_m": None, "residual_sigma": None, "contradicts": False,
                  "used": bool(a >= 0 and b >= 0)}
        if record["used"]:
            adjusted = float(np.linalg.norm(X[a] - X[b]))
            record |= {"adjusted_m": adjusted, "residual_sigma": (d - adjusted) / s,
                       "contradicts": bool(abs(d - adjusted) > limit * s)}
        out.append(record)
    return out


def scale_of(block: Block, result: BlockResult) -> str:
    """Where the block's scale comes from: "control", "distances" or "arbitrary" (nothing gives it)."""
    if result.datum.kind == "control":
        return "control"
    model = result.model
    return "distances" if model.distances is not None and len(model.distances[0]) else "arbitrary"


def _datum_text(block: Block, result: BlockResult) -> str:
    model = result.model
    n_dist = 0 if model.distances is None else len(model.distances[0])
    if result.datum.kind == "control":
        return f"control: {len(block.control_index)} points as weighted observations (eq. 3.3)"
    return (f"free network: inner constraints over {len(result.used_points)} object points"
            + (f"; scale from {n_dist} distance(s)" if n_dist else "; scale arbitrary (no distances)"))


def summary_record(block: Block, result: BlockResult, rms_residual_um: float) -> dict:
    """The adjustment statistics of summary.json (contract keys first), convergence included."""
    sol, norm, model = result.solution, result.norm, result.model
    cov = sol.point_cov * norm.scale ** 2
    point_sigma = np.sqrt((cov[:, 0, 0] + cov[:, 1, 1] + cov[:, 2, 2]) / 3)
    f, _ = dlt.constraints(sol.params, model.station_interior(sol.extra), model.hard)
    used = result.used_points
    lost = [str(p) for p in block.point_ids[np.setdiff1d(np.arange(len(block.point_ids)), used)]]
    convergence = result.solution.convergence  # the last adjustment's, whose solution is returned
    return {
        "sigma0": sol.sigma0, "iterations": len(sol.iterations), "redundancy": int(sol.redundancy),
        "rms_residual_um": rms_residual_um,
        "converged": bool(convergence.converged),
        "last_correction_m": float(convergence.last_step * norm.scale),
        "max_iterations": int(convergence.max_iterations),
        "datum": _datum_text(block, result), "datum_kind": result.datum.kind, "scale": scale_of(block, result),
        "distances": distance_check(block, result, float(block.adjustment.alpha)),
        "observations": int(len(block.obs)), "observations_used": int(result.active.sum()),
        "observations_rejected": int((~result.active).sum()), "points": int(len(used)), "points_rejected": lost,
        "stations": int(len(block.station_ids)),
        "constraint_weight_k": float(block.adjustment.constraint_weight),
        "constraints": [f"F{i + 1}" for i in model.hard], "max_constraint_violation": float(np.abs(f).max()),
        "convergence": CONVERGENCE_CRITERION,
        "iteration_history": [{"iteration": i.number, "sum_squares": i.sum_squares,
                               "max_point_correction_m": i.max_point_correction * norm.scale, "step": i.step}
                              for i in sol.iterations],
        "blunder_test": {"statistic": "T = v' R^+ v / s_k^2 per image point, s_k^2 its station's variance factor; "
                                      "chi-square with rank(R) dof, as the chi-square(2) value of equal tail",
                         "alpha": float(block.adjustment.alpha), "critical_value": result.critical,
                         "rounds": result.rounds, "converged": not result.rounds_exhausted,
                         "misfit": result.misfit,
                         "observations_rejected": int((result.rejected_round > 0).sum()),
                         "share_rejected": float((result.rejected_round > 0).sum() / len(block.obs))},
        "variance_components": {str(sid): float(np.sqrt(f)) for sid, f in zip(block.station_ids, result.test.factors)},
        "points_not_determinable": [{"point": str(block.point_ids[j]), "reason": reason}
                                    for j, reason in sorted(result.undetermined.items())],
        "point_sigma_mean_mm": float(point_sigma.mean() * 1e3), "point_sigma_max_mm": float(point_sigma.max() * 1e3),
        # a gross error along the base of two rays cannot be detected: such targets are not checked there
        "points_two_rays": int(np.sum(np.bincount(block.obs.point_index[result.active],
                                                  minlength=len(block.point_ids))[used] == 2)),
        "min_redundancy_checked": MIN_REDUNDANCY,
    }


def block_tables(stage: str, block: Block, obs: pd.DataFrame, result: BlockResult, extra_summary: dict) -> dict:
    """The stage's tables (contract columns first) and summary from an adjusted block.

    The summary's ``warnings`` start with the model-misfit warning of ``stage`` where round 1 found one.
    """
    stations, station_cov = station_tables(block, result)
    residuals = residuals_table(block, obs, result)
    v = residuals[["vx", "vy"]].to_numpy()
    rms = float(np.sqrt(np.mean(v[result.active] ** 2)) * 1e3)
    summary = summary_record(block, result, rms) | extra_summary
    summary["warnings"] = [w for w in [misfit_warning(stage, summary)] if w]
    if result.rounds_exhausted:
        summary["warnings"].append(ROUNDS_EXHAUSTED)
    summary["warnings"] += weak_stations(block, result, stations)
    # where round 1 found a model misfit, its warning says why sigma0 is off: not the stated sigmas
    if not SIGMA0_RANGE[0] <= summary["sigma0"] <= SIGMA0_RANGE[1] and result.misfit is None:
        summary["warnings"].append(
            f"{stage}: sigma0 {summary['sigma0']:.3g}: the residuals are {summary['sigma0']:.3g} times the stated image "
            "sigmas (camera sigma, or sigma_x / sigma_y): correct them; every precision given is scaled by sigma0")
    for k in TERMS:
        summary.setdefault(k, 0.0)
        summary.setdefault(f"sigma_{k}", None)
    points = points_table(block, result)
    summary["points_not_checked"] = int((~points["checked"]).sum())
    out = {"points": points, "stations": stations, "station_covariance": station_cov, "residuals": residuals,
           "summary": summary}
    if result.solution.shape_modes is not None:
        out["shape_modes"] = shape_modes_table(block, result)
    if result.solution.datum_part is not None:
        out["datum_modes"] = datum_modes_table(block, result)
        summary["datum_covariance"] = datum_covariance_record(block, result, points)
        summary["warnings"] += summary["datum_covariance"]["warnings"]
    return out


def shape_modes_table(block: Block, result: BlockResult) -> pd.DataFrame:
    """One row per point (the rows of points.parquet): ``mode_01_X`` .. ``mode_kk_Z``, m, the largest modes
    of the shape covariance (:func:`pipeline.core.datum.shape_modes`): ``sum_i v_i v_i^T`` is their part of it."""
    sol, norm, used = result.solution, result.norm, result.used_points
    V = sol.shape_modes * norm.scale
    table = {"point": block.point_ids[used]}
    for i in range(V.shape[2]):
        for a, axis in enumerate("XYZ"):
            table[f"mode_{i + 1:02d}_{axis}"] = V[:, a, i]
    return pd.DataFrame(table)


def datum_modes_table(block: Block, result: BlockResult) -> pd.DataFrame:
    """One row per point (the rows of points.parquet): ``datum_01_X`` .. ``datum_kk_Z``, m, the signed modes of
    what the block's datum and scale add to the shape covariance (:func:`pipeline.core.datum.datum_part`):
    ``cov = shape_cov + sum_i sign_i u_i u_i^T`` (the signs in summary.json ``datum_covariance``)."""
    sol, norm, used = result.solution, result.norm, result.used_points
    U = sol.datum_part.modes * norm.scale
    table = {"point": block.point_ids[used]}
    for i in range(U.shape[2]):
        for a, axis in enumerate("XYZ"):
            table[f"datum_{i + 1:02d}_{axis}"] = U[:, a, i]
    return pd.DataFrame(table)


def datum_covariance_record(block: Block, result: BlockResult, points: pd.DataFrame) -> dict:
    """summary.json ``datum_covariance``: the signs of the datum modes, the sigmas of the block's shift,
    rotation and scale (:data:`pipeline.core.datum.SIMILARITY`), ``scale_sigma_ppm``, and what the scale rests on
    (:func:`pipeline.core.datum.scale_support`), with its warnings."""
    part, norm = result.solution.datum_part, result.norm
    units = np.array([norm.scale] * 3 + [1.0] * 4)
    sig = np.sqrt(np.clip(np.diag(part.similarity_cov), 0.0, None)) * units
    cov = point_covariance_matrices(points, "shape_")
    model = result.model
    n_dist = 0 if model.distances is None else len(model.distances[0])
    support = datum.scale_support(points[["X", "Y", "Z"]].to_numpy(float), cov, points["n_rays"].to_numpy(),
                                  points["point"].to_numpy().astype(str), block.distance_ends, block.distance,
                                  block.distance_sigma, block.point_ids, float(sig[6]), result.datum.kind,
                                  len(block.control_index), n_dist)
    return {"signs": part.signs.astype(int).tolist(),
            "rule": "cov = shape_cov + sum_i sign_i u_i u_i^T over the modes of datum_modes.parquet: what the "
                    "block's shift, rotation and scale add to the shape covariance (shared by every target)",
            "similarity": list(datum.SIMILARITY),
            "similarity_sigmas": {name: float(v) for name, v in zip(datum.SIMILARITY, sig)},
            "similarity_units": "tX, tY, tZ m; rX, rY, rZ rad (about the centroid of the points); scale relative",
            "scale_sigma_ppm": float(sig[6] * 1e6)} | support


def shape_modes_matrix(modes: pd.DataFrame) -> np.ndarray:
    """(n, 3, k) from :func:`shape_modes_table`'s columns."""
    k = sum(1 for c in modes.columns if c.endswith("_X") and c.startswith("mode_"))
    return np.stack([modes[[f"mode_{i + 1:02d}_{a}" for a in "XYZ"]].to_numpy(float) for i in range(k)], axis=2)


def interior_spread(stations: pd.DataFrame) -> dict:
    """Per camera: mean and spread (standard deviation) of c, xp, yp over its stations (eq. 3.10, 3.11)."""
    out = {}
    for cam, rows in stations.groupby("camera", sort=False):
        out[cam] = {f"{q}_{stat}": float(getattr(rows[q], stat)()) for q in ("c", "xp", "yp")
                    for stat in ("mean", "std")}
        out[cam]["stations"] = int(len(rows))
    return out


def write_block(folder: BlockFolder, out: dict, inputs: dict):
    """The tables of an adjusted block, published together (points.parquet, the Make target, last)."""
    record = provenance(folder.stage, inputs)
    with StageOutputs(folder.folder, record, last=folder.target) as files:
        for name in BlockFolder.TABLES + tuple(t for t in BlockFolder.COVARIANCE_TABLES if t in out):
            files.parquet(folder.table(name).name, out[name])
        files.json(folder.summary.name, out["summary"] | {"provenance": record})


ROUNDS_EXHAUSTED = ("the blunder rounds stopped at their limit with observations still failing the test: look "
                    "for a systematic error (control that does not fit, a lens model too simple, sigmas too "
                    "small) before trusting the rejections")
MISFIT_ADVICE = {
    "triangulate": "the nominal lens (no distortion, nominal c, xp, yp) does not fit the images: the calibrate "
                   "stage models it; check the camera's sigma, or the control, if the misfit stays there",
    "calibrate": "the lens model of eq. 3.1 or the control does not fit the images: check the camera's sigma "
                 "(the residuals are larger than it says), the control points, and the distortion terms",
}


def misfit_warning(stage: str, summary: dict) -> str | None:
    """The one-line warning of a systematic misfit found in round 1 (the rounds then stopped early)."""
    misfit = summary["blunder_test"]["misfit"]
    if misfit is None:
        return None
    return (f"{stage}: model misfit, not blunders ({misfit['reason']}); the observations are kept for the next "
            f"stage, only {summary['blunder_test']['observations_rejected']} gross one(s) out: {MISFIT_ADVICE[stage]}")


def check_scale(summary: dict, file: str = "distances.csv"):
    """The measured distances agree with the block, or a PipelineError naming them with both values (not
    judged where the model misfits the images: that misfit, said in its own warning, bends the block)."""
    bad = [d for d in summary["distances"] if d["contradicts"]]
    if not bad or summary["blunder_test"]["misfit"] is not None:  # a misfitting model bends the block
        return
    d = bad[0]
    others = "; ".join(f"{o['from']}-{o['to']} {o['measured_m']:g} m, adjusted {o['adjusted_m']:.4f} m"
                       for o in summary["distances"] if o is not d and o["used"])
    raise PipelineError(f"the distance {d['from']}-{d['to']} measured {d['measured_m']:g} m +- {d['sigma_m']:g} "
                        f"disagrees with the block: adjusted {d['adjusted_m']:.4f} m ({d['residual_sigma']:+.1f} "
                        f"sigma){'; the others: ' + others if others else ''}: the distances contradict each "
                        "other or the images; check them", file=file, column="distance", value=d["measured_m"])


def warn_if_not_converged(stage: str, summary: dict, log):
    """One warning line when the block adjustment stopped at its iteration limit."""
    if not summary["converged"]:
        log.warning("%s: the adjustment stopped at %d iterations without converging (last largest point "
                    "correction %.3g m): raise [adjustment] max_iterations", stage, summary["max_iterations"],
                    summary["last_correction_m"])


def read_summary(folder: BlockFolder) -> dict:
    """An adjusted block's summary.json."""
    return read_json(folder.summary)

