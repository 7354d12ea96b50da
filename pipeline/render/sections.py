"""Sections as engineers draw them: meridian profiles and ring sections (matplotlib, off screen).

The data are :mod:`pipeline.render.profiles` (true scale, the DXF's too); here they are drawn with the
deviations magnified:

* meridian profiles: radius against height at the report's azimuths; every curve drawn about the reference
  meridian (the design, else the best fit) with its distance from it magnified ``k`` times: the design
  (green, dashed), the best fit (grey), the tolerance band (blue, shaded: the reference +- the tolerance,
  horizontally), the measured targets (red), the segment of the largest local slope against the reference
  (orange) with its value;
* ring sections: polar plots (seen from above, azimuth 0 at the top) of the radial deviation from the ring's
  least-squares circle (the black zero line), magnified ``k`` times against the ring's radius: the measured
  targets (red), the n = 2 ovalization (blue, dashed), the best-fit hyperboloid's circle at that height (grey,
  dashed) and the design's (green, dashed), the direction of the circle's centre offset (purple arrow);
  centre, radius, ovalization and d_max - d_min printed under each.

Every figure is drawn at its width on the A4 page (:data:`PRINT_WIDTH_MM`, the text width of
``templates/report.css``, where a figure's image is 100 % wide) so that a font size here is the printed
one; none is below :data:`MIN_FONT_PT`.
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402
from matplotlib.text import Text  # noqa: E402
from matplotlib.ticker import FuncFormatter, MultipleLocator  # noqa: E402

from ..core.shell.design import design_radius  # noqa: E402
from .png import write_png  # noqa: E402
from .profiles import (MERIDIAN_AZIMUTHS_DEG, MERIDIAN_BIN_M, MERIDIAN_HALF_WIDTH_DEG,  # noqa: E402,F401
                       RING_BIN_DEG, RING_HALF_HEIGHT_M, RING_MIN_TARGETS, RING_SAMPLES, RadiusOf, circle_at,
                       feature_azimuths, meridian_profiles, ring_sections)

PRINT_WIDTH_MM = 178.0  # A4 (210 mm) less the page's margins of 16 mm (templates/report.css): a figure's width
MIN_FONT_PT = 7.5  # the smallest text of a section figure, printed (7 pt at least)
WIDTH_PX = 1600  # the PNG's width
ROW_MM = 94.0  # the height of a row of meridian profiles, printed ...
MERIDIANS_MAX_MM = 225.0  # ... the rows lower when more would not leave room for the caption on the page
DPI = WIDTH_PX / (PRINT_WIDTH_MM / 25.4)
FONT = {"font.family": "DejaVu Sans", "font.size": 8.0, "axes.titlesize": 8.5, "axes.labelsize": 8.0,
        "xtick.labelsize": MIN_FONT_PT, "ytick.labelsize": MIN_FONT_PT, "legend.fontsize": 8.0}
COLOURS = {"design": "green", "best fit": "grey", "tolerance": "#9ec9ea", "measured": "red", "slope": "darkorange",
           "circle": "black", "ovalization": "blue", "offset": "purple", "previous": "teal"}
PREVIOUS_STYLE = (0, (4.0, 1.5))  # the previous epoch's line: dashed, under this epoch's
RING_HEADROOM = 1.1  # the rings' radial limit a tenth beyond the largest deviation: a peak not drawn on the frame
LEGEND_COLUMNS = 4  # the sections' legends in two lines at most: wider, they ran off the page
# the targets that matter, marked one by one on a large survey's sections: flag, colour, marker, label
# (drawn in this order: the most important last, on top)
MARKS = (("excluded", "purple", "x", "excluded from the fit"),
         ("possibly_beyond_tolerance", "darkorange", "o", "possibly beyond"),
         ("exceeds_tolerance", "black", "D", "beyond tolerance"))


def design_radius_of(design, table: pd.DataFrame | None) -> RadiusOf | None:
    """The design meridian as a function of height, or None without a design shape.

    Parameters
    ----------
    design : :class:`pipeline.io.settings.Design`
    table : DataFrame ``height_m``, ``radius_m`` (m), the meridian table (shape = "meridian-table")
    """
    if design.shape is None:
        return None
    heights = radii = None
    if design.shape == "meridian-table":
        heights, radii = table["height_m"].to_numpy(), table["radius_m"].to_numpy()

    def radius(z):
        return design_radius(design, np.asarray(z, float), heights, radii)[0]

    return radius


def magnification(radial_deviation_mm: np.ndarray) -> float:
    """The factor the meridian profiles magnify the deviations by: the largest draws as about 2 m."""
    largest_m = np.abs(radial_deviation_mm).max() / 1e3
    return float(np.round(max(1.0, 2.0 / max(largest_m, 1e-6)), -1) or 10.0)


def nice_below(x: float) -> float:
    """The largest of 1, 2, 5 x 10^n at or below ``x`` (at least 1)."""
    if x <= 1:
        return 1.0
    e = 10.0 ** np.floor(np.log10(x))
    return float(max(m * e for m in (1, 2, 5) if m * e <= x))


def section_heights(z: np.ndarray) -> dict[str, float]:
    """The ring sections' heights (m from the throat), low to high: the base, the quarter heights of the
    shell, the throat and the top (a quarter height within 3 m of the throat is the throat).

    Parameters
    ----------
    z : (n,) ndarray, m, the targets' heights along the axis from the throat
    """
    zmin, zmax = float(z.min()), float(z.max())
    heights = {"base": zmin + 1.0}
    for name, q in (("1/4 height", 0.25), ("1/2 height", 0.5), ("3/4 height", 0.75)):
        zq = zmin + q * (zmax - zmin)
        if abs(zq) > 3.0:
            heights[name] = zq
    heights |= {"throat": 0.0, "top": zmax - 1.0}
    return dict(sorted(heights.items(), key=lambda kv: kv[1]))


def figure(height_mm: float):
    """A matplotlib figure :data:`PRINT_WIDTH_MM` wide and ``height_mm`` high, the report's fonts."""
    with plt.rc_context(FONT):
        return plt.figure(figsize=(PRINT_WIDTH_MM / 25.4, height_mm / 25.4), dpi=DPI)


