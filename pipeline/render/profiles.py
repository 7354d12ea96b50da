"""The data of the report's sections: meridian profiles and ring sections in true-scale tower-frame metres.

One function computes each section (:func:`meridian_profiles`, :func:`ring_sections`); the figures
(:mod:`pipeline.render.sections`, which magnify the deviations) and the DXF (:mod:`pipeline.render.dxf`,
true scale) both draw what it returns, so that their coordinates agree by construction.

Tower frame (``docs/conventions.md``): origin at the throat centre, z up the fitted axis, m; a profile
point is (radius ``rho``, azimuth, height ``z``), and in Cartesian tower coordinates
``x = rho cos(azimuth)``, ``y = s rho sin(azimuth)`` with ``s = -1`` when azimuth increases clockwise
seen from above (``+1`` anticlockwise): x towards azimuth 0, y = z x x (right-handed).

What each section holds:

* meridian at azimuth ``a``: the best-fit hyperboloid's meridian and the design's (when the project has
  one) sampled in height; the measured meridian: the targets within :data:`MERIDIAN_HALF_WIDTH_DEG` of
  ``a``, each at its own height and its true radius ``R_fit(z) + radial deviation``, put into the plane of
  azimuth ``a`` (a large survey: the median radial deviation in :data:`MERIDIAN_BIN_M` of height, at the
  median height of the bin's targets); the
  local slope of the measured meridian against the reference meridian (design, else best fit) between
  consecutive measured points (:func:`meridian_slopes`).
* ring at height ``z0``: the best-fit hyperboloid's circle and the design's at ``z0``; the measured ring:
  the targets within :data:`RING_HALF_HEIGHT_M` of ``z0``, each at its azimuth and at radius
  ``R_fit(z0) + radial deviation`` (its deviation from the best fit at its own height, carried to the
  section's height; a large survey: the median in :data:`RING_BIN_DEG` of azimuth); the ring's
  least-squares circle and ovalization (:func:`ring_circle`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import pandas as pd

from ..core.shell.hyperboloid import meridian_slope
from .frame import shell_radius

RadiusOf = Callable[[np.ndarray], np.ndarray]  # heights (n,) m from the throat -> radii (n,) m

MERIDIAN_AZIMUTHS_DEG = tuple(range(0, 360, 45))  # the report's meridian sections
MERIDIAN_HALF_WIDTH_DEG = 5.0  # targets within this of a section's azimuth
RING_HALF_HEIGHT_M = 2.0  # targets within this of a ring section's height
MERIDIAN_BIN_M = 1.0  # a large survey's meridians: the median of the targets in bins of this height
RING_BIN_DEG = 2.0  # ... and its rings: in bins of this azimuth
CURVE_SAMPLES = 200  # points of a sampled meridian
RING_SAMPLES = 360  # points of a sampled circle (closed: the first not repeated)
SLOPE_MIN_DZ_M = 1.0  # the slope of a segment between measured points closer in height is not computed
SLOPE_MAX_GAP = 2.0  # ... nor across a gap wider than this many times the median spacing of the profile
RING_MIN_TARGETS = 8  # the ring's circle and ovalization need this many targets (3 redundant)


@dataclass(frozen=True)
class Meridian:
    """One meridian section (true scale). Arrays of the curves are (m,), of the targets (k,), of the
    measured polyline (j,), all sorted by height."""

    azimuth_deg: float
    z_m: np.ndarray  # heights of the sampled curves, m from the throat
    best_fit_m: np.ndarray  # radius of the best-fit hyperboloid at z_m
    design_m: np.ndarray | None  # radius of the design at z_m (None without a design)
    tolerance_m: np.ndarray  # the tolerance as a radial half-width at z_m (the normal tolerance / cos slope)
    rows: np.ndarray  # the targets: row positions in the deviations table (int)
    points: np.ndarray  # target identifiers (str)
    point_z_m: np.ndarray  # their heights
    point_rho_m: np.ndarray  # their true radii
    point_azimuth_deg: np.ndarray  # their azimuths
    measured_z_m: np.ndarray  # the measured polyline: heights ...
    measured_rho_m: np.ndarray  # ... and radii (in the plane of azimuth_deg)
    slope: dict | None  # the largest local slope against the reference (meridian_slopes), or None
    point_sigma_m: np.ndarray | None = None  # the targets' sigmas, radially (of the deviation judged), or None
    previous_z_m: np.ndarray | None = None  # the previous epoch's meridian: heights ...
    previous_rho_m: np.ndarray | None = None  # ... and radii, in this epoch's frame (None without a comparison)

    @property
    def reference(self) -> str:
        """What the deviations and the tolerance band are drawn about: "design" or "best fit"."""
        return "best fit" if self.design_m is None else "design"

    def reference_at(self, z: np.ndarray) -> np.ndarray:
        """Radius (m) of the reference meridian at heights ``z`` (m), linear between the samples."""
        ref = self.best_fit_m if self.design_m is None else self.design_m
        return np.interp(z, self.z_m, ref)


@dataclass(frozen=True)
class Ring:
    """One ring section (true scale), at height ``z_m``; arrays of the targets (k,), of the measured
    polyline (j,), sorted by azimuth."""

    name: str
    z_m: float
    best_fit_radius_m: float
    design_radius_m: float | None
    rows: np.ndarray  # the targets: row positions in the deviations table (int)
    points: np.ndarray
    point_azimuth_deg: np.ndarray
    point_z_m: np.ndarray
    point_rho_m: np.ndarray  # true radii at their own heights
    deviation_mm: np.ndarray  # radial deviations from the best fit (each at its own height)
    measured_azimuth_deg: np.ndarray  # the measured polyline (closed): azimuths ...
    measured_rho_m: np.ndarray  # ... and radii at z_m
    circle: dict | None  # ring_circle(...), or None with fewer than RING_MIN_TARGETS targets
    sigma_mm: np.ndarray | None = None  # the targets' sigmas, radially, or None
    previous_azimuth_deg: np.ndarray | None = None  # the previous epoch's ring: azimuths ...
    previous_deviation_mm: np.ndarray | None = None  # ... and radial deviations from this epoch's best fit


def binned_median(key: np.ndarray, values: np.ndarray, step: float, lo: float, hi: float):
    """The median of ``values`` in bins of ``key`` of width ``step`` from ``lo`` to ``hi``.

    Returns
    -------
    centres, medians : (b,) ndarrays, the bins that have targets
    """
    edges = np.arange(lo, hi + step, step)
    k = np.clip(np.searchsorted(edges, key, side="right") - 1, 0, len(edges) - 2)
    frame = pd.DataFrame({"k": k, "v": values}).groupby("k")["v"].median()
    centres = 0.5 * (edges[frame.index.to_numpy()] + edges[frame.index.to_numpy() + 1])
    return centres, frame.to_numpy()


def angle_apart(a_deg: np.ndarray, b_deg: float) -> np.ndarray:
    """|a - b| (deg) the short way round the circle."""
    return np.abs(((np.asarray(a_deg, float) - b_deg + 180.0) % 360.0) - 180.0)


def meridian_slopes(z: np.ndarray, rho: np.ndarray, reference_at: Callable, min_dz: float = SLOPE_MIN_DZ_M
                    ) -> dict | None:
    """The largest local slope of a measured meridian against the reference meridian.

    Rule: over each segment between consecutive measured points (sorted by height) at least
    ``min_dz`` (:data:`SLOPE_MIN_DZ_M`; a large survey's binned medians: half a bin) apart in height and
    not across a gap wider than :data:`SLOPE_MAX_GAP` times the profile's median spacing, the slope of the
    measured meridian minus that of the reference, ``s = (d2 - d1) / (z2 - z1)`` with ``d = rho - reference(z)``
    (the slope change the deviation makes; the design practice limits it to 1.5 %, ``../shared/DOMAIN.md``);
    reported at the segment of the largest ``|s|``, and the largest change of ``s`` between two consecutive
    segments.

    Parameters
    ----------
    z, rho : (j,) ndarrays, m, the measured polyline sorted by height
    reference_at : heights (m) -> radii (m) of the reference meridian
    min_dz : m, the shortest segment whose slope is computed

    Returns
    -------
    dict (``percent``, ``deg``: the largest slope, signed, outward growing upwards positive; ``z_from_m``,
    ``z_to_m``: its segment; ``segments``; ``change_deg``: the largest change between consecutive segments,
    ``change_at_m`` where) or None when fewer than 2 segments qualify
    """
    if len(z) < 3:
        return None
    d = rho - reference_at(z)
    dz = np.diff(z)
    spacing = float(np.median(dz))
    ok = (dz >= min_dz) & (dz <= SLOPE_MAX_GAP * max(spacing, min_dz))
    if ok.sum() < 2:
        return None
    s = np.where(ok, np.diff(d) / np.where(dz > 0, dz, 1.0), np.nan)
    k = int(np.nanargmax(np.abs(s)))
    change = np.abs(np.degrees(np.arctan(s[1:])) - np.degrees(np.arctan(s[:-1])))  # NaN across a skipped one
    out = {"percent": float(100 * s[k]), "deg": float(np.degrees(np.arctan(s[k]))), "z_from_m": float(z[k]),
           "z_to_m": float(z[k + 1]), "segments": int(ok.sum()), "change_deg": None, "change_at_m": None}
    if np.isfinite(change).any():
        j = int(np.nanargmax(change))
        out |= {"change_deg": float(change[j]), "change_at_m": float(z[j + 1])}
    return out


MERIDIAN_LINE_DEG = 1.5  # the targets of one meridian line: within this of the one nearest the section


def one_meridian(azimuth_deg: np.ndarray, az0: float) -> np.ndarray:
    """The targets of the one meridian nearest ``az0`` (deg): of those within :data:`MERIDIAN_HALF_WIDTH_DEG`, the
    ones within :data:`MERIDIAN_LINE_DEG` of the nearest (a section between two lines of targets took both, and
    drew a zig-zag between them)."""
    apart = angle_apart(azimuth_deg, az0)
    near = np.flatnonzero(apart < MERIDIAN_HALF_WIDTH_DEG)
    if not len(near):
        return near
    line = azimuth_deg[near[np.argmin(apart[near])]]
    return near[angle_apart(azimuth_deg[near], line) < MERIDIAN_LINE_DEG]


def feature_azimuths(shape: dict, fixed=MERIDIAN_AZIMUTHS_DEG) -> list[float]:
    """The azimuths of the zones of deformation's peaks (``fit/shape.json``), each one not already within
    :data:`MERIDIAN_HALF_WIDTH_DEG` of a fixed section or of another: the sections through what was found."""
    out = []
    for zone in shape.get("deformation_zones", []):
        az = float(round(zone["peak_azimuth_deg"])) % 360.0
        if all(angle_apart(np.array([az]), a)[0] >= MERIDIAN_HALF_WIDTH_DEG for a in (*fixed, *out)):
            out.append(az)
    return out


def radial_sigma_mm(dev: pd.DataFrame, shape: dict, judged: bool) -> np.ndarray | None:
    """Each target's sigma drawn horizontally on a section (mm): the normal deviation's sigma over the cosine of
    the best-fit meridian's slope there; of the deviation the tolerance is judged on (``judged``: from the design
    where there is one) or from the best fit.  None where the table has no sigmas."""
    if "sigma_deviation_mm" not in dev:
        return None
    sigma = dev["sigma_deviation_mm"].to_numpy(float)
    if judged and "sigma_design_deviation_mm" in dev:
        design = dev["sigma_design_deviation_mm"].astype(float).to_numpy()
        sigma = np.where(np.isfinite(design), design, sigma)
    z = dev["height_m"].to_numpy(float)
    r, c = float(shape["r"]), float(shape["c"])
    return sigma * np.sqrt(1.0 + meridian_slope(z, r, c) ** 2)


def previous_radial(dev: pd.DataFrame) -> np.ndarray | None:
    """The previous epoch's radial deviation from this epoch's best fit at every target (mm; NaN where not
    compared): this epoch's less the radial displacement since (``previous_radial_shift_mm``, the comparison's
    ``displacement_radial_mm``, joined by the render stage), so that the earlier shell is drawn where it was in
    this epoch's frame; None without a comparison."""
    if "previous_radial_shift_mm" not in dev:
        return None
    return dev["radial_deviation_mm"].to_numpy(float) - dev["previous_radial_shift_mm"].to_numpy(float)


