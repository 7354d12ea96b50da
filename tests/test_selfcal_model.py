"""The self-calibration observation equations (eq. 3.1) and constraints: derivatives against
central differences, and the correction against the geometry module's."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.camera import distortion, geometry

from pipeline.core.block import normals

from pipeline.core.block import selfcal
from pipeline.core.block.dlt import jacobians as dlt_jacobians


def _block(per_camera, seed=3, adjusted=True):
    rng = np.random.default_rng(seed)
    m, n_pts = 4, 30
    X = rng.normal(0, 1, (n_pts, 3))
    a = []
    for s in range(m):
        centre = np.array([6 * np.cos(s), 6 * np.sin(s), 1.0 + 0.3 * s])
        T = geometry.rotation_looking_along(-centre, swing_rad=0.4 * s)
        a.append(geometry.dlt_from_physical(T, centre, 1.0 + 0.01 * s, 0.01 * s, -0.005 * s))
    a = np.array(a)
    station = np.repeat(np.arange(m), n_pts)
    point = np.tile(np.arange(n_pts), m)
    xy = np.concatenate([geometry.project_dlt(a[s], X) for s in range(m)]) + rng.normal(0, 1e-3, (m * n_pts, 2))
    L = np.broadcast_to(np.eye(2) * 300.0, (m * n_pts, 2, 2)).copy()
    terms = (0, 1, 2, 3, 4)
    cams = np.array([0, 0, 1, 1])
    held = np.zeros((2, 5))
    interior = np.tile([1.0, 0.0, 0.0], (m, 1))
    sig = None if per_camera else np.tile([0.01, 0.002, 0.003], (m, 1))
    model = selfcal.SelfCalibrationModel(xy, L, interior, 1e-2, cams, 2, terms, per_camera, held,
                                         priors=[(0, 0.01, 0.5)], interior_sigma=sig, adjusted=adjusted)
    topo = normals.Topology(station, point, m, n_pts, p=11, g=model.g)
    extra = np.zeros(model.g)
    extra[[model.term_column(k, t) for k in range(2) for t in terms]] = np.tile([0.05, -0.02, 0.01, 2e-3, -1e-3], 2)
    if per_camera:
        for k in range(2):
            extra[[model.interior_column(k, i) for i in range(3)]] = [1.0, 0.004, -0.003]
    return model, topo, a, X, extra


@pytest.mark.parametrize("adjusted", [True, False])
@pytest.mark.parametrize("per_camera", [True, False])
def test_image_jacobian_matches_central_differences(per_camera, adjusted):
    model, topo, a, X, extra = _block(per_camera, adjusted=adjusted)
    r, Jr, Jp = model.image_terms(a, X, extra, topo)
    h = 1e-7
    # station parameters of station 1, every global, point 5
    for i in range(11):
        da = np.zeros_like(a)
        da[1, i] = h
        num = -(model.image_terms(a + da, X, extra, topo)[0] - model.image_terms(a - da, X, extra, topo)[0]) / (2 * h)
        rows = topo.station == 1
        np.testing.assert_allclose(num[rows], Jr[rows, :, i], rtol=1e-5, atol=1e-6 * np.abs(Jr[:, :, i]).max())
    for k in range(model.g):
        de = np.zeros_like(extra)
        de[k] = h
        num = -(model.image_terms(a, X, extra + de, topo)[0] - model.image_terms(a, X, extra - de, topo)[0]) / (2 * h)
        np.testing.assert_allclose(num, Jr[:, :, 11 + k], rtol=1e-5, atol=1e-6 * max(np.abs(Jr[:, :, 11 + k]).max(), 1e-9))
    for i in range(3):
        dX = np.zeros_like(X)
        dX[5, i] = h
        num = -(model.image_terms(a, X + dX, extra, topo)[0] - model.image_terms(a, X - dX, extra, topo)[0]) / (2 * h)
        rows = topo.point == 5
        np.testing.assert_allclose(num[rows], Jp[rows, :, i], rtol=1e-5, atol=1e-8)


@pytest.mark.parametrize("per_camera", [True, False])
def test_constraint_normals_match_their_gradient(per_camera):
    """The constraint (and prior) normal terms are J^T J and -J^T f of the weighted constraint values."""
    model, topo, a, X, extra = _block(per_camera)
    station_N, station_b, reduced_N, reduced_b, ss = model.constraint_terms(a, extra, topo)
    R = reduced_N.copy()
    b = reduced_b.copy()
    m, p = topo.n_stations, 11
    for s in range(m):
        R[p * s:p * s + p, p * s:p * s + p] += station_N[s]
        b[p * s:p * s + p] += station_b[s]
    x0 = np.concatenate([a.ravel(), extra])

    def half_ss(x):
        aa = x[:p * m].reshape(m, p)
        return 0.5 * model.constraint_terms(aa, x[p * m:], topo)[4]

    h = 1e-6
    grad = np.array([(half_ss(x0 + h * e) - half_ss(x0 - h * e)) / (2 * h) for e in np.eye(len(x0))])
    np.testing.assert_allclose(-grad, b, rtol=1e-4, atol=1e-6 * np.abs(b).max())
    assert np.allclose(R, R.T)
    assert np.all(np.linalg.eigvalsh(R) > -1e-6 * np.abs(R).max())


def test_correction_equals_geometry_module():
    rng = np.random.default_rng(1)
    xy = rng.uniform(-0.3, 0.3, (50, 2))
    coef = np.array([0.05, -0.02, 0.01, 2e-3, -1e-3])
    d, _, _ = distortion.correction_and_derivatives(xy, np.full(50, 0.01), np.full(50, -0.02), np.tile(coef, (50, 1)))
    ref = distortion.correction(xy[:, 0], xy[:, 1], 0.01, -0.02, dict(zip(distortion.TERMS, coef)))
    np.testing.assert_allclose(d, ref, rtol=1e-13, atol=1e-16)


def test_adjusted_coordinates_satisfy_eq_3_1():
    """The adjusted image coordinates plus their correction are the projective ones (to rounding), and the
    residuals of the measured coordinates are what is left."""
    model, topo, a, X, extra = _block(False)
    r, _, _ = model.image_terms(a, X, extra, topo)
    xy_p, _, _ = dlt_jacobians(a[topo.station], X[topo.point])
    pp, _ = selfcal.principal_points(a)
    coef = model.coefficients(extra)[model.station_camera[topo.station]]
    l, d, _, _ = selfcal.adjusted_coordinates(model.xy, xy_p, pp[topo.station], coef)
    np.testing.assert_allclose(l + d, xy_p, rtol=0, atol=1e-13)  # to rounding: coordinates of order 1
    np.testing.assert_allclose(r, np.einsum("nij,nj->ni", model.whiten, model.xy - l), rtol=1e-12)


@pytest.mark.parametrize("adjusted", [True, False])
def test_score_at_the_truth(adjusted):
    """The estimating equations at the true parameters, averaged over noise: zero with eq. 3.1 on the
    adjusted coordinates; with the correction at the measured ones, the derivative by K1 (xbar r^2) is taken
    at noisy coordinates and correlates with the residual: its mean is 4 sigma^2 r^2 per image point (whitened),
    the errors-in-variables bias (docs/calibrate.md)."""
    model, topo, a, X, extra = _block(False, adjusted=adjusted)
    rng = np.random.default_rng(7)
    xy_p, _, _ = dlt_jacobians(a[topo.station], X[topo.point])
    pp, _ = selfcal.principal_points(a)
    pp = pp[topo.station]
    coef = model.coefficients(extra)[model.station_camera[topo.station]]
    truth = selfcal.adjusted_coordinates(xy_p, xy_p, pp, coef)[0]  # the error-free measured coordinates
    sigma, draws = 1.0 / 300.0, 6000  # the whitening of _block: 300 per unit
    col = 11 + model.term_column(0, 0)  # K1 of camera 0
    scores = np.empty(draws)
    for i in range(draws):
        model.xy = truth + rng.normal(0.0, sigma, truth.shape)
        r, J, _ = model.image_terms(a, X, extra, topo)
        scores[i] = np.sum(J[:, :, col] * r)
    se = scores.std() / np.sqrt(draws)
    xb, yb = (truth - pp).T
    cam0 = model.station_camera[topo.station] == 0
    # E[(xbar + e)((xbar + e)^2 + (ybar + f)^2) e] + the same in y = 4 sigma^2 r^2, whitened: 4 r^2 / 300^2 sigma^2
    predicted = -4.0 * np.sum(xb[cam0] ** 2 + yb[cam0] ** 2)
    assert abs(predicted) > 8 * se  # the test can tell the two apart
    expected = 0.0 if adjusted else predicted
    assert abs(scores.mean() - expected) < 4 * se, (scores.mean(), expected, se)
