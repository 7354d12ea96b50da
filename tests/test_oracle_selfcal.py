"""Tests of the independent self-calibration oracle (tests/oracle_selfcal.py) on simulated data.

The simulator (``pipeline.simulate``) and the px <-> mm conversion (``pipeline.geometry``) only
build the data; everything checked is computed by the oracle or from first principles here.

Survey: the 24 mm digital camera (6000 x 4000 px of 3.9 um, K1 = 8e-5, K2 = -1.5e-7,
P1 = 4e-6, P2 = -3e-6, c = 24.35 mm, principal point (0.021, -0.013) mm), 24 meridians x 12
rings, 8 sites x 4 exposures, image noise 0.3 px (= a-priori sigma).  Points seen from fewer
than two camera sites are dropped.  Start: truth perturbed (centres 0.2 m, rotations 0.1 deg,
points 0.05 m), interior at the nominal values (c = 24.0, principal point 0), distortion 0.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from pipeline.core.camera import geometry

from pipeline import simulate

import oracle_selfcal as osc

NOISE_PX = 0.3
TERMS = ("K1", "K2", "K3", "P1", "P2")


def make_survey(noise_px=NOISE_PX, seed=5):
    cam = simulate.digital_24mm()
    spec = dataclasses.replace(
        simulate.SurveySpec(), camera=cam, apriori_sigma=NOISE_PX, noise_sigma=noise_px, n_meridians=24,
        n_rings=12, seed=seed,
        network=dataclasses.replace(simulate.Network(), exposure_azimuths_deg=(-15.0, 15.0),
                                    exposure_elevations_deg=(12.0, 30.0), jitter_deg=4.0))
    return simulate.simulate(spec)


def observations_mm(survey, sigma_px=NOISE_PX):
    """Observations in plate mm, points seen from >= 2 camera sites only."""
    cam = survey.spec.camera
    o = survey.observations.copy()
    o["x"], o["y"] = geometry.px_to_mm(o["x"].to_numpy(), o["y"].to_numpy(), cam.pixel_size, cam.image_size)
    site = o["station"].map(survey.true_stations.set_index("station")["site"])
    n_sites = site.groupby(o["point"]).nunique()
    o = o[o["point"].isin(n_sites.index[n_sites >= 2])].reset_index(drop=True)
    s = sigma_px * cam.pixel_size
    return o.assign(sigma_x=s, sigma_y=s, rho_xy=0.0)


def perturbed_start(survey, obs, seed=11, centre_m=0.2, rotation_deg=0.1, point_m=0.05):
    rng = np.random.default_rng(seed)
    st = survey.true_stations[["station", "Xc", "Yc", "Zc"] + osc.R_COLS].copy()
    st = st[st["station"].isin(obs["station"])].reset_index(drop=True)
    st[["Xc", "Yc", "Zc"]] += rng.normal(0.0, centre_m, (len(st), 3))
    T = st[osc.R_COLS].to_numpy().reshape(-1, 3, 3)
    T = Rotation.from_rotvec(rng.normal(0.0, np.radians(rotation_deg), (len(st), 3))).as_matrix() @ T
    st[osc.R_COLS] = T.reshape(-1, 9)
    pts = survey.true_points[["point", "X", "Y", "Z"]].copy()
    pts = pts[pts["point"].isin(obs["point"])].reset_index(drop=True)
    pts[["X", "Y", "Z"]] += rng.normal(0.0, point_m, (len(pts), 3))
    return st, pts


def nominal_interior(survey):
    cam = survey.spec.camera
    return {"c": cam.nominal_principal_distance, "xp": cam.nominal_principal_point[0],
            "yp": cam.nominal_principal_point[1]}


def connected(obs):
    """Sanity check of the network (points on < 2 sites are already dropped by
    observations_mm): every station keeps at least 6 points."""
    return obs.groupby("station").size().min() >= 6


@pytest.fixture(scope="module")
def survey():
    return make_survey()


@pytest.fixture(scope="module")
def solved(survey):
    obs = observations_mm(survey)
    assert connected(obs)
    st, pts = perturbed_start(survey, obs)
    return osc.adjust_selfcal(obs, st, pts, nominal_interior(survey), distances=survey.distances, terms=TERMS)


@pytest.fixture(scope="module")
def solved_no_k3(survey):
    obs = observations_mm(survey)
    st, pts = perturbed_start(survey, obs)
    return osc.adjust_selfcal(obs, st, pts, nominal_interior(survey), distances=survey.distances,
                              terms=("K1", "K2", "P1", "P2"))


@pytest.fixture(scope="module")
def solved_per_station(survey):
    obs = observations_mm(survey)
    st, pts = perturbed_start(survey, obs)
    start_int = pd.DataFrame({"station": st["station"], **nominal_interior(survey)})
    return osc.adjust_selfcal(obs, st, pts, start_int, distances=survey.distances, terms=TERMS,
                              interior="per-station")


# ---------------------------------------------------------------------------------------------


def test_jacobian_matches_finite_differences(survey):
    obs = observations_mm(survey)
    st, pts = perturbed_start(survey, obs)
    for mode, start_int in (("per-camera", nominal_interior(survey)),
                            ("per-station", pd.DataFrame({"station": st["station"], **nominal_interior(survey)}))):
        for dists in (survey.distances, None):
            pb = osc.SelfCalProblem(obs, st, pts, start_int, dists, TERMS, mode)
            rng = np.random.default_rng(1)
            x = rng.normal(0, 1e-4, pb.n_params)
            x[pb.dist_cols] = [8e-5, -1.5e-7, 1e-10, 4e-6, -3e-6]
            J = pb.jacobian(x).toarray()
            cols = np.concatenate([rng.choice(pb.n_params, 40, replace=False), pb.int_cols.ravel()[:6],
                                   pb.dist_cols, pb.cen_cols[pb.cen_cols >= 0][:6]])
            for k in cols:
                h = 1e-6 * max(1.0, abs(x[k]))
                if k in pb.dist_cols:
                    h = 1e-3 * abs(x[k]) + 1e-14
                e = np.zeros(pb.n_params)
                e[k] = h
                fd = (pb.residuals(x + e) - pb.residuals(x - e)) / (2 * h)
                scale = max(np.abs(fd).max(), 1e-12)
                assert np.abs(J[:, k] - fd).max() <= 1e-5 * scale, (mode, k)


def test_converges(solved):
    assert solved["status"] > 0
    assert solved["last_step_sigma"] < 1e-6
    assert solved["gradient_norm"] < 1e-8
    assert solved["seconds"] < 30


def test_sigma0(solved, solved_per_station):
    assert 0.85 <= solved["sigma0"] <= 1.15
    assert 0.85 <= solved_per_station["sigma0"] <= 1.15


def test_redundancy(solved, survey):
    obs = observations_mm(survey)
    m, n = obs["station"].nunique(), obs["point"].nunique()
    unknowns = 6 * (m - 1) + 3 * n + 3 + len(TERMS)
    assert solved["redundancy"] == 2 * len(obs) + len(survey.distances) - unknowns


@pytest.mark.parametrize("term", TERMS)
def test_distortion_within_3_sigma(solved, survey, term):
    true = survey.spec.camera.distortion.get(term, 0.0)
    est, sig = solved["distortion"][term], solved["sigma_distortion"][term]
    assert sig > 0
    assert abs(est - true) <= 3 * sig, (term, est, true, sig)


def test_distortion_significance(solved, solved_no_k3, survey):
    """How well this network determines the distortion (so that the 3-sigma tests mean something).

    K1 is strongly determined (|true| / sigma ~ 23 with K3 free, ~ 49 without); K2 only with
    K3 held (~ 13; ~ 2.5 with K3 free: K2 and K3 are highly correlated).  P1 and P2 are NOT
    significant here (|true| / sigma ~ 0.9 and 0.2): they are nearly confounded with the
    principal point (plates differ in roll by a few degrees only), so their 3-sigma tests are
    weak ones.
    """
    d = survey.spec.camera.distortion
    assert abs(d["K1"]) > 10 * solved["sigma_distortion"]["K1"]
    assert abs(d["K1"]) > 10 * solved_no_k3["sigma_distortion"]["K1"]
    assert abs(d["K2"]) > 5 * solved_no_k3["sigma_distortion"]["K2"]
    assert solved_no_k3["sigma_distortion"]["K3"] == 0.0 and solved_no_k3["distortion"]["K3"] == 0.0


@pytest.mark.parametrize("term", ("K1", "K2", "P1", "P2"))
def test_distortion_within_3_sigma_k3_held(solved_no_k3, survey, term):
    true = survey.spec.camera.distortion[term]
    est, sig = solved_no_k3["distortion"][term], solved_no_k3["sigma_distortion"][term]
    assert abs(est - true) <= 3 * sig, (term, est, true, sig)


def test_holding_k3_shrinks_sigma_k2(solved, solved_no_k3):
    """Holding K3 (true value 0) must shrink sigma(K2) a lot and leave sigma0 unchanged."""
    assert solved_no_k3["sigma_distortion"]["K2"] < 0.5 * solved["sigma_distortion"]["K2"]
    assert abs(solved_no_k3["sigma0"] - solved["sigma0"]) < 0.01


def test_interior_within_3_sigma(solved, survey):
    cam = survey.spec.camera
    true = {"c": cam.principal_distance, "xp": cam.principal_point[0], "yp": cam.principal_point[1]}
    for k in ("c", "xp", "yp"):
        assert abs(solved["interior"][k] - true[k]) <= 3 * solved["sigma_interior"][k], k


def test_per_station_interior(solved_per_station, survey):
    cam = survey.spec.camera
    true = {"c": cam.principal_distance, "xp": cam.principal_point[0], "yp": cam.principal_point[1]}
    inter, sig = solved_per_station["interior"], solved_per_station["sigma_interior"]
    for k in ("c", "xp", "yp"):
        z = (inter[k] - true[k]) / sig[k]
        assert np.abs(z).max() < 4.5, k  # 96 values: max |z| of N(0,1) rarely above 4
        assert np.sqrt(np.mean(z ** 2)) < 1.5, k
    for term in ("K1", "K2", "P1", "P2"):
        true_t = cam.distortion[term]
        assert abs(solved_per_station["distortion"][term] - true_t) <= 3 * solved_per_station["sigma_distortion"][term]


def test_residuals_are_observed_minus_computed(solved):
    r = solved["residuals"]
    rms = np.sqrt(np.mean(np.r_[r["vx"], r["vy"]] ** 2))
    # rms residual ~ sigma * sqrt(redundancy / (2 N))
    sigma = NOISE_PX * 0.0039
    assert 0.7 * sigma < rms < 1.1 * sigma


@pytest.fixture(scope="module")
def noise_free():
    survey = make_survey(noise_px=0.0)
    obs = observations_mm(survey)
    st, pts = perturbed_start(survey, obs)
    return survey, obs, st, pts


@pytest.mark.parametrize("with_distances", (True, False), ids=("distances", "scale-held"))
@pytest.mark.parametrize("mode", ("per-camera", "per-station"))
def test_noise_free_recovers_truth(noise_free, mode, with_distances):
    """Noise-free data (and exact distances): the truth is recovered to round-off.

    This pins the sign convention of eq. 3.1 (correction added to the MEASURED coordinates,
    evaluated there and about xp, yp): other conventions leave sigma0 ~ 1e-3, about nine orders
    of magnitude above this (see test_other_conventions_do_not_fit).  Distortion and interior are
    invariant under the similarity datum, so they must come out exact in both datums.
    """
    survey, obs, st, pts = noise_free
    cam = survey.spec.camera
    d = survey.distances.assign(distance=survey.distances["true_distance"]) if with_distances else None
    start_int = nominal_interior(survey)
    if mode == "per-station":
        start_int = pd.DataFrame({"station": st["station"], **start_int})
    res = osc.adjust_selfcal(obs, st, pts, start_int, distances=d, terms=TERMS, interior=mode)
    assert res["sigma0"] < 1e-8  # a-priori sigma 1.17 um: residuals ~ 1e-14 mm
    assert (res["scale_station"] is None) == with_distances
    # each term's error times its effect at the format corner (r = 14 mm), in mm
    r = 14.0
    effect = {"K1": r ** 3, "K2": r ** 5, "K3": r ** 7, "P1": r ** 2, "P2": r ** 2}
    for term in TERMS:
        err_mm = abs(res["distortion"][term] - cam.distortion[term]) * effect[term]
        assert err_mm < 1e-10, (term, err_mm)
    inter = res["interior"]
    for key, true in (("c", cam.principal_distance), ("xp", cam.principal_point[0]), ("yp", cam.principal_point[1])):
        assert np.max(np.abs(np.asarray(inter[key]) - true)) < 1e-10, key
    tp = survey.true_points.set_index("point").loc[res["points"]["point"], ["X", "Y", "Z"]].to_numpy()
    est = res["points"][["X", "Y", "Z"]].to_numpy()
    # shape: all inter-point distances, up to the datum's scale when it is held
    i, j = np.triu_indices(len(est), 1)
    dt = np.linalg.norm(tp[i] - tp[j], axis=1)
    de = np.linalg.norm(est[i] - est[j], axis=1)
    if not with_distances:
        de *= np.sum(dt * de) / np.sum(de * de)
    assert np.abs(de - dt).max() < 1e-8
    v = res["residuals"]
    assert np.abs(v[["vx", "vy"]].to_numpy()).max() < 1e-11


def test_monte_carlo_sigmas(noise_free):
    """Same geometry, 10 independent noise draws: the a-posteriori sigmas of the distortion
    terms and of the interior describe the actual scatter (rms z-score near 1, no bias)."""
    survey, obs, st, pts = noise_free
    cam = survey.spec.camera
    true = dict(cam.distortion, c=cam.principal_distance, xp=cam.principal_point[0], yp=cam.principal_point[1])
    sigma = NOISE_PX * cam.pixel_size
    rng = np.random.default_rng(2026)
    keys = ("K1", "K2", "K3", "P1", "P2", "c", "xp", "yp")
    z = {k: [] for k in keys}
    s0 = []
    for _ in range(10):
        noisy = obs.assign(x=obs["x"] + rng.normal(0, sigma, len(obs)), y=obs["y"] + rng.normal(0, sigma, len(obs)))
        res = osc.adjust_selfcal(noisy, st, pts, nominal_interior(survey), distances=survey.distances, terms=TERMS)
        est = dict(res["distortion"], **res["interior"])
        sig = dict(res["sigma_distortion"], **res["sigma_interior"])
        for k in keys:
            z[k].append((est[k] - true[k]) / sig[k])
        s0.append(res["sigma0"])
    assert 0.9 < np.mean(s0) < 1.1
    for k in keys:
        zk = np.asarray(z[k])
        # rms of 10 standard-normal z: sqrt(chi2_10 / 10), between 0.39 and 1.72 with 99.8 % probability
        assert 0.4 < np.sqrt(np.mean(zk ** 2)) < 1.6, (k, zk)  # measured 0.54 (P1) .. 1.11
        assert abs(zk.mean()) < 1.2, (k, zk)


@pytest.mark.parametrize("sign", (+1.0, -1.0), ids=("ideal+d(ideal)", "ideal-d(ideal)"))
def test_other_conventions_do_not_fit(noise_free, sign):
    """Noise-free data made with another distortion convention -- the correction evaluated at
    the IDEAL coordinates and subtracted from them (measured = ideal - d(ideal), i.e. the
    right sign at the wrong place) or added (measured = ideal + d(ideal), the opposite sign)
    -- cannot be fitted to round-off by the model of eq. 3.1: sigma0 ~ 1e-3 instead of
    ~ 1e-12.  With the opposite sign K1 also comes out negative."""
    survey, obs, st, pts = noise_free
    cam = survey.spec.camera
    to = survey.true_observations.set_index(["station", "point"]).loc[list(zip(obs["station"], obs["point"]))]
    xi, yi = to["x_ideal"].to_numpy(), to["y_ideal"].to_numpy()
    dx, dy = osc.distortion_correction(xi, yi, cam.principal_point[0], cam.principal_point[1], cam.distortion)
    other = obs.assign(x=xi + sign * dx, y=yi + sign * dy)
    d = survey.distances.assign(distance=survey.distances["true_distance"])
    res = osc.adjust_selfcal(other, st, pts, nominal_interior(survey), distances=d, terms=TERMS)
    assert res["sigma0"] > 1e-5
    assert np.sign(res["distortion"]["K1"]) == -sign
