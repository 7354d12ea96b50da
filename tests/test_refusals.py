"""Inputs that cannot give a trustworthy result are refused in one line, at the stage that can tell, with
nothing written by that stage: sigmas far outside the others, control points and distances that do not fit
the images, a scale that makes the tower another size than its design, a numerical breakdown.  And a
photograph that holds the block weakly is a warning naming it."""

from __future__ import annotations

import csv
import json
import os

import numpy as np
import pandas as pd
import pytest

from pipeline.errors import PipelineError

from conftest import run_until_error, sample_copy, similarity


def append_toml(folder, text):
    with open(folder / "project.toml", "a") as f:
        f.write("\n" + text + "\n")


def with_row_sigmas(folder, odd_row: int, odd_value: str):
    """observations.csv with sigma_x, sigma_y columns: the camera's sigma, one row ``odd_value``."""
    path = folder / "observations.csv"
    rows = list(csv.reader(path.open()))
    rows[0] += ["sigma_x", "sigma_y"]
    for i, row in enumerate(rows[1:], start=1):
        row += [odd_value, odd_value] if i == odd_row else ["0.02584", "0.02584"]
    with path.open("w", newline="") as f:
        csv.writer(f).writerows(rows)


def write_control(folder, names, offset_m):
    """control.csv from the simulation's truth for ``names`` (sigma 5 mm), the first moved by ``offset_m`` in X."""
    truth = pd.read_csv(folder / "truth" / "points.csv", dtype={"point": str}).set_index("point")
    control = truth.loc[list(names), ["X", "Y", "Z"]].reset_index()
    control.loc[0, "X"] += offset_m
    for c in "XYZ":
        control[f"sigma_{c}"] = 0.005
    control.to_csv(folder / "control.csv", index=False)


def one_error(tmp_path, capsys, folder, stage, *words):
    failed, lines = run_until_error(folder, tmp_path / "b", capsys)
    assert failed == stage and len(lines) == 1, (failed, lines)
    for w in words:
        assert w in lines[0], lines[0]
    assert not (tmp_path / "b" / stage).exists()
    return lines[0]


# --- sigmas far outside the others are typing errors, refused at load or import ---------------------------

def test_a_row_sigma_far_off_the_cameras_is_named_at_its_line(tmp_path, capsys):
    folder = sample_copy(tmp_path)
    with_row_sigmas(folder, 6, "1e-300")
    one_error(tmp_path, capsys, folder, "import", "observations.csv, line 7, column sigma_x", "1e-300",
              "1000 times off")


def test_row_sigmas_within_the_spread_are_read(tmp_path, capsys):
    folder = sample_copy(tmp_path)
    with_row_sigmas(folder, 6, "2.0")  # 77 times the camera's: a poor measurement, weighted as such
    assert run_until_error(folder, tmp_path / "b", capsys, stages=("import",)) == (None, [])


@pytest.mark.parametrize("distance,sigma,why", [("20.355", "1e-300", "below 1e-08 of its distance"),
                                                ("20.355", "1e300", "above 0.1 of its distance"),
                                                ("1e9", "0.002", "below 1e-08 of its distance")])
def test_a_distance_sigma_out_of_all_proportion_is_refused(tmp_path, capsys, distance, sigma, why):
    folder = sample_copy(tmp_path)
    text = (folder / "distances.csv").read_text().splitlines()
    text[1] = ",".join(text[1].split(",")[:2] + [distance, sigma])
    (folder / "distances.csv").write_text("\n".join(text) + "\n")
    one_error(tmp_path, capsys, folder, "import", "distances.csv, line 2, column sigma", why)


def test_a_camera_sigma_out_of_all_proportion_is_refused(tmp_path, capsys):
    folder = sample_copy(tmp_path)
    toml = (folder / "project.toml").read_text().replace("sigma = 0.02584", "sigma = 1e-300")
    (folder / "project.toml").write_text(toml)
    one_error(tmp_path, capsys, folder, "import", "camera.telemar.sigma", "of the format's diagonal")


# --- control points that do not fit the images ----------------------------------------------------------

CONTROL = ("M01R01", "M12R10", "M24R20", "M30R05")


def test_a_control_point_10_m_off_among_four_is_named(tmp_path, capsys):
    folder = sample_copy(tmp_path)
    write_control(folder, CONTROL, 10.0)
    line = one_error(tmp_path, capsys, folder, "triangulate", "control point M01R01 does not fit the images")
    assert "10 m from where the other 3" in line


def test_three_control_points_that_do_not_fit_are_refused_with_their_misses(tmp_path, capsys):
    folder = sample_copy(tmp_path)
    write_control(folder, CONTROL[:3], 10.0)
    line = one_error(tmp_path, capsys, folder, "triangulate", "the control points do not fit the images")
    assert all(name in line for name in CONTROL[:3])


