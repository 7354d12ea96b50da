"""The conclusions (the assess stage, pipeline/assess/, and the section printing them): the decision rules on constructed counts, the next
survey date, the grouping on the shell's neighbours, the place and size of a known zone beyond tolerance and of a
known local dent on a simulated tower (through fit.main), the capping of the lists, and the summary page's
verdict agreeing with the conclusions and with targets.csv and shape.json on the cet-iasi report.

Tolerances come from the noise: a zone's peak is compared with the simulated truth within four of its sigmas
plus what placing the design on the fitted axis moves it by (the fitted throat centre's offset from the true
axis and the fitted axis's tilt times the height), and the expected members of a zone are the targets whose
true deviation is more than four sigma beyond (or within) the tolerance.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pandas as pd
import pytest

from test_local import PROJECT_TOML, calibrated, run_fit

from pipeline import simulate
from pipeline.core.shell import hyperboloid as hb
from pipeline.errors import PipelineError
from pipeline.io.results import Comparison
from pipeline.io.settings import Conclusions, load_settings
from pipeline.core.shell import zones as shell_zones
from pipeline.assess import findings as assessment
from pipeline.assess import rules
from pipeline.render import conclusions, document, large, pdf
from conftest import SAMPLE_GROUP

# with the other readers of the session's sample build, on one worker (conftest.py)
pytestmark = pytest.mark.xdist_group(SAMPLE_GROUP)

INTERVALS = {"regular_years": 5.0, "concern_years": 1.0, "source": ""}
NOTHING = {"beyond": 0, "possibly": 0, "local_above": 0, "local_possibly": 0, "moved": 0,
           "changed_as_a_whole": False, "previous_epoch": None, "deformation_zones": 0}
SETTINGS = {"survey_interval_years": 5.0, "survey_interval_concern_years": 1.0, "interval_source": ""}


# -- the rules ----------------------------------------------------------------------------------------------

def test_nothing_found_means_the_next_regular_survey():
    out = rules.recommend(NOTHING, INTERVALS, "1979-06-14")
    assert out["level"] == "regular" and not out["concern"]
    assert out["next_survey"]["date"] == "1984-06-14" and out["next_survey"]["interval_years"] == 5.0
    assert out["headline"].startswith("No zone of concern") and "1984-06-14" in out["headline"]
    assert "movement" not in out["headline"]  # no comparison: nothing said about movement
    assert len(out["actions"]) == 1 and "next regular survey, 5 years" in out["actions"][0]
    assert out["next_survey"]["source"] == rules.INTERVAL_CHOICE and "not taken from a standard" in rules.INTERVAL_CHOICE
    with_previous = rules.recommend(NOTHING | {"previous_epoch": "1975-05-01"}, INTERVALS, "1979-06-14")
    assert "no significant movement since 1975-05-01" in with_previous["headline"]


@pytest.mark.parametrize("key", ["beyond", "local_above"])
def test_beyond_a_limit_means_an_fe_recheck_with_the_deliverables(key):
    out = rules.recommend(NOTHING | {key: 2}, INTERVALS, "1979-06-14")
    assert out["level"] == "fe-recheck" and out["concern"]
    assert out["next_survey"]["date"] == "1980-06-14"  # the concern interval
    assert len(out["actions"]) == 1 and out["actions"][0].startswith("An FE re-check")
    for deliverable in ("imperfection.inp", "nodes.csv", "make imperfections", "profiles.dxf", "deviation_surface.vtu"):
        assert deliverable in out["actions"][0]
    word = "2 zones beyond the tolerance" if key == "beyond" else "2 local imperfections above their limit"
    assert word in out["headline"] and "FE re-check" in out["headline"]


@pytest.mark.parametrize("key", ["possibly", "local_possibly"])
def test_only_possibly_beyond_means_a_closer_survey(key):
    out = rules.recommend(NOTHING | {key: 1}, INTERVALS, "1979-06-14")
    assert out["level"] == "closer-survey" and out["concern"]
    assert len(out["actions"]) == 1 and out["actions"][0].startswith("A closer survey")
    assert "1 zone possibly beyond" in out["headline"] and "1980-06-14" in out["headline"]


@pytest.mark.parametrize("change", [{"moved": 3}, {"changed_as_a_whole": True}])
def test_significant_movement_means_a_shorter_interval(change):
    out = rules.recommend(NOTHING | change | {"previous_epoch": "1975-05-01"}, INTERVALS, "1979-06-14")
    assert out["level"] == "shorter-interval" and out["next_survey"]["date"] == "1980-06-14"
    assert "since 1975-05-01" in out["actions"][0] and "1 year, instead of the regular 5 years" in out["actions"][0]
    assert ("3 zones of significant movement" in out["actions"][0]) == ("moved" in change)


def test_every_rule_that_applies_is_an_action_the_strongest_is_the_level():
    findings = NOTHING | {"beyond": 1, "possibly": 4, "moved": 1, "previous_epoch": "1975-05-01"}
    out = rules.recommend(findings, INTERVALS | {"source": "owner's inspection plan 2025"}, "1979-06-14")
    assert out["level"] == "fe-recheck"
    assert [a.split(" ")[1] for a in out["actions"]] == ["FE", "closer", "next"]
    assert out["next_survey"]["source"] == "owner's inspection plan 2025"


@pytest.mark.parametrize("epoch, years, date", [("1979-06-14", 5, "1984-06-14"), ("1979-06-14", 0.5, "1979-12-14"),
                                                ("2024-02-29", 1, "2025-02-28"), ("2026-11-30", 0.25, "2027-02-28"),
                                                ("1985-06-12", 1, "1986-06-12"), ("2020-01-31", 2.5, "2022-07-31")])
def test_the_next_survey_date(epoch, years, date):
    assert rules.next_survey_date(epoch, years) == date


def test_the_intervals_are_settings_with_a_stated_choice(tmp_path):
    assert (Conclusions().survey_interval_years, Conclusions().survey_interval_concern_years) == (5.0, 1.0)
    (tmp_path / "project.toml").write_text(PROJECT_TOML)
    assert load_settings(tmp_path / "project.toml").table_records()["conclusions"] == SETTINGS
    for line, message in (("survey_interval_years = 0", "must lie in (0, 50]"),
                          ("survey_interval_concern_years = 6", "must not exceed survey_interval_years (5)"),
                          ("interval = 2", "did you mean")):
        (tmp_path / "project.toml").write_text(PROJECT_TOML + f"\n[conclusions]\n{line}\n")
        with pytest.raises(PipelineError, match=message.replace("(", r"\(").replace(")", r"\)").replace("]", r"\]")):
            load_settings(tmp_path / "project.toml")


def test_groups_connect_neighbours_of_one_sign_only():
    """A chain of 1-D neighbours 0..9: flagged 0-2 (+), 3 (-), 5-6 (+), 9 (+): four groups."""
    n = 10
    neighbours = np.array([[i, max(i - 1, 0), min(i + 1, n - 1)] for i in range(n)])
    member = np.zeros(n, bool)
    member[[0, 1, 2, 3, 5, 6, 9]] = True
    sign = np.array([1, 1, 1, -1, 1, 1, 1, 1, 1, 1])
    groups = sorted(shell_zones.connected_groups(member, sign, neighbours), key=lambda g: g[0])
    assert [g.tolist() for g in groups] == [[0, 1, 2], [3], [5, 6], [9]]
    assert shell_zones.connected_groups(np.zeros(n, bool), sign, neighbours) == []


# -- a simulated tower with a known zone beyond tolerance and a known dent ---------------------------------------

BULGE = simulate.Bulge(200.0, 10.0 + 12 * 88.0 / 25, 140.0, 6.0)  # on target M21R13: 52.2 m above the base
DENT = simulate.Bulge(100.0, 10.0 + 20 * 88.0 / 25, -120.0, 3.0)  # on M11R21: 80.4 m above the base
NOISE_M = 0.002


@pytest.fixture(scope="module")
def tower(tmp_path_factory):
    """fit.main on the simulated tower with BULGE and DENT, 2 mm coordinate noise; the conclusions of it."""
    spec = dataclasses.replace(simulate.cet_iasi_spec(), deformation=dataclasses.replace(
        simulate.NO_DEFORMATION, bulges=(BULGE, DENT)))
    survey = simulate.simulate(spec)
    truth = survey.true_points
    folder = tmp_path_factory.mktemp("tower")
    points = calibrated(truth[["X", "Y", "Z"]].to_numpy(), truth["point"].to_numpy(), NOISE_M, 11)
    local, shape = run_fit(folder, points)
    dev = pd.read_parquet(folder / "build" / "fit" / "deviations.parquet")
    true_mm = pd.Series(spec.deformation.normal_displacement_mm(spec.tower, truth["azimuth_deg"].to_numpy(),
                                                                truth["height_m"].to_numpy()), index=truth["point"])
    neighbours = assessment.neighbour_indices(pd.read_parquet(folder / "build" / "fit" / "neighbours.parquet"), dev)
    out = section_of(dev, shape, neighbours, local)
    return {"dev": dev, "shape": shape, "local": local, "out": out, "neighbours": neighbours,
            "true_mm": true_mm.reindex(dev["point"]).to_numpy()}


def section_of(dev, shape, neighbours, local, comparison=None):
    """The assess stage's findings on a fit, and the conclusions section printing them."""
    found = assessment.assess(dev, shape, CALIBRATE, {}, SETTINGS, "1979-06-14", neighbours, local, comparison)
    return conclusions.section(found, shape, document.section_numbers(comparison is not None))


