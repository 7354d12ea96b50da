"""Sanity tests of the two bundle-adjustment baselines in bench/baselines.py (small simulated scene).

The Ceres baseline needs pycolmap (requirements-bench.txt), which the main test environment does not
install: those tests are skipped without it.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from bench import baselines as B
from pipeline.core.camera import geometry
from pipeline import simulate

try:
    import pycolmap  # noqa: F401

    HAS_PYCOLMAP = True
except ImportError:
    HAS_PYCOLMAP = False
needs_pycolmap = pytest.mark.skipif(not HAS_PYCOLMAP, reason="pycolmap (requirements-bench.txt) not installed")


def _spec(**changes):
    camera = dataclasses.replace(simulate.telemar(), distortion={}, principal_point=changes.pop("pp", (0.0, 0.0)))
    # distances=(): the default distance ends (M19R01, ...) do not exist with 18 meridians
    spec = dataclasses.replace(simulate.SurveySpec(), camera=camera, n_meridians=18, n_rings=8, noise_sigma=0.01,
                               apriori_sigma=0.01, seed=3, distances=())
    return dataclasses.replace(spec, **changes)


def _scene(spec, perturb=True):
    d = B.survey_arrays(simulate.simulate(spec))
    if perturb:
        d["C0"], d["T0"], d["X0"] = B.perturbed_start(d["C"], d["T"], d["X"], np.random.default_rng(1))
    else:
        d["C0"], d["T0"], d["X0"] = d["C"], d["T"], d["X"]
    d["c0"] = float(np.median(d["c"]))
    Xbar, s = B.normalisation(d["X0"])
    d["A0"] = B.normalise_dlt(B.dlt_from_pose(d["T0"], d["C0"], d["c"], d["xp"], d["yp"]), d["c0"], Xbar, s)
    d["obs"] = (d["xy"], d["sigma"], d["station_index"], d["point_index"], d["c"], d["xp"], d["yp"])
    d["redundancy"] = B.redundancy(len(d["xy"]), len(d["C"]), len(d["X"]))
    return d


@pytest.fixture(scope="module")
def scene():
    return _scene(_spec())


@pytest.fixture(scope="module")
def dlt_result(scene):
    return B.scipy_dlt(*scene["obs"], scene["A0"], scene["X0"], scene["c0"], k_schedule=B.K_SCHEDULE)


@pytest.fixture(scope="module")
def ceres_result(scene):
    return B.ceres_bundle(*scene["obs"], scene["C0"], scene["T0"], scene["X0"])


def test_dlt_helpers_match_geometry():
    rng = np.random.default_rng(0)
    T = np.stack([geometry.rotation_looking_along(rng.normal(size=3), swing_rad=rng.normal()) for _ in range(4)])
    C = rng.normal(0, 50, (4, 3))
    c, xp, yp = np.full(4, 401.35), rng.normal(0, 0.02, 4), rng.normal(0, 0.02, 4)
    a = B.dlt_from_pose(T, C, c, xp, yp)
    for j in range(4):
        np.testing.assert_allclose(a[j], geometry.dlt_from_physical(T[j], C[j], c[j], xp[j], yp[j]), rtol=1e-12)
    X = rng.normal(0, 30, (10, 3))
    Xbar, s = B.normalisation(X)
    a_n = B.normalise_dlt(a, 400.0, Xbar, s)
    np.testing.assert_allclose(B.denormalise_dlt(a_n, 400.0, Xbar, s), a, rtol=1e-10, atol=1e-12)
    for j in range(4):
        np.testing.assert_allclose(geometry.project_dlt(a_n[j], (X - Xbar) / s) * 400.0,
                                   geometry.project_dlt(a[j], X), rtol=1e-10, atol=1e-10)


def test_dlt_jacobian_matches_finite_differences(scene):
    Xbar, s = B.normalisation(scene["X0"])
    Xn = (scene["X0"] - Xbar) / s
    m, n = len(scene["A0"]), len(Xn)
    dp, da = B._datum_coordinates(Xn)
    problem = B._DLTProblem(scene["xy"] / scene["c0"], scene["sigma"] / scene["c0"], scene["station_index"],
                            scene["point_index"], m, n, scene["xp"] / scene["c0"], scene["yp"] / scene["c0"],
                            scene["c"] / scene["c0"], 3.0, dp, da, Xn[dp, da], 5.0)
    p = np.concatenate([scene["A0"].ravel(), Xn.ravel()])
    J = problem.jac(p)
    assert J.shape == (problem.n_res, problem.n_par) and J.has_sorted_indices
    rng = np.random.default_rng(2)
    for _ in range(5):  # directional derivatives, central differences
        v = rng.normal(size=p.size) * 1e-6
        fd = (problem.fun(p + v) - problem.fun(p - v)) / 2
        np.testing.assert_allclose(J @ v, fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())


def test_scipy_dlt_converges(scene, dlt_result):
    res = dlt_result
    assert res["status"] > 0
    sigma0 = np.sqrt(2 * res["image_cost"] / scene["redundancy"])
    assert 0.85 < sigma0 < 1.2
    assert res["constraint_rms"] < 1e-10
    assert res["cost"] == pytest.approx(res["image_cost"], rel=1e-6)
    # the datum coordinates stay at their start values
    for p, a in res["datum"]:
        assert res["X"][p, a] == pytest.approx(scene["X0"][p, a], abs=1e-9)
    # physical orientation recovered from the DLT: interior as given
    for j in range(0, len(res["A_mm"]), 7):
        phys = geometry.physical_from_dlt(res["A_mm"][j])
        assert phys["c"] == pytest.approx(scene["c"][j], abs=1e-6)
        assert phys["cy"] == pytest.approx(scene["c"][j], abs=1e-6)
        assert phys["xp"] == pytest.approx(scene["xp"][j], abs=1e-6)


def test_scipy_dlt_two_point_agrees(scene, dlt_result):
    res = B.scipy_dlt(*scene["obs"], scene["A0"], scene["X0"], scene["c0"], jac="2-point", k_schedule=B.K_SCHEDULE)
    assert res["image_cost"] == pytest.approx(dlt_result["image_cost"], rel=1e-6)
    np.testing.assert_allclose(res["X"], dlt_result["X"], atol=1e-4)


def test_noise_free_truth_has_zero_cost():
    # a principal point off the centre checks the sign conventions of both image frames
    d = _scene(_spec(noise_sigma=0.0, pp=(0.012, -0.008)), perturb=False)
    res = B.scipy_dlt(*d["obs"], d["A0"], d["X0"], d["c0"], max_nfev=1)
    assert res["initial_cost"] < 1e-8  # a sign or frame error gives 1e4 and more
    if HAS_PYCOLMAP:
        res = B.ceres_bundle(*d["obs"], d["C0"], d["T0"], d["X0"], max_iterations=1)
        assert res["initial_cost"] < 1e-8  # a sign or frame error gives 1e4 and more


@needs_pycolmap
def test_ceres_bundle_converges(scene, ceres_result):
    res = ceres_result
    assert "CONVERGENCE" in res["termination"] and res["iterations"] < 100
    assert res["num_threads"] == 1 and "SCHUR" in res["linear_solver"]
    sigma0 = np.sqrt(2 * res["final_cost"] / scene["redundancy"])
    assert 0.85 < sigma0 < 1.2
    # the returned orientation reproduces the reported cost
    r = []
    for j, p, xy, sig in zip(scene["station_index"], scene["point_index"], scene["xy"], scene["sigma"]):
        xy_model, _ = geometry.project_physical(res["X"][p][None], res["T"][j], res["C"][j], scene["c"][j],
                                                scene["xp"][j], scene["yp"][j])
        r.append((xy - xy_model[0]) / sig)
    assert 0.5 * np.sum(np.square(r)) == pytest.approx(res["final_cost"], rel=1e-8)
    np.testing.assert_allclose(np.einsum("mij,mkj->mik", res["T"], res["T"]), np.broadcast_to(np.eye(3), res["T"].shape),
                               atol=1e-12)


@needs_pycolmap
def test_baselines_reach_the_same_minimum(scene, dlt_result, ceres_result):
    assert dlt_result["image_cost"] == pytest.approx(ceres_result["final_cost"], rel=1e-7)
    diff = B.aligned_difference(dlt_result["X"], ceres_result["X"])
    # noise-level precision of a point: the image sigma (0.01 mm) scaled to the object at ~100 m, ~2.5 mm
    precision = 0.01 / 401.35 * 100.0
    assert np.sqrt(np.mean(np.sum(diff ** 2, axis=1))) < 1e-3 * precision
    # stations too: the DLT's physical orientation against Ceres' after the same similarity
    scale, R, t = B.similarity_transform(dlt_result["X"], ceres_result["X"])
    for j in range(0, len(scene["C"]), 5):
        centre = geometry.physical_from_dlt(dlt_result["A_mm"][j])["centre"]
        np.testing.assert_allclose(scale * R @ centre + t, ceres_result["C"][j], atol=1e-4)
