"""The fit stage on simulated towers with known truth (tolerances from the noise)."""

from __future__ import annotations

import copy

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from pipeline.stages import fit
from pipeline.io.csvfiles import read_meridian_table

from pipeline.core import hyperboloid as hb

from pipeline import simulate
from pipeline.io.settings import SCHEMA
from pipeline.errors import PipelineError

SIGMA = 0.005  # m per coordinate


def default_config():
    config = {table: {k.name: k.default for k in keys} for table, keys in SCHEMA.items()}
    tower = simulate.Tower()
    config["design"] |= {"shape": "hyperboloid", "throat_radius": tower.throat_radius, "c": tower.c,
                         "throat_height": tower.throat_height, "bottom_height": tower.bottom_height,
                         "top_height": tower.top_height, "wall_thickness": tower.wall_thickness}
    config["fit"] |= {"azimuth_reference_target": "M01R13"}
    return config


@pytest.fixture(scope="module")
def survey():
    return simulate.simulate(simulate.cet_iasi_spec())


def inputs_from(points_xyz, names, seed=0, config=None, datum="control", scale=None):
    """Calibrate-stage-like points: coordinates with noise drawn from their (varied, correlated) covariances."""
    rng = np.random.default_rng(seed)
    n = len(points_xyz)
    L = rng.normal(0, 0.25, (n, 3, 3)) * SIGMA + np.eye(3) * SIGMA
    cov = np.matmul(L, L.transpose(0, 2, 1)) if scale is None else scale
    X = points_xyz + np.einsum("nij,nj->ni", np.linalg.cholesky(cov), rng.normal(0, 1, (n, 3)))
    frame = pd.DataFrame({"point": names, "X": X[:, 0], "Y": X[:, 1], "Z": X[:, 2],
                          "cov_XX": cov[:, 0, 0], "cov_XY": cov[:, 0, 1], "cov_XZ": cov[:, 0, 2],
                          "cov_YY": cov[:, 1, 1], "cov_YZ": cov[:, 1, 2], "cov_ZZ": cov[:, 2, 2], "n_rays": 4})
    return {"points": frame, "stations": pd.DataFrame({"station": [], "Xc": [], "Yc": [], "Zc": []}),
            "datum_kind": datum, "config": config or default_config(), "design_table": None}, cov


def true_xyz(survey):
    t = survey.true_points
    return t[["X", "Y", "Z"]].to_numpy(), t["point"].to_numpy()


def test_deviations_match_the_truth_within_their_sigmas(survey):
    """RMS(deviation - true deviation) <= 1.2 RMS(sigma_deviation), three seeds; the true deviation
    is the true point's distance from the best fit to the true points (same weights)."""
    P, names = true_xyz(survey)
    diffs, sigmas = [], []
    for seed in range(3):
        inputs, cov = inputs_from(P, names, seed)
        out = fit.run(inputs)
        truth_fit = hb.fit(P, cov)
        rho, z = hb.tower_coordinates(P, truth_fit.params)
        true_d, _ = hb.orthogonal_distance(rho, z, truth_fit.params[3], truth_fit.params[4])
        dev = out["deviations"]
        diffs.append(dev["deviation_mm"].to_numpy() - true_d * 1e3)
        sigmas.append(dev["sigma_deviation_mm"].to_numpy())
        s = out["shape"]
        est = np.array([s[k] for k in hb.PARAMETERS])
        sig = np.array([s[f"sigma_{k}"] for k in hb.PARAMETERS])
        assert np.all(np.abs(est - truth_fit.params) < 3 * sig)
        assert not s["points_excluded"]  # the real deformation (bulges of 25-50 mm) stays in the fit
    rms_diff = np.sqrt(np.mean(np.concatenate(diffs) ** 2))
    rms_sigma = np.sqrt(np.mean(np.concatenate(sigmas) ** 2))
    assert rms_diff <= 1.2 * rms_sigma, (rms_diff, rms_sigma)
    assert rms_diff >= 0.5 * rms_sigma  # the sigmas are not inflated either


