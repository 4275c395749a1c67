"""Large sheets in bands of rows: the banded maps against one band, seams, memory plans (forward model)."""
from dataclasses import replace

import numpy as np
import pytest

from glossscan_core.errors import GlossScanError
from glossscan_core.geometry import angular_error_deg
from glossscan_core.maps import MapSet
from glossscan_core.reconstruct import reconstruct
from glossscan_core.reconstruct.tiles import SFS_OVERLAP_ROWS, bands, parse_memory, plan_tiles
from glossscan_core.session import load_session
from glossscan_core.synthetic import synthetic_sheet, write_synthetic_session

from support import two_glosses_of_one_colour

SIZE = 192
#: the sheet stage reads every second row and column of these test sheets
SHEET_PIXELS = SIZE * SIZE // 4
BAND_ROWS = 48


@pytest.fixture(scope="module")
def print_sheets(tmp_path_factory):
    """A two-ink glossy print (three lights + reflector) reconstructed in four bands and in one."""
    folder = tmp_path_factory.mktemp("tiles")
    sheet = synthetic_sheet("print", size=(SIZE, SIZE), seed=4)
    write_synthetic_session(sheet, folder / "session", "three-light", seed=1)
    reports = {}
    for name, rows in (("bands", BAND_ROWS), ("one", None)):
        reports[name] = reconstruct(folder / "session", folder / name, sheet_pixels=SHEET_PIXELS,
                                    band_rows=rows or SIZE)
    reports["whole"] = reconstruct(folder / "session", folder / "whole")   # one stage, every pixel
    maps = {name: MapSet.read(folder / name) for name in reports}
    return sheet, reports, maps


def test_a_sheet_in_bands_matches_it_in_one_band(print_sheets):
    sheet, reports, maps = print_sheets
    assert reports["bands"]["tiling"]["bands"] == SIZE // BAND_ROWS
    assert reports["one"]["tiling"]["bands"] == 1
    assert reports["bands"]["tiling"]["sheet_stage_stride"] == 2
    a, b = maps["one"], maps["bands"]
    error = angular_error_deg(a.normal.reshape(-1, 3), b.normal.reshape(-1, 3))
    # measured: 3.5e-5° mean; a few pixels up to 1.2° apart, where a refinement restart (chosen
    # against the median cost of the pixels solved together) went another way
    assert error.mean() < 0.005 and np.percentile(error, 99.9) < 0.05
    for key in ("sigma", "k", "albedo"):
        x, y = getattr(a, key), getattr(b, key)
        rel = np.abs(x - y) / np.maximum(np.abs(x), 1e-3)
        assert np.percentile(rel, 99) < 0.005, key
    assert np.array_equal(a.labels, b.labels)
    # and the banded maps are as good as the whole sheet's against the truth
    truth = angular_error_deg(b.normal.reshape(-1, 3), sheet.normal.reshape(-1, 3)).mean()
    assert truth < 1.0


def test_a_sheet_in_bands_matches_it_held_whole(print_sheets):
    """The sheet stage reads every second row and column only, yet its σ, k and regions give the maps
    of the sheet held whole, in one stage."""
    _, reports, maps = print_sheets
    assert reports["whole"]["tiling"] == {"banded": False, "bands": 1}
    a, b = maps["whole"], maps["bands"]
    error = angular_error_deg(a.normal.reshape(-1, 3), b.normal.reshape(-1, 3))
    assert error.mean() < 0.05          # measured 0.0064° (0.024° at the 99th percentile)
    for key in ("sigma", "k"):          # measured 0.13 % and 0.30 % median
        rel = np.abs(getattr(a, key) - getattr(b, key)) / np.maximum(np.abs(getattr(a, key)), 1e-3)
        assert np.median(rel) < 0.01, key


def test_the_seams_do_not_show(print_sheets):
    """On the rows each side of a band boundary the banded maps are the one band's, and change from
    row to row as much as it does there."""
    _, _, maps = print_sheets
    a, b = maps["one"], maps["bands"]
    for key in ("normal", "sigma", "k", "albedo", "height"):
        x, y = (getattr(m, key).reshape(SIZE, SIZE, -1) for m in (a, b))
        scale = np.abs(x).mean() + 1e-6
        for seam in range(BAND_ROWS, SIZE, BAND_ROWS):
            rows = slice(seam - 2, seam + 2)
            assert np.abs(x[rows] - y[rows]).mean() < 1e-3 * scale, (key, seam)
            jump_banded = np.abs(y[seam] - y[seam - 1]).mean()
            jump_one = np.abs(x[seam] - x[seam - 1]).mean()
            assert jump_banded <= jump_one + 1e-3 * scale, (key, seam)


