"""The report's conclusions (DOMAIN.md item 13): the zones of concern, each with its place and size, the
recommendation the settings imply, the date of the next survey, and what the survey cannot decide.

Zones of concern, four kinds, each from the stage outputs:

* **tolerance** (``T1``, ``T2``, ...): targets beyond or possibly beyond the tolerance
  (``fit/deviations.parquet`` ``exceeds_tolerance``, ``possibly_beyond_tolerance``), grouped by
  :func:`pipeline.core.shell_zones.connected_groups` on the fit's own neighbour structure
  (:func:`pipeline.core.shell_zones.shell_neighbours`,
  the 8 nearest targets on the shell): two flagged targets of one sign are in one zone when one is among the
  other's neighbours, as the zones of deformation are connected; a zone is *beyond* when a target of it is;
* **local** (``L1``, ...): local imperfections above or possibly above their limit (``fit/local.parquet``), grouped
  the same way, per quantity (meridian gauge, ring template, slope change);
* **deformation** (``Z1``, ...): the zones of deformation of ``fit/shape.json`` as the fit wrote them (their
  number is the zone's of section 5);
* **movement** (``M1``, ...): targets that moved significantly since the previous epoch
  (``compare/displacements.parquet``), grouped the same way.

Each is described by :func:`describe_groups` (the shortest azimuth arc, the height ranges from the throat and
above the base, the extent in metres, the number of targets, the peak with its sigma and its ratio to the limit),
through the zones' own description, ``shell_zones._zone_records``.  A "possibly" flag counts only where the
survey resolves the limit (``k`` times the median sigma below it) and the value is significant at 3 sigma (the
zones of deformation's level); the other targets possibly beyond are counted under "what this survey cannot
decide" (:func:`survey_limits`), where a limit not resolved at all is said too.

The decision rules are :func:`recommend`: a pure function of the counts and the intervals
(``[conclusions]`` of project.toml).  ``docs/report.md`` ("Conclusions") states them.
"""

from __future__ import annotations

import calendar
import datetime as dt

import numpy as np
import pandas as pd

from ..core import shell_zones
from . import large

LOCAL_QUANTITIES = {"meridian": ("mm", "limit_meridian_mm", "along the meridian gauge", "meridian"),
                    "ring": ("mm", "limit_ring_mm", "along the ring template", "ring"),
                    "slope_change": ("deg", "slope_change_limit_deg", "change of the meridian slope", "slope change")}
FILES = {"tolerance": "targets.csv (beyond_tolerance, possibly_beyond_tolerance: the targets of every zone)",
         "local": "fit/local.parquet (meridian_, ring_, slope_change_above_limit and _possibly_above_limit)",
         "deformation": "fit/shape.json (deformation_zones; each target's zone in fit/deviations.parquet)",
         "movement": "compare/displacements.parquet (significant true)"}
DELIVERABLES = ("imperfection.inp and nodes.csv at the FE model's nodes (make imperfections NODES=fe_nodes.csv, "
                "a CSV of node, X, Y, Z in the tower frame), profiles.dxf, deviation_surface.vtu, deviation_grid.csv "
                "and targets.csv beside this report")
INTERVAL_CHOICE = ("a project default, not taken from a standard: to be set with the owner ([conclusions] "
                   "survey_interval_years, survey_interval_concern_years, interval_source)")


def _count(n: int, word: str) -> str:
    """``"1 zone"``, ``"3 zones"``."""
    return f"{n} {word}{'' if n == 1 else 's'}"


# -- zones on the shell ---------------------------------------------------------------------------------------

def shell_neighbours(dev: pd.DataFrame, shape: dict) -> np.ndarray:
    """The fit's neighbour structure: the 8 nearest targets on the fitted shell of every target of ``dev``.

    Parameters
    ----------
    dev : DataFrame, ``fit/deviations.parquet`` (``X``, ``Y``, ``Z`` in m, object frame)
    shape : dict, ``fit/shape.json`` (the seven parameters, named in ``parameters``)

    Returns
    -------
    (n, 9) int ndarray, :func:`pipeline.core.shell_zones.shell_neighbours` (itself first)
    """
    params = np.array([shape[name] for name in shape.get("parameters", ("X0", "Y0", "Z0", "r", "c", "alpha",
                                                                         "omega"))], float)
    return shell_zones.shell_neighbours(dev[["X", "Y", "Z"]].to_numpy(float), params)


def _throat_height(dev: pd.DataFrame) -> float | None:
    """The design throat height above the base (``height_above_base_m - height_m``), None without one."""
    if "height_above_base_m" not in dev:
        return None
    offset = (dev["height_above_base_m"].astype(float) - dev["height_m"].astype(float)).dropna()
    return float(offset.median()) if len(offset) else None


