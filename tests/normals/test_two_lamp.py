"""Two-lamp photometric stereo (paper §4.1) on simulated scanner passes (forward model, 8 bit + noise)."""
import json

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from glossscan_core.errors import GlossScanError, TooFewPassesError
from glossscan_core.geometry import angular_error_deg, direction_from_angles, unit
from glossscan_core.maps import MapSet
from glossscan_core.normals import choose_method
from glossscan_core.reconstruct import reconstruct
from glossscan_core.session import load_session
from glossscan_core.synthetic import gaussian_sheet, synthetic_sheet, write_synthetic_session
from support import calibrated_passes
from glossscan_core.scanner import geometry_lights
from glossscan_core.errors import AlbedoVariesError, TwoLampError
from glossscan_core.normals.two_lamp import multiple_root_normal, multiple_root_residual, two_lamp
from glossscan_core.normals.lamp_lobes import remove_lamp_lobes

SIZE = (128, 128)


def scanner_passes(kind, seed=0):
    sheet = synthetic_sheet(kind, SIZE, 300, seed=seed)
    lights = [d for _, d, _ in geometry_lights("two-lamp")]
    return sheet, calibrated_passes(sheet, lights, seed=seed), lights


def test_equations_1_and_2_of_section_4_1():
    """Eq. (1) residual is (n·m)², eq. (2) the unit normal of a double root, for any lamp pair in y–z."""
    rng = np.random.default_rng(0)
    s1, s2 = direction_from_angles(45, -90), direction_from_angles(30, 90)
    n = unit(rng.normal(size=(200, 3)) * [0.3, 0.5, 0.2] + [0, 0, 1])
    rho = 0.6
    x1, x2 = rho * n @ s1, rho * n @ s2
    assert np.allclose(multiple_root_residual(x1, x2, s1, s2, rho), n[:, 0] ** 2, atol=1e-12)
    n[:, 0] = 0.0
    n = unit(n)
    assert np.allclose(multiple_root_normal(rho * n @ s1, rho * n @ s2, s1, s2), n, atol=1e-12)


@pytest.mark.parametrize("kind, mean_max, max_max", [
    ("flat", 0.6, 3.0),      # measured 0.35° / 1.35°
    ("bump", 2.0, 11.0),     # measured 1.51° / 8.56°
    ("bumps", 2.2, 60.0),    # measured 1.62° / 52.8° (one steep flank in attached shadow of a lamp)
])
def test_two_lamp_on_scanner_passes(kind, mean_max, max_max):
    sheet, x, lights = scanner_passes(kind)
    res = two_lamp(x[:2], lights[:2], sheet.albedo.mean(axis=(0, 1)), specular=x[2], specular_light=lights[2])
    err = angular_error_deg(res.normal, sheet.normal)
    assert err.mean() < mean_max and err.max() < max_max
    assert res.report["refined"] and res.report["inconsistent_fraction"] < 0.01
    assert np.abs(res.albedo - sheet.albedo).mean() < 0.03
    if kind != "flat":
        # the sign of n_x: wrong on a whole component would give errors of twice the slope
        steep = np.abs(sheet.normal[..., 0]) > 0.2
        # measured 1.000 (bump), 0.988 (bumps)
        assert np.mean(np.sign(res.normal[..., 0][steep]) == np.sign(sheet.normal[..., 0][steep])) > 0.97


def test_refinement_and_sign_resolution_beat_the_closed_form():
    sheet, x, lights = scanner_passes("bump")
    albedo = sheet.albedo.mean(axis=(0, 1))
    raw = angular_error_deg(two_lamp(x[:2], lights[:2], albedo, refine=False).normal, sheet.normal)
    refined = angular_error_deg(two_lamp(x[:2], lights[:2], albedo).normal, sheet.normal)
    assert refined.mean() < 0.85 * raw.mean()     # measured 2.01° → 1.51°


def test_sign_components_cut_by_a_band_edge_take_the_sheet_stages_sign():
    """A band of a large sheet gives the sheet stage's normals (``sign_prior``) and the pixels of
    its cut edges: the sign components that touch them take the prior's sign, the others keep
    their own integrability's."""
    sheet, x, lights = scanner_passes("bump")
    albedo = sheet.albedo.mean(axis=(0, 1))
    steep = np.abs(sheet.normal[..., 0]) > 0.2

    def right_sign(**kwargs):
        res = two_lamp(x[:2], lights[:2], albedo, specular=x[2], specular_light=lights[2], **kwargs)
        return res.normal, np.mean(np.sign(res.normal[..., 0][steep]) == np.sign(sheet.normal[..., 0][steep]))

    own, own_right = right_sign()
    assert own_right > 0.97
    wrong = sheet.normal * np.array([-1.0, 1.0, 1.0])            # a prior with every sign of n_x wrong
    edge = np.zeros(SIZE, bool)
    edge[0] = True                                              # the bump's components lie inside
    assert np.array_equal(right_sign(sign_prior=wrong, cut=edge)[0], own)
    # every component cut: the prior decides each
    assert right_sign(sign_prior=wrong, cut=np.ones(SIZE, bool))[1] < 0.03


