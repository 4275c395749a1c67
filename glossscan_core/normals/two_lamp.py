"""Photometric stereo with two lamps whose directions span a plane (paper §4.1), known albedo.

On a flat-bed scanner both lamps are parallel to the scan axis (docs/conventions.md): the light vectors
s1, s2 lie in the y–z plane and g = ρn is seen only in that plane. With the albedo ρ known:

1. In-plane part (closed form): g_in = a s1 + b s2 with [x1, x2] = [[1, c], [c, 1]] [a, b],
   c = s1·s2, i.e. g_in = [(x1 − c x2) s1 + (x2 − c x1) s2] / |s1 × s2|² (least squares in the
   plane for N > 2 coplanar lamps; any elevations, symmetric or not).
2. Out-of-plane part from the unit length: n = g_in/ρ ± √(1 − |g_in|²/ρ²) m, m = s1×s2/|s1×s2|
   (m = ±x for scanner lamps, so the ambiguity is the sign of n_x).
3. The multiple-root condition (eq. 1), |s1×s2|² ρ² = |x2 s1 − x1 s2|², holds where the root is
   double (n·m = 0): since x2 s1 − x1 s2 = g × (s1×s2), it says |g_in| = ρ. There the normal is
   unique, eq. (2) (:func:`multiple_root_normal`). A pixel counts as a multiple root where
   1 − |g_in|²/ρ², smoothed over ``root_smoothing_px``, is within ``root_sigmas`` noise σ of 0.
4. Sign of n·m over the whole image (global; :mod:`.signs`): on a smooth sheet n·m changes
   sign only across multiple-root pixels, so the ambiguous pixels fall into connected
   components (4-connected, after an ``opening_px``² opening that cuts bridges of noise) bounded by
   the multiple-root seeds, one sign per component. Each component takes the sign whose gradient
   field (p, q) is the more integrable: the smaller Σ (∂p/∂y − ∂q/∂x)² over the component's
   pixels whose stencil lies in it or on seeds; a component with weak evidence is eroded until
   it falls apart (two merged across a bridge) and its parts decided on their own, or, with no
   waist to cut, decided pixel by pixel from the curl evidence averaged around them. The noise σ
   comes from second differences of the passes, apart from the albedo (:func:`_noise_sigma`).
   Where a reflector pass lies in the lamps' plane,
   its specular peak (n ≈ h, so n·m ≈ 0: :func:`glossscan_core.normals.sfs.specular_peak_weight`) adds
   seeds. ``sign_confidence`` = |E₊ − E₋| / (E₊ + E₋) of the component, 1 at seeds.
5. Refinement (lamps in the y–z plane): q = ∂z/∂y is measured well (a ratio of in-plane
   components), p = ∂z/∂x poorly near n_x = 0 (√ of a noisy difference). Along every column p is
   re-estimated by weighted least squares from the signed p and integrability,
   p[i+1] − p[i] = −½(∂q/∂x[i] + ∂q/∂x[i+1]) (rows run down), with weights from the noise
   model; one tridiagonal solve per column (LAPACK, all columns in one banded system;
   :func:`.signs.refine_columns`). Pixels
   whose refined p clearly (2 σ) disagrees in sign with the signed p flip, and the columns are
   solved again (up to 4 times): this mends a component merged across a bridge of noise.

Glossy sheets: the 45° passes carry the lamps' own lobes. :func:`glossscan_core.normals.lamp_lobes.remove_lamp_lobes` fits σ, k
and the albedo per region jointly with the in-plane normals, over the lamp and reflector passes
under the full model (:func:`glossscan_core.gloss.refine.fit_in_plane_model`: the coplanar form of the
joint refinement), and takes the lobes off before the solve; it needs no sign of n_x, since
with every light, half vector and the viewer in one plane the lobes depend on the in-plane part
of the normal only. Pixels still brighter than ρ allows near a lamp's half vector count as that
lamp's highlight and keep their in-plane normal. On a nearly flat sheet a flat pixel gives two
numbers (lamp: ρ cos 45° + lobe at 22.5°; reflector: ρ cos 5° + lobe at 2.5°) for ρ, σ and k, and
the lobe in the lamp passes cannot be told from ρ; there (in-plane tilt below LAMP_LOBE_MIN_TILT_DEG,
or lamp lobes that do not lower the cost by LAMP_LOBE_MIN_GAIN) the paper's solution is taken:
lamp passes diffuse, ρ their histogram peak (which then holds the lamps' lobe at n = +z).

Nearly flat parts (step 4): w2 errs by more than the image noise where the albedo varies within
its region; where the n_x² to expect (the local ⟨n_y²⟩, by isotropy) is below FLAT_SNR of that
error, and below sin² FLAT_MAX_TILT_DEG, n_x is taken as 0 (a multiple root) instead of
√(1 − |u|²), and p follows from q by integrability (step 5). Such pixels do not count as
inconsistent below. The noise of w2 is scaled with 1/ρ per pixel (dark inks are noisier).

Ill-posed input: if the albedo varies from pixel to pixel and is given as one value per sheet or
region, |g_in| > ρ at many pixels, which no normal explains. More than ``max_inconsistent`` of
such pixels (beyond ``inconsistent_sigmas`` σ, away from the lamps' highlights) raises
:class:`AlbedoVariesError`. reconstruct gives the albedo per colour region (§3.1), so a print of
a few inks is well posed; it refuses (this error) when that does not explain the data either.
"""
from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import binary_dilation, gaussian_filter

