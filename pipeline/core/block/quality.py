"""The quality of an adjusted block, in numbers and in words: the statistics of ``summary.json`` (sigma0, the
redundancy, the blunder test's rounds, the constraints' violation, every point's sigma), every measured distance
against the block, the datum and where the scale comes from, and the warnings an engineer needs (a model misfit,
exhausted blunder rounds, a station held weakly, sigma0 far from one); :func:`check_scale` refuses a block whose
distances contradict it.  No I/O: :mod:`pipeline.io.blocks` writes what this returns.
"""

from __future__ import annotations

import numpy as np
import scipy.special

from ...errors import PipelineError
from ..camera import geometry
from . import dlt
from .adjustment import Block, BlockResult
from .gauss_newton import CONVERGENCE_CRITERION

# a target whose observations all have redundancy above this in every direction is checked by the test: a
# gross error there shows in its residual by at least this part (minimal detectable error 4.1 / sqrt(0.1)
# = 13 sigma at alpha 0.001 and power 0.8)
MIN_REDUNDANCY = 0.1


# outside this range sigma0 says the stated image sigmas are wrong (the sample: 0.98; real surveys 0.8-1.3)
SIGMA0_RANGE = (0.5, 2.0)
WEAK_CENTRE_FACTOR = 10.0  # a projection centre this many times less precise than the median's is weak


def weak_stations(block: Block, result: BlockResult, centre_sigma: np.ndarray) -> list[str]:
    """A warning per station whose targets lie nearly on a line (:func:`pipeline.core.camera.geometry.target_spread`)
    or whose projection centre's sigma is beyond :data:`WEAK_CENTRE_FACTOR` times the stations' median
    (then also saying whether its targets lie nearly on a plane): the photograph holds the block weakly.
    ``centre_sigma``: (stations,) m, the sigma of every projection centre (the root sum of its three variances)."""
    X = np.full((len(block.point_ids), 3), np.nan)
    X[result.used_points] = result.norm.points_from_normal(result.solution.X)
    active = result.active
    line, plane, count = geometry.target_spread(X, block.obs.station_index[active], block.obs.point_index[active],
                                                len(block.station_ids))
    median = float(np.median(centre_sigma))
    out = []
    for k, sid in enumerate(block.station_ids):
        shape = geometry.spread_text(line[k], plane[k])
        # a plane of targets is no weakness by itself (constraints 2.4 make the DLT a camera; a calibration
        # field is planar): it is said when the centre's sigma stands out, or when the targets lie on a line
        if not centre_sigma[k] > WEAK_CENTRE_FACTOR * median and not (shape and "line" in shape):
            continue
        out.append(f"station {sid}: its {count[k]} targets {shape or 'hold its orientation weakly'} (spread ratios "
                   f"{line[k]:.2g}, {plane[k]:.2g}): its projection centre is known to {centre_sigma[k]:.3g} m only "
                   f"(the stations' median {median:.2g} m); add targets spread across the photograph and in depth, "
                   "or leave it out")
    return out


def distance_check(block: Block, result: BlockResult, alpha: float) -> list[dict]:
    """Every measured distance against the adjusted block: measured, adjusted, residual in its sigmas.

    A distance whose residual exceeds the two-sided normal quantile of alpha (3.3 sigma at 0.001; times
    sigma0 where that is above one) is ``contradicts``: the distances disagree with each other or with the
    images.
    """
    sol, norm = result.solution, result.norm
    point_map = np.full(len(block.point_ids), -1, np.int64)
    point_map[result.used_points] = np.arange(len(result.used_points))
    X = norm.points_from_normal(sol.X)
    # a sigma0 above one says the images were weighted too high (the stated sigmas too small): the distances
    # are judged in the images' precision as it is, not as it was stated
    limit = float(np.sqrt(2.0) * scipy.special.erfcinv(alpha)) * max(1.0, float(sol.sigma0))
    out = []
    for (ia, ib), d, s in zip(block.distance_ends, block.distance, block.distance_sigma):
        a, b = point_map[ia], point_map[ib]
        record = {"from": str(block.point_ids[ia]), "to": str(block.point_ids[ib]), "measured_m": float(d),
                  "sigma_m": float(s), "adjusted_m": None, "residual_sigma": None, "contradicts": False,
                  "used": bool(a >= 0 and b >= 0)}
        if record["used"]:
            adjusted = float(np.linalg.norm(X[a] - X[b]))
            record |= {"adjusted_m": adjusted, "residual_sigma": (d - adjusted) / s,
                       "contradicts": bool(abs(d - adjusted) > limit * s)}
        out.append(record)
    return out


