"""The calibrate stage on the triangulate benchmark's network (64 stations x 100,000 points), with the
cet-iasi lens distortion in the images and the default settings (K1..P2, interior per station).

Times the whole stage in a fresh process (start: the triangulate stage's output, itself timed in the
same run as the baseline); target: under 30 s, peak memory under 2 GB.
"""

from __future__ import annotations

import dataclasses
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from pipeline import simulate

from .scenes import ring_network

REPO = Path(__file__).resolve().parent.parent
N_POINTS = 100_000


def run_stage(name: str, folder: Path, build: Path) -> tuple[float, float, str]:
    """One pipeline stage in a fresh process: wall seconds, the peak memory (MB) of the largest child
    process so far, and the stage's last log line."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "pipeline", name, str(folder), "--build", str(build)], env=env,
                          capture_output=True, text=True)
    wall = time.perf_counter() - start
    if proc.returncode:
        raise RuntimeError(proc.stderr)
    peak_mb = max(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, before) / 1024
    return wall, peak_mb, proc.stderr.strip().splitlines()[-1]


def run() -> bool:
    spec = ring_network(N_POINTS)
    sigma = 0.0026
    survey = simulate.simulate(dataclasses.replace(spec, noise_sigma=sigma, apriori_sigma=sigma))
    with tempfile.TemporaryDirectory() as tmp:
        folder, build = Path(tmp) / "bench", Path(tmp) / "build"
        simulate.write_project(survey, folder, {"name": "benchmark", "epoch": "2026-01-01"})
        run_stage("import", folder, build)
        t_tri, _, _ = run_stage("triangulate", folder, build)
        t_cal, peak, last = run_stage("calibrate", folder, build)
    print(f"network (as simulated, before the import drops single-ray points): 64 stations, "
          f"{len(survey.true_points):,} targets, {len(survey.observations):,} observations; distortion "
          f"{survey.spec.camera.distortion}")
    print(f"triangulate stage (baseline, fresh process): {t_tri:6.2f} s")
    ok = t_cal < 30.0 and peak < 2048
    print(f"calibrate stage (fresh process, from the triangulate output): {t_cal:6.2f} s = {t_cal / t_tri:.2f}x "
          f"the triangulate stage, peak memory (largest stage so far) {peak:,.0f} MB  "
          f"[targets 30 s, 2 GB: {'met' if ok else 'MISSED'}]")
    print(f"  {last.split(' INFO ')[-1]}")
    return ok
