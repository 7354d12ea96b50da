"""The calibrate stage on a simulated digital-camera survey with known truth, against the
independent self-calibration oracle, and on cet-iasi (tolerances from the noise)."""

from __future__ import annotations

import dataclasses
import types
import json

import numpy as np
import pandas as pd
import pytest

from pipeline.core.block import calibration
from pipeline.stages import calibrate

from pipeline import simulate

from pipeline.stages import triangulate

import oracle_selfcal as osc
from conftest import REPO, similarity_fit, survey_tables

NOISE_PX = 0.3  # = the a-priori sigma
SEEDS = (31, 32, 33)
TERMS = ["K1", "K2", "K3", "P1", "P2"]


def digital_spec(seed):
    """24 mm lens on 6000 x 4000 px of 3.9 um, radial distortion of tens of um at the short edge
    (K1 8e-5, K2 -1.5e-7) and decentering (P1 4e-6, P2 -3e-6); 8 sites x 4 exposures with 4 deg
    pointing scatter (rolled frames), 36 meridians x 16 rings of targets."""
    return dataclasses.replace(
        simulate.SurveySpec(), camera=simulate.digital_24mm(), apriori_sigma=NOISE_PX, noise_sigma=NOISE_PX,
        n_meridians=36, n_rings=16, seed=seed,
        distances=tuple((f"M{m:02d}R06", f"M{m + 3:02d}R06") for m in (1, 10, 19, 28)),  # 30-degree chords
        network=dataclasses.replace(simulate.Network(), exposure_azimuths_deg=(-15.0, 15.0),
                                    exposure_elevations_deg=(12.0, 30.0), jitter_deg=4.0))


def with_camera(settings, **changes):
    """The settings with the (one) camera's keys changed."""
    (name, cam), = settings.camera.items()
    return dataclasses.replace(settings, camera={name: dataclasses.replace(cam, **changes)})


def _run(tmp_path_factory, seed, interior="per-camera", reject=True, at="adjusted"):
    survey = simulate.simulate(digital_spec(seed))
    extra = {"calibration": {"interior": interior, "distortion": TERMS, "distortion_at": at},
             "adjustment": {"reject_blunders": reject}}
    tables = survey_tables(survey, tmp_path_factory.mktemp(f"cal{seed}{interior}") / "p", extra_tables=extra)
    tri = triangulate.run(tables, tables["settings"])
    return survey, tables, tri, calibrate.run(tables, tri, tables["settings"])


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    return [_run(tmp_path_factory, seed) for seed in SEEDS]


@pytest.fixture(scope="module")
def per_station(tmp_path_factory):
    """Eq. 3.1 at the measured coordinates: the model of the collinearity oracle."""
    return _run(tmp_path_factory, SEEDS[0], interior="per-station", reject=False, at="measured")


@pytest.fixture(scope="module")
def no_rejection(tmp_path_factory):
    """Eq. 3.1 at the measured coordinates: the model of the collinearity oracle."""
    return _run(tmp_path_factory, SEEDS[0], reject=False, at="measured")


def errors_and_variances(survey, out):
    pts = out["points"]
    truth = survey.true_points.set_index("point").loc[pts["point"], ["X", "Y", "Z"]].to_numpy()
    aligned = similarity_fit(pts[["X", "Y", "Z"]].to_numpy(), truth, with_scale=False)  # scale: distances
    return np.sum((aligned - truth) ** 2, 1), pts[["cov_XX", "cov_YY", "cov_ZZ"]].sum(axis=1).to_numpy()


def test_distortion_within_three_sigma_of_truth(runs):
    for survey, _, _, out in runs:
        s = out["summary"]
        truth = survey.spec.camera.distortion
        for t in TERMS:
            assert abs(s[t] - truth.get(t, 0.0)) <= 3 * s[f"sigma_{t}"], (t, s[t], truth.get(t), s[f"sigma_{t}"])
        assert s["sigma_K1"] < 0.1 * abs(truth["K1"])  # determined, not merely consistent


def test_interior_within_three_sigma_of_truth(runs):
    for survey, _, _, out in runs:
        cam = survey.spec.camera
        entry = out["summary"]["cameras"]["digital"]
        truth = {"c": cam.principal_distance, "xp": cam.principal_point[0], "yp": cam.principal_point[1]}
        for q, v in truth.items():
            assert abs(entry[q] - v) <= 3 * entry[f"sigma_{q}"], (q, entry[q], v, entry[f"sigma_{q}"])
        st = out["stations"]  # every station carries the camera's interior (F3..F5, weight k)
        assert np.allclose(st["c"], entry["c"], rtol=1e-7)


