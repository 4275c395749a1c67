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
