"""Exclusive, non-blocking locks on folders, so that two processes never write one output or session.

A lock is an advisory OS lock (``flock`` on POSIX, ``msvcrt.locking`` on Windows) held on a small
file: ``.NAME.lock`` beside the folder, so a folder that does not exist yet can be locked and the
lock file never ends up inside a published map set. The OS drops the lock when the process ends,
however it ends (``kill -9`` included), so a stale lock file never blocks a later run; the file
itself is left in place (removing it would race with a process that just opened it).
"""
from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Iterator

from .errors import BusyError

__all__ = ["lock_path", "exclusive_lock"]


def lock_path(folder) -> Path:
    """The lock file of ``folder``: ``.NAME.lock`` in its parent folder."""
    folder = Path(folder).absolute()
    return folder.with_name(f".{folder.name}.lock")


def _try_lock(fd: int) -> bool:
    if os.name == "nt":
        import msvcrt
        try:
            msvcrt.locking(fd, msvcrt.LK_NBLCK, 1)
        except OSError:
            return False
        return True
    import fcntl
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    return True


@contextlib.contextmanager
def exclusive_lock(folder, what: str) -> Iterator[Path]:
    """Hold the exclusive lock of ``folder`` for the body; yields the lock file's path.

    what: what the folder is, for the message (e.g. "the output folder", "the session").
    Raises :class:`BusyError` at once when another process holds it. The parent folder must exist.
    """
    path = lock_path(folder)
    fd = os.open(path, os.O_RDWR | os.O_CREAT | getattr(os, "O_BINARY", 0), 0o644)
    try:
        if not _try_lock(fd):
            raise BusyError(f"{what} {Path(folder).absolute()} is in use by another GlossScan process "
                            f"(it holds {path}); wait for it to finish or choose another folder")
        yield path
    finally:
        os.close(fd)   # closing the descriptor releases the lock
