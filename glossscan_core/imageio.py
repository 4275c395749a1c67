"""Image files: reading scanner passes, probing headers, writing maps atomically.

Supported inputs are 8/16-bit PNG, 8/16-bit integer or float TIFF and float (half or
full) OpenEXR. Arrays are always (height, width, channels), row 0 at the top of the image
(the sheet frame's +y end, docs/conventions.md). Integer files keep their native dtype so that a
pass costs its file size in memory; callers divide by :attr:`RawImage.max_code`.

Readers check the header before decoding (size against the pixel budget :func:`max_pixels`, one
page or part, supported kinds), then the float values as they are read; every problem, damaged
bytes and impossible file names included, is one :class:`ImageError` line naming the file
(docs/session-format.md, "Image files the reader accepts").

Every writer is atomic: the data go to a hidden temporary file in the target's folder,
are flushed and fsynced, then renamed over the target with :func:`os.replace`, so a
reader (or a crash) never sees half a file.
"""

from __future__ import annotations

import contextlib
import errno
import io
import logging
import math
import os
import secrets
import stat
import struct
import sys
import tempfile
import threading
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Mapping, Sequence

import imagecodecs
import numpy as np
import OpenEXR
import tifffile

from .errors import ImageError, printable

__all__ = [
    "RawImage", "read_image", "probe_image", "probe_layout", "max_pixels", "atomic_write_bytes",
    "atomic_write_text", "write_exr", "read_exr", "write_png16", "write_png8", "png_text", "SUPPORTED_EXTENSIONS",
]

SUPPORTED_EXTENSIONS = (".png", ".tif", ".tiff", ".exr")
_MAX_CODE = {np.dtype(np.uint8): 255, np.dtype(np.uint16): 65535}
_FLOATS = (np.dtype(np.float16), np.dtype(np.float32), np.dtype(np.float64))
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# PNG colour type -> (samples per pixel, name); type 3 (palette) is refused.
_PNG_COLOUR = {0: (1, "grey"), 2: (3, "RGB"), 4: (2, "grey+alpha"), 6: (4, "RGBA")}
# Standard EXR header attributes that write_exr sets itself.
_EXR_RESERVED = {"channels", "compression", "dataWindow", "displayWindow", "lineOrder",
                 "pixelAspectRatio", "screenWindowCenter", "screenWindowWidth", "type",
                 "tiles", "name", "version", "chunkCount"}
_EXR_ORDER_ATTR = "glossscan.channels"  # comma-joined channel order (EXR sorts names)


def _threads() -> int:
    return os.cpu_count() or 1


@dataclass(frozen=True)
class RawImage:
    """Pixels of one image file as stored.

    Attributes
    ----------
    array : (H, W, C) ndarray, dtype uint8, uint16 or float32 (half and double become
        float32). Grey files have C = 1; an alpha channel is dropped.
    max_code : 255 or 65535 for integer files (the code of full scale), None for float.
    path : the file read.
    """

    array: np.ndarray
    max_code: int | None
    path: Path

    @property
    def shape(self) -> tuple[int, int, int]:
        """(height, width, channels) in pixels."""
        return self.array.shape  # type: ignore[return-value]


# --------------------------------------------------------------------------- reading
MAX_PIXELS = 400_000_000
"""Default pixel budget of one image (width × height): A3 at 1200 dpi is ≈ 140 Mpx. A file whose
header claims more is refused before any pixel is decoded; ``GLOSSSCAN_MAX_PIXELS`` overrides it."""
MAX_PIXELS_ENV = "GLOSSSCAN_MAX_PIXELS"
FLOAT_CEILING = 1e6
"""Largest value accepted in a float pass: a scan holds reflectance-scale values (≈ 0–1) or raw
levels (up to 65535); anything above is not a scan."""
NEGATIVE_ALLOWANCE = 0.01
"""Float passes may dip below 0 by this fraction of their full scale (the largest value, or 1 if
that is smaller): noise around a subtracted dark level. Anything lower is refused."""
_MAX_TIFF_PREVIEWS = 8      # reduced-resolution pages (thumbnails) tolerated after the image
_EXR_MAGIC = b"\x76\x2f\x31\x01"
_EXR_TYPES = {0: "uint", 1: "half", 2: "float"}
_EXR_NOISE = ("Warning: Exception raised reading pixel data", "EXR_ERR_")
# Most bytes a codec can unpack from one stored byte (deflate's limit is 1032; LZW's, with its
# 4096-entry table, < 3000; PackBits' and EXR RLE's 64; PXR24 stores 3 bytes of a float's 4 before
# deflate). A header asking for more than that times the file's bytes is refused before decoding.
_DEFLATE = 1100
_TIFF_RATIO = {1: 1, 5: 3000, 8: _DEFLATE, 32946: _DEFLATE, 32773: 64}
_EXR_RATIO = {0: 1, 1: 64, 2: _DEFLATE, 3: _DEFLATE, 5: _DEFLATE * 4 / 3}

# tifffile reports damaged tags through logging; without a handler Python prints them on stderr
# before our one-line error. Read problems still raise (and become ImageError).
logging.getLogger("tifffile").addHandler(logging.NullHandler())


