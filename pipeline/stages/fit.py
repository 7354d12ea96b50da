"""Stage 4, fit: the best-fitting hyperboloid of revolution and every target's deviation (section 4, CONFORM).

Reads ``<build>/calibrate/points.parquet`` (coordinates and their 3x3 covariances), the calibrate
stage's stations and summary, and ``project.toml`` (``[design]``, ``[tolerance]``, ``[fit]``, with a
design meridian table when the design is one); writes ``<build>/fit/shape.json``,
``<build>/fit/local.parquet``, ``<build>/fit/neighbours.parquet`` (every target's nearest on the shell, which
the zones are grouped on) and ``<build>/fit/deviations.parquet``.  The numerics are in :mod:`pipeline.core`:

1. :func:`pipeline.core.shell.fit.robust_fit`: the Gauss-Helmert adjustment of eq. 4.6-4.13
   (:mod:`pipeline.core.shell.hyperboloid`), each point weighted by the inverse of its covariance, in
   rounds that exclude isolated points off the shell: those that disagree with their neighbours
   (:mod:`pipeline.core.shell.zones`; ``[fit] outlier_k`` is the test's sigma level).
2. :func:`pipeline.core.shell.fit.point_deviations`: radial, linearised and eq. 4.14 deviations
   beside the exact orthogonal distance; the design (:func:`pipeline.core.shell.design.design_radius`)
   placed on the fitted throat and axis, and the tolerance.
3. :mod:`pipeline.core.shell.frame`: azimuths (the reference is published in ``shape.json``), the
   tilt of the axis and circles fitted ring by ring.
4. :func:`pipeline.core.shell.zones.deformation_zones`: connected groups of neighbouring targets
   deviating beyond 3 sigma with one sign (``shape.json`` ``deformation_zones``, the ``zone``
   column).
5. :func:`pipeline.core.shell.local.local_imperfections`: every target's deviation from a straight gauge along
   the meridian and from a circular template along the ring, and the change of the meridian slope, with
   their sigmas (``fit/local.parquet``, ``shape.json`` ``local``).

Convergence is reported, not assumed: ``shape.json`` says ``converged`` and ``last_step`` of the
final adjustment (and of every other iterative step under ``convergence``); a warning is logged
when the adjustment did not converge.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
import pandas as pd

from ..core.shell import hyperboloid as hb
from ..core.shell import (fit as shell_fit, frame as shell_frame, local as shell_local, precision as shell_precision,
                          reference as shell_reference, zones as shell_zones)
from ..core.shell.correlated import Propagation, TargetCovariance
from ..errors import PipelineError
from ..io.csvfiles import read_meridian_table
from ..io.paths import BuildPaths
from ..io.settings import load_settings
from ..io.target_covariance import read_target_covariance
from ..io.tables import (StageOutputs, point_covariance_matrices, provenance, read_json, read_parquet,
                         read_provenance)

log = logging.getLogger("pipeline.fit")

STAGE = "fit"
SETTINGS = ("design", "tolerance", "fit")  # the tables of project.toml this stage reads
RING_BANDS = 12  # height bands of the ring-by-ring circle fits
# a fitted throat radius this share off the design's is a wrong scale or design, not a deformation (towers in
# service deviate by centimetres on radii of 25-60 m)
DESIGN_RADIUS_SHARE = 0.1
FEATURE_GAUGE_RULE = (
    "each zone of deformation gauged at its peak target (its largest deviation from the best fit) with gauges from "
    "the standard one up to its own span along the meridian and the ring (both ends beyond its farthest target "
    "plus one target spacing; a ring template at most 45 % of the ring), in 8 geometric steps: the chord limits "
    "scale with the gauge as EN 1993-1-6's dimple tolerance (U_0 times the gauge), the slope change's is the same "
    "at every gauge")
LOCAL_RULE = {
    "method": "deviation from the best-fit surface minus the chord between the deviations at the two ends of a "
              "gauge centred on the target (eq. L.1): a straight gauge along the fitted meridian, a circular "
              "template of the fitted ring's radius along the ring",
    "lines": "meridians (rings): targets sorted by azimuth (height) start a new line where it jumps by more than "
             "1/8 of the meridian gauge (on the shell); no line wider than 1/4 of it",
    "ends": "the deviation at a gauge end is interpolated linearly between the two targets of the line that "
            "bracket it, never extrapolated; not determinable where a gauge end lies beyond the last target of "
            "the line, or between two targets farther apart than the gauge",
    "dense_enough": "a target of the meridian lies within each half of the gauge, and the two targets at each "
                    "gauge end are at most half a gauge apart (each half's slope is measured by a target within it, "
                    "the gauge sampled at least twice)",
    "sigma": "sum of w_j^2 sigma_j^2 over the targets' own sigmas along the normal (targets uncorrelated) plus the "
             "shape parameters' part J C J' with their covariance",
    "flags": "above the limit: |value| - k sigma > limit; possibly above: the limit within |value| -+ k sigma "
             "(k of [tolerance] confidence)",
}
FREE_NETWORK = {"determinable": False, "reason": "free network: the object frame has no vertical (give control "
                "points in a levelled frame to measure the lean of the axis)"}


def read_inputs(project_dir: Path, build_dir: Path) -> dict:
    """The calibrate stage's points, stations and datum, the settings and the design meridian table."""
    calibrate = BuildPaths(build_dir).calibrate.require()
    settings = load_settings(Path(project_dir) / "project.toml", SETTINGS)
    design_table = None
    if settings.design.shape == "meridian-table":
        design_table = read_meridian_table(Path(project_dir) / settings.design.meridian_table)
    summary = read_json(calibrate.summary)
    if summary.get("scale") == "arbitrary":
        raise PipelineError("is missing or gives no usable distance, and there is no control.csv: the block has no "
                            "scale, so no deviation in millimetres can be given; add measured distances between "
                            "targets (two or more, far apart) or three or more control points",
                            file="distances.csv")
    points = read_parquet(calibrate.points)
    return {"points": points, "stations": read_parquet(calibrate.stations),
            "covariance": read_target_covariance(calibrate, points, summary),
            "datum_kind": summary.get("datum_kind", "free"), "datum_covariance": summary.get("datum_covariance"),
            "settings": settings, "design_table": design_table,
            "inputs": read_provenance(calibrate.points)["inputs"]}


