"""The self-calibrating adjustment (the calibrate stage's) against Ceres on the same data (issue 13, item 2).

The block: :func:`bench.scenes.digital_survey` (64 photographs of 6000 x 4000 px, 3.9 um, 35 mm lens,
about 98,000 targets seen some 5.3 times each), image noise 0.5 px = the a-priori sigma, the project
set to ``[calibration] interior = "per-camera"`` (one c, xp, yp and one K1..P2 for the camera) and
``[adjustment] reject_blunders = false`` (one adjustment, no rounds).  The pipeline's import and
triangulate stages run on it (child processes, untimed); both adjustments start from the triangulate
stage's output: its stations' poses (nominal c = 35.0 mm and principal point 0, 0 held there) and points,
the camera's nominal interior and zero distortion.

* ours: the calibrate stage's model and start (:func:`prepare`, as ``pipeline.stages.calibrate.run``
  builds them), one call of ``pipeline.core.block.gauss_newton.adjust`` timed alone (the precision,
  covariances and outputs the stage computes afterwards are not timed: Ceres computes none);
* Ceres: :func:`bench.ceres_selfcal.ceres_selfcal` (COLMAP's OPENCV camera, all eight intrinsics
  refined), ``solve()`` timed, each of DENSE_SCHUR and SPARSE_SCHUR; the faster is compared.

Both sides run on one thread (numba's kernels and the BLAS; Ceres' ``num_threads``), then on two
(:data:`THREADS`).

Two distortions: the camera's (K1 8e-5 mm^-2, K2 -1e-7, P1 1e-5, P2 -1e-5: a correction of 43 px at the
format's corner by eq. 3.1; the issue's "about 100 px" is not what its coefficients give) and a tenth of it.  The
models differ (``bench/ceres_selfcal.py``'s docstring), by an amount second order in the distortion:
:func:`bench.ceres_selfcal.best_opencv_fit` measures it on the observations, and :func:`cost_tolerance`
turns it into the tolerance within which the two final costs must agree.  The costs are compared in
COLMAP's metric (our solution's predicted measured coordinates, eq. 3.1 inverted exactly, against the
measurements); each side's own objective is printed too (they differ to first order: where the residual
is taken).  At 2.3 times the distortion (100 px at the corner) the triangulate stage cannot orient the
block ("the block cannot be oriented consistently from the images"), so there is no start to compare from.

Target, judged on one thread in every case whose costs agree within the tolerance: ours no slower than
Ceres, in total and per iteration (the fastest of ``REPEATS`` interleaved runs of each side); the two-thread
figures are printed beside them.
``python -m bench.bench_selfcal [N_POINTS] [--scale S ...] [--repeats R] [--default-threads]`` runs the
comparison at other sizes and distortions (``--default-threads``: also Ceres on every core, not judged).
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numba
import numpy as np
import scipy.stats
import threadpoolctl

from pipeline import simulate
from pipeline.core.block import adjustment as blocks
from pipeline.core.block import calibration, intersection, normals
from pipeline.core.camera import geometry
from pipeline.core.block.datum import choose_minimal_datum
from pipeline.core.camera.distortion import TERMS, correction, term_scales
from pipeline.core.block.gauss_newton import Options, adjust
from pipeline.io import blocks as block_io
from pipeline.io.paths import BuildPaths
from pipeline.io.settings import load_settings
from pipeline.stages import calibrate as calibrate_stage

from . import ceres_selfcal as cs
from .scenes import digital_survey

REPO = Path(__file__).resolve().parent.parent
N_POINTS = 98_000
SCALES = (1.0, 0.1)
SOLVERS = ("DENSE_SCHUR", "SPARSE_SCHUR")
# a cost difference below this is not worth a parameter: the chi^2 quantile's half for the two parameters
# in which the models differ (COLMAP's fy, our K3), at 0.999
PARAMETER_ALLOWANCE = 0.5 * float(scipy.stats.chi2.ppf(0.999, 2))
THREADS = (1, 2)  # each side on one thread, then on two (numba's kernels and the BLAS; Ceres' num_threads)
REPEATS = 3  # each adjustment run this many times, interleaved; the fastest run of each side is compared
CONVERGED_WITHIN = 0.01  # cost units: "at the final cost" for the iteration counts to convergence


def _no_huge_pages():
    """As ``python -m pipeline`` does (``pipeline.__main__._no_huge_pages``), so that our adjustment runs
    here as it runs in the stage."""
    if "NUMPY_MADVISE_HUGEPAGE" not in os.environ:
        np._core.multiarray._set_madvise_hugepage(False)


# ---------------------------------------------------------------------------------------------
# the block and its start


def scene(n_points: int = N_POINTS, scale: float = 1.0) -> simulate.SurveySpec:
    """:func:`bench.scenes.digital_survey` with every distortion coefficient times ``scale``."""
    spec = digital_survey(n_points)
    cam = spec.camera
    cam = dataclasses.replace(cam, distortion={t: v * scale for t, v in cam.distortion.items()})
    return dataclasses.replace(spec, camera=cam)


def corner_distortion_px(camera: simulate.Camera) -> float:
    """The length of the eq. 3.1 correction at the format's corner (x right, y up), in pixels."""
    half = np.array(camera.image_size, float) / 2 * camera.pixel_size
    d = correction(half[:1], half[1:], *camera.principal_point, camera.distortion)
    return float(np.linalg.norm(d) / camera.pixel_size)


