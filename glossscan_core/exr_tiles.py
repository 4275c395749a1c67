"""Tiled, mip-mapped OpenEXR files written a band of rows at a time.

:class:`TiledExrWriter` takes full-width bands of rows in order and writes each tile as soon as
its tile row is complete; the reduced levels (MIPMAP_LEVELS, ROUND_DOWN: level ``l`` is
``max(1, W >> l)`` × ``max(1, H >> l)`` px) are box-filtered 2 × 2 from the level above as its
rows arrive. It holds one tile row per level, so its memory does not grow with the image height.

The OpenEXR bindings cannot write a file tile by tile (``OpenEXR.File`` takes whole arrays; the
legacy ``OutputFile`` writes scan lines only), so the file is written here, as the OpenEXR file
layout describes: the magic number and the version field with the tiled flag, the header
attributes, one tile offset table for every level, then the tile chunks (tile x, y, level x,
level y, data size, data: for each scan line of the tile each channel's values, channels in name
order). The tiles are stored in the order they are written (lineOrder RANDOM_Y); the offset table
is filled in at the end. ZIP is OpenEXR's ZIP_COMPRESSION: the bytes of each tile split into
even and odd halves, delta-predicted, deflated; stored raw when that is not smaller.

The file goes to a hidden temporary file beside the target and is renamed over it only when every
row has been written (:func:`glossscan_core.imageio._atomic_target`): a reader never sees half a
file, and an exception or too few rows leave no file behind.
"""
from __future__ import annotations

import struct
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Self

import imagecodecs
import numpy as np

from .imageio import _EXR_ORDER_ATTR, _EXR_RESERVED, _atomic_target
from .parallel import thread_count

__all__ = ["EXR_TILE_COMPRESSIONS", "TiledExrWriter", "mip_level_sizes"]

_MAGIC = 20000630
_VERSION = 2
_TILED_FLAG = 0x200
_LONG_NAMES_FLAG = 0x400
_SHORT_NAME = 31                 # longest attribute or channel name without the long-names flag (bytes)
_LONG_NAME = 255
_HALF, _FLOAT = 1, 2             # OpenEXR pixel types
_RANDOM_Y = 2                    # lineOrder: tiles stored in the order written
_ONE_LEVEL, _MIPMAP_LEVELS = 0, 1
_ROUND_DOWN = 0
#: compression name -> OpenEXR compression code (NO_COMPRESSION, ZIP_COMPRESSION)
EXR_TILE_COMPRESSIONS = {"none": 0, "zip": 3}
_ZIP_LEVEL = 4                   # OpenEXR's default ZIP level


def mip_level_sizes(height: int, width: int, mipmap: bool = True) -> list[tuple[int, int]]:
    """(height, width) in pixels of every level of a MIPMAP_LEVELS, ROUND_DOWN file, level 0
    first: ``floor(log2(max(H, W))) + 1`` levels, level ``l`` of ``max(1, H >> l)`` ×
    ``max(1, W >> l)`` px. Without ``mipmap``, level 0 only."""
    if not mipmap:
        return [(height, width)]
    count = max(height, width).bit_length()
    return [(max(1, height >> level), max(1, width >> level)) for level in range(count)]


def _attribute(name: str, kind: str, value: bytes) -> bytes:
    """One header attribute: name, type name (NUL-terminated), size, value."""
    return name.encode("utf-8") + b"\0" + kind.encode("ascii") + b"\0" + struct.pack("<i", len(value)) + value


