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
from .errors import AlbedoVariesError, GlossScanError, OutputExistsError, TooFewPassesError
from .geometry import angular_error_deg
from .gloss import fit_region, local_maps
from .height import height_from_normals
from .imageio import atomic_write_text, sync_tree, write_exr, write_png16
from .parallel import map_chunks
from .photometric_stereo import (BAND_PIXELS as PS_BAND_PIXELS, COPLANAR_TOLERANCE, least_squares,
                                 light_conditioning, robust)
from .reflectance import lobe_angles
from .refine import fit_region_model, lobe_visible, refine_pixels, search_gloss
from .regions import segment_albedo
from .registration import register_passes, sheet_frame_session
from .relight import to_display
from .session import load_session, open_pass
from .specular import region_noise, specular_from_residual, specular_residual

METHODS = ("auto", "psn", "ps2", "sfs")
#: rows per band when reading passes; bounds the working memory per stage.
BAND_ROWS = 512
#: longest edge of the PNG previews, pixels.
PREVIEW_EDGE = 1024


def choose_method(session, method="auto"):
    """(method, reason): the normal estimator the session's passes allow, and why.

    ``auto`` picks ``psn`` (photometric stereo, §4.2) with three or more lamp (diffuse) passes
    whose lights are not coplanar, else ``ps2`` (two-lamp photometric stereo, §4.1) with two or
    more coplanar lamps, else ``sfs`` (shape from shading, §3.2) with one. An explicit method
    that the passes cannot support raises TooFewPassesError naming what is missing.
    """
    if method not in METHODS:
        raise GlossScanError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    lights = np.array([p.light.direction for p in session.diffuse_passes]) if session.diffuse_passes else np.zeros((0, 3))
    n = len(lights)
    cond = light_conditioning(lights) if n >= 3 else 0.0
    spread = float(np.linalg.svd(lights, compute_uv=False)[1] / np.linalg.svd(lights, compute_uv=False)[0]) if n >= 2 else 0.0
    reflector = " and the reflector pass's specular peak" if session.specular_passes else ""
    if n >= 3 and cond >= COPLANAR_TOLERANCE:
        if method in ("auto", "psn"):
            kind = "robust" if n >= 4 else "least squares"
            return "psn", f"{n} diffuse passes with non-coplanar lights (conditioning {cond:.3f}): photometric stereo, {kind}"
    elif method == "psn":
        why = (f"the {n} diffuse lights are coplanar (conditioning {cond:.4f}), so one normal component is invisible"
               if n >= 3 else f"the session has {n} diffuse pass{'es' if n != 1 else ''}, photometric stereo needs 3")
        raise TooFewPassesError(f"method psn: {why}; add a lamp pass off the lamps' plane (a point light, or the "
                                "sheet rotated by 90°), or use --method ps2 / sfs / auto")
    if method in ("auto", "ps2") and n >= 2:
        if spread < 0.1:
            if method == "ps2":
                raise TooFewPassesError(f"method ps2: the {n} lamp directions are (nearly) parallel; add a lamp "
                                        "pass from the other side of the scan axis (e.g. −45°)")
        elif n >= 3 and cond >= COPLANAR_TOLERANCE:
            return "ps2", (f"two-lamp photometric stereo requested: the first two of {n} diffuse passes, albedo by "
                           "histogram peak per region, sign of n_x by integrability")
        else:
            return "ps2", (f"{n} diffuse passes with coplanar lights: two-lamp photometric stereo (§4.1) with the "
                           f"histogram-peak albedo per region (fitted with the lamps' lobes where a reflector pass "
                           f"lies in the lamps' plane); the sign of the normal's out-of-plane component is "
                           f"resolved by integrability from the multiple-root pixels{reflector}")
    elif method == "ps2":
        raise TooFewPassesError(f"method ps2: the session has {n} diffuse pass{'es' if n != 1 else ''}, two-lamp "
                                "photometric stereo needs 2 (the scanner lamp at 45° and a second at −45°)")
    if n >= 1:
        extra = f" ({n - 1} more diffuse passes unused)" if n > 1 else ""
        return "sfs", (f"shape from shading (Zheng–Chellappa, §3.2) on the first diffuse pass{extra}, histogram-peak "
                       f"albedo per region{reflector}" + (" pinning the half vector" if reflector else ""))
    raise TooFewPassesError("the session has no diffuse (lamp) pass: every method needs at least one; add a "
                            "pass under the scanner lamp")


def _bands(height, rows=BAND_ROWS):
    for start in range(0, height, rows):
        yield slice(start, min(start + rows, height))


