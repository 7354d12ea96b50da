"""Robust estimation (the decisions around the estimates): gross errors located, real data not peeled,
a model misfit said and not cleaned, one bad image point never changing the verdict.

Simulated blocks with known truth and known gross errors, and the real networks of ../shared/realdata.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil

import numpy as np
import pandas as pd
import pytest

from pipeline import simulate
from pipeline.stages import calibrate, fit, triangulate
from pipeline.stages import import_ as import_survey

from conftest import REPO, SHARED, imported, similarity_fit, survey_tables

FILM_NOISE = 0.005  # mm: 5 um plate noise
GROSS = (20.0, 60.0)  # gross errors of 20 to 60 noise sigmas (0.1 to 0.3 mm on film)
FILM_SEEDS = (1, 2, 3, 4, 5, 6)
DIGITAL_SEEDS = (11, 12, 13)
CET = REPO / "sample_projects" / "cet-iasi"


def film_spec(seed, blunders=0.01):
    """A film survey of the cet-iasi kind from twelve camera sites, so that every target has three rays or
    more (a target seen by two photographs cannot have a gross error located: see the test below)."""
    cam = dataclasses.replace(simulate.telemar(), distortion={}, principal_point=(0.0, 0.0))
    return dataclasses.replace(simulate.SurveySpec(), camera=cam, network=simulate.Network(n_sites=12),
                               noise_sigma=FILM_NOISE, apriori_sigma=FILM_NOISE, blunder_fraction=blunders,
                               blunder_range=GROSS, seed=seed)


def digital_spec(seed, blunders=0.01):
    """A digital survey (24 mm lens, 0.3 px noise, tens of pixels of distortion), as in test_calibrate."""
    return dataclasses.replace(
        simulate.SurveySpec(), camera=simulate.digital_24mm(), apriori_sigma=0.3, noise_sigma=0.3,
        n_meridians=36, n_rings=16, seed=seed, blunder_fraction=blunders, blunder_range=GROSS,
        distances=tuple((f"M{m:02d}R06", f"M{m + 3:02d}R06") for m in (1, 10, 19, 28)),
        network=dataclasses.replace(simulate.Network(), exposure_azimuths_deg=(-15.0, 15.0),
                                    exposure_elevations_deg=(12.0, 30.0), jitter_deg=4.0))


def judged(survey, tables, out):
    """Per survey: gross errors found and missed, good observations rejected, targets lost, point errors."""
    res = out["residuals"].merge(survey.true_observations[["station", "point", "blunder"]], on=["station", "point"])
    gross, rejected = res["blunder"].to_numpy(bool), (res["rejected_in_round"] > 0).to_numpy()
    pts = out["points"]
    truth = survey.true_points.set_index("point").loc[pts["point"], ["X", "Y", "Z"]].to_numpy()
    err = similarity_fit(pts[["X", "Y", "Z"]].to_numpy(), truth, with_scale=False) - truth
    trace = pts[["cov_XX", "cov_YY", "cov_ZZ"]].sum(axis=1).to_numpy()
    imported = set(tables["points"]["point"])
    lost = imported - set(pts["point"])
    listed = {p["point"] for p in out["summary"]["points_not_determinable"]}
    never = set(res.loc[res["rejection_reason"].str.startswith("target not intersectable"), "point"])
    # targets whose rays meet at less than 2 degrees are out from the start: not a decision of the test
    return {"gross": int(gross.sum()), "found": int((gross & rejected).sum()), "good": int((~gross).sum()),
            "false": int((~gross & rejected).sum()), "lost": lost - never, "unlisted": lost - listed - never,
            "n_points": len(imported), "e2": np.sum(err ** 2, axis=1), "trace": trace,
            # a gross error along the base of a target's two rays (or of rays from one site) is not detectable
            # by any test (no reliability there); such targets are marked on the report, and judged here only
            # where they are checked
            "worst": float(np.max((np.linalg.norm(err, axis=1) / np.sqrt(trace))[pts["checked"].to_numpy()])),
            "two_rays": int(out["summary"]["points_two_rays"])}


def pooled(records):
    e2 = np.concatenate([r["e2"] for r in records])
    trace = np.concatenate([r["trace"] for r in records])
    return {"recall": sum(r["found"] for r in records) / sum(r["gross"] for r in records),
            "false": sum(r["false"] for r in records) / sum(r["good"] for r in records),
            "lost": sum(len(r["lost"]) for r in records) / sum(r["n_points"] for r in records),
            "ratio": float(np.sqrt(e2.mean() / trace.mean())), "worst": max(r["worst"] for r in records)}


@pytest.fixture(scope="module")
def film(tmp_path_factory):
    records = []
    for seed in FILM_SEEDS:
        survey = simulate.simulate(film_spec(seed))
        tables = survey_tables(survey, tmp_path_factory.mktemp(f"film{seed}") / "p")
        records.append(judged(survey, tables, triangulate.run(tables, tables["settings"])))
    return records


@pytest.fixture(scope="module")
def digital(tmp_path_factory):
    records = []
    extra = {"calibration": {"interior": "per-camera", "distortion": ["K1", "K2", "K3", "P1", "P2"]}}
    for seed in DIGITAL_SEEDS:
        survey = simulate.simulate(digital_spec(seed))
        tables = survey_tables(survey, tmp_path_factory.mktemp(f"dig{seed}") / "p", extra_tables=extra)
        tri = triangulate.run(tables, tables["settings"])
        record = judged(survey, tables, calibrate.run(tables, tri, tables["settings"]))
        records.append(record | {"keepable_lost": keepable_lost(survey, tri)})
    return records


def keepable_lost(survey, out) -> set:
    """Targets of three rays or more with one gross error whose good rays come from two sites or more (so that
    they still intersect without it), lost from ``out`` all the same."""
    obs = survey.true_observations.merge(survey.true_stations[["station", "site"]], on="station")
    lost = set(obs["point"]) - set(out["points"]["point"])
    out_set = set()
    for point, rows in obs[obs["point"].isin(lost)].groupby("point"):
        good = rows[~rows["blunder"]]
        if len(rows) >= 3 and rows["blunder"].sum() == 1 and good["site"].nunique() >= 2:
            out_set.add(point)
    return out_set


@pytest.mark.parametrize("kind", ["film", "digital"])
def test_gross_errors_are_located(kind, request):
    """1 % of the image points displaced by 20-60 sigma: the gross errors found, the good rays kept, no
    target far from the truth, and the points' errors as large as their sigmas say."""
    records = request.getfixturevalue(kind)
    p = pooled(records)
    assert p["recall"] >= 0.95, p
    assert p["false"] <= 0.005, p
    assert p["lost"] <= 0.005, p
    assert all(not r["unlisted"] for r in records)  # every target lost is listed, with its reason
    assert p["worst"] <= 5.0, p  # no target's error beyond 5 of its sigmas (three rays or more)
    assert 0.8 <= p["ratio"] <= 1.25, p


