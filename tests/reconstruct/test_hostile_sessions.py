"""reconstruct on sessions that cannot give a result, or give one only with care: each is a real
32 px session folder (the forward model's scan) whose session.json or pass files were then edited.
Either reconstruct refuses it with one line naming what is wrong (UnsolvableSessionError, or any
GlossScanError where the session loader may refuse the value first), leaving no output, or it
exits 0 with every map finite."""
import json
import shutil

import numpy as np
import pytest

from glossscan_core.cli import main
from glossscan_core.errors import GlossScanError, ImageError, SessionError, UnsolvableSessionError
from glossscan_core.imageio import read_image, write_exr, write_png16
from glossscan_core.maps import MapSet
from glossscan_core.normals.height import height_from_normals
from glossscan_core.reconstruct import reconstruct
from glossscan_core.reconstruct.validate import MIN_SOLVED_FRACTION, WARN_SOLVED_FRACTION
from glossscan_core.regions import LUT_MAX, label_pixels, segment_albedo
from glossscan_core.scanner import ROTATE_AND_RESCAN
from glossscan_core.synthetic import on_platen, synthetic_sheet, write_synthetic_session

SIZE = 32
GEOMETRIES = ("three-light", "two-lamp", "one-lamp", ROTATE_AND_RESCAN)


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    """make(geometry, **options): a fresh copy of a simulated session of a 32 px bumps sheet."""
    made, root = {}, tmp_path_factory.mktemp("sessions")

    def make(geometry="three-light", **options):
        key = (geometry, *sorted(options.items()))
        if key not in made:
            sheet = synthetic_sheet("bumps", (SIZE, SIZE), 300, seed=0)
            if geometry == ROTATE_AND_RESCAN:
                sheet = on_platen(sheet, 6)        # registration needs the lid's edges
            made[key] = write_synthetic_session(sheet, root / f"s{len(made)}", geometry, truth=False, **options)
        copy = root / f"copy{len(list(root.iterdir()))}"
        shutil.copytree(made[key], copy)
        return copy

    return make


def document(folder):
    return json.loads((folder / "session.json").read_text("utf-8"))


def edit(folder, change):
    """Edit session.json as a user would: read, change(doc), write back."""
    doc = document(folder)
    change(doc)
    (folder / "session.json").write_text(json.dumps(doc, indent=1), "utf-8")


def pass_files(folder):
    return [folder / p["file"] for p in document(folder)["passes"]]


def every_pass(key, value):
    return lambda doc: [p.update({key: value}) for p in doc["passes"]]


def refused(folder, tmp_path, *words, error=UnsolvableSessionError):
    """reconstruct raises ``error`` with one line holding ``words``; nothing is left at or beside --out."""
    out = tmp_path / "maps"
    with pytest.raises(error) as caught:
        reconstruct(folder, out)
    message = str(caught.value)
    assert "\n" not in message and all(w in message for w in words), message
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".maps")]
    return message


def solved(folder, tmp_path, *options):
    """`glossscan reconstruct` exits 0; the map set read back, every map finite."""
    out = tmp_path / "maps"
    assert main(["reconstruct", str(folder), "--out", str(out), "--quiet", *options]) == 0
    maps = MapSet.read(out)
    for key, array in maps.maps.items():
        assert np.isfinite(array).all(), key
    return maps


# --------------------------------------------------------------------------- passes that give nothing
@pytest.mark.parametrize("geometry", GEOMETRIES)
@pytest.mark.parametrize("level, words", [
    (0.0, ("every pass: black, no pixel above 0", "scan those passes again")),
    (1.0, ("every pass: every pixel is clipped (the pass at the top code", "lower the exposure")),
], ids=["black", "saturated"])
def test_every_pass_black_or_saturated(sessions, tmp_path, geometry, level, words):
    folder = sessions(geometry)
    for path in pass_files(folder):
        write_png16(path, np.full(read_image(path).array.shape, level, np.float32))
    refused(folder, tmp_path, *words)


@pytest.mark.parametrize("level", [0.0, 1.0])
def test_black_or_saturated_white_reference(sessions, tmp_path, level):
    folder = sessions()
    write_png16(folder / "white.png", np.full((SIZE, SIZE, 3), level, np.float32))
    edit(folder, every_pass("white", "white.png"))
    refused(folder, tmp_path, "every pixel is clipped (the pass or its white reference",
            "the white reference not above the dark frame")