def _nullable(values: np.ndarray | None, n: int):
    return pd.array(values if values is not None else [None] * n, dtype="Float64")


def _deviation_table(points: pd.DataFrame, X: np.ndarray, robust: shell_fit.RobustFit,
                     dev: shell_fit.PointDeviations, az: np.ndarray, design_radial, design_dev, design_sigma,
                     tol: float, confidence: float, throat_height, zone: np.ndarray,
                     in_reference: np.ndarray) -> pd.DataFrame:
    """fit/deviations.parquet: one row per point (../shared/CONTRACT.md and docs/fit.md)."""
    n, z, v = len(X), robust.z, dev.v
    against, sigma = (design_dev, design_sigma) if design_dev is not None else (robust.d, robust.sigma)
    beyond, possibly, _ = shell_fit.exceedance(against * 1e3, sigma * 1e3, tol, confidence)
    return pd.DataFrame({
        "point": points["point"].astype(str).array,  # the column as read (not through Python strings and back)
        "azimuth_deg": az,
        "height_m": z,
        "deviation_mm": robust.d * 1e3,
        "sigma_deviation_mm": robust.sigma * 1e3,
        "radial_deviation_mm": dev.radial * 1e3,
        "design_deviation_mm": _nullable(design_dev * 1e3 if design_dev is not None else None, n),
        "sigma_design_deviation_mm": _nullable(design_sigma * 1e3 if design_sigma is not None else None, n),
        "design_radial_deviation_mm": _nullable(design_radial * 1e3 if design_radial is not None else None, n),
        "linearised_deviation_mm": dev.linearised * 1e3,
        "vx_mm": v[:, 0] * 1e3, "vy_mm": v[:, 1] * 1e3, "vz_mm": v[:, 2] * 1e3,
        "correction_length_mm": dev.correction_length * 1e3,
        "height_above_base_m": z + float(throat_height) if throat_height is not None else np.full(n, np.nan),
        "excluded": robust.excluded,
        "excluded_reason": pd.array(shell_zones.exclusion_reasons(robust.test, robust.excluded), dtype="string"),
        "exclusion_statistic": robust.test.statistic,
        "zone": zone,
        "in_reference": in_reference,
        "exceeds_tolerance": beyond,
        "possibly_beyond_tolerance": possibly,
        "X": X[:, 0], "Y": X[:, 1], "Z": X[:, 2],
    })


def _convergence_record(robust: shell_fit.RobustFit, dev: shell_fit.PointDeviations) -> dict:
    return {"gauss_helmert": robust.fit.convergence.record(), "outlier_rounds": robust.convergence.record(),
            "corrections": dev.convergence.record(), "orthogonal_distance": robust.distance_convergence.record()}


