"""Large surveys: the threshold above which the report lists only the targets that matter and the figures
draw the targets as a field, and the caps of every per-item list of the PDF.

At or below :data:`LARGE_SURVEY_TARGETS` targets the report has the full per-target table (Appendix A) and
the figures draw every target as a mark.  Above it (a digital survey of some 100 000 targets) Appendix A
lists only the targets that matter (:func:`targets_that_matter`: beyond or possibly beyond tolerance,
moved significantly, excluded from the fit; the targets not determinable are listed with the adjustment
quality, Appendix C), at most :data:`TARGETS_LISTED` of them, most important first, and says that the full table is
``targets.csv``; the figures draw the field, a gridded density or binned profiles instead of one mark per
target, and keep the targets that matter as marks.  Every other per-item list of the PDF (rejected
observations, targets not determinable, zones of deformation, targets excluded, significant movements)
shows at most :data:`ITEMS_LISTED` rows, whatever the size of the survey, and ends with a line "and K
more, all in <file>" when it is cut (:func:`capped`).

The constants are read when a report is made (``large.LARGE_SURVEY_TARGETS``), so that a test can lower
them.  ``docs/report.md`` gives the reasons for the numbers.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

LARGE_SURVEY_TARGETS = 2000  # above: the targets that matter in the PDF, all of them in targets.csv
TARGETS_LISTED = 400  # rows of the targets that matter in Appendix A, at most (about 7 pages)
ITEMS_LISTED = 40  # rows of every other per-item list of the PDF, at most
NAMES_LISTED = 10  # target names in a sentence (the summary page), at most


def is_large(n_targets: int) -> bool:
    """Whether a survey of ``n_targets`` targets gets the large-survey report and figures."""
    return int(n_targets) > LARGE_SURVEY_TARGETS


def capped(items, limit: int | None = None) -> dict:
    """The first ``limit`` (default :data:`ITEMS_LISTED`) of ``items`` (a list, most important first).

    Returns
    -------
    dict with ``rows`` (the items listed), ``total`` (how many there are) and ``more`` (how many are
    not listed)
    """
    items = list(items)
    limit = ITEMS_LISTED if limit is None else int(limit)
    return {"rows": items[:limit], "total": len(items), "more": max(len(items) - limit, 0)}


# why a target matters, in the order of importance (the reasons' codes are the appendix's flags)
REASONS = {"beyond_tolerance": "beyond tolerance", "possibly_beyond_tolerance": "possibly beyond tolerance",
           "moved": "moved significantly", "excluded_from_fit": "excluded from the fit"}


def targets_that_matter(table: pd.DataFrame, moved: pd.DataFrame | None = None) -> pd.DataFrame:
    """The targets of the per-target table that matter, most important first.

    A target matters when it is beyond tolerance, possibly beyond tolerance, moved significantly since
    the previous epoch, or was excluded from the fit.  Order: by the first of these that holds (in that
    order), then within beyond and possibly beyond tolerance by the size of the deviation the tolerance
    is checked against (from the design where there is one, else from the best fit), within moved by
    the size of the displacement along the normal, within excluded by the exclusion statistic.

    Parameters
    ----------
    table : DataFrame, :func:`pipeline.render.document.targets_table` (one row per target)
    moved : DataFrame ``point``, ``displacement_normal_mm`` of the targets that moved significantly
        (compare/displacements.parquet), or None without a comparison

    Returns
    -------
    DataFrame: the rows of ``table`` that matter, with ``moved`` (bool), ``displacement_normal_mm``
    (NaN where not moved) and ``reason`` (the first reason, :data:`REASONS`)
    """
    t = table.copy()
    disp = pd.Series(np.nan, index=t.index)
    if moved is not None and len(moved):
        by_point = moved.set_index(moved["point"].astype(str))["displacement_normal_mm"].astype(float)
        disp = t["point"].astype(str).map(by_point).astype(float)
    t["moved"] = disp.notna().to_numpy()
    t["displacement_normal_mm"] = disp.to_numpy()
    flags = np.column_stack([t[name].to_numpy(bool) for name in REASONS])
    matters = flags.any(axis=1)
    first = np.where(matters, np.argmax(flags, axis=1), len(REASONS))
    design = t["design_deviation_mm"].astype(float).to_numpy()
    against = np.abs(np.where(np.isfinite(design), design, t["deviation_mm"].to_numpy(float)))
    size = np.select([first <= 1, first == 2, first == 3],
                     [against, np.abs(disp.to_numpy()),
                      (t["exclusion_statistic"].to_numpy(float) if "exclusion_statistic" in t else 0.0)], 0.0)
    t["reason"] = [list(REASONS.values())[k] if k < len(REASONS) else "" for k in first]
    order = np.lexsort((-np.nan_to_num(size, nan=-np.inf), first))
    order = order[matters[order]]
    return t.iloc[order].reset_index(drop=True)
