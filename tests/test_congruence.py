"""The congruence test of two epochs (pipeline.core.epochs.congruence) on simulated target fields with known
truth: the false-alarm rate of the global test is its alpha, moved targets are found and the rest kept as
the datum, and the displacements' sigmas are honest."""

from __future__ import annotations

import numpy as np
import scipy.stats

from pipeline.core.epochs import congruence


def hyperboloid_targets(rng, n_meridians=24, n_rings=10, r=25.0, c=56.0):
    az = np.radians(np.arange(n_meridians) * 360.0 / n_meridians)
    z = np.linspace(-68.0, 20.0, n_rings)
    A, Z = np.meshgrid(az, z)
    rho = r * np.sqrt(1 + (Z / c) ** 2)
    X = np.column_stack([(rho * np.sin(A)).ravel(), (rho * np.cos(A)).ravel(), Z.ravel()])
    # outward normal of rho^2/r^2 - z^2/c^2 = 1: (x / r^2, y / r^2, -z / c^2), normalised
    g = np.column_stack([X[:, 0] / r ** 2, X[:, 1] / r ** 2, -X[:, 2] / c ** 2])
    return X, g / np.linalg.norm(g, axis=1, keepdims=True)


def random_covariances(rng, n, sigma_range=(0.008, 0.02)):
    """Anisotropic 3x3 covariances (m^2), random axes."""
    Q, _ = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    sig = rng.uniform(*sigma_range, size=(n, 3))
    return np.einsum("nij,nj,nkj->nik", Q, sig ** 2, Q)


def observe(rng, X, cov, motion=None):
    noise = np.einsum("nij,nj->ni", np.linalg.cholesky(cov), rng.normal(size=X.shape))
    out = X + noise
    if motion is not None:  # the later epoch in a frame of its own
        angle, axis, shift = motion
        K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        R = np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K
        out, cov = out @ R.T + shift, np.einsum("ij,njk,lk->nil", R, cov, R)
    return out, cov


FRAME = (0.01, np.array([0.3, -0.2, 0.93]) / np.linalg.norm([0.3, -0.2, 0.93]), np.array([1.5, -0.7, 0.2]))


def epochs(rng, moved=(), amount=0.0):
    X, normals = hyperboloid_targets(rng)
    C1, C2 = random_covariances(rng, len(X)), random_covariances(rng, len(X))
    truth = np.zeros_like(X)
    truth[list(moved)] = amount * normals[list(moved)]
    X1, _ = observe(rng, X, C1)
    X2, C2r = observe(rng, X + truth, C2, FRAME)
    return (congruence.Epoch(X1, C1, 1.0, 4000.0), congruence.Epoch(X2, C2r, 1.0, 4000.0), truth, normals)


def test_the_global_test_holds_its_false_alarm_rate():
    rng = np.random.default_rng(5)
    alpha, trials = 0.05, 300
    alarms = sum(not congruence.compare(*epochs(rng)[:2], alpha=alpha).congruent for _ in range(trials))
    low, high = scipy.stats.binom.ppf([0.001, 0.999], trials, alpha)
    assert low <= alarms <= high, alarms


def test_moved_targets_are_found_and_the_rest_is_the_datum():
    rng = np.random.default_rng(7)
    moved = tuple(range(40, 52))  # half a ring: a local bulge of 150 mm, beyond the MDD (about 0.1 m)
    early, late, truth, normals = epochs(rng, moved, 0.15)
    result = congruence.compare(early, late, alpha=0.001, alpha0=0.001)
    assert not result.congruent
    assert set(moved) <= set(result.removed) and not result.datum[list(moved)].any()
    assert result.datum.sum() >= len(result.datum) - len(moved) - 3  # at most a few stable ones lost
    assert result.significant[list(moved)].all()
    assert result.significant[result.datum].sum() <= 3
    dn, sigma_n, mdd = congruence.normal_components(result, normals, 0.001, 0.8)
    z = (dn - np.einsum("ni,ni->n", truth, normals)) / sigma_n
    assert abs(np.std(z) - 1.0) < 0.15 and abs(np.mean(z)) < 0.2  # 240 targets: sigmas honest
    assert np.all(mdd > 3 * sigma_n) and np.all(mdd < 6 * sigma_n)