def make_project(spec: simulate.SurveySpec, folder: Path, build: Path, in_process: bool = False) -> dict:
    """Write the project (per-camera interior, no blunder rounds) and run the import and triangulate stages
    on it (child processes, ``python -m pipeline``, or with ``in_process`` their ``main`` here); returns the
    survey and the stages' wall times."""
    survey = simulate.simulate(spec)
    simulate.write_project(survey, folder, {"name": "selfcal benchmark", "epoch": "2026-01-01"},
                           {"calibration": {"interior": "per-camera"}, "adjustment": {"reject_blunders": False}})
    env = dict(os.environ, PYTHONPATH=str(REPO))
    walls = {}
    for stage in ("import", "triangulate"):
        start = time.perf_counter()
        if in_process:
            import importlib

            importlib.import_module(f"pipeline.stages.{'import_' if stage == 'import' else stage}").main(folder, build)
        else:
            proc = subprocess.run([sys.executable, "-m", "pipeline", stage, str(folder), "--build", str(build)],
                                  env=env, capture_output=True, text=True)
            if proc.returncode:
                raise RuntimeError(proc.stderr)
        walls[stage] = time.perf_counter() - start
    return {"survey": survey, "walls": walls}


def prepare(folder: Path, build: Path) -> dict:
    """The calibrate stage's block, model, start values, topology and datum (untimed), built as
    ``pipeline.stages.calibrate.run`` and ``pipeline.core.block.adjustment.adjust_block``'s one round build them."""
    settings = load_settings(Path(folder) / "project.toml")
    if settings.calibration.interior != "per-camera" or settings.adjustment.reject_blunders:
        raise ValueError("the comparison needs interior = 'per-camera' and reject_blunders = false")
    paths = BuildPaths(build)
    tables = block_io.read_import(paths.import_)
    triangulated = block_io.read_block(paths.triangulate)
    block, _ = block_io.load_block(tables, settings.adjustment)
    a_mm, X_m = block_io.start_values(block, triangulated["stations"], triangulated["points"])
    missing = ~np.all(np.isfinite(X_m), axis=1)
    if missing.any():
        X_m[missing] = intersection.intersect(block, a_mm, np.flatnonzero(missing))[missing]
    setup = calibrate_stage.setup_of(settings, block.station_camera)
    if len(setup.cameras) != 1 or len(block.distance) or len(block.control_index):
        raise ValueError("the comparison needs one camera and a free network without distances or control")
    norm = blocks.normalisation(block, X_m)
    model = calibration.selfcal_model(block, norm, setup)
    extra0 = calibration.start_globals(block, setup, a_mm)
    active = np.all(np.isfinite(X_m), axis=1)[block.obs.point_index]
    used = np.unique(block.obs.point_index[active])
    point_map = np.full(len(block.point_ids), -1, np.int64)
    point_map[used] = np.arange(len(used))
    return {"settings": settings, "block": block, "setup": setup, "norm": norm, "model": model, "a_mm": a_mm,
            "X_m": X_m, "extra0": extra0, "active": active, "used": used, "point_map": point_map}


