"""The sections as engineers draw them (pipeline/render/profiles.py, sections.py) and profiles.dxf
(pipeline/render/dxf.py): the ring's circle and ovalization recovered on simulated rings, the DXF read back
with ezdxf equal to the sections' data, captions that name the design only when there is one, and every text
of the figures at least 7 pt on the A4 page."""

from __future__ import annotations

import json
import re

import ezdxf
import numpy as np
import pandas as pd
import pytest
from matplotlib import colors
from PIL import Image

from conftest import CET_IASI, REPO, SAMPLE_GROUP

from pipeline.core.shell.design import design_radius
from pipeline.io.settings import load_settings
from pipeline.render import dxf, profiles, sections

# with the other readers of the session's sample build, on one worker (conftest.py)
pytestmark = pytest.mark.xdist_group(SAMPLE_GROUP)

SHAPE = {"r": 25.0, "c": 56.0, "tolerance_mm": 70.0, "azimuth_clockwise": True, "azimuth_reference": "target M01R13",
         "azimuth_sense": "clockwise seen from above"}


def simulated_ring(rng, n=36, noise_mm=5.0, offset_mm=12.0, offset_az=250.0, oval_mm=30.0, oval_az=40.0, dR=4.0):
    """Radial deviations of a ring of ``n`` targets (azimuths jittered): a radius change, a centre offset
    towards ``offset_az`` and an n = 2 ovalization with its major axis at ``oval_az``, plus noise."""
    az = np.arange(n) * 360.0 / n + rng.uniform(-2, 2, n)
    t = np.radians(az)
    d = (dR + offset_mm * np.cos(t - np.radians(offset_az)) + oval_mm * np.cos(2 * (t - np.radians(oval_az)))
         + rng.normal(0, noise_mm, n))
    return az % 360.0, d


def test_the_ring_circle_recovers_offset_and_ovalization():
    rng = np.random.default_rng(14)
    noise, n, truth = 5.0, 36, {"centre_offset_mm": 12.0, "ovalization_mm": 30.0, "radius_change_mm": 4.0}
    fits = [profiles.ring_circle(*simulated_ring(rng, n=n, noise_mm=noise)) for _ in range(400)]
    expected = noise * np.sqrt(2.0 / n)  # the sigma of a cos/sin amplitude of n evenly spread points
    for key, value in truth.items():
        est = np.array([f[key] for f in fits])
        sigma = np.array([f["sigma_" + key] for f in fits])
        scale = noise / np.sqrt(n) if key == "radius_change_mm" else expected
        assert abs(est.mean() - value) < 4 * scale / np.sqrt(len(fits)) + 0.02 * scale  # unbiased
        assert 0.8 < est.std() / scale < 1.2  # the scatter the noise predicts ...
        assert 0.85 < np.median(sigma) / est.std() < 1.15  # ... and the sigmas say so
        assert np.all(np.abs(est - value) < 5 * sigma)
    offset_az = np.array([f["centre_offset_azimuth_deg"] for f in fits])
    oval_az = np.array([f["ovalization_azimuth_deg"] for f in fits])
    assert np.abs(profiles.angle_apart(offset_az, 250.0)).max() < np.degrees(5 * expected / 12.0)
    assert np.abs(profiles.angle_apart(2 * oval_az, 80.0) / 2).max() < np.degrees(5 * expected / 30.0) / 2
    one = fits[0]
    # clockwise azimuths: the centre lies towards azimuth 250 deg, i.e. x = e cos 250, y = -e sin 250 (y = z x x)
    e, a = one["centre_offset_mm"], np.radians(one["centre_offset_azimuth_deg"])
    assert one["centre_x_mm"] == pytest.approx(e * np.cos(a)) and one["centre_y_mm"] == pytest.approx(-e * np.sin(a))
    assert profiles.ring_circle(np.arange(7.0), np.zeros(7)) is None  # fewer than RING_MIN_TARGETS