from ..errors import AlbedoVariesError, TwoLampError
from ..geometry import gradients_from_normals, half_vector, normals_from_gradients, unit
from .photometric_stereo import COPLANAR_TOLERANCE, grey, light_conditioning
from .signs import curl, refine_columns, resolve_signs

#: two_lamp(): n_x counts as unmeasurable where the n_x² expected (⟨n_y²⟩ over ``flat_px``) is below this
#: fraction of the error of the smoothed w2. Measured, Cycles suite at 256 px, mean normal error
#: (without the rule: emboss 6.69°, bumps 2.93°): 0.1, 5°, 16 px → 0.86°, 2.89°; 0.05, 5°, 8 px → 2.30°, 2.94°;
#: 0.1, 5°, 8 px → 1.43°, 3.00°; 0.1, 5°, 4 px → 1.69°, 3.11°; 0.1, 3°, 8 px → 2.37°, 3.00°
FLAT_SNR = 0.1
#: … and only where that expected n_x is below this tilt (a nearly flat part of the sheet; a bumpy
#: sheet whose albedo varies stays ill-posed: AlbedoVariesError)
FLAT_MAX_TILT_DEG = 5.0
#: scale factors of the albedo given that two_lamp() tries, choosing by integrability (the curl)
ALBEDO_FACTORS = tuple(float(f) for f in np.round(np.arange(0.98, 1.081, 0.01), 3))


@dataclass
class TwoLampResult:
    """Per-pixel output of :func:`two_lamp`; images float32 (H, W, …)."""

    normal: np.ndarray           # (H, W, 3) unit, sheet frame
    albedo: np.ndarray           # (H, W, C) ρ per channel, fitted with the final normal
    sign_confidence: np.ndarray  # (H, W) in [0, 1]
    multiple_root: np.ndarray    # (H, W) bool: eq. (1) holds within noise (or specular seed)
    out_of_plane: np.ndarray     # (H, W) |n·m| from the unit length, before refinement
    unsolved: np.ndarray         # (H, W) bool: a sample invalid or in shadow; normal +z there
    highlight: np.ndarray        # (H, W) bool: a lamp's highlight (|g_in| > ρ near n = h_i); in-plane normal only
    confidence: np.ndarray       # (H, W) in [0, 1]
    report: dict = field(default_factory=dict)


def multiple_root_normal(x1, x2, s1, s2):
    """Eq. (2) of §4.1: the unit normal where the two roots coincide (n·(s1×s2) = 0).

    n = [(x1 − x2 c) s1 + (x2 − x1 c) s2] / (|s1×s2| · |x2 s1 − x1 s2|), c = s1·s2 (the printed
    equation's second "×" is this dot product). x1, x2: (...) grey values; returns (..., 3).
    It is g_in/|g_in| and needs no albedo.
    """
    s1, s2 = np.asarray(s1, float), np.asarray(s2, float)
    c = float(s1 @ s2)
    cross = float(np.linalg.norm(np.cross(s1, s2)))
    x1 = np.asarray(x1, float)[..., None]
    x2 = np.asarray(x2, float)[..., None]
    num = (x1 - x2 * c) * s1 + (x2 - x1 * c) * s2
    den = cross * np.linalg.norm(x2 * s1 - x1 * s2, axis=-1, keepdims=True)
    return np.divide(num, den, out=np.zeros_like(num), where=den > 0)


