"""The synthetic photographs of circular targets (pipeline/core/measure/synthetic.py) against independent truths.

Three oracles, none of them the renderer's back-projection:

- the exact area of a circle in each pixel (closed-form integrals), for a disc seen square on;
- the conic of a circle's image through the plane's homography (its centre, axes and area), for a tilted disc,
  and the closed form of the perspective eccentricity of a tilted disc on the optical axis;
- the forward distortion (``distortion.distort``) and the area element of eq. 3.1, for a distorted image.

The coverage-weighted centroid over pixel centres is not the centroid of the covered area even for exact
coverage: each covered piece of a rim pixel is counted at the pixel's centre.  For an ellipse of centre
``x0`` and semi-extent ``sigma`` along x that bias is exactly (the sawtooth ``1/2 - frac(x)`` in a Fourier
series, the ellipse's Fourier transform a Bessel function) ``sum_k sin(2 pi k x0) J1(2 pi k sigma) /
(pi^2 k^2 sigma)``, at most ``zeta(5/2) / (pi^3 sigma^1.5)`` (:func:`digitisation_bias`).  The tests predict
the centroid with it, so that what is left is the renderer's own error.

That error is bounded by the rim's curvature inside a sub-square of side ``h = 1/n_sub`` px: the true rim
departs from the tangent line the sub-square is cut by at most ``kappa h^2 / 2``, an area of at most
``kappa h^3 / sqrt(2)`` per sub-square, over the ``sqrt(2) P / h`` sub-squares along a rim of length P: an
area error ``E <= P kappa_max h^2``, a centroid error ``<= E (a + 1) / A`` (:func:`render_bounds`).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import j1, zeta

from pipeline.core.camera import distortion, geometry
from pipeline.core.measure import synthetic

PIXEL = 0.005  # mm
C = 20.0  # mm: 4000 px of principal distance
SIZE = (160, 120)  # W, H px
LOOK_NORTH = geometry.rotation_looking_along([0.0, 1.0, 0.0])  # right = +X, up = +Z, view = +Y
DIGITAL = {"K1": 8.0e-5, "K2": -1.5e-7, "K3": 0.0, "P1": 4.0e-6, "P2": -3.0e-6}  # the simulator's 24 mm lens


def camera(T=LOOK_NORTH, size=SIZE, pixel=PIXEL, c=C, xp=0.0, yp=0.0, coefficients=None):
    return synthetic.PlateCamera(size, pixel, np.asarray(T, float), np.zeros(3), c, xp, yp, coefficients or {})


def photograph(cam, points, normals, diameters, **kw):
    return synthetic.render_photograph(image_size=cam.image_size, pixel_size=cam.pixel_size, T=cam.T,
                                       centre=cam.centre, c=cam.c, xp=cam.xp, yp=cam.yp,
                                       coefficients=cam.coefficients, points=points, normals=normals,
                                       diameters=diameters, **kw)


def pixel_centroid(weights):
    """(col, row) of the weights' centroid over the pixel centres, and their sum."""
    rows, cols = np.mgrid[0:weights.shape[0], 0:weights.shape[1]] + 0.5
    total = weights.sum()
    return np.array([(weights * cols).sum(), (weights * rows).sum()]) / total, total


def digitisation_bias(x0, sigma, terms=4000):
    """(2,) exact bias of the coverage-weighted centroid over pixel centres of an ellipse (module docstring)."""
    k = np.arange(1, terms + 1)
    return np.array([np.sum(np.sin(2 * np.pi * k * x0[i]) * j1(2 * np.pi * k * sigma[i]) / k ** 2)
                     / (np.pi ** 2 * sigma[i]) for i in range(2)])


def render_bounds(semi_axes, n_sub=synthetic.SUBSAMPLES):
    """Bounds on the renderer's area error (px^2) and centroid error (px) for an ellipse (module docstring)."""
    a, b = max(semi_axes), min(semi_axes)
    perimeter = np.pi * (3 * (a + b) - np.sqrt((3 * a + b) * (a + 3 * b)))  # Ramanujan
    area_error = perimeter * (a / b ** 2) / n_sub ** 2
    return area_error, area_error * (a + 1) / (np.pi * a * b)


