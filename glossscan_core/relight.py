"""Relighting a map set under new directional lights with the forward model."""
import numpy as np

from .geometry import direction_from_angles
from .maps import MapSet
from .reflectance import render

#: the maps the forward model needs.
RELIGHT_MAPS = ("albedo", "normal", "sigma", "k")


def load_maps(maps_dir):
    """(albedo (H, W, C), normal (H, W, 3), σ (H, W) rad, k (H, W)) float32 of a map set folder,
    σ and k None without gloss maps: :meth:`MapSet.read` of :data:`RELIGHT_MAPS`."""
    m = MapSet.read(maps_dir, RELIGHT_MAPS)
    return m.albedo, m.normal, m.sigma, m.k


def relight(albedo, normal, sigma, k, elevation_deg, azimuth_deg, intensity=1.0):
    """Linear image (H, W, C) of the sheet under a directional light at the given angles."""
    return render(albedo, normal, direction_from_angles(elevation_deg, azimuth_deg), sigma, k, intensity)


def to_display(linear):
    """Linear values to sRGB-encoded [0, 1] for a preview PNG."""
    linear = np.clip(linear, 0.0, 1.0)
    return np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * np.power(linear, 1 / 2.4) - 0.055)
