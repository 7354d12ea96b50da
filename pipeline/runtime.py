"""Process-wide settings of a pipeline process (the command line, the benchmarks)."""

from __future__ import annotations

import os


def no_huge_pages():
    """Ask numpy not to back its large arrays with transparent huge pages (``madvise``).

    The adjustments allocate and free arrays of 100-200 MB every iteration. On the development machine
    (a 2-core virtual machine, ``docs/benchmarks.md``) the kernel's work to find and zero huge pages for
    them made one linearisation of the 98,000-target block take 0.6 to 5.4 s (system time up to 90 %),
    and the calibrate stage 105 s; with ordinary pages 0.75-0.8 s every time, and 65 s. The same as
    ``NUMPY_MADVISE_HUGEPAGE=0``; an explicit setting in the environment is respected.
    """
    if "NUMPY_MADVISE_HUGEPAGE" not in os.environ:
        import numpy as np
        np._core.multiarray._set_madvise_hugepage(False)
