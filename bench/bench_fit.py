"""The fit stage on 1,000,000 points, and the hyperboloid adjustment against ODRPACK95.

* the whole stage (read, Gauss-Helmert fit in exclusion rounds, deviations, ring fits, zones,
  write) in a fresh process on 1,000,000 points of a deformed tower with correlated 3x3
  covariances; target: under 15 s, and the adjustment converged (``shape.json`` ``converged``);
* the neighbour step alone on the same 1,000,000 points (its share of the stage): the neighbours
  on the fitted shell (:func:`pipeline.core.shell.zones.shell_neighbours`, a k-d tree), the
  neighbour test of the exclusion rounds (:func:`~pipeline.core.shell.zones.local_test`, once per
  round) and the deformation zones (:func:`~pipeline.core.shell.zones.deformation_zones`), from
  the stage's own parameters and deviations;
* the adjustment alone against ODRPACK95 implicit ODR (PyPI odrpack) on the same 100,000 points,
  weights and start, timed in the same run.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.core.shell import hyperboloid as hb
from pipeline.core.shell import reference as shell_reference
from pipeline.core.shell import zones as shell_zones
from pipeline.io.paths import BuildPaths
from pipeline.io.tables import StageOutputs, provenance

REPO = Path(__file__).resolve().parent.parent
N_POINTS = 1_000_000
N_BASELINE = 100_000
SIGMA = 0.005


def tower_points(n: int, seed: int = 1):
    """Points on a 100 m tower (throat radius 25 m at 78 m, c = 56.04 m) with a bulge and an
    ovalization of centimetres, and noise drawn from correlated 3x3 covariances."""
    rng = np.random.default_rng(seed)
    z = rng.uniform(-70.0, 22.0, n)
    theta = rng.uniform(0.0, 2 * np.pi, n)
    rho = 25.0 * np.sqrt(1 + (z / 56.04) ** 2) + 0.03 * np.cos(2 * theta) + 0.04 * np.exp(-((z + 40) ** 2) / 50)
    P = np.column_stack([rho * np.sin(theta), rho * np.cos(theta), z + 78.0])
    L = rng.normal(0, 0.25, (n, 3, 3)) * SIGMA + np.eye(3) * SIGMA
    cov = np.matmul(L, L.transpose(0, 2, 1))
    X = P + np.einsum("nij,nj->ni", L, rng.normal(0, 1, (n, 3)))
    return X, cov


PROJECT_TOML = """\
[project]
name = "bench tower"
epoch = "1979-06-14"

[camera.main]
units = "mm"
principal_distance = 400.0
format = [180.0, 130.0]
sigma = 0.02

[stations]
camera = "main"

[design]
shape = "hyperboloid"
throat_radius = 25.0
c = 56.04
throat_height = 78.0
bottom_height = 8.0
top_height = 100.0
wall_thickness = 0.14

