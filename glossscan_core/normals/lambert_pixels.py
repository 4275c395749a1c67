"""Compiled per-pixel least-squares photometric stereo and its per-pixel outputs (numba), for
:mod:`glossscan_core.normals.photometric_stereo`.

:func:`least_squares_pixels` fits g = ρn to a pixel's valid grey samples by the 3 × 3 normal
equations Σ s sᵀ g = Σ x s — the exact least-squares solution for whatever samples are valid
there, solved by the adjugate, its conditioning from the closed-form eigenvalues — and
:func:`_finish_pixel` turns a pixel's g into its normal, colour albedo, residual, confidence and
sample count. The loops over pixels run without the GIL, so the pixel chunks of
:mod:`glossscan_core.parallel` use every core.

Memory: the stack is (N, P, C), so one pixel's N samples lie N pages apart. The pixels are taken in
blocks of ``BLOCK``: a block's samples are copied light by light (contiguous reads) into a small
buffer, pixel-major, and each pixel is then solved from there. Read pixel by pixel from the stack
instead, the solve ran at about 2 GB/s (a TLB miss per sample). The grey sample is the float32 mean
over the channels, as :func:`photometric_stereo.grey` computes it; each pixel's arithmetic is float64.
"""
import math

import numpy as np

from ..compiled import kernel

#: pixels per block copied out of the stack
BLOCK = 64


@kernel(inline="always")
def _solve_sums(a00, a01, a02, a11, a12, a22, b0, b1, b2, used, min_samples, tolerance, out):
    """Solve the normal equations A g = b of ``used`` samples (A's upper triangle, b): out[:3] = g,
    out[3] = sqrt(λ_min/λ_max) of A (the σ_min/σ_max of the weighted light matrix). Returns whether
    the system is usable (≥ min_samples samples, conditioning ≥ tolerance); g is 0 when it is not."""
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



@kernel(inline="always")
def _normal_sums(x, lights, w, n):
    """One pixel's weighted normal equations: the six entries of Σ w s sᵀ, the three of Σ w x s and
    the count of samples with w > 0. x (N,) samples, w (N,) weights (bool: valid or not)."""
    a00 = a01 = a02 = a11 = a12 = a22 = 0.0
    b0 = b1 = b2 = 0.0
    used = 0
    for i in range(n):
        wi = 1.0 * w[i]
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
    return a00, a01, a02, a11, a12, a22, b0, b1, b2, used


@kernel(inline="always")
def weighted_solve(x, lights, w, n, min_samples, tolerance, out):
    """Weighted least squares of one pixel: out[:3] = g, out[3] = sqrt(λ_min/λ_max) of Σ w s sᵀ.
    Returns whether the system is usable (≥ min_samples weighted samples, conditioning ≥ tolerance);
    g is 0 when it is not."""
    a00, a01, a02, a11, a12, a22, b0, b1, b2, used = _normal_sums(x, lights, w, n)
    return _solve_sums(a00, a01, a02, a11, a12, a22, b0, b1, b2, used, min_samples, tolerance, out)


@kernel(inline="always")
def _load_block(images, valid, has_valid, b0, count, buf, xs, vs):
    """Copy pixels b0…b0+count−1 of images (N, P, C) into buf (BLOCK, N, C), their grey samples into
    xs (BLOCK, N) float64 and their validity (all True unless ``has_valid``) into vs (BLOCK, N)."""
    n, _, channels = images.shape
    for i in range(n):
        for j in range(count):
            p = b0 + j
            total = images[i, p, 0]
            buf[j, i, 0] = total
            for c in range(1, channels):
                t = images[i, p, c]
                buf[j, i, c] = t
                total = total + t
            if channels > 1:
                total = total / np.float32(channels)
            xs[j, i] = total
            vs[j, i] = valid[i, p] if has_valid else True


