"""Glossy, steep sheets: a lamp's highlight must never become a material (forward model, 128 px)."""
import numpy as np
import pytest

from glossscan_core.geometry import angular_error_deg
from glossscan_core.maps import MapSet
from glossscan_core.reconstruct import reconstruct
from glossscan_core.synthetic import SheetMaps, gaussian_bumps, normals_from_height, write_synthetic_session

from support import two_glosses_of_one_colour


def gold_sticker(size=128, dpi=300.0, seed=3):
    """A uniform gold-like sticker (the paper's Table 2 material, σ 0.11, k 0.95) on dense bumps
    with slopes to 40°: a white lobe over a dark, saturated body."""
    rng = np.random.default_rng(seed)
    extent = size * 25.4 / dpi
    n = 30
    widths = rng.uniform(0.03, 0.06, n) * extent
    height = gaussian_bumps((size, size), dpi, rng.uniform(0.05, 0.95, (n, 2)), widths,
                            0.6 * widths * rng.choice([-1, 1], n))
    albedo = np.empty((size, size, 3), np.float32)
    albedo[:] = (0.30, 0.20, 0.05)
    return SheetMaps(albedo, normals_from_height(height, dpi), height.astype(np.float32),
                     np.full((size, size), 0.11, np.float32), np.full((size, size), 0.95, np.float32), dpi)


@pytest.fixture(scope="module")
def gold_three_light(tmp_path_factory):
    sheet = gold_sticker()
    folder = tmp_path_factory.mktemp("gold")
    write_synthetic_session(sheet, folder / "session", "three-light", seed=0)
    report = reconstruct(folder / "session", folder / "maps")
    return sheet, report, MapSet.read(folder / "maps", ("albedo", "normal", "sigma", "k"))


def test_a_uniform_glossy_steep_sheet_is_one_region_with_sub_degree_normals(gold_three_light):
    # measured: one region, 0.80° mean (p95 1.5°), σ 0.112, k 0.948, albedo within 0.001; with the
    # highlights left in the albedo it was three regions and 2.5° (p95 15°)
    sheet, report, maps = gold_three_light
    assert np.degrees(np.arccos(sheet.normal[..., 2].min())) > 35
    assert len(report["regions"]) == 1
    assert report["segmentation"]["settled"]
    err = angular_error_deg(maps.normal, sheet.normal)
    assert err.mean() < 1.0 and np.percentile(err, 95) < 2.5
    assert abs(np.median(maps.sigma) / 0.11 - 1) < 0.05 and abs(np.median(maps.k) / 0.95 - 1) < 0.05
    assert np.abs(np.median(maps.albedo.reshape(-1, 3), axis=0) - (0.30, 0.20, 0.05)).max() < 0.005


def test_a_uniform_glossy_steep_sheet_under_two_lamps_is_solved_by_both_as_one_region(tmp_path):
    """The gold sticker under the two-lamp scanner: solved by two-lamp photometric stereo (never handed
    to shape from shading), and its highlights do not make regions: the colour clusters are judged by
    where the sheet's lobe, fitted as one region, shows in no lamp pass."""
    sheet = gold_sticker(size=96)
    write_synthetic_session(sheet, tmp_path / "session", "two-lamp", seed=0)
    report = reconstruct(tmp_path / "session", tmp_path / "maps")
    assert report["method"] == "ps2"
    assert len(report["regions"]) == 1
    maps = MapSet.read(tmp_path / "maps", ("normal",))
    err = angular_error_deg(maps.normal, sheet.normal)
    assert err.mean() < 6.5, err.mean()          # measured 5.72° (two lamps: the sign of n_x on 40° bumps)


def test_two_materials_of_one_colour_are_told_apart_by_their_gloss(tmp_path):
    """The reflector's excess over the Lambert prediction on flat pixels splits the sheet into its two
    materials, so the glossy one gets its own lobe (measured: σ 0.148, k 0.600, normals 1.87° mean;
    as one colour region they shared σ 0.49, k 0.018 and came out at 4.44°)."""
    sheet, matte = two_glosses_of_one_colour()
    write_synthetic_session(sheet, tmp_path / "session", "three-light", seed=0)
    report = reconstruct(tmp_path / "session", tmp_path / "maps")
    assert len(report["regions"]) == 2 and report["segmentation"]["gloss_split"]
    glossy = max(report["regions"], key=lambda r: r["k"])
    assert abs(glossy["sigma"] / 0.15 - 1) < 0.1 and abs(glossy["k"] / 0.6 - 1) < 0.1
    maps = MapSet.read(tmp_path / "maps", ("normal", "labels"))
    labels = maps.labels if maps.labels.ndim == 2 else maps.labels[..., 0]
    assert ((labels == glossy["label"]) == ~matte).mean() > 0.8          # measured 0.85: bumps across edges
    assert angular_error_deg(maps.normal, sheet.normal).mean() < 2.5