def test_non_symmetric_lamp_pair():
    sheet = synthetic_sheet("bump", SIZE, 300)
    lights = [direction_from_angles(45, -90), direction_from_angles(60, 90)]
    x = calibrated_passes(sheet, lights, bits=16)
    res = two_lamp(x, lights, sheet.albedo.mean(axis=(0, 1)))
    err = angular_error_deg(res.normal, sheet.normal)
    assert err.mean() < 2.7                       # measured 2.13°


def test_varying_albedo_is_detected():
    """Albedo varying from pixel to pixel (±25 %) with one albedo given: ill-posed, said so."""
    sheet = synthetic_sheet("bump", SIZE, 300, seed=2)
    tex = gaussian_filter(np.random.default_rng(3).standard_normal(SIZE), 3)
    sheet.albedo = (sheet.albedo * np.clip(1 + 0.25 * tex / tex.std(), 0.4, 1.6)[..., None]).astype(np.float32)
    lights = [d for _, d, _ in geometry_lights("two-lamp")]
    x = calibrated_passes(sheet, lights)
    with pytest.raises(AlbedoVariesError, match="varies from pixel to pixel"):   # measured 36.6 % inconsistent
        two_lamp(x[:2], lights[:2], np.median(sheet.albedo.reshape(-1, 3), axis=0))
    # with the true per-pixel albedo the same passes are well posed
    res = two_lamp(x[:2], lights[:2], sheet.albedo)
    assert angular_error_deg(res.normal, sheet.normal).mean() < 2.3      # measured 1.72°


def test_pipeline_solves_a_varying_albedo_with_both_lamps_and_warns(tmp_path):
    """A ±25 % albedo texture within one region violates |g_in| ≤ ρ at a fifth of the pixels. reconstruct
    does not refuse it: there the normal is taken in the lamps' plane and p follows by integrability,
    which is closer than shape from shading on one of the passes, and the report warns."""
    size = (64, 64)
    sheet = synthetic_sheet("bump", size, 300, seed=2)
    tex = gaussian_filter(np.random.default_rng(3).standard_normal(size), 3)
    sheet.albedo = (sheet.albedo * np.clip(1 + 0.25 * tex / tex.std(), 0.4, 1.6)[..., None]).astype(np.float32)
    write_synthetic_session(sheet, tmp_path / "s", "two-lamp", 8)
    errors = {}
    for method in ("auto", "ps2", "sfs"):
        report = reconstruct(tmp_path / "s", tmp_path / method, method=method)
        errors[method] = angular_error_deg(MapSet.read(tmp_path / method, ("normal",)).normal, sheet.normal).mean()
        assert report["method"] == ("sfs" if method == "sfs" else "ps2")
    warned = [w for w in report_of(tmp_path / "auto")["warnings"] if "albedo varies within a region" in w]
    assert len(warned) == 1 and "rotate-and-rescan" in warned[0]
    assert errors["auto"] == errors["ps2"]
    assert errors["ps2"] < 0.6 * errors["sfs"], errors          # measured 7.18° against 18.65°


def report_of(folder):
    return json.loads((folder / "report.json").read_text())


def test_lamp_lobes_come_off_before_the_solve():
    """The study's glossy sheet (σ 0.2, k 0.3): the 45° passes carry ≈ 10 % lobe even where flat."""
    sheet = gaussian_sheet((96, 96), 300, 2.0, 0.5, sigma=0.2, k=0.3)
    lights = [d for _, d, _ in geometry_lights("two-lamp")]
    x = calibrated_passes(sheet, lights)
    lobes = remove_lamp_lobes(x[:2], lights[:2], x[2], lights[2])
    assert abs(lobes.sigma[0] / 0.2 - 1) < 0.05 and abs(lobes.k[0] / 0.3 - 1) < 0.05   # measured 0.2009, 0.3050
    assert lobes.report["lobe_at_up"] > 0.05                                          # measured 0.108
    assert np.abs(lobes.albedo[0] - sheet.albedo[0, 0]).max() < 0.02
    res = two_lamp(lobes.images, lights[:2], lobes.albedo[0])
    err = angular_error_deg(res.normal, sheet.normal)
    assert err.mean() < 0.9 and err.max() < 4.0                                       # measured 0.55° / 2.12°
    with pytest.raises(TwoLampError, match="lamps' plane"):
        remove_lamp_lobes(x[:2], lights[:2], x[2], direction_from_angles(85, 0))