def test_a_target_keeps_its_good_rays_where_they_intersect(digital):
    """The triangulate stage, through the digital camera's uncalibrated lens (a model misfit: no chi-square
    localisation, only the grossest rays go): a gross error pulls its target, and the largest residual is then
    often a good ray's; taking that one out of a target seen three times left two rays from one site, which do
    not intersect, and the target was lost with its good rays (3 of them in these surveys).  Now the ray without
    which the others agree best goes, and a target whose good rays come from two sites keeps them."""
    assert all(not r["keepable_lost"] for r in digital), [r["keepable_lost"] for r in digital]


def test_a_target_seen_twice_with_a_gross_error_is_not_determinable(tmp_path):
    """Two rays cannot tell which of them is wrong: the target is listed, never given a wrong place."""
    survey = simulate.simulate(dataclasses.replace(film_spec(7, blunders=0.0), network=simulate.Network()))
    obs = survey.observations
    rays = obs.groupby("point").size()
    two = [p for p in rays.index[rays == 2] if p not in {"M01R01", "M04R01", "M19R01", "M22R01"}][0]
    row = obs.index[obs["point"] == two][0]
    survey.observations.loc[row, "y"] += 40 * FILM_NOISE
    tables = survey_tables(survey, tmp_path / "p")
    out = triangulate.run(tables, tables["settings"])
    listed = {p["point"]: p["reason"] for p in out["summary"]["points_not_determinable"]}
    assert two in listed and "seen by 2 photographs" in listed[two]
    assert two not in set(out["points"]["point"])
    assert (out["residuals"]["rejected_in_round"] > 0).sum() <= 2 + 0.002 * len(obs)