def multiple_root_residual(x1, x2, s1, s2, rho):
    """Eq. (1) of §4.1 as a residual: (|s1×s2|² ρ² − |x2 s1 − x1 s2|²) / (|s1×s2|² ρ²) = 1 − |g_in|²/ρ²."""
    s1, s2 = np.asarray(s1, float), np.asarray(s2, float)
    cross2 = float(np.sum(np.cross(s1, s2) ** 2))
    v = np.asarray(x2, float)[..., None] * s1 - np.asarray(x1, float)[..., None] * s2
    return 1.0 - np.sum(v * v, axis=-1) / (cross2 * np.asarray(rho, float) ** 2)


def lamp_plane(lights):
    """(E (3, 2) orthonormal in-plane basis, m (3,) unit normal of the lamps' plane, m_x ≥ 0)."""
    lights = np.asarray(lights, dtype=float)
    if lights.ndim != 2 or lights.shape[1] != 3 or len(lights) < 2:
        raise TwoLampError(f"two-lamp photometric stereo needs 2 or more light directions, got {lights.shape}")
    if len(lights) >= 3 and light_conditioning(lights) >= COPLANAR_TOLERANCE:
        raise TwoLampError("the lights are not coplanar: use photometric stereo (method psn) instead")
    sv = np.linalg.svd(lights, compute_uv=False)
    if sv[1] / sv[0] < 0.1:
        raise TwoLampError("the lamp directions are (nearly) parallel; two lamps must light the sheet from "
                           "different sides or elevations")
    _, _, vt = np.linalg.svd(lights)
    m = vt[2] if len(vt) == 3 else np.cross(vt[0], vt[1])
    m = m / np.linalg.norm(m)
    if m[0] < 0 or (m[0] == 0 and m[1] < 0):
        m = -m
    e1 = unit(vt[0])
    e2 = np.cross(m, e1)
    return np.stack([e1, e2], axis=1), m


def _albedo_map(albedo, shape, channels):
    a = np.asarray(albedo, dtype=np.float32)
    if a.ndim == 0:
        a = np.full(shape + (channels,), float(a), np.float32)
    elif a.ndim == 1:
        a = np.broadcast_to(a, shape + (len(a),))
    elif a.ndim == 2:
        a = a[..., None]
    if a.shape[:2] != shape:
        raise TwoLampError(f"the albedo map is {a.shape[:2]} but the images are {shape}")
    return a


def _noise_sigma(x, pinv, rho, mask):
    """σ of w2 = 1 − |n_in|² from the image noise, which is measured apart from the albedo.

    The noise σ_x of each pass is 1.4826·median|x − ½(left + right)| / √1.5 (second differences
    along the rows: smooth shading and smooth albedo cancel); it propagates to w2 as
    2·σ_x·‖pinv‖/ρ (|n_in| ≈ 1).
    """
    second = x[:, :, 1:-1] - 0.5 * (x[:, :, :-2] + x[:, :, 2:])
    m = mask[:, 1:-1] & mask[:, :-2] & mask[:, 2:]
    if m.sum() < 16:
        return 1e-4
    sigma_x = np.array([1.4826 * np.median(np.abs(s[m])) / np.sqrt(1.5) for s in second])
    spread = float(np.sqrt(np.sum((np.linalg.norm(pinv, axis=0) * sigma_x) ** 2)))
    return max(2.0 * spread / float(np.median(rho[mask])), 1e-4)


def _mirrored_spread(w2, mask, min_pixels=50):
    """σ of the error of w2 = 1 − |n_in|² from its negative half (true w2 ≥ 0): median(−w2 | w2 < 0)/0.6745.

    A half-normal's median is 0.6745 σ; pixels with w2 > 0 hold the true n_x² as well and are left
    out. 0 where fewer than ``min_pixels`` pixels are negative.
    """
    neg = -w2[mask & (w2 < 0)]
    return float(np.median(neg) / 0.6745) if neg.size >= min_pixels else 0.0


