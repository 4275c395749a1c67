"""Height integrated in bands of rows (height_bands) against the whole-sheet least squares.

The figures asserted here were chosen on Gaussian bumps (corpus seeds 0 and 1, normals noisy by
0–3°, blocks of 4 and 8 px: banded within 0.024 % of the relief's RMS of the float64 whole-sheet
solution, seam excess at most 0.0004 of the relief's own row-to-row change) with margin, and are
checked on the ridges and crumple families, which reach 0.17 % (ridges of 0.18 px RMS on a sheet
tilted by 100 px: float32 rounding) and 0.0009 (`python benchmarks/height.py --no-speed` prints them).
"""
import tracemalloc

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import fft

from glossscan_core import corpus
from glossscan_core.errors import SessionError
from glossscan_core.geometry import gradients_from_normals
from glossscan_core.normals.height import (
    BAND_OVERLAP_ROWS,
    assemble_bands,
    height_bands,
    height_from_normals,
    integrate_gradient_bands,
    integrate_gradients,
)
from glossscan_core.synthetic import gaussian_bumps, normals_from_height

DPI = 200.0
PITCH = 25.4 / DPI
SHAPE = (600, 400)
BAND_ROWS = 128
#: banded height vs the whole sheet's float64 least squares, RMS over the relief's RMS
MATCH = 0.0025
#: a seam's excess row-to-row change over the relief's own row-to-row change there (RMS over columns)
SEAM = 0.02


