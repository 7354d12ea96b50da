"""A modern digital survey (issue 13): ``make calibrate`` from the imported block, triangulate and calibrate.

The block: :func:`bench.scenes.digital_survey` (64 photographs of 6000 x 4000 px of 3.9 um, 35 mm lens
with K1 8e-5, K2 -1e-7, P1 1e-5, P2 -1e-5; 98,050 targets, about 528,000 image points), image noise
0.5 px = the a-priori sigma, two measured distances for the scale, the default settings (interior per
station, K1..P2, blunder rounds). Each stage runs in a fresh process, as ``make calibrate`` runs them;
the import stage's time is the baseline. Targets: triangulate + calibrate under 60 s and every stage
under 2 GB; sigma0 within [0.95, 1.05]; the points' errors after a similarity fit to the truth
within [0.8, 1.25] of their shape sigmas (``shape_cov_*``, RMS over RMS); K1..P2 within 3 sigma of the truth.

Then the fit, render and report stages on the same build (fresh processes): the report of the 98,000-target
block, in its large-survey form (``docs/report.md``). Targets: render + report under 60 s, the PDF under 60
pages.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline import simulate

from .bench_calibrate import run_stage
from .scenes import digital_survey

N_POINTS = 98_000
TERMS = ("K1", "K2", "K3", "P1", "P2")


def _similarity_fit(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``source`` moved onto ``target`` by their least-squares similarity (rotation, shift, scale)."""
    ms, mt = source.mean(0), target.mean(0)
    A, B = source - ms, target - mt
    U, S, Vt = np.linalg.svd(B.T @ A)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    scale = np.trace(np.diag(S) @ D) / np.sum(A * A)
    return scale * A @ R.T + mt


def accuracy(survey: simulate.Survey, build: Path) -> dict:
    """sigma0, the points' RMS error over RMS sigma and the distortion terms' errors in sigmas."""
    summary = json.loads((build / "calibrate" / "summary.json").read_text())
    pts = pd.read_parquet(build / "calibrate" / "points.parquet")
    truth = survey.true_points.set_index("point").loc[pts["point"], ["X", "Y", "Z"]].to_numpy()
    # the shape: a single realisation of the datum and of the two distances' scale (some 5 mm at the
    # shell from 2 mm distance sigmas) would decide a comparison of the full covariances
    aligned = _similarity_fit(pts[["X", "Y", "Z"]].to_numpy(), truth)
    err2 = np.sum((aligned - truth) ** 2, axis=1)
    var = pts[["shape_cov_XX", "shape_cov_YY", "shape_cov_ZZ"]].sum(axis=1).to_numpy()
    true_terms = survey.spec.camera.distortion
    return {"sigma0": summary["sigma0"], "error_over_sigma": float(np.sqrt(err2.mean() / var.mean())),
            "terms_in_sigmas": {t: (summary[t] - true_terms.get(t, 0.0)) / summary[f"sigma_{t}"] for t in TERMS},
            "rejected": summary["observations_rejected"], "observations": summary["observations"]}


def run(n_points: int = N_POINTS) -> bool:
    spec = dataclasses.replace(digital_survey(n_points), distances=None)  # two chords of the base ring
    survey = simulate.simulate(spec)
    with tempfile.TemporaryDirectory() as tmp:
        folder, build = Path(tmp) / "digital", Path(tmp) / "build"
        simulate.write_project(survey, folder, {"name": "digital benchmark", "epoch": "2026-01-01"})
        t_imp, _, _ = run_stage("import", folder, build)
        t_tri, peak_tri, _ = run_stage("triangulate", folder, build)
        t_cal, peak_cal, last = run_stage("calibrate", folder, build)
        acc = accuracy(survey, build)
        report = large_report(folder, build)
    total, peak = t_tri + t_cal, max(peak_tri, peak_cal)
    print(f"block: 64 photographs, {len(survey.true_points):,} targets, {len(survey.observations):,} image "
          f"points, distortion {survey.spec.camera.distortion}")
    print(f"import stage (baseline): {t_imp:6.2f} s")
    ok_time = total < 60.0 and peak < 2048
    print(f"triangulate {t_tri:6.2f} s + calibrate {t_cal:6.2f} s = {total:6.2f} s = {total / t_imp:.1f}x the "
          f"import; peak memory {peak:,.0f} MB  [targets 60 s, 2 GB: {'met' if ok_time else 'MISSED'}]")
    terms = ", ".join(f"{t} {v:+.2f}" for t, v in acc["terms_in_sigmas"].items())
    ok_acc = (0.95 <= acc["sigma0"] <= 1.05 and 0.8 <= acc["error_over_sigma"] <= 1.25
              and all(abs(v) <= 3 for v in acc["terms_in_sigmas"].values()))
    print(f"sigma0 {acc['sigma0']:.3f}; point error / sigma {acc['error_over_sigma']:.3f}; distortion - truth in "
          f"sigmas: {terms}; {acc['rejected']:,} of {acc['observations']:,} observations rejected  "
          f"[targets: {'met' if ok_acc else 'MISSED'}]")
    print(f"  {last.split(' INFO ')[-1]}")
    ok_report = report["render"] + report["report"] < 60.0 and report["pages"] < 60
    print(f"its report (fit {report['fit']:.1f} s and assess {report['assess']:.1f} s before): render "
          f"{report['render']:.1f} s + report "
          f"{report['report']:.1f} s = {report['render'] + report['report']:.1f} s, {report['pages']} pages  "
          f"[targets 60 s, 60 pages: {'met' if ok_report else 'MISSED'}]")
    return ok_time and ok_acc and ok_report


def large_report(folder: Path, build: Path) -> dict:
    """The fit, assess, render and report stages on a calibrated build (fresh processes): their wall seconds and
    the PDF's pages."""
    out = {stage: run_stage(stage, folder, build)[0] for stage in ("fit", "assess", "render", "report")}
    info = subprocess.run(["pdfinfo", str(build / "report.pdf")], capture_output=True, text=True).stdout
    out["pages"] = int(next(line.split()[-1] for line in info.splitlines() if line.startswith("Pages:")))
    return out


if __name__ == "__main__":
    sys.exit(0 if run(int(sys.argv[1]) if len(sys.argv) > 1 else N_POINTS) else 1)
