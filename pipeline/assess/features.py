"""The features of the shell, one row each: what the summary page lists first.

A feature is a zone of deformation of this survey (``Z1``, ...: a departure from the reference surface beyond the
noise, split at separate peaks) or a zone of significant movement that lies in none (``M``: the shell moved
there without a departure beyond the noise).  Per feature: its place and size, its peak as the tolerance is judged
(the deviation from the design where there is one, else from the best fit) with its sigma, and the best fit's
beside it, whether it is beyond the tolerance now, and after a comparison its movement at the peak with its sigma,
the rate with its sigma and what changed:

* ``new``: the earlier survey's deviation at the peak target is within 3 sigma of zero (the sigma of the
  displacement there, which holds both epochs' errors), and the movement is significant;
* ``growing`` / ``receding``: a zone of significant movement overlaps it, of the deviation's sign or against it;
* ``unchanged``: no significant movement at it.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from .statistics import judged

NEW_SIGMA = 3.0  # an earlier deviation within this many sigma of zero: the feature was not there
SCALED = (("meridian", "mm", "along the meridian"), ("ring", "mm", "along the ring"),
          ("slope_change", "deg", "change of the meridian slope"))  # the local criteria at a feature's own size


def at_its_size(gauged: dict | None, k: float) -> dict:
    """A zone of deformation's local imperfection at its own size (``fit/shape.json`` ``local.features``, one
    entry): per criterion the gauge where the value is most clearly above its limit (the largest
    ``(|value| - k sigma) / limit``) when above at one, else the gauge where it comes closest (the largest
    ``(|value| + k sigma) / limit``: possibly above where that exceeds 1), and the worst of the three.

    Returns
    -------
    dict: ``status`` ("above", "possibly above", "within", "not determinable"), and where determinable
    ``criterion``, ``words``, ``unit``, ``gauge_m``, ``value``, ``sigma``, ``limit``; ``criteria`` (each
    criterion's record, the same keys)
    """
    if not gauged:
        return {"status": "not determinable", "criteria": []}
    criteria = []
    for name, unit, words in SCALED:
        block = gauged[name]
        value = np.array([np.nan if v is None else v for v in block[f"value_{unit}"]], float)
        sigma = np.array([np.nan if v is None else v for v in block[f"sigma_{unit}"]], float)
        limit = np.array(block[f"limit_{unit}"], float)
        ok = np.isfinite(value) & np.isfinite(sigma)
        if not ok.any():
            continue
        low = np.where(ok, (np.abs(value) - k * sigma) / limit, -np.inf)  # above where > 1
        high = np.where(ok, (np.abs(value) + k * sigma) / limit, -np.inf)  # possibly above where > 1
        i = int(np.argmax(low)) if low.max() > 1 else int(np.argmax(high))
        status = "above" if low[i] > 1 else "possibly above" if high[i] > 1 else "within"
        criteria.append({"criterion": name, "words": words, "unit": unit, "gauge_m": float(block["gauge_m"][i]),
                         "value": float(value[i]), "sigma": float(sigma[i]), "limit": float(limit[i]),
                         "standard_gauge_m": float(block["gauge_m"][0]), "status": status})
    if not criteria:
        return {"status": "not determinable", "criteria": []}
    order = {"above": 0, "possibly above": 1, "within": 2}
    worst = min(criteria, key=lambda c: (order[c["status"]], -abs(c["value"]) / c["limit"]))
    return worst | {"criteria": criteria}


def _tolerance_state(dev: pd.DataFrame, members: np.ndarray) -> str:
    if dev["exceeds_tolerance"].to_numpy(bool)[members].any():
        return "beyond"
    possibly = dev["possibly_beyond_tolerance"].to_numpy(bool) if "possibly_beyond_tolerance" in dev else None
    return "possibly beyond" if possibly is not None and possibly[members].any() else "within"


def _where(zone: dict) -> dict:
    """A zone's place and size as the summary prints them (:func:`pipeline.assess.zones.place_and_size`)."""
    return {k: zone[k] for k in ("place", "extent", "azimuth_text", "above_base_text", "throat_text",
                                 "extent_m_text")}


def _change(rec: dict, overlap: dict | None, disp: pd.DataFrame, peak: str) -> dict:
    """The movement at the feature's peak target and what changed (module docstring)."""
    if peak not in disp.index:
        return {"change": "not compared (the peak target is not in both surveys)"}
    row = disp.loc[peak]
    out = {"movement_mm": float(row["displacement_normal_mm"]), "sigma_movement_mm": float(row["sigma_displacement_normal_mm"]),
           "rate_mm_per_year": float(row["rate_normal_mm_per_year"]),
           "sigma_rate_mm_per_year": float(row["sigma_rate_normal_mm_per_year"])}
    if overlap is None:
        return out | {"change": "unchanged"}
    earlier = float(row["deviation_previous_mm"])
    if np.isfinite(earlier) and abs(earlier) < NEW_SIGMA * out["sigma_movement_mm"]:
        return out | {"change": "new", "movement_zone": overlap["id"]}
    grows = np.sign(overlap["peak_value"]) == np.sign(rec["peak_value"])
    return out | {"change": "growing" if grows else "receding", "movement_zone": overlap["id"]}


def features(dev: pd.DataFrame, deformation: list[dict], movement: list[dict] | None,
             displacements: pd.DataFrame | None, local: dict | None = None) -> list[dict]:
    """One record per feature (module docstring), the largest judged peak first.

    Parameters
    ----------
    dev : DataFrame, ``fit/deviations.parquet``
    deformation : the zones of deformation (:func:`pipeline.assess.zones.deformation_concerns`, with ``members``)
    movement : the zones of significant movement (:func:`pipeline.assess.zones.movement_zones`), or None
    displacements : DataFrame, ``compare/displacements.parquet``, or None
    local : dict, ``fit/shape.json`` ``local`` (its ``features``: each zone gauged at its own size), or None

    Returns
    -------
    list of dict: ``id``, ``kind``, ``place``, ``extent`` (and their short forms ``azimuth_text``,
    ``above_base_text``, ``throat_text``, ``extent_m_text``), ``targets``, ``peak_point``, ``peak_mm`` and
    ``sigma_peak_mm`` (as judged), ``judged_against``, ``best_fit_peak_mm``, ``tolerance`` ("beyond",
    "possibly beyond", "within"), ``local`` (a zone of deformation's local imperfection at its own size,
    :func:`at_its_size`), and after a comparison ``movement_mm``, ``sigma_movement_mm``,
    ``rate_mm_per_year``, ``sigma_rate_mm_per_year``, ``change``, ``movement_zone``
    """
    value, sigma, against = judged(dev)
    points = dev["point"].astype(str).to_numpy()
    disp = None if displacements is None else displacements.set_index(displacements["point"].astype(str))
    moving = [z for z in (movement or []) if not z["isolated"]]
    covered = set()
    out = []
    gauged = {int(g["zone"]): g for g in (local or {}).get("features", [])}
    k = float((local or {}).get("k", 1.645))
    for zone in deformation:
        members = zone["members"]
        at = members[np.nanargmax(np.abs(np.where(np.isfinite(value[members]), value[members], 0.0)))]
        rec = {"id": zone["id"], "kind": zone["kind"], **_where(zone),
               "targets": int(zone["targets"]), "peak_point": str(points[at]), "peak_mm": float(value[at]),
               "sigma_peak_mm": float(sigma[at]), "judged_against": against,
               "best_fit_peak_mm": float(zone["peak_deviation_mm"]), "peak_value": float(value[at]),
               "tolerance": _tolerance_state(dev, members),
               "local": at_its_size(gauged.get(int(zone["zone"])), k)}
        if disp is not None:
            shared = [(len(np.intersect1d(members, m["members"])), m) for m in moving]
            best = max(shared, key=lambda t: t[0], default=(0, None))
            overlap = best[1] if best[0] else None
            if overlap is not None:
                covered.add(overlap["id"])
            rec |= _change(rec, overlap, disp, rec["peak_point"])
        out.append(rec)
    for zone in moving:
        if zone["id"] in covered:
            continue
        members = zone["members"]
        at = members[points[members] == zone["peak_point"]][0]
        rec = {"id": zone["id"], "kind": f"moved {zone['status']}, no departure beyond the noise",
               **_where(zone), "targets": int(zone["targets"]),
               "peak_point": str(points[at]), "peak_mm": float(value[at]), "sigma_peak_mm": float(sigma[at]),
               "judged_against": against, "best_fit_peak_mm": float(dev["deviation_mm"].to_numpy(float)[at]),
               "peak_value": float(value[at]), "tolerance": _tolerance_state(dev, members)}
        out.append(rec | _change(rec, zone, disp, rec["peak_point"]))
    return sorted(out, key=lambda r: -abs(r["peak_mm"]) if np.isfinite(r["peak_mm"]) else 0.0)
