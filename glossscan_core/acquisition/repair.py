"""A session's header, checked, and rebuilt when damaged (``glossscan scan resume --repair``).

The header of a session — its plan and backend configuration — is written twice when the session
begins: to ``scan-plan.json`` (atomically) and as the journal's first record. Every ``pass``
record carries the header's digest (:func:`.journal.plan_digest`) and names its step, kind, file
and light, so a header can be checked against the passes recorded under it.

:func:`header` reads and checks the journal's header (a normal resume). :func:`repair_journal`
rebuilds a journal whose header is cut, overwritten or holds another plan: the header comes from
the copy that agrees with every recorded pass (``scan-plan.json`` first, then the journal's own),
every recorded pass must still match its SHA-256, and the new journal holds that header and every
readable record after it. The damaged journal is kept beside it (``journal.jsonl.damaged-TIME``).
What cannot be recovered — no copy of the plan agrees with the passes, a recorded scan is missing
or changed — is raised as :class:`RepairError`, one problem per item, and nothing is changed.
"""

from __future__ import annotations

import json
from pathlib import Path

from ..errors import JournalError, ScanPlanError
from ..imageio import atomic_write_bytes
from .journal import JOURNAL_VERSION, PLAN_FILE, Journal, encode_record, now_iso, plan_digest, repair_hint, sha256_file
from .plan import ScanPlan

__all__ = ["RepairError", "Header", "header", "repair_journal", "write_plan_file"]

_PLAN_FORMAT = "glossscan-scan-plan"


class RepairError(JournalError):
    """What of a damaged session cannot be recovered: ``problems``, one line each."""

    def __init__(self, problems: list[str]):
        self.problems = list(problems)
        super().__init__("; ".join(self.problems))


class Header:
    """A session's plan and backend configuration, with their digest and the time it began.

    source: where it was read, for messages (a file, or "the header of …").
    lamps: how the lamps were switched (``Lights.kind``: none, usb, manual; None if not recorded).
    """

    def __init__(self, raw_plan: dict, backend: dict, created: str, source: str = "the plan",
                 lamps: str | None = None):
        self.raw_plan, self.backend, self.created, self.source = raw_plan, backend, created, source
        self.lamps = lamps
        self.plan = ScanPlan.from_json(raw_plan)
        self.digest = plan_digest(raw_plan, backend)

    def fields(self) -> dict:
        """The fields of the journal's ``begin`` record (Journal.append adds event and version)."""
        return {"time": self.created, "plan": self.raw_plan, "backend": self.backend,
                "steps": len(self.plan.steps()), "plan_sha256": self.digest,
                **({"lamps": self.lamps} if self.lamps is not None else {})}

    def record(self) -> dict:
        """The journal's ``begin`` record of this header."""
        return {"event": "begin", "version": JOURNAL_VERSION, **self.fields()}

    def mismatch(self, records: list[dict]) -> str | None:
        """Why the ``pass`` records were not scanned under this header, or None."""
        steps, lights = self.plan.steps(), self.plan.lights
        for r in records:
            if r.get("event") != "pass":
                continue
            i = r.get("step")
            if r.get("plan_sha256", self.digest) != self.digest:
                return f"its pass of step {i!r} ({r.get('file')!r}) was scanned under another plan or backend"
            if not isinstance(i, int) or not 0 <= i < len(steps):
                return f"a pass is recorded as step {i!r}, but the plan has {len(steps)} steps"
            s = steps[i]
            want = (s.kind, s.file, lights[s.light].name)
            got = (r.get("kind"), r.get("file"), r.get("light"))
            if got != want:
                return (f"step {i + 1} is recorded as the {got[0]} scan {got[1]!r} under {got[2]!r}, but the plan has "
                        f"it as the {want[0]} scan {want[1]!r} under {want[2]!r}")
        return None


def _header_of(raw: dict, source: str) -> Header:
    """A Header from a begin record or scan-plan.json; JournalError saying why it is unusable."""
    if not isinstance(raw.get("plan"), dict) or not isinstance(raw.get("backend"), dict):
        raise JournalError(f"{source} holds no plan and backend configuration")
    try:
        lamps = raw.get("lamps") if isinstance(raw.get("lamps"), str) else None
        head = Header(raw["plan"], raw["backend"], str(raw.get("time") or raw.get("created") or now_iso()), source,
                      lamps)
    except ScanPlanError as exc:
        raise JournalError(f"{source}: {exc}") from exc
    if raw.get("plan_sha256", head.digest) != head.digest:
        raise JournalError(f"{source}: its plan or backend was changed after the session began "
                           "(they no longer match the digest recorded with them)")
    return head