def circle_in_pixel(r, x0, x1, y0, y1):
    """Exact area of the disc of radius r at the origin inside the rectangle [x0, x1] x [y0, y1]."""
    lo, hi = max(x0, -r), min(x1, r)
    if hi <= lo:
        return 0.0
    cuts = {lo, hi} | {s * np.sqrt(r * r - y * y) for y in (y0, y1) if abs(y) < r for s in (-1, 1)}
    cuts = sorted(v for v in cuts if lo <= v <= hi)

    def half_chord_integral(x):  # integral of sqrt(r^2 - x^2)
        return 0.5 * (x * np.sqrt(max(r * r - x * x, 0.0)) + r * r * np.arcsin(np.clip(x / r, -1, 1)))

    area = 0.0
    for u, v in zip(cuts[:-1], cuts[1:]):
        h = np.sqrt(r * r - (0.5 * (u + v)) ** 2)  # the piece's top and bottom are chord or side throughout
        arc = half_chord_integral(v) - half_chord_integral(u)
        top = arc if h < y1 else y1 * (v - u)
        bottom = -arc if -h > y0 else y0 * (v - u)
        if min(h, y1) > max(-h, y0):
            area += top - bottom
    return area


def image_conic(cam, point, normal, radius):
    """Centre (col, row), S = M M^T (px^2, the ellipse x0 + M unit-disc) and the image of the disc's centre.

    The disc's plane maps to the image by the homography ``H = K_px K_c [T e1, T e2, T (P - Xc)]``; the circle
    ``u^2 + v^2 = R^2`` maps to the conic ``H^-T diag(1, 1, -R^2) H^-1``.
    """
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    e1 = np.cross(normal, [0.0, 0.0, 1.0] if abs(normal[2]) < 0.9 else [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    width, height = cam.image_size
    K_c = np.array([[cam.c, 0.0, cam.xp], [0.0, cam.c, cam.yp], [0.0, 0.0, 1.0]])
    K_px = np.array([[1 / cam.pixel_size, 0.0, width / 2], [0.0, -1 / cam.pixel_size, height / 2], [0, 0, 1.0]])
    H = K_px @ K_c @ np.column_stack([cam.T @ e1, cam.T @ e2, cam.T @ (point - cam.centre)])
    H_inv = np.linalg.inv(H)
    Q = H_inv.T @ np.diag([1.0, 1.0, -radius ** 2]) @ H_inv
    A, b = Q[:2, :2], Q[:2, 2]
    centre = -np.linalg.solve(A, b)
    S = (b @ np.linalg.solve(A, b) - Q[2, 2]) * np.linalg.inv(A)
    image_of_centre = H[:2, 2] / H[2, 2]
    return centre, S, image_of_centre


def test_a_disc_seen_square_on_has_the_exact_area_and_its_centroid_at_the_truth():
    cam = camera()
    Z, R = 2.0, 0.006  # m: a disc of 24 px at 4000 px / 2 m
    point = np.array([[0.0123, Z, -0.0071]])
    normal = np.array([[0.0, -1.0, 0.0]])
    r_px = R * C / (Z * PIXEL)
    image, truth = photograph(cam, point, normal, 2 * R, polarity="dark", background=250, target=5,
                              blur_sigma_px=0, noise_sigma=0)
    centre = truth[["x", "y"]].to_numpy()[0]
    assert truth.visible[0] and truth.diameter_px[0] == pytest.approx(2 * r_px, rel=1e-3)
    found, total = pixel_centroid((250.0 - image) / 245.0)
    assert np.abs(found - centre).max() < 0.003  # digitisation bias <= 1.0e-3, rounding to uint8 ~ 5e-4
    assert total == pytest.approx(np.pi * r_px ** 2, rel=1e-3)
    # the float coverage against the exact area of the circle in every pixel
    coverage, _ = synthetic.render_coverage(cam, point, normal, 2 * R)
    box = (int(centre[1] - r_px) - 2, int(centre[1] + r_px) + 3, int(centre[0] - r_px) - 2, int(centre[0] + r_px) + 3)
    exact = np.zeros_like(coverage, dtype=float)
    for i in range(box[0], box[1]):
        for j in range(box[2], box[3]):
            exact[i, j] = circle_in_pixel(r_px, j - centre[0], j + 1 - centre[0], i - centre[1], i + 1 - centre[1])
    area_bound, centroid_bound = render_bounds((r_px, r_px))
    per_pixel_bound = 4 * synthetic.SUBSAMPLES * (1 / r_px) / synthetic.SUBSAMPLES ** 3 / np.sqrt(2)
    assert np.abs(coverage - exact).max() < per_pixel_bound
    assert abs(coverage.sum() - np.pi * r_px ** 2) < area_bound
    rendered, _ = pixel_centroid(coverage.astype(float))
    expected, _ = pixel_centroid(exact)
    assert np.abs(rendered - expected).max() < centroid_bound
    assert np.abs(expected - centre - digitisation_bias(centre, (r_px, r_px))).max() < 1e-6  # the bias formula
    bias_bound = zeta(2.5) / (np.pi ** 3 * r_px ** 1.5)
    assert np.abs(expected - centre).max() < bias_bound


def test_a_tilted_disc_has_its_ellipse_centre_off_the_image_of_its_centre():
    cam = camera(size=(200, 160), c=10.0)  # 2000 px of principal distance: strong perspective
    Z, R, tilt = 0.5, 0.009, np.radians(45.0)  # on the optical axis, 36 px across, turned 45 deg
    axis = np.array([np.cos(np.radians(30.0)), 0.0, np.sin(np.radians(30.0))])  # in the image plane
    facing = np.array([0.0, -1.0, 0.0])
    normal = np.cos(tilt) * facing + np.sin(tilt) * np.cross(axis, facing)
    point = np.array([0.0, Z, 0.0])
    coverage, truth = synthetic.render_coverage(cam, point[None], normal[None], 2 * R)
    centre = truth[["x", "y"]].to_numpy()[0]
    ellipse_centre, S, image_of_centre = image_conic(cam, point, normal, R)
    # the truth is the projected centre, eq. 2.1 (the principal point: the image centre)
    plate, _ = geometry.project_physical(point[None], cam.T, cam.centre, cam.c, cam.xp, cam.yp)
    assert np.allclose(centre, np.array(geometry.mm_to_px(*plate[0], PIXEL, cam.image_size)), atol=1e-9)
    assert np.allclose(centre, image_of_centre, atol=1e-9) and np.allclose(centre, (100.0, 80.0), atol=1e-9)
    # the perspective eccentricity: f R^2 sin cos / (Z^2 - R^2 sin^2), towards the disc's nearer half
    f_px = cam.c / PIXEL
    eccentricity = ellipse_centre - centre
    expected = f_px * R ** 2 * np.sin(tilt) * np.cos(tilt) / (Z ** 2 - (R * np.sin(tilt)) ** 2)
    assert np.linalg.norm(eccentricity) == pytest.approx(expected, rel=1e-9)
    steepest = np.cross(axis, normal)  # in the disc's plane, across the tilt axis
    nearer = point + R * (steepest if steepest[1] < 0 else -steepest)
    towards = np.array(geometry.mm_to_px(*geometry.project_physical(nearer[None], cam.T, cam.centre, cam.c, 0, 0)[0][0],
                                         PIXEL, cam.image_size)) - centre
    assert eccentricity @ towards / (np.linalg.norm(eccentricity) * np.linalg.norm(towards)) > 0.999
    # the coverage: the conic's area and centre (plus the digitisation bias), within the derived bounds
    semi_axes = np.sqrt(np.linalg.eigvalsh(S))
    area_bound, centroid_bound = render_bounds(semi_axes)
    found, total = pixel_centroid(coverage.astype(float))
    assert abs(total - np.pi * np.sqrt(np.linalg.det(S))) < area_bound
    predicted = ellipse_centre + digitisation_bias(ellipse_centre, np.sqrt(np.diag(S)))
    assert np.abs(found - predicted).max() < centroid_bound
    assert np.linalg.norm(eccentricity) > 20 * (centroid_bound + zeta(2.5) / (np.pi ** 3 * semi_axes.min() ** 1.5))
    assert truth.diameter_px[0] == pytest.approx(2 * semi_axes.max(), rel=1e-3)


def distorted_scene():
    """A camera with the simulator's 24 mm lens (pixels 5x larger: 1200 x 800) and discs square on to it."""
    T = geometry.rotation_looking_along([0.1, 1.0, -0.05], swing_rad=0.02)
    cam = synthetic.PlateCamera((1200, 800), 0.0195, T, np.array([1.0, 2.0, 3.0]), 24.35, 0.021, -0.013, DIGITAL)
    cols, rows = np.array([60.3, 1130.7, 600.2, 1150.1]), np.array([50.6, 760.2, 400.9, 45.4])
    x, y = geometry.px_to_mm(cols, rows, cam.pixel_size, cam.image_size)
    depth = np.array([20.0, 25.0, 30.0, 22.0])  # m along the optical axis
    cam_points = np.column_stack([-(x - cam.xp), -(y - cam.yp), -np.full(4, cam.c)]) * (depth / cam.c)[:, None]
    points = cam.centre + cam_points @ T  # object frame
    normals = np.tile(T[2], (4, 1))  # planes parallel to the image plane, facing the camera
    diameters = 20 * cam.pixel_size * depth / cam.c  # 20 px (before distortion)
    return cam, points, normals, diameters


def expected_distorted_centroid(cam, point, normal_depth_radius):
    """Centroid (px) of a square-on disc's distorted image, by quadrature over its ideal (circular) image.

    A measured point m sees the ideal point m + correction(m); the measured area element is the ideal one over
    ``det(I + d correction / d m)`` (eq. 3.1's derivatives by x, y are minus those by xp, yp).
    """
    centre_mm, radius_mm = normal_depth_radius
    nodes, weights = np.polynomial.legendre.leggauss(40)
    rho = 0.5 * (nodes + 1) * radius_mm
    phi = np.linspace(0, 2 * np.pi, 256, endpoint=False)
    ideal = centre_mm + np.stack([np.outer(rho, np.cos(phi)), np.outer(rho, np.sin(phi))], axis=-1).reshape(-1, 2)
    w = np.repeat(weights * rho, len(phi))
    measured = distortion.distort(ideal, cam.xp, cam.yp, cam.coefficients)
    _, d_pp = distortion.correction_and_principal_point_derivatives(
        measured, cam.xp, cam.yp, distortion.coefficient_array(cam.coefficients))
    w = w / np.linalg.det(np.eye(2) - d_pp)
    mean = (measured * w[:, None]).sum(axis=0) / w.sum()
    jac = np.eye(2) - d_pp[0]
    return np.array(geometry.mm_to_px(*mean, cam.pixel_size, cam.image_size)), jac


def test_distortion_moves_the_truth_and_the_drawn_discs_alike():
    cam, points, normals, diameters = distorted_scene()
    coverage, truth = synthetic.render_coverage(cam, points, normals, diameters)
    assert truth.visible.all()
    ideal, den = geometry.project_physical(points, cam.T, cam.centre, cam.c, cam.xp, cam.yp)
    assert np.all(den < 0)
    expected = distortion.distort(ideal, cam.xp, cam.yp, cam.coefficients)
    found = np.column_stack(geometry.px_to_mm(truth.x, truth.y, cam.pixel_size, cam.image_size))
    assert np.abs(found - expected).max() < 1e-9  # mm
    ideal_px = np.column_stack(geometry.mm_to_px(ideal[:, 0], ideal[:, 1], cam.pixel_size, cam.image_size))
    shift = np.linalg.norm(ideal_px - truth[["x", "y"]].to_numpy(), axis=1)
    assert shift[[0, 1, 3]].min() > 2.0  # px: the corners move
    depth = -(points - cam.centre) @ cam.T[2]
    for k, box in enumerate(synthetic.target_images(cam, points, normals, diameters)[1]):
        row0, row1, col0, col1 = box
        patch = np.zeros_like(coverage, dtype=float)
        patch[row0:row1, col0:col1] = coverage[row0:row1, col0:col1]
        centroid, total = pixel_centroid(patch)
        radius_mm = 0.5 * diameters[k] * cam.c / depth[k]
        predicted, jac = expected_distorted_centroid(cam, points[k], (ideal[k], radius_mm))
        sigma = radius_mm / cam.pixel_size * np.sqrt(np.diag(np.linalg.inv(jac) @ np.linalg.inv(jac).T))
        predicted = predicted + digitisation_bias(predicted, sigma)
        _, centroid_bound = render_bounds(sigma)
        # the bias formula is the ellipse's: the distorted disc departs from one by ~1e-3 px, its bias by far less
        assert np.abs(centroid - predicted).max() < centroid_bound + 1e-4, k


def test_the_same_seed_gives_the_same_bytes():
    cam, points, normals, diameters = distorted_scene()
    first, truth = photograph(cam, points, normals, diameters, seed=7, illumination=(0.1, -0.05))
    again, truth_again = photograph(cam, points, normals, diameters, seed=np.random.default_rng(7),
                                    illumination=(0.1, -0.05))
    other, _ = photograph(cam, points, normals, diameters, seed=8, illumination=(0.1, -0.05))
    assert first.dtype == np.uint8 and first.shape == (800, 1200)
    assert first.tobytes() == again.tobytes() and truth.equals(truth_again)
    assert first.tobytes() != other.tobytes()


def test_bright_targets_are_brighter_than_the_ground_and_dark_ones_darker():
    cam, points, normals, diameters = distorted_scene()
    for polarity in ("bright", "dark"):
        image, truth = photograph(cam, points, normals, diameters, polarity=polarity, seed=1)
        background, target = synthetic.LEVELS[polarity]
        cols, rows = truth.x.to_numpy().astype(int), truth.y.to_numpy().astype(int)
        inside, ground = image[rows, cols].astype(float), np.median(image)
        assert abs(ground - background) <= 1
        assert np.all(np.abs(inside - target) < 10)
        assert np.all(inside > ground + 100) if polarity == "bright" else np.all(inside < ground - 100)
    with pytest.raises(ValueError, match="bright targets"):
        photograph(cam, points, normals, diameters, polarity="bright", background=200, target=40)
    with pytest.raises(ValueError, match="polarity"):
        photograph(cam, points, normals, diameters, polarity="grey")


def test_targets_behind_outside_edge_on_or_tiny_are_not_drawn():
    cam = camera()
    facing = [0.0, -1.0, 0.0]
    edge_on = [np.sin(np.radians(85.0)), -np.cos(np.radians(85.0)), 0.0]
    points = np.array([[0.0, 2.0, 0.0],  # visible, at the image centre
                       [0.0, -2.0, 0.0],  # behind the camera
                       [0.2, 2.0, 0.0],  # in front, 400 px to the right of a 160 px image
                       [-0.008, 2.0, 0.0],  # 16 px left of the centre, turned 85 deg
                       [0.004, 2.0, 0.004],  # facing away
                       [0.01, 2.0, -0.006],  # 1 px across
                       [-0.0395, 2.0, 0.0]])  # its 24 px image cut by the left border
    normals = np.array([facing, facing, facing, edge_on, [0.0, 1.0, 0.0], facing, facing])
    diameters = np.array([0.012, 0.012, 0.012, 0.012, 0.004, 0.0005, 0.012])
    image, truth = photograph(cam, points, normals, diameters, blur_sigma_px=0, noise_sigma=0)
    assert truth.reason.tolist() == ["", "behind", "outside", "edge-on", "facing away", "small", "cut"]
    assert truth.visible.tolist() == [True] + [False] * 6
    assert truth.drawn.tolist() == [True] + [False] * 5 + [True]
    assert np.isnan(truth.x[1]) and np.isnan(truth.y[1]) and truth.x[2] > cam.image_size[0]
    # only the centre disc and the cut one are drawn: every other pixel is ground
    centre = truth.loc[0, ["x", "y"]].to_numpy()
    rows, cols = np.mgrid[0:image.shape[0], 0:image.shape[1]] + 0.5
    near = (np.hypot(cols - centre[0], rows - centre[1]) < 13) | (cols < 14)
    assert np.all(image[~near] == synthetic.LEVELS["dark"][0]) and np.any(image[:, :4] < 100)
    empty, none = photograph(cam, np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), noise_sigma=0)
    assert len(none) == 0 and np.all(empty == synthetic.LEVELS["dark"][0])


def test_jpeg_roundtrip_keeps_shape_and_roughly_the_values():
    cam, points, normals, diameters = distorted_scene()
    image, _ = photograph(cam, points, normals, diameters, seed=3)
    for quality, tolerance in ((95, 1.5), (50, 3.0)):
        back = synthetic.jpeg_roundtrip(image, quality)
        assert back.shape == image.shape and back.dtype == np.uint8
        assert np.abs(back.astype(float) - image).mean() < tolerance
    assert not np.array_equal(synthetic.jpeg_roundtrip(image, 50), image)
