"""When a block's normal equations break down (not positive definite, not finite), say why in one line.

The inputs that usually cause it are refused earlier (sigmas far outside the others at import, settings out
of range at load, contradicting distances and control before and in round 1); what is left is looked for
here, in the state the adjustment had reached: a photograph whose targets lie nearly on a line or a plane,
a photograph or target with too few rays left, weights far apart.  The message names what was found, or
says that no single cause was, with where to look.
"""

from __future__ import annotations

import numpy as np

from ...errors import PipelineError
from ..camera import geometry

WEIGHT_SPREAD = 1e6  # image sigmas this far apart make the normal equations lose their digits


def singular_block(block, X_m: np.ndarray, active: np.ndarray, rnd: int, why: str) -> PipelineError:
    """The PipelineError for a round whose adjustment failed numerically.

    Parameters
    ----------
    X_m : (n_points, 3) the points as far as the adjustment got, m (NaN: unknown); active : (n_obs,) the
        round's observations; why : what failed (the linear-algebra message, or "not finite")
    """
    causes = _causes(block, X_m, active)
    head = f"the block adjustment broke down in round {rnd} ({why})"
    if causes:
        return PipelineError(f"{head}: {'; '.join(causes)}", file="observations.csv")
    return PipelineError(f"{head}, and no single cause was found: check the sigmas of observations.csv, "
                         "distances.csv and control.csv against each other, and the photographs with the fewest "
                         "targets", file="observations.csv")


def _causes(block, X_m: np.ndarray, active: np.ndarray) -> list[str]:
    obs = block.obs
    causes = []
    s_idx, p_idx = obs.station_index[active], obs.point_index[active]
    X = np.where(np.all(np.isfinite(X_m), axis=1, keepdims=True), X_m, np.nan)
    line, plane, count = geometry.target_spread(X, s_idx, p_idx, len(block.station_ids))
    for k in np.argsort(np.minimum(line / geometry.WEAK_SPREAD[0], plane / geometry.WEAK_SPREAD[1]))[:3]:
        shape = geometry.spread_text(line[k], plane[k])
        if shape is not None:
            causes.append(f"the targets of station {block.station_ids[k]} {shape} (spread ratios {line[k]:.2g}, "
                          f"{plane[k]:.2g}): its orientation is not determined")
    rays = np.bincount(p_idx, minlength=len(block.point_ids))
    used = np.unique(p_idx)
    if np.any(rays[used] < 2):
        j = used[np.argmin(rays[used])]
        causes.append(f"target {block.point_ids[j]} has {rays[j]} ray left")
    sigma = obs.sigma[active]
    if len(sigma) and sigma.max() > WEIGHT_SPREAD * sigma.min():
        causes.append(f"the image sigmas range from {sigma.min():.3g} to {sigma.max():.3g} mm")
    return causes
