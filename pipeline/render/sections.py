"""Meridian and ring sections: radius against height at 8 azimuths, circles at key heights."""

from __future__ import annotations

from typing import Callable

import numpy as np
import pandas as pd

from ..core.design import design_radius
from .frame import sense_sign
from .plotting import WIDTH, chart, plotter, save

RadiusOf = Callable[[np.ndarray], np.ndarray]  # heights (n,) m from the throat -> radii (n,) m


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
    """The factor the sections magnify the radial deviations by: the largest draws as about 2 m."""
    largest_m = np.abs(radial_deviation_mm).max() / 1e3
    return float(np.round(max(1.0, 2.0 / max(largest_m, 1e-6)), -1) or 10.0)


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


def _fitted_radius(shape: dict, z):
    """Radius (m) of the best-fit hyperboloid at heights ``z`` (m from the throat), eq. 4.6."""
    return shape["r"] * np.sqrt(1 + (z / shape["c"]) ** 2)


MERIDIAN_BIN_M = 1.0  # a large survey's meridian sections: the median of the targets in bins of this height
RING_BIN_DEG = 2.0  # ... and its ring sections: in bins of this azimuth
# the targets that matter, marked one by one on a large survey's sections: flag, colour, marker, label
# (drawn in this order: the most important last, on top)
MARKS = (("excluded", "purple", "x", "excluded from the fit"),
         ("possibly_beyond_tolerance", "darkorange", "o", "possibly beyond"),
         ("exceeds_tolerance", "black", "d", "beyond tolerance"))


def _binned_median(key: np.ndarray, values: np.ndarray, step: float, lo: float, hi: float):
    """The median of ``values`` in bins of ``key`` of width ``step`` from ``lo`` to ``hi``: (centres, medians) of
    the bins with targets."""
    edges = np.arange(lo, hi + step, step)
    k = np.clip(np.searchsorted(edges, key, side="right") - 1, 0, len(edges) - 2)
    frame = pd.DataFrame({"k": k, "v": values}).groupby("k")["v"].median()
    centres = 0.5 * (edges[frame.index.to_numpy()] + edges[frame.index.to_numpy() + 1])
    return centres, frame.to_numpy()


def _marks(ch, dev: pd.DataFrame, near: np.ndarray, x: np.ndarray, y: np.ndarray, legend: bool):
    """The targets that matter among ``near`` marked at (``x``, ``y``) (arrays over ``near``'s targets)."""
    for flag, colour, style, label in MARKS:
        if flag not in dev:
            continue
        m = dev[flag].to_numpy(bool)[near]
        if m.any():
            ch.scatter(x[m], y[m], color=colour, size=9, style=style, label=label if legend else "")


