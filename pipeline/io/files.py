"""Files written all or none: through a temporary beside the target and a rename, the temporaries a killed
writer left removed first (:func:`remove_stale`), a file rewritten only when its content changes
(:func:`replace_if_changed`, so that Make sees its old time).  No pandas here: Make's settings split and the
code-deps fragment, run at every call of make, write through it, as :class:`pipeline.io.tables.StageOutputs`
does for the stages' folders."""

from __future__ import annotations

import glob
import os
import re
import shutil
import tempfile
import time
from pathlib import Path

STALE_AFTER_S = 300  # a temporary without a pid in its name is stale after this (s)
STALE_LIVE_S = 86400  # a temporary whose pid is alive is stale after this (s): the pid was reused


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def temp_prefix(name: str) -> str:
    """The prefix of this process's temporaries for ``name``: ``.<name>.tmp-<pid>-``."""
    return f".{name}.tmp-{os.getpid()}-"


def remove_stale(folder: Path, name: str) -> list[Path]:
    """Remove the temporaries ``.<name>.tmp-*`` in ``folder`` a killed writer left behind; return them.

    Stale: the pid in the name is not a running process, or the name has no pid and is older
    than :data:`STALE_AFTER_S`, or it is older than :data:`STALE_LIVE_S` whatever its pid.
    """
    folder = Path(folder)
    pid_re = re.compile(rf"^\.{re.escape(name)}\.tmp-(\d+)-")
    removed = []
    now = time.time()
    for tmp in folder.glob(f".{glob.escape(name)}.tmp-*"):
        try:
            age = now - tmp.lstat().st_mtime
        except FileNotFoundError:
            continue
        m = pid_re.match(tmp.name)
        stale = age > STALE_LIVE_S or (not _pid_alive(int(m.group(1))) if m else age > STALE_AFTER_S)
        if not stale:
            continue
        if tmp.is_dir() and not tmp.is_symlink():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            tmp.unlink(missing_ok=True)
        removed.append(tmp)
    return removed


def _write_temp(path: Path, data: bytes) -> Path:
    """``data`` in a new temporary beside ``path`` (stale ones of ``path`` removed first)."""
    remove_stale(path.parent, path.name)
    fd, tmp = tempfile.mkstemp(prefix=temp_prefix(path.name), dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; a published file has the usual mode
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return Path(tmp)


def write_atomically(path: Path, data: bytes):
    """Write ``data`` to ``path`` through a temporary file beside it and a rename: all or nothing."""
    write_all_atomically({path: data})


def write_all_atomically(files: dict[Path, bytes]):
    """Write several files all or none: every temporary first, then the renames in order (the Make target last).

    If writing any temporary fails, none is renamed and all are removed.  Each rename is atomic;
    the set is published when the last one (the Make target) is.
    """
    temps: list[tuple[Path, Path]] = []
    try:
        for path, data in files.items():
            temps.append((_write_temp(Path(path), data), Path(path)))
        for tmp, path in temps:
            os.replace(tmp, path)
    except BaseException:
        for tmp, _ in temps:
            tmp.unlink(missing_ok=True)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def replace_if_changed(path: Path, data: bytes) -> bool:
    """Write ``data`` atomically unless ``path`` already holds exactly it (its time then stays, for Make).

    Returns whether the file was written.
    """
    path = Path(path)
    if path.is_file() and path.read_bytes() == data:
        return False
    write_atomically(path, data)
    return True
