"""CSV structure errors at their line (issue 11, item 5): field counts, duplicate header names,
the wrong separator, and overlong values, each a one-line error before any value is parsed."""

from __future__ import annotations

import pytest

from pipeline.stages import import_ as import_survey
from pipeline.__main__ import main as cli
from pipeline.errors import PipelineError

from conftest import observation_rows


def csv(*rows, header="station,point,x,y"):
    return header + "\n" + "\n".join(rows) + "\n"


def expect_error(folder, tmp_path, *fragments):
    """The one-line error of ``import_survey.main``, which must contain every fragment and write nothing."""
    build = tmp_path / "build"
    with pytest.raises(PipelineError) as info:
        import_survey.main(folder, build)
    text = str(info.value)
    assert "\n" not in text
    for fragment in fragments:
        assert fragment in text, text
    assert not (build / "import").exists()
    return text


def test_trailing_comma_is_named_at_its_line(make_project, tmp_path):
    rows = observation_rows()
    rows[5] += ","
    expect_error(make_project(observations=csv(*rows)), tmp_path,
                 "observations.csv: line 7 has 5 fields, the header has 4", "trailing comma")


def test_trailing_comma_on_every_row_is_not_read_shifted(make_project, tmp_path):
    rows = [r + "," for r in observation_rows()]
    text = expect_error(make_project(observations=csv(*rows)), tmp_path,
                        "observations.csv: line 2 has 5 fields, the header has 4", "trailing comma")
    assert "missing value" not in text


def test_decimal_comma_is_named_with_a_hint(make_project, tmp_path):
    rows = observation_rows()
    rows[5] = "S0,P5,1,5,2.0"
    text = expect_error(make_project(observations=csv(*rows)), tmp_path,
                        "observations.csv: line 7 has 5 fields, the header has 4",
                        "a decimal comma in '1,5'? write 1.5, or quote the value")
    assert "plate format" not in text


def test_quoted_decimal_comma_is_one_field(make_project, tmp_path):
    rows = observation_rows()
    rows[5] = 'S0,P5,"1,5",2.0'
    expect_error(make_project(observations=csv(*rows)), tmp_path, "line 7", "column x", "'1,5'", "not a number")


def test_quoted_fields_with_commas_still_read(make_project):
    rows = [r + f',"plate {i}, left"' for i, r in enumerate(observation_rows())]
    obs = import_survey.run(make_project(observations=csv(*rows, header="station,point,x,y,comment")))["observations"]
    assert len(obs) == 16


def test_row_with_fewer_fields(make_project, tmp_path):
    rows = observation_rows()
    rows[8] = "S1,P0,1.0"
    expect_error(make_project(observations=csv(*rows)), tmp_path,
                 "observations.csv: line 10 has 3 fields, the header has 4")


def test_fewer_fields_after_a_blank_line_counts_physical_lines(make_project, tmp_path):
    rows = observation_rows()
    rows[2] = "\nS0,P2,1.0"
    expect_error(make_project(observations=csv(*rows)), tmp_path,
                 "observations.csv: line 5 has 3 fields, the header has 4")


def test_duplicate_header_name(make_project, tmp_path):
    rows = [r + ",1.0" for r in observation_rows()]
    text = expect_error(make_project(observations=csv(*rows, header="station,point,x,y,x")), tmp_path,
                        "observations.csv, line 1: column 'x' appears twice in the header")
    assert "x.1" not in text


@pytest.mark.parametrize("sep,what", [(";", "';' (semicolons)"), ("\t", "tabs")])
def test_wrong_separator(make_project, tmp_path, sep, what):
    rows = [r.replace(",", sep) for r in observation_rows()]
    text = expect_error(make_project(observations=csv(*rows, header=sep.join(("station", "point", "x", "y")))),
                        tmp_path, f"observations.csv, line 1: the file is separated by {what}, not commas")
    assert "unknown column" not in text


def test_semicolons_with_decimal_commas(make_project, tmp_path):
    rows = [f"S{s};P{p};{p},5;-1,25" for s in (0, 1) for p in range(8)]
    expect_error(make_project(observations=csv(*rows, header="station;point;x;y")), tmp_path,
                 "separated by ';' (semicolons), not commas")


def test_a_huge_cell_is_cut_in_the_error(make_project, tmp_path):
    rows = observation_rows()
    rows[3] = "S0,P3," + "a" * 10_000_000 + ",1.0"
    text = expect_error(make_project(observations=csv(*rows)), tmp_path, "line 5", "column x", "not a number",
                        "a" * 60 + "... (10,000,000 characters)")
    assert len(text) < 300


def test_cli_prints_one_line_and_exits_2(make_project, tmp_path, capsys):
    rows = observation_rows()
    rows[5] = "S0,P5,1,5,2.0"
    folder = make_project(observations=csv(*rows))
    assert cli(["import", str(folder), "--build", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["error: observations.csv: line 7 has 5 fields, the header has 4: "
                   "a decimal comma in '1,5'? write 1.5, or quote the value"]
    assert not (tmp_path / "b" / "import").exists()