def test_sigma0_and_point_errors_match_their_covariances(runs):
    errors, variances = [], []
    for _, _, _, out in runs:
        s = out["summary"]
        assert 0.9 <= s["sigma0"] <= 1.1
        # blunder test at alpha = 0.001 per image point on clean data: a few false alarms, no more
        # (points seen from one camera site only are out too, not by the test: they cannot be intersected)
        assert (out["residuals"]["rejected_in_round"] > 0).sum() <= 0.005 * s["observations"]
    for survey, _, _, out in runs:
        e, v = errors_and_variances(survey, out)
        errors.append(e)
        variances.append(v)
    ratio = np.sqrt(np.mean(np.concatenate(errors)) / np.mean(np.concatenate(variances)))
    assert 0.8 <= ratio <= 1.25, ratio


def test_single_precision_jacobians_change_nothing_the_data_resolve(runs, monkeypatch):
    """The adjustment stores its Jacobians in single precision (dlt.JACOBIAN_DTYPE, every sum over them in double):
    against double Jacobians, the same rejected image points and iterations, sigma0 to 1e-12, and every point's
    sigma and every distortion term within a tenth of sigma0's own relative standard deviation, 1 / sqrt(2 r)
    (what the data cannot resolve)."""
    from pipeline.core.block import dlt, selfcal

    _, tables, tri, single = runs[0]
    original = dlt.image_arrays

    def double_arrays(n_obs, q, jacobian_dtype=None):
        return original(n_obs, q, np.float64)

    monkeypatch.setattr(dlt, "image_arrays", double_arrays)
    monkeypatch.setattr(selfcal, "image_arrays", double_arrays)
    double = calibrate.run(tables, tri, tables["settings"])
    s, d = single["summary"], double["summary"]
    resolution = 0.1 / np.sqrt(2 * s["redundancy"])
    assert s["iterations"] == d["iterations"]
    assert s["sigma0"] == pytest.approx(d["sigma0"], rel=1e-12)
    np.testing.assert_array_equal(single["residuals"]["outlier"].to_numpy(), double["residuals"]["outlier"].to_numpy())
    for name in ("cov_XX", "cov_YY", "cov_ZZ"):
        ratio = np.sqrt(single["points"][name].to_numpy() / double["points"][name].to_numpy())
        assert np.abs(ratio - 1).max() < resolution, (name, np.abs(ratio - 1).max(), resolution)
    for term in TERMS:
        assert abs(s[term] - d[term]) < resolution * d[f"sigma_{term}"], term
        assert s[f"sigma_{term}"] == pytest.approx(d[f"sigma_{term}"], rel=resolution)


def test_much_more_accurate_than_triangulation_with_nominal_interior(runs):
    """The triangulate stage holds the nominal c, xp, yp and ignores the distortion."""
    for survey, _, tri, out in runs:
        e_cal, _ = errors_and_variances(survey, out)
        e_tri, _ = errors_and_variances(survey, tri)
        assert np.sqrt(np.mean(e_tri)) > 3 * np.sqrt(np.mean(e_cal))


def test_correlation_matrix_and_outputs(runs):
    _, _, _, out = runs[0]
    s = out["summary"]
    names = s["calibration_parameters"]
    assert names == TERMS + ["c", "xp", "yp"]
    C = np.array(s["correlation"])
    assert C.shape == (8, 8) and np.allclose(np.diag(C), 1.0) and np.allclose(C, C.T)
    assert np.all(np.linalg.eigvalsh(C) > 0)
    json.dumps(s)  # serialisable as the contract's summary.json
    for col in ("station", "a1", "a11", "Xc", "r33", "c", "xp", "yp", "sigma_c"):
        assert col in out["stations"]
    for col in ("point", "X", "cov_ZZ", "n_rays"):
        assert col in out["points"]
    for col in ("station", "point", "vx", "vy", "w", "outlier"):
        assert col in out["residuals"]


def _oracle(survey, tables, out, interior):
    """The oracle on the observations the stage used (points seen from one camera site only are left out
    by both: they cannot be intersected)."""
    used = ~out["residuals"]["outlier"].to_numpy()
    obs = tables["observations"].loc[used, ["station", "point", "x", "y", "sigma_x", "sigma_y", "rho_xy"]]
    st = survey.true_stations[["station", "Xc", "Yc", "Zc"] + osc.R_COLS]
    st = st[st["station"].isin(obs["station"])].reset_index(drop=True)
    pts = survey.true_points[["point", "X", "Y", "Z"]]
    pts = pts[pts["point"].isin(obs["point"])].reset_index(drop=True)
    cam = survey.spec.camera
    start = {"c": cam.nominal_principal_distance, "xp": 0.0, "yp": 0.0}
    if interior == "per-station":
        start = pd.DataFrame({"station": st["station"], **start})
    return osc.adjust_selfcal(obs, st, pts, start, distances=tables["distances"], terms=TERMS, interior=interior)


