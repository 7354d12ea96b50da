"""render and report on the cet-iasi sample: the PDF says what the stage outputs say, every figure
shows its data, and nothing needs a display."""

from __future__ import annotations

import html as htmllib
import json
import re
import shutil
import subprocess

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from pipeline.stages import report
from conftest import SAMPLE_GROUP, run_stage  # the fixture ``built`` is conftest's (one build per session)

# with the other readers of the session's sample build, on one worker (conftest.py)
pytestmark = pytest.mark.xdist_group(SAMPLE_GROUP)


def test_summary_figures_equal_the_stage_outputs(built):
    build, text = built
    dev = pd.read_parquet(build / "fit" / "deviations.parquet")
    shape = json.loads((build / "fit" / "shape.json").read_text())
    cal = json.loads((build / "calibrate" / "summary.json").read_text())
    used = dev[~dev["excluded"]]
    # the largest deviations as the tolerance is judged (from the design), the best fit's value there beside them
    design = used["design_deviation_mm"].astype(float)
    for row in (used.loc[design.idxmax()], used.loc[design.idxmin()]):
        assert (f"{row['design_deviation_mm']:.1f} mm ± {row['sigma_design_deviation_mm']:.1f} mm (from the best fit "
                f"there {row['deviation_mm']:.1f} mm) at target {row['point']}") in text
    rms = np.sqrt(np.mean(used["deviation_mm"] ** 2))
    assert f"{rms:.1f} mm over {len(used)} targets" in text
    beyond = int(dev["exceeds_tolerance"].sum())
    assert f"{beyond} of {len(dev)} (" in text
    assert f"{shape['r']:.4f} m" in text and f"{shape['sigma0']:.3f}" in text
    assert f"{cal['sigma0']:.3f}" in text and f"{cal['rms_residual_um']:.1f} µm" in text
    assert f"{cal['K1']:.3e}" in text and f"{cal['sigma_K1']:.1e}" in text
    assert f"{cal['redundancy']}" in text
    possibly = int(dev["possibly_beyond_tolerance"].sum())
    verdict = "beyond the" if beyond else ("within the detection level" if possibly else "within tolerance")
    assert verdict in text
    # beyond and possibly beyond with the deviation's uncertainty: the summary, shape.json and targets.csv agree
    assert f"{possibly} within the detection level of it" in text and "at 95 % confidence" in text
    # what the survey resolves, stated once: k times the median sigma of the deviation the tolerance applies to
    level = shape["tolerance_k"] * np.median(used["sigma_design_deviation_mm"])
    tol = shape["tolerance_mm"]
    assert (f"deviation from the design ±{level:.0f} mm against {tol:.0f} mm (within below {tol - level:.0f}, "
            f"beyond from {tol + level:.0f})") in text
    assert shape["points_beyond_tolerance"] == beyond and shape["points_possibly_beyond_tolerance"] == possibly
    table = pd.read_csv(build / "targets.csv")
    assert int(table["beyond_tolerance"].sum()) == beyond and int(table["possibly_beyond_tolerance"].sum()) == possibly
    sig = dev["sigma_deviation_mm"] * shape["tolerance_k"]
    against = dev["design_deviation_mm"].astype(float).abs()
    assert (dev["exceeds_tolerance"] == (against - sig > shape["tolerance_mm"])).all()
    assert "SIMULATED SURVEY" in text  # the sample is labelled as simulated
    stats = json.loads((build / "assess" / "findings.json").read_text())["statistics"]
    assert sum(z["targets"] for z in stats["by_sector"]) == len(used)
    assert sum(z["targets"] for z in stats["by_zone"].values()) == len(used)
    assert "Deviations by sector" in text
    # the engineer's sections first, the survey's adjustment and calibration in appendices, in this order
    sections = ("1 Summary for the engineer", "2 The fitted shape", "3 Deviation maps and sections",
                "3.1 Local imperfections", "4 Conclusions", "5 Method", "Glossary", "Appendix A: all targets",
                "Appendix B: the survey and the network", "Appendix C: adjustment quality",
                "Appendix D: camera calibration", "Appendix E: provenance")
    body = text[text.index("Figure 1:"):]  # after the contents
    assert [body.index(name) for name in sections] == sorted(body.index(name) for name in sections)
    assert "page 3 of" in text  # page numbers
    assert all(f"Figure {k}" in text for k in range(1, 9))
    # every target is in the appendix table
    assert all(str(p) in text for p in dev["point"].sample(50, random_state=1))


