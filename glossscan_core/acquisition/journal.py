"""The append-only session journal (``journal.jsonl``): one JSON record per line, each fsynced.

Records (every one has ``event`` and ``time``, ISO 8601 UTC):

- ``begin`` (the header, first line): the plan and the backend configuration the session was
  started with, ``plan_sha256``, the digest of both (:func:`plan_digest`), and ``lamps``, how
  its lamps were switched (none, usb, manual);
- ``pass``: a finished step — ``step``, ``kind``, ``file``, ``sha256``, ``bytes``, ``shape``,
  ``dpi``, ``metadata``, ``plan_sha256``; written only after the file was fsynced and renamed
  into place;
- ``resume``, ``cancelled``, ``error``, ``orphan``, ``repair``: what happened (informational);
- ``complete``: session.json was written.

A crash can tear only the last line (a write without its newline). Reading skips such a line,
and the next append starts on a fresh line, so the journal never loses a finished record.

The header is kept twice: the runner also writes it to ``scan-plan.json`` (:data:`PLAN_FILE`,
atomically, before the journal starts), so that a damaged header can be rebuilt
(:mod:`.repair`).
"""

from __future__ import annotations

import hashlib
import json
import os
from datetime import datetime, timezone
from pathlib import Path

from ..errors import JournalError

__all__ = ["Journal", "JOURNAL_FILE", "PLAN_FILE", "JOURNAL_VERSION", "sha256_file", "now_iso", "plan_digest",
           "encode_record", "repair_hint"]

JOURNAL_FILE = "journal.jsonl"
PLAN_FILE = "scan-plan.json"
JOURNAL_VERSION = 1


def repair_hint(folder) -> str:
    """What to run when a session's journal (or its header) is damaged or missing."""
    return (f"run `glossscan scan resume {folder} --repair` to rebuild the journal from {PLAN_FILE} and the "
            "scans' checksums")


def now_iso() -> str:
    return datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def sha256_file(path, chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def plan_digest(plan: dict | None, backend: dict) -> str:
    """Hex SHA-256 of a session's plan and backend configuration (canonical JSON), as the
    header and every pass record carry it: a header whose plan was changed no longer matches."""
    text = json.dumps({"plan": plan, "backend": backend}, separators=(",", ":"), sort_keys=True)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def encode_record(rec: dict) -> bytes:
    """One journal line: canonical JSON and a newline."""
    return json.dumps(rec, separators=(",", ":"), sort_keys=True).encode("utf-8") + b"\n"


class Journal:
    """The journal of one session folder."""

    def __init__(self, folder):
        self.folder = Path(folder)
        self.path = self.folder / JOURNAL_FILE

    def exists(self) -> bool:
        return self.path.is_file()

    def scan(self) -> tuple[list[dict], list[int]]:
        """Every readable record in order, and the numbers (1-based) of the lines that are not one.

        Nothing about the header is checked (see :meth:`records`); :mod:`.repair` reads this way.
        """
        try:
            lines = self.path.read_bytes().split(b"\n")
        except OSError as exc:
            raise JournalError(f"cannot read the journal {self.path}: {exc.strerror or exc}") from exc
        out, damaged = [], []
        for n, line in enumerate(lines, 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except (json.JSONDecodeError, UnicodeDecodeError, RecursionError):
                rec = None
            if isinstance(rec, dict) and isinstance(rec.get("event"), str):
                out.append(rec)
            else:
                damaged.append(n)
        return out, damaged

    def records(self) -> list[dict]:
        """Every whole record, in order (a torn last line is skipped); the header must be whole."""
        out, damaged = self.scan()
        folder = self.folder
        if damaged and damaged[0] == 1 or not out or out[0]["event"] != "begin":
            raise JournalError(f"{self.path}: its header (the first line, a 'begin' record) is damaged or missing; "
                               + repair_hint(folder))
        if out[0].get("version") != JOURNAL_VERSION:
            raise JournalError(f"{self.path}: journal version {out[0].get('version')!r} is not supported "
                               f"(this glossscan_core writes version {JOURNAL_VERSION})")
        return out

    def append(self, event: str, **fields) -> dict:
        """Append one record and fsync it before returning."""
        rec = {"event": event, "time": now_iso(), **fields}
        if event == "begin":
            rec["version"] = JOURNAL_VERSION
        line = encode_record(rec)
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
