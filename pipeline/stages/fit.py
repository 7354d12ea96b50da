"""Stage 4, fit: the best-fitting hyperboloid of revolution and every target's deviation (section 4, CONFORM).

Reads ``<build>/calibrate/points.parquet`` (coordinates and their 3x3 covariances) and the project
settings of the import; writes ``<build>/fit/shape.json`` and ``<build>/fit/deviations.parquet``.

1. The Gauss-Helmert adjustment of eq. 4.6-4.13 (:mod:`pipeline.hyperboloid`), each point weighted
   by the inverse of its covariance.
2. Points that are not on the shell (a target on a platform, a surviving blunder) are excluded
   by a stated robust test, in rounds: ``|d - median(d)| > k * 1.4826 * MAD(d)`` (``[fit]
   outlier_k``, default 5) **and** ``|d| > 3 sigma_d``. The deformation of a real shell (tens of
   millimetres, smooth) stays in; a target a metre off does not.
3. Deviations of every point: the exact orthogonal distance to the fitted surface (signed,
   outward positive), its sigma, the radial (horizontal) deviation, the linearised distance of eq.
   4.14 (and how far the two differ), height along the axis from the throat and azimuth.
4. The design shape, placed with its throat on the fitted throat centre and its axis on the fitted
   axis, and the tolerance: ``design_deviation_mm`` and flags.
5. Global form: tilt of the axis against the object frame's Z, and circles fitted ring by ring
   (centre offset from the axis, radius, the cos 2-theta ovalization).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
import pandas as pd

from ..core import hyperboloid as hb
from ..errors import PipelineError
from ..io.csvfiles import read_meridian_table
from ..io.tables import StageOutputs, provenance, read_json, read_parquet, read_provenance

log = logging.getLogger("pipeline.fit")

STAGE = "fit"
MAD_TO_SIGMA = 1.4826
RING_BANDS = 12  # height bands of the ring-by-ring circle fits


# ---------------------------------------------------------------------------------------------
# inputs


def read_inputs(project_dir: Path, build_dir: Path) -> dict:
    """The calibrate stage's points and stations, and the project settings."""
    folder = Path(build_dir) / "calibrate"
    if not (folder / "points.parquet").is_file():
        raise PipelineError("the calibrate stage has not run (make calibrate)", file=folder / "points.parquet")
    config = read_json(Path(build_dir) / "import" / "project.json")
    design_table = None
    table_name = config["design"].get("meridian_table")
    if config["design"].get("shape") == "meridian-table":
        design_table = read_meridian_table(Path(project_dir) / str(table_name))
    return {"points": read_parquet(folder / "points.parquet"), "stations": read_parquet(folder / "stations.parquet"),
            "datum_kind": read_json(folder / "summary.json").get("datum_kind", "free"),
            "config": config, "design_table": design_table,
            "inputs": read_provenance(folder / "points.parquet")["inputs"]}


def covariances(points: pd.DataFrame) -> np.ndarray:
    """(n, 3, 3) from the contract's cov_XX .. cov_ZZ columns (m^2)."""
    c = points[["cov_XX", "cov_XY", "cov_XZ", "cov_YY", "cov_YZ", "cov_ZZ"]].to_numpy()
    return np.stack([c[:, [0, 1, 2]], c[:, [1, 3, 4]], c[:, [2, 4, 5]]], axis=1)


# ---------------------------------------------------------------------------------------------
# the robust fit


