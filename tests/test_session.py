"""Tests of glossscan_core.session: the session.json format and calibrated pass reading."""

import json
import math
import os
from importlib import resources

import imagecodecs
import jsonschema
import numpy as np
import pytest
import tifffile

from glossscan_core.errors import (ImageError, ImageMismatchError, LightDirectionError,
                                   SessionError)
from glossscan_core.imageio import write_exr
from glossscan_core.session import (Light, Pass, Session, check_session, describe_session,
                                    load_session, open_pass)

H, W = 12, 10
C45 = math.sqrt(0.5)
LIGHTS = [(0.0, -C45, C45), (0.0, C45, C45), (C45, 0.0, C45), (0.0, -0.05, math.sqrt(1 - 0.0025))]


def sheet(h=H, w=W, seed=1):
    """Albedo (h, w, 3) in [0.2, 0.8] and unit normals (h, w, 3) of a bumpy sheet."""
    rng = np.random.default_rng(seed)
    albedo = rng.uniform(0.2, 0.8, (h, w, 3))
    y, x = np.mgrid[0:h, 0:w]
    n = np.stack([0.3 * np.sin(x / 2.0), 0.25 * np.cos(y / 3.0), np.ones((h, w))], axis=-1)
    return albedo, n / np.linalg.norm(n, axis=-1, keepdims=True)


def shade(albedo, normals, s):
    """ρ·max(0, n·s), the calibrated value of docs/conventions.md."""
    return albedo * np.clip(normals @ np.asarray(s), 0, None)[..., None]


def srgb_encode(v):
    v = np.asarray(v, np.float64)
    return np.where(v <= 0.0031308, 12.92 * v, 1.055 * v ** (1 / 2.4) - 0.055)


def save(path, linear, kind, srgb=False):
    """Write linear values in [0, 1] (or any float for EXR/float TIFF) as one file kind."""
    v = srgb_encode(linear) if srgb else np.asarray(linear, np.float64)
    if kind == "png8":
        path.write_bytes(imagecodecs.png_encode(np.rint(np.clip(v, 0, 1) * 255).astype(np.uint8)))
    elif kind == "png16":
        path.write_bytes(imagecodecs.png_encode(np.rint(np.clip(v, 0, 1) * 65535).astype(np.uint16)))
    elif kind == "tif16":
        tifffile.imwrite(path, np.rint(np.clip(v, 0, 1) * 65535).astype(np.uint16),
                         photometric="rgb" if v.ndim == 3 else "minisblack")
    elif kind == "tif32":
        tifffile.imwrite(path, v.astype(np.float32), photometric="rgb" if v.ndim == 3 else "minisblack")
    elif kind == "exr":
        write_exr(path, v.astype(np.float32))
    else:
        raise ValueError(kind)
    return path.name


def write_doc(root, passes, **top):
    doc = {"format": "glossscan-session", "version": 1, "dpi": 600, "passes": passes, **top}
    (root / "session.json").write_text(json.dumps(doc, indent=2, ensure_ascii=False), "utf-8")
    return doc


def pass_entry(file, s, role="diffuse", **kw):
    return {"file": file, "role": role, "light": {"direction": list(s)}, **kw}


@pytest.fixture
def good(tmp_path):
    """A valid session: three lamp passes and one specular pass, 16-bit PNG, no white."""
    albedo, normals = sheet()
    passes = []
    for i, s in enumerate(LIGHTS):
        name = save(tmp_path / f"pass_{i}.png", shade(albedo, normals, s), "png16")
        passes.append(pass_entry(name, s, role="specular" if i == 3 else "diffuse"))
    write_doc(tmp_path, passes)
    return tmp_path


def edit(root, change):
    """Apply ``change`` to the parsed session.json of ``root`` and write it back."""
    doc = json.loads((root / "session.json").read_text("utf-8"))
    change(doc)
    (root / "session.json").write_text(json.dumps(doc), "utf-8")


def full_read(session, p):
    return open_pass(session, p).read()


