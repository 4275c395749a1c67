"""Scanner characterisation with a simulated ColorChecker."""
import json
import subprocess
import sys
import warnings

import numpy as np
import pytest

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    import colour

from glossscan_core.colorimetry.correction import CORRECTION_FILE, ColourCorrection, characterise, fit_correction, load_correction, session_correction, write_correction
from glossscan_core.colorimetry.chart import locate_chart, measure_patches, patch_centres
from glossscan_core.colorimetry.spaces import working_to_xyz, xyz_to_working
from glossscan_core.errors import ChartError, ColourCorrectionError, OutputExistsError, SessionError
from glossscan_core.session import load_session, open_pass
from glossscan_core.colorimetry.spectra import white_xy
from glossscan_core.synthetic import write_chart_session


@pytest.fixture(scope="module")
def chart(tmp_path_factory):
    folder = write_chart_session(tmp_path_factory.mktemp("chart") / "session", dpi=30, seed=0,
                                 angle_deg=2.0, offset_mm=(3.0, -2.0))
    corners = json.loads((folder / "session.json").read_text())["metadata"]["chart"]["corners_px"]
    return folder, np.array(corners)


def test_simulated_chart_correction_reaches_target(chart):
    folder, corners = chart
    r = characterise(folder, corners=corners, method="root-polynomial")
    s = r.summary()
    # measured (seed 0, 30 dpi): before 6.25 mean; after 0.72 mean, 3.60 max; leave-one-out 0.95 mean
    assert s["before"]["mean"] > 5.0
    assert s["after"]["mean"] <= 1.0
    assert s["cross_validated"]["mean"] <= 1.1
    assert s["after"]["max"] <= 4.0
    assert len(r.after) == 24 and np.all(r.after >= 0)
    m = characterise(folder, corners=corners, method="matrix").summary()
    assert 1.0 < m["after"]["mean"] <= 1.5      # measured 1.28: a 3×3 alone misses the target


def test_automatic_location_finds_the_patches(chart):
    folder, corners = chart
    r = characterise(folder)                                   # no corners
    assert r.located == "automatic"
    # measured: corner patch centres within 0.23 px of the truth
    assert np.abs(r.centres[[0, 5, 23, 18]] - corners).max() < 0.5
    assert r.summary()["after"]["mean"] <= 1.0


def test_automatic_location_chart_upside_down(tmp_path):
    folder = write_chart_session(tmp_path / "s", dpi=25, seed=3, angle_deg=183.0)
    truth = np.array(json.loads((folder / "session.json").read_text())["metadata"]["chart"]["corners_px"])
    r = characterise(folder)
    assert np.abs(r.centres[[0, 5, 23, 18]] - truth).max() < 0.6   # the right one of 4 readings
    assert r.summary()["after"]["mean"] <= 1.1


def test_locate_chart_refuses_an_empty_scan():
    with pytest.raises(ChartError, match="no chart"):
        locate_chart(np.full((100, 150, 3), 0.6, np.float32))


def test_bad_corners_are_refused(chart):
    folder, corners = chart
    with pytest.raises(ChartError, match="outside the scan"):
        characterise(folder, corners=corners + 400)
    with pytest.raises(ChartError, match="degenerate"):
        characterise(folder, corners=[[10, 10], [10, 10], [10, 10], [20, 20]])
    with pytest.raises(ChartError, match="4 \\(x, y\\)"):
        patch_centres([[1, 2], [3, 4]])


def test_clipped_chart_is_refused(tmp_path):
    folder = write_chart_session(tmp_path / "s", dpi=20, exposure=1.6)   # white patch reads > full scale
    corners = json.loads((folder / "session.json").read_text())["metadata"]["chart"]["corners_px"]
    with pytest.raises(ChartError, match="unclipped"):
        characterise(folder, corners=corners)


def test_measure_patches_is_robust_to_outliers():
    rng = np.random.default_rng(1)
    img = (0.5 + 0.01 * rng.standard_normal((60, 60, 3))).astype(np.float32)
    img[28:31, 28:31] = 5.0                                           # dust / a highlight
    mean, sd = measure_patches(img, np.array([[30.0, 30.0]]), 10)
    assert np.allclose(mean, 0.5, atol=0.003) and np.allclose(sd, 0.01, rtol=0.2)


def test_working_spaces_map_white_to_one():
    white = colour.xy_to_XYZ(white_xy("D65"))
    assert np.allclose(xyz_to_working(white, "rec709"), 1.0, atol=1e-6)
    assert np.allclose(xyz_to_working(white, "acescg"), 1.0, atol=1e-3)   # CAT02 D65 -> ACES white
    rgb = np.array([[0.2, 0.5, 0.7], [0.9, 0.1, 0.3]])
    for space in ("rec709", "acescg"):
        assert np.allclose(xyz_to_working(working_to_xyz(rgb, space), space), rgb, atol=1e-9)
    # Rec.709 matches colour-science's own sRGB matrix (D65 xy differs from the integrated white by < 1e-4)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = colour.XYZ_to_RGB(working_to_xyz(rgb), "sRGB", apply_cctf_encoding=False)
    assert np.allclose(ref, rgb, atol=2e-3)