def place_and_size(rec: dict, throat_height: float | None) -> dict:
    """Where a zone is and how large, as the report prints them: ``azimuth_text`` (deg), ``above_base_text`` and
    ``throat_text`` (m; the heights of its targets above the base and from the throat), ``extent_m_text`` (m along
    the ring x m in height), and the same in one phrase each, ``place`` and ``extent``."""
    one = rec["targets"] == 1
    a0, a1 = (round(a) % 360 for a in (rec["azimuth_from_deg"], rec["azimuth_to_deg"]))
    z0, z1 = rec["height_min_m"], rec["height_max_m"]
    flat = one or z1 - z0 < 0.05
    out = {"azimuth_text": f"{a0:.0f}" if one else f"{a0:.0f} to {a1:.0f}",
           "throat_text": f"{z0:+.1f}" if flat else f"{z0:+.1f} to {z1:+.1f}",
           "above_base_text": "–" if throat_height is None else (
               f"{z0 + throat_height:.1f}" if flat else f"{z0 + throat_height:.1f} to {z1 + throat_height:.1f}"),
           "extent_m_text": "one target" if one else f"{rec['ring_extent_m']:.1f} x {rec['height_extent_m']:.1f}"}
    place = f"azimuth {out['azimuth_text']} deg; "
    place += (f"{out['throat_text']} m from the throat" if throat_height is None else
              f"{out['above_base_text']} m above the base ({out['throat_text']} m from the throat)")
    extent = ("one target" if one else
              f"{rec['ring_extent_m']:.1f} m along the ring x {rec['height_extent_m']:.1f} m in height")
    return out | {"place": place, "extent": extent}


def describe_groups(groups: list[np.ndarray], value: np.ndarray, sigma: np.ndarray, dev: pd.DataFrame,
                    shape: dict, limit: float | None, unit: str) -> list[dict]:
    """Place and size of each group, the largest ``|peak|`` first.

    Parameters
    ----------
    groups : list of int ndarrays, target indices into ``dev`` (:func:`pipeline.core.shell_zones.connected_groups`)
    value, sigma : (n,) ndarrays, the quantity judged and its sigma, in ``unit`` (mm or deg)
    dev : DataFrame, ``fit/deviations.parquet`` (``point``, ``azimuth_deg``, ``height_m``, ``height_above_base_m``)
    shape : dict, ``fit/shape.json`` (``r``, ``c``: the radius at a zone's centre height for its extent in m)
    limit : the limit ``value`` is judged against (same unit), or None
    unit : "mm" or "deg"

    Returns
    -------
    list of dict: the keys of a deformation zone (``azimuth_from_deg`` ... ``peak_point``, with ``peak_value``,
    ``peak_sigma``, ``mean_value`` in ``unit``), ``ring_extent_m`` (the azimuth arc at the fitted radius of the
    zone's centre height), ``height_extent_m``, ``ratio`` (``|peak| / limit``, None without a limit), ``unit``,
    ``place``, ``extent``, ``peak`` (text) and ``members`` (its target indices)
    """
    if not groups:
        return []
    peaks = np.array([np.max(np.abs(value[g])) for g in groups])
    ordered = [groups[i] for i in np.argsort(-peaks, kind="stable")]
    members = np.concatenate(ordered)
    labels = np.repeat(np.arange(1, len(ordered) + 1), [len(g) for g in ordered])
    records = shell_zones.zone_records(  # the zones' own description: one shortest arc, one peak, one centre
        members, labels, np.asarray(value, float) / 1e3, np.asarray(sigma, float) / 1e3,
        dev["azimuth_deg"].to_numpy(float), dev["height_m"].to_numpy(float), dev["point"].astype(str).to_numpy())
    throat = _throat_height(dev)
    out = []
    for rec, idx in zip(records, ordered):
        rec = {k: v for k, v in rec.items() if not k.endswith("_mm")} | {
            "peak_value": rec["peak_deviation_mm"], "peak_sigma": rec["peak_sigma_mm"],
            "mean_value": rec["mean_deviation_mm"], "unit": unit, "members": idx}
        radius = float(shape["r"]) * np.sqrt(1.0 + (rec["centre_height_m"] / float(shape["c"])) ** 2)
        rec["ring_extent_m"] = float(np.radians(rec["azimuth_extent_deg"]) * radius)
        rec["height_extent_m"] = float(rec["height_max_m"] - rec["height_min_m"])
        rec["ratio"] = abs(rec["peak_value"]) / limit if limit else None
        digits = "%+.2f" if unit == "deg" else "%+.1f"
        rec["peak"] = f"{digits % rec['peak_value']} ± {digits.replace('+', '') % rec['peak_sigma']}"
        out.append(rec | place_and_size(rec, throat))
    return out


