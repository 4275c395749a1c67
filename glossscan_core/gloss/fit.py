"""σ and k of the simplified Torrance–Sparrow lobe (paper §3.3, eqs. 1–5).

* :func:`fit_region` — the paper's least-squares line of eq. (5) per region, then a robust
  nonlinear fit of eq. (1) in the intensity domain; :func:`local_maps` — per-pixel maps from
  windowed line fits blended with the region's fit.
* :func:`search_gloss`, :func:`fit_region_model` — σ, k under the full model (Lambert + lobe) over
  every lamp pass and the reflector pass, jointly with the normals of a sample of pixels.
* :func:`fit_reflector_lobe` — σ, k from the reflector pass alone with the albedo tied to them.
* :func:`fit_gonio_series` — σ, k and ρ of a flat patch from a goniometric series (paper §6).

The coplanar form of the joint fit (every light in the lamps' plane, two-lamp scanner) shares its
in-plane model with the per-pixel refinement and lives beside it:
:func:`glossscan_core.gloss.refine.fit_in_plane_model`.

The paper prints eq. (5) as ``Y = −X/σ² + ln k``; with its own ``X = −α²/2`` the slope is
``+1/σ²``, which is what is fitted.
"""
from dataclasses import asdict, dataclass

import numpy as np
from scipy.ndimage import uniform_filter
from scipy.optimize import least_squares

from ..geometry import angular_error_deg, gradients_from_normals, normals_from_gradients
from ..optim import block_arrow_levenberg_marquardt, normal_blocks
from ..parallel import map_chunks
from ..reflectance import ALBEDO_MIN, K_MAX, K_MIN, MATTE_SIGMA, MIN_COS_THETA, SIGMA_MAX, SIGMA_MIN, lobe
from .refine import fit_pixels, model_residual, refine_pixels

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
    ok = np.isfinite(residual) & np.isfinite(alpha) & (cos_theta > MIN_COS_THETA)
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
    lo, hi = np.log([SIGMA_MIN, K_MIN]), np.log([SIGMA_MAX, K_MAX])
    if np.isfinite(sigma_lin) and SIGMA_MIN < sigma_lin < SIGMA_MAX and k_lin > 0:
        start = np.log([sigma_lin, k_lin])
    else:  # the paper's line failed (noise): start from the spread of the brightest pixels
        top = r >= np.percentile(r, 99)        # ≥: a lobe as broad as the samples leaves r nearly equal
        spread = float(np.sqrt(np.mean(a[top] ** 2)))
        start = np.log([min(max(spread, 0.02), 0.9 * SIGMA_MAX) if np.isfinite(spread) else 0.1,
                        max(float(np.max(r)), 1e-4)])
    scale = max(noise_sigma, 1e-6 * float(np.max(np.abs(r))), 1e-9)

    def residuals(params):
        sigma, k = np.exp(params)
        return (lobe(a, c, sigma, k) - r) / scale

    sol = least_squares(residuals, np.clip(start, lo, hi), loss="soft_l1", f_scale=2.0, method="trf", x_scale=1.0,
                        bounds=(lo, hi))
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
        safe = usable[rows] & (value > 0) & (cos > MIN_COS_THETA)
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
            # a local σ broader than SIGMA_MAX is no lobe the reflector can measure (see there)
            ok = (count * window_cells**2 >= 8) & (var_x > 1e-10) & (slope > 1.0 / SIGMA_MAX**2) & np.isfinite(rel)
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


#: σ (rad) and k (pixel units) tried by :func:`search_gloss`; k = 0 is the matte candidate.
SEARCH_SIGMA = (0.08, 0.15, 0.3, 0.6)
SEARCH_K = (0.03, 0.1, 0.3, 0.8)
#: a lobe must lower the cost by this fraction against k = 0, or the region counts as matte
MATTE_GAIN = 0.05
#: a sample pixel's cost counts at most this many times the matte candidate's median pixel cost:
#: misregistered ink and sheet edges must not outvote the bulk (measured on Cycles print
#: rotate-and-rescan: 1 % of the paper's pixels held 36 % of the plain cost and hid a true
#: lobe that halves the median cost, so k came out 0.012 against 0.05)
SEARCH_OUTLIER_FACTOR = 10.0


def _outlier_cap(pixel_cost):
    """SEARCH_OUTLIER_FACTOR × the median pixel cost; ∞ where that median is 0 (noise-free data)."""
    median = float(np.median(pixel_cost))
    return SEARCH_OUTLIER_FACTOR * median if median > 0 else np.inf


