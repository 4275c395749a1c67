"""Shape from shading after Zheng & Chellappa (IEEE PAMI 13(7), 1991), with the paper's specular term.

One lamp pass ``I`` of known albedo ρ and light ``s`` (paper §3.2). The energy is the paper's
eqs. (1)–(2)::

    E = ∬ μ1 [R(p,q) − I]²
        + μ2 [R_p p_x + R_q q_x − I_x]² + μ2 [R_p p_y + R_q q_y − I_y]²      (intensity gradient)
        + μ3 [(p − Z_x)² + (q − Z_y)²]                                       (integrability)
        + μ4 S(x,y) [(p − p_s)² + (q − q_s)²]                                (specular, the paper's term)

with R(p, q) = max(0, n·s) the Lambertian reflectance map of the albedo-normalised image I/ρ,
(p, q) the height gradients, Z the height (pixel units) and (p_s, q_s) the gradients of the half
vector of the reflector pass, pinned with the weight S ∈ [0, 1] where that pass shows its
specular peak (:func:`specular_peak_weight`).

Solver: Zheng & Chellappa's own iterative scheme. The Euler–Lagrange equations are linearised
about the current (p, q, Z) with R_p, R_q held locally constant, the Laplacians discretised on
the 5-point stencil with the neighbours fixed, and the resulting 3×3 system solved in closed
form at every pixel at once (a Jacobi sweep, vectorised), for

    A11 δp + A12 δq = C1,   A12 δp + A22 δq = C2,   δZ = (C3 + δp + δq)/4,
    A11 = (μ1 + 4μ2) R_p² + 1.25 μ3 + μ4 S,   A12 = (μ1 + 4μ2) R_p R_q + 0.25 μ3,
    A22 = (μ1 + 4μ2) R_q² + 1.25 μ3 + μ4 S,
    C1  = [μ2 ε2 − μ1 ε1] R_p − μ3 (p − Z_x) − 0.25 μ3 C3 − μ4 S (p − p_s),   C2 likewise in q,
    C3  = ∇²Z − p_x − q_y,   ε1 = R − I,   ε2 = R_p ∇²p + R_q ∇²q − ∇²I,

which is their update with μ1 = μ2 = 1 (``z_step="jacobi"``). The default ``z_step="poisson"``
solves the Z-step exactly instead: every sweep Z is the least-squares integral of (p, q) (DCT,
:func:`integrate_forward`) and the per-pixel 2×2 system drops the δZ coupling (A11 = … + μ3,
A12 = (μ1 + 4μ2) R_p R_q, C3 = 0). It is the same energy; integrability then holds across the
whole level at every sweep rather than spreading one pixel per sweep, which measured better
(see DEFAULT_MU). Pixels brighter than ρ (a lamp highlight, impossible for a Lambertian) and a
rim of ``highlight_dilation`` px leave the μ1, μ2 terms — unless the lamp's lobe is known
(``gloss=(σ, k)``): then R(p, q) is the Lambertian plus that lobe (:func:`glossy_reflectance_map`,
derivatives by central differences), as the pipeline does once the reflector pass gave σ and k.
It runs coarse to fine on an image pyramid (2×2 means; their hierarchical implementation):
each level starts from the bilinear upsampling of
the coarser solution (gradients kept, Z doubled), so that the slow, low-frequency part of the
shape is found where a sweep reaches across the whole sheet.

Conventions: arrays are rows × columns; the sheet frame of docs/conventions.md has y up the image,
so the solver works with q_r = ∂Z/∂row = −q and converts at the end. The borders are Neumann
(edge values repeated), which suits a sheet lying flat on the platen.
"""
from dataclasses import dataclass, field

import numpy as np
from scipy import fft
from scipy.ndimage import binary_dilation, gaussian_filter, zoom

from ..errors import SFSInputError
from ..geometry import half_vector, normals_from_gradients
from ..reflectance import lobe_from_cos
from .photometric_stereo import grey