CALIBRATE = {"sigma0": 1.0, "iterations": 1, "rms_residual_um": 1.0, "redundancy": 100, "observations": 200,
             "observations_rejected": 0, "points": 1, "stations": 1, "point_sigma_mean_mm": 1.0,
             "point_sigma_max_mm": 1.0}


def _category(out, key):
    return next(c for c in out["categories"] if c["key"] == key)


def _placement_error_mm(shape, height_m):
    """What placing the design on the fitted throat and axis moves a design deviation by, at most (mm): the
    fitted throat centre's horizontal offset from the true axis (x = y = 0), the fitted axis's tilt times the height
    from the throat, and the throat's height error (78 m above the base) times the design meridian's slope."""
    axis = hb.axis_direction(shape["alpha"], shape["omega"])
    tilt = np.hypot(axis[0], axis[1])
    z = np.abs(height_m)
    slope = simulate.Tower().throat_radius * z / (simulate.Tower().c ** 2 * np.sqrt(1 + (z / simulate.Tower().c) ** 2))
    return 1e3 * (np.hypot(shape["X0"], shape["Y0"]) + tilt * z + slope * abs(shape["Z0"] - 78.0))


def test_the_zone_beyond_tolerance_has_its_place_and_size(tower):
    dev, shape, out = tower["dev"], tower["shape"], tower["out"]
    zones = _category(out, "tolerance")["rows"]
    bulge = next(z for z in zones if z["peak_value"] > 0)
    assert bulge["id"] == "T1" and bulge["status"] == "beyond" and bulge["peak_point"] == "M21R13"
    sigma = dev["sigma_design_deviation_mm"].astype(float).to_numpy()  # the sigma of what is judged
    flagged = (dev["exceeds_tolerance"] | dev["possibly_beyond_tolerance"]).to_numpy()
    design = dev["design_deviation_mm"].astype(float).to_numpy()
    members = dev[flagged & (design > 0)]  # nothing else outward is flagged on this tower
    assert bulge["targets"] == len(members) and bulge["above"] == int(members["exceeds_tolerance"].sum())
    assert bulge["possibly"] == int(members["possibly_beyond_tolerance"].sum())
    # the truth: flagged where the true deviation exceeds the tolerance by four sigma and the design's placement,
    # never beyond where it is that much below it
    tol = shape["tolerance_mm"]
    margin = 4 * sigma + _placement_error_mm(shape, dev["height_m"].to_numpy())
    assert set(dev["point"][tower["true_mm"] > tol + margin]) <= set(members["point"])
    beyond = set(members["point"][members["exceeds_tolerance"]])
    assert not set(dev["point"][tower["true_mm"] < tol - margin]) & beyond
    # place: the arc and the heights of its targets (no wrap at 200 deg), above the base = from the throat + 78 m
    assert bulge["azimuth_from_deg"] == pytest.approx(members["azimuth_deg"].min())
    assert bulge["azimuth_to_deg"] == pytest.approx(members["azimuth_deg"].max())
    assert bulge["height_min_m"] == pytest.approx(members["height_m"].min())
    assert bulge["height_max_m"] == pytest.approx(members["height_m"].max())
    assert f"{members['height_m'].min() + 78.0:.1f} to {members['height_m'].max() + 78.0:.1f} m above the base" \
        in bulge["place"]
    assert abs(bulge["centre_azimuth_deg"] - BULGE.azimuth_deg) * np.pi / 180 * 28 < 4.9  # within a spacing
    assert abs(bulge["centre_height_m"] + 78.0 - BULGE.height) < 3.52
    # size: the arc at the fitted radius of the centre height, the height range, the peak against the tolerance
    radius = shape["r"] * np.sqrt(1 + (bulge["centre_height_m"] / shape["c"]) ** 2)
    arc = np.radians(members["azimuth_deg"].max() - members["azimuth_deg"].min()) * radius
    assert bulge["ring_extent_m"] == pytest.approx(arc) and 6.0 < arc < 30.0
    assert bulge["height_extent_m"] == pytest.approx(np.ptp(members["height_m"]))
    peak = members.loc[members["design_deviation_mm"].astype(float).idxmax()]
    assert bulge["peak_value"] == pytest.approx(float(peak["design_deviation_mm"]))
    assert bulge["peak_sigma"] == pytest.approx(float(peak["sigma_design_deviation_mm"]))
    assert bulge["ratio"] == pytest.approx(bulge["peak_value"] / tol)
    bound = 4 * float(peak["sigma_design_deviation_mm"]) + _placement_error_mm(shape, peak["height_m"])
    true_peak = tower["true_mm"][dev.index.get_loc(peak.name)]
    assert abs(bulge["peak_value"] - true_peak) < bound, (bulge["peak_value"], true_peak, bound)
    # the zone of deformation it lies in
    zone = int(peak["zone"])
    assert zone > 0 and bulge["deformation_zones"] == [zone] and f"Z{zone}" == bulge["note"]


