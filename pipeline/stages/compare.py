"""Stage compare: this survey against the previous epoch of the same tower (beyond the paper).

Reads ``<build>/calibrate/`` of this epoch and ``calibrate/`` and ``fit/`` of the previous one (built
beside this build folder, in the folder bearing the previous project folder's name: CONTRACT.md), and the
``[monitoring]`` settings; the congruence test is :mod:`pipeline.core.epochs.congruence`.  Writes
``<build>/compare/``: displacements.parquet (one row per target measured in both epochs), summary.json
(the tests) and history.parquet (every target's movement since the first epoch of the chain of
previous epochs, carried on from the earlier epoch's own comparison).  Conventions: displacements are
later minus earlier, in the earlier epoch's frame after the datum transformation, mm; the normal is the
earlier epoch's best-fit shell's, outward.
"""

from __future__ import annotations

import datetime
import logging
import time
from pathlib import Path

import numpy as np
import pandas as pd

from ..assess.statistics import judged
from ..core.epochs import congruence
from ..core.epochs.datum_check import datum_check
from ..core.shell import frame as shell_frame
from ..core.shell import hyperboloid as hb
from ..errors import PipelineError
from ..io.epochs import epoch_chain, previous_folder
from ..io.paths import BuildPaths
from ..io.settings import load_settings
from ..io.blocks import shape_modes_matrix
from ..io.tables import (StageOutputs, point_covariance_matrices, provenance, read_json, read_parquet,
                         read_provenance)

log = logging.getLogger("pipeline.compare")

STAGE = "compare"
SETTINGS = ("project", "monitoring")  # the tables of project.toml this stage reads
MIN_COMMON = 10  # fewer common targets cannot say whether the tower moved
ZONE_SECTOR_DEG = 45.0  # the zones of the localisation: sectors of this width (from azimuth 0) ...
ZONE_BANDS = 3  # ... times this many height bands of equal target counts


def previous_build(project_dir: Path, build_dir: Path, previous: str) -> tuple[Path, Path]:
    """The previous epoch's project folder and its build folder (beside this one, by its folder's name)."""
    folder = previous_folder(project_dir, previous)
    return folder, Path(build_dir).resolve().parent / folder.name


def _epoch(points: pd.DataFrame, summary: dict, prefix: str, modes: pd.DataFrame | None) -> congruence.Epoch:
    V = None if modes is None or not prefix else shape_modes_matrix(modes.loc[points.index])
    return congruence.Epoch(points[["X", "Y", "Z"]].to_numpy(float), point_covariance_matrices(points, prefix),
                            float(summary["sigma0"]), float(summary["redundancy"]), V)


def _history_of(build: BuildPaths, settings) -> pd.DataFrame | None:
    """The earlier epoch's history, where it has a previous epoch itself (not a history left from one)."""
    path = build.compare.history
    return read_parquet(path) if settings.monitoring.previous is not None and path.is_file() else None


def _modes(folder) -> pd.DataFrame | None:
    """The block's shape modes by point, where the calibrate stage wrote them."""
    path = folder.shape_modes
    return read_parquet(path).set_index("point") if path.is_file() else None


def covariance_prefix(*points: pd.DataFrame) -> str:
    """"shape_": both blocks wrote their shape covariances (datum and scale removed); else "" (the full
    3x3 covariances, which keep each epoch's datum and scale: sigmas on the safe side)."""
    return "shape_" if all("shape_cov_XX" in p.columns for p in points) else ""


def read_inputs(project_dir: Path, build_dir: Path) -> dict:
    """Both epochs' calibrated targets, summaries and fits, and the settings."""
    settings = load_settings(Path(project_dir) / "project.toml", SETTINGS)
    previous = settings.monitoring.previous
    if previous is None:
        raise PipelineError("has no [monitoring] previous: nothing to compare with", file="project.toml",
                            column="monitoring.previous")
    epoch_chain(project_dir)  # the chain of epochs: no cycle, every one a project folder dated before the next
    prev_dir, prev_build = previous_build(project_dir, build_dir, previous)
    here, there = BuildPaths(build_dir), BuildPaths(prev_build)
    previous_settings = load_settings(prev_dir / "project.toml", SETTINGS)
    return {"settings": settings, "previous_settings": previous_settings,
            "points": read_parquet(here.calibrate.require().points), "summary": read_json(here.calibrate.summary),
            "modes": _modes(here.calibrate), "previous_modes": _modes(there.calibrate),
            "previous_points": read_parquet(there.calibrate.require().points),
            "previous_summary": read_json(there.calibrate.summary),
            "previous_shape": read_json(there.fit.require().shape), "shape": read_json(here.fit.require().shape),
            "previous_deviations": read_parquet(there.fit.deviations), "deviations": read_parquet(here.fit.deviations),
            "previous_history": _history_of(there, previous_settings),
            "previous_inputs": read_provenance(there.calibrate.points)["inputs"],
            "inputs": read_provenance(here.calibrate.points)["inputs"]}


