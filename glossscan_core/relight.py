"""Relighting a map set under new directional lights with the forward model."""
from pathlib import Path

import numpy as np

from .geometry import direction_from_angles
from .imageio import read_exr
from .reflectance import render


def load_maps(maps_dir):
    """(albedo, normal, σ, k) float32 arrays from a reconstruct output folder (σ, k None if absent)."""
    maps_dir = Path(maps_dir)
    albedo, _ = read_exr(maps_dir / "albedo.exr")
    normal, _ = read_exr(maps_dir / "normal.exr")
    sigma = k = None
    if (maps_dir / "roughness.exr").exists():
        sigma = read_exr(maps_dir / "roughness.exr")[0][..., 0]
        k = read_exr(maps_dir / "specular.exr")[0][..., 0]
    return albedo, normal, sigma, k


def relight(albedo, normal, sigma, k, elevation_deg, azimuth_deg, intensity=1.0):
    """Linear image (H, W, C) of the sheet under a directional light at the given angles."""
    return render(albedo, normal, direction_from_angles(elevation_deg, azimuth_deg), sigma, k, intensity)


def to_display(linear):
    """Linear values to sRGB-encoded [0, 1] for a preview PNG."""
    linear = np.clip(linear, 0.0, 1.0)
    return np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * np.power(linear, 1 / 2.4) - 0.055)