def test_the_dent_is_a_local_zone_above_its_limit(tower):
    out, shape, local = tower["out"], tower["shape"], tower["local"]
    zones = _category(out, "local")["rows"]
    above = [z for z in zones if z["status"] == "above" and z["along"] == "along the meridian gauge"]
    assert len(above) == 1 and above[0]["peak_point"] == "M11R21" and above[0]["targets"] == 1
    assert above[0]["peak_value"] < -shape["local"]["limit_meridian_mm"]
    row = local.set_index("point").loc["M11R21"]
    assert above[0]["peak_value"] == pytest.approx(row["meridian_mm"])
    assert above[0]["ratio"] == pytest.approx(abs(row["meridian_mm"]) / shape["local"]["limit_meridian_mm"])
    assert "azimuth 100 deg" in above[0]["place"] and "80.4 m above the base" in above[0]["place"]
    counted = sum(z["above"] for z in zones if z["along"] == "along the meridian gauge")
    assert counted == shape["local"]["counts"]["meridian"]["above_limit"]
    # the dent is beyond the tolerance too: the recommendation is an FE re-check
    assert out["findings"]["beyond"] >= 2 and out["findings"]["local_above"] >= 1
    assert out["recommendation"]["level"] == "fe-recheck"
    assert out["recommendation"]["next_survey"]["date"] == "1980-06-14"