# --------------------------------------------------------------------------- loading
def test_schema_is_valid_and_packaged():
    text = (resources.files("glossscan_core") / "schemas" / "session-v1.schema.json").read_text("utf-8")
    jsonschema.Draft202012Validator.check_schema(json.loads(text))


def test_load_good_session(good):
    s = load_session(good)
    assert isinstance(s, Session) and s.root == good.resolve()
    assert (s.height, s.width, s.channels) == (H, W, 3)
    assert s.dpi == 600 and s.transfer == "linear" and s.white_reflectance == 1.0
    assert s.pixel_pitch_mm == pytest.approx(25.4 / 600)
    assert len(s.passes) == 4 and len(s.diffuse_passes) == 3 and len(s.specular_passes) == 1
    p = s.passes[1]
    assert isinstance(p, Pass) and p.index == 1 and p.file == good.resolve() / "pass_1.png"
    assert p.file.is_absolute() and p.white is None and p.dark is None
    assert p.rotation == 0 and p.saturation is None
    assert isinstance(p.light, Light) and p.light.intensity == 1.0 and p.light.name == ""
    assert p.light.direction.dtype == np.float64 and not p.light.direction.flags.writeable
    np.testing.assert_allclose(p.light.direction, LIGHTS[1])
    assert s.document["format"] == "glossscan-session"
    assert load_session(good / "session.json").passes == s.passes  # the file itself works too
    assert check_session(good) == []


def test_optional_fields(good):
    (good / "dark.png").write_bytes((good / "pass_0.png").read_bytes())
    (good / "sub").mkdir()
    (good / "sub" / "d1.png").write_bytes((good / "pass_0.png").read_bytes())

    def change(doc):
        doc.update(created="2026-12-12T12:00:00Z", device={"backend": "simulator", "x": [1]},
                   metadata={"anything": {"goes": True}}, transfer="srgb", white_reflectance=0.9,
                   dark="dark.png")
        doc["passes"][0].update(rotation=90, saturation=0.98, dark="sub/../sub/d1.png",
                                light={"direction": [0, -0.7072, 0.7072], "name": "lamp 45°",
                                       "intensity": 2.5})
    edit(good, change)
    s = load_session(good)
    p0, p1 = s.passes[:2]
    assert s.transfer == "srgb" and s.white_reflectance == 0.9
    assert p0.rotation == 90 and p0.saturation == 0.98 and p0.dark == good.resolve() / "sub" / "d1.png"
    assert p1.dark == good.resolve() / "dark.png"  # the session-level dark
    assert p0.light.name == "lamp 45°" and p0.light.intensity == 2.5
    assert np.linalg.norm(p0.light.direction) == pytest.approx(1, abs=1e-15)  # normalised
    assert p0.light == Light(p0.light.direction.copy(), 2.5, "lamp 45°")
    assert len({p0.light, Light(p0.light.direction.copy(), 2.5, "lamp 45°")}) == 1


def test_describe(good):
    edit(good, lambda d: d["passes"][0]["light"].update(name="lamp 45°"))
    text = describe_session(load_session(good))
    assert "600 dpi" in text and "0.0423 mm per pixel" in text
    assert f"{W * 25.4 / 600:.1f} × {H * 25.4 / 600:.1f} mm" in text
    assert "4 pass(es): 3 diffuse, 1 specular" in text
    line = next(x for x in text.splitlines() if "pass_0.png" in x)
    assert "'lamp 45°'" in line and "elevation 45.0°" in line and "azimuth 270.0°" in line
    assert "azimuth 90.0°" in text and "azimuth 0.0°" in text and "white -" in text


# --------------------------------------------------------------------------- errors
def test_missing_folder(tmp_path):
    with pytest.raises(SessionError, match="does not exist"):
        load_session(tmp_path / "nothing")


def test_missing_session_json(tmp_path):
    with pytest.raises(SessionError, match="holds no session.json"):
        load_session(tmp_path)