def zones_of(azimuth_deg: np.ndarray, height_m: np.ndarray) -> np.ndarray:
    """A zone label per target for the localisation (sectors of :data:`ZONE_SECTOR_DEG` times
    :data:`ZONE_BANDS` height bands): neighbouring targets that a movement of part of the shell moves together.
    A target without a place (not in the earlier fit) is a zone of its own."""
    sector = np.floor(np.nan_to_num(azimuth_deg) % 360.0 / ZONE_SECTOR_DEG).astype(int)
    edges = np.nanquantile(height_m, np.linspace(0, 1, ZONE_BANDS + 1)[1:-1])
    band = np.searchsorted(edges, np.nan_to_num(height_m))
    label = sector * ZONE_BANDS + band
    lost = np.isnan(azimuth_deg) | np.isnan(height_m)
    label[lost] = 1000 + np.flatnonzero(lost)
    return label


def history(previous: pd.DataFrame | None, table: pd.DataFrame, epochs: tuple[str, str], years: float) -> pd.DataFrame:
    """The movement of every target measured in every epoch of the chain since the first, one row per target
    and epoch: ``point``, ``epoch``, ``years`` (since the first epoch), ``displacement_normal_mm`` and its
    ``sigma_mm`` (a target missing from an epoch has no movement since the first and is left out after it).

    The earlier epoch's history (its own comparison with its previous epoch) is carried on; this
    comparison's normal displacement is added to each target's last value, the variances added (the
    comparisons are taken as independent: they share an epoch, so this is on the safe side).  Without
    an earlier history the chain starts at the earlier epoch, at zero.
    """
    earlier, later = epochs
    if previous is None or previous.empty:
        previous = pd.DataFrame({"point": table["point"], "epoch": earlier, "years": 0.0,
                                 "displacement_normal_mm": 0.0, "sigma_mm": 0.0})
    last = previous[previous["epoch"] == earlier].set_index("point")
    start = float(last["years"].max()) if len(last) else 0.0
    here = table.set_index("point")
    base = last.reindex(here.index)
    known = base["displacement_normal_mm"].notna().to_numpy()
    rows = pd.DataFrame({"point": here.index[known], "epoch": later, "years": start + years,
                         "displacement_normal_mm": (base["displacement_normal_mm"]
                                                    + here["displacement_normal_mm"])[known],
                         "sigma_mm": np.hypot(base["sigma_mm"], here["sigma_displacement_normal_mm"])[known]})
    return pd.concat([previous, rows.reset_index(drop=True)], ignore_index=True)


def tilt_change(before: dict | None, after: dict | None, years: float) -> dict:
    """The change of the lean between the epochs (``compare/summary.json`` ``tilt_change``): the difference of the
    two epochs' lean vectors (``fit/shape.json`` ``axis_tilt``, mm per m in the control frame both share), its
    size and sigma (the epochs' errors independent: their covariances add), the direction it leans further
    towards, and the rate; not determinable unless both epochs have a vertical (control in a levelled frame)."""
    if not (before and after and before.get("determinable") and after.get("determinable")):
        return {"determinable": False, "reason": "the lean needs control in a levelled frame in both epochs"}
    change = np.subtract(after["lean_vector_mm_per_m"], before["lean_vector_mm_per_m"])
    C = np.add(after["lean_covariance"], before["lean_covariance"])
    size = float(np.linalg.norm(change))
    unit = change / size if size > 0 else np.array([1.0, 0.0])
    sigma = float(np.sqrt(max(unit @ C @ unit, 0.0)))
    return {"determinable": True, "change_mm_per_m": size, "sigma_change_mm_per_m": sigma,
            "change_vector_mm_per_m": change.tolist(), "change_covariance": C.tolist(),
            "tilt_before_mm_per_m": before["tilt_mm_per_m"], "tilt_after_mm_per_m": after["tilt_mm_per_m"],
            "rate_mm_per_m_per_year": size / years if years > 0 else None,
            "frame": "object X, Y of the control frame (both epochs')"}


SIDE_BY_SIDE = ("r", "sigma_r", "c", "sigma_c", "X0", "Y0", "Z0", "sigma0", "points", "tolerance_mm",
                "points_beyond_tolerance", "deviation_rms_mm")


