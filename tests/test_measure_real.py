"""The measure stage on real photographs: the 21 of DBAT's camcal project against PhotoModeler's measurements of
the same photographs (``../shared/realdata/dbat-camcal-photos``, ``../shared/realdata/dbat-camcal``), and every
refusal of bad input on a copy of three of them (docs/measure.md)."""

from __future__ import annotations

import shutil
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from conftest import ENV, REPO, SHARED
from pipeline.core.measure import photograph
from pipeline.errors import PipelineError
from pipeline.stages import measure

PHOTOS = SHARED / "realdata" / "dbat-camcal-photos"
REFERENCE = SHARED / "realdata" / "dbat-camcal" / "observations.csv"

pytestmark = pytest.mark.skipif(not PHOTOS.is_dir(), reason="../shared/realdata/dbat-camcal-photos is not beside "
                                "the repository")


@pytest.fixture(scope="module")
def measured_build(tmp_path_factory):
    """All 21 photographs measured once (the measure stage, in this process): what it returned and its build
    folder, which the calibration on our measurements goes on from."""
    build = tmp_path_factory.mktemp("ours")
    return measure.main(PHOTOS, build), build


@pytest.fixture(scope="module")
def measured(measured_build):
    """All 21 photographs measured, and PhotoModeler's points of the same photographs."""
    reference = pd.read_csv(REFERENCE, dtype={"station": str, "point": str})
    return measured_build[0], reference


def _paired(result, reference):
    ours = result["observations"].astype({"point": str})
    return reference.merge(ours, on=["station", "point"], suffixes=("_pm", ""), how="left")


def test_nearly_every_photomodeler_point_is_found_with_its_id(measured):
    result, reference = measured
    paired = _paired(result, reference)
    found = paired["x"].notna()
    # the goal: at least 99 % of PhotoModeler's 2,074 image points, with the same id
    assert found.mean() >= 0.99, f"{int(found.sum())} of {len(paired)}"
    # ... and none with another: every point we name lies where PhotoModeler has that id (a neighbouring
    # target is 100 px or more away; the two measurements differ by tenths of a pixel)
    distance = np.hypot(paired["x"] - paired["x_pm"], paired["y"] - paired["y_pm"])[found]
    assert distance.max() < 2.0
    ours = result["observations"].astype({"point": str})
    extra = ours.merge(reference, on=["station", "point"], how="left", indicator=True)
    assert (extra["_merge"] == "left_only").sum() == 0  # no point PhotoModeler did not mark there


def test_the_centres_agree_with_photomodeler(measured):
    """PhotoModeler marks the centre of the ellipse it sees; ours is that centre plus the perspective
    eccentricity (docs/measure.md). Like with like (our centres less their eccentricity) the median distance
    is 0.070 px, the issue's goal 0.1 px; with the eccentricity, 0.12 px, and each photograph's mean
    difference is then its mean eccentricity (within 0.05 px, against up to 0.15 px without it): PhotoModeler
    does not correct it. Measured in the luma instead of the green channel the median was 0.17 px: the lens's
    lateral chromatic aberration, a scale of some 3e-4 between the channels."""
    result, reference = measured
    paired = _paired(result, reference).dropna(subset=["x"])
    dx, dy = paired["x"] - paired["x_pm"], paired["y"] - paired["y_pm"]
    ex, ey = paired["eccentricity_x"], paired["eccentricity_y"]
    assert np.median(np.hypot(dx - ex, dy - ey)) <= 0.1
    assert np.median(np.hypot(dx, dy)) <= 0.15
    means = pd.DataFrame({"station": paired["station"], "dx": dx - ex, "dy": dy - ey}).groupby("station").mean()
    assert np.hypot(means["dx"], means["dy"]).max() < 0.08


