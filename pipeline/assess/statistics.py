"""Every number the report prints about the deviations, the adjustment and the comparison (``statistics`` of
``assess/findings.json``), with the one-line verdict against the tolerance."""

from __future__ import annotations

import numpy as np
import pandas as pd

from ..core.shell.frame import TOWER_COMPONENTS

MOVEMENTS_LISTED = 40  # the largest significant movements listed (all in compare/displacements.parquet)
THROAT_ZONE_M = 10.0  # the throat zone of the statistics: within this height of the throat
SECTOR_DEG = 45.0  # the sectors of the statistics, centred on azimuth 0, 45, ...


def judged(dev: pd.DataFrame) -> tuple[np.ndarray, np.ndarray, str]:
    """The deviation the tolerance applies to, its sigma, and what it is from: from the design where the table has
    one (``design_deviation_mm``, ``sigma_design_deviation_mm``: the scale and datum in it), else from the best
    fit. ``dev``: a fit's deviations, or any rows of them."""
    design = dev["design_deviation_mm"].astype(float).to_numpy()
    if np.isfinite(design).any():
        sigma = (dev["sigma_design_deviation_mm"].astype(float).to_numpy() if "sigma_design_deviation_mm" in dev
                 else dev["sigma_deviation_mm"].to_numpy(float))
        return design, sigma, "design"
    return dev["deviation_mm"].to_numpy(float), dev["sigma_deviation_mm"].to_numpy(float), "best fit"


def summary_stats(dev: pd.DataFrame, shape: dict, cal: dict) -> dict:
    """The summary numbers, from the stage outputs (the report prints these and nothing else).

    Parameters
    ----------
    dev : DataFrame, ``fit/deviations.parquet``: one row per target, deviations in mm, heights in m
    shape : dict, ``fit/shape.json`` (``tolerance_mm``, ``tolerance_source``, ``tolerance_against``)
    cal : dict, ``calibrate/summary.json``
    """
    used = dev[~dev["excluded"]]
    d = used["deviation_mm"].to_numpy()
    design = dev["design_deviation_mm"].astype(float)
    value, value_sigma, against = judged(dev)  # what the tolerance applies to
    has_design = against == "design"
    excluded = dev["excluded"].to_numpy(bool)
    i_out = int(np.argmax(np.where(excluded | ~np.isfinite(value), -np.inf, value)))
    i_in = int(np.argmin(np.where(excluded | ~np.isfinite(value), np.inf, value)))
    b_out = int(np.argmax(dev["deviation_mm"].where(~dev["excluded"], -np.inf)))
    b_in = int(np.argmin(dev["deviation_mm"].where(~dev["excluded"], np.inf)))
    beyond = int(dev["exceeds_tolerance"].sum())
    possibly = int(dev["possibly_beyond_tolerance"].sum()) if "possibly_beyond_tolerance" in dev else 0
    tol = float(shape["tolerance_mm"])
    sigma_rms = float(np.sqrt(np.mean(used["sigma_deviation_mm"] ** 2)))
    # the accuracy goal concerns the deviation the tolerance is judged against: from the design where there is one
    sigma_judged = float(np.sqrt(np.nanmean(value_sigma[~excluded] ** 2)))
    accuracy_goal = 0.2 * tol
    stats = {
        "largest_outward": _target(dev.iloc[i_out], has_design), "largest_inward": _target(dev.iloc[i_in], has_design),
        "largest_from_best_fit": {"outward": _target(dev.iloc[b_out], False), "inward": _target(dev.iloc[b_in], False)},
        "rms_deviation_mm": float(np.sqrt(np.mean(d ** 2))), "sigma_deviation_rms_mm": sigma_rms,
        "mean_deviation_mm": float(d.mean()), "sd_deviation_mm": float(d.std(ddof=1)),
        "percentiles_mm": {str(q): float(np.percentile(d, q)) for q in (1, 5, 25, 50, 75, 95, 99)},
        "design_rms_mm": float(np.sqrt(np.nanmean(design ** 2))) if has_design else None,
        "design_max_mm": float(design.abs().max()) if has_design else None,
        "targets": int(len(dev)), "targets_used": int(len(used)), "beyond_tolerance": beyond,
        "beyond_tolerance_share": beyond / len(dev), "possibly_beyond_tolerance": possibly,
        "tolerance_confidence": shape.get("tolerance_confidence"), "tolerance_k": shape.get("tolerance_k"),
        "tolerance_mm": tol, "tolerance_source": shape["tolerance_source"],
        "tolerance_against": shape["tolerance_against"],
        "verdict": _verdict(beyond, possibly, len(dev), tol, has_design, shape.get("tolerance_confidence")),
        "sigma_judged_rms_mm": sigma_judged, "sigma_judged_of": "design deviations" if has_design else "deviations",
        "accuracy_goal_mm": accuracy_goal, "accuracy_met": sigma_judged <= accuracy_goal,
        "sigma0": cal["sigma0"], "iterations": cal["iterations"], "rms_residual_um": cal["rms_residual_um"],
        "redundancy": cal["redundancy"], "observations": cal["observations"],
        "observations_rejected": cal["observations_rejected"], "points": cal["points"], "stations": cal["stations"],
        "point_sigma_mean_mm": cal["point_sigma_mean_mm"], "point_sigma_max_mm": cal["point_sigma_max_mm"],
    }
    stats["detection"] = detection_levels(dev, shape)
    stats["by_zone"] = by_zone(used["height_m"].to_numpy(), d)
    stats["by_sector"] = by_sector(dev)
    return stats


