"""Hostile session folders: each is refused by load_session, `glossscan info` and `glossscan reconstruct`
with one line naming the field and what to do (exit status 2), never a traceback; and info and
reconstruct decide the method and registration with one function."""

import json
import os
import re
import shutil

import imagecodecs
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from glossscan_core.cli import main
from glossscan_core.colorimetry.correction import load_correction
from glossscan_core.errors import (ColourCorrectionError, GlossScanError, RegistrationError, SessionError,
                                   TooFewPassesError)
from glossscan_core.normals import plan_reconstruction
from glossscan_core.session import check_session, load_session, write_session


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """A valid 32 px three-light session written by `glossscan synth` (three lamps, one reflector)."""
    folder = tmp_path_factory.mktemp("base") / "session"
    assert main(["synth", "--size", "32", "--out", str(folder)]) == 0
    return folder


@pytest.fixture
def session(base, tmp_path):
    """A fresh copy of the base session to damage."""
    folder = tmp_path / "s"
    shutil.copytree(base, folder)
    return folder


def edit(folder, change):
    doc = json.loads((folder / "session.json").read_text("utf-8"))
    change(doc)
    (folder / "session.json").write_text(json.dumps(doc), "utf-8")


def substitute(folder, old, new):
    """Replace the first ``old`` of session.json's text by ``new`` (for what json.dumps cannot write)."""
    text = (folder / "session.json").read_text("utf-8")
    assert old in text
    (folder / "session.json").write_text(text.replace(old, new, 1), "utf-8")


def png(path, h, w):
    path.write_bytes(imagecodecs.png_encode(np.full((h, w, 3), 30000, np.uint16)))


def first(change):
    return lambda d: change(d["passes"][0])


