"""Can the datum of a comparison be trusted?  The targets the congruence test found stable define the datum of the
comparison (:mod:`.congruence`); a movement of a large part of the shell can enter it, and then every displacement
is measured against a moving reference (the broad movement shrinks, and the rest of the shell seems to move the
other way).  Three checks of the datum after the comparison, each a sentence when it fails:

* **too small**: fewer than :data:`MIN_SHARE` of the compared targets are in the datum;
* **clustered**: the datum targets leave a gap wider than :data:`MAX_GAP_DEG` of azimuth;
* **moving**: in a sector of :data:`SECTOR_DEG` of azimuth the datum targets' mean normal displacement is beyond
  :data:`SECTOR_SIGMA` of its sigma (the targets taken as independent: the sigma of a mean of n is the RMS sigma
  over sqrt(n)); with 8 sectors at 3 sigma a survey without change warns about once in fifty.
"""

from __future__ import annotations

import numpy as np

MIN_SHARE = 0.5
MAX_GAP_DEG = 90.0
SECTOR_DEG = 45.0
SECTOR_SIGMA = 3.0


def datum_check(datum: np.ndarray, azimuth_deg: np.ndarray, normal: np.ndarray, sigma: np.ndarray) -> dict:
    """The checks of the module docstring.

    Parameters
    ----------
    datum : (n,) bool ndarray, the targets of the datum
    azimuth_deg : (n,) ndarray, deg, their azimuths (NaN: no place, left out of the sectors)
    normal, sigma : (n,) ndarrays, mm, the displacement along the normal and its sigma

    Returns
    -------
    dict: ``share`` (of the compared targets in the datum), ``largest_gap_deg``, ``sectors`` (per sector with
    datum targets: ``from_deg``, ``targets``, ``mean_mm``, ``sigma_mm``), ``warnings`` (sentences; empty: trusted)
    """
    datum = np.asarray(datum, bool)
    place = datum & np.isfinite(azimuth_deg)
    az = np.sort(np.mod(np.asarray(azimuth_deg, float)[place], 360.0))
    gap = float(np.max(np.diff(np.r_[az, az[0] + 360.0]))) if len(az) else 360.0
    sector = np.floor(np.mod(np.nan_to_num(azimuth_deg), 360.0) / SECTOR_DEG).astype(int)
    sectors, warnings = [], []
    for k in np.unique(sector[place]):
        members = place & (sector == k)
        mean = float(np.mean(normal[members]))
        s = float(np.sqrt(np.mean(sigma[members] ** 2) / members.sum()))
        sectors.append({"from_deg": float(k * SECTOR_DEG), "targets": int(members.sum()), "mean_mm": mean,
                        "sigma_mm": s})
        if abs(mean) > SECTOR_SIGMA * s:
            warnings.append(f"the datum may hold a broad movement: its {int(members.sum())} targets between azimuth "
                            f"{k * SECTOR_DEG:.0f} and {(k + 1) * SECTOR_DEG:.0f} deg moved {mean:+.1f} +- {s:.1f} mm "
                            "on average along the normal; every displacement is measured against them")
    share = float(datum.mean()) if len(datum) else 0.0
    if share < MIN_SHARE:
        warnings.append(f"the datum is {int(datum.sum())} of {len(datum)} targets ({100 * share:.0f} %): too small a "
                        "part of the shell to be sure it did not move as a whole")
    if gap > MAX_GAP_DEG:
        warnings.append(f"the datum's targets leave {gap:.0f} deg of azimuth without one: clustered, it may tilt with "
                        "the part of the shell it lies on")
    return {"share": share, "largest_gap_deg": gap, "sectors": sectors, "warnings": warnings}
