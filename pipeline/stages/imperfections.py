"""The deviation field at an FE model's nodes: ``make imperfections NODES=<csv>`` (docs/fit.md, "The deviation
field at an FE model's nodes").

Reads ``<build>/fit/shape.json`` and ``fit/deviations.parquet`` and the engineer's nodes (a CSV of ``node, X,
Y, Z``: integer node numbers, metres in the Cartesian tower frame of :mod:`pipeline.core.shell.field`);
writes ``<build>/imperfections/nodes.csv`` (per node: the imperfection vector, the normal deviation, its
sigma, where the node is and its status), ``imperfection.inp`` (an Abaqus ``*IMPERFECTION`` option with the
vectors in metres) and ``summary.json`` (last: the counts, the nodes outside the surveyed area by name, the
interpolation's error), all or none through a :class:`pipeline.io.tables.StageOutputs`.

A node is given a value only inside the surveyed area; the others are named (a warning line and
``summary.json``), NaN in the CSV with their ``status``, and have no line in the Abaqus file:

- ``off_shell``: more than ``max_offset_m`` from the best-fit surface (the wrong frame or unit);
- ``outside``: beyond the targets' triangulation in (azimuth, height) (above the top ring, below the lowest);
- ``gap``: farther than :data:`pipeline.core.shell.field.GAP_FACTOR` target spacings from every target;
- ``no_value``: (``field="design"``) a target of its triangle has no design deviation.
"""

from __future__ import annotations

import logging
import re
import textwrap
import time
from pathlib import Path

import numpy as np
import pandas as pd

from ..core.shell import field as sf
from ..errors import PipelineError
from ..io.csvfiles import first_bad, read_csv_strict, shown
from ..io.paths import BuildPaths
from ..io.tables import StageOutputs, provenance, read_json, read_parquet, read_provenance, sha256_of

log = logging.getLogger("pipeline.imperfections")

STAGE = "imperfections"
SETTINGS = ()  # the tables of project.toml this stage reads
MAX_OFFSET_M = 1.0  # a node farther than this from the best-fit surface is off the shell (named, no value)
FIELDS = {"best-fit": "deviation_mm", "design": "design_deviation_mm"}
NODE_NUMBER = re.compile(r"\+?\d{1,10}")
MAX_NODE_NUMBER = 2**31 - 1  # Abaqus node numbers are positive integers
NAMES_LOGGED = 10
COMMENT_WIDTH = 100  # characters of an Abaqus comment line's text (a line may have 256 at most)


def read_nodes(path: Path) -> pd.DataFrame:
    """The engineer's nodes: ``node`` (int64, positive, unique), ``X``, ``Y``, ``Z`` (m, tower frame), ``line``.

    Strict as the project's CSV files (:func:`pipeline.io.csvfiles.read_csv_strict`): an error names the
    file, line, column and value; an unknown column is read past with a warning, a near miss refused.
    """
    path = Path(path)
    frame = read_csv_strict(path, required=("node", "X", "Y", "Z"), numeric=("X", "Y", "Z"))
    name = path.name
    if not len(frame):
        raise PipelineError("no nodes (a header line and one row per node are needed)", file=name)
    text = np.array([str(t) for t in frame["node"]], dtype=object)
    first_bad(frame, text == "", name, "node", "missing value")
    fits = np.array([bool(NODE_NUMBER.fullmatch(t)) for t in text])
    first_bad(frame, ~fits, name, "node", "not a node number: Abaqus numbers its nodes with positive integers")
    number = np.array([int(t) for t in text], dtype=np.int64)
    first_bad(frame, (number < 1) | (number > MAX_NODE_NUMBER), name, "node",
              f"node numbers are positive integers up to {MAX_NODE_NUMBER}")
    seen = pd.Series(number).duplicated(keep="first").to_numpy()
    if seen.any():
        i = int(np.flatnonzero(seen)[0])
        before = int(frame["line"].iat[int(np.flatnonzero(number == number[i])[0])])
        raise PipelineError(f"node {number[i]} appears twice (first on line {before})", file=name,
                            line=int(frame["line"].iat[i]), column="node", value=shown(text[i]))
    frame["node"] = number
    return frame[["node", "X", "Y", "Z", "line"]]


