"""Local imperfections (pipeline/core/shell/local.py, the fit stage's fit/local.parquet): a simulated dent of
known depth and width recovered at its centre within 2 sigma and in its place within one target spacing, a
perfect shell within its sigmas of zero, edges and gaps not determinable, bad settings refused.

Tolerances come from the noise: the truth of eq. L.1 is the gauge laid on the continuous dent (no targets, no
noise), the sigmas are the propagated ones, and the band of the perfect shell's mean of (value / sigma)^2 is
three standard deviations of that mean from the exact correlations of the values (they share targets).
"""

from __future__ import annotations

import dataclasses
import json

import numba
import numpy as np
import pandas as pd
import pytest
import scipy.sparse as sp

from conftest import FILM_PROJECT, design_toml
from pipeline import simulate
from pipeline.core.shell import local as sl
from pipeline.errors import PipelineError
from pipeline.io.settings import load_settings
from pipeline.io.tables import StageOutputs, provenance
from pipeline.stages import fit

TOWER = simulate.Tower()
R, C, T = TOWER.throat_radius, TOWER.c, TOWER.wall_thickness
GAUGE_M, GAUGE_R = sl.default_gauges(R, T, 94.0)  # 7.48 m, 25 m (cet-iasi)

PROJECT_TOML = FILM_PROJECT + "\n" + design_toml() + '\n[fit]\nazimuth_reference_target = "M01R13"\n'


def grid_targets(n_meridians=36, n_rings=26, bottom=10.0, top=98.0):
    """cet-iasi's targets: azimuth (deg), height from the throat (m), the shell's radius there (m)."""
    m, r = np.meshgrid(np.arange(n_meridians), np.arange(n_rings), indexing="ij")
    az = (m * 360.0 / n_meridians).ravel()
    z = (bottom + r * (top - bottom) / (n_rings - 1)).ravel() - TOWER.throat_height
    return az, z, R * np.sqrt(1 + (z / C) ** 2)


def dent(az, z, rho, depth_m, width_m, az0, z0):
    """A Gaussian dent (m, outward positive; ``depth_m`` < 0) of standard deviation ``width_m`` along the shell."""
    arc = rho * np.radians((az - az0 + 180.0) % 360.0 - 180.0)
    return depth_m * np.exp(-0.5 * (arc ** 2 + (z - z0) ** 2) / width_m ** 2)


def true_centre_values(depth_m, width_m):
    """Eq. L.1 at the centre of the continuous dent: the gauge of half-length l/2 laid on it."""
    return tuple(depth_m * (1 - np.exp(-0.5 * (g / 2) ** 2 / width_m ** 2)) for g in (GAUGE_M, GAUGE_R))


def independent_variance(sigma_point):
    """The variance of weighted sums of the deviations of independent targets, the rows given as targets and
    weights (a target twice in a row with its weights added): ``sum_j W_rj^2 sigma_j^2``."""
    def variance_of(idx, w):
        rows = np.repeat(np.arange(len(idx)), idx.shape[1])
        W = sp.csr_matrix((w.ravel(), (rows, idx.ravel())), shape=(len(idx), len(sigma_point)))  # duplicates summed
        return W.power(2) @ (np.asarray(sigma_point, float) ** 2)
    return variance_of


def local_of(az, z, d, sigma, usable=None):
    return sl.local_imperfections(az, z, d, np.ones(len(az), bool) if usable is None else usable, R, C,
                                  GAUGE_M, GAUGE_R, independent_variance(sigma))


