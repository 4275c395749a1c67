"""The normals stage of reconstruct: each method of :mod:`glossscan_core.normals` run on a session.
"""
from dataclasses import dataclass

import numpy as np

from ..albedo import histogram_peak, histogram_peak_albedo
from ..normals import choose_method
from ..normals.photometric_stereo import BAND_PIXELS as PS_BAND_PIXELS
from ..normals.photometric_stereo import (
    COPLANAR_TOLERANCE,
    grey,
    least_squares,
    light_conditioning,
    robust,
)
from ..parallel import map_chunks
from ..reflectance import NEGLIGIBLE_LOBE
from ..regions import segment_albedo
from .passes import read_whole


@dataclass
class NormalMaps:
    """Result of the normals stage: full-size maps in the sheet frame (docs/conventions.md).

    normal (H, W, 3) float32 unit vectors; albedo (H, W, C) float32 linear ρ; confidence (H, W)
    float32 in [0, 1]; unsolved (H, W) bool. ``sign_confidence`` (H, W) is two-lamp PS's
    confidence in the sign of n_x; ``method_report`` the estimator's diagnostics for report.json.
    """

    normal: np.ndarray
    albedo: np.ndarray
    confidence: np.ndarray
    unsolved: np.ndarray
    sign_confidence: np.ndarray | None = None
    method_report: dict | None = None
    #: what a band of a large sheet needs of this (sheet stage) result to run the method on its own
    #: rows (:class:`SFSBandModel`), or None
    band_model: object = None
    #: (H, W) bool: pixels the joint refinement's extra starts moved to another minimum
    #: (:func:`glossscan_core.gloss.refine.refine_pixels`); None where it did not run
    rescued: np.ndarray | None = None


def estimate_normals(session, readers, clipped_counts, progress=None, method=None, band=None):
    """:class:`NormalMaps` by ``method`` (default: what :func:`choose_method` picks).

    ``band``: (the sheet stage's NormalMaps.band_model, the rows of the sheet that ``session`` is,
    the sheet's height) where ``session`` is a band of a large sheet (:mod:`.tiles`) and the method
    needs the sheet's solution (ps2: its signs; sfs: its start).

    psn is local and runs band by band (photometric_stereo.BAND_PIXELS pixels a band): the lamp passes are taken as diffuse, as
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
    Clipped pixels are counted into ``clipped_counts``.
    """
    method = method if method not in (None, "auto") else choose_method(session)[0]
    if method == "ps2":
        return _normals_two_lamp(session, readers, clipped_counts, progress, band)
    if method == "sfs" and band is not None:
        return _normals_sfs_band(session, readers, clipped_counts, *band)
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
    return NormalMaps(**out)


def _region_albedo(pseudo_albedo, image, light, mask, max_regions=6):
    """§3.1 histogram-peak albedo per region: (ρ (R, C) float32, labels (H, W), L*a*b* centres (R, 3)).

    Regions are segmented on ``pseudo_albedo`` (a shading-free stand-in for the albedo colour);
    each region's albedo is the histogram peak of ``image`` (a lamp pass under ``light``).
    """
    labels, centres = segment_albedo(pseudo_albedo, mask=mask, max_regions=max_regions)
    peak = histogram_peak_albedo(image, light, mask, labels)
    fallback = histogram_peak_albedo(image, light, mask)
    peak = np.where(np.isfinite(peak) & (peak > 0), peak, fallback[None, :])
    return peak.astype(np.float32), labels, centres