def synthetic_survey(seed=3, meridians=36, rings=26, noise_mm=6.0):
    """A deviations table of a simulated tower (targets on meridians and rings, an ovalization and a bulge)."""
    rng = np.random.default_rng(seed)
    az, z = np.meshgrid(np.arange(meridians) * 360.0 / meridians + 0.3, np.linspace(-68, 20, rings))
    az, z = az.ravel(), z.ravel()
    d = 25 * np.cos(2 * np.radians(az - 30)) + 40 * np.exp(-((az - 90) ** 2 / 200 + (z + 20) ** 2 / 40))
    dev = pd.DataFrame({"point": [f"M{i % meridians + 1:02d}R{i // meridians + 1:02d}" for i in range(len(az))],
                        "azimuth_deg": az, "height_m": z, "radial_deviation_mm": d + rng.normal(0, noise_mm, len(az)),
                        "excluded": False, "exceeds_tolerance": False, "possibly_beyond_tolerance": False})
    dev.loc[5, "possibly_beyond_tolerance"] = True
    return dev


def design_of(shape):
    """A hyperboloid design 20 mm wider than the best fit (heights from the throat)."""
    return lambda z: shape["r"] * np.sqrt(1 + (np.asarray(z) / shape["c"]) ** 2) + 0.02


def read_profiles(path):
    """profiles.dxf read back: {(layer, profile name): polyline vertices (n, 3)}, and the targets."""
    doc = ezdxf.readfile(path)
    msp = doc.modelspace()
    lines = {}
    for line in msp.query("POLYLINE"):
        assert line.is_3d_polyline
        key = (line.dxf.layer, line.get_xdata(dxf.APPID)[0].value)
        assert key not in lines, f"two polylines for {key}"
        lines[key] = np.array([v.dxf.location for v in line.vertices])
    points = np.array([p.dxf.location for p in msp.query("POINT[layer=='TARGETS']")])
    texts = {t.dxf.text: np.array(t.dxf.insert) for t in msp.query("TEXT[layer=='TARGETS']")}
    return doc, lines, points, texts


def check_dxf_against_sections(path, data, clockwise, design: bool):
    """Every profile of ``data`` once per layer in the DXF at ``path``, its vertices equal to the section's
    (true scale, tower frame) to 0.1 mm; the targets as points with their identifiers. Returns the largest
    coordinate difference (m)."""
    doc, lines, points, texts = read_profiles(path)
    assert doc.header["$INSUNITS"] == 6
    worst = 0.0

    def same(key, rho, az, z):
        nonlocal worst
        xyz = lines.pop(key)
        assert len(xyz) == len(np.atleast_1d(rho)) or len(xyz) == len(np.atleast_1d(az))
        rho_back = np.hypot(xyz[:, 0], xyz[:, 1])
        az_back = np.degrees(np.arctan2(-xyz[:, 1] if clockwise else xyz[:, 1], xyz[:, 0])) % 360
        along = np.radians(profiles.angle_apart(az_back, az)) * rho  # m along the circle
        worst = max(worst, float(np.abs(rho_back - rho).max()), float(np.abs(xyz[:, 2] - z).max()),
                    float(np.max(along)))

    for m in data["meridians"]:
        name = f"meridian {m.azimuth_deg:g}"
        same(("BEST_FIT", name), m.best_fit_m, m.azimuth_deg, m.z_m)
        if design:
            same(("DESIGN", name), m.design_m, m.azimuth_deg, m.z_m)
        same(("MEASURED", name), m.measured_rho_m, m.azimuth_deg, m.measured_z_m)
    t = np.arange(profiles.RING_SAMPLES, dtype=float)
    for r in data["rings"]:
        name = f"ring {r.name}"
        same(("BEST_FIT", name), r.best_fit_radius_m, t, r.z_m)
        if design:
            same(("DESIGN", name), r.design_radius_m, t, r.z_m)
        same(("MEASURED", name), r.measured_rho_m, r.measured_azimuth_deg, r.z_m)
        same(("RING_CIRCLE", name), r.best_fit_radius_m + profiles.circle_at(r.circle, t) / 1e3, t, r.z_m)
    assert not lines, f"polylines of no section: {sorted(lines)}"
    assert worst < 1e-4  # 0.1 mm
    ids = {p for sec in [*data["meridians"], *data["rings"]] for p in sec.points}
    assert set(texts) == ids and len(points) == len(ids)
    for sec in [*data["meridians"], *data["rings"]]:
        xyz = profiles.tower_xyz(sec.point_rho_m, sec.point_azimuth_deg, sec.point_z_m, clockwise)
        for name, p in zip(sec.points, xyz):
            assert np.abs(texts[name] - p).max() < 1e-4
    return worst


