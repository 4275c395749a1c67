"""reconstruct: a session folder in, a map set out (OpenEXR maps, previews, report.json).

Stages: calibrated passes → normals and albedo (photometric stereo, paper §4.2) →
histogram-peak albedo per region (§3.1) → specular separation (§3.3) → regions by albedo
colour → σ, k per region and per pixel (§3.3, eqs. 1–5) → height → files. Passes are read
in bands of rows so that memory stays bounded on large scans.
"""
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from . import __version__
from .albedo import histogram_peak_albedo
from .errors import GlossScanError, OutputExistsError, TooFewPassesError
from .gloss import fit_region, local_maps
from .height import height_from_normals
from .imageio import atomic_write_text, write_exr, write_png16
from .photometric_stereo import COPLANAR_TOLERANCE, least_squares, light_conditioning, robust
from .reflectance import lobe_angles
from .regions import segment_albedo
from .relight import to_display
from .session import load_session, open_pass
from .specular import estimate_noise, specular_from_residual, specular_residual

METHODS = ("auto", "psn")
#: rows per band when reading passes; bounds the working memory per stage.
BAND_ROWS = 512
#: longest edge of the PNG previews, pixels.
PREVIEW_EDGE = 1024


def choose_method(session, method="auto"):
    """(method, reason): the normal estimator the session's passes allow.

    ``psn`` needs three or more lamp (diffuse) passes whose lights are not coplanar.
    """
    lights = np.array([p.light.direction for p in session.diffuse_passes]) if session.diffuse_passes else np.zeros((0, 3))
    n = len(lights)
    cond = light_conditioning(lights) if n >= 3 else 0.0
    if method not in METHODS:
        raise GlossScanError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    if n >= 3 and cond >= COPLANAR_TOLERANCE:
        kind = "robust" if n >= 4 else "least squares"
        return "psn", f"{n} diffuse passes with non-coplanar lights (conditioning {cond:.3f}): photometric stereo, {kind}"
    if n >= 3:
        why = f"the {n} diffuse lights are coplanar (conditioning {cond:.4f})"
    else:
        why = f"the session has {n} diffuse pass{'es' if n != 1 else ''}, photometric stereo needs 3"
    raise TooFewPassesError(
        f"{why}; shape from shading and two-lamp photometric stereo are not available yet, so this "
        "session cannot be reconstructed: add lamp passes from other directions (or the sheet rotated by 90°)")


def _bands(height, rows=BAND_ROWS):
    for start in range(0, height, rows):
        yield slice(start, min(start + rows, height))


def estimate_normals(session, readers, clipped_counts, progress=None):
    """Photometric stereo over the diffuse passes, band by band; a dict of full-size maps.

    The lamp passes are taken as diffuse, as in the paper (§2): highlights in them bias
    the normals of glossy, steep sheets. Clipped pixels are counted into ``clipped_counts``.
    """
    diffuse = session.diffuse_passes
    lights = np.array([p.light.direction for p in diffuse])
    h, w, c = session.height, session.width, session.channels
    out = {"normal": np.empty((h, w, 3), np.float32), "albedo": np.empty((h, w, c), np.float32),
           "confidence": np.empty((h, w), np.float32), "unsolved": np.empty((h, w), bool)}
    solve = robust if len(diffuse) >= 4 else least_squares
    for rows in _bands(h):
        images, valid = [], []
        for p in diffuse:
            values, clipped = readers[p.index].read(rows)
            clipped_counts[p.file.name] += int(clipped.sum())
            images.append(values)
            valid.append(~clipped)
        res = solve(np.stack(images), lights, np.stack(valid))
        out["normal"][rows] = res.normal
        out["albedo"][rows] = res.albedo
        out["confidence"][rows] = res.confidence
        out["unsolved"][rows] = res.unsolved
    if progress:
        progress("normals and albedo by photometric stereo")
    return out


