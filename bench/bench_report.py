"""render plus report for cet-iasi, each in a fresh process, after the stages before them (timed in
the same run as the baseline: import, triangulate, calibrate, fit). Target: render + report under 60 s."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def run() -> bool:
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")} | {"PYTHONPATH": str(REPO)}
    times = {}
    with tempfile.TemporaryDirectory() as tmp:
        project = Path(tmp) / "cet-iasi"
        shutil.copytree(REPO / "sample_projects" / "cet-iasi", project)
        build = Path(tmp) / "build"
        for stage in ("import", "triangulate", "calibrate", "fit", "assess", "render", "report"):
            start = time.perf_counter()
            proc = subprocess.run([sys.executable, "-m", "pipeline", stage, str(project), "--build", str(build)],
                                  env=env, capture_output=True, text=True)
            times[stage] = time.perf_counter() - start
            if proc.returncode:
                raise RuntimeError(proc.stderr)
        pages = subprocess.run(["pdfinfo", str(build / "report.pdf")], capture_output=True, text=True).stdout
    before = sum(times[s] for s in ("import", "triangulate", "calibrate", "fit", "assess"))
    ours = times["render"] + times["report"]
    ok = ours < 60.0
    n_pages = next((line.split()[-1] for line in pages.splitlines() if line.startswith("Pages:")), "?")
    print("stages before (baseline): " + ", ".join(f"{s} {times[s]:.1f} s" for s in ("import", "triangulate",
                                                                                      "calibrate", "fit", "assess"))
          + f" = {before:.1f} s")
    print(f"render {times['render']:.1f} s + report {times['report']:.1f} s = {ours:.1f} s ({n_pages} pages) "
          f"= {ours / before:.2f}x the stages before  [target 60 s: {'met' if ok else 'MISSED'}]")
    return ok
