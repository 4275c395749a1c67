"""The gloss stage of reconstruct: specular separation, σ, k per region and per pixel, and the
joint refinement of normals, albedo, σ and k under the full model.
"""
from dataclasses import dataclass

import numpy as np

from ..geometry import angular_error_deg
from ..gloss.fit import best_gloss, fit_region, fit_region_model, local_maps, search_gloss
from ..gloss.refine import refine_pixels
from ..gloss.separation import region_noise, specular_from_residual, specular_residual
from ..normals.photometric_stereo import COPLANAR_TOLERANCE, light_conditioning
from ..parallel import map_chunks
from ..reflectance import NEGLIGIBLE_LOBE, lobe_angles, torrance_sparrow
from ..regions import FLAT_NORMAL_DEG, albedo_to_lab, compact_regions, label_pixels, segment_albedo, split_by_gloss
from .passes import chunk_rows


@dataclass
class GlossMaps:
    """Result of the gloss stage: σ, k per region and per pixel (paper §3.3).

    fits: a :class:`glossscan_core.gloss.fit.GlossFit` per region; sigma (H, W) float32 σ in
    radians; k (H, W) float32 in pixel units; confidence (H, W) float32 in [0, 1] of the per-pixel
    values; report: the specular separation's noise and floors for report.json.
    """

    fits: list
    sigma: np.ndarray
    k: np.ndarray
    confidence: np.ndarray
    report: dict
    #: (H,) pixels of each row above the noise floor
    above_per_row: np.ndarray | None = None