def max_pixels() -> int:
    """The pixel budget per image: ``GLOSSSCAN_MAX_PIXELS`` if set (a positive number, e.g.
    1e9), else :data:`MAX_PIXELS`."""
    raw = os.environ.get(MAX_PIXELS_ENV, "").strip()
    if not raw:
        return MAX_PIXELS
    try:
        value = float(raw.replace("_", ""))
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value >= 1):
        raise ImageError(f"{MAX_PIXELS_ENV}={printable(raw, 200)!r} is not a positive number of pixels; "
                         "set it to e.g. 1000000000 or unset it")
    return int(value)


def _reason(exc: BaseException) -> str:
    """A library's exception as one short line."""
    text = " ".join(str(exc).split())
    text = printable(text, 200)
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _os_problem(exc: OSError) -> str:
    """What an OSError from stat or open means for the user, one line."""
    code = exc.errno
    if code == errno.ENOENT:
        return "image file not found; check the file name and folder"
    if code == errno.ELOOP:
        return "the path is a loop of symbolic links; point the link at the image file"
    if code == errno.ENAMETOOLONG:
        return "the file name is too long for the file system; shorten it"
    if code == errno.ENOTDIR:
        return "a folder in the path is a file; check the path"
    if code in (errno.EACCES, errno.EPERM):
        return "permission denied; make the file readable"
    return f"cannot access the file ({printable(exc.strerror or exc, 200)}); check the path"


def _regular_file(path) -> Path:
    """``path`` as a Path after checking that it names an existing regular file (symbolic links
    followed); any problem, including an impossible name, is one ImageError line."""
    p = Path(path)
    name = str(p)
    if "\x00" in name:
        raise ImageError(f"{printable(p, 200)}: the file name contains a NUL byte; rename the file")
    try:
        os.fsencode(name)
    except UnicodeEncodeError:
        raise ImageError(f"{printable(p, 200)}: the file name is not valid text (a lone surrogate); "
                         "rename the file") from None
    try:
        st = os.stat(p)
    except OSError as exc:
        raise ImageError(f"{printable(p, 200)}: {_os_problem(exc)}") from None
    if stat.S_ISDIR(st.st_mode):
        raise ImageError(f"{printable(p, 200)}: is a folder, not an image file; name the image inside it")
    if not stat.S_ISREG(st.st_mode):
        raise ImageError(f"{printable(p, 200)}: is not a regular file (a FIFO, device or socket); "
                         "copy the image into an ordinary file")
    return p


def _check_file(path) -> tuple[Path, str]:
    """The path and its lower-case extension, after checking the type and that the file exists."""
    p = Path(path)
    ext = p.suffix.lower()
    if ext not in SUPPORTED_EXTENSIONS:
        raise ImageError(f"{printable(p, 200)}: unsupported file type '{printable(p.suffix, 200)}'; "
                         f"save the image as {', '.join(SUPPORTED_EXTENSIONS)}")
    return _regular_file(p), ext


def _check_size(p: Path, height: int, width: int, what: str = "image") -> None:
    """Refuse an empty image, or one above the pixel budget, from the size in its header."""
    if height <= 0 or width <= 0:
        raise ImageError(f"{printable(p, 200)}: {what} of size {width} × {height} px is empty; "
                         "the file is corrupt")
    budget = max_pixels()
    if height * width > budget:
        raise ImageError(
            f"{printable(p, 200)}: {what} of {width} × {height} px ({height * width / 1e6:.0f} Mpx) is above "
            f"the pixel budget of {budget / 1e6:g} Mpx per image; if the scan is real, raise the "
            f"budget with {MAX_PIXELS_ENV}=<pixels>")


def _check_room(p: Path, stored: int, raw: int, ratio: float | None) -> None:
    """Refuse a header whose pixels (``raw`` bytes) cannot come out of the ``stored`` bytes the
    file holds even at the codec's best ratio: a cut file or a damaged size, found before the
    decoder allocates its output. Codecs without a known ratio (None) are not checked."""
    if ratio is not None and raw > ratio * stored + 65536:
        raise ImageError(f"{printable(p, 200)}: its header asks for {raw / 1e6:.3g} MB of pixels, more than the "
                         f"file's {stored} bytes of data can hold; the file is truncated or its header "
                         "is corrupt")


def _drop_alpha(c: int) -> int:
    """Colour channels kept from c stored samples (grey+alpha -> 1, RGBA -> 3)."""
    return {2: 1, 4: 3}.get(c, c)


