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
    with exclusive_lock(folder, "the output folder"):   # the OS dropped the dead holder's lock
        pass


def test_released_after_the_body(tmp_path):
    with exclusive_lock(tmp_path / "s", "the session"):
        pass
    with exclusive_lock(tmp_path / "s", "the session"):
        pass