def _frame(shape: dict):
    """Origin (3,) m, rotation (3, 3) object to tower frame, clockwise, r, c of ``fit/shape.json``."""
    origin = np.array([shape["X0"], shape["Y0"], shape["Z0"]], float)
    R = sf.tower_rotation(np.asarray(shape["axis_direction"], float), np.asarray(shape["azimuth_zero_direction"]))
    return origin, R, bool(shape["azimuth_clockwise"]), float(shape["r"]), float(shape["c"])


def _status(offset, simplex, nearest_m, max_offset_m, gap_m) -> np.ndarray:
    """``ok``, ``off_shell``, ``outside`` or ``gap`` per node (off the shell before outside before in a gap)."""
    status = np.full(len(offset), "ok", dtype=object)
    status[nearest_m > gap_m] = "gap"
    status[simplex < 0] = "outside"
    status[np.abs(offset) > max_offset_m] = "off_shell"
    return status


def run(deviations: pd.DataFrame, shape: dict, nodes: pd.DataFrame, max_offset_m: float = MAX_OFFSET_M,
        field: str = "best-fit", nodes_name: str = "nodes.csv") -> dict:
    """The deviation field at the nodes.

    Parameters
    ----------
    deviations : DataFrame, ``fit/deviations.parquet`` (``azimuth_deg``, ``height_m``, ``deviation_mm``,
        ``sigma_deviation_mm``, ``design_deviation_mm``, ``excluded``, ``point``)
    shape : dict, ``fit/shape.json``
    nodes : DataFrame, :func:`read_nodes` (``node``, ``X``, ``Y``, ``Z`` m, tower frame)
    max_offset_m : float, m, farther from the best-fit surface a node is ``off_shell``
    field : "best-fit" or "design", the deviation the vectors and the Abaqus file carry
    nodes_name : the nodes file's name, for the messages

    Returns
    -------
    dict: ``nodes`` (DataFrame, one row per node: nodes.csv), ``summary`` (dict), ``inp`` (str, the Abaqus file)
    """
    start = time.perf_counter()
    if field not in FIELDS:
        raise PipelineError(f"unknown field (one of {', '.join(FIELDS)})", column="field", value=field)
    design = deviations["design_deviation_mm"].astype(float).to_numpy()
    if field == "design" and not np.isfinite(design).any():
        raise PipelineError("the fit has no design deviations: give [design] in project.toml, or FIELD=best-fit",
                            column="field", value=field)
    origin, R, clockwise, r, c = _frame(shape)
    used = ~deviations["excluded"].to_numpy(bool)
    t_az, t_h = deviations["azimuth_deg"].to_numpy(float)[used], deviations["height_m"].to_numpy(float)[used]
    P = nodes[["X", "Y", "Z"]].to_numpy(float)
    az, h, rho = sf.cylindrical(P, clockwise)
    offset = sf.surface_offset(rho, h, r, c)
    tri = sf.periodic_triangulation(t_az, t_h)
    values = np.column_stack([deviations["deviation_mm"].to_numpy(float)[used], design[used]])
    sigma_t = deviations["sigma_deviation_mm"].to_numpy(float)[used]
    got = sf.interpolate(tri, values, sigma_t, az, h)
    nearest, nearest_m, spacing = sf.nearest_targets(t_az, t_h, az, h, r, c)
    gap_m = sf.GAP_FACTOR * spacing
    status = _status(offset, got["simplex"], nearest_m, max_offset_m, gap_m)
    ok = status == "ok"
    if not ok.any() and (np.abs(offset) > max_offset_m).all():
        raise PipelineError(f"no node lies within {max_offset_m:g} m of the fitted shell (median "
                            f"{np.median(np.abs(offset)):.3g} m off): the nodes must be in the tower frame (origin at "
                            "the throat centre, Z up the axis, X towards azimuth 0), in metres", file=nodes_name)
    w = np.where(ok, got["values"][:, 0 if field == "best-fit" else 1], np.nan)
    status[ok & ~np.isfinite(w)] = "no_value"  # a triangle with a target without a design deviation
    ok = status == "ok"
    vec = w[:, None] * sf.outward_normal(P, r, c)
    points = deviations["point"].to_numpy(str)[used]
    table = pd.DataFrame({
        "node": nodes["node"].to_numpy(), "dx_mm": vec[:, 0], "dy_mm": vec[:, 1], "dz_mm": vec[:, 2],
        "normal_deviation_mm": w, "sigma_mm": np.where(ok, got["sigma"], np.nan), "status": status,
        "X": P[:, 0], "Y": P[:, 1], "Z": P[:, 2], "azimuth_deg": az, "height_m": h, "offset_m": offset,
        "nearest_target": points[nearest], "nearest_target_m": nearest_m,
        "best_fit_deviation_mm": np.where(ok, got["values"][:, 0], np.nan),
        "design_deviation_mm": np.where(ok, got["values"][:, 1], np.nan)})
    loo = sf.leave_one_out(tri, values[:, 0 if field == "best-fit" else 1])
    summary = _summary(table, shape, R, origin, field, max_offset_m, spacing, gap_m, loo, nodes_name)
    summary["time_s"] = time.perf_counter() - start
    return {"nodes": table, "summary": summary, "inp": abaqus_text(table, summary)}


