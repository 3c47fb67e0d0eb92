"""Checks on the paths a command will write, made before any work: one line naming the path.

A command that would write into a directory given as a file, under a file given as a folder, or
into a folder it cannot write (permissions, a read-only filesystem) should say so at once, not
after an hour of work or as a traceback from the final rename. Each check writes and removes an
empty probe file in the folder (or in its nearest existing ancestor, where the write would
create it): the only test that sees every cause (`os.access` answers for permissions, not for
every filesystem and attribute that refuses a write).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

from endomd_batch.errors import InputError


def _reason(exc: OSError) -> str:
    return exc.strerror or type(exc).__name__


def _probe_folder(folder: Path, shown: Path) -> None:
    """Fail unless a file can be created in `folder`, or (when it does not exist yet) in its
    nearest existing ancestor, where the write would create it; leaves nothing behind."""
    existing = next(p for p in (folder, *folder.parents) if p.exists() or p == p.parent)
    if not existing.is_dir():
        raise InputError(f"cannot create a folder under {existing}: it is a file", shown)
    try:
        fd, probe = tempfile.mkstemp(prefix=".endomd-write-probe.", dir=existing)
    except OSError as exc:
        raise InputError(f"cannot write in {existing} ({_reason(exc)})", shown) from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(probe)


def writable_file(path: str | Path, what: str = "output file", example: str | None = None) -> Path:
    """`path` is a file this process can create or replace."""
    path = Path(path)
    if path.is_dir():
        hint = f" (e.g. {path / example})" if example else ""
        raise InputError(f"is a folder, but the {what} is a file path{hint}", path)
    _probe_folder(path.absolute().parent, path)
    return path


def writable_dir(path: str | Path, what: str = "output folder") -> Path:
    """`path` is a folder this process can write into (it may not exist yet)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(f"is a file, but the {what} is a folder", path)
    _probe_folder(path.absolute(), path)
    return path
