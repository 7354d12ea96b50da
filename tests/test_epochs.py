"""A tower's chain of surveys is checked before anything runs (pipeline.io.epochs): a survey naming itself, a
cycle, a previous epoch that is no project folder or not dated before the survey are one located line each, and
make stops at once instead of recursing; an absolute path is followed; a TOML date-time is taken as its day; a
truncated file of an earlier build is named."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

from conftest import MM_PROJECT, REPO
from pipeline.errors import PipelineError
from pipeline.io.epochs import epoch_chain
from pipeline.io.settings import load_settings


def survey(root, name, epoch, previous=None):
    folder = root / name
    folder.mkdir(parents=True)
    text = MM_PROJECT.replace('epoch = "2026-01-02"', f"epoch = {epoch}")
    if previous is not None:
        text += f'\n[monitoring]\nprevious = "{previous}"\n'
    (folder / "project.toml").write_text(text)
    return folder


def error_of(folder) -> str:
    with pytest.raises(PipelineError) as caught:
        epoch_chain(folder)
    return str(caught.value)


def test_a_chain_of_three_epochs_and_an_absolute_path(tmp_path):
    first = survey(tmp_path, "1979", '"1979-06-14"')
    survey(tmp_path, "1985", '"1985-06-12"', "../1979")
    third = survey(tmp_path, "1991", '"1991-06-12"', str(tmp_path / "1985"))
    assert epoch_chain(third) == [((tmp_path / "1985").resolve(), "1985-06-12"), (first.resolve(), "1979-06-14")]


def test_a_survey_naming_itself(tmp_path):
    folder = survey(tmp_path, "a", '"1985-06-12"', ".")
    line = error_of(folder)
    assert "column monitoring.previous: value '.'" in line and "names this survey itself" in line


def test_a_cycle_names_every_survey_in_it(tmp_path):
    survey(tmp_path, "a", '"1985-06-12"', "../b")
    b = survey(tmp_path, "b", '"1979-06-14"', "../a")
    line = error_of(b)
    assert "cycle" in line and str((tmp_path / "a").resolve()) in line and str((tmp_path / "b").resolve()) in line


def test_a_missing_previous_and_one_dated_later_or_the_same_day(tmp_path):
    assert "not a project folder" in error_of(survey(tmp_path, "a", '"1985-06-12"', "../nowhere"))
    survey(tmp_path, "later", '"1990-06-14"')
    line = error_of(survey(tmp_path, "b", '"1985-06-12"', "../later"))
    assert "dated 1990-06-14, not before this survey's 1985-06-12" in line
    survey(tmp_path, "same", '"1985-06-12"')
    assert "not before" in error_of(survey(tmp_path, "c", '"1985-06-12"', "../same"))


def test_a_toml_date_time_is_its_day(tmp_path):
    folder = survey(tmp_path, "a", "1985-06-12T10:30:00")
    assert load_settings(folder / "project.toml").project.epoch == "1985-06-12"


def test_make_stops_at_once_on_a_self_reference(tmp_path):
    """The cycle is refused while the Makefile is read: no recursion (60 processes after a minute before)."""
    import shutil

    project = tmp_path / "cet-iasi"
    shutil.copytree(REPO / "sample_projects" / "cet-iasi", project)
    with open(project / "project.toml", "a") as fh:
        fh.write('\n[monitoring]\nprevious = "."\n')
    env = {k: v for k, v in os.environ.items() if not k.startswith("MAKE")}
    proc = subprocess.run(["make", "--no-print-directory", "-C", str(REPO), "report", f"PROJECT_DIR={project}",
                           f"BUILD_DIR={tmp_path / 'out'}"], capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode != 0 and "names this survey itself as its previous epoch" in proc.stderr
    assert not (tmp_path / "out").exists()  # nothing written, not even the settings


def test_a_truncated_file_of_an_earlier_build_is_named(tmp_path):
    import pandas as pd

    from pipeline.io.tables import read_json, read_parquet

    path = tmp_path / "points.parquet"
    pd.DataFrame({"point": ["a"], "X": [1.0]}).to_parquet(path)
    path.write_bytes(path.read_bytes()[:40])
    with pytest.raises(PipelineError, match="points.parquet: is not readable .* delete it and run make again"):
        read_parquet(path)
    (tmp_path / "summary.json").write_text('{"sigma0": 1.0, "iter')
    with pytest.raises(PipelineError, match="summary.json: is not readable"):
        read_json(tmp_path / "summary.json")


def test_an_earlier_epoch_whose_path_has_a_space_is_built_through_a_link(tmp_path):
    """``previous = "../cet iasi"`` from a survey whose own folder has spaces (reached through build/.links): the
    earlier folder is resolved on the file system (a link's ``..`` is its target's parent, not the links' folder)
    and named to Make through a link too; ``make -n report`` plans the earlier epoch's stages and the comparison."""
    import shutil

    root = tmp_path / "my towers"
    shutil.copytree(REPO / "sample_projects" / "cet-iasi", root / "cet iasi")
    later = root / "cet iasi 1985"
    shutil.copytree(REPO / "sample_projects" / "cet-iasi-1985", later)
    toml = (later / "project.toml").read_text()
    (later / "project.toml").write_text(toml.replace('previous = "../cet-iasi"', 'previous = "../cet iasi"'))
    env = {k: v for k, v in os.environ.items() if not k.startswith("MAKE")}
    out = tmp_path / "out put"
    proc = subprocess.run(["make", "--no-print-directory", "-C", str(REPO), "-n", "report", f"PROJECT_DIR={later}",
                           f"BUILD_DIR={out / 'cet iasi 1985'}"], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-1500:]
    fragment = (out / "cet iasi 1985" / "settings" / "previous.mk").read_text()
    prev_dir, prev_build = (line.split(":= ")[1] for line in fragment.splitlines()[1:])
    assert Path(prev_dir).resolve() == (root / "cet iasi").resolve() and " " not in prev_dir
    assert Path(prev_build).resolve() == (out / "cet iasi").resolve() and " " not in prev_build
    assert f"-m pipeline import {prev_dir} --build {prev_build}" in proc.stdout
    assert "-m pipeline compare" in proc.stdout
