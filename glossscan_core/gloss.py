"""Fit of the simplified Torrance–Sparrow lobe, σ and k (paper §3.3, eqs. 1–5).

Model (eq. 1): I_s = k·exp(−α²/(2σ²)) / cos θ, σ in radians, k in pixel units.
Taking logarithms with X = −α²/2 (eq. 3) and Y = ln I_s + ln cos θ (eq. 4) gives the
straight line Y = X/σ² + ln k. (The paper prints eq. 5 as Y = −X/σ² + ln k; with its own
eq. 3 the slope is +1/σ², as the model requires.) The paper fits that line by least
squares over the pixels of a homogeneous area; :func:`fit_region` does exactly that, then
refines σ and k by a robust nonlinear fit in the intensity domain, which is unbiased by the
logarithm of noisy small values and also uses the pixels where the lobe is below the noise.
"""
from dataclasses import asdict, dataclass

import numpy as np
from scipy.ndimage import uniform_filter
from scipy.optimize import least_squares

from .reflectance import MIN_COS_THETA

#: σ reported for a region without any measurable specular lobe (matte), radians.
MATTE_SIGMA = 1.0
#: fewest above-noise samples for a region fit.
MIN_SAMPLES = 20


@dataclass
class GlossFit:
    """σ (rad) and k (pixel units) of one region, with the paper's linear fit beside the refined one."""

    sigma: float
    k: float
    sigma_linear: float
    k_linear: float
    samples: int             # samples in the nonlinear fit
    samples_linear: int      # samples above the noise floor (the paper's fit)
    sigma_rel_se: float      # relative standard error of σ
    k_rel_se: float
    confidence: float        # 1 / (1 + (rel_se_total / 0.1)²), in [0, 1]; 0 for matte
    matte: bool

    def as_dict(self):
        return {key: (round(v, 6) if isinstance(v, float) else v) for key, v in asdict(self).items()}


def linearise(specular, alpha, cos_theta):
    """Eqs. (3)–(4): X = −α²/2 and Y = ln I_s + ln cos θ (I_s > 0, cos θ > 0 required)."""
    return -0.5 * np.square(alpha), np.log(specular) + np.log(cos_theta)


def fit_line(X, Y, weights=None):
    """Least squares of eq. (5), Y = X/σ² + ln k, for σ (rad) and k; NaN if the slope is ≤ 0."""
    X = np.asarray(X, dtype=np.float64)
    Y = np.asarray(Y, dtype=np.float64)
    w = np.ones_like(X) if weights is None else np.asarray(weights, dtype=np.float64)
    sw = w.sum()
    if X.size < 2 or sw <= 0:
        return float("nan"), float("nan")
    mx, my = (w * X).sum() / sw, (w * Y).sum() / sw
    vxx = (w * (X - mx) ** 2).sum()
    if vxx <= 0:
        return float("nan"), float("nan")
    slope = (w * (X - mx) * (Y - my)).sum() / vxx
    intercept = my - slope * mx
    if slope <= 0:
        return float("nan"), float("nan")
    return float(1.0 / np.sqrt(slope)), float(np.exp(intercept))


def lobe(alpha, cos_theta, sigma, k):
    """Eq. (1) with cos θ clamped at 1e-3."""
    return k * np.exp(-np.square(alpha) / (2.0 * sigma**2)) / np.maximum(cos_theta, MIN_COS_THETA)


def _confidence(rel_sigma, rel_k):
    return float(1.0 / (1.0 + (np.hypot(rel_sigma, rel_k) / 0.1) ** 2))


