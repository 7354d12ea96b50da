"""The triangulate stage on 64 stations x 100,000 points (about 390,000 observations).

* the whole stage (initial values, adjustment, blunder rounds, covariances) as the pipeline runs
  it, in a fresh process: wall time and peak memory (targets: under 20 s, under 2 GB);
* the adjustment itself against Ceres (through pycolmap, bench-only) on the same observations and
  starting values (targets: no slower in total and per iteration);
* the adjustment against scipy.optimize.least_squares with a sparse analytic Jacobian on the same
  DLT model and data (target: at least 15 times faster).
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import threadpoolctl

from pipeline import simulate
from pipeline.core.block import adjustment as blocks
from pipeline.core.camera import geometry
from pipeline.core.block import normals
from pipeline.core.block.datum import choose_minimal_datum
from pipeline.core.block.gauss_newton import Options, adjust
from pipeline.core.block.initial import approximate
from pipeline.io.blocks import load_block
from pipeline.io.settings import load_settings
from pipeline.stages import import_ as import_survey

from .bench_calibrate import run_child
from .scenes import ring_network

REPO = Path(__file__).resolve().parent.parent
N_POINTS = 100_000


def scene(n_points=N_POINTS, sigma=0.0026):
    spec = ring_network(n_points)
    cam = dataclasses.replace(spec.camera, distortion={}, principal_point=(0.0, 0.0))
    return simulate.simulate(dataclasses.replace(spec, camera=cam, noise_sigma=sigma, apriori_sigma=sigma))


def distorted_scene(n_points=N_POINTS, sigma=0.0026, k1=2.9e-7):
    """The same block through an uncalibrated lens: K1 puts the plate corner (110 mm) 0.39 mm off, about
    150 noise sigmas (as ~100 px on a 24-megapixel camera)."""
    spec = ring_network(n_points)
    cam = dataclasses.replace(spec.camera, distortion={"K1": k1}, principal_point=(0.0, 0.0))
    return simulate.simulate(dataclasses.replace(spec, camera=cam, noise_sigma=sigma, apriori_sigma=sigma))


def misfit_case(clean_wall: float, clean_summary: dict) -> bool:
    """Triangulate the distorted block: a model misfit, at most two rounds, at most 1 % rejected, and no more
    time than the clean block's with one round more."""
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "distorted"
        simulate.write_project(distorted_scene(), folder, {"name": "distorted", "epoch": "2026-01-01"})
        wall, _ = whole_stage(folder, Path(tmp) / "build")
        s = json.loads((Path(tmp) / "build" / "triangulate" / "summary.json").read_text())
    rounds, clean_rounds = len(s["blunder_test"]["rounds"]), len(clean_summary["blunder_test"]["rounds"])
    share = s["blunder_test"]["share_rejected"]
    allowed = clean_wall * (clean_rounds + 1) / clean_rounds
    ok = s["blunder_test"]["misfit"] is not None and rounds <= 2 and share <= 0.01 and wall <= allowed
    print(f"uncalibrated lens (0.39 mm at the plate corner): {wall:6.2f} s, {rounds} round(s) (clean block: "
          f"{clean_rounds}, {clean_wall:.2f} s), {100 * share:.2f} % rejected, misfit: "
          f"{(s['blunder_test']['misfit'] or {}).get('reason')}  [targets: misfit said, <= 2 rounds, <= 1 %, "
          f"<= {allowed:.1f} s: {'met' if ok else 'MISSED'}]")
    return ok


