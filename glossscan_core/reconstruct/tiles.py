"""Sheets of any size in bounded memory: the sheet's parameters from a subsample, its maps in bands.

A sheet of more than GLOBAL_PIXELS pixels is reconstructed in two stages. The *sheet stage* runs
the whole chain (:func:`glossscan_core.reconstruct.reconstruct`'s stages) on every ``stride``-th
row and column of the passes: the method, the material regions (their L*a*b* centres), the σ, k
of each region under the full model, the gloss fits and noise floors of the reflector pass, the
histogram-peak albedo. The *band stage* then computes every map at full resolution in bands of
full-width rows, each read with ``overlap`` rows above and below for the stages that look at
neighbours (the per-pixel gloss windows), with those parameters fixed: photometric stereo, the
joint refinement with the region's σ, k, the per-pixel σ, k. Only the band and the sheet stage's
subsample are held; the maps go to their files band by band. The band height follows from the
memory the run may use (``--max-memory``, default the memory the machine has free).
"""
import math
import os
from dataclasses import dataclass, replace

import numpy as np

from ..errors import GlossScanError

#: the sheet stage reads at most about this many pixels (every stride-th row and column)
GLOBAL_PIXELS = 4_000_000
#: working memory of the band stage per pixel of a band, bytes (passes, maps, the refinement's
#: samples; measured peak RSS growth over band heights on an A4 print at 600 dpi, 4 passes)
BAND_BYTES_PER_PIXEL = 400
#: working memory of the sheet stage per pixel of its subsample, bytes (the whole chain, four passes)
SHEET_BYTES_PER_PIXEL = 700
#: fewest rows of a band (besides its overlap)
MIN_BAND_ROWS = 32
#: memory the process takes besides the stages: the interpreter, numpy, scipy, the compiled kernels
BASE_BYTES = 400 << 20


