"""Compiled per-pixel Levenberg–Marquardt of the full model (numba), for :mod:`glossscan_core.gloss.refine`.

Each pixel's samples I_ic over lights i and channels c are fitted by (paper §3.3, eq. 1)::

    I_ic = ρ_c·max(0, n·s_i) + k·exp(−α_i²/(2σ²)) / max(cos θ, MIN_COS_THETA)      (lobe where n·s_i > 0)

with the normal n ∝ (−p, −q, 1) and the albedo ρ_c eliminated in closed form (variable projection):
ρ_c = Σ_i w_i s_i y_ic / Σ_i w_i s_i², y_ic = I_ic − lobe_i, s_i = max(0, n·s_i), w_i ∈ {0, 1} the
sample's validity. The residual r_ic = w_i (y_ic − s_i ρ_c) and its exact Jacobian in (p, q) —
through n, the Lambert terms, the lobes and ρ_c — are evaluated together in one pass over a pixel's
samples, and only the 2 × 2 normal equations are kept. Pixels are independent: the loop over them
runs without the GIL (``nogil``), so the row bands of :mod:`glossscan_core.parallel` use every core.
Samples are float32; each pixel's arithmetic is float64. Compiled by :func:`glossscan_core.compiled.kernel`.
"""
import math

import numpy as np

from ..compiled import kernel
from ..geometry import half_vector
from ..reflectance import MIN_COS_THETA, SIGMA_MIN

#: the albedo's normalising Σ w s² is held at least this (a pixel no lamp lights: ρ = 0)
MIN_SHADING_ENERGY = 1e-8
#: LLVM may fuse multiply–adds, reassociate sums and use fast reciprocals and library calls (1.3× measured);
#: not 'nnan'/'ninf': invalid samples may hold NaN and are skipped by comparisons that must stay exact
FASTMATH = {"contract", "reassoc", "arcp", "nsz", "afn"}
#: damping of the first step, and its factors after an accepted (× 0.3) or rejected (× 10) step
LAMBDA_START = 1e-3
#: a pixel whose damping passes this has stopped moving: it is done
LAMBDA_MAX = 1e6
#: beyond this many σ from the half vector the lobe is taken as 0 (exp(−32) ≈ 1e-14 of k: far below
#: one 16-bit code), which spares its arccos and exp on samples far from the lobe
LOBE_CUT_SIGMAS = 8.0


@kernel(fastmath=FASTMATH, inline="always")
def _evaluate(p, q, images, valid, j, lights, halves, sigma, k, albedo, scratch, normal_eq):
    """Cost Σ r² of pixel j at gradients (p, q); fills ``albedo`` (C,) and, if ``normal_eq`` has 5
    entries, (JₚᵀJₚ, JₚᵀJ_q, J_qᵀJ_q, Jₚᵀr, J_qᵀr). ``scratch``: (N, 7) work space."""
    n_lights, _, channels = images.shape
    inv = 1.0 / math.sqrt(1.0 + p * p + q * q)
    nx, ny, nz = -p * inv, -q * inv, inv
    # ∂n/∂p = (n n_x − e_x)/|g|, ∂n/∂q = (n n_y − e_y)/|g| for n = g/|g|, g = (−p, −q, 1): so for any
    # fixed v, ∂(n·v)/∂p = (n·v n_x − v_x)/|g| and ∂(n·v)/∂q = (n·v n_y − v_y)/|g|
    sigma = max(sigma, SIGMA_MIN)
    s2 = sigma * sigma
    cos_cut = math.cos(min(LOBE_CUT_SIGMAS * sigma, math.pi))
    energy = 0.0
    d_energy_p = 0.0
    d_energy_q = 0.0
    for i in range(n_lights):
        w = 1.0 if valid[i, j] else 0.0
        lx, ly, lz = lights[i, 0], lights[i, 1], lights[i, 2]
        shade = nx * lx + ny * ly + nz * lz
        s = sp = sq = lobe = lp = lq = 0.0
        if shade > 0.0 and w > 0.0:
            s = shade
            sp = inv * (shade * nx - lx)
            sq = inv * (shade * ny - ly)
            hx, hy, hz = halves[i, 0], halves[i, 1], halves[i, 2]
            cos_a = min(max(nx * hx + ny * hy + nz * hz, -1.0), 1.0)
            if cos_a > cos_cut:
                alpha = math.acos(cos_a)
                lobe = k * math.exp(-alpha * alpha / (2.0 * s2)) / max(nz, MIN_COS_THETA)
                sin_a = math.sqrt(max(1.0 - cos_a * cos_a, 0.0))
                d_cos_a = lobe * (alpha / sin_a if sin_a > 1e-6 else 1.0) / s2
                d_cos_t = -lobe / nz if nz > MIN_COS_THETA else 0.0
                lp = inv * (d_cos_a * (cos_a * nx - hx) + d_cos_t * nz * nx)
                lq = inv * (d_cos_a * (cos_a * ny - hy) + d_cos_t * nz * ny)
            energy += s * s
            d_energy_p += 2.0 * s * sp
            d_energy_q += 2.0 * s * sq
        scratch[i, 0] = w
        scratch[i, 1] = s
        scratch[i, 2] = sp
        scratch[i, 3] = sq
        scratch[i, 4] = lobe
        scratch[i, 5] = lp
        scratch[i, 6] = lq
    if energy < MIN_SHADING_ENERGY:
        energy = MIN_SHADING_ENERGY
        d_energy_p = d_energy_q = 0.0
    jac = normal_eq.shape[0] == 5
    cost = a11 = a12 = a22 = b1 = b2 = 0.0      # scalars: accumulating in normal_eq would go through memory
    for c in range(channels):
        num = num_p = num_q = 0.0
        for i in range(n_lights):
            if scratch[i, 0] > 0.0:
                y = images[i, j, c] - scratch[i, 4]
                num += scratch[i, 1] * y
                num_p += scratch[i, 2] * y - scratch[i, 1] * scratch[i, 5]
                num_q += scratch[i, 3] * y - scratch[i, 1] * scratch[i, 6]
        rho = num / energy
        rho_p = (num_p - rho * d_energy_p) / energy
        rho_q = (num_q - rho * d_energy_q) / energy
        albedo[c] = rho
        for i in range(n_lights):
            if scratch[i, 0] > 0.0:
                s = scratch[i, 1]
                r = images[i, j, c] - scratch[i, 4] - s * rho
                cost += r * r
                if jac:
                    jp = -scratch[i, 5] - scratch[i, 2] * rho - s * rho_p
                    jq = -scratch[i, 6] - scratch[i, 3] * rho - s * rho_q
                    a11 += jp * jp
                    a12 += jp * jq
                    a22 += jq * jq
                    b1 += jp * r
                    b2 += jq * r
    if jac:
        normal_eq[0], normal_eq[1], normal_eq[2], normal_eq[3], normal_eq[4] = a11, a12, a22, b1, b2
    return cost


