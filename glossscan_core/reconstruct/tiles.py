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
memory the run may use (``--max-memory``, default the memory the machine has free) and from the
memory the bands before it were measured to take (:class:`AdaptiveBands`). The global methods
hold a large sheet whole where the memory allows (:func:`plan_tiles`).
"""
import math
import os
from dataclasses import dataclass, replace

import numpy as np

from ..errors import GlossScanError

#: the sheet stage reads at most about this many pixels (every stride-th row and column)
GLOBAL_PIXELS = 4_000_000
#: working memory of the band stage per pixel of a band by method, bytes: psn, the passes' band,
#: its maps and the refinement's samples (measured 108 from the peak resident memory at 512 and
#: 2048 rows a band on an A4 print at 600 dpi, 4 passes, with the joint refinement); ps2, the
#: two-lamp chain on the band (measured 488 from the peak resident memory of whole reconstructs of
#: 512² and 1024² px prints, three passes); sfs, one SFS run on the band (at most the whole
#: chain's, WHOLE_BYTES_PER_PIXEL); with a margin
BAND_BYTES_PER_PIXEL = {"psn": 120, "ps2": 600, "sfs": 750}
#: memory of a whole reconstruct per pixel for the methods held whole above GLOBAL_PIXELS, bytes:
#: ps2 as above, sfs its SFS runs (measured 616 from whole reconstructs of 512² and 768² px prints,
#: two passes); with a margin
WHOLE_BYTES_PER_PIXEL = {"ps2": 600, "sfs": 750}
#: working memory of the sheet stage per pixel of its subsample, bytes (the whole chain on four
#: passes: measured 137 on the A4 print's 3.9 Mpx subsample and on an A3 print's at 1200 dpi)
SHEET_BYTES_PER_PIXEL = 150
#: the map files' writers hold a tile row of every level of every channel (12 channels, 256 rows,
#: float32, levels summing to twice level 0): bytes per column of the sheet
WRITER_BYTES_PER_COLUMN = 2 * 256 * 12 * 4
#: fewest rows of a band (besides its overlap)
MIN_BAND_ROWS = 32
#: rows read on each side of a band by shape from shading, whose solution a band's free edge moves
#: over more rows than the gloss windows look at
SFS_OVERLAP_ROWS = 128
#: memory the process takes besides the stages: the interpreter, numpy, scipy, the compiled kernels,
#: the pass readers (measured 180 MB once a session's passes are open)
BASE_BYTES = 256 << 20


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
    #: rows of the gloss windows' cells: every band starts on a whole cell
    cell: int = 1
    #: the band height follows the memory the bands are measured to take (not given by --band-rows)
    adaptive: bool = False

    @property
    def banded(self):
        """True when the maps are computed in the band stage (the sheet is larger than GLOBAL_PIXELS)."""
        return self.stride > 1

    def as_dict(self, starts=(0,)):
        """report.json → tiling, with the first rows of the bands made (a sheet held whole: only
        that, so its report does not depend on the memory the machine had free)."""
        if not self.banded:
            return {"banded": False, "bands": 1}
        return {"banded": True, "sheet_stage_stride": self.stride, "bands": len(starts),
                "band_starts": list(starts), "first_band_rows": self.band_rows,
                "band_rows_from_measured_memory": self.adaptive, "overlap_rows": self.overlap,
                "max_memory_bytes": self.budget}


def plan_tiles(session, window, max_memory=None, global_pixels=GLOBAL_PIXELS, band_rows=None, method="psn"):
    """The :class:`TilePlan` of ``session`` for a gloss ``window`` (px) within ``max_memory`` bytes
    (None: :func:`available_memory`) by ``method``. ``band_rows`` forces the band height (tests,
    benchmarks).

    A sheet of more than ``global_pixels`` is banded, except by the global methods (two-lamp
    photometric stereo, shape from shading) where the budget holds the sheet whole
    (WHOLE_BYTES_PER_PIXEL) and ``band_rows`` is not given, since their signs, lobes and shape are
    then found over the whole sheet, not band by band. Raises GlossScanError when the budget cannot
    hold the sheet stage and one band of MIN_BAND_ROWS.
    """
    h, w = session.height, session.width
    if band_rows is not None and (isinstance(band_rows, bool) or not isinstance(band_rows, int) or band_rows < 1):
        raise GlossScanError(f"--band-rows {band_rows!r}: give a whole number of rows from 1")
    budget = int(max_memory) if max_memory is not None else available_memory()
    stride = max(1, math.ceil(math.sqrt(h * w / global_pixels)))
    if stride > 1 and method in WHOLE_BYTES_PER_PIXEL and band_rows is None \
            and BASE_BYTES + WHOLE_BYTES_PER_PIXEL[method] * h * w <= budget:
        stride = 1
    # the gloss windows' cells (window / 5 px) stay aligned from band to band when the overlap and
    # every band start are whole cells; a window and two cells on each side cover the box filter
    # and the bilinear interpolation of the cells
    cell = max(1, window // 5)
    overlap = cell * math.ceil(max(window + 2 * cell, SFS_OVERLAP_ROWS if method == "sfs" else 0) / cell)
    if stride == 1:
        return TilePlan(1, h, 0, budget)
    if band_rows is None:
        # the sheet stage's maps are let go before the bands start: the larger of the two stages counts
        sheet = (BASE_BYTES + max(SHEET_BYTES_PER_PIXEL, WHOLE_BYTES_PER_PIXEL.get(method, 0))
                 * math.ceil(h / stride) * math.ceil(w / stride))
        per_pixel = BAND_BYTES_PER_PIXEL[method]
        rows = (budget - BASE_BYTES - WRITER_BYTES_PER_COLUMN * w) // (per_pixel * w) - 2 * overlap
        if rows < MIN_BAND_ROWS or sheet > budget:
            need = max(sheet, BASE_BYTES + w * (WRITER_BYTES_PER_COLUMN
                                                + per_pixel * (MIN_BAND_ROWS + 2 * overlap)))
            given = "--max-memory" if max_memory is not None else "free memory"
            raise GlossScanError(f"a {w} × {h} px sheet needs at least {need / 2**30:.1f} GiB of memory, and the "
                                 f"run may use {budget / 2**30:.1f} GiB ({given}); give a larger --max-memory, or "
                                 "close other programs")
        # the first band at half the model's height: the bands that follow take the measured cost
        band_rows, adaptive = int(rows) // 2, resident_memory() is not None
    else:
        adaptive = False
    band_rows = h if band_rows >= h else max(cell, int(band_rows) // cell * cell)
    return TilePlan(stride, band_rows, overlap, budget, cell, adaptive)


def bands(height, plan):
    """(core rows, read rows) slices of every band of ``plan``: the cores cover 0 … height in order."""
    return [band_at(start, plan.band_rows, height, plan.overlap) for start in range(0, height, plan.band_rows)]


def band_at(start, rows, height, overlap):
    """(core rows, read rows) of the band of ``rows`` rows from row ``start``."""
    core = slice(start, min(start + rows, height))
    return core, slice(max(0, core.start - overlap), min(height, core.stop + overlap))


def resident_memory():
    """(resident, peak resident) bytes of this process from /proc/self/status (Linux), or None."""
    try:
        with open("/proc/self/status") as f:
            fields = dict(line.split(":", 1) for line in f if line.startswith(("VmRSS", "VmHWM")))
        return int(fields["VmRSS"].split()[0]) * 1024, int(fields["VmHWM"].split()[0]) * 1024
    except (OSError, KeyError, ValueError):
        return None


def _reset_peak():
    """Start this process's peak resident memory (VmHWM) again from its resident memory (Linux)."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