def fit_region(residual, alpha, cos_theta, noise_sigma, noise_floor, max_samples=100_000, seed=0):
    """σ and k of one homogeneous region (paper §3.3).

    residual: the signed specular residual per pixel (1-D, pixel units: reflector pass minus
    the Lambertian prediction); alpha (rad) and cos_theta per pixel, from the estimated normal.
    First the paper's least squares of eq. (5) over the pixels above ``noise_floor``, then a
    robust (soft-L1) nonlinear least squares of eq. (1) over up to ``max_samples`` pixels
    (drawn with ``seed``), residuals scaled by the noise σ. Returns a :class:`GlossFit`.
    """
    residual = np.asarray(residual, dtype=np.float64).ravel()
    alpha = np.asarray(alpha, dtype=np.float64).ravel()
    cos_theta = np.asarray(cos_theta, dtype=np.float64).ravel()
    ok = np.isfinite(residual) & np.isfinite(alpha) & (cos_theta > 0.05)
    above = ok & (residual > noise_floor)
    n_above = int(above.sum())
    if n_above < MIN_SAMPLES:
        return GlossFit(MATTE_SIGMA, 0.0, float("nan"), float("nan"), int(ok.sum()), n_above,
                        float("nan"), float("nan"), 0.0, True)
    X, Y = linearise(residual[above], alpha[above], cos_theta[above])
    sigma_lin, k_lin = fit_line(X, Y)

    idx = np.flatnonzero(ok)
    if idx.size > max_samples:
        idx = np.sort(np.random.default_rng(seed).choice(idx, max_samples, replace=False))
    a, c, r = alpha[idx], cos_theta[idx], residual[idx]
    if np.isfinite(sigma_lin) and 1e-3 < sigma_lin < 3.0 and k_lin > 0:
        start = np.log([sigma_lin, k_lin])
    else:  # the paper's line failed (noise): start from the spread of the brightest pixels
        top = r > np.percentile(r, 99)
        start = np.log([max(float(np.sqrt(np.mean(a[top] ** 2))), 0.02), max(float(np.max(r)), 1e-4)])
    scale = max(noise_sigma, 1e-6 * float(np.max(np.abs(r))), 1e-9)

    def residuals(params):
        sigma, k = np.exp(params)
        return (lobe(a, c, sigma, k) - r) / scale

    sol = least_squares(residuals, start, loss="soft_l1", f_scale=2.0, method="trf", x_scale=1.0,
                        bounds=([np.log(1e-3), np.log(1e-6)], [np.log(3.0), np.log(1e3)]))
    sigma, k = np.exp(sol.x)
    dof = max(idx.size - 2, 1)
    s2 = float(np.sum(sol.fun**2) / dof)
    try:
        cov = np.linalg.inv(sol.jac.T @ sol.jac) * s2
        rel_sigma, rel_k = np.sqrt(np.maximum(np.diag(cov), 0.0))  # parameters are logs: relative errors
    except np.linalg.LinAlgError:
        rel_sigma = rel_k = float("inf")
    return GlossFit(float(sigma), float(k), sigma_lin, k_lin, int(idx.size), n_above,
                    float(rel_sigma), float(rel_k), _confidence(rel_sigma, rel_k), False)


