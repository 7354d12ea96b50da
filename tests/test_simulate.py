"""The simulator and the committed cet-iasi sample project."""

from __future__ import annotations

import dataclasses
import filecmp

import numpy as np
import pandas as pd
import pytest

from pipeline.core.camera import distortion, geometry


from pipeline import simulate

from conftest import REPO, imported

CET = REPO / "sample_projects" / "cet-iasi"


def test_committed_sample_is_what_the_seeded_simulator_writes(tmp_path):
    simulate.write_scenario("cet-iasi", tmp_path / "cet")
    for name in ("project.toml", "observations.csv", "distances.csv", "truth/points.csv", "truth/stations.csv"):
        assert filecmp.cmp(CET / name, tmp_path / "cet" / name, shallow=False), name


def test_committed_second_epoch_is_what_the_seeded_simulator_writes(tmp_path):
    simulate.write_scenario("cet-iasi-1985", tmp_path / "cet85")
    for name in ("project.toml", "observations.csv", "distances.csv", "truth/points.csv", "truth/stations.csv",
                 "truth/displacements.csv"):
        assert filecmp.cmp(REPO / "sample_projects" / "cet-iasi-1985" / name, tmp_path / "cet85" / name,
                           shallow=False), name


def test_cet_iasi_matches_the_paper_configuration():
    result = imported(CET)
    s = result["summary"]
    assert s["points"] == 932 and s["stations"] == 48 and s["distances"] == 2
    assert result["settings"].project.simulated is True
    cam = result["settings"].camera["telemar"]
    assert cam.format_mm == (180.0, 130.0) and cam.principal_distance == pytest.approx(401.35)
    truth = pd.read_csv(CET / "truth" / "stations.csv")
    radius = np.hypot(truth["Xc"], truth["Yc"])
    assert truth["site"].nunique() == 8 and radius.between(115, 125).all()
    # every target from two camera sites at least, so that it is intersected
    sites = result["observations"].assign(site=lambda o: o["station"].str.split("-").str[0])
    assert sites.groupby("point")["site"].nunique().min() >= 2
    # image scale about 1:200 to 1:300 (DOMAIN.md): camera-target distance over c
    pts = pd.read_csv(CET / "truth" / "points.csv").set_index("point")
    obs = result["observations"]
    centres = truth.set_index("station").loc[obs["station"], ["Xc", "Yc", "Zc"]].to_numpy()
    dist = np.linalg.norm(pts.loc[obs["point"], ["X", "Y", "Z"]].to_numpy() - centres, axis=1)
    scale = np.median(dist) / (cam.principal_distance * 1e-3)
    assert 200 < scale < 300


def test_noise_gives_the_papers_rms_residual():
    """sigma = 18.6 um * sqrt(2N / r): the adjusted RMS residual expected is the paper's 18.6 um."""
    survey = simulate.simulate(simulate.cet_iasi_spec())
    n = len(survey.observations)
    r = simulate.expected_redundancy(n, 48, 932, 2)
    expected_rms = survey.noise_sigma * np.sqrt(r / (2 * n))
    assert expected_rms * 1e3 == pytest.approx(18.6, abs=0.05)
    noise = survey.true_observations[["noise_x", "noise_y"]].to_numpy()
    # sample standard deviation of 2N normal draws: within 4 standard errors of sigma
    assert abs(noise.std() / survey.noise_sigma - 1) < 4 / np.sqrt(2 * noise.size)


def test_observations_follow_eq_2_1_and_3_1():
    survey = simulate.simulate(simulate.cet_iasi_spec())
    st = survey.true_stations.set_index("station")
    pts = survey.true_points.set_index("point")
    obs = survey.observations.merge(survey.true_observations, on=["station", "point"])
    for name, group in obs.groupby("station"):
        s = st.loc[name]
        a = s[[f"a{i}" for i in range(1, 12)]].to_numpy(float)
        ideal = geometry.project_dlt(a, pts.loc[group["point"], ["X", "Y", "Z"]].to_numpy())
        measured = group[["x", "y"]].to_numpy() - group[["noise_x", "noise_y"]].to_numpy()
        corr = distortion.correction(measured[:, 0], measured[:, 1], s["xp"], s["yp"],
                                              survey.spec.camera.distortion)
        assert np.abs(measured + corr - ideal).max() < 2e-5  # the CSV's 0.01 um rounding aside


def test_deformation_field_is_of_realistic_size():
    pts = pd.read_csv(CET / "truth" / "points.csv")
    w = pts["normal_displacement_mm"]
    assert 30 < w.max() < 100 and -100 < w.min() < -30  # centimetres: bulges and dents
    lean = np.hypot(pts["axis_offset_X_mm"], pts["axis_offset_Y_mm"]) / pts["height_m"]
    assert lean.round(6).nunique() == 1 and 0.2 < lean.iloc[0] < 2.0  # mm per m


def test_blunders_and_digital_camera():
    spec = dataclasses.replace(simulate.SurveySpec(), camera=simulate.digital_24mm(), apriori_sigma=0.5,
                               network=dataclasses.replace(simulate.Network(), exposure_azimuths_deg=(0.0,),
                                                           exposure_elevations_deg=(20.0,)),
                               n_meridians=24, n_rings=10, blunder_fraction=0.01, seed=7)
    survey = simulate.simulate(spec)
    obs = survey.observations
    assert obs["x"].between(0, 6000).all() and obs["y"].between(0, 4000).all()
    truth = survey.true_observations
    assert truth["blunder"].sum() == round(0.01 * len(obs))
    size = np.hypot(truth["blunder_x"], truth["blunder_y"])[truth["blunder"]] / (0.5 * 0.0039)
    assert size.between(20, 200).all()
