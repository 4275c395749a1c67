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

Each weighted system is the 3 × 3 normal equations Σ w s sᵀ g = Σ w x s, accumulated in local
scalars; its conditioning sqrt(λ_min/λ_max) comes from the closed-form eigenvalues of a symmetric
3 × 3 matrix and it is solved by its adjugate. Pixels are independent and the loop over a range of
them runs without the GIL (``nogil``), so the pixel chunks of :mod:`glossscan_core.parallel` use
every core. Samples are float32; each pixel's arithmetic is float64.
"""
import math

import numpy as np
from numba import njit

#: 1/Φ⁻¹(3/4): the MAD of a normal sample times this is its standard deviation
MAD_TO_SIGMA = 1.4826


#: ranges this short are finished by insertion sort
SMALL = 12


@njit(cache=True, nogil=True, inline="always")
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


@njit(cache=True, nogil=True, inline="always")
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


@njit(cache=True, nogil=True, inline="always")
def _solve(x, lights, w, n, min_samples, tolerance, out):
    """Weighted least squares of one pixel: out[:3] = g, out[3] = sqrt(λ_min/λ_max) of Σ w s sᵀ.
    Returns whether the system is usable (≥ min_samples weighted samples, conditioning ≥ tolerance);
    g is 0 when it is not."""
    a00 = a01 = a02 = a11 = a12 = a22 = 0.0
    b0 = b1 = b2 = 0.0
    used = 0
    for i in range(n):
        wi = w[i]
        if wi > 0.0:
            used += 1
            sx, sy, sz = lights[i, 0], lights[i, 1], lights[i, 2]
            wsx, wsy, wsz = wi * sx, wi * sy, wi * sz
            a00 += wsx * sx
            a01 += wsx * sy
            a02 += wsx * sz
            a11 += wsy * sy
            a12 += wsy * sz
            a22 += wsz * sz
            xi = x[i]
            b0 += wsx * xi
            b1 += wsy * xi
            b2 += wsz * xi
    return _solve_sums(a00, a01, a02, a11, a12, a22, b0, b1, b2, used, min_samples, tolerance, out)


@njit(cache=True, nogil=True, inline="always")
def _solve_sums(a00, a01, a02, a11, a12, a22, b0, b1, b2, used, min_samples, tolerance, out):
    """:func:`_solve` from its sums: the normal equations A g = b (A's upper triangle) of ``used`` samples."""
    # eigenvalues of the symmetric 3 × 3 (trigonometric form; Smith 1961)
    q = (a00 + a11 + a22) / 3.0
    off = a01 * a01 + a02 * a02 + a12 * a12
    d0, d1, d2 = a00 - q, a11 - q, a22 - q
    p2 = d0 * d0 + d1 * d1 + d2 * d2 + 2.0 * off
    if p2 <= 0.0:
        e_max = e_min = q
    else:
        p = math.sqrt(p2 / 6.0)
        inv = 1.0 / p
        c00, c11, c22 = d0 * inv, d1 * inv, d2 * inv
        c01, c02, c12 = a01 * inv, a02 * inv, a12 * inv
        det = (c00 * (c11 * c22 - c12 * c12) - c01 * (c01 * c22 - c12 * c02)
               + c02 * (c01 * c12 - c11 * c02))
        r = min(max(0.5 * det, -1.0), 1.0)
        phi = math.acos(r) / 3.0
        e_max = q + 2.0 * p * math.cos(phi)
        e_min = q + 2.0 * p * math.cos(phi + 2.0 * math.pi / 3.0)
    conditioning = math.sqrt(max(e_min, 0.0) / max(e_max, 1e-300))
    out[3] = conditioning
    if used < min_samples or not conditioning >= tolerance:
        out[0] = out[1] = out[2] = 0.0
        return False
    # adjugate solve
    m00 = a11 * a22 - a12 * a12
    m01 = a02 * a12 - a01 * a22
    m02 = a01 * a12 - a02 * a11
    m11 = a00 * a22 - a02 * a02
    m12 = a01 * a02 - a00 * a12
    m22 = a00 * a11 - a01 * a01
    det = a00 * m00 + a01 * m01 + a02 * m02
    inv_det = 1.0 / det
    out[0] = (m00 * b0 + m01 * b1 + m02 * b2) * inv_det
    out[1] = (m01 * b0 + m11 * b1 + m12 * b2) * inv_det
    out[2] = (m02 * b0 + m12 * b1 + m22 * b2) * inv_det
    return True


@njit(cache=True, nogil=True, inline="always")
def _rank_trim(x, valid, n, dark_fraction, bright_fraction, buf, w):
    """w[i] = 1 for the valid samples whose rank (by value, ties by index) lies in
    [⌊dark·count⌋, count − ⌊bright·count⌋), else 0."""
    count = 0
    for i in range(n):
        if valid[i]:
            buf[count] = x[i]
            count += 1
    lo = int(math.floor(dark_fraction * count))
    hi = count - int(math.floor(bright_fraction * count))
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


@njit(cache=True, nogil=True)
def robust_pixels(x, valid, lights, start, stop, dark_fraction, bright_fraction, shadow_cos, cutoff,
                  max_iterations, cos_tolerance, min_samples, coplanar_tolerance, g, conditioning, ok, inlier):
    """Robust fits of pixels start…stop−1 of x (N, P) float32, valid (N, P) bool, lights (N, 3)
    float64, into g (P, 3) float32, conditioning (P,) float32, ok (P,) bool, inlier (N, P) bool."""
    n = x.shape[0]
    xs = np.empty(n)
    vs = np.empty(n, np.bool_)
    w = np.empty(n)
    w_new = np.empty(n)
    r = np.empty(n)
    buf = np.empty(n)
    fit = np.empty(4)
    for p in range(start, stop):
        for i in range(n):
            xi = np.float64(x[i, p])
            vi = valid[i, p] and math.isfinite(xi)
            vs[i] = vi
            xs[i] = xi if vi else 0.0
        _rank_trim(xs, vs, n, dark_fraction, bright_fraction, buf, w)
        good = _solve(xs, lights, w, n, min_samples, coplanar_tolerance, fit)
        gx, gy, gz, cond = fit[0], fit[1], fit[2], fit[3]
        if good:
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
                    s = MAD_TO_SIGMA * _median(buf, lit)
                    if math.isfinite(s) and s > 0.0:
                        scale = s
                inv = 1.0 / (cutoff * scale)
                # the biweights, and the normal equations they weight, in one pass
                a00 = a01 = a02 = a11 = a12 = a22 = 0.0
                b0 = b1 = b2 = 0.0
                used = 0
                for i in range(n):
                    u = r[i] * inv
                    t = 1.0 - u * u
                    wi = t * t if t > 0.0 else 0.0   # NaN (not lit) gives 0 too
                    w_new[i] = wi
                    if wi > 0.0:
                        used += 1
                        sx, sy, sz = lights[i, 0], lights[i, 1], lights[i, 2]
                        wsx, wsy, wsz = wi * sx, wi * sy, wi * sz
                        a00 += wsx * sx
                        a01 += wsx * sy
                        a02 += wsx * sz
                        a11 += wsy * sy
                        a12 += wsy * sz
                        a22 += wsz * sz
                        xi = xs[i]
                        b0 += wsx * xi
                        b1 += wsy * xi
                        b2 += wsz * xi
                if not _solve_sums(a00, a01, a02, a11, a12, a22, b0, b1, b2, used, min_samples, coplanar_tolerance,
                                   fit):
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
        g[p, 0] = gx
        g[p, 1] = gy
        g[p, 2] = gz
        conditioning[p] = cond
        ok[p] = good
        for i in range(n):
            inlier[i, p] = good and w[i] > 0.0
