"""The simplified Torrance–Sparrow fit (paper §3.3, eqs. 1–5) on data drawn from the model."""
import numpy as np
from hypothesis import given, settings, strategies as st

from glossscan_core.geometry import direction_from_angles, half_vector
from glossscan_core.gloss.fit import fit_line, fit_region, linearise, local_maps
from glossscan_core.reflectance import lobe, lobe_angles

REFLECTOR = direction_from_angles(85, -90)


def normals_around_half_vector(rng, sigma, count):
    """Unit normals at angles α ∈ [0, min(3σ, 1.2)] from the reflector's half vector, n_z > 0.1."""
    h = half_vector(REFLECTOR)
    a = np.cross(h, [1.0, 0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(h, a)
    alpha = rng.uniform(0, min(3 * sigma, 1.2), 3 * count)
    phi = rng.uniform(0, 2 * np.pi, 3 * count)
    n = (np.cos(alpha)[:, None] * h + np.sin(alpha)[:, None] * (np.cos(phi)[:, None] * a + np.sin(phi)[:, None] * b))
    return n[n[:, 2] > 0.1][:count].astype(np.float32)


def samples(seed, sigma, k, noise, count=4000):
    rng = np.random.default_rng(seed)
    normal = normals_around_half_vector(rng, sigma, count)
    alpha, cos_theta = lobe_angles(normal, REFLECTOR.astype(np.float32))
    value = lobe(alpha.astype(np.float64), cos_theta.astype(np.float64), sigma, k)
    return value + noise * k * rng.standard_normal(value.shape), alpha, cos_theta


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), sigma=st.floats(0.05, 0.6), k=st.floats(0.1, 2.0))
def test_noise_free_fit_is_within_one_percent(seed, sigma, k):
    value, alpha, cos_theta = samples(seed, sigma, k, 0.0)
    fit = fit_region(value, alpha, cos_theta, noise_sigma=0.0, noise_floor=1e-9)
    assert abs(fit.sigma / sigma - 1) < 0.01 and abs(fit.k / k - 1) < 0.01
    assert abs(fit.sigma_linear / sigma - 1) < 0.01 and abs(fit.k_linear / k - 1) < 0.01


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), sigma=st.floats(0.05, 0.6), k=st.floats(0.1, 2.0))
def test_fit_at_one_percent_noise_is_within_ten_percent(seed, sigma, k):
    noise = 0.01
    value, alpha, cos_theta = samples(seed, sigma, k, noise)
    fit = fit_region(value, alpha, cos_theta, noise_sigma=noise * k, noise_floor=3 * noise * k)
    assert abs(fit.sigma / sigma - 1) < 0.10 and abs(fit.k / k - 1) < 0.10
    assert fit.confidence > 0.5 and not fit.matte


def test_linearised_model_is_the_line_of_eq_5():
    alpha = np.linspace(0, 0.5, 50)
    cos_theta = np.cos(alpha)
    X, Y = linearise(lobe(alpha, cos_theta, 0.2, 0.7), alpha, cos_theta)
    np.testing.assert_allclose(Y, X / 0.2**2 + np.log(0.7), atol=1e-12)
    sigma, k = fit_line(X, Y)
    assert abs(sigma - 0.2) < 1e-9 and abs(k - 0.7) < 1e-9


def test_no_lobe_is_matte():
    rng = np.random.default_rng(0)
    fit = fit_region(rng.normal(0, 1e-3, 5000), rng.uniform(0, 1, 5000), np.ones(5000), 1e-3, 3e-3)
    assert fit.matte and fit.k == 0 and fit.confidence == 0


def test_local_maps_follow_a_gloss_gradient():
    """Per-pixel windows recover σ that varies across the sheet (noise-free)."""
    rng = np.random.default_rng(3)
    h, w = 48, 96
    normal = normals_around_half_vector(rng, 0.3, h * w).reshape(h, w, 3)
    alpha, cos_theta = lobe_angles(normal, REFLECTOR.astype(np.float32))
    sigma = np.linspace(0.1, 0.3, w, dtype=np.float32)[None, :].repeat(h, 0)
    k = np.full((h, w), 0.5, np.float32)
    value = lobe(alpha, cos_theta, sigma, k).astype(np.float32)
    usable = value > 1e-6
    region = fit_region(value.ravel(), alpha.ravel(), cos_theta.ravel(), 0.0, 1e-6)
    s_map, k_map, conf = local_maps(value, usable, alpha, cos_theta, np.zeros((h, w), np.int32), [region],
                                    noise_sigma=1e-6, window=9)
    inner = (slice(8, -8), slice(8, -8))
    assert np.abs(s_map[inner] / sigma[inner] - 1).max() < 0.05   # measured 0.043: σ varies inside the window
    assert np.abs(k_map[inner] / k[inner] - 1).max() < 0.05
    assert conf[inner].min() > 0.9