def available_memory():
    """Bytes this machine can give a run now: MemAvailable of /proc/meminfo (Linux), else half the
    physical memory."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") // 2
    except (ValueError, OSError, AttributeError):
        return 8 << 30


def parse_memory(text):
    """Bytes from a size such as ``3G``, ``2.5GB``, ``800M``, ``1536MiB`` or a whole number of bytes."""
    units = {"": 1, "B": 1, "K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}
    s = str(text).strip().upper().replace("IB", "").rstrip("B")
    number, unit = (s[:-1], s[-1]) if s and s[-1] in units else (s, "")
    try:
        value = float(number) * units[unit]
    except ValueError:
        raise GlossScanError(f"--max-memory {text!r} is not a size; give bytes or a number with K, M, G or T "
                             "(for example 4G)") from None
    if not math.isfinite(value) or value <= 0:
        raise GlossScanError(f"--max-memory {text!r} must be a positive size, for example 4G")
    return int(value)


@dataclass(frozen=True)
class TilePlan:
    """How a sheet is processed: ``stride`` (1: whole, in one stage), ``band_rows`` rows a band,
    ``overlap`` rows read on each side of a band, ``budget`` the bytes the run may use."""

    stride: int
    band_rows: int
    overlap: int
    budget: int

    @property
    def banded(self):
        """True when the maps are computed in the band stage (the sheet is larger than GLOBAL_PIXELS)."""
        return self.stride > 1

    def as_dict(self, height):
        return {"banded": self.banded, "sheet_stage_stride": self.stride, "band_rows": self.band_rows,
                "bands": -(-height // self.band_rows) if self.banded else 1, "overlap_rows": self.overlap,
                "max_memory_bytes": self.budget}


def plan_tiles(session, window, max_memory=None, global_pixels=GLOBAL_PIXELS, band_rows=None):
    """The :class:`TilePlan` of ``session`` for a gloss ``window`` (px) within ``max_memory`` bytes
    (None: :func:`available_memory`). ``band_rows`` forces the band height (tests, benchmarks).

    Raises GlossScanError when the budget cannot hold the sheet stage and one band of MIN_BAND_ROWS.
    """
    h, w = session.height, session.width
    budget = int(max_memory) if max_memory is not None else available_memory()
    stride = max(1, math.ceil(math.sqrt(h * w / global_pixels)))
    # the gloss windows' cells (window / 5 px) stay aligned from band to band when the overlap and
    # every band start are whole cells; a window and two cells on each side cover the box filter
    # and the bilinear interpolation of the cells
    cell = max(1, window // 5)
    overlap = cell * math.ceil((window + 2 * cell) / cell)
    sheet = SHEET_BYTES_PER_PIXEL * math.ceil(h / stride) * math.ceil(w / stride)
    if stride == 1:
        return TilePlan(1, h, 0, budget)
    if band_rows is None:
        free = budget - BASE_BYTES - sheet
        rows = free // (BAND_BYTES_PER_PIXEL * w) - 2 * overlap
        if rows < MIN_BAND_ROWS:
            need = BASE_BYTES + sheet + BAND_BYTES_PER_PIXEL * w * (MIN_BAND_ROWS + 2 * overlap)
            raise GlossScanError(f"a {w} × {h} px sheet needs at least {need / 2**30:.1f} GiB of memory "
                                 f"(--max-memory is {budget / 2**30:.1f} GiB); give more, or close other programs")
        band_rows = int(rows)
    band_rows = h if band_rows >= h else max(cell, int(band_rows) // cell * cell)
    return TilePlan(stride, band_rows, overlap, budget)


def bands(height, plan):
    """(core rows, read rows) slices of every band of ``plan``: the cores cover 0 … height in order."""
    out = []
    for start in range(0, height, plan.band_rows):
        core = slice(start, min(start + plan.band_rows, height))
        out.append((core, slice(max(0, core.start - plan.overlap), min(height, core.stop + plan.overlap))))
    return out


class RowWindow:
    """The rows ``rows`` of a pass reader, read like a reader of their own (row 0 = rows.start)."""

    def __init__(self, reader, rows):
        self.reader, self.start, self.height = reader, rows.start, rows.stop - rows.start

    def read(self, rows=slice(None)):
        a, b, step = rows.indices(self.height)
        return self.reader.read(slice(self.start + a, self.start + b, step))


class StridedReader:
    """Every ``stride``-th row and column of a pass reader, read like a reader of their own; full
    rows are read a few at a time, so a strided read holds little more than its result."""

    def __init__(self, reader, stride, height, rows_a_read=64):
        self.reader, self.stride, self.height = reader, stride, math.ceil(height / stride)
        self.rows_a_read = rows_a_read

    def read(self, rows=slice(None)):
        a, b, step = rows.indices(self.height)
        picked = range(a, b, step)
        values = clipped = None
        for i in range(0, len(picked), self.rows_a_read):
            part = picked[i:i + self.rows_a_read]
            v, c = self.reader.read(slice(part[0] * self.stride, part[-1] * self.stride + 1, part.step * self.stride))
            if values is None:
                values = np.empty((len(picked), *v[:, ::self.stride].shape[1:]), v.dtype)
                clipped = np.empty(values.shape[:2], bool)
            values[i:i + len(part)] = v[:, ::self.stride]
            clipped[i:i + len(part)] = c[:, ::self.stride]
        if values is None:   # no rows asked
            v, c = self.reader.read(slice(0, 0))
            return v[:, ::self.stride], c[:, ::self.stride]
        return values, clipped


def strided_session(session, readers, stride):
    """(session, readers) of every ``stride``-th row and column: the sheet stage's subsample, at
    ``dpi / stride``."""
    sub = replace(session, height=math.ceil(session.height / stride), width=math.ceil(session.width / stride),
                  dpi=session.dpi / stride)
    return sub, {i: StridedReader(r, stride, session.height) for i, r in readers.items()}


def band_session(session, readers, rows):
    """(session, readers) of the rows ``rows`` of the sheet."""
    return replace(session, height=rows.stop - rows.start), {i: RowWindow(r, rows) for i, r in readers.items()}


#: methods whose normals are local (per pixel): the band stage computes them band by band. Two-lamp
#: photometric stereo (sign propagation) and shape from shading (iterations) are global.
BANDED_METHODS = ("psn",)


@dataclass
class SheetResult:
    """What the sheet stage found: the method it used, its maps (of the whole sheet, or of the
    subsample), region ``labels`` and L*a*b* ``centres``, the GlossMaps, the refinement report,
    the histogram-peak albedo per region, the clipped counts and the report."""

    method: str
    maps: object
    labels: np.ndarray
    centres: np.ndarray
    gloss: object
    refinement: dict
    peak_albedo: np.ndarray
    clipped_counts: dict
    report: dict

    @property
    def region_gloss(self):
        """(σ, k) per region under the full model, or None without the joint refinement."""
        if not self.refinement.get("applied"):
            return None
        return [(r["sigma"], r["k"]) for r in self.refinement["regions"]]


@dataclass
class BandResult:
    """The band stage's maps of the whole sheet and the sums its report needs."""

    maps: object
    labels: np.ndarray
    gloss: object
    sums: object
    clipped_counts: dict
    totals: dict | None
    pixels_above_floor: int

    def report(self, session, sheet, registration):
        """report.json of the whole sheet: the sheet stage's, with the band stage's counts."""
        from .gloss import pixel_figures
        from .report import build_report
        refinement = dict(sheet.refinement)
        if self.totals is not None:
            refinement["pixels"] = pixel_figures(self.totals)
        gloss_report = None
        if sheet.gloss is not None:
            gloss_report = dict(sheet.gloss.report, pixels_above_floor=self.pixels_above_floor)
        report = build_report(session, sheet.method, sheet.report["method_reason"], self.maps,
                              self.gloss if self.gloss is None else _with_report(sheet.gloss, gloss_report),
                              self.labels, sheet.centres, sheet.peak_albedo, self.clipped_counts, registration,
                              refinement, sums=self.sums)
        for key in ("segmentation", "warnings"):
            report[key] = sheet.report[key]
        return report


