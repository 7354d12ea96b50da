"""Local imperfections of the shell: chord and template deviations over a gauge, and the change of the
meridian slope (``docs/fit.md``, "Local imperfections").

The measurement of EN 1993-1-6:2007, 8.4.4 (dimple tolerance) done on the targets: a straight gauge of length
``l_gx`` along the meridian and a circular template of length ``l_gtheta`` along the ring, centred on a target;
the local imperfection is the target's deviation from the gauge.  Both work on the deviations from the best-fit
surface (outward positive), so the gauge follows the fitted meridian and the template has the fitted ring's
radius: the shell's own curvature (56 mm of sagitta over 7.5 m of cet-iasi's meridian at the throat) is not an
imperfection.

Along one line of targets (a meridian or a ring, :func:`line_keys`) the surface is the polyline through the
targets' deviations (linear interpolation, as on the maps); the gauge centred on target i has its ends at
``u_i -+ l/2`` (meridian arc length, ring arc at the target's radius); the value at each end is interpolated
between the two targets of the line that bracket it, never extrapolated; the chord's value at the centre is the
mean of the two ends' and

    delta_i = d_i - (d(u_i - l/2) + d(u_i + l/2)) / 2.                                   (L.1)

Every result is a linear combination of at most five deviations (:func:`propagate`), so its variance is
``sum w_j^2 sigma_j^2`` over the targets' own (point) variances plus ``J C J'`` for the seven shape parameters
(``J = sum w_j dd_j/dp``, ``C`` their covariance): the parameters' part, which every target shares, is carried
with its correlation, and nearly cancels (the weights sum to zero).  The targets' coordinates are taken as
uncorrelated with each other (``calibrate/points.parquet`` gives a 3x3 covariance per target).

Arrays in, arrays out: no files, no tables.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from . import hyperboloid as hb
from . import line_kernels


MERIDIAN_GAUGE_FACTOR = 4.0  # l_gx = 4 sqrt(r t), EN 1993-1-6:2007 8.4.4 (2)
RING_GAUGE_FACTOR = 2.3  # l_gtheta = 2.3 (l^2 r t)^(1/4), at most r, EN 1993-1-6:2007 8.4.4 (2)
U0_MAX = {"A": 0.006, "B": 0.010, "C": 0.016}  # dimple tolerance parameter, EN 1993-1-6:2007 Table 8.4
THICKNESS_OF_DIAMETER = 1.0 / 600.0  # without a design wall thickness: t = D / 600 (DOMAIN.md)
LINE_GAP = 1.0 / 8.0  # a new meridian (ring) where the azimuths (heights) of sorted targets jump by l_gx/8 ...
LINE_WIDTH = 1.0 / 4.0  # ... and no meridian (ring) wider than l_gx/4 (the meridian gauge for both)
LISTED = 10  # largest values listed in shape.json, per quantity

REASONS = {
    "excluded": "excluded from the fit (off the shell)",
    "edge": "a gauge end lies beyond the last target of its {line} (never extrapolated)",
    "gap": "a gauge end lies in a gap between targets of its {line} longer than the gauge",
    "short": "the gauge is longer than half the ring",
    "sparse": "targets too sparse for the slope: fewer than one target in each half of the gauge or more than "
              "half a gauge between the targets at a gauge end",
}


@dataclass(frozen=True)
class LineGauge:
    """The gauge of every target along one family of lines (meridians or rings).

    Attributes
    ----------
    idx : (n, 5) int ndarray, the targets of eq. L.1: the centre, the two bracketing the lower end, the two
        bracketing the upper end (the centre itself with weight 0 where not determinable)
    t : (n, 2) ndarray, where each end lies between its two targets (0 at the first, 1 at the second)
    span_m : (n, 2) ndarray, m, the distance between the two targets bracketing each end
    inside : (n, 2) bool ndarray, a target other than the centre within each half of the gauge
    reason : (n,) object ndarray, why the value is not determinable (None where it is)
    half_m : (n,) ndarray, m, half the gauge
    """

    idx: np.ndarray
    t: np.ndarray
    span_m: np.ndarray
    inside: np.ndarray
    reason: np.ndarray
    half_m: np.ndarray

    @functools.cached_property
    def determinable(self) -> np.ndarray:
        """(n,) bool ndarray: no reason against the value (read often: worked out once)."""
        return np.equal(self.reason, None).astype(bool)

    def chord_weights(self) -> np.ndarray:
        """(n, 5) weights of eq. L.1 (zero where not determinable)."""
        tl, tu = self.t[:, 0], self.t[:, 1]
        w = np.column_stack([np.ones(len(tl)), -(1 - tl) / 2, -tl / 2, -(1 - tu) / 2, -tu / 2])
        return np.where(self.determinable[:, None], w, 0.0)


def default_gauges(radius_m: float, thickness_m: float, meridian_length_m: float) -> tuple[float, float]:
    """The gauges of EN 1993-1-6:2007, 8.4.4 (2): meridional ``l_gx = 4 sqrt(r t)`` and circumferential
    ``l_gtheta = 2.3 (l^2 r t)^(1/4)``, at most ``r`` (``l`` the meridional length of the shell), m."""
    rt = float(radius_m) * float(thickness_m)
    meridian = MERIDIAN_GAUGE_FACTOR * np.sqrt(rt)
    ring = min(RING_GAUGE_FACTOR * (float(meridian_length_m) ** 2 * rt) ** 0.25, float(radius_m))
    return float(meridian), float(ring)


def meridian_arc(z: np.ndarray, r: float, c: float, step_m: float = 0.05) -> np.ndarray:
    """Arc length (m) along the meridian ``rho = r sqrt(1 + z^2/c^2)`` (eq. 4.6) from the throat to height ``z``
    (m, (n,)), by the trapezoidal rule in steps of at most ``step_m``; negative below the throat."""
    z = np.asarray(z, float)
    lo, hi = min(float(np.min(z, initial=0.0)), 0.0), max(float(np.max(z, initial=0.0)), 0.0)
    grid = np.linspace(lo, hi, max(int(np.ceil((hi - lo) / step_m)) + 1, 2))
    ds = np.sqrt(1.0 + hb.meridian_slope(grid, r, c) ** 2)
    s = np.concatenate([[0.0], np.cumsum((ds[1:] + ds[:-1]) / 2 * np.diff(grid))])
    return np.interp(z, grid, s - np.interp(0.0, grid, s))


def line_keys(coord: np.ndarray, gap: float, width: float, period: float | None = None) -> np.ndarray:
    """Which line every target is on: targets sorted by ``coord`` (azimuth or height) start a new line where
    the coordinate jumps by more than ``gap``, and a line wider than ``width`` is cut into strips of ``width``.

    On a survey of meridians and rings each line is one meridian (ring); on a dense survey without them,
    a strip.  ``period`` (360 for azimuths): the lines wrap, the first starting after the largest gap.

    Returns
    -------
    (n,) int ndarray, the line of every target (0, 1, ...)
    """
    coord = np.asarray(coord, float)
    n = len(coord)
    if n == 0:
        return np.zeros(0, int)
    order = np.argsort(coord, kind="stable")
    v = coord[order]
    if period is not None and n > 1:
        gaps = np.diff(v)
        k = int(np.argmax(gaps))
        if gaps[k] > v[0] + period - v[-1]:  # start the first line after the largest gap
            roll = np.roll(np.arange(n), -(k + 1))
            v = np.where(np.arange(n) <= k, v + period, v)[roll]
            order = order[roll]
    new = np.concatenate([[True], np.diff(v) > gap])
    group = np.cumsum(new) - 1
    strip = np.floor((v - v[new][group]) / width).astype(np.int64)
    _, sorted_keys = np.unique(group * (int(strip.max()) + 1) + strip, return_inverse=True)
    keys = np.empty(n, int)
    keys[order] = sorted_keys
    return keys


def _by_line(key: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The targets sorted by line, then along it, ties by index (``np.lexsort((u, key))``): two stable sorts, the
    keys' a radix sort where they fit in 16 bits (0.16 s against lexsort's 0.28 s at 1,000,000 targets)."""
    along = np.argsort(u, kind="stable")
    k = key[along]
    if len(k) and k.min() >= 0 and k.max() < 2 ** 16:
        k = k.astype(np.uint16)
    return along[np.argsort(k, kind="stable")]