def test_albedo_fitted_with_the_lobes_on_a_sheet_wide_bump():
    """No flat part (a 2 mm bump on a 5.4 mm sheet): the histogram peak misses ρ, the joint fit finds it."""
    sheet = gaussian_sheet((64, 64), 300, 4.0, 0.4, sigma=0.2, k=0.3)
    lights = [d for _, d, _ in geometry_lights("two-lamp")]
    x = calibrated_passes(sheet, lights, seed=5)
    lobes = remove_lamp_lobes(x[:2], lights[:2], x[2], lights[2])
    joint = lobes.report["joint"][0]
    assert np.abs(joint["extra"]).max() > 0.03          # the peak was off by 6 % in one channel (measured 0.062)
    assert np.abs(lobes.albedo[0] - sheet.albedo[0, 0]).max() < 0.006                  # measured 0.0017
    assert abs(lobes.sigma[0] / 0.2 - 1) < 0.05 and abs(lobes.k[0] / 0.3 - 1) < 0.08   # measured 0.198, 0.287
    res = two_lamp(lobes.images, lights[:2], lobes.albedo[0], specular=x[2], specular_light=lights[2],
                   albedo_factors=())
    err = angular_error_deg(res.normal, sheet.normal)
    assert err.mean() < 2.2 and err.max() < 6.0                                        # measured 1.68° / 4.38°


@pytest.mark.parametrize("k", [0.5, 0.9])
def test_reconstruct_two_lamp_high_gloss(tmp_path, k):
    """k 0.5 and 0.9 (the study's Figure 7): the highlights lift |g_in| by 10 L* on 30 % of the sheet,
    which must not split it into two "regions" (a lifted region fitted at k = 10 gives 18° mean error)."""
    sheet = gaussian_sheet((64, 64), 300, 1.2, 0.4, centres=((0.3, 0.3), (0.7, 0.35), (0.5, 0.72), (0.22, 0.75)),
                           sigma=0.2, k=k)
    write_synthetic_session(sheet, tmp_path / "s", "two-lamp", 8, seed=4)
    report = reconstruct(tmp_path / "s", tmp_path / "out")
    from glossscan_core.imageio import read_exr
    err = angular_error_deg(read_exr(tmp_path / "out" / "n_xyz.exr")[0], sheet.normal)
    assert len(report["regions"]) == 1
    # measured k 0.5: 0.63° / 3.35°, σ 0.2019, k 0.4895; k 0.9: 0.55° / 3.96°, σ 0.2023, k 0.8865
    assert err.mean() < 1.0 and err.max() < 6.0
    region = report["regions"][0]
    assert abs(region["sigma"] / 0.2 - 1) < 0.05 and abs(region["k"] / k - 1) < 0.05
    assert report["normals"]["lamp_lobes"]["albedo_joint_fit"]
    assert "ps2" in report["joint_refinement"]["reason"]


def test_bad_lamps_are_refused():
    s = direction_from_angles(45, -90)
    with pytest.raises(TwoLampError, match="parallel"):
        two_lamp(np.ones((2, 8, 8, 1), np.float32), [s, s], 0.5)
    with pytest.raises(TwoLampError, match="not coplanar"):
        three = [direction_from_angles(45, a) for a in (-90, 30, 150)]
        two_lamp(np.ones((3, 8, 8, 1), np.float32), three, 0.5)


def test_reconstruct_two_lamp_print(tmp_path):
    """Two materials: per-region histogram-peak albedo (§3.1) makes the two-lamp problem well posed."""
    sheet = synthetic_sheet("print", SIZE, 300, seed=1)
    write_synthetic_session(sheet, tmp_path / "s", "two-lamp", 8, seed=1)
    report = reconstruct(tmp_path / "s", tmp_path / "out")
    assert report["method"] == "ps2" and "two-lamp" in report["method_reason"]
    saved = json.loads((tmp_path / "out" / "report.json").read_text())
    assert saved["method_reason"] == report["method_reason"]
    from glossscan_core.imageio import read_exr
    err = angular_error_deg(read_exr(tmp_path / "out" / "n_xyz.exr")[0], sheet.normal)
    assert err.mean() < 1.6                        # measured 1.15°
    assert len(report["regions"]) == 2