def local_maps(specular, usable, alpha, cos_theta, labels, region_fits, noise_sigma, window=31, block=None,
               band_rows=1024):
    """Per-pixel σ and k from local windows, each with a confidence (paper §3.3, per pixel).

    In a ``window``×``window`` neighbourhood restricted to the pixel's own region, eq. (5) is
    fitted by weighted least squares with weights I_s² (the inverse variance of ln I_s for
    additive noise). The sums it needs are gathered on a grid of ``block``×``block`` cells
    (default window/8, so the window is rounded to whole cells), box-filtered there and
    interpolated bilinearly back to the pixels, which keeps large scans fast. The local
    estimate is blended with the region's fit by its confidence c = 1/(1 + (δσ/σ / 0.1)²),
    δσ/σ the relative standard error of the local σ: σ_px = c·σ_local + (1 − c)·σ_region.

    specular (H, W) ≥ 0, usable (H, W) bool (above the noise floor), alpha, cos_theta (H, W),
    labels (H, W) int, region_fits: list of GlossFit by label. Returns (sigma, k, confidence),
    each (H, W) float32.
    """
    h, w = specular.shape
    f = block or max(1, window // 8)
    hb, wb = -(-h // f), -(-w // f)
    n_regions = len(region_fits)
    sums = np.zeros((6, n_regions * hb * wb))
    band_rows = max(f, band_rows - band_rows % f)
    cols = np.arange(w) // f
    for start in range(0, h, band_rows):
        rows = slice(start, min(start + band_rows, h))
        safe = usable[rows] & (specular[rows] > 0) & (cos_theta[rows] > 0.05)
        r_idx, c_idx = np.nonzero(safe)
        cell = (labels[rows][safe].astype(np.int64) * hb + (r_idx + start) // f) * wb + cols[c_idx]
        value = specular[rows][safe].astype(np.float64)
        X = -0.5 * np.square(alpha[rows][safe], dtype=np.float64)
        Y = np.log(value) + np.log(cos_theta[rows][safe].astype(np.float64))
        wgt = value * value
        for q, weights in enumerate((wgt, wgt * X, wgt * Y, wgt * X * X, wgt * X * Y, None)):
            sums[q] += np.bincount(cell, weights=weights, minlength=sums.shape[1])
    sums = sums.reshape(6, n_regions, hb, wb)
    window_cells = max(1, int(round(window / f))) | 1
    sigma_map = np.empty((h, w), np.float32)
    k_map = np.empty((h, w), np.float32)
    conf_map = np.zeros((h, w), np.float32)
    for r, fit in enumerate(region_fits):
        in_region = labels == r
        if not in_region.any():
            continue
        if fit.matte:
            sigma_map[in_region], k_map[in_region] = fit.sigma, fit.k
            continue
        s0, sx, sy, sxx, sxy, count = (uniform_filter(q[r], window_cells, mode="constant") for q in sums)
        with np.errstate(divide="ignore", invalid="ignore"):
            mx, my = sx / s0, sy / s0
            var_x = sxx / s0 - mx * mx
            slope = (sxy / s0 - mx * my) / var_x
            intercept = my - slope * mx
            # se(slope)² = noise² / (Σ I_s² · var_X); the filtered sums are means over the window.
            se = noise_sigma / np.sqrt(s0 * window_cells**2 * var_x)
            rel = 0.5 * se / slope
            ok = (count * window_cells**2 >= 8) & (var_x > 1e-10) & (slope > 0) & np.isfinite(rel)
            c = np.where(ok, 1.0 / (1.0 + (rel / 0.1) ** 2), 0.0)
            s_loc = np.where(ok, 1.0 / np.sqrt(np.where(ok, slope, 1.0)), fit.sigma)
            k_loc = np.where(ok, np.exp(np.where(ok, intercept, 0.0)), fit.k)
        for out, cells in ((sigma_map, c * s_loc + (1 - c) * fit.sigma), (k_map, c * k_loc + (1 - c) * fit.k),
                           (conf_map, c)):
            out[in_region] = _upsample(cells, h, w, f)[in_region]
    return sigma_map, k_map, conf_map


def _upsample(cells, h, w, f):
    """Bilinear interpolation of a grid of f×f-pixel cells (centres at (i + ½)·f) to (h, w) pixels."""
    def taps(n, size):
        pos = (np.arange(n) + 0.5) / f - 0.5
        i0 = np.clip(np.floor(pos).astype(np.int64), 0, size - 1)
        i1 = np.minimum(i0 + 1, size - 1)
        return i0, i1, np.clip(pos - i0, 0.0, 1.0).astype(np.float32)
    cells = cells.astype(np.float32)
    i0, i1, t = taps(h, cells.shape[0])
    rows = cells[i0] * (1 - t)[:, None] + cells[i1] * t[:, None]
    j0, j1, u = taps(w, cells.shape[1])
    return rows[:, j0] * (1 - u) + rows[:, j1] * u
