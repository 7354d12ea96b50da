"""The Makefile is a graph of real file targets (runs make on a copy of the sample project)."""

from __future__ import annotations

import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest

from conftest import REPO, make_command, make_environment


def make(*args, check=True):
    proc = subprocess.run(make_command(*args), capture_output=True, text=True, env=make_environment())
    if check:
        assert proc.returncode == 0, proc.stderr
    return proc


@pytest.fixture(scope="module")
def made(sample_build):
    """cet-iasi through ``make``, the run's sample build (conftest.py): (project folder, build folder).  No test
    changes it: one that changes a file works on :func:`copy_of` it, and one that asks what a changed module or
    template makes stale asks make with ``-W`` (:func:`as_if_new`), which changes no file."""
    return sample_build.project, sample_build.build


def copy_of(made, tmp_path):
    """The made project and build folders copied into ``tmp_path``, every file's time kept (so that the copy is
    up to date as the original is); returns the copy's project folder and make's arguments for it."""
    project, build = tmp_path / "survey", tmp_path / "out"
    shutil.copytree(made[0], project)
    shutil.copytree(made[1], build)
    return project, (f"PROJECT_DIR={project}", f"BUILD_DIR={build}")


def as_if_new(path: Path) -> str:
    """make's ``-W`` for ``path``: make takes it as just modified (what a touch would do) and touches nothing,
    so that the other tests' make runs, beside this one, see the repository as it is."""
    return f"--what-if={path}"


def test_import_is_a_file_target_outside_the_repo(tmp_path):
    project = tmp_path / "survey"
    shutil.copytree(REPO / "sample_projects" / "cet-iasi", project)
    build = tmp_path / "out"
    args = (f"PROJECT_DIR={project}", f"BUILD_DIR={build}")
    make("import", *args)
    target = build / "import" / "observations.parquet"
    assert target.is_file()
    first = target.stat().st_mtime_ns
    assert "Nothing to be done" in make("import", *args).stdout
    assert make("-q", "import", *args, check=False).returncode == 0
    time.sleep(0.05)
    (project / "distances.csv").touch()
    assert make("-q", "import", *args, check=False).returncode == 1  # stale now
    make("import", *args)
    assert target.stat().st_mtime_ns > first


def test_paths_with_spaces_and_non_ascii_letters_work(tmp_path):
    """Make cannot name a file with a space as a target: such folders are reached through links."""
    project = tmp_path / "my towers" / "Turnul răcire 2"
    shutil.copytree(REPO / "sample_projects" / "cet-iasi", project)
    build = tmp_path / "out put" / "ţurn"
    args = (f"PROJECT_DIR={project}", f"BUILD_DIR={build}")
    make("import", *args)
    assert (build / "import" / "observations.parquet").is_file()
    assert make("-q", "import", *args, check=False).returncode == 0  # up to date through the links too
    time.sleep(0.05)
    (project / "observations.csv").touch()
    assert make("-q", "import", *args, check=False).returncode == 1
    proc = make("import", f"PROJECT_DIR={tmp_path / 'no such folder'}", check=False)
    assert proc.returncode != 0 and "the project folder does not exist" in proc.stderr


def test_report_is_the_end_of_a_chain_of_file_targets(made, tmp_path):
    project, build = made
    args = (f"PROJECT_DIR={project}", f"BUILD_DIR={build}")
    for name in ("report.pdf", "targets.csv", "deviation_grid.csv", "fit/deviations.parquet",
                 "render/figures.json"):
        assert (build / name).is_file(), name
    assert make("-q", "report", *args, check=False).returncode == 0  # up to date: nothing to do
    _, copied = copy_of(made, tmp_path)
    assert make("-q", "report", *copied, check=False).returncode == 0  # and so is a copy with its times
    css = as_if_new(REPO / "templates" / "report.css")  # the report depends on its templates, and only it
    assert make("-q", css, "report", *args, check=False).returncode == 1
    assert make("-q", css, "render", *args, check=False).returncode == 0