def detection_levels(dev: pd.DataFrame, shape: dict) -> list[dict]:
    """What this survey can resolve, one record per criterion: its detection level at one target, ``k`` times the
    median sigma of the value judged (``k`` of the tolerance's confidence, 1.645 at 95 %), and what follows for a
    limit: a target's value is shown within it below ``limit - level`` and beyond (above) it only from
    ``limit + level``; ``undecided`` targets lie between (the "possibly" flags, which the report does not list:
    a value at one target in that band is not a finding, only a zone is).

    Returns
    -------
    list of dict: ``criterion`` ("tolerance", "meridian", "ring", "slope_change"), ``words``, ``unit``, ``limit``,
    ``level``, ``within_below``, ``beyond_from``, ``undecided``, ``resolves`` (``level < limit``)
    """
    k = float(shape.get("tolerance_k") or 1.645)
    value, sigma, against = judged(dev)
    on = ~dev["excluded"].to_numpy(bool) & np.isfinite(sigma)
    tol = float(shape["tolerance_mm"])
    out = [{"criterion": "tolerance", "words": f"deviation from the {against}", "unit": "mm", "limit": tol,
            "level": k * float(np.median(sigma[on])) if on.any() else float("nan"),
            "undecided": int(dev["possibly_beyond_tolerance"].sum()) if "possibly_beyond_tolerance" in dev else 0}]
    local = shape.get("local") or {}
    for name, words, unit, limit_key in (("meridian", "local imperfection along the meridian gauge", "mm",
                                          "limit_meridian_mm"),
                                         ("ring", "local imperfection along the ring template", "mm", "limit_ring_mm"),
                                         ("slope_change", "change of the meridian slope", "deg",
                                          "slope_change_limit_deg")):
        counts = local.get("counts", {}).get(name)
        if not counts or counts.get("sigma_median") is None:
            continue
        out.append({"criterion": name, "words": words, "unit": unit, "limit": float(local[limit_key]),
                    "level": float(local.get("k", k)) * float(counts["sigma_median"]),
                    "undecided": int(counts["possibly_above_limit"])})
    for rec in out:
        rec |= {"within_below": max(rec["limit"] - rec["level"], 0.0), "beyond_from": rec["limit"] + rec["level"],
                "resolves": bool(rec["level"] < rec["limit"])}
    return out


def _target(row: pd.Series, from_design: bool) -> dict:
    """Where a target is and its deviation (mm) with its sigma: from the design (``from_design``, what the
    tolerance applies to) or from the best fit; the best fit's value beside it either way."""
    design = from_design and not pd.isna(row["design_deviation_mm"])
    value = row["design_deviation_mm"] if design else row["deviation_mm"]
    sigma = row["sigma_design_deviation_mm"] if design and "sigma_design_deviation_mm" in row else row["sigma_deviation_mm"]
    return {"point": str(row["point"]), "deviation_mm": float(value), "sigma_mm": float(sigma),
            "against": "design" if design else "best fit", "best_fit_mm": float(row["deviation_mm"]),
            "azimuth_deg": float(row["azimuth_deg"]), "height_m": float(row["height_m"]),
            "height_above_base_m": None if pd.isna(row["height_above_base_m"]) else float(row["height_above_base_m"])}


