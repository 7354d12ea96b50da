"""make reports: every survey under SURVEYS built by its own make job, an index, locks (docs/operations.md).

The fleet: three simulated towers (a small digital-camera network, 180 targets, about 20 s per survey),
two epochs each, at depth 2 (``tower-a/1979``) and depth 1 (``tower-c-2001``); ``tower-b/1990`` has a bad
value in its observations and ``tower-c-2010`` a malformed project.toml.  A second run over ``tower-a`` alone,
into the same build folders, overlaps the first: each survey is built once.  The fleet runs make beside the
other tests' make runs (nothing in the suite changes a file of the repository).
"""

from __future__ import annotations

import csv
import dataclasses
import fcntl
import json
import os
import shutil
import subprocess
import time
import urllib.parse
import urllib.request
from pathlib import Path

import pytest

import browser
import slurm
from pipeline import dashboard, fleet, simulate
from conftest import SOURCE_DATE_EPOCH, STAGES

REPO = Path(__file__).resolve().parents[1]

# project -> (simulation seed, [monitoring] previous); the seeds are networks the block orients
EPOCHS = {"tower-a/1979": (1, None), "tower-a/1985": (3, "../1979"), "tower-b/1980": (4, None),
          "tower-b/1990": (5, "../1980"), "tower-c-2001": (6, None)}
BROKEN_VALUE = "tower-b/1990"
BROKEN_TOML = "tower-c-2010"  # the later epoch of tower-c
ALL = sorted([*EPOCHS, BROKEN_TOML])
OK = sorted(set(EPOCHS) - {BROKEN_VALUE})


def small_spec(seed: int) -> simulate.SurveySpec:
    """A small survey: 18 meridians x 10 rings, 48 digital photographs."""
    return dataclasses.replace(simulate.SurveySpec(), n_meridians=18, n_rings=10, seed=seed,
                               camera=simulate.digital_24mm(), apriori_sigma=0.5)


def write_fleet(root: Path):
    """The fleet's project folders, the broken ones, and folders that are not surveys."""
    t = simulate.Tower()
    design = {"shape": "hyperboloid", "throat_radius": t.throat_radius, "c": t.c, "throat_height": t.throat_height,
              "bottom_height": t.bottom_height, "top_height": t.top_height, "wall_thickness": t.wall_thickness}
    for project, (seed, previous) in EPOCHS.items():
        extra = {"design": design} | ({"monitoring": {"previous": previous}} if previous else {})
        tower = project.split("/")[0] if "/" in project else project.rsplit("-", 1)[0]
        simulate.write_project(simulate.simulate(small_spec(seed)), root / project,
                               {"name": tower, "epoch": f"{project[-4:]}-06-14"}, extra)
    obs = root / BROKEN_VALUE / "observations.csv"
    lines = obs.read_text().splitlines()
    fields = lines[5].split(",")
    fields[2] = "abc"
    lines[5] = ",".join(fields)
    obs.write_text("\n".join(lines) + "\n")
    (root / BROKEN_TOML).mkdir()
    (root / BROKEN_TOML / "project.toml").write_text('[project\nname = "tower-c"\n\n[monitoring]\n'
                                                     'previous = "../tower-c-2001"\n')
    (root / BROKEN_TOML / "observations.csv").write_text("station,point,x,y\n")
    for skipped in (".old/tower-z", "tower-a/1979/truth/copy"):  # hidden and truth folders are no surveys
        (root / skipped).mkdir(parents=True)
        (root / skipped / "project.toml").write_text((root / "tower-a/1979/project.toml").read_text())


def make_reports(surveys: Path, build_root: Path, *extra, wait=True, environment=None):
    """``make reports`` as a scheduled run calls it (no MAKEFLAGS of a calling make; the reports' processing
    time fixed, so that two runs' reports can be compared byte for byte)."""
    env = {k: v for k, v in (environment or os.environ).items() if not k.startswith("MAKE")}
    env["SOURCE_DATE_EPOCH"] = SOURCE_DATE_EPOCH
    command = ["make", "--no-print-directory", "-C", str(REPO), "reports", f"SURVEYS={surveys}",
               f"BUILD_ROOT={build_root}", "-j2", *extra]
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    return proc.communicate() + (proc.returncode,) if wait else proc