def test_bad_input_fails_with_one_line_and_no_output(tmp_path):
    project = tmp_path / "survey"
    shutil.copytree(REPO / "sample_projects" / "cet-iasi", project)
    with open(project / "observations.csv", "a") as fh:
        fh.write("S1-1,M03R01,1.0,2.0\n")
    proc = make("import", f"PROJECT_DIR={project}", f"BUILD_DIR={tmp_path / 'out'}", check=False)
    assert proc.returncode != 0
    assert "error: observations.csv, line 3347, column point: value 'M03R01'" in proc.stderr
    assert not (tmp_path / "out" / "import").exists()


def test_help_lists_targets_and_variables():
    out = make("help").stdout
    for word in ("import", "triangulate", "calibrate", "fit", "render", "report", "reports", "test", "bench",
                 "clean", "PROJECT_DIR", "BUILD_DIR"):
        assert word in out


def test_a_fit_setting_reruns_fit_and_what_follows_only(made, tmp_path):
    """project.toml is split into one file per table: a [fit] key leaves the adjustments up to date."""
    project, args = copy_of(made, tmp_path)
    for stage in ("import", "triangulate", "calibrate"):
        assert make("-q", stage, *args, check=False).returncode == 0, stage
    time.sleep(0.05)
    toml = (project / "project.toml").read_text()
    assert "[fit]" in toml and "outlier_k" not in toml
    (project / "project.toml").write_text(toml.replace("[fit]\n", "[fit]\noutlier_k = 6.0\n"))
    for stage in ("import", "triangulate", "calibrate"):
        assert make("-q", stage, *args, check=False).returncode == 0, stage  # nothing to redo
    for stage in ("fit", "assess", "render", "report"):
        assert make("-q", stage, *args, check=False).returncode == 1, stage  # stale
    time.sleep(0.05)
    (project / "project.toml").write_text(toml.replace("[fit]\n", "[adjustment]\nalpha = 0.002\n\n[fit]\n"))
    assert make("-q", "import", *args, check=False).returncode == 0
    assert make("-q", "triangulate", *args, check=False).returncode == 1


def test_an_invalid_setting_stops_make_with_the_one_line_message(tmp_path):
    project = tmp_path / "survey"
    shutil.copytree(REPO / "sample_projects" / "cet-iasi", project)
    toml = (project / "project.toml").read_text()
    (project / "project.toml").write_text(toml.replace("[fit]\n", "[fit]\noutlier_k = -1\n"))
    proc = make("import", f"PROJECT_DIR={project}", f"BUILD_DIR={tmp_path / 'out'}", check=False)
    assert proc.returncode != 0
    assert "error: project.toml, column fit.outlier_k: value -1: must lie in [2, 100]" in proc.stderr
    assert not (tmp_path / "out" / "import").exists()


def test_a_deleted_output_is_rebuilt(made, tmp_path):
    """Every file a stage writes is a target of its rule: deleting one makes the stage stale."""
    _, args = copy_of(made, tmp_path)
    shape = tmp_path / "out" / "fit" / "shape.json"
    shape.unlink()
    assert make("-q", "fit", *args, check=False).returncode == 1
    assert make("-q", "calibrate", *args, check=False).returncode == 0
    make("fit", *args)
    assert shape.is_file()
    (tmp_path / "out" / "calibrate" / "residuals.parquet").unlink()
    assert make("-q", "calibrate", *args, check=False).returncode == 1


