"""Helpers shared by the test modules (tests/conftest.py puts this folder on sys.path)."""
from pathlib import Path

import numpy as np

from glossscan_core.synthetic import simulate_scan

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