def estimate_gloss(session, readers, normal, albedo, labels, n_regions, usable, window, clipped_counts):
    """Specular separation and the σ, k fit of the reflector pass; None without one.

    Returns (fits per region, σ map, k map, confidence map, report dict).
    """
    if not session.specular_passes:
        return None
    p = session.specular_passes[0]
    h, w = labels.shape
    residual = np.empty((h, w), np.float32)
    valid = np.empty((h, w), bool)
    for rows in _bands(h):
        values, clipped = readers[p.index].read(rows)
        clipped_counts[p.file.name] += int(clipped.sum())
        residual[rows] = specular_residual(values, albedo[rows], normal[rows], p.light.direction)
        valid[rows] = ~clipped & usable[rows]
    comp = specular_from_residual(residual, valid)
    del residual
    alpha, cos_theta = lobe_angles(normal, p.light.direction.astype(np.float32))
    fits = []
    for r in range(n_regions):
        m = (labels == r) & valid
        noise = estimate_noise(comp.residual[m])
        fits.append(fit_region(comp.residual[m], alpha[m], cos_theta[m], noise, max(3.0 * noise, comp.noise_floor)))
    sigma_map, k_map, conf = local_maps(comp.specular, comp.above_floor, alpha, cos_theta, labels, fits,
                                        comp.noise_sigma, window)
    report = {"pass": p.file.name, "noise_sigma": comp.noise_sigma, "noise_floor": comp.noise_floor,
              "window_px": window, "pixels_above_floor": int(comp.above_floor.sum())}
    return fits, sigma_map, k_map, conf, report


def reconstruct(session_dir, out_dir, method="auto", force=False, window=31, max_regions=6,
                progress=None):
    """Reconstruct the map set of a session folder into ``out_dir``; returns the report (dict).

    Everything is written into a temporary folder beside ``out_dir`` and moved into place at
    the end, so a failed run leaves no partial output; an existing non-empty ``out_dir`` is
    replaced only with ``force``, and never when it holds the session itself.
    """
    progress = progress or (lambda message: None)
    t_start = time.perf_counter()
    timings = {}
    session = load_session(session_dir)
    out_dir = Path(out_dir).resolve()
    _check_output(session.root, out_dir, force)
    method, reason = choose_method(session, method)
    progress(f"method {method}: {reason}")

    clock = time.perf_counter()
    readers = {p.index: open_pass(session, p) for p in session.passes}
    # counted as the passes are read; only the first reflector pass is used
    clipped_counts = {p.file.name: 0 for p in (*session.diffuse_passes, *session.specular_passes[:1])}
    timings["read"] = time.perf_counter() - clock

    clock = time.perf_counter()
    maps = estimate_normals(session, readers, clipped_counts, progress)
    timings["normals"] = time.perf_counter() - clock
    clock = time.perf_counter()
    labels, centres = segment_albedo(maps["albedo"], mask=~maps["unsolved"], max_regions=max_regions)
    timings["regions"] = time.perf_counter() - clock
    clock = time.perf_counter()
    gloss = estimate_gloss(session, readers, maps["normal"], maps["albedo"], labels, len(centres),
                           ~maps["unsolved"], window, clipped_counts)
    timings["gloss"] = time.perf_counter() - clock

    # §3.1 albedo of each region from the first lamp pass, on a grid of about 4 Mpx.
    first = session.diffuse_passes[0]
    step = max(1, int(np.ceil(np.sqrt(session.height * session.width / 4e6))))
    values, clipped = readers[first.index].read(slice(None, None, step))
    grid = (slice(None, None, step), slice(None, None, step))
    peak_albedo = histogram_peak_albedo(values[:, ::step], first.light.direction,
                                        ~clipped[:, ::step] & ~maps["unsolved"][grid], labels[grid])
    del readers, values, clipped

    clock = time.perf_counter()
    height = height_from_normals(maps["normal"], session.pixel_pitch_mm)
    timings["height"] = time.perf_counter() - clock

    report = {
        "glossscan": __version__, "session": str(session.root), "method": method, "method_reason": reason,
        "size_px": [session.width, session.height], "dpi": session.dpi,
        "size_mm": [round(session.width * session.pixel_pitch_mm, 3), round(session.height * session.pixel_pitch_mm, 3)],
        "clipped_pixels": clipped_counts,
        "passes_unused": [p.file.name for p in session.specular_passes[1:]],
        "unsolved_pixels": int(maps["unsolved"].sum()),
        "normal_confidence_mean": float(maps["confidence"].mean()),
        "regions": [], "gloss": gloss[4] if gloss else None,
    }
    for r, lab in enumerate(centres):
        in_region = labels == r
        entry = {"label": r, "lab": [round(float(v), 2) for v in lab], "pixels": int(in_region.sum()),
                 "albedo_histogram_peak": [round(float(v), 5) for v in peak_albedo[r]],
                 "albedo_mean": [round(float(v), 5) for v in maps["albedo"][in_region].mean(axis=0)]}
        if gloss:
            entry.update(gloss[0][r].as_dict())
        report["regions"].append(entry)
    gloss_maps = gloss[1:4] if gloss else (None, None, None)
    files = _write_outputs(out_dir, session, maps, height, *gloss_maps, labels, report, timings, t_start)
    progress(f"wrote {len(files)} files to {out_dir}")
    return report