def _verdict(beyond: int, possibly: int, targets: int, tol: float, has_design: bool, confidence) -> str:
    """The summary's one-line verdict against the tolerance ``tol`` (mm), beyond at the ``confidence``."""
    against = "design" if has_design else "best-fit surface"
    at = f" at {100 * confidence:.0f} % confidence" if confidence else ""
    maybe = f"; {possibly} within the detection level of it (neither shown within nor beyond)" if possibly else ""
    if beyond == 0 and possibly == 0:
        return f"within tolerance: every target is within {tol:.0f} mm of the {against}{at}"
    if beyond == 0:
        return (f"no target shown beyond the {tol:.0f} mm tolerance{at}; {possibly} of {targets} within the "
                f"detection level of it (neither shown within nor beyond): the features and isolated targets among "
                f"them are listed, the others are not findings")
    return (f"{beyond} of {targets} targets ({100.0 * beyond / targets:.1f} %) are beyond the {tol:.0f} mm "
            f"tolerance{at}{maybe}: see the maps")


def by_zone(z: np.ndarray, d: np.ndarray) -> dict:
    """Deviations by zone: below, within and above :data:`THROAT_ZONE_M` of the throat.

    Parameters
    ----------
    z : (n,) ndarray, m, heights from the throat of the targets used
    d : (n,) ndarray, mm, their deviations
    """
    zones = {"lower shell": z < -THROAT_ZONE_M, "throat zone": np.abs(z) <= THROAT_ZONE_M, "upper shell": z > THROAT_ZONE_M}
    out = {}
    for name, m in zones.items():
        if m.any():
            out[name] = {"targets": int(m.sum()), "rms_mm": float(np.sqrt(np.mean(d[m] ** 2))),
                         "min_mm": float(d[m].min()), "max_mm": float(d[m].max())}
    return out


def by_sector(dev: pd.DataFrame) -> list[dict]:
    """Deviations in eight sectors of 45 deg centred on azimuth 0, 45, ... (excluded targets left out)."""
    sector = np.round(dev["azimuth_deg"].to_numpy() / SECTOR_DEG).astype(int) % 8
    out = []
    for k in range(8):
        m = (sector == k) & ~dev["excluded"].to_numpy()
        if m.any():
            dk = dev["deviation_mm"].to_numpy()[m]
            out.append({"centre_deg": 45 * k, "targets": int(m.sum()),
                        "rms_mm": float(np.sqrt(np.mean(dk ** 2))), "min_mm": float(dk.min()),
                        "max_mm": float(dk.max()),
                        "beyond_tolerance": int(dev["exceeds_tolerance"].to_numpy()[m].sum())})
    return out