def test_invalid_json(tmp_path):
    (tmp_path / "session.json").write_text('{\n  "format": "glossscan-session",\n  "version" 1\n}')
    with pytest.raises(SessionError, match="not valid JSON: Expecting ':' delimiter at line 3, column 13"):
        load_session(tmp_path)


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "1e999"])
def test_non_finite_json_number(good, literal):
    text = (good / "session.json").read_text().replace('"dpi": 600', f'"dpi": {literal}')
    (good / "session.json").write_text(text)
    with pytest.raises(SessionError, match=f"dpi: the number {literal} is not finite"):
        load_session(good)


def test_top_level_not_object(tmp_path):
    (tmp_path / "session.json").write_text("[1, 2]")
    with pytest.raises(SessionError, match="must be a JSON object"):
        load_session(tmp_path)


def test_wrong_format(good):
    edit(good, lambda d: d.update(format="something-else"))
    with pytest.raises(SessionError, match="expected 'glossscan-session'"):
        load_session(good)


def test_unsupported_version(good):
    edit(good, lambda d: d.update(version=2))
    with pytest.raises(SessionError, match=r"version 2 is not supported.*reads version\(s\) 1"):
        load_session(good)


@pytest.mark.parametrize("change,phrase", [
    (lambda d: d["passes"][2]["light"].update(direction=[0, 1]), r"passes\[2\]\.light\.direction: .* too short"),
    (lambda d: d.update(dpii=600), r"\(top level\): Additional properties .*'dpii' was unexpected"),
    (lambda d: d["passes"][1].update(role="ambient"), r"passes\[1\]\.role: 'ambient' is not one of"),
    (lambda d: d["passes"][0].update(rotation=45), r"passes\[0\]\.rotation: 45 is not one of"),
    (lambda d: d["passes"][0]["light"].update(colour="red"), r"passes\[0\]\.light: Additional"),
    (lambda d: d.update(dpi=0), r"dpi: 0 is less than the minimum of 10 \(give a value in \[10, 100000\]\)"),
    (lambda d: d.update(dpi=1e300), r"dpi: 1e\+300 is greater than the maximum of 100000"),
    (lambda d: d.update(white_reflectance=1.6), r"white_reflectance: 1.6 is greater than .*\[0.01, 1.5\]"),
    (lambda d: d.update(white_reflectance=1e-300), r"white_reflectance: 1e-300 is less than"),
    (lambda d: d["passes"][0]["light"].update(intensity=1e-300), r"passes\[0\]\.light\.intensity: 1e-300 is less"),
    (lambda d: d["passes"][0].update(saturation=1e-9), r"passes\[0\]\.saturation: 1e-09 is less than the minimum"),
    (lambda d: d.update(transfer="gamma"), r"transfer: 'gamma' is not one of"),
    (lambda d: d.update(passes=[]), r"passes: \[\] should be non-empty"),
    (lambda d: d.pop("dpi"), r"'dpi' is a required property"),
    (lambda d: d["passes"][1].update(registration={**REGISTRATION, "scale_row": 1.5}),
     r"passes\[1\]\.registration\.scale_row: 1.5 is greater than the maximum of 1.1"),
    (lambda d: d["passes"][1].update(registration={"reference": "pass_0.png"}),
     r"passes\[1\]\.registration: 'shift_row_px' is a required property"),
])
def test_schema_violations(good, change, phrase):
    edit(good, change)
    with pytest.raises(SessionError, match=phrase):
        load_session(good)


def test_bad_created_time(good):
    edit(good, lambda d: d.update(created="yesterday"))
    with pytest.raises(SessionError, match="'yesterday' is not an ISO 8601 time"):
        load_session(good)


def test_light_not_unit(good):
    edit(good, lambda d: d["passes"][1]["light"].update(direction=[0, 0.77, 0.77]))
    with pytest.raises(LightDirectionError, match=r"passes\[1\]\.light\.direction .* has length 1\.08894"):
        load_session(good)


def test_light_below_sheet(good):
    edit(good, lambda d: d["passes"][0]["light"].update(direction=[0, -C45, -C45]))
    with pytest.raises(LightDirectionError, match=r"passes\[0\].*z = -0.7071 <= 0: the light is at or below"):
        load_session(good)