def test_identical_deviations_in_a_moved_object_frame(survey):
    P, names = true_xyz(survey)
    inputs, cov = inputs_from(P, names, seed=4)
    base = fit.run(inputs)["deviations"]
    R = Rotation.from_euler("zyx", [70, -40, 125], degrees=True).as_matrix()
    t = np.array([-3000.0, 1500.0, 250.0])
    moved = copy.deepcopy(inputs)
    pts = moved["points"]
    X = pts[["X", "Y", "Z"]].to_numpy() @ R.T + t
    C = np.matmul(np.matmul(R, cov), R.T)
    pts[["X", "Y", "Z"]] = X
    for name, (i, j) in {"cov_XX": (0, 0), "cov_XY": (0, 1), "cov_XZ": (0, 2), "cov_YY": (1, 1),
                         "cov_YZ": (1, 2), "cov_ZZ": (2, 2)}.items():
        pts[name] = C[:, i, j]
    other = fit.run(moved)["deviations"]
    for col in ("deviation_mm", "sigma_deviation_mm", "radial_deviation_mm", "height_m", "linearised_deviation_mm"):
        assert np.max(np.abs(other[col] - base[col])) < 1e-6, col
    assert np.max(np.abs((other["azimuth_deg"] - base["azimuth_deg"] + 180) % 360 - 180)) < 1e-7
    assert np.max(np.abs(other["design_deviation_mm"].to_numpy(float) - base["design_deviation_mm"].to_numpy(float))) < 1e-6


def test_azimuth_height_and_lean_in_the_site_frame(survey):
    """The simulator's site frame is levelled (Z up); meridian 1 is azimuth 0, clockwise from above."""
    P, names = true_xyz(survey)
    inputs, _ = inputs_from(P, names, seed=5)
    out = fit.run(inputs)
    dev = out["deviations"].set_index("point")
    truth = survey.true_points.set_index("point")
    daz = (dev["azimuth_deg"] - truth["azimuth_deg"] + 180) % 360 - 180
    assert np.abs(daz).max() < 0.2  # deg: the lean and the noise move the points about the fitted axis
    assert abs(dev.loc["M01R13", "azimuth_deg"] % 360) < 1e-9 or abs(dev.loc["M01R13", "azimuth_deg"] - 360) < 1e-9
    tower = survey.spec.tower
    assert np.abs(dev["height_above_base_m"] - truth["height_m"]).max() < 0.15
    tilt = out["shape"]["axis_tilt"]
    lean = survey.spec.deformation
    assert tilt["determinable"]
    assert abs(tilt["tilt_mm_per_m"] - lean.lean_mm_per_m) < 0.15
    assert abs((tilt["lean_azimuth_deg"] - lean.lean_azimuth_deg + 180) % 360 - 180) < 15
    # ring fits see the simulated ovalization (30 mm at the top, 15 mm at the bottom, n = 2)
    rings = out["shape"]["rings"]
    assert len(rings) == fit.RING_BANDS
    top = rings[-1]
    assert 15.0 < top["ovalization_mm"] < 45.0
    assert abs((top["ovalization_azimuth_deg"] - lean.ovalization_azimuth_deg + 90) % 180 - 90) < 15
    assert out["shape"]["base_radius_m"] == pytest.approx(tower.radius(tower.bottom_height), abs=0.05)


def test_design_deviation_recovers_the_simulated_deformation(survey):
    """design_deviation_mm against the simulator's normal displacement from the design shape."""
    P, names = true_xyz(survey)
    inputs, _ = inputs_from(P, names, seed=6)
    dev = fit.run(inputs)["deviations"].set_index("point")
    truth = survey.true_points.set_index("point")
    diff = dev["design_deviation_mm"].to_numpy(float) - truth.loc[dev.index, "normal_displacement_mm"].to_numpy()
    sigma = dev["sigma_deviation_mm"].to_numpy()
    # the design is placed on the fitted throat and axis, which the deformation itself moves by a few mm
    assert np.sqrt(np.mean(diff ** 2)) <= 1.2 * np.sqrt(np.mean(sigma ** 2)) + 3.0
    assert np.corrcoef(dev["design_deviation_mm"].to_numpy(float),
                       truth.loc[dev.index, "normal_displacement_mm"].to_numpy())[0, 1] > 0.9