def _summary(table, shape, R, origin, field, max_offset_m, spacing, gap_m, loo, nodes_name) -> dict:
    """What ``summary.json`` says: counts, the nodes outside by status, the frame and the error."""
    ok = (table["status"] == "ok").to_numpy()
    outside = {s: table.loc[table["status"] == s, "node"].tolist() for s in ("off_shell", "outside", "gap")}
    if (table["status"] == "no_value").any():
        outside["no_value"] = table.loc[table["status"] == "no_value", "node"].tolist()
    loo = loo[np.isfinite(loo)]
    return {
        "nodes_file": nodes_name, "nodes": int(len(table)), "nodes_with_value": int(ok.sum()),
        "nodes_outside": int((~ok).sum()), "outside": outside,
        "field": field, "field_text": ("deviation from the best-fit hyperboloid" if field == "best-fit" else
                                       "deviation from the design shape (placed on the fitted throat and axis)"),
        "units": "node coordinates and Abaqus components in m; the CSV's deviations and sigmas in mm",
        "frame": ("Cartesian tower frame: origin at the fitted throat centre X0, Z along the fitted axis towards the "
                  f"top, X towards azimuth 0 ({shape['azimuth_reference']}), Y = Z x X (right-handed; azimuth "
                  f"increases {shape['azimuth_sense']}, so azimuth 90 lies along "
                  f"{'-Y' if shape['azimuth_clockwise'] else '+Y'}); P = R (X_object - X0)"),
        "origin_object_m": origin.tolist(), "rotation_object_to_tower": R.tolist(),
        "direction": "the vector is the normal deviation times the outward unit normal of the best-fit hyperboloid "
                     "at the node's azimuth and height",
        "interpolation": "linear on the Delaunay triangulation of the targets used by the fit in (azimuth, height), "
                         "periodic in azimuth: the field of the deviation maps and deviation_grid.csv",
        "sigma_rule": "sum of |barycentric weight| x target sigma over the node's triangle: the sigma for fully "
                      "correlated targets, the largest for any correlation (neighbours share the shape's errors)",
        "max_offset_m": max_offset_m, "target_spacing_m": spacing, "gap_m": gap_m,
        "interpolation_error": {
            "rule": "interpolated minus measured at targets left out one at a time (from their Delaunay "
                    "neighbours), noise included: an upper estimate between targets, where the spacing is half "
                    "that left by a removed target",
            "targets": int(len(loo)), "rms_mm": float(np.sqrt(np.mean(loo ** 2))) if len(loo) else None,
            "max_abs_mm": float(np.abs(loo).max()) if len(loo) else None},
        "nearest_target_m": {"median": float(np.median(table["nearest_target_m"][ok])) if ok.any() else None,
                             "max": float(table["nearest_target_m"][ok].max()) if ok.any() else None},
        "abaqus": "*IMPERFECTION, SYSTEM=R with data lines: node number, component 1, 2, 3 (m, the model's global "
                  "Cartesian axes = the tower frame); include it in the model data: *INCLUDE, INPUT=imperfection.inp",
    }