def _shape_record(points: pd.DataFrame, robust: shell_fit.RobustFit, dev: shell_fit.PointDeviations,
                  k: float, frame: dict, tol: tuple, has_design: bool, cov: np.ndarray) -> dict:
    """fit/shape.json without the global form: parameters, precision (``cov``, the parameters' covariance with
    the shared errors), convergence, conventions, summary."""
    result, excluded, d, sigma_d = robust.fit, robust.excluded, robust.d, robust.sigma
    sig = np.sqrt(np.diag(cov))
    corr = cov / np.outer(sig, sig)
    shape = {name: float(v) for name, v in zip(hb.PARAMETERS, result.params)}
    shape |= {f"sigma_{name}": float(s) for name, s in zip(hb.PARAMETERS, sig)}
    return shape | {
        "sigma0": result.sigma0,
        "iterations": result.iterations,
        "converged": result.convergence.converged,
        "last_step": result.convergence.last_step,
        "last_step_unit": hb.STEP_UNIT,
        "convergence": _convergence_record(robust, dev),
        "redundancy": result.redundancy,
        "points": int(len(points)),
        "points_used": int((~excluded).sum()),
        "points_excluded": [str(p) for p in points["point"].to_numpy()[excluded]],
        "outlier_test": {"rule": shell_zones.rule_text(k), "k": k, "neighbours": shell_zones.NEIGHBOURS,
                         "gross_floor_robust_scales": shell_zones.GROSS_FLOOR,
                         "gross_floor_mm": robust.test.floor * 1e3,
                         "coherent_fraction": shell_zones.COHERENT_FRACTION,
                         "coherent_neighbours": shell_zones.COHERENT_NEIGHBOURS, "rounds": robust.rounds},
        "parameters": list(hb.PARAMETERS),
        "correlation": corr.tolist(),
        "axis_direction": result.axis.tolist(),
        "units": "X0, Y0, Z0, r, c in m; alpha, omega in rad (eq. 4.5, kappa = 0)",
        "tower_frame": "origin at the throat centre X0, z along the axis towards the top, height 0 at the throat",
        "azimuth_reference": frame["text"],
        "azimuth_sense": "clockwise seen from above" if frame["clockwise"] else "anticlockwise seen from above",
        "azimuth_zero_direction": frame["u"].tolist(),
        "azimuth_clockwise": frame["clockwise"],
        "north_azimuth_deg": frame.get("north"),
        "deviation_sign": "outward positive; deviation_mm along the fitted surface's normal (exact orthogonal "
                          "distance), radial_deviation_mm horizontal (perpendicular to the axis)",
        "linearisation_max_difference_mm": float(np.max(np.abs(dev.linearised - d)) * 1e3),
        "correction_length_max_difference_mm": float(np.max(np.abs(dev.correction_length - d)) * 1e3),
        "deviation_rms_mm": float(np.sqrt(np.mean(d[~excluded] ** 2)) * 1e3),
        "sigma_deviation_rms_mm": float(np.sqrt(np.mean(sigma_d[~excluded] ** 2)) * 1e3),
        "tolerance_mm": tol[0],
        "tolerance_source": tol[1],
        "tolerance_against": "design" if has_design else "best-fit surface (no design given)",
    }


def _zones(ref: shell_reference.Reference, robust: shell_fit.RobustFit, az: np.ndarray, names: np.ndarray,
           throat_height):
    """The zones of deformation (the reference's confirmed features,
    :func:`pipeline.core.shell.zones.deformation_zones`) with their tests against the shared errors, their
    heights also above the base where the design's throat height is given (else None)."""
    zone, zones = shell_zones.deformation_zones(ref.zones, robust.d, robust.sigma, az, robust.z, names)
    for group, test in zip(ref.zones, ref.zone_tests):
        zones[zone[group[0]] - 1] |= {"mean_sigma_mm": test["mean_sigma_mm"], "statistic": test["statistic"]}
    for record in zones:
        for name in ("height_min", "height_max", "centre_height", "peak_height"):
            record[f"{name}_above_base_m"] = (record[f"{name}_m"] + float(throat_height)
                                              if throat_height is not None else None)
    return zone, zones


def _warn_unconverged(robust: shell_fit.RobustFit, dev: shell_fit.PointDeviations):
    gh = robust.fit.convergence
    if not gh.converged:
        log.warning("fit: the Gauss-Helmert adjustment did not converge in %d iterations (last step %.3g; %s)",
                    gh.iterations, gh.last_step, gh.criterion)
    others = [name for name, c in (("outlier rounds", robust.convergence), ("corrections", dev.convergence),
                                   ("orthogonal distances", robust.distance_convergence)) if not c.converged]
    if others:
        log.warning("fit: not converged: %s (shape.json: convergence)", ", ".join(others))


def _check_against_design(r: float, design, meridian):
    """A fitted throat radius that differs from the design's by more than :data:`DESIGN_RADIUS_SHARE` is
    not a deformation but a wrong scale (or the design of another tower): a PipelineError saying so."""
    design_r = design.throat_radius
    if design_r is None and meridian[1] is not None:
        design_r = float(np.min(meridian[1]))
    if design_r is None or abs(r / design_r - 1.0) <= DESIGN_RADIUS_SHARE:
        return
    raise PipelineError(f"the fitted throat radius {r:.4g} m is {r / design_r:.3g} times the design's {design_r:g} m: "
                        "no shell deforms so; the block's scale is wrong (check the units and values of "
                        "distances.csv or control.csv) or [design] describes another tower", file="project.toml",
                        column="design.throat_radius", value=design_r)