def _limit_text(limit: float, unit: str) -> str:
    """A limit as printed: ``"45 mm"``, ``"0.86 deg"``."""
    return f"{limit:.2f} deg" if unit == "deg" else f"{limit:.0f} mm"


def _flag(column: pd.Series) -> np.ndarray:
    """A flag column as a bool array, False where a target has no row (NA)."""
    return column.astype("boolean").fillna(False).to_numpy(bool)


def _resolves(sigma: np.ndarray, k: float, limit: float) -> bool:
    """Whether the survey can check ``limit`` at all: ``k`` times the median sigma below it."""
    sigma = np.asarray(sigma, float)
    return bool(np.isfinite(sigma).any() and k * np.nanmedian(sigma) < limit)


def _judged(value, sigma, above, possibly, resolved, dev, neighbours, shape, limit, unit, word,
            groups=None) -> tuple[list, int]:
    """The zones of one flagged quantity, above (``word``: "beyond", "above") first, then possibly, each by
    ``|peak| / limit``, and the number of targets possibly above that are in no zone.

    The groups are :func:`pipeline.core.shell_zones.flagged_groups` (a target possibly above counts only where
    the limit is resolved and its value is significant at 3 sigma; one such target alone is no zone), or
    ``groups`` as the fit judged them (the tolerance's, tested with the errors their targets share)."""
    keep = ~dev["excluded"].to_numpy(bool)
    found, above, possibly, undecided = shell_zones.flagged_groups(value, sigma, above, possibly, resolved,
                                                                   neighbours, keep)
    # one target only possibly above is no zone (isolated: to be checked)
    found = groups if groups is not None else [g for g in found if len(g) > 1 or above[g].any()]
    in_zone = np.zeros(len(value), bool)
    for g in found:
        in_zone[g] = True
    undecided = undecided | (possibly & ~in_zone)
    zones = describe_groups(found, np.nan_to_num(value), np.nan_to_num(sigma), dev, shape, limit, unit)
    for z in zones:
        z["above"], z["possibly"] = int(above[z["members"]].sum()), int(possibly[z["members"]].sum())
        z["certain"] = z["above"] > 0
        z["targets_text"] = (f"{z['targets']}" if not z["possibly"] or not z["above"] else
                             f"{z['targets']} ({z['above']} {word}, {z['possibly']} possibly)")
    return sorted(zones, key=lambda z: (not z["certain"], -(z["ratio"] or 0.0))), int(undecided.sum())


def tolerance_zones(dev: pd.DataFrame, shape: dict, neighbours: np.ndarray) -> dict:
    """The zones of targets beyond or possibly beyond the tolerance (``T1``, ...).

    The value judged is the deviation the fit checked the tolerance against: from the design where there is
    one (``design_deviation_mm``), else from the best fit; the zones are the fit's (``tolerance_zone``: judged
    with the errors their targets share, ``fit/shape.json`` ``tolerance_zones``).  Returns ``zones`` (records of
    :func:`describe_groups` with ``status``, ``above``, ``possibly``, ``deformation_zones``), ``resolved`` and
    the counts of targets.
    """
    design = dev["design_deviation_mm"].astype(float).to_numpy()
    judged_design = bool(np.isfinite(design).any())
    value = design if judged_design else dev["deviation_mm"].to_numpy(float)
    sigma = (dev["sigma_design_deviation_mm"].astype(float).to_numpy()
             if judged_design and "sigma_design_deviation_mm" in dev else dev["sigma_deviation_mm"].to_numpy(float))
    tol, k = float(shape["tolerance_mm"]), float(shape.get("tolerance_k") or 1.6448536269514722)
    used = ~dev["excluded"].to_numpy(bool)
    resolved = _resolves(sigma[used], k, tol)
    beyond = dev["exceeds_tolerance"].to_numpy(bool)
    possibly = (dev["possibly_beyond_tolerance"].to_numpy(bool) if "possibly_beyond_tolerance" in dev
                else np.zeros(len(dev), bool))
    label = dev["tolerance_zone"].to_numpy(int)  # the fit's zones, judged with the errors their targets share
    groups = [np.flatnonzero(label == z) for z in np.unique(label[label > 0])]
    zones, undecided = _judged(value, sigma, beyond, possibly, resolved, dev, neighbours, shape, tol, "mm", "beyond",
                               groups)
    zone_of = dev["zone"].to_numpy(int) if "zone" in dev else np.full(len(dev), -1)
    for i, z in enumerate(zones, 1):
        z["id"], z["status"] = f"T{i}", "beyond" if z["certain"] else "possibly beyond"
        if z["targets"] == 1:
            z["status"] += " (one target: isolated, check it)"
        z["deformation_zones"] = sorted(int(n) for n in set(zone_of[z["members"]]) if n > 0)
        z["note"] = ", ".join(f"Z{n}" for n in z["deformation_zones"])
        z["limit_text"] = f"{tol:.0f} mm"
    return {"zones": zones, "resolved": resolved, "limit": tol, "k": k, "beyond": int(beyond.sum()),
            "possibly": int(possibly.sum()), "undecided": undecided, "excluded_beyond": int((beyond & ~used).sum()),
            "sigma_median": float(np.nanmedian(sigma[used])) if used.any() else None}