def test_a_dent_is_recovered_at_its_centre_within_two_sigma():
    """A 60 mm dent of 4.5 m (Gaussian sigma) on a target, 3 mm noise (sigma 3.6 mm at the centre), 300 seeds:
    eq. L.1 at the centre within 2 sigma of the gauge laid on the continuous dent (-17.5 mm along the meridian,
    -58.7 mm along the ring) in at least 91 % of the seeds (95 % expected; three binomial standard deviations
    below; measured 95.3 % and 93.7 %), the errors over their sigmas with an RMS of 1 within 0.15 (measured
    1.00, 1.07) and a mean within 0.5 (the polyline between targets: measured +0.15 and +0.42, the noise-free
    value within 0.5 sigma of the truth); the slope change there is the dent's (eq. L.2, positive: the
    meridian turns outward going up; -4 delta / l for a small slope)."""
    az, z, rho = grid_targets()
    centre = int(np.flatnonzero((az == 100.0) & (np.abs(z - z[12]) < 1e-9))[0])
    shape = dent(az, z, rho, -0.060, 4.5, az[centre], z[centre])
    truths = true_centre_values(-0.060, 4.5)
    noise = 0.003
    errors = []
    for seed in range(300):
        d = shape + np.random.default_rng(seed).normal(0, noise, len(az))
        loc = local_of(az, z, d, np.full(len(az), noise))
        errors.append([(value[centre] - truth) / sigma[centre] for value, sigma, truth in
                       ((loc.meridian, loc.sigma_meridian, truths[0]), (loc.ring, loc.sigma_ring, truths[1]))])
        small_angle = -4 * loc.meridian[centre] / GAUGE_M
        assert loc.slope_change[centre] > 0
        assert abs(loc.slope_change[centre] - small_angle) < 1e-3 * abs(small_angle) + 1e-6
    errors = np.array(errors)
    assert np.all(np.mean(np.abs(errors) <= 2, axis=0) >= 0.91), np.mean(np.abs(errors) <= 2, axis=0)
    assert np.all(np.abs(np.sqrt(np.mean(errors ** 2, axis=0)) - 1) < 0.15), np.sqrt(np.mean(errors ** 2, axis=0))
    assert np.all(np.abs(np.mean(errors, axis=0)) < 0.5), np.mean(errors, axis=0)
    clean = local_of(az, z, shape, np.full(len(az), noise))
    assert abs(clean.meridian[centre] - truths[0]) < 0.5 * clean.sigma_meridian[centre]
    assert abs(clean.ring[centre] - truths[1]) < 0.5 * clean.sigma_ring[centre]


def spacing_at(az, z, rho, i):
    """The target spacing at target i: the larger of its meridian's and its ring's (m on the shell)."""
    rings = np.unique(np.round(z, 6))
    return max(np.radians(360.0 / len(np.unique(az))) * rho[i], float(np.median(np.diff(rings))))


def test_the_dent_is_found_in_its_place_within_one_target_spacing():
    """A 100 mm dent of 4.5 m centred between targets (105 deg, half a ring off; its eq. L.1 some 8 sigma at
    3 mm noise): the target of the most negative value is within one target spacing of the dent's centre in
    every one of 300 seeds, along the meridian and the ring (measured: 0.63 spacings, the nearest target, every
    time; a 60 mm dent, 5 sigma: 96 % and 100 %)."""
    az, z, rho = grid_targets()
    z0 = (z.min() + 12.5 * 88.0 / 25)
    shape = dent(az, z, rho, -0.100, 4.5, 105.0, z0)
    for seed in range(300):
        d = shape + np.random.default_rng(seed).normal(0, 0.003, len(az))
        loc = local_of(az, z, d, np.full(len(az), 0.003))
        for value in (loc.meridian, loc.ring):
            i = int(np.nanargmin(value))
            r0 = R * np.sqrt(1 + (z0 / C) ** 2)
            miss = np.hypot(r0 * np.radians(az[i] - 105.0), z[i] - z0)
            assert miss <= spacing_at(az, z, rho, i), (seed, az[i], z[i], miss)


def correlation_sum(idx, w, sigma):
    """sum_ij rho_ij^2 of the values sum_k w_k d_k (independent d of ``sigma``): the dense covariance."""
    n = len(idx)
    W = np.zeros((n, len(sigma)))
    np.add.at(W, (np.repeat(np.arange(n), idx.shape[1]), idx.ravel()), w.ravel())
    cov = (W * sigma ** 2) @ W.T
    s = np.sqrt(np.diag(cov))
    keep = s > 0
    R_ = cov[np.ix_(keep, keep)] / np.outer(s[keep], s[keep])
    return float(np.sum(R_ ** 2)), int(keep.sum())


