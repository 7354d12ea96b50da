"""Stage assess: every judgement of the survey, once (:mod:`pipeline.assess`).

Reads ``<build>/fit/`` (the deviations, the shape, the local imperfections, the fit's neighbours), the block
adjustments' summaries, with ``[monitoring] previous`` ``<build>/compare/``, and the ``[project]``,
``[conclusions]`` and ``[monitoring]`` settings; writes ``<build>/assess/zones.parquet`` (one row per target of a
zone of concern) and, last (the Make target), ``<build>/assess/findings.json``: the tolerance verdict, the
statistics, every zone of concern with its targets, place, size, peak and sigma, the recommendation with its level
and the next survey date, what the survey cannot decide.  The report, the fleet index and the dashboard print
these; none of them judges anything itself (README, "assess/findings.json").
"""

from __future__ import annotations

import logging
from pathlib import Path

from ..assess.findings import assess, memberships, neighbour_indices
from ..io.paths import BuildPaths
from ..io.results import read_results
from ..io.settings import load_settings
from ..io.tables import StageOutputs, provenance, read_parquet

log = logging.getLogger("pipeline.assess")

STAGE = "assess"
SETTINGS = ("project", "conclusions", "monitoring")  # the tables of project.toml this stage reads


def main(project_dir: Path, build_dir: Path) -> dict:
    """Read the fit's and the comparison's outputs, judge, write ``assess/zones.parquet`` and ``findings.json``."""
    paths = BuildPaths(build_dir)
    settings = load_settings(Path(project_dir) / "project.toml", SETTINGS)
    results = read_results(paths, with_comparison=settings.monitoring.previous is not None)
    neighbours = neighbour_indices(read_parquet(paths.fit.neighbours), results.deviations)
    records = settings.table_records()
    findings = assess(results.deviations, results.shape, results.calibrate, results.triangulate,
                      records["conclusions"], records["project"]["epoch"], neighbours, results.local,
                      results.comparison)
    record = provenance(STAGE, results.inputs)
    folder = paths.assess
    with StageOutputs(folder.folder, record, last=folder.findings.name) as files:
        files.parquet(folder.zones.name, memberships(findings))
        files.json(folder.findings.name, findings | {"provenance": record})
    log.info("assess: %s (%s)", findings["level"], findings["verdict"])
    return findings