@pytest.mark.parametrize("interior", ["per-camera", "per-station"])
def test_equals_the_independent_collinearity_self_calibration(interior, no_rejection, per_station):
    survey, tables, _, out = no_rejection if interior == "per-camera" else per_station
    s = out["summary"]
    assert not out["residuals"]["rejected_in_round"].any()  # no blunder rejection in this run
    ref = _oracle(survey, tables, out, interior)
    assert abs(s["sigma0"] / ref["sigma0"] - 1) < 1e-5
    assert s["redundancy"] == ref["redundancy"]
    for t in TERMS:
        sig = ref["sigma_distortion"][t]
        assert abs(s[t] - ref["distortion"][t]) < 0.01 * sig, t
        assert abs(s[f"sigma_{t}"] / sig - 1) < 0.01, t
    st = out["stations"].set_index("station")
    if interior == "per-camera":
        entry = s["cameras"]["digital"]
        for q in ("c", "xp", "yp"):
            assert abs(entry[q] - ref["interior"][q]) < 0.01 * ref["sigma_interior"][q], q
            assert abs(entry[f"sigma_{q}"] / ref["sigma_interior"][q] - 1) < 0.01, q
    else:
        I, S = ref["interior"].set_index("station"), ref["sigma_interior"].set_index("station")
        for q in ("c", "xp", "yp"):
            diff = st.loc[I.index, q] - I[q]
            assert np.all(np.abs(diff) < 0.01 * S[q]), q
            assert np.allclose(st.loc[I.index, f"sigma_{q}"] / S[q], 1.0, atol=0.01), q
    # object points: the same shape (the datums differ by a rigid motion; scale from the distance)
    pts = out["points"].set_index("point")
    rp = ref["points"].set_index("point").loc[pts.index]
    moved = similarity_fit(pts[["X", "Y", "Z"]].to_numpy(), rp[["X", "Y", "Z"]].to_numpy(), with_scale=False)
    sig = np.sqrt(pts[["cov_XX", "cov_YY", "cov_ZZ"]].to_numpy())
    assert np.all(np.abs(moved - rp[["X", "Y", "Z"]].to_numpy()) < 0.01 * sig)
    # residuals, observation by observation
    res = out["residuals"][~out["residuals"]["outlier"]].set_index(["station", "point"])
    rr = ref["residuals"].set_index(["station", "point"]).loc[res.index]
    sx = tables["observations"]["sigma_x"].iloc[0]
    assert np.all(np.abs(res[["vx", "vy"]].to_numpy() - rr[["vx", "vy"]].to_numpy()) < 0.01 * sx)


def test_cet_iasi_calibrates_near_the_papers_residual(sample_build):
    """The committed sample: the stage runs from its project.toml and reports its calibration (the session's sample
    build, conftest.sample_build)."""
    s = json.loads((sample_build.build / "calibrate" / "summary.json").read_text())
    assert 0.9 <= s["sigma0"] <= 1.1
    assert abs(s["rms_residual_um"] - 18.6) < 2.0
    truth = json.loads((REPO / "sample_projects/cet-iasi/truth/truth.json").read_text())
    dist = truth["spec"]["camera"]["distortion"]
    for t in TERMS:
        assert abs(s[t] - dist.get(t, 0.0)) <= 3.5 * s[f"sigma_{t}"], t
    assert s["interior"] == "per-camera"  # one TELEMAR focused once (section 5)
    assert len(s["interior_over_stations"]["telemar"]) == 7


def test_dropping_k3_holds_it_and_sharpens_k2(tmp_path_factory, runs):
    survey = simulate.simulate(digital_spec(SEEDS[0]))
    extra = {"calibration": {"interior": "per-camera", "distortion": ["K1", "K2", "P1", "P2"]}}
    tables = survey_tables(survey, tmp_path_factory.mktemp("nok3") / "p", extra_tables=extra)
    s = calibrate.run(tables, triangulate.run(tables, tables["settings"]), tables["settings"])["summary"]
    full = runs[0][3]["summary"]
    assert s["K3"] == 0.0 and s["sigma_K3"] is None and not s["cameras"]["digital"]["K3_estimated"]
    assert s["calibration_parameters"] == ["K1", "K2", "P1", "P2", "c", "xp", "yp"]
    assert s["sigma_K2"] < 0.5 * full["sigma_K2"]  # K2 and K3 correlate strongly (r^4 and r^6 terms)
    for t in ("K1", "K2", "P1", "P2"):
        assert abs(s[t] - survey.spec.camera.distortion[t]) <= 3 * s[f"sigma_{t}"], t


