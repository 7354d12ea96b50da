"""The key reference of project.toml as a Markdown table (``python -m pipeline keys``; the README's copy is held
to it by a test), from the fields' metadata in :mod:`pipeline.io.settings`."""

from __future__ import annotations

import dataclasses

from .settings import TABLES, plain_value


def _range_text(meta: dict) -> str:
    low, high = meta["low"], meta["high"]
    if low is None and high is None:
        return ""
    if low == 0.0 and meta["low_open"] and high is None:
        return "> 0"
    left = "(" if meta["low_open"] else "["
    right = ")" if meta["high_open"] else "]"
    return f"{left}{'-inf' if low is None else f'{low:g}'}, {'inf' if high is None else f'{high:g}'}{right}"


def schema_as_markdown() -> str:
    """The key reference as a Markdown table (for the README)."""
    rows = ["| key | type | default | unit | range | meaning |", "| --- | --- | --- | --- | --- | --- |"]
    for table, cls in TABLES.items():
        prefix = "camera.<name>" if table == "camera" else table
        for f in dataclasses.fields(cls):
            meta = f.metadata
            if meta.get("required"):
                default = "required"
            else:
                value = f.default if f.default is not dataclasses.MISSING else f.default_factory()
                default = "" if value is None else repr(value if meta["kind"] == "pair" else plain_value(value))
            choices = f" ({' / '.join(meta['choices'])})" if meta["choices"] else ""
            rows.append(f"| `{prefix}.{f.name}` | {meta['kind']} | {default} | {meta['unit']} | {_range_text(meta)} | "
                        f"{meta['doc']}{choices} |")
    return "\n".join(rows)

