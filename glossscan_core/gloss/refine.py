"""Joint refinement of normals and albedo with the specular lobe in the model.

Photometric stereo (paper §4.2) takes the lamp passes as purely diffuse; on glossy, bumpy sheets
the 45° lamp passes carry highlights and bias the normals toward the lamps (measured: σ = 0.15
raised three-light error from 0.02° to 3.55°). Subtracting the predicted lobe and re-solving is a
fixed point that oscillates undamped and converges slowly damped. Here, instead, every pixel of a
glossy region is fitted directly to the full model of
:mod:`glossscan_core.reflectance` (paper §3.3, eq. 1)::

    I_ic = ρ_c·max(0, n·s_i) + k·exp(−α_i²/(2σ²)) / cos θ

over all its passes i and channels c, with σ, k held. The unknowns are the normal (two degrees of
freedom: the height gradients p, q with n ∝ (−p, −q, 1)) and the albedo ρ_c, which for a given
normal is linear and is eliminated in closed form (variable projection); the search runs on the
unbounded albedo and the result is clipped at :data:`glossscan_core.reflectance.ALBEDO_MIN`. The two remaining
parameters are found per pixel by Levenberg–Marquardt with the exact Jacobian, compiled
(:mod:`glossscan_core.gloss.pixel_lm`). Samples that are clipped are left out. The coplanar form
(every light in one plane, two-lamp scanner) fits the in-plane normal part instead, vectorised
over pixels with forward differences (:mod:`glossscan_core.optim`).
"""
from dataclasses import dataclass

import numpy as np
from scipy.special import chdtri

from ..geometry import angular_error_deg, gradients_from_normals, half_vector, normals_from_gradients, unit
from ..optim import block_arrow_levenberg_marquardt, damped_step_2x2, normal_blocks, update_damping
from ..reflectance import ALBEDO_MIN, K_MAX, K_MIN, SIGMA_MAX, SIGMA_MIN, lobe_from_cos, torrance_sparrow
from . import pixel_lm


@dataclass
class Refinement:
    """Result of :func:`refine_pixels`: per-pixel normal (P, 3), albedo (P, C), and the convergence."""

    normal: np.ndarray
    albedo: np.ndarray
    iterations: int
    change_deg: list          # mean change of the normal per iteration, degrees
    cost_start: float         # mean squared residual per sample before, pixel units²
    cost_end: float
    pixel_cost: np.ndarray    # (P,) sum of squared residuals per pixel at the end
    #: (P,) bool: pixels an extra start moved by more than the tolerance from the first start's fit
    rescued: np.ndarray | None = None


def model_residual(p, q, images, lights, valid, sigma, k, albedo_min=ALBEDO_MIN):
    """(residual (P, N·C), albedo (P, C), normal (P, 3)) of the full model at gradients p, q (P,), the
    eliminated albedo bounded below by ``albedo_min`` (−inf: unbounded)."""
    normal = normals_from_gradients(p, q)
    shading = np.maximum(np.einsum("pi,ni->np", normal, lights.astype(np.float32)), 0.0)  # (N, P), no BLAS threads
    lobe = np.stack([torrance_sparrow(normal, s, sigma, k) for s in lights])   # (N, P)
    y = images - lobe[..., None]                                               # (N, P, C)
    w = valid.astype(np.float32)
    wd = w * shading
    albedo = np.einsum("np,npc->pc", wd, y) / np.maximum((wd * shading).sum(axis=0), 1e-8)[:, None]
    albedo = np.maximum(albedo, albedo_min)     # least squares under the bound: the bound where it binds
    r = w[..., None] * (y - shading[..., None] * albedo[None])
    return np.transpose(r, (1, 0, 2)).reshape(r.shape[1], -1), albedo, normal


