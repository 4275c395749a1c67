"""The append-only session journal (``journal.jsonl``): one JSON record per line, each fsynced.

Records (every one has ``event`` and ``time``, ISO 8601 UTC):

- ``begin``: the plan and the backend configuration the session was started with (first line);
- ``pass``: a finished step — ``step``, ``kind``, ``file``, ``sha256``, ``bytes``, ``shape``,
  ``dpi``, ``metadata``; written only after the file was fsynced and renamed into place;
- ``resume``, ``cancelled``, ``error``: what happened (informational);
- ``complete``: session.json was written.

A crash can tear only the last line (a write without its newline). Reading skips such a line,
and the next append starts on a fresh line, so the journal never loses a finished record.
"""

from __future__ import annotations

import hashlib
import json
import os
from datetime import datetime, timezone
from pathlib import Path

from ..errors import JournalError

__all__ = ["Journal", "JOURNAL_FILE", "sha256_file", "now_iso"]

JOURNAL_FILE = "journal.jsonl"
JOURNAL_VERSION = 1


def now_iso() -> str:
    return datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def sha256_file(path, chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


class Journal:
    """The journal of one session folder."""

    def __init__(self, folder):
        self.folder = Path(folder)
        self.path = self.folder / JOURNAL_FILE

    def exists(self) -> bool:
        return self.path.is_file()

    def records(self) -> list[dict]:
        """Every whole record, in order (a torn last line is skipped)."""
        try:
            lines = self.path.read_bytes().split(b"\n")
        except OSError as exc:
            raise JournalError(f"cannot read the journal {self.path}: {exc}") from exc
        out = []
        for n, line in enumerate(lines, 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except (json.JSONDecodeError, UnicodeDecodeError):
                # Only a torn write (a crash mid-append) leaves a line like this; a resumed
                # session starts the next record on a new line, so it may sit anywhere.
                continue
            if not isinstance(rec, dict) or "event" not in rec:
                raise JournalError(f"{self.path} line {n} is not a journal record; the file is not a "
                                   "GlossScan journal or was edited by hand")
            out.append(rec)
        if not out or out[0]["event"] != "begin":
            raise JournalError(f"{self.path} does not start with a 'begin' record; it is not a GlossScan "
                               "journal (move it away to start a new session here)")
        if out[0].get("version") != JOURNAL_VERSION:
            raise JournalError(f"{self.path}: journal version {out[0].get('version')!r} is not supported "
                               f"(this glossscan_core writes version {JOURNAL_VERSION})")
        return out

    def append(self, event: str, **fields) -> dict:
        """Append one record and fsync it before returning."""
        rec = {"event": event, "time": now_iso(), **fields}
        if event == "begin":
            rec["version"] = JOURNAL_VERSION
        line = json.dumps(rec, separators=(",", ":"), sort_keys=True).encode("utf-8") + b"\n"
        fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND | getattr(os, "O_BINARY", 0), 0o666)
        try:
            size = os.fstat(fd).st_size
            if size:  # a torn last line must not swallow this record
                with open(self.path, "rb") as f:
                    f.seek(size - 1)
                    if f.read(1) != b"\n":
                        line = b"\n" + line
            os.write(fd, line)
            os.fsync(fd)
        finally:
            os.close(fd)
        if event == "begin":  # the journal's own directory entry must survive a crash too
            from ..imageio import fsync_dir
            fsync_dir(self.folder)
        return rec

    def passes(self) -> dict[int, dict]:
        """Finished steps: step index -> its 'pass' record."""
        return {r["step"]: r for r in self.records() if r["event"] == "pass"}