def search_gloss(images, lights, valid, normal, candidates=(), max_pixels=600, seed=0):
    """The region σ, k under which the full model explains the samples best: (σ, k, cost per sample).

    Photometric stereo on glossy sheets overestimates the albedo where the lamp passes carry
    highlights, so the reflector pass's specular residual — and the paper's σ, k fit built on it —
    can come out negative or matte (measured: σ 0.2, k 0.3 on overlapping bumps fitted as matte).
    Here each (σ, k) of SEARCH_SIGMA × SEARCH_K, plus k = 0 and ``candidates``, is scored by the
    cost left after refining the normals and albedo of a random subsample of ``max_pixels`` pixels
    (:func:`fit_pixels`, one start), each pixel's cost capped at SEARCH_OUTLIER_FACTOR
    times the matte candidate's median; the best pair starts :func:`fit_region_model`. A region
    where no lobe lowers the cost by MATTE_GAIN is matte: (MATTE_SIGMA, 0.0, cost).
    images (N, P, C), valid (N, P), normal (P, 3) as in :func:`glossscan_core.gloss.refine.refine_pixels`.
    """
    p = normal.shape[0]
    pick = np.sort(np.random.default_rng(seed).choice(p, min(p, max_pixels), replace=False))
    im, va, no = images[:, pick], valid[:, pick], normal[pick]
    samples = max(int(va.sum()) * images.shape[2], 1)
    pairs = [(MATTE_SIGMA, 0.0)] + [(s, kk) for s in SEARCH_SIGMA for kk in SEARCH_K] + [tuple(c) for c in candidates]
    best, matte_cost, cap = None, None, None
    for s, kk in pairs:
        sig = np.full(pick.size, s, np.float32)
        kv = np.full(pick.size, kk, np.float32)
        res = fit_pixels(im, lights, va, no, sig, kv, max_iterations=8, tolerance_deg=0.01)
        if cap is None:     # the matte candidate comes first and sets the outlier cap
            cap = _outlier_cap(res.pixel_cost)
        cost = float(np.minimum(res.pixel_cost, cap).sum() / samples)
        matte_cost = cost if kk == 0 else matte_cost
        if best is None or cost < best[2]:
            best = (s, kk, cost)
    if best[2] > (1.0 - MATTE_GAIN) * matte_cost:  # a lobe that barely helps is not there
        return MATTE_SIGMA, 0.0, matte_cost
    return best


def best_gloss(images, lights, valid, normal, candidates):
    """Index of the (σ, k) of ``candidates`` under which the full model explains a region's samples
    best, and the cost per sample of each: every pixel refined from ``normal`` (:func:`refine_pixels`,
    with its extra starts), its cost capped at SEARCH_OUTLIER_FACTOR × the first candidate's median."""
    samples = max(int(valid.sum()) * images.shape[2], 1)
    ones = np.ones(normal.shape[0], np.float32)
    costs, cap = [], None
    for s, kk in candidates:
        res = refine_pixels(images, lights, valid, normal, s * ones, kk * ones, 20, 0.005)
        cap = _outlier_cap(res.pixel_cost) if cap is None else cap
        costs.append(float(np.minimum(res.pixel_cost, cap).sum() / samples))
    return int(np.argmin(costs)), costs