def ran_stages(log: Path) -> list[str]:
    """The pipeline stages a survey's make ran, from its log (Make echoes each stage's command)."""
    return [ln.split(" -m pipeline ")[1].split()[0] for ln in log.read_text().splitlines() if " -m pipeline " in ln]


def mtimes(build_root: Path) -> dict:
    """Every file's mtime under the build root, but the logs and the lock files (their holder's pid)."""
    return {p: p.stat().st_mtime_ns for p in build_root.rglob("*")
            if p.is_file() and "logs" not in p.relative_to(build_root).parts and not p.name.endswith(".lock")}


@pytest.fixture(scope="module")
def fleet_run(tmp_path_factory):
    """The first run of the whole fleet and, overlapping it, a run over tower-a alone into the same folders."""
    root = tmp_path_factory.mktemp("fleet")
    surveys, build = root / "surveys", root / "build"
    write_fleet(surveys)
    start = time.monotonic()
    whole = make_reports(surveys, build, wait=False)
    time.sleep(0.5)
    part = make_reports(surveys / "tower-a", build / "tower-a", wait=False)
    results = {"whole": whole.communicate() + (whole.returncode,), "part": part.communicate() + (part.returncode,)}
    return {"surveys": surveys, "build": build, "results": results, "seconds": time.monotonic() - start}