def test_missing_image(good):
    os.remove(good / "pass_1.png")
    with pytest.raises(ImageError, match=r"passes\[1\]\.file: .*pass_1.png: image file not found"):
        load_session(good)


def test_missing_white(good):
    edit(good, lambda d: d["passes"][0].update(white="white_0.png"))
    with pytest.raises(ImageError, match=r"passes\[0\]\.white: .*white_0.png: image file not found"):
        load_session(good)


def test_corrupt_image(good):
    (good / "pass_2.png").write_bytes(b"garbage" * 10)
    with pytest.raises(ImageError, match=r"passes\[2\]\.file: .*pass_2.png: not a PNG file .* corrupt"):
        load_session(good)


def test_size_mismatch(good):
    save(good / "pass_2.png", np.zeros((H, W + 1, 3)), "png16")
    with pytest.raises(ImageMismatchError,
                       match=rf"pass_2.png is {W + 1} × {H} px .* pass_0.png is {W} × {H} px"):
        load_session(good)


def test_channel_mismatch(good):
    save(good / "white.png", np.ones((H, W)), "png16")
    edit(good, lambda d: d["passes"][3].update(white="white.png"))
    with pytest.raises(ImageMismatchError, match=r"passes\[3\]\.white white.png has 1 channel\(s\) but .*pass_0.png has 3"):
        load_session(good)


def test_non_finite_pixels(tmp_path):
    v = np.full((H, W, 3), 0.5, np.float32)
    v[3, 4, 0] = np.nan
    v[5, 5] = -np.inf
    save(tmp_path / "p.exr", v, "exr")
    write_doc(tmp_path, [pass_entry("p.exr", LIGHTS[0])])
    s = load_session(tmp_path)  # headers only: loads
    with pytest.raises(ImageError, match=r"passes\[0\]\.file: .*p.exr: 2 of 120 pixels hold non-finite"):
        open_pass(s, s.passes[0])
    assert any("2 of 120 pixels" in m for m in check_session(tmp_path))
    assert check_session(tmp_path, decode=False) == []


@pytest.mark.parametrize("path,phrase", [("../outside.png", "leads outside the session folder"),
                                         ("/etc/passwd.png", "is an absolute path"),
                                         ("C:/scans/a.png", "is an absolute path"),
                                         ("link.png", "leads outside the session folder")])
def test_path_leaving_folder(good, tmp_path_factory, path, phrase):
    elsewhere = tmp_path_factory.mktemp("elsewhere")
    (elsewhere / "x.png").write_bytes((good / "pass_0.png").read_bytes())
    (good / "link.png").symlink_to(elsewhere / "x.png")
    edit(good, lambda d: d["passes"][1].update(file=path))
    with pytest.raises(SessionError, match=rf"passes\[1\]\.file: '{path}' {phrase}"):
        load_session(good)


def test_symlink_inside_folder_is_fine(good):
    (good / "alias.png").symlink_to(good / "pass_1.png")
    edit(good, lambda d: d["passes"][1].update(file="alias.png"))
    assert load_session(good).passes[1].file == (good / "pass_1.png").resolve()


REGISTRATION = {"reference": "pass_0.png", "shift_row_px": 0.4, "shift_col_px": -0.2, "angle_deg": 0.01,
                "scale_row": 1.004, "scale_col": 1.0, "feature_correlation": 0.97, "reliable": True}


def test_stored_registration_loads_and_must_name_a_pass(good):
    edit(good, lambda d: d["passes"][1].update(registration=REGISTRATION))
    assert load_session(good).passes[1].registration == REGISTRATION
    edit(good, lambda d: d["passes"][1]["registration"].update(reference="white.png"))
    with pytest.raises(SessionError, match=r"passes\[1\]\.registration\.reference 'white.png' is not the file of a pass"):
        load_session(good)


