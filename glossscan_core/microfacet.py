"""From the simplified Torrance–Sparrow lobe (σ, k) to Blender's Principled BSDF, and back; and to
the Glossy BSDF (Beckmann) that the Cycles scanner's ``glossy`` sheets are made of.

The core reports gloss as the paper's lobe (§3.3, eq. 1; docs/conventions.md)::

    I_s = k · exp(−α²/(2σ²)) / cos θ        (pixel units: a Lambertian of albedo ρ reads ρ·cos θ)

Blender's Principled BSDF (GGX distribution, Cycles) has a roughness r, a microfacet width
a = r², and a normal-incidence reflectance F0 = ((IOR−1)/(IOR+1))² · 2 · level, which for the
default IOR 1.5 is F0 = 0.08 · level (docs/conventions.md, Blender facts). Lit by a sun of strength π (irradiance π,
the scale of §3) and seen from +z, its specular radiance is

    L_s = π · F·G·D(α) / (4 · cos θ),   D(α) = a² / (π cos⁴α (a² + tan²α)²),

so it has the same 1/cos θ as the lobe. Derivation: near the peak (1 + tan²α/a²)⁻² ≈
exp(−2α²/a²), which matches exp(−α²/(2σ²)) for a = 2σ, and the peak L_s(0) = F0/(4a²) matches k
for F0 = 4a²k = 16σ²k. GGX has far heavier tails than the Gaussian, so a least-squares fit of
the lobe to a GGX highlight gives a wider σ than the curvature match; the constants used here
are therefore fitted to Cycles renders (``render_scripts/fit_principled_mapping.py``: black
Principled plane, grid of known normals through a Normal Map node, one sun of strength π at
the reflector's 85°, lobe fitted per render, r ∈ [0.2, 0.6], level ∈ [0.1, 2])::

    a = C_A · σ^P_A            F0 = C_F · σ^P_F · k

measured k ∝ level exactly and σ independent of level. The fitted range is σ ∈ [0.027, 0.27]
rad; outside it the power laws are extrapolated, r is clipped to [0, 1] and F0 below 1.

The Principled dielectric layer also dims the diffuse base by T = 1 − C_T·F0 (measured on a
flat plane), which :func:`base_color_from_albedo` undoes so that Base Color reproduces ρ.
"""
import numpy as np

#: fitted by ``python render_scripts/fit_principled_mapping.py`` (bpy 5.0.1 Cycles, GGX,
#: 96² px, 4 samples); lobe fits have rms/peak residual 0.5 % (r = 0.2) to 4 % (r = 0.6).
C_A = 1.2629
P_A = 0.9455
C_F = 8.0340
P_F = 1.9154
C_T = 1.0095

#: F0 of the default Principled IOR 1.5 at Specular IOR Level 0.5: ((1.5−1)/(1.5+1))² = 0.04.
F0_IOR_1_5 = 0.04
#: largest F0 the mapping returns (F0 → 1 is a perfect mirror, no dielectric IOR).
F0_MAX = 0.95
#: σ range (rad) over which the constants were fitted.
FITTED_SIGMA_RANGE = (0.027, 0.27)
#: the Principled BSDF distribution the constants hold for.
DISTRIBUTION = "GGX"


def principled_from_torrance_sparrow(sigma, k):
    """(roughness, specular_ior_level) of the Principled BSDF (GGX, IOR 1.5) for σ (rad), k.

    Arrays or scalars; returns float32 arrays of the broadcast shape. σ ≤ 0 gives roughness 0.
    """
    sigma = np.maximum(np.asarray(sigma, dtype=np.float64), 0.0)
    k = np.maximum(np.asarray(k, dtype=np.float64), 0.0)
    a = C_A * sigma**P_A
    roughness = np.clip(np.sqrt(a), 0.0, 1.0)
    f0 = np.minimum(C_F * sigma**P_F * k, F0_MAX)
    level = f0 / (2.0 * F0_IOR_1_5)
    return roughness.astype(np.float32), level.astype(np.float32)


def torrance_sparrow_from_principled(roughness, specular_ior_level):
    """(σ rad, k): the inverse of :func:`principled_from_torrance_sparrow` (unclipped inputs)."""
    roughness = np.maximum(np.asarray(roughness, dtype=np.float64), 0.0)
    f0 = 2.0 * F0_IOR_1_5 * np.maximum(np.asarray(specular_ior_level, dtype=np.float64), 0.0)
    sigma = (roughness**2 / C_A) ** (1.0 / P_A)
    with np.errstate(divide="ignore", invalid="ignore"):
        k = np.where(sigma > 0, f0 / (C_F * np.maximum(sigma, 1e-30) ** P_F), 0.0)
    return sigma.astype(np.float32), k.astype(np.float32)


def diffuse_transmission(specular_ior_level):
    """T = 1 − C_T·F0: how much the Principled specular layer dims the diffuse base."""
    f0 = 2.0 * F0_IOR_1_5 * np.asarray(specular_ior_level, dtype=np.float64)
    return np.clip(1.0 - C_T * f0, 0.05, 1.0)


def base_color_from_albedo(albedo, specular_ior_level):
    """Base Color (..., C) that makes the Principled diffuse read the albedo ρ (..., C).

    ``specular_ior_level`` (...) per pixel or a scalar; the result is clipped to [0, 1].
    """
    t = diffuse_transmission(specular_ior_level)
    albedo = np.asarray(albedo, dtype=np.float64)
    if np.ndim(t) == albedo.ndim - 1:
        t = t[..., None]
    return np.clip(albedo / t, 0.0, 1.0).astype(np.float32)


def glossy_from_torrance_sparrow(sigma, k):
    """(roughness r, colour c) of a Cycles Glossy BSDF (Beckmann) whose lobe is k·exp(−α²/2σ²)/cos θ.

    Cycles' Beckmann lobe under a sun of strength π, seen along +z, is
    c·G·exp(−tan²α/a²)/(4a²·cos⁴α·cos θ) with a = r²; for small α (tan α ≈ α, cos α ≈ 1,
    G ≈ 1) that is eq. (1) with σ = a/√2 and k = c/(4a²) = c/(8σ²). At large α it departs from
    eq. (1), which is why the Cycles scanner measures its truth goniometrically
    (``cycles_sheets.gonio_result``) rather than taking it from here. float64 arrays.
    """
    sigma = np.asarray(sigma, dtype=np.float64)
    a = np.sqrt(2.0) * sigma
    return np.sqrt(a), 8.0 * sigma**2 * np.asarray(k, dtype=np.float64)
