"""A photogrammetric block and its adjustment in rounds of blunder rejection, shared by the triangulate
stage (the DLT of section 2) and the calibrate stage (the self-calibration of section 3) as equals.

A :class:`Block` holds the image observations (station-major), the stations'
nominal interior orientation, the control and the distances, as arrays indexed
by station and point (:mod:`pipeline.io.blocks` builds it from the import
tables).  :func:`adjust_block` takes a block, its normalisation, an observation
model built for all its observations (:func:`dlt_model` here, or
:func:`pipeline.core.block.selfcal.selfcal_model`) and starting values, and returns a
:class:`BlockResult`: the final solution with its precision and test, which
observations were rejected in which round, and whether the rounds and the last
adjustment converged.

The rounds (data snooping, :mod:`pipeline.core.block.blunders`): adjust, test every
image point; reject, per point, the worst observation above the critical value
and above 1/25 of the round's largest statistic; drop points left without two
intersecting rays; adjust again.  When nothing fails, observations rejected
earlier that fit the final solution are re-admitted (twice at most).  Before round 1 a typing error of
millimetres is left out, and the distances and the control are checked against the images before and in
round 1 (:mod:`pipeline.core.block.consistency`, ``docs/refusals.md``); a numerical breakdown of a round is a
diagnosis (:mod:`pipeline.core.block.diagnosis`).
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field

import numpy as np

from ...errors import PipelineError
from ...progress import progress
from . import blunders, diagnosis, dlt, normals
from .consistency import check_control_fit, check_distances
from .intersection import leave_one_out, station_centres
from .datum import Datum, choose_minimal_datum, datum_part, inner_constraint_datum, shape_covariance
from .datum import shape_modes as datum_shape_modes
from .localise import localise, under_misfit
from .gauss_newton import Options, Solution, adjust, point_covariances, precision

log = logging.getLogger("pipeline.triangulate")

MIN_POINTS_PER_STATION = 6  # eleven DLT parameters need at least 6 points (eq. 2.2)
LEVEL_SHARE = 1 / 25  # each round examines the targets whose worst statistic is above this part of the largest
SPREAD_SHARE = 1 / 4  # ... and decides without a located error only for those above this part
MISFIT_DISTANCE_SHARE = 0.02  # in round 1 a distance contradicts the others only when this far off
# ... and before the adjustment, on the initial values, only when a factor of two off: one gross error in the
# images can put the initial values a quarter out, which the first adjustment mends
INITIAL_DISTANCE_SHARE = 1.0
FAR_FROM_START = 50.0  # an image point this many times the median miss from the initial values is gross ...
FAR_SHARE_OF_FORMAT = 0.05  # ... when it is also this share of the largest image radius off (5 mm on a plate)
FAR_DOMINANCE = 3.0  # ... and its target's other rays agree within this part of that share


@dataclass(frozen=True)
class ImageObservations:
    """Image measurements, one row per (station, point), station-major.

    station_index, point_index : (n,) int64 indices into the block's stations and points
    xy : (n, 2) plate coordinates, mm (x right, y up)
    sigma : (n, 2) a-priori sigma of x and y, mm; rho : (n,) their correlation
    """

    station_index: np.ndarray
    point_index: np.ndarray
    xy: np.ndarray
    sigma: np.ndarray
    rho: np.ndarray

    def __len__(self) -> int:
        return len(self.station_index)

    def select(self, rows) -> "ImageObservations":
        """The observations ``rows`` (boolean mask or indices)."""
        return ImageObservations(self.station_index[rows], self.point_index[rows], self.xy[rows],
                                 self.sigma[rows], self.rho[rows])


@dataclass(frozen=True)
class Block:
    """Everything an adjustment of the block starts from, as arrays.

    station_ids : (m,) text; point_ids : (n,) text, in order of first appearance
    obs : the image observations
    interior : (m, 3) nominal c, xp, yp per station, mm; station_camera : (m,) camera names
    control_index : (k,) point index of each control point; control_X, control_sigma : (k, 3), m
    distance_ends : (d, 2) point indices; distance, distance_sigma : (d,), m
    adjustment : the ``[adjustment]`` settings (constraint_weight, max_iterations, reject_blunders, alpha)
    """

    station_ids: np.ndarray
    point_ids: np.ndarray
    obs: ImageObservations
    interior: np.ndarray
    station_camera: np.ndarray
    control_index: np.ndarray
    control_X: np.ndarray
    control_sigma: np.ndarray
    distance_ends: np.ndarray
    distance: np.ndarray
    distance_sigma: np.ndarray
    adjustment: object

    @property
    def nominal_c(self) -> float:
        """The image unit of the normalisation: the median nominal principal distance, mm."""
        return float(np.median(self.interior[:, 0]))


@dataclass
class BlockResult:
    """An adjusted block (normalised units, :attr:`norm`) and the decisions of its rounds.

    active : (n_obs,) observations in the final adjustment; rejected_round : (n_obs,) the round that
    rejected each (0: never, or not intersectable from the start); reasons : (n_obs,) why each
    observation out of the adjustment is out ("" for those in it); undetermined : point index -> why
    the target could not be determined; used_points : indices of the points in the solution;
    test : the final round's test of every active observation (with the stations' variance factors);
    misfit : round 1's systematic misfit (:func:`pipeline.core.block.blunders.misfit`) or None; rounds :
    one record per round; rounds_exhausted : the rounds stopped at their limit with observations
    still failing.
    """

    solution: Solution
    norm: dlt.Normalisation
    model: object
    datum: Datum
    active: np.ndarray
    rejected_round: np.ndarray
    reasons: np.ndarray
    undetermined: dict
    used_points: np.ndarray
    test: blunders.TestStatistics
    misfit: dict | None
    critical: float
    rounds: list
    rounds_exhausted: bool


@dataclass
class _RoundState:
    """What the rounds have decided so far (observations in, the round that rejected each, reasons)."""

    active: np.ndarray
    rejected_round: np.ndarray
    reasons: np.ndarray
    undetermined: dict = field(default_factory=dict)
    readmitted: int = 0

    def reject(self, rows, rnd: int, reason):
        rows = np.asarray(rows, np.int64)
        self.active[rows] = False
        self.rejected_round[rows] = rnd
        self.reasons[rows] = reason


def normalisation(block: Block, X_m: np.ndarray) -> dlt.Normalisation:
    """Object centroid and scale of the intersected points, image unit the nominal c (:mod:`pipeline.core.block.dlt`)."""
    intersected = np.all(np.isfinite(X_m), axis=1)
    return dlt.Normalisation.from_points(X_m[intersected], block.nominal_c)


def datum_of(block: Block) -> Datum:
    """Control datum with three or more non-collinear control points, else a free network."""
    n = len(block.control_index)
    if n == 0:
        return Datum(kind="free", fix_scale=len(block.distance) == 0)
    P = block.control_X
    spread = np.linalg.svd(P - P.mean(0), compute_uv=False) if n >= 3 else np.zeros(3)
    if n < 3 or spread[1] < 1e-6 * max(spread[0], 1e-300):
        raise PipelineError(f"{n} control point(s) cannot define the datum (at least 3, not on one line, are "
                            "needed); remove control.csv for a free network", file="control.csv")
    return Datum(kind="control", fix_scale=False)


def model_inputs(block: Block, norm: dlt.Normalisation) -> dict:
    """The arguments every observation model of the block shares, in normalised units (all observations).

    Returns a dict with ``xy`` (n, 2), ``whiten`` (n, 2, 2), ``interior`` (m, 3), ``constraint_sigma``
    (eq. 2.10: ``sigma_ref / sqrt(k)``), ``control`` (point index, coordinates, whitening) or None and
    ``distances`` (ends a, b, distance, sigma) or None; point indices are the block's.
    """
    c0 = norm.c0
    obs = block.obs
    k = float(block.adjustment.constraint_weight)
    sigma_ref = float(np.median(obs.sigma[:, 0] / c0))
    control = None
    if len(block.control_index):
        Lc = np.zeros((len(block.control_index), 3, 3))
        Lc[:, [0, 1, 2], [0, 1, 2]] = 1.0 / (block.control_sigma / norm.scale)
        control = (block.control_index, norm.points_to_normal(block.control_X), Lc)
    distances = None
    if len(block.distance):
        distances = (block.distance_ends[:, 0], block.distance_ends[:, 1], block.distance / norm.scale,
                     block.distance_sigma / norm.scale)
    return {"xy": obs.xy / c0, "whiten": dlt.whitening(obs.sigma[:, 0] / c0, obs.sigma[:, 1] / c0, obs.rho),
            "interior": block.interior / c0, "constraint_sigma": sigma_ref / np.sqrt(k), "control": control,
            "distances": distances}


def dlt_model(block: Block, norm: dlt.Normalisation, which=(0, 1, 2, 3, 4)) -> dlt.DLTModel:
    """The DLT model of section 2 (eq. 2.6, constraints ``which`` of eq. 2.4) for all observations."""
    return dlt.DLTModel(which=which, **model_inputs(block, norm))


def _round_topology(block: Block, model, active: np.ndarray, point_map: np.ndarray, n_used: int):
    reduced = np.unique(np.concatenate(model.distances[:2])) if model.distances is not None else np.zeros(0, int)
    return normals.Topology(block.obs.station_index[active], point_map[block.obs.point_index[active]],
                            len(block.station_ids), n_used, p=model.p, g=model.g, reduced_points=reduced)


def _round_datum(block: Block, datum: Datum, model, X_used: np.ndarray) -> Datum:
    """A free network's minimal datum for this round's points (scale held when no distance is left)."""
    if datum.kind != "free":
        return datum
    scaled = model.distances is not None and len(model.distances[0]) > 0
    if len(block.distance) and not scaled:
        log.warning("no distance has both end points left in the block: the scale is arbitrary")
    return choose_minimal_datum(X_used, np.arange(len(X_used)), not scaled)


def _adjust_round(block: Block, model, datum: Datum, active: np.ndarray, a, X, extra, options: Options):
    """One round: the model of the active observations adjusted to convergence, with its precision.

    Returns the solution, the round's model and datum, the points in it and the map from the block's
    point indices to the round's (-1: not in it).
    """
    used_points = np.unique(block.obs.point_index[active])
    point_map = np.full(len(block.point_ids), -1, np.int64)
    point_map[used_points] = np.arange(len(used_points))
    round_model = model.restricted(active, point_map)
    topo = _round_topology(block, round_model, active, point_map, len(used_points))
    datum = _round_datum(block, datum, round_model, X[used_points])
    sol = adjust(round_model, a, X[used_points], extra, topo, datum, options)
    precision(sol, points=False)  # the leverages for the test; the point covariances of the last round only
    return sol, round_model, datum, used_points, point_map


def _reject_far_from_start(block: Block, state: _RoundState, a_mm: np.ndarray, X_m: np.ndarray,
                           is_control: np.ndarray):
    """Before round 1: a typing error of millimetres in an image coordinate is left out of round 1.

    A target is examined when one of its rays misses the starting values (their DLT) by more than
    :data:`FAR_FROM_START` times the median miss and by more than :data:`FAR_SHARE_OF_FORMAT` of the
    largest image radius; of its rays (three or more), the one whose leaving out makes the others agree
    (their misses below a third of that share, its own above the share) is the error.  Smaller gross
    errors are the rounds' to find, which they do better.  One such error bent the first adjustment so far
    (sigma0 26 and no convergence in 30 iterations for one plate coordinate 74 mm off) that the test could
    not find it and the distances' check blamed them; like every rejection it is given back at the end if
    it fits the final block.
    """
    rows = np.flatnonzero(state.active)
    obs = block.obs
    xy, _ = dlt.project(a_mm[obs.station_index[rows]], X_m[obs.point_index[rows]])
    miss_mm = np.linalg.norm(xy - obs.xy[rows], axis=1)
    miss = np.linalg.norm((xy - obs.xy[rows]) / obs.sigma[rows], axis=1)
    limit = FAR_FROM_START * max(float(np.median(miss)), 1.0)
    floor_mm = FAR_SHARE_OF_FORMAT * float(_image_radius(block).max())
    pts = obs.point_index[rows]
    rays = np.bincount(pts, minlength=len(block.point_ids))
    far = []
    for j in np.unique(pts[~((miss <= limit) | (miss_mm <= floor_mm))]):  # a few targets, if any
        if rays[j] < 3:  # two rays cannot tell which one is wrong: the rounds decide it (not determinable)
            continue
        row, own, others = leave_one_out(block, a_mm, rows[pts == j])
        if own > floor_mm and others < floor_mm / FAR_DOMINANCE:
            far.append(row)
    if far:
        state.reject(far, 1, f"gross before the adjustment: {floor_mm:.2g} mm or more from where the target's other "
                             "rays put it")
        _drop_lost_targets(block, state, is_control, 1, a_mm, X_m)
        log.info("%d image point(s) %.2g mm or more from where their targets' other rays put them left out of "
                 "round 1", len(far), floor_mm)


def _guarded_round(block: Block, model, datum: Datum, active: np.ndarray, a, X, extra, options: Options, norm,
                   rnd: int):
    """:func:`_adjust_round`, a numerical breakdown turned into the diagnosis of :mod:`pipeline.core.block.diagnosis`."""
    try:
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            out = _adjust_round(block, model, datum, active, a, X, extra, options)
    except np.linalg.LinAlgError as exc:
        raise diagnosis.singular_block(block, norm.points_from_normal(X), active, rnd, str(exc)) from None
    sol = out[0]
    if not (np.isfinite(sol.sigma0) and np.all(np.isfinite(sol.X)) and np.all(np.isfinite(sol.params))):
        raise diagnosis.singular_block(block, norm.points_from_normal(X), active, rnd, "values not finite")
    return out


def _image_radius(block: Block) -> np.ndarray:
    """(n_obs,) distance of every image point from its station's nominal principal point, mm."""
    pp = block.interior[block.obs.station_index, 1:3]
    return np.hypot(block.obs.xy[:, 0] - pp[:, 0], block.obs.xy[:, 1] - pp[:, 1])