def test_file_system_errors_are_one_line(tmp_path):
    from pipeline.__main__ import main as cli

    project = tmp_path / "survey"
    shutil.copytree(REPO / "sample_projects" / "cet-iasi", project)
    build_file = tmp_path / "not-a-folder"
    build_file.write_text("")
    proc = subprocess.run([str(REPO / ".venv" / "bin" / "python"), "-m", "pipeline", "import", str(project),
                           "--build", str(build_file)], capture_output=True, text=True, cwd=REPO,
                          env={**os.environ, "PYTHONPATH": str(REPO)})
    assert proc.returncode == 2
    lines = [ln for ln in proc.stderr.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and "Traceback" not in proc.stderr
    (project / "observations.csv").unlink()
    (project / "observations.csv").mkdir()  # a folder where a file should be
    assert cli(["import", str(project), "--build", str(tmp_path / "b")]) == 2


def test_every_module_a_stage_loads_is_its_prerequisite():
    """The code prerequisites come from the imports (pipeline/codedeps.py): every module of the package that a
    stage's process loads is in its CODE_<stage> list (the compiled kernels among them, which the lists kept by
    hand had missed), and the modules of other commands are not."""
    import json
    import sys

    from pipeline.__main__ import STAGES
    from pipeline.codedeps import stage_code

    code = stage_code(STAGES)
    assert REPO / "pipeline" / "core" / "block" / "kernels.py" in code["triangulate"]
    assert REPO / "pipeline" / "core" / "shell" / "fit_kernels.py" in code["fit"]
    assert REPO / "pipeline" / "core" / "shell" / "correlated.py" in code["fit"]
    assert REPO / "pipeline" / "simulate.py" not in code["import"]  # the simulate command's, not a stage's
    for stage, module in STAGES.items():
        probe = ("import importlib, json, sys; import pipeline.__main__; importlib.import_module(sys.argv[1]); "
                 "print(json.dumps(sorted(m.__file__ for m in list(sys.modules.values()) "
                 "if getattr(m, '__file__', None) and m.__name__.split('.')[0] == 'pipeline')))")
        proc = subprocess.run([sys.executable, "-c", probe, module], capture_output=True, text=True, check=True,
                              env={**os.environ, "PYTHONPATH": str(REPO)}, cwd=REPO)
        loaded = {Path(f).resolve() for f in json.loads(proc.stdout)}
        assert loaded <= set(code[stage]), (stage, sorted(str(f) for f in loaded - set(code[stage])))


def test_a_module_only_the_imports_name_reruns_its_stage(made):
    """A change of core/shell/correlated.py (imported by the fit through shell_precision, in no list kept by hand)
    makes the fit stale and leaves the calibration as it is."""
    args = (f"PROJECT_DIR={made[0]}", f"BUILD_DIR={made[1]}")
    assert make("-q", "fit", *args, check=False).returncode == 0
    changed = as_if_new(REPO / "pipeline" / "core" / "shell" / "correlated.py")
    assert make("-q", changed, "fit", *args, check=False).returncode == 1
    assert make("-q", changed, "calibrate", *args, check=False).returncode == 0  # the adjustment does not import it


def test_each_stage_reads_only_the_settings_it_declares(tmp_path):
    """A stage's settings prerequisites are the tables its module declares (SETTINGS, in the generated fragment);
    load_settings gives it those and refuses any other, so a stage cannot read a table Make does not know of."""
    from pipeline.__main__ import STAGES
    from pipeline.codedeps import declared_settings, make_fragment
    from pipeline.io.settings import TABLES, load_settings

    fragment = make_fragment(STAGES)
    for stage, module in STAGES.items():
        declared = declared_settings(module)
        assert f"SETTINGS_{stage} := {' '.join(declared)}\n" in fragment
        assert set(declared) <= set(TABLES)
    assert declared_settings(STAGES["report"]) == tuple(TABLES)  # the report prints every table
    assert declared_settings(STAGES["fit"]) == ("design", "tolerance", "fit")
    settings = load_settings(REPO / "sample_projects" / "cet-iasi" / "project.toml", ("design", "tolerance", "fit"))
    assert settings.fit.outlier_k > 0
    with pytest.raises(LookupError, match=r"\[monitoring\] of project.toml is read by a stage that does not declare"):
        settings.monitoring.previous
    with pytest.raises(LookupError, match=r"\[camera\]"):
        settings.camera["any"]
    assert set(settings.table_records()) == {"design", "tolerance", "fit"}
