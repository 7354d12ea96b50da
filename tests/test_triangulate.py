"""The triangulate stage on simulated networks with known truth (tolerances from the noise)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest

from pipeline.core.block import dlt

from pipeline import simulate

from pipeline.stages import triangulate
from pipeline.errors import PipelineError

from conftest import REPO, similarity_fit, survey_tables

SIGMA = 0.01  # mm, image noise = a-priori sigma


SEEDS = (21, 22, 23, 24)  # pooled: one survey's errors are dominated by a few block-wide modes (the scale)


def run_triangulate(tables):
    return triangulate.run(tables, tables["settings"])


def clean_spec(**changes):
    """cet-iasi geometry without lens distortion and with the nominal interior orientation."""
    cam = dataclasses.replace(simulate.telemar(), distortion={}, principal_point=(0.0, 0.0))
    base = dataclasses.replace(simulate.SurveySpec(), camera=cam, n_meridians=36, n_rings=26,
                               noise_sigma=SIGMA, apriori_sigma=SIGMA, seed=SEEDS[0])
    return dataclasses.replace(base, **changes)


def _runs(tmp_path_factory, name, **changes):
    runs = []
    for seed in SEEDS:
        survey = simulate.simulate(clean_spec(seed=seed, **changes))
        tables = survey_tables(survey, tmp_path_factory.mktemp(f"{name}{seed}") / "p")
        runs.append((survey, tables, triangulate.run(tables, tables["settings"])))
    return runs


@pytest.fixture(scope="module")
def clean_runs(tmp_path_factory):
    return _runs(tmp_path_factory, "clean")


@pytest.fixture(scope="module")
def blunder_runs(tmp_path_factory):
    return _runs(tmp_path_factory, "blunder", blunder_fraction=0.01)


@pytest.fixture(scope="module")
def clean(clean_runs):
    return clean_runs[0]


def point_errors(survey, out):
    truth = survey.true_points.set_index("point").loc[out["points"]["point"], ["X", "Y", "Z"]].to_numpy()
    est = out["points"][["X", "Y", "Z"]].to_numpy()
    aligned = similarity_fit(est, truth, with_scale=False)  # scale comes from the distances
    cov_trace = out["points"][["cov_XX", "cov_YY", "cov_ZZ"]].sum(axis=1).to_numpy()
    return aligned - truth, cov_trace


def pooled_rms(runs):
    """RMS 3D point error and RMS predicted 3D sigma over several surveys."""
    errors, variances = [], []
    for survey, _, out in runs:
        err, cov_trace = point_errors(survey, out)
        errors.append(np.sum(err ** 2, 1))
        variances.append(cov_trace)
    return np.sqrt(np.mean(np.concatenate(errors))), np.sqrt(np.mean(np.concatenate(variances)))


def test_sigma0_and_predicted_precision(clean_runs):
    for _, _, out in clean_runs:
        s = out["summary"]
        assert 0.9 <= s["sigma0"] <= 1.1
        assert s["datum_kind"] == "free" and "inner constraints" in s["datum"]
        assert s["observations_rejected"] <= 0.005 * s["observations"]
    rms_error, rms_sigma = pooled_rms(clean_runs)
    assert 0.8 <= rms_error / rms_sigma <= 1.25, (rms_error, rms_sigma)


def test_constraints_hold_at_convergence(clean):
    _, _, out = clean
    st = out["stations"]
    a = st[[f"a{i}" for i in range(1, 12)]].to_numpy()
    Q1, Q2, Q3, Q4, Q5, Q6 = dlt.q_values(a)
    c, xp, yp = 401.35, 0.0, 0.0
    F1 = Q1 - Q2 + (Q5 ** 2 - Q4 ** 2) / Q3  # eq. 2.4, in the contract's mm / m units
    F2 = Q6 - Q4 * Q5 / Q3
    F3 = Q4 / Q3 - xp
    F4 = Q5 / Q3 - yp
    F5 = Q1 / Q3 - (Q4 / Q3) ** 2 - c ** 2
    assert np.all(np.abs(F1) <= 1e-9 * Q1) and np.all(np.abs(F2) <= 1e-9 * np.sqrt(Q1 * Q2))
    assert np.all(np.abs(F3) <= 1e-9 * c) and np.all(np.abs(F4) <= 1e-9 * c)
    assert np.all(np.abs(F5) <= 1e-9 * c ** 2)
    assert np.allclose(st["c"], c, rtol=1e-9) and np.allclose(st[["xp", "yp"]], 0.0, atol=1e-9 * c)


def test_orientation_recovered_from_the_dlt(clean):
    """Projection centres and rotations of eq. 3.12 against the truth (after the same similarity)."""
    survey, _, out = clean
    truth = survey.true_stations.set_index("station").loc[out["stations"]["station"]]
    # frame-free: distances between projection centres. A centre ~110 m from ~70 targets of 10 um
    # (1:275) is fixed to a few cm; the scale (two 20 m taped distances of 2 mm: 7e-5 relative) adds
    # up to 5 cm (3 sigma) over 240 m; 0.2 m bounds 3 sigma of both (measured: 0.09 m)
    est = out["stations"][["Xc", "Yc", "Zc"]].to_numpy()
    tru = truth[["Xc", "Yc", "Zc"]].to_numpy()
    d_est = np.linalg.norm(est[:, None] - est[None], axis=2)
    d_tru = np.linalg.norm(tru[:, None] - tru[None], axis=2)
    assert np.abs(d_est - d_tru).max() < 0.2
    R = out["stations"][[f"r{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)]].to_numpy().reshape(-1, 3, 3)
    assert np.allclose(np.matmul(R, R.transpose(0, 2, 1)), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(R), 1.0)
    # the relative rotation between two stations is frame-independent
    Rt = truth[[f"r{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)]].to_numpy().reshape(-1, 3, 3)
    rel = np.matmul(R[1:], R[0].T)
    rel_true = np.matmul(Rt[1:], Rt[0].T)
    assert np.abs(rel - rel_true).max() < 1e-3


def test_equals_the_independent_collinearity_adjustment(clean):
    """Same minimum as a separate adjustment with 6 exterior-orientation parameters per station."""
    import oracle_collinearity as oracle

    survey, tables, out = clean
    obs = tables["observations"]
    st = out["stations"]
    interior = pd.DataFrame({"station": st["station"], "c": 401.35, "xp": 0.0, "yp": 0.0})
    start_stations = st[["station", "Xc", "Yc", "Zc"] + [f"r{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)]]
    used = out["residuals"][~out["residuals"]["outlier"]][["station", "point"]]
    obs = obs.merge(used, on=["station", "point"])
    ref = oracle.adjust_collinearity(obs[["station", "point", "x", "y", "sigma_x", "sigma_y", "rho_xy"]],
                                     interior, start_stations, out["points"][["point", "X", "Y", "Z"]],
                                     distances=tables["distances"])
    mine = out["points"].set_index("point")
    theirs = ref["points"].set_index("point").loc[mine.index, ["X", "Y", "Z"]].to_numpy()
    moved = similarity_fit(theirs, mine[["X", "Y", "Z"]].to_numpy(), with_scale=False)
    sigma = np.sqrt(mine[["cov_XX", "cov_YY", "cov_ZZ"]].to_numpy())
    rel = np.abs(moved - mine[["X", "Y", "Z"]].to_numpy()) / sigma
    assert rel.max() < 0.01, rel.max()
    assert ref["sigma0"] == pytest.approx(out["summary"]["sigma0"], rel=1e-6)


def test_cet_iasi_converges_from_automatic_approximations(sample_build):
    """The committed sample, its triangulate stage as the session's sample build ran it (conftest.sample_build)."""
    import json

    folder = sample_build.build / "triangulate"
    out = {"summary": json.loads((folder / "summary.json").read_text()),
           "points": pd.read_parquet(folder / "points.parquet")}
    s = out["summary"]
    assert s["iterations"] <= 6  # the paper needed 4
    assert all(r["iterations"] <= 8 for r in s["blunder_test"]["rounds"])
    assert 15.0 < s["rms_residual_um"] < 22.0
    assert set(out["points"].columns) >= {"point", "X", "Y", "Z", "cov_XX", "cov_XY", "cov_XZ", "cov_YY",
                                          "cov_YZ", "cov_ZZ", "n_rays"}
    assert len(out["points"]) == 932