def smallest_font_pt(fig) -> float:
    """The smallest font size (pt, as printed at :data:`PRINT_WIDTH_MM`) of the visible text of ``fig``."""
    sizes = [t.get_fontsize() for t in fig.findobj(Text) if t.get_visible() and t.get_text().strip()]
    return float(min(sizes)) if sizes else float("inf")


def save(fig, path) -> tuple[np.ndarray, dict]:
    """Write ``fig`` to ``path`` (PNG :data:`WIDTH_PX` wide, not cropped: its printed width is the page's).

    Returns
    -------
    img : (h, w, 3) uint8 ndarray; dict with ``print_width_mm`` and ``smallest_font_pt``
    """
    smallest = smallest_font_pt(fig)
    fig.patch.set_facecolor("white")
    fig.canvas.draw()  # once: the pixels drawn are the file's (savefig would draw the figure again)
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    write_png(img, path)
    plt.close(fig)
    return img, {"print_width_mm": PRINT_WIDTH_MM, "smallest_font_pt": smallest}


def _marks(ax, dev: pd.DataFrame, rows: np.ndarray, x: np.ndarray, y: np.ndarray):
    """The targets that matter among ``rows`` marked at (``x``, ``y``) (arrays over ``rows``)."""
    for flag, colour, style, _ in MARKS:
        if flag in dev and len(rows):
            m = dev[flag].to_numpy(bool)[rows]
            if m.any():
                ax.scatter(x[m], y[m], s=14, marker=style, color=colour, zorder=5, linewidths=1.0)


def _mark_handles(dev: pd.DataFrame) -> list:
    return [Line2D([], [], ls="none", marker=style, color=colour, label=label)
            for flag, colour, style, label in MARKS[::-1] if flag in dev and dev[flag].to_numpy(bool).any()]


SCALE_TOLERANCES = 3.0  # the sections are magnified so that three tolerances draw at full size: one scale per tower


def meridian_factor(meridians, tolerance_mm: float) -> float:
    """The meridians' magnification: :data:`SCALE_TOLERANCES` times the tolerance draws as about 2 m
    (:func:`magnification`), the same at every epoch of a tower; only a deviation from the reference beyond that
    enlarges the scale (so that nothing is drawn off the panel)."""
    d = [1e3 * (m.measured_rho_m - m.reference_at(m.measured_z_m)) for m in meridians]
    d += [1e3 * (m.best_fit_m - m.reference_at(m.z_m)) for m in meridians]
    d += [1e3 * (m.previous_rho_m - m.reference_at(m.previous_z_m)) for m in meridians if m.previous_rho_m is not None]
    return magnification(np.r_[np.concatenate(d), SCALE_TOLERANCES * tolerance_mm])


