"""The tables of an adjusted block: from the import's tables to a :class:`pipeline.core.block.adjustment.Block`, and from
a :class:`pipeline.core.block.adjustment.BlockResult` to the tables both adjustment stages write
(``points``, ``stations``, ``station_covariance``, ``residuals`` and ``summary.json``; CONTRACT.md).

Units in the tables: object coordinates m, covariances m^2, image residuals and sigmas mm, DLT
parameters in mm plate and m object coordinates (eq. 2.2).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from ..core.block import datum, dlt, quality
from ..core.camera import geometry
from ..core.block.adjustment import Block, BlockResult, ImageObservations
from ..core.covariance import numeric_jacobian, propagate
from ..core.camera.distortion import TERMS
from ..errors import PipelineError
from .paths import BlockFolder, ImportFolder
from .tables import (COV_INDEX, COV_NAMES, StageOutputs, point_covariance_matrices, provenance, read_parquet,
                     read_provenance)

DLT_NAMES = [f"a{i + 1}" for i in range(11)]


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
    points["checked"] = points["min_redundancy"] >= quality.MIN_REDUNDANCY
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


def block_tables(stage: str, block: Block, obs: pd.DataFrame, result: BlockResult, extra_summary: dict) -> dict:
    """The stage's tables (contract columns first) and summary from an adjusted block.

    The summary and its ``warnings`` are :mod:`pipeline.core.block.quality`'s.
    """
    stations, station_cov = station_tables(block, result)
    residuals = residuals_table(block, obs, result)
    v = residuals[["vx", "vy"]].to_numpy()
    rms = float(np.sqrt(np.mean(v[result.active] ** 2)) * 1e3)
    summary = quality.summary_record(block, result, rms) | extra_summary
    centre_sigma = np.sqrt(np.sum(stations[["sigma_Xc", "sigma_Yc", "sigma_Zc"]].to_numpy() ** 2, axis=1))
    summary["warnings"] = quality.warnings(stage, block, result, summary, centre_sigma)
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
    of the shape covariance (:func:`pipeline.core.block.datum.shape_modes`): ``sum_i v_i v_i^T`` is their part of it."""
    sol, norm, used = result.solution, result.norm, result.used_points
    V = sol.shape_modes * norm.scale
    table = {"point": block.point_ids[used]}
    for i in range(V.shape[2]):
        for a, axis in enumerate("XYZ"):
            table[f"mode_{i + 1:02d}_{axis}"] = V[:, a, i]
    return pd.DataFrame(table)


def datum_modes_table(block: Block, result: BlockResult) -> pd.DataFrame:
    """One row per point (the rows of points.parquet): ``datum_01_X`` .. ``datum_kk_Z``, m, the signed modes of
    what the block's datum and scale add to the shape covariance (:func:`pipeline.core.block.datum.datum_part`):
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
    rotation and scale (:data:`pipeline.core.block.datum.SIMILARITY`), ``scale_sigma_ppm``, and what the scale rests on
    (:func:`pipeline.core.block.datum.scale_support`), with its warnings."""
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


def warn_if_not_converged(stage: str, summary: dict, log):
    """One warning line when the block adjustment stopped at its iteration limit."""
    if not summary["converged"]:
        log.warning("%s: the adjustment stopped at %d iterations without converging (last largest point "
                    "correction %.3g m): raise [adjustment] max_iterations", stage, summary["max_iterations"],
                    summary["last_correction_m"])
