"""glossscan_core.image_rows and the pass reader on it: rows read from the file equal the whole
image's, in every file kind, and reading by bands holds one band, not the image."""
import json
import os
import pickle
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import tifffile

from glossscan_core.errors import ImageError
from glossscan_core.exr_tiles import TiledExrWriter
from glossscan_core.image_rows import CHECK_ROWS, EXR_BLOCK_ROWS, open_rows
from glossscan_core.imageio import read_image, write_exr, write_png16
from glossscan_core.session import (
    load_session,
    open_pass,
    session_document,
    write_session,
)

H, W = 150, 37           # not a multiple of any strip, tile or EXR block below
RNG = np.random.default_rng(3)
CODES = RNG.integers(0, 65536, (H, W, 4), dtype=np.uint16)
FLOATS = RNG.random((H, W, 3)).astype(np.float32)
SLICES = [slice(None), slice(0, 1), slice(5, 77), slice(H - 1, H), slice(60, 10 * H), slice(None, None, 3),
          slice(7, 140, 11), slice(None, None, -1), slice(50, 40), slice(-20, None)]


def tiff(**options):
    def make(path):
        data = options.pop("data", CODES[..., :3])
        tifffile.imwrite(path, data, **options)
    return make


# kind -> (file suffix, writer): every layout the row reader handles in its own way
KINDS = {
    "tiff": (".tif", tiff(photometric="rgb")),                                         # one strip
    "tiff-strips": (".tif", tiff(photometric="rgb", rowsperstrip=7)),
    "tiff-big-endian": (".tif", tiff(photometric="rgb", byteorder=">", rowsperstrip=10)),
    "tiff-deflate": (".tif", tiff(photometric="rgb", compression="zlib", predictor=True, rowsperstrip=8)),
    "tiff-lzw": (".tif", tiff(photometric="rgb", compression="lzw")),
    "tiff-tiled": (".tif", tiff(photometric="rgb", compression="zlib", tile=(32, 16))),
    "tiff-planar": (".tif", tiff(data=np.moveaxis(CODES[..., :3], -1, 0), photometric="rgb",
                                 planarconfig="separate", rowsperstrip=9)),
    "tiff-planar-tiled": (".tif", tiff(data=np.moveaxis(CODES[..., :3], -1, 0), photometric="rgb",
                                       planarconfig="separate", tile=(16, 16), compression="zlib")),
    "tiff-rgba": (".tif", tiff(data=CODES, photometric="rgb", extrasamples=["unassalpha"], rowsperstrip=5)),
    "tiff-grey8": (".tif", tiff(data=(CODES[..., 0] >> 8).astype(np.uint8), compression="zlib")),
    "tiff-float": (".tif", tiff(data=FLOATS, photometric="rgb", rowsperstrip=13)),
    "tiff-half": (".tif", tiff(data=FLOATS.astype(np.float16), photometric="rgb")),
    "tiff-double-big-endian": (".tif", tiff(data=FLOATS.astype(np.float64), photometric="rgb", byteorder=">")),
    "exr-zip": (".exr", lambda p: write_exr(p, FLOATS, compression="zip")),
    "exr-none-half": (".exr", lambda p: write_exr(p, FLOATS, compression="none", half=True)),
    "exr-grey": (".exr", lambda p: write_exr(p, FLOATS[..., 1])),
    "exr-tiled-mipmap": (".exr", lambda p: _tiled_exr(p, FLOATS)),
    "png16": (".png", lambda p: write_png16(p, FLOATS)),
}


def _tiled_exr(path, values):
    with TiledExrWriter(path, values.shape[0], values.shape[1], ("R", "G", "B"), compression="zip", tile=32) as out:
        out.write_rows(values)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("rows")
    out = {}
    for kind, (suffix, make) in KINDS.items():
        make(folder / f"{kind}{suffix}")
        out[kind] = folder / f"{kind}{suffix}"
    return out


@pytest.mark.parametrize("decode_once", [False, True], ids=["by-block", "decoded-once"])
@pytest.mark.parametrize("kind", KINDS)
def test_rows_equal_the_whole_image(files, kind, decode_once):
    path = files[kind]
    whole = np.asarray(read_image(path).array)
    rows = open_rows(path, decode_once=decode_once)
    assert (rows.shape, rows.dtype, rows.max_code) == (whole.shape, whole.dtype, read_image(path).max_code)
    for wanted in SLICES:
        got = rows[wanted]
        assert got.dtype == whole.dtype and got.shape == whole[wanted].shape, wanted
        np.testing.assert_array_equal(got, whole[wanted], err_msg=str(wanted))
    # bands from several threads at once, as the reconstruct stages read them
    bands = [slice(a, min(a + 16, H)) for a in range(0, H, 16)]
    with ThreadPoolExecutor(4) as pool:
        for band, got in zip(bands, pool.map(lambda s: rows[s], bands)):
            np.testing.assert_array_equal(got, whole[band])
    # to another process and back: the file is opened again there
    again = pickle.loads(pickle.dumps(rows))
    np.testing.assert_array_equal(again[3:120], whole[3:120])
    with pytest.raises(TypeError, match="slice"):
        rows[3]
    rows.close()
    np.testing.assert_array_equal(rows[10:12], whole[10:12])      # closed: reading reopens