def least_squares_float64(p, q):
    """The whole field's least-squares height in pixels, median 0: the same discrete problem as
    integrate_gradients (face-averaged gradients, Neumann), solved by a float64 DCT."""
    p, q = np.asarray(p, np.float64), np.asarray(q, np.float64)
    h, w = p.shape
    div = np.zeros((h, w))
    face = 0.5 * (p[:, 1:] + p[:, :-1])
    div[:, :-1] += face
    div[:, 1:] -= face
    face = -0.5 * (q[1:] + q[:-1])
    div[:-1] += face
    div[1:] -= face
    eigen = (2 * np.cos(np.pi * np.arange(h) / h) - 2)[:, None] + (2 * np.cos(np.pi * np.arange(w) / w) - 2)[None]
    eigen[0, 0] = 1.0
    d = fft.dctn(div, norm="ortho") / eigen
    d[0, 0] = 0.0
    z = fft.idctn(d, norm="ortho")
    return z - np.median(z[:: max(1, h // 512), :: max(1, w // 512)])


def tilted_sheet(seed, noise_deg):
    """A corpus relief (mm) on a sheet tilted 8° and bowed 4 mm, its normals noisy by ``noise_deg``: (height, relief RMS, normals)."""
    h, w = SHAPE
    relief = corpus.corpus_sheet(seed, h, DPI).height[:, :w].astype(np.float64)
    relief -= relief.mean()
    yy, xx = np.mgrid[0:h, 0:w] * PITCH
    bow = ((xx - xx.mean()) / xx.max()) ** 2 + ((yy - yy.mean()) / yy.max()) ** 2
    height = relief + np.tan(np.radians(8.0)) * (0.6 * xx + 0.8 * yy) + 4.0 * bow
    normal = normals_from_height(height, DPI)
    if noise_deg:
        normal += np.random.default_rng(seed).normal(0.0, np.radians(noise_deg), normal.shape).astype(np.float32)
        normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    return height, float(relief.std()), normal


def banded(normal, **options):
    h, w = normal.shape[:2]
    asked = []

    def normal_rows(rows):
        asked.append(rows.stop - rows.start)
        return normal[rows]
    return assemble_bands(height_bands(normal_rows, h, w, PITCH, BAND_ROWS, **options), h, w), asked


def rms(a):
    return float(np.sqrt(np.mean(np.square(a, dtype=np.float64))))


def test_a_sheet_of_one_band_is_height_from_normals_exactly():
    true = gaussian_bumps((128, 96), DPI, [(0.4, 0.5), (0.7, 0.3)], [1.5, 0.8], [0.6, -0.3])
    normal = normals_from_height(true, DPI)
    bands = list(height_bands(lambda rows: normal[rows], 128, 96, PITCH, band_rows=128))
    assert len(bands) == 1 and bands[0][0] == slice(0, 128)
    assert np.array_equal(bands[0][1], height_from_normals(normal, PITCH))
    p, q = gradients_from_normals(normal)
    (rows, z), = integrate_gradient_bands(lambda rows: (p[rows], q[rows]), 128, 96, band_rows=200)
    assert rows == slice(0, 128) and np.array_equal(z, integrate_gradients(p, q))


@pytest.mark.parametrize("seed", [2, 9, 4, 11])            # ridges, ridges, crumple, crumple
@pytest.mark.parametrize("noise_deg", [0.0, 3.0])
def test_banded_height_matches_the_whole_sheet_on_a_tilted_bowed_sheet(seed, noise_deg):
    true, relief_rms, normal = tilted_sheet(seed, noise_deg)
    exact = least_squares_float64(*gradients_from_normals(normal)) * PITCH
    whole = height_from_normals(normal, PITCH)
    for coarse_pixels in (15_000, 3_750):                   # blocks of 4 and 8 px
        z, asked = banded(normal, coarse_pixels=coarse_pixels)
        assert max(asked) <= BAND_ROWS + 2 * BAND_OVERLAP_ROWS
        assert rms(z - exact) <= MATCH * relief_rms
        # from the whole-sheet float32 result, no further than its own rounding (large on a tilted sheet)
        assert rms(z - whole) <= rms(whole - exact) + MATCH * relief_rms
        # and no further from the true surface than it (within 2 %)
        t = true - true.mean()
        assert rms(z - z.mean() - t) <= 1.02 * rms(whole - whole.mean() - t)


@pytest.mark.parametrize("seed", [2, 4])
def test_no_seams_between_bands(seed):
    _, _, normal = tilted_sheet(seed, 3.0)
    exact = least_squares_float64(*gradients_from_normals(normal)) * PITCH
    z, _ = banded(normal, coarse_pixels=3_750)
    o = BAND_OVERLAP_ROWS
    for seam in range(BAND_ROWS, SHAPE[0], BAND_ROWS):
        for row in range(seam - o, min(seam + o + 1, SHAPE[0])):     # the blend zone, the seam in its middle
            step, own = z[row] - z[row - 1], exact[row] - exact[row - 1]
            assert rms(step - own) <= SEAM * rms(own - own.mean()), (seam, row)


def test_without_an_overlap_to_blend_over_the_seams_show():
    """The seam measure sees seams: with a 1-row overlap (a 2-row blend) the bands' own solves meet with steps."""
    _, _, normal = tilted_sheet(4, 3.0)
    exact = least_squares_float64(*gradients_from_normals(normal)) * PITCH
    z, _ = banded(normal, coarse_pixels=3_750, overlap=1)
    excess = []
    for seam in range(BAND_ROWS, SHAPE[0], BAND_ROWS):
        step, own = z[seam] - z[seam - 1], exact[seam] - exact[seam - 1]
        excess.append(rms(step - own) / rms(own - own.mean()))
    assert max(excess) > 5 * SEAM


def sine_sheet_gradients(rows, width):
    """Exact gradients (p, q) per pixel of z = 0.1x + 0.05y + 2 sin(2πx/40) sin(2πr/90) (pixels, y = −r)."""
    r = np.arange(rows.start, rows.stop, dtype=np.float64)[:, None]
    x = np.arange(width, dtype=np.float64)[None, :]
    p = 0.1 + 2 * (2 * np.pi / 40) * np.cos(2 * np.pi * x / 40) * np.sin(2 * np.pi * r / 90)
    dz_drow = -0.05 + 2 * (2 * np.pi / 90) * np.sin(2 * np.pi * x / 40) * np.cos(2 * np.pi * r / 90)
    return p.astype(np.float32), (-dz_drow).astype(np.float32)


def test_a_tall_field_is_integrated_band_by_band_in_bounded_memory():
    width, band_rows, overlap, coarse = 64, 256, 32, 20_000
    peaks = {}
    for height in (5_000, 20_000):
        asked = []

        def gradient_rows(rows, asked=asked):
            asked.append(rows)
            return sine_sheet_gradients(rows, width)
        tracemalloc.start()
        try:
            start, checksum = 0, 0.0
            for rows, z in integrate_gradient_bands(gradient_rows, height, width, band_rows, overlap, coarse):
                assert rows.start == start and z.shape == (rows.stop - rows.start, width)
                start = rows.stop
                checksum += float(z[:, 7].sum(dtype=np.float64))    # the bands are not kept
            peaks[height] = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        assert start == height
        assert max(r.stop - r.start for r in asked) <= band_rows + 2 * overlap
    whole_field = 20_000 * width * 4                                # one float32 (H, W) array
    assert peaks[20_000] < whole_field / 3
    assert peaks[20_000] < 1.1 * peaks[5_000]                       # four times the rows, the same memory
    # and it is the whole field's height: checked band by band against the float64 least squares
    p, q = sine_sheet_gradients(slice(0, 20_000), width)
    exact = least_squares_float64(p, q)
    z = assemble_bands(integrate_gradient_bands(lambda rows: (p[rows], q[rows]), 20_000, width, band_rows,
                                                overlap, coarse), 20_000, width)
    relief = exact - np.polyval(np.polyfit(np.arange(20_000), exact.mean(axis=1), 1), np.arange(20_000))[:, None]
    assert rms(z - exact) <= 1e-3 * rms(relief)


@settings(max_examples=40, deadline=None)
@given(height=st.integers(1, 300), width=st.integers(1, 40), band_rows=st.integers(32, 120),
       overlap=st.integers(16, 48), coarse_pixels=st.integers(300, 3000), seed=st.integers(0, 2**16))
def test_any_shape_of_bands_covers_the_field_and_matches_the_whole(height, width, band_rows, overlap,
                                                                   coarse_pixels, seed):
    # bands of 32 rows or more with 16 or more of overlap, as reconstruct uses them: with 3-row bands
    # and 1 row of overlap a field of 101 × 3 px came out 3.6 % of its relief off
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float64)
    z = 0.1 * xx + 0.07 * yy
    for _ in range(4):
        z += rng.uniform(0.5, 3.0) * np.cos(rng.uniform(0, 0.3) * xx + rng.uniform(0, 0.3) * yy + rng.uniform(0, 6))
    dz_drow = np.gradient(z, axis=0) if height > 1 else np.zeros_like(z)
    dz_dcol = np.gradient(z, axis=1) if width > 1 else np.zeros_like(z)
    p = (dz_dcol + rng.normal(0, 0.05, z.shape)).astype(np.float32)
    q = (-dz_drow + rng.normal(0, 0.05, z.shape)).astype(np.float32)
    asked = []

    def gradient_rows(rows):
        asked.append(rows.stop - rows.start)
        return p[rows], q[rows]
    result = assemble_bands(integrate_gradient_bands(gradient_rows, height, width, band_rows, overlap, coarse_pixels),
                            height, width)
    assert max(asked) <= band_rows + 2 * min(overlap, band_rows // 2)
    exact = least_squares_float64(p, q)
    assert rms(result - exact) <= 0.01 * max(rms(exact - exact.mean()), 1e-6)


def test_bad_parameters_and_pitches_are_refused_before_any_band():
    _, _, normal = tilted_sheet(4, 0.0)
    h, w = SHAPE
    rows_of = lambda rows: normal[rows]
    for bad in ({"band_rows": 1}, {"overlap": 0}, {"coarse_pixels": 0}, {"band_rows": 12.5}):
        options = {"band_rows": BAND_ROWS, **bad}
        with pytest.raises(ValueError, match=next(iter(bad))):
            height_bands(rows_of, h, w, PITCH, **options)
    with pytest.raises(ValueError, match="coarse cells"):       # 1-row blocks, and more rows than cells
        height_bands(rows_of, h, w, PITCH, BAND_ROWS, overlap=2, coarse_pixels=500)
    for pitch in (0.0, float("nan"), -0.1):
        with pytest.raises(SessionError, match="dpi"):
            height_bands(rows_of, h, w, pitch, BAND_ROWS)
    bands = height_bands(rows_of, h, w, 1e37, BAND_ROWS)          # finite, but the heights overflow float32
    with pytest.raises(SessionError, match="float32"):
        next(bands)
    wrong = height_bands(lambda rows: normal[rows][:, :-1], h, w, PITCH, BAND_ROWS)
    with pytest.raises(ValueError, match="normal_rows"):
        next(wrong)


def test_assemble_bands_refuses_gaps_and_disorder():
    z = np.zeros((10, 4), np.float32)
    with pytest.raises(ValueError, match="does not follow"):
        assemble_bands([(slice(0, 10), z), (slice(20, 30), z)], 30, 4)
    with pytest.raises(ValueError, match="end at row 10"):
        assemble_bands([(slice(0, 10), z)], 30, 4)
    with pytest.raises(ValueError, match="does not follow"):
        assemble_bands([(slice(0, 10), z[:, :3])], 10, 4)
