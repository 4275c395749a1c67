"""The compiled per-pixel fit of the full model against an independent float64 reference."""
import numpy as np
import pytest
from scipy.optimize import least_squares as scipy_least_squares

from glossscan_core.geometry import angular_error_deg, gradients_from_normals, half_vector, normals_from_gradients
from glossscan_core.gloss import pixel_lm
from glossscan_core.gloss.refine import fit_pixels, grid_normals, grid_start
from glossscan_core.normals.photometric_stereo import least_squares
from glossscan_core.reflectance import MIN_COS_THETA, SIGMA_MIN
from glossscan_core.scanner import geometry_lights
from glossscan_core.synthetic import synthetic_sheet
from support import calibrated_passes


def reference_residual(p, q, samples, lights, valid, sigma, k):
    """Residual (N·C,) of one pixel in float64, written out from eq. (1) with the albedo eliminated."""
    n = np.array([-p, -q, 1.0]) / np.sqrt(1.0 + p * p + q * q)
    shading = np.maximum(lights @ n, 0.0) * valid
    alpha = np.arccos(np.clip(half_vector(lights) @ n, -1.0, 1.0))
    lobe = np.where(shading > 0, k * np.exp(-alpha ** 2 / (2 * max(sigma, SIGMA_MIN) ** 2)) / max(n[2], MIN_COS_THETA), 0)
    y = samples - lobe[:, None]
    albedo = shading @ y / max(shading @ shading, 1e-8)
    return (valid[:, None] * (y - shading[:, None] * albedo)).ravel(), albedo


SIGMA, K = 0.11, 0.95


@pytest.fixture(scope="module")
def gold_bumps():
    """Steep glossy bumps (the paper's gold sticker: σ 0.11, k 0.95), three lamps + reflector, 16 bits with noise."""
    sheet = synthetic_sheet("bumps", (40, 40), 300, sigma=SIGMA, k=K, seed=3)
    lights = np.array([d for _, d, _ in geometry_lights("three-light")])
    images = calibrated_passes(sheet, lights, 16).reshape(4, -1, 3)
    valid = (images < 0.98).all(axis=2)          # clipped samples are left out
    start = least_squares(images[:3].reshape(3, 40, 40, 3), lights[:3]).normal.reshape(-1, 3)
    return sheet, lights, images, valid, start


def test_normal_equations_are_exact(gold_bumps):
    """Cost, albedo and JᵀJ, Jᵀr of the kernel against central differences of the float64 reference,
    on pixels with clipped samples, unlit lamps and strong lobes."""
    sheet, lights, images, valid, start = gold_bumps
    im, va, li, ha = pixel_lm.as_kernel_inputs(images, valid, lights)
    p, q = gradients_from_normals(start, min_nz=0.2)
    sigma, k = SIGMA, K
    clipped = np.flatnonzero(~valid.all(axis=0))
    assert clipped.size > 0
    h = 1e-6
    for j in [*np.random.default_rng(0).choice(images.shape[1], 12, replace=False), *clipped[:4]]:
        albedo, scratch, eq = np.empty(3), np.empty((4, 7)), np.empty(5)
        cost = pixel_lm._evaluate(p[j], q[j], im, va, j, li, ha, sigma, k, albedo, scratch, eq)
        args = (images[:, j].astype(np.float64), lights, valid[:, j].astype(float), sigma, k)
        r, rho = reference_residual(p[j], q[j], *args)
        jp = (reference_residual(p[j] + h, q[j], *args)[0] - reference_residual(p[j] - h, q[j], *args)[0]) / (2 * h)
        jq = (reference_residual(p[j], q[j] + h, *args)[0] - reference_residual(p[j], q[j] - h, *args)[0]) / (2 * h)
        np.testing.assert_allclose(cost, r @ r, rtol=1e-9)
        np.testing.assert_allclose(albedo, rho, rtol=1e-6, atol=1e-9)
        scale = max(jp @ jp, jq @ jq)
        np.testing.assert_allclose(eq[:3], [jp @ jp, jp @ jq, jq @ jq], rtol=1e-4, atol=1e-6 * scale)
        np.testing.assert_allclose(eq[3:], [jp @ r, jq @ r], rtol=1e-4, atol=1e-6 * np.sqrt(scale * (r @ r)))


def test_fit_reaches_the_minimum_of_an_independent_solver(gold_bumps):
    """From the same starts, scipy's trust-region least squares on the float64 reference and the
    kernel end at the same normals and albedo (the kernel's cost no higher)."""
    sheet, lights, images, valid, start = gold_bumps
    pick = np.random.default_rng(1).choice(images.shape[1], 60, replace=False)
    sigma, k = SIGMA, K
    res = fit_pixels(images[:, pick], lights, valid[:, pick], start[pick], np.full(60, sigma), np.full(60, k),
                     max_iterations=100, tolerance_deg=1e-6)
    p0, q0 = gradients_from_normals(start[pick], min_nz=0.2)
    ref_normal, ref_albedo, ref_cost = [], [], []
    for i, j in enumerate(pick):
        args = (images[:, j].astype(np.float64), lights, valid[:, j].astype(float), sigma, k)
        fit = scipy_least_squares(lambda x: reference_residual(x[0], x[1], *args)[0], [p0[i], q0[i]],
                                  xtol=1e-14, ftol=1e-14, gtol=1e-14)
        ref_normal.append(normals_from_gradients(*fit.x))
        ref_albedo.append(reference_residual(*fit.x, *args)[1])
        ref_cost.append(2 * fit.cost)
    same = angular_error_deg(res.normal, np.array(ref_normal))
    assert same.max() < 1e-3, same            # measured: 2.3e-4° at most
    np.testing.assert_allclose(res.albedo, np.array(ref_albedo), atol=1e-5)
    assert np.all(res.pixel_cost <= np.array(ref_cost) * (1 + 1e-6) + 1e-12)
    assert res.iterations <= 100 and res.cost_end <= res.cost_start


def test_grid_start_picks_the_least_cost_normal(gold_bumps):
    sheet, lights, images, valid, _ = gold_bumps
    pick = np.arange(0, images.shape[1], 97)
    best = grid_start(images[:, pick], lights, valid[:, pick], np.full(pick.size, SIGMA),
                      np.full(pick.size, K))
    grid = grid_normals().astype(np.float64)
    for i, j in enumerate(pick):
        args = (images[:, j].astype(np.float64), lights, valid[:, j].astype(float), SIGMA, K)
        costs = [np.sum(reference_residual(-n[0] / n[2], -n[1] / n[2], *args)[0] ** 2) for n in grid]
        np.testing.assert_allclose(np.sum(reference_residual(-best[i, 0] / best[i, 2], -best[i, 1] / best[i, 2],
                                                             *args)[0] ** 2), min(costs), rtol=1e-6)
