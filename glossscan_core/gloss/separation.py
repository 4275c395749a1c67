"""Specular separation by the dichromatic reflection model (paper §3.3).

The reflector pass holds a diffuse and a specular component. With the albedo ρ and the
normal n already known, the diffuse part is the Lambertian prediction ρ·max(0, n·s), and
what remains is the specular component. Under white (calibrated) light the specular part
is the same in every channel, so the channels are averaged.
"""
from dataclasses import dataclass

import numpy as np

from ..reflectance import lambert


@dataclass
class SpecularComponent:
    specular: np.ndarray   # (H, W) float32, pixel units, clipped at 0
    residual: np.ndarray   # (H, W) float32: the signed residual, unbiased for model fits
    above_floor: np.ndarray  # (H, W) bool: specular > noise floor (usable by the log-linear fit)
    noise_sigma: float     # estimated noise of the residual, pixel units
    noise_floor: float     # the threshold used, pixel units


def estimate_noise(residual, valid=None, max_samples=2_000_000):
    """Noise σ of a residual whose noise-free part is ≥ 0, from its negative values.

    The specular component is non-negative, so negative residuals are noise alone
    (half-normal) plus, where the normals are off, model error; the median of |r| over
    r < 0 is 0.6745·σ for half-normal noise and is not pulled up by a few large errors.
    Large maps are sampled on a regular stride of at most ``max_samples`` pixels (the
    median of two million values is within ~0.1 % of the full one).
    """
    r = np.asarray(residual).ravel()
    step = max(1, r.size // max_samples)
    r = r[::step]
    if valid is not None:
        r = r[np.asarray(valid).ravel()[::step]]
    neg = r[r < 0]
    if neg.size < 16:
        return 0.0
    return float(np.median(-neg.astype(np.float64)) / 0.6745)


def specular_residual(image, albedo, normal, light):
    """Signed residual of a pass after the Lambertian prediction, averaged over channels (H, W)."""
    image = np.asarray(image, dtype=np.float32)
    return (image - lambert(albedo, normal, light)).mean(axis=-1).astype(np.float32)


def specular_from_residual(residual, valid=None, noise_floor=None, floor_sigmas=3.0):
    """The specular component from a residual map (H, W): see :func:`separate_specular`.

    A float32 ``residual`` is zeroed in place where not ``valid`` and becomes the component's
    ``residual`` (no copy of a full-size map).
    """
    if valid is None:
        valid = np.ones(residual.shape, bool)
    sigma = estimate_noise(residual, valid)
    floor = float(noise_floor) if noise_floor is not None else max(floor_sigmas * sigma, 1e-4)
    residual = np.asarray(residual, np.float32)
    residual[~valid] = 0.0        # in place: the caller's residual map becomes the component's
    specular = np.maximum(residual, 0.0)
    return SpecularComponent(specular, residual, valid & (specular > floor), sigma, floor)


def separate_specular(image, albedo, normal, light, valid=None, noise_floor=None, floor_sigmas=3.0):
    """Specular component of a pass: image − ρ·max(0, n·s), averaged over channels.

    image, albedo: (H, W, C); normal: (H, W, 3); light: (3,) direction of the reflector.
    valid: (H, W) bool of usable pixels (not clipped). ``noise_floor`` (pixel units) below
    which the specular counts as absent; by default ``floor_sigmas`` × the noise estimated
    from the negative residuals, and at least 1e-4.
    """
    return specular_from_residual(specular_residual(image, albedo, normal, light), valid,
                                  noise_floor, floor_sigmas)


def region_noise(residual, valid, labels, n_regions, global_sigma=0.0, floor_sigmas=3.0, max_samples=2_000_000):
    """Per region: (noise σ (n_regions,), floor (n_regions,)), pixel units, from pixel-to-pixel differences.

    ``residual`` (H, W): the signed specular residual; ``valid`` (H, W) bool; ``labels`` (H, W) int.
    The negative residuals that :func:`estimate_noise` reads hold, besides the noise, the model
    error of normals and albedo that are off, and that error is larger than the noise on Cycles
    renders: on a print (three-light, 256 px) it gave 0.0197 sheet-wide (from the glossy ink) and
    0.0082 on a forward-model paper with steep bumps, so a floor of 3σ lay above every pixel of a
    near-matte paper (mean specular 0.011) and the paper came out matte. Model error is smooth
    from pixel to pixel, noise is not: σ here is the median absolute difference of horizontally
    adjacent pixels of the same region, / (0.6745·√2) (the MAD estimate, Donoho & Johnstone 1994),
    on a regular stride of rows giving at most ``max_samples`` pairs. A region with fewer than 16
    pairs takes ``global_sigma``. The floor is ``floor_sigmas``·σ, at least 1e-4.
    """
    residual = np.asarray(residual)
    h, w = residual.shape
    step = max(1, (h * max(w - 1, 1)) // max_samples)
    r = residual[::step].astype(np.float32)
    lab = np.asarray(labels)[::step]
    ok = np.asarray(valid)[::step]
    pair = ok[:, 1:] & ok[:, :-1] & (lab[:, 1:] == lab[:, :-1])
    diff = np.abs(r[:, 1:] - r[:, :-1])[pair]
    which = lab[:, 1:][pair]
    sigma = np.full(n_regions, float(global_sigma))
    for region in range(n_regions):
        d = diff[which == region]
        if d.size >= 16:
            sigma[region] = float(np.median(d)) / (0.6745 * np.sqrt(2.0))
    return sigma, np.maximum(floor_sigmas * sigma, 1e-4)
