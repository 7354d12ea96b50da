"""The measure of one 24-megapixel photograph on one core (target: at most 2 s, issue 26).

A photograph of the cet-iasi tower's targets (6000 x 4000 px, the sample cet-iasi-photos's photograph S1-3,
some 290 targets of 15-30 px) is rendered and written as JPEG; timed: reading it (the baseline: decoding the JPEG,
what any measurement pays) and reading plus measuring it (detection, centres, identification from the seeds,
eccentricity), OpenCV held to one thread.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import cv2
import pandas as pd

from pipeline import simulate_photographs
from pipeline.core.measure import detect, photograph
from pipeline.io.photographs import read_photograph, read_seeds, read_targets, find_photographs
from pipeline.io.settings import load_settings

from .bench_import import best_of

TARGET_S = 2.0
STATION = 2  # the third photograph, S1-3: one of the sample's busiest (some 290 targets found)


def run() -> bool:
    cv2.setNumThreads(1)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "photos"
        simulate_photographs.write_photographs_project(folder)
        simulate_photographs.render_photographs(folder, first=STATION + 1)
        seeds_csv = pd.read_csv(folder / "seeds.csv", dtype=str)
        station = seeds_csv["station"].unique()[STATION]
        seeds_csv[seeds_csv["station"] == station].to_csv(folder / "seeds.csv", index=False)
        for other in (folder / "images").glob("*.jpg"):
            if other.stem != station:
                other.unlink()
        settings = load_settings(folder / "project.toml")
        cam = settings.camera["digital"]
        photographs = find_photographs(folder / "images")
        station, path = next(iter(photographs.items()))
        layout = read_targets(folder / "targets.csv", settings.measure.diameter)
        seeds = read_seeds(folder / "seeds.csv", layout, photographs)
        seeds = seeds[seeds["station"] == station]
        interior = photograph.Interior.from_camera(cam.principal_distance, cam.principal_point, cam.pixel_size,
                                                   cam.image_size)

        def measured():
            return photograph.measure_photograph(read_photograph(path, "green"), "dark", detect.DetectionLimits(), layout,
                                                 seeds["index"].to_numpy(), seeds[["x", "y"]].to_numpy(float),
                                                 interior)

        found = measured().summary
        baseline = best_of(lambda: read_photograph(path, "green"))
        stage = best_of(measured)
    print(f"photograph {station}: 6000 x 4000 px, {found['identified']} of {found['projected']} targets identified")
    print(f"reading it (JPEG decode) baseline: {baseline:6.2f} s")
    print(f"reading and measuring it: {stage:6.2f} s  = {stage / baseline:.1f} x baseline")
    ok = stage <= TARGET_S
    print(f"target at most {TARGET_S:.0f} s: {'met' if ok else 'MISSED'}")
    return ok
