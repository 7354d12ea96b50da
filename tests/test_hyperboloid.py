"""The hyperboloid of section 4 (pipeline/core/shell/hyperboloid.py): derivatives, starting values, the
Gauss-Helmert fit against truth, invariance under rigid motions, distances, convergence reports."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.core.shell import fit_kernels, hyperboloid as hb
from pipeline import simulate

SIGMA = 0.005  # m, per coordinate


def surface_points(params, n=2000, seed=0, z_range=(-70.0, 22.0)):
    """Points exactly on the hyperboloid ``params`` (object frame)."""
    rng = np.random.default_rng(seed)
    r, c = params[3], params[4]
    z = rng.uniform(*z_range, n)
    theta = rng.uniform(0, 2 * np.pi, n)
    rho = r * np.sqrt(1 + (z / c) ** 2)
    local = np.column_stack([rho * np.cos(theta), rho * np.sin(theta), z])
    T = hb.rotation_T(params[5], params[6])
    return local @ T + params[0:3]  # s = T (X - X0)  =>  X = T' s + X0


def iso(n, sigma=SIGMA):
    return np.broadcast_to(np.eye(3) * sigma ** 2, (n, 3, 3)).copy()


TRUE = np.array([12.0, -7.0, 78.0, 25.0, 56.04, 0.01, -0.02])


def numpy_condition(X, p):
    """Eq. 4.6 and its derivatives (eq. 4.9) written with numpy: the reference of the compiled kernels."""
    X0, r, c = p[0:3], p[3], p[4]
    S = X - X0
    n, dn_da, dn_do = hb.axis_derivatives(p)
    z = S @ n
    k = 1.0 + r * r / (c * c)
    e = np.einsum("ij,ij->i", S, S) - r * r - k * z * z
    B = 2.0 * S - 2.0 * k * z[:, None] * n
    A = np.column_stack([-B, -2.0 * r - 2.0 * r / (c * c) * z * z, 2.0 * r * r / c ** 3 * z * z,
                         -2.0 * k * z * (S @ dn_da), -2.0 * k * z * (S @ dn_do)])
    return e, B, A


def test_condition_derivatives_match_central_differences():
    X = surface_points(TRUE, 50) + np.random.default_rng(1).normal(0, 0.3, (50, 3))
    e, B, A = hb.condition(X, TRUE)
    h = 1e-6
    for k in range(7):
        dp = np.zeros(7)
        dp[k] = h
        num = (hb.condition(X, TRUE + dp)[0] - hb.condition(X, TRUE - dp)[0]) / (2 * h)
        np.testing.assert_allclose(num, A[:, k], rtol=1e-6, atol=1e-6 * np.abs(A[:, k]).max())
    for k in range(3):
        dX = np.zeros(3)
        dX[k] = h
        num = (hb.condition(X + dX, TRUE)[0] - hb.condition(X - dX, TRUE)[0]) / (2 * h)
        np.testing.assert_allclose(num, B[:, k], rtol=1e-6, atol=1e-6 * np.abs(B[:, k]).max())


def test_rotation_rows_are_the_axis():
    T = hb.rotation_T(0.3, -0.7)
    np.testing.assert_allclose(T @ T.T, np.eye(3), atol=1e-15)
    np.testing.assert_allclose(T[2], hb.axis_direction(0.3, -0.7))
    assert np.allclose(hb.angles_of_axis(T[2]), (0.3, -0.7))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_noise_free_points_in_any_orientation_give_the_surface(seed):
    rot = Rotation.random(random_state=seed)
    X = surface_points(TRUE, 500, seed)
    moved = rot.apply(X) + np.array([100.0, -50.0, 20.0]) * seed
    result = hb.fit(moved, iso(len(X)), up=rot.apply(hb.axis_direction(*TRUE[5:7])))
    assert abs(result.params[3] - 25.0) < 1e-8 and abs(result.params[4] - 56.04) < 1e-7
    np.testing.assert_allclose(result.params[0:3], rot.apply(TRUE[0:3]) + np.array([100.0, -50.0, 20.0]) * seed,
                               atol=1e-7)
    np.testing.assert_allclose(result.axis, rot.apply(hb.axis_direction(*TRUE[5:7])), atol=1e-10)
    assert result.sum_squares < 1e-12


def test_parameters_scatter_as_their_covariance():
    """Monte Carlo on a perfect surface: (estimate - truth) / sigma has unit RMS per parameter."""
    z = []
    for seed in range(40):
        X = surface_points(TRUE, 400, seed=100 + seed)
        noisy = X + np.random.default_rng(seed).normal(0, SIGMA, X.shape)
        result = hb.fit(noisy, iso(len(X)))
        z.append((result.params - TRUE) / np.sqrt(np.diag(result.cov)))
        assert 0.85 < result.sigma0 < 1.15
    rms = np.sqrt(np.mean(np.square(z), axis=0))
    # 40 samples: the RMS of a unit normal lies within [0.75, 1.25] with probability > 0.99
    assert np.all((rms > 0.75) & (rms < 1.25)), rms


def test_simulated_tower_within_three_sigma_of_the_fit_to_the_true_points():
    survey = simulate.simulate(simulate.cet_iasi_spec())
    P = survey.true_points[["X", "Y", "Z"]].to_numpy()
    best = hb.fit(P, iso(len(P)))  # the deformed tower's own best fit
    for seed in range(3):
        noisy = P + np.random.default_rng(seed).normal(0, SIGMA, P.shape)
        result = hb.fit(noisy, iso(len(P)))
        assert np.all(np.abs(result.params - best.params) < 3 * np.sqrt(np.diag(result.cov)))


def test_deviations_do_not_depend_on_the_object_frame():
    survey = simulate.simulate(simulate.cet_iasi_spec())
    P = survey.true_points[["X", "Y", "Z"]].to_numpy() + np.random.default_rng(3).normal(0, SIGMA, (932, 3))
    cov = iso(len(P)) * np.random.default_rng(4).uniform(0.5, 2.0, (len(P), 1, 1))

    def deviations(X, C, up):
        result = hb.fit(X, C, up=up)
        rho, z = hb.tower_coordinates(X, result.params)
        d, _, _ = hb.orthogonal_distance(rho, z, result.params[3], result.params[4])
        return d, z, hb.normal_deviation_sigma(X, C, result)

    base = deviations(P, cov, None)
    rot = Rotation.from_euler("xyz", [50, -120, 33], degrees=True)
    R = rot.as_matrix()
    moved = deviations(P @ R.T + np.array([4000.0, -2500.0, 300.0]), np.matmul(np.matmul(R, cov), R.T),
                       R @ np.array([0.0, 0.0, 1.0]))
    for a, b in zip(base, moved):
        assert np.max(np.abs(a - b)) < 1e-9  # m: 1e-6 mm
    # without a stated up: the sense that puts most of the shell below the throat
    default = deviations(P @ R.T + np.array([4000.0, -2500.0, 300.0]), np.matmul(np.matmul(R, cov), R.T), None)
    assert np.max(np.abs(default[1] - base[1])) < 1e-9


def test_orthogonal_distance_equals_a_dense_search():
    rng = np.random.default_rng(5)
    r, c = 25.0, 56.04
    z = rng.uniform(-70, 22, 200)
    rho = r * np.sqrt(1 + (z / c) ** 2) + rng.uniform(-3, 3, 200)
    d, _, conv = hb.orthogonal_distance(rho, z, r, c)
    assert conv.converged and conv.last_step < hb.DISTANCE_TOLERANCE
    t = np.linspace(-2.0, 1.0, 400_001)
    curve = np.column_stack([r * np.cosh(t), c * np.sinh(t)])
    for k in range(0, 200, 20):
        brute = np.min(np.hypot(curve[:, 0] - rho[k], curve[:, 1] - z[k]))
        assert abs(abs(d[k]) - brute) < 1e-6
    outside = rho > r * np.sqrt(1 + (z / c) ** 2)
    assert np.all((d > 0) == outside)
    # the radial deviation is larger than the normal one by 1 / cos(meridian slope)
    radial = hb.radial_deviation(rho, z, r, c)
    assert np.all(np.abs(radial) >= np.abs(d) - 1e-9)


def test_too_few_points_is_an_error():
    with pytest.raises(ValueError, match="cannot determine"):
        hb.fit(surface_points(TRUE, 7), iso(7))


def test_equals_odrpack_implicit_orthogonal_distance_regression():
    """ODRPACK95 (PyPI odrpack, implicit ODR with a full 3x3 weight per point) on the same points and
    weights: the same parameters to 1e-3 of their sigma."""
    odrpack = pytest.importorskip("odrpack")
    survey = simulate.simulate(simulate.cet_iasi_spec())
    P = survey.true_points[["X", "Y", "Z"]].to_numpy()
    rng = np.random.default_rng(8)
    # correlated, point-dependent covariances, as the calibrate stage gives
    L = rng.normal(0, 1, (len(P), 3, 3)) * 0.002 + np.eye(3) * 0.004
    cov = np.matmul(L, L.transpose(0, 2, 1))
    noisy = P + np.einsum("nij,nj->ni", np.linalg.cholesky(cov), rng.normal(0, 1, P.shape))
    ours = hb.fit(noisy, cov)

    # ODRPACK solves implicit models by a quadratic penalty on the condition: scaled to 1e3 times a
    # sigma-sized distance (e ~ 2 r d), the penalty holds the points on the surface to 1e-6 sigma
    # (unscaled, the points stay centimetres off the surface and the parameters a sigma away)
    k = 1e3 / (2 * 25.0 * 0.004)

    def f(x, beta):
        return k * hb.condition(x.T, beta)[0]

    def jac_beta(x, beta):
        return k * hb.condition(x.T, beta)[2].T

    def jac_x(x, beta):
        return k * hb.condition(x.T, beta)[1].T

    start = ours.params + np.array([0.05, -0.05, 0.1, 0.02, 0.1, 1e-4, -1e-4])
    res = odrpack.odr_fit(f, noisy.T, np.zeros(len(P)), start, weight_x=np.linalg.inv(cov).transpose(1, 2, 0),
                          task="implicit-ODR", jac_beta=jac_beta, jac_x=jac_x, sstol=1e-15, partol=1e-15,
                          maxit=200)
    assert res.success, res.stopreason
    sigma = np.sqrt(np.diag(ours.cov))
    assert np.all(np.abs(res.beta - ours.params) < 1e-3 * sigma), (res.beta - ours.params) / sigma
    assert abs(res.sum_square_delta / ours.sum_squares - 1) < 1e-5


def test_corrections_are_the_adjustments_and_with_isotropic_weights_the_orthogonal_distance():
    X = surface_points(TRUE, 300, seed=3) + np.random.default_rng(3).normal(0, 0.05, (300, 3))
    cov = iso(len(X))
    result = hb.fit(X, cov)
    v, conv = hb.corrections(X, cov, result.params)
    assert conv.converged and conv.last_step < hb.CORRECTION_TOLERANCE and conv.iterations <= 20
    np.testing.assert_allclose(v, result.corrections, atol=1e-9)
    rho, z = hb.tower_coordinates(X, result.params)
    d, _, _ = hb.orthogonal_distance(rho, z, result.params[3], result.params[4])
    e, _, _ = hb.condition(X, result.params)
    np.testing.assert_allclose(np.sign(e) * np.linalg.norm(v, axis=1), d, atol=1e-9)
    # with anisotropic weights the correction is not orthogonal: eq. 4.14 is then not the distance
    L = np.random.default_rng(4).normal(0, 0.5, (300, 3, 3)) * SIGMA + np.eye(3) * SIGMA
    aniso = np.matmul(L, L.transpose(0, 2, 1))
    w, _ = hb.corrections(X, aniso, result.params)
    assert np.max(np.abs(np.linalg.norm(w, axis=1) - np.abs(d))) > 1e-4


def test_convergence_is_reported():
    """The adjustment says whether it met its criterion and how large its last step was."""
    X = surface_points(TRUE, 500, seed=9) + np.random.default_rng(9).normal(0, SIGMA, (500, 3))
    done = hb.fit(X, iso(len(X)))
    assert done.convergence.converged and done.iterations == done.convergence.iterations < hb.MAX_ITERATIONS
    assert done.convergence.last_step < hb.TOLERANCE
    stopped = hb.fit(X, iso(len(X)), max_iterations=1)
    assert not stopped.convergence.converged
    assert stopped.iterations == 1 == stopped.convergence.max_iterations
    assert stopped.convergence.last_step > hb.TOLERANCE
    assert set(stopped.convergence.record()) == {"converged", "iterations", "max_iterations", "last_step",
                                                 "criterion"}
    # the iterations that stopped short report their last step too
    _, _, short = hb.orthogonal_distance(np.array([30.0, 26.0]), np.array([-40.0, 10.0]), 25.0, 56.04, iterations=1)
    assert not short.converged and short.last_step > hb.DISTANCE_TOLERANCE
    L = np.random.default_rng(4).normal(0, 0.5, (500, 3, 3)) * SIGMA + np.eye(3) * SIGMA
    _, short = hb.corrections(X, np.matmul(L, L.transpose(0, 2, 1)), done.params, iterations=1)
    assert not short.converged and short.last_step > hb.CORRECTION_TOLERANCE
    with pytest.raises(ValueError, match="at least 1"):
        hb.fit(X, iso(len(X)), max_iterations=0)


def test_compiled_sums_and_corrections_equal_the_numpy_condition():
    """The kernels' rotation of the covariances, condition (eq. 4.6, 4.9), normal sums (eq. 4.13), correction
    step (eq. 4.10, 4.12) and converged corrections against the same formulas written with numpy
    (:func:`numpy_condition`), at a linearisation away from the solution and with correlated covariances."""
    rng = np.random.default_rng(10)
    X = surface_points(TRUE, 300, seed=10) + rng.normal(0, SIGMA, (300, 3))
    L = rng.normal(0, 0.3, (300, 3, 3)) * SIGMA + np.eye(3) * SIGMA
    cov = np.matmul(L, L.transpose(0, 2, 1))
    p = hb.fit(X, cov).params + np.array([0.01, -0.02, 0.03, 0.01, -0.05, 1e-4, -2e-4])
    Xbar = X + rng.normal(0, SIGMA, X.shape)
    R = hb._frame(hb.axis_direction(0.3, -0.2))
    np.testing.assert_allclose(fit_kernels.rotated_covariances(R, cov), np.matmul(np.matmul(R, cov), R.T),
                               rtol=0, atol=1e-15 * np.abs(cov).max())
    e, B, A = numpy_condition(Xbar, p)
    for compiled, reference in zip(hb.condition(Xbar, p), (e, B, A)):
        np.testing.assert_allclose(compiled, reference, rtol=1e-12, atol=1e-12 * np.abs(reference).max())
    w = e + np.einsum("ij,ij->i", B, X - Xbar)
    SB = np.einsum("nij,nj->ni", cov, B)
    G = np.einsum("ij,ij->i", B, SB)
    N, C = hb._normal_sums(X, Xbar, cov, p)
    np.testing.assert_allclose(N, (A / G[:, None]).T @ A, rtol=1e-12)
    np.testing.assert_allclose(C, (A / G[:, None]).T @ w, rtol=1e-10, atol=1e-12 * np.abs(C).max())
    delta = -np.linalg.solve(N, C)
    lam = -(w + A @ delta) / G
    moved = Xbar.copy()
    ss = hb._correct(X, moved, cov, p, delta)
    np.testing.assert_allclose(moved, X + SB * lam[:, None], rtol=0, atol=1e-12)
    assert ss == pytest.approx(np.sum(lam * lam * G), rel=1e-12)
    v, conv = hb.corrections(X, cov, p)
    assert conv.converged
    np.testing.assert_allclose(hb.condition(X + v, p)[0], 0.0, atol=1e-9)  # m^2: on the surface
    # the smallest v'Wv that does so: v is along Sigma B' at the corrected point
    _, Bv, _ = hb.condition(X + v, p)
    SBv = np.einsum("nij,nj->ni", cov, Bv)
    np.testing.assert_allclose(np.cross(v, SBv), 0.0, atol=1e-9 * np.abs(v).max() * np.abs(SBv).max())
