"""Joint refinement of normals and albedo with the specular lobe in the model (issue 3, method 4).

Photometric stereo (paper §4.2) takes the lamp passes as purely diffuse; on glossy, bumpy sheets
the 45° lamp passes carry highlights and bias the normals toward the lamps (measured: σ = 0.15
raised three-light error from 0.02° to 3.55°). Subtracting the predicted lobe and re-solving is a
fixed point that oscillates undamped and converges slowly damped. Here, instead, every pixel whose
predicted lobe is visible in some pass is fitted directly to the full model of
:mod:`glossscan_core.reflectance` (paper §3.3, eq. 1)::

    I_ic = ρ_c·max(0, n·s_i) + k·exp(−α_i²/(2σ²)) / cos θ

over all its passes i and channels c, with σ, k held at the gloss fit's maps. The unknowns are the
normal (two degrees of freedom: the height gradients p, q with n ∝ (−p, −q, 1)) and the albedo ρ_c,
which for a given normal is linear and is eliminated in closed form (variable projection). The
two remaining parameters are found per pixel by Levenberg–Marquardt, vectorised over pixels, with
forward-difference Jacobians. Samples that are clipped are left out.
"""
from dataclasses import dataclass

import numpy as np

from .geometry import angular_error_deg, gradients_from_normals, half_vector, normals_from_gradients, unit
from .reflectance import MIN_COS_THETA, torrance_sparrow

#: a pixel is refined where the predicted lobe in some pass exceeds this (pixel units)
LOBE_THRESHOLD = 2e-3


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


def lobe_visible(normal, lights, sigma, k, threshold=LOBE_THRESHOLD):
    """(…) bool: the predicted lobe k·exp(−α²/2σ²)/cos θ exceeds ``threshold`` in some light of (N, 3)."""
    visible = np.zeros(normal.shape[:-1], bool)
    for s in lights:
        visible |= torrance_sparrow(normal, s, sigma, k) > threshold
    return visible


def _residual(p, q, images, lights, valid, sigma, k):
    """(residual (P, N·C), albedo (P, C), normal (P, 3)) of the full model at gradients p, q (P,)."""
    normal = normals_from_gradients(p, q)
    shading = np.maximum(np.einsum("pi,ni->np", normal, lights.astype(np.float32)), 0.0)  # (N, P), no BLAS threads
    lobe = np.stack([torrance_sparrow(normal, s, sigma, k) for s in lights])   # (N, P)
    y = images - lobe[..., None]                                               # (N, P, C)
    w = valid.astype(np.float32)
    wd = w * shading
    albedo = np.einsum("np,npc->pc", wd, y) / np.maximum((wd * shading).sum(axis=0), 1e-8)[:, None]
    r = w[..., None] * (y - shading[..., None] * albedo[None])
    return np.transpose(r, (1, 0, 2)).reshape(r.shape[1], -1), albedo, normal


