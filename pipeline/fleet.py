"""Scheduled runs over a fleet of towers: every project folder under SURVEYS, one make job each.

``make reports SURVEYS=... BUILD_ROOT=...`` runs ``fleet.mk``, which calls the three steps below
(docs/operations.md):

``python -m pipeline.fleet plan --surveys S --build-root B``
    finds every project folder under S (a folder holding ``project.toml``, at any depth; folders
    named ``truth`` and hidden folders are skipped), reads each project.toml, and writes a run
    folder (printed on stdout) with ``plan.json`` and ``surveys.mk``: one Make target per survey,
    a later epoch's target after its ``[monitoring] previous`` epoch's.
``python -m pipeline.fleet job --run R <target>``
    one survey: takes its locks (``.lock`` in its build folder, and in the previous epoch's build folder,
    which the later epoch's own make also writes), runs ``make report PROJECT_DIR=... BUILD_DIR=...``
    (under the plan's launch prefix, ``FLEET_LAUNCH``: ``srun -c 2 --mem=4G`` makes it a Slurm job) with
    its output in ``B/logs/<survey>.log``, and records ``ok`` or ``failed`` with the error line.  It exits 0
    even when the survey failed, so that Make goes on with the others.
``python -m pipeline.fleet index --run R``
    writes ``B/index.csv`` and ``B/index.html`` (each only when its content changed), prints one
    line per failed survey on stderr and exits 1 if any failed.

The locks are ``fcntl.flock`` locks, taken in one global order (sorted paths), so that two
overlapping runs never build the same folder at once and cannot deadlock.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import fcntl
import io
import json
import os
import posixpath
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

from . import dashboard
from .errors import PipelineError
from .io.settings import load_settings
from .io.files import replace_if_changed, write_atomically

REPO = Path(__file__).resolve().parents[1]
LOCK_WAIT_S = 4 * 3600.0  # default wait for another run's lock (s): longer than any one survey's build
LOCK_POLL_S = 0.25
LOCK_FILE = ".lock"  # in each build folder: held while a fleet job's make may write that folder
INDEX_LOCK_FILE = ".index.lock"  # in the build root: held while index.csv and index.html are written
SKIPPED_FOLDERS = ("truth",)  # the simulator's known truth beside a project's inputs; never a survey
CONTRACT_COLUMNS = ["project", "tower", "epoch", "status", "verdict", "report", "error"]
EXTRA_COLUMNS = ["site", "level", "next_survey", "largest_deviation_mm", "largest_deviation_target",
                 "largest_deviation_azimuth_deg", "largest_deviation_height_m", "beyond_tolerance", "targets",
                 "tolerance_mm", "previous", "previous_epoch", "significant_movements", "congruent", "log",
                 # the dashboard's (pipeline/dashboard.py): the trends' numbers with their sigmas, the files
                 "largest_deviation_sigma_mm", "largest_deviation_against", "lean_mm_per_m", "sigma_lean_mm_per_m",
                 "lean_azimuth_deg", "ovalization_mm", "sigma_ovalization_mm", "ovalization_height_m",
                 "fastest_rate_mm_per_year", "sigma_fastest_rate_mm_per_year", "fastest_rate_target", "files"]
COLUMNS = CONTRACT_COLUMNS + EXTRA_COLUMNS


# ---------------------------------------------------------------------------------------------
# discovery and the plan


def discover(surveys_root: Path, skip: Path | None = None) -> list[str]:
    """The project folders under ``surveys_root``, as sorted '/'-separated paths relative to it.

    A project folder holds a ``project.toml`` file; folders named ``truth``, hidden folders and
    ``skip`` (a build root inside the surveys) are not searched.  Links to folders are followed
    (each real folder once).  ``surveys_root`` itself is not a survey.
    """
    root = Path(os.path.abspath(surveys_root))
    if not root.is_dir():
        raise PipelineError("the SURVEYS folder does not exist", file=root)
    skip_real = os.path.realpath(skip) if skip is not None else None
    seen, found = set(), []
    for folder, dirs, files in os.walk(root, followlinks=True):
        real = os.path.realpath(folder)
        if real in seen or real == skip_real:
            dirs[:] = []
            continue
        seen.add(real)
        dirs[:] = sorted(d for d in dirs if not d.startswith(".") and d not in SKIPPED_FOLDERS)
        if "project.toml" in files and folder != str(root):
            found.append(Path(folder).relative_to(root).as_posix())
    if (root / "project.toml").is_file():
        print(f"warning: {root / 'project.toml'}: SURVEYS is itself a project folder; it is not built "
              "(point SURVEYS at the folder that holds the project folders)", file=sys.stderr)
    return sorted(found)


def _project_fields(toml_path: Path) -> tuple[dict, str]:
    """name, site, epoch and previous of a project.toml, and its error line ('' when it is valid).

    A project.toml that does not validate still gives what its raw TOML holds, so that the survey is
    listed (as failed) with its tower and epoch where they can be read.
    """
    try:
        s = load_settings(toml_path)
        return {"tower": s.project.name, "site": s.project.site, "epoch": s.project.epoch,
                "previous": s.monitoring.previous or ""}, ""
    except PipelineError as exc:
        error = str(exc)
    try:
        raw = tomllib.loads(toml_path.read_text(encoding="utf-8-sig"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        raw = {}

    def text(table, name):
        value = raw.get(table, {}).get(name, "") if isinstance(raw.get(table), dict) else ""
        return str(value) if isinstance(value, (str, int, float)) or hasattr(value, "isoformat") else ""

    return {"tower": text("project", "name"), "site": text("project", "site"), "epoch": text("project", "epoch"),
            "previous": text("monitoring", "previous")}, error


def job_name(rel: str, taken: set) -> str:
    """A Make target name for the survey ``rel``: ``survey/<rel>`` with only safe letters."""
    name = "survey/" + re.sub(r"[^A-Za-z0-9._/+-]", "_", rel)
    if name in taken:
        name += f"~{len(taken)}"
    taken.add(name)
    return name


def plan_surveys(surveys_root: Path, build_root: Path) -> tuple[list[dict], list[str]]:
    """One record per survey (sorted by project) and the warnings of the plan.

    Each record: ``project`` (its path under SURVEYS), ``folder``, ``build``, ``log``, ``job`` (its Make
    target), ``tower``, ``site``, ``epoch``, ``previous`` (as written), ``previous_project`` (the
    previous epoch's path under SURVEYS when it is one of the surveys), ``after`` (the jobs to wait
    for), ``locks`` (lock files, sorted), ``settings_error``.
    """
    root = Path(os.path.abspath(surveys_root))
    build_root = Path(os.path.abspath(build_root))
    surveys, taken, warnings = [], set(), []
    for rel in discover(root, build_root):
        fields, error = _project_fields(root / rel / "project.toml")
        surveys.append({"project": rel, "folder": str(root / rel), "build": str(build_root / rel),
                        "log": str(build_root / "logs" / f"{rel}.log"), "job": job_name(rel, taken),
                        **fields, "previous_project": "", "after": [], "locks": [], "settings_error": error})
    by_folder = {os.path.normpath(s["folder"]): s for s in surveys}
    by_build = {s["project"]: s for s in surveys}
    for s in surveys:
        builds = {s["build"]}
        if s["previous"]:
            prev_folder = os.path.normpath(os.path.join(s["folder"], s["previous"]))
            # where the later epoch's own make builds the earlier one: beside its build folder (CONTRACT.md)
            prev_build = posixpath.join(posixpath.dirname(s["project"]), os.path.basename(prev_folder))
            builds.add(str(build_root / prev_build))
            earlier = [by_folder.get(prev_folder), by_build.get(prev_build)]
            if earlier[0] is not None:
                s["previous_project"] = earlier[0]["project"]
                if earlier[0]["project"] != prev_build:
                    warnings.append(f"warning: {s['project']}: [monitoring] previous = {s['previous']!r} is not "
                                    f"beside it: its own make builds that epoch again in {build_root / prev_build}")
            s["after"] = sorted({e["job"] for e in earlier if e is not None and e is not s})
        s["locks"] = sorted(os.path.join(b, LOCK_FILE) for b in builds)
    warnings += _drop_cycles(surveys)
    return surveys, warnings


def _drop_cycles(surveys: list[dict]) -> list[str]:
    """Remove the ``after`` edges that close a cycle of previous epochs; a warning for each."""
    by_job = {s["job"]: s for s in surveys}
    state, warnings = {}, []

    def visit(job):
        state[job] = "open"
        for dep in list(by_job[job]["after"]):
            if state.get(dep) == "open":
                by_job[job]["after"].remove(dep)
                warnings.append(f"warning: {by_job[job]['project']}: [monitoring] previous epochs form a cycle "
                                f"through {by_job[dep]['project']}; not ordered after it")
            elif dep not in state:
                visit(dep)
        state[job] = "done"

    for s in surveys:
        if s["job"] not in state:
            visit(s["job"])
    return warnings


def makefile_text(surveys: list[dict]) -> str:
    """``surveys.mk``, read by fleet.mk: the survey targets and the order of each tower's epochs."""
    lines = ["# written by python -m pipeline.fleet plan for one run of make reports; fleet.mk runs it",
             "SURVEY_JOBS := " + " ".join(s["job"] for s in surveys), ""]
    for s in surveys:
        if s["after"]:
            lines.append(f"{s['job']}: {' '.join(s['after'])}")
    return "\n".join(lines) + "\n"