def test_a_movement_zone_from_the_comparison(tower):
    """A constructed comparison: the bulge's targets moved +100 +- 10 mm (significant), the rest not."""
    dev, shape = tower["dev"], tower["shape"]
    moved = ((dev["exceeds_tolerance"] | dev["possibly_beyond_tolerance"])
             & (dev["design_deviation_mm"].astype(float) > 0)).to_numpy()  # the bulge's zone T1
    disp = pd.DataFrame({"point": dev["point"], "displacement_normal_mm": np.where(moved, 100.0, 1.0),
                         "sigma_displacement_normal_mm": 10.0, "significant": moved,
                         "rate_normal_mm_per_year": np.where(moved, 20.0, 0.2), "mdd_mm": 37.0,
                         "test_statistic": np.where(moved, 100.0, 0.01), "dX_mm": 0.0, "dY_mm": 0.0, "dZ_mm": 0.0,
                         "azimuth_deg": dev["azimuth_deg"], "height_m": dev["height_m"], "datum": ~moved,
                         "sigma_rate_normal_mm_per_year": 2.0, "deviation_previous_mm": 0.0}
                        | {f"{kind}displacement_{c}_mm": 0.0 for kind in ("", "sigma_")
                           for c in ("radial", "vertical", "circumferential")})
    summary = {"previous_epoch": "1974-06-14", "epoch": "1979-06-14", "years": 5.0, "n_compared": len(dev),
               "n_significant": int(moved.sum()), "datum_points": int((~moved).sum()), "alpha0": 0.001,
               "power": 0.8, "tilt_change": None, "targets_new": [], "targets_lost": [], "previous_inputs": {},
               "side_by_side": {"previous": {}, "this": {}}, "datum_check": {"warnings": []},
               "global_test": {"statistic": 9.0, "critical_value": 1.2, "alpha": 0.05, "congruent": False}}
    history = pd.DataFrame({"epoch": ["1974-06-14"]})
    out = section_of(dev, shape, tower["neighbours"], tower["local"], Comparison(disp, summary, history))
    movement = _category(out, "movement")
    assert movement["total"] == 1 and movement["rows"][0]["targets"] == int(moved.sum())
    assert movement["rows"][0]["note"] == "+20.0 mm/year" and movement["rows"][0]["id"] == "M1"
    assert out["findings"]["moved"] == 1 and "movement" in out["recommendation"]["actions"][-1]
    assert any("minimal detectable displacement (median 37 mm" in line for line in out["limits"])


