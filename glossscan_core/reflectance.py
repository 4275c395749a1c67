"""The reflection model shared by the estimators and the forward renderer.

A pixel is the sum of a Lambertian term and the simplified Torrance–Sparrow lobe of
the paper (§3.3, eq. 1), in the pixel units of docs/conventions.md::

    I = ρ·max(0, n·s) + k·exp(−α²/(2σ²)) / cos θ        (lobe only where n·s > 0)

α: angle between n and the half vector of s and the viewer +z; θ: angle between n and
+z; σ in radians; k in pixel units. The specular term has the light's colour (white):
the dichromatic model of the paper's §3.3.

The lobe is evaluated here only (:func:`lobe`, :func:`lobe_from_cos`, :func:`lobe_gradient`),
and every fit bounds σ and k, and the albedo from below, by the constants below.
"""
import numpy as np

from .geometry import dot, half_vector

#: cos θ clamp and the least a fitted sample has: seen from +z, a facet tilted past 80° is not resolved
MIN_COS_THETA = float(np.cos(np.radians(80.0)))
#: narrowest σ (rad) fitted or evaluated: 0.6°, finer than the angular spacing of any pass's samples
SIGMA_MIN = 0.01
#: broadest σ (rad) fitted: over the reflector's α of a few tenths a broader lobe is flat, i.e. albedo
#: (measured: a misregistered crumple fitted σ 2.4 and relit at 8 dB; the broadest true lobe is 0.57)
SIGMA_MAX = 1.0
#: faintest k (pixel units) a fit returns: below one 16-bit code (1.5e-5); the floor of fits in log k
K_MIN = 1e-6
#: brightest k a fit returns: 10× white, far above a scan's full scale (≈ 2× white at exposure 0.5)
K_MAX = 10.0
#: least albedo (diffuse reflectance) any fit returns: a surface reflects no negative light. Where the
#: albedo is eliminated in closed form the least squares of ρ alone under this bound is the unbounded
#: one clamped to it (the region's joint fit where its unbounded fit goes negative,
#: :func:`glossscan_core.gloss.fit.fit_region_model`; the per-pixel fits clip). Without it a broad,
#: strong lobe less a negative Lambert term can mimic a lobe that eq. (1) does not describe exactly
#: (measured on a Cycles bump sheet, true σ 0.38, k 1.16, ρ 0.29: σ 0.45, k 5.5, ρ −4.1 at every
#: pixel and normals 3.2° off; with the bound σ 0.37, k 1.38, ρ ≥ 0 and 0.39°)
ALBEDO_MIN = 0.0
#: a lobe below this (pixel units, 1 = the white reference) leaves a pixel's albedo as evidence of its
#: material: a third of the colour segmentation's tolerance (4 ΔE*ab ≈ 0.033 in ρ at L* 50).
#: Absolute, not relative to ρ, so that a dark material's flat parts, where no lobe shows, count
NEGLIGIBLE_LOBE = 0.01
#: σ reported with k = 0, the one meaning of matte (no measurable lobe): the broadest, SIGMA_MAX
MATTE_SIGMA = SIGMA_MAX


def lobe(alpha, cos_theta, sigma, k):
    """Eq. (1), k·exp(−α²/(2σ²))/cos θ: α (rad), cos θ clamped at MIN_COS_THETA, σ (rad) at SIGMA_MIN.

    Arrays broadcast; the result has their dtype (float32 in, float32 out).
    """
    sigma = np.maximum(sigma, SIGMA_MIN)
    return k * np.exp(-np.square(alpha) / (2 * np.square(sigma))) / np.maximum(cos_theta, MIN_COS_THETA)


def lobe_from_cos(cos_alpha, cos_theta, sigma, k):
    """Eq. (1) from cos α (clipped to [−1, 1]) and cos θ, as :func:`lobe`."""
    return lobe(np.arccos(np.clip(cos_alpha, -1.0, 1.0)), cos_theta, sigma, k)


def lobe_gradient(cos_alpha, cos_theta, sigma, k):
    """Eq. (1) and its partial derivatives: (I_s, ∂I_s/∂cos α, ∂I_s/∂cos θ), as :func:`lobe_from_cos`.

    ∂I_s/∂cos α = I_s·α/(σ² sin α) (→ I_s/σ² at α = 0); ∂I_s/∂cos θ = −I_s/cos θ, 0 where clamped.
    """
    cos_alpha = np.clip(cos_alpha, -1.0, 1.0)
    alpha = np.arccos(cos_alpha)
    value = lobe(alpha, cos_theta, sigma, k)
    sin_a = np.sqrt(1.0 - np.square(cos_alpha))
    ratio = np.where(sin_a > 1e-6, alpha / np.maximum(sin_a, 1e-12), 1.0)     # α / sin α → 1 at α = 0
    d_cos_alpha = value * ratio / np.square(np.maximum(sigma, SIGMA_MIN))
    d_cos_theta = np.where(cos_theta > MIN_COS_THETA, -value / np.maximum(cos_theta, MIN_COS_THETA), 0.0)
    return value, d_cos_alpha, d_cos_theta


def lambert(albedo, normal, light):
    """ρ·max(0, n·s): albedo (..., C) or (...), normal (..., 3), light (3,). float32."""
    shading = np.maximum(dot(normal, light), 0.0)
    if np.ndim(albedo) == np.ndim(shading) + 1:
        shading = shading[..., None]
    return (albedo * shading).astype(np.float32)


def lobe_angles(normal, light):
    """(α, cos θ) per pixel for unit normals (..., 3) and one light (3,)."""
    h = half_vector(light).astype(np.float32)
    cos_alpha = np.clip(dot(normal, h), -1.0, 1.0)
    return np.arccos(cos_alpha), normal[..., 2]


def torrance_sparrow(normal, light, sigma, k):
    """The lobe of eq. (1) for unit normals (..., 3) under one light (3,), zero where n·s ≤ 0; float32."""
    alpha, cos_theta = lobe_angles(normal, light)
    return np.where(dot(normal, light) > 0, lobe(alpha, cos_theta, sigma, k), 0.0).astype(np.float32)


def render(albedo, normal, light, sigma=None, k=None, intensity=1.0):
    """Forward render one pass under a directional ``light`` (3,): (H, W, C) float32.

    ``sigma`` and ``k`` are maps (H, W) or scalars; omit them for a matte sheet. The
    specular term is added to every colour channel (dichromatic model, white light).
    """
    image = lambert(albedo, normal, light)
    if image.ndim == 2:
        image = image[..., None]
    if sigma is not None and k is not None:
        image = image + torrance_sparrow(normal, light, sigma, k)[..., None]
    return (intensity * image).astype(np.float32)