def _smoothed(values, mask, px):
    """Gaussian mean of ``values`` over ``mask`` (std ``px``; unchanged for px = 0)."""
    if px <= 0:
        return values
    return gaussian_filter(np.where(mask, values, 0.0), px) / np.maximum(gaussian_filter(mask.astype(float), px), 1e-6)


def _albedo_factor_by_curl(g_in, rho, solved, sigma, m, albedo_factors, inconsistent_sigmas, root_sigmas,
                           root_smoothing_px, opening_px):
    """(factor, curl energy per factor): the scale of the given albedo under which two-lamp PS is
    most integrable (§3.1's histogram peak is biased on a sheet-wide bump).

    g_in (H, W, 3) in-plane part of ρn; rho (H, W) the given albedo; the other arguments as in
    :func:`two_lamp`.
    """
    h, w = rho.shape
    # §3.1's histogram peak is ρ where n·m = 0 is common; on a sheet-wide bump it is not, and a
    # low ρ inflates |n·m| everywhere. Integrability tells: q = −g_y/g_z does not depend on ρ,
    # |p| does. Of the factors that leave at most 0.5 % more pixels with |g_in| > ρ than the
    # albedo given, the one whose signed field has the least curl (mean square, the largest
    # 1 % and the region borders left out) scales the albedo given, if it lowers that curl by
    # 20 % or more against the albedo given.
    energies = []
    # region borders of the albedo map (where a label may be off by a pixel) leave the energy
    edge = np.zeros((h, w), bool)
    edge[:, 1:] |= rho[:, 1:] != rho[:, :-1]
    edge[1:, :] |= rho[1:, :] != rho[:-1, :]
    scored = solved & ~binary_dilation(edge, iterations=3)
    n_1 = g_in / rho[..., None]
    base_inconsistent = float(np.mean((1.0 - np.sum(n_1 * n_1, axis=-1))[solved] < -inconsistent_sigmas * sigma))
    for f in albedo_factors:
        n_f = g_in / (f * rho)[..., None]
        w2_f = 1.0 - np.sum(n_f * n_f, axis=-1)
        if np.mean(w2_f[solved] < -inconsistent_sigmas * sigma) > base_inconsistent + 0.005:
            energies.append(np.inf)          # this albedo is too low for the data: |g_in| > ρ
            continue
        seeds_f = solved & (_smoothed(w2_f, solved, root_smoothing_px)
                            <= root_sigmas * sigma / max(2.0 * np.sqrt(np.pi) * root_smoothing_px, 1.0))
        a_f = np.where(seeds_f | ~solved, 0.0, np.sqrt(np.clip(w2_f, 0.0, None)))
        used_f = np.where(seeds_f[..., None] | (w2_f[..., None] < 0), unit(n_f), n_f)
        sign_f, _, _ = resolve_signs(used_f, a_f, m, seeds_f, solved, opening_px)
        p_f, q_f = gradients_from_normals(unit(used_f + (sign_f * a_f)[..., None] * m))
        c2 = (curl(p_f, q_f) ** 2)[scored]
        energies.append(float(np.mean(np.sort(c2)[: max(int(0.99 * c2.size), 1)])) if c2.size else 0.0)
    albedo_factor = float(albedo_factors[int(np.argmin(energies))]) if np.isfinite(energies).any() else 1.0
    if 1.0 in albedo_factors and np.isfinite(energies[albedo_factors.index(1.0)]) and \
            min(energies) > 0.8 * energies[albedo_factors.index(1.0)]:
        albedo_factor = 1.0                  # keep the histogram peak unless the curl drops by 20 %
    report_energies = [round(e, 7) for e in energies]
    return albedo_factor, report_energies


def _lamp_highlights(x, lights, rho, inconsistent):
    """(H, W) bool: inconsistent pixels (|g_in| > ρ) at a lamp's own highlight, with a one-pixel rim.

    x (N, H, W) grey lamp passes under ``lights`` (N, 3); rho (H, W) the albedo.
    """
    h, w = rho.shape
    n = len(lights)
    near_peak = np.zeros((h, w), bool)
    for i in range(n):
        hv = half_vector(lights[i])
        at_peak = x[i] >= (float(hv @ lights[i]) - 0.05) * rho
        for j in range(n):
            if j != i:
                at_peak &= x[j] <= (float(hv @ lights[j]) + 0.25) * rho
        near_peak |= at_peak
    return binary_dilation(inconsistent & near_peak, iterations=1)


