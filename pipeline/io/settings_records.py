"""project.toml split into one JSON file per table, for Make (docs/architecture.md).

Each stage depends on the tables it declares (its module's ``SETTINGS``) through these files, so that a change to
one table of project.toml re-runs only the stages that read it.
"""

from __future__ import annotations

import json
from pathlib import Path

from .files import replace_if_changed
from .settings import Settings


def write_table_records(settings: Settings, folder: Path) -> list[str]:
    """Write ``<folder>/<table>.json`` for every table, leaving a file whose content is unchanged untouched.

    Make compares the files' times: a stage that depends only on ``adjustment.json`` is not re-run
    when another table of project.toml changes.  Returns the names of the files rewritten.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    changed = []
    for name, record in settings.table_records().items():
        text = json.dumps(record, indent=2, sort_keys=True) + "\n"
        if replace_if_changed(folder / f"{name}.json", text.encode()):
            changed.append(name)
    return changed
