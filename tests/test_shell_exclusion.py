"""Only isolated targets are off the shell; coherent deviations are zones of deformation.

Simulated towers with a 60 mm bulge and a 40 mm dent (simulate.Bulge), measured two ways: through
the whole photogrammetric pipeline with 5 um plate noise (triangulate, calibrate: the covariances
of a real network), and as target coordinates with noise drawn from known covariances (as
tests/test_fit.py does). The reference deviations are the true displacements along the normal: the bulge and
the dent on the design shell, the surface the reference fit (the shell outside its zones,
pipeline.core.shell.reference) should recover; tolerances come from the noise.
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest

from conftest import survey_tables
from pipeline import simulate
from pipeline.core.shell import hyperboloid as hb
from pipeline.core.shell import fit as shell_fit, reference as shell_reference, zones as shell_zones
from pipeline.stages import calibrate, fit, triangulate
from conftest import FILM_PROJECT, design_toml
from test_fit import FIT_TOML, inputs_from, settings_from, with_table

BULGE = simulate.Bulge(azimuth_deg=45.0, height=30.0, amplitude_mm=60.0, radius=6.0)
DENT = simulate.Bulge(azimuth_deg=200.0, height=60.0, amplitude_mm=-40.0, radius=8.0)
TOWER = simulate.Tower()
RING_SPACING = (simulate.SurveySpec.ring_top - simulate.SurveySpec.ring_bottom) / (simulate.SurveySpec.n_rings - 1)
PLATE_NOISE_MM = 0.005  # 5 um on the plate
PIPELINE_SEEDS = (1980, 7)
DIRECT_SEEDS = (0, 1, 2, 3)


def deformed_spec(seed: int, bulges=(BULGE, DENT)) -> simulate.SurveySpec:
    """cet-iasi's network and its 36 x 26 targets (none missing, so that every seed has the targets the
    tests name), 5 um plate noise, a shell deformed only by ``bulges``."""
    return dataclasses.replace(simulate.cet_iasi_spec(), noise_sigma=PLATE_NOISE_MM, apriori_sigma=PLATE_NOISE_MM,
                               seed=seed, n_missing=0,
                               deformation=dataclasses.replace(simulate.NO_DEFORMATION, bulges=bulges))


def reference_deviations(truth) -> np.ndarray:
    """The true deviations (n,), m: the displacements along the normal of the design shell the bulge and
    the dent are on (the tower has no other deformation, so that shell is the reference to recover)."""
    return truth["normal_displacement_mm"].to_numpy() / 1e3


def no_exclusion(inputs: dict) -> dict:
    """The same inputs with the exclusion off (outlier_k infinite: nobody fails the neighbour test)."""
    return dict(inputs, settings=with_table(inputs["settings"], "fit", outlier_k=np.inf))


@pytest.fixture(scope="module")
def pipeline_towers(tmp_path_factory):
    """Per seed: (truth table, fit inputs from the calibrate stage, reference deviations (m))."""
    extra = {"calibration": {"interior": "per-camera", "distortion": ["K1", "K2", "K3", "P1", "P2"]},
             "design": {"shape": "hyperboloid", "throat_radius": TOWER.throat_radius, "c": TOWER.c,
                        "throat_height": TOWER.throat_height, "bottom_height": TOWER.bottom_height,
                        "top_height": TOWER.top_height, "wall_thickness": TOWER.wall_thickness},
             "fit": {"azimuth_reference_target": simulate.AZIMUTH_REFERENCE}}
    towers = []
    for seed in PIPELINE_SEEDS:
        survey = simulate.simulate(deformed_spec(seed))
        tables = survey_tables(survey, tmp_path_factory.mktemp(f"deformed{seed}") / "p", extra_tables=extra)
        cal = calibrate.run(tables, triangulate.run(tables, tables["settings"]), tables["settings"])
        inputs = {"points": cal["points"], "stations": cal["stations"], "datum_kind": "free",
                  "settings": tables["settings"], "design_table": None}
        truth = survey.true_points.set_index("point").loc[cal["points"]["point"]]
        towers.append((truth, inputs, reference_deviations(truth)))
    return towers


@pytest.fixture(scope="module")
def settings(tmp_path_factory):
    return settings_from(tmp_path_factory.mktemp("project"), FILM_PROJECT + design_toml() + FIT_TOML)


@pytest.fixture(scope="module")
def deformed_truth():
    return simulate.simulate(deformed_spec(1980)).true_points


@pytest.fixture(scope="module")
def direct_towers(deformed_truth, settings):
    """Per seed: (truth table, fit inputs with noise from known covariances, reference deviations (m))."""
    P, names = deformed_truth[["X", "Y", "Z"]].to_numpy(), deformed_truth["point"].to_numpy()
    towers = []
    for seed in DIRECT_SEEDS:
        inputs, _ = inputs_from(P, names, settings, seed)
        towers.append((deformed_truth.set_index("point"), inputs, reference_deviations(deformed_truth)))
    return towers


def all_towers(pipeline_towers, direct_towers):
    return [("pipeline", *t) for t in pipeline_towers] + [("direct", *t) for t in direct_towers]


def test_no_target_of_the_bulge_or_the_dent_is_excluded(pipeline_towers, direct_towers):
    for kind, truth, inputs, _ in all_towers(pipeline_towers, direct_towers):
        out = fit.run(inputs)
        dev = out["deviations"].set_index("point")
        deformed = np.abs(truth.loc[dev.index, "normal_displacement_mm"].to_numpy()) > 1.0
        assert deformed.sum() > 40  # both are there, with their flanks
        assert not dev["excluded"].to_numpy()[deformed].any(), kind
        assert not out["shape"]["points_excluded"], kind  # and nothing else: noise only elsewhere
        assert dev["excluded_reason"].isna().all()
        assert out["shape"]["convergence"]["outlier_rounds"]["converged"]


def test_deviation_error_within_1_1_of_the_fit_without_exclusion(pipeline_towers, direct_towers):
    """RMS(d - true LS deviation) with the exclusion on is within 1.1 x that with it off."""
    for kind, _, inputs, true_d in all_towers(pipeline_towers, direct_towers):
        on = fit.run(inputs)["deviations"]["deviation_mm"].to_numpy()
        off = fit.run(no_exclusion(inputs))["deviations"]["deviation_mm"].to_numpy()
        error_on = np.sqrt(np.mean((on - true_d * 1e3) ** 2))
        error_off = np.sqrt(np.mean((off - true_d * 1e3) ** 2))
        assert error_on <= 1.1 * error_off, (kind, error_on, error_off)


def check_zone(zone: dict, bulge: simulate.Bulge, true_peak_mm: float):
    """Sign, peak within 3 of its sigma of the true peak, centre within one target spacing."""
    assert zone["sign"] == np.sign(bulge.amplitude_mm)
    assert zone["kind"] == ("bulge (outward)" if bulge.amplitude_mm > 0 else "dent (inward)")
    assert abs(zone["peak_deviation_mm"] - true_peak_mm) < 3 * zone["peak_sigma_mm"], (zone, true_peak_mm)
    radius = float(TOWER.radius(bulge.height))
    azimuth_spacing = 2 * np.pi * radius / simulate.SurveySpec.n_meridians  # m along the ring
    daz = (zone["centre_azimuth_deg"] - bulge.azimuth_deg + 180) % 360 - 180
    assert abs(np.radians(daz)) * radius < azimuth_spacing, zone
    assert abs(zone["centre_height_above_base_m"] - bulge.height) < RING_SPACING, zone
    assert zone["targets"] >= shell_zones.ZONE_MIN_TARGETS
    inside = (zone["azimuth_from_deg"] - bulge.azimuth_deg + 180) % 360 - 180 <= 0 <= \
             (zone["azimuth_to_deg"] - bulge.azimuth_deg + 180) % 360 - 180
    assert inside and zone["height_min_above_base_m"] <= bulge.height <= zone["height_max_above_base_m"]


def true_peak(truth, points, true_d: np.ndarray, bulge: simulate.Bulge) -> float:
    """The largest reference deviation (mm) of the bulge's sign among the targets it displaces."""
    w = truth.loc[points, "normal_displacement_mm"].to_numpy()
    mine = np.abs(w) > abs(bulge.amplitude_mm) / 2
    return float((true_d[mine] * np.sign(bulge.amplitude_mm)).max() * np.sign(bulge.amplitude_mm) * 1e3)