def test_the_report_counts_the_whole_sheet_once(print_sheets):
    _, reports, _ = print_sheets
    a, b = reports["one"], reports["bands"]
    assert a["clipped_pixels"] == b["clipped_pixels"]
    assert a["unsolved_pixels"] == b["unsolved_pixels"]
    assert [r["pixels"] for r in a["regions"]] == [r["pixels"] for r in b["regions"]]
    assert sum(r["pixels"] for r in b["regions"]) == SIZE * SIZE
    assert b["gloss"]["pixels_above_floor"] == a["gloss"]["pixels_above_floor"]
    assert b["joint_refinement"]["pixels"]["refined"] == a["joint_refinement"]["pixels"]["refined"]
    assert b["size_px"] == [SIZE, SIZE]


def test_band_plans_follow_the_memory(tmp_path):
    sheet = synthetic_sheet("bumps", size=(64, 64))
    write_synthetic_session(sheet, tmp_path / "s", "three-light")
    session = load_session(tmp_path / "s")
    assert not plan_tiles(session, 31).banded                       # 4 Kpx: one stage
    small = plan_tiles(session, 31, max_memory=2 << 30, global_pixels=1000)
    assert small.banded and small.stride == 3 and small.band_rows == 64 and small.adaptive
    cores = [core for core, _ in bands(64, plan_tiles(session, 31, global_pixels=1000, band_rows=12))]
    assert cores[0] == slice(0, 12) and cores[-1].stop == 64
    assert sum(c.stop - c.start for c in cores) == 64
    with pytest.raises(GlossScanError, match="needs at least .* GiB of memory.*--max-memory"):
        plan_tiles(session, 31, max_memory=100 << 20, global_pixels=1000)
    for bad in (0, -3, 2.5, True):
        with pytest.raises(GlossScanError, match="--band-rows"):
            plan_tiles(session, 31, global_pixels=1000, band_rows=bad)


def test_memory_sizes_parse_and_bad_ones_say_how():
    assert parse_memory("4G") == 4 << 30
    assert parse_memory("1536MiB") == 1536 << 20
    assert parse_memory("2.5gb") == int(2.5 * (1 << 30))
    assert parse_memory("1000") == 1000
    for bad in ("lots", "-1G", "0", "nanG"):
        with pytest.raises(GlossScanError, match="--max-memory"):
            parse_memory(bad)


#: the two-lamp test sheet: its sheet stage (every second row and column) must still show the
#: print's shapes, whose signs the bands take where a band's edge cuts them
TWO_LAMP_SIZE = (256, 128)