@pytest.mark.parametrize("dense", [False, True])
@pytest.mark.parametrize("with_design", [True, False])
def test_profiles_dxf_reads_back_as_the_sections(tmp_path, dense, with_design):
    dev = synthetic_survey()
    data = sections.section_data(dev, SHAPE, design_of(SHAPE) if with_design else None, dense)
    path = tmp_path / "profiles.dxf"
    path.write_bytes(dxf.profiles_dxf(data["meridians"], data["rings"], SHAPE["azimuth_clockwise"]))
    check_dxf_against_sections(path, data, SHAPE["azimuth_clockwise"], with_design)
    assert dxf.profiles_dxf(data["meridians"], data["rings"], True) == path.read_bytes()  # the same bytes again


def test_captions_name_the_design_only_when_there_is_one():
    dev = synthetic_survey()
    for design, dense in ((None, False), (None, True), (design_of(SHAPE), False)):
        data = sections.section_data(dev, SHAPE, design, dense)
        km = sections.meridian_factor(data["meridians"], SHAPE["tolerance_mm"])
        kr, _ = sections.ring_factor(data["rings"], SHAPE["tolerance_mm"])
        meridian, ring = sections.captions(data["meridians"], data["rings"], km, kr, SHAPE, dense)
        if design is None:
            assert "design" not in (meridian + ring).lower()
            assert "tolerance about the best fit" in meridian
        else:
            assert "the design (green, dashed)" in meridian and "design's circle (green, dashed)" in ring
            assert "tolerance about the design" in meridian
        assert f"magnified {km:g} times" in meridian and f"magnified {kr:g} times" in ring
        assert ("median" in meridian and "median" in ring) == dense


def test_colours_are_the_captions_words():
    words = {"design": "green", "best fit": "grey", "measured": "red", "slope": "orange", "circle": "black",
             "ovalization": "blue", "offset": "purple", "previous": "teal"}
    for key, word in words.items():
        rgb = np.array(colors.to_rgb(sections.COLOURS[key]))
        assert np.abs(rgb - colors.to_rgb(word if word != "orange" else "darkorange")).max() < 0.01, key
    assert colors.to_rgb(sections.COLOURS["tolerance"])[2] > 0.85  # the blue band


def print_width_mm() -> float:
    """The text width of the A4 page (templates/report.css), where a figure is 100 % wide."""
    css = (REPO / "templates" / "report.css").read_text()
    margin = re.search(r"@page\s*{[^}]*margin:\s*([\d.]+)mm\s+([\d.]+)mm\s+([\d.]+)mm\s+([\d.]+)mm", css)
    assert re.search(r"figure img\s*{\s*width:\s*100%", css)
    return 210.0 - float(margin.group(2)) - float(margin.group(4))


@pytest.mark.parametrize("dense", [False, True])
def test_every_text_is_at_least_7_pt_on_the_page(tmp_path, dense):
    assert sections.PRINT_WIDTH_MM == print_width_mm()
    dev = synthetic_survey()
    data = sections.section_data(dev, SHAPE, None, dense)
    _, rng = sections.meridian_figure(tmp_path / "m.png", data["meridians"], 30.0, dev if dense else None)
    assert rng["smallest_font_pt"] >= 7.0 and rng["print_width_mm"] == print_width_mm()
    _, rng = sections.ring_figure(tmp_path / "r.png", data["rings"], SHAPE, dev if dense else None)
    assert rng["smallest_font_pt"] >= 7.0
    for name in ("m.png", "r.png"):  # not cropped: the PNG's width is the figure's at print size
        assert Image.open(tmp_path / name).size[0] == sections.WIDTH_PX