def estimate_gloss(session, readers, normal, albedo, labels, n_regions, usable, window, clipped_counts,
                   given=None, per_pixel=True):
    """Specular separation and the σ, k fit of the reflector pass: :class:`GlossMaps`, None without one.

    ``given``: the GlossMaps of the whole sheet (a band of it is being processed): its region fits,
    noise and floors are used instead of being fitted again on this part of the sheet.
    ``per_pixel`` False: the region fits and the report only (sigma, k, confidence None), for a
    caller that needs no per-pixel maps.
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

    clipped_counts[p.file.name] += sum(map_chunks(band, h, chunk_rows(w)))
    if given is None:
        comp = specular_from_residual(residual, valid)
        del residual
        # noise and floor per region from pixel differences: the negative residuals behind comp's
        # sheet-wide value also hold the normals' model error (gloss.separation.region_noise)
        noise, floors = region_noise(comp.residual, valid, labels, n_regions, comp.noise_sigma)
        fits = []
        for r in range(n_regions):
            m = (labels == r) & valid
            fits.append(fit_region(comp.residual[m], alpha[m], cos_theta[m], noise[r], floors[r]))
        noise_sigma, noise_floor = comp.noise_sigma, comp.noise_floor
    else:
        noise_sigma, noise_floor = given.report["noise_sigma"], given.report["noise_floor"]
        comp = specular_from_residual(residual, valid, noise_floor=noise_floor)
        del residual
        fits = given.fits
        noise = np.array(given.report["region_noise_sigma"])
        floors = np.array(given.report["region_noise_floor"])
    above = valid & (comp.specular > floors.astype(np.float32)[labels])
    if not per_pixel:
        sigma_map = k_map = conf = None
    else:
        sigma_map, k_map, conf = local_maps(comp.specular, above, alpha, cos_theta, labels, fits,
                                            noise_sigma, window, band_rows=chunk_rows(w, 256))
    report = {"pass": p.file.name, "noise_sigma": noise_sigma, "noise_floor": noise_floor,
              "region_noise_sigma": [round(float(v), 7) for v in noise],
              "region_noise_floor": [round(float(v), 7) for v in floors],
              "window_px": window, "pixels_above_floor": int(above.sum())}
    return GlossMaps(fits, sigma_map, k_map, conf, report, above.sum(axis=1))


#: joint refinement: at most this many iterations of the joint σ, k, normals fit per region
REFINE_ITERATIONS = 40
#: per-pixel Levenberg–Marquardt of the joint refinement: at most this many steps, and a pixel stops
#: once a step moves its normal less than the tolerance. Measured on an 8.7 Mpx print (2.1 Mpx
#: refined): the mean change per step falls below 0.01° after the 8th step, so the 30-step
#: default of refine_pixels spent most of its time on movements nobody can see.
REFINE_PIXEL_ITERATIONS = 10
REFINE_PIXEL_TOLERANCE_DEG = 0.02


def refinement_blocker(session, enabled):
    """Why joint refinement cannot run on this session (a sentence), or None when it can.

    It needs a reflector pass (σ, k to model the lobe with) and lamp + reflector lights that
    are not coplanar (photometric stereo from three or more lights).
    """
    if not enabled:
        return "disabled (joint_refinement=False)"
    if not session.specular_passes:
        return "no reflector pass: no σ, k to model the lobe with"
    lights = np.array([p.light.direction for p in (*session.diffuse_passes, session.specular_passes[0])])
    cond = light_conditioning(lights)
    if cond < COPLANAR_TOLERANCE:
        return (f"the lamp and reflector lights are coplanar (conditioning {cond:.4f}): the full model "
                "cannot fix the normal's third component; with two lamps (ps2) σ, k, the albedo and the "
                "in-plane normals were fitted jointly under it before the solve (normals.lamp_lobes.joint)")
    return None


def region_models(session, readers, maps, fits, labels, n_regions):
    """Steps 1–2 of :func:`refine_jointly`: per region (σ, k) under the full model over the lamp and
    reflector passes, with the search's and the joint fit's reports: (gloss, search, history)."""
    used = (*session.diffuse_passes, session.specular_passes[0])
    lights = np.array([p.light.direction for p in used])
    chosen, values, valid_s = _gather_region_samples(session, readers, used, maps, labels, n_regions)
    normal_flat = maps.normal.reshape(-1, 3)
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
        # σ, k and the normals trade off (a narrower lobe with normals turned toward it): the joint fit
        # runs from the search's best and from the paper's fit, and the one the data favour is kept
        # (measured on a forward-model gold sheet, true σ 0.11, k 0.95: from the search's 0.08, 0.8 it
        # ended at 0.080, 0.85 and 3.9° mean, from the paper's 0.167, 0.91 at 0.110, 0.953 and 0.8°)
        starts = [region_gloss[r]] + ([(fits[r].sigma, fits[r].k)] if not fits[r].matte
                                      and (fits[r].sigma, fits[r].k) != region_gloss[r] else [])
        ends = [fit_region_model(values[r], lights, valid_s[r], normal_flat[at], *g, max_iterations=REFINE_ITERATIONS)
                for g in starts]
        pick, costs = best_gloss(values[r], lights, valid_s[r], normal_flat[at], [e[:2] for e in ends])
        sig, kk, h = ends[pick]
        if len(ends) > 1:
            h[-1]["start_costs"] = [round(c, 9) for c in costs]
            h[-1]["start"] = ["search", "paper fit"][pick]
        region_gloss[r] = (sig, kk)
        history.append(h)
    return region_gloss, search, history


def near_rescued(rescued):
    """(H, W) bool: the pixels within one pixel (8-neighbourhood) of one in ``rescued`` (H, W) bool,
    where the refinement's extra starts moved a pixel to another minimum: where they are tried again."""
    from scipy import ndimage
    return ndimage.binary_dilation(rescued, np.ones((3, 3), bool))


#: a lamp with n·s below this leaves the photometric-stereo albedo of a pixel uncertain (attached shadow)
SHADOW_COS = 0.05
#: most rounds of refinement → segmentation in :func:`refine_and_segment`
SEGMENT_ROUNDS = 3
#: the labels count as settled when at most this share of the pixels changed region
SETTLED_SHARE = 0.005


