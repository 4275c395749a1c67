"""The sheet catalogue (glossscan_core.scanner) and the Cycles scanner's bpy-free half (glossscan_core.cycles_sheets)."""
import math

import numpy as np
import pytest

from glossscan_core import scanner
from glossscan_core.cycles_sheets import (
    GONIO_CHECK_DEG,
    RIM_PX,
    GlossMaterial,
    area_lamp_power,
    flat_sheet,
    gonio_angles,
    gonio_light,
    gonio_result,
    make_sheet,
    matte_result,
    on_platen,
    scanner_codes,
    sheet_grid,
    true_maps,
)
from glossscan_core.errors import ScanPlanError, SimulatorError
from glossscan_core.microfacet import glossy_from_torrance_sparrow
from glossscan_core.synthetic import normals_from_height, synthetic_sheet


# --------------------------------------------------------------------------- the catalogue
def test_catalogue_names_descriptions_and_generators():
    names = [s.name for s in scanner.SHEETS]
    assert len(set(names)) == len(names)
    for s in scanner.SHEETS:
        assert s.description and "\n" not in s.description
        assert s.generators and set(s.generators) <= {scanner.FORWARD_MODEL, scanner.CYCLES}
    assert scanner.FORWARD_MODEL_SHEETS == ("flat", "bump", "bumps", "print")
    assert scanner.CYCLES_SHEETS == ("flat", "bump", "bumps", "emboss", "crumple", "print", "gold", "fibre")
    assert scanner.VALIDATION_SHEETS == ("bumps", "emboss", "crumple", "print", "gold", "fibre")
    assert scanner.sheet_kinds() == tuple(names)


def test_every_kind_is_built_by_the_generators_the_catalogue_names():
    for name in scanner.FORWARD_MODEL_SHEETS:
        assert synthetic_sheet(name, (16, 16), 300.0).albedo.shape == (16, 16, 3)
    for name in scanner.CYCLES_SHEETS:
        assert make_sheet(name, 32, 300.0).kind == name
    only_cycles = [n for n in scanner.CYCLES_SHEETS if n not in scanner.FORWARD_MODEL_SHEETS]
    for name in only_cycles:
        with pytest.raises(ValueError, match="unknown sheet kind"):
            synthetic_sheet(name, (16, 16))
    with pytest.raises(SimulatorError, match="unknown sheet kind 'lace'"):
        make_sheet("lace", 32)


def test_the_clis_and_the_simulated_backend_offer_the_forward_model_kinds():
    from glossscan_core.acquisition.simulated import SimulatedBackend
    from glossscan_core.cli import build_parser
    for command in (["synth", "--out", "x"], ["demo"], ["scan", "run", "--out", "x"]):
        for name in scanner.FORWARD_MODEL_SHEETS:
            assert build_parser().parse_args([*command, "--kind", name]).kind == name
        with pytest.raises(SystemExit):
            build_parser().parse_args([*command, "--kind", "gold"])
    with pytest.raises(ScanPlanError, match="unknown sheet kind 'gold'"):
        SimulatedBackend("gold")


def test_the_lids_are_named_for_their_simulator():
    assert scanner.FORWARD_MODEL_LID_ALBEDO == 0.05 and scanner.CYCLES_LID_ALBEDO == 0.08
    from glossscan_core.synthetic import on_platen as forward_on_platen
    lid = forward_on_platen(synthetic_sheet("flat", (16, 16)), 4).albedo[0, 0]
    np.testing.assert_allclose(lid, scanner.FORWARD_MODEL_LID_ALBEDO, rtol=1e-6)
    np.testing.assert_allclose(on_platen(make_sheet("flat", 16), 4).albedo[0, 0], scanner.CYCLES_LID_ALBEDO, rtol=1e-6)


# --------------------------------------------------------------------------- scanner passes
def test_scanner_passes_of_each_geometry():
    for geometry in scanner.GEOMETRIES:
        passes = scanner.scanner_passes(geometry)
        lights = scanner.geometry_lights(geometry)
        assert [(r, n, rot) for r, _, n, rot in passes] == [(r, n, 0) for r, _, n in lights]
        for (_, d, _, _), (_, e, _) in zip(passes, lights):
            np.testing.assert_array_equal(d, e)
    rr = scanner.scanner_passes(scanner.ROTATE_AND_RESCAN)
    assert [p[3] for p in rr] == [*scanner.ROTATIONS, 0] and [p[0] for p in rr] == ["diffuse"] * 4 + ["specular"]
    np.testing.assert_allclose(rr[0][1], [0.0, -math.sqrt(0.5), math.sqrt(0.5)], atol=1e-15)
    assert scanner.ALL_GEOMETRIES == ("one-lamp", "two-lamp", "three-light", "rotate-and-rescan")
    with pytest.raises(SimulatorError, match="unknown scanner geometry"):
        scanner.scanner_passes("four-light")