def ours(prep: dict, keep: bool = True, threads: int = 1) -> dict:
    """One self-calibrating adjustment of the prepared block, as the stage's round 1 runs it; timed alone, on
    ``threads`` threads (numba's kernels and the BLAS).

    ``setup_s``: restricting the model and building the topology and datum (the counterpart of building
    Ceres' problem); ``time_s``: ``gauss_newton.adjust`` (its initial linearisation, the iterations and the
    factorisation at the solution it forms for the precision).
    """
    block, model, norm = prep["block"], prep["model"], prep["norm"]
    active, used, point_map = prep["active"], prep["used"], prep["point_map"]
    a0 = norm.dlt_to_normal(prep["a_mm"])
    X0 = norm.points_to_normal(prep["X_m"][used])
    settings = prep["settings"].adjustment
    options = Options(max_iterations=int(settings.max_iterations), alpha=float(settings.alpha), quadratic_stop=False)
    numba.set_num_threads(threads)
    with threadpoolctl.threadpool_limits(threads):
        start = time.perf_counter()
        round_model = model.restricted(active, point_map)
        topo = normals.Topology(block.obs.station_index[active], point_map[block.obs.point_index[active]],
                                len(block.station_ids), len(used), p=round_model.p, g=round_model.g)
        datum = blocks.datum_of(block)
        if datum.kind == "free":
            datum = choose_minimal_datum(X0, np.arange(len(used)), datum.fix_scale)
        start_adjust = time.perf_counter()
        sol = adjust(round_model, a0, X0, prep["extra0"], topo, datum, options)
        end = time.perf_counter()
    if not keep:
        return {"setup_s": start_adjust - start, "time_s": end - start_adjust, "iterations": len(sol.iterations)}
    c0 = norm.c0
    interior = round_model.camera_interior(sol.extra)[0] * c0
    coef = round_model.coefficients(sol.extra)[0] / term_scales(c0)
    return {"setup_s": start_adjust - start, "time_s": end - start_adjust, "iterations": len(sol.iterations),
            "converged": sol.convergence.converged, "sol": sol, "model": round_model, "topo": topo,
            "image_cost": 0.5 * float(np.sum(sol.terms.r ** 2)), "sum_squares": sol.sum_squares,
            "redundancy": sol.redundancy, "sigma0": sol.sigma0, "interior_mm": interior, "coef_mm": coef,
            "a_mm": norm.dlt_from_normal(sol.params), "X": norm.points_from_normal(sol.X),
            "sum_squares_trace": [it.sum_squares for it in sol.iterations]}


def ceres_inputs(prep: dict) -> dict:
    """The same observations and start for :func:`bench.ceres_selfcal.ceres_selfcal` (plain arrays)."""
    block, active, point_map = prep["block"], prep["active"], prep["point_map"]
    obs = block.obs.select(active)
    if not np.allclose(obs.sigma, obs.sigma[0, 0], rtol=1e-12) or np.any(obs.rho != 0):
        raise ValueError("the comparison needs one sigma for every coordinate and no correlation")
    phys = [geometry.physical_from_dlt(a) for a in prep["a_mm"]]
    c0 = prep["norm"].c0
    start = prep["extra0"][len(prep["setup"].terms):] * c0  # the stage's start c, xp, yp of the camera
    coef0 = prep["setup"].apriori[0]
    return {"xy": obs.xy, "sigma": obs.sigma[:, 0], "station_index": obs.station_index,
            "point_index": point_map[obs.point_index], "T0": np.stack([p["T"] for p in phys]),
            "C0": np.stack([p["centre"] for p in phys]), "X0": prep["X_m"][prep["used"]],
            "c0": float(start[0]), "xp0": float(start[1]), "yp0": float(start[2]),
            "coef0": coef0 if np.any(coef0) else None}


# ---------------------------------------------------------------------------------------------
# the comparison


