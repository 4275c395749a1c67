"""Map sets: the folder of maps of one sheet that ``glossscan reconstruct`` writes.

A map set folder holds one float OpenEXR file per map (:data:`MAP_FILES`: file names, meanings,
compression and half-float choices), ``report.json`` (how the maps were made) and ``preview/``
(16-bit PNGs named as their maps, :attr:`MapFile.preview`; not read back). The file names hold no
word that Blender's Node Wrangler (Principled Texture Setup) takes for a Principled input, so it
wires none of these data maps; map sets written under the earlier names (:attr:`MapFile.legacy`)
still read, and are never written. Every map is H × W pixels, row 0 at the sheet's +y end, in the
sheet frame and pixel units of docs/conventions.md. :meth:`MapSet.read` is the one reader and
:meth:`MapSet.write` writes the maps and :func:`open_map_writer` streams one band by band (tiled,
mip-mapped OpenEXR; :class:`glossscan_core.reconstruct.publish.MapSetSink` publishes a whole folder
with it). No bpy here: the Blender add-on reads map sets with this module.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import ImageError, MapSetError
from .exr_tiles import TiledExrWriter
from .imageio import read_exr

__all__ = ["MapFile", "MapSet", "MAP_FILES", "REQUIRED", "REPORT_FILE", "PREVIEW_DIR", "map_path", "read_map",
           "read_report"]

REPORT_FILE = "report.json"
PREVIEW_DIR = "preview"


@dataclass(frozen=True)
class MapFile:
    """How one map is stored: ``file`` in the folder, ``meaning`` (its ``glossscan:meaning`` EXR
    attribute), ``channels`` (None: as many as the map has; 1: stored as one channel, read back
    as (H, W)), ``compression`` ("none" or "zip", :class:`glossscan_core.exr_tiles.TiledExrWriter`),
    ``half`` (16-bit floats) and ``legacy`` (names earlier map sets gave the file: read, never written)."""

    file: str
    meaning: str
    channels: int | None
    compression: str
    half: bool
    legacy: tuple[str, ...] = ()

    @property
    def preview(self) -> str:
        """The file name of the map's preview PNG in ``preview/``."""
        return Path(self.file).stem + ".png"


#: MapSet field -> how it is stored. Float32 maps, noisy or smooth, shrink by only 2–7 % with ZIP
#: at 5–10× the write time (measured on 8.7 Mpx maps), so only the labels are compressed; labels
#: (exact up to 2048) and confidences need no more than half floats (an A4 label map of two regions
#: writes in 0.24 s instead of 0.45 s, one that changes every pixel in 0.75 s instead of 1.1 s).
MAP_FILES: dict[str, MapFile] = {
    "albedo": MapFile("rho.exr", "linear diffuse reflectance ρ", None, "none", False, ("albedo.exr",)),
    "normal": MapFile("n_xyz.exr", "unit normal xyz in R,G,B, sheet frame = tangent space", 3, "none", False,
                      ("normal.exr",)),
    "height": MapFile("h_mm.exr", "height above the sheet's base plane, mm", 1, "none", False, ("height.exr",)),
    "normal_confidence": MapFile("n_confidence.exr", "photometric-stereo confidence in [0, 1]", 1, "none", True,
                                 ("normal_confidence.exr",)),
    "labels": MapFile("regions.exr", "region label by albedo colour", 1, "zip", True),
    "sigma": MapFile("sigma_rad.exr", "simplified Torrance–Sparrow σ, radians", 1, "none", False,
                     ("roughness.exr",)),
    "k": MapFile("k_px.exr", "simplified Torrance–Sparrow k, pixel units", 1, "none", False, ("specular.exr",)),
    "gloss_confidence": MapFile("sigma_k_confidence.exr", "confidence of the per-pixel σ, k in [0, 1]", 1, "none",
                                True, ("gloss_confidence.exr",)),
}
#: maps every map set holds (reconstruct also always writes height, normal_confidence and labels;
#: a folder of true maps, truth/ of a simulated session, has albedo, normal, height, sigma, k).
REQUIRED = ("albedo", "normal")
#: maps that come together or not at all (no reflector pass: no gloss).
_PAIRED = ("sigma", "k")


#: channel counts a map may have, by MapFile.channels (None: a colour map, grey or RGB)
_CHANNELS = {None: (1, 3)}


def _non_finite(array, half=False) -> int:
    """Values of ``array`` that are NaN or infinite (with ``half``: or beyond float16's ±65504)."""
    array = np.asarray(array)
    if array.size == 0:
        return 0
    lo, hi = array.min(), array.max()   # two reductions; NaN fails both, the mask only when needed
    if np.isfinite(lo) and np.isfinite(hi) and (not half or max(hi, -lo) <= np.finfo(np.float16).max):
        return 0
    if half:
        return int(array.size - np.count_nonzero(np.abs(array) <= np.finfo(np.float16).max))
    return int(array.size - np.count_nonzero(np.isfinite(array)))


