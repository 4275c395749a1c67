"""benchmarks/peer.py: GlossScan's estimators beside the RobustPhotometricStereo code on DiLiGenT.

Needs the DiLiGenT data (GLOSSSCAN_DILIGENT) and the peer's folder (GLOSSSCAN_PEER_RPS); without
them the side-by-side run is left out (pytest says so), and with GLOSSSCAN_REQUIRE_DATA=1, as CI
sets, it fails instead. The first run makes the peer's environment (out/peer-venv: pip install
scikit-learn opencv-python-headless numpy), about a minute.
"""
import json
import os
import subprocess
import sys

import pytest

from support import ROOT

SCRIPT = ROOT / "benchmarks" / "peer.py"
REQUIRED = os.environ.get("GLOSSSCAN_REQUIRE_DATA") == "1"
VARIABLES = ("GLOSSSCAN_DILIGENT", "GLOSSSCAN_PEER_RPS")


def benchmark(*args, env=None):
    path = os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=900,
                          env={**os.environ, "PYTHONPATH": path, **(env or {})})


def test_a_missing_peer_folder_is_one_line_and_exit_status_2(tmp_path):
    (tmp_path / "ballPNG").mkdir()
    done = benchmark("--root", str(tmp_path), "--peer", str(tmp_path / "nowhere"), "--objects", "ball")
    assert done.returncode == 2
    assert len(done.stderr.strip().splitlines()) == 1 and "rps.py" in done.stderr


def test_missing_data_is_one_line_and_exit_status_2(tmp_path):
    done = benchmark("--root", str(tmp_path), "--peer", str(tmp_path))
    assert done.returncode == 2
    assert len(done.stderr.strip().splitlines()) == 1 and "ballPNG" in done.stderr


@pytest.mark.skipif(not REQUIRED and not all(os.environ.get(v, "").strip() for v in VARIABLES),
                    reason="DiLiGenT data or the peer's code not given: set GLOSSSCAN_DILIGENT=DIR and "
                           "GLOSSSCAN_PEER_RPS=DIR to run the side-by-side benchmark")
def test_side_by_side_on_a_ball_subsample(tmp_path):
    missing = [v for v in VARIABLES if not os.environ.get(v, "").strip()]
    if missing:
        pytest.fail(f"GLOSSSCAN_REQUIRE_DATA=1 but {', '.join(missing)} is not set")
    out = tmp_path / "peer.json"
    done = benchmark("--objects", "ball", "--peer-pixels", "300", "--json", str(out))
    assert done.returncode == 0, done.stderr
    rows = {(r["implementation"], r["method"], r["sample"]): r for r in json.loads(out.read_text())["rows"]}
    assert set(rows) == {("peer", "L2", "subsample"), ("peer", "L1", "subsample"),
                         ("glossscan", "least squares", "subsample"), ("glossscan", "robust", "subsample"),
                         ("glossscan", "least squares", "mask"), ("glossscan", "robust", "mask")}
    for r in rows.values():
        assert 0 < r["mean_deg"] < 15 and r["seconds"] > 0 and r["kpx_per_s"] > 0, r
        assert r["pixels"] == (300 if r["sample"] == "subsample" else 15791)
    # plain least squares on the same samples, two implementations: the same normals
    assert abs(rows["peer", "L2", "subsample"]["mean_deg"]
               - rows["glossscan", "least squares", "subsample"]["mean_deg"]) < 0.1
    # both robust fits beat least squares on the ball's highlights; the whole mask holds its target
    assert rows["peer", "L1", "subsample"]["mean_deg"] < rows["peer", "L2", "subsample"]["mean_deg"]
    assert rows["glossscan", "robust", "subsample"]["mean_deg"] < rows["peer", "L1", "subsample"]["mean_deg"]
    assert rows["glossscan", "robust", "mask"]["mean_deg"] <= 2.5
    assert "| peer L1 | 300 |" in done.stdout


def test_a_folder_that_is_not_a_venv_is_left_alone(tmp_path):
    sys.path.append(str(ROOT / "benchmarks"))
    from peer import BenchmarkError, peer_python
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(BenchmarkError, match="not a virtual environment"):
        peer_python(tmp_path)
    assert (tmp_path / "notes.txt").read_text() == "mine"


def test_an_environment_that_cannot_be_made_is_one_line_and_exit_status_2(tmp_path):
    (tmp_path / "ballPNG").mkdir()
    for name in ("rps.py", "rpsnumerics.py", "psutil.py"):
        (tmp_path / name).write_text("")
    (tmp_path / "a-file").write_text("")
    done = benchmark("--root", str(tmp_path), "--peer", str(tmp_path), "--objects", "ball",
                     "--peer-venv", str(tmp_path / "a-file" / "venv"))
    assert done.returncode == 2
    assert len(done.stderr.strip().splitlines()) == 1 and "virtual environment" in done.stderr
