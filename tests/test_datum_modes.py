"""What the block's datum and scale add to its shape covariance (pipeline.core.block.datum.datum_part), and what the
scale rests on: on cet-iasi as a free network (scale from its two distances between 2-ray targets) and with its
five control points in the levelled site frame."""

from __future__ import annotations

import json
import logging
import shutil

import numpy as np
import pytest

from conftest import CET_IASI
from pipeline.__main__ import main as cli
from pipeline.io.target_covariance import read_target_covariance
from pipeline.io.paths import BuildPaths
from pipeline.io.tables import point_covariance_matrices, read_json, read_parquet


@pytest.fixture(scope="module")
def builds(tmp_path_factory):
    """cet-iasi through fit, with its control (the sample) and without it (a free network)."""
    out = {}
    logging.getLogger("pipeline").setLevel(logging.ERROR)
    try:
        for kind in ("control", "free"):
            project = tmp_path_factory.mktemp(kind) / "cet-iasi"
            shutil.copytree(CET_IASI, project)
            if kind == "free":
                (project / "control.csv").unlink()
            build = project.parent / "build"
            for stage in ("import", "triangulate", "calibrate", "fit"):
                assert cli([stage, str(project), "--build", str(build)]) == 0
            out[kind] = BuildPaths(build)
    finally:
        logging.getLogger("pipeline").setLevel(logging.NOTSET)
    return out


@pytest.mark.parametrize("kind", ["control", "free"])
def test_every_block_is_the_shape_block_and_the_datum_modes(builds, kind):
    """cov_j = shape_cov_j + sum_i sign_i u_ij u_ij' for every target (the decomposition is exact)."""
    folder = builds[kind].calibrate
    points = read_parquet(folder.points)
    summary = read_json(folder.summary)
    cov, shape = point_covariance_matrices(points), point_covariance_matrices(points, "shape_")
    modes = read_target_covariance(folder, points, summary)
    datum = read_parquet(folder.datum_modes)
    k = len(summary["datum_covariance"]["signs"])
    U = np.stack([datum[[f"datum_{i + 1:02d}_{a}" for a in "XYZ"]].to_numpy() for i in range(k)], axis=2)
    W = np.einsum("nik,k,njk->nij", U, np.array(summary["datum_covariance"]["signs"], float), U)
    assert np.abs(cov - shape - W).max() < 1e-12 * np.abs(cov).max()
    assert np.abs(modes.blocks() - cov).max() < 1e-12 * np.abs(cov).max()  # own blocks + all the modes
    assert np.all(np.linalg.eigvalsh(modes.own) >= -1e-15)


def test_the_free_network_shares_its_scale_only(builds):
    """Inner constraints leave the errors no shift or rotation: the scale is all the datum adds; it rests on the
    two distances between 2-ray targets, which the warning names with what would help."""
    record = read_json(builds["free"].calibrate.summary)["datum_covariance"]
    sigmas = record["similarity_sigmas"]
    assert all(sigmas[k] < 1e-9 for k in ("tX", "tY", "tZ", "rX", "rY", "rZ"))
    assert 300 < record["scale_sigma_ppm"] < 900  # 40 simulated epochs of this network: 580 ppm spread
    assert record["scale_rests_on_weak_targets"] and record["scale_from"] == "2 distance(s)"
    assert [d["ends_rays"] for d in record["distances"]] == [[2, 2], [2, 2]]
    warning = record["warnings"][0]
    assert "M01R01-M04R01" in warning and "M19R01-M22R01" in warning and "control points" in warning
    summary = read_json(builds["free"].calibrate.summary)
    assert warning in summary["warnings"]
    shape = read_json(builds["free"].fit.shape)
    assert shape["scale_sigma_ppm"] == pytest.approx(record["scale_sigma_ppm"])
    assert shape["precision"]["scale_rests_on_weak_targets"] and not shape["axis_tilt"]["determinable"]
    # the throat radius carries it: r sigma at least the scale's part of it
    assert shape["sigma_r"] >= 0.95 * record["scale_sigma_ppm"] * 1e-6 * shape["r"]


def test_control_gives_the_vertical_and_the_scale(builds):
    record = read_json(builds["control"].calibrate.summary)["datum_covariance"]
    sigmas = record["similarity_sigmas"]
    assert all(sigmas[k] > 0 for k in ("tX", "tY", "tZ", "rX", "rY", "rZ", "scale"))
    assert not record["scale_rests_on_weak_targets"] and not record["warnings"]
    assert record["scale_from"] == "control (5 points) and 2 distance(s)"
    tilt = read_json(builds["control"].fit.shape)["axis_tilt"]
    assert tilt["determinable"] and 0 < tilt["sigma_tilt_mm_per_m"] < 0.5
    truth = json.loads((CET_IASI / "truth" / "truth.json").read_text())["spec"]["deformation"]
    true = truth["lean_mm_per_m"] * 1e-3 * np.array([np.sin(np.radians(truth["lean_azimuth_deg"])),
                                                     np.cos(np.radians(truth["lean_azimuth_deg"]))]) * 1e3
    error = np.array(tilt["lean_vector_mm_per_m"]) - true  # the site frame is the control's: no transform
    z2 = error @ np.linalg.solve(np.array(tilt["lean_covariance"]), error)
    assert z2 < 13.8  # chi-square(2) at 0.001


def test_one_distance_is_a_warning_naming_it():
    """The scale from one distance only is unchecked: a warning naming it, whatever its ends; two distances
    between well-intersected targets are none."""
    from pipeline.core.block import datum

    X = np.array([[0.0, 0.0, 0.0], [20.0, 0.0, 0.0], [0.0, 20.0, 0.0], [20.0, 20.0, 0.0]])
    cov = np.broadcast_to(np.eye(3) * 1e-4, (4, 3, 3))
    names = np.array(["A", "B", "C", "D"])
    one = datum.scale_support(X, cov, np.array([5, 5, 5, 5]), names, np.array([[0, 1]]), np.array([20.0]),
                              np.array([0.002]), names, 5e-4, "free", 0, 1)
    assert one["scale_rests_on_weak_targets"] and "one distance only (unchecked): A-B" in one["warnings"][0]
    two = datum.scale_support(X, cov, np.array([5, 5, 5, 5]), names, np.array([[0, 1], [2, 3]]),
                              np.array([20.0, 20.0]), np.array([0.002, 0.002]), names, 4e-4, "free", 0, 2)
    assert not two["scale_rests_on_weak_targets"] and not two["warnings"]
    assert [d["share"] for d in two["distances"]] == pytest.approx([0.5, 0.5])
    weak = datum.scale_support(X, cov, np.array([2, 5, 5, 5]), names, np.array([[0, 1], [2, 3]]),
                               np.array([20.0, 20.0]), np.array([0.002, 0.002]), names, 4e-4, "free", 0, 2)
    assert weak["scale_rests_on_weak_targets"] and "A-B" in weak["warnings"][0] and "C-D" not in weak["warnings"][0]
