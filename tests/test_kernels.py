"""The compiled kernels (``pipeline.core.block.kernels``) against the numpy reference implementations they
replace: the same residuals and Jacobians to rounding, in every mode of the self-calibrating model
(adjusted or measured coordinates, per-camera or per-station interior, two cameras, a subset of the
terms), with correlated whitening, and with image points where Newton's method for the adjusted
coordinates backs off (far outside the image).  The kernels are compared writing double Jacobians; what the
adjustments store (``dlt.JACOBIAN_DTYPE``, single) is those rounded once."""

from __future__ import annotations

import numba
import numpy as np
import pytest

from pipeline.core.block import dlt, normals
from test_selfcal_model import _block


def _assert_same(got, want):
    for g, w, name in zip(got, want, ("r", "Jr", "Jp")):
        assert g.shape == w.shape, name
        scale = max(np.abs(w).max(), 1e-300)
        np.testing.assert_allclose(g, w, rtol=1e-11, atol=1e-13 * scale, err_msg=name)


def _in_double(model, a, X, extra, topo):
    """The kernel's residuals and Jacobians written into double arrays (the numpy references' precision)."""
    q = 11 if type(model) is dlt.DLTModel else model.p + model.g
    return model.image_terms(a, X, extra, topo, out=dlt.image_arrays(topo.n_obs, q, np.float64))


def _correlated_whitening(n, rng):
    A = rng.normal(0, 1, (n, 2, 2)) * 30 + np.eye(2) * 300.0
    A[:, 0, 1] = 0.0  # lower triangular: an inverse Cholesky factor
    return A


@pytest.mark.parametrize("adjusted", [True, False])
@pytest.mark.parametrize("per_camera", [True, False])
def test_selfcal_kernel_matches_numpy(per_camera, adjusted):
    model, topo, a, X, extra = _block(per_camera, adjusted=adjusted)
    rng = np.random.default_rng(11)
    model.whiten = _correlated_whitening(len(model.xy), rng)
    got = _in_double(model, a, X, extra, topo)
    want = model.image_terms_numpy(a, X, extra, topo)
    _assert_same(got, want)
    assert np.abs(want[1][:, :, 11:]).max() > 0  # the global columns are exercised


def test_selfcal_kernel_with_a_subset_of_terms_and_strong_distortion():
    model, topo, a, X, extra = _block(True, adjusted=True)
    model.terms = (0, 3)
    model.block = len(model.terms) + 3
    model.g = model.block * model.n_cameras
    model.held[:, 1] = 0.08  # K2 held at a value of its own
    topo = normals.Topology(topo.station, topo.point, topo.n_stations, topo.n_points, p=11, g=model.g)
    extra = np.zeros(model.g)
    for k in range(2):
        extra[model.term_column(k, 0)] = 0.4  # strong: Newton's method takes several steps
        extra[model.term_column(k, 3)] = 0.01
        extra[[model.interior_column(k, i) for i in range(3)]] = [1.0, 0.01, -0.02]
    _assert_same(_in_double(model, a, X, extra, topo), model.image_terms_numpy(a, X, extra, topo))


def test_selfcal_kernel_where_newton_backs_off():
    """Points far outside the image, where eq. 3.1 has no inverse near them (a gross error's
    intersection): both implementations keep the same last iterate."""
    model, topo, a, X, extra = _block(True, adjusted=True)
    model.xy = model.xy.copy()
    model.xy[::7] *= 40.0
    extra[[model.term_column(k, 0) for k in range(2)]] = -0.6
    got = _in_double(model, a, X, extra, topo)
    want = model.image_terms_numpy(a, X, extra, topo)
    _assert_same(got, want)


def test_dlt_kernel_matches_numpy():
    model, topo, a, X, extra = _block(True)
    rng = np.random.default_rng(5)
    plain = dlt.DLTModel(model.xy, _correlated_whitening(len(model.xy), rng), model.interior, 1e-2)
    _assert_same(_in_double(plain, a, X, np.zeros(0), topo), plain.image_terms_numpy(a, X, np.zeros(0), topo))


def test_the_stored_jacobians_are_the_double_ones_rounded_once():
    """What the adjustments store (dlt.JACOBIAN_DTYPE, single precision) is every double entry rounded once, the
    residuals double and the same bits."""
    model, topo, a, X, extra = _block(False, adjusted=True)
    plain = dlt.DLTModel(model.xy, _correlated_whitening(len(model.xy), np.random.default_rng(5)), model.interior,
                         1e-2)
    assert dlt.JACOBIAN_DTYPE == np.float32
    for m, e in ((model, extra), (plain, np.zeros(0))):
        stored, double = m.image_terms(a, X, e, topo), _in_double(m, a, X, e, topo)
        assert stored[0].dtype == np.float64 and stored[1].dtype == stored[2].dtype == np.float32
        np.testing.assert_array_equal(stored[0], double[0])
        np.testing.assert_array_equal(stored[1], double[1].astype(np.float32))
        np.testing.assert_array_equal(stored[2], double[2].astype(np.float32))


@pytest.mark.parametrize("parts", [2, 5])
def test_the_linearisations_are_bit_identical_in_any_number_of_parts(parts, monkeypatch):
    """The observations split into one range per thread (``PARALLEL_JIT``): every entry the one-thread kernel
    writes, whatever the split (tests/test_normals.py holds the reduction to the same)."""
    model, topo, a, X, extra = _block(True, adjusted=True)
    plain = dlt.DLTModel(model.xy, _correlated_whitening(len(model.xy), np.random.default_rng(5)), model.interior,
                         1e-2)
    monkeypatch.setattr(numba, "get_num_threads", lambda: 1)
    one = model.image_terms(a, X, extra, topo), plain.image_terms(a, X, np.zeros(0), topo)
    monkeypatch.setattr(numba, "get_num_threads", lambda: parts)
    many = model.image_terms(a, X, extra, topo), plain.image_terms(a, X, np.zeros(0), topo)
    for got, want in zip(many, one):
        for g, w in zip(got, want):
            np.testing.assert_array_equal(g, w)
