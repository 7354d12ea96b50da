"""Strict reading of the project's CSV files.

Fast path: identifiers are read as text (so that ``NA`` or ``007`` stay
identifiers) and numeric columns straight into float64 by the C parser.  When
that fails, or a number is NaN or infinite, or the file has blank lines, the
file is read again as text, so that the first bad cell can be named exactly:
a :class:`PipelineError` with the file, the line (the header is line 1), the
column and the value as written.  A UTF-8 byte-order mark and Windows line
endings are accepted.

Structure is checked before any value: a header with a duplicate name or
separated by semicolons or tabs, and a row with more or fewer fields than the
header (a trailing comma, an unquoted decimal comma), are errors at their
line.  The fast path pays one ``bytes.count`` for this; the per-line count is
made only on the text path.  Echoed values are cut to :data:`SHOWN_CHARS`.
"""

from __future__ import annotations

import csv
import difflib
import logging
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc

from ..errors import PipelineError

log = logging.getLogger("pipeline.import")

_READ = dict(keep_default_na=False, na_filter=False, encoding="utf-8-sig", skipinitialspace=True)


SHOWN_CHARS = 60  # an echoed value longer than this is cut (with an ellipsis and its full length)
NEAR_MISS_RATIO = 0.75  # difflib similarity (case folded) above which an unknown column is a misspelt known one


def near_miss(column: str, known) -> str | None:
    """The known column name an unknown one is a near miss of (case, a letter, a prefix), or None.

    ``sigma_X`` and ``sigmax`` are near misses of ``sigma_x``, ``rho`` of ``rho_xy``; ``comment`` and
    ``image_file`` are no near miss of any observation column.
    """
    folded = column.lower().replace(" ", "").replace("-", "_")
    best, best_ratio = None, 0.0
    for name in known:
        target = name.lower()
        ratio = difflib.SequenceMatcher(None, folded, target).ratio()
        shorter = min(len(folded), len(target))
        if folded == target or (shorter >= 3 and (folded in target or target in folded)):
            ratio = 1.0
        if ratio > best_ratio:
            best, best_ratio = name, ratio
    return best if best_ratio >= NEAR_MISS_RATIO else None


def shown(value):
    """``value`` as an error may echo it: text over :data:`SHOWN_CHARS` characters is cut, with an
    ellipsis and its full length."""
    if isinstance(value, str) and len(value) > SHOWN_CHARS:
        return f"{value[:SHOWN_CHARS]}... ({len(value):,} characters)"
    return value


_SEPARATORS = ((";", "';' (semicolons)"), ("\t", "tabs"))
_INTEGER = re.compile(r"[+-]?\d+")
_DIGITS = re.compile(r"\d+")


def _header_fields(path: Path) -> tuple[str, list[str]]:
    """The header line (BOM and line end removed) and its fields as written (stripped)."""
    with open(path, "rb") as f:
        first = f.readline()
    line = first.decode("utf-8-sig").rstrip("\r\n")
    fields = next(csv.reader([line], skipinitialspace=True), [])
    return line, [f.strip() for f in fields]


def _check_layout(line: str, fields: list[str], name: str):
    """A header separated by semicolons or tabs, or naming a column twice, is an error at line 1."""
    for sep, what in _SEPARATORS:
        if line.count(sep) > line.count(","):
            raise PipelineError(f"the file is separated by {what}, not commas", file=name, line=1)
    seen = set()
    for col in fields:
        if col in seen:
            raise PipelineError(f"column '{shown(col)}' appears twice in the header", file=name, line=1)
        seen.add(col)


def _field_counts(path: Path):
    """(line, fields) of each non-blank line after the header, fields as written.

    Without quotes a line is split at its commas (bytes operations); with quotes the csv module
    reads the records (a quoted field may hold commas and line breaks; ``line`` is where a record
    starts).
    """
    data = path.read_bytes()
    if b'"' not in data:
        for i, raw in enumerate(data.split(b"\n")[1:], start=2):
            if raw.strip():
                yield i, raw.decode("utf-8").rstrip("\r").split(",")
        return
    with open(path, newline="", encoding="utf-8-sig") as f:
        reader = csv.reader(f, skipinitialspace=True)
        next(reader, None)
        start = reader.line_num + 1
        for fields in reader:
            if any(v.strip() for v in fields):
                yield start, fields
            start = reader.line_num + 1