def test_the_bulge_and_the_dent_are_two_zones(pipeline_towers, direct_towers):
    for kind, truth, inputs, true_d in all_towers(pipeline_towers, direct_towers):
        out = fit.run(inputs)
        zones, dev = out["shape"]["deformation_zones"], out["deviations"]
        assert len(zones) == 2, (kind, zones)
        bulge, dent = sorted(zones, key=lambda z: -z["sign"])
        points = dev["point"].to_numpy()
        check_zone(bulge, BULGE, true_peak(truth, points, true_d, BULGE))
        check_zone(dent, DENT, true_peak(truth, points, true_d, DENT))
        # the per-target column agrees with the list
        for z in zones:
            members = dev[dev["zone"] == z["zone"]]
            assert len(members) == z["targets"]
            assert z["peak_point"] in set(members["point"])
            assert np.all(np.sign(members["deviation_mm"]) == z["sign"])
            size = np.abs(members["deviation_mm"]) / members["sigma_deviation_mm"]  # found on the last round's fit
            assert np.sum(size > shell_reference.SEED_SIGMA) >= shell_zones.ZONE_MIN_TARGETS
        assert set(dev["zone"]) == {-1, 1, 2}


def displaced(inputs: dict, offsets: dict) -> dict:
    """A copy of ``inputs`` with targets moved along their horizontal radius (perpendicular to the
    fitted axis: the calibrated frame of a free network is not levelled) by ``offsets`` (m)."""
    shape = fit.run(inputs)["shape"]
    centre, axis = np.array([shape["X0"], shape["Y0"], shape["Z0"]]), np.array(shape["axis_direction"])
    out = copy.deepcopy(inputs)
    pts = out["points"]
    for name, offset in offsets.items():
        i = int(np.flatnonzero(pts["point"] == name)[0])
        S = pts.loc[i, ["X", "Y", "Z"]].to_numpy(float) - centre
        radial = S - (S @ axis) * axis
        pts.loc[i, ["X", "Y", "Z"]] += offset * radial / np.linalg.norm(radial)
    return out