def _normals_two_lamp(session, readers, clipped_counts, progress, band=None):
    """ps2: two-lamp photometric stereo (§4.1) over the whole image, albedo per region (§3.1).

    ``band`` as :func:`estimate_normals` takes it: a sign component cut by the band's edge inside
    the sheet takes the sign of the sheet stage's solution (:class:`SheetGradients`), which saw all
    of it; the others are decided by their own integrability, as on the sheet held whole. Measured
    on a 768 × 512 px print in bands of 384 rows: with the bands' own signs, 2.22° from the truth
    against 2.05° held whole, and the seam's row-to-row change 5.1 × the median; with these, 1.51°
    and 1.5 × (the sheet stage, at half the resolution, signed components right that the sheet
    held whole signed wrong: 1.13° mean between the two).
    """
    from ..errors import TwoLampError
    from ..geometry import gradients_from_normals, normals_from_gradients
    from ..normals.lamp_lobes import remove_lamp_lobes
    from ..normals.two_lamp import lamp_plane, two_lamp
    diffuse = list(session.diffuse_passes)
    lights = np.array([p.light.direction for p in diffuse])
    if len(diffuse) >= 3 and light_conditioning(lights) >= COPLANAR_TOLERANCE:
        diffuse, lights = diffuse[:2], lights[:2]
    read = [read_whole(p, readers, clipped_counts) for p in diffuse]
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
    rho, labels, _ = _region_albedo(pseudo, pseudo, np.array([0.0, 0.0, 1.0]), mask)
    albedo_map = rho[labels]
    raw_regions = albedo_map, labels
    del pseudo
    specular = specular_light = None
    lobes = None
    if session.specular_passes:
        sp = session.specular_passes[0]
        specular, specular_ok = read_whole(sp, readers, clipped_counts)
        specular_light = sp.light.direction
        try:   # the lamps' own highlights, fitted sign-free from the reflector pass, come off first
            # one region first: the highlights lift |g_in| (measured: 30 % of a σ 0.2, k 0.5 sheet
            # by 10 L*), so segmenting the raw pseudo-albedo split a uniform sheet in two and the
            # lifted "region" got a lobe fit at its bounds; the regions come from the cleaned passes
            lobes = remove_lamp_lobes(images, lights, specular, specular_light, None, valid, specular_valid=specular_ok)
            clean = np.linalg.norm(np.einsum("kn,nhwc->hwck", pinv, lobes.images), axis=-1)
            rho, labels, _ = _region_albedo(clean, clean, np.array([0.0, 0.0, 1.0]), mask)
            albedo_map = rho[labels]
            del clean
            if labels.max() > 0:
                lobes = remove_lamp_lobes(images, lights, specular, specular_light, labels, valid,
                                          specular_valid=specular_ok)
        except TwoLampError:
            lobes = None                      # reflector off the lamps' plane: passes taken as diffuse
        if lobes is not None and not (np.isfinite(lobes.albedo).all() and (lobes.albedo > 0).all()):
            # the lobes explain the passes with no positive albedo left (measured: identical passes under
            # both lamps): no lobe model of this sheet; the passes are taken as diffuse
            lobes = None
            albedo_map, labels = raw_regions
        if lobes is not None:
            # where a lobe came off, |g_in| > ρ may be what the model left of it: not a varying albedo
            lobe_free = grey(images - lobes.images).max(axis=0) <= NEGLIGIBLE_LOBE
            images = lobes.images
            albedo_map = lobes.albedo[labels].astype(np.float32)
            # |g_in| = ρ·|n_in| ≤ ρ: where no lobe was removed, the histogram peak of |g_in| (flat parts
            # and the n_x = 0 line of every bump) is a floor for ρ that a lobe model off the sheet's
            # true lobe cannot bias (measured, Cycles dense bumps σ 0.10, k 1.35: the joint fit's ρ
            # 7 % low, the peak 2 % low, and 80 % of the lobe-free pixels then read |g_in| > ρ)
            g_in = np.linalg.norm(np.einsum("kn,nhw->hwk", pinv, grey(images)), axis=-1)
            for r in range(int(labels.max()) + 1):
                inside = lobe_free & mask & (labels == r)
                floor = histogram_peak(g_in[inside]) if inside.sum() >= 100 else float("nan")
                current = float(grey(lobes.albedo[r][None])[0])
                if np.isfinite(floor) and floor > current > 0:
                    albedo_map[labels == r] *= np.float32(floor / current)
            del g_in
    # with a lobe in every region, the albedo was fitted jointly with σ, k and the in-plane normals
    # (refine.fit_in_plane_model) and two_lamp() keeps it: its rescaling by the least curl picked
    # ρ·0.9925 on a bump of variance 4 mm², which flattened it (3.9° mean against 1.2°); a matte
    # region leaves ρ and |u| inseparable, and the histogram peak with the curl's factor stays
    joint = lobes is not None and all(lobes.report["albedo_fitted"])
    # never refused for a varying albedo: where |g_in| > ρ the normal is taken in the lamps' plane
    # (n_x = 0) and p follows from q by integrability, which beat every alternative measured — shape
    # from shading on one lamp pass: a ±25 % albedo texture 7.2° against 18.7°, Cycles gold crumple
    # 5.6° against 32.3° (6.8 % inconsistent), crumpled patches 3.6° against 10.1° (15 %);
    # check_solved warns (ALBEDO_VARIES_WARNING)
    prior = cut = None
    if band is not None:
        model, rows, sheet_height = band
        prior = normals_from_gradients(*model.start(session.dpi, rows, session.width))
        cut = np.zeros(mask.shape, bool)
        cut[0], cut[-1] = rows.start > 0, rows.stop < sheet_height
    res = two_lamp(images, lights, albedo_map, specular, specular_light, valid, max_inconsistent=1.0,
                   lobe_free=lobe_free if lobes is not None else None, sign_prior=prior, cut=cut,
                   **({"albedo_factors": ()} if joint else {}))
    del prior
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
    return NormalMaps(res.normal, res.albedo, res.confidence, res.unsolved,
                      sign_confidence=res.sign_confidence, method_report=res.report,
                      band_model=None if band is not None else
                      SheetGradients(session.dpi, *(g.astype(np.float32) for g in gradients_from_normals(res.normal))))