def refine_pixels(images, lights, valid, normal, sigma, k, max_iterations=30, tolerance_deg=1e-3, multistart=True):
    """The normal and albedo of P pixels under the full reflection model.

    images: (N, P, C) float32 samples (pixel units) of P pixels under N lights (N, 3, sheet frame);
    valid: (N, P) bool; normal: (P, 3) start (photometric stereo); sigma, k: (P,) the gloss.

    The lobe is symmetric about the half vector h of each light, so the cost has a second
    minimum on the far side of h, where photometric stereo's pull toward the highlight puts
    the start (measured: 34 of 16 055 pixels of a σ = 0.15 bump sheet stayed 12–18° off). With
    ``multistart`` the pixels whose cost stays above twice the median are solved again from two
    more starts — the mirror of the start about h of the light with the largest predicted lobe, and
    the midpoint of the two — and keep the lowest cost. Returns a :class:`Refinement`
    (iterations and changes of the first start).
    """
    lights = np.asarray(lights, np.float64)
    images = np.asarray(images, np.float32)
    sigma = np.asarray(sigma, np.float32)
    k = np.asarray(k, np.float32)
    first = _levenberg_marquardt(images, lights, valid, normal, sigma, k, max_iterations, tolerance_deg)
    normal_out, albedo_out, cost = first.normal, first.albedo, first.pixel_cost
    samples = np.maximum(valid.sum(axis=0), 1)
    per_sample = cost / samples
    redo = np.flatnonzero(per_sample > 2.0 * np.median(per_sample)) if multistart and cost.size else np.zeros(0, int)
    if redo.size:
        n0 = normal[redo]
        lobes = np.stack([torrance_sparrow(n0, s, sigma[redo], k[redo]) for s in lights])
        h = half_vector(lights)[np.argmax(lobes, axis=0)]
        mirror = 2 * np.sum(n0 * h, axis=1, keepdims=True) * h - n0
        mirror[:, 2] = np.maximum(mirror[:, 2], 0.2)
        mirror = unit(mirror)
        for start in (mirror, unit(n0 + mirror)):
            res = _levenberg_marquardt(images[:, redo], lights, valid[:, redo], start, sigma[redo], k[redo],
                                       max_iterations, tolerance_deg)
            take = res.pixel_cost < cost[redo]
            normal_out[redo[take]] = res.normal[take]
            albedo_out[redo[take]] = res.albedo[take]
            cost[redo[take]] = res.pixel_cost[take]
    total = max(int(valid.sum()) * images.shape[2], 1)
    return Refinement(normal_out, albedo_out, first.iterations, first.change_deg, first.cost_start,
                      float(cost.sum() / total), cost)


def _levenberg_marquardt(images, lights, valid, normal, sigma, k, max_iterations=30, tolerance_deg=1e-3, step=1e-4):
    """Levenberg–Marquardt per pixel of the gradients (p, q) from the start ``normal``, vectorised.

    Pixels leave the active set once a step moves them less than ``tolerance_deg`` or their
    damping runs away, so the cost falls with the pixels still moving.
    """
    p, q = (g.astype(np.float64) for g in gradients_from_normals(normal, min_nz=0.2))
    r, albedo, current = _residual(p, q, images, lights, valid, sigma, k)
    cost = np.einsum("pj,pj->p", r, r)
    cost_start = float(cost.sum() / max(valid.sum() * images.shape[2], 1))
    lam = np.full(p.shape, 1e-3)
    active = np.arange(p.size)
    changes = []
    iterations = 0
    for iterations in range(1, max_iterations + 1):
        if not active.size:
            break
        a = active
        args = (images[:, a], lights, valid[:, a], sigma[a], k[a])
        ra = r[a]
        rp, _, _ = _residual(p[a] + step, q[a], *args)
        rq, _, _ = _residual(p[a], q[a] + step, *args)
        jp, jq = (rp - ra) / step, (rq - ra) / step
        a11, a12, a22 = (jp * jp).sum(1), (jp * jq).sum(1), (jq * jq).sum(1)
        b1, b2 = (jp * ra).sum(1), (jq * ra).sum(1)
        d11, d22 = a11 * (1 + lam[a]) + 1e-12, a22 * (1 + lam[a]) + 1e-12
        det = d11 * d22 - a12 * a12
        det = np.where(np.abs(det) > 1e-30, det, 1e-30)
        dp = -(d22 * b1 - a12 * b2) / det
        dq = -(d11 * b2 - a12 * b1) / det
        r_new, albedo_new, n_new = _residual(p[a] + dp, q[a] + dq, *args)
        cost_new = np.einsum("pj,pj->p", r_new, r_new)
        better = cost_new < cost[a]
        moved = np.where(better, angular_error_deg(n_new, current[a]), 0.0)
        changes.append(float(moved.sum() / p.size))
        ok = a[better]
        p[ok], q[ok] = p[ok] + dp[better], q[ok] + dq[better]
        r[ok], albedo[ok], current[ok], cost[ok] = r_new[better], albedo_new[better], n_new[better], cost_new[better]
        lam[a] = np.where(better, lam[a] * 0.3, lam[a] * 10.0)
        done = (better & (moved < tolerance_deg)) | (lam[a] > 1e6)
        active = a[~done]
    return Refinement(current.astype(np.float32), albedo.astype(np.float32), iterations, changes, cost_start,
                      float(cost.sum() / max(valid.sum() * images.shape[2], 1)), cost)