@pytest.fixture(scope="module")
def real(tmp_path_factory):
    """camcal and Roma with rejection off (eq. 3.1 at the adjusted and, as DBAT has it, at the measured
    image coordinates) and with the default settings."""
    out = {}
    for name in ("dbat-camcal", "dbat-roma"):
        folder = SHARED / "realdata" / name
        if not folder.is_dir():
            pytest.skip("../shared/realdata is not beside the repository")
        tables = imported(folder)
        settings = tables["settings"]
        off = dataclasses.replace(settings, adjustment=dataclasses.replace(settings.adjustment,
                                                                             reject_blunders=False))
        measured = dataclasses.replace(off, calibration=dataclasses.replace(off.calibration,
                                                                             distortion_at="measured"))
        tri = {mode: triangulate.run(tables, s) for mode, s in (("off", off), ("default", settings))}
        out[name] = {mode: calibrate.run(tables, tri["default" if mode == "default" else "off"], s)["summary"]
                     for mode, s in (("off", off), ("measured", measured), ("default", settings))}
        out[name]["settings"] = settings
    return out


@pytest.mark.parametrize("name", ["dbat-camcal", "dbat-roma"])
def test_real_networks_run_with_their_settings(real, name):
    """The real projects of ../shared/realdata: import, triangulate, calibrate as their project.toml asks (the
    fixture's default run)."""
    s, settings = real[name]["default"], real[name]["settings"]
    cam = next(iter(s["cameras"].values()))
    nominal = next(iter(settings.camera.values()))
    assert s["interior"] == "per-camera"
    assert tuple(s["distortion_terms"]) == settings.calibration.distortion
    assert abs(cam["c"] - nominal.principal_distance) < 0.02 * nominal.principal_distance
    assert s["observations_rejected"] < 0.08 * s["observations"]
    # image residuals of the order of the a-priori sigma: 0.1 px (camcal), 1 px (roma)
    assert 0.3 < s["sigma0"] < 2.0


@pytest.mark.parametrize("name,published", [("dbat-camcal", 1.68901), ("dbat-roma", 0.58277)])
def test_real_networks_are_not_peeled(real, name, published):
    """Without rejection and with eq. 3.1 at the measured coordinates (DBAT's model) the published sigma0
    to 0.1 %; at the adjusted coordinates (the default) within 5 % of it (camcal 1.626, Roma 0.566: the
    residuals of the measured coordinates, not of the corrected ones); with the default test within 3 % of
    that and at most 1 % of the observations rejected by it."""
    off, default = real[name]["off"], real[name]["default"]
    assert real[name]["measured"]["sigma0"] == pytest.approx(published, rel=1e-3)
    assert off["sigma0"] == pytest.approx(published, rel=0.05)
    assert default["sigma0"] == pytest.approx(off["sigma0"], rel=0.03)
    assert default["blunder_test"]["observations_rejected"] <= 0.01 * default["observations"]
    assert len(default["blunder_test"]["rounds"]) <= 3
    assert default["variance_components"] and all(v > 0 for v in default["variance_components"].values())
    cam_off, cam = (next(iter(s["cameras"].values())) for s in (off, default))
    assert abs(cam["c"] - cam_off["c"]) < 2 * cam_off["sigma_c"]  # c moves by less than two of its sigmas


