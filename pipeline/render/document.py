"""What the report's template prints: the context of ``templates/report.html.j2``, and the per-target table.

Everything is read from the stage outputs (:class:`pipeline.io.results.Results`, the assess stage's findings,
the render stage's figures); nothing is judged here, and nothing computed that the template then would not
print.
"""

from __future__ import annotations

import datetime as dt
import importlib.metadata
import json
import os
from pathlib import Path

import numpy as np
import pandas as pd

from .. import __version__
from ..io.results import Results
from . import conclusions, large
from .listing import Column, listing, number

CONDITIONS = (("weather", "weather"), ("sun", "sun"), ("operating_state", "operating state"))  # [project], cover
PACKAGES = ("numpy", "scipy", "numba", "pandas", "pyarrow", "pyvista", "vtk", "jinja2", "weasyprint")


def targets_table(results: Results) -> pd.DataFrame:
    """The per-target table of the appendix and of targets.csv: one row per target, in the fit's order.

    Columns: ``point``; ``X_m``, ``Y_m``, ``Z_m`` (object frame) with ``sigma_X_mm`` ...; ``n_rays``;
    ``azimuth_deg``, ``height_m``, ``height_above_base_m``; the deviations (mm, outward positive)
    ``deviation_mm``, ``sigma_deviation_mm``, ``radial_deviation_mm``, ``design_deviation_mm``,
    ``sigma_design_deviation_mm`` (with the shared errors); ``in_reference`` (in the reference fit: not in a zone);
    the flags ``excluded_from_fit``, ``beyond_tolerance`` and ``checked`` (by the blunder test in every
    direction, calibrate/points.parquet); with a comparison, the movement since the previous epoch
    (``displacement_normal_mm``, ``sigma_displacement_normal_mm``, ``moved_significantly``).
    """
    dev = results.deviations
    pts = results.points.set_index("point").loc[dev["point"]]
    return pd.DataFrame({
        "point": dev["point"].to_numpy(), "X_m": pts["X"].to_numpy(), "Y_m": pts["Y"].to_numpy(),
        "Z_m": pts["Z"].to_numpy(),
        "sigma_X_mm": np.sqrt(pts["cov_XX"].to_numpy()) * 1e3, "sigma_Y_mm": np.sqrt(pts["cov_YY"].to_numpy()) * 1e3,
        "sigma_Z_mm": np.sqrt(pts["cov_ZZ"].to_numpy()) * 1e3, "n_rays": pts["n_rays"].to_numpy(),
        "azimuth_deg": dev["azimuth_deg"].to_numpy(), "height_m": dev["height_m"].to_numpy(),
        "height_above_base_m": dev["height_above_base_m"].to_numpy(),
        "deviation_mm": dev["deviation_mm"].to_numpy(), "sigma_deviation_mm": dev["sigma_deviation_mm"].to_numpy(),
        "radial_deviation_mm": dev["radial_deviation_mm"].to_numpy(),
        "design_deviation_mm": dev["design_deviation_mm"].astype(float).to_numpy(),
        "sigma_design_deviation_mm": (dev["sigma_design_deviation_mm"].astype(float).to_numpy()
                                      if "sigma_design_deviation_mm" in dev else np.full(len(dev), np.nan)),
        "in_reference": dev["in_reference"].to_numpy() if "in_reference" in dev else ~dev["excluded"].to_numpy(),
        "excluded_from_fit": dev["excluded"].to_numpy(), "beyond_tolerance": dev["exceeds_tolerance"].to_numpy(),
        "possibly_beyond_tolerance": (dev["possibly_beyond_tolerance"].to_numpy() if "possibly_beyond_tolerance" in dev
                                      else np.zeros(len(dev), bool)),
        "checked": pts["checked"].to_numpy() if "checked" in pts else np.ones(len(dev), bool),
    } | _movement_columns(results, dev))


def _movement_columns(results: Results, dev: pd.DataFrame) -> dict:
    """With a comparison: every target's movement since the previous epoch (along the normal, with its sigma, and
    whether it is significant; NaN and False for a target not in both epochs)."""
    if results.comparison is None:
        return {}
    disp = results.comparison.displacements.set_index("point").reindex(dev["point"].astype(str))
    return {"displacement_normal_mm": disp["displacement_normal_mm"].to_numpy(float),
            "sigma_displacement_normal_mm": disp["sigma_displacement_normal_mm"].to_numpy(float),
            "moved_significantly": disp["significant"].astype("boolean").fillna(False).to_numpy(bool)}


