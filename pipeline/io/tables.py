"""Reading and writing stage outputs: Parquet with provenance, JSON, atomically.

Every Parquet file carries, in its schema metadata under ``tower_inspect``, a
JSON record of the stage that wrote it, the package version and the SHA-256 of
each input file.  A stage writes all its files through :class:`StageOutputs`:
they go to a temporary folder beside the output folder and are renamed into
place only when the stage has succeeded, the Make target last, so that a
failing stage leaves no partial output behind.

Temporary names carry the writer's process id, ``.<name>.tmp-<pid>-<random>``; the next
writer of the same name removes those a killed run left behind (:func:`pipeline.io.files.remove_stale`): those
whose process is gone, those older than :data:`pipeline.io.files.STALE_AFTER_S` without a pid in their name, and
any older than a day (a reused pid).  A concurrent run's temporaries are kept.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from .. import __version__
from ..errors import PipelineError
from .files import remove_stale, temp_prefix

METADATA_KEY = b"tower_inspect"


def sha256_of(path: Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def provenance(stage: str, inputs: dict[str, str]) -> dict:
    """The provenance record stored with every output of ``stage``."""
    return {"stage": stage, "package": "tower-inspect", "version": __version__, "inputs": inputs}


UNREADABLE = ("is not readable ({reason}): an earlier build was cut short or the file was damaged; delete it and "
              "run make again, which rebuilds it")


def read_parquet(path: Path) -> pd.DataFrame:
    """A stage's Parquet output; a truncated or damaged one is a PipelineError naming it (and how to rebuild it)."""
    try:
        return pd.read_parquet(path)
    except (pa.ArrowException, OSError) as exc:
        if isinstance(exc, FileNotFoundError):
            raise
        raise PipelineError(UNREADABLE.format(reason=str(exc).splitlines()[0][:120]), file=str(path)) from None


def read_provenance(path: Path) -> dict:
    meta = pq.read_schema(path).metadata or {}
    return json.loads(meta[METADATA_KEY])


def read_json(path: Path) -> dict:
    """A stage's JSON output; a truncated or damaged one is a PipelineError naming it."""
    try:
        return json.loads(Path(path).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise PipelineError(UNREADABLE.format(reason=str(exc)[:120]), file=str(path)) from None


class StageOutputs:
    """Collects a stage's output files and publishes them all or none.

    Use as a context manager; ``parquet`` and ``json`` write into a temporary
    folder, and leaving the block without an exception renames the files into
    ``folder`` (``last`` after the others).  An exception removes them.
    """

    def __init__(self, folder: Path, provenance_record: dict, last: str):
        self.folder = Path(folder)
        self.provenance = provenance_record
        self.last = last
        self._tmp = None
        self._names: list[str] = []

    def __enter__(self):
        self.folder.parent.mkdir(parents=True, exist_ok=True)
        remove_stale(self.folder.parent, self.folder.name)  # what a killed run of this stage left
        self._tmp = Path(tempfile.mkdtemp(prefix=temp_prefix(self.folder.name), dir=self.folder.parent))
        return self

    @property
    def scratch(self) -> Path:
        """The temporary folder, for writers that take a folder (call :meth:`adopt` for each file)."""
        return self._tmp

    def adopt(self, name: str):
        """Publish a file written into :attr:`scratch` by someone else."""
        self._names.append(name)

    def path(self, name: str) -> Path:
        """A path to write ``name`` to; it is published with the others."""
        self._names.append(name)
        return self._tmp / name

    def parquet(self, name: str, frame: pd.DataFrame):
        """``frame`` as Parquet, the stage's provenance in its metadata; dictionary encoding for its text columns
        only (:func:`dictionary_columns`)."""
        table = pa.Table.from_pandas(frame, preserve_index=False)
        meta = dict(table.schema.metadata or {})
        meta[METADATA_KEY] = json.dumps(self.provenance).encode()
        pq.write_table(table.replace_schema_metadata(meta), self._tmp / name,
                       use_dictionary=dictionary_columns(table.schema))
        self._names.append(name)

    def json(self, name: str, record: dict):
        (self._tmp / name).write_text(json.dumps(record, indent=2, sort_keys=False, default=_json_default) + "\n")
        self._names.append(name)

    def __exit__(self, exc_type, exc, tb):
        try:
            if exc_type is None:
                self.folder.mkdir(parents=True, exist_ok=True)
                for name in sorted(self._names, key=lambda n: n == self.last):
                    os.replace(self._tmp / name, self.folder / name)
        finally:
            shutil.rmtree(self._tmp, ignore_errors=True)
        return False


def dictionary_columns(schema: pa.Schema) -> list[str]:
    """The columns a Parquet file dictionary-encodes: the text ones (station names, kinds, reasons repeat).  A
    number column's values rarely repeat, and pyarrow's default (every column) builds each one's dictionary
    before it falls back to plain pages: on the fit's 1,000,000 targets that was 1.0 s of writing its three
    tables, 0.4 s without, and the files 1 to 10 % smaller."""
    return [field.name for field in schema if pa.types.is_string(field.type) or pa.types.is_large_string(field.type)]


def _json_default(value):
    if hasattr(value, "item"):
        return value.item()
    if isinstance(value, (tuple, set)):
        return list(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


COV_NAMES = ("cov_XX", "cov_XY", "cov_XZ", "cov_YY", "cov_YZ", "cov_ZZ")  # the contract's points columns
COV_INDEX = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


def point_covariance_matrices(points: pd.DataFrame, prefix: str = "") -> np.ndarray:
    """(n, 3, 3) from the contract's cov_XX .. cov_ZZ columns of a points table (m^2); with ``prefix``
    "shape_", from the shape covariances the block stages write beside them."""
    c = points[[prefix + name for name in COV_NAMES]].to_numpy()
    return np.ascontiguousarray(np.stack([c[:, [0, 1, 2]], c[:, [1, 3, 4]], c[:, [2, 4, 5]]], axis=1))