def test_one_black_pass_is_named(sessions, tmp_path):
    folder = sessions()
    path = pass_files(folder)[1]
    write_png16(path, np.zeros((SIZE, SIZE, 3), np.float32))
    message = refused(folder, tmp_path, f"{path.name}: black")
    assert "every pass" not in message and pass_files(folder)[0].name not in message


def test_saturation_that_clips_every_pixel(sessions, tmp_path):
    folder = sessions()
    edit(folder, every_pass("saturation", 1e-9))
    refused(folder, tmp_path, error=GlossScanError)   # the loader may refuse the level itself


def test_the_cli_says_it_on_one_line(sessions, tmp_path, capsys):
    folder = sessions()
    for path in pass_files(folder):
        write_png16(path, np.zeros((SIZE, SIZE, 3), np.float32))
    assert main(["reconstruct", str(folder), "--out", str(tmp_path / "maps"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("glossscan: error: the passes cannot give a map set") and err.count("\n") == 1


# --------------------------------------------------------------------------- pixels left unsolved
def clip_rows(path, rows):
    """Saturate ``rows`` of an integer pass file (written back with the project's PNG writer)."""
    image = read_image(path)
    values = image.array.astype(np.float32) / image.max_code
    values[rows] = 1.0
    write_png16(path, values)


def test_every_pixel_unsolved(sessions, tmp_path):
    folder = sessions()
    first, second = pass_files(folder)[:2]
    clip_rows(first, slice(0, SIZE // 2))           # every pixel keeps two of the three lamp passes:
    clip_rows(second, slice(SIZE // 2, SIZE))       # photometric stereo solves none
    message = refused(folder, tmp_path, f"only 0 of {SIZE * SIZE} pixels (0 %) could be solved",
                      f"needs {100 * MIN_SOLVED_FRACTION:g} %", "three lit, unclipped passes", f"{first.name} 50 %")
    assert "check the exposure" in message


def test_a_mostly_unsolved_sheet_is_written_with_a_warning(sessions, tmp_path, capsys):
    folder = sessions()
    rows = int(SIZE * 0.7)
    clip_rows(pass_files(folder)[0], slice(0, rows))
    out = tmp_path / "maps"
    assert main(["reconstruct", str(folder), "--out", str(out)]) == 0
    maps = MapSet.read(out)
    assert all(np.isfinite(a).all() for a in maps.maps.values())
    share = 100 * (SIZE - rows) / SIZE
    assert share / 100 < WARN_SOLVED_FRACTION
    assert maps.report["unsolved_pixels"] == rows * SIZE
    assert [w for w in maps.report["warnings"] if w.startswith(f"only {share:.3g} % of the pixels could be solved")]
    assert f"warning: only {share:.3g} %" in capsys.readouterr().err      # the progress line


# --------------------------------------------------------------------------- values no float32 sum can hold
def as_float_passes(folder, scale=1.0):
    """Every pass rewritten as a float EXR of its linear values × ``scale``; returns the new paths."""
    paths = []

    def change(doc):
        for p in doc["passes"]:
            old = folder / p["file"]
            image = read_image(old)
            p["file"] = old.with_suffix(".exr").name
            write_exr(folder / p["file"], image.array.astype(np.float32) / image.max_code * np.float32(scale))
            old.unlink()
            paths.append(folder / p["file"])

    edit(folder, change)
    return paths


@pytest.mark.parametrize("geometry", ["three-light", "one-lamp"])
def test_passes_of_1e30(sessions, tmp_path, geometry):
    folder = sessions(geometry)
    as_float_passes(folder, 1e30)
    refused(folder, tmp_path, "1024 of 1024 pixels hold values above 1e+06", error=ImageError)


def test_hot_pixels_of_1e30_are_refused_with_their_count(sessions, tmp_path):
    folder = sessions()
    first = as_float_passes(folder)[0]
    values = read_image(first).array.copy()
    values[4:8, 10:14] = 1e30
    write_exr(first, values)
    refused(folder, tmp_path, "16 of 1024 pixels hold values above 1e+06", error=ImageError)


def test_large_but_safe_float_values(sessions, tmp_path):
    folder = sessions()
    as_float_passes(folder, 1e5)        # uncalibrated raw levels far above 1: odd, but computable
    maps = solved(folder, tmp_path)
    assert maps.report["unsolved_pixels"] == 0
    assert any("the median albedo is" in w for w in maps.report["warnings"])


def test_intensity_that_overflows(sessions, tmp_path):
    folder = sessions("two-lamp")       # ps2 segments the passes: k-means was fed NaN
    edit(folder, lambda doc: [p["light"].update(intensity=1e-300) for p in doc["passes"]])
    refused(folder, tmp_path, error=GlossScanError)


def test_dpi_that_makes_heights_overflow(sessions, tmp_path):
    folder = sessions()
    edit(folder, lambda doc: doc.update(dpi=1e-300))
    refused(folder, tmp_path, "dpi", error=GlossScanError)


@pytest.mark.parametrize("pitch", [2.54e301, np.inf, np.nan, 0.0, -0.1, 1e-320])
def test_height_refuses_an_absurd_pixel_pitch(pitch):
    normal = np.zeros((8, 8, 3), np.float32)
    normal[..., 2] = 1.0
    with pytest.raises(SessionError, match="pixel pitch .* float32"):
        height_from_normals(normal, pitch)
    assert np.array_equal(height_from_normals(normal, 0.0847), np.zeros((8, 8), np.float32))


# --------------------------------------------------------------------------- solvable, however odd
def test_a_plain_session_has_no_warnings(sessions, tmp_path):
    maps = solved(sessions(), tmp_path)
    assert maps.report["warnings"] == [] and maps.report["unsolved_pixels"] == 0


@pytest.mark.parametrize("geometry", GEOMETRIES)
@pytest.mark.parametrize("joint", [True, False], ids=["joint", "no-joint"])
def test_small_intensity(sessions, tmp_path, geometry, joint):
    """Intensity 0.01 makes the albedo ≈ 30: its regions were labelled off the table of the labelling
    (LUT_MAX) while k-means had found them, and the report indexed a region with no pixel."""
    folder = sessions(geometry)
    edit(folder, lambda doc: [p["light"].update(intensity=0.01) for p in doc["passes"]])
    maps = solved(folder, tmp_path, *([] if joint else ["--no-joint-refinement"]))
    assert int(maps.labels.max()) + 1 == len(maps.report["regions"])
    assert all(r["pixels"] > 0 for r in maps.report["regions"])
    assert any("the median albedo is" in w and "light.intensity" in w for w in maps.report["warnings"])


@pytest.mark.parametrize("geometry", ["three-light", "two-lamp"])
def test_every_pass_the_same_8_bit_tiff(sessions, tmp_path, geometry):
    folder = sessions(geometry, file_format="tiff", bit_depth=8)
    first, *others = pass_files(folder)
    for path in others:
        shutil.copyfile(first, path)
    solved(folder, tmp_path)


# --------------------------------------------------------------------------- regions never see NaN
def test_segment_albedo_skips_non_finite_pixels():
    albedo = np.full((20, 20, 3), 0.2, np.float32)
    albedo[:, 10:] = [0.7, 0.3, 0.1]
    albedo[3:6, 3:6] = np.nan
    albedo[8, 8] = np.inf
    labels, centres = segment_albedo(albedo)
    assert len(centres) == 2 and np.isfinite(centres).all()
    assert labels[3, 3] == 0 and len(np.unique(labels[:, 10:])) == 1 and labels[0, 0] != labels[0, 19]
    with pytest.raises(GlossScanError, match="no pixel of the albedo is finite"):
        segment_albedo(np.full((4, 4, 3), np.nan, np.float32))


def test_regions_beyond_the_labelling_table():
    albedo = np.full((20, 20, 3), 0.2 * 40, np.float32)       # above LUT_MAX: labelled exactly
    albedo[:, 10:] = np.array([0.7, 0.3, 0.1]) * 40
    assert albedo.min() > LUT_MAX
    labels, centres = segment_albedo(albedo)
    assert len(centres) == 2 and labels.max() == 1 and labels[0, 0] != labels[0, 19]
    assert np.array_equal(label_pixels(albedo, centres), labels)


# --------------------------------------------------------------------------- the gloss fit's start
def test_gloss_fit_of_equal_samples_starts_inside_its_bounds():
    """Identical 8-bit passes leave every specular sample on one code: the paper's line has no slope
    and the brightest 1 % above the 99th percentile was empty, a NaN start outside the fit's bounds."""
    from glossscan_core.gloss.fit import fit_region
    from glossscan_core.reflectance import K_MAX, K_MIN, SIGMA_MAX, SIGMA_MIN
    alpha = np.random.default_rng(0).uniform(0.0, 0.5, 5000)
    fit = fit_region(np.full(5000, 20 / 255), alpha, np.ones(5000), 1e-3, 1e-3)
    assert SIGMA_MIN <= fit.sigma <= SIGMA_MAX and K_MIN <= fit.k <= K_MAX and not fit.matte
