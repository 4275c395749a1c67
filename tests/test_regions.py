"""Colour regions of the albedo (k-means in CIE L*a*b*)."""
import numpy as np

from glossscan_core.regions import segment_albedo
from glossscan_core.synthetic import synthetic_sheet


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
