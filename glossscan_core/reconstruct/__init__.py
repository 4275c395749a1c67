"""reconstruct: a session folder in, a map set out (OpenEXR maps, previews, report.json).

Stages: calibrated passes → normals and albedo (:mod:`.normals`: photometric stereo §4.2, two
lamps §4.1 or shape from shading §3.2) → regions by albedo colour → specular separation and σ, k
per region and per pixel (:mod:`.gloss`, §3.3 eqs. 1–5), with the joint refinement → histogram-peak
albedo per region (§3.1) → height → files (:mod:`.publish`, streamed band by band). A sheet above
4 Mpx runs these stages on a subsample, then makes its maps in bands of rows (:mod:`.tiles`), so
that memory stays bounded whatever its size. A session whose passes cannot give a result is
refused before the expensive stages (:mod:`.validate`).
"""
import time

import numpy as np

from ..errors import GlossScanError
from ..normals import plan_reconstruction
from ..normals.height import height_bands, height_from_normals
from ..session import load_session
from .gloss import GlossMaps, refine_and_segment, refinement_blocker, segment_without_refinement
from .normals import NormalMaps, estimate_normals
from .passes import open_readers
from .publish import MapSetSink, claim_map_set
from .report import build_report, region_peak_albedo
from .tiles import (
    GLOBAL_PIXELS,
    SheetResult,
    band_stage,
    plan_tiles,
    strided_session,
)
from .validate import check_solved

__all__ = ["reconstruct", "check_options", "NormalMaps", "GlossMaps", "MAX_WINDOW"]

#: the widest window of the per-pixel gloss fit, pixels (1.6 mm at 600 dpi; 31 is the default)
MAX_WINDOW = 1001


def check_options(window, max_regions):
    """GlossScanError unless ``window`` is an odd whole number of pixels from 3 to MAX_WINDOW and
    ``max_regions`` a whole number from 1 to regions.MAX_REGIONS (checked before any work)."""
    from ..regions import MAX_REGIONS
    if isinstance(window, bool) or not isinstance(window, int) or not (3 <= window <= MAX_WINDOW and window % 2):
        raise GlossScanError(f"the gloss window is {window!r} px; give an odd number of pixels from 3 to "
                             f"{MAX_WINDOW} (default 31)")
    if isinstance(max_regions, bool) or not isinstance(max_regions, int) or not 1 <= max_regions <= MAX_REGIONS:
        raise GlossScanError(f"max_regions is {max_regions!r}; give a number of colour regions from 1 to "
                             f"{MAX_REGIONS} (default 6)")


def reconstruct(session_dir, out_dir, method="auto", force=False, window=31, max_regions=6,
                progress=None, joint_refinement=True, max_memory=None, band_rows=None,
                sheet_pixels=GLOBAL_PIXELS, band_map=None):
    """Reconstruct the map set of a session folder into ``out_dir``; returns the report (dict).

    ``out_dir`` is locked for the run (BusyError for a second run); everything is written into a
    staging folder beside it and moved into place at the end, crash-safely, so a failed run leaves
    no partial output (:mod:`glossscan_core.outputs`); an existing non-empty ``out_dir`` is replaced
    only with ``force``, and never when it is, holds or lies inside the session. A session whose passes
    cannot give a result (:mod:`.validate`) raises UnsolvableSessionError before the expensive stages.
    A sheet of more than tiles.GLOBAL_PIXELS is reconstructed in bands of rows (:mod:`.tiles`) within
    ``max_memory`` bytes (None: what the machine has free), or held whole by the global methods
    where that fits (:func:`.tiles.plan_tiles`); ``band_rows`` forces the band height and
    ``sheet_pixels`` sets the most pixels of the sheet stage's subsample (tests, benchmarks);
    ``band_map`` computes the bands elsewhere (:func:`.tiles.band_stage`: on a Dask cluster).
    """
    progress = progress or (lambda message: None)
    t_start = time.perf_counter()
    check_options(window, max_regions)
    # method and registration as `glossscan info` reports them; scan: lights in the scanner frame, rotated
    # passes as scanned; session: what the estimators see, lights in the sheet frame
    plan = plan_reconstruction(load_session(session_dir), method)
    with claim_map_set(plan.session, out_dir, force, progress) as output:
        tiles = plan_tiles(plan.session, window, max_memory, sheet_pixels, band_rows, plan.method)
        return _reconstruct(plan, output, window, max_regions, progress, joint_refinement, t_start, tiles,
                            band_map)