def scale_of(block: Block, result: BlockResult) -> str:
    """Where the block's scale comes from: "control", "distances" or "arbitrary" (nothing gives it)."""
    if result.datum.kind == "control":
        return "control"
    model = result.model
    return "distances" if model.distances is not None and len(model.distances[0]) else "arbitrary"


def datum_text(block: Block, result: BlockResult) -> str:
    model = result.model
    n_dist = 0 if model.distances is None else len(model.distances[0])
    if result.datum.kind == "control":
        return f"control: {len(block.control_index)} points as weighted observations (eq. 3.3)"
    return (f"free network: inner constraints over {len(result.used_points)} object points"
            + (f"; scale from {n_dist} distance(s)" if n_dist else "; scale arbitrary (no distances)"))


def summary_record(block: Block, result: BlockResult, rms_residual_um: float) -> dict:
    """The adjustment statistics of summary.json (contract keys first), convergence included."""
    sol, norm, model = result.solution, result.norm, result.model
    cov = sol.point_cov * norm.scale ** 2
    point_sigma = np.sqrt((cov[:, 0, 0] + cov[:, 1, 1] + cov[:, 2, 2]) / 3)
    f, _ = dlt.constraints(sol.params, model.station_interior(sol.extra), model.hard)
    used = result.used_points
    lost = [str(p) for p in block.point_ids[np.setdiff1d(np.arange(len(block.point_ids)), used)]]
    convergence = result.solution.convergence  # the last adjustment's, whose solution is returned
    return {
        "sigma0": sol.sigma0, "iterations": len(sol.iterations), "redundancy": int(sol.redundancy),
        "rms_residual_um": rms_residual_um,
        "converged": bool(convergence.converged),
        "last_correction_m": float(convergence.last_step * norm.scale),
        "max_iterations": int(convergence.max_iterations),
        "datum": datum_text(block, result), "datum_kind": result.datum.kind, "scale": scale_of(block, result),
        "distances": distance_check(block, result, float(block.adjustment.alpha)),
        "observations": int(len(block.obs)), "observations_used": int(result.active.sum()),
        "observations_rejected": int((~result.active).sum()), "points": int(len(used)), "points_rejected": lost,
        "stations": int(len(block.station_ids)),
        "constraint_weight_k": float(block.adjustment.constraint_weight),
        "constraints": [f"F{i + 1}" for i in model.hard], "max_constraint_violation": float(np.abs(f).max()),
        "convergence": CONVERGENCE_CRITERION,
        "iteration_history": [{"iteration": i.number, "sum_squares": i.sum_squares,
                               "max_point_correction_m": i.max_point_correction * norm.scale, "step": i.step}
                              for i in sol.iterations],
        "blunder_test": {"statistic": "T = v' R^+ v / s_k^2 per image point, s_k^2 its station's variance factor; "
                                      "chi-square with rank(R) dof, as the chi-square(2) value of equal tail",
                         "alpha": float(block.adjustment.alpha), "critical_value": result.critical,
                         "rounds": result.rounds, "converged": not result.rounds_exhausted,
                         "misfit": result.misfit,
                         "observations_rejected": int((result.rejected_round > 0).sum()),
                         "share_rejected": float((result.rejected_round > 0).sum() / len(block.obs))},
        "variance_components": {str(sid): float(np.sqrt(f)) for sid, f in zip(block.station_ids, result.test.factors)},
        "points_not_determinable": [{"point": str(block.point_ids[j]), "reason": reason}
                                    for j, reason in sorted(result.undetermined.items())],
        "point_sigma_mean_mm": float(point_sigma.mean() * 1e3), "point_sigma_max_mm": float(point_sigma.max() * 1e3),
        # a gross error along the base of two rays cannot be detected: such targets are not checked there
        "points_two_rays": int(np.sum(np.bincount(block.obs.point_index[result.active],
                                                  minlength=len(block.point_ids))[used] == 2)),
        "min_redundancy_checked": MIN_REDUNDANCY,
    }