def _with_report(gloss, report):
    return replace(gloss, report=report)


def band_stage(session, readers, tiles, sheet, window, progress):
    """The maps of the whole sheet, band by band, with the sheet stage's parameters (:class:`SheetResult`)."""
    from ..regions import label_pixels
    from .gloss import GlossMaps, add_totals, estimate_gloss, new_totals, refine_normals
    from .normals import NormalMaps, estimate_normals
    from .report import MapSums
    h, w, c = session.height, session.width, session.channels
    n_regions = len(sheet.centres)
    region_gloss = sheet.region_gloss
    counted = (*session.diffuse_passes, *session.specular_passes[:1])
    clipped_counts = {p.file.name: 0 for p in counted}
    maps = NormalMaps(np.empty((h, w, 3), np.float32), np.empty((h, w, c), np.float32),
                      np.empty((h, w), np.float32), np.empty((h, w), bool), method_report=sheet.maps.method_report)
    labels = np.zeros((h, w), np.uint8)
    gloss = None if sheet.gloss is None else GlossMaps(sheet.gloss.fits, np.empty((h, w), np.float32),
                                                       np.empty((h, w), np.float32), np.empty((h, w), np.float32),
                                                       sheet.gloss.report)
    sums, totals, above = None, None if region_gloss is None else new_totals(), 0
    all_bands = bands(h, tiles)
    for number, (core, read) in enumerate(all_bands, 1):
        sub, sub_readers = band_session(session, readers, read)
        counts = {p.file.name: 0 for p in session.passes}
        band = estimate_normals(sub, sub_readers, counts, method=sheet.method)
        lab = label_pixels(band.albedo, sheet.centres) if n_regions > 1 else np.zeros((sub.height, w), np.uint8)
        inner = slice(core.start - read.start, core.stop - read.start)
        if region_gloss is not None:
            in_core = np.zeros(lab.shape, bool)
            in_core[inner] = True
            # the overlap is refined too (the gloss windows of the core see it), counted in its own band
            add_totals(totals, refine_normals(sub, sub_readers, band, lab, region_gloss, only=in_core))
            refine_normals(sub, sub_readers, band, lab, region_gloss, only=~in_core)
            if n_regions > 1:   # a pixel whose refined albedo is another material's: refined with that one's σ, k
                new = label_pixels(band.albedo, sheet.centres)
                moved = new != lab
                if moved.any():
                    lab = new
                    refine_normals(sub, sub_readers, band, lab, region_gloss, only=moved)
        band_gloss = None
        if gloss is not None:
            band_gloss = estimate_gloss(sub, sub_readers, band.normal, band.albedo, lab, n_regions, ~band.unsolved,
                                        window, counts, given=sheet.gloss)
        for key in ("normal", "albedo", "confidence", "unsolved"):
            getattr(maps, key)[core] = getattr(band, key)[inner]
        labels[core] = lab[inner]
        if band_gloss is not None:
            for key in ("sigma", "k", "confidence"):
                getattr(gloss, key)[core] = getattr(band_gloss, key)[inner]
            above += _count_above(band_gloss, inner)
        part = MapSums.of(NormalMaps(band.normal[inner], band.albedo[inner], band.confidence[inner],
                                     band.unsolved[inner]), lab[inner], n_regions)
        sums = part if sums is None else sums + part
        _count_clipped(readers, counted, counts, core, read, clipped_counts)
        progress(f"band {number} of {len(all_bands)}: rows {core.start}–{core.stop - 1}")
    return BandResult(maps, labels, gloss, sums, clipped_counts, totals, above)


def _count_above(band_gloss, inner):
    """Pixels of the band's core above the specular noise floor (the report's pixels_above_floor)."""
    return int(band_gloss.above_per_row[inner].sum())


def _count_clipped(readers, passes, counts, core, read, clipped_counts):
    """Add the band's clipped pixels of its core rows to ``clipped_counts``: the stages counted the
    rows they read, overlap included, so the overlap's are taken off again."""
    for p in passes:
        n = counts.get(p.file.name, 0)
        for rows in (slice(read.start, core.start), slice(core.stop, read.stop)):
            if rows.stop > rows.start and n:
                n -= int(readers[p.index].read(rows)[1].sum())
        clipped_counts[p.file.name] += n
