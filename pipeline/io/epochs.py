"""A tower's chain of surveys: ``[monitoring] previous`` followed back to the first epoch, checked before anything
runs (the Makefile's settings split calls it while it is read; the compare stage again).

Each link is a project folder, relative to the one that names it or absolute.  Refused, each with one located
line naming the projects: a survey that names itself, a chain that comes back to a survey it passed (a cycle:
each make would build the other without end), a previous epoch that is not a project folder, and one that is not
dated before the survey that names it (a comparison needs time to pass: rates divide by it).
"""

from __future__ import annotations

import datetime
import os
import zlib
from pathlib import Path

from ..errors import PipelineError
from .settings import load_settings


def previous_folder(project_dir: Path, previous: str) -> Path:
    """The folder ``previous`` names, from ``project_dir`` (absolute as given, else relative to it)."""
    return Path(project_dir, previous).resolve()


def epoch_chain(project_dir: Path) -> list[tuple[Path, str]]:
    """The earlier epochs of the survey in ``project_dir``, the nearest first: (folder, epoch) each.

    Raises
    ------
    PipelineError naming ``project.toml`` and ``monitoring.previous`` of the survey where the chain breaks.
    """
    here = Path(project_dir).resolve()
    settings = load_settings(here / "project.toml")
    seen, chain = [here], []
    epoch = datetime.date.fromisoformat(settings.project.epoch)
    while settings.monitoring.previous is not None:
        written = settings.monitoring.previous
        where = {"file": str(seen[-1] / "project.toml"), "column": "monitoring.previous", "value": written}
        folder = previous_folder(seen[-1], written)
        if folder == seen[-1]:
            raise PipelineError("names this survey itself as its previous epoch", **where)
        if folder in seen:
            cycle = " -> ".join(str(p) for p in seen[seen.index(folder):] + [folder])
            raise PipelineError(f"the previous epochs form a cycle: {cycle}; the first survey of a tower names none",
                                **where)
        if not (folder / "project.toml").is_file():
            raise PipelineError(f"names {folder}, which is not a project folder (no project.toml)", **where)
        settings = load_settings(folder / "project.toml")
        earlier = datetime.date.fromisoformat(settings.project.epoch)
        if earlier >= epoch:
            raise PipelineError(f"the previous epoch {folder} is dated {earlier.isoformat()}, not before this survey's "
                                f"{epoch.isoformat()}: a comparison needs the earlier survey first", **where)
        chain.append((folder, settings.project.epoch))
        seen.append(folder)
        epoch = earlier
    return chain


# characters Make cannot have in a target's path; such a folder is reached through a link (build/.links/)
MAKE_UNSAFE = frozenset(" \t:#%$;|*?[]\\=")
LINKS = Path(__file__).resolve().parents[2] / "build" / ".links"  # as tools/linked-make.sh names them


def make_safe(folder: Path, kind: str, links: Path = LINKS) -> str:
    """``folder`` as Make can name it: itself, or where its path holds a space or another character Make cannot
    have in a target, a link to it under ``links`` named by ``kind`` and the path's checksum (made, or replaced
    atomically, here; the folder itself is made when it is missing, as the link's target must be one)."""
    text = str(folder)
    if not MAKE_UNSAFE & set(text):
        return text
    Path(folder).mkdir(parents=True, exist_ok=True)
    links.mkdir(parents=True, exist_ok=True)
    link = links / f"{kind}-{zlib.crc32(text.encode())}"
    if not (link.is_symlink() and os.readlink(link) == text):
        temporary = link.with_name(f".{link.name}.{os.getpid()}")
        temporary.unlink(missing_ok=True)
        os.symlink(text, temporary)
        os.replace(temporary, link)
    return str(link)


def previous_make_fragment(project_dir: Path, build_dir: Path) -> str:
    """``settings/previous.mk``: ``PREV_DIR`` (the earlier epoch's project folder) and ``PREV_BUILD`` (its build
    folder, beside this one under the earlier folder's name: CONTRACT.md), resolved on the file system (a link's
    ``..`` is its target's parent) and through links where a path has a space; both empty without
    ``[monitoring] previous``.  Call it after :func:`epoch_chain` has checked the chain."""
    previous = load_settings(Path(project_dir) / "project.toml", ("monitoring",)).monitoring.previous
    lines = ["# written by python -m pipeline settings: the earlier epoch, as Make can name it (pipeline/io/epochs.py)"]
    if previous is None:
        return "\n".join(lines + ["PREV_DIR :=", "PREV_BUILD :="]) + "\n"
    folder = previous_folder(Path(project_dir), previous)
    build = Path(build_dir).resolve().parent / folder.name
    return "\n".join(lines + [f"PREV_DIR := {make_safe(folder, 'project')}",
                               f"PREV_BUILD := {make_safe(build, 'build')}"]) + "\n"
