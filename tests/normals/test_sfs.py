"""Zheng–Chellappa shape from shading with the specular term (paper §3.2) on simulated one-lamp scans."""
import json

import numpy as np
import pytest

from glossscan_core.geometry import angular_error_deg
from glossscan_core.imageio import read_exr
from glossscan_core.reconstruct import reconstruct
from glossscan_core.reflectance import lambert
from glossscan_core.errors import SFSInputError
from glossscan_core.normals.sfs import integrate_forward, shape_from_shading, specular_peak_weight
from glossscan_core.synthetic import gaussian_sheet, synthetic_sheet, write_synthetic_session
from support import calibrated_passes
from glossscan_core.scanner import geometry_lights

SIZE = (128, 128)
LIGHTS = [d for _, d, _ in geometry_lights("one-lamp")]     # lamp 45°, reflector 0−δ°


def one_lamp(kind, seed=0):
    sheet = synthetic_sheet(kind, SIZE, 300, seed=seed)
    lamp, reflector = calibrated_passes(sheet, LIGHTS, 8, seed=seed)
    return sheet, lamp, reflector


def test_forward_integration_is_exact():
    z = np.random.default_rng(0).random((20, 30))
    p = np.zeros_like(z)
    q = np.zeros_like(z)
    p[:, :-1] = z[:, 1:] - z[:, :-1]
    q[:-1] = z[1:] - z[:-1]
    r = integrate_forward(p, q)
    assert np.abs((r - r.mean()) - (z - z.mean())).max() < 1e-10


@pytest.mark.parametrize("kind, mean_max, max_max, with_s_mean, with_s_max", [
    ("flat", 1.3, 6.5, 1.3, 6.5),       # measured 0.91° / 4.94°, S ≡ 0 on a flat sheet
    ("bump", 3.8, 25.0, 3.9, 25.0),     # measured 2.98° / 20.9°, with S 3.19° / 20.4°
    ("bumps", 7.5, 45.0, 6.8, 36.0),    # measured 6.34° / 38.5°, with S 5.75° / 30.4°
])
def test_sfs_with_and_without_the_specular_term(kind, mean_max, max_max, with_s_mean, with_s_max):
    sheet, lamp, reflector = one_lamp(kind)
    rho = sheet.albedo.mean(axis=(0, 1))
    res = shape_from_shading(lamp, LIGHTS[0], rho)
    err = angular_error_deg(res.normal, sheet.normal)
    assert err.mean() < mean_max and err.max() < max_max
    assert np.allclose(np.linalg.norm(res.normal, axis=-1), 1.0, atol=1e-5)
    weight = specular_peak_weight(reflector.mean(-1) - lambert(rho.mean(), res.normal, LIGHTS[1]))
    if kind == "flat":
        assert not weight.any()          # no peak above the background: the μ4 term is off
    else:
        assert 0 < (weight > 0).mean() < 0.2
    res2 = shape_from_shading(lamp, LIGHTS[0], rho, specular_mask=weight, specular_light=LIGHTS[1])
    err2 = angular_error_deg(res2.normal, sheet.normal)
    assert err2.mean() < with_s_mean and err2.max() < with_s_max


def test_a_start_and_held_rows_as_a_band_of_a_larger_sheet_uses_them():
    """From a start (a band of a large sheet: the sheet stage's solution) only the levels asked for
    run; the held rows keep the start's gradients exactly, and a start near the truth ends nearer
    it than the pyramid from a flat start."""
    from glossscan_core.geometry import gradients_from_normals
    sheet, lamp, _ = one_lamp("bumps")
    rho = sheet.albedo.mean(axis=(0, 1))
    p, q = gradients_from_normals(sheet.normal)
    hold = np.zeros(SIZE, bool)
    hold[:8] = hold[-8:] = True
    res = shape_from_shading(lamp, LIGHTS[0], rho, start=(p, q), hold=hold, levels=2)
    assert len(res.iterations) == 2
    assert np.array_equal(res.p[hold], p[hold].astype(np.float32))
    assert np.array_equal(res.q[hold], q[hold].astype(np.float32))
    free = angular_error_deg(shape_from_shading(lamp, LIGHTS[0], rho).normal, sheet.normal).mean()
    assert angular_error_deg(res.normal, sheet.normal).mean() < free
    with pytest.raises(SFSInputError, match="give start"):
        shape_from_shading(lamp, LIGHTS[0], rho, hold=hold)
    with pytest.raises(SFSInputError, match="start gradients"):
        shape_from_shading(lamp, LIGHTS[0], rho, start=(p[:9], q))


