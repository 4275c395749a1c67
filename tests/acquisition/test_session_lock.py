"""Two acquisition processes on one session folder: the session's lock lets exactly one proceed.

Real `glossscan scan` processes started together on the simulated scanner (32 px, 0.4 s a pass, so
that a session takes ≈ 3 s and the two overlap); the one refused exits 2 with one line of stderr,
and the surviving session holds the passes of one seed only, each matching its checksum.
"""

import subprocess
import sys
import threading
import time

import pytest

from glossscan_core.acquisition import plan_from_geometry, run_session
from glossscan_core.acquisition.journal import Journal, sha256_file
from glossscan_core.acquisition.simulated import SimulatedBackend
from glossscan_core.errors import BusyError, ScanCancelledError
from glossscan_core.locks import exclusive_lock
from glossscan_core.session import load_session
from support import ROOT

SIZE = 32
SECONDS = 0.4
BUSY = "is in use by another GlossScan process"


def _plan():
    return plan_from_geometry("two-lamp", 300.0, white=False)   # 3 darks, 3 sheet passes, the drift pass


def _cli(*args):
    return [sys.executable, "-m", "glossscan_core.cli", "scan", *args]


def _run(out, seed, seconds=SECONDS):
    return _cli("run", "--out", str(out), "--geometry", "two-lamp", "--no-white", "--size", str(SIZE),
                "--seed", str(seed), "--seconds-per-pass", str(seconds), "--yes", "--quiet")


def _together(*commands):
    """Start every command at once; [(returncode, stderr)] in the same order."""
    procs = [subprocess.Popen(c, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
             for c in commands]
    return [(p.wait(120), p.stderr.read()) for p in procs]


def _pngs(folder):
    return {p.name: p.read_bytes() for p in folder.iterdir() if p.suffix == ".png"}


@pytest.fixture(scope="module")
def references(tmp_path_factory):
    """Uninterrupted sessions of seeds 1 and 2, made in-process."""
    base = tmp_path_factory.mktemp("refs")
    return {seed: _pngs(run_session(base / str(seed), _plan(), SimulatedBackend(size_px=(SIZE, SIZE), seed=seed)))
            for seed in (1, 2)}


def _check_one_winner(results, out, references, refused=(BUSY,)):
    """Exactly one process succeeded, the other said why in one line; the session is whole and of one seed."""
    codes = sorted(rc for rc, _ in results)
    assert codes == [0, 2], results
    err = next(e for rc, e in results if rc == 2)
    assert len(err.splitlines()) == 1 and err.startswith("glossscan: error: ") and "Traceback" not in err, err
    assert any(words in err for words in refused), err
    records = Journal(out).records()
    assert [r["event"] for r in records].count("begin") == 1
    passes = [r for r in records if r["event"] == "pass"]
    assert len({r["step"] for r in passes}) == len(passes) == len(_plan().steps())   # no step scanned twice
    for r in passes:
        assert sha256_file(out / r["file"]) == r["sha256"], r["file"]
    seeds = {r["metadata"]["seed"] for r in passes}
    assert len(seeds) == 1
    assert _pngs(out) == references[seeds.pop()]     # byte for byte the uninterrupted session of that seed
    load_session(out)


@pytest.mark.parametrize("trial", range(3))
def test_two_runs_into_one_folder(tmp_path, references, trial):
    out = tmp_path / "s"
    _check_one_winner(_together(_run(out, 1), _run(out, 2)), out, references)


def _half_done(out, seed=1, steps=3):
    """A session of ``seed`` stopped after ``steps`` passes (the saved backend scans 0.4 s a pass)."""
    cancel = threading.Event()
    with pytest.raises(ScanCancelledError):
        run_session(out, _plan(), SimulatedBackend(size_px=(SIZE, SIZE), seed=seed, seconds_per_pass=SECONDS),
                    progress=lambda p: p.step == steps + 1 and cancel.set(), cancel=cancel)
    assert sorted(Journal(out).passes()) == list(range(steps))


@pytest.mark.parametrize("trial", range(3))
def test_two_resumes_of_one_session(tmp_path, references, trial):
    out = tmp_path / "s"
    _half_done(out)
    resume = _cli("resume", str(out), "--yes", "--quiet")
    _check_one_winner(_together(resume, resume), out, references)
    assert [r["event"] for r in Journal(out).records()].count("resume") == 1


@pytest.mark.parametrize("trial", range(2))
def test_run_and_resume_of_one_session(tmp_path, references, trial):
    """A half-done session: `scan run` into it is refused (busy, or: it already holds a session),
    `scan resume` finishes it."""
    out = tmp_path / "s"
    _half_done(out)
    results = _together(_run(out, 2), _cli("resume", str(out), "--yes", "--quiet"))
    assert results[1][0] == 0, results
    _check_one_winner(results, out, references, refused=(BUSY, "already holds a session"))


def test_resume_while_the_run_scans_is_busy(tmp_path, references):
    out = tmp_path / "s"   # 1 s a pass: the resume starts well before the run ends
    run = subprocess.Popen(_run(out, 1, seconds=1.0), cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not (Journal(out).exists() and Journal(out).passes()):
        assert run.poll() is None and time.monotonic() < deadline, run.stderr.read()
        time.sleep(0.02)
    resume = subprocess.run(_cli("resume", str(out), "--yes", "--quiet"), cwd=ROOT, capture_output=True, text=True,
                            timeout=60)
    results = [(run.wait(60), run.stderr.read()), (resume.returncode, resume.stderr)]
    _check_one_winner(results, out, references)


def test_the_lock_lies_beside_the_folder_and_is_refused_in_process(tmp_path):
    out = tmp_path / "s"
    with exclusive_lock(out, "the session"):
        t0 = time.monotonic()
        with pytest.raises(BusyError, match=BUSY):
            run_session(out, _plan(), SimulatedBackend(size_px=(SIZE, SIZE)))
        assert time.monotonic() - t0 < 2     # fails fast (the grace is 0.5 s)
    assert not out.exists()
    seen = []
    run_session(out, _plan(), SimulatedBackend(size_px=(SIZE, SIZE)),   # released: it proceeds
                progress=lambda p: seen.append((tmp_path / ".s.lock").is_file()))
    assert seen and all(seen) and not (tmp_path / ".s.lock").exists()   # held beside it, removed after
    assert not any(p.name.endswith(".lock") for p in out.iterdir())     # nothing of the lock in the session
    deeper = tmp_path / "new" / "deeper" / "s"   # a parent not there yet is made, then the lock beside
    seen.clear()
    run_session(deeper, _plan(), SimulatedBackend(size_px=(SIZE, SIZE)),
                progress=lambda p: seen.append((deeper.parent / ".s.lock").is_file()))
    assert seen and all(seen)


def test_one_lock_for_every_path_to_the_session(tmp_path):
    """A session reached through a symbolic link or '..' has the same lock as by its own path."""
    out = tmp_path / "real" / "s"
    cancel = threading.Event()
    with pytest.raises(ScanCancelledError):
        run_session(out, _plan(), SimulatedBackend(size_px=(SIZE, SIZE)), cancel=cancel,
                    progress=lambda p: cancel.set())
    (tmp_path / "link").symlink_to(out, target_is_directory=True)   # the session folder itself
    from glossscan_core.acquisition import resume_session
    from glossscan_core.acquisition.runner import session_lock
    with session_lock(out):
        for other in (tmp_path / "link", tmp_path / "real" / ".." / "real" / "s"):
            with pytest.raises(BusyError, match=BUSY):
                resume_session(other)
    resume_session(tmp_path / "link")
    load_session(out)
