"""Exclusive, non-blocking locks on folders, so that two processes never write one output or session.

A lock is an advisory OS lock (``flock`` on POSIX, ``msvcrt.locking`` on Windows) held on a small
file: ``.NAME.lock`` beside the folder, so a folder that does not exist yet can be locked and the
lock file never ends up inside a published map set. The OS drops the lock when the process ends,
however it ends (``kill -9`` included), so a stale lock file never blocks a later run. The holder
removes the file when it is done; a process that opened it just before then finds, once it holds
the lock, that the path no longer names the file it locked, and starts again on a fresh one.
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
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | getattr(os, "O_BINARY", 0), 0o644)
        if not _try_lock(fd):
            os.close(fd)
            raise BusyError(f"{what} {Path(folder).absolute()} is in use by another GlossScan process "
                            f"(it holds {path}); wait for it to finish or choose another folder")
        try:
            current = os.stat(path)
        except FileNotFoundError:
            current = None
        mine = os.fstat(fd)
        if current is not None and (current.st_ino, current.st_dev) == (mine.st_ino, mine.st_dev):
            break
        os.close(fd)   # the holder before us removed the file after we opened it: lock the new one
    try:
        yield path
    finally:
        with contextlib.suppress(OSError):
            os.unlink(path)   # while still held: nobody can hold the removed file after us
        os.close(fd)          # closing the descriptor releases the lock