def estimate_normals(session, readers, clipped_counts, progress=None, method=None, fallback=False):
    """Normals and albedo by ``method`` (default: what :func:`choose_method` picks); full-size maps.

    psn is local and runs band by band (BAND_ROWS rows): the lamp passes are taken as diffuse, as
    in the paper (§2); highlights in them bias the normals of glossy, steep sheets. ps2 and sfs are
    global (sign resolution, SFS iterations) and read their passes whole. Peak memory measured
    with tracemalloc (256–384² px): two_lamp 376 bytes per pixel, remove_lamp_lobes 491,
    shape_from_shading 387, plus the passes read (N·C·4 bytes per pixel for N passes of C
    channels): ≈ 4.5 GB for an A4 sheet at 300 dpi (8.7 Mpx), ≈ 18 GB at 600 dpi. Time: ps2
    ≈ 45 µs per pixel (lobe removal; two_lamp itself 1.4) before the joint in-plane fit, which
    makes it 1.4× slower (measured side by side at 256², one region: 123 against 87 µs per
    pixel, whole reconstruct peak memory 2216 against 2165 bytes per pixel; a sheet of several
    regions fits the lobes twice), sfs ≈ 0.14 ms per pixel per SFS run
    and up to five runs with a reflector pass (≈ 1.7 h for 8.7 Mpx): scan at 150–300 dpi or in tiles.
    Clipped pixels are counted into ``clipped_counts``. With ``fallback`` (what ``--method auto``
    asks for), ps2 on a sheet whose albedo varies within its colour regions (AlbedoVariesError:
    ill-posed for two lamps, §4.1) falls back to sfs, and the maps carry ``fallback`` = (method,
    reason) for the report; without it the error is raised.
    """
    method = method if method not in (None, "auto") else choose_method(session)[0]
    if method == "ps2":
        counted = dict(clipped_counts)
        try:
            return _normals_two_lamp(session, readers, clipped_counts, progress)
        except AlbedoVariesError as exc:
            if not fallback:
                raise
            clipped_counts.update(counted)      # sfs reads its pass again
            if progress:
                progress(f"two-lamp photometric stereo is ill-posed here ({exc}); falling back to shape from shading")
            maps = _normals_sfs(session, readers, clipped_counts, progress)
            maps["fallback"] = ("sfs", "two-lamp photometric stereo refused the session: " + str(exc)
                                + " — fell back to shape from shading (§3.2) on the first lamp pass with the "
                                "histogram-peak albedo per region; its normals are less certain (scan the sheet "
                                "rotated as well for photometric stereo)")
            return maps
    if method == "sfs":
        return _normals_sfs(session, readers, clipped_counts, progress)
    diffuse = session.diffuse_passes
    lights = np.array([p.light.direction for p in diffuse])
    h, w, c = session.height, session.width, session.channels
    out = {"normal": np.empty((h, w, 3), np.float32), "albedo": np.empty((h, w, c), np.float32),
           "confidence": np.empty((h, w), np.float32), "unsolved": np.empty((h, w), bool)}
    solve = robust if len(diffuse) >= 4 else least_squares

    def band(rows):  # bands small enough that the solver does not split them again
        n = rows.stop - rows.start
        images = np.empty((len(diffuse), n, w, c), np.float32)
        valid = np.empty((len(diffuse), n, w), bool)
        clipped = []
        for i, p in enumerate(diffuse):
            images[i], flags = readers[p.index].read(rows)
            np.logical_not(flags, out=valid[i])
            clipped.append(int(flags.sum()))
        res = solve(images, lights, valid)
        for key in out:
            out[key][rows] = getattr(res, key)
        return clipped

    for counts in map_chunks(band, h, max(1, PS_BAND_PIXELS // w)):
        for p, n in zip(diffuse, counts):
            clipped_counts[p.file.name] += n
    if progress:
        progress("normals and albedo by photometric stereo")
    return out


def _read_whole(p, readers, clipped_counts):
    values, clipped = readers[p.index].read(slice(None))
    clipped_counts[p.file.name] = clipped_counts.get(p.file.name, 0) + int(clipped.sum())
    return values, ~clipped


def _region_albedo(pseudo_albedo, image, light, mask, max_regions=6):
    """§3.1 histogram-peak albedo per region, as an (H, W, C) map, and the labels.

    Regions are segmented on ``pseudo_albedo`` (a shading-free stand-in for the albedo colour);
    each region's albedo is the histogram peak of ``image`` (a lamp pass under ``light``).
    """
    labels, _ = segment_albedo(pseudo_albedo, mask=mask, max_regions=max_regions)
    peak = histogram_peak_albedo(image, light, mask, labels)
    fallback = histogram_peak_albedo(image, light, mask)
    peak = np.where(np.isfinite(peak) & (peak > 0), peak, fallback[None, :])
    return peak[labels].astype(np.float32), labels


def _normals_two_lamp(session, readers, clipped_counts, progress):
    """ps2: two-lamp photometric stereo (§4.1) over the whole image, albedo per region (§3.1)."""
    from .two_lamp import TwoLampError, lamp_plane, remove_lamp_lobes, two_lamp
    diffuse = list(session.diffuse_passes)
    lights = np.array([p.light.direction for p in diffuse])
    if len(diffuse) >= 3 and light_conditioning(lights) >= COPLANAR_TOLERANCE:
        diffuse, lights = diffuse[:2], lights[:2]
    read = [_read_whole(p, readers, clipped_counts) for p in diffuse]
    images = np.stack([v for v, _ in read])
    valid = np.stack([ok for _, ok in read])
    del read
    # The in-plane part |g_in| = ρ·√(1 − n_x²) per channel is free of the in-plane shading: the
    # regions are segmented on it, and §3.1's histogram peak is taken of it (light +z: no cosine
    # to divide by). Its peak is ρ wherever n_x = 0 — flat parts and a line through every bump —
    # where a lamp pass peaks at ρ·s_z only where n = +z, which a sheet-wide bump lacks.
    basis, _ = lamp_plane(lights)
    pinv = np.linalg.pinv(lights @ basis).astype(np.float32)
    pseudo = np.linalg.norm(np.einsum("kn,nhwc->hwck", pinv, images), axis=-1)
    mask = valid.all(axis=0)
    albedo_map, labels = _region_albedo(pseudo, pseudo, np.array([0.0, 0.0, 1.0]), mask)
    del pseudo
    specular = specular_light = None
    lobes = None
    if session.specular_passes:
        sp = session.specular_passes[0]
        specular, specular_ok = _read_whole(sp, readers, clipped_counts)
        specular_light = sp.light.direction
        try:   # the lamps' own highlights, fitted sign-free from the reflector pass, come off first
            # one region first: the highlights lift |g_in| (measured: 30 % of a σ 0.2, k 0.5 sheet
            # by 10 L*), so segmenting the raw pseudo-albedo split a uniform sheet in two and the
            # lifted "region" got a lobe fit at its bounds; the regions come from the cleaned passes
            lobes = remove_lamp_lobes(images, lights, specular, specular_light, None, valid, specular_valid=specular_ok)
            clean = np.linalg.norm(np.einsum("kn,nhwc->hwck", pinv, lobes.images), axis=-1)
            albedo_map, labels = _region_albedo(clean, clean, np.array([0.0, 0.0, 1.0]), mask)
            del clean
            if labels.max() > 0:
                lobes = remove_lamp_lobes(images, lights, specular, specular_light, labels, valid,
                                          specular_valid=specular_ok)
        except TwoLampError:
            lobes = None                      # reflector off the lamps' plane: passes taken as diffuse
        if lobes is not None:
            images = lobes.images
            albedo_map = lobes.albedo[labels].astype(np.float32)
    # with a lobe in every region, the albedo was fitted jointly with σ, k and the in-plane normals
    # (refine.fit_in_plane_model) and two_lamp() keeps it: its rescaling by the least curl picked
    # ρ·0.9925 on a bump of variance 4 mm², which flattened it (3.9° mean against 1.2°); a matte
    # region leaves ρ and |u| inseparable, and the histogram peak with the curl's factor stays
    joint = lobes is not None and all(lobes.report["albedo_fitted"])
    res = two_lamp(images, lights, albedo_map, specular, specular_light, valid,
                   **({"albedo_factors": ()} if joint else {}))
    if lobes is not None:
        res.report["lamp_lobes"] = {"sigma": lobes.sigma.round(5).tolist(), "k": lobes.k.round(5).tolist(),
                                    "lobe_max": round(lobes.report["lobe_max"], 5),
                                    "lobe_at_up": round(lobes.report["lobe_at_up"], 5),
                                    "removed": any(lobes.report["lamp_lobes_removed"]),
                                    "removed_per_region": lobes.report["lamp_lobes_removed"],
                                    "albedo_joint_fit": joint, "joint": lobes.report["joint"]}
    if progress:
        progress(f"normals by two-lamp photometric stereo ({int(labels.max()) + 1} albedo region(s), "
                 f"{res.report['components']} sign component(s))")
    return {"normal": res.normal, "albedo": res.albedo, "confidence": res.confidence, "unsolved": res.unsolved,
            "sign_confidence": res.sign_confidence, "method_report": res.report}


#: rounds of (SFS, σ and k from the reflector, the lamp's lobe off) in the sfs method
SFS_LOBE_ROUNDS = 3


def _normals_sfs(session, readers, clipped_counts, progress):
    """sfs: Zheng–Chellappa shape from shading (§3.2) on the first lamp pass, albedo per region (§3.1).

    Without a reflector pass: one SFS run with the histogram-peak albedo of each region. With one,
    SFS_LOBE_ROUNDS rounds: σ, k per region from the reflector pass with the last normals
    (two_lamp.fit_reflector_lobe; the albedo tied to the lamp pass's histogram peak less its lobe
    at n = +z; σ, k damped between rounds) → SFS again with the lamp's lobe in R(p, q); then a
    last run with the paper's specular term: the reflector's specular peak pins n to its half
    vector (μ4, sfs.specular_peak_weight), kept if it fits both passes better (full model RMS).
    """
    from .albedo import histogram_peak
    from .geometry import half_vector
    from .photometric_stereo import grey
    from .reflectance import torrance_sparrow
    from .sfs import shape_from_shading, specular_peak_weight
    from .two_lamp import fit_reflector_lobe
    first = session.diffuse_passes[0]
    light = first.light.direction
    image, valid = _read_whole(first, readers, clipped_counts)
    g = grey(image)
    # one image cannot tell albedo from shading: regions by chromaticity (shading-invariant)
    chroma = image * (np.median(g[valid]) / np.maximum(g, 1e-6))[..., None]
    albedo_map, labels = _region_albedo(chroma, image, light, valid)
    del chroma
    res = shape_from_shading(image, light, albedo_map, valid=valid)
    lamp_image, report = image, {}
    if session.specular_passes:
        sp = session.specular_passes[0]
        reflector, _ = _read_whole(sp, readers, clipped_counts)
        x_r = grey(reflector)
        s_r = sp.light.direction
        regions = int(labels.max()) + 1
        alpha_z = float(np.arccos(np.clip(half_vector(light)[2], -1.0, 1.0)))
        peaks = np.array([[histogram_peak(image[..., c][(labels == r) & valid]) for c in range(image.shape[2])]
                          for r in range(regions)])                       # (R, C), ρ·s_z + lobe at n = +z
        sigma, k = np.full(regions, 0.2), np.full(regions, 0.05)
        rng = np.random.default_rng(0)
        history = []
        for round_ in range(SFS_LOBE_ROUNDS):
            normal = res.normal
            for r in range(regions):
                idx = np.flatnonzero(((labels == r) & valid).ravel())
                if idx.size < 20:
                    continue
                idx = rng.choice(idx, min(idx.size, 20000), replace=False)
                nr = normal.reshape(-1, 3)[idx].astype(np.float64)
                peak_grey = float(peaks[r].mean())

                def rho_of(sg, kk, peak_grey=peak_grey):
                    return (peak_grey - kk * np.exp(-alpha_z**2 / (2 * sg * sg))) / light[2]

                fs, fk = fit_reflector_lobe(x_r.ravel()[idx], np.maximum(nr @ s_r, 0.0),
                                            np.arccos(np.clip(nr @ half_vector(s_r), -1.0, 1.0)), nr[:, 2],
                                            rho_of, (sigma[r], k[r]))
                sigma[r], k[r] = (np.sqrt(sigma[r] * fs), np.sqrt(k[r] * fk)) if round_ else (fs, fk)
            lobe_z = (k * np.exp(-alpha_z**2 / (2 * sigma**2)))[:, None]
            albedo_map = np.maximum((peaks - lobe_z) / light[2], 1e-3)[labels].astype(np.float32)
            res = shape_from_shading(image, light, albedo_map, valid=valid, gloss=(sigma[labels], k[labels]))
            lamp_image = np.maximum(image - torrance_sparrow(res.normal, light.astype(np.float32), sigma[labels],
                                                             k[labels])[..., None], 0.0)
            history.append({"sigma": sigma.round(5).tolist(), "k": k.round(5).tolist()})
        rho_grey, sig_map, k_map = grey(albedo_map), sigma[labels], k[labels]

        def misfit(normal):   # RMS of both passes against the full model (Lambert + lobe), pixel units
            model = [rho_grey * np.maximum(normal @ d.astype(np.float32), 0.0)
                     + torrance_sparrow(normal, d.astype(np.float32), sig_map, k_map) for d in (light, s_r)]
            return float(np.sqrt(np.mean(((model[0] - g) ** 2 + (model[1] - x_r) ** 2)[valid]) / 2))

        weight = specular_peak_weight(x_r - rho_grey * np.maximum(res.normal @ s_r.astype(np.float32), 0.0))
        del reflector
        used = False
        if weight.any():
            # the paper's μ4 term; kept only where it explains the two passes better than without it
            pinned = shape_from_shading(image, light, albedo_map, specular_mask=weight, specular_light=s_r,
                                        valid=valid, gloss=(sig_map, k_map))
            before, after = misfit(res.normal), misfit(pinned.normal)
            used = after < before
            if used:
                res = pinned
                lamp_image = np.maximum(image - torrance_sparrow(res.normal, light.astype(np.float32), sig_map,
                                                                 k_map)[..., None], 0.0)
            report["misfit_without_with_specular_term"] = [round(before, 6), round(after, 6)]
        report.update({"lamp_lobe_rounds": history, "specular_pixels": int((weight > 0).sum()),
                       "specular_term_used": used})
    shading = np.maximum(res.normal @ light.astype(np.float32), 0.0)
    albedo = np.where(shading[..., None] > 0.1, lamp_image / np.maximum(shading, 1e-6)[..., None], albedo_map)
    residual = np.abs(grey(albedo_map) * shading - grey(lamp_image)) / np.maximum(grey(albedo_map), 1e-6)
    confidence = np.where(valid, np.clip(1.0 - residual / 0.1, 0.0, 1.0), 0.0)
    if progress:
        progress(f"normals by shape from shading ({int(labels.max()) + 1} albedo region(s), "
                 f"{report.get('specular_pixels', 0)} specular-peak pixels, sweeps per level {res.iterations})")
    report.update({"brightness_rms": res.brightness_rms, "excluded_pixels": res.excluded_pixels,
                   "sweeps_per_level": res.iterations})
    return {"normal": res.normal, "albedo": albedo.astype(np.float32), "confidence": confidence.astype(np.float32),
            "unsolved": ~valid, "method_report": report}


def estimate_gloss(session, readers, normal, albedo, labels, n_regions, usable, window, clipped_counts):
    """Specular separation and the σ, k fit of the reflector pass; None without one.

    Returns (fits per region, σ map, k map, confidence map, report dict).
    """
    if not session.specular_passes:
        return None
    p = session.specular_passes[0]
    h, w = labels.shape
    light = p.light.direction.astype(np.float32)
    residual = np.empty((h, w), np.float32)
    valid = np.empty((h, w), bool)
    alpha = np.empty((h, w), np.float32)
    cos_theta = np.empty((h, w), np.float32)

    def band(rows):
        values, clipped = readers[p.index].read(rows)
        residual[rows] = specular_residual(values, albedo[rows], normal[rows], p.light.direction)
        valid[rows] = ~clipped & usable[rows]
        alpha[rows], cos_theta[rows] = lobe_angles(normal[rows], light)
        return int(clipped.sum())

    clipped_counts[p.file.name] += sum(map_chunks(band, h, BAND_ROWS // 4))
    comp = specular_from_residual(residual, valid)
    del residual
    # noise and floor per region from pixel differences: the negative residuals behind comp's
    # sheet-wide value also hold the normals' model error (specular.region_noise)
    noise, floors = region_noise(comp.residual, valid, labels, n_regions, comp.noise_sigma)
    fits = []
    for r in range(n_regions):
        m = (labels == r) & valid
        fits.append(fit_region(comp.residual[m], alpha[m], cos_theta[m], noise[r], floors[r]))
    above = valid & (comp.specular > floors.astype(np.float32)[labels])
    sigma_map, k_map, conf = local_maps(comp.specular, above, alpha, cos_theta, labels, fits,
                                        comp.noise_sigma, window)
    report = {"pass": p.file.name, "noise_sigma": comp.noise_sigma, "noise_floor": comp.noise_floor,
              "region_noise_sigma": [round(float(v), 7) for v in noise],
              "region_noise_floor": [round(float(v), 7) for v in floors],
              "window_px": window, "pixels_above_floor": int(above.sum())}
    return fits, sigma_map, k_map, conf, report


def reconstruct(session_dir, out_dir, method="auto", force=False, window=31, max_regions=6,
                progress=None, joint_refinement=True):
    """Reconstruct the map set of a session folder into ``out_dir``; returns the report (dict).

    Everything is written into a temporary folder beside ``out_dir`` and moved into place at
    the end, so a failed run leaves no partial output; an existing non-empty ``out_dir`` is
    replaced only with ``force``, and never when it holds the session itself.
    """
    progress = progress or (lambda message: None)
    t_start = time.perf_counter()
    timings = {}
    scan = load_session(session_dir)  # lights in the scanner frame, rotated passes as scanned
    session = sheet_frame_session(scan)  # what the estimators see: lights in the sheet frame
    out_dir = Path(out_dir).resolve()
    _check_output(session.root, out_dir, force)
    requested = method
    method, reason = choose_method(session, method)
    progress(f"method {method}: {reason}")

    clock = time.perf_counter()
    readers = {p.index: open_pass(scan, p) for p in scan.passes}
    # turned passes turned back; passes registered at acquisition (or turned) warped onto the first
    readers, registration = register_passes(scan, readers)
    for entry in registration.values():
        if "warning" in entry:
            progress(entry["warning"])
    # counted as the passes are read; only the first reflector pass is used
    clipped_counts = {p.file.name: 0 for p in (*session.diffuse_passes, *session.specular_passes[:1])}
    timings["read"] = time.perf_counter() - clock

    clock = time.perf_counter()
    maps = estimate_normals(session, readers, clipped_counts, progress, method=method, fallback=requested == "auto")
    method, reason = maps.pop("fallback", (method, reason))
    timings["normals"] = time.perf_counter() - clock
    clock = time.perf_counter()
    labels, centres = segment_albedo(maps["albedo"], mask=~maps["unsolved"], max_regions=max_regions)
    timings["regions"] = time.perf_counter() - clock
    clock = time.perf_counter()
    gloss = estimate_gloss(session, readers, maps["normal"], maps["albedo"], labels, len(centres),
                           ~maps["unsolved"], window, clipped_counts)
    timings["gloss"] = time.perf_counter() - clock
    clock = time.perf_counter()
    blocker = _refinement_blocker(session, gloss, joint_refinement)
    if blocker:
        refinement = {"applied": False, "reason": blocker}
    else:
        fits, gloss = gloss[0], None  # frees the first σ, k maps before the refit makes new ones
        gloss, refinement = _refine_jointly(session, readers, maps, fits, labels, len(centres), window, progress)
    timings["joint_refinement"] = time.perf_counter() - clock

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
        "normals": maps.get("method_report"),
        "registration": registration or None, "joint_refinement": refinement,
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


#: joint refinement: at most this many iterations of the joint σ, k, normals fit per region
REFINE_ITERATIONS = 40
#: per-pixel Levenberg–Marquardt of the joint refinement: at most this many steps, and a pixel stops
#: once a step moves its normal less than the tolerance. Measured on an 8.7 Mpx print (2.1 Mpx
#: refined): the mean change per step falls below 0.01° after the 8th step, so the 30-step
#: default of refine_pixels spent most of its time on movements nobody can see.
REFINE_PIXEL_ITERATIONS = 10
REFINE_PIXEL_TOLERANCE_DEG = 0.02


def _refinement_blocker(session, gloss, enabled):
    """Why joint refinement cannot run on this session (a sentence), or None when it can.

    It needs a reflector pass (σ, k to model the lobe with) and lamp + reflector lights that
    are not coplanar (photometric stereo from three or more lights).
    """
    if not enabled:
        return "disabled (joint_refinement=False)"
    if gloss is None:
        return "no reflector pass: no σ, k to model the lobe with"
    lights = np.array([p.light.direction for p in (*session.diffuse_passes, session.specular_passes[0])])
    cond = light_conditioning(lights)
    if cond < COPLANAR_TOLERANCE:
        return (f"the lamp and reflector lights are coplanar (conditioning {cond:.4f}): the full model "
                "cannot fix the normal's third component; with two lamps (ps2) σ, k, the albedo and the "
                "in-plane normals were fitted jointly under it before the solve (normals.lamp_lobes.joint)")
    return None


def _refine_jointly(session, readers, maps, fits, labels, n_regions, window, progress):
    """Joint refinement (issue 3, method 4; :mod:`glossscan_core.refine`) after the gloss fit.

    Block-coordinate descent of one cost — the full model (Lambert + simplified Torrance–Sparrow
    lobe, §3.3 eq. 1) over every lamp pass and the reflector pass:

    1. per region, a start for σ and k by a coarse search (:func:`refine.search_gloss`), since the
       first gloss fit on highlight-biased albedo can come out matte or too broad;
    2. per region, on a random sample of its pixels, σ, k and the sample's normals (albedo
       eliminated) by one Levenberg–Marquardt (:func:`refine.fit_region_model`);
    3. per pixel of the image, normal and albedo by Levenberg–Marquardt with the region's σ, k
       (:func:`refine.refine_pixels`), for pixels whose predicted lobe is visible in some lamp pass
       or that lie in attached shadow of a lamp;
    4. the paper's gloss fit (:func:`estimate_gloss`) once more on the refined normals and albedo,
       for the σ, k maps and the report.

    An undamped fixed point (subtract the predicted lobe, re-solve) oscillated and a damped one
    converged slowly (measured last session); solving each pixel under the full model does not.
    Per-region σ, k are used in the model, not the per-pixel maps: on uniform sheets the windowed
    maps are noisy and pulled the normals off (measured mean 3.9° against 0.29° with region values).
    ``fits``: the first gloss fit per region. Updates ``maps`` in place; returns (gloss, report
    dict). :func:`_refinement_blocker` says first whether it can run.
    """
    lamps = np.array([p.light.direction for p in session.diffuse_passes])
    used = (*session.diffuse_passes, session.specular_passes[0])
    lights = np.array([p.light.direction for p in used])
    chosen, values, valid_s = _gather_region_samples(session, readers, used, maps, labels, n_regions)
    normal_flat = maps["normal"].reshape(-1, 3)   # a view: follows the refinement
    region_gloss, search = [], []
    for r, (fit, at) in enumerate(zip(fits, chosen)):
        if at is None:
            region_gloss.append((fit.sigma, 0.0 if fit.matte else fit.k))
            continue
        sig, kk, cost = search_gloss(values[r], lights, valid_s[r], normal_flat[at],
                                     [] if fit.matte else [(fit.sigma, fit.k)])
        region_gloss.append((sig, kk))
        search.append({"region": r, "sigma": sig, "k": kk, "cost": cost, "fit_sigma_k": [fit.sigma, fit.k],
                       "fit_matte": bool(fit.matte)})
    history = []
    for r, at in enumerate(chosen):
        if at is None or region_gloss[r][1] == 0:
            history.append(None)
            continue
        sig, kk, h = fit_region_model(values[r], lights, valid_s[r], normal_flat[at], *region_gloss[r],
                                      max_iterations=REFINE_ITERATIONS)
        region_gloss[r] = (sig, kk)
        history.append(h)
    region_sigma = np.array([g[0] for g in region_gloss], np.float32)   # looked up per band: no full-size maps
    region_k = np.array([g[1] for g in region_gloss], np.float32)
    totals = {"pixels": 0, "lm_iterations": 0, "change_sum": 0.0, "change_max": 0.0, "cost_start": 0.0,
              "cost_end": 0.0, "samples": 0, "change_per_iteration": []}

    def refine_band(rows):
        band, clipped = zip(*(readers[p.index].read(rows) for p in used))
        images, valid = np.stack(band), ~np.stack(clipped)
        normal = maps["normal"][rows]
        sigma, k = region_sigma[labels[rows]], region_k[labels[rows]]
        select = lobe_visible(normal, lamps, sigma, k)
        select |= (np.einsum("hwi,ni->hwn", normal, lamps.astype(np.float32)) < 0.05).any(axis=-1)
        select &= ~maps["unsolved"][rows] & (valid.sum(axis=0) >= 3) & (k > 0)
        if not select.any():
            return None
        res = refine_pixels(images[:, select], lights, valid[:, select], normal[select],
                            sigma[select], k[select], max_iterations=REFINE_PIXEL_ITERATIONS,
                            tolerance_deg=REFINE_PIXEL_TOLERANCE_DEG)
        moved = angular_error_deg(res.normal, normal[select])
        maps["normal"][rows][select] = res.normal
        maps["albedo"][rows][select] = res.albedo
        return res, moved, int(valid[:, select].sum()) * images.shape[-1]

    for part in map_chunks(refine_band, session.height, BAND_ROWS // 4):
        if part is None:
            continue
        res, moved, samples = part
        n = moved.size
        totals["pixels"] += n
        totals["lm_iterations"] = max(totals["lm_iterations"], res.iterations)
        totals["change_sum"] += float(moved.sum())
        totals["change_max"] = max(totals["change_max"], float(moved.max()))
        totals["cost_start"] += res.cost_start * samples
        totals["cost_end"] += res.cost_end * samples
        totals["samples"] += samples
        per = totals["change_per_iteration"]
        per.extend([0.0] * (len(res.change_deg) - len(per)))
        for i, c in enumerate(res.change_deg):
            per[i] += c * n
    pixels = max(totals["pixels"], 1)
    scratch = {p.file.name: 0 for p in session.passes}  # clipped pixels are already counted
    gloss = estimate_gloss(session, readers, maps["normal"], maps["albedo"], labels, n_regions,
                           ~maps["unsolved"], window, scratch)
    converged = all(h is None or h[-1]["iterations"] < REFINE_ITERATIONS for h in history)
    progress(f"joint refinement of {totals['pixels']} pixels, σ/k: "
             + ", ".join(f"{g[0]:.3f}/{g[1]:.3f}" for g in region_gloss))
    return gloss, {
        "applied": True, "converged": converged, "passes": [p.file.name for p in used],
        "gloss_search": search,
        "regions": [{"region": r, "sigma": round(g[0], 5), "k": round(g[1], 5), "iterations": 0 if h is None else h[-1]["iterations"],
                     "per_iteration": h} for r, (g, h) in enumerate(zip(region_gloss, history))],
        "pixels": {"refined": totals["pixels"], "lm_iterations": totals["lm_iterations"],
                   "mean_change_deg": round(totals["change_sum"] / pixels, 4),
                   "max_change_deg": round(totals["change_max"], 3),
                   "mean_change_per_iteration_deg": [round(c / pixels, 5) for c in totals["change_per_iteration"]],
                   "rms_residual_before": round(float(np.sqrt(totals["cost_start"] / max(totals["samples"], 1))), 6),
                   "rms_residual_after": round(float(np.sqrt(totals["cost_end"] / max(totals["samples"], 1))), 6)}}


def _gather_region_samples(session, readers, used, maps, labels, n_regions, max_pixels=1500, seed=0):
    """A random subsample of each region's solved pixels (None below 50 pixels): (flat indices per
    region, values (N, P_r, C) per region, valid (N, P_r) per region), read row by row (only
    the rows that hold a sample: a few thousand of a page's rows, not its every band)."""
    rng = np.random.default_rng(seed)
    chosen = []
    for r in range(n_regions):
        idx = np.flatnonzero((labels == r).ravel() & ~maps["unsolved"].ravel())
        chosen.append(np.sort(rng.choice(idx, min(idx.size, max_pixels), replace=False)) if idx.size >= 50 else None)
    wanted = np.unique(np.concatenate([c for c in chosen if c is not None] or [np.zeros(0, int)]))
    rows_of, cols = np.divmod(wanted, session.width)
    values = np.empty((len(used), wanted.size, session.channels), np.float32)
    valid = np.empty((len(used), wanted.size), bool)
    starts = np.flatnonzero(np.r_[True, rows_of[1:] != rows_of[:-1]]) if wanted.size else np.zeros(0, int)
    for a, b in zip(starts, np.r_[starts[1:], wanted.size]):
        row = slice(int(rows_of[a]), int(rows_of[a]) + 1)
        for i, p in enumerate(used):
            v, clipped = readers[p.index].read(row)
            values[i, a:b], valid[i, a:b] = v[0, cols[a:b]], ~clipped[0, cols[a:b]]
    out_v, out_ok = [], []
    for c in chosen:
        at = None if c is None else np.searchsorted(wanted, c)
        out_v.append(None if c is None else values[:, at])
        out_ok.append(None if c is None else valid[:, at])
    return chosen, out_v, out_ok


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
        # (array, meaning, compression, half): float32 maps, noisy or smooth, shrink by only 2–7 %
        # with ZIP at 5–10× the write time (measured on 8.7 Mpx maps), so only the labels are
        # compressed; labels and confidences need no more than half floats (an A4 label map of two
        # regions writes in 0.24 s instead of 0.45 s, one that changes every pixel 0.75 s instead of 1.1 s)
        exr = {"albedo.exr": (maps["albedo"], "linear diffuse reflectance ρ", "none", False),
               "normal.exr": (maps["normal"], "unit normal xyz in R,G,B, sheet frame = tangent space", "none", False),
               "height.exr": (height, "height above the sheet's base plane, mm", "none", False),
               "normal_confidence.exr": (maps["confidence"], "photometric-stereo confidence in [0, 1]", "none", True),
               "regions.exr": (labels, "region label by albedo colour", "zip", True)}
        if sigma_map is not None:
            exr["roughness.exr"] = (sigma_map, "simplified Torrance–Sparrow σ, radians", "none", False)
            exr["specular.exr"] = (k_map, "simplified Torrance–Sparrow k, pixel units", "none", False)
            exr["gloss_confidence.exr"] = (gloss_conf, "confidence of the per-pixel σ, k in [0, 1]", "none", True)
        for name, (array, meaning, compression, half) in exr.items():   # synced all at once below
            write_exr(tmp / name, array, attributes={**attrs, "glossscan:meaning": meaning}, compression=compression,
                      half=half, durable=False)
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
        clock = time.perf_counter()
        sync_tree(tmp)   # every map durable before the folder is published by the rename
        timings["sync"] = time.perf_counter() - clock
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