def epoch_record(shape: dict, deviations: pd.DataFrame) -> dict:
    """What the report sets side by side of two epochs (``compare/summary.json`` ``side_by_side``): the fitted
    parameters with their sigmas, the counts against the tolerance, the RMS deviation, the lean and the rings'
    centre offsets and ovalization (from each epoch's ``fit/shape.json``), the rings' heights also above the base
    (``above_base_from_m``, ``above_base_to_m``; None without the design's throat height)."""
    tilt = shape.get("axis_tilt") or {}
    offset = shell_frame.throat_above_base(deviations["height_above_base_m"], deviations["height_m"])
    rings = [{k: ring.get(k) for k in ("z_from_m", "z_to_m", "ovalization_mm", "sigma_ovalization_mm",
                                       "centre_offset_mm", "sigma_centre_offset_mm")}
             | {"above_base_from_m": None if offset is None else ring["z_from_m"] + offset,
                "above_base_to_m": None if offset is None else ring["z_to_m"] + offset}
             for ring in shape.get("rings", [])]
    return {k: shape.get(k) for k in SIDE_BY_SIDE} | {
        "lean_mm_per_m": tilt.get("tilt_mm_per_m"), "sigma_lean_mm_per_m": tilt.get("sigma_tilt_mm_per_m"),
        "lean_azimuth_deg": tilt.get("lean_azimuth_deg"), "rings": rings}


def _epochs_record(inputs: dict, years: float) -> dict:
    """The two epochs as the report sets them side by side, the earlier one's provenance, the change of the lean."""
    return {"previous_inputs": inputs["previous_inputs"],
            "side_by_side": {"previous": epoch_record(inputs["previous_shape"], inputs["previous_deviations"]),
                             "this": epoch_record(inputs["shape"], inputs["deviations"])},
            "tilt_change": tilt_change(inputs["previous_shape"].get("axis_tilt"), inputs["shape"].get("axis_tilt"),
                                       years)}


def judged_deviation(deviations: pd.DataFrame, points) -> np.ndarray:
    """Each of ``points``' deviation in ``deviations`` (mm, one epoch's ``fit/deviations.parquet``) as its tolerance
    is judged: from the design where the epoch has one, else from its best fit; NaN where the epoch has none."""
    return judged(deviations.set_index("point").reindex(points))[0]


def _years(epoch: str, previous: str) -> float:
    days = (datetime.date.fromisoformat(epoch) - datetime.date.fromisoformat(previous)).days
    return days / 365.25