def test_an_uncalibrated_lens_is_a_misfit_not_blunders(tmp_path, caplog):
    """Tens of pixels of distortion the triangulate stage does not model: said in one warning, the rounds
    stop after the second, the observations kept for calibrate."""
    survey = simulate.simulate(digital_spec(14, blunders=0.0))
    folder = tmp_path / "p"
    simulate.write_project(survey, folder, {"name": "uncalibrated", "epoch": "2026-01-01"})
    build = tmp_path / "b"
    import_survey.main(folder, build)
    with caplog.at_level(logging.WARNING):
        out = triangulate.main(folder, build)
    s = out["summary"]
    assert s["blunder_test"]["misfit"] is not None and len(s["blunder_test"]["rounds"]) <= 2
    assert s["blunder_test"]["observations_rejected"] <= 0.01 * s["observations"]
    lines = [r.getMessage() for r in caplog.records if "model misfit" in r.getMessage()]
    assert len(lines) == 1 and "calibrate stage" in lines[0]


def moved_sample(tmp_path, station, point, dx=0.0, dy=0.0):
    """The sample project with one image coordinate moved (mm), run through fit."""
    folder = tmp_path / f"{station}-{point}"
    shutil.copytree(CET, folder)
    obs = pd.read_csv(folder / "observations.csv", dtype={"station": str, "point": str})
    row = (obs["station"] == station) & (obs["point"] == point)
    assert row.sum() == 1
    obs.loc[row, "x"] += dx
    obs.loc[row, "y"] += dy
    obs.to_csv(folder / "observations.csv", index=False)
    return run_to_fit(folder, tmp_path / f"build-{station}-{point}")


def run_to_fit(folder, build):
    for stage in (import_survey, triangulate, calibrate, fit):
        stage.main(folder, build)
    return fitted_results(build)


def fitted_results(build):
    """What the robustness tests compare of a build up to the fit: the calibration's summary, the shape, the
    deviations and the image points rejected."""
    residuals = pd.read_parquet(build / "calibrate" / "residuals.parquet")
    return {"summary": json.loads((build / "calibrate" / "summary.json").read_text()),
            "shape": json.loads((build / "fit" / "shape.json").read_text()),
            "deviations": pd.read_parquet(build / "fit" / "deviations.parquet"),
            "rejected": set(map(tuple, residuals.loc[residuals["rejected_in_round"] > 0, ["station", "point"]]
                                .to_numpy()))}


@pytest.fixture(scope="module")
def clean_sample(sample_build):
    """The sample as committed, up to the fit: the session's sample build (conftest.sample_build)."""
    return fitted_results(sample_build.build)


@pytest.mark.parametrize("station,point,dx,dy", [
    ("S1-1", "M03R01", 1.0, 0.0),  # the case of the issue: next to the distance end points
    ("S1-3", "M03R15", 0.0, -0.6),
    ("S7-5", "M30R20", 0.4, 0.4),
])
def test_one_bad_image_point_changes_nothing_else(tmp_path, clean_sample, station, point, dx, dy):
    """Exactly the moved observation is rejected, the scale is kept, the figures stay within their sigmas."""
    moved = moved_sample(tmp_path, station, point, dx, dy)
    assert moved["rejected"] - clean_sample["rejected"] == {(station, point)}
    assert clean_sample["rejected"] <= moved["rejected"]
    assert moved["summary"]["datum"] == clean_sample["summary"]["datum"]  # the sample's control, kept
    a, b = clean_sample["shape"], moved["shape"]
    for key in ("r", "c"):
        assert abs(a[key] - b[key]) < a[f"sigma_{key}"], key
    da, db = clean_sample["deviations"], moved["deviations"]
    assert int(db["exceeds_tolerance"].sum()) == int(da["exceeds_tolerance"].sum())
    diff = da.set_index("point")["deviation_mm"] - db.set_index("point")["deviation_mm"]
    assert (diff.abs() < da.set_index("point")["sigma_deviation_mm"]).mean() > 0.99
