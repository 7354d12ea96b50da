"""Every judgement of one survey, once: what ``assess/findings.json`` holds and the per-target table of the zones
(``assess/zones.parquet``).

:func:`assess` takes the fit's and the comparison's outputs and the ``[conclusions]`` intervals and returns the
findings: the statistics with the tolerance verdict (:mod:`pipeline.assess.statistics`), the zones of concern
(:mod:`pipeline.assess.zones`), the recommendation with its level and the next survey date
(:mod:`pipeline.assess.rules`), the features of the shell one row each (:mod:`pipeline.assess.features`), what the
survey cannot decide and the adjustments that did not converge
(:mod:`pipeline.assess.limits`).  The report, the fleet index and the dashboard print these and judge nothing
themselves.  The layout is in the README ("assess/findings.json").
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from . import features, limits, rules, statistics, zones

KINDS = ("tolerance", "local", "deformation", "movement")  # the zones' kinds, in the order the report lists them


def neighbour_indices(table: pd.DataFrame, dev: pd.DataFrame) -> np.ndarray:
    """The fit's neighbours (``fit/neighbours.parquet``: ``point`` and ``n0`` ... row numbers of
    ``fit/deviations.parquet``, itself first) as an (n, m) int array in the rows of ``dev``."""
    if not table["point"].astype(str).equals(dev["point"].astype(str).reset_index(drop=True)):
        raise ValueError("fit/neighbours.parquet is not of these deviations (its targets differ)")
    return table[[c for c in table.columns if c != "point"]].to_numpy(np.int64)


def _json_zone(zone: dict, points: np.ndarray) -> dict:
    """A zone record as findings.json holds it: its targets by name instead of their row numbers."""
    out = {k: v for k, v in zone.items() if k != "members"}
    if "members" in zone:
        out["points"] = [str(p) for p in points[zone["members"]]]
    return out


def assess(dev: pd.DataFrame, shape: dict, calibrate: dict, triangulate: dict, intervals: dict, epoch: str,
           neighbours: np.ndarray, local: pd.DataFrame | None = None, comparison=None) -> dict:
    """The findings of one survey.

    Parameters
    ----------
    dev : DataFrame, ``fit/deviations.parquet``; shape : dict, ``fit/shape.json``
    calibrate, triangulate : dict, the block adjustments' ``summary.json``
    intervals : dict, the ``[conclusions]`` table (``survey_interval_years``, ``survey_interval_concern_years``,
        ``interval_source``)
    epoch : str, ISO date of this survey ([project] epoch)
    neighbours : (n, m) int ndarray, the fit's neighbours in the rows of ``dev`` (:func:`neighbour_indices`)
    local : DataFrame, ``fit/local.parquet``, or None
    comparison : :class:`pipeline.io.results.Comparison`, or None without ``[monitoring] previous``

    Returns
    -------
    dict: ``verdict`` (the one line: the recommendation's headline), ``level``, ``features`` (one row per feature
    of the shell: :func:`pipeline.assess.features.features`), ``tolerance_verdict``,
    ``recommendation`` (:func:`pipeline.assess.rules.recommend`), ``counts`` (its input), ``zones`` (kind -> the
    zone records, their targets by name; ``movement`` None without a comparison), ``tolerance``, ``local``,
    ``movement`` (what each kind's judgement found besides its zones), ``in_no_zone``, ``intervals``, ``rules``,
    ``cannot_decide`` (sentences), ``convergence`` and ``statistics`` (:func:`pipeline.assess.statistics.summary_stats`,
    with ``changes`` after a comparison)
    """
    stats = statistics.summary_stats(dev, shape, calibrate)
    if comparison is not None:
        stats["changes"] = statistics.change_stats(comparison.displacements, comparison.summary, comparison.history)
    tolerance = zones.tolerance_zones(dev, shape, neighbours)
    loc = zones.local_zones(local, shape.get("local"), dev, shape, neighbours)
    deformation = zones.deformation_concerns(shape, dev)
    movement = (zones.movement_zones(comparison.displacements, comparison.summary, dev, shape, neighbours)
                if comparison is not None else None)
    shell_features = features.features(dev, deformation, movement["zones"] if movement else None,
                                       comparison.displacements if comparison is not None else None,
                                       shape.get("local"))
    at_size = [f["local"]["status"] for f in shell_features if "local" in f]
    count = lambda found, certain: sum(1 for z in found if z["certain"] == certain)  # noqa: E731
    counts = {"beyond": count(tolerance["zones"], True), "possibly": count(tolerance["zones"], False),
              "local_above": count(loc["zones"], True), "local_possibly": count(loc["zones"], False),
              "features_above": at_size.count("above"), "features_possibly": at_size.count("possibly above"),
              "isolated": sum(1 for g in shape.get("tolerance_groups_not_zones", []) if g["targets"] == 1),
              "moved": sum(1 for z in movement["zones"] if not z["isolated"]) if movement else 0,
              "moved_isolated": sum(1 for z in movement["zones"] if z["isolated"]) if movement else 0,
              "changed_as_a_whole": bool(movement and movement["changed_as_a_whole"]),
              "previous_epoch": movement["previous_epoch"] if movement else None,
              "deformation_zones": len(deformation)}
    given = {"regular_years": intervals["survey_interval_years"],
             "concern_years": intervals["survey_interval_concern_years"], "source": intervals["interval_source"]}
    recommendation = rules.recommend(counts, given, epoch)
    converged = limits.convergence(triangulate, calibrate, shape)
    in_no_zone = {"tolerance": tolerance["undecided"]} | {
        name: loc["undecided"].get(name, 0) + loc["unresolved"].get(name, 0) for name in zones.LOCAL_QUANTITIES}
    points = dev["point"].astype(str).to_numpy()
    found = {"tolerance": tolerance["zones"], "local": loc["zones"], "deformation": deformation,
             "movement": movement["zones"] if movement else None}
    return {
        "verdict": recommendation["headline"], "level": recommendation["level"], "features": shell_features,
        "tolerance_verdict": stats["verdict"], "recommendation": recommendation, "counts": counts,
        "zones": {kind: None if z is None else [_json_zone(r, points) for r in z] for kind, z in found.items()},
        "tolerance": {k: v for k, v in tolerance.items() if k != "zones"},
        "local": {k: v for k, v in loc.items() if k != "zones"},
        "movement": None if movement is None else {k: v for k, v in movement.items() if k != "zones"},
        "in_no_zone": in_no_zone, "intervals": given, "rules": list(rules.RULES),
        "cannot_decide": limits.survey_limits(stats, shape, tolerance, loc, movement,
                                              len(calibrate.get("points_not_determinable", [])), converged["all"]),
        "convergence": converged, "statistics": stats,
    }


def memberships(findings: dict) -> pd.DataFrame:
    """``assess/zones.parquet``: one row per target of a zone of concern: ``point``, ``zone`` (``T1``, ``L2``,
    ...), ``kind`` (tolerance, local, deformation, movement) and ``status`` (as the report prints it); a target
    in several zones has a row in each."""
    rows = [(point, z["id"], kind, z["status"]) for kind in KINDS for z in (findings["zones"][kind] or [])
            for point in z["points"]]
    return pd.DataFrame(rows, columns=["point", "zone", "kind", "status"]).astype(
        {"point": str, "zone": str, "kind": str, "status": str})