def lobe_free(session, maps, labels, region_gloss):
    """(H, W) bool: solved pixels that no lamp leaves in attached shadow and whose albedo the lamps'
    predicted lobes (§3.3, eq. 1, each region's σ, k) would move by less than NEGLIGIBLE_LOBE."""
    sigma = np.array([g[0] for g in region_gloss], np.float32)
    k = np.array([g[1] for g in region_gloss], np.float32)
    free = np.empty(labels.shape, bool)

    def band(rows):
        normal, lab = maps.normal[rows], labels[rows]
        lobe_sum = np.zeros(lab.shape, np.float32)
        weight = np.zeros(lab.shape, np.float32)
        lit = ~maps.unsolved[rows]
        for p in session.diffuse_passes:
            s = p.light.direction.astype(np.float32)
            shading = np.einsum("hwi,i->hw", normal, s)
            lit &= shading > SHADOW_COS
            lobe_sum += np.maximum(shading, 0.0) * torrance_sparrow(normal, s, sigma[lab], k[lab])
            weight += shading * shading
        free[rows] = lit & (lobe_sum <= NEGLIGIBLE_LOBE * np.maximum(weight, 1e-8))

    map_chunks(band, labels.shape[0], chunk_rows(labels.shape[1]))
    return free


def region_overlap(old, new):
    """(R_old, R_new) int64: the pixels of each region of the label map ``old`` in each of ``new``."""
    counts = np.zeros((int(old.max()) + 1, int(new.max()) + 1), np.int64)
    np.add.at(counts, (old.ravel(), new.ravel()), 1)
    return counts


def relabelled_share(old, new):
    """Share of pixels whose region changed between two label maps, regions matched by overlap."""
    counts = region_overlap(old, new)
    if counts.shape[0] != counts.shape[1]:
        return 1.0
    return 1.0 - counts.max(axis=1).sum() / old.size if len(set(counts.argmax(axis=1))) == len(counts) else 1.0


#: a colour cluster is a material only where at least this share of its pixels are lobe-free, relative
#: to the sheet's share: a cluster made by highlights lies where lobes are predicted, a material anywhere
SUPPORT_RATIO = 0.5
#: … judged only where at least this share of the sheet is lobe-free (a broad, strong lobe reaches the
#: 45° lamps everywhere: measured 0.01 % lobe-free on a print of σ 0.15, k 0.58, whose ink then lost)
MIN_FREE_SHARE = 0.05


def material_regions(albedo, usable, free, max_regions, clusters=None):
    """(labels, centres, clusters found) of the refined ``albedo``: colour clusters of every solved
    pixel (:func:`~glossscan_core.regions.segment_albedo`, or ``clusters`` = its (labels, centres)
    where the caller has them already), each kept only where SUPPORT_RATIO of
    the sheet's share of ``free`` pixels supports it (where MIN_FREE_SHARE of the sheet is free) or
    it is no lighter (L*) or smaller than the nearest supported one; the others' pixels go to the
    nearest kept one."""
    labels, centres = clusters or segment_albedo(albedo, mask=usable, max_regions=max_regions)
    if len(centres) == 1:
        return labels, centres, 1
    sheet_share = free[usable].mean() if usable.any() else 0.0
    if sheet_share < MIN_FREE_SHARE:        # a lobe everywhere: nothing to tell a highlight by
        return labels, centres, len(centres)
    pixels = np.bincount(labels[usable], minlength=len(centres))
    supported = np.bincount(labels[usable & free], minlength=len(centres))
    keep = supported >= SUPPORT_RATIO * sheet_share * pixels
    if keep.all() or not keep.any():
        return labels, centres, len(centres)
    # a highlight only adds light to part of its material: a cluster darker than, or as large as, the
    # nearest supported one is a material (measured: a bumpy sheet on the platen lid, whose lobe was
    # predicted over all the sheet, lost its region to the lid's)
    kept = np.flatnonzero(keep)
    nearest = kept[np.argmin(((centres[:, None, :] - centres[kept][None]) ** 2).sum(axis=-1), axis=1)]
    keep |= (centres[:, 0] <= centres[nearest, 0]) | (pixels >= pixels[nearest])
    return (*compact_regions(label_pixels(albedo, centres[keep]), centres[keep]), len(centres))