@kernel(inline="always")
def _finish_pixel(buf, xs, use, j, lights, gx, gy, gz, cond, good, p, num,
                  normal, albedo, residual, confidence, samples, unsolved):
    """Outputs of pixel p (block row j) from g = ρn over the samples ``use`` (N,) marks:
    n = g/|g| (+z where not good or |g| ≤ 1e-8), ρ_c = Σ x_c ŝ / Σ ŝ² with ŝ = max(0, n·s), the RMS of
    grey − |g|·ŝ, confidence = cond × (1 − RMS / mean |grey|) clipped to [0, 1], the count of samples.
    ``num``: (C,) work space."""
    n, channels = buf.shape[1], buf.shape[2]
    rho = math.sqrt(gx * gx + gy * gy + gz * gz)
    good = good and rho > 1e-8
    if good:
        nx, ny, nz = gx / rho, gy / rho, gz / rho
    else:
        nx, ny, nz = 0.0, 0.0, 1.0
    for c in range(channels):
        num[c] = 0.0
    den = 0.0
    square = 0.0
    signal = 0.0
    count = 0
    for i in range(n):
        if not use[i]:
            continue
        count += 1
        shade = nx * lights[i, 0] + ny * lights[i, 1] + nz * lights[i, 2]
        if shade < 0.0:
            shade = 0.0
        for c in range(channels):
            num[c] += shade * buf[j, i, c]
        den += shade * shade
        xi = xs[j, i]
        e = xi - rho * shade
        square += e * e
        signal += abs(xi)
    per_sample = max(count, 1)
    rms = math.sqrt(square / per_sample)
    explained = min(max(1.0 - rms / max(signal / per_sample, 1e-8), 0.0), 1.0)
    normal[p, 0] = nx
    normal[p, 1] = ny
    normal[p, 2] = nz
    for c in range(channels):
        albedo[p, c] = num[c] / den if good and den > 1e-12 else 0.0
    residual[p] = rms if good else math.nan
    confidence[p] = cond * explained if good else 0.0
    samples[p] = count
    unsolved[p] = not good


@kernel()
def least_squares_pixels(images, valid, has_valid, lights, start, stop, coplanar_tolerance,
                         normal, albedo, residual, confidence, samples, unsolved):
    """Least squares of pixels start…stop−1: images (N, P, C) float32, valid (N, P) bool (read only
    when ``has_valid``), lights (N, 3) float64 → normal (P, 3), albedo (P, C), residual, confidence
    (P,) float32, samples (P,) int32, unsolved (P,) bool. A pixel with fewer than 3 valid samples or a
    conditioning under ``coplanar_tolerance`` is unsolved."""
    n, _, channels = images.shape
    buf = np.empty((BLOCK, n, channels), np.float32)
    xs = np.empty((BLOCK, n))
    vs = np.empty((BLOCK, n), np.bool_)
    num = np.empty(channels)
    fit = np.empty(4)
    # a pixel whose every sample is valid (nearly all of a scan) has the whole light matrix: its
    # inverse normal matrix and conditioning once, not an eigen-decomposition per pixel
    inverse = np.zeros((3, 3))
    full_ok = False
    full_cond = 0.0
    ones = np.ones(n)
    a00, a01, a02, a11, a12, a22, _, _, _, _ = _normal_sums(ones, lights, ones, n)
    for k in range(3):
        e = np.zeros(3)
        e[k] = 1.0
        full_ok = _solve_sums(a00, a01, a02, a11, a12, a22, e[0], e[1], e[2], n, 3, coplanar_tolerance, fit)
        full_cond = fit[3]
        inverse[0, k], inverse[1, k], inverse[2, k] = fit[0], fit[1], fit[2]
    for b0 in range(start, stop, BLOCK):
        count = min(BLOCK, stop - b0)
        _load_block(images, valid, has_valid, b0, count, buf, xs, vs)
        for j in range(count):
            a00, a01, a02, a11, a12, a22, b0_, b1, b2, used = _normal_sums(xs[j], lights, vs[j], n)
            if used == n:
                good = full_ok
                fit[0] = inverse[0, 0] * b0_ + inverse[0, 1] * b1 + inverse[0, 2] * b2
                fit[1] = inverse[1, 0] * b0_ + inverse[1, 1] * b1 + inverse[1, 2] * b2
                fit[2] = inverse[2, 0] * b0_ + inverse[2, 1] * b1 + inverse[2, 2] * b2
                fit[3] = full_cond
            else:
                good = _solve_sums(a00, a01, a02, a11, a12, a22, b0_, b1, b2, used, 3, coplanar_tolerance, fit)
            _finish_pixel(buf, xs, vs[j], j, lights, fit[0], fit[1], fit[2], fit[3], good, b0 + j, num,
                          normal, albedo, residual, confidence, samples, unsolved)

