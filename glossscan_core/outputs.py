"""Outputs: checking an output path, locking it, publishing a folder with a journal, recovering leftovers.

Every command that writes (reconstruct, relight, synth, synth-chart, demo, simulate, spectral,
characterise) checks its output with :func:`check_output` before any work: the path, symlinks
resolved, must not be, lie inside or contain one of the command's inputs (a session, a map set),
must not lie below a file, must fit the file system's name and path limits, and the file system
must be writable, not full, and — for a folder that is replaced as a whole — not a mount point.
``--force`` replaces an earlier output, never anything a session folder (one holding
session.json) holds.

A folder output is claimed by :func:`claim_output` for the whole run: checked, its lock taken
(:func:`glossscan_core.locks.exclusive_lock`, ``.NAME.lock`` beside it) and any leftovers of an
earlier run recovered. Its files are written into a staging folder ``.NAME.tmp-XXXXXXXX`` beside
it and published by :meth:`FolderOutput.publish`:

1. the staged files are fsynced;
2. emptiness is checked again (a folder made at the path during the run is never replaced
   without ``--force``);
3. the journal ``.NAME.publish.json`` is written atomically: the staging folder's name and inode,
   and where the replaced set goes;
4. the staging folder takes the output's place: one atomic exchange (Linux ``renameat2``
   ``RENAME_EXCHANGE``) when a set is replaced, so the path always holds the old or the new set;
   elsewhere two renames, the old set first moved to ``.NAME.old-XXXXXXXX``;
5. the replaced set and then the journal are removed.

The journal is the commit record: a later claim of the path (under the lock, so the writer is
dead) finishes a publish whose journal exists and removes a staging folder without one. A write
that fails (disk full, read-only file system, file size limit) becomes one :class:`OutputError`
naming the path, the system's reason and what to do; the staging folder is removed.

Test hook: ``GLOSSSCAN_FAULT_AT=publish:N`` kills this process (SIGKILL) just before the N-th
step (rename or fsync) of a publish; ``publish-renames:N`` does the same and publishes by two
renames instead of the exchange. Read only here; for tests of crash safety.
"""
from __future__ import annotations

import contextlib
import ctypes
import errno
import json
import os
import re
import secrets
import shutil
import signal
import stat
import sys
from pathlib import Path
from typing import Callable, Iterable, Iterator

from .errors import OutputError, OutputExistsError
from .imageio import fsync_dir, sync_tree
from .locks import exclusive_lock

__all__ = ["check_output", "claim_output", "write_folder", "FolderOutput", "writing", "recover", "FAULT_ENV"]

FAULT_ENV = "GLOSSSCAN_FAULT_AT"
#: bytes GlossScan adds to a folder output's name for its files beside it (".NAME.tmp-XXXXXXXX",
#: ".NAME.publish.json", ".NAME.lock"), and to a file output's for its temporary ".FILE.PID-XXXXXXXX.tmp.exr".
_FOLDER_EXTRA, _FILE_EXTRA = 14, 32
#: room kept for the longest path of a file inside a published folder (preview/, temporary names).
_INNER_PATH = 96


# --------------------------------------------------------------------------- checking
def _resolved(out) -> Path:
    raw = str(out)
    try:
        raw.encode("utf-8")   # strictly: the image libraries take UTF-8 paths only
        return Path(raw).resolve()
    except (RuntimeError, OSError, ValueError) as exc:   # symlink loop, NUL byte, not UTF-8
        raise OutputError(f"the output path {raw!r} cannot be used ({exc}); choose another --out") from None


def _existing_ancestor(path: Path) -> Path:
    while not os.path.lexists(path):
        path = path.parent
    return path


def _pathconf(folder: Path, name: str, default: int) -> int:
    with contextlib.suppress(AttributeError, OSError, ValueError):
        value = os.pathconf(folder, name)
        if value and value > 0:
            return value
    return default


def _is_mount_point(path: Path) -> bool:
    """Whether a file system is mounted at ``path``: :func:`os.path.ismount`, and on Linux also a
    bind mount from the same file system (listed in /proc/self/mountinfo, which ismount misses)."""
    if os.path.ismount(path):
        return True
    with contextlib.suppress(OSError), open("/proc/self/mountinfo", "rb") as f:
        target = os.fsencode(path)
        for line in f:
            point = re.sub(rb"\\([0-7]{3})", lambda m: bytes([int(m.group(1), 8)]), line.split()[4])
            if point == target:
                return True
    return False


