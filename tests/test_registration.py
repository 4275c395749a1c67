"""Rotate-and-rescan: exact turn-back, sub-pixel affine registration across lights, and the pipeline."""
import json

import numpy as np
import pytest

from glossscan_core import registration as reg
from glossscan_core.cycles_sheets import make_sheet
from glossscan_core.cycles_sheets import on_platen as on_platen_cycles
from glossscan_core.errors import RegistrationError
from glossscan_core.geometry import angular_error_deg, direction_from_angles
from glossscan_core.imageio import read_exr
from glossscan_core.reconstruct import reconstruct
from glossscan_core.reflectance import render
from glossscan_core.session import load_session
from glossscan_core.synthetic import on_platen, place, sheet_mask, synthetic_sheet, write_rotated_session, write_synthetic_session


@pytest.fixture(scope="module")
def platen_sheet():
    return on_platen(synthetic_sheet("bumps", (96, 96), 300, sigma=0.15, k=0.3, seed=3), 10)


def test_unrotate_is_exact_and_lights_turn_with_the_sheet():
    image = np.arange(2 * 3 * 2, dtype=np.float32).reshape(2, 3, 2)
    for r in (0, 90, 180, 270):
        scanned = np.rot90(image, r // 90, axes=(0, 1))      # the sheet turned counter-clockwise by r
        assert np.array_equal(reg.unrotate(scanned, r), image)
    lamp = direction_from_angles(45, -90)                      # on the −y side of the scanner
    # turned by 90° counter-clockwise, the scanner's −y side is the sheet's −x side
    np.testing.assert_allclose(reg.rotate_direction(lamp, -90), direction_from_angles(45, 180), atol=1e-12)
    with pytest.raises(RegistrationError, match="multiple of 90"):
        reg.unrotate(image, 45)


@pytest.mark.parametrize("azimuth", [-90, 0, 90, 180])
def test_subpixel_shift_and_half_percent_scale_across_lights(platen_sheet, azimuth):
    """A known shift (1.37, −2.61) px and a 0.5 % scale error along the scan, under another light."""
    truth = reg.Affine(1.37, -2.61, 0.0, 1.005, 1.0)
    ref = render(platen_sheet.albedo, platen_sheet.normal, direction_from_angles(45, -90), platen_sheet.sigma,
                 platen_sheet.k)
    moving = place(render(platen_sheet.albedo, platen_sheet.normal, direction_from_angles(45, azimuth),
                               platen_sheet.sigma, platen_sheet.k), truth)
    result = reg.register(ref, moving)
    h, w = ref.shape[:2]
    centre = (np.array([h, w]) - 1) / 2
    points = np.stack(np.mgrid[10:h - 10, 10:w - 10], -1).reshape(-1, 2)
    error = np.linalg.norm(result.affine.apply(points, centre) - truth.apply(points, centre), axis=1)
    # measured max displacement error over the sheet: 0.010 px (same light), 0.064–0.097 px (other lights)
    assert error.max() < 0.2
    assert abs(result.affine.scale_row - 1.005) < 0.0015    # measured within 0.0009
    assert result.rms_residual <= result.rms_residual_start
    assert result.residual_shift_px < 0.1                   # measured 0.012–0.039 px


def test_blank_image_cannot_be_registered():
    blank = np.full((32, 32, 3), 0.4, np.float32)
    with pytest.raises(RegistrationError, match="no edges"):
        reg.register(blank, blank)


@pytest.fixture(scope="module")
def rotated_session(tmp_path_factory, platen_sheet):
    folder = tmp_path_factory.mktemp("rotated") / "session"
    write_synthetic_session(platen_sheet, folder, "rotate-and-rescan", 8, seed=2)
    return folder


def test_rotated_session_loads_with_scanner_and_sheet_frame_lights(rotated_session):
    session = load_session(rotated_session)
    lamps = session.diffuse_passes
    assert [p.rotation_deg for p in lamps] == [0, 90, 180, 270]
    for p in lamps:  # the same lamp in the scanner frame, four lights in the sheet frame
        np.testing.assert_allclose(p.light.direction, direction_from_angles(45, -90), atol=1e-8)
    np.testing.assert_allclose([p.sheet_direction for p in lamps],
                               [direction_from_angles(45, a) for a in (-90, 180, 90, 0)], atol=1e-8)


def test_rotate_and_rescan_reconstructs_as_n_light_photometric_stereo(rotated_session, platen_sheet, tmp_path):
    out = tmp_path / "maps"
    report = reconstruct(rotated_session, out)
    assert report["method"] == "psn"
    assert set(report["registration"]) == {"pass_02.png", "pass_03.png", "pass_04.png"}
    truth = json.loads((rotated_session / "session.json").read_text())["metadata"]["placements"]
    for name, rot in (("pass_02.png", "90"), ("pass_03.png", "180"), ("pass_04.png", "270")):
        entry = report["registration"][name]
        assert entry["rotation_deg"] == int(rot) and entry["residual_shift_px"] < 0.1
        for key in ("scale_row", "scale_col"):
            assert abs(entry[key] - truth[rot][key]) < 0.0015
    normal = read_exr(out / "n_xyz.exr")[0]
    err = angular_error_deg(normal, platen_sheet.normal)[sheet_mask(normal.shape[:2], 12)]
    # measured 8 bit, σ 0.15: mean 0.20°, max 2.6° (with joint refinement); scales within 0.0008
    assert err.mean() < 0.6 and err.max() < 6.0


def test_non_square_sheet_turned_by_90_degrees(tmp_path):
    """Passes turned by 90°/270° of a non-square sheet have width and height swapped in their files."""
    sheet = on_platen(synthetic_sheet("bump", (64, 96), 300, sigma=0.2, k=0.2, seed=1), 8)
    folder = write_rotated_session(sheet, tmp_path / "session", bit_depth=16, seed=4)
    session = load_session(folder)
    assert (session.height, session.width) == (80, 112)
    report = reconstruct(folder, tmp_path / "maps", joint_refinement=False)
    normal = read_exr(tmp_path / "maps" / "n_xyz.exr")[0]
    assert normal.shape == (80, 112, 3) and len(report["registration"]) == 3
    err = angular_error_deg(normal, sheet.normal)[sheet_mask(normal.shape[:2], 10)]
    assert err.mean() < 3.5          # measured 2.26° without joint refinement (0.16° with it)


def test_sheet_interior_on_the_lid_and_none_when_the_sheet_fills_the_scan(platen_sheet):
    """The sheet's pixels INTERIOR_ERODE_PX inside its outline on the darker lid; no lid, no interior."""
    image = render(platen_sheet.albedo, platen_sheet.normal, direction_from_angles(45, -90), platen_sheet.sigma,
                   platen_sheet.k)
    inside = reg.sheet_interior(image)
    m = 10 + reg.INTERIOR_ERODE_PX
    expected = sheet_mask(image.shape[:2], m)
    # the outline is blurred (0.7 px): the eroded mask lies within a pixel of the true one
    assert inside[sheet_mask(image.shape[:2], m + 1)].all() and not inside[~sheet_mask(image.shape[:2], m - 1)].any()
    assert abs(int(inside.sum()) - int(expected.sum())) < 4 * expected.shape[0]
    filling = synthetic_sheet("bumps", (64, 64), 300, sigma=0.15, k=0.3, seed=3)
    assert reg.sheet_interior(render(filling.albedo, filling.normal, direction_from_angles(45, -90))) is None


def _cycles():
    import bpy  # noqa: F401  (make setup installs it: a missing bpy is a failure, not a skip)
    import cycles_scanner
    return cycles_scanner


def _corner_errors(session_dir, registrations):
    """Largest corner displacement error (px) of each turned pass's registration, against the
    simulator's placement (metadata.simulated_shift_px: the content's (col, row) shift)."""
    doc = json.loads((session_dir / "session.json").read_text())
    shifts = doc["metadata"]["simulated_shift_px"]
    session = load_session(session_dir)
    h, w = session.height, session.width
    centre = (np.array([h, w]) - 1) / 2
    corners = np.array([[0, 0], [0, w - 1], [h - 1, 0], [h - 1, w - 1]], float)
    out = {}
    for name, affine in registrations.items():
        col, row = shifts.get(name, (0.0, 0.0))
        truth = reg.Affine(row, col)
        out[name] = float(np.linalg.norm(affine.apply(corners, centre) - truth.apply(corners, centre), axis=1).max())
    return out


def _turned_views(session_dir):
    from glossscan_core.session import open_pass
    session = load_session(session_dir)
    views = {}
    for p in session.diffuse_passes:
        values, clipped = open_pass(session, p).read(slice(None))
        views[p.file.name] = (reg.unrotate(values, p.rotation), reg.unrotate(clipped, p.rotation))
    return views


@pytest.fixture(scope="module")
def cycles_print_on_lid(tmp_path_factory):
    """Cycles: a print (two materials) on the dark lid, turned four times, each turn put back up to 1.5 px off."""
    sim = _cycles()
    spec = on_platen_cycles(make_sheet("print", 128, 300.0, 0), 12)
    return sim.render_session(tmp_path_factory.mktemp("cycles") / "s", spec, "rotate-and-rescan", size=128,
                              samples=16, bit_depth=16, seed=0, rescan_shift_px=1.5)


def test_cycles_print_registers_on_the_print_not_on_the_outline(cycles_print_on_lid):
    """In Cycles the sheet's lit and shadowed cut edges move with the light: the fit on all features
    (outline included) is off by a pixel or more, the fit inside the sheet (the print) is not."""
    views = _turned_views(cycles_print_on_lid)
    (ref, ref_clipped), *_ = views.values()
    interior, whole = {}, {}
    for name, (values, clipped) in list(views.items())[1:]:
        r = reg.register(ref, values, ~ref_clipped, ~clipped)
        assert r.method == "interior" and r.reliable and r.as_dict()["method"] == "interior"
        interior[name] = r.affine
        w = reg.register(ref, values, ~ref_clipped, ~clipped, reference_interior=None)
        assert w.method == "whole"        # off by the outline's shadows on the lid, reliable or not
        whole[name] = w.affine
    e_in, e_whole = _corner_errors(cycles_print_on_lid, interior), _corner_errors(cycles_print_on_lid, whole)
    print("corner error interior, whole (px):", e_in, e_whole)
    # measured (128 px, 16 spp, placed up to 1.5 px off): interior 0.12–0.26 px, whole 1.2–24 px
    assert max(e_in.values()) < 0.35
    assert min(e_whole.values()) > max(e_in.values()) + 0.3


def test_cycles_crumple_unreliable_registration_is_not_applied(tmp_path):
    """Cycles crumple: inside and outside the sheet only shading and shadows move, the fits are
    rejected, and reconstruct turns the passes back without warping them by a fit that followed shading."""
    sim = _cycles()
    spec = on_platen_cycles(make_sheet("crumple", 128, 300.0, 0), 12)
    session_dir = sim.render_session(tmp_path / "s", spec, "rotate-and-rescan", size=128, samples=8, bit_depth=16,
                                     seed=0, rescan_shift_px=0.4)
    report = reconstruct(session_dir, tmp_path / "maps", method="psn", joint_refinement=False)
    entries = report["registration"]
    assert set(entries) == {"pass_02.png", "pass_03.png", "pass_04.png"}
    for e in entries.values():
        assert e["source"] == "computed" and not e["reliable"] and e["applied"] is False
        assert e["method"] == "whole" and "interior_feature_correlation" in e and "only turned back" in e["warning"]


def test_the_features_light_bias_is_measured_on_an_unturned_pass_and_taken_off():
    """Features that move toward the light by b px per unit of its direction in the sheet's plane make a
    turned pass's fit off by b·Δs; the reflector pass, lying where the reference lies, measures b, and
    the corrected fit is the placement. (The bias is added here by placing the images; on Cycles renders
    it is the lit and shadowed cut edges: rotate-and-rescan fits 0.6–2.2 px off, b 0.75–1.44 px.)"""
    sheet = on_platen(synthetic_sheet("print", (96, 96), 300, seed=1), 10)
    lamp, reflector, turned = direction_from_angles(45, -90), direction_from_angles(85, -90), direction_from_angles(45, 180)
    b, placement = 0.8, np.array([0.3, -0.2])

    def scanned(direction, shift):
        image = render(sheet.albedo, sheet.normal, direction, sheet.sigma, sheet.k)
        return place(image, reg.Affine(*shift)) if np.any(shift) else image

    false = {name: b * reg._bias_direction(d, lamp) for name, d in (("reflector", reflector), ("turned", turned))}
    ref = scanned(lamp, (0.0, 0.0))
    helper = reg.register(ref, scanned(reflector, false["reflector"]), method="whole")
    moved = reg.register(ref, scanned(turned, placement + false["turned"]), method="whole")
    assert helper.method == moved.method == "whole"
    measured = reg.bias_per_unit(helper.affine, reflector, lamp)
    assert abs(measured - b) < 0.1
    fixed = reg.remove_light_bias(moved.affine, measured, turned, lamp)
    before = np.hypot(moved.affine.shift_row - placement[0], moved.affine.shift_col - placement[1])
    after = np.hypot(fixed.shift_row - placement[0], fixed.shift_col - placement[1])
    assert before > 0.7 and after < 0.15, (before, after)