ROUNDS_EXHAUSTED = ("the blunder rounds stopped at their limit with observations still failing the test: look "
                    "for a systematic error (control that does not fit, a lens model too simple, sigmas too "
                    "small) before trusting the rejections")
MISFIT_ADVICE = {
    "triangulate": "the nominal lens (no distortion, nominal c, xp, yp) does not fit the images: the calibrate "
                   "stage models it; check the camera's sigma, or the control, if the misfit stays there",
    "calibrate": "the lens model of eq. 3.1 or the control does not fit the images: check the camera's sigma "
                 "(the residuals are larger than it says), the control points, and the distortion terms",
}


def misfit_warning(stage: str, summary: dict) -> str | None:
    """The one-line warning of a systematic misfit found in round 1 (the rounds then stopped early)."""
    misfit = summary["blunder_test"]["misfit"]
    if misfit is None:
        return None
    return (f"{stage}: model misfit, not blunders ({misfit['reason']}); the observations are kept for the next "
            f"stage, only {summary['blunder_test']['observations_rejected']} gross one(s) out: {MISFIT_ADVICE[stage]}")


def check_scale(summary: dict, file: str = "distances.csv"):
    """The measured distances agree with the block, or a PipelineError naming them with both values (not
    judged where the model misfits the images: that misfit, said in its own warning, bends the block)."""
    bad = [d for d in summary["distances"] if d["contradicts"]]
    if not bad or summary["blunder_test"]["misfit"] is not None:  # a misfitting model bends the block
        return
    d = bad[0]
    others = "; ".join(f"{o['from']}-{o['to']} {o['measured_m']:g} m, adjusted {o['adjusted_m']:.4f} m"
                       for o in summary["distances"] if o is not d and o["used"])
    raise PipelineError(f"the distance {d['from']}-{d['to']} measured {d['measured_m']:g} m +- {d['sigma_m']:g} "
                        f"disagrees with the block: adjusted {d['adjusted_m']:.4f} m ({d['residual_sigma']:+.1f} "
                        f"sigma){'; the others: ' + others if others else ''}: the distances contradict each "
                        "other or the images; check them", file=file, column="distance", value=d["measured_m"])


def warnings(stage: str, block: Block, result: BlockResult, summary: dict, centre_sigma: np.ndarray) -> list[str]:
    """The warnings of ``summary.json``: a model misfit found in round 1 first, exhausted blunder rounds, the
    stations held weakly (:func:`weak_stations`), a sigma0 outside :data:`SIGMA0_RANGE` (where no misfit says
    why already)."""
    out = [w for w in [misfit_warning(stage, summary)] if w]
    if result.rounds_exhausted:
        out.append(ROUNDS_EXHAUSTED)
    out += weak_stations(block, result, centre_sigma)
    if not SIGMA0_RANGE[0] <= summary["sigma0"] <= SIGMA0_RANGE[1] and result.misfit is None:
        out.append(f"{stage}: sigma0 {summary['sigma0']:.3g}: the residuals are {summary['sigma0']:.3g} times the "
                   "stated image sigmas (camera sigma, or sigma_x / sigma_y): correct them; every precision given is "
                   "scaled by sigma0")
    return out