def write_plan(surveys_root: Path, build_root: Path, lock_wait_s: float = LOCK_WAIT_S, launch: str = "") -> Path:
    """Plan a run: a new run folder with ``plan.json`` and ``surveys.mk``; returns the folder.

    ``launch``: the command prefix each survey's make runs under (``FLEET_LAUNCH``; empty: on this machine).
    The run folder is private to this run (in the system's temporary folder of the machine that runs make
    reports: the jobs read and write it there, also when their builds run elsewhere), so that overlapping
    runs do not share it; the index step removes it.
    """
    surveys, warnings = plan_surveys(surveys_root, build_root)
    for line in warnings:
        print(line, file=sys.stderr)
    if not surveys:
        raise PipelineError("no project folder (a folder holding project.toml) under SURVEYS",
                            file=os.path.abspath(surveys_root))
    run = Path(tempfile.mkdtemp(prefix="tower-inspect-fleet-"))
    (run / "status").mkdir()
    plan = {"surveys_root": os.path.abspath(surveys_root), "build_root": os.path.abspath(build_root),
            "lock_wait_s": float(lock_wait_s), "launch": shlex.split(launch), "surveys": surveys}
    write_atomically(run / "plan.json", (json.dumps(plan, indent=2) + "\n").encode())
    write_atomically(run / "surveys.mk", makefile_text(surveys).encode())
    return run


