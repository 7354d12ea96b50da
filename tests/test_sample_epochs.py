"""The second sample epoch, cet-iasi-1985 (simulated, `previous = "../cet-iasi"`), through `make report`:
the earlier epoch is brought up to date beside it, the comparison recovers the simulated change and the PDF
states the global test and the verdict."""

from __future__ import annotations

import json
import shutil
import subprocess

import numpy as np
import pandas as pd
import pytest

from conftest import REPO, make_command, make_environment, pdf_text

SAMPLES = REPO / "sample_projects"


# what the earlier epoch's build lacks when the later one's make starts: its fit, which the comparison reads
EARLIER_MISSING = "fit"


@pytest.fixture(scope="module")
def built(tmp_path_factory, sample_build):
    """cet-iasi-1985 through ``make report``, its earlier epoch beside it: the run's sample build of cet-iasi
    copied with its times (up to date for make) but for its fit, which the later epoch's make must make again
    there before the comparison."""
    root = tmp_path_factory.mktemp("epochs")
    shutil.copytree(sample_build.project, root / "surveys" / "cet-iasi")
    shutil.copytree(SAMPLES / "cet-iasi-1985", root / "surveys" / "cet-iasi-1985")
    shutil.copytree(sample_build.build, root / "build" / "cet-iasi")
    shutil.rmtree(root / "build" / "cet-iasi" / EARLIER_MISSING)
    build = root / "build" / "cet-iasi-1985"
    (root / "make.log").write_text(make_later_report(root, build))
    return root, build


