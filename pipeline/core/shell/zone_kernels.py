"""Compiled (numba) kernels of the grouping of targets into features (:mod:`pipeline.core.shell.zones`): the
connected groups of neighbouring targets (a union-find over their links), and the merging of basins at their
saddles, a union-find that runs pair by pair in order (each merge depends on those before it), which in Python took
a second of the fit of 1,000,000 targets (docs/benchmarks.md)."""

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


@numba.njit(**JIT)
def connected_labels(index, sign, neighbours, n):
    """The connected groups of :func:`pipeline.core.shell.zones.group_labels`: the targets ``index`` (ascending),
    two of one sign linked when either is among the other's ``neighbours``; a union-find over the links, then the
    groups numbered 0, 1, ... in the order of their first target (as ``scipy.sparse.csgraph.connected_components``
    numbers them).  Returns (n,) int64 labels, -1 for the targets not in ``index``."""
    m = len(index)
    local = np.full(n, -1, np.int64)
    for t in range(m):
        local[index[t]] = t
    top = np.arange(m)
    for t in range(m):
        i = index[t]
        for s in range(neighbours.shape[1]):
            j = neighbours[i, s]
            u = local[j]
            if j == i or u < 0 or np.sign(sign[j]) != np.sign(sign[i]):
                continue
            a, b = _find(top, t), _find(top, u)
            if a != b:
                top[max(a, b)] = min(a, b)
    labels = np.full(n, -1, np.int64)
    number = np.full(m, -1, np.int64)
    count = 0
    for t in range(m):
        r = _find(top, t)
        if number[r] < 0:
            number[r] = count
            count += 1
        labels[index[t]] = number[r]
    return labels