BIG = "1" + "0" * 400    # 10**400: an int json reads, too large for float()
# (name, how the session is damaged, field the message names, phrase)
CASES = [
    ("dpi 1e400", lambda f: substitute(f, '"dpi": 300.0', '"dpi": 1e400'), "dpi", "not finite"),
    ("dpi of 5000 digits", lambda f: substitute(f, '"dpi": 300.0', '"dpi": ' + "9" * 5000), "dpi", "30 digits"),
    ("dpi 10**400", lambda f: substitute(f, '"dpi": 300.0', f'"dpi": {BIG}'), "dpi", "30 digits"),
    ("dpi NaN", lambda f: substitute(f, '"dpi": 300.0', '"dpi": NaN'), "dpi", "not finite"),
    ("direction 1e400", lambda f: substitute(f, "0.0,\n          -0.707106781", "1e400,\n          -0.707106781"),
     r"passes\[0\]\.light\.direction\[0\]", "not finite"),
    ("direction 10**400", lambda f: substitute(f, "0.0,\n          -0.707106781", BIG + ",\n          -0.707106781"),
     r"passes\[0\]\.light\.direction\[0\]", "30 digits"),
    ("intensity 1e400", lambda f: substitute(f, '"intensity": 0.5', '"intensity": 1e400'),
     r"passes\[0\]\.light\.intensity", "not finite"),
    ("intensity 10**400", lambda f: substitute(f, '"intensity": 0.5', f'"intensity": {BIG}'),
     r"passes\[0\]\.light\.intensity", "30 digits"),
    ("saturation 1e400", lambda f: substitute(f, '"role": "diffuse",', '"role": "diffuse", "saturation": 1e400,'),
     r"passes\[0\]\.saturation", "not finite"),
    ("white_reflectance 1e400", lambda f: substitute(f, '"dpi": 300.0', '"dpi": 300.0, "white_reflectance": 1e400'),
     "white_reflectance", "not finite"),
    ("metadata 1000 arrays deep", lambda f: substitute(f, '"metadata": {', '"metadata": {"x": ' + "[" * 1000 + "]" * 1000 + ","),
     "metadata: arrays and objects nested 1002 deep", "at most 64"),
    ("metadata 1000 objects deep",
     lambda f: substitute(f, '"metadata": {', '"metadata": {"x": ' + '{"a": ' * 1000 + "1" + "}" * 1000 + ","),
     "metadata: arrays and objects nested 1002 deep", "at most 64"),
    ("metadata 100000 deep", lambda f: substitute(f, '"metadata": {', '"metadata": {"x": ' + "[" * 100000 + "]" * 100000 + ","),
     "metadata: arrays and objects nested 100002 deep", "at most 64"),
    ("file with a NUL byte", lambda f: edit(f, first(lambda p: p.update(file="pass\0.png"))),
     r"passes\[0\]\.file", "NUL byte"),
    ("file with a line break", lambda f: edit(f, first(lambda p: p.update(file="pass\n.png"))),
     r"passes\[0\]\.file", "control character"),
    ("file with a lone surrogate", lambda f: substitute(f, '"pass_01.png"', '"pass\\ud800.png"'),
     r"passes\[0\]\.file", "lone surrogate"),
    ("key with a lone surrogate", lambda f: substitute(f, '"metadata": {', '"metadata": {"\\udc00": 1,'),
     r"metadata: the key", "lone surrogate"),
    ("file in a symlink loop", lambda f: (os.symlink("loop.png", f / "loop.png"),
                                          edit(f, first(lambda p: p.update(file="loop.png")))),
     r"passes\[0\]\.file", "symbolic-link loop"),
    ("file name of 300 characters", lambda f: edit(f, first(lambda p: p.update(file="a" * 296 + ".png"))),
     r"passes\[0\]\.file", "at most 255"),
    ("path of 3000 folders", lambda f: edit(f, first(lambda p: p.update(file="a/" * 3000 + "x.png"))),
     r"passes\[0\]\.file", "at most 1024"),
    ("file that is a folder", lambda f: edit(f, first(lambda p: p.update(file="truth"))),
     r"passes\[0\]\.file", "is a folder, not an image file"),
    ("white that is the session folder", lambda f: edit(f, first(lambda p: p.update(white="."))),
     r"passes\[0\]\.white", "is a folder"),
    ("file that is a pipe", lambda f: (os.mkfifo(f / "fifo.png"), edit(f, first(lambda p: p.update(file="fifo.png")))),
     r"passes\[0\]\.file", "not a regular file"),
    ("dark with a NUL byte", lambda f: edit(f, lambda d: d.update(dark="d\0.png")), "dark", "NUL byte"),
    ("dpi 1e-300", lambda f: edit(f, lambda d: d.update(dpi=1e-300)), "dpi", r"\[10, 100000\]"),
    ("dpi 1e300", lambda f: edit(f, lambda d: d.update(dpi=1e300)), "dpi", r"\[10, 100000\]"),
    ("dpi 5", lambda f: edit(f, lambda d: d.update(dpi=5)), "dpi", r"\[10, 100000\]"),
    ("intensity 1e-300", lambda f: edit(f, first(lambda p: p["light"].update(intensity=1e-300))),
     r"passes\[0\]\.light\.intensity", r"\[0.001, 1000\]"),
    ("intensity 0", lambda f: edit(f, first(lambda p: p["light"].update(intensity=0))),
     r"passes\[0\]\.light\.intensity", r"\[0.001, 1000\]"),
    ("saturation 1e-9", lambda f: edit(f, first(lambda p: p.update(saturation=1e-9))),
     r"passes\[0\]\.saturation", r"\[0.01, 1e\+06\]"),
    ("white_reflectance 1.6", lambda f: edit(f, lambda d: d.update(white_reflectance=1.6)),
     "white_reflectance", r"\[0.01, 1.5\]"),
    ("white_reflectance 1e-300", lambda f: edit(f, lambda d: d.update(white_reflectance=1e-300)),
     "white_reflectance", r"\[0.01, 1.5\]"),
    ("passes of 1 × 1 px", lambda f: [png(f / p, 1, 1) for p in ("pass_01.png", "pass_02.png", "pass_03.png", "pass_04.png")],
     r"passes\[0\]\.file", "1 × 1 px.*at least 8 × 8"),
    ("passes of 32 × 7 px", lambda f: [png(f / p, 7, 32) for p in ("pass_01.png", "pass_02.png", "pass_03.png", "pass_04.png")],
     r"passes\[0\]\.file", "32 × 7 px.*at least 8 × 8"),
    ("colour_correction a text file", lambda f: ((f / "notes.txt").write_text("hello"),
                                                 edit(f, lambda d: d.update(colour_correction="notes.txt"))),
     "colour_correction", "not a readable JSON file.*glossscan characterise"),
    ("colour_correction a PNG", lambda f: edit(f, lambda d: d.update(colour_correction="pass_01.png")),
     "colour_correction", "is an image, not a colour-correction JSON.*glossscan characterise"),
    ("colour_correction other JSON", lambda f: ((f / "cc.json").write_text('{"format": "x"}'),
                                                edit(f, lambda d: d.update(colour_correction="cc.json"))),
     "colour_correction", "not a GlossScan colour correction.*glossscan characterise"),
    ("colour_correction a folder", lambda f: edit(f, lambda d: d.update(colour_correction="truth")),
     "colour_correction", "is a folder"),
    ("every role wrong", lambda f: edit(f, lambda d: [p.update(role="lamp") for p in d["passes"]] + [d.update(dpi="x", dpii=1)]),
     r"'dpii' was unexpected\); dpi: 'x' is not of type 'number'; passes\[0\]\.role", r"; … and 1 more"),
    ("session.json of 17 MiB", lambda f: edit(f, lambda d: d["metadata"].update(pad="x" * (17 << 20))),
     "larger than 16 MiB", "metadata"),
    ("session.json a folder", lambda f: ((f / "session.json").unlink(), (f / "session.json").mkdir()),
     "holds no session.json", "is a folder"),
]