def specular_excess(session, readers, maps):
    """Evidence of gloss that colour lacks, for :func:`~glossscan_core.regions.split_by_gloss`:
    (excess, flat) of the current ``maps``, the reflector pass's excess over their Lambert
    prediction (H, W) float32 (:func:`~glossscan_core.gloss.separation.specular_residual`) and the
    solved, unclipped pixels whose normal lies within FLAT_NORMAL_DEG of +z; None without a
    reflector pass."""
    if not session.specular_passes:
        return None
    p = session.specular_passes[0]
    h, w = maps.normal.shape[:2]
    excess, flat = np.empty((h, w), np.float32), np.empty((h, w), bool)
    cos_flat = np.float32(np.cos(np.radians(FLAT_NORMAL_DEG)))

    def band(rows):
        values, clipped = readers[p.index].read(rows)
        excess[rows] = specular_residual(values, maps.albedo[rows], maps.normal[rows], p.light.direction)
        flat[rows] = (maps.normal[rows][..., 2] >= cos_flat) & ~clipped & ~maps.unsolved[rows]

    map_chunks(band, h, chunk_rows(w))
    return excess, flat


def refine_and_segment(session, readers, maps, max_regions, window, progress, clipped_counts):
    """Regions of the sheet's materials from evidence a highlight cannot fake, with the joint refinement.

    Photometric stereo takes the lamp passes as diffuse, so on a glossy, steep sheet their
    highlights enter its albedo as bright blobs, which a segmentation of that albedo makes regions
    of their own (whose σ, k then come out absurd). Here the sheet starts as one region; each
    round fits σ, k per region and refines normals and albedo under the full model
    (:func:`refine_jointly`), then segments the refined albedo (:func:`material_regions`): a
    colour cluster found only where the first round's lobe is predicted is a highlight, not a
    material. Two materials of one colour (or that the lamps' lobes make look alike) are told apart
    by the gloss of their flat pixels (:func:`~glossscan_core.regions.split_by_gloss`, on the
    photometric-stereo maps' :func:`specular_excess`): the sheet starts as one region so split, and
    every round's colour regions are split so too. (Only here: the split trusts the normals to say
    which pixels are flat, as photometric stereo from three lights can; two lamps leave the tilt
    across their plane uncertain, and on the corpus's tuning half split 3 of its 11 uniform sheets
    so.) Rounds stop when the labels settle
    (SETTLED_SHARE) or after SEGMENT_ROUNDS. A uniform sheet is one region after one round. Returns
    (labels, centres, gloss, refinement report, segmentation report); ``maps`` are updated in place.
    """
    usable = ~maps.unsolved
    evidence = specular_excess(session, readers, maps)     # before the refinement changes the maps

    def restart_after(old):      # a later round starts where the last ended: extra starts where they found
        # another minimum there, or where a pixel changed region (from its old region's main successor)
        main = region_overlap(old, labels).argmax(axis=1).astype(labels.dtype)
        return near_rescued(maps.rescued) | (labels != main[old])

    def by_gloss(labels, centres):
        if evidence is None:
            return labels, centres, 0
        return split_by_gloss(labels, centres, maps.albedo, *evidence, usable, max_regions)

    centres = albedo_to_lab(maps.albedo[usable].mean(axis=0) if usable.any() else maps.albedo[0, 0])[None]
    labels, centres, first_splits = by_gloss(np.zeros(usable.shape, np.uint8), centres)
    rounds, free, gloss_split = [], None, first_splits > 0
    for round_ in range(1, SEGMENT_ROUNDS + 1):
        counts = clipped_counts if round_ == 1 else {p.file.name: 0 for p in session.passes}
        first = estimate_gloss(session, readers, maps.normal, maps.albedo, labels, len(centres), usable, window,
                               counts, per_pixel=False)
        gloss, refinement = refine_jointly(session, readers, maps, first.fits, labels, len(centres), window,
                                           progress, may_restart=None if round_ == 1 else restart_after(previous))
        del first
        previous = labels
        if free is None:              # where the sheet-wide lobe of the first round shows in no lamp pass
            free = lobe_free(session, maps, labels, [(r["sigma"], r["k"]) for r in refinement["regions"]])
        new, new_centres, found = material_regions(maps.albedo, usable, free, max_regions)
        new, new_centres, splits = by_gloss(new, new_centres)
        changed = float(relabelled_share(labels, new))
        rounds.append({"regions": len(centres), "clusters_found": found, "gloss_splits": splits,
                       "regions_found": len(new_centres), "relabelled_share": round(changed, 5)})
        if changed <= SETTLED_SHARE or round_ == SEGMENT_ROUNDS:
            break                         # the labels, σ and k of the last refinement stay together
        labels, centres, gloss_split = new, new_centres, splits > 0
        progress(f"{len(centres)} material region(s) on the refined albedo: fitting and refining again")
    segmentation = {"evidence": "the refined albedo; a colour cluster counts where the lamps show no lobe; "
                                "a region is split where its flat pixels hold two glosses",
                    "lobe_free_share": round(float(free[usable].mean()) if usable.any() else 0.0, 4),
                    "gloss_splits_first": first_splits, "rounds": rounds, "settled": bool(changed <= SETTLED_SHARE),
                    "gloss_split": bool(gloss_split)}
    return labels, centres, gloss, refinement, segmentation


