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


def _flat_sheet_of_two_glosses(size=96, seed=0):
    """One albedo, two glosses (a checkerboard of excess 0.30 and 0.01 over the Lambert prediction,
    noise 0.004) and a disc of tilted (non-flat) pixels inside a glossy square."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size]
    glossy = ((xx // 24) + (yy // 24)) % 2 == 0
    excess = np.where(glossy, 0.30, 0.01) + rng.normal(0, 0.004, (size, size))
    flat = np.hypot(yy - 12, xx - 12) > 8           # the disc round (12, 12) lies in a glossy square
    excess[~flat] = rng.uniform(0.0, 0.3, (~flat).sum())   # a slope's excess says nothing
    albedo = np.full((size, size, 3), 0.3, np.float32)
    return glossy, excess.astype(np.float32), flat, albedo


def test_gloss_split_needs_two_separate_groups():
    from glossscan_core.regions import GLOSS_SPLIT_MIN_GAP, gloss_split
    rng = np.random.default_rng(1)
    one = rng.normal(0.2, 0.02, 5000)
    assert gloss_split(one) is None                              # one gloss, however wide its spread
    assert gloss_split(rng.gamma(2.0, 0.05, 5000)) is None       # a skewed one too
    two = np.r_[rng.normal(0.3, 0.004, 3000), rng.normal(0.01, 0.004, 2000)]
    t = gloss_split(two)
    assert t is not None and 0.03 < t < 0.28
    near = np.r_[rng.normal(0.01 + 0.8 * GLOSS_SPLIT_MIN_GAP, 0.001, 3000), rng.normal(0.01, 0.001, 2000)]
    assert gloss_split(near) is None                             # separate, but too alike to matter
    few = np.r_[rng.normal(0.3, 0.004, 50), rng.normal(0.01, 0.004, 4950)]
    assert gloss_split(few) is None                              # 1 % of the flat pixels: not a material


def test_split_by_gloss_tells_two_materials_of_one_colour_apart():
    from glossscan_core.regions import albedo_to_lab, split_by_gloss
    glossy, excess, flat, albedo = _flat_sheet_of_two_glosses()
    usable = np.ones(glossy.shape, bool)
    labels, centres, splits = split_by_gloss(np.zeros(glossy.shape, np.uint8), albedo_to_lab(albedo[0, 0])[None],
                                             albedo, excess, flat, usable)
    assert splits == 1 and len(centres) == 2
    assert ((labels == labels[0, 0]) == glossy).all()           # the tilted disc too: its nearest flat pixels
    one, centres_one, none = split_by_gloss(np.zeros(glossy.shape, np.uint8), centres[:1], albedo,
                                            np.where(glossy, 0.30, 0.29).astype(np.float32), flat, usable)
    assert none == 0 and (one == 0).all() and len(centres_one) == 1


def test_upsampled_labels_follow_the_sheet_stage_and_colour_at_boundaries():
    from glossscan_core.regions import albedo_to_lab, upsample_labels
    size, stride = 90, 3
    yy, xx = np.mgrid[0:size, 0:size]
    truth = (xx >= 40).astype(np.uint8)
    albedo = np.where(truth[..., None] == 1, 0.7, 0.1).astype(np.float32) * np.ones(3, np.float32)
    centres = albedo_to_lab(np.array([[0.1] * 3, [0.7] * 3], np.float32))
    coarse = truth[::stride, ::stride]
    full = upsample_labels(coarse, stride, slice(0, size), size, albedo, centres)
    assert (full == truth).all()
    rows = upsample_labels(coarse, stride, slice(30, 45), size, albedo[30:45], centres)
    assert (rows == truth[30:45]).all()
    # twins of one colour: where the samples agree, the label is theirs whatever the colour says
    twins = upsample_labels(coarse, stride, slice(0, size), size, np.full_like(albedo, 0.1), centres)
    assert (twins[:, :39] == 0).all() and (twins[:, 42:] == 1).all()
