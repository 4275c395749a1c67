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
4. Sign of n·m over the whole image (global, documented method): on a smooth sheet n·m changes
   sign only across multiple-root pixels, so the ambiguous pixels fall into connected
   components (4-connected, after an ``opening_px``² opening that cuts bridges of noise) bounded by
   the multiple-root seeds, one sign per component. Each component takes the sign whose gradient
   field (p, q) is the more integrable: the smaller Σ (∂p/∂y − ∂q/∂x)² over the component's
   pixels whose stencil lies in it or on seeds; a component with weak evidence is eroded until
   it falls apart (two merged across a bridge) and its parts decided on their own, or, with no
   waist to cut, decided pixel by pixel from the curl evidence averaged around them. The noise σ
   comes from second differences of the passes, apart from the albedo (:func:`_noise_sigma`).
   Where a reflector pass lies in the lamps' plane,
   its specular peak (n ≈ h, so n·m ≈ 0: :func:`glossscan_core.sfs.specular_peak_weight`) adds
   seeds. ``sign_confidence`` = |E₊ − E₋| / (E₊ + E₋) of the component, 1 at seeds.
5. Refinement (lamps in the y–z plane): q = ∂z/∂y is measured well (a ratio of in-plane
   components), p = ∂z/∂x poorly near n_x = 0 (√ of a noisy difference). Along every column p is
   re-estimated by weighted least squares from the signed p and integrability,
   p[i+1] − p[i] = −½(∂q/∂x[i] + ∂q/∂x[i+1]) (rows run down), with weights from the noise
   model; one tridiagonal solve per column (LAPACK, all columns in one banded system). Pixels
   whose refined p clearly (2 σ) disagrees in sign with the signed p flip, and the columns are
   solved again (up to 4 times): this mends a component merged across a bridge of noise.

