"""report.json of a map set: what was done, why, and the measured diagnostics of every stage,
with the §3.1 histogram-peak albedo per region that it reports."""
import numpy as np

from .. import __version__
from ..albedo import histogram_peak_albedo


def region_peak_albedo(session, readers, unsolved, labels):
    """§3.1 albedo of each region, (R, C): the histogram peak of the first lamp pass, on a grid of
    about 4 Mpx."""
    first = session.diffuse_passes[0]
    step = max(1, int(np.ceil(np.sqrt(session.height * session.width / 4e6))))
    values, clipped = readers[first.index].read(slice(None, None, step))
    grid = (slice(None, None, step), slice(None, None, step))
    return histogram_peak_albedo(values[:, ::step], first.light.direction,
                                 ~clipped[:, ::step] & ~unsolved[grid], labels[grid])


def build_report(session, method, reason, maps, gloss, labels, centres, peak_albedo, clipped_counts,
                 registration, refinement):
    """The report dict (report.json without its timings and file list, which publishing adds).

    maps: NormalMaps; gloss: GlossMaps or None; centres: (R, 3) CIE L*a*b* of the regions;
    peak_albedo: :func:`region_peak_albedo`; clipped_counts: clipped pixels per pass file.
    """
    report = {
        "glossscan": __version__, "session": str(session.root), "method": method, "method_reason": reason,
        "size_px": [session.width, session.height], "dpi": session.dpi,
        "size_mm": [round(session.width * session.pixel_pitch_mm, 3), round(session.height * session.pixel_pitch_mm, 3)],
        "clipped_pixels": clipped_counts,
        "passes_unused": [p.file.name for p in session.specular_passes[1:]],
        "unsolved_pixels": int(maps.unsolved.sum()),
        "normal_confidence_mean": float(maps.confidence.mean()),
        "regions": [], "gloss": gloss.report if gloss else None,
        "normals": maps.method_report,
        "registration": registration or None, "joint_refinement": refinement,
    }
    for r, lab in enumerate(centres):
        in_region = labels == r
        entry = {"label": r, "lab": [round(float(v), 2) for v in lab], "pixels": int(in_region.sum()),
                 "albedo_histogram_peak": [round(float(v), 5) for v in peak_albedo[r]],
                 "albedo_mean": [round(float(v), 5) for v in maps.albedo[in_region].mean(axis=0)]}
        if gloss:
            entry.update(gloss.fits[r].as_dict())
        report["regions"].append(entry)
    return report
