"""The reflection model shared by the estimators and the forward renderer.

A pixel is the sum of a Lambertian term and the simplified Torrance–Sparrow lobe of
the paper (§3.3, eq. 1), in the pixel units of docs/conventions.md::

    I = ρ·max(0, n·s) + k·exp(−α²/(2σ²)) / cos θ        (lobe only where n·s > 0)

α: angle between n and the half vector of s and the viewer +z; θ: angle between n and
+z; σ in radians; k in pixel units. The specular term has the light's colour (white):
the dichromatic model of the paper's §3.3.
"""
import numpy as np

from .geometry import dot, half_vector

MIN_COS_THETA = 1e-3
#: a lobe below this (pixel units, 1 = the white reference) leaves a pixel's albedo as evidence of its
#: material: a third of the colour segmentation's tolerance (4 ΔE*ab ≈ 0.033 in ρ at L* 50).
#: Absolute, not relative to ρ, so that a dark material's flat parts, where no lobe shows, count
NEGLIGIBLE_LOBE = 0.01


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
    """Simplified Torrance–Sparrow lobe k·exp(−α²/(2σ²))/cos θ (paper §3.3, eq. 1), float32.

    Zero where the light is behind the surface (n·s ≤ 0); cos θ is clamped at 1e-3.
    """
    alpha, cos_theta = lobe_angles(normal, light)
    lit = dot(normal, light) > 0
    sigma = np.maximum(sigma, 1e-6)
    value = k * np.exp(-(alpha**2) / (2.0 * sigma**2)) / np.maximum(cos_theta, MIN_COS_THETA)
    return np.where(lit, value, 0.0).astype(np.float32)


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