def refine_pixels(images, lights, valid, normal, sigma, k, max_iterations=30, tolerance_deg=1e-3, multistart=True,
                  may_restart=None, neighbour_start=None):
    """The normal and albedo of P pixels under the full reflection model.

    images: (N, P, C) float32 samples (pixel units) of P pixels under N lights (N, 3, sheet frame);
    valid: (N, P) bool; normal: (P, 3) start (photometric stereo); sigma, k: (P,) the gloss.

    The lobe is symmetric about the half vector h of each light, so the cost has a second
    minimum on the far side of h, where photometric stereo's pull toward the highlight puts
    the start (measured: 34 of 16 055 pixels of a σ = 0.15 bump sheet stayed 12–18° off). With
    ``multistart`` the pixels whose cost per sample exceeds RESTART_COST_FACTOR × the median are
    solved again from two more starts — the mirror of the start about h of the light with the
    largest predicted lobe, and the midpoint of the two — then, where still above, from the best
    normal of a coarse grid (:func:`grid_start`), and where still above, from the normals near the
    half vectors of the pixel's brightest samples (:func:`highlight_starts`), kept only where they
    explain the pixel as well as the restart cost asks (where the gloss itself is wrong they found
    lower costs at worse normals: measured on a Cycles print of true σ 0.28, k 1.03, fitted as
    σ 0.056, k 1.35, 2.8° → 9.1° mean); each keeps its lowest cost. ``neighbour_start`` (P, 3):
    the first start instead of ``normal``, from the solution of the pixel's neighbours (a band of
    a large sheet: the sheet stage's normals, interpolated); ``normal`` is then the second where
    the cost is above the limit. ``may_restart`` (P,) bool: the only pixels that may go on to the
    extra starts above (None: every pixel). Returns a :class:`Refinement` (iterations and changes
    of the first start, and the pixels the extra starts moved).
    """
    lights = np.asarray(lights, np.float64)
    images = np.asarray(images, np.float32)
    sigma = np.asarray(sigma, np.float32)
    k = np.asarray(k, np.float32)
    first = fit_pixels(images, lights, valid, normal if neighbour_start is None else neighbour_start, sigma, k,
                       max_iterations, tolerance_deg)
    normal_out, albedo_out, cost = first.normal.copy(), first.albedo, first.pixel_cost
    allowed = np.ones(cost.shape, bool) if may_restart is None else np.asarray(may_restart, bool)
    taken = np.zeros(cost.shape, bool)

    def keep_better(redo, res, below=np.inf):   # a restart's result where it explains a pixel better
        take = (res.pixel_cost < cost[redo]) & (res.pixel_cost / samples[redo] <= below)
        taken[redo[take]] = True
        normal_out[redo[take]] = res.normal[take]
        albedo_out[redo[take]] = res.albedo[take]
        cost[redo[take]] = res.pixel_cost[take]

    samples = np.maximum(valid.sum(axis=0), 1)
    per_sample = cost / samples
    redo = np.flatnonzero(per_sample > RESTART_COST_FACTOR * np.median(per_sample)) if multistart and cost.size \
        else np.zeros(0, int)
    if redo.size and neighbour_start is not None:
        keep_better(redo, fit_pixels(images[:, redo], lights, valid[:, redo], normal[redo], sigma[redo],
                                     k[redo], max_iterations, tolerance_deg))
        redo = redo[cost[redo] / samples[redo] > RESTART_COST_FACTOR * np.median(per_sample)]
    redo = redo[allowed[redo]]
    if redo.size:
        n0 = normal[redo]
        lobes = np.stack([torrance_sparrow(n0, s, sigma[redo], k[redo]) for s in lights])
        h = half_vector(lights)[np.argmax(lobes, axis=0)]
        mirror = 2 * np.sum(n0 * h, axis=1, keepdims=True) * h - n0
        mirror[:, 2] = np.maximum(mirror[:, 2], 0.2)
        mirror = unit(mirror)
        for start in (mirror, unit(n0 + mirror)):
            keep_better(redo, fit_pixels(images[:, redo], lights, valid[:, redo], start, sigma[redo], k[redo],
                                         max_iterations, tolerance_deg))
    if multistart and cost.size:     # what the two starts left: the best normal of a coarse grid
        limit = RESTART_COST_FACTOR * np.median(cost / samples)
        iterations = max(max_iterations, GRID_ITERATIONS)
        redo = np.flatnonzero((cost / samples > limit) & allowed)
        if redo.size:
            start = grid_start(images[:, redo], lights, valid[:, redo], sigma[redo], k[redo])
            keep_better(redo, fit_pixels(images[:, redo], lights, valid[:, redo], start, sigma[redo], k[redo],
                                         iterations, tolerance_deg))
        redo = np.flatnonzero(unexplained(cost / samples, samples, images.shape[2]) & allowed)
        for start_at, starts in highlight_starts(images[:, redo], lights, valid[:, redo], sigma[redo], k[redo]):
            at = redo[start_at]
            keep_better(at, fit_pixels(images[:, at], lights, valid[:, at], starts, sigma[at], k[at],
                                       max_iterations, tolerance_deg), limit)
    # the search runs on the unbounded albedo: under ρ ≥ 0 a normal a few degrees off a narrow lobe
    # over a dark channel cannot take its misplaced lobe back, so the cost walls in the true normal
    # (measured on a forward-model gold sticker: 613 pixels > 5° off against 479). Refitting the
    # normals of the pixels left with a negative albedo under the bound changed no corpus sheet by
    # more than 0.2° (tuning half) and moved the §5 study's σ 0.7 sheet from 0.675 to 0.62: the
    # albedo is only clipped to the bound.
    np.maximum(albedo_out, ALBEDO_MIN, out=albedo_out)
    total = max(int(valid.sum()) * images.shape[2], 1)
    at = np.flatnonzero(taken)
    taken[at] = angular_error_deg(normal_out[at], first.normal[at]) > tolerance_deg
    return Refinement(normal_out, albedo_out, first.iterations, first.change_deg, first.cost_start,
                      float(cost.sum() / total), cost, taken)