def _local_gauges(settings, params: np.ndarray, z: np.ndarray) -> dict:
    """The gauges and limits of the local imperfections, with where each comes from (docs/fit.md)."""
    design, tol = settings.design, settings.tolerance
    r_fit, c_fit = float(params[3]), float(params[4])
    r = float(design.throat_radius) if design.throat_radius is not None else r_fit
    r_text = "the design throat radius" if design.throat_radius is not None else "the fitted throat radius"
    if design.wall_thickness is not None:
        t, t_text = float(design.wall_thickness), "the design wall thickness ([design] wall_thickness)"
    else:
        t = 2.0 * r * shell_local.THICKNESS_OF_DIAMETER
        t_text = "no wall thickness given: t = D/600 of the throat diameter (the typical ratio of cooling-tower shells)"
    ends = (design.bottom_height, design.top_height, design.throat_height)
    zz = (np.array(ends[:2], float) - float(ends[2]) if None not in ends else np.array([z.min(), z.max()]))
    length = float(np.ptp(shell_local.meridian_arc(zz, r_fit, c_fit)))
    gx, gth = shell_local.default_gauges(r, t, length)
    u0 = shell_local.U0_MAX[tol.local_quality_class]
    meridian = float(tol.local_gauge_m) if tol.local_gauge_m is not None else gx
    ring = float(tol.local_ring_gauge_m) if tol.local_ring_gauge_m is not None else gth
    en = f"EN 1993-1-6:2007 8.4.4 (2) with r = {r:.2f} m ({r_text}), t = {t:.3f} m ({t_text})"
    given = "project.toml [tolerance] {}"
    if tol.local_limit_mm is not None:
        limits = (float(tol.local_limit_mm),) * 2
        limit_source = tol.local_source or given.format("local_limit_mm")
    else:
        limits = (u0 * meridian * 1e3, u0 * ring * 1e3)
        limit_source = (f"default: U_0,max = {u0:g} (EN 1993-1-6:2007 Table 8.4, fabrication tolerance quality class "
                        f"{tol.local_quality_class}) times the gauge; configurable in [tolerance]")
    slope = float(tol.slope_change_limit_percent)
    return {"gauge_meridian_m": meridian, "gauge_ring_m": ring,
            "gauge_meridian_source": (given.format("local_gauge_m") if tol.local_gauge_m is not None else
                                      f"default: l_gx = 4 sqrt(r t), {en}"),
            "gauge_ring_source": (given.format("local_ring_gauge_m") if tol.local_ring_gauge_m is not None else
                                  f"default: l_gtheta = 2.3 (l^2 r t)^(1/4), at most r, with l = {length:.1f} m the "
                                  f"meridional length of the shell (EN 1993-1-6:2007 8.4.4 (2)); r, t as for the "
                                  f"meridian gauge"),
            "en_gauges_m": {"meridian": gx, "ring": gth}, "radius_m": r, "thickness_m": t, "meridian_length_m": length,
            "quality_class": tol.local_quality_class, "u0_max": u0,
            "limit_meridian_mm": limits[0], "limit_ring_mm": limits[1], "limit_source": limit_source,
            "slope_change_limit_percent": slope, "slope_change_limit_deg": float(np.degrees(np.arctan(slope / 100))),
            "slope_change_source": ("project.toml [tolerance] slope_change_limit_percent" if slope != 1.5 else
                                    "default: 1.5 % (Gould & Kraetzig, Cooling Tower Structures: local change of the "
                                    "meridian slope when correcting drift)")}


def _local_largest(names, az, z, value, sigma, throat_height, scale: float) -> list[dict]:
    """The largest |values| with their place (shape.json ``local.largest``), ``scale`` from m or rad."""
    return [{"point": str(names[i]), "azimuth_deg": float(az[i]), "height_m": float(z[i]),
             "height_above_base_m": float(z[i] + throat_height) if throat_height is not None else None,
             "value": float(value[i] * scale), "sigma": float(sigma[i] * scale)}
            for i in shell_local.largest(value, sigma)]