def fit_region_model(images, lights, valid, normal, sigma, k, max_iterations=40, tolerance=1e-5):
    """σ, k of a region and the normals of its sample pixels under the full model, jointly.

    One Levenberg–Marquardt over x = (log σ, k, p_1, q_1, …, p_P, q_P), the albedo of each pixel
    eliminated in closed form. The normal equations are block-arrow shaped (a 2 × 2 block per pixel,
    coupled only through σ, k), so each step is solved exactly by the Schur complement on (σ, k).
    σ, k and the normals are coupled (a lower k with normals tilted toward the highlight explains
    much the same data): alternating them descends a narrow valley slowly (measured: 35–60 rounds,
    and from photometric-stereo normals the first σ, k step can fall into the lobe-free k = 0);
    together they converge in a few iterations. The normals start refined under (σ, k). Stops when
    the relative cost decrease falls below ``tolerance``.

    Pixels the model cannot explain (a misregistered edge, a cast shadow) would steer σ, k: a pixel
    whose cost under the start exceeds SEARCH_OUTLIER_FACTOR × the median is left out, and since a
    poor start misjudges that, the fit is run once more from its result with the outliers chosen
    again (measured on Cycles gold rotate-and-rescan, gonio σ 0.238, k 0.452: one round gave 0.213,
    0.420 at 2.6 × the trimmed cost of a fit started from the truth, which ends at 0.244, 0.495;
    two rounds end there too).
    The albedo is eliminated unbounded first: a bound makes the cost flat wherever it binds, and
    the search then stalls short of the optimum (measured on the §5 study's rotate-and-rescan sheet
    of true σ 0.9 under the exact model: 0.77 bounded, 0.88 unbounded). Where the unbounded fit ends
    with a negative albedo on most of its pixels — a lobe grown to explain the diffuse part (measured
    on a striped Cycles print of σ 0.38, k 1.16: σ 0.445, k 5.5, ρ −4.1) — the fit is run again
    from its start with ρ ≥ :data:`~glossscan_core.reflectance.ALBEDO_MIN`.
    Returns (σ, k, history: [start, result]; the result holds "iterations" (both rounds),
    "inliers", "albedo_bounded" and "per_iteration", the σ, k, mean normal change (°) and relative
    cost decrease of every accepted step).
    """
    start = refine_pixels(images, lights, valid, normal, sigma * np.ones(normal.shape[0], np.float32),
                          k * np.ones(normal.shape[0], np.float32), 20, 0.005)
    history = [{"sigma": round(float(sigma), 5), "k": round(float(k), 5),
                "mean_change_deg": round(float(angular_error_deg(start.normal, normal).mean()), 4)}]
    for albedo_min in (-np.inf, ALBEDO_MIN):
        end = _fit_region_rounds(images, lights, valid, normal, start, sigma, k, max_iterations, tolerance, albedo_min)
        if np.median(end.pop("albedo").min(axis=1)) >= ALBEDO_MIN:
            break
    end["albedo_bounded"] = bool(albedo_min == ALBEDO_MIN)
    return end.pop("sigma"), end.pop("k"), history + [end]


def _fit_region_rounds(images, lights, valid, normal, start, sigma, k, max_iterations, tolerance, albedo_min):
    """The two rounds of :func:`fit_region_model`, the first from ``start`` (``normal`` refined
    under σ, k), the albedo bounded below by ``albedo_min``: its history entry with "sigma", "k"
    and the inliers' "albedo" (P, C) at the end."""
    trace, iterations = [], 0
    for round_ in range(2):
        if round_:
            ones = np.ones(normal.shape[0], np.float32)
            start = refine_pixels(images, lights, valid, normal, sigma * ones, k * ones, 20, 0.005)
        inlier = start.pixel_cost <= _outlier_cap(start.pixel_cost)
        sigma, k, p, q, steps = _fit_region_once(images[:, inlier], lights, valid[:, inlier], start.normal[inlier],
                                                 sigma, k, max_iterations - iterations, tolerance, albedo_min)
        iterations += len(steps)
        trace += steps
        if iterations >= max_iterations:
            break
    ones = np.ones(p.shape[0], np.float32)
    _, albedo, end_normal = model_residual(p, q, images[:, inlier], lights, valid[:, inlier], sigma * ones, k * ones,
                                           -np.inf)
    moved = angular_error_deg(end_normal, start.normal[inlier])
    return {"sigma": round(sigma, 5), "k": round(k, 5), "mean_change_deg": round(float(moved.mean()), 4),
            "iterations": iterations, "inliers": int(inlier.sum()), "per_iteration": trace, "albedo": albedo}