def meridian_profiles(dev: pd.DataFrame, shape: dict, radius_of: RadiusOf | None, dense: bool = False,
                      azimuths=MERIDIAN_AZIMUTHS_DEG) -> list[Meridian]:
    """The report's meridian sections.

    Parameters
    ----------
    dev : DataFrame, one row per target: ``point``, ``azimuth_deg``, ``height_m`` (m),
        ``radial_deviation_mm`` (from the best fit); optionally ``sigma_deviation_mm``,
        ``sigma_design_deviation_mm`` (the sigma bars) and ``previous_radial_shift_mm`` (the previous epoch,
        :func:`previous_radial`)
    shape : dict, ``fit/shape.json`` (``r``, ``c`` in m, ``tolerance_mm``)
    radius_of : the design meridian (heights m -> radii m), or None without a design
    dense : a large survey: the measured meridian is the median in :data:`MERIDIAN_BIN_M` of height
    azimuths : the sections' azimuths, deg

    Returns
    -------
    list of :class:`Meridian`, one per azimuth
    """
    z_all = dev["height_m"].to_numpy(float)
    z = np.linspace(z_all.min(), z_all.max(), CURVE_SAMPLES)
    best = shell_radius(shape, z)
    design = None if radius_of is None else np.asarray(radius_of(z), float)
    ref = best if design is None else design
    slope = np.gradient(ref, z)
    tol = float(shape["tolerance_mm"]) / 1e3 * np.sqrt(1.0 + slope ** 2)  # normal tolerance, horizontally
    d_all = dev["radial_deviation_mm"].to_numpy(float)
    sigma_all = radial_sigma_mm(dev, shape, judged=True)
    before_all = previous_radial(dev)
    out = []
    for az0 in azimuths:
        near = one_meridian(dev["azimuth_deg"].to_numpy(float), az0)
        near = near[np.argsort(z_all[near], kind="stable")]
        zz, dd = z_all[near], d_all[near]
        rho = shell_radius(shape, zz) + dd / 1e3
        if dense and len(near):
            _, md = binned_median(zz, dd, MERIDIAN_BIN_M, z[0], z[-1])
            _, mz = binned_median(zz, zz, MERIDIAN_BIN_M, z[0], z[-1])  # at the median height of the bin's targets
            mrho = shell_radius(shape, mz) + md / 1e3
        else:
            mz, mrho = zz, rho
        previous = {}
        if before_all is not None:
            was = np.isfinite(before_all[near])
            pz, pd_ = zz[was], before_all[near][was]
            if dense and was.any():
                _, pd_ = binned_median(pz, pd_, MERIDIAN_BIN_M, z[0], z[-1])
                _, pz = binned_median(pz, pz, MERIDIAN_BIN_M, z[0], z[-1])
            previous = {"previous_z_m": pz, "previous_rho_m": shell_radius(shape, pz) + pd_ / 1e3}
        partial = Meridian(float(az0), z, best, design, tol, near, dev["point"].to_numpy(str)[near], zz, rho,
                           dev["azimuth_deg"].to_numpy(float)[near], mz, mrho, None,
                           None if sigma_all is None else sigma_all[near] / 1e3, **previous)
        min_dz = 0.5 * MERIDIAN_BIN_M if dense else SLOPE_MIN_DZ_M
        out.append(Meridian(**{**partial.__dict__, "slope": meridian_slopes(mz, mrho, partial.reference_at, min_dz)}))
    return out