def test_a_perfect_shell_is_within_its_sigmas_of_zero():
    """Noise only (sigmas varied 2-8 mm): the mean of (value / sigma)^2 is 1 within three of its standard
    deviations, sqrt(2 sum rho_ij^2) / n from the exact correlations (Gaussian), for the meridian, the ring and
    the slope change, three seeds; no value above a limit it should not reach."""
    az, z, _ = grid_targets()
    rng = np.random.default_rng(42)
    sigma = rng.uniform(0.002, 0.008, len(az))
    clean = local_of(az, z, np.zeros(len(az)), sigma)
    m_gauge = sl.gauge_along_lines(clean.meridian_key, sl.meridian_arc(z, R, C), np.full(len(az), GAUGE_M / 2),
                                   np.ones(len(az)), np.ones(len(az), bool), "meridian")
    rho = R * np.sqrt(1 + (z / C) ** 2)
    r_gauge = sl.gauge_along_lines(clean.ring_key, az, GAUGE_R / 2 / (np.radians(1.0) * rho), np.radians(1.0) * rho,
                                   np.ones(len(az), bool), "ring", period=360.0)
    bands = {"meridian": correlation_sum(m_gauge.idx, m_gauge.chord_weights(), sigma),
             "ring": correlation_sum(r_gauge.idx, r_gauge.chord_weights(), sigma)}
    bands["slope"] = bands["meridian"]  # eq. L.2 is nearly -4/l times eq. L.1
    for seed in range(3):
        d = np.random.default_rng(seed).normal(0, 1, len(az)) * sigma
        loc = local_of(az, z, d, sigma)
        for name, value, s in (("meridian", loc.meridian, loc.sigma_meridian), ("ring", loc.ring, loc.sigma_ring),
                               ("slope", loc.slope_change, loc.sigma_slope_change)):
            zz = value[np.isfinite(value)] / s[np.isfinite(value)]
            total, n = bands[name]
            band = 3 * np.sqrt(2 * total) / n
            assert abs(np.mean(zz ** 2) - 1) < band, (name, seed, np.mean(zz ** 2), band)
            assert np.max(np.abs(zz)) < 5
    for total, n in bands.values():
        assert total / n < 3  # each value correlates with a few others only (measured 1.87, 1.88)


def test_edges_gaps_and_excluded_targets_are_not_determinable():
    az, z, rho = grid_targets()
    d = np.random.default_rng(0).normal(0, 0.003, len(az))
    sigma = np.full(len(az), 0.003)
    usable = np.ones(len(az), bool)
    excluded = int(np.flatnonzero((az == 50.0) & (np.abs(z - z[10]) < 1e-9))[0])
    usable[excluded] = False
    loc = local_of(az, z, d, sigma, usable)
    ring_no = np.round((z - z.min()) / (88.0 / 25)).astype(int)
    edge = np.isin(ring_no, (0, 1, 24, 25))  # the gauge (7.48 m) reaches beyond the last ring (3.52 m apart)
    assert np.all(np.isnan(loc.meridian[edge])) and np.all(loc.meridian_reason[edge & usable] ==
                                                           sl.REASONS["edge"].format(line="meridian"))
    assert np.isnan(loc.meridian[excluded]) and loc.meridian_reason[excluded] == sl.REASONS["excluded"]
    assert np.isnan(loc.ring[excluded]) and np.isnan(loc.slope_change[excluded])
    # the excluded target is no neighbour: moving it changes nobody's value
    moved = d.copy()
    moved[excluded] += 1.0
    again = local_of(az, z, moved, sigma, usable)
    np.testing.assert_array_equal(np.isnan(again.meridian), np.isnan(loc.meridian))
    np.testing.assert_allclose(again.meridian, loc.meridian, equal_nan=True)
    np.testing.assert_allclose(again.ring, loc.ring, equal_nan=True)
    # a gap longer than the gauge along a meridian (three rings missing): never bridged
    hole = (az == 200.0) & np.isin(ring_no, (11, 12, 13))
    keep = ~hole
    gap = local_of(az[keep], z[keep], d[keep], sigma[keep])
    by = (az[keep] == 200.0) & np.isin(ring_no[keep], (10, 14))
    assert np.all(np.isnan(gap.meridian[by]))
    assert set(gap.meridian_reason[by]) == {sl.REASONS["gap"].format(line="meridian")}
    # a ring template longer than half the ring
    short = sl.local_imperfections(az, z, d, np.ones(len(az), bool), R, C, GAUGE_M, 1.01 * np.pi * rho.max(),
                                   independent_variance(sigma))
    assert np.all(np.isnan(short.ring)) and set(short.ring_reason) == {sl.REASONS["short"]}


