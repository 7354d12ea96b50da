"""The import stage: conversions, outputs, and one test for every kind of bad input."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from pipeline.stages import import_ as import_survey
from pipeline.__main__ import main as cli
from pipeline.errors import PipelineError
from pipeline.io.tables import read_provenance, sha256_of

from conftest import MM_PROJECT, observation_rows

PX_PROJECT = """
[project]
name = "digital"
epoch = "2026-01-02"

[camera.cam]
units = "px"
principal_distance = 24.0
pixel_size = 0.0039
image_size = [6000, 4000]
sigma = 0.5

[stations]
camera = "cam"
"""


def csv(*rows, header="station,point,x,y"):
    return header + "\n" + "\n".join(rows) + "\n"


def expect_error(folder, *fragments):
    with pytest.raises(PipelineError) as info:
        import_survey.run(folder)
    text = str(info.value)
    assert "\n" not in text
    for fragment in fragments:
        assert fragment in text, text
    return text


# --- good input -------------------------------------------------------------------------------

def test_writes_all_tables_with_provenance(make_project, tmp_path):
    folder = make_project(distances="from,to,distance,sigma\nP0,P7,12.5,0.002\n",
                          control="point,X,Y,Z,sigma_X,sigma_Y,sigma_Z\nP1,1,2,3,0.01,0.01,0.02\n")
    build = tmp_path / "build"
    import_survey.main(folder, build)
    out = build / "import"
    obs = pd.read_parquet(out / "observations.parquet")
    assert list(obs.columns[:8]) == ["station", "point", "camera", "x", "y", "sigma_x", "sigma_y", "rho_xy"]
    assert len(obs) == 16 and (obs["sigma_x"] == 0.003).all()
    for name in ("stations", "cameras", "points", "distances", "control", "observations"):
        record = read_provenance(out / f"{name}.parquet")
        assert record["stage"] == "import" and record["version"]
        assert record["inputs"]["observations.csv"] == sha256_of(folder / "observations.csv")
        assert record["inputs"]["control.csv"] == sha256_of(folder / "control.csv")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["points"] == 8 and summary["stations"] == 2 and summary["distances"] == 1
    assert json.loads((out / "project.json").read_text())["camera"]["main"]["sigma_mm"] == 0.003
    assert not [p for p in build.iterdir() if p.name.startswith(".")]  # no temporary left


def test_px_to_mm_hand_computed(make_project):
    """6000 x 4000 px of 3.9 um: the image centre is (0, 0); the top-left corner is (-11.7, +7.8) mm."""
    rows = ["S0,A,3000,2000", "S1,A,0,0", "S0,B,6000,4000", "S1,B,1000,3000.5"]
    rows += [f"S{s},Q{p},{100 + 50 * p},{200 + 30 * p}" for s in (0, 1) for p in range(6)]
    rows = [r + ",0.5,0.25" for r in rows]  # per-row sigmas in px
    folder = make_project(toml=PX_PROJECT, observations=csv(*rows, header="station,point,x,y,sigma_x,sigma_y"))
    obs = import_survey.run(folder)["observations"].set_index(["station", "point"])
    assert obs.loc[("S0", "A"), ["x", "y"]].tolist() == pytest.approx([0.0, 0.0], abs=1e-12)
    assert obs.loc[("S1", "A"), ["x", "y"]].tolist() == pytest.approx([-11.7, 7.8], abs=1e-12)
    assert obs.loc[("S0", "B"), ["x", "y"]].tolist() == pytest.approx([11.7, -7.8], abs=1e-12)
    # (1000 - 3000) * 0.0039 = -7.8 ; (2000 - 3000.5) * 0.0039 = -3.90195
    assert obs.loc[("S1", "B"), ["x", "y"]].tolist() == pytest.approx([-7.8, -3.90195], abs=1e-12)
    assert obs.loc[("S1", "B"), ["sigma_x", "sigma_y"]].tolist() == pytest.approx([0.00195, 0.000975])


def test_byte_order_mark_and_windows_line_endings_are_accepted(make_project):
    body = "station,point,x,y\r\n" + "\r\n".join(observation_rows()) + "\r\n"
    folder = make_project(observations="\ufeff" + body)
    (folder / "observations.csv").write_bytes(("\ufeff" + body).encode("utf-8"))
    obs = import_survey.run(folder)["observations"]
    assert list(obs.columns[:2]) == ["station", "point"] and len(obs) == 16
    assert obs["x"].dtype == np.float64 and not obs["point"].str.contains("\r").any()


def test_point_seen_by_one_station_is_dropped_and_counted(make_project, tmp_path):
    rows = observation_rows() + ["S0,LONELY,1.0,2.0"]
    folder = make_project(observations=csv(*rows))
    result = import_survey.main(folder, tmp_path / "b")
    assert "LONELY" not in set(result["observations"]["point"])
    summary = json.loads((tmp_path / "b" / "import" / "summary.json").read_text())
    assert summary["points_dropped_single_station"] == ["LONELY"] and summary["warnings"]


def test_single_ray_control_point_is_kept(make_project):
    rows = observation_rows() + ["S0,CP,1.0,2.0"]
    folder = make_project(observations=csv(*rows),
                          control="point,X,Y,Z,sigma_X,sigma_Y,sigma_Z\nCP,1,2,3,0.01,0.01,0.01\n")
    assert "CP" in set(import_survey.run(folder)["observations"]["point"])


def test_identifiers_stay_text(make_project):
    rows = [r.replace("P1,", "NA,").replace("P2,", "007,") for r in observation_rows()]
    obs = import_survey.run(make_project(observations=csv(*rows)))["observations"]
    assert {"NA", "007"} <= set(obs["point"])


# --- bad input: one line naming file, line, column and value --------------------------------

def test_missing_observations_file(make_project):
    folder = make_project()
    (folder / "observations.csv").unlink()
    expect_error(folder, "observations.csv", "required file is missing")


def test_missing_project_toml(make_project):
    folder = make_project()
    (folder / "project.toml").unlink()
    expect_error(folder, "project.toml", "required file is missing")


def test_missing_required_column(make_project):
    expect_error(make_project(observations="station,point,x\nS0,P0,1\n"), "observations.csv", "line 1",
                 "column y", "required column is missing")


def test_unknown_column_names_nearest(make_project):
    rows = [r + ",0.1" for r in observation_rows()]
    expect_error(make_project(observations=csv(*rows, header="station,point,x,y,sigma_xx")),
                 "column sigma_xx", "did you mean 'sigma_x'")


@pytest.mark.parametrize("value,why", [("abc", "not a number"), ("nan", "finite"), ("inf", "finite"),
                                       ("-Infinity", "finite"), ("", "missing value")])
def test_bad_coordinate(make_project, value, why):
    rows = observation_rows()
    rows[3] = "S0,P3,%s,1.0" % value
    text = expect_error(make_project(observations=csv(*rows)), "observations.csv", "line 5", "column x", why)
    if value:
        assert repr(value) in text


@pytest.mark.parametrize("value", ["0", "-0.001"])
def test_zero_or_negative_sigma_in_csv(make_project, value):
    rows = [r + ",0.002,0.002" for r in observation_rows()]
    rows[6] = rows[6].rsplit(",", 1)[0] + "," + value
    expect_error(make_project(observations=csv(*rows, header="station,point,x,y,sigma_x,sigma_y")),
                 "line 8", "column sigma_y", repr(value), "must be positive")


def test_zero_sigma_in_project(make_project):
    expect_error(make_project(toml=MM_PROJECT.replace("sigma = 0.003", "sigma = 0")), "project.toml",
                 "camera.main.sigma", "must be positive")


def test_correlation_out_of_range(make_project):
    rows = [r + ",0.0" for r in observation_rows()]
    rows[2] = rows[2][:-3] + "1.0"
    expect_error(make_project(observations=csv(*rows, header="station,point,x,y,rho_xy")), "line 4",
                 "column rho_xy", "between -1 and 1")


def test_duplicate_station_point(make_project):
    rows = observation_rows()
    rows.append(rows[2])
    text = expect_error(make_project(observations=csv(*rows)), "observations.csv", "line 18",
                        "column point", "'P2'", "twice", "also line 4")
    assert "S0" in text


def test_unknown_camera_name(make_project):
    toml = MM_PROJECT.replace('camera = "main"', 'camera = "mian"')
    expect_error(make_project(toml=toml), "project.toml", "stations.camera", "'mian'", "unknown camera",
                 "did you mean 'main'")


def test_unknown_camera_in_camera_of(make_project):
    toml = MM_PROJECT + '\n[stations.camera_of]\nS1 = "other"\n'
    expect_error(make_project(toml=toml), "stations.camera_of.S1", "'other'", "unknown camera")


def test_camera_of_unknown_station(make_project):
    toml = MM_PROJECT + '\n[stations.camera_of]\nS9 = "main"\n'
    expect_error(make_project(toml=toml), "stations.camera_of.S9", "no observations")


def test_unknown_units(make_project):
    toml = MM_PROJECT.replace('units = "mm"', 'units = "inch"')
    expect_error(make_project(toml=toml), "project.toml", "camera.main.units", "'inch'", "must be one of mm, px")


@pytest.mark.parametrize("row,column", [("S0,P0,6000.5,10", "column x"), ("S0,P0,-0.1,10", "column x"),
                                        ("S0,P0,10,4000.01", "column y"), ("S0,P0,10,-2", "column y")])
def test_pixel_outside_image(make_project, row, column):
    rows = [f"S{s},P{p},{100 + 300 * p + s},{150 + 200 * p}" for s in (0, 1) for p in range(8)]
    rows[0] = row
    expect_error(make_project(toml=PX_PROJECT, observations=csv(*rows)), "line 2", column, "outside the image")


def test_mm_outside_plate(make_project):
    rows = observation_rows()
    rows[5] = "S0,P5,30.5,0"
    expect_error(make_project(observations=csv(*rows)), "line 7", "column x", "outside the plate format")


def test_station_with_fewer_than_six_points(make_project):
    rows = observation_rows(n_stations=3, skip={(2, 0), (2, 1), (2, 2)})
    expect_error(make_project(observations=csv(*rows)), "observations.csv", "column station", "'S2'",
                 "5 usable point(s)", "at least 6")


def test_distance_to_unknown_point(make_project):
    folder = make_project(distances="from,to,distance,sigma\nP0,P1,3.0,0.001\nP0,PX,5.0,0.001\n")
    expect_error(folder, "distances.csv", "line 3", "column to", "'PX'", "not measured")


@pytest.mark.parametrize("value", ["0", "-3.2"])
def test_non_positive_distance(make_project, value):
    folder = make_project(distances=f"from,to,distance,sigma\nP0,P1,{value},0.001\n")
    expect_error(folder, "distances.csv", "line 2", "column distance", repr(value), "must be positive")


def test_distance_sigma_must_be_positive(make_project):
    folder = make_project(distances="from,to,distance,sigma\nP0,P1,3.0,0\n")
    expect_error(folder, "distances.csv", "line 2", "column sigma", "must be positive")


def test_control_errors(make_project):
    header = "point,X,Y,Z,sigma_X,sigma_Y,sigma_Z\n"
    expect_error(make_project(control=header + "P1,1,2,x,1,1,1\n", name="a"), "control.csv", "line 2",
                 "column Z", "not a number")
    expect_error(make_project(control=header + "P1,1,2,3,1,1,1\nP1,1,2,3,1,1,1\n", name="b"), "line 3",
                 "listed twice")
    expect_error(make_project(control=header + "ZZ,1,2,3,1,1,1\n", name="c"), "column point", "'ZZ'")


def test_malformed_toml(make_project):
    expect_error(make_project(toml=MM_PROJECT.replace('name = "test tower"', 'name = "test tower')),
                 "project.toml", "malformed TOML")


def test_unknown_key_names_the_nearest(make_project):
    toml = MM_PROJECT.replace("principal_distance", "principle_distance")
    expect_error(make_project(toml=toml), "project.toml", "camera.main.principle_distance", "unknown key",
                 "did you mean 'principal_distance'")


def test_unknown_table_names_the_nearest(make_project):
    expect_error(make_project(toml=MM_PROJECT + "\n[calibraton]\ninterior = \"per-camera\"\n"),
                 "[calibraton]", "did you mean 'calibration'")


def test_bad_distortion_term(make_project):
    toml = MM_PROJECT + '\n[calibration]\ndistortion = ["K1", "K4"]\n'
    expect_error(make_project(toml=toml), "calibration.distortion", "unknown term 'K4'")


def test_cli_prints_one_line_and_exits_nonzero(make_project, tmp_path, capsys):
    rows = observation_rows()
    rows[0] = "S0,P0,abc,1"
    folder = make_project(observations=csv(*rows))
    assert cli(["import", str(folder), "--build", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == "error: observations.csv, line 2, column x: value 'abc': not a number"
    assert not (tmp_path / "b" / "import").exists()


def test_failed_run_leaves_previous_outputs_untouched(make_project, tmp_path):
    folder = make_project()
    build = tmp_path / "b"
    import_survey.main(folder, build)
    before = (build / "import" / "observations.parquet").read_bytes()
    (folder / "observations.csv").write_text("station,point,x,y\nS0,P0,1,zz\n")
    with pytest.raises(PipelineError):
        import_survey.main(folder, build)
    assert (build / "import" / "observations.parquet").read_bytes() == before
    assert sorted(p.name for p in build.iterdir()) == ["import"]


def test_a_stage_before_its_inputs_says_so(make_project, tmp_path, capsys):
    assert cli(["render", str(make_project()), "--build", str(tmp_path / "b")]) == 2
    assert "the fit stage has not run (make fit)" in capsys.readouterr().err


@pytest.mark.parametrize("key", ["sigma_K1", "sigma_principal_point"])
def test_a_priori_sigma_must_be_positive(make_project, key):
    toml = MM_PROJECT.replace('sigma = 0.003', f'sigma = 0.003\n{key} = 0.0')
    expect_error(make_project(toml=toml), "project.toml", f"camera.main.{key}", "must be positive")


# --- columns the pipeline does not know (CONTRACT.md) -------------------------------------------

def test_a_surveyors_extra_columns_are_read_past_with_a_warning(make_project, tmp_path, caplog):
    rows = [r + f",plate {i},IMG_{i:04d}.tif" for i, r in enumerate(observation_rows())]
    folder = make_project(observations=csv(*rows, header="station,point,x,y,comment,image_file"),
                          distances="from,to,distance,sigma,note\nP0,P7,12.5,0.002,taped twice\n")
    plain = import_survey.run(make_project(name="plain", distances="from,to,distance,sigma\nP0,P7,12.5,0.002\n"))
    with caplog.at_level("WARNING"):
        out = import_survey.run(folder)
    warned = " | ".join(out["summary"]["warnings"])
    for name, col in (("observations.csv", "comment"), ("observations.csv", "image_file"), ("distances.csv", "note")):
        assert f"{name}: column '{col}' is not one the pipeline reads; read past" in warned
        assert f"column '{col}'" in caplog.text
    pd.testing.assert_frame_equal(out["observations"], plain["observations"])
    pd.testing.assert_frame_equal(out["distances"], plain["distances"])


@pytest.mark.parametrize("header,column,known", [
    ("station,point,x,y,sigma_X,sigma_y", "sigma_X", "sigma_x"),  # case
    ("station,point,x,y,sigmax,sigmay", "sigmax", "sigma_x"),  # a letter
    ("station,point,x,y,rho", "rho", "rho_xy"),  # a prefix: a correlation must not be read past
    ("Station,point,x,y", "Station", "station"),
])
def test_a_near_miss_of_a_known_column_is_an_error_naming_both(make_project, header, column, known):
    n_extra = header.count(",") - 3
    rows = [r + ",0.1" * n_extra for r in observation_rows()]
    if header.startswith("Station"):
        rows = observation_rows()
    expect_error(make_project(observations=csv(*rows, header=header)), "observations.csv", "line 1",
                 f"column {column}", f"did you mean '{known}'")


def test_control_near_miss_in_lower_case(make_project):
    header = "point,X,Y,Z,sigma_x,sigma_Y,sigma_Z\n"
    expect_error(make_project(control=header + "P1,1,2,3,1,1,1\n"), "control.csv", "column sigma_x",
                 "did you mean 'sigma_X'")


# --- settings: types and ranges are checked at load ---------------------------------------------

@pytest.mark.parametrize("table,key,value,why", [
    ("adjustment", "max_iterations", "2.9", "whole number"),
    ("adjustment", "max_iterations", "0", "must lie in [1, 1000]"),
    ("adjustment", "max_iterations", "-3", "must lie in [1, 1000]"),
    ("adjustment", "constraint_weight", "0", "must lie in [1000, 1e+09]"),
    ("adjustment", "constraint_weight", "-5.0", "must lie in [1000, 1e+09]"),
    ("adjustment", "constraint_weight", "1e12", "must lie in [1000, 1e+09]"),
    ("adjustment", "alpha", "1.5", "must lie in [1e-09, 0.1]"),
    ("adjustment", "alpha", "0", "must lie in [1e-09, 0.1]"),
    ("adjustment", "alpha", "1e-300", "must lie in [1e-09, 0.1]"),
    ("fit", "outlier_k", "-1", "must lie in [2, 100]"),
    ("fit", "outlier_k", "0.5", "must lie in [2, 100]"),
    ("calibration", "correlation_limit", "2", "must lie in (0, 1]"),
    ("tolerance", "deviation_mm", "-70", "must be positive"),
    ("design", "throat_radius", "-25.0", "must be positive"),
    ("design", "c", "0", "must be positive"),
])
def test_settings_out_of_range_are_refused(make_project, table, key, value, why):
    toml = MM_PROJECT + f"\n[{table}]\n{key} = {value}\n"
    text = expect_error(make_project(toml=toml), "project.toml", f"column {table}.{key}", why)
    assert f"value {value!r}" in text or f"value {float(value)!r}" in text or f"value {int(float(value))!r}" in text


def test_design_top_must_lie_above_its_bottom(make_project):
    toml = MM_PROJECT + "\n[design]\nbottom_height = 10.0\ntop_height = 5.0\n"
    expect_error(make_project(toml=toml), "project.toml", "design.top_height", "must lie above its bottom")


def test_settings_split_rewrites_only_the_tables_that_changed(make_project, tmp_path):
    from pipeline.io.settings import load_settings
    from pipeline.io.settings_records import write_table_records

    folder = make_project()
    out = tmp_path / "settings"
    assert len(write_table_records(load_settings(folder / "project.toml"), out)) == 11
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    (folder / "project.toml").write_text(MM_PROJECT + "\n[fit]\noutlier_k = 6.0\n")
    assert write_table_records(load_settings(folder / "project.toml"), out) == ["fit"]
    after = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    assert [name for name in before if before[name] != after[name]] == ["fit.json"]
    assert json.loads((out / "fit.json").read_text())["outlier_k"] == 6.0


def test_readme_lists_every_key_as_the_settings_define_it():
    from conftest import REPO
    from pipeline.io.keys import schema_as_markdown

    assert schema_as_markdown() in (REPO / "README.md").read_text()