def meridian_sections(path, dev: pd.DataFrame, shape: dict, radius_of: RadiusOf | None, factor: float,
                      dense: bool = False):
    """Radius against height at 8 azimuths: best fit, design, measured (radial deviation x ``factor``).

    ``dense`` (a large survey): the median of the targets within 5 deg in bins of :data:`MERIDIAN_BIN_M`
    of height instead of every target, and the targets that matter (:data:`MARKS`) marked.

    Parameters
    ----------
    path : where the PNG goes
    dev : DataFrame, one row per target: ``azimuth_deg``, ``height_m`` (m), ``radial_deviation_mm``
    shape : dict, ``fit/shape.json`` (``r``, ``c`` in m)
    radius_of : the design meridian (:func:`design_radius_of`), or None
    factor : magnification of the radial deviations

    Returns
    -------
    img : (h, w, 3) uint8 ndarray; range : dict
    """
    p = plotter(shape=(2, 4), size=(WIDTH, 1000))
    z_all = dev["height_m"].to_numpy()
    z = np.linspace(z_all.min(), z_all.max(), 200)
    fitted = _fitted_radius(shape, z)
    ranges = []
    for k, az0 in enumerate(range(0, 360, 45)):
        ch = chart(p, k // 4, k % 4, f"azimuth {az0} deg", "radius (m)", "height from the throat (m)")
        labelled = k == 0 or not dense  # a large survey's sections: one legend, on the first panel
        ch.line(fitted, z, color="gray", width=2.0, label="best fit" if labelled else "")
        if radius_of is not None:
            ch.line(radius_of(z), z, color="green", width=1.5, style="--", label="design" if labelled else "")
        near = np.abs(((dev["azimuth_deg"].to_numpy() - az0 + 180) % 360) - 180) < 5.0
        if near.any() and dense:
            zz = z_all[near]
            rr = _fitted_radius(shape, zz) + factor * dev["radial_deviation_mm"].to_numpy()[near] / 1e3
            zb, db = _binned_median(zz, dev["radial_deviation_mm"].to_numpy()[near], MERIDIAN_BIN_M, z[0], z[-1])
            ch.line(_fitted_radius(shape, zb) + factor * db / 1e3, zb, color="red", width=2.0,
                    label=f"median, x {factor:g}" if k == 0 else "")
            _marks(ch, dev, near, rr, zz, legend=k == 0)
            ranges.append([float(rr.min()), float(rr.max())])
        elif near.any():
            zz = z_all[near]
            order = np.argsort(zz)
            rr = _fitted_radius(shape, zz) + factor * dev["radial_deviation_mm"].to_numpy()[near] / 1e3
            ch.line(rr[order], zz[order], color="red", width=1.5, label=f"measured, deviation x {factor:g}")
            ch.scatter(rr[order], zz[order], color="red", size=6, style="o")
            ranges.append([float(rr.min()), float(rr.max())])
        ch.x_range = [shape["r"] - 2, float(fitted.max()) + 4]
        if k == 0:
            ch.legend_visible = True
        elif dense:
            ch.legend_visible = False
    img = save(p, path)
    return img, {"radius_m": [float(min(r[0] for r in ranges)), float(max(r[1] for r in ranges))] if ranges else None}


def ring_sections(path, dev: pd.DataFrame, shape: dict, heights: dict[str, float], radius_of: RadiusOf | None,
                  factor: float, dense: bool = False):
    """Plan views at ``heights``: best-fit circle, design circle, measured (radial deviation x ``factor``).

    ``dense`` (a large survey): the median of the targets within 2 m in bins of :data:`RING_BIN_DEG` of
    azimuth instead of every target, and the targets that matter (:data:`MARKS`) marked.

    Parameters
    ----------
    path : where the PNG goes
    dev : DataFrame, one row per target: ``azimuth_deg``, ``height_m`` (m), ``radial_deviation_mm``
    shape : dict, ``fit/shape.json`` (``r``, ``c`` in m; the azimuth sense)
    heights : section name -> height (m from the throat), :func:`section_heights`
    radius_of : the design meridian, or None
    factor : magnification of the radial deviations

    Returns
    -------
    img : (h, w, 3) uint8 ndarray; range : dict (targets per ring)
    """
    p = plotter(shape=(1, len(heights)), size=(WIDTH, WIDTH // len(heights) + 30))  # square panels: true circles
    t = np.radians(np.linspace(0, 360, 361))
    s = sense_sign(shape)
    out = {}
    for k, (name, z0) in enumerate(heights.items()):
        ch = chart(p, 0, k, f"{name}: {z0:+.1f} m", "towards azimuth 0 (m)", "towards azimuth 90 (m)")
        R = _fitted_radius(shape, z0)
        ch.line(R * np.cos(t), s * R * np.sin(t), color="gray", width=2)
        if radius_of is not None:
            Rd = float(radius_of(np.array([z0]))[0])
            ch.line(Rd * np.cos(t), s * Rd * np.sin(t), color="green", width=1.5, style="--")
        near = np.abs(dev["height_m"].to_numpy() - z0) < 2.0
        if near.any() and dense:
            a = np.radians(dev["azimuth_deg"].to_numpy()[near])
            ab, db = _binned_median(np.degrees(a) % 360.0, dev["radial_deviation_mm"].to_numpy()[near], RING_BIN_DEG,
                                    0.0, 360.0)
            ab = np.radians(ab)
            rb = R + factor * db / 1e3
            ch.line(np.r_[rb, rb[:1]] * np.cos(np.r_[ab, ab[:1]]), s * np.r_[rb, rb[:1]] * np.sin(np.r_[ab, ab[:1]]),
                    color="red", width=2.0)
            rr = R + factor * dev["radial_deviation_mm"].to_numpy()[near] / 1e3
            _marks(ch, dev, near, rr * np.cos(a), s * rr * np.sin(a), legend=False)
            out[name] = int(near.sum())
        elif near.any():
            a = np.radians(dev["azimuth_deg"].to_numpy()[near])
            order = np.argsort(a)
            rr = R + factor * dev["radial_deviation_mm"].to_numpy()[near][order] / 1e3
            ch.line(np.r_[rr, rr[:1]] * np.cos(np.r_[a[order], a[order][:1]]),
                    s * np.r_[rr, rr[:1]] * np.sin(np.r_[a[order], a[order][:1]]), color="red", width=1.5)
            out[name] = int(near.sum())
        lim = R * 1.25
        ch.x_range = [-lim, lim]
        ch.y_range = [-lim, lim]
    img = save(p, path)
    return img, {"points_per_ring": out}