def _check_fields(path: Path, columns: list[str], numeric, name: str):
    """Every data row has as many fields as the header, or a PipelineError names the first that has not."""
    n = len(columns)
    for line, fields in _field_counts(path):
        if len(fields) == n:
            continue
        message = f"line {line} has {len(fields)} fields, the header has {n}"
        if len(fields) == n + 1 and not fields[-1].strip():
            message += ": a trailing comma? remove it"
        elif len(fields) > n:
            first = min((columns.index(c) for c in numeric if c in columns), default=0)
            for a, b in zip(fields[first:], fields[first + 1:]):
                a, b = a.strip(), b.strip()
                if _INTEGER.fullmatch(a) and _DIGITS.fullmatch(b):
                    message += f": a decimal comma in '{a},{b}'? write {a}.{b}, or quote the value"
                    break
        raise PipelineError(message, file=name)  # the message names the line: "name: line 7 has ..."


def _check_header(columns, required, optional, name) -> list[str]:
    """The header's unknown columns, to be read past; a near miss of a known name or a missing
    required column is a PipelineError."""
    known = list(required) + list(optional)
    seen, unknown = set(), []
    for col in columns:  # a name twice is refused before, by _check_layout
        seen.add(col)
        if col not in known:
            match = near_miss(col, known)
            if match is not None:
                raise PipelineError(f"unknown column (did you mean '{match}'?): a near miss of a known name is an error; "
                                    f"known: {', '.join(known)}",
                                    file=name, line=1, column=shown(col))
            unknown.append(col)
    for col in required:
        if col not in seen:
            raise PipelineError("required column is missing", file=name, line=1, column=col)
    return unknown


def _read_text(path: Path) -> pd.DataFrame:
    """Every cell as stripped text, blank lines dropped, with the ``line`` of each row."""
    frame = pd.read_csv(path, dtype=str, skip_blank_lines=False, **_READ)
    frame.columns = [c.strip() for c in frame.columns]
    frame = frame.apply(lambda s: s.str.strip())
    blank = (frame == "").all(axis=1).to_numpy()
    frame["line"] = np.arange(len(frame), dtype=np.int64) + 2
    return frame.loc[~blank].reset_index(drop=True)


def _numbers_from_text(frame: pd.DataFrame, column: str, file: str) -> np.ndarray:
    text = frame[column]
    first_bad(frame, text.to_numpy() == "", file, column, "missing value")
    values = pd.to_numeric(text, errors="coerce").to_numpy(dtype=np.float64)
    bad = ~np.isfinite(values)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raw = text.iat[i]
        try:
            float(raw)
            why = "must be a finite number (NaN and infinity are not measurements)"
        except ValueError:
            why = "not a number"
        raise PipelineError(why, file=file, line=int(frame["line"].iat[i]), column=column, value=shown(raw))
    return values


def read_csv_strict(path: Path, required: tuple[str, ...], optional: tuple[str, ...] = (),
                    numeric: tuple[str, ...] = ()) -> pd.DataFrame:
    """Read a CSV with the known columns (CONTRACT.md's rule on the others).

    Identifier columns come back as stripped text; ``numeric`` columns as
    finite float64.  A column the pipeline does not know is read past with a
    warning naming it (listed in ``frame.attrs["ignored_columns"]``); one that is a
    near miss of a known name (:func:`near_miss`) is an error naming both.  The
    result has a ``line`` column (1-based line in the file) and keeps the path in
    ``frame.attrs["path"]`` for :func:`first_bad`.
    """
    path = Path(path)
    name = path.name
    if not path.is_file():
        raise PipelineError("required file is missing", file=path)
    try:
        header = pd.read_csv(path, nrows=0, **_READ)
        _check_layout(*_header_fields(path), name)
        columns = [c.strip() for c in header.columns]
        ignored = _check_header(columns, required, optional, name)
        frame = _read_fast(path, header.columns, columns, numeric)
        if frame is None:
            _check_fields(path, columns, numeric, name)
            frame = _read_text(path)
            for col in numeric:
                if col in frame:
                    frame[col] = _numbers_from_text(frame, col, name)
        frame = frame.drop(columns=ignored)
    except pd.errors.EmptyDataError:
        raise PipelineError("file is empty (a header line is needed)", file=name) from None
    except pd.errors.ParserError as exc:
        raise PipelineError(f"malformed CSV: {exc}", file=name) from None
    except UnicodeDecodeError as exc:
        raise PipelineError(f"not UTF-8 text: {exc}", file=name) from None
    frame.attrs["path"] = str(path)
    frame.attrs["ignored_columns"] = ignored
    for col in ignored:
        log.warning("%s: column '%s' is not one the pipeline reads; read past", name, col)
    return frame


