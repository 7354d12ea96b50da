"""Stage 2, triangulate: the DLT block adjustment of section 2 (the paper's PROIECT5).

Unknowns: the eleven projective parameters of eq. 2.2 per station and X, Y, Z
per target.  Observation equations 2.6; the five constraints 2.4 per station as
pseudo-observations of weight k (eq. 2.7, 2.10) holding the nominal interior
orientation; normal equations 2.11 reduced to the 11m x 11m station system
2.12 and back-substituted point by point (:mod:`pipeline.core.block.normals`).
Initial values from the images alone, or for a survey measured from its photographs from the measure stage's
poses (:mod:`pipeline.core.block.initial`); datum,
convergence, precision and blunder rounds: :mod:`pipeline.core.block.adjustment`.

Reads ``<build>/import/`` (and ``<build>/measure/orientations.parquet``) and the ``[adjustment]`` settings; writes
``<build>/triangulate/``: points.parquet, stations.parquet,
station_covariance.parquet, residuals.parquet, summary.json.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import pandas as pd
import threadpoolctl

from ..core.block import adjustment as blocks
from ..core.block import quality
from ..core.block.initial import approximate
from ..io import blocks as block_io
from ..io.paths import BuildPaths
from ..io.photographs import uses_photographs
from ..io.tables import read_parquet
from ..io.settings import Settings, load_settings

log = logging.getLogger("pipeline.triangulate")

SETTINGS = ("adjustment",)  # the tables of project.toml this stage reads


def run(tables: dict, settings: Settings, poses: pd.DataFrame | None = None) -> dict:
    """Triangulate a block from the import tables (reads ``settings.adjustment``); returns the output tables.

    ``poses``: the measure stage's ``orientations.parquet`` of a survey measured from its photographs (the initial
    values then start from them: :func:`pipeline.core.block.initial.approximate`), or None.

    BLAS runs on one thread: the work is many small products, where two busy-waiting
    thread pools on two cores cost far more than they give (PERFORMANCE.md).
    """
    with threadpoolctl.threadpool_limits(1):
        start = time.perf_counter()
        block, obs = block_io.load_block(tables, settings.adjustment)
        a, X, info = approximate(block, _station_poses(poses, block.station_ids))
        t_init = time.perf_counter() - start
        norm = blocks.normalisation(block, X)
        result = blocks.adjust_block(block, norm, blocks.dlt_model(block, norm), a, X)
        info |= {"time_initial_values_s": t_init, "time_total_s": time.perf_counter() - start}
        return block_io.block_tables("triangulate", block, obs, result, {"initial_values": info})


def _station_poses(poses: pd.DataFrame | None, station_ids) -> tuple | None:
    """(R (m, 3, 3), C (m, 3)) in the block's station order, or None without poses or where one is missing."""
    if poses is None:
        return None
    table = poses.set_index("station")
    if not set(map(str, station_ids)) <= set(table.index):
        return None
    table = table.loc[[str(s) for s in station_ids]]
    R = table[[f"r{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)]].to_numpy(float).reshape(-1, 3, 3)
    return R, table[["Xc", "Yc", "Zc"]].to_numpy(float)


def main(project_dir: Path, build_dir: Path) -> dict:
    paths = BuildPaths(build_dir)
    settings = load_settings(Path(project_dir) / "project.toml", SETTINGS)
    tables = block_io.read_import(paths.import_)
    measured = paths.measure.orientations
    out = run(tables, settings, read_parquet(measured) if uses_photographs(project_dir) and measured.is_file() else None)
    quality.check_scale(out["summary"])
    block_io.write_block(paths.triangulate, out, tables["inputs"])
    s = out["summary"]
    block_io.warn_if_not_converged("triangulate", s, log)
    for w in s["warnings"]:
        log.warning("%s", w)
    log.info("triangulate: sigma0 %.3f, %d iterations, RMS residual %.1f um, %d of %d observations rejected, "
             "%s", s["sigma0"], s["iterations"], s["rms_residual_um"], s["observations_rejected"],
             s["observations"], s["datum"])
    return out
