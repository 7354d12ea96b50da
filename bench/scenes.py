"""Simulated networks for the benchmarks (shared by every benchmark)."""

from __future__ import annotations

import dataclasses

from pipeline import simulate


def ring_network(n_points: int, seed: int = 11) -> simulate.SurveySpec:
    """The cet-iasi geometry scaled up: 8 sites x 8 plates (64 stations), about ``n_points`` targets.

    About 3.9 rays per target, close to the sample survey and the networks of PERFORMANCE.md.
    """
    n_rings = max(2, int(round((n_points / 1.4) ** 0.5)))
    n_meridians = max(3, int(round(n_points / n_rings)))
    network = dataclasses.replace(simulate.Network(), exposure_azimuths_deg=(-10.0, 10.0),
                                  exposure_elevations_deg=(9.0, 21.0, 33.0, 44.0),
                                  max_incidence_deg=63.0)
    return dataclasses.replace(simulate.SurveySpec(), name="benchmark", network=network,
                               n_meridians=n_meridians, n_rings=n_rings, distances=(), seed=seed)