def test_decode_once_leaves_no_file_and_falls_back_where_it_cannot_write(files, tmp_path, monkeypatch):
    whole = read_image(files["tiff-deflate"]).array
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    rows = open_rows(files["tiff-deflate"], decode_once=True)
    assert rows._decoded is not None and list(tmp_path.iterdir()) == []       # anonymous: nothing to clean up
    np.testing.assert_array_equal(rows[:], whole)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "missing"))
    rows = open_rows(files["tiff-deflate"], decode_once=True)
    assert rows._decoded is None                                             # decoded when read instead
    np.testing.assert_array_equal(rows[:], whole)


def test_exr_blocks_hold_the_rows_between_them(files):
    rows = open_rows(files["exr-zip"])
    whole = read_image(files["exr-zip"]).array
    edge = slice(EXR_BLOCK_ROWS - 3, EXR_BLOCK_ROWS + 3)       # across a block boundary
    np.testing.assert_array_equal(rows[edge], whole[edge])
    assert not rows[0:2].flags.writeable                         # a view of a cached block: read only


@pytest.mark.parametrize("suffix", [".tif", ".exr"])
@pytest.mark.parametrize("bad,phrase", [
    (np.nan, "2 of 1800 pixels hold non-finite values"),
    (2e6, r"2 of 1800 pixels hold values above 1e\+06"),
    (-0.5, "2 of 1800 pixels hold negative values down to -0.5"),
])
def test_float_values_are_checked_across_bands_at_opening(tmp_path, suffix, bad, phrase):
    values = np.full((CHECK_ROWS + 44, 6, 3), 0.25, np.float32)        # 300 × 6 px: two check bands
    values[3, 2, 1] = values[CHECK_ROWS + 10, 5, 0] = bad
    path = tmp_path / f"p{suffix}"
    if suffix == ".exr":
        write_exr(path, values)
    else:
        tifffile.imwrite(path, values, photometric="rgb")
    with pytest.raises(ImageError, match=phrase):
        read_image(path)
    with pytest.raises(ImageError, match=phrase):
        open_rows(path)


def test_a_truncated_uncompressed_tiff_is_refused_at_opening(tmp_path):
    path = tmp_path / "cut.tif"
    tifffile.imwrite(path, CODES[..., :3], photometric="rgb", rowsperstrip=10)   # tags first, strips last
    path.write_bytes(path.read_bytes()[:-5 * W * 3 * 2])                          # the last 5 rows lost
    with pytest.raises(ImageError, match="cut.tif: a TIFF strip .* runs past the end of the file; the file is "
                                         "truncated"):
        open_rows(path)


def test_a_file_changed_after_opening_is_refused_where_it_is_reopened(tmp_path):
    path = tmp_path / "p.tif"
    tifffile.imwrite(path, CODES[..., :3], photometric="rgb")
    rows = open_rows(path)
    moved = pickle.dumps(rows)
    tifffile.imwrite(path, CODES[::-1, :, :3].copy(), photometric="rgb")
    os.utime(path, ns=(1, 1))                    # a new modification time, whatever the clock's grain
    with pytest.raises(ImageError, match="changed since it was opened"):
        pickle.loads(moved)[0:5]


