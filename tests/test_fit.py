"""The fit stage on simulated towers with known truth (tolerances from the noise)."""

from __future__ import annotations

import copy
import dataclasses
import json
import logging

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from conftest import FILM_PROJECT, design_toml
from pipeline import simulate
from pipeline.core.shell import hyperboloid as hb
from pipeline.core.shell import frame as shell_frame
from pipeline.errors import PipelineError
from pipeline.io.csvfiles import read_meridian_table
from pipeline.io.settings import load_settings
from pipeline.io.tables import StageOutputs, provenance
from pipeline.stages import fit

SIGMA = 0.005  # m per coordinate

def settings_from(folder, text: str):
    """Settings as the stage reads them: ``text`` written to ``folder/project.toml`` and loaded."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "project.toml").write_text(text)
    return load_settings(folder / "project.toml")


FIT_TOML = '[fit]\nazimuth_reference_target = "M01R13"\n'


@pytest.fixture(scope="module")
def settings(tmp_path_factory):
    return settings_from(tmp_path_factory.mktemp("project"), FILM_PROJECT + design_toml() + FIT_TOML)


@pytest.fixture(scope="module")
def survey():
    return simulate.simulate(simulate.cet_iasi_spec())


def with_table(settings, name: str, **changes):
    """A variant of one table of ``settings``."""
    return dataclasses.replace(settings, **{name: dataclasses.replace(getattr(settings, name), **changes)})


def inputs_from(points_xyz, names, settings, seed=0, datum="control", scale=None):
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
            "datum_kind": datum, "settings": settings, "design_table": None}, cov


def true_xyz(survey):
    t = survey.true_points
    return t[["X", "Y", "Z"]].to_numpy(), t["point"].to_numpy()


def test_deviations_match_the_truth_within_their_sigmas(survey, settings):
    """RMS(deviation - true deviation) <= 1.2 RMS(sigma_deviation), three seeds; the truth is the same estimator
    (the reference fit outside the zones, pipeline.core.shell.reference) on the true points with the same
    weights, and the true deviation the true point's distance from it."""
    P, names = true_xyz(survey)
    diffs, sigmas = [], []
    for seed in range(3):
        inputs, cov = inputs_from(P, names, settings, seed)
        out = fit.run(inputs)
        exact = copy.deepcopy(inputs)
        exact["points"][["X", "Y", "Z"]] = P
        truth = fit.run(exact)
        true_params = np.array([truth["shape"][k] for k in hb.PARAMETERS])
        rho, z = hb.tower_coordinates(P, true_params)
        true_d, _, _ = hb.orthogonal_distance(rho, z, true_params[3], true_params[4])
        dev = out["deviations"]
        diffs.append(dev["deviation_mm"].to_numpy() - true_d * 1e3)
        sigmas.append(dev["sigma_deviation_mm"].to_numpy())
        s = out["shape"]
        est = np.array([s[k] for k in hb.PARAMETERS])
        sig = np.array([s[f"sigma_{k}"] for k in hb.PARAMETERS])
        assert np.all(np.abs(est - true_params) < 3 * sig), (est - true_params) / sig
        assert not s["points_excluded"]  # the real deformation (bulges of 25-50 mm) stays in the fit
        assert s["converged"] and s["last_step"] < 1e-10
    rms_diff = np.sqrt(np.mean(np.concatenate(diffs) ** 2))
    rms_sigma = np.sqrt(np.mean(np.concatenate(sigmas) ** 2))
    assert rms_diff <= 1.2 * rms_sigma, (rms_diff, rms_sigma)
    assert rms_diff >= 0.5 * rms_sigma  # the sigmas are not inflated either


def test_identical_deviations_in_a_moved_object_frame(survey, settings):
    P, names = true_xyz(survey)
    inputs, cov = inputs_from(P, names, settings, seed=4)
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


def test_azimuth_height_and_lean_in_the_site_frame(survey, settings):
    """The simulator's site frame is levelled (Z up); meridian 1 is azimuth 0, clockwise from above."""
    P, names = true_xyz(survey)
    inputs, _ = inputs_from(P, names, settings, seed=5)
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