def _folder(folder) -> Path:
    folder = Path(folder)
    if not folder.is_dir():
        raise MapSetError(f"map set folder {folder} does not exist (or is not a folder); give the output "
                          "folder of `glossscan reconstruct` (--out)")
    return folder


def map_path(folder, key: str) -> Path:
    """The file of map ``key`` in ``folder``: its name, else the first legacy name the folder holds,
    else its name (a file that does not exist)."""
    spec = MAP_FILES[key]
    folder = Path(folder)
    return next((folder / name for name in (spec.file, *spec.legacy) if (folder / name).is_file()), folder / spec.file)


def read_map(folder, key: str) -> np.ndarray:
    """One map of a map set folder, float32: (H, W, C) for albedo, (H, W, 3) for normal, (H, W)
    otherwise (labels as int32). Raises MapSetError when the file is missing or unreadable."""
    spec = MAP_FILES.get(key)
    if spec is None:
        raise KeyError(f"no map {key!r}; the maps are {', '.join(MAP_FILES)}")
    path = map_path(_folder(folder), key)
    if not path.is_file():
        raise MapSetError(f"{folder} holds no {spec.file} ({spec.meaning}): not a complete map set; "
                          "give a folder written by `glossscan reconstruct`, or reconstruct the session again")
    try:
        array, _ = read_exr(path)
    except ImageError as exc:
        raise MapSetError(f"{exc}; the map is damaged or not a GlossScan map, reconstruct the session again") from exc
    allowed = _CHANNELS.get(spec.channels, (spec.channels,))
    if array.shape[2] not in allowed:
        raise MapSetError(f"{path} has {array.shape[2]} channel(s), not {' or '.join(map(str, allowed))} "
                          f"({spec.meaning}); reconstruct the session again")
    bad = _non_finite(array)
    if bad:
        raise MapSetError(f"{path} holds {bad} non-finite value(s) (NaN or infinite) of {array.size} "
                          f"({spec.meaning}); the map is damaged, reconstruct the session again")
    if spec.channels == 1:
        array = array[..., 0]
    return array.astype(np.int32) if key == "labels" else array