def test_the_report_and_its_dxf(built):  # noqa: F811
    """cet-iasi: profiles.dxf beside the report, the same bytes as the render stage's, equal to the sections of
    the report's figures; the figures' fonts at print size; the DXF listed in the report."""
    build, text = built
    assert (build / "profiles.dxf").read_bytes() == (build / "render" / "profiles.dxf").read_bytes()
    dev = pd.read_parquet(build / "fit" / "deviations.parquet")
    shape = json.loads((build / "fit" / "shape.json").read_text())
    settings = load_settings(CET_IASI / "project.toml")
    radius_of = sections.design_radius_of(settings.design, None)
    assert radius_of(np.array([0.0]))[0] == design_radius(settings.design, np.array([0.0]))[0][0]
    data = sections.section_data(dev, shape, radius_of, dense=False)
    worst = check_dxf_against_sections(build / "profiles.dxf", data, shape["azimuth_clockwise"], design=True)
    assert worst < 1e-4
    figures = {f["file"]: f for f in json.loads((build / "render" / "figures.json").read_text())["figures"]}
    for name in ("meridians.png", "rings.png"):
        assert figures[name]["range"]["smallest_font_pt"] >= 7.0
    assert "profiles.dxf" in text and "RING_CIRCLE" in text
    assert "design (green, dashed)" in figures["meridians.png"]["caption"]


def test_one_meridian_per_section_and_sections_through_the_zones():
    """A section between two lines of targets (41.2 and 48.7 deg for the 45-deg section) takes the one line nearest
    it, not both (a zig-zag); a zone of deformation's peak off the fixed sections gets a section of its own; the
    magnification follows the tolerance, not the data, unless a deviation would leave the panel."""
    from pipeline.render import profiles

    az = np.repeat([31.0, 41.2, 48.7, 59.0], 5)  # two lines of targets within 5 deg of the 45-deg section
    line = profiles.one_meridian(az, 45.0)
    assert len(line) == 5 and set(az[line]) == {48.7}  # the nearer line (3.7 deg off, the other 3.8)
    shape = {"deformation_zones": [{"peak_azimuth_deg": 250.2}, {"peak_azimuth_deg": 44.0},
                                   {"peak_azimuth_deg": 252.0}]}
    assert profiles.feature_azimuths(shape) == [250.0]  # 44 is the 45 section's, 252 the 250 one's
    dev = synthetic_survey()
    data = sections.section_data(dev, SHAPE, None, False)
    small = dev.assign(radial_deviation_mm=dev["radial_deviation_mm"] * 0.1)
    quiet = sections.section_data(small, SHAPE, None, False)
    tol = SHAPE["tolerance_mm"]
    assert sections.meridian_factor(data["meridians"], tol) == sections.meridian_factor(quiet["meridians"], tol)
    assert sections.ring_factor(data["rings"], tol) == sections.ring_factor(quiet["rings"], tol)


def test_the_previous_epoch_and_the_sigmas_are_drawn_where_they_belong(tmp_path):
    """After a comparison the sections carry the previous epoch at the targets compared: this epoch's radius less
    the radial displacement since (a target not compared has none), the rings the same about this epoch's best
    fit; the sigma bars are the normal sigma over the cosine of the meridian's slope; the captions say both, and
    the figures draw with them."""
    dev = synthetic_survey()
    rng = np.random.default_rng(5)
    shift = rng.normal(0, 20.0, len(dev))
    shift[7] = np.nan  # a target new at this epoch
    dev = dev.assign(previous_radial_shift_mm=shift, sigma_deviation_mm=rng.uniform(4, 12, len(dev)))
    data = sections.section_data(dev, SHAPE, None, False)
    z = dev["height_m"].to_numpy()
    slope = SHAPE["r"] * z / (SHAPE["c"] ** 2 * np.sqrt(1 + (z / SHAPE["c"]) ** 2))
    for m in data["meridians"]:
        compared = np.isfinite(shift[m.rows])
        assert np.allclose(m.previous_z_m, m.point_z_m[compared])
        assert np.allclose(m.previous_rho_m, m.point_rho_m[compared] - shift[m.rows][compared] / 1e3)
        expected = dev["sigma_deviation_mm"].to_numpy()[m.rows] * np.sqrt(1 + slope[m.rows] ** 2) / 1e3
        assert np.allclose(m.point_sigma_m, expected)
    for r in data["rings"]:
        compared = np.isfinite(shift[r.rows])
        assert np.allclose(r.previous_deviation_mm, r.deviation_mm[compared] - shift[r.rows][compared])
    km = sections.meridian_factor(data["meridians"], SHAPE["tolerance_mm"])
    kr, _ = sections.ring_factor(data["rings"], SHAPE["tolerance_mm"])
    meridian, ring = sections.captions(data["meridians"], data["rings"], km, kr, SHAPE, False, 78.0, "1979-06-14")
    assert "previous epoch, 1979-06-14" in meridian and "previous epoch, 1979-06-14" in ring
    assert "one sigma either side" in meridian and "height above the base" in meridian
    _, fonts = sections.meridian_figure(tmp_path / "m.png", data["meridians"], km, None, 78.0)
    assert fonts["smallest_font_pt"] >= 7.0
    _, fonts = sections.ring_figure(tmp_path / "r.png", data["rings"], SHAPE, None, 78.0)
    assert fonts["smallest_font_pt"] >= 7.0
    without = sections.section_data(dev.drop(columns="previous_radial_shift_mm"), SHAPE, None, False)
    assert all(m.previous_rho_m is None for m in without["meridians"])


