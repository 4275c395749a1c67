"""Hostile image files: header bombs, several pages, bad float values, damaged bytes, odd names.

Every case must end in one ImageError line (or a correct read), never another exception, never an
allocation the header's size would ask for, never a library's own lines on stdout or stderr.
"""

import itertools
import os
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import imagecodecs
import numpy as np
import OpenEXR
import pytest
import tifffile
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from glossscan_core import imageio
from glossscan_core.errors import ImageError
from glossscan_core.imageio import probe_image, probe_layout, read_exr, read_image, write_exr

RNG = np.random.default_rng(11)
HUGE = 60_000  # px a side: 3.6 Gpx, 10.8 GB of 8-bit RGB


def one_line_error(fn, path, match=None) -> str:
    with pytest.raises(ImageError, match=match) as err:
        fn(path)
    message = str(err.value)
    assert "\n" not in message and "\r" not in message, message
    message.encode("utf-8")  # printable on a UTF-8 terminal (no lone surrogates)
    return message


# --------------------------------------------------------------------------- files made by hand
def png_chunk(tag: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))


def png_header_only(width, height, depth=8, colour=2) -> bytes:
    """A PNG with a valid IHDR and no pixel data at all."""
    ihdr = struct.pack(">IIBBBBB", width, height, depth, colour, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + png_chunk(b"IHDR", ihdr) + png_chunk(b"IEND", b"")


def tiff_header_only(width, height, bigtiff=False) -> bytes:
    """A 16-bit RGB TIFF (classic or BigTIFF) whose one strip claims width·height pixels that
    the file does not hold."""
    count = width * height * 6 if bigtiff else min(width * height * 6, 2**32 - 1)
    tags = [(256, 4, width), (257, 4, height), (258, 3, 16), (259, 3, 1), (262, 3, 2),
            (273, 4, 16), (277, 3, 3), (278, 4, height), (279, 16 if bigtiff else 4, count), (284, 3, 1)]
    if bigtiff:
        # values of 8 bytes in place; BitsPerSample 16 for all 3 samples fits as 3 SHORTs
        out = b"II" + struct.pack("<HHHQ", 43, 8, 0, 16) + struct.pack("<Q", len(tags))
        for tag, kind, value in tags:
            n, v = (3, struct.pack("<HHHH", 16, 16, 16, 0)) if tag == 258 else \
                (1, struct.pack("<Q", value) if kind == 16 else struct.pack("<I", value).ljust(8, b"\0")
                 if kind == 4 else struct.pack("<H", value).ljust(8, b"\0"))
            out += struct.pack("<HHQ", tag, kind, n) + v
        return out + struct.pack("<Q", 0)
    out = b"II" + struct.pack("<HI", 42, 8) + struct.pack("<H", len(tags))
    after_ifd = 8 + 2 + 12 * len(tags) + 4
    for tag, kind, value in tags:
        if tag == 258:  # 3 SHORTs do not fit in 4 bytes: stored after the IFD
            out += struct.pack("<HHII", tag, kind, 3, after_ifd)
        else:
            v = struct.pack("<I", value) if kind == 4 else struct.pack("<H", value).ljust(4, b"\0")
            out += struct.pack("<HHI", tag, kind, 1) + v
    return out + struct.pack("<I", 0) + struct.pack("<HHH", 16, 16, 16)


def exr_with_windows(path, data=None, display=None) -> None:
    """A valid 4 × 3 px EXR with its data or display window (x0, y0, x1, y1) replaced."""
    write_exr(path, np.full((3, 4, 3), 0.5, np.float32))
    raw = path.read_bytes()
    for key, box in (("dataWindow", data), ("displayWindow", display)):
        if box is not None:
            at = raw.index(key.encode() + b"\0box2i\0") + len(key) + 7 + 4
            raw = raw[:at] + struct.pack("<4i", *box) + raw[at + 16:]
    path.write_bytes(raw)


# --------------------------------------------------------------------------- decompression bombs
@pytest.mark.parametrize("name,make", [
    ("bomb.png", lambda: png_header_only(HUGE, HUGE)),
    ("bomb16.png", lambda: png_header_only(HUGE, HUGE, 16, 6)),
    ("bomb.tif", lambda: tiff_header_only(HUGE, HUGE)),
    ("bomb_big.tif", lambda: tiff_header_only(200_000, 200_000, bigtiff=True)),
])
def test_header_bombs_refused_from_the_header(tmp_path, name, make):
    path = tmp_path / name
    path.write_bytes(make())
    for fn in (read_image, probe_image):
        message = one_line_error(fn, path, "above the pixel budget")
        assert name in message and "Mpx" in message and "GLOSSSCAN_MAX_PIXELS" in message


@pytest.mark.parametrize("window", ["data", "display"])
def test_exr_window_bombs(tmp_path, window):
    path = tmp_path / "bomb.exr"
    box = (0, 0, HUGE - 1, HUGE - 1)
    exr_with_windows(path, **{window: box})
    for fn in (read_image, probe_image, read_exr):
        message = one_line_error(fn, path, "above the pixel budget")
        assert f"EXR {window} window of {HUGE} × {HUGE} px" in message
    exr_with_windows(path, data=(5, 5, 4, 4))  # x1 < x0: an empty window
    one_line_error(read_image, path, "is empty")


def test_real_png_bomb_and_the_budget_variable(tmp_path, monkeypatch):
    """A 2000² PNG of zeros (a few kB) against a 1 Mpx budget; raising the budget reads it."""
    path = tmp_path / "zeros.png"
    path.write_bytes(imagecodecs.png_encode(np.zeros((2000, 2000), np.uint8)))
    assert path.stat().st_size < 50_000
    monkeypatch.setenv("GLOSSSCAN_MAX_PIXELS", "1e6")
    message = one_line_error(read_image, path, r"PNG of 2000 × 2000 px \(4 Mpx\) is above the pixel budget of 1 Mpx")
    assert "GLOSSSCAN_MAX_PIXELS=" in message
    monkeypatch.setenv("GLOSSSCAN_MAX_PIXELS", "4000000")
    assert read_image(path).shape == (2000, 2000, 1)
    for bad in ("lots", "-5", "0", "nan", "inf"):
        monkeypatch.setenv("GLOSSSCAN_MAX_PIXELS", bad)
        one_line_error(read_image, path, "GLOSSSCAN_MAX_PIXELS=.* is not a positive number")
    monkeypatch.delenv("GLOSSSCAN_MAX_PIXELS")
    assert imageio.max_pixels() == imageio.MAX_PIXELS == 400_000_000


SMALL_BOMB = 15_000  # px a side: 225 Mpx, within the budget, 1.35 GB as 16-bit RGB


@pytest.mark.parametrize("name,make", [
    ("cut.png", lambda: png_header_only(SMALL_BOMB, SMALL_BOMB, 16, 2)),
    ("cut.tif", lambda: tiff_header_only(SMALL_BOMB, SMALL_BOMB)),
    ("cut_big.tif", lambda: tiff_header_only(SMALL_BOMB, SMALL_BOMB, bigtiff=True)),
])
def test_headers_within_budget_but_without_the_data(tmp_path, name, make):
    """A header within the budget whose file cannot hold its pixels, even at the codec's best
    ratio, is refused before the decoder allocates them."""
    path = tmp_path / name
    path.write_bytes(make())
    one_line_error(read_image, path, f"{name}: its header asks for 1.35e\\+03 MB of pixels, more than "
                   "the file's .* bytes of data can hold; the file is truncated")


def test_exr_data_window_within_budget_but_without_the_data(tmp_path):
    path = tmp_path / "cut.exr"
    exr_with_windows(path, data=(0, 0, SMALL_BOMB - 1, SMALL_BOMB - 1),
                     display=(0, 0, SMALL_BOMB - 1, SMALL_BOMB - 1))
    for fn in (read_image, probe_image, read_exr):
        one_line_error(fn, path, "its header asks for 2.7e\\+03 MB of pixels")


def test_bombs_allocate_nothing(tmp_path):
    """In a child whose address space is capped at what it had plus 1 GiB, every bomb is refused
    with an ImageError, not a MemoryError: nothing near the header's size is ever allocated."""
    (tmp_path / "a.png").write_bytes(png_header_only(HUGE, HUGE, 16, 2))
    (tmp_path / "b.tif").write_bytes(tiff_header_only(HUGE, HUGE))
    (tmp_path / "c.tif").write_bytes(tiff_header_only(HUGE, HUGE, bigtiff=True))
    exr_with_windows(tmp_path / "d.exr", data=(0, 0, HUGE - 1, HUGE - 1))
    (tmp_path / "e.png").write_bytes(png_header_only(SMALL_BOMB, SMALL_BOMB, 16, 2))
    (tmp_path / "f.tif").write_bytes(tiff_header_only(SMALL_BOMB, SMALL_BOMB))
    exr_with_windows(tmp_path / "g.exr", data=(0, 0, SMALL_BOMB - 1, SMALL_BOMB - 1))
    code = f"""
import resource, sys
from glossscan_core.imageio import read_image, read_exr
from glossscan_core.errors import ImageError
used = int(open('/proc/self/statm').read().split()[0]) * resource.getpagesize()
resource.setrlimit(resource.RLIMIT_AS, (used + (1 << 30), resource.RLIM_INFINITY))
for name in ('a.png', 'b.tif', 'c.tif', 'd.exr', 'e.png', 'f.tif', 'g.exr'):
    for fn in (read_image, read_exr) if name.endswith('.exr') else (read_image,):
        try:
            fn({str(tmp_path)!r} + '/' + name)
        except ImageError as exc:
            assert 'pixel budget' in str(exc) or 'is truncated' in str(exc), exc
        else:
            sys.exit('read ' + name)
print('refused')
"""
    env = {**os.environ, "PYTHONPATH": str(Path(imageio.__file__).parents[1])}
    env.pop("GLOSSSCAN_MAX_PIXELS", None)
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert run.returncode == 0 and run.stdout.strip() == "refused", run.stderr[-2000:]


# --------------------------------------------------------------------------- pages and parts
def test_multi_page_tiff_refused(tmp_path):
    data = RNG.integers(0, 65535, (6, 5, 3)).astype(np.uint16)
    with tifffile.TiffWriter(tmp_path / "pages.tif") as tif:
        for _ in range(3):
            tif.write(data, photometric="rgb")
    for fn in (read_image, probe_image):
        message = one_line_error(fn, tmp_path / "pages.tif", "TIFF with 3 pages")
        assert "pages.tif" in message and "each pass as its own file" in message
    # a reduced-resolution preview after the image is not a second pass
    with tifffile.TiffWriter(tmp_path / "thumb.tif") as tif:
        tif.write(data, photometric="rgb")
        tif.write(data[::2, ::2], photometric="rgb", subfiletype=1)
    np.testing.assert_array_equal(read_image(tmp_path / "thumb.tif").array, data)


def test_multi_part_exr_refused_for_passes(tmp_path):
    parts = [OpenEXR.Part({"type": OpenEXR.scanlineimage}, {"Y": np.full((3, 4), v, np.float32)}, name=f"p{v}")
             for v in (1, 2)]
    OpenEXR.File(parts).write(str(tmp_path / "two.exr"))
    for fn in (read_image, probe_image):
        one_line_error(fn, tmp_path / "two.exr", "EXR with 2 parts")
    arr, names = read_exr(tmp_path / "two.exr", part=1)  # read_exr names its part
    assert names == ["Y"] and (arr == 2).all()
    one_line_error(lambda p: read_exr(p, part=2), tmp_path / "two.exr", "2 part")


# --------------------------------------------------------------------------- float values
@pytest.mark.parametrize("kind", ["exr", "tif"])
def test_float_values_that_are_not_a_scan(tmp_path, kind):
    def save(name, values):
        path = tmp_path / f"{name}.{kind}"
        if kind == "exr":
            write_exr(path, values)
        else:  # uncompressed float TIFF: read memory-mapped, checked as it is read
            tifffile.imwrite(path, values.astype(np.float32), photometric="rgb")
        return path

    base = RNG.uniform(0.0, 0.9, (8, 6, 3)).astype(np.float32)
    noisy = base.copy()
    noisy[0, 0, 0] = -0.009  # dark-subtraction noise, within 1 % of full scale
    np.testing.assert_array_equal(read_image(save("noisy", noisy)).array, noisy)

    neg = base.copy()
    neg[1, 2, 0], neg[3, 3, 1] = -0.05, -0.2
    message = one_line_error(read_image, save("neg", neg), "2 of 48 pixels hold negative values down to -0.2")
    assert f"neg.{kind}" in message

    raw = base * 60000  # raw levels: the allowance scales with the full scale
    raw[0, 1, 2] = -300.0
    assert read_image(save("raw", raw)).array.min() == -300.0

    big = base.copy()
    big[4, 4, 2] = 1e30
    one_line_error(read_image, save("big", big), r"1 of 48 pixels hold values above 1e\+06 \(largest 1e\+30\)")

    for value in (np.inf, -np.inf, np.nan):
        bad = base.copy()
        bad[2, 1, 1] = value
        one_line_error(read_image, save("nonfinite", bad), "1 of 48 pixels hold non-finite")
    assert probe_image(save("nonfinite", bad)) == (8, 6, 3)  # only the pixels show it


def test_memory_mapped_float_tiff_stays_mapped(tmp_path):
    data = RNG.uniform(0, 1, (16, 12, 3)).astype(np.float32)
    tifffile.imwrite(tmp_path / "m.tif", data, photometric="rgb")
    base = read_image(tmp_path / "m.tif").array
    while base is not None and not isinstance(base, np.memmap):
        base = base.base
    assert isinstance(base, np.memmap)


# --------------------------------------------------------------------------- hostile names
def hostile_paths(tmp_path):
    (tmp_path / "loop_a.png").symlink_to(tmp_path / "loop_b.png")
    (tmp_path / "loop_b.png").symlink_to(tmp_path / "loop_a.png")
    (tmp_path / "folder.png").mkdir()
    os.mkfifo(tmp_path / "fifo.png")
    (tmp_path / "device.png").symlink_to("/dev/zero")
    (tmp_path / "dangling.tif").symlink_to(tmp_path / "nowhere.tif")
    (tmp_path / "plain.png").write_bytes(b"x")
    return {
        "NUL": (tmp_path / "a\0b.png", "NUL byte"),
        "surrogate": (tmp_path / "a\ud800.png", "lone surrogate"),
        "loop": (tmp_path / "loop_a.png", "loop of symbolic links"),
        "long": (tmp_path / ("x" * 300 + ".png"), "too long"),
        "very long": (tmp_path / (("d" * 200 + "/") * 30) / "a.png", "too long"),
        "folder": (tmp_path / "folder.png", "is a folder"),
        "fifo": (tmp_path / "fifo.png", "not a regular file"),
        "device": (tmp_path / "device.png", "not a regular file"),
        "dangling": (tmp_path / "dangling.tif", "not found"),
        "below a file": (tmp_path / "plain.png" / "a.png", "a folder in the path is a file"),
        "newline": (tmp_path / "a\nb.exr", "not found"),
    }


@pytest.mark.parametrize("case", ["NUL", "surrogate", "loop", "long", "very long", "folder", "fifo",
                                  "device", "dangling", "below a file", "newline"])
def test_hostile_file_names(tmp_path, case):
    path, phrase = hostile_paths(tmp_path)[case]
    for fn in (read_image, probe_image, probe_layout, read_exr):
        message = one_line_error(fn, path, phrase)
        assert len(message) < 400, message


def test_undecodable_but_legal_name_is_read(tmp_path):
    """A name with bytes that are not UTF-8 (a surrogate-escaped str) is a real file name."""
    name = os.fsdecode(b"scan_\xff.png")
    (tmp_path / name).write_bytes(imagecodecs.png_encode(np.zeros((3, 4), np.uint8)))
    assert read_image(tmp_path / name).shape == (3, 4, 1)
    (tmp_path / name).write_bytes(b"junk" * 10)
    assert "scan_\\udcff.png" in one_line_error(read_image, tmp_path / name)


# --------------------------------------------------------------------------- damaged bytes
def _valid_files() -> dict[str, bytes]:
    """Small valid files of every kind the reader takes."""
    import tempfile
    codes = RNG.integers(0, 65536, (10, 7, 3)).astype(np.uint16)
    floats = (codes / 65535.0).astype(np.float32)
    out = {"8.png": imagecodecs.png_encode((codes >> 8).astype(np.uint8)),
           "16.png": imagecodecs.png_encode(codes)}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        tifffile.imwrite(tmp / "a", (codes >> 8).astype(np.uint8), photometric="rgb")
        out["8.tif"] = (tmp / "a").read_bytes()
        tifffile.imwrite(tmp / "a", codes, photometric="rgb", compression="zlib", rowsperstrip=4)
        out["16z.tif"] = (tmp / "a").read_bytes()
        tifffile.imwrite(tmp / "a", floats, photometric="rgb")
        out["32f.tif"] = (tmp / "a").read_bytes()
        write_exr(tmp / "a.exr", floats)
        out["zip.exr"] = (tmp / "a.exr").read_bytes()
        write_exr(tmp / "a.exr", floats, compression="none", half=True)
        out["half.exr"] = (tmp / "a.exr").read_bytes()
        tiles = OpenEXR.TileDescription()
        tiles.xSize = tiles.ySize = 4
        OpenEXR.File({"type": OpenEXR.tiledimage, "tiles": tiles, "compression": OpenEXR.PIZ_COMPRESSION},
                     {"Y": floats[..., 0]}).write(str(tmp / "a.exr"))
        out["tiled.exr"] = (tmp / "a.exr").read_bytes()
    return out


VALID = _valid_files()
SERIAL = itertools.count()


@st.composite
def damaged(draw):
    name = draw(st.sampled_from(sorted(VALID)))
    data = bytearray(VALID[name])
    if draw(st.booleans()):
        data = data[:draw(st.integers(0, len(data) - 1))]
    else:
        for _ in range(draw(st.integers(1, 6))):
            # bias toward the header, where a flipped byte changes the most
            at = draw(st.one_of(st.integers(0, min(400, len(data) - 1)), st.integers(0, len(data) - 1)))
            data[at] = draw(st.integers(0, 255))
    return name, bytes(data)


@settings(derandomize=True, max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(damaged())
def test_damaged_files_give_image_error_or_good_pixels(tmp_path, capfd, case):
    name, data = case
    path = tmp_path / f"damaged_{next(SERIAL)}_{name}"  # a new file: an earlier one may still be mapped
    path.write_bytes(data)
    try:
        img = read_image(path)
        pixels = np.array(img.array)  # touch every pixel (memory-mapped files too)
    except ImageError as exc:
        assert "\n" not in str(exc) and path.name in str(exc), str(exc)
    else:
        h, w, c, is_float = probe_layout(path)
        assert pixels.shape == (h, w, c) and is_float == (pixels.dtype == np.float32)
        if is_float:
            assert np.isfinite(pixels).all() and pixels.max() <= imageio.FLOAT_CEILING
    out, err = capfd.readouterr()
    assert out == "" and err == "", (out, err)


@pytest.mark.parametrize("name", ["zip.exr", "half.exr", "tiled.exr"])
def test_truncated_exr_is_an_error_not_zeros(tmp_path, capfd, name):
    """OpenEXR's bindings warn and hand back blank pixels for a cut file; its C library prints
    its own lines: the reader turns both into one ImageError and keeps the terminal clean."""
    data = VALID[name]
    path = tmp_path / name
    path.write_bytes(data[: len(data) - 20])
    assert probe_image(path)[:2] == (10, 7)  # the header is intact
    for fn in (read_image, read_exr):
        one_line_error(fn, path, f"{name}: cannot read the EXR file .*corrupt or truncated")
    assert capfd.readouterr() == ("", "")


def test_damaged_ancillary_png_chunk_is_skipped_quietly(tmp_path, capfd):
    """libpng skips an ancillary chunk whose CRC is wrong and prints a warning on stderr: the
    pixels are whole, so the file is read, and nothing is printed."""
    codes = RNG.integers(0, 256, (5, 4, 3)).astype(np.uint8)
    good = imagecodecs.png_encode(codes)
    text = png_chunk(b"tEXt", b"Comment\0scan")
    text = text[:-4] + bytes(4)  # wrong CRC
    (tmp_path / "a.png").write_bytes(good[:33] + text + good[33:])
    np.testing.assert_array_equal(read_image(tmp_path / "a.png").array, codes)
    assert capfd.readouterr() == ("", "")
