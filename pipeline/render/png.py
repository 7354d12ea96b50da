"""The figures' PNG files."""

from __future__ import annotations

import numpy as np
from PIL import Image

# zlib's fastest level: WeasyPrint decodes every image and compresses it again into the PDF, so a smaller PNG makes
# no smaller report; level 1 writes the sample's figures in half the time of the default 6, the files 10 to 35 %
# larger
COMPRESS_LEVEL = 1


def write_png(img: np.ndarray, path) -> None:
    """``img`` ((h, w, 3) uint8) written to ``path`` as PNG (:data:`COMPRESS_LEVEL`)."""
    Image.fromarray(img).save(path, format="PNG", compress_level=COMPRESS_LEVEL)