def test_a_control_point_half_a_metre_off_is_not_blamed_on_its_rays(tmp_path, capsys):
    """0.5 m at a 5 mm sigma: the block bends towards it, and the blunder test would reject the point's rays
    (and with them a distance's end point) until it no longer holds the block; round 1 names it instead."""
    folder = sample_copy(tmp_path)
    write_control(folder, CONTROL, 0.5)
    line = one_error(tmp_path, capsys, folder, "triangulate", "the control points do not fit the images")
    assert "the images alone put M01R01" in line


def test_sound_control_is_accepted(tmp_path, capsys):
    folder = sample_copy(tmp_path)
    write_control(folder, CONTROL, 0.0)
    assert run_until_error(folder, tmp_path / "b", capsys, stages=("import", "triangulate")) == (None, [])


# --- distances -------------------------------------------------------------------------------------------

def test_a_third_distance_two_percent_off_is_named_not_absorbed(tmp_path, capsys):
    """20.0 m for a true 20.38 m: below the round-1 share, its end points' rays were rejected until every
    distance had lost an end point and the scale was gone; now the contradiction is named."""
    folder = sample_copy(tmp_path)
    with open(folder / "distances.csv", "a") as f:
        f.write("M12R10,M16R10,20.0,0.002\n")
    one_error(tmp_path, capsys, folder, "triangulate", "the distance M12R10-M16R10 20 m", "contradicts the others",
              "20.355", "20.3594")


def test_distances_in_the_wrong_unit_meet_the_design(tmp_path, capsys):
    """Distances in centimetres: a consistent scale, so only the design can tell."""
    folder = sample_copy(tmp_path)
    (folder / "distances.csv").write_text("from,to,distance,sigma\nM01R01,M04R01,2035.5,0.2\n"
                                          "M19R01,M22R01,2035.94,0.2\n")
    one_error(tmp_path, capsys, folder, "fit", "fitted throat radius", "100 times the design's 25 m",
              "distances.csv")


# --- weak photographs and numerical breakdown ----------------------------------------------------------

def test_a_photograph_of_one_meridian_is_a_warning_with_its_centre_sigma(tmp_path, capsys):
    folder = sample_copy(tmp_path)
    obs = pd.read_csv(folder / "observations.csv", dtype=str)
    keep = (obs["station"] != "S1-1") | obs["point"].str.startswith("M07")
    obs[keep].to_csv(folder / "observations.csv", index=False)
    assert run_until_error(folder, tmp_path / "b", capsys, stages=("import", "triangulate")) == (None, [])
    summary = json.loads((tmp_path / "b" / "triangulate" / "summary.json").read_text())
    weak = [w for w in summary["warnings"] if w.startswith("station ")]
    assert len(weak) == 1 and weak[0].startswith("station S1-1: its 8 targets lie nearly on one line"), weak
    stations = pd.read_parquet(tmp_path / "b" / "triangulate" / "stations.parquet").set_index("station")
    sigma = np.sqrt((stations[["sigma_Xc", "sigma_Yc", "sigma_Zc"]] ** 2).sum(axis=1))
    assert f"known to {sigma['S1-1']:.3g} m only" in weak[0]
    assert sigma["S1-1"] > 10 * sigma.median()
    # the sigma is honest: the centre's actual error, after the similarity of the targets onto the truth
    # (a free network), is metres, and within three of its sigmas
    points = pd.read_parquet(tmp_path / "b" / "triangulate" / "points.parquet").set_index("point")
    truth = pd.read_csv(folder / "truth" / "points.csv", dtype={"point": str}).set_index("point")
    common = points.index.intersection(truth.index)
    s, R, t = similarity(points.loc[common, ["X", "Y", "Z"]].to_numpy(), truth.loc[common, ["X", "Y", "Z"]].to_numpy(),
                         with_scale=True)
    centre = s * R @ stations.loc["S1-1", ["Xc", "Yc", "Zc"]].to_numpy(float) + t
    true_centre = pd.read_csv(folder / "truth" / "stations.csv").set_index("station").loc["S1-1", ["Xc", "Yc", "Zc"]]
    error = np.linalg.norm(centre - true_centre.to_numpy(float))
    assert 0.5 < error < 3 * sigma["S1-1"], (error, sigma["S1-1"])


def test_a_numerical_breakdown_is_a_diagnosis(tmp_path):
    """k = 1e14 (refused at load; set here behind the settings' back) makes the normal equations indefinite:
    the adjustment says so in one message naming the round, not in a traceback."""
    from pipeline.core.block import adjustment as blocks
    from pipeline.core.block.initial import approximate
    from pipeline.io import blocks as block_io
    from pipeline.io.paths import BuildPaths
    from pipeline.io.settings import load_settings
    from pipeline.stages import import_

    folder = sample_copy(tmp_path)
    import_.main(folder, tmp_path / "b")
    settings = load_settings(folder / "project.toml")
    block, _ = block_io.load_block(block_io.read_import(BuildPaths(tmp_path / "b").import_), settings.adjustment)
    block = blocks.replace_adjustment(block, constraint_weight=1e14)
    a, X, _ = approximate(block)
    norm = blocks.normalisation(block, X)
    with pytest.raises(PipelineError, match="the block adjustment broke down in round 1") as err:
        blocks.adjust_block(block, norm, blocks.dlt_model(block, norm), a, X)
    assert "\n" not in str(err.value)