def _reject_flagged(block, sol, model, norm, state, point_map, flagged, ts, alpha, is_control, rnd, misfit):
    """Reject what the flagged observations point at: the located gross error, or the whole target.

    A gross error spreads into the residuals of the observations it shares a station, a target or the
    scale with; so a decision that is not a located error (a target not determinable, the plain test's
    worst ray) is taken only for a target whose statistic is among the round's largest (at least
    :data:`SPREAD_SHARE` of the largest), and is otherwise left to the next round.
    """
    stat = ts.stat[np.searchsorted(np.flatnonzero(state.active), flagged)]
    if misfit is not None:  # a systematic misfit: no chi-square localisation, only the grossest go
        rows = under_misfit(block, sol, model, norm, state.active, point_map, flagged, ts.factors, is_control)
        state.reject(rows, rnd, "gross beyond the misfit: statistic above the largest expected in the block (of "
                                "its target's rays, the one without which the others agree best)")
        return
    decisions = localise(block, sol, model, norm, state.active, point_map, flagged, stat, ts.factors, alpha,
                         is_control)
    largest = dict(zip(block.obs.point_index[flagged], stat >= SPREAD_SHARE * ts.stat.max()))
    if not decisions.located and not any(largest[j] for j in decisions.undetermined) \
            and not any(largest[block.obs.point_index[row]] for row in decisions.reject):
        largest = dict.fromkeys(largest, True)  # nothing else to act on: the deferred decisions are the largest
    for row in decisions.reject:
        if row in decisions.located or largest[block.obs.point_index[row]]:
            state.reject([row], rnd, decisions.reasons[row])
    for j, reason in decisions.undetermined.items():
        if largest[j]:
            state.reject(decisions.rays[j], rnd, f"target not determinable: {reason}")
            state.undetermined[int(j)] = reason