DISPLACEMENT_COLUMNS = (  # displacements.csv: the target, then and now, the movement in the tower frame, the test
    "point", "azimuth_deg", "height_m", "height_above_base_m", "deviation_previous_mm", "deviation_mm",
    "displacement_normal_mm", "sigma_displacement_normal_mm", "displacement_radial_mm",
    "sigma_displacement_radial_mm", "displacement_vertical_mm", "sigma_displacement_vertical_mm",
    "displacement_circumferential_mm", "sigma_displacement_circumferential_mm", "rate_normal_mm_per_year",
    "sigma_rate_normal_mm_per_year", "test_statistic", "mdd_mm", "significant", "datum", "dX_mm", "dY_mm", "dZ_mm")


def displacements_table(results: Results) -> pd.DataFrame:
    """``displacements.csv`` beside the report: one row per target of both epochs, in the order of
    :data:`DISPLACEMENT_COLUMNS` (``compare/displacements.parquet``'s columns: the deviations then and now as the
    tolerance is judged, the movement along the normal and in the tower frame, radial, vertical and
    circumferential, each with its sigma, the rate, the test, the minimal detectable displacement, whether it is
    significant and whether it is in the datum; last the object-frame components), by azimuth then height."""
    disp = results.comparison.displacements
    table = disp[[c for c in DISPLACEMENT_COLUMNS if c in disp]]
    return table.sort_values(["azimuth_deg", "height_m"], kind="stable").reset_index(drop=True)


def versions() -> dict:
    """tower-inspect's version and those of the packages the results depend on."""
    out = {"tower-inspect": __version__}
    for name in PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def settings_shown(cfg: dict, results: Results) -> dict:
    """The tables of project.toml the report lists: every one, but ``[measure]`` only for a survey measured from
    its photographs (elsewhere its defaults say nothing about the survey)."""
    return cfg if results.measurement is not None else {k: v for k, v in cfg.items() if k != "measure"}


def config_lines(cfg: dict) -> list[tuple[str, str]]:
    """The configuration as ``table.key = value`` pairs (keys left at no value are left out), the
    ``camera`` tables last."""
    out = []
    for table, values in sorted(cfg.items(), key=lambda item: item[0] == "camera"):
        items = values.items() if table != "camera" else (
            (f"{cam}.{k}", v) for cam, keys in values.items() for k, v in keys.items())
        for key, value in items:
            if value is None or value == {} or value == "":
                continue
            out.append((f"{table}.{key}", json.dumps(value, default=str)))
    return out


def excluded_targets(dev: pd.DataFrame) -> list[dict]:
    """The targets excluded from the fit, with their deviation, statistic and reason (fit/deviations.parquet),
    the largest statistic first."""
    if "excluded_reason" not in dev:
        return []
    rows = dev[dev["excluded"]].sort_values("exclusion_statistic", ascending=False, kind="stable")
    return rows[["point", "deviation_mm", "sigma_deviation_mm", "exclusion_statistic", "excluded_reason"]
                ].to_dict("records")


def by_meridian(table: pd.DataFrame) -> pd.DataFrame:
    """The targets meridian by meridian (azimuth to 0.1 deg, in [0, 360): 359.96 is 0.0, on the meridian at 0),
    each from the bottom up; the azimuth printed as it is sorted."""
    azimuth = np.round(table["azimuth_deg"].to_numpy(float), 1) % 360.0
    out = table.assign(azimuth_deg=azimuth)
    return out.iloc[np.lexsort((out["height_m"].to_numpy(float), azimuth))].reset_index(drop=True)


def listed_targets(results: Results, table: pd.DataFrame) -> dict:
    """The targets the report's Appendix A lists.

    Up to :data:`pipeline.render.large.LARGE_SURVEY_TARGETS` targets: every one, meridian by meridian
    (:func:`by_meridian`).  Above:
    the targets that matter (:func:`pipeline.render.large.targets_that_matter`), most important first, at most
    :data:`pipeline.render.large.TARGETS_LISTED`; the full table is ``targets.csv``.

    Returns
    -------
    dict with ``large`` (bool), ``rows`` (records of ``table``, with ``moved`` and ``reason`` when large),
    ``total`` (targets that matter, or all), ``more`` (not listed), ``threshold``, ``limit``, ``counts``
    (one phrase per reason: "178 beyond tolerance") and ``moved_listed`` (whether there is a comparison)
    """
    if not large.is_large(len(table)):
        return {"large": False, "rows": by_meridian(table).to_dict("records"), "total": len(table), "more": 0,
                "threshold": large.LARGE_SURVEY_TARGETS, "limit": len(table), "counts": [], "moved_listed": False}
    dev = results.deviations
    if "exclusion_statistic" in dev:
        table = table.assign(exclusion_statistic=dev["exclusion_statistic"].to_numpy(float))
    moved = None
    if results.comparison is not None:
        disp = results.comparison.displacements
        moved = disp[disp["significant"].to_numpy(bool)]
    matter = large.targets_that_matter(table, moved)
    cap = large.capped(range(len(matter)), large.TARGETS_LISTED)
    counts = [f"{int(table[flag].to_numpy(bool).sum()) if flag in table else int(matter['moved'].sum())} {reason}"
              for flag, reason in large.REASONS.items() if flag in table or moved is not None]
    return {"large": True, "rows": matter.head(len(cap["rows"])).to_dict("records"), "total": cap["total"],
            "more": cap["more"], "threshold": large.LARGE_SURVEY_TARGETS, "limit": large.TARGETS_LISTED,
            "counts": counts, "moved_listed": moved is not None}