def test_choose_method(tmp_path):
    sheet = synthetic_sheet("flat", (16, 16), 300)
    sessions = {g: load_session(write_synthetic_session(sheet, tmp_path / g, g, 8)) for g in
                ("one-lamp", "two-lamp", "three-light")}
    assert choose_method(sessions["three-light"])[0] == "psn"
    method, reason = choose_method(sessions["two-lamp"])
    assert method == "ps2" and "coplanar" in reason
    method, reason = choose_method(sessions["one-lamp"])
    assert method == "sfs" and "shape from shading" in reason
    assert choose_method(sessions["three-light"], "ps2")[0] == "ps2"
    assert choose_method(sessions["two-lamp"], "sfs")[0] == "sfs"
    with pytest.raises(TooFewPassesError, match="coplanar|needs 3"):
        choose_method(sessions["two-lamp"], "psn")
    with pytest.raises(TooFewPassesError, match="ps2: the session has 1 diffuse pass, two-lamp"):
        choose_method(sessions["one-lamp"], "ps2")
    with pytest.raises(GlossScanError, match="unknown method"):
        choose_method(sessions["one-lamp"], "magic")


def test_nearly_flat_mottled_sheet_takes_the_papers_model():
    """A flat glossy sheet (σ 0.2, k 0.1) whose albedo has a ±3 % mottle (the Cycles emboss case):
    two lamps and the reflector give two numbers per flat pixel for ρ, σ, k, and the free-albedo joint
    fit walked to a lamp lobe 1.7× the diffuse value (ρ 0.36 for 0.72). The lobe is not supported (in-plane
    tilt below LAMP_LOBE_MIN_TILT_DEG), so the paper's solution is taken (§4.1: lamp passes diffuse, ρ their
    histogram peak), and n_x, which the mottle hides, is taken as 0 (flat seeds) instead of √(1 − |u|²)."""
    sheet = synthetic_sheet("flat", SIZE, 300, sigma=0.2, k=0.1, seed=1)
    tex = gaussian_filter(np.random.default_rng(6).standard_normal(SIZE), 6)
    sheet.albedo = (sheet.albedo * (1 + 0.03 * tex / tex.std())[..., None]).astype(np.float32)
    lights = [d for _, d, _ in geometry_lights("two-lamp")]
    x = calibrated_passes(sheet, lights, bits=16, seed=1)
    lobes = remove_lamp_lobes(x[:2], lights[:2], x[2], lights[2])
    joint = lobes.report["joint"][0]
    assert joint["lamp_lobe_supported"] is False and "paper" in joint["reason"]
    assert joint["in_plane_tilt_rms_deg"] < 2.0 and lobes.report["lamp_lobes_removed"] == [False]   # measured 0.11°
    assert np.array_equal(lobes.images, np.maximum(x[:2], 0.0))        # nothing taken off the lamp passes
    # ρ holds the lamps' lobe at n = +z: 0.1·exp(−(22.5°)²/2σ²)/cos 45° = 0.021 (measured: worst channel 0.025)
    assert np.abs(lobes.albedo[0] - sheet.albedo.mean(axis=(0, 1))).max() < 0.035
    res = two_lamp(lobes.images, lights[:2], lobes.albedo[0], x[2], lights[2])
    err = angular_error_deg(res.normal, sheet.normal)
    assert err.mean() < 0.8 and err.max() < 4.0                          # measured 0.42° / 1.88°
    assert res.report["flat_seeds"] > 0.5 * err.size                      # n_x taken as 0: measured on all pixels
    assert np.abs(res.albedo - sheet.albedo).mean() < 0.03               # per pixel, the mottle kept: measured 0.021


def test_lamp_lobes_can_be_switched_off_in_the_in_plane_model():
    """gloss.refine.in_plane_residual's lobe_weight 0 takes a pass as diffuse (the paper's §4.1 model)."""
    from glossscan_core.gloss.refine import in_plane_residual
    rng = np.random.default_rng(0)
    u = np.stack([rng.uniform(-0.3, 0.3, 50), np.full(50, 0.95)], -1)
    lights_in = np.array([[-0.7071, 0.7071], [0.7071, 0.7071], [-0.0872, 0.9962]])
    half_in = np.array([[-0.3827, 0.9239], [0.3827, 0.9239], [-0.0436, 0.9990]])
    images = rng.uniform(0.2, 0.8, (3, 50, 1))
    valid = np.ones((3, 50), bool)
    full = in_plane_residual(u, images, lights_in, half_in, [0.0, 1.0], valid, [0.6], 0.2, 0.3).reshape(50, 3)
    lamps_off = in_plane_residual(u, images, lights_in, half_in, [0.0, 1.0], valid, [0.6], 0.2, 0.3,
                                  [0.0, 0.0, 1.0]).reshape(50, 3)
    matte = in_plane_residual(u, images, lights_in, half_in, [0.0, 1.0], valid, [0.6], 0.2, 0.0).reshape(50, 3)
    assert np.allclose(lamps_off[:, :2], matte[:, :2]) and np.allclose(lamps_off[:, 2], full[:, 2])
    assert np.abs(full[:, :2] - matte[:, :2]).max() > 0.01