def read_report(folder) -> dict | None:
    """The parsed ``report.json`` of a map set folder, or None when it has none.
    Raises MapSetError when it is unreadable or not a JSON object."""
    path = _folder(folder) / REPORT_FILE
    if not path.is_file():
        return None
    try:
        report = json.loads(path.read_text("utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise MapSetError(f"{path} cannot be read ({exc}); reconstruct the session again") from exc
    if not isinstance(report, dict):
        raise MapSetError(f"{path}: the top level must be a JSON object, not {type(report).__name__}; "
                          "reconstruct the session again")
    return report


@dataclass(eq=False)
class MapSet:
    """The maps of one sheet, each (H, W) or (H, W, C) float32 in the sheet frame; None where absent.

    albedo : (H, W, C) linear diffuse reflectance ρ (C = 3, RGB in the scanner's space).
    normal : (H, W, 3) unit normal (x, y, z), sheet frame = the tangent space of a plane.
    height : (H, W) height above the sheet's base plane, mm.
    sigma : (H, W) simplified Torrance–Sparrow σ, radians (None without a reflector pass).
    k : (H, W) simplified Torrance–Sparrow k, pixel units (with sigma, or None).
    normal_confidence : (H, W) confidence of the normal in [0, 1].
    gloss_confidence : (H, W) confidence of the per-pixel σ, k in [0, 1] (with sigma, or None).
    labels : (H, W) int32 region label by albedo colour (0, 1, ...).
    dpi : scan resolution, pixels per inch (a pixel is 25.4 / dpi mm), from the report; None without one.
    report : the parsed report.json, or None.
    folder : the folder it was read from, or None.
    """

    albedo: np.ndarray | None = None
    normal: np.ndarray | None = None
    height: np.ndarray | None = None
    sigma: np.ndarray | None = None
    k: np.ndarray | None = None
    normal_confidence: np.ndarray | None = None
    gloss_confidence: np.ndarray | None = None
    labels: np.ndarray | None = None
    dpi: float | None = None
    report: dict | None = None
    folder: Path | None = None

    @property
    def maps(self) -> dict[str, np.ndarray]:
        """The maps present, by field name, in the order of :data:`MAP_FILES`."""
        return {key: getattr(self, key) for key in MAP_FILES if getattr(self, key) is not None}

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the maps, pixels."""
        first = next(iter(self.maps.values()), None)
        if first is None:
            raise ValueError("the map set holds no map")
        return first.shape[:2]

    @classmethod
    def read(cls, folder, maps=None) -> MapSet:
        """Read a map set folder.

        ``maps``: the fields to read (e.g. ``("albedo", "normal", "sigma", "k")``); default every
        map the folder holds. Of those asked, albedo and normal must be there, sigma and k come as a
        pair, the others are None where the folder has no file. report.json is read when present.

        Raises MapSetError (a GlossScanError) for a missing folder, a missing or unreadable map, σ
        without k (or k without σ), maps of different sizes, or a report.json that is unreadable or
        gives another size; the message names the file and what to do.
        """
        folder = _folder(folder)
        keys = list(MAP_FILES) if maps is None else list(maps)
        unknown = [key for key in keys if key not in MAP_FILES]
        if unknown:
            raise KeyError(f"no map {', '.join(map(repr, unknown))}; the maps are {', '.join(MAP_FILES)}")
        present = {key for key in keys if map_path(folder, key).is_file()}
        for key in REQUIRED:
            if key in keys and key not in present:
                read_map(folder, key)   # raises: the required map is missing
        if set(_PAIRED) <= set(keys) and len(present & set(_PAIRED)) == 1:
            have, lack = (map_path(folder, k).name for k in sorted(_PAIRED, key=lambda k: k not in present))
            raise MapSetError(f"{folder} holds {have} but not {lack}: σ and k are written together; the map set "
                              "is incomplete, reconstruct the session again")
        report = read_report(folder)   # small: a bad report fails before the maps are read
        arrays, first = {}, None
        for key in (k for k in MAP_FILES if k in keys and k in present):
            array = read_map(folder, key)
            if first is None:
                first, size = key, array.shape[:2]
            elif array.shape[:2] != size:
                raise MapSetError(f"{folder}: {map_path(folder, key).name} is {array.shape[1]} × {array.shape[0]} "
                                  f"px (width × height) but {map_path(folder, first).name} is {size[1]} × {size[0]} "
                                  "px; the maps of one map set have one size; reconstruct the session again")
            arrays[key] = array
        dpi = None
        if report is not None:
            if first is not None and "size_px" in report:
                try:
                    width, height = (int(v) for v in report["size_px"])
                except (TypeError, ValueError):
                    width = height = None
                if (height, width) != tuple(size):
                    raise MapSetError(f"{folder / REPORT_FILE}: size_px {report['size_px']} is not the "
                                      f"{size[1]} × {size[0]} px of {map_path(folder, first).name}; the report is of "
                                      "another map set, reconstruct the session again")
            try:
                dpi = None if report.get("dpi") is None else float(report["dpi"])
            except (TypeError, ValueError):
                raise MapSetError(f"{folder / REPORT_FILE}: dpi {report['dpi']!r} is not a number; "
                                  "reconstruct the session again") from None
        return cls(**arrays, dpi=dpi, report=report, folder=folder)

    def write(self, folder, attributes=None, durable: bool = True) -> list[str]:
        """Write every map present into ``folder`` (which must exist) as :data:`MAP_FILES` says,
        each file atomically (:func:`open_map_writer`); returns the file names written. The EXR
        headers get ``glossscan:dpi`` (when ``dpi`` is set), ``attributes`` (str → str) and
        ``glossscan:meaning``. ``durable`` False leaves the fsync to the caller
        (:func:`glossscan_core.imageio.sync_tree`). report.json is the caller's. Raises
        MapSetError, before writing any file, when a map holds a non-finite value."""
        folder = Path(folder)
        for key, array in self.maps.items():
            check_finite(key, array)
        written = []
        for key, array in self.maps.items():
            h, w = array.shape[:2]
            with open_map_writer(folder, key, h, w, array, self.dpi, attributes, durable) as out:
                out.write_rows(array)
            written.append(MAP_FILES[key].file)
        return written


#: tile edge of the map files, pixels
MAP_TILE = 256


def check_finite(key, array) -> None:
    """MapSetError when map ``key`` holds a non-finite value (or one beyond its half-float range):
    no map set holds one, it is a bug in what computed the map."""
    bad = _non_finite(array, MAP_FILES[key].half)
    if bad:
        raise MapSetError(f"the {key} map ({MAP_FILES[key].file}) holds {bad} non-finite value(s) "
                          f"(NaN, infinite or beyond its float range) of {np.asarray(array).size}; nothing "
                          "was written — this is a bug in GlossScan, please report it with the session")


def open_map_writer(folder, key, height, width, like, dpi=None, attributes=None, durable=True) -> TiledExrWriter:
    """The writer of map ``key``'s file in ``folder``: a tiled, mip-mapped OpenEXR of ``height`` ×
    ``width`` px streamed in bands of rows (:class:`glossscan_core.exr_tiles.TiledExrWriter`), with
    the channels of ``like`` (a band of the map: Y, or R, G, B), the compression and precision of
    :data:`MAP_FILES`, and ``glossscan:dpi``, ``attributes`` and ``glossscan:meaning`` in its header."""
    spec = MAP_FILES[key]
    like = np.asarray(like)
    count = 1 if like.ndim == 2 else like.shape[2]
    channels = {1: ("Y",), 3: ("R", "G", "B")}.get(count)
    if channels is None:
        raise ValueError(f"the {key} map has {count} channels; a map has 1 or 3")
    head = {} if dpi is None else {"glossscan:dpi": str(dpi)}
    return TiledExrWriter(Path(folder) / spec.file, int(height), int(width), channels, half=spec.half,
                          compression=spec.compression, tile=MAP_TILE, mipmap=True,
                          attributes={**head, **(attributes or {}), "glossscan:meaning": spec.meaning},
                          durable=durable)