def test_the_published_azimuth_reference_reproduces_the_azimuths(survey, settings):
    """azimuth_zero_direction / azimuth_clockwise of shape.json: unit, perpendicular to the axis, and
    with :func:`shell_frame.azimuths` they give azimuth_deg back, in both senses."""
    P, names = true_xyz(survey)
    for sense in ("clockwise", "anticlockwise"):
        inputs, _ = inputs_from(P, names, with_table(settings, "fit", azimuth_sense=sense), seed=13)
        out = fit.run(inputs)
        s, dev = out["shape"], out["deviations"]
        u, axis = np.array(s["azimuth_zero_direction"]), np.array(s["axis_direction"])
        assert s["azimuth_clockwise"] is (sense == "clockwise")
        assert abs(np.linalg.norm(u) - 1) < 1e-12 and abs(u @ axis) < 1e-12
        X = dev[["X", "Y", "Z"]].to_numpy()
        az = shell_frame.azimuths(X, np.array([s["X0"], s["Y0"], s["Z0"]]), axis, u, s["azimuth_clockwise"])
        assert np.max(np.abs((az - dev["azimuth_deg"].to_numpy() + 180) % 360 - 180)) < 1e-9
        ref = X[dev["point"].to_numpy() == "M01R13"][0] - np.array([s["X0"], s["Y0"], s["Z0"]])
        assert (ref - (ref @ axis) * axis) @ u > 0.999 * np.linalg.norm(ref - (ref @ axis) * axis)


def test_an_adjustment_stopped_early_says_so(survey, settings, caplog):
    P, names = true_xyz(survey)
    inputs, _ = inputs_from(P, names, settings, seed=14)
    with caplog.at_level(logging.WARNING, logger="pipeline.fit"):
        out = fit.run(inputs, max_iterations=1)
    s = out["shape"]
    assert s["converged"] is False and s["iterations"] == 1
    assert s["last_step"] > 1e-10 and "relative to r" in s["last_step_unit"]
    assert s["convergence"]["gauss_helmert"]["max_iterations"] == 1
    lines = [r for r in caplog.records if "Gauss-Helmert" in r.getMessage()]
    assert len(lines) == 1 and lines[0].levelno == logging.WARNING
    assert "did not converge" in lines[0].getMessage()
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="pipeline.fit"):
        assert fit.run(inputs)["shape"]["converged"] is True
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]


def write_calibrate(build, inputs):
    """A build folder as the calibrate stage leaves it."""
    with StageOutputs(build / "calibrate", provenance("calibrate", {"observations.csv": "0" * 64}),
                      last="points.parquet") as files:
        files.parquet("points.parquet", inputs["points"])
        files.parquet("stations.parquet", pd.DataFrame({"station": ["S1"], "Xc": [0.0], "Yc": [120.0],
                                                        "Zc": [1.5]}))
        files.json("summary.json", {"datum_kind": inputs["datum_kind"]})


def test_main_reads_project_toml_and_writes_convergence_and_azimuth_keys(survey, tmp_path):
    P, names = true_xyz(survey)
    settings = settings_from(tmp_path / "project",
                             FILM_PROJECT + design_toml() + '[fit]\nazimuth_reference_station = "S1"\n')
    inputs, _ = inputs_from(P, names, settings, seed=15)
    write_calibrate(tmp_path / "build", inputs)
    fit.main(tmp_path / "project", tmp_path / "build")
    shape = json.loads((tmp_path / "build" / "fit" / "shape.json").read_text())
    assert shape["converged"] is True and isinstance(shape["last_step"], float) and shape["last_step_unit"]
    assert shape["azimuth_reference"] == "station S1" and shape["azimuth_clockwise"] is True
    assert len(shape["azimuth_zero_direction"]) == 3
    for key in (*hb.PARAMETERS, "sigma0", "iterations", *(f"sigma_{k}" for k in hb.PARAMETERS)):  # the contract
        assert key in shape
    dev = pd.read_parquet(tmp_path / "build" / "fit" / "deviations.parquet")
    assert list(dev.columns[:7]) == ["point", "azimuth_deg", "height_m", "deviation_mm", "sigma_deviation_mm",
                                     "radial_deviation_mm", "design_deviation_mm"]
    # the exclusion's reason and test value, the zone of deformation (docs/fit.md), as written
    assert dev["excluded_reason"].isna().all() and dev["exclusion_statistic"].dtype == float
    assert dev["zone"].dtype.kind == "i" and set(dev["zone"]) >= {-1}
    assert shape["outlier_test"]["rule"].startswith("isolated targets only")
    assert shape["deformation_zone_rule"]["sigma_level"] == 3.0 and isinstance(shape["deformation_zones"], list)
    for zone in shape["deformation_zones"]:
        assert (dev["zone"] == zone["zone"]).sum() == zone["targets"]
        assert zone["centre_height_above_base_m"] == pytest.approx(zone["centre_height_m"] + 78.0)
    fit.main(tmp_path / "project", tmp_path / "build", max_iterations=1)
    assert json.loads((tmp_path / "build" / "fit" / "shape.json").read_text())["converged"] is False


