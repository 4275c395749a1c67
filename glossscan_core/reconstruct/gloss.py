"""The gloss stage of reconstruct: specular separation, σ, k per region and per pixel, and the
joint refinement of normals, albedo, σ and k under the full model.
"""
from dataclasses import dataclass

import numpy as np

from ..geometry import angular_error_deg
from ..gloss.fit import fit_region, fit_region_model, local_maps, search_gloss
from ..gloss.refine import lobe_visible, refine_pixels
from ..gloss.separation import region_noise, specular_from_residual, specular_residual
from ..normals.photometric_stereo import COPLANAR_TOLERANCE, light_conditioning
from ..parallel import map_chunks
from ..reflectance import lobe_angles
from .passes import BAND_ROWS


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


def estimate_gloss(session, readers, normal, albedo, labels, n_regions, usable, window, clipped_counts):
    """Specular separation and the σ, k fit of the reflector pass: :class:`GlossMaps`, None without one."""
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
    # sheet-wide value also hold the normals' model error (gloss.separation.region_noise)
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
    return GlossMaps(fits, sigma_map, k_map, conf, report)


#: joint refinement: at most this many iterations of the joint σ, k, normals fit per region
REFINE_ITERATIONS = 40
#: per-pixel Levenberg–Marquardt of the joint refinement: at most this many steps, and a pixel stops
#: once a step moves its normal less than the tolerance. Measured on an 8.7 Mpx print (2.1 Mpx
#: refined): the mean change per step falls below 0.01° after the 8th step, so the 30-step
#: default of refine_pixels spent most of its time on movements nobody can see.
REFINE_PIXEL_ITERATIONS = 10
REFINE_PIXEL_TOLERANCE_DEG = 0.02


def refinement_blocker(session, gloss, enabled):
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


def refine_jointly(session, readers, maps, fits, labels, n_regions, window, progress):
    """Joint refinement (:mod:`glossscan_core.gloss.refine`) after the gloss fit.

    Block-coordinate descent of one cost — the full model (Lambert + simplified Torrance–Sparrow
    lobe, §3.3 eq. 1) over every lamp pass and the reflector pass:

    1. per region, a start for σ and k by a coarse search (:func:`glossscan_core.gloss.fit.search_gloss`), since the
       first gloss fit on highlight-biased albedo can come out matte or too broad;
    2. per region, on a random sample of its pixels, σ, k and the sample's normals (albedo
       eliminated) by one Levenberg–Marquardt (:func:`glossscan_core.gloss.fit.fit_region_model`);
    3. per pixel of the image, normal and albedo by Levenberg–Marquardt with the region's σ, k
       (:func:`glossscan_core.gloss.refine.refine_pixels`), for pixels whose predicted lobe is visible in some lamp pass
       or that lie in attached shadow of a lamp;
    4. the paper's gloss fit (:func:`estimate_gloss`) once more on the refined normals and albedo,
       for the σ, k maps and the report.

    An undamped fixed point (subtract the predicted lobe, re-solve) oscillated and a damped one
    converged slowly (measured); solving each pixel under the full model does not.
    Per-region σ, k are used in the model, not the per-pixel maps: on uniform sheets the windowed
    maps are noisy and pulled the normals off (measured mean 3.9° against 0.29° with region values).
    ``fits``: the first gloss fit per region. Updates ``maps`` in place; returns (gloss, report
    dict). :func:`refinement_blocker` says first whether it can run.
    """
    lamps = np.array([p.light.direction for p in session.diffuse_passes])
    used = (*session.diffuse_passes, session.specular_passes[0])
    lights = np.array([p.light.direction for p in used])
    chosen, values, valid_s = _gather_region_samples(session, readers, used, maps, labels, n_regions)
    normal_flat = maps.normal.reshape(-1, 3)   # a view: follows the refinement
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
        normal = maps.normal[rows]
        sigma, k = region_sigma[labels[rows]], region_k[labels[rows]]
        select = lobe_visible(normal, lamps, sigma, k)
        select |= (np.einsum("hwi,ni->hwn", normal, lamps.astype(np.float32)) < 0.05).any(axis=-1)
        select &= ~maps.unsolved[rows] & (valid.sum(axis=0) >= 3) & (k > 0)
        if not select.any():
            return None
        res = refine_pixels(images[:, select], lights, valid[:, select], normal[select],
                            sigma[select], k[select], max_iterations=REFINE_PIXEL_ITERATIONS,
                            tolerance_deg=REFINE_PIXEL_TOLERANCE_DEG)
        moved = angular_error_deg(res.normal, normal[select])
        maps.normal[rows][select] = res.normal
        maps.albedo[rows][select] = res.albedo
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
    gloss = estimate_gloss(session, readers, maps.normal, maps.albedo, labels, n_regions,
                           ~maps.unsolved, window, scratch)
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
        idx = np.flatnonzero((labels == r).ravel() & ~maps.unsolved.ravel())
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