class AdaptiveBands:
    """The (core, read) rows of the bands of a sheet. With ``plan.adaptive`` each band is as high as
    the memory left allows at the cost per pixel the bands before it were measured to take (their
    peak resident memory above what the process held before them; the first band is the plan's);
    otherwise the plan's bands (:func:`bands`). Iterate once, and make each band before asking for
    the next: the next height depends on it."""

    def __init__(self, height, width, plan):
        self.height, self.width, self.plan = height, width, plan
        self.rows, self.cost, self.made = plan.band_rows, 0.0, 0

    def __iter__(self):
        start = 0
        while start < self.height:
            core, read = band_at(start, self.rows, self.height, self.plan.overlap)
            before = resident_memory() if self.plan.adaptive and _reset_peak() else None
            yield core, read
            self.made += 1
            after = resident_memory() if before else None
            if after:
                self.cost = max(self.cost, max(after[1] - before[0], 1) / ((read.stop - read.start) * self.width))
                rows = int((0.95 * self.plan.budget - after[0]) / (self.cost * self.width)) - 2 * self.plan.overlap
                self.rows = max(MIN_BAND_ROWS, rows) // self.plan.cell * self.plan.cell
            start = core.stop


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


#: methods the band stage runs band by band: photometric stereo is per pixel; two-lamp photometric
#: stereo, whose signs are propagated and whose lobes are fitted over what it is given, runs on each
#: band (with its overlap) of a sheet too large to hold whole, the sign components cut by the band's
#: edges signed as in the sheet stage's solution (reconstruct.normals.SheetGradients); shape from shading, global, runs on
#: each band from the sheet stage's solution, upsampled, under its regions, albedo and lobe
#: (reconstruct.normals.SFSBandModel), over the pyramid levels between the two resolutions.
BANDED_METHODS = ("psn", "ps2", "sfs")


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

    def without_maps(self):
        """This result without its maps (the band stage needs only the parameters, the region labels
        and reports, and where the joint refinement ran, its normals and the pixels it rescued)."""
        from .normals import NormalMaps
        gloss = None if self.gloss is None else replace(self.gloss, sigma=None, k=None, confidence=None,
                                                        above_per_row=None)
        refined = self.maps.rescued is not None
        return replace(self, maps=NormalMaps(self.maps.normal if refined else None, None, None, None,
                                             method_report=self.maps.method_report,
                                             band_model=self.maps.band_model, rescued=self.maps.rescued),
                       gloss=gloss)

    @property
    def region_gloss(self):
        """(σ, k) per region under the full model, or None without the joint refinement."""
        if not self.refinement.get("applied"):
            return None
        return [(r["sigma"], r["k"]) for r in self.refinement["regions"]]