def _feature_gauges(loc: shell_local.LocalImperfections, robust: shell_fit.RobustFit, ref: shell_reference.Reference,
                    az: np.ndarray, block: dict, zone: np.ndarray, zones: list[dict], names: np.ndarray) -> list[dict]:
    """shape.json ``local.features``: each zone of deformation gauged at its peak target with gauges from the
    standard one to its own span (:func:`pipeline.core.shell.local.features_gauged`); the chord limits scale with
    the gauge as EN 1993-1-6's (``U_0 l_g``), the slope change's does not."""
    params = robust.fit.params
    members = shell_zones.split_groups(zone - 1)  # zone k's targets, ascending, at k - 1 (every zone has targets)
    group = [members[record["zone"] - 1] for record in zones]
    # each peak looked up among its zone's targets only (not among every target's name)
    centres = [int(g[np.asarray(names[g]).astype(str) == str(record["peak_point"])][0])
               for g, record in zip(group, zones)]
    gauged = shell_local.features_gauged(az, robust.z, robust.d, ~robust.excluded, params[3], params[4], centres,
                                         group, block["gauge_meridian_m"], block["gauge_ring_m"], loc.meridian_key,
                                         loc.ring_key, ref.propagation.row_variances)
    out = []
    for record, g in zip(zones, gauged):
        listed = lambda a, scale=1e3: [None if not np.isfinite(v) else float(v * scale) for v in a]  # noqa: E731
        out.append({
            "zone": int(record["zone"]), "peak_point": str(record["peak_point"]),
            "meridian": {"gauge_m": listed(g.meridian_length_m, 1.0), "value_mm": listed(g.meridian),
                         "sigma_mm": listed(g.sigma_meridian),
                         "limit_mm": listed(g.meridian_length_m / block["gauge_meridian_m"]
                                            * block["limit_meridian_mm"], 1.0)},
            "ring": {"gauge_m": listed(g.ring_length_m, 1.0), "value_mm": listed(g.ring),
                     "sigma_mm": listed(g.sigma_ring),
                     "limit_mm": listed(g.ring_length_m / block["gauge_ring_m"] * block["limit_ring_mm"], 1.0)},
            "slope_change": {"gauge_m": listed(g.meridian_length_m, 1.0),
                             "value_deg": listed(g.slope_change, 180 / np.pi),
                             "sigma_deg": listed(g.sigma_slope_change, 180 / np.pi),
                             "limit_deg": [block["slope_change_limit_deg"]] * len(g.meridian_length_m)}})
    return out


def _local(points: pd.DataFrame, robust: shell_fit.RobustFit, ref: shell_reference.Reference, sigma: TargetCovariance,
           az: np.ndarray, settings, throat_height, zone: np.ndarray, zones: list[dict]) -> tuple[pd.DataFrame, dict]:
    """fit/local.parquet (one row per target) and shape.json ``local`` (:mod:`pipeline.core.shell.local`), the
    sigmas with the targets' shared errors; ``local.features``: the zones of deformation ``zones`` (each target's
    ``zone``) gauged to their size (:func:`_feature_gauges`)."""
    params = robust.fit.params
    block = _local_gauges(settings, params, robust.z)
    loc = shell_local.local_imperfections(az, robust.z, robust.d, ~robust.excluded, params[3], params[4],
                                          block["gauge_meridian_m"], block["gauge_ring_m"],
                                          ref.propagation.row_variances)
    confidence = settings.tolerance.confidence
    names = points["point"].to_numpy()
    columns = {"point": points["point"].astype(str).array, "azimuth_deg": az, "height_m": robust.z}
    quantities = (("meridian", loc.meridian, loc.sigma_meridian, 1e3, block["limit_meridian_mm"], loc.meridian_reason),
                  ("ring", loc.ring, loc.sigma_ring, 1e3, block["limit_ring_mm"], loc.ring_reason),
                  ("slope_change", loc.slope_change, loc.sigma_slope_change, 180 / np.pi,
                   block["slope_change_limit_deg"], loc.slope_reason))
    counts, listed = {}, {}
    for name, value, sigma, scale, limit, reason in quantities:
        unit = "deg" if name == "slope_change" else "mm"
        above, possibly, k = shell_fit.exceedance(value * scale, sigma * scale, limit, confidence)
        columns |= {f"{name}_{unit}": value * scale, f"sigma_{name}_{unit}": sigma * scale,
                    f"{name}_above_limit": above, f"{name}_possibly_above_limit": possibly,
                    f"{name}_reason": pd.array(reason, dtype="string")}
        reasons = pd.Series(reason[np.isnan(value)]).value_counts()
        counts[name] = {"determinable": int(np.isfinite(value).sum()), "above_limit": int(above.sum()),
                        "possibly_above_limit": int(possibly.sum()),
                        "significant_3_sigma": int(np.sum(np.abs(value) > 3 * sigma)),
                        "sigma_median": float(np.nanmedian(sigma) * scale) if np.isfinite(value).any() else None,
                        "resolves_limit": bool(np.isfinite(value).any() and k * np.nanmedian(sigma) * scale < limit),
                        "not_determinable": {str(text): int(c) for text, c in reasons.items()}}
        listed[name] = _local_largest(names, az, robust.z, value, sigma, throat_height, scale)
    for entry in listed["slope_change"]:
        entry["percent"] = float(100 * np.tan(np.radians(entry["value"])))
    block |= {"confidence": confidence, "k": k, "counts": counts, "largest": listed,
              "features": _feature_gauges(loc, robust, ref, az, dict(block), zone, zones, names),
              "feature_rule": FEATURE_GAUGE_RULE,
              "units": "meridian, ring: mm, outward positive (a dent is negative); slope_change: deg",
              "rule": LOCAL_RULE}
    return pd.DataFrame(columns), block