#: σ (rad) and k (pixel units) tried by :func:`search_gloss`; k = 0 is the matte candidate.
SEARCH_SIGMA = (0.08, 0.15, 0.3, 0.6)
SEARCH_K = (0.03, 0.1, 0.3, 0.8)
#: a lobe must lower the cost by this fraction against k = 0, or the region counts as matte
MATTE_GAIN = 0.05
#: a sample pixel's cost counts at most this many times the matte candidate's median pixel cost:
#: misregistered ink and sheet edges must not outvote the bulk (measured on Cycles print
#: rotate-and-rescan: 1 % of the paper's pixels held 36 % of the plain cost and hid a true
#: lobe that halves the median cost, so k came out 0.012 against 0.05)
SEARCH_OUTLIER_FACTOR = 10.0


def _outlier_cap(pixel_cost):
    """SEARCH_OUTLIER_FACTOR × the median pixel cost; ∞ where that median is 0 (noise-free data)."""
    median = float(np.median(pixel_cost))
    return SEARCH_OUTLIER_FACTOR * median if median > 0 else np.inf


def search_gloss(images, lights, valid, normal, candidates=(), max_pixels=600, seed=0):
    """The region σ, k under which the full model explains the samples best: (σ, k, cost per sample).

    Photometric stereo on glossy sheets overestimates the albedo where the lamp passes carry
    highlights, so the reflector pass's specular residual — and the paper's σ, k fit built on it —
    can come out negative or matte (measured: σ 0.2, k 0.3 on overlapping bumps fitted as matte).
    Here each (σ, k) of SEARCH_SIGMA × SEARCH_K, plus k = 0 and ``candidates``, is scored by the
    cost left after refining the normals and albedo of a random subsample of ``max_pixels`` pixels
    (:func:`_levenberg_marquardt`, one start), each pixel's cost capped at SEARCH_OUTLIER_FACTOR
    times the matte candidate's median; the best pair starts :func:`fit_region_model`. A region
    where no lobe lowers the cost by MATTE_GAIN is matte: (0.3, 0.0, cost).
    images (N, P, C), valid (N, P), normal (P, 3) as in :func:`refine_pixels`.
    """
    p = normal.shape[0]
    pick = np.sort(np.random.default_rng(seed).choice(p, min(p, max_pixels), replace=False))
    im, va, no = images[:, pick], valid[:, pick], normal[pick]
    samples = max(int(va.sum()) * images.shape[2], 1)
    pairs = [(0.3, 0.0)] + [(s, kk) for s in SEARCH_SIGMA for kk in SEARCH_K] + [tuple(c) for c in candidates]
    best, matte_cost, cap = None, None, None
    for s, kk in pairs:
        sig = np.full(pick.size, s, np.float32)
        kv = np.full(pick.size, kk, np.float32)
        res = _levenberg_marquardt(im, lights, va, no, sig, kv, max_iterations=8, tolerance_deg=0.01)
        if cap is None:     # the matte candidate comes first and sets the outlier cap
            cap = _outlier_cap(res.pixel_cost)
        cost = float(np.minimum(res.pixel_cost, cap).sum() / samples)
        matte_cost = cost if kk == 0 else matte_cost
        if best is None or cost < best[2]:
            best = (s, kk, cost)
    if best[2] > (1.0 - MATTE_GAIN) * matte_cost:  # a lobe that barely helps is not there
        return 0.3, 0.0, matte_cost
    return best


