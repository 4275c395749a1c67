"""``glossscan batch``: every session under a folder reconstructed on a Dask cluster, resumably.

Each session folder below ``SESSIONS_DIR`` (a folder holding session.json, at any depth; hidden
folders and symbolic links to folders are not entered, nor is a session's own folder) becomes one
Dask task that reconstructs it into ``MAPS_DIR/<the session's path relative to SESSIONS_DIR>``
with :func:`glossscan_core.reconstruct.reconstruct`. The tasks run on a ``LocalCluster`` (one
worker process per core, one thread each) or on an existing ``dask.distributed`` cluster.

``MAPS_DIR`` holds::

    <sheet>/                            the map set of SESSIONS_DIR/<sheet>
    batch-report.md, batch-report.json  the batch report (written atomically at the end)
    .glossscan-batch/<sheet>/entry.json the ledger entry of each map set

A ledger entry records the sha256 of the session's inputs (session.json and every file it names:
passes, white references, dark frames, colour correction), the options, and the size of every
file of the published map set (and report.json's sha256). A task holds the entry's lock
(:func:`glossscan_core.locks.exclusive_lock`) from its first look to its last write and

- skips the sheet when the entry says done, the inputs' checksums and the options match and the
  map set's files are all there as recorded;
- otherwise writes the entry as "started", reconstructs (replacing, where needed, only a map set
  the ledger lists for that path and whose report.json names that session) and writes it as
  "done". An entry left "started" by a killed run marks the map set as the batch's own, so the
  rerun may replace it; reconstruct's claim recovers the half-published leftovers
  (:mod:`glossscan_core.outputs`).

A sheet's error (GlossScanError, OSError, MemoryError) is its result, one line, and never stops
the others. Dask reruns a task whose worker died (``--retries`` times, the scheduler's
``allowed-failures``) or that raised anything else.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from collections.abc import Callable, Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import TextIO

from .errors import GlossScanError, OutputExistsError, SessionError, one_line, printable

__all__ = ["LEDGER_DIR", "REPORT_JSON", "REPORT_MD", "ProgressDisplay", "SheetJob", "batch_client", "cores",
           "find_sessions", "input_checksums", "ledger_entry", "process_sheet", "render_markdown", "run_batch",
           "write_batch_report"]

#: the batch's own folder in MAPS_DIR: the ledger, one entry per map set (:func:`ledger_entry`)
LEDGER_DIR, LEDGER_ENTRY = ".glossscan-batch", "entry.json"
REPORT_MD, REPORT_JSON = "batch-report.md", "batch-report.json"
LEDGER_FORMAT, REPORT_FORMAT, FORMAT_VERSION = "glossscan-batch-ledger", "glossscan-batch-report", 1
#: bytes read at a time when a file is checksummed
CHUNK_BYTES = 1 << 20
#: Dask event topic of the workers' progress messages
PROGRESS_TOPIC = "glossscan-batch-progress"
#: seconds to wait for a worker to join an existing scheduler
WORKER_WAIT_S = 60
_SESSION_FILE = "session.json"


def ledger_entry(maps_dir: Path, sheet: str) -> Path:
    """The ledger entry of ``sheet`` in the batch's ``maps_dir``: .glossscan-batch/<sheet>/entry.json
    (no sheet lies inside another, so no entry's folder is another's)."""
    return Path(maps_dir) / LEDGER_DIR / sheet / LEDGER_ENTRY


def cores() -> int:
    """CPU cores this process may use."""
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)


# --------------------------------------------------------------------------- finding sessions
def find_sessions(sessions_dir: Path, skip: tuple[Path, ...] = ()) -> tuple[list[str], list[str]]:
    """(sheets, warnings): the session folders below ``sessions_dir`` as POSIX paths relative to it,
    sorted, and one line per folder that could not be listed. Hidden folders, symbolic links to
    folders and the folders ``skip`` are not entered, nor is a session folder."""
    sheets, warnings = [], []

    def unlisted(exc: OSError) -> None:
        warnings.append(f"could not list {printable(exc.filename)}: {exc.strerror or exc}; its sessions were left out")

    skipped = {os.path.normpath(p) for p in skip}
    for folder, subfolders, files in os.walk(sessions_dir, onerror=unlisted):
        if _SESSION_FILE in files and os.path.isfile(os.path.join(folder, _SESSION_FILE)):
            sheets.append(Path(folder).relative_to(sessions_dir).as_posix())
            subfolders[:] = []
            continue
        subfolders[:] = sorted(d for d in subfolders if not d.startswith(".")
                               and os.path.normpath(os.path.join(folder, d)) not in skipped)
    return sorted(sheets), warnings


def _folder_bytes(folder: Path) -> int:
    """Bytes of the files directly in ``folder`` (0 where it cannot be listed): the task's priority."""
    with contextlib.suppress(OSError):
        return sum(e.stat().st_size for e in os.scandir(folder) if e.is_file())
    return 0