def robust_fit(X: np.ndarray, cov: np.ndarray, k: float, up=None, max_rounds: int = 10):
    """Fit, exclude points failing the robust test, fit again, until none fails.

    Returns the final :class:`pipeline.hyperboloid.Fit`, the boolean mask of excluded points, the
    rounds (points excluded in each) and, of every point against the final fit, its distance from
    the axis ``rho``, height ``z``, orthogonal deviation ``d`` and its ``sigma`` (m).
    """
    excluded = np.zeros(len(X), bool)
    rounds = []
    for rnd in range(1, max_rounds + 1):
        keep = ~excluded
        result = hb.fit(X[keep], cov[keep], up=up)
        rho, z = hb.tower_coordinates(X, result.params)
        d, _ = hb.orthogonal_distance(rho, z, result.params[3], result.params[4])
        sigma = hb.normal_deviation_sigma(X, cov, result)
        med = np.median(d[keep])
        mad = np.median(np.abs(d[keep] - med))
        fails = (np.abs(d - med) > k * MAD_TO_SIGMA * mad) & (np.abs(d) > 3 * sigma) & keep
        rounds.append({"round": rnd, "points": int(keep.sum()), "sigma0": result.sigma0,
                       "robust_scale_mm": float(MAD_TO_SIGMA * mad * 1e3), "excluded": int(fails.sum())})
        if not fails.any():
            break
        # the worst first: a gross outlier inflates nothing (median, MAD) but tilts the fit
        worst = np.abs(d - med) >= max(k * MAD_TO_SIGMA * mad, np.abs(d[fails] - med).max() / 4)
        excluded |= fails & worst
        if (~excluded).sum() < 8:
            raise PipelineError("fewer than 8 points remain on the shell after excluding outliers",
                                file="calibrate/points.parquet")
    return result, excluded, rounds, {"rho": rho, "z": z, "d": d, "sigma": sigma}


# ---------------------------------------------------------------------------------------------
# tower coordinates, design, global form


def azimuth_reference(config: dict, X: np.ndarray, point_ids, stations: pd.DataFrame, params, axis):
    """Unit vector (perpendicular to the axis) of azimuth 0, and a sentence saying what it is."""
    fit_cfg = config["fit"]
    if fit_cfg.get("azimuth_reference_target") is not None:
        name = str(fit_cfg["azimuth_reference_target"])
        where = np.flatnonzero(np.asarray(point_ids) == name)
        if not len(where):
            raise PipelineError("azimuth reference target is not among the calibrated points", file="project.toml",
                                column="fit.azimuth_reference_target", value=name)
        direction, text = X[where[0]] - params[0:3], f"target {name}"
    elif fit_cfg.get("azimuth_reference_station") is not None:
        name = str(fit_cfg["azimuth_reference_station"])
        row = stations[stations["station"] == name]
        if row.empty:
            raise PipelineError("azimuth reference station is not among the calibrated stations",
                                file="project.toml", column="fit.azimuth_reference_station", value=name)
        direction, text = row[["Xc", "Yc", "Zc"]].to_numpy()[0] - params[0:3], f"station {name}"
    else:
        bearing = float(fit_cfg.get("azimuth_reference_bearing") or 0.0)
        b = np.radians(bearing)
        direction = np.array([np.sin(b), np.cos(b), 0.0])  # clockwise from +Y seen from +Z
        text = f"bearing {bearing:g} deg in the object frame (clockwise from +Y seen from +Z)"
    u = direction - (direction @ axis) * axis
    if np.linalg.norm(u) < 1e-9 * max(np.linalg.norm(direction), 1e-300):
        raise PipelineError("the azimuth reference lies on the tower axis", file="project.toml", column="fit")
    return u / np.linalg.norm(u), text


def azimuths(X: np.ndarray, params, axis, u, clockwise: bool) -> np.ndarray:
    """Degrees 0-360 from the reference ``u`` about the axis, clockwise or anticlockwise seen from above
    (from the top of the axis looking down)."""
    S = X - params[0:3]
    w = np.cross(axis, u)  # u rotated by +90 degrees about the axis: anticlockwise seen from above
    ang = np.degrees(np.arctan2(S @ w, S @ u))
    if clockwise:
        ang = -ang
    return np.mod(ang, 360.0)