def test_slope_change_only_where_the_targets_are_dense_enough():
    """Rings 5.2 m apart (more than half the 7.48 m gauge): eq. L.1 is determinable (each gauge end between two
    targets less than a gauge apart), the slope change is not ("dense enough" fails)."""
    az, z, _ = grid_targets(n_rings=18)
    d = np.random.default_rng(1).normal(0, 0.003, len(az))
    loc = local_of(az, z, d, np.full(len(az), 0.003))
    assert np.isfinite(loc.meridian).sum() > 0.7 * len(az)
    assert np.all(np.isnan(loc.slope_change))
    assert sl.REASONS["sparse"] in set(loc.slope_reason)


def test_a_large_survey_is_vectorised():
    """100,000 scattered targets (no meridians, no rings: the lines are strips of a quarter gauge): every value
    in about a second, nearly all determinable away from the edges."""
    rng = np.random.default_rng(3)
    n = 100_000
    az, z = rng.uniform(0, 360, n), rng.uniform(-68, 20, n)
    loc = local_of(az, z, rng.normal(0, 0.002, n), np.full(n, 0.002))
    inner = (z > -64) & (z < 16)
    assert np.isfinite(loc.meridian[inner]).mean() > 0.99 and np.isfinite(loc.ring).mean() > 0.99
    zz = loc.meridian[np.isfinite(loc.meridian)] / loc.sigma_meridian[np.isfinite(loc.meridian)]
    assert abs(np.mean(zz ** 2) - 1) < 0.05


# -- through the fit stage ---------------------------------------------------------------------------------

def calibrated(true_xyz, names, noise_m, seed):
    """calibrate/points.parquet of the true points with isotropic noise of ``noise_m`` per coordinate."""
    rng = np.random.default_rng(seed)
    n = len(true_xyz)
    X = true_xyz + rng.normal(0, noise_m, (n, 3))
    v = noise_m ** 2
    return pd.DataFrame({"point": names, "X": X[:, 0], "Y": X[:, 1], "Z": X[:, 2], "cov_XX": v, "cov_XY": 0.0,
                         "cov_XZ": 0.0, "cov_YY": v, "cov_YZ": 0.0, "cov_ZZ": v, "n_rays": 4})


def run_fit(tmp_path, points, toml=PROJECT_TOML):
    project, build = tmp_path / "project", tmp_path / "build"
    project.mkdir(exist_ok=True)
    (project / "project.toml").write_text(toml)
    with StageOutputs(build / "calibrate", provenance("calibrate", {"observations.csv": "0" * 64}),
                      last="points.parquet") as files:
        files.parquet("points.parquet", points)
        files.parquet("stations.parquet", pd.DataFrame({"station": ["S1"], "Xc": [0.0], "Yc": [120.0], "Zc": [1.5]}))
        files.json("summary.json", {"datum_kind": "control"})
    fit.main(project, build)
    return pd.read_parquet(build / "fit" / "local.parquet"), json.loads((build / "fit" / "shape.json").read_text())


def simulated_tower(bulges):
    spec = dataclasses.replace(simulate.cet_iasi_spec(), deformation=dataclasses.replace(
        simulate.NO_DEFORMATION, bulges=bulges))
    t = simulate.simulate(spec).true_points
    return t[["X", "Y", "Z"]].to_numpy(), t["point"].to_numpy(), t


