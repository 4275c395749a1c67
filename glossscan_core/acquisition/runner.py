"""The session runner: carry out a scan plan pass by pass, so that no finished pass is ever lost.

For each step of the plan (:meth:`ScanPlan.steps`): ask the user to place the target or turn the
sheet when that changes (a physical scanner only), switch the lamps, scan, encode the image,
write it to a temporary file in the session folder, fsync it, rename it to its final name
(:func:`glossscan_core.imageio.atomic_write_bytes`), and append a ``pass`` record with its
SHA-256 to the journal (fsynced) — all before the next step starts. A session killed at any
moment (even kill -9) resumes with :func:`resume_session`: the journal says which steps are
done, each of their files must still match its checksum, temporary files are removed, and a
finished file that missed its journal record is moved aside (never overwritten, never taken
for whole) and scanned again. When every step is done the runner writes session.json
(format v1, :mod:`glossscan_core.session`) with the drift between the first pass and its repeat,
and with every pass registered to the first (:func:`write_registered_session`).

One process at a time writes a session: :func:`run_session` and :func:`resume_session` hold its
lock (:func:`session_lock`) throughout. The session's header (plan and backend) is written to
``scan-plan.json`` as well as to the journal, so that a damaged header can be rebuilt
(:mod:`.repair`, ``resume_session(repair=True)``).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import imagecodecs
import numpy as np
import tifffile

from ..errors import (AcquisitionError, BusyError, JournalError, RegistrationError, ScanCancelledError, ScanPlanError,
                      printable)
from ..imageio import atomic_write_bytes, read_image
from ..locks import exclusive_lock, lock_path
from ..registration import register, register_session
from ..session import SESSION_FILE, load_session, open_pass, session_document, write_session
from .base import Backend, Light, ScanResult, check_cancel
from .journal import JOURNAL_FILE, PLAN_FILE, Journal, now_iso, repair_hint, sha256_file
from .plan import ScanPlan, Step, with_settings
from .repair import Header, header, repair_journal, write_plan_file

__all__ = ["run_session", "resume_session", "SessionProgress", "Lights", "session_state", "session_folder",
           "session_lock", "encode_scan", "write_registered_session"]


@dataclass(frozen=True)
class SessionProgress:
    """What the runner is doing: step ``step`` (1-based) of ``steps``, ``lines`` of ``lines_total`` read."""

    step: int
    steps: int
    kind: str
    light: str
    lines: int = 0
    lines_total: int = 0
    message: str = ""

    def __str__(self):
        lines = f", lines {self.lines}/{self.lines_total}" if self.lines_total else ""
        return f"pass {self.step} of {self.steps} ({self.kind}, {self.light}){lines}{' — ' + self.message if self.message else ''}"


class Lights:
    """How the lamps of each step are switched. The base class does nothing (the scanner's own
    lamp only, or the simulator); see :mod:`.lamps` (USB controller) and :mod:`.manual`.
    ``kind`` (the CLI's ``--lamps`` value) is kept in the session's header."""

    kind = "none"

    def set(self, light: Light | None, step: Step) -> None:
        """Switch the lamps for ``step`` (``light`` None: every external lamp off, a dark frame)."""

    def during_scan(self):
        """Context manager held while the scanner reads (keep-alive, checks after the scan)."""
        return contextlib.nullcontext()

    def off(self) -> None:
        """Every external lamp off (end of session, error, cancel)."""


Prompt = Callable[[str], None]


def encode_scan(image: np.ndarray, file_format: str, dpi: float) -> bytes:
    """A scan as PNG (with its dpi in pHYs) or TIFF bytes, lossless, 8 or 16 bit."""
    if file_format == "tiff":
        buf = io.BytesIO()
        tifffile.imwrite(buf, image, photometric="rgb" if image.shape[2] == 3 else "minisblack",
                         resolution=(dpi, dpi), resolutionunit="INCH")
        return buf.getvalue()
    data = imagecodecs.png_encode(image if image.shape[2] != 1 else image[..., 0], level=3)
    return _png_with_dpi(data, dpi)


def _png_with_dpi(data: bytes, dpi: float) -> bytes:
    """Insert a pHYs chunk (pixels per metre) after IHDR."""
    import struct
    import zlib
    ppm = int(round(dpi / 0.0254))
    body = b"pHYs" + struct.pack(">IIB", ppm, ppm, 1)
    chunk = struct.pack(">I", 9) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)
    end_ihdr = 8 + 8 + 13 + 4
    return data[:end_ihdr] + chunk + data[end_ihdr:]


def session_state(folder) -> dict:
    """Done and pending steps of a session folder: {"plan", "backend", "done", "pending", "complete"}."""
    folder = session_folder(folder, must_exist=True)
    journal, records, head = _read_journal(folder)
    done = {r["step"] for r in records if r["event"] == "pass"}
    return {"plan": head.plan, "backend": head.backend, "done": sorted(done),
            "pending": [s.index for s in head.plan.steps() if s.index not in done],
            "complete": any(r["event"] == "complete" for r in records)}


def _read_journal(folder: Path):
    """(journal, records, checked header) of a session started by :func:`run_session`."""
    journal = Journal(folder)
    if not journal.exists():
        if (folder / PLAN_FILE).is_file():
            raise JournalError(f"{folder} holds {PLAN_FILE} but no {JOURNAL_FILE}; {repair_hint(folder)}")
        raise JournalError(f"{folder} holds no {JOURNAL_FILE}, so no session was started there; "
                           "start one with `glossscan scan run`")
    records = journal.records()
    if records[0].get("plan", {}) is None:
        raise JournalError(f"{folder} was imported from a folder of scans, not scanned from a plan; there is "
                           "nothing to resume (import again into a new folder if it was cut short)")
    return journal, records, header(journal, records)


def session_folder(path, must_exist: bool) -> Path:
    """``path`` as a session folder, checked before anything touches it: a legal name (no NUL or
    control characters, short enough for its lock file ``.NAME.lock`` beside it), a folder if it
    exists, and existing when ``must_exist``. Raises AcquisitionError saying what is wrong."""
    text = os.fspath(path)
    shown = printable(text)
    if not text or not text.isprintable():
        raise AcquisitionError(f"the session folder name {shown} is empty or holds a NUL or control character; "
                               "choose a plain folder name")
    folder = Path(text).absolute()
    if folder.parent == folder:
        raise AcquisitionError(f"{shown} is the root of the file system; choose a session folder below it")
    if len(os.fsencode(f".{folder.name}.lock")) > 255:
        raise AcquisitionError(f"the session folder name {folder.name[:40]}… is {len(os.fsencode(folder.name))} "
                               "bytes long; choose a name of at most 249 bytes (its lock file .NAME.lock sits "
                               "beside it)")
    try:
        is_dir = folder.is_dir()
        exists = is_dir or folder.exists()
    except OSError as exc:
        raise AcquisitionError(f"cannot use {shown} as a session folder: {exc.strerror or exc}") from exc
    if exists and not is_dir:
        raise AcquisitionError(f"{shown} is a file, not a folder; give a session folder")
    if must_exist and not exists:
        raise AcquisitionError(f"{shown} does not exist; give the folder of a session started with "
                               "`glossscan scan run`")
    ancestor = folder.parent
    while not ancestor.exists() and ancestor.parent != ancestor:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise AcquisitionError(f"{printable(ancestor)} is a file, so no session folder can be made below it; "
                               "give another folder")
    return Path(text)


#: how long a session's lock is waited for (s): a process that only checks the folder and refuses
#: holds it for milliseconds, one that scans holds it throughout
LOCK_GRACE_S = 0.5


@contextlib.contextmanager
def session_lock(folder: Path):
    """Hold the session's exclusive lock (:func:`glossscan_core.locks.exclusive_lock`, the file
    ``.NAME.lock`` beside the folder, whose parent is made if need be); BusyError when another
    process holds it for LOCK_GRACE_S."""
    deadline = time.monotonic() + LOCK_GRACE_S
    folder = Path(folder).resolve()   # one lock for every path to the folder (symbolic links, '..')
    try:
        folder.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise AcquisitionError(f"cannot create the folder {printable(folder.parent)}: {exc.strerror or exc}") from exc
    with contextlib.ExitStack() as stack:
        while True:
            try:
                stack.enter_context(exclusive_lock(folder, "the session"))
                break
            except BusyError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.02)
            except OSError as exc:
                raise AcquisitionError(f"cannot create the lock file {printable(lock_path(folder))}: "
                                       f"{exc.strerror or exc}; the folder that holds the session must be "
                                       "writable") from exc
        yield


def run_session(folder, plan: ScanPlan, backend: Backend, lights: Lights | None = None,
                prompt: Prompt | None = None, progress: Callable[[SessionProgress], None] | None = None,
                cancel: threading.Event | None = None) -> Path:
    """Start a new session in ``folder`` (which must not exist or be empty) and scan the plan.

    Holds the session's lock (:func:`session_lock`) throughout. Returns the session folder once
    session.json is written. Raises ScanCancelledError on cancel, BusyError when another process
    is writing the folder, and AcquisitionError subclasses on device errors; the session then
    stays resumable.
    """
    folder = session_folder(folder, must_exist=False)
    _check_plan(plan, backend)
    with session_lock(folder):
        _check_new(folder)
        folder.mkdir(exist_ok=True)
        lights = lights or Lights()
        head = Header(plan.to_json(), backend.config(), now_iso(), lamps=lights.kind)
        write_plan_file(folder, head)   # the header's second copy, before the journal starts
        journal = Journal(folder)
        journal.append("begin", **head.fields())
        return _carry_out(folder, journal, head, backend, lights, prompt, progress, cancel)


def _check_new(folder: Path) -> None:
    if folder.exists() and any(folder.iterdir()):
        if Journal(folder).exists() or (folder / PLAN_FILE).exists():
            raise ScanPlanError(f"{folder} already holds a session; resume it (`glossscan scan resume {folder}`) "
                                "or choose another folder")
        raise ScanPlanError(f"{folder} exists and is not empty; choose a new folder for the session")


def resume_session(folder, backend: Backend | None = None, lights: Lights | None = None,
                   prompt: Prompt | None = None, progress: Callable[[SessionProgress], None] | None = None,
                   cancel: threading.Event | None = None, repair: bool = False,
                   notify: Callable[[str], None] | None = None) -> Path:
    """Go on with a session started by :func:`run_session`, after a crash, kill or cancel.

    ``backend`` None rebuilds the one the session was started with (:func:`make_backend`).
    ``repair`` first rebuilds a journal whose header is damaged (:func:`.repair.repair_journal`;
    RepairError lists what cannot be recovered). ``notify(line)`` hears what is being done. Holds
    the session's lock throughout; a complete session is left as it is.
    """
    folder = session_folder(folder, must_exist=True)
    notify = notify or (lambda line: None)
    with session_lock(folder):
        if repair and (Journal(folder).exists() or (folder / PLAN_FILE).is_file()):
            notify(repair_journal(folder))
        journal, records, head = _read_journal(folder)
        done = sorted({r["step"] for r in records if r["event"] == "pass"})
        if any(r["event"] == "complete" for r in records):
            notify(f"{folder} is complete: nothing to resume")
            return folder
        if backend is None:
            from .backends import make_backend
            backend = make_backend(head.backend)
        elif backend.config().get("backend") != head.backend.get("backend"):
            raise ScanPlanError(f"{folder} was started with the {head.backend.get('backend')!r} backend, "
                                f"not {backend.name!r}; resume it with the same backend")
        lights = lights or Lights()
        external = any(not light.scanner_lamp for light in head.plan.lights)
        if external and head.lamps in ("usb", "manual") and lights.kind == "none":
            raise ScanPlanError(f"{folder} was scanned with lamps switched ({head.lamps}), and its remaining passes "
                                f"need them; resume it with `--lamps {head.lamps}` (or the other of usb and manual)")
        notify(f"resuming {folder}: {len(done)} scan(s) done, {len(head.plan.steps()) - len(done)} to go")
        journal.append("resume", done=done, lamps=lights.kind)
        return _carry_out(folder, journal, head, backend, lights, prompt, progress, cancel)


def _check_plan(plan: ScanPlan, backend: Backend) -> None:
    caps = backend.capabilities(plan.settings.device)
    if not caps.supports_dpi(plan.settings.dpi):
        raise ScanPlanError(f"the device cannot scan at {plan.settings.dpi:g} dpi; it offers {caps.describe_dpi()}")
    if plan.settings.bit_depth not in caps.bit_depths:
        raise ScanPlanError(f"the device cannot scan {plan.settings.bit_depth}-bit; it offers "
                            f"{', '.join(map(str, caps.bit_depths))} bit")
    needs_lamp_off = plan.dark or any(not light.scanner_lamp for light in plan.lights)
    if needs_lamp_off and not caps.lamp_off_scan:
        raise ScanPlanError("the plan needs scans with the scanner's own lamp off (dark frames or external "
                            "lamps) but this device has no lamp-off-scan option; use a SANE genesys scanner, "
                            "or plan rotate-and-rescan passes under the scanner's lamp without dark frames")


def _recover(folder: Path, journal: Journal, steps: list[Step]) -> dict[int, dict]:
    """Check finished steps against their checksums; clear temporaries; move orphans aside."""
    done = journal.passes()
    for rec in done.values():
        path = folder / rec["file"]
        if not path.is_file():
            raise JournalError(f"{path} was recorded as scanned (step {rec['step'] + 1}) but is missing; "
                               "restore it from a backup, or start a new session")
        if sha256_file(path) != rec["sha256"]:
            raise JournalError(f"{path} no longer matches the checksum recorded when it was scanned; a raw "
                               "scan was changed. Restore the original file, or start a new session")
    for tmp in folder.glob(".*.tmp"):  # half-written files of an interrupted write: never used
        tmp.unlink()
    for step in steps:
        path = folder / step.file
        if step.index not in done and path.exists():
            # Renamed into place but killed before the journal record: moved aside, rescanned.
            aside = path.with_name(f"{path.name}.unrecorded-{now_iso().replace(':', '')}")
            os.replace(path, aside)
            journal.append("orphan", step=step.index, file=step.file, moved_to=aside.name)
    return done


def _placement(step: Step, plan: ScanPlan) -> str:
    light = plan.lights[step.light]
    if step.kind == "dark":
        return "dark"
    if step.kind == "white":
        return "white"
    return f"sheet@{light.rotation}"


def _carry_out(folder, journal, head, backend, lights, prompt, progress, cancel) -> Path:
    """Scan every step not done yet, then write session.json. A file system error (disk full,
    read-only, the folder removed) becomes an AcquisitionError; the finished passes are kept."""
    try:
        return _scan_and_write(folder, journal, head, backend, lights, prompt, progress, cancel)
    except OSError as exc:
        lights.off()
        error = AcquisitionError(f"writing the session {folder} failed: {exc.strerror or exc}; free space or fix "
                                 f"the folder, then run `glossscan scan resume {folder}`")
        with contextlib.suppress(OSError):
            journal.append("error", error="OSError", message=str(error))
        raise error from exc


def _scan_and_write(folder, journal, head, backend, lights, prompt, progress, cancel) -> Path:
    plan = head.plan
    steps = plan.steps()
    done = _recover(folder, journal, steps)
    n = len(steps)
    physical = getattr(backend, "physical", True)
    placed = None
    try:
        for step in steps:
            if step.index in done:
                continue
            check_cancel(cancel)
            light = plan.lights[step.light]
            where = _placement(step, plan)
            if physical and prompt is not None and where != placed:
                prompt(_placement_message(step, light))
            placed = where
            lights.set(None if step.kind == "dark" else light, step)
            settings = with_settings(plan, lamp_off=step.kind == "dark" or not light.scanner_lamp).settings

            def lines(done_, total, step=step, light=light):
                if progress is not None:
                    progress(SessionProgress(step.index + 1, n, step.kind, light.name, done_, total))
                check_cancel(cancel)

            if progress is not None:
                progress(SessionProgress(step.index + 1, n, step.kind, light.name, message="scanning"))
            with lights.during_scan():
                result = backend.scan(settings, light, step.target, progress=lines, cancel=cancel, label=step.file)
            _check_result(result, plan, step, folder, journal)
            data = encode_scan(result.image, plan.file_format, result.dpi)
            atomic_write_bytes(folder / step.file, data)   # temp file, fsync, rename, fsync folder
            journal.append("pass", step=step.index, kind=step.kind, light=light.name, file=step.file,
                           sha256=hashlib.sha256(data).hexdigest(), bytes=len(data),
                           shape=list(result.image.shape), bit_depth=result.bit_depth, dpi=result.dpi,
                           metadata=result.metadata, plan_sha256=head.digest)
    except ScanCancelledError as exc:
        journal.append("cancelled", message=str(exc))
        lights.off()
        raise
    except AcquisitionError as exc:
        journal.append("error", error=type(exc).__name__, message=str(exc))
        lights.off()
        raise
    lights.off()
    if progress is not None:
        progress(SessionProgress(n, n, "registration", "", message="registering every pass to the first"))
    path = _write_session(folder, journal, plan, backend)
    journal.append("complete", session=SESSION_FILE)
    return path


def _placement_message(step: Step, light: Light) -> str:
    if step.kind == "dark":
        return "Dark frames: leave the platen empty and the lid closed (every lamp will be off)."
    if step.kind == "white":
        return "Place the white reference on the platen, covering the scan area, and close the lid."
    turn = f" turned {light.rotation}° counter-clockwise from its first position" if light.rotation else ""
    return f"Place the sheet on the platen{turn}, and close the lid."


def _check_result(result: ScanResult, plan: ScanPlan, step: Step, folder: Path, journal: Journal) -> None:
    img = result.image
    if img.ndim != 3 or img.dtype not in (np.uint8, np.uint16):
        raise AcquisitionError(f"the {step.kind} scan of step {step.index + 1} gave a {img.dtype} array of "
                               f"shape {img.shape}, not an (H, W, C) 8/16-bit image (a backend bug)")
    if result.bit_depth != plan.settings.bit_depth:
        raise AcquisitionError(f"step {step.index + 1} came back {result.bit_depth}-bit, but the plan asks for "
                               f"{plan.settings.bit_depth}-bit; the device ignored the bit depth setting")
    if abs(result.dpi - plan.settings.dpi) > 1e-6:
        raise AcquisitionError(f"step {step.index + 1} came back at {result.dpi:g} dpi, but the plan asks for "
                               f"{plan.settings.dpi:g} dpi; choose a resolution the device offers exactly")
    first = next((r for r in journal.records() if r["event"] == "pass"), None)
    if first is not None and tuple(first["shape"]) != img.shape:
        raise AcquisitionError(f"step {step.index + 1} is {img.shape[1]} × {img.shape[0]} px with {img.shape[2]} "
                               f"channel(s), but {first['file']} is {first['shape'][1]} × {first['shape'][0]} px with "
                               f"{first['shape'][2]}; every pass of a session must have the same size")


def _drift(folder: Path, first: str, again: str) -> dict:
    """Change of the repeat of the first pass: brightness (lamp drift) and placement (registration)."""
    a = read_image(folder / first)
    b = read_image(folder / again)
    fa, fb = a.array.astype(np.float32), b.array.astype(np.float32)
    mean_a = fa.reshape(-1, fa.shape[2]).mean(0, dtype=np.float64)
    mean_b = fb.reshape(-1, fb.shape[2]).mean(0, dtype=np.float64)
    drift = {"file": again, "of": first,
             "relative_mean_change": [round(float(x), 6) for x in (mean_b / np.maximum(mean_a, 1e-12) - 1)],
             "rms_difference": round(float(np.sqrt(np.mean((fb - fa) ** 2, dtype=np.float64)) / a.max_code), 6)}
    try:
        drift["registration"] = register(fa, fb).as_dict()
    except RegistrationError as exc:
        drift["registration"] = {"error": str(exc)}
    return drift


def write_registered_session(folder: Path, doc: dict, journal: Journal) -> Path:
    """Write session.json ``doc``, register every pass to the first and write it again with
    the transforms and residuals (``passes[i].registration``).

    The raw scans are never resampled: reconstruct warps them as it reads. Registration uses the
    shading-invariant features of :mod:`glossscan_core.registration` (the sheet's edges, print,
    fiducials). A pass that does not register reliably (:attr:`Registration.reliable`) gets no
    transform; why is recorded in the journal and in ``metadata.registration.unregistered``.
    """
    write_session(folder, doc)
    session = load_session(folder)
    try:
        entries, problems = register_session(session, {p.index: open_pass(session, p) for p in session.passes})
    except RegistrationError as exc:
        entries, problems = {}, {"reference": str(exc)}
    for index, entry in entries.items():
        doc["passes"][index]["registration"] = entry
    if problems:  # those passes are taken as lying where the reference lies; rotated ones are retried by reconstruct
        doc["metadata"]["registration"] = {"unregistered": problems}
    journal.append("registration", passes={doc["passes"][i]["file"]: e for i, e in entries.items()},
                   unregistered=problems)
    write_session(folder, doc)
    load_session(folder)  # what is written must load
    return folder


def _write_session(folder: Path, journal: Journal, plan: ScanPlan, backend: Backend) -> Path:
    done = journal.passes()
    by_kind = {(s.kind, s.light): done[s.index] for s in plan.steps()}
    passes = []
    for i, light in enumerate(plan.lights):
        rec = by_kind[("sheet", i)]
        entry = {"file": rec["file"], "role": light.role,
                 "light": {"direction": list(light.direction), "name": light.name,
                           "intensity": float(rec["metadata"].get("exposure", light.intensity))
                           if not plan.white else light.intensity}}
        if ("white", i) in by_kind:
            entry["white"] = by_kind[("white", i)]["file"]
        if ("dark", i) in by_kind:
            entry["dark"] = by_kind[("dark", i)]["file"]
        if light.rotation:
            entry["rotation_deg"] = light.rotation
        passes.append(entry)
    metadata = {"journal": journal.path.name, "plan": plan.to_json(),
                "checksums": {r["file"]: r["sha256"] for r in done.values()}}
    if ("drift", 0) in by_kind:
        metadata["drift"] = _drift(folder, by_kind[("sheet", 0)]["file"], by_kind[("drift", 0)]["file"])
    records = journal.records()
    doc = session_document(plan.settings.dpi, created=records[0]["time"],
                           device={**backend.config(), "bit_depth": plan.settings.bit_depth}, transfer="linear",
                           white_reflectance=plan.white_reflectance, passes=passes, metadata=metadata)
    return write_registered_session(folder, doc, journal)