# --------------------------------------------------------------------------- sheets
@pytest.mark.parametrize("kind", scanner.CYCLES_SHEETS)
def test_cycles_sheets_are_well_formed_and_deterministic(kind):
    spec = make_sheet(kind, 48, 300.0, seed=2)
    assert spec.height.shape == (48, 48) and spec.height.dtype == np.float32
    assert spec.albedo.shape == (48, 48, 3) and spec.albedo.dtype == np.float32
    assert spec.albedo.min() >= 0.0 and spec.albedo.max() <= 1.0
    assert spec.labels.dtype == np.int32 and 0 <= spec.labels.min() and spec.labels.max() < len(spec.materials)
    assert spec.dpi == 300.0 and spec.sheet_mask is None
    assert all(0 < m.sigma < 1 and m.k > 0 for m in spec.materials)
    again = make_sheet(kind, 48, 300.0, seed=2)
    np.testing.assert_array_equal(spec.height, again.height)
    np.testing.assert_array_equal(spec.albedo, again.albedo)
    sigma, k = spec.design_gloss()
    assert sigma.shape == k.shape == (48, 48)
    np.testing.assert_array_equal(spec.mean_albedo(0), spec.albedo[spec.labels == 0].mean(axis=0))


def test_print_has_two_materials_and_crumple_no_overall_tilt():
    spec = make_sheet("print", 64)
    assert [m.name for m in spec.materials] == ["matte paper", "glossy ink"]
    assert 0 < (spec.labels == 1).mean() < 1
    crumple = make_sheet("crumple", 64).height.astype(np.float64)
    slope = np.polyfit(np.arange(64), crumple.mean(axis=0), 1)[0]
    assert abs(slope) < 1e-6


def test_on_platen_rests_the_sheet_on_the_lid_a_matte_material_below_it():
    spec = make_sheet("bumps", 32, seed=1)
    assert on_platen(spec, 0) is spec
    placed = on_platen(spec, 5, thickness_mm=0.1)
    assert placed.height.shape == (42, 42)
    assert placed.sheet_mask[5:37, 5:37].all() and placed.sheet_mask.sum() == 32 * 32
    assert spec.height.min() < 0            # a relief below its own zero still rests on the backing
    np.testing.assert_allclose(placed.height[5:37, 5:37], spec.height - spec.height.min() + 0.1, rtol=1e-6)
    assert placed.height[placed.sheet_mask].min() == np.float32(0.1)
    assert (placed.height[~placed.sheet_mask] == 0).all()
    lid = placed.labels[~placed.sheet_mask]
    assert (lid == 1).all() and placed.materials[1] == GlossMaterial("lid backing", 0.5, 0.0)


def test_sheet_grid_is_centred_counter_clockwise_with_uvs_on_texel_centres():
    spec = make_sheet("bump", 8, 300.0)
    pitch = 25.4e-3 / 300.0
    verts, quads, uv, normals = sheet_grid(spec, pitch)
    side = 8 + 2 * RIM_PX
    assert verts.shape == (side * side, 3) and quads.shape == ((side - 1) ** 2, 4) and uv.shape == (quads.size, 2)
    np.testing.assert_allclose(verts[:, :2].mean(axis=0), 0.0, atol=1e-9)
    first = RIM_PX * side + RIM_PX                      # the vertex at pixel (0, 0)
    np.testing.assert_allclose(verts[first], [(0.5 - 4) * pitch, (4 - 0.5) * pitch, spec.height[0, 0] * 1e-3], rtol=1e-6)
    a, b, c = verts[quads[:, 0]], verts[quads[:, 1]], verts[quads[:, 2]]
    assert (np.cross(b - a, c - b)[:, 2] > 0).all()     # counter-clockwise seen from +z
    loop_of_first = int(np.argmax(quads.ravel() == first))
    np.testing.assert_allclose(uv[loop_of_first], [0.5 / 8, 1 - 0.5 / 8], rtol=1e-6)
    np.testing.assert_allclose(normals.reshape(side, side, 3)[RIM_PX:-RIM_PX, RIM_PX:-RIM_PX],
                               normals_from_height(spec.height, 300.0))


