"""The one lobe of eq. (1) (glossscan_core.reflectance): value, clamp and analytic derivatives."""
import numpy as np

from glossscan_core.reflectance import MIN_COS_THETA, SIGMA_MIN, lobe, lobe_from_cos, lobe_gradient


def test_lobe_is_eq_1_with_cos_theta_clamped():
    alpha = np.array([0.0, 0.1, 0.3])
    np.testing.assert_allclose(lobe(alpha, 0.5, 0.2, 0.7), 0.7 * np.exp(-alpha**2 / 0.08) / 0.5)
    assert lobe(0.0, 1e-4, 0.2, 0.7) == lobe(0.0, MIN_COS_THETA, 0.2, 0.7)
    assert lobe(0.0, 1.0, 0.0, 0.7) == 0.7 and lobe(0.1, 1.0, 0.0, 0.7) == lobe(0.1, 1.0, SIGMA_MIN, 0.7)
    assert lobe(np.float32([0.1]), np.float32([0.9]), 0.2, 0.5).dtype == np.float32


def test_lobe_gradient_matches_central_differences():
    rng = np.random.default_rng(0)
    cos_a, cos_t = rng.uniform(0.6, 0.999, 200), rng.uniform(0.05, 1.0, 200)
    value, d_a, d_t = lobe_gradient(cos_a, cos_t, 0.25, 0.4)
    h = 1e-7
    np.testing.assert_allclose(value, lobe_from_cos(cos_a, cos_t, 0.25, 0.4))
    np.testing.assert_allclose(d_a, (lobe_from_cos(cos_a + h, cos_t, 0.25, 0.4) - lobe_from_cos(cos_a - h, cos_t, 0.25, 0.4))
                               / (2 * h), rtol=1e-5)
    far = np.abs(cos_t - MIN_COS_THETA) > 1e-3                    # the clamp's kink
    np.testing.assert_allclose(d_t[far], ((lobe_from_cos(cos_a, cos_t + h, 0.25, 0.4)
                                           - lobe_from_cos(cos_a, cos_t - h, 0.25, 0.4)) / (2 * h))[far], rtol=1e-5, atol=1e-9)
    assert np.all(d_t[cos_t < MIN_COS_THETA] == 0)