#: a pixel is solved again from other starts when its cost per sample exceeds this × the median:
#: a shallow wrong minimum costs only 2–4 × the median (forward-model gold bumps, 16 bits)
RESTART_COST_FACTOR = 2.0


#: the coarse grid of :func:`grid_start`: tilts from +z (degrees) and azimuth steps per tilt
GRID_TILTS_DEG = (0.0, 8.0, 16.0, 24.0, 32.0, 40.0, 48.0)
GRID_AZIMUTHS = 16
#: Levenberg–Marquardt steps from a grid start at least (few pixels get one: more steps cost little)
GRID_ITERATIONS = 30


def grid_normals():
    """(G, 3) unit normals of the coarse grid: GRID_TILTS_DEG × GRID_AZIMUTHS (one at the pole)."""
    out = [(0.0, 0.0, 1.0)]
    for tilt in np.radians(GRID_TILTS_DEG[1:]):
        az = np.arange(GRID_AZIMUTHS) * 2 * np.pi / GRID_AZIMUTHS
        out += list(zip(np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.full(az.shape, np.cos(tilt))))
    return np.asarray(out, np.float32)


def grid_start(images, lights, valid, sigma, k):
    """(P, 3) the normal of :func:`grid_normals` under which the full model (albedo eliminated)
    explains each pixel best: a start for pixels whose local fits all stayed in a wrong minimum.
    On a forward-model gold sheet (σ 0.11, k 0.95, slopes to 40°) photometric stereo started
    the highlight pixels 29° off and 6 % of the pixels stayed > 5° off with cost 4·10⁸ times the
    truth's; the grid's spacing (8°) lies within the reach of the local fit."""
    grid = grid_normals()
    images, valid, lights, halves = pixel_lm.as_kernel_inputs(images, valid, lights)
    return grid[best_normals(images, valid, lights, halves, grid, sigma, k, 1)[:, 0]]


def best_normals(images, valid, lights, halves, candidates, sigma, k, m):
    """(P, m) indices of the m candidate normals (G, 3) under which the full model explains each
    pixel best, lowest cost first (:func:`glossscan_core.gloss.pixel_lm.best_of_normals_kernel`;
    inputs as :func:`glossscan_core.gloss.pixel_lm.as_kernel_inputs` gives them)."""
    best = np.zeros((images.shape[1], m), np.int32)
    pixel_lm.best_of_normals_kernel(images, valid, lights, halves, np.asarray(candidates, np.float64),
                                    np.asarray(sigma, np.float64), np.asarray(k, np.float64), best)
    return best