#: Default weights (μ1 brightness, μ2 intensity gradient, μ3 integrability, μ4 specular), chosen
#: on 128 px sheets of glossscan_core.synthetic, one-lamp geometry, 8 bit with noise, true grey
#: albedo, 400 sweeps per level; mean / max normal error without S → with S (S from the reflector
#: pass minus the Lambertian prediction of the first run, as the pipeline does):
#:   μ = (1, 1, 1, 10):  bump 2.98°/20.9° → 3.19°/20.4°,  bumps 6.34°/38.5° → 5.75°/30.4°
#:   μ = (1, 1, 3, 3):   bump 4.24°/18.2°,  bumps 5.97°/30.8°   (without S)
#:   μ = (1, 1, 10, 10): bump 5.10°/19.0°,  bumps 5.98°/33.8°   (without S)
#: (Zheng–Chellappa's own Jacobi Z-step, μ = (1, 1, 1, ·): bump 5.79°/25.0°, bumps 9.22°/57.0°.)
#: The flat sheet: 0.91°/4.94° (S ≡ 0). tests/normals/test_sfs.py runs these cases, tolerances ≈ 20 % above.
DEFAULT_MU = (1.0, 1.0, 1.0, 10.0)
#: Iteration cap per pyramid level, and the mean |δp|+|δq| below which a level stops early.
DEFAULT_ITERATIONS = 400
DEFAULT_TOLERANCE = 1e-9
#: The pyramid is built down to a level whose shorter edge is at least this (pixels).
COARSEST_EDGE = 16


@dataclass
class SFSResult:
    """Output of :func:`shape_from_shading`; images float32 (H, W, …)."""

    normal: np.ndarray        # (H, W, 3) unit, sheet frame
    height: np.ndarray        # (H, W) Z in pixel units (one pixel pitch = 1), median 0
    p: np.ndarray             # (H, W) ∂Z/∂x, sheet frame
    q: np.ndarray             # (H, W) ∂Z/∂y, sheet frame (y up the image)
    brightness_rms: float     # RMS of R − I/ρ over the sheet at the end (pixel units / ρ)
    iterations: list = field(default_factory=list)   # sweeps run per level, coarse to fine
    specular_pixels: int = 0  # pixels with S > 0
    excluded_pixels: int = 0  # pixels left out of the data terms (invalid, or a lamp highlight)


def _grey_map(albedo, shape):
    """Grey albedo as an (H, W) float32 map from a scalar, (C,), (H, W) or (H, W, C)."""
    a = np.asarray(albedo, dtype=np.float32)
    if a.ndim == 0:
        return np.full(shape, float(a), np.float32)
    if a.ndim == 1:
        return np.full(shape, float(a.mean()), np.float32)
    if a.ndim == 3:
        a = grey(a)
    if a.shape != shape:
        raise SFSInputError(f"the albedo map is {a.shape[0]}×{a.shape[1]} px but the image is "
                            f"{shape[0]}×{shape[1]}; give one albedo per pixel or one per sheet")
    return a


def _down(x):
    """2×2 mean, odd edges repeated."""
    h, w = x.shape
    if h % 2:
        x = np.concatenate([x, x[-1:]], axis=0)
    if w % 2:
        x = np.concatenate([x, x[:, -1:]], axis=1)
    return 0.25 * (x[0::2, 0::2] + x[1::2, 0::2] + x[0::2, 1::2] + x[1::2, 1::2])


def _up(x, shape):
    """Bilinear upsampling to ``shape`` (pixel centres aligned)."""
    factors = (shape[0] / x.shape[0], shape[1] / x.shape[1])
    y = zoom(x, factors, order=1, mode="nearest", grid_mode=True)
    return y[: shape[0], : shape[1]]


def _shift(x):
    """Neighbours with edges repeated: (right, left, down, up) as in ``x[i, j±1]``, ``x[i±1, j]``."""
    pad = np.pad(x, 1, mode="edge")
    return pad[1:-1, 2:], pad[1:-1, :-2], pad[2:, 1:-1], pad[:-2, 1:-1]


