"""The targets' whole covariance as the fit reads it from an adjusted block's tables (``docs/fit.md``,
"Precision"): each target's 3x3 block of ``points.parquet`` and what the targets share beside it, the shape
modes (``shape_modes.parquet``) and the signed datum modes (``datum_modes.parquet``, their signs in
``summary.json`` ``datum_covariance``)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from ..core.shell.correlated import TargetCovariance
from ..errors import PipelineError
from .blocks import shape_modes_matrix
from .paths import BlockFolder
from .tables import point_covariance_matrices, read_parquet


def read_target_covariance(folder: BlockFolder, points: pd.DataFrame, summary: dict) -> TargetCovariance:
    """The targets' whole covariance (:class:`pipeline.core.shell.correlated.TargetCovariance`) from an adjusted
    block's tables: each target's 3x3 block of ``points``, and what the targets share, the shape modes and the
    signed datum modes beside it (calibrate only; without them the targets are taken as independent)."""
    blocks = point_covariance_matrices(points)
    modes = []
    if folder.shape_modes.exists():
        modes.append(shape_modes_matrix(_rows_of(read_parquet(folder.shape_modes), points)))
    signs = [np.ones(modes[0].shape[2])] if modes else []
    datum_record = summary.get("datum_covariance")
    if folder.datum_modes.exists() and datum_record is not None:
        table = _rows_of(read_parquet(folder.datum_modes), points)
        k = len(datum_record["signs"])
        modes.append(np.stack([table[[f"datum_{i + 1:02d}_{a}" for a in "XYZ"]].to_numpy(float) for i in range(k)],
                              axis=2) if k else np.zeros((len(points), 3, 0)))
        signs.append(np.asarray(datum_record["signs"], float))
    if not modes:
        return TargetCovariance.independent(blocks)
    return TargetCovariance.from_blocks_and_modes(blocks, np.concatenate(modes, axis=2), np.concatenate(signs))


def _rows_of(table: pd.DataFrame, points: pd.DataFrame) -> pd.DataFrame:
    """``table`` in the row order of ``points`` (by ``point``), or a PipelineError naming a missing target."""
    indexed = table.set_index(table["point"].astype(str))
    missing = ~points["point"].astype(str).isin(indexed.index)
    if missing.any():
        raise PipelineError("the block's covariance tables do not match its points: rebuild the calibrate stage",
                            file="calibrate/points.parquet", column="point",
                            value=str(points["point"].astype(str)[missing].iloc[0]))
    return indexed.loc[points["point"].astype(str)]