def test_design_deviation_recovers_the_simulated_deformation(survey, settings):
    """design_deviation_mm against the simulator's normal displacement from the design shape."""
    P, names = true_xyz(survey)
    inputs, _ = inputs_from(P, names, settings, seed=6)
    dev = fit.run(inputs)["deviations"].set_index("point")
    truth = survey.true_points.set_index("point")
    diff = dev["design_deviation_mm"].to_numpy(float) - truth.loc[dev.index, "normal_displacement_mm"].to_numpy()
    sigma = dev["sigma_deviation_mm"].to_numpy()
    # the design is placed on the fitted throat and axis, which the deformation itself moves by a few mm
    assert np.sqrt(np.mean(diff ** 2)) <= 1.2 * np.sqrt(np.mean(sigma ** 2)) + 3.0
    assert np.corrcoef(dev["design_deviation_mm"].to_numpy(float),
                       truth.loc[dev.index, "normal_displacement_mm"].to_numpy())[0, 1] > 0.9


def test_a_point_off_the_shell_is_excluded_and_does_not_pull_the_fit(survey, settings):
    P, names = true_xyz(survey)
    clean, cov = inputs_from(P, names, settings, seed=7)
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
    assert s["convergence"]["outlier_rounds"]["converged"] and s["convergence"]["outlier_rounds"]["iterations"] > 1
    for k in hb.PARAMETERS:
        assert abs(s[k] - ref[k]) < 1e-6 * s[f"sigma_{k}"], k
    dev = out["deviations"].set_index("point")
    assert dev.loc["M10R05", "excluded"] and dev.loc["M10R05", "deviation_mm"] > 1000
    assert dev.loc["M10R05", "exceeds_tolerance"]
    # each with its reason: alone against its neighbours on the shell (tests/test_shell_exclusion.py)
    for name in ("M10R05", "M20R20"):
        assert dev.loc[name, "excluded_reason"].startswith("isolated: ")
        assert dev.loc[name, "exclusion_statistic"] > s["outlier_test"]["k"]


def test_meridian_table_and_two_hyperbolas_agree_with_the_hyperboloid(survey, settings, tmp_path):
    P, names = true_xyz(survey)
    inputs, _ = inputs_from(P, names, settings, seed=8)
    hyper = fit.run(inputs)["deviations"]["design_deviation_mm"].to_numpy(float)
    tower = simulate.Tower()
    heights = np.linspace(0.0, 110.0, 2201)
    table = tmp_path / "meridian.csv"
    pd.DataFrame({"height_m": heights, "radius_m": tower.radius(heights)}).to_csv(table, index=False)
    tab = dict(inputs, settings=with_table(settings, "design", shape="meridian-table", meridian_table="meridian.csv"),
               design_table=read_meridian_table(table))
    assert np.max(np.abs(fit.run(tab)["deviations"]["design_deviation_mm"].to_numpy(float) - hyper)) < 0.05
    two = dict(inputs, settings=with_table(settings, "design", shape="two-hyperbolas", c_lower=tower.c,
                                           c_upper=tower.c))
    assert np.max(np.abs(fit.run(two)["deviations"]["design_deviation_mm"].to_numpy(float) - hyper)) < 1e-9


