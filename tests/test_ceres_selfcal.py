"""The Ceres baseline of the self-calibrating adjustment (bench/ceres_selfcal.py, bench/bench_selfcal.py).

A small digital block (about 2,000 targets, 64 photographs, a tenth of the bench camera's distortion, noise
0.5 px = the a-priori sigma) through the import and triangulate stages, then our self-calibrating adjustment
and Ceres' from the same start.  Both must reach the same cost, within the tolerance
``bench.bench_selfcal.cost_tolerance`` derives: the best OPENCV camera's misfit to our estimated camera (E, in
cost units) plus three standard deviations of its cross term with the noise (``3 sqrt(2 E)``) plus half the
0.999 quantile of chi^2 with two degrees of freedom (6.9: the parameters one model has and the other lacks,
COLMAP's fy and our K3).  About 9 cost units here, 1e-3 of the cost; measured: 0.1.

Needs pycolmap (requirements-bench.txt), which the main test environment does not install: skipped without it.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pycolmap")

from bench import bench_selfcal as B  # noqa: E402
from bench import ceres_selfcal as cs  # noqa: E402
from pipeline.core.block import adjustment as blocks  # noqa: E402

N_POINTS = 2000
SCALE = 0.1


@pytest.fixture(scope="module")
def compared(tmp_path_factory):
    root = tmp_path_factory.mktemp("selfcal")
    folder, build = root / "project", root / "build"
    B.make_project(B.scene(N_POINTS, SCALE), folder, build, in_process=True)
    prep = B.prepare(folder, build)
    mine = B.ours(prep)
    inp = B.ceres_inputs(prep)
    cer = cs.ceres_selfcal(**inp, linear_solver="DENSE_SCHUR", num_threads=1, trace=True)
    obs = (inp["xy"], inp["sigma"], inp["station_index"], inp["point_index"])
    mine["measured_cost"] = cs.eq31_measured_cost(*obs, mine["a_mm"], mine["X"], *mine["interior_mm"],
                                                  mine["coef_mm"])
    fit = cs.best_opencv_fit(inp["xy"], inp["sigma"], *mine["interior_mm"], mine["coef_mm"])
    return {"prep": prep, "ours": mine, "ceres": cer, "inp": inp, "obs": obs, "fit": fit}


def test_both_converge_to_the_same_cost(compared):
    mine, cer = compared["ours"], compared["ceres"]
    assert mine["converged"]
    assert "CONVERGENCE" in cer["termination"]
    assert cer["num_residuals"] == 2 * len(compared["inp"]["xy"])  # every observation is in Ceres' problem
    tol = B.cost_tolerance(compared["fit"]["cost"])
    assert tol < 2e-3 * cer["final_cost"]  # the tolerance is a small part of the cost
    assert abs(mine["measured_cost"] - cer["final_cost"]) <= tol
    # both fit the noise: sigma0 near 1 on the same redundancy
    for cost in (mine["image_cost"], cer["final_cost"]):
        assert 0.95 < np.sqrt(2 * cost / mine["redundancy"]) < 1.05


def test_ceres_cost_is_the_reprojection_cost(compared):
    """Ceres' final cost, unwhitened by the bench's units, is the numpy OPENCV reprojection cost."""
    cer = compared["ceres"]
    assert cs.opencv_cost(cer, *compared["obs"]) == pytest.approx(cer["final_cost"], rel=1e-9)
    assert cer["trace"][0]["cost"] == pytest.approx(cer["initial_cost"], rel=1e-6)
    assert cer["trace"][-1]["cost"] == pytest.approx(cer["final_cost"], rel=1e-6)


def test_own_objective_is_colmaps_metric(compared):
    """With eq. 3.1 on the adjusted image coordinates (the default, docs/calibrate.md) our objective is the cost
    of the measured coordinates, COLMAP's metric: the bench's independent evaluation (the simulator's fixed-point
    inverse of eq. 3.1) gives it to rounding. (With the correction at the measured coordinates it was 0.1-0.3 %
    larger: the residual of the corrected coordinate.)"""
    mine = compared["ours"]
    assert abs(mine["image_cost"] / mine["measured_cost"] - 1) < 1e-9


def test_timed_adjustment_is_the_stages(compared):
    """The adjustment the bench times is the calibrate stage's round (adjust_block, rejection off)."""
    prep, mine = compared["prep"], compared["ours"]
    result = blocks.adjust_block(prep["block"], prep["norm"], prep["model"], prep["a_mm"], prep["X_m"].copy(),
                                 prep["extra0"], quadratic_stop=False)
    assert len(result.rounds) == 1
    assert result.rounds[0]["iterations"] == mine["iterations"]
    assert result.rounds[0]["sigma0"] == pytest.approx(mine["sigma0"], rel=1e-9)


def test_first_order_mapping_of_the_coefficients():
    """The best OPENCV camera for an eq. 3.1 camera has, to first order, opencv_from_eq31's coefficients."""
    rng = np.random.default_rng(4)
    xy = rng.uniform([-11.7, -7.8], [11.7, 7.8], (4000, 2))
    coef = np.array([8e-6, -1e-8, 0.0, 1e-6, -1e-6])
    fit = cs.best_opencv_fit(xy, 0.00195, 35.4, 0.031, -0.018, coef)
    k1, k2, p1, p2 = cs.opencv_from_eq31(coef, 35.4)
    assert fit["params"][4] == pytest.approx(k1, rel=0.02)
    assert fit["params"][6] == pytest.approx(p1, rel=0.05)
    assert fit["params"][7] == pytest.approx(p2, rel=0.05)
    assert fit["max_sigma"] < 0.05  # at a tenth of the bench distortion the models agree within the noise