#: rounds of (SFS, σ and k from the reflector, the lamp's lobe off) in the sfs method
SFS_LOBE_ROUNDS = 3


@dataclass(frozen=True)
class SheetGradients:
    """The sheet stage's normals as a band of a large sheet (:mod:`.tiles`) needs them: the band
    model of ps2, whose bands take the sheet's signs of the out-of-plane component (two_lamp's
    ``sign_prior``), and the start of sfs (:class:`SFSBandModel`).

    dpi: of the sheet stage's subsample; p, q: (h, w) float32 gradients of its normals (sheet frame)."""

    dpi: float
    p: np.ndarray
    q: np.ndarray

    def start(self, dpi, rows, width):
        """(p, q) of the rows ``rows`` of the sheet at ``dpi``, ``width`` px wide: the sheet stage's
        gradients interpolated bilinearly (its pixel (i, j) is the sheet's (i·stride, j·stride))."""
        from scipy.ndimage import map_coordinates
        stride = dpi / self.dpi
        y = (np.arange(rows.start, rows.stop, dtype=np.float32) / stride)[:, None]
        x = (np.arange(width, dtype=np.float32) / stride)[None, :]
        at = np.broadcast_arrays(y, x)
        return tuple(map_coordinates(v, at, order=1, mode="nearest") for v in (self.p, self.q))


@dataclass(frozen=True)
class SFSBandModel(SheetGradients):
    """What a band of a large sheet needs of the sfs method's sheet stage: its solution
    (:class:`SheetGradients`) and the model it ended with, so that each band runs one SFS from that
    solution at its own resolution, under the sheet's regions, albedo and lobe, instead of fitting
    them again.

    chroma_level: the grey level the lamp pass is scaled to for the chromaticity regions;
    centres: (R, 3) L*a*b* of those regions; albedo: (R, C) ρ per region; sigma, k: (R,) the lamp
    lobe's σ (rad), k per region, or None (SFS without a lobe); specular_levels: (peak, background)
    of the reflector's specular peak (sfs.specular_peak_levels) where the paper's specular term was
    used, else None."""

    chroma_level: float
    centres: np.ndarray
    albedo: np.ndarray
    sigma: np.ndarray | None
    k: np.ndarray | None
    specular_levels: tuple | None


def _chroma(image, g, level):
    """The lamp pass scaled to the grey ``level`` per pixel: its chromaticity, free of the shading
    (one image cannot tell albedo from shading)."""
    return image * (level / np.maximum(g, 1e-6))[..., None]