def cost_tolerance(fit_cost: float) -> float:
    """How far the two minima may lie apart, in cost units, for want of each other's terms.

    ``fit_cost`` is :func:`bench.ceres_selfcal.best_opencv_fit`'s cost, E: carried to the other model, a
    solution's cost moves by E plus a cross term with the noise of standard deviation ``sqrt(2 E)``; and
    each model has one parameter the other lacks (fy, K3), worth chi^2 with two degrees of freedom:
    ``E + 3 sqrt(2 E) + PARAMETER_ALLOWANCE``.
    """
    return fit_cost + 3.0 * np.sqrt(2.0 * fit_cost) + PARAMETER_ALLOWANCE


def _within(trace, final, tol=CONVERGED_WITHIN):
    """First iteration (1-based position in ``trace``) whose cost is within ``tol`` of ``final``."""
    for i, value in enumerate(trace, 1):
        if value - final <= tol:
            return i
    return len(trace)


def compare(n_points: int, scale: float, solvers=SOLVERS, default_threads=False, repeats: int = REPEATS) -> dict:
    """Both adjustments on :func:`scene` (``n_points``, distortion ``scale``); prints and returns the figures."""
    spec = scene(n_points, scale)
    with tempfile.TemporaryDirectory() as work:
        folder, build = Path(work) / "project", Path(work) / "build"
        made = make_project(spec, folder, build)
        dist = spec.camera.distortion
        walls = made["walls"]
        label = (f"digital_survey({n_points:,}), distortion x {scale:g} ("
                 f"{', '.join(f'{t} {dist[t]:.3g}' for t in TERMS)}; {corner_distortion_px(spec.camera):.1f} px at "
                 f"the corner); import {walls['import']:.1f} s, triangulate {walls['triangulate']:.1f} s (untimed)")
        out = compare_block(folder, build, label, solvers, default_threads, repeats)
    return out | {"scale": scale, "d_corner_px": corner_distortion_px(spec.camera)}


def _times(values) -> str:
    return ", ".join(f"{v:.2f}" for v in values) + " s"


def compare_block(folder: Path, build: Path, label: str = "", solvers=SOLVERS, default_threads=False,
                  repeats: int = REPEATS) -> dict:
    """Both adjustments on a project whose import and triangulate stages have run; prints and returns the
    figures."""
    _no_huge_pages()
    prep = prepare(folder, build)
    block = prep["block"]
    n_obs, m, n = int(prep["active"].sum()), len(block.station_ids), len(prep["used"])
    print(f"{label}: {m} stations, {n:,} points, {n_obs:,} observations", flush=True)

    inp = ceres_inputs(prep)
    by_threads = {t: _compare_at(prep, inp, solvers, default_threads, repeats, t) for t in THREADS
                  if t <= numba.config.NUMBA_NUM_THREADS}
    return by_threads[1] | {"n_points": n, "n_obs": n_obs, "by_threads": by_threads}


