"""The command under hostile input: the fuzzer of benchmarks/hostile.py, seeded and bounded, finds no
crash and loses no data; and main() turns every failure that is the input's or the machine's into
one line on stderr.

The fuzz run builds its cases from ``glossscan synth --size 32`` sessions and runs each as a real
``python -m glossscan_core.cli`` child under RLIMIT_AS, two at a time (about two minutes on two
cores). A failure lists each crash with its case, command and last stderr line; rebuild a case with
``python benchmarks/hostile.py --case FAMILY/NNN --keep DIR`` and run its command in DIR/FAMILY/NNN.
"""
import importlib.util
import os
import signal
import subprocess
import sys
import time

import pytest
from support import ROOT

from glossscan_core import cli
from glossscan_core.errors import GlossScanError, one_line
from glossscan_core.session import load_session

_spec = importlib.util.spec_from_file_location("hostile", ROOT / "benchmarks" / "hostile.py")
hostile = sys.modules.setdefault("hostile", importlib.util.module_from_spec(_spec))
_spec.loader.exec_module(hostile)

SEED = 20261217
CASES_PER_FAMILY = 12


def _glossscan(*argv, cwd=None, **kwargs):
    env = hostile.child_env()
    return subprocess.run([sys.executable, "-m", "glossscan_core.cli", *map(str, argv)], cwd=cwd, env=env,
                          capture_output=True, text=True, **kwargs)


def _one_error_line(run):
    lines = run.stderr.rstrip("\n").split("\n")
    assert run.returncode == 2, (run.returncode, run.stderr)
    assert len(lines) == 1 and lines[0].startswith("glossscan: error: "), run.stderr
    return lines[0]


@pytest.fixture(scope="module")
def bases(tmp_path_factory):
    return hostile.Bases(tmp_path_factory.mktemp("hostile") / "base", hostile.child_env(), log=lambda message: None)


@pytest.fixture(scope="module")
def fuzz_results(bases):
    return hostile.fuzz(seed=SEED, cases=CASES_PER_FAMILY, workers=2, log=lambda message: None, bases=bases)


def _report(results, key):
    return "\n".join(f"{c['case']}: {c['what']}\n    {c['command']}\n    {c.get('signature', '')}: "
                     f"{c.get('last_line', c.get('data_lost'))}" for c in results[key])


def test_fuzzed_commands_never_crash(fuzz_results):
    total = fuzz_results["total"]
    assert total["cases"] == CASES_PER_FAMILY * len(hostile.FAMILIES)
    assert total["clean_errors"] > 0 and total["ok"] > 0      # the cases reach both ends
    assert total["crashes"] == 0, f"{total['crashes']} crashes (seed {SEED}):\n" + _report(fuzz_results, "crashes")


def test_fuzzed_commands_never_lose_data(fuzz_results):
    assert fuzz_results["total"]["data_lost"] == 0, "inputs changed or removed:\n" + _report(fuzz_results, "data_lost")


def test_a_case_is_the_same_for_the_same_seed(tmp_path, bases):
    env = hostile.child_env()
    a = hostile.make_case(SEED, "session-json", 3, bases, tmp_path / "a")
    b = hostile.make_case(SEED, "session-json", 3, bases, tmp_path / "b")
    assert a.argv == b.argv and a.what == b.what
    assert (a.folder / "session" / "session.json").read_bytes() == (b.folder / "session" / "session.json").read_bytes()
    # the judge: a traceback is a crash with its innermost frame in the package
    record = hostile.run_case(hostile.Case("x", 0, "unknown method", ["reconstruct", "session", "--out", "out",
                                                                      "--method", "nope"], a.folder), env,
                              hostile.DEFAULT_MEMORY_MB << 20, 60)
    assert record["outcome"] == "clean error" and record.get("kind") == "usage"
    tb = ('Traceback (most recent call last):\n  File "/x/glossscan_core/cli.py", line 5, in main\n'
          '  File "/x/numpy/core.py", line 9, in f\nValueError: bad\n')
    assert hostile.traceback_signature(tb) == "ValueError at glossscan_core/cli.py:5"


