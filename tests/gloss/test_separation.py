"""Specular separation (paper §3.3): the lobe recovered, its noise floor, and the near-matte paper it must not lose."""
import numpy as np

from glossscan_core.geometry import direction_from_angles
from glossscan_core.gloss.separation import (
    estimate_noise,
    region_noise,
    separate_specular,
)
from glossscan_core.reconstruct import reconstruct
from glossscan_core.reflectance import lobe_angles, render
from glossscan_core.relight import load_maps
from glossscan_core.synthetic import SheetMaps, synthetic_sheet, write_synthetic_session


def test_region_noise_reads_the_noise_not_the_model_error():
    """Two regions: smooth negative model error (normals off) plus noise 0.001, and noise 0.004 alone."""
    rng = np.random.default_rng(0)
    h, w = 120, 160
    labels = np.zeros((h, w), np.int32)
    labels[:, w // 2:] = 1
    yy, xx = np.mgrid[0:h, 0:w]
    # smooth, up to −0.06 (a wave of 250 px; one of 60 px reads 0.00157: its slope adds to the noise)
    model_error = -0.03 * (1 + np.sin(xx / 40.0) * np.cos(yy / 11.0))
    residual = np.where(labels == 0, model_error + rng.normal(0, 0.001, (h, w)), rng.normal(0, 0.004, (h, w)))
    residual = residual.astype(np.float32)
    valid = np.ones((h, w), bool)
    valid[:5] = False
    sigma, floor = region_noise(residual, valid, labels, 2)
    assert abs(sigma[0] / 0.001 - 1) < 0.05 and abs(sigma[1] / 0.004 - 1) < 0.05   # measured 1.5 %, 0.4 % off
    np.testing.assert_allclose(floor, 3 * sigma)
    # the negative residuals see the model error: 0.040, 40× the noise
    assert estimate_noise(residual, valid & (labels == 0)) > 10 * sigma[0]
    # a noise-free region reads 0 and gets the least floor, 1e-4; one without 16 pairs of its own
    # (here: no pixel at all) takes the sheet-wide value
    sigma, floor = region_noise(np.zeros((8, 8), np.float32), np.ones((8, 8), bool), np.zeros((8, 8), int), 2,
                                global_sigma=0.002)
    assert sigma[0] == 0.0 and floor[0] == 1e-4 and sigma[1] == 0.002


def test_near_matte_paper_beside_glossy_ink_keeps_its_lobe():
    """Forward model (three-light, 128 px): a near-matte paper (σ 0.36, k 0.05) beside a glossy ink
    (σ 0.08, k 0.3) on steep bumps. The paper's broad lobe reaches the 45° lamps, photometric stereo
    folds it into the albedo (+0.04), so the reflector residual left for the paper is small
    (mean ≈ 0.011); the model error of the normals then raised a noise floor read from negative
    residuals to 0.025 and the paper came out matte (σ 1, k 0). The floor from pixel differences
    keeps the paper, and the joint refinement then separates lobe and albedo."""
    m = synthetic_sheet("print", (128, 128), 300.0, sigma=0.1, k=0.2, seed=0)
    ink = m.albedo[..., 0] < 0.3
    albedo = m.albedo.copy()
    albedo[~ink] = (0.82, 0.80, 0.74)
    sheet = SheetMaps(albedo, m.normal, m.height, np.where(ink, 0.08, 0.36).astype(np.float32),
                      np.where(ink, 0.30, 0.05).astype(np.float32), m.dpi)
    import tempfile
    from pathlib import Path
    with tempfile.TemporaryDirectory() as tmp:
        write_synthetic_session(sheet, Path(tmp) / "s", "three-light", seed=0)
        report = reconstruct(Path(tmp) / "s", Path(tmp) / "m")
        a, _, sigma, k = load_maps(Path(tmp) / "m")
    assert report["method"] == "psn"
    paper = ~ink
    assert not any(r["matte"] for r in report["regions"])
    # measured: paper σ 0.3622, k 0.0502, albedo within 1e-4; ink σ 0.0826 (3 %), k 0.296 (1.3 %)
    assert abs(np.median(sigma[paper]) / 0.36 - 1) < 0.05
    assert abs(np.median(k[paper]) / 0.05 - 1) < 0.05
    assert np.abs(a[paper].mean(axis=0) - (0.82, 0.80, 0.74)).max() < 0.005
    assert abs(np.median(sigma[ink]) / 0.08 - 1) < 0.08 and abs(np.median(k[ink]) / 0.30 - 1) < 0.05


def test_specular_separation_recovers_the_lobe():
    sheet = synthetic_sheet("bumps", (64, 64), 300)
    reflector = direction_from_angles(85, -90)
    image = render(sheet.albedo, sheet.normal, reflector, sheet.sigma, sheet.k)
    comp = separate_specular(image, sheet.albedo, sheet.normal, reflector)
    alpha, cos_theta = lobe_angles(sheet.normal, reflector.astype(np.float32))
    true = sheet.k * np.exp(-alpha**2 / (2 * sheet.sigma**2)) / cos_theta
    np.testing.assert_allclose(comp.specular, true, atol=1e-5)