def _normals_sfs(session, readers, clipped_counts, progress):
    """sfs: Zheng–Chellappa shape from shading (§3.2) on the first lamp pass, albedo per region (§3.1).

    Without a reflector pass: one SFS run with the histogram-peak albedo of each region. With one,
    SFS_LOBE_ROUNDS rounds: σ, k per region from the reflector pass with the last normals
    (gloss.fit.fit_reflector_lobe; the albedo tied to the lamp pass's histogram peak less its lobe
    at n = +z; σ, k damped between rounds) → SFS again with the lamp's lobe in R(p, q); then a
    last run with the paper's specular term: the reflector's specular peak pins n to its half
    vector (μ4, sfs.specular_peak_weight), kept if it fits both passes better (full model RMS).
    The model it ends with goes into NormalMaps.band_model (:class:`SFSBandModel`).
    """
    from ..albedo import histogram_peak
    from ..geometry import half_vector
    from ..gloss.fit import fit_reflector_lobe
    from ..normals.photometric_stereo import grey
    from ..normals.sfs import shape_from_shading, specular_peak_levels, specular_peak_weight
    from ..reflectance import lobe, torrance_sparrow
    first = session.diffuse_passes[0]
    light = first.light.direction
    image, valid = read_whole(first, readers, clipped_counts)
    g = grey(image)
    chroma_level = float(np.median(g[valid])) if valid.any() else 1.0
    region_rho, labels, centres = _region_albedo(_chroma(image, g, chroma_level), image, light, valid)
    albedo_map = region_rho[labels]
    res = shape_from_shading(image, light, albedo_map, valid=valid)
    lamp_image, report = image, {}
    res_gloss = levels = None            # the lobe and the specular term of the run kept
    if session.specular_passes:
        sp = session.specular_passes[0]
        reflector, _ = read_whole(sp, readers, clipped_counts)
        x_r = grey(reflector)
        s_r = sp.light.direction
        regions = int(labels.max()) + 1
        alpha_z = float(np.arccos(np.clip(half_vector(light)[2], -1.0, 1.0)))
        peaks = np.array([[histogram_peak(image[..., c][(labels == r) & valid]) for c in range(image.shape[2])]
                          for r in range(regions)])                       # (R, C), ρ·s_z + lobe at n = +z
        sigma, k = np.full(regions, 0.2), np.full(regions, 0.05)
        rng = np.random.default_rng(0)

        def misfit(normal, rho_grey, sig_map, k_map):   # RMS of both passes under the full model, pixel units
            model = [rho_grey * np.maximum(normal @ d.astype(np.float32), 0.0)
                     + torrance_sparrow(normal, d.astype(np.float32), sig_map, k_map) for d in (light, s_r)]
            return float(np.sqrt(np.mean(((model[0] - g) ** 2 + (model[1] - x_r) ** 2)[valid]) / 2))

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
                    return (peak_grey - lobe(alpha_z, 1.0, sg, kk)) / light[2]

                fs, fk = fit_reflector_lobe(x_r.ravel()[idx], np.maximum(nr @ s_r, 0.0),
                                            np.arccos(np.clip(nr @ half_vector(s_r), -1.0, 1.0)), nr[:, 2],
                                            rho_of, (sigma[r], k[r]))
                sigma[r], k[r] = (np.sqrt(sigma[r] * fs), np.sqrt(k[r] * fk)) if round_ else (fs, fk)
            lobe_z = lobe(alpha_z, 1.0, sigma, k)[:, None]
            round_rho = np.maximum((peaks - lobe_z) / light[2], 1e-3).astype(np.float32)
            round_albedo = round_rho[labels]
            trial = shape_from_shading(image, light, round_albedo, valid=valid, gloss=(sigma[labels], k[labels]))
            model = (grey(round_albedo), sigma[labels], k[labels])
            # SFS under a lobe can run away (measured: a crumpled gold foil ended at n_z ≈ 0.09): a round
            # is kept only where it explains both passes better than the normals it started from
            kept = misfit(trial.normal, *model) <= misfit(res.normal, *model)
            history.append({"sigma": sigma.round(5).tolist(), "k": k.round(5).tolist(), "kept": bool(kept)})
            if not kept:
                break
            res, albedo_map, region_rho, res_gloss = trial, round_albedo, round_rho, (sigma.copy(), k.copy())
            lamp_image = _less_lamp_lobe(image, res.normal, light, sigma[labels], k[labels])
        rho_grey, sig_map, k_map = grey(albedo_map), sigma[labels], k[labels]

        specular = x_r - rho_grey * np.maximum(res.normal @ s_r.astype(np.float32), 0.0)
        weight = specular_peak_weight(specular)
        del reflector
        used = False
        if weight.any():
            # the paper's μ4 term; kept only where it explains the two passes better than without it
            pinned = shape_from_shading(image, light, albedo_map, specular_mask=weight, specular_light=s_r,
                                        valid=valid, gloss=(sig_map, k_map))
            before, after = misfit(res.normal, rho_grey, sig_map, k_map), misfit(pinned.normal, rho_grey, sig_map, k_map)
            used = after < before
            if used:
                res, res_gloss, levels = pinned, (sigma, k), specular_peak_levels(specular)
                lamp_image = _less_lamp_lobe(image, res.normal, light, sig_map, k_map)
            report["misfit_without_with_specular_term"] = [round(before, 6), round(after, 6)]
        report.update({"lamp_lobe_rounds": history, "specular_pixels": int((weight > 0).sum()),
                       "specular_term_used": used})
    if progress:
        progress(f"normals by shape from shading ({int(labels.max()) + 1} albedo region(s), "
                 f"{report.get('specular_pixels', 0)} specular-peak pixels, sweeps per level {res.iterations})")
    band_model = SFSBandModel(session.dpi, res.p, res.q, chroma_level, centres, region_rho,
                              *(res_gloss or (None, None)), levels)
    return _sfs_maps(res, image, lamp_image, albedo_map, valid, light, report, band_model)