def load_plan(run: Path) -> dict:
    """The run's ``plan.json``."""
    return json.loads((Path(run) / "plan.json").read_text())


# ---------------------------------------------------------------------------------------------
# locks and one survey's job


class LockTimeout(Exception):
    """Another run held a lock for longer than the wait allowed."""


@contextlib.contextmanager
def held_locks(paths: list[str], wait_s: float):
    """Hold exclusive ``flock`` locks on the files ``paths``, taken in sorted order; yields the seconds waited.

    Waits up to ``wait_s`` in all for locks other processes hold, then raises :class:`LockTimeout`
    naming the file (and the pid written in it by its holder).  Lock files are never deleted.
    """
    start = time.monotonic()
    with contextlib.ExitStack() as stack:
        for path in sorted(paths):
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            fh = stack.enter_context(open(path, "a+"))
            while True:
                try:
                    fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    if time.monotonic() - start > wait_s:
                        fh.seek(0)
                        holder = fh.read().strip() or "?"
                        raise LockTimeout(f"another run (pid {holder}) has held {path} for more than {wait_s:g} s; "
                                          "not built by this run") from None
                    time.sleep(LOCK_POLL_S)
            fh.seek(0)
            fh.truncate()
            fh.write(f"{os.getpid()}\n")
            fh.flush()
        yield time.monotonic() - start


ERROR_RE = re.compile(r"(?:^|\*\*\* )error: (.*?)(?:\.  Stop\.)?$")
LAUNCHER_ERROR_RE = re.compile(r"^[\w.-]+: error: ")  # the launcher's own: "srun: error: Unable to allocate ..."


