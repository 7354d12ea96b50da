"""A progress bar on stderr for long loops, shown only when stderr is a terminal."""

from __future__ import annotations

import sys

from tqdm import tqdm


def progress(iterable, description: str, total=None):
    """Wrap ``iterable`` in a progress bar when run interactively; silent in logs and CI."""
    return tqdm(iterable, desc=description, total=total, disable=not sys.stderr.isatty(), leave=False,
                file=sys.stderr)