def _laplacian(x):
    r, l, d, u = _shift(x)
    return r + l + d + u - 4.0 * x


def reflectance_map(p, qr, light):
    """R = max(0, n·s) and its derivatives R_p, R_q for n ∝ (−p, q_r, 1) (q_r = ∂Z/∂row)."""
    sx, sy, sz = (float(c) for c in light)
    d2 = 1.0 + p * p + qr * qr
    d = np.sqrt(d2)
    num = -sx * p + sy * qr + sz
    r = num / d
    rp = -sx / d - num * p / (d2 * d)
    rq = sy / d - num * qr / (d2 * d)
    lit = r > 0
    return np.where(lit, r, 0.0), np.where(lit, rp, 0.0), np.where(lit, rq, 0.0)


def integrate_forward(p, qr):
    """Z minimising Σ (p − Z_x)² + (q_r − Z_y)² for forward differences, Neumann borders (DCT).

    The exact Z-step of the integrability term μ3 as Zheng–Chellappa discretise it (Z_x =
    Z[i, j+1] − Z[i, j], zero across the last column); cf. normals.height.integrate_gradients, which
    integrates the central-difference gradients of a normal map.
    """
    h, w = p.shape
    div = np.zeros((h, w))                     # −Dᵀ(p, q_r): the divergence of the field
    div[:, :-1] += p[:, :-1]
    div[:, 1:] -= p[:, :-1]
    div[:-1, :] += qr[:-1, :]
    div[1:, :] -= qr[:-1, :]
    d = fft.dctn(div, type=2, norm="ortho")
    ky = 2.0 * np.cos(np.pi * np.arange(h) / h) - 2.0
    kx = 2.0 * np.cos(np.pi * np.arange(w) / w) - 2.0
    denom = ky[:, None] + kx[None, :]
    denom[0, 0] = 1.0
    d /= denom
    d[0, 0] = 0.0
    return fft.idctn(d, type=2, norm="ortho")


def glossy_reflectance_map(p, qr, light, sigma, c, step=1e-4):
    """R = max(0, n·s) + c·exp(−α²/(2σ²))/cos θ with R_p, R_q (central differences, ``step``).

    The lamp's own lobe (paper §3.3, eq. 1; :func:`glossscan_core.reflectance.lobe_from_cos`) in the
    albedo-normalised units of the SFS image: c = k/ρ. α is the angle between n and the half vector
    of ``light``; zero where n·s ≤ 0.
    """
    hv = half_vector(np.asarray(light, dtype=np.float64))

    def value(pp, qq):
        d = np.sqrt(1.0 + pp * pp + qq * qq)
        n_dot_s = (-light[0] * pp + light[1] * qq + light[2]) / d
        lobe = lobe_from_cos((-hv[0] * pp + hv[1] * qq + hv[2]) / d, 1.0 / d, sigma, c)     # cos θ = 1/d
        return np.where(n_dot_s > 0, n_dot_s + lobe, 0.0)

    r = value(p, qr)
    rp = (value(p + step, qr) - value(p - step, qr)) / (2 * step)
    rq = (value(p, qr + step) - value(p, qr - step)) / (2 * step)
    return r, rp, rq


