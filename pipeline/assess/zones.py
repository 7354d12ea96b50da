"""The zones of concern (DOMAIN.md item 13), each with its place and size, from the stage outputs.

Four kinds:

* **tolerance** (``T1``, ``T2``, ...): targets beyond or possibly beyond the tolerance
  (``fit/deviations.parquet`` ``exceeds_tolerance``, ``possibly_beyond_tolerance``), in the zones the fit judged
  with the errors their targets share (``tolerance_zone``); a zone is *beyond* when a target of it is;
* **local** (``L1``, ...): local imperfections above or possibly above their limit (``fit/local.parquet``), grouped
  by :func:`pipeline.core.shell.zones.flagged_groups` on the fit's neighbours (``fit/neighbours.parquet``: two
  flagged targets of one sign are in one zone when one is among the other's 8 nearest on the shell), per
  quantity (meridian gauge, ring template, slope change);
* **deformation** (``Z1``, ...): the zones of deformation of ``fit/shape.json`` as the fit wrote them;
* **movement** (``M1``, ...): targets that moved significantly since the previous epoch
  (``compare/displacements.parquet``), grouped the same way and split at separate peaks of the displacement
  (:func:`pipeline.core.shell.zones.split_at_peaks`: a new dent beside one that deepened is its own zone).

Each is described by :func:`describe_groups` (the shortest azimuth arc, the height ranges from the throat and
above the base, the extent in metres, the number of targets, the peak with its sigma and its ratio to the limit),
through the zones' own description, :func:`pipeline.core.shell.zones.zone_records`.  A "possibly" flag counts
only where the survey resolves the limit (``k`` times the median sigma below it) and the value is significant at
3 sigma (the zones of deformation's level); the other targets possibly beyond are counted as in no zone.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from ..core.shell import hyperboloid as hb
from ..core.shell import zones as shell_zones
from ..core.shell.frame import throat_above_base
from .statistics import judged

LOCAL_QUANTITIES = {"meridian": ("mm", "limit_meridian_mm", "along the meridian gauge", "meridian"),
                    "ring": ("mm", "limit_ring_mm", "along the ring template", "ring"),
                    "slope_change": ("deg", "slope_change_limit_deg", "change of the meridian slope", "slope change")}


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
    groups : list of int ndarrays, target indices into ``dev`` (:func:`pipeline.core.shell.zones.connected_groups`)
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
    throat = (throat_above_base(dev["height_above_base_m"], dev["height_m"])
              if "height_above_base_m" in dev else None)
    out = []
    for rec, idx in zip(records, ordered):
        rec = {k: v for k, v in rec.items() if not k.endswith("_mm")} | {
            "peak_value": rec["peak_deviation_mm"], "peak_sigma": rec["peak_sigma_mm"],
            "mean_value": rec["mean_deviation_mm"], "unit": unit, "members": idx}
        radius = float(hb.radius_at(rec["centre_height_m"], float(shape["r"]), float(shape["c"])))
        rec["ring_extent_m"] = float(np.radians(rec["azimuth_extent_deg"]) * radius)
        rec["height_extent_m"] = float(rec["height_max_m"] - rec["height_min_m"])
        rec["ratio"] = abs(rec["peak_value"]) / limit if limit else None
        digits = "%+.2f" if unit == "deg" else "%+.1f"
        rec["peak"] = f"{digits % rec['peak_value']} ± {digits.replace('+', '') % rec['peak_sigma']}"
        out.append(rec | place_and_size(rec, throat))
    return out


def limit_text(limit: float, unit: str) -> str:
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

    The groups are :func:`pipeline.core.shell.zones.flagged_groups` (a target possibly above counts only where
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
    value, sigma, _ = judged(dev)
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
                  "limit_text": limit_text(limit, unit)}
            zones.append(z)
    zones.sort(key=lambda z: (not z["certain"], -(z["ratio"] or 0.0)))
    for i, z in enumerate(zones, 1):
        z["id"] = f"L{i}"
    return {"zones": zones, "unresolved": unresolved, "undecided": undecided, "available": True}


def deformation_concerns(shape: dict, dev: pd.DataFrame) -> list[dict]:
    """The zones of deformation of ``fit/shape.json`` (``Z1``, ...: the zone numbers of section 5), with their
    place, extent, the ratio of the peak (from the best fit) to the tolerance and their targets (``members``, the
    rows of ``dev`` whose ``zone`` is the zone's number)."""
    tol = float(shape["tolerance_mm"])
    zone_of = dev["zone"].to_numpy(int) if "zone" in dev else np.zeros(len(dev), int)
    out = []
    for z in shape.get("deformation_zones", []):
        rec = dict(z) | {"members": np.flatnonzero(zone_of == int(z["zone"]))}
        base = z.get("height_min_above_base_m")
        throat = None if base is None else base - z["height_min_m"]
        radius = float(hb.radius_at(z["centre_height_m"], float(shape["r"]), float(shape["c"])))
        rec |= {"id": f"Z{z['zone']}", "status": z["kind"], "ratio": abs(z["peak_deviation_mm"]) / tol,
                "peak_value": z["peak_deviation_mm"], "peak_sigma": z["peak_sigma_mm"], "unit": "mm",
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
    labels = shell_zones.group_labels(moved, np.sign(np.nan_to_num(value)), neighbours)
    groups = shell_zones.split_groups(shell_zones.split_at_peaks(labels, value, sigma, neighbours))
    zones = describe_groups(groups, np.nan_to_num(value), np.nan_to_num(sigma), dev, shape, None, "mm")
    points = dev["point"].astype(str).to_numpy()
    for i, z in enumerate(zones, 1):
        peak = z["members"][points[z["members"]] == z["peak_point"]][0]
        z |= {"id": f"M{i}", "status": ("outward" if z["peak_value"] > 0 else "inward") + (
                  " (one target: isolated, check it)" if z["targets"] == 1 else ""), "isolated": z["targets"] == 1,
              "targets_text": str(z["targets"]),
              "limit_text": "–", "rate_mm_per_year": float(rate[peak]),
              "note": f"{rate[peak]:+.1f} mm/year"}
    g = summary["global_test"]
    return {"zones": zones, "previous_epoch": summary["previous_epoch"], "significant": int(moved.sum()),
            "changed_as_a_whole": (not g["congruent"]) and not moved.any(), "congruent": bool(g["congruent"])}