# Appendix A's columns as targets.csv names them, and the decimals each is printed with (the sample's design gives
# the throat's height: the height is above the base)
LISTED_COLUMNS = (("X_m", 3), ("Y_m", 3), ("Z_m", 3), ("sigma_X_mm", 1), ("sigma_Y_mm", 1), ("sigma_Z_mm", 1),
                  ("n_rays", 0), ("azimuth_deg", 1), ("height_above_base_m", 1), ("deviation_mm", 1),
                  ("sigma_deviation_mm", 1), ("radial_deviation_mm", 1), ("design_deviation_mm", 1),
                  ("sigma_design_deviation_mm", 1))


def test_the_appendix_lists_every_target_as_targets_csv_has_it(built):
    """Every target of targets.csv has one line in Appendix A, its values those of the file to the printed
    decimals (half a unit of the last printed digit, and the file's own fourth decimal), its flags as the file's."""
    build, _ = built
    table = pd.read_csv(build / "targets.csv")
    text = subprocess.run(["pdftotext", "-layout", str(build / "report.pdf"), "-"], capture_output=True, text=True,
                          check=True).stdout  # the lines kept (the fixture's text is collapsed to one)
    body = text[text.index("Appendix A: all targets", text.index("Figure 1:")):text.rindex("Appendix B: the survey")]
    names, lines = set(table["point"]), {}
    for line in body.splitlines():
        words = line.split()
        if words and words[0] in names:
            assert words[0] not in lines, f"{words[0]} listed twice"
            lines[words[0]] = words
    assert len(lines) == len(table)
    for row in table.itertuples(index=False):
        words = lines[row.point]
        for (column, decimals), word in zip(LISTED_COLUMNS, words[1:]):
            value = getattr(row, column)
            if not np.isfinite(value):
                assert word == "–", (row.point, column, word)
            else:
                difference = float(word) - value
                if column == "azimuth_deg":  # printed in [0, 360): 359.97 is 0.0
                    difference = (difference + 180.0) % 360.0 - 180.0
                assert abs(difference) <= 0.5 * 10.0 ** -decimals + 5e-5 + 1e-9, (row.point, column, word)
        flags = words[1 + len(LISTED_COLUMNS)] if len(words) > 1 + len(LISTED_COLUMNS) else ""
        expected = ("x" * row.excluded_from_fit + "!" * row.beyond_tolerance + "~" * row.possibly_beyond_tolerance
                    + "?" * (not row.checked))
        assert flags == expected, (row.point, flags, expected)


def test_every_figure_shows_its_data(built):
    build, _ = built
    figures = json.loads((build / "render" / "figures.json").read_text())["figures"]
    dev = pd.read_parquet(build / "fit" / "deviations.parquet")
    used = dev[~dev["excluded"]]
    assert [f["number"] for f in figures] == list(range(1, len(figures) + 1)) and len(figures) >= 8
    for f in figures:
        img = np.asarray(Image.open(build / "render" / f["file"]).convert("RGB"))
        ink = np.mean(np.any(img < 245, axis=2))
        colours = len(np.unique(img.reshape(-1, 3)[::7], axis=0))
        assert ink > 0.04 and colours > 50, (f["file"], ink, colours)
        assert img.shape[1] >= 900
    best = next(f for f in figures if f["file"] == "map_best_fit.png")
    lo, hi = best["range"]["values_mm"]
    assert lo == pytest.approx(used["deviation_mm"].min()) and hi == pytest.approx(used["deviation_mm"].max())
    assert best["range"]["colour_limit_mm"] >= max(abs(lo), abs(hi))  # nothing clipped
    assert best["range"]["x"] == [0.0, 360.0]
    assert best["range"]["y_m"][0] <= used["height_m"].min() and best["range"]["y_m"][1] >= used["height_m"].max()
    design = next(f for f in figures if f["file"] == "map_design.png")
    assert design["range"]["values_mm"][1] == pytest.approx(used["design_deviation_mm"].astype(float).max())


