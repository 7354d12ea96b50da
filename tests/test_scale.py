"""A report needs a scale: without one, or with distances that contradict each other, the stage that would
go wrong stops with one line naming what to add or which distances disagree."""

from __future__ import annotations

import pytest

from conftest import run_until_error, sample_copy


def sample(tmp_path, distances):
    folder = sample_copy(tmp_path)
    if distances is None:
        (folder / "distances.csv").unlink()
    else:
        (folder / "distances.csv").write_text("from,to,distance,sigma\n" + distances)
    return folder


def test_no_distances_no_report(tmp_path, capsys):
    stage, lines = run_until_error(sample(tmp_path, None), tmp_path / "b", capsys)
    assert stage == "fit" and len(lines) == 1
    assert "distances.csv" in lines[0] and "no scale" in lines[0] and "control points" in lines[0]
    assert not (tmp_path / "b" / "fit").exists()


def test_a_header_only_distances_file_is_no_scale(tmp_path, capsys):
    stage, lines = run_until_error(sample(tmp_path, ""), tmp_path / "b", capsys)
    assert stage == "fit" and len(lines) == 1 and "no scale" in lines[0]


def test_the_same_pair_twice_is_named(tmp_path, capsys):
    rows = "M01R01,M04R01,20.355,0.002\nM19R01,M22R01,20.3594,0.002\nM04R01,M01R01,25.0,0.002\n"
    stage, lines = run_until_error(sample(tmp_path, rows), tmp_path / "b", capsys)
    assert stage == "import" and len(lines) == 1
    assert "line 4" in lines[0] and "listed twice" in lines[0] and "20.355 m" in lines[0] and "25 m" in lines[0]


def test_contradicting_distances_are_named_with_both_values(tmp_path, capsys):
    rows = "M01R01,M04R01,20.355,0.002\nM19R01,M22R01,25.0,0.002\n"
    stage, lines = run_until_error(sample(tmp_path, rows), tmp_path / "b", capsys)
    assert stage == "triangulate" and len(lines) == 1
    assert "contradict each other" in lines[0] and "20.355" in lines[0] and "25 m" in lines[0]
    assert not (tmp_path / "b" / "triangulate").exists()


@pytest.mark.parametrize("sigma", ["0.002", "0.02"])
def test_sound_distances_give_the_scale(tmp_path, capsys, sigma):
    rows = f"M01R01,M04R01,20.355,{sigma}\nM19R01,M22R01,20.3594,{sigma}\n"
    stage, _ = run_until_error(sample(tmp_path, rows), tmp_path / "b", capsys)
    assert stage is None