def test_a_point_off_the_shell_is_excluded_and_does_not_pull_the_fit(survey):
    P, names = true_xyz(survey)
    clean, cov = inputs_from(P, names, seed=7)
    without = copy.deepcopy(clean)
    without["points"] = without["points"][~without["points"]["point"].isin(["M10R05", "M20R20"])]
    ref = fit.run(without)["shape"]  # the fit the outliers must not change
    dirty = copy.deepcopy(clean)
    pts = dirty["points"]
    # a target on a platform 1.5 m outside the shell, and a surviving blunder of 0.3 m
    for name, offset in (("M10R05", 1.5), ("M20R20", 0.3)):
        i = int(np.flatnonzero(pts["point"] == name)[0])
        radial = np.array([pts.loc[i, "X"], pts.loc[i, "Y"], 0.0])
        pts.loc[i, ["X", "Y"]] += (offset * radial / np.linalg.norm(radial))[:2]
    out = fit.run(dirty)
    s = out["shape"]
    assert set(s["points_excluded"]) == {"M10R05", "M20R20"}
    for k in hb.PARAMETERS:
        assert abs(s[k] - ref[k]) < 1e-6 * s[f"sigma_{k}"], k
    dev = out["deviations"].set_index("point")
    assert dev.loc["M10R05", "excluded"] and dev.loc["M10R05", "deviation_mm"] > 1000
    assert dev.loc["M10R05", "exceeds_tolerance"]


def test_meridian_table_and_two_hyperbolas_agree_with_the_hyperboloid(survey, tmp_path):
    P, names = true_xyz(survey)
    inputs, _ = inputs_from(P, names, seed=8)
    hyper = fit.run(inputs)["deviations"]["design_deviation_mm"].to_numpy(float)
    tower = simulate.Tower()
    heights = np.linspace(0.0, 110.0, 2201)
    table = tmp_path / "meridian.csv"
    pd.DataFrame({"height_m": heights, "radius_m": tower.radius(heights)}).to_csv(table, index=False)
    tab = copy.deepcopy(inputs)
    tab["config"]["design"] |= {"shape": "meridian-table", "meridian_table": "meridian.csv"}
    tab["design_table"] = read_meridian_table(table)
    assert np.max(np.abs(fit.run(tab)["deviations"]["design_deviation_mm"].to_numpy(float) - hyper)) < 0.05
    two = copy.deepcopy(inputs)
    two["config"]["design"] |= {"shape": "two-hyperbolas", "c_lower": tower.c, "c_upper": tower.c}
    assert np.max(np.abs(fit.run(two)["deviations"]["design_deviation_mm"].to_numpy(float) - hyper)) < 1e-9


def test_without_design_and_in_a_free_network(survey):
    P, names = true_xyz(survey)
    config = default_config()
    config["design"] = {k: None for k in config["design"]}
    config["tolerance"]["deviation_mm"] = None
    inputs, _ = inputs_from(P, names, seed=9, config=config, datum="free")
    out = fit.run(inputs)
    assert out["deviations"]["design_deviation_mm"].isna().all()
    assert out["shape"]["tolerance_mm"] == 100.0 and out["shape"]["tolerance_against"].startswith("best-fit")
    assert not out["shape"]["axis_tilt"]["determinable"]


def test_bad_settings_are_one_line_errors(survey, tmp_path):
    P, names = true_xyz(survey)
    inputs, _ = inputs_from(P, names, seed=10)
    inputs["config"]["fit"]["azimuth_reference_target"] = "NOPE"
    with pytest.raises(PipelineError, match="fit.azimuth_reference_target.*NOPE"):
        fit.run(inputs)
    inputs["config"]["fit"]["azimuth_reference_target"] = "M01R13"
    inputs["config"]["design"]["c"] = None
    with pytest.raises(PipelineError, match="design.c"):
        fit.run(inputs)
    bad = tmp_path / "m.csv"
    bad.write_text("height_m,radius_m\n0,40\n10,abc\n")
    with pytest.raises(PipelineError, match="line 3, column radius_m: value 'abc'"):
        read_meridian_table(bad)
    with pytest.raises(PipelineError, match="calibrate stage has not run"):
        fit.read_inputs(tmp_path, tmp_path)


def test_points_that_are_no_tower_are_a_one_line_error(survey):
    rng = np.random.default_rng(11)
    flat = np.column_stack([rng.uniform(0, 1, 100), rng.uniform(0, 1, 100), np.zeros(100)])  # a calibration sheet
    inputs, _ = inputs_from(flat, np.array([f"P{i}" for i in range(100)]), seed=12)
    inputs["config"]["fit"]["azimuth_reference_target"] = "P0"
    with pytest.raises(PipelineError, match="no hyperboloid of revolution fits the 100 calibrated points"):
        fit.run(inputs)