def test_saturation_above_one_for_integer_file(good):
    edit(good, lambda d: d["passes"][0].update(saturation=1.5))
    with pytest.raises(SessionError, match=r"passes\[0\]\.saturation 1.5 is above 1.*fraction of full scale"):
        load_session(good)


def test_check_session_lists_every_problem(good):
    os.remove(good / "pass_1.png")

    def change(doc):
        doc["passes"][0]["light"]["direction"] = [0, 0, 2]
        doc["passes"][2]["white"] = "../w.png"
        doc["created"] = "soon"
    edit(good, change)
    problems = check_session(good)
    assert len(problems) == 4
    for phrase in ("ISO 8601", "has length 2", "leads outside", "pass_1.png: image file not found"):
        assert any(phrase in m for m in problems), phrase
    assert check_session(good / "nothing") and "does not exist" in check_session(good / "nothing")[0]


# --------------------------------------------------------------------------- pixel values
@pytest.mark.parametrize("kind,tol", [("png8", 0.5 / 255), ("png16", 0.5 / 65535),
                                      ("tif16", 0.5 / 65535), ("exr", 1e-7), ("tif32", 1e-7)])
def test_round_trip_per_format(tmp_path, kind, tol):
    albedo, normals = sheet()
    ext = {"png8": "png", "png16": "png", "tif16": "tif", "exr": "exr", "tif32": "tiff"}[kind]
    passes = [pass_entry(save(tmp_path / f"p{i}.{ext}", shade(albedo, normals, s), kind), s)
              for i, s in enumerate(LIGHTS[:3])]
    write_doc(tmp_path, passes)
    session = load_session(tmp_path)
    for p, s in zip(session.passes, LIGHTS):
        values, clipped = full_read(session, p)
        assert values.dtype == np.float32 and values.shape == (H, W, 3)
        assert clipped.dtype == bool and clipped.shape == (H, W) and not clipped.any()
        np.testing.assert_allclose(values, shade(albedo, normals, s), rtol=0, atol=tol + 1e-7)


def test_intensity_and_dark_without_white(tmp_path):
    albedo, normals = sheet()
    expect = shade(albedo, normals, LIGHTS[0])
    dark = np.random.default_rng(3).uniform(0.0, 0.05, (H, W, 3))
    save(tmp_path / "p.exr", 2.0 * expect + dark, "exr")
    save(tmp_path / "d.exr", dark, "exr")
    write_doc(tmp_path, [{"file": "p.exr", "role": "diffuse", "dark": "d.exr",
                          "light": {"direction": list(LIGHTS[0]), "intensity": 2.0}}])
    session = load_session(tmp_path)
    values, clipped = full_read(session, session.passes[0])
    np.testing.assert_allclose(values, expect, atol=2e-7)
    assert not clipped.any()


@pytest.mark.parametrize("kind,tol", [("exr", 2e-6), ("tif16", 2e-4)])
def test_white_and_dark_calibration(tmp_path, kind, tol):
    """A vignetting gain and an offset are removed; a flat white reads ρ_w·s_z."""
    albedo, normals = sheet()
    rho_w = 0.9
    y, x = np.mgrid[0:H, 0:W]
    gain = (0.6 + 0.02 * x + 0.01 * y)[..., None] * np.array([1.0, 0.95, 0.9])
    dark = np.full((H, W, 3), 0.03)
    ext = "exr" if kind == "exr" else "tif"
    passes = []
    for i, s in enumerate(LIGHTS[:2]):
        sz = s[2]
        raw = dark + gain * shade(albedo, normals, s) / (rho_w * sz)
        white = dark + gain
        passes.append(pass_entry(save(tmp_path / f"p{i}.{ext}", raw, kind), s,
                                 white=save(tmp_path / f"w{i}.{ext}", white, kind),
                                 light={"direction": list(s), "intensity": 7.0}))  # ignored with a white
    save(tmp_path / f"dark.{ext}", dark, kind)
    write_doc(tmp_path, passes, dark=f"dark.{ext}", white_reflectance=rho_w)
    session = load_session(tmp_path)
    for p, s in zip(session.passes, LIGHTS):
        values, clipped = full_read(session, p)
        assert not clipped.any()
        np.testing.assert_allclose(values, shade(albedo, normals, s), atol=tol)
    # The white reference itself, read as a pass, is a flat white: ρ_w·s_z everywhere.
    edit(tmp_path, lambda d: d["passes"][0].update(file=f"w0.{ext}"))
    session = load_session(tmp_path)
    values, _ = full_read(session, session.passes[0])
    np.testing.assert_allclose(values, rho_w * LIGHTS[0][2], atol=tol)


