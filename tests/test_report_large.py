"""The large-survey report (pipeline/render/large.py): above the threshold the PDF lists only the targets
that matter and says where the full table is, every per-item list is cut with "and K more, all in <file>",
the figures draw the targets as a field.  No block of 100 000 targets is built here: the threshold and the
caps are lowered on the cet-iasi sample (931 targets calibrated), with a few targets marked excluded and a few marked
not determinable in a copy of its build so that every list has something to cut."""

from __future__ import annotations

import json
import re
import shutil
import subprocess

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import scipy.interpolate

from conftest import pdf_text

from pipeline.io.tables import METADATA_KEY
from pipeline.render import grid, large, network

EXCLUDED = 3  # targets marked excluded in the copy of the build
NOT_DETERMINABLE = [{"point": f"ND{k}", "reason": "test: fewer than two intersecting rays left"} for k in range(3)]
LISTED = 20  # rows of the targets that matter in the test
ITEMS = 1  # rows of every other list in the test
NAMES = 1  # names in a sentence in the test


FITTED = ("import", "triangulate", "calibrate", "fit")  # the stages the large report goes on from


@pytest.fixture(scope="module")
def fitted(sample_build, tmp_path_factory):
    """cet-iasi up to the fit: the session's sample build (conftest.sample_build) of those stages alone, copied."""
    build = tmp_path_factory.mktemp("large") / "build"
    for stage in FITTED:
        shutil.copytree(sample_build.build / stage, build / stage)
    return sample_build.project, build


def _rewrite_parquet(path, frame):
    """``frame`` written over ``path``, keeping the provenance of the file it replaces."""
    old = pq.read_schema(path).metadata
    table = pa.Table.from_pandas(frame, preserve_index=False)
    pq.write_table(table.replace_schema_metadata(dict(table.schema.metadata) | {METADATA_KEY: old[METADATA_KEY]}),
                   path)


def _mark(build):
    """In the build: EXCLUDED targets that matter for nothing else marked excluded from the fit (shape.json
    and deviations.parquet), and NOT_DETERMINABLE added to calibrate/summary.json.  Returns the excluded
    targets, largest statistic first."""
    path = build / "fit" / "deviations.parquet"
    dev = pd.read_parquet(path)
    quiet = dev.index[~dev["exceeds_tolerance"] & ~dev["possibly_beyond_tolerance"] & ~dev["excluded"]]
    chosen = quiet[[10, 200, 500]]
    dev.loc[chosen, "excluded"] = True
    dev.loc[chosen, "exclusion_statistic"] = [7.0, 9.0, 8.0]
    dev.loc[chosen, "excluded_reason"] = "test: marked off the shell"
    _rewrite_parquet(path, dev)
    names = dev.loc[chosen[[1, 2, 0]], "point"].astype(str).tolist()
    shape = json.loads((build / "fit" / "shape.json").read_text())
    (build / "fit" / "shape.json").write_text(json.dumps(shape | {"points_excluded": names}))
    summary = json.loads((build / "calibrate" / "summary.json").read_text())
    summary["points_not_determinable"] = NOT_DETERMINABLE
    (build / "calibrate" / "summary.json").write_text(json.dumps(summary))
    return names


@pytest.fixture(scope="module")
def large_report(fitted, tmp_path_factory):
    """render and report in this process, with the threshold below the sample's 931 targets and the caps
    lowered; returns the build folder, the PDF text and the excluded targets."""
    project, build = fitted
    copy = tmp_path_factory.mktemp("large-build") / "build"
    shutil.copytree(build, copy)
    excluded = _mark(copy)
    mp = pytest.MonkeyPatch()
    mp.setattr(large, "LARGE_SURVEY_TARGETS", 500)
    mp.setattr(large, "TARGETS_LISTED", LISTED)
    mp.setattr(large, "ITEMS_LISTED", ITEMS)
    mp.setattr(large, "NAMES_LISTED", NAMES)
    mp.setattr(network, "RESIDUAL_CELL_OBS", 50)  # the sample's plates have some 100 points: draw them as cells
    mp.setattr(network, "RESIDUAL_CELL_MIN", 2)
    from pipeline.stages import assess, render, report
    try:
        assess.main(project, copy)
        render.main(project, copy)
        report.main(project, copy)
    finally:
        mp.undo()
    return copy, pdf_text(copy / "report.pdf"), excluded


def _appendix(text):
    """The text of Appendix A (after the contents' line of the same name) up to Appendix B."""
    start = text.rindex("Appendix A: the targets that matter")
    return text[start:text.index("Appendix B: the survey and the network", start)]


