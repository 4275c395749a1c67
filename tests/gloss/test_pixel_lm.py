"""The compiled per-pixel fit of the full model against an independent float64 reference."""
import numpy as np
import pytest
from scipy.optimize import least_squares as scipy_least_squares

from glossscan_core.geometry import angular_error_deg, gradients_from_normals, half_vector, normals_from_gradients
from glossscan_core.gloss import pixel_lm
from glossscan_core.gloss.refine import fit_pixels, grid_normals, grid_start, model_residual, refine_pixels
from glossscan_core.normals.photometric_stereo import least_squares
from glossscan_core.reflectance import ALBEDO_MIN, MIN_COS_THETA, SIGMA_MIN, torrance_sparrow
from glossscan_core.scanner import geometry_lights
from glossscan_core.synthetic import synthetic_sheet
from support import calibrated_passes


def reference_residual(p, q, samples, lights, valid, sigma, k, albedo_min=-np.inf):
    """Residual (N·C,) of one pixel in float64, written out from eq. (1) with the albedo eliminated
    (least squares under ρ ≥ ``albedo_min``: the unbounded value, clamped)."""
    n = np.array([-p, -q, 1.0]) / np.sqrt(1.0 + p * p + q * q)
    shading = np.maximum(lights @ n, 0.0) * valid
    alpha = np.arccos(np.clip(half_vector(lights) @ n, -1.0, 1.0))
    lobe = np.where(shading > 0, k * np.exp(-alpha ** 2 / (2 * max(sigma, SIGMA_MIN) ** 2)) / max(n[2], MIN_COS_THETA), 0)
    y = samples - lobe[:, None]
    albedo = np.maximum(shading @ y / max(shading @ shading, 1e-8), albedo_min)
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


def test_albedo_is_bounded_below_where_the_lobe_exceeds_the_data():
    """Samples darker than the lobe (a lobe less a Lambert term: the unbounded albedo is −0.2): the
    kernel's unbounded albedo is −0.2 at no cost; the region fit's residual under ρ ≥ 0 takes ρ = 0,
    the least squares under the bound, and costs the Lambert term left."""
    lights = np.array([d for _, d, _ in geometry_lights("three-light")])
    normal = np.array([[0.1, -0.05, 1.0]]) / np.linalg.norm([0.1, -0.05, 1.0])
    shading = np.maximum(lights @ normal[0], 0.0)
    lobe = np.array([torrance_sparrow(normal, s, 0.4, 1.2)[0] for s in lights])
    images = (lobe - 0.2 * shading)[:, None, None] * np.ones((1, 1, 3))
    valid = np.ones((4, 1), bool)
    im, va, li, ha = pixel_lm.as_kernel_inputs(images, valid, lights)
    p, q = gradients_from_normals(normal, min_nz=0.2)
    albedo, scratch, eq = np.empty(3), np.empty((4, 7)), np.empty(5)
    cost_free = pixel_lm._evaluate(p[0], q[0], im, va, 0, li, ha, 0.4, 1.2, albedo, scratch, eq)
    np.testing.assert_allclose(albedo, -0.2, rtol=1e-6)
    assert cost_free < 1e-12
    r, rho = reference_residual(p[0], q[0], images[:, 0].astype(np.float64), lights, valid[:, 0].astype(float),
                                0.4, 1.2, ALBEDO_MIN)
    r_np, albedo_np, _ = model_residual(p, q, images.astype(np.float32), lights, valid, np.float32([0.4]),
                                        np.float32([1.2]))
    np.testing.assert_array_equal(rho, ALBEDO_MIN)
    np.testing.assert_array_equal(albedo_np, ALBEDO_MIN)
    np.testing.assert_allclose(np.sum(r_np ** 2), r @ r, rtol=1e-4)
    np.testing.assert_allclose(r @ r, 3 * np.sum((0.2 * shading) ** 2), rtol=1e-4)


def test_refined_albedo_is_never_negative(gold_bumps):
    """The per-pixel search runs on the unbounded albedo; what refine_pixels returns is clipped, never
    below ALBEDO_MIN."""
    sheet, lights, images, valid, start = gold_bumps
    pick = np.arange(0, images.shape[1], 7)
    body = sheet.albedo.reshape(-1, 3)[pick]
    shading = np.maximum(np.einsum("ni,pi->np", lights, sheet.normal.reshape(-1, 3)[pick]), 0.0)
    dark = images[:, pick] - 1.5 * shading[..., None] * body * np.float32([0.0, 0.0, 1.0])   # ρ_b: −0.5 × its own
    res = refine_pixels(dark.astype(np.float32), lights, valid[:, pick], start[pick], np.full(pick.size, SIGMA),
                        np.full(pick.size, K))
    free = fit_pixels(dark.astype(np.float32), lights, valid[:, pick], start[pick], np.full(pick.size, SIGMA),
                      np.full(pick.size, K))
    assert (free.albedo < 0).any(axis=1).sum() > pick.size // 2
    assert res.albedo.min() >= ALBEDO_MIN