def _reconstruct(plan, output, window, max_regions, progress, joint_refinement, t_start, tiles,
                 band_map):
    timings = {}
    session = plan.session
    progress(f"method {plan.method}: {plan.reason}")

    clock = time.perf_counter()
    readers, registration = open_readers(plan)
    for entry in registration.values():
        if "warning" in entry:
            progress(entry["warning"])
    timings["read"] = time.perf_counter() - clock
    with MapSetSink(output, session) as sink:
        if not tiles.banded:
            sheet = _sheet_stage(session, readers, plan, window, max_regions, progress, joint_refinement,
                                 registration, timings)
            del readers
            clock = time.perf_counter()
            height = height_from_normals(sheet.maps.normal, session.pixel_pitch_mm)
            timings["height"] = time.perf_counter() - clock
            clock = time.perf_counter()
            maps, gloss = sheet.maps, sheet.gloss
            sink.write(slice(0, session.height), albedo=maps.albedo, normal=maps.normal, height=height,
                       normal_confidence=maps.confidence, labels=sheet.labels.astype(np.float32),
                       **({} if gloss is None else {"sigma": gloss.sigma, "k": gloss.k,
                                                    "gloss_confidence": gloss.confidence}))
            timings["write_exr"] = time.perf_counter() - clock
            report, bands = sheet.report, None
        else:
            sub, sub_readers = strided_session(session, readers, tiles.stride)
            progress(f"sheet stage on one row and column in {tiles.stride} ({sub.width} × {sub.height} px)")
            sheet = _sheet_stage(sub, sub_readers, plan, window, max_regions, progress, joint_refinement,
                                 registration, timings).without_maps()
            clock = time.perf_counter()
            bands = band_stage(session, readers, tiles, sheet, window, progress, sink, band_map)
            del readers
            timings["bands"] = time.perf_counter() - clock
            clock = time.perf_counter()
            for rows, z in height_bands(bands.normals.rows, session.height, session.width, session.pixel_pitch_mm,
                                        tiles.band_rows):
                sink.write(rows, height=z)
            bands.normals.remove()
            timings["height"] = time.perf_counter() - clock
            report = bands.report(session, sheet, registration)
        report["tiling"] = tiles.as_dict() if bands is None else tiles.as_dict(bands.starts)
        files = sink.publish(report, timings, t_start)
    progress(f"wrote {len(files)} files to {output.path}")
    return report


def _sheet_stage(session, readers, plan, window, max_regions, progress, joint_refinement,
                 registration, timings):
    """Every stage of the whole chain on ``session``: the whole sheet, or the band stage's subsample
    (:mod:`.tiles`). Returns a :class:`SheetResult`."""
    method, reason = plan.method, plan.reason
    # counted as the passes are read; only the first reflector pass is used
    clipped_counts = {p.file.name: 0 for p in (*session.diffuse_passes, *session.specular_passes[:1])}
    clock = time.perf_counter()
    maps = estimate_normals(session, readers, clipped_counts, progress, method=method)
    timings["normals"] = time.perf_counter() - clock
    warnings = check_solved(session, method, maps, clipped_counts)   # too few solved: an error here
    for warning in warnings:
        progress(f"warning: {warning}")
    clock = time.perf_counter()
    blocker = refinement_blocker(session, joint_refinement)
    if blocker:   # no refinement: the albedo of the normals stage, its colour clusters checked for highlights
        labels, centres, gloss, segmentation = segment_without_refinement(session, readers, maps, max_regions,
                                                                          window, clipped_counts)
        timings["gloss"] = time.perf_counter() - clock
        refinement = {"applied": False, "reason": blocker}
    else:         # regions, gloss fits and the refinement in rounds: one stage
        labels, centres, gloss, refinement, segmentation = refine_and_segment(
            session, readers, maps, max_regions, window, progress, clipped_counts)
        timings["joint_refinement"] = time.perf_counter() - clock

    clock = time.perf_counter()
    peak_albedo = region_peak_albedo(session, readers, maps.unsolved, labels, len(centres))
    report = build_report(session, method, reason, maps, gloss, labels, centres, peak_albedo, clipped_counts,
                          registration, refinement)
    report["segmentation"] = segmentation
    report["warnings"] = warnings
    timings["report"] = time.perf_counter() - clock
    return SheetResult(method, maps, labels, centres, gloss, refinement, peak_albedo, clipped_counts, report)