def error_line(log_text: str, returncode: int) -> str:
    """The error of a failed survey's make output: the last ``error: ...`` line, without ``error: ``.

    The pipeline prints its errors as one such line on stderr; an invalid project.toml reaches the
    log as Make's ``Makefile:N: *** error: ....  Stop.``.  Without one, Make's own last ``***`` line,
    then the launcher's last error line (``srun: error: ...``, whole), else the exit status.
    """
    lines = [ln.rstrip() for ln in log_text.splitlines()]
    for line in reversed(lines):
        m = ERROR_RE.search(line)
        if m:
            return m.group(1)
    for line in reversed(lines):
        if "***" in line:
            return line.split("***", 1)[1].strip()
    for line in reversed(lines):
        if LAUNCHER_ERROR_RE.match(line):
            return line
    return f"make exited with status {returncode}"


def launched_environment(launch: list[str]) -> dict | None:
    """The environment of a survey's make: this one's (None), or under a launch prefix this one's without
    Make's variables (the jobserver's descriptors this make shares do not reach a job that runs elsewhere,
    and its make would warn of them; the survey's make sets its own)."""
    if not launch:
        return None
    return {k: v for k, v in os.environ.items() if k not in ("MAKEFLAGS", "MFLAGS", "MAKELEVEL", "MAKEOVERRIDES")}


def build_survey(survey: dict, make: str, waited_s: float, launch: list[str] | None = None) -> dict:
    """Run ``make report`` for one survey (under the ``launch`` prefix, e.g. ``srun ...``), its output in the
    survey's log; returns its status record."""
    log = Path(survey["log"])
    log.parent.mkdir(parents=True, exist_ok=True)
    # --no-silent: the log shows the stage commands Make ran, also under `make -s reports`
    launch = list(launch or [])
    command = [*launch, make, "--no-print-directory", "--no-silent", "-C", str(REPO), "report",
               f"PROJECT_DIR={survey['folder']}", f"BUILD_DIR={survey['build']}"]
    with open(log, "w") as fh:
        fh.write(f"# {survey['project']}: {shlex.join(command)}\n")
        if waited_s >= 1.0:
            fh.write(f"# waited {waited_s:.0f} s for another run's lock\n")
        fh.flush()
        # close_fds=False: the make jobserver's descriptors (inherited through fleet.mk's '+' rule) reach the
        # survey's make; this process's own files are opened non-inheritable
        proc = subprocess.run(command, stdin=subprocess.DEVNULL, stdout=fh, stderr=subprocess.STDOUT,
                              close_fds=False, env=launched_environment(launch))
    ok = proc.returncode == 0 and (Path(survey["build"]) / "report.pdf").is_file()
    error = "" if ok else error_line(log.read_text(errors="replace"), proc.returncode)
    if error.startswith("make exited") and survey["settings_error"]:
        error = survey["settings_error"]
    return {"status": "ok" if ok else "failed", "error": error, "returncode": proc.returncode,
            "waited_s": round(waited_s, 1)}


def run_job(run: Path, job: str, make: str = "make") -> dict:
    """One survey's job: its locks, its make, its status in ``<run>/status/<n>.json`` (returned too).

    Never raises for the survey's own failure: Make goes on with the other surveys.
    """
    plan = load_plan(run)
    index = next(i for i, s in enumerate(plan["surveys"]) if s["job"] == job)
    survey = plan["surveys"][index]
    try:
        with held_locks(survey["locks"], plan["lock_wait_s"]) as waited:
            status = build_survey(survey, make, waited, plan["launch"])
    except LockTimeout as exc:
        status = {"status": "failed", "error": str(exc), "returncode": None, "waited_s": plan["lock_wait_s"]}
    except OSError as exc:  # the build root not writable, make missing: this survey's failure, not the run's
        status = {"status": "failed", "error": f"{exc.filename or ''}: {exc.strerror or exc}".lstrip(": "),
                  "returncode": None, "waited_s": 0.0}
    write_atomically(Path(run) / "status" / f"{index}.json", (json.dumps(status) + "\n").encode())
    return status


