"""glossscan_core.microfacet: the σ, k → Principled BSDF mapping, its inverse, and its fit."""
import json
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from glossscan_core import microfacet as mf
from support import ROOT



@settings(max_examples=200, deadline=None)
@given(st.floats(0.01, 0.45), st.floats(0.01, 3.0))
def test_inverse_round_trip(sigma, k):
    r, level = mf.principled_from_torrance_sparrow(sigma, k)
    if 2 * mf.F0_IOR_1_5 * level >= mf.F0_MAX * (1 - 1e-6) or r >= 1.0:
        return                                   # clipped: no inverse
    s2, k2 = mf.torrance_sparrow_from_principled(r, level)
    assert s2 == pytest.approx(sigma, rel=1e-4)
    assert k2 == pytest.approx(k, rel=1e-4)


def test_arrays_monotone_and_clipped():
    sigma = np.linspace(0.0, 2.0, 201, dtype=np.float32)
    r, level = mf.principled_from_torrance_sparrow(sigma, np.full_like(sigma, 0.2))
    assert r.dtype == np.float32 and r.shape == sigma.shape
    assert np.all(np.diff(r) >= 0) and r[0] == 0.0 and r.max() == 1.0
    assert np.all(2 * mf.F0_IOR_1_5 * level <= mf.F0_MAX + 1e-6)
    r2, level2 = mf.principled_from_torrance_sparrow(np.full((4, 5), 0.1), np.linspace(0, 1, 20).reshape(4, 5))
    assert r2.shape == (4, 5) and np.all(np.diff(level2.ravel()) > 0)       # level ∝ k


def test_close_to_the_analytic_derivation_in_the_fitted_range():
    # Curvature match at the peak gives a = 2σ, F0 = 16σ²k; the least-squares fit over the whole
    # lobe (GGX tails are heavier) gives a 25–35 % narrower a and ~40 % lower F0 in the fitted range.
    sigma = np.linspace(*mf.FITTED_SIGMA_RANGE, 20)
    r, level = mf.principled_from_torrance_sparrow(sigma, 0.3)
    a = r.astype(np.float64) ** 2
    assert np.all((a / (2 * sigma) > 0.6) & (a / (2 * sigma) < 0.8))
    f0 = 2 * mf.F0_IOR_1_5 * level
    assert np.all((f0 / (16 * sigma**2 * 0.3) > 0.5) & (f0 / (16 * sigma**2 * 0.3) < 0.7))


def test_base_color_undoes_the_specular_dimming():
    albedo = np.array([[0.2, 0.5, 0.8]], np.float32)
    level = np.array([1.0], np.float32)
    base = mf.base_color_from_albedo(albedo, level)
    assert np.allclose(base * mf.diffuse_transmission(level)[..., None], albedo, rtol=1e-6)
    assert np.allclose(mf.base_color_from_albedo(albedo, 0.0), albedo)


def test_stored_constants_match_a_fresh_cycles_fit(tmp_path):
    """Re-fit on a small grid in Cycles (≈ 5 s): the stored constants must still describe Cycles."""
    out = tmp_path / "fit.json"
    subprocess.run([sys.executable, ROOT / "render_scripts" / "fit_principled_mapping.py", "--size", "64",
                    "--roughness", "0.25", "0.4", "0.55", "--level", "0.5", "--json", out],
                   check=True, capture_output=True, timeout=300)
    fit = json.loads(out.read_text())
    for row in fit["lobes"]:
        # the stored mapping turns the σ, k Cycles' lobe was fitted with back into its r, level;
        # measured on the full grid: within 1.2 % in roughness and 4.1 % in level, r ∈ [0.2, 0.6]
        r, level = mf.principled_from_torrance_sparrow(row["sigma"], row["k"])
        assert r == pytest.approx(row["roughness"], rel=0.02), row
        assert level == pytest.approx(row["level"], rel=0.06), row
    for row in fit["diffuse"]:
        assert mf.diffuse_transmission(row["level"]) == pytest.approx(row["T"], abs=0.005), row