def test_clip_flags_integer(tmp_path):
    codes = np.full((H, W, 3), 200, np.uint8)
    codes[1, 2, 0] = 255
    codes[4, 4] = 255
    codes[7, 1, 2] = 240  # clipped only with saturation 0.9 (code >= 230)
    codes[8, 8, 1] = 229
    (tmp_path / "p.png").write_bytes(imagecodecs.png_encode(codes))
    white = np.full((H, W, 3), 250, np.uint8)
    white[0, 0, 1] = 255  # white clipped
    (tmp_path / "w.png").write_bytes(imagecodecs.png_encode(white))
    write_doc(tmp_path, [pass_entry("p.png", LIGHTS[0]),
                         pass_entry("p.png", LIGHTS[0], saturation=0.9),
                         pass_entry("p.png", LIGHTS[0], white="w.png")])
    session = load_session(tmp_path)
    _, c0 = full_read(session, session.passes[0])
    assert c0.sum() == 2 and c0[1, 2] and c0[4, 4]
    _, c1 = full_read(session, session.passes[1])
    assert c1.sum() == 3 and c1[7, 1] and not c1[8, 8]
    v2, c2 = full_read(session, session.passes[2])
    assert c2.sum() == 3 and c2[0, 0]
    np.testing.assert_allclose(v2[5, 5], 200 / 250 * LIGHTS[0][2], rtol=1e-6)


def test_clip_flags_float_and_bad_white(tmp_path):
    raw = np.full((H, W, 3), 0.5, np.float32)
    raw[2, 3, 1] = 5.0
    white = np.full((H, W, 3), 0.8, np.float32)
    white[6, 6, 2] = 0.01  # not brighter than the dark frame
    white[7, 7] = 0.02
    save(tmp_path / "p.exr", raw, "exr")
    save(tmp_path / "w.exr", white, "exr")
    save(tmp_path / "d.exr", np.full((H, W, 3), 0.02), "exr")
    write_doc(tmp_path, [pass_entry("p.exr", LIGHTS[0]),  # float, no saturation: nothing clipped
                         pass_entry("p.exr", LIGHTS[0], saturation=4.0),
                         pass_entry("p.exr", LIGHTS[0], white="w.exr", dark="d.exr")])
    session = load_session(tmp_path)
    v0, c0 = full_read(session, session.passes[0])
    assert not c0.any() and v0[2, 3, 1] == 5.0
    _, c1 = full_read(session, session.passes[1])
    assert c1.sum() == 1 and c1[2, 3]
    v2, c2 = full_read(session, session.passes[2])
    assert c2.sum() == 2 and c2[6, 6] and c2[7, 7]
    assert np.isfinite(v2).all() and (v2[7, 7] == 0).all()


@pytest.mark.parametrize("kind", ["png16", "exr"])
def test_tile_reads_concatenate(tmp_path, kind):
    albedo, normals = sheet(h=37, w=9)
    v = shade(albedo, normals, LIGHTS[0])
    v[5, 3] = 1.0 if kind == "png16" else v[5, 3]
    name = save(tmp_path / f"p.{'png' if kind == 'png16' else 'exr'}", v, kind)
    save(tmp_path / "w.exr", np.full(v.shape, 0.9), "exr")
    write_doc(tmp_path, [pass_entry(name, LIGHTS[0]), pass_entry(name, LIGHTS[0], white="w.exr")])
    session = load_session(tmp_path)
    for p in session.passes:
        reader = open_pass(session, p)
        assert reader.shape == (37, 9, 3)
        full_v, full_c = reader.read()
        bands = [reader.read(slice(a, min(a + 8, 37))) for a in range(0, 37, 8)]
        np.testing.assert_array_equal(np.concatenate([b[0] for b in bands]), full_v)
        np.testing.assert_array_equal(np.concatenate([b[1] for b in bands]), full_c)
        assert full_c.sum() == (1 if kind == "png16" else 0)  # the top code clips
        assert reader.read(slice(30, 100))[0].shape == (7, 9, 3)
        with pytest.raises(TypeError):
            reader.read(3)