def change_stats(displacements: pd.DataFrame, summary: dict, history: pd.DataFrame | None = None) -> dict:
    """What the report prints about the comparison with the previous epoch (compare/summary.json and
    compare/displacements.parquet): the verdict line, the tests, the largest movements; with a history of
    three or more epochs (compare/history.parquet), the largest movers' movement at every epoch and their
    mean rate."""
    d = displacements
    sig = d[d["significant"]].assign(size=lambda t: t["displacement_normal_mm"].abs())
    sig = sig.sort_values("size", ascending=False)
    g = summary["global_test"]
    above_base = "height_above_base_m" in d and bool(d["height_above_base_m"].notna().any())
    rows = [{"point": str(r.point), "displacement_mm": float(r.displacement_normal_mm),
             "sigma_mm": float(r.sigma_displacement_normal_mm), "azimuth_deg": float(r.azimuth_deg),
             "height_m": float(r.height_m), "rate_mm_per_year": float(r.rate_normal_mm_per_year),
             "height_label_m": float(r.height_above_base_m if above_base else r.height_m),
             "statistic": float(r.test_statistic), "mdd_mm": float(r.mdd_mm),
             "sigma_rate_mm_per_year": float(r.sigma_rate_normal_mm_per_year),
             **{f"{c}_mm": float(getattr(r, f"displacement_{c}_mm")) for c in TOWER_COMPONENTS},
             **{f"sigma_{c}_mm": float(getattr(r, f"sigma_displacement_{c}_mm")) for c in TOWER_COMPONENTS}}
            for r in sig.head(MOVEMENTS_LISTED).itertuples()]  # all in compare/displacements.parquet
    z = (d["displacement_normal_mm"] / d["sigma_displacement_normal_mm"]).to_numpy(float)
    rates = d["rate_normal_mm_per_year"].abs()
    fastest = None
    if rates.notna().any():
        f = d.loc[rates.idxmax()]
        fastest = {"point": str(f["point"]), "rate_mm_per_year": float(f["rate_normal_mm_per_year"]),
                   "sigma_rate_mm_per_year": float(f["sigma_rate_normal_mm_per_year"]),
                   "significant": bool(f["significant"])}
    return {
        "previous_epoch": summary["previous_epoch"], "epoch": summary["epoch"], "years": summary["years"],
        "n_compared": summary["n_compared"], "n_significant": summary["n_significant"],
        "datum_points": summary["datum_points"], "global_test": g,
        "verdict": _change_verdict(summary, rows, above_base),
        "largest": rows[0] if rows else None, "significant": rows, "listed": len(rows),
        # the fastest movement along the normal of every compared target, significant or not (the dashboard's)
        "fastest": fastest,
        "heights_above_base": above_base,
        "sigma_median_mm": float(d["sigma_displacement_normal_mm"].median()),
        "mdd_median_mm": float(d["mdd_mm"].median()),
        "normalised_rms": float(np.sqrt(np.mean(z[d["datum"].to_numpy(bool)] ** 2))) if "datum" in d else None,
        "alpha0": summary["alpha0"], "power": summary["power"], "covariances": summary.get("covariances", ""),
        "tilt_change": summary["tilt_change"],
        "targets_new": summary["targets_new"], "targets_lost": summary["targets_lost"],
        "side_by_side": summary["side_by_side"], "previous_inputs": summary["previous_inputs"],
        "datum_check": summary["datum_check"],
        "datum": summary.get("datum", ""),
        "history": _history_rows(history) if history is not None and history["epoch"].nunique() >= 3 else None,
    }


HISTORY_LISTED = 6  # the largest movers of the history table (as drawn: render.changes.HISTORY_TARGETS)


def _history_rows(history: pd.DataFrame) -> dict:
    """The epochs, and per largest mover its movement (mm, sigma) at each epoch and its mean rate (mm/year)."""
    epochs = sorted(history["epoch"].unique())
    last = history[history["epoch"] == epochs[-1]]
    top = last.assign(size=last["displacement_normal_mm"].abs()).nlargest(HISTORY_LISTED, "size")
    rows = []
    for r in top.itertuples():
        mine = history[history["point"] == r.point].set_index("epoch")
        rows.append({"point": str(r.point), "movement": [
            None if e not in mine.index else [float(mine.loc[e, "displacement_normal_mm"]), float(mine.loc[e, "sigma_mm"])]
            for e in epochs], "rate_mm_per_year": float(r.displacement_normal_mm / r.years) if r.years > 0 else None})
    return {"epochs": epochs, "rows": rows}


def _change_verdict(summary: dict, rows: list[dict], above_base: bool) -> str:
    """One line: no significant change, or significant movement at N targets with the largest."""
    g = summary["global_test"]
    since = f"since {summary['previous_epoch']}"
    test = (f"the global congruence test, {g['statistic']:.2f} against its limit {g['critical_value']:.2f} at alpha "
            f"{g['alpha']:g}")
    if not rows:
        return (f"the shell has not changed {since} beyond what the two surveys' noise explains ({test}); no target "
                "moved significantly" if g["congruent"] else
                f"the shell has changed {since} beyond what the two surveys' noise explains ({test}), but at no "
                "single target significantly")
    top = rows[0]
    changed = ("the shell has changed" if not g["congruent"] else
               "the shell as a whole is within the noise, but some targets moved")
    return (f"{changed} {since} ({test}): significant movement at {summary['n_significant']} of "
            f"{summary['n_compared']} targets; largest {top['displacement_mm']:+.0f} ± {top['sigma_mm']:.0f} mm "
            f"along the normal at {top['point']} (azimuth {top['azimuth_deg']:.0f} deg, {top['height_label_m']:.1f} m "
            f"{'above the base' if above_base else 'from the throat'})")
