"""Joint refinement: normals and albedo refitted with the specular lobe in the model."""
import numpy as np
import pytest

from glossscan_core.geometry import angular_error_deg
from glossscan_core.imageio import read_exr
from glossscan_core.normals.photometric_stereo import least_squares
from glossscan_core.reconstruct import reconstruct
from glossscan_core.gloss.refine import refine_pixels
from glossscan_core.scanner import geometry_lights
from glossscan_core.synthetic import synthetic_sheet, write_synthetic_session
from support import calibrated_passes


def test_refinement_recovers_normals_from_noise_free_model_data():
    """Three 45° lamps plus the reflector, σ 0.15: photometric stereo is biased by the highlights."""
    sheet = synthetic_sheet("bumps", (64, 64), 300, sigma=0.15, k=0.3, seed=5)
    lights = np.array([d for _, d, _ in geometry_lights("three-light")])
    images = calibrated_passes(sheet, lights, 16, read_noise=0.0, shot_noise=0.0)
    ps = least_squares(images[:3], lights[:3])
    before = angular_error_deg(ps.normal, sheet.normal)
    assert before.mean() > 2.0                      # measured 4.4°: the bias to remove
    res = refine_pixels(images.reshape(4, -1, 3), lights, np.ones((4, sheet.k.size), bool), ps.normal.reshape(-1, 3),
                        sheet.sigma.ravel(), sheet.k.ravel())
    after = angular_error_deg(res.normal, sheet.normal.reshape(-1, 3))
    # measured: mean 0.0005°, max 0.003° (16-bit quantisation only)
    assert after.mean() < 0.01 and after.max() < 0.05
    np.testing.assert_allclose(res.albedo, sheet.albedo.reshape(-1, 3), atol=0.01)
    assert res.cost_end < res.cost_start and res.change_deg[0] > res.change_deg[-1]


@pytest.fixture(scope="module")
def glossy_session(tmp_path_factory):
    folder = tmp_path_factory.mktemp("glossy") / "session"
    sheet = synthetic_sheet("bumps", (96, 96), 300, sigma=0.15, k=0.3, seed=0)
    write_synthetic_session(sheet, folder, "three-light", 8, seed=0)
    return folder, sheet


def test_joint_refinement_removes_the_highlight_bias(glossy_session, tmp_path):
    folder, sheet = glossy_session
    plain = reconstruct(folder, tmp_path / "plain", joint_refinement=False)
    refined = reconstruct(folder, tmp_path / "refined")
    err_plain = angular_error_deg(read_exr(tmp_path / "plain" / "n_xyz.exr")[0], sheet.normal)
    err = angular_error_deg(read_exr(tmp_path / "refined" / "n_xyz.exr")[0], sheet.normal)
    assert plain["joint_refinement"]["applied"] is False
    # measured 8 bit with noise: 3.66° mean / 15.5° max before, 0.28° / 1.6° after
    assert err_plain.mean() > 2.5
    assert err.mean() < 0.6 and err.max() < 4.0
    jr = refined["joint_refinement"]
    assert jr["applied"] and jr["converged"]
    start, end = jr["regions"][0]["per_iteration"]      # σ, k with the sample's normals: the search's start, the fit
    assert start["mean_change_deg"] > 1.0 and end["iterations"] < 40
    per_lm_iteration = jr["pixels"]["mean_change_per_iteration_deg"]  # then every pixel of the image
    # measured 3.30° in the first step, 0.0105° in the tenth and last (REFINE_PIXEL_ITERATIONS)
    assert per_lm_iteration[0] > 1.0 and per_lm_iteration[-1] < 0.02
    assert jr["pixels"]["rms_residual_after"] < jr["pixels"]["rms_residual_before"]
    # σ and k of the refined fit: measured 0.1498, 0.3000 (the plain fit: 0.1704, 0.2865)
    region = refined["regions"][0]
    assert abs(region["sigma"] / 0.15 - 1) < 0.05 and abs(region["k"] / 0.3 - 1) < 0.05


def test_flat_sheet_stays_flat(tmp_path):
    sheet = synthetic_sheet("flat", (64, 64), 300, sigma=0.2, k=0.2)
    folder = write_synthetic_session(sheet, tmp_path / "session", "three-light", 8, seed=1)
    report = reconstruct(folder, tmp_path / "maps")
    err = angular_error_deg(read_exr(tmp_path / "maps" / "n_xyz.exr")[0], sheet.normal)
    assert report["joint_refinement"]["applied"]
    assert err.mean() < 0.6 and err.max() < 2.5      # measured 0.36° / 1.17° (8-bit noise)


def _two_lamp_model_data():
    """Noise-free 16-bit two-lamp + reflector passes (every light in the y–z plane) of a glossy sheet."""
    from glossscan_core.geometry import half_vector
    from glossscan_core.synthetic import gaussian_sheet
    from glossscan_core.normals.two_lamp import lamp_plane
    sheet = gaussian_sheet((48, 48), 300, 1.0, 0.4, centres=((0.3, 0.3), (0.7, 0.4), (0.45, 0.75)), sigma=0.25, k=0.4)
    lights = np.array([d for _, d, _ in geometry_lights("two-lamp")])
    x = calibrated_passes(sheet, lights, 16, read_noise=0.0, shot_noise=0.0)
    basis, _ = lamp_plane(lights[:2])
    planar = (lights @ basis, np.stack([half_vector(s) @ basis for s in lights]), np.array([0.0, 0.0, 1.0]) @ basis)
    u_true = (sheet.normal @ basis).reshape(-1, 2).astype(np.float64)
    return sheet, x.reshape(3, -1, 3), np.ones((3, 48 * 48), bool), planar, u_true


