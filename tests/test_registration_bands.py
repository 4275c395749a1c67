"""Registration in bounded memory: turned and warped passes written band by band to scratch files
equal the whole-array turn and warp, the fit's subsample is the turned pass's, and a subsampled fit
scaled back to full resolution lands where the full-resolution fit does."""
import json
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from glossscan_core import registration as reg
from glossscan_core.session import load_session, open_pass
from glossscan_core.synthetic import on_platen, synthetic_sheet, write_rotated_session


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """A non-square rotate-and-rescan session: 86 × 66 px, passes turned 0/90/180/270° and a reflector pass."""
    folder = tmp_path_factory.mktemp("bands") / "session"
    maps = on_platen(synthetic_sheet("print", (50, 70), 300, sigma=0.15, k=0.3, seed=3), 8)
    write_rotated_session(maps, folder, seed=2, file_format="tiff", truth=False)
    return load_session(folder)


def _whole(session, p):
    return reg._sheet_view(open_pass(session, p), p)


@pytest.mark.parametrize("rotation", [0, 90, 180, 270])
def test_turned_pass_equals_the_whole_turn(session, monkeypatch, rotation):
    p = next(q for q in session.passes if q.rotation == rotation)
    monkeypatch.setattr(reg, "TURN_BAND_PIXELS", 7 * 86)        # 7 file rows at a time, the last band short
    turned = reg.turned_pass(open_pass(session, p), p, reg.file_shape(session, p), session.channels)
    values, clipped = _whole(session, p)
    assert turned.shape[:2] == (session.height, session.width)
    for rows in (slice(None), slice(3, 40), slice(None, None, 3), slice(60, 70)):
        got_values, got_clipped = turned.read(rows)
        assert np.array_equal(got_values, values[rows]) and np.array_equal(got_clipped, clipped[rows])
    turned.close()


@pytest.mark.parametrize("affine", [reg.Affine(1.37, -2.61, 0.8, 1.005, 0.997),
                                    reg.Affine(-30.2, 12.5, -2.0, 1.03, 0.97),   # a third of the sheet off the source
                                    reg.Affine(500.0, 0.0)])                       # every band outside it
def test_warped_pass_equals_warp_and_warp_valid(monkeypatch, session, affine):
    """The banded warp of a 61 × 47 px image with scattered clipped pixels, 3 output rows a band,
    equals :func:`warp` and :func:`warp_valid` of the whole image bit for bit."""
    rng = np.random.default_rng(5)
    image = rng.random((61, 47, 3)).astype(np.float32)
    clipped = rng.random((61, 47)) < 0.03
    p = replace(session.passes[0], rotation=0)
    monkeypatch.setattr(reg, "WARP_BAND_PIXELS", 3 * 40)
    warped = reg.warped_pass(reg.RegisteredPass(image, clipped[..., None]), p, (61, 47), 3, affine, (55, 40))
    values, invalid = warped.read()
    assert np.array_equal(values, reg.warp(image, affine, (55, 40)))
    assert np.array_equal(invalid, ~reg.warp_valid(~clipped, affine, (55, 40)))


def _without_light_bias(session, reference, p, affine, ref_values, ref_clipped, entry):
    """``affine`` less the features' light bias, measured as register_passes measures it."""
    helper = next(h for h in session.passes if h.file.name == entry["light_bias"]["pass"])
    h_values, h_clipped = _whole(session, helper)
    fit = reg.register(ref_values, h_values, ~ref_clipped, ~h_clipped, method=entry["light_bias"]["method"])
    b = reg.bias_per_unit(fit.affine, helper.sheet_direction, reference.sheet_direction)
    return reg.remove_light_bias(affine, b, p.sheet_direction, reference.sheet_direction)


