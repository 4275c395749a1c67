"""Rows of an image file read on demand, so that a pass is read band by band in bounded memory.

:func:`open_rows` checks a file's header as :func:`glossscan_core.imageio.read_image` does and
returns an :class:`ImageRows`: ``rows[a:b]`` (any slice of rows, steps included) reads those rows
from the file and gives them as ``read_image(path).array[a:b]`` would — (h, W, C), the file's
integer dtype or float32, alpha dropped. Nothing else stays in memory:

- uncompressed TIFF strips: the rows' bytes read with ``os.preadv`` into the result (no memory
  map, whose touched pages stay in the process's resident set);
- compressed, planar or tiled TIFF: only the strips or tiles that hold the rows are decoded
  (tifffile's decoder), the last few kept for the rows next to them;
- OpenEXR: the scan lines through OpenEXR's ``InputFile.channels(names, type, y0, y1)``, in
  blocks of :data:`EXR_BLOCK_ROWS` lines, the last few kept;
- either of the last two, opened with ``decode_once``: decoded once, block by block, into an
  anonymous temporary file, and then read from it as from an uncompressed file;
- PNG (and YCbCr TIFF): decoded whole, as ``read_image`` does (PNG cannot be decoded by rows here).

Float files are checked as ``read_image`` checks them (non-finite, too large, too negative) when
opened, band by band. Reads may come from several threads at once. An ``ImageRows`` can be
pickled (to another process): it reopens the file there, and refuses one that changed meanwhile.
"""
from __future__ import annotations

import os
import tempfile
import threading
from collections import OrderedDict
from pathlib import Path

import numpy as np
import OpenEXR
import tifffile

from .errors import ImageError, printable
from .imageio import (
    _EXR_NOISE,
    _FLOATS,
    _MAX_CODE,
    _check_file,
    _check_float_bands,
    _drop_alpha,
    _exr_pass,
    _library_output,
    _tiff_page,
    _unexpected,
    read_image,
)
from .parallel import thread_count

__all__ = ["CHECK_ROWS", "EXR_BLOCK_ROWS", "ImageRows", "open_rows"]

EXR_BLOCK_ROWS = 64
"""Scan lines decoded at a time from an EXR file (a multiple of every scan-line codec's block of
1, 16 or 32 lines)."""
CHECK_ROWS = 256
"""Rows per band when a float file's values are checked at opening."""
_CACHE_BYTES = 64 << 20   # decoded blocks kept per file, at most (and at least one block)



def _read_at(fd: int, out: memoryview, offset: int, lock: threading.Lock) -> int:
    """Read into ``out`` from byte ``offset`` of ``fd``; the bytes read. ``os.preadv`` where the
    system has it (Linux, BSD, macOS); elsewhere (Windows) a seek and a read, under ``lock``."""
    if hasattr(os, "preadv"):
        return os.preadv(fd, [out], offset)
    with lock:
        os.lseek(fd, offset, os.SEEK_SET)
        data = os.read(fd, len(out))
    out[:len(data)] = data
    return len(data)