def _check_relations(path: Path, kind: str, inputs) -> None:
    for what, inp in inputs:
        inp = _resolved(inp)
        if kind == "file":   # a new file inside an input folder is harmless; an existing one is the input's
            if inp in path.parents and os.path.lexists(path) and not path.is_dir():
                raise OutputExistsError(f"the output {path} is a file of {what} {inp}; choose another --out")
        elif path == inp or path in inp.parents:
            raise OutputExistsError(f"the output {path} holds {what} {inp}; choose an --out outside it")
        elif inp in path.parents:
            raise OutputExistsError(f"the output {path} is inside {what} {inp} (writing there could replace "
                                    "its files); choose an --out outside it")


def _check_place(path: Path, kind: str, need_bytes: int) -> None:
    base = _existing_ancestor(path)
    if base != path and not base.is_dir():
        raise OutputError(f"the output {path} cannot be created: {base} is a file, not a folder; "
                          "choose an --out below a folder")
    if base == path:
        if kind != "file" and not path.is_dir():
            raise OutputExistsError(f"{path} exists and is not a folder; choose another --out")
        if kind == "file" and path.is_dir():
            raise OutputExistsError(f"the output {path} is a folder; give --out a file name, e.g. {path / 'lit.png'}")
    if kind == "file" and not path.parent.is_dir():
        raise OutputError(f"the folder {path.parent} of the output {path} does not exist; create it or "
                          "choose another --out")
    if kind == "folder" and path.is_dir() and _is_mount_point(path):
        raise OutputError(f"the output {path} is a mount point: a folder output is moved into place by "
                          f"renaming, which a mount point cannot be; choose a folder inside it, e.g. {path / 'maps'}")
    # where the new entries go: beside a folder or file output (staging, atomic temp), into a files output
    where = path if kind == "files" and base == path else _existing_ancestor(path.parent)
    name_max = _pathconf(where, "PC_NAME_MAX", 255)
    path_max = _pathconf(where, "PC_PATH_MAX", 4096)
    extra = _FILE_EXTRA if kind == "file" else _FOLDER_EXTRA
    new_parts = path.relative_to(base).parts if base != path else ()
    too_long = [p for p in new_parts if len(os.fsencode(p)) > name_max]
    if len(os.fsencode(path.name)) + extra > name_max or too_long \
            or len(os.fsencode(str(path))) + extra + _INNER_PATH > path_max:
        raise OutputError(f"the output path {path} is too long for its file system (names of at most {name_max} "
                          f"bytes, paths of at most {path_max}; GlossScan adds up to {extra} bytes to the name and "
                          f"{_INNER_PATH} to the path for its own files); choose a shorter --out")
    with contextlib.suppress(AttributeError, OSError):   # no statvfs (Windows): the writes will tell
        st = os.statvfs(where)
        if st.f_flag & os.ST_RDONLY:
            raise OutputError(f"the output {path} cannot be written: the file system of {where} is read-only; "
                              "choose an --out on a writable file system")
        free = st.f_bavail * st.f_frsize
        if free < max(need_bytes, 1):
            raise OutputError(f"the output {path} cannot be written: the file system of {where} is full "
                              f"({free} bytes free, about {max(need_bytes, 1)} needed); free some space or choose "
                              "an --out on another file system")
    if not os.access(where, os.W_OK | os.X_OK):
        raise OutputError(f"the output {path} cannot be written: no permission to create files in {where}; "
                          "choose an --out you may write to")


def _session_around(path: Path) -> Path | None:
    """The session folder (one holding session.json) that is ``path`` or holds it, or None."""
    for folder in (path, *path.parents):
        with contextlib.suppress(OSError):
            if (folder / "session.json").is_file():
                return folder
    return None