@pytest.mark.parametrize("kind,tol", [("png8", 2.6 / 255), ("png16", 2.6 / 65535)])
def test_srgb_transfer(tmp_path, kind, tol):
    albedo, normals = sheet()
    expect = shade(albedo, normals, LIGHTS[2])
    save(tmp_path / "p.png", expect, kind, srgb=True)
    write_doc(tmp_path, [pass_entry("p.png", LIGHTS[2])], transfer="srgb")
    session = load_session(tmp_path)
    values, _ = full_read(session, session.passes[0])
    np.testing.assert_allclose(values, expect, atol=tol)
    edit(tmp_path, lambda d: d.update(transfer="linear"))  # the same file read as linear is off
    linear, _ = full_read(load_session(tmp_path), session.passes[0])
    assert np.abs(linear - expect).max() > 0.1


def test_srgb_matches_colour_science():
    import colour
    from glossscan_core.session import _lut
    for max_code in (255, 65535):
        codes = np.arange(max_code + 1) / max_code
        np.testing.assert_allclose(_lut(max_code, "srgb"), colour.models.eotf_sRGB(codes), atol=1e-7)


def test_open_pass_detects_changed_file(good):
    session = load_session(good)
    save(good / "pass_0.png", np.zeros((H + 1, W, 3)), "png16")
    with pytest.raises(ImageMismatchError, match="changed since loading"):
        open_pass(session, session.passes[0])


def test_check_session_lists_schema_errors_separately(good):
    edit(good, lambda d: (d.update(dpii=3, transfer="x"), d["passes"][1].pop("role")))
    problems = check_session(good)
    assert len(problems) == 3 and all("session.json: " in m for m in problems)
    with pytest.raises(SessionError, match="does not match the session schema.*'dpii'.*'role'.*transfer"):
        load_session(good)


def test_large_reads_are_banded_internally(tmp_path, monkeypatch):
    import glossscan_core.session as session_module
    albedo, normals = sheet(h=23, w=9)
    v = shade(albedo, normals, LIGHTS[1])
    v[4, 4] = 1.0
    save(tmp_path / "p.png", v, "png16")
    save(tmp_path / "w.png", np.full(v.shape, 0.8), "png16")
    write_doc(tmp_path, [pass_entry("p.png", LIGHTS[1], white="w.png")])
    session = load_session(tmp_path)
    reader = open_pass(session, session.passes[0])
    whole = reader.read()
    monkeypatch.setattr(session_module, "_BAND_PIXELS", 20)  # bands of 2 rows
    for rows in (slice(None), slice(3, 20), slice(None, None, 3)):
        got = reader.read(rows)
        np.testing.assert_array_equal(got[0], whole[0][rows])
        np.testing.assert_array_equal(got[1], whole[1][rows])
    assert reader.read()[1].sum() == 1


# --------------------------------------------------------------------------- writing
def test_write_session_writes_what_load_session_reads(good):
    from glossscan_core.session import session_document, write_session
    doc = session_document(600, device={"backend": "test"}, passes=[pass_entry(f"pass_{i}.png", s) for i, s in
                                                                    enumerate(LIGHTS[:3])],
                           metadata={"note": "lamp 45°", "shape": (H, W)})
    assert list(doc)[:3] == ["format", "version", "dpi"] and list(doc)[3:] == ["device", "passes", "metadata"]
    path = write_session(good, doc)
    assert path == good / "session.json"
    # the layout every writer used: 2-space indent, ASCII escapes, one trailing newline
    assert path.read_text("utf-8") == json.dumps(doc, indent=2) + "\n"
    s = load_session(good)
    assert len(s.passes) == 3 and s.document["metadata"] == {"note": "lamp 45°", "shape": [H, W]}
    assert not [p.name for p in good.iterdir() if p.name.startswith(".")]   # no temporary file left


