"""Shared helpers: small project folders written into a temporary directory, the cet-iasi sample built once
per test run through ``make`` (``sample_build``, ``built``) for every module that reads its outputs, on whichever
worker asks first, and how the suite is spread over the cores (:func:`pytest_collection_modifyitems`,
docs/testing.md)."""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import subprocess
import sys
import textwrap
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent
SHARED = REPO.parent / "shared"
CET_IASI = REPO / "sample_projects" / "cet-iasi"
# the report's "Processed" time, fixed: the same PDF bytes from every build of the same inputs
SOURCE_DATE_EPOCH = "1700000000"
ENV = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")} | {
    "PYTHONPATH": str(REPO), "SOURCE_DATE_EPOCH": SOURCE_DATE_EPOCH}
STAGES = ("import", "triangulate", "calibrate", "fit", "assess", "render", "report")

# The suite on every core (pytest-xdist, `--dist loadgroup`): each module is one group, run by one worker, so
# that its module fixtures are built once; the modules that read the session's sample build name one group in
# their ``pytestmark`` (SAMPLE_GROUP), so that its readers go out together after its build.  The groups go out
# longest first, as measured (docs/testing.md), so that no long group starts last while the other worker idles.
SAMPLE_GROUP = "cet-iasi-sample"
LONGEST_FIRST = (SAMPLE_GROUP, "test_fleet", "test_sample_epochs", "test_robust", "test_measure_sample", "test_compare",
                 "test_measure_real", "test_calibrate", "test_make", "test_history", "test_triangulate",
                 "test_measure_synthetic", "test_refusals", "test_report_large", "test_oracle_selfcal", "test_fuzz")

# `make test-fast` (-m "not slow"): the tests of these modules, and every test that reads the session's sample
# build, are marked slow: they build projects through several stages, run make, or adjust real or large blocks
# (each module more than about 5 s; docs/testing.md)
SLOW_MODULES = ("test_make", "test_sample_epochs", "test_fleet", "test_epochs", "test_imperfections", "test_kill",
                "test_report", "test_history", "test_report_large", "test_robust", "test_compare", "test_calibrate",
                "test_oracle_selfcal", "test_refusals", "test_fuzz", "test_triangulate", "test_scale",
                "test_shell_exclusion", "test_measure_real", "test_measure_synthetic", "test_measure_sample")
SLOW_FIXTURES = ("sample_build", "built")


def group_of(item) -> str:
    """The xdist group of a test: its module's ``pytestmark`` group, else its module's name."""
    mark = item.get_closest_marker("xdist_group")
    return mark.args[0] if mark else item.module.__name__


def pytest_collection_modifyitems(config, items):
    """Every test in its group (:func:`group_of`), the slow ones marked (:data:`SLOW_MODULES`), and the groups
    in :data:`LONGEST_FIRST` order (the rest after them, as collected); a test keeps its place within its
    group."""
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(group_of(item)))
        if item.module.__name__ in SLOW_MODULES or set(SLOW_FIXTURES) & set(item.fixturenames):
            item.add_marker(pytest.mark.slow)
    items.sort(key=lambda item: rank.get(group_of(item), len(rank)))  # stable: collection order within


def stage_command(stage, project, build) -> list[str]:
    """The command line of one stage (run with :data:`ENV`)."""
    return [sys.executable, "-m", "pipeline", stage, str(project), "--build", str(build)]


