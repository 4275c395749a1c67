"""A damaged journal header, rebuilt by `glossscan scan resume --repair` from scan-plan.json and
the scans' checksums, or refused with one line per thing that cannot be recovered.

The damaged session is real: a `scan run` of the simulated scanner killed with SIGKILL after three
passes; the repaired session must equal an uninterrupted run of the same seed byte for byte.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

from glossscan_core.acquisition import plan_from_geometry, run_session, session_state
from glossscan_core.acquisition.journal import PLAN_FILE, Journal, encode_record, plan_digest
from glossscan_core.acquisition.simulated import SimulatedBackend
from support import ROOT

SIZE = 32


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "glossscan_core.cli", "scan", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)


def _pngs(folder):
    return {p.name: p.read_bytes() for p in folder.iterdir() if p.suffix == ".png"}


def _doc(folder):
    """session.json without what differs between two runs of one seed (start time, scan duration)."""
    doc = json.loads((folder / "session.json").read_text())
    doc.pop("created")
    doc["device"].pop("seconds_per_pass")
    return doc


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "s"
    return run_session(out, plan_from_geometry("two-lamp", 300.0), SimulatedBackend(size_px=(SIZE, SIZE)))


@pytest.fixture(scope="module")
def killed(tmp_path_factory):
    """A two-lamp session (10 scans) whose `scan run` was killed with SIGKILL after 3 passes."""
    out = tmp_path_factory.mktemp("killed") / "s"
    proc = subprocess.Popen([sys.executable, "-m", "glossscan_core.cli", "scan", "run", "--out", str(out),
                             "--geometry", "two-lamp", "--size", str(SIZE), "--seconds-per-pass", "0.3", "--yes",
                             "--quiet"], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while not (Journal(out).exists() and len(Journal(out).passes()) >= 3):
        assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read().decode()
        time.sleep(0.02)
    time.sleep(0.1)
    proc.send_signal(signal.SIGKILL)
    proc.wait(30)
    assert 3 <= len(Journal(out).passes()) < 10
    return out


def _copy(killed, tmp_path):
    out = tmp_path / "s"
    shutil.copytree(killed, out)
    return out


def _cut(data):
    """The header line cut in the middle (a torn first record)."""
    first, rest = data.split(b"\n", 1)
    return first[:len(first) // 2] + b"\n" + rest


def _garbage(data):
    """The first 80 bytes overwritten with random bytes."""
    return os.urandom(80) + data[80:]


def _wrong_plan(data):
    """A well-formed header of another plan (three-light at 600 dpi), with that plan's own digest."""
    first, rest = data.split(b"\n", 1)
    head = json.loads(first)
    head["plan"] = plan_from_geometry("three-light", 600.0).to_json()
    head["plan_sha256"] = plan_digest(head["plan"], head["backend"])
    return encode_record(head) + rest


@pytest.mark.parametrize("damage", [_cut, _garbage, _wrong_plan], ids=["cut", "garbage", "wrong-plan"])
def test_damaged_header_is_refused_then_repaired_to_the_same_bytes(killed, reference, tmp_path, damage):
    out = _copy(killed, tmp_path)
    journal = out / "journal.jsonl"
    damaged = damage(journal.read_bytes())
    journal.write_bytes(damaged)

    res = _cli("resume", out, "--yes", "--quiet")
    assert res.returncode == 2 and len(res.stderr.splitlines()) == 1, res.stderr
    assert "--repair" in res.stderr and "Traceback" not in res.stderr

    res = _cli("resume", out, "--repair", "--yes", "--quiet")
    assert res.returncode == 0, res.stderr
    assert "journal rebuilt: header from scan-plan.json" in res.stderr
    assert session_state(out)["complete"]
    assert _pngs(out) == _pngs(reference)           # no pass lost, none changed, the missing ones scanned
    assert _doc(out) == _doc(reference)
    kept = list(out.glob("journal.jsonl.damaged-*"))
    assert len(kept) == 1 and kept[0].read_bytes() == damaged   # the damaged journal is kept as it was
    events = [r["event"] for r in Journal(out).records()]
    assert events[0] == "begin" and events.count("repair") == 1 and events[-1] == "complete"
    assert _cli("resume", out, "--repair", "--yes").returncode == 0   # whole now: nothing to repair