def design_radius(design: dict, table: pd.DataFrame | None, z: np.ndarray):
    """Design radius and its slope dR/dz at heights ``z`` along the axis from the throat (None without design)."""
    shape = design.get("shape")
    if shape is None:
        return None, None
    if shape == "meridian-table":
        h = z + float(design["throat_height"])
        H, R = table["height_m"].to_numpy(), table["radius_m"].to_numpy()
        radius = np.interp(h, H, R)
        slope = np.interp(h, 0.5 * (H[1:] + H[:-1]), np.diff(R) / np.diff(H))
        return radius, slope
    rt = float(design["throat_radius"])
    if shape == "hyperboloid":
        c = np.full_like(z, float(design["c"]))
    else:
        c = np.where(z < 0, float(design["c_lower"]), float(design["c_upper"]))
    radius = rt * np.sqrt(1.0 + (z / c) ** 2)
    return radius, rt * rt * z / (c * c * radius)


def check_design(design: dict, file="project.toml"):
    """The keys each design shape needs."""
    shape = design.get("shape")
    need = {"hyperboloid": ("throat_radius", "c", "throat_height"),
            "two-hyperbolas": ("throat_radius", "c_lower", "c_upper", "throat_height"),
            "meridian-table": ("meridian_table", "throat_height"), None: ()}[shape]
    for key in need:
        if design.get(key) is None:
            raise PipelineError(f"design shape '{shape}' needs {key}", file=file, column=f"design.{key}")


def tolerance_of(config: dict) -> tuple[float | None, str]:
    """Allowed deviation from design (mm) and where it comes from."""
    tol = config["tolerance"]
    if tol.get("deviation_mm") is not None:
        return float(tol["deviation_mm"]), tol.get("source") or "project.toml [tolerance] deviation_mm"
    wall = config["design"].get("wall_thickness")
    if wall is not None:
        value = min(0.5 * float(wall) * 1e3, 100.0)
        return value, ("default: the smaller of half the wall thickness and 100 mm (Gould & Kraetzig, Cooling "
                       "Tower Structures); configurable in [tolerance]")
    return 100.0, "default: 100 mm (no wall thickness given; Gould & Kraetzig); configurable in [tolerance]"


def ring_fits(azimuth_deg: np.ndarray, z: np.ndarray, radial_mm: np.ndarray, keep: np.ndarray, bands: int):
    """Circles with ovalization fitted by height band to the radial deviations:
    ``d(theta) = dR + a cos theta + b sin theta + p cos 2 theta + q sin 2 theta`` (linear least squares).
    Centre offset (a, b) from the fitted axis, radius change dR, ovalization amplitude sqrt(p^2 + q^2)
    and the azimuth of its major axis, and the band's d_max - d_min."""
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


def axis_tilt(params, axis, design: dict, z: np.ndarray, u, clockwise: bool):
    """Tilt of the fitted axis from the object frame's Z: mm per m, azimuth of the lean (the direction
    the top leans towards, in the tower's azimuth convention) and the top centre's offset from the
    base centre over the shell's height."""
    up = np.array([0.0, 0.0, 1.0])
    cosang = float(np.clip(axis @ up, -1.0, 1.0))
    horizontal = axis - cosang * up
    mm_per_m = float(np.linalg.norm(horizontal) / max(cosang, 1e-12) * 1e3)
    lean_az = float(azimuths(params[0:3] + horizontal[None, :], params, axis, u, clockwise)[0]) \
        if np.linalg.norm(horizontal) > 1e-15 else 0.0
    if design.get("bottom_height") is not None and design.get("top_height") is not None:
        z_lo = float(design["bottom_height"]) - float(design["throat_height"])
        z_hi = float(design["top_height"]) - float(design["throat_height"])
    else:
        z_lo, z_hi = float(z.min()), float(z.max())
    offset = np.linalg.norm(horizontal) * (z_hi - z_lo) * 1e3
    return {"determinable": True, "vertical": "the object frame's +Z (the control frame, taken as levelled)",
            "tilt_mm_per_m": mm_per_m, "lean_azimuth_deg": lean_az, "top_offset_from_base_mm": float(offset),
            "between_heights_m": [z_lo, z_hi]}