# --------------------------------------------------------------------------- one sheet (runs on a worker)
@dataclass(frozen=True)
class SheetJob:
    """One sheet of a batch: absolute paths of its session, map set and ledger entry; ``sheet`` is
    the session's path relative to SESSIONS_DIR; ``options`` the keywords of reconstruct recorded
    in the ledger (method, joint_refinement, window, max_regions)."""

    sheet: str
    session: str
    maps: str
    ledger: str
    options: dict = field(default_factory=dict)

    @property
    def key(self) -> str:
        """The Dask key of the sheet's task: one per map set, so two clients never run two tasks for it."""
        text = json.dumps([self.maps, self.session, self.options], sort_keys=True)
        return f"glossscan-sheet-{hashlib.sha256(text.encode()).hexdigest()[:16]}"


def _sha256(path: Path) -> str:
    with open(path, "rb") as f:
        digest = hashlib.sha256()
        while chunk := f.read(CHUNK_BYTES):
            digest.update(chunk)
    return digest.hexdigest()


def input_checksums(session) -> dict[str, str]:
    """sha256 (hex) of session.json and of every file it names, by path relative to the session
    folder (a loaded :class:`glossscan_core.session.Session`); files read in chunks of CHUNK_BYTES."""
    root = Path(session.root)
    files = {root / _SESSION_FILE}
    for p in session.passes:
        files |= {f for f in (p.file, p.white, p.dark) if f is not None}
    if session.colour_correction is not None:
        files.add(Path(session.colour_correction))
    return {f.relative_to(root).as_posix(): _sha256(f) for f in sorted(files)}