def test_the_lists_are_capped(tower, monkeypatch):
    monkeypatch.setattr(large, "ITEMS_LISTED", 1)
    out = section_of(tower["dev"], tower["shape"], tower["neighbours"], tower["local"])
    cat = _category(out, "tolerance")
    assert cat["total"] >= 2 and len(cat["rows"]) == 1 and cat["more"] == cat["total"] - 1
    assert cat["file"].startswith("targets.csv")
    assert all("members" not in row and "points" not in row for c in out["categories"] for row in c["rows"])


# -- the cet-iasi report ------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def report(built):
    """The whole pipeline on a copy of cet-iasi (test_report's fixture): project, build, the PDF's text."""
    build, text = built
    return build.parent / "cet-iasi", build, text


def _context(build):
    from pipeline.io.paths import BuildPaths
    from pipeline.io.results import read_figures, read_findings, read_results
    from pipeline.io.settings import load_settings as load

    paths = BuildPaths(build)
    cfg = load(build.parent / "cet-iasi" / "project.toml").table_records()
    return document.context(read_results(paths), cfg, read_figures(paths), read_findings(paths), paths.render.folder)


def test_the_summary_verdict_agrees_with_the_conclusions(report):
    _, build, text = report
    ctx = _context(build)
    conc = ctx["conclusions"]
    headline = conc["recommendation"]["headline"]
    summary = text[:text.rindex("2 The fitted shape")]
    section = text[text.rindex("4 Conclusions"):text.rindex("5 Method")]
    assert f"{headline} (section 4)" in summary and headline in section
    # counts: the zones hold exactly the flagged targets of targets.csv and shape.json
    table = pd.read_csv(build / "targets.csv", dtype={"point": str})
    shape = json.loads((build / "fit" / "shape.json").read_text())
    zones = next(c for c in conc["categories"] if c["key"] == "tolerance")
    beyond = int(table["beyond_tolerance"].sum())
    assert sum(z["above"] for z in zones["rows"]) == beyond == shape["points_beyond_tolerance"]
    # possibly beyond: in a zone, or (a deviation within 3 sigma of zero) in none, and said so
    in_zones = sum(z["possibly"] for z in zones["rows"])
    assert in_zones + conc["in_no_zone"]["tolerance"] == int(table["possibly_beyond_tolerance"].sum()) \
        == shape["points_possibly_beyond_tolerance"]
    if conc["in_no_zone"]["tolerance"]:
        assert f"in no zone: {conc['in_no_zone']['tolerance']} targets" in section
    assert zones["more"] == 0 and conc["findings"]["possibly"] == zones["total"]
    possibly = conc["findings"]["possibly"] + conc["findings"]["local_possibly"]
    if possibly:
        assert f"{possibly} zone{'' if possibly == 1 else 's'} possibly beyond" in headline
    isolated = [g for g in shape["tolerance_groups_not_zones"] if g["targets"] == 1]
    assert conc["findings"]["isolated"] == len(isolated)
    if isolated:  # one target possibly beyond is no zone: listed to be checked
        assert f"{len(isolated)} isolated target" in headline and "A check of the" in section
    assert next(c for c in conc["categories"] if c["key"] == "deformation")["total"] == len(shape["deformation_zones"])
    local = next(c for c in conc["categories"] if c["key"] == "local")
    for name, words in (("meridian", "along the meridian gauge"), ("ring", "along the ring template")):
        counts = shape["local"]["counts"][name]
        rows = [z for z in local["rows"] if z["along"] == words]
        assert sum(z["above"] for z in rows) == counts["above_limit"]
        assert sum(z["possibly"] for z in rows) + conc["in_no_zone"][name] == counts["possibly_above_limit"]
    # the level: no target beyond on cet-iasi, a few possibly (sigmas of 8-20 mm against 70 mm): a closer survey
    assert conc["recommendation"]["level"] == "closer-survey"
    assert "the accuracy goal of 20 % of the tolerance" in section
    assert "by 1980-06-14: 1 year after the epoch 1979-06-14 (a zone of concern)" in section
    assert "make imperfections NODES=fe_nodes.csv" not in section  # no FE re-check on cet-iasi
    assert "The settings imply a closer survey" in summary
    for zone in zones["rows"][:3]:  # the table's cells wrap: the zone and its peak target are in the section
        assert zone["id"] in section and zone["peak_point"] in section