def _sweeps(irr, light, p, qr, z, s_weight, ps, qs, mu, iterations, tolerance, z_step="poisson", use=None,
            gloss=None, hold=None):
    """Zheng–Chellappa sweeps at one level; returns (p, q_r, Z, sweeps run).

    ``use`` (H, W) in [0, 1] weighs the brightness and intensity-gradient terms per pixel (0 where
    the pass cannot be Lambertian, e.g. a highlight); integrability fills those pixels in.
    ``hold`` (H, W) bool: pixels whose p, q_r stay as given (a boundary condition).
    """
    if hold is not None:
        held_p, held_q = p[hold], qr[hold]
    mu1, mu2, mu3, mu4 = mu
    if use is not None:
        mu1, mu2 = mu1 * use, mu2 * use
    lap_i = _laplacian(irr)
    w4 = mu4 * s_weight
    done = 0
    for done in range(1, iterations + 1):
        if z_step == "poisson":
            z = integrate_forward(p, qr)
        r, rp, rq = reflectance_map(p, qr, light) if gloss is None else glossy_reflectance_map(p, qr, light, *gloss)
        pr, _, _, _ = _shift(p)
        _, _, qd, _ = _shift(qr)
        zr, _, zd, _ = _shift(z)
        px, qy = pr - p, qd - qr                 # forward differences, as Z-C
        zx, zy = zr - z, zd - z
        c3 = _laplacian(z) - px - qy if z_step == "jacobi" else np.zeros_like(p)
        e1 = r - irr
        e2 = rp * _laplacian(p) + rq * _laplacian(qr) - lap_i
        g = mu1 + 4.0 * mu2
        k = 0.25 * mu3 if z_step == "jacobi" else 0.0       # the δZ coupling of the Jacobi step
        a11 = g * rp * rp + mu3 + k + w4
        a12 = g * rp * rq + k
        a22 = g * rq * rq + mu3 + k + w4
        common = mu2 * e2 - mu1 * e1
        c1 = common * rp - mu3 * (p - zx) - 0.25 * mu3 * c3 - w4 * (p - ps)
        c2 = common * rq - mu3 * (qr - zy) - 0.25 * mu3 * c3 - w4 * (qr - qs)
        det = a11 * a22 - a12 * a12
        dp = (c1 * a22 - c2 * a12) / det
        dq = (c2 * a11 - c1 * a12) / det
        p, qr = p + dp, qr + dq
        if hold is not None:
            p[hold], qr[hold] = held_p, held_q
        if z_step == "jacobi":
            z = z + 0.25 * (c3 + dp + dq)
        if float(np.mean(np.abs(dp) + np.abs(dq))) < tolerance:
            break
    return p, qr, z, done


def _smoothed(specular, smoothing_px):
    return gaussian_filter(np.asarray(specular, dtype=np.float32), smoothing_px, mode="nearest")


def _peak_levels(spec):
    return float(np.percentile(spec, 99.9)), float(np.median(spec))


def specular_peak_levels(specular, smoothing_px=1.0):
    """(peak, background) of :func:`specular_peak_weight`: the 99.9th percentile and the median of
    the smoothed ``specular``."""
    return _peak_levels(_smoothed(specular, smoothing_px))


def specular_peak_weight(specular, smoothing_px=1.0, contrast=0.05, top_fraction=0.3, levels=None):
    """S(x, y) ∈ [0, 1] of the paper's specular term: where the reflector pass peaks.

    ``specular``: (H, W) specular component of the reflector pass (pass − ρ·max(0, n·s), pixel
    units). It is smoothed (Gaussian, ``smoothing_px``); its peak level is the 99.9th percentile
    and its background the median (on a sheet mostly facing up, the flat pixels, whose α is half
    the reflector's δ). A pixel is at the peak, where n ≈ h, when its specular lies in the top
    ``top_fraction`` of the way from the background to the peak; S rises linearly from 0 there to
    1 at the peak. No pixel qualifies (S ≡ 0) unless the peak stands ``contrast`` (relative)
    above the background: on a flat sheet, or under a lobe too broad to locate n, the term is off.
    ``levels``: the (peak, background) of the whole sheet (:func:`specular_peak_levels`), where
    ``specular`` is a band of it.
    """
    spec = _smoothed(specular, smoothing_px)
    peak, background = _peak_levels(spec) if levels is None else levels
    if not np.isfinite(peak) or peak <= 0 or peak - background < contrast * peak:
        return np.zeros(spec.shape, np.float32)
    start = peak - top_fraction * (peak - background)
    return np.clip((spec - start) / (peak - start), 0.0, 1.0).astype(np.float32)