#: :func:`highlight_starts` are tried where a pixel's cost exceeds what noise alone would give it
#: with this probability (:func:`unexplained`), not at the other restarts' 2 × the median: those
#: starts cost a few local fits a pixel
HIGHLIGHT_FALSE_ALARM = 1e-3


def unexplained(per_sample, samples, channels):
    """(P,) bool: pixels whose cost per sample exceeds the median by more than χ² noise would with
    probability HIGHLIGHT_FALSE_ALARM: the χ² quantile over the χ² median, with the degrees of
    freedom of the median pixel (its samples × channels less the normal's 2 and the albedo's
    ``channels`` unknowns; 3.8× for four lights and three channels). Residuals are not χ² where the
    model is inexact or the noise differs between materials: on a forward-model print of
    paper and dark ink it took in 7 % of the pixels."""
    dof = max(float(np.median(samples)) * channels - 2 - channels, 1.0)
    return per_sample > chdtri(dof, HIGHLIGHT_FALSE_ALARM) / chdtri(dof, 0.5) * np.median(per_sample)


#: :func:`highlight_starts`: the half vectors of this many of a pixel's brightest samples, …
HIGHLIGHT_LIGHTS = 2
#: … the normals around each within this many σ, this many σ apart (the local fit reaches the true
#: normal from about σ/2: measured on a tuning-half Cycles sheet, σ 0.10, k 1.35) …
HIGHLIGHT_REACH_SIGMAS = 1.5
HIGHLIGHT_STEP_SIGMAS = 0.5
#: … and the local fit from this many of them, the ones of least cost
HIGHLIGHT_FITS = 3


def highlight_ring(h, sigma):
    """(G, 3) unit normals within HIGHLIGHT_REACH_SIGMAS·σ (rad) of the unit half vector ``h``, on
    rings HIGHLIGHT_STEP_SIGMAS·σ apart with points as far apart along each ring; n_z > 0.2."""
    a = np.cross(h, (0.0, 0.0, 1.0))
    a = a / np.linalg.norm(a) if np.linalg.norm(a) > 1e-6 else np.array([1.0, 0.0, 0.0])
    b = np.cross(h, a)
    out = [h]
    step = HIGHLIGHT_STEP_SIGMAS * sigma
    for r in np.arange(1, round(HIGHLIGHT_REACH_SIGMAS / HIGHLIGHT_STEP_SIGMAS) + 1) * step:
        points = max(6, int(np.ceil(2 * np.pi * r / step)))
        t = np.arange(points) * (2 * np.pi / points)
        out += list(np.cos(r) * h + np.sin(r) * (np.cos(t)[:, None] * a + np.sin(t)[:, None] * b))
    out = np.asarray(out)
    return out[out[:, 2] > 0.2]


def highlight_starts(images, lights, valid, sigma, k):
    """Starts for pixels that every other start left in a wrong minimum: [(indices into the P
    pixels, (len, 3) start normals)], HIGHLIGHT_LIGHTS × HIGHLIGHT_FITS per pixel.

    A narrow, strong lobe makes a second minimum that takes the highlight into the albedo, the
    normal turned toward the lamp (measured on a tuning-half Cycles sheet, σ 0.10, k 1.35: 3 % of
    its pixels ended 18–20° off at 20× the cost of their true normal). Where a sample holds a
    highlight the normal lies within about σ of that light's half vector: the normals around the
    half vectors of the pixel's brightest samples (:func:`highlight_ring`) are scored by their cost
    and the local fit runs from the best. The cost alone does not find the true one among them:
    a point σ/2 from it still costs more than the wrong minimum.
    """
    if not images.shape[1]:
        return []
    kernel_inputs = pixel_lm.as_kernel_inputs(images, valid, lights)
    halves = unit(half_vector(lights))
    brightness = np.where(valid, images.mean(axis=2), -np.inf)
    order = np.argsort(-brightness, axis=0)[:HIGHLIGHT_LIGHTS]          # (rank, P)
    out = []
    for light_at in order:
        for i in range(len(lights)):
            for s in np.unique(sigma[light_at == i]):
                at = np.flatnonzero((light_at == i) & (sigma == s))
                ring = highlight_ring(halves[i], float(s))
                best = best_normals(kernel_inputs[0][:, at], kernel_inputs[1][:, at], *kernel_inputs[2:], ring,
                                    sigma[at], k[at], min(HIGHLIGHT_FITS, len(ring)))
                out += [(at, ring[best[:, m]]) for m in range(best.shape[1])]
    return out