def _read_entry(path: Path) -> dict | None:
    """The ledger entry at ``path``; None where there is none; {"state": "unreadable"} where it
    cannot be read (it was written by the batch all the same, so its map set is the batch's)."""
    try:
        entry = json.loads(path.read_text("utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, ValueError):
        return {"state": "unreadable"}
    return entry if isinstance(entry, dict) and entry.get("format") == LEDGER_FORMAT else {"state": "unreadable"}


def _write_entry(job: SheetJob, state: str, inputs: dict, outputs: dict | None = None,
                 error: str | None = None) -> None:
    """The ledger entry of ``job``, atomically: state "started", "done" (with ``outputs``) or "failed"."""
    from .imageio import atomic_write_text
    entry = {"format": LEDGER_FORMAT, "version": FORMAT_VERSION, "state": state, "sheet": job.sheet,
             "session": job.session, "maps": job.maps, "options": job.options, "inputs": inputs,
             "outputs": outputs, "error": error, "time": _now()}
    atomic_write_text(job.ledger, json.dumps(entry, indent=1, sort_keys=True) + "\n")


def _map_set_outputs(maps: Path, report: dict) -> dict:
    """What the ledger records of a published map set: each file's size (bytes), report.json's sha256."""
    from .maps import REPORT_FILE
    return {"files": {name: (maps / name).stat().st_size for name in report["files"]},
            "report_sha256": _sha256(maps / REPORT_FILE)}


def _why_redo(entry: dict, inputs: dict, options: dict, maps: Path) -> str | None:
    """Why a sheet the ledger lists as done must be reconstructed again, or None to skip it."""
    try:
        return _changes(entry, inputs, options, maps)
    except (AttributeError, KeyError, TypeError):   # not as the batch writes it
        return "its ledger entry is damaged"


def _changes(entry: dict, inputs: dict, options: dict, maps: Path) -> str | None:
    from .maps import REPORT_FILE
    old = entry.get("inputs") or {}
    changed = sorted(name for name in set(old) | set(inputs) if old.get(name) != inputs.get(name))
    if changed:
        return f"its inputs changed ({', '.join(changed)})"
    if entry.get("options") != options:
        keys = sorted(k for k in set(options) | set(entry.get("options") or {})
                      if (entry.get("options") or {}).get(k) != options.get(k))
        return f"the options changed ({', '.join(keys) or 'all'})"
    recorded = (entry.get("outputs") or {}).get("files") or {}
    for name, size in sorted(recorded.items()):
        try:
            if (maps / name).stat().st_size != size:
                return f"the map set was changed ({name})"
        except OSError:
            return f"the map set is incomplete ({name} is missing)"
    try:
        if not recorded or _sha256(maps / REPORT_FILE) != entry["outputs"]["report_sha256"]:
            return f"the map set was changed ({REPORT_FILE})"
    except OSError:
        return f"the map set is incomplete ({REPORT_FILE} is missing)"
    return None


def _check_replaceable(job: SheetJob, maps: Path, listed: bool) -> None:
    """OutputExistsError unless the folder at ``maps`` may be replaced: it is missing or empty, or
    the ledger lists it (``listed``) and its report.json names this sheet's session."""
    from .maps import REPORT_FILE
    if not maps.is_dir() or not any(maps.iterdir()):
        if os.path.lexists(maps) and not maps.is_dir():
            raise OutputExistsError(f"{maps} exists and is not a folder; move it away and run the batch again")
        return
    if not listed:
        raise OutputExistsError(f"{maps} exists and was not made by glossscan batch (the ledger {job.ledger} has "
                                "no entry for it); move it away, or choose another --out, and run the batch again")
    try:
        made_from = json.loads((maps / REPORT_FILE).read_text("utf-8")).get("session")
    except (OSError, ValueError, AttributeError):
        made_from = None
    if made_from != job.session:
        raise OutputExistsError(f"{maps} does not hold the map set of {job.session} (its {REPORT_FILE} names "
                                f"{printable(made_from) if made_from else 'no session'}); it is left as it is: move "
                                "it away and run the batch again")


def _summary(report: dict) -> dict:
    """What the batch report keeps of a map set's report.json: method, σ and k per region, timings."""
    regions = [{"label": r.get("label"), "pixels": r.get("pixels"), "sigma": r.get("sigma"), "k": r.get("k"),
                "matte": r.get("matte")} for r in report.get("regions") or ()]
    return {"method": report.get("method"), "regions": regions, "timings_s": report.get("timings_s") or {}}


def _worker_address() -> str | None:
    try:
        from distributed import get_worker
        return get_worker().address
    except (ImportError, ValueError):
        return None


def _worker_progress(sheet: str) -> Callable[[str], None]:
    """reconstruct's progress messages sent to the client as Dask events (nothing outside a worker)."""
    try:
        from distributed import get_worker
        worker = get_worker()
    except (ImportError, ValueError):
        return lambda message: None
    return lambda message: worker.log_event(PROGRESS_TOPIC, {"sheet": sheet, "message": one_line(message)})


def process_sheet(job: SheetJob) -> dict:
    """Reconstruct one sheet unless the ledger says it is done and unchanged; returns its result.

    The result (what the batch report holds per sheet): sheet, session, maps, status ("done",
    "skipped" or "failed"), note (why it was reconstructed again), method, regions (label, pixels,
    sigma in rad, k in pixel units, matte), timings_s (report.json's), wall_s (this task, s),
    worker, error (one line, or None). Every GlossScanError, OSError and MemoryError of the sheet
    becomes its "failed" result; anything else is raised (Dask reruns the task).
    """
    started = time.perf_counter()
    result = {"sheet": job.sheet, "session": job.session, "maps": job.maps, "status": "failed", "note": None,
              "method": None, "regions": [], "timings_s": {}, "wall_s": None, "worker": _worker_address(),
              "error": None}
    try:
        from .locks import exclusive_lock
        ledger = Path(job.ledger)
        ledger.parent.mkdir(parents=True, exist_ok=True)
        with exclusive_lock(ledger, "the batch's ledger entry"):
            _process(job, result)
    except GlossScanError as exc:
        result.update(status="failed", error=one_line(exc))
    except OSError as exc:
        from .cli import os_error_message
        result.update(status="failed", error=one_line(os_error_message(exc)))
    except MemoryError:
        result.update(status="failed", error=f"ran out of memory on {result['worker'] or 'this machine'}; give "
                      "the workers more memory each (fewer workers per machine) and run the batch again")
    result["wall_s"] = round(time.perf_counter() - started, 3)
    return result


@contextlib.contextmanager
def _band_map(job: SheetJob, session):
    """Where a sheet is reconstructed in bands (larger than the sheet stage's subsample) and this runs
    as a task of a cluster: a band map that runs its bands as tasks of that cluster
    (:func:`glossscan_core.reconstruct.tiles.dask_band_map`), the sheet's own task waiting outside
    the worker's threads meanwhile; else None (the bands run in this process)."""
    from .reconstruct.tiles import GLOBAL_PIXELS, dask_band_map
    if session.width * session.height <= job.options.get("sheet_pixels", GLOBAL_PIXELS):
        yield None
        return
    try:
        from distributed import get_worker, worker_client
        get_worker()
    except (ImportError, ValueError):
        yield None
        return
    with worker_client() as client:
        yield dask_band_map(client, job.session)


def _process(job: SheetJob, result: dict) -> None:
    from .maps import REPORT_FILE
    from .reconstruct import reconstruct
    from .session import load_session
    session = load_session(job.session)
    inputs = input_checksums(session)
    maps, entry = Path(job.maps), _read_entry(Path(job.ledger))
    if entry is not None and entry.get("state") == "done":
        why = _why_redo(entry, inputs, job.options, maps)
        if why is None:
            with contextlib.suppress(OSError, ValueError):
                result.update(_summary(json.loads((maps / REPORT_FILE).read_text("utf-8"))))
            result["status"] = "skipped"
            return
        result["note"] = f"redone: {why}"
    elif entry is not None and entry.get("state") == "failed":
        result["note"] = "tried again: it failed in an earlier run"
    elif entry is not None:
        result["note"] = "redone: an earlier run did not finish it"
    _check_replaceable(job, maps, listed=entry is not None)
    _write_entry(job, "started", inputs)
    try:
        with _band_map(job, session) as band_map:
            report = reconstruct(job.session, maps, force=entry is not None, progress=_worker_progress(job.sheet),
                                 band_map=band_map, **job.options)
    except (GlossScanError, OSError) as exc:
        with contextlib.suppress(OSError):
            _write_entry(job, "failed", inputs, error=one_line(exc))
        raise
    _write_entry(job, "done", inputs, _map_set_outputs(maps, report))
    result.update(_summary(report), status="done")


# --------------------------------------------------------------------------- the cluster
def _require_dask() -> None:
    """GlossScanError unless Dask's distributed scheduler can be imported."""
    try:
        import dask  # noqa: F401
        import distributed  # noqa: F401
    except ImportError as exc:
        raise GlossScanError(f"glossscan batch needs Dask ({exc}); install it with "
                             "pip install 'glossscan_core[batch]' (dask, distributed, bokeh)") from None


def _worker_check(sessions_dir: str, maps_dir: str) -> str | None:
    """On a worker: why it cannot take part (cannot see the folders), or None."""
    if not os.path.isdir(sessions_dir):
        return f"it does not see the sessions folder {sessions_dir}"
    if not os.path.isdir(maps_dir):
        return f"it does not see the maps folder {maps_dir}"
    return None


@contextlib.contextmanager
def batch_client(scheduler: str | None = None, workers: int | None = None, threads_per_worker: int = 1,
                 retries: int = 3, dashboard_address: str = ":8787") -> Iterator:
    """A ``distributed.Client``: of the scheduler at ``scheduler`` (e.g. tcp://host:8786), or of a
    new LocalCluster of ``workers`` processes (default: one per core) with ``threads_per_worker``
    threads each, GLOSSSCAN_THREADS set so that reconstruct's own threads share the cores, no
    memory limit of Dask's (reconstruct bounds its own), and ``retries`` reruns of a task whose
    worker died. Closed (the cluster too) at the end."""
    import logging
    _require_dask()
    import dask
    from distributed import Client, LocalCluster
    if scheduler:
        try:
            client = Client(scheduler, timeout="10s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise GlossScanError(f"cannot reach the Dask scheduler at {printable(scheduler)} ({one_line(exc)}); "
                                 "check the address (tcp://HOST:8786) and that `dask scheduler` runs there") from None
        with client:
            yield client
        return
    workers = workers or cores()
    if workers < 1 or threads_per_worker < 1:
        raise GlossScanError(f"--workers {workers} and --threads-per-worker {threads_per_worker}: give whole "
                             "numbers from 1")
    threads = max(1, cores() // (workers * threads_per_worker))
    with dask.config.set({"distributed.scheduler.allowed-failures": retries}):
        cluster = LocalCluster(n_workers=workers, threads_per_worker=threads_per_worker, processes=True,
                               memory_limit=0, dashboard_address=dashboard_address, silence_logs=logging.ERROR,
                               env={"GLOSSSCAN_THREADS": str(threads)})
    with cluster, Client(cluster) as client:
        yield client


def _check_cluster(client, sessions_dir: Path, maps_dir: Path) -> None:
    """GlossScanError unless the cluster has a worker and each can run glossscan on these folders."""
    try:
        client.wait_for_workers(1, timeout=WORKER_WAIT_S)
    except (TimeoutError, OSError):
        raise GlossScanError(f"no Dask worker joined the scheduler {client.scheduler.address} within "
                             f"{WORKER_WAIT_S} s; start workers with `dask worker {client.scheduler.address}`") from None
    try:
        answers = client.run(_worker_check, str(sessions_dir), str(maps_dir))
    except Exception as exc:   # a worker that cannot unpickle the check has no glossscan_core
        raise GlossScanError(f"a Dask worker cannot run glossscan ({type(exc).__name__}: {one_line(exc)}); install "
                             "glossscan_core, the same version, on every worker") from None
    for worker, why in sorted(answers.items()):
        if why:
            raise GlossScanError(f"the Dask worker {worker} cannot take part: {why}; every worker must see the "
                                 "sessions and maps folders at the same paths as this machine (a shared file system)")


# --------------------------------------------------------------------------- progress
def _duration(seconds: float) -> str:
    """"42 s", "17 min", "3 h 05 min"; "–" when not known."""
    if not math.isfinite(seconds):
        return "–"
    seconds = round(seconds)
    if seconds < 60:
        return f"{seconds} s"
    minutes = seconds // 60
    return f"{minutes} min" if minutes < 60 else f"{minutes // 60} h {minutes % 60:02d} min"


class ProgressDisplay:
    """The batch's progress on ``stream`` (default stderr): sheets finished of the total, how many
    failed, the rate (sheets reconstructed per hour) and the time left. On a terminal one bar line
    is redrawn in place every second, with the latest message of a worker; elsewhere one line is
    printed per finished sheet."""

    def __init__(self, total: int = 0, stream: TextIO | None = None):
        self.total, self.stream = total, stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.counts = {"done": 0, "skipped": 0, "failed": 0}
        self.latest = ""
        self.t0 = time.perf_counter()
        self._lock, self._stop = threading.Lock(), threading.Event()
        self._ticker = None

    def say(self, line: str) -> None:
        """A line of its own (above the bar on a terminal)."""
        with self._lock:
            self._clear()
            print(line, file=self.stream, flush=True)
            self._draw()

    def start(self, total: int, dashboard: str | None) -> None:
        """Begin a batch of ``total`` sheets; ``dashboard``: the Dask dashboard's address, said first."""
        self.total, self.t0 = total, time.perf_counter()
        if dashboard:
            self.say(f"Dask dashboard: {dashboard}")
        if self.tty:
            self._ticker = threading.Thread(target=self._tick, daemon=True)
            self._ticker.start()

    def event(self, event) -> None:
        """A worker's progress message (a Dask event: (time, {"sheet", "message"}))."""
        msg = event[1] if isinstance(event, (tuple, list)) else event
        with contextlib.suppress(TypeError, KeyError):
            self.latest = f"{msg['sheet']}: {msg['message']}"

    def finished(self, result: dict) -> None:
        self.counts[result["status"]] = self.counts.get(result["status"], 0) + 1
        if self.tty and result["status"] != "failed":
            with self._lock:
                self._clear()
                self._draw()
            return
        what = f"{result['status']} {result['sheet']}"
        if result["status"] == "failed":
            what += f": {result['error']}"
        elif result["status"] == "done":
            what += f" ({result['method']}, {result['wall_s']:.1f} s)"
        self.say(f"  {self.status()}  {what}" if not self.tty else f"  {what}")

    def status(self) -> str:
        """"12/40 sheets (10 done, 1 skipped, 1 failed) · 5.2 sheets/h · 1 h 20 min left"."""
        c = self.counts
        finished = sum(c.values())
        hours = (time.perf_counter() - self.t0) / 3600
        made = c["done"] + c["failed"]   # reconstructed (a skip takes no time)
        rate = made / hours if hours > 0 and made else float("nan")
        left = (self.total - finished) / rate * 3600 if made else float("nan")
        rate_text = f"{rate:.1f} sheets/h" if math.isfinite(rate) else "– sheets/h"
        return (f"{finished}/{self.total} sheets ({c['done']} done, {c['skipped']} skipped, {c['failed']} failed)"
                f" · {rate_text} · {_duration(left) if finished < self.total else '0 s'} left")

    def close(self) -> None:
        self._stop.set()
        if self._ticker is not None:
            self._ticker.join()
        if self.tty:
            with self._lock:
                self._clear()
                print(f"  {self.status()}", file=self.stream, flush=True)

    def _bar(self) -> str:
        width = 20
        filled = int(width * sum(self.counts.values()) / max(self.total, 1))
        line = f"[{'#' * filled}{'.' * (width - filled)}] {self.status()}"
        if self.latest:
            line += f" · {self.latest}"
        return line[:max(self._columns() - 1, 20)]

    def _columns(self) -> int:
        """The terminal's width in characters (100 where it does not say)."""
        try:
            return os.get_terminal_size(self.stream.fileno()).columns or 100
        except (AttributeError, OSError, ValueError):
            return 100

    def _clear(self) -> None:
        if self.tty:
            self.stream.write("\r\x1b[2K")

    def _draw(self) -> None:
        if self.tty and not self._stop.is_set():
            self.stream.write(self._bar())
            self.stream.flush()

    def _tick(self) -> None:
        while not self._stop.wait(1.0):
            with self._lock:
                self._clear()
                self._draw()


# --------------------------------------------------------------------------- the batch
def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def _check_folders(sessions_dir, maps_dir) -> tuple[Path, Path]:
    from .outputs import check_output
    try:
        sessions = Path(sessions_dir).expanduser().resolve(strict=True)
    except (OSError, RuntimeError, ValueError) as exc:
        raise SessionError(f"the sessions folder {printable(sessions_dir)} cannot be used ({one_line(exc)}); "
                           "give the folder that holds the session folders") from None
    if not sessions.is_dir():
        raise SessionError(f"{sessions} is not a folder; give the folder that holds the session folders")
    if (sessions / _SESSION_FILE).is_file():
        raise SessionError(f"{sessions} is itself a session; give the folder that holds session folders, or "
                           "reconstruct this one with `glossscan reconstruct`")
    maps = check_output(maps_dir, kind="files", names=[REPORT_MD, REPORT_JSON], force=True,
                        inputs=[("the sessions folder", sessions)])
    for folder in (maps, *maps.parents):
        if (folder / _SESSION_FILE).is_file():
            raise OutputExistsError(f"the maps folder {maps} lies inside the session {folder}; choose an --out "
                                    "outside it")
    return sessions, maps


def run_batch(sessions_dir, maps_dir, *, client=None, scheduler: str | None = None, workers: int | None = None,
              threads_per_worker: int = 1, method: str = "auto", joint_refinement: bool = True, window: int = 31,
              max_regions: int = 6, retries: int = 3, display: ProgressDisplay | None = None,
              dashboard_address: str = ":8787", max_memory: int | None = None, band_rows: int | None = None,
              sheet_pixels: int | None = None) -> dict:
    """Reconstruct every session below ``sessions_dir`` into ``maps_dir`` on Dask; returns the
    batch report (as written to batch-report.json) once every sheet has a result.

    client: a ``distributed.Client`` to use (else :func:`batch_client` makes one from
    ``scheduler``, ``workers``, ``threads_per_worker``, ``retries``). method, joint_refinement,
    window, max_regions, max_memory, band_rows, sheet_pixels: reconstruct's options (a sheet larger
    than the sheet stage's subsample runs its bands as tasks of the cluster too). display: progress,
    or None for none.
    Raises GlossScanError when the batch cannot run at all (no sessions, unusable folders,
    a cluster without workers or glossscan); a sheet's own error is in its result.
    """
    from .outputs import writing
    from .reconstruct import check_options
    _require_dask()
    from distributed import as_completed
    check_options(window, max_regions)
    if not isinstance(retries, int) or retries < 0:
        raise GlossScanError(f"--retries {retries!r}: give a whole number from 0")
    sessions, maps = _check_folders(sessions_dir, maps_dir)
    sheets, warnings = find_sessions(sessions, skip=(maps,))
    if not sheets:
        raise SessionError(f"no session folders (folders holding {_SESSION_FILE}) below {sessions}"
                           + (f" ({'; '.join(warnings)})" if warnings else "") + "; give the folder that holds them")
    options = {"method": method, "joint_refinement": bool(joint_refinement), "window": window,
               "max_regions": max_regions}
    options.update({key: value for key, value in (("max_memory", max_memory), ("band_rows", band_rows),
                                                  ("sheet_pixels", sheet_pixels)) if value is not None})
    reserved = {REPORT_MD, REPORT_JSON}
    jobs, results = [], {}
    for sheet in sheets:
        job = SheetJob(sheet, str(sessions / sheet), str(maps / sheet), str(ledger_entry(maps, sheet)), options)
        if sheet in reserved:
            results[sheet] = _failed(job, f"the session folder {sessions / sheet} has the name of a batch report "
                                          "file; rename it and run the batch again")
        else:
            jobs.append(job)
    started, t0 = _now(), time.perf_counter()
    with contextlib.ExitStack() as stack:
        if client is None:
            client = stack.enter_context(batch_client(scheduler, workers, threads_per_worker, retries,
                                                      dashboard_address))
        with writing(maps):
            maps.mkdir(parents=True, exist_ok=True)
        _check_cluster(client, sessions, maps)
        if display is not None:
            display.start(len(sheets), client.dashboard_link)
            for result in results.values():
                display.finished(result)
            with contextlib.suppress(Exception):
                client.subscribe_topic(PROGRESS_TOPIC, display.event)
            stack.callback(display.close)
        futures = {client.submit(process_sheet, job, key=job.key, retries=retries,
                                 priority=_folder_bytes(Path(job.session))): job for job in jobs}
        try:
            for future in as_completed(futures):
                job = futures[future]
                try:
                    result = future.result()
                except Exception as exc:   # its worker died too often, or an error other than the sheet's
                    result = _failed(job, _task_error(exc, retries))
                future.release()
                results[job.sheet] = result
                if display is not None:
                    display.finished(result)
        finally:
            with contextlib.suppress(Exception):
                client.unsubscribe_topic(PROGRESS_TOPIC)
            unfinished = [f for f, job in futures.items() if job.sheet not in results]
            if unfinished:
                with contextlib.suppress(Exception):
                    client.cancel(unfinished)
            for job in jobs:
                results.setdefault(job.sheet, {**_failed(job, None), "status": "not run"})
            report = _report(sessions, maps, [results[s] for s in sheets], options, client, started,
                             time.perf_counter() - t0, warnings)
            write_batch_report(maps, report)
    return report


def _failed(job: SheetJob, error: str | None) -> dict:
    return {"sheet": job.sheet, "session": job.session, "maps": job.maps, "status": "failed", "note": None,
            "method": None, "regions": [], "timings_s": {}, "wall_s": None, "worker": None, "error": error}


def _task_error(exc: BaseException, retries: int) -> str:
    from distributed.scheduler import KilledWorker
    if isinstance(exc, KilledWorker):
        return ("each worker that ran it died (killed, or out of memory), more often than the scheduler's "
                "allowed-failures allow (--retries on a local cluster); look at the workers' logs, then run the "
                "batch again")
    return (f"an internal {type(exc).__name__} ({one_line(exc)}) after {retries + 1} attempt(s); please report "
            "it with the session's session.json")


def _report(sessions: Path, maps: Path, sheets: list[dict], options: dict, client, started: str, wall: float,
            warnings: list[str]) -> dict:
    totals = {status: sum(r["status"] == status for r in sheets) for status in ("done", "skipped", "failed",
                                                                                  "not run")}
    try:
        workers = client.scheduler_info(n_workers=-1)["workers"]
    except Exception:   # the scheduler has gone: the report is written all the same
        workers = {}
    return {"format": REPORT_FORMAT, "version": FORMAT_VERSION, "sessions_dir": str(sessions),
            "maps_dir": str(maps), "scheduler": getattr(client.scheduler, "address", None),
            "workers": len(workers), "threads": sum(w.get("nthreads", 0) for w in workers.values()),
            "options": options, "started": started, "finished": _now(), "wall_s": round(wall, 3),
            "totals": {"sheets": len(sheets), **totals},
            "sheets_per_hour": round(totals["done"] / (wall / 3600), 2) if wall > 0 else None,
            "reconstruct_s": round(sum(r["timings_s"].get("total", 0) for r in sheets if r["status"] == "done"), 3),
            "warnings": warnings, "sheets": sheets}


def _cell(text) -> str:
    return printable("" if text is None else text).replace("|", "\\|")


def _seconds(value) -> str:
    return "" if value is None else f"{value:.2f}"


def _numbers(regions: list[dict], key: str) -> str:
    values = ["matte" if r.get("matte") else "n/a" if r.get(key) is None else f"{r[key]:.4g}" for r in regions]
    return ", ".join(values)


def render_markdown(report: dict) -> str:
    """batch-report.md: the totals, then one table row per sheet."""
    t = report["totals"]
    lines = ["# Batch report", "",
             (f"{report['sessions_dir']} → {report['maps_dir']}, on {report['workers']} Dask worker(s) "
              f"({report['threads']} thread(s)) of {report['scheduler']}; {report['started']} to "
              f"{report['finished']}."),
             "",
             f"**{t['sheets']} sheets: {t['done']} done, {t['skipped']} skipped, {t['failed']} failed"
             + (f", {t['not run']} not run" if t["not run"] else "") + f"** in {report['wall_s']:.1f} s"
             + (f" ({report['sheets_per_hour']:.1f} sheets reconstructed per hour)" if t["done"] else "") + ".",
             "", f"Options: {', '.join(f'{k} {v}' for k, v in report['options'].items())}.", ""]
    lines += [f"Warning: {_cell(w)}" for w in report["warnings"]]
    lines += ["", ("| sheet | status | method | σ per region (rad) | k per region | reconstruct (s) | task (s) | "
                   "error or note |"), "|---|---|---|---|---|---:|---:|---|"]
    for r in report["sheets"]:
        lines.append(f"| {_cell(r['sheet'])} | {r['status']} | {_cell(r['method'])} | "
                     f"{_numbers(r['regions'], 'sigma')} | {_numbers(r['regions'], 'k')} | "
                     f"{_seconds(r['timings_s'].get('total'))} | {_seconds(r['wall_s'])} | "
                     f"{_cell(r['error'] or r['note'])} |")
    return "\n".join(lines) + "\n"


def write_batch_report(maps: Path, report: dict) -> None:
    """batch-report.json and batch-report.md in ``maps``, each atomically."""
    from .imageio import atomic_write_text
    from .outputs import writing
    from .reconstruct.publish import json_ready
    with writing(maps):
        atomic_write_text(maps / REPORT_JSON, json.dumps(json_ready(report), indent=1, allow_nan=False) + "\n")
        atomic_write_text(maps / REPORT_MD, render_markdown(report))