def _expected_order(build, excluded):
    """The targets that matter, most important first, from targets.csv (independently of large.py)."""
    t = pd.read_csv(build / "targets.csv", dtype={"point": str})
    t["a"] = t["design_deviation_mm"].abs()  # the sample has a design: the tolerance is checked against it
    beyond = t[t["beyond_tolerance"]].sort_values("a", ascending=False, kind="stable")
    maybe = t[t["possibly_beyond_tolerance"] & ~t["beyond_tolerance"]].sort_values("a", ascending=False, kind="stable")
    return beyond["point"].tolist() + maybe["point"].tolist() + excluded


def test_only_the_targets_that_matter_are_listed(large_report):
    build, text, excluded = large_report
    order = _expected_order(build, excluded)
    assert len(order) > LISTED  # the sample has 67 possibly beyond: the list is cut
    appendix = _appendix(text)
    listed = re.findall(r"\bM\d\dR\d\d\b", appendix)
    assert listed == order[:LISTED]  # the most important, in order, and no other target
    assert "Appendix A: all targets" not in text
    assert "the full table of every target is targets.csv" in appendix
    assert f"and {len(order) - LISTED} more, all in targets.csv" in appendix
    assert f"the first {LISTED} of the {len(order)} are listed" in appendix
    # the summary says that this is the large-survey form
    assert "Appendix A lists the targets that matter" in text[:text.rindex("2 The fitted shape")]


def test_targets_csv_still_has_every_target(large_report):
    build, _, _ = large_report
    table = pd.read_csv(build / "targets.csv", dtype={"point": str})
    dev = pd.read_parquet(build / "fit" / "deviations.parquet")
    calibrated = pd.read_parquet(build / "calibrate" / "points.parquet")
    assert len(table) == len(dev) == len(calibrated) and set(table["point"]) == set(dev["point"].astype(str))
    assert int(table["excluded_from_fit"].sum()) == EXCLUDED


def test_the_pdf_is_short(large_report):
    build, _, _ = large_report
    info = subprocess.run(["pdfinfo", str(build / "report.pdf")], capture_output=True, text=True, check=True).stdout
    pages = int(re.search(r"Pages:\s+(\d+)", info).group(1))
    assert pages <= 22  # the full report of the sample is 36 pages, 15 of them the table of all targets (20 before
    # the conclusions section, which takes two pages here)


def test_every_list_is_capped(large_report):
    _, text, excluded = large_report
    zones = json.loads((large_report[0] / "fit" / "shape.json").read_text())["deformation_zones"]
    assert len(zones) > ITEMS
    assert f"and {len(zones) - ITEMS} more, all in fit/shape.json" in text
    assert f"and {len(NOT_DETERMINABLE) - ITEMS} more, all in calibrate/summary.json" in text
    section3 = text[text.rindex("Appendix C: adjustment quality"):text.rindex("Appendix D: camera calibration")]
    assert "ND0" in section3 and "ND1" not in section3 and "ND2" not in section3
    assert f"and {EXCLUDED - ITEMS} more, all in targets.csv (excluded_from_fit)" in text
    section5 = text[text.rindex("2 The fitted shape"):text.rindex("3 Deviation maps")]
    assert excluded[0] in section5 and not any(p in section5 for p in excluded[1:])  # largest statistic first
    summary = text[:text.rindex("2 The fitted shape")]
    assert f"{excluded[0]} and {EXCLUDED - NAMES} more (reasons in section 2)" in summary


def test_the_figures_draw_a_field(large_report):
    build, _, _ = large_report
    figures = {f["file"]: f for f in json.loads((build / "render" / "figures.json").read_text())["figures"]}
    assert "not drawn one by one" in figures["map_best_fit.png"]["caption"]
    assert "smoothed by a Gaussian" in figures["map_best_fit.png"]["caption"]
    assert "cells of the plan" in figures["network.png"]["caption"]
    assert "Mean residual vector" in figures["residuals.png"]["caption"]
    assert "median" in figures["meridians.png"]["caption"] and "median" in figures["rings.png"]["caption"]
    assert "cell_m" in figures["network.png"]["range"]
    figures = json.loads((build / "render" / "figures.json").read_text())
    assert figures["large_survey"] == {"large": True, "threshold": 500}


# the pieces, without the pipeline


def test_the_grid_is_scipys_linear_interpolation():
    """The maps' grid is the package's one deviation field (core/shell/field) at the grid's nodes: scipy's linear
    interpolation on the targets repeated at -/+ 360 deg, NaN beyond them, 360 the same as 0."""
    rng = np.random.default_rng(3)
    az, h = rng.uniform(0, 360, 400), rng.uniform(-5, 5, 400)
    values = np.sin(np.radians(az) * 3) * 20 + h
    ga, gh, ours = grid.deviation_grid(az, h, values)
    rep = np.concatenate([az - 360, az, az + 360])
    keep = (rep > -60) & (rep < 420)
    ref = scipy.interpolate.LinearNDInterpolator(np.column_stack([rep, np.tile(h, 3)])[keep],
                                                 np.tile(values, 3)[keep])(*np.meshgrid(ga, gh))
    inner = ga < 360
    assert np.array_equal(np.isnan(ours[:, inner]), np.isnan(ref[:, inner])) and np.isnan(ours).any()
    np.testing.assert_allclose(ours[:, inner], ref[:, inner], atol=1e-9, equal_nan=True)
    np.testing.assert_array_equal(ours[:, -1], ours[:, 0])