def _refine_by_columns(normal, a, sigma_eff, sigma_px, solved, highlight):
    """(normal (H, W, 3) float64, sign flips per round): p refined column by column under the
    measured variances, pixels whose sign clearly disagrees flipped and the columns solved again.

    a (H, W) = |n·m| measured; sigma_eff, sigma_px (H, W) the noise of w2 = (n·m)² per pixel.
    """
    p, q = gradients_from_normals(normal)
    nz = np.maximum(normal[..., 2], 0.05)
    # var(a) from var(w2) = σ²: δa ≈ σ/(2a), at most √σ where the root is (nearly) double
    var_a = np.minimum(sigma_eff / (4.0 * np.maximum(a, 1e-6) ** 2), 1.0) * sigma_eff   # σ: sigma_eff
    var_a = np.maximum(var_a, 0.25 * sigma_eff * sigma_eff)
    var_p = np.where(solved & ~highlight, var_a / nz**2, 1e6)
    var_step = np.maximum(0.25 * (sigma_px[1:] ** 2 + sigma_px[:-1] ** 2), 1e-8)   # 0.5 σ² per link
    p, q = p.astype(np.float64), q.astype(np.float64)
    flips = []
    for _ in range(4):
        p_ref = refine_columns(p, q, var_p, var_step)
        # a pixel whose refined p clearly disagrees in sign with its measured p (a component
        # merged across a noisy bridge) takes the refined sign, and the columns are solved again
        flip = (np.sign(p_ref) != np.sign(p)) & (np.abs(p_ref) > 2.0 * np.sqrt(var_p)) & (np.abs(p) > 0)
        flips.append(int(flip.sum()))
        if not flip.any():
            break
        p = np.where(flip, -p, p)
    return normals_from_gradients(p_ref, q).astype(np.float64), flips


