"""Height from normals in millimetres (DCT Poisson integration)."""
import numpy as np

from glossscan_core.normals.height import height_from_normals
from glossscan_core.synthetic import gaussian_bumps, normals_from_height


def test_height_of_a_gaussian_bump_in_millimetres():
    dpi = 200.0
    true = gaussian_bumps((128, 160), dpi, [(0.5, 0.5)], [2.0], [0.8])
    height = height_from_normals(normals_from_height(true, dpi), 25.4 / dpi)
    rmse = np.sqrt(np.mean((height - (true - np.median(true))) ** 2))
    assert rmse < 0.01 * 0.8                      # below 1 % of the bump's 0.8 mm
    assert abs(height.max() - 0.8) < 0.02