# ---------------------------------------------------------------------------------------------
# the index


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


def _number(value, fmt: str) -> str:
    return "" if value is None else format(value, fmt)


def _finding_fields(findings: dict) -> dict:
    """The report's verdict and level, the larger of the largest outward and inward deviations and the tolerance
    counts (assess/findings.json: the index judges nothing itself)."""
    stats = findings.get("statistics") or {}
    ends = [stats.get(k) for k in ("largest_outward", "largest_inward") if stats.get(k)]
    largest = max(ends, key=lambda t: abs(t["deviation_mm"]), default=None)
    out = {"verdict": findings.get("verdict", ""), "level": findings.get("level", ""),
           "next_survey": (findings.get("recommendation") or {}).get("next_survey", {}).get("date", ""),
           "beyond_tolerance": _number(stats.get("beyond_tolerance"), "d"),
           "targets": _number(stats.get("targets"), "d"), "tolerance_mm": _number(stats.get("tolerance_mm"), "g")}
    if largest is not None:
        out |= {"largest_deviation_mm": _number(largest["deviation_mm"], ".1f"),
                "largest_deviation_sigma_mm": _number(largest.get("sigma_mm"), ".1f"),
                "largest_deviation_against": largest.get("against", ""),
                "largest_deviation_target": largest["point"],
                "largest_deviation_azimuth_deg": _number(largest.get("azimuth_deg"), ".1f"),
                "largest_deviation_height_m": _number(largest.get("height_m"), ".2f")}
    fastest = (stats.get("changes") or {}).get("fastest") or {}
    if fastest.get("rate_mm_per_year") is not None:
        out |= {"fastest_rate_mm_per_year": _number(fastest["rate_mm_per_year"], ".2f"),
                "sigma_fastest_rate_mm_per_year": _number(fastest.get("sigma_rate_mm_per_year"), ".2f"),
                "fastest_rate_target": fastest.get("point", "")}
    return out


def _shape_fields(shape: dict) -> dict:
    """The lean (the axis's tilt from the vertical, mm per m) and the largest ovalization of a ring (the n = 2
    amplitude, mm, at the ring's mid-height from the throat), each with its sigma (fit/shape.json)."""
    out = {}
    tilt = shape.get("axis_tilt") or {}
    if tilt.get("determinable"):
        out |= {"lean_mm_per_m": _number(tilt.get("tilt_mm_per_m"), ".3f"),
                "sigma_lean_mm_per_m": _number(tilt.get("sigma_tilt_mm_per_m"), ".3f"),
                "lean_azimuth_deg": _number(tilt.get("lean_azimuth_deg"), ".0f")}
    rings = [r for r in shape.get("rings") or [] if r.get("ovalization_mm") is not None]
    if rings:
        ring = max(rings, key=lambda r: r["ovalization_mm"])
        out |= {"ovalization_mm": _number(ring["ovalization_mm"], ".1f"),
                "sigma_ovalization_mm": _number(ring.get("sigma_ovalization_mm"), ".1f"),
                "ovalization_height_m": _number((ring["z_from_m"] + ring["z_to_m"]) / 2, ".1f")}
    return out


def _compare_fields(summary: dict) -> dict:
    """Movements since the previous epoch (compare/summary.json)."""
    congruent = (summary.get("global_test") or {}).get("congruent")
    return {"significant_movements": _number(summary.get("n_significant"), "d"),
            "congruent": "" if congruent is None else str(bool(congruent)).lower(),
            "previous_epoch": str(summary.get("previous_epoch") or "")}


