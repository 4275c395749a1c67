"""Bad arguments to `glossscan scan run`, `resume` and `import`: one line on stderr, exit 2, no
traceback, and nothing written.

Most cases run the command line in-process (`glossscan_core.cli.main`, so an argument with a NUL
byte, which no exec can pass, reaches it too); an unreadable file is read by a real child process
that cannot read it (without CAP_DAC_OVERRIDE when the tests run as root, which reads every file).
"""

import json
import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from glossscan_core.acquisition.runner import encode_scan
from glossscan_core.cli import main
from support import ROOT

PATTERN = "scan_e{elevation}_a{azimuth}_{kind}.png"
LONG = "x" * 300


def _scans(folder, size=(24, 32), odd=None):
    """Three 16-bit scans at 300 dpi named by PATTERN; ``odd`` gives the last one another size."""
    folder.mkdir(parents=True, exist_ok=True)
    for i, azimuth in enumerate((-90, 30, 150)):
        shape = odd if (odd and i == 2) else size
        img = np.full((*shape, 3), 9000 * (i + 1), np.uint16)
        (folder / PATTERN.format(elevation=45, azimuth=azimuth, kind="sheet")).write_bytes(encode_scan(img, "png", 300.0))


@pytest.fixture
def place(tmp_path, monkeypatch):
    """A working folder with a file, an empty folder, scans, odd plan and sidecar files."""
    monkeypatch.chdir(tmp_path)
    Path("afile").write_text("not a folder")
    Path("empty").mkdir()
    _scans(Path("scans"))
    _scans(Path("odd"), odd=(24, 31))
    Path("plan.txt").write_text("a plan, not JSON")
    sidecars = {"deep.json": "[" * 100000 + "]" * 100000,
                "nul.json": json.dumps({"passes": [{"file": "x\0y.png"}]}),
                "long.json": json.dumps({"passes": [{"file": LONG + ".png"}]}),
                "five.json": json.dumps({"passes": [5]}),
                "dark.json": json.dumps({"dpi": 300, "dark": 5, "passes": [{"file": "scan_e45_a30_sheet.png"}]}),
                "dpi.json": json.dumps({"dpi": "abc", "passes": [{"file": "scan_e45_a30_sheet.png"}]}),
                "light.json": '{"dpi": 300, "passes": [{"file": "scan_e45_a30_sheet.png", "role": "diffuse", '
                              '"light": {"direction": [0, 0, 1e400]}}]}'}
    for name, text in sidecars.items():
        Path("scans", name).write_text(text)
    return tmp_path


RUN = ["scan", "run", "--size", "16", "--yes", "--quiet"]
CASES = {
    "run into a file": [*RUN, "--out", "afile"],
    "run below a file": [*RUN, "--out", "afile/s"],
    "run NUL name": [*RUN, "--out", "s\0x"],
    "run newline name": [*RUN, "--out", "s\nx"],
    "run 300 characters": [*RUN, "--out", LONG],
    "run empty name": [*RUN, "--out", ""],
    "run size 0": [*RUN, "--out", "s", "--size", "0"],
    "run size huge": [*RUN, "--out", "s", "--size", "100000"],
    "run seed negative": [*RUN, "--out", "s", "--seed", "-1"],
    "run dpi nan": [*RUN, "--out", "s", "--dpi", "nan"],
    "run dpi inf": [*RUN, "--out", "s", "--dpi", "1e400"],
    "run dpi negative": [*RUN, "--out", "s", "--dpi", "-300"],
    "run area nan": [*RUN, "--out", "s", "--area", "0,0,nan,10"],
    "run area short": [*RUN, "--out", "s", "--area", "0,0,10"],
    "run placement nan": [*RUN, "--out", "s", "--placement-error", "nan"],
    "run negative duration": [*RUN, "--out", "s", "--seconds-per-pass", "-1"],
    "run white reflectance 0": [*RUN, "--out", "s", "--white-reflectance", "0"],
    "run plan not JSON": [*RUN, "--out", "s", "--plan", "plan.txt"],
    "run plan missing": [*RUN, "--out", "s", "--plan", "nothere.json"],
    "run plan NUL name": [*RUN, "--out", "s", "--plan", "p\0.json"],
    "run plan a folder": [*RUN, "--out", "s", "--plan", "empty"],
    "run device option": [*RUN, "--out", "s", "--device-option", "no-equals-sign"],
    "resume nonexistent": ["scan", "resume", "nothere", "--yes"],
    "resume a file": ["scan", "resume", "afile", "--yes"],
    "resume no session": ["scan", "resume", "empty", "--yes"],
    "resume no session --repair": ["scan", "resume", "empty", "--repair", "--yes"],
    "resume NUL name": ["scan", "resume", "s\0x", "--yes"],
    "resume 300 characters": ["scan", "resume", LONG, "--yes"],
    "status a file": ["scan", "status", "afile"],
    "import nonexistent": ["scan", "import", "nothere", "--out", "s", "--pattern", PATTERN],
    "import a file": ["scan", "import", "afile", "--out", "s", "--pattern", PATTERN],
    "import NUL source": ["scan", "import", "sc\0ans", "--out", "s", "--pattern", PATTERN],
    "import into a file": ["scan", "import", "scans", "--out", "afile", "--pattern", PATTERN],
    "import NUL name": ["scan", "import", "scans", "--out", "s\0x", "--pattern", PATTERN],
    "import 300 characters": ["scan", "import", "scans", "--out", LONG, "--pattern", PATTERN],
    "import mismatched sizes": ["scan", "import", "odd", "--out", "s", "--pattern", PATTERN],
    "import unknown field": ["scan", "import", "scans", "--out", "s", "--pattern", "scan_{nope}.png"],
    "import no match": ["scan", "import", "scans", "--out", "s", "--pattern", "other_{azimuth}.png"],
    "import dpi nan": ["scan", "import", "scans", "--out", "s", "--pattern", PATTERN, "--dpi", "nan"],
    "import elevation inf": ["scan", "import", "scans", "--out", "s", "--pattern", PATTERN, "--elevation", "1e400"],
    "import sidecar missing": ["scan", "import", "scans", "--out", "s", "--sidecar", "scans/nothere.json"],
    "import sidecar not JSON": ["scan", "import", "scans", "--out", "s", "--sidecar", "plan.txt"],
    "import sidecar too deep": ["scan", "import", "scans", "--out", "s", "--sidecar", "scans/deep.json"],
    "import sidecar NUL file": ["scan", "import", "scans", "--out", "s", "--sidecar", "scans/nul.json"],
    "import sidecar long file": ["scan", "import", "scans", "--out", "s", "--sidecar", "scans/long.json"],
    "import sidecar pass 5": ["scan", "import", "scans", "--out", "s", "--sidecar", "scans/five.json"],
    "import sidecar dark 5": ["scan", "import", "scans", "--out", "s", "--sidecar", "scans/dark.json"],
    "import sidecar dpi text": ["scan", "import", "scans", "--out", "s", "--sidecar", "scans/dpi.json"],
    "import sidecar light inf": ["scan", "import", "scans", "--out", "s", "--sidecar", "scans/light.json"],
}