def test_clutter_is_not_taken_for_a_target(measured):
    """Arcs of the control marks, the books, the basket and the wood grain give blobs, none identified."""
    result, _ = measured
    detections = result["detections"]
    identified = detections[detections["point"] != ""]
    assert len(identified) == len(result["observations"])
    # the clutter is there, and rejected: some of it round enough to pass for a target's image by its shape
    assert (detections["rejected"] != "").sum() > len(identified)
    assert (detections["rejected"] == photograph.NOT_A_TARGET).sum() >= 21
    summary = result["summary"]
    assert summary["measured"] == 21 and summary["totals"]["identified"] == len(result["observations"])


# ---------------------------------------------------------------------------------------------
# bad input, each one located message, on three of the photographs


STATIONS = ("P8250037", "P8250038", "P8250039")


@pytest.fixture
def small(tmp_path):
    """A project of three of the real photographs (copied), their seeds, the layout and the control."""
    folder = tmp_path / "photos"
    (folder / "images").mkdir(parents=True)
    for station in STATIONS:
        shutil.copy(PHOTOS / "images" / f"{station}.JPG", folder / "images")
    for name in ("project.toml", "targets.csv", "control.csv"):
        shutil.copy(PHOTOS / name, folder)
    seeds = pd.read_csv(PHOTOS / "seeds.csv", dtype=str)
    seeds[seeds["station"].isin(STATIONS)].to_csv(folder / "seeds.csv", index=False)
    return folder


def _refused(folder) -> str:
    with pytest.raises(PipelineError) as info:
        measure.run(folder)
    return str(info.value)


def test_the_small_project_is_measured(small):
    result = measure.run(small)
    assert result["summary"]["measured"] == 3
    assert len(result["observations"]) >= 297


def test_both_observations_and_photographs(small):
    (small / "observations.csv").write_text("station,point,x,y\n")
    message = _refused(small)
    assert "observations.csv" in message and "images/" in message


def test_a_truncated_photograph(small):
    path = small / "images" / "P8250038.JPG"
    path.write_bytes(path.read_bytes()[:30000])
    assert _refused(small).startswith("images/P8250038.JPG: ")


def test_an_unreadable_photograph(small):
    (small / "images" / "P8250038.JPG").write_text("not an image")
    assert "images/P8250038.JPG" in _refused(small)


def test_a_photograph_of_the_wrong_size(small):
    from PIL import Image

    path = small / "images" / "P8250038.JPG"
    with Image.open(path) as image:
        image.resize((1136, 852)).save(path)
    message = _refused(small)
    assert "images/P8250038.JPG" in message and "1136 x 852" in message and "2272 x 1704" in message


def test_a_photograph_without_seeds(small):
    seeds = pd.read_csv(small / "seeds.csv", dtype=str)
    seeds[seeds["station"] != "P8250039"].to_csv(small / "seeds.csv", index=False)
    message = _refused(small)
    assert "images/P8250039.JPG" in message and "0 seed(s)" in message


def _refused_with_seed(small, row: int, column: str, value: str) -> str:
    """The refusal of the project with one cell of seeds.csv changed (``row`` 0-based after the header)."""
    seeds = pd.read_csv(small / "seeds.csv", dtype=str)
    seeds.loc[row, column] = value
    seeds.to_csv(small / "seeds.csv", index=False)
    return _refused(small)


def test_a_seed_outside_its_photograph(small):
    message = _refused_with_seed(small, 2, "y", "1800")
    assert message.startswith("seeds.csv, line 4, column y") and "outside photograph" in message


def test_a_seed_of_an_unknown_point(small):
    message = _refused_with_seed(small, 1, "point", "1005")
    assert message.startswith("seeds.csv, line 3, column point: value '1005'") and "targets.csv" in message


def test_a_seed_of_a_station_without_a_photograph(small):
    (small / "images" / "P8250039.JPG").unlink()
    message = _refused(small)
    assert message.startswith("seeds.csv, line") and "'P8250039'" in message and "without a photograph" in message


def test_a_station_without_a_photograph(small):
    with open(small / "project.toml", "a") as fh:
        fh.write('\n[stations.camera_of]\nP8250099 = "c4040z"\n')
    message = _refused(small)
    assert "stations.camera_of.P8250099" in message and "no photograph" in message


