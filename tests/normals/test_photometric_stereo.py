"""Photometric stereo (paper §4.2): exact on noise-free Lambertian data, refuses coplanar lights."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from glossscan_core.errors import CoplanarLightsError, TooFewPassesError
from glossscan_core.geometry import angular_error_deg, direction_from_angles, unit
from glossscan_core.normals.photometric_stereo import least_squares
from glossscan_core.reflectance import render


def random_lights(rng, n):
    while True:
        el = rng.uniform(25, 75, n)
        az = rng.uniform(-180, 180, n)
        lights = np.array([direction_from_angles(e, a) for e, a in zip(el, az)])
        if np.linalg.svd(lights, compute_uv=False)[-1] / np.linalg.svd(lights, compute_uv=False)[0] > 0.15:
            return lights


def lit_normals(rng, lights, count):
    """Random unit normals within 40° of +z that every light reaches (n·s > 0.05)."""
    out = []
    while sum(len(o) for o in out) < count:
        tilt = np.radians(rng.uniform(0, 40, 4 * count))
        az = rng.uniform(0, 2 * np.pi, 4 * count)
        n = np.stack([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)], axis=1)
        out.append(n[(n @ lights.T).min(axis=1) > 0.05])
    return np.concatenate(out)[:count]


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_lights=st.integers(3, 8))
def test_noise_free_lambertian_is_exact(seed, n_lights):
    rng = np.random.default_rng(seed)
    lights = random_lights(rng, n_lights)
    normal = lit_normals(rng, lights, 256).reshape(16, 16, 3).astype(np.float32)
    albedo = rng.uniform(0.05, 1.0, (16, 16, 3)).astype(np.float32)
    images = np.stack([render(albedo, normal, s) for s in lights])
    res = least_squares(images, lights)
    assert angular_error_deg(res.normal, normal).max() < 0.01
    assert np.abs(res.albedo - albedo).max() < 1e-4
    assert not res.unsolved.any()
    assert res.confidence.min() > 0


def test_clipped_samples_are_left_out():
    rng = np.random.default_rng(1)
    lights = random_lights(rng, 5)
    normal = lit_normals(rng, lights, 64).reshape(8, 8, 3).astype(np.float32)
    albedo = np.full((8, 8, 1), 0.5, np.float32)
    images = np.stack([render(albedo, normal, s) for s in lights])
    images[0] = 1.0                                   # pass 0 saturated everywhere
    valid = np.ones(images.shape[:3], bool)
    valid[0] = False
    res = least_squares(images, lights, valid)
    assert angular_error_deg(res.normal, normal).max() < 0.01
    assert (res.samples == 4).all()


def test_pixels_with_too_few_valid_samples_are_flagged():
    lights = np.array([direction_from_angles(45, a) for a in (0, 120, 240)])
    images = np.full((3, 4, 4, 1), 0.5, np.float32)
    valid = np.ones((3, 4, 4), bool)
    valid[1, 0, 0] = False
    res = least_squares(images, lights, valid)
    assert res.unsolved[0, 0] and res.unsolved.sum() == 1
    assert res.confidence[0, 0] == 0 and np.allclose(res.normal[0, 0], [0, 0, 1])


def test_scanner_lamps_parallel_to_the_scan_axis_are_coplanar():
    # Lamps parallel to x at ±45° and the reflector: every direction lies in the y–z plane.
    lights = np.array([direction_from_angles(45, -90), direction_from_angles(45, 90), direction_from_angles(85, -90)])
    with pytest.raises(CoplanarLightsError, match="one plane"):
        least_squares(np.zeros((3, 2, 2, 3), np.float32), lights)


def test_two_lights_are_too_few():
    lights = unit(np.array([[0.5, 0, 1], [0, 0.5, 1.0]]))
    with pytest.raises(TooFewPassesError, match="at least 3"):
        least_squares(np.zeros((2, 2, 2, 3), np.float32), lights)


def test_robust_rejects_shadows_and_highlights():
    """Eight lights, a glossy lobe and attached shadows: least squares is off, robust is not."""
    from glossscan_core.normals.photometric_stereo import robust
    rng = np.random.default_rng(5)
    lights = np.array([direction_from_angles(40, a) for a in np.arange(0, 360, 45)])
    tilt = np.radians(rng.uniform(0, 45, 400))
    az = rng.uniform(0, 2 * np.pi, 400)
    normal = np.stack([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)], 1)
    normal = normal.reshape(20, 20, 3).astype(np.float32)
    albedo = np.full((20, 20, 3), 0.6, np.float32)
    images = np.stack([render(albedo, normal, s, 0.08, 0.5) for s in lights])
    plain = angular_error_deg(least_squares(images, lights).normal, normal).mean()
    res = robust(images, lights)
    err = angular_error_deg(res.normal, normal)
    assert plain > 1.0 and err.mean() < 0.1 * plain
    assert np.percentile(err, 95) < 0.5


def _reference_robust(x, lights, v, dark=0.2, bright=0.2, shadow_cos=0.1, cutoff=3.0, iterations=20, tol_deg=1e-3):
    """The robust estimator written with whole-array numpy, one pixel per column of x (N, P):
    what the compiled per-pixel version must reproduce. A pixel stops when its own normal moves less
    than the tolerance (or its reweighted system turns degenerate). Returns g (P, 3), ok (P,),
    inliers (N, P)."""
    n = len(lights)
    min_samples = 3 if n < 7 else 6
    v = v & np.isfinite(x)
    x = np.where(v, x, 0.0).astype(np.float64)

    def solve(weights):
        gram = np.einsum("np,ni,nj->pij", weights, lights, lights)
        rhs = (weights * x).T @ lights
        ev = np.linalg.eigvalsh(gram)
        cond = np.sqrt(np.clip(ev[:, 0], 0, None) / np.maximum(ev[:, 2], 1e-300))
        ok = ((weights > 0).sum(axis=0) >= min_samples) & (cond >= 0.02)
        gram[~ok] = np.eye(3)
        g = np.linalg.solve(gram, rhs[..., None])[..., 0]
        g[~ok] = 0.0
        return g, ok

    order = np.argsort(np.where(v, x, np.inf), axis=0, kind="stable")
    rank = np.empty(x.shape, np.int64)
    np.put_along_axis(rank, order, np.arange(n)[:, None], axis=0)
    count = v.sum(axis=0)
    lo = np.floor(dark * count)
    drop = np.maximum(np.floor(bright * count), (count - lo > 3).astype(float))   # one spare: the brightest goes
    weights = (v & (rank >= lo) & (rank < count - drop)).astype(float)
    g, ok = solve(weights)
    active = ok.copy()
    for _ in range(iterations):
        predicted = lights @ g.T
        lit = v & (predicted > shadow_cos * np.linalg.norm(g, axis=1))
        r = x - predicted
        ordered = np.sort(np.where(lit, np.abs(r), np.inf), axis=0)
        c = lit.sum(axis=0)
        lo = np.take_along_axis(ordered, np.maximum((c - 1) // 2, 0)[None], 0)[0]
        hi = np.take_along_axis(ordered, np.maximum(c // 2, 0)[None], 0)[0]
        scale = 1.4826 * np.where(c > 0, 0.5 * (lo + hi), np.nan)
        scale = np.where(np.isfinite(scale) & (scale > 0), scale, np.inf)
        u = r / (cutoff * scale)
        new_weights = np.where(lit, np.clip(1.0 - u * u, 0.0, None) ** 2, 0.0)
        g_new, ok_new = solve(new_weights)
        update = active & ok_new
        moved = np.sum(unit(g) * unit(g_new), axis=1)
        g = np.where(update[:, None], g_new, g)
        weights = np.where(update[None, :], new_weights, weights)
        active = update & (moved < np.cos(np.radians(tol_deg)))
        if not active.any():
            break
    return g, ok, (weights > 0) & ok


@pytest.mark.parametrize("n_lights", [6, 8, 12, 40])
def test_robust_matches_the_whole_array_reference(n_lights):
    """The compiled per-pixel IRLS is the whole-array algorithm: same normals, inliers and unsolved
    pixels on glossy, shadowed, quantised (tied) samples with invalid ones among them. Under 7 lights
    a 3-sample start fits exactly and its MAD is rounding noise, so a few pixels follow rounding."""
    from glossscan_core.normals.photometric_stereo import robust
    rng = np.random.default_rng(n_lights)
    el = rng.uniform(20, 80, n_lights)
    az = rng.uniform(-180, 180, n_lights)
    lights = np.array([direction_from_angles(e, a) for e, a in zip(el, az)])
    tilt = np.radians(rng.uniform(0, 60, 900))
    phi = rng.uniform(0, 2 * np.pi, 900)
    normal = np.stack([np.sin(tilt) * np.cos(phi), np.sin(tilt) * np.sin(phi), np.cos(tilt)], 1)
    normal = normal.reshape(30, 30, 3).astype(np.float32)
    albedo = rng.uniform(0.2, 0.9, (30, 30, 1)).astype(np.float32)
    images = np.stack([render(albedo, normal, s, 0.1, 0.3) for s in lights])
    images += rng.normal(0, 0.004, images.shape).astype(np.float32)
    images = np.round(np.clip(images, 0, 1) * 255) / np.float32(255)        # 8-bit codes: many ties
    valid = rng.random(images.shape[:3]) > 0.1
    valid[:, 0, :3] = False                                                   # three pixels with nothing
    images[2, 1, 1] = np.nan                                                  # a non-finite sample
    res = robust(images, lights, valid)
    g, ok, inliers = _reference_robust(images[..., 0].reshape(n_lights, -1), lights, valid.reshape(n_lights, -1))
    assert np.array_equal(~ok, res.unsolved.ravel())
    err = angular_error_deg(res.normal.reshape(-1, 3)[ok], unit(g[ok]))
    same = res.samples.ravel() == inliers.sum(axis=0)
    if n_lights >= 7:
        assert err.max() < 1e-4 and same.all()            # measured 4e-6° (float32 normals)
    else:
        assert np.percentile(err, 95) < 1e-4 and same.mean() > 0.95


def test_robust_is_the_same_in_row_bands(monkeypatch):
    """A scan cut into row bands (each band's pixels in one thread) gives what one band does."""
    from glossscan_core.normals import photometric_stereo as ps
    rng = np.random.default_rng(3)
    lights = np.array([direction_from_angles(40, a) for a in np.arange(0, 360, 30)])
    normal = lit_normals(rng, lights, 24 * 20).reshape(24, 20, 3).astype(np.float32)
    images = np.stack([render(np.full((24, 20, 2), 0.5, np.float32), normal, s, 0.08, 0.5) for s in lights])
    whole = ps.robust(images, lights)
    monkeypatch.setattr(ps, "BAND_PIXELS", 100)
    banded = ps.robust(images, lights)
    for field in vars(whole):
        assert np.array_equal(getattr(whole, field), getattr(banded, field), equal_nan=True), field


def test_least_squares_is_exact_for_every_validity_pattern():
    """Each pixel's fit is the least-squares solution over its own valid samples (numpy's lstsq)."""
    rng = np.random.default_rng(7)
    lights = random_lights(rng, 7)
    images = rng.uniform(0.05, 0.9, (7, 10, 10, 3)).astype(np.float32)
    valid = rng.random((7, 10, 10)) > 0.3
    res = least_squares(images, lights, valid)
    grey = images.mean(axis=-1, dtype=np.float64)
    for r, c in np.ndindex(10, 10):
        used = valid[:, r, c]
        if used.sum() < 3 or np.linalg.svd(lights[used], compute_uv=False)[[-1, 0]] @ [1, -0.02] < 0:
            assert res.unsolved[r, c]
            continue
        g = np.linalg.lstsq(lights[used], grey[used, r, c], rcond=None)[0]
        assert not res.unsolved[r, c] and res.samples[r, c] == used.sum()
        assert angular_error_deg(res.normal[r, c], unit(g)) < 1e-3