[fit]
azimuth_reference_bearing = 0.0
"""


def write_build(project: Path, build: Path, X: np.ndarray, cov: np.ndarray):
    """A project folder (its project.toml) and a build folder as the calibrate stage leaves it (points,
    stations, summary)."""
    project.mkdir(parents=True, exist_ok=True)
    (project / "project.toml").write_text(PROJECT_TOML)
    names = np.char.add("P", np.arange(len(X)).astype(str))
    frame = pd.DataFrame({"point": names, "X": X[:, 0], "Y": X[:, 1], "Z": X[:, 2],
                          "cov_XX": cov[:, 0, 0], "cov_XY": cov[:, 0, 1], "cov_XZ": cov[:, 0, 2],
                          "cov_YY": cov[:, 1, 1], "cov_YZ": cov[:, 1, 2], "cov_ZZ": cov[:, 2, 2], "n_rays": 4})
    folder = BuildPaths(build).calibrate
    with StageOutputs(folder.folder, provenance("calibrate", {}), last=folder.points.name) as files:
        files.parquet(folder.points.name, frame)
        files.parquet(folder.stations.name, pd.DataFrame({"station": ["S1"], "Xc": [0.0], "Yc": [120.0],
                                                          "Zc": [1.5]}))
        files.json(folder.summary.name, {"datum_kind": "control"})


def neighbour_step(X: np.ndarray, shape: dict, deviations: pd.DataFrame) -> str:
    """Time the neighbour step of the fit stage on its own output: neighbours, one neighbour test,
    the zones (s, wall clock); one line of text."""
    params = np.array([shape[k] for k in hb.PARAMETERS])
    d = deviations["deviation_mm"].to_numpy() * 1e-3
    sigma = deviations["sigma_deviation_mm"].to_numpy() * 1e-3
    keep = ~deviations["excluded"].to_numpy()
    t0 = time.perf_counter()
    neighbours = shell_zones.shell_neighbours(X, params)
    t1 = time.perf_counter()
    shell_zones.local_test(d, sigma, neighbours, keep, float(shape["outlier_test"]["k"]))
    t2 = time.perf_counter()
    groups = shell_reference.features(d, sigma, neighbours, keep)
    _, zones = shell_zones.deformation_zones(groups, d, sigma, deviations["azimuth_deg"].to_numpy(),
                                             deviations["height_m"].to_numpy(), deviations["point"].to_numpy())
    t3 = time.perf_counter()
    return (f"neighbour step, {len(X):,} points: {t3 - t0:.2f} s (neighbours {t1 - t0:.2f} s, neighbour test "
            f"{t2 - t1:.2f} s per round, {len(zones)} zones {t3 - t2:.2f} s)")


def run() -> bool:
    X, cov = tower_points(N_POINTS)
    with tempfile.TemporaryDirectory() as tmp:
        build = Path(tmp) / "build"
        write_build(Path(tmp), build, X, cov)
        env = dict(os.environ, PYTHONPATH=str(REPO))
        start = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "pipeline", "fit", tmp, "--build", str(build)], env=env,
                              capture_output=True, text=True)
        wall = time.perf_counter() - start
        if proc.returncode:
            raise RuntimeError(proc.stderr)
        shape = json.loads((build / "fit" / "shape.json").read_text())
        deviations = pd.read_parquet(build / "fit" / "deviations.parquet")
    met = wall < 15.0
    ok = met and shape["converged"]
    print(f"fit stage, {N_POINTS:,} points (fresh process): {wall:6.2f} s, {shape['iterations']} iterations "
          f"({'converged' if shape['converged'] else 'NOT converged'}), sigma0 {shape['sigma0']:.3f}, "
          f"{len(shape['points_excluded'])} excluded, {len(shape['deformation_zones'])} deformation zones  "
          f"[target 15 s: {'met' if met else 'MISSED'}]")
    print(neighbour_step(X, shape, deviations))

    Xb, cb = X[:N_BASELINE], cov[:N_BASELINE]
    start = time.perf_counter()
    ours = hb.fit(Xb, cb)
    t_ours = time.perf_counter() - start
    try:
        import odrpack
    except ImportError:
        print("ODRPACK95: odrpack not installed; comparison skipped")
        return ok
    k = 1e3 / (2 * 25.0 * SIGMA)  # the implicit mode is a penalty: scaled so that it holds the surface
    start = time.perf_counter()
    res = odrpack.odr_fit(lambda x, b: k * hb.condition(x.T, b)[0], Xb.T, np.zeros(N_BASELINE), ours.params + 1e-4,
                          weight_x=np.linalg.inv(cb).transpose(1, 2, 0), task="implicit-ODR",
                          jac_beta=lambda x, b: k * hb.condition(x.T, b)[2].T,
                          jac_x=lambda x, b: k * hb.condition(x.T, b)[1].T, sstol=1e-15, partol=1e-15, maxit=200)
    t_odr = time.perf_counter() - start
    agree = float(np.max(np.abs(res.beta - ours.params) / np.sqrt(np.diag(ours.cov))))
    print(f"hyperboloid adjustment, {N_BASELINE:,} points: ours {t_ours:.2f} s ({ours.iterations} iterations), "
          f"ODRPACK95 implicit ODR {t_odr:.2f} s ({res.niter} iterations) -> ours is {t_odr / t_ours:.0f}x faster; "
          f"parameters agree to {agree:.1e} sigma")
    return ok
