"""Compiled (numba) kernels of the grouping of targets into features (:mod:`pipeline.core.shell.zones`): the
merging of basins at their saddles, a union-find that runs pair by pair in order (each merge depends on those
before it), which in Python took a second of the fit of 1,000,000 targets (docs/benchmarks.md)."""

from __future__ import annotations

import numba
import numpy as np

from ..compiled import JIT


@numba.njit(**JIT)
def _find(top, r):
    """The basin ``r``'s merged feature (its root in ``top``), halving the path on the way."""
    while top[r] != r:
        top[r] = top[top[r]]
        r = top[r]
    return r


@numba.njit(**JIT)
def merge_at_saddles(top, first, second, saddle, a, limit):
    """Merge basins pair by pair, in the given order (highest saddle first): the lower peak of the two features
    joins the higher unless it stands above the saddle by more than its ``limit``.

    Parameters
    ----------
    top : (n,) int64 ndarray, every basin's feature (a basin is its peak's index; itself at the start), updated
    first, second : (m,) int64 ndarrays, the basins of each pair
    saddle : (m,) float ndarray, the pair's saddle (``|value|``)
    a : (n,) float ndarray, ``|value|`` of every target
    limit : (n,) float ndarray, the prominence a peak needs to stay apart (``k sqrt(2) sigma``)
    """
    for m in range(len(first)):
        p, q = _find(top, first[m]), _find(top, second[m])
        if p == q:
            continue
        if a[p] >= a[q]:
            high, low = p, q
        else:
            high, low = q, p
        if a[low] - saddle[m] <= limit[low]:
            top[low] = high


@numba.njit(**JIT)
def features_of(top, basins):
    """The merged feature of every basin in ``basins`` ((k,) int64 ndarray)."""
    out = np.empty(len(basins), np.int64)
    for i in range(len(basins)):
        out[i] = _find(top, basins[i])
    return out