# PNG ------------------------------------------------------------------------------------------
def _png_header(p: Path, f) -> tuple[int, int, int, int]:
    """Parse the IHDR chunk of the PNG open as ``f``: (height, width, stored samples, bit depth);
    refuse what we do not read, sizes above the pixel budget and files too small for their size."""
    head = f.read(29)
    if len(head) < 29 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise ImageError(f"{printable(p, 200)}: not a PNG file (bad signature or IHDR chunk); the file is corrupt")
    width, height, depth, colour = struct.unpack(">IIBB", head[16:26])
    if colour not in _PNG_COLOUR:
        raise ImageError(f"{printable(p, 200)}: PNG colour type {colour} (palette or invalid) is not supported; "
                         "save as grey or RGB, 8 or 16 bits")
    if depth not in (8, 16):
        raise ImageError(f"{printable(p, 200)}: {depth}-bit PNG is not supported; save as 8- or 16-bit grey or RGB")
    _check_size(p, height, width, "PNG")
    samples = _PNG_COLOUR[colour][0]
    _check_room(p, os.fstat(f.fileno()).st_size, height * (1 + (width * samples * depth + 7) // 8), _DEFLATE)
    return height, width, samples, depth


# TIFF -----------------------------------------------------------------------------------------
def _tiff_page(p: Path, tif: tifffile.TiffFile):
    """The one image of a TIFF file, its axes and shape, after refusing several pages, sizes above
    the budget, photometrics and dtypes we cannot calibrate: all from the tags, nothing decoded."""
    page = tif.pages.first
    depth = int(getattr(page, "imagedepth", 1) or 1)
    _check_size(p, int(page.imagelength) * depth, int(page.imagewidth), "TIFF image")
    count = len(tif.pages)
    if count > 1:
        extra = count - 1 > _MAX_TIFF_PREVIEWS or any(
            not int(getattr(tif.pages[i], "subfiletype", 0)) & 1 for i in range(1, count))
        if extra:
            raise ImageError(f"{printable(p, 200)}: TIFF with {count} pages; GlossScan reads one image per "
                             "file: save each pass as its own file")
    if depth != 1:
        raise ImageError(f"{printable(p, 200)}: TIFF with an image depth of {depth} is not a single 2-D image")
    dtype = np.dtype(page.dtype) if page.dtype is not None else None
    if dtype not in _MAX_CODE and dtype not in _FLOATS:
        what = "1-bit" if dtype == np.bool_ else f"{page.bitspersample}-bit {dtype}"
        raise ImageError(f"{printable(p, 200)}: {what} TIFF samples are not supported; "
                         "save as 8/16-bit unsigned integer or float")
    photometric = int(page.photometric)
    if photometric not in (1, 2, 6):  # MINISBLACK, RGB, YCBCR (decoded to RGB)
        raise ImageError(f"{printable(p, 200)}: TIFF photometric {page.photometric!r} (e.g. palette, CMYK, "
                         "min-is-white) is not supported; save as grey or RGB")
    size = tif.filehandle.size
    offsets = np.asarray(page.dataoffsets, np.int64)
    counts = np.asarray(page.databytecounts, np.int64)
    if offsets.shape != counts.shape:
        raise ImageError(f"{printable(p, 200)}: TIFF strip offsets and byte counts disagree; the file is corrupt")
    stored = int(np.clip(np.minimum(counts, size - offsets), 0, None).sum())
    _check_room(p, stored, int(np.prod(page.shape, dtype=np.int64)) * dtype.itemsize,
                _TIFF_RATIO.get(int(page.compression)))
    axes, shape = page.axes, page.shape
    if set(axes) - set("YXS") or len(axes) != len(shape):
        raise ImageError(f"{printable(p, 200)}: TIFF page with axes {axes!r} is not a single 2-D image")
    dims = dict(zip(axes, shape))
    if dims.get("S", 1) not in (1, 2, 3, 4) or (dims["Y"], dims["X"]) != (page.imagelength, page.imagewidth):
        raise ImageError(f"{printable(p, 200)}: TIFF image of shape {shape} is not grey or RGB")
    return page, axes, dims


# EXR ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _ExrPart:
    """What the header of one EXR part says: data window size, channels (name -> (type, x/y
    sampling))."""

    height: int
    width: int
    channels: dict


class _ExrReader:
    """Reads EXR header fields from a file object, refusing anything that runs past the file."""

    def __init__(self, p: Path, f):
        self.p, self.f = p, f

    def corrupt(self, what: str) -> ImageError:
        return ImageError(f"{printable(self.p, 200)}: cannot read the EXR file: its header is corrupt ({what}); "
                          "the file is damaged or truncated")

    def take(self, n: int) -> bytes:
        data = self.f.read(n)
        if len(data) != n:
            raise self.corrupt("it ends inside the header")
        return data

    def cstr(self, limit: int = 256) -> bytes:
        out = bytearray()
        while (c := self.take(1)) != b"\x00":
            out += c
            if len(out) >= limit:
                raise self.corrupt("a name is not terminated")
        return bytes(out)


def _exr_header(p: Path) -> list[_ExrPart]:
    """Parse the headers of an EXR file (every part) without OpenEXR: sizes, channels and
    kinds from O(header) bytes, so that bombs and damaged headers are refused before decoding."""
    try:
        size = os.stat(p).st_size
        with open(p, "rb") as f:
            r = _ExrReader(p, f)
            head = f.read(8)
            if len(head) < 8 or head[:4] != _EXR_MAGIC:
                raise ImageError(f"{printable(p, 200)}: cannot read the EXR file: not an OpenEXR file (bad magic "
                                 "number); the file is corrupt")
            flags = int.from_bytes(head[4:8], "little")
            if flags & 0x800:
                raise ImageError(f"{printable(p, 200)}: deep EXR images are not supported; save a flat image")
            parts, count = [], 0
            while True:
                attrs = {}
                while name := r.cstr():
                    count += 1
                    if count > 10_000:  # a real header has a few dozen
                        raise r.corrupt("too many attributes")
                    kind = r.cstr()
                    n = int.from_bytes(r.take(4), "little", signed=True)
                    if n < 0 or f.tell() + n > size:
                        raise r.corrupt(f"attribute {printable(name.decode('latin-1'), 200)!r} runs past the end")
                    if name in (b"channels", b"compression", b"dataWindow", b"displayWindow", b"type"):
                        attrs[name.decode()] = (kind, r.take(n))
                    else:
                        f.seek(n, 1)
                parts.append(_exr_part(r, attrs, size))
                if not flags & 0x1000 or f.read(1) in (b"\x00", b""):
                    return parts
                f.seek(-1, 1)
    except OSError as exc:
        raise ImageError(f"{printable(p, 200)}: {_os_problem(exc)}") from None


def _exr_part(r: _ExrReader, attrs: dict, size: int) -> _ExrPart:
    """One part's header fields, checked against the budget and against the file's ``size``."""
    for key in ("channels", "dataWindow", "displayWindow"):
        if key not in attrs:
            raise r.corrupt(f"no {key} attribute")
    kind = attrs.get("type", (b"", b""))[1].rstrip(b"\x00")
    if kind.startswith(b"deep"):
        raise ImageError(f"{printable(r.p, 200)}: deep EXR images are not supported; save a flat image")
    windows = {}
    for key, what in (("dataWindow", "EXR data window"), ("displayWindow", "EXR display window")):
        t, v = attrs[key]
        if t != b"box2i" or len(v) != 16:
            raise r.corrupt(f"{key} is not a box2i")
        x0, y0, x1, y1 = struct.unpack("<4i", v)
        windows[key] = (y1 - y0 + 1, x1 - x0 + 1)
        _check_size(r.p, *windows[key], what)
    t, v = attrs["channels"]
    if t != b"chlist":
        raise r.corrupt("channels is not a chlist")
    channels, i = {}, 0
    while i < len(v) and v[i] != 0:
        end = v.find(b"\x00", i)
        if end < 0 or end + 17 > len(v):
            raise r.corrupt("the channel list is cut")
        ptype, _, xs, ys = struct.unpack("<iB3xii", v[end + 1:end + 17])
        channels[v[i:end].decode("utf-8", "replace")] = (ptype, xs, ys)
        i = end + 17
    if not channels:
        raise r.corrupt("no channels")
    h, w = windows["dataWindow"]
    per_pixel = sum((2 if t == 1 else 4) / max(1, xs * ys) for t, xs, ys in channels.values())
    codec = attrs.get("compression", (b"", b""))[1][:1]
    _check_room(r.p, size, int(h * w * per_pixel), _EXR_RATIO.get(codec[0]) if codec else None)
    return _ExrPart(h, w, channels)


def _exr_channels_ok(p: Path, part: _ExrPart, names: Sequence[str], uint: bool = False) -> None:
    """Refuse channels that OpenEXR would not give as full-size float (or, with ``uint``, also
    unsigned integer) arrays."""
    for n in names:
        ptype, xs, ys = part.channels[n]
        if ptype not in ((0, 1, 2) if uint else (1, 2)):
            raise ImageError(f"{printable(p, 200)}: EXR channel {printable(n, 200)!r} holds {_EXR_TYPES.get(ptype, 'unknown')} "
                             "samples; save the pass as half or float")
        if (xs, ys) != (1, 1):
            raise ImageError(f"{printable(p, 200)}: EXR channel {printable(n, 200)!r} is subsampled ({xs} × {ys}); "
                             "save every channel at full resolution")


_NATIVE_LOCK = threading.Lock()


@contextlib.contextmanager
def _library_output(markers: Sequence[str]) -> Iterator[list[str]]:
    """Capture what decoders print while the body runs: Python's stdout (OpenEXR's bindings warn
    there) and file descriptor 2 (libpng's and OpenEXR's C code print there). Lines holding one of
    ``markers`` are the decoder's and are kept in the yielded list; other lines (other threads)
    go on to the stream they were written to when the body ends."""
    found: list[str] = []
    with _NATIVE_LOCK, tempfile.TemporaryFile() as err:
        out = io.StringIO()
        sys.stderr.flush()
        try:
            saved = os.dup(2)
        except OSError:  # no stderr at all: nothing to keep clean
            saved = None
        else:
            os.dup2(err.fileno(), 2)
        try:
            with contextlib.redirect_stdout(out):
                yield found
        finally:
            if saved is not None:
                os.dup2(saved, 2)
                os.close(saved)
            err.seek(0)
            for stream, text in ((sys.stdout, out.getvalue()),
                                 (sys.stderr, err.read().decode("utf-8", "replace"))):
                lines = text.splitlines()
                found += [ln for ln in lines if any(m in ln for m in markers)]
                others = [ln for ln in lines if not any(m in ln for m in markers)]
                if others:
                    print("\n".join(others), file=stream, flush=True)


def _decode_png(data: bytes) -> np.ndarray:
    """Decode PNG bytes; libpng's warnings (a damaged ancillary chunk, skipped) are not printed."""
    with _library_output(("PNG warning", "libpng warning")):
        return imagecodecs.png_decode(data)


def _decode_exr(p: Path, part_index: int, part: _ExrPart):
    """Decode one part of an EXR file with OpenEXR, its channels separate.

    The bindings print a warning and go on when pixel data cannot be read, and the C library
    prints its own error lines: both are captured (:func:`_library_output`) and become one
    ImageError."""
    failure = None
    with _library_output(_EXR_NOISE) as noise:
        try:
            exr = OpenEXR.File(str(p), separate_channels=True, num_threads=_threads())
        except NameError:
            raise
        except Exception as exc:
            failure = exc
    if failure is not None or noise:
        said = _reason(failure) if failure is not None else \
            printable(" ".join(noise[0].split(" - ", 1)[-1].split()), 200)
        raise ImageError(f"{printable(p, 200)}: cannot read the EXR file ({said}); "
                         "the file is corrupt or truncated")
    if part_index >= len(exr.parts):
        raise ImageError(f"{printable(p, 200)}: cannot read part {part_index} of the EXR file; "
                         "the file is corrupt or truncated")
    chans = exr.parts[part_index].channels
    for name, ch in chans.items():
        if ch.pixels is None or ch.pixels.shape != (part.height, part.width):
            raise ImageError(f"{printable(p, 200)}: EXR channel {printable(name, 200)!r} does not fill the data window "
                             f"{part.width} × {part.height} px; the file is corrupt")
    return exr.parts[part_index]


# values ---------------------------------------------------------------------------------------
def _check_floats(p: Path, arr: np.ndarray) -> None:
    """Refuse NaN, infinity, values above :data:`FLOAT_CEILING` and negatives below the noise
    allowance (:data:`NEGATIVE_ALLOWANCE`): two vectorised reductions on the good path, counts
    only when a value is bad."""
    _check_float_bands(p, lambda: (arr,), arr.shape[0] * arr.shape[1])


def _check_float_bands(p: Path, bands, pixels: int) -> None:
    """:func:`_check_floats` of an image given as bands of rows: ``bands()`` yields its (h, W, C)
    float32 bands in turn (called once, and once more to count the bad pixels when one is bad);
    ``pixels`` is the image's pixel count."""
    lo, hi, finite = math.inf, -math.inf, True
    for band in bands():
        band_lo, band_hi = float(band.min()), float(band.max())   # NaN if the band holds one
        finite = finite and math.isfinite(band_lo) and math.isfinite(band_hi)
        lo, hi = min(lo, band_lo), max(hi, band_hi)
    if finite and hi <= FLOAT_CEILING and lo >= -NEGATIVE_ALLOWANCE * max(1.0, hi):
        return

    def count(bad) -> int:
        return sum(int(np.count_nonzero(bad(band))) for band in bands())

    if not finite:
        found = count(lambda a: ~np.isfinite(a).all(axis=2))
        raise ImageError(f"{printable(p, 200)}: {found} of {pixels} pixels hold non-finite values "
                         "(NaN or infinity); re-export the image")
    if hi > FLOAT_CEILING:
        found = count(lambda a: (a > FLOAT_CEILING).any(axis=2))
        raise ImageError(f"{printable(p, 200)}: {found} of {pixels} pixels hold values above {FLOAT_CEILING:g} "
                         f"(largest {hi:.3g}), not the scale of a scan (reflectance ≈ 0–1 or raw "
                         "levels up to 65535); re-export the scan linear and unscaled")
    floor = -NEGATIVE_ALLOWANCE * max(1.0, hi)
    found = count(lambda a: (a < floor).any(axis=2))
    raise ImageError(f"{printable(p, 200)}: {found} of {pixels} pixels hold negative values down to {lo:.3g}, "
                     f"below the noise allowance of {floor:.3g} (1 % of full scale); light cannot be "
                     "negative: re-export without offsets and give the dark frame to the session")


def _to_hwc(p: Path, arr: np.ndarray, axes: str = "") -> np.ndarray:
    """Bring an array to (H, W, C) with the alpha channel dropped and a supported dtype; refuse
    float values that are not a scan's (:func:`_check_floats`)."""
    if axes:
        if "S" not in axes:
            arr, axes = arr[..., None], axes + "S"
        arr = np.moveaxis(arr, [axes.index(a) for a in "YXS"], [0, 1, 2])
    elif arr.ndim == 2:
        arr = arr[..., None]
    if arr.ndim != 3 or arr.shape[2] not in (1, 2, 3, 4):
        raise ImageError(f"{printable(p, 200)}: image of shape {arr.shape} is not grey or RGB")
    if arr.shape[2] in (2, 4):
        arr = arr[..., :-1]
    dtype = arr.dtype
    if dtype.newbyteorder("=") in _FLOATS:   # big-endian floats too
        arr = arr.astype(np.float32, copy=False)
        _check_floats(p, arr)
    elif dtype.newbyteorder("=") in _MAX_CODE:
        arr = arr.astype(dtype.newbyteorder("="), copy=False)
    else:
        raise ImageError(f"{printable(p, 200)}: pixel type {dtype} is not supported; "
                         "use 8/16-bit unsigned integers or float")
    return np.ascontiguousarray(arr)


def _exr_select(p: Path, names: Sequence[str]) -> list[str]:
    """Colour channels of an EXR pass: R, G, B if present, else its one non-alpha channel."""
    if {"R", "G", "B"} <= set(names):
        return ["R", "G", "B"]
    colour = [n for n in names if n != "A"]
    if len(colour) == 1:
        return colour
    raise ImageError(f"{printable(p, 200)}: EXR channels {printable(sorted(names), 200)} are neither R, G, B nor a "
                     "single channel such as Y; save the pass as RGB or one channel")


def _exr_pass(p: Path) -> tuple[_ExrPart, list[str]]:
    """The header of a single-part EXR pass and the channels read from it."""
    parts = _exr_header(p)
    if len(parts) > 1:
        raise ImageError(f"{printable(p, 200)}: EXR with {len(parts)} parts; GlossScan reads one image per "
                         "file: save each pass as its own single-part file")
    names = _exr_select(p, list(parts[0].channels))
    _exr_channels_ok(p, parts[0], names)
    return parts[0], names


def _unexpected(p: Path, exc: Exception, what: str = "the image") -> ImageError:
    """An ImageError for a decoder's or the OS's exception, one line."""
    if isinstance(exc, OSError) and exc.errno is not None:
        return ImageError(f"{printable(p, 200)}: cannot read {what}: {_os_problem(exc)}")
    if isinstance(exc, MemoryError):
        return ImageError(f"{printable(p, 200)}: not enough memory to decode {what}; free memory, or set "
                          f"{MAX_PIXELS_ENV} to refuse images this large")
    return ImageError(f"{printable(p, 200)}: cannot read {what} ({_reason(exc)}); "
                      "the file is corrupt or truncated")


def read_image(path) -> RawImage:
    """Read a PNG, TIFF or EXR image as a :class:`RawImage`.

    The header is checked first (size against :func:`max_pixels`, one page or part, supported
    kinds), then the pixels are decoded; float values are checked as :func:`_check_floats` says.

    Raises
    ------
    ImageError
        The file is missing, unreadable or corrupt, of an unsupported type or pixel type, above
        the pixel budget, holds several pages, or a float file holds values that are not a scan's
        (the message, one line, names the file and the problem).
    """
    p, ext = _check_file(path)
    try:
        if ext == ".png":
            with open(p, "rb") as f:
                h, w, _, _ = _png_header(p, f)
                f.seek(0)
                data = f.read()
            arr = _to_hwc(p, _decode_png(data))
            if arr.shape[:2] != (h, w):
                raise ImageError(f"{printable(p, 200)}: PNG decodes to {arr.shape[1]} × {arr.shape[0]} px but "
                                 f"its header says {w} × {h}; the file is corrupt")
        elif ext == ".exr":
            part, names = _exr_pass(p)
            chans = _decode_exr(p, 0, part).channels
            arr = _to_hwc(p, np.stack([chans[n].pixels for n in names], axis=-1))
        else:
            with tifffile.TiffFile(p) as tif:
                page, axes, _ = _tiff_page(p, tif)
                # an uncompressed file is mapped, not copied: its pages come from the page cache
                # when touched (measured: 0.36 → 0.04 s for a 210 MB A4 pass)
                mapped = page.is_memmappable and page.dtype.isnative
                pixels = tifffile.memmap(p, page=0, mode="r") if mapped else page.asarray(maxworkers=_threads())
                arr = _to_hwc(p, pixels, axes)
    except (ImageError, NameError):   # ours, and a bug of ours, are not the file's fault
        raise
    except Exception as exc:  # decoder errors come in many classes
        raise _unexpected(p, exc) from exc
    return RawImage(arr, _MAX_CODE.get(arr.dtype), p)


def probe_layout(path) -> tuple[int, int, int, bool]:
    """(height, width, channels, is_float) from the file header, without decoding pixels.

    Refuses from the header what :func:`read_image` refuses from it (size above the pixel budget,
    several pages or parts, unsupported kinds)."""
    p, ext = _check_file(path)
    try:
        if ext == ".png":
            with open(p, "rb") as f:
                h, w, c, _ = _png_header(p, f)
            return h, w, _drop_alpha(c), False
        if ext == ".exr":
            part, names = _exr_pass(p)
            return part.height, part.width, len(names), True
        with tifffile.TiffFile(p) as tif:
            page, _, dims = _tiff_page(p, tif)
            return dims["Y"], dims["X"], _drop_alpha(dims.get("S", 1)), page.dtype in _FLOATS
    except (ImageError, NameError):   # ours, and a bug of ours, are not the file's fault
        raise
    except Exception as exc:
        raise _unexpected(p, exc, "the image header") from exc


def is_image_header(head: bytes) -> bool:
    """Whether the first bytes of a file are those of a PNG, TIFF (classic or BigTIFF) or EXR file."""
    return head[:8] == _PNG_SIGNATURE or head[:4] in (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+", _EXR_MAGIC)


def probe_image(path) -> tuple[int, int, int]:
    """(height, width, channels) of an image, read from its header only.

    Channels count colour channels as :func:`read_image` returns them (alpha dropped).
    Raises :class:`ImageError` as :func:`read_image` does (bad float values are only found
    when the pixels are read).
    """
    return probe_layout(path)[:3]


# --------------------------------------------------------------------------- writing
def fsync_dir(folder: Path) -> None:
    """Make the entries of ``folder`` durable (fsync of the directory; a no-op where the OS has none)."""
    if os.name == "posix":
        with contextlib.suppress(OSError):
            fd = os.open(folder, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)


def _fsync_file(path) -> None:
    fd = os.open(path, os.O_RDWR | getattr(os, "O_BINARY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def sync_tree(folder) -> None:
    """fsync every file below ``folder`` (two at a time) and then the folders themselves.

    For outputs written into a temporary folder with ``durable=False`` and published by renaming
    the folder: the kernel writes the files back while the next ones are computed, and one sync
    at the end makes them durable before the rename (measured: the A4 maps' fsyncs, one after
    each file, took ≈ 1.6 s of waiting)."""
    from concurrent.futures import ThreadPoolExecutor
    folder = Path(folder)
    files = [p for p in folder.rglob("*") if p.is_file()]
    with ThreadPoolExecutor(2) as pool:
        list(pool.map(_fsync_file, files))
    for d in sorted({p.parent for p in files} | {folder}, key=lambda d: -len(d.parts)):
        fsync_dir(d)


@contextlib.contextmanager
def _atomic_target(path, suffix: str = ".tmp", durable: bool = True) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; once the body has written it, fsync (unless not
    ``durable``: the caller syncs, see :func:`sync_tree`) and rename it."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}{suffix}")
    try:
        yield tmp
        if durable:
            _fsync_file(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    if durable:
        fsync_dir(path.parent)


def atomic_write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temp file in the same folder, fsync, os.replace)."""
    with _atomic_target(path) as tmp:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
        with os.fdopen(fd, "wb") as f:
            f.write(data)


def atomic_write_text(path, text: str, encoding: str = "utf-8") -> None:
    """Write ``text`` to ``path`` atomically, encoded as ``encoding`` (newlines unchanged)."""
    atomic_write_bytes(path, text.encode(encoding))


EXR_COMPRESSIONS = {"zip": OpenEXR.ZIP_COMPRESSION, "none": OpenEXR.NO_COMPRESSION}


def write_exr(path, array, channels: Sequence[str] | None = None,
              attributes: Mapping[str, str] | None = None, compression: str = "zip", half: bool = False,
              durable: bool = True) -> None:
    """Write a float32 (or, with ``half``, float16) scan-line OpenEXR file atomically.

    Parameters
    ----------
    array : (H, W) or (H, W, C) array, cast to float32.
    channels : channel names, one per C; default "Y" for one channel, "R", "G", "B" for three,
        "R", "G", "B", "A" for four.
    attributes : extra string attributes stored in the header (not the standard ones).
    compression : "zip" (lossless, default) or "none": measured on 6 Mpx scans, ZIP saves only
        ~7 % on noisy float32 maps (albedo, normal) at 10–20× the write time.
    half : store 16-bit floats, for maps that need no more (labels up to 2048 exactly, values in
        [0, 1] to 1/2048): half the bytes, and half the ZIP time.
    durable : fsync before the rename; False leaves it to the caller (:func:`sync_tree`).
    """
    a = np.asarray(array, dtype=np.float16 if half else np.float32)
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or 0 in a.shape:
        raise ValueError(f"write_exr needs an (H, W) or (H, W, C) array, got shape {a.shape}")
    if channels is None:
        channels = {1: ("Y",), 3: ("R", "G", "B"), 4: ("R", "G", "B", "A")}.get(a.shape[2])
        if channels is None:
            raise ValueError(f"write_exr: name the {a.shape[2]} channels (channels=...)")
    channels = list(channels)
    if len(channels) != a.shape[2] or len(set(channels)) != len(channels) or \
            not all(isinstance(n, str) and n and "," not in n for n in channels):
        raise ValueError(f"write_exr: {channels!r} are not {a.shape[2]} distinct, non-empty "
                         "channel names without commas")
    if compression not in EXR_COMPRESSIONS:
        raise ValueError(f"write_exr: compression {compression!r} is not one of {', '.join(EXR_COMPRESSIONS)}")
    header = {"compression": EXR_COMPRESSIONS[compression], "type": OpenEXR.scanlineimage}
    for key, value in (attributes or {}).items():
        if not isinstance(key, str) or not isinstance(value, str):
            raise TypeError(f"write_exr: attribute {key!r}: {value!r} is not a string pair")
        if key in _EXR_RESERVED:
            raise ValueError(f"write_exr: attribute {key!r} is a standard EXR attribute")
        header[key] = value
    header[_EXR_ORDER_ATTR] = ",".join(channels)
    if channels in (["R", "G", "B"], ["R", "G", "B", "A"]):
        # interleaved, the bindings split it (measured: 0.4–0.9 s against 1.2–1.9 s for an A4 map)
        pixels = {"".join(channels): np.ascontiguousarray(a)}
    else:
        pixels = {n: np.ascontiguousarray(a[..., i]) for i, n in enumerate(channels)}
    with _atomic_target(path, ".tmp.exr", durable) as tmp:
        OpenEXR.File(header, pixels, num_threads=_threads()).write(str(tmp))


def read_exr(path, part: int = 0) -> tuple[np.ndarray, list[str]]:
    """Read every channel of one part of an EXR file.

    Returns
    -------
    array : (H, W, C) float32.
    names : channel names in the order written by :func:`write_exr` (its header records it);
        for other files R, G, B, A first, then the rest alphabetically.
    """
    p = _regular_file(path)
    try:
        parts = _exr_header(p)
        if not 0 <= part < len(parts):
            raise ImageError(f"{printable(p, 200)}: the EXR file has {len(parts)} part(s), not a part {part}")
        _exr_channels_ok(p, parts[part], list(parts[part].channels), uint=True)
        decoded = _decode_exr(p, part, parts[part])
        chans = decoded.channels
        names = sorted(chans, key=lambda n: ("RGBA".index(n) if n in ("R", "G", "B", "A") else 4, n))
        order = str(decoded.header.get(_EXR_ORDER_ATTR, "")).split(",")
        if sorted(order) == sorted(names):
            names = order
        arr = np.stack([chans[n].pixels.astype(np.float32, copy=False) for n in names], axis=-1)
    except (ImageError, NameError):   # ours, and a bug of ours, are not the file's fault
        raise
    except Exception as exc:
        raise _unexpected(p, exc, "the EXR file") from exc
    return arr, names


def _codes(array, max_code: int, dtype) -> np.ndarray:
    a = np.asarray(array, dtype=np.float32)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] in (3, 4))) or 0 in a.shape:
        raise ValueError(f"PNG writer needs an (H, W), (H, W, 3) or (H, W, 4) array, got {a.shape}")
    a = np.clip(np.nan_to_num(a, nan=0.0, posinf=1.0, neginf=0.0), 0.0, 1.0)
    return np.rint(a * max_code).astype(dtype)


def _with_text(png: bytes, text: Mapping[str, str] | None) -> bytes:
    """PNG bytes with one tEXt chunk per (Latin-1 key, value) of ``text``, after IHDR."""
    if not text:
        return png
    end_of_ihdr = 8 + 8 + 13 + 4
    chunks = b""
    for key, value in text.items():
        data = key.encode("latin-1") + b"\0" + str(value).encode("latin-1")
        chunks += struct.pack(">I", len(data)) + b"tEXt" + data + struct.pack(">I", zlib.crc32(b"tEXt" + data))
    return png[:end_of_ihdr] + chunks + png[end_of_ihdr:]


def png_text(path) -> dict[str, str]:
    """The tEXt chunks before the image data of a PNG file, {key: value} (Latin-1)."""
    p = _regular_file(path)
    text = {}
    try:
        with open(p, "rb") as f:
            if f.read(8) != _PNG_SIGNATURE:
                raise ImageError(f"{printable(p, 200)}: not a PNG file (bad signature); the file is corrupt")
            while True:
                head = f.read(8)
                if len(head) < 8:
                    break
                length, kind = struct.unpack(">I4s", head)
                if kind in (b"IDAT", b"IEND"):
                    break
                data = f.read(length)
                f.seek(4, os.SEEK_CUR)
                if kind == b"tEXt" and b"\0" in data:
                    key, value = data.split(b"\0", 1)
                    text[key.decode("latin-1")] = value.decode("latin-1")
    except OSError as exc:
        raise ImageError(f"{printable(p, 200)}: {_os_problem(exc)}") from exc
    return text


def write_png16(path, array, level: int = 3, text: Mapping[str, str] | None = None) -> None:
    """Write values in [0, 1] (clipped; NaN -> 0) as a 16-bit PNG, code = round(v * 65535), atomically;
    ``text`` {key: value} goes into tEXt chunks (:func:`png_text` reads them back)."""
    atomic_write_bytes(path, _with_text(imagecodecs.png_encode(_codes(array, 65535, np.uint16), level=level), text))


def write_png8(path, array, level: int = 3) -> None:
    """Write values in [0, 1] (clipped; NaN -> 0) as an 8-bit PNG, code = round(v * 255), atomically."""
    atomic_write_bytes(path, imagecodecs.png_encode(_codes(array, 255, np.uint8), level=level))