def _brackets(key: np.ndarray, u: np.ndarray, period: float | None, ends: np.ndarray):
    """For every target i and each end ``ends[i, side]`` of its gauge the two targets of its line bracketing it
    (largest u <= end, smallest u > end; a closed line repeated at -+ ``period``;
    :func:`pipeline.core.shell.line_kernels.line_brackets`).  Returns (below, above) indices (-1 where there is
    none) and their u (extended), each (n, 2)."""
    order = _by_line(key, u)
    n = len(u)
    below, above = np.empty((n, 2), np.int64), np.empty((n, 2), np.int64)
    u_below, u_above = np.empty((n, 2)), np.empty((n, 2))
    line_kernels.line_brackets(order, np.ascontiguousarray(key[order], np.int64), np.ascontiguousarray(u[order], float),
                               np.nan if period is None else float(period), np.ascontiguousarray(ends, float),
                               below, above, u_below, u_above)
    return below, above, u_below, u_above


def gauge_along_lines(key: np.ndarray, u: np.ndarray, half: np.ndarray, metres_per_unit: np.ndarray,
                      usable: np.ndarray, line: str, period: float | None = None) -> LineGauge:
    """The gauge of every target along its line (eq. L.1): the targets bracketing both ends.

    Parameters
    ----------
    key : (n,) int ndarray, :func:`line_keys`
    u : (n,) ndarray, the coordinate along the line (m along a meridian, deg along a ring)
    half : (n,) ndarray, half the gauge in the units of ``u``
    metres_per_unit : (n,) ndarray, m per unit of ``u`` at each target (1; or its radius in m/deg)
    usable : (n,) bool ndarray, the targets on the shell (not excluded from the fit)
    line : "meridian" or "ring" (for the reasons)
    period : 360 for a ring (closed), None for a meridian

    Returns
    -------
    LineGauge
    """
    n = len(u)
    idx = np.tile(np.arange(n)[:, None], (1, 5))
    t, span, inside = np.zeros((n, 2)), np.full((n, 2), np.nan), np.zeros((n, 2), bool)
    reason = np.array([REASONS["excluded"]] * n, dtype=object)
    on = np.flatnonzero(usable)
    if len(on):
        k, uu, hh = key[on], u[on], half[on]
        ok = np.ones(len(on), bool)
        gap_too_long = np.zeros(len(on), bool)
        brackets = _brackets(k, uu, period, np.column_stack([uu - hh, uu + hh]))
        for side, sign in ((0, -1.0), (1, 1.0)):
            below, above, u_below, u_above = (b[:, side] for b in brackets)
            found = (below >= 0) & (above >= 0)
            width = np.where(found, u_above - u_below, np.inf)
            t[on, side] = np.where(found, (uu + sign * hh - u_below) / np.where(found, width, 1.0), 0.0)
            span[on, side] = width * metres_per_unit[on]
            idx[on, 1 + 2 * side] = on[np.where(found, below, 0)]
            idx[on, 2 + 2 * side] = on[np.where(found, above, 0)]
            inside[on, side] = found & ((u_above < uu) if side == 0 else (u_below > uu))
            ok &= found
            gap_too_long |= found & (span[on, side] > 2 * hh * metres_per_unit[on])
        text = np.where(~ok, REASONS["edge"].format(line=line),
                        np.where(gap_too_long, REASONS["gap"].format(line=line), None))
        if period is not None:
            text = np.where(hh >= period / 4, REASONS["short"], text)
        reason[on] = text
    gauge = LineGauge(idx=idx, t=t, span_m=span, inside=inside, reason=reason,
                      half_m=np.asarray(half * metres_per_unit, float))
    keep = gauge.determinable
    gauge.idx[~keep, 1:] = np.arange(n)[~keep, None]
    return gauge


