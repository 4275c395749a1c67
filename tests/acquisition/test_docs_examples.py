"""Every `glossscan scan …` command the README and docs/acquisition.md show, run as written.

The commands are read from the pages themselves (``sh`` blocks, backslash continuations joined,
and inline code), so the pages cannot drift from the program. They run in document order in a
temporary folder standing for the repository's root (``glossscan_core`` linked into it, so the
relative ``--sane-config`` path resolves; SANE_CONFIG_DIR names the repository's configuration,
whose only device is SANE's ``test``), with Enter pressed at every prompt. Each must exit 0, and
each session it writes must pass `glossscan info`. A folder to import that a page names is made
first (simulated scans named by the command's pattern). A command with a placeholder (an upper-case
word such as DEVICE or SESSION) is a template for a real device: it is parsed, not run.
"""

import os
import re
import shlex
import subprocess
import sys

import pytest

from glossscan_core.acquisition import Light, ScanSettings
from glossscan_core.acquisition.runner import encode_scan
from glossscan_core.acquisition.sane import TEST_CONFIG_DIR
from glossscan_core.acquisition.simulated import SimulatedBackend
from glossscan_core.cli import build_parser
from glossscan_core.geometry import direction_from_angles
from support import ROOT

PAGES = ["README.md", "docs/acquisition.md"]
SUBCOMMANDS = {"run", "resume", "status", "devices", "import"}
PLACEHOLDER = re.compile(r"[A-Z][A-Z_]{2,}")


def shown_commands(text: str) -> list[list[str]]:
    """argv of every `glossscan scan SUBCOMMAND …` in ``text``, in document order."""
    found = []
    fences = list(re.finditer(r"```sh\n(.*?)```", text, re.S))
    for m in fences:
        block = re.sub(r"\\\n\s*", " ", m.group(1))
        for n, line in enumerate(block.splitlines()):
            argv = shlex.split(line, comments=True)
            if argv[:2] == ["glossscan", "scan"]:
                found.append((m.start(), n, argv))
    prose = re.sub(r"```.*?```", lambda m: " " * len(m.group(0)), text, flags=re.S)
    for m in re.finditer(r"`([^`]+)`", prose):
        words = m.group(1).split()   # a command line, not a mention of a subcommand (`glossscan scan run …`)
        if words[:2] == ["glossscan", "scan"] and len(words) > 3 and words[2] in SUBCOMMANDS and "…" not in words:
            found.append((m.start(), 0, shlex.split(" ".join(words))))
    return [argv for _, _, argv in sorted(found, key=lambda f: f[:2])]


def _is_template(argv):
    return any(PLACEHOLDER.fullmatch(word) for word in argv)


def _option(argv, name):
    return argv[argv.index(name) + 1] if name in argv else None


def _make_scans_to_import(folder, pattern):
    """Three simulated 16-bit scans under lights at elevation 45°, named by ``pattern``."""
    folder.mkdir(parents=True)
    backend = SimulatedBackend(size_px=(48, 48))
    ext = pattern.rsplit(".", 1)[-1]
    for azimuth in (-90, 30, 150):
        light = Light(f"a{azimuth}", tuple(float(c) for c in direction_from_angles(45.0, azimuth)))
        scan = backend.scan(ScanSettings(dpi=300.0), light, label=f"a{azimuth}")
        name = pattern.format(elevation=45, azimuth=azimuth, kind="sheet", role="diffuse")
        (folder / name).write_bytes(encode_scan(scan.image, "tiff" if ext in ("tif", "tiff") else "png", 300.0))


def _glossscan(argv, cwd, env):
    return subprocess.run([sys.executable, "-m", "glossscan_core.cli", *argv[1:]], cwd=cwd, env=env,
                          input="\n" * 64, capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("page", PAGES)
def test_every_scan_command_shown_runs_as_written(page, tmp_path):
    commands = shown_commands((ROOT / page).read_text("utf-8"))
    runnable = [argv for argv in commands if not _is_template(argv)]
    assert len(runnable) >= 3, commands
    (tmp_path / "glossscan_core").symlink_to(ROOT / "glossscan_core", target_is_directory=True)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "SANE_CONFIG_DIR": str(TEST_CONFIG_DIR)}
    for argv in runnable:
        sub = argv[2]
        if sub == "import" and not (tmp_path / argv[3]).exists():
            _make_scans_to_import(tmp_path / argv[3], _option(argv, "--pattern"))
        res = _glossscan(argv, tmp_path, env)
        assert res.returncode == 0, f"{shlex.join(argv)}\n{res.stderr}"
        assert "Traceback" not in res.stderr
        session = _option(argv, "--out") if sub in ("run", "import") else argv[3] if sub == "resume" else None
        if session is not None and "--print-plan" not in argv:
            info = _glossscan(["glossscan", "info", session], tmp_path, env)
            assert info.returncode == 0, f"glossscan info {session} after {shlex.join(argv)}\n{info.stdout}{info.stderr}"


@pytest.mark.parametrize("page", PAGES)
def test_every_template_shown_parses(page):
    """A command for a real device cannot run here; its options must still be the program's."""
    templates = [argv for argv in shown_commands((ROOT / page).read_text("utf-8")) if _is_template(argv)]
    for argv in templates:
        filled = [("x" if PLACEHOLDER.fullmatch(word) else word) for word in argv[1:]]
        build_parser().parse_args(filled)   # SystemExit (exit 2) on an unknown option or value


def test_extraction_sees_the_commands():
    """The reader finds continuation lines, inline commands and templates (checked on a sample)."""
    text = ("```sh\nglossscan scan run --out a \\\n    --yes   # comment\nglossscan info a\n```\n"
            "Then `glossscan scan resume\na` and `glossscan scan resume SESSION --lamps usb`; not `glossscan scan "
            "run|resume`, `glossscan scan import` or `glossscan scan run …`.")
    assert shown_commands(text) == [["glossscan", "scan", "run", "--out", "a", "--yes"],
                                    ["glossscan", "scan", "resume", "a"],
                                    ["glossscan", "scan", "resume", "SESSION", "--lamps", "usb"]]
