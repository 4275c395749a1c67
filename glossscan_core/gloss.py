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

from .parallel import map_chunks
from .reflectance import MIN_COS_THETA

#: σ reported for a region without any measurable specular lobe (matte), radians; also the
#: broadest lobe a fit reports: the reflector pass sees α of a few tenths of a radian, so a wider
#: lobe is flat there and indistinguishable from the albedo (measured: a misregistered crumple
#: fitted σ 2.4, which the Principled mapping turned into Specular IOR Level 7 and a relit PSNR of
#: 8 dB; the broadest true lobe of the suite is 0.46).
MATTE_SIGMA = 1.0
#: fewest above-noise samples for a region fit.
MIN_SAMPLES = 20
#: a region fit reads at most about this many pixels (a regular stride): the paper's line over
#: 2 M pixels has a standard error far below the model error, and a page holds 35 M.
MAX_FIT_PIXELS = 2_000_000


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


def fit_region(residual, alpha, cos_theta, noise_sigma, noise_floor, max_samples=100_000, seed=0,
               max_pixels=MAX_FIT_PIXELS):
    """σ and k of one homogeneous region (paper §3.3).

    residual: the signed specular residual per pixel (1-D, pixel units: reflector pass minus
    the Lambertian prediction); alpha (rad) and cos_theta per pixel, from the estimated normal.
    First the paper's least squares of eq. (5) over the pixels above ``noise_floor``, then a
    robust (soft-L1) nonlinear least squares of eq. (1) over up to ``max_samples`` pixels
    (drawn with ``seed``), residuals scaled by the noise σ. A region of more than
    ``max_pixels`` pixels is fitted on a regular stride of about that many. Returns a
    :class:`GlossFit`.
    """
    residual, alpha, cos_theta = (np.asarray(v).ravel() for v in (residual, alpha, cos_theta))
    if residual.size > max_pixels:
        stride = -(-residual.size // max_pixels)
        residual, alpha, cos_theta = residual[::stride], alpha[::stride], cos_theta[::stride]
    ok = np.isfinite(residual) & np.isfinite(alpha) & (cos_theta > 0.05)
    above = ok & (residual > noise_floor)
    n_above = int(above.sum())
    if n_above < MIN_SAMPLES:
        return GlossFit(MATTE_SIGMA, 0.0, float("nan"), float("nan"), int(ok.sum()), n_above,
                        float("nan"), float("nan"), 0.0, True)
    X, Y = linearise(*(v[above].astype(np.float64) for v in (residual, alpha, cos_theta)))
    sigma_lin, k_lin = fit_line(X, Y)

    idx = np.flatnonzero(ok)
    if idx.size > max_samples:
        # drawn with replacement, then deduplicated: O(max_samples), unlike a permutation of idx
        idx = idx[np.unique(np.random.default_rng(seed).integers(0, idx.size, max_samples))]
    a, c, r = (v[idx].astype(np.float64) for v in (alpha, cos_theta, residual))
    if np.isfinite(sigma_lin) and 1e-3 < sigma_lin < MATTE_SIGMA and k_lin > 0:
        start = np.log([sigma_lin, k_lin])
    else:  # the paper's line failed (noise): start from the spread of the brightest pixels
        top = r > np.percentile(r, 99)
        start = np.log([min(max(float(np.sqrt(np.mean(a[top] ** 2))), 0.02), 0.9 * MATTE_SIGMA),
                        max(float(np.max(r)), 1e-4)])
    scale = max(noise_sigma, 1e-6 * float(np.max(np.abs(r))), 1e-9)

    def residuals(params):
        sigma, k = np.exp(params)
        return (lobe(a, c, sigma, k) - r) / scale

    sol = least_squares(residuals, start, loss="soft_l1", f_scale=2.0, method="trf", x_scale=1.0,
                        bounds=([np.log(1e-3), np.log(1e-6)], [np.log(MATTE_SIGMA), np.log(1e3)]))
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
               band_rows=256):
    """Per-pixel σ and k from local windows, each with a confidence (paper §3.3, per pixel).

    In a ``window``×``window`` neighbourhood restricted to the pixel's own region, eq. (5) is
    fitted by weighted least squares with weights I_s² (the inverse variance of ln I_s for
    additive noise). The sums it needs are gathered on a grid of ``block``×``block`` cells
    (default window/5: the window is rounded to about five whole cells), box-filtered there and
    interpolated bilinearly back to the pixels, which keeps large scans fast. The local
    estimate is blended with the region's fit by its confidence c = 1/(1 + (δσ/σ / 0.1)²),
    δσ/σ the relative standard error of the local σ: σ_px = c·σ_local + (1 − c)·σ_region.

    specular (H, W) ≥ 0, usable (H, W) bool (above the noise floor), alpha, cos_theta (H, W),
    labels (H, W) int, region_fits: list of GlossFit by label. Returns (sigma, k, confidence),
    each (H, W) float32.
    """
    h, w = specular.shape
    f = block or max(1, window // 5)
    hb, wb = -(-h // f), -(-w // f)
    n_regions = len(region_fits)
    band_rows = max(f, band_rows - band_rows % f)
    sums = [np.zeros((6, hb, wb)) for _ in range(n_regions)]   # per region, freed once filtered

    def gather(rows):  # the six sums of the cells of one band of rows (whole cell rows)
        # block sums by reshaping, region by region: unlike np.bincount they release the GIL, so
        # the bands run in parallel (measured 5 → 1 ms per band and quantity, serial)
        first, n = rows.start // f, rows.stop - rows.start
        n_cells = -(-n // f)
        value, cos = specular[rows], cos_theta[rows]
        safe = usable[rows] & (value > 0) & (cos > 0.05)
        value = np.where(safe, value, np.float32(1.0))
        wgt = np.where(safe, value * value, np.float32(0.0))
        X = np.square(alpha[rows], dtype=np.float32)
        X *= np.float32(-0.5)
        Y = np.log(value)
        Y += np.log(np.where(safe, cos, np.float32(1.0)))
        q = np.zeros((6, n_cells * f, wb * f), np.float32)    # zero-padded to whole cells
        view = q[:, :n, :w]
        for r in range(n_regions):
            inside = safe & (labels[rows] == r) if n_regions > 1 else safe
            np.multiply(wgt, inside, out=view[0])
            np.multiply(view[0], X, out=view[1])
            np.multiply(view[0], Y, out=view[2])
            np.multiply(view[1], X, out=view[3])
            np.multiply(view[1], Y, out=view[4])
            view[5] = inside
            cells = q.reshape(6, n_cells, f, wb * f).sum(axis=2).reshape(6, n_cells, wb, f).sum(axis=-1)
            sums[r][:, first:first + n_cells] = cells

    map_chunks(gather, h, band_rows)
    window_cells = max(1, int(round(window / f))) | 1
    cell_maps = np.zeros((n_regions, hb, wb, 3), np.float32)   # σ, k, confidence per cell
    for r, fit in enumerate(region_fits):
        region_sums, sums[r] = sums[r], None
        if fit.matte:
            cell_maps[r] = (fit.sigma, fit.k, 0.0)
            continue
        # box-filtered means over the window, then eq. (5) by weighted least squares, in place
        s0, mx, my, var_x, slope, count = (uniform_filter(q, window_cells, mode="constant") for q in region_sums)
        del region_sums
        with np.errstate(divide="ignore", invalid="ignore"):
            mx /= s0
            my /= s0
            var_x /= s0
            var_x -= mx * mx
            slope /= s0
            slope -= mx * my
            slope /= var_x
            intercept = my
            intercept -= slope * mx
            # se(slope)² = noise² / (Σ I_s² · var_X); the filtered sums are means over the window.
            rel = s0
            rel *= window_cells**2 * var_x
            np.sqrt(rel, out=rel)
            rel *= slope
            rel = np.divide(0.5 * noise_sigma, rel, out=rel)
            # a local σ broader than MATTE_SIGMA is no lobe the reflector can measure (see there)
            ok = (count * window_cells**2 >= 8) & (var_x > 1e-10) & (slope > 1.0 / MATTE_SIGMA**2) & np.isfinite(rel)
            del count, var_x, mx
            c = np.where(ok, 1.0 / (1.0 + (rel / 0.1) ** 2), 0.0)
            cell_maps[r, ..., 0] = c * np.where(ok, 1.0 / np.sqrt(np.where(ok, slope, 1.0)), fit.sigma) \
                + (1 - c) * fit.sigma
            cell_maps[r, ..., 1] = c * np.where(ok, np.exp(np.where(ok, intercept, 0.0)), fit.k) + (1 - c) * fit.k
            cell_maps[r, ..., 2] = c
    del sums
    out = np.empty((h, w, 3), np.float32)
    i0, i1, t = _taps(h, hb, f)
    j0, j1, u = _taps(w, wb, f)
    u = u[None, :, None]
    # flat index of a pixel's left/right cell within its band: row·wb + j, per band height
    offsets = {n: (np.arange(n)[:, None] * wb + j0, np.arange(n)[:, None] * wb + j1)
               for n in {band_rows, h % band_rows} if n}

    def upsample(rows):  # bilinear in the pixel's own region: rows at cell resolution, then columns
        tt = t[rows, None, None]
        along = cell_maps[:, i0[rows]] * (1 - tt) + cell_maps[:, i1[rows]] * tt   # (R, n, wb, 3)
        n = rows.stop - rows.start
        region = labels[rows].astype(np.int64) * (n * wb)
        flat = along.reshape(-1, 3)
        # np.take, not flat[index]: 3.7× faster for rows of three (measured)
        left = np.take(flat, (region + offsets[n][0]).ravel(), axis=0).reshape(n, w, 3)
        right = np.take(flat, (region + offsets[n][1]).ravel(), axis=0).reshape(n, w, 3)
        right -= left
        right *= u
        right += left
        out[rows] = right

    map_chunks(upsample, h, band_rows)
    return out[..., 0], out[..., 1], out[..., 2]


def _taps(n, size, f):
    """Bilinear taps from n pixels to ``size`` cells of f pixels (cell centres at (i + ½)·f)."""
    pos = (np.arange(n) + 0.5) / f - 0.5
    i0 = np.clip(np.floor(pos).astype(np.int64), 0, size - 1)
    i1 = np.minimum(i0 + 1, size - 1)
    return i0, i1, np.clip(pos - i0, 0.0, 1.0).astype(np.float32)