def test_one_plate_coordinate_typed_millimetres_wrong_is_left_out_before_round_1(tmp_path, capsys):
    """x of S4-2/M17R04 typed 0 instead of -73.71612 (3000 sigma): without the guard the first round did not
    converge and the distances were blamed; in calibrate the block came out 12 % small."""
    folder = sample_copy(tmp_path)
    path = folder / "observations.csv"
    text = path.read_text()
    assert "S4-2,M17R04,-73.71612,16.62022" in text
    path.write_text(text.replace("S4-2,M17R04,-73.71612,16.62022", "S4-2,M17R04,0,16.62022"))
    assert run_until_error(folder, tmp_path / "b", capsys) == (None, [])
    for stage in ("triangulate", "calibrate"):
        res = pd.read_parquet(tmp_path / "b" / stage / "residuals.parquet")
        row = res[(res["station"] == "S4-2") & (res["point"] == "M17R04")].iloc[0]
        assert row["rejection_reason"].startswith("gross before the adjustment"), (stage, row["rejection_reason"])
        assert (res["rejected_in_round"] > 0).sum() <= 3  # the error and the unmutated sample's one or two
    shape = json.loads((tmp_path / "b" / "fit" / "shape.json").read_text())
    assert abs(shape["r"] - 25.0) < 0.05 and abs(shape["c"] - 56.04) < 0.2


# --- the file system -----------------------------------------------------------------------------------

def cli_lines(capsys, *args):
    from pipeline.__main__ import main as cli

    code = cli(list(args))
    return code, [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("error:")]


def test_a_build_path_that_is_a_file_is_one_line(tmp_path, capsys):
    folder = sample_copy(tmp_path)
    (tmp_path / "build").write_text("not a folder")
    code, lines = cli_lines(capsys, "import", str(folder), "--build", str(tmp_path / "build"))
    assert code == 2 and len(lines) == 1 and "is a file where a folder is needed" in lines[0], lines


@pytest.mark.parametrize("how", ["folder", "dangling link"])
def test_an_observations_file_that_cannot_be_read_is_one_line(tmp_path, capsys, how):
    folder = sample_copy(tmp_path)
    (folder / "observations.csv").unlink()
    if how == "folder":
        (folder / "observations.csv").mkdir()
    else:
        (folder / "observations.csv").symlink_to(tmp_path / "nowhere.csv")
    code, lines = cli_lines(capsys, "import", str(folder), "--build", str(tmp_path / "b"))
    assert code == 2 and len(lines) == 1 and "observations.csv" in lines[0], lines
    assert not (tmp_path / "b" / "import").exists()


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a read-only folder (CI runs as root)")
def test_a_read_only_build_folder_is_one_line(tmp_path, capsys):
    folder = sample_copy(tmp_path)
    build = tmp_path / "b"
    build.mkdir()
    build.chmod(0o555)
    try:
        code, lines = cli_lines(capsys, "import", str(folder), "--build", str(build))
    finally:
        build.chmod(0o755)
    assert code == 2 and len(lines) == 1 and "permission" in lines[0].lower()


def test_a_principal_distance_ten_times_wrong_is_named_as_the_interior_orientation(tmp_path, capsys):
    folder = sample_copy(tmp_path)
    toml = (folder / "project.toml").read_text().replace("principal_distance = 401.35", "principal_distance = 4013.5")
    (folder / "project.toml").write_text(toml)
    one_error(tmp_path, capsys, folder, "triangulate", "cannot be oriented consistently", "interior orientation")


def test_starts_stopping_at_different_stations_name_the_block_and_at_one_that_station():
    """Which error a block that no start orients gets: the decision itself, on made-up attempts (the case
    above reaches either branch depending on the rounding of the normal equations)."""
    from pipeline.core.block.orientation.network import _orientation_failure

    def attempt(station, n_oriented):
        return {"order": list(range(n_oriented)), "error": PipelineError(
            f"station '{station}' cannot be oriented: no pose fits its 15 intersected points",
            file="observations.csv", column="station", value=station)}

    same = _orientation_failure([attempt("S2", 5), attempt("S2", 9)])
    assert same.value == "S2" and "no pose fits" in same.message
    different = _orientation_failure([attempt("S2", 5), attempt("S3", 9), attempt("S1", 4)])
    assert different.value is None and "cannot be oriented consistently" in different.message
    assert "interior orientation" in different.message and "the furthest: station 'S3'" in different.message