def test_best_normals_are_the_least_cost_ones_in_order(gold_bumps):
    """best_normals' m indices are the m lowest costs of the float64 reference, lowest first."""
    from glossscan_core.gloss.refine import best_normals, highlight_ring
    sheet, lights, images, valid, _ = gold_bumps
    pick = np.arange(0, images.shape[1], 211)
    ring = highlight_ring(half_vector(lights)[0], SIGMA)
    best = best_normals(*pixel_lm.as_kernel_inputs(images[:, pick], valid[:, pick], lights), ring,
                        np.full(pick.size, SIGMA), np.full(pick.size, K), 3)
    for i, j in enumerate(pick):
        args = (images[:, j].astype(np.float64), lights, valid[:, j].astype(float), SIGMA, K)
        costs = np.array([np.sum(reference_residual(-n[0] / n[2], -n[1] / n[2], *args)[0] ** 2) for n in ring])
        np.testing.assert_allclose(costs[best[i]], np.sort(costs)[:3], rtol=1e-6)


def dark_glossy_bumps():
    """A narrow, strong lobe over a dark body (σ 0.10, k 1.35, ρ ≈ 0.25: a tuning-half corpus
    sheet), 48 × 48 px under three lights and the reflector: (sheet, images (4, P, 3), lights, valid,
    photometric stereo's normals (P, 3), σ (P,), k (P,)), refine_pixels' inputs after the sheet."""
    sheet = synthetic_sheet("bumps", (48, 48), 300, sigma=0.10, k=1.35, seed=6)
    sheet.albedo[:] = (0.27, 0.21, 0.26)
    lights = np.array([d for _, d, _ in geometry_lights("three-light")])
    images = calibrated_passes(sheet, lights, 16, read_noise=0.0, shot_noise=0.0).reshape(4, -1, 3)
    valid = (images < 0.98).all(axis=2)
    start = least_squares(images[:3].reshape(3, 48, 48, 3), lights[:3]).normal.reshape(-1, 3)
    p = start.shape[0]
    return sheet, images, lights, valid, start, np.full(p, 0.10), np.full(p, 1.35)


@pytest.mark.parametrize("highlight_lights", [0, 2])
def test_highlight_starts_leave_few_pixels_in_the_lambert_minimum(highlight_lights, monkeypatch):
    """Started where photometric stereo leaves them, the local fits and the grid keep highlight
    pixels of :func:`dark_glossy_bumps` in the minimum that takes the highlight into the albedo;
    the starts near the brightest samples' half vectors take them to their true normals."""
    from glossscan_core.gloss import refine
    monkeypatch.setattr(refine, "HIGHLIGHT_LIGHTS", highlight_lights)
    sheet, *inputs = dark_glossy_bumps()
    res = refine_pixels(*inputs)
    off = angular_error_deg(res.normal, sheet.normal.reshape(-1, 3)) > 5.0
    # measured: 61 of 2304 pixels > 5° off without these starts, 4 with them
    assert off.sum() < 10 if highlight_lights else off.sum() > 40
    if highlight_lights:     # the pixels the extra starts moved are marked (measured: 285 fixed, 313 marked)
        fixed = ~off & (angular_error_deg(refine_pixels(*inputs, multistart=False).normal, sheet.normal.reshape(-1, 3)) > 5)
        assert fixed.sum() > 150 and res.rescued[fixed].all()


def test_a_neighbours_start_stands_in_for_the_extra_starts():
    """Where the extra starts may not run (``may_restart`` False), the highlight pixels stay in the
    Lambert minimum, unless the fit starts from the neighbours' solution: here the true normals of
    every second row and column, interpolated as a band's start from its sheet stage."""
    from glossscan_core.reconstruct.tiles import BandParameters
    sheet, images, lights, valid, start, sigma, k = dark_glossy_bumps()
    truth = sheet.normal.reshape(-1, 3)
    never = np.zeros(start.shape[0], bool)
    gated = refine_pixels(images, lights, valid, start, sigma, k, may_restart=never)
    assert (angular_error_deg(gated.normal, truth) > 5).sum() > 150 and not gated.rescued.any()   # measured 290
    coarse = BandParameters("psn", None, None, None, 31, stride=2, refined_normal=sheet.normal[::2, ::2])
    neighbours = coarse.band_neighbour_start(slice(0, 48), 48)(slice(0, 48)).reshape(-1, 3)
    assert 0.05 < angular_error_deg(neighbours, truth).mean() < 2    # near, not at, the truth: measured 0.34°
    res = refine_pixels(images, lights, valid, start, sigma, k, may_restart=never, neighbour_start=neighbours)
    assert (angular_error_deg(res.normal, truth) > 5).sum() < 10                                 # measured 0
