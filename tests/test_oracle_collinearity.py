"""Tests of the independent collinearity oracle (tests/oracle_collinearity.py) on simulated data.

The simulator (``pipeline.simulate``) only builds the data; everything checked here is
computed by the oracle or from first principles in this file.

The survey: 18 meridians x 12 rings (216 targets), 48 plates from 8 sites, no lens
distortion, principal point at the plate centre, image noise 0.01 mm (= a-priori sigma).
(18 x 8 rings, as first suggested, is a singular network: plate S7-2 sees only four
targets, each seen from one other plate as well, which leaves a 2-fold rank defect
beyond the datum.  The default distances name M19R01, which 18 meridians do not have.)
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest
import scipy.sparse as sp
from scipy.spatial.transform import Rotation
from threadpoolctl import threadpool_limits

from pipeline.core.camera import geometry

from pipeline import simulate

import oracle_collinearity as oc

SIGMA = 0.01  # mm, simulated noise and a-priori sigma
DISTANCES = (("M01R01", "M04R01"), ("M10R01", "M13R01"))


def make_survey(seed=3, n_meridians=18, n_rings=12):
    spec = dataclasses.replace(simulate.SurveySpec(),
                               camera=dataclasses.replace(simulate.telemar(), distortion={}, principal_point=(0.0, 0.0)),
                               n_meridians=n_meridians, n_rings=n_rings, noise_sigma=SIGMA, apriori_sigma=SIGMA,
                               seed=seed, distances=DISTANCES)
    return simulate.simulate(spec)


def perturbed_start(survey, seed=11, centre_m=0.5, rotation_rad=0.005, point_m=0.3):
    rng = np.random.default_rng(seed)
    ts = survey.true_stations
    st = ts[["station", "Xc", "Yc", "Zc"] + oc.R_COLS].copy()
    st[["Xc", "Yc", "Zc"]] += rng.normal(0.0, centre_m, (len(st), 3))
    T = st[oc.R_COLS].to_numpy().reshape(-1, 3, 3)
    T = Rotation.from_rotvec(rng.normal(0.0, rotation_rad, (len(st), 3))).as_matrix() @ T
    st[oc.R_COLS] = T.reshape(-1, 9)
    pts = survey.true_points[["point", "X", "Y", "Z"]].copy()
    pts[["X", "Y", "Z"]] += rng.normal(0.0, point_m, (len(pts), 3))
    return st, pts


def weighted_obs(survey, sigma_x=SIGMA, sigma_y=SIGMA, rho=0.0):
    return survey.observations.assign(sigma_x=sigma_x, sigma_y=sigma_y, rho_xy=rho)


def interior(survey):
    return survey.true_stations[["station", "c", "xp", "yp"]]


def xyz(frame):
    return frame[["X", "Y", "Z"]].to_numpy(float)


@pytest.fixture(scope="module")
def survey():
    return make_survey()


@pytest.fixture(scope="module")
def start(survey):
    return perturbed_start(survey)


@pytest.fixture(scope="module")
def solved(survey, start):
    """Both datum variants: with the two distances (scale from them) and free (scale held)."""
    st, pts = start
    return {"distances": oc.adjust_collinearity(weighted_obs(survey), interior(survey), st, pts,
                                                distances=survey.distances),
            "free": oc.adjust_collinearity(weighted_obs(survey), interior(survey), st, pts)}


def predicted_aligned_error(result, truth_xyz, scale):
    """Covariance of the point errors after similarity alignment, and its spectrum.

    e = estimate - truth (in the minimal-constraint datum) ~ N(0, Sigma), Sigma the points
    block of (J'J)^-1 (a-priori weights: sigma0 = 1); alignment leaves P e with P the
    projector off the similarity directions, so the aligned errors have covariance
    M = P Sigma P: SS = |P e|^2 has mean tr M and variance 2 sum(lambda^2), lambda the
    eigenvalues of M, and e' M^+ e ~ chi2(3n - 7) (3n - 6 without scale).
    """
    Sigma = oc.point_covariance(result)
    P = oc.similarity_projector(truth_xyz, scale=scale)
    with threadpool_limits(1):  # multi-threaded BLAS is far slower here on a small busy machine
        lam, U = np.linalg.eigh(P @ Sigma @ P)
    return lam, U


# ---------------------------------------------------------------------------------------------
# building blocks


def test_rotation_helpers():
    rng = np.random.default_rng(0)
    w = np.vstack([rng.normal(0, 0.7, (20, 3)), rng.normal(0, 1e-6, (5, 3)), np.zeros((1, 3))])
    R = oc.rodrigues(w)
    np.testing.assert_allclose(R, Rotation.from_rotvec(w).as_matrix(), atol=1e-14)
    # left Jacobian: d exp([w]) exp([w])' = [J_l dw]x
    h = 1e-6
    Jl = oc.left_jacobian(w)
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        dR = (oc.rodrigues(w + e) - oc.rodrigues(w - e)) / (2 * h)
        S = dR @ np.swapaxes(R, 1, 2)
        vec = np.stack([S[:, 2, 1], S[:, 0, 2], S[:, 1, 0]], -1)
        np.testing.assert_allclose(vec, Jl[:, :, k], atol=1e-8)
    with pytest.raises(ValueError):
        oc.nearest_rotation(np.diag([1.0, 1.0, -1.0])[None])


@pytest.mark.parametrize("with_distances", [True, False])
def test_analytic_jacobian_matches_finite_differences(survey, start, with_distances):
    st, pts = start
    pb = oc.Problem(weighted_obs(survey, 0.01, 0.02, 0.4), interior(survey), st, pts,
                    survey.distances if with_distances else None)
    rng = np.random.default_rng(5)
    x = rng.normal(0, 1e-3, pb.n_params)
    J = pb.jacobian(x)
    h = 1e-6
    # random directions plus every parameter of three stations (incl. the scale station)
    dirs = [rng.normal(size=pb.n_params) for _ in range(8)]
    sample = [1, pb.scale_station if pb.scale_station is not None else 2, pb.m - 1]
    for k in sample:
        for c in np.concatenate([pb.centre_cols[k], pb.rot_cols[k]]):
            if c >= 0:
                e = np.zeros(pb.n_params)
                e[c] = 1.0
                dirs.append(e)
    for v in dirs:
        v = v / np.linalg.norm(v)
        fd = (pb.residuals(x + h * v) - pb.residuals(x - h * v)) / (2 * h)
        an = J @ v
        assert np.max(np.abs(fd - an)) <= 1e-6 * np.max(np.abs(an)) + 1e-6


def test_similarity_align_recovers_a_known_transform():
    rng = np.random.default_rng(1)
    src = rng.normal(0, 30, (50, 3)) + [5, -3, 40]
    R = Rotation.from_rotvec([0.3, -1.1, 2.0]).as_matrix()
    t = np.array([120.0, -45.0, 7.5])
    for s_true, use_scale in ((1.37, True), (1.0, False)):
        tgt = s_true * src @ R.T + t
        aligned, par = oc.similarity_align(src, tgt, scale=use_scale)
        np.testing.assert_allclose(aligned, tgt, atol=1e-9)
        np.testing.assert_allclose(par["R"], R, atol=1e-12)
        np.testing.assert_allclose(par["t"], t, atol=1e-9)
        assert par["s"] == pytest.approx(s_true, rel=1e-12)
        assert par["rms"] < 1e-9
    # with noise: the least-squares transform; no reflection even for a nearly planar set
    flat = src * [1, 1, 1e-3]
    tgt = 0.8 * flat @ R.T + t + rng.normal(0, 0.01, flat.shape)
    _, par = oc.similarity_align(flat, tgt)
    assert np.linalg.det(par["R"]) == pytest.approx(1.0)
    np.testing.assert_allclose(par["R"], R, atol=1e-2)
    # optimality: no small change of the transform lowers the sum of squares
    base = np.sum((par["s"] * flat @ par["R"].T + par["t"] - tgt) ** 2)
    for dw in np.eye(3) * 1e-5:
        Rp = Rotation.from_rotvec(dw).as_matrix() @ par["R"]
        assert np.sum((par["s"] * flat @ Rp.T + par["t"] - tgt) ** 2) >= base


def test_similarity_projector_annihilates_similarities():
    rng = np.random.default_rng(2)
    X = rng.normal(0, 10, (30, 3))
    P = oc.similarity_projector(X)
    dw, dt, ds = rng.normal(0, 1e-7, 3), rng.normal(0, 1e-7, 3), 1e-7
    Xc = X - X.mean(0)
    e = (np.cross(dw, Xc) + dt + ds * Xc).ravel()
    assert np.linalg.norm(P @ e) < 1e-6 * np.linalg.norm(e)
    # and agrees with actually aligning a small perturbation
    noise = rng.normal(0, 1e-4, X.shape)
    aligned, _ = oc.similarity_align(X + noise, X)
    np.testing.assert_allclose((aligned - X).ravel(), P @ noise.ravel(), atol=1e-8)


# ---------------------------------------------------------------------------------------------
# the adjustment on simulated data


@pytest.mark.parametrize("case", ["distances", "free"])
def test_converges_to_the_truth_within_the_predicted_precision(survey, solved, case):
    r = solved[case]
    truth = xyz(survey.true_points.set_index("point").loc[r["points"]["point"]])
    use_scale = case == "free"
    aligned, par = oc.similarity_align(xyz(r["points"]), truth, scale=use_scale)
    e = (aligned - truth).ravel()
    lam, U = predicted_aligned_error(r, truth, use_scale)
    n = len(truth)
    keep = lam > 1e-9 * lam.max()
    dof = 3 * n - (7 if use_scale else 6)
    assert keep.sum() == dof  # the datum defect is exactly the similarity's
    chi2 = np.sum((U[:, keep].T @ e) ** 2 / lam[keep])
    ss, expected, sd = e @ e, lam.sum(), np.sqrt(2 * np.sum(lam ** 2))
    rms, rms_pred = np.sqrt(ss / n), np.sqrt(expected / n)
    print(f"{case}: RMS point error {rms * 1e3:.2f} mm, predicted {rms_pred * 1e3:.2f} mm, "
          f"(SS - E)/sd = {(ss - expected) / sd:+.2f}; chi2 {chi2:.1f} on {dof} (z = "
          f"{(chi2 - dof) / np.sqrt(2 * dof):+.2f})")
    # the errors, whitened by their predicted covariance, are standard normal: sharp, two-sided
    assert abs(chi2 - dof) < 4 * np.sqrt(2 * dof)
    # and their plain sum of squares (dominated by a few weak modes, hence a wide band)
    assert abs(ss - expected) < 4 * sd
    assert 0.2 * rms_pred < rms < 3 * rms_pred
    # the stations come back too (centres, same transform)
    centres = r["stations"][["Xc", "Yc", "Zc"]].to_numpy()
    true_c = survey.true_stations.set_index("station").loc[r["stations"]["station"], ["Xc", "Yc", "Zc"]].to_numpy()
    c_al = par["s"] * centres @ par["R"].T + par["t"]
    assert np.sqrt(np.mean(np.sum((c_al - true_c) ** 2, 1))) < 0.1


@pytest.mark.parametrize("case", ["distances", "free"])
def test_sigma0_matches_the_simulated_noise(solved, case):
    r = solved[case]
    print(f"{case}: sigma0 {r['sigma0']:.4f}, redundancy {r['redundancy']}, nfev {r['nfev']}, "
          f"polish {r['gn_iterations']}, last step {r['last_step_sigma']:.1e} sigma, {r['seconds']:.2f} s")
    assert 0.85 <= r["sigma0"] <= 1.15
    # and statistically: sigma0^2 r ~ chi2(r), sd of sigma0 ~ 1/sqrt(2r)
    assert abs(r["sigma0"] - 1.0) < 4 / np.sqrt(2 * r["redundancy"])


@pytest.mark.parametrize("case", ["distances", "free"])
def test_residuals_and_cost_are_consistent(survey, solved, case):
    r = solved[case]
    res = r["residuals"]
    obs = survey.observations
    assert (res["station"].to_numpy() == obs["station"].to_numpy()).all()
    assert (res["point"].to_numpy() == obs["point"].to_numpy()).all()
    # independent re-projection of the returned solution (geometry.project_physical)
    st = r["stations"].set_index("station")
    pts = r["points"].set_index("point")
    inter = interior(survey).set_index("station")
    vx = np.empty(len(obs))
    vy = np.empty(len(obs))
    for name, idx in obs.groupby("station").indices.items():
        T = st.loc[name, oc.R_COLS].to_numpy(float).reshape(3, 3)
        np.testing.assert_allclose(T @ T.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(T) == pytest.approx(1.0)
        xy, den = geometry.project_physical(xyz(pts.loc[obs["point"].iloc[idx]]), T,
                                            st.loc[name, ["Xc", "Yc", "Zc"]].to_numpy(float),
                                            *inter.loc[name, ["c", "xp", "yp"]].to_numpy(float))
        assert (den < 0).all()
        vx[idx] = obs["x"].iloc[idx] - xy[:, 0]
        vy[idx] = obs["y"].iloc[idx] - xy[:, 1]
    np.testing.assert_allclose(res["vx"], vx, atol=1e-10)
    np.testing.assert_allclose(res["vy"], vy, atol=1e-10)
    ss = np.sum(vx ** 2 + vy ** 2) / SIGMA ** 2
    if case == "distances":
        d = r["distance_residuals"]
        P = pts.loc[d["from"]][["X", "Y", "Z"]].to_numpy() - pts.loc[d["to"]][["X", "Y", "Z"]].to_numpy()
        np.testing.assert_allclose(d["v"], survey.distances["distance"] - np.linalg.norm(P, axis=1), atol=1e-12)
        ss += np.sum((d["v"] / survey.distances["sigma"]) ** 2)
    assert 2 * r["cost"] == pytest.approx(ss, rel=1e-9)
    assert r["sigma0"] ** 2 * r["redundancy"] == pytest.approx(ss, rel=1e-9)
    # residuals about zero mean and of the size the redundancy predicts: E[v'Pv] = r sigma^2
    assert abs(res["vx"].mean()) < 4 * SIGMA / np.sqrt(len(res))
    m, n, N = len(r["stations"]), len(r["points"]), len(obs)
    nd = len(survey.distances) if case == "distances" else 0
    assert r["redundancy"] == 2 * N + nd - (6 * m + 3 * n - (6 if nd else 7))


@pytest.mark.parametrize("case", ["distances", "free"])
def test_solution_is_the_exact_minimum(survey, solved, case):
    """The Gauss-Newton step still to go, in the unknowns' own sigma units, is ~0.

    Built from the returned residuals (whitened here: rho = 0, sigma = SIGMA) and the
    returned Jacobian: g = J'f, step = sqrt(g' (J'J)^-1 g), i.e. how far (in sigma) the
    solution is from the minimum of the linearised problem.
    """
    import scipy.sparse.linalg as spla

    r = solved[case]
    f = -r["residuals"][["vx", "vy"]].to_numpy().ravel() / SIGMA
    if case == "distances":
        f = np.concatenate([f, -r["distance_residuals"]["v"].to_numpy() / survey.distances["sigma"].to_numpy()])
    J = r["jacobian"]
    g = J.T @ f
    step = np.sqrt(g @ spla.splu((J.T @ J).tocsc()).solve(g))
    print(f"{case}: remaining step {step:.1e} sigma")
    assert step < 1e-6
    assert r["last_step_sigma"] < 1e-6
    assert r["status"] > 0  # least_squares itself stopped on a tolerance, not on max_nfev


@pytest.mark.parametrize("case", ["distances", "free"])
def test_datum_is_the_minimal_constraint_stated(start, solved, case):
    st, _ = start
    r = solved[case]
    out = r["stations"].set_index("station")
    first = st["station"].iloc[0]
    assert r["fixed_station"] == first
    T0 = oc.nearest_rotation(st[oc.R_COLS].to_numpy().reshape(-1, 3, 3)[:1])[0]
    np.testing.assert_allclose(out.loc[first, oc.R_COLS].to_numpy(float), T0.ravel(), atol=1e-15)
    np.testing.assert_array_equal(out.loc[first, ["Xc", "Yc", "Zc"]].to_numpy(float),
                                  st.iloc[0][["Xc", "Yc", "Zc"]].to_numpy(float))
    if case == "free":
        other = r["scale_station"]
        assert other is not None and other.split("-")[0] != first.split("-")[0]  # another site
        s0 = st.set_index("station")
        d0 = np.linalg.norm(s0.loc[other, ["Xc", "Yc", "Zc"]].to_numpy(float)
                            - s0.loc[first, ["Xc", "Yc", "Zc"]].to_numpy(float))
        d1 = np.linalg.norm(out.loc[other, ["Xc", "Yc", "Zc"]].to_numpy(float)
                            - out.loc[first, ["Xc", "Yc", "Zc"]].to_numpy(float))
        assert d1 == pytest.approx(d0, rel=1e-13)
    else:
        assert r["scale_station"] is None


def test_shape_does_not_depend_on_the_datum(survey, start, solved):
    """Another fixed station and scale station: same minimum (cost) and the same shape."""
    st, pts = start
    ref = solved["free"]
    other = oc.adjust_collinearity(weighted_obs(survey), interior(survey), st, pts,
                                   fixed_station="S5-3", scale_station="S2-6")
    assert other["fixed_station"] == "S5-3" and other["scale_station"] == "S2-6"
    assert other["cost"] == pytest.approx(ref["cost"], rel=1e-11)
    a = xyz(other["points"])
    b = xyz(ref["points"])
    aligned, par = oc.similarity_align(a, b)
    assert abs(par["s"] - 1) > 1e-5  # a genuinely different datum (different scale)
    # 1e-6 of the point precision (several mm) is a few nm
    assert np.max(np.abs(aligned - b)) < 1e-8
    np.testing.assert_allclose(other["residuals"][["vx", "vy"]], ref["residuals"][["vx", "vy"]], atol=1e-9)


def test_correlated_image_errors_are_whitened(survey, start):
    """Noise with sigma_x != sigma_y and rho = 0.6 added to the ideal image coordinates."""
    st, pts = start
    sx, sy, rho = 0.008, 0.014, 0.6
    rng = np.random.default_rng(23)
    ideal = survey.true_observations[["x_ideal", "y_ideal"]].to_numpy()
    cov = np.array([[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]])
    noisy = ideal + rng.multivariate_normal([0, 0], cov, size=len(ideal))
    obs = survey.observations.assign(x=noisy[:, 0], y=noisy[:, 1], sigma_x=sx, sigma_y=sy, rho_xy=rho)
    r = oc.adjust_collinearity(obs, interior(survey), st, pts, distances=survey.distances)
    assert abs(r["sigma0"] - 1.0) < 4 / np.sqrt(2 * r["redundancy"])
    v = r["residuals"][["vx", "vy"]].to_numpy()
    qf = np.einsum("ki,ij,kj->k", v, np.linalg.inv(cov), v)
    d = r["distance_residuals"]["v"].to_numpy() / survey.distances["sigma"].to_numpy()
    assert 2 * r["cost"] == pytest.approx(qf.sum() + d @ d, rel=1e-9)
    assert np.corrcoef(v.T)[0, 1] > 0.4  # the residuals carry the correlation
    # the wrong sign of rho: sigma0 rises to what the mis-weighting predicts.  Whitened by the
    # model's factor Lm^-1, the image rows have covariance K = Lm^-1 Sigma Lm^-T (not I), so
    # E[f'f] = tr((I - H) K), H = J (J'J)^-1 J' the hat matrix of the mis-weighted problem.
    wrong = oc.adjust_collinearity(obs.assign(rho_xy=-rho), interior(survey), st, pts,
                                   distances=survey.distances)
    Lm_inv = np.linalg.inv(np.linalg.cholesky(np.array([[sx * sx, -rho * sx * sy], [-rho * sx * sy, sy * sy]])))
    K2 = Lm_inv @ cov @ Lm_inv.T
    J = wrong["jacobian"]
    n_img, n_rows = len(obs), J.shape[0]
    K = sp.block_diag([sp.kron(sp.eye(n_img), K2), sp.eye(n_rows - 2 * n_img)]).tocsr()
    with threadpool_limits(1):
        G = np.linalg.solve((J.T @ J).toarray(), (J.T @ (K @ J)).toarray())
    expected = np.sqrt((K.diagonal().sum() - np.trace(G)) / wrong["redundancy"])
    print(f"rho sign wrong: sigma0 {wrong['sigma0']:.3f}, expected {expected:.3f}; right: {r['sigma0']:.3f}")
    assert expected > 1.15
    assert wrong["sigma0"] == pytest.approx(expected, rel=0.1)
    # ignoring the correlation loses precision: the correct weights give the better shape
    truth = xyz(survey.true_points.set_index("point").loc[r["points"]["point"]])
    err = [oc.similarity_align(xyz(x["points"]), truth, scale=False)[1]["rms"] for x in (r, wrong)]
    assert err[0] < err[1]


def test_rejects_ill_posed_input(survey, start):
    st, pts = start
    obs = weighted_obs(survey)
    lonely = obs.groupby("point").size().index[0]
    one_ray = pd.concat([obs[obs["point"] != lonely], obs[obs["point"] == lonely].iloc[:1]])
    with pytest.raises(ValueError, match="fewer than 2"):
        oc.adjust_collinearity(one_ray, interior(survey), st, pts)
    with pytest.raises(ValueError, match="without start values"):
        oc.adjust_collinearity(obs, interior(survey), st, pts[pts["point"] != lonely])
    with pytest.raises(ValueError, match="fixed_station"):
        oc.adjust_collinearity(obs, interior(survey), st, pts, fixed_station="nope")


def test_singular_network_is_refused():
    """18 x 8 rings: plate S7-2 sees 4 targets, each on one other plate only -> 2 extra defects."""
    small = make_survey(n_rings=8)
    st, pts = perturbed_start(small)
    with pytest.raises(ValueError, match=r"singular beyond the datum.*S7-2"):
        oc.adjust_collinearity(weighted_obs(small), interior(small), st, pts, distances=small.distances)