def test_blunders_are_found_in_rounds(clean_runs, blunder_runs):
    """1% of observations made gross errors of 20 to 200 sigma (the clean twins share all else)."""
    found = false = n_blunders = n_good = 0
    for survey, _, out in blunder_runs:
        truth = survey.true_observations[["station", "point", "blunder"]]
        res = out["residuals"].merge(truth, on=["station", "point"])
        found += (res["outlier"] & res["blunder"]).sum()
        false += (res["outlier"] & ~res["blunder"]).sum()
        n_blunders += res["blunder"].sum()
        n_good += (~res["blunder"]).sum()
        assert len(out["summary"]["blunder_test"]["rounds"]) <= 6  # many rejections per round
        assert (res.loc[res["outlier"], "w"].dropna() > 3).all()  # NaN: points that cannot be intersected
    assert found / n_blunders >= 0.95, found / n_blunders
    assert false / n_good <= 0.005, false / n_good
    rms_blunder, _ = pooled_rms(blunder_runs)
    rms_clean, _ = pooled_rms(clean_runs)
    assert rms_blunder <= 1.10 * rms_clean, (rms_blunder, rms_clean)


def test_station_that_cannot_be_oriented(tmp_path):
    survey = simulate.simulate(clean_spec())
    obs = survey.observations
    # station S1-1 keeps 6 points, none of them seen by any other station
    lonely = obs[obs["station"] == "S1-1"].head(6).copy()
    lonely["point"] = [f"X{i}" for i in range(6)]
    other = lonely.copy()
    other["station"] = "S1-2"
    survey.observations = pd.concat([obs[obs["station"] != "S1-1"], lonely, other], ignore_index=True)
    with pytest.raises(PipelineError, match="cannot be oriented"):
        run_triangulate(survey_tables(survey, tmp_path / "p"))