def _check_existing(path: Path, kind: str, force: bool, names, replaceable) -> None:
    if force and os.path.lexists(path) and (kind == "file" or path.is_dir() and any(path.iterdir())):
        session = _session_around(path if kind != "file" else path.parent)
        if session is not None and not (replaceable is not None and replaceable(path)):
            raise OutputExistsError(f"the output {path} {'is' if path == session else 'lies inside'} the session "
                                    f"{session}, and --force never replaces what a session holds (its scans); "
                                    "choose an --out outside it")
    if kind == "file":
        if os.path.lexists(path) and not force:
            raise OutputExistsError(f"{path} exists; choose another --out or pass --force to replace it")
        return
    if not path.is_dir():
        return
    if kind == "files" and names is not None:
        held = [n for n in names if os.path.lexists(path / n)]
        if held and not force:
            raise OutputExistsError(f"{path} already holds {', '.join(held)}; pass --force to replace them")
        return
    if any(path.iterdir()):
        if not force:
            raise OutputExistsError(f"the output folder {path} exists and is not empty; choose another --out or "
                                    f"pass --force to replace {'its files' if kind == 'files' else 'it'}")
        if replaceable is not None and not replaceable(path):
            raise OutputExistsError(f"the output folder {path} exists and is not empty, and --force replaces "
                                    "only a folder this command made; choose another --out")


def check_output(out, *, kind: str = "folder", inputs: Iterable[tuple[str, object]] = (), force: bool = False,
                 names: Iterable[str] | None = None, need_bytes: int = 0,
                 replaceable: Callable[[Path], bool] | None = None) -> Path:
    """The output path, absolute with symlinks resolved, once it is known that it may be written.

    kind: "folder" (replaced as a whole: reconstruct, synth), "files" (a folder that receives
    ``names``, or any files when None: spectral, simulate) or "file" (one file: relight).
    inputs: (what, path) pairs, e.g. ("the session", root); a folder or files output may not be,
    lie inside or contain one, a file output may not replace one or a file inside one.
    force: an existing output (or its named files) may be replaced; ``replaceable(path)`` may
    restrict which folders. need_bytes: about how much the output will take.
    Raises OutputExistsError (it is there, or it is an input) or OutputError (it cannot be written).
    """
    path = _resolved(out)
    inputs = list(inputs)
    _check_relations(path, kind, inputs)
    _check_place(path, kind, need_bytes)
    _check_existing(path, kind, force, names, replaceable)
    return path


# --------------------------------------------------------------------------- write errors
_ADVICE = {
    errno.ENOSPC: "free some space or choose an --out on another file system",
    errno.EDQUOT: "free some of your quota or choose an --out on another file system",
    errno.EFBIG: "the file size limit (ulimit -f) or the file system does not allow the file; raise the limit "
                 "or choose an --out on another file system",
    errno.EROFS: "choose an --out on a writable file system",
    errno.EACCES: "choose an --out you may write to",
    errno.EPERM: "choose an --out you may write to",
    errno.ENAMETOOLONG: "choose a shorter --out",
    errno.EIO: "check the disk, then choose an --out on another one",
}


def _errno_of_text(text: str) -> int | None:
    for code in _ADVICE:
        if os.strerror(code) in text:
            return code
    return None


@contextlib.contextmanager
def writing(out) -> Iterator[None]:
    """Turn a failed write below ``out`` (OSError, or OpenEXR's RuntimeError carrying the system's
    reason) into one :class:`OutputError`: the path, the reason and what to do."""
    try:
        yield
    except OSError as exc:
        code, reason, where = exc.errno, exc.strerror or str(exc), exc.filename
    except RuntimeError as exc:
        code = _errno_of_text(str(exc))
        if code is None:
            raise
        reason, where = os.strerror(code), None
    else:
        return
    named = f" ({Path(where).name})" if where and Path(where).name else ""
    advice = _ADVICE.get(code, "check the output folder and its file system, then run again")
    raise OutputError(f"cannot write {out}{named}: {reason}; {advice}") from None


# --------------------------------------------------------------------------- fault hook
_fault = {"step": 0}


def _step(label: str) -> None:
    """One rename or fsync of a publish; the test hook (:data:`FAULT_ENV`) may end the process here."""
    _fault["step"] += 1
    spec = os.environ.get(FAULT_ENV, "")
    match = re.fullmatch(r"publish(?:-renames)?:(\d+)", spec)
    if match and int(match.group(1)) == _fault["step"]:
        print(f"{FAULT_ENV}: killed before publish step {_fault['step']} ({label})", file=sys.stderr, flush=True)
        os.kill(os.getpid(), signal.SIGKILL)


