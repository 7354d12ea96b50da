"""Off-screen PyVista plotters and their screenshots.

Every figure gets its own :func:`plotter` with its own theme (:func:`theme`): nothing here changes
``pyvista.global_theme``, so no setting leaks between figures, tests or other callers.
"""

from __future__ import annotations

import numpy as np
import pyvista as pv

from .png import write_png

WIDTH = 1600  # px, figure width
CONTOUR_MM = 10.0  # contour interval of the maps, and the step of their colour limits
CHART_LABEL_PX = 30  # font sizes of the charts' titles and axis labels (px of WIDTH) ...
CHART_TICK_PX = 26  # ... and of their tick labels and legends: 7 pt is about 24 px at 170 mm


def theme() -> pv.themes.Theme:
    """A fresh copy of PyVista's document theme (white background) with the report's font."""
    t = pv.themes.DocumentTheme()
    t.font.family = "arial"
    return t


def plotter(shape=(1, 1), size=(WIDTH, 900)) -> pv.Plotter:
    """An off-screen plotter of ``shape`` (rows, columns) subplots and ``size`` (width, height) px."""
    return pv.Plotter(off_screen=True, shape=shape, window_size=size, border=False, theme=theme())


def save(p: pv.Plotter, path, margin: int = 12) -> np.ndarray:
    """Screenshot, closed, cropped to what is drawn (plus ``margin`` px) and written to ``path`` as PNG.

    Returns
    -------
    img : (h, w, 3) uint8 ndarray, the image written
    """
    img = p.screenshot(return_img=True)
    p.close()
    ink = np.any(img < 250, axis=2)
    rows, cols = np.flatnonzero(ink.any(axis=1)), np.flatnonzero(ink.any(axis=0))
    if len(rows) and len(cols):
        img = img[max(rows[0] - margin, 0):rows[-1] + margin + 1, max(cols[0] - margin, 0):cols[-1] + margin + 1]
    write_png(img, path)
    return img


COLOUR_SPAN_TOLERANCES = 2.0  # the deviation and change maps' colour scales run to twice the tolerance
CONTOURS_PER_TOLERANCE = 2  # their contour lines every half tolerance


def tolerance_scale(tolerance_mm: float) -> tuple[float, float]:
    """The colour limit and the contour interval (mm) of every deviation and change map: twice the tolerance and
    half of it, fixed by the tolerance alone, so that every map of a tower, at every epoch, has the same scale (a
    value beyond the limit keeps the end colour; the contour lines go on)."""
    tolerance_mm = float(tolerance_mm)
    return COLOUR_SPAN_TOLERANCES * tolerance_mm, tolerance_mm / CONTOURS_PER_TOLERANCE


def symmetric_limit(values: np.ndarray) -> float:
    """The colour limit (mm): the next multiple of :data:`CONTOUR_MM` above the largest finite |value|."""
    m = float(np.nanmax(np.abs(values))) if np.isfinite(values).any() else 1.0
    return CONTOUR_MM * np.ceil(max(m, 1e-3) / CONTOUR_MM)


def chart(p: pv.Plotter, row: int, col: int, title: str, xlabel: str, ylabel: str) -> pv.Chart2D:
    """A 2-D chart in subplot (``row``, ``col``) of ``p``."""
    p.subplot(row, col)
    ch = pv.Chart2D(x_label=xlabel, y_label=ylabel)
    ch.title = title
    for axis in (ch.x_axis, ch.y_axis):  # at least 7 pt when the figure is printed 170 mm wide
        axis.label_size, axis.tick_label_size = CHART_LABEL_PX, CHART_TICK_PX
    ch.GetTitleProperties().SetFontSize(CHART_LABEL_PX)
    ch.GetLegend().GetLabelProperties().SetFontSize(CHART_TICK_PX)
    p.add_chart(ch)
    return ch
