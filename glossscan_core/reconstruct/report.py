"""report.json of a map set: what was done, why, and the measured diagnostics of every stage,
with the §3.1 histogram-peak albedo per region that it reports."""
from dataclasses import dataclass

import numpy as np

from .. import __version__
from ..albedo import histogram_peak_albedo
from ..parallel import map_chunks
from .passes import BAND_ROWS, chunk_rows


def region_peak_albedo(session, readers, unsolved, labels, regions):
    """§3.1 albedo of each of the ``regions`` regions, (R, C): the histogram peak of the first lamp
    pass, on a grid of about 4 Mpx; NaN for a region with no solved, unclipped pixel there."""
    first = session.diffuse_passes[0]
    step = max(1, int(np.ceil(np.sqrt(session.height * session.width / 4e6))))
    values, clipped = readers[first.index].read(slice(None, None, step))
    grid = (slice(None, None, step), slice(None, None, step))
    peak = histogram_peak_albedo(values[:, ::step], first.light.direction,
                                 ~clipped[:, ::step] & ~unsolved[grid], labels[grid])
    out = np.full((regions, peak.shape[1]), np.nan)
    out[:min(regions, len(peak))] = peak[:regions]   # a region off the grid has no row
    return out


def build_report(session, method, reason, maps, gloss, labels, centres, peak_albedo, clipped_counts,
                 registration, refinement, sums=None):
    """The report dict (report.json without its timings and file list, which publishing adds).

    maps: NormalMaps; gloss: GlossMaps or None; centres: (R, 3) CIE L*a*b* of the regions;
    peak_albedo: :func:`region_peak_albedo` (None in the report where NaN); clipped_counts: clipped pixels per pass file.
    ``sums``: :class:`MapSums` of the whole sheet where ``maps`` and ``labels`` are only a part of it
    (the sheet stage of a banded run).
    """
    sums = sums or MapSums.of(maps, labels, len(centres))
    report = {
        "glossscan": __version__, "session": str(session.root), "method": method, "method_reason": reason,
        "size_px": [session.width, session.height], "dpi": session.dpi,
        "size_mm": [round(session.width * session.pixel_pitch_mm, 3), round(session.height * session.pixel_pitch_mm, 3)],
        "clipped_pixels": clipped_counts,
        "passes_unused": [p.file.name for p in session.specular_passes[1:]],
        "unsolved_pixels": sums.unsolved,
        "normal_confidence_mean": sums.confidence_sum / max(sums.count, 1),
        "regions": [], "gloss": gloss.report if gloss else None,
        "normals": maps.method_report,
        "registration": registration or None, "joint_refinement": refinement,
    }
    pixels, albedo_sums = sums.region_pixels, sums.region_albedo
    for r, lab in enumerate(centres):
        entry = {"label": r, "lab": [round(float(v), 2) for v in lab], "pixels": int(pixels[r]),
                 "albedo_histogram_peak": [round(float(v), 5) if np.isfinite(v) else None for v in peak_albedo[r]],
                 "albedo_mean": [round(float(v), 5) for v in albedo_sums[r] / max(pixels[r], 1)]}
        if gloss:
            entry.update(gloss.fits[r].as_dict())
        report["regions"].append(entry)
    return report


@dataclass
class MapSums:
    """What report.json says of the whole sheet's maps, as sums that bands add up: ``count`` pixels,
    ``unsolved`` pixels, ``confidence_sum``, and per region its pixels (R,) and albedo sums (R, C)."""

    count: int
    unsolved: int
    confidence_sum: float
    region_pixels: np.ndarray
    region_albedo: np.ndarray

    @classmethod
    def of(cls, maps, labels, regions):
        """The sums of NormalMaps ``maps`` and their ``labels``."""
        pixels, albedo = region_sums(labels, maps.albedo, regions)
        return cls(int(labels.size), int(maps.unsolved.sum()), float(maps.confidence.sum(dtype=np.float64)),
                   pixels, albedo)

    def __add__(self, other):
        return MapSums(self.count + other.count, self.unsolved + other.unsolved,
                       self.confidence_sum + other.confidence_sum, self.region_pixels + other.region_pixels,
                       self.region_albedo + other.region_albedo)


def region_sums(labels, values, regions):
    """(pixels (R,), sums of ``values`` (H, W, C) per region (R, C)) by bands, in float64; selecting
    each region's pixels instead copied the whole map per region (1.4 s on an A4 page)."""
    def band(rows):
        lab = labels[rows].ravel()
        flat = values[rows].reshape(lab.size, -1)
        return np.stack([np.bincount(lab, minlength=regions)]
                        + [np.bincount(lab, flat[:, c], minlength=regions) for c in range(flat.shape[1])], axis=1)

    total = sum(map_chunks(band, labels.shape[0], chunk_rows(labels.shape[1], BAND_ROWS)))
    return total[:, 0], total[:, 1:]