def one_line(text):
    """No line break or other control character (a terminal shows it as one line)."""
    return not re.search("[\x00-\x1f\x7f-\x9f\u2028\u2029]", text)


@pytest.mark.parametrize("damage, field, phrase", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_hostile_session_is_refused_on_one_line(session, tmp_path, capsys, damage, field, phrase):
    damage(session)
    with pytest.raises(SessionError) as info:
        load_session(session)
    assert type(info.value) is SessionError
    message = str(info.value)
    assert one_line(message) and len(message) < 800, message
    assert re.search(f"{field}.*{phrase}", message), message

    assert main(["info", str(session)]) == 2
    out, err = capsys.readouterr()
    assert err.startswith("glossscan: error: ") and err.count("\n") == 1 and "listed above" in err
    assert "Traceback" not in out
    problems = [line for line in out.splitlines() if line.startswith("problem: ")]
    assert problems and problems == out.splitlines(), out      # nothing described for a broken session
    assert all(one_line(line) for line in problems)

    out_dir = tmp_path / "maps"
    assert main(["reconstruct", str(session), "--out", str(out_dir), "--quiet"]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1 and err.startswith("glossscan: error: ") and one_line(err[:-1])
    assert not out_dir.exists()


def test_corrections_that_are_not_corrections(session):
    for name, content in (("a.png", (session / "pass_01.png").read_bytes()), ("b.txt", b"hello\n"),
                          ("c.json", b'{"format": "glossscan-colour-correction", "version": 1, "method": "matrix", '
                                     b'"matrix": ' + b"[" * 5000 + b"]" * 5000 + b"}")):
        (session / name).write_bytes(content)
        with pytest.raises(ColourCorrectionError) as info:
            load_correction(session / name)
        assert one_line(str(info.value)) and "glossscan characterise" in str(info.value)


def test_accepted_extremes_load(session):
    """The ends of each stated range are accepted."""
    edit(session, lambda d: (d.update(dpi=100000, white_reflectance=1.5),
                             d["passes"][0]["light"].update(intensity=0.001), d["passes"][1].update(saturation=0.01),
                             d["passes"][2]["light"].update(intensity=1000), d["metadata"].update(big=10 ** 29)))
    s = load_session(session)
    assert s.dpi == 100000 and s.passes[0].light.intensity == 0.001 and s.passes[1].saturation == 0.01


def test_low_intensity_reconstructs(session, tmp_path, capsys):
    """The lowest accepted intensity (every pass 500× too bright for its exposure) still reconstructs."""
    edit(session, lambda d: [p["light"].update(intensity=0.001) for p in d["passes"]])
    assert main(["reconstruct", str(session), "--out", str(tmp_path / "maps"), "--quiet"]) == 0
    report = json.loads((tmp_path / "maps" / "report.json").read_text())
    assert report["method"] == "psn"


def test_info_survives_free_metadata(session, capsys):
    """``metadata`` is free data: a registration summary of the wrong type is not described, not a crash."""
    for value in (5, {"unregistered": [1]}, {"unregistered": {"a\nb": "why\n"}}):
        edit(session, lambda d: d["metadata"].update(registration=value))
        assert main(["info", str(session)]) == 0
        out, err = capsys.readouterr()
        assert "method auto: psn" in out and "problem" not in out and err == ""


def rotated(folder):
    from glossscan_core.synthetic import synthetic_sheet, write_synthetic_session
    write_synthetic_session(synthetic_sheet("print", (32, 32), 300.0, seed=0), folder, "rotate-and-rescan", 16,
                            seed=0, truth=False)
    return folder


def test_info_and_reconstruct_agree_on_a_rotated_session(tmp_path, capsys):
    """One lamp turned four times: four non-coplanar lights in the sheet frame, so photometric stereo —
    in info as in reconstruct (in the scanner frame the four lights are one)."""
    folder = rotated(tmp_path / "rot")
    plan = plan_reconstruction(load_session(folder))
    assert plan.method == "psn" and [p.file.name for p in plan.registration.computed] == \
        ["pass_02.png", "pass_03.png", "pass_04.png"]
    assert main(["info", str(folder)]) == 0
    out = capsys.readouterr().out
    assert "method auto: psn (4 diffuse passes" in out
    assert "pass_03.png: turned back by 180°, then registered on reading" in out
    assert main(["reconstruct", str(folder), "--out", str(tmp_path / "maps"), "--quiet",
                 "--no-joint-refinement"]) == 0
    assert json.loads((tmp_path / "maps" / "report.json").read_text())["method"] == plan.method


def test_info_and_reconstruct_agree_on_a_stale_registration_reference(session, tmp_path, capsys):
    """A stored registration to a pass that is not the reference: load_session accepts it (it names a
    pass), and info and reconstruct both refuse it, before any pixel is read."""
    entry = {"shift_row_px": 0.2, "shift_col_px": 0.1, "angle_deg": 0.0, "scale_row": 1.0, "scale_col": 1.0}
    edit(session, lambda d: (d["passes"][1].update(registration={"reference": "pass_03.png", **entry}),
                             d["passes"][2].update(registration={"reference": "pass_01.png", **entry})))
    scan = load_session(session)
    with pytest.raises(RegistrationError, match=r"passes\[1\] \(pass_02.png\).*to pass_03.png, but the reference "
                                                r"pass is pass_01.png"):
        plan_reconstruction(scan)
    assert main(["info", str(session)]) == 2
    out = capsys.readouterr().out
    assert out.startswith("problem: passes[1] (pass_02.png)") and out.count("\n") == 1
    assert main(["reconstruct", str(session), "--out", str(tmp_path / "maps"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "to pass_03.png, but the reference pass is pass_01.png" in err and err.count("\n") == 1
    edit(session, lambda d: d["passes"][1]["registration"].update(reference="pass_01.png"))
    assert main(["info", str(session)]) == 0
    out = capsys.readouterr().out
    assert "pass_02.png: warped by the registration stored in session.json" in out


def test_info_exit_status(session, capsys):
    assert main(["info", str(session)]) == 0
    assert "problem" not in capsys.readouterr().out
    edit(session, lambda d: [p.update(role="specular") for p in d["passes"]])   # no lamp pass: no method
    assert main(["info", str(session)]) == 2
    assert capsys.readouterr().out.startswith("problem: the session has no diffuse (lamp) pass")
    assert main(["info", str(session / "missing")]) == 2
    assert "does not exist" in capsys.readouterr().out


def test_write_session_refuses_what_load_session_would(session):
    for bad, phrase in (({"x": 10 ** 40}, r"metadata\.x: the number 10{29}… \(41 characters\) is not finite or has more than 30 digits"),
                        ({"x": "\ud800"}, "lone surrogate"),
                        ({"x": json.loads("[" * 100 + "]" * 100)}, "nested deeper than 64")):
        doc = json.loads((session / "session.json").read_text())
        doc["metadata"] = bad
        with pytest.raises(SessionError, match=phrase) as info:
            write_session(session, doc)
        assert one_line(str(info.value))


# --------------------------------------------------------------------------- fuzzing
HOSTILE = st.one_of(
    st.none(), st.booleans(),
    st.integers(-10 ** 40, 10 ** 40), st.sampled_from([10 ** 400, -(10 ** 35), 2 ** 63]),
    st.floats(allow_nan=False, allow_infinity=False),
    st.sampled_from(["1e400", "-1e400", "NaN", "Infinity"]).map(lambda t: ("RAW", t)),
    st.text(max_size=20), st.sampled_from(["pass\0.png", "\ud800", "a" * 300, "../x.png", "/etc/passwd", ".", "",
                                           "truth", "a/" * 600 + "b", "pass_01.png\n"]),
    st.sampled_from([[], {}, [0, 0, 1], [1e308, 1e308, 1e308], {"a": 1}]),
    st.integers(1, 200).map(lambda n: ("DEEP", n)),
)


def _places(doc, where=()):
    """Every (path, value) in a document."""
    yield where, doc
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _places(v, where + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield from _places(v, where + (i,))


def _render(value):
    """JSON text of a hostile value (raw number literals and deep nesting written as text)."""
    if isinstance(value, tuple) and value[0] == "RAW":
        return value[1]
    if isinstance(value, tuple) and value[0] == "DEEP":
        return "[" * value[1] + "]" * value[1]
    return json.dumps(value)


@settings(derandomize=True, max_examples=200, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(data=st.data())
def test_mutated_documents_load_or_fail_on_one_line(base, data):
    """Random values put at random places of a valid session.json (also new keys): load_session and
    plan_reconstruction either succeed or raise a GlossScanError with one line, never another exception;
    check_session's problems are one line each."""
    doc = json.loads((base / "session.json").read_text("utf-8"))
    places = list(_places(doc))
    marks = {}
    for n in range(data.draw(st.integers(1, 3))):
        where, _ = data.draw(st.sampled_from(places))
        value = data.draw(HOSTILE)
        mark = f"@@{n}@@"
        marks[json.dumps(mark)] = _render(value)
        if where == ():
            doc = mark
        else:
            parent = doc
            for part in where[:-1]:
                parent = parent[part]
            if isinstance(parent, dict) and data.draw(st.booleans()):
                parent[data.draw(st.sampled_from(["extra", "file", "white", "dpi", "saturation", "\x00"]))] = mark
            else:
                parent[where[-1]] = mark
        places = list(_places(doc))
    text = json.dumps(doc, ensure_ascii=False)
    for mark, raw in marks.items():
        text = text.replace(mark, raw)
    folder = base.parent / "fuzz"
    folder.mkdir(exist_ok=True)
    for name in ("pass_01.png", "pass_02.png", "pass_03.png", "pass_04.png"):
        if not (folder / name).exists():
            os.link(base / name, folder / name)
    (folder / "truth").mkdir(exist_ok=True)
    (folder / "session.json").write_text(text, "utf-8", errors="surrogatepass")
    try:
        plan_reconstruction(load_session(folder))
    except GlossScanError as exc:
        assert one_line(str(exc)) and len(str(exc)) < 1200, str(exc)
        assert isinstance(exc, (SessionError, TooFewPassesError, RegistrationError)) or type(exc).__name__ == "ImageError"
    assert all(one_line(m) for m in check_session(folder, decode=False))
