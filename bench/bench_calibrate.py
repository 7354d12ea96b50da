"""The calibrate stage on the triangulate benchmark's network (64 stations x 100,000 points), with the
cet-iasi lens distortion in the images and the default settings (K1..P2, interior per station).

Times the whole stage in a fresh process (start: the triangulate stage's output, itself timed in the
same run as the baseline); target: under 30 s, peak memory under 2 GB.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from pipeline import simulate

from .scenes import ring_network

REPO = Path(__file__).resolve().parent.parent
N_POINTS = 100_000


# the child's own peak: VmHWM of its process image, read at its exit. ``wait4``'s ``ru_maxrss`` is not: Linux
# carries the forking parent's peak into the child at exec (a child that exits at once showed the 100 MB of
# the Python that started it, and the benchmark's parent holds the simulated survey)
_PEAK_AT_EXIT = """import atexit, os, runpy, sys
def _peak():
    with open("/proc/self/status") as status:
        kb = next(int(line.split()[1]) for line in status if line.startswith("VmHWM:"))
    with open(os.environ["BENCH_PEAK_FILE"], "w") as out:
        out.write(str(kb))
atexit.register(_peak)
sys.argv = sys.argv[1:]
runpy.run_module(sys.argv[0], run_name="__main__", alter_sys=True)
"""


def run_child(module: str, args: list, env: dict) -> tuple[float, float, str, int]:
    """``python -m module args`` in a fresh process: wall seconds, its peak memory (MB, its own), its
    standard error and its exit code."""
    with tempfile.TemporaryDirectory() as tmp:
        peak_file = Path(tmp) / "peak"
        start = time.perf_counter()
        proc = subprocess.run([sys.executable, "-c", _PEAK_AT_EXIT, module, *args],
                              env=dict(env, BENCH_PEAK_FILE=str(peak_file)), capture_output=True, text=True)
        wall = time.perf_counter() - start
        peak_mb = int(peak_file.read_text()) / 1024 if peak_file.exists() else float("nan")
    return wall, peak_mb, proc.stderr, proc.returncode


def run_stage(name: str, folder: Path, build: Path) -> tuple[float, float, str]:
    """One pipeline stage in a fresh process: wall seconds, its peak memory (MB) and its last log line."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    wall, peak_mb, stderr, code = run_child("pipeline", [name, str(folder), "--build", str(build)], env)
    if code:
        raise RuntimeError(stderr)
    return wall, peak_mb, stderr.strip().splitlines()[-1]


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