def fit_pixels(images, lights, valid, normal, sigma, k, max_iterations=30, tolerance_deg=1e-3):
    """Levenberg–Marquardt per pixel of the gradients (p, q) from the start ``normal``
    (:func:`glossscan_core.gloss.pixel_lm.fit_pixels_kernel`: compiled, exact Jacobians), the
    albedo eliminated unbounded.

    Each pixel stops once a step moves its normal less than ``tolerance_deg`` or its damping runs
    away. ``iterations``: the most any pixel took; ``change_deg``: per step, the mean change of the
    normal over all pixels (°).
    """
    images, valid, lights, halves = pixel_lm.as_kernel_inputs(images, valid, lights)
    p, q = (np.array(g, np.float64) for g in gradients_from_normals(normal, min_nz=0.2))
    n_pixels, channels = images.shape[1], images.shape[2]
    albedo = np.zeros((n_pixels, channels), np.float32)
    cost_start, cost = np.zeros(n_pixels), np.zeros(n_pixels)
    iterations = np.zeros(n_pixels, np.int32)
    moved = np.zeros((n_pixels, max_iterations))
    pixel_lm.fit_pixels_kernel(images, valid, lights, halves, p, q, np.asarray(sigma, np.float64),
                               np.asarray(k, np.float64), max_iterations, tolerance_deg,
                               albedo, cost_start, cost, iterations, moved)
    steps = int(iterations.max()) if n_pixels else 0
    samples = max(int(valid.sum()) * channels, 1)
    return Refinement(normals_from_gradients(p, q), albedo, steps,
                      (moved[:, :steps].sum(axis=0) / max(n_pixels, 1)).tolist(),
                      float(cost_start.sum() / samples), float(cost.sum() / samples), cost)


# --------------------------------------------------------------------------- lights in one plane
# On the two-lamp scanner (paper §4.1, Figure 1 b) the lamps, the reflector and the viewer lie in the
# y–z plane, so every pass — Lambert term and lobe — sees the normal only through its in-plane part
# u = Eᵀn (E: (3, 2) in-plane basis, :func:`glossscan_core.normals.two_lamp.lamp_plane`); |n·m| = √(1 − |u|²) follows from
# the unit length, its sign from the two-lamp solution. The per-pixel albedo cannot be eliminated
# here as above: ρ|u| is all the Lambert terms see, so ρ is held per region (§3.1) and u is fitted.

def in_plane_residual(u, images, lights_in, half_in, z_in, valid, albedo, sigma, k, lobe_weight=None):
    """Residual (P, N·C), model − data, of the full model (§3.3, eq. 1) for lights in one plane.

    u: (P, 2) in-plane part of the unit normal; images (N, P, C); lights_in, half_in: (N, 2) the
    in-plane parts of the lights and their half vectors; z_in (2,) of the viewer; valid (N, P);
    albedo (P, C) or (C,); sigma, k: (P,) or scalars. The lobe is :func:`glossscan_core.reflectance.lobe_from_cos`
    with cos α = u·h', cos θ = u·z', zero where u·s' ≤ 0.
    ``lobe_weight``: (N,) factor on each pass's lobe (None: 1; 0 takes a pass as diffuse, §4.1).
    """
    dots = u @ np.asarray(lights_in, u.dtype).T                                  # (P, N)
    shading = np.maximum(dots, 0.0)
    cos_a, cos_t = u @ np.asarray(half_in, u.dtype).T, (u @ np.asarray(z_in, u.dtype))[:, None]
    lobe = np.where(dots > 0, lobe_from_cos(cos_a, cos_t, np.asarray(sigma, u.dtype)[..., None],
                                            np.asarray(k, u.dtype)[..., None]), 0.0)   # (P, N)
    if lobe_weight is not None:
        lobe = lobe * np.asarray(lobe_weight, u.dtype)
    model = shading[..., None] * np.asarray(albedo, u.dtype)[..., None, :] + lobe[..., None]
    r = (model - np.transpose(images, (1, 0, 2))) * np.transpose(valid, (1, 0))[..., None]
    return r.reshape(r.shape[0], -1)