def index_row(survey: dict, status: dict | None, build_root: Path, epochs: dict) -> dict:
    """One row of index.csv: the survey, its status and, when it was built, its numbers.

    ``status`` is the job's record (None: the job did not finish); ``epochs`` maps project to epoch
    (the previous epoch's date when the comparison has not run).
    """
    build_root = Path(build_root)
    if status is None:
        status = {"status": "failed", "error": "the survey's job did not finish (killed?)"}
    row = dict.fromkeys(COLUMNS, "")
    row |= {"project": survey["project"], "tower": survey["tower"], "site": survey["site"],
            "epoch": survey["epoch"], "status": status["status"], "error": status["error"],
            "previous": survey["previous_project"] or survey["previous"],
            "previous_epoch": epochs.get(survey["previous_project"], ""),
            "log": Path(survey["log"]).relative_to(build_root).as_posix()}
    if status["status"] != "ok":
        return row
    build = Path(survey["build"])
    row["report"] = (build / "report.pdf").relative_to(build_root).as_posix()
    row["files"] = ";".join(p.relative_to(build_root).as_posix() for p in sorted(build.glob("*.csv")))
    findings = _read_json(build / "assess" / "findings.json")
    if findings:
        row |= _finding_fields(findings)
    shape = _read_json(build / "fit" / "shape.json")
    if shape:
        row |= _shape_fields(shape)
    compare = _read_json(build / "compare" / "summary.json")
    if compare:
        row |= {k: v for k, v in _compare_fields(compare).items() if v}
    return row


def csv_text(rows: list[dict]) -> str:
    """index.csv: the contract's columns first, then the extra ones."""
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return out.getvalue()


def write_index(run: Path) -> list[dict]:
    """Write index.csv and index.html under the index lock (each only if its content changed); return the rows."""
    plan = load_plan(run)
    build_root = Path(plan["build_root"])
    epochs = {s["project"]: s["epoch"] for s in plan["surveys"]}
    rows = [index_row(s, _read_json(Path(run) / "status" / f"{i}.json"), build_root, epochs)
            for i, s in enumerate(plan["surveys"])]
    rows.sort(key=lambda r: r["project"])
    build_root.mkdir(parents=True, exist_ok=True)
    with held_locks([str(build_root / INDEX_LOCK_FILE)], plan["lock_wait_s"]):
        replace_if_changed(build_root / "index.csv", csv_text(rows).encode())
        replace_if_changed(build_root / "index.html", dashboard.page_html(rows, plan["surveys_root"]).encode())
    return rows


def failure_lines(rows: list[dict], build_root: Path) -> list[str]:
    """One line per failed survey: its project folder, its error line and its log file."""
    return [f"failed: {r['project']}: {r['error']} (log: {Path(build_root) / r['log']})"
            for r in rows if r["status"] != "ok"]


# ---------------------------------------------------------------------------------------------
# the command line (fleet.mk calls it)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m pipeline.fleet", description="tower-inspect fleet runs "
                                     "(called by make reports; docs/operations.md)")
    sub = parser.add_subparsers(dest="command", required=True)
    plan = sub.add_parser("plan", help="find the surveys; print the new run folder")
    plan.add_argument("--surveys", type=Path, required=True, help="folder of project folders")
    plan.add_argument("--build-root", type=Path, required=True, help="folder of their build folders")
    plan.add_argument("--lock-wait", type=float, default=LOCK_WAIT_S, help="seconds to wait for a lock")
    plan.add_argument("--launch", default="", help="command prefix of each survey's make (FLEET_LAUNCH)")
    job = sub.add_parser("job", help="build one survey of the run")
    job.add_argument("--run", type=Path, required=True)
    job.add_argument("--make", default="make", help="the make program")
    job.add_argument("job", help="the survey's target in surveys.mk")
    index = sub.add_parser("index", help="write index.csv and index.html; exit 1 if a survey failed")
    index.add_argument("--run", type=Path, required=True)
    return parser


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.command == "plan":
            print(write_plan(args.surveys, args.build_root, args.lock_wait, args.launch))
            return 0
        if args.command == "job":
            run_job(args.run, args.job, args.make)
            return 0
        build_root = Path(load_plan(args.run)["build_root"])
        rows = write_index(args.run)
        shutil.rmtree(args.run, ignore_errors=True)
        lines = failure_lines(rows, build_root)
        for line in lines:
            print(line, file=sys.stderr)
        if lines:
            print(f"error: {len(lines)} of {len(rows)} surveys failed (index: {build_root / 'index.csv'})",
                  file=sys.stderr)
        return 1 if lines else 0
    except (PipelineError, LockTimeout) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"error: {exc.filename or '?'}: {exc.strerror or exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