def test_the_fit_stage_writes_the_dent_and_a_perfect_shell(tmp_path):
    """Through fit.main: a 60 mm dent of 4.5 m on target M11R21 (100 deg, 80.4 m above the base) with 2 mm
    coordinate noise: eq. L.1 at M11R21 within 2 sigma of the gauge on the continuous dent (measured -16.8 +- 2.4
    mm against -17.5 along the meridian, -56.5 +- 2.4 against -58.7 along the ring), listed first in
    shape.json with its place; a perfect shell with 5 mm noise: mean (value / sigma)^2 within 1 -+ 3 sqrt(2 x 1.9
    / n) (sum rho_ij^2 = 1.9 n, measured on the grid above; measured 1.08 and 1.04), nothing above a limit."""
    X, names, truth = simulated_tower((simulate.Bulge(100.0, 10.0 + 20 * 88.0 / 25, -60.0, 4.5),))
    local, shape = run_fit(tmp_path, calibrated(X, names, 0.002, 7))
    row = local.set_index("point").loc["M11R21"]
    true_m, true_r = (v * 1e3 for v in true_centre_values(-0.060, 4.5))
    assert abs(row["meridian_mm"] - true_m) <= 2 * row["sigma_meridian_mm"], (row["meridian_mm"], true_m)
    assert abs(row["ring_mm"] - true_r) <= 2 * row["sigma_ring_mm"], (row["ring_mm"], true_r)  # one seed, see above
    block = shape["local"]
    assert block["largest"]["meridian"][0]["point"] == "M11R21"
    assert block["largest"]["ring"][0]["point"] == "M11R21"
    assert block["largest"]["meridian"][0]["height_above_base_m"] == pytest.approx(80.4, abs=0.2)
    assert block["gauge_meridian_m"] == pytest.approx(4 * np.sqrt(25.0 * 0.14))
    assert block["limit_meridian_mm"] == pytest.approx(0.006 * block["gauge_meridian_m"] * 1e3)
    assert "EN 1993-1-6" in block["gauge_meridian_source"] and "class A" in block["limit_source"]
    assert list(local.columns[:3]) == ["point", "azimuth_deg", "height_m"]
    assert local["meridian_reason"].isna().sum() == block["counts"]["meridian"]["determinable"]
    X, names, _ = simulated_tower(())
    local, shape = run_fit(tmp_path, calibrated(X, names, 0.005, 8))
    for name in ("meridian", "ring"):
        zz = (local[f"{name}_mm"] / local[f"sigma_{name}_mm"]).dropna().to_numpy()
        assert abs(np.mean(zz ** 2) - 1) < 3 * np.sqrt(2 * 1.9 / len(zz)), (name, np.mean(zz ** 2))
        assert shape["local"]["counts"][name]["above_limit"] == 0


@pytest.mark.parametrize("line, message", [
    ("local_gauge_m = -1.0", "column tolerance.local_gauge_m: value -1.0: must lie in (0, 200]"),
    ('local_quality_class = "D"', "column tolerance.local_quality_class: value 'D': must be one of A, B, C"),
    ("slope_change_limit_percent = 0", "column tolerance.slope_change_limit_percent: value 0: must lie in (0, 20]"),
    ('local_limit_mm = "45"', "column tolerance.local_limit_mm: value '45': must be a finite number"),
    ("local_gauge = 7.5", "column tolerance.local_gauge: unknown key (did you mean 'local_gauge_m'?)"),
])
def test_bad_local_settings_are_refused_in_one_line(tmp_path, line, message):
    (tmp_path / "project.toml").write_text(PROJECT_TOML + f"\n[tolerance]\n{line}\n")
    with pytest.raises(PipelineError) as err:
        load_settings(tmp_path / "project.toml")
    assert message in str(err.value) and "\n" not in str(err.value)


def test_given_gauges_and_limit_and_the_fallback_thickness(tmp_path):
    """A limit given is printed with its source for both directions; without a wall thickness the gauge comes
    from t = D/600 and says so."""
    toml = PROJECT_TOML.replace("wall_thickness = 0.14\n", "") + (
        '\n[tolerance]\nlocal_ring_gauge_m = 7.5\nlocal_limit_mm = 30.0\nlocal_source = "client spec 7.3"\n')
    (tmp_path / "project.toml").write_text(toml)
    settings = load_settings(tmp_path / "project.toml")
    params = np.array([0, 0, 0, 25.0, 56.04, 0, 0])
    block = fit._local_gauges(settings, params, np.array([-70.0, 22.0]))
    assert block["gauge_meridian_m"] == pytest.approx(4 * np.sqrt(25.0 * 2 * 25.0 / 600))
    assert "D/600" in block["gauge_meridian_source"]
    assert block["gauge_ring_m"] == 7.5 and "local_ring_gauge_m" in block["gauge_ring_source"]
    assert block["limit_meridian_mm"] == block["limit_ring_mm"] == 30.0 and block["limit_source"] == "client spec 7.3"


