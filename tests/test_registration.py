"""Rotate-and-rescan: exact turn-back, sub-pixel affine registration across lights, and the pipeline."""
import json

import numpy as np
import pytest

from glossscan_core import registration as reg
from glossscan_core.errors import RegistrationError
from glossscan_core.geometry import angular_error_deg, direction_from_angles
from glossscan_core.imageio import read_exr
from glossscan_core.pipeline import reconstruct
from glossscan_core.reflectance import render
from glossscan_core.session import load_session
from glossscan_core.synthetic import (on_platen, place, sheet_mask, synthetic_sheet, write_rotated_session,
                                      write_synthetic_session)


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
    normal = read_exr(out / "normal.exr")[0]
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
    normal = read_exr(tmp_path / "maps" / "normal.exr")[0]
    assert normal.shape == (80, 112, 3) and len(report["registration"]) == 3
    err = angular_error_deg(normal, sheet.normal)[sheet_mask(normal.shape[:2], 10)]
    assert err.mean() < 3.5          # measured 2.26° without joint refinement (0.16° with it)
