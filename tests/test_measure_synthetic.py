"""The measure's accuracy against known truth: photographs rendered with blur, noise, JPEG compression and lens
distortion (:mod:`pipeline.core.measure.synthetic`) of a tilted field of 150 targets, measured as the stage does
(detection, centres, identification from four seeds a few pixels off, eccentricity) and compared with the true
image of every target's centre (docs/measure.md)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from pipeline.core.camera import geometry
from pipeline.core.measure import detect, photograph, synthetic
from pipeline.core.measure.layout import Layout

IMAGE_SIZE, PIXEL_MM, C_MM = (6000, 4000), 0.0039, 24.0
LENS = {"K1": 8e-5, "K2": -1.5e-7, "P1": 4e-6, "P2": -3e-6}  # the simulator's digital camera's
NOISE, BLUR, JPEG_QUALITY = 2.0, 0.8, 90


def _field(diameter_m: float, tilt_deg: float = 35.0):
    """15 x 10 targets 0.3 m apart on the plane Z = 0, seen from 6 m at ``tilt_deg`` from its normal."""
    gx, gy = np.meshgrid(np.arange(15) * 0.3, np.arange(10) * 0.3)
    points = np.column_stack([gx.ravel() - 2.1, gy.ravel() - 1.35, np.zeros(gx.size)])
    normals = np.tile([0.0, 0.0, 1.0], (len(points), 1))
    tilt = np.radians(tilt_deg)
    centre = np.array([0.0, -6 * np.sin(tilt), 6 * np.cos(tilt)])
    T = geometry.rotation_looking_along(-centre / np.linalg.norm(centre), up_hint=(0.0, 1.0, 0.0))
    layout = Layout(points=np.array([f"T{i:03d}" for i in range(len(points))]), xyz=points, normals=normals,
                    diameters=np.full(len(points), diameter_m))
    return layout, T, centre


def _measured(diameter_m: float, seed: int, tilt_deg: float = 35.0, polarity: str = "dark"):
    layout, T, centre = _field(diameter_m, tilt_deg)
    image, truth = synthetic.render_photograph(
        image_size=IMAGE_SIZE, pixel_size=PIXEL_MM, T=T, centre=centre, c=C_MM, coefficients=LENS, points=layout.xyz,
        normals=layout.normals, diameters=layout.diameters, polarity=polarity, blur_sigma_px=BLUR, noise_sigma=NOISE,
        seed=seed)
    image = synthetic.jpeg_roundtrip(image, JPEG_QUALITY)
    visible = np.flatnonzero(truth["visible"].to_numpy())
    seeds = visible[[0, 14, -15, -1]]  # the field's corners
    picks = truth[["x", "y"]].to_numpy()[seeds] + np.random.default_rng(seed).uniform(-3, 3, (4, 2))
    interior = photograph.Interior.from_camera(C_MM, (0.0, 0.0), PIXEL_MM, IMAGE_SIZE)
    result = photograph.measure_photograph(image.astype(np.float32), polarity, detect.DetectionLimits(), layout, seeds,
                                           picks, interior)
    obs = result.observations
    true = truth.iloc[pd.Index(layout.points).get_indexer(obs["point"])]
    error = np.column_stack([obs["x"].to_numpy() - true["x"].to_numpy(), obs["y"].to_numpy() - true["y"].to_numpy()])
    return result, truth, error


@pytest.fixture(scope="module", params=[0.01, 0.02, 0.04, 0.06], ids=["10px", "21px", "42px", "62px"])
def measured(request):
    """Three photographs (noise seeds) of the field of targets of one size."""
    return [_measured(request.param, seed) for seed in range(3)]


def test_every_visible_target_is_identified_with_its_own_id(measured):
    for result, truth, error in measured:
        assert len(result.observations) == int(truth["visible"].sum())
        assert np.abs(error).max() < 0.2  # a wrong id would be 0.3 m, tens of pixels, off


def test_the_centres_are_within_five_hundredths_of_a_pixel(measured):
    """The issue's goal: RMS centre error at most 0.05 px for targets of 10 px and more (0.005-0.010 px
    measured; the predicted sigmas say what to expect, and the next test holds them to it)."""
    error = np.concatenate([e for _, _, e in measured])
    assert np.sqrt(np.mean(error ** 2)) <= 0.05
    assert np.abs(error.mean(axis=0)).max() < 0.003  # no bias beyond the noise of 450 targets' mean


def test_the_sigmas_are_what_the_errors_are(measured):
    """err / sigma within [0.8, 1.25] in each coordinate, over 450 targets (its own sampling spread is about
    3 % at that count)."""
    z = np.concatenate([e / r.observations[["sigma_x", "sigma_y"]].to_numpy() for r, _, e in measured])
    ratio = np.sqrt(np.mean(z ** 2, axis=0))
    assert ((ratio >= 0.8) & (ratio <= 1.25)).all(), ratio


def test_the_perspective_eccentricity_is_corrected(measured):
    """On a field tilted 35 degrees the ellipse centre lies up to 0.05 px (42 px targets) or 0.11 px (62 px) from
    the image of the target's centre; without the correction the error would show it."""
    result, truth, error = measured[0]
    offsets = result.observations[["eccentricity_x", "eccentricity_y"]].to_numpy()
    largest = np.hypot(offsets[:, 0], offsets[:, 1]).max()
    if largest > 0.02:
        uncorrected = error - offsets
        assert np.sqrt(np.mean(uncorrected ** 2)) > 1.5 * np.sqrt(np.mean(error ** 2))


@pytest.mark.parametrize("diameter_m, polarity, smallest, largest", [
    (0.0052, "dark", 5.0, 6.0), (0.0055, "bright", 5.0, 6.5), (0.02, "bright", 19.0, 23.0),
    (0.088, "dark", 85.0, 100.0)], ids=["5px-dark", "5px-bright", "21px-bright", "97px-dark"])
def test_targets_of_either_polarity_from_5_to_100_px(diameter_m, polarity, smallest, largest):
    """The issue's range of sizes (5 to 100 px, the default [measure] limits) and both polarities, on one
    photograph each of the field seen 10 degrees from its normal (the discs' images 5.1-5.7, 5.4-6.1, 19.7-22.0
    and 86.7-96.9 px across; blur makes the largest blobs some 100 px): every visible target identified with its
    own id, the centres within 0.05 px RMS (measured: 0.027 and 0.018 px at 5 px by the weighted centroid,
    0.006 px at 21 px and at 87-97 px)."""
    result, truth, error = _measured(diameter_m, seed=7, tilt_deg=10.0, polarity=polarity)
    sizes = truth["diameter_px"][truth["visible"]]
    assert smallest <= sizes.min() and sizes.max() <= largest, (sizes.min(), sizes.max())
    assert len(result.observations) == int(truth["visible"].sum())
    assert np.abs(error).max() < 0.2
    assert np.sqrt(np.mean(error ** 2)) <= 0.05