def _renameat2():
    """libc's renameat2 where publishing may exchange folders (Linux; not under publish-renames:N)."""
    if not sys.platform.startswith("linux") or os.environ.get(FAULT_ENV, "").startswith("publish-renames:"):
        return None
    return getattr(ctypes.CDLL(None, use_errno=True), "renameat2", None)


def _exchange(renameat2, a: Path, b: Path) -> bool:
    """Swap the entries ``a`` and ``b`` atomically; False where the file system cannot (nothing moved)."""
    at_fdcwd, rename_exchange = -100, 2
    if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP):
        return False
    raise OSError(code, os.strerror(code), str(b))


# --------------------------------------------------------------------------- journal and recovery
def _journal(path: Path) -> Path:
    return path.with_name(f".{path.name}.publish.json")


def _leftover(path: Path, kind: str) -> re.Pattern:
    return re.compile(rf"\.{re.escape(path.name)}\.{kind}-[A-Za-z0-9_]+")


def _inode(path: Path) -> int | None:
    """The inode of the folder at ``path`` (not followed), or None."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return None
    return st.st_ino if stat.S_ISDIR(st.st_mode) else None


def _write_journal(path: Path, entry: dict) -> None:
    journal = _journal(path)
    tmp = journal.with_name(journal.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(json.dumps(entry) + "\n")
        f.flush()
        _step("fsync the journal")
        os.fsync(f.fileno())
    _step("rename the journal into place")
    os.replace(tmp, journal)
    _step("fsync the folder of the journal")
    fsync_dir(path.parent)


def _move_in(new: Path, path: Path, old: Path | None) -> None:
    """Put the folder ``new`` at ``path``; a folder there goes to ``old`` (or is exchanged with ``new``)."""
    if os.path.lexists(path):
        renameat2 = _renameat2()
        if renameat2 is not None:
            _step(f"exchange {new.name} and {path.name}")
            if _exchange(renameat2, new, path):
                return
        _step(f"rename {path.name} to {old.name}")
        path.rename(old)
    _step(f"rename {new.name} to {path.name}")
    new.rename(path)


def _finish(path: Path, entry: dict) -> None:
    """Remove what a committed publish replaced, then its journal."""
    for name in {entry["new"], entry.get("old") or entry["new"]}:
        leftover = path.with_name(name)
        if os.path.lexists(leftover) and _inode(leftover) != entry["inode"]:
            _step(f"remove the replaced set {name}")
            shutil.rmtree(leftover)
    _step("remove the journal")
    _journal(path).unlink()
    _step("fsync the output's parent folder")
    fsync_dir(path.parent)


def recover(path: Path, progress: Callable[[str], None]) -> None:
    """Finish or roll back what an earlier, stopped publish into ``path`` left beside it; says so.

    Call only while holding the lock of ``path``: then whoever left these is no longer running."""
    journal, parent = _journal(path), path.parent
    if journal.is_file():
        try:
            entry = json.loads(journal.read_text("utf-8"))
            entry["new"], entry["inode"] = str(entry["new"]), int(entry["inode"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise OutputError(f"the publish journal {journal} is unreadable ({exc}); look at {path} and the hidden "
                              f".{path.name}.* folders beside it, keep what you need and remove the journal") from None
        new = parent / entry["new"]
        if _inode(path) == entry["inode"]:
            progress(f"finished publishing into {path} for an earlier run that was stopped after moving its files in")
            _finish(path, entry)
        elif _inode(new) == entry["inode"] and not (entry.get("old") is None and os.path.lexists(path)):
            _move_in(new, path, parent / (entry.get("old") or new.name))
            progress(f"finished publishing into {path} the files of an earlier run that was stopped while publishing")
            _finish(path, entry)
        else:   # the set it names is gone, or a folder was made at the path since: the files below decide
            journal.unlink()
    for leftover in sorted(parent.iterdir()):
        if leftover.name == f"{journal.name}.tmp":
            leftover.unlink()
        elif _leftover(path, "tmp").fullmatch(leftover.name) and leftover.is_dir():
            shutil.rmtree(leftover)
            progress(f"removed {leftover.name}, the unfinished files of an earlier run into {path} that was stopped")
        elif _leftover(path, "old").fullmatch(leftover.name) and leftover.is_dir():
            if os.path.lexists(path):
                shutil.rmtree(leftover)
                progress(f"removed {leftover.name}, a set an earlier run had replaced at {path}")
            else:
                leftover.rename(path)
                progress(f"restored {path} from {leftover.name}, where a stopped run had moved it")
    fsync_dir(parent)


# --------------------------------------------------------------------------- claiming and publishing
class FolderOutput:
    """A claimed folder output: ``path`` (resolved), locked until the claim ends.

    :meth:`staging` gives an empty folder beside it to write into; :meth:`publish` moves one into place.
    """

    def __init__(self, path: Path, kind: str, force: bool, names, replaceable):
        self.path, self.kind, self.force = path, kind, force
        self._names, self._replaceable = names, replaceable
        self._staged: list[Path] = []

    def staging(self) -> Path:
        """A new empty folder ``.NAME.tmp-XXXXXXXX`` beside the output, removed unless published."""
        folder = self.path.with_name(f".{self.path.name}.tmp-{secrets.token_hex(4)}")
        with writing(self.path):
            folder.mkdir()
        self._staged.append(folder)
        return folder

    def check_again(self) -> None:
        """Refuse, as at the start, an output that was made or filled at the path during the run."""
        if os.path.lexists(self.path) and (os.path.islink(self.path) or not self.path.is_dir()):
            raise OutputExistsError(f"{self.path} was replaced by something that is not a folder during this run; "
                                    "nothing was written: choose another --out")
        try:
            _check_existing(self.path, self.kind, self.force, self._names, self._replaceable)
        except OutputExistsError as exc:
            raise OutputExistsError(f"{exc} (it was made or filled during this run; nothing was written)") from None

    def publish(self, staged: Path) -> None:
        """Move the folder ``staged`` (from :meth:`staging`) to the output, crash-safely (module docstring)."""
        with writing(self.path):
            _step("fsync the staged files")
            sync_tree(staged)
            self.check_again()
            replaced = os.path.lexists(self.path)
            entry = {"new": staged.name, "inode": _inode(staged),
                     "old": f".{self.path.name}.old-{secrets.token_hex(4)}" if replaced else None}
            _write_journal(self.path, entry)
            old = self.path.with_name(entry["old"]) if replaced else None
            try:
                _move_in(staged, self.path, old)
            except OSError:   # nothing moved in: the old set back, the journal gone, the staging discarded
                with contextlib.suppress(OSError):
                    if old is not None and old.is_dir() and not os.path.lexists(self.path):
                        old.rename(self.path)
                    _journal(self.path).unlink()
                    fsync_dir(self.path.parent)
                raise
            self._staged.remove(staged)
            _step("fsync the output's parent folder")
            fsync_dir(self.path.parent)
            _finish(self.path, entry)

    def _discard(self) -> None:
        for folder in self._staged:
            shutil.rmtree(folder, ignore_errors=True)
        self._staged.clear()


@contextlib.contextmanager
def claim_output(out, *, kind: str = "folder", inputs=(), force: bool = False, names=None, need_bytes: int = 0,
                 replaceable=None, what: str = "the output folder",
                 progress: Callable[[str], None] | None = None) -> Iterator[FolderOutput]:
    """Hold a folder output for the body: checked (:func:`check_output`), its missing parents
    made, its lock taken, an earlier run's leftovers recovered, emptiness checked; a staging
    folder not published is removed at the end. Raises BusyError when another process holds it."""
    progress = progress or (lambda message: None)
    path = _resolved(out)
    _check_relations(path, kind, list(inputs))
    _check_place(path, kind, need_bytes)
    with contextlib.ExitStack() as stack:
        with writing(path):
            path.parent.mkdir(parents=True, exist_ok=True)
            stack.enter_context(exclusive_lock(path, what))
            recover(path, progress)
        _check_existing(path, kind, force, names, replaceable)
        output = FolderOutput(path, kind, force, names, replaceable)
        stack.callback(output._discard)
        yield output


def write_folder(out, fill: Callable[[Path], object], **claim) -> Path:
    """Claim the folder ``out`` (:func:`claim_output`'s keywords), let ``fill(folder)`` write
    into a staging folder, publish it; returns the output's path."""
    with claim_output(out, **claim) as output:
        staged = output.staging()
        with writing(output.path):
            fill(staged)
        output.publish(staged)
        return output.path