# --------------------------------------------------------------------------- main()'s messages
def test_a_multi_line_message_is_printed_as_one_line(tmp_path, capsys):
    session = tmp_path / "session"
    assert _glossscan("synth", "--size", "16", "--out", session).returncode == 0
    text = (session / "session.json").read_text()
    # many schema problems at once: the loader's message lists them on several lines
    (session / "session.json").write_text(text.replace('"role": "diffuse"', '"role": "lamp"')
                                          .replace('"intensity": 0.5', '"intensity": "half"'))
    with pytest.raises(GlossScanError) as raised:
        load_session(session)
    assert cli.main(["reconstruct", str(session), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("glossscan: error: "), err
    if "\n" in str(raised.value):
        parts = [p.strip() for p in str(raised.value).splitlines() if p.strip()]
        assert err.rstrip("\n") == "glossscan: error: " + "; ".join(parts)


def test_one_line_joins_lines_and_escapes_control_characters():
    assert one_line("first\n  second\r\n\nthird\u2028fourth") == "first; second; third; fourth"
    assert one_line("bell\x07 and nul\x00") == "bell\\x07 and nul\\x00"
    assert one_line("\n") == "(no message)"


def _real_os_error(action):
    try:
        action()
    except OSError as exc:
        return exc
    raise AssertionError("no OSError")


def test_os_errors_say_the_path_the_reason_and_what_to_do(tmp_path):
    note = tmp_path / "note.txt"
    note.write_text("x")
    below = _real_os_error(lambda: os.mkdir(note / "out"))
    line = cli.os_error_message(below)
    assert str(note / "out") in line and "Not a directory" in line and "ENOTDIR" in line
    assert "file, not a folder" in line
    long = _real_os_error(lambda: open(tmp_path / ("n" * 300), "w"))
    assert "ENAMETOOLONG" in cli.os_error_message(long) and "shorter name" in cli.os_error_message(long)
    assert "…" in cli.os_error_message(long)          # a 300-character name is shortened in the message
    missing = _real_os_error(lambda: os.replace(tmp_path / "nowhere", tmp_path / "b"))
    assert " → " in cli.os_error_message(missing) and "ENOENT" in cli.os_error_message(missing)
    assert "\n" not in cli.os_error_message(long)


def test_an_os_error_of_a_command_is_one_clean_line(tmp_path):
    note = tmp_path / "note.txt"
    note.write_text("x")
    line = _one_error_line(_glossscan("synth", "--size", "16", "--out", note / "session"))
    assert "note.txt" in line


def test_an_os_error_in_process_is_one_clean_line_and_status_2(tmp_path, capsys, monkeypatch):
    note = tmp_path / "note.txt"
    note.write_text("x")
    # a command that meets a read-only or full disk: its OSError escapes to main
    monkeypatch.setattr(cli, "cmd_illuminants", lambda args: os.mkdir(note / "sub"))
    assert cli.main(["illuminants"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("glossscan: error: ") and "ENOTDIR" in err


def test_a_bug_keeps_its_traceback(monkeypatch):
    def buggy(args):
        raise ZeroDivisionError("a bug")
    monkeypatch.setattr(cli, "cmd_illuminants", buggy)
    with pytest.raises(ZeroDivisionError):
        cli.main(["illuminants"])


def test_out_of_memory_is_one_clean_line(tmp_path):
    run = subprocess.run([sys.executable, "-c", hostile._LAUNCH, str(1536 << 20), "-1", "synth", "--size", "60000",
                          "--out", str(tmp_path / "big")], env=hostile.child_env(), capture_output=True, text=True,
                         timeout=120)
    _one_error_line(run)
    assert not (tmp_path / "big").exists() or not any((tmp_path / "big").iterdir())


def test_ctrl_c_exits_130_with_one_line(tmp_path):
    env = {**hostile.child_env(), "PYTHONUNBUFFERED": "1"}
    # Ctrl-C in a terminal: SIGINT at its default in the child. A test run started in the background
    # (`make test &`) ignores SIGINT; the child would inherit that, and Python keeps an ignored SIGINT ignored
    proc = subprocess.Popen([sys.executable, "-m", "glossscan_core.cli", "demo", "--size", "128", "--out",
                             str(tmp_path / "demo")], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    first = proc.stdout.readline()              # the scan is simulated: reconstruct runs now
    assert first.startswith("1. "), first + proc.stderr.read()
    time.sleep(0.2)
    assert proc.poll() is None, "the demo ended before Ctrl-C was sent: nothing was interrupted"
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert err.strip().split("\n")[-1] == "glossscan: interrupted" and "Traceback" not in err


def test_a_reader_that_leaves_the_pipe_gets_no_traceback():
    read, write = os.pipe()
    os.close(read)                                  # glossscan illuminants | head -0
    try:
        run = subprocess.run([sys.executable, "-m", "glossscan_core.cli", "illuminants"], stdout=write,
                             stderr=subprocess.PIPE, env=hostile.child_env(), text=True, timeout=120)
    finally:
        os.close(write)
    assert run.returncode == 141 and run.stderr == ""


@pytest.mark.parametrize("argv, phrase", [
    (["relight", "maps", "--out", "x.png", "--elevation", "abc"], "invalid float value: 'abc'"),
    (["scan", "status", "session", "--yes"], "unrecognized arguments: --yes"),
    ([], "the following arguments are required: command"),
])
def test_usage_errors_are_one_line(argv, phrase, capsys):
    with pytest.raises(SystemExit) as stop:
        cli.main(argv)
    err = capsys.readouterr().err
    assert stop.value.code == 2 and err.count("\n") == 1 and phrase in err and "--help" in err, err
