"""Compiled (numba) kernel of the local imperfections' gauges (:mod:`pipeline.core.shell.local`): for every
target, the two targets of its line that bracket an end of its gauge, by a binary search within the line.

In numpy the search ran over one sorted array of every line, a closed line (a ring) laid three times, at -360, 0
and +360 degrees, keyed by line and position in one float; the sort of that array of 3n values and the searches
took 2.4 s of the fit of 1,000,000 targets (docs/benchmarks.md).  Here the targets are sorted once by line and
position (n values) and the three copies of a ring are indices, not an array.
"""

from __future__ import annotations

import numba
import numpy as np

from ..compiled import JIT, PARALLEL_JIT, chunk


@numba.njit(**JIT)
def _extended(us, lo, length, t, period, periodic):
    """Position ``t`` of a line laid out thrice (a ring: at -period, 0, +period; else once), the line being
    us[lo:lo + length]: its index in ``us`` and its (extended) coordinate."""
    if not periodic:
        return lo + t, us[lo + t]
    copy = t // length
    k = lo + t - copy * length
    return k, us[k] + (copy - 1) * period


def line_brackets(order, keys, us, period, ends, below, above, u_below, u_above):
    """For every target i and each of its gauge's ends ``ends[i, side]`` the targets of its line bracketing the
    end: the one of the largest coordinate not beyond it, and the one of the smallest beyond it (on a ring, among
    the line's three copies, so that a bracket can lie across 0/360 degrees).  The lines are shared among numba's
    threads (each target's brackets are found as on one thread).

    Parameters
    ----------
    order : (n,) int64 ndarray, the targets sorted by line, then by coordinate (ties by index)
    keys, us : (n,) ndarrays, the line key and the coordinate of each target in that order
    period : float, 360 for a closed line (a ring), NaN for an open one (a meridian)
    ends : (n, 2) ndarray, the ends of every target's gauge (by target, not in ``order``)
    below, above : (n, 2) int64 ndarrays, out: the bracketing targets (-1 where there is none)
    u_below, u_above : (n, 2) ndarrays, out: their coordinates (extended: on a ring +-period; NaN where none)
    """
    starts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]]) if len(keys) else np.zeros(0, np.int64)
    bounds = np.r_[starts, len(keys)].astype(np.int64)
    # checked here: an exception raised in a function that a prange loop calls is lost (numba 0.68)
    if not np.isnan(period) and len(starts) and np.any(us[bounds[1:] - 1] - us[starts] > period):
        raise ValueError("a closed line spans more than its period")
    _line_brackets(order, us, period, ends, bounds, below, above, u_below, u_above, numba.get_num_threads())


@numba.njit(**PARALLEL_JIT)
def _line_brackets(order, us, period, ends, bounds, below, above, u_below, u_above, parts):
    """:func:`line_brackets` of the lines ``bounds[l]..bounds[l + 1]`` (positions in ``order``), in ``parts``
    ranges of lines."""
    lines = bounds.shape[0] - 1
    for t in numba.prange(parts):
        first, last = chunk(lines, parts, t)
        for line in range(first, last):
            _brackets_of_line(order, us, period, ends, bounds[line], bounds[line + 1], below, above, u_below, u_above)


@numba.njit(**JIT)
def _brackets_of_line(order, us, period, ends, lo, hi, below, above, u_below, u_above):
    """:func:`line_brackets` of the targets of one line, at positions lo..hi-1 of ``order``."""
    periodic = not np.isnan(period)
    length = hi - lo
    size = (3 if periodic else 1) * length
    for q in range(lo, hi):
        i = order[q]
        for side in range(2):
            end = ends[i, side]
            a, b = 0, size  # the count of positions whose coordinate is not beyond the end
            while a < b:
                mid = (a + b) // 2
                if _extended(us, lo, length, mid, period, periodic)[1] <= end:
                    a = mid + 1
                else:
                    b = mid
            if a >= 1:
                k, v = _extended(us, lo, length, a - 1, period, periodic)
                below[i, side], u_below[i, side] = order[k], v
            else:
                below[i, side], u_below[i, side] = -1, np.nan
            if a < size:
                k, v = _extended(us, lo, length, a, period, periodic)
                above[i, side], u_above[i, side] = order[k], v
            else:
                above[i, side], u_above[i, side] = -1, np.nan