def _meridian_panel(ax, m, k: float, dev: pd.DataFrame | None):
    """One meridian profile in ``ax``, every curve at ``reference + k (curve - reference)``."""
    ref = m.reference_at(m.z_m)

    def shown(z, rho):
        r0 = m.reference_at(z)
        return r0 + k * (rho - r0)

    ax.fill_betweenx(m.z_m, ref - k * m.tolerance_m, ref + k * m.tolerance_m, color=COLOURS["tolerance"], lw=0)
    if m.design_m is not None:
        ax.plot(m.design_m, m.z_m, color=COLOURS["design"], ls="--", lw=1.2)
    ax.plot(shown(m.z_m, m.best_fit_m), m.z_m, color=COLOURS["best fit"], lw=1.4)
    if m.previous_rho_m is not None and len(m.previous_z_m):
        ax.plot(shown(m.previous_z_m, m.previous_rho_m), m.previous_z_m, color=COLOURS["previous"], lw=1.0,
                ls=PREVIOUS_STYLE)
    if len(m.measured_z_m):
        ax.plot(shown(m.measured_z_m, m.measured_rho_m), m.measured_z_m, color=COLOURS["measured"], lw=1.0)
    if dev is None:
        x = shown(m.point_z_m, m.point_rho_m)
        if m.point_sigma_m is not None:  # one sigma either side, magnified like the deviation
            ax.errorbar(x, m.point_z_m, xerr=k * m.point_sigma_m, fmt="none", ecolor=COLOURS["measured"],
                        elinewidth=0.6, capsize=1.2, alpha=0.8, zorder=3)
        ax.scatter(x, m.point_z_m, s=6, color=COLOURS["measured"], zorder=4)
    else:
        _marks(ax, dev, m.rows, shown(m.point_z_m, m.point_rho_m), m.point_z_m)
    text = f"{len(m.points)} targets"
    if m.slope is not None:
        seg = (m.measured_z_m >= m.slope["z_from_m"]) & (m.measured_z_m <= m.slope["z_to_m"])
        ax.plot(shown(m.measured_z_m[seg], m.measured_rho_m[seg]), m.measured_z_m[seg], color=COLOURS["slope"],
                lw=3.2, zorder=5)
        text += f"\nslope {m.slope['percent']:+.1f} %\n({m.slope['deg']:+.2f}°)"
    ax.text(0.96, 0.97, text, transform=ax.transAxes, ha="right", va="top", fontsize=MIN_FONT_PT,
            bbox={"facecolor": "white", "edgecolor": "none", "alpha": 0.8, "pad": 1.0})
    ax.set_title(f"azimuth {m.azimuth_deg:g}°", pad=3)
    ax.grid(True, lw=0.4, color="#dddddd")


def height_axis(ax, base_offset: float | None, step_m: float = 10.0):
    """Label a height axis (drawn in m from the throat) above the base where ``base_offset`` (the throat's height
    above the base, m) is known, with round ticks every ``step_m`` there; else from the throat."""
    if base_offset is None:
        return "height from the throat (m)"
    ax.yaxis.set_major_locator(MultipleLocator(step_m, offset=(-float(base_offset)) % step_m))
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v + float(base_offset):.0f}"))
    return "height above the base (m)"