def test_registered_passes_equal_the_whole_array_path(session, monkeypatch):
    """register_passes with small bands: every pass reads as the whole pass turned back and warped by
    :func:`warp` / :func:`warp_valid` with the affine a whole-image :func:`register` finds."""
    monkeypatch.setattr(reg, "TURN_BAND_PIXELS", 500)
    monkeypatch.setattr(reg, "WARP_BAND_PIXELS", 300)
    readers = {p.index: open_pass(session, p) for p in session.passes}
    out, report = reg.register_passes(session, readers)
    reference = reg.reference_pass(session)
    ref_values, ref_clipped = _whole(session, reference)
    shape = (session.height, session.width)
    applied = 0
    for p in session.passes:
        values, clipped = _whole(session, p)
        entry = report.get(p.file.name)
        if entry and entry["applied"]:
            affine = reg.register(ref_values, values, ~ref_clipped, ~clipped).affine
            if "light_bias" in entry:       # taken off as measured on the unturned helper pass
                affine = _without_light_bias(session, reference, p, affine, ref_values, ref_clipped, entry)
            values, clipped = reg.warp(values, affine, shape), ~reg.warp_valid(~clipped, affine, shape)
            applied += 1
        got_values, got_clipped = out[p.index].read(slice(None))
        assert np.array_equal(got_values, values) and np.array_equal(got_clipped, clipped), p.file.name
        assert np.array_equal(out[p.index].read(slice(5, 50, 4))[0], values[5:50:4])
    assert applied == 3


@pytest.mark.parametrize("step", [2, 3, 5])
@pytest.mark.parametrize("rotation", [0, 90, 180, 270])
def test_sheet_sample_is_the_turned_pass_subsampled(session, rotation, step):
    p = next(q for q in session.passes if q.rotation == rotation)
    values, clipped = reg.sheet_sample(open_pass(session, p), p, reg.file_shape(session, p), step, rows_a_read=4)
    whole_values, whole_clipped = _whole(session, p)
    assert np.array_equal(values, whole_values[::step, ::step])
    assert np.array_equal(clipped, whole_clipped[::step, ::step])


def test_full_resolution_maps_the_subsample_grid():
    """The full-resolution map of a fit on image[::n, ::n] takes pixel n·p where n times the fit takes p."""
    fit = reg.Affine(1.37, -2.61, 0.9, 1.004, 0.996)
    shape, step = (1001, 757), 4
    sub_shape = (len(range(0, shape[0], step)), len(range(0, shape[1], step)))
    full = reg.full_resolution(reg.Registration(fit, 0.1, 0.2, 0.05, 0.01, 100), step, sub_shape, shape).affine
    points = np.stack(np.mgrid[0:sub_shape[0]:7, 0:sub_shape[1]:5], -1).reshape(-1, 2).astype(np.float64)
    expected = step * fit.apply(points, (np.array(sub_shape) - 1) / 2)
    np.testing.assert_allclose(full.apply(step * points, (np.array(shape) - 1) / 2), expected, atol=1e-9)
    assert (full.angle_deg, full.scale_row, full.scale_col) == (fit.angle_deg, fit.scale_row, fit.scale_col)


def _displacement(a, b, shape):
    """Largest distance (px) between where affines ``a`` and ``b`` take the pixels of an (H, W) sheet."""
    points = np.stack(np.mgrid[0:shape[0]:8, 0:shape[1]:8], -1).reshape(-1, 2).astype(np.float64)
    centre = (np.array(shape) - 1) / 2
    return float(np.max(np.linalg.norm(a.apply(points, centre) - b.apply(points, centre), axis=1)))


def test_a_subsampled_fit_lands_where_the_full_fit_does(tmp_path, monkeypatch):
    """A 300 × 380 px rotate-and-rescan session registered whole and (threshold lowered) on every 2nd
    row and column: the maps differ by under 0.5 px anywhere on the sheet (measured 0.13–0.24 px)."""
    maps = on_platen(synthetic_sheet("print", (260, 340), 300, sigma=0.15, k=0.3, seed=3), 20)
    folder = write_rotated_session(maps, tmp_path / "s", seed=2, file_format="tiff", truth=False)
    session = load_session(folder)
    shape = (session.height, session.width)
    found = {}
    for how, threshold in (("full", reg.REGISTRATION_PIXELS), ("sub", 40_000)):
        monkeypatch.setattr(reg, "REGISTRATION_PIXELS", threshold)
        entries, problems = reg.register_session(session, {p.index: open_pass(session, p) for p in session.passes})
        assert not problems
        found[how] = entries
    full, sub = found["full"], found["sub"]
    assert set(full) == set(sub) and len(full) == 4
    for index in full:
        assert "subsample" not in full[index] and sub[index]["subsample"] == 2
        moved = _displacement(reg.Affine.from_dict(full[index]), reg.Affine.from_dict(sub[index]), shape)
        assert moved < 0.5