def _compare_at(prep: dict, inp: dict, solvers, default_threads: bool, repeats: int, threads: int) -> dict:
    """Both adjustments on ``threads`` threads each; prints and returns the figures."""
    print(f"-- {threads} thread{'s' if threads > 1 else ''} each", flush=True)
    mine = ours(prep, threads=threads)
    sigma = inp["sigma"]
    obs_args = (inp["xy"], sigma, inp["station_index"], inp["point_index"])
    results = {}
    for solver in solvers:
        results[solver] = cs.ceres_selfcal(**inp, linear_solver=solver, num_threads=threads, trace=True)
        results[solver]["solve_times_s"] = [results[solver]["solve_time_s"]]
        results[solver]["traced_solve_time_s"] = results[solver]["solve_time_s"]
    mine["times_s"] = [mine["time_s"]]
    for _ in range(repeats - 1):  # interleaved, the same work again; the fastest of each side is compared
        mine["times_s"].append(ours(prep, keep=False, threads=threads)["time_s"])
        for solver in solvers:
            results[solver]["solve_times_s"].append(
                cs.ceres_selfcal(**inp, linear_solver=solver, num_threads=threads)["solve_time_s"])
    mine["time_s"] = min(mine["times_s"])
    for res in results.values():
        res["solve_time_s"] = min(res["solve_times_s"])
    mine["measured_cost"] = cs.eq31_measured_cost(*obs_args, mine["a_mm"], mine["X"], *mine["interior_mm"],
                                                  mine["coef_mm"])
    r = mine["redundancy"]
    plural = "s" if threads > 1 else ""
    print(f"ours (gauss_newton.adjust, {threads} thread{plural}): {mine['time_s']:.2f} s "
          f"(runs: {_times(mine['times_s'])}; + "
          f"{mine['setup_s']:.2f} s setting up), {mine['iterations']} iterations = "
          f"{mine['time_s'] / mine['iterations']:.3f} s each, converged {mine['converged']}; own image cost "
          f"{mine['image_cost']:.6f} (sigma0 {mine['sigma0']:.5f}, redundancy {r:,}), in COLMAP's metric "
          f"{mine['measured_cost']:.6f}; c {mine['interior_mm'][0]:.5f} xp {mine['interior_mm'][1]:+.5f} yp "
          f"{mine['interior_mm'][2]:+.5f} mm, " + ", ".join(f"{t} {v:.4g}" for t, v in zip(TERMS, mine["coef_mm"])),
          flush=True)

    fit = cs.best_opencv_fit(inp["xy"], sigma, *mine["interior_mm"], mine["coef_mm"])
    tol = cost_tolerance(fit["cost"])
    print(f"model difference: the best OPENCV camera for our estimate misses it by {fit['rms_mm'] * 1e3:.4f} um RMS, "
          f"{fit['max_mm'] * 1e3:.4f} um at most ({fit['rms_sigma']:.2e} / {fit['max_sigma']:.2e} sigma) over the "
          f"observations: cost {fit['cost']:.3f} -> tolerance {tol:.2f} ({tol / mine['measured_cost']:.1e} relative)",
          flush=True)
    for res in results.values():
        res["check_cost"] = cs.opencv_cost(res, *obs_args)
        _print_ceres(res, r, mine)
    if default_threads:
        res = cs.ceres_selfcal(**inp, linear_solver=min(results, key=lambda s: results[s]["solve_time_s"]),
                               num_threads=-1)
        res["check_cost"] = cs.opencv_cost(res, *obs_args)
        res["solve_times_s"] = [res["solve_time_s"]]
        _print_ceres(res, r, mine, label=f"Ceres, COLMAP's default threads (-1: all {os.cpu_count()} cores), "
                                         f"{res['linear_solver']}")
        results["default_threads"] = res
    best = min(solvers, key=lambda s: results[s]["solve_time_s"])
    cer = results[best]
    diff = mine["measured_cost"] - cer["final_cost"]
    same = abs(diff) <= tol
    ratio_total = cer["solve_time_s"] / mine["time_s"]
    ratio_iter = (cer["solve_time_s"] / cer["iterations"]) / (mine["time_s"] / mine["iterations"])
    ok = same and ratio_total >= 1.0 and ratio_iter >= 1.0
    trace = cer.get("trace", [])[1:]  # the iterations after the start
    ceres_conv = _within([t["cost"] for t in trace], cer["final_cost"])
    # the share of its solve() time the traced run took to get there
    ceres_conv_share = trace[ceres_conv - 1]["since_solve_s"] / cer["traced_solve_time_s"] if trace else float("nan")
    our_conv = _within([0.5 * s for s in mine["sum_squares_trace"]], 0.5 * mine["sum_squares"])
    print(f"same data, faster Ceres ({best}): final costs {mine['measured_cost']:.6f} (ours, COLMAP's metric) vs "
          f"{cer['final_cost']:.6f}: difference {diff:+.4f} = {diff / cer['final_cost']:+.2e} relative, tolerance "
          f"{tol:.2f} [{'same cost' if same else 'costs DIFFER'}]; own objectives {mine['image_cost']:.6f} vs "
          f"{cer['final_cost']:.6f} ({mine['image_cost'] / cer['final_cost'] - 1:+.2e}: the two camera models differ)",
          flush=True)
    print(f"  total: ours {mine['time_s']:.2f} s vs Ceres solve() {cer['solve_time_s']:.2f} s -> ours "
          f"{ratio_total:.2f}x Ceres' speed; per iteration: {mine['time_s'] / mine['iterations']:.3f} s vs "
          f"{cer['solve_time_s'] / cer['iterations']:.3f} s -> {ratio_iter:.2f}x; within {CONVERGED_WITHIN} of the "
          f"final cost after {our_conv} (ours) and {ceres_conv} (Ceres, {100 * ceres_conv_share:.0f} % into its "
          "solve()) iterations  "
          f"[target ours >= Ceres in total and per iteration at the same cost: {'met' if ok else 'MISSED'}]",
          flush=True)
    return {"ours": mine, "ceres": results,
            "best": best, "fit": fit, "tolerance": tol, "difference": diff, "same_cost": same,
            "ratio_total": ratio_total, "ratio_iteration": ratio_iter, "ok": ok,
            "iterations_to_final": {"ours": our_conv, "ceres": ceres_conv, "ceres_share_of_solve": ceres_conv_share}}


