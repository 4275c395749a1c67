"""Helpers shared by the test modules (tests/conftest.py puts this folder on sys.path)."""
from pathlib import Path

import numpy as np

from glossscan_core.synthetic import SheetMaps, gaussian_bumps, normals_from_height, simulate_scan

#: the repository's root folder
ROOT = Path(__file__).resolve().parents[1]


def calibrated_passes(sheet, lights, bits=8, seed=0, **noise):
    """(N, H, W, C) float32 passes of ``sheet`` under ``lights`` as a calibrated session reads them.

    The forward model's scan (:func:`glossscan_core.synthetic.simulate_scan`, exposure 0.5) at
    ``bits`` bits, decoded and divided by the exposure: a Lambertian reads ρ·max(0, n·s).
    ``noise``: read_noise, shot_noise as simulate_scan takes them.
    """
    top = (1 << bits) - 1
    return np.stack([im.astype(np.float32) / top / 0.5 for im in simulate_scan(sheet, lights, bits, seed=seed, **noise)])


def two_glosses_of_one_colour(size=128, dpi=300.0, seed=1):
    """A sheet of one albedo in two materials, a glossy paper (σ 0.15, k 0.6) and matte squares on it
    (σ 0.3, k 0.02) in a checkerboard, over a few bumps: colour cannot tell them apart."""
    rng = np.random.default_rng(seed)
    extent = size * 25.4 / dpi
    widths = rng.uniform(0.05, 0.09, 6) * extent
    height = gaussian_bumps((size, size), dpi, rng.uniform(0.15, 0.85, (6, 2)), widths,
                            0.5 * widths * rng.choice([-1, 1], 6))
    albedo = np.empty((size, size, 3), np.float32)
    albedo[:] = (0.3, 0.3, 0.2)
    yy, xx = np.mgrid[0:size, 0:size]
    matte = ((xx // (size // 4)) + (yy // (size // 4))) % 2 == 0
    sheet = SheetMaps(albedo, normals_from_height(height, dpi), height.astype(np.float32),
                      np.where(matte, 0.3, 0.15).astype(np.float32), np.where(matte, 0.02, 0.6).astype(np.float32),
                      dpi)
    return sheet, matte
