"""Compiled per-pixel robust photometric stereo (numba), for :func:`photometric_stereo.robust`.

Each pixel's grey samples x_i under lights s_i are fitted by g = ρn in three steps, all in one pass
over the pixel with its samples held in a few work vectors of length N:

1. Rank trim: least squares over the valid samples left after dropping the darkest and brightest
   fractions by rank (ties ranked by sample index, as a stable sort would).
2. Iteratively reweighted least squares: a sample is lit where s_i·g > ``shadow_cos``·|g|; a lit
   sample gets Tukey's biweight (1 − u²)², u = r/(c·s), of its residual r, with s = 1.4826·MAD of
   r over the lit samples (the median by selection, not a sort) and 0 for |u| ≥ 1.
3. Until the normal moves less than the tolerance, the reweighted system turns degenerate (the pixel
   keeps its last fit) or the iterations run out.
4. The outputs (normal, colour albedo, residual, confidence) over the inliers, as least squares
   makes them (:func:`lambert_pixels._finish_pixel`).

Each weighted system is the 3 × 3 normal equations Σ w s sᵀ g = Σ w x s, accumulated in local
scalars; its conditioning sqrt(λ_min/λ_max) comes from the closed-form eigenvalues of a symmetric
3 × 3 matrix and it is solved by its adjugate. The pixels' samples are copied out of the stack in
blocks (:func:`lambert_pixels._load_block`). Pixels are independent and the loop over a range of
them runs without the GIL (``nogil``), so the pixel chunks of :mod:`glossscan_core.parallel` use
every core. Samples are float32; each pixel's arithmetic is float64.
"""
import math

import numpy as np

from ..compiled import kernel
from .lambert_pixels import BLOCK, _finish_pixel, _load_block, weighted_solve

#: 1/Φ⁻¹(3/4): the MAD of a normal sample times this is its standard deviation
MAD_TO_SIGMA = 1.4826


#: samples that fix g = ρn exactly: the rank trim spares at least one more for the brightest to go
SOLVE_SAMPLES = 3
#: ranges this short are finished by insertion sort
SMALL = 12


@kernel(inline="always")
def _select(buf, count, k):
    """The k-th smallest (0-based) of buf[:count]; reorders buf[:count] so that
    buf[:k] ≤ buf[k] ≤ buf[k+1:count]. Quickselect with branch-free partitions (a pixel's residuals
    come in no order the branch predictor could learn): first the values under the pivot to the
    front, then those equal to it after them, so that ties cost one pass, not one round each."""
    lo, hi = 0, count - 1
    while hi - lo >= SMALL:
        a, b, c = buf[lo], buf[(lo + hi) >> 1], buf[hi]
        if a > b:
            a, b = b, a
        if b > c:
            b = c if a <= c else a
        pivot = b                            # median of three: a value in the range
        store = lo
        for j in range(lo, hi + 1):
            t = buf[j]
            buf[j] = buf[store]
            buf[store] = t
            store += t < pivot
        if k < store:
            hi = store - 1
            continue
        equal = store
        for j in range(store, hi + 1):
            t = buf[j]
            buf[j] = buf[equal]
            buf[equal] = t
            equal += t == pivot
        if k < equal:
            return pivot
        lo = equal
    for i in range(lo + 1, hi + 1):          # insertion sort of the rest
        t = buf[i]
        j = i - 1
        while j >= lo and buf[j] > t:
            buf[j + 1] = buf[j]
            j -= 1
        buf[j + 1] = t
    return buf[k]


@kernel(inline="always")
def _median(buf, count):
    """Median of buf[:count] (count ≥ 1); reorders buf[:count]."""
    k = (count - 1) // 2
    lo = _select(buf, count, k)
    if count % 2 == 1:
        return lo
    hi = buf[k + 1]
    for i in range(k + 2, count):          # after selection buf[k+1:] ≥ buf[k]: its least is the next one
        if buf[i] < hi:
            hi = buf[i]
    return 0.5 * (lo + hi)


#: the MAD is looked for first within this relative distance of the last round's
NEAR = 0.05


@kernel(inline="always")
def _median_near(buf, count, guess, band):
    """:func:`_median` of buf[:count], found quickly when it lies within ``NEAR`` of ``guess`` (the
    last round's, which it nears as the fit settles): one branch-free pass counts the values under
    that interval and copies those in it to ``band``, and only those are selected from. Otherwise
    (or with no guess, ``guess`` < 0) the whole of buf[:count] is selected from. Reorders buf."""
    if guess > 0.0:
        low, high = guess * (1.0 - NEAR), guess * (1.0 + NEAR)
        below = 0
        inside = 0
        for i in range(count):
            v = buf[i]
            band[inside] = v
            below += v < low
            inside += (v >= low) & (v <= high)
        k = (count - 1) // 2
        top = count // 2                     # the upper middle rank (= k when count is odd)
        if below <= k and top < below + inside:
            lo = _select(band, inside, k - below)
            if top == k:
                return lo
            hi = band[k - below + 1]
            for i in range(k - below + 2, inside):
                if band[i] < hi:
                    hi = band[i]
            return 0.5 * (lo + hi)
    return _median(buf, count)