@dataclass
class BandResult:
    """What the band stage wrote, as the sums its report needs, and its normals' scratch file."""

    sums: object
    clipped_counts: dict
    totals: dict | None
    pixels_above_floor: int
    normals: "NormalScratch"
    #: the first row of every band
    starts: list

    def report(self, session, sheet, registration):
        """report.json of the whole sheet: the sheet stage's, with the band stage's counts."""
        from .gloss import pixel_figures
        from .report import build_report
        refinement = dict(sheet.refinement)
        if self.totals is not None:
            refinement["pixels"] = pixel_figures(self.totals)
        gloss = None
        if sheet.gloss is not None:
            gloss = replace(sheet.gloss, report=dict(sheet.gloss.report, pixels_above_floor=self.pixels_above_floor))
        report = build_report(session, sheet.method, sheet.report["method_reason"], sheet.maps, gloss, None,
                              sheet.centres, sheet.peak_albedo, self.clipped_counts, registration, refinement,
                              sums=self.sums)
        for key in ("segmentation", "warnings"):
            report[key] = sheet.report[key]
        return report


class NormalScratch:
    """The band stage's normals (H, W, 3) float32 in a file, for the height's second look at them:
    written band by band, read back by rows, never mapped (so never resident as a whole)."""

    def __init__(self, path, width):
        self.path, self.row_bytes = path, width * 3 * 4
        self.width = width
        self._file = open(path, "xb")

    def append(self, normal):
        self._file.write(np.ascontiguousarray(normal, np.float32).tobytes())

    def rows(self, rows):
        self._file.flush()
        n = rows.stop - rows.start
        with open(self.path, "rb") as f:
            f.seek(rows.start * self.row_bytes)
            data = np.frombuffer(f.read(n * self.row_bytes), np.float32)
        return data.reshape(n, self.width, 3)

    def remove(self):
        self._file.close()
        self.path.unlink(missing_ok=True)


