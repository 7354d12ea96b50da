"""Three epochs of one tower: each comparison carries the earlier one's history on, and the report of
the third shows the largest movers' movement since the first epoch."""

from __future__ import annotations

import dataclasses
import json
import logging

import numpy as np
import pandas as pd
import pytest

from pipeline import simulate
from pipeline.__main__ import main as cli
from test_compare import BASE
from conftest import pdf_text

GROWTH_MM = (0.0, 80.0, 160.0)  # the first bulge's growth since the first epoch, per epoch


@pytest.fixture(scope="module")
def chain(tmp_path_factory):
    root = tmp_path_factory.mktemp("chain")
    t = BASE.tower
    design = {"shape": "hyperboloid", "throat_radius": t.throat_radius, "c": t.c, "throat_height": t.throat_height,
              "bottom_height": t.bottom_height, "top_height": t.top_height, "wall_thickness": t.wall_thickness}
    names = ("e1979", "e1985", "e1991")
    b = BASE.deformation.bulges[0]
    for k, (name, growth) in enumerate(zip(names, GROWTH_MM)):
        deformation = dataclasses.replace(BASE.deformation, bulges=(
            dataclasses.replace(b, amplitude_mm=b.amplitude_mm + growth),) + BASE.deformation.bulges[1:])
        extra = {"design": design} | ({"monitoring": {"previous": f"../{names[k - 1]}"}} if k else {})
        simulate.write_project(simulate.simulate(dataclasses.replace(BASE, seed=300 + k, deformation=deformation)),
                               root / name, {"name": "t", "epoch": f"{1979 + 6 * k}-06-14"}, extra)
    logging.getLogger("pipeline").setLevel(logging.ERROR)
    try:
        for k, name in enumerate(names):
            stages = ["import", "triangulate", "calibrate", "fit"] + (["compare"] if k else [])
            stages += ["assess", "render", "report"] if k == 2 else []
            for stage in stages:
                assert cli([stage, str(root / name), "--build", str(root / "build" / name)]) == 0
    finally:
        logging.getLogger("pipeline").setLevel(logging.NOTSET)
    return root, names


def test_the_history_carries_on(chain):
    root, names = chain
    h = pd.read_parquet(root / "build" / names[2] / "compare" / "history.parquet")
    assert sorted(h["epoch"].unique()) == ["1979-06-14", "1985-06-14", "1991-06-14"]
    first = h[h["epoch"] == "1979-06-14"]
    assert (first["displacement_normal_mm"] == 0).all() and (first["sigma_mm"] == 0).all()
    d2 = pd.read_parquet(root / "build" / names[1] / "compare" / "displacements.parquet").set_index("point")
    d3 = pd.read_parquet(root / "build" / names[2] / "compare" / "displacements.parquet").set_index("point")
    last = h[h["epoch"] == "1991-06-14"].set_index("point")
    common = last.index
    expected = d2["displacement_normal_mm"].reindex(common) + d3["displacement_normal_mm"].reindex(common)
    assert np.allclose(last["displacement_normal_mm"], expected)
    assert np.allclose(last["sigma_mm"], np.hypot(d2["sigma_displacement_normal_mm"].reindex(common),
                                                  d3["sigma_displacement_normal_mm"].reindex(common)))
    # the movement since the first epoch against the truth: within three of its sigmas where it is large
    truths = [pd.read_csv(root / n / "truth" / "points.csv").set_index("point") for n in (names[0], names[2])]
    true = (truths[1]["normal_displacement_mm"] - truths[0]["normal_displacement_mm"]).reindex(common)
    big = true.abs() > 100
    assert big.sum() >= 3
    z = (last["displacement_normal_mm"] - true)[big] / last["sigma_mm"][big]
    assert (z.abs() < 3).all(), z


def test_the_report_shows_the_history(chain):
    root, names = chain
    build = root / "build" / names[2]
    figures = json.loads((build / "render" / "figures.json").read_text())["figures"]
    assert any(f["file"] == "history.png" for f in figures)
    text = pdf_text(build / "report.pdf")
    assert "History of the largest movements" in text and "since 1979-06-14" in text