def test_write_session_is_atomic(good, monkeypatch):
    """A write that fails half way leaves the old session.json whole, and no temporary file."""
    from glossscan_core.session import session_document, write_session
    before = (good / "session.json").read_bytes()

    def fail(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError, match="disk full"):
        write_session(good, session_document(300, passes=[pass_entry("pass_0.png", LIGHTS[0])]))
    assert (good / "session.json").read_bytes() == before
    assert not [p.name for p in good.iterdir() if p.name.startswith(".")]


@pytest.mark.parametrize("change, message", [
    (lambda d: d["passes"][0].update(role="lamp"), r"passes\[0\]\.role: 'lamp' is not one of"),
    (lambda d: d["passes"][1].pop("light"), r"passes\[1\]: 'light' is a required property"),
    (lambda d: d.update(dpi=0), r"dpi: 0 is less than the minimum of 10"),
    (lambda d: d.update(dpii=300), r"Additional properties are not allowed \('dpii'"),
    (lambda d: d.update(version=2), r"version: 1 was expected"),
    (lambda d: d.update(passes=[]), r"passes: \[\] should be non-empty"),
    (lambda d: d["passes"][0]["light"].update(direction=[0, 0, 2]), r"passes\[0\]\.light\.direction .*has length 2"),
    (lambda d: d["passes"][0]["light"].update(direction=[0, 1, 0]), r"light is at or below the sheet"),
    (lambda d: d["passes"][0].update(file="../outside.png"), r"passes\[0\]\.file: '\.\./outside\.png' leads outside"),
    (lambda d: d["passes"][0].update(white="/abs/w.png"), r"passes\[0\]\.white: '/abs/w\.png' is an absolute path"),
    (lambda d: d.update(created="yesterday"), r"created: 'yesterday' is not an ISO 8601 time"),
    (lambda d: d["passes"][0].update(rotation=90, rotation_deg=180), r"rotation 90 and rotation_deg 180 disagree"),
    (lambda d: d.update(metadata={"seed": float("nan")}), r"metadata\.seed: nan is not a finite number"),
    (lambda d: d.update(metadata={"mean": np.float32(0.5)}), r"metadata\.mean: float32 0\.5 is not a JSON value"),
])
def test_write_session_refuses_an_invalid_document(good, change, message):
    from glossscan_core.session import session_document, write_session
    before = (good / "session.json").read_bytes()
    doc = session_document(600, passes=[pass_entry(f"pass_{i}.png", s) for i, s in enumerate(LIGHTS[:3])])
    change(doc)
    with pytest.raises(SessionError, match=message) as info:
        write_session(good, doc)
    assert "session.json not written" in str(info.value)
    assert (good / "session.json").read_bytes() == before      # nothing written
    assert not [p.name for p in good.iterdir() if p.name.startswith(".")]


def test_write_session_lists_every_problem_and_needs_the_folder(tmp_path):
    from glossscan_core.session import session_document, write_session
    doc = session_document(-1, passes=[{"file": "a.png", "role": "lamp", "light": {"direction": [0, 0, 1]}}])
    with pytest.raises(SessionError, match=r"(?s)dpi: -1 .*passes\[0\]\.role") as info:
        write_session(tmp_path, doc)
    assert "fix these fields" in str(info.value)
    with pytest.raises(SessionError, match="does not exist"):
        write_session(tmp_path / "missing", session_document(300, passes=[pass_entry("a.png", LIGHTS[0])]))
    with pytest.raises(SessionError, match="must be a dict"):
        write_session(tmp_path, [1, 2])
    assert list(tmp_path.iterdir()) == []
