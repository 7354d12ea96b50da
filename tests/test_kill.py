"""SIGKILL at a random moment in every stage, then the stage again: what the killed run left is whole or
absent (never a torn Parquet, JSON or PDF), the rerun leaves no temporaries, and its outputs are
byte-identical to those of an undisturbed run in another build folder (the session's sample build,
report.pdf included)."""

from __future__ import annotations

import json
import signal
import subprocess
import time

import numpy as np
import pandas as pd
import pytest

from conftest import ENV, SAMPLE_GROUP, STAGES, stage_command

# with the other readers of the session's sample build, on one worker (conftest.py)
pytestmark = pytest.mark.xdist_group(SAMPLE_GROUP)

# a kill that came after the stage had ended is tried again this much sooner, at most KILL_TRIES times: the kill
# hits a running stage however loaded the machine is
SOONER, KILL_TRIES = 0.5, 12


def killed_while_running(stage, project, build, delay_s) -> bool:
    """Start the stage, SIGKILL it after ``delay_s``; tried again sooner (:data:`SOONER`) while the stage had
    already ended.  True when a kill hit it running."""
    for _ in range(KILL_TRIES):
        proc = subprocess.Popen(stage_command(stage, project, build), env=ENV, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        time.sleep(delay_s)
        running = proc.poll() is None
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        if running:
            return True
        delay_s *= SOONER
    return False


def stage_files(build, stage):
    """The files a stage publishes (its folder, or the report's files at the top of the build folder)."""
    if stage == "report":
        return {p.name: p for p in build.iterdir() if p.is_file() and not p.name.startswith(".")}
    folder = build / stage
    return {p.name: p for p in folder.iterdir()} if folder.is_dir() else {}


def assert_whole(files: dict):
    """Every published file reads as what it claims to be."""
    for name, path in files.items():
        if name.endswith(".parquet"):
            pd.read_parquet(path)
        elif name.endswith(".json"):
            json.loads(path.read_text())
        elif name.endswith(".pdf"):
            data = path.read_bytes()
            assert data.startswith(b"%PDF") and data.rstrip().endswith(b"%%EOF"), name
        elif name.endswith(".png"):
            assert path.read_bytes().startswith(b"\x89PNG"), name


def without_timings(value):
    """A JSON value with its measured durations and provenance times left out (they differ run to run)."""
    if isinstance(value, dict):
        return {k: without_timings(v) for k, v in value.items() if not (k.startswith("time") or k.endswith("_s")
                                                                          or k in ("created", "started"))}
    if isinstance(value, list):
        return [without_timings(v) for v in value]
    return value


def test_a_killed_stage_leaves_nothing_torn_and_its_rerun_is_identical(sample_build, tmp_path):
    ref_build, project = sample_build.build, sample_build.project
    build = tmp_path / "killed"
    rng = np.random.default_rng(20261216)
    for stage in STAGES:
        delay = rng.uniform(0.1, 0.95) * sample_build.seconds[stage]
        assert killed_while_running(stage, project, build, delay), stage
        assert_whole(stage_files(build, stage))
        rerun = subprocess.run(stage_command(stage, project, build), env=ENV, capture_output=True, text=True)
        assert rerun.returncode == 0, rerun.stderr[-2000:]
        ours, theirs = stage_files(build, stage), stage_files(ref_build, stage)
        assert sorted(ours) == sorted(theirs), stage
        for name, path in ours.items():
            if name.endswith(".json"):
                mine, ref = json.loads(path.read_text()), json.loads(theirs[name].read_text())
                assert without_timings(mine) == without_timings(ref), (stage, name)
            else:
                assert path.read_bytes() == theirs[name].read_bytes(), (stage, name)
    leftovers = [str(p) for p in build.rglob(".*tmp*")]
    assert not leftovers, leftovers