def test_given_stable_targets_are_the_first_datum():
    rng = np.random.default_rng(8)
    early, late, truth, normals = epochs(rng, tuple(range(100, 140)), 0.15)  # beyond the MDD (about 0.1 m)
    stable = np.zeros(len(early.X), bool)
    stable[:60] = True
    result = congruence.compare(early, late, stable=stable)
    assert result.congruent and (result.datum == stable).all()
    assert result.significant[100:140].mean() > 0.9


def smooth_modes(X, k, amplitude, rng):
    """(n, 3, k) smooth error patterns of a block (quadratic in the position: no similarity can take them
    up; random mixtures), each of RMS ``amplitude`` per coordinate: what a network's weak shape modes
    look like."""
    x = (X - X.mean(0)) / np.abs(X - X.mean(0)).max(0)
    basis = np.column_stack([x ** 2, x[:, [0]] * x[:, [2]], x[:, [1]] * x[:, [2]], x[:, [0]] * x[:, [1]]])
    V = np.einsum("nb,bdk->ndk", basis, rng.normal(size=(basis.shape[1], 3, k)))
    return V * amplitude / np.sqrt(np.mean(V ** 2, axis=(0, 1)))


def epochs_with_modes(rng, k=6, amplitude=0.03):
    """Two epochs whose errors are per-target noise plus a few shared smooth modes (known to the test)."""
    X, _ = hyperboloid_targets(rng)
    D1, D2 = random_covariances(rng, len(X), (0.004, 0.008)), random_covariances(rng, len(X), (0.004, 0.008))
    V1, V2 = smooth_modes(X, k, amplitude, rng), smooth_modes(X, k, amplitude, rng)
    X1, _ = observe(rng, X + np.einsum("nik,k->ni", V1, rng.normal(size=k)), D1)
    X2, _ = observe(rng, X + np.einsum("nik,k->ni", V2, rng.normal(size=k)), D2)
    full = [D + np.einsum("nik,njk->nij", V, V) for D, V in ((D1, V1), (D2, V2))]
    return X1, X2, full, (V1, V2)


def test_shared_modes_keep_the_global_test_at_its_level():
    """Errors shared by all targets of an epoch (a block's shape modes): with the modes given, T scatters as
    F(h, f) says and the false-alarm rate is alpha; with each target's 3x3 covariance alone (the modes' part
    in it, the correlations left out), a mode counts as hundreds of independent errors: T scatters several
    times wider and the test fails more often than alpha."""
    rng = np.random.default_rng(11)
    alpha, trials = 0.05, 150
    T = {"with": [], "without": []}
    alarms = {"with": 0, "without": 0}
    for _ in range(trials):
        X1, X2, (C1, C2), (V1, V2) = epochs_with_modes(rng)
        for key, modes in (("with", (V1, V2)), ("without", (None, None))):
            r = congruence.compare(congruence.Epoch(X1, C1, 1.0, 4000.0, modes[0]),
                                   congruence.Epoch(X2, C2, 1.0, 4000.0, modes[1]), alpha=alpha)
            T[key].append(r.first_statistic)
            alarms[key] += not r.congruent
    h = r.first_dof
    expected = np.sqrt(2.0 / h + 2.0 / 8000.0)  # the standard deviation of F(h, f) near 1
    low, high = scipy.stats.binom.ppf([0.001, 0.999], trials, alpha)
    assert low <= alarms["with"] <= high, alarms
    assert 0.75 < np.std(T["with"]) / expected < 1.3
    assert np.std(T["without"]) > 2.5 * expected and alarms["without"] > high, (np.std(T["without"]), alarms)