def local_zones(local: pd.DataFrame | None, block: dict | None, dev: pd.DataFrame, shape: dict,
                neighbours: np.ndarray) -> dict:
    """The zones of local imperfections above or possibly above their limit (``L1``, ...), per quantity.

    Parameters
    ----------
    local : DataFrame, ``fit/local.parquet`` (joined to ``dev`` by ``point``), or None before the local stage
    block : dict, ``fit/shape.json`` ``local`` (the limits, ``k``, ``counts``), or None

    Returns
    -------
    dict with ``zones`` (records of :func:`describe_groups` with ``along``, ``status``, ``limit_text``),
    ``unresolved`` (quantity -> the targets possibly above a limit the survey does not resolve) and ``undecided``
    (quantity -> the targets possibly above a resolved limit, in no zone: their value is within 3 sigma of zero)
    """
    if local is None or block is None:
        return {"zones": [], "unresolved": {}, "undecided": {}, "available": False}
    rows = local.set_index(local["point"].astype(str)).reindex(dev["point"].astype(str))
    zones, unresolved, undecided = [], {}, {}
    for name, (unit, limit_key, words, short) in LOCAL_QUANTITIES.items():
        if f"{name}_{unit}" not in rows:
            continue
        value = rows[f"{name}_{unit}"].to_numpy(float)
        sigma = rows[f"sigma_{name}_{unit}"].to_numpy(float)
        above, possibly = _flag(rows[f"{name}_above_limit"]), _flag(rows[f"{name}_possibly_above_limit"])
        limit = float(block[limit_key])
        resolved = _resolves(sigma, float(block["k"]), limit)
        found, left = _judged(value, sigma, above, possibly, resolved, dev, neighbours, shape, limit, unit, "above")
        if left:
            (undecided if resolved else unresolved)[name] = left
        for z in found:
            z |= {"along": words, "note": short, "status": "above" if z["certain"] else "possibly above",
                  "limit_text": _limit_text(limit, unit)}
            zones.append(z)
    zones.sort(key=lambda z: (not z["certain"], -(z["ratio"] or 0.0)))
    for i, z in enumerate(zones, 1):
        z["id"] = f"L{i}"
    return {"zones": zones, "unresolved": unresolved, "undecided": undecided, "available": True}


def deformation_concerns(shape: dict) -> list[dict]:
    """The zones of deformation of ``fit/shape.json`` (``Z1``, ...: the zone numbers of section 5), with their
    place, extent and the ratio of the peak (from the best fit) to the tolerance."""
    tol = float(shape["tolerance_mm"])
    out = []
    for z in shape.get("deformation_zones", []):
        rec = dict(z)
        base = z.get("height_min_above_base_m")
        throat = None if base is None else base - z["height_min_m"]
        radius = float(shape["r"]) * np.sqrt(1.0 + (z["centre_height_m"] / float(shape["c"])) ** 2)
        rec |= {"id": f"Z{z['zone']}", "status": z["kind"], "ratio": abs(z["peak_deviation_mm"]) / tol,
                "ring_extent_m": float(np.radians(z["azimuth_extent_deg"]) * radius),
                "height_extent_m": float(z["height_max_m"] - z["height_min_m"]),
                "peak": f"{z['peak_deviation_mm']:+.1f} ± {z['peak_sigma_mm']:.1f}",
                "targets_text": str(z["targets"]),
                "limit_text": f"{tol:.0f} mm", "note": "from the best fit"}
        out.append(rec | place_and_size(rec, throat))
    return out