#: rows at a band's edges inside the sheet whose gradients stay the sheet stage's in sfs
SFS_HELD_ROWS = 8


def _normals_sfs_band(session, readers, clipped_counts, model, rows, sheet_height):
    """sfs on the rows ``rows`` of a large sheet of ``sheet_height`` rows (``session`` is that band):
    one SFS run at the band's resolution from the sheet stage's solution (:class:`SFSBandModel`, its
    regions, albedo, lobe and specular term), over the pyramid levels between the two resolutions,
    the SFS_HELD_ROWS at its edges inside the sheet held at that solution."""
    import math

    from ..geometry import normals_from_gradients
    from ..normals.photometric_stereo import grey
    from ..normals.sfs import shape_from_shading, specular_peak_weight
    from ..regions import label_pixels
    first = session.diffuse_passes[0]
    light = first.light.direction
    image, valid = read_whole(first, readers, clipped_counts)
    labels = (label_pixels(_chroma(image, grey(image), model.chroma_level), model.centres)
              if len(model.centres) > 1 else np.zeros(valid.shape, np.uint8))
    albedo_map = model.albedo[labels]
    p, q = model.start(session.dpi, rows, session.width)
    gloss = None if model.sigma is None else (model.sigma[labels], model.k[labels])
    weight = s_r = None
    if model.specular_levels is not None:
        sp = session.specular_passes[0]
        reflector, _ = read_whole(sp, readers, clipped_counts)
        s_r = sp.light.direction
        shading = np.maximum(normals_from_gradients(p, q) @ s_r.astype(np.float32), 0.0)
        weight = specular_peak_weight(grey(reflector) - grey(albedo_map) * shading, levels=model.specular_levels)
        del reflector, shading
    levels = 1 + max(0, math.ceil(math.log2(session.dpi / model.dpi)))
    hold = np.zeros(valid.shape, bool)
    if rows.start > 0:
        hold[:SFS_HELD_ROWS] = True
    if rows.stop < sheet_height:
        hold[-SFS_HELD_ROWS:] = True
    res = shape_from_shading(image, light, albedo_map, specular_mask=weight, specular_light=s_r, valid=valid,
                             gloss=gloss, start=(p, q), levels=levels, hold=hold)
    lamp_image = image if gloss is None else _less_lamp_lobe(image, res.normal, light, *gloss)
    return _sfs_maps(res, image, lamp_image, albedo_map, valid, light, {"band_levels": levels}, None)


def _less_lamp_lobe(image, normal, light, sigma, k):
    """The lamp pass ``image`` (H, W, C) less its own lobe (§3.3, eq. 1) at ``normal`` under the
    lamp ``light``, σ and k maps (H, W), clipped at 0."""
    from ..reflectance import torrance_sparrow
    return np.maximum(image - torrance_sparrow(normal, light.astype(np.float32), sigma, k)[..., None], 0.0)


def _sfs_maps(res, image, lamp_image, albedo_map, valid, light, report, band_model):
    """NormalMaps of an SFS result: the albedo from the lamp pass less its lobe where it is lit,
    the region's elsewhere; the confidence from the Lambertian residual."""
    from ..normals.photometric_stereo import grey
    shading = np.maximum(res.normal @ light.astype(np.float32), 0.0)
    albedo = np.where(shading[..., None] > 0.1, lamp_image / np.maximum(shading, 1e-6)[..., None], albedo_map)
    residual = np.abs(grey(albedo_map) * shading - grey(lamp_image)) / np.maximum(grey(albedo_map), 1e-6)
    confidence = np.where(valid, np.clip(1.0 - residual / 0.1, 0.0, 1.0), 0.0)
    report.update({"brightness_rms": res.brightness_rms, "excluded_pixels": res.excluded_pixels,
                   "sweeps_per_level": res.iterations})
    return NormalMaps(res.normal, albedo.astype(np.float32), confidence.astype(np.float32), ~valid,
                      method_report=report, band_model=band_model)