def test_the_report_caps_the_conclusions(report, monkeypatch):
    _, build, _ = report
    monkeypatch.setattr(large, "ITEMS_LISTED", 1)
    ctx = _context(build)
    html = pdf.render_html(ctx)
    zones = next(c for c in ctx["conclusions"]["categories"] if c["key"] == "deformation")
    assert zones["total"] > 1
    assert f"… and {zones['total'] - 1} more, all in fit/shape.json (deformation_zones" in html


def test_a_group_with_two_peaks_is_split_and_a_noisy_one_is_not():
    """Two dents 14 spacings apart on a grid whose ridge between them stays beyond the grouping level (2 sigma)
    are one connected group but two peaks: split_at_peaks makes them two, in every noise draw; one dent with the
    same noise (sigma 1) stays one group: its noise peaks do not stand 3 sigma above their saddles."""
    from scipy.spatial import cKDTree

    x, y = np.meshgrid(np.arange(60.0), np.arange(20.0))
    P = np.column_stack([x.ravel(), y.ravel()])
    neighbours = cKDTree(P).query(P, 9)[1]
    sigma = np.ones(len(P))
    rng = np.random.default_rng(1)

    def dent(at):
        return -10 * np.exp(-((P[:, 0] - at) ** 2 + (P[:, 1] - 10) ** 2) / 30)

    for field, expected in ((dent(20) + dent(34), 2), (dent(20), 1)):
        for _ in range(10):
            v = field + rng.normal(0, 1, len(P))
            labels = shell_zones.group_labels(np.abs(v) > 2, np.sign(v), neighbours)
            large = [g for g in shell_zones.split_groups(labels) if (np.abs(v[g]) > 3).sum() >= 3]
            assert len(large) == 1
            split = shell_zones.split_groups(shell_zones.split_at_peaks(labels, v, sigma, neighbours))
            split = [g for g in split if (np.abs(v[g]) > 3).sum() >= 3]
            assert len(split) == expected
            if expected == 2:
                assert sorted(round(P[g[np.argmax(np.abs(v[g]))], 0]) for g in split) == [pytest.approx(20, abs=3),
                                                                                          pytest.approx(34, abs=3)]


def test_one_target_that_moved_alone_is_a_check_not_a_movement_of_the_shell():
    out = rules.recommend(NOTHING | {"moved_isolated": 1, "previous_epoch": "1975-05-01"}, INTERVALS, "1979-06-14")
    assert out["level"] == "closer-survey" and out["concern"]
    assert len(out["actions"]) == 1 and out["actions"][0].startswith("A check of the 1 target that moved")
    assert "1 isolated target moved alone" in out["headline"] and "significant movement" not in out["headline"]
