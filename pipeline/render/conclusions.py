"""The report's conclusions section (DOMAIN.md item 13) as the template prints it, from ``assess/findings.json``:
the recommendation, the four lists of zones of concern with their introductions, each cut at
:data:`pipeline.render.large.ITEMS_LISTED` rows, and what the survey cannot decide.  Every judgement is the assess
stage's (:mod:`pipeline.assess`); nothing here decides anything.
"""

from __future__ import annotations

from . import large

FILES = {"tolerance": "targets.csv (beyond_tolerance, possibly_beyond_tolerance: the targets of every zone)",
         "local": "fit/local.parquet (meridian_, ring_, slope_change_above_limit and _possibly_above_limit)",
         "deformation": "fit/shape.json (deformation_zones; each target's zone in fit/deviations.parquet)",
         "movement": "compare/displacements.parquet (significant true)"}


def _category(key: str, title: str, intro: str, zones: list[dict], empty: str) -> dict:
    """One list of zones of concern, cut at :data:`pipeline.render.large.ITEMS_LISTED` rows."""
    cap = large.capped([{k: v for k, v in z.items() if k != "points"} for z in zones])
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


def _categories(shape: dict, findings: dict, sec: dict) -> list[dict]:
    """The four lists of zones of concern with their introductions (the template prints them in turn)."""
    tolerance, local, movement, zones = (findings[k] for k in ("tolerance", "local", "movement", "zones"))
    tol, k, against = tolerance["limit"], tolerance["k"], shape.get("tolerance_against", "design")
    out = [_category("tolerance", "Beyond or possibly beyond the tolerance",
                     f"Beyond the {tol:.0f} mm tolerance against the {against} (|deviation| − {k:.3f} sigma above "
                     f"it) or possibly beyond (the tolerance within ±{k:.3f} sigma, the deviation beyond 3 sigma), in "
                     "zones of neighbouring targets of one sign (each among the other's 8 nearest on the shell) judged "
                     "with the errors they share: a zone of targets only possibly beyond has two or more and a mean "
                     "beyond 3 of its sigma (a target alone is isolated: to be checked); Z: the zone of deformation it "
                     "lies in." + _isolated_text(shape),
                     zones["tolerance"], f"No zone beyond the {tol:.0f} mm tolerance, nor possibly beyond it."),
           _category("local", "Local imperfections above or possibly above their limit",
                     f"Above the local limit or possibly above (section {sec['local']}; the value beyond 3 sigma), in zones as "
                     "above, per gauge.",
                     zones["local"], "No local imperfection above its limit, nor possibly above with a value beyond "
                     "3 sigma (see below)." if local["available"] else "Not computed in this build."),
           _category("deformation", "Zones of deformation",
                     f"The zones of section {sec['shape']} (neighbouring targets beyond 2 sigma from the best fit less its global "
                     "form, 3 or more of them beyond 3 sigma, their mean beyond 3 of its sigma with the errors they "
                     "share): departures beyond the noise, left out of the reference surface, acted on only where a "
                     "limit is exceeded (above); peak / limit against the tolerance.",
                     zones["deformation"], "No zone of deformation.")]
    if movement is not None:
        whole = " The shell changed significantly as a whole (global test), but at no single target." \
            if movement["changed_as_a_whole"] else ""
        out.append(_category("movement", f"Significant movement since {movement['previous_epoch']}",
                             f"Moved significantly since {movement['previous_epoch']} (the per-target test of section "
                             f"{sec.get('changes', '')}), in zones as above; peak: the displacement along the normal (mm), with its rate.",
                             zones["movement"],
                             "No target moved significantly." + whole))
    return out


def section(findings: dict, shape: dict, sec: dict) -> dict:
    """What the conclusions section prints: ``recommendation``, ``intervals``, ``rules``, ``limits`` (what the
    survey cannot decide) and ``in_no_zone`` of ``findings``, and ``categories`` (the lists of zones of concern,
    capped, with their introductions), ``isolated`` (the isolated targets to check, named, for the summary page);
    ``shape`` is ``fit/shape.json`` (the tolerance's reference, the isolated
    targets), ``sec`` the report's section numbers (:func:`pipeline.render.document.section_numbers`)."""
    return {"recommendation": findings["recommendation"], "intervals": findings["intervals"],
            "rules": findings["rules"], "limits": findings["cannot_decide"], "in_no_zone": findings["in_no_zone"],
            "findings": findings["counts"], "categories": _categories(shape, findings, sec),
            "isolated": _isolated_text(shape).strip()}