# M22R15 is in the dent (azimuth 210 deg, 59.3 m above the base); M10R05 is on the undeformed shell
BLUNDERS = {"M22R15": 0.3, "M10R05": 1.5}


def test_single_targets_off_the_shell_are_excluded_with_their_reason(pipeline_towers, direct_towers):
    for kind, _, inputs, true_d in all_towers(pipeline_towers, direct_towers)[:3]:
        clean = fit.run(inputs)
        dirty = fit.run(displaced(inputs, BLUNDERS))
        s, dev = dirty["shape"], dirty["deviations"].set_index("point")
        assert set(s["points_excluded"]) == set(BLUNDERS), kind
        # the other targets' deviations as good as those of the clean tower without exclusion; with
        # the blunders in the fit they would not be
        others = ~dev.index.isin(list(BLUNDERS))
        error = {name: np.sqrt(np.mean((out["deviations"]["deviation_mm"].to_numpy()[others]
                                        - true_d[others] * 1e3) ** 2))
                 for name, out in (("on", dirty), ("clean off", fit.run(no_exclusion(inputs))),
                                   ("dirty off", fit.run(no_exclusion(displaced(inputs, BLUNDERS)))))}
        assert error["on"] <= 1.1 * error["clean off"] < error["dirty off"], (kind, error)
        k = s["outlier_test"]["k"]
        for name, offset in BLUNDERS.items():
            row = dev.loc[name]
            assert row["excluded"] and row["zone"] == -1
            assert row["excluded_reason"].startswith("isolated: ") and "outward" in row["excluded_reason"]
            assert "of the median of its 8 neighbours" in row["excluded_reason"]
            assert row["exclusion_statistic"] > k
            # the excluded keep their deviations, from the fit without them: moved horizontally by the offset
            before = clean["deviations"].set_index("point").loc[name, "radial_deviation_mm"]
            assert abs(row["radial_deviation_mm"] - before - offset * 1e3) < 0.01 * offset * 1e3
        assert np.isfinite(dev["exclusion_statistic"]).all()
        assert s["outlier_test"]["rule"].startswith("isolated targets only")
        for p in hb.PARAMETERS:  # the blunders do not pull the fit (in it, the 1.5 m one would by tens of sigma):
            # the two fits differ by the two targets left out, within the sigmas with the shared errors
            assert abs(s[p] - clean["shape"][p]) < 1.0 * s[f"sigma_{p}"], (kind, p)
        assert [z["sign"] for z in s["deformation_zones"]] == [z["sign"] for z in clean["shape"]["deformation_zones"]]