def segment_without_refinement(session, readers, maps, max_regions, window, clipped_counts):
    """Regions and the gloss where no joint refinement runs (lights in one plane, or it is switched off).

    The ps2 and sfs methods take the lamps' lobes out of their albedo as far as their model goes,
    but on a steep, glossy sheet the rest still shows as bright blobs that a plain segmentation
    makes regions of (measured: a uniform gold crumple sheet came out as three). As in
    :func:`refine_and_segment`, the sheet's gloss is fitted as one region first; its lobe-free
    pixels (:func:`lobe_free`) then judge the colour clusters (:func:`material_regions`), and where
    more than one material is kept the gloss is fitted again per region. Returns (labels, centres,
    :class:`GlossMaps` or None, segmentation report)."""
    usable = ~maps.unsolved
    labels, centres = segment_albedo(maps.albedo, mask=usable, max_regions=max_regions)
    report = {"evidence": "the albedo of the normals stage"}
    if len(centres) == 1 or not session.specular_passes:
        return labels, centres, estimate_gloss(session, readers, maps.normal, maps.albedo, labels, len(centres),
                                               usable, window, clipped_counts), report
    one = np.zeros(labels.shape, np.uint8)
    sheet = estimate_gloss(session, readers, maps.normal, maps.albedo, one, 1, usable, window,
                           {p.file.name: 0 for p in session.passes}, per_pixel=False)   # clipped: counted below
    fit = sheet.fits[0]
    free = lobe_free(session, maps, one, [(fit.sigma, 0.0 if fit.matte else fit.k)])
    labels, centres, found = material_regions(maps.albedo, usable, free, max_regions, clusters=(labels, centres))
    report = {"evidence": "the albedo of the normals stage; a colour cluster counts where the lamps show no lobe",
              "lobe_free_share": round(float(free[usable].mean()) if usable.any() else 0.0, 4),
              "clusters_found": found, "regions_found": len(centres)}
    gloss = estimate_gloss(session, readers, maps.normal, maps.albedo, labels, len(centres), usable, window,
                           clipped_counts)
    return labels, centres, gloss, report