def _precision_record(sigma: TargetCovariance, judged: Propagation, has_design: bool, on_shell: np.ndarray,
                      params: np.ndarray, datum: dict | None) -> dict:
    """The shape's precision with the shared errors: the block's scale, its effect on the throat radius, and the
    part of the design deviations (or of the deviations) every target shares (the sigma of their mean)."""
    scale = None if datum is None else datum.get("scale_sigma_ppm")
    record = {"scale_sigma_ppm": scale,
              "scale_sigma_throat_radius_mm": None if scale is None else float(scale * 1e-6 * params[3] * 1e3),
              "scale_from": None if datum is None else datum.get("scale_from"),
              "scale_distances": [] if datum is None else datum.get("distances", []),
              "scale_rests_on_weak_targets": bool(datum and datum.get("scale_rests_on_weak_targets")),
              "shared_modes": int(sigma.n_modes),
              "shared_deviation_sigma_mm": shell_precision.mean_sigma(judged, on_shell) * 1e3,
              "shared_deviation_of": "design deviations" if has_design else "deviations from the best fit",
              "covariance": ("the targets' 3x3 blocks with the block's shape modes, datum and scale "
                             "(calibrate/shape_modes.parquet, datum_modes.parquet)" if sigma.n_modes else
                             "the targets' 3x3 blocks taken as independent (no shared modes written)")}
    if datum and datum.get("warnings"):
        record["warnings"] = list(datum["warnings"])
    return record


def _reference_record(ref: shell_reference.Reference, names: np.ndarray, on_shell: np.ndarray) -> dict:
    """shape.json ``reference``: how the reference surface was found and what it left out."""
    return {"rule": shell_reference.__doc__.split("\n\n")[0].replace("\n", " "),
            "points_in_fit": int(ref.used.sum()), "points_on_shell": int(on_shell.sum()),
            "points_left_out": int((on_shell & ~ref.used).sum()),
            "zones_left_out": len(ref.zones), "taken_back": ref.rejected, "rounds": ref.rounds,
            "broke_down": ref.broke_down, "breakdown_share": shell_reference.MAX_FEATURE_SHARE,
            "seed_sigma": shell_reference.SEED_SIGMA, "grow_sigma": shell_reference.GROW_SIGMA,
            "zone_test_sigma": shell_reference.ZONE_TEST_SIGMA,
            "global_form_harmonics": list(shell_reference.HARMONICS)}


def _tolerance_zones(deviations: pd.DataFrame, robust: shell_fit.RobustFit, judged: Propagation, tol: float,
                     k: float) -> tuple[np.ndarray, list, list]:
    """The groups of targets beyond or possibly beyond the tolerance (:func:`pipeline.core.shell.zones.flagged_groups`),
    each judged with the errors its targets share: a group with a target beyond is a zone (one such target alone
    is an isolated one, marked so); a group of possibly-beyond targets only is a zone where it has two or more and
    its mean deviation exceeds :data:`pipeline.core.shell.reference.ZONE_TEST_SIGMA` of its sigma, else it is a
    pattern of the network's errors, or one target to check (``rejected``).  Returns each target's zone (-1
    none; numbered by decreasing peak), the zones' tests and the rejected groups' tests."""
    design = deviations["design_deviation_mm"].astype(float).to_numpy()
    against_design = np.isfinite(design).any()
    value = (design if against_design else deviations["deviation_mm"].to_numpy(float)) / 1e3
    s = (deviations["sigma_design_deviation_mm"].astype(float).to_numpy() if against_design
         else deviations["sigma_deviation_mm"].to_numpy(float)) / 1e3
    keep = ~robust.excluded
    resolved = bool(keep.any() and k * np.nanmedian(s[keep]) * 1e3 < tol)
    groups, above, _, _ = shell_zones.flagged_groups(value, s, deviations["exceeds_tolerance"].to_numpy(bool),
                                                     deviations["possibly_beyond_tolerance"].to_numpy(bool),
                                                     resolved, robust.neighbours, keep)
    groups = sorted(groups, key=lambda g: -np.max(np.abs(value[g])))
    tests = shell_zones.mean_tests(groups, value, judged)
    label, zones, rejected = np.full(len(value), -1, np.int64), [], []
    names = deviations["point"].to_numpy()
    for g, t in zip(groups, tests):
        certain = bool(above[g].any())
        if certain or (len(g) > 1 and t["statistic"] >= shell_reference.ZONE_TEST_SIGMA):
            label[g] = len(zones) + 1
            zones.append({"zone": len(zones) + 1, "beyond": certain, "isolated": len(g) == 1} | t)
        else:  # one target possibly beyond is no zone (an isolated target, to check), nor a pattern of the errors
            rejected.append(t | {"points": [str(p) for p in names[g]],
                                 "why": "one target: isolated, check" if len(g) == 1 else
                                        "a pattern of the network's errors: its mean is within its sigma"})
    return label, zones, rejected