def propagate(idx: np.ndarray, w: np.ndarray, d: np.ndarray, variance_of):
    """``sum_j w_j d_j`` per row and its sigma.

    Parameters
    ----------
    idx, w : (n, k) targets and weights (a target twice in a row, the centre at a gauge end, enters its sigma
        once, with its weights added)
    d : (n,) values (m)
    variance_of : callable, the rows (idx, w) -> (n,) variances (m^2)
        (:meth:`pipeline.core.shell.correlated.Propagation.row_variances`)

    Returns
    -------
    value, sigma : (n,) ndarrays
    """
    value = np.einsum("nk,nk->n", w, np.asarray(d, float)[idx])
    return value, np.sqrt(np.clip(variance_of(idx, w), 0.0, None))


@dataclass(frozen=True)
class LocalImperfections:
    """Every target's local imperfections (m, rad) and their sigmas; NaN where not determinable.

    Attributes
    ----------
    meridian, sigma_meridian : (n,) ndarrays, m, eq. L.1 along the meridian (straight gauge)
    ring, sigma_ring : (n,) ndarrays, m, eq. L.1 along the ring (circular template)
    slope_change, sigma_slope_change : (n,) ndarrays, rad, eq. L.2, where the targets are dense enough
    meridian_reason, ring_reason, slope_reason : (n,) object ndarrays, why not determinable (None where it is)
    meridian_key, ring_key : (n,) int ndarrays, the line of every target (:func:`line_keys`)
    """

    meridian: np.ndarray
    sigma_meridian: np.ndarray
    ring: np.ndarray
    sigma_ring: np.ndarray
    slope_change: np.ndarray
    sigma_slope_change: np.ndarray
    meridian_reason: np.ndarray
    ring_reason: np.ndarray
    slope_reason: np.ndarray
    meridian_key: np.ndarray
    ring_key: np.ndarray


