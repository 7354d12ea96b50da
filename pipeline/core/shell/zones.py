"""Neighbours on the shell: the test that finds isolated targets off it, and the zones of deformation.

A deformation of the shell is coherent: neighbouring targets deviate together. A target off the
shell (on a platform, a surviving blunder) disagrees with the targets around it. So both the
exclusion from the fit and the report of deformations look at a target's neighbours on the shell,
never at the distribution of all deviations.

* :func:`shell_neighbours`: the :data:`NEIGHBOURS` nearest targets of every target, found among
  the targets' foot points on the fitted surface (a 3-D k-d tree: no seam at azimuth 0, and a
  target off the shell has the neighbours of its place on the shell).
* :func:`local_test`: a target's deviation against the median of its neighbours' (the local
  estimate), tested with both sigmas at ``k`` sigma, against a gross floor, and for coherence.
* :func:`exclusion_reasons`: one sentence per excluded target.
* :func:`connected_groups`: targets of one sign connected through their neighbours (the zones of
  deformation are found with it, :mod:`pipeline.core.shell.reference`, and so are the report's groups).
* :func:`deformation_zones`: the zones numbered, each described (place, extent, peak, centre).

The paper excludes nothing (CONFORM fits all 932 points, section 5, and lists their deviations
d_j, eq. 4.14); this module decides which targets are not on the shell at all. The deviations it
works on are the exact orthogonal distances of :func:`pipeline.core.shell.hyperboloid.orthogonal_distance`.
The rule, its numbers and why: ``docs/fit.md``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import csr_matrix
from scipy.spatial import cKDTree

from . import hyperboloid as hb
from . import zone_kernels

NEIGHBOURS = 8  # the ring of targets around one on a grid of meridians and rings
MAD_TO_SIGMA = 1.4826
MEDIAN_VARIANCE = np.pi / 2  # var(median of m) = pi/2 sigma^2 / m (normal, large m; above it for m = 8)
GROSS_FLOOR = 8.0  # the floor: multiples of the robust scale 1.4826 MAD of the local residuals
COHERENT_FRACTION = 1.0 / 3.0  # a neighbour deviates the same way: same sign, a third of the size or more
COHERENT_NEIGHBOURS = 3  # that many such neighbours make a target part of a coherent group
ZONE_SIGMA = 3.0  # |d| beyond 3 sigma_d makes a target part of a zone
ZONE_MIN_TARGETS = 3  # at least this many connected targets make a zone
PEAK_PROMINENCE_SIGMA = 3.0  # a peak standing above its saddle by more than this (of the difference) is its own zone
QUERY_CHUNK = 65_536  # targets per k-d tree query


def shell_neighbours(X: np.ndarray, params: np.ndarray, k: int = NEIGHBOURS) -> np.ndarray:
    """The ``k`` nearest targets of every target on the fitted shell, itself first.

    The targets are moved along the horizontal radius onto the surface (``rho = r sqrt(1 + z^2 /
    c^2)`` at their height ``z``), and the neighbours found among these foot points with a k-d tree
    queried in its own leaf order (points close in space are queried together) on every core: about
    2 s for 1,000,000 targets on one core.

    Parameters
    ----------
    X : (n, 3) ndarray, m
    params : (7,) ndarray, the fitted surface (:attr:`pipeline.core.shell.hyperboloid.Fit.params`)
    k : int, neighbours per target

    Returns
    -------
    (n, min(k + 1, n)) int ndarray: row i the indices of target i (column 0, unless targets
    coincide) and of its nearest neighbours, nearest first
    """
    S = np.asarray(X, float) - params[0:3]
    axis = hb.axis_direction(params[5], params[6])
    z = S @ axis
    horizontal = S - z[:, None] * axis
    rho = np.linalg.norm(horizontal, axis=1)
    scale = np.divide(hb.radius_at(z, params[3], params[4]), rho, out=np.ones_like(rho), where=rho > 0)
    foot = horizontal * scale[:, None] + z[:, None] * axis
    tree = cKDTree(foot, leafsize=32, balanced_tree=False, compact_nodes=False)
    order = tree.indices
    m = min(k + 1, len(foot))
    neighbours = np.empty((len(foot), m), np.int32 if len(foot) < 2 ** 31 else np.int64)
    for lo in range(0, len(foot), QUERY_CHUNK):  # small result buffers, reused
        rows = order[lo:lo + QUERY_CHUNK]
        neighbours[rows] = tree.query(foot[rows], k=m, workers=-1)[1].reshape(len(rows), m)
    return neighbours


@dataclass(frozen=True)
class LocalTest:
    """Every target's deviation against the median of its neighbours' (:func:`local_test`).

    Attributes
    ----------
    count : (n,) int ndarray, neighbours used (those on the shell, not the target itself)
    median : (n,) ndarray, m, the median of their deviations (NaN without neighbours)
    residual : (n,) ndarray, m, ``d - median``
    sigma : (n,) ndarray, m, ``sqrt(sigma_d^2 + sigma_median^2)``
    statistic : (n,) ndarray, ``|residual| / sigma`` (NaN without neighbours)
    coherent : (n,) int ndarray, neighbours that deviate the same way (same sign, at least
        :data:`COHERENT_FRACTION` of the target's deviation)
    fails : (n,) bool ndarray, isolated: beyond ``k`` sigma, beyond the floor, not coherent
    robust_scale : float, m, 1.4826 MAD of the residuals of the targets on the shell
    floor : float, m, :data:`GROSS_FLOOR` times ``robust_scale``
    k : float, the test's sigma level
    """

    count: np.ndarray
    median: np.ndarray
    residual: np.ndarray
    sigma: np.ndarray
    statistic: np.ndarray
    coherent: np.ndarray
    fails: np.ndarray
    robust_scale: float
    floor: float
    k: float


def _neighbour_values(neighbours: np.ndarray, keep: np.ndarray, d: np.ndarray, sigma: np.ndarray):
    """Sorted deviations (n, m) of each target's neighbours on the shell (NaN padded at the end),
    their count (n,), and the sum of their sigma^2 (n,). In place where it can: on 1,000,000
    targets every (n, m) temporary costs a tenth of a second."""
    invalid = neighbours == np.arange(len(neighbours))[:, None]
    if not keep.all():
        invalid |= ~keep[neighbours]
    count = neighbours.shape[1] - invalid.sum(axis=1)
    variance = (sigma ** 2)[neighbours]
    variance[invalid] = 0.0
    values = d[neighbours]
    values[invalid] = np.nan
    values.sort(axis=1)  # NaN last
    return values, count, variance.sum(axis=1)


def local_test(d: np.ndarray, sigma: np.ndarray, neighbours: np.ndarray, keep: np.ndarray,
               k: float) -> LocalTest:
    """The neighbour test: is a target off the shell, alone against the targets around it?

    ``r = d - median(d_j)`` over its neighbours j on the shell (those in ``keep``, not itself); the
    median's sigma ``sqrt(pi/2 sum sigma_j^2) / m`` for m neighbours. A target fails when all three
    hold:

    1. ``|r| > k sqrt(sigma_d^2 + sigma_median^2)`` (the stated sigmas);
    2. ``|r| > GROSS_FLOOR x 1.4826 MAD(r)`` over the targets on the shell (the scatter seen, so
       that optimistic sigmas never let ordinary noise exclude);
    3. fewer than :data:`COHERENT_NEIGHBOURS` of its neighbours deviate the same way (same sign
       as d, at least :data:`COHERENT_FRACTION` of ``|d|``): a target in a coherent group stays.

    Parameters
    ----------
    d : (n,) ndarray, m, deviations from the fitted surface, outward positive
    sigma : (n,) ndarray, m, their sigmas
    neighbours : (n, m) int ndarray, :func:`shell_neighbours`
    keep : (n,) bool ndarray, the targets on the shell (the local estimates use these only)
    k : float, sigma level of condition 1 (``np.inf``: nobody fails)

    Returns
    -------
    LocalTest
    """
    values, count, sum_var = _neighbour_values(neighbours, keep, d, sigma)
    rows = np.arange(len(d))
    lo, hi = np.maximum(count - 1, 0) // 2, np.maximum(count, 1) // 2
    median = np.where(count > 0, 0.5 * (values[rows, lo] + values[rows, hi]), np.nan)
    sigma_median = np.sqrt(MEDIAN_VARIANCE * sum_var) / np.maximum(count, 1)
    residual = d - median
    total = np.sqrt(sigma ** 2 + sigma_median ** 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        statistic = np.abs(residual) / total
    tested = keep & (count > 0)
    r_kept = residual[tested]
    scale = float(MAD_TO_SIGMA * np.median(np.abs(r_kept - np.median(r_kept)))) if tested.any() else 0.0
    third = (COHERENT_FRACTION * np.abs(d))[:, None]  # the same way: sign(d) d_j >= |d| / 3 (NaN: never)
    coherent = np.where(d > 0, (values >= third).sum(axis=1), (values <= -third).sum(axis=1))
    with np.errstate(invalid="ignore"):
        fails = ((count > 0) & (statistic > k) & (np.abs(residual) > GROSS_FLOOR * scale)
                 & (coherent < COHERENT_NEIGHBOURS))
    return LocalTest(count=count, median=median, residual=residual, sigma=total, statistic=statistic,
                     coherent=coherent, fails=fails, robust_scale=scale, floor=GROSS_FLOOR * scale, k=float(k))


def rule_text(k: float) -> str:
    """The exclusion rule in one sentence (``shape.json`` ``outlier_test.rule``), for the level ``k``."""
    return (f"isolated targets only: d - median of its {NEIGHBOURS} nearest neighbours' d on the shell beyond "
            f"{k:g} sigma (its sigma_d and the median's) and beyond {GROSS_FLOOR:g} x 1.4826 x MAD (the median "
            f"absolute deviation, a spread that outliers do not inflate) of these local residuals, with fewer than {COHERENT_NEIGHBOURS} neighbours deviating the same way (same "
            f"sign, at least {COHERENT_FRACTION:.2g} of its deviation); in rounds, the worst first")


def exclusion_reasons(test: LocalTest, excluded: np.ndarray) -> np.ndarray:
    """One sentence per excluded target, None for the others.

    Parameters
    ----------
    test : LocalTest of the final fit
    excluded : (n,) bool ndarray

    Returns
    -------
    (n,) object ndarray of str or None, e.g. ``"isolated: 0.300 m outward of the median of its 8
    neighbours (61.2 sigma)"``
    """
    reasons = np.full(len(excluded), None, dtype=object)
    for i in np.flatnonzero(excluded):
        r = test.residual[i]
        reasons[i] = (f"isolated: {abs(r):.3f} m {'outward' if r > 0 else 'inward'} of the median of its "
                      f"{test.count[i]} neighbours ({test.statistic[i]:.1f} sigma)")
    return reasons


def _group_first(starts: np.ndarray, key: np.ndarray) -> np.ndarray:
    """Per group (members contiguous, groups beginning at ``starts``), the position of the member with
    the largest ``key`` (m,), the first of equals."""
    top = np.repeat(np.maximum.reduceat(key, starts), np.diff(np.r_[starts, len(key)]))
    hit = np.flatnonzero(key == top)
    group = np.searchsorted(starts, hit, side="right") - 1
    return hit[np.r_[True, group[1:] != group[:-1]]]


def _azimuth_spans(labels: np.ndarray, azimuth_deg: np.ndarray):
    """Per group, the shortest arc holding its azimuths: from, to, width (deg; from -> to increasing
    through 360 when from > to). ``labels`` (m,) sorted, ``azimuth_deg`` (m,)."""
    a = np.mod(azimuth_deg, 360.0)
    order = np.argsort(labels * 360.0 + a)  # by group, then azimuth
    lab, a = labels[order], a[order]
    starts = np.flatnonzero(np.r_[True, lab[1:] != lab[:-1]])
    group_start = np.repeat(starts, np.diff(np.r_[starts, len(a)]))
    is_last = np.r_[lab[1:] != lab[:-1], True]
    following = np.where(is_last, a[group_start] + 360.0, np.r_[a[1:], 0.0])
    widest = _group_first(starts, following - a)  # the largest gap of each group: the arc is the rest
    nxt = np.where(is_last[widest], group_start[widest], widest + 1)
    return a[nxt], a[widest], 360.0 - (following[widest] - a[widest])


def zone_records(members: np.ndarray, labels: np.ndarray, d, sigma, azimuth_deg, z, point_ids) -> list:
    """One dict per zone (:func:`deformation_zones`): targets, extent, peak, centre, sign.

    ``members`` (m,) the targets in zones, ``labels`` (m,) their zone numbers 1, 2, ..., sorted."""
    starts = np.flatnonzero(np.r_[True, labels[1:] != labels[:-1]])
    count = np.diff(np.r_[starts, len(labels)])
    dm, zm, am = d[members], z[members], azimuth_deg[members]
    w = np.abs(dm)
    peak = members[_group_first(starts, w)]
    theta = np.radians(am)
    centre_az = np.degrees(np.arctan2(np.add.reduceat(w * np.sin(theta), starts),
                                      np.add.reduceat(w * np.cos(theta), starts)))
    centre_z = np.add.reduceat(w * zm, starts) / np.add.reduceat(w, starts)
    span = _azimuth_spans(labels, am)
    columns = {"targets": count, "sign": np.sign(d[peak]).astype(int),
               "azimuth_from_deg": span[0], "azimuth_to_deg": span[1], "azimuth_extent_deg": span[2],
               "height_min_m": np.minimum.reduceat(zm, starts), "height_max_m": np.maximum.reduceat(zm, starts),
               "centre_azimuth_deg": np.mod(centre_az, 360.0), "centre_height_m": centre_z,
               "peak_point": np.asarray(point_ids)[peak].astype(str), "peak_deviation_mm": d[peak] * 1e3,
               "peak_sigma_mm": sigma[peak] * 1e3, "peak_azimuth_deg": azimuth_deg[peak], "peak_height_m": z[peak],
               "mean_deviation_mm": np.add.reduceat(dm, starts) / count * 1e3}
    records = []
    for i in range(len(starts)):
        row = {name: values[i].item() for name, values in columns.items()}
        row["kind"] = "bulge (outward)" if row["sign"] > 0 else "dent (inward)"
        records.append({"zone": i + 1} | row)
    return records


def group_labels(member: np.ndarray, sign: np.ndarray, neighbours: np.ndarray) -> np.ndarray:
    """(n,) int: the connected group of every ``member`` target (0, 1, ...; -1 for the others); two of one sign
    are connected when either is among the other's neighbours (:func:`shell_neighbours`); numbered in the order of
    each group's first target (a compiled union-find, :func:`zone_kernels.connected_labels`: scipy's
    connected_components over a graph of the links took twice as long, most of it building the graph)."""
    index = np.flatnonzero(member).astype(np.int64)
    return zone_kernels.connected_labels(index, np.asarray(sign, float), np.ascontiguousarray(neighbours), len(member))


def split_at_peaks(labels: np.ndarray, value: np.ndarray, sigma: np.ndarray, neighbours: np.ndarray,
                   prominence_sigma: float = PEAK_PROMINENCE_SIGMA) -> np.ndarray:
    """The groups of :func:`group_labels` split where they hold separate peaks: two dents joined by a ridge above
    the grouping level are two features, not one.

    Every target climbs to its neighbour of the group with the largest ``|value|`` until none is larger: its peak
    (steepest ascent on the neighbour graph). Basins whose peaks are joined by a saddle (the largest of the
    smaller ``|value|`` of two neighbouring targets of different basins) are merged, the highest saddles first,
    unless the lower peak stands above the saddle by more than ``prominence_sigma`` times ``sqrt(2)`` times its
    sigma (the difference of two values): a peak that does not stand out from its saddle is the noise on one
    feature's flank.

    Parameters
    ----------
    labels : (n,) int ndarray, the groups (-1: in none), :func:`group_labels`
    value, sigma : (n,) ndarrays, the value grouped (a deviation, a displacement) and its sigma, one unit
    neighbours : (n, m) int ndarray, :func:`shell_neighbours`

    Returns
    -------
    (n,) int ndarray: the groups after the split (-1 kept), numbered 0, 1, ...
    """
    index = np.flatnonzero(labels >= 0)
    out = np.full(len(labels), -1, np.int64)
    if not len(index):
        return out
    a = np.abs(np.nan_to_num(np.asarray(value, float)))
    nb = neighbours[index]
    same = (labels[nb] == labels[index][:, None]) & (nb != index[:, None])
    score = np.where(same, a[nb], -np.inf)
    best = nb[np.arange(len(index)), np.argmax(score, axis=1)]
    parent = np.arange(len(labels))
    climbs = score.max(axis=1) > a[index]
    parent[index[climbs]] = best[climbs]
    while True:  # pointer jumping to every target's peak
        nxt = parent[parent]
        if np.array_equal(nxt, parent):
            break
        parent = nxt
    root, neighbour_root = parent[index], parent[nb]
    # the saddle of every pair of neighbouring basins: the largest of the smaller |value| across their border,
    # pairs in the order of (lower basin, higher basin), each named by one integer key for the sort
    i, j = np.nonzero(same & (neighbour_root != root[:, None]))
    ri, rj = root[i], neighbour_root[i, j]
    n = len(labels)
    key = np.minimum(ri, rj).astype(np.int64) * n + np.maximum(ri, rj)
    across = np.minimum(a[index[i]], a[nb[i, j]])
    order = np.argsort(key, kind="stable")
    key, across = key[order], across[order]
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]]) if len(key) else np.zeros(0, np.int64)
    saddle = np.maximum.reduceat(across, starts) if len(key) else np.zeros(0)
    lower, higher = key[starts] // n, key[starts] % n
    highest = np.argsort(-saddle, kind="stable")
    top = np.arange(n, dtype=np.int64)  # union-find: basin (its peak's index) -> its merged feature's
    limit = prominence_sigma * np.sqrt(2.0) * np.asarray(sigma, float)
    zone_kernels.merge_at_saddles(top, lower[highest], higher[highest], saddle[highest], a, limit)
    basins, basin_of = np.unique(root, return_inverse=True)  # one find per basin, not per target
    feature = zone_kernels.features_of(top, basins.astype(np.int64))[basin_of]
    _, out[index] = np.unique(feature, return_inverse=True)
    return out


def split_groups(labels: np.ndarray, keep: np.ndarray | None = None) -> list[np.ndarray]:
    """The target indices (ascending) of every group of :func:`group_labels` (those with ``keep[label]``)."""
    index = np.flatnonzero(labels >= 0)
    if keep is not None:
        index = index[keep[labels[index]]]
    order = index[np.argsort(labels[index], kind="stable")]
    starts = np.flatnonzero(np.r_[True, labels[order][1:] != labels[order][:-1]]) if len(order) else []
    return [np.sort(g) for g in np.split(order, starts[1:])] if len(order) else []


def connected_groups(member: np.ndarray, sign: np.ndarray, neighbours: np.ndarray) -> list[np.ndarray]:
    """Connected groups of the ``member`` targets: two of one sign are connected when either is among the
    other's neighbours.

    Parameters
    ----------
    member : (n,) bool ndarray, the targets to group
    sign : (n,) ndarray, the sign of each target's value (+1, -1): groups never mix signs
    neighbours : (n, m) int ndarray, :func:`shell_neighbours`

    Returns
    -------
    list of int ndarrays, the target indices of each group (ascending), in no particular order
    """
    return split_groups(group_labels(member, sign, neighbours))


def flagged_groups(value: np.ndarray, sigma: np.ndarray, above: np.ndarray, possibly: np.ndarray, resolved: bool,
                   neighbours: np.ndarray, keep: np.ndarray):
    """The groups of targets above a limit or possibly above it, connected by sign (:func:`connected_groups`).

    A target possibly above counts only where the limit is ``resolved`` (the survey can check it) and its
    value is significant at :data:`ZONE_SIGMA` sigma: a value within 3 sigma of zero that is possibly above is
    one the survey tells neither from zero nor from the limit, and among hundreds of targets chance alone makes
    a few dozen such (they are ``undecided``).  Targets not in ``keep`` (excluded from the fit) are in no group.

    Returns
    -------
    groups : list of int ndarrays; above, possibly : (n,) bool, the flags that count; undecided : (n,) bool
    """
    with np.errstate(invalid="ignore"):
        significant = np.abs(value) > ZONE_SIGMA * sigma
    undecided = possibly & keep & ~(resolved & significant)
    above, possibly = above & keep, possibly & keep & resolved & significant
    return connected_groups(above | possibly, np.sign(np.nan_to_num(value)), neighbours), above, possibly, undecided


def mean_tests(groups: list[np.ndarray], values: np.ndarray, propagation) -> list[dict]:
    """Each group's mean value against its sigma with the errors its targets share (``propagation``, the values'
    :class:`pipeline.core.shell.correlated.Propagation`): ``targets``, ``mean_deviation_mm``, ``mean_sigma_mm``,
    ``statistic`` (their ratio).  A group whose mean is within a few of its sigma is a pattern of the network's
    errors (neighbouring targets that err together), not of the shell."""
    if not groups:
        return []
    rows = np.repeat(np.arange(len(groups)), [len(g) for g in groups])
    cols = np.concatenate(groups)
    W = csr_matrix((np.repeat([1.0 / len(g) for g in groups], [len(g) for g in groups]), (rows, cols)),
                   shape=(len(groups), len(values)))
    sd = np.sqrt(propagation.variances(W))
    mean = W @ np.nan_to_num(values)
    return [{"targets": int(len(g)), "mean_deviation_mm": float(m * 1e3), "mean_sigma_mm": float(s * 1e3),
             "statistic": float(abs(m) / s) if s > 0 else float("inf")} for g, m, s in zip(groups, mean, sd)]


def deformation_zones(groups: list[np.ndarray], d: np.ndarray, sigma: np.ndarray, azimuth_deg: np.ndarray,
                      z: np.ndarray, point_ids) -> tuple[np.ndarray, list]:
    """The zones of deformation, numbered 1, 2, ... by decreasing ``|peak|``, and each target's zone.

    Parameters
    ----------
    groups : list of int ndarrays, the targets of each zone (:func:`pipeline.core.shell.reference.reference_fit`)
    d, sigma : (n,) ndarrays, m, deviations from the best fit (outward positive) and their sigmas
    azimuth_deg : (n,) ndarray, deg, 0-360
    z : (n,) ndarray, m, heights along the axis from the throat
    point_ids : (n,) the targets' identifiers

    Returns
    -------
    zone : (n,) int ndarray, the zone of each target, -1 outside zones
    zones : list of dict, one per zone: ``zone``, ``targets``, ``sign`` (+1, -1), ``kind``,
        ``azimuth_from_deg``, ``azimuth_to_deg``, ``azimuth_extent_deg``, ``height_min_m``,
        ``height_max_m``, ``centre_azimuth_deg``, ``centre_height_m`` (weighted by ``|d|``),
        ``peak_point``, ``peak_deviation_mm``, ``peak_sigma_mm``, ``peak_azimuth_deg``,
        ``peak_height_m``, ``mean_deviation_mm``
    """
    zone = np.full(len(d), -1, np.int64)
    if not groups:
        return zone, []
    peaks = np.array([np.max(np.abs(d[g])) for g in groups])
    ordered = [groups[i] for i in np.argsort(-peaks, kind="stable")]
    members = np.concatenate(ordered)
    numbers = np.repeat(np.arange(1, len(ordered) + 1), [len(g) for g in ordered])
    zone[members] = numbers
    return zone, zone_records(members, numbers, d, sigma, azimuth_deg, z, point_ids)
