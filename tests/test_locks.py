"""Folder locks: a second process is refused at once, and a killed holder leaves no stale lock."""
import os
import signal
import subprocess
import sys
import textwrap

import pytest

from glossscan_core.errors import BusyError
from glossscan_core.locks import exclusive_lock, lock_path

HOLDER = textwrap.dedent("""
    import sys, time
    from glossscan_core.locks import exclusive_lock
    with exclusive_lock(sys.argv[1], "the test folder"):
        print("held", flush=True)
        time.sleep(60)
""")


def _hold(folder):
    child = subprocess.Popen([sys.executable, "-c", HOLDER, str(folder)], stdout=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "held"
    return child


def test_lock_file_lies_beside_the_folder(tmp_path):
    assert lock_path(tmp_path / "maps") == tmp_path / ".maps.lock"
    with exclusive_lock(tmp_path / "maps", "the output folder") as path:
        assert path.exists() and not (tmp_path / "maps").exists()
    assert not path.exists()   # removed by its holder


def test_second_process_is_refused_and_a_killed_holder_frees_the_lock(tmp_path):
    folder = tmp_path / "maps"
    child = _hold(folder)
    try:
        with pytest.raises(BusyError, match="in use by another GlossScan process"):
            with exclusive_lock(folder, "the output folder"):
                pass
    finally:
        os.kill(child.pid, signal.SIGKILL)
        child.wait()
    assert lock_path(folder).exists()                   # a killed holder leaves its file behind,
    with exclusive_lock(folder, "the output folder"):   # but the OS dropped its lock
        pass
    assert not lock_path(folder).exists()


def test_released_after_the_body(tmp_path):
    with exclusive_lock(tmp_path / "s", "the session"):
        pass
    with exclusive_lock(tmp_path / "s", "the session"):
        pass


def test_many_processes_take_turns_without_two_holders(tmp_path):
    """Processes that lock, append to a file and release in a loop never overlap, although each
    release removes the lock file that the others may have just opened."""
    script = textwrap.dedent("""
        import os, sys, time
        from glossscan_core.errors import BusyError
        from glossscan_core.locks import exclusive_lock
        folder, log, me = sys.argv[1], sys.argv[2], sys.argv[3]
        done = 0
        while done < 30:
            try:
                with exclusive_lock(folder, "the test folder"):
                    with open(log, "a") as f:
                        f.write(f"in {me}\\n"); f.flush()
                        time.sleep(0.001)
                        f.write(f"out {me}\\n")
                    done += 1
            except BusyError:
                time.sleep(0.0005)
    """)
    log = tmp_path / "log"
    children = [subprocess.Popen([sys.executable, "-c", script, str(tmp_path / "f"), str(log), str(i)])
                for i in range(3)]
    assert [c.wait(timeout=120) for c in children] == [0, 0, 0]
    lines = log.read_text().split("\n")[:-1]
    assert len(lines) == 180
    for enter, leave in zip(lines[::2], lines[1::2]):   # every "in" is followed by its own "out"
        assert enter.startswith("in ") and leave == "out " + enter[3:]
    assert not lock_path(tmp_path / "f").exists()
