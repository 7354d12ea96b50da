"""The compare stage on two simulated epochs of one tower with known truth: the later survey (new camera
set-up and noise) has one bulge grown by 200 mm.  The movement is found where it exceeds the minimal
detectable displacement, nothing is found elsewhere, and the outputs have the contract's names."""

from __future__ import annotations

import dataclasses
import json
import logging

import numpy as np
import pandas as pd
import pytest

from pipeline import simulate
from pipeline.__main__ import main as cli

GROWTH_MM = 200.0
CONTRACT_COLUMNS = ["point", "dX_mm", "dY_mm", "dZ_mm", "displacement_normal_mm", "sigma_displacement_normal_mm",
                    "test_statistic", "significant", "mdd_mm", "azimuth_deg", "height_m"]


@pytest.fixture(scope="module")
def compared(tmp_path_factory):
    root = tmp_path_factory.mktemp("epochs")
    base = dataclasses.replace(simulate.cet_iasi_spec(), n_missing=0)
    d = base.deformation
    grown = dataclasses.replace(d, bulges=(dataclasses.replace(d.bulges[0], amplitude_mm=d.bulges[0].amplitude_mm
                                                               + GROWTH_MM),) + d.bulges[1:])
    t = base.tower
    extra = {"design": {"shape": "hyperboloid", "throat_radius": t.throat_radius, "c": t.c,
                        "throat_height": t.throat_height, "bottom_height": t.bottom_height,
                        "top_height": t.top_height, "wall_thickness": t.wall_thickness}}
    simulate.write_project(simulate.simulate(base), root / "tower-1979", {"name": "t", "epoch": "1979-06-14"}, extra)
    simulate.write_project(simulate.simulate(dataclasses.replace(base, deformation=grown, seed=1985)),
                           root / "tower-1985", {"name": "t", "epoch": "1985-06-14"},
                           extra | {"monitoring": {"previous": "../tower-1979"}})
    logging.getLogger("pipeline").setLevel(logging.ERROR)
    try:
        for stage in ("import", "triangulate", "calibrate", "fit"):
            assert cli([stage, str(root / "tower-1979"), "--build", str(root / "build" / "tower-1979")]) == 0
        for stage in ("import", "triangulate", "calibrate", "compare"):
            assert cli([stage, str(root / "tower-1985"), "--build", str(root / "build" / "tower-1985")]) == 0
    finally:
        logging.getLogger("pipeline").setLevel(logging.NOTSET)
    out = root / "build" / "tower-1985" / "compare"
    table = pd.read_parquet(out / "displacements.parquet")
    truths = [pd.read_csv(root / e / "truth" / "points.csv").set_index("point") for e in ("tower-1979", "tower-1985")]
    true = (truths[1]["normal_displacement_mm"] - truths[0]["normal_displacement_mm"]).reindex(table["point"])
    return table, json.loads((out / "summary.json").read_text()), true.to_numpy()


def test_outputs_follow_the_contract(compared):
    table, summary, _ = compared
    assert list(table.columns[:len(CONTRACT_COLUMNS)]) == CONTRACT_COLUMNS
    for key in ("epoch", "previous_epoch", "years", "n_compared", "n_significant", "datum_points", "global_test"):
        assert key in summary
    assert set(summary["global_test"]) >= {"statistic", "critical_value", "alpha", "congruent"}
    assert summary["n_compared"] == len(table) >= 930 and abs(summary["years"] - 6.0) < 0.01
    assert summary["n_significant"] == int(table["significant"].sum())


def test_the_grown_bulge_is_found_and_nothing_else(compared):
    table, summary, true = compared
    significant = table["significant"].to_numpy()
    assert significant[np.abs(true) > 1.2 * table["mdd_mm"].to_numpy()].all()
    assert not significant[np.abs(true) < 10.0].any()  # no false alarm on the 900-odd targets that stayed
    assert summary["datum_points"] >= len(table) - 20
    found = table[significant]
    z = (found["displacement_normal_mm"] - true[significant]) / found["sigma_displacement_normal_mm"]
    assert (np.abs(z) < 3).all()


def test_the_sigmas_are_on_the_safe_side(compared):
    """Without the covariances between targets (not in the blocks' outputs) each displacement's sigma
    keeps its epochs' datum and scale parts: the actual errors come out smaller, not larger (measured
    std 0.68; docs/compare.md)."""
    table, _, true = compared
    z = (table["displacement_normal_mm"] - true) / table["sigma_displacement_normal_mm"]
    assert abs(np.mean(z)) < 0.15 and 0.5 < np.std(z) <= 1.05