def test_a_coherent_group_stays_in_and_is_a_zone(direct_towers):
    """Nine targets (3 x 3) displaced 0.2 m together on the undeformed shell are deformation, not
    blunders; two neighbouring targets displaced together (a platform) are still excluded."""
    _, inputs, _ = direct_towers[0]
    patch = {f"M{m:02d}R{r:02d}": 0.2 for m in (29, 30, 31) for r in (9, 10, 11)}
    out = fit.run(displaced(inputs, patch))
    dev = out["deviations"].set_index("point")
    assert not dev.loc[list(patch), "excluded"].any() and not out["shape"]["points_excluded"]
    zone = dev.loc["M30R10", "zone"]
    assert zone > 0 and set(dev.index[dev["zone"] == zone]) >= set(patch)
    record = out["shape"]["deformation_zones"][zone - 1]
    assert record["sign"] == 1 and record["peak_deviation_mm"] > 150
    pair = fit.run(displaced(inputs, {"M30R10": 1.5, "M30R11": 1.5}))
    assert set(pair["shape"]["points_excluded"]) == {"M30R10", "M30R11"}


def shell_points(n: int, seed: int):
    """``n`` points at random on the undeformed design shell (site frame, m)."""
    rng = np.random.default_rng(seed)
    height = rng.uniform(TOWER.bottom_height, TOWER.top_height, n)
    az = rng.uniform(0, 2 * np.pi, n)
    radius = TOWER.radius(height)
    return np.column_stack([radius * np.sin(az), radius * np.cos(az), height])


def test_a_perfect_shell_has_no_exclusion_and_no_zone(settings):
    """Noise only: nobody is excluded and no zone is reported, on cet-iasi's 932 targets (five
    seeds) and on 200,000 points, where 3 sigma flags 0.27 % of the targets (checked) and a false zone
    needs three flags of one sign in one group of neighbours beyond 2 sigma: a group of three beyond 2 sigma
    (about 28 x 2 x 0.0228^3 = 6.6e-4 per target) all beyond 3 sigma (0.059^3 = 2.1e-4 of them), 1.4e-7."""
    perfect = simulate.simulate(dataclasses.replace(simulate.cet_iasi_spec(),
                                                    deformation=simulate.NO_DEFORMATION)).true_points
    P, names = perfect[["X", "Y", "Z"]].to_numpy(), perfect["point"].to_numpy()
    for seed in range(5):
        inputs, _ = inputs_from(P, names, settings, seed=20 + seed)
        out = fit.run(inputs)
        assert not out["shape"]["points_excluded"] and not out["shape"]["deformation_zones"]
        assert (out["deviations"]["zone"] == -1).all()
    n, sigma = 200_000, 0.005
    rng = np.random.default_rng(5)
    X = shell_points(n, 5) + rng.normal(0, sigma, (n, 3))
    cov = np.broadcast_to(np.eye(3) * sigma ** 2, (n, 3, 3))
    robust = shell_fit.robust_fit(X, cov, 5.0)
    assert not robust.excluded.any()
    flagged = np.abs(robust.d) > shell_zones.ZONE_SIGMA * robust.sigma
    expected = 2 * n * 0.00135  # P(|N(0, 1)| > 3) = 0.0027
    assert abs(flagged.sum() - expected) < 5 * np.sqrt(expected), flagged.sum()
    found = shell_reference.features(robust.d, robust.sigma, robust.neighbours, ~robust.excluded)
    assert len(found) <= 1, found  # expected about 0.01 features (module docstring); P(2 or more) below 1e-4


def test_the_neighbours_are_the_ring_around_a_target(deformed_truth):
    """On the grid of meridians and rings the 8 nearest on the shell are the 8 around a target (mid
    shell), whatever the azimuth: no seam at azimuth 0."""
    P = deformed_truth[["X", "Y", "Z"]].to_numpy()
    result = hb.fit(P, np.broadcast_to(np.eye(3) * 1e-6, (len(P), 3, 3)))
    nb = shell_zones.shell_neighbours(P, result.params)
    names = deformed_truth["point"].to_numpy()
    meridian, ring = deformed_truth["meridian"].to_numpy(), deformed_truth["ring"].to_numpy()
    for name in ("M01R13", "M36R13", "M19R20"):
        i = int(np.flatnonzero(names == name)[0])
        assert nb[i, 0] == i
        dm = (meridian[nb[i, 1:]] - meridian[i] + 18) % 36 - 18
        assert set(zip(dm, ring[nb[i, 1:]] - ring[i])) == {(a, b) for a in (-1, 0, 1) for b in (-1, 0, 1)} - {(0, 0)}