def ring_circle(azimuth_deg: np.ndarray, deviation_mm: np.ndarray, clockwise: bool = True) -> dict | None:
    """The least-squares circle of a ring and its n = 2 ovalization, with sigmas.

    ``d(theta) = dR + a cos theta + b sin theta + p cos 2 theta + q sin 2 theta`` by linear least squares
    (the model of the fit stage's ring fits, ``pipeline.core.shell.frame.ring_fits``), ``theta`` the
    azimuth: to first order in e / R the circle of radius ``R + dR`` centred ``e = (a, b)`` off the axis
    (towards azimuth ``atan2(b, a)``; the neglected term is e^2 / 2R, 2 um for 10 mm at 25 m), and the
    ellipse of semi-axes ``R + dR +- A``, ``A = sqrt(p^2 + q^2)``. Sigmas from the scatter of the residuals
    (unit weights, ``s^2 = v'v / (n - 5)``), propagated to the offset and the amplitude.

    Parameters
    ----------
    azimuth_deg : (n,) ndarray, deg
    deviation_mm : (n,) ndarray, mm, radial deviations (outward positive) from a reference circle
    clockwise : bool, azimuth increases clockwise seen from above (for the offset's tower-frame x, y)

    Returns
    -------
    dict, mm and deg (see the keys), or None with fewer than :data:`RING_MIN_TARGETS` points
    """
    t = np.radians(np.asarray(azimuth_deg, float))
    d = np.asarray(deviation_mm, float)
    if len(d) < RING_MIN_TARGETS:
        return None
    A = np.column_stack([np.ones_like(t), np.cos(t), np.sin(t), np.cos(2 * t), np.sin(2 * t)])
    coef, *_ = np.linalg.lstsq(A, d, rcond=None)
    v = d - A @ coef
    cov = float(v @ v) / (len(d) - 5) * np.linalg.inv(A.T @ A)
    dR, a, b, p, q = coef
    e, amp = float(np.hypot(a, b)), float(np.hypot(p, q))

    def amplitude_sigma(i, j, length):
        g = np.array([coef[i], coef[j]]) / max(length, 1e-12)
        return float(np.sqrt(g @ cov[np.ix_([i, j], [i, j])] @ g))

    circle_part = A[:, :3] @ coef[:3]
    from_circle = d - circle_part
    s = -1.0 if clockwise else 1.0
    return {"points": int(len(d)), "radius_change_mm": float(dR), "sigma_radius_change_mm": float(np.sqrt(cov[0, 0])),
            "centre_offset_mm": e, "sigma_centre_offset_mm": amplitude_sigma(1, 2, e),
            "centre_offset_azimuth_deg": float(np.mod(np.degrees(np.arctan2(b, a)), 360.0)),
            "centre_x_mm": float(a), "centre_y_mm": float(s * b), "a_mm": float(a), "b_mm": float(b),
            "ovalization_mm": amp, "sigma_ovalization_mm": amplitude_sigma(3, 4, amp),
            "ovalization_azimuth_deg": float(np.mod(0.5 * np.degrees(np.arctan2(q, p)), 180.0)),
            "p_mm": float(p), "q_mm": float(q),
            "range_mm": float(np.ptp(from_circle)), "rms_residual_mm": float(np.sqrt(np.mean(v ** 2)))}