Glossy sheets: the 45° passes carry the lamps' own lobes. :func:`remove_lamp_lobes` fits σ, k
and the albedo per region jointly with the in-plane normals, over the lamp and reflector passes
under the full model (:func:`glossscan_core.refine.fit_in_plane_model`: the coplanar form of the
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
:class:`AlbedoVariesError`. The pipeline gives the albedo per colour region (§3.1), so a print of
a few inks is well posed; it refuses (this error) when that does not explain the data either.
"""
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import solve_banded
from scipy.ndimage import (binary_dilation, binary_erosion, binary_opening, distance_transform_edt,
                           gaussian_filter, label)

from .errors import AlbedoVariesError, TwoLampError
from .geometry import gradients_from_normals, half_vector, normals_from_gradients, unit
from .photometric_stereo import COPLANAR_TOLERANCE, grey, light_conditioning
from .refine import fit_in_plane_model, refine_in_plane

#: two_lamp(): n_x counts as unmeasurable where the n_x² expected (⟨n_y²⟩ over ``flat_px``) is below this
#: fraction of the error of the smoothed w2. Measured, Cycles suite at 256 px, mean normal error
#: (before: emboss 6.69°, bumps 2.93°): 0.1, 5°, 16 px → 0.86°, 2.89°; 0.05, 5°, 8 px → 2.30°, 2.94°;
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


def _curl(p, q):
    """∂p/∂y − ∂q/∂x by central differences (y up the image: ∂/∂y = −∂/∂row)."""
    pp = np.pad(p, 1, mode="edge")
    qp = np.pad(q, 1, mode="edge")
    dp_dy = 0.5 * (pp[:-2, 1:-1] - pp[2:, 1:-1])
    dq_dx = 0.5 * (qp[1:-1, 2:] - qp[1:-1, :-2])
    return dp_dy - dq_dx


def _component_energies(labels, count, e_plus, e_minus):
    """Σ curl² per component for the + and − sign, over pixels whose 3×3 stencil stays in it (or on seeds)."""
    pad = np.pad(labels, 1, mode="edge")
    own = np.ones(labels.shape, bool)
    for di in (0, 1, 2):
        for dj in (0, 1, 2):
            nb = pad[di:di + labels.shape[0], dj:dj + labels.shape[1]]
            own &= (nb == labels) | (nb == 0)
    use = own & (labels > 0)
    return (np.bincount(labels[use], e_plus[use], minlength=count + 1),
            np.bincount(labels[use], e_minus[use], minlength=count + 1))


def _resolve_signs(n_in, a, m, seeds, solved, opening_px=3, weak=0.3, min_part=20, max_erosion=6, local_px=4.0):
    """Sign of n·m per pixel: one per connected ambiguous component, by integrability (step 4).

    A component whose evidence is weak (|E₊ − E₋|/(E₊ + E₋) < ``weak``) may be two merged across a
    bridge of noise: it is eroded step by step (up to ``max_erosion`` px) until it falls apart into
    parts of at least ``min_part`` px, and each part is decided on its own; if it stays weak, its
    pixels take the sign of the curl evidence averaged over ``local_px`` around them.
    """
    ambiguous = solved & ~seeds                    # a = 0 (w2 < 0 by noise) is neutral, but keeps components whole
    core = binary_opening(ambiguous, structure=np.ones((opening_px, opening_px), bool))
    labels, count = label(core)
    normal_plus = unit(n_in + a[..., None] * m)
    normal_minus = unit(n_in - a[..., None] * m)
    p_plus, q_plus = gradients_from_normals(normal_plus)
    p_minus, q_minus = gradients_from_normals(normal_minus)
    e_plus = _curl(p_plus, q_plus) ** 2
    e_minus = _curl(p_minus, q_minus) ** 2
    ep, em = _component_energies(labels, count, e_plus, e_minus)
    conf_of = np.abs(ep - em) / np.maximum(ep + em, 1e-30)
    sizes = np.bincount(labels.ravel(), minlength=count + 1)
    splits = 0
    for c in np.flatnonzero((conf_of < weak) & (sizes >= 2 * min_part))[1:] if count else []:
        region = labels == c
        for erosion in range(1, max_erosion + 1):
            parts, n_parts = label(binary_erosion(region, iterations=erosion))
            big = np.flatnonzero(np.bincount(parts.ravel(), minlength=n_parts + 1)[1:] >= min_part) + 1
            if len(big) >= 2:
                keep = np.isin(parts, big)
                _, (ii, jj) = distance_transform_edt(~keep, return_indices=True)
                sub = np.where(region, parts[ii, jj], 0)            # the rest of the component: nearest part
                for b in big:
                    count += 1
                    labels[sub == b] = count
                splits += 1
                break
    if splits:
        ep, em = _component_energies(labels, count, e_plus, e_minus)
    sign_of = np.where(ep <= em, 1.0, -1.0)
    conf_of = np.abs(ep - em) / np.maximum(ep + em, 1e-30)
    sign_of[0], conf_of[0] = 1.0, 0.0
    # pixels outside every component (cut by the opening) take their nearest component's sign
    if count:
        _, (ii, jj) = distance_transform_edt(labels == 0, return_indices=True)
        nearest = labels[ii, jj]
    else:
        nearest = labels
    sign = sign_of[nearest]
    conf = conf_of[nearest]
    # a component still weak (one that holds both signs without a waist to cut, e.g. a bump as
    # wide as the sheet whose n·m = 0 line the noise hides) is decided pixel by pixel: the sign
    # whose curl is smaller, the evidence e₋ − e₊ averaged over ``local_px`` (Gaussian std)
    weak_pixels = np.isin(nearest, np.flatnonzero(conf_of < weak)) & (nearest > 0)
    if weak_pixels.any():
        inside = (labels > 0).astype(float)
        evidence = gaussian_filter((e_minus - e_plus) * inside, local_px)
        total = gaussian_filter((e_minus + e_plus) * inside, local_px)
        local_sign = np.where(evidence >= 0, 1.0, -1.0)
        local_conf = np.abs(evidence) / np.maximum(total, 1e-30)
        use_local = weak_pixels & (local_conf > conf)
        sign = np.where(use_local, local_sign, sign)
        conf = np.where(use_local, local_conf, conf)
    conf = np.where(seeds | (a == 0), 1.0, np.where(labels > 0, conf, 0.5 * conf))
    sizes = np.bincount(labels.ravel(), minlength=count + 1)
    n_weak = int(np.sum((conf_of[1:] < 0.1) & (sizes[1:] >= 50)))
    return sign, conf.astype(np.float32), {"components": int(len(np.unique(labels)) - 1), "weak_components": n_weak,
                                           "components_split": splits}


def _refine_columns(p, q, var_p, var_step):
    """Per column: argmin Σ (p̂ − p)²/var_p + Σ (p̂[i+1] − p̂[i] − d[i])²/var_step (step 5).

    var_p (H, W); var_step a scalar or (H − 1, W), one per link of rows i, i + 1.
    """
    h, w = p.shape
    qp = np.pad(q, ((0, 0), (1, 1)), mode="edge")
    dq_dx = 0.5 * (qp[:, 2:] - qp[:, :-2])
    d = -0.5 * (dq_dx[1:] + dq_dx[:-1])            # (h−1, w): p[i+1] − p[i] along the rows
    wd = 1.0 / var_p                                # (h, w)
    lam = np.broadcast_to(1.0 / np.asarray(var_step, float), (h - 1, w))
    diag = wd.copy()
    diag[:-1] += lam
    diag[1:] += lam
    rhs = wd * p
    rhs[:-1] -= lam * d
    rhs[1:] += lam * d
    # all columns as one banded system: column-major order, no coupling across columns
    n = h * w
    ab = np.zeros((3, n))
    ab[1] = diag.T.ravel()
    off = np.zeros((w, h))
    off[:, :-1] = -lam.T                            # last row of a column: no link to the next column
    off = off.ravel()
    ab[0, 1:] = off[:-1]
    ab[2, :-1] = off[:-1]
    sol = solve_banded((1, 1), ab, rhs.T.ravel(), check_finite=False)
    return sol.reshape(w, h).T


def two_lamp(images, lights, albedo, specular=None, specular_light=None, valid=None, root_sigmas=3.0,
             inconsistent_sigmas=4.0, max_inconsistent=0.05, refine=True, root_smoothing_px=2.0, opening_px=5,
             albedo_factors=ALBEDO_FACTORS, flat_px=16.0):
    """Normals from two (or more coplanar) lamp passes with known albedo (paper §4.1).

    images: (N, H, W, C) float32 lamp passes in docs/conventions.md units; lights: (N, 3) unit vectors,
    coplanar; albedo: ρ as a scalar, (C,), (H, W) or (H, W, C) (e.g. the §3.1 histogram-peak
    albedo per region); specular: optional reflector pass (H, W, C) with ``specular_light``;
    valid: (N, H, W) bool, False for clipped samples. See the module text for the method, its
    sign resolution and the ill-posed case (raises AlbedoVariesError). Global: the whole image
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
            sign_f, _, _ = _resolve_signs(used_f, a_f, m, seeds_f, solved, opening_px)
            p_f, q_f = gradients_from_normals(unit(used_f + (sign_f * a_f)[..., None] * m))
            c2 = (_curl(p_f, q_f) ** 2)[scored]
            energies.append(float(np.mean(np.sort(c2)[: max(int(0.99 * c2.size), 1)])) if c2.size else 0.0)
        albedo_factor = float(albedo_factors[int(np.argmin(energies))]) if np.isfinite(energies).any() else 1.0
        if 1.0 in albedo_factors and np.isfinite(energies[albedo_factors.index(1.0)]) and \
                min(energies) > 0.8 * energies[albedo_factors.index(1.0)]:
            albedo_factor = 1.0                  # keep the histogram peak unless the curl drops by 20 %
        report_energies = [round(e, 7) for e in energies]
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
    near_peak = np.zeros((h, w), bool)
    for i in range(n):
        hv = half_vector(lights[i])
        at_peak = x[i] >= (float(hv @ lights[i]) - 0.05) * rho
        for j in range(n):
            if j != i:
                at_peak &= x[j] <= (float(hv @ lights[j]) + 0.25) * rho
        near_peak |= at_peak
    highlight = binary_dilation(inconsistent & near_peak, iterations=1) & solved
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
    frac = float((inconsistent & ~highlight & ~flat).sum()) / max(int(solved.sum()), 1)
    report = {"noise_sigma_w2": sigma, "inconsistent_fraction": round(frac, 5), "albedo_factor": albedo_factor,
              "albedo_curl": report_energies if albedo_factors else None,
              "highlight_pixels": int(highlight.sum()), "lamp_plane_normal": m.round(6).tolist(),
              "noise_scale_range": [round(float(scale_px.min()), 4), round(float(scale_px.max()), 4)],
              "w2_error_sigma": round(float(np.median(sigma_eff[solved])) if solved.any() else sigma, 6),
              "w2_flat_centre": round(centre, 6), "w2_flat_spread": round(spread, 6), "flat_seeds": int(flat.sum())}
    # a varying albedo matters where n_x could be measured: pixels taken as flat above do not count
    if frac > max_inconsistent:
        raise AlbedoVariesError(
            f"{100 * frac:.1f} % of the pixels are brighter than the albedo given allows (|g_in| > ρ; "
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
    sign, sign_conf, sign_report = _resolve_signs(n_in_used, a, m, seeds, solved, opening_px)
    report.update(sign_report)
    normal = unit(n_in_used + (sign * a)[..., None] * m)
    refined = refine and abs(m[0]) > 0.98
    if refined:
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
            p_ref = _refine_columns(p, q, var_p, var_step)
            # a pixel whose refined p clearly disagrees in sign with its measured p (a component
            # merged across a noisy bridge) takes the refined sign, and the columns are solved again
            flip = (np.sign(p_ref) != np.sign(p)) & (np.abs(p_ref) > 2.0 * np.sqrt(var_p)) & (np.abs(p) > 0)
            flips.append(int(flip.sum()))
            if not flip.any():
                break
            p = np.where(flip, -p, p)
        report["sign_flips"] = flips
        normal = normals_from_gradients(p_ref, q).astype(np.float64)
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


#: loss of the σ, k fit in :func:`remove_lamp_lobes` (scipy.optimize.least_squares)
LOBE_LOSS = "linear"
#: most Levenberg–Marquardt iterations of the joint σ, k, albedo, in-plane normal fit per region
JOINT_ITERATIONS = 100
#: the joint fit keeps its own albedo scale only where k ≥ this fraction of ρ: a fainter lobe leaves ρ
#: and |u| nearly inseparable, and a lobe shape off the model moves ρ (measured, Cycles print at
#: 128 px: matte paper, k 0.05 ≈ 6 % of ρ, fitted 2.7 % above its histogram peak, 7.5° mean error)
JOINT_ALBEDO_MIN_LOBE = 0.1
#: the lamps' lobes must lower the joint fit's cost by this fraction against the paper's model (§4.1:
#: lamp passes diffuse, ρ their histogram peak, a lobe in the reflector only), or that model is taken.
#: Measured on the Cycles suite (256 px): emboss (tilt 0.7°) 4.2 %, the matte paper of the print
#: −1.0 % (the joint fit walked to σ 0.38, k 0.47 on emboss, a lamp lobe as large as its diffuse
#: part: ρ half, ΔE 13.7); bumps 92 %, gold 94 %, the print's glossy ink 33 %, crumple 21 %. A flat
#: 128 px forward-model sheet with a ±3 % albedo mottle reached 14.6 % (ρ 0.36 for 0.72), hence also:
LAMP_LOBE_MIN_GAIN = 0.1
#: … the RMS in-plane tilt of the region's sample must reach this, or the lamps' lobe is not told from ρ
#: (measured: emboss 1.12°, that flat sheet 0.11°; gold 3.52°, print ink 5.10°, crumple 7.80°, bumps 12.3°)
LAMP_LOBE_MIN_TILT_DEG = 2.0


@dataclass
class LobeRemoval:
    """Result of :func:`remove_lamp_lobes`."""

    images: np.ndarray      # (N, H, W, C) the lamp passes less their predicted lobes
    albedo: np.ndarray      # (R, C) albedo per region, fitted with σ, k from the §3.1 histogram peak of |g_in|
    sigma: np.ndarray       # (R,) σ per region from the lamp and reflector passes, radians
    k: np.ndarray           # (R,) k per region, pixel units
    report: dict = field(default_factory=dict)


def _lobe_in_plane(u, h_in, z_in, sigma, k):
    """Lobe k·exp(−α²/2σ²)/cos θ and its gradient in u, for cos α = u·h', cos θ = u·z' (in-plane)."""
    cos_a = np.clip(np.einsum("...k,k->...", u, h_in), -1.0, 1.0)
    alpha = np.arccos(cos_a)
    cos_t = np.maximum(np.einsum("...k,k->...", u, z_in), 0.05)
    value = k * np.exp(-alpha**2 / (2.0 * sigma**2)) / cos_t
    sin_a = np.sqrt(np.maximum(1.0 - cos_a**2, 0.0))
    ratio = np.where(sin_a > 1e-6, alpha / np.maximum(sin_a, 1e-12), 1.0)     # α / sin α → 1 at α = 0
    grad = value[..., None] * ((ratio / sigma**2)[..., None] * h_in - z_in / cos_t[..., None])
    return value, grad


def fit_reflector_lobe(values, diffuse_cos, alpha, cos_theta, rho_of, start=(0.2, 0.05), loss=None):
    """σ, k of one region from reflector samples, the albedo tied to them: ρ = rho_of(σ, k).

    Model (paper §3.3, eq. 1): value = ρ(σ, k)·diffuse_cos + k·exp(−α²/(2σ²))/cos θ, fitted by
    least squares in (log σ, log k). Near the viewer ρ and k trade off (a flat sheet reads ρ + k);
    tying ρ to the lamp pass's histogram peak (§3.1) less that pass's own lobe at n = +z breaks it.
    """
    from scipy.optimize import least_squares as nonlinear_lsq
    values, diffuse_cos, alpha = (np.asarray(v, float) for v in (values, diffuse_cos, alpha))
    cos_theta = np.maximum(np.asarray(cos_theta, float), 0.05)
    scale = max(float(np.std(values)) * 0.05, 1e-4)

    def residual(params):
        sg, kk = np.exp(params)
        return (rho_of(sg, kk) * diffuse_cos + kk * np.exp(-alpha**2 / (2 * sg * sg)) / cos_theta - values) / scale

    x0 = np.log([max(start[0], 0.02), max(start[1], 0.05)])
    sol = nonlinear_lsq(residual, x0, loss=loss or LOBE_LOSS, f_scale=3.0,
                        bounds=([np.log(0.01), np.log(1e-6)], [np.log(1.5), np.log(10.0)]))
    return float(np.exp(sol.x[0])), float(np.exp(sol.x[1]))


def _lobe_fraction_se(albedo_of, alpha_z, s_z, g, covariance, step=1e-6):
    """(f, standard error of f): f = the lamps' mean lobe at n = +z over their mean diffuse value there.

    g = (log σ, k, extra…) as in :func:`refine.fit_in_plane_model`, ``covariance`` its (G, G)
    covariance there; albedo_of(g) → (C,). The error is propagated to first order (forward differences).
    """
    def fraction(gg):
        lobe = gg[1] * np.exp(-alpha_z**2 / (2.0 * np.exp(2.0 * gg[0])))
        return float(np.mean(lobe) / max(float(np.mean(albedo_of(gg))) * float(np.mean(s_z)), 1e-9))

    f0 = fraction(g)
    grad = np.array([(fraction(g + step * e) - f0) / step for e in np.eye(g.size)])
    return f0, float(np.sqrt(max(float(grad @ covariance @ grad), 0.0)))


def remove_lamp_lobes(images, lights, specular, specular_light, labels=None, valid=None, rounds=8,
                      newton_steps=8, max_samples=20000, seed=0, specular_valid=None, max_joint_samples=4000):
    """Remove the specular lobes from coplanar lamp passes before two-lamp PS; σ, k, ρ fitted with them.

    The 45° passes of a glossy sheet carry the lobe k·exp(−α_i²/2σ²)/cos θ (paper §3.3, eq. 1);
    it makes |g_in| > ρ and bends the normals toward the lamps. When the reflector's light, every
    half vector h_i and the viewer lie in the lamps' plane, α_i, θ and the reflector's diffuse part
    depend on the in-plane part u of the normal only — not on the sign of n_x — so σ and k can be
    fitted before the sign is known. Per region, P = the histogram peak (§3.1) of the raw |g_in|
    is read at n = +z, where the lamps add their lobes L_i(+z): ρ(σ, k) = P − z'·L_in⁺ L(+z).

    1. Start: ``rounds`` rounds of σ, k per region by least squares of the reflector pass against
       ρ(σ, k)·max(0, u·s_r) + lobe_r(u) (``max_samples`` pixels, drawn with ``seed``), then u per
       pixel by Gauss–Newton on ρ·L_in u + lobe_i(u) = x_i (``newton_steps``, vectorised).
    2. Joint: per region, σ, k, a scale per channel of ρ(σ, k) and the u of up to
       ``max_joint_samples`` pixels by one Levenberg–Marquardt over every pass (lamps and reflector,
       ``specular_valid`` its unclipped pixels) and channel (:func:`refine.fit_in_plane_model`,
       at most JOINT_ITERATIONS). Alternating σ, k with u (step 1 alone) stalled where a broad
       lobe trades with the albedo; and the histogram peak misses ρ where the sheet has little flat
       part (measured: 25 % on the 32 px several-bumps sheet, 6 % in one channel at 8 bit), which
       two-lamp PS turns into n_x errors of tens of degrees. ρ is fitted with u free of |u| ≤ 1:
       the bound biased it high on noisy flat pixels (0.2 %, 3.9° there). A region whose lobe is
       faint (k < JOINT_ALBEDO_MIN_LOBE·ρ) is fitted again with ρ tied to its histogram peak
       (``report["albedo_fitted"]`` False), since a faint lobe cannot pin ρ.
       A free-albedo region is checked against the paper's model (§4.1: lamp passes diffuse, ρ
       their histogram peak, a lobe in the reflector only; ``lobe_weight``), fitted the same way:
       unless the lamps' lobes lower the cost by LAMP_LOBE_MIN_GAIN and the sample's in-plane
       tilt (RMS) reaches LAMP_LOBE_MIN_TILT_DEG, the lamp lobe is not supported by the data and
       that model is taken (``joint[r]["lamp_lobe_supported"]`` False, ``"reason"``; nothing comes
       off the lamp passes). ``joint[r]["lobe_at_up_se"]`` is the formal standard error of the
       lobe fraction at n = +z from the Schur complement; it is reported, not used: it assumes
       noise only and came out small (1.009 ± 0.061) on the Cycles emboss, whose albedo mottle the
       model lacks.
    3. u per pixel over every pass and channel with the region's ρ, σ, k (:func:`refine.refine_in_plane`).

    Returns the passes less their lobes (white: every channel), the jointly fitted albedo per
    region (R, C), σ and k. Raises TwoLampError unless the reflector and the viewer lie in the
    lamps' plane.
    """
    from .albedo import histogram_peak
    images = np.asarray(images, dtype=np.float32)
    n, h, w, ch = images.shape
    lights = np.asarray(lights, dtype=float)
    basis, m = lamp_plane(lights)
    s_r = np.asarray(specular_light, dtype=float)
    if abs(float(s_r @ m)) > 0.02 or abs(float(m[2])) > 0.02:
        raise TwoLampError("the reflector's light and the viewer must lie in the lamps' plane to fit the lobes "
                           "without the sign of the normal's out-of-plane component")
    labels = np.zeros((h, w), np.int64) if labels is None else np.asarray(labels, np.int64)
    regions = int(labels.max()) + 1
    ok = np.ones((n, h, w), bool) if valid is None else np.asarray(valid, bool)
    usable = ok.all(axis=0)
    x = grey(images).astype(np.float64)
    x_r = grey(np.asarray(specular, np.float32)).astype(np.float64)
    l_in = lights @ basis                                          # (N, 2)
    pinv = np.linalg.pinv(l_in)
    h_in = [half_vector(s) @ basis for s in lights]
    hr_in, z_in, sr_in = half_vector(s_r) @ basis, np.array([0.0, 0.0, 1.0]) @ basis, s_r @ basis
    alpha_z = np.array([np.arccos(np.clip(float(half_vector(s)[2]), -1, 1)) for s in lights])
    lift = z_in @ pinv                                             # ρ bias per unit lobe at n = +z
    g_raw = np.einsum("kn,nhw->hwk", pinv, x)
    pseudo = np.linalg.norm(g_raw, axis=-1)
    peak = np.array([histogram_peak(pseudo[(labels == r) & usable]) if np.any((labels == r) & usable)
                     else np.nanmedian(pseudo[usable]) for r in range(regions)])

    def rho_of(r, sigma, k):
        return peak[r] - float(lift @ (k * np.exp(-alpha_z**2 / (2.0 * sigma**2))))

    sigma = np.full(regions, 0.2)
    k = np.zeros(regions)
    fitted = np.zeros(regions, bool)
    rho_r = peak.copy()
    u = g_raw / peak[labels][..., None]
    rng = np.random.default_rng(seed)
    history = []
    for _ in range(rounds):
        u = np.where(np.linalg.norm(u, axis=-1, keepdims=True) > 1.0, unit(u), u)
        for r in range(regions):
            idx = np.flatnonzero(((labels == r) & usable).ravel())
            if idx.size < 20:
                continue
            if idx.size > max_samples:
                idx = rng.choice(idx, max_samples, replace=False)
            ur = u.reshape(-1, 2)[idx]
            fit_s, fit_k = fit_reflector_lobe(x_r.ravel()[idx], np.maximum(ur @ sr_in, 0.0),
                                              np.arccos(np.clip(ur @ hr_in, -1.0, 1.0)), ur @ z_in,
                                              lambda sg, kk, r=r: rho_of(r, sg, kk), (sigma[r], k[r]))
            if fitted[r]:     # damped: the plain fixed point σ, k ↔ u oscillates with period 2
                sigma[r], k[r] = np.sqrt(sigma[r] * fit_s), np.sqrt(k[r] * fit_k)
            else:
                sigma[r], k[r] = fit_s, fit_k
            fitted[r] = True
            rho_r[r] = rho_of(r, sigma[r], k[r])
        rho = rho_r[labels]
        sig_map, k_map = sigma[labels], k[labels]
        u_before = u
        for _ in range(newton_steps):
            res = rho[None] * np.einsum("nk,hwk->nhw", l_in, u) - x
            jac = rho[None, ..., None] * l_in[:, None, None, :]
            for i in range(n):
                value, grad = _lobe_in_plane(u, h_in[i], z_in, sig_map, k_map)
                res[i] += value
                jac[i] += grad
            res *= ok
            jac *= ok[..., None]
            jtj = np.einsum("nhwa,nhwb->hwab", jac, jac) + 1e-9 * np.eye(2)
            jtr = np.einsum("nhwa,nhw->hwa", jac, res)
            step = np.linalg.solve(jtj, -jtr[..., None])[..., 0]
            step_norm = np.linalg.norm(step, axis=-1, keepdims=True)
            u = u + step * np.minimum(1.0, 0.2 / np.maximum(step_norm, 1e-12))   # at most 0.2 per step
        if len(history):
            u = 0.5 * (u + u_before)
        history.append({"sigma": sigma.round(5).tolist(), "k": k.round(5).tolist(), "albedo_grey": rho_r.round(5).tolist()})
    peak_c = np.full((regions, ch), np.nan)                        # §3.1 peak of |g_in| per channel
    for c in range(ch):
        pc = np.linalg.norm(np.einsum("kn,nhw->hwk", pinv, images[..., c].astype(np.float64)), axis=-1)
        for r in range(regions):
            sel = (labels == r) & usable
            if sel.any():
                peak_c[r, c] = histogram_peak(pc[sel])

    def albedo_of(r, sg, kk, *log_scale):
        return np.exp(np.asarray(log_scale or 0.0)) * (peak_c[r] - float(lift @ (kk * np.exp(-alpha_z**2 / (2.0 * sg * sg)))))

    # joint stage: σ, k per region together with its sample's u, over every pass (lamps and
    # reflector) and channel (refine.fit_in_plane_model), then u per pixel (refine.refine_in_plane)
    all_x = np.concatenate([images, np.asarray(specular, np.float32)[None]], axis=0).reshape(n + 1, h * w, ch)
    spec_ok = np.ones((h, w), bool) if specular_valid is None else np.asarray(specular_valid, bool)
    all_ok = np.concatenate([ok, spec_ok[None]], axis=0).reshape(n + 1, h * w)
    all_l, all_h = np.vstack([l_in, sr_in]), np.vstack([*h_in, hr_in])
    u_flat = u.reshape(-1, 2).astype(np.float64)
    joint = []
    scale = np.zeros((regions, ch))
    fitted_albedo = np.zeros(regions, bool)
    lamp_weight = np.ones(regions)                                 # 0: the paper's model, lamp passes diffuse
    for r in range(regions):
        idx = np.flatnonzero(((labels == r) & usable).ravel())
        if idx.size < 20 or not fitted[r]:
            joint.append(None)
            continue
        if idx.size > max_joint_samples:
            idx = np.sort(rng.choice(idx, max_joint_samples, replace=False))
        samples = (all_x[:, idx], all_l, all_h, z_in, all_ok[:, idx], u_flat[idx])
        s_j, k_j, u_j, rep = fit_in_plane_model(*samples, lambda sg, kk, *f, r=r: albedo_of(r, sg, kk, *f), sigma[r], k[r],
                                                (0.0,) * ch, max_iterations=JOINT_ITERATIONS)
        fitted_albedo[r] = k_j >= JOINT_ALBEDO_MIN_LOBE * float(np.mean(albedo_of(r, s_j, k_j, *rep["extra"])))
        if not fitted_albedo[r]:      # a faint lobe cannot pin ρ: tied to the histogram peak instead
            s_j, k_j, u_j, rep = fit_in_plane_model(*samples, lambda sg, kk, r=r: albedo_of(r, sg, kk), sigma[r], k[r],
                                                    max_iterations=JOINT_ITERATIONS)
            rep["extra"] = [0.0] * ch
        cov = np.asarray(rep.pop("covariance"))
        rep["lobe_at_up"], rep["lobe_at_up_se"] = _lobe_fraction_se(
            lambda gg, r=r: albedo_of(r, float(np.exp(gg[0])), gg[1], *gg[2:]), alpha_z, lights[:, 2],
            np.array([np.log(s_j), k_j, *rep["extra"]][:len(cov)]), cov)
        rep["lamp_lobe_supported"] = None        # a faint lobe, tied to the histogram peak above
        if fitted_albedo[r]:
            # the paper's model (§4.1): lamp passes diffuse, ρ their histogram peak, a lobe in the reflector
            # only; the free-albedo fit must beat it by LAMP_LOBE_MIN_GAIN (a faint lobe is tied above)
            s_p, k_p, u_p, rep_p = fit_in_plane_model(*samples, lambda sg, kk, r=r: peak_c[r], s_j, k_j,
                                                      max_iterations=JOINT_ITERATIONS, lobe_weight=[0.0] * n + [1.0])
            rep["paper_model"] = {"sigma": round(s_p, 5), "k": round(k_p, 5), "cost_end": rep_p["cost_end"]}
            gain = 1.0 - rep["cost_end"] / max(rep_p["cost_end"], 1e-30)
            tilt = float(np.degrees(np.sqrt(np.mean(np.arctan2(u_j @ np.array([-z_in[1], z_in[0]]), u_j @ z_in) ** 2))))
            rep["lamp_lobe_gain"], rep["in_plane_tilt_rms_deg"] = round(float(gain), 5), round(tilt, 3)
            if gain < LAMP_LOBE_MIN_GAIN or tilt < LAMP_LOBE_MIN_TILT_DEG:   # the lamps' lobe is not supported
                rep["lamp_lobe_supported"] = False
                rep["reason"] = (f"the lamps' lobes lower the cost by {100 * gain:.1f} % against the paper's model "
                                 f"(lamp passes diffuse, ρ their histogram peak; {100 * LAMP_LOBE_MIN_GAIN:g} % needed) "
                                 f"on an in-plane tilt of {tilt:.2f}° RMS ({LAMP_LOBE_MIN_TILT_DEG:g}° needed): the "
                                 "lobe in the lamp passes cannot be told from ρ here, so the paper's solution is taken")
                rep["free_fit"] = {"sigma": round(s_j, 5), "k": round(k_j, 5), "extra": rep["extra"]}
                s_j, k_j, u_j = s_p, k_p, u_p
                lamp_weight[r] = 0.0
                fitted_albedo[r] = False
                rep["extra"] = [0.0] * ch
            else:
                rep["lamp_lobe_supported"] = True
        sigma[r], k[r], scale[r] = s_j, k_j, rep["extra"]
        u_flat[idx] = u_j
        joint.append({"sigma": round(s_j, 5), "k": round(k_j, 5), "albedo_fitted": bool(fitted_albedo[r]),
                      **{key: (round(v, 9) if isinstance(v, float) else v) for key, v in rep.items()}})
    albedo_c = np.stack([albedo_of(r, sigma[r], k[r], *scale[r]) if lamp_weight[r] else peak_c[r]
                         for r in range(regions)])
    flat_labels = labels.ravel()
    todo = np.flatnonzero(usable.ravel() & (k[flat_labels] > 0))
    for first in range(0, todo.size, 1 << 15):                     # bounded memory on large scans
        at = todo[first:first + (1 << 15)]
        lab = flat_labels[at]
        weight = np.concatenate([np.repeat(lamp_weight[lab][:, None], n, axis=1), np.ones((at.size, 1))], axis=1)
        u_flat[at], _ = refine_in_plane(all_x[:, at], all_l, all_h, z_in, all_ok[:, at], u_flat[at],
                                        albedo_c[lab], sigma[lab], k[lab], lobe_weight=weight)
    u = u_flat.reshape(h, w, 2)
    lobes = np.stack([_lobe_in_plane(u, h_in[i], z_in, sigma[labels], k[labels])[0] * (u @ l_in[i] > 0)
                      for i in range(n)]) * ok * lamp_weight[labels]
    lobe_z = lamp_weight * k * np.exp(-alpha_z[:, None] ** 2 / (2.0 * sigma[None, :] ** 2))   # (N, R) at n = +z
    cleaned = np.maximum(images - lobes[..., None].astype(np.float32), 0.0)
    # how much the lobes lift a flat pixel (n = +z), relative to its diffuse value, worst region
    rho_grey = np.maximum(np.nanmean(albedo_c, axis=1), 1e-6)
    lift_up = float(np.max(lobe_z.mean(axis=0) / (rho_grey * np.mean(lights[:, 2]))))
    return LobeRemoval(cleaned.astype(np.float32), albedo_c, sigma.copy(), k.copy(),
                       {"rounds": history, "joint": joint, "albedo_fitted": fitted_albedo.tolist(),
                        "lobe_max": float(lobes.max()), "lobe_at_up": lift_up,
                        "lamp_lobes_removed": (lamp_weight > 0).tolist()})