@kernel(fastmath=FASTMATH)
def _angle_deg(p0, q0, p1, q1):
    """Angle (°) between the normals of gradients (p0, q0) and (p1, q1), accurate near 0 (atan2)."""
    # the common positive factors 1/|g0|, 1/|g1| leave atan2 unchanged: work on g = (−p, −q, 1)
    cx = -q0 + q1
    cy = -p1 + p0
    cz = p0 * q1 - q0 * p1
    return math.degrees(math.atan2(math.sqrt(cx * cx + cy * cy + cz * cz), p0 * p1 + q0 * q1 + 1.0))


@kernel(fastmath=FASTMATH)
def fit_pixels_kernel(images, valid, lights, halves, p, q, sigma, k, max_iterations, tolerance_deg,
                      albedo, cost_start, cost, iterations, moved):
    """Levenberg–Marquardt of (p, q) per pixel, in place: p, q (P,) float64 start → result.

    images (N, P, C) float32, valid (N, P) bool, lights and halves (N, 3) float64, sigma, k (P,).
    Marquardt's damping (1 + λ)·diag(JᵀJ) from LAMBDA_START, × 0.3 after a step that lowers the cost
    and × 10 after one that does not; a pixel stops once an accepted step moves its normal less than
    ``tolerance_deg`` or λ passes LAMBDA_MAX. Writes albedo (P, C), cost_start and cost (P,),
    iterations (P,) int32 and moved (P, max_iterations): each step's change of the normal (°, 0 if rejected).
    """
    n_lights, n_pixels, channels = images.shape
    scratch = np.empty((n_lights, 7))
    eq = np.empty(5)
    eq_new = np.empty(5)
    rho = np.empty(channels)
    rho_new = np.empty(channels)
    no_jacobian = np.empty(0)
    for j in range(n_pixels):
        pj, qj, sj, kj = p[j], q[j], sigma[j], k[j]
        c = _evaluate(pj, qj, images, valid, j, lights, halves, sj, kj, rho, scratch, eq)
        cost_start[j] = c
        lam = LAMBDA_START
        done_at = 0
        for it in range(max_iterations):
            d11 = eq[0] * (1.0 + lam) + 1e-12
            d22 = eq[2] * (1.0 + lam) + 1e-12
            det = d11 * d22 - eq[1] * eq[1]
            if abs(det) <= 1e-30:
                det = 1e-30
            dp = -(d22 * eq[3] - eq[1] * eq[4]) / det
            dq = -(d11 * eq[4] - eq[1] * eq[3]) / det
            step = _angle_deg(pj, qj, pj + dp, qj + dq)
            last = step < tolerance_deg      # accepted, this step ends the fit: no Jacobian needed there
            c_new = _evaluate(pj + dp, qj + dq, images, valid, j, lights, halves, sj, kj, rho_new, scratch,
                              no_jacobian if last else eq_new)
            done_at = it + 1
            if c_new < c:
                moved[j, it] = step
                pj += dp
                qj += dq
                c = c_new
                for m in range(5):
                    eq[m] = eq_new[m]
                for ch in range(channels):
                    rho[ch] = rho_new[ch]
                lam *= 0.3
                if last:
                    break
            else:
                moved[j, it] = 0.0
                lam *= 10.0
                if lam > LAMBDA_MAX:
                    break
        p[j], q[j], cost[j], iterations[j] = pj, qj, c, done_at
        for ch in range(channels):
            albedo[j, ch] = rho[ch]