def _drop_lost_targets(block, state, is_control, rnd, a, X):
    """Targets left with fewer than two rays, or rays too narrow, after a round's rejections."""
    before = state.active.copy()
    centres = station_centres(a)
    state.active = blunders.drop_unintersectable(block, state.active, is_control, state.rejected_round, rnd,
                                                 centres, X)
    lost = before & ~state.active
    state.reasons[lost] = "its target was left with fewer than two intersecting rays"
    for j in np.unique(block.obs.point_index[lost]):
        state.undetermined.setdefault(int(j), "fewer than two intersecting rays left after the rejections")
    check_stations(block, state.active)


def _first_round_checks(block, sol, ts, state, norm, X, X_initial, radius, camera, gross, alpha):
    """After round 1: the misfit test (returned, or None), and the distances and control against the block."""
    misfit = blunders.misfit(ts, radius[state.active], camera[block.obs.station_index[state.active]], alpha)
    # a lens not (yet) calibrated bends the block by up to about 1 %, whether or not round 1 shows it as
    # a misfit: only a distance wrong by more than that is evidence here; the stage judges the adjusted
    # distances in their sigmas at the end (pipeline.core.block.quality.check_scale)
    check_distances(block, norm.dlt_from_normal(sol.params), gross, MISFIT_DISTANCE_SHARE)
    # ... and so the control: with a misfit of the lens, only a control point off by more than that share of the
    # control's extent is evidence of a wrong coordinate (the calibrate stage, the lens modelled, holds the
    # control to its sigmas)
    check_control_fit(block, norm.points_from_normal(X), X_initial, alpha,
                      bend_share=MISFIT_DISTANCE_SHARE if misfit is not None else None)
    return misfit