def test_a_photograph_without_a_station(small):
    toml = (small / "project.toml").read_text().replace('[stations]\ncamera = "c4040z"', "[stations]")
    toml += '\n[camera.other]\nunits = "px"\nprincipal_distance = 7.3\npixel_size = 0.003191103286\n' \
            'image_size = [2272, 1704]\nsigma = 0.1\n'
    (small / "project.toml").write_text(toml)
    message = _refused(small)
    assert "P8250037" in message and "stations.camera" in message


def test_a_photograph_where_the_targets_are_not_found(small):
    toml = (small / "project.toml").read_text().replace('polarity = "dark"', 'polarity = "bright"')
    (small / "project.toml").write_text(toml)
    message = _refused(small)
    assert message.startswith("images/P8250037.JPG: ")


def test_a_photograph_its_seeds_cannot_orient(small):
    """Two seeds of one photograph name each other's points (a mix-up): the stage stops naming the photograph,
    or, with leave_out_unoriented, leaves it out and lists it."""
    seeds = pd.read_csv(small / "seeds.csv", dtype=str)
    rows = seeds.index[seeds["station"] == "P8250038"]
    seeds.loc[rows[:2], "point"] = seeds.loc[rows[:2], "point"].iloc[::-1].to_numpy()
    seeds.to_csv(small / "seeds.csv", index=False)
    message = _refused(small)
    assert message.startswith("images/P8250038.JPG: ")
    toml = (small / "project.toml").read_text().replace("[measure]", "[measure]\nleave_out_unoriented = true")
    (small / "project.toml").write_text(toml)
    result = measure.run(small)
    assert [p["station"] for p in result["summary"]["left_out"]] == ["P8250038"]
    assert set(result["observations"]["station"]) == {"P8250037", "P8250039"}


def test_seeds_all_at_one_place(small):
    seeds = pd.read_csv(small / "seeds.csv", dtype=str)
    rows = seeds.index[seeds["station"] == "P8250038"]
    seeds.loc[rows, ["x", "y"]] = seeds.loc[rows[0], ["x", "y"]].to_numpy()
    seeds.to_csv(small / "seeds.csv", index=False)
    message = _refused(small)
    assert message.startswith("images/P8250038.JPG: cannot be oriented from its seeds")


def test_the_command_line_refuses_in_one_line_and_writes_nothing(small, tmp_path):
    (small / "images" / "P8250038.JPG").write_bytes(b"\xff\xd8\xff")
    build = tmp_path / "build"
    proc = subprocess.run([sys.executable, "-m", "pipeline", "measure", str(small), "--build", str(build)],
                          env=ENV, capture_output=True, text=True, cwd=REPO)
    assert proc.returncode == 2
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("error: images/P8250038.JPG: ")
    assert not (build / "measure").exists()


def test_calibrate_on_our_measurements_fits_as_well_as_on_photomodelers(measured_build, tmp_path):
    """make calibrate of the photographs project (the measure stage's points, its poses as the initial values)
    against the same project.toml on PhotoModeler's 2,074 points: the RMS image residual no larger (the issue's
    goal), measured 0.15001 px against 0.15201 px (in the luma instead of the green channel it was 0.15246 px,
    0.3 % larger); both are held by the same misfit of the lens model (residuals at the edge 5 times those at
    the centre)."""
    from conftest import run_stage

    ours = measured_build[1]  # the measure stage's build (the module's one measurement of the photographs)
    for stage in ("import", "triangulate", "calibrate"):
        run_stage(stage, PHOTOS, ours)
    theirs = tmp_path / "photomodeler"
    theirs.mkdir()
    shutil.copy(PHOTOS / "project.toml", theirs)
    shutil.copy(PHOTOS / "control.csv", theirs)
    shutil.copy(REFERENCE, theirs / "observations.csv")
    for stage in ("import", "triangulate", "calibrate"):
        run_stage(stage, theirs, tmp_path / "build-photomodeler")
    import json

    rms = [json.loads((build / "calibrate" / "summary.json").read_text())["rms_residual_um"]
           for build in (ours, tmp_path / "build-photomodeler")]
    assert rms[0] <= rms[1], rms
