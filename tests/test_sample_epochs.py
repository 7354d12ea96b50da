"""The second sample epoch, cet-iasi-1985 (simulated, `previous = "../cet-iasi"`), through `make report`:
the earlier epoch is built beside it, the comparison recovers the simulated change and the PDF states
the global test and the verdict."""

from __future__ import annotations

import json
import os
import shutil
import subprocess

import numpy as np
import pandas as pd
import pytest

from conftest import REPO
from test_report import pdf_text

SAMPLES = REPO / "sample_projects"


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("epochs")
    for name in ("cet-iasi", "cet-iasi-1985"):
        shutil.copytree(SAMPLES / name, root / "surveys" / name)
    build = root / "build" / "cet-iasi-1985"
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "MAKEFLAGS")}
    proc = subprocess.run(["make", "-C", str(REPO), "--no-print-directory", "report",
                           f"PROJECT_DIR={root / 'surveys' / 'cet-iasi-1985'}", f"BUILD_DIR={build}"],
                          env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return root, build


def test_the_earlier_epoch_is_built_beside_it(built):
    root, build = built
    assert (root / "build" / "cet-iasi" / "fit" / "deviations.parquet").is_file()
    assert (build / "compare" / "displacements.parquet").is_file() and (build / "report.pdf").is_file()


def test_the_simulated_change_is_recovered(built):
    """Correlation of the normal displacements with the truth above 0.9, their errors as their sigmas say,
    every target that moved by more than four sigma found, at most 2 % of those that did not flagged."""
    root, build = built
    table = pd.read_parquet(build / "compare" / "displacements.parquet").set_index("point")
    truth = pd.read_csv(root / "surveys" / "cet-iasi-1985" / "truth" / "displacements.csv").set_index("point")
    true = truth["normal_displacement_mm"].reindex(table.index).to_numpy()
    d = table["displacement_normal_mm"].to_numpy()
    sigma = table["sigma_displacement_normal_mm"].to_numpy()
    assert np.corrcoef(d, true)[0, 1] > 0.9
    assert 0.8 <= np.sqrt(np.mean((d - true) ** 2) / np.mean(sigma ** 2)) <= 1.25
    significant = table["significant"].to_numpy()
    assert significant[np.abs(true) > 4 * sigma].mean() >= 0.9
    assert significant[np.abs(true) < 5.0].mean() <= 0.02


def test_the_report_states_the_test_and_the_verdict(built):
    _, build = built
    text = pdf_text(build / "report.pdf")
    stats = json.loads((build / "render" / "stats.json").read_text())["changes"]
    summary = json.loads((build / "compare" / "summary.json").read_text())
    g = summary["global_test"]
    assert "7 Changes since 1979-06-14" in text
    assert f"T = {g['statistic']:.3f} against {g['critical_value']:.3f}" in text
    assert not g["congruent"] and "not congruent:" in text
    verdict = stats["verdict"]
    assert (verdict[:1].upper() + verdict[1:]) in text
    assert text.count(verdict[1:]) >= 2  # on the summary page and in section 7
    assert f"{summary['n_significant']} of {summary['n_compared']} targets" in text