def _tolerance_record(deviations: pd.DataFrame, robust: shell_fit.RobustFit, judged: Propagation, tol: float,
                      confidence: float) -> dict:
    """shape.json's tolerance entries: the counts, the rule, and the zones judged with the shared errors (their
    number for each target in ``deviations['tolerance_zone']``)."""
    k = shell_fit.exceedance([], [], 0.0, confidence)[2]
    deviations["tolerance_zone"], zones, not_zones = _tolerance_zones(deviations, robust, judged, tol, k)
    return {
        "points_beyond_tolerance": int(deviations["exceeds_tolerance"].sum()),
        "points_possibly_beyond_tolerance": int(deviations["possibly_beyond_tolerance"].sum()),
        "tolerance_confidence": confidence, "tolerance_k": k,
        "tolerance_rule": ("beyond: |deviation| - k sigma > tolerance (exceeded at the one-sided confidence); "
                           "possibly beyond: the tolerance within |deviation| -+ k sigma"),
        "tolerance_zones": zones, "tolerance_groups_not_zones": not_zones,
        "tolerance_zone_rule": ("connected groups of targets beyond or possibly beyond the tolerance (possibly beyond "
                                "counted where the survey resolves the tolerance and the deviation is beyond 3 sigma); "
                                "a group with a target beyond is a zone, one of possibly-beyond targets only where it "
                                f"has two or more and its mean deviation exceeds {shell_reference.ZONE_TEST_SIGMA:g} "
                                "of its sigma with the errors its targets share"),
    }


def _isolated(ref: shell_reference.Reference, robust: shell_fit.RobustFit, names: np.ndarray, az: np.ndarray) -> list:
    """Targets on the shell beyond the zones' seed level that are in no zone: one target, to be checked."""
    in_zone = np.zeros(len(names), bool)
    for g in ref.zones:
        in_zone[g] = True
    with np.errstate(invalid="ignore"):
        lone = ~robust.excluded & ~in_zone & (np.abs(ref.residual) > shell_reference.SEED_SIGMA * ref.sigma_d)
    return [{"point": str(names[i]), "deviation_mm": float(robust.d[i] * 1e3), "sigma_mm": float(ref.sigma_d[i] * 1e3),
             "azimuth_deg": float(az[i]), "height_m": float(robust.z[i])} for i in np.flatnonzero(lone)]