def shape_from_shading(image, light, albedo, specular_mask=None, specular_light=None, mu=DEFAULT_MU,
                       levels=None, iterations=DEFAULT_ITERATIONS, tolerance=DEFAULT_TOLERANCE,
                       z_step="poisson", valid=None, highlight_margin=0.03, highlight_dilation=3, gloss=None,
                       start=None, hold=None):
    """Normals of a sheet from one lamp pass by Zheng–Chellappa SFS (paper §3.2, eqs. 1–2).

    image: (H, W) or (H, W, C) float32 pass in docs/conventions.md units (a Lambertian ρ·max(0, n·s)),
    light: (3,) unit vector toward the lamp, albedo: ρ as a scalar, (C,), (H, W) or (H, W, C)
    (e.g. the histogram-peak albedo of §3.1 per region). specular_mask: optional (H, W) weight
    S ∈ [0, 1] (bool allowed) of pixels at the specular peak of the reflector pass, whose light
    is ``specular_light`` (3,); those pixels are pulled toward the half vector with weight μ4.
    mu: (μ1, μ2, μ3, μ4) of eq. (2). levels: pyramid levels (default: down to a shorter edge of
    COARSEST_EDGE px). iterations: cap of sweeps per level; a level stops early when the mean
    update |δp| + |δq| falls below ``tolerance``. gloss: optional (σ, k) (scalars or (H, W) maps,
    σ in radians, k in pixel units) of the lamp's own specular lobe, which then enters R(p, q)
    (:func:`glossy_reflectance_map`) instead of the highlight exclusion. start: optional (p, q)
    (H, W) sheet-frame gradients to start from (a coarser solution upsampled: a band of a large
    sheet, :mod:`glossscan_core.reconstruct.tiles`); the pyramid then has ``levels`` levels
    (default 1), its coarsest starting from ``start`` reduced to it. hold: optional (H, W) bool,
    with ``start``: pixels whose gradients stay at ``start`` at every level (a band's edges that
    lie inside the sheet, which a free border would let drift).

    Memory: the whole image at once, since SFS is global; peak ≈ 390 bytes per pixel (measured
    with tracemalloc at 384² px, float64 work maps). Time ≈ 0.14 ms per pixel at the defaults.
    """
    image = np.asarray(image, dtype=np.float32)
    i_grey = grey(image) if image.ndim == 3 else image
    h, w = i_grey.shape
    light = np.asarray(light, dtype=np.float64)
    if light.shape != (3,) or not np.isfinite(light).all() or light[2] <= 0:
        raise SFSInputError(f"the light must be a unit 3-vector above the sheet (s_z > 0), got {light.tolist()}")
    light = light / np.linalg.norm(light)
    rho = _grey_map(albedo, (h, w))
    if not np.all(np.isfinite(rho)) or rho.min() <= 0:
        raise SFSInputError("the albedo must be positive and finite everywhere; estimate it first "
                            "(albedo.histogram_peak_albedo)")
    if len(mu) != 4 or min(mu) < 0 or mu[2] <= 0:
        raise SFSInputError(f"mu must be four weights (μ1, μ2, μ3, μ4) ≥ 0 with μ3 > 0, got {tuple(mu)}")
    raw = np.nan_to_num(i_grey / rho).astype(np.float64)
    irr = np.clip(raw, 0.0, 1.0)
    # A Lambertian pixel reads at most ρ: brighter ones hold a highlight of the lamp (the 45°
    # passes of glossy, bumpy sheets do); they and a rim around them leave the data terms.
    use = raw <= 1.0 + highlight_margin
    if valid is not None:
        use &= np.asarray(valid, bool)
    if gloss is not None:
        # the lamp's lobe is in the model: only pixels brighter than any model allows leave the data
        g_sigma = np.broadcast_to(np.asarray(gloss[0], dtype=np.float64), (h, w))
        g_c = np.broadcast_to(np.asarray(gloss[1], dtype=np.float64), (h, w)) / rho
        irr = np.clip(raw, 0.0, None)
        use = np.isfinite(raw) if valid is None else np.isfinite(raw) & np.asarray(valid, bool)
    elif highlight_dilation > 0:
        use = ~binary_dilation(~use, iterations=int(highlight_dilation))
    use = use.astype(np.float64)

    if specular_mask is not None:
        if specular_light is None:
            raise SFSInputError("specular_mask needs specular_light, the direction of the reflector pass")
        s_weight = np.clip(np.asarray(specular_mask, dtype=np.float64), 0.0, 1.0)
        hv = half_vector(np.asarray(specular_light, dtype=np.float64))
        ps, qs = -hv[0] / hv[2], hv[1] / hv[2]            # n ∝ (−p, q_r, 1) equal to h
    else:
        s_weight, ps, qs = np.zeros((h, w)), 0.0, 0.0

    if start is not None:
        start = tuple(np.asarray(v, dtype=np.float64) for v in start)
        if any(v.shape != (h, w) or not np.isfinite(v).all() for v in start):
            raise SFSInputError(f"the start gradients must be two finite {h}×{w} maps (p, q)")
        if hold is not None and np.shape(hold) != (h, w):
            raise SFSInputError(f"the held pixels must be a {h}×{w} mask, got {np.shape(hold)}")
        levels = 1 if levels is None else levels
    elif hold is not None:
        raise SFSInputError("held pixels keep the start gradients: give start=(p, q) with hold")
    elif levels is None:
        levels = 1
        while min(h, w) / 2 ** levels >= COARSEST_EDGE:
            levels += 1
    pyramid = [(irr, s_weight, use) + ((g_sigma, g_c) if gloss is not None else ())
               + ((start[0], -start[1], np.asarray(hold if hold is not None else np.zeros((h, w)), np.float64))
                  if start is not None else ())]
    for _ in range(levels - 1):
        pyramid.append(tuple(_down(x) for x in pyramid[-1]))
    p = qr = z = None
    done = []
    for lev_irr, lev_s, lev_use, *lev_rest in reversed(pyramid):
        shape = lev_irr.shape
        lev_gloss = lev_rest[:2] if gloss is not None else ()
        lev_hold = None
        if start is not None:
            lev_hold = lev_rest[-1] > 0.5
            lev_hold = lev_hold if lev_hold.any() else None
        if p is None and start is not None:
            p, qr = lev_rest[-3].copy(), lev_rest[-2].copy()
            z = integrate_forward(p, qr)
        elif p is None:
            p, qr, z = np.zeros(shape), np.zeros(shape), np.zeros(shape)
        else:
            p, qr, z = _up(p, shape), _up(qr, shape), 2.0 * _up(z, shape)
        if lev_hold is not None:                 # the held pixels take the start at this level
            p[lev_hold], qr[lev_hold] = lev_rest[-3][lev_hold], lev_rest[-2][lev_hold]
        p, qr, z, n = _sweeps(lev_irr, light, p, qr, z, lev_s, ps, qs, mu, iterations, tolerance, z_step,
                              lev_use, tuple(lev_gloss) if lev_gloss else None, lev_hold)
        done.append(n)
    q = -qr
    normal = normals_from_gradients(p.astype(np.float32), q.astype(np.float32))
    r, _, _ = reflectance_map(p, qr, light) if gloss is None else glossy_reflectance_map(p, qr, light, g_sigma, g_c)
    z = z - np.median(z)
    return SFSResult(normal=normal, height=z.astype(np.float32), p=p.astype(np.float32), q=q.astype(np.float32),
                     brightness_rms=float(np.sqrt(np.mean(((r - irr) ** 2)[use > 0]))), iterations=done,
                     specular_pixels=int((s_weight > 0).sum()), excluded_pixels=int((use == 0).sum()))