def test_in_plane_model_recovers_gloss_albedo_and_normals():
    """Coplanar lights: σ, k, the albedo's scale per channel and u jointly from a perturbed start."""
    from glossscan_core.gloss.refine import fit_in_plane_model, refine_in_plane
    sheet, images, valid, (l_in, h_in, z_in), u_true = _two_lamp_model_data()
    rho = sheet.albedo[0, 0].astype(np.float64)
    u0 = u_true + np.random.default_rng(0).normal(0, 0.02, u_true.shape)
    sigma, k, u, report = fit_in_plane_model(images, l_in, h_in, z_in, valid, u0,
                                             lambda s, kk, *f: rho * np.exp(np.asarray(f)), 0.18, 0.3,
                                             (0.05, -0.05, 0.03), max_iterations=100)
    # measured: σ 0.250002, k 0.39989, albedo scale −1.9e-5, |u − u_true| ≤ 2.2e-5, 22 iterations
    assert abs(sigma - 0.25) < 1e-3 and abs(k - 0.4) < 2e-3
    assert np.abs(report["extra"]).max() < 1e-3 and np.abs(u - u_true).max() < 1e-3
    assert report["cost_end"] < 1e-3 * report["cost_start"]
    u_px, cost = refine_in_plane(images, l_in, h_in, z_in, valid, u0, rho, 0.25, 0.4)
    assert np.abs(u_px - u_true).max() < 1e-3                          # measured 1.1e-5 (start: 0.078)
    assert np.all(np.linalg.norm(u_px, axis=-1) <= 1.0 + 1e-9)


@pytest.mark.parametrize("factor", [np.inf, None])
def test_region_gloss_is_not_steered_by_outlier_pixels(factor, monkeypatch):
    """Near-matte paper (σ 0.35, k 0.05) with 2 % of its pixels off the model (a misregistered edge):
    the region search and fit cap/trim those pixels; with the cap off (factor ∞) the lobe is lost."""
    from glossscan_core.gloss import fit
    if factor is not None:
        monkeypatch.setattr(fit, "SEARCH_OUTLIER_FACTOR", factor)
    sheet = synthetic_sheet("bumps", (48, 48), 300, sigma=0.35, k=0.05, seed=2)
    lights = np.array([d for _, d, _ in geometry_lights("three-light")])
    images = calibrated_passes(sheet, lights, 16, seed=2)
    images = images.reshape(len(lights), -1, 3)
    rng = np.random.default_rng(2)
    bad = rng.choice(images.shape[1], images.shape[1] // 50, replace=False)
    images[rng.integers(0, len(lights), bad.size), bad] += 0.4
    normal = least_squares(images[:3].reshape(3, 48, 48, 3), lights[:3]).normal.reshape(-1, 3)
    valid = np.ones(images.shape[:2], bool)
    sigma, k, _ = fit.search_gloss(images, lights, valid, normal, max_pixels=1500)
    if k > 0:
        sigma, k, _ = fit.fit_region_model(images, lights, valid, normal, sigma, k)
    print(f"factor {factor}: σ {sigma:.3f} k {k:.4f}")
    if factor is None:
        assert abs(sigma / 0.35 - 1) < 0.15 and abs(k / 0.05 - 1) < 0.15
    else:
        assert k == 0 or abs(k / 0.05 - 1) > 0.15


def test_region_gloss_on_noise_free_data_keeps_every_pixel():
    """With no noise most pixel costs are 0 at the truth: the outlier cap must not drop them all."""
    from glossscan_core.gloss import fit
    assert fit._outlier_cap(np.zeros(10)) == np.inf
    assert fit._outlier_cap(np.array([0.0, 1.0, 1.0])) == fit.SEARCH_OUTLIER_FACTOR


@pytest.mark.parametrize("albedo, bounded", [(0.5, False), (0.0, True)])
def test_region_gloss_bounds_the_albedo_only_where_the_unbounded_fit_goes_negative(albedo, bounded):
    """A black glossy ink (ρ 0) reads a negative albedo on most pixels from noise alone: its fit is
    redone with ρ ≥ 0; a coloured sheet keeps the unbounded fit. Both recover σ, k."""
    from glossscan_core.gloss import fit
    sheet = synthetic_sheet("bumps", (40, 40), 300, sigma=0.2, k=0.3, seed=4)
    sheet.albedo[:] = albedo
    lights = np.array([d for _, d, _ in geometry_lights("three-light")])
    images = calibrated_passes(sheet, lights, 16, seed=4).reshape(len(lights), -1, 3)
    normal = sheet.normal.reshape(-1, 3)     # photometric stereo has no diffuse light to work with on black
    sigma, k, history = fit.fit_region_model(images, lights, np.ones(images.shape[:2], bool), normal, 0.25, 0.2)
    # measured: ρ 0.5 σ 0.1998, k 0.3000 unbounded; ρ 0 σ 0.1985, k 0.2983 bounded
    assert history[-1]["albedo_bounded"] is bounded
    assert abs(sigma / 0.2 - 1) < 0.02 and abs(k / 0.3 - 1) < 0.02