def test_without_design_and_in_a_free_network(survey, tmp_path):
    P, names = true_xyz(survey)
    bare = settings_from(tmp_path, FILM_PROJECT + FIT_TOML)
    inputs, _ = inputs_from(P, names, bare, seed=9, datum="free")
    out = fit.run(inputs)
    assert out["deviations"]["design_deviation_mm"].isna().all()
    assert out["shape"]["tolerance_mm"] == 100.0 and out["shape"]["tolerance_against"].startswith("best-fit")
    assert not out["shape"]["axis_tilt"]["determinable"]
    assert out["shape"]["design"] is None


def test_bad_settings_are_one_line_errors(survey, settings, tmp_path):
    P, names = true_xyz(survey)
    inputs, _ = inputs_from(P, names, with_table(settings, "fit", azimuth_reference_target="NOPE"), seed=10)
    with pytest.raises(PipelineError, match="fit.azimuth_reference_target.*NOPE"):
        fit.run(inputs)
    with pytest.raises(PipelineError, match="design.c"):  # at load: the shape's keys (settings.py)
        settings_from(tmp_path / "no-c", FILM_PROJECT + design_toml().replace("c = 56.04\n", ""))
    bad = tmp_path / "m.csv"
    bad.write_text("height_m,radius_m\n0,40\n10,abc\n")
    with pytest.raises(PipelineError, match="line 3, column radius_m: value 'abc'"):
        read_meridian_table(bad)
    with pytest.raises(PipelineError, match="calibrate stage has not run"):
        fit.read_inputs(tmp_path, tmp_path)


def test_points_that_are_no_tower_are_a_one_line_error(survey, settings):
    rng = np.random.default_rng(11)
    flat = np.column_stack([rng.uniform(0, 1, 100), rng.uniform(0, 1, 100), np.zeros(100)])  # a calibration sheet
    inputs, _ = inputs_from(flat, np.array([f"P{i}" for i in range(100)]),
                            with_table(settings, "fit", azimuth_reference_target="P0"), seed=12)
    with pytest.raises(PipelineError, match="no hyperboloid of revolution fits the 100 calibrated points"):
        fit.run(inputs)


def test_exceedance_with_its_uncertainty():
    """Beyond tolerance only where the tolerance is exceeded at the confidence (one-sided, k = 1.645 at 95 %),
    possibly beyond where the tolerance lies within the deviation's interval."""
    from pipeline.core.shell.fit import exceedance

    tol = 70.0
    d = np.array([65.0, -110.0, 71.0, 20.0, -71.0])  # 5 below (sigma 15); 40 above (sigma 5); ...
    s = np.array([15.0, 5.0, 0.5, 5.0, 20.0])
    beyond, possibly, k = exceedance(d, s, tol, 0.95)
    assert k == pytest.approx(1.6449, abs=1e-4)
    assert list(beyond) == [False, True, True, False, False]
    assert list(possibly) == [True, False, False, False, True]
    beyond99, possibly99, _ = exceedance(d, s, tol, 0.9999)
    assert list(beyond99) == [False, True, False, False, False] and possibly99[2]


def test_the_groups_are_the_connected_components_of_their_links():
    """zones.group_labels (a compiled union-find) against scipy's connected_components over the graph of its links
    (two members of one sign, either among the other's neighbours), numbered alike, on random neighbour tables with
    repeated entries, zero and NaN signs."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    from pipeline.core.shell import zones

    rng = np.random.default_rng(11)
    for _ in range(200):
        n = int(rng.integers(2, 300))
        neighbours = np.column_stack([np.arange(n)] + [rng.integers(0, n, n) for _ in range(int(rng.integers(1, 9)))])
        member = rng.random(n) < rng.random()
        sign = rng.choice([-1.0, 1.0, 0.0, np.nan], n)
        index = np.flatnonzero(member)
        rows, cols = [], []
        for a, i in enumerate(index):
            for j in neighbours[i]:
                if j != i and member[j] and np.sign(sign[j]) == np.sign(sign[i]):
                    rows.append(a)
                    cols.append(int(np.searchsorted(index, j)))
        expected = np.full(n, -1)
        if len(index):
            graph = csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(index), len(index)))
            expected[index] = connected_components(graph, directed=False)[1]
        assert np.array_equal(zones.group_labels(member, sign, neighbours.astype(np.int32)), expected)
