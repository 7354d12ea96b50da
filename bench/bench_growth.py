"""The self-calibrating block at three sizes up to 1,000,000 image points (issue 13): how the cost grows.

:func:`bench.scenes.digital_survey` with 19 camera sites (152 photographs, each target on some 12.9 of
them) and as many targets as give about 250,000, 500,000 and 1,000,000 image points; the triangulate
and calibrate stages in fresh processes, each stage's time and peak memory, and the time per image
point (a linear cost keeps it constant). Target: 1,000,000 image points through calibrate (triangulate
and calibrate) under 120 s and 4 GB.
"""

from __future__ import annotations

import dataclasses
import sys
import tempfile
from pathlib import Path

from pipeline import simulate

from .bench_calibrate import run_stage
from .scenes import digital_survey

SITES = 19
RAYS_PER_TARGET = 12.9  # measured on this network
SIZES = (250_000, 500_000, 1_000_000)  # image points


def run(sizes=SIZES) -> bool:
    rows = []
    for size in sizes:
        spec = dataclasses.replace(digital_survey(int(size / RAYS_PER_TARGET), n_sites=SITES), distances=None)
        survey = simulate.simulate(spec)
        with tempfile.TemporaryDirectory() as tmp:
            folder, build = Path(tmp) / "growth", Path(tmp) / "build"
            simulate.write_project(survey, folder, {"name": "growth benchmark", "epoch": "2026-01-01"})
            run_stage("import", folder, build)
            t_tri, m_tri, _ = run_stage("triangulate", folder, build)
            t_cal, m_cal, _ = run_stage("calibrate", folder, build)
        n_obs = len(survey.observations)
        rows.append((n_obs, len(survey.true_points), t_tri, t_cal, max(m_tri, m_cal)))
        print(f"{n_obs:>9,} image points, {len(survey.true_points):>7,} targets, {len(survey.true_stations)} photographs: "
              f"triangulate {t_tri:6.1f} s, calibrate {t_cal:6.1f} s, together {t_tri + t_cal:6.1f} s "
              f"= {1e6 * (t_tri + t_cal) / n_obs:5.1f} us per image point; peak memory {max(m_tri, m_cal):,.0f} MB",
              flush=True)
    n_obs, _, t_tri, t_cal, peak = rows[-1]
    ok = n_obs >= 0.95 * 1e6 and t_tri + t_cal < 120.0 and peak < 4096
    print(f"largest: {t_tri + t_cal:.1f} s, {peak:,.0f} MB  [targets 120 s, 4 GB at 1,000,000: {'met' if ok else 'MISSED'}]")
    return ok


if __name__ == "__main__":
    sys.exit(0 if run(tuple(int(s) for s in sys.argv[1:]) or SIZES) else 1)
