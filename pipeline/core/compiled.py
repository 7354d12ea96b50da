"""The options of every compiled (numba) kernel of the package: cached on disk, the GIL released, IEEE arithmetic
kept (no fast-math: the adjustments' sums must not depend on the compiler's reordering)."""

JIT = dict(cache=True, nogil=True, fastmath=False)
