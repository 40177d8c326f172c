"""Atomic file writes: a reader (or a run killed at any instant) sees the old file or the new one, never a part.

The bytes go to a temporary file in the target's folder (so that the rename cannot cross file
systems), which is flushed and fsynced, then renamed over the target with :func:`os.replace`;
the folder is fsynced so that the rename itself survives a crash. A write that fails removes
its temporary file; one killed outright leaves it behind under a name ending in
:data:`TEMP_SUFFIX`, which :func:`remove_temporaries` clears and nothing else ever reads.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO

TEMP_SUFFIX = ".ffsm-tmp"
"""Ending of the temporary files (``.<target name>.<random>.ffsm-tmp``)."""


def fsync_folder(folder: str | Path) -> None:
    """Make the renames and deletions inside ``folder`` durable (no-op where folders cannot be opened)."""
    if os.name != "posix":
        return
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write(path: str | Path, write: Callable[[IO[bytes]], object]) -> Path:
    """Replace ``path`` by what ``write`` writes into the binary file it is given, atomically.

    ``write`` may raise: then ``path`` is left as it was and the temporary file is removed. The file
    gets the permissions ``open()`` would give a new one (0666 less the umask). Returns ``path``.
    """
    path = Path(path)
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=TEMP_SUFFIX)
    tmp = Path(tmp_name)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            # mkstemp's file is private (0600); the written file gets the mode a plain open() would give it.
            os.fchmod(f.fileno(), 0o666 & ~_umask())
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
    fsync_folder(path.parent)
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    """:func:`atomic_write` of ``text`` in UTF-8."""
    return atomic_write(path, lambda f: f.write(text.encode("utf-8")))


def remove_temporaries(folder: str | Path) -> list[Path]:
    """Delete the temporary files that writes killed in ``folder`` left behind; returns them."""
    stale = sorted(Path(folder).glob(f".*{TEMP_SUFFIX}"))
    for p in stale:
        with contextlib.suppress(FileNotFoundError):
            p.unlink()
    return stale