def circle_at(circle: dict, azimuth_deg: np.ndarray, with_ovalization: bool = False) -> np.ndarray:
    """The fitted circle (or circle and ovalization) of :func:`ring_circle` at ``azimuth_deg``: (n,) mm."""
    t = np.radians(np.asarray(azimuth_deg, float))
    d = circle["radius_change_mm"] + circle["a_mm"] * np.cos(t) + circle["b_mm"] * np.sin(t)
    if with_ovalization:
        d = d + circle["p_mm"] * np.cos(2 * t) + circle["q_mm"] * np.sin(2 * t)
    return d


def ring_sections(dev: pd.DataFrame, shape: dict, heights: dict[str, float], radius_of: RadiusOf | None,
                  dense: bool = False) -> list[Ring]:
    """The report's ring sections at ``heights``.

    Parameters
    ----------
    dev : DataFrame, one row per target: ``point``, ``azimuth_deg``, ``height_m``, ``radial_deviation_mm``,
        optionally ``excluded`` (bool: left out of the circle fit), ``sigma_deviation_mm`` (the sigma bars) and
        ``previous_radial_shift_mm`` (the previous epoch, :func:`previous_radial`)
    shape : dict, ``fit/shape.json`` (``r``, ``c``, ``azimuth_clockwise``)
    heights : section name -> height, m from the throat (:func:`pipeline.render.sections.section_heights`)
    radius_of : the design meridian, or None
    dense : a large survey: the measured ring is the median in :data:`RING_BIN_DEG` of azimuth

    Returns
    -------
    list of :class:`Ring`, low to high
    """
    z_all = dev["height_m"].to_numpy(float)
    az_all = dev["azimuth_deg"].to_numpy(float) % 360.0
    d_all = dev["radial_deviation_mm"].to_numpy(float)
    keep_all = ~dev["excluded"].to_numpy(bool) if "excluded" in dev else np.ones(len(dev), bool)
    sigma_all = radial_sigma_mm(dev, shape, judged=False)  # about the ring's own circle: the best fit's sigma
    before_all = previous_radial(dev)
    out = []
    for name, z0 in heights.items():
        near = np.flatnonzero(np.abs(z_all - z0) < RING_HALF_HEIGHT_M)
        near = near[np.argsort(az_all[near], kind="stable")]
        az, dd = az_all[near], d_all[near]
        R = float(shell_radius(shape, z0))
        if dense and len(near):
            maz, md = binned_median(az, dd, RING_BIN_DEG, 0.0, 360.0)
        else:
            maz, md = az, dd
        keep = keep_all[near]
        circle = ring_circle(az[keep], dd[keep], bool(shape["azimuth_clockwise"]))
        design = None if radius_of is None else float(np.asarray(radius_of(np.array([z0])), float)[0])
        previous = {}
        if before_all is not None:
            was = np.isfinite(before_all[near])
            paz, pd_ = az[was], before_all[near][was]
            if dense and was.any():
                paz, pd_ = binned_median(paz, pd_, RING_BIN_DEG, 0.0, 360.0)
            previous = {"previous_azimuth_deg": paz, "previous_deviation_mm": pd_}
        out.append(Ring(name, float(z0), R, design, near, dev["point"].to_numpy(str)[near], az, z_all[near],
                        shell_radius(shape, z_all[near]) + dd / 1e3, dd, maz, R + md / 1e3, circle,
                        None if sigma_all is None else sigma_all[near], **previous))
    return out


def tower_xyz(rho: np.ndarray, azimuth_deg, z, clockwise: bool) -> np.ndarray:
    """Tower-frame Cartesian coordinates (m) of points at radius ``rho``, azimuth, height ``z``.

    x towards azimuth 0, y = z x x (right-handed, z up the axis): ``y = s rho sin(azimuth)``, ``s = -1``
    when azimuth increases clockwise seen from above.

    Returns
    -------
    (n, 3) ndarray, m
    """
    rho = np.asarray(rho, float)
    t = np.radians(np.broadcast_to(np.asarray(azimuth_deg, float), rho.shape))
    s = -1.0 if clockwise else 1.0
    return np.column_stack([rho * np.cos(t), s * rho * np.sin(t), np.broadcast_to(np.asarray(z, float), rho.shape)])
