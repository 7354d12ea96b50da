"""What a printed report looks like, page by page, for the tests: how full each page is (rendered with poppler's
pdftoppm) and which words of its text overlap (their boxes from pdftotext -bbox)."""

from __future__ import annotations

import re
import subprocess
import tempfile
from pathlib import Path

import numpy as np

FOOTER_SHARE = 0.07  # the running footer's band at the bottom of a page, not counted as content
INK = 200  # a grey level below this is ink (0 black, 255 white)
WORD = re.compile(r'<word xMin="([\d.]+)" yMin="([\d.]+)" xMax="([\d.]+)" yMax="([\d.]+)">([^<]*)</word>')


def _pgm(path: Path) -> np.ndarray:
    """A binary PGM (P5) file as a (height, width) uint8 array."""
    magic, width, height, _, data = path.read_bytes().split(maxsplit=4)
    assert magic == b"P5"
    return np.frombuffer(data[:int(width) * int(height)], np.uint8).reshape(int(height), int(width))


def page_fill(pdf: Path, dpi: int = 30) -> list[float]:
    """Per page, how far down its content reaches: the lowest inked row above the footer over the page height."""
    with tempfile.TemporaryDirectory() as folder:
        subprocess.run(["pdftoppm", "-gray", "-r", str(dpi), str(pdf), f"{folder}/p"], check=True)
        pages = sorted(Path(folder).glob("p-*.pgm"), key=lambda p: int(p.stem.split("-")[-1]))
        out = []
        for page in pages:
            image = _pgm(page)
            body = image[:int(len(image) * (1.0 - FOOTER_SHARE))]
            rows = np.flatnonzero((body < INK).any(axis=1))
            out.append(float((rows.max() + 1) / len(image)) if len(rows) else 0.0)
        return out


def overlapping_words(pdf: Path, share: float = 0.3) -> list[tuple[int, str, str]]:
    """(page, word, word) of every two words whose boxes overlap by more than ``share`` of the smaller one."""
    text = subprocess.run(["pdftotext", "-bbox", str(pdf), "-"], capture_output=True, text=True, check=True).stdout
    out = []
    for number, page in enumerate(text.split("<page ")[1:], 1):
        words = [(float(a), float(b), float(c), float(d), w) for a, b, c, d, w in WORD.findall(page)]
        if not words:
            continue
        box = np.array([w[:4] for w in words])
        order = np.argsort(box[:, 1])
        box = box[order]
        names = [words[i][4] for i in order]
        for i in range(len(box)):
            j = i + 1
            while j < len(box) and box[j, 1] < box[i, 3]:  # boxes that start above this one's bottom
                dx = min(box[i, 2], box[j, 2]) - max(box[i, 0], box[j, 0])
                dy = min(box[i, 3], box[j, 3]) - max(box[i, 1], box[j, 1])
                if dx > 0 and dy > 0:
                    smaller = min(np.prod(box[i, 2:] - box[i, :2]), np.prod(box[j, 2:] - box[j, :2]))
                    if dx * dy > share * smaller:
                        out.append((number, names[i], names[j]))
                j += 1
    return out