def run_stage(stage, project, build) -> float:
    """One stage in a child process without DISPLAY; returns its wall time (s)."""
    start = time.perf_counter()
    proc = subprocess.run(stage_command(stage, project, build), env=ENV, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return time.perf_counter() - start


def pdf_text(path):
    """The PDF's text, whitespace collapsed to single spaces."""
    text = subprocess.run(["pdftotext", "-layout", str(path), "-"], capture_output=True, text=True, check=True).stdout
    return " ".join(text.split())


def make_command(*args) -> list[str]:
    """``make`` in this repository with ``args`` (run with :func:`make_environment`)."""
    return ["make", "--no-print-directory", "-C", str(REPO), *map(str, args)]


def make_environment() -> dict:
    """:data:`ENV` without the variables of a calling make (``make test``'s jobserver is not the child's)."""
    return {k: v for k, v in ENV.items() if not k.startswith("MAKE")}


def shared_folder(tmp_path_factory) -> Path:
    """A folder every worker of this test run sees: the run's own temporary folder (each pytest-xdist worker has
    a folder of its own under it)."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


def made_once(folder: Path, build) -> dict:
    """``build(folder)`` once per test run, whichever worker asks first (the others wait for it, under a lock
    file beside ``folder``); returns what the build returned (JSON), read back by every later caller."""
    done = folder.with_name(folder.name + ".json")
    with open(folder.with_name(folder.name + ".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not done.is_file():
            shutil.rmtree(folder, ignore_errors=True)  # a build that failed in another worker
            folder.mkdir(parents=True)
            done.write_text(json.dumps(build(folder)))
    return json.loads(done.read_text())


@dataclass(frozen=True)
class SampleBuild:
    """The cet-iasi sample through every stage: its project folder (a copy), its build folder, the PDF's text
    and each stage's wall time (s)."""
    project: Path
    build: Path
    text: str
    seconds: dict


def _make_sample(folder: Path) -> dict:
    """cet-iasi copied into ``folder`` and made through every stage, one ``make <stage>`` after the other (each
    timed: the kill test's scale); the report's processing time fixed (:data:`ENV`)."""
    project, build = folder / "cet-iasi", folder / "build"
    shutil.copytree(CET_IASI, project)
    seconds = {}
    for stage in STAGES:
        start = time.perf_counter()
        proc = subprocess.run(make_command(stage, f"PROJECT_DIR={project}", f"BUILD_DIR={build}"),
                              env=make_environment(), capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr[-3000:]
        seconds[stage] = time.perf_counter() - start
    return seconds


@pytest.fixture(scope="session")
def sample_build(tmp_path_factory) -> SampleBuild:
    """The whole pipeline on a copy of cet-iasi through ``make``, once per test run: the first worker to ask
    builds it and the others wait for it (:func:`made_once`; the build is deterministic).  Read by the report,
    sections, conclusions, reproducibility, kill, make and second-epoch tests alike; nothing may change it: a
    test that changes a file works on a copy (with its times, ``shutil.copytree``, to stay up to date for
    make)."""
    folder = shared_folder(tmp_path_factory) / "cet-iasi-sample"
    seconds = made_once(folder, _make_sample)
    build = folder / "build"
    return SampleBuild(folder / "cet-iasi", build, pdf_text(build / "report.pdf"), seconds)


@pytest.fixture(scope="session")
def built(sample_build):
    """The sample's build folder and its PDF's text (:func:`sample_build`)."""
    return sample_build.build, sample_build.text

MM_PROJECT = """
[project]
name = "test tower"
epoch = "2026-01-02"

[camera.main]
units = "mm"
principal_distance = 100.0
format = [60.0, 40.0]
sigma = 0.003

[stations]
camera = "main"
"""


FILM_PROJECT = """\
[project]
name = "test tower"
epoch = "1979-06-14"

[camera.main]
units = "mm"
principal_distance = 400.0
format = [180.0, 130.0]
sigma = 0.02

[stations]
camera = "main"
"""


def design_toml(tower=None) -> str:
    """The ``[design]`` table of a simulated tower (default: cet-iasi's)."""
    from pipeline import simulate

    tower = tower or simulate.Tower()
    return (f'[design]\nshape = "hyperboloid"\nthroat_radius = {tower.throat_radius!r}\nc = {tower.c!r}\n'
            f"throat_height = {tower.throat_height!r}\nbottom_height = {tower.bottom_height!r}\n"
            f"top_height = {tower.top_height!r}\nwall_thickness = {tower.wall_thickness!r}\n")


def observation_rows(n_stations=2, n_points=8, skip=()):
    """Rows 'station,point,x,y' of a tiny well-formed survey (every point on every station)."""
    rows = []
    for s in range(n_stations):
        for p in range(n_points):
            if (s, p) in skip:
                continue
            rows.append(f"S{s},P{p},{-20 + 5 * p + s:.3f},{-10 + 2 * p:.3f}")
    return rows


@pytest.fixture
def make_project(tmp_path):
    """Write a project folder; every file is given as text (None: omit the file)."""

    def write(toml=MM_PROJECT, observations=None, distances=None, control=None, name="proj"):
        folder = tmp_path / name
        folder.mkdir()
        (folder / "project.toml").write_text(textwrap.dedent(toml))
        if observations is None:
            observations = "station,point,x,y\n" + "\n".join(observation_rows()) + "\n"
        (folder / "observations.csv").write_text(observations)
        if distances is not None:
            (folder / "distances.csv").write_text(distances)
        if control is not None:
            (folder / "control.csv").write_text(control)
        return folder

    return write


def survey_tables(survey, folder, project=None, extra_tables=None):
    """Write a simulated survey as a project folder and return its import tables with its settings
    (:func:`imported`)."""
    from pipeline import simulate

    simulate.write_project(survey, folder, project or {"name": "simulated", "epoch": "2026-01-01"},
                           extra_tables)
    return imported(folder)


def imported(folder):
    """The import stage's tables of a project folder, with ``settings``: every table of its project.toml (the
    import reads only its own; the later stages run in the tests take these)."""
    from pipeline.stages import import_ as import_survey
    from pipeline.io.settings import load_settings

    return import_survey.run(folder) | {"settings": load_settings(Path(folder) / "project.toml")}


def similarity(source, target, with_scale):
    """Least-squares similarity of source onto target (Umeyama): s, R, t with target ~ s R source + t.

    Kept here rather than imported from the pipeline: the tests judge the pipeline's coordinates with a
    transform of their own.
    """
    cs, ct = source.mean(0), target.mean(0)
    A, B = source - cs, target - ct
    U, S, Vt = np.linalg.svd(B.T @ A)
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    R = U @ D @ Vt
    s = np.sum(S * np.diag(D)) / np.sum(A * A) if with_scale else 1.0
    return s, R, ct - s * R @ cs


def similarity_fit(source, target, with_scale):
    """The source moved onto the target by their least-squares similarity (:func:`similarity`)."""
    s, R, t = similarity(source, target, with_scale)
    return s * source @ R.T + t


def sample_copy(tmp_path, name="p", control: bool = False) -> Path:
    """A copy of the cet-iasi sample project folder, to mutate; without its control points unless asked (the
    free network whose scale rests on its two distances, which the refusals and the scale's tests are about)."""
    folder = tmp_path / name
    shutil.copytree(CET_IASI, folder)
    if not control:
        (folder / "control.csv").unlink()
    return folder


def run_until_error(folder, build, capsys, stages=("import", "triangulate", "calibrate", "fit")):
    """Run the stages in turn through the command line; return the failing stage and its error lines
    (None and [] if all ran).  A failing stage must exit 2."""
    from pipeline.__main__ import main as cli

    for stage in stages:
        code = cli([stage, str(folder), "--build", str(build)])
        if code:
            assert code == 2
            lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("error:")]
            return stage, lines
    return None, []