def fit_gloss(images, lights, valid, normal, sigma, k, max_pixels=3000, seed=0):
    """Region σ, k of the full model with the normals held: (σ, k, cost per sample).

    The albedo of each pixel is eliminated in closed form, as in :func:`refine_pixels`; σ and k are
    found by least squares (``scipy.optimize.least_squares``, σ in log form) on a random subsample
    of ``max_pixels``. Every lamp pass and the reflector pass take part, so a broad lobe that the
    reflector alone cannot tell from the albedo is pinned by how it changes between the lights and
    by its white colour against a coloured albedo (dichromatic model, §3.3).
    """
    from scipy import optimize
    p = normal.shape[0]
    pick = np.sort(np.random.default_rng(seed).choice(p, min(p, max_pixels), replace=False))
    im, va = images[:, pick], valid[:, pick]
    pp, qq = (g.astype(np.float64) for g in gradients_from_normals(normal[pick], min_nz=0.2))
    ones = np.ones(pick.size, np.float32)
    samples = max(int(va.sum()) * images.shape[2], 1)

    def residual(x):
        r, _, _ = _residual(pp, qq, im, lights, va, np.float32(np.exp(x[0])) * ones, np.float32(x[1]) * ones)
        return r.ravel().astype(np.float64)

    fit = optimize.least_squares(residual, [np.log(max(sigma, 1e-3)), max(k, 0.0)],
                                 bounds=([np.log(0.01), 0.0], [np.log(3.0), 10.0]), x_scale=[0.1, 0.05],
                                 diff_step=1e-3)  # float32 residuals: the default step is below their resolution
    return float(np.exp(fit.x[0])), float(fit.x[1]), float(2 * fit.cost / samples)


def _normal_blocks(A, B, r):
    """Gauss–Newton blocks of a block-arrow problem: per-pixel Jacobian A (P, m, 2), shared B (P, m, G),
    residuals r (P, m) → (AᵀA (P, 2, 2), AᵀB (P, 2, G), BᵀB (G, G), Aᵀr (P, 2), Bᵀr (G,))."""
    return (np.einsum("pmi,pmj->pij", A, A), np.einsum("pmi,pmj->pij", A, B), np.einsum("pmi,pmj->ij", B, B),
            np.einsum("pmi,pm->pi", A, r), np.einsum("pmi,pm->i", B, r))


def _schur_step(blocks, lam):
    """Levenberg–Marquardt step (du (P, 2), dg (G,)) of :func:`_normal_blocks`, damping ``lam``
    (Marquardt's diagonal scaling), solved exactly by the Schur complement on the shared parameters."""
    AtA, AtB, BtB, Atr, Btr = blocks
    damped = AtA + lam * (np.eye(2) * (np.einsum("pii->pi", AtA)[:, :, None] + 1e-12))
    det = damped[:, 0, 0] * damped[:, 1, 1] - damped[:, 0, 1] * damped[:, 1, 0]
    det = np.where(np.abs(det) > 1e-30, det, 1e-30)
    inv = np.stack([np.stack([damped[:, 1, 1], -damped[:, 0, 1]], -1),
                    np.stack([-damped[:, 1, 0], damped[:, 0, 0]], -1)], -2) / det[:, None, None]  # (P, 2, 2)
    BtA_inv = np.einsum("pji,pjk->pik", AtB, inv)        # Bᵀ A (AᵀA + λ)⁻¹
    S = BtB + lam * np.diag(np.diag(BtB) + 1e-12) - np.einsum("pik,pkj->ij", BtA_inv, AtB)
    rhs = Btr - np.einsum("pik,pk->i", BtA_inv, Atr)
    try:
        dg = -np.linalg.solve(S, rhs)
    except np.linalg.LinAlgError:   # a singular complement: the least-norm step
        dg = -np.linalg.pinv(S) @ rhs
    du = -np.einsum("pij,pj->pi", inv, Atr + np.einsum("pij,j->pi", AtB, dg))
    return du, dg


def _accepted_step(blocks, lam, cost, trial):
    """Levenberg–Marquardt's inner loop: :func:`_schur_step` with the damping raised tenfold until
    ``trial(du, dg) → (parameters, residual, cost)`` lowers ``cost`` (or λ passes 1e8).
    Returns (parameters, residual, cost, λ); the cost is ≥ ``cost`` when no step helped."""
    while True:
        params, r_new, cost_new = trial(*_schur_step(blocks, lam))
        if cost_new < cost or lam > 1e8:
            return params, r_new, cost_new, lam
        lam *= 10.0


