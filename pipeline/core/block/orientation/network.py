"""Initial values of the whole block: the best pair, then every station by resection, with block refinements.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ....errors import PipelineError
from .. import dlt, normals
from ...camera import geometry
from ..datum import choose_minimal_datum
from ..gauss_newton import Options, adjust
from ...camera.geometry import MIN_RAY_ANGLE
from .relative import pure_rotation, ray_angles, relative_orientation, relative_orientations, triangulate_two
from .resection import MIN_RESECTION_POINTS, reprojection_errors, resection, triangulate_rays

log = logging.getLogger("pipeline.orientation")

# median whitened image error of a consistently oriented block: about 1.2 with the a-priori sigma right;
# a wrong relative orientation gives tens to hundreds; unmodelled lens distortion a few
MAX_BLOCK_ERROR = 5.0
# a block refined at the tight tolerance with a median error beyond this (whitened) has errors the tolerance
# does not allow for (a lens not calibrated): with a wider tolerance to follow, the growth stops after eight
# stations and goes on at that one from there (at 152 photographs, growing on at the tight one cost 13 s before
# it failed), as does a block of such errors that fails at its last stations
UNMODELLED_ERROR = 3.0
# the best-ranked station pairs to grow the block from before giving up at a tolerance (docs/benchmarks.md: the
# DBAT camcal block is oriented or not by the rounding of the normal equations; 6 pairs help it, but every failing
# attempt grows the whole block, 22 s each at 152 photographs); a start that oriented most of the block and
# failed at its last stations is not followed by others at the same tolerance (the lens, not the start)
INITIAL_PAIRS = 3
# ... and only from a starting pair whose relative orientation explains at least this share of its common points:
# a lens not calibrated leaves the pair's geometry sound (1,253 of 1,253 inliers at 43 px of distortion on the
# digital block), a wrong interior orientation does not (7 of 73 with the principal distance ten times wrong on
# cet-iasi, where going on at the wide tolerance grew a block of the wrong shape: its distances then disagreed by
# a factor of four, and the message named the distances instead of the interior orientation)
WIDENING_PAIR_INLIERS = 0.5


@dataclass
class InitialValues:
    R: np.ndarray  # (m, 3, 3) computer-vision rotations
    C: np.ndarray  # (m, 3) projection centres
    X: np.ndarray  # (n, 3) points
    order: list  # station indices in the order they were oriented
    pair: tuple  # the initial pair
    known: np.ndarray  # (n,) points that could be intersected


def rotation_T(R):
    """T of eq. 2.1 from computer-vision rotations (rows right, down, forward)."""
    return np.stack([-R[..., 0, :], R[..., 1, :], -R[..., 2, :]], axis=-2)


MAX_ORIENTATION_POINTS = 5000  # points used to orient the stations; all are intersected afterwards
FAR_FROM_MEDIAN = 30.0  # before a refinement, a ray this many times the median error off is left out


def initial_values(obs, station_ids, point_ids, interior: np.ndarray, threshold_px: float,
                   seed: int = 0, wider_px: float | None = None) -> InitialValues:
    """Orient every station and intersect every point from image coordinates alone.

    Large blocks are oriented on a random subset of points (a few hundred per
    station are plenty for initial values); every point is then intersected
    with all of its rays from the oriented stations.  ``wider_px``: a wider
    tolerance to go on with when the block's median error exceeds
    :data:`UNMODELLED_ERROR` (after eight stations, or when it fails at its last
    stations): unmodelled lens distortion, not the start, so the growth continues
    from the stations oriented so far, without trying other starts.
    """
    n = len(point_ids)
    if n <= MAX_ORIENTATION_POINTS:
        return _initial_values(obs, station_ids, point_ids, interior, threshold_px, seed, wider_px)
    subset = _orientation_subset(obs, n, MAX_ORIENTATION_POINTS, np.random.default_rng(seed))
    sub_obs = obs.select(subset[obs.point_index])
    kept = np.flatnonzero(subset)
    remap = np.full(n, -1)
    remap[kept] = np.arange(len(kept))
    sub_obs = dataclasses.replace(sub_obs, point_index=remap[sub_obs.point_index])
    init = _initial_values(sub_obs, station_ids, point_ids[kept], interior, threshold_px, seed, wider_px)
    s_idx = obs.station_index
    p_idx = obs.point_index
    dirs = _unit_rays(obs, interior)
    X, known = _triangulate_all(init.order, init.R, init.C, dirs, s_idx, p_idx, n)
    return InitialValues(R=init.R, C=init.C, X=X, order=init.order, pair=init.pair, known=known)


def initial_values_from_poses(obs, interior: np.ndarray, R: np.ndarray, C: np.ndarray) -> InitialValues:
    """Every station from a known approximate pose (the measure stage's resections of the photographs on the
    targets' layout), every point intersected from all its rays.

    Parameters
    ----------
    obs : the block's image observations; interior : (m, 3) c, xp, yp (mm), the nominal values
    R : (m, 3, 3) computer-vision rotations (rows right, down, forward); C : (m, 3) projection centres
    """
    dirs = _unit_rays(obs, interior)
    m, n = len(R), int(obs.point_index.max()) + 1 if len(obs.point_index) else 0
    order = list(range(m))
    X, known = _triangulate_all(order, R, C, dirs, obs.station_index, obs.point_index, n)
    return InitialValues(R=np.asarray(R, float), C=np.asarray(C, float), X=X, order=order, pair=(0, 1), known=known)


def _orientation_subset(obs, n, budget, rng, per_station=300):
    """Points to orient on: those with the most rays first, and at least ``per_station`` of every station's."""
    p_idx = obs.point_index
    s_idx = obs.station_index
    score = np.bincount(p_idx, minlength=n) + rng.random(n)  # ray count, ties broken at random
    subset = np.zeros(n, bool)
    subset[np.argsort(-score)[:budget]] = True
    for s in np.unique(s_idx):
        pts = p_idx[s_idx == s]
        if subset[pts].sum() < per_station:
            subset[pts[np.argsort(-score[pts])[:per_station]]] = True
    return subset


def _unit_rays(obs, interior):
    s_idx = obs.station_index
    c = interior[:, 0][s_idx]
    u = (obs.xy[:, 0] - interior[:, 1][s_idx]) / c
    v = -(obs.xy[:, 1] - interior[:, 2][s_idx]) / c
    rays = np.column_stack([u, v, np.ones_like(u)])
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def _initial_values(obs, station_ids, point_ids, interior: np.ndarray, threshold_px: float,
                    seed: int = 0, wider_px: float | None = None) -> InitialValues:
    """Orient every station and triangulate every point from image coordinates alone.

    Parameters
    ----------
    obs : :class:`pipeline.core.block.adjustment.ImageObservations` (station_index, point_index, xy plate mm)
    interior : (m, 3) ndarray, c, xp, yp (mm) per station, the nominal values
    threshold_px : RANSAC inlier threshold in normalised image units
    wider_px : the threshold to go on with when the block's errors exceed :data:`UNMODELLED_ERROR`, or None
    """
    rng = np.random.default_rng(seed)
    m, n = len(station_ids), len(point_ids)
    s_idx = obs.station_index
    p_idx = obs.point_index
    c = interior[:, 0][s_idx]
    u = (obs.xy[:, 0] - interior[:, 1][s_idx]) / c
    v = -(obs.xy[:, 1] - interior[:, 2][s_idx]) / c
    rays = np.column_stack([u, v, np.ones_like(u)])
    dirs = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    by_station = [np.flatnonzero(s_idx == s) for s in range(m)]
    ray_of = [dict(zip(p_idx[o], o)) for o in by_station]

    sigma_n = threshold_px / 5
    attempts = []
    for pair in _ranked_pairs(by_station, p_idx, rays, threshold_px, rng, m)[:INITIAL_PAIRS]:
        s1, s2 = pair
        common = np.intersect1d(p_idx[by_station[s1]], p_idx[by_station[s2]])
        a = rays[[ray_of[s1][j] for j in common]]
        b = rays[[ray_of[s2][j] for j in common]]
        for R2, t2, inl in relative_orientations(a, b, threshold_px, rng):
            log.info("initial pair %s / %s: %d common points, %d inliers", station_ids[s1], station_ids[s2],
                     len(common), int(inl.sum()))
            grown = _grow(pair, R2, t2, obs, interior, rays, dirs, by_station, s_idx, p_idx, m, n, sigma_n,
                          threshold_px, rng, station_ids, widen_early=wider_px is not None)
            grown["closure"] = grown.get("closure") and inl.mean() >= WIDENING_PAIR_INLIERS
            attempts.append(grown)
            if grown["error"] is None and grown["median_error"] < MAX_BLOCK_ERROR:
                break
            if wider_px is not None and grown["closure"]:
                # the block's own errors beyond a calibrated camera's: the lens, not the start or a weak
                # station (whose pose a wide tolerance would let in wrong: then the caller starts again)
                if grown["median_error"] > UNMODELLED_ERROR:
                    log.warning("orientation with a tolerance of %.3g sigma stopped (%s); going on at %.3g sigma "
                                "from the %d stations oriented (lens not calibrated?)",
                                threshold_px / sigma_n, grown["error"], wider_px / sigma_n, len(grown["order"]))
                    resumed = _grow(pair, None, None, obs, interior, rays, dirs, by_station, s_idx, p_idx, m, n,
                                    wider_px / 5, wider_px, rng, station_ids, resume=grown)
                    if resumed["error"] is None and resumed["median_error"] < MAX_BLOCK_ERROR:
                        attempts.append(resumed)  # (its median error in the wider sigma: not ranked with others)
                break
            log.info("orientation from this pair failed (%s); trying another",
                     grown["error"] or f"median error {grown['median_error']:.1f} sigma")
        if attempts[-1]["error"] is None and attempts[-1]["median_error"] < MAX_BLOCK_ERROR:
            break
        if wider_px is not None and attempts[-1].get("closure"):  # another start would end the same way
            break
    complete = [g for g in attempts if g["error"] is None]
    if not complete:
        raise _orientation_failure(attempts)
    best = min(complete, key=lambda g: g["median_error"])
    if not best["median_error"] < MAX_BLOCK_ERROR:
        raise PipelineError(f"the block cannot be oriented consistently from the images (best median error "
                            f"{best['median_error']:.1f} sigma); check the interior orientation and the sigmas",
                            file="observations.csv")
    known, X = best["known"], best["X"]
    if not known.all():  # points whose only other ray looked bad: intersect with all rays; the adjustment tests them
        X_all, known_all = _triangulate_all(best["order"], best["R"], best["C"], dirs, s_idx, p_idx, n)
        X[~known] = X_all[~known]
        known = known | known_all
    missing = np.flatnonzero(~known)
    if len(missing):
        log.warning("%d point(s) cannot be intersected (rays meeting at less than %.0f degrees, e.g. seen from "
                    "one camera site only) and are left out; first: '%s'", len(missing),
                    np.degrees(MIN_RAY_ANGLE), point_ids[missing[0]])
    return InitialValues(R=best["R"], C=best["C"], X=X, order=best["order"], pair=best["pair"], known=known)


def _orientation_failure(attempts) -> PipelineError:
    """The error of a block no start oriented: the station every start stopped at, when they agree on one;
    the block as a whole when each stopped at another (a wrong interior orientation fails so: with the
    principal distance ten times wrong, cet-iasi's starts stopped at three different stations)."""
    stopped = {g["error"].value for g in attempts}
    furthest = max(attempts, key=lambda g: len(g["order"]))
    if len(stopped) == 1 or None in stopped:
        return furthest["error"]
    names = ", ".join(f"'{v}'" for v in sorted(stopped))
    return PipelineError(f"the block cannot be oriented consistently from the images (each start stopped at "
                         f"another station: {names}; the furthest: {furthest['error'].message}); check the "
                         "interior orientation and the sigmas", file="observations.csv")


def _grow(pair, R2, t2, obs, interior, rays, dirs, by_station, s_idx, p_idx, m, n, sigma_n, threshold_px, rng,
          station_ids, resume=None, widen_early=False):
    """Orient the block outwards from a relatively oriented pair; checked after eight stations.

    ``resume``: a result of this function that stopped with errors beyond :data:`UNMODELLED_ERROR`; the
    growth goes on from its oriented stations (refined again at this ``sigma_n``, every ray back in)
    instead of the pair.
    ``widen_early``: a wider tolerance follows, so a block beyond :data:`UNMODELLED_ERROR` stops here.
    """
    bad = np.zeros(len(s_idx), bool)  # rays found far off by a block refinement: kept out of intersections
    common = _common_points(s_idx, p_idx, m, n)
    if resume is None:
        s1, s2 = pair
        R = np.full((m, 3, 3), np.nan)
        C = np.full((m, 3), np.nan)
        R[s1], C[s1] = np.eye(3), np.zeros(3)
        R[s2], C[s2] = R2, -R2.T @ t2
        oriented = [s1, s2]
        next_refinement = 4
    else:
        R, C, oriented = resume["R"].copy(), resume["C"].copy(), list(resume["order"])
        next_refinement = 2 * len(oriented)
    X, known = _triangulate_all(oriented, R, C, dirs, s_idx, p_idx, n)
    R, C, X, median_error = refine_block(oriented, R, C, X, known, obs, interior, sigma_n, bad)
    if resume is not None:
        X, known = _keep_refined(X, known, oriented, R, C, dirs, s_idx, p_idx, n, bad)
    result = {"pair": pair, "error": None}
    postponed = {}  # station -> number of known points at its failed resection
    while len(oriented) < m:
        todo = [s for s in range(m) if s not in oriented]
        counts = [int(known[p_idx[by_station[s]]].sum()) for s in todo]
        counts = [-1 if postponed.get(s, -1) >= k else k for s, k in zip(todo, counts)]
        best = int(np.argmax(counts))
        s = todo[best]
        if counts[best] < MIN_RESECTION_POINTS:
            if counts[best] == -1:
                s = next(iter(postponed))
                # most of the block agrees and a station does not fit it: the tolerance, not the start
                result["closure"] = len(oriented) >= max(8, m // 2)
                result["error"] = PipelineError(
                    f"station '{station_ids[s]}' cannot be oriented: no pose fits its {postponed[s]} "
                    "intersected points", file="observations.csv", column="station", value=station_ids[s])
                break
            result["error"] = PipelineError(
                f"station '{station_ids[s]}' cannot be oriented: it shares only {counts[best]} intersected "
                "point(s) with the oriented stations (6 needed)", file="observations.csv", column="station",
                value=station_ids[s])
            break
        o = by_station[s]
        sel = known[p_idx[o]]
        shared = [(common[s, t], t) for t in oriented]
        guesses = [(R[t], C[t]) for _, t in sorted(shared, reverse=True)[:3]]
        Rs, Cs, inliers, cond = resection(rays[o][sel], X[p_idx[o][sel]], 3 * threshold_px, rng,
                                          guesses=guesses)
        # approximate points carry the orientation's own errors: a right pose fits them to some 5 to 10
        # sigma, a wrong one to hundreds
        fit = np.median(reprojection_errors(Rs, Cs, X[p_idx[o][sel]], rays[o][sel])) / sigma_n
        if fit > max(20.0, 5.0 * median_error):  # (median_error: of the block so far, whitened)
            postponed[s] = int(sel.sum())  # try again when more of its points are known
            continue
        postponed.pop(s, None)
        R[s], C[s] = Rs, Cs
        oriented.append(s)
        X, known = _triangulate_all(oriented, R, C, dirs, s_idx, p_idx, n, bad)
        if len(oriented) >= next_refinement or len(oriented) == m:
            R, C, X, median_error = refine_block(oriented, R, C, X, known, obs, interior, sigma_n, bad)
            X, known = _keep_refined(X, known, oriented, R, C, dirs, s_idx, p_idx, n, bad)
            next_refinement = 2 * len(oriented)
            if len(oriented) >= min(8, m) and median_error > MAX_BLOCK_ERROR:
                break  # this start does not lead to a consistent block
            if widen_early and len(oriented) >= min(8, m) and median_error > UNMODELLED_ERROR:
                result["closure"] = True  # the tolerance, not the start: go on at the wider one
                result["error"] = PipelineError(f"median image error {median_error:.1f} sigma after "
                                                f"{len(oriented)} stations", file="observations.csv")
                break
    result |= {"R": R, "C": C, "X": X, "known": known, "order": oriented, "median_error": median_error}
    return result


def _common_points(s_idx, p_idx, m, n):
    """(m, m) int ndarray: how many points every two stations share."""
    seen = sp.csr_matrix((np.ones(len(s_idx)), (s_idx, p_idx)), shape=(m, n))
    seen.data[:] = 1.0  # a point twice on a station counts once
    return np.rint((seen @ seen.T).toarray()).astype(np.int64)


def _keep_refined(X, known, oriented, R, C, dirs, s_idx, p_idx, n, bad):
    """Points of the refined block, and fresh intersections for the rest (without the bad rays)."""
    X_new, known_new = _triangulate_all(oriented, R, C, dirs, s_idx, p_idx, n, bad)
    X_new[known] = X[known]
    return X_new, known | known_new


def refine_block(oriented, R, C, X, known, obs, interior, sigma_n, bad, iterations=4):
    """A few iterations of the block adjustment over the oriented stations and the known points.

    Keeps the incremental orientation from drifting (a relative orientation close
    to a critical surface bends the model; resections inherit the bend).  Uses the
    DLT adjustment of :mod:`pipeline.core.block.gauss_newton` with a minimal datum; gross errors
    are not tested here, only damped: rays more than :data:`FAR_FROM_MEDIAN` times the median error
    (and 20 sigma) off before the first pass are left out of it, and rays more than 20 sigma off after
    the first pass out of the second.
    """
    oriented = np.asarray(sorted(oriented))
    s_idx = obs.station_index
    p_idx = obs.point_index
    use = np.isin(s_idx, oriented) & known[p_idx]
    pts = np.unique(p_idx[use])
    if len(pts) < 7:
        return R, C, X, np.inf
    c0 = float(np.median(interior[:, 0]))
    shift = X[pts].mean(0)  # the DLT needs the origin away from every projection centre (eq. 2.3)
    X, C = X - shift, C - shift
    norm = dlt.Normalisation.from_points(X[pts], c0)
    T = rotation_T(R[oriented])
    inner = interior
    a = np.stack([geometry.dlt_from_physical(T[k], C[i], *inner[i]) for k, i in enumerate(oriented)])
    station_map = np.full(len(R), -1)
    station_map[oriented] = np.arange(len(oriented))
    point_map = np.full(len(X), -1)
    point_map[pts] = np.arange(len(pts))
    xy = obs.xy / c0
    use &= ~bad
    # a ray far beyond the others before the first pass (a gross error of millimetres) would pull it apart
    sel = np.flatnonzero(use)
    xy0, _ = dlt.project(a[station_map[s_idx[sel]]], X[p_idx[sel]])
    err0 = np.linalg.norm(xy0 - obs.xy[sel], axis=1) / (sigma_n * c0)
    far = sel[~(err0 <= max(20.0, FAR_FROM_MEDIAN * float(np.median(err0))))]
    use[far] = False
    bad[far] = True
    for rnd in range(2):
        sel = np.flatnonzero(use)
        rays = np.bincount(point_map[p_idx[sel]], minlength=len(pts))
        sel = sel[rays[point_map[p_idx[sel]]] >= 2]
        sub_pts = np.unique(point_map[p_idx[sel]])
        if len(sub_pts) < 7:  # the first pass left (almost) every ray far off: it diverged
            return R, C + shift, X + shift, np.inf
        remap = np.full(len(pts), -1)
        remap[sub_pts] = np.arange(len(sub_pts))
        sig = np.full(len(sel), sigma_n)
        model = dlt.DLTModel(xy[sel], dlt.whitening(sig, sig, np.zeros(len(sel))), inner[oriented] / c0,
                             sigma_n / 1e4)
        topo = normals.Topology(station_map[s_idx[sel]], remap[point_map[p_idx[sel]]], len(oriented),
                                len(sub_pts), p=11)
        Xn = norm.points_to_normal(X[pts[sub_pts]])
        if not np.all(np.isfinite(Xn)) or not np.all(np.isfinite(a)):
            return R, C + shift, X + shift, np.inf  # a degenerate refinement (e.g. a planar field) diverged
        try:
            datum = choose_minimal_datum(Xn, np.arange(len(sub_pts)), fix_scale=True)
            sol = adjust(model, norm.dlt_to_normal(a), Xn, np.zeros(0), topo, datum,
                                Options(max_iterations=iterations))
        except np.linalg.LinAlgError as exc:
            log.debug("block of %d stations not refined: %s", len(oriented), exc)
            return R, C + shift, X + shift, np.inf  # too weak to refine yet
        a = norm.dlt_from_normal(sol.params)
        X = X.copy()
        X[pts[sub_pts]] = norm.points_from_normal(sol.X)
        err = np.linalg.norm(sol.terms.r, axis=1)
        far = sel[err > 20]
        if rnd == 0 and len(far):
            use = use.copy()
            use[far] = False
            bad[far] = True  # updates the caller's mask
        else:
            break
    R, C = R.copy(), C.copy()
    for k, i in enumerate(oriented):
        phys = geometry.physical_from_dlt(a[k])
        T = phys["T"]
        R[i] = np.stack([-T[0], T[1], -T[2]])
        C[i] = phys["centre"]
    return R, C + shift, X + shift, float(np.median(err))


def _triangulate_all(oriented, R, C, dirs, s_idx, p_idx, n, bad=None):
    use = np.isin(s_idx, oriented)
    if bad is not None:
        use &= ~bad
    world = np.einsum("nji,nj->ni", R[s_idx[use]], dirs[use])  # R^T d
    return triangulate_rays(C[s_idx[use]], world, p_idx[use], n)


def _ranked_pairs(by_station, p_idx, rays, threshold, rng, m, candidates=6):
    """Station pairs with many common points and strong intersection angles, best first."""
    sets = [set(p_idx[o]) for o in by_station]
    scored = []
    for i in range(m):
        for j in range(i + 1, m):
            k = len(sets[i] & sets[j])
            if k >= 12:
                scored.append((k, i, j))
    if not scored:
        raise PipelineError("no two stations share 12 points: the block cannot be oriented",
                            file="observations.csv")
    scored.sort(reverse=True)
    ranked = []
    ray_of = {}
    for k, i, j in scored:
        if len(ranked) >= candidates:
            break
        for s in (i, j):
            if s not in ray_of:
                ray_of[s] = dict(zip(p_idx[by_station[s]], by_station[s]))
        common = sorted(sets[i] & sets[j])
        a = rays[[ray_of[i][q] for q in common]]
        b = rays[[ray_of[j][q] for q in common]]
        if pure_rotation(a, b, threshold):
            continue  # plates exposed from one site: no base, no relative orientation
        R, t, inl = relative_orientation(a, b, threshold, rng, iterations=40, refine=False)
        X = triangulate_two(np.eye(3), np.zeros(3), R, t, a[inl], b[inl])
        angle = np.median(ray_angles(np.zeros(3), -R.T @ t, X)) if inl.sum() else 0.0
        ranked.append((inl.sum() * min(angle, np.radians(15.0)), (i, j)))
    if not ranked:
        raise PipelineError("no two stations with common points are exposed from different places: the "
                            "block cannot be oriented", file="observations.csv")
    ranked.sort(key=lambda r: -r[0])
    return [pair for _, pair in ranked]