def _flags(t: dict) -> str:
    """A listed target's flags: x excluded from the fit, ! beyond tolerance, ~ possibly beyond, m moved
    significantly since the previous epoch, ? not checked by the blunder test in some direction."""
    moved = bool(t.get("moved", False)) or bool(t.get("moved_significantly", False))
    return ("x" * bool(t["excluded_from_fit"]) + "!" * bool(t["beyond_tolerance"])
            + "~" * bool(t["possibly_beyond_tolerance"]) + "m" * moved + "?" * (not t["checked"]))


def _value(key: str, fmt: str = "%.1f"):
    return lambda t: number(t[key], fmt)


def target_columns(compared: bool, above_base: bool) -> list[list[Column]]:
    """The columns of Appendix A, in groups: the target; its coordinates (object frame, m) and their sigmas (mm);
    rays, azimuth and height (above the base where the design gives it, else from the throat); the deviations
    (mm, outward positive) from the best fit with its sigma, radial, from the design with its sigma; with a
    comparison the movement along the normal and its sigma; the flags (:func:`_flags`)."""
    height = "height_above_base_m" if above_base else "height_m"
    groups = [
        [Column("target", "", lambda t: str(t["point"]), left=True)],
        [Column("X", "m", _value("X_m", "%.3f")), Column("Y", "m", _value("Y_m", "%.3f")),
         Column("Z", "m", _value("Z_m", "%.3f"))],
        [Column("sX", "mm", _value("sigma_X_mm")), Column("sY", "mm", _value("sigma_Y_mm")),
         Column("sZ", "mm", _value("sigma_Z_mm"))],
        [Column("rays", "", lambda t: str(t["n_rays"])), Column("azimuth", "deg", _value("azimuth_deg")),
         Column("height", "m", _value(height))],
        [Column("deviation", "mm", _value("deviation_mm")), Column("sigma", "mm", _value("sigma_deviation_mm")),
         Column("radial", "mm", _value("radial_deviation_mm"))],
        [Column("design", "mm", _value("design_deviation_mm")),
         Column("sigma", "mm", _value("sigma_design_deviation_mm"))],
    ]
    if compared:
        groups.append([Column("moved", "mm", _value("displacement_normal_mm")),
                       Column("sigma", "mm", _value("sigma_displacement_normal_mm"))])
    return groups + [[Column("flags", "", _flags, left=True)]]


def targets_listing(listed: dict, compared: bool, above_base: bool) -> dict:
    """Appendix A as a listing (:func:`pipeline.render.listing.listing`): the rows of :func:`listed_targets`,
    with a rule between two meridians when every target is listed (they are in meridian order then)."""
    rule = None if listed["large"] else (lambda t: t["azimuth_deg"])
    return listing(listed["rows"], target_columns(compared, above_base), rule)


def variance_components(calibrate: dict) -> dict:
    """The stations' variance components (square roots of the factors) as the report states them."""
    comps = calibrate.get("variance_components") or {}
    if not comps:
        return {"summary": "not estimated"}
    values = np.array(list(comps.values()))
    names = list(comps)
    lo, hi = int(np.argmin(values)), int(np.argmax(values))
    return {"summary": f"{len(values)} photographs; median {np.median(values):.2f}, from {values[lo]:.2f} "
                       f"({names[lo]}) to {values[hi]:.2f} ({names[hi]}) times the a-priori sigma; each "
                       "observation is tested against its photograph's"}


def _targets_not_compared(changes: dict | None) -> dict:
    """The targets of one epoch only (new, lost), named up to :data:`pipeline.render.large.NAMES_LISTED` each."""
    if changes is None:
        return {}
    return {key: large.capped(changes.get(key, []), large.NAMES_LISTED) for key in ("targets_new", "targets_lost")}


def processed_at() -> dt.datetime:
    """The report's "Processed" time (UTC): ``SOURCE_DATE_EPOCH`` (seconds) when set, else now."""
    epoch = os.environ.get("SOURCE_DATE_EPOCH", "").strip()
    return dt.datetime.fromtimestamp(int(epoch), dt.timezone.utc) if epoch else dt.datetime.now(dt.timezone.utc)


