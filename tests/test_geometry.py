"""Camera geometry: eq. 2.1 against the DLT of eq. 2.2/2.3 and back (eq. 3.10-3.12), distortion of eq. 3.1."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.camera import distortion, geometry


def random_camera(rng):
    view = rng.normal(size=3)
    view[2] = abs(view[2]) * 0.3
    T = geometry.rotation_looking_along(view, swing_rad=rng.uniform(-0.5, 0.5))
    centre = rng.uniform(-50, 50, size=3)
    return T, centre, rng.uniform(20, 500), rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5)


def test_rotation_is_proper_and_looks_along_view():
    T = geometry.rotation_looking_along([0.0, 1.0, 0.0])
    assert np.allclose(T @ T.T, np.eye(3)) and np.linalg.det(T) == pytest.approx(1.0)
    # a point ahead and to the right (east) and above images at x > 0, y > 0 (x right, y up)
    xy, den = geometry.project_physical(np.array([[2.0, 10.0, 1.0]]), T, np.zeros(3), 100.0, 0.0, 0.0)
    assert den[0] < 0 and xy[0, 0] == pytest.approx(20.0) and xy[0, 1] == pytest.approx(10.0)


def test_dlt_reproduces_collinearity_and_recovers_orientation():
    rng = np.random.default_rng(4)
    for _ in range(20):
        T, centre, c, xp, yp = random_camera(rng)
        view = -T[2]
        pts = centre + 80 * view + rng.normal(scale=10, size=(50, 3))
        a = geometry.dlt_from_physical(T, centre, c, xp, yp)
        xy, _ = geometry.project_physical(pts, T, centre, c, xp, yp)
        assert np.allclose(geometry.project_dlt(a, pts), xy, atol=1e-10)
        back = geometry.physical_from_dlt(a)
        assert back["c"] == pytest.approx(c, rel=1e-10) and back["cy"] == pytest.approx(c, rel=1e-10)
        assert back["xp"] == pytest.approx(xp, abs=1e-9) and back["yp"] == pytest.approx(yp, abs=1e-9)
        assert np.allclose(back["centre"], centre, atol=1e-8) and np.allclose(back["T"], T, atol=1e-10)


def test_terrestrial_angles():
    view = np.array([np.cos(0.2) * np.sin(1.0), np.cos(0.2) * np.cos(1.0), np.sin(0.2)])
    az, el, swing = geometry.terrestrial_angles(geometry.rotation_looking_along(view, swing_rad=0.05))
    assert (az, el, swing) == pytest.approx((1.0, 0.2, 0.05))


def test_distort_inverts_the_correction_of_eq_3_1():
    rng = np.random.default_rng(1)
    ideal = rng.uniform(-80, 80, size=(200, 2))
    coeffs = {"K1": 1.2e-8, "K2": -3e-13, "K3": 1e-18, "P1": 2e-7, "P2": -1e-7}
    measured = distortion.distort(ideal, 0.01, -0.02, coeffs)
    corr = distortion.correction(measured[:, 0], measured[:, 1], 0.01, -0.02, coeffs)
    assert np.abs(measured + corr - ideal).max() < 1e-12
    # hand check of the radial term at xbar = 100, ybar = 0: 1.2e-8 * 100^3 = 0.012 mm
    dx, dy = distortion.correction(np.array([100.0]), np.array([0.0]), 0.0, 0.0, {"K1": 1.2e-8})[0]
    assert dx == pytest.approx(0.012) and dy == 0.0


def test_px_mm_round_trip():
    col, row = geometry.mm_to_px(*geometry.px_to_mm([0.0, 123.25], [4000.0, 17.5], 0.0039, (6000, 4000)),
                                 0.0039, (6000, 4000))
    assert np.allclose(col, [0.0, 123.25]) and np.allclose(row, [4000.0, 17.5])


def test_intersection_of_no_rays_is_empty_not_a_crash():
    """A block grown from a wrong pair can lose every usable ray: nothing intersected, no exception."""
    from pipeline.core.block.orientation.resection import triangulate_rays

    X, ok = triangulate_rays(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int64), 4)
    assert X.shape == (4, 3) and np.isnan(X).all() and not ok.any()
