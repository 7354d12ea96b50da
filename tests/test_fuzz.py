"""A seeded mutation loop over observations.csv, distances.csv and project.toml of the cet-iasi sample:
every mutated project either runs through the fit with a plausible result (exit 0), or stops with exit 2
and exactly one message line, never a traceback and never a half-written stage folder.

The mutations are what a new user does by accident: rows lost, doubled or cut, a cell changed to a wrong
number, a sign, nothing, text or a decimal comma, a column renamed or dropped, a key given a wrong value or
removed, a file truncated.  ``FUZZ_MUTATIONS`` sets how many are tried (default 24: about a minute and a half).
"""

from __future__ import annotations

import difflib
import json
import logging
import os
import re
import shutil
import sys

import numpy as np
import pytest

from pipeline.__main__ import main as cli

from conftest import CET_IASI

STAGES = ("import", "triangulate", "calibrate", "fit")
N_MUTATIONS = int(os.environ.get("FUZZ_MUTATIONS", "24"))  # and FUZZ_SEED the seed
TOML_VALUES = ("0", "-1", "1e300", "1e-300", "10.0", "0.001", "3", '"x"', "nan")
WEIRD_NUMBERS = ("0", "-1", "-20.355", "1e300", "1e-300", "nan", "inf", "", "abc", "1,5", "2.5.1", "1e9", "0.5")


@pytest.fixture(scope="module")
def small_project(tmp_path_factory):
    """The cet-iasi sample without its truth: about five seconds through the fit."""
    folder = tmp_path_factory.mktemp("fuzz") / "base"
    shutil.copytree(CET_IASI, folder, ignore=shutil.ignore_patterns("truth"))
    return folder


def _mutate_csv(text: str, rng) -> str:
    lines = text.splitlines()
    header, rows = lines[0], lines[1:]
    kind = rng.integers(8)
    if kind == 0 and rows:  # a row lost
        del rows[rng.integers(len(rows))]
    elif kind == 1 and rows:  # a row doubled
        i = rng.integers(len(rows))
        rows.insert(i, rows[i])
    elif kind == 2:  # the file cut anywhere
        return text[: rng.integers(len(text))]
    elif kind == 3:  # a column renamed
        names = header.split(",")
        names[rng.integers(len(names))] += rng.choice(["_", "x", " "])
        header = ",".join(names)
    elif kind == 4:  # a column dropped from the header only, or from every row
        names = header.split(",")
        j = int(rng.integers(len(names)))
        header = ",".join(n for k, n in enumerate(names) if k != j)
        if rng.random() < 0.5:
            rows = [",".join(c for k, c in enumerate(r.split(",")) if k != j) for r in rows]
    elif kind == 5:  # a trailing field
        i = rng.integers(len(rows)) if rows else 0
        if rows:
            rows[i] += ","
    else:  # a cell (numeric columns mostly) changed to a weird value
        if rows:
            i = int(rng.integers(len(rows)))
            cells = rows[i].split(",")
            j = int(rng.integers(2, len(cells))) if len(cells) > 2 else 0
            cells[j] = str(rng.choice(WEIRD_NUMBERS))
            rows[i] = ",".join(cells)
    return "\n".join([header] + rows) + "\n"


def _mutate_toml(text: str, rng) -> str:
    lines = text.splitlines()
    numbers = [i for i, ln in enumerate(lines) if re.match(r"^\w+ = [-0-9.\[]", ln)]
    keys = [i for i, ln in enumerate(lines) if re.match(r"^\w+ = ", ln)]
    kind = rng.integers(5)
    if kind == 0 and numbers:  # a number changed
        i = int(rng.choice(numbers))
        key = lines[i].split(" = ")[0]
        lines[i] = f"{key} = {rng.choice(TOML_VALUES)}"
    elif kind == 1 and keys:  # a key removed
        del lines[int(rng.choice(keys))]
    elif kind == 2:  # a setting added, sound or not
        lines += rng.choice(["[adjustment]\nalpha = 0.5", "[adjustment]\nmax_iterations = 2",
                             "[adjustment]\nconstraint_weight = 1e4", "[fit]\noutlier_k = 3.0",
                             "[calibration]\ndistortion = [\"K1\"]", "[adjustment]\nreject_blunders = false",
                             "[fit]\nazimuth_reference_target = \"nope\"", "[tolerance]\ndeviation_mm = 1"]).split("\n")
    elif kind == 3:  # the file cut
        return text[: rng.integers(len(text))]
    else:  # a table header mistyped
        tables = [i for i, ln in enumerate(lines) if ln.startswith("[")]
        i = int(rng.choice(tables))
        lines[i] = lines[i].replace("]", "s]", 1)
    return "\n".join(lines) + "\n"


def _change(before: str, after: str) -> str:
    """The first changed lines, for the failure message."""
    diff = [ln for ln in difflib.unified_diff(before.splitlines(), after.splitlines(), lineterm="", n=0)
            if ln[:1] in "+-" and not ln.startswith(("+++", "---"))]
    return " | ".join(d[:80] for d in diff[:4]) or "(no change)"


def _run(folder, build, capsys):
    """The stages in turn; (exit code, the stage that stopped, the error lines)."""
    for stage in STAGES:
        code = cli([stage, str(folder), "--build", str(build)])
        err = capsys.readouterr().err
        if code:
            return code, stage, [ln for ln in err.splitlines() if ln.startswith("error:")]
    return 0, None, []


def _plausible(build):
    shape = json.loads((build / "fit" / "shape.json").read_text())
    assert np.isfinite(shape["r"]) and np.isfinite(shape["sigma0"]) and shape["sigma0"] > 0
    assert abs(shape["r"] / 25.0 - 1.0) < 0.1  # the fit refuses beyond (pipeline.stages.fit)
    assert shape["points"] >= 10


def test_mutated_projects_run_or_stop_in_one_line(small_project, tmp_path, capsys):
    logging.getLogger("pipeline").setLevel(logging.ERROR)  # the log is not what is judged here
    rng = np.random.default_rng(int(os.environ.get("FUZZ_SEED", "20261216")))
    outcomes = {"ran": 0, "refused": 0}
    try:
        for n in range(N_MUTATIONS):
            folder = tmp_path / f"m{n}"
            shutil.copytree(small_project, folder)
            name = str(rng.choice(["observations.csv", "distances.csv", "project.toml"], p=[0.45, 0.2, 0.35]))
            path = folder / name
            mutate = _mutate_toml if name == "project.toml" else _mutate_csv
            before = path.read_text()
            path.write_text(mutate(before, rng))
            build = tmp_path / f"b{n}"
            change = _change(before, path.read_text())
            try:
                code, stage, errors = _run(folder, build, capsys)
            except Exception as exc:  # a traceback: say which mutation gave it
                exc.add_note(f"mutation {n} of {name}: {change}")
                raise
            what = f"mutation {n} of {name} ({change}): {stage}: {errors}"
            if code == 0:
                _plausible(build)
                outcomes["ran"] += 1
            else:
                assert code == 2 and len(errors) == 1, what
                assert not (build / stage).exists(), what  # nothing of the failing stage
                outcomes["refused"] += 1
                if os.environ.get("FUZZ_VERBOSE"):
                    print(what, file=sys.__stderr__)
            shutil.rmtree(folder)
            shutil.rmtree(build, ignore_errors=True)
    finally:
        logging.getLogger("pipeline").setLevel(logging.NOTSET)
    # the loop is a test only if both outcomes happen
    print(outcomes)
    assert outcomes["ran"] >= N_MUTATIONS // 10 and outcomes["refused"] >= N_MUTATIONS // 10, outcomes