def test_contour_labels_do_not_pile_up_on_a_small_zone():
    """Nested contours of a small bulge (five levels within 12 deg) get one label where there is room, none on
    top of another or on the map's edge; the tolerance's outline is labelled first."""
    from pipeline.render.maps import LABEL_BOX, contour_labels
    t = np.linspace(0, 2 * np.pi, 60)
    rings = [np.column_stack([100 + 2.0 * k * np.cos(t), 50 + 2.0 * k * np.sin(t), np.zeros_like(t)])
             for k in range(1, 6)]
    border = np.column_stack([np.linspace(0, 360, 60), np.full(60, 0.0), np.zeros(60)])  # a line along the edge
    frame = np.array([[0.0, 0.0, 0.0], [360.0, 120.0, 0.0]] * 4)  # the map's extent
    points = np.vstack([*rings, border, frame])
    values = np.concatenate([np.full(60, 35.0 * k) for k in range(1, 6)] + [np.full(60, -35.0), np.full(8, 999.0)])
    placed, labels = contour_labels(points, values, [35.0 * k for k in range(1, 6)] + [-35.0], first=(70.0,))
    assert labels[0] == "+70" and "-35" not in labels  # the outline first; the line on the edge unlabelled
    xy = np.array(placed)[:, :2]
    box = np.array([LABEL_BOX[0], LABEL_BOX[1] * 120.0])
    apart = np.max(np.abs(xy[:, None] - xy[None]) / box, axis=2) + np.eye(len(xy)) * 9
    assert apart.min() >= 1.0 and len(labels) < 5


def test_the_areas_possibly_beyond_are_outlined_on_the_judged_map(tmp_path):
    """A patch whose deviation is below the 70 mm tolerance but within 1.645 sigma of it: the judged map draws
    its edge in orange (the per-target rule on the field); a map without ``possibly`` draws no orange line, and
    a patch far from the tolerance none either."""
    from pipeline.render import maps
    from pipeline.render.grid import used_grid

    dev = synthetic_survey(noise_mm=0.0)
    az, z = dev["azimuth_deg"].to_numpy(), dev["height_m"].to_numpy()
    patch = np.exp(-((az - 200) ** 2 / 300 + (z + 30) ** 2 / 60))
    dev = dev.assign(deviation_mm=60.0 * patch, sigma_deviation_mm=10.0, exceeds_tolerance=False,
                     possibly_beyond_tolerance=60.0 * patch + 1.645 * 10.0 > 70.0)
    grid = used_grid(dev, "deviation_mm")
    sigma = used_grid(dev, "sigma_deviation_mm")[2]

    def orange_pixels(possibly, scale=1.0):
        d = dev.assign(deviation_mm=dev["deviation_mm"] * scale)
        g = used_grid(d, "deviation_mm")
        img, _ = maps.unrolled_map(tmp_path / "m.png", d.assign(possibly_beyond_tolerance=False), "deviation_mm",
                                   "target M01R13", "clockwise", g, 70.0, None, True, (), possibly)
        rgb = np.asarray(img, int)[..., :3]
        return int(np.sum((rgb[..., 0] > 200) & (np.abs(rgb[..., 1] - 140) < 30) & (rgb[..., 2] < 60)))

    assert grid[2].shape == sigma.shape
    drawn = orange_pixels((1.645, sigma))
    assert drawn > 50
    assert orange_pixels(None) < drawn / 10
    assert orange_pixels((1.645, sigma), scale=0.5) < drawn / 10  # 30 mm + 16 mm: far from the tolerance