def movement_zones(displacements: pd.DataFrame | None, summary: dict | None, dev: pd.DataFrame, shape: dict,
                   neighbours: np.ndarray) -> dict | None:
    """The zones of targets that moved significantly since the previous epoch (``M1``, ...), None without a
    comparison.  Grouped on this epoch's shell; the peak is the largest displacement along the normal, with its
    rate (mm/year)."""
    if displacements is None or summary is None:
        return None
    disp = displacements.set_index(displacements["point"].astype(str)).reindex(dev["point"].astype(str))
    value = disp["displacement_normal_mm"].to_numpy(float)
    sigma = disp["sigma_displacement_normal_mm"].to_numpy(float)
    moved = _flag(disp["significant"])
    rate = disp["rate_normal_mm_per_year"].to_numpy(float)
    groups = shell_zones.connected_groups(moved, np.sign(np.nan_to_num(value)), neighbours)
    zones = describe_groups(groups, np.nan_to_num(value), np.nan_to_num(sigma), dev, shape, None, "mm")
    points = dev["point"].astype(str).to_numpy()
    for i, z in enumerate(zones, 1):
        peak = z["members"][points[z["members"]] == z["peak_point"]][0]
        z |= {"id": f"M{i}", "status": "outward" if z["peak_value"] > 0 else "inward",
              "targets_text": str(z["targets"]),
              "limit_text": "–", "rate_mm_per_year": float(rate[peak]),
              "note": f"{rate[peak]:+.1f} mm/year"}
    g = summary["global_test"]
    return {"zones": zones, "previous_epoch": summary["previous_epoch"], "significant": int(moved.sum()),
            "changed_as_a_whole": (not g["congruent"]) and not moved.any(), "congruent": bool(g["congruent"])}


# -- the rules -----------------------------------------------------------------------------------------------

def next_survey_date(epoch: str, years: float) -> str:
    """The epoch (ISO date) plus ``years``, in whole months (the day kept, or the month's last day)."""
    start = dt.date.fromisoformat(str(epoch))
    months = start.month - 1 + int(round(12 * float(years)))
    year, month = start.year + months // 12, months % 12 + 1
    return dt.date(year, month, min(start.day, calendar.monthrange(year, month)[1])).isoformat()


def _years(years: float) -> str:
    """``"1 year"``, ``"2.5 years"``."""
    return f"{years:g} year{'' if years == 1 else 's'}"


def _headline(findings: dict, date: str) -> str:
    """The one line of the summary page and of the conclusions."""
    above = findings["local_above"]
    fe = [_count(findings["beyond"], "zone") + " beyond the tolerance" if findings["beyond"] else "",
          f"{_count(above, 'local imperfection')} above {'its' if above == 1 else 'their'} limit" if above else ""]
    fe = " and ".join(s for s in fe if s)
    possibly = findings["possibly"] + findings["local_possibly"]
    moved = findings["moved"] or findings["changed_as_a_whole"]
    if fe:
        return (f"Zones of concern: {fe}. The settings imply an FE re-check of the shell with the measured "
                f"imperfection field; next survey by {date}.")
    isolated = findings.get("isolated", 0)
    if possibly or isolated:
        what = [f"{_count(possibly, 'zone')} possibly beyond (the limit within their uncertainty)" if possibly else "",
                f"{_count(isolated, 'isolated target')} possibly beyond the tolerance (one target alone is no "
                "zone: check it)" if isolated else ""]
        return (f"No zone shown beyond a limit; {'; '.join(w for w in what if w)}. The settings imply a closer survey "
                f"of {'those zones' if possibly else 'those targets'} before a decision; next survey by {date}.")
    if moved:
        return (f"Within the tolerance and the local limits; significant movement since "
                f"{findings['previous_epoch']}. The settings imply the next survey sooner, by {date}.")
    since = f", no significant movement since {findings['previous_epoch']}" if findings.get("previous_epoch") else ""
    return f"No zone of concern: within the tolerance and the local limits{since}; next regular survey by {date}."


