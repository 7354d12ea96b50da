"""Import of a simulated 1,000,000-row observations.csv (target: under 10 s on the 2-core machine).

Baseline: ``pandas.read_csv`` of the same file with default parsing, the floor any CSV import pays.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import pandas as pd

from pipeline.stages import import_ as import_survey

from pipeline import simulate

from .scenes import ring_network

TARGET_S = 10.0
ROWS = 1_000_000


def best_of(fn, repeat=3):
    """The shortest wall time of ``repeat`` calls of ``fn`` (s)."""
    best = float("inf")
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def run() -> bool:
    spec = ring_network(n_points=int(ROWS / 3.9))
    survey = simulate.simulate(spec)
    survey.observations = survey.observations.iloc[:ROWS]
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "big"
        simulate.write_project(survey, folder, {"name": "benchmark", "epoch": "2026-01-01"})
        csv = folder / "observations.csv"
        rows = len(survey.observations)
        baseline = best_of(lambda: pd.read_csv(csv))
        stage = best_of(lambda: import_survey.main(folder, Path(tmp) / "build"))
    print(f"rows: {rows:,}  ({survey.observations['point'].nunique():,} points, "
          f"{survey.observations['station'].nunique()} stations)")
    print(f"pandas.read_csv baseline: {baseline:6.2f} s")
    print(f"import stage (validate, convert, write Parquet): {stage:6.2f} s  = {stage / baseline:.1f} x baseline")
    ok = stage < TARGET_S
    print(f"target under {TARGET_S:.0f} s: {'met' if ok else 'MISSED'}")
    return ok