def header(journal: Journal, records: list[dict]) -> Header:
    """The checked header of a journal read by :meth:`Journal.records`; JournalError (pointing to
    ``--repair``) where it is unreadable or does not agree with the recorded passes."""
    hint = repair_hint(journal.folder)
    try:
        head = _header_of(records[0], f"the header of {journal.path}")
    except JournalError as exc:
        raise JournalError(f"{exc}; {hint}") from exc
    why = head.mismatch(records)
    if why:
        raise JournalError(f"the header of {journal.path} does not belong to this session: {why}; {hint}")
    return head


def write_plan_file(folder: Path, head: Header) -> None:
    """Write ``scan-plan.json`` (atomically): the second copy of the header."""
    doc = {"format": _PLAN_FORMAT, "version": JOURNAL_VERSION, "created": head.created, "plan": head.raw_plan,
           "backend": head.backend, "plan_sha256": head.digest, "lamps": head.lamps}
    atomic_write_bytes(Path(folder) / PLAN_FILE, (json.dumps(doc, indent=1, sort_keys=True) + "\n").encode("utf-8"))


def _read_plan_file(folder: Path) -> Header:
    path = folder / PLAN_FILE
    try:
        raw = json.loads(path.read_bytes())
    except FileNotFoundError:
        raise JournalError(f"{path} is missing") from None
    except (OSError, ValueError, RecursionError) as exc:
        raise JournalError(f"{path} is unreadable ({type(exc).__name__})") from exc
    if not isinstance(raw, dict) or raw.get("format") != _PLAN_FORMAT:
        raise JournalError(f"{path} is not a GlossScan scan plan copy")
    return _header_of(raw, str(path))


def repair_journal(folder) -> str:
    """Rebuild the journal of ``folder`` from its header copies and its checksummed scans.

    Returns one line saying what was done. Raises RepairError listing what cannot be recovered
    (then nothing is changed). The caller holds the session's lock.
    """
    folder = Path(folder)
    journal = Journal(folder)
    if journal.exists():
        try:
            head = header(journal, journal.records())
        except JournalError:
            pass
        else:
            try:
                if _read_plan_file(folder).digest == head.digest:
                    return f"{journal.path} is whole: nothing to repair"
            except JournalError:
                pass
            write_plan_file(folder, head)
            return f"{journal.path} is whole; {PLAN_FILE} was missing or damaged and is written again from it"
    records, damaged = journal.scan() if journal.exists() else ([], [])
    if records and records[0]["event"] == "begin" and records[0].get("plan", {}) is None:
        raise RepairError([f"{folder} was imported from a folder of scans, not scanned from a plan; import it again "
                           "into a new folder"])
    passes = [r for r in records if r["event"] == "pass"]
    tried, head, from_copy = [], None, True
    readers = [(True, lambda: _read_plan_file(folder))]
    if records and records[0]["event"] == "begin":
        readers.append((False, lambda: _header_of(records[0], f"the header of {journal.path}")))
    for is_copy, read in readers:
        try:
            candidate = read()
        except JournalError as exc:
            tried.append(str(exc))
            continue
        why = candidate.mismatch(passes)
        if why is None:
            head, from_copy = candidate, is_copy
            break
        tried.append(f"{candidate.source} does not belong to the recorded passes: {why}")
    if head is None:
        raise RepairError([f"the scan plan: no copy of it agrees with the scans ({'; '.join(tried)}); start a new "
                           "session, or restore scan-plan.json from a backup"])
    problems = []
    latest = {r["step"]: r for r in passes}
    for i, r in sorted(latest.items()):
        path = folder / str(r.get("file"))
        if not path.is_file():
            problems.append(f"{path} (step {i + 1}) was recorded as scanned but is missing; restore it from a backup")
        elif sha256_file(path) != r.get("sha256"):
            problems.append(f"{path} (step {i + 1}) no longer matches the checksum recorded when it was scanned; "
                            "restore the original file")
    if problems:
        raise RepairError(problems)
    kept = [r for r in records if r["event"] != "begin"]
    aside = None
    if journal.exists():
        aside = journal.path.with_name(f"{journal.path.name}.damaged-{now_iso().replace(':', '')}")
        atomic_write_bytes(aside, journal.path.read_bytes())   # the damaged journal is never lost
    if not from_copy:   # the copy was missing or damaged: the journal's own header makes it again
        write_plan_file(folder, head)
    repair = {"event": "repair", "time": now_iso(), "header_from": PLAN_FILE if from_copy else "journal",
              "damaged_lines": damaged, "damaged_copy": aside.name if aside else None}
    atomic_write_bytes(journal.path, b"".join(encode_record(r) for r in [head.record(), *kept, repair]))
    source = PLAN_FILE if from_copy else "the journal's own header"
    return (f"journal rebuilt: header from {source}, {len(latest)} recorded scan(s) verified by checksum, "
            f"{len(damaged)} damaged line(s) dropped"
            + (f" (the damaged journal is kept as {aside.name})" if aside else ""))