def fit_region_model(images, lights, valid, normal, sigma, k, max_iterations=40, tolerance=1e-5):
    """σ, k of a region and the normals of its sample pixels under the full model, jointly.

    One Levenberg–Marquardt over x = (log σ, k, p_1, q_1, …, p_P, q_P), the albedo of each pixel
    eliminated in closed form. The normal equations are block-arrow shaped (a 2 × 2 block per pixel,
    coupled only through σ, k), so each step is solved exactly by the Schur complement on (σ, k).
    σ, k and the normals are coupled (a lower k with normals tilted toward the highlight explains
    much the same data): alternating them descends a narrow valley slowly (measured: 35–60 rounds,
    and from photometric-stereo normals the first σ, k step can fall into the lobe-free k = 0);
    together they converge in a few iterations. The normals start refined under (σ, k). Stops when
    the relative cost decrease falls below ``tolerance``.

    Pixels the model cannot explain (a misregistered edge, a cast shadow) would steer σ, k: a pixel
    whose cost under the start exceeds SEARCH_OUTLIER_FACTOR × the median is left out, and since a
    poor start misjudges that, the fit is run once more from its result with the outliers chosen
    again (measured on Cycles gold rotate-and-rescan, gonio σ 0.238, k 0.452: one round gave 0.213,
    0.420 at 2.6 × the trimmed cost of a fit started from the truth, which ends at 0.244, 0.495;
    two rounds end there too).
    Returns (σ, k, history: [start, result]; the result holds "iterations" (both rounds),
    "inliers" and "per_iteration", the σ, k, mean normal change (°) and relative cost decrease of
    every accepted step).
    """
    P = normal.shape[0]
    ones = np.ones(P, np.float32)
    history, trace, iterations = [], [], 0
    for _ in range(2):
        start = _levenberg_marquardt(images, lights, valid, normal, sigma * ones, k * ones, 20, 0.005)
        if not history:
            history.append({"sigma": round(float(sigma), 5), "k": round(float(k), 5),
                            "mean_change_deg": round(float(angular_error_deg(start.normal, normal).mean()), 4)})
        inlier = start.pixel_cost <= _outlier_cap(start.pixel_cost)
        sigma, k, p, q, steps = _fit_region_once(images[:, inlier], lights, valid[:, inlier], start.normal[inlier],
                                                 sigma, k, max_iterations - iterations, tolerance)
        iterations += len(steps)
        trace += steps
        if iterations >= max_iterations:
            break
    moved = angular_error_deg(normals_from_gradients(p, q), start.normal[inlier])
    history.append({"sigma": round(sigma, 5), "k": round(k, 5), "mean_change_deg": round(float(moved.mean()), 4),
                    "iterations": iterations, "inliers": int(inlier.sum()), "per_iteration": trace})
    return sigma, k, history


def _fit_region_once(images, lights, valid, normal, sigma, k, max_iterations, tolerance):
    """One Levenberg–Marquardt of :func:`fit_region_model` from (σ, k) and the normals (P, 3):
    (σ, k, p, q, accepted steps)."""
    ones = np.ones(normal.shape[0], np.float32)
    p, q = (g.astype(np.float64) for g in gradients_from_normals(normal, min_nz=0.2))
    g = np.array([np.log(max(sigma, 0.011)), max(k, 1e-4)])

    def res(p, q, g):
        return _residual(p, q, images, lights, valid, np.float32(np.exp(g[0])) * ones, np.float32(g[1]) * ones)[0]

    def trial(du, dg):          # a step from the current p, q, g
        pq_g = (p + du[:, 0], q + du[:, 1], np.clip(g + dg, [np.log(0.01), 0.0], [np.log(3.0), 10.0]))
        r_try = res(*pq_g)
        return pq_g, r_try, float((r_try * r_try).sum())

    r = res(p, q, g)
    cost = float((r * r).sum())
    lam = 1e-3
    h = 1e-4
    trace = []
    for _ in range(max_iterations):
        a1 = (res(p + h, q, g) - r) / h                          # (P, m) ∂r/∂p
        a2 = (res(p, q + h, g) - r) / h
        b1 = (res(p, q, g + [h, 0]) - r) / h                     # ∂r/∂log σ
        b2 = (res(p, q, g + [0, h]) - r) / h                     # ∂r/∂k
        blocks = _normal_blocks(np.stack([a1, a2], -1), np.stack([b1, b2], -1), r)
        (p_new, q_new, g_new), r_new, cost_new, lam = _accepted_step(blocks, lam, cost, trial)
        if cost_new >= cost:
            break
        decrease = (cost - cost_new) / max(cost, 1e-30)
        trace.append({"sigma": round(float(np.exp(g_new[0])), 5), "k": round(float(g_new[1]), 5),
                      "mean_change_deg": round(float(angular_error_deg(normals_from_gradients(p_new, q_new),
                                                                       normals_from_gradients(p, q)).mean()), 4),
                      "cost_decrease": round(decrease, 6)})
        p, q, g, r, cost = p_new, q_new, g_new, r_new, cost_new
        lam = max(lam * 0.3, 1e-9)
        if decrease < tolerance:
            break
    return float(np.exp(g[0])), float(g[1]), p, q, trace