def run(inputs: dict) -> dict:
    """Compare the epochs; returns ``{"displacements": DataFrame, "summary": dict}``."""
    start = time.perf_counter()
    mon = inputs["settings"].monitoring
    late_pts = inputs["points"].set_index("point")
    early_pts = inputs["previous_points"].set_index("point")
    common = early_pts.index.intersection(late_pts.index)
    if len(common) < MIN_COMMON:
        raise PipelineError(f"only {len(common)} target(s) are in both epochs ({MIN_COMMON} needed): are the "
                            "target identifiers the same?", file="observations.csv", column="point")
    prefix = covariance_prefix(early_pts, late_pts)
    early = _epoch(early_pts.loc[common], inputs["previous_summary"], prefix, inputs["previous_modes"])
    late = _epoch(late_pts.loc[common], inputs["summary"], prefix, inputs["modes"])
    stable = None
    if mon.stable:
        unknown = [p for p in mon.stable if p not in common]
        if unknown:
            raise PipelineError("is not a target of both epochs", file="project.toml", column="monitoring.stable",
                                value=unknown[0])
        stable = np.isin(common, list(mon.stable))
    where = inputs["previous_deviations"].set_index("point").reindex(common)
    azimuth, height = where["azimuth_deg"].to_numpy(float), where["height_m"].to_numpy(float)
    params = np.array([inputs["previous_shape"][k] for k in hb.PARAMETERS])
    _, B, _ = hb.condition(early.X, params)
    normals = B / np.linalg.norm(B, axis=1, keepdims=True)
    result = congruence.compare(early, late, alpha=mon.alpha, alpha0=mon.alpha0, stable=stable,
                                zones=zones_of(azimuth, height))
    dn, sigma_n, mdd = congruence.normal_components(result, normals, mon.alpha0, mon.power)
    years = _years(inputs["settings"].project.epoch, inputs["previous_settings"].project.epoch)
    shape = inputs["previous_shape"]
    tower, tower_sigma = shell_frame.tower_components(early.X, result.d * 1e3, result.cov * 1e6, params[0:3],
                                                      hb.axis_direction(params[5], params[6]),
                                                      bool(shape["azimuth_clockwise"]))
    table = pd.DataFrame({
        "point": np.asarray(common, dtype=object),
        "dX_mm": result.d[:, 0] * 1e3, "dY_mm": result.d[:, 1] * 1e3, "dZ_mm": result.d[:, 2] * 1e3,
        "displacement_normal_mm": dn * 1e3, "sigma_displacement_normal_mm": sigma_n * 1e3,
        "test_statistic": result.statistic, "significant": result.significant, "mdd_mm": mdd * 1e3,
        "azimuth_deg": azimuth, "height_m": height,
        "rate_normal_mm_per_year": dn * 1e3 / years, "sigma_rate_normal_mm_per_year": sigma_n * 1e3 / years,
        **{f"displacement_{name}_mm": tower[:, k] for k, name in enumerate(shell_frame.TOWER_COMPONENTS)},
        **{f"sigma_displacement_{name}_mm": tower_sigma[:, k] for k, name in enumerate(shell_frame.TOWER_COMPONENTS)},
        "height_above_base_m": (where["height_above_base_m"].to_numpy(float) if "height_above_base_m" in where
                                else np.full(len(common), np.nan)),
        "deviation_previous_mm": judged_deviation(inputs["previous_deviations"], common),
        "deviation_mm": judged_deviation(inputs["deviations"], common),
        "datum": result.datum,
    })
    summary = {
        "epoch": inputs["settings"].project.epoch, "previous_epoch": inputs["previous_settings"].project.epoch,
        "years": years, "n_compared": int(len(common)), "n_significant": int(result.significant.sum()),
        "datum_points": int(result.datum.sum()),
        "global_test": {"statistic": result.first_statistic, "critical_value": result.first_critical,
                        "alpha": mon.alpha, "congruent": result.congruent,
                        "distribution": f"F({result.first_dof}, {result.dof})",
                        "after_localisation": {"statistic": result.global_statistic,
                                               "critical_value": result.global_critical}},
        "datum": ("the given stable targets ([monitoring] stable)" if stable is not None else
                  "the targets found stable by the test itself") +
                 " (S-transformation: both surveys brought into one frame on those targets, by shifts, rotations and scale, "
                 "with both epochs' shape modes)",
        "moved_out_of_datum": [str(common[k]) for k in result.removed],
        "targets_new": sorted(str(p) for p in late_pts.index.difference(early_pts.index)),
        "targets_lost": sorted(str(p) for p in early_pts.index.difference(late_pts.index)),
        "sigma0_pooled": result.s0_pooled, "redundancy_pooled": result.dof,
        "alpha0": mon.alpha0, "power": mon.power,
        "covariances": (f"shape covariances of both blocks (their datum and scale removed), with their "
                        f"{early.modes.shape[2] if early.modes is not None else 0} and "
                        f"{late.modes.shape[2] if late.modes is not None else 0} largest modes (the correlations "
                        "between targets they carry; the rest taken as zero)" if prefix else
                        "full 3x3 covariances (a block without shape covariances: each epoch's datum and scale "
                        "stay in every sigma, which is then on the safe side)"),
        "time_s": time.perf_counter() - start,
    }
    summary |= _epochs_record(inputs, years)
    summary["datum_check"] = datum_check(result.datum, azimuth, dn * 1e3, sigma_n * 1e3)
    chain = history(inputs["previous_history"], table, (summary["previous_epoch"], summary["epoch"]), years)
    summary["history_epochs"] = sorted(chain["epoch"].unique().tolist())
    return {"displacements": table, "summary": summary, "history": chain}


def main(project_dir: Path, build_dir: Path) -> dict:
    """Read, compare, write ``<build>/compare/`` (all or none)."""
    inputs = read_inputs(project_dir, build_dir)
    out = run(inputs)
    record = provenance(STAGE, inputs["inputs"])
    folder = BuildPaths(build_dir).compare
    with StageOutputs(folder.folder, record, last=folder.displacements.name) as files:
        files.json(folder.summary.name, out["summary"] | {"provenance": record})
        files.parquet(folder.history.name, out["history"])
        files.parquet(folder.displacements.name, out["displacements"])
    s = out["summary"]
    log.info("compare: %d targets in both epochs (%s to %s, %.1f years); global test %.2f against %.2f: %s; "
             "%d significant movements; datum %d targets", s["n_compared"], s["previous_epoch"], s["epoch"],
             s["years"], s["global_test"]["statistic"], s["global_test"]["critical_value"],
             "congruent" if s["global_test"]["congruent"] else "MOVED", s["n_significant"], s["datum_points"])
    return out