def _readmit(block, sol, round_model, norm, state, point_map, ts, critical, misfit) -> bool:
    """Nothing fails: give back every rejected observation the final block accepts (twice at most).

    Returns True when observations came back (another round follows), False when the rounds end.
    """
    back = blunders.readmit(block, sol, round_model, norm, state.active, state.rejected_round, point_map,
                            ts.factors, critical)
    if not back.any() or state.readmitted >= 2 or misfit is not None:
        return False
    state.active |= back
    state.rejected_round[back], state.reasons[back] = 0, ""
    state.readmitted += 1
    return True


def adjust_block(block: Block, norm: dlt.Normalisation, model, a_mm: np.ndarray, X_m: np.ndarray,
                 extra: np.ndarray | None = None, quadratic_stop: bool = True, shape_modes: int = 0) -> BlockResult:
    """Adjust the block with rounds of blunder rejection (module docstring).

    Parameters
    ----------
    block : the block; norm : its normalisation (:func:`normalisation`)
    model : the observation model of all observations (:func:`dlt_model` or the self-calibration's)
    a_mm : (m, 11) starting DLT parameters, mm / m; X_m : (n, 3) starting points, m (NaN: not intersected,
        left out)
    extra : (g,) starting global parameters (normalised); quadratic_stop : see :class:`Options`
    shape_modes : how many modes of the shape covariance to find (:func:`pipeline.core.block.datum.shape_modes`)

    Returns
    -------
    BlockResult; a free network is moved to the datum of inner constraints over its points.
    """
    settings = block.adjustment
    extra = np.zeros(0) if extra is None else np.asarray(extra, float)
    options = Options(max_iterations=int(settings.max_iterations), alpha=float(settings.alpha),
                      quadratic_stop=quadratic_stop)
    a, X = norm.dlt_to_normal(a_mm), norm.points_to_normal(X_m)
    X_ref, X_initial = X.copy(), np.asarray(X_m, float)
    datum = datum_of(block)
    intersected = np.all(np.isfinite(X_m), axis=1)[block.obs.point_index]
    state = _RoundState(active=intersected.copy(), rejected_round=np.zeros(len(block.obs), np.int64),
                        reasons=np.where(intersected, "", "target not intersectable from the approximations"
                                         ).astype(object))
    is_control = np.isin(np.arange(len(block.point_ids)), block.control_index)
    if settings.reject_blunders:
        _reject_far_from_start(block, state, a_mm, X_m, is_control)
    critical = blunders.critical_value(options.alpha)
    gross = blunders.gross_level(options.alpha, len(block.obs))
    check_distances(block, a_mm, gross, INITIAL_DISTANCE_SHARE)  # a gross contradiction before it bends the block
    radius, camera = _image_radius(block), np.unique(block.station_camera, return_inverse=True)[1]
    rounds, exhausted, misfit, last = [], False, None, options.max_rounds + 1
    for rnd in progress(range(1, options.max_rounds + 2), "blunder rounds"):
        sol = None  # the previous round's terms and factorisation (400 MB at 500,000 observations) go first
        sol, round_model, datum, used_points, point_map = _guarded_round(block, model, datum, state.active, a, X,
                                                                         extra, options, norm, rnd)
        a, extra = sol.params, sol.extra
        X[used_points] = sol.X
        # the next round starts a step away and converges at this round's rate (gauss_newton.Options)
        options = dataclasses.replace(options, linear_rate=max(options.linear_rate, sol.linear_rate))
        ts = blunders.statistics(sol, block.obs.station_index[state.active], len(block.station_ids))
        rounds.append(_round_record(rnd, state, sol, ts))
        if not settings.reject_blunders or rnd >= last:
            break
        if rnd == 1:
            misfit = _first_round_checks(block, sol, ts, state, norm, X, X_initial, radius, camera, gross,
                                         options.alpha)
            last = 2 if misfit is not None else last
        if rnd > options.max_rounds:
            exhausted = True
            break
        level = blunders.gross_level(options.alpha, int(state.active.sum())) if misfit is not None else critical
        flag = blunders.worst_per_point(ts.stat, sol.topo.point) & (ts.stat > max(level, LEVEL_SHARE * ts.stat.max()))
        if not flag.any():
            if not _readmit(block, sol, round_model, norm, state, point_map, ts, critical, misfit):
                break
            continue
        _reject_flagged(block, sol, round_model, norm, state, point_map, np.flatnonzero(state.active)[flag], ts,
                        options.alpha, is_control, rnd, misfit)
        _drop_lost_targets(block, state, is_control, rnd, a, X)
    # the loop always ends on an adjustment of the active observations, with its precision and test
    if len(block.distance) and len(round_model.distances[0]) < len(block.distance):
        _explain_lost_distances(block, norm.dlt_from_normal(sol.params), state, gross, datum)
    point_covariances(sol)
    sol.shape_cov = shape_covariance(sol)
    sol.shape_modes = datum_shape_modes(sol, shape_modes) if shape_modes else None
    sol.datum_part = datum_part(sol, datum.kind, datum.fix_scale) if shape_modes else None
    if datum.kind == "free":
        sol = inner_constraint_datum(sol, round_model, X_ref[used_points], with_scale=datum.fix_scale)
    return BlockResult(solution=sol, norm=norm, model=round_model, datum=datum, active=state.active,
                       rejected_round=state.rejected_round, reasons=state.reasons, undetermined=state.undetermined,
                       used_points=used_points, test=ts, misfit=misfit, critical=critical, rounds=rounds,
                       rounds_exhausted=exhausted)