def abaqus_text(table: pd.DataFrame, summary: dict) -> str:
    """The Abaqus ``*IMPERFECTION`` option: comment lines (``**``), the keyword line, one data line per node
    with a value (node number, the three Cartesian components in m); the nodes outside are named in comments."""
    head = [f"tower-inspect: the measured imperfection of the shell at the nodes of {summary['nodes_file']}",
            f"field: {summary['field_text']}, along the outward normal of the best-fit hyperboloid",
            "units: metres; axes: " + summary["frame"],
            "include in the model data (after the nodes, before the first *STEP): *INCLUDE, INPUT=imperfection.inp",
            f"{summary['nodes_with_value']} of {summary['nodes']} nodes have a line; the {summary['nodes_outside']} "
            "outside the surveyed area have none (no imperfection is applied there):"]
    lines = ["** " + part for text in head for part in textwrap.wrap(text, COMMENT_WIDTH)]
    for status, names in summary["outside"].items():
        for k in range(0, len(names), 10):
            lines.append(f"** {status}: " + ", ".join(str(n) for n in names[k:k + 10]))
    lines.append("*IMPERFECTION, SYSTEM=R")
    ok = table[table["status"] == "ok"]
    m = ok[["dx_mm", "dy_mm", "dz_mm"]].to_numpy(float) / 1e3
    lines += [f"{n}, {a:.9f}, {b:.9f}, {c:.9f}" for n, (a, b, c) in zip(ok["node"].to_numpy(), m)]
    return "\n".join(lines) + "\n"


def _log_outside(summary: dict, folder: str):
    """One warning line naming the nodes outside the surveyed area (the first :data:`NAMES_LOGGED`)."""
    names = [f"{n} ({s})" for s, ns in summary["outside"].items() for n in ns]
    if names:
        more = f" ... and {len(names) - NAMES_LOGGED} more" if len(names) > NAMES_LOGGED else ""
        log.warning("imperfections: %d nodes outside the surveyed area, no value: %s%s (all in %s/summary.json)",
                    len(names), ", ".join(names[:NAMES_LOGGED]), more, folder)


def main(project_dir: Path, build_dir: Path, nodes_csv: Path, max_offset_m: float = MAX_OFFSET_M,
         field: str = "best-fit") -> dict:
    """Read the fit and the nodes, interpolate, write ``<build>/imperfections/`` (all or none); ``project_dir`` is
    not read (the fit's outputs carry the frame), kept for the command line's one signature."""
    paths = BuildPaths(build_dir)
    fit = paths.fit.require()
    nodes_csv = Path(nodes_csv)
    nodes = read_nodes(nodes_csv)
    out = run(read_parquet(fit.deviations), read_json(fit.shape), nodes, max_offset_m, field, nodes_csv.name)
    record = provenance(STAGE, read_provenance(fit.deviations)["inputs"] | {nodes_csv.name: sha256_of(nodes_csv)})
    folder = paths.imperfections
    with StageOutputs(folder.folder, record, last=folder.summary.name) as files:
        out["nodes"].to_csv(files.path(folder.nodes.name), index=False, float_format="%.6f", na_rep="")
        files.path(folder.inp.name).write_text(out["inp"])
        files.json(folder.summary.name, out["summary"] | {"provenance": record})
    s = out["summary"]
    log.info("imperfections: %d of %d nodes inside the surveyed area (%s), leave-one-out RMS %.2f mm; %s",
             s["nodes_with_value"], s["nodes"], s["field"], s["interpolation_error"]["rms_mm"] or float("nan"),
             folder.folder)
    _log_outside(s, folder.folder.name)
    return out