def _lattice(hole=None):
    """Targets on 72 meridians x 40 rings of a 25 m tower, those in ``hole`` (az0, az1, z0, z1) left out."""
    az, z = np.meshgrid(np.arange(0, 360, 5.0), np.linspace(-30, 10, 40))
    dev = pd.DataFrame({"azimuth_deg": az.ravel(), "height_m": z.ravel(), "excluded": False})
    dev["deviation_mm"] = np.cos(np.radians(dev["azimuth_deg"])) * 10
    if hole:
        a0, a1, z0, z1 = hole
        dev = dev[~(dev["azimuth_deg"].between(a0, a1) & dev["height_m"].between(z0, z1))].reset_index(drop=True)
    return dev


def test_a_gap_in_the_targets_is_found():
    shape = {"r": 25.0, "c": 60.0}
    full = _lattice()
    cover = grid.coverage(full, grid.used_grid(full, "deviation_mm"), shape)
    assert not cover["gaps"].any()
    holed = _lattice(hole=(100, 140, -20, -5))
    g = grid.used_grid(holed, "deviation_mm")
    cover = grid.coverage(holed, g, shape)
    ga, gh, _ = g
    inside = (np.abs(gh - (-12.5)) < 2)[:, None] & (np.abs(ga - 120) < 8)[None, :]
    assert cover["gaps"][inside].all()
    far = (gh > 0)[:, None] | (np.abs(ga - 120) > 40)[None, :]
    assert not cover["gaps"][far].any()


def test_the_smoothed_field_keeps_its_extent_and_is_periodic():
    dev = _lattice()
    g = grid.used_grid(dev, "deviation_mm")
    ga, gh, s = grid.smoothed(g, {"r": 25.0, "c": 60.0})
    assert np.array_equal(np.isnan(s), np.isnan(g[2]))
    np.testing.assert_allclose(s[:, 0], s[:, -1], equal_nan=True)
    assert np.nanmax(np.abs(s)) <= np.nanmax(np.abs(g[2])) + 1e-9  # an average: no overshoot


def test_the_order_of_the_targets_that_matter():
    table = pd.DataFrame({
        "point": list("ABCDEFG"),
        "deviation_mm": [10.0, -80.0, 60.0, 5.0, 3.0, 2.0, 1.0],
        "design_deviation_mm": [np.nan] * 7,
        "beyond_tolerance": [False, True, True, False, False, False, False],
        "possibly_beyond_tolerance": [True, False, False, False, False, False, False],
        "excluded_from_fit": [False, False, False, True, True, False, False],
        "exclusion_statistic": [0.0, 0.0, 0.0, 6.0, 9.0, 0.0, 0.0],
    })
    moved = pd.DataFrame({"point": ["F", "G", "C"], "displacement_normal_mm": [-4.0, 30.0, 12.0]})
    out = large.targets_that_matter(table, moved)
    assert out["point"].tolist() == ["B", "C", "A", "G", "F", "E", "D"]
    assert out["reason"].tolist()[:4] == ["beyond tolerance", "beyond tolerance", "possibly beyond tolerance",
                                          "moved significantly"]
    assert out["moved"].tolist() == [False, True, False, True, True, False, False]
    assert large.targets_that_matter(table)["point"].tolist() == ["B", "C", "A", "E", "D"]
    cut = large.capped(list("abcde"), 2)
    assert cut == {"rows": ["a", "b"], "total": 5, "more": 3}


def test_residual_cells_are_the_means_of_their_observations():
    rng = np.random.default_rng(5)
    n = 4000
    res = pd.DataFrame({"station": rng.choice(["S1", "S2"], n), "x": rng.uniform(-8, 8, n),
                        "y": rng.uniform(-6, 6, n), "vx": rng.normal(0, 1e-3, n) + 2e-3, "vy": rng.normal(0, 1e-3, n),
                        "outlier": rng.random(n) < 0.05})
    cells = network.residual_cells(res, (4, 3))
    ok = res[~res["outlier"]]
    assert cells["n"].sum() == len(ok) and (cells["n"] >= network.RESIDUAL_CELL_MIN).all()
    first = cells.iloc[0]
    near = (np.abs(ok["x"] - first["x"]) < 2) & (np.abs(ok["y"] - first["y"]) < 2)
    inside = ok[(ok["station"] == first["station"]) & near]
    assert first["vx"] == pytest.approx(inside["vx"].mean()) and first["n"] == len(inside)
    assert network.cell_magnification(cells) > 0
