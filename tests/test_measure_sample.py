"""The sample of photographs (sample_projects/cet-iasi-photos): written as committed, and its photographs measured
against their truth (a smaller network of the same tower, so that the suite renders 8 photographs, not 48)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest

from conftest import REPO
from pipeline import simulate_photographs
from pipeline.stages import measure

SAMPLE = REPO / "sample_projects" / "cet-iasi-photos"


def test_the_committed_sample_is_what_the_simulator_writes(tmp_path):
    simulate_photographs.write_photographs_project(tmp_path / "photos")
    for name in ("project.toml", "targets.csv", "seeds.csv", "control.csv", "distances.csv", "truth/centres.csv",
                 "truth/render.json", "images/.gitignore"):
        assert (tmp_path / "photos" / name).read_bytes() == (SAMPLE / name).read_bytes(), name
    assert not (SAMPLE / "observations.csv").exists()  # a project of photographs


@pytest.fixture(scope="module")
def measured(tmp_path_factory):
    """Four of the sample's eight camera sites, two exposures each: rendered, then measured by the stage."""
    spec = simulate_photographs.photographs_spec()
    spec = dataclasses.replace(spec, network=dataclasses.replace(spec.network, n_sites=4,
                                                                 exposure_elevations_deg=(11.0, 27.0),
                                                                 exposure_azimuths_deg=(0.0,)))
    folder = tmp_path_factory.mktemp("photos") / "cet-iasi-photos-small"
    simulate_photographs.write_photographs_project(folder, spec)
    simulate_photographs.render_photographs(folder, spec)
    truth = pd.read_csv(folder / "truth" / "centres.csv")
    return measure.run(folder), truth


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

