"""`glossscan batch` on a real Dask LocalCluster: a folder of small simulated sessions with corrupt
ones, a second run that does nothing, changed inputs, half-written map sets, folders the batch did
not make, and a worker process killed (SIGKILL) while it reconstructs a sheet.

One LocalCluster of 2 worker processes serves the whole module; the worker kill comes last.
"""
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from glossscan_core.batch import (REPORT_JSON, REPORT_MD, SheetJob, batch_client, find_sessions, ledger_entry,
                                  process_sheet, run_batch)
from glossscan_core.cli import main
from glossscan_core.errors import GlossScanError, OutputExistsError, SessionError, one_line
from glossscan_core.maps import REPORT_FILE
from glossscan_core.outputs import FAULT_ENV
from glossscan_core.reconstruct import reconstruct
from glossscan_core.session import load_session
from glossscan_core.synthetic import synthetic_sheet, write_synthetic_session

ROOT = Path(__file__).resolve().parents[1]
OPTIONS = {"method": "auto", "joint_refinement": True, "window": 31, "max_regions": 6}
#: what a killed publish or lock may leave beside a folder: staging, replaced set, journal, lock
LEFTOVER = re.compile(r"\..*\.(tmp-[0-9a-f]+|old-[0-9a-f]+|publish\.json(\.tmp)?|lock)$|\..*\.tmp$")


def _session(folder, kind="bumps", size=32, seed=0):
    write_synthetic_session(synthetic_sheet(kind, (size, size), 300.0, seed=seed), folder, "three-light", 16,
                            seed=seed)
    return folder


def _job(sessions, maps, sheet, **options):
    return SheetJob(sheet, str(sessions / sheet), str(maps / sheet), str(ledger_entry(maps, sheet)),
                    {**OPTIONS, **options})


def _stats(folder):
    """(inode, mtime_ns) of every file and folder below ``folder``, by relative path."""
    return {str(p.relative_to(folder)): (p.stat().st_ino, p.stat().st_mtime_ns) for p in Path(folder).rglob("*")}


def _leftovers(folder):
    return sorted(str(p) for p in Path(folder).rglob("*") if LEFTOVER.fullmatch(p.name))


def _by_sheet(report):
    return {r["sheet"]: r for r in report["sheets"]}


def _content(maps):
    """Every file of a map set by name, bytes; report.json without its timings (the only thing that may differ)."""
    files = {}
    for p in sorted(Path(maps).rglob("*")):
        if p.is_file():
            files[str(p.relative_to(maps))] = p.read_bytes()
    report = json.loads(files.pop(REPORT_FILE))
    report.pop("timings_s")
    return files, report


@pytest.fixture(scope="module")
def client():
    """One LocalCluster of 2 worker processes (one thread each) for the module."""
    with batch_client(workers=2, threads_per_worker=1, retries=3, dashboard_address=":0") as client:
        yield client


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    """box1/a, box1/b, box2/c: good sessions; box2/truncated: a pass cut short; bad-json: session.json
    that is not JSON; plus a hidden folder and a session.json inside a session, neither to be found."""
    root = tmp_path_factory.mktemp("batch") / "sessions"
    _session(root / "box1" / "a", "print", 48)
    _session(root / "box1" / "b", "bumps", 40, seed=1)
    _session(root / "box2" / "c", "bumps", 32, seed=2)
    broken = shutil.copytree(root / "box1" / "a", root / "box2" / "truncated")
    (broken / "pass_02.png").write_bytes((broken / "pass_02.png").read_bytes()[:3000])
    (root / "bad-json").mkdir()
    (root / "bad-json" / "session.json").write_text('{"format": "glossscan-session", "passes": [')
    shutil.copytree(root / "box1" / "b", root / ".hidden" / "d")
    (root / "box1" / "a" / "inner").mkdir()
    shutil.copy(root / "box1" / "a" / "session.json", root / "box1" / "a" / "inner" / "session.json")
    return root