def _project_in_plane(u, max_norm=1.0):
    """u with |u| ≤ ``max_norm`` (a unit normal's in-plane part); unchanged for None."""
    if max_norm is None:
        return u
    norm = np.linalg.norm(u, axis=-1, keepdims=True)
    return np.where(norm > max_norm, u * (max_norm / np.maximum(norm, 1e-12)), u)


def refine_in_plane(images, lights_in, half_in, z_in, valid, u, albedo, sigma, k, max_iterations=20,
                    tolerance=1e-5, step=1e-5, lobe_weight=None):
    """In-plane normal parts u (P, 2) of P pixels under the full model, albedo and gloss held.

    Levenberg–Marquardt per pixel (vectorised, forward differences) on :func:`in_plane_residual`
    over every pass and channel, |u| ≤ 1 kept by projection. A pixel stops once a step moves u
    by less than ``tolerance`` or its damping runs away. ``lobe_weight``: (N,) or (P, N), as in
    :func:`in_plane_residual`. Returns (u, cost per pixel).
    """
    u = _project_in_plane(np.asarray(u, np.float64))
    images = np.asarray(images, np.float64)
    albedo = np.asarray(albedo, np.float64)
    per_pixel_albedo = albedo.ndim == 2
    sigma = np.broadcast_to(np.asarray(sigma, np.float64), u.shape[:1])
    k = np.broadcast_to(np.asarray(k, np.float64), u.shape[:1])
    weight = None if lobe_weight is None else np.broadcast_to(np.asarray(lobe_weight, np.float64),
                                                              (u.shape[0], np.asarray(lights_in).shape[0]))

    def res(uu, idx):
        return in_plane_residual(uu, images[:, idx], lights_in, half_in, z_in, valid[:, idx],
                                 albedo[idx] if per_pixel_albedo else albedo, sigma[idx], k[idx],
                                 None if weight is None else weight[idx])

    everyone = np.arange(u.shape[0])
    r = res(u, everyone)
    cost = np.einsum("pj,pj->p", r, r)
    lam = np.full(u.shape[0], 1e-3)
    active = everyone
    for _ in range(max_iterations):
        if not active.size:
            break
        a = active
        ra = r[a]
        du = np.stack(damped_step_2x2((res(u[a] + [step, 0.0], a) - ra) / step,
                                      (res(u[a] + [0.0, step], a) - ra) / step, ra, lam[a]), -1)
        u_new = _project_in_plane(u[a] + du)
        r_new = res(u_new, a)
        cost_new = np.einsum("pj,pj->p", r_new, r_new)
        better = cost_new < cost[a]
        ok = a[better]
        moved = np.linalg.norm(u_new - u[a], axis=-1)
        u[ok], r[ok], cost[ok] = u_new[better], r_new[better], cost_new[better]
        lam[a], done = update_damping(lam[a], better, moved, tolerance)
        active = a[~done]
    return u, cost


