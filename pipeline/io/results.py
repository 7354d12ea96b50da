"""What the earlier stages left in a build folder: the inputs that the render and report stages share.

One reader, so that neither stage imports the other: :func:`read_results` (fit, calibrate,
triangulate and import outputs), :func:`read_observations` (the image measurements, for the
residual figure), :func:`read_findings` (the assess stage's judgements) and :func:`read_figures` (the render
stage's figure records, for the report).  Every path comes from :class:`pipeline.io.paths.BuildPaths`, and a missing stage is
reported by :meth:`pipeline.io.paths.StageFolder.require`.
"""

from __future__ import annotations

from dataclasses import dataclass

import pandas as pd

from .paths import BuildPaths
from .tables import read_json, read_parquet, read_provenance


@dataclass(frozen=True)
class Results:
    """The outputs of the fit, calibrate, triangulate and import stages.

    Attributes
    ----------
    deviations : DataFrame, one row per target (``fit/deviations.parquet``): ``point``,
        ``azimuth_deg``, ``height_m`` (along the axis from the throat), ``deviation_mm`` (outward
        positive), ``sigma_deviation_mm``, ``radial_deviation_mm``, ``design_deviation_mm`` (Float64,
        NA without a design), ``excluded``, ``exceeds_tolerance``, ``X``, ``Y``, ``Z`` (m, object frame)
    shape : dict, ``fit/shape.json`` (the fitted hyperboloid, its sigmas, the azimuth convention)
    calibrate : dict, ``calibrate/summary.json``
    triangulate : dict, ``triangulate/summary.json``
    stations : DataFrame, ``calibrate/stations.parquet`` (one row per photograph)
    points : DataFrame, ``calibrate/points.parquet`` (one row per target, ``cov_XX`` ... in m^2)
    residuals : DataFrame, ``calibrate/residuals.parquet``, keyed by ``station``, ``point``
    import_summary : dict, ``import/summary.json``
    inputs : dict, file name -> SHA-256 of the project's input files (the fit's provenance)
    comparison : :class:`Comparison` with the previous epoch, or None (no ``[monitoring] previous``)
    local : DataFrame, ``fit/local.parquet`` (the local imperfections, one row per target), or None where the
        fit wrote none
    measurement : dict, ``measure/summary.json`` of a project measured from its photographs, else None
    """

    deviations: pd.DataFrame
    shape: dict
    calibrate: dict
    triangulate: dict
    stations: pd.DataFrame
    points: pd.DataFrame
    residuals: pd.DataFrame
    import_summary: dict
    inputs: dict
    comparison: "Comparison | None" = None
    local: pd.DataFrame | None = None
    measurement: dict | None = None


@dataclass(frozen=True)
class Comparison:
    """The compare stage's outputs: ``displacements`` (one row per target of both epochs, CONTRACT.md),
    ``summary`` (the tests) and ``history`` (every target's movement since the first epoch of the chain)."""

    displacements: pd.DataFrame
    summary: dict
    history: pd.DataFrame


def read_results(paths: BuildPaths, with_comparison: bool = False) -> Results:
    """The fit's, calibrate's, triangulate's and import's outputs (a PipelineError when the fit has not run);
    with ``with_comparison`` the compare stage's too (a PipelineError when it has not run)."""
    fit = paths.fit.require()
    cal = paths.calibrate
    comparison = None
    if with_comparison:
        folder = paths.compare.require()
        comparison = Comparison(read_parquet(folder.displacements), read_json(folder.summary),
                                read_parquet(folder.history))
    return Results(
        deviations=read_parquet(fit.deviations),
        shape=read_json(fit.shape),
        calibrate=read_json(cal.summary),
        triangulate=read_json(paths.triangulate.summary),
        stations=read_parquet(cal.stations),
        points=read_parquet(cal.points),
        residuals=read_parquet(cal.residuals),
        import_summary=read_json(paths.import_.summary),
        inputs=read_provenance(fit.deviations)["inputs"],
        comparison=comparison,
        local=read_parquet(fit.local) if fit.local.is_file() else None,
        measurement=read_json(paths.measure.summary) if paths.measure.summary.is_file() else None,
    )


def read_detections(paths: BuildPaths) -> pd.DataFrame:
    """Every blob the measure stage found in the photographs (``measure/detections.parquet``)."""
    return read_parquet(paths.measure.require().detections)


def read_observations(paths: BuildPaths) -> pd.DataFrame:
    """The image measurements as imported: ``station``, ``point``, ``x``, ``y`` (plate units), ..."""
    return read_parquet(paths.import_.require().observations)


def read_figures(paths: BuildPaths) -> list[dict]:
    """The render stage's figure records (``figures.json``)."""
    return read_json(paths.render.require().figures)["figures"]


def read_findings(paths: BuildPaths) -> dict:
    """The assess stage's findings (``assess/findings.json``): every verdict the report prints."""
    return read_json(paths.assess.require().findings)