@pytest.fixture(scope="module")
def first_run(client, sessions, tmp_path_factory):
    """The batch command over ``sessions`` on the module's cluster: (maps, exit status, stdout, stderr)."""
    maps = tmp_path_factory.mktemp("batch-maps") / "maps"
    rc, out, err = _capture(lambda: main(["batch", str(sessions), "--out", str(maps), "--scheduler",
                                          client.scheduler.address]))
    return maps, rc, out, err


def _capture(function):
    """Run ``function`` with sys.stdout/stderr redirected to files; (its return value, stdout, stderr)."""
    import io
    old = sys.stdout, sys.stderr
    sys.stdout, sys.stderr = io.StringIO(), io.StringIO()
    try:
        rc = function()
        return rc, sys.stdout.getvalue(), sys.stderr.getvalue()
    finally:
        sys.stdout, sys.stderr = old


# --------------------------------------------------------------------------- finding sessions
def test_sessions_are_found_at_any_depth_not_inside_a_session_nor_in_hidden_folders(sessions):
    sheets, warnings = find_sessions(sessions)
    assert sheets == ["bad-json", "box1/a", "box1/b", "box2/c", "box2/truncated"]
    assert warnings == []


def test_a_folder_without_sessions_or_that_is_a_session_is_refused_before_any_work(sessions, tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(SessionError, match="no session folders"):
        run_batch(tmp_path / "empty", tmp_path / "maps")
    with pytest.raises(SessionError, match="is itself a session"):
        run_batch(sessions / "box1" / "a", tmp_path / "maps")
    with pytest.raises(OutputExistsError, match="inside"):
        run_batch(sessions, sessions / "maps")
    assert not (tmp_path / "maps").exists() and not (sessions / "maps").exists()


# --------------------------------------------------------------------------- a folder with corrupt sessions
def test_corrupt_sessions_fail_with_their_message_and_the_others_are_done(first_run, sessions):
    maps, rc, out, err = first_run
    assert rc == 1, (out, err)
    report = json.loads((maps / REPORT_JSON).read_text())
    markdown = (maps / REPORT_MD).read_text()
    sheets = _by_sheet(report)
    assert sorted(sheets) == ["bad-json", "box1/a", "box1/b", "box2/c", "box2/truncated"]
    assert report["totals"] == {"sheets": 5, "done": 3, "skipped": 0, "failed": 2, "not run": 0}
    # each failure's message is the one reconstruct itself gives, in both reports
    for sheet in ("bad-json", "box2/truncated"):
        with pytest.raises(GlossScanError) as raised:
            reconstruct(sessions / sheet, maps.parent / "probe")
        message = one_line(raised.value)
        assert sheets[sheet]["status"] == "failed" and sheets[sheet]["error"] == message
        assert message.replace("|", "\\|") in markdown
        assert f"glossscan: failed {sheet}: {message}" in err
        assert not (maps / sheet).exists()
    assert "pass_02.png" in sheets["box2/truncated"]["error"]
    # the good ones: their map sets, with method, σ and k per region and timings from their report.json
    for sheet in ("box1/a", "box1/b", "box2/c"):
        result = sheets[sheet]
        own = json.loads((maps / sheet / REPORT_FILE).read_text())
        assert result["status"] == "done" and result["error"] is None and result["note"] is None
        assert own["session"] == str(sessions / sheet)
        assert result["method"] == own["method"] == "psn"
        assert [(r["sigma"], r["k"]) for r in result["regions"]] == [(r["sigma"], r["k"]) for r in own["regions"]]
        assert result["timings_s"] == own["timings_s"] and result["wall_s"] >= own["timings_s"]["total"]
        assert f"| {sheet} | done | psn | " in markdown
    assert len(sheets["box1/a"]["regions"]) == 2 and all(0.03 < r["sigma"] < 0.15 for r in sheets["box1/a"]["regions"])
    assert report["workers"] == 2 and report["sheets_per_hour"] > 0
    assert "5 sheets: 3 done, 0 skipped, 2 failed" in out
    # progress: the dashboard link, then a line per sheet with the counts, rate and time left
    assert re.search(r"Dask dashboard: http://\S+/status", err)
    assert re.search(r"5/5 sheets \(3 done, 0 skipped, 2 failed\) · [\d.]+ sheets/h · 0 s left", err)
    assert _leftovers(maps) == []


def _untouched(maps):
    """(inode, mtime) of the map sets and of the ledger entries of the sheets that were done."""
    return _stats(maps / "box1") | _stats(maps / "box2") | {
        sheet: (p.stat().st_ino, p.stat().st_mtime_ns)
        for sheet in ("box1/a", "box1/b", "box2/c") for p in [ledger_entry(maps, sheet)]}


def test_a_second_run_does_nothing(first_run, sessions, client):
    maps = first_run[0]
    before = _untouched(maps)
    report = run_batch(sessions, maps, client=client)
    sheets = _by_sheet(report)
    assert {s: r["status"] for s, r in sheets.items()} == {"bad-json": "failed", "box1/a": "skipped",
                                                          "box1/b": "skipped", "box2/c": "skipped",
                                                          "box2/truncated": "failed"}
    assert sheets["box1/a"]["method"] == "psn" and len(sheets["box1/a"]["regions"]) == 2
    assert sheets["box2/truncated"]["note"] == "tried again: it failed in an earlier run"
    after = _untouched(maps)
    assert after == before   # no map set and no ledger entry rewritten: same inodes, same times
    assert json.loads((maps / REPORT_JSON).read_text())["totals"]["skipped"] == 3


def test_a_changed_input_is_redone_and_only_that_sheet(first_run, sessions, client):
    maps = first_run[0]
    others = _stats(maps / "box1")
    old_report = (maps / "box2" / "c" / REPORT_FILE).stat().st_ino
    old_maps = (maps / "box2" / "c" / "n_xyz.exr").read_bytes()
    _session(sessions / "box2" / "c", "bumps", 32, seed=7)   # rescanned: other passes, same names
    report = run_batch(sessions, maps, client=client)
    sheets = _by_sheet(report)
    assert sheets["box2/c"]["status"] == "done"
    assert sheets["box2/c"]["note"].startswith("redone: its inputs changed (pass_01.png, pass_02.png")
    assert sheets["box1/a"]["status"] == sheets["box1/b"]["status"] == "skipped"
    assert _stats(maps / "box1") == others
    assert (maps / "box2" / "c" / REPORT_FILE).stat().st_ino != old_report
    assert (maps / "box2" / "c" / "n_xyz.exr").read_bytes() != old_maps
    assert _leftovers(maps) == []


def test_changed_options_and_a_damaged_map_set_are_redone(first_run, sessions):
    maps = first_run[0]
    (maps / "box1" / "b" / "preview" / "rho.png").unlink()
    result = process_sheet(_job(sessions, maps, "box1/b"))
    assert result["status"] == "done" and result["note"] == "redone: the map set is incomplete (preview/rho.png is missing)"
    assert (maps / "box1" / "b" / "preview" / "rho.png").is_file()
    result = process_sheet(_job(sessions, maps, "box1/b", joint_refinement=False))
    assert result["status"] == "done" and result["note"] == "redone: the options changed (joint_refinement)"
    assert json.loads((maps / "box1" / "b" / REPORT_FILE).read_text())["joint_refinement"]["applied"] is False
    assert process_sheet(_job(sessions, maps, "box1/b", joint_refinement=False))["status"] == "skipped"


def test_a_folder_the_batch_did_not_make_is_left_alone(sessions, tmp_path):
    maps = tmp_path / "maps"
    (maps / "box1" / "a").mkdir(parents=True)
    (maps / "box1" / "a" / "notes.txt").write_text("mine")
    result = process_sheet(_job(sessions, maps, "box1/a"))
    assert result["status"] == "failed"
    assert "was not made by glossscan batch" in result["error"] and "move it away" in result["error"]
    assert [p.name for p in (maps / "box1" / "a").iterdir()] == ["notes.txt"]
    assert (maps / "box1" / "a" / "notes.txt").read_text() == "mine"


def test_a_second_writer_is_refused_and_nothing_is_written_twice(sessions, tmp_path):
    from glossscan_core.locks import exclusive_lock
    maps = tmp_path / "maps"
    job = _job(sessions, maps, "box2/c")
    (maps / "box2").mkdir(parents=True)
    with exclusive_lock(maps / "box2" / "c", "the output folder"):   # as a `glossscan reconstruct --out` holds it
        result = process_sheet(job)
    assert result["status"] == "failed" and "is in use by another GlossScan process" in result["error"]
    assert not (maps / "box2" / "c").exists()
    Path(job.ledger).parent.mkdir(parents=True, exist_ok=True)
    with exclusive_lock(job.ledger, "the batch's ledger entry"):     # as another batch's task holds it
        result = process_sheet(job)
    assert result["status"] == "failed" and result["error"].startswith("the batch's ledger entry ")
    assert "is in use by another GlossScan process" in result["error"]
    result = process_sheet(job)
    assert result["status"] == "done" and result["note"] == "tried again: it failed in an earlier run"


def _threads_setting():
    return os.environ.get("GLOSSSCAN_THREADS")


def test_local_workers_share_the_cores(client):
    from glossscan_core.batch import cores
    assert set(client.run(_threads_setting).values()) == {str(max(1, cores() // 2))}
    assert sorted(w["nthreads"] for w in client.scheduler_info(n_workers=-1)["workers"].values()) == [1, 1]


KILLED_TASK = textwrap.dedent("""
    import json, sys
    from glossscan_core.batch import SheetJob, process_sheet
    process_sheet(SheetJob(**json.loads(sys.argv[1])))
""")


def test_a_half_written_map_set_is_redone(sessions, tmp_path):
    """The task killed (SIGKILL) after the publish journal is written, before the map set is moved in."""
    maps = tmp_path / "maps"
    job = _job(sessions, maps, "box1/a")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
               **{FAULT_ENV: "publish:5"})
    done = subprocess.run([sys.executable, "-c", KILLED_TASK, json.dumps(job.__dict__)], check=False, env=env,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == -signal.SIGKILL, done.stderr
    assert json.loads(Path(job.ledger).read_text())["state"] == "started"
    assert _leftovers(maps)                   # its staging folder and journal are there
    result = process_sheet(job)
    assert result["status"] == "done" and result["note"] == "redone: an earlier run did not finish it"
    assert _leftovers(maps) == []
    assert json.loads(Path(job.ledger).read_text())["state"] == "done"
    assert process_sheet(job)["status"] == "skipped"


# --------------------------------------------------------------------------- a worker killed mid-task
def _executing(dask_worker):
    return [str(ts.key) for ts in dask_worker.state.executing]


def test_a_task_on_a_killed_worker_is_retried_and_its_map_set_is_whole(client, tmp_path, monkeypatch):
    sessions, maps, reference = tmp_path / "sessions", tmp_path / "maps", tmp_path / "reference"
    _session(sessions / "big", "print", 512)   # seconds to reconstruct: long enough to be caught running
    _session(sessions / "small" / "x", "bumps", 32, seed=3)
    _session(sessions / "small" / "y", "print", 32, seed=4)
    big = _job(sessions, maps, "big")
    outcome = {}
    thread = threading.Thread(target=lambda: outcome.update(run=_capture(lambda: main(
        ["batch", str(sessions), "--out", str(maps), "--scheduler", client.scheduler.address, "--quiet"]))))
    thread.start()
    try:
        deadline = time.monotonic() + 60
        while not (Path(big.ledger).is_file() and json.loads(Path(big.ledger).read_text())["state"] == "started"):
            assert time.monotonic() < deadline and thread.is_alive(), "the big sheet's task never started"
            time.sleep(0.02)
        running = client.run(_executing)
        victim = next(worker for worker, keys in running.items() if big.key in keys)
        os.kill(client.run(os.getpid)[victim], signal.SIGKILL)
    finally:
        thread.join(timeout=240)
    assert not thread.is_alive()
    rc, out, err = outcome["run"]
    assert rc == 0, (out, err)
    sheets = _by_sheet(json.loads((maps / REPORT_JSON).read_text()))
    assert {s: r["status"] for s, r in sheets.items()} == {"big": "done", "small/x": "done", "small/y": "done"}
    # the killed attempt left its ledger entry "started": the retry says so, on another worker process
    assert sheets["big"]["note"] == "redone: an earlier run did not finish it"
    assert sheets["big"]["worker"] != victim
    assert _leftovers(maps) == [] and _leftovers(sessions) == []
    # every map set as an undisturbed reconstruct (one thread, as the workers run) makes it
    monkeypatch.setenv("GLOSSSCAN_THREADS", "1")
    for sheet in sheets:
        reconstruct(sessions / sheet, reference / sheet)
        made, undisturbed = _content(maps / sheet), _content(reference / sheet)
        assert made[0].keys() == undisturbed[0].keys()
        assert made == undisturbed, sheet
        assert json.loads(Path(_job(sessions, maps, sheet).ledger).read_text())["state"] == "done"
    assert load_session(sessions / "big").width == 512


# --------------------------------------------------------------------------- a sheet in bands on the cluster
def test_a_sheet_in_bands_runs_its_bands_as_tasks_and_matches_the_bands_made_in_one_process(client, tmp_path,
                                                                                           monkeypatch):
    sessions, maps, reference = tmp_path / "sessions", tmp_path / "maps", tmp_path / "reference"
    _session(sessions / "giant", "print", 160, seed=5)
    tiling = {"sheet_pixels": 64 * 64, "band_rows": 48, "max_memory": 2 << 30}   # a sheet stage of every 3rd pixel, 4 bands
    from distributed import get_task_stream
    with get_task_stream(client=client) as stream:
        report = run_batch(sessions, maps, client=client, **tiling)
    assert report["totals"]["done"] == 1
    band_tasks = [t for t in stream.data if str(t["key"]).startswith("band_task")]
    assert len(band_tasks) == 4
    made = json.loads((maps / "giant" / REPORT_FILE).read_text())
    assert made["tiling"]["banded"] and made["tiling"]["bands"] == 4
    # the same bands made in this process, one thread each as the workers: the same map set
    monkeypatch.setenv("GLOSSSCAN_THREADS", "1")
    reconstruct(sessions / "giant", reference / "giant", **tiling)
    ours, theirs = _content(maps / "giant"), _content(reference / "giant")
    assert ours[0].keys() == theirs[0].keys()
    assert ours == theirs


# --------------------------------------------------------------------------- progress on a terminal
def test_progress_on_a_terminal_is_one_bar_redrawn_in_place():
    import fcntl
    import pty
    import struct
    import termios

    from glossscan_core.batch import ProgressDisplay
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 200, 0, 0))   # 200 columns
    stream = open(slave, "w", encoding="utf-8")
    display = ProgressDisplay(stream=stream)
    display.start(3, "http://127.0.0.1:8787/status")
    display.event((0.0, {"sheet": "box1/a", "message": "joint refinement of 2304 pixels"}))
    sheet = {"sheet": "box1/a", "status": "done", "method": "psn", "wall_s": 1.5, "error": None}
    display.finished(sheet)
    display.finished({**sheet, "sheet": "box1/b", "status": "skipped"})
    display.finished({**sheet, "sheet": "box2/c", "status": "failed", "error": "pass_02.png is truncated"})
    display.close()
    stream.close()
    text = b""
    while chunk := _read_ready(master):
        text += chunk
    os.close(master)
    text = text.decode()
    assert "Dask dashboard: http://127.0.0.1:8787/status" in text
    assert "\r\x1b[2K[######..............] 1/3 sheets (1 done, 0 skipped, 0 failed) · " in text
    assert "box1/a: joint refinement of 2304 pixels" in text
    assert "  failed box2/c: pass_02.png is truncated" in text
    assert re.search(r"\r\x1b\[2K  3/3 sheets \(1 done, 1 skipped, 1 failed\) · [\d.]+ sheets/h · 0 s left", text)


def _read_ready(fd):
    """What the terminal ``fd`` has to read (b"" once drained: EIO after its other end closed)."""
    import select
    try:
        return os.read(fd, 65536) if select.select([fd], [], [], 0.2)[0] else b""
    except OSError:
        return b""