class ImageRows:
    """Rows of one image file, read from it when asked: ``rows[a:b]``.

    Attributes
    ----------
    path : the file.
    shape : (height, width, channels) in pixels, channels as :func:`read_image` gives them.
    dtype : uint8, uint16 or float32 (what ``rows[...]`` returns).
    max_code : 255 or 65535 for integer files, None for float.
    """

    def __init__(self, path: Path, shape: tuple[int, int, int], dtype, max_code: int | None):
        self.path, self.shape, self.dtype, self.max_code = path, shape, np.dtype(dtype), max_code
        self._lock = threading.Lock()
        self._blocks: OrderedDict[int, np.ndarray] = OrderedDict()
        st = os.stat(path)
        self._identity = (st.st_size, st.st_mtime_ns)

    # ------------------------------------------------------------------ reading
    def __getitem__(self, rows: slice) -> np.ndarray:
        """Rows ``rows`` (a slice of image rows) as (h, W, C), like ``read_image(path).array[rows]``."""
        if not isinstance(rows, slice):
            raise TypeError(f"rows must be a slice of image rows, not {type(rows).__name__}")
        h, w, c = self.shape
        start, stop, step = rows.indices(h)
        wanted = range(start, stop, step)
        if step == 1 or len(wanted) <= 1:
            lo = start if len(wanted) else 0
            return self._read(lo, lo + len(wanted))
        if step < 0:
            return self[slice(wanted[-1], wanted[0] + 1, -step)][::-1]
        out = np.empty((len(wanted), w, c), self.dtype)
        for i, row in enumerate(wanted):    # a row at a time: strided reads skip what they do not need
            out[i] = self._read(row, row + 1)[0]
        return out

    def _read(self, a: int, b: int) -> np.ndarray:
        """Rows a … b − 1 (0 ≤ a ≤ b ≤ height)."""
        raise NotImplementedError

    def _block(self, index: int, decode) -> np.ndarray:
        """Decoded block ``index`` from the cache, or ``decode(index)`` (kept, least recently
        used dropped beyond :data:`_CACHE_BYTES`)."""
        with self._lock:
            block = self._blocks.get(index)
            if block is not None:
                self._blocks.move_to_end(index)
                return block
        block = decode(index)                  # outside the lock: threads decode side by side
        block.setflags(write=False)            # rows handed out are views of it
        with self._lock:
            self._blocks[index] = block
            self._blocks.move_to_end(index)
            keep = max(2, 2 * thread_count())
            while len(self._blocks) > 1 and (len(self._blocks) > keep or
                                             sum(v.nbytes for v in self._blocks.values()) > _CACHE_BYTES):
                self._blocks.popitem(last=False)
        return block

    def _blocked(self, a: int, b: int, block_rows: int, decode) -> np.ndarray:
        """Rows a … b − 1 assembled from the decoded blocks of ``block_rows`` rows that hold them
        (in the blocks' dtype and samples)."""
        if b <= a:
            return np.empty((0, self.shape[1], self.shape[2]), self.dtype)
        first, last = a // block_rows, (b - 1) // block_rows
        block = self._block(first, decode)
        if first == last:
            return block[a - first * block_rows:b - first * block_rows]
        out = np.empty((b - a, *block.shape[1:]), block.dtype)
        for index in range(first, last + 1):
            block = self._block(index, decode) if index > first else block
            lo, hi = max(a, index * block_rows), min(b, (index + 1) * block_rows)
            out[lo - a:hi - a] = block[lo - index * block_rows:hi - index * block_rows]
        return out

    # ------------------------------------------------------------------ files
    def _check_unchanged(self) -> None:
        """Refuse a file replaced or rewritten since it was opened (by size and modification time)."""
        try:
            st = os.stat(self.path)
        except OSError as exc:
            raise _unexpected(self.path, exc) from None
        if (st.st_size, st.st_mtime_ns) != self._identity:
            raise ImageError(f"{printable(self.path, 200)}: the file changed since it was opened; "
                             "run again on the files as they are now")

    def close(self) -> None:
        """Release the file and the cached blocks (reading again reopens the file)."""
        with self._lock:
            self._blocks.clear()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_lock"], state["_blocks"] = None, OrderedDict()
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()

    def _check_values(self) -> None:
        """Refuse float values that are not a scan's, as ``read_image`` does, reading by bands."""
        h = self.shape[0]
        _check_float_bands(self.path, lambda: (self._read(a, min(a + CHECK_ROWS, h)) for a in range(0, h, CHECK_ROWS)),
                           h * self.shape[1])


class _WholeRows(ImageRows):
    """A file decoded whole (PNG, YCbCr TIFF): rows are slices of the decoded array."""

    def __init__(self, path: Path):
        image = read_image(path)
        super().__init__(path, image.shape, image.array.dtype, image.max_code)
        self._array = image.array
        self._array.setflags(write=False)      # rows handed out are views of it

    def _read(self, a, b):
        return self._array[a:b]

    def __getstate__(self):
        state = super().__getstate__()
        state["_array"] = None
        return state

    def __setstate__(self, state):
        super().__setstate__(state)
        self._check_unchanged()
        self._array = read_image(self.path).array
        self._array.setflags(write=False)