def test_control_points_define_the_datum(tmp_path):
    """With control.csv the coordinates come out in the control frame (eq. 3.3), no transform needed."""
    control = ("M01R05", "M10R20", "M19R05", "M28R20", "M05R26", "M23R01")
    survey = simulate.simulate(clean_spec(control=control, control_sigma=0.003, distances=()))
    out = run_triangulate(survey_tables(survey, tmp_path / "c"))
    s = out["summary"]
    assert s["datum_kind"] == "control" and 0.9 <= s["sigma0"] <= 1.1
    truth = survey.true_points.set_index("point").loc[out["points"]["point"], ["X", "Y", "Z"]].to_numpy()
    err = out["points"][["X", "Y", "Z"]].to_numpy() - truth  # no alignment: the control is the datum
    var = out["points"][["cov_XX", "cov_YY", "cov_ZZ"]].to_numpy()
    # one survey: block-wide modes dominate, so a wider band than the pooled test above
    assert 0.6 <= np.sqrt(np.mean(err ** 2)) / np.sqrt(np.mean(var)) <= 1.6


def test_one_or_two_control_points_are_an_error(tmp_path):
    survey = simulate.simulate(clean_spec(control=("M01R05", "M19R05")))
    with pytest.raises(PipelineError, match="cannot define the datum"):
        run_triangulate(survey_tables(survey, tmp_path / "c"))


@pytest.mark.parametrize("stage", ["triangulate", "calibrate"])
def test_a_capped_iteration_count_is_reported_as_not_converged(stage, sample_build, tmp_path, caplog):
    """max_iterations = 1 stops the adjustment early: summary.json says so and the stage warns in one line."""
    import json
    import shutil

    from pipeline.stages import calibrate

    project = tmp_path / "p"
    shutil.copytree(REPO / "sample_projects" / "cet-iasi", project)
    toml = (project / "project.toml").read_text()
    build = tmp_path / "b"
    for done in ("import", "triangulate"):  # the committed sample's, as the session's sample build made them
        shutil.copytree(sample_build.build / done, build / done)
    summary = json.loads((build / "triangulate" / "summary.json").read_text())
    assert summary["converged"] is True and summary["last_correction_m"] < 1e-4  # a full step below 1e-4 spread
    converged_step = summary["last_correction_m"]
    (project / "project.toml").write_text(toml + "\n[adjustment]\nmax_iterations = 1\nreject_blunders = false\n")
    with caplog.at_level("WARNING"):
        {"triangulate": triangulate, "calibrate": calibrate}[stage].main(project, build)
    summary = json.loads((build / stage / "summary.json").read_text())
    assert summary["converged"] is False and summary["iterations"] == 1 and summary["max_iterations"] == 1
    assert summary["last_correction_m"] > converged_step
    lines = [r.getMessage() for r in caplog.records if "without converging" in r.getMessage()]
    assert len(lines) == 1 and f"{stage}: the adjustment stopped at 1 iterations" in lines[0]
