"""Albedo from the histogram peak (§3.1), height from normals, colour regions, specular separation."""
import numpy as np

from glossscan_core.albedo import histogram_peak_albedo
from glossscan_core.geometry import direction_from_angles
from glossscan_core.normals.height import height_from_normals
from glossscan_core.reflectance import lobe_angles, render
from glossscan_core.regions import segment_albedo
from glossscan_core.gloss.separation import separate_specular
from glossscan_core.synthetic import gaussian_bumps, normals_from_height, synthetic_sheet

LAMP = direction_from_angles(45, -90)


def test_histogram_peak_gives_the_albedo_of_a_bumpy_sheet():
    sheet = synthetic_sheet("bumps", (128, 128), 300, seed=2)
    image = render(sheet.albedo, sheet.normal, LAMP)
    albedo = histogram_peak_albedo(image, LAMP)
    np.testing.assert_allclose(albedo, sheet.albedo[0, 0], rtol=0.01)


def test_histogram_peak_per_region():
    sheet = synthetic_sheet("print", (128, 128), 300, seed=2)
    image = render(sheet.albedo, sheet.normal, LAMP)
    labels = (sheet.albedo[..., 2] > 0.5).astype(np.int32)     # 1 = ink
    albedo = histogram_peak_albedo(image, LAMP, labels=labels)
    np.testing.assert_allclose(albedo[0], [0.72, 0.62, 0.45], rtol=0.01)
    np.testing.assert_allclose(albedo[1], [0.12, 0.25, 0.55], rtol=0.01)


def test_height_of_a_gaussian_bump_in_millimetres():
    dpi = 200.0
    true = gaussian_bumps((128, 160), dpi, [(0.5, 0.5)], [2.0], [0.8])
    height = height_from_normals(normals_from_height(true, dpi), 25.4 / dpi)
    rmse = np.sqrt(np.mean((height - (true - np.median(true))) ** 2))
    assert rmse < 0.01 * 0.8                      # below 1 % of the bump's 0.8 mm
    assert abs(height.max() - 0.8) < 0.02


def test_regions_of_a_two_material_print():
    sheet = synthetic_sheet("print", (96, 96), 300)
    labels, centres = segment_albedo(sheet.albedo)
    assert len(centres) == 2
    ink = sheet.albedo[..., 2] > 0.5
    assert (labels[ink] == labels[ink][0]).all() and (labels[~ink] == labels[~ink][0]).all()
    assert labels[ink][0] != labels[~ink][0]


def test_uniform_sheet_is_one_region():
    sheet = synthetic_sheet("bumps", (64, 64), 300)
    noisy = sheet.albedo + np.random.default_rng(0).normal(0, 0.005, sheet.albedo.shape).astype(np.float32)
    _, centres = segment_albedo(noisy)
    assert len(centres) == 1


def test_specular_separation_recovers_the_lobe():
    sheet = synthetic_sheet("bumps", (64, 64), 300)
    reflector = direction_from_angles(85, -90)
    image = render(sheet.albedo, sheet.normal, reflector, sheet.sigma, sheet.k)
    comp = separate_specular(image, sheet.albedo, sheet.normal, reflector)
    alpha, cos_theta = lobe_angles(sheet.normal, reflector.astype(np.float32))
    true = sheet.k * np.exp(-alpha**2 / (2 * sheet.sigma**2)) / cos_theta
    np.testing.assert_allclose(comp.specular, true, atol=1e-5)


def test_region_count_out_of_range_is_refused():
    """Labels are uint8: more than 255 regions (or none) cannot be asked for."""
    import pytest
    from glossscan_core.errors import GlossScanError
    albedo = np.full((8, 8, 3), 0.5, np.float32)
    for bad in (0, 256):
        with pytest.raises(GlossScanError, match="from 1 to 255"):
            segment_albedo(albedo, max_regions=bad)


def test_albedo_to_lab_matches_colour_science():
    """regions.albedo_to_lab writes the sRGB → L*a*b* conversion out; colour-science is the reference."""
    import colour
    from glossscan_core.regions import albedo_to_lab
    rng = np.random.default_rng(0)
    rgb = np.concatenate([rng.uniform(0, 1.2, (2000, 3)), rng.uniform(0, 0.01, (200, 3))])  # incl. the linear toe
    cs = colour.RGB_COLOURSPACES["sRGB"]
    expected = colour.XYZ_to_Lab(colour.RGB_to_XYZ(rgb, cs, apply_cctf_decoding=False), cs.whitepoint)
    assert np.abs(albedo_to_lab(rgb) - expected).max() < 1e-3
    grey = rng.uniform(0, 1, (50, 1))
    assert np.abs(albedo_to_lab(grey) - albedo_to_lab(np.repeat(grey, 3, axis=1))).max() == 0