def read_index(build: Path) -> list[dict]:
    with open(build / "index.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def test_a_failed_survey_is_named_and_the_run_exits_non_zero(fleet_run):
    _, err, code = fleet_run["results"]["whole"]
    assert code != 0
    failed = [ln for ln in err.splitlines() if ln.startswith("failed: ")]
    assert len(failed) == 2, err
    build = fleet_run["build"]
    assert failed[0] == (f"failed: {BROKEN_VALUE}: observations.csv, line 6, column x: value 'abc': not a number "
                         f"(log: {build / 'logs' / BROKEN_VALUE}.log)")
    assert failed[1].startswith(f"failed: {BROKEN_TOML}: project.toml: malformed TOML: ")
    assert "error: 2 of 6 surveys failed" in err and "Traceback" not in err
    assert "error: observations.csv, line 6" in (build / "logs" / f"{BROKEN_VALUE}.log").read_text()


def test_every_other_survey_has_its_report(fleet_run):
    build = fleet_run["build"]
    for project in OK:
        assert (build / project / "report.pdf").is_file(), project
    assert not (build / BROKEN_VALUE / "report.pdf").exists()
    assert fleet_run["results"]["part"][2] == 0, fleet_run["results"]["part"][1]  # tower-a alone: all ok


def test_the_index_lists_every_survey_at_depth_one_and_two(fleet_run):
    build = fleet_run["build"]
    rows = read_index(build)
    assert list(rows[0])[:7] == fleet.CONTRACT_COLUMNS
    assert [r["project"] for r in rows] == ALL  # truth/ and hidden folders skipped; sorted by project
    by = {r["project"]: r for r in rows}
    for project in OK:
        r = by[project]
        findings = json.loads((build / project / "assess" / "findings.json").read_text())
        stats = findings["statistics"]  # the report's own verdict and level: one verdict everywhere
        assert r["status"] == "ok" and r["error"] == "" and r["verdict"] == findings["recommendation"]["headline"]
        assert r["level"] == findings["recommendation"]["level"]
        assert r["next_survey"] == findings["recommendation"]["next_survey"]["date"]
        assert r["report"] == f"{project}/report.pdf" and r["epoch"] == f"{project[-4:]}-06-14"
        assert r["beyond_tolerance"] == str(stats["beyond_tolerance"]) and r["targets"] == "180"
        largest = max(stats["largest_outward"], stats["largest_inward"], key=lambda t: abs(t["deviation_mm"]))
        assert r["largest_deviation_target"] == largest["point"]
        assert abs(float(r["largest_deviation_mm"]) - largest["deviation_mm"]) <= 0.05
    assert by["tower-a/1985"]["previous"] == "tower-a/1979" and by["tower-a/1985"]["previous_epoch"] == "1979-06-14"
    assert by["tower-b/1990"]["previous"] == "tower-b/1980" and by["tower-a/1979"]["previous"] == ""
    assert by[BROKEN_VALUE]["status"] == "failed" and by[BROKEN_VALUE]["report"] == ""
    assert by[BROKEN_VALUE]["error"] == "observations.csv, line 6, column x: value 'abc': not a number"
    assert by[BROKEN_TOML]["status"] == "failed" and by[BROKEN_TOML]["error"].startswith("project.toml: malformed")
    page = (build / "index.html").read_text()
    for project in OK:
        assert f'<a href="{project}/report.pdf">' in page
    assert "not a number" in page and page.count('<tr class="failed">') == 2


def test_an_overlapping_run_builds_each_survey_once(fleet_run):
    """The run over tower-a alone shares two build folders with the whole fleet's: whichever run took a
    folder's lock first built it; the other waited and found it up to date."""
    build = fleet_run["build"]
    for epoch in ("1979", "1985"):
        logs = [build / "logs" / "tower-a" / f"{epoch}.log", build / "tower-a" / "logs" / f"{epoch}.log"]
        stages = [ran_stages(log) for log in logs]
        assert sorted(map(bool, stages)) == [False, True], (epoch, stages)
        assert "import" in max(stages, key=len) and "report" in max(stages, key=len)


def test_a_second_run_does_nothing(fleet_run):
    build = fleet_run["build"]
    before = mtimes(build)
    index = (build / "index.csv").read_bytes()
    out, err, code = make_reports(fleet_run["surveys"], build)
    assert code != 0 and err.count("failed: ") == 2
    assert mtimes(build) == before  # no stage output, no index file rewritten
    assert (build / "index.csv").read_bytes() == index
    for project in OK:
        assert ran_stages(build / "logs" / f"{project}.log") == [], project
    assert ran_stages(build / "logs" / f"{BROKEN_VALUE}.log") == ["import"]  # a failed stage is tried again


def hold_lock(path: Path):
    fh = open(path, "a+")
    fcntl.flock(fh, fcntl.LOCK_EX)
    return fh


def wait_for_waiter(path: Path, timeout_s: float = 600.0):
    """Until another process has the lock file ``path`` open (Linux's /proc): a run waiting for the lock this
    process holds, however long its start took on a loaded machine."""
    target, me = str(path.resolve()), str(os.getpid())
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for fd in Path("/proc").glob("[0-9]*/fd/*"):
            try:
                if fd.parts[2] != me and os.readlink(fd) == target:
                    return
            except OSError:  # the process or its descriptor is gone
                pass
        time.sleep(0.2)
    raise AssertionError(f"no run opened {path} within {timeout_s:g} s")


def test_a_run_waits_for_a_lock_another_run_holds(fleet_run):
    build = fleet_run["build"] / "tower-a"
    before = mtimes(fleet_run["build"])
    log = build / "logs" / "1979.log"
    log_time = log.stat().st_mtime_ns
    lock = hold_lock(build / "1979" / ".lock")
    try:
        proc = make_reports(fleet_run["surveys"] / "tower-a", build, wait=False)
        wait_for_waiter(build / "1979" / ".lock")
        time.sleep(1.5)  # so that the log says it waited (a wait of a second or more)
        assert proc.poll() is None  # waiting
        assert log.stat().st_mtime_ns == log_time  # the held survey untouched
    finally:
        lock.close()
    _, err = proc.communicate()
    assert proc.returncode == 0, err
    assert "waited" in log.read_text() and ran_stages(log) == []
    assert mtimes(fleet_run["build"]) == before


def test_a_lock_held_too_long_fails_the_survey_cleanly(fleet_run):
    build = fleet_run["build"] / "tower-a"
    before = {epoch: mtimes(build / epoch) for epoch in ("1979", "1985")}
    lock = hold_lock(build / "1979" / ".lock")
    try:
        _, err, code = make_reports(fleet_run["surveys"] / "tower-a", build, "LOCK_WAIT=1")
    finally:
        lock.close()
    assert code != 0 and "Traceback" not in err
    line = next(ln for ln in err.splitlines() if ln.startswith("failed: 1979: "))
    assert "has held" in line and str(build / "1979" / ".lock") in line
    assert {epoch: mtimes(build / epoch) for epoch in ("1979", "1985")} == before  # nothing built


# ---------------------------------------------------------------------------------------------
# the dashboard, index.html, in headless Chromium (tests/browser.py)


def _visible_towers(driver) -> list[str]:
    return [r.get_attribute("data-tower") for r in driver.find_elements("css selector", "#towers tbody tr.tower")
            if r.is_displayed()]


def test_the_dashboard_in_headless_chromium(fleet_run):
    """The page loads from the file system without a console message of error; it shows every tower with its
    latest epoch's recommendation, links that all resolve (every epoch's report, CSV files and log), its trend
    plots drawn with a point per built epoch; sorting and filtering work."""
    why = browser.unavailable()
    if why:
        pytest.skip(why)
    from selenium.webdriver.support.ui import Select

    build = fleet_run["build"]
    page = (build / "index.html").read_text()
    assert "http://" not in page and "https://" not in page and "<link" not in page  # nothing fetched
    rows = {r["project"]: r for r in read_index(build)}
    with browser.chromium() as driver:
        driver.get((build / "index.html").as_uri())
        assert [e for e in driver.get_log("browser") if e["level"] in ("SEVERE", "WARNING")] == []
        towers = ["tower-a", "tower-b", "tower-c", BROKEN_TOML]  # the malformed toml's survey under its folder
        assert _visible_towers(driver) == towers
        assert driver.find_element("id", "shown-count").text == "4 of 4 towers shown"
        a = driver.find_element("css selector", 'tr.tower[data-tower="tower-a"]')
        assert rows["tower-a/1985"]["verdict"] in a.text and "1985-06-14" in a.text
        assert a.find_element("css selector", ".level").text == rows["tower-a/1985"]["level"]
        b = driver.find_element("css selector", 'tr.tower[data-tower="tower-b"]')
        assert "failed: observations.csv, line 6" in b.text and "the report of 1980-06-14" in b.text
        # every link resolves, and every epoch's report, CSV files and log are linked
        links = [e.get_attribute("href") for e in driver.find_elements("css selector", "a")]
        assert links and all(urllib.parse.urlparse(h).scheme == "file" for h in links)
        targets = {Path(urllib.request.url2pathname(urllib.parse.urlparse(h).path)) for h in links}
        assert all(t.is_file() for t in targets), [t for t in targets if not t.is_file()]
        for project in OK:
            for name in ("report.pdf", "targets.csv", "deviation_grid.csv"):
                assert build / project / name in targets, (project, name)
        assert build / "tower-a/1985/displacements.csv" in targets
        assert {build / "logs" / f"{p}.log" for p in ALL} <= targets
        # the trend plots: four per tower with a built epoch, one point per built epoch that has the value
        plots = a.find_elements("css selector", "svg.trend")
        assert [p.get_attribute("data-trend") for p in plots] == ["deviation", "ovalization", "rate"]
        assert all(p.size["width"] > 150 and p.size["height"] > 60 for p in plots)
        assert [len(p.find_elements("css selector", "circle")) for p in plots] == [2, 2, 1]
        assert "lean" in a.find_element("css selector", '.trend-missing[data-trend="lean"]').text
        # sorting: the next survey due, earliest first; the largest deviation, largest first; back by name
        header = {th.get_attribute("data-key"): th for th in driver.find_elements("css selector", "#towers th")}
        header["due"].find_element("tag name", "button").click()
        assert _visible_towers(driver) == ["tower-b", "tower-a", "tower-c", BROKEN_TOML]
        assert header["due"].get_attribute("aria-sort") == "ascending"
        header["deviation"].find_element("tag name", "button").click()
        deviations = {t: abs(float(rows[p]["largest_deviation_mm"]))
                      for t, p in (("tower-a", "tower-a/1985"), ("tower-b", "tower-b/1980"), ("tower-c", "tower-c-2001"))}
        assert _visible_towers(driver)[:3] == sorted(deviations, key=deviations.get, reverse=True)
        header["tower"].find_element("tag name", "button").click()
        header["tower"].find_element("tag name", "button").click()
        assert _visible_towers(driver) == towers[::-1] and header["tower"].get_attribute("aria-sort") == "descending"
        # filtering: by the level, by a failed latest survey, by the due date
        level = Select(driver.find_element("id", "level-filter"))
        level.select_by_value("failed")
        assert sorted(_visible_towers(driver)) == ["tower-b", BROKEN_TOML]
        level.select_by_value(rows["tower-a/1985"]["level"])
        assert sorted(_visible_towers(driver)) == ["tower-a", "tower-b", "tower-c"]
        driver.execute_script("const e = document.getElementById('due-filter'); e.value = '1990-01-01';"
                              "e.dispatchEvent(new Event('input'));")
        assert _visible_towers(driver) == ["tower-b", "tower-a"]  # due 1981 and 1986; tower-c in 2002
        assert driver.find_element("id", "shown-count").text == "2 of 4 towers shown"
        level.select_by_value("")
        driver.find_element("id", "text-filter").send_keys("tower-c")
        assert _visible_towers(driver) == []  # due by 1990 and named tower-c: none
        assert [e for e in driver.get_log("browser") if e["level"] == "SEVERE"] == []


# ---------------------------------------------------------------------------------------------
# the same fleet as Slurm jobs: a real single-node cluster (tests/slurm.py)

SLURM_LAUNCH = "srun -c 1 --mem=2G"  # two surveys at once on this 2-core machine's one node
# the surveys the Slurm run builds again: a first epoch, and so the comparison and what follows of its later one
SLURM_REBUILT = "tower-a/1979"


@pytest.fixture(scope="module")
def slurm_run(fleet_run, tmp_path_factory):
    """The whole fleet again, each survey's make a Slurm job (FLEET_LAUNCH), into a copy of the local run's build
    root (every file's time kept, so up to date for make) without :data:`SLURM_REBUILT`'s build folder: the jobs
    build that survey anew and its later epoch's comparison after it; the others' jobs find them up to date."""
    why = slurm.unavailable()
    if why:
        pytest.skip(why)
    root = tmp_path_factory.mktemp("slurm")
    shutil.copytree(fleet_run["build"], root / "build", symlinks=True)
    shutil.rmtree(root / "build" / SLURM_REBUILT)
    with slurm.single_node_cluster(root / "cluster") as env:
        out, err, code = make_reports(fleet_run["surveys"], root / "build", f"FLEET_LAUNCH={SLURM_LAUNCH}",
                                      environment=env)
        jobs = slurm.allocated_jobs(root / "cluster")
        refused = fleet_run["surveys"] / "tower-a"
        too_big = make_reports(refused, root / "build-refused", "FLEET_LAUNCH=srun --mem=100000000",
                               environment=env)
    return {"build": root / "build", "err": err, "code": code, "jobs": jobs, "refused": too_big,
            "refused_build": root / "build-refused"}


def test_slurm_jobs_give_the_local_runs_index_and_reports(fleet_run, slurm_run):
    """Each survey's make ran as a Slurm job (the controller allocated one per survey); the index and every
    report are the local run's, byte for byte, the rebuilt survey's and its later epoch's among them; the broken
    surveys failed with their messages, exit 2."""
    assert slurm_run["jobs"] == len(ALL), slurm_run["err"]
    assert slurm_run["code"] == 2
    failed = [ln for ln in slurm_run["err"].splitlines() if ln.startswith("failed: ")]
    assert [ln.split(":")[1].strip() for ln in failed] == [BROKEN_VALUE, BROKEN_TOML]
    local, batch = fleet_run["build"], slurm_run["build"]
    assert (batch / "index.csv").read_bytes() == (local / "index.csv").read_bytes()
    for project in OK:
        assert (batch / project / "report.pdf").read_bytes() == (local / project / "report.pdf").read_bytes()
    # the rebuilt survey from its import on, and its later epoch's comparison after it (the later epoch's make
    # found the earlier one up to date); assess and render read the fit, not each other: in either order
    assert sorted(ran_stages(batch / "logs" / f"{SLURM_REBUILT}.log")) == sorted(STAGES)  # a first epoch: no compare
    later = batch / "logs" / "tower-a/1985.log"
    assert sorted(ran_stages(later)) == ["assess", "compare", "render", "report"]
    assert later.stat().st_mtime > (batch / SLURM_REBUILT / "report.pdf").stat().st_mtime
    assert f"pipeline import {fleet_run['surveys'] / SLURM_REBUILT} " not in later.read_text()
    for project in set(OK) - {SLURM_REBUILT, "tower-a/1985"}:
        assert ran_stages(batch / "logs" / f"{project}.log") == [], project


def test_a_job_slurm_refuses_is_a_failed_row_with_slurms_message(slurm_run):
    _, err, code = slurm_run["refused"]
    assert code == 2
    rows = read_index(slurm_run["refused_build"])
    assert {r["status"] for r in rows} == {"failed"}
    assert all(r["error"].startswith("srun: error: ") for r in rows), [r["error"] for r in rows]
    assert "failed: 1979: srun: error: " in err


# ---------------------------------------------------------------------------------------------
# the pieces, without make


TOML = """[project]
name = "{name}"
epoch = "{epoch}"

[camera.main]
units = "mm"
principal_distance = 100.0
format = [60.0, 40.0]
sigma = 0.003
"""


def write_toml(folder: Path, name="t", epoch="2020-01-01", previous=None, text=None):
    folder.mkdir(parents=True)
    body = TOML.format(name=name, epoch=epoch) + (f'\n[monitoring]\nprevious = "{previous}"\n' if previous else "")
    (folder / "project.toml").write_text(text if text is not None else body)


def test_discovery_at_any_depth_skips_truth_hidden_and_the_build_root(tmp_path):
    for rel in ("a", "b/1979", "b/1985", "c/site/2001", "a/truth/x", ".git/x", "b/.old", "out/x"):
        write_toml(tmp_path / rel)
    (tmp_path / "project.toml").write_text("")  # SURVEYS itself: not a survey
    assert fleet.discover(tmp_path, tmp_path / "out") == ["a", "b/1979", "b/1985", "c/site/2001"]
    with pytest.raises(fleet.PipelineError, match="does not exist"):
        fleet.discover(tmp_path / "none")


def test_the_plan_orders_epochs_locks_both_folders_and_lists_a_broken_toml(tmp_path):
    s = tmp_path / "s"
    write_toml(s / "t/1979", epoch="1979-06-14")
    write_toml(s / "t/1985", epoch="1985-06-14", previous="../1979")
    write_toml(s / "u/1", previous="../2")
    write_toml(s / "u/2", previous="../1")  # a cycle: one of its edges is dropped
    write_toml(s / "v", text="[project]\nname = 'v'\nepoch = 2000-01-01\n")  # valid TOML, no camera
    write_toml(s / "w/2000", previous="../../t/1979")  # not beside: its make builds t/1979 again in b/w/1979
    surveys, warnings = fleet.plan_surveys(s, tmp_path / "b")
    by = {x["project"]: x for x in surveys}
    assert by["w/2000"]["after"] == ["survey/t/1979"] and "w/2000: [monitoring] previous" in warnings[0]
    assert by["w/2000"]["locks"] == [str(tmp_path / "b/w/1979/.lock"), str(tmp_path / "b/w/2000/.lock")]
    assert by["t/1985"]["after"] == ["survey/t/1979"] and by["t/1985"]["previous_project"] == "t/1979"
    assert by["t/1985"]["locks"] == [str(tmp_path / "b/t/1979/.lock"), str(tmp_path / "b/t/1985/.lock")]
    assert by["t/1979"]["after"] == [] and by["t/1979"]["locks"] == [str(tmp_path / "b/t/1979/.lock")]
    assert len(by["u/1"]["after"]) + len(by["u/2"]["after"]) == 1 and "cycle" in " ".join(warnings)
    assert by["v"]["settings_error"] == "project.toml, column [camera]: required table is missing"
    assert by["v"]["tower"] == "v" and by["v"]["epoch"] == "2000-01-01"
    text = fleet.makefile_text(surveys)
    assert "survey/t/1985: survey/t/1979\n" in text and text.count("survey/v") == 1


def test_the_error_line_of_a_log():
    assert fleet.error_line("x\nerror: observations.csv, line 3: bad\nmake: *** [a] Error 2\n", 2) == \
        "observations.csv, line 3: bad"
    assert fleet.error_line("Makefile:53: *** error: project.toml: malformed TOML: x (at line 1).  Stop.\n", 2) == \
        "project.toml: malformed TOML: x (at line 1)"
    assert fleet.error_line("make: *** No rule to make target 'y'.  Stop.\n", 2) == "No rule to make target 'y'.  Stop."
    assert fleet.error_line("", 137) == "make exited with status 137"
    # under FLEET_LAUNCH, the launcher's own refusal (nothing of make's)
    srun = ("srun: error: Memory specification can not be satisfied\n"
            "srun: error: Unable to allocate resources: Requested node configuration is not available\n")
    assert fleet.error_line(srun, 1) == "srun: error: Unable to allocate resources: Requested node configuration is " \
                                        "not available"


def test_a_launched_make_has_no_jobserver_of_this_one(monkeypatch):
    monkeypatch.setenv("MAKEFLAGS", " -j2 --jobserver-auth=3,4")
    monkeypatch.setenv("MAKELEVEL", "1")
    assert fleet.launched_environment([]) is None  # on this machine: the make shares this one's jobserver
    env = fleet.launched_environment(["srun", "-c", "2"])
    assert "MAKEFLAGS" not in env and "MAKELEVEL" not in env and env["PATH"] == os.environ["PATH"]


def test_a_row_takes_the_numbers_from_the_findings_and_compare(tmp_path):
    """The index's verdict is the findings' (the report's headline), not one of its own: a tower whose only
    concern is a local imperfection has the FE re-check in its row though no target is beyond tolerance."""
    build = tmp_path / "b" / "t" / "1985"
    (build / "assess").mkdir(parents=True)
    (build / "compare").mkdir()
    target = {"sigma_mm": 5.0, "azimuth_deg": 90.0, "height_m": -10.0}
    headline = "Zones of concern: 1 local imperfection above its limit. The settings imply an FE re-check"
    (build / "assess" / "findings.json").write_text(json.dumps({
        "verdict": headline, "level": "fe-recheck", "recommendation": {"next_survey": {"date": "1986-06-14"}},
        "statistics": {"verdict": "within tolerance", "beyond_tolerance": 0, "targets": 180, "tolerance_mm": 70.0,
                       "largest_outward": {"point": "P1", "deviation_mm": 40.0} | target,
                       "largest_inward": {"point": "P2", "deviation_mm": -81.26} | target}}))
    (build / "compare" / "summary.json").write_text(json.dumps({
        "previous_epoch": "1979-06-14", "n_significant": 9, "global_test": {"congruent": False}}))
    findings = json.loads((build / "assess" / "findings.json").read_text())
    findings["statistics"]["changes"] = {"largest": None, "fastest": {
        "point": "P7", "rate_mm_per_year": -3.456, "sigma_rate_mm_per_year": 1.234, "significant": False}}
    (build / "assess" / "findings.json").write_text(json.dumps(findings))
    (build / "fit").mkdir()
    (build / "fit" / "shape.json").write_text(json.dumps({
        "axis_tilt": {"determinable": True, "tilt_mm_per_m": 0.91234, "sigma_tilt_mm_per_m": 0.1518,
                      "lean_azimuth_deg": 130.9},
        "rings": [{"z_from_m": -60.0, "z_to_m": -50.0, "ovalization_mm": 12.34, "sigma_ovalization_mm": 2.0},
                  {"z_from_m": -10.0, "z_to_m": 0.0, "ovalization_mm": 31.26, "sigma_ovalization_mm": 3.04}]}))
    for name in ("targets.csv", "deviation_grid.csv"):
        (build / name).write_text("point\n")
    survey = {"project": "t/1985", "tower": "T", "site": "", "epoch": "1985-06-14", "previous": "../1979",
              "previous_project": "t/1979", "build": str(build), "log": str(tmp_path / "b/logs/t/1985.log")}
    row = fleet.index_row(survey, {"status": "ok", "error": ""}, tmp_path / "b", {"t/1979": "1979-06-14"})
    assert row["largest_deviation_mm"] == "-81.3" and row["largest_deviation_target"] == "P2"
    assert row["largest_deviation_sigma_mm"] == "5.0"
    assert (row["lean_mm_per_m"], row["sigma_lean_mm_per_m"], row["lean_azimuth_deg"]) == ("0.912", "0.152", "131")
    assert (row["ovalization_mm"], row["sigma_ovalization_mm"], row["ovalization_height_m"]) == ("31.3", "3.0", "-5.0")
    assert (row["fastest_rate_mm_per_year"], row["sigma_fastest_rate_mm_per_year"]) == ("-3.46", "1.23")
    assert row["files"] == "t/1985/deviation_grid.csv;t/1985/targets.csv"
    assert (row["verdict"], row["level"], row["next_survey"]) == (headline, "fe-recheck", "1986-06-14")
    assert row["beyond_tolerance"] == "0"
    assert (row["significant_movements"], row["congruent"], row["previous_epoch"]) == ("9", "false", "1979-06-14")
    assert row["report"] == "t/1985/report.pdf" and row["log"] == "logs/t/1985.log"
    (build / "compare" / "summary.json").unlink()
    row = fleet.index_row(survey, {"status": "ok", "error": ""}, tmp_path / "b", {"t/1979": "1979-06-14"})
    assert row["significant_movements"] == row["congruent"] == "" and row["previous_epoch"] == "1979-06-14"
    row = fleet.index_row(survey, None, tmp_path / "b", {})
    assert row["status"] == "failed" and row["report"] == row["verdict"] == "" and "did not finish" in row["error"]


def test_the_dashboard_groups_the_surveys_by_tower():
    """A tower's row: its epochs in date order, the latest one's status, the latest built one's recommendation,
    level and due date (a failed latest survey does not hide the last report), one plot per trend."""
    def row(project, tower, epoch, status="ok", level="regular", due="", deviation="", sigma=""):
        r = dict.fromkeys(fleet.COLUMNS, "")
        r |= {"project": project, "tower": tower, "epoch": epoch, "status": status, "level": level if status == "ok"
              else "", "next_survey": due, "largest_deviation_mm": deviation, "largest_deviation_sigma_mm": sigma,
              "log": f"logs/{project}.log", "report": f"{project}/report.pdf" if status == "ok" else ""}
        return r

    rows = [row("x/2000", "X", "2000-05-01", level="fe-recheck", due="2001-05-01", deviation="-90.0", sigma="9.0"),
            row("x/1990", "X", "1990-05-01", due="1995-05-01", deviation="40.0", sigma="8.0"),
            row("x/2005", "X", "2005-05-01", status="failed"),
            row("y/2010", "Y", "2010-01-01", level="closer-survey", due="2011-01-01", deviation="12.5", sigma="3.0")]
    towers = {t["name"]: t for t in dashboard.towers(rows)}
    x = towers["X"]
    assert [r["epoch"] for r in x["epochs"]] == ["1990-05-01", "2000-05-01", "2005-05-01"]
    assert x["status"] == "failed" and x["shown"]["epoch"] == "2000-05-01" and x["due"] == "2001-05-01"
    assert x["level"] == "fe-recheck" and x["level_rank"] < towers["Y"]["level_rank"]
    assert x["deviation"] == 90.0 and len(x["plots"]) == len(dashboard.TRENDS)
    deviation = x["plots"][0]
    assert 'data-points="2"' in deviation and deviation.count("<circle") == 2
    assert "2000-05-01: -90.0 ± 9.0 mm" in deviation  # the signed value in the tooltip, its size plotted
    assert 'class="trend-missing" data-trend="lean"' in x["plots"][1]
    page = dashboard.page_html(rows, "/srv/surveys")
    assert page.count('<tr class="tower') == 2 and 'href="x/2000/report.pdf"' in page