def whole_stage(folder: Path, build: Path):
    """Run import, then time ``python -m pipeline triangulate`` in a child process."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    subprocess.run([sys.executable, "-m", "pipeline", "import", str(folder), "--build", str(build)], check=True,
                   env=env, capture_output=True)
    wall, peak_mb, stderr, code = run_child("pipeline", ["triangulate", str(folder), "--build", str(build)], env)
    if code:
        raise RuntimeError(stderr)
    return wall, peak_mb


def single_adjustment(block, a_mm, X_m):
    """One adjustment of the DLT block to convergence (no blunder rounds, no covariances)."""
    ok = np.all(np.isfinite(X_m), axis=1)
    norm = blocks.normalisation(block, X_m)
    p_idx = block.obs.point_index
    active = ok[p_idx]
    used = np.unique(p_idx[active])
    point_map = np.full(len(block.point_ids), -1)
    point_map[used] = np.arange(len(used))
    start = time.perf_counter()
    model = blocks.dlt_model(block, norm).restricted(active, point_map)
    topo = normals.Topology(block.obs.station_index[active], point_map[p_idx[active]], len(block.station_ids),
                            len(used), p=11)
    Xn = norm.points_to_normal(X_m[used])
    datum = choose_minimal_datum(Xn, np.arange(len(used)), fix_scale=True)
    sol = adjust(model, norm.dlt_to_normal(a_mm), Xn, np.zeros(0), topo, datum, Options())
    wall = time.perf_counter() - start
    return wall, sol, active, used


def run() -> bool:
    survey = scene()
    ok_all = True
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "bench"
        simulate.write_project(survey, folder, {"name": "benchmark", "epoch": "2026-01-01"})
        wall, peak = whole_stage(folder, Path(tmp) / "build")
        clean_summary = json.loads((Path(tmp) / "build" / "triangulate" / "summary.json").read_text())
        tables = import_survey.run(folder)
        adjustment = load_settings(folder / "project.toml", ("adjustment",)).adjustment  # the import reads none
    n_obs = len(tables["observations"])
    print(f"network: {tables['summary']['stations']} stations, {tables['summary']['points']:,} points, "
          f"{n_obs:,} observations")
    ok = wall < 20.0 and peak < 2048
    ok_all &= ok
    print(f"whole stage (fresh process): {wall:6.2f} s, peak memory {peak:,.0f} MB  "
          f"[targets 20 s, 2 GB: {'met' if ok else 'MISSED'}]")

    ok_all &= misfit_case(wall, clean_summary)

    with threadpoolctl.threadpool_limits(1):
        block, _ = load_block(tables, adjustment)
        a_mm, X_m, _ = approximate(block)
        ours, sol, active, used = single_adjustment(block, a_mm, X_m)
    our_cost = 0.5 * float(np.sum(sol.terms.r ** 2))
    print(f"adjustment (this pipeline, DLT, Schur over 3x3 point blocks): {ours:6.2f} s, "
          f"{len(sol.iterations)} iterations, sigma0 {sol.sigma0:.3f}, final image cost {our_cost:.6f}")

    obs = block.obs.select(active)
    xy = obs.xy
    sigma = obs.sigma[:, 0]
    si = obs.station_index
    remap = np.full(len(block.point_ids), -1)
    remap[used] = np.arange(len(used))
    pi = remap[obs.point_index]
    inner = block.interior
    phys = [geometry.physical_from_dlt(a) for a in a_mm]
    T0 = np.stack([p["T"] for p in phys])
    C0 = np.stack([p["centre"] for p in phys])
    X0 = X_m[used]
    try:
        from . import baselines
        cer = baselines.ceres_bundle(xy, sigma, si, pi, inner[:, 0], inner[:, 1], inner[:, 2], C0, T0, X0)
        ratio = cer["time_s"] / ours
        ours_per, theirs_per = ours / len(sol.iterations), cer["time_s"] / cer["iterations"]
        ok = ratio >= 1.0 and theirs_per >= ours_per
        ok_all &= ok
        print(f"Ceres {cer['ceres_version']} via pycolmap {cer['pycolmap_version']} ({cer['linear_solver']}, "
              f"{cer['num_threads']} thread): {cer['time_s']:6.2f} s, {cer['iterations']} iterations, final image "
              f"cost {cer['final_cost']:.6f} (relative to ours {cer['final_cost'] / our_cost - 1:+.1e})  "
              f"-> ours is {ratio:.2f}x Ceres' speed in total, {theirs_per / ours_per:.2f}x per iteration "
              f"({ours_per:.3f} s against {theirs_per:.3f} s) [targets >= 1: {'met' if ok else 'MISSED'}]")
    except ImportError:
        print("Ceres: pycolmap not installed (pip install -r requirements-bench.txt); comparison skipped")
    if os.environ.get("BENCH_SKIP_SCIPY"):
        print("scipy least_squares: skipped (BENCH_SKIP_SCIPY)")
        return ok_all
    from . import baselines
    xbar, s = baselines.normalisation(X0)
    c0 = float(np.median(inner[:, 0]))
    A0 = baselines.normalise_dlt(a_mm, c0, xbar, s)
    sci = baselines.scipy_dlt(xy, sigma, si, pi, inner[:, 0], inner[:, 1],
                              inner[:, 2], A0, X0, c0, k=1e8, jac="analytic",
                              k_schedule=(1e2, 1e4, 1e6, 1e8))
    ratio = sci["time_s"] / ours
    ok = ratio >= 15.0
    ok_all &= ok
    print(f"scipy least_squares (trf, sparse analytic Jacobian, penalty continuation to k = 1e8): "
          f"{sci['time_s']:7.1f} s, {sci['nfev']} evaluations, final image cost {sci['image_cost']:.6f} "
          f"(relative to ours {sci['image_cost'] / our_cost - 1:+.1e}) -> ours is {ratio:.1f}x faster "
          f"[target >= 15: {'met' if ok else 'MISSED'}]")
    return ok_all
