"""``make bench``: every benchmark, each against a baseline timed in the same run.

Absolute seconds depend on the machine; the ratios to the baselines are what to compare.
"""

from __future__ import annotations

import argparse
import sys

from pipeline.runtime import no_huge_pages

from . import (bench_calibrate, bench_digital, bench_fit, bench_growth, bench_import, bench_measure, bench_report,
               bench_selfcal, bench_triangulate)

BENCHMARKS = {"measure": bench_measure.run, "import": bench_import.run, "triangulate": bench_triangulate.run, "calibrate": bench_calibrate.run,
              "digital": bench_digital.run, "growth": bench_growth.run,
              "selfcal": bench_selfcal.run,
              "fit": bench_fit.run, "report": bench_report.run}
# run only when named: its three sizes take some five minutes with their simulations (docs/benchmarks.md)
ON_REQUEST = ("growth",)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench", description=__doc__)
    parser.add_argument("names", nargs="*", help=f"benchmarks to run (default all but {', '.join(ON_REQUEST)}: "
                        f"{', '.join(n for n in BENCHMARKS if n not in ON_REQUEST)})")
    args = parser.parse_args(argv)
    no_huge_pages()  # as the pipeline's own processes run (pipeline.runtime)
    failed = []
    for name in args.names or [n for n in BENCHMARKS if n not in ON_REQUEST]:
        print(f"== {name}", flush=True)
        if not BENCHMARKS[name]():
            failed.append(name)
    if failed:
        print(f"targets missed: {', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