# --------------------------------------------------------------------------- the pass reader
@pytest.mark.parametrize("kind", ["tiff", "tiff-deflate", "exr"])
def test_pass_reader_calibrates_each_band_from_the_files(tmp_path, kind):
    """raw, white and dark read band by band give (raw − dark) / (white − dark) · ρ_w · s_z."""
    rng = np.random.default_rng(5)
    raw = rng.uniform(0.1, 0.6, (H, W, 3)).astype(np.float32)
    white = rng.uniform(0.7, 0.95, (H, W, 3)).astype(np.float32)
    dark = np.full((H, W, 3), 0.02, np.float32)
    raw[7, 3] = 1.0
    names = {}
    for name, values in (("raw", raw), ("white", white), ("dark", dark)):
        if kind == "exr":
            names[name] = f"{name}.exr"
            write_exr(tmp_path / names[name], values)
        else:
            names[name] = f"{name}.tif"
            options = {"compression": "zlib", "predictor": True, "rowsperstrip": 8} if kind == "tiff-deflate" else {}
            tifffile.imwrite(tmp_path / names[name], np.rint(values * 65535).astype(np.uint16), photometric="rgb",
                             **options)
    s = [0.0, -0.6, 0.8]
    write_session(tmp_path, session_document(300.0, passes=[
        {"file": names["raw"], "white": names["white"], "dark": names["dark"], "role": "diffuse",
         "light": {"direction": s}}]))
    session = load_session(tmp_path)
    reader = open_pass(session, session.passes[0])
    decoded = {k: np.asarray(read_image(tmp_path / n).array, np.float64) for k, n in names.items()}
    expected = (decoded["raw"] - decoded["dark"]) / (decoded["white"] - decoded["dark"]) * 0.8   # ρ_w = 1
    values, clipped = reader.read()
    np.testing.assert_allclose(values, expected, rtol=2e-6, atol=2e-6)
    assert clipped.sum() == (0 if kind == "exr" else 1) and (kind == "exr" or clipped[7, 3])
    bands = [reader.read(slice(a, min(a + 16, H))) for a in range(0, H, 16)]
    np.testing.assert_array_equal(np.concatenate([b[0] for b in bands]), values)
    np.testing.assert_array_equal(np.concatenate([b[1] for b in bands]), clipped)


# --------------------------------------------------------------------------- bounded memory
# Peak resident memory of the probe's own address space (VmHWM; a child's ru_maxrss starts from
# the pytest process's peak on Linux), after opening every file and reading it 128 rows at a time.
MEMORY_PROBE = """
import json, sys
import numpy as np
from glossscan_core.image_rows import open_rows
from glossscan_core.imageio import read_image
def peak_kib():
    return int(open("/proc/self/status").read().split("VmHWM:")[1].split()[0])
how, paths = sys.argv[1], sys.argv[2:]
before = peak_kib()
sources = [read_image(p).array if how == "whole" else open_rows(p, decode_once=how == "decoded once")
           for p in paths]
total = 0.0
for a in range(0, sources[0].shape[0], 128):
    for s in sources:
        total += float(s[a:a + 128].astype(np.float32).sum())
print(json.dumps({"growth_kib": peak_kib() - before, "total": total}))
"""


def test_band_reading_holds_a_band_not_the_images(tmp_path):
    """Three 1000-px-wide RGB passes — 16-bit uncompressed, 16-bit deflate, float EXR (ZIP) — 1000
    and then 4000 rows high (22.9 and 91.6 MiB decoded together). Read whole (memory map, decoded
    arrays) the process grows with the height; read by bands, decoded when read or decoded once
    into a temporary file, it does not."""
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    growth, decoded = {}, {}
    for h in (1000, 4000):
        y = np.linspace(0, 1, h, dtype=np.float32)[:, None, None]
        values = np.clip(y * np.linspace(0.2, 0.9, 1000, dtype=np.float32)[None, :, None]
                         + np.random.default_rng(0).normal(0, 0.01, (h, 1000, 3)).astype(np.float32), 0, 1)
        codes = np.rint(values * 65535).astype(np.uint16)
        paths = [tmp_path / f"plain{h}.tif", tmp_path / f"deflate{h}.tif", tmp_path / f"float{h}.exr"]
        tifffile.imwrite(paths[0], codes, photometric="rgb")
        tifffile.imwrite(paths[1], codes, photometric="rgb", compression="zlib", predictor=True, rowsperstrip=16)
        write_exr(paths[2], values, compression="zip")
        decoded[h] = (2 * codes.nbytes + values.nbytes) / 2**10
        totals = {}
        for how in ("bands", "decoded once", "whole"):
            run = subprocess.run([sys.executable, "-c", MEMORY_PROBE, how, *map(str, paths)], capture_output=True,
                                 text=True, check=True, timeout=120, env=env)
            got = json.loads(run.stdout)
            growth[how, h], totals[how] = got["growth_kib"], got["total"]
        assert totals["bands"] == pytest.approx(totals["whole"], rel=1e-9) == totals["decoded once"]
    more = decoded[4000] - decoded[1000]                                          # 68.7 MiB
    assert growth["whole", 4000] - growth["whole", 1000] > 0.9 * more, growth
    assert growth["bands", 4000] - growth["bands", 1000] < 0.05 * more, growth
    assert growth["decoded once", 4000] - growth["decoded once", 1000] < 0.05 * more, growth