def _name_bytes(name: str, what: str) -> bytes:
    """``name`` as UTF-8 after checking that OpenEXR can store it (non-empty, no NUL, ≤ 255 bytes)."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"TiledExrWriter: {what} {name!r} is not a non-empty string")
    data = name.encode("utf-8")
    if b"\0" in data or len(data) > _LONG_NAME:
        raise ValueError(f"TiledExrWriter: {what} {name!r} holds a NUL or is longer than {_LONG_NAME} bytes")
    return data


def _zip(raw: np.ndarray) -> memoryview:
    """OpenEXR's ZIP_COMPRESSION of one tile's bytes (a contiguous array): bytes reordered
    (even-indexed bytes, then odd), each byte replaced by its difference to the one before + 128,
    deflated (zlib stream); ``raw``'s bytes themselves when that is not smaller (the reader tells
    the two apart by the size)."""
    data = raw.reshape(-1).view(np.uint8)
    split = np.concatenate((data[0::2], data[1::2]))
    delta = np.empty_like(split)
    delta[:1] = split[:1]
    np.subtract(split[1:], split[:-1], out=delta[1:])
    delta[1:] += np.uint8(128)
    packed = imagecodecs.deflate_encode(delta, level=_ZIP_LEVEL)
    return memoryview(packed) if len(packed) < data.size else memoryview(data)


class _Level:
    """One resolution level being written: its size, its tiles, the tile row being filled, and
    (for the level below) the row of this level still waiting for its pair."""

    def __init__(self, index: int, height: int, width: int, tile: int, channels: int):
        self.index, self.height, self.width = index, height, width
        self.tiles_y, self.tiles_x = -(-height // tile), -(-width // tile)
        self.buffer = np.empty((min(tile, height), width, channels), np.float32)
        self.filled = 0          # rows of the current tile row in buffer
        self.tile_row = 0        # index of the tile row being filled
        self.rows_in = 0         # rows received so far
        self.pending: np.ndarray | None = None   # a row of this level waiting for its pair


class TiledExrWriter:
    """A tiled OpenEXR file written in bands of full-width rows, with optional mip levels.

    Parameters
    ----------
    path : the file to write (atomically: a hidden temporary file is renamed over it on close).
    height, width : image size, pixels.
    channels : channel names, one per array channel (e.g. ``("R", "G", "B")`` or ``("Y",)``);
        stored sorted by name as OpenEXR requires, and their order recorded for
        :func:`glossscan_core.imageio.read_exr`.
    half : store 16-bit floats (the levels are filtered from the float32 values).
    compression : "none" or "zip" (OpenEXR's ZIP_COMPRESSION, one zlib stream per tile).
    tile : tile width and height, pixels.
    mipmap : also write the reduced levels (MIPMAP_LEVELS, ROUND_DOWN, 2 × 2 box filter);
        False writes level 0 only (ONE_LEVEL).
    attributes : extra string attributes of the header (not the standard ones).
    durable : fsync before the rename; False leaves it to the caller (``imageio.sync_tree``).

    Use it as a context manager, or call :meth:`close` (or :meth:`abort`) yourself::

        with TiledExrWriter(path, h, w, ("R", "G", "B")) as out:
            for band in bands:          # (rows, w, 3) float32, rows from 0 to h - 1 in order
                out.write_rows(band)

    Memory: one tile row of float32 per level (≈ 2 × tile × W × C × 4 bytes in all), plus the
    band being written. Leaving the ``with`` block by an exception, or closing it before all
    ``height`` rows were written, removes the temporary file and publishes nothing.
    """

    def __init__(self, path, height: int, width: int, channels: Sequence[str], half: bool = False,
                 compression: str = "none", tile: int = 256, mipmap: bool = True,
                 attributes: Mapping[str, str] | None = None, durable: bool = True):
        for what, value in (("height", height), ("width", width), ("tile", tile)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"TiledExrWriter: {what} {value!r} is not a positive whole number of pixels")
        if height * width > 2 ** 31 - 1 or max(height, width) > 2 ** 30:
            raise ValueError(f"TiledExrWriter: {width} × {height} px is beyond what OpenEXR's 32-bit windows hold")
        if compression not in EXR_TILE_COMPRESSIONS:
            raise ValueError(f"TiledExrWriter: compression {compression!r} is not one of "
                             f"{', '.join(EXR_TILE_COMPRESSIONS)}")
        channels = list(channels)
        encoded = [_name_bytes(n, "channel name") for n in channels]
        if not channels or len(set(channels)) != len(channels) or any("," in n for n in channels):
            raise ValueError(f"TiledExrWriter: {channels!r} are not distinct channel names without commas")
        extra = {}
        for key, value in (attributes or {}).items():
            if not isinstance(key, str) or not isinstance(value, str):
                raise TypeError(f"TiledExrWriter: attribute {key!r}: {value!r} is not a string pair")
            if key in _EXR_RESERVED or key == _EXR_ORDER_ATTR:
                raise ValueError(f"TiledExrWriter: attribute {key!r} is a standard EXR attribute")
            _name_bytes(key, "attribute name")
            extra[key] = value
        extra[_EXR_ORDER_ATTR] = ",".join(channels)

        self.path = Path(path)
        self.height, self.width, self.channels = int(height), int(width), channels
        self.half, self.compression, self.tile, self.mipmap = half, compression, int(tile), mipmap
        # stored order: sorted by name bytes, as OpenEXR's channel list
        self._order = sorted(range(len(channels)), key=lambda i: encoded[i])
        self._dtype = np.dtype("<f2" if half else "<f4")
        self._levels = [_Level(i, h, w, self.tile, len(channels))
                        for i, (h, w) in enumerate(mip_level_sizes(self.height, self.width, mipmap))]
        self._offsets = [np.zeros((lv.tiles_y, lv.tiles_x), np.uint64) for lv in self._levels]
        header, long_names = self._header(encoded, extra)
        self._pool = ThreadPoolExecutor(thread_count()) if compression == "zip" and thread_count() > 1 else None
        self._target = _atomic_target(self.path, ".tmp.exr", durable)
        self._tmp = self._target.__enter__()
        self._closed = False
        try:
            self._file = open(self._tmp, "xb")   # noqa: SIM115 (open until close or abort)
            flags = _VERSION | _TILED_FLAG | (_LONG_NAMES_FLAG if long_names else 0)
            self._file.write(struct.pack("<ii", _MAGIC, flags) + header)
            self._table_at = self._file.tell()
            self._file.write(bytes(8 * sum(o.size for o in self._offsets)))
        except BaseException as exc:
            self._abort(exc)
            raise

    # ------------------------------------------------------------------ header
    def _header(self, encoded: list[bytes], extra: dict[str, str]) -> tuple[bytes, bool]:
        """The header's attributes (sorted by name, as OpenEXR writes them) and whether a name
        needs the long-names flag."""
        ptype = _HALF if self.half else _FLOAT
        chlist = b"".join(encoded[i] + b"\0" + struct.pack("<iB3xii", ptype, 0, 1, 1) for i in self._order) + b"\0"
        box = struct.pack("<4i", 0, 0, self.width - 1, self.height - 1)
        mode = (_MIPMAP_LEVELS if self.mipmap else _ONE_LEVEL) | (_ROUND_DOWN << 4)
        attrs = {
            "channels": ("chlist", chlist),
            "compression": ("compression", bytes([EXR_TILE_COMPRESSIONS[self.compression]])),
            "dataWindow": ("box2i", box),
            "displayWindow": ("box2i", box),
            "lineOrder": ("lineOrder", bytes([_RANDOM_Y])),
            "pixelAspectRatio": ("float", struct.pack("<f", 1.0)),
            "screenWindowCenter": ("v2f", struct.pack("<2f", 0.0, 0.0)),
            "screenWindowWidth": ("float", struct.pack("<f", 1.0)),
            "tiles": ("tiledesc", struct.pack("<IIB", self.tile, self.tile, mode)),
        }
        for key, value in extra.items():
            attrs[key] = ("string", value.encode("utf-8"))
        names = sorted(attrs, key=lambda k: k.encode("utf-8"))
        long_names = any(len(b) > _SHORT_NAME for b in [*encoded, *(k.encode("utf-8") for k in names)])
        return b"".join(_attribute(k, *attrs[k]) for k in names) + b"\0", long_names

    # ------------------------------------------------------------------ rows in
    @property
    def rows_written(self) -> int:
        """Rows of level 0 received so far."""
        return self._levels[0].rows_in

    def write_rows(self, array) -> None:
        """Append the next band of full-width rows: (h, W) or (h, W, C) values, any h ≥ 1, cast
        to float32; rows follow those already written, from row 0."""
        if self._closed:
            raise ValueError(f"TiledExrWriter: {self.path.name} is already closed")
        band = np.asarray(array, dtype=np.float32)
        if band.ndim == 2:
            band = band[..., None]
        c = len(self.channels)
        if band.ndim != 3 or band.shape[1:] != (self.width, c) or band.shape[0] < 1:
            raise ValueError(f"TiledExrWriter: a band must be (rows, {self.width}, {c}) "
                             f"{'or (rows, ' + str(self.width) + ') ' if c == 1 else ''}with rows ≥ 1, "
                             f"got {band.shape}")
        if self.rows_written + band.shape[0] > self.height:
            raise ValueError(f"TiledExrWriter: {band.shape[0]} more rows after {self.rows_written} "
                             f"exceed the image height {self.height}")
        try:
            self._feed(0, band)
        except BaseException as exc:
            self._abort(exc)
            raise

    def _feed(self, index: int, rows: np.ndarray) -> None:
        """Add ``rows`` (the next rows of level ``index``) to its tile row, write the tile rows
        they complete, and pass their reduction on to the next level."""
        level = self._levels[index]
        done = 0
        while done < len(rows):
            wanted = min(self.tile, level.height - level.tile_row * self.tile)
            take = min(wanted - level.filled, len(rows) - done)
            level.buffer[level.filled:level.filled + take] = rows[done:done + take]
            level.filled += take
            done += take
            if level.filled == wanted:
                self._write_tile_row(level, level.buffer[:wanted])
                level.filled = 0
                level.tile_row += 1
        first = level.rows_in
        level.rows_in += len(rows)
        if index + 1 < len(self._levels):
            reduced = self._reduce(level, self._levels[index + 1], rows, first)
            if reduced is not None:
                self._feed(index + 1, reduced)

    @staticmethod
    def _reduce(level: _Level, below: _Level, rows: np.ndarray, first: int) -> np.ndarray | None:
        """The rows of level ``below`` that ``rows`` (rows ``first``… of ``level``) complete: means
        of 2 × 2 pixels (of 2 or 1 where ``level`` is already 1 px high or wide), the last row
        or column of an odd size dropped (ROUND_DOWN). None when they complete no row."""
        scale = np.float32(1.0)
        if level.height > 1:
            rows = rows[:max(0, 2 * below.height - first)]       # rows past 2·h' are dropped
            if level.pending is not None:
                rows = np.concatenate((level.pending, rows))
                level.pending = None
            pairs = len(rows) // 2
            if len(rows) % 2:
                level.pending = rows[-1:].copy()                 # the caller may reuse its array
            if pairs == 0:
                return None
            rows = rows[0:2 * pairs:2] + rows[1:2 * pairs:2]
            scale *= np.float32(0.5)
        if level.width > 1:
            rows = rows[:, 0:2 * below.width:2] + rows[:, 1:2 * below.width:2]
            scale *= np.float32(0.5)
        return rows * scale if scale != 1 else rows

    # ------------------------------------------------------------------ tiles out
    def _write_tile_row(self, level: _Level, rows: np.ndarray) -> None:
        """Write the tiles of one complete tile row of ``level`` (``rows``: its rows, float32)."""
        # (rows, C, W) in the stored channel order and type: each tile is then a slice per scan line
        planar = np.ascontiguousarray(rows[:, :, self._order].transpose(0, 2, 1), dtype=self._dtype)
        spans = [(x0, min(x0 + self.tile, level.width)) for x0 in range(0, level.width, self.tile)]

        def encode(span):
            data = np.ascontiguousarray(planar[:, :, span[0]:span[1]])
            return _zip(data) if self.compression == "zip" else memoryview(data).cast("B")

        payloads = self._pool.map(encode, spans) if self._pool is not None else map(encode, spans)
        ty = level.tile_row
        lx = ly = level.index
        for tx, data in enumerate(payloads):
            self._offsets[level.index][ty, tx] = self._file.tell()
            self._file.write(struct.pack("<5i", tx, ty, lx, ly, data.nbytes))
            self._file.write(data)

    # ------------------------------------------------------------------ end
    def close(self) -> None:
        """Write the offset tables and publish the file (fsync, rename over ``path``).

        Raises ValueError (and removes the temporary file) when fewer than ``height`` rows were
        written."""
        if self._closed:
            return
        try:
            if self.rows_written != self.height:
                raise ValueError(f"TiledExrWriter: {self.path.name} closed after {self.rows_written} of "
                                 f"{self.height} rows; nothing was written (write every row before closing)")
            if not all(o.all() for o in self._offsets):   # every level complete once level 0 is
                raise AssertionError(f"TiledExrWriter: {self.path.name}: a tile was never written")
            self._file.seek(self._table_at)
            self._file.write(b"".join(o.astype("<u8").tobytes() for o in self._offsets))
            self._file.close()
        except BaseException as exc:
            self._abort(exc)
            raise
        self._closed = True
        self._shutdown()
        self._target.__exit__(None, None, None)

    def abort(self) -> None:
        """Stop writing and remove the temporary file; ``path`` is left as it was."""
        if not self._closed:
            self._abort(None)

    def _abort(self, exc: BaseException | None) -> None:
        if self._closed:
            return
        self._closed = True
        self._shutdown()
        file = getattr(self, "_file", None)
        if file is not None:
            file.close()
        exc = exc if exc is not None else RuntimeError("aborted")
        try:
            self._target.__exit__(type(exc), exc, exc.__traceback__)   # removes the temporary file
        except BaseException as raised:
            if raised is not exc:
                raise

    def _shutdown(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, kind, exc, tb) -> None:
        if exc is not None:
            self._abort(exc)
        else:
            self.close()