# ----------------------------------------------------------------------------- bounded memory
MEMORY_PROBE = """
import json, sys
import numpy as np
from glossscan_core import registration as reg
from glossscan_core.session import load_session, open_pass
def peak_kib():
    return int(open("/proc/self/status").read().split("VmHWM:")[1].split()[0])
reg.REGISTRATION_PIXELS, reg.TURN_BAND_PIXELS, reg.WARP_BAND_PIXELS = 100_000, 1 << 16, 1 << 16
session = load_session(sys.argv[1])
readers = {p.index: open_pass(session, p) for p in session.passes}
reference = reg.reference_pass(session)
shape = (session.height, session.width)
step = reg.subsample_step(shape)
start = peak_kib()
# the fit on the subsample, once: its arrays are the subsample's, whatever the sheet's size
turned = next(p for p in session.passes if p.rotation == 90)
ref_values, ref_clipped = reg.sheet_sample(readers[reference.index], reference, reg.file_shape(session, reference), step)
sub_values, sub_clipped = reg.sheet_sample(readers[turned.index], turned, reg.file_shape(session, turned), step)
reg.register(ref_values, sub_values, ~ref_clipped, ~sub_clipped)
del ref_values, ref_clipped, sub_values, sub_clipped
before = peak_kib()
out, report = reg.register_passes(session, readers)
digests = {}
for p in session.passes:
    d = 0.0
    for a in range(0, session.height, 64):
        v, c = out[p.index].read(slice(a, a + 64))
        d += float((v.astype(np.float64) * np.arange(1, v.shape[1] + 1)[None, :, None]).sum()) + float(c.sum())
    digests[p.index] = d
growth = peak_kib() - before
equal = {}
ref_values, ref_clipped = reg.sheet_sample(readers[reference.index], reference, reg.file_shape(session, reference), step)
for p in session.passes:
    values, clipped = reg._sheet_view(readers[p.index], p)
    entry = report.get(p.file.name)
    if entry and entry["applied"]:
        sub_values, sub_clipped = reg.sheet_sample(readers[p.index], p, reg.file_shape(session, p), step)
        fit = reg.register(ref_values, sub_values, ~ref_clipped, ~sub_clipped)
        affine = reg.full_resolution(fit, step, ref_values.shape, shape).affine
        if "light_bias" in entry:
            helper = next(h for h in session.passes if h.file.name == entry["light_bias"]["pass"])
            h_values, h_clipped = reg.sheet_sample(readers[helper.index], helper, reg.file_shape(session, helper), step)
            h_fit = reg.register(ref_values, h_values, ~ref_clipped, ~h_clipped, method=entry["light_bias"]["method"])
            b = reg.bias_per_unit(reg.full_resolution(h_fit, step, ref_values.shape, shape).affine,
                                  helper.sheet_direction, reference.sheet_direction)
            affine = reg.remove_light_bias(affine, b, p.sheet_direction, reference.sheet_direction)
        values, clipped = reg.warp(values, affine, shape), ~reg.warp_valid(~clipped, affine, shape)
    got = out[p.index].read(slice(None))
    equal[p.file.name] = bool(np.array_equal(got[0], values) and np.array_equal(got[1], clipped))
print(json.dumps({"growth_kib": growth, "fit_kib": before - start, "equal": equal, "step": step,
                  "applied": sum(e["applied"] for e in report.values())}))
"""


def test_registered_passes_are_read_in_bounded_memory(tmp_path):
    """A 1500 × 2000 px RGB rotate-and-rescan session (34 MiB a float32 pass; 3 passes turned and
    warped, fitted on every 6th row and column): beyond the fit on that subsample (12.8 MiB,
    measured), turning, warping and reading every pass by bands of 64 rows grows the process by a
    small fraction of one pass (measured 0.7 MiB), and every pass equals the whole pass turned and
    warped by the same map."""
    maps = on_platen(synthetic_sheet("print", (1460, 1960), 300, sigma=0.15, k=0.3, seed=3), 20)
    folder = write_rotated_session(maps, tmp_path / "s", seed=2, file_format="tiff", truth=False)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    run = subprocess.run([sys.executable, "-c", MEMORY_PROBE, str(folder)], capture_output=True, text=True,
                         check=True, timeout=300, env=env)
    got = json.loads(run.stdout)
    one_pass_kib = 1500 * 2000 * 3 * 4 / 2**10
    assert got["applied"] == 3 and all(got["equal"].values()), got
    assert got["growth_kib"] < 0.25 * one_pass_kib, got
