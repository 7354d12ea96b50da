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
                                  max_incidence_deg=68.0)
    return dataclasses.replace(simulate.SurveySpec(), name="benchmark", network=network,
                               n_meridians=n_meridians, n_rings=n_rings, distances=(), seed=seed)


def digital_camera() -> simulate.Camera:
    """A modern survey camera: 35 mm lens on 6000 x 4000 pixels of 3.9 um, K1 8e-5 mm^-2 and P1, P2 of
    1e-5 mm^-1 as in issue 13, K2 -1e-7 mm^-4: 43 px of correction at the corners (K1 alone 57 px; the
    issue's "about 100 px" is not what these coefficients give at r = 14.1 mm)."""
    return dataclasses.replace(simulate.digital_24mm(), principal_distance=35.4, principal_point=(0.031, -0.018),
                               nominal_principal_distance=35.0,
                               distortion={"K1": 8.0e-5, "K2": -1.0e-7, "K3": 0.0, "P1": 1.0e-5, "P2": -1.0e-5})


def digital_survey(n_points: int = 98_000, n_sites: int = 8, seed: int = 2026) -> simulate.SurveySpec:
    """A tower photographed today: ``n_sites`` x 8 photographs with :func:`digital_camera`, about
    ``n_points`` targets seen on some 5.3 photographs each (the block of issue 13 at 8 sites)."""
    spec = ring_network(n_points, seed=seed)
    network = dataclasses.replace(spec.network, n_sites=n_sites, exposure_azimuths_deg=(-16.0, 16.0),
                                  exposure_elevations_deg=(10.0, 24.0, 38.0, 50.0), margin_mm=0.1,
                                  max_incidence_deg=68.0)
    return dataclasses.replace(spec, name="digital benchmark", camera=digital_camera(), network=network,
                               apriori_sigma=0.5, noise_sigma=0.5)