def two_lamp(images, lights, albedo, specular=None, specular_light=None, valid=None, root_sigmas=3.0,
             inconsistent_sigmas=4.0, max_inconsistent=0.05, refine=True, root_smoothing_px=2.0, opening_px=5,
             albedo_factors=ALBEDO_FACTORS, flat_px=16.0, lobe_free=None, sign_prior=None, cut=None):
    """Normals from two (or more coplanar) lamp passes with known albedo (paper §4.1).

    images: (N, H, W, C) float32 lamp passes in docs/conventions.md units; lights: (N, 3) unit vectors,
    coplanar; albedo: ρ as a scalar, (C,), (H, W) or (H, W, C) (e.g. the §3.1 histogram-peak
    albedo per region); specular: optional reflector pass (H, W, C) with ``specular_light``;
    valid: (N, H, W) bool, False for clipped samples; ``lobe_free`` (H, W) bool: where the lamps'
    lobes, removed from ``images`` beforehand, were negligible (None: everywhere) — only there can
    |g_in| > ρ say that the albedo varies, since elsewhere it may be what is left of a lobe the
    model does not fit exactly. ``sign_prior`` (H, W, 3): normals of the same pixels from a solution
    that saw more of the sheet (a band of a large sheet: the sheet stage's), and ``cut`` (H, W) bool
    where the images were cut from that sheet: sign components that touch the cut take the prior's
    sign (:func:`glossscan_core.normals.signs.resolve_signs`). See the module text for
    the method, its sign resolution and the ill-posed case (raises AlbedoVariesError). Global: the whole image
    is needed at once; peak memory ≈ 370 bytes per pixel besides the input (measured with
    tracemalloc at 384² px: float64 work maps for the sign resolution and the banded refinement).
    """
    images = np.asarray(images, dtype=np.float32)
    if images.ndim == 3:
        images = images[..., None]
    n, h, w, ch = images.shape
    lights = np.asarray(lights, dtype=float)
    if len(lights) != n:
        raise TwoLampError(f"{n} images but {len(lights)} light directions")
    basis, m = lamp_plane(lights)
    rho_c = _albedo_map(albedo, (h, w), ch)
    rho = grey(rho_c).astype(np.float64) if rho_c.shape[-1] > 1 else rho_c[..., 0].astype(np.float64)
    if not np.all(np.isfinite(rho)) or rho.min() <= 0:
        raise TwoLampError("the albedo must be positive and finite; estimate it first (albedo.histogram_peak_albedo)")
    x = grey(images).astype(np.float64)                          # (N, H, W)
    ok = np.ones((n, h, w), bool) if valid is None else np.asarray(valid, bool).copy()
    ok &= np.isfinite(x) & (x > 0)                               # a shadowed sample says only n·s ≤ 0
    solved = ok.all(axis=0)
    l_in = lights @ basis                                        # (N, 2)
    coef = np.linalg.pinv(l_in) @ x.reshape(n, -1)               # (2, H·W)
    g_in = (basis @ coef).T.reshape(h, w, 3)
    sigma = _noise_sigma(x, np.linalg.pinv(l_in), rho, solved)
    albedo_factor, report_energies = 1.0, None
    if albedo_factors:
        albedo_factor, report_energies = _albedo_factor_by_curl(
            g_in, rho, solved, sigma, m, albedo_factors, inconsistent_sigmas, root_sigmas, root_smoothing_px,
            opening_px)
        rho = rho * albedo_factor
        rho_c = rho_c * albedo_factor
    n_in = g_in / rho[..., None]
    w2 = 1.0 - np.sum(n_in * n_in, axis=-1)                      # (n·m)², eq. (1) residual
    # the noise of w2 scales with 1/ρ: σ is for the median albedo, sigma_px per pixel (a dark ink
    # of a print is 2–3× noisier than its paper)
    scale_px = float(np.median(rho[solved])) / rho if solved.any() else np.ones_like(rho)
    sigma_px = sigma * scale_px
    inconsistent = solved & (w2 < -inconsistent_sigmas * sigma_px)
    # A lamp's own highlight (n ≈ its half vector h_i) also makes |g_in| > ρ; there lamp i reads at
    # least ρ·(h_i·s_i) − 5 %, and every other lamp j about ρ·(h_i·s_j), at most 25 % more. Such
    # inconsistent pixels (and a one-pixel rim) are highlights, not albedo: they keep the in-plane
    # normal and leave the refinement's data term.
    highlight = _lamp_highlights(x, lights, rho, inconsistent) & solved
    # multiple roots: eq. (1) within noise, judged on w2 smoothed over ``root_smoothing_px`` (a
    # Gaussian of std s divides white noise by 2√π·s), so that gentle slopes still form components
    smooth = _smoothed(w2, solved, root_smoothing_px)
    gain = 2.0 * np.sqrt(np.pi) * root_smoothing_px if root_smoothing_px > 0 else 1.0
    seeds = solved & (smooth <= root_sigmas * sigma_px / max(gain, 1.0))
    # w2 errs by more than the image noise where the albedo varies within its region (a mottle,
    # fibres: |g_in| ∝ ρ) or a lobe is left in the passes. The true w2 = n_x² ≥ 0, so its negative
    # half mirrors that error (sigma_eff, for the refinement's weights). On the smoothed w2 the
    # pixels with n_x ≈ 0 form its lower tail: its centre c and spread s from the 5 and 25 % quantiles
    # (a spatially correlated error is not divided by the gain; an offset of ρ moves c). Where the
    # sheet's slope across the lamps' plane, ⟨n_y²⟩ over ``flat_px`` (by isotropy the n_x² to expect),
    # is below FLAT_SNR·s (and below sin² FLAT_MAX_TILT_DEG: a nearly flat part), n_x cannot be told
    # from that error: if w2 ≤ c + root_sigmas·s there the pixel is taken as a multiple root (n_x = 0;
    # p then follows from q by integrability, step 5)
    usable = solved & ~highlight
    sigma_eff = max(sigma, _mirrored_spread(w2 / scale_px, usable)) * scale_px      # per pixel
    q5, q25 = np.percentile(smooth[usable], [5, 25]) if usable.any() else (0.0, 0.0)
    spread = max(sigma / max(gain, 1.0), float(q25 - q5) / 0.97)
    centre = float(q25) + 0.674 * spread
    expected = _smoothed(n_in[..., 1] ** 2, solved, flat_px)
    expected_limit = min(FLAT_SNR * spread, np.sin(np.radians(FLAT_MAX_TILT_DEG)) ** 2)
    flat = usable & (expected <= expected_limit) & (smooth <= centre + root_sigmas * spread)
    seeds |= flat
    judged = solved if lobe_free is None else solved & lobe_free
    frac = float((inconsistent & ~highlight & ~flat & judged).sum()) / max(int(judged.sum()), 1)
    report = {"noise_sigma_w2": sigma, "inconsistent_fraction": round(frac, 5), "albedo_factor": albedo_factor,
              "albedo_judged_pixels": int(judged.sum()),
              "albedo_curl": report_energies if albedo_factors else None,
              "highlight_pixels": int(highlight.sum()), "lamp_plane_normal": m.round(6).tolist(),
              "noise_scale_range": [round(float(scale_px.min()), 4), round(float(scale_px.max()), 4)],
              "w2_error_sigma": round(float(np.median(sigma_eff[solved])) if solved.any() else sigma, 6),
              "w2_flat_centre": round(centre, 6), "w2_flat_spread": round(spread, 6), "flat_seeds": int(flat.sum())}
    # a varying albedo matters where n_x could be measured: pixels taken as flat above do not count
    if frac > max_inconsistent:
        raise AlbedoVariesError(
            f"{100 * frac:.1f} % of the pixels{'' if lobe_free is None else ' free of lamp lobes'} are brighter than the albedo given allows (|g_in| > ρ; "
            f"eq. 1 violated beyond {inconsistent_sigmas:g} σ, away from the lamps' highlights; at most "
            f"{100 * max_inconsistent:g} % may be): the albedo varies from pixel to pixel, and two lamps in one plane cannot separate it from "
            "the normal's out-of-plane component. Give a per-region or per-pixel albedo, or scan the sheet "
            "rotated by 90° as well (rotate-and-rescan) or with a third light off the lamps' plane (method psn)")
    if specular is not None and specular_light is not None:
        s_r = np.asarray(specular_light, float)
        if abs(float(s_r @ m)) < 0.02:                           # reflector in the lamps' plane
            from .sfs import specular_peak_weight
            diffuse = rho * np.maximum(np.einsum("hwk,k->hw", n_in, s_r), 0.0)
            spec = grey(np.asarray(specular, np.float32)).astype(np.float64) - diffuse
            peaks = (specular_peak_weight(np.where(solved, spec, 0.0)) > 0) & solved & ~inconsistent
            report["specular_seeds"] = int((peaks & ~seeds).sum())
            seeds |= peaks
        else:
            report["specular_seeds"] = 0
            report["specular_note"] = "reflector not in the lamps' plane: its peak does not mark n·m = 0; unused"
    a = np.where(seeds | ~solved | highlight, 0.0, np.sqrt(np.clip(w2, 0.0, None)))
    n_in_used = np.where((seeds | highlight)[..., None] | (w2[..., None] < 0), unit(n_in), n_in)
    prior_m = None if sign_prior is None else np.einsum("hwk,k->hw", np.asarray(sign_prior, np.float64), m)
    sign, sign_conf, sign_report = resolve_signs(n_in_used, a, m, seeds, solved, opening_px, prior=prior_m, cut=cut)
    del prior_m
    report.update(sign_report)
    normal = unit(n_in_used + (sign * a)[..., None] * m)
    refined = refine and abs(m[0]) > 0.98
    if refined:
        normal, report["sign_flips"] = _refine_by_columns(normal, a, sigma_eff, sigma_px, solved, highlight)
    report["refined"] = bool(refined)
    normal = np.where(solved[..., None], normal, np.array([0.0, 0.0, 1.0]))
    shading = np.maximum(np.einsum("hwk,nk->nhw", normal, lights), 0.0) * ok
    num = np.einsum("nhw,nhwc->hwc", shading, images)
    den = np.einsum("nhw,nhw->hw", shading, shading)
    albedo_fit = num / np.maximum(den, 1e-12)[..., None]
    resid = np.sqrt(np.mean((x - rho[None] * shading) ** 2, axis=0))
    explained = np.clip(1.0 - resid / np.maximum(x.mean(axis=0), 1e-8), 0.0, 1.0)
    confidence = np.where(solved & ~inconsistent & ~highlight, explained * sign_conf, 0.0)
    return TwoLampResult(normal=normal.astype(np.float32), albedo=albedo_fit.astype(np.float32),
                         sign_confidence=sign_conf, multiple_root=seeds, out_of_plane=a.astype(np.float32),
                         unsolved=~solved, highlight=highlight, confidence=confidence.astype(np.float32), report=report)