@dataclass(frozen=True)
class BandParameters:
    """What a band needs of the sheet stage (small, so that it travels to another process: at most
    the sheet stage's two gradient maps, 8 bytes a pixel of its subsample, for two lamps and shape from shading): the
    method, the regions' L*a*b* ``centres``, their (σ, k) under the full model (None without the
    joint refinement), the gloss fits and noise of the reflector pass (GlossMaps without its maps,
    or None), the gloss ``window`` (px), what the method needs of the sheet stage's normals
    (NormalMaps.band_model: two-lamp photometric stereo's solution, shape from shading's solution
    and model, else None) and, where there is more than one region, the sheet stage's ``labels``
    (1 byte a pixel of its subsample, every ``stride``-th row and column of the sheet): a band's
    regions are those labels upsampled (:func:`~glossscan_core.regions.upsample_labels`), since
    colour alone does not tell every region apart (:func:`~glossscan_core.regions.split_by_gloss`)
    and a lamp's lobe lifts the photometric-stereo albedo of a glossy material toward another's.
    ``near_rescued`` and ``refined_normal``: the sheet stage's pixels within one sample of one that
    the refinement's extra starts moved to another minimum, and its normals
    (:meth:`band_may_restart`, :meth:`band_neighbour_start`), or None."""

    method: str
    centres: np.ndarray
    region_gloss: list | None
    gloss: object
    window: int
    normals_model: object = None
    labels: np.ndarray | None = None
    stride: int = 1
    near_rescued: np.ndarray | None = None
    refined_normal: np.ndarray | None = None

    @classmethod
    def of(cls, sheet, window, stride):
        """The parameters of a :class:`SheetResult` made on every ``stride``-th row and column."""
        from .gloss import near_rescued
        rescued = sheet.maps.rescued
        return cls(sheet.method, sheet.centres, sheet.region_gloss, sheet.without_maps().gloss, window,
                   sheet.maps.band_model, sheet.labels if len(sheet.centres) > 1 else None, stride,
                   None if rescued is None else near_rescued(rescued),
                   None if rescued is None else sheet.maps.normal)

    def band_may_restart(self, read, width):
        """(rows of ``read``, ``width``) bool: the band's pixels that the refinement may solve from
        extra starts, those whose sheet-stage sample is :attr:`near_rescued` (None: every pixel).
        Where the sheet stage's extra starts found no other minimum, the band's find none either:
        on an 8.7 Mpx print at 600 dpi they took 17 of the local fits' 31 thread-seconds and
        moved 0–1.2 % of the pixels of each part of it."""
        if self.near_rescued is None:
            return None
        near = self.near_rescued
        ys = np.minimum(np.arange(read.start, read.stop) // self.stride, near.shape[0] - 1)
        xs = np.minimum(np.arange(width) // self.stride, near.shape[1] - 1)
        return near[np.ix_(ys, xs)]

    def band_neighbour_start(self, read, width):
        """``rows`` → (rows, ``width``, 3) float32: the sheet stage's normals bilinearly interpolated
        at the rows ``rows`` of the band read as ``read``, a start that lies in the minimum the sheet
        stage found around each pixel (None without a refinement)."""
        if self.refined_normal is None:
            return None
        c = self.refined_normal
        xs = np.arange(width) / self.stride
        x0 = np.minimum(np.floor(xs).astype(int), c.shape[1] - 1)
        x1, fx = np.minimum(x0 + 1, c.shape[1] - 1), (xs - x0).astype(np.float32)

        def start(rows):      # the four samples' weighted sum, in place: two arrays of the rows at a time
            ys = np.arange(read.start + rows.start, read.start + rows.stop) / self.stride
            y0 = np.minimum(np.floor(ys).astype(int), c.shape[0] - 1)
            y1, fy = np.minimum(y0 + 1, c.shape[0] - 1), (ys - y0).astype(np.float32)
            n = np.zeros((len(ys), width, 3), np.float32)
            for y, wy in ((y0, 1 - fy), (y1, fy)):
                for x, wx in ((x0, 1 - fx), (x1, fx)):
                    term = c[np.ix_(y, x)]
                    term *= (wy[:, None] * wx[None, :])[..., None]
                    n += term
            n /= np.maximum(np.sqrt(np.einsum("rwi,rwi->rw", n, n)), 1e-6)[..., None]
            return n
        return start

    def band_labels(self, read, width, albedo):
        """Region labels (rows of ``read``, ``width``) uint8 of a band whose ``albedo`` is given."""
        from ..regions import upsample_labels
        if self.labels is None:
            return np.zeros(albedo.shape[:2], np.uint8)
        return upsample_labels(self.labels, self.stride, read, width, albedo, self.centres)


@dataclass
class BandOutput:
    """One band's maps of its core rows (keys of maps.MAP_FILES but the height), its normals, the
    sums of its report figures, its clipped pixels counted over the rows it read and its
    refinement sums (or None)."""

    core: slice
    read: slice
    maps: dict
    sums: object
    counts: dict
    totals: dict | None
    above: int


def compute_band(session, readers, params, core, read):
    """The maps of the rows ``core`` of the sheet, read with the rows ``read`` around them, with the
    sheet stage's :class:`BandParameters`: a :class:`BandOutput`."""
    from .gloss import estimate_gloss, refine_normals
    from .normals import NormalMaps, estimate_normals
    from .report import MapSums
    w, n_regions = session.width, len(params.centres)
    sub, sub_readers = band_session(session, readers, read)
    counts = {p.file.name: 0 for p in session.passes}
    band = estimate_normals(sub, sub_readers, counts, method=params.method,
                            band=None if params.normals_model is None else (params.normals_model, read, session.height))
    lab = params.band_labels(read, w, band.albedo)
    inner = slice(core.start - read.start, core.stop - read.start)
    totals = None
    if params.region_gloss is not None:
        in_core = np.zeros(lab.shape, bool)
        in_core[inner] = True
        starts = {"may_restart": params.band_may_restart(read, w), "neighbour_start": params.band_neighbour_start(read, w)}
        # the overlap is refined too (the gloss windows of the core see it), counted in its own band
        totals = refine_normals(sub, sub_readers, band, lab, params.region_gloss, only=in_core, **starts)
        refine_normals(sub, sub_readers, band, lab, params.region_gloss, only=~in_core, **starts)
        if n_regions > 1:   # where regions meet, a pixel whose refined albedo is the other's: refined with its σ, k
            new = params.band_labels(read, w, band.albedo)
            moved = new != lab
            if moved.any():
                lab = new
                refine_normals(sub, sub_readers, band, lab, params.region_gloss, only=moved, **starts)
    maps = {"albedo": band.albedo[inner], "normal": band.normal[inner],
            "normal_confidence": band.confidence[inner], "labels": lab[inner].astype(np.float32)}
    above = 0
    if params.gloss is not None:
        g = estimate_gloss(sub, sub_readers, band.normal, band.albedo, lab, n_regions, ~band.unsolved,
                           params.window, counts, given=params.gloss)
        maps.update(sigma=g.sigma[inner], k=g.k[inner], gloss_confidence=g.confidence[inner])
        above = int(g.above_per_row[inner].sum())
    sums = MapSums.of(NormalMaps(band.normal[inner], band.albedo[inner], band.confidence[inner],
                                 band.unsolved[inner]), lab[inner], n_regions)
    return BandOutput(core, read, {key: np.ascontiguousarray(v) for key, v in maps.items()}, sums, counts,
                      totals, above)


_opened = {}


def band_task(session_dir, params, core, read):
    """:func:`compute_band` of the session folder ``session_dir`` in this process (a Dask worker's):
    the session and its readers are opened once per process and kept while session.json is unchanged."""
    from pathlib import Path

    from ..normals import plan_reconstruction
    from ..session import load_session
    from .passes import open_readers
    stamp = (str(session_dir), params.method, (Path(session_dir) / "session.json").stat().st_mtime_ns)
    if stamp not in _opened:
        _opened.clear()
        plan = plan_reconstruction(load_session(session_dir), params.method)
        _opened[stamp] = (plan.session, open_readers(plan)[0])
    session, readers = _opened[stamp]
    return compute_band(session, readers, params, core, read)


def dask_band_map(client, session_dir, ahead=None):
    """A ``band_map`` for :func:`band_stage` that runs each band as a task (:func:`band_task`) on the
    Dask cluster of ``client``, at most ``ahead`` (default twice the cluster's threads) at a time,
    and yields their outputs in order, so that the bands held stay bounded."""
    from collections import deque

    def band_map(params, items):
        limit = ahead or max(2, 2 * sum(client.nthreads().values()))
        shared = client.scatter(params, broadcast=True)
        pending, items = deque(), iter(items)
        for core, read in items:
            pending.append(client.submit(band_task, session_dir, shared, core, read, pure=False, retries=3))
            if len(pending) >= limit:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()

    return band_map


def band_stage(session, readers, tiles, sheet, window, progress, sink, band_map=None):
    """Every map but the height of the whole sheet into ``sink`` (a MapSetSink), band by band, with the
    sheet stage's parameters (:class:`SheetResult`); returns a :class:`BandResult`.

    ``band_map(params, items)``: an iterator of the :class:`BandOutput` of each (core, read) of
    ``items``, in their order, made with the :class:`BandParameters` ``params`` (None: each band made
    here as it is asked for); :func:`glossscan_core.batch` gives :func:`dask_band_map`, which runs
    the bands as tasks of a Dask cluster (:func:`band_task`).
    """
    from .gloss import add_totals, new_totals
    params = BandParameters.of(sheet, window, tiles.stride)
    counted = (*session.diffuse_passes, *session.specular_passes[:1])
    clipped_counts = {p.file.name: 0 for p in counted}
    normals = NormalScratch(sink.folder / ".normals.scratch", session.width)
    sums, totals, above, starts = None, None if params.region_gloss is None else new_totals(), 0, []
    if band_map is None:    # here: each band's height from the memory the ones before it took
        all_bands = AdaptiveBands(session.height, session.width, tiles)
        results = (compute_band(session, readers, params, core, read) for core, read in all_bands)
    else:                   # on a cluster: the plan's bands, several at a time
        all_bands = bands(session.height, tiles)
        results = band_map(params, all_bands)
    for number, out in enumerate(results, 1):
        starts.append(out.core.start)
        sink.write(out.core, **out.maps)
        normals.append(out.maps["normal"])
        sums = out.sums if sums is None else sums + out.sums
        if totals is not None:
            add_totals(totals, out.totals)
        above += out.above
        _count_clipped(readers, counted, out.counts, out.core, out.read, clipped_counts)
        progress(f"band {number}: rows {out.core.start}–{out.core.stop - 1} of {session.height}")
        del out     # written: not held while the next band is made
    return BandResult(sums, clipped_counts, totals, above, normals, starts)


def _count_clipped(readers, passes, counts, core, read, clipped_counts):
    """Add the band's clipped pixels of its core rows to ``clipped_counts``: the stages counted the
    rows they read, overlap included, so the overlap's are taken off again."""
    for p in passes:
        n = counts.get(p.file.name, 0)
        for rows in (slice(read.start, core.start), slice(core.stop, read.stop)):
            if rows.stop > rows.start and n:
                n -= int(readers[p.index].read(rows)[1].sum())
        clipped_counts[p.file.name] += n
