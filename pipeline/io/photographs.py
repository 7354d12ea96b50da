"""The measure stage's inputs: the photographs of ``images/``, ``targets.csv`` and ``seeds.csv`` (CONTRACT.md).

Photographs are decoded with Pillow, which refuses a truncated or damaged file (OpenCV's reader
decodes what it can and only warns); of a colour photograph one channel is measured (``[measure] channel``,
green by default), 16-bit images are put on the 0-255 scale, so that the contrast settings mean the same for
every format.  One channel, because a lens's lateral chromatic aberration images red, green and blue at
slightly different scales: their mix (the luma) blurs every edge radially and moves it by the mix's weights;
green, which the sensor samples twice as densely as the other two, is the sharpest single image
(docs/measure.md, "Colour").
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ..core.measure.layout import Layout, flat_layout_normal
from ..errors import PipelineError
from .csvfiles import first_bad, is_in, read_csv_strict, require_positive, require_text
from .settings import CHANNELS

IMAGES = "images"
TARGETS = "targets.csv"
SEEDS = "seeds.csv"
EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff")
OBSERVATIONS = "observations.csv"


def uses_photographs(project_dir: Path) -> bool:
    """True for a project measured from its photographs (``images/``); both it and observations.csv is an
    error naming both."""
    project_dir = Path(project_dir)
    has_images = (project_dir / IMAGES).is_dir()
    if has_images and (project_dir / OBSERVATIONS).exists():
        raise PipelineError(f"the project has both {OBSERVATIONS} and {IMAGES}/: keep one (the measurements, or "
                            "the photographs to measure them from)", file=project_dir / OBSERVATIONS)
    return has_images


def find_photographs(folder: Path) -> dict[str, Path]:
    """Station -> photograph of ``images/`` (the file's stem; any case of extension), sorted by station."""
    folder = Path(folder)
    found: dict[str, Path] = {}
    for path in sorted(folder.iterdir()):
        if path.name.startswith(".") or not path.is_file():
            continue
        if path.suffix.lower() not in EXTENSIONS:
            raise PipelineError(f"not a photograph the measure stage reads (extensions: {', '.join(EXTENSIONS)})",
                                file=f"{IMAGES}/{path.name}")
        if path.stem in found:
            raise PipelineError(f"a second photograph of station '{path.stem}' (also {found[path.stem].name})",
                                file=f"{IMAGES}/{path.name}")
        found[path.stem] = path
    if not found:
        raise PipelineError("holds no photograph", file=f"{IMAGES}/")
    return found


def read_photograph(path: Path, channel: str) -> np.ndarray:
    """A photograph's grey values, (H, W) on the 0-255 scale (uint8, or float32 from a 16-bit image): a grey
    photograph as it is, a colour one's ``channel`` (one of :data:`CHANNELS`); an unreadable file is a
    PipelineError."""
    from PIL import Image, UnidentifiedImageError

    if channel not in CHANNELS:
        raise ValueError(f"channel {channel!r} is not one of {CHANNELS}")
    where = f"{IMAGES}/{Path(path).name}"
    try:
        with Image.open(path) as image:
            image.load()
            if image.mode in ("I;16", "I;16B", "I;16L", "I"):
                gray = np.asarray(image, dtype=np.float32) / 257.0
            elif image.mode == "L" or channel == "luminance":
                gray = np.asarray(image.convert("L"), dtype=np.uint8)
            else:
                rgb = np.asarray(image.convert("RGB"), dtype=np.uint8)
                gray = np.ascontiguousarray(rgb[:, :, ("red", "green", "blue").index(channel)])
    except UnidentifiedImageError:
        raise PipelineError("cannot be read as an image", file=where) from None
    except (OSError, SyntaxError, ValueError) as exc:
        raise PipelineError(f"cannot be read ({str(exc).splitlines()[0][:100]}): truncated or damaged?",
                            file=where) from None
    return gray


def read_targets(path: Path, default_diameter: float | None) -> Layout:
    """targets.csv as a :class:`Layout`: normals normalised (or the layout's plane where it is flat and has
    none), diameters from the column or ``default_diameter``."""
    normal_columns = ("nX", "nY", "nZ")
    raw = read_csv_strict(path, ("point", "X", "Y", "Z"), ("diameter",) + normal_columns,
                          numeric=("X", "Y", "Z", "diameter") + normal_columns)
    file = Path(path).name
    if raw.empty:
        raise PipelineError("has no targets", file=file)
    require_text(raw, ("point",), file)
    first_bad(raw, raw.duplicated("point").to_numpy(), file, "point", "target listed twice")
    xyz = raw[["X", "Y", "Z"]].to_numpy(float)
    present = [c for c in normal_columns if c in raw]
    if present and len(present) < 3:
        missing = [c for c in normal_columns if c not in raw][0]
        raise PipelineError("nX, nY and nZ come together", file=file, line=1, column=missing)
    if present:
        normals = raw[list(normal_columns)].to_numpy(float)
        length = np.linalg.norm(normals, axis=1)
        first_bad(raw, length < 1e-9, file, "nX", "a normal of zero length")
        normals = normals / length[:, None]
    else:
        plane = flat_layout_normal(xyz)
        normals = np.full((len(raw), 3), np.nan) if plane is None else np.tile(plane, (len(raw), 1))
    if "diameter" in raw:
        diameters = require_positive(raw, "diameter", file)
    else:
        diameters = np.full(len(raw), np.nan if default_diameter is None else default_diameter)
    layout = Layout(points=raw["point"].to_numpy().astype(str), xyz=xyz, normals=normals, diameters=diameters)
    return layout


def read_seeds(path: Path, layout: Layout, photographs: dict[str, Path]) -> pd.DataFrame:
    """seeds.csv checked against the layout and the photographs: station, point, x, y, line, index (into the
    layout)."""
    raw = read_csv_strict(path, ("station", "point", "x", "y"), numeric=("x", "y"))
    file = Path(path).name
    require_text(raw, ("station", "point"), file)
    first_bad(raw, ~is_in(raw["point"], layout.points), file, "point", f"a seed of a point not in {TARGETS}")
    first_bad(raw, ~is_in(raw["station"], list(photographs)), file, "station",
              f"a seed of a station without a photograph in {IMAGES}/")
    first_bad(raw, raw.duplicated(["station", "point"]).to_numpy(), file, "point",
              "this point is seeded twice in this photograph")
    index = pd.Series(np.arange(len(layout.points)), index=layout.points)
    return raw.assign(index=index.loc[raw["point"]].to_numpy())