def refine_jointly(session, readers, maps, fits, labels, n_regions, window, progress, may_restart=None):
    """Joint refinement (:mod:`glossscan_core.gloss.refine`) after the gloss fit.

    Block-coordinate descent of one cost — the full model (Lambert + simplified Torrance–Sparrow
    lobe, §3.3 eq. 1) over every lamp pass and the reflector pass:

    1. per region, a start for σ and k by a coarse search (:func:`glossscan_core.gloss.fit.search_gloss`), since the
       first gloss fit on highlight-biased albedo can come out matte or too broad;
    2. per region, on a random sample of its pixels, σ, k and the sample's normals (albedo
       eliminated) by one Levenberg–Marquardt (:func:`glossscan_core.gloss.fit.fit_region_model`);
    3. per pixel of every glossy region, normal and albedo by Levenberg–Marquardt with the region's
       σ, k (:func:`glossscan_core.gloss.refine.refine_pixels`, with its extra starts);
    4. the paper's gloss fit (:func:`estimate_gloss`) once more on the refined normals and albedo,
       for the σ, k maps and the report.

    An undamped fixed point (subtract the predicted lobe, re-solve) oscillated and a damped one
    converged slowly (measured); solving each pixel under the full model does not.
    Per-region σ, k are used in the model, not the per-pixel maps: on uniform sheets the windowed
    maps are noisy and pulled the normals off (measured mean 3.9° against 0.29° with region values).
    ``fits``: the first gloss fit per region. Updates ``maps`` in place; returns (gloss, report
    dict). :func:`refinement_blocker` says first whether it can run.
    """
    region_gloss, search, history = region_models(session, readers, maps, fits, labels, n_regions)
    if maps.rescued is None:       # over every round: a later round starts where the last one ended
        maps.rescued = np.zeros(labels.shape, bool)
    totals = refine_normals(session, readers, maps, labels, region_gloss, may_restart=may_restart)
    scratch = {p.file.name: 0 for p in session.passes}  # clipped pixels are already counted
    gloss = estimate_gloss(session, readers, maps.normal, maps.albedo, labels, n_regions,
                           ~maps.unsolved, window, scratch)
    used = (*session.diffuse_passes, session.specular_passes[0])
    converged = all(h is None or h[-1]["iterations"] < REFINE_ITERATIONS for h in history)
    progress(f"joint refinement of {totals['pixels']} pixels, σ/k: "
             + ", ".join(f"{g[0]:.3f}/{g[1]:.3f}" for g in region_gloss))
    return gloss, {
        "applied": True, "converged": converged, "passes": [p.file.name for p in used],
        "gloss_search": search,
        "regions": [{"region": r, "sigma": round(g[0], 5), "k": round(g[1], 5), "iterations": 0 if h is None else h[-1]["iterations"],
                     "per_iteration": h} for r, (g, h) in enumerate(zip(region_gloss, history))],
        "pixels": pixel_figures(totals)}


def new_totals():
    """Empty sums of the refinement's per-pixel figures (:func:`add_totals`, :func:`pixel_figures`)."""
    return {"pixels": 0, "lm_iterations": 0, "change_sum": 0.0, "change_max": 0.0, "cost_start": 0.0,
            "cost_end": 0.0, "samples": 0, "change_per_iteration": []}


def add_totals(totals, part):
    """Add the sums ``part`` of some pixels (a band's) to ``totals``, in place."""
    for key in ("pixels", "change_sum", "cost_start", "cost_end", "samples"):
        totals[key] += part[key]
    totals["lm_iterations"] = max(totals["lm_iterations"], part["lm_iterations"])
    totals["change_max"] = max(totals["change_max"], part["change_max"])
    per = totals["change_per_iteration"]
    per.extend([0.0] * (len(part["change_per_iteration"]) - len(per)))
    for i, c in enumerate(part["change_per_iteration"]):
        per[i] += c


def pixel_figures(totals):
    """report.json's joint_refinement → pixels from the sums of :func:`refine_normals`."""
    pixels = max(totals["pixels"], 1)
    return {"refined": totals["pixels"], "lm_iterations": totals["lm_iterations"],
            "mean_change_deg": round(totals["change_sum"] / pixels, 4),
            "max_change_deg": round(totals["change_max"], 3),
            "mean_change_per_iteration_deg": [round(c / pixels, 5) for c in totals["change_per_iteration"]],
            "rms_residual_before": round(float(np.sqrt(totals["cost_start"] / max(totals["samples"], 1))), 6),
            "rms_residual_after": round(float(np.sqrt(totals["cost_end"] / max(totals["samples"], 1))), 6)}