@kernel(inline="always")
def _rank_trim(x, valid, n, dark_fraction, bright_fraction, buf, w):
    """w[i] = 1 for the valid samples whose rank (by value, ties by index) lies in
    [⌊dark·count⌋, count − b), else 0, with b = ⌊bright·count⌋, or 1 where that is 0 and more than
    SOLVE_SAMPLES samples are left: with four lights the fraction drops nothing, and a glossy sheet's
    highlight in one of them pulled the fit far off (Cycles gold ridges turned four times: 38.2° mean
    without the brightest dropped, 1.9° with it)."""
    count = 0
    for i in range(n):
        if valid[i]:
            buf[count] = x[i]
            count += 1
    lo = int(math.floor(dark_fraction * count))
    # one spare sample (four lights) is spent on the brightest, the likeliest highlight, whatever the fraction
    hi = count - max(int(math.floor(bright_fraction * count)), 1 if count - lo > SOLVE_SAMPLES else 0)
    for i in range(n):
        w[i] = 0.0
    if hi <= lo:
        return
    low = _select(buf, count, lo)            # the lo-th value: the first one kept
    high = _select(buf, count, hi - 1)       # the (hi−1)-th: the last one kept
    below = 0                                # valid samples under low, and under high
    under = 0
    for i in range(n):
        if valid[i]:
            if x[i] < low:
                below += 1
            if x[i] < high:
                under += 1
    skip = lo - below                        # samples equal to low that rank under lo: the first ones
    room = hi - under                        # samples equal to high that rank under hi: the first ones
    for i in range(n):
        if not valid[i]:
            continue
        xi = x[i]
        if xi < low or xi > high:
            continue
        keep = True
        if xi == low:
            if skip > 0:
                skip -= 1
                keep = False
        if xi == high:
            if room > 0:
                room -= 1
            else:
                keep = False
        if keep:
            w[i] = 1.0


@kernel()
def robust_pixels(images, valid, has_valid, lights, start, stop, dark_fraction, bright_fraction, shadow_cos, cutoff,
                  max_iterations, cos_tolerance, min_samples, coplanar_tolerance,
                  normal, albedo, residual, confidence, samples, unsolved):
    """Robust fits of pixels start…stop−1: images (N, P, C) float32, valid (N, P) bool (read only when
    ``has_valid``), lights (N, 3) float64 → the outputs of :func:`lambert_pixels.least_squares_pixels`,
    over the inliers (``samples`` counts them)."""
    n, _, channels = images.shape
    block = np.empty((BLOCK, n, channels), np.float32)
    grey = np.empty((BLOCK, n))
    usable = np.empty((BLOCK, n), np.bool_)
    xs = np.empty(n)
    vs = np.empty(n, np.bool_)
    w = np.empty(n)
    w_new = np.empty(n)
    r = np.empty(n)
    buf = np.empty(n)
    band = np.empty(n + 1)
    inlier = np.empty(n, np.bool_)
    num = np.empty(channels)
    fit = np.empty(4)
    for p in range(start, stop):
        j = (p - start) % BLOCK
        if j == 0:
            _load_block(images, valid, has_valid, p, min(BLOCK, stop - p), block, grey, usable)
        for i in range(n):
            xi = grey[j, i]
            vi = usable[j, i] and math.isfinite(xi)
            vs[i] = vi
            xs[i] = xi if vi else 0.0
        _rank_trim(xs, vs, n, dark_fraction, bright_fraction, buf, w)
        good = weighted_solve(xs, lights, w, n, min_samples, coplanar_tolerance, fit)
        gx, gy, gz, cond = fit[0], fit[1], fit[2], fit[3]
        if good:
            guess = -1.0                     # the last round's MAD, where the next one is looked for first
            for _ in range(max_iterations):
                norm = math.sqrt(gx * gx + gy * gy + gz * gz)
                threshold = shadow_cos * norm
                lit = 0
                for i in range(n):
                    predicted = lights[i, 0] * gx + lights[i, 1] * gy + lights[i, 2] * gz
                    ri = xs[i] - predicted
                    if vs[i] and predicted > threshold:
                        r[i] = ri
                        buf[lit] = abs(ri)
                        lit += 1
                    else:
                        r[i] = math.nan      # not lit: weight 0
                scale = math.inf
                if lit > 0:
                    mad = _median_near(buf, lit, guess, band)
                    guess = mad
                    s = MAD_TO_SIGMA * mad
                    if math.isfinite(s) and s > 0.0:
                        scale = s
                inv = 1.0 / (cutoff * scale)
                for i in range(n):           # the biweights
                    u = r[i] * inv
                    t = 1.0 - u * u
                    w_new[i] = t * t if t > 0.0 else 0.0   # NaN (not lit) gives 0 too
                if not weighted_solve(xs, lights, w_new, n, min_samples, coplanar_tolerance, fit):
                    break                    # degenerate: the pixel keeps its last fit (and would again)
                hx, hy, hz = fit[0], fit[1], fit[2]
                norm_new = math.sqrt(hx * hx + hy * hy + hz * hz)
                moved = 0.0                  # cosine between the two normals (0 if either is 0)
                if norm > 0.0 and norm_new > 0.0:
                    moved = (gx * hx + gy * hy + gz * hz) / (norm * norm_new)
                gx, gy, gz, cond = hx, hy, hz, fit[3]
                for i in range(n):
                    w[i] = w_new[i]
                if moved >= cos_tolerance:
                    break
        for i in range(n):
            inlier[i] = good and w[i] > 0.0
        _finish_pixel(block, grey, inlier, j, lights, gx, gy, gz, cond, good, p, num,
                      normal, albedo, residual, confidence, samples, unsolved)
