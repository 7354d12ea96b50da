"""The shape's sigmas with what the targets share (pipeline.core.shell.correlated, shell_precision): Monte Carlo.

A small tower (24 meridians x 12 rings, a 150 mm bulge that the reference leaves out, the lean of cet-iasi) in a
levelled control frame; the targets' errors are drawn from a known covariance of the kind a block has: each
target's own anisotropic 3x3 block, a few smooth patterns of the network (a flare of the meridians, a bending, an
ovalization of the errors), the block's scale and its tilt against the control.  Over many draws the spread of every estimate
about the same estimator's noise-free value must be the sigma the fit states (the stated sigmas barely vary
between draws: their RMS is used).  With N draws the ratio of a standard deviation to its true value scatters
by 1 / sqrt(2 N): 7 % at N = 100, so the 20 % band of the issue is about three of those.
"""

from __future__ import annotations

import copy
import dataclasses

import numba
import numpy as np
import pandas as pd
import pytest

from conftest import FILM_PROJECT, design_toml
from pipeline import simulate
from pipeline.core.shell.correlated import TargetCovariance
from pipeline.stages import fit
from test_fit import FIT_TOML, settings_from

DRAWS = 100
BAND = 0.2  # the 20 %: about three standard errors of a standard deviation from 100 draws
SCALE_PPM = 300.0  # the block's scale sigma
TILT_RAD = 1.5e-4  # its tilt against the control, about each horizontal axis
OWN_MM = (12.0, 6.0, 4.0)  # a target's own sigmas: along its depth (towards the axis), across, along the height


def small_tower():
    spec = dataclasses.replace(simulate.cet_iasi_spec(), n_meridians=24, n_rings=12, n_missing=0,
                               keep=("M01R06",),
                               deformation=dataclasses.replace(
                                   simulate.NO_DEFORMATION, lean_mm_per_m=0.6, lean_azimuth_deg=130.0,
                                   bulges=(simulate.Bulge(45.0, 30.0, 150.0, 8.0),)))
    return simulate._targets(spec, np.random.default_rng(0))


def known_covariance(P: np.ndarray) -> TargetCovariance:
    """Own blocks elongated towards the axis; shared modes: three smooth patterns, the scale, the tilt."""
    n = len(P)
    radial = P[:, :2] / np.linalg.norm(P[:, :2], axis=1, keepdims=True)
    e_r = np.column_stack([radial, np.zeros(n)])
    e_t = np.column_stack([-radial[:, 1], radial[:, 0], np.zeros(n)])
    e_z = np.tile([0.0, 0.0, 1.0], (n, 1))
    sig = np.array(OWN_MM) * 1e-3
    E = np.stack([e_r, e_t, e_z], axis=2)  # columns: the target's own axes
    own = np.einsum("nik,k,njk->nij", E, sig ** 2, E)
    h = (P[:, 2] - P[:, 2].mean()) / np.ptp(P[:, 2])
    az = np.arctan2(P[:, 0], P[:, 1])
    centre = P.mean(0)
    modes = [e_r * (8e-3 * h)[:, None],  # a flare of the meridians
             e_r * (6e-3 * np.cos(az) * h)[:, None],  # a bending
             e_r * (5e-3 * np.cos(2 * az))[:, None],  # an ovalization of the errors
             (P - centre) * SCALE_PPM * 1e-6]  # the scale
    for axis in (np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])):  # the tilt against the control
        modes.append(np.cross(axis, P - centre) * TILT_RAD)
    U = np.stack(modes, axis=2)
    return TargetCovariance(own=own, modes=U, signs=np.ones(U.shape[2]))


def draw(P: np.ndarray, cov: TargetCovariance, rng) -> np.ndarray:
    L = np.linalg.cholesky(cov.own)
    return (P + np.einsum("nij,nj->ni", L, rng.standard_normal(P.shape))
            + np.einsum("nik,k->ni", cov.modes, rng.standard_normal(cov.n_modes)))


def inputs_for(X, names, blocks, cov, settings):
    frame = pd.DataFrame({"point": names, "X": X[:, 0], "Y": X[:, 1], "Z": X[:, 2], "n_rays": 4})
    for name, (i, j) in {"cov_XX": (0, 0), "cov_XY": (0, 1), "cov_XZ": (0, 2), "cov_YY": (1, 1),
                         "cov_YZ": (1, 2), "cov_ZZ": (2, 2)}.items():
        frame[name] = blocks[:, i, j]
    return {"points": frame, "stations": pd.DataFrame({"station": [], "Xc": [], "Yc": [], "Zc": []}),
            "datum_kind": "control", "settings": settings, "design_table": None, "covariance": cov,
            "datum_covariance": {"scale_sigma_ppm": SCALE_PPM}}


@pytest.fixture(scope="module")
def monte_carlo(tmp_path_factory):
    settings = settings_from(tmp_path_factory.mktemp("p"), FILM_PROJECT + design_toml()
                             + FIT_TOML.replace("M01R13", "M01R06"))
    truth = small_tower()
    P, names = truth[["X", "Y", "Z"]].to_numpy(), truth["point"].to_numpy()
    cov = known_covariance(P)
    blocks = cov.blocks()
    exact = fit.run(inputs_for(P, names, blocks, cov, settings))
    assert len(exact["shape"]["deformation_zones"]) == 1  # the bulge, left out of the reference
    assert exact["shape"]["reference"]["points_in_fit"] < len(P)
    rng = np.random.default_rng(2027)
    rows = []
    for _ in range(DRAWS):
        out = fit.run(inputs_for(draw(P, cov, rng), names, blocks, cov, settings))
        s, dev = out["shape"], out["deviations"]
        design_error = (dev["design_deviation_mm"].to_numpy(float)
                        - exact["deviations"]["design_deviation_mm"].to_numpy(float))
        rows.append({"r": s["r"], "sigma_r": s["sigma_r"], "c": s["c"], "sigma_c": s["sigma_c"],
                     "tilt": np.array(s["axis_tilt"]["lean_vector_mm_per_m"]),
                     "tilt_cov": np.array(s["axis_tilt"]["lean_covariance"]),
                     "shared": design_error[~dev["excluded"].to_numpy()].mean(),
                     "sigma_shared": s["precision"]["shared_deviation_sigma_mm"],
                     "z": design_error / dev["sigma_design_deviation_mm"].to_numpy(float)})
    return exact, rows