def recommend(findings: dict, intervals: dict, epoch: str) -> dict:
    """The recommendation the settings imply (docs/report.md, "Conclusions"); a pure function.

    Parameters
    ----------
    findings : dict of counts of zones: ``beyond`` (tolerance), ``possibly`` (possibly beyond, the limit
        resolved), ``local_above``, ``local_possibly``, ``moved`` (zones of significant movement),
        ``changed_as_a_whole`` (the global test found a change no target shows), ``previous_epoch`` (None
        without a comparison)
    intervals : dict ``regular_years``, ``concern_years``, ``source`` (``[conclusions]``; an empty source is
        stated as the project's own choice)
    epoch : str, ISO date of this survey

    Returns
    -------
    dict with ``level`` ("fe-recheck", "closer-survey", "shorter-interval" or "regular", in that order of
    precedence), ``concern`` (bool), ``actions`` (sentences, every rule that applies), ``headline`` and
    ``next_survey`` (``date``, ``interval_years``, ``reason``, ``source``)
    """
    fe = findings["beyond"] + findings["local_above"] > 0
    closer = findings["possibly"] + findings["local_possibly"] + findings.get("isolated", 0) > 0
    moved = findings["moved"] > 0 or bool(findings["changed_as_a_whole"])
    concern = fe or closer or moved
    years = float(intervals["concern_years"] if concern else intervals["regular_years"])
    date = next_survey_date(epoch, years)
    actions = []
    if fe:
        actions.append("An FE re-check of the shell with the measured imperfection field (the zones beyond a limit "
                       f"above, in their place and size). Deliverables: {DELIVERABLES}.")
    if findings["possibly"] + findings["local_possibly"]:
        actions.append("A closer survey of the zones only possibly beyond a limit, more precise than this one (a "
                       "deviation sigma well below the margin to the limit), before a decision on them.")
    if findings.get("isolated", 0):
        actions.append(f"A check of the {_count(findings['isolated'], 'isolated target')} possibly beyond the "
                       "tolerance: their image measurements and their place on the shell (one target alone may be a "
                       "faulty target or a feature smaller than the target spacing).")
    if moved:
        what = (f"{_count(findings['moved'], 'zone')} of significant movement" if findings["moved"] else
                "a change of the shell significant as a whole but at no single target")
        actions.append(f"The next survey sooner: {what} since {findings['previous_epoch']}, so the interval for a "
                       f"concern, {_years(years)}, instead of the regular {_years(float(intervals['regular_years']))}.")
    if not concern:
        actions.append(f"No action beyond the next regular survey, {_years(years)} after this one.")
    level = ("fe-recheck" if fe else "closer-survey" if closer else "shorter-interval" if moved else "regular")
    return {"level": level, "concern": concern, "actions": actions, "headline": _headline(findings, date),
            "next_survey": {"date": date, "interval_years": years, "interval_text": _years(years),
                            "source": intervals.get("source") or INTERVAL_CHOICE,
                            "reason": "a zone of concern" if concern else "no zone of concern"}}


RULES = ("beyond a limit (the tolerance, a local limit): an FE re-check",
         "only possibly beyond (the limit within the value ± k sigma): a closer survey before a decision",
         "significant movement since the previous epoch: the next survey sooner",
         "any of these is a concern: the next survey after survey_interval_concern_years, else after "
         "survey_interval_years")


# -- what the survey cannot decide ---------------------------------------------------------------------------

def _local_limits(block: dict | None, local: dict, n_targets: int) -> list[str]:
    """The sentences on the local limits the survey does not resolve and the targets without a local value."""
    if not local["available"]:
        return ["The local imperfections are not in this build (fit/local.parquet is missing): run the fit stage "
                "again; the local limits are not judged."]
    out = []
    for name, count in local["undecided"].items():
        unit, limit_key, words, _ = LOCAL_QUANTITIES[name]
        out.append(f"Possibly above the local limit {words} ({_limit_text(block[limit_key], unit)}) but in no zone: "
                   f"{_count(count, 'target')} with a value within 3 sigma of zero, which the survey tells neither "
                   "from zero nor from the limit; only a more precise survey can.")
    for name, count in local["unresolved"].items():
        unit, limit_key, words, _ = LOCAL_QUANTITIES[name]
        n = block["counts"][name]
        out.append(f"The local limit {words} ({_limit_text(block[limit_key], unit)}) is not resolved: "
                   f"{block['k']:.2f} times the median sigma ({n['sigma_median']:.2f} {unit}) exceeds it, so {count} "
                   "targets are possibly above it; they are not listed as zones, and only a more precise survey can "
                   "check this limit.")
    missing = [f"{n_targets - block['counts'][name]['determinable']} {LOCAL_QUANTITIES[name][2]}"
               for name in LOCAL_QUANTITIES if name in block.get("counts", {})
               and block["counts"][name]["determinable"] < n_targets]
    if missing:
        out.append(f"No local value (a gauge end beyond the survey's targets or across a gap: never extrapolated) "
                   f"at: {', '.join(missing)}, of {n_targets} targets.")
    return out