def test_plan_copy_missing_as_well_is_said_in_one_line(killed, tmp_path):
    out = _copy(killed, tmp_path)
    journal = out / "journal.jsonl"
    journal.write_bytes(_cut(journal.read_bytes()))
    (out / PLAN_FILE).unlink()
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    res = _cli("resume", out, "--repair", "--yes", "--quiet")
    assert res.returncode == 2 and len(res.stderr.splitlines()) == 1, res.stderr
    assert res.stderr.startswith("glossscan: error: cannot recover the scan plan:") and PLAN_FILE in res.stderr
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before   # nothing changed


def test_plan_copy_of_another_session_is_not_taken(killed, reference, tmp_path):
    """A scan-plan.json of another plan and a cut header: no copy agrees with the recorded passes."""
    out = _copy(killed, tmp_path)
    journal = out / "journal.jsonl"
    journal.write_bytes(_cut(journal.read_bytes()))
    other = run_session(tmp_path / "other", plan_from_geometry("one-lamp", 300.0), SimulatedBackend(size_px=(16, 16)))
    shutil.copy(other / PLAN_FILE, out / PLAN_FILE)
    res = _cli("resume", out, "--repair", "--yes", "--quiet")
    assert res.returncode == 2 and "cannot recover the scan plan" in res.stderr and "another plan" in res.stderr


def test_missing_and_changed_scans_are_listed_one_line_each(killed, tmp_path):
    out = _copy(killed, tmp_path)
    journal = out / "journal.jsonl"
    journal.write_bytes(_garbage(journal.read_bytes()))
    recorded = sorted(Journal(out).scan()[0], key=lambda r: r.get("step", -1))
    files = [r["file"] for r in recorded if r["event"] == "pass"]
    (out / files[0]).unlink()
    changed = out / files[1]
    changed.write_bytes(changed.read_bytes()[:-1] + b"\0")
    before = journal.read_bytes()
    res = _cli("resume", out, "--repair", "--yes", "--quiet")
    lines = res.stderr.splitlines()
    assert res.returncode == 2 and len(lines) == 2, res.stderr
    assert files[0] in lines[0] and "missing" in lines[0]
    assert files[1] in lines[1] and "checksum" in lines[1]
    assert all(line.startswith("glossscan: error: cannot recover ") for line in lines)
    assert journal.read_bytes() == before and not list(out.glob("journal.jsonl.damaged-*"))


def test_header_whole_but_plan_copy_gone_resumes_without_repair(killed, reference, tmp_path):
    out = _copy(killed, tmp_path)
    (out / PLAN_FILE).unlink()
    res = _cli("resume", out, "--yes", "--quiet")
    assert res.returncode == 0, res.stderr
    assert _pngs(out) == _pngs(reference)
    res = _cli("resume", out, "--repair", "--yes")   # the plan copy is made again from the whole header
    assert res.returncode == 0 and "written again" in res.stderr, res.stderr
    assert json.loads((out / PLAN_FILE).read_text())["plan"] == json.loads(
        (reference / PLAN_FILE).read_text())["plan"]


def test_killed_before_the_journal_began(killed, reference, tmp_path):
    """Only scan-plan.json was written (killed before the journal's first record): `scan run`
    calls it a session, `scan resume` points to --repair, which scans the whole plan."""
    out = tmp_path / "s"
    out.mkdir()
    shutil.copy(killed / PLAN_FILE, out / PLAN_FILE)
    res = _cli("run", "--out", out, "--geometry", "two-lamp", "--size", SIZE, "--yes", "--quiet")
    assert res.returncode == 2 and "already holds a session" in res.stderr
    res = _cli("resume", out, "--yes", "--quiet")
    assert res.returncode == 2 and "--repair" in res.stderr and len(res.stderr.splitlines()) == 1
    res = _cli("resume", out, "--repair", "--yes", "--quiet")
    assert res.returncode == 0, res.stderr
    assert _pngs(out) == _pngs(reference) and _doc(out) == _doc(reference)