def section_numbers(compared: bool) -> dict[str, str]:
    """The report's numbering, decided once (the template and the conclusions' sentences print it): the engineer's
    sections first (``compared``: a changes section after the maps), the survey's own adjustment and calibration
    in appendices after the targets, the provenance last."""
    engineer = ["summary", "shape", "maps", *(["changes"] if compared else []), "conclusions", "method"]
    numbers = {name: str(i) for i, name in enumerate(engineer, 1)} | {"local": "3.1"}
    appendices = ("targets", "survey", "quality", "calibration", "provenance")
    return numbers | {name: f"Appendix {letter}" for name, letter in zip(appendices, "ABCDE")}


def context(results: Results, cfg: dict, figures: list[dict], findings: dict, render_dir: Path) -> dict:
    """Everything the template prints.

    Parameters
    ----------
    results : the earlier stages' outputs
    cfg : the project's settings, defaults filled in, one record per table
        (:meth:`pipeline.io.settings.Settings.table_records`)
    figures : the render stage's figure records (``render/figures.json``)
    findings : the assess stage's findings (``assess/findings.json``): every verdict and number printed
    render_dir : the folder of the figures' PNG files (absolute)
    """
    cal = results.calibrate
    stats = findings["statistics"]
    res = results.residuals
    rejected = res[res["outlier"] & (res["rejected_in_round"] > 0)].sort_values("w", ascending=False)
    targets = targets_table(results)
    listed = listed_targets(results, targets)
    rejected_listed = large.capped(range(len(rejected)))
    excluded_list = large.capped(excluded_targets(results.deviations))
    return {
        "project": cfg["project"], "cameras": cfg["camera"], "config": cfg, "calibration": cal,
        "shape": results.shape, "stats": stats, "import_summary": results.import_summary,
        "figures": {f["file"].rsplit(".", 1)[0]: f for f in figures}, "figure_list": figures,
        "render_dir": Path(render_dir).as_uri(),
        "rejected": rejected.head(len(rejected_listed["rows"])).to_dict("records"),
        "rejected_total": int(len(rejected)), "rejected_more": rejected_listed["more"],
        "not_intersected": int((res["outlier"] & (res["rejected_in_round"] == 0)).sum()),
        "targets": listed["rows"], "listed": listed,
        "targets_listing": targets_listing(listed, "changes" in stats, cfg["design"]["throat_height"] is not None),
        "stations": results.stations.to_dict("records"),
        "processed": processed_at().strftime("%Y-%m-%d %H:%M UTC"),
        "versions": versions(), "inputs": cal.get("provenance", {}).get("inputs", {}),
        "config_lines": config_lines(settings_shown(cfg, results)), "convergence": findings["convergence"],
        "variance": variance_components(cal),
        "excluded": excluded_list["rows"], "excluded_more": excluded_list["more"],
        "excluded_names": large.capped(results.shape.get("points_excluded", []), large.NAMES_LISTED),
        "not_determinable": large.capped(cal.get("points_not_determinable", [])),
        "zones": large.capped(results.shape.get("deformation_zones", [])),
        "local": results.shape.get("local"),  # the local imperfections (fit/shape.json local), None before them
        "significant_more": (max(int(stats["changes"]["n_significant"]) - int(stats["changes"]["listed"]), 0)
                             if "changes" in stats else 0),
        "changes_targets": _targets_not_compared(stats.get("changes")),
        "correlation": np.array(cal["correlation"]), "shape_correlation": np.array(results.shape["correlation"]),
        "sections": section_numbers(results.comparison is not None),
        "conclusions": conclusions.section(findings, results.shape, section_numbers(results.comparison is not None)),
        "features": large.capped(findings["features"]),
        "conditions": "; ".join(f"{label}: {cfg['project'][key]}" for key, label in CONDITIONS if cfg["project"][key]),
        "measurement": measurement_rows(results, cfg),
    }


def measurement_rows(results: Results, cfg: dict) -> dict | None:
    """The measure stage's account of each photograph (``measure/summary.json``) beside the calibrate stage's RMS
    image residual of it (px), for the report's measurement section; None for a survey not measured from its
    photographs."""
    summary = results.measurement
    if summary is None:
        return None
    res = results.residuals[~results.residuals["outlier"]]
    sq = (res["vx"] ** 2 + res["vy"] ** 2).groupby(res["station"]).mean() / 2
    camera_of = results.stations.set_index("station")["camera"]
    rows = []
    for station, photo in summary["per_photograph"].items():
        known = station in sq.index and station in camera_of.index
        rms = float(np.sqrt(sq[station])) / cfg["camera"][camera_of[station]]["pixel_size"] if known else None
        rows.append({"station": station, "file": photo["file"], "projected": photo["projected"],
                     "identified": photo["identified"], "ambiguous": photo["ambiguous"],
                     "rejected": photo["rejected_by_check"], "resection_rms_px": photo["resection_rms_px"],
                     "residual_rms_px": rms})
    return {"summary": summary, "rows": rows}