def _fit_region_once(images, lights, valid, normal, sigma, k, max_iterations, tolerance, albedo_min):
    """One Levenberg–Marquardt of :func:`fit_region_model` from (σ, k) and the normals (P, 3), the
    albedo bounded below by ``albedo_min``: (σ, k, p, q, accepted steps)."""
    ones = np.ones(normal.shape[0], np.float32)
    p, q = (g.astype(np.float64) for g in gradients_from_normals(normal, min_nz=0.2))
    g = np.array([np.log(np.clip(sigma, SIGMA_MIN, SIGMA_MAX)), np.clip(k, K_MIN, K_MAX)])

    def res(p, q, g):
        return model_residual(p, q, images, lights, valid, np.float32(np.exp(g[0])) * ones, np.float32(g[1]) * ones,
                              albedo_min)[0]

    def trial(pq_g, du, dg):    # a step from (p, q, g)
        p, q, g = pq_g
        stepped = (p + du[:, 0], q + du[:, 1], np.clip(g + dg, [np.log(SIGMA_MIN), K_MIN], [np.log(SIGMA_MAX), K_MAX]))
        r_try = res(*stepped)
        return stepped, r_try, float((r_try * r_try).sum())

    h = 1e-4

    def blocks_at(pq_g, r):     # forward differences: ∂r/∂p, ∂r/∂q per pixel; ∂r/∂log σ, ∂r/∂k shared
        p, q, g = pq_g
        a1, a2 = (res(p + h, q, g) - r) / h, (res(p, q + h, g) - r) / h
        b1, b2 = (res(p, q, g + [h, 0]) - r) / h, (res(p, q, g + [0, h]) - r) / h
        return normal_blocks(np.stack([a1, a2], -1), np.stack([b1, b2], -1), r)

    trace = []

    def record(old, new, decrease):
        trace.append({"sigma": round(float(np.exp(new[2][0])), 5), "k": round(float(new[2][1]), 5),
                      "mean_change_deg": round(float(angular_error_deg(normals_from_gradients(new[0], new[1]),
                                                                       normals_from_gradients(old[0], old[1])).mean()), 4),
                      "cost_decrease": round(decrease, 6)})

    (p, q, g), _, _, _ = block_arrow_levenberg_marquardt((p, q, g), res(p, q, g), blocks_at, trial,
                                                         max_iterations, tolerance, record)
    return float(np.exp(g[0])), float(g[1]), p, q, trace


#: loss of the σ, k fit in :func:`glossscan_core.normals.lamp_lobes.remove_lamp_lobes` (scipy.optimize.least_squares)
LOBE_LOSS = "linear"


def fit_reflector_lobe(values, diffuse_cos, alpha, cos_theta, rho_of, start=(0.2, 0.05), loss=None):
    """σ, k of one region from reflector samples, the albedo tied to them: ρ = rho_of(σ, k).

    Model (paper §3.3, eq. 1): value = ρ(σ, k)·diffuse_cos + k·exp(−α²/(2σ²))/cos θ (α in rad),
    fitted by least squares in (log σ, log k) within [SIGMA_MIN, SIGMA_MAX] × [K_MIN, K_MAX]. Near
    the viewer ρ and k trade off (a flat sheet reads ρ + k); tying ρ to the lamp pass's histogram
    peak (§3.1) less that pass's own lobe at n = +z breaks it.
    """
    values, diffuse_cos, alpha, cos_theta = (np.asarray(v, float) for v in (values, diffuse_cos, alpha, cos_theta))
    scale = max(float(np.std(values)) * 0.05, 1e-4)

    def residual(params):
        sg, kk = np.exp(params)
        return (rho_of(sg, kk) * diffuse_cos + lobe(alpha, cos_theta, sg, kk) - values) / scale

    lo, hi = np.log([SIGMA_MIN, K_MIN]), np.log([SIGMA_MAX, K_MAX])
    x0 = np.clip(np.log([max(start[0], 0.02), max(start[1], 0.05)]), lo, hi)
    sol = least_squares(residual, x0, loss=loss or LOBE_LOSS, f_scale=3.0, bounds=(lo, hi))
    return float(np.exp(sol.x[0])), float(np.exp(sol.x[1]))


def fit_gonio_series(values, lights):
    """σ, k and ρ per channel of a flat patch (n = +z) from its mean values under a series of lights.

    The paper's ground truth (§6): the patch lit from −40° to 40° in 5° steps and the full model,
    ρ_c·cos θ_l + k·exp(−α²/(2σ²)) with α = θ_l/2 (eq. 1 at θ = 0), fitted by least squares
    (scipy.optimize.least_squares; σ in [SIGMA_MIN, SIGMA_MAX] rad, k in [K_MIN, K_MAX], ρ in [0, 2]).
    values: (L, C) pixel units; lights: (L, 3) unit vectors. Returns (σ, k, [ρ_c]).
    """
    values = np.asarray(values, float)
    lights = np.asarray(lights, float)
    cos_i = lights[:, 2]
    alpha = np.arccos(np.clip(lights[:, 2], -1, 1)) / 2.0          # n = +z: α = half the incidence angle
    channels = values.shape[1]

    def residual(x):
        s, kk, *rho = x
        return (np.outer(cos_i, rho) + lobe(alpha, 1.0, s, kk)[:, None] - values).ravel()

    fit = least_squares(residual, [0.3, 0.3] + [0.5] * channels,
                        bounds=([SIGMA_MIN, K_MIN] + [0] * channels, [SIGMA_MAX, K_MAX] + [2] * channels))
    return float(fit.x[0]), float(fit.x[1]), [float(v) for v in fit.x[2:]]