def test_determinability_warnings():
    """An undetermined term (sigma above its value) and a correlation above the limit are named."""
    class Model:
        p, g = 11, 3
        terms = (0, 1, 2)
        per_camera = False

        def term_column(self, k, t):
            return t

        def coefficients(self, extra):
            return np.array([[1e-2, 1e-5, 5e-10, 0.0, 0.0]])

    class Solution:
        topo = type("T", (), {"n_stations": 0})()
        sigma0 = 1.0
        extra = np.zeros(3)
        C_reduced = np.array([[1e-8, 0, 0], [0, 1e-12, 0.99e-15 * 0.999], [0, 0.99e-15 * 0.999, 1e-18]])

    res = types.SimpleNamespace(solution=Solution(), model=Model())
    nan3 = np.full((1, 3), np.nan)
    setup = calibration.CalibrationSetup(cameras=("cam",), terms=(0, 1, 2), per_camera=False,
                                         apriori=np.zeros((1, 5)), apriori_sigma=np.full((1, 5), np.nan),
                                         interior_sigma=nan3, correlation_limit=0.98)
    out = calibration.calibration_results(res, setup, c0=1.0)
    text = " | ".join(out["warnings"])
    assert "K2 and K3 correlate at +0.989" in text
    assert "K3 = 5.000e-10 is smaller than its sigma 1.0e-09" in text
    assert "K1" not in text


def test_calibrate_needs_the_triangulate_stage(tmp_path):
    from pipeline.errors import PipelineError
    from pipeline.io.blocks import read_block
    from pipeline.io.paths import BuildPaths

    with pytest.raises(PipelineError, match="triangulate stage has not run"):
        read_block(BuildPaths(tmp_path).triangulate)


def test_a_priori_values_are_observations(tmp_path_factory):
    """A tight a-priori K1 (eq. 3.3) holds it near its value; a loose one leaves the estimate as it was."""
    survey = simulate.simulate(digital_spec(SEEDS[1]))
    extra = {"calibration": {"interior": "per-camera", "distortion": TERMS}, "adjustment": {"reject_blunders": False}}
    tables = survey_tables(survey, tmp_path_factory.mktemp("prior") / "p", extra_tables=extra)
    tri = triangulate.run(tables, tables["settings"])
    free = calibrate.run(tables, tri, tables["settings"])["summary"]
    cam = tables["settings"].camera["digital"]
    held = calibrate.run(tables, tri, with_camera(tables["settings"], K1=7.0e-5, sigma_K1=1e-9,
                                                  sigma_principal_distance=1e-5))["summary"]
    assert abs(held["K1"] - 7.0e-5) < 3e-9 and held["sigma_K1"] <= 1.01e-9 * held["sigma0"]  # a-posteriori: x sigma0
    assert held["sigma0"] > free["sigma0"]  # K1 held 12 % off its truth: the images disagree
    assert abs(held["cameras"]["digital"]["c"] - cam.principal_distance) < 3e-5
    assert held["redundancy"] == free["redundancy"] + 2
    loose = calibrate.run(tables, tri, with_camera(tables["settings"], K1=0.0, sigma_K1=1.0))["summary"]
    assert abs(loose["K1"] - free["K1"]) < 0.01 * free["sigma_K1"]


def test_a_priori_interior_per_station(tmp_path_factory):
    """Per station, a tight a-priori c and principal point (F5, F3, F4 with finite weights) hold every
    photograph's interior at the camera's nominal values; without them the stations scatter."""
    survey = simulate.simulate(digital_spec(SEEDS[2]))
    extra = {"calibration": {"interior": "per-station", "distortion": TERMS}, "adjustment": {"reject_blunders": False}}
    tables = survey_tables(survey, tmp_path_factory.mktemp("prior_st") / "p", extra_tables=extra)
    tri = triangulate.run(tables, tables["settings"])
    free = calibrate.run(tables, tri, tables["settings"])
    cam = tables["settings"].camera["digital"]
    held = calibrate.run(tables, tri, with_camera(tables["settings"], sigma_principal_distance=1e-6,
                                                  sigma_principal_point=1e-6))
    c0, (xp0, yp0) = cam.principal_distance, cam.principal_point  # 24.0, (0, 0): the nominal values
    assert free["stations"]["c"].std() > 1e-3
    assert np.abs(held["stations"]["c"] - c0).max() < 1e-5
    assert np.abs(held["stations"]["xp"] - xp0).max() < 1e-5 and np.abs(held["stations"]["yp"] - yp0).max() < 1e-5
    n = len(held["stations"])
    assert held["summary"]["redundancy"] == free["summary"]["redundancy"] + 3 * n