def survey_limits(stats: dict, shape: dict, tolerance: dict, local: dict, movement: dict | None,
                  not_determinable: int, convergence_lines=()) -> list[str]:
    """What this survey cannot decide, one sentence each: the accuracy against the goal of 20 % of the tolerance
    (DOMAIN.md), limits not resolved, targets not judged, the comparison's detection limit, unfinished
    adjustments."""
    out = [f"Not every adjustment converged ({_count(len(convergence_lines), 'sentence')} on the summary page): the "
           "results, and so these conclusions, are not final."] if convergence_lines else []
    tol, k = tolerance["limit"], tolerance["k"]
    if not stats.get("accuracy_met", True):
        out.append(f"The {stats['sigma_judged_of']}' RMS sigma, {stats['sigma_judged_rms_mm']:.1f} mm, is above the "
                   "accuracy goal "
                   f"of 20 % of the tolerance ({stats['accuracy_goal_mm']:.1f} mm; survey practice after "
                   f"DIN 18710): a target within ±{k:.2f} sigma of the {tol:.0f} mm tolerance is shown neither within "
                   f"nor beyond it; {tolerance['possibly']} targets are so (possibly beyond).")
    if tolerance["resolved"] and tolerance["undecided"]:
        n = tolerance["undecided"]
        out.append(f"Possibly beyond the tolerance but in no zone: {_count(n, 'target')}: alone (isolated, to be "
                   "checked), in a group whose mean is within 3 sigma with the errors its targets share (a pattern of "
                   "the network's errors), or with a deviation within 3 sigma of zero, which the survey tells neither "
                   "from zero nor from the tolerance (fit/shape.json tolerance_groups_not_zones).")
    if not tolerance["resolved"]:
        out.append(f"The tolerance is not resolved: {k:.2f} times the median deviation sigma "
                   f"({tolerance['sigma_median']:.1f} mm) exceeds it; the {tolerance['possibly']} targets possibly "
                   "beyond are not listed as zones, and the survey cannot check the tolerance.")
    out += _local_limits(shape.get("local"), local, int(shape.get("points", 0)) or int(stats.get("targets", 0)))
    excluded = len(shape.get("points_excluded", []))
    if excluded:
        beyond = tolerance["excluded_beyond"]
        of_them = f", {beyond} of them beyond the tolerance" if beyond else ""
        out.append(f"{_count(excluded, 'target')} excluded from the fit as isolated (off the shell; section 5) "
                   f"{'is' if excluded == 1 else 'are'} in no zone{of_them}: "
                   "a platform, a surviving blunder, or a defect narrower than the target spacing, which one target "
                   "cannot tell apart; to be looked at.")
    if not_determinable:
        out.append(f"{_count(not_determinable, 'target')} not determinable (no coordinates; section 3): the shell "
                   "is not judged there.")
    changes = stats.get("changes")
    if movement is not None and changes:
        out.append("A movement smaller than the minimal detectable displacement (median "
                   f"{changes['mdd_median_mm']:.0f} mm at {100 * changes['power']:.0f} % power) may be present "
                   "without being found; a rigid shift or tilt of the whole tower and a uniform change of its scale "
                   "cannot be seen (the datum of the comparison is the targets themselves; docs/compare.md).")
    return out


# -- everything the section prints ---------------------------------------------------------------------------

def _category(key: str, title: str, intro: str, zones: list[dict], empty: str) -> dict:
    """One list of zones of concern, cut at :data:`pipeline.render.large.ITEMS_LISTED` rows."""
    cap = large.capped([{k: v for k, v in z.items() if k != "members"} for z in zones])
    return {"key": key, "title": title, "intro": intro, "rows": cap["rows"], "total": cap["total"],
            "more": cap["more"], "file": FILES[key], "empty": empty}


def _isolated_text(shape: dict) -> str:
    """The targets possibly beyond the tolerance alone (``fit/shape.json`` ``tolerance_groups_not_zones``), named."""
    alone = [g for g in shape.get("tolerance_groups_not_zones", []) if g["targets"] == 1]
    if not alone:
        return ""
    listed = ", ".join(f"{g['points'][0]} ({g['mean_deviation_mm']:+.0f} ± {g['mean_sigma_mm']:.0f} mm)"
                       for g in alone[:large.ITEMS_LISTED])
    more = f" and {len(alone) - large.ITEMS_LISTED} more" if len(alone) > large.ITEMS_LISTED else ""
    return (f" Isolated targets possibly beyond, to be checked: {listed}{more} (fit/shape.json "
            "tolerance_groups_not_zones).")