def _explain_lost_distances(block: Block, a_mm: np.ndarray, state: _RoundState, level: float, datum: Datum):
    """A distance lost an end point to the rejections: the distances may contradict each other or the images
    (their end points' rays blamed for it).  A PipelineError naming the contradiction (judged with all the
    rays, orientations held); else, when every distance is lost from a free network, one naming the targets
    whose rejections took the scale."""
    check_distances(block, a_mm, level, share=0.0)
    alive = np.bincount(block.obs.point_index[state.active], minlength=len(block.point_ids)) > 0
    if alive[block.distance_ends].all(axis=1).any() or datum.kind != "free":
        return
    lost = [str(block.point_ids[j]) for j in np.unique(block.distance_ends) if not alive[j]]
    raise PipelineError(f"every measured distance lost an end point to the blunder test ({', '.join(lost)}: all "
                        "their rays rejected), so the block has no scale; check those targets' image measurements "
                        "and the distances", file="distances.csv")


def _round_record(rnd: int, state: _RoundState, sol: Solution, ts: blunders.TestStatistics) -> dict:
    factors = np.sqrt(ts.factors)
    record = {"round": rnd, "observations": int(state.active.sum()), "sigma0": sol.sigma0,
              "variance_factor_median": float(np.median(factors)), "variance_factor_min": float(factors.min()),
              "variance_factor_max": float(factors.max()), "iterations": len(sol.iterations),
              "converged": sol.convergence.converged}
    log.info("round %d: %d observations, sigma0 %.3f (stations' factors %.2f to %.2f), %d iterations", rnd,
             record["observations"], sol.sigma0, factors.min(), factors.max(), len(sol.iterations))
    return record


def check_stations(block: Block, active: np.ndarray):
    """Every station keeps at least :data:`MIN_POINTS_PER_STATION` observations, else a PipelineError."""
    counts = np.bincount(block.obs.station_index[active], minlength=len(block.station_ids))
    weak = np.flatnonzero(counts < MIN_POINTS_PER_STATION)
    if len(weak):
        s = block.station_ids[weak[0]]
        raise PipelineError(f"station '{s}' keeps only {counts[weak[0]]} point(s) after blunder rejection; at "
                            f"least {MIN_POINTS_PER_STATION} are needed to orient it", file="observations.csv",
                            column="station", value=s)


def replace_adjustment(block: Block, **changes) -> Block:
    """The block with some ``[adjustment]`` settings changed (tests, benchmarks)."""
    return dataclasses.replace(block, adjustment=dataclasses.replace(block.adjustment, **changes))
