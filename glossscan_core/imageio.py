"""Image files: reading scanner passes, probing headers, writing maps atomically.

Supported inputs are 8/16-bit PNG, 8/16-bit integer or float TIFF and float (half or
full) OpenEXR. Arrays are always (height, width, channels), row 0 at the top of the image
(the sheet frame's +y end, docs/conventions.md). Integer files keep their native dtype so that a
pass costs its file size in memory; callers divide by :attr:`RawImage.max_code`.

Every writer is atomic: the data go to a hidden temporary file in the target's folder,
are flushed and fsynced, then renamed over the target with :func:`os.replace`, so a
reader (or a crash) never sees half a file.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Mapping, Sequence

import imagecodecs
import numpy as np
import OpenEXR
import tifffile

from .errors import ImageError

__all__ = [
    "RawImage", "read_image", "probe_image", "atomic_write_bytes", "atomic_write_text",
    "write_exr", "read_exr", "write_png16", "write_png8", "SUPPORTED_EXTENSIONS",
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
def _check_file(path) -> tuple[Path, str]:
    p = Path(path)
    ext = p.suffix.lower()
    if ext not in SUPPORTED_EXTENSIONS:
        raise ImageError(f"{p}: unsupported file type '{p.suffix}'; "
                         f"save the image as {', '.join(SUPPORTED_EXTENSIONS)}")
    if not p.exists():
        raise ImageError(f"{p}: image file not found; check the file name and folder")
    if not p.is_file():
        raise ImageError(f"{p}: is not a regular file")
    return p, ext


def _drop_alpha(c: int) -> int:
    """Colour channels kept from c stored samples (grey+alpha -> 1, RGBA -> 3)."""
    return {2: 1, 4: 3}.get(c, c)


def _png_header(p: Path, head: bytes) -> tuple[int, int, int, int]:
    """Parse the IHDR chunk: (height, width, stored samples, bit depth); refuse what we do not read."""
    if len(head) < 29 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise ImageError(f"{p}: not a PNG file (bad signature or IHDR chunk); the file is corrupt")
    width, height, depth, colour = struct.unpack(">IIBB", head[16:26])
    if colour not in _PNG_COLOUR:
        raise ImageError(f"{p}: PNG colour type {colour} (palette or invalid) is not supported; "
                         "save as grey or RGB, 8 or 16 bits")
    if depth not in (8, 16):
        raise ImageError(f"{p}: {depth}-bit PNG is not supported; save as 8- or 16-bit grey or RGB")
    if width == 0 or height == 0:
        raise ImageError(f"{p}: PNG of size {width}x{height} is empty")
    return height, width, _PNG_COLOUR[colour][0], depth


def _tiff_layout(p: Path, page) -> tuple[str, tuple[int, ...]]:
    """Axes and shape of a TIFF page, after refusing photometrics and dtypes we cannot calibrate."""
    dtype = np.dtype(page.dtype) if page.dtype is not None else None
    if dtype not in _MAX_CODE and dtype not in _FLOATS:
        what = "1-bit" if dtype == np.bool_ else f"{page.bitspersample}-bit {dtype}"
        raise ImageError(f"{p}: {what} TIFF samples are not supported; "
                         "save as 8/16-bit unsigned integer or float")
    photometric = int(page.photometric)
    if photometric not in (1, 2, 6):  # MINISBLACK, RGB, YCBCR (decoded to RGB)
        raise ImageError(f"{p}: TIFF photometric {page.photometric!r} (e.g. palette, CMYK, "
                         "min-is-white) is not supported; save as grey or RGB")
    axes, shape = page.axes, page.shape
    if set(axes) - set("YXS"):
        raise ImageError(f"{p}: TIFF page with axes {axes!r} is not a single 2-D image")
    return axes, shape


def _to_hwc(p: Path, arr: np.ndarray, axes: str = "") -> np.ndarray:
    """Bring an array to (H, W, C) with the alpha channel dropped and a supported dtype."""
    if axes:
        if "S" not in axes:
            arr, axes = arr[..., None], axes + "S"
        arr = np.moveaxis(arr, [axes.index(a) for a in "YXS"], [0, 1, 2])
    elif arr.ndim == 2:
        arr = arr[..., None]
    if arr.ndim != 3 or arr.shape[2] not in (1, 2, 3, 4):
        raise ImageError(f"{p}: image of shape {arr.shape} is not grey or RGB")
    if arr.shape[2] in (2, 4):
        arr = arr[..., :-1]
    dtype = arr.dtype
    if dtype in _FLOATS:
        arr = arr.astype(np.float32, copy=False)
        bad = np.count_nonzero(~np.isfinite(arr).all(axis=2))
        if bad:
            raise ImageError(f"{p}: {bad} of {arr.shape[0] * arr.shape[1]} pixels hold "
                             "non-finite values (NaN or infinity); re-export the image")
    elif dtype.newbyteorder("=") in _MAX_CODE:
        arr = arr.astype(dtype.newbyteorder("="), copy=False)
    else:
        raise ImageError(f"{p}: pixel type {dtype} is not supported; "
                         "use 8/16-bit unsigned integers or float")
    return np.ascontiguousarray(arr)


def _exr_select(p: Path, names: Sequence[str]) -> list[str]:
    """Colour channels of an EXR pass: R, G, B if present, else its one non-alpha channel."""
    if {"R", "G", "B"} <= set(names):
        return ["R", "G", "B"]
    colour = [n for n in names if n != "A"]
    if len(colour) == 1:
        return colour
    raise ImageError(f"{p}: EXR channels {sorted(names)} are neither R, G, B nor a single "
                     "channel such as Y; save the pass as RGB or one channel")


def read_image(path) -> RawImage:
    """Read a PNG, TIFF or EXR image as a :class:`RawImage`.

    Raises
    ------
    ImageError
        The file is missing, unreadable or corrupt, of an unsupported type or pixel type, or a
        float file holds non-finite values (the message names the file and the problem).
    """
    p, ext = _check_file(path)
    try:
        if ext == ".png":
            data = p.read_bytes()
            _png_header(p, data[:29])
            arr = _to_hwc(p, imagecodecs.png_decode(data))
        elif ext == ".exr":
            part = OpenEXR.File(str(p), separate_channels=True, num_threads=_threads()).parts[0]
            chans = part.channels
            arr = np.stack([chans[n].pixels for n in _exr_select(p, list(chans))], axis=-1)
            arr = _to_hwc(p, arr)
        else:
            with tifffile.TiffFile(p) as tif:
                page = tif.pages.first
                axes, _ = _tiff_layout(p, page)
                # an uncompressed file is mapped, not copied: its pages come from the page cache
                # when touched (measured: 0.36 → 0.04 s for a 210 MB A4 pass)
                mapped = page.is_memmappable and page.dtype.isnative and len(tif.pages) == 1
                pixels = tifffile.memmap(p, page=0, mode="r") if mapped else page.asarray(maxworkers=_threads())
                arr = _to_hwc(p, pixels, axes)
    except ImageError:
        raise
    except Exception as exc:  # decoder errors come in many classes
        raise ImageError(f"{p}: cannot read the image ({type(exc).__name__}: {exc}); "
                         "the file is corrupt or truncated") from exc
    return RawImage(arr, _MAX_CODE.get(arr.dtype), p)


def probe_layout(path) -> tuple[int, int, int, bool]:
    """(height, width, channels, is_float) from the file header, without decoding pixels."""
    p, ext = _check_file(path)
    try:
        if ext == ".png":
            with open(p, "rb") as f:
                h, w, c, _ = _png_header(p, f.read(29))
            return h, w, _drop_alpha(c), False
        if ext == ".exr":
            f = OpenEXR.File(str(p), header_only=True)
            hdr = f.parts[0].header
            lo, hi = hdr["dataWindow"]
            names = [c.name for c in hdr["channels"]]
            return int(hi[1] - lo[1] + 1), int(hi[0] - lo[0] + 1), len(_exr_select(p, names)), True
        with tifffile.TiffFile(p) as tif:
            page = tif.pages.first
            axes, shape = _tiff_layout(p, page)
            dims = dict(zip(axes, shape))
            return dims["Y"], dims["X"], _drop_alpha(dims.get("S", 1)), page.dtype in _FLOATS
    except ImageError:
        raise
    except Exception as exc:
        raise ImageError(f"{p}: cannot read the image header ({type(exc).__name__}: {exc}); "
                         "the file is corrupt or not an image") from exc


def probe_image(path) -> tuple[int, int, int]:
    """(height, width, channels) of an image, read from its header only.

    Channels count colour channels as :func:`read_image` returns them (alpha dropped).
    Raises :class:`ImageError` as :func:`read_image` does (non-finite values are only found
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
    p = Path(path)
    if not p.is_file():
        raise ImageError(f"{p}: EXR file not found")
    try:
        f = OpenEXR.File(str(p), separate_channels=True, num_threads=_threads())
        chans = f.parts[part].channels
        names = sorted(chans, key=lambda n: ("RGBA".index(n) if n in ("R", "G", "B", "A") else 4, n))
        order = str(f.parts[part].header.get(_EXR_ORDER_ATTR, "")).split(",")
        if sorted(order) == sorted(names):
            names = order
        arr = np.stack([chans[n].pixels.astype(np.float32, copy=False) for n in names], axis=-1)
    except Exception as exc:
        raise ImageError(f"{p}: cannot read the EXR file ({type(exc).__name__}: {exc})") from exc
    return arr, names


def _codes(array, max_code: int, dtype) -> np.ndarray:
    a = np.asarray(array, dtype=np.float32)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] in (3, 4))) or 0 in a.shape:
        raise ValueError(f"PNG writer needs an (H, W), (H, W, 3) or (H, W, 4) array, got {a.shape}")
    a = np.clip(np.nan_to_num(a, nan=0.0, posinf=1.0, neginf=0.0), 0.0, 1.0)
    return np.rint(a * max_code).astype(dtype)


def write_png16(path, array, level: int = 3) -> None:
    """Write values in [0, 1] (clipped; NaN -> 0) as a 16-bit PNG, code = round(v * 65535), atomically."""
    atomic_write_bytes(path, imagecodecs.png_encode(_codes(array, 65535, np.uint16), level=level))


def write_png8(path, array, level: int = 3) -> None:
    """Write values in [0, 1] (clipped; NaN -> 0) as an 8-bit PNG, code = round(v * 255), atomically."""
    atomic_write_bytes(path, imagecodecs.png_encode(_codes(array, 255, np.uint8), level=level))
