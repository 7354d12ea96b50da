"""The sample of photographs (sample_projects/cet-iasi-photos): written as committed, its photographs measured
against their truth, and the survey taken from them to the PDF (a smaller network of the same tower, so that the
suite renders 8 photographs, not 48)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pandas as pd
import pytest

from conftest import REPO, pdf_text, run_stage
from pipeline import simulate_photographs

SAMPLE = REPO / "sample_projects" / "cet-iasi-photos"


def test_the_committed_sample_is_what_the_simulator_writes(tmp_path):
    simulate_photographs.write_photographs_project(tmp_path / "photos")
    for name in ("project.toml", "targets.csv", "seeds.csv", "control.csv", "distances.csv", "truth/centres.csv",
                 "truth/render.json", "images/.gitignore"):
        assert (tmp_path / "photos" / name).read_bytes() == (SAMPLE / name).read_bytes(), name
    assert not (SAMPLE / "observations.csv").exists()  # a project of photographs


STAGES = ("measure", "import", "triangulate", "calibrate", "fit", "assess", "render", "report")


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """Four of the sample's eight camera sites, two exposures each: rendered, then every stage from the measure
    to the report (azimuth 0 by bearing: the sample's reference target is not seen by so few photographs)."""
    spec = simulate_photographs.photographs_spec()
    spec = dataclasses.replace(spec, network=dataclasses.replace(spec.network, n_sites=4,
                                                                 exposure_elevations_deg=(11.0, 27.0),
                                                                 exposure_azimuths_deg=(0.0,)))
    root = tmp_path_factory.mktemp("photos")
    folder, build = root / "cet-iasi-photos-small", root / "build"
    simulate_photographs.write_photographs_project(folder, spec)
    toml = folder / "project.toml"
    toml.write_text(toml.read_text().replace('azimuth_reference_target = "M01R13"', "azimuth_reference_bearing = 0.0"))
    simulate_photographs.render_photographs(folder, spec)
    for stage in STAGES:
        run_stage(stage, folder, build)
    return folder, build


@pytest.fixture(scope="module")
def measured(built):
    """What the measure stage wrote, and the truth of every drawn target's image."""
    folder, build = built
    result = {"observations": pd.read_csv(build / "measure" / "observations.csv", dtype={"point": str}),
              "detections": pd.read_parquet(build / "measure" / "detections.parquet"),
              "summary": json.loads((build / "measure" / "summary.json").read_text())}
    return result, pd.read_csv(folder / "truth" / "centres.csv", dtype={"point": str})


def test_the_tower_photographs_are_measured_to_hundredths_of_a_pixel(measured):
    result, truth = measured
    obs = result["observations"]
    paired = obs.merge(truth, on=["station", "point"], suffixes=("", "_true"), how="left")
    assert paired["x_true"].notna().all()  # nothing identified that was not drawn there
    error = np.column_stack([paired["x"] - paired["x_true"], paired["y"] - paired["y_true"]])
    assert np.abs(error).max() < 0.5  # no wrong id (the targets are 100 px and more apart)
    visible = truth[truth["visible"]]
    assert len(obs) >= 0.99 * len(visible)
    assert np.sqrt(np.mean(error ** 2)) <= 0.05  # the goal, targets of 10 to 20 px
    own = result["detections"].set_index(["station", "point"]).loc[list(zip(obs["station"], obs["point"]))]
    ratio = np.sqrt(np.mean((error / own[["sigma_x", "sigma_y"]].to_numpy()) ** 2, axis=0))
    assert ((ratio >= 0.8) & (ratio <= 1.25)).all(), ratio



def test_the_report_shows_the_measurement(built, measured):
    """From the photographs to the PDF: Appendix B's measurement section with one row per photograph and the
    photograph with the most targets drawn; the calibrate stage fits the points at their own sigmas."""
    folder, build = built
    result, _ = measured
    text = " ".join(pdf_text(build / "report.pdf").split())
    assert "Measurement in the photographs" in text
    assert f"{len(result['observations'])} image points in 8 of 8 photographs" in text
    for photo in result["summary"]["per_photograph"].values():
        assert photo["file"] in text
    figures = json.loads((build / "render" / "figures.json").read_text())["figures"]
    assert "measurement.png" in [f["file"] for f in figures]
    calibrate = json.loads((build / "calibrate" / "summary.json").read_text())
    assert 0.8 < calibrate["sigma0"] < 1.4  # each point weighed by its own sigma (the camera's is below them)