@pytest.mark.parametrize("argv", CASES.values(), ids=CASES.keys())
def test_bad_argument_is_one_line_and_exit_2(place, argv, capsys):
    before = sorted(p.name for p in place.iterdir())
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and err.startswith("glossscan: error: "), err
    assert "\0" not in err and "Traceback" not in err
    assert sorted(p.name for p in place.iterdir() if not p.name.endswith(".lock")) == before   # nothing written


def test_odd_names_are_shown_escaped(place, capsys):
    assert main([*RUN, "--out", "s\nx"]) == 2
    assert "name s\\nx is" in capsys.readouterr().err


def test_unreadable_file_in_a_folder_import(tmp_path):
    _scans(tmp_path / "scans")
    secret = tmp_path / "scans" / PATTERN.format(elevation=45, azimuth=30, kind="sheet")
    secret.chmod(0)
    prefix = []
    if os.geteuid() == 0:   # root reads any file: the child runs without the capabilities that let it
        if shutil.which("setpriv") is None:
            pytest.fail("running as root, this test drops CAP_DAC_OVERRIDE with setpriv (Debian's util-linux); "
                        "install util-linux")
        prefix = ["setpriv", "--bounding-set", "-dac_override,-dac_read_search"]
    res = subprocess.run([*prefix, sys.executable, "-m", "glossscan_core.cli", "scan", "import", str(tmp_path / "scans"),
                          "--out", str(tmp_path / "s"), "--pattern", PATTERN], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 2, res.stderr
    assert len(res.stderr.splitlines()) == 1 and "cannot be read" in res.stderr and secret.name in res.stderr
    assert not (tmp_path / "s").exists()
    assert stat.S_IMODE(secret.stat().st_mode) == 0   # the source is left as it was


@pytest.fixture
def small_disk(tmp_path):
    """A 200 KiB tmpfs (needs root with mount rights, as on the project's Debian machines), unmounted afterwards."""
    mount = tmp_path / "disk"
    mount.mkdir()
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=200k", "tmpfs", str(mount)], capture_output=True)
    if res.returncode != 0:
        pytest.fail(f"this test mounts a small tmpfs, which needs root with CAP_SYS_ADMIN: "
                    f"{res.stderr.decode().strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", str(mount)], check=True)


def test_disk_full_mid_session_is_one_line_and_resumable(small_disk):
    """Ten 64 px scans need ≈ 230 KiB: the disk fills up mid-session; with room again, the
    session resumes to the passes of an uninterrupted run."""
    out = small_disk / "s"
    cmd = [sys.executable, "-m", "glossscan_core.cli", "scan", "run", "--out", str(out), "--geometry", "two-lamp",
           "--size", "64", "--yes", "--quiet"]
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and len(res.stderr.splitlines()) == 1, res.stderr
    assert "No space left on device" in res.stderr and "glossscan scan resume" in res.stderr
    assert not list(out.glob(".*.tmp"))
    subprocess.run(["mount", "-o", "remount,size=4m", str(small_disk)], check=True)
    res = subprocess.run([sys.executable, "-m", "glossscan_core.cli", "scan", "resume", str(out), "--yes", "--quiet"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    reference = small_disk / "ref"
    assert subprocess.run([*cmd[:6], str(reference), *cmd[7:]], cwd=ROOT, timeout=120).returncode == 0
    pngs = lambda folder: {p.name: p.read_bytes() for p in folder.iterdir() if p.suffix == ".png"}  # noqa: E731
    assert pngs(out) == pngs(reference)