def meridian_figure(path, meridians, k: float, dev: pd.DataFrame | None = None, base_offset: float | None = None):
    """The meridian profiles, 4 across (:func:`_meridian_panel`); ``dev`` given (a large survey): the
    targets that matter marked instead of every target.

    Parameters
    ----------
    path : where the PNG goes
    meridians : list of :class:`pipeline.render.profiles.Meridian`
    k : magnification of the distances from the reference meridian
    dev : the deviations table (flags :data:`MARKS`), for a large survey only
    base_offset : m, the throat's height above the base (heights labelled above it), or None

    Returns
    -------
    img : (h, w, 3) uint8 ndarray; range : dict (``radius_m`` drawn, fonts)
    """
    rows = int(np.ceil(len(meridians) / 4))
    height = min(ROW_MM * rows + 22.0, MERIDIANS_MAX_MM)  # mm: the panels and two legend lines above them
    fig = figure(height)
    with plt.rc_context(FONT):
        axes = fig.subplots(rows, 4, sharex=True, sharey=True, squeeze=False)
        for ax, m in zip(axes.flat, meridians):
            _meridian_panel(ax, m, k, dev)
        for ax in axes.flat[len(meridians):]:
            ax.set_visible(False)
        for ax in axes[-1]:
            ax.set_xlabel("radius (m)")
        label = height_axis(axes.flat[0], base_offset)  # the axes share y: one locator for all
        for ax in axes[:, 0]:
            ax.set_ylabel(label)
        m0 = meridians[0]
        handles = [Line2D([], [], color=COLOURS["best fit"], lw=1.4, label="best fit")]
        if m0.design_m is not None:
            handles.insert(0, Line2D([], [], color=COLOURS["design"], ls="--", lw=1.2, label="design"))
        handles += [Patch(color=COLOURS["tolerance"], label=f"tolerance about the {m0.reference}"),
                    Line2D([], [], color=COLOURS["measured"], marker="o" if dev is None else None, ms=3, lw=1.0,
                           label="measured ± sigma" if dev is None else f"median in {MERIDIAN_BIN_M:g} m"),
                    Line2D([], [], color=COLOURS["slope"], lw=3.2, label="largest slope")]
        if any(m.previous_rho_m is not None for m in meridians):
            handles.append(Line2D([], [], color=COLOURS["previous"], ls=PREVIOUS_STYLE, lw=1.0, label="previous epoch"))
        handles += [] if dev is None else _mark_handles(dev)
        fig.legend(handles=handles, loc="upper center", ncol=LEGEND_COLUMNS, frameon=False,
                   bbox_to_anchor=(0.5, 1.0), columnspacing=1.2, handlelength=1.8)
        fig.text(0.5, 1 - 13.0 / height, f"every distance from the {m0.reference} magnified {k:g} times", ha="center",
                 va="top", fontsize=8.0)
        fig.subplots_adjust(left=0.085, right=0.99, top=1 - 23.0 / height, bottom=11.0 / height, wspace=0.08,
                            hspace=0.16)
        lo, hi = axes.flat[0].get_xlim()
    img, fonts = save(fig, path)
    return img, {"radius_m": [float(lo), float(hi)], "magnification": k, **fonts}


def ring_factor(rings, tolerance_mm: float) -> tuple[float, float]:
    """The rings' magnification against the ring radius and the polar plots' radial limit (mm).

    The limit is :data:`SCALE_TOLERANCES` times the tolerance, the same at every epoch of a tower, or the largest
    |deviation| drawn (from the ring's circle: the targets, the hyperboloid's and the design's circles) where that
    is larger (nothing clipped; :data:`RING_HEADROOM` beyond it), rounded up to 10 mm; the factor the 1-2-5 number at or below ``R_min / (2
    limit)`` (the zero line of the smallest ring at least 2 limits from the centre).
    """
    drawn = [1.0, SCALE_TOLERANCES * float(tolerance_mm)]
    for r in rings:
        if r.circle is None:
            continue
        drawn += list(np.abs(r.deviation_mm - circle_at(r.circle, r.point_azimuth_deg)))
        if r.previous_deviation_mm is not None and len(r.previous_deviation_mm):
            drawn += list(np.abs(r.previous_deviation_mm - circle_at(r.circle, r.previous_azimuth_deg)))
        drawn.append(abs(r.circle["radius_change_mm"]) + r.circle["centre_offset_mm"])
        if r.design_radius_m is not None:
            drawn.append(abs(1e3 * (r.design_radius_m - r.best_fit_radius_m) - r.circle["radius_change_mm"])
                         + r.circle["centre_offset_mm"])
    limit = 10.0 * np.ceil(RING_HEADROOM * max(drawn) / 10.0)
    r_min = min(r.best_fit_radius_m for r in rings) * 1e3
    return nice_below(r_min / (2.0 * limit)), float(limit)


def ring_step(limit: float) -> float:
    """The step (mm) of the grey circles of a ring section of radial limit ``limit`` (mm)."""
    return nice_below(limit / 1.5) if limit > 10 else limit