def test_the_lamp_lobe_in_the_reflectance_map():
    """With σ, k known, R(p, q) carries the lamp's own lobe: the highlight is explained, not excluded."""
    sheet, lamp, _ = one_lamp("bump")
    rho = sheet.albedo.mean(axis=(0, 1))
    plain = angular_error_deg(shape_from_shading(lamp, LIGHTS[0], rho).normal, sheet.normal)
    glossy = angular_error_deg(shape_from_shading(lamp, LIGHTS[0], rho, gloss=(sheet.sigma, sheet.k)).normal,
                               sheet.normal)
    assert glossy.max() < 17.0 < plain.max()          # measured 14.3° against 20.9° (means 3.18°, 2.98°)
    assert glossy.mean() < 3.8


def test_reconstruct_glossy_one_lamp_sheet(tmp_path):
    """The study's sheet (§5: a Gaussian bump of variance 2 mm², σ 0.2, k 0.3): lobe rounds, then μ4."""
    sheet = gaussian_sheet((96, 96), 300, 2.0, 0.5, sigma=0.2, k=0.3)
    write_synthetic_session(sheet, tmp_path / "s", "one-lamp", 8, seed=3)
    report = reconstruct(tmp_path / "s", tmp_path / "out")
    err = angular_error_deg(read_exr(tmp_path / "out" / "n_xyz.exr")[0], sheet.normal)
    assert report["method"] == "sfs"
    assert err.mean() < 2.0 and err.max() < 9.0       # measured 1.25° / 6.01° (seed 3)
    region = report["regions"][0]
    assert abs(region["sigma"] / 0.2 - 1) < 0.1 and abs(region["k"] / 0.3 - 1) < 0.1   # measured 0.197, 0.283


def test_the_original_jacobi_z_step_runs_but_is_less_accurate():
    sheet, lamp, _ = one_lamp("bump")
    rho = sheet.albedo.mean(axis=(0, 1))
    jacobi = angular_error_deg(shape_from_shading(lamp, LIGHTS[0], rho, z_step="jacobi").normal, sheet.normal)
    poisson = angular_error_deg(shape_from_shading(lamp, LIGHTS[0], rho).normal, sheet.normal)
    assert poisson.mean() < jacobi.mean() < 8.0      # measured 2.98° against 5.79°


def test_bad_input_is_refused():
    img = np.full((16, 16), 0.3, np.float32)
    with pytest.raises(SFSInputError, match="positive"):
        shape_from_shading(img, LIGHTS[0], 0.0)
    with pytest.raises(SFSInputError, match="above the sheet"):
        shape_from_shading(img, [0, 0, -1], 0.5)
    with pytest.raises(SFSInputError, match="specular_light"):
        shape_from_shading(img, LIGHTS[0], 0.5, specular_mask=np.ones((16, 16)))
    with pytest.raises(SFSInputError, match="albedo map"):
        shape_from_shading(img, LIGHTS[0], np.ones((8, 8)))


def test_reconstruct_one_lamp_session(tmp_path):
    sheet = synthetic_sheet("bump", SIZE, 300, seed=1)
    write_synthetic_session(sheet, tmp_path / "s", "one-lamp", 8, seed=1)
    report = reconstruct(tmp_path / "s", tmp_path / "out")
    assert report["method"] == "sfs" and "Zheng" in report["method_reason"]
    assert json.loads((tmp_path / "out" / "report.json").read_text())["method"] == "sfs"
    err = angular_error_deg(read_exr(tmp_path / "out" / "n_xyz.exr")[0], sheet.normal)
    assert err.mean() < 2.3 and err.max() < 10.0   # measured 1.64° / 7.23°
    region = report["regions"][0]
    assert abs(region["albedo_histogram_peak"][0] / 0.72 - 1) < 0.02
