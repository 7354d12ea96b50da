"""The decision rules (docs/report.md, "Conclusions"): :func:`recommend`, a pure function of the counts of
zones of concern and the survey intervals (``[conclusions]`` of project.toml), with the date of the next survey.
"""

from __future__ import annotations

import calendar
import datetime as dt

DELIVERABLES = ("imperfection.inp and nodes.csv at the FE model's nodes (make imperfections NODES=fe_nodes.csv, "
                "a CSV of node, X, Y, Z in the tower frame), profiles.dxf, deviation_surface.vtu, deviation_grid.csv "
                "and targets.csv beside this report")
INTERVAL_CHOICE = ("a project default, not taken from a standard: to be set with the owner ([conclusions] "
                   "survey_interval_years, survey_interval_concern_years, interval_source)")


def count_of(n: int, word: str) -> str:
    """``"1 zone"``, ``"3 zones"``."""
    return f"{n} {word}{'' if n == 1 else 's'}"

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
    above, sized = findings["local_above"], findings.get("features_above", 0)
    fe = [count_of(findings["beyond"], "zone") + " beyond the tolerance" if findings["beyond"] else "",
          f"{count_of(above, 'local imperfection')} above {'its' if above == 1 else 'their'} limit" if above else "",
          f"{count_of(sized, 'feature')} above a local limit at {'its' if sized == 1 else 'their'} own size"
          if sized else ""]
    fe = ", ".join(s for s in fe if s)
    possibly = findings["possibly"] + findings["local_possibly"] + findings.get("features_possibly", 0)
    moved = findings["moved"] or findings["changed_as_a_whole"]
    if fe:
        return (f"Zones of concern: {fe}. The settings imply an FE re-check of the shell with the measured "
                f"imperfection field; next survey by {date}.")
    isolated, moved_alone = findings.get("isolated", 0), findings.get("moved_isolated", 0)
    if possibly or isolated or moved_alone:
        what = [f"{count_of(possibly, 'zone')} possibly beyond (the limit within their uncertainty)" if possibly else "",
                f"{count_of(isolated, 'isolated target')} possibly beyond the tolerance (one target alone is no "
                "zone: check it)" if isolated else "",
                f"{count_of(moved_alone, 'isolated target')} moved alone (check it)" if moved_alone else ""]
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
        resolved), ``local_above``, ``local_possibly``, ``features_above`` and ``features_possibly`` (zones of
        deformation above, possibly above a local limit at their own size), ``isolated`` (targets possibly beyond alone), ``moved``
        (zones of significant movement of two or more targets), ``moved_isolated`` (targets that moved alone),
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
    fe = findings["beyond"] + findings["local_above"] + findings.get("features_above", 0) > 0
    possibly = findings["possibly"] + findings["local_possibly"] + findings.get("features_possibly", 0)
    closer = (possibly + findings.get("isolated", 0) + findings.get("moved_isolated", 0)) > 0
    moved = findings["moved"] > 0 or bool(findings["changed_as_a_whole"])
    concern = fe or closer or moved
    years = float(intervals["concern_years"] if concern else intervals["regular_years"])
    date = next_survey_date(epoch, years)
    actions = []
    if fe:
        actions.append("An FE re-check of the shell with the measured imperfection field (the zones beyond a limit "
                       f"above, in their place and size). Deliverables: {DELIVERABLES}.")
    if possibly:
        actions.append("A closer survey of the zones only possibly beyond a limit, more precise than this one (a "
                       "deviation sigma well below the margin to the limit), before a decision on them.")
    if findings.get("isolated", 0):
        actions.append(f"A check of the {count_of(findings['isolated'], 'isolated target')} possibly beyond the "
                       "tolerance: their image measurements and their place on the shell (one target alone may be a "
                       "faulty target or a feature smaller than the target spacing).")
    if findings.get("moved_isolated", 0):
        actions.append(f"A check of the {count_of(findings['moved_isolated'], 'target')} that moved significantly "
                       "alone, none of its neighbours with it: its marking (a replaced or damaged target moves alone) "
                       "and its image measurements, before it is read as a movement of the shell.")
    if moved:
        what = (f"{count_of(findings['moved'], 'zone')} of significant movement" if findings["moved"] else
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
         "only possibly beyond (the limit within the value ± k sigma), or one target alone possibly beyond or moved: "
         "a closer survey, or a check of that target, before a decision",
         "significant movement of a zone since the previous epoch: the next survey sooner",
         "any of these is a concern: the next survey after survey_interval_concern_years, else after "
         "survey_interval_years")