def _categories(shape: dict, tolerance: dict, local: dict, deformation: list, movement: dict | None) -> list[dict]:
    """The four lists of zones of concern with their introductions (the template prints them in turn)."""
    tol, k, against = tolerance["limit"], tolerance["k"], shape.get("tolerance_against", "design")
    out = [_category("tolerance", "Beyond or possibly beyond the tolerance",
                     f"Beyond the {tol:.0f} mm tolerance against the {against} (|deviation| − {k:.3f} sigma above "
                     f"it) or possibly beyond (the tolerance within ±{k:.3f} sigma, the deviation beyond 3 sigma), in "
                     "zones of neighbouring targets of one sign (each among the other's 8 nearest on the shell) judged "
                     "with the errors they share: a zone of targets only possibly beyond has two or more and a mean "
                     "beyond 3 of its sigma (a target alone is isolated: to be checked); Z: the zone of deformation it "
                     "lies in." + _isolated_text(shape),
                     tolerance["zones"], f"No zone beyond the {tol:.0f} mm tolerance, nor possibly beyond it."),
           _category("local", "Local imperfections above or possibly above their limit",
                     "Above the local limit or possibly above (section 6.1; the value beyond 3 sigma), in zones as "
                     "above, per gauge.",
                     local["zones"], "No local imperfection above its limit, nor possibly above with a value beyond "
                     "3 sigma (see below)." if local["available"] else "Not computed in this build."),
           _category("deformation", "Zones of deformation",
                     "The zones of section 5 (neighbouring targets beyond 2 sigma from the best fit less its global "
                     "form, 3 or more of them beyond 3 sigma, their mean beyond 3 of its sigma with the errors they "
                     "share): departures beyond the noise, left out of the reference surface, acted on only where a "
                     "limit is exceeded (above); peak / limit against the tolerance.",
                     deformation, "No zone of deformation.")]
    if movement is not None:
        whole = " The shell changed significantly as a whole (global test), but at no single target." \
            if movement["changed_as_a_whole"] else ""
        out.append(_category("movement", f"Significant movement since {movement['previous_epoch']}",
                             f"Moved significantly since {movement['previous_epoch']} (the per-target test of section "
                             "7), in zones as above; peak: the displacement along the normal (mm), with its rate.",
                             movement["zones"],
                             "No target moved significantly." + whole))
    return out


def conclusions(dev: pd.DataFrame, shape: dict, stats: dict, settings: dict, epoch: str,
                local: pd.DataFrame | None = None, comparison: tuple | None = None, not_determinable: int = 0,
                convergence_lines=()) -> dict:
    """The conclusions section and the summary's verdict line.

    Parameters
    ----------
    dev : DataFrame, ``fit/deviations.parquet``
    shape : dict, ``fit/shape.json``
    stats : dict, ``render/stats.json`` (the accuracy against its goal; ``changes`` with a comparison)
    settings : dict, the ``[conclusions]`` table (``survey_interval_years``, ``survey_interval_concern_years``,
        ``interval_source``)
    epoch : str, ISO date of this survey ([project] epoch)
    local : DataFrame, ``fit/local.parquet``, or None
    comparison : (displacements, summary) of the compare stage, or None without ``[monitoring] previous``
    not_determinable : int, targets not determinable (calibrate/summary.json)
    convergence_lines : sentences on adjustments that did not converge

    Returns
    -------
    dict with ``recommendation`` (:func:`recommend`), ``findings`` (its input), ``categories`` (the lists of
    zones of concern, capped), ``in_no_zone`` (per quantity, the targets possibly beyond that are in no zone),
    ``limits`` (:func:`survey_limits`), ``intervals`` and ``rules`` (:data:`RULES`)
    """
    neighbours = shell_neighbours(dev, shape)
    tolerance = tolerance_zones(dev, shape, neighbours)
    loc = local_zones(local, shape.get("local"), dev, shape, neighbours)
    deformation = deformation_concerns(shape)
    movement = movement_zones(*(comparison or (None, None)), dev, shape, neighbours)
    count = lambda zones, certain: sum(1 for z in zones if z["certain"] == certain)  # noqa: E731
    findings = {"beyond": count(tolerance["zones"], True), "possibly": count(tolerance["zones"], False),
                "local_above": count(loc["zones"], True), "local_possibly": count(loc["zones"], False),
                "isolated": sum(1 for g in shape.get("tolerance_groups_not_zones", []) if g["targets"] == 1),
                "moved": len(movement["zones"]) if movement else 0,
                "changed_as_a_whole": bool(movement and movement["changed_as_a_whole"]),
                "previous_epoch": movement["previous_epoch"] if movement else None,
                "deformation_zones": len(deformation)}
    intervals = {"regular_years": settings["survey_interval_years"],
                 "concern_years": settings["survey_interval_concern_years"], "source": settings["interval_source"]}
    in_no_zone = {"tolerance": tolerance["undecided"]} | {name: loc["undecided"].get(name, 0)
                                                          + loc["unresolved"].get(name, 0) for name in LOCAL_QUANTITIES}
    return {"recommendation": recommend(findings, intervals, epoch), "findings": findings, "in_no_zone": in_no_zone,
            "intervals": intervals, "rules": RULES,
            "categories": _categories(shape, tolerance, loc, deformation, movement),
            "limits": survey_limits(stats, shape, tolerance, loc, movement, not_determinable, convergence_lines)}
