"""Photometric stereo for N ≥ 3 non-coplanar directional lights (paper §4.2, generalised).

The paper's eq. (4), x = nᵀS, is solved per pixel in the least-squares sense for
g = ρ·n over the samples that are valid there (not clipped, not rejected), so that
``n = g/|g|`` and the grey albedo is ``|g|``. Colour albedo is then fitted per channel
with the normal held fixed: ρ_c = Σ x_c (n·s) / Σ (n·s)².
"""
from dataclasses import dataclass

import numpy as np

from .errors import CoplanarLightsError, TooFewPassesError

#: Ratio of the smallest to the largest singular value of the light matrix below which the
#: directions count as coplanar (one normal component cannot be seen).
COPLANAR_TOLERANCE = 0.02


@dataclass
class PhotometricStereoResult:
    """Per-pixel output; images are float32 (H, W, …)."""

    normal: np.ndarray      # (H, W, 3) unit, sheet frame
    albedo: np.ndarray      # (H, W, C) diffuse reflectance ρ per channel
    residual: np.ndarray    # (H, W) RMS of grey − ρ·n·s over the samples used, pixel units
    confidence: np.ndarray  # (H, W) in [0, 1]: light-geometry conditioning × fraction of signal explained
    samples: np.ndarray     # (H, W) int: number of samples used
    unsolved: np.ndarray    # (H, W) bool: fewer than three non-coplanar samples; normal set to +z


def light_conditioning(lights):
    """σ_min/σ_max of the (N, 3) light matrix: 0 for coplanar, 1 for an orthogonal triple."""
    lights = np.asarray(lights, dtype=float)
    if len(lights) < 3:
        return 0.0
    s = np.linalg.svd(lights, compute_uv=False)
    return float(s[2] / s[0])


def check_lights(lights, tolerance=COPLANAR_TOLERANCE):
    """Raise unless ``lights`` (N, 3) allow photometric stereo: N ≥ 3 and not coplanar."""
    lights = np.asarray(lights, dtype=float)
    if len(lights) < 3:
        raise TooFewPassesError(
            f"photometric stereo needs at least 3 lamp (diffuse) passes, the session has {len(lights)}; "
            "add passes under other lights")
    c = light_conditioning(lights)
    if c < tolerance:
        raise CoplanarLightsError(
            f"the {len(lights)} light directions lie in one plane (conditioning {c:.4f} < {tolerance}): "
            "one component of the normal is invisible to photometric stereo. This is the case on a scanner "
            "whose lamps are all parallel to the scan axis; add a pass with the sheet rotated by 90° or a "
            "point light off that plane, or use a one/two-lamp method")


def grey(images):
    """Mean over colour channels: (…, C) → (…)."""
    return images.mean(axis=-1)


def _solve_by_pattern(intensity, lights, valid):
    """Least-squares g = ρn per pixel, grouping pixels that share a validity pattern.

    intensity (N, P), lights (N, 3), valid (N, P) → g (P, 3), conditioning (P,), ok (P,).
    Exact per pixel; cost is one pseudo-inverse per distinct pattern (≤ 2^N, few in practice).
    """
    n, p = intensity.shape
    weights = (1 << np.arange(n, dtype=np.int64))
    code = weights @ valid.astype(np.int64)
    g = np.zeros((p, 3), np.float32)
    conditioning = np.zeros(p, np.float32)
    for c in np.unique(code):
        used = (c >> np.arange(n)) & 1 == 1
        if used.sum() < 3:
            continue
        cond = light_conditioning(lights[used])
        if cond < COPLANAR_TOLERANCE:
            continue
        pix = code == c
        pinv = np.linalg.pinv(lights[used]).astype(np.float32)   # (3, n_used)
        g[pix] = (pinv @ intensity[used][:, pix]).T
        conditioning[pix] = cond
    return g, conditioning, conditioning > 0


def least_squares(images, lights, valid=None):
    """Least-squares photometric stereo (paper §4.2 eq. 4, N ≥ 3 lights), vectorised.

    images: (N, H, W, C) float32 in the pixel units of DESIGN.md §3; lights: (N, 3) unit
    vectors toward the lights; valid: (N, H, W) bool, False for samples to leave out
    (clipped, shadowed). Raises CoplanarLightsError / TooFewPassesError for an unusable
    light set. Pixels with fewer than three non-coplanar valid samples are ``unsolved``.
    """
    lights = np.asarray(lights, dtype=np.float64)
    check_lights(lights)
    images = np.asarray(images, dtype=np.float32)
    n, h, w, ch = images.shape
    if valid is None:
        valid = np.ones((n, h, w), bool)
    x = grey(images).reshape(n, -1)
    v = valid.reshape(n, -1)
    g, conditioning, ok = _solve_by_pattern(x, lights, v)
    return _finish(images, lights, v, g, conditioning, ok, (h, w))


def _finish(images, lights, valid, g, conditioning, ok, shape):
    """Normals, colour albedo, residual and confidence from g = ρn (flattened pixels)."""
    n, h, w, ch = images.shape
    rho = np.linalg.norm(g, axis=1)
    ok = ok & (rho > 1e-8)
    normal = np.zeros_like(g)
    normal[:, 2] = 1.0
    normal[ok] = g[ok] / rho[ok, None]
    shading = (lights.astype(np.float32) @ normal.T) * valid        # (N, P), 0 where unused
    shading = np.maximum(shading, 0.0)
    flat = images.reshape(n, -1, ch)
    num = np.einsum("np,npc->pc", shading, flat)
    den = np.einsum("np,np->p", shading, shading)
    albedo = num / np.maximum(den, 1e-12)[:, None]
    x = grey(flat)
    count = valid.sum(axis=0)
    resid = (x - rho[None, :] * shading) * valid
    rms = np.sqrt((resid**2).sum(axis=0) / np.maximum(count, 1))
    signal = (np.abs(x) * valid).sum(axis=0) / np.maximum(count, 1)
    explained = np.clip(1.0 - rms / np.maximum(signal, 1e-8), 0.0, 1.0)
    confidence = np.where(ok, conditioning * explained, 0.0)
    return PhotometricStereoResult(
        normal=normal.reshape(h, w, 3).astype(np.float32),
        albedo=np.where(ok[:, None], albedo, 0.0).reshape(h, w, ch).astype(np.float32),
        residual=np.where(ok, rms, np.nan).reshape(h, w).astype(np.float32),
        confidence=confidence.reshape(h, w).astype(np.float32),
        samples=count.reshape(h, w).astype(np.int32),
        unsolved=~ok.reshape(h, w),
    )