def slope_weights(gauge: LineGauge, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The change of the meridian slope at every target (eq. L.2) and the weights of its linearisation.

    ``phi_below = atan((d_i - d(u_i - l/2)) / (l/2))``, ``phi_above = atan((d(u_i + l/2) - d_i) / (l/2))`` and

        delta_phi_i = phi_above - phi_below                                                  (L.2)

    (rad; positive where the meridian turns outward going up, as at the bottom of a dent; the fitted meridian's
    own curvature is not in it).  Determinable where the targets are dense enough: eq. L.1 is, a target of the
    meridian lies within each half of the gauge, and the two targets at each gauge end are at most half a
    gauge apart, so that each half's slope is measured by a target within it and the gauge is sampled at
    least twice.

    Returns
    -------
    value : (n,) ndarray, rad (NaN where not determinable); w : (n, 5) weights (zero there); reason : (n,)
    """
    idx, t, h = gauge.idx, gauge.t, gauge.half_m
    ends = [(1 - t[:, s]) * d[idx[:, 1 + 2 * s]] + t[:, s] * d[idx[:, 2 + 2 * s]] for s in (0, 1)]
    slope_below, slope_above = (d - ends[0]) / h, (ends[1] - d) / h
    dense = gauge.determinable & gauge.inside.all(axis=1) & np.all(gauge.span_m <= h[:, None] + 1e-9, axis=1)
    value = np.where(dense, np.arctan(slope_above) - np.arctan(slope_below), np.nan)
    cb, ca = 1.0 / (1.0 + slope_below ** 2) / h, 1.0 / (1.0 + slope_above ** 2) / h
    w = np.column_stack([-(ca + cb), cb * (1 - t[:, 0]), cb * t[:, 0], ca * (1 - t[:, 1]), ca * t[:, 1]])
    reason = np.where(dense, None, np.where(gauge.determinable, REASONS["sparse"], gauge.reason))
    return value, np.where(dense[:, None], w, 0.0), reason


def local_imperfections(azimuth_deg: np.ndarray, height_m: np.ndarray, d_m: np.ndarray, usable: np.ndarray,
                        r: float, c: float, meridian_gauge_m: float, ring_gauge_m: float, variance_of
                        ) -> LocalImperfections:
    """Eq. L.1 along meridians and rings and eq. L.2 along meridians, for every target.

    Parameters
    ----------
    azimuth_deg, height_m : (n,) ndarrays, the tower frame (deg; m along the axis from the throat)
    d_m : (n,) ndarray, m, deviation from the best-fit surface, outward positive
    usable : (n,) bool ndarray, targets on the shell (not excluded from the fit): only they are gauged
    r, c : float, m, the fitted throat radius and imaginary semi-axis (eq. 4.6)
    meridian_gauge_m, ring_gauge_m : float, m, the gauges
    variance_of : callable, the variance of weighted sums of the deviations (:func:`propagate`)

    Returns
    -------
    LocalImperfections
    """
    az, z = np.asarray(azimuth_deg, float), np.asarray(height_m, float)
    d, usable = np.asarray(d_m, float), np.asarray(usable, bool)
    n = len(az)
    rho = hb.radius_at(z, r, c)  # radius of the fitted surface at each target
    lm, lr = float(meridian_gauge_m), float(ring_gauge_m)
    m_key = line_keys(az, np.degrees(LINE_GAP * lm / r), np.degrees(LINE_WIDTH * lm / r), period=360.0)
    r_key = line_keys(z, LINE_GAP * lm, LINE_WIDTH * lm)  # across a line the shell's local scale: the meridian gauge
    s = meridian_arc(z, r, c)
    merid = gauge_along_lines(m_key, s, np.full(n, lm / 2), np.ones(n), usable, "meridian")
    metres_per_deg = np.radians(1.0) * rho
    ring = gauge_along_lines(r_key, az, lr / 2 / metres_per_deg, metres_per_deg, usable, "ring", period=360.0)
    mv, ms = propagate(merid.idx, merid.chord_weights(), d, variance_of)
    rv, rs = propagate(ring.idx, ring.chord_weights(), d, variance_of)
    slope, w, slope_reason = slope_weights(merid, d)
    _, ss = propagate(merid.idx, w, d, variance_of)
    nan = lambda v, ok: np.where(ok, v, np.nan)  # noqa: E731
    dense = np.isfinite(slope)
    return LocalImperfections(meridian=nan(mv, merid.determinable), sigma_meridian=nan(ms, merid.determinable),
                              ring=nan(rv, ring.determinable), sigma_ring=nan(rs, ring.determinable),
                              slope_change=slope, sigma_slope_change=nan(ss, dense),
                              meridian_reason=merid.reason, ring_reason=ring.reason, slope_reason=slope_reason,
                              meridian_key=m_key, ring_key=r_key)


def largest(values: np.ndarray, sigmas: np.ndarray, count: int = LISTED) -> np.ndarray:
    """Indices of the ``count`` largest finite ``|values|``, largest first (ties: the smaller sigma first)."""
    ok = np.flatnonzero(np.isfinite(values))
    size = np.abs(values[ok])
    if len(ok) > count:  # only the candidates: every value at least the count-th largest
        ok = ok[size >= np.partition(size, len(size) - count)[len(size) - count]]
        size = np.abs(values[ok])
    order = np.lexsort((sigmas[ok], -size))
    return ok[order[:count]]


FEATURE_GAUGE_STEPS = 8  # gauge lengths tried per feature, geometric from the standard gauge to the feature's span
RING_SHARE_MAX = 0.45  # the longest ring template tried on a feature, of the ring (half the ring gauges nothing)


@dataclass(frozen=True)
class FeatureGauge:
    """One feature's local imperfection over gauges from the standard one up to its own span, at its peak target.

    Attributes
    ----------
    meridian_length_m, ring_length_m : (k,) ndarrays, m, the gauges tried along the meridian and the ring
    meridian, sigma_meridian : (k,) ndarrays, m, eq. L.1 along the meridian with each gauge (NaN: not determinable)
    slope_change, sigma_slope_change : (k,) ndarrays, rad, eq. L.2 with each meridian gauge
    ring, sigma_ring : (k,) ndarrays, m, eq. L.1 along the ring with each ring gauge
    """

    meridian_length_m: np.ndarray
    meridian: np.ndarray
    sigma_meridian: np.ndarray
    slope_change: np.ndarray
    sigma_slope_change: np.ndarray
    ring_length_m: np.ndarray
    ring: np.ndarray
    sigma_ring: np.ndarray


def gauge_lengths(standard_m: float, span_m: float, steps: int = FEATURE_GAUGE_STEPS) -> np.ndarray:
    """Gauges from ``standard_m`` up to ``span_m`` (geometric, ``steps`` of them; the standard alone where the
    feature is no longer than it), m."""
    if not span_m > standard_m:
        return np.array([float(standard_m)])
    return np.geomspace(float(standard_m), float(span_m), steps)


def _line_span(u_line: np.ndarray, u_members: np.ndarray, u_centre: float) -> float:
    """The gauge that reaches past a feature on both sides of its peak along one line: twice the farthest member's
    distance from the peak plus twice the line's median target spacing (both ends on the shell beyond the
    feature), in the units of ``u``."""
    spacing = float(np.median(np.diff(np.sort(u_line)))) if len(u_line) > 1 else 0.0
    return 2.0 * float(np.max(np.abs(u_members - u_centre), initial=0.0)) + 2.0 * spacing


def _centre_gauge(u_line: np.ndarray, on: np.ndarray, centre: int, u_c: float, half: float, mpu: float,
                  period: float | None, line: str) -> LineGauge:
    """The :class:`LineGauge` of the one target ``centre`` (a single row; idx into the targets), its ends'
    brackets found by binary search among the line's usable targets ``on`` (sorted by ``u_line``): the same
    brackets, spans and reasons as :func:`gauge_along_lines` gives that target, without gauging the whole line."""
    u, ids = u_line, on
    if period is not None:
        u, ids = np.concatenate([u_line - period, u_line, u_line + period]), np.tile(on, 3)
    t, span, inside, idx = np.zeros((1, 2)), np.full((1, 2), np.nan), np.zeros((1, 2), bool), [centre] * 5
    ok, gap = True, False
    for side, sign in ((0, -1.0), (1, 1.0)):
        end = u_c + sign * half
        pos = int(np.searchsorted(u, end, side="right"))
        if pos < 1 or pos >= len(u):
            ok = False
            continue
        below, above = pos - 1, pos
        width = u[above] - u[below]
        t[0, side] = (end - u[below]) / width
        span[0, side] = width * mpu
        idx[1 + 2 * side], idx[2 + 2 * side] = int(ids[below]), int(ids[above])
        inside[0, side] = (u[above] < u_c) if side == 0 else (u[below] > u_c)
        gap |= span[0, side] > 2 * half * mpu
    reason = (REASONS["edge"].format(line=line) if not ok else REASONS["gap"].format(line=line) if gap else None)
    if period is not None and half >= period / 4:
        reason = REASONS["short"]
    if reason is not None:
        idx = [centre] * 5
    return LineGauge(idx=np.array([idx]), t=t, span_m=span, inside=inside, reason=np.array([reason], dtype=object),
                     half_m=np.array([half * mpu]))


def _at_centre(on, u, metres_per_unit, usable, centre, halves, line, period, d):
    """Eq. L.1 and L.2 at target ``centre`` with each half-gauge of ``halves`` (units of ``u``), along its line
    ``on`` (the line's targets).  Returns idx (k, 5) into the targets, the chord weights (k, 5), the slope change
    (k,) and its weights (k, 5) (zero rows where not determinable)."""
    used = on[usable[on]] if usable[centre] else on[:0]
    order = np.argsort(u[used], kind="stable")
    u_line, ids = u[used][order], used[order]
    idx, chord, slope, slope_w = [], [], [], []
    for half in halves:
        if not len(ids):
            g = LineGauge(idx=np.full((1, 5), centre), t=np.zeros((1, 2)), span_m=np.full((1, 2), np.nan),
                          inside=np.zeros((1, 2), bool), reason=np.array([REASONS["excluded"]], dtype=object),
                          half_m=np.array([half * metres_per_unit[centre]]))
        else:
            g = _centre_gauge(u_line, ids, centre, u[centre], half, metres_per_unit[centre], period, line)
        local = LineGauge(idx=np.arange(5)[None], t=g.t, span_m=g.span_m, inside=g.inside, reason=g.reason,
                          half_m=g.half_m)  # on the five deviations alone, the centre's first
        value, w, _ = slope_weights(local, d[g.idx[0]])
        idx.append(g.idx[0])
        chord.append(g.chord_weights()[0])
        slope.append(value[0])
        slope_w.append(w[0])
    return np.array(idx), np.array(chord), np.array(slope), np.array(slope_w)


def _lines_of(key: np.ndarray) -> dict:
    """Every line's targets (ascending indices), by line key: one sort for all the features."""
    order = np.argsort(key, kind="stable")
    keys, start = np.unique(key[order], return_index=True)
    return {int(k): order[a:b] for k, a, b in zip(keys, start, np.r_[start[1:], len(order)])}


def feature_gauges(azimuth_deg: np.ndarray, height_m: np.ndarray, d_m: np.ndarray, usable: np.ndarray, r: float,
                   c: float, centre: int, members: np.ndarray, meridian_gauge_m: float, ring_gauge_m: float,
                   meridian_key: np.ndarray, ring_key: np.ndarray, variance_of) -> FeatureGauge:
    """One feature's local imperfection at its own size: :func:`features_gauged` for one feature."""
    return features_gauged(azimuth_deg, height_m, d_m, usable, r, c, [centre], [members], meridian_gauge_m,
                           ring_gauge_m, meridian_key, ring_key, variance_of)[0]


def features_gauged(azimuth_deg: np.ndarray, height_m: np.ndarray, d_m: np.ndarray, usable: np.ndarray, r: float,
                    c: float, centres, members, meridian_gauge_m: float, ring_gauge_m: float,
                    meridian_key: np.ndarray, ring_key: np.ndarray, variance_of) -> list[FeatureGauge]:
    """Features' local imperfections measured with gauges scaled to them (``docs/fit.md``, "Local imperfections").

    The standard gauge (EN 1993-1-6's ``l_gx``, 7.5 m on cet-iasi) sees only the middle of a feature much wider
    than itself: a bulge of 195 mm and 8 m Gaussian radius rises 20 mm over it and passes.  Here the gauge is
    centred on each feature's peak target and lengthened, in :data:`FEATURE_GAUGE_STEPS` geometric steps, from the
    standard gauge to the feature's span along that line (:func:`_line_span`: both ends beyond its farthest
    target, on the shell around it); eq. L.1 along the meridian and the ring and eq. L.2 along the meridian at
    each length, with their sigmas as in :func:`local_imperfections`.  The work per feature is on its two lines
    only, and the sigmas of all features are propagated together (three calls of ``variance_of``): 102 features
    of a million-target survey cost about a second.

    Parameters
    ----------
    azimuth_deg, height_m, d_m, usable, r, c, variance_of : as :func:`local_imperfections`
    centres : sequence of int, each feature's peak target
    members : sequence of int ndarrays, each feature's targets
    meridian_gauge_m, ring_gauge_m : float, m, the standard gauges (the shortest tried)
    meridian_key, ring_key : (n,) int ndarrays, the lines (:attr:`LocalImperfections.meridian_key`, ``ring_key``)

    Returns
    -------
    list of FeatureGauge, one per feature
    """
    if not len(centres):
        return []
    az, z = np.asarray(azimuth_deg, float), np.asarray(height_m, float)
    d, usable = np.asarray(d_m, float), np.asarray(usable, bool)
    s = meridian_arc(z, r, c)
    rho = hb.radius_at(z, r, c)
    metres_per_deg = np.radians(1.0) * rho
    meridians, rings = _lines_of(meridian_key), _lines_of(ring_key)
    metre_per_metre = np.ones(len(d))  # along a meridian u is in m already
    rows = {"m_idx": [], "m_w": [], "slope": [], "s_w": [], "r_idx": [], "r_w": []}
    lengths = []
    for centre, group in zip(centres, members):
        group = np.asarray(group, int)
        on = meridians[int(meridian_key[centre])]
        line = on[usable[on]]
        merid_lengths = gauge_lengths(meridian_gauge_m, _line_span(
            s[line], s[group[meridian_key[group] == meridian_key[centre]]], s[centre]))
        m_idx, m_w, slope, s_w = _at_centre(on, s, metre_per_metre, usable, centre, merid_lengths / 2,
                                             "meridian", None, d)
        ring = rings[int(ring_key[centre])]
        around = (az[ring] - az[centre] + 180.0) % 360.0 - 180.0  # deg from the peak along the ring
        inside = group[ring_key[group] == ring_key[centre]]
        span_deg = _line_span(around[usable[ring]], (az[inside] - az[centre] + 180.0) % 360.0 - 180.0, 0.0)
        longest = RING_SHARE_MAX * 2 * np.pi * rho[centre]  # a template shorter than half the ring (REASONS["short"])
        ring_lengths = gauge_lengths(ring_gauge_m, min(span_deg * metres_per_deg[centre], longest))
        r_idx, r_w, _, _ = _at_centre(ring, az, metres_per_deg, usable, centre,
                                      ring_lengths / 2 / metres_per_deg[centre], "ring", 360.0, d)
        for name, value in zip(rows, (m_idx, m_w, slope, s_w, r_idx, r_w)):
            rows[name].append(value)
        lengths.append((merid_lengths, ring_lengths))
    stack = {name: np.concatenate(v) for name, v in rows.items()}
    mv, ms = propagate(stack["m_idx"], stack["m_w"], d, variance_of)
    _, ss = propagate(stack["m_idx"], stack["s_w"], d, variance_of)
    rv, rs = propagate(stack["r_idx"], stack["r_w"], d, variance_of)
    nan = lambda v, ok: np.where(ok, v, np.nan)  # noqa: E731
    out, m0, r0 = [], 0, 0
    for merid_lengths, ring_lengths in lengths:
        m, rr = slice(m0, m0 + len(merid_lengths)), slice(r0, r0 + len(ring_lengths))
        m_ok, r_ok = stack["m_w"][m].any(axis=1), stack["r_w"][rr].any(axis=1)
        slope = stack["slope"][m]
        out.append(FeatureGauge(meridian_length_m=merid_lengths, meridian=nan(mv[m], m_ok),
                                sigma_meridian=nan(ms[m], m_ok), slope_change=slope,
                                sigma_slope_change=nan(ss[m], np.isfinite(slope)), ring_length_m=ring_lengths,
                                ring=nan(rv[rr], r_ok), sigma_ring=nan(rs[rr], r_ok)))
        m0, r0 = m0 + len(merid_lengths), r0 + len(ring_lengths)
    return out