def _check_output(session_root, out_dir, force):
    session_root = Path(session_root).resolve()
    if out_dir == session_root or out_dir in session_root.parents:
        raise OutputExistsError(f"the output folder {out_dir} holds the session itself; choose another --out")
    if out_dir.exists() and not out_dir.is_dir():
        raise OutputExistsError(f"{out_dir} exists and is not a folder; choose another --out")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not force:
        raise OutputExistsError(f"the output folder {out_dir} exists and is not empty; "
                                "choose another --out or pass --force to replace it")


def _preview(image, edge=PREVIEW_EDGE):
    step = max(1, int(np.ceil(max(image.shape[:2]) / edge)))
    return image[::step, ::step]


def _normalised(x):
    lo, hi = np.nanpercentile(x, [0.5, 99.5])
    return np.clip((x - lo) / max(hi - lo, 1e-12), 0, 1)


def _write_outputs(out_dir, session, maps, height, sigma_map, k_map, gloss_conf, labels, report,
                   timings, t_start):
    """Write every file into a fresh temporary folder, then move it to ``out_dir`` in one step."""
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp-", dir=out_dir.parent))
    try:
        clock = time.perf_counter()
        attrs = {"glossscan:dpi": str(session.dpi), "glossscan:session": str(session.root)}
        # (array, meaning, compression): noisy float maps barely compress, smooth ones do.
        exr = {"albedo.exr": (maps["albedo"], "linear diffuse reflectance ρ", "none"),
               "normal.exr": (maps["normal"], "unit normal xyz in R,G,B, sheet frame = tangent space", "none"),
               "height.exr": (height, "height above the sheet's base plane, mm", "zip"),
               "normal_confidence.exr": (maps["confidence"], "photometric-stereo confidence in [0, 1]", "zip"),
               "regions.exr": (labels.astype(np.float32), "region label by albedo colour", "zip")}
        if sigma_map is not None:
            exr["roughness.exr"] = (sigma_map, "simplified Torrance–Sparrow σ, radians", "zip")
            exr["specular.exr"] = (k_map, "simplified Torrance–Sparrow k, pixel units", "zip")
            exr["gloss_confidence.exr"] = (gloss_conf, "confidence of the per-pixel σ, k in [0, 1]", "zip")
        for name, (array, meaning, compression) in exr.items():
            write_exr(tmp / name, array, attributes={**attrs, "glossscan:meaning": meaning}, compression=compression)
        timings["write_exr"] = time.perf_counter() - clock
        clock = time.perf_counter()
        preview = tmp / "preview"
        preview.mkdir()
        write_png16(preview / "albedo.png", to_display(_preview(maps["albedo"])))
        write_png16(preview / "normal.png", 0.5 * _preview(maps["normal"]) + 0.5)
        write_png16(preview / "height.png", _normalised(_preview(height)))
        if sigma_map is not None:
            write_png16(preview / "roughness.png", np.clip(_preview(sigma_map), 0, 1))
            write_png16(preview / "specular.png", _normalised(_preview(k_map)))
        timings["write_previews"] = time.perf_counter() - clock
        timings["total"] = time.perf_counter() - t_start
        report["timings_s"] = {key: round(v, 3) for key, v in timings.items()}
        report["files"] = sorted(str(p.relative_to(tmp)) for p in tmp.rglob("*") if p.is_file()) + ["report.json"]
        atomic_write_text(tmp / "report.json", json.dumps(report, indent=2) + "\n")
        os.chmod(tmp, 0o755)
        if out_dir.exists():
            old = out_dir.with_name(f".{out_dir.name}.old-{os.getpid()}")
            out_dir.rename(old)
            tmp.rename(out_dir)
            shutil.rmtree(old)
        else:
            tmp.rename(out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return report["files"]