def _gauged_truth(shape_of, az0, z0, rho0, lengths, along):
    """Eq. L.1 (m) and L.2 (rad) laid on the continuous field ``shape_of(az, z)`` at (az0, z0) with each gauge:
    the ends at -+ l/2 of meridian arc (``along="meridian"``) or ring arc at radius ``rho0``."""
    zz = np.linspace(z0 - 40.0, z0 + 40.0, 8001)
    s = sl.meridian_arc(zz, R, C) - sl.meridian_arc(np.array([z0]), R, C)[0]
    chord, slope = [], []
    for length in lengths:
        h = length / 2
        if along == "meridian":
            ends = [shape_of(np.array([az0]), np.interp([u], s, zz), ) for u in (-h, h)]
        else:
            ends = [shape_of(np.array([az0 + np.degrees(u / rho0)]), np.array([z0])) for u in (-h, h)]
        lo, hi = float(ends[0][0]), float(ends[1][0])
        mid = float(shape_of(np.array([az0]), np.array([z0]))[0])
        chord.append(mid - (lo + hi) / 2)
        slope.append(np.arctan((hi - mid) / h) - np.arctan((mid - lo) / h))
    return np.array(chord), np.array(slope)


def test_a_wide_bulge_cannot_pass_a_short_gauge():
    """A bulge of 195 mm and 8 m Gaussian radius (cet-iasi-1985's grown bulge) on cet-iasi's targets, 3 mm noise:
    the standard meridian gauge (7.48 m) sees 20 mm of it and a slope change of 0.6 deg, under the 0.86 deg limit
    (1.5 %); the gauges scaled to the feature reach its flanks, where the slope change is 1.2 deg, above the limit
    by many sigmas.  At every gauge, over 100 seeds, the values' errors against the gauge laid on the continuous
    bulge over their propagated sigmas have an RMS of 1 within 0.2 and a mean within 0.5 (the polyline between
    targets)."""
    az, z, rho = grid_targets()
    centre = int(np.flatnonzero((az == 100.0) & (np.abs(z - z[12]) < 1e-9))[0])
    shape_of = lambda a, h: dent(a, h, R * np.sqrt(1 + (h / C) ** 2), 0.195, 8.0, az[centre], z[centre])  # noqa
    truth = shape_of(az, z)
    noise = 0.003
    members = np.flatnonzero(truth > 3 * noise)
    loc = local_of(az, z, truth, np.full(len(az), noise))
    limit = np.radians(np.degrees(np.arctan(0.015)))
    errors, slopes = [], []
    for seed in range(100):
        d = truth + np.random.default_rng(seed).normal(0, noise, len(az))
        g = sl.feature_gauges(az, z, d, np.ones(len(az), bool), R, C, centre, members, GAUGE_M, GAUGE_R,
                              loc.meridian_key, loc.ring_key, independent_variance(np.full(len(az), noise)))
        m_true, s_true = _gauged_truth(shape_of, az[centre], z[centre], rho[centre], g.meridian_length_m, "meridian")
        r_true, _ = _gauged_truth(shape_of, az[centre], z[centre], rho[centre], g.ring_length_m, "ring")
        errors.append(np.concatenate([(g.meridian - m_true) / g.sigma_meridian, (g.ring - r_true) / g.sigma_ring,
                                      (g.slope_change - s_true) / g.sigma_slope_change]))
        slopes.append(g.slope_change)
    errors, slopes = np.array(errors), np.array(slopes)
    assert np.all(np.isfinite(errors))
    assert g.meridian_length_m[0] == pytest.approx(GAUGE_M) and g.meridian_length_m[-1] > 4 * GAUGE_M
    assert abs(s_true[0]) < limit < np.max(np.abs(s_true))  # the truth: passes the standard gauge, not the feature's
    assert np.mean(np.abs(slopes[:, 0]) - 1.645 * g.sigma_slope_change[0] > limit) < 0.05  # seldom above there
    worst = int(np.argmax(np.abs(s_true)))
    assert np.mean(np.abs(slopes[:, worst]) - 1.645 * g.sigma_slope_change[worst] > limit) > 0.99
    assert np.sqrt(np.mean(errors ** 2)) == pytest.approx(1.0, abs=0.2)
    assert abs(np.mean(errors)) < 0.5


def test_a_feature_no_wider_than_the_gauge_is_gauged_once():
    """A feature inside the standard gauge: one gauge, the standard one."""
    assert list(sl.gauge_lengths(7.48, 5.0)) == [7.48]
    lengths = sl.gauge_lengths(7.48, 30.0)
    assert len(lengths) == sl.FEATURE_GAUGE_STEPS and lengths[0] == pytest.approx(7.48)
    assert lengths[-1] == pytest.approx(30.0)


