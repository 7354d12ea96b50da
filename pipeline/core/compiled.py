"""The options of every compiled (numba) kernel of the package: cached on disk, the GIL released, IEEE arithmetic
kept (no fast-math: the adjustments' sums must not depend on the compiler's reordering).

``PARALLEL_JIT``: a kernel that shares its work among numba's threads (``numba.prange``), written so that every
number it returns is the one the same kernel gives on one thread: each output entry is written by one thread
only, in the order one thread would write it (``pipeline.core.block.kernels``).  The thread count is numba's
(``NUMBA_NUM_THREADS``, by default every core; ``numba.set_num_threads``).  Such a kernel splits its work with
:func:`chunk`.
"""

import numba

JIT = dict(cache=True, nogil=True, fastmath=False)
PARALLEL_JIT = dict(JIT, parallel=True)


@numba.njit(**JIT)
def chunk(n, parts, t):
    """The t-th of ``parts`` contiguous ranges of range(n): (lo, hi)."""
    return (n * t) // parts, (n * (t + 1)) // parts
