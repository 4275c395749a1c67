"""Photometric stereo for N ≥ 3 non-coplanar directional lights (paper §4.2, generalised).

The paper's eq. (4), x = nᵀS, is solved per pixel in the least-squares sense for
g = ρ·n over the samples that are valid there (not clipped, not rejected), so that
``n = g/|g|`` and the grey albedo is ``|g|``. Colour albedo is then fitted per channel
with the normal held fixed: ρ_c = Σ x_c (n·s) / Σ (n·s)².
"""
from dataclasses import dataclass

import numpy as np

from ..errors import CoplanarLightsError, TooFewPassesError
from ..parallel import available_threads, map_chunks
from .lambert_pixels import least_squares_pixels
from .robust_irls import robust_pixels

#: pixels per band that the solvers hand to one thread.
BAND_PIXELS = 1 << 17
#: at most this many pixels of a band go to one thread at a time (least squares)
CHUNK_PIXELS = 16384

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
    """Mean over colour channels: (…, C) → (…), float32 (summed channel by channel: faster than mean)."""
    total = images[..., 0].astype(np.float32)
    for c in range(1, images.shape[-1]):
        total = total + images[..., c]
    return total / np.float32(images.shape[-1]) if images.shape[-1] > 1 else total


def least_squares(images, lights, valid=None):
    """Least-squares photometric stereo (paper §4.2 eq. 4, N ≥ 3 lights), compiled per pixel.

    images: (N, H, W, C) float32 in the pixel units of docs/conventions.md; lights: (N, 3) unit
    vectors toward the lights; valid: (N, H, W) bool, False for samples to leave out
    (clipped, shadowed). Raises CoplanarLightsError / TooFewPassesError for an unusable
    light set. Pixels with fewer than three non-coplanar valid samples are ``unsolved``. Each
    pixel's g = ρn solves the normal equations of its valid samples (:mod:`.lambert_pixels`), in
    pixel chunks on every core.
    """
    lights = np.ascontiguousarray(lights, dtype=np.float64)
    check_lights(lights)
    return _by_bands(_least_squares, images, lights, valid)


def _least_squares(images, lights, valid):
    n, h, w, ch = images.shape
    pixels = images.reshape(n, -1, ch)
    has_valid = valid is not None
    v = valid.reshape(n, -1) if has_valid else np.ones((1, 1), bool)      # every sample valid: not read
    out = _outputs(h * w, ch)

    def part(span):
        least_squares_pixels(pixels, v, has_valid, lights, span.start, span.stop, COPLANAR_TOLERANCE, *out)

    map_chunks(part, h * w, _chunk_size(h * w, CHUNK_PIXELS))
    return _result(out, h, w)


def _by_bands(solve, images, lights, valid, **options):
    """Run ``solve(images, lights, valid, **options)`` on row bands in parallel; one result.
    ``valid`` None (every sample valid) is handed on as None."""
    images = np.asarray(images, dtype=np.float32)
    n, h, w, ch = images.shape
    if h * w <= BAND_PIXELS:
        return solve(images, lights, valid, **options)
    out = PhotometricStereoResult(
        normal=np.empty((h, w, 3), np.float32), albedo=np.empty((h, w, ch), np.float32),
        residual=np.empty((h, w), np.float32), confidence=np.empty((h, w), np.float32),
        samples=np.empty((h, w), np.int32), unsolved=np.empty((h, w), bool))

    def band(rows):
        part = solve(images[:, rows], lights, None if valid is None else valid[:, rows], **options)
        for field in vars(out):
            getattr(out, field)[rows] = getattr(part, field)

    map_chunks(band, h, max(1, BAND_PIXELS // w))
    return out


def _outputs(p, ch):
    """Empty per-pixel outputs of the compiled solvers: normal, albedo, residual, confidence, samples, unsolved."""
    return (np.empty((p, 3), np.float32), np.empty((p, ch), np.float32), np.empty(p, np.float32),
            np.empty(p, np.float32), np.empty(p, np.int32), np.empty(p, bool))


def _result(out, h, w):
    normal, albedo, residual, confidence, samples, unsolved = out
    return PhotometricStereoResult(normal=normal.reshape(h, w, 3), albedo=albedo.reshape(h, w, -1),
                                   residual=residual.reshape(h, w), confidence=confidence.reshape(h, w),
                                   samples=samples.reshape(h, w), unsolved=unsolved.reshape(h, w))


def _chunk_size(p, largest):
    """Pixels per chunk: a few chunks per thread (so that one slow chunk does not hold up the rest),
    at most ``largest``, at least 256."""
    return max(256, min(int(largest), -(-p // (4 * available_threads()))))


def robust(images, lights, valid=None, dark_fraction=0.2, bright_fraction=0.2, shadow_cos=0.1, cutoff=3.0,
           max_iterations=20, tolerance_deg=1e-3, chunk=32768):
    """Photometric stereo that rejects shadowed and specular samples per pixel (N ≥ 4 lights).

    1. Start: per pixel, least squares over the valid samples left after dropping the darkest
       ``dark_fraction`` (shadows) and brightest ``bright_fraction`` (highlights) by rank, at least
       the brightest one where more than three samples are left
       (ranked-intensity photometric stereo; Coleman & Jain 1982, Barsky & Petrou 2003).
    2. Iteratively reweighted least squares (Tukey's biweight; cf. Wu et al. 2010, Ikehata et
       al. 2012, who treat non-Lambertian samples as sparse outliers): a sample is in attached
       shadow where the predicted n·s ≤ ``shadow_cos``; the others get the weight
       (1 − (r/(c·s))²)² for |r| < c·s, else 0, with r the residual, c = ``cutoff`` and s =
       1.4826·MAD of r over the lit samples (a 50 %-breakdown scale that cannot collapse onto
       the inliers). Repeated until no normal moves more than ``tolerance_deg`` or
       ``max_iterations``. A pixel whose reweighted system turns degenerate keeps its last fit.

    Same arguments and result as :func:`least_squares`; ``samples`` counts the inliers. On
    DiLiGenT (all 96 lights) it gives ball 2.0°, bear 6.0° (benchmarks/diligent.py). Each pixel is
    fitted by compiled code (:mod:`.robust_irls`), each one until its own normal settles; the pixels
    go to the threads in chunks of at most ``chunk``.
    """
    lights = np.ascontiguousarray(lights, dtype=np.float64)
    check_lights(lights)
    return _by_bands(_robust, images, lights, valid, dark_fraction=dark_fraction,
                     bright_fraction=bright_fraction, shadow_cos=shadow_cos, cutoff=cutoff,
                     max_iterations=max_iterations, tolerance_deg=tolerance_deg, chunk=chunk)


def _robust(images, lights, valid, dark_fraction, bright_fraction, shadow_cos, cutoff, max_iterations,
            tolerance_deg, chunk):
    n, h, w, ch = images.shape
    p = h * w
    pixels = images.reshape(n, -1, ch)
    has_valid = valid is not None
    v = valid.reshape(n, -1) if has_valid else np.ones((1, 1), bool)      # every sample valid: not read
    out = _outputs(p, ch)
    options = (float(dark_fraction), float(bright_fraction), float(shadow_cos), float(cutoff), int(max_iterations),
               float(np.cos(np.radians(tolerance_deg))), 3 if n < 7 else 6, COPLANAR_TOLERANCE)

    def part(span):
        robust_pixels(pixels, v, has_valid, lights, span.start, span.stop, *options, *out)

    map_chunks(part, p, _chunk_size(p, chunk))
    return _result(out, h, w)