def make_later_report(root, build) -> str:
    """``make report`` of the later epoch (its earlier epoch's make runs first, beside it); make's output."""
    proc = subprocess.run(make_command("report", f"PROJECT_DIR={root / 'surveys' / 'cet-iasi-1985'}",
                                       f"BUILD_DIR={build}"), env=make_environment(), capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


def test_the_earlier_epoch_is_built_beside_it(built):
    """The earlier epoch's make ran there what its copy lacked (the fit) and nothing else."""
    root, build = built
    earlier = f" {root / 'surveys' / 'cet-iasi'} --build {root / 'build' / 'cet-iasi'}"
    ran = [ln.split(" -m pipeline ")[1].split()[0] for ln in (root / "make.log").read_text().splitlines()
           if " -m pipeline " in ln and earlier in ln]
    assert ran == [EARLIER_MISSING]
    assert (root / "build" / "cet-iasi" / EARLIER_MISSING / "deviations.parquet").is_file()
    assert (build / "compare" / "displacements.parquet").is_file() and (build / "report.pdf").is_file()


def test_the_simulated_change_is_recovered(built):
    """Correlation of the normal displacements with the truth above 0.9, their errors as their sigmas say,
    every target that moved by more than four sigma found, at most 2 % of those that did not flagged."""
    root, build = built
    table = pd.read_parquet(build / "compare" / "displacements.parquet").set_index("point")
    truth = pd.read_csv(root / "surveys" / "cet-iasi-1985" / "truth" / "displacements.csv").set_index("point")
    true = truth["normal_displacement_mm"].reindex(table.index).to_numpy()
    d = table["displacement_normal_mm"].to_numpy()
    sigma = table["sigma_displacement_normal_mm"].to_numpy()
    assert np.corrcoef(d, true)[0, 1] > 0.9
    assert 0.8 <= np.sqrt(np.mean((d - true) ** 2) / np.mean(sigma ** 2)) <= 1.25
    significant = table["significant"].to_numpy()
    assert significant[np.abs(true) > 4 * sigma].mean() >= 0.9
    assert significant[np.abs(true) < 5.0].mean() <= 0.02


def test_displacements_csv_has_the_movement_in_the_tower_frame_as_the_truth(built):
    """displacements.csv beside the report: every compared target, the columns of compare/displacements.parquet;
    the radial (horizontal, from the true axis at the target's true place) and vertical (the truth frame's Z, the
    levelled site frame of the control) components agree with the truth within their sigmas (RMS of the errors
    over their sigmas between 0.8 and 1.25, the bound of the normal displacement's test above); the three tower
    components are a rotation of dX, dY, dZ."""
    root, build = built
    csv = pd.read_csv(build / "displacements.csv", dtype={"point": str}).set_index("point")
    table = pd.read_parquet(build / "compare" / "displacements.parquet").set_index("point")
    assert sorted(csv.index) == sorted(table.index)
    for column in csv.columns:
        a, b = csv[column], table.loc[csv.index, column]
        assert (a.astype(float) - b.astype(float)).abs().max() < 1e-3 if a.dtype != bool else (a == b).all(), column
    truth = pd.read_csv(root / "surveys" / "cet-iasi-1985" / "truth" / "displacements.csv").set_index("point")
    where = pd.read_csv(root / "surveys" / "cet-iasi" / "truth" / "points.csv").set_index("point")
    truth, where = truth.reindex(csv.index), where.reindex(csv.index)
    outward = np.column_stack([where["X"], where["Y"]])
    outward /= np.linalg.norm(outward, axis=1, keepdims=True)
    true = {"radial": truth["dX_mm"] * outward[:, 0] + truth["dY_mm"] * outward[:, 1], "vertical": truth["dZ_mm"]}
    for name, value in true.items():
        error = (csv[f"displacement_{name}_mm"] - value) / csv[f"sigma_displacement_{name}_mm"]
        assert 0.8 <= np.sqrt(np.mean(error ** 2)) <= 1.25, (name, np.sqrt(np.mean(error ** 2)))
    tower = csv[[f"displacement_{c}_mm" for c in ("radial", "vertical", "circumferential")]].to_numpy()
    np.testing.assert_allclose(np.linalg.norm(tower, axis=1),
                               np.linalg.norm(csv[["dX_mm", "dY_mm", "dZ_mm"]].to_numpy(), axis=1), atol=1e-3)
    assert (csv["sigma_rate_normal_mm_per_year"] > 0).all()


def test_the_report_states_the_test_and_the_verdict(built):
    _, build = built
    text = pdf_text(build / "report.pdf")
    stats = json.loads((build / "assess" / "findings.json").read_text())["statistics"]["changes"]
    summary = json.loads((build / "compare" / "summary.json").read_text())
    g = summary["global_test"]
    assert "4 Changes since 1979-06-14" in text
    assert f"T = {g['statistic']:.3f} against {g['critical_value']:.3f}" in text
    assert not g["congruent"] and "not congruent:" in text
    verdict = stats["verdict"]
    assert (verdict[:1].upper() + verdict[1:]) in text
    assert text.count(verdict[1:]) >= 2  # on the summary page and in section 4
    assert f"{summary['n_significant']} of {summary['n_compared']} targets" in text


@pytest.mark.parametrize("name", ["cet-iasi", "cet-iasi-1985"])
def test_the_shape_against_the_samples_truth(built, name):
    """Both sample epochs against their truth, with no transformation (the control's levelled site frame is the
    truth's): the design deviations' shared error within three of its stated sigma and their RMS error over sigma
    in [0.7, 1.3] (one survey is one draw of what its targets share: with sigma^2 = own^2 + shared^2, 10.6 and 9
    mm here, the ratio runs from about 0.76, a shared error near zero, to 1.3 at two sigma of it); at every
    planted feature larger than the tolerance the peak within 2 sigma; no target flagged beyond that is truly
    inside by 2 sigma, none truly beyond by 2 sigma flagged neither; the throat radius within 2.5 sigma_r of the
    best fit of the true points; the lean within 2.5 sigma (chi-square(2)) and sigma_tilt below 0.5 mm/m."""
    root, _ = built
    build = root / "build" / name
    truth = pd.read_csv(SAMPLES / name / "truth" / "points.csv").set_index("point")
    spec = json.loads((SAMPLES / name / "truth" / "truth.json").read_text())["spec"]
    shape = json.loads((build / "fit" / "shape.json").read_text())
    dev = pd.read_parquet(build / "fit" / "deviations.parquet").set_index("point")
    w = truth.loc[dev.index, "normal_displacement_mm"].to_numpy()
    dd, s = dev["design_deviation_mm"].to_numpy(float), dev["sigma_design_deviation_mm"].to_numpy(float)
    error = dd - w
    assert abs(error.mean()) < 3 * shape["precision"]["shared_deviation_sigma_mm"]
    assert 0.7 <= np.sqrt(np.mean((error / s) ** 2)) <= 1.3
    tol = shape["tolerance_mm"]
    beyond, possibly = dev["exceeds_tolerance"].to_numpy(), dev["possibly_beyond_tolerance"].to_numpy()
    assert not np.any(beyond & (np.abs(w) + 2 * s < tol))
    assert not np.any((np.abs(w) - 2 * s > tol) & ~beyond & ~possibly)
    radius = 25.0 * np.sqrt(1 + ((dev["height_above_base_m"].to_numpy() - 78.0) / 56.04) ** 2)
    for b in spec["deformation"]["bulges"]:
        arc = radius * np.radians((dev["azimuth_deg"].to_numpy() - b["azimuth_deg"] + 180) % 360 - 180)
        near = np.hypot(arc, dev["height_above_base_m"].to_numpy() - b["height"]) < 1.5 * b["radius"]
        peak = np.flatnonzero(near)[np.argmax(np.abs(w[near]))]
        if abs(w[peak]) > tol:
            assert abs(error[peak]) < 2 * s[peak], (b, dd[peak], w[peak], s[peak])
    tilt = shape["axis_tilt"]
    lean = spec["deformation"]["lean_mm_per_m"] * np.array([np.sin(np.radians(spec["deformation"]["lean_azimuth_deg"])),
                                                           np.cos(np.radians(spec["deformation"]["lean_azimuth_deg"]))])
    e = np.array(tilt["lean_vector_mm_per_m"]) - lean
    assert e @ np.linalg.solve(np.array(tilt["lean_covariance"]), e) < 2.5 ** 2 * 2  # about 2.5 sigma in 2-D
    assert tilt["sigma_tilt_mm_per_m"] < 0.5
    from pipeline.core.shell import hyperboloid as hb
    points = pd.read_parquet(build / "calibrate" / "points.parquet").set_index("point")
    used = dev.index[dev["in_reference"].to_numpy()]
    cov = np.broadcast_to(np.eye(3) * 1e-4, (len(used), 3, 3))
    true_r = hb.fit(truth.loc[used, ["X", "Y", "Z"]].to_numpy(), cov).params[3]
    assert abs(shape["r"] - true_r) < 2.5 * shape["sigma_r"], (shape["r"], true_r, shape["sigma_r"])
    assert len(points) == len(dev)


def test_every_map_of_the_tower_has_one_colour_scale(built):
    """The deviation maps (best fit, design), the shell views and the change map are coloured to twice the
    tolerance, whatever the data: the same scale at every epoch of a tower (both epochs judge against 70 mm)."""
    root, build = built
    tolerances = {json.loads((root / "build" / name / "fit" / "shape.json").read_text())["tolerance_mm"]
                  for name in ("cet-iasi", "cet-iasi-1985")}
    assert len(tolerances) == 1
    tolerance = tolerances.pop()
    figures = {f["file"]: f for f in json.loads((build / "render" / "figures.json").read_text())["figures"]}
    for name in ("map_best_fit.png", "map_design.png", "shell_views.png", "map_changes.png"):
        assert figures[name]["range"]["colour_limit_mm"] == 2 * tolerance, name


def test_every_page_of_the_second_epoch_is_a_third_full(built):
    from pdfpages import overlapping_words, page_fill

    _, build = built
    fill = page_fill(build / "report.pdf")
    assert all(f >= 1 / 3 for f in fill[:-1]), [(i + 1, round(f, 2)) for i, f in enumerate(fill) if f < 1 / 3]
    assert overlapping_words(build / "report.pdf") == []


def _ran(root, build, stages):
    """``make report`` of the later epoch again: the stages of the later epoch that ran (its earlier epoch's make
    runs first, as a step that always runs, and here finds its own build up to date)."""
    out, earlier = make_later_report(root, build), root / "surveys" / "cet-iasi"
    return {s for s in stages if f" -m pipeline {s} " in out and f" -m pipeline {s} {earlier} " not in out}


def test_the_earlier_epochs_date_and_the_monitoring_table_are_prerequisites(built):
    """Changing the earlier epoch's [project] epoch re-runs the comparison (its start) and what follows; removing
    [monitoring] previous re-runs assess and render (which read it), not the adjustments: each edit re-runs what depends on
    it and nothing else."""
    root, build = built
    stages = ("import", "triangulate", "calibrate", "fit", "compare", "assess", "render", "report")
    assert _ran(root, build, stages) == set()
    earlier = root / "surveys" / "cet-iasi" / "project.toml"
    toml = earlier.read_text()
    try:
        earlier.write_text(toml.replace('epoch = "1979-06-14"', 'epoch = "1979-06-15"'))
        assert _ran(root, build, stages) == {"compare", "assess", "render", "report"}
        summary = json.loads((build / "compare" / "summary.json").read_text())
        assert summary["previous_epoch"] == "1979-06-15"
    finally:
        earlier.write_text(toml)
    later = root / "surveys" / "cet-iasi-1985" / "project.toml"
    toml = later.read_text()
    try:
        later.write_text(toml.replace('[monitoring]\nprevious = "../cet-iasi"\n', ""))
        assert _ran(root, build, stages) == {"assess", "render", "report"}
        assert "Changes since 1979-06-14" not in pdf_text(build / "report.pdf")  # no comparison section
    finally:
        later.write_text(toml)


def test_the_grown_bulge_cannot_pass_a_short_gauge(built):
    """The 195 mm bulge of 8 m (Gaussian) radius: on the standard meridian gauge its slope change is under the
    1.5 % limit (the truth: 2 atan(A (1 - exp(-h^2 / 2 s^2)) / h) at h = l/2 gives 0.62 deg against 0.86), so the
    per-target criteria pass it; gauged at its own size the zone over it is above the limit, as the truth is
    there (at the gauge the report names)."""
    root, build = built
    spec = json.loads((root / "surveys" / "cet-iasi-1985" / "truth" / "truth.json").read_text())["spec"]
    bulge = next(b for b in spec["deformation"]["bulges"] if b["amplitude_mm"] > 150)
    findings = json.loads((build / "assess" / "findings.json").read_text())
    shape = json.loads((build / "fit" / "shape.json").read_text())
    feature = next(f for f in findings["features"] if f["id"].startswith("Z") and f["peak_mm"] > 150)
    local = feature["local"]
    assert local["status"] == "above" and local["criterion"] == "slope_change", local

    def truth_deg(gauge_m):
        h, a, s = gauge_m / 2, bulge["amplitude_mm"] / 1e3, bulge["radius"]
        return np.degrees(2 * np.arctan(a * (1 - np.exp(-h ** 2 / (2 * s ** 2))) / h))

    limit = shape["local"]["slope_change_limit_deg"]
    assert truth_deg(shape["local"]["gauge_meridian_m"]) < limit < truth_deg(local["gauge_m"])
    gauged = next(g for g in shape["local"]["features"] if g["peak_point"] == feature["peak_point"]
                  or int(g["zone"]) == int(feature["id"][1:]))["slope_change"]
    standard = abs(gauged["value_deg"][0]) - shape["local"]["k"] * gauged["sigma_deg"][0]
    assert standard < limit  # not shown above on the standard gauge
    assert "at its own size" in pdf_text(build / "report.pdf")