def refine_normals(session, readers, maps, labels, region_gloss, only=None, may_restart=None, neighbour_start=None):
    """Step 3 of :func:`refine_jointly`: every solved pixel of a glossy region (and of ``only``,
    (H, W) bool, where given) refined under the full model with its region's (σ, k)
    (``region_gloss``, by label), in bands of rows; ``maps`` updated in place, its ``rescued``
    (where not None) marked where extra starts moved a pixel. ``neighbour_start(rows)`` →
    (rows, W, 3) and ``may_restart`` (H, W) bool: as :func:`~glossscan_core.gloss.refine.refine_pixels`
    takes them (None: none, and all). Returns the sums of the report's pixel figures
    (:func:`pixel_figures`)."""
    used = (*session.diffuse_passes, session.specular_passes[0])
    lights = np.array([p.light.direction for p in used])
    region_sigma = np.array([g[0] for g in region_gloss], np.float32)   # looked up per band: no full-size maps
    region_k = np.array([g[1] for g in region_gloss], np.float32)
    totals = new_totals()

    def refine_band(rows):
        band, clipped = zip(*(readers[p.index].read(rows) for p in used))
        images, valid = np.stack(band), ~np.stack(clipped)
        normal = maps.normal[rows]
        sigma, k = region_sigma[labels[rows]], region_k[labels[rows]]
        # every solved pixel of a glossy region: photometric stereo's normal of a highlight pixel
        # is pulled off so far that the lobe it predicts there is faint (measured: 0.0025 against
        # 0.06 at the true normal), so selecting by the predicted lobe left 21 % of a sheet's
        # pixels, its highlights, at 5.3° (0.67° mean over the sheet refined, 1.57° selected)
        select = ~maps.unsolved[rows] & (valid.sum(axis=0) >= 3) & (k > 0)
        if only is not None:
            select &= only[rows]
        if not select.any():
            return None
        res = refine_pixels(images[:, select], lights, valid[:, select], normal[select],
                            sigma[select], k[select], max_iterations=REFINE_PIXEL_ITERATIONS,
                            tolerance_deg=REFINE_PIXEL_TOLERANCE_DEG,
                            may_restart=None if may_restart is None else may_restart[rows][select],
                            neighbour_start=None if neighbour_start is None else neighbour_start(rows)[select])
        moved = angular_error_deg(res.normal, normal[select])
        maps.normal[rows][select] = res.normal
        maps.albedo[rows][select] = res.albedo
        if maps.rescued is not None:
            maps.rescued[rows][select] |= res.rescued
        samples = int(valid[:, select].sum()) * images.shape[-1]
        # only sums go back: the bands' results held together would cost 40 bytes a pixel of the sheet
        return {"pixels": moved.size, "lm_iterations": res.iterations, "change_sum": float(moved.sum()),
                "change_max": float(moved.max()), "cost_start": res.cost_start * samples,
                "cost_end": res.cost_end * samples, "samples": samples,
                "change_per_iteration": [c * moved.size for c in res.change_deg]}

    for part in map_chunks(refine_band, session.height, chunk_rows(session.width)):
        if part is not None:
            add_totals(totals, part)
    return totals


#: the region model's sample (:func:`region_sample_size`): one pixel per this many mm² of the region,
#: no fewer than REGION_SAMPLE_MIN (the sample the corpus and the suite measure, 256 px sheets) and at
#: most REGION_SAMPLE_MAX pixels
REGION_SAMPLE_MM2 = 10.0
REGION_SAMPLE_MIN = 1500
REGION_SAMPLE_MAX = 6000


def region_sample_size(pixels, pixel_pitch_mm):
    """Pixels of a region of ``pixels`` pixels at ``pixel_pitch_mm`` that its model is fitted on.

    Set by the region's area, not its pixels, so that the sheet stage's subsample of a large sheet
    draws as many as the sheet held whole (:mod:`.tiles`). With a fixed 1500 the σ maps of the two
    differed by the samples' noise: 0.78 % mean on an A4 print at 600 dpi in bands, 0.33 % with this
    rule; the larger samples took 1.5 s more of that sheet's 121 s (two regions, 2 cores)."""
    wanted = round(pixels * pixel_pitch_mm ** 2 / REGION_SAMPLE_MM2)
    return int(min(pixels, max(REGION_SAMPLE_MIN, min(REGION_SAMPLE_MAX, wanted))))


def _gather_region_samples(session, readers, used, maps, labels, n_regions, seed=0):
    """A random subsample of each region's solved pixels (:func:`region_sample_size`; None below 50
    pixels): (flat indices per region, values (N, P_r, C) per region, valid (N, P_r) per region),
    read row by row (only the rows that hold a sample: a few thousand of a page's rows, not its
    every band)."""
    rng = np.random.default_rng(seed)
    chosen = []
    for r in range(n_regions):
        idx = np.flatnonzero((labels == r).ravel() & ~maps.unsolved.ravel())
        size = region_sample_size(idx.size, session.pixel_pitch_mm)
        chosen.append(np.sort(rng.choice(idx, size, replace=False)) if idx.size >= 50 else None)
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