# ---------------------------------------------------------------------------------------------


def run(inputs: dict) -> dict:
    """Fit the shell and compute the deviations; returns ``{"shape": dict, "deviations": DataFrame}``."""
    start = time.perf_counter()
    config = inputs["config"]
    points = inputs["points"]
    design = config["design"]
    check_design(design)
    X = points[["X", "Y", "Z"]].to_numpy(float)
    cov = covariances(points)
    k = float(config["fit"].get("outlier_k") or 5.0)
    try:
        result, excluded, rounds, last = robust_fit(X, cov, k)
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise PipelineError(f"no hyperboloid of revolution fits the {len(X)} calibrated points ({exc}): is this "
                            "a cooling tower survey?", file="calibrate/points.parquet") from None
    params = result.params
    axis = result.axis
    rho, z, d, sigma_d = last["rho"], last["z"], last["d"], last["sigma"]
    radial = hb.radial_deviation(rho, z, params[3], params[4])
    e, B, _ = hb.condition(X, params)
    linear = e / np.linalg.norm(B, axis=1)  # first-order distance e / |grad e|
    v = hb.corrections(X, cov, params)  # eq. 4.10: X + v on the surface, v' W v smallest
    d_414 = np.sign(e) * np.linalg.norm(v, axis=1)  # eq. 4.14, signed outward (e > 0 outside)
    u, reference_text = azimuth_reference(config, X, points["point"].to_numpy(), inputs["stations"], params, axis)
    clockwise = config["fit"].get("azimuth_sense", "clockwise") == "clockwise"
    az = azimuths(X, params, axis, u, clockwise)
    R_design, slope = design_radius(design, inputs.get("design_table"), z)
    if R_design is not None:
        design_radial = rho - R_design
        design_dev = design_radial / np.sqrt(1.0 + slope ** 2)  # along the design surface's normal
    else:
        design_radial = design_dev = np.full(len(X), np.nan)
    tol, tol_source = tolerance_of(config)
    against = design_dev if R_design is not None else d
    deviations = pd.DataFrame({
        "point": points["point"].to_numpy(),
        "azimuth_deg": az,
        "height_m": z,
        "deviation_mm": d * 1e3,
        "sigma_deviation_mm": sigma_d * 1e3,
        "radial_deviation_mm": radial * 1e3,
        "design_deviation_mm": pd.array(design_dev * 1e3 if R_design is not None else [None] * len(X),
                                        dtype="Float64"),
        "design_radial_deviation_mm": pd.array(design_radial * 1e3 if R_design is not None else [None] * len(X),
                                               dtype="Float64"),
        "linearised_deviation_mm": linear * 1e3,
        "vx_mm": v[:, 0] * 1e3, "vy_mm": v[:, 1] * 1e3, "vz_mm": v[:, 2] * 1e3,
        "correction_length_mm": d_414 * 1e3,
        "height_above_base_m": z + float(design["throat_height"]) if design.get("throat_height") is not None
        else np.full(len(X), np.nan),
        "excluded": excluded,
        "exceeds_tolerance": np.abs(against * 1e3) > tol,
        "X": X[:, 0], "Y": X[:, 1], "Z": X[:, 2],
    })
    sig = np.sqrt(np.diag(result.cov))
    corr = result.cov / np.outer(sig, sig)
    shape = {name: float(v) for name, v in zip(hb.PARAMETERS, params)}
    shape |= {f"sigma_{name}": float(s) for name, s in zip(hb.PARAMETERS, sig)}
    shape |= {
        "sigma0": result.sigma0,
        "iterations": result.iterations,
        "redundancy": result.redundancy,
        "points": int(len(X)),
        "points_used": int((~excluded).sum()),
        "points_excluded": [str(p) for p in points["point"].to_numpy()[excluded]],
        "outlier_test": {"rule": f"|d - median(d)| > {k:g} x 1.4826 x MAD(d) and |d| > 3 sigma_d, in rounds "
                                 "(the worst first)", "k": k, "rounds": rounds},
        "parameters": list(hb.PARAMETERS),
        "correlation": corr.tolist(),
        "axis_direction": axis.tolist(),
        "units": "X0, Y0, Z0, r, c in m; alpha, omega in rad (eq. 4.5, kappa = 0)",
        "tower_frame": "origin at the throat centre X0, z along the axis towards the top, height 0 at the throat",
        "azimuth_reference": reference_text,
        "azimuth_sense": "clockwise seen from above" if clockwise else "anticlockwise seen from above",
        "deviation_sign": "outward positive; deviation_mm along the fitted surface's normal (exact orthogonal "
                          "distance), radial_deviation_mm horizontal (perpendicular to the axis)",
        "linearisation_max_difference_mm": float(np.max(np.abs(linear - d)) * 1e3),
        "correction_length_max_difference_mm": float(np.max(np.abs(d_414 - d)) * 1e3),
        "deviation_rms_mm": float(np.sqrt(np.mean(d[~excluded] ** 2)) * 1e3),
        "sigma_deviation_rms_mm": float(np.sqrt(np.mean(sigma_d[~excluded] ** 2)) * 1e3),
        "tolerance_mm": tol,
        "tolerance_source": tol_source,
        "tolerance_against": "design" if R_design is not None else "best-fit surface (no design given)",
        "points_beyond_tolerance": int(deviations["exceeds_tolerance"].sum()),
        "axis_tilt": (axis_tilt(params, axis, design, z[~excluded], u, clockwise)
                      if inputs.get("datum_kind") == "control" else
                      {"determinable": False, "reason": "free network: the object frame has no vertical (give "
                       "control points in a levelled frame to measure the lean of the axis)"}),
        "rings": ring_fits(az, z, radial * 1e3, ~excluded, RING_BANDS),
        "time_s": time.perf_counter() - start,
    }
    if design.get("throat_height") is not None:
        for name, key in (("base", "bottom_height"), ("top", "top_height")):
            if design.get(key) is not None:
                zz = float(design[key]) - float(design["throat_height"])
                shape[f"{name}_radius_m"] = float(params[3] * np.sqrt(1 + (zz / params[4]) ** 2))
                if R_design is not None:
                    shape[f"design_{name}_radius_m"] = float(design_radius(design, inputs.get("design_table"),
                                                                           np.array([zz]))[0][0])
    shape["design"] = ({"shape": design.get("shape"), "placement": "design throat on the fitted throat centre X0, "
                        "design axis on the fitted axis"} if R_design is not None else None)
    return {"shape": shape, "deviations": deviations}


def main(project_dir: Path, build_dir: Path) -> dict:
    inputs = read_inputs(project_dir, build_dir)
    out = run(inputs)
    record = provenance(STAGE, inputs["inputs"])
    with StageOutputs(Path(build_dir) / STAGE, record, last="deviations.parquet") as files:
        files.json("shape.json", out["shape"] | {"provenance": record})
        files.parquet("deviations.parquet", out["deviations"])
    s = out["shape"]
    log.info("fit: r %.4f m, c %.3f m, sigma0 %.3f, %d iterations, %d of %d points excluded, RMS deviation %.1f mm "
             "(sigma %.1f mm), %d beyond the %.0f mm tolerance", s["r"], s["c"], s["sigma0"], s["iterations"],
             len(s["points_excluded"]), s["points"], s["deviation_rms_mm"], s["sigma_deviation_rms_mm"],
             s["points_beyond_tolerance"], s["tolerance_mm"])
    return out