def sorted_search_brackets(key, u, period, ends):
    """The reference of ``sl._brackets``: every line sorted in one array keyed by line and position (a closed line
    laid three times, at -period, 0 and +period), each end found by a binary search over all of it."""
    n = len(u)
    if period is None:
        ke, ue, ie = key, u, np.arange(n)
    else:
        ke, ue, ie = np.tile(key, 3), np.concatenate([u - period, u, u + period]), np.tile(np.arange(n), 3)
    lo = float(ue.min()) - float(np.abs(ends - u[:, None]).max())
    span = float(ue.max() - lo) + 2.0 * float(np.abs(ends - u[:, None]).max()) + 1.0
    order = np.lexsort((ue, ke))
    cs, ks, us, is_ = ke[order] * span + (ue[order] - lo), ke[order], ue[order], ie[order]
    out = [np.empty((n, 2), np.int64), np.empty((n, 2), np.int64), np.empty((n, 2)), np.empty((n, 2))]
    for side in range(2):
        pos = np.searchsorted(cs, key * span + (ends[:, side] - lo), side="right")
        below, above = np.clip(pos - 1, 0, len(cs) - 1), np.clip(pos, 0, len(cs) - 1)
        ok_b, ok_a = (pos >= 1) & (ks[below] == key), (pos < len(cs)) & (ks[above] == key)
        out[0][:, side], out[1][:, side] = np.where(ok_b, is_[below], -1), np.where(ok_a, is_[above], -1)
        out[2][:, side], out[3][:, side] = np.where(ok_b, us[below], np.nan), np.where(ok_a, us[above], np.nan)
    return out


@pytest.mark.parametrize("period", [None, 360.0])
def test_the_compiled_brackets_are_those_of_a_sorted_search(period, monkeypatch):
    """The gauge ends' brackets (``line_kernels.line_brackets``, by line) are those a binary search over every line
    sorted in one array finds: ties in the coordinate (by index), lines of one target, ends beyond a line's first
    and last targets and, on a ring, brackets across 0/360 degrees and a target at 360 itself; the same with the
    lines shared among any number of threads."""
    rng = np.random.default_rng(11)
    n = 3000
    key = rng.integers(0, 40, n)
    key[:3] = 40 + np.arange(3)  # lines of a single target
    u = rng.uniform(0.0, 360.0, n)
    u[::7] = np.round(u[::7] / 10.0) * 10.0  # ties
    u[5] = 360.0 if period else u[5]
    half = rng.uniform(0.1, 200.0, n)
    ends = np.column_stack([u - half, u + half])
    got = sl._brackets(key, u, period, ends)
    want = sorted_search_brackets(key, u, period, ends)
    for name, g, w in zip(("below", "above", "u_below", "u_above"), got, want):
        np.testing.assert_array_equal(g, w, err_msg=name)
    monkeypatch.setattr(numba, "get_num_threads", lambda: 3)  # the lines in three ranges (PARALLEL_JIT): the same
    for name, g, w in zip(("below", "above", "u_below", "u_above"), sl._brackets(key, u, period, ends), got):
        np.testing.assert_array_equal(g, w, err_msg=name)
    if period is None:
        assert (got[0] == -1).any() and (got[1] == -1).any()  # ends beyond an open line's first and last targets
    else:
        assert (got[2] < 0).any() and (got[3] > 360.0).any()  # brackets across the ring's start


def test_a_ring_wider_than_its_period_is_refused():
    """A closed line whose targets span more than its period has no three copies to search: refused, not
    bracketed wrongly (the check runs before the threads, where an exception would be lost)."""
    key, u = np.array([0, 0, 0, 1, 1]), np.array([0.0, 200.0, 370.0, 5.0, 6.0])
    with pytest.raises(ValueError, match="spans more than its period"):
        sl._brackets(key, u, 360.0, np.column_stack([u - 1.0, u + 1.0]))
    below, above, _, _ = sl._brackets(key, u, None, np.column_stack([u - 1.0, u + 1.0]))  # an open line: any span
    assert below[0, 0] == -1 and above[2, 1] == -1