def test_tables_beside_the_pdf(built):
    build, _ = built
    targets = pd.read_csv(build / "targets.csv")
    dev = pd.read_parquet(build / "fit" / "deviations.parquet")
    assert len(targets) == len(dev) and set(targets["point"].astype(str)) == set(dev["point"])
    np.testing.assert_allclose(targets["deviation_mm"], dev["deviation_mm"], atol=1e-4)
    grid = pd.read_csv(build / "deviation_grid.csv", index_col=0)
    assert grid.columns[0] == "0" and grid.columns[-1] == "360"
    assert np.nanmax(np.abs(grid.to_numpy())) <= np.abs(dev["deviation_mm"]).max() + 1e-6  # linear: no overshoot
    # periodic: the columns at 0 and 360 deg are the same field
    np.testing.assert_allclose(grid["0"].to_numpy(), grid["360"].to_numpy(), atol=1e-6, equal_nan=True)


NOT_FINAL = "stopped at its iteration limit without converging"


def html_text(html: str) -> str:
    """The text of the report's HTML as the PDF prints it: without the head, the tags and the entities,
    whitespace collapsed to single spaces (as :func:`conftest.pdf_text`)."""
    body = re.sub(r"<(head|style)\b.*?</\1>", " ", html, flags=re.S)
    return " ".join(htmllib.unescape(re.sub(r"<[^>]+>", " ", body)).split())


def _report_after_editing(built, tmp_path, file, changes):
    """The assess stage on a copy of the build whose ``file`` (JSON) has ``changes``, then the report's HTML of
    it (what the report stage prints to the PDF, without the printing): its text."""
    build, _ = built
    copy = tmp_path / "build"
    shutil.copytree(build, copy)
    record = json.loads((copy / file).read_text())
    (copy / file).write_text(json.dumps(record | changes))
    project = build.parent / "cet-iasi"
    run_stage("assess", project, copy)
    html, _ = report.report_html(*report.read_inputs(project, copy))
    return html_text(html)


def test_a_converged_build_says_nothing_about_iteration_limits(built):
    _, text = built
    assert NOT_FINAL not in text


def test_an_unconverged_calibration_is_stated(built, tmp_path):
    text = _report_after_editing(built, tmp_path, "calibrate/summary.json",
                                 {"converged": False, "last_correction_m": 0.012})
    line = ("The calibrate adjustment stopped at its iteration limit without converging (last largest point "
            "correction 0.012 m): its results are not final.")
    assert text.count(line) == 2  # on the summary page and in the adjustment quality
    first = text.index(line)
    assert first < text.index("Largest outward")  # the summary page
    quality = text.index("Appendix C: adjustment quality", first)
    assert quality < text.rindex(line) < text.index("Appendix D: camera calibration", first)
    assert "shape fit (Gauss-Helmert" not in text and "triangulate adjustment" not in text


def test_an_unconverged_shape_fit_is_stated(built, tmp_path):
    text = _report_after_editing(built, tmp_path, "fit/shape.json", {"converged": False, "last_step": 0.00034})
    line = ("The shape fit (Gauss-Helmert adjustment of the hyperboloid) stopped at its iteration limit without "
            "converging (last step 0.00034): its results are not final.")
    assert text.count(line) == 2  # on the summary page and in the fitted shape
    first = text.index(line)
    assert first < text.index("Largest outward")  # the summary page
    assert text.index("2 The fitted shape", first) < text.rindex(line) < text.index("3 Deviation maps", first)
    assert "calibrate adjustment" not in text


def test_every_page_is_a_third_full_and_no_text_overlaps(built, tmp_path):
    """Every page but the last holds content down to a third of its height at least, and no two words of the
    text overlap; the two checks catch a near-empty page and overlapping words in a PDF made to have them."""
    import weasyprint

    from pdfpages import overlapping_words, page_fill

    build, _ = built
    fill = page_fill(build / "report.pdf")
    assert all(f >= 1 / 3 for f in fill[:-1]), [(i + 1, round(f, 2)) for i, f in enumerate(fill) if f < 1 / 3]
    assert overlapping_words(build / "report.pdf") == []
    bad = tmp_path / "bad.pdf"
    weasyprint.HTML(string='<p style="position:absolute; top:10mm">overlapping words</p>'
                           '<p style="position:absolute; top:11mm; left:2mm">overlapping words</p>'
                           '<p style="page-break-before: always">nearly empty</p><p style="page-break-before: always">'
                           + "<br>" * 60 + 'last</p>').write_pdf(bad)
    assert overlapping_words(bad) and page_fill(bad)[1] < 1 / 3