def _print_ceres(res, r, mine, label=None):
    threads = f"{res['num_threads']} thread{'s' if res['num_threads'] > 1 else ''}"
    label = label or (f"Ceres {res['ceres_version']} via pycolmap {res['pycolmap_version']} ({res['linear_solver']}, "
                      f"{threads})")
    sigma0 = np.sqrt(2 * res["final_cost"] / r)
    inner = res["interior_mm"]
    mapped = cs.opencv_from_eq31(mine["coef_mm"], mine["interior_mm"][0])
    print(f"{label}: solve() {res['solve_time_s']:.2f} s (runs: {_times(res['solve_times_s'])}; problem built in "
          f"{res['build_time_s']:.2f} s more), {res['iterations']} "
          f"iterations ({res['successful_steps']} successful) = {res['solve_time_s'] / res['iterations']:.3f} s each; "
          f"cost {res['initial_cost']:.6g} -> {res['final_cost']:.6f} (numpy check {res['check_cost']:.6f}), sigma0 "
          f"{sigma0:.5f}; fx {inner['fx']:.5f} fy {inner['fy']:.5f} xp {inner['xp']:+.5f} yp {inner['yp']:+.5f} mm, "
          + ", ".join(f"{k} {v:.4g}" for k, v in res["distortion"].items())
          + f" (ours mapped to first order: {', '.join(f'{v:.4g}' for v in mapped)}); {res['termination']}: "
          f"{res['message']}", flush=True)


def run(n_points: int = N_POINTS, scales=SCALES, repeats: int = REPEATS) -> bool:
    """The comparison at each distortion scale; the target is judged where the costs agree."""
    import importlib.util

    if importlib.util.find_spec("pycolmap") is None:
        print("Ceres: pycolmap not installed (pip install -r requirements-bench.txt); comparison skipped")
        return True
    out = [compare(n_points, s, repeats=repeats) for s in scales]
    judged = [o for o in out if o["same_cost"]]
    if not judged:
        print("no case reached the same cost on both sides: target not judged  [MISSED]")
        return False
    for o in out:
        if not o["same_cost"]:
            print(f"distortion x {o['scale']:g}: the costs differ by {o['difference']:+.3f} (tolerance "
                  f"{o['tolerance']:.2f}): the models' difference, not judged; speed there: {o['ratio_total']:.2f}x "
                  f"in total, {o['ratio_iteration']:.2f}x per iteration")
    return all(o["ok"] for o in judged)


def main(argv=None):
    import argparse

    parser = argparse.ArgumentParser(prog="python -m bench.bench_selfcal", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("n_points", nargs="?", type=int, default=N_POINTS)
    parser.add_argument("--scale", type=float, nargs="+", default=list(SCALES), help="distortion scales")
    parser.add_argument("--repeats", type=int, default=REPEATS, help=f"runs of each adjustment (default {REPEATS})")
    parser.add_argument("--default-threads", action="store_true", help="also run Ceres with all cores")
    args = parser.parse_args(argv)
    if args.default_threads:
        for s in args.scale:
            compare(args.n_points, s, default_threads=True, repeats=args.repeats)
        return 0
    return 0 if run(args.n_points, args.scale, args.repeats) else 1


if __name__ == "__main__":
    sys.exit(main())