@kernel(fastmath=FASTMATH, inline="always")
def _shading_and_lobes(nx, ny, nz, lights, halves, sigma, k, shading, lobes):
    """Fill shading (N,) = max(0, n·s_i) and lobes (N,) = eq. (1)'s lobe at the unit normal n (n_z > 0)."""
    sigma = max(sigma, SIGMA_MIN)
    two_s2 = 2.0 * sigma * sigma
    cos_cut = math.cos(min(LOBE_CUT_SIGMAS * sigma, math.pi))
    for i in range(lights.shape[0]):
        shade = nx * lights[i, 0] + ny * lights[i, 1] + nz * lights[i, 2]
        shading[i] = lobes[i] = 0.0
        if shade > 0.0:
            shading[i] = shade
            cos_a = min(max(nx * halves[i, 0] + ny * halves[i, 1] + nz * halves[i, 2], -1.0), 1.0)
            if cos_a > cos_cut:
                alpha = math.acos(cos_a)
                lobes[i] = k * math.exp(-alpha * alpha / two_s2) / max(nz, MIN_COS_THETA)


@kernel(fastmath=FASTMATH)
def best_of_normals_kernel(images, valid, lights, halves, candidates, sigma, k, best):
    """best (P, M) int32: per pixel, the indices of the M candidate normals (G, 3) under which the
    full model (albedo eliminated) has the least cost, Σ_c (Σ_i w y² − (Σ_i w s y)² / Σ_i w s²),
    lowest first. Candidates need n_z > 0. The shading and lobes of every candidate depend on the
    pixel only through σ, k (a region's, shared by runs of pixels): they are tabulated once per run."""
    n_lights, n_pixels, channels = images.shape
    n_candidates = candidates.shape[0]
    n_best = best.shape[1]
    shading = np.zeros((n_candidates, n_lights))
    lobes = np.zeros((n_candidates, n_lights))
    lowest = np.empty(n_best)
    tabulated_sigma, tabulated_k = np.nan, np.nan
    for j in range(n_pixels):
        if sigma[j] != tabulated_sigma or k[j] != tabulated_k:
            tabulated_sigma, tabulated_k = sigma[j], k[j]
            for g in range(n_candidates):
                _shading_and_lobes(candidates[g, 0], candidates[g, 1], candidates[g, 2], lights, halves,
                                   sigma[j], k[j], shading[g], lobes[g])
        lowest[:] = np.inf
        best[j, :] = 0
        for g in range(n_candidates):
            energy = 0.0
            for i in range(n_lights):
                if valid[i, j]:
                    energy += shading[g, i] * shading[g, i]
            energy = max(energy, MIN_SHADING_ENERGY)
            cost = 0.0
            for c in range(channels):
                yy = sy = 0.0
                for i in range(n_lights):
                    if valid[i, j]:
                        y = images[i, j, c] - lobes[g, i]
                        yy += y * y
                        sy += shading[g, i] * y
                cost += yy - sy * sy / energy
            if cost < lowest[n_best - 1]:      # insert into the sorted list of the M lowest
                m = n_best - 1
                while m > 0 and cost < lowest[m - 1]:
                    lowest[m] = lowest[m - 1]
                    best[j, m] = best[j, m - 1]
                    m -= 1
                lowest[m] = cost
                best[j, m] = g


def as_kernel_inputs(images, valid, lights):
    """(images float32 (N, P, C), valid bool (N, P), lights (N, 3), half vectors (N, 3)) as the kernels take them."""
    lights = np.ascontiguousarray(lights, np.float64)
    return (np.ascontiguousarray(images, np.float32), np.ascontiguousarray(valid, np.bool_), lights,
            np.ascontiguousarray(half_vector(lights), np.float64))