def ratio(errors: np.ndarray, sigmas: np.ndarray) -> float:
    return float(np.sqrt(np.mean(errors ** 2)) / np.sqrt(np.mean(sigmas ** 2)))


def test_the_spread_of_r_and_c_is_their_sigma(monte_carlo):
    exact, rows = monte_carlo
    for name in ("r", "c"):
        errors = np.array([row[name] for row in rows]) - exact["shape"][name]
        q = ratio(errors, np.array([row[f"sigma_{name}"] for row in rows]))
        assert 1 - BAND <= q <= 1 + BAND, (name, q)


def test_the_spread_of_the_lean_is_its_sigma(monte_carlo):
    exact, rows = monte_carlo
    errors = np.array([row["tilt"] for row in rows]) - np.array(exact["shape"]["axis_tilt"]["lean_vector_mm_per_m"])
    C = np.mean([row["tilt_cov"] for row in rows], axis=0)
    for k in range(2):
        q = ratio(errors[:, k], np.full(len(rows), np.sqrt(C[k, k])))
        assert 1 - BAND <= q <= 1 + BAND, (k, q)
    assert np.sqrt(np.trace(C) / 2) < 0.5  # the goal for sigma_tilt, with a tilt of the control in it


def test_the_shared_part_of_the_design_deviations_is_its_sigma(monte_carlo):
    """The mean error of the design deviations (what every target shares: scale, tilt, the network's patterns)
    spreads as stated; without the modes it would be stated some ten times too small."""
    _, rows = monte_carlo
    q = ratio(np.array([row["shared"] for row in rows]), np.array([row["sigma_shared"] for row in rows]))
    assert 1 - BAND <= q <= 1 + BAND, q


def test_every_design_deviation_within_its_sigma(monte_carlo):
    _, rows = monte_carlo
    z = np.concatenate([row["z"] for row in rows])
    assert 0.9 <= np.sqrt(np.mean(z ** 2)) <= 1.1  # 28,800 values, but correlated within a draw


def test_the_propagation_is_the_dense_one(monkeypatch):
    """Propagation's variances (of a sparse W and of rows of targets and weights, on any number of threads) and
    covariance and the gain's covariance against the dense product
    W L Sigma L' W' on a small random case (own blocks, modes of both signs, a rank-one gain per target)."""
    from pipeline.core.shell import correlated as co

    rng = np.random.default_rng(4)
    n, q, m = 30, 7, 5
    A = rng.normal(size=(n, 3, 3))
    own = A @ A.transpose(0, 2, 1) + 0.1 * np.eye(3)
    U = rng.normal(size=(n, 3, m))
    signs = np.array([1.0, 1.0, 1.0, 1.0, -1.0])
    U[:, :, 4] *= 0.05  # the negative mode small: Sigma stays positive definite
    cov = co.TargetCovariance(own=own, modes=U, signs=signs)
    u, B = rng.normal(size=(n, q)), rng.normal(size=(n, 3))
    field = co.LinearField(b=rng.normal(size=(n, 3)), a=rng.normal(size=(n, q)))
    g = co.gain(u, B, cov)
    Sigma = np.zeros((3 * n, 3 * n))
    for j in range(n):
        Sigma[3 * j:3 * j + 3, 3 * j:3 * j + 3] = own[j]
    Uf = U.reshape(3 * n, m)
    Sigma += (Uf * signs) @ Uf.T
    K = np.zeros((q, 3 * n))
    for j in range(n):
        K[:, 3 * j:3 * j + 3] = np.outer(u[j], B[j])
    L = field.a @ K
    for j in range(n):
        L[j, 3 * j:3 * j + 3] += field.b[j]
    np.testing.assert_allclose(g.cov, K @ Sigma @ K.T, rtol=1e-10, atol=1e-10)
    W = rng.normal(size=(4, n)) * (rng.random((4, n)) < 0.3)
    dense = W @ L @ Sigma @ L.T @ W.T
    propagation = co.Propagation(field, cov, g)
    np.testing.assert_allclose(propagation.covariance(W), dense, rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(propagation.variances(W), np.diag(dense), rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(propagation.variances(), np.diag(L @ Sigma @ L.T), rtol=1e-10)
    # rows as targets and weights (a gauge's five), a target twice in a row (the centre at a gauge end)
    idx, w = rng.integers(0, n, (6, 5)), rng.normal(size=(6, 5))
    idx[:, 3] = idx[:, 0]
    W_rows = np.zeros((6, n))
    np.add.at(W_rows, (np.repeat(np.arange(6), 5), idx.ravel()), w.ravel())
    rows = propagation.row_variances(idx, w)
    np.testing.assert_allclose(rows, np.diag(W_rows @ L @ Sigma @ L.T @ W_rows.T), rtol=1e-10, atol=1e-9)
    monkeypatch.setattr(numba, "get_num_threads", lambda: 4)  # the rows in four ranges (PARALLEL_JIT): the same
    np.testing.assert_array_equal(propagation.row_variances(idx, w), rows)
    np.testing.assert_allclose(co.quadratic(field.b, own, B), np.einsum("ni,nij,nj->n", field.b, own, B))
