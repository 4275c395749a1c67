"""Albedo from the histogram peak (paper §3.1)."""
import numpy as np

from glossscan_core.albedo import histogram_peak_albedo
from glossscan_core.geometry import direction_from_angles
from glossscan_core.reflectance import render
from glossscan_core.synthetic import synthetic_sheet

LAMP = direction_from_angles(45, -90)


def test_histogram_peak_gives_the_albedo_of_a_bumpy_sheet():
    sheet = synthetic_sheet("bumps", (128, 128), 300, seed=2)
    image = render(sheet.albedo, sheet.normal, LAMP)
    albedo = histogram_peak_albedo(image, LAMP)
    np.testing.assert_allclose(albedo, sheet.albedo[0, 0], rtol=0.01)


def test_histogram_peak_per_region():
    sheet = synthetic_sheet("print", (128, 128), 300, seed=2)
    image = render(sheet.albedo, sheet.normal, LAMP)
    labels = (sheet.albedo[..., 2] > 0.5).astype(np.int32)     # 1 = ink
    albedo = histogram_peak_albedo(image, LAMP, labels=labels)
    np.testing.assert_allclose(albedo[0], [0.72, 0.62, 0.45], rtol=0.01)
    np.testing.assert_allclose(albedo[1], [0.12, 0.25, 0.55], rtol=0.01)