# --------------------------------------------------------------------------- lights in one plane
# On the two-lamp scanner (paper §4.1, Figure 1 b) the lamps, the reflector and the viewer lie in the
# y–z plane, so every pass — Lambert term and lobe — sees the normal only through its in-plane part
# u = Eᵀn (E: (3, 2) in-plane basis, :func:`two_lamp.lamp_plane`); |n·m| = √(1 − |u|²) follows from
# the unit length, its sign from the two-lamp solution. The per-pixel albedo cannot be eliminated
# here as above: ρ|u| is all the Lambert terms see, so ρ is held per region (§3.1) and u is fitted.

def in_plane_residual(u, images, lights_in, half_in, z_in, valid, albedo, sigma, k, lobe_weight=None):
    """Residual (P, N·C), model − data, of the full model (§3.3, eq. 1) for lights in one plane.

    u: (P, 2) in-plane part of the unit normal; images (N, P, C); lights_in, half_in: (N, 2) the
    in-plane parts of the lights and their half vectors; z_in (2,) of the viewer; valid (N, P);
    albedo (P, C) or (C,); sigma, k: (P,) or scalars. The lobe k·exp(−α²/2σ²)/cos θ with
    cos α = u·h', cos θ = max(u·z', MIN_COS_THETA), zero where u·s' ≤ 0, as :func:`reflectance.torrance_sparrow`.
    ``lobe_weight``: (N,) factor on each pass's lobe (None: 1; 0 takes a pass as diffuse, §4.1).
    """
    dots = u @ np.asarray(lights_in, u.dtype).T                                  # (P, N)
    shading = np.maximum(dots, 0.0)
    cos_a = np.clip(u @ np.asarray(half_in, u.dtype).T, -1.0, 1.0)
    cos_t = np.maximum(u @ np.asarray(z_in, u.dtype), MIN_COS_THETA)
    sigma = np.maximum(np.asarray(sigma, u.dtype), 1e-6)
    lobe = np.where(dots > 0, np.asarray(k, u.dtype)[..., None] * np.exp(-np.arccos(cos_a) ** 2
                                                                        / (2.0 * sigma[..., None] ** 2))
                    / cos_t[:, None], 0.0)                                       # (P, N)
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
        j0 = (res(u[a] + [step, 0.0], a) - ra) / step
        j1 = (res(u[a] + [0.0, step], a) - ra) / step
        a11, a12, a22 = (j0 * j0).sum(1), (j0 * j1).sum(1), (j1 * j1).sum(1)
        b1, b2 = (j0 * ra).sum(1), (j1 * ra).sum(1)
        d11, d22 = a11 * (1 + lam[a]) + 1e-12, a22 * (1 + lam[a]) + 1e-12
        det = d11 * d22 - a12 * a12
        det = np.where(np.abs(det) > 1e-30, det, 1e-30)
        du = np.stack([-(d22 * b1 - a12 * b2) / det, -(d11 * b2 - a12 * b1) / det], -1)
        u_new = _project_in_plane(u[a] + du)
        r_new = res(u_new, a)
        cost_new = np.einsum("pj,pj->p", r_new, r_new)
        better = cost_new < cost[a]
        ok = a[better]
        moved = np.linalg.norm(u_new - u[a], axis=-1)
        u[ok], r[ok], cost[ok] = u_new[better], r_new[better], cost_new[better]
        lam[a] = np.where(better, lam[a] * 0.3, lam[a] * 10.0)
        done = (better & (moved < tolerance)) | (lam[a] > 1e6)
        active = a[~done]
    return u, cost


