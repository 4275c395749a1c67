"""Publishing a map set: every file written into a staging folder, then moved into place.

The output is claimed, staged and published by :mod:`glossscan_core.outputs` (checks, lock,
journal, recovery); the maps are streamed band by band into their files
(:func:`glossscan_core.maps.open_map_writer`); this adds the previews and report.json.
"""
import json
import time

import numpy as np

from ..imageio import atomic_write_text, sync_tree, write_png16
from ..maps import MAP_FILES, PREVIEW_DIR, REPORT_FILE, check_finite, open_map_writer
from ..outputs import claim_output, writing
from ..relight import to_display

#: longest edge of the PNG previews, pixels.
PREVIEW_EDGE = 1024
#: about how many bytes a map set takes per pixel: float32 albedo, normal (3 channels each), height,
#: σ and k; half-float confidences; previews and report.json.
BYTES_PER_PIXEL = 48


def claim_map_set(session, out_dir, force, progress):
    """Claim ``out_dir`` for the map set of ``session`` (:func:`glossscan_core.outputs.claim_output`):
    never the session, inside it or around it; locked for the run; leftovers of a stopped run recovered."""
    return claim_output(out_dir, inputs=[("the session", session.root)], force=force, progress=progress,
                        need_bytes=BYTES_PER_PIXEL * session.width * session.height)


def json_ready(value):
    """``value`` with every non-finite float (a matte region's linear fit, say) as None: report.json
    is strict JSON, which has no NaN or Infinity."""
    if isinstance(value, dict):
        return {key: json_ready(v) for key, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if np.isfinite(value) else None
    return value


def _normalised(x):
    lo, hi = np.nanpercentile(x, [0.5, 99.5])
    return np.clip((x - lo) / max(hi - lo, 1e-12), 0, 1)


class MapSetSink:
    """A map set written band by band into a staging folder of ``output``, then published.

    :meth:`write` takes the rows ``rows`` of any maps (keys of :data:`MAP_FILES`), each map's rows
    in order from row 0; each file is a tiled, mip-mapped EXR streamed as its rows come
    (:func:`glossscan_core.maps.open_map_writer`), and every PREVIEW_EDGE-th row is kept for the
    previews. :meth:`publish` writes the previews and report.json, syncs and publishes the folder.
    A failed write raises OutputError and leaves nothing. Used as a context manager: leaving it by
    an exception removes the partial files.
    """

    def __init__(self, output, session):
        self.output, self.session = output, session
        self.folder = output.staging()
        self.step = max(1, int(np.ceil(max(session.height, session.width) / PREVIEW_EDGE)))
        self.attributes = {"glossscan:session": str(session.root)}
        self.writers, self.previews = {}, {}

    def write(self, rows, **maps):
        for key, array in maps.items():
            check_finite(key, array)
            writer = self.writers.get(key)
            if writer is None:
                with writing(self.output.path):
                    writer = self.writers[key] = open_map_writer(
                        self.folder, key, self.session.height, self.session.width, array, self.session.dpi,
                        self.attributes, durable=False)
            with writing(self.output.path):
                writer.write_rows(array)
            first = -rows.start % self.step
            self.previews.setdefault(key, []).append(np.array(array[first::self.step, ::self.step]))

    def close(self):
        with writing(self.output.path):
            for writer in self.writers.values():
                writer.close()

    def abort(self):
        for writer in self.writers.values():
            writer.abort()

    def __enter__(self):
        return self

    def __exit__(self, kind, exc, tb):
        if exc is not None:
            self.abort()

    def preview(self, key):
        """The rows kept of map ``key`` (every ``step``-th row and column), or None."""
        parts = self.previews.get(key)
        return None if not parts else np.concatenate(parts)

    def publish(self, report, timings, t_start):
        """Close the maps, write previews and report.json, sync and publish; returns the file list."""
        clock = time.perf_counter()
        self.close()
        timings["write_exr"] = timings.get("write_exr", 0.0) + time.perf_counter() - clock
        tmp = self.folder
        with writing(self.output.path):
            clock = time.perf_counter()
            preview = tmp / PREVIEW_DIR
            preview.mkdir()
            albedo, normal, height = (self.preview(k) for k in ("albedo", "normal", "height"))
            write_png16(preview / MAP_FILES["albedo"].preview, to_display(albedo))
            write_png16(preview / MAP_FILES["normal"].preview, 0.5 * normal + 0.5)
            write_png16(preview / MAP_FILES["height"].preview, _normalised(height))
            if self.preview("sigma") is not None:
                write_png16(preview / MAP_FILES["sigma"].preview, np.clip(self.preview("sigma"), 0, 1))
                write_png16(preview / MAP_FILES["k"].preview, _normalised(self.preview("k")))
            timings["write_previews"] = time.perf_counter() - clock
            clock = time.perf_counter()
            sync_tree(tmp)   # every map durable before the folder is published (publish's own sync then finds them clean)
            timings["sync"] = time.perf_counter() - clock
            timings["total"] = time.perf_counter() - t_start
            report["timings_s"] = {key: round(v, 3) for key, v in timings.items()}
            report["files"] = sorted(str(p.relative_to(tmp)) for p in tmp.rglob("*") if p.is_file()) + [REPORT_FILE]
            report.update(json_ready(report))   # the caller's report is the file's
            atomic_write_text(tmp / REPORT_FILE, json.dumps(report, indent=2, allow_nan=False) + "\n")
        self.output.publish(tmp)   # moved into place with a journal (glossscan_core.outputs)
        return report["files"]