def test_fit_correction_exact_on_linear_data():
    rng = np.random.default_rng(0)
    rgb = rng.uniform(0.02, 0.9, (24, 3))
    M = np.array([[0.5, 0.3, 0.15], [0.25, 0.7, 0.05], [0.02, 0.1, 0.9]])
    c = fit_correction(rgb, rgb @ M.T, "matrix")
    assert np.allclose(c.matrix, M, atol=1e-10)
    rp = fit_correction(rgb, rgb @ M.T, "root-polynomial")
    assert np.allclose(rp.to_xyz(rgb), rgb @ M.T, atol=1e-8)
    # root-polynomial corrections are exposure invariant (Finlayson 2015): shaded pixels keep their colour
    assert np.allclose(rp.to_xyz(0.3 * rgb), 0.3 * rp.to_xyz(rgb), atol=1e-10)


def test_correction_stored_with_the_session(chart, tmp_path):
    folder, corners = chart
    r = characterise(folder, corners=corners)
    target = tmp_path / "obj"
    target.mkdir()
    doc = json.loads((folder / "session.json").read_text())
    for p in doc["passes"]:                          # the object session reuses the chart's image
        (target / p["file"]).write_bytes((folder / p["file"]).read_bytes())
    (target / "session.json").write_text(json.dumps(doc))
    assert session_correction(load_session(target)) is None
    write_correction(target / CORRECTION_FILE, r.correction)
    loaded = session_correction(load_session(target))       # found by its default name
    assert loaded.method == "root-polynomial" and np.array_equal(loaded.matrix, r.correction.matrix)
    assert loaded.info["delta_e_2000"]["after"]["mean"] <= 1.0
    with pytest.raises(OutputExistsError):
        write_correction(target / CORRECTION_FILE, r.correction)
    # named in session.json
    (target / CORRECTION_FILE).rename(target / "cc.json")
    doc["colour_correction"] = "cc.json"
    (target / "session.json").write_text(json.dumps(doc))
    session = load_session(target)
    assert session.colour_correction == (target / "cc.json").resolve()
    assert np.array_equal(session_correction(session).matrix, r.correction.matrix)
    doc["colour_correction"] = "missing.json"
    (target / "session.json").write_text(json.dumps(doc))
    with pytest.raises(SessionError, match="missing.json"):
        load_session(target)
    # applied to scanner RGB albedo, the chart's white patch takes its reference colour
    # (BabelColor "white 9.5" under D65 in linear Rec.709: 0.917, 0.915, 0.871; measured error 0.005)
    values = open_pass(session, session.passes[0]).read()[0] / session.passes[0].light.direction[2]
    rgb, _ = measure_patches(values, patch_centres(corners), 8)
    white = loaded.apply(rgb[18])
    assert np.abs(white - xyz_to_working(r.reference[18])).max() < 0.01
    green = loaded.apply(rgb[13]) - xyz_to_working(r.reference[13])          # "green": ΔE 11 before
    assert np.abs(green).max() < 0.01 < np.abs(rgb[13] - xyz_to_working(r.reference[13])).max()


@pytest.mark.parametrize("content, match", [
    ("{", "not a readable JSON"),
    ('{"format": "other", "version": 1}', "not a GlossScan colour correction"),
    ('{"format": "glossscan-colour-correction", "version": 1, "method": "magic", "matrix": []}', "unknown method"),
    ('{"format": "glossscan-colour-correction", "version": 1, "method": "matrix", "matrix": [[1, 0], [0, 1]]}',
     "shape"),
])
def test_bad_correction_files(tmp_path, content, match):
    path = tmp_path / "c.json"
    path.write_text(content)
    with pytest.raises(ColourCorrectionError, match=match):
        load_correction(path)
    with pytest.raises(ColourCorrectionError, match="not found"):
        load_correction(tmp_path / "none.json")


def test_correction_json_round_trip(tmp_path):
    c = ColourCorrection("matrix", np.eye(3) * 0.9, {"reference": "x"})
    write_correction(tmp_path / "c.json", c)
    back = load_correction(tmp_path / "c.json")
    assert back.method == "matrix" and np.array_equal(back.matrix, c.matrix) and back.info["reference"] == "x"


def test_cli_characterise(chart, tmp_path):
    folder, corners = chart
    out = tmp_path / "cc.json"
    cmd = [sys.executable, "-m", "glossscan_core.cli", "characterise", str(folder), "--out", str(out),
           "--corners", ",".join(f"{v:.3f}" for v in corners.ravel())]
    done = subprocess.run(cmd, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "mean" in done.stdout and out.is_file()
    assert load_correction(out).info["located"] == "given corners"
    again = subprocess.run(cmd, capture_output=True, text=True)
    assert again.returncode == 2 and "exists" in again.stderr
    bad = subprocess.run(cmd[:-1] + ["1,2,3"], capture_output=True, text=True)
    assert bad.returncode == 2 and "8 numbers" in bad.stderr


def test_colorimetric_chart_reference_agrees_with_spectral():
    from glossscan_core.colorimetry.spaces import delta_e_2000
    from glossscan_core.colorimetry.chart import reference_xyz
    names, spectral = reference_xyz("BabelColor Average")
    names2, xyy = reference_xyz("ColorChecker24 - After November 2014")   # xyY under D50, adapted to D65
    assert names2[0] == "dark skin" and len(names2) == 24
    d = delta_e_2000(spectral, xyy)
    assert d.mean() < 1.5 and d.max() < 3.5          # measured 0.93 mean, 2.73 max (two measurements of one chart)
    with pytest.raises(ColourCorrectionError, match="unknown chart reference"):
        reference_xyz("Macbeth 1890")