# --------------------------------------------------------------------------- goniometric truth
def test_gonio_result_recovers_eq_1_and_the_albedo():
    """Renders made of eq. (1) itself (flat patch, α = θ_l/2, θ = 0): σ, k and ρ come back, and the
    lobe outside the fit matches the model."""
    material = GlossMaterial("m", 0.15, 0.3)
    angles = gonio_angles()
    assert len(angles) == len(scanner.GONIO_ANGLES_DEG) + len(GONIO_CHECK_DEG)
    np.testing.assert_allclose(gonio_light(math.radians(30)), (0.0, -0.5, math.sqrt(0.75)))
    lobe = material.k * np.exp(-(angles / 2) ** 2 / (2 * material.sigma**2))
    rng = np.random.default_rng(0)
    black = np.repeat(lobe[:, None, None], 16 * 3, 1).reshape(len(angles), 16, 3)
    black = black + rng.normal(0, 1e-4, black.shape)
    albedo = np.array([0.5, 0.4, 0.3])
    full = black + albedo * np.cos(angles)[:, None, None]
    g = gonio_result(material, "glossy", albedo, full, black)
    assert g["sigma"] == pytest.approx(0.15, rel=0.01) and g["k"] == pytest.approx(0.3, rel=0.01)
    assert g["albedo_effective"] == pytest.approx(list(albedo), abs=1e-6)
    assert [c["angle_deg"] for c in g["check"]] == list(GONIO_CHECK_DEG)
    assert all(c["ratio"] == pytest.approx(1.0, rel=0.02) for c in g["check"])
    assert g["sigma_design"] == 0.15 and g["variant"] == "glossy" and not g["matte"]


def test_true_maps_take_each_materials_measured_gloss_and_effective_albedo():
    spec = on_platen(make_sheet("print", 32), 4)
    table = [{"sigma": 0.3, "k": 0.05, "albedo_set": [0.8, 0.8, 0.8], "albedo_effective": [0.4, 0.4, 0.4]},
             {"sigma": 0.08, "k": 0.3, "albedo_set": [0.5, 0.5, 0.5], "albedo_effective": [0.5, 0.5, 0.5]},
             matte_result(spec.materials[2], "glossy")]
    maps = true_maps(spec, table)
    ink = spec.labels == 1
    assert (maps.sigma[ink] == np.float32(0.08)).all() and (maps.k[~ink & spec.sheet_mask] == np.float32(0.05)).all()
    assert (maps.k[~spec.sheet_mask] == 0).all()
    np.testing.assert_allclose(maps.albedo[spec.labels == 0], spec.albedo[spec.labels == 0] * 0.5, rtol=1e-6)
    np.testing.assert_array_equal(maps.albedo[ink], spec.albedo[ink])
    assert maps.dpi == spec.dpi and maps.normal.shape == (40, 40, 3)


def test_flat_sheet_is_one_material_of_uniform_albedo():
    white = flat_sheet("white", (4, 6), (0.9,) * 3, GlossMaterial("white", 0.5, 0.0), 150)
    assert white.albedo.shape == (4, 6, 3) and (white.albedo == np.float32(0.9)).all()
    assert (white.height == 0).all() and (white.labels == 0).all() and white.dpi == 150.0


# --------------------------------------------------------------------------- lamp, sensor, materials
def test_area_lamp_power():
    # a long lamp gives E = L·w·π/(2d) on its axis with L = P/(π·L·w): P = 2·d·L_len·E
    assert area_lamp_power(0.02, 100.0, 0.003, irradiance=1.0) == pytest.approx(2 * 0.02 * 100.0, rel=1e-3)
    assert area_lamp_power(0.02, 0.3, 0.003) == pytest.approx(math.pi * area_lamp_power(0.02, 0.3, 0.003, 1.0))


def test_scanner_codes_without_noise_and_their_types():
    rng = np.random.default_rng(0)
    values = np.array([[[-0.1, 0.5, 3.0]]], np.float32)
    codes = scanner_codes(values, 16, 0.5, 0.0, 0.0, rng)
    assert codes.dtype == np.uint16 and codes.tolist() == [[[0, round(0.25 * 65535), 65535]]]
    assert scanner_codes(values, 8, 0.5, 0.0, 0.0, rng).dtype == np.uint8


def test_glossy_bsdf_of_the_lobe_is_the_small_angle_beckmann_match():
    r, c = glossy_from_torrance_sparrow(np.array([0.08, 0.2]), np.array([0.3, 0.1]))
    a = r**2                                           # Cycles' Beckmann width
    np.testing.assert_allclose(a / math.sqrt(2), [0.08, 0.2])
    np.testing.assert_allclose(c / (4 * a**2), [0.3, 0.1])