def banded_and_whole(folder, geometry, size, band_rows):
    """(sheet, reports, maps) of a two-ink glossy print of ``size`` under ``geometry`` reconstructed
    in bands of ``band_rows`` ("bands") and held whole ("whole"), the sheet stage on every second
    row and column in both."""
    h, w = size
    sheet = synthetic_sheet("print", size=size, seed=4)
    write_synthetic_session(sheet, folder / "session", geometry, seed=1)
    reports = {"bands": reconstruct(folder / "session", folder / "bands", sheet_pixels=h * w // 4, band_rows=band_rows),
               "whole": reconstruct(folder / "session", folder / "whole", sheet_pixels=h * w // 4)}
    return sheet, reports, {name: MapSet.read(folder / name) for name in reports}


@pytest.fixture(scope="module")
def two_lamp_sheets(tmp_path_factory):
    """A two-ink glossy print under two lamps + reflector, reconstructed in bands and held whole."""
    return banded_and_whole(tmp_path_factory.mktemp("two-lamp-tiles"), "two-lamp", TWO_LAMP_SIZE, 128)


def test_two_lamp_sheets_too_large_to_hold_whole_run_in_bands(two_lamp_sheets):
    """Each band runs two-lamp photometric stereo on its rows and overlap (its own lobe fit and
    signs, the sheet stage's signs where its edge cuts a sign component); the maps are as good as
    the sheet's held whole and the seams do not show."""
    sheet, reports, maps = two_lamp_sheets
    h, w = TWO_LAMP_SIZE
    assert reports["bands"]["method"] == reports["whole"]["method"] == "ps2"
    starts = reports["bands"]["tiling"]["band_starts"]
    assert starts == [0, 126, 252]        # 128 rows asked for, cut where the gloss windows' cells end
    # above the sheet stage's pixels, but held whole where the memory allows: one stage
    assert reports["whole"]["tiling"] == {"banded": False, "bands": 1}
    a, b = maps["whole"], maps["bands"]
    truth = {name: angular_error_deg(m.normal.reshape(-1, 3), sheet.normal.reshape(-1, 3)).mean()
             for name, m in maps.items()}
    assert truth["bands"] < truth["whole"] + 0.25, truth        # measured 0.92° against 0.95°
    assert angular_error_deg(a.normal.reshape(-1, 3), b.normal.reshape(-1, 3)).mean() < 0.5   # measured 0.14°
    x, y = (m.normal.reshape(h, w, 3) for m in (a, b))
    for seam in starts[1:]:                                     # measured 1.0 × the whole sheet's change there
        jump_banded, jump_whole = (float(np.abs(n[seam] - n[seam - 1]).mean()) for n in (y, x))
        assert jump_banded < 1.5 * jump_whole + 1e-3, (seam, jump_banded, jump_whole)


def test_the_global_methods_are_held_whole_where_the_memory_allows(tmp_path):
    sheet = synthetic_sheet("bumps", size=(64, 64))
    write_synthetic_session(sheet, tmp_path / "s", "one-lamp")
    session = load_session(tmp_path / "s")
    assert not plan_tiles(session, 31, max_memory=2 << 30, global_pixels=1000, method="sfs").banded
    assert not plan_tiles(session, 31, max_memory=2 << 30, global_pixels=1000, method="ps2").banded
    # two lamps in bands when asked for, or when the sheet does not fit whole
    assert plan_tiles(session, 31, max_memory=2 << 30, global_pixels=1000, band_rows=16, method="ps2").banded
    a4 = replace(session, width=4960, height=7016)              # 600 dpi: about 20 GiB held whole
    for method in ("ps2", "sfs"):
        plan = plan_tiles(a4, 31, max_memory=8 << 30, method=method)
        assert plan.banded and plan.overlap >= (48 if method == "ps2" else SFS_OVERLAP_ROWS), method
    # a budget too small for the sheet stage and one band is refused before any work
    with pytest.raises(GlossScanError, match="needs at least .* GiB of memory.*--max-memory"):
        reconstruct(tmp_path / "s", tmp_path / "m", method="sfs", sheet_pixels=1000, max_memory=100 << 20)
    assert not (tmp_path / "m").exists()


#: the one-lamp test sheet: tall and narrow, so that its bands and their overlap fit several times
ONE_LAMP_SIZE = (320, 96)


@pytest.fixture(scope="module")
def one_lamp_sheets(tmp_path_factory):
    """A two-ink glossy print under one lamp + reflector, in bands of 60 rows and held whole."""
    return banded_and_whole(tmp_path_factory.mktemp("one-lamp-tiles"), "one-lamp", ONE_LAMP_SIZE, 60)


def test_one_lamp_sheets_too_large_to_hold_whole_run_in_bands(one_lamp_sheets):
    """Each band runs shape from shading from the sheet stage's solution under its regions, albedo
    and lobe; the maps are about as good as the sheet's held whole and the seams do not show."""
    sheet, reports, maps = one_lamp_sheets
    h, w = ONE_LAMP_SIZE
    assert reports["bands"]["method"] == reports["whole"]["method"] == "sfs"
    assert reports["bands"]["tiling"]["band_starts"] == [0, 60, 120, 180, 240, 300]
    assert reports["whole"]["tiling"] == {"banded": False, "bands": 1}
    truth = {name: angular_error_deg(m.normal.reshape(-1, 3), sheet.normal.reshape(-1, 3)).mean()
             for name, m in maps.items()}
    assert truth["bands"] < truth["whole"] + 0.5, truth      # measured 2.59° against 2.85°, 0.61° apart
    n = maps["bands"].normal.reshape(h, w, 3)
    jumps = np.abs(np.diff(n, axis=0)).mean(axis=(1, 2))      # row i to i + 1
    typical = np.median(jumps)
    for seam in range(60, h, 60):    # measured 0.87–1.35 × the median (held whole: 0.66–1.42 ×)
        assert jumps[seam - 1] < 2.0 * typical, (seam, jumps[seam - 1], typical)


def test_the_sheet_stage_fits_its_regions_on_as_many_pixels_as_the_whole_sheet():
    """The region model's sample follows the region's area: a subsample of every third row and
    column draws as many pixels as the sheet held whole (else the σ, k of the two differ by the
    sampling noise of two sample sizes)."""
    from glossscan_core.reconstruct.gloss import REGION_SAMPLE_MAX, REGION_SAMPLE_MIN, region_sample_size
    pitch = 25.4 / 600
    for pixels in (9 * 100_000, 9 * 1_000_000, 9 * 3_900_000):
        assert region_sample_size(pixels // 9, 3 * pitch) == region_sample_size(pixels, pitch)
    assert region_sample_size(256 * 256, 25.4 / 300) == REGION_SAMPLE_MIN     # the corpus' sheets
    assert region_sample_size(35_000_000, pitch) == REGION_SAMPLE_MAX         # an A4 page at 600 dpi
    assert region_sample_size(900, pitch) == 900                              # never more than it has


def test_regions_of_one_colour_stay_apart_in_bands(tmp_path):
    """Two materials that only their gloss tells apart (tests.support.two_glosses_of_one_colour): the
    bands take their regions from the sheet stage's labels, not from colour, so they match the sheet
    held whole."""
    sheet, matte = two_glosses_of_one_colour(size=SIZE)
    write_synthetic_session(sheet, tmp_path / "session", "three-light", seed=0)
    banded = reconstruct(tmp_path / "session", tmp_path / "bands", sheet_pixels=SHEET_PIXELS, band_rows=BAND_ROWS)
    whole = reconstruct(tmp_path / "session", tmp_path / "whole")
    assert banded["tiling"]["sheet_stage_stride"] == 2 and len(banded["regions"]) == len(whole["regions"]) == 2
    a, b = (MapSet.read(tmp_path / name, ("labels", "normal")) for name in ("whole", "bands"))
    glossy = [max(r["regions"], key=lambda g: g["k"])["label"] for r in (whole, banded)]
    # measured 0.955 (bumps across a boundary go with their nearest flat pixel, found at two resolutions);
    # labelled by the colour of their photometric-stereo albedo, as the bands were, 0.823 and 2.96° mean
    assert ((a.labels == glossy[0]) == (b.labels == glossy[1])).mean() > 0.93
    for maps, label in zip((a, b), glossy):
        assert ((maps.labels == label) == ~matte).mean() > 0.8
    assert angular_error_deg(b.normal.reshape(-1, 3), sheet.normal.reshape(-1, 3)).mean() < 2.5   # measured 1.97°


def test_a_steep_glossy_sheet_in_bands_is_solved_as_well_as_held_whole(tmp_path):
    """The bands' refinement starts from the sheet stage's normals and tries its extra starts only
    near the pixels where the sheet stage's found another minimum: on steep bumps under a narrow,
    strong lobe over a dark body (σ 0.10, k 1.35), whose highlight pixels photometric stereo
    starts in the wrong minimum, no highlight pixel is lost for it."""
    sheet = synthetic_sheet("bumps", (SIZE, SIZE), 300, sigma=0.10, k=1.35, seed=6)
    sheet.albedo[:] = (0.27, 0.21, 0.26)
    write_synthetic_session(sheet, tmp_path / "session", "three-light", seed=0)
    banded = reconstruct(tmp_path / "session", tmp_path / "bands", sheet_pixels=SHEET_PIXELS, band_rows=BAND_ROWS)
    reconstruct(tmp_path / "session", tmp_path / "whole")
    assert banded["tiling"]["sheet_stage_stride"] == 2
    error = {name: angular_error_deg(MapSet.read(tmp_path / name, ("normal",)).normal.reshape(-1, 3),
                                     sheet.normal.reshape(-1, 3)) for name in ("bands", "whole")}
    # measured: 0.385° mean and 185 pixels > 5° off in bands, 0.479° and 375 held whole
    assert error["bands"].mean() < error["whole"].mean() + 0.02
    assert (error["bands"] > 5).sum() <= (error["whole"] > 5).sum()


def test_extra_starts_in_a_band_run_within_one_sample_of_a_rescued_one():
    from glossscan_core.reconstruct.normals import NormalMaps
    from glossscan_core.reconstruct.tiles import BandParameters, SheetResult
    rescued = np.zeros((10, 10), bool)
    rescued[5, 5] = True
    maps = NormalMaps(np.zeros((10, 10, 3), np.float32), None, None, None, rescued=rescued)
    sheet = SheetResult("psn", maps, None, np.zeros((1, 3)), None, {"applied": False}, None, {}, {})
    params = BandParameters.of(sheet, 31, 3)
    may = params.band_may_restart(slice(6, 30), 30)          # rows 6–29 of a 30 × 30 px sheet
    expected = np.zeros((30, 30), bool)
    expected[12:21, 12:21] = True                            # samples 4–6, every third pixel
    assert np.array_equal(may, expected[6:30])
    assert BandParameters("psn", None, None, None, 31).band_may_restart(slice(0, 4), 4) is None