def run(inputs: dict, max_iterations: int = hb.MAX_ITERATIONS) -> dict:
    """Fit the shell and compute the deviations.

    ``inputs``: ``points`` (calibrate/points.parquet), ``stations``, ``datum_kind``, ``settings``
    (:class:`pipeline.io.settings.Settings`), ``design_table`` (height_m, radius_m, or None), ``covariance``
    (:class:`pipeline.core.shell.correlated.TargetCovariance`; absent: the targets' blocks taken as independent) and
    ``datum_covariance`` (calibrate's summary record of the scale, or None).
    Returns ``{"shape": dict, "deviations": DataFrame, "local": DataFrame, "neighbours": DataFrame}``
    (``fit/local.parquet``: the local imperfections, :func:`_local`; ``fit/neighbours.parquet``:
    :func:`neighbour_table`).
    """
    start = time.perf_counter()
    settings, points, stations = inputs["settings"], inputs["points"], inputs["stations"]
    design, table = settings.design, inputs.get("design_table")
    meridian = (table["height_m"].to_numpy(), table["radius_m"].to_numpy()) if table is not None else (None, None)
    X = np.ascontiguousarray(points[["X", "Y", "Z"]].to_numpy(float))  # row by row, as the kernels read them
    cov = point_covariance_matrices(points)
    sigma = inputs.get("covariance") or TargetCovariance.independent(cov)
    k = settings.fit.outlier_k
    try:
        robust = shell_fit.robust_fit(X, cov, k, max_iterations=max_iterations)
        ref = shell_reference.reference_fit(X, cov, sigma, ~robust.excluded, robust.neighbours, robust.fit,
                                            max_iterations)
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise PipelineError(f"no hyperboloid of revolution fits the {len(X)} calibrated points ({exc}): is this "
                            "a cooling tower survey?", file="calibrate/points.parquet") from None
    robust = shell_fit.on_reference(robust, ref, X)
    params, axis, centre = robust.fit.params, robust.fit.axis, robust.fit.params[0:3]
    _check_against_design(params[3], design, meridian)
    dev = shell_fit.point_deviations(X, cov, params, robust.rho, robust.z)
    centres = dict(zip(stations["station"], stations[["Xc", "Yc", "Zc"]].to_numpy(float)))
    names = points["point"].to_numpy()
    u, text = shell_frame.azimuth_reference(settings.fit, X, names, centres, centre, axis)
    clockwise = settings.fit.azimuth_sense == "clockwise"
    az = shell_frame.azimuths(X, centre, axis, u, clockwise)
    design_radial, design_dev = shell_fit.design_deviations(design, robust.rho, robust.z, *meridian)
    # what the tolerance is judged against, propagated: the design deviations (else those from the best fit)
    judged = (Propagation(shell_precision.design_field(X, params, design, *meridian), sigma, ref.gain)
              if design_dev is not None else ref.propagation)
    design_sigma = np.sqrt(judged.variances()) if design_dev is not None else None
    tol = shell_fit.tolerance(settings.tolerance, design)
    zone, zones = _zones(ref, robust, az, names, design.throat_height)
    confidence = settings.tolerance.confidence
    deviations = _deviation_table(points, X, robust, dev, az, design_radial, design_dev, design_sigma, tol[0],
                                  confidence, design.throat_height, zone, ref.used)
    shape = _shape_record(points, robust, dev, k, {"u": u, "text": text, "clockwise": clockwise,
                                                   "north": settings.fit.north_azimuth_deg}, tol,
                          design_dev is not None, ref.gain.cov)
    keep = ~robust.excluded
    radial = Propagation(shell_precision.radial_field(X, params), sigma, ref.gain)
    shape |= _tolerance_record(deviations, robust, judged, tol[0], confidence) | {
        "axis_tilt": (shell_frame.axis_tilt(params, ref.gain.cov, design, robust.z[keep], u, clockwise)
                      if inputs.get("datum_kind") == "control" else dict(FREE_NETWORK)),
        "rings": shell_frame.ring_fits(az, robust.z, dev.radial * 1e3, keep, RING_BANDS,
                                       lambda W: radial.covariance(W) * 1e6),
        "deformation_zones": zones,
        "deformation_zone_rule": shell_reference.zone_rule(),
        "isolated_targets": _isolated(ref, robust, names, az),
        "reference": _reference_record(ref, names, keep),
        "precision": _precision_record(sigma, judged, design_dev is not None, keep, params,
                                       inputs.get("datum_covariance")),
        "time_s": time.perf_counter() - start,
    }
    shape["scale_sigma_ppm"] = shape["precision"]["scale_sigma_ppm"]
    shape |= shell_fit.edge_radii(params, design, *meridian)
    shape["design"] = ({"shape": design.shape, "placement": "design throat on the reference's throat centre X0, "
                        "design axis on its axis (the best fit outside the zones of deformation)"}
                       if design_dev is not None else None)
    local, shape["local"] = _local(points, robust, ref, sigma, az, settings, design.throat_height, zone, zones)
    _warn_unconverged(robust, dev)
    if ref.broke_down:
        log.warning("fit: the zones of deformation cover more than %.0f %% of the shell: the reference is the fit "
                    "of every target, and the deformation pulls it", 100 * shell_reference.MAX_FEATURE_SHARE)
    return {"shape": shape, "deviations": deviations, "local": local,
            "neighbours": neighbour_table(points["point"], robust.neighbours)}


def neighbour_table(names: pd.Series, neighbours: np.ndarray) -> pd.DataFrame:
    """``fit/neighbours.parquet``: per target (``point``, the rows of ``deviations.parquet``) the row numbers of its
    nearest targets on the shell, itself first (``n0``, ``n1``, ...): the neighbours every zone of the fit and of
    the assess stage is grouped on (:func:`pipeline.core.shell.zones.shell_neighbours`)."""
    table = pd.DataFrame(np.asarray(neighbours), columns=[f"n{j}" for j in range(np.shape(neighbours)[1])])
    return pd.concat([pd.DataFrame({"point": names.astype(str).array}), table], axis=1)


def main(project_dir: Path, build_dir: Path, max_iterations: int = hb.MAX_ITERATIONS) -> dict:
    """Read, fit, write ``<build>/fit/shape.json``, ``local.parquet``, ``neighbours.parquet`` and
    ``deviations.parquet`` (all or none)."""
    inputs = read_inputs(project_dir, build_dir)
    out = run(inputs, max_iterations)
    record = provenance(STAGE, inputs["inputs"])
    folder = BuildPaths(build_dir).fit
    with StageOutputs(folder.folder, record, last=folder.deviations.name) as files:
        files.json(folder.shape.name, out["shape"] | {"provenance": record})
        files.parquet(folder.local.name, out["local"])
        files.parquet(folder.neighbours.name, out["neighbours"])
        files.parquet(folder.deviations.name, out["deviations"])
    s = out["shape"]
    log.info("fit: r %.4f m, c %.3f m, sigma0 %.3f, %d iterations%s, %d of %d points excluded (isolated), RMS "
             "deviation %.1f mm (sigma %.1f mm), %d beyond the %.0f mm tolerance, %d zones of deformation", s["r"],
             s["c"], s["sigma0"], s["iterations"], "" if s["converged"] else " (not converged)",
             len(s["points_excluded"]), s["points"], s["deviation_rms_mm"], s["sigma_deviation_rms_mm"],
             s["points_beyond_tolerance"], s["tolerance_mm"], len(s["deformation_zones"]))
    return out