def _read_fast(path: Path, raw_columns, columns, numeric):
    """The fast parse, or None where only the text parse can say what is wrong."""
    data = path.read_bytes()
    if b"\n\n" in data.replace(b"\r\n", b"\n") or b'"' in data:
        return None  # blank lines or quoting: count lines the careful way
    dtypes = {raw: (np.float64 if col in numeric else str) for raw, col in zip(raw_columns, columns)}
    try:
        frame = pd.read_csv(path, dtype=dtypes, **_READ)
    except (ValueError, TypeError):
        return None
    frame.columns = columns
    n_lines = data.count(b"\n") + (0 if data.endswith(b"\n") else 1)
    if n_lines != len(frame) + 1 or _first_row_commas(data) not in (None, len(columns) - 1):
        return None
    # A first row with more fields than the header would shift the columns (pandas' implicit index);
    # a later longer row is a ParserError and a shorter one leaves its last cell missing: all three
    # go to the text path, whose _check_fields names the line.
    for col in columns:
        if col in numeric:
            if not np.isfinite(frame[col].to_numpy()).all():
                return None
        else:
            values = frame[col]
            stripped = values.str.strip()
            if (stripped == "").any():
                return None
            if not (stripped == values).all():
                frame[col] = stripped
    frame["line"] = np.arange(len(frame), dtype=np.int64) + 2
    return frame


def _first_row_commas(data: bytes) -> int | None:
    """The commas of the first line after the header (None: no such line); O(1) in the file size."""
    start = data.find(b"\n") + 1
    if start == 0 or start == len(data):
        return None
    end = data.find(b"\n", start)
    return data.count(b",", start, len(data) if end < 0 else end)


def _raw_cell(path: str, line: int, column: str) -> str:
    frame = _read_text(Path(path))
    return frame.loc[frame["line"] == line, column].iat[0]


def first_bad(frame: pd.DataFrame, mask, file: str, column: str, message: str):
    """Raise for the first row where ``mask`` is true, quoting the cell as written."""
    mask = np.asarray(mask, bool)
    if not mask.any():
        return
    i = int(np.flatnonzero(mask)[0])
    line = int(frame["line"].iat[i])
    value = None
    if column in frame:
        value = frame[column].iat[i]
        if not isinstance(value, str) and "path" in frame.attrs:
            value = _raw_cell(frame.attrs["path"], line, column)
    raise PipelineError(message, file=file, line=line, column=column, value=shown(value))


def require_text(frame: pd.DataFrame, columns, file: str):
    """Every cell of the identifier columns must be non-empty."""
    for col in columns:
        first_bad(frame, frame[col].to_numpy() == "", file, col, "missing value")


def require_positive(frame: pd.DataFrame, column: str, file: str) -> np.ndarray:
    values = frame[column].to_numpy(dtype=np.float64)
    first_bad(frame, values <= 0, file, column, "must be positive")
    return values


def is_in(values, pool) -> np.ndarray:
    """Boolean mask: which of ``values`` (text) occur in ``pool`` (vectorised in Arrow)."""
    values = pa.array(np.asarray(values, dtype=object), type=pa.string())
    pool = pa.array(np.asarray(pool, dtype=object), type=pa.string())
    return pc.is_in(values, value_set=pool).to_numpy(zero_copy_only=False)


def read_meridian_table(path: Path) -> pd.DataFrame:
    """A design meridian: ``height_m`` (above the base), ``radius_m``; strictly increasing heights."""
    if not path.is_file():
        raise PipelineError("design meridian table is missing", file=path)
    table = pd.read_csv(path, encoding="utf-8-sig")
    for col in ("height_m", "radius_m"):
        if col not in table:
            raise PipelineError("required column is missing", file=path.name, column=col)
        values = pd.to_numeric(table[col], errors="coerce")
        bad = np.flatnonzero(~np.isfinite(values.to_numpy(float)))
        if len(bad):
            raise PipelineError("not a number", file=path.name, line=int(bad[0]) + 2, column=col,
                                value=table[col].iloc[bad[0]])
        table[col] = values
    steps = np.flatnonzero(np.diff(table["height_m"].to_numpy()) <= 0)
    if len(steps):
        raise PipelineError("heights must increase", file=path.name, line=int(steps[0]) + 3, column="height_m",
                            value=table["height_m"].iloc[steps[0] + 1])
    small = np.flatnonzero(table["radius_m"].to_numpy() <= 0)
    if len(small):
        raise PipelineError("must be positive", file=path.name, line=int(small[0]) + 2, column="radius_m",
                            value=table["radius_m"].iloc[small[0]])
    if len(table) < 2:
        raise PipelineError("at least two rows are needed", file=path.name)
    return table[["height_m", "radius_m"]]