class _FileRows(ImageRows):
    """An ImageRows that reads through a file descriptor of its own, opened on first use in
    each process."""

    _block_rows = 1

    def __init__(self, *args):
        super().__init__(*args)
        self._fd: int | None = None
        self._pid = os.getpid()
        self._decoded = None     # (anonymous temporary file, dtype, samples) of decode_once

    def _decode(self, index: int) -> np.ndarray:
        """Block ``index`` (rows ``index · _block_rows`` …) decoded, (rows, W, samples)."""
        raise NotImplementedError

    def decode_once(self) -> bool:
        """Decode every block once into an anonymous temporary file (in ``TMPDIR``, removed when
        the reader goes away, or by the system if the process dies) and read rows from it from
        then on, as fast as an uncompressed file. Returns False, keeping nothing, when the file
        cannot be written there (rows are then decoded when read)."""
        h = self.shape[0]
        try:
            spill = tempfile.TemporaryFile(prefix="glossscan-rows-")   # noqa: SIM115 (kept until close)
        except OSError:
            return False
        try:
            for index in range(-(-h // self._block_rows)):
                block = np.ascontiguousarray(self._decode(index))
                spill.write(block.data)
            spill.flush()
        except OSError:
            spill.close()
            return False
        with self._lock:
            self._decoded = (spill, block.dtype, block.shape[2])
            self._blocks.clear()
        return True

    def _read_decoded(self, a: int, b: int) -> np.ndarray | None:
        """Rows a … b − 1 from the :meth:`decode_once` file (None without one)."""
        decoded = self._decoded
        if decoded is None:
            return None
        spill, dtype, samples = decoded
        out = np.empty((b - a, self.shape[1], samples), dtype)
        row_bytes = self.shape[1] * samples * dtype.itemsize
        self._pread(memoryview(out.reshape(-1).view(np.uint8)), a * row_bytes, spill.fileno())
        return out

    def _descriptor(self) -> int:
        if self._fd is None or self._pid != os.getpid():
            with self._lock:
                if self._fd is None or self._pid != os.getpid():
                    self._check_unchanged()
                    try:
                        self._fd = os.open(self.path, os.O_RDONLY | getattr(os, "O_BINARY", 0))
                    except OSError as exc:
                        raise _unexpected(self.path, exc) from None
                    self._pid = os.getpid()
        return self._fd

    _seek_lock = threading.Lock()

    def _pread(self, out: memoryview, offset: int, fd: int | None = None) -> None:
        """Fill ``out`` with the file's (or ``fd``'s) bytes from ``offset``; a short file is an ImageError."""
        fd, done = self._descriptor() if fd is None else fd, 0
        while done < len(out):
            n = _read_at(fd, out[done:], offset + done, self._seek_lock)
            if n == 0:
                raise ImageError(f"{printable(self.path, 200)}: the file ends inside its pixel data; "
                                 "it is truncated or was cut while being written")
            done += n

    def close(self) -> None:
        """Release the file, the cached blocks and the :meth:`decode_once` file (reading again
        reopens the file and decodes rows when read)."""
        super().close()
        with self._lock:
            if self._fd is not None and self._pid == os.getpid():
                os.close(self._fd)
            self._fd = None
            if self._decoded is not None:
                self._decoded[0].close()
            self._decoded = None

    def __del__(self):
        fd = getattr(self, "_fd", None)
        if fd is not None and getattr(self, "_pid", None) == os.getpid():
            try:
                os.close(fd)
            except OSError:
                pass

    def __getstate__(self):
        state = super().__getstate__()
        state["_fd"] = state["_decoded"] = None     # another process decodes rows when read
        return state


class _TiffRows(_FileRows):
    """A TIFF image's rows from its strips or tiles: uncompressed contiguous strips by ``preadv``
    straight into the result, anything else by decoding the strips or tiles that hold them."""

    def __init__(self, path: Path, page, dims: dict):
        height, width, samples = dims["Y"], dims["X"], dims.get("S", 1)
        stored = np.dtype(page.dtype).newbyteorder(page.parent.byteorder)
        native = stored.newbyteorder("=")
        out_dtype = np.float32 if native in _FLOATS else native
        super().__init__(path, (height, width, _drop_alpha(samples)), out_dtype, _MAX_CODE.get(native))
        self._stored, self._samples = stored, samples
        self._offsets = np.asarray(page.dataoffsets, np.int64)
        self._counts = np.asarray(page.databytecounts, np.int64)
        self._separate = int(page.planarconfig) == 2 and samples > 1
        self._tiled = bool(page.is_tiled)
        self._block_rows = int(page.tilelength) if self._tiled else max(1, min(int(page.rowsperstrip or height), height))
        self._tile_width = int(page.tilewidth) if self._tiled else width
        self._blocks_down = -(-height // self._block_rows)
        self._tiles_across = -(-width // self._tile_width)
        planes = samples if self._separate else 1
        if len(self._offsets) != planes * self._blocks_down * self._tiles_across:
            raise ImageError(f"{printable(path, 200)}: the TIFF holds {len(self._offsets)} strips or tiles where its "
                             f"size asks for {planes * self._blocks_down * self._tiles_across}; the file is corrupt")
        self._row_bytes = width * samples * stored.itemsize
        self._raw = (int(page.compression) == 1 and not self._separate and not self._tiled and
                     int(page.bitspersample) == 8 * stored.itemsize and int(page.fillorder) == 1 and
                     int(page.predictor) == 1)
        if self._raw:
            size = os.stat(path).st_size
            rows = np.minimum(self._block_rows, height - np.arange(self._blocks_down) * self._block_rows)
            if (self._counts < rows * self._row_bytes).any() or (self._offsets + rows * self._row_bytes > size).any():
                raise ImageError(f"{printable(path, 200)}: a TIFF strip is shorter than its rows or runs past the end "
                                 "of the file; the file is truncated or corrupt")
        self._page = None if self._raw else page   # its decoder (it reads no file: the data are passed in)

    def __getstate__(self):
        state = super().__getstate__()
        state["_page"] = None            # not picklable: read again from the file where it is used
        return state

    def _decoder(self):
        """The TIFF page whose ``decode`` unpacks one strip or tile (read again after pickling)."""
        if self._page is None:
            self._check_unchanged()
            with tifffile.TiffFile(self.path) as tif:
                self._page = tif.pages.first
        return self._page

    def _read(self, a, b):
        if not self._raw:
            decoded = self._read_decoded(a, b)
            return self._finish(self._blocked(a, b, self._block_rows, self._decode) if decoded is None else decoded)
        out = np.empty((b - a, self.shape[1], self._samples), self._stored)
        view = memoryview(out.reshape(-1).view(np.uint8))
        row = a
        while row < b:   # one preadv per run of strips that lie end to end in the file
            strip = row // self._block_rows
            end = min(b, (strip + 1) * self._block_rows)
            offset = int(self._offsets[strip]) + (row - strip * self._block_rows) * self._row_bytes
            while end < b and self._offsets[strip + 1] == self._offsets[strip] + self._block_rows * self._row_bytes:
                strip += 1
                end = min(b, (strip + 1) * self._block_rows)
            self._pread(view[(row - a) * self._row_bytes:(end - a) * self._row_bytes], offset)
            row = end
        return self._finish(out)

    def _finish(self, rows: np.ndarray) -> np.ndarray:
        """Stored samples → what read_image gives: native dtype (float32 for floats), alpha dropped."""
        if rows.shape[2] != self.shape[2]:
            rows = rows[..., :self.shape[2]]
        if rows.dtype != self.dtype or not rows.flags.c_contiguous:
            rows = np.ascontiguousarray(rows, dtype=self.dtype)
        return rows

    def _decode(self, index: int) -> np.ndarray:
        """Block ``index`` (a strip, or a row of tiles, of every plane) decoded: (rows, W, S)."""
        h, w = self.shape[:2]
        top = index * self._block_rows
        rows = min(self._block_rows, h - top)
        out = np.zeros((rows, w, self._samples), self._stored.newbyteorder("="))
        planes = self._samples if self._separate else 1
        for plane in range(planes):
            for across in range(self._tiles_across):
                i = (plane * self._blocks_down + index) * self._tiles_across + across
                if self._counts[i] == 0:
                    continue                      # a missing strip reads as zeros, as tifffile's does
                data = bytearray(int(self._counts[i]))
                self._pread(memoryview(data), int(self._offsets[i]))
                page = self._decoder()
                try:
                    segment, _, _ = page.decode(bytes(data), i, jpegtables=getattr(page, "jpegtables", None))
                except (ImageError, NameError):
                    raise
                except Exception as exc:
                    raise _unexpected(self.path, exc) from exc
                if segment is None:
                    continue
                left = across * self._tile_width
                cols = min(self._tile_width, w - left)
                tile = np.asarray(segment).reshape(segment.shape[-3:])[:rows, :cols]
                if self._separate:
                    out[:, left:left + cols, plane] = tile[..., 0]
                else:
                    out[:, left:left + cols] = tile
        return out


class _ExrRows(_FileRows):
    """An EXR pass's rows through OpenEXR's InputFile, :data:`EXR_BLOCK_ROWS` scan lines at a time."""

    _block_rows = EXR_BLOCK_ROWS

    def __init__(self, path: Path, height: int, width: int, names: list[str]):
        super().__init__(path, (height, width, len(names)), np.float32, None)
        self._names = names
        self._input = None
        self._first_line = None

    def __getstate__(self):
        state = super().__getstate__()
        state["_input"] = None
        return state

    def _file(self):
        if self._input is None or self._pid != os.getpid():
            self._check_unchanged()
            self._input = OpenEXR.InputFile(str(self.path))
            self._first_line = self._input.header()["dataWindow"].min.y
            self._pid = os.getpid()
        return self._input

    def _read(self, a, b):
        decoded = self._read_decoded(a, b)
        return self._blocked(a, b, EXR_BLOCK_ROWS, self._decode) if decoded is None else decoded

    def _decode(self, index: int) -> np.ndarray:
        import Imath  # OpenEXR's own helper module: the pixel type of the legacy InputFile
        h, w, c = self.shape
        top = index * EXR_BLOCK_ROWS
        rows = min(EXR_BLOCK_ROWS, h - top)
        failure = None
        with self._lock, _library_output(_EXR_NOISE) as noise:
            try:
                exr = self._file()
                y0 = self._first_line + top
                planes = exr.channels(self._names, Imath.PixelType(Imath.PixelType.FLOAT), y0, y0 + rows - 1)
            except NameError:
                raise
            except Exception as exc:  # noqa: BLE001 (the library raises many kinds; reported below)
                failure = exc
        if failure is not None or noise:
            said = repr(failure) if failure is not None else printable(noise[0], 200)
            raise ImageError(f"{printable(self.path, 200)}: cannot read the EXR file ({printable(said, 200)}); "
                             "the file is corrupt or truncated")
        out = np.empty((rows, w, c), np.float32)
        for i, plane in enumerate(planes):
            out[..., i] = np.frombuffer(plane, np.float32).reshape(rows, w)
        return out

    def close(self) -> None:
        super().close()
        with self._lock:
            if self._input is not None:
                self._input.close()
            self._input = None


def open_rows(path, decode_once: bool = False) -> ImageRows:
    """Open an image file for reading by rows (see the module's docstring).

    The header is checked as :func:`glossscan_core.imageio.read_image` checks it, and a float
    file's values too (band by band); integer files are not read until rows are asked for.
    With ``decode_once``, a compressed TIFF or an EXR file is decoded once, band by band, into an
    anonymous temporary file (:meth:`_FileRows.decode_once`: its decoded size on disk in
    ``TMPDIR``, not in memory), so that reading it again costs what an uncompressed file costs.

    Raises
    ------
    ImageError
        As ``read_image`` does, with the same messages.
    """
    p, ext = _check_file(path)
    try:
        if ext == ".exr":
            part, names = _exr_pass(p)
            rows = _ExrRows(p, part.height, part.width, names)
        elif ext in (".tif", ".tiff"):
            with tifffile.TiffFile(p) as tif:
                page, _, dims = _tiff_page(p, tif)
                if int(page.photometric) == 6:      # YCbCr: tifffile converts it when decoding whole
                    return _WholeRows(p)
                rows = _TiffRows(p, page, dims)
        else:
            return _WholeRows(p)
        if decode_once and not getattr(rows, "_raw", False):
            rows.decode_once()
        if rows.max_code is None:
            rows._check_values()
    except (ImageError, NameError):   # ours, and a bug of ours, are not the file's fault
        raise
    except Exception as exc:
        raise _unexpected(p, exc) from exc
    return rows
