"""blender_addon.jobs: the worker threads behind the modal Scan and Reconstruct operators.

jobs.py holds no bpy, so it is loaded from its file here (importing the blender_addon package
would import bpy into the pytest process). Reconstruct runs the real pipeline on a simulated
session; the scan job is driven by a scan function that asks one question, as the session
runner does before a pass.
"""
import importlib.util
import time

import pytest

from glossscan_core.errors import SessionError
from glossscan_core.synthetic import synthetic_sheet, write_synthetic_session
from support import ROOT

_spec = importlib.util.spec_from_file_location("glossscan_addon_jobs", ROOT / "blender_addon" / "jobs.py")
jobs = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(jobs)


def _wait(predicate, timeout=30.0):
    end = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < end, "timed out"
        time.sleep(0.005)


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    folder = tmp_path_factory.mktemp("jobs") / "session"
    write_synthetic_session(synthetic_sheet("print", (64, 64), 150.0, seed=3), folder, "three-light")
    return folder


def test_reconstruct_in_a_thread_reports_progress(session, tmp_path):
    job = jobs.ReconstructJob(session, tmp_path / "maps").start()
    assert job.done.wait(120)
    assert job.error is None and not job.cancelled
    assert job.fraction == 1.0 and job.message.startswith("wrote")
    assert job.report["method"] == "psn" and (tmp_path / "maps" / "report.json").is_file()


def test_reconstruct_cancelled_writes_nothing(session, tmp_path):
    job = jobs.ReconstructJob(session, tmp_path / "maps")
    job.cancel()
    job.start()
    assert job.done.wait(60)
    assert job.cancelled and job.report is None and not (tmp_path / "maps").exists()
    assert not [p for p in tmp_path.iterdir()]            # no temporary folder left beside it


def test_reconstruct_error_is_kept_for_the_operator(tmp_path):
    job = jobs.ReconstructJob(tmp_path / "missing", tmp_path / "maps").run()
    assert isinstance(job.error, SessionError) and "session.json" in str(job.error)


def _asking_scan(prompt=None, progress=None, cancel=None, folder=None):
    progress("scan 1/2: sheet", 0.0)
    if prompt is not None:
        prompt("Place the sheet on the platen")
    progress("scan 2/2: sheet", 0.5)
    return folder, "test scan"


def test_scan_job_waits_for_the_answer():
    job = jobs.ScanJob(_asking_scan, folder="f").start()
    _wait(lambda: job.question == "Place the sheet on the platen")
    time.sleep(0.05)
    assert not job.done.is_set()                           # still waiting for the user
    job.answer()
    assert job.done.wait(5)
    assert job.result == ("f", "test scan") and job.question == "" and job.fraction == 1.0


def test_scan_job_cancelled_while_asking():
    job = jobs.ScanJob(_asking_scan, folder="f").start()
    _wait(lambda: bool(job.question))
    job.cancel()
    assert job.done.wait(5)
    assert job.cancelled and job.error is None and job.result is None


def test_scan_job_headless_does_not_ask():
    job = jobs.ScanJob(_asking_scan, folder="f").run(interactive=False)
    assert job.result == ("f", "test scan")
