"""What this survey cannot decide, one sentence each (the report's last list of its conclusions), and the
adjustments that did not converge.
"""

from __future__ import annotations

from .rules import count_of
from .zones import LOCAL_QUANTITIES, limit_text

def _level_text(rec: dict) -> str:
    """A detection level (:func:`pipeline.assess.statistics.detection_levels`) and what it means for its limit."""
    fmt = "%.2f" if rec["unit"] == "deg" else "%.0f"
    value = lambda v: f"{fmt % v} {rec['unit']}"  # noqa: E731
    return (f"resolved to ±{value(rec['level'])} at a target (the detection level): a value is shown within the "
            f"{value(rec['limit'])} limit below {value(rec['within_below'])} and beyond it only from "
            f"{value(rec['beyond_from'])}")


def _local_limits(block: dict | None, local: dict, n_targets: int, detection: dict) -> list[str]:
    """The sentences on the local limits the survey does not resolve and the targets without a local value."""
    if not local["available"]:
        return ["The local imperfections are not in this build (fit/local.parquet is missing): run the fit stage "
                "again; the local limits are not judged."]
    out = []
    for name, count in local["undecided"].items():
        words = LOCAL_QUANTITIES[name][2]
        level = f" is {_level_text(detection[name])}" if name in detection else ""
        out.append(f"The local imperfection {words}{level}; {count_of(count, 'target')} between, in no zone, with "
                   "values within 3 sigma of zero, are not findings (a single value in that band is the noise's as "
                   "often as the shell's); only a more precise survey can decide them.")
    for name, count in local["unresolved"].items():
        unit, limit_key, words, _ = LOCAL_QUANTITIES[name]
        n = block["counts"][name]
        out.append(f"The local limit {words} ({limit_text(block[limit_key], unit)}) is not resolved: "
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
    out = [f"Not every adjustment converged ({count_of(len(convergence_lines), 'sentence')} on the summary page): the "
           "results, and so these conclusions, are not final."] if convergence_lines else []
    tol, k = tolerance["limit"], tolerance["k"]
    if not stats.get("accuracy_met", True):
        out.append(f"The {stats['sigma_judged_of']}' RMS sigma, {stats['sigma_judged_rms_mm']:.1f} mm, is above the "
                   "accuracy goal "
                   f"of 20 % of the tolerance ({stats['accuracy_goal_mm']:.1f} mm; survey practice after "
                   f"DIN 18710): a target within ±{k:.2f} sigma of the {tol:.0f} mm tolerance is shown neither within "
                   f"nor beyond it; {tolerance['possibly']} targets are so (possibly beyond).")
    detection = {rec["criterion"]: rec for rec in stats.get("detection", [])}
    if tolerance["resolved"] and tolerance["undecided"]:
        n = tolerance["undecided"]
        level = f"The deviation is {_level_text(detection['tolerance'])}. " if "tolerance" in detection else ""
        out.append(f"{level}Between, in no zone: {count_of(n, 'target')}, alone (isolated: listed above, to be "
                   "checked), in a group whose mean is within 3 sigma with the errors its targets share (a pattern of "
                   "the network's errors), or with a deviation within 3 sigma of zero; the others are not findings "
                   "(fit/shape.json tolerance_groups_not_zones).")
    if not tolerance["resolved"]:
        out.append(f"The tolerance is not resolved: {k:.2f} times the median deviation sigma "
                   f"({tolerance['sigma_median']:.1f} mm) exceeds it; the {tolerance['possibly']} targets possibly "
                   "beyond are not listed as zones, and the survey cannot check the tolerance.")
    out += _local_limits(shape.get("local"), local, int(shape.get("points", 0)) or int(stats.get("targets", 0)),
                         detection)
    excluded = len(shape.get("points_excluded", []))
    if excluded:
        beyond = tolerance["excluded_beyond"]
        of_them = f", {beyond} of them beyond the tolerance" if beyond else ""
        out.append(f"{count_of(excluded, 'target')} excluded from the fit as isolated (off the shell; see the fitted shape) "
                   f"{'is' if excluded == 1 else 'are'} in no zone{of_them}: "
                   "a platform, a surviving blunder, or a defect narrower than the target spacing, which one target "
                   "cannot tell apart; to be looked at.")
    if not_determinable:
        out.append(f"{count_of(not_determinable, 'target')} not determinable (no coordinates; listed with the adjustment quality): the shell "
                   "is not judged there.")
    changes = stats.get("changes")
    if movement is not None and changes:
        out += [f"The datum of the comparison may not be stable: {w}." for w in changes["datum_check"]["warnings"]]
        out.append("A movement smaller than the minimal detectable displacement (median "
                   f"{changes['mdd_median_mm']:.0f} mm at {100 * changes['power']:.0f} % power) may be present "
                   "without being found; a rigid shift or tilt of the whole tower and a uniform change of its scale "
                   "cannot be seen (the datum of the comparison is the targets themselves; docs/compare.md).")
    return out


def convergence(triangulate: dict, calibrate: dict, shape: dict) -> dict[str, list[str]]:
    """One sentence per adjustment that stopped at its iteration limit without converging.

    Reads ``converged`` (absent: converged, as in builds before it was published) and ``last_correction_m`` of
    the triangulate and calibrate summaries, ``converged`` and ``last_step`` of the shape (``fit/shape.json``).
    Returns the sentences of the block adjustments (``adjustment``), of the shape fit (``shape``) and all of them
    (``all``, for the summary page).
    """
    adjustment = []
    for name, summary in (("triangulate", triangulate), ("calibrate", calibrate)):
        if not summary.get("converged", True):
            last = summary.get("last_correction_m")
            detail = f" (last largest point correction {last:.3g} m)" if last is not None else ""
            adjustment.append(f"The {name} adjustment stopped at its iteration limit without converging{detail}: "
                              f"its results are not final.")
    fit = []
    if not shape.get("converged", True):
        last = shape.get("last_step")
        detail = f" (last step {last:.3g})" if last is not None else ""
        fit.append(f"The shape fit (Gauss-Helmert adjustment of the hyperboloid) stopped at its iteration limit "
                   f"without converging{detail}: its results are not final.")
    return {"adjustment": adjustment, "shape": fit, "all": adjustment + fit}