def _ring_text(r) -> str:
    """What is printed under a ring section."""
    c = r.circle
    if c is None:
        return f"{len(r.points)} targets: fewer than {RING_MIN_TARGETS},\nno circle fitted"
    radius = r.best_fit_radius_m + c["radius_change_mm"] / 1e3
    return (f"circle R = {radius:.3f} m ({c['radius_change_mm']:+.0f} ± {c['sigma_radius_change_mm']:.0f} mm)\n"
            f"centre {c['centre_offset_mm']:.0f} ± {c['sigma_centre_offset_mm']:.0f} mm towards "
            f"{c['centre_offset_azimuth_deg']:.0f}°\n"
            f"n = 2: {c['ovalization_mm']:.0f} ± {c['sigma_ovalization_mm']:.0f} mm, major axis "
            f"{c['ovalization_azimuth_deg']:.0f}°\n"
            f"d_max − d_min {c['range_mm']:.0f} mm, {c['points']} targets")


def _ring_panel(ax, r, k: float, limit: float, clockwise: bool, dev: pd.DataFrame | None,
                base_offset: float | None = None):
    """One ring section in the polar axes ``ax``: deviations (mm) from the ring's circle about ``-R / k``."""
    ax.set_theta_zero_location("N")
    ax.set_theta_direction(-1 if clockwise else 1)
    ax.set_rorigin(-r.best_fit_radius_m * 1e3 / k)
    ax.set_ylim(-limit, limit)
    step = ring_step(limit)
    ax.set_yticks([-step, 0.0, step])
    ax.set_yticklabels([])  # the grey circles' step is printed above the panels
    ax.set_xticks(np.radians(np.arange(0, 360, 45)))
    ax.set_xticklabels([f"{a}°" for a in range(0, 360, 45)])
    ax.tick_params(axis="x", pad=0)
    ax.grid(True, lw=0.4, color="#cccccc")
    for spine in ax.spines.values():  # the plot's edges, not to be taken for the black zero line
        spine.set_color("#bbbbbb")
    ax.set_title(f"{r.name}, {r.z_m + base_offset:.1f} m above the base" if base_offset is not None else
                 f"{r.name}, z = {r.z_m:+.1f} m", pad=10)
    t = np.radians(np.arange(RING_SAMPLES + 1))
    ax.text(0.5, -0.15, _ring_text(r), transform=ax.transAxes, ha="center", va="top", fontsize=MIN_FONT_PT,
            linespacing=1.25)
    if r.circle is None:
        return
    c = r.circle
    ax.plot(t, np.zeros_like(t), color=COLOURS["circle"], lw=1.0)
    ax.plot(t, -circle_at(c, np.degrees(t)), color=COLOURS["best fit"], ls="--", lw=1.1)
    if r.design_radius_m is not None:
        ax.plot(t, 1e3 * (r.design_radius_m - r.best_fit_radius_m) - circle_at(c, np.degrees(t)),
                color=COLOURS["design"], ls="--", lw=1.0)
    ax.plot(t, circle_at(c, np.degrees(t), True) - circle_at(c, np.degrees(t)), color=COLOURS["ovalization"],
            ls="--", lw=1.1)
    shown = 1e3 * (r.measured_rho_m - r.best_fit_radius_m) - circle_at(c, r.measured_azimuth_deg)
    ta = np.radians(np.r_[r.measured_azimuth_deg, r.measured_azimuth_deg[:1]])
    ax.plot(ta, np.clip(np.r_[shown, shown[:1]], -limit, limit), color=COLOURS["measured"], lw=1.0)
    if r.previous_deviation_mm is not None and len(r.previous_deviation_mm):
        before = np.clip(r.previous_deviation_mm - circle_at(c, r.previous_azimuth_deg), -limit, limit)
        tb = np.radians(np.r_[r.previous_azimuth_deg, r.previous_azimuth_deg[:1]])
        ax.plot(tb, np.r_[before, before[:1]], color=COLOURS["previous"], lw=1.0, ls=PREVIOUS_STYLE)
    points = np.clip(r.deviation_mm - circle_at(c, r.point_azimuth_deg), -limit, limit)
    if dev is None:
        if r.sigma_mm is not None:
            ax.errorbar(np.radians(r.point_azimuth_deg), points, yerr=r.sigma_mm, fmt="none",
                        ecolor=COLOURS["measured"], elinewidth=0.6, capsize=1.0, alpha=0.8, zorder=3)
        ax.scatter(np.radians(r.point_azimuth_deg), points, s=5, color=COLOURS["measured"], zorder=4)
    else:
        _marks(ax, dev, r.rows, np.radians(r.point_azimuth_deg), points)
    screen = np.radians(90.0 - c["centre_offset_azimuth_deg"] if clockwise else 90.0 + c["centre_offset_azimuth_deg"])
    ax.annotate("", xy=(0.5 + 0.16 * np.cos(screen), 0.5 + 0.16 * np.sin(screen)), xytext=(0.5, 0.5),
                xycoords="axes fraction", arrowprops={"arrowstyle": "-|>", "color": COLOURS["offset"], "lw": 1.2})


