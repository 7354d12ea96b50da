"""The approximate object coordinates of the targets (targets.csv), as the measure stage uses them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FLAT_LAYOUT_SHARE = 1e-3  # a layout whose thickness is below this share of its extent is a plane


@dataclass(frozen=True)
class Layout:
    """The approximate object coordinates of the targets (targets.csv)."""

    points: np.ndarray  # (n,) identifiers, text
    xyz: np.ndarray  # (n, 3) m
    normals: np.ndarray  # (n, 3) unit outward normals; NaN rows where unknown
    diameters: np.ndarray  # (n,) m; NaN where unknown


def flat_layout_normal(xyz: np.ndarray) -> np.ndarray | None:
    """The unit normal of a layout whose targets lie on one plane (within :data:`FLAT_LAYOUT_SHARE` of its
    extent), else None."""
    centred = xyz - xyz.mean(axis=0)
    _, singular, vt = np.linalg.svd(centred, full_matrices=False)
    if len(singular) < 3 or singular[0] <= 0:
        return None
    return vt[2] if singular[2] <= FLAT_LAYOUT_SHARE * singular[0] else None


def plane_basis(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two (n, 3) unit vectors spanning each target's plane, orthogonal to its (n, 3) unit normal."""
    helper = np.where(np.abs(normals[:, [2]]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    e1 = np.cross(normals, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    return e1, np.cross(normals, e1)