def fit_in_plane_model(images, lights_in, half_in, z_in, valid, u, albedo_of, sigma, k, extra=(), max_iterations=40,
                       tolerance=1e-6, step=1e-5, max_norm=None, lobe_weight=None):
    """σ, k of a region and the in-plane normal parts u of its sample pixels, jointly (lights in one plane).

    The coplanar counterpart of :func:`fit_region_model`: one Levenberg–Marquardt over
    (log σ, k, u_1, …, u_P) on :func:`in_plane_residual` (every pass, lamps and reflector, every
    channel), the region's albedo tied to σ, k by ``albedo_of(σ, k) → (C,)`` (§3.1: the histogram
    peak less the lobe it holds). Block-arrow normal equations, solved by the Schur complement on
    (σ, k, ``extra``). Alternating σ, k with u (the fixed point of :func:`two_lamp.remove_lamp_lobes`'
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
    g = np.array([np.log(np.clip(sigma, 0.011, 2.9)), float(np.clip(k, 1e-4, 9.9)), *extra])
    lo = np.array([np.log(0.01), 0.0] + [-np.inf] * len(extra))
    hi = np.array([np.log(3.0), 10.0] + [np.inf] * len(extra))
    steps = np.eye(g.size) * step
    samples = max(int(np.asarray(valid).sum()) * images.shape[2], 1)

    def res(uu, gg):
        s, kk = float(np.exp(gg[0])), float(gg[1])
        return in_plane_residual(uu, images, lights_in, half_in, z_in, valid, albedo_of(s, kk, *gg[2:]), s, kk,
                                 lobe_weight)

    r = res(u, g)
    cost = float((r * r).sum())
    cost_start = cost
    lam, iterations = 1e-3, 0
    def blocks_at(u, g, r):      # forward-difference Jacobians: A (P, m, 2) in u, B (P, m, G) in g
        A = np.stack([(res(u + [step, 0.0], g) - r) / step, (res(u + [0.0, step], g) - r) / step], -1)
        B = np.stack([(res(u, g + d) - r) / step for d in steps], -1)
        return _normal_blocks(A, B, r)

    def trial(du, dg):          # a step from the current u, g
        u_g = (_project_in_plane(u + du, max_norm), np.clip(g + dg, lo, hi))
        r_try = res(*u_g)
        return u_g, r_try, float((r_try * r_try).sum())

    for iterations in range(1, max_iterations + 1):
        (u_new, g_new), r_new, cost_new, lam = _accepted_step(blocks_at(u, g, r), lam, cost, trial)
        if cost_new >= cost:
            break
        decrease = (cost - cost_new) / max(cost, 1e-30)
        u, g, r, cost = u_new, g_new, r_new, cost_new
        lam = max(lam * 0.3, 1e-9)
        if decrease < tolerance:
            break
    # the Gauss–Newton covariance of the shared parameters with the u marginalised, s²·S⁻¹ (S: the
    # undamped Schur complement at the solution, s² the cost per sample). It holds for noise only: on a
    # misspecified sheet (an albedo mottle) it stays small where the data do not pin the parameters
    AtA, AtB, BtB, _, _ = blocks_at(u, g, r)
    AtA = AtA + 1e-12 * np.eye(2)
    schur = BtB - np.einsum("pki,pkl,plj->ij", AtB, np.linalg.inv(AtA), AtB)
    covariance = np.linalg.pinv(schur, rcond=1e-12) * (cost / samples)
    return float(np.exp(g[0])), float(g[1]), u, {"iterations": iterations, "cost_start": cost_start / samples,
                                                 "cost_end": cost / samples, "extra": [float(e) for e in g[2:]],
                                                 "covariance": covariance.tolist()}