def ring_figure(path, rings, shape: dict, dev: pd.DataFrame | None = None, base_offset: float | None = None):
    """The ring sections, 3 across (:func:`_ring_panel`); ``dev`` given (a large survey): the targets that
    matter marked instead of every target.

    Parameters
    ----------
    path : where the PNG goes
    rings : list of :class:`pipeline.render.profiles.Ring`
    shape : dict, ``fit/shape.json`` (``azimuth_clockwise``, ``azimuth_reference``, ``azimuth_sense``)
    dev : the deviations table (flags :data:`MARKS`), for a large survey only
    base_offset : m, the throat's height above the base (each ring's height printed above it), or None

    Returns
    -------
    img : (h, w, 3) uint8 ndarray; range : dict (targets per ring, magnification, the radial limit, fonts)
    """
    k, limit = ring_factor(rings, float(shape["tolerance_mm"]))
    clockwise = bool(shape["azimuth_clockwise"])
    n_rows = int(np.ceil(len(rings) / 3))
    row_mm = 88.0
    fig = figure(row_mm * n_rows + 29.0)  # mm: the panels and two legend lines above them
    with plt.rc_context(FONT):
        for i, r in enumerate(rings):
            ax = fig.add_subplot(n_rows, 3, i + 1, projection="polar")
            _ring_panel(ax, r, k, limit, clockwise, dev, base_offset)
        handles = [Line2D([], [], color=COLOURS["circle"], lw=1.0, label="ring's circle (zero)"),
                   Line2D([], [], color=COLOURS["measured"], marker="o" if dev is None else None, ms=3, lw=1.0,
                          label="measured ± sigma" if dev is None else f"median in {RING_BIN_DEG:g}°"),
                   Line2D([], [], color=COLOURS["ovalization"], ls="--", lw=1.1, label="n = 2"),
                   Line2D([], [], color=COLOURS["best fit"], ls="--", lw=1.1, label="best fit")]
        if any(r.design_radius_m is not None for r in rings):
            handles.append(Line2D([], [], color=COLOURS["design"], ls="--", lw=1.0, label="design"))
        handles.append(Line2D([], [], color=COLOURS["offset"], marker=">", ls="none", label="centre offset"))
        if any(r.previous_deviation_mm is not None for r in rings):
            handles.append(Line2D([], [], color=COLOURS["previous"], ls=PREVIOUS_STYLE, lw=1.0, label="previous"))
        handles += [] if dev is None else _mark_handles(dev)
        fig.legend(handles=handles, loc="upper center", ncol=LEGEND_COLUMNS, frameon=False,
                   bbox_to_anchor=(0.5, 1.0), columnspacing=1.2, handlelength=1.8)
        height = row_mm * n_rows + 29.0
        fig.text(0.5, 1 - 14.0 / height, f"plan views: azimuth 0 = {shape['azimuth_reference']} at the top, "
                 f"increasing {shape['azimuth_sense']};\ndeviations from the ring's circle magnified {k:g} times "
                 f"against the ring's radius; grey circles {ring_step(limit):g} mm apart", ha="center", va="top",
                 fontsize=8.0, linespacing=1.3)
        fig.subplots_adjust(left=0.05, right=0.95, top=1 - 37.0 / height, bottom=26.0 / height, wspace=0.35,
                            hspace=0.62)
    img, fonts = save(fig, path)
    return img, {"points_per_ring": {r.name: int(len(r.points)) for r in rings}, "magnification": k,
                 "radial_limit_mm": limit, **fonts}