def fit_in_plane_model(images, lights_in, half_in, z_in, valid, u, albedo_of, sigma, k, extra=(), max_iterations=40,
                       tolerance=1e-6, step=1e-5, max_norm=None, lobe_weight=None):
    """σ, k of a region and the in-plane normal parts u of its sample pixels, jointly (lights in one plane).

    The coplanar counterpart of :func:`glossscan_core.gloss.fit.fit_region_model`: one Levenberg–Marquardt over
    (log σ, k, u_1, …, u_P) on :func:`in_plane_residual` (every pass, lamps and reflector, every
    channel), the region's albedo tied to σ, k by ``albedo_of(σ, k) → (C,)`` (§3.1: the histogram
    peak less the lobe it holds). Block-arrow normal equations, solved by the Schur complement on
    (σ, k, ``extra``). Alternating σ, k with u (the fixed point of :func:`glossscan_core.normals.lamp_lobes.remove_lamp_lobes`'
    first rounds) stalls in the valley where a broader, weaker lobe trades with the albedo
    (measured: σ 0.20, k 0.22 for a true 0.3, 0.3); the joint step does not. ``extra``: more shared
    parameters passed on to ``albedo_of`` (unbounded; two_lamp: a log scale per channel).
    ``max_norm``: bound on |u| (None: free; a bound biases ρ on noisy flat pixels). ``lobe_weight``:
    as in :func:`in_plane_residual` (the paper's §4.1 model: lamp passes without a lobe).
    Returns (σ, k, u (P, 2), report dict: iterations, cost per sample before and after, extra,
    covariance (G, G) of (log σ, k, extra…)).
    """
    images = np.asarray(images, np.float64)
    u = _project_in_plane(np.asarray(u, np.float64), max_norm)
    extra = [float(e) for e in extra]
    g = np.array([np.log(np.clip(sigma, SIGMA_MIN, SIGMA_MAX)), float(np.clip(k, K_MIN, K_MAX)), *extra])
    lo = np.array([np.log(SIGMA_MIN), K_MIN] + [-np.inf] * len(extra))
    hi = np.array([np.log(SIGMA_MAX), K_MAX] + [np.inf] * len(extra))
    steps = np.eye(g.size) * step
    samples = max(int(np.asarray(valid).sum()) * images.shape[2], 1)

    def res(uu, gg):
        s, kk = float(np.exp(gg[0])), float(gg[1])
        return in_plane_residual(uu, images, lights_in, half_in, z_in, valid, albedo_of(s, kk, *gg[2:]), s, kk,
                                 lobe_weight)

    r = res(u, g)
    cost_start = float((r * r).sum())

    def blocks_at(u_g, r):      # forward-difference Jacobians: A (P, m, 2) in u, B (P, m, G) in g
        u, g = u_g
        A = np.stack([(res(u + [step, 0.0], g) - r) / step, (res(u + [0.0, step], g) - r) / step], -1)
        B = np.stack([(res(u, g + d) - r) / step for d in steps], -1)
        return normal_blocks(A, B, r)

    def trial(u_g, du, dg):     # a step from (u, g)
        u, g = u_g
        stepped = (_project_in_plane(u + du, max_norm), np.clip(g + dg, lo, hi))
        r_try = res(*stepped)
        return stepped, r_try, float((r_try * r_try).sum())

    (u, g), r, cost, iterations = block_arrow_levenberg_marquardt((u, g), r, blocks_at, trial, max_iterations,
                                                                  tolerance)
    # the Gauss–Newton covariance of the shared parameters with the u marginalised, s²·S⁻¹ (S: the
    # undamped Schur complement at the solution, s² the cost per sample). It holds for noise only: on a
    # misspecified sheet (an albedo mottle) it stays small where the data do not pin the parameters
    AtA, AtB, BtB, _, _ = blocks_at((u, g), r)
    AtA = AtA + 1e-12 * np.eye(2)
    schur = BtB - np.einsum("pki,pkl,plj->ij", AtB, np.linalg.inv(AtA), AtB)
    covariance = np.linalg.pinv(schur, rcond=1e-12) * (cost / samples)
    return float(np.exp(g[0])), float(g[1]), u, {"iterations": iterations, "cost_start": cost_start / samples,
                                                 "cost_end": cost / samples, "extra": [float(e) for e in g[2:]],
                                                 "covariance": covariance.tolist()}