def captions(meridians, rings, k_meridian: float, k_ring: float, shape: dict, dense: bool,
             base_offset: float | None = None, previous_epoch: str | None = None) -> tuple[str, str]:
    """The captions of the meridian and the ring figures; colours as drawn, the design named only when the
    project has one; heights above the base with ``base_offset`` (the throat's height above it, m); the previous
    epoch (its date) where the sections overlay it."""
    heights = "height above the base" if base_offset is not None else "height from the throat"
    bars = "" if dense else ", with bars of one sigma either side (magnified like the deviation)"
    before = ("" if previous_epoch is None else
              f"; teal, dashed: the shell at the previous epoch, {previous_epoch}, at the targets compared (this "
              f"epoch's positions less their radial displacement since, in this epoch's frame)")
    has_design = meridians[0].design_m is not None
    ref = meridians[0].reference
    tol = float(shape["tolerance_mm"])
    through = {float(a) for a in feature_azimuths(shape)}
    azimuths = ", ".join(f"{m.azimuth_deg:g}" + (" (through a zone of deformation)" if m.azimuth_deg in through else "")
                         for m in meridians)
    within = (f"the targets of the meridian line nearest the azimuth, within {MERIDIAN_HALF_WIDTH_DEG:g} deg (red)" if not dense else
              f"the median of the radial deviations of the targets within {MERIDIAN_HALF_WIDTH_DEG:g} deg of the "
              f"azimuth in {MERIDIAN_BIN_M:g} m of height (red)")
    marks = ("" if not dense else
             "; marked one by one: targets beyond tolerance (black diamonds), possibly beyond (orange circles) and "
             "excluded from the fit (purple crosses)")
    design = "the design (green, dashed), " if has_design else ""
    meridian = (f"Meridian profiles at azimuths {azimuths} deg: radius against {heights}, the "
                f"{'best-fit' if ref == 'best fit' else ref} meridian at true scale and every distance from it "
                f"magnified {k_meridian:g} times: {design}the "
                f"best-fit hyperboloid (grey), the {tol:g} mm tolerance about the {ref} (blue band; the tolerance "
                f"is on the deviation along the normal, drawn horizontally), {within}{bars}{marks}{before}. Orange: the segment "
                f"between consecutive measured points (at least 1 m apart in height) where the measured meridian's "
                f"slope differs most from the {ref}'s, its value printed in % and degrees (the local slope change; "
                f"Gould & Kraetzig limit it to 1.5 %).")
    r_within = (f"targets within {RING_HALF_HEIGHT_M:g} m of the height (red)" if not dense else
                f"the median of the targets within {RING_HALF_HEIGHT_M:g} m of the height in {RING_BIN_DEG:g} deg of "
                f"azimuth (red)")
    d_circle = "; the design's circle (green, dashed)" if has_design else ""
    ring = (f"Ring sections at {', '.join(r.name for r in rings)} ({heights}s in the titles), polar plots seen from "
            f"above: the radial deviation from the ring's least-squares circle (black zero line; the circle and its "
            f"n = 2 ovalization fitted to the radial deviations of the {r_within}, each carried to the section's "
            f"height){bars}, magnified {k_ring:g} times against the ring's radius{before}; the n = 2 ovalization (blue, dashed); "
            f"the best-fit hyperboloid's circle at that height (grey, dashed){d_circle}; the purple arrow points "
            f"where the circle's centre lies off the axis{marks}. Printed under each: the circle's radius and its "
            f"difference from the best fit, its centre's offset and direction, the n = 2 amplitude with the "
            f"azimuth of the major axis, d_max - d_min of the deviations from the circle (sigmas from the scatter "
            f"of the fit). Azimuth 0 = {shape['azimuth_reference']} at the top, increasing "
            f"{shape['azimuth_sense']}.")
    return meridian, ring


def section_data(dev: pd.DataFrame, shape: dict, radius_of: RadiusOf | None, dense: bool) -> dict:
    """The sections of the report (true scale, :mod:`pipeline.render.profiles`): ``meridians``, ``rings``."""
    azimuths = (*MERIDIAN_AZIMUTHS_DEG, *feature_azimuths(shape))  # the fixed sections and those through the zones
    return {"meridians": meridian_profiles(dev, shape, radius_of, dense, azimuths),
            "rings": ring_sections(dev, shape, section_heights(dev["height_m"].to_numpy(float)), radius_of, dense)}
